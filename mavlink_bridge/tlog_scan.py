"""A compiled walk over a clean .tlog: every record's frame checked (start, length, CRC with the
message's crc_extra) and the records of one message id kept, without building a message per
record. It is the fast path of `TlogReader.iter_msgid`; anything it does not recognise as a clean
record of a known common-dialect message (a corrupt or truncated record, a signed-flag other than
the signature bit, a message of another dialect) ends the walk with `clean = False`, and the
caller reads the file with the full reader instead, whose counts and errors are then the ones
reported. On a clean file both give the same counts (records = decoded, no errors).

The record layout is tlog.py's: an 8-byte big-endian timestamp, then one MAVLink 1 or 2 frame.
The CRC is MAVLink's X.25 (CRC-16/MCRF4XX) over the frame after its magic byte, then crc_extra.
`_x25` and the record writer `_record` are the ones the compiled receive and send paths use too
(rx_kernel.py, tx_kernel.py).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from firmware_py.base.kernel_cache import guard_module

from .frames import CRC_EXTRA, HDR_V1, HDR_V2, IFLAG_SIGNED, MAGIC_V1, MAGIC_V2, SIG_LEN

_MSGID_TABLE = 1 << 16  # common's ids are below this; a larger one is left to the full reader
EXTRA = np.zeros(_MSGID_TABLE, dtype=np.int64)
KNOWN = np.zeros(_MSGID_TABLE, dtype=np.bool_)
for _mid, _extra in CRC_EXTRA.items():
    if _mid < _MSGID_TABLE:
        EXTRA[_mid] = _extra[0]
        KNOWN[_mid] = True
TLOG_STAMP_BYTES = 8  # a record's big-endian µs timestamp
_MIN_RECORD = TLOG_STAMP_BYTES + HDR_V1 + 2  # the shortest: a MAVLink 1 frame, empty payload


@njit(cache=True)
def _record(tlog, m, t_us, frames, start, end) -> int:
    """A tlog record of frames[start:end] stamped `t_us`, written at tlog[m:]; returns the index
    after it."""
    for j in range(TLOG_STAMP_BYTES):
        tlog[m + j] = (t_us >> (8 * (TLOG_STAMP_BYTES - 1 - j))) & 0xFF
    m += TLOG_STAMP_BYTES
    for j in range(start, end):
        tlog[m] = frames[j]
        m += 1
    return m


@njit(cache=True)
def _x25(data, start, end, extra):
    crc = 0xFFFF
    for i in range(start, end):
        tmp = (np.int64(data[i]) ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    tmp = (extra ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@njit(cache=True)
def _walk(data, extra_of, known, want, want_sysid, ts_out, off_out):
    """(records, kept, clean): kept records of msgid `want` (every record when `want` is −1; and
    of sender `want_sysid`, unless it is −1) have their timestamp in ts_out and their frame's
    offset in off_out."""
    n = data.shape[0]
    o = 0
    records = 0
    kept = 0
    while o < n:
        p = o + 8
        if p >= n:
            return records, kept, False
        m = data[p]
        if m == MAGIC_V2:
            if p + HDR_V2 > n:
                return records, kept, False
            plen = np.int64(data[p + 1])
            incompat = np.int64(data[p + 2])
            if incompat & ~IFLAG_SIGNED:
                return records, kept, False
            msgid = (np.int64(data[p + 7]) | (np.int64(data[p + 8]) << 8)
                     | (np.int64(data[p + 9]) << 16))
            sysid = np.int64(data[p + 5])
            hdr = HDR_V2
            flen = HDR_V2 + plen + 2 + (SIG_LEN if incompat & 1 else 0)
        elif m == MAGIC_V1:
            if p + HDR_V1 > n:
                return records, kept, False
            plen = np.int64(data[p + 1])
            msgid = np.int64(data[p + 5])
            sysid = np.int64(data[p + 3])
            hdr = HDR_V1
            flen = HDR_V1 + plen + 2
        else:
            return records, kept, False
        if p + flen > n or msgid >= known.shape[0] or not known[msgid]:
            return records, kept, False
        end = p + hdr + plen
        crc = _x25(data, p + 1, end, extra_of[msgid])
        if data[end] != (crc & 0xFF) or data[end + 1] != (crc >> 8):
            return records, kept, False
        records += 1
        if (want < 0 or msgid == want) and (want_sysid < 0 or sysid == want_sysid):
            ts = np.int64(0)
            for i in range(8):
                ts = (ts << 8) | np.int64(data[o + i])
            ts_out[kept] = ts
            off_out[kept] = p
            kept += 1
        o = p + flen
    return records, kept, True


def scan(data: bytes, msgid: int, sysid: int | None = None):
    """(records, timestamps µs, frame offsets) of the records of `msgid` (every record's when
    `msgid` is −1; from `sysid`, when given) in a clean tlog buffer, or None when the buffer is
    not one (the caller then uses the full reader)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    cap = len(data) // _MIN_RECORD + 1
    ts = np.empty(cap, dtype=np.int64)
    off = np.empty(cap, dtype=np.int64)
    records, kept, clean = _walk(buf, EXTRA, KNOWN, int(msgid),
                                 -1 if sysid is None else int(sysid), ts, off)
    if not clean:
        return None
    # the walk builds the big-endian timestamp in an int64: its uint64 view is the reader's value
    # (a damaged timestamp at or past 2⁶³ read as negative before 2026-12-18)
    return int(records), ts[:kept].view(np.uint64), off[:kept]


# numba's cache watches this file only (firmware_py/base/kernel_cache.py)
guard_module(globals(), "frames.py")  # CRC_EXTRA and the header layout
