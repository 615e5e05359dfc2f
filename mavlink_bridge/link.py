"""A MAVLink 2 link opened from a URL: the send path, and the parts it is made of.

A `Link` is a transport (transport.py: UDP, TCP, serial), a receive path (scanner.py: the pure
frame scanner, fuzzable without a socket), counters (counters.py), an optional .tlog and
MAVLink 2 signing; this module holds the send path and the life cycle.

The receive path is this module's own frame scanner (struct + fastcrc) in front of a message
builder equivalent to pymavlink's `MAVLink.decode` (`frames.decode_frame`, 2× cheaper), because
pymavlink's `parse_buffer` raises on some bad input, keeps partial
frames across UDP datagrams (so one truncated datagram corrupts the next good one), and cannot say
*why* a frame was refused. Each UDP datagram is parsed on its own: MAVLink over UDP never splits a
frame across datagrams, so leftover bytes are a truncated frame, counted and discarded.

The send path packs the project's typed messages straight from `codec`'s wire-order payloads
(header + payload + CRC, optional signature) and coalesces the frames of one call (or of a
`hold()` block, or of a router pass) into one datagram: fewer system calls, same order.
"""
from __future__ import annotations

import hashlib
import math
import operator
import select
import struct
import time
from contextlib import contextmanager

from pymavlink.dialects.v20 import common as mavlink

from firmware_py.base.errors import UserError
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
    IFLAG_SIGNED,
    MAGIC_V2,
    NAMES,
    crc_with_extra,
)
from .scanner import FrameScanner, _discard
from .signing import load_key, signing_timestamp_now
from .tlog import TlogWriter
from .transport import MAX_READS_PER_POLL, _Stream, _Udp, parse_url

MAX_DATAGRAM_BYTES = 1400  # flush a held batch before it would exceed a typical MTU
MAX_LOOPBACK_DATAGRAM_BYTES = 8192  # loopback's MTU is 64 KiB: fewer system calls per tick


_pack_hdr_v2 = struct.Struct("<BBBBBBBHB").pack
_pack_sig_ts = struct.Struct("<BQ").pack
_pack_crc = struct.Struct("<H").pack


