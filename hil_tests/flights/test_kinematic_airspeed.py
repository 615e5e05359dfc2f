"""The kinematic backend's airspeed hold (`sitl.kinematic_airspeed_tau_s`, issue 12), through the
full stack: the firmware sends its airspeed command V_ref + ΔV in HIL_ACTUATOR_CONTROLS
controls[6] and the simulator holds it, V̇ = (V_c − V)/τ. Model (1) holds V, so without it the
path-parameter coordination cannot move a vehicle along the path and paper-b stays 19 m out of
shape; with it the issue's paper-b target (≤ 0.5 m) is a full-stack figure.

1. A 3 s flight is the in-process loop's with the same hold, every vehicle's state on every
   tick bit for bit (the loop rounding to float32 what crosses MAVLink, the airspeed command
   included).
2. The whole 120 s paper-b flight (the paper's proposed law, coordination on, τ = 3 s) holds the
   shape error after the transient under 0.5 m (measured 2026-12-17: see the test's print; the
   in-process figure with float64 was 0.105 m, docs/controller.md).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_py.scenario import load_scenario

HOLD = {"controller.path_sync": "consensus", "sitl.kinematic_airspeed_tau_s": 3.0}
SHAPE_TARGET_M = 0.5  # the target for paper-b, not a measured figure


def _fly(run_dir, overrides):
    from tools.flight.fly import fly_scenario

    res = fly_scenario("paper-b", "proposed", run_dir, lockstep=True, progress=False,
                       overrides=overrides)
    assert res.ok, res.reason
    return json.loads((run_dir / "metrics.json").read_text())


@pytest.mark.timeout(600)
def test_a_short_flight_is_the_in_process_loop_with_the_same_hold(tmp_path):
    from tools.flight.closed_loop import run_closed_loop

    ov = {**HOLD, "scenario.duration_s": 3.0, "scenario.transient_s": 1.5}
    _fly(tmp_path / "run", ov)
    sc = load_scenario("paper-b", {**ov, "controller.kind": "proposed"})
    ref = run_closed_loop(sc, "proposed", wire_float32=True, record_every=1)
    with np.load(tmp_path / "run" / "truth.npz") as z:
        truth = z["state"][:, :, :6]  # x, y, z, ψ, γ, V: the fleet's own state, tick by tick
    want = ref.series["state"]
    n = min(len(truth), len(want))
    assert n >= 1500
    assert np.abs(truth[n - 1, :, 5] - truth[0, :, 5]).max() > 0.5  # the airspeed did move
    assert np.array_equal(truth[:n], want[:n])  # every tick, every vehicle, to the bit


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_paper_b_with_coordination_and_the_hold_keeps_the_shape_within_half_a_metre(tmp_path):
    doc = _fly(tmp_path / "run", HOLD)
    shape = doc["_shape"]["proposed"]
    print(f"\npaper-b, full stack, coordination + airspeed hold 3 s: shape error after the "
          f"transient {shape['max_m']:.3f} m, at the end {shape['final_m']:.3f} m")
    assert shape["max_m"] <= SHAPE_TARGET_M
