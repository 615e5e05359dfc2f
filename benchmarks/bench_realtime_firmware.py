"""Real-time flights (`formation fly --realtime`) of one scenario with one or more source trees,
interleaved (A B A B …) so that every tree flies under the same machine load; prints per flight
the worst Table III figures, the simulator's lateness and the firmwares' state counters.

    python3 benchmarks/bench_realtime_firmware.py --tree before=/tmp/before_tree --tree after=. \
        --pairs 2 --scenario paper-b --duration 3

A tree is a checkout (its `tools`, `firmware_py`, `sitl`, `mavlink_bridge` are imported from it:
the flight runs with cwd = the tree and PYTHONPATH = the tree). Figures only, no asserts.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def fly(tree: Path, out: Path, scenario: str, duration: float, transient: float) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, "-m", "tools", "fly", scenario, "--realtime", "--duration",
           str(duration), "--set", f"scenario.transient_s={transient}", "--run-dir", str(out),
           "--no-progress"]
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    res = {"rc": p.returncode, "wall_s": wall}
    try:
        m = json.loads((out / "metrics.json").read_text())
        kind = next(k for k in m if not k.startswith("_"))
        worst = {a: 0.0 for a in ("iae", "max_fluctuation", "offset")}
        for per in m[kind].values():
            for ax in per.values():
                for a in worst:
                    v = ax[a]
                    worst[a] = max(worst[a], v if math.isfinite(v) else math.inf)
        res["worst"] = worst
    except (OSError, ValueError, StopIteration, KeyError) as exc:
        res["worst"] = None
        res["error"] = f"{exc}; {p.stderr[-300:]}"
    try:
        s = json.loads((out / "sim-summary.json").read_text())
        res["sim_rt"] = s["counters"]["realtime"]
    except (OSError, ValueError, KeyError):
        res["sim_rt"] = None
    fw = {}
    for f in sorted(out.glob("firmware-*.json")):
        d = next(iter(json.loads(f.read_text()).values()))
        fw[f.stem.split("-")[1]] = {k: d.get(k) for k in (
            "states", "superseded_states", "stale_states", "held_ticks", "gap_states",
            "gap_substeps", "failsafe_entries", "deadline_misses", "skipped")}
    res["firmware"] = fw
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tree", action="append", required=True, help="NAME=DIR")
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--scenario", default="paper-b")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--transient", type=float, default=1.5)
    a = ap.parse_args()
    trees = [(t.split("=", 1)[0], Path(t.split("=", 1)[1]).resolve()) for t in a.tree]
    base = Path(tempfile.mkdtemp(prefix="bench_rt_"))
    results = {name: [] for name, _ in trees}
    for r in range(a.pairs):
        for name, tree in trees:
            res = fly(tree, base / f"{name}{r}", a.scenario, a.duration, a.transient)
            results[name].append(res)
            load = os.getloadavg()[0]
            w, rt = res["worst"], res["sim_rt"] or {}
            print(f"{name} #{r}: rc {res['rc']} load {load:.1f} wall {res['wall_s']:.1f} s; worst "
                  + (", ".join(f"{k} {v:.4g}" for k, v in w.items()) if w else res.get("error"))
                  + f"; sim late {rt.get('late_ticks')}/{rt.get('ticks')} mean "
                  f"{rt.get('mean_late_us', 0):.0f} us worst {rt.get('worst_late_us', 0):.0f} us",
                  flush=True)
            for s, f in res["firmware"].items():
                print(f"    UAV {s}: {f}", flush=True)
    print(f"run folders under {base}")
    names = [n for n, _ in trees]
    if len(names) == 2:
        a0, a1 = names
        for k in ("iae", "max_fluctuation", "offset"):
            v0 = [r["worst"][k] for r in results[a0] if r["worst"]]
            v1 = [r["worst"][k] for r in results[a1] if r["worst"]]
            if v0 and v1:
                print(f"worst {k}: {a0} {min(v0):.4g}..{max(v0):.4g}, {a1} {min(v1):.4g}.."
                      f"{max(v1):.4g}, ratio of means {a1}/{a0} "
                      f"{(sum(v1) / len(v1)) / (sum(v0) / len(v0)):.3g}")


if __name__ == "__main__":
    main()
