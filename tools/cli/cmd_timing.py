"""`formation timing`: run the firmware loop for real, in real time, against the simulator.

    formation timing [SCENARIO] [--vehicles N] [--reservoir R] [--seconds S] [--backend B]
                     [--floor] [--json [PATH]] [--out DIR | --run-dir DIR] [--no-progress]

The simulator (`formation sim --realtime`) and the firmwares of vehicles 2..N run as processes;
vehicle 1's firmware loop runs in this process, on the real monotonic clock and a real MAVLink
link to the simulator, driven by the same host loop as `formation firmware --realtime`, so its
perf counters can be read tick by tick. After S seconds of flight it prints:

- the PX4-style perf table per stage (events, avg, min, max, std, budget, overruns);
- a histogram of the tick compute time and its p50 / p99 / p99.9 / max;
- deadline misses (ticks that ended after the next tick's deadline), skipped ticks, budget
  overruns per stage;
- the jitter of each tick's start against its absolute deadline (how late the wake-up was);
- the Pixhawk fit estimate (MAC per tick, time on a 216 MHz Cortex-M7, RAM) of the reservoir;
- with `--floor`, what an empty loop (no work, on the scenario's tick) missed over the same
  window in its own process: the machine's floor, reported beside the vehicles' figures, not
  gated on.

`--json` writes the same figures (to stdout, or to PATH). Exit status 1 when any vehicle missed
a deadline — vehicle 1 in this process, or vehicles 2..N in theirs (from their reports) — or
when a vehicle's figures could not be read, so it can gate a change; 0 otherwise; 2 on bad input.
The last line names the vehicles that missed (on stderr with `--json` to stdout, which then
holds only the JSON).

It leaves a run folder `runs/<time>-timing/` (`--out DIR`: its parent; `--run-dir DIR`: exactly
this folder), made once the arguments and the scenario are checked: timing.json (the --json
figures), perf.txt (the printed report), status.json (`complete`, or `incomplete` with the reason
when a process failed or the run was interrupted), and what the measurement ran on: the flown
scenario.toml, the processes' reports (sim-summary.json, firmware-N.json) and logs/. `run
folder: PATH` is the last line on stdout (on stderr, before the verdict, with `--json` to
stdout). `--keep DIR` is the older name of `--run-dir DIR`: the folder it kept the logs in is now
the run folder, which holds the logs anyway.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from firmware_py.base.errors import UserError

HIST_EDGES_US = (0, 100, 200, 300, 500, 750, 1000, 1500, 2000, 3000, 5000, 10_000)
EMPTY_LOOP_FILE = "empty-loop.json"
EMPTY_LOOP_GRACE_S = 30.0  # the empty loop ends a little after the measured window


def add_parser(sub) -> None:
    p = sub.add_parser("timing",
                       help="time the 2 ms firmware loop in real time against the simulator",
                       description=__doc__.splitlines()[0])
    p.add_argument("scenario", nargs="?", default="jsbsim-b",
                   help="scenario name or TOML file (default: jsbsim-b)")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help="number of UAVs (default: the scenario's); N ≠ the scenario's builds a "
                        "formation of N on a complete graph")
    p.add_argument("--reservoir", type=int, default=None, metavar="R",
                   help="ESN reservoir size (default: the scenario's esn.reservoir)")
    p.add_argument("--seconds", type=float, default=10.0, metavar="S",
                   help="seconds of real-time flight to measure (default 10)")
    p.add_argument("--backend", choices=("jsbsim", "kinematic"), default=None,
                   help="simulator backend (default: the scenario's)")
    p.add_argument("--json", nargs="?", const="-", default=None, metavar="PATH",
                   help="write the figures as JSON (to stdout, or to PATH)")
    p.add_argument("--floor", action="store_true",
                   help="also run an empty loop on the scenario's tick (the firmware's "
                        "scheduler and clock, no work) in its own process over the same "
                        "window, and report what it missed: the machine's floor (it does not "
                        "change the exit status)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", default="runs", metavar="DIR",
                   help="where run folders are created (default: runs)")
    p.add_argument("--run-dir", default=None, metavar="DIR",
                   help="use exactly this folder instead of a new one under --out")
    p.add_argument("--keep", metavar="DIR", default=None,
                   help="the same as --run-dir DIR (the run folder keeps the processes' logs "
                        "and the scenario)")
    p.set_defaults(func=run)


def n_vehicle_scenario(sc, n: int):
    """`sc` with `n` vehicles: a V formation (20 m spacing) on a complete graph, no switches."""
    from firmware_py.scenario import scenario_from_dict
    from tools.flight.scenario_toml import document

    if n == sc.n_vehicles:
        return sc
    raw = document(sc)
    v0 = sc.vehicles[0]
    offsets = [[0.0, 0.0, 0.0]]
    for k in range(1, n):
        rank = (k + 1) // 2
        side = 1.0 if k % 2 else -1.0
        offsets.append([-20.0 * rank, side * 20.0 * rank, 0.0])
    raw["formation"].update(offsets_m=offsets, change_t_s=[], change_offsets_m=[])
    full = [[0.0 if i == j else 1.0 for j in range(n)] for i in range(n)]
    raw["graph"].update(topologies=[full], initial=0, switch_t_s=[], switch_to=[])
    raw["vehicle"] = [{"sysid": k + 1, "initial_error_m": [0.0, 0.0, 0.0], "psi_rad": v0.psi_rad,
                       "gamma_rad": v0.gamma_rad, "airspeed_m_s": v0.airspeed_m_s}
                      for k in range(n)]
    return scenario_from_dict(raw, sc.path)


class JitterClock:
    """The monotonic clock, recording how late each sleep to an absolute deadline woke up."""

    def __init__(self, n_max: int) -> None:
        from firmware_py.runtime.clock import MonotonicClock

        self._clock = MonotonicClock()
        self.late_ns = np.zeros(n_max, dtype=np.int64)
        self.n = 0

    def now_ns(self) -> int:
        return self._clock.now_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self._clock.sleep_until_ns(deadline_ns)
        late = self._clock.now_ns() - deadline_ns
        if self.n < len(self.late_ns):
            self.late_ns[self.n] = late
            self.n += 1


def measure(sc, seconds: float, *, backend: str | None, progress: bool, workdir: Path,
            floor: bool = False) -> dict:
    """Fly `sc` in real time (a simulator and N − 1 firmware processes) with the first vehicle's
    loop in this process, on a clock that records each tick's start lateness; its figures.
    `floor`: an empty loop on the same tick runs in its own process over the same window
    (EMPTY_LOOP_FILE)."""
    from firmware_py.runtime.app import Host
    from firmware_py.runtime.mav_port import MavPort
    from firmware_py.runtime.vehicle import VehicleLoop
    from mavlink_bridge import open_link
    from tools.flight.procs import Supervisor, signals_as_interrupt
    from tools.flight.scenario_toml import write_scenario_toml

    scen_path = write_scenario_toml(sc, workdir / "scenario.toml")
    n_ticks = int(seconds * 1e6) // sc.scenario.tick_us
    clock = JitterClock(n_ticks + 1000)
    sup = Supervisor(workdir / "logs", stop_deadline_s=3.0)
    first = sc.vehicles[0].sysid
    link = None
    bar = None
    empty = None
    try:
        with signals_as_interrupt():
            ports = _start_others(sup, sc, scen_path, workdir, backend)
            if floor:
                empty = _start_empty_loop(sup, seconds, sc.scenario.tick_us, workdir)
            link = open_link(f"udpout:127.0.0.1:{ports[str(first)]}", sysid=first, compid=1)
            loop = VehicleLoop(sc, first, clock, sim_port=MavPort(link, first, "sim"),
                               pacing="realtime", log=lambda text: None)
            host = Host([loop], clock, "realtime")
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=n_ticks, unit="tick", file=sys.stderr, dynamic_ncols=True,
                           leave=False, desc=f"timing {sc.n_vehicles} UAV, n={sc.esn.reservoir}")
            host.prepare()  # as `Host.run` does: kernels loaded, start-up heap frozen
            _wait_first_state(host, sup)
            _reset_measures(loop, clock)
            if empty is not None:
                os.kill(empty.pid, signal.SIGUSR1)  # its window starts with the measured one
            done = 0
            while done < n_ticks:
                step = min(250, n_ticks - done)
                host.stop = False
                host.run_ticks(step)
                done += step
                if bar is not None:
                    bar.update(step)
                sup.check()
            if empty is not None:
                _finish_empty_loop(sup, empty)
    finally:
        if bar is not None:
            bar.close()
        sup.stop_all()
        if link is not None:
            link.close()
    return _figures(sc, seconds, backend, loop, clock, workdir, floor)


def _start_empty_loop(sup, seconds: float, tick_us: int, workdir: Path):
    """The empty loop on the scenario's tick, started and waiting for its SIGUSR1
    (tools/flight/empty_loop.py)."""
    from tools.flight.procs import Ready

    # a file left by an earlier run into the same --run-dir must not stand in for this one's
    (workdir / EMPTY_LOOP_FILE).unlink(missing_ok=True)
    child = sup.start("empty-loop", [sys.executable, "-m", "tools.flight.empty_loop",
                                     str(seconds), str(workdir / EMPTY_LOOP_FILE),
                                     str(tick_us), "--on-signal"],
                      ready=Ready(first_line=True, timeout_s=60))
    sup.wait_ready(child)
    return child


def _finish_empty_loop(sup, child) -> None:
    """Give the empty loop the moment it needs to end its window; one that does not is stopped
    with the others, and its figures are then reported missing (no traceback, no wait)."""
    try:
        sup.wait_for(child, timeout_s=EMPTY_LOOP_GRACE_S)
    except TimeoutError:
        pass


def _read_empty_loop(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _start_others(sup, sc, scen_path: Path, workdir: Path, backend: str | None) -> dict:
    """The real-time simulator and a firmware process for every vehicle but the first; the
    simulator's ports by system id."""
    from tools.flight.fly import firmware_argv
    from tools.flight.procs import Ready

    ports_file = workdir / "ports.json"
    argv = [sys.executable, "-m", "tools", "sim", "--scenario", str(scen_path),
            "--realtime", "--base-port", "0", "--ports-file", str(ports_file),
            "--connect-timeout-s", "60", "--summary", str(workdir / "sim-summary.json")]
    if backend:
        argv += ["--backend", backend]
    sim = sup.start("sim", argv, ready=Ready(path=ports_file, timeout_s=60))
    ports = sup.wait_ready(sim)["vehicles"]
    for v in sc.vehicles[1:]:
        sup.start(f"firmware-{v.sysid}",
                  firmware_argv([v.sysid], scen_path,
                                ["--sim", f"udpout:127.0.0.1:{ports[str(v.sysid)]}"], "realtime",
                                workdir / f"firmware-{v.sysid}.json", "-q"))
    return ports


