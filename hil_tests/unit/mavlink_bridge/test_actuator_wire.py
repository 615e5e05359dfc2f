"""The actuator answer's encode (`link.actuator_wire`, `codec.actuator_payloads`), rewritten for
the per-tick send path (2026-12-18), is byte for byte the one before: the servo outputs rounded
with ties to even and held in uint16's range, the seven command values packed as float32. And
servo outputs that are not finite are refused and counted as a command's are (before, a NaN
servo output raised ValueError out of the send)."""
from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from firmware_py.base.structs import ActuatorCommand
from mavlink_bridge import codec, open_link
from mavlink_bridge.link import actuator_wire

_SOR_HEAD = struct.Struct("<IHHHHHHHH")
_HAC = struct.Struct("<QQ16fB")


def _reference(a: ActuatorCommand):
    """The encode as it was written before (867f5ab): a refusal reason or the two payloads."""
    xs = (a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad,
          a.airspeed_c_m_s)
    if any(x != x or x in (float("inf"), float("-inf")) for x in xs):
        return "non_finite"
    try:
        sor = _SOR_HEAD.pack(a.time_usec & 0xFFFFFFFF,
                             *[min(max(round(v), 0), 65535) for v in a.pwm_us[:8]])
        sor += bytes(codec._SOR.size - _SOR_HEAD.size)
        hac = _HAC.pack(a.time_usec, codec.FLAG_LOCKSTEP if a.lockstep else 0, *xs,
                        *(0.0,) * 9, codec.MODE_HIL | (codec.MODE_ARMED if a.armed else 0))
    except OverflowError:
        return "out_of_range"
    return sor, hac


def _pwm_value(rng: random.Random):
    kind = rng.randrange(6)
    if kind == 0:
        return rng.randrange(1000, 2001)  # what the inner loop writes
    if kind == 1:
        return rng.randrange(-5, 3) + rng.choice((0.5, -0.5, 0.0))  # ties at and below 0
    if kind == 2:
        return 65535 + rng.randrange(-3, 4) + rng.choice((0.5, 0.25, 0.0))  # ties at the top
    if kind == 3:
        return rng.uniform(-1e6, 1e6)
    if kind == 4:
        return np.float64(rng.uniform(900.0, 2100.0))
    return rng.randrange(-10**6, 10**6)


def test_the_encode_is_the_one_before_byte_for_byte():
    rng = random.Random(20261218)
    specials = (0.0, -0.0, 1e-300, 3.4e38, -3.4e38, 1e39, -1e39, math.nan, math.inf, -math.inf)
    for k in range(20_000):
        a = ActuatorCommand(1 + k % 250)
        a.time_usec = rng.choice((0, 2000 * k, 2**32 + 7, 2**64 - 1))
        a.lockstep, a.armed = rng.random() < 0.5, rng.random() < 0.5
        a.aileron, a.elevator, a.throttle, a.rudder = (rng.uniform(-1.2, 1.2) for _ in range(4))
        a.phi_c_rad, a.gamma_c_rad = rng.uniform(-1, 1), rng.uniform(-0.3, 0.3)
        a.airspeed_c_m_s = rng.uniform(0.0, 40.0)
        if k % 7 == 0:
            setattr(a, rng.choice(("aileron", "throttle", "gamma_c_rad", "airspeed_c_m_s")),
                    rng.choice(specials))
        a.pwm_us = [_pwm_value(rng) for _ in range(8)]
        if k % 2:
            a.pwm_us = np.array(a.pwm_us, dtype=float)
        assert actuator_wire(a) == _reference(a), (k, a)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_non_finite_servo_output_is_refused_and_counted(value):
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1) as link:
        a = ActuatorCommand(1)
        a.pwm_us[5] = value
        assert actuator_wire(a) == "non_finite"
        assert link.send_actuator(a) is False
        assert link.counters.tx_dropped["non_finite"] == 1 and link.counters.msgs_out == 0
        a.pwm_us[5] = 1500
        assert link.send_actuator(a) is True and link.counters.msgs_out == 2


def test_an_integer_servo_output_beyond_a_double_is_refused_as_out_of_range():
    a = ActuatorCommand(1)
    a.pwm_us[0] = 10**400  # an int no float holds: refused, never raised out of the send
    assert actuator_wire(a) == "out_of_range"
    a.pwm_us[0] = 70_000  # beyond uint16 but representable: held at 65535, as before
    sor, _ = actuator_wire(a)
    assert _SOR_HEAD.unpack_from(sor)[1] == 65535
