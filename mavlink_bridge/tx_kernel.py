"""The compiled half of the per-tick sends: the simulator's state (LOCAL_POSITION_NED_COV and
HIL_STATE_QUATERNION) and a firmware's answer (the NBR DEBUG_FLOAT_ARRAY, then SERVO_OUTPUT_RAW
and HIL_ACTUATOR_CONTROLS), each framed in one call, with their tlog records.

`Link.send_state` hands `state_frames` the state's 17 floats (VehicleState's slots from x_m on,
in order) and gets the two frames MAVLink 2 puts on the wire, byte for byte what
`codec.state_payloads_head` and `Link._frame` make: each float32 field is the C cast of the
double (struct's "f"), each integer field `round()` (ties to even) clamped as codec clamps it,
the quaternion the same double expressions in the same order (math's sin and cos), the
payload's trailing zeros trimmed, the CRC with the message's crc_extra. What stays in Python:
the finiteness check before it, the counters by name, the tlog write and the datagram.

It refuses nothing itself: a value float32 cannot hold makes it return −1, and the link then
takes the Python path, which counts the refusal as it always has (`tx_dropped["out_of_range"]`).
Unsigned links only (signing is hashlib's), and a time_usec within int64.

`answer_frames` is `Link.send_answer`'s half in the same way: byte for byte the frames of
`codec.neighbour_payload` and `codec.actuator_payloads` through `Link._frame`. Of those, only the
NBR sends a value float32 cannot hold (as ±inf, a C cast's result, with θ's low part then 0, as
the codec's overflow branch sends it); a command `actuator_wire` refuses (not finite, or beyond
float32) returns −1, for the Python path to refuse and count.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_py.base.kernel_cache import guard_module

from .codec import (
    FLAG_LOCKSTEP,
    MODE_ARMED,
    MODE_HIL,
    MSG_DEBUG_FLOAT_ARRAY,
    MSG_HIL_ACTUATOR_CONTROLS,
    MSG_HIL_STATE_QUATERNION,
    MSG_LOCAL_POSITION_NED_COV,
    MSG_SERVO_OUTPUT_RAW,
    NBR_LAYOUT_VERSION,
    NBR_NAME,
    STATE_LAYOUT_VERSION,
)
from .frames import CRC_EXTRA, HDR_V2, MAGIC_V2
from .tlog_scan import TLOG_STAMP_BYTES, _record, _x25

__all__ = ["ANSWER_FRAMES_MAX_BYTES", "STATE_FRAMES_MAX_BYTES", "AnswerScratch", "StateScratch",
           "answer_frames", "state_frames", "warm_up_once"]

# the two frames at most: headers, the head payloads (72 and 58 bytes), CRCs
STATE_FRAMES_MAX_BYTES = 2 * (HDR_V2 + 2) + 72 + 58
_LPNC_SIZE, _HSQ_SIZE = 72, 58  # codec's _LPNC_HEAD ("<Q9f7f") and _HSQ_HEAD
_EXTRA_LPNC = CRC_EXTRA[MSG_LOCAL_POSITION_NED_COV][0]
_EXTRA_HSQ = CRC_EXTRA[MSG_HIL_STATE_QUATERNION][0]
_I32_MIN, _I32_MAX = -2.0**31, 2.0**31 - 1
# the state's floats, VehicleState.__slots__[2:]
(V_X, V_Y, V_Z, V_VX, V_VY, V_VZ, V_ROLL, V_PITCH, V_YAW, V_GAMMA, V_P, V_Q, V_R, V_AIRSPEED,
 V_LAT, V_LON, V_ALT) = range(17)
N_VALUES = 17

# The answer: codec's _NBR_HEAD ("<QH10s16f", 84 bytes), _SOR_HEAD ("<IHHHHHHHH", 20 bytes; the
# port and servos 9–16 are zeros the trim drops) and _HAC ("<QQ16fB", 81 bytes)
_NBR_SIZE, _SOR_SIZE, _HAC_SIZE = 84, 20, 81
ANSWER_FRAMES_MAX_BYTES = 3 * (HDR_V2 + 2) + _NBR_SIZE + _SOR_SIZE + _HAC_SIZE
_EXTRA_DFA = CRC_EXTRA[MSG_DEBUG_FLOAT_ARRAY][0]
_EXTRA_SOR = CRC_EXTRA[MSG_SERVO_OUTPUT_RAW][0]
_EXTRA_HAC = CRC_EXTRA[MSG_HIL_ACTUATOR_CONTROLS][0]
_NBR_NAME = np.frombuffer(NBR_NAME.ljust(10, b"\x00"), dtype=np.uint8).copy()
# answer_frames's values: the NBR's floats as the link hands them over (e, f̃, ė, f̃̇: 3 each;
# θ, topology, valid), then the command's (ActuatorCommand's aileron … airspeed_c_m_s, the
# wire's order), then the eight servo outputs
N_NBR, N_ACT = 15, 7
NB_THETA, NB_TOPOLOGY, NB_VALID = 12, 13, 14
AN_ACT = N_NBR
AN_PWM = AN_ACT + N_ACT
# its byte buffer: the payload being framed (88 bytes, a multiple of 8), the frames, their tlog
AN_OUT = 88
AN_TLOG = AN_OUT + ANSWER_FRAMES_MAX_BYTES


@njit(cache=True)
def _f32(f32, k, x) -> bool:
    """f32[k] = float32(x), as struct packs "f"; False when x is finite and float32 is not."""
    y = np.float32(x)
    f32[k] = y
    return not (math.isinf(y) and not math.isinf(x))


@njit(cache=True)
def _rint_clamp(x, lo, hi) -> np.int64:
    """min(max(round(x), lo), hi) of a finite x: round's ties to even."""
    r = np.rint(x)
    if r < lo:
        r = lo
    elif r > hi:
        r = hi
    return np.int64(r)


