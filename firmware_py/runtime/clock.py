"""Clocks: the only place the firmware reads time. Integer nanoseconds; tests inject `FakeClock`.

`MonotonicClock` is `time.monotonic_ns` plus a sleep to an absolute deadline (coarse
`time.sleep` to ~200 µs before, then a short spin, because Linux `nanosleep` wakes 50–100 µs late
and a 2 ms tick cannot afford that on every deadline). `FakeClock` advances only when told to or
when the loop sleeps, so a test drives the loop deterministically.
"""
from __future__ import annotations

import time

# Sleep coarse until this close to the deadline, then spin (yielding) for the rest.
SPIN_NS = 200_000


class MonotonicClock:
    """The real clock."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.monotonic_ns()
        if remaining > SPIN_NS:
            time.sleep((remaining - SPIN_NS) * 1e-9)
        while time.monotonic_ns() < deadline_ns:
            time.sleep(0)  # yield the core to the other processes while spinning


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
