"""Re-execution speed of `formation replay`: reading the log and re-executing it, wall and CPU.

    python3 benchmarks/bench_replay.py [LOG.tlog]
    python3 benchmarks/bench_replay.py LOG.tlog --ab OLD_TREE [--rounds N]

Without a log it flies a 2 s jsbsim-b flight (lockstep, three UAVs) into a temporary folder and
re-executes each vehicle's firmware log. With `--ab OLD_TREE` (a checkout of an older commit, e.g.
`git archive 6ceb375 | tar -x -C /tmp/old`) the same log is timed alternately with that tree's
code and with this one's (old, new, old, new, …, old: `--rounds` new runs, default 1), each in a
fresh process, and the CPU ratios old/new of each new run against the mean of the old runs beside
it are printed: on a shared machine only same-run ratios compare. Prints the figures; asserts
nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ab_rounds import alternate  # benchmarks/ab_rounds.py, beside this script

ROOT = Path(__file__).resolve().parent.parent

# run in a fresh process with PYTHONPATH = the tree measured; prints one JSON line
_ONE = r"""
import json, sys, time
from pathlib import Path
from tools.flight.replay import find_scenario, pick_vehicle, read_log, reexecute
p = Path(sys.argv[1])
c0, w0 = time.process_time(), time.perf_counter()
log = read_log(p)
c1, w1 = time.process_time(), time.perf_counter()
rep = reexecute(log, pick_vehicle(log, None), find_scenario(log.path, None))
c2, w2 = time.process_time(), time.perf_counter()
print(json.dumps({"records": log.records, "ticks": rep.states_fed, "flown_s": rep.flown_s,
                  "read_cpu": c1 - c0, "read_wall": w1 - w0, "reexec_cpu": c2 - c1,
                  "reexec_wall": w2 - w1, "exact": rep.exact, "verdict": rep.verdict()}))
"""


def measure(log_path: Path, tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, "-c", _ONE, str(log_path)], cwd=tree, env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def line(tag: str, r: dict) -> str:
    cpu = r["read_cpu"] + r["reexec_cpu"]
    return (f"{tag:>4}: {r['records']} records read in {r['read_cpu']:.2f} s CPU "
            f"({r['read_wall']:.2f} s wall); {r['ticks']} ticks re-executed in "
            f"{r['reexec_cpu']:.2f} s CPU ({r['reexec_wall']:.2f} s wall) = "
            f"{r['flown_s'] / r['reexec_cpu']:.1f}x real time per CPU-s "
            f"({r['flown_s'] / r['reexec_wall']:.1f}x wall), read + re-execution "
            f"{r['flown_s'] / cpu:.1f}x per CPU-s; exact: {r['exact']}")


def ab(log_path: Path, old: Path, rounds: int) -> None:
    rounds_run = alternate(lambda: measure(log_path, old), lambda: measure(log_path, ROOT),
                           rounds, lambda tag, r: print(line(tag, r), flush=True))
    for k, (new, before, after) in enumerate(rounds_run, 1):
        for key in ("read_cpu", "reexec_cpu"):
            o = (before[key] + after[key]) / 2
            print(f"run {k}: {key} old {o:.2f} s / new {new[key]:.2f} s = {o / new[key]:.2f}x")
        o = (before["read_cpu"] + before["reexec_cpu"] + after["read_cpu"]
             + after["reexec_cpu"]) / 2
        print(f"run {k}: read + re-execution CPU old {o:.2f} s / new "
              f"{new['read_cpu'] + new['reexec_cpu']:.2f} s = "
              f"{o / (new['read_cpu'] + new['reexec_cpu']):.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?", type=Path)
    ap.add_argument("--ab", type=Path, default=None, metavar="OLD_TREE")
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args()
    if args.log is not None:
        if args.ab is not None:
            ab(args.log, args.ab.resolve(), args.rounds)
        else:
            print(line("new", measure(args.log, ROOT)))
        return
    sys.path.insert(0, str(ROOT))
    from tools.flight.fly import fly_scenario

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        t0 = time.perf_counter()
        res = fly_scenario("jsbsim-b", "proposed", run, overrides={"scenario.duration_s": 2.0},
                           progress=False, analyse=False)
        wall = time.perf_counter() - t0
        sim = json.loads((run / "sim-summary.json").read_text())
        print(f"flight: {res.status}, 2 s simulated, {wall:.1f} s wall for fly (simulator loop "
              f"{sim['wall_s']:.1f} s)")
        for sysid in (1, 2, 3):
            print(line(f"uav{sysid}", measure(run / f"firmware{sysid}_sim.tlog", ROOT)))


if __name__ == "__main__":
    main()