def _wait_first_state(host, sup, timeout_s: float = 60.0) -> None:
    """Tick (heartbeats out) until the simulator sends states: that wait is not measured.
    The schedule is started first, so that these ticks end on real deadlines (unstarted, the
    first one ended "late" by the clock's whole reading, ~46 000 s, until the reset cleared it)."""
    from tools.flight.procs import ChildFailed

    host.start_realtime()
    (loop,) = host.loops
    t_wait = time.monotonic() + timeout_s
    while not loop.failsafe.have_state:
        loop.tick(None)
        loop.scheduler.end_tick(sleep=True)
        sup.check()
        if time.monotonic() > t_wait:
            raise ChildFailed(f"the simulator sent no state within {timeout_s:g} s")


def _reset_measures(loop, clock) -> None:
    """Every counter the figures read starts from zero here, and the deadlines from now."""
    for c in [*loop.perf.values(), loop.perf_tick, loop.perf_gc]:
        c.reset()
    loop.ticks = 0
    loop.count.compute_misses = 0
    sched = loop.scheduler
    sched.start()
    sched.misses = sched.skipped = sched.shifts = 0
    loop.count.held_ticks = loop.count.superseded_states = 0
    clock.n = 0


def _figures(sc, seconds: float, backend: str | None, loop, clock, workdir: Path,
             floor: bool = False) -> dict:
    from firmware_py.runtime.app import perf_dict
    from firmware_py.runtime.vehicle import STAGES
    from tools.analysis.pixhawk_fit import fit_lines, tick_cost
    from tools.flight.empty_loop import percentile

    pt = loop.perf_tick
    samples_us = pt.samples_ns() / 1e3
    late_us = clock.late_ns[:clock.n] / 1e3
    counts, _ = np.histogram(samples_us, bins=list(HIST_EDGES_US) + [np.inf])
    stages = perf_dict(loop)["stages"]
    others = {}
    for v in sc.vehicles[1:]:
        try:
            doc = json.loads((workdir / f"firmware-{v.sysid}.json").read_text())
            d = doc[str(v.sysid)]
            others[str(v.sysid)] = {k: d.get(k) for k in ("ticks", "misses", "deadline_misses",
                                                         "tick_p50_us", "tick_p99_us",
                                                         "tick_p999_us", "tick_max_us",
                                                         "held_ticks", "superseded_states",
                                                         "schedule_shifts")}
        except (OSError, ValueError, KeyError):
            others[str(v.sysid)] = None
    simulator = _simulator_lateness(workdir / "sim-summary.json")
    cost = tick_cost(sc.esn, int(sc.esn.reservoir))
    return {
        "scenario": sc.scenario.name, "backend": backend or sc.scenario.backend,
        "vehicles": sc.n_vehicles, "reservoir": int(sc.esn.reservoir),
        "seconds": seconds, "tick_us": sc.scenario.tick_us, "ticks": loop.ticks,
        "measured_vehicle": sc.vehicles[0].sysid,
        "stages": {name: stages[name] for name in (*STAGES, "tick", "gc")},
        "tick_compute_us": {"p50": percentile(samples_us, 50), "p99": percentile(samples_us, 99),
                            "p99.9": percentile(samples_us, 99.9),
                            "max": float(samples_us.max()) if samples_us.size else 0.0,
                            "mean": float(samples_us.mean()) if samples_us.size else 0.0},
        "histogram_us": {"edges": list(HIST_EDGES_US) + ["inf"], "counts": counts.tolist()},
        "deadline_misses": int(loop.scheduler.misses),
        "skipped_ticks": int(loop.scheduler.skipped),
        "compute_over_tick": int(loop.count.compute_misses),
        # the schedule's phase against the simulator's states (runtime/phase.py)
        "held_ticks": int(loop.count.held_ticks),
        "superseded_states": int(loop.count.superseded_states),
        "schedule_shifts": int(loop.scheduler.shifts),
        "budget_overruns": {name: stages[name]["overruns"] for name in STAGES},
        "start_jitter_us": {"p50": percentile(late_us, 50), "p99": percentile(late_us, 99),
                            "p99.9": percentile(late_us, 99.9),
                            "max": float(late_us.max()) if late_us.size else 0.0,
                            "samples": int(late_us.size)},
        "pixhawk_fit": {"estimate": cost, "lines": fit_lines(sc)},
        "other_vehicles": others,
        "simulator": simulator,
        "floor": floor,
        "empty_loop": _read_empty_loop(workdir / EMPTY_LOOP_FILE) if floor else None,
    }


