"""Campaigns on the real kinematic closed loop (campaigns/tiny.toml: 2 controllers × 10 seeds,
Scenario B shortened to 1.0 s with a 20-unit reservoir).

- the local process pool and a Dask LocalCluster (2 worker processes) give identical rows;
- a `formation campaign` killed with SIGKILL half-way and resumed with `--resume` runs only the
  missing runs and ends with the same table as the uninterrupted campaign;
- `stack = "sitl"` flies each run on the full SITL stack (`formation fly`) in its own folder.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil_tests.support.processes import REPO_ROOT
from tools import campaign
from tools.cli.cmd_campaign_report import build_report

pytest.importorskip("firmware_py.core.formation")

REPO = REPO_ROOT
TINY = REPO / "campaigns" / "tiny.toml"
N_RUNS = 20


def rows_by_id(out_dir: Path) -> dict[str, dict]:
    """The deterministic part of every row (not the wall time or the worker's name)."""
    rows = campaign.read_rows(out_dir / campaign.RESULTS_NAME)
    assert len(rows) == len({r["run_id"] for r in rows}), "a run recorded twice"
    return {r["run_id"]: {k: v for k, v in r.items() if k not in ("wall_s", "cpu_s", "worker")}
            for r in rows}


def tables(out_dir: Path) -> str:
    return "\n".join(line for line in build_report(out_dir)[0].splitlines()
                     if line.startswith("|"))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("campaign") / "local"
    res = campaign.run_campaign(campaign.load_plan(TINY), out, workers=2, progress=False)
    assert len(res.executed) == N_RUNS
    return out


def test_tiny_campaign_runs_and_seeds_matter(local_run):
    rows = rows_by_id(local_run)
    assert len(rows) == N_RUNS
    assert all(r["status"] == "ok" for r in rows.values()), \
        [r["reason"] for r in rows.values() if r["status"] != "ok"]
    for ctrl in ("proposed", "backstepping"):
        iae = {r["point"]["seed"]: r["metrics"]["1"]["x"]["iae"]
               for r in rows.values() if r["controller"] == ctrl}
        assert len(iae) == 10
        assert len(set(iae.values())) == 10, "the seed axis did not change the flights"


def test_each_row_carries_the_shape_error_and_the_report_its_median(local_run):
    """The formation's shape error (tools/analysis/shape.py) of each kinematic run is in its row,
    and campaign-report's last column is its median [p5, p95] over the controller's ok runs."""
    import numpy as np

    rows = rows_by_id(local_run)
    for r in rows.values():
        shape = r["shape"]
        assert shape["max_m"] >= 0.0 and set(shape["per_uav_max_m"]) == {"1", "2", "3"}
        assert shape["max_m"] == max(shape["per_uav_max_m"].values())
    text, data = build_report(local_run)
    assert text.splitlines()[[i for i, ln in enumerate(text.splitlines())
                              if ln.startswith("| controller")][0]].endswith(
        "| shape error max (m) |")
    vals = [r["shape"]["max_m"] for r in rows.values() if r["controller"] == "proposed"]
    med, lo, hi = np.percentile(vals, [50, 5, 95])
    assert data["overall"]["proposed"]["cells"]["shape_max"] == f"{med:.4g} [{lo:.4g}, {hi:.4g}]"


def test_dask_local_cluster_gives_identical_metrics(local_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    try:
        out = tmp_path / "dask"
        res = campaign.run_campaign(campaign.load_plan(TINY), out,
                                    scheduler=cluster.scheduler_address, progress=False)
        workers = {r["worker"] for r in campaign.read_rows(out / campaign.RESULTS_NAME)}
    finally:
        cluster.close()
    assert len(res.executed) == N_RUNS and res.n_failed == 0
    assert len(workers) == 2  # both worker processes ran flights
    assert rows_by_id(out) == rows_by_id(local_run)
    assert tables(out) == tables(local_run)


def test_killed_campaign_resumes_only_the_missing_runs(local_run, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "tools", "campaign", str(TINY), "--out", str(out),
           "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    results = out / campaign.RESULTS_NAME
    deadline = time.monotonic() + 120.0
    try:
        while time.monotonic() < deadline:
            if results.exists() and results.read_bytes().count(b"\n") >= 4:
                break
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.01)
        else:
            pytest.fail("the campaign wrote no rows in 120 s")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its pool workers, as a kill would
        proc.wait(timeout=30)
        proc.stderr.close()
    before = set(rows_by_id(out))
    assert 4 <= len(before) < N_RUNS, len(before)

    done = subprocess.run([sys.executable, "-m", "tools", "campaign", "--resume", str(out),
                           "--no-progress"], cwd=REPO, capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr
    assert f"{N_RUNS - len(before)} runs in" in done.stderr, done.stderr
    assert f"{len(before)} already done" in done.stderr, done.stderr
    after = rows_by_id(out)
    assert set(after) == set(rows_by_id(local_run))
    assert after == rows_by_id(local_run)
    assert tables(out) == tables(local_run)


SITL_SPEC = """
[campaign]
name = "sitl-one"
scenario = "paper-b"
controllers = ["backstepping"]
stack = "sitl"
[overrides]
"scenario.duration_s" = 0.4
"scenario.transient_s" = 0.2
"esn.reservoir" = 20
"""


def test_sitl_stack_flies_each_run_in_its_own_folder(tmp_path):
    pytest.importorskip("tools.flight.fly")
    import json

    spec = tmp_path / "sitl.toml"
    spec.write_text(SITL_SPEC)
    out = tmp_path / "c"
    res = campaign.run_campaign(campaign.load_plan(spec), out, workers=1, progress=False)
    rows = campaign.read_rows(out / campaign.RESULTS_NAME)
    assert len(res.executed) == 1 and len(rows) == 1
    row = rows[0]
    assert row["status"] == "ok", row["reason"]
    folders = list((out / "runs").iterdir())
    assert [f.name for f in folders] == [f"00000-backstepping-{row['run_id']}"]
    status = json.loads((folders[0] / "status.json").read_text())
    assert status["status"] == "complete" and status["pacing"] == "lockstep"
    assert set(row["metrics"]) == {"1", "2", "3"}
    iae = row["metrics"]["1"]["x"]["iae"]
    assert isinstance(iae, float) and 0.0 < iae < 1e4


def test_sitl_stack_hosts_the_vehicles_in_the_processes_the_spec_names(tmp_path):
    """`firmware_processes = 2`: each run flown as `formation fly --firmware-processes 2` (two
    processes of consecutive vehicles), the same flight as one process per vehicle."""
    import json

    rows = {}
    for k, extra in (("each", ""), ("two", "firmware_processes = 2\n")):
        spec = tmp_path / f"sitl-{k}.toml"
        spec.write_text(SITL_SPEC.replace('stack = "sitl"\n', 'stack = "sitl"\n' + extra))
        out = tmp_path / k
        campaign.run_campaign(campaign.load_plan(spec), out, workers=1, progress=False)
        (row,) = campaign.read_rows(out / campaign.RESULTS_NAME)
        assert row["status"] == "ok", row["reason"]
        (folder,) = (out / "runs").iterdir()
        status = json.loads((folder / "status.json").read_text())
        rows[k] = (row, status, sorted(p.name for p in folder.glob("firmware-*.json")))
    assert rows["each"][1]["firmware_processes"] == 3
    assert rows["each"][2] == ["firmware-1.json", "firmware-2.json", "firmware-3.json"]
    assert rows["two"][1]["firmware_processes"] == 2
    assert rows["two"][2] == ["firmware-1+2.json", "firmware-3.json"]
    # the layout is not part of what a run computes: same run id, same Table III
    assert rows["two"][0]["run_id"] == rows["each"][0]["run_id"]
    assert rows["two"][0]["metrics"] == rows["each"][0]["metrics"]
