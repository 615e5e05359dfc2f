"""Hypothesis fuzz of the receive path: drawn frames, drawn mutations, exact outcome of each one.

Every example is a batch of 40–80 frames of the message types the project uses (the per-tick ones
the link's fast path decodes: LOCAL_POSITION_NED_COV, HIL_STATE_QUATERNION, HIL_ACTUATOR_CONTROLS,
SERVO_OUTPUT_RAW, DEBUG_FLOAT_ARRAY "NBR" / "FORM"; and HEARTBEAT, PARAM_*, COMMAND_LONG,
COMMAND_ACK, STATUSTEXT, other DEBUG_FLOAT_ARRAY names through pymavlink's classes). Field values
are drawn by hypothesis: float32-exact values inside the receive bounds (must come out exactly),
NaN / ±inf in a checked field (`non_finite`), finite values outside a bound (`out_of_range`), an
unknown layout version (`bad_layout`), a state half without its float channel (`incomplete`).
Each frame is packed by pymavlink (MAVLink 2, or MAVLink 1 for ids < 256), from an allowed or a
stranger system id, then changed by a drawn operation: none, one byte of seq/sysid/compid/payload
/CRC xor-ed with a drawn mask, a wrong CRC, cut short, a junk prefix or suffix (no magic byte in
it), sent twice, its id replaced by one the dialect lacks, or (alone in its datagram) a byte of
magic / length / incompat flags / message id changed. Consecutive frames are concatenated into one
datagram as drawn (a cut frame ends its datagram).

The model below knows each case's outcome by construction (the reason a value is refused is the
one the generator put in, not what codec computes), so after each datagram every counter's change
is checked exactly (`crc_errors`, `truncated`, `parse_errors`, `junk_bytes`, `unknown_msgid`,
`msgs_in`, every `dropped` reason, `seq_gaps` = 0: junk, duplicates and refused frames must not
look like loss), and every delivered message is compared with the values encoded (the typed
struct for the per-tick messages, every field of the others); a datagram whose header was damaged
must deliver nothing and count at least one rejection. No exception may leave the link.

Path: `Link.feed`, the function a UDP datagram goes through after `recvfrom_into` (so each
datagram's counter change is checked on its own, and no socket round trip per datagram is added
to hypothesis's cost); `test_hypothesis_fuzz_over_a_real_socket` sends the same kind of batches
(no damaged headers) through a real loopback socket into `Link.poll` and checks each batch's
totals and messages, and
`test_hypothesis_fuzz_signed_link` drives a signing link (bad signature byte, wrong key, unsigned,
replayed frame → `bad_signature`; a good signed frame → delivered, values exact).

Size: hypothesis draws 600–800 frames/s on the shared 2-core VM (measured: 109,457 frames in
187 s; 10,857 in 14–17 s), so `test_hypothesis_fuzz_100k_frames` (≥ 100,000 frames) is marked
`slow` (run with `-m slow`); the default set runs `test_hypothesis_fuzz_receive_path` (≥ 10,000
frames). Each counts the frames it fed and fails below its figure. Float arrays are
drawn as one byte string of float32 bit patterns (one hypothesis choice instead of one per float)
and a mutation's parameters as one integer: per-field draws were about 3× slower. Every
strategy is built once, at import or through a cache (a strategy built inside a composite is
validated again on every draw), and `_bad_slot` draws with its caller's `draw`: the 100k test
took 146 s against 161 s before (109,684 and 109,924 frames, one after the other, 2026-12-18;
the rest is hypothesis's own cost per choice).
derandomize=True: the same examples on every run (reproducible CI); a failure is shrunk to a
small batch as usual.
"""
from __future__ import annotations

import functools
import math
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge import open_link
from mavlink_bridge.frames import CRC_EXTRA
from mavlink_bridge.signing import signing_timestamp_now

ALLOWED = (1, 2, 3)
STRANGERS = (77, 200)
N_DEFAULT = 300  # examples of the default-set test (≈ 34 frames each)
N_SLOW = 3100  # examples of the 100k test
NAN, INF = float("nan"), float("inf")
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
# the documented receive bounds (docs/mavlink.md), written here, not read from codec
ROLL_LIM = math.pi + 1e-3
PITCH_LIM = math.pi / 2 + 1e-3
UNKNOWN_IDS = [i for i in range(1000, 60000) if i not in CRC_EXTRA]

