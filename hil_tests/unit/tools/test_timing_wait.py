"""`formation timing`'s wait for the simulator's first state, on a fake clock and port: the
ticks of the wait end on started deadlines, so they count no deadline miss of their own."""
from __future__ import annotations

from firmware_py.runtime.app import Host
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.vehicle import VehicleLoop
from hil_tests.support.runtime_fakes import FakePort, StandInLaw, StandInOutput, scenario, state
from tools.cli.cmd_timing import _wait_first_state


class _Sup:
    """The supervisor's `check`, with the simulator's first state sent on the third tick."""

    def __init__(self, sim: FakePort, sysid: int) -> None:
        self.sim, self.sysid, self.checks = sim, sysid, 0

    def check(self) -> None:
        self.checks += 1
        if self.checks == 3:
            self.sim.push_state(state(self.sysid, 6000))


def test_the_wait_for_the_first_state_misses_no_deadline() -> None:
    clock = FakeClock()
    sim = FakePort()
    # as `measure` builds it: a real-time loop that nothing has started yet
    loop = VehicleLoop(scenario(), 1, clock, sim_port=sim, pacing="realtime", gc_mode="never",
                       controller=StandInLaw(clock, 0), controller_out=StandInOutput(),
                       log=lambda text: None)
    host = Host([loop], clock, "realtime")
    sup = _Sup(sim, 1)
    _wait_first_state(host, sup)
    # the state sent after the third tick is taken by the fourth, which ends the wait
    assert loop.failsafe.have_state and sup.checks == 4
    assert loop.scheduler.ticks == 4
    assert (loop.scheduler.misses, loop.scheduler.skipped) == (0, 0)
