"""Campaign throughput: runs per minute on this machine with 1 and 2 local workers (and,
with --dask, a Dask LocalCluster of 2 worker processes), and how it scales.

    python3 benchmarks/bench_campaign.py [--seeds 8] [--duration-s 3] [--reservoir 100] [--dask]

Each run is Scenario B on the kinematic closed loop, shortened to --duration-s. The figures
include the campaign's own costs (spawning the workers, checking every run's scenario, writing
and fsync'ing one row per run): that is what a user waits for. `per-run` is the mean wall time of
one flight inside a worker, so `overhead` = what the campaign adds to the flights.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tools import campaign  # noqa: E402

SPEC = """
[campaign]
name = "bench"
scenario = "{scenario}"
controllers = ["proposed", "backstepping"]
[overrides]
"scenario.duration_s" = {duration}
"scenario.transient_s" = {transient}
"esn.reservoir" = {reservoir}
[axes]
seed = {{start = 1, stop = {seeds}, step = 1}}
"""


CPU_PER_RUN: list[float] = []


def measure(spec: Path, workdir: Path, label: str, workers: int = 2, **kw) -> tuple[float, float]:
    plan = campaign.load_plan(spec)
    t0 = time.perf_counter()
    res = campaign.run_campaign(plan, workdir / label, progress=False, workers=workers, **kw)
    wall = time.perf_counter() - t0
    rows = campaign.read_rows(workdir / label / campaign.RESULTS_NAME)
    per_run = sum(r["wall_s"] or 0.0 for r in rows) / max(1, len(rows))
    cpu = sum(r["cpu_s"] or 0.0 for r in rows)
    CPU_PER_RUN.append(cpu / max(1, len(rows)))
    n = len(res.executed)
    rate = n / wall * 60.0
    bad = res.n_failed + res.n_diverged
    # The share of `workers` cores the runs got: < 100 % when other jobs share the machine.
    share = cpu / (wall * workers) * 100.0
    print(f"{label:>12}: {n} runs in {wall:6.1f} s = {rate:6.1f} runs/min; per-run "
          f"{per_run:5.2f} s wall, {cpu / max(1, n):5.2f} s CPU in a worker; the runs got "
          f"{share:3.0f} % of {workers} core(s)" + (f"; {bad} failed or diverged" if bad else ""))
    return rate, per_run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--duration-s", type=float, default=3.0)
    ap.add_argument("--reservoir", type=int, default=100)
    ap.add_argument("--dask", action="store_true", help="also a Dask LocalCluster, 2 workers")
    ap.add_argument("--repeat", type=int, default=2,
                    help="rounds, 1 and 2 workers interleaved; the best round of each is kept "
                         "(the machine is shared: the best is the least disturbed)")
    args = ap.parse_args()

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load average {load:.2f}; python {platform.python_version()}")
    print(f"campaign: 2 controllers × {args.seeds} seeds, Scenario B {args.duration_s:g} s, "
          f"reservoir {args.reservoir}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = tmp / "bench.toml"
        spec.write_text(SPEC.format(scenario=REPO / "scenarios" / "paper-b.toml",
                                    duration=args.duration_s,
                                    transient=min(1.0, args.duration_s / 2),
                                    reservoir=args.reservoir, seeds=args.seeds))
        best: dict[int, tuple[float, float]] = {}
        for k in range(args.repeat):
            for w in (1, 2):
                rate, per = measure(spec, tmp, f"{w} worker{'s' if w > 1 else ''}#{k}", workers=w)
                if w not in best or rate > best[w][0]:
                    best[w] = (rate, per)
        (r1, p1), (r2, p2) = best[1], best[2]
        print(f"best: 1 worker {r1:.1f} runs/min, 2 workers {r2:.1f} runs/min")
        print(f"scaling 1 → 2 workers: × {r2 / r1:.2f} (efficiency {r2 / r1 / 2 * 100:.0f} %); "
              f"per-run time × {p2 / p1:.2f} with 2 workers sharing the machine")
        if args.dask:
            import distributed

            cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1,
                                               processes=True, host="127.0.0.1",
                                               dashboard_address=None)
            try:
                rd, _ = measure(spec, tmp, "dask 2", workers=2,
                                scheduler=cluster.scheduler_address)
            finally:
                cluster.close()
            print(f"dask LocalCluster(2) / local pool(2): × {rd / r2:.2f}")
    cpu = sorted(CPU_PER_RUN)[len(CPU_PER_RUN) // 2]
    print(f"CPU per run (median over the rounds): {cpu:.2f} s → ceiling on idle cores: "
          f"{60.0 / cpu:.0f} runs/min per core, {2 * 60.0 / cpu:.0f} with 2")
    return 0


if __name__ == "__main__":
    sys.exit(main())
