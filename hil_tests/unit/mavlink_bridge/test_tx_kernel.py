"""The compiled state send (tx_kernel.py) against the Python send path it stands in for, back to
back: the same states sent by two links, one with `fast_tx` on and one off, and after every state
the same datagram bytes, counters, sequence number and tlog frames.

The states are random (positions to ±1e6 m, angles past ±2π, rates, airspeeds, geodetic values,
each field sometimes one of the values the encode rounds, clamps or cannot hold: ties of round(),
the int16, int32 and uint16 bounds and just past them, float32's largest value and past it,
±0.0, tiny subnormals), sent alone or after other frames already batched (the simulator's NBR).
"""
from __future__ import annotations

import math
import random
import struct

import pytest

from firmware_py.base.structs import ActuatorCommand, NeighbourState, VehicleState
from hil_tests.support.bridge_helpers import TlogRecorder
from mavlink_bridge.link import Link

STATES = 20000
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
SPECIALS = (0.0, -0.0, 0.005, -0.005, 0.015, 0.025, 327.665, 327.675, -327.675, 327.67, 655.35,
            655.355, 655.365, -0.004999, 1e-45, -1e-45, 1e-300, F32_MAX, -F32_MAX,
            F32_MAX * (1 + 2**-25), F32_MAX * (1 + 2**-23), 1e39, -1e39, 214.74836475,
            214.74836465, -214.74836485, 3.4e38, math.pi, -math.pi, 7.0, 1e6, -1e6)
GEO = (90.0, -90.0, 180.0, -180.0, 214.7483647, 214.74836475, -214.7483648, -214.74836485, 1e10,
       -1e10, 0.00000005, 0.00000015, 2147483.647, 2147483.6475, -2147483.6485)


def _links():
    out = []
    for fast in (True, False):
        link = Link("udpin:127.0.0.1:0", sysid=250, compid=51)
        sent: list = []
        link._transport.write = lambda data, counters, sent=sent: sent.append(bytes(data)) or True
        link._tlog = TlogRecorder()
        link.fast_tx = fast
        out.append((link, sent))
    return out


def _same_sends_then_cleared(one, other, k) -> None:
    """The two (link, datagrams sent) sent the same datagrams, counted the same, reached the
    same seq and logged the same frames (send `k`); the datagrams and frames are then cleared
    for the next send."""
    (a, sent_a), (b, sent_b) = one, other
    assert sent_a == sent_b, k
    assert a.counters.as_dict() == b.counters.as_dict(), k
    assert a.mav.seq == b.mav.seq, k
    assert a._tlog.frames == b._tlog.frames, k
    sent_a.clear()
    sent_b.clear()
    a._tlog.frames.clear()
    b._tlog.frames.clear()


def _value(rng, scale, specials=SPECIALS):
    r = rng.random()
    if r < 0.25:
        return rng.choice(specials)
    if r < 0.3:
        return float(rng.randrange(-3, 4))
    return rng.uniform(-scale, scale)


def _state(rng) -> VehicleState:
    s = VehicleState(rng.choice((1, 2, 7, 255, 0)))
    s.time_usec = rng.choice((0, 2000, rng.randrange(0, 1 << 40), (1 << 63) - 1, 1 << 63))
    for name, scale in (("x_m", 1e6), ("y_m", 1e6), ("z_m", 1e4), ("vx_m_s", 400.0),
                        ("vy_m_s", 400.0), ("vz_m_s", 400.0), ("roll_rad", 7.0),
                        ("pitch_rad", 7.0), ("yaw_rad", 50.0), ("gamma_rad", 2.0),
                        ("rollspeed_rad_s", 20.0), ("pitchspeed_rad_s", 20.0),
                        ("yawspeed_rad_s", 20.0), ("airspeed_m_s", 700.0)):
        setattr(s, name, _value(rng, scale))
    s.lat_deg = _value(rng, 90.0, GEO)
    s.lon_deg = _value(rng, 180.0, GEO)
    s.alt_m = _value(rng, 1e4, GEO)
    return s


