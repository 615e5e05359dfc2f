"""The link's fast path for the per-tick messages against pymavlink's classes, frame for frame.

A link decodes HIL_STATE_QUATERNION, LOCAL_POSITION_NED_COV, HIL_ACTUATOR_CONTROLS,
SERVO_OUTPUT_RAW and DEBUG_FLOAT_ARRAY with its own struct unpack (`Link.fast_rx`, on by default);
with `fast_rx = False` every message goes through pymavlink's message classes and codec's
message-based checks. Both must give the same counters, the same structs, the same drops and the
same messages, on random field values (valid, out of range, NaN/Inf, trimmed zero tails), and
the send path must produce pymavlink's bytes exactly.
"""
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from mavlink_bridge import Router, codec
from mavlink_bridge.frames import FastMessage
from mavlink_bridge.link import Link

f32s = st.floats(width=32)  # NaN and ±Inf included
small = st.one_of(st.floats(-4.0, 4.0, width=32), f32s, st.just(0.0))
u8, u16, i16 = st.integers(0, 255), st.integers(0, 65535), st.integers(-32768, 32767)
i32, u64 = st.integers(-2**31, 2**31 - 1), st.integers(0, 2**64 - 1)


@pytest.fixture(scope="module")
def pair():
    fast = Link("udpin:127.0.0.1:0", sysid=250, compid=1)
    slow = Link("udpin:127.0.0.1:0", sysid=250, compid=1)
    slow.fast_rx = False
    yield fast, slow
    fast.close()
    slow.close()


def _r(obj):
    """Every slot of a struct (repr: NaN equals NaN; not every struct has a __repr__)."""
    if obj is None:
        return "None"
    return repr((type(obj).__name__,) + tuple(getattr(obj, n) for n in type(obj).__slots__))


def _snapshot(link):
    return repr((link.counters.as_dict(),
                 sorted((k, _r(v)) for k, v in link.states.items()),
                 sorted((k, _r(v)) for k, v in link.actuators.items()),
                 sorted((k, _r(v)) for k, v in link.neighbours.items()),
                 sorted((k, _r(v)) for k, v in link.telemetry.items())))


def _feed(link, data):
    got = []
    link.feed(data, lambda m, o: got.append(
        (m.get_type(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(),
         repr(sorted(m.to_dict().items())), bytes(m.get_msgbuf()), _r(o))))
    return got


def _same(pair, data):
    fast, slow = pair
    a, b = _feed(fast, data), _feed(slow, data)
    assert a == b
    assert _snapshot(fast) == _snapshot(slow)
    return a


def _mav(sysid=1, compid=1):
    return mavlink.MAVLink(None, sysid, compid)


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sysid=u8, t=st.integers(0, 2**40), xyz=st.lists(small, min_size=9, max_size=9),
       cov=st.lists(small, min_size=7, max_size=7), layout=st.sampled_from([1.0, 1.0, 2.0]),
       q=st.lists(small, min_size=4, max_size=4), rates=st.lists(small, min_size=3, max_size=3),
       ll=st.lists(i32, min_size=3, max_size=3), v=st.lists(i16, min_size=3, max_size=3),
       same_time=st.booleans(), unit_q=st.booleans())
def test_state_pair_decodes_identically(pair, sysid, t, xyz, cov, layout, q, rates, ll, v,
                                        same_time, unit_q):
    if unit_q:
        q = [1.0, 0.0, 0.0, 0.0]
    if sysid % 3 == 0:  # in-range sysid slot, as the simulator sends
        cov[6] = float(sysid)
    mav = _mav(sysid)
    lp = mav.local_position_ned_cov_encode(t, 0, *xyz, [layout] + cov[1:] + [0.0] * 38)
    hs = mav.hil_state_quaternion_encode(t if same_time else t + 1, q, *rates, *ll, *v, 0, 0,
                                         0, 0, 0)
    _same(pair, bytes(lp.pack(mav)) + bytes(hs.pack(mav)))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sysid=u8, t=u64, flags=st.integers(0, 3), mode=u8,
       ctl=st.lists(st.one_of(st.floats(-1.125, 1.125, width=32), f32s), min_size=6, max_size=6),
       pwm=st.lists(st.one_of(st.integers(700, 2300), u16), min_size=8, max_size=8))
