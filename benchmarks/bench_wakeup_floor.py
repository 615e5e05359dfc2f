"""The machine's own floor for a 2 ms real-time loop: the firmware's scheduler and clock with no
work at all, counting deadline misses by the firmware's rule.

Run: PYTHONPATH=. python3 benchmarks/bench_wakeup_floor.py [--seconds S] [--loops K]

Each of K processes (default 1) runs `Scheduler.end_tick(sleep=True)` on a `MonotonicClock`
(1 µs timer slack) for S seconds (default 60) and nothing else: a tick of zero work. A tick then
misses its deadline only when the sleep to the deadline before it woke more than one whole tick
late. What this prints is the least `formation timing` can report on this machine: a firmware
with a real tick misses at least these (plus what its work adds). The host's steal time over the
run is printed beside (the `steal` column of /proc/stat, in the kernel's clock ticks), and so is
the CPU of any `kdamond` kernel thread (DAMON, the kernel's memory-access monitor): on the
development VM it runs ~1.2 ms every 0.512 s and 3–7 ms every 5.12 s, and a sleeper whose CPU it
holds wakes that much late (docs/firmware.md, "The machine's own floor").
Figures only, no asserts.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_ONE = r"""
import json, sys
import numpy as np
from firmware_py.runtime.clock import MonotonicClock
from firmware_py.runtime.scheduler import Scheduler
seconds = float(sys.argv[1])
clock = MonotonicClock()
sched = Scheduler(clock, 2000)
n = int(seconds * 500)
late = np.empty(n, dtype=np.int64)
sched.start()
for k in range(n):
    deadline = sched.next_deadline_ns - 2_000_000  # the start of the tick now beginning
    late[k] = clock.now_ns() - deadline
    sched.end_tick(sleep=True)
print(json.dumps({"ticks": n, "misses": sched.misses, "skipped": sched.skipped,
                  "late_p50_us": float(np.percentile(late, 50)) / 1e3,
                  "late_p999_us": float(np.percentile(late, 99.9)) / 1e3,
                  "late_max_us": float(late.max()) / 1e3,
                  "late_over_1ms": int((late > 1_000_000).sum())}))
"""


def _steal() -> int:
    with open("/proc/stat") as f:
        return int(f.readline().split()[8])


def _kdamond_ns() -> dict[str, int]:
    """Run time (ns, /proc/PID/schedstat) of each kdamond kernel thread, by pid."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if (d / "comm").read_text().startswith("kdamond"):
                out[d.name] = int((d / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--loops", type=int, default=1, help="processes running the empty loop")
    args = ap.parse_args()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    steal0, kd0 = _steal(), _kdamond_ns()
    procs = [subprocess.Popen([sys.executable, "-c", _ONE, str(args.seconds)], env=env,
                              stdout=subprocess.PIPE, text=True) for _ in range(args.loops)]
    try:
        outs = [p.communicate(timeout=args.seconds + 60)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    steal = _steal() - steal0
    kd_ms = sum(v - kd0[k] for k, v in _kdamond_ns().items() if k in kd0) / 1e6
    print(f"{args.loops} empty 2 ms loop(s), {args.seconds:g} s each, load "
          f"{os.getloadavg()[0]:.2f} at the end, steal {steal} clock ticks over the run, "
          + (f"kdamond ran {kd_ms:.0f} ms" if kd0 else "no kdamond thread"))
    for k, out in enumerate(outs, 1):
        r = json.loads(out.strip().splitlines()[-1])
        print(f"  loop {k}: {r['misses']} deadline misses in {r['ticks']} ticks "
              f"({r['skipped']} skipped); wake-up lateness p50 {r['late_p50_us']:.0f} us, "
              f"p99.9 {r['late_p999_us']:.0f} us, max {r['late_max_us']:.0f} us; "
              f"{r['late_over_1ms']} later than 1 ms")


if __name__ == "__main__":
    main()