def _simulator_lateness(path: Path) -> dict | None:
    """How late the real-time simulator woke for its ticks (its summary; None when unread). Its
    states are the loops' input: a late simulator is held ticks and jittered states in every
    vehicle's figures (docs/firmware.md)."""
    try:
        rt = json.loads(path.read_text())["counters"]["realtime"]
        return {k: rt[k] for k in ("ticks", "late_ticks", "late_threshold_us", "worst_late_us",
                                   "mean_late_us")}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def format_report(fig: dict) -> str:
    # The verdict first (what a user looks for), and again last (where a script reads it).
    lines = [verdict_line(fig),
             f"formation timing: {fig['scenario']} ({fig['backend']}), {fig['vehicles']} UAV, "
             f"reservoir {fig['reservoir']}, {fig['ticks']} ticks of {fig['tick_us']} µs "
             f"(vehicle {fig['measured_vehicle']} measured in process)", ""]
    lines.append(f"{'stage':<6} {'events':>8} {'avg us':>9} {'min us':>9} {'max us':>9} "
                 f"{'std us':>9} {'budget':>7} {'overruns':>9}")
    for name, s in fig["stages"].items():
        lines.append(f"{name:<6} {s['events']:>8} {s['avg_us']:>9.1f} {s['min_us']:>9.1f} "
                     f"{s['max_us']:>9.1f} {s['std_us']:>9.1f} {s['budget_us']:>7} "
                     f"{s['overruns']:>9}")
    lines.append("")
    lines.append("tick compute time histogram")
    edges = fig["histogram_us"]["edges"]
    counts = fig["histogram_us"]["counts"]
    total = max(1, sum(counts))
    for k, c in enumerate(counts):
        hi = edges[k + 1]
        label = f"{edges[k]:>6}–{hi:<6}" if hi != "inf" else f"{edges[k]:>6}+      "
        lines.append(f"  {label} us {c:>7}  {'#' * int(round(50 * c / total))}")
    t = fig["tick_compute_us"]
    lines.append(f"tick compute: p50 {t['p50']:.1f}  p99 {t['p99']:.1f}  p99.9 {t['p99.9']:.1f}"
                 f"  max {t['max']:.1f} us")
    j = fig["start_jitter_us"]
    lines.append(f"tick start vs deadline: p50 {j['p50']:.1f}  p99 {j['p99']:.1f}  "
                 f"p99.9 {j['p99.9']:.1f}  max {j['max']:.1f} us late ({j['samples']} wake-ups)")
    lines.append(f"deadline misses {fig['deadline_misses']} (skipped ticks "
                 f"{fig['skipped_ticks']}); budget overruns "
                 + ", ".join(f"{k} {v}" for k, v in fig["budget_overruns"].items()))
    lines.append(f"states: held ticks {fig['held_ticks']}, superseded {fig['superseded_states']}, "
                 f"schedule shifts {fig['schedule_shifts']} (the phase against the simulator's)")
    for sysid, o in fig["other_vehicles"].items():
        if o:
            lines.append(f"vehicle {sysid} (own process): deadline misses "
                         f"{_vehicle_misses(o)} (misses in all {o['misses']}), tick p99 "
                         f"{o['tick_p99_us']:.1f} max {o['tick_max_us']:.1f} us")
        else:
            lines.append(f"vehicle {sysid} (own process): no report (its figures are unknown)")
    sim = fig.get("simulator")
    if sim:
        share = 100.0 * sim["late_ticks"] / max(1, sim["ticks"])
        lines.append(f"simulator: {sim['late_ticks']} of {sim['ticks']} ticks woke more than "
                     f"{sim['late_threshold_us']:g} us late ({share:.2f} %), worst "
                     f"{sim['worst_late_us']:.0f} us (its states are every vehicle's input)")
    else:
        lines.append("simulator: no summary (how late its states were is unknown)")
    e = fig.get("empty_loop")
    if e is not None:
        lines.append(f"empty {e['tick_us'] / 1000:g} ms loop beside (--floor, no work): "
                     f"deadline misses {e['deadline_misses']} of {e['ticks']} ticks, wake-up p99.9 "
                     f"{e['late_us']['p99.9']:.0f} max {e['late_us']['max']:.0f} us late "
                     f"(the machine's floor in this run)")
    elif fig.get("floor"):
        lines.append(f"empty {fig['tick_us'] / 1000:g} ms loop beside (--floor): no figures "
                     "(it did not finish)")
    lines.append("")
    lines.extend(fig["pixhawk_fit"]["lines"])
    lines.append(verdict_line(fig))
    return "\n".join(lines)


