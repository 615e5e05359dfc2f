"""Round trips of every struct ↔ MAVLink translation, at the limits, through real frames."""
import math
import random

import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from mavlink_bridge import codec
from mavlink_bridge.codec import f32
from mavlink_bridge.link import Link


class _Capture:
    """A real Link bound to loopback port 0 used only as a decoder via `feed` (no traffic)."""

    def __init__(self):
        self.link = Link("udpin:127.0.0.1:0", sysid=250, compid=1)
        self.got = []

    def feed(self, data):
        self.got.clear()
        self.link.feed(data, lambda m, s: self.got.append((m, s)))
        return self.got


@pytest.fixture
def cap():
    c = _Capture()
    yield c
    c.link.close()


@pytest.fixture
def tx():
    link = Link("udpin:127.0.0.1:0", sysid=7, compid=1)
    out = []
    link._transport.write = lambda data, counters: out.append(bytes(data)) or True
    link.sent = out
    yield link
    link.close()


def _state(rng, sysid=3):
    s = VehicleState(sysid)
    s.time_usec = rng.randrange(0, 2**63)
    s.x_m, s.y_m, s.z_m = (rng.uniform(-5e4, 5e4) for _ in range(3))
    s.vx_m_s, s.vy_m_s, s.vz_m_s = (rng.uniform(-100, 100) for _ in range(3))
    s.roll_rad = rng.uniform(-math.pi, math.pi)
    s.pitch_rad = rng.uniform(-math.pi / 2, math.pi / 2)
    s.yaw_rad = rng.uniform(-50, 50)  # ψ is not wrapped: it keeps the turns flown
    s.gamma_rad = rng.uniform(-0.5, 0.5)
    s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s = (rng.uniform(-3, 3) for _ in range(3))
    s.airspeed_m_s = rng.uniform(0, 300)
    s.lat_deg = rng.uniform(-90, 90)
    s.lon_deg = rng.uniform(-180, 180)
    s.alt_m = rng.uniform(-400, 20000)
    return s


def test_state_round_trip_through_a_frame_is_float32_exact(cap, tx):
    rng = random.Random(1)
    for _ in range(200):
        s = _state(rng)
        tx.sent.clear()
        assert tx.send_state(s)
        got = cap.feed(tx.sent[0])
        assert [m.get_type() for m, _ in got] == ["LOCAL_POSITION_NED_COV", "HIL_STATE_QUATERNION"]
        r = got[1][1]
        assert got[0][1] is None and isinstance(r, VehicleState)
        assert r.sysid == s.sysid and r.time_usec == s.time_usec
        for name in ("x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad",
                     "yaw_rad", "gamma_rad", "rollspeed_rad_s", "pitchspeed_rad_s",
                     "yawspeed_rad_s", "airspeed_m_s"):
            assert getattr(r, name) == f32(getattr(s, name)), name
        # lat/lon travel as degE7 int32 (≤ 0.5e-7 deg), altitude as mm
        assert abs(r.lat_deg - s.lat_deg) <= 0.51e-7
        assert abs(r.lon_deg - s.lon_deg) <= 0.51e-7
        assert abs(r.alt_m - s.alt_m) <= 0.51e-3


def test_state_quaternion_matches_euler_and_integer_fields_saturate(cap, tx):
    s = VehicleState(1)
    s.roll_rad, s.pitch_rad, s.yaw_rad = 0.3, -0.2, 2.5
    s.vx_m_s, s.vy_m_s, s.vz_m_s = 400.0, -400.0, 1.0  # beyond int16 cm/s
    s.airspeed_m_s = 599.0  # beyond uint16 cm/s
    lpnc, hsq = codec.encode_state(s)
    q = hsq.attitude_quaternion
    # the quaternion's Euler angles (ZYX, NED) are the state's
    roll = math.atan2(2 * (q[0] * q[1] + q[2] * q[3]), 1 - 2 * (q[1] ** 2 + q[2] ** 2))
    pitch = math.asin(2 * (q[0] * q[2] - q[3] * q[1]))
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    assert (roll, pitch, yaw) == pytest.approx((0.3, -0.2, 2.5), abs=1e-6)
    assert hsq.vx == 32767 and hsq.vy == -32767 and hsq.vz == -100
    assert hsq.true_airspeed == 59900
    # the float channel carries what the integers cannot
    assert (lpnc.vx, lpnc.vy) == (400.0, -400.0) and lpnc.covariance[2] == 599.0
    tx.send_state(s)
    r = cap.feed(tx.sent[-1])[1][1]
    assert r.vx_m_s == 400.0 and r.airspeed_m_s == 599.0 and r.vz_m_s == 1.0


