"""A law whose published row runs beyond float32 while still finite in float64 (a learning law
running away before its divergence latch sees a NaN or an infinity) does not stop the firmware:
the tick answers, its NBR goes as ±inf, and the simulator's link drops that NBR as non-finite."""
from __future__ import annotations

import time

from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import VehicleLoop
from hil_tests.support.runtime_fakes import (
    FakeClock,
    StandInLaw,
    StandInOutput,
    scenario,
    state,
)
from mavlink_bridge import open_link


class RunawayLaw(StandInLaw):
    def publish_into(self, row) -> None:
        row[...] = 1e39


def _wait(link, pred, out, timeout_s=5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        link.wait(0.05)
        link.poll(lambda m, s: out.append(m.get_type()))


def test_a_row_beyond_float32_is_sent_as_inf_and_the_tick_answers():
    clock = FakeClock()
    sim = open_link("udpin:127.0.0.1:0", sysid=250, compid=51)
    fw = open_link(f"udpout:127.0.0.1:{sim.local_port}", sysid=1, compid=1)
    try:
        loop = VehicleLoop(scenario(), 1, clock, sim_port=MavPort(fw, 1, "sim"),
                           pacing="lockstep", gc_mode="never", controller=RunawayLaw(clock),
                           controller_out=StandInOutput(), log=lambda text: None)
        loop.start()
        got: list = []
        fw.send_heartbeat()  # the simulator's udpin link answers the peer it heard
        _wait(sim, lambda: "HEARTBEAT" in got, got)
        sim.send_state(state(1, 0))
        deadline = time.monotonic() + 5.0
        while not loop.intake.have_new_state and time.monotonic() < deadline:
            fw.wait(0.05)
            loop.poll()
        loop.lockstep_step(timer_due=False)
        assert loop.ticks == 1 and loop.count.errors == 0
        _wait(sim, lambda: "HIL_ACTUATOR_CONTROLS" in got, got)
        assert "HIL_ACTUATOR_CONTROLS" in got and "DEBUG_FLOAT_ARRAY" not in got
        assert sim.counters.in_by_type.get("DEBUG_FLOAT_ARRAY") == 1
        assert sim.counters.dropped["non_finite"] == 1
    finally:
        fw.close()
        sim.close()
