"""The firmware process: one or several `VehicleLoop`s on real MAVLink links, run to the end.

`run_firmware(...)` opens, per vehicle, its simulator link (`--sim URL`, or the port the
simulator wrote to its ports file) and its GCS links, builds the loops, then runs them:

* lockstep: wait (select) on every link for at most one tick; poll every loop; each loop with a
  new simulator state ticks on it; a loop without a state for a whole tick runs a timer tick
  (heartbeats before the first state, the failsafe after 200 ms of silence);
* real time: one absolute 2 ms schedule for all the loops of the process.

Hosting several vehicles in one process (`--sysid 1,2,3`) keeps each vehicle's own system id,
links and loop state; it only shares the process (no context switch between vehicles in a
lockstep tick). See docs/firmware.md for when it is faster.

It stops on SIGINT/SIGTERM, on `duration_s` of simulated time, or when a simulator that was
sending states has been silent for `idle_exit_s` (the flight ended; None: never, for a
supervisor that stops it itself); then it prints each loop's
perf report on stderr (and writes it as JSON with `report_path`).
"""
from __future__ import annotations

import json
import os
import selectors
import signal
import sys
import time
from pathlib import Path

from firmware_py.base.errors import UserError
from firmware_py.core.warmup import warm_up_once
from firmware_py.runtime import neighbours
from firmware_py.runtime.clock import MonotonicClock
from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.phase import PhaseKeeper
from firmware_py.runtime.scheduler import Scheduler
from firmware_py.runtime.vehicle import STEP_REANSWER, STEP_TICK, STEP_TIMER, VehicleLoop
from mavlink_bridge import open_link, rx_kernel, tx_kernel

MAV_COMP_ID_AUTOPILOT1 = 1
# Lockstep: the simulator paces the ticks, not the wall clock. The host's own timer tick (the
# failsafe's clock and the GCS stage; it sends no answer) is for a simulator gone quiet, so the
# first one comes this long after the loop's last tick on a state, then one per tick. A timer due
# one tick of wall time after every state ran 0.41 timer ticks per state at N = 10, where a
# simulator tick takes longer than 2 ms (docs/firmware.md). Never longer than the failsafe's
# timeout, so that the failsafe and the end of the flight are noticed within one tick as before;
# GCS messages still wake the host at once.
LOCKSTEP_QUIET_US = 20_000


