"""`formation fly` through the full stack at N vehicles: its real-time factor (issue 11's
targets: ≥ 10× at N = 3, ≥ 3× at N = 10).

    python3 benchmarks/bench_fly.py [--vehicles 3,10] [--seconds 30] [--controller proposed]
    python3 benchmarks/bench_fly.py --ab OLD_TREE [--rounds N] [--vehicles 3] [--seconds 30]
    python3 benchmarks/bench_fly.py --firmware-processes n,2 [--rounds N] [--vehicles 10]

For each N: the default scenario (jsbsim-b) with N vehicles — for N other than its own 3, the V
formation on a complete graph that `formation timing --vehicles N` uses
(`tools.cli.cmd_timing.n_vehicle_scenario`) — shortened to `--seconds`, flown lockstep by
`tools.flight.fly.fly_scenario` (the simulator and N firmware processes over loopback sockets,
as `formation fly` does), in a fresh process. Prints, per flight, the simulator's real-time
factor (simulated s over the wall s from its start to its last state; status.json
`real_time_factor`), the simulator's CPU, the CPU per vehicle and tick of each side (status.json
`cpu_us_per_vehicle_tick`), the wall time of the whole command (start-up and
analysis included) and its status.

With `--ab OLD_TREE` (a checkout of an older commit, e.g. `git archive HEAD~1 | tar -x -C
/tmp/old`) the flights alternate between that tree's code and this one's (old, new, old, …, old:
`--rounds` new flights), and each new flight's ratios against the mean of the old flights beside
it are printed: on a shared machine only same-run ratios compare. With `--firmware-processes
n,K,…` the flights of this tree alternate between those layouts (n: one firmware process per
vehicle, `formation fly`'s default; K: `--firmware-processes K`), `--rounds` times, with each
flight's real-time factor over the round's first layout's. Asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

from ab_rounds import alternate, run_in_tree  # benchmarks/ab_rounds.py, beside this script

ROOT = Path(__file__).resolve().parents[1]

# One flight in a fresh process whose PYTHONPATH is the tree measured; prints one JSON line.
# Written against the API both trees have (fly_scenario, n_vehicle_scenario, document).
_ONE = r"""
import json, sys, tempfile, time
from pathlib import Path
from firmware_py.scenario import load_scenario, scenario_from_dict
from tools.cli.cmd_timing import n_vehicle_scenario
from tools.flight.fly import fly_scenario
from tools.flight.scenario_toml import document, write_scenario_toml
n, seconds, controller = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
layout = {} if sys.argv[4] == "n" else {"firmware_processes": int(sys.argv[4])}
sc = n_vehicle_scenario(load_scenario("jsbsim-b"), n)
raw = document(sc)
raw["scenario"].update(duration_s=seconds, transient_s=min(seconds / 2, 30.0))
sc = scenario_from_dict(raw, sc.path)
with tempfile.TemporaryDirectory() as tmp:
    path = write_scenario_toml(sc, Path(tmp) / f"jsbsim-b-n{n}.toml")
    t0 = time.monotonic()
    res = fly_scenario(str(path), controller, Path(tmp) / "run", lockstep=True, progress=False,
                       **layout)
    wall = time.monotonic() - t0
    status = json.loads((Path(tmp) / "run" / "status.json").read_text())
    sim = json.loads((Path(tmp) / "run" / "sim-summary.json").read_text())
print(json.dumps({"rtf": status.get("real_time_factor"), "sim_wall_s": sim["wall_s"],
                  "sim_cpu_s": sim["cpu_s"], "command_wall_s": wall, "status": res.status,
                  "reason": res.reason, "cpu_us": status.get("cpu_us_per_vehicle_tick")}))
"""


def measure(tree: Path, n: int, seconds: float, controller: str, layout: str = "n") -> dict:
    r = run_in_tree(tree, _ONE, n, seconds, controller, layout)
    r["load"] = os.getloadavg()[0]
    return r


def line(tag: str, n: int, seconds: float, r: dict) -> str:
    cpu = r.get("cpu_us") or {}  # an older tree's status.json has no CPU per vehicle-tick
    per_tick = (f"CPU per vehicle-tick simulator {cpu.get('simulator')} / firmware "
                f"{cpu.get('firmware')} µs; " if cpu else "")
    return (f"{tag:>4} N = {n:2d}: real-time factor {r['rtf']}× over {seconds:g} s flown "
            f"(simulator {r['sim_wall_s']:.1f} s wall, {r['sim_cpu_s']:.1f} s CPU); {per_tick}"
            "the command "
            f"{r['command_wall_s']:.1f} s wall; {r['status']}"
            f"{'' if r['reason'] is None else ' (' + r['reason'] + ')'}; load {r['load']:.2f}")


def ab(old: Path, n: int, seconds: float, controller: str, rounds: int) -> None:
    rounds_run = alternate(lambda: measure(old, n, seconds, controller),
                           lambda: measure(ROOT, n, seconds, controller), rounds,
                           lambda tag, r: print(line(tag, n, seconds, r), flush=True))
    for k, (new, before, after) in enumerate(rounds_run, 1):
        rtf_old = (before["rtf"] + after["rtf"]) / 2
        cpu_old = (before["sim_cpu_s"] + after["sim_cpu_s"]) / 2
        wall_old = (before["command_wall_s"] + after["command_wall_s"]) / 2
        print(f"round {k}: real-time factor new/old {new['rtf'] / rtf_old:.2f}x; "
              f"simulator CPU old/new {cpu_old / new['sim_cpu_s']:.2f}x; command wall old/new "
              f"{wall_old / new['command_wall_s']:.2f}x")


def layouts(n: int, seconds: float, controller: str, which: list[str], rounds: int) -> None:
    for k in range(1, rounds + 1):
        first = None
        for lay in which:
            r = measure(ROOT, n, seconds, controller, lay)
            first = first or r
            print(line(f"{lay:>2}p", n, seconds, r)
                  + f"; round {k}: {r['rtf'] / first['rtf']:.2f}x of layout {which[0]}",
                  flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="3,10")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--controller", default="proposed")
    ap.add_argument("--ab", type=Path, default=None, metavar="OLD_TREE")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--firmware-processes", default=None, metavar="n,K,…",
                    help="alternate these layouts (n: one process per vehicle)")
    a = ap.parse_args()
    print(f"{platform.node()}: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} at start")
    for n in (int(x) for x in a.vehicles.split(",")):
        if a.firmware_processes is not None:
            layouts(n, a.seconds, a.controller, a.firmware_processes.split(","), a.rounds)
        elif a.ab is not None:
            ab(a.ab.resolve(), n, a.seconds, a.controller, a.rounds)
        else:
            print(line("", n, a.seconds, measure(ROOT, n, a.seconds, a.controller)))


if __name__ == "__main__":
    main()
