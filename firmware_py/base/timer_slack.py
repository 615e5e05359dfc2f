"""The calling thread's timer slack (Linux `prctl(PR_SET_TIMERSLACK)`), for loops that sleep to
absolute deadlines: the kernel may wake a sleeper up to its slack late (50 µs by default), so a
2 ms loop asks for ~1 µs instead. No privilege is needed; elsewhere it is a no-op."""
from __future__ import annotations

import ctypes

PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1_000  # what the 2 ms loops ask for: the firmware's clock and the simulator


def set_timer_slack_ns(ns: int) -> bool:
    """True when the kernel took it."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