class Link:
    """One MAVLink 2 link. Open with `open_link`; see the module docstring and docs/mavlink.md."""

    def __init__(self, url, *, sysid, compid, tlog_path=None, signing_key=None,
                 allowed_sysids=None, link_id=0, peer_sysids=None):
        if not (0 <= int(sysid) <= 255 and 0 <= int(compid) <= 255):
            raise UserError(f"link {url}: sysid/compid must be 0..255, got {sysid}/{compid}")
        kind, host, port = parse_url(url)
        self.url = url
        self.kind = kind
        self.sysid = int(sysid)
        self.compid = int(compid)
        self.counters = Counters()
        self.allowed_sysids = None if allowed_sysids is None else frozenset(allowed_sysids)
        # the systems at the other end (their gaps are `seq_gaps`); None: every sender
        if peer_sysids is None:
            peer_sysids = allowed_sysids
        self.peer_sysids = None if peer_sysids is None else frozenset(peer_sysids)
        # signing: our tx MAVLink object signs pymavlink-packed messages; the fast path signs itself
        self._key = None if signing_key is None else load_key(signing_key)
        # `mav` builds any pymavlink message for `send` (link.mav.statustext_encode(...)); its seq
        # and signing state are the link's own, shared by both send paths.
        self.mav = mavlink.MAVLink(None, self.sysid, self.compid)
        self.mav.robust_parsing = True
        if self._key is not None:
            self.mav.signing.secret_key = self._key
            self.mav.signing.link_id = int(link_id) & 0xFF
            self.mav.signing.timestamp = signing_timestamp_now()
            self.mav.signing.sign_outgoing = True
        self._out = bytearray()
        self._hold = 0
        self._tlog = None
        # a state's and an answer's frames made by the compiled send (tx_kernel.py; off: the
        # Python path below, which it reproduces byte for byte; the tests compare both). Never
        # on a signing link.
        self.fast_tx = True
        self._state_scratch = None  # tx_kernel.StateScratch, on the first state sent
        self._answer_scratch = None  # tx_kernel.AnswerScratch, on the first answer sent
        self._transport = _Udp(kind, host, port) if kind in ("udpin", "udpout") \
            else _Stream(kind, host, port)
        if tlog_path is not None:
            try:
                self._tlog = TlogWriter(tlog_path)
            except UserError:
                self._transport.close()
                raise
        # the receive path: a pure scanner the transport reads into (scanner.py); its per-sender
        # structs are this link's (`link.states[sysid]` …)
        self.rx = FrameScanner(self.counters, key=self._key, mav=self.mav,
                               allowed_sysids=self.allowed_sysids, peer_sysids=self.peer_sysids,
                               tlog=self._tlog)
        self.states = self.rx.states
        self.actuators = self.rx.actuators
        self.neighbours = self.rx.neighbours
        self.telemetry = self.rx.telemetry
        self.local_port = self._transport.local_port
        self._max_dgram = (MAX_LOOPBACK_DATAGRAM_BYTES if kind in ("udpin", "udpout")
                           and host.startswith("127.") else MAX_DATAGRAM_BYTES)
        self.closed = False

    @property
    def neighbour_sink(self):
        """Where accepted NBR go instead of the poll's handler: `sink(count, sysids, times_us,
        valid, rows)` (FrameScanner.neighbour_sink); None, the default, for the handler."""
        return self.rx.neighbour_sink

    @neighbour_sink.setter
    def neighbour_sink(self, sink) -> None:
        self.rx.neighbour_sink = sink

    @property
    def datagram_link(self) -> bool:
        """UDP: a readable socket holds at least one whole datagram, read with one call (a
        stream's bytes may be part of a frame, and tcpin's connections come and go)."""
        return self.kind in ("udpin", "udpout")

    # -- life cycle ---------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self.closed:
            return
        self.flush()
        self.closed = True
        self._transport.close()
        if self._tlog is not None:
            self._tlog.close()

    def fds(self):
        """File descriptors to wait on (selectors/select) before `poll`."""
        return self._transport.fds()

    @property
    def fd_generation(self) -> int:
        """Changes whenever `fds()` does (tcpin: a client accepted or gone; others: never)."""
        return self._transport.fd_generation

    def fileno(self):
        fds = self._transport.fds()
        return fds[0] if fds else -1

    @property
    def peer(self):
        """The address replies go to (udpin: the peer last heard; None before any)."""
        return self._transport.peer

    @property
    def signing(self) -> bool:
        return self._key is not None

    # -- sending ------------------------------------------------------------------------------
    @contextmanager
    def hold(self):
        """Coalesce every send inside the block into as few datagrams as possible, in order."""
        self._hold += 1
        try:
            yield self
        finally:
            self._hold -= 1
            if self._hold == 0:
                self.flush()

    def flush(self) -> None:
        if self._out:
            data = bytes(self._out)
            self._out.clear()
            if self._transport.write(data, self.counters):
                self.counters.bytes_out += len(data)
                self.counters.datagrams_out += 1

    def _queue(self, frame, msgid, flush) -> None:
        """Append one packed frame to the outgoing batch; record it in the tlog."""
        c = self.counters
        if len(self._out) + len(frame) > self._max_dgram and self._out:
            self.flush()
        self._out += frame
        c.msgs_out += 1
        name = NAMES.get(msgid, msgid)
        c.out_by_type[name] = c.out_by_type.get(name, 0) + 1
        if self._tlog is not None:
            self._tlog.write(frame)
        if flush and not self._hold:
            self.flush()

    def _frame(self, msgid: int, payload: bytes, crc_extra: bytes | None = None) -> bytes:
        """MAVLink 2 frame of a wire-order payload from this link (trims trailing zeros);
        `crc_extra` for an id the common dialect lacks."""
        p = payload.rstrip(b"\x00") or payload[:1]
        mav = self.mav
        incompat = IFLAG_SIGNED if self._key is not None else 0
        hdr = _pack_hdr_v2(MAGIC_V2, len(p), incompat, 0, mav.seq, self.sysid, self.compid,
                           msgid & 0xFFFF, msgid >> 16)
        mav.seq = (mav.seq + 1) & 0xFF
        body = hdr + p
        frame = body + _pack_crc(crc_with_extra(body[1:], CRC_EXTRA[msgid] if crc_extra is None
                                                else crc_extra))
        if self._key is not None:
            sg = mav.signing
            frame += _pack_sig_ts(sg.link_id, sg.timestamp)[:7]
            sg.timestamp += 1
            frame += hashlib.sha256(self._key + frame).digest()[:6]
        return frame

    def send(self, msg, *, flush=True) -> None:
        """Send any pymavlink message (build it with `link.mav.<name>_encode(...)`)."""
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self._queue(frame, msg.get_msgId(), flush)

    def send_payload(self, msgid: int, payload: bytes, *, crc_extra: int | None = None,
                     flush=True) -> None:
        """A message given as its id and wire-order payload, framed (and signed) by this link:
        for messages pymavlink's common dialect lacks (gcs_messages.py), with their CRC_EXTRA."""
        self._queue(self._frame(msgid, payload, None if crc_extra is None else bytes((crc_extra,))),
                    msgid, flush)

    def send_raw(self, frame, msgid: int, *, flush=True) -> None:
        """Forward an already packed frame unchanged (the router; keeps sender, seq, signature)."""
        self._queue(frame, msgid, flush)

    def send_state(self, s: VehicleState, *, flush=True) -> bool:
        values = _state_floats(s)
        if not _all_finite(values):
            self.counters.tx_dropped["non_finite"] += 1
            return False
        if (self.fast_tx and self._key is None and _in_int64(s.time_usec)
                and 0 <= s.sysid <= 255
                and len(self._out) + _tx().STATE_FRAMES_MAX_BYTES <= self._max_dgram
                and self._send_state_compiled(s, values, flush)):
            return True
        try:
            lpnc, hsq = codec.state_payloads_head(s)  # the zero tails would be trimmed anyway
        except OverflowError:  # finite, but beyond float32: no state to stand for it
            self.counters.tx_dropped["out_of_range"] += 1
            return False
        self._queue(self._frame(codec.MSG_LOCAL_POSITION_NED_COV, lpnc),
                    codec.MSG_LOCAL_POSITION_NED_COV, False)
        self._queue(self._frame(codec.MSG_HIL_STATE_QUATERNION, hsq),
                    codec.MSG_HIL_STATE_QUATERNION, flush)
        return True

    def _send_state_compiled(self, s: VehicleState, values, flush: bool) -> bool:
        """send_state's frames through tx_kernel.state_frames: the same bytes, counts and tlog
        frames as `_queue` of each (the two records stamped with one clock read). False (nothing
        sent, nothing changed): a value float32 cannot hold, for the Python path to refuse."""
        tx = _tx()
        sc = self._state_scratch
        if sc is None:
            sc = self._state_scratch = tx.StateScratch()
        sc.values[:] = values
        mav = self.mav
        tl = self._tlog
        logged = tx.state_frames(sc.values, s.time_usec, float(s.sysid), mav.seq, self.sysid,
                                 self.compid, sc.pay, sc.out, sc.ends, sc.tlog,
                                 0 if tl is None else time.time_ns() // 1000, tl is not None)
        if logged < 0:
            return False
        mav.seq = (mav.seq + 2) & 0xFF
        self._out += sc.out_view[:int(sc.ends[1])]
        c = self.counters
        c.msgs_out += 2
        by_type = c.out_by_type
        by_type[_NAME_LPNC] = by_type.get(_NAME_LPNC, 0) + 1
        by_type[_NAME_HSQ] = by_type.get(_NAME_HSQ, 0) + 1
        if tl is not None:
            tl.write_records(sc.tlog_view[:logged], 2)
        if flush and not self._hold:
            self.flush()
        return True

    def send_actuator(self, a: ActuatorCommand, *, flush=True) -> bool:
        payloads = actuator_wire(a)
        if type(payloads) is str:
            self.counters.tx_dropped[payloads] += 1
            return False
        sor, hac = payloads
        self._queue(self._frame(codec.MSG_SERVO_OUTPUT_RAW, sor), codec.MSG_SERVO_OUTPUT_RAW, False)
        self._queue(self._frame(codec.MSG_HIL_ACTUATOR_CONTROLS, hac),
                    codec.MSG_HIL_ACTUATOR_CONTROLS, flush)
        return True

    def send_neighbour(self, n: NeighbourState, *, flush=True) -> bool:
        self._queue(self._frame(codec.MSG_DEBUG_FLOAT_ARRAY, codec.neighbour_payload(n)),
                    codec.MSG_DEBUG_FLOAT_ARRAY, flush)
        return True

    def send_answer(self, n: NeighbourState, a: ActuatorCommand | None = None) -> bool:
        """A firmware's answer to a tick: `send_neighbour(n, flush=False)`, then, unless `a` is
        None, `send_actuator(a)` (which sends the datagram), with the same bytes, counters, seq
        and tlog frames; through tx_kernel.answer_frames when it can take them (the tlog records
        then carry one clock reading). Returns what send_actuator would (True without `a`: the
        NBR waits for the next flush, as send_neighbour's does)."""
        if (self.fast_tx and self._key is None and _in_int64(n.time_usec)
                and (a is None or _in_int64(a.time_usec))
                and len(self._out) + _tx().ANSWER_FRAMES_MAX_BYTES <= self._max_dgram
                and self._send_answer_compiled(n, a)):
            return True
        self.send_neighbour(n, flush=False)
        return True if a is None else self.send_actuator(a)

    def _send_answer_compiled(self, n: NeighbourState, a: ActuatorCommand | None) -> bool:
        """send_answer's frames through tx_kernel.answer_frames. False (nothing sent, nothing
        changed): a command actuator_wire refuses, or a servo output no double holds, for the
        Python path to refuse and count."""
        tx = _tx()
        sc = self._answer_scratch
        if sc is None:
            sc = self._answer_scratch = tx.AnswerScratch()
        with_act = a is not None
        values = (*n.e_m, *n.ftilde_m_s, *n.edot_m_s, *n.ftilde_dot_m_s2, n.theta_rad,
                  n.topology, 1.0 if n.valid else 0.0)
        act_usec, lockstep, armed = 0, False, False
        if with_act:
            values += (*_command_floats(a), *a.pwm_us[:8])
            act_usec, lockstep, armed = a.time_usec, bool(a.lockstep), bool(a.armed)
        try:
            sc.values[:len(values)] = values  # one conversion from the structs
        except OverflowError:  # an integer no double holds
            return False
        mav = self.mav
        tl = self._tlog
        size = tx.answer_frames(sc.values, sc.buf, n.time_usec, act_usec, lockstep, armed,
                                with_act, mav.seq, self.sysid, self.compid,
                                0 if tl is None else time.time_ns() // 1000, tl is not None)
        if size < 0:
            return False
        frames = 3 if with_act else 1
        mav.seq = (mav.seq + frames) & 0xFF
        self._out += sc.out_view[:size]
        c = self.counters
        c.msgs_out += frames
        by_type = c.out_by_type
        by_type[_NAME_DFA] = by_type.get(_NAME_DFA, 0) + 1
        if with_act:
            by_type[_NAME_SOR] = by_type.get(_NAME_SOR, 0) + 1
            by_type[_NAME_HAC] = by_type.get(_NAME_HAC, 0) + 1
        if tl is not None:
            tl.write_records(sc.tlog_view[:size + frames * tx.TLOG_STAMP_BYTES], frames)
        if with_act and not self._hold:
            self.flush()
        return True

    def send_telemetry(self, t: FormationTelemetry, *, flush=True) -> bool:
        self._queue(self._frame(codec.MSG_DEBUG_FLOAT_ARRAY, codec.telemetry_payload(t)),
                    codec.MSG_DEBUG_FLOAT_ARRAY, flush)
        return True

    def send_heartbeat(self, type=mavlink.MAV_TYPE_FIXED_WING,
                       autopilot=mavlink.MAV_AUTOPILOT_GENERIC, base_mode=0, custom_mode=0,
                       system_status=mavlink.MAV_STATE_ACTIVE, *, flush=True) -> None:
        payload = struct.pack("<IBBBBB", custom_mode, type, autopilot, base_mode, system_status, 3)
        self._queue(self._frame(codec.MSG_HEARTBEAT, payload), codec.MSG_HEARTBEAT, flush)

    # -- receiving ----------------------------------------------------------------------------
    def poll(self, handler, max_datagrams: int = MAX_READS_PER_POLL) -> int:
        """Drain everything waiting without blocking; `handler(msg, struct_or_None)` per message.

        The struct is this link's buffer for that sender (filled in place): copy it to keep it
        past the next message of its kind. Returns the number of messages handed over.
        `max_datagrams` (UDP): read at most that many; a caller woken by a level-triggered
        selector can pass 1 and save the read that would only find the socket empty.
        `msg` is a pymavlink message, or for the per-tick messages a `frames.FastMessage` (same
        accessors; any field read builds the pymavlink message)."""
        rx = self.rx
        rx.begin(handler)
        try:
            self._transport.read(rx, max_datagrams)
        finally:
            n = rx.end()
        return n

    def recv_all(self) -> list:
        """Drain without blocking; list of (msg, struct_or_None) in arrival order."""
        out = []
        app = out.append
        self.poll(lambda m, s: app((m, s)))
        return out

    def wait(self, timeout_s: float) -> bool:
        """Block until something is readable or `timeout_s` passes; True when readable."""
        fds = self.fds()
        if not fds:
            time.sleep(max(0.0, timeout_s))
            return False
        try:
            return bool(select.select(fds, (), (), max(0.0, timeout_s))[0])
        except (OSError, ValueError):  # closed meanwhile
            return False

    def feed(self, data: bytes, handler=None) -> int:
        """Parse `data` as one received datagram (tests, fuzzing, replay); same checks as poll."""
        return self.rx.feed(data, handler)

    def feed_message(self, msg, handler=None) -> int:
        """A message of `read_tlog` (lazy or not) as one received datagram (the replay): same
        checks and results as `feed` of its frame; the lazy reader's checks are not redone."""
        return self.rx.feed_message(msg, handler if handler is not None else _discard)

    @property
    def fast_rx(self) -> bool:
        return self.rx.fast_rx

    @fast_rx.setter
    def fast_rx(self, on: bool) -> None:
        self.rx.fast_rx = bool(on)


_state_floats = operator.attrgetter(*VehicleState.__slots__[2:])
_INT64_LIMIT = 1 << 63
_NAME_LPNC = NAMES[codec.MSG_LOCAL_POSITION_NED_COV]
_NAME_HSQ = NAMES[codec.MSG_HIL_STATE_QUATERNION]
_NAME_DFA = NAMES[codec.MSG_DEBUG_FLOAT_ARRAY]
_NAME_SOR = NAMES[codec.MSG_SERVO_OUTPUT_RAW]
_NAME_HAC = NAMES[codec.MSG_HIL_ACTUATOR_CONTROLS]
_tk = None


def _tx():
    """tx_kernel.py, imported on the first state sent (it imports numba: a process that sends
    no state does not pay for it; the simulator loads it before its loop, run_sim)."""
    global _tk
    if _tk is None:
        from . import tx_kernel

        _tk = tx_kernel
    return _tk


def _all_finite(values) -> bool:
    """Every value finite, in one C-level pass: NaN and ±Inf propagate through a sum; a finite
    sum means every term is finite, and only a non-finite one (or an overflow) needs the full
    check. OverflowError for an integer no double holds."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


_command_floats = operator.attrgetter("aileron", "elevator", "throttle", "rudder", "phi_c_rad",
                                      "gamma_c_rad", "airspeed_c_m_s")


def _in_int64(t) -> bool:
    """A time_usec the compiled sends take: an int within uint64 and int64 both (anything else
    goes the Python way, whose result, frames or exception, stands)."""
    return type(t) is int and 0 <= t < _INT64_LIMIT


def actuator_wire(a: ActuatorCommand):
    """The (SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS) payloads a link sends for `a`, or the
    `tx_dropped` reason it refuses it for: `non_finite` (a NaN or ±inf command or servo output),
    `out_of_range` (a finite value float32, or the servo outputs' integers, cannot hold). The
    replay's link decides with it too."""
    try:
        if not (_all_finite(_command_floats(a)) and _all_finite(a.pwm_us[:8])):
            return "non_finite"
        return codec.actuator_payloads(a)
    except OverflowError:  # beyond float32, or an integer beyond a double
        return "out_of_range"


def open_link(url, *, sysid, compid, tlog_path=None, signing_key=None, allowed_sysids=None,
              link_id=0, peer_sysids=None) -> Link:
    """Open a link: `udpin:H:P`, `udpout:H:P`, `tcp:H:P`, `tcpin:H:P`, `serial:DEV:BAUD`.

    Port 0 binds any free port (`link.local_port`). `signing_key`: a key file path or 32 bytes;
    with it, every outgoing frame is signed and unsigned / wrongly signed input is dropped.
    `allowed_sysids`: when given, frames from other system ids are dropped (`unknown_sender`).
    `peer_sysids`: the systems at the other end of the link (default: `allowed_sysids`, else
    every sender); sequence gaps of any other sender, whose frames a router forwarded (maybe
    filtered), are counted apart, in `seq_gaps_forwarded`, not as loss on this link."""
    return Link(url, sysid=sysid, compid=compid, tlog_path=tlog_path, signing_key=signing_key,
                allowed_sysids=allowed_sysids, link_id=link_id, peer_sysids=peer_sysids)