def test_precision_at_the_limits():
    # float32 position 50 km from the origin keeps ≤ 2 mm; a path parameter of 1e5 rad keeps
    # its sub-µrad part through the two-float θ channel
    assert abs(f32(50000.123) - 50000.123) <= 2e-3
    n = NeighbourState(2)
    n.theta_rad = 123456.7890123
    m = codec.encode_neighbour(n)
    r = NeighbourState()
    assert codec.decode_into(m, r) is None
    assert abs(r.theta_rad - n.theta_rad) < 1e-8
    assert abs(f32(n.theta_rad) - n.theta_rad) > 1e-5  # float32 alone would not do


def test_pymavlink_messages_and_fast_frames_agree(tx):
    rng = random.Random(2)
    s = _state(rng)
    tx.send_state(s)
    frames = mavlink.MAVLink(None)
    got = frames.parse_buffer(tx.sent[-1])
    ref = codec.encode_state(s)
    for g, r in zip(got, ref):
        assert g.get_type() == r.get_type()
        assert g.to_dict() == r.to_dict()


def test_actuator_round_trip(cap, tx):
    rng = random.Random(3)
    for _ in range(200):
        a = ActuatorCommand(4)
        a.time_usec = rng.randrange(0, 2**64)
        a.lockstep = rng.random() < 0.5
        a.armed = rng.random() < 0.5
        a.aileron, a.elevator, a.rudder = (rng.uniform(-1, 1) for _ in range(3))
        a.throttle = rng.uniform(0, 1)
        a.phi_c_rad = rng.uniform(-math.pi, math.pi)
        a.gamma_c_rad = rng.uniform(-math.pi / 2, math.pi / 2)
        a.airspeed_c_m_s = rng.choice([0.0, rng.uniform(0.0, codec.AIRSPEED_MAX_M_S)])
        a.pwm_us = [rng.randint(800, 2200) for _ in range(8)]
        tx.sent.clear()
        tx.sysid = 4
        tx.send_actuator(a)
        got = cap.feed(tx.sent[0])
        assert [m.get_type() for m, _ in got] == ["SERVO_OUTPUT_RAW", "HIL_ACTUATOR_CONTROLS"]
        r = got[1][1]
        assert r.sysid == 4 and r.time_usec == a.time_usec
        assert (r.lockstep, r.armed) == (a.lockstep, a.armed)
        assert r.pwm_us == a.pwm_us
        for name in ("aileron", "elevator", "throttle", "rudder", "phi_c_rad", "gamma_c_rad",
                     "airspeed_c_m_s"):
            assert getattr(r, name) == f32(getattr(a, name))
        assert got[1][0].controls[6] == f32(a.airspeed_c_m_s)  # the contract's channel
        assert got[1][0].flags & 1 == a.lockstep


def test_actuator_extremes_accepted_at_the_bounds(cap, tx):
    a = ActuatorCommand(4)
    a.aileron, a.elevator, a.rudder, a.throttle = 1.0, -1.0, 1.0, 1.0
    a.phi_c_rad, a.gamma_c_rad = -3.14159, 1.5707
    a.pwm_us = [800, 2200, 1000, 2000, 800, 2200, 1500, 1500]
    tx.sysid = 4
    tx.send_actuator(a)
    got = cap.feed(tx.sent[-1])
    assert got[-1][1].pwm_us == a.pwm_us and got[-1][1].aileron == 1.0


def test_neighbour_round_trip(cap, tx):
    rng = random.Random(4)
    for _ in range(200):
        n = NeighbourState(7)
        n.time_usec = rng.randrange(0, 2**64)
        for v in (n.e_m, n.ftilde_m_s, n.edot_m_s, n.ftilde_dot_m_s2):
            v[:] = [rng.uniform(-1e4, 1e4) for _ in range(3)]
        n.theta_rad = rng.uniform(-1e6, 1e6)
        n.topology = rng.randint(0, 255)
        n.valid = rng.random() < 0.5
        tx.sent.clear()
        tx.send_neighbour(n)
        (m, r), = cap.feed(tx.sent[0])
        assert m.name == "NBR" and m.array_id == codec.NBR_LAYOUT_VERSION
        assert r.sysid == 7 and r.time_usec == n.time_usec
        for a, b in ((r.e_m, n.e_m), (r.ftilde_m_s, n.ftilde_m_s), (r.edot_m_s, n.edot_m_s),
                     (r.ftilde_dot_m_s2, n.ftilde_dot_m_s2)):
            assert a == [f32(x) for x in b]
        assert abs(r.theta_rad - n.theta_rad) <= 1e-13 * max(1.0, abs(n.theta_rad))
        assert (r.topology, r.valid) == (n.topology, n.valid)