# strategies built once (a strategy made inside a composite is re-validated on every draw)
_I = functools.lru_cache(maxsize=None)(st.integers)
_S = functools.lru_cache(maxsize=None)(st.sampled_from)
_BOOL = st.booleans()
FINITE32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
_EXP_MASK = 0x7F800000


def _finite_f32s(b):
    """float32 values of drawn bit patterns; NaN/inf patterns get their exponent's top bit cleared
    (a finite value): every finite bit pattern, subnormals and ±0 included, can come out."""
    u = struct.unpack(f"<{len(b) // 4}I", b)
    u = [x & ~0x40000000 if x & _EXP_MASK == _EXP_MASK else x for x in u]
    return list(struct.unpack(f"<{len(u)}f", struct.pack(f"<{len(u)}I", *u)))


@functools.lru_cache(maxsize=None)
def finite32_array(n):
    """`n` finite float32 values in one drawn byte string: one hypothesis choice instead of n
    (a per-float draw made 100,000 frames take minutes)."""
    return st.binary(min_size=4 * n, max_size=4 * n).map(_finite_f32s)


@functools.lru_cache(maxsize=None)
def any32_array(n):
    """`n` float32 values of any bit pattern: NaN, ±inf, subnormals."""
    return st.binary(min_size=4 * n, max_size=4 * n).map(
        lambda b: list(struct.unpack(f"<{n}f", b)))
NON_FINITE = _S((NAN, INF, -INF))
U64 = _I(0, 2**64 - 1)
NAME_CHARS = st.text("ABCDEFGHIJKLMNOPQRSTUVWXYZ_0123456789", min_size=1, max_size=16)
_PWM8 = st.lists(_I(800, 2200), min_size=8, max_size=8)
_PWM_BAD = st.one_of(_S((799, 2201)), _I(700, 799), _I(2201, 2300), _I(0, 799), _I(2201, 65535))
_LAT_BAD = st.one_of(_I(900000001, 2**31 - 1), _I(-2**31, -900000001))
_BYTES10 = st.binary(min_size=10, max_size=10)
_STATUS_TEXT = st.text("abcxyz ABC.:-019", max_size=50)
_JUNK = st.binary(min_size=1, max_size=40)


def f32(x):
    return _F32.unpack(_F32.pack(x))[0]


@functools.lru_cache(maxsize=None)
def bounded(lo, hi):
    """float32 values in [lo, hi] (the bounds rounded to float32: ~1e-7, inside every margin)."""
    return st.floats(f32(lo), f32(hi), width=32)


@functools.lru_cache(maxsize=None)
def outside(lo, hi):
    """A finite float32 below `lo` or above `hi` (at least 1e-3 away: no float32 rounding doubt);
    `hi` None: a lower bound only."""
    # the first float32 past the bound, just past it (a loosened bound must show) or anywhere
    # up to float32's largest
    below = st.one_of(st.just(_next32(lo, -1)), bounded(lo - 1.0, lo - 1e-3),
                      bounded(-3e38, lo - 1e-3))
    return below if hi is None else st.one_of(
        st.just(_next32(hi, 1)), bounded(hi + 1e-3, hi + 1.0), bounded(hi + 1e-3, 3e38), below)


def _next32(x, direction):
    """The float32 nearest `x` strictly beyond it (direction +1: above, -1: below)."""
    y = f32(x)
    while (y <= x) if direction > 0 else (y >= x):
        bits = _U32.unpack(_F32.pack(y))[0]
        step = direction if y >= 0 else -direction
        y = _F32.unpack(_U32.pack(bits + step if y != 0 else 1))[0]
        if y == 0 or (direction < 0 and y > x and x <= 0 and y > 0):
            y = -abs(y)
    return y


def _norm(v):
    """Values made comparable: NaN == NaN, lists as tuples."""
    if isinstance(v, float):
        return "nan" if v != v else v
    if isinstance(v, (list, tuple)):
        return tuple(_norm(x) for x in v)
    return v


# --- message specs: (kind, pymavlink message, outcome, expected values) -------------------------
# outcome: None (delivered) or the drop reason; values: what the handler must see (see _seen).

