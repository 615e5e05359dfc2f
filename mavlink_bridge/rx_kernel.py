"""The compiled half of a datagram's receive path: frames found and checked, the per-tick
messages' fields read and checked, in one call per datagram.

`FrameScanner.ingest_datagram` hands a whole UDP datagram to `scan_datagram`, which does what
`_one_frame` does for each frame in it (frame start, header flags, length, known message id, CRC
with its crc_extra; junk runs counted as one parse error each) and, for each frame with a good
CRC, what the codec's `decode_*_t` checks of the five per-tick messages do. `ingest` then does
what `FrameScanner._checked` does before a frame's typed delivery: the sender check
(`allowed_sysids`) and the sequence-gap count, on the scanner's own arrays, which its Python path
shares; when every frame admitted is a per-tick one, the datagram's tlog records, in order,
stamped with the datagram's one read time; and for a link with a neighbour sink, the accepted
NBR rows copied out for it (`_nbr_rows`). What stays in Python is per admitted frame: the
counters by message name (per datagram when the kernel logged it), the struct written and the
handler called (scanner.py).

The contract with the Python path, which stays beside it (`FrameScanner.rx_kernel = False`) and
which the tests compare it with:
- the framing counters (parse_errors, junk_bytes, truncated, unknown_msgid, crc_errors) and the
  frames found (start, length, header fields) are exactly the Python path's;
- a frame's verdict is OK only where the codec's checks accept it, with the same values (each is
  a float32 of the payload widened to float64, or the same double arithmetic on them: −z, −vz,
  θ_hi + θ_lo, lat·1e-7, lon·1e-7, alt·1e-3). Every other frame (a refused one, FORM, another
  DEBUG_FLOAT_ARRAY name, an id the fast path does not decode) is handed to the Python path's
  own per-frame code, which decides and counts it as it always has.
Only datagram links use it (a stream keeps its partial frame between reads: Python), and only
unsigned ones (the signature check is hashlib's).

Field offsets are those of pymavlink's unpacker formats (codec.py lists them), in units of the
field's size, into a copy of the payload padded with the zeros MAVLink 2 trimmed.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from firmware_py.base.kernel_cache import guard_module

from .frames import HDR_V1, HDR_V2, IFLAG_SIGNED, MAGIC_V1, MAGIC_V2, SIG_LEN
from .tlog_scan import EXTRA, KNOWN, TLOG_STAMP_BYTES, _record, _x25

__all__ = ["MAX_BYTES", "Scan", "byte_view", "ingest", "scan_datagram", "shared_scan", "warm_up",
           "warm_up_once"]

MAX_BYTES = 16384  # a larger datagram goes through the Python path (loopback sends ≤ 8 KiB)
MAX_FRAMES = MAX_BYTES // (HDR_V1 + 2) + 1  # every frame at least a MAVLink 1 header and CRC

# kinds: what the Python side does with a frame whose CRC is good
KIND_OTHER = 0  # not one of the fast path's hot messages: the Python path's per-frame code
KIND_LPNC = 1  # LOCAL_POSITION_NED_COV, accepted
KIND_HSQ = 2  # HIL_STATE_QUATERNION, its value checks passed (the `incomplete` check is Python's)
KIND_HAC = 3  # HIL_ACTUATOR_CONTROLS, accepted
KIND_SOR = 4  # SERVO_OUTPUT_RAW, accepted
KIND_NBR = 5  # DEBUG_FLOAT_ARRAY "NBR", accepted

# counters of the framing (indices into Scan.counts)
C_PARSE, C_JUNK, C_TRUNC, C_UNKNOWN, C_CRC = range(5)

# a frame's record (a row of Scan.rec), as scan_datagram and ingest write it
(R_START, R_LEN, R_HDR, R_PLEN, R_MSGID, R_SEQ, R_SYSID, R_COMPID, R_INCOMPAT, R_KIND,
 R_ADMITTED) = range(11)
N_REC = 11

# what ingest's admission found (indices into Scan.stats): frames of senders not allowed,
# sequence gaps of the link's peers and of the others, frames admitted, of them not per-tick
# (KIND_OTHER), the bytes of tlog records written into Scan.tlog (0: none written), and the
# accepted NBR rows copied into Scan.nbr_* (ingest's `rows`)
S_UNKNOWN_SENDER, S_SEQ_GAPS, S_SEQ_GAPS_FORWARDED, S_ADMITTED, S_OTHER, S_TLOG_BYTES, \
    S_NBR_ROWS = range(7)
N_STATS = 7
# Scan.masks rows: the senders admitted (allowed_sysids) and the link's direct peers
# (peer_sysids), one byte per system id; a scanner's sequence state is one int16 per
# (sysid << 8 | compid), −1 for a sender not heard yet
M_ALLOWED, M_PEER = 0, 1

# receive bounds (codec.py's, passed in so that one source decides them)
_B_AIRSPEED, _B_ROLL, _B_PITCH, _B_SURFACE, _B_THR_MIN, _B_THR_MAX, _B_PHI_C, _B_GAMMA_C, \
    _B_PWM_MIN, _B_PWM_MAX = range(10)


@njit(cache=True)
def _finite(x) -> bool:
    return x - x == 0.0


@njit(cache=True)
def _lpnc(f, iv, v, b) -> bool:
    """LOCAL_POSITION_NED_COV: codec.decode_local_position_t's checks (f: its float32 fields;
    t[j] of the wire tuple is f[j + 1], t[10 + k] = covariance[k])."""
    if f[11] != 1.0:  # STATE_LAYOUT_VERSION
        return False
    for j in range(2, 8):
        if not _finite(f[j]):
            return False
    for j in range(12, 18):
        if not _finite(f[j]):
            return False
    sid = np.float64(f[17])
    if not (0.0 <= f[13] <= b[_B_AIRSPEED] and abs(np.float64(f[14])) <= b[_B_ROLL]
            and abs(np.float64(f[15])) <= b[_B_PITCH] and abs(np.float64(f[12])) <= b[_B_PITCH]
            and 0.0 <= sid <= 255.0 and sid == np.floor(sid)):
        return False
    v[0] = f[2]  # x
    v[1] = f[3]  # y
    v[2] = -np.float64(f[4])  # z up = −z down
    v[3] = f[5]  # vx
    v[4] = f[6]  # vy
    v[5] = -np.float64(f[7])  # vz up
    v[6] = f[12]  # γ
    v[7] = f[13]  # V
    v[8] = f[14]  # roll
    v[9] = f[15]  # pitch
    v[10] = f[16]  # yaw
    iv[1] = np.uint64(sid)
    return True


@njit(cache=True)
def _hsq(f, i32, v) -> bool:
    """HIL_STATE_QUATERNION: codec.decode_hil_state_t's value checks (f[2..5] q, f[6..8] rates,
    i32[9..11] lat, lon, alt)."""
    for j in range(2, 9):
        if not _finite(f[j]):
            return False
    q0, q1, q2 = np.float64(f[2]), np.float64(f[3]), np.float64(f[4])
    q3 = np.float64(f[5])
    qn = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3  # the same sum, in the same order, as codec's
    lat, lon = np.int64(i32[9]), np.int64(i32[10])  # widened: abs of int32's minimum overflows
    if not (abs(qn - 1.0) < 1e-3 and abs(lat) <= 900000000 and abs(lon) <= 1800000000):
        return False
    v[0] = f[6]
    v[1] = f[7]
    v[2] = f[8]
    v[3] = np.float64(i32[9]) * 1e-7
    v[4] = np.float64(i32[10]) * 1e-7
    v[5] = np.float64(i32[11]) * 1e-3
    return True


@njit(cache=True)
def _hac(f, pay, u64, iv, v, b) -> bool:
    """HIL_ACTUATOR_CONTROLS: codec.decode_actuator_t's checks on controls[0..6] (f[4..10])."""
    for j in range(4, 11):
        if not _finite(f[j]):
            return False
    c0, c1, c2, c3 = np.float64(f[4]), np.float64(f[5]), np.float64(f[6]), np.float64(f[7])
    c4, c5, c6 = np.float64(f[8]), np.float64(f[9]), np.float64(f[10])
    if not (abs(c0) <= b[_B_SURFACE] and abs(c1) <= b[_B_SURFACE]
            and b[_B_THR_MIN] <= c2 <= b[_B_THR_MAX] and abs(c3) <= b[_B_SURFACE]
            and abs(c4) <= b[_B_PHI_C] and abs(c5) <= b[_B_GAMMA_C]
            and 0.0 <= c6 <= b[_B_AIRSPEED]):
        return False
    for j in range(7):
        v[j] = f[4 + j]
    iv[1] = u64[1] & np.uint64(1)  # flags bit 0: lockstep
    iv[2] = np.uint64(1) if pay[80] & 128 else np.uint64(0)  # mode: MAV_MODE_FLAG_SAFETY_ARMED
    return True


