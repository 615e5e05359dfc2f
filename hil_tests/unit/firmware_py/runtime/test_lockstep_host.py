"""The lockstep host polls a loop's ports before it ticks it: that receive path is the tick's own
rx stage, in the tick's time, as it is in real time, where the tick polls (`polled_ns`)."""
from __future__ import annotations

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