def _bad_slot(draw, n_floats, checks, unchecked=()):
    """(values, reason): `n_floats` good float32 values, maybe one made non-finite or out of range
    (drawn with the caller's `draw`: a composite strategy built per call would be validated anew
    on every draw).

    `checks`: slot → (strategy of good values, lo, hi) for the bounded slots; `unchecked`: slots
    the receiver does not look at (never made non-finite)."""
    vals = draw(finite32_array(n_floats))
    for i, (good, _, _) in checks.items():
        vals[i] = draw(good)
    what = draw(_S(("ok", "ok", "ok", "non_finite", "out_of_range")))
    if what == "non_finite":
        vals[draw(_S(tuple(i for i in range(n_floats) if i not in unchecked)))] = draw(NON_FINITE)
    elif what == "out_of_range" and checks:
        slot = draw(_S(tuple(sorted(checks))))
        _, lo, hi = checks[slot]
        vals[slot] = draw(outside(lo, hi))
    else:
        what = "ok"
    return vals, (None if what == "ok" else what)


def _nbr_checks():
    return {13: (_I(0, 255).map(float), 0.0, 255.0), 14: (_S((0.0, 1.0)), 0.0, 1.0)}


@st.composite
def nbr_spec(draw):
    t = draw(U64)
    vals, reason = _bad_slot(draw, 16, _nbr_checks())
    if reason is None and draw(_BOOL):  # not an integer topology / not a 0/1 valid flag
        slot = draw(_S((13, 14)))
        vals[slot] = draw(bounded(0.01, 0.99)) + (1.0 if slot == 13 else 0.0)
        reason = "out_of_range"
    array_id = 1
    if draw(_I(0, 9)) == 0:
        array_id, reason = draw(_I(2, 65535)), "bad_layout"  # checked before values
    msg = mavlink.MAVLink_debug_float_array_message(t, b"NBR", array_id, vals + [0.0] * 42)
    v = vals
    exp = ("NBR", t, tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]), tuple(v[9:12]),
           v[12] + v[15], int(v[13]) if reason is None else None, v[14] == 1.0)
    return "nbr", msg, reason, exp


@st.composite
def form_spec(draw):
    t = draw(U64)
    checks = {6: (bounded(0.0, 1e30), 0.0, None), 8: (_I(0, 2**24).map(float), 0.0, None),
              10: (_S((0.0, 1.0, 2.0)), 0.0, 2.0), 11: (_S((0.0, 1.0)), 0.0, 1.0)}
    vals, reason = _bad_slot(draw, 12, checks)
    if reason is None and draw(_I(0, 3)) == 0:  # gamma_op not an integer
        vals[8] = draw(bounded(0.01, 0.99)) + float(draw(_I(0, 100)))
        reason = "out_of_range"
    array_id = 1
    if draw(_I(0, 9)) == 0:
        array_id, reason = draw(_I(2, 65535)), "bad_layout"
    msg = mavlink.MAVLink_debug_float_array_message(t, b"FORM", array_id, vals + [0.0] * 46)
    v = vals
    exp = ("FORM", t, tuple(v[0:3]), tuple(v[3:6]), v[6], v[7],
           int(v[8]) if reason is None else None,
           v[9], int(v[10]) if reason is None else None, v[11] == 1.0)
    return "form", msg, reason, exp


@st.composite
def hac_spec(draw):
    t = draw(U64)
    lim = 1.04  # drawn inside the 1.05 receive bound, float32-exact
    checks = {0: (bounded(-lim, lim), -1.05, 1.05), 1: (bounded(-lim, lim), -1.05, 1.05),
              2: (bounded(-0.04, 1.04), -0.05, 1.05), 3: (bounded(-lim, lim), -1.05, 1.05),
              4: (bounded(-3.14, 3.14), -math.pi, math.pi),
              5: (bounded(-1.57, 1.57), -math.pi / 2, math.pi / 2)}
    vals, reason = _bad_slot(draw, 6, checks)
    mode, flags = draw(_I(0, 255)), draw(U64)
    msg = mavlink.MAVLink_hil_actuator_controls_message(t, vals + [0.0] * 10, mode, flags)
    exp = ("HAC", t, bool(flags & 1), tuple(vals), bool(mode & 128))
    return "hac", msg, reason, exp


@st.composite
def sor_spec(draw):
    t = draw(_I(0, 2**32 - 1))
    pwm = draw(_PWM8)
    reason = None
    if draw(_I(0, 3)) == 0:
        pwm[draw(_I(0, 7))] = draw(_PWM_BAD)
        reason = "out_of_range"
    msg = mavlink.MAVLink_servo_output_raw_message(t, 0, *pwm, *[0] * 8)
    return "sor", msg, reason, ("SOR", tuple(pwm))