def _vehicle_misses(o: dict | None) -> int | None:
    """A firmware process's deadline misses from its report: the scheduler's count, the same
    figure as the measured vehicle's (`misses` adds ticks whose compute exceeded the tick)."""
    if not o:
        return None
    n = o.get("deadline_misses")
    if n is None:
        n = o.get("misses")  # a report without the split: its total is the upper bound
    return n if isinstance(n, int) else None


def deadline_gate(fig: dict) -> tuple[list[int], list[int]]:
    """(vehicles that missed a deadline, vehicles whose figures are missing), each sorted.

    Vehicle 1 is measured in this process (`deadline_misses`); vehicles 2..N in their own, whose
    reports are in `other_vehicles` (None when a report could not be read)."""
    missed, unknown = [], []
    if fig["deadline_misses"] > 0:
        missed.append(int(fig["measured_vehicle"]))
    for sysid, o in fig["other_vehicles"].items():
        n = _vehicle_misses(o)
        if n is None:
            unknown.append(int(sysid))
        elif n > 0:
            missed.append(int(sysid))
    return sorted(missed), sorted(unknown)


def exit_status(fig: dict) -> int:
    """1 when any vehicle missed a deadline or its figures are missing (the gate cannot vouch
    for a vehicle it did not hear from), else 0."""
    missed, unknown = deadline_gate(fig)
    return 1 if missed or unknown else 0


