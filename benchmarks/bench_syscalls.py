"""Where a lockstep flight's socket calls go: each process's epoll waits, datagram reads (with
data, and the read that finds the socket empty) and sends, per tick, in CPU and in wall time;
and pieces of a firmware's tick in the flight against the same pieces hot.

    python3 benchmarks/bench_syscalls.py [--seconds 30] [--vehicles 3] [--controller proposed]

Flies `formation fly` (jsbsim-b, lockstep, shortened to `--seconds`; for N other than its own 3
the V formation on a complete graph of `formation timing --vehicles N`, as bench_fly.py) in a
fresh process with `benchmarks/syscall_hook` on its PYTHONPATH: Python imports that directory's
`sitecustomize` in every process of the flight, and it wraps the transport's socket and epoll
objects (the hook's docstring). CPU is the calling thread's own (thread_time_ns), so a call's
wall minus its CPU is time the process was not running inside it (descheduled, or waiting).
The hook times one call in eight, at random (a CPU-clock read is a system call here, ~1 µs;
timing every call slowed the flight by ~15 %), and counts every call.

In each firmware it also times pieces of the tick in wall time (the law stage's Python
`_run_law`, `NeighbourGraph.fill`, the compiled law's `FormationController.update`, the answer's
send `Link.send_answer`): medians, which the few calls a process is descheduled in do not move.
The same hook then times the same pieces hot, in `formation replay` of firmware 1's log (the
tick re-executed back to back, no sockets; its answer goes to the replay's own link, so no send
is timed there).
Prints one table per process, and the flight's real-time factor and CPU per vehicle-tick
(status.json). Asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HOOK = Path(__file__).resolve().parent / "syscall_hook"
TICK_US = 2000  # jsbsim-b's tick


def _role(argv: list[str]) -> str | None:
    if "replay" in argv:
        return "replay of firmware 1's log (hot: no sockets, back to back)"
    if "sim" in argv:
        return "simulator"
    if "firmware" in argv and "--sysid" in argv:
        return f"firmware {argv[argv.index('--sysid') + 1]}"
    return None  # the `formation fly` command itself: no socket of the flight's own


def _scenario(n: int, tmp: Path) -> str:
    """jsbsim-b, or for N ≠ 3 its N-vehicle V on a complete graph, as a TOML file (bench_fly.py's
    flights)."""
    if n == 3:
        return "jsbsim-b"
    from firmware_py.scenario import load_scenario
    from tools.cli.cmd_timing import n_vehicle_scenario
    from tools.flight.scenario_toml import write_scenario_toml

    return str(write_scenario_toml(n_vehicle_scenario(load_scenario("jsbsim-b"), n),
                                   tmp / f"jsbsim-b-n{n}.toml"))


def _run_step(what: str, cmd: list[str], env: dict, timeout_s: float) -> bool:
    """Run one command of the measurement; a failure or a time-out is one line on stderr."""
    try:
        done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout_s, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        print(f"bench_syscalls.py: {what} took longer than {timeout_s:g} s", file=sys.stderr)
        return False
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        print(f"bench_syscalls.py: {what} failed: {last}", file=sys.stderr)
        return False
    return True


def _print_link_counts(run: Path, sysid: str, ticks: int) -> None:
    """The firmware's own counts beside the hook's: its answers (one a tick) and every
    datagram its links sent. The rest of them are telemetry that the GCS stage sends on the
    firmware's wall clock, so there are more of them a tick the slower the flight runs."""
    for path in sorted(run.glob("firmware-*.json")):
        report = json.loads(path.read_text()).get(sysid)
        if report is None:
            continue
        links = report.get("links", {})
        answers = links.get("sim", {}).get("out_by_type", {}).get("SERVO_OUTPUT_RAW", 0)
        datagrams = sum(ln.get("datagrams_out", 0) for ln in links.values())
        print(f"  {'answers':<11} {answers / ticks:5.2f}/tick  (its report)")
        print(f"  {'datagrams':<11} {datagrams / ticks:5.2f}/tick  sent by its links (its report)")
        return


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--controller", default="proposed", choices=("proposed", "backstepping", "dob"))
    args = ap.parse_args()
    if not 1.0 <= args.seconds <= 600.0:
        print(f"bench_syscalls.py: --seconds must be 1..600, got {args.seconds:g}",
              file=sys.stderr)
        return 2
    if not 2 <= args.vehicles <= 30:
        print(f"bench_syscalls.py: --vehicles must be 2..30, got {args.vehicles}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "calls"
        out.mkdir()
        env = dict(os.environ, BENCH_SYSCALLS_OUT=str(out),
                   PYTHONPATH=os.pathsep.join([str(HOOK), str(ROOT),
                                               os.environ.get("PYTHONPATH", "")]))
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "tools", "fly", _scenario(args.vehicles, Path(tmp)),
               "--duration", f"{args.seconds:g}",
               "--controller", args.controller, "--run-dir", str(run), "--no-progress"]
        print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f}, "
              f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC, {platform.python_version()}")
        # a generous wall-time limit (the flight at N = 10 runs at ~0.5–0.8× real time here)
        limit_s = 120.0 + 10.0 * args.seconds * max(1.0, args.vehicles / 3)
        if not _run_step("the flight", cmd + ["--timeout", f"{limit_s:g}"], env, limit_s + 60):
            return 1
        # the same tick hot: the replay re-executes firmware 1's log back to back, no sockets
        if not _run_step("the replay", [sys.executable, "-m", "tools", "replay",
                                        str(run / "firmware1_sim.tlog"),
                                        "--out", str(Path(tmp) / "rep"), "--no-progress"],
                         env, limit_s):
            return 1
        status = json.loads((run / "status.json").read_text())
        ticks = round(args.seconds * 1e6 / TICK_US)
        print(f"flight: {args.seconds:g} s, {ticks} ticks, real-time factor "
              f"{status['real_time_factor']:.2f}×, CPU per vehicle-tick "
              f"{status['cpu_us_per_vehicle_tick']}")
        print("per tick: calls, then µs of CPU and of wall per call and per tick")
        for f in sorted(out.glob("calls-*.json")):
            d = json.loads(f.read_text())
            role = _role(d["argv"])
            if role is None:
                continue
            print(f"{role}:")
            cpu_sum = 0.0
            sums = d["sums"]
            for call in sorted(sums):
                n, timed, wall_ns, cpu_ns = sums[call]
                if not timed:
                    print(f"  {call:<11} {n / ticks:5.2f}/tick  (none of them sampled)")
                    continue
                cpu_call, wall_call = cpu_ns / timed / 1e3, wall_ns / timed / 1e3
                cpu_sum += cpu_call * n / ticks
                print(f"  {call:<11} {n / ticks:5.2f}/tick  CPU {cpu_call:6.1f} µs a call, "
                      f"{cpu_call * n / ticks:6.1f} a tick   wall {wall_call:6.1f} a call, "
                      f"{wall_call * n / ticks:6.1f} a tick   ({timed} timed)")
            print(f"  {'all':<11} CPU {cpu_sum:6.1f} µs a tick in these calls")
            if role.startswith("firmware "):
                _print_link_counts(run, role.split()[1], ticks)
            pieces = d.get("pieces", {})
            if pieces:
                print("  the tick's pieces, wall µs a call (sampled): median, p90")
            for piece, ns in sorted(pieces.items()):
                ns = sorted(ns)
                median_us, p90_us = ns[len(ns) // 2] / 1e3, ns[len(ns) * 9 // 10] / 1e3
                print(f"    {piece:<34} {median_us:6.1f} {p90_us:6.1f}   ({len(ns)} timed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
