"""Campaign machinery (tools/campaign/, cmd_campaign, cmd_campaign_report) on a stand-in runner.

The stand-in is a deterministic function of the checked scenario and the controller, so these
tests exercise the spec parsing, the plan, the pools, the results file, resume and the report
without the cost of the closed loop (test_campaign_loop.py runs the real loop). Workers are real
processes: a spawned local pool, a Dask LocalCluster, a campaign killed with SIGKILL.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.base.errors import UserError
from hil_tests.support.processes import REPO_ROOT
from tools import campaign
from tools.cli import main as cli_main
from tools.cli.cmd_campaign_report import build_report, run_values

REPO = REPO_ROOT
CONTROLLER_GAIN = {"proposed": 1.0, "backstepping": 1.7, "dob": 1.3}


def stand_in(scenario, controller, run_dir):
    """A deterministic 'flight': metrics from the scenario's seeds, scale and initial errors.

    disturbance.scale ≥ 50 diverges; scenario.seed = 13 under dob raises (a failed run);
    scenario.seed = 66 kills its worker process."""
    delay = float(os.environ.get("CAMPAIGN_TEST_SLEEP_S", "0"))
    if delay:
        time.sleep(delay)
    seed = scenario.scenario.seed
    if seed == 66:
        os._exit(3)  # a worker that dies (as in a native crash): the pool breaks
    if seed == 13 and controller == "dob":
        raise RuntimeError("stand-in failure\nsecond line that must not reach the row")
    scale = scenario.disturbance.scale
    rng = np.random.default_rng([seed, scenario.disturbance.noise_seed, scenario.esn.seed])
    metrics = {}
    for v in scenario.vehicles:
        e0 = float(np.linalg.norm(np.asarray(v.position_m)))  # moves with initial_error_m
        metrics[v.sysid] = {
            a: {"iae": CONTROLLER_GAIN[controller] * scale * (1 + k) + 1e-4 * e0 + rng.random(),
                "max_fluctuation": scale * rng.random(),
                "offset": np.float64(0.1 * rng.random())}
            for k, a in enumerate("xyz")}
    diverged = scale >= 50.0
    return {"metrics": metrics, "diverged": diverged,
            "diverged_at_s": 0.5 if diverged else None,
            "first_nonfinite": "e_m" if diverged else None,
            "divergence_reason": "stand-in divergence" if diverged else None}


SCENARIO = "paper-b"


def write_spec(tmp_path: Path, body: str, name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(body, encoding="utf-8")
    return p


BASE = f"""
[campaign]
name = "t"
scenario = "{SCENARIO}"
controllers = ["proposed", "backstepping"]
"""

SEEDS = BASE + """
[overrides]
"scenario.duration_s" = 1.0
[axes]
seed = {start = 1, stop = 10, step = 1}
"""


def metrics_by_id(out_dir: Path) -> dict[str, dict]:
    rows = campaign.read_rows(out_dir / campaign.RESULTS_NAME)
    return {r["run_id"]: {k: r[k] for k in ("status", "reason", "metrics", "diverged_at_s",
                                             "first_nonfinite", "point", "controller", "index")}
            for r in rows}


# --------------------------------------------------------------------------------------------
# Spec parsing and the plan


def test_ranges_include_stop_and_keep_integers(tmp_path):
    spec = write_spec(tmp_path, BASE + """
[axes]
seed = {start = 1, stop = 10, step = 3}
"disturbance.scale" = {start = 0.5, stop = 2.0, num = 4}
"esn.sigma" = {start = 2.0, stop = 1.0, step = -0.5}
""")
    plan = campaign.load_plan(spec)
    vals = {a.name: a.values for a in plan.axes}
    assert vals["seed"] == (1, 4, 7, 10) and all(isinstance(v, int) for v in vals["seed"])
    assert vals["disturbance.scale"] == (0.5, 1.0, 1.5, 2.0)
    assert vals["esn.sigma"] == (2.0, 1.5, 1.0)
    assert len(plan.runs) == 4 * 4 * 3 * 2


def test_plan_order_ids_and_convenience_axes(tmp_path):
    spec = write_spec(tmp_path, BASE + """
