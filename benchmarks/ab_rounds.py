"""Same-run A/B rounds for the benchmarks that time this tree against an older checkout.

On a shared machine only figures taken in the same minutes compare, so the old tree is measured
before and after each measurement of this one (old, new, old, new, …, old) and each new figure is
read against the two old ones beside it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path


def run_in_tree(tree: Path, snippet: str, *args: str, timeout_s: float | None = None) -> dict:
    """Run `snippet` (Python source that prints one JSON line last) in a fresh process whose
    code is `tree`'s (its PYTHONPATH and working directory), with `args` as sys.argv[1:];
    returns that line's object. A failed run ends the benchmark with its last stderr line."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", snippet, *map(str, args)], cwd=tree, env=env,
                       capture_output=True, text=True, timeout=timeout_s,
                       stdin=subprocess.DEVNULL)
    if r.returncode != 0:
        raise SystemExit(f"{Path(sys.argv[0]).name}: the measurement in {tree} failed: "
                         f"{(r.stderr.strip().splitlines() or ['?'])[-1]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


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
