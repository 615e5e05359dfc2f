""".tlog files: the format MAVProxy, Mission Planner and QGroundControl write.

A record is an 8-byte big-endian timestamp (µs since the Unix epoch, wall clock) followed by one
raw MAVLink frame (v1 or v2, signed or not). No file header. pymavlink's
`mavutil.mavlink_connection("x.tlog")` and `mavlogdump.py` read it.
"""
from __future__ import annotations

import os
import struct
import time

from firmware_py.base.errors import UserError

from .frames import (
    CRC_EXTRA,
    FAST_UNPACK,
    HDR_V1,
    HDR_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    SIG_LEN,
    ZERO_PAD,
    FastMessage,
    crc_with_extra,
    decode_frame,
    fast_name,
)

_TS = struct.Struct(">Q")
_DFA = 350  # DEBUG_FLOAT_ARRAY: its FastMessage carries the name, as the link's does
_MAX_ERRORS_KEPT = 100
# resync accepts a candidate record only if its timestamp is this close to the last good one
_RESYNC_WINDOW_US = 3600 * 1_000_000
# From this size on, iteration first walks the file with the compiled scan (tlog_scan.py): on a
# clean file it checks every frame and CRC at once, and the records are then read without the
# per-record framing and CRC of the full reader (a 120 s firmware log, 421 000 records, lazy:
# 0.65 → 0.45 s, the kernel's load included). Below it, loading the kernel costs more than it
# saves.
CLEAN_WALK_MIN_BYTES = 1 << 20


class TlogWriter:
    """Appends (timestamp, frame) records; buffered, flushed on close."""

    def __init__(self, path) -> None:
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "wb", buffering=1 << 16)
        except OSError as e:
            raise UserError(f"{self.path}: cannot write tlog: {e.strerror}") from None
        self.records = 0

    def write(self, frame, t_us: int | None = None) -> None:
        if t_us is None:
            t_us = time.time_ns() // 1000
        self._f.write(_TS.pack(t_us))
        self._f.write(frame)
        self.records += 1

    def write_records(self, data, count: int) -> None:
        """`count` whole records already in the format (the compiled receive path writes a
        datagram's: rx_kernel.ingest)."""
        self._f.write(data)
        self.records += count

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_foreign = None


def _foreign_dialect():
    """ardupilotmega's crc_extra and names, to check and name frames common does not define."""
    global _foreign
    if _foreign is None:
        from pymavlink.dialects.v20 import ardupilotmega as apm
        _foreign = ({mid: bytes((c.crc_extra,)) for mid, c in apm.mavlink_map.items()},
                    {mid: c.msgname for mid, c in apm.mavlink_map.items()})
    return _foreign


