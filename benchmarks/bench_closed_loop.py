"""CPU time of the in-process kinematic closed loop (`tools.flight.closed_loop.run_closed_loop`),
the loop every kinematic campaign run and `formation reproduce` fly, per controller kind,
optionally against another checkout of the project, alternating the two so both see the same load.

    python3 benchmarks/bench_closed_loop.py [--scenario paper-b] [--seconds 60] [--reservoir 200]
                                            [--rounds 2] [--against /path/to/other/checkout]

The defaults are one run of the 360-run example campaign (`campaigns/paper-b-sweep.toml`: paper-b,
60 s, reservoir 200). Each round runs every kind once per tree, in a fresh process with that tree
first on PYTHONPATH (after one short warm-up flight, so that the compiled kernels' cache check is
not timed), and prints the CPU seconds of each run, the µs per vehicle and tick, and whether the
two trees' Table III metrics agree bit for bit. Asserts nothing: on a shared machine only the
same-run ratios compare.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from ab_rounds import run_in_tree  # benchmarks/ab_rounds.py, beside this script

HERE = Path(__file__).resolve().parents[1]
KINDS = ("proposed", "backstepping", "dob")

# run in a fresh process with PYTHONPATH = the tree measured; prints one JSON line
_ONE = r"""
import json, sys, time
from firmware_py.scenario import load_scenario
from tools.flight.closed_loop import run_closed_loop
name, seconds, reservoir = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
sc = load_scenario(name, {"scenario.duration_s": seconds, "esn.reservoir": reservoir})
run_closed_loop(load_scenario(name, {"scenario.duration_s": 0.1, "esn.reservoir": reservoir}),
                "proposed")
out = {}
for kind in sys.argv[4:]:
    c0 = time.process_time()
    r = run_closed_loop(sc, kind)
    out[kind] = {"cpu_s": time.process_time() - c0, "ticks": r.n_ticks_run,
                 "vehicles": sc.n_vehicles, "metrics": json.dumps(r.metrics)}
print(json.dumps(out))
"""


def _run(tree: Path, a) -> dict:
    return run_in_tree(tree, _ONE, a.scenario, a.seconds, a.reservoir, *KINDS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-b")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--reservoir", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--against", type=Path, default=None,
                    help="another checkout, run alternately with this one")
    a = ap.parse_args()
    trees = [("this", HERE)] + ([("against", a.against.resolve())] if a.against else [])
    print(f"run_closed_loop {a.scenario}, {a.seconds:g} s, reservoir {a.reservoir}; load "
          f"{os.getloadavg()[0]:.2f} at the start")
    for rnd in range(1, a.rounds + 1):
        got = {}
        for label, tree in trees:
            got[label] = _run(tree, a)
            cells = []
            for kind in KINDS:
                r = got[label][kind]
                per = r["cpu_s"] / (r["ticks"] * r["vehicles"]) * 1e6
                cells.append(f"{kind} {r['cpu_s']:.3f} s ({per:.1f} µs/vehicle-tick)")
            print(f"round {rnd} {label:>7}: " + ", ".join(cells), flush=True)
        if len(got) == 2:
            ratios = ", ".join(f"{k} {got['against'][k]['cpu_s'] / got['this'][k]['cpu_s']:.2f}×"
                               for k in KINDS)
            same = all(got["this"][k]["metrics"] == got["against"][k]["metrics"] for k in KINDS)
            print(f"round {rnd}: CPU against/this {ratios}; metrics "
                  f"{'identical' if same else 'DIFFER'}")
    print(f"load {os.getloadavg()[0]:.2f} at the end")


if __name__ == "__main__":
    main()