@njit(cache=True)
def _sor(u16, iv, b) -> bool:
    """SERVO_OUTPUT_RAW: codec.decode_servo_t's check of servo1..8 (u16[2..9])."""
    for j in range(2, 10):
        if u16[j] < b[_B_PWM_MIN] or u16[j] > b[_B_PWM_MAX]:
            return False
    for j in range(8):
        iv[1 + j] = u16[2 + j]
    return True


@njit(cache=True)
def _nbr(f, u16, iv, v) -> bool:
    """DEBUG_FLOAT_ARRAY "NBR": codec.decode_neighbour_t's checks (u16[4] array_id, data[k] =
    f[5 + k])."""
    if u16[4] != 1:  # NBR_LAYOUT_VERSION
        return False
    for j in range(5, 21):
        if not _finite(f[j]):
            return False
    topo, valid = np.float64(f[18]), np.float64(f[19])
    if not (0.0 <= topo <= 255.0 and topo == np.floor(topo) and (valid == 0.0 or valid == 1.0)):
        return False
    for j in range(12):
        v[j] = f[5 + j]
    v[12] = np.float64(f[17]) + np.float64(f[20])  # θ = high part + low part
    iv[1] = np.uint64(topo)
    iv[2] = np.uint64(valid)
    return True


@njit(cache=True)
def _is_nbr(pay) -> bool:
    return pay[10] == 78 and pay[11] == 66 and pay[12] == 82 and pay[13] == 0  # b"NBR\0"


