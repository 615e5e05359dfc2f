"""What a real MavPort counts of its inputs, and that the firmware's report carries it: the state's
two frames are one state (not one state and one ignored message), a message of a kind the
firmware does not use is `ignored_messages`, a state of another system id `foreign_states`."""
from __future__ import annotations

import time

from firmware_py.base.structs import VehicleState
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import VehicleLoop
from firmware_py.scenario import load_scenario
from mavlink_bridge.link import Link


def _state(sysid: int, k: int) -> VehicleState:
    st = VehicleState(sysid)
    st.time_usec = k * 2000
    st.x_m, st.y_m, st.z_m = 0.0, 30.0 * k * 0.002, -100.0
    st.airspeed_m_s = 20.0
    return st


def _drain(loop, port, want_states: int, deadline_s: float = 2.0) -> None:
    t_end = time.monotonic() + deadline_s
    while loop.count.states < want_states:
        assert time.monotonic() < t_end, f"{loop.count.states} of {want_states} states arrived"
        port.link.wait(0.05)
        port.poll(loop)


def test_states_are_not_ignored_and_other_messages_are_counted():
    sc = load_scenario("jsbsim-a")
    fw_link = Link("udpin:127.0.0.1:0", sysid=1, compid=1)
    sim = Link(f"udpout:127.0.0.1:{fw_link.local_port}", sysid=1, compid=51)
    stranger = Link(f"udpout:127.0.0.1:{fw_link.local_port}", sysid=5, compid=51)
    try:
        port = MavPort(fw_link, 1, "sim")
        loop = VehicleLoop(sc, 1, FakeClock(), sim_port=port, gc_mode="never",
                           log=lambda t: None)
        for k in range(3):
            sim.send_state(_state(1, k))  # HIL_STATE_QUATERNION + LOCAL_POSITION_NED_COV
        _drain(loop, port, 3)
        assert loop.counters.value("ignored_messages") == 0
        assert loop.counters.value("foreign_states") == 0

        sim.send_heartbeat()  # the firmware does not use the simulator's heartbeat
        stranger.send_state(_state(5, 3))  # vehicle 5's state on vehicle 1's link
        sim.send_state(_state(1, 4))
        _drain(loop, port, 4)
        assert loop.counters.value("ignored_messages") == 1
        assert loop.counters.value("foreign_states") == 1
        assert loop.counters.values()["ignored_messages"] == 1  # in the JSON and text reports
    finally:
        for ln in (fw_link, sim, stranger):
            ln.close()