@st.composite
def state_spec(draw):
    """The two halves of one VehicleState (LPNC then HSQ, same time_usec), each with its flaws."""
    t = draw(U64)
    checks = {1: (bounded(-1.57, 1.57), -PITCH_LIM, PITCH_LIM),
              2: (bounded(0.0, 599.0), 0.0, 600.0),
              3: (bounded(-3.14, 3.14), -ROLL_LIM, ROLL_LIM),
              4: (bounded(-1.57, 1.57), -PITCH_LIM, PITCH_LIM),
              6: (_I(0, 255).map(float), 0.0, 255.0)}
    # x..vz, then cov[0..6]; cov[0] is the layout marker, set below
    vals, r1 = _bad_slot(draw, 13, {k + 6: v for k, v in checks.items()}, unchecked=(6,))
    pos, cov = vals[:6], vals[6:]
    cov[0] = 1.0
    if r1 is None and draw(_I(0, 9)) == 0:
        cov[0], r1 = draw(_S((0.0, 2.0, NAN))), "bad_layout"
    lpnc = mavlink.MAVLink_local_position_ned_cov_message(
        t, 0, *pos, 0.0, 0.0, 0.0, cov + [0.0] * 38)
    # HSQ: a unit quaternion (float32 rounding keeps |q|² within 1e-6 of 1), rates, lat/lon/alt
    q = draw(finite32_array(4))
    nq = math.sqrt(sum(x * x for x in q))
    q = [f32(x / nq) for x in q] if 1e-30 < nq < 1e30 else [1.0, 0.0, 0.0, 0.0]
    rates = draw(finite32_array(3))
    lat, lon = draw(_I(-900000000, 900000000)), draw(_I(-1800000000, 1800000000))
    alt = draw(_I(-2**31, 2**31 - 1))
    r2 = None
    what = draw(_I(0, 7))
    if what == 0:
        (q if draw(_BOOL) else rates)[draw(_I(0, 2))] = draw(NON_FINITE)
        r2 = "non_finite"
    elif what == 1:
        k = draw(_S((0.9, 1.1, 0.0)))  # |q|² = 0.81, 1.21 or 0
        q = [f32(x * k) for x in q]
        r2 = "out_of_range"
    elif what == 2:
        lat = draw(_LAT_BAD)
        r2 = "out_of_range"
    t2 = t if draw(_I(0, 5)) else draw(U64.filter(lambda x: x != t))  # a stray half
    hsq = mavlink.MAVLink_hil_state_quaternion_message(
        t2, q, *rates, lat, lon, alt,
        *struct.unpack("<hhhHH", draw(_BYTES10)), 0, 0, 0)
    x, y, z, vx, vy, vz = pos
    lpnc_vals = (t, x, y, -z, vx, vy, -vz, cov[3], cov[4], cov[5], cov[1], cov[2])
    sysid_slot = int(cov[6]) if r1 is None else None
    hsq_vals = (tuple(rates), lat * 1e-7, lon * 1e-7, alt * 1e-3)
    return [("lpnc", lpnc, r1, ("LPNC", lpnc_vals, sysid_slot)),
            ("hsq", hsq, r2, ("HSQ", t2, hsq_vals))]


def _other_expected(msg):
    """Every field as pymavlink's decoder must give it back: floats through float32, text as str."""
    out = []
    for name, ftype in zip(msg.fieldnames, msg.fieldtypes):
        v = getattr(msg, name)
        if ftype == "float":
            v = [f32(x) for x in v] if isinstance(v, list) else f32(v)
        out.append(_norm(v))
    return (msg.msgname, tuple(out))


ANY_FLOAT32 = st.floats(width=32)  # NaN/inf too: these messages carry no link-level value check


