"""Same-run A/B rounds for the benchmarks that time this tree against an older checkout.

On a shared machine only figures taken in the same minutes compare, so the old tree is measured
before and after each measurement of this one (old, new, old, new, …, old) and each new figure is
read against the two old ones beside it.
"""
from __future__ import annotations

from collections.abc import Callable


def alternate(measure_old: Callable[[], dict], measure_new: Callable[[], dict], rounds: int,
              show: Callable[[str, dict], None]) -> list[tuple[dict, dict, dict]]:
    """Run old, then `rounds` × (new, old), calling `show(tag, result)` after each; returns one
    (new, old before it, old after it) per round."""
    runs = [measure_old()]
    show("old", runs[-1])
    for _ in range(rounds):
        for tag, measure in (("new", measure_new), ("old", measure_old)):
            runs.append(measure())
            show(tag, runs[-1])
    return [(runs[k], runs[k - 1], runs[k + 1]) for k in range(1, len(runs), 2)]
