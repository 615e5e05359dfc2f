"""MAVLink frame layout facts shared by the link parser and the .tlog reader (no I/O here)."""
from __future__ import annotations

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
