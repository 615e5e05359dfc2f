"""A law whose published row runs beyond float32 while still finite in float64 (a learning law
running away before its divergence latch sees a NaN or an infinity) does not stop the firmware:
the tick answers, its NBR goes as ±inf, and the simulator's link drops that NBR as non-finite."""
from __future__ import annotations

import time

from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import VehicleLoop
from hil_tests.support.bridge_helpers import drain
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


def test_a_row_beyond_float32_is_sent_as_inf_and_the_tick_answers():
    clock = FakeClock()
    sim = open_link("udpin:127.0.0.1:0", sysid=250, compid=51)
    fw = open_link(f"udpout:127.0.0.1:{sim.local_port}", sysid=1, compid=1)
    try:
        loop = VehicleLoop(scenario(), 1, clock, sim_port=MavPort(fw, 1, "sim"),
                           pacing="lockstep", gc_mode="never", controller=RunawayLaw(clock),
                           controller_out=StandInOutput(), log=lambda text: None)
        loop.start()
        fw.send_heartbeat()  # the simulator's udpin link answers the peer it heard
        drain(sim, lambda out: any(m.get_type() == "HEARTBEAT" for m in out), 5.0)
        sim.send_state(state(1, 0))
        deadline = time.monotonic() + 5.0
        while not loop.intake.have_new_state and time.monotonic() < deadline:
            fw.wait(0.05)
            loop.poll()
        loop.lockstep_step(timer_due=False)
        assert loop.ticks == 1 and loop.count.errors == 0
        got = [m.get_type() for m in drain(
            sim, lambda out: any(m.get_type() == "HIL_ACTUATOR_CONTROLS" for m in out), 5.0)]
        assert "HIL_ACTUATOR_CONTROLS" in got and "DEBUG_FLOAT_ARRAY" not in got
        assert sim.counters.in_by_type.get("DEBUG_FLOAT_ARRAY") == 1
        assert sim.counters.dropped["non_finite"] == 1
    finally:
        fw.close()
        sim.close()
