"""Keep Python's garbage collector from pausing the 2 ms loop.

At the end of start-up (everything allocated, the first messages decoded) `freeze()` moves every
live object to the permanent generation (`gc.freeze()`), so no later collection walks them, and
`gc.disable()` stops automatic collections. The loop makes no reference cycles of its own
(pymavlink messages and the decoded structs are freed by reference counting), so garbage does not
pile up; to be safe the loop calls `maybe_collect(slack_ns)` after each tick: once every
`every_ticks` (500 = 1 s) and only when the tick left at least `min_slack_ns` of slack, it runs a
generation-0 collection (a few tens of µs over an empty young generation) and times it into the
`gc` perf counter. `mode="never"` skips even that (the collection count then stays 0).
"""
from __future__ import annotations

import gc


class GcPolicy:
    def __init__(self, mode: str = "slack", every_ticks: int = 500,
                 min_slack_ns: int = 1_000_000) -> None:
        if mode not in ("slack", "never", "default"):
            raise ValueError(f"gc mode must be slack, never or default, got {mode!r}")
        self.mode = mode
        self.every_ticks = int(every_ticks)
        self.min_slack_ns = int(min_slack_ns)
        self.collections = 0
        self.collected_objects = 0
        self.deferred = 0
        self._ticks = 0
        self.frozen = False

    def freeze(self) -> None:
        if self.mode == "default":
            return
        gc.collect()
        gc.freeze()
        gc.disable()
        self.frozen = True

    def maybe_collect(self, slack_ns: int, clock=None, counter=None) -> bool:
        if self.mode != "slack":
            return False
        self._ticks += 1
        if self._ticks < self.every_ticks:
            return False
        if slack_ns < self.min_slack_ns:
            self.deferred += 1  # try again next tick
            return False
        self._ticks = 0
        if clock is not None and counter is not None:
            counter.begin(clock.now_ns())
        self.collected_objects += gc.collect(0)
        if clock is not None and counter is not None:
            counter.end(clock.now_ns())
        self.collections += 1
        return True

    def restore(self) -> None:
        if self.frozen:
            gc.unfreeze()
            gc.enable()
            self.frozen = False