[overrides]
"vehicle[1].airspeed_m_s" = 28.0
[axes]
seed = [3, 4]
initial_error_m = [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]
""")
    plan = campaign.load_plan(spec)
    assert [(r.point["seed"], r.point["initial_error_m"][0], r.controller) for r in plan.runs] == [
        (3, 1.0, "proposed"), (3, 1.0, "backstepping"), (3, 0.0, "proposed"),
        (3, 0.0, "backstepping"), (4, 1.0, "proposed"), (4, 1.0, "backstepping"),
        (4, 0.0, "proposed"), (4, 0.0, "backstepping")]
    ids = [r.run_id for r in plan.runs]
    assert len(set(ids)) == len(ids)
    assert ids == [r.run_id for r in campaign.load_plan(spec).runs]  # stable

    run = plan.runs[0]
    sc = campaign.build_scenario(plan.scenario_doc, plan.scenario_where, run.overrides,
                                 run.vehicle_overrides)
    assert sc.scenario.seed == 3 and sc.disturbance.noise_seed == 3
    assert [v["initial_error_m"] for v in sc.raw["vehicle"]] == [[1.0, 2.0, 3.0]] * 3
    assert [v.airspeed_m_s for v in sc.vehicles] == [30.0, 28.0, 30.0]
    # The start position is the formation slot plus initial_error_m (the loader's rule): two
    # points differing only in initial_error_m start every vehicle 1, 2, 3 m apart.
    other = plan.runs[2]
    sc0 = campaign.build_scenario(plan.scenario_doc, plan.scenario_where, other.overrides,
                                  other.vehicle_overrides)
    for v0, v in zip(sc0.vehicles, sc.vehicles):
        assert np.allclose(np.subtract(v.position_m, v0.position_m), [1.0, 2.0, 3.0])


def test_no_axes_is_one_point_per_controller(tmp_path):
    plan = campaign.load_plan(write_spec(tmp_path, BASE))
    assert [r.controller for r in plan.runs] == ["proposed", "backstepping"]
    assert plan.runs[0].point == {}


MALFORMED = [
    # (spec body, the field the one-line error must name)
    (BASE + "[bogus]\nx = 1\n", "bogus"),
    (BASE.replace('name = "t"', 'name = "t"\nworkerz = 3'), "campaign.workerz"),
    (BASE + "[axes]\nseed = []\n", "axes.seed"),
    (BASE + '[axes]\n"disturbance.scale" = [1.0, 200.0]\n', "disturbance.scale"),
    (BASE + '[axes]\n"esn.no_such_gain" = [1.0]\n', "esn.no_such_gain"),
    (BASE + '[axes]\n"esn.reservoir" = [10, 0]\n', "esn.reservoir"),
    (BASE + '[overrides]\n"scenario.duration_s" = -1.0\n', "scenario.duration_s"),
    (BASE + '[axes]\nseed = {start = 1, stop = 5}\n', "axes.seed"),
    (BASE + '[axes]\nseed = {start = 5, stop = 1, step = 1}\n', "axes.seed"),
    (BASE + '[axes]\nseed = {start = 1, stop = 5, step = 0}\n', "axes.seed.step"),
    (BASE + '[axes]\nseed = {start = 1, stop = 5, num = 0}\n', "axes.seed.num"),
    (BASE + '[axes]\nseed = {start = 1, stop = 5, stride = 1}\n', "axes.seed.stride"),
    (BASE + '[axes]\nseed = "one"\n', "axes.seed"),
    (BASE + '[axes]\nseed = [1, 1]\n', "axes.seed"),
    (BASE + '[axes]\nseed = [1]\n"scenario.seed" = [2]\n', "axes.scenario.seed"),
    (BASE + '[axes]\n"controller.kind" = ["dob"]\n', "axes.controller.kind"),
    (BASE + '[axes]\nseed = [1, -4]\n', "scenario.seed"),
    (BASE + '[axes]\ninitial_error_m = [[1.0, 2.0]]\n', "initial_error_m"),
    (BASE + '[axes]\n"vehicle[7].psi_rad" = [0.0]\n', "vehicle[7].psi_rad"),
    (BASE.replace('"backstepping"]', '"lqr"]'), "campaign.controllers[1]"),
    (BASE.replace('"backstepping"]', '"proposed"]'), "campaign.controllers"),
    (BASE.replace('controllers = ["proposed", "backstepping"]', "controllers = []"),
     "campaign.controllers"),
    (BASE.replace(f'scenario = "{SCENARIO}"', 'scenario = "no-such-scenario"'),
     "campaign.scenario"),
    (BASE.replace('name = "t"', 'name = "t"\nstack = "hardware"'), "campaign.stack"),
    # the vehicles' firmware processes: for a sitl campaign only, 1 to the scenario's vehicles
    (BASE.replace('name = "t"', 'name = "t"\nfirmware_processes = 2'),
     "campaign.firmware_processes"),
    (BASE.replace('name = "t"', 'name = "t"\nstack = "sitl"\nfirmware_processes = 0'),
     "campaign.firmware_processes"),
    (BASE.replace('name = "t"', 'name = "t"\nstack = "sitl"\nfirmware_processes = true'),
     "campaign.firmware_processes"),
    (BASE.replace('name = "t"', 'name = "t"\nstack = "sitl"\nfirmware_processes = 4'),
     "at most the scenario's 3 vehicles"),
    (BASE + "[axes\n", "not valid TOML"),
]


@pytest.mark.parametrize("body,field", MALFORMED, ids=[f for _, f in MALFORMED])
def test_malformed_spec_fails_before_any_run_with_one_line(tmp_path, capsys, body, field):
    spec = write_spec(tmp_path, body)
    out = tmp_path / "out"
    status = cli_main(["campaign", str(spec), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1, err
    assert field in err, err
    assert "Traceback" not in err
    assert not out.exists()  # nothing was started


def test_bad_cli_arguments_are_one_line(tmp_path, capsys):
    spec = write_spec(tmp_path, SEEDS)
    for argv, needle in [
        (["campaign", str(spec), "--workers", "0"], "--workers"),
        (["campaign", str(spec), "--scheduler", "localhost:8786"], "--scheduler"),
        (["campaign", str(spec), "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
         "give one of them"),
        (["campaign", str(spec), "--resume", str(tmp_path), "--out", str(tmp_path / "x")],
         "--out and --resume"),
        (["campaign"], "SPEC"),
        (["campaign", "--resume", str(tmp_path / "nothing")], "not a campaign folder"),
        (["campaign-report", str(tmp_path / "nothing")], "no such campaign folder"),
    ]:
        assert cli_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err, (argv, err)


# --------------------------------------------------------------------------------------------
# The results file


def test_read_rows_drops_a_cut_last_line_and_rejects_corruption(tmp_path):
    p = tmp_path / "results.jsonl"
    p.write_bytes(b'{"run_id": "a", "status": "ok"}\n{"run_id": "b", "sta')
    assert [r["run_id"] for r in campaign.read_rows(p)] == ["a"]
    assert p.read_bytes().endswith(b"sta")  # untouched without repair
    campaign.read_rows(p, repair=True)
    assert p.read_bytes() == b'{"run_id": "a", "status": "ok"}\n'
    p.write_bytes(b'{"run_id": "a"}\nnot json\n{"run_id": "c"}\n')
    with pytest.raises(UserError, match="line 2"):
        campaign.read_rows(p)
    p.write_bytes(b'{"run_id": "a"}\n[1, 2]\n')
    with pytest.raises(UserError, match="line 2"):
        campaign.read_rows(p)


# --------------------------------------------------------------------------------------------
# Running


def test_local_pool_records_ok_diverged_and_failed_runs(tmp_path):
    spec = write_spec(tmp_path, BASE.replace('"backstepping"]', '"backstepping", "dob"]') + """
