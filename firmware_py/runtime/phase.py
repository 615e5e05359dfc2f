"""Real time: keep the 2 ms schedule away from the phase at which the simulator's states arrive.

The firmware's grid and the real-time simulator's are both absolute on CLOCK_MONOTONIC with the
same period, so the phase between them is whatever the two starts gave, for the whole flight.
When the states arrive about when the firmware wakes, the wake-up's jitter puts each one on
either side of it: a tick with two states (the older `superseded`) and then one with none
(`held`: the law waits a tick). Measured on the idle machine (docs/firmware.md): 11–36 % of the
ticks of the vehicles that started so, 0.06–0.2 % of the others', with the most deadline misses.

`PhaseKeeper` counts the ticks with either over a window; past a threshold it moves the shared
schedule half a tick later (`Scheduler.shift_ns`: one tick lasts 3 ms, no deadline is missed),
which puts the arrivals in the middle of the window. ArduPilot's loop waits for its IMU sample
instead; this keeps the fixed 2 ms grid and only chooses its phase. A late or lossy simulator
also makes held ticks, which no phase cures, so the schedule moves at most once per
`MIN_TICKS_BETWEEN`. Counted in the loops' `schedule_shifts`.
"""
from __future__ import annotations

WINDOW_TICKS = 500  # 1 s of ticks
# Ticks of a window with a held tick or a superseded state that call for a shift: 5 %, against
# the 0.06–0.2 % of a well-placed schedule and the 11–36 % of a badly placed one.
STRADDLE_TICKS = 25
MIN_TICKS_BETWEEN = 5000  # 10 s


class PhaseKeeper:
    __slots__ = ("_last_events", "_ticks", "_straddles", "_since_shift")

    def __init__(self) -> None:
        self._last_events = 0
        self._ticks = 0
        self._straddles = 0
        self._since_shift = MIN_TICKS_BETWEEN

    def after_pass(self, loops, sched) -> bool:
        """Called once per real-time pass, after its ticks and before its sleep; True when it
        moved the schedule."""
        events = 0
        for l in loops:
            c = l.count
            events += c.held_ticks + c.superseded_states
        if events != self._last_events:
            self._last_events = events
            self._straddles += 1
        self._ticks += 1
        self._since_shift += 1
        if self._ticks < WINDOW_TICKS:
            return False
        straddles, self._ticks, self._straddles = self._straddles, 0, 0
        if straddles < STRADDLE_TICKS or self._since_shift < MIN_TICKS_BETWEEN:
            return False
        sched.shift_ns(sched.tick_us * 500)  # half a tick, in ns
        self._since_shift = 0
        return True
