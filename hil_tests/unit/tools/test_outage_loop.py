"""tools/flight/outage_loop.py: the fault lands on the ticks it is asked for, each fault does what
it says to the victim, and what cannot be flown is refused in one line. The rejoin figures it
flies are bounded in core/test_rejoin_slot.py (model (1)) and printed by
benchmarks/rejoin_jsbsim.py (the JSBSim airframe)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.formation import ControlOutput
from firmware_py.scenario import load_scenario
from tools.flight.outage_loop import FlightFailed, KinematicAirframe, fly, time_back_s

VICTIM = 1
OUT_S, BACK_S, END_S = 30.0, 36.0, 40.0  # out after the transient, when it holds its slot


@pytest.fixture(scope="module")
def flights():
    sc = load_scenario("jsbsim-b")
    return {fault: fly(sc, "backstepping", VICTIM, OUT_S, BACK_S, END_S, fault=fault,
                       record_every=25) for fault in ("restart", "disarm")}


def test_a_dead_firmware_holds_its_last_error_until_it_restarts(flights):
    r = flights["restart"]
    e = r.e_m[:, VICTIM]
    out = (r.t_s >= OUT_S) & (r.t_s < BACK_S)  # its law's last tick was the one before OUT_S
    assert np.all(e[out] == e[out][0])  # no tick of its law ran
    assert e[r.t_s < OUT_S][-1] != e[out][0]  # it ran up to the tick before
    assert np.ptp(e[r.t_s >= BACK_S]) > 0.0  # the restarted law runs again
    others = [j for j in range(3) if j != VICTIM]
    assert all(np.ptp(r.e_m[out][:, j]) > 0.0 for j in others)  # the others fly on


def test_a_disarmed_vehicle_flies_its_law_on_and_leaves_its_slot(flights):
    r, dead = flights["disarm"], flights["restart"]
    out = (r.t_s > OUT_S) & (r.t_s < BACK_S)
    assert np.ptp(r.e_m[out, VICTIM]) > 0.0  # its law keeps running
    # its throttle cut (24 m/s against its 27) and a dead one's wings level each throw it out of
    # the slot it held before, each its own way
    before = r.slot_m[r.t_s == OUT_S][0]
    assert r.slot_m[r.t_s == BACK_S][0] > before + 1.0
    assert dead.slot_m[dead.t_s == BACK_S][0] > before + 1.0
    assert not np.array_equal(r.slot_m[out], dead.slot_m[out])
    assert np.array_equal(r.slot_m[r.t_s <= OUT_S], dead.slot_m[dead.t_s <= OUT_S])
    assert 0.0 <= r.bank_at_limit_share <= 1.0


def test_an_unknown_fault_is_refused():
    sc = load_scenario("jsbsim-b")
    with pytest.raises(ValueError, match="fault 'reboot': expected one of restart, disarm"):
        fly(sc, "backstepping", VICTIM, OUT_S, BACK_S, END_S, fault="reboot")


@pytest.mark.parametrize("dv", [math.nan, math.inf, -math.inf, 1.5])
def test_the_kinematic_airframe_drops_a_non_finite_airspeed_correction(dv):
    """As the firmware does (and the JSBSim airframe): the reference airspeed, not NaN, is held."""
    sc = load_scenario("jsbsim-b")
    air = KinematicAirframe(sc)
    out = ControlOutput()
    out.airspeed_corr_m_s = dv
    air.fly_law(0, out, disarmed=False)
    assert air.v_cmd[0] == air.v_ref[0] + (dv if math.isfinite(dv) else 0.0)
    air.fly_law(0, out, disarmed=True)
    assert air.v_cmd[0] == air.disarm_airspeed_m_s


def test_a_diverging_law_ends_the_flight_in_one_line():
    """(42) as printed diverges within a few ticks (docs/reproduction.md)."""
    sc = load_scenario("paper-b", {"esn.mode": "literal"})
    with pytest.raises(FlightFailed) as info:
        fly(sc, "proposed", VICTIM, OUT_S, BACK_S, END_S)
    text = str(info.value)
    assert text.startswith("UAV 1 diverged at t = 0.0") and "(w3_hat)" in text
    assert "\n" not in text


def test_time_back_counts_from_the_return_to_within_the_band_for_good():
    ts = np.arange(0.0, 10.0, 1.0)
    assert time_back_s(ts, np.zeros(10), 3.0) == 0.0  # never out after the return
    slot = np.array([9, 9, 9, 9, 1, 5, 1, 1, 1, 1], dtype=float)
    assert time_back_s(ts, slot, 3.0) == 3.0  # in at t = 6 s for good, not at t = 4 s
    assert time_back_s(ts, slot, 3.0, within_m=6.0) == 1.0
    assert math.isnan(time_back_s(ts, np.full(10, 3.0), 3.0))  # still out at the end
