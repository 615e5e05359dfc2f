"""`benchmarks/airspeed_step.py`: bad input is one line, and its bench-only variants of the hold
act on the flight they are asked to (the real JSBSim J3Cub, a 1 s response after the 40 s
settle)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from firmware_py.scenario import load_scenario
from hil_tests.support.processes import run_benchmark

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
import airspeed_step  # noqa: E402


def _run(*args) -> subprocess.CompletedProcess:
    return run_benchmark("airspeed_step.py", *args, timeout_s=120)


@pytest.mark.parametrize("args, words", [
    (["--ref-filter-s", "-1"], "--ref-filter-s must be a finite number >= 0"),
    (["--accel-gain", "nan"], "--accel-gain must be a finite number >= 0"),
    (["--speed-ff", "-0.5"], "--speed-ff must be a finite number >= 0"),
    (["--step-m-s", "0"], "--step-m-s and --seconds must be > 0"),
    (["--scenario", "paper-b"], "flies the kinematic model"),
    (["--set", "inner_loop.speed_ki=-3"], "airspeed_step:"),
])
def test_bad_input_is_one_line(args, words):
    r = _run(*args)
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert "Traceback" not in r.stderr
    assert words in lines[-1]
    assert len([ln for ln in lines if not ln.startswith("usage:")
                and not ln.startswith(" ")]) == 1, r.stderr


def _fly(overrides=None, **variant):
    scenario = load_scenario("jsbsim-b", {"disturbance.model": "none", **(overrides or {})})
    series, lag, _dz = airspeed_step.fly_step(scenario, 0.5, 1.0, **variant)
    return series, lag


def test_the_energy_hold_trades_height_for_speed_at_once():
    # the firmware's own energy hold (inner_loop.tecs_speed_1_s), not a bench variant: one second
    # after the step it has gained more speed than the PI, by pitching down (lower than the PI,
    # which only adds throttle and, with the extra speed, climbs)
    scenario = load_scenario("jsbsim-b", {"disturbance.model": "none"})
    plain, _, dz_plain = airspeed_step.fly_step(scenario, 0.5, 1.0)
    scenario = load_scenario("jsbsim-b", {"disturbance.model": "none",
                                          "inner_loop.tecs_speed_1_s": 1.5})
    energy, _, dz_energy = airspeed_step.fly_step(scenario, 0.5, 1.0)
    assert energy[-1][1] > plain[-1][1] + 0.05
    assert dz_energy[-1] < dz_plain[-1]


def test_the_variants_change_the_flight_they_are_given():
    plain, lag_plain = _fly()
    # without a prefilter the loop is given the whole step at once: its error starts at the step
    assert lag_plain == pytest.approx(0.5, abs=0.01)
    filtered, lag_filtered = _fly(ref_filter_s=3.0)
    assert lag_filtered < 0.5 * lag_plain  # the loop was given a reference that moved slowly
    assert filtered[-1][1] < plain[-1][1]  # and the aircraft, so given, accelerated less
    fed, _ = _fly(speed_ff=0.05)
    assert fed[-1][1] > plain[-1][1]       # more throttle, sooner
    damped, _ = _fly(accel_gain=1.0)
    assert damped[-1][1] < plain[-1][1]    # throttle taken off as it accelerates
    again, lag_again = _fly()
    assert again == plain and lag_again == lag_plain  # deterministic: the differences are theirs