@njit(cache=True)
def _decode(msgid, data, p0, plen, pay, iv, v, b) -> int:
    """The kind of a frame with a good CRC: a hot message its checks accept (values in v, iv), or
    KIND_OTHER. `pay` is 8-byte aligned scratch; the payload is copied into it and zero-padded."""
    if msgid == 64:
        size = 8 + 4 * 16  # time_usec, x..az, covariance[0..6]: the fields decode reads
    elif msgid == 115:
        size = 48
    elif msgid == 93:
        size = 81
    elif msgid == 36:
        size = 20
    elif msgid == 350:
        size = 8 + 2 + 10 + 4 * 16  # time_usec, array_id, name, data[0..15]
    else:
        return KIND_OTHER
    m = plen if plen < size else size
    for k in range(m):
        pay[k] = data[p0 + k]
    for k in range(m, size):
        pay[k] = 0
    f = pay.view(np.float32)
    u64 = pay.view(np.uint64)
    iv[0] = u64[0]  # time_usec (SERVO_OUTPUT_RAW's is 32 bits)
    if msgid == 64:
        return KIND_LPNC if _lpnc(f, iv, v, b) else KIND_OTHER
    if msgid == 115:
        return KIND_HSQ if _hsq(f, pay.view(np.int32), v) else KIND_OTHER
    if msgid == 93:
        return KIND_HAC if _hac(f, pay, u64, iv, v, b) else KIND_OTHER
    if msgid == 36:
        iv[0] = pay.view(np.uint32)[0]
        return KIND_SOR if _sor(pay.view(np.uint16), iv, b) else KIND_OTHER
    if _is_nbr(pay):
        return KIND_NBR if _nbr(f, pay.view(np.uint16), iv, v) else KIND_OTHER
    return KIND_OTHER


