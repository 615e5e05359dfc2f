"""The receive path of a link: a pure frame scanner, bytes in, checked and typed messages out.

No socket: a transport (transport.py) hands it what it read, and a test or a fuzzer can hand it
bytes directly (`FrameScanner.feed`). Each frame is checked (magic, header flags, length, CRC
with the message's CRC_EXTRA, sender, signature and its timestamp window), counted under the
reason it was refused (`Counters`), and delivered as `handler(msg, struct_or_None)`; the per-tick
messages are decoded straight into the sender's struct (`codec.*_t`) with a `frames.FastMessage`
standing in for the pymavlink object. A datagram is parsed on its own (MAVLink over UDP never
splits a frame across datagrams); a stream keeps its partial frame for the next read.
"""
from __future__ import annotations

import hashlib
import struct
import time

import numpy as np

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)

from . import codec
from .counters import Counters
from .frames import (
    CRC_EXTRA,
    DECODE_UNPACK,
    FAST_UNPACK,
    HDR_V1,
    HDR_V2,
    IFLAG_SIGNED,
    MAGIC_V1,
    MAGIC_V2,
    NAMES,
    SIG_LEN,
    ZERO_PAD,
    FastMessage,
    crc_with_extra,
    decode_frame,
)

__all__ = ["FrameScanner"]

_SIG_WINDOW = 6000 * 1000  # a new signing stream may be ≤ 1 min (10 µs units) behind us
_unpack_hdr_v2 = struct.Struct("<BBBBBBBHB").unpack_from
_unpack_hdr_v1 = struct.Struct("<BBBBBB").unpack_from
_unpack_sig_ts = struct.Struct("<IH").unpack_from


def _discard(msg, obj) -> None:
    """The handler of a `feed` given none."""


_rk = None


def _rx_kernel():
    """rx_kernel.py, imported on the first datagram (it imports numba: ~0.2 s, which a process
    that only sends or reads tlogs does not pay). Loading its kernel from numba's cache takes
    ~0.1–0.5 s more on that first call, so a loop that must not stall calls
    `rx_kernel.warm_up_once()` before it starts (Host.prepare and run_sim do)."""
    global _rk
    if _rk is None:
        from . import rx_kernel

        _rk = rx_kernel
    return _rk


