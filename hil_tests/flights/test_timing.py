"""`formation timing --seconds 5 --json`: the firmware loop timed for real against the simulator."""
from __future__ import annotations

import json

import pytest

from hil_tests.conftest import run_formation

pytestmark = pytest.mark.timeout(300)

SECONDS = 5.0


@pytest.fixture(scope="module")
def timing():
    cp = run_formation(["timing", "--seconds", str(SECONDS), "--json", "--no-progress"],
                       timeout_s=240)
    assert "Traceback" not in cp.stderr, cp.stderr
    return cp, json.loads(cp.stdout)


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


def test_exit_status_gates_on_deadline_misses(timing) -> None:
    cp, fig = timing
    assert cp.returncode == (1 if fig["deadline_misses"] > 0 else 0)


def test_bad_arguments_are_one_line() -> None:
    for args, says in ((["--seconds", "0"], "--seconds 0"), (["--vehicles", "0"], "--vehicles 0"),
                       (["--reservoir", "0"], "esn.reservoir")):
        cp = run_formation(["timing", *args, "--no-progress"], timeout_s=60)
        assert cp.returncode == 2
        assert says in cp.stderr and len(cp.stderr.strip().splitlines()) == 1
