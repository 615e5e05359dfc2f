"""The compiled scan of a datagram (rx_kernel.py) against the Python receive path it replaced, back
to back: the same datagrams into two scanners, one with `rx_kernel` on and one off, and after every
datagram the same counters, the same messages handed over (ids, header, frame bytes, the struct's
every field) and the same tlog records.

The datagrams are the project's own per-tick frames (states, answers, NBR, FORM) and others
(HEARTBEAT, PARAM_SET, STATUSTEXT, MAVLink 1), with their payloads changed and their CRC made good
again (so that the value checks decide: NaN, ±inf, bounds and just past them, an int32 minimum,
bad layouts, random bytes), then damaged as a link damages them (a flipped byte, cut short, junk
before or after, a frame twice, an unknown id, bad incompat flags), several frames to a datagram.
"""
from __future__ import annotations

import math
import random
import struct

import numpy as np
import pytest

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from hil_tests.support.bridge_helpers import TlogRecorder
from mavlink_bridge import codec
from mavlink_bridge.counters import Counters
from mavlink_bridge.frames import CRC_EXTRA, crc_with_extra
from mavlink_bridge.link import Link
from mavlink_bridge.scanner import FrameScanner

DATAGRAMS = 8000
SPECIALS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 1e30, -1e30, 3.4e38,
            math.pi + 1e-3, math.pi / 2 + 1e-3, 1.05, -0.05, 600.0, 255.0, 255.5, 0.5, 1e-45)
INT_SPECIALS = (-2**31, 2**31 - 1, 900000000, 900000001, -1800000001, 0)


def _snapshot(obj):
    if obj is None:
        return None
    out = []
    for name in type(obj).__slots__:
        v = getattr(obj, name)
        v = tuple(v) if isinstance(v, list) else v
        out.append(repr(v))  # repr: NaN equals NaN, -0.0 differs from 0.0, types show
    return tuple(out)


def _sent_frames() -> list[bytes]:
    """One of each kind of frame the project sends, from three senders, in MAVLink 2 and 1."""
    frames: list[bytes] = []
    for sysid in (1, 2, 77):
        link = Link("udpin:127.0.0.1:0", sysid=sysid, compid=1 if sysid != 77 else 51)
        link._transport.write = lambda data, c: frames.append(bytes(data)) or True
        try:
            s = VehicleState(sysid)
            s.time_usec, s.x_m, s.y_m, s.z_m, s.airspeed_m_s = 4000, 12.5, -3.25, 500.0, 30.0
            s.roll_rad, s.pitch_rad, s.yaw_rad, s.gamma_rad = 0.2, -0.05, 7.0, 0.01
            s.lat_deg, s.lon_deg, s.alt_m, s.vx_m_s, s.vz_m_s = 47.4, 8.5, 500.0, 29.0, -1.0
            link.send_state(s)
            a = ActuatorCommand(sysid)
            a.time_usec, a.aileron, a.throttle, a.phi_c_rad, a.airspeed_c_m_s = 4000, 0.3, 0.6, \
                0.5, 30.0
            a.pwm_us[:4] = [1600, 1500, 1700, 1400]
            link.send_actuator(a)
            n = NeighbourState(sysid)
            n.time_usec, n.theta_rad, n.topology = 4000, 1234.5678, 2
            n.e_m[:] = [0.5, -0.25, 0.125]
            link.send_neighbour(n)
            t = FormationTelemetry(sysid)
            t.time_usec, t.w3_norm, t.gamma_op = 4000, 2.5, 3
            link.send_telemetry(t)
            link.send_heartbeat()
            link.send(link.mav.param_set_encode(1, 1, b"FORM_K2", 0.5, 9))
            link.send(link.mav.statustext_encode(6, b"hello"))
            link.mav.WIRE_PROTOCOL_VERSION = "1.0"
        finally:
            link.close()
    frames = [f for d in frames for f in _split(d)]
    # MAVLink 1 copies of the ids below 256 (the receive path takes both)
    for f in list(frames):
        msgid = f[7] | (f[8] << 8) | (f[9] << 16)
        if f[0] == 0xFD and msgid < 256:
            body = bytes((f[1], f[4], f[5], f[6], msgid)) + f[10:10 + f[1]]
            frames.append(b"\xfe" + body + struct.pack("<H", crc_with_extra(body,
                                                                            CRC_EXTRA[msgid])))
    return frames


def _split(datagram: bytes) -> list[bytes]:
    """The MAVLink 2 frames of one of our (unsigned, undamaged) datagrams."""
    out, i = [], 0
    while i < len(datagram):
        n = 10 + datagram[i + 1] + 2
        out.append(datagram[i:i + n])
        i += n
    return out