@st.composite
def other_spec(draw):
    i8, i16 = _I(0, 255), _I(0, 65535)
    k = draw(_I(0, 7))
    if k == 0:
        msg = mavlink.MAVLink_heartbeat_message(draw(i8), draw(i8), draw(i8),
                                                draw(_I(0, 2**32 - 1)), draw(i8), draw(i8))
    elif k == 1:
        msg = mavlink.MAVLink_param_set_message(draw(i8), draw(i8), draw(NAME_CHARS).encode(),
                                                draw(ANY_FLOAT32), draw(i8))
    elif k == 2:
        msg = mavlink.MAVLink_param_value_message(draw(NAME_CHARS).encode(), draw(ANY_FLOAT32),
                                                  draw(i8), draw(i16), draw(i16))
    elif k == 3:
        msg = mavlink.MAVLink_param_request_read_message(
            draw(i8), draw(i8), draw(NAME_CHARS).encode(), draw(_I(-32768, 32767)))
    elif k == 4:
        msg = mavlink.MAVLink_param_request_list_message(draw(i8), draw(i8))
    elif k == 5:
        msg = mavlink.MAVLink_command_long_message(draw(i8), draw(i8), draw(i16), draw(i8),
                                                   *draw(any32_array(7)))
    elif k == 6:
        text = draw(_STATUS_TEXT).encode()
        msg = mavlink.MAVLink_statustext_message(draw(i8), text, draw(i16), draw(i8))
    else:
        msg = mavlink.MAVLink_command_ack_message(draw(i16), draw(i8), draw(i8),
                                                  draw(_I(-2**31, 2**31 - 1)), draw(i8), draw(i8))
    if draw(_I(0, 7)) == 0:  # a DEBUG_FLOAT_ARRAY of another name: passed on as it is
        msg = mavlink.MAVLink_debug_float_array_message(
            draw(U64), draw(_S(("NB", "NBRX", "FORMS", "X"))).encode(), draw(i16),
            draw(any32_array(58)))
    return [("other", msg, None, _other_expected(msg))]


def _as_list(s):
    return s if isinstance(s, list) else [s]


SPECS = st.one_of(nbr_spec().map(_as_list), form_spec().map(_as_list), hac_spec().map(_as_list),
                  sor_spec().map(_as_list), state_spec(), other_spec())

# mutations: the exact ones (a known counter change) and "hdr" (damaged header: ≥ 1 rejection)
MUTATIONS = ("none", "none", "none", "flip", "crc", "trunc", "prefix", "suffix", "dup",
             "unknown_id")


@st.composite
def case(draw, mutations):
    specs = draw(SPECS)
    out = []
    for kind, msg, reason, exp in specs:
        mut = draw(_S(mutations))
        # sender, protocol version and the mutation's parameters (position, xor masks, ids, seq)
        # in one drawn word: one choice instead of eight
        w = draw(_I(0, 2**80 - 1))
        senders = ALLOWED + STRANGERS
        sysid = senders[(w >> 64) % len(senders)] if not out else out[0]["sysid"]
        v1 = msg.id < 256 and (w >> 72) % 6 == 0
        if v1 and mut == "unknown_id":  # a 1-byte id: any other id is known, a CRC error at most
            mut = "crc"
        c = dict(kind=kind, msg=msg, reason=reason, exp=exp, sysid=sysid, compid=(1, 190)[w & 1],
                 v1=v1, mut=mut, join=bool(w & 2), pos=(w >> 2) & 0x3FFF,
                 mask=1 + ((w >> 16) & 0xFF) % 255, crc_mask=1 + ((w >> 24) & 0xFFFF) % 65535,
                 unknown=UNKNOWN_IDS[((w >> 40) & 0xFFFF) % len(UNKNOWN_IDS)],
                 hdr_byte=(0, 1, 2, 7, 8, 9)[((w >> 56) & 0xF) % 6], seq_any=(w >> 2) & 0xFF)
        if mut in ("prefix", "suffix"):  # junk: any bytes but the two frame magics
            c["junk"] = draw(_JUNK).replace(b"\xfd", b"\x00").replace(
                b"\xfe", b"\x01")
        out.append(c)
    return out


def batches(mutations, min_size=40, max_size=80):
    return st.lists(case(mutations), min_size=min_size // 2, max_size=max_size // 2).map(
        lambda cs: [c for group in cs for c in group])


# --- the model: bytes to feed and the exact outcome ----------------------------------------------

