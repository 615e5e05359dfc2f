"""MAVLink frame layout facts shared by the link parser and the .tlog reader (no I/O here)."""
from __future__ import annotations

import operator
import re
import struct

import fastcrc
from pymavlink.dialects.v20 import common as mavlink

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
HDR_V2 = 10
HDR_V1 = 6
SIG_LEN = 13
IFLAG_SIGNED = 0x01

_crc16 = fastcrc.crc16.mcrf4xx

# msgid → (pymavlink class, crc_extra as 1 byte) for the common dialect
CLASSES = {mid: cls for mid, cls in mavlink.mavlink_map.items()}
CRC_EXTRA = {mid: bytes((cls.crc_extra,)) for mid, cls in mavlink.mavlink_map.items()}
NAMES = {mid: cls.msgname for mid, cls in mavlink.mavlink_map.items()}

HDR_V2_PACK = struct.Struct("<BBBBBBBHB")
TS_BE = struct.Struct(">Q")


def frame_crc_ok(buf, start: int, hdr: int, plen: int, extra: bytes) -> bool:
    """True when the 16-bit CRC after the payload matches (header after magic, payload, extra)."""
    end = start + hdr + plen
    crc = _crc16(extra, _crc16(buf[start + 1:end]))
    return buf[end] == (crc & 0xFF) and buf[end + 1] == (crc >> 8)


def crc_with_extra(data, extra: bytes) -> int:
    return _crc16(extra, _crc16(data))


# --- a lighter decoder than pymavlink's MAVLink.decode, with the same result --------------------
# pymavlink's decode re-parses the header, recomputes the CRC we have just checked and rebuilds
# its array plan (sums over field lengths) for every message; here the plan is built once per
# message type and the message is constructed with the same class and arguments.

def _plan(cls):
    """(class, unpack, size, getter, array steps, string positions) built once per type."""
    starts, k = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.array_lengths):
        is_str = n and cls.fieldtypes[cls.fieldnames.index(name)] == "char"
        starts[name] = (k, 0 if (n == 0 or is_str) else n)
        k += 1 if (n == 0 or is_str) else n
    steps = tuple(starts[name] for name in cls.fieldnames)  # constructor order
    strs = tuple(j for j, name in enumerate(cls.fieldnames)
                 if cls.fieldtypes[j] == "char")
    if all(n == 0 for _, n in steps):
        idx = [i for i, _ in steps]
        getter = operator.itemgetter(*idx) if len(idx) > 1 else (lambda t, i=idx[0]: (t[i],))
        steps = None
    else:
        getter = None
    return cls, cls.unpacker.unpack, cls.unpacker.size, getter, steps, strs


PLANS = {mid: _plan(cls) for mid, cls in CLASSES.items()}
_Header = mavlink.MAVLink_header


def decode_frame(frame, hdr, plen, msgid, seq, sysid, compid, incompat, compat):
    """The pymavlink message of a CRC-checked frame (MAVLink 1 or 2)."""
    cls, unpack, size, getter, steps, strs = PLANS[msgid]
    payload = frame[hdr:hdr + plen]
    if plen < size:  # MAVLink 2 trims trailing zero bytes
        t = unpack(bytes(payload) + bytes(size - plen))
    else:
        t = unpack(payload[:size])
    if steps is None:
        args = getter(t)
        if strs:
            args = list(args)
    else:
        args = [t[i] if n == 0 else list(t[i:i + n]) for i, n in steps]
    for j in strs:
        args[j] = args[j].rstrip(b"\x00")
    m = cls(*args)
    m._msgbuf = frame
    m._payload = payload
    m._crc = frame[hdr + plen] | (frame[hdr + plen + 1] << 8)
    m._header = _Header(msgid, incompat, compat, plen, seq, sysid, compid)
    return m


# --- the fast path's message: ids and frame at hand, the pymavlink message built only on demand ---
# The link's per-tick messages (state, actuator, neighbour) are unpacked with one precompiled
# struct straight into the typed structs; building the pymavlink object for them (~4 µs) is what
# the fast path saves. A handler that reads a field (msg.covariance, msg.to_dict(), …) gets the
# full pymavlink message built then, from the same frame, by `decode_frame`: same values.

FAST_MSGIDS = frozenset((64, 115, 93, 36, 350))  # LPNC, HSQ, HIL_ACTUATOR_CONTROLS, SOR, DFA
# msgid → (unpack_from, unpack, wire size) of the full (untrimmed) payload
FAST_UNPACK = {mid: (CLASSES[mid].unpacker.unpack_from, CLASSES[mid].unpacker.unpack,
                     CLASSES[mid].unpacker.size) for mid in FAST_MSGIDS}