class TlogReader:
    """Iterate (timestamp_us, pymavlink message) in file order; never raises on bad content.

    After (or during) iteration:
      `records`        records read (decoded + undecoded + bad CRC)
      `decoded`        messages yielded
      `undecoded`      {name or msgid: count} of valid frames the common dialect does not define
                       (named from ardupilotmega where it knows them)
      `crc_errors`     records whose frame CRC is wrong (skipped)
      `errors`         [(byte offset, reason)] of corruption met (first 100 kept), `n_errors` all
      `end_offset`     byte offset just after the last good record
      `stop_reason`    None after a clean end of file, else why reading stopped (truncation)
    With `resync` (default) a corrupt region is skipped to the next plausible record; without,
    reading stops at the first corruption.
    With `lazy`, the per-tick messages (`frames.FAST_MSGIDS`: states, actuators, SERVO_OUTPUT_RAW,
    DEBUG_FLOAT_ARRAY) are yielded as `frames.FastMessage`s: ids, sender and frame at hand, the
    pymavlink message built only when a field is read (same values); `unpacked()` gives the
    payload's fields without it. Their payload is a fixed-size unpack that cannot fail, so the
    counts and errors are the same as without.
    """

    def __init__(self, path, *, resync: bool = True, lazy: bool = False) -> None:
        self.path = os.fspath(path)
        try:
            with open(self.path, "rb") as f:
                self._data = f.read()
        except OSError as e:
            raise UserError(f"{self.path}: cannot read tlog: {e.strerror}") from None
        self.resync = resync
        self.lazy = lazy
        self.records = 0
        self.decoded = 0
        self.undecoded: dict = {}
        self.crc_errors = 0
        self.errors: list = []
        self.n_errors = 0
        self.end_offset = 0
        self.stop_reason = None
        self.size = len(self._data)
        # Called as on_undecoded(t_us, frame, msgid), in file order, for each CRC-valid frame of a
        # dialect other than common (which the iteration does not yield).
        self.on_undecoded = None

    def _error(self, offset: int, reason: str) -> None:
        self.n_errors += 1
        if len(self.errors) < _MAX_ERRORS_KEPT:
            self.errors.append((offset, reason))

    def _frame_len(self, data, p):
        """(header len, payload len, msgid, frame len) of a frame at p, or None if no start."""
        n = len(data)
        if p >= n:
            return None
        m = data[p]
        if m == MAGIC_V2:
            if p + HDR_V2 > n:
                return (HDR_V2, 0, -1, HDR_V2)
            plen, incompat = data[p + 1], data[p + 2]
            if incompat & ~IFLAG_SIGNED:
                return None
            msgid = data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16)
            return HDR_V2, plen, msgid, HDR_V2 + plen + 2 + (SIG_LEN if incompat & 1 else 0)
        if m == MAGIC_V1:
            if p + HDR_V1 > n:
                return (HDR_V1, 0, -1, HDR_V1)
            return HDR_V1, data[p + 1], data[p + 5], HDR_V1 + data[p + 1] + 2
        return None

    def _crc_state(self, data, p, hdr, plen, msgid):
        """True good CRC, False bad CRC, None unknown message (no crc_extra to check with)."""
        extra = CRC_EXTRA.get(msgid)
        if extra is None:
            extra = _foreign_dialect()[0].get(msgid)
            if extra is None:
                return None
        end = p + hdr + plen
        crc = crc_with_extra(data[p + 1:end], extra)
        return data[end] == (crc & 0xFF) and data[end + 1] == (crc >> 8)

    def _resync_from(self, data, o, last_ts):
        """The offset of the next record that looks real (CRC-valid frame, plausible time)."""
        n = len(data)
        p = o + 1
        while p + 8 < n:
            q2 = data.find(b"\xfd", p + 8)
            q1 = data.find(b"\xfe", p + 8)
            cands = [q for q in (q2, q1) if q >= 0]
            if not cands:
                return None
            q = min(cands)
            r = q - 8
            fl = self._frame_len(data, q)
            if fl is not None and fl[2] >= 0 and q + fl[3] <= n:
                ts = _TS.unpack_from(data, r)[0]
                if last_ts is None or abs(ts - last_ts) <= _RESYNC_WINDOW_US:
                    if self._crc_state(data, q, fl[0], fl[1], fl[2]):
                        return r
            p = r + 1
        return None

    def _skip_bad_record(self, data, o, last_ts, no_resync_reason):
        """After a bad record at o: the offset to go on from, or None (with `stop_reason` set)
        when reading stops there (`resync` off, or nothing plausible left in the file)."""
        if not self.resync:
            self.stop_reason = no_resync_reason
            return None
        r = self._resync_from(data, o, last_ts)
        if r is None:
            self.stop_reason = f"corrupt from byte {o} to the end of the file"
        return r

    def __iter__(self):
        if self.size >= CLEAN_WALK_MIN_BYTES:
            from . import tlog_scan  # compiled: imported where it is used

            found = tlog_scan.scan(self._data, -1)
            if found is not None:
                return self._iter_clean(*found)
        return self._iter_records()

    def _iter_clean(self, records: int, ts_us, offsets):
        """The records of a file the compiled walk found clean (every frame whole, of a known
        common-dialect id, its CRC right): what `_iter_records` yields for it, with the same
        counts, without checking each frame again."""
        data = self._data
        for ts, p in zip(ts_us.tolist(), offsets.tolist()):
            self.records += 1
            if data[p] == MAGIC_V2:
                hdr, plen = HDR_V2, data[p + 1]
                flen = HDR_V2 + plen + 2 + (SIG_LEN if data[p + 2] & IFLAG_SIGNED else 0)
                msgid = data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16)
            else:
                hdr, plen = HDR_V1, data[p + 1]
                flen = HDR_V1 + plen + 2
                msgid = data[p + 5]
            self.end_offset = p + flen
            msg = self._message(bytearray(data[p:p + flen]), hdr, plen, msgid, p - 8)
            if msg is not None:
                yield ts, msg

    def _message(self, frame: bytearray, hdr: int, plen: int, msgid: int, offset: int):
        """The message of the CRC-checked frame of the record at `offset` (a FastMessage of a
        per-tick id when lazy), counted as decoded; None, the error recorded, when pymavlink
        refuses it."""
        if self.lazy and msgid in FAST_UNPACK:
            msg = _fast_message(frame, hdr, plen, msgid)
        else:
            try:
                msg = _decode(frame, hdr, plen, msgid)
            except Exception as e:  # a frame pymavlink refuses although its CRC is right
                self._error(offset, f"undecodable message id {msgid}: {e}")
                return None
        self.decoded += 1
        return msg

    def _iter_records(self):
        """Record by record: each frame's start, length and CRC checked here, a corrupt region
        reported (with its offset) and skipped or the end of the reading."""
        data = self._data
        n = len(data)
        o = 0
        last_ts = None
        while o < n:
            if o + 8 >= n:
                self.stop_reason = f"truncated record at byte {o}: {n - o} bytes left, no frame"
                return
            fl = self._frame_len(data, o + 8)
            if fl is None:
                self._error(o, "corrupt: no MAVLink frame start after the timestamp")
                o = self._skip_bad_record(data, o, last_ts, f"corrupt record at byte {o}")
                if o is None:
                    return
                continue
            hdr, plen, msgid, flen = fl
            if msgid < 0 or o + 8 + flen > n:
                self.stop_reason = (f"truncated record at byte {o}: frame needs {flen} bytes, "
                                    f"{n - o - 8} left")
                return
            ts = _TS.unpack_from(data, o)[0]
            p = o + 8
            self.records += 1
            ok = self._crc_state(data, p, hdr, plen, msgid)
            if ok is False:
                self.crc_errors += 1
                self._error(o, f"CRC error in message id {msgid}")
                o = self._skip_bad_record(data, o, last_ts, f"CRC error at byte {o}")
                if o is None:
                    return
                continue
            last_ts = ts
            self.end_offset = o + 8 + flen
            if msgid not in CRC_EXTRA:
                name = _foreign_dialect()[1].get(msgid, msgid)
                self.undecoded[name] = self.undecoded.get(name, 0) + 1
                if self.on_undecoded is not None:  # e.g. playback, which forwards every frame
                    self.on_undecoded(ts, bytes(data[p:p + flen]), msgid)
                o += 8 + flen
                continue
            msg = self._message(bytearray(data[p:p + flen]), hdr, plen, msgid, o)
            o += 8 + flen
            if msg is not None:
                yield ts, msg

    def iter_msgid(self, msgid: int, sysid: int | None = None):
        """(timestamp_us, FastMessage) of the records of one per-tick message id
        (`frames.FAST_MSGIDS`) only, from `sysid` only when given, in file order; afterwards
        the counts are those a full iteration leaves. A clean file is walked by the compiled
        scan (tlog_scan.py: every record's frame and CRC checked, no message built for the
        others); any other is read by the full iteration, lazy (this reader becomes lazy), and
        filtered, so its errors, resync and counts are the usual ones."""
        if msgid not in FAST_UNPACK:
            raise ValueError(f"iter_msgid: message id {msgid} is not one of the per-tick ones")
        found = self._clean_records_of(msgid, sysid)
        if found is None:
            self.lazy = True
            for ts, msg in self._iter_records():  # not clean: no second walk
                if msg.get_msgId() == msgid and (sysid is None or msg.get_srcSystem() == sysid):
                    yield ts, msg
            return
        ts_us, offsets = found
        data = self._data
        for ts, p in zip(ts_us.tolist(), offsets.tolist()):
            v2 = data[p] == MAGIC_V2
            hdr, plen = (HDR_V2 if v2 else HDR_V1), data[p + 1]
            flen = hdr + plen + 2 + (SIG_LEN if v2 and data[p + 2] & IFLAG_SIGNED else 0)
            yield ts, _fast_message(bytearray(data[p:p + flen]), hdr, plen, msgid)


    def _clean_records_of(self, msgid: int, sysid: int | None):
        """(timestamps µs, frame offsets) of the records of `msgid` (from `sysid`, when given) of a
        clean file, walked once by the compiled scan, the counts then those a full iteration
        leaves; None (the counts untouched) when the file is not clean."""
        from . import tlog_scan  # compiled: imported where it is used

        found = tlog_scan.scan(self._data, msgid, sysid)
        if found is None:
            return None
        records, ts_us, offsets = found
        self.records += records
        self.decoded += records
        self.end_offset = self.size
        return ts_us, offsets


