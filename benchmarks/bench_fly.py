"""`formation fly` through the full stack at N vehicles: its real-time factor (issue 11's
targets: ≥ 10× at N = 3, ≥ 3× at N = 10).

    python3 benchmarks/bench_fly.py [--vehicles 3,10] [--seconds 30] [--controller proposed]

For each N: the default scenario (jsbsim-b) with N vehicles — for N other than its own 3, the V
formation on a complete graph that `formation timing --vehicles N` uses
(`tools.cli.cmd_timing.n_vehicle_scenario`) — shortened to `--seconds`, flown lockstep by
`tools.flight.fly.fly_scenario` (the simulator and N firmware processes over loopback sockets,
as `formation fly` does). Prints, per N, the simulator's real-time factor (simulated s over the
wall s from its start to its last state; status.json `real_time_factor`), the wall time of the
whole command (start-up and analysis included) and its status. Asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from firmware_py.scenario import load_scenario, scenario_from_dict  # noqa: E402
from tools.cli.cmd_timing import n_vehicle_scenario  # noqa: E402
from tools.flight.fly import fly_scenario  # noqa: E402
from tools.flight.scenario_toml import document, write_scenario_toml  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", default="3,10")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--controller", default="proposed")
    a = ap.parse_args()
    print(f"{platform.node()}: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} at start")
    base = load_scenario("jsbsim-b")
    for n in (int(x) for x in a.vehicles.split(",")):
        sc = n_vehicle_scenario(base, n)
        raw = document(sc)
        raw["scenario"].update(duration_s=a.seconds, transient_s=min(a.seconds / 2, 30.0))
        sc = scenario_from_dict(raw, sc.path)
        with tempfile.TemporaryDirectory() as tmp:
            path = write_scenario_toml(sc, Path(tmp) / f"jsbsim-b-n{n}.toml")
            t0 = time.monotonic()
            res = fly_scenario(str(path), a.controller, Path(tmp) / "run", lockstep=True,
                               progress=False)
            wall = time.monotonic() - t0
            status = json.loads((Path(tmp) / "run" / "status.json").read_text())
        print(f"N = {n:2d}: real-time factor {status.get('real_time_factor')}× over "
              f"{a.seconds:g} s flown; the command {wall:.1f} s wall; {res.status}"
              f"{'' if res.reason is None else ' (' + res.reason + ')'}; load "
              f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
