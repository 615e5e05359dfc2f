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
