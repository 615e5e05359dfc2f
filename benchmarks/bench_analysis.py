"""What `formation fly` spends after the flight: the analysis of its run folder, by stage.

    python3 benchmarks/bench_analysis.py RUN_DIR [--repeat 3]

Copies RUN_DIR to a temporary folder (the analysis writes metrics.json, table.txt, plots and the
ACMI into the folder it reads) and times, `--repeat` times, the stages of `analyse_run`: reading
the recordings (`load_record`: truth.npz and each vehicle's NBR rows from its simulator tlog),
the tracking error from the truth, Table III, the plots and the ACMI export. Prints the median
wall time of each (s). To compare two commits, run this script with PYTHONPATH at each, one after
the other on the same machine, and compare the ratios.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    import tools.flight.fly as fly

    stages: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "run"
        shutil.copytree(a.run, folder)
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            rec = fly.load_record(folder)
            t1 = time.perf_counter()
            e = fly.tracking_error(rec)
            t2 = time.perf_counter()
            fly._metrics(rec, e)
            t3 = time.perf_counter()
            fly.write_plots(rec, e, rec.scenario.controller.kind, folder)
            t4 = time.perf_counter()
            fly.write_acmi(rec, folder)
            t5 = time.perf_counter()
            for name, dt in (("load_record", t1 - t0), ("tracking_error", t2 - t1),
                             ("table_iii", t3 - t2), ("plots", t4 - t3), ("acmi", t5 - t4),
                             ("total", t5 - t0)):
                stages.setdefault(name, []).append(dt)
    print(f"{fly.__file__}: {a.run}, median of {a.repeat}")
    for name, v in stages.items():
        print(f"  {name:15s} {statistics.median(v):7.2f} s")


if __name__ == "__main__":
    main()