@njit(cache=True)
def _lpnc(pay, s, time_usec, sysid_f) -> bool:
    """codec.state_payloads_head's LOCAL_POSITION_NED_COV head into pay[:72]."""
    pay.view(np.uint64)[0] = np.uint64(time_usec)
    f = pay.view(np.float32)
    ok = _f32(f, 2, s[V_X]) and _f32(f, 3, s[V_Y]) and _f32(f, 4, -s[V_Z])
    ok = ok and _f32(f, 5, s[V_VX]) and _f32(f, 6, s[V_VY]) and _f32(f, 7, -s[V_VZ])
    f[8] = 0.0
    f[9] = 0.0
    f[10] = 0.0
    f[11] = STATE_LAYOUT_VERSION
    ok = ok and _f32(f, 12, s[V_GAMMA]) and _f32(f, 13, s[V_AIRSPEED])
    ok = ok and _f32(f, 14, s[V_ROLL]) and _f32(f, 15, s[V_PITCH]) and _f32(f, 16, s[V_YAW])
    f[17] = sysid_f
    return ok


@njit(cache=True)
def _hsq(pay, s, time_usec) -> bool:
    """codec.state_payloads_head's HIL_STATE_QUATERNION head into pay[:58]."""
    pay.view(np.uint64)[0] = np.uint64(time_usec)
    f = pay.view(np.float32)
    roll, pitch, yaw = s[V_ROLL], s[V_PITCH], s[V_YAW]
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    ok = (_f32(f, 2, cr * cp * cy + sr * sp * sy) and _f32(f, 3, sr * cp * cy - cr * sp * sy)
          and _f32(f, 4, cr * sp * cy + sr * cp * sy) and _f32(f, 5, cr * cp * sy - sr * sp * cy))
    ok = ok and _f32(f, 6, s[V_P]) and _f32(f, 7, s[V_Q]) and _f32(f, 8, s[V_R])
    i32 = pay.view(np.int32)
    i32[9] = _rint_clamp(s[V_LAT] * 1e7, _I32_MIN, _I32_MAX)
    i32[10] = _rint_clamp(s[V_LON] * 1e7, _I32_MIN, _I32_MAX)
    i32[11] = _rint_clamp(s[V_ALT] * 1000.0, _I32_MIN, _I32_MAX)
    i16 = pay.view(np.int16)
    i16[24] = _rint_clamp(s[V_VX] * 100.0, -32767.0, 32767.0)
    i16[25] = _rint_clamp(s[V_VY] * 100.0, -32767.0, 32767.0)
    i16[26] = _rint_clamp(-s[V_VZ] * 100.0, -32767.0, 32767.0)
    tas = _rint_clamp(s[V_AIRSPEED] * 100.0, 0.0, 65535.0)
    u16 = pay.view(np.uint16)
    u16[27] = tas
    u16[28] = tas
    return ok