@njit(cache=True)
def neighbour_records(data, offsets, skip_compid, pay, iv_out, v_out, ok):
    """The "NBR" rows of a clean tlog's DEBUG_FLOAT_ARRAY frames (their offsets from
    tlog_scan.scan): ok[k] when frame k's sender component is not `skip_compid` and it is an NBR
    that `codec.decode_neighbour_t` accepts, with time_usec, topology and valid in iv_out[k] and
    `_decode`'s values in v_out[k] (e_m, f̃, ė, f̃', θ = hi + lo)."""
    iv = np.zeros(9, dtype=np.uint64)
    v = np.zeros(13, dtype=np.float64)
    b = np.zeros(10, dtype=np.float64)  # the NBR checks use no bound
    for k in range(offsets.shape[0]):
        p = offsets[k]
        if data[p] == MAGIC_V2:
            hdr, compid = HDR_V2, data[p + 6]
        else:
            hdr, compid = HDR_V1, data[p + 4]
        ok[k] = (compid != skip_compid
                 and _decode(350, data, p + hdr, np.int64(data[p + 1]), pay, iv, v, b) == KIND_NBR)
        if ok[k]:
            iv_out[k, 0] = iv[0]
            iv_out[k, 1] = iv[1]
            iv_out[k, 2] = iv[2]
            for j in range(13):
                v_out[k, j] = v[j]


@njit(cache=True)
def _header(data, i, n):
    """The frame header at data[i] (a magic byte), as FrameScanner._one_frame reads it:
    (status, header length, payload length, incompat flags, seq, sysid, compid, msgid, frame
    length); status 0 a whole frame, 1 cut short by the datagram's end, 2 bad incompat flags."""
    avail = n - i
    if data[i] == MAGIC_V2:
        if avail < HDR_V2:
            return 1, 0, 0, 0, 0, 0, 0, 0, 0
        plen = np.int64(data[i + 1])
        incompat = np.int64(data[i + 2])
        msgid = (np.int64(data[i + 7]) | (np.int64(data[i + 8]) << 8)
                 | (np.int64(data[i + 9]) << 16))
        flen = HDR_V2 + plen + 2 + (SIG_LEN if incompat & IFLAG_SIGNED else 0)
        status = 2 if incompat & ~IFLAG_SIGNED else (1 if flen > avail else 0)
        return (status, HDR_V2, plen, incompat, np.int64(data[i + 4]), np.int64(data[i + 5]),
                np.int64(data[i + 6]), msgid, flen)
    if avail < HDR_V1:
        return 1, 0, 0, 0, 0, 0, 0, 0, 0
    plen = np.int64(data[i + 1])
    flen = HDR_V1 + plen + 2
    return (1 if flen > avail else 0, HDR_V1, plen, 0, np.int64(data[i + 2]),
            np.int64(data[i + 3]), np.int64(data[i + 4]), np.int64(data[i + 5]), flen)


