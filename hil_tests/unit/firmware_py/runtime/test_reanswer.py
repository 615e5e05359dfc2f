"""Lockstep under loss, and states that come late or bunched in real time (fake clock, fake link).

- A state with the time of the tick already answered (the simulator re-sending it because the
  state or the answer was lost) is answered again with the cached NeighbourState and
  ActuatorCommand, without stepping the law or the inner loop: a flight with retransmissions is
  answer for answer the flight without them (real law, JSBSim inner loop).
- Only the newest state is used: older ones are dropped and counted, also when they arrive in
  the same drain as a newer one; a non-finite state never displaces a pending good one.
- Real time: a tick with no new state steps nothing and repeats the held answer; a state several
  ticks after the law's last step is integrated in one-tick sub-steps (θ follows time_usec).
- A neighbour sample older than the one held does not replace it.
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.base.structs import VehicleState
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.neighbours import NeighbourGraph
from firmware_py.runtime.vehicle import MAX_SUBSTEPS, VehicleLoop
from firmware_py.scenario import load_scenario
from hil_tests.support.runtime_fakes import (
    FakePort,
    feed_tick,
    make_loop,
    neighbour,
    state,
)


def _answers(port):
    return [(k, p) for k, p in port.sent if k in ("neighbour", "actuator")]


def _real_state(sc, i, k):
    v = sc.vehicles[i]
    st = VehicleState(v.sysid)
    st.time_usec = k * 2000
    st.x_m, st.y_m, st.z_m = v.position_m
    st.y_m += 30.0 * k * 0.002
    st.z_m += 0.5 * math.sin(k * 0.01)
    st.roll_rad = 0.05 * math.sin(k * 0.02)
    st.yaw_rad = v.psi_rad
    st.gamma_rad = v.gamma_rad
    st.airspeed_m_s = v.airspeed_m_s + 0.3 * math.sin(k * 0.03)
    return st


def _fly(retransmit_every: int | None, ticks: int = 300):
    """The real law and the JSBSim inner loop on a scripted state sequence; with
    `retransmit_every`, every so many ticks the state just answered is delivered again (once
    alone, once together with a stale older one) before the next one."""
    sc = load_scenario("jsbsim-a")
    clock = FakeClock()
    sim = FakePort()
    loop = VehicleLoop(sc, 1, clock, sim_port=sim, gc_mode="never", log=lambda t: None)
    loop.start()
    per_tick = []
    for k in range(ticks):
        sim.push_state(_real_state(sc, 0, k))
        nb = neighbour(2, 0.1 + 0.001 * k)
        nb.time_usec = k * 2000
        sim.push_neighbour(nb)
        loop.poll()
        loop.tick(loop.rx_state.time_usec)
        clock.advance_us(2000)
        if retransmit_every and k % retransmit_every == 0:
            n_before = len(sim.sent)
            calls = loop.controller.ticks
            integ = (loop.inner.roll_int, loop.inner.pitch_int)
            sim.push_state(_real_state(sc, 0, k))  # the simulator re-sends tick k
            if k:
                sim.push_state(_real_state(sc, 0, k - 1))  # and an old duplicate comes late
            loop.poll()
            assert loop.resend_pending and not loop.have_new_state
            assert loop.reanswer()
            again = [x for x in sim.sent[n_before:] if x[0] in ("neighbour", "actuator")]
            assert again == _answers(sim)[-4:-2], "the re-sent answer is not the cached one"
            assert loop.controller.ticks == calls, "the law stepped again on a re-sent state"
            assert (loop.inner.roll_int, loop.inner.pitch_int) == integ
            clock.advance_us(15_000)  # the simulator's retransmit interval
        per_tick.append(_answers(sim)[-2:])
    return loop, per_tick


def test_reanswer_is_the_cached_answer_and_the_flight_is_unchanged():
    clean, clean_ticks = _fly(None)
    lossy, lossy_ticks = _fly(7)
    assert lossy.count.reanswers == len(range(0, 300, 7)) \
           and lossy.count.duplicate_states == lossy.count.reanswers
    assert lossy.count.stale_states == lossy.count.reanswers - 1  # the late tick-(k-1) copies
    assert clean.count.reanswers == 0 and clean.count.stale_states == 0
    # answer for answer (neighbour state and actuator command of every tick) the same flight
    assert lossy_ticks == clean_ticks
    assert clean.controller.ticks == lossy.controller.ticks == 300


def test_reanswer_refreshes_the_failsafe_and_sends_nothing_before_a_first_answer():
    loop, clock, sim, law, _ = make_loop()
    assert loop.reanswer() is False and not sim.sent  # nothing answered yet
    feed_tick(loop, sim, clock, 0)
    clock.advance_us(150_000)
    sim.push_state(state(1, 0))
    loop.poll()
    assert loop.reanswer()
    clock.advance_us(150_000)  # 300 ms after the tick, 150 ms after the re-sent state
    loop.tick(0, timer=True)
    assert not loop.failsafe.active
    clock.advance_us(100_000)
    loop.tick(0, timer=True)
    assert loop.failsafe.active  # 250 ms of nothing: the simulator is gone


def test_older_state_is_dropped_and_counted_and_newest_wins_in_one_drain():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 5)
    sim.push_state(state(1, 4 * 2000))  # older than the answered one
    loop.poll()
    assert not loop.have_new_state and not loop.resend_pending and loop.count.stale_states == 1
    # in one drain: the new state, then an older copy (reordered): the new one is answered
    sim.push_state(state(1, 6 * 2000))
    sim.push_state(state(1, 5 * 2000))
    loop.poll()
    assert loop.rx_state.time_usec == 12_000 and loop.count.stale_states == 2
    loop.tick(loop.rx_state.time_usec)
    assert sim.of("actuator")[-1][0] == 12_000 and law.calls == 2


def test_non_finite_state_does_not_displace_a_pending_good_one():
    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 0)
    sim.push_state(state(1, 2000))
    bad = state(1, 2**62)
    bad.z_m = float("nan")
    sim.push_state(bad)
    loop.poll()
    assert loop.count.rejected_states == 1 and not loop.intake.bad
    loop.tick(loop.rx_state.time_usec)
    assert sim.of("actuator")[-1][0] == 2000
    # a bad state alone is still answered (lockstep goes on), and its time is not trusted
    bad.time_usec = 4000
    sim.push_state(bad)
    loop.poll()
    loop.tick(loop.rx_state.time_usec)
    assert sim.of("actuator")[-1][0] == 4000 and loop.intake.answered_usec == 2000
    feed_tick(loop, sim, clock, 3)  # the next good state (6000 µs) is answered normally
    assert sim.of("actuator")[-1][0] == 6000


def test_realtime_holds_without_a_new_state_and_drops_superseded_states():
    loop, clock, sim, law, _ = make_loop(pacing="realtime")
    sim.push_state(state(1, 2000))
    loop.tick(None)
    clock.advance_us(2000)
    first = sim.of("actuator")[-1]
    roll_int = loop.inner.roll_int
    for _ in range(5):  # the simulator is late: nothing new
        loop.tick(None)
        clock.advance_us(2000)
    assert law.calls == 1 and loop.count.held_ticks == 5
    assert sim.of("actuator")[-5:] == [first] * 5  # the held answer, unchanged
    assert loop.inner.roll_int == roll_int
    # three states bunched in one drain: only the newest is used, two are counted as dropped
    for k in (2, 3, 4):
        sim.push_state(state(1, k * 2000))
    loop.tick(None)
    assert loop.count.superseded_states == 2 and sim.of("actuator")[-1][0] == 8000
    # the same state again (real time does not retransmit): stale, the tick holds
    sim.push_state(state(1, 8000))
    loop.tick(None)
    assert loop.count.stale_states == 1 and loop.count.held_ticks == 6


def test_gap_is_integrated_in_one_tick_sub_steps_following_time_usec():
    loop, clock, sim, law, _ = make_loop(pacing="realtime")
    times = []
    orig = law.update

    def spy(time_usec, *a):
        times.append(time_usec)
        return orig(time_usec, *a)

    law.update = spy
    sim.push_state(state(1, 10_000))
    loop.tick(None)
    sim.push_state(state(1, 30_000))  # 10 ticks later (9 states skipped)
    loop.tick(None)
    assert times == [10_000] + list(range(12_000, 30_001, 2000))
    assert loop.count.gap_states == 1 and loop.count.gap_substeps == 9
    # a long gap (under the failsafe timeout: a longer one rejoins, test_formation_integrity.py)
    # is split into at most MAX_SUBSTEPS equal steps (bounded compute)
    times.clear()
    sim.push_state(state(1, 30_000 + 180_000))
    loop.tick(None)
    assert len(times) == MAX_SUBSTEPS and times[-1] == 210_000
    assert all(b > a for a, b in zip([30_000] + times, times))
    # lockstep, one tick per state: no sub-steps
    loop2, clock2, sim2, law2, _ = make_loop()
    for k in range(20):
        feed_tick(loop2, sim2, clock2, k)
    assert loop2.count.gap_states == 0 and law2.calls == 20


def test_real_law_theta_follows_time_usec_over_a_gap():
    """θ after a 30-tick gap (one state) equals θ after the 30 states, to the first order of the
    change of the inputs over the gap (here: none, the state is held)."""
    sc = load_scenario("paper-b")

    def run(ks):
        clock = FakeClock()
        sim = FakePort()
        loop = VehicleLoop(sc, 1, clock, sim_port=sim, pacing="realtime", gc_mode="never",
                           log=lambda t: None)
        loop.start()
        st = _real_state(sc, 0, 0)
        for k in ks:
            st.time_usec = k * 2000
            sim.push_state(st)
            loop.tick(None)
            clock.advance_us(2000)
        return loop.cout.theta_rad, loop.cout.theta_dot_rad_s

    every = run(range(0, 61))
    gapped = run([0, 1, 2, 3, 60])
    assert np.isfinite(gapped).all()
    assert gapped == every  # the same sub-steps on the same held state: identical


def test_neighbour_sample_older_than_the_held_one_is_dropped():
    g = NeighbourGraph([1, 2, 3], 0, 100_000, strict=True)
    adj = np.ones((3, 3))
    nbr, valid, row = np.zeros((3, 4, 3)), np.zeros(3, dtype=bool), np.zeros(3)
    assert g.on_neighbour(neighbour(2, 1.0), 4000)
    assert not g.on_neighbour(neighbour(2, 9.0), 2000)  # a late duplicate of an older tick
    assert g.stale == 1
    g.fill(6000, adj, nbr, valid, row)
    assert nbr[1, 0, 0] == 1.0
    assert g.on_neighbour(neighbour(2, 1.0), 4000)  # the same sample again: harmless
    g.fill(8000, adj, nbr, valid, row)
    assert nbr[1, 0, 0] == 1.0 and valid[1]


def test_simulator_gate_takes_a_dropped_vehicle_back_on_its_answer_to_the_previous_tick():
    """The simulator's side (sitl.sim.LockstepGate): a vehicle dropped after the timeout is not
    waited for; its answer to the tick before the current one (it is sent each state once, the
    others answer first) makes the gate wait for it again from the next tick on."""
    from sitl.sim import LockstepGate

    now = [0]
    g = LockstepGate(2, 300, lambda: now[0], (1, 2))
    g.begin(0)
    assert g.answer(0, 0) and not g.complete
    now[0] = 301_000_000
    assert g.overdue() == [1]
    g.mark_lost(1)
    assert g.complete
    g.begin(2000)
    assert g.waiting == 1  # the dropped one is not waited for
    assert g.answer(0, 2000) and g.complete
    g.begin(4000)
    assert not g.answer(1, 0) and g.stale[1] == 1  # two ticks behind: stale, not a rejoin
    assert g.lost[1]
    assert g.answer(0, 4000) and g.complete
    g.begin(6000)
    assert g.waiting == 1
    assert not g.answer(1, 4000)  # one tick behind: taken back
    assert not g.lost[1]
    assert g.answer(0, 6000) and g.complete  # this tick it still counts as answered (held)
    g.begin(8000)
    assert g.waiting == 2  # from the next tick on it is waited for again
    assert g.answer(1, 8000) and g.answer(0, 8000) and g.complete


def test_a_re_sent_state_and_the_next_one_in_one_drain_get_one_answer_the_new_ones():
    """The simulator's last keepalive copy of a wait and the next tick's state can reach the
    firmware in one drain: the newer state supersedes the re-answer, so the firmware answers
    fewer copies than the simulator counted as sent (test_hil_faults' stopped-firmware test)."""
    from firmware_py.runtime.vehicle import STEP_TICK

    loop, clock, sim, law, _ = make_loop()
    feed_tick(loop, sim, clock, 5)
    n_answers = len(sim.of("actuator"))
    sim.push_state(state(1, 5 * 2000))  # the keepalive copy of the tick answered
    sim.push_state(state(1, 6 * 2000))  # the next tick's state, in the same drain
    loop.poll()
    assert loop.lockstep_step(timer_due=False) == STEP_TICK
    assert not loop.resend_pending and loop.count.reanswers == 0
    assert loop.count.duplicate_states == 1 and law.calls == 2
    assert [t for t, *_ in sim.of("actuator")[n_answers:]] == [12_000]
