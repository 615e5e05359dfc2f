"""The machine's own floor for a 2 ms real-time loop: the firmware's scheduler and clock with no
work at all, counting deadline misses by the firmware's rule.

Run: PYTHONPATH=. python3 benchmarks/bench_wakeup_floor.py [--seconds S] [--loops K]

Each of K processes (default 1) runs `tools/flight/empty_loop.py` (what `formation timing
--floor` runs beside its measurement): `Scheduler.end_tick(sleep=True)` on a `MonotonicClock`
(1 µs timer slack) for S seconds (default 60) and nothing else, a tick of zero work. A tick then
misses its deadline only when the sleep to the deadline before it woke more than one whole tick
late. What this prints is what the machine does to a 2 ms loop that runs alone with no work.
Beside a running stack (`formation timing --floor`) the same loop missed fewer (busy cores wake
sooner on the development VM) and the vehicles more (their own contention). The host's steal
time over the run is printed beside (the `steal` column of /proc/stat, in the kernel's clock
ticks), and so is the CPU of any `kdamond` kernel thread (DAMON, the kernel's memory-access
monitor): on the development VM it runs ~1.2 ms every 0.512 s and 3.3–4.1 ms every 5.12 s, and a
sleeper whose CPU it holds wakes that much late (docs/firmware.md, "The machine's own floor").
Figures only, no asserts.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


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
    tmp = Path(tempfile.mkdtemp(prefix="wakeup-floor-"))
    outs = [tmp / f"loop-{k}.json" for k in range(1, args.loops + 1)]
    steal0, kd0 = _steal(), _kdamond_ns()
    procs = [subprocess.Popen([sys.executable, "-m", "tools.flight.empty_loop",
                               str(args.seconds), str(out)], env=env, cwd=REPO) for out in outs]
    try:
        for p in procs:
            p.wait(timeout=args.seconds + 60)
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
        r = json.loads(out.read_text())
        late = r["late_us"]
        print(f"  loop {k}: {r['deadline_misses']} deadline misses in {r['ticks']} ticks "
              f"({r['skipped_ticks']} skipped); wake-up lateness p50 {late['p50']:.0f} us, "
              f"p99.9 {late['p99.9']:.0f} us, max {late['max']:.0f} us; "
              f"{r['late_over_1ms']} later than 1 ms")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
