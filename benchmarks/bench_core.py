"""Time one UAV's FormationController.update() (µs): median and p99, reservoir 100 and 1000.

Run: python3 benchmarks/bench_core.py [--ticks N]. Scenario-B numbers (in-memory scenario of the
unit tests), stable mode, one controller fed a moving own state and fixed neighbours. Also times
the baselines and the literal mode's per-tick cost (which is the same maths without sub-steps).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "hil_tests" / "unit"))
from _core_scenarios import own_state, paper_b  # noqa: E402

from firmware_py.core.formation import ControlOutput, FormationController  # noqa: E402


def bench(reservoir: int, kind: str, ticks: int, **esn) -> tuple[float, float, int]:
    sc = paper_b(reservoir, **esn)
    c = FormationController(sc, 0, kind)
    out = ControlOutput()
    own = own_state(sc, 0)
    nbr = np.zeros((3, 4, 3)); nbr[1, 0] = [1.0, -2.0, 0.5]; nbr[2, 1] = [0.3, 0.1, -0.2]
    valid = np.array([False, True, True]); adj = np.array([0.0, 1.0, 1.0])
    dts = np.empty(ticks)
    clock = time.perf_counter_ns
    for k in range(200):  # warm-up
        own[1] += 0.06
        c.update(k * 2000, own, nbr, valid, adj, out)
    for k in range(200, 200 + ticks):
        own[1] += 0.06
        t0 = clock()
        c.update(k * 2000, own, nbr, valid, adj, out)
        dts[k - 200] = clock() - t0
    dts *= 1e-3
    return float(np.median(dts)), float(np.percentile(dts, 99)), c.esn.storage_bytes()


def main() -> None:
    import gc
    gc.disable()  # the firmware loop would not collect garbage mid-tick either
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=5000)
    args = ap.parse_args()
    print(f"FormationController.update(), one UAV, {args.ticks} ticks (µs)")
    print(f"{'case':44s} {'median':>8s} {'p99':>8s} {'ESN bytes':>10s}")
    cases = [
        ("proposed, stable, reservoir 100", 100, "proposed", {}),
        ("proposed, stable, reservoir 1000", 1000, "proposed", {}),
        ("proposed, stable, reservoir 1000, density .1", 1000, "proposed", {"density": 0.1}),
        ("proposed, stable, reservoir 1000, substeps 10", 1000, "proposed", {"substeps": 10}),
        ("backstepping", 100, "backstepping", {}),
        ("dob", 100, "dob", {}),
    ]
    for label, n, kind, esn in cases:
        med, p99, nbytes = bench(n, kind, args.ticks, **esn)
        print(f"{label:44s} {med:8.1f} {p99:8.1f} {nbytes:10d}", flush=True)


if __name__ == "__main__":
    main()
