"""Wall time of `formation reproduce SCENARIO` (issue 11's target: paper-b in ≤ 15 s), optionally
against another checkout of the project, alternating the two so that both see the same load.

    python3 benchmarks/bench_reproduce.py [--scenario paper-b] [--rounds 2]
                                          [--against /path/to/other/checkout] [-- EXTRA ARGS]

Each round runs the command once per tree (`python3 -m tools reproduce … --no-progress` with that
tree first on PYTHONPATH, into a temporary folder) and prints its wall time, its CPU time (the
process and its children) and whether the run folders' metrics.json agree (bit for bit, the wall
times left out). The first run of a tree also pays the compiled kernels' cache check.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _metrics(folder: Path) -> dict:
    (run,) = [p for p in folder.iterdir() if p.is_dir()]
    doc = json.loads((run / "metrics.json").read_text())
    doc.pop("_scenario", None)
    for info in doc.get("_runs", {}).values():
        info.pop("wall_s", None)
    return doc


def _run(tree: Path, scenario: str, extra: list[str]) -> tuple[float, float, dict]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    with tempfile.TemporaryDirectory() as tmp:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "tools", "reproduce", scenario, "--no-progress",
                        "--out", tmp, *extra], cwd=tree, env=env, check=True,
                       stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        return wall, cpu, _metrics(Path(tmp))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-b")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--against", type=Path, default=None,
                    help="another checkout, run alternately with this one")
    ap.add_argument("extra", nargs="*", help="more arguments for `formation reproduce`")
    a = ap.parse_args()
    trees = [("this", HERE)] + ([("against", a.against.resolve())] if a.against else [])
    print(f"formation reproduce {a.scenario} {' '.join(a.extra)}; load "
          f"{os.getloadavg()[0]:.2f} at the start")
    first = None
    for k in range(a.rounds):
        for name, tree in trees:
            wall, cpu, metrics = _run(tree, a.scenario, a.extra)
            first = metrics if first is None else first
            same = "identical" if metrics == first else "DIFFERENT"
            print(f"round {k + 1} {name:8s} {tree}: wall {wall:6.1f} s, CPU {cpu:6.1f} s, "
                  f"metrics {same}; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