[axes]
seed = [12, 13]
"disturbance.scale" = [1.0, 60.0]
""")
    plan = campaign.load_plan(spec)
    out = tmp_path / "c"
    res = campaign.run_campaign(plan, out, workers=2, runner=stand_in, progress=False)
    rows = campaign.read_rows(out / campaign.RESULTS_NAME)
    assert len(rows) == len(plan.runs) == 12 and res.executed and len(res.executed) == 12
    by = {(r["point"]["seed"], r["point"]["disturbance.scale"], r["controller"]): r for r in rows}
    failed = by[(13, 1.0, "dob")]
    assert failed["status"] == "failed" and failed["metrics"] is None
    assert failed["reason"] == "RuntimeError: stand-in failure"  # one line
    div = by[(12, 60.0, "proposed")]
    assert div["status"] == "diverged" and div["reason"] == "stand-in divergence"
    assert div["diverged_at_s"] == 0.5 and div["first_nonfinite"] == "e_m"
    assert div["metrics"] is not None
    ok = by[(12, 1.0, "backstepping")]
    assert ok["status"] == "ok" and set(ok["metrics"]) == {"1", "2", "3"}
    assert (res.n_ok, res.n_diverged, res.n_failed) == (5, 5, 2)  # dob seed 13 fails at both scales
    # Every line is a complete JSON document ending in a newline (one row per run).
    text = (out / campaign.RESULTS_NAME).read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 12
    # The workers were other processes than this one.
    assert all(not r["worker"].endswith(f":{os.getpid()}") for r in rows)
    # The folder is self-contained: the spec and the scenario as they were.
    assert (out / "spec.toml").read_bytes() == spec.read_bytes()
    assert (out / "scenario.toml").read_text() == plan.scenario_text


@pytest.mark.parametrize("workers", [1, 2])
def test_a_run_that_kills_its_worker_is_failed_and_the_others_go_on(tmp_path, workers):
    spec = write_spec(tmp_path, BASE + """
