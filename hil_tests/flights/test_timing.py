"""`formation timing --seconds 5 --json`: the firmware loop timed for real against the simulator."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil_tests.support.processes import run_formation

pytestmark = pytest.mark.timeout(300)

SECONDS = 5.0


@pytest.fixture(scope="module")
def timing_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("timing") / "runs"
    cp = run_formation(["timing", "--seconds", str(SECONDS), "--json", "--no-progress",
                        "--floor", "--out", str(runs)], timeout_s=240)
    assert "Traceback" not in cp.stderr, cp.stderr
    return cp, json.loads(cp.stdout), runs


@pytest.fixture(scope="module")
def timing(timing_run):
    cp, fig, _ = timing_run
    return cp, fig


def test_run_folder_holds_the_figures_the_report_and_the_logs(timing_run) -> None:
    import re

    from tools.cli.cmd_timing import exit_status, format_report

    cp, fig, runs = timing_run
    err = cp.stderr.strip().splitlines()
    assert err[-2].startswith("run folder: "), cp.stderr  # stdout is only the JSON
    folder = Path(err[-2][len("run folder: "):])
    assert folder.parent == runs and re.fullmatch(r"\d{8}-\d{6}-timing", folder.name)
    assert (folder / "timing.json").read_text() == cp.stdout  # the --json figures, as printed
    perf = (folder / "perf.txt").read_text()
    assert perf == format_report(fig) + "\n"
    assert perf.splitlines()[-1] == err[-1]  # the verdict
    status = json.loads((folder / "status.json").read_text())
    assert status["status"] == "complete" and status["reason"] is None
    assert status["exit_status"] == exit_status(fig) == cp.returncode
    assert status["seconds"] == SECONDS and status["vehicles"] == fig["vehicles"]
    # What the measurement ran on is kept beside it (what --keep was for).
    assert (folder / "scenario.toml").stat().st_size > 0
    assert (folder / "logs" / "sim.log").exists()
    for sysid in fig["other_vehicles"]:
        assert (folder / f"firmware-{sysid}.json").stat().st_size > 0


def test_bad_run_folder_is_one_line(tmp_path) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder\n")
    for args, says in ((["--out", str(a_file)], "cannot create a run folder under"),
                       (["--run-dir", str(a_file / "x")], "cannot create the run folder"),
                       (["--keep", str(a_file)], "cannot create the run folder"),
                       (["--keep", str(tmp_path / "k"), "--run-dir", str(tmp_path / "r")],
                        "--keep DIR is another name for --run-dir DIR")):
        cp = run_formation(["timing", "--seconds", "1", "--no-progress", *args], timeout_s=60)
        assert cp.returncode == 2, cp.stdout + cp.stderr
        assert says in cp.stderr and len(cp.stderr.strip().splitlines()) == 1, cp.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]  # nothing made, nothing run


def test_every_figure_is_there(timing) -> None:
    _, fig = timing
    assert fig["ticks"] == int(SECONDS * 1e6) // fig["tick_us"]
    for stage in ("rx", "law", "inner", "tx", "gcs", "tick"):
        s = fig["stages"][stage]
        assert s["events"] > 0
        assert 0 <= s["min_us"] <= s["avg_us"] <= s["max_us"]
        assert s["budget_us"] > 0 and s["overruns"] >= 0
    assert fig["stages"]["tick"]["events"] == fig["ticks"]
    t = fig["tick_compute_us"]
    assert 0 < t["p50"] <= t["p99"] <= t["p99.9"] <= t["max"]
    assert sum(fig["histogram_us"]["counts"]) == fig["ticks"]
    assert len(fig["histogram_us"]["counts"]) == len(fig["histogram_us"]["edges"]) - 1
    j = fig["start_jitter_us"]
    assert j["samples"] > 0 and j["p50"] <= j["p99"] <= j["p99.9"] <= j["max"]
    assert set(fig["budget_overruns"]) == {"rx", "law", "inner", "tx", "gcs"}
    assert fig["budget_overruns"]["law"] == fig["stages"]["law"]["overruns"]
    assert isinstance(fig["deadline_misses"], int) and fig["deadline_misses"] >= 0
    est = fig["pixhawk_fit"]["estimate"]
    assert est["mac"] > 0 and est["m7_us"] > 0 and fig["pixhawk_fit"]["lines"]
    assert fig["vehicles"] == 3 and set(fig["other_vehicles"]) == {"2", "3"}
    for k in ("held_ticks", "superseded_states", "schedule_shifts"):
        assert isinstance(fig[k], int) and fig[k] >= 0
    sim = fig["simulator"]  # how late the simulator's states were: part of every figure
    assert sim is not None, "the simulator's summary was not read"
    assert sim["ticks"] >= fig["ticks"] and 0 <= sim["late_ticks"] <= sim["ticks"]
    assert sim["late_threshold_us"] > 0 and sim["worst_late_us"] >= 0
    # --floor: the empty loop ran over the same window, as many ticks as the measured vehicle
    e = fig["empty_loop"]
    assert fig["floor"] is True and e is not None, "the empty loop's figures were not read"
    assert e["ticks"] == fig["ticks"] and e["tick_us"] == fig["tick_us"]
    assert 0 <= e["deadline_misses"] <= e["ticks"]
    assert 0 <= e["late_us"]["p50"] <= e["late_us"]["p99.9"] <= e["late_us"]["max"]


def test_exit_status_gates_on_every_vehicles_deadline_misses(timing) -> None:
    """Every vehicle's misses count: vehicle 1's (in process) and those in 2..N's own reports."""
    cp, fig = timing
    per_vehicle = {fig["measured_vehicle"]: fig["deadline_misses"]}
    for sysid, o in fig["other_vehicles"].items():
        assert o is not None, f"no report from vehicle {sysid}'s process"
        per_vehicle[int(sysid)] = o["deadline_misses"]
    missed = sorted(s for s, n in per_vehicle.items() if n > 0)
    assert fig["deadline_missed_by"] == missed and fig["no_figures_from"] == []
    assert cp.returncode == (1 if missed else 0), (per_vehicle, cp.stderr)
    last = cp.stderr.strip().splitlines()[-1]  # with --json to stdout the verdict is on stderr
    if missed:
        assert "deadline missed by" in last and "(exit 1)" in last, last
        for s in missed:
            assert f"vehicle {s} ({per_vehicle[s]} misses)" in last, last
    else:
        assert last == f"formation timing: no deadline missed by any of the {len(per_vehicle)} " \
                       "vehicles (exit 0)", last