class _Model:
    def __init__(self):
        self.seq = {}  # (sysid, compid) → next seq of a frame that reaches the seq check
        self.state_t = {}  # sysid → time_usec of the last accepted float channel (-1: refused)
        self.state = {}  # sysid → the LPNC values the link's VehicleState then holds
        self.macs = {}

    def pack(self, c, seq):
        key = (c["sysid"], c["compid"])
        mav = self.macs.get(key)
        if mav is None:
            mav = self.macs[key] = mavlink.MAVLink(None, *key)
        mav.seq = seq
        return bytearray(c["msg"].pack(mav, force_mavlink1=c["v1"]))

    def frame_bytes(self, c):
        """(bytes of the case, reaches the link's value checks)."""
        mut, allowed = c["mut"], c["sysid"] in ALLOWED
        passes = mut in ("none", "prefix", "suffix", "dup") and allowed
        if passes:
            key = (c["sysid"], c["compid"])
            seq = self.seq.get(key, 0)
            self.seq[key] = (seq + 1) & 0xFF
        else:
            seq = c["seq_any"]
        f = self.pack(c, seq)
        hdr = 6 if c["v1"] else 10
        if mut == "flip":  # one byte of seq/sysid/compid, payload or CRC: CRC-16 catches it
            safe = ([2, 3, 4] if c["v1"] else [3, 4, 5, 6]) + list(range(hdr, len(f)))
            f[safe[c["pos"] % len(safe)]] ^= c["mask"]
        elif mut == "crc":
            f[-2] ^= c["crc_mask"] & 0xFF
            f[-1] ^= c["crc_mask"] >> 8
        elif mut == "trunc":
            f = f[:1 + c["pos"] % (len(f) - 1)]
        elif mut == "unknown_id":
            f[7:10] = c["unknown"].to_bytes(3, "little")
        elif mut == "hdr":
            f[c["hdr_byte"] if not c["v1"] or c["hdr_byte"] < 6 else 5] ^= c["mask"]
        return f, passes

    def expect(self, c, d, seen):
        """Add case `c`'s outcome (one frame) to the counter deltas `d` and the expected `seen`."""
        mut = c["mut"]
        if mut == "flip" or mut == "crc":
            d["crc_errors"] += 1
            return
        if mut == "trunc":
            d["truncated"] += 1
            return
        if mut == "unknown_id":
            d["unknown_msgid"] += 1
            return
        for _ in range(2 if mut == "dup" else 1):
            if c["sysid"] not in ALLOWED:
                d["unknown_sender"] += 1
                continue
            d["msgs_in"] += 1
            reason = c["reason"]
            kind, sysid = c["kind"], c["sysid"]
            if kind == "lpnc":
                if reason is None:
                    self.state_t[sysid] = c["exp"][1][0]
                    self.state[sysid] = c["exp"]
                else:
                    self.state_t[sysid] = -1
            elif kind == "hsq" and reason is None and self.state_t.get(sysid, -1) != c["exp"][1]:
                reason = "incomplete"
            if reason is not None:
                d[reason] += 1
                continue
            if kind == "hsq":
                _, lv, sid = self.state[sysid]
                seen.append(("HSQ", sid, _norm(lv), _norm(c["exp"][2])))
            elif kind == "lpnc":
                _, lv, sid = c["exp"]
                seen.append(("LPNC", sysid, sid, _norm(lv)))
            else:
                seen.append((sysid, _norm(c["exp"])))


COUNTERS = ("crc_errors", "truncated", "parse_errors", "junk_bytes", "unknown_msgid", "msgs_in")


def _snap(c):
    out = {k: getattr(c, k) for k in COUNTERS}
    out.update(c.dropped)
    out["seq_gaps"] = c.seq_gaps
    return out


def _datagrams(model, batch):
    """[(bytes, exact delta dict or None for a damaged header, expected seen, n_frames)]."""
    out, i = [], 0
    while i < len(batch):
        group = [batch[i]]
        i += 1
        if group[0]["mut"] != "hdr":
            while (i < len(batch) and group[-1]["join"] and group[-1]["mut"] != "trunc"
                   and batch[i]["mut"] != "hdr"):
                group.append(batch[i])
                i += 1
        data, segs, seen, n_frames = bytearray(), [], [], 0
        d = dict.fromkeys(list(COUNTERS) + ["seq_gaps", "bad_signature", "unknown_sender",
                                            "out_of_range", "non_finite", "bad_layout",
                                            "incomplete"], 0)
        for c in group:
            f, _ = model.frame_bytes(c)
            if c["mut"] == "prefix":
                segs.append(("junk", c["junk"]))
            segs.append(("frame", f + f if c["mut"] == "dup" else f))
            n_frames += 2 if c["mut"] == "dup" else 1
            if c["mut"] == "suffix":
                segs.append(("junk", c["junk"]))
            if c["mut"] != "hdr":
                model.expect(c, d, seen)
        prev = None
        for what, b in segs:
            if what == "junk":
                d["junk_bytes"] += len(b)
                if prev != "junk":  # one run of junk is one parse error, however it was made
                    d["parse_errors"] += 1
            prev = what
            data += b
        out.append((bytes(data), None if group[0]["mut"] == "hdr" else d, seen, n_frames))
    return out