def test_the_compiled_state_send_is_the_python_send_byte_for_byte():
    (fast, sent_fast), (slow, sent_slow) = _links()
    rng = random.Random(2026)
    refused = batched = 0
    ns = NeighbourState(3)
    compiled = []
    kernel_send = fast._send_state_compiled
    fast._send_state_compiled = lambda *a: compiled.append(kernel_send(*a)) or compiled[-1]
    try:
        for k in range(STATES):
            s = _state(rng)
            if rng.random() < 0.3:  # the simulator batches the routed NBR ahead of the state
                batched += 1
                for link in (fast, slow):
                    link.send_neighbour(ns, flush=False)
            try:
                r_slow = slow.send_state(s)
            except (OverflowError, struct.error) as e:  # a time_usec struct cannot pack
                with pytest.raises(type(e)):
                    fast.send_state(s)
                slow._out.clear()
                fast._out.clear()
                continue
            r_fast = fast.send_state(s)
            assert r_fast == r_slow, k
            refused += not r_slow
            _same_sends_then_cleared((fast, sent_fast), (slow, sent_slow), k)
    finally:
        fast.close()
        slow.close()
    # every outcome was reached: refusals (float32 overflow), batches, plain sends
    assert refused > 100 and batched > 1000
    assert compiled.count(True) > STATES // 2 and 0 < compiled.count(False) <= refused
    assert fast.counters.tx_dropped["out_of_range"] == refused


def test_a_state_the_compiled_send_cannot_take_goes_the_python_way():
    """A signing link, a time_usec of another type or beyond int64, a sysid no MAVLink system
    has: the Python path, whose result (frames or refusal) stands."""
    (fast, sent_fast), (slow, sent_slow) = _links()
    try:
        for t, sid in ((2.5e6, 1), ((1 << 63) + 5, 1), (2000, 300), (2000, -1)):
            s = VehicleState(sid)
            s.time_usec, s.airspeed_m_s = t, 30.0
            outcomes = []
            for link in (fast, slow):
                try:
                    outcomes.append(link.send_state(s))
                except (OverflowError, struct.error) as e:
                    outcomes.append(type(e))
                link._out.clear()
            assert outcomes[0] == outcomes[1]
        assert sent_fast == sent_slow
        assert fast._state_scratch is None  # the kernel was not asked
    finally:
        fast.close()
        slow.close()


# -- the answer: NBR, SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS (Link.send_answer) ------------------

ANSWERS = 20000
PWM_SPECIALS = (1000, 1500, 2000, 0, 65535, 65536, -1, 1499.5, 1500.5, 0.4999, -0.5, 65535.5,
                65535.49, 1e300, -1e300, 2**53 + 1, 10**20, 1234.567)


def _neighbour(rng) -> NeighbourState:
    n = NeighbourState(rng.choice((1, 2, 7)))
    n.time_usec = rng.choice((0, 2000, rng.randrange(0, 1 << 40), (1 << 63) - 1))
    for name in ("e_m", "ftilde_m_s", "edot_m_s", "ftilde_dot_m_s2"):
        setattr(n, name, [_nbr_value(rng) for _ in range(3)])
    n.theta_rad = rng.choice((_value(rng, 1e4), rng.uniform(-1e9, 1e9), math.nan, math.inf,
                              1e39, F32_MAX, rng.uniform(0, 30)))
    n.topology = rng.choice((0, 1, 2, 7))
    n.valid = rng.random() < 0.8
    return n


def _nbr_value(rng):
    r = rng.random()
    if r < 0.02:
        return rng.choice((math.nan, math.inf, -math.inf))
    if r < 0.04:
        return rng.choice((1e39, -1e39, F32_MAX * (1 + 2**-23)))  # the overflow branch
    return _value(rng, 1e3)


def _command(rng) -> ActuatorCommand:
    a = ActuatorCommand(rng.choice((1, 2)))
    a.time_usec = rng.choice((0, 2000, rng.randrange(0, 1 << 40), (1 << 63) - 1))
    a.lockstep = rng.random() < 0.7
    a.armed = rng.random() < 0.8
    for name, scale in (("aileron", 1.0), ("elevator", 1.0), ("throttle", 1.0),
                        ("rudder", 1.0), ("phi_c_rad", 1.0), ("gamma_c_rad", 1.0),
                        ("airspeed_c_m_s", 40.0)):
        r = rng.random()
        v = (rng.choice((1e39, -1e39, math.nan, math.inf, F32_MAX, F32_MAX * (1 + 2**-23)))
             if r < 0.01 else _value(rng, scale))
        setattr(a, name, v)
    a.pwm_us = [rng.choice(PWM_SPECIALS) if rng.random() < 0.1 else rng.randrange(1000, 2001)
                for _ in range(8)]
    if rng.random() < 0.005:
        a.pwm_us[rng.randrange(8)] = rng.choice((math.nan, 10**400))  # refused: non-finite, range
    return a