def _recrc(f: bytearray) -> bytearray:
    """The frame's CRC made good again after its payload changed."""
    hdr = 10 if f[0] == 0xFD else 6
    msgid = (f[7] | (f[8] << 8) | (f[9] << 16)) if hdr == 10 else f[5]
    end = hdr + f[1]
    f[end:end + 2] = struct.pack("<H", crc_with_extra(bytes(f[1:end]), CRC_EXTRA[msgid]))
    return f


def _change_values(rng: random.Random, f: bytes) -> bytes:
    """A payload value changed (a float or int32 at a 4-byte slot, a byte, or random bytes),
    the CRC made good: the value checks decide."""
    g = bytearray(f)
    hdr = 10 if g[0] == 0xFD else 6
    plen = g[1]
    op = rng.randrange(4)
    if op == 0 and plen >= 8:
        at = hdr + 4 * rng.randrange(plen // 4)
        g[at:at + 4] = struct.pack("<f", f32(rng.choice(SPECIALS)))
    elif op == 1 and plen >= 8:
        at = hdr + 4 * rng.randrange(plen // 4)
        g[at:at + 4] = struct.pack("<i", rng.choice(INT_SPECIALS))
    elif op == 2 and plen:
        g[hdr + rng.randrange(plen)] = rng.randrange(256)
    else:
        for _ in range(rng.randrange(1, 4)):
            if plen:
                g[hdr + rng.randrange(plen)] = rng.randrange(256)
    return bytes(_recrc(g))


def f32(x: float) -> float:
    try:
        return struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


def _f32_beside(x: float) -> tuple:
    """The float32 values nearest `x` strictly below and strictly above it."""
    y = np.float32(x)
    below = y if y < x else np.nextafter(y, np.float32(-np.inf))
    above = y if y > x else np.nextafter(y, np.float32(np.inf))
    return float(below), float(above)


def _bounds(lo, hi) -> tuple:
    vals = [math.nan, math.inf, -math.inf, 0.0]
    for b in (lo, hi):
        if b is not None:
            vals += [*_f32_beside(b), f32(b)]
    return tuple(vals)


# the checked fields of the fast path's messages: (msgid, payload offset, format, values that sit
# on either side of each receive bound (docs/mavlink.md), NaN and ±inf)
S, PH, PI = codec.SURFACE_LIMIT, codec.PITCH_LIMIT_RAD, codec.PHI_C_LIMIT_RAD
FIELDS = (
    *[(64, off, "<f", _bounds(None, None)) for off in (8, 12, 16, 20, 24, 28, 64)],
    (64, 44, "<f", (1.0, 2.0, 0.0, math.nan)),  # layout version
    (64, 48, "<f", _bounds(-PH, PH)), (64, 52, "<f", _bounds(0.0, codec.AIRSPEED_MAX_M_S)),
    (64, 56, "<f", _bounds(-codec.ROLL_LIMIT_RAD, codec.ROLL_LIMIT_RAD)),
    (64, 60, "<f", _bounds(-PH, PH)), (64, 68, "<f", (0.0, 255.0, 256.0, -1.0, 1.5, math.nan)),
    *[(115, off, "<f", _bounds(None, None) + (0.5, 0.9995, 1.0005)) for off in (8, 12, 16, 20)],
    *[(115, off, "<f", _bounds(None, None)) for off in (24, 28, 32)],
    (115, 36, "<i", (-2**31, -900000001, -900000000, 900000000, 900000001, 2**31 - 1)),
    (115, 40, "<i", (-2**31, -1800000001, 1800000000, 1800000001, 2**31 - 1)),
    *[(93, 16 + 4 * k, "<f", _bounds(-b, b)) for k, b in ((0, S), (1, S), (3, S), (4, PI),
                                                           (5, codec.GAMMA_C_LIMIT_RAD))],
    (93, 24, "<f", _bounds(codec.THROTTLE_MIN, codec.THROTTLE_MAX)),
    (93, 40, "<f", _bounds(0.0, codec.AIRSPEED_MAX_M_S)),
    (93, 80, "<B", (0, 128, 127, 255)), (93, 8, "<Q", (0, 1, 2, 2**64 - 1)),
    *[(36, 4 + 2 * k, "<H", (0, 799, 800, 2200, 2201, 65535)) for k in range(8)],
    (350, 8, "<H", (0, 1, 2)), *[(350, 20 + 4 * k, "<f", _bounds(None, None)) for k in range(16)],
    (350, 72, "<f", (0.0, 255.0, 256.0, -1.0, 2.5, math.nan)),
    (350, 76, "<f", (0.0, 1.0, 0.5, 2.0, -0.0, math.nan)),
)


def _set_field(rng: random.Random, f: bytes) -> bytes:
    """One checked field set to a value beside its bound; the payload untrimmed as far as the
    field, the CRC made good."""
    g = bytearray(f)
    if g[0] != 0xFD:
        return f
    msgid = g[7] | (g[8] << 8) | (g[9] << 16)
    fields = [x for x in FIELDS if x[0] == msgid]
    if not fields:
        return f
    _, off, fmt, values = rng.choice(fields)
    raw = struct.pack(fmt, rng.choice(values))
    plen = g[1]
    payload = g[10:10 + plen] + bytes(max(0, off + len(raw) - plen))
    payload[off:off + len(raw)] = raw
    out = bytearray((0xFD, len(payload))) + g[2:10] + payload + b"\0\0"
    return bytes(_recrc(out))


def _damage(rng: random.Random, f: bytes) -> bytes:
    op = rng.randrange(12)
    if op == 0:  # a flipped byte anywhere (the CRC then fails, or the header breaks)
        g = bytearray(f)
        g[rng.randrange(len(g))] ^= 1 << rng.randrange(8)
        return bytes(g)
    if op == 1:
        return f[:rng.randrange(1, len(f))]  # cut short
    if op == 2:
        return bytes(rng.choice((0x00, 0x41, 0x7F)) for _ in range(rng.randrange(1, 5))) + f
    if op == 3:
        return f + f  # twice
    if op == 4 and f[0] == 0xFD:  # an id the dialect lacks
        g = bytearray(f)
        g[7:10] = (60000).to_bytes(3, "little")
        return bytes(g)
    if op == 5 and f[0] == 0xFD:  # incompat flags other than the signature bit
        g = bytearray(f)
        g[2] = rng.choice((0x02, 0x80))
        return bytes(g)
    return f


def _datagrams(seed: int, count: int):
    rng = random.Random(seed)
    sent = _sent_frames()
    for _ in range(count):
        frames = []
        for _ in range(rng.randrange(1, 6)):
            f = rng.choice(sent)
            if rng.random() < 0.5:
                f = _change_values(rng, f) if rng.random() < 0.3 else _set_field(rng, f)
            if rng.random() < 0.3:
                f = _damage(rng, f)
            frames.append(f)
        yield b"".join(frames)


def _pair(**options):
    out = []
    for on in (True, False):
        rec = TlogRecorder()
        sc = FrameScanner(Counters(), tlog=rec, **options)
        sc.rx_kernel = on
        out.append((sc, rec))
    return out


@pytest.mark.parametrize("options", [{}, {"allowed_sysids": {1, 2}, "peer_sysids": {1}},
                                     {"fast_rx": False}],
                         ids=["open", "allowed-and-peers", "pymavlink-decode"])
def test_the_compiled_scan_delivers_and_counts_what_the_python_path_does(options):
    fast_rx = options.pop("fast_rx", True)
    (on, rec_on), (off, rec_off) = _pair(**options)
    on.fast_rx = off.fast_rx = fast_rx
    got_on: list = []
    got_off: list = []

    def handler(out):
        def h(msg, obj):
            mid = msg.get_msgId()
            out.append((mid, msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq(),
                        msg.name if mid == codec.MSG_DEBUG_FLOAT_ARRAY else None,
                        bytes(msg.get_msgbuf()), type(obj).__name__, _snapshot(obj)))
        return h

    h_on, h_off = handler(got_on), handler(got_off)
    delivered = 0
    for k, data in enumerate(_datagrams(seed=11 + len(options), count=DATAGRAMS)):
        n_on, n_off = on.feed(data, h_on), off.feed(data, h_off)
        assert (n_on, got_on) == (n_off, got_off), f"datagram {k}: {data.hex()}"
        assert on.counters.as_dict() == off.counters.as_dict(), f"datagram {k}: {data.hex()}"
        assert rec_on.frames == rec_off.frames, f"datagram {k}"
        delivered += n_on
        got_on.clear()
        got_off.clear()
    c = on.counters
    # the corpus reached every outcome (a generator that stopped producing one would show here)
    assert delivered > DATAGRAMS
    assert c.crc_errors and c.truncated and c.parse_errors and c.junk_bytes and c.unknown_msgid
    if fast_rx:
        for reason in ("non_finite", "out_of_range", "bad_layout", "incomplete"):
            assert c.dropped[reason] > 0, reason
    if "allowed_sysids" in options:
        assert c.dropped["unknown_sender"] > 0 and c.seq_gaps_forwarded > 0
    # the kernel logged the datagrams of per-tick frames only as blocks (the same frames, in the
    # same order, as the Python path's one by one: compared above), and the rest frame by frame;
    # with fast_rx off no frame is a per-tick one to it
    assert not rec_off.stamps_us
    if fast_rx:
        assert rec_on.stamps_us and len(rec_on.stamps_us) < len(rec_on.frames)
    else:
        assert not rec_on.stamps_us


def test_a_latitude_of_int32_minimum_is_refused_as_out_of_range():
    """abs() of int32's minimum overflows in 32 bits: the compiled check widens it first."""
    link = Link("udpin:127.0.0.1:0", sysid=1, compid=51)
    frames: list = []
    link._transport.write = lambda data, c: frames.append(bytes(data)) or True
    try:
        s = VehicleState(1)
        s.time_usec, s.airspeed_m_s, s.z_m = 2000, 30.0, 500.0
        link.send_state(s)
    finally:
        link.close()
    g = bytearray(frames[0])
    hsq = g.index(b"\xfd", 1)  # the second frame: HIL_STATE_QUATERNION
    at = hsq + 10 + 36  # lat, int32
    g[at:at + 4] = struct.pack("<i", -2**31)
    g[hsq:] = _recrc(g[hsq:])
    rx = FrameScanner(Counters())
    assert rx.rx_kernel and rx.feed(bytes(g)) == 1  # the float channel only
    assert rx.counters.dropped["out_of_range"] == 1


@pytest.mark.parametrize("kernel,fast_rx", [(True, True), (False, True), (False, False)],
                         ids=["compiled", "python", "pymavlink-decode"])
def test_the_neighbour_sink_gets_what_the_handler_would(kernel, fast_rx):
    """With a neighbour sink (the firmware's), each accepted NBR goes to it as (sysid,
    time_usec, valid, row) instead of to the handler, in the order they came (the compiled path:
    a datagram's rows at once, before its other messages), and nothing else changes: the other
    messages and their order, the counters, the delivered counts and the tlog."""
    runs = []
    for sink in (False, True):
        rec = TlogRecorder()
        sc = FrameScanner(Counters(), tlog=rec)
        sc.rx_kernel, sc.fast_rx = kernel, fast_rx
        rows: list = []
        others: list = []
        calls: list = []

        def h(msg, obj, rows=rows, others=others):
            if type(obj) is NeighbourState:
                rows.append((obj.sysid, obj.time_usec, obj.valid, repr((
                    *obj.e_m, *obj.ftilde_m_s, *obj.edot_m_s, *obj.ftilde_dot_m_s2,
                    obj.theta_rad))))
            else:
                others.append((msg.get_msgId(), bytes(msg.get_msgbuf()), _snapshot(obj)))

        def to_sink(count, sysids, times_us, valid, vals, rows=rows, calls=calls):
            calls.append(count)
            for r in range(count):
                rows.append((int(sysids[r]), int(times_us[r]) % (1 << 64), bool(valid[r]),
                             repr(tuple(vals[r].tolist()))))

        if sink:
            sc.neighbour_sink = to_sink
        delivered = [sc.feed(d, h) for d in _datagrams(seed=5, count=3000)]
        runs.append((rows, others, delivered, sc.counters.as_dict(), rec.frames, calls))
    (plain, sunk) = runs
    assert plain[:5] == sunk[:5]
    assert len(plain[0]) > 100 and len(plain[1]) > 100  # both kinds of delivery were exercised
    calls = sunk[5]
    assert sum(calls) == len(plain[0]) and not plain[5]
    if kernel:
        assert len(calls) < len(plain[0])  # a datagram's rows in one call
    else:
        assert set(calls) == {1}


def test_allowed_and_peer_sysids_set_after_construction_reach_the_compiled_admission():
    """The compiled admission reads the sender sets as byte masks: a set given later, or an id
    no MAVLink system has, must decide as the Python path's set test does."""
    sent = _sent_frames()
    data = b"".join(sent)
    senders = {f[5] if f[0] == 0xFD else f[3] for f in sent}
    assert len(senders) > 1
    keep = min(senders)
    (on, _), (off, _) = _pair()
    for sc in (on, off):
        sc.allowed_sysids = {keep, 999, -1}
        sc.peer_sysids = frozenset()
    for _ in range(3):  # a second pass: every sequence gap counted as forwarded
        assert on.feed(data) == off.feed(data)
        assert on.counters.as_dict() == off.counters.as_dict()
    assert on.counters.dropped["unknown_sender"] > 0 and on.counters.msgs_in > 0
    for sc in (on, off):
        sc.allowed_sysids = None
        sc.peer_sysids = None
    assert on.feed(data) == off.feed(data)
    assert on.counters.as_dict() == off.counters.as_dict()
