"""The firmware's event counters, registered once and reported from the registry everywhere.

As PX4's `perf_alloc()` / `perf_print_all()`: each counter is declared once, with the key it has in
every report and a one-line meaning. The loop increments plain slotted attributes of
`LoopCounters` (`count.rejected_states += 1`: no lookup, no allocation on the tick), and the
counters that other runtime objects keep (the neighbour table, the failsafe, the parameter store,
the GC policy, the scheduler) are registered by a getter. The text report, the JSON report
(`perf_dict`), SYS_STATUS's error count and the NAMED_VALUE_FLOATs all read `CounterRegistry`, so
a counter added here appears in all of them.
"""
from __future__ import annotations

from typing import Callable

__all__ = ["LOOP_COUNTERS", "LoopCounters", "CounterRegistry"]

# The loop's own counters: (attribute = report key, meaning).
LOOP_COUNTERS: tuple[tuple[str, str], ...] = (
    ("states", "simulator states received"),
    ("rejected_states", "states with a non-finite field: rejected, the last good one used"),
    ("stale_states", "states older than one already used or pending: dropped"),
    ("superseded_states", "states overtaken by a newer one before their tick: dropped"),
    ("duplicate_states", "states with the time of one already pending or answered"),
    ("reanswers", "lockstep: cached answers re-sent for a retransmitted state"),
    ("held_ticks", "real time: ticks with no new state (law not stepped, answer held)"),
    ("gap_states", "states more than one tick after the law's last step"),
    ("gap_substeps", "extra law sub-steps run over those gaps"),
    ("law_rejections", "ticks the law rejected an input (its return code was not 0)"),
    ("compute_misses", "ticks whose compute took longer than the tick"),
    ("errors", "exceptions caught in the law (answered with the failsafe command)"),
    ("slot_joins", "rejoins that reached their slot and were taken back into the formation "
                   "(controller.rejoin_gate_m)"),
)


class LoopCounters:
    """The loop's counters as plain integer attributes (the fast path)."""

    __slots__ = tuple(name for name, _ in LOOP_COUNTERS)

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)


class CounterRegistry:
    """Every counter of one vehicle's firmware, in report order: key, getter, meaning."""

    def __init__(self) -> None:
        self._entries: list[tuple[str, Callable[[], int], str]] = []
        self._keys: set[str] = set()

    def register(self, key: str, getter: Callable[[], int], meaning: str) -> None:
        if key in self._keys:
            raise ValueError(f"counter {key!r} registered twice")
        self._keys.add(key)
        self._entries.append((key, getter, meaning))

    def register_loop(self, count: LoopCounters) -> None:
        for name, meaning in LOOP_COUNTERS:
            self.register(name, (lambda c=count, n=name: getattr(c, n)), meaning)

    def value(self, key: str) -> int:
        for k, getter, _ in self._entries:
            if k == key:
                return int(getter())
        raise KeyError(key)

    def total(self, keys: tuple[str, ...]) -> int:
        return sum(self.value(k) for k in keys)

    def values(self) -> dict[str, int]:
        """{key: value} in registration order (the JSON report)."""
        return {k: int(getter()) for k, getter, _ in self._entries}

    def meanings(self) -> dict[str, str]:
        return {k: meaning for k, _, meaning in self._entries}

    def text_lines(self, width: int = 100) -> list[str]:
        """`counters: key value, key value, …` wrapped at `width` (the text report)."""
        lines: list[str] = []
        line = "counters:"
        for k, v in self.values().items():
            item = f" {k} {v},"
            if len(line) + len(item) > width:
                lines.append(line)
                line = "counters (cont.):"
            line += item
        lines.append(line.rstrip(","))
        return lines