@njit(cache=True)
def scan_datagram(data, n, decode, rec, iv, v, counts, pay, b) -> int:
    """Find and check every frame of data[:n]; returns how many have a good CRC, described in
    rec[k] = (start, length, header length, payload length, msgid, seq, sysid, compid, incompat,
    kind) with their values in iv[k], v[k] when `decode` (the link's fast_rx). `counts` is set to
    the datagram's framing refusals (C_*). The checks' order is FrameScanner._one_frame's."""
    counts[:] = 0
    i = 0
    k = 0
    while i < n:
        if data[i] != MAGIC_V2 and data[i] != MAGIC_V1:  # one parse error per run of junk
            j = i + 1
            while j < n and data[j] != MAGIC_V2 and data[j] != MAGIC_V1:
                j += 1
            counts[C_PARSE] += 1
            counts[C_JUNK] += j - i
            i = j
            continue
        status, hdr, plen, incompat, seq, sysid, compid, msgid, flen = _header(data, i, n)
        if status == 1:
            counts[C_TRUNC] += 1
            break
        if status == 2:
            counts[C_PARSE] += 1
            i += 1
            continue
        if msgid >= KNOWN.size or not KNOWN[msgid]:
            counts[C_UNKNOWN] += 1
            i += flen
            continue
        end = i + hdr + plen
        crc = _x25(data, i + 1, end, EXTRA[msgid])
        if data[end] != (crc & 0xFF) or data[end + 1] != (crc >> 8):
            counts[C_CRC] += 1
            i += flen
            continue
        r = rec[k]
        r[R_START], r[R_LEN], r[R_HDR], r[R_PLEN], r[R_MSGID] = i, flen, hdr, plen, msgid
        r[R_SEQ], r[R_SYSID], r[R_COMPID], r[R_INCOMPAT] = seq, sysid, compid, incompat
        r[R_KIND] = (_decode(msgid, data, i + hdr, plen, pay, iv[k], v[k], b) if decode
                     else KIND_OTHER)
        r[R_ADMITTED] = 0
        k += 1
        i += flen
    return k


@njit(cache=True)
def _nbr_rows(k, rec, iv, v, stats, sysid, time_us, valid, row) -> None:
    """The admitted NBR frames' values, in order: sysid, time_usec, valid and the row (e, f̃, ė,
    f̃̇, θ) into the Scan.nbr_* arrays, their count into stats."""
    m = 0
    for r in range(k):
        if rec[r, R_ADMITTED] and rec[r, R_KIND] == KIND_NBR:
            sysid[m] = rec[r, R_SYSID]
            time_us[m] = np.int64(iv[r, 0])  # a uint64 of 2^63 or more reads negative
            valid[m] = np.uint8(iv[r, 2])
            for j in range(13):
                row[m, j] = v[r, j]
            m += 1
    stats[S_NBR_ROWS] = m


@njit(cache=True)
def _admit(data, k, rec, masks, last_seq, stats, tlog, t_us, log) -> None:
    """FrameScanner._checked's sender check and `_sequence` for each of the k frames, in order,
    into rec[:, R_ADMITTED] and stats; then, when `log` and every admitted frame is a per-tick
    one, their tlog records (tlog.py's format: the big-endian µs stamp `t_us`, the frame) into
    `tlog`."""
    stats[:] = 0
    for r in range(k):
        sysid, compid, seq = rec[r, R_SYSID], rec[r, R_COMPID], rec[r, R_SEQ]
        if masks[M_ALLOWED, sysid] == 0:
            stats[S_UNKNOWN_SENDER] += 1
            continue
        key = (sysid << 8) | compid
        last = np.int64(last_seq[key])
        if last >= 0 and seq != last:  # the same seq again is a duplicate, not a loss
            gap = (seq - last - 1) & 0xFF
            if masks[M_PEER, sysid]:
                stats[S_SEQ_GAPS] += gap
            else:
                stats[S_SEQ_GAPS_FORWARDED] += gap
        last_seq[key] = seq
        rec[r, R_ADMITTED] = 1
        stats[S_ADMITTED] += 1
        if rec[r, R_KIND] == KIND_OTHER:
            stats[S_OTHER] += 1
    if not log or stats[S_OTHER] != 0 or stats[S_ADMITTED] == 0:
        return
    m = 0
    for r in range(k):
        if rec[r, R_ADMITTED]:
            start = rec[r, R_START]
            m = _record(tlog, m, t_us, data, start, start + rec[r, R_LEN])
    stats[S_TLOG_BYTES] = m


