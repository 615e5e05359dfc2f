"""An empty loop on the firmware's tick (2 ms unless told another): its scheduler and clock with no
work, as a control beside a timing run (`formation timing --floor`,
`benchmarks/bench_wakeup_floor.py`).

    python3 -m tools.flight.empty_loop SECONDS OUT.json [TICK_US] [--on-signal]

A tick (TICK_US, default the firmware's 2000 µs) of zero work misses its deadline only when the
sleep before it woke more than a whole tick late, so what this loop misses is what the machine
does to any loop of that period (cyclictest's question, counted by the firmware's own rule).
It writes its figures to OUT.json when its SECONDS are over; a bad argument is a one-line error
and exit status 2. With `--on-signal` it starts, prints "ready" and waits (up to START_WAIT_S)
for SIGUSR1 before the first tick, so that a parent can line its window up with a measurement
of its own.
"""
from __future__ import annotations

import json
import signal
import sys
from pathlib import Path

import numpy as np

from firmware_py.base.constants import TICK_US
from firmware_py.runtime.clock import MonotonicClock
from firmware_py.runtime.scheduler import Scheduler

MAX_SECONDS = 3600.0
START_WAIT_S = 300.0


def run_empty_loop(seconds: float, clock=None, tick_us: int = TICK_US) -> dict:
    """Run `seconds` of empty ticks on `clock` (default: the firmware's real clock); figures."""
    clock = clock or MonotonicClock()
    sched = Scheduler(clock, tick_us)
    n = int(seconds * 1e6) // tick_us
    tick_ns = tick_us * 1000
    late_ns = np.empty(n, dtype=np.int64)
    sched.start()
    for k in range(n):
        # how late this tick began: now against the start of the window it runs in
        late_ns[k] = clock.now_ns() - (sched.next_deadline_ns - tick_ns)
        sched.end_tick(sleep=True)
    late_us = late_ns / 1e3
    return {"ticks": n, "tick_us": tick_us, "deadline_misses": int(sched.misses),
            "skipped_ticks": int(sched.skipped),
            "late_us": {"p50": percentile(late_us, 50), "p99.9": percentile(late_us, 99.9),
                        "max": float(late_us.max()) if n else 0.0},
            "late_over_1ms": int((late_ns > 1_000_000).sum())}


def percentile(a: np.ndarray, q: float) -> float:
    """The q-th percentile of the samples `a`; 0.0 when there are none (a window without ticks).
    `formation timing` reports its own figures with it too."""
    return float(np.percentile(a, q)) if a.size else 0.0


def main(argv: list[str]) -> int:
    pos = [a for a in argv if a != "--on-signal"]
    on_signal = len(pos) < len(argv)
    if len(argv) - len(pos) > 1 or not 2 <= len(pos) <= 3:
        print("usage: python3 -m tools.flight.empty_loop SECONDS OUT.json [TICK_US] "
              "[--on-signal]", file=sys.stderr)
        return 2
    try:
        seconds = float(pos[0])
    except ValueError:
        seconds = float("nan")
    if not 0 < seconds <= MAX_SECONDS:
        print(f"empty_loop: SECONDS {pos[0]!r}: expected a number of seconds in "
              f"(0, {MAX_SECONDS:g}]", file=sys.stderr)
        return 2
    out = Path(pos[1])
    if not out.parent.is_dir():
        print(f"empty_loop: OUT.json {pos[1]!r}: its folder does not exist", file=sys.stderr)
        return 2
    tick_text = pos[2] if len(pos) == 3 else str(TICK_US)
    tick_us = int(tick_text) if tick_text.isdigit() else 0
    if tick_us < 1:
        print(f"empty_loop: TICK_US {tick_text!r}: expected a whole number of µs, 1 or more",
              file=sys.stderr)
        return 2
    if on_signal:
        # blocked before "ready" is printed: a SIGUSR1 sent after it cannot kill the process
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})
        print("ready", flush=True)
        if signal.sigtimedwait({signal.SIGUSR1}, START_WAIT_S) is None:
            print(f"empty_loop: no SIGUSR1 within {START_WAIT_S:g} s", file=sys.stderr)
            return 2
    fig = run_empty_loop(seconds, tick_us=tick_us)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(fig) + "\n")
    tmp.replace(out)  # whole or absent: the reader never sees half a file
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