def neighbour_rows(reader: "TlogReader", sysid: int, skip_compid: int):
    """The NBR rows that `sysid` sent in a clean log, decoded by the compiled receive path's own
    checks (rx_kernel.neighbour_records): (time_usec uint64[K], valid bool[K], e_m [K, 3],
    θ [K]) in file order, the rows `codec.decode_neighbour_t` accepts, from a sender component
    other than `skip_compid`; the reader's counts are then those `iter_msgid` leaves. None when
    the log is not clean (the counts untouched: the caller reads it with `iter_msgid`)."""
    import numpy as np

    from . import rx_kernel  # compiled: imported where it is used

    found = reader._clean_records_of(_DFA, sysid)
    if found is None:
        return None
    offsets = found[1]
    n = len(offsets)
    iv = np.zeros((n, 3), dtype=np.uint64)
    v = np.zeros((n, 13), dtype=np.float64)
    ok = np.zeros(n, dtype=np.bool_)
    rx_kernel.neighbour_records(np.frombuffer(reader._data, dtype=np.uint8), offsets,
                                int(skip_compid), rx_kernel.shared_scan().pay, iv, v, ok)
    return iv[ok, 0], iv[ok, 2] == 1, v[ok, 0:3], v[ok, 12]


def _decode(frame: bytearray, hdr: int, plen: int, msgid: int):
    """The pymavlink message of a CRC-checked frame (raises what pymavlink raises)."""
    v2 = hdr == HDR_V2
    return decode_frame(frame, hdr, plen, msgid, frame[4] if v2 else frame[2],
                        frame[5] if v2 else frame[3], frame[6] if v2 else frame[4],
                        frame[2] if v2 else 0, frame[3] if v2 else 0)


def _fast_message(frame: bytearray, hdr: int, plen: int, msgid: int) -> FastMessage:
    """The FastMessage of a CRC-checked frame of a per-tick message id."""
    if hdr == HDR_V2:
        msg = FastMessage(frame, hdr, plen, msgid, frame[4], frame[5], frame[6], frame[2])
    else:
        msg = FastMessage(frame, hdr, plen, msgid, frame[2], frame[3], frame[4], 0)
    if msgid == _DFA:  # the 10-byte name after time_usec and array_id (offset 10)
        nm = bytes(frame[hdr + 10:hdr + min(plen, 20)])
        msg.name = fast_name(nm + ZERO_PAD[10 - len(nm)])  # trimmed zeros back
    return msg


def read_tlog(path, *, resync: bool = True, lazy: bool = False) -> TlogReader:
    """`for t_us, msg in read_tlog(path): ...`; the returned reader holds the counts afterwards."""
    return TlogReader(path, resync=resync, lazy=lazy)