class FrameScanner:
    """Checks, counts and delivers the frames of one link's received bytes."""

    def __init__(self, counters: Counters, *, key=None, mav=None, allowed_sysids=None,
                 peer_sysids=None, tlog=None) -> None:
        self.counters = counters
        self._key = key  # the signing key (None: an unsigned link)
        self.mav = mav  # the link's pymavlink MAVLink object (its signing state)
        # allowed_sysids and peer_sysids as the compiled admission reads them (rx_kernel.py:
        # M_ALLOWED, M_PEER rows, one byte per system id); set through the properties below
        self._masks = np.ones((2, 256), dtype=np.uint8)
        self.allowed_sysids = allowed_sysids
        self.peer_sysids = peer_sysids
        self._tlog = tlog
        self._stream_ts: dict = {}  # (link_id, sysid, compid) → last accepted signing timestamp
        # (sysid << 8 | compid) → last sequence number, −1 before the first: the Python path and
        # the compiled admission count gaps on the same array
        self._last_seq = np.full(1 << 16, -1, dtype=np.int16)
        self._last_seq_py = memoryview(self._last_seq)  # its items as Python ints (Python path)
        self._sink = None  # the current read's handler
        self._n_delivered = 0
        # Accepted DEBUG_FLOAT_ARRAY "NBR" go to neighbour_sink(count, sysids, times_us, valid,
        # rows) instead of the handler when one is set (the firmware's: MavPort), by every path:
        # arrays of at least `count` (int64 sysids, int64 time_usec, uint8 valid, float64 [., 13]:
        # e, f̃, ė, f̃̇, θ), valid only during the call; a time_usec of 2^63 or more (MAVLink's is
        # uint64) reads negative, as int64 of its bits. The compiled path hands over a
        # datagram's rows at once, before its other messages, and writes no NeighbourState:
        # `neighbours` is only the handler's.
        self.neighbour_sink = None
        self._one_sysid = np.zeros(1, dtype=np.int64)  # one row for the sink (Python paths)
        self._one_time_us = np.zeros(1, dtype=np.int64)
        self._one_valid = np.zeros(1, dtype=np.uint8)
        self._one_row = np.zeros((1, 13))
        # per-sender typed buffers, allocated on a sender's first message (≤ 256 each)
        self.states: dict = {}
        self.actuators: dict = {}
        self.neighbours: dict = {}
        self.telemetry: dict = {}
        # the fast receive path for the per-tick messages (off: every message through
        # pymavlink's classes; the tests compare both). Never used on a signing link.
        self.fast_rx = True
        # a datagram's frames found and the per-tick ones checked by the compiled scan
        # (rx_kernel.py; off: the Python path below, which it reproduces; the tests compare both)
        self.rx_kernel = True
        self._view_src = None  # the receive buffer whose uint8 view is cached in _view
        self._feed_buf = bytearray()  # `feed`'s copy of the datagram it was given
        self._view = None

    @property
    def allowed_sysids(self):
        """The senders admitted (None: every one); others are dropped as unknown_sender."""
        return self._allowed_sysids

    @allowed_sysids.setter
    def allowed_sysids(self, sysids) -> None:
        self._allowed_sysids = sysids
        self._set_mask(0, sysids)

    @property
    def peer_sysids(self):
        """The systems at the other end of the link (None: every sender): the gaps of other
        senders' sequences are counted as seq_gaps_forwarded."""
        return self._peer_sysids

    @peer_sysids.setter
    def peer_sysids(self, sysids) -> None:
        self._peer_sysids = sysids
        self._set_mask(1, sysids)

    def _set_mask(self, row: int, sysids) -> None:
        mask = self._masks[row]
        mask[:] = 1 if sysids is None else 0
        if sysids is not None:
            for s in sysids:
                if 0 <= s < 256:  # another id is no MAVLink system: it admits no frame
                    mask[s] = 1

    def begin(self, handler) -> None:
        self._sink = handler
        self._n_delivered = 0

    def end(self) -> int:
        self._sink = None
        return self._n_delivered

    def feed(self, data: bytes, handler=None) -> int:
        """Parse `data` as one received datagram; returns the messages delivered."""
        # begin() and end() inline: the replay feeds every logged datagram through here. The
        # data is copied into one buffer kept for the next feed, as a link reads every datagram
        # into its one receive buffer: what the handlers get are copies of its frames, and the
        # compiled path keeps its view of the buffer instead of making one per datagram.
        n = len(data)
        buf = self._feed_buf
        if len(buf) < n:
            buf = self._feed_buf = bytearray(n)  # grows to the largest datagram fed
        buf[:n] = data
        self._sink = handler if handler is not None else _discard
        self._n_delivered = 0
        try:
            self.ingest_datagram(buf, n)
        finally:
            self._sink = None
        return self._n_delivered

    def _skip_junk(self, buf, i, n) -> int:
        """Count the bytes before the next frame magic as one parse error; return its index."""
        j2, j1 = buf.find(b"\xfd", i, n), buf.find(b"\xfe", i, n)
        j = min(j for j in (j2, j1, n) if j >= 0)
        self.counters.parse_errors += 1
        self.counters.junk_bytes += j - i
        return j

    def ingest_datagram(self, buf, n) -> None:
        c = self.counters
        c.datagrams_in += 1
        c.bytes_in += n
        if self.rx_kernel and self._key is None and self._ingest_compiled(buf, n):
            return
        i = 0
        while i < n:
            b = buf[i]
            if b != MAGIC_V2 and b != MAGIC_V1:
                i = self._skip_junk(buf, i, n)
                continue
            i = self._one_frame(buf, i, n, False)

    def ingest_stream(self, buf) -> int:
        """Parse as many whole frames of a stream buffer as there are; returns bytes consumed."""
        n = len(buf)
        i = 0
        while i < n:
            b = buf[i]
            if b != MAGIC_V2 and b != MAGIC_V1:
                i = self._skip_junk(buf, i, n)
                continue
            k = self._one_frame(buf, i, n, True)
            if k < 0:  # incomplete frame: wait for more bytes
                return i
            i = k
        return i

    def _one_frame(self, buf, i, n, stream) -> int:  # noqa: C901, PLR0915 -- per-frame receive path; not split yet
        """Check and deliver the frame at buf[i] (a magic byte); returns the next index.

        Stream links return −1 for an incomplete frame and resync one byte after a bad one (its
        length byte may be the damaged one); datagram links skip the frame's declared length."""
        c = self.counters
        avail = n - i
        if buf[i] == MAGIC_V2:
            if avail < HDR_V2:
                if stream:
                    return -1
                c.truncated += 1
                return n
            _, plen, incompat, _, seq, sysid, compid, mlo, mhi = _unpack_hdr_v2(buf, i)
            msgid = mlo | (mhi << 16)
            hdr = HDR_V2
            if incompat & ~IFLAG_SIGNED:
                c.parse_errors += 1
                return i + 1
            signed = incompat & IFLAG_SIGNED
            flen = HDR_V2 + plen + 2 + (SIG_LEN if signed else 0)
        else:
            if avail < HDR_V1:
                if stream:
                    return -1
                c.truncated += 1
                return n
            _, plen, seq, sysid, compid, msgid = _unpack_hdr_v1(buf, i)
            hdr = HDR_V1
            signed = incompat = 0
            flen = HDR_V1 + plen + 2
        if flen > avail:
            if stream:
                return -1
            c.truncated += 1
            return n
        extra = CRC_EXTRA.get(msgid)
        if extra is None:
            c.unknown_msgid += 1
            return i + (1 if stream else flen)
        end = i + hdr + plen
        crc = crc_with_extra(buf[i + 1:end], extra)
        if buf[end] != (crc & 0xFF) or buf[end + 1] != (crc >> 8):
            c.crc_errors += 1
            return i + (1 if stream else flen)
        nxt = i + flen
        self._checked(buf[i:nxt], buf, i, hdr, plen, msgid, seq, sysid, compid, incompat, signed)
        return nxt

    def feed_checked(self, frame, hdr, plen, msgid, seq, sysid, compid, incompat,
                     handler) -> int:
        """One datagram holding exactly one whole frame that the caller has already parsed and
        CRC-checked against the common dialect (the .tlog reader: its header fields, a known
        msgid, a good CRC): counted and delivered as `feed(frame, handler)` would, without
        parsing the header and computing the CRC again. `frame` is kept, not copied (the
        delivered FastMessage holds it): the caller must not change it."""
        c = self.counters
        c.datagrams_in += 1
        c.bytes_in += len(frame)
        self._sink = handler
        self._n_delivered = 0
        try:
            self._checked(frame, frame, 0, hdr, plen, msgid, seq, sysid, compid,
                          incompat if hdr == HDR_V2 else 0, incompat & IFLAG_SIGNED)
        finally:
            self._sink = None
        return self._n_delivered

    def feed_message(self, msg, handler) -> int:
        """A message read from a .tlog, as one datagram: a `FastMessage` of the lazy reader
        (parsed and CRC-checked there) through `feed_checked`, any other through `feed`."""
        if type(msg) is FastMessage:
            return self.feed_checked(msg._frame, msg._hdr_len, msg._plen, msg._msgid, msg._seq,
                                     msg._sysid, msg._compid, msg._incompat, handler)
        return self.feed(msg.get_msgbuf(), handler)

    def _checked(self, frame, buf, i, hdr, plen, msgid, seq, sysid, compid, incompat,
                 signed) -> None:
        """A whole frame with a good CRC (`frame` = buf[i:i + its length]): sender, signature and
        sequence checks, then the typed delivery (the fast path for the per-tick messages)."""
        c = self.counters
        if self.allowed_sysids is not None and sysid not in self.allowed_sysids:
            c.dropped["unknown_sender"] += 1
            return
        if self._key is not None and not self._signature_ok(frame, signed, sysid, compid):
            c.dropped["bad_signature"] += 1
            return
        self._sequence(sysid, compid, seq)
        if msgid in FAST_UNPACK and self.fast_rx and self._key is None:
            self._fast_frame(buf, frame, i, hdr, plen, msgid, seq, sysid, compid, incompat)
            return
        self._slow_frame(frame, hdr, plen, msgid, seq, sysid, compid, incompat)

    def _sequence(self, sysid, compid, seq) -> None:
        """Count the messages missing from this sender's sequence numbers."""
        key = (sysid << 8) | compid
        seqs = self._last_seq_py
        last = seqs[key]
        if last >= 0 and seq != last:  # the same seq again is a duplicate, not a loss
            gap = (seq - last - 1) & 0xFF
            if gap:
                peers = self.peer_sysids
                if peers is None or sysid in peers:
                    self.counters.seq_gaps += gap
                else:
                    self.counters.seq_gaps_forwarded += gap
        seqs[key] = seq

    def _slow_frame(self, frame, hdr, plen, msgid, seq, sysid, compid, incompat) -> None:
        """A message through pymavlink's classes (any id the fast path does not decode)."""
        try:
            msg = decode_frame(frame, hdr, plen, msgid, seq, sysid, compid,
                               incompat if hdr == HDR_V2 else 0, 0)
        except Exception:  # pymavlink refusing a frame we passed (e.g. a bad string field)
            self.counters.parse_errors += 1
            return
        if self._key is not None:  # verified above (pymavlink's decoder here holds no key)
            msg._signed = True
            msg._link_id = frame[-13]
        self._count_in(msgid, frame)
        self._typed(msg, msgid, sysid)

    def _ingest_compiled(self, buf, n) -> bool:
        """`ingest_datagram` through the compiled kernel (rx_kernel.ingest): its framing counts,
        the frames it found and admitted as `_checked` does (sender, sequence), each per-tick
        message it accepted delivered by `_deliver_compiled`, every other frame through
        `_fast_frame` or `_slow_frame` as before. When every frame admitted is a per-tick one
        (a flight's datagrams) the kernel also wrote their tlog records, stamped with one read of
        the clock for the datagram. False (nothing done): a datagram too large for its buffers.
        The datagram's refusals and gaps are counted before its frames are handed over, and its
        frames logged before they are handled (the Python path counts and logs each where it
        meets it): only a handler reading the link's counters or log in the middle of a
        datagram could tell."""
        rk = _rx_kernel()
        if n > rk.MAX_BYTES:
            return False
        sc = rk.shared_scan()
        if buf is not self._view_src:
            self._view = rk.byte_view(buf)
            self._view_src = buf
        tl = self._tlog
        sink = self.neighbour_sink
        k = rk.ingest(self._view, n, self.fast_rx, sc.rec, sc.iv, sc.v, sc.counts, sc.pay,
                      sc.bounds, self._masks, self._last_seq, sc.stats, sc.tlog,
                      0 if tl is None else time.time_ns() // 1000, tl is not None,
                      sink is not None, sc.nbr_sysid, sc.nbr_time_us, sc.nbr_valid, sc.nbr_row)
        if not k:
            self._count_scan(sc.counts, None)
            return True
        c = self.counters
        n_admitted, tlog_bytes, n_rows = self._count_scan(sc.counts, sc.stats)
        # read out before any handler runs: the buffers are shared by every link
        recs, ivs, vs = sc.rec[:k].tolist(), sc.iv[:k].tolist(), sc.v[:k].tolist()
        logged = tlog_bytes > 0
        if logged:  # every admitted frame a per-tick one, logged by the kernel
            tl.write_records(sc.tlog[:tlog_bytes], n_admitted)
            c.msgs_in += n_admitted
        nbr = rk.KIND_NBR if n_rows else -1  # the kind the sink has taken
        if n_rows:
            self._n_delivered += n_rows
            sink(n_rows, sc.nbr_sysid, sc.nbr_time_us, sc.nbr_valid, sc.nbr_row)
        by_type = c.in_by_type
        for (i, flen, hdr, plen, msgid, seq, sysid, compid, incompat, kind, admitted), iv, v in \
                zip(recs, ivs, vs):
            if not admitted:
                continue
            if kind != rk.KIND_OTHER:
                if logged:  # _count_in's name count; its message count and record are made
                    name = NAMES[msgid]
                    by_type[name] = by_type.get(name, 0) + 1
                    if kind == nbr:
                        continue
                    frame = buf[i:i + flen]
                else:
                    frame = buf[i:i + flen]
                    self._count_in(msgid, frame)
                    if kind == nbr:
                        continue
                self._deliver_compiled(kind, frame, hdr, plen, msgid, seq, sysid, compid,
                                       incompat, iv, v)
                continue
            frame = buf[i:i + flen]
            if msgid in FAST_UNPACK and self.fast_rx:  # refused, FORM, another name
                self._fast_frame(buf, frame, i, hdr, plen, msgid, seq, sysid, compid, incompat)
            else:
                self._slow_frame(frame, hdr, plen, msgid, seq, sysid, compid, incompat)
        return True

    def _count_scan(self, counts, stats) -> tuple:
        """The counters of a datagram's framing (counts) and, when it had frames, of their
        admission (stats); returns (frames admitted, tlog bytes written, NBR rows taken out)."""
        c = self.counters
        pe, jb, tr, un, ce = counts.tolist()
        if pe or jb or tr or un or ce:
            c.parse_errors += pe
            c.junk_bytes += jb
            c.truncated += tr
            c.unknown_msgid += un
            c.crc_errors += ce
        if stats is None:
            return 0, 0, 0
        unknown, gaps, gaps_fwd, n_admitted, _other, tlog_bytes, n_rows = stats.tolist()
        if unknown:
            c.dropped["unknown_sender"] += unknown
        if gaps:
            c.seq_gaps += gaps
        if gaps_fwd:
            c.seq_gaps_forwarded += gaps_fwd
        return n_admitted, tlog_bytes, n_rows

    def _count_in(self, msgid, frame) -> None:
        """An intact message from an admitted sender: counted by name and logged, whether or not
        its typed checks then drop it."""
        c = self.counters
        c.msgs_in += 1
        name = NAMES[msgid]
        c.in_by_type[name] = c.in_by_type.get(name, 0) + 1
        if self._tlog is not None:
            self._tlog.write(frame)

    def _deliver_compiled(self, kind, frame, hdr, plen, msgid, seq, sysid, compid, incompat, iv,
                          v) -> None:
        """A per-tick message the compiled scan accepted (counted and logged by the caller):
        written into the sender's struct with the codec's `decode_*_t` assignments and handed
        over (`_fast_frame`'s results, without its unpack and checks)."""
        mname = obj = None
        if kind == _rk.KIND_NBR:  # (with a neighbour sink, an NBR never comes here)
            mname = "NBR"
            obj = self.neighbours.get(sysid)
            if obj is None:
                obj = self.neighbours[sysid] = NeighbourState(sysid)
            obj.sysid = sysid
            obj.time_usec = iv[0]
            obj.e_m[:] = v[0:3]
            obj.ftilde_m_s[:] = v[3:6]
            obj.edot_m_s[:] = v[6:9]
            obj.ftilde_dot_m_s2[:] = v[9:12]
            obj.theta_rad = v[12]
            obj.topology = iv[1]
            obj.valid = iv[2] == 1
        elif kind == _rk.KIND_HSQ:
            obj = self.states.get(sysid)
            if obj is None:
                obj = self.states[sysid] = VehicleState(sysid)
                obj.time_usec = -1
            if iv[0] != obj.time_usec:  # its float channel did not come first
                self.counters.dropped[codec.DROP_INCOMPLETE] += 1
                return
            (obj.rollspeed_rad_s, obj.pitchspeed_rad_s, obj.yawspeed_rad_s, obj.lat_deg,
             obj.lon_deg, obj.alt_m) = v[:6]
        elif kind == _rk.KIND_LPNC:
            st = self.states.get(sysid)
            if st is None:
                st = self.states[sysid] = VehicleState(sysid)
            st.time_usec = iv[0]
            (st.x_m, st.y_m, st.z_m, st.vx_m_s, st.vy_m_s, st.vz_m_s, st.gamma_rad,
             st.airspeed_m_s, st.roll_rad, st.pitch_rad, st.yaw_rad) = v[:11]
            st.sysid = iv[1]
        else:
            a = self.actuators.get(sysid)
            if a is None:
                a = self.actuators[sysid] = ActuatorCommand(sysid)
            if kind == _rk.KIND_HAC:
                a.sysid = sysid
                a.time_usec = iv[0]
                a.lockstep = iv[1] == 1
                a.armed = iv[2] == 1
                (a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad,
                 a.airspeed_c_m_s) = v[:7]
                obj = a
            else:  # KIND_SOR
                a.pwm_us[:] = iv[1:9]
        self._n_delivered += 1
        self._sink(FastMessage(frame, hdr, plen, msgid, seq, sysid, compid, incompat, mname), obj)

    def _fast_frame(self, buf, frame, i, hdr, plen, msgid, seq, sysid, compid, incompat) -> None:  # noqa: C901, PLR0915 -- per-frame receive path; not split yet
        """The per-tick messages (FAST_UNPACK): one precompiled unpack of the payload's fields that
        the decoders read (DECODE_UNPACK; trimmed zeros put back) into the sender's struct, with
        codec's tuple checks, and a FastMessage for the handler instead of a pymavlink object.
        Same counters and results as `_typed`."""
        unpack_from, unpack, size = DECODE_UNPACK[msgid]
        p0 = i + hdr
        if plen >= size:
            t = unpack_from(buf, p0)
        else:  # MAVLink 2 trims trailing zero bytes: pad them back (bytearray + bytes: one copy
            # fewer per message than through bytes(); unpack reads either)
            t = unpack(buf[p0:p0 + plen] + ZERO_PAD[size - plen])
        # `frame` is the copy _one_frame already made (the handler's FastMessage keeps it)
        self._count_in(msgid, frame)
        obj = mname = None
        if msgid == 115:  # HIL_STATE_QUATERNION
            st = self.states.get(sysid)
            if st is None:
                st = self.states[sysid] = VehicleState(sysid)
                st.time_usec = -1
            reason = codec.decode_hil_state_t(t, st)
            obj = st
        elif msgid == 64:  # LOCAL_POSITION_NED_COV
            st = self.states.get(sysid)
            if st is None:
                st = self.states[sysid] = VehicleState(sysid)
            reason = codec.decode_local_position_t(t, st)
            if reason is not None:
                st.time_usec = -1  # an HIL_STATE_QUATERNION must not complete a refused state
        elif msgid == 93:  # HIL_ACTUATOR_CONTROLS
            a = self.actuators.get(sysid)
            if a is None:
                a = self.actuators[sysid] = ActuatorCommand(sysid)
            reason = codec.decode_actuator_t(t, sysid, a)
            obj = a
        elif msgid == 36:  # SERVO_OUTPUT_RAW
            a = self.actuators.get(sysid)
            if a is None:
                a = self.actuators[sysid] = ActuatorCommand(sysid)
            reason = codec.decode_servo_t(t, a)
        else:  # DEBUG_FLOAT_ARRAY: pymavlink's name is the bytes before the first NUL, as ASCII
            # t[2] is the 10-byte name field: "the bytes before the first NUL are NBR" is a
            # startswith, which builds no list and no bytes per message
            name10 = t[2]
            reason = None
            if name10.startswith(b"NBR\x00"):
                mname = "NBR"
                nb = self.neighbours.get(sysid)
                if nb is None:
                    nb = self.neighbours[sysid] = NeighbourState(sysid)
                reason = codec.decode_neighbour_t(t, sysid, nb)
                obj = nb
            elif name10.startswith(b"FORM\x00"):
                mname = "FORM"
                tl = self.telemetry.get(sysid)
                if tl is None:
                    tl = self.telemetry[sysid] = FormationTelemetry(sysid)
                reason = codec.decode_telemetry_t(t, sysid, tl)
                obj = tl
            else:
                mname = name10.split(b"\x00", 1)[0].decode("ascii", errors="replace")
        if reason is not None:
            self.counters.dropped[reason] += 1
            return
        if mname == "NBR" and self.neighbour_sink is not None:
            self._to_neighbour_sink(obj)
            return
        self._n_delivered += 1
        self._sink(FastMessage(frame, hdr, plen, msgid, seq, sysid, compid, incompat, mname), obj)

    def _to_neighbour_sink(self, nb) -> None:
        """An accepted NBR, decoded into its NeighbourState, to the neighbour sink as one row."""
        self._n_delivered += 1
        self._one_sysid[0] = nb.sysid
        t = nb.time_usec
        self._one_time_us[0] = t - (1 << 64) if t >= 1 << 63 else t  # int64 of its bits
        self._one_valid[0] = 1 if nb.valid else 0
        self._one_row[0] = [*nb.e_m, *nb.ftilde_m_s, *nb.edot_m_s, *nb.ftilde_dot_m_s2,
                            nb.theta_rad]
        self.neighbour_sink(1, self._one_sysid, self._one_time_us, self._one_valid, self._one_row)

    def _signature_ok(self, frame, signed, sysid, compid) -> bool:
        if not signed:
            return False
        link_id = frame[-13]
        tlo, thi = _unpack_sig_ts(frame, len(frame) - 12)
        ts = tlo | (thi << 32)
        if hashlib.sha256(self._key + frame[:-6]).digest()[:6] != frame[-6:]:
            return False
        sk = (link_id, sysid, compid)
        last = self._stream_ts.get(sk)
        sg = self.mav.signing
        if last is None:
            if ts + _SIG_WINDOW < sg.timestamp:  # a new stream replaying old traffic
                return False
        elif ts <= last:  # replayed or reordered: MAVLink 2 signing rejects it
            return False
        self._stream_ts[sk] = ts
        if ts > sg.timestamp:
            sg.timestamp = ts
        return True

    def _typed(self, msg, msgid, sysid) -> None:  # noqa: C901 -- per-message dispatch; not split yet
        """Translate into the per-sender struct; deliver or drop (counted) the message."""
        reason = None
        obj = None
        if msgid == codec.MSG_LOCAL_POSITION_NED_COV:
            st = self.states.get(sysid)
            if st is None:
                st = self.states[sysid] = VehicleState(sysid)
            reason = codec.decode_local_position_into(msg, st)
            if reason is not None:
                st.time_usec = -1  # an HIL_STATE_QUATERNION must not complete a refused state
        elif msgid == codec.MSG_HIL_STATE_QUATERNION:
            st = self.states.get(sysid)
            if st is None:
                st = self.states[sysid] = VehicleState(sysid)
                st.time_usec = -1
            reason = codec.decode_hil_state_into(msg, st)
            obj = st
        elif msgid == codec.MSG_HIL_ACTUATOR_CONTROLS:
            a = self.actuators.get(sysid)
            if a is None:
                a = self.actuators[sysid] = ActuatorCommand(sysid)
            reason = codec.decode_actuator_into(msg, a)
            obj = a
        elif msgid == codec.MSG_SERVO_OUTPUT_RAW:
            a = self.actuators.get(sysid)
            if a is None:
                a = self.actuators[sysid] = ActuatorCommand(sysid)
            reason = codec.decode_servo_into(msg, a)
        elif msgid == codec.MSG_DEBUG_FLOAT_ARRAY:
            if msg.name == "NBR":
                nb = self.neighbours.get(sysid)
                if nb is None:
                    nb = self.neighbours[sysid] = NeighbourState(sysid)
                reason = codec.decode_neighbour_into(msg, nb)
                obj = nb
            elif msg.name == "FORM":
                t = self.telemetry.get(sysid)
                if t is None:
                    t = self.telemetry[sysid] = FormationTelemetry(sysid)
                reason = codec.decode_telemetry_into(msg, t)
                obj = t
        if reason is not None:
            self.counters.dropped[reason] += 1
            return
        if type(obj) is NeighbourState and self.neighbour_sink is not None:
            self._to_neighbour_sink(obj)
            return
        self._n_delivered += 1
        self._sink(msg, obj)