def test_actuator_pair_decodes_identically(pair, sysid, t, flags, mode, ctl, pwm):
    mav = _mav(sysid)
    so = mav.servo_output_raw_encode(t & 0xFFFFFFFF, 0, *pwm)
    ha = mav.hil_actuator_controls_encode(t, ctl + [0.0] * 10, mode, flags)
    _same(pair, bytes(so.pack(mav)) + bytes(ha.pack(mav)))


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sysid=u8, t=u64, array_id=st.sampled_from([0, 1, 1, 1, 2]),
       name=st.sampled_from([b"NBR", b"FORM", b"NBR\x00x", b"NB", b"\xffBR", b"OTHER"]),
       data=st.lists(st.one_of(st.floats(-3.0, 3.0, width=32), f32s,
                               st.sampled_from([0.0, 1.0, 2.0, 3.0])), min_size=16, max_size=16))
def test_debug_float_array_decodes_identically(pair, sysid, t, array_id, name, data):
    mav = _mav(sysid)
    m = mav.debug_float_array_encode(t, name, array_id, data + [0.0] * 42)
    _same(pair, bytes(m.pack(mav)))


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sysid=u8, t=st.integers(0, 2**40), cov_tail=st.lists(small, min_size=38, max_size=38),
       data_tail=st.lists(small, min_size=42, max_size=42), nbr=st.booleans())
def test_the_tails_the_decoders_do_not_read_change_nothing(pair, sysid, t, cov_tail, data_tail,
                                                           nbr):
    """The fast path unpacks only the leading fields of LOCAL_POSITION_NED_COV (to covariance[6])
    and DEBUG_FLOAT_ARRAY (to data[15]) (frames.DECODE_UNPACK): whatever their tails hold (NaN,
    Inf, any value; this project sends zeros), the fast and pymavlink paths agree."""
    mav = _mav(sysid)
    lp = mav.local_position_ned_cov_encode(t, 0, *([1.0] * 9),
                                           [1.0, 0.01, 25.0, 0.1, 0.02, 1.5, float(sysid)]
                                           + cov_tail)
    hs = mav.hil_state_quaternion_encode(t, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                         0, 0, 0, 0)
    m = mav.debug_float_array_encode(t, b"NBR" if nbr else b"FORM", 1,
                                     [0.5] * 13 + [1.0, 1.0, 0.0] + data_tail)
    _same(pair, bytes(lp.pack(mav)) + bytes(hs.pack(mav)) + bytes(m.pack(mav)))


def test_the_leading_layouts_are_prefixes_of_pymavlinks():
    from mavlink_bridge import frames

    for mid in (64, 350):
        lead, full = frames.DECODE_UNPACK[mid], frames.FAST_UNPACK[mid]
        assert lead[2] < full[2]
        payload = bytes(range(256))[:full[2]]
        head = lead[1](payload[:lead[2]])
        assert head == full[1](payload)[:len(head)]
    with pytest.raises(ValueError, match="not a prefix"):
        frames._leading(64, "<Q9f7d")


def test_trimmed_zero_payloads_decode_identically(pair):
    """All-zero tails are trimmed by MAVLink 2 (a one-byte payload at the extreme): the fast
    path pads them back before unpacking."""
    mav = _mav(3)
    frames = [
        mav.local_position_ned_cov_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, [1.0] + [0.0] * 44),
        mav.hil_state_quaternion_encode(0, [1.0, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                        0),
        mav.hil_actuator_controls_encode(0, [0.0] * 16, 0, 0),
        mav.servo_output_raw_encode(0, 0, *([0] * 8)),
        mav.servo_output_raw_encode(7, 0, 1500, 1500, 1000, 1500, 1500, 1500, 1500, 1500),
        mav.debug_float_array_encode(0, b"NBR", 1, [0.0] * 58),
        mav.debug_float_array_encode(0, b"", 0, [0.0] * 58),
    ]
    data = b"".join(bytes(m.pack(mav)) for m in frames)
    sizes = [m.unpacker.size for m in frames]
    lens, i = [], 0
    while i < len(data):
        lens.append(data[i + 1])
        i += 12 + data[i + 1]
    assert all(n < s for n, s in zip(lens, sizes))  # every payload was trimmed
    got = _same(pair, data)
    assert len(got) >= 5


