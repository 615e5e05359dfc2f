"""The replay's link reads as a flight's link does: `poll(handler, max_datagrams)` hands over the
pending logged messages, each as the datagram it came in, at most `max_datagrams` of them."""
from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from tools.flight.replay import ReplayLink


def _logged_heartbeats(n: int) -> list:
    """n heartbeats of system 250 as a tlog reader hands them over (decoded, with their bytes)."""
    tx = mavlink.MAVLink(None, 250, 51)
    rx = mavlink.MAVLink(None)
    out = []
    for _ in range(n):
        frame = tx.heartbeat_encode(6, 8, 0, 0, 4).pack(tx)
        out.append(rx.parse_char(frame))
    return out


def test_the_replay_link_polls_at_most_max_datagrams():
    link = ReplayLink(1)
    try:
        got = []
        link.pending = _logged_heartbeats(3)
        assert link.poll(lambda m, s: got.append(m.get_type()), 2) == 2
        assert got == ["HEARTBEAT"] * 2 and len(link.pending) == 1
        assert link.poll(lambda m, s: got.append(m.get_type())) == 1
        assert len(got) == 3 and link.pending == []
    finally:
        link.close()