@njit(cache=True)
def _frame(out, o, pay, size, msgid, seq, sysid, compid, extra) -> int:
    """Link._frame of an unsigned link: pay[:size] with its trailing zeros trimmed (one byte at
    least) framed into out[o:]; returns the index after it."""
    plen = size
    while plen > 1 and pay[plen - 1] == 0:
        plen -= 1
    out[o] = MAGIC_V2
    out[o + 1] = plen
    out[o + 2] = 0  # incompat: unsigned
    out[o + 3] = 0
    out[o + 4] = seq & 0xFF
    out[o + 5] = sysid
    out[o + 6] = compid
    out[o + 7] = msgid & 0xFF
    out[o + 8] = (msgid >> 8) & 0xFF
    out[o + 9] = msgid >> 16
    for k in range(plen):
        out[o + HDR_V2 + k] = pay[k]
    end = o + HDR_V2 + plen
    crc = _x25(out, o + 1, end, extra)
    out[end] = crc & 0xFF
    out[end + 1] = crc >> 8
    return end + 2


@njit(cache=True)
def state_frames(s, time_usec, sysid_f, seq, sysid, compid, pay, out, ends, tlog, t_us,
                 log) -> int:
    """The state's two frames (LOCAL_POSITION_NED_COV with seq, HIL_STATE_QUATERNION with seq +
    1) into out; ends[0], ends[1] where each ends; their tlog records into tlog when `log`.
    Returns the tlog bytes written (0 without `log`), or −1 when a value does not fit float32
    (out is then not to be used)."""
    for k in range(_LPNC_SIZE):
        pay[k] = 0
    if not _lpnc(pay, s, time_usec, sysid_f):
        return -1
    o = _frame(out, 0, pay, _LPNC_SIZE, MSG_LOCAL_POSITION_NED_COV, seq, sysid, compid,
               _EXTRA_LPNC)
    ends[0] = o
    for k in range(_LPNC_SIZE):
        pay[k] = 0
    if not _hsq(pay, s, time_usec):
        return -1
    o = _frame(out, o, pay, _HSQ_SIZE, MSG_HIL_STATE_QUATERNION, seq + 1, sysid, compid,
               _EXTRA_HSQ)
    ends[1] = o
    if not log:
        return 0
    m = _record(tlog, 0, t_us, out, 0, ends[0])
    return _record(tlog, m, t_us, out, ends[0], o)


@njit(cache=True)
def _nbr(pay, v, time_usec):
    """codec.neighbour_payload into pay[:84] (pay zeroed): each float the C cast to float32,
    ±inf beyond its range; θ as float32(θ) and float32(θ − float32(θ)), the low part 0 when any
    value was beyond float32's range (the codec's overflow branch) or θ is not finite."""
    pay.view(np.uint64)[0] = np.uint64(time_usec)
    pay[8] = NBR_LAYOUT_VERSION & 0xFF
    pay[9] = NBR_LAYOUT_VERSION >> 8
    for k in range(10):
        pay[10 + k] = _NBR_NAME[k]
    f = pay[20:].view(np.float32)  # the 16 floats (offset 20: 4-byte aligned)
    fits = True
    for k in range(NB_THETA):
        fits = _f32(f, k, v[k]) and fits
    th = v[NB_THETA]
    fits = _f32(f, 12, th) and fits
    fits = _f32(f, 13, v[NB_TOPOLOGY]) and fits
    fits = _f32(f, 14, v[NB_VALID]) and fits
    th_lo = 0.0
    if fits and math.isfinite(th):
        th_lo = th - np.float64(f[12])
    f[15] = np.float32(th_lo)


@njit(cache=True)
def _sor(pay, v, time_usec):
    """codec.actuator_payloads's SERVO_OUTPUT_RAW head into pay[:20]: time_usec's low 32 bits,
    the eight outputs round()ed (ties to even) and held in uint16's range."""
    pay.view(np.uint32)[0] = np.uint32(time_usec & 0xFFFFFFFF)
    u16 = pay.view(np.uint16)
    for k in range(8):
        u16[2 + k] = _rint_clamp(v[AN_PWM + k], 0.0, 65535.0)


@njit(cache=True)
def _hac(pay, v, time_usec, lockstep, armed) -> bool:
    """codec.actuator_payloads's HIL_ACTUATOR_CONTROLS into pay[:81] (pay zeroed); False when a
    command does not fit float32 (struct would raise)."""
    u64 = pay.view(np.uint64)
    u64[0] = np.uint64(time_usec)
    u64[1] = np.uint64(FLAG_LOCKSTEP if lockstep else 0)
    f = pay[16:].view(np.float32)
    ok = True
    for k in range(N_ACT):
        ok = ok and _f32(f, k, v[AN_ACT + k])
    pay[80] = MODE_HIL | (MODE_ARMED if armed else 0)
    return ok


@njit(cache=True)
def answer_frames(v, buf, nbr_usec, act_usec, lockstep, armed, with_act, seq, sysid, compid,
                  t_us, log) -> int:
    """The answer's frames into buf[AN_OUT:]: the NBR (seq), and when `with_act`
    SERVO_OUTPUT_RAW (seq + 1) and HIL_ACTUATOR_CONTROLS (seq + 2); their tlog records, one per
    frame, into buf[AN_TLOG:] when `log` (each TLOG_STAMP_BYTES longer than its frame). `v`:
    the NBR's floats, then the command's and the eight servo outputs (AnswerScratch). Returns
    the frames' length, or −1 when the command is one actuator_wire refuses (a value not
    finite, or beyond float32) and nothing of it is to be used."""
    if with_act:
        for k in range(AN_ACT, AN_PWM + 8):
            if not math.isfinite(v[k]):
                return -1
    pay = buf[:AN_OUT]
    out = buf[AN_OUT:AN_TLOG]
    pay[:] = 0
    _nbr(pay, v, nbr_usec)
    o = _frame(out, 0, pay, _NBR_SIZE, MSG_DEBUG_FLOAT_ARRAY, seq, sysid, compid, _EXTRA_DFA)
    e0 = e1 = o
    if with_act:
        pay[:] = 0
        _sor(pay, v, act_usec)
        e1 = _frame(out, o, pay, _SOR_SIZE, MSG_SERVO_OUTPUT_RAW, seq + 1, sysid, compid,
                    _EXTRA_SOR)
        pay[:] = 0
        if not _hac(pay, v, act_usec, lockstep, armed):
            return -1
        o = _frame(out, e1, pay, _HAC_SIZE, MSG_HIL_ACTUATOR_CONTROLS, seq + 2, sysid, compid,
                   _EXTRA_HAC)
    if log:
        tlog = buf[AN_TLOG:]
        m = _record(tlog, 0, t_us, out, 0, e0)
        if with_act:
            m = _record(tlog, m, t_us, out, e0, e1)
            _record(tlog, m, t_us, out, e1, o)
    return o


class AnswerScratch:
    """answer_frames's buffers, allocated once per link: `values` (the NBR's N_NBR floats, the
    command's N_ACT, the eight servo outputs) and one byte buffer (payload, frames, tlog)."""

    def __init__(self) -> None:
        self.values = np.zeros(AN_PWM + 8)
        self.buf = np.zeros(AN_TLOG + ANSWER_FRAMES_MAX_BYTES + 3 * TLOG_STAMP_BYTES,
                            dtype=np.uint8)  # 8-byte aligned (numpy's allocation)
        view = memoryview(self.buf)
        self.out_view = view[AN_OUT:AN_TLOG]
        self.tlog_view = view[AN_TLOG:]


class StateScratch:
    """The kernel's buffers, allocated once per link."""

    def __init__(self) -> None:
        self.values = np.zeros(N_VALUES)
        self.pay = np.zeros(80, dtype=np.uint8)  # 8-byte aligned (numpy's allocation)
        self.out = np.zeros(STATE_FRAMES_MAX_BYTES, dtype=np.uint8)
        self.ends = np.zeros(2, dtype=np.int64)
        self.tlog = np.zeros(STATE_FRAMES_MAX_BYTES + 2 * TLOG_STAMP_BYTES, dtype=np.uint8)
        # the two as buffers a bytearray and a file take slices of without a copy to bytes
        self.out_view = memoryview(self.out)
        self.tlog_view = memoryview(self.tlog)


_warm = False


def warm_up_once() -> None:
    """Load `state_frames` and `answer_frames` from numba's cache (a first call: 0.1–0.5 s)
    before a loop starts (run_sim, the firmware, formation fly)."""
    global _warm
    if _warm:
        return
    _warm = True
    sc = StateScratch()
    sc.values[V_AIRSPEED] = 30.0
    state_frames(sc.values, 0, 1.0, 0, 1, 51, sc.pay, sc.out, sc.ends, sc.tlog, 0, True)
    an = AnswerScratch()
    answer_frames(an.values, an.buf, 0, 0, True, True, True, 0, 1, 1, 0, True)


# numba's cache watches this file only (firmware_py/base/kernel_cache.py)
guard_module(globals(), "codec.py", "frames.py", "tlog_scan.py")  # ids, CRC_EXTRA, _x25