def test_fast_path_rejects_a_bad_crc(pair):
    fast, _ = pair
    s = VehicleState(9)
    s.time_usec, s.airspeed_m_s = 1000, 20.0
    lp, hs = codec.encode_state(s)
    mav = _mav(9)
    good = bytes(lp.pack(mav)) + bytes(hs.pack(mav))
    before = fast.counters.crc_errors
    bad = bytearray(good)
    bad[-2] ^= 0x01  # the HIL_STATE_QUATERNION's CRC
    got = _same(pair, bytes(bad))  # the slow link sees the same frames: counters stay equal
    assert [g[0] for g in got] == ["LOCAL_POSITION_NED_COV"]  # the state is never completed
    assert fast.counters.crc_errors == before + 1
    bad2 = bytearray(good)
    bad2[20] ^= 0x40  # a payload byte of LOCAL_POSITION_NED_COV
    _same(pair, bytes(bad2))
    assert fast.counters.crc_errors == before + 2


def test_fast_message_accessors_and_lazy_fields(pair):
    fast, _ = pair
    mav = _mav(4, 7)
    m = mav.local_position_ned_cov_encode(5, 0, 1, 2, 3, 4, 5, 6, 0, 0, 0,
                                          [1.0, 0.1, 20.0, 0.0, 0.0, 0.5, 4.0] + [0.0] * 38)
    h = mav.hil_state_quaternion_encode(5, [1.0, 0, 0, 0], 0, 0, 0, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0)
    n = mav.debug_float_array_encode(5, b"NBR", 1, [0.0] * 14 + [1.0] + [0.0] * 43)
    got = []
    data = bytes(m.pack(mav)) + bytes(h.pack(mav)) + bytes(n.pack(mav))
    fast.feed(data, lambda msg, o: got.append((msg, o)))
    ref = mavlink.MAVLink(None).parse_buffer(data)  # pymavlink's own parse of the same bytes
    assert [type(g[0]) for g in got] == [FastMessage] * 3
    (lpm, _), (hsm, st_), (nbm, nb) = got
    assert lpm.get_type() == "LOCAL_POSITION_NED_COV" and lpm.get_srcComponent() == 7
    assert lpm.covariance[2] == pytest.approx(20.0) and lpm.x == 1.0  # built on demand
    assert hsm.lat == 1 and st_.sysid == 4 and st_.z_m == -3.0
    assert nbm.name == "NBR" and nb.valid and nbm.get_srcSystem() == 4
    assert lpm == ref[0] and not (lpm != ref[0]) and hsm == ref[1]  # pymavlink's equality
    assert lpm != ref[1] and str(nbm) == str(ref[2])


def test_router_forwards_fast_messages_unchanged():
    """The simulator forwards neighbour states (fast-path messages): same bytes out, and the
    forwarding itself does not need the pymavlink object."""
    a = Link("udpin:127.0.0.1:0", sysid=250, compid=1)
    b = Link("udpin:127.0.0.1:0", sysid=250, compid=1)
    queued = []
    b._queue = lambda frame, mid, flush: queued.append((bytes(frame), mid))
    r = Router()
    try:
        r.add_link(a)
        r.add_link(b)
        mav = _mav(2)
        frame = bytes(mav.debug_float_array_encode(1, b"NBR", 1, [0.0] * 14 + [1.0] + [0.0] * 43)
                      .pack(mav))
        msgs = []
        a.feed(frame, lambda m, o: msgs.append(m))
        assert r.route(a, msgs[0]) == 1
        assert queued == [(frame, 350)]
        assert msgs[0]._full is None  # routed from the header and frame alone
    finally:
        r.close()
        a.close()
        b.close()