[axes]
seed = [1, 2, 66, 3, 4]
""")
    plan = campaign.load_plan(spec)
    res = campaign.run_campaign(plan, tmp_path / "c", workers=workers, runner=stand_in,
                                progress=False)
    rows = campaign.read_rows(tmp_path / "c" / campaign.RESULTS_NAME)
    assert len(rows) == 10 and len({r["run_id"] for r in rows}) == 10
    for r in rows:
        if r["point"]["seed"] == 66:
            assert r["status"] == "failed" and r["reason"] == "worker process died"
        else:
            assert r["status"] == "ok", r
    assert res.n_failed == 2


def test_empty_range_table_is_an_empty_axis(tmp_path):
    with pytest.raises(UserError, match="axes.seed.start"):
        campaign.load_plan(write_spec(tmp_path, BASE + "[axes]\nseed = {}\n"))


def test_out_dir_with_a_campaign_is_not_overwritten(tmp_path):
    plan = campaign.load_plan(write_spec(tmp_path, BASE))
    out = tmp_path / "c"
    campaign.run_campaign(plan, out, workers=1, runner=stand_in, progress=False)
    with pytest.raises(UserError, match="--resume"):
        campaign.run_campaign(plan, out, workers=1, runner=stand_in, progress=False)


def test_resume_runs_only_missing_and_checks_the_spec(tmp_path):
    spec = write_spec(tmp_path, SEEDS)
    plan = campaign.load_plan(spec)
    out = tmp_path / "c"
    first = campaign.run_campaign(plan, out, workers=2, runner=stand_in, progress=False, limit=7)
    assert len(first.executed) == 7
    again = campaign.load_campaign_dir(out, spec)
    second = campaign.run_campaign(again, out, workers=2, runner=stand_in, progress=False,
                                   resume=True)
    assert second.n_skipped == 7
    assert set(second.executed) == {r.run_id for r in plan.runs} - set(first.executed)
    third = campaign.run_campaign(again, out, workers=2, runner=stand_in, progress=False,
                                  resume=True)
    assert third.executed == [] and third.n_skipped == 20
    rows = campaign.read_rows(out / campaign.RESULTS_NAME)
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in plan.runs)

    edited = write_spec(tmp_path, SEEDS.replace("stop = 10", "stop = 11"), "edited.toml")
    with pytest.raises(UserError, match="differs from the spec"):
        campaign.load_campaign_dir(out, edited)


def _uninterrupted(tmp_path: Path, spec: Path) -> Path:
    out = tmp_path / "whole"
    campaign.run_campaign(campaign.load_plan(spec), out, workers=2, runner=stand_in,
                          progress=False)
    return out


CHILD = """
import hil_tests.unit.tools.test_campaign as t
from tools import campaign
plan = campaign.load_plan({spec!r})
campaign.run_campaign(plan, {out!r}, workers=2, runner=t.stand_in, progress=False)
"""


def _start_child_campaign(spec: Path, out: Path, sleep_s: str, stderr) -> subprocess.Popen:
    """The CHILD campaign as a real process in its own session, each run slowed by `sleep_s`."""
    env = dict(os.environ, CAMPAIGN_TEST_SLEEP_S=sleep_s)
    return subprocess.Popen([sys.executable, "-c", CHILD.format(spec=str(spec),
                                                                 out=str(out))],
                            cwd=REPO, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=stderr)


def test_killed_campaign_resumes_to_the_same_table(tmp_path):
    spec = write_spec(tmp_path, SEEDS)
    out = tmp_path / "killed"
    proc = _start_child_campaign(spec, out, sleep_s="0.15", stderr=subprocess.PIPE)
    results = out / campaign.RESULTS_NAME
    deadline = time.monotonic() + 60.0
    try:
        while time.monotonic() < deadline:
            if results.exists() and results.read_bytes().count(b"\n") >= 10:  # half-way
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.02)
        else:
            pytest.fail("the campaign wrote no rows in 60 s")
    finally:
        # The whole session: the campaign and its pool workers.
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stderr.close()
    n_before = len(campaign.read_rows(results))
    assert 10 <= n_before < 20, n_before

    plan = campaign.load_campaign_dir(out)
    res = campaign.run_campaign(plan, out, workers=2, runner=stand_in, progress=False,
                                resume=True)
    assert res.n_skipped == n_before
    assert len(res.executed) == 20 - n_before
    rows = campaign.read_rows(results)
    assert len(rows) == 20 and len({r["run_id"] for r in rows}) == 20

    whole = _uninterrupted(tmp_path, spec)
    assert metrics_by_id(out) == metrics_by_id(whole)
    assert _tables(out) == _tables(whole)


def _tables(out_dir: Path) -> str:
    text = build_report(out_dir)[0]
    return "\n".join(line for line in text.splitlines() if line.startswith("|"))


def test_pool_workers_die_with_a_killed_campaign(tmp_path):
    psutil = pytest.importorskip("psutil")
    spec = write_spec(tmp_path, SEEDS)
    out = tmp_path / "orphans"
    proc = _start_child_campaign(spec, out, sleep_s="0.3", stderr=subprocess.DEVNULL)
    results = out / campaign.RESULTS_NAME
    workers = []
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            if results.exists() and results.read_bytes().count(b"\n") >= 2:
                break
            time.sleep(0.02)
        workers = [p for p in psutil.Process(proc.pid).children(recursive=True)]
        assert workers, "no pool workers seen"
        os.kill(proc.pid, signal.SIGKILL)  # only the campaign: its workers must follow
        proc.wait(timeout=30)
        gone, alive = psutil.wait_procs(workers, timeout=15)
        assert not alive, f"orphaned workers: {[p.pid for p in alive]}"
    finally:
        for p in workers:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)


def test_dask_local_cluster_gives_the_same_rows_as_the_local_pool(tmp_path):
    distributed = pytest.importorskip("distributed")
    import cloudpickle

    # The stand-in lives in this test module, which Dask's workers cannot import by name.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    spec = write_spec(tmp_path, SEEDS)
    local = _uninterrupted(tmp_path, spec)
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    try:
        out = tmp_path / "dask"
        res = campaign.run_campaign(campaign.load_plan(spec), out,
                                    scheduler=cluster.scheduler_address,
                                    runner=stand_in, progress=False)
        assert len(res.executed) == 20 and res.n_failed == 0
    finally:
        cluster.close()
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert metrics_by_id(out) == metrics_by_id(local)
    assert _tables(out) == _tables(local)


def test_unreachable_scheduler_is_one_line(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    import socket

    monkeypatch.setattr(campaign.executors, "DASK_CONNECT_TIMEOUT_S", 1.0)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port nobody listens on
    plan = campaign.load_plan(write_spec(tmp_path, BASE))
    with pytest.raises(UserError, match="cannot reach the Dask scheduler") as info:
        campaign.run_campaign(plan, tmp_path / "c", scheduler=f"tcp://127.0.0.1:{port}",
                              runner=stand_in, progress=False)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------------------------
# The report


def test_report_medians_ranges_and_plots(tmp_path, capsys):
    spec = write_spec(tmp_path, BASE.replace('"backstepping"]', '"backstepping", "dob"]') + """