def test_the_compiled_answer_send_is_the_python_send_byte_for_byte():
    """send_answer through the kernel against send_neighbour + send_actuator (send_answer with
    fast_tx off): the same datagrams, counters, seq and tlog frames after every answer, with and
    without a command, after other frames already batched (a GCS message)."""
    (fast, sent_fast), (slow, sent_slow) = _links()
    rng = random.Random(2027)
    compiled = []
    kernel_send = fast._send_answer_compiled
    fast._send_answer_compiled = lambda *a: compiled.append(kernel_send(*a)) or compiled[-1]
    refused = alone = batched = 0
    try:
        for k in range(ANSWERS):
            n = _neighbour(rng)
            a = None if rng.random() < 0.1 else _command(rng)
            alone += a is None
            if rng.random() < 0.2:
                batched += 1
                for link in (fast, slow):
                    link.send_neighbour(NeighbourState(9), flush=False)
            r_slow = slow.send_answer(n, a)
            r_fast = fast.send_answer(n, a)
            assert r_fast == r_slow, k
            refused += not r_slow
            assert fast._out == slow._out, k  # what waits for the next datagram, too
            _same_sends_then_cleared((fast, sent_fast), (slow, sent_slow), k)
            if rng.random() < 0.5:  # compared with the next answer's datagrams
                fast.flush()
                slow.flush()
    finally:
        fast.close()
        slow.close()
    # every outcome was reached: refusals of each kind, NBR alone, batches, plain answers
    assert refused > 50 and alone > 1000 and batched > 2000
    assert compiled.count(True) > ANSWERS // 2 and compiled.count(False) >= refused
    drops = fast.counters.tx_dropped
    assert drops["non_finite"] > 10 and drops["out_of_range"] > 10
    assert drops["non_finite"] + drops["out_of_range"] == refused


def test_the_python_answer_path_is_the_two_sends_it_stands_for():
    """With fast_tx off, send_answer is send_neighbour(flush=False) then send_actuator: the
    reference the test above holds the kernel to is the firmware's old pair of calls."""
    (one, sent_one), (two, sent_two) = _links()
    rng = random.Random(5)
    one.fast_tx = False
    try:
        for _ in range(500):
            n, a = _neighbour(rng), _command(rng)
            assert one.send_answer(n, a) == (two.send_neighbour(n, flush=False)
                                             and two.send_actuator(a))
            assert sent_one == sent_two and one._tlog.frames == two._tlog.frames
    finally:
        one.close()
        two.close()


def test_an_answer_the_compiled_send_cannot_take_goes_the_python_way():
    """A time_usec of another type or beyond int64, or a batch too full for the kernel's frames:
    the Python path, whose result (frames, refusal or exception) stands."""
    (fast, sent_fast), (slow, sent_slow) = _links()
    try:
        for t_nbr, t_act in ((2.5e6, 2000), (2000, 2.5e6), ((1 << 63) + 5, 2000),
                             (2000, (1 << 63) + 5), (-1, 2000), (2000, -1)):
            n, a = NeighbourState(1), ActuatorCommand(1)
            n.time_usec, a.time_usec = t_nbr, t_act
            outcomes = []
            for link in (fast, slow):
                try:
                    outcomes.append(link.send_answer(n, a))
                except (OverflowError, struct.error, TypeError) as e:  # what the codec raises
                    outcomes.append(type(e))
                link._out.clear()
            assert outcomes[0] == outcomes[1], (t_nbr, t_act)
        assert sent_fast == sent_slow
        assert fast._answer_scratch is None  # the kernel was not asked
        sent_fast.clear()
        sent_slow.clear()
        for link in (fast, slow):  # nearly a full datagram batched already
            link._out += bytes(link._max_dgram - 100)
            link.send_answer(NeighbourState(1), ActuatorCommand(1))
        assert sent_fast == sent_slow and len(sent_fast) == 2  # flushed before the answer
        assert fast._answer_scratch is None
    finally:
        fast.close()
        slow.close()