def test_telemetry_round_trip(cap, tx):
    t = FormationTelemetry(7)
    t.time_usec = 2**64 - 1
    t.e_m, t.ftilde_m_s = [1.5, -2.25, 3e5], [0.0, -1e-30, 7.0]
    t.w3_norm, t.e_h, t.gamma_op, t.ff_share, t.controller, t.failsafe = (12.5, -0.5, 2**24, 0.25,
                                                                          2, True)
    tx.send_telemetry(t)
    (m, r), = cap.feed(tx.sent[-1])
    assert m.name == "FORM"
    assert r.time_usec == t.time_usec and r.gamma_op == 2**24 and r.controller == 2 and r.failsafe
    assert r.e_m == [f32(x) for x in t.e_m] and r.ftilde_m_s == [f32(x) for x in t.ftilde_m_s]
    assert (r.w3_norm, r.e_h, r.ff_share) == (12.5, -0.5, 0.25)


def test_decode_into_refuses_bad_values():
    n = NeighbourState(1)
    m = codec.encode_neighbour(n)
    m.data[4] = float("nan")
    assert codec.decode_into(m, NeighbourState()) == "non_finite"
    m = codec.encode_neighbour(n)
    m.data[13] = 2.5  # topology must be an integer index
    assert codec.decode_into(m, NeighbourState()) == "out_of_range"
    m = codec.encode_neighbour(n)
    m.array_id = 99
    assert codec.decode_into(m, NeighbourState()) == "bad_layout"
    a = ActuatorCommand(1)
    sor, hac = codec.encode_actuator(a)
    hac.controls[0] = 1.2  # |aileron| > 1 beyond the 5 % margin
    assert codec.decode_into(hac, ActuatorCommand()) == "out_of_range"
    hac.controls[0] = float("inf")
    assert codec.decode_into(hac, ActuatorCommand()) == "non_finite"
    sor.servo3_raw = 2300
    assert codec.decode_into(sor, ActuatorCommand()) == "out_of_range"
    for v, why in ((-1.0, "out_of_range"), (codec.AIRSPEED_MAX_M_S * 1.01, "out_of_range"),
                   (float("nan"), "non_finite")):  # the kinematic airspeed command, controls[6]
        sor, hac = codec.encode_actuator(a)
        hac.controls[6] = v
        assert codec.decode_into(hac, ActuatorCommand()) == why
    s = VehicleState(1)
    lp, hs = codec.encode_state(s)
    lp.x = float("nan")
    assert codec.decode_into(lp, VehicleState()) == "non_finite"
    lp, hs = codec.encode_state(s)
    lp.covariance[2] = -1.0  # negative airspeed
    assert codec.decode_into(lp, VehicleState()) == "out_of_range"
    target = VehicleState()
    lp, hs = codec.encode_state(s)
    hs.time_usec = 5  # no float channel of this time: incomplete
    assert codec.decode_into(lp, target) is None
    assert codec.decode_into(hs, target) == "incomplete"
    with pytest.raises(ValueError):
        s.x_m = float("nan")
        codec.encode_state(s)
    with pytest.raises(TypeError):
        codec.decode_into(hs, NeighbourState())


def test_decode_frame_equals_pymavlink_decode_for_every_common_message():
    """The link's message builder gives what pymavlink's own decoder gives, type by type."""
    import struct as st

    from mavlink_bridge.frames import PLANS, decode_frame
    rng = random.Random(5)
    ranges = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535),
              "int16_t": (-32768, 32767), "uint32_t": (0, 2**32 - 1),
              "int32_t": (-2**31, 2**31 - 1),
              "uint64_t": (0, 2**64 - 1), "int64_t": (-2**63, 2**63 - 1)}

    def one(ft):
        if ft == "float":
            return st.unpack("<f", st.pack("<f", rng.uniform(-1e3, 1e3)))[0]
        if ft == "double":
            return rng.uniform(-1e3, 1e3)
        return rng.randint(*ranges[ft])

    mav, ref = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None)
    for mid, (cls, *_rest) in PLANS.items():
        for trial in range(3):
            args = []
            for name, ft in zip(cls.fieldnames, cls.fieldtypes):
                n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
                if ft == "char":
                    args.append(b"abc"[:max(1, min(n, 3))])
                elif n:
                    args.append([one(ft) if trial else 0 for _ in range(n)])
                else:
                    args.append(one(ft) if trial else 0)
            f = bytearray(cls(*args).pack(mav))
            a = ref.decode(bytearray(f))
            b = decode_frame(f, 10, f[1], mid, f[4], f[5], f[6], f[2], f[3])
            assert a.to_dict() == b.to_dict(), cls.msgname
            assert vars(a.get_header()) == vars(b.get_header())
            assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
