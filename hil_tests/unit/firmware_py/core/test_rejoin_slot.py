"""Issue 12, rejoin: a vehicle that comes back to the formation (re-armed, or its firmware
restarted after a 10 s outage) is back within 2 m of its slot in the others' formation within a
measured bound — with the path-parameter coordination and the 20 s rejoin ramp (jsbsim-b's
defaults), in the in-process kinematic loop with an airspeed hold (τ = 3 s, the stand-in for the
aircraft's airspeed loop; model (1) itself holds V and can move no vehicle along the path).
Two control cases show the tests can fail: without the coordination (the paper's law) a
restarted vehicle never gets back; with (13)'s cross-coupling gain uncapped, the ramp's restart
is held 10-14 m off by that term (docs/controller.md "Rejoin").

Measured (backstepping, jsbsim-b gains and path, outage 40–50 s of UAV 2, 2026-12-24): restart
33.9 s, re-arm 26.8 s back within 2 m (peak slot error 68 m and 52 m); without the ramp 30.4 s
and 27.6 s; path_sync = none: 50 m out of its slot 60 s after the restart, still there. With the
ramp's top speed (2.5 m/s) and the gate (held out of the others' formation until within 10 m of
its slot; jsbsim-b's defaults since that night): restart 58.8 s (peak 72.7 m), re-arm 46.3 s
(peak 54.5 m), slower because the others no longer slow down to meet it (38.8 s with the gate
off); the uncapped control case 12.1 m against the others' 4.0 m.
With the ramp started at the vehicle's own velocity error (rejoin_ramp_start = velocity,
jsbsim-b's default since 2026-12-25, for the airframe's far rejoins; docs/controller.md "The
ramp from the vehicle's velocity"): restart 70.6 s (peak 90.0 m), re-arm 46.4 s (peak 54.6 m).
Model (1) turns at once and needs no such start, so here it only costs time: the target flies
on with the vehicle's velocity error before it turns back. The uncapped control case keeps the
ramp from rest, where that second equilibrium was found (from its velocity, 4.0 against 4.0 m).
"""
from __future__ import annotations

import math

import pytest

from firmware_py.scenario import load_scenario
from tools.flight.outage_loop import fly, time_back_s

BACK_WITHIN_S = 85.0  # the bound: measured 70.6 s (restart) and 46.4 s (re-arm), plus 20-83 %
VICTIM = 1  # UAV 2
OUT_S, BACK_S, END_S = 40.0, 50.0, 150.0
CONTROL_END_S = 100.0  # the control cases: 50 s after the return shows what they show


@pytest.mark.slow
@pytest.mark.parametrize("fault", ["restart", "disarm"])
def test_rejoin_is_back_within_2_m_of_its_slot_within_the_bound(fault):
    sc = load_scenario("jsbsim-b")
    assert sc.controller.path_sync == "consensus" and sc.controller.rejoin_ramp_s > 0
    assert sc.controller.rejoin_gate_m > 0 and sc.controller.rejoin_ramp_speed_m_s > 0
    r = fly(sc, "backstepping", VICTIM, OUT_S, BACK_S, END_S, fault=fault)
    ts, slot = r.t_s, r.slot_m
    assert slot[(ts > OUT_S) & (ts <= BACK_S + 5.0)].max() > 20.0  # the outage did throw it out
    back = time_back_s(ts, slot, BACK_S)
    print(f"\n{fault}: back within 2 m of its slot {back:.1f} s after t = {BACK_S:g} s "
          f"(peak {slot[ts > OUT_S].max():.1f} m)")
    assert back <= BACK_WITHIN_S
    assert slot[ts >= END_S - 10.0].max() < 2.0  # and it stays there


@pytest.mark.slow
def test_rejoin_without_coordination_stays_out_of_its_slot():
    sc = load_scenario("jsbsim-b", {"controller.path_sync": "none"})
    r = fly(sc, "backstepping", VICTIM, OUT_S, BACK_S, CONTROL_END_S, fault="restart")
    ts, slot = r.t_s, r.slot_m
    assert math.isnan(time_back_s(ts, slot, BACK_S))
    assert slot[ts >= CONTROL_END_S - 10.0].min() > 20.0


@pytest.mark.slow
def test_ramped_rejoin_with_the_cross_coupling_gain_uncapped_is_held_off():
    """The restart of the first test with controller.cross_gain_max_k3 = 0: the ramp ends with
    the vehicle's own f̃ small and its e not, (13)'s cross-coupling gain k2 eᵀΣ(f̃_i − f̃_j)/g²
    reaches thousands per second, holds f̃ at 0, and the vehicle's |e| settles near wind/(k1 +
    2 k2), 10–14 m, where the others' is 4–5 m (measured: slot error 2–12 m to t = 150 s; with
    the gate, |e| 12.1 m against 4.0 m over t = 90–100 s)."""
    sc = load_scenario("jsbsim-b", {"controller.cross_gain_max_k3": 0.0,
                                    "controller.rejoin_ramp_start": "rest"})
    r = fly(sc, "backstepping", VICTIM, OUT_S, BACK_S, CONTROL_END_S, fault="restart")
    ts, slot, err = r.t_s, r.slot_m, r.e_m
    last = ts >= CONTROL_END_S - 10.0
    others = [j for j in range(sc.n_vehicles) if j != VICTIM]
    mine, theirs = err[last, VICTIM].max(), err[last][:, others].max()
    print(f"\nuncapped: |e| over the last 10 s {mine:.1f} m, the others {theirs:.1f} m; "
          f"slot error up to {slot[last].max():.1f} m")
    assert mine > 2.0 * theirs
    assert slot[last].max() > 2.0