def test_signing_link_does_not_use_the_fast_path():
    key = bytes(range(32))
    tx = Link("udpin:127.0.0.1:0", sysid=5, compid=1, signing_key=key)
    rx = Link("udpin:127.0.0.1:0", sysid=250, compid=1, signing_key=key)
    out = []
    tx._transport.write = lambda data, c: out.append(bytes(data)) or True
    try:
        s = VehicleState(5)
        s.time_usec, s.airspeed_m_s = 77, 20.0
        tx.send_state(s)
        got = []
        rx.feed(out[-1], lambda m, o: got.append(m))
        assert len(got) == 2 and all(m._signed for m in got)
        assert not any(isinstance(m, FastMessage) for m in got)
    finally:
        tx.close()
        rx.close()


# -- send side: byte-identical to pymavlink's pack -----------------------------------------------

def _tx(sysid):
    link = Link("udpin:127.0.0.1:0", sysid=sysid, compid=1)
    out = []
    link._transport.write = lambda data, c: out.append(bytes(data)) or True
    return link, out


def _pymavlink_bytes(msgs, sysid, seq0):
    mav = _mav(sysid)
    mav.seq = seq0
    b = b""
    for m in msgs:
        b += bytes(m.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return b


big = st.floats(-1e6, 1e6)


@settings(max_examples=300, deadline=None)
@given(sysid=u8, t=st.integers(0, 2**63), vals=st.lists(big, min_size=17, max_size=17),
       angles=st.lists(st.floats(-7.0, 7.0), min_size=3, max_size=3),
       zeros=st.lists(st.booleans(), min_size=17, max_size=17))
def test_state_frames_are_pymavlinks_bytes(sysid, t, vals, angles, zeros):
    link, out = _tx(sysid)
    try:
        s = VehicleState(sysid)
        s.time_usec = t
        names = [n for n in VehicleState.__slots__[2:]
                 if n not in ("roll_rad", "pitch_rad", "yaw_rad")]
        for n, x, z in zip(names, vals, zeros):
            setattr(s, n, 0.0 if z else x)
        s.roll_rad, s.pitch_rad, s.yaw_rad = angles
        link.mav.seq = t & 0xFF
        assert link.send_state(s)
        assert out[-1] == _pymavlink_bytes(codec.encode_state(s), sysid, t & 0xFF)
    finally:
        link.close()


@settings(max_examples=200, deadline=None)
@given(sysid=u8, t=u64, ctl=st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6),
       pwm=st.lists(st.one_of(st.integers(0, 70000), st.floats(-10.0, 70000.0)), min_size=8,
                    max_size=8), armed=st.booleans(), lockstep=st.booleans())
def test_actuator_frames_are_pymavlinks_bytes(sysid, t, ctl, pwm, armed, lockstep):
    link, out = _tx(sysid)
    try:
        a = ActuatorCommand(sysid)
        a.time_usec, a.armed, a.lockstep, a.pwm_us = t, armed, lockstep, list(pwm)
        a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad = ctl
        link.mav.seq = 17
        assert link.send_actuator(a)
        assert out[-1] == _pymavlink_bytes(codec.encode_actuator(a), sysid, 17)
    finally:
        link.close()


@settings(max_examples=200, deadline=None)
@given(sysid=u8, t=u64, vals=st.lists(st.one_of(big, st.just(0.0)), min_size=18, max_size=18),
       theta=st.one_of(st.floats(-1e4, 1e4), st.just(0.0)), topology=st.integers(0, 255),
       flag=st.booleans(), gamma_op=st.integers(0, 1000), controller=st.integers(0, 2))
