"""The real-time schedule's phase against the simulator's states (runtime/phase.py)."""
from __future__ import annotations

from firmware_py.runtime import phase
from firmware_py.runtime.app import Host
from hil_tests.support.runtime_fakes import FakePort, make_loop, state

TICK_NS = 2_000_000


class TimedSim(FakePort):
    """A simulator port whose states arrive at given times of the fake clock."""

    def __init__(self, clock) -> None:
        super().__init__()
        self.clock = clock
        self.timed: list = []  # (arrival_ns, state), in arrival order

    def poll(self, loop, max_datagrams=None) -> None:
        now = self.clock.t_ns
        while self.timed and self.timed[0][0] <= now:
            self.push_state(self.timed.pop(0)[1])
        super().poll(loop)


def _flight(offset_ns: int, jitter_ns: int, n_states: int):
    """A real-time loop on the fake clock; state k arrives at the schedule's start + k ticks +
    `offset_ns`, ±`jitter_ns` on alternate states. Returns (host, loop)."""
    loop, clock, _, _, _ = make_loop(law_cost_ns=100_000, pacing="realtime")
    sim = TimedSim(clock)
    loop.ports[0] = loop.sim_port = sim  # the same list is the loop's telemetry ports
    host = Host([loop], clock, "realtime")
    host.start_realtime()
    t0 = loop.scheduler.start_ns
    for k in range(1, n_states + 1):
        j = jitter_ns if k % 2 else -jitter_ns
        sim.timed.append((t0 + k * TICK_NS + offset_ns + j, state(1, k * 2000)))
    return host, loop


def test_states_arriving_at_the_wake_up_move_the_schedule_half_a_tick_once():
    """States landing ±30 µs around the wake-up: every other tick has two and the next none.
    Within the first window the schedule moves half a tick; then every tick has one state."""
    w = phase.WINDOW_TICKS
    host, loop = _flight(0, 30_000, 6 * w)
    host.run_ticks(w + 1)
    c = loop.count
    assert loop.scheduler.shifts == 1 and loop.scheduler.misses == 0
    assert c.held_ticks >= phase.STRADDLE_TICKS // 2
    held, superseded = c.held_ticks, c.superseded_states
    host.run_ticks(4 * w)
    assert (c.held_ticks, c.superseded_states) == (held, superseded)
    assert loop.scheduler.shifts == 1 and loop.scheduler.misses == 0
    acts = [a[0] for a in loop.sim_port.of("actuator")]
    assert acts[-4 * w:] == sorted(set(acts[-4 * w:]))  # a new state answered every tick


def test_states_arriving_mid_window_leave_the_schedule_where_it_is():
    host, loop = _flight(TICK_NS // 2, 30_000, 3 * phase.WINDOW_TICKS + 10)
    host.run_ticks(3 * phase.WINDOW_TICKS)
    assert loop.scheduler.shifts == 0
    assert loop.count.held_ticks == 0 and loop.count.superseded_states == 0


def test_a_simulator_that_stays_late_moves_the_schedule_at_most_once_per_interval():
    """No phase cures a simulator that sends a state only every other tick: held ticks go on,
    and the schedule moves once per MIN_TICKS_BETWEEN at most."""
    loop, clock, _, _, _ = make_loop(law_cost_ns=100_000, pacing="realtime")
    sim = TimedSim(clock)
    loop.ports[0] = loop.sim_port = sim
    host = Host([loop], clock, "realtime")
    host.start_realtime()
    t0 = loop.scheduler.start_ns
    n = 2 * phase.MIN_TICKS_BETWEEN + phase.WINDOW_TICKS
    for k in range(1, n, 2):
        sim.timed.append((t0 + k * TICK_NS + TICK_NS // 2, state(1, k * 2000)))
    host.run_ticks(n)
    assert loop.count.held_ticks > n // 3
    assert 1 <= loop.scheduler.shifts <= n // phase.MIN_TICKS_BETWEEN + 1