@njit(cache=True)
def ingest(data, n, decode, rec, iv, v, counts, pay, b, masks, last_seq, stats, tlog, t_us,
           log, rows, nbr_sysid, nbr_time_us, nbr_valid, nbr_row) -> int:
    """`scan_datagram`, then `_admit` on the frames it found, then (`rows`: the link has a
    neighbour sink) `_nbr_rows`: one call per datagram."""
    k = scan_datagram(data, n, decode, rec, iv, v, counts, pay, b)
    _admit(data, k, rec, masks, last_seq, stats, tlog, t_us, log)
    if rows:
        _nbr_rows(k, rec, iv, v, stats, nbr_sysid, nbr_time_us, nbr_valid, nbr_row)
    return k


class Scan:
    """The kernel's output buffers, allocated once per process (a datagram's results are read
    out into Python lists before any handler runs, so every link of the process shares them)."""

    def __init__(self) -> None:
        from . import codec

        self.rec = np.zeros((MAX_FRAMES, N_REC), dtype=np.int64)
        self.iv = np.zeros((MAX_FRAMES, 9), dtype=np.uint64)
        self.v = np.zeros((MAX_FRAMES, 13), dtype=np.float64)
        self.counts = np.zeros(5, dtype=np.int64)
        self.stats = np.zeros(N_STATS, dtype=np.int64)
        # a datagram's accepted NBR rows, for a link's neighbour sink
        self.nbr_sysid = np.zeros(MAX_FRAMES, dtype=np.int64)
        self.nbr_time_us = np.zeros(MAX_FRAMES, dtype=np.int64)
        self.nbr_valid = np.zeros(MAX_FRAMES, dtype=np.uint8)
        self.nbr_row = np.zeros((MAX_FRAMES, 13), dtype=np.float64)
        # a datagram's tlog records: its bytes and a stamp per frame
        self.tlog = np.zeros(MAX_BYTES + TLOG_STAMP_BYTES * MAX_FRAMES, dtype=np.uint8)
        self.pay = np.zeros(256, dtype=np.uint8)  # 8-byte aligned (numpy's allocation)
        self.bounds = np.array([codec.AIRSPEED_MAX_M_S, codec.ROLL_LIMIT_RAD,
                                codec.PITCH_LIMIT_RAD, codec.SURFACE_LIMIT, codec.THROTTLE_MIN,
                                codec.THROTTLE_MAX, codec.PHI_C_LIMIT_RAD, codec.GAMMA_C_LIMIT_RAD,
                                codec.PWM_MIN_US, codec.PWM_MAX_US], dtype=np.float64)


def byte_view(buf) -> np.ndarray:
    """The receive buffer (a bytearray) as the uint8 array the kernel reads, sharing its memory
    (the buffer then cannot be resized, which a datagram link's never is)."""
    return np.frombuffer(buf, dtype=np.uint8)


_scan = None


def shared_scan() -> Scan:
    global _scan
    if _scan is None:
        _scan = Scan()
    return _scan


def warm_up() -> float:
    """Compile `ingest` (or load it from numba's cache) on one frame of each per-tick message,
    before a process's loop starts; returns the seconds it took."""
    import time

    from firmware_py.base.structs import ActuatorCommand, NeighbourState, VehicleState

    from .link import Link

    t0 = time.perf_counter()
    frames: list = []
    link = Link("udpin:127.0.0.1:0", sysid=1, compid=1)
    link._transport.write = lambda data, counters: frames.append(bytes(data)) or True
    try:
        st = VehicleState(1)
        st.airspeed_m_s = 30.0
        link.send_state(st)
        link.send_actuator(ActuatorCommand(1))
        link.send_neighbour(NeighbourState(1))
        rx = Link("udpin:127.0.0.1:0", sysid=2, compid=1)
        try:
            rx.feed(b"".join(frames))
        finally:
            rx.close()
    finally:
        link.close()
    return time.perf_counter() - t0


_warm = False


def warm_up_once() -> float:
    """`warm_up()` the first time in this process; 0.0 after that."""
    global _warm
    if _warm:
        return 0.0
    _warm = True
    return warm_up()


# numba's cache watches this file only (firmware_py/base/kernel_cache.py)
guard_module(globals(), "frames.py", "tlog_scan.py")  # the layout; _x25, _record, EXTRA
