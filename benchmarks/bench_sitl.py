"""Simulator figures (issue 4): raw JSBSim stepping, lockstep real-time factor, real-time lateness.

    python3 benchmarks/bench_sitl.py [--raw-s 20] [--lockstep-s 10] [--ns 3,10,30] [--rt-s 60]
                                     [--backend jsbsim] [--skip-raw] [--skip-lockstep] [--skip-rt]

1. Raw JSBSim stepping, N = 3 J3Cubs in one process, in simulated seconds per wall second: the
   bare `FGFDMExec.run()` loop, and `JSBSimBackend.step` (wind, command guard, truth read-out).
2. Lockstep: the whole simulator process (`formation sim --lockstep`) with N = 3, 10, 30 vehicles
   answered by `hil_tests.support.sim_responder` (all vehicles in ONE separate process, so the two
   processes use the two cores); real-time factor = simulated / wall time of the flight (after
   the heartbeats), its ratio to the raw figure, and the wall time per vehicle per tick.
3. Real time: `formation sim --realtime` with N = 3 for --rt-s seconds: share of ticks that start
   more than 100 µs after their absolute deadline, and the worst lateness.

Prints figures; asserts nothing (speed depends on the machine and its load).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from firmware_py.scenario import SCENARIO_DIR, load_scenario  # noqa: E402


def fleet_doc(n: int, base: str = "jsbsim-b") -> dict:
    """The base scenario with n vehicles: a column of slots 30 m apart, complete graph."""
    doc = tomllib.loads((SCENARIO_DIR / f"{base}.toml").read_text())
    proto = doc["vehicle"][0]
    doc["vehicle"] = []
    offsets = []
    for i in range(n):
        v = copy.deepcopy(proto)
        v["sysid"] = i + 1
        v["initial_error_m"] = [0.0, 0.0, 0.0]
        doc["vehicle"].append(v)
        offsets.append([30.0 * ((i + 1) // 2) * (1 if i % 2 else -1), -30.0 * ((i + 1) // 2), 0.0])
    doc["formation"]["offsets_m"] = offsets
    doc["formation"]["change_t_s"] = []
    doc["formation"]["change_offsets_m"] = []
    full = [[0 if i == j else 1 for j in range(n)] for i in range(n)]
    doc["graph"]["topologies"] = [full]
    doc["graph"]["switch_t_s"] = []
    doc["graph"]["switch_to"] = []
    doc["graph"]["initial"] = 0
    return doc


def write_toml(doc: dict, path: Path) -> None:
    """A tiny TOML writer for the scenario documents (tables, arrays of tables, scalars, lists)."""
    def val(x):
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, str):
            return json.dumps(x)
        if isinstance(x, list):
            return "[" + ", ".join(val(e) for e in x) + "]"
        return repr(x)

    lines = []
    for name, sec in doc.items():
        if name == "vehicle":
            continue
        lines.append(f"[{name}]")
        subs = []
        for k, v in sec.items():
            if isinstance(v, dict):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {val(v)}")
        for k, v in subs:
            lines.append(f"[{name}.{k}]")
            lines += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
    for v in doc["vehicle"]:
        lines.append("[[vehicle]]")
        lines += [f"{k} = {val(x)}" for k, x in v.items()]
    path.write_text("\n".join(lines) + "\n")


def bench_raw(seconds: float) -> dict:
    from firmware_py.base.structs import ActuatorCommand
    from sitl.jsbsim_backend import JSBSimBackend

    sc = load_scenario("jsbsim-b")
    b = JSBSimBackend(sc)
    b.reset()
    ticks = int(seconds * 1e6) // b.tick_us
    # Wall and CPU time: on a loaded shared machine the CPU figure is the one that repeats.
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        for f in b.fdms:
            f.run()
    bare = seconds / (time.perf_counter() - t0)
    bare_cpu = seconds / (time.process_time() - c0)
    cmds = [ActuatorCommand(s) for s in b.sysids]
    for i, c in enumerate(cmds):
        c.aileron, c.elevator, c.throttle, c.rudder = (float(x) for x in b.trim_cmd[i])
    # reset loads the disturbance's compiled kernel from numba's cache (sitl/disturbance.py),
    # so the timed loop holds no first-call load (it once did: 8 sim-s per wall-s for a step that
    # costs ~64 µs of CPU per tick in steady state, 2026-12-17).
    b.reset()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(ticks):
        b.step(b.tick_us, cmds)
    full = seconds / (time.perf_counter() - t0)
    full_cpu = seconds / (time.process_time() - c0)
    return {"n": 3, "sim_s": seconds, "bare_run_rtf": bare, "backend_step_rtf": full,
            "bare_run_cpu_rtf": bare_cpu, "backend_step_cpu_rtf": full_cpu}


def run_flight(scenario_path: Path, n: int, seconds: float, pacing: str, backend: str,
               workdir: Path) -> dict:
    ports = workdir / f"ports-{n}-{pacing}.json"
    summary = workdir / f"summary-{n}-{pacing}.json"
    for p in (ports, summary):
        if p.exists():
            p.unlink()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sim = subprocess.Popen([sys.executable, "-m", "tools", "sim", "--scenario", str(scenario_path),
                            "--backend", backend, f"--{pacing}", "--base-port", "0",
                            "--ports-file", str(ports), "--duration-s", str(seconds),
                            "--connect-timeout-s", "60", "--summary", str(summary), "-q"],
                           cwd=REPO, env=env, stdin=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True)
    resp = subprocess.Popen([sys.executable, "-m", "hil_tests.support.sim_responder",
                             "--ports-file", str(ports), "--throttle", "0.58"], cwd=REPO, env=env,
                            stdin=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + seconds * 50 + 120
    rusage = {}
    try:
        # os.wait4 gives each child's own CPU time (the responder's cost, load-independent)
        while len(rusage) < 2 and time.monotonic() < t_end:
            for name, p in (("sim", sim), ("responder", resp)):
                if name not in rusage:
                    pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                    if pid:
                        p.returncode = os.waitstatus_to_exitcode(status)
                        rusage[name] = ru.ru_utime + ru.ru_stime
            time.sleep(0.05)
        err = sim.stderr.read()
    finally:
        for p in (sim, resp):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
    if sim.returncode != 0:
        raise SystemExit(f"sim failed ({sim.returncode}): {err.strip()}")
    out = json.loads(summary.read_text())
    out["responder_cpu_s"] = rusage.get("responder", float("nan"))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--raw-s", type=float, default=20.0)
    ap.add_argument("--lockstep-s", type=float, default=10.0, help="sim seconds at N = 3")
    ap.add_argument("--ns", default="3,10,30")
    ap.add_argument("--rt-s", type=float, default=60.0)
    ap.add_argument("--backend", default="jsbsim", choices=("jsbsim", "kinematic"))
    ap.add_argument("--skip-raw", action="store_true")
    ap.add_argument("--skip-lockstep", action="store_true")
    ap.add_argument("--skip-rt", action="store_true")
    args = ap.parse_args()
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
          f"python {platform.python_version()}")
    raw = None
    if not args.skip_raw:
        raw = bench_raw(args.raw_s)
        print(f"raw JSBSim, N = 3: bare FGFDMExec.run {raw['bare_run_rtf']:.1f} sim-s/wall-s "
              f"({raw['bare_run_cpu_rtf']:.1f} per CPU-s); JSBSimBackend.step "
              f"{raw['backend_step_rtf']:.1f} sim-s/wall-s ({raw['backend_step_cpu_rtf']:.1f} per "
              f"CPU-s); load {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as td:
        work = Path(td)
        if not args.skip_lockstep:
            per_vehicle = []
            for n in [int(x) for x in args.ns.split(",")]:
                path = work / f"fleet{n}.toml"
                write_toml(fleet_doc(n), path)
                secs = max(1.0, args.lockstep_s * 3 / n)
                s = run_flight(path, n, secs, "lockstep", args.backend, work)
                rtf = s["time_usec"] / 1e6 / s["wall_s"]
                us_tick = s["wall_s"] / s["ticks"] * 1e6
                per_vehicle.append(us_tick / n)
                ratio = f", {rtf / raw['backend_step_rtf'] * 100:.0f} % of raw" if raw else ""
                # With a core each and perfect overlap the flight could go at tick/max(cpu);
                # strictly serial (lockstep ping-pong) at tick/(sum of cpu).
                cpu_sim_t = s["cpu_s"] / s["ticks"]
                cpu_resp_t = s["responder_cpu_s"] / s["ticks"]
                tick_s = s["time_usec"] / 1e6 / s["ticks"]
                ratio += (f"; CPU-bound {tick_s / (cpu_sim_t + cpu_resp_t):.1f}x serial, "
                          f"{tick_s / max(cpu_sim_t, cpu_resp_t):.1f}x overlapped")
                cpu_tick = s["cpu_s"] / s["ticks"] * 1e6
                resp_tick = s["responder_cpu_s"] / s["ticks"] * 1e6
                print(f"lockstep N = {n:2d}: {rtf:6.2f}x real time ({s['ticks']} ticks in "
                      f"{s['wall_s']:.1f} s; {us_tick:.0f} µs/tick wall, {us_tick / n:.0f} µs per "
                      f"vehicle per tick{ratio}); CPU per tick: sim {cpu_tick:.0f} µs "
                      f"({cpu_tick / n:.0f}/vehicle), responder {resp_tick:.0f} µs "
                      f"(incl. its start-up); load {os.getloadavg()[0]:.2f}")
        if not args.skip_rt:
            path = work / "fleet3.toml"
            write_toml(fleet_doc(3), path)
            s = run_flight(path, 3, args.rt_s, "realtime", args.backend, work)
            rt = s["counters"]["realtime"]
            print(f"realtime N = 3, {args.rt_s:g} s: {rt['late_ticks']} of {rt['ticks']} ticks "
                  f"late by > {rt['late_threshold_us']:g} µs ({rt['late_share'] * 100:.2f} %), "
                  f"worst {rt['worst_late_us']:.0f} µs, mean {rt['mean_late_us']:.1f} µs; "
                  f"load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
