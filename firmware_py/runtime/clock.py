"""Clocks: the only place the firmware reads time. Integer nanoseconds; tests inject `FakeClock`.

`MonotonicClock` is `time.monotonic_ns` plus a sleep to an absolute deadline, with the thread's
timer slack set to 1 µs: Linux wakes a sleeper up to its slack late (50 µs by default), and a
2 ms tick cannot afford that on every deadline. `FakeClock` advances only when told to or when
the loop sleeps, so a test drives the loop deterministically.

The sleep used to end in a 200 µs spin (`time.sleep(0)` until the deadline) instead of the small
slack: the same wake-up lateness, for twice the CPU per deadline (docs/firmware.md).
"""
from __future__ import annotations

import time

from firmware_py.base.timer_slack import TIMER_SLACK_NS, set_timer_slack_ns


class MonotonicClock:
    """The real clock."""

    def __init__(self) -> None:
        set_timer_slack_ns(TIMER_SLACK_NS)

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        # time.sleep never returns early; the loop only covers a sleep cut short by a signal
        # whose handler returned (PEP 475 resumes it, but with the time already remaining)
        remaining = deadline_ns - time.monotonic_ns()
        while remaining > 0:
            time.sleep(remaining * 1e-9)
            remaining = deadline_ns - time.monotonic_ns()


class FakeClock:
    """A clock for tests: `advance_us`, or `cost_ns` charged per `now_ns` read to model compute."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.t_ns = int(start_ns)
        self.cost_ns = 0  # added after every read: a stage then appears to take this long
        self.sleeps = 0

    def now_ns(self) -> int:
        t = self.t_ns
        self.t_ns += self.cost_ns
        return t

    def advance_us(self, us: int) -> None:
        self.t_ns += int(us) * 1000

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.sleeps += 1
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns
