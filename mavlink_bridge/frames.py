"""MAVLink frame layout facts shared by the link parser and the .tlog reader (no I/O here)."""
from __future__ import annotations

import operator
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
