"""Failsafe entry and exit, and non-finite input, on a fake clock and a fake link."""
from __future__ import annotations

import math

from firmware_py.runtime import ports as P
from firmware_py.runtime.failsafe import Failsafe
from hil_tests.support.runtime_fakes import feed_tick, make_loop, state


def _texts(port):
    return [t for _, t in port.of("statustext")]


def test_failsafe_timer_alone():
    f = Failsafe(200_000)
    assert f.check(10_000_000) is False  # no state ever: waiting, not a failsafe
    f.good_state(0, 450.0, 29.0)
    assert f.check(200_000) is False
    assert f.check(200_001) is True and f.active
    assert f.check(300_000) is False  # entered once
    assert f.good_state(400_000, 451.0, 30.0) is True and not f.active
    assert (f.entries, f.exits) == (1, 1)


def test_failsafe_entry_wings_level_hold_altitude_and_exit():
    loop, clock, sim, law, _ = make_loop(pacing="realtime")
    for k in range(20):
        feed_tick(loop, sim, clock, k, state(1, 0, z_m=480.0, airspeed=28.0, roll=0.2))
    assert not loop.failsafe.active
    assert sim.of("actuator")[-1][5] == 0.1  # the law's φ_c
    # the simulator goes silent: real-time ticks every 2 ms on the own clock
    for _ in range(99):
        loop.tick(None)
        clock.advance_us(2000)
    assert not loop.failsafe.active  # 198 ms: not yet
    for _ in range(3):
        loop.tick(None)
        clock.advance_us(2000)
    assert loop.failsafe.active and loop.failsafe.entries == 1
    assert any("failsafe: no state for 200 ms" in t for t in _texts(sim))
    calls = law.calls
    roll_int = loop.inner.roll_int
    sim.sent.clear()
    for _ in range(10):
        loop.tick(None)
        clock.advance_us(2000)
    acts = sim.of("actuator")
    assert len(acts) == 10  # still commanding the aircraft
    assert all(a[5] == 0.0 for a in acts)  # wings level
    # holds the last altitude: at the held altitude the γ command is 0
    assert all(abs(a[6]) < 1e-12 for a in acts)
    assert loop.inner.airspeed_ref_m_s == 28.0  # the last airspeed
    assert law.calls == calls  # the law does not step on stale state
    assert loop.inner.roll_int == roll_int  # integrators frozen
    assert all(not ok for _, _, ok in sim.of("neighbour"))  # neighbours are told it is invalid
    # state returns
    feed_tick(loop, sim, clock, 200, state(1, 0, z_m=470.0))
    assert not loop.failsafe.active and loop.failsafe.exits == 1
    assert any("failsafe cleared" in t for t in _texts(sim))
    assert sim.of("actuator")[-1][5] == 0.1
    assert loop.inner.airspeed_ref_m_s == 30.0


def test_failsafe_heartbeat_reports_critical():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0)
    clock.advance_us(1_100_000)  # silent for 1.1 s: failsafe, and a heartbeat is due
    loop.tick(0, timer=True)
    loop.tick(0, timer=True)
    hb = sim.of("heartbeat")
    assert hb[-1][2] == P.MAV_STATE_CRITICAL


def test_failsafe_altitude_hold_climbs_back():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0, state(1, 0, z_m=500.0))
    # the hold command for a lower aircraft is a climb, bounded by the γ limit
    g = loop.inner.hold_altitude_gamma(500.0, 480.0)
    assert 0.0 < g <= loop.scenario.limits.gamma_max_rad


def test_non_finite_state_rejected_counted_last_good_state_used():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0, state(1, 0, z_m=490.0))
    bad = state(1, 0)
    bad.z_m = math.nan
    bad.roll_rad = math.inf
    for k in range(1, 6):
        feed_tick(loop, sim, clock, k, bad)
    assert loop.count.rejected_states == 5
    assert loop.state.z_m == 490.0 and math.isfinite(loop.state.roll_rad)
    acts = sim.of("actuator")
    assert [a[0] for a in acts] == [0, 2000, 4000, 6000, 8000, 10000]  # each bad state answered
    assert all(all(math.isfinite(x) for x in a[1:7]) for a in acts)
    assert law.last_own[2] == 490.0
    # bad states are not good states: 200 ms of them is a failsafe
    for k in range(6, 120):
        feed_tick(loop, sim, clock, k, bad)
    assert loop.failsafe.active