ZERO_PAD = tuple(bytes(k) for k in range(256))  # the trimmed tail of a MAVLink 2 payload


def _leading(mid: int, fmt: str):
    """(unpack_from, unpack, size) of the leading fields `fmt` of message `mid`'s payload, checked
    to be a prefix of pymavlink's layout (same types, same offsets)."""
    full = CLASSES[mid].unpacker.format
    full = full.decode() if isinstance(full, bytes) else full
    if not _one_by_one(full).startswith(_one_by_one(fmt)):
        raise ValueError(f"{fmt} is not a prefix of message {mid}'s layout {full}")
    s = struct.Struct(fmt)
    return s.unpack_from, s.unpack, s.size


def _one_by_one(fmt: str) -> str:
    """A little-endian struct format with its counts written out ("<Q3f10s" → "Qfff10s")."""
    return "".join(n + c if c == "s" else c * int(n or 1)
                   for n, c in re.findall(r"(\d*)([A-Za-z])", fmt.lstrip("<")))


# What the receive path's decoders (codec.decode_*_t) read of each per-tick payload: the whole of
# the three short ones, and only the leading fields of the two long ones, whose tails the project
# leaves zero (LOCAL_POSITION_NED_COV up to covariance[6], of 45; DEBUG_FLOAT_ARRAY up to data[15],
# of 58: NBR uses 16, FORM 12), not the 56- and 61-field tuples for the 17 and 19 fields read
# (a firmware's datagram of two states and two NBR: 47.7 -> 41.1 µs through FrameScanner.feed,
# 2026-12-17). The field indices are those of the full tuple.
DECODE_UNPACK = dict(FAST_UNPACK)
DECODE_UNPACK[64] = _leading(64, "<Q9f7f")  # time_usec, x..az, covariance[0..6]
DECODE_UNPACK[350] = _leading(350, "<QH10s16f")  # time_usec, array_id, name, data[0..15]


def fast_name(name10: bytes) -> str:
    """DEBUG_FLOAT_ARRAY's name as pymavlink gives it: the bytes before the first NUL, as ASCII."""
    if name10.startswith(b"NBR\x00"):
        return "NBR"
    if name10.startswith(b"FORM\x00"):
        return "FORM"
    return name10.split(b"\x00", 1)[0].decode("ascii", errors="replace")


class FastMessage:
    """A message decoded by the fast path. Has pymavlink's accessors (`get_msgId`, `get_type`,
    `get_srcSystem`, `get_srcComponent`, `get_seq`, `get_msgbuf`, `name` of DEBUG_FLOAT_ARRAY);
    any other attribute comes from the pymavlink message, built on first use."""

    __slots__ = ("_frame", "_hdr_len", "_plen", "_msgid", "_seq", "_sysid", "_compid",
                 "_incompat", "_full", "name")

    def __init__(self, frame, hdr_len, plen, msgid, seq, sysid, compid, incompat, name=None):
        self._frame = frame
        self._hdr_len = hdr_len
        self._plen = plen
        self._msgid = msgid
        self._seq = seq
        self._sysid = sysid
        self._compid = compid
        self._incompat = incompat
        self._full = None
        if name is not None:
            self.name = name

    def get_msgId(self):
        return self._msgid

    def get_type(self):
        return NAMES[self._msgid]

    def get_srcSystem(self):
        return self._sysid

    def get_srcComponent(self):
        return self._compid

    def get_seq(self):
        return self._seq

    def get_msgbuf(self):
        return self._frame

    def unpacked(self):
        """The payload's fields as one flat tuple in wire order (the trimmed zeros of a MAVLink 2
        payload put back): what `FAST_UNPACK` gives, without building the pymavlink message."""
        unpack_from, unpack, size = FAST_UNPACK[self._msgid]
        frame, p0, plen = self._frame, self._hdr_len, self._plen
        if plen >= size:
            return unpack_from(frame, p0)
        return unpack(frame[p0:p0 + plen] + ZERO_PAD[size - plen])

    def full(self):
        """The pymavlink message of this frame (built once)."""
        m = self._full
        if m is None:
            m = self._full = decode_frame(self._frame, self._hdr_len, self._plen, self._msgid,
                                          self._seq, self._sysid, self._compid, self._incompat, 0)
        return m

    def __getattr__(self, attr):  # only for what the slots and methods above do not have
        if attr.startswith("__"):
            raise AttributeError(attr)
        return getattr(self.full(), attr)

    def __eq__(self, other):
        return self.full() == (other.full() if isinstance(other, FastMessage) else other)

    def __ne__(self, other):
        return not self.__eq__(other)

    __hash__ = None

    def __str__(self):
        return str(self.full())

    def __repr__(self):
        return repr(self.full())
