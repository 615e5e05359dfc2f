"""The 2 ms scheduler: integer-µs absolute deadlines on an injectable clock.

Real time: tick k starts at `start + k·tick`; after the work the loop sleeps to the next absolute
deadline (never "sleep 2 ms", which would drift by the work time). A tick whose work ends after the
next deadline is a deadline miss; the schedule then skips the deadlines already passed (counted in
`skipped`) instead of bursting to catch up, as a flight controller must not run two control steps
back to back on stale data.
"""
from __future__ import annotations

from firmware_py.base.constants import TICK_US


class Scheduler:
    def __init__(self, clock, tick_us: int = TICK_US) -> None:
        if tick_us <= 0:
            raise ValueError("tick_us must be positive")
        self.clock = clock
        self.tick_us = int(tick_us)
        self.start_ns = 0
        self.next_deadline_ns = 0
        self.ticks = 0
        self.misses = 0
        self.skipped = 0
        self.shifts = 0
        self.last_slack_ns = 0

    def start(self) -> None:
        self.start_ns = self.clock.now_ns()
        self.next_deadline_ns = self.start_ns + self.tick_us * 1000
        self.ticks = 0

    def now_us(self) -> int:
        """Microseconds since `start()` (the firmware's own time in real-time mode)."""
        return (self.clock.now_ns() - self.start_ns) // 1000

    def tick_start_us(self) -> int:
        """The nominal start of the current tick, µs since start (the tick's time_usec)."""
        return (self.next_deadline_ns - self.start_ns) // 1000 - self.tick_us

    def slack_ns(self) -> int:
        return self.next_deadline_ns - self.clock.now_ns()

    def shift_ns(self, ns: int) -> None:
        """Move every later deadline `ns` later (the current tick lasts that much longer; not a
        miss). Real time only: the phase against the simulator's states (runtime/phase.py)."""
        self.next_deadline_ns += int(ns)
        self.shifts += 1

    def end_tick(self, sleep: bool = True) -> bool:
        """Account for the tick that just ended and (optionally) sleep to the next deadline.
        Returns True when this tick missed its deadline."""
        now = self.clock.now_ns()
        self.ticks += 1
        tick_ns = self.tick_us * 1000
        slack = self.next_deadline_ns - now
        self.last_slack_ns = slack
        missed = slack < 0
        if missed:
            # Run the next tick at once, in the window that contains `now`; windows that passed
            # entirely are skipped.
            self.misses += 1
            behind = (-slack) // tick_ns
            self.skipped += behind
            self.next_deadline_ns += (behind + 1) * tick_ns
            return True
        if sleep:
            self.clock.sleep_until_ns(self.next_deadline_ns)
        self.next_deadline_ns += tick_ns
        return False
