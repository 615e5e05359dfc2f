"""Per-run time limits: `campaign.run_timeout_s` / `--run-timeout` and `formation fly --timeout`.

The limit is a cooperative wall-clock deadline handed to the runner (no signals, so it works in
Dask's worker threads): the real kinematic loop (tools.flight.closed_loop) checks it every
DEADLINE_CHECK_TICKS ticks, `fly_scenario` in its supervisor's poll. The runs here are real: the
closed loop on a shortened Scenario B, a spawned local pool, a threaded Dask LocalCluster, and
SITL flights over real processes on the kinematic backend.
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest

from firmware_py.scenario import load_scenario
from hil_tests.support.processes import pids_mentioning, run_formation
from tools import campaign
from tools.cli import main as cli_main
from tools.flight.closed_loop import DEADLINE_CHECK_TICKS, RunTimedOut, run_closed_loop

SMALL = {"esn.reservoir": 20, "esn.density": 0.2}  # a cheap reservoir: the runs are about time
LONG_S = 600.0  # simulated seconds of a run meant to outlive its limit (a compiled core flies fast)


def _spec(tmp_path: Path, campaign_extra: str = "", axes: str = "", name: str = "spec.toml"
          ) -> Path:
    body = f"""
[campaign]
name = "to"
scenario = "paper-b"
controllers = ["proposed"]
{campaign_extra}

[overrides]
"esn.reservoir" = 20
"esn.density" = 0.2
"scenario.transient_s" = 0.1

[axes]
{axes}
"""
    p = tmp_path / name
    p.write_text(body, encoding="utf-8")
    return p


# The long run first: with one worker it also pays the worker's first imports, so the short run
# after it has only its own 0.2 s of flight to do within the limit.
LONG_AND_SHORT = f'"scenario.duration_s" = [{LONG_S}, 0.2]'


def _rows_by_duration(out: Path) -> dict[float, dict]:
    rows = campaign.read_rows(out / campaign.RESULTS_NAME)
    return {r["point"]["scenario.duration_s"]: r for r in rows}


def _assert_long_timed_out_short_ok(rows: dict[float, dict], limit_s: float) -> None:
    long, short = rows[LONG_S], rows[0.2]
    assert short["status"] == "ok" and short["metrics"] is not None, short
    assert long["status"] == "timeout", long
    assert long["metrics"] is None
    assert long["reason"].startswith(f"timed out after {limit_s:g} s (wall), at "), long
    assert long["reason"].endswith(f" of {LONG_S:g} s simulated"), long
    flown_s = float(long["reason"].split(", at ", 1)[1].split(" of ", 1)[0])
    assert 0 < flown_s < LONG_S
    # It ran until its limit, and stopped long before the end of its 60 s flight (which takes
    # well over 5 s of CPU on any machine this runs on: ~10 s here, idle).
    assert limit_s <= long["wall_s"] < limit_s + 5.0, long


# --------------------------------------------------------------------------------------------
# The closed loop's deadline


def test_closed_loop_deadline_stops_the_run_part_way():
    # 600 s: far more than the loop flies in 0.5 s (the compiled tick flies 20 s in less)
    sc = load_scenario("paper-b", {**SMALL, "scenario.duration_s": 600.0})
    limit_s = 0.5
    # the compiled core's one-time start in this process (numba import, LLVM: ~0.45 s, see
    # docs/controller.md) is paid before the clock starts: the test is about the loop's checks
    from firmware_py.core.warmup import warm_up
    warm_up()
    t0 = time.monotonic()
    with pytest.raises(RunTimedOut) as info:
        run_closed_loop(sc, "proposed", deadline_s=t0 + limit_s)
    waited_s = time.monotonic() - t0
    exc = info.value
    assert isinstance(exc, TimeoutError)
    assert exc.sim_s_planned == pytest.approx(600.0)
    # Stopped at a check (every DEADLINE_CHECK_TICKS ticks) past the start and before the end.
    tick_s = sc.scenario.tick_us * 1e-6
    n_checks = exc.sim_s_run / (DEADLINE_CHECK_TICKS * tick_s)
    assert 0 < exc.sim_s_run < 600.0 and math.isclose(n_checks, round(n_checks))
    assert waited_s >= limit_s
    assert "of 600 s simulated" in str(exc)


def test_a_deadline_not_reached_changes_nothing():
    sc = load_scenario("paper-b", {**SMALL, "scenario.duration_s": 1.0,
                                   "scenario.transient_s": 0.5})
    plain = run_closed_loop(sc, "proposed")
    limited = run_closed_loop(sc, "proposed", deadline_s=time.monotonic() + 3600.0)
    assert not limited.diverged and limited.n_ticks_run == plain.n_ticks_run
    # json: NaN-free comparison of every metric, bit for bit
    assert json.dumps(limited.metrics, sort_keys=True) == json.dumps(plain.metrics,
                                                                    sort_keys=True)


# --------------------------------------------------------------------------------------------
# Campaigns


def test_local_pool_run_timeout_flag_overrides_the_spec_and_the_campaign_finishes(tmp_path,
                                                                                  capsys):
    # The spec's limit would never trigger; --run-timeout replaces it.
    spec = _spec(tmp_path, "run_timeout_s = 1000", LONG_AND_SHORT)
    out = tmp_path / "c"
    limit_s = 2.5
    status = cli_main(["campaign", str(spec), "--out", str(out), "--workers", "1",
                       "--run-timeout", str(limit_s), "--no-progress"])
    err = capsys.readouterr().err
    assert status == 0, err
    assert f"{limit_s:g} s per run at most" in err
    assert "1 ok, 0 diverged, 0 failed, 1 timed out" in err
    _assert_long_timed_out_short_ok(_rows_by_duration(out), limit_s)

    # A timeout is a result: --resume has nothing left to run.
    before = (out / campaign.RESULTS_NAME).read_bytes()
    plan = campaign.load_campaign_dir(out)
    assert plan.run_timeout_s == 1000.0  # the spec's own value, kept in the folder's copy
    res = campaign.run_campaign(plan, out, resume=True, progress=False)
    assert res.executed == [] and res.n_skipped == 2
    assert (out / campaign.RESULTS_NAME).read_bytes() == before

    # The report counts it with the failed runs and lists its reason.
    from tools.cli.cmd_campaign_report import build_report

    md, data = build_report(out)
    assert data["overall"]["proposed"]["n_failed"] == 1
    assert f"timeout: timed out after {limit_s:g} s (wall)" in md


def test_dask_worker_threads_honour_the_spec_limit(tmp_path):
    distributed = pytest.importorskip("distributed")
    limit_s = 2.0
    spec = _spec(tmp_path, f"run_timeout_s = {limit_s}", LONG_AND_SHORT)
    plan = campaign.load_plan(spec)
    assert plan.run_timeout_s == limit_s and plan.describe()["run_timeout_s"] == limit_s
    # processes=False: the runs execute in worker threads of this process, where no signal
    # could interrupt them; only the cooperative deadline can.
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                       dashboard_address=None)
    try:
        out = tmp_path / "dask"
        res = campaign.run_campaign(plan, out, scheduler=cluster.scheduler_address,
                                    progress=False)
    finally:
        cluster.close()
    assert (res.n_ok, res.n_timeout, res.n_failed) == (1, 1, 0)
    rows = _rows_by_duration(out)
    _assert_long_timed_out_short_ok(rows, limit_s)
    assert json.loads((out / campaign.PLAN_NAME).read_text())["run_timeout_s"] == limit_s


BAD_SPEC_VALUES = ["-1", "0", "0.0", '"10"', "true", "nan", "inf", "[5]"]


@pytest.mark.parametrize("value", BAD_SPEC_VALUES)
def test_bad_run_timeout_in_the_spec_is_one_line(tmp_path, capsys, value):
    spec = _spec(tmp_path, f"run_timeout_s = {value}", "seed = [1]")
    out = tmp_path / "out"
    status = cli_main(["campaign", str(spec), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "campaign.run_timeout_s" in err and "positive number of seconds" in err, err
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-3", "abc", "nan", "inf", ""])
def test_bad_run_timeout_flag_is_one_line(tmp_path, capsys, value):
    spec = _spec(tmp_path, "", "seed = [1]")
    out = tmp_path / "out"
    status = cli_main(["campaign", str(spec), "--out", str(out), f"--run-timeout={value}",
                       "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "--run-timeout" in err and "positive number of seconds" in err, err
    assert not out.exists()


def test_bad_run_timeout_argument_of_run_campaign_is_refused(tmp_path):
    plan = campaign.load_plan(_spec(tmp_path, "", "seed = [1]"))
    with pytest.raises(campaign.UserError, match="--run-timeout"):
        campaign.run_campaign(plan, tmp_path / "c", run_timeout_s=-1.0, progress=False)


# --------------------------------------------------------------------------------------------
# formation fly --timeout, and SITL campaigns


@pytest.mark.parametrize("value", ["0", "-1", "abc", "nan"])
def test_bad_fly_timeout_is_one_line_and_starts_nothing(tmp_path, capsys, value):
    run = tmp_path / "run"
    status = cli_main(["fly", "paper-b", f"--timeout={value}", "--run-dir", str(run),
                       "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "--timeout" in err and "positive number of seconds" in err, err
    assert not run.exists()


def _assert_timed_out_flight(run: Path, limit_s: float) -> None:
    assert pids_mentioning(str(run)) == []  # the simulator and every firmware were stopped
    status = json.loads((run / "status.json").read_text())
    assert status["status"] == "incomplete" and status["timed_out"] is True, status
    assert status["reason"] == f"timed out after {limit_s:g} s (wall)", status
    import numpy as np

    with np.load(run / "truth.npz") as z:  # the simulator was stopped part way and kept its record
        assert 0 < z["time_usec"][-1] < LONG_S * 1e6
    for name in ("sim", "firmware-1", "firmware-2", "firmware-3"):
        assert (run / "logs" / f"{name}.log").exists(), name


@pytest.mark.timeout(180)
def test_fly_timeout_stops_the_flight_and_every_process(tmp_path):
    run = tmp_path / "run"
    # Long enough for the four processes to start and fly a few ticks on a loaded 2-core
    # machine (at load 5, 3 s was sometimes all start-up: no tick, an empty truth.npz; at load
    # 7, on 2026-12-17, so were 6 s and, once, 12 s), and far short of the LONG_S flight
    # (paper-b flies at several times real time: 30 s of wall is well under 600 simulated s, which
    # _assert_timed_out_flight checks). The limit is the test's set-up, not what it measures.
    limit_s = 30.0
    cp = run_formation(["fly", "paper-b", "--duration", str(LONG_S), "--timeout", str(limit_s),
                        "--set", "esn.reservoir=20", "--set", "esn.density=0.2",
                        "--run-dir", str(run), "--no-progress"], timeout_s=150)
    assert cp.returncode == 1, cp.stdout + cp.stderr
    assert "Traceback" not in cp.stderr
    assert f"incomplete (timed out after {limit_s:g} s (wall))" in cp.stdout
    _assert_timed_out_flight(run, limit_s)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_sitl_campaign_run_timeout_is_a_timeout_row(tmp_path):
    limit_s = 4.0
    spec = _spec(tmp_path, f'stack = "sitl"\nrun_timeout_s = {limit_s}',
                 f'"scenario.duration_s" = [{LONG_S}]')
    out = tmp_path / "c"
    res = campaign.run_campaign(campaign.load_plan(spec), out, workers=1, progress=False)
    assert (res.n_timeout, res.n_failed, res.n_ok) == (1, 0, 0)
    (row,) = campaign.read_rows(out / campaign.RESULTS_NAME)
    assert row["status"] == "timeout", row
    assert row["reason"].startswith(f"timed out after {limit_s:g} s (wall): SITL flight "
                                    f"stopped"), row
    (run,) = (out / "runs").iterdir()
    assert str(run) in row["reason"]
    status = json.loads((run / "status.json").read_text())
    # fly got what was left of the run's limit, a little less than the whole
    assert 0 < status["timeout_s"] <= limit_s
    assert status["status"] == "incomplete" and status["timed_out"] is True
    assert pids_mentioning(str(run)) == []
