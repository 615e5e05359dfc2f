"""Which SITL runs keep their MAVLink logs: `campaign.keep_tlogs` / `--keep-tlogs` (all, failed,
none). The retention rule on folders of its own, the guards through the command, and a real SITL
campaign (simulator and firmware processes on the kinematic backend) whose ok run drops its
tlogs while its timed-out run keeps them."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil_tests.support.processes import pids_mentioning
from tools import campaign
from tools.campaign.run import settle_tlogs
from tools.cli import main as cli_main

LOGS = ("firmware1_sim.tlog", "sim-vehicle1.tlog")


def _run_folder(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    for name in LOGS:
        (run / name).write_bytes(b"\xfd" * 100)
    (run / "metrics.json").write_text("{}")
    (run / "truth.npz").write_bytes(b"npz")
    return run


def _left(run: Path) -> set[str]:
    return {p.name for p in run.iterdir()}


@pytest.mark.parametrize("keep, status, removed", [
    ("all", "ok", False), ("all", "failed", False),
    ("failed", "ok", True), ("failed", "diverged", False), ("failed", "timeout", False),
    ("failed", "failed", False),
    ("none", "ok", True), ("none", "timeout", True),
])
def test_the_rule_removes_the_tlogs_and_nothing_else(tmp_path, keep, status, removed):
    run = _run_folder(tmp_path)
    done = settle_tlogs(run, keep, status)
    others = {"metrics.json", "truth.npz"}
    if removed:
        assert done == {"kept": 0, "removed": 2, "removed_bytes": 200}
        assert _left(run) == others
    else:
        assert done == {"kept": 2, "removed": 0, "removed_bytes": 0}
        assert _left(run) == others | set(LOGS)


def test_a_log_that_cannot_be_removed_is_said_in_the_row_not_raised(tmp_path):
    run = _run_folder(tmp_path)
    (run / "stuck.tlog").mkdir()  # unlink() of a directory fails
    done = settle_tlogs(run, "none", "ok")
    assert (done["kept"], done["removed"], done["removed_bytes"]) == (1, 2, 200)
    assert "stuck.tlog" in done["error"] and len(done["error"].splitlines()) == 1


def _spec(tmp_path: Path, extra: str, stack: str = "sitl") -> Path:
    spec = tmp_path / "spec.toml"
    spec.write_text(f"""
[campaign]
name = "logs"
scenario = "paper-b"
controllers = ["backstepping"]
stack = "{stack}"
{extra}

[overrides]
"esn.reservoir" = 20
"esn.density" = 0.2
"scenario.transient_s" = 0.1

[axes]
"scenario.duration_s" = [600.0, 0.5]
""", encoding="utf-8")
    return spec


def _refused_in_one_line(capsys, out: Path, args: list[str], words: tuple[str, ...]) -> None:
    """`formation campaign ARGS --out OUT` exits 2 with one line holding every one of `words`,
    and makes no campaign folder."""
    status = cli_main(["campaign", *args, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err
    assert not out.exists()


@pytest.mark.parametrize("extra, stack, words", [
    ('keep_tlogs = "some"', "sitl", "one of all, failed, none"),
    ("keep_tlogs = false", "sitl", "one of all, failed, none"),
    ('keep_tlogs = "none"', "kinematic", 'stack = "sitl" alone writes tlogs, this one is '
                                         'kinematic'),
])
def test_a_bad_spec_field_is_one_line_and_makes_no_folder(tmp_path, capsys, extra, stack, words):
    _refused_in_one_line(capsys, tmp_path / "out", [str(_spec(tmp_path, extra, stack))],
                         ("campaign.keep_tlogs", words))


@pytest.mark.parametrize("value, stack, words", [
    ("some", "sitl", "expected one of all, failed, none"),
    ("", "sitl", "expected one of all, failed, none"),
    ("failed", "kinematic", 'stack = "sitl" alone writes tlogs, this one is kinematic'),
])
def test_a_bad_flag_is_one_line_and_makes_no_folder(tmp_path, capsys, value, stack, words):
    out = tmp_path / "out"
    _refused_in_one_line(capsys, out, [str(_spec(tmp_path, "", stack)), f"--keep-tlogs={value}",
                                       "--dry-run"], ("--keep-tlogs", words))
    with pytest.raises(campaign.UserError, match="--keep-tlogs"):
        campaign.run_campaign(campaign.load_plan(_spec(tmp_path, "", stack)), out,
                              keep_tlogs=value, progress=False)
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_sitl_campaign_keeps_the_logs_of_the_run_that_is_not_ok_only(tmp_path):
    # The 600 s flight meets the run limit (a timeout row); the 0.5 s one is ok. The limit has to
    # hold the short flight's start-up: 4 s did until a CI run of 2026-12-24 14:10 UTC, on an hour
    # when the whole suite ran 1.4x slower, timed the 0.5 s flight out too. `fly_scenario` of
    # that flight took 4.9-5.7 s of wall in that hour (the simulator and three firmwares
    # starting on two cores), the same for the code before that session's changes. The 600 s
    # flight cannot end inside any limit short of a minute.
    spec = _spec(tmp_path, 'keep_tlogs = "failed"\nrun_timeout_s = 15.0')
    out = tmp_path / "c"
    plan = campaign.load_plan(spec)
    res = campaign.run_campaign(plan, out, workers=1, progress=False)
    assert (res.n_ok, res.n_timeout, res.n_failed) == (1, 1, 0)
    assert json.loads((out / campaign.PLAN_NAME).read_text())["keep_tlogs"] == "failed"
    rows = {r["status"]: r for r in campaign.read_rows(out / campaign.RESULTS_NAME)}
    ok, timed_out = rows["ok"], rows["timeout"]
    folders = {p.name.split("-", 2)[2]: p for p in (out / "runs").iterdir()}
    ok_dir, timed_out_dir = folders[ok["run_id"]], folders[timed_out["run_id"]]

    assert ok["metrics"] is not None
    assert ok["tlogs"]["kept"] == 0 and ok["tlogs"]["removed"] >= 4, ok["tlogs"]
    assert ok["tlogs"]["removed_bytes"] > 0 and "error" not in ok["tlogs"]
    assert not list(ok_dir.glob("*.tlog"))
    for kept in ("metrics.json", "status.json", "truth.npz"):  # the analysis stays
        assert (ok_dir / kept).is_file(), kept

    n_logs = len(list(timed_out_dir.glob("*.tlog")))
    assert n_logs >= 4 and timed_out["tlogs"] == {"kept": n_logs, "removed": 0,
                                                  "removed_bytes": 0}
    assert pids_mentioning(str(out)) == []