class Host:
    def __init__(self, loops, clock, pacing: str) -> None:
        self.loops = loops
        self.clock = clock
        self.pacing = pacing
        self.stop = False
        self.stop_reason = ""
        self.sel = selectors.DefaultSelector()
        self.phase = PhaseKeeper()  # real time: the schedule's phase against the states
        self.cpu_s = 0.0  # CPU time of `run`'s loops (set when it returns)
        # Each fd's data: the index of the loop whose UDP simulator port it is, else -1, so
        # that the lockstep pass knows which simulator ports hold a datagram (poll_lockstep).
        # Any other simulator port counts as readable on every pass: a test's fake has no fd,
        # and a stream's accepted connections come after this registration.
        self._sim_watched = [False] * len(loops)
        for k, loop in enumerate(loops):
            for port in loop.ports:
                # a port that does not say it is a datagram link (a test's fake) is read on
                # every pass
                is_sim = port is loop.sim_port and getattr(port, "datagram_link", False)
                for fd in port.fds():
                    self.sel.register(fd, selectors.EVENT_READ, k if is_sim else -1)
                    self._sim_watched[k] = self._sim_watched[k] or is_sim

    def prepare(self) -> None:
        """What start-up must finish before the first scheduled tick, so that none of it lands
        inside one (each was a deadline miss at the start of every real-time firmware):

        * the compiled core's kernels, loaded from numba's cache on their first call: the law's
          step took 23–37 ms on its first call and the inner loop 4–7 ms (2026-12-17, idle);
          the receive path's datagram scan (mavlink_bridge/rx_kernel.py), the answer's send
          (tx_kernel.py) and the neighbour table's (runtime/neighbours.py) likewise;
        * the start-up heap (numpy, scipy, pymavlink, the law: ~50 000 objects), collected and
          frozen: that full collection takes ~85 ms here (57–113 ms measured in `formation
          timing`), and done at tick 10 it was a hole of that length in the flight (in real
          time a burst of skipped states and a failsafe at start). The freeze after
          `freeze_after` ticks then only walks what the first ticks allocated."""
        warm_up_once()
        rx_kernel.warm_up_once()
        tx_kernel.warm_up_once()  # the answer's frames (and the state's, which it loads too)
        neighbours.warm_up_once()
        self.loops[0].gc.freeze()

    def _sim_time_done(self, duration_us: int | None) -> bool:
        if duration_us is None:
            return False
        return all(l.failsafe.have_state and l.state.time_usec >= duration_us for l in self.loops)

    def run(self, duration_s: float | None = None, idle_exit_s: float | None = 5.0,
            connect_timeout_s: float | None = None, freeze_after: int = 10) -> None:
        duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.prepare()
        # The process's CPU over its loops, start-up excluded: what its vehicles' ticks cost
        # whatever the machine's load (`formation fly` reports it per vehicle and tick).
        cpu0_s = time.process_time()
        try:
            if self.pacing == "realtime":
                self._run_realtime(duration_us, idle_exit_s, connect_timeout_s, freeze_after)
            else:
                self._run_lockstep(duration_us, idle_exit_s, connect_timeout_s, freeze_after)
        finally:
            self.cpu_s = time.process_time() - cpu0_s

    def _idle(self, now_ns: int, start_ns: int, idle_exit_s, connect_timeout_s) -> bool:
        had = [l for l in self.loops if l.failsafe.have_state]
        if had and idle_exit_s is not None:
            last = max(l.failsafe.last_good_us for l in had) * 1000
            if now_ns - last > idle_exit_s * 1e9:
                self.stop_reason = f"no simulator state for {idle_exit_s:g} s"
                return True
        if not had and connect_timeout_s and now_ns - start_ns > connect_timeout_s * 1e9:
            self.stop_reason = f"no simulator state within {connect_timeout_s:g} s"
            return True
        return False

    def _run_lockstep(self, duration_us, idle_exit_s, connect_timeout_s, freeze_after) -> None:
        clock = self.clock
        loops = self.loops
        tick_ns = loops[0].tick_us * 1000
        quiet_ns = LOCKSTEP_QUIET_US * 1000
        start = clock.now_ns()
        # when each loop's timer tick is due: before the first state, one per tick (heartbeats)
        due = [start + tick_ns] * len(loops)
        for l in loops:
            l.start()
        frozen = False
        gc = loops[0].gc
        unwatched = [not w for w in self._sim_watched]
        sim_readable = list(unwatched)
        while not self.stop:
            for key, _ in self.sel.select(max(0.0, (min(due) - clock.now_ns()) * 1e-9)):
                if key.data >= 0:
                    sim_readable[key.data] = True
            now = clock.now_ns()
            for k, l in enumerate(loops):
                # the receive path is the tick's: its rx stage and its time start here
                polled_ns = clock.now_ns()
                l.poll_lockstep(sim_readable[k])
                sim_readable[k] = unwatched[k]
                step = l.lockstep_step(timer_due=now >= due[k], polled_ns=polled_ns)
                if step == STEP_TICK or step == STEP_REANSWER:  # a re-answer: no law step
                    due[k] = clock.now_ns() + min(quiet_ns, l.failsafe.timeout_us * 1000)
                elif step == STEP_TIMER:
                    due[k] = now + tick_ns
                if step == STEP_TICK:
                    if not frozen and l.ticks >= freeze_after:
                        gc.freeze()
                        frozen = True
                    gc.maybe_collect(tick_ns - l.last_tick_ns, clock, l.perf_gc)
            if self._sim_time_done(duration_us):
                self.stop_reason = "scenario duration reached"
                break
            if self._idle(now, start, idle_exit_s, connect_timeout_s):
                break

    def realtime_pass(self, freeze_after: int = 10) -> None:
        """One real-time tick of every loop on the shared schedule, a GC slice in its slack,
        then the sleep to the next absolute deadline (`formation timing` runs the same pass)."""
        loops = self.loops
        sched = loops[0].scheduler
        for l in loops:
            l.tick(None)
        if sched.ticks == freeze_after:
            loops[0].gc.freeze()
        loops[0].gc.maybe_collect(sched.slack_ns(), self.clock, loops[0].perf_gc)
        self.phase.after_pass(loops, sched)
        sched.end_tick(sleep=True)

    def start_realtime(self) -> None:
        """Put every loop on one schedule (misses counted there) and start it."""
        sched = Scheduler(self.clock, self.loops[0].tick_us)
        for l in self.loops:
            l.start()
            l.scheduler = sched
        sched.start()

    def run_ticks(self, n: int, freeze_after: int = 10) -> None:
        """`n` real-time passes (tests and `formation timing`; the process runs `run`)."""
        for _ in range(n):
            self.realtime_pass(freeze_after)

    def _run_realtime(self, duration_us, idle_exit_s, connect_timeout_s, freeze_after) -> None:
        clock = self.clock
        self.start_realtime()
        start = clock.now_ns()
        while not self.stop:
            self.realtime_pass(freeze_after)
            if self._sim_time_done(duration_us):
                self.stop_reason = "scenario duration reached"
                break
            if self._idle(clock.now_ns(), start, idle_exit_s, connect_timeout_s):
                break


def set_realtime_priority(priority: int) -> None:
    """SCHED_FIFO at `priority` and locked memory, so that the sleep to the next deadline wakes
    on time on a busy machine (the 1 µs timer slack is the clock's, for every pacing; Linux
    ignores the slack of a real-time task anyway); a refusal is a one-line UserError."""
    import ctypes

    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (OSError, AttributeError, ValueError) as exc:
        raise UserError(f"--rt-priority {priority}: cannot switch to SCHED_FIFO ({exc})") from None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        # mlockall(MCL_CURRENT | MCL_FUTURE): no page fault inside a tick (best effort)
        libc.mlockall(3)
    except (OSError, AttributeError):
        pass


def _sim_urls(sysids, sim_url: str | None, sim_ports_file: Path | None) -> dict[int, str]:
    if sim_ports_file is not None:
        try:
            doc = json.loads(Path(sim_ports_file).read_text())
            ports = {int(k): int(v) for k, v in doc["vehicles"].items()}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UserError(f"--sim-ports-file {sim_ports_file}: cannot read the simulator's "
                            f"ports ({exc})") from None
        missing = [s for s in sysids if s not in ports]
        if missing:
            raise UserError(f"--sim-ports-file {sim_ports_file}: no port for system id "
                            f"{', '.join(map(str, missing))}")
        return {s: f"udpout:127.0.0.1:{ports[s]}" for s in sysids}
    if sim_url is None:
        return {}
    if len(sysids) > 1:
        raise UserError("several --sysid values need --sim-ports-file (one simulator port each)")
    return {sysids[0]: sim_url}


def run_firmware(scenario, sysids, *, sim_url=None, sim_ports_file=None, gcs_urls=(),
                 pacing="lockstep", gc_mode="slack", tlog_dir=None, duration_s=None,
                 idle_exit_s=5.0, connect_timeout_s=None, report_path=None, quiet=False,
                 signing_key=None, rt_priority=0, report_lines=None) -> int:
    if rt_priority:
        set_realtime_priority(rt_priority)
    _check_sysids(scenario, sysids)
    sims = _sim_urls(sysids, sim_url, sim_ports_file)
    clock = MonotonicClock()
    links: list = []
    loops = []
    log = (lambda text: None) if quiet else None
    try:
        for s in sysids:
            sim_port, gports = _open_ports(s, sims.get(s), gcs_urls, tlog_dir, signing_key,
                                           links)
            try:
                loops.append(VehicleLoop(scenario, s, clock, sim_port=sim_port, gcs_ports=gports,
                                         pacing=pacing, gc_mode=gc_mode, log=log,
                                         report_lines=report_lines))
            except ValueError as exc:
                raise UserError(str(exc)) from None
        host = Host(loops, clock, pacing)
        ready = (None if quiet else
                 f"formation firmware: sysid {','.join(map(str, sysids))} {pacing} ready")
        stopped_by = _serve(host, loops, ready, duration_s=duration_s, idle_exit_s=idle_exit_s,
                            connect_timeout_s=connect_timeout_s)
        # What must survive a stop deadline first: the tlogs (closing flushes them) and the JSON
        # report; then the printed report. (Its Pixhawk-fit lines once drew the n = 1000
        # reservoir, 3.1 s at load 10, and a supervisor's SIGTERM 5 s after SIGINT killed the
        # firmware there; they are counted from the block sizes now, but the order stays.)
        report = {str(l.sysid): perf_dict(l) for l in loops}
        for d in report.values():  # the hosting process's, shared by the vehicles it hosts
            d["process_cpu_s"] = host.cpu_s
        for link in links:
            link.close()
        if report_path is not None:
            Path(report_path).write_text(json.dumps(report, indent=1))
        for l in loops:
            print(f"formation firmware {l.sysid}: stopped ({host.stop_reason or 'done'})",
                  file=sys.stderr)
            for line in l.perf_report_lines():
                print(f"  {line}", file=sys.stderr)
        sys.stderr.flush()
        if stopped_by:
            return 130 if stopped_by[0] == signal.SIGINT else 143
        return 0
    finally:
        for link in links:
            link.close()