def _figures(v1: int, others: dict) -> dict:
    """The part of `formation timing`'s figures the exit status is decided from."""
    return {"deadline_misses": v1, "measured_vehicle": 1,
            "other_vehicles": {k: (None if n is None else {"misses": n + 7, "deadline_misses": n})
                               for k, n in others.items()}}


@pytest.mark.parametrize("v1, others, status, says", [
    # Only vehicle 2 (its own process) missed: the run must fail, and say which vehicle.
    (0, {"2": 4, "3": 0}, 1, "deadline missed by vehicle 2 (4 misses) (exit 1)"),
    (0, {"2": 0, "3": 1}, 1, "deadline missed by vehicle 3 (1 misses) (exit 1)"),
    (2, {"2": 0, "3": 0}, 1, "deadline missed by vehicle 1 (2 misses) (exit 1)"),
    (1, {"2": 3, "3": 0}, 1, "deadline missed by vehicle 1 (1 misses), vehicle 2 (3 misses)"),
    # A vehicle whose report could not be read: the gate cannot vouch for it.
    (0, {"2": None, "3": 0}, 1, "no figures from vehicle 2 (report not read) (exit 1)"),
    # `misses` (deadline + compute) is not the deadline count: 0 deadline misses passes.
    (0, {"2": 0, "3": 0}, 0, "no deadline missed by any of the 3 vehicles (exit 0)"),
])
def test_exit_status_counts_every_vehicle(v1, others, status, says) -> None:
    from tools.cli.cmd_timing import deadline_gate, exit_status, verdict_line

    fig = _figures(v1, others)
    assert exit_status(fig) == status
    assert says in verdict_line(fig)
    missed, unknown = deadline_gate(fig)
    assert missed == sorted([1] * (v1 > 0) + [int(k) for k, n in others.items() if n])
    assert unknown == [int(k) for k, n in others.items() if n is None]


def test_report_starts_and_ends_with_the_vehicles_that_missed(timing) -> None:
    """The text report of real figures, with vehicle 2's report saying it missed: first and last
    line."""
    from tools.cli.cmd_timing import exit_status, format_report

    _, fig = timing
    fig = json.loads(json.dumps(fig))
    fig["deadline_misses"] = 0
    for o in fig["other_vehicles"].values():
        o["deadline_misses"] = 0
    fig["other_vehicles"]["2"]["deadline_misses"] = 5
    text = format_report(fig)
    verdict = "formation timing: deadline missed by vehicle 2 (5 misses) (exit 1)"
    assert text.splitlines()[0] == verdict  # the first line a user reads
    assert text.splitlines()[-1] == verdict  # the last line a script reads
    assert "vehicle 2 (own process): deadline misses 5" in text
    assert exit_status(fig) == 1
    sim = fig["simulator"]
    assert f"simulator: {sim['late_ticks']} of {sim['ticks']} ticks woke more than" in text
    fig["simulator"] = None  # the summary not read: said, not guessed
    assert "simulator: no summary" in format_report(fig)
    # the empty loop's line, and the exit status unchanged by what it missed
    e = fig["empty_loop"]
    e["deadline_misses"] = 7
    assert (f"empty 2 ms loop beside (--floor, no work): deadline misses 7 of {e['ticks']} "
            "ticks") in format_report(fig)
    assert exit_status(fig) == 1
    fig["other_vehicles"]["2"]["deadline_misses"] = 0
    assert exit_status(fig) == 0  # the floor is reported, not gated on
    fig["empty_loop"] = None  # asked for, but no figures: said
    assert "empty 2 ms loop beside (--floor): no figures" in format_report(fig)
    fig["floor"] = False  # not asked for: no line
    assert "empty 2 ms loop" not in format_report(fig)


def test_bad_arguments_are_one_line(tmp_path) -> None:
    for args, says in ((["--seconds", "0"], "--seconds 0"), (["--vehicles", "0"], "--vehicles 0"),
                       (["--reservoir", "0"], "esn.reservoir")):
        cp = run_formation(["timing", *args, "--no-progress", "--out", str(tmp_path)],
                           timeout_s=60)
        assert cp.returncode == 2
        assert says in cp.stderr and len(cp.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []  # refused before a run folder is made
