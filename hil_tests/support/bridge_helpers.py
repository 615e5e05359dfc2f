"""Shared helpers of the bridge unit tests (real links on loopback)."""
from __future__ import annotations

import time


def drain(link, pred, timeout_s=3.0):
    """Poll `link` until `pred(messages so far)` holds or `timeout_s` passes; the messages, in
    arrival order (a test asserts on what it got, so a missed deadline shows as a short list)."""
    out = []
    deadline = time.monotonic() + timeout_s
    while not pred(out) and time.monotonic() < deadline:
        link.wait(0.02)
        link.poll(lambda m, s: out.append(m))
    return out


def drain_pairs(link, pred, timeout_s=5.0, sink=None):
    """`drain`, keeping each message with its struct: `(msg, struct_or_None)` pairs, appended to
    `sink` when given (a test that drains a link more than once into one list)."""
    out = [] if sink is None else sink
    deadline = time.monotonic() + timeout_s
    while not pred(out) and time.monotonic() < deadline:
        link.wait(0.05)
        link.poll(lambda m, s: out.append((m, s)))
    return out


def count_waiting_datagrams(sock, buf: bytearray, counts: dict) -> None:
    """Read every datagram waiting on the non-blocking UDP socket `sock` into `buf` and count
    each under its message's name (one MAVLink 2 frame per datagram: the id at bytes 7–9)."""
    from mavlink_bridge.frames import NAMES

    while True:
        try:
            sock.recv_into(buf)
        except BlockingIOError:
            return
        name = NAMES.get(buf[7] | buf[8] << 8 | buf[9] << 16, "?")
        counts[name] = counts.get(name, 0) + 1


class TlogRecorder:
    """A tlog writer that keeps what a link logs: the frames it is given one by one (`write`)
    or as the compiled paths' blocks of whole records (`write_records`: tlog.py's format, an
    8-byte big-endian µs stamp then the frame), the blocks' stamps in `stamps_us`."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.stamps_us: list[int] = []

    def write(self, frame, t_us=None) -> None:
        self.frames.append(bytes(frame))

    def write_records(self, data, count: int) -> None:
        data = bytes(data)
        i = 0
        for _ in range(count):
            self.stamps_us.append(int.from_bytes(data[i:i + 8], "big"))
            f = i + 8
            if data[f] == 0xFD:
                flen = 12 + data[f + 1] + (13 if data[f + 2] & 1 else 0)
            else:
                flen = 8 + data[f + 1]
            self.frames.append(data[f:f + flen])
            i = f + flen
        assert i == len(data), "the block holds exactly `count` records"

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass
