"""`formation fly` as a library: one SITL flight over real processes, and the analysis of its
folder.

`fly_scenario(...)` starts the simulator (`python -m tools sim …`) and one firmware process per UAV
(`python -m tools firmware …`) through `tools.flight.procs`, on ports chosen by the system (the
simulator writes them to a ports file), waits for the simulator to fly the scenario to its end,
stops every process it started (also on Ctrl-C, SIGTERM, the simulator's crash, or a firmware's
before the flight began; a firmware that dies during the flight takes only its vehicle out, which
the simulator flies on `sitl.on_timeout`) and fills the run folder:

    scenario.toml, scenario.json   what every process flew (overrides applied)
    status.json                    {"status": "running" | "complete" | "incomplete", "reason", …}
    sim-started.json               the simulator heard every firmware: the flight began
    sim-vehicle<ID>.tlog           the simulator's link to each firmware (both directions)
    firmware<ID>_sim.tlog          the same link seen by the firmware (what it received, in order)
    truth.npz                      ground truth every tick (sitl.sim.TruthRecorder layout)
    sim-summary.json               the simulator's counters; firmware-<ID>.json the firmwares'
    logs/                          each process's output
    metrics.json, table.txt        Table III per UAV and axis, deadline misses, link counters
    fig*.png                       trajectories, states, tracking errors
    flight.acmi                    Tacview ACMI 2.2: one object per UAV and the virtual leader

`analyse_run(folder)` (also `formation report`) re-makes metrics, table, plots and ACMI from the
recordings alone (truth + tlogs), so a flight interrupted half way still gets its figures for the
part that was flown. The tracking error is the paper's e_i = p_i − Δp_i(t) − p0(θ_i): p_i from
the ground truth, θ_i from the firmware's own neighbour messages (DEBUG_FLOAT_ARRAY "NBR", logged on
its simulator link), so it is the error of the vehicle as flown, not as the firmware believed.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_py.base.errors import UserError
from firmware_py.base.geo import LocalFrame
from firmware_py.base.structs import NeighbourState
from firmware_py.core.offsets import FormationOffsets
from firmware_py.core.paths import make_path
from firmware_py.core.warmup import warm_up
from firmware_py.runtime import neighbours as neighbour_table
from firmware_py.scenario import CONTROLLERS, Scenario, learning_law, load_scenario
from mavlink_bridge import codec, open_link, read_tlog, rx_kernel, tx_kernel
from mavlink_bridge.tlog import neighbour_rows
from tools.analysis import plots
from tools.analysis.acmi import COLORS, AcmiObject, export_tracks
from tools.analysis.metrics import TrackingMetrics, format_table
from tools.analysis.shape import format_shape, shape_summary
from tools.flight.closed_loop import ClosedLoopResult
from tools.flight.procs import (
    ChildFailed,
    Ready,
    Supervisor,
    _signals_deferred,
    exit_words,
    signals_as_interrupt,
)
from tools.flight.runfolder import STATUS_FILE, RunFolder, utc_now
from tools.flight.scenario_toml import rebuild, write_scenario_toml

SIM_COMPID = 51  # sitl.sim.SIM_COMPID: the simulator's component id on each vehicle link
TRUTH_FILE = "truth.npz"
PORTS_FILE = "ports.json"
STARTED_FILE = "sim-started.json"  # the simulator heard every firmware: the flight began
SCENARIO_FILE = "scenario.toml"
ACMI_FILE = "flight.acmi"


@dataclass
class FlyResult:
    run_dir: Path
    status: str  # "complete" | "incomplete"
    reason: str | None
    scenario_name: str
    controller: str
    metrics: dict | None = None  # Table III of the flight ({sysid: {axis: {...}}})
    summary: dict = field(default_factory=dict)  # deadline misses, counters, wall time
    real_time_factor: float | None = None  # simulated s / simulator wall s
    # CPU µs per vehicle and tick of each side ({"simulator": µs, "firmware": µs}; a side
    # without its reports is None): what the flight costs whatever the machine's load
    cpu_us_per_vehicle_tick: dict | None = None
    # the formation's shape error (tools/analysis/shape.py), beside Table III
    shape: dict | None = None
    # the last tick Table III covers (s): Table III sums over the ticks where every UAV's θ is
    # known, so after a firmware falls silent (killed, in failsafe) it ends there; and, when it
    # ends early, the line that says so (None: it covers the flight)
    table_until_s: float | None = None
    table_note: str | None = None
    # when it ends early: each UAV's Table III over the ticks its own error is known
    # (metrics.json `_own_ticks`; None when the fleet's table covers the flight)
    own_metrics: dict | None = None
    interrupted: bool = False
    timed_out: bool = False  # stopped at `timeout_s` (status "incomplete")
    # the firmwares that died while the flight went on without them (one line each)
    firmware_exits: list[str] = field(default_factory=list)
    learning_law: str | None = None  # the proposed controller's learning (None: other kinds)

    @property
    def ok(self) -> bool:
        return self.status == "complete"


# ----------------------------------------------------------------------------------------------
# scenario and folder
# ----------------------------------------------------------------------------------------------

def load_for_flight(scenario, controller: str | None, overrides: dict | None):
    """A checked Scenario from a name, a path or a Scenario, with the controller and overrides."""

    ov = dict(overrides or {})
    if controller is not None:
        if controller not in CONTROLLERS:
            raise UserError(f"--controller: expected one of {', '.join(CONTROLLERS)}, got "
                            f"{controller!r}")
        ov["controller.kind"] = controller
    if isinstance(scenario, Scenario):
        return rebuild(scenario, ov) if ov else scenario
    return load_scenario(str(scenario), ov)


def _write_status(folder: Path, doc: dict) -> None:
    RunFolder(folder).write_status(doc)  # atomic replace, one-line error if unwritable


def read_status(folder: Path | str) -> dict:
    try:
        return json.loads((Path(folder) / STATUS_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


# ----------------------------------------------------------------------------------------------
# the flight
# ----------------------------------------------------------------------------------------------

def _python() -> list[str]:
    return [sys.executable, "-m", "tools"]


def firmware_argv(sysids, scen_path: Path, sim_args: list[str], pacing: str, report: Path,
                  *extra: str) -> list[str]:
    """The `formation firmware` command line of the vehicles `sysids` (one process), as
    `formation fly` and `formation timing` start it: `sim_args` names the simulator's port(s),
    `pacing` is "lockstep" or "realtime", `extra` any further options."""
    return [*_python(), "firmware", "--sysid", ",".join(map(str, sysids)),
            "--scenario", str(scen_path), *sim_args, f"--{pacing}", *extra,
            "--report", str(report)]


def is_timeout_s(v: Any) -> bool:
    """A usable wall-time limit: a finite number of seconds above zero (fly's and a campaign's)."""
    return (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            and v > 0)


def fly_scenario(scenario, controller: str | None = "proposed", run_dir=None, *,
                 lockstep: bool = True, gcs: str | list[str] | None = None,
                 progress: bool = True, overrides: dict | None = None,
                 runs_root: str | Path = "runs", ready_timeout_s: float = 60.0,
                 stop_deadline_s: float = 5.0, analyse: bool = True,
                 timeout_s: float | None = None,
                 firmware_processes: int | None = None, speed_factor: float = 0.0) -> FlyResult:
    """Fly `scenario` over real processes; see the module docstring. Never leaves a process.

    `firmware_processes`: how many firmware processes host the vehicles (None: one per vehicle,
    as one Pixhawk per aircraft; K: K processes of consecutive vehicles, `firmware_groups`).

    `speed_factor` (lockstep): fly at most that many times real time (`formation sim
    --speed-factor`; 0, the default: as fast as the machine allows).

    `timeout_s` bounds the wall time from the start of the simulator to the end of the flight:
    past it every process is stopped (as on any failure) and the result is "incomplete",
    `timed_out`, with the reason "timed out after X s (wall)"; the analysis of what was recorded
    runs after, outside the limit."""

    if timeout_s is not None and not is_timeout_s(timeout_s):
        raise UserError(f"--timeout: expected a positive number of seconds, got {timeout_s!r}")
    from sitl.sim import check_speed_factor  # the simulator's own refusal, before it starts

    check_speed_factor(speed_factor, "lockstep" if lockstep else "realtime")
    sc = load_for_flight(scenario, controller, overrides)
    groups = firmware_groups([v.sysid for v in sc.vehicles], firmware_processes)
    kind = sc.controller.kind
    if sc.n_ticks < 1:
        raise UserError(f"{sc.path}: field 'scenario.duration_s': expected at least one tick "
                        f"({sc.scenario.tick_us} µs), got {sc.scenario.duration_s!r}")
    folder = _run_folder(sc, run_dir, runs_root)
    scen_path = write_scenario_toml(sc, folder / SCENARIO_FILE)
    (folder / "scenario.json").write_text(json.dumps(sc.raw, indent=2, default=str) + "\n")
    gcs_urls = [gcs] if isinstance(gcs, str) else list(gcs or [])
    pacing = "lockstep" if lockstep else "realtime"
    law = learning_law(sc.esn) if kind == "proposed" else None
    status = {"status": "running", "reason": None, "scenario": sc.scenario.name,
              "controller": kind, "learning_law": law, "pacing": pacing,
              "backend": sc.scenario.backend,
              "duration_s": sc.scenario.duration_s, "firmware_processes": len(groups),
              "started_utc": utc_now(), "pid": os.getpid()}
    _write_status(folder, status)

    wall0 = time.perf_counter()
    # The compiled core compiled, or loaded from numba's cache, once here before the firmwares
    # start: N processes with a cold cache would each compile it (11–19 s) at the same time;
    # the receive path's datagram scan (5 s cold), the state's send and the neighbour table's
    # kernels too.
    warm_up()
    rx_kernel.warm_up_once()
    tx_kernel.warm_up_once()
    neighbour_table.warm_up_once()
    flight = _Flight(sc, folder, scen_path, pacing, gcs_urls, groups, progress=progress,
                     ready_timeout_s=ready_timeout_s, stop_deadline_s=stop_deadline_s,
                     timeout_s=timeout_s, speed_factor=speed_factor)
    flight.run()
    wall = time.perf_counter() - wall0

    result = FlyResult(folder, "incomplete" if flight.reason else "complete", flight.reason,
                       sc.scenario.name, kind, interrupted=flight.interrupted,
                       timed_out=flight.timed_out, learning_law=law,
                       firmware_exits=flight.firmware_exits)
    status.update({"ended_utc": utc_now(), "wall_s": round(wall, 3),
                   "firmware_exits": flight.firmware_exits})
    if analyse:
        _analyse_into(result, folder, kind)
    status.update({"status": result.status, "reason": result.reason})
    # The flight's speed, as PX4's SITL speed factor: simulated s per wall s of the simulator's
    # run (sim-summary.json); None when the simulator left no summary.
    sim_summary = _read_json(folder / "sim-summary.json") or {}
    result.real_time_factor = sim_summary.get("real_time_factor")
    status["real_time_factor"] = result.real_time_factor
    result.cpu_us_per_vehicle_tick = cpu_per_vehicle_tick(
        sim_summary, firmware_reports(folder), len(sc.vehicles))
    status["cpu_us_per_vehicle_tick"] = result.cpu_us_per_vehicle_tick
    if timeout_s is not None:
        status.update({"timeout_s": timeout_s, "timed_out": flight.timed_out})
    _write_status(folder, status)
    return result


def firmware_groups(sysids: list[int], processes: int | None) -> list[tuple[int, ...]]:
    """The vehicles of each firmware process: one per vehicle (`processes` None), or `processes`
    processes of consecutive vehicles, as even as they go (10 in 3: 4, 3, 3). Hosting several
    vehicles in one process flies the same flight, message for message (test_hil_flights.py);
    in lockstep on 2 cores, two processes fly N = 10 about 1.5x faster (docs/tools.md)."""
    n = len(sysids)
    if processes is None:
        return [(s,) for s in sysids]
    if isinstance(processes, bool) or not isinstance(processes, int) or not 1 <= processes <= n:
        raise UserError(f"--firmware-processes: expected a whole number from 1 to the {n} "
                        f"vehicles, got {processes!r}")
    size, extra = divmod(n, processes)
    out, k = [], 0
    for g in range(processes):
        m = size + (1 if g < extra else 0)
        out.append(tuple(sysids[k:k + m]))
        k += m
    return out


def _run_folder(sc, run_dir, runs_root) -> Path:
    """`run_dir` (created if need be), else a new dated folder under `runs_root`."""
    if run_dir is None:
        return RunFolder.create(sc.scenario.name, runs_root).path
    folder = Path(run_dir)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the run folder {folder}: {exc.strerror}") from None
    return folder


def _analyse_into(result: FlyResult, folder: Path, kind: str) -> None:
    """Table III, the shape error and the plots of the run folder into `result`; a failing
    analysis makes the result incomplete but never loses the recordings."""
    try:
        with _signals_deferred_if_main():
            doc = analyse_run(folder, status_hint=result.status)
        result.metrics = doc.get(kind)
        result.summary = doc.get("_fly", {})
        result.shape = doc.get("_shape", {}).get(kind)
        run = doc.get("_runs", {}).get(kind, {})
        result.table_until_s = run.get("table_until_s")
        flown_s, tick_us = run.get("sim_s_run"), doc.get("_scenario", {}).get("tick_us")
        if flown_s is not None and tick_us and table_ends_early(result.table_until_s, flown_s,
                                                                tick_us):
            result.table_note = (f"Table III covers t <= {result.table_until_s:g} s of "
                                 f"{flown_s:g} s: {TABLE_CUT_WHY}; "
                                 + own_table_title(run.get("own_ticks") or {}))
            result.own_metrics = doc.get("_own_ticks", {}).get(kind)
    except Exception as exc:  # the recordings are kept whatever the analysis thinks of them
        note = f"analysis failed: {type(exc).__name__}: {exc}"
        result.reason = f"{result.reason}; {note}" if result.reason else note
        result.status = "incomplete"
        return
    if result.metrics is None and result.status == "complete":
        # The simulator ends a flight whose firmwares never answered as it ends any other (it
        # flies a silent vehicle on its timeout action): without a tick of every vehicle's
        # error there is no Table III, and the flight did not fly the controller.
        result.status = "incomplete"
        result.reason = f"no Table III: {_why_no_metrics(result.summary)}"


def _why_no_metrics(summary: dict) -> str:
    vehicles = (summary or {}).get("vehicles") or {}
    silent = [s for s, v in vehicles.items()
              if ((v or {}).get("simulator_link") or {}).get("answers") == 0]
    if silent:
        return (f"the firmware of vehicle {', '.join(map(str, silent))} never answered the "
                "simulator, which flew it on its timeout action (sitl.on_timeout)")
    return "no tick with every vehicle's error known"


class _Flight:
    """The processes of one flight under a Supervisor: the simulator, then one firmware per
    vehicle, waited for until the simulator ends. `run()` never raises for a failed,
    interrupted or timed-out flight: it sets `reason` (None: complete), `interrupted`,
    `timed_out`, and every process it started is stopped when it returns."""

    def __init__(self, sc, folder: Path, scen_path: Path, pacing: str, gcs_urls: list[str],
                 groups: list[tuple[int, ...]], *, progress: bool, ready_timeout_s: float,
                 stop_deadline_s: float, timeout_s: float | None,
                 speed_factor: float = 0.0) -> None:
        self.sc, self.folder, self.scen_path, self.pacing = sc, folder, scen_path, pacing
        self.speed_factor = speed_factor
        self.gcs_urls = gcs_urls
        self.groups = groups
        self.progress = progress
        self.ready_timeout_s = ready_timeout_s
        self.timeout_s = timeout_s
        self.deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self.timeout_reason = (None if timeout_s is None
                               else f"timed out after {timeout_s:g} s (wall)")
        self.sup = Supervisor(folder / "logs", stop_deadline_s=stop_deadline_s)
        self.watcher = None
        self.bar = None
        self.reason: str | None = None
        self.interrupted = False
        self.timed_out = False
        self.firmwares: list = []
        self.firmware_exits: list[str] = []  # the firmwares the flight went on without
        self.started_path = folder / STARTED_FILE

    def run(self) -> None:
        try:
            with signals_as_interrupt():
                # A private GCS output of the simulator: the firmwares' telemetry tells the
                # progress.
                self.watcher = _ProgressWatcher(self.sc) if self.progress else None
                sim = self._start_sim()
                self.firmwares = self._start_firmwares(self.sup.wait_ready(sim)["vehicles"])
                if self.watcher is not None:
                    self.bar = self._progress_bar()
                rc = self.sup.wait_for(sim, on_poll=self._on_poll)
                reasons = list(self.firmware_exits)
                if rc != 0:
                    reasons.append(f"the simulator exited with status {rc}: "
                                   f"{sim.last_line() or 'no output'}")
                elif reasons:
                    reasons.append("the flight went on to its end without "
                                   + ("it" if len(reasons) == 1 else "them"))
                self.reason = "; ".join(reasons) or None
                # The firmwares have nothing left to answer: stop them (SIGINT: they write
                # stats).
                for fw in self.firmwares:
                    fw.expected_exit = True
                self.sup.check()
        except KeyboardInterrupt:
            self.interrupted = True
            self.reason = "interrupted (Ctrl-C or SIGTERM) before the end of the flight"
        except _FlightTimedOut:
            self.timed_out = True
            self.reason = self.timeout_reason
        except ChildFailed as exc:
            self.reason = str(exc)
            if self.deadline is not None and time.monotonic() > self.deadline:
                # The start-up waits are capped by the limit too: a simulator not ready in time.
                self.timed_out = True
                self.reason = f"{self.timeout_reason}: {self.reason}"
        finally:
            if self.bar is not None:
                self.bar.close()
            self.sup.stop_all()
            if self.watcher is not None:
                self.watcher.close()

    def _start_sim(self):
        folder = self.folder
        self.started_path.unlink(missing_ok=True)  # one left by an earlier flight in --run-dir
        sim_argv = [*_python(), "sim", "--scenario", str(self.scen_path), f"--{self.pacing}",
                    "--base-port", "0", "--ports-file", str(folder / PORTS_FILE),
                    "--started-file", str(self.started_path),
                    "--truth", str(folder / TRUTH_FILE), "--tlog-dir", str(folder),
                    "--summary", str(folder / "sim-summary.json"),
                    "--connect-timeout-s", f"{self.ready_timeout_s:g}"]
        for url in self.gcs_urls + ([self.watcher.url] if self.watcher else []):
            sim_argv += ["--gcs", url]
        if self.speed_factor > 0.0:
            sim_argv += ["--speed-factor", repr(float(self.speed_factor))]
        ready_s = (self.ready_timeout_s if self.timeout_s is None
                   else min(self.ready_timeout_s, self.timeout_s))
        return self.sup.start("sim", sim_argv,
                              ready=Ready(path=folder / PORTS_FILE, timeout_s=ready_s))

    def _start_firmwares(self, ports: dict) -> list:
        firmwares = []
        # The analysis reads every firmware-*.json of the folder: none may be left from an
        # earlier flight into the same --run-dir with another layout.
        for stale in self.folder.glob("firmware-*.json"):
            stale.unlink()
        for group in self.groups:
            for sysid in group:
                if ports.get(str(sysid)) is None:
                    raise ChildFailed("the simulator's ports file has no port for vehicle "
                                      f"{sysid}")
            # One vehicle: its simulator port. Several: the ports file, where each finds its own.
            sim = (["--sim", f"udpout:127.0.0.1:{ports[str(group[0])]}"] if len(group) == 1
                   else ["--sim-ports-file", str(self.folder / PORTS_FILE)])
            name = "firmware-" + "+".join(map(str, group))
            # Never give up on the simulator (--idle-exit-s 0): this supervisor stops the
            # firmwares when it ends (and they die with the supervisor). A simulator starved of
            # the CPU for 5.5 s on a loaded machine made two firmwares quit on their own 5 s idle
            # exit, and the flight went on without them.
            fw_argv = firmware_argv(group, self.scen_path, sim, self.pacing,
                                    self.folder / f"{name}.json", "--idle-exit-s", "0",
                                    "--tlog-dir", str(self.folder))
            firmwares.append(self.sup.start(name, fw_argv))
        return firmwares

    def _progress_bar(self):
        from tqdm import tqdm

        sc = self.sc
        bar = tqdm(total=round(sc.scenario.duration_s, 3), unit="sim s", file=sys.stderr,
                   dynamic_ncols=True, leave=False,
                   bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} sim s "
                              "[{elapsed}<{remaining}]")
        bar.set_description(f"{sc.scenario.name} {sc.controller.kind}")
        return bar

    def _on_poll(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise _FlightTimedOut()
        self._note_firmware_exits()
        if self.watcher is not None:
            t = self.watcher.poll()
            if self.bar is not None and t > self.bar.n:
                self.bar.update(t - self.bar.n)

    def _note_firmware_exits(self) -> None:
        """A firmware that dies once the flight has begun takes one vehicle out, not the
        flight: the simulator flies that vehicle on `sitl.on_timeout` ("stop" ends the flight),
        and the others fly on, as the rest of a real formation would. Each such death is said
        once on stderr and kept for the reason (the flight is then "incomplete"). Before the
        flight began (the simulator still waiting for every HEARTBEAT), or when no firmware is
        left, the flight ends at once: through the supervisor's crash check for a non-zero
        status, raised here for a status 0, which that check passes over."""
        # Any exit counts, status 0 too: a firmware of this flight has no end of its own (no
        # --duration-s, --idle-exit-s 0), so one that exits while the simulator flies stopped
        # answering, whatever it says. The supervisor's crash check passes a 0 over.
        gone = [fw for fw in self.firmwares
                if fw.returncode is not None and not fw.expected_exit]
        if not gone:
            return
        if (not self.started_path.exists()
                or all(fw.returncode is not None for fw in self.firmwares)):
            clean = [fw for fw in gone if fw.returncode == 0]
            if clean:  # a non-zero one is the crash check's to name
                fw = clean[0]
                fw.expected_exit = True
                raise ChildFailed(f"{fw.name} (pid {fw.pid}) {exit_words(0)}; its last output: "
                                  f"{fw.last_line() or 'none'}")
            return
        for fw in gone:
            fw.expected_exit = True  # the crash check leaves it alone from now on
            line = (f"{fw.name} (pid {fw.pid}) {exit_words(fw.returncode)} during the flight; "
                    f"its last output: {fw.last_line() or 'none'}")
            self.firmware_exits.append(line)
            note = (f"formation fly: {line}; the others fly on "
                    f"(sitl.on_timeout = {self.sc.sitl.on_timeout!r})")
            if self.bar is not None:
                self.bar.write(note, file=sys.stderr)
            else:
                print(note, file=sys.stderr, flush=True)


class _FlightTimedOut(Exception):
    """Raised from the supervisor's poll when `timeout_s` has passed (caught in fly_scenario)."""


def _signals_deferred_if_main():
    return _signals_deferred()


class _ProgressWatcher:
    """A udpin link the simulator forwards telemetry to: the newest tick time of the firmwares'
    neighbour and FORM rows (DEBUG_FLOAT_ARRAY, the simulated time of the tick they answer) is
    progress, at most the scenario's duration. Other messages are not read for it: a time field
    there may be on another clock."""

    def __init__(self, sc) -> None:
        self.link = open_link("udpin:127.0.0.1:0", sysid=254, compid=190)
        self.url = f"udpout:127.0.0.1:{self.link.local_port}"
        self.t_s = 0.0
        self.duration_s = float(sc.scenario.duration_s)

    def poll(self) -> float:
        def handler(msg, obj) -> None:
            if msg.get_msgId() != codec.MSG_DEBUG_FLOAT_ARRAY:
                return
            t_s = min(msg.time_usec * 1e-6, self.duration_s)
            if t_s > self.t_s:
                self.t_s = t_s

        self.link.poll(handler)
        return self.t_s

    def close(self) -> None:
        self.link.close()


# ----------------------------------------------------------------------------------------------
# analysis of a run folder (fly, or any folder with truth.npz + sim-vehicle*.tlog)
# ----------------------------------------------------------------------------------------------

@dataclass
class FlightRecord:
    """What a fly run folder recorded, as arrays aligned on the truth's ticks."""

    scenario: Any
    sysids: tuple[int, ...]
    time_usec: np.ndarray  # int64[T]
    truth: np.ndarray  # float64[T, N, F]
    fields: tuple[str, ...]
    theta_rad: np.ndarray  # float64[T, N]: θ_i the firmware used at each tick (NaN: unknown)
    e_fw_m: np.ndarray  # float64[T, N, 3]: the error the firmware itself reported (NBR e_m)
    tlog_notes: dict  # per sysid: reader counts and any error
    # bool[T, N]: the vehicle flew the formation at that tick (its NBR said valid; False where
    # it said not, or sent none: silent, killed)
    flying: np.ndarray

    @property
    def t_s(self) -> np.ndarray:
        return self.time_usec * 1e-6


def load_truth(folder: Path):
    path = Path(folder) / TRUTH_FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            return (z["time_usec"].astype(np.int64), z["state"].astype(float),
                    tuple(int(s) for s in z["sysids"]), tuple(str(f) for f in z["fields"]),
                    json.loads(str(z["meta"])) if "meta" in z else {})
    except FileNotFoundError:
        raise UserError(f"{path}: no ground truth "
                        "(the simulator did not get to write it)") from None
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{path}: not a readable ground-truth file: {exc}") from None


def load_record(folder: Path | str) -> FlightRecord:
    folder = Path(folder)
    sc = load_scenario(str(folder / SCENARIO_FILE))
    t_us, truth, sysids, fields, _meta = load_truth(folder)
    n_t, n = len(t_us), len(sysids)
    theta = np.full((n_t, n), np.nan)
    e_fw = np.full((n_t, n, 3), np.nan)
    flying = np.zeros((n_t, n), dtype=bool)
    row_of = {int(t): k for k, t in enumerate(t_us)}
    notes = {}
    ns = NeighbourState()
    for i, sysid in enumerate(sysids):
        path = folder / f"sim-vehicle{sysid}.tlog"
        if not path.exists():
            notes[str(sysid)] = {"error": f"{path.name}: missing"}
            continue
        # Only the DEBUG_FLOAT_ARRAY records, and of them only this vehicle's own NBR rows are
        # decoded (as replay reads them); the counts are those of a full decode.
        reader = read_tlog(path)
        last_theta = None  # the θ of the last tick on which this vehicle's law stepped
        for t_usec, valid, e_m, theta_rad in _own_neighbour_rows(reader, sysid, ns):
            k = row_of.get(t_usec)
            if k is None:
                continue
            # The NBR of tick k carries e_k and the θ_k it was computed on. `valid` False says
            # the vehicle does not fly the formation (issue 12): in failsafe, LEAVE or after a
            # divergence the law did not step and θ is the last one, held, not this tick's; a
            # disarmed vehicle's law still steps (its θ moves), and its error is its own.
            flying[k, i] = valid
            if valid or theta_rad != last_theta:
                e_fw[k, i] = e_m
                theta[k, i] = theta_rad
                last_theta = theta_rad
        notes[str(sysid)] = {"records": reader.records, "decoded": reader.decoded,
                             "errors": reader.n_errors, "stop_reason": reader.stop_reason}
    return FlightRecord(sc, sysids, t_us, truth, fields, theta, e_fw, notes, flying)


def _own_neighbour_rows(reader, sysid: int, ns: NeighbourState):
    """(time_usec, valid, e_m, θ) of each NBR row `sysid` sent, in file order, that the codec
    accepts: of a clean log by the compiled receive path's checks in one pass
    (tlog.neighbour_rows), of any other through `iter_msgid` and `decode_neighbour_t`."""
    rows = neighbour_rows(reader, sysid, SIM_COMPID)
    if rows is not None:
        t_usec, valid, e_m, theta = rows
        yield from zip(t_usec.tolist(), valid.tolist(), e_m, theta.tolist())
        return
    for _ts, msg in reader.iter_msgid(codec.MSG_DEBUG_FLOAT_ARRAY, sysid):
        if msg.get_srcComponent() == SIM_COMPID or msg.name != "NBR":
            continue
        if codec.decode_neighbour_t(msg.unpacked(), sysid, ns) is None:
            yield int(ns.time_usec), bool(ns.valid), ns.e_m, ns.theta_rad


def tracking_error(rec: FlightRecord) -> np.ndarray:
    """e[T, N, 3] = p_i − Δp_i(t) − p0(θ_i) from the ground truth; NaN where θ_i is unknown."""

    sc = rec.scenario
    path = make_path(sc.leader.path, sc.leader.params)
    offsets = FormationOffsets(sc.formation, len(rec.sysids)).positions_m(rec.t_s)
    pos = rec.truth[:, :, [rec.fields.index(f) for f in ("x_m", "y_m", "z_m")]]
    return pos - offsets - path.positions(rec.theta_rad)  # (p − Δp) − p0, per element


# θ_i is unknown on the ticks a vehicle's law did not step: its firmware silent (killed, its
# states cut) or out of the formation with θ held (failsafe, LEAVE, diverged); load_record
TABLE_CUT_WHY = ("after it some UAV's θ is unknown (its firmware silent, or in failsafe, LEAVE "
                 "or diverged)")


def own_table_title(own_ticks: dict) -> str:
    """The title of the per-UAV table (metrics.json `_own_ticks`), with each UAV's last tick."""
    ends = ", ".join(f"UAV{s} t <= {v['until_s']:g} s" if v["until_s"] is not None
                     else f"UAV{s} no tick" for s, v in own_ticks.items())
    return f"Table III, each UAV over the ticks its own error is known ({ends})"


def table_ends_early(table_until_s: float | None, flown_s: float, tick_us: int) -> bool:
    """Whether Table III stops more than ten ticks before the flight's last state (a fault
    that silenced a firmware; a flight's last tick or two may have no NBR, which is not one)."""
    return table_until_s is not None and table_until_s < flown_s - 10 * tick_us * 1e-6


def _metrics(rec: FlightRecord, e: np.ndarray) -> tuple[dict, np.ndarray]:
    """Table III over the ticks where every vehicle's error is known; returns (metrics, the
    indices of those ticks)."""

    sc = rec.scenario
    m = TrackingMetrics(len(rec.sysids), sc.scenario.transient_s)
    used = np.flatnonzero(np.isfinite(e).all(axis=(1, 2)))
    m.update_ticks(rec.t_s, e, used, sc.scenario.tick_us * 1e-6)
    return m.as_dict(rec.sysids), used


def _own_metrics(rec: FlightRecord, e: np.ndarray) -> tuple[dict, dict]:
    """Each UAV's Table III rows over the ticks where *its own* error is known: after a fault
    that silences one firmware, the others' figures to the end of the flight, which the fleet's
    table (every vehicle's error known) cannot give. Returns (metrics as `_metrics` gives them,
    {sysid: {"ticks_used", "until_s"}}). On a tick where every error is known both tables add the
    same terms in the same order, so a UAV whose error is known wherever the fleet's is has the
    same rows in both, bit for bit."""

    sc = rec.scenario
    t_s, dt_s = rec.t_s, sc.scenario.tick_us * 1e-6
    rows: dict = {}
    ticks: dict = {}
    for i, sysid in enumerate(rec.sysids):
        e_i = e[:, i:i + 1, :]
        own = np.flatnonzero(np.isfinite(e_i).all(axis=(1, 2)))
        m = TrackingMetrics(1, sc.scenario.transient_s)
        m.update_ticks(t_s, e_i, own, dt_s)
        rows[str(sysid)] = m.as_dict([sysid])[str(sysid)]
        ticks[str(sysid)] = {"ticks_used": len(own),
                             "until_s": float(t_s[own[-1]]) if len(own) else None}
    return rows, ticks


def firmware_reports(folder: Path) -> list[dict]:
    """One report per firmware process, each keyed by the system ids it hosts (firmware-1.json,
    or firmware-1+2.json for a process hosting two); an unreadable one is {}."""
    return [_read_json(path) or {} for path in sorted(folder.glob("firmware-*.json"))]


def cpu_per_vehicle_tick(sim_summary: dict, process_reports: list[dict],
                         n_vehicles: int) -> dict:
    """CPU µs per vehicle and tick: the simulator's (its run's CPU over ticks × vehicles) and the
    firmwares' (each process's CPU over its loops, start-up excluded, over the ticks of the
    vehicles it hosts, pooled; `process_reports` as `firmware_reports` reads them). A side whose
    figures are missing is None."""
    sim_us = None
    cpu, ticks = sim_summary.get("cpu_s"), sim_summary.get("ticks")
    if isinstance(cpu, (int, float)) and isinstance(ticks, int) and ticks > 0:
        sim_us = round(cpu / (ticks * n_vehicles) * 1e6, 1)
    fw_cpu = fw_ticks = 0
    for report in process_reports:
        loops = list(report.values())
        cpus = [d.get("process_cpu_s") for d in loops if isinstance(d, dict)]
        if not loops or not all(isinstance(c, (int, float)) for c in cpus):
            continue
        fw_cpu += cpus[0]  # one process: the same figure in each vehicle it hosts
        fw_ticks += sum(int(d.get("ticks") or 0) for d in loops)
    fw_us = round(fw_cpu / fw_ticks * 1e6, 1) if fw_ticks else None
    return {"simulator": sim_us, "firmware": fw_us}


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _process_summary(folder: Path, rec: FlightRecord) -> dict:
    """Deadline misses and link counters gathered from the processes' summaries."""
    sim = _read_json(folder / "sim-summary.json") or {}
    out: dict = {"simulator": {k: sim.get(k) for k in ("status", "reason", "ticks", "time_usec",
                                                       "wall_s", "real_time_factor", "pacing",
                                                       "backend")},
                 "vehicles": {}}
    sim_counters = (sim.get("counters") or {}).get("vehicles", {})
    per_process = firmware_reports(folder)
    reports: dict = {}
    for r in per_process:
        reports.update(r)
    total_misses = 0
    for sysid in rec.sysids:
        fw = reports.get(str(sysid))
        v: dict = {"simulator_link": sim_counters.get(str(sysid)),
                   "tlog": rec.tlog_notes.get(str(sysid))}
        if fw is not None:
            misses = fw.get("deadline_misses", fw.get("misses"))
            v["deadline_misses"] = misses
            # Lockstep has no deadline: a tick whose compute took longer than tick_us is counted.
            v["compute_misses"] = fw.get("compute_misses")
            v["firmware"] = fw
            if isinstance(misses, int):
                total_misses += misses
        else:
            v["deadline_misses"] = v["compute_misses"] = None
            v["firmware"] = None
        out["vehicles"][str(sysid)] = v
    out["deadline_misses_total"] = total_misses
    out["cpu_us_per_vehicle_tick"] = cpu_per_vehicle_tick(sim, per_process, len(rec.sysids))
    if "realtime" in (sim.get("counters") or {}):
        out["simulator"]["realtime"] = sim["counters"]["realtime"]
    return out


def _series_result(rec: FlightRecord, e: np.ndarray, kind: str, every: int):
    """A ClosedLoopResult view of the flight for tools.analysis.plots (decimated every `every`
    ticks)."""

    sl = slice(0, None, max(1, every))
    six = [rec.fields.index(f) for f in ("x_m", "y_m", "z_m", "psi_rad", "gamma_rad",
                                          "airspeed_m_s")]
    res = ClosedLoopResult(kind=kind, scenario_name=rec.scenario.scenario.name,
                           sysids=rec.sysids, tick_us=rec.scenario.scenario.tick_us,
                           n_ticks_planned=rec.scenario.n_ticks,
                           n_ticks_run=max(0, len(rec.time_usec) - 1))
    res.t_s = rec.t_s[sl]
    res.series = {"state": rec.truth[sl][:, :, six], "e_m": e[sl],
                  "theta_rad": rec.theta_rad[sl]}
    return res


def write_plots(rec: FlightRecord, e: np.ndarray, kind: str, folder: Path) -> list[Path]:
    res = _series_result(rec, e, kind, every=max(1, len(rec.time_usec) // 4000))
    if len(res.t_s) == 0:
        return []
    path = make_path(rec.scenario.leader.path, rec.scenario.leader.params)
    return [plots.trajectories_3d(res, path, folder), plots.states(res, folder),
            plots.tracking_errors(res, folder), plots.shape_error(res, rec.scenario, folder)]


def write_acmi(rec: FlightRecord, folder: Path, rate_hz: float = 20.0) -> int:
    """The flight as Tacview ACMI: the UAVs from the ground truth, the virtual leader at p0(θ̄)."""

    sc = rec.scenario
    frame = LocalFrame.from_origin(sc.origin)
    f = rec.fields
    ix, iy, iz = f.index("x_m"), f.index("y_m"), f.index("z_m")
    ir, ip, ipsi = f.index("roll_rad"), f.index("pitch_rad"), f.index("psi_rad")
    n_t = len(rec.time_usec)
    tracks = {}
    for i, sysid in enumerate(rec.sysids):
        st = rec.truth[:, i]
        poses = np.empty((n_t, 6))
        poses[:, 0], poses[:, 1], poses[:, 2] = frame.geodetic_from_paper_arrays(
            st[:, ix], st[:, iy], st[:, iz])
        poses[:, 3], poses[:, 4], poses[:, 5] = st[:, ir], st[:, ip], st[:, ipsi]
        tracks[sysid] = (AcmiObject(sysid, f"UAV {sysid}", "Air+FixedWing",
                                    COLORS[i % len(COLORS)],
                                    {"Pilot": f"{sc.controller.kind}", "Group": "formation"}),
                         poses)
    # The virtual leader: p0 at the mean of the vehicles' path parameters (those known on the
    # tick), heading along the path.
    path = make_path(sc.leader.path, sc.leader.params)
    known = np.isfinite(rec.theta_rad)
    n_known = known.sum(axis=1)
    theta_mean = np.full(n_t, np.nan)
    some = n_known > 0
    every = n_known == known.shape[1]
    theta_mean[every] = rec.theta_rad[every].mean(axis=1)  # each row's own mean, as below
    for k in np.flatnonzero(some & ~every):  # a tick with some θ unknown (rare)
        th = rec.theta_rad[k]
        theta_mean[k] = th[known[k]].mean()
    p, dp = path.tangents(theta_mean)
    leader = np.full((n_t, 6), np.nan)
    leader[:, 0], leader[:, 1], leader[:, 2] = frame.geodetic_from_paper_arrays(
        p[:, 0], p[:, 1], p[:, 2])
    leader[:, 3] = 0.0
    # math's atan2 and hypot, not numpy's (which differ from them in the last bit)
    leader[:, 4] = [math.atan2(z, math.hypot(x, y)) for x, y, z in dp.tolist()]
    leader[:, 5] = [math.atan2(y, x) for x, y, _z in dp.tolist()]
    leader[~some] = np.nan
    leader_id = max(rec.sysids) + 1
    tracks[leader_id] = (AcmiObject(leader_id, "virtual leader", "Navaid+Static", "Grey",
                                    {"Shape": "waypoint.obj"}), leader)
    status = read_status(folder)
    started = status.get("started_utc")
    when = None
    if started:
        try:
            when = _dt.datetime.strptime(started, "%Y-%m-%dT%H:%M:%SZ").replace(
                tzinfo=_dt.timezone.utc)
        except ValueError:
            when = None
    return export_tracks(folder / ACMI_FILE, rec.t_s, tracks, ref_lat_deg=frame.lat0_deg,
                         ref_lon_deg=frame.lon0_deg, rate_hz=rate_hz, reference_time=when,
                         title=f"{sc.scenario.name} · {sc.controller.kind}")


def analyse_run(folder: Path | str, *, status_hint: str | None = None,
                plots: bool = True) -> dict:
    """Metrics, table, plots and ACMI of a fly run folder, from its recordings; returns
    metrics.json."""

    folder = Path(folder)
    rec = load_record(folder)
    sc = rec.scenario
    kind = sc.controller.kind
    e = tracking_error(rec)
    metrics, ticks = _metrics(rec, e)
    used = len(ticks)
    table_until_s = float(rec.t_s[ticks[-1]]) if used else None
    own, own_ticks = _own_metrics(rec, e)
    procs = _process_summary(folder, rec)
    finite = np.isfinite(e) & np.isfinite(rec.e_fw_m)
    # How far the firmware's own error is from the ground truth's (float32 wire rounding only,
    # when the simulator sends the truth as the state).
    fw_gap = float(np.max(np.abs(e[finite] - rec.e_fw_m[finite]))) if finite.any() else None
    status = status_hint or read_status(folder).get("status", "unknown")
    flown_s = float(rec.t_s[-1]) if len(rec.t_s) else 0.0
    doc = {kind: metrics if used else None,
           "_own_ticks": {kind: own},
           "_runs": {kind: {"ticks_used": used, "table_until_s": table_until_s,
                            "own_ticks": own_ticks, "sim_s_run": flown_s,
                            "sim_s_planned": sc.scenario.duration_s, "status": status,
                            "max_gap_truth_vs_firmware_error_m": fw_gap}},
           "_scenario": {"name": sc.scenario.name, "path": str(folder / SCENARIO_FILE),
                         "backend": sc.scenario.backend, "duration_s": sc.scenario.duration_s,
                         "transient_s": sc.scenario.transient_s, "tick_us": sc.scenario.tick_us},
           "_fly": procs}
    pos = rec.truth[:, :, [rec.fields.index(f) for f in ("x_m", "y_m", "z_m")]]
    doc["_shape"] = {kind: shape_summary(sc, rec.sysids, rec.t_s, pos, rec.theta_rad,
                                         rec.flying)}
    out = RunFolder(folder)
    out.write_metrics(doc)
    title = (f"Table III, {sc.scenario.name} flown in SITL ({sc.scenario.backend}, "
             f"{flown_s:g} of {sc.scenario.duration_s:g} s, transient {sc.scenario.transient_s:g} s"
             f"{'' if status == 'complete' else ', ' + status})")
    ends_early = table_ends_early(table_until_s, flown_s, sc.scenario.tick_us)
    if ends_early:
        title += f"; over t <= {table_until_s:g} s only: {TABLE_CUT_WHY}"
    table = format_table({kind: doc[kind]}, title=title)
    if ends_early:
        table += "\n\n" + format_table({kind: own}, title=own_table_title(own_ticks))
    tick_us = sc.scenario.tick_us
    rtf = procs["simulator"].get("real_time_factor")
    cpu = procs["cpu_us_per_vehicle_tick"]
    lines = [table, "", format_shape(kind, doc["_shape"][kind], sc.scenario.transient_s), "",
             f"real-time factor {rtf}× (simulated s per simulator wall s)",
             f"CPU per vehicle and tick (µs): simulator {cpu['simulator']}, "
             f"firmware {cpu['firmware']}",
             f"deadline misses (all firmwares): {procs['deadline_misses_total']}"]
    for sysid, v in procs["vehicles"].items():
        link = v.get("simulator_link") or {}
        lines.append(f"UAV{sysid}: answers {link.get('answers')}, rejected "
                     f"{link.get('rejected_messages')}, timeouts {link.get('timeouts')}, "
                     f"deadline misses {v.get('deadline_misses')}, ticks over {tick_us} µs "
                     f"{v.get('compute_misses')}")
    out.write_text("table.txt", "\n".join(lines) + "\n")
    if plots:
        write_plots(rec, e, kind, folder)
    write_acmi(rec, folder)
    return doc