def _check_sysids(scenario, sysids) -> None:
    known = [v.sysid for v in scenario.vehicles]
    for s in sysids:
        if s not in known:
            raise UserError(f"--sysid {s}: not a vehicle of {scenario.path} "
                            f"(its system ids: {', '.join(map(str, known))})")
    if len(set(sysids)) != len(sysids):
        raise UserError(f"--sysid: repeated system id in {sysids}")


def _open_ports(s: int, sim_url, gcs_urls, tlog_dir, signing_key, links: list):
    """Vehicle s's simulator port (None without --sim) and GCS ports; every link opened is
    appended to `links` at once, so that a failure later still closes it."""
    def tlog(name):
        return None if tlog_dir is None else Path(tlog_dir) / f"firmware{s}_{name}.tlog"

    sim_port = None
    if sim_url is not None:
        # The simulator speaks as system s on this link; the other vehicles' frames its router
        # forwards (filtered) count their gaps in seq_gaps_forwarded, not as loss.
        link = open_link(sim_url, sysid=s, compid=MAV_COMP_ID_AUTOPILOT1,
                         tlog_path=tlog("sim"), signing_key=signing_key, peer_sysids=(s,))
        links.append(link)
        sim_port = MavPort(link, s, "sim")
    gports = []
    for k, url in enumerate(gcs_urls):
        link = open_link(url, sysid=s, compid=MAV_COMP_ID_AUTOPILOT1,
                         tlog_path=tlog(f"gcs{k}"), signing_key=signing_key)
        links.append(link)
        gports.append(MavPort(link, s, f"gcs{k}"))
    if sim_port is None and not gports:
        raise UserError("give --sim URL (or --sim-ports-file) and/or --gcs URL: "
                        "a firmware with no link cannot do anything")
    return sim_port, gports


def _serve(host, loops, ready_text: str | None, **run_args) -> list:
    """Run the host until its end or SIGINT/SIGTERM (which stop it cleanly, after the tick in
    progress); returns the signals that stopped it. `ready_text` goes to stderr once the
    handlers are in place: a supervisor that signals on reading it gets a clean stop."""
    stopped_by: list = []

    def on_signal(signum, frame):
        stopped_by.append(signum)
        host.stop = True
        host.stop_reason = signal.Signals(signum).name

    old = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if ready_text is not None:
            print(ready_text, file=sys.stderr, flush=True)
        host.run(**run_args)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        loops[0].gc.restore()
    return stopped_by


def perf_dict(loop) -> dict:
    pt = loop.perf_tick
    stages = {name: {"events": c.events, "avg_us": c.avg_ns / 1e3, "min_us": c.min_ns / 1e3,
                     "max_us": c.max_ns / 1e3, "std_us": c.std_ns / 1e3,
                     "budget_us": c.budget_ns // 1000, "overruns": c.overruns}
              for name, c in list(loop.perf.items()) + [("tick", pt), ("gc", loop.perf_gc)]}
    return {
        **loop.counters.values(),  # every registered counter (runtime/counters.py)
        "tick_p50_us": pt.percentile_us(50), "tick_p99_us": pt.percentile_us(99),
        "tick_p999_us": pt.percentile_us(99.9), "tick_max_us": pt.max_ns / 1e3,
        "stages": stages,
        # Per link what it refused (CRC, parse, signature, unknown sender, …): hil_tests count it.
        "links": {p.name: p.link.counters.as_dict() for p in loop.ports if hasattr(p, "link")},
        "tracking": loop.tracking.as_dict(),
        "last_error": loop.last_error,
        "gcs": loop.gcs_protocol.report(),  # GCS protocol answers and refusals (gcs_protocol.py)
    }