def verdict_line(fig: dict) -> str:
    missed, unknown = deadline_gate(fig)
    n = 1 + len(fig["other_vehicles"])

    def names(ids: list[int]) -> str:
        return ("vehicle " if len(ids) == 1 else "vehicles ") + ", ".join(map(str, ids))

    if not missed and not unknown:
        return f"formation timing: no deadline missed by any of the {n} vehicles (exit 0)"
    parts = []
    if missed:
        counts = {int(fig["measured_vehicle"]): fig["deadline_misses"],
                  **{int(k): _vehicle_misses(o) for k, o in fig["other_vehicles"].items()}}
        parts.append("deadline missed by "
                     + ", ".join(f"vehicle {s} ({counts[s]} misses)" for s in missed))
    if unknown:
        parts.append(f"no figures from {names(unknown)} (report not read)")
    return "formation timing: " + "; ".join(parts) + " (exit 1)"


def run(args) -> int:
    from firmware_py.base.output_files import check_folder
    from firmware_py.scenario import load_scenario
    from tools.flight.runfolder import RunFolder, RunStatus

    if not (args.seconds > 0 and args.seconds <= 3600):
        raise UserError(f"--seconds {args.seconds}: expected a number of seconds in (0, 3600]")
    if args.vehicles is not None and not 1 <= args.vehicles <= 64:
        raise UserError(f"--vehicles {args.vehicles}: expected 1..64")
    if args.keep is not None and args.run_dir is not None:
        raise UserError("--keep DIR is another name for --run-dir DIR: give one of them")
    if args.json not in (None, "-"):  # refused now, not after the whole measurement
        check_folder(Path(args.json).parent, f"--json {args.json}")
    ov = {}
    if args.reservoir is not None:
        ov["esn.reservoir"] = args.reservoir
    if args.backend is not None:
        ov["scenario.backend"] = args.backend
    sc = load_scenario(args.scenario, ov)
    sc = n_vehicle_scenario(sc, args.vehicles or sc.n_vehicles)
    # The simulator must outlast the measurement (start-up and the wait for states included).
    from tools.flight.scenario_toml import rebuild

    sc = rebuild(sc, {"scenario.duration_s": args.seconds + 120.0})
    # The run folder is the measurement's working folder: the scenario the processes flew, their
    # reports and logs stay next to the figures (what `--keep` used to be for).
    folder = RunFolder.open(args.run_dir if args.run_dir is not None else args.keep, "timing",
                            args.out)
    with RunStatus(folder, command="timing", scenario=sc.scenario.name,
                   backend=args.backend or sc.scenario.backend, vehicles=sc.n_vehicles,
                   reservoir=int(sc.esn.reservoir), seconds=args.seconds) as st:
        fig = measure(sc, args.seconds, backend=args.backend, progress=not args.no_progress,
                      workdir=folder.path, floor=args.floor)
        missed, unknown = deadline_gate(fig)
        fig["deadline_missed_by"], fig["no_figures_from"] = missed, unknown
        text = json.dumps(fig, indent=1)
        report = format_report(fig)
        folder.write_text("timing.json", text + "\n")
        folder.write_text("perf.txt", report + "\n")
        # Complete: the measurement ran its S seconds. A missed deadline is its result (the
        # exit status), not a reason the folder lacks anything.
        st.finish("complete", None, verdict=verdict_line(fig), exit_status=exit_status(fig))
    if args.json == "-":
        print(text)
        print(f"run folder: {folder}", file=sys.stderr)  # stdout holds only the JSON
        print(verdict_line(fig), file=sys.stderr)
    else:
        print(report)
        if args.json:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
        print(f"run folder: {folder}")
    return exit_status(fig)