def test_neighbour_and_telemetry_frames_are_pymavlinks_bytes(sysid, t, vals, theta, topology,
                                                             flag, gamma_op, controller):
    """NBR and FORM are packed without their zero data tails (codec._NBR_HEAD, _FORM_HEAD):
    the frames are those of pymavlink's pack of the full 58-float message, zeros and all."""
    link, out = _tx(sysid)
    try:
        n = NeighbourState(sysid)
        n.time_usec, n.theta_rad, n.topology, n.valid = t, theta, topology, flag
        n.e_m, n.ftilde_m_s, n.edot_m_s, n.ftilde_dot_m_s2 = (vals[k:k + 3] for k in (0, 3, 6, 9))
        link.mav.seq = 5
        assert link.send_neighbour(n)
        assert out[-1] == _pymavlink_bytes([codec.encode_neighbour(n)], sysid, 5)
        tl = FormationTelemetry(sysid)
        tl.time_usec, tl.e_m, tl.ftilde_m_s = t, vals[12:15], vals[15:18]
        tl.w3_norm, tl.e_h, tl.ff_share = abs(vals[0]), vals[1], vals[2]
        tl.gamma_op, tl.controller, tl.failsafe = gamma_op, controller, flag
        link.mav.seq = 6
        assert link.send_telemetry(tl)
        assert out[-1] == _pymavlink_bytes([codec.encode_telemetry(tl)], sysid, 6)
        # the message pymavlink builds of it is the full one: 58 floats, the tail zero
        assert len(codec.encode_neighbour(n).data) == 58 == len(codec.encode_telemetry(tl).data)
    finally:
        link.close()


def test_non_finite_state_is_not_sent_and_huge_finite_is():
    link, out = _tx(1)
    try:
        s = VehicleState(1)
        s.x_m = math.nan
        assert not link.send_state(s) and link.counters.tx_dropped["non_finite"] == 1
        s.x_m, s.y_m = math.inf, -math.inf
        assert not link.send_state(s) and link.counters.tx_dropped["non_finite"] == 2
        s.x_m, s.y_m, s.lat_deg = 1e308, 1e308, 1.0  # the sum overflows; every value is finite
        # float32 cannot carry it: refused and counted (it raised out of the send before)
        assert not link.send_state(s) and link.counters.tx_dropped["out_of_range"] == 1
        s.x_m, s.y_m = 3e38, 3e38
        assert link.send_state(s) and out
    finally:
        link.close()


def test_our_frames_parse_in_pymavlink_and_mavutil_tlog(tmp_path):
    """pymavlink's own parser and mavutil's tlog reader accept what the fast send path wrote."""
    path = tmp_path / "fast.tlog"
    link = Link("udpin:127.0.0.1:0", sysid=3, compid=1, tlog_path=path)
    out = []
    link._transport.write = lambda data, c: out.append(bytes(data)) or True
    s, a, n = VehicleState(3), ActuatorCommand(3), NeighbourState(3)
    s.time_usec, s.airspeed_m_s, s.z_m, s.lat_deg, s.yaw_rad = 12345, 21.5, 100.0, 47.0, 1.0
    a.time_usec, a.throttle = 12345, 0.6
    n.time_usec, n.valid, n.theta_rad = 12345, True, 1234.5678
    for _ in range(5):
        link.send_state(s)
        link.send_actuator(a)
        link.send_neighbour(n)
    link.close()
    pm = mavlink.MAVLink(None)
    msgs = pm.parse_buffer(b"".join(out))
    assert [m.get_type() for m in msgs[:5]] == ["LOCAL_POSITION_NED_COV", "HIL_STATE_QUATERNION",
                                                "SERVO_OUTPUT_RAW", "HIL_ACTUATOR_CONTROLS",
                                                "DEBUG_FLOAT_ARRAY"]
    assert len(msgs) == 25 and pm.total_receive_errors == 0
    assert msgs[1].time_usec == 12345 and msgs[0].covariance[2] == pytest.approx(21.5)
    mlog = mavutil.mavlink_connection(str(path))
    seen = []
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        seen.append(m.get_type())
    mlog.close()
    assert seen.count("HIL_STATE_QUATERNION") == 5 and seen.count("DEBUG_FLOAT_ARRAY") == 5
    assert struct.unpack("<f", struct.pack("<f", msgs[4].data[12]))[0] == msgs[4].data[12]