[axes]
seed = {start = 10, stop = 14, step = 1}
"disturbance.scale" = [1.0, 2.0, 60.0]
""")
    out = tmp_path / "c"
    campaign.run_campaign(campaign.load_plan(spec), out, workers=2, runner=stand_in,
                          progress=False)
    assert cli_main(["campaign-report", str(out)]) == 0
    printed = capsys.readouterr().out
    text, data = build_report(out)
    assert (out / "report.md").read_text().strip() == text.strip()
    assert text in printed
    for name in ("iae_box.png", "iae_vs_seed.png", "iae_vs_disturbance_scale.png"):
        assert (out / name).stat().st_size > 1000

    rows = campaign.read_rows(out / campaign.RESULTS_NAME)
    # Recompute one cell independently: proposed, over its ok runs.
    prop = [run_values(r) for r in rows if r["controller"] == "proposed" and r["status"] == "ok"]
    iae_x = [v["iae_x"] for v in prop]
    med, lo, hi = np.percentile(iae_x, [50, 5, 95])
    assert data["overall"]["proposed"]["cells"]["iae_x"] == f"{med:.4g} [{lo:.4g}, {hi:.4g}]"
    assert data["overall"]["proposed"]["n"] == 15
    assert data["overall"]["proposed"]["n_diverged"] == 5  # scale 60 diverges
    assert data["overall"]["dob"]["n_failed"] == 3  # seed 13, at every scale
    # Per swept value: the diverged share is all of scale 60 and none of the others.
    per_scale = data["by_axis"]["disturbance.scale"]
    assert per_scale["60.0"]["proposed"]["n_diverged"] == 5 and \
        per_scale["60.0"]["proposed"]["n_ok"] == 0
    assert per_scale["1.0"]["backstepping"]["n_diverged"] == 0
    assert "| 60.0 | proposed | 5 | 100 % | 0 % | – |" in text
    # The mean over vehicles, by hand, for one run.
    r = next(r for r in rows if r["status"] == "ok")
    by_hand = np.mean([r["metrics"][s]["y"]["offset"] for s in ("1", "2", "3")])
    assert math.isclose(run_values(r)["offset_y"], by_hand)
    assert run_values(r, uav=2)["offset_y"] == r["metrics"]["2"]["y"]["offset"]
    with pytest.raises(UserError, match="--uav 9"):
        run_values(r, uav=9)


@pytest.mark.timeout(180)
def test_sigterm_stops_the_campaign_as_ctrl_c_does(tmp_path, procs):
    """`kill PID` of `formation campaign` (SIGTERM, how a batch scheduler stops a job): the pool
    is shut down, the resume line is printed, exit 130, no traceback, nothing left running; the
    rows written before it stay. Before, SIGTERM killed it on the spot (exit 143, the pool's
    semaphores reported leaked, no resume line)."""
    from hil_tests.support.processes import formation_cmd, pids_mentioning

    spec = tmp_path / "slow-tiny.toml"
    spec.write_text((REPO / "campaigns" / "tiny.toml").read_text().replace(
        '"scenario.duration_s" = 1.0', '"scenario.duration_s" = 8.0'))
    out = tmp_path / "camp"
    p = procs.start(formation_cmd("campaign", str(spec), "--workers", "1", "--no-progress",
                                  "--out", str(out)), name="campaign")
    results = out / campaign.RESULTS_NAME
    deadline = time.monotonic() + 120
    while not (results.exists() and results.read_bytes().count(b"\n") >= 1):
        assert p.alive(), p.describe()
        assert time.monotonic() < deadline, "no campaign row in 120 s"
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGTERM)  # the campaign only, as `kill PID` does
    rc = p.wait(60)
    err = p.stderr()
    assert rc == 130, err
    assert "Traceback" not in err and "leaked" not in err, err
    assert f"continue with: formation campaign --resume {out}" in err
    n = len(campaign.read_rows(results))
    assert 1 <= n < 20
    deadline = time.monotonic() + 15
    while pids_mentioning(str(out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not pids_mentioning(str(out)), "processes of the campaign left running"


# --------------------------------------------------------------------------------------------
# The learning figures of a kinematic row (issue 13)

def test_learning_figures_count_only_samples_after_the_transient():
    from types import SimpleNamespace

    from firmware_py.scenario import load_scenario
    from tools.campaign.run import learning_figures
    sc = load_scenario(SCENARIO, {"scenario.transient_s": 1.0})
    lim = sc.limits
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    phi = np.array([[lim.phi_max_rad] * 3] * 2 + [[0.0, -lim.phi_max_rad, 0.1]] * 4)
    gam = np.zeros((6, 3))
    gam[5] = lim.gamma_max_rad
    ff = np.array([[0.9] * 3] * 2 + [[0.2, 0.4, np.nan]] * 4)
    res = SimpleNamespace(t_s=t, series={"ff_share": ff, "phi_c_rad": phi, "gamma_c_rad": gam})
    got = learning_figures(sc, res)
    assert got["phi_on_limit"] == pytest.approx(4 / 12)    # one UAV of three, the 4 samples >= 1 s
    assert got["gamma_on_limit"] == pytest.approx(3 / 12)  # the last sample, every UAV
    assert got["ff_share"] == pytest.approx(0.3)           # the NaN left out, the first 2 too
    res.t_s = t * 0.1                                      # nothing after the transient
    assert all(math.isnan(v) for v in learning_figures(sc, res).values())


def test_a_kinematic_row_carries_the_learning_figures(tmp_path):
    from tools.campaign.run import RunTask, execute_run
    spec = write_spec(tmp_path, BASE + """
