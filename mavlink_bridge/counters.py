"""What a link saw and did: one `Counters` per link, shared by its receive and send paths."""
from __future__ import annotations

from . import codec

__all__ = ["Counters", "DROP_REASONS", "TX_DROP_REASONS"]

DROP_REASONS = ("bad_signature", "unknown_sender", codec.DROP_OUT_OF_RANGE,
                codec.DROP_NON_FINITE, codec.DROP_BAD_LAYOUT, codec.DROP_INCOMPLETE)
# out_of_range: a finite value float32 cannot hold (|x| ≥ codec.F32_OVERFLOW) in a state or an
# actuator command, refused as a non-finite one is
TX_DROP_REASONS = ("no_peer", "non_finite", "out_of_range", "send_error", "backlog_full")


class Counters:
    """What a link saw and did. `dropped` and `tx_dropped` are dicts keyed by reason."""

    __slots__ = ("msgs_in", "msgs_out", "bytes_in", "bytes_out", "datagrams_in", "datagrams_out",
                 "in_by_type", "out_by_type", "crc_errors", "seq_gaps", "seq_gaps_forwarded",
                 "parse_errors", "truncated", "junk_bytes", "unknown_msgid", "dropped",
                 "tx_dropped")

    def __init__(self) -> None:
        self.msgs_in = self.msgs_out = 0
        self.bytes_in = self.bytes_out = 0
        self.datagrams_in = self.datagrams_out = 0
        self.in_by_type: dict = {}
        self.out_by_type: dict = {}
        self.crc_errors = 0
        # Messages missing from the senders' sequence numbers: of the link's direct peers (lost
        # on this link), and of the other senders, whose frames a router forwarded (lost before
        # or on the way, or not forwarded by the router's filters: not told apart).
        self.seq_gaps = 0
        self.seq_gaps_forwarded = 0
        self.parse_errors = 0  # runs of bytes that are not a frame start, bad incompat flags
        self.truncated = 0  # frames cut short by the end of a datagram (or of the link)
        self.junk_bytes = 0
        self.unknown_msgid = 0  # valid-looking frames of ids the common dialect lacks
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.tx_dropped = dict.fromkeys(TX_DROP_REASONS, 0)

    def rejected(self) -> int:
        """Every frame or message refused on receive, whatever the reason."""
        return (self.crc_errors + self.parse_errors + self.truncated + self.unknown_msgid
                + sum(self.dropped.values()))

    def as_dict(self) -> dict:
        return {n: (dict(getattr(self, n)) if isinstance(getattr(self, n), dict)
                    else getattr(self, n)) for n in self.__slots__}