def test_an_exception_in_the_law_never_escapes_the_loop():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0)
    law.raise_next = True
    feed_tick(loop, sim, clock, 1)
    feed_tick(loop, sim, clock, 2)
    assert loop.count.errors == 2
    assert "FloatingPointError" in loop.last_error
    assert sim.of("actuator")[-1][5] == 0.0  # fell back to wings level
    assert any("law error" in t for _, t in sim.of("statustext"))


def test_a_state_arriving_during_a_timer_tick_is_answered():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0)
    calls = law.calls
    sim.push_state(state(1, 2000))  # lands in the drain of a timer tick (slow simulator step)
    loop.tick(0, timer=True)
    assert law.calls == calls + 1
    assert sim.of("actuator")[-1][0] == 2000


def test_lockstep_failsafe_is_reported_but_leaves_the_flight_unchanged():
    """A simulator that stalls for 300 ms in lockstep: the firmware says so, sends nothing that
    could stand in for the current tick's answer, and the flight after the stall is tick for tick
    the one without it (neighbour ages are simulator time in lockstep)."""
    from hil_tests.support.runtime_fakes import neighbour

    def run(stall: bool):
        loop, clock, sim, law, _ = make_loop()
        answers = []
        for k in range(60):
            ns = neighbour(2, 0.1 * k)
            ns.time_usec = k * 2000
            sim.push_neighbour(ns)
            if stall and k == 30:
                n_before = len(sim.of("actuator"))
                for _ in range(150):  # 300 ms of timer ticks, no state
                    loop.tick(loop.state.time_usec, timer=True)
                    clock.advance_us(2000)
                assert loop.failsafe.active
                assert len(sim.of("actuator")) == n_before
                assert any("failsafe:" in t for _, t in sim.of("statustext"))
            feed_tick(loop, sim, clock, k, state(1, 0, roll=0.01 * k))
            answers.append(sim.of("actuator")[-1])
        return answers, loop, law

    plain, _, law_plain = run(False)
    stalled, loop, law_stalled = run(True)
    assert stalled == plain
    assert not loop.failsafe.active and loop.failsafe.entries == 1
    assert law_stalled.last_adj.tolist() == law_plain.last_adj.tolist() == [0.0, 1.0, 0.0]


def _fly_to(k_last: int, pacing: str = "lockstep"):
    """A 0.1 s scenario (its last state at t = 98 ms, k = 49) flown to state k_last, then 300 ms
    without a state."""
    from hil_tests.support.runtime_fakes import scenario

    sc = scenario(**{"scenario.duration_s": 0.1, "scenario.transient_s": 0.05})
    loop, clock, sim, _, _ = make_loop(sc, pacing=pacing)
    assert loop.final_state_usec == 98_000
    for k in range(k_last + 1):
        feed_tick(loop, sim, clock, k)
    for _ in range(150):
        loop.tick(loop.state.time_usec, timer=True) if pacing == "lockstep" else loop.tick(None)
        clock.advance_us(2000)
    return loop, sim


def test_silence_after_the_scenarios_last_state_is_its_end_not_a_failsafe():
    """The simulator sends no state after the scenario's last one (it steps its last tick and
    ends): a firmware that answered it says once that the flight is over, and does not report a
    loss of the simulator. One tick before it, the same silence is a failsafe."""
    for pacing in ("lockstep", "realtime"):
        loop, sim = _fly_to(49, pacing)
        assert not loop.failsafe.active and loop.failsafe.entries == 0, pacing
        ends = [t for t in _texts(sim) if t.startswith("scenario over")]
        assert ends == ["scenario over at t=0.098s: no failsafe"], (pacing, _texts(sim))
        assert not any(t.startswith("failsafe") for t in _texts(sim)), pacing
        loop, sim = _fly_to(48, pacing)
        assert loop.failsafe.active and loop.failsafe.entries == 1, pacing
        assert not any(t.startswith("scenario over") for t in _texts(sim)), pacing
