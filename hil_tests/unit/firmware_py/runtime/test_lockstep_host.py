"""The lockstep host polls a loop's ports before it ticks it: that receive path is the tick's own
rx stage, in the tick's time, as it is in real time, where the tick polls (`polled_ns`). Its
timer tick waits for the simulator to have been quiet (LOCKSTEP_QUIET_US)."""
from __future__ import annotations

import pytest

from firmware_py.runtime.app import Host
from firmware_py.runtime.vehicle import VehicleLoop
from hil_tests.support.runtime_fakes import (
    FakeClock,
    FakePort,
    StandInLaw,
    StandInOutput,
    scenario,
    state,
)

RX_COST_US = 300  # what the fake receive path costs on the fake clock
TICKS = 5


class CostlyStatePort(FakePort):
    """A lockstep simulator: state k = 0, 1, … once state k − 1 is answered, spending RX_COST_US
    of the clock on the poll that receives it, as a real receive path spends CPU; a poll that
    finds nothing costs nothing."""

    def __init__(self, clock, sysid: int) -> None:
        super().__init__()
        self.clock, self.sysid, self.k = clock, sysid, 0

    def poll(self, loop) -> None:
        if self.k < TICKS and len(self.of("actuator")) == self.k:
            self.push_state(state(self.sysid, self.k * 2000))
            self.k += 1
            self.clock.advance_us(RX_COST_US)
        super().poll(loop)


def test_the_hosts_poll_is_in_the_ticks_rx_stage_and_its_time():
    clock = FakeClock()
    sim = CostlyStatePort(clock, 1)
    loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, pacing="lockstep", gc_mode="never",
                       controller=StandInLaw(clock), controller_out=StandInOutput(),
                       log=lambda text: None)
    Host([loop], clock, "lockstep").run(duration_s=(TICKS - 1) * 0.002, idle_exit_s=None)
    assert loop.ticks == TICKS
    rx = loop.perf["rx"]
    assert rx.events == TICKS and rx.min_ns >= RX_COST_US * 1000, rx.line()
    assert loop.perf_tick.min_ns >= RX_COST_US * 1000, loop.perf_tick.line()


POLL_COST_US = 1000  # the fake clock's step per poll of QuietingStatePort


class QuietingStatePort(FakePort):
    """A lockstep simulator that answers-and-steps for TICKS states, then falls silent (stalled
    or gone); every poll moves the fake clock on by POLL_COST_US, so that waiting makes time."""

    def __init__(self, clock, sysid: int) -> None:
        super().__init__()
        self.clock, self.sysid, self.k = clock, sysid, 0

    def poll(self, loop) -> None:
        self.clock.advance_us(POLL_COST_US)
        if self.k < TICKS and len(self.of("actuator")) == self.k:
            self.push_state(state(self.sysid, self.k * 2000))
            self.k += 1
        super().poll(loop)


@pytest.mark.parametrize("failsafe_timeout_us", [None, 5000])
def test_a_lockstep_timer_tick_comes_only_once_the_simulator_has_been_quiet(failsafe_timeout_us):
    """The host's timer tick (failsafe clock, GCS stage) is for a simulator gone quiet: none in
    the LOCKSTEP_QUIET_US after a tick on a state (or the failsafe's timeout, when shorter), then
    one per tick; the failsafe still starts."""
    from firmware_py.runtime.app import LOCKSTEP_QUIET_US

    clock = FakeClock()
    sim = QuietingStatePort(clock, 1)
    loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, pacing="lockstep", gc_mode="never",
                       controller=StandInLaw(clock), controller_out=StandInOutput(),
                       log=lambda text: None)
    ticks = []  # (fake µs at the tick's start, a timer tick?)
    tick = loop.tick

    def recorded(time_usec=None, timer=False, polled_ns=None):
        ticks.append((clock.now_ns() // 1000, timer))
        return tick(time_usec, timer=timer, polled_ns=polled_ns)

    loop.tick = recorded
    if failsafe_timeout_us is not None:
        loop.failsafe.timeout_us = failsafe_timeout_us  # as FW_FS_TMO_MS would set it
    timeout_us = loop.failsafe.timeout_us
    quiet_us = min(LOCKSTEP_QUIET_US, timeout_us)
    Host([loop], clock, "lockstep").run(idle_exit_s=(timeout_us + 20_000) / 1e6)
    on_state = [t for t, timer in ticks if not timer]
    assert len(on_state) == TICKS, ticks
    last = on_state[-1]
    timers = [t for t, timer in ticks if timer and t > last]
    assert timers, ticks
    assert timers[0] - last >= quiet_us, (last, timers[:3])
    assert timers[0] - last <= quiet_us + 2 * POLL_COST_US, (last, timers[:3])
    gaps = {b - a for a, b in zip(timers, timers[1:])}
    assert gaps == {loop.tick_us}, gaps  # then one per tick
    # the silence is long enough for the failsafe, and it starts once
    assert loop.failsafe.entries == 1
    between_states = [t for t, timer in ticks if timer and on_state[0] < t < last]
    assert between_states == [], between_states
