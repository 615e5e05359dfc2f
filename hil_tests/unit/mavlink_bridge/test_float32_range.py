"""A finite value that float32 cannot hold never raises out of a send: a state or an actuator
command carrying one is refused and counted (`tx_dropped["out_of_range"]`), an NBR or FORM carries
it as ±inf, as a C autopilot's cast to float sends it, and its receiver drops it as non-finite."""
from __future__ import annotations

import math
import struct

import pytest

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from hil_tests.support.bridge_helpers import drain_pairs
from mavlink_bridge import codec, open_link

BEYOND = 1e39  # finite in float64, beyond float32's 3.4e38


def test_the_overflow_bound_is_where_struct_refuses_and_a_cast_gives_inf():
    below = math.nextafter(codec.F32_OVERFLOW, 0.0)
    assert struct.unpack("<f", struct.pack("<f", below))[0] == 3.4028234663852886e38  # FLT_MAX
    with pytest.raises(OverflowError):
        struct.pack("<f", codec.F32_OVERFLOW)
    assert codec.wire_f32(below) == below
    assert codec.wire_f32(codec.F32_OVERFLOW) == math.inf
    assert codec.wire_f32(-BEYOND) == -math.inf
    assert math.isnan(codec.wire_f32(math.nan))


@pytest.mark.parametrize("field", ["x_m", "vz_m_s", "rollspeed_rad_s"])
def test_a_state_beyond_float32_is_refused_and_counted(field):
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as link:
        s = VehicleState(1)
        setattr(s, field, BEYOND)
        assert link.send_state(s) is False
        c = link.counters
        assert c.tx_dropped["out_of_range"] == 1 and c.msgs_out == 0
        setattr(s, field, math.nextafter(codec.F32_OVERFLOW, 0.0))  # rounds to FLT_MAX: sent
        link.send_state(s)
        assert c.tx_dropped["out_of_range"] == 1 and c.msgs_out == 2


@pytest.mark.parametrize("field", ["phi_c_rad", "airspeed_c_m_s"])
def test_an_actuator_command_beyond_float32_is_refused_and_counted(field):
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as link:
        a = ActuatorCommand(1)
        setattr(a, field, -BEYOND)
        assert link.send_actuator(a) is False
        assert link.counters.tx_dropped["out_of_range"] == 1 and link.counters.msgs_out == 0


@pytest.mark.parametrize("what", ["ftilde", "theta"])
def test_an_nbr_beyond_float32_goes_as_inf_and_its_receiver_drops_it(pair, what):
    rx, tx = pair
    ns = NeighbourState(2)
    ns.time_usec, ns.valid = 2000, True
    if what == "theta":
        ns.theta_rad = BEYOND
    else:
        ns.ftilde_m_s[1] = BEYOND
    assert tx.send_neighbour(ns) is True
    got = drain_pairs(rx, lambda out: rx.counters.msgs_in >= 1)
    assert got == [] and rx.counters.dropped["non_finite"] == 1
    ns.theta_rad, ns.ftilde_m_s[1] = 1.25, 0.5  # the next one, in range, arrives
    tx.send_neighbour(ns)
    got = drain_pairs(rx, lambda out: rx.counters.msgs_in >= 2)
    assert [o.ftilde_m_s[1] for _, o in got] == [0.5]


def test_a_form_beyond_float32_goes_as_inf_and_its_receiver_drops_it(pair):
    rx, tx = pair
    t = FormationTelemetry(2)
    t.w3_norm = BEYOND  # ‖Ŵ3‖ of a law running away, still finite in float64
    assert tx.send_telemetry(t) is True
    assert drain_pairs(rx, lambda out: rx.counters.msgs_in >= 1) == []
    assert rx.counters.dropped["non_finite"] == 1


@pytest.mark.parametrize("value", [math.nan, BEYOND])
def test_the_replays_link_refuses_the_commands_the_flights_link_refused(value):
    """A re-execution compares its answers with the flight's sent ones: a command the flight's
    link refused (never logged) must not appear among the replay's either."""
    from tools.flight.replay import ReplayLink

    a = ActuatorCommand(1)
    a.time_usec, a.throttle = 2000, 0.5
    link = ReplayLink(1)
    try:
        assert link.send_actuator(a) is True and len(link.actuators) == 1
        a.gamma_c_rad = value
        assert link.send_actuator(a) is False and len(link.actuators) == 1
        with open_link("udpin:127.0.0.1:0", sysid=1, compid=1) as flight:
            assert flight.send_actuator(a) is False
    finally:
        link.close()