def _lpnc_part(s):
    return (s.time_usec, s.x_m, s.y_m, s.z_m, s.vx_m_s, s.vy_m_s, s.vz_m_s, s.roll_rad,
            s.pitch_rad, s.yaw_rad, s.gamma_rad, s.airspeed_m_s)


def _seen_of(rx, log):
    """The handler: what the application sees, copied now (the link's structs are reused)."""
    def handler(m, obj):
        sysid, mid = m.get_srcSystem(), m.get_msgId()
        if mid == 64:
            s = rx.states[sysid]
            log.append(("LPNC", sysid, s.sysid, _norm(_lpnc_part(s))))
        elif mid == 115:
            s = obj
            log.append(("HSQ", s.sysid, _norm(_lpnc_part(s)),
                        _norm(((s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s),
                               s.lat_deg, s.lon_deg, s.alt_m))))
        elif mid == 93:
            a = obj
            ctl = (a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad)
            log.append((sysid, _norm(("HAC", a.time_usec, a.lockstep, ctl, a.armed))))
            assert a.sysid == sysid
        elif mid == 36:
            log.append((sysid, ("SOR", tuple(rx.actuators[sysid].pwm_us[:8]))))
        elif mid == 350 and m.name == "NBR":
            n = obj
            log.append((sysid, _norm(("NBR", n.time_usec, n.e_m, n.ftilde_m_s, n.edot_m_s,
                                      n.ftilde_dot_m_s2, n.theta_rad, n.topology, n.valid))))
            assert n.sysid == sysid
        elif mid == 350 and m.name == "FORM":
            t = obj
            log.append((sysid, _norm(("FORM", t.time_usec, t.e_m, t.ftilde_m_s, t.w3_norm, t.e_h,
                                      t.gamma_op, t.ff_share, t.controller, t.failsafe))))
            assert t.sysid == sysid
        else:
            assert obj is None
            log.append((sysid, (m.msgname, tuple(_norm(getattr(m, f)) for f in m.fieldnames))))
    return handler


def _check_batch_fed(rx, batch):
    model, log = _Model(), []
    handler = _seen_of(rx, log)
    n_frames = 0
    for data, d, seen, n in _datagrams(model, batch):
        n_frames += n
        before, rej = _snap(rx.counters), rx.counters.rejected()
        log.clear()
        rx.feed(data, handler)
        after = _snap(rx.counters)
        if d is None:  # damaged header: nothing delivered, at least one rejection, no exception
            assert log == [] and rx.counters.rejected() > rej, data.hex()
            # the link's state for this sender is not the model's any more if a value check ran
            continue
        delta = {k: after[k] - before[k] for k in after}
        assert delta == d, (data.hex(), delta, d)
        assert log == seen, (data.hex(), log, seen)
    return n_frames


def _fuzz_fed(n_examples, min_frames):
    total = {"frames": 0}

    @settings(max_examples=n_examples, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(batch=batches(MUTATIONS + ("hdr",)))
    def run(batch):
        # a fresh link per example: the model starts from an empty link
        with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, allowed_sysids=ALLOWED) as rx:
            total["frames"] += _check_batch_fed(rx, batch)
            assert rx.counters.seq_gaps == 0
    run()
    assert total["frames"] >= min_frames, total
    return total["frames"]


def test_hypothesis_fuzz_receive_path():
    t0 = time.monotonic()
    n = _fuzz_fed(N_DEFAULT, 10_000)
    print(f"{n} frames in {time.monotonic() - t0:.1f} s")


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_hypothesis_fuzz_100k_frames():
    t0 = time.monotonic()
    n = _fuzz_fed(N_SLOW, 100_000)
    print(f"{n} frames in {time.monotonic() - t0:.1f} s")


# --- the same batches through a real loopback socket into Link.poll ------------------------------