[overrides]
"scenario.duration_s" = 1.0
"scenario.transient_s" = 0.5
"esn.reservoir" = 20
"esn.density" = 0.2
""")
    plan = campaign.load_plan(spec)
    rows = {r.controller: execute_run(RunTask(r, plan.scenario_doc, plan.scenario_where,
                                              plan.stack, None)) for r in plan.runs}
    assert rows["proposed"]["status"] == "ok", rows["proposed"]
    assert 0.0 < rows["proposed"]["learning"]["ff_share"] < 1.0
    assert rows["backstepping"]["learning"]["ff_share"] == 0.0   # no feedforward
    for row in rows.values():
        assert set(row["learning"]) == {"ff_share", "phi_on_limit", "gamma_on_limit"}
        assert 0.0 <= row["learning"]["phi_on_limit"] <= 1.0


@pytest.mark.timeout(180)
def test_sigterm_does_not_wait_for_the_runs_in_flight(tmp_path, procs):
    """SIGTERM reaches the campaign only (not its workers, as Ctrl-C does through the process
    group): the run in flight is stopped too, instead of flying its 1800 s to the end first (it
    did: a SITL campaign stopped with `kill` took a run's length to exit; here the old code
    waited 35 s for a 600 s run)."""
    from hil_tests.support.processes import formation_cmd, pids_mentioning

    spec = write_spec(tmp_path, BASE.replace('["proposed", "backstepping"]', '["proposed"]') + """
[overrides]
"scenario.duration_s" = 1800.0
""")
    out = tmp_path / "camp"
    p = procs.start(formation_cmd("campaign", str(spec), "--workers", "1", "--no-progress",
                                  "--out", str(out)), name="campaign")
    deadline = time.monotonic() + 60
    while "1 runs" not in p.stderr():
        assert p.alive() and time.monotonic() < deadline, p.describe()
        time.sleep(0.05)
    time.sleep(8.0)  # the worker is spawned and flying (1800 s of flight: minutes here)
    t0 = time.monotonic()
    os.kill(p.pid, signal.SIGTERM)
    rc = p.wait(60)
    assert rc == 130, p.stderr()
    assert time.monotonic() - t0 < 20.0
    assert "Traceback" not in p.stderr()
    assert campaign.read_rows(out / campaign.RESULTS_NAME) == []  # cut short: no row, rerun later
    assert not pids_mentioning(str(out))