@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(batch=batches(MUTATIONS))  # no damaged headers: every datagram's outcome is exact
def test_hypothesis_fuzz_over_a_real_socket(batch):
    model = _Model()
    grams = _datagrams(model, batch)
    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, allowed_sysids=ALLOWED) as rx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        tx.bind(("127.0.0.1", 0))
        before = _snap(rx.counters)
        log = []
        handler = _seen_of(rx, log)
        for data, _, _, _ in grams:
            tx.sendto(data, ("127.0.0.1", rx.local_port))
        deadline = time.monotonic() + 5.0
        while rx.counters.datagrams_in < len(grams) and time.monotonic() < deadline:
            rx.wait(0.05)
            rx.poll(handler)
        assert rx.counters.datagrams_in == len(grams)
        after = _snap(rx.counters)
        want = {k: sum(d[k] for _, d, _, _ in grams) for k in after}
        assert {k: after[k] - before[k] for k in after} == want
        assert log == [s for _, _, seen, _ in grams for s in seen]
        # only a sender of an accepted message becomes the peer replies go to
        assert rx.peer == (tx.getsockname() if log else None)


# --- a signing link: bad signatures dropped, good signed frames exact -----------------------------

KEY = bytes(range(32))
SIGNED_MUTATIONS = ("good", "good", "sig_byte", "wrong_key", "unsigned", "replay", "payload")


@st.composite
def signed_case(draw):
    specs = draw(st.one_of(nbr_spec().map(_as_list), hac_spec().map(_as_list),
                           sor_spec().map(_as_list), state_spec(), other_spec()))
    sysid = draw(_S(ALLOWED))
    return [dict(kind=k, msg=m, reason=r, exp=e, sysid=sysid, compid=1, v1=False,
                 mut=draw(_S(SIGNED_MUTATIONS)), w=draw(_I(0, 2**32 - 1))) for k, m, r, e in specs]


@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(batch=st.lists(signed_case(), min_size=10, max_size=20).map(
    lambda cs: [c for g in cs for c in g]))
def test_hypothesis_fuzz_signed_link(batch):
    model = _Model()
    signers, forgers, plain = {}, {}, {}

    def mav_of(table, sysid, key):
        m = table.get(sysid)
        if m is None:
            m = table[sysid] = mavlink.MAVLink(None, sysid, 1)
            if key is not None:
                m.signing.secret_key = key
                m.signing.sign_outgoing = True
                m.signing.timestamp = signing_timestamp_now()
        return m

    with open_link("udpin:127.0.0.1:0", sysid=250, compid=1, signing_key=KEY,
                   allowed_sysids=ALLOWED) as rx:
        log = []
        handler = _seen_of(rx, log)
        for c in batch:
            mut, sysid = c["mut"], c["sysid"]
            d = dict.fromkeys(_snap(rx.counters), 0)
            seen = []
            passes = mut in ("good", "replay")
            key = (sysid, 1)
            seq = model.seq.get(key, 0) if passes else c["w"] & 0xFF
            if passes:
                model.seq[key] = (seq + 1) & 0xFF
            if mut == "wrong_key":
                mav = mav_of(forgers, sysid, bytes(32))
            elif mut == "unsigned":
                mav = mav_of(plain, sysid, None)
            else:
                mav = mav_of(signers, sysid, KEY)
            mav.seq = seq
            f = bytearray(c["msg"].pack(mav))
            if mut == "sig_byte":  # link id, timestamp or hash
                f[len(f) - 13 + (c["w"] >> 8) % 13] ^= 1 + (c["w"] >> 16) % 255
            elif mut == "payload":  # the CRC catches it before the signature is looked at
                body = len(f) - 13 - 2 - 10
                f[10 + (c["w"] >> 8) % body] ^= 1 + (c["w"] >> 16) % 255
            if mut == "payload":
                d["crc_errors"] += 1
            elif passes:
                model.expect(dict(c, mut="none"), d, seen)
                if mut == "replay":  # the same signed frame again: its timestamp is not newer
                    f = f + f
                    d["bad_signature"] += 1
            else:
                d["bad_signature"] += 1
            before = _snap(rx.counters)
            log.clear()
            rx.feed(f, handler)
            after = _snap(rx.counters)
            assert {k: after[k] - before[k] for k in after} == d, (mut, f.hex())
            assert log == seen, (mut, log, seen)
