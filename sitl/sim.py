"""The simulator process: N vehicles on one backend, one MAVLink link per firmware, paced.

    links      one `udpin:127.0.0.1:(base_port + i)` per vehicle i (i from 0, scenario order),
               opened through `mavlink_bridge.open_link`; base_port 0 = any free ports
               (`--ports-file` tells which, as `{"vehicles": {"SYSID": PORT, ...}}`).
    start      waits for every firmware's first HEARTBEAT on its link (as PX4's simulator does),
               then sends the state of t = 0.
    lockstep   state k goes to every vehicle; the backend steps only when every vehicle answered
               tick k with an ActuatorCommand whose `time_usec` is the state's (PX4's lockstep:
               the firmware's clock is the simulator's `time_usec`); as fast as the machine allows,
               or at most `speed_factor` × real time when one is given (`--speed-factor`, PX4's
               PX4_SIM_SPEED_FACTOR): the next states wait until the wall clock since the first
               state reaches the flight's time over the factor.
    pause      lockstep, `--pause-at S` (repeatable): when the flight's clock reaches S s the
               simulator forwards what it holds for the GCS outputs, says so on stderr and stops
               itself (SIGSTOP) before it sends that tick's states; SIGCONT resumes it. The frozen
               flight is then the same at every run (a debugger attaches, a script kills or
               starts a firmware at a known simulated time, not wherever the wall clock puts it);
               the firmwares wait for the next state as for any stalled simulator.
    realtime   tick k starts at the absolute deadline t0 + k·tick on `time.monotonic_ns()`; the
               newest command of each vehicle is used; a tick that starts more than
               `late_threshold_us` (100 µs) after its deadline is counted late.
    timeout    a vehicle that has not answered within `sitl.vehicle_timeout_ms` is reported by
               system id; `sitl.on_timeout = "hold"` keeps its last command and flies on (lockstep
               no longer waits for it until it answers a current tick again), `"stop"` ends the
               flight with status 1; `"trim"` sets its command to the trim (surfaces and
               throttle as trimmed; kinematic: wings level), as a Pixhawk's IO failsafe outputs.
    retransmit lockstep: every `sitl.retransmit_ms` (15 ms) of wall time without a complete tick,
               the tick's state is re-sent to the vehicles that have not answered it (counted per
               vehicle, `retransmits`), so a lost datagram does not wait for the timeout.
    keepalive  lockstep: while a tick waits for a vehicle that has not answered, the vehicles that
               have are sent the tick's state again every half `firmware.failsafe_timeout_ms`
               (counted, `keepalives`): they answer it with their cached answer, unstepped, and
               their wall-clock failsafe does not take the waiting simulator for a dead one.
    router     `mavlink_bridge.Router`: the other vehicles' DEBUG_FLOAT_ARRAY (neighbour states
               "NBR", telemetry "FORM") go to every vehicle link; everything a firmware sends but
               its per-tick actuator answer goes to every `--gcs` output; a GCS's messages go to
               the vehicle they target (`target_system`), or to all. Forwarded frames are queued
               and leave ahead of the next state in the same datagram, so in lockstep every
               firmware has its neighbours' tick-k states before the state of tick k + 1.
    truth      ground truth (backend.truth, paper frame) every `truth_every` ticks, saved as npz.
    ends       at the scenario's end time (status 0), on SIGINT (130) or SIGTERM (143) (a clean
               exit: truth and tlogs written), or on a fatal fault (status 1: a backend fault such
               as a crash into the ground, or a vehicle timeout with on_timeout = "stop").

Bad commands: non-finite or out-of-range actuator values are dropped by the link (counted in its
`counters.dropped`) or clamped by the backend's guard; either way the vehicle's tick counts as
answered with its last good command, the event is counted per vehicle and logged, and the flight
goes on.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import select
import selectors
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from firmware_py.base.errors import UserError
from firmware_py.base.output_files import check_folder, write_json_atomic
from firmware_py.base.structs import ActuatorCommand, VehicleState
from firmware_py.base.timer_slack import TIMER_SLACK_NS, set_timer_slack_ns
from mavlink_bridge import VEHICLE_BROADCAST_MSGIDS, Router, open_link, rx_kernel, tx_kernel
from sitl.backend import TRUTH_FIELDS, Backend
from sitl.jsbsim_backend import JSBSimBackend
from sitl.kinematic_backend import KinematicBackend

log = logging.getLogger("sitl")

EXIT_DONE = 0
EXIT_FAULT = 1
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

SIM_COMPID = 51  # the simulator's component id on each vehicle link (a private link, any id works)
GCS_SYSID = 250  # the simulator's identity on GCS outputs (it forwards; it sends nothing itself)

_MSG_HEARTBEAT = 0
_MSG_SERVO_OUTPUT_RAW = 36
_MSG_HIL_ACTUATOR_CONTROLS = 93
_NO_FORWARD = frozenset((_MSG_HIL_ACTUATOR_CONTROLS, _MSG_SERVO_OUTPUT_RAW))


def make_backend(scenario, name: str | None = None) -> Backend:
    """The backend named (or the scenario's `scenario.backend`)."""
    name = name or scenario.scenario.backend
    if name == "jsbsim":
        return JSBSimBackend(scenario)
    if name == "kinematic":
        return KinematicBackend(scenario)
    raise UserError(f"unknown backend {name!r}: expected jsbsim or kinematic")


# ---------------------------------------------------------------------------------------------
# pacing: pure bookkeeping with an injectable clock (unit tests drive a fake one)
# ---------------------------------------------------------------------------------------------

class RealtimePacer:
    """Absolute deadlines t0 + k·tick on a nanosecond clock; counts ticks that start late."""

    def __init__(self, tick_us: int, *, clock_ns: Callable[[], int] = time.monotonic_ns,
                 late_threshold_us: int = 100) -> None:
        self.tick_ns = int(tick_us) * 1000
        self.clock_ns = clock_ns
        self.late_threshold_ns = int(late_threshold_us) * 1000
        self.t0_ns = 0
        self.ticks = 0
        self.late_ticks = 0
        self.worst_late_ns = 0
        self.sum_late_ns = 0

    def start(self) -> None:
        self.t0_ns = self.clock_ns()
        self.ticks = self.late_ticks = self.worst_late_ns = self.sum_late_ns = 0

    def deadline_ns(self, k: int) -> int:
        return self.t0_ns + k * self.tick_ns

    def remaining_ns(self, k: int) -> int:
        return self.deadline_ns(k) - self.clock_ns()

    def mark(self, k: int) -> int:
        """Tick k starts now: returns its lateness (ns, ≥ 0) and counts it."""
        late = self.clock_ns() - self.deadline_ns(k)
        if late < 0:
            late = 0
        self.ticks += 1
        self.sum_late_ns += late
        if late > self.late_threshold_ns:
            self.late_ticks += 1
        if late > self.worst_late_ns:
            self.worst_late_ns = late
        return late

    def summary(self) -> dict:
        return {"ticks": self.ticks, "late_ticks": self.late_ticks,
                "late_share": self.late_ticks / self.ticks if self.ticks else 0.0,
                "late_threshold_us": self.late_threshold_ns / 1000,
                "worst_late_us": self.worst_late_ns / 1000,
                "mean_late_us": self.sum_late_ns / self.ticks / 1000 if self.ticks else 0.0}


_TIMEOUT_ACTION = {"stop": "stopping the flight", "hold": "holding its last command",
                   "trim": "its command set to trim"}


class LockstepGate:
    """Which vehicles answered the current tick, and which are overdue.

    `begin(time_usec)` opens a tick; `answer(i, time_usec)` records vehicle i's answer when its
    time matches (else it is stale and counted; a repeat of it is counted in `duplicates`);
    `overdue()` lists the vehicles that have not answered `timeout_ns` after the vehicle's last
    answer (or the tick's start). A vehicle marked `lost` (timed out, commands held) is not
    waited for until it answers again: the current tick, the one before it, or any tick whose
    state was sent after it was lost.
    """

    def __init__(self, n: int, timeout_ms: int, clock_ns: Callable[[], int] = time.monotonic_ns,
                 sysids: Sequence[int] | None = None):
        self.n = n
        self.sysids = tuple(sysids) if sysids is not None else tuple(range(n))
        self.timeout_ns = int(timeout_ms) * 1_000_000
        self.clock_ns = clock_ns
        self.answered = [False] * n
        self.lost = [False] * n
        self.time_usec = -1
        self.prev_time_usec = -1  # the tick before the current one (a dropped vehicle's rejoin)
        self.opened_ns = 0
        self.waiting = n
        self.all_lost = False  # set by begin()
        self.stale = [0] * n
        self.got = [False] * n  # vehicle i's own answer to the current tick has come
        self.duplicates = [0] * n  # answers to the current tick after the first (re-answers)
        self.lost_at_usec = [-1] * n  # the tick during which vehicle i was marked lost

    def begin(self, time_usec: int) -> None:
        self.prev_time_usec = self.time_usec
        self.time_usec = time_usec
        self.opened_ns = self.clock_ns()
        self.answered = list(self.lost)  # lost vehicles count as answered (held)
        self.got = [False] * self.n
        self.waiting = self.n - sum(self.answered)
        # every vehicle lost: the tick is complete as it opens, and nothing waits on the links
        self.all_lost = self.waiting == 0

    def answer(self, i: int, time_usec: int) -> bool:
        """True for vehicle i's first answer to the current tick (the one to use); a stale one
        or a repeat (a firmware re-answers a re-sent state with the answer it cached) is False."""
        if time_usec != self.time_usec:
            self.stale[i] += 1
            if self.lost[i] and (time_usec == self.prev_time_usec
                                 or self.lost_at_usec[i] < time_usec < self.time_usec):
                # A dropped vehicle answers again, behind: one tick (it is sent each state once
                # and the others answer first), or several when nobody is waited for and the
                # simulator flies ahead of every answer (each vehicle lost at once: a stall of
                # the whole link). An answer to a state sent after it was lost shows it alive:
                # wait for it again from the next tick on, where it is re-sent its state like
                # any other (issue 4: it rarely got back in step).
                self.lost[i] = False
                log.warning("vehicle %d answers again at t = %.3f s", self.sysids[i],
                            time_usec / 1e6)
            return False
        if self.got[i]:
            self.duplicates[i] += 1
            return False
        self.got[i] = True
        if self.lost[i]:
            self.lost[i] = False
            log.warning("vehicle %d answers again at t = %.3f s", self.sysids[i], time_usec / 1e6)
        if not self.answered[i]:
            self.answered[i] = True
            self.waiting -= 1
        return True

    def accept_held(self, i: int) -> None:
        """Vehicle i's tick counts as answered with its last command (a rejected answer)."""
        if not self.answered[i]:
            self.answered[i] = True
            self.waiting -= 1

    @property
    def complete(self) -> bool:
        return self.waiting == 0

    def overdue(self) -> list[int]:
        if self.clock_ns() - self.opened_ns < self.timeout_ns:
            return []
        return [i for i in range(self.n) if not self.answered[i]]

    def mark_lost(self, i: int) -> None:
        self.lost[i] = True
        self.lost_at_usec[i] = self.time_usec
        self.accept_held(i)


# ---------------------------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------------------------

class TruthRecorder:
    """Preallocated ground-truth buffer: one row per recorded tick, saved as npz.

    File layout (`np.load(path)`): `time_usec` int64[T], `state` float64[T, N, F] with the columns
    `fields` (TRUTH_FIELDS: paper frame x north, y east, z up, ψ, γ, V, ground velocity, roll,
    pitch, wind), `sysids` int64[N], `meta` (a JSON string: scenario, backend, pacing, counters).
    """

    def __init__(self, n_vehicles: int, max_ticks: int, every: int = 1) -> None:
        if every < 1:
            raise UserError(f"--truth-every must be >= 1, got {every}")
        self.every = int(every)
        rows = max_ticks // self.every + 2
        self.time_usec = np.zeros(rows, dtype=np.int64)
        self.state = np.zeros((rows, n_vehicles, len(TRUTH_FIELDS)))
        self.count = 0

    def record(self, tick: int, time_usec: int, truth: np.ndarray) -> None:
        if tick % self.every or self.count >= len(self.time_usec):
            return
        self.time_usec[self.count] = time_usec
        self.state[self.count] = truth
        self.count += 1

    def save(self, path: Path, sysids: Sequence[int], meta: dict) -> None:
        """Write what was recorded (atomically: a reader never sees half a file). A disk that is
        full or a folder that cannot be written is a one-line UserError naming the file."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, time_usec=self.time_usec[:self.count], state=self.state[:self.count],
                     fields=np.array(TRUTH_FIELDS), sysids=np.array(sysids, dtype=np.int64),
                     meta=np.array(json.dumps(meta, default=str)))
            os.replace(tmp, path)
        except OSError as exc:
            with contextlib.suppress(OSError):  # no partial file left beside the real ones
                tmp.unlink()
            raise UserError(f"--truth {path}: could not write the ground truth "
                            f"({self.count} samples): {exc.strerror or exc}") from None


# ---------------------------------------------------------------------------------------------
# the simulator
# ---------------------------------------------------------------------------------------------

@dataclass
class SimResult:
    status: int
    reason: str
    ticks: int = 0
    time_usec: int = 0
    wall_s: float = 0.0
    counters: dict = field(default_factory=dict)
    cpu_s: float = 0.0  # this process's CPU time over the flight (load-independent cost)

    @property
    def realtime_factor(self) -> float:
        return (self.time_usec / 1e6) / self.wall_s if self.wall_s > 0 else 0.0


def check_pause_at(pause_at_s: Sequence[float], pacing: str, end_usec: int | None = None) -> None:
    """`--pause-at`'s one-line refusals (run_sim, Simulator)."""
    for t_s in pause_at_s:
        if not (isinstance(t_s, (int, float)) and math.isfinite(t_s) and t_s > 0.0):
            raise UserError(f"--pause-at {t_s}: expected a flight time in seconds > 0")
        if end_usec is not None and t_s * 1e6 >= end_usec:
            raise UserError(f"--pause-at {t_s:g}: not before the flight's end at "
                            f"{end_usec / 1e6:g} s")
    if pause_at_s and pacing != "lockstep":
        raise UserError("--pause-at: lockstep only (a real-time flight cannot stop its clock)")


def pause_times_us(pause_at_s: Sequence[float], pacing: str, end_usec: int) -> list[int]:
    """The checked pause times in µs, soonest last (the Simulator pops them as they come)."""
    check_pause_at(pause_at_s, pacing, end_usec)
    return sorted((int(round(t_s * 1e6)) for t_s in pause_at_s), reverse=True)


def check_speed_factor(speed_factor: float, pacing: str) -> None:
    """The lockstep speed cap's one-line refusals (run_sim, Simulator)."""
    if not (isinstance(speed_factor, (int, float)) and math.isfinite(speed_factor)
            and speed_factor >= 0.0):
        raise UserError(f"--speed-factor {speed_factor}: expected a number > 0 "
                        "(0: as fast as the machine allows)")
    if speed_factor > 0.0 and pacing != "lockstep":
        raise UserError(f"--speed-factor {speed_factor:g}: lockstep only (--realtime flies at 1x "
                        "real time)")


class Simulator:
    """Runs a backend against one link per vehicle. Build with `open_links`, then `run()`."""

    def __init__(self, scenario, backend: Backend, links: Sequence, *, pacing: str = "lockstep",
                 gcs_links: Sequence = (), end_usec: int | None = None,
                 truth: TruthRecorder | None = None, late_threshold_us: int = 100,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 speed_factor: float = 0.0, pause_at_s: Sequence[float] = ()) -> None:
        if pacing not in ("lockstep", "realtime"):
            raise UserError(f"unknown pacing {pacing!r}: expected lockstep or realtime")
        check_speed_factor(speed_factor, pacing)
        if len(links) != backend.n:
            raise UserError(f"{len(links)} links for {backend.n} vehicles")
        self.scenario = scenario
        self.backend = backend
        self.links = list(links)
        self.gcs_links = list(gcs_links)
        self.pacing = pacing
        self.n = backend.n
        self.sysids = backend.sysids
        self.index_of = {s: i for i, s in enumerate(self.sysids)}
        self.tick_us = backend.tick_us
        self.end_usec = int(end_usec if end_usec is not None
                            else scenario.n_ticks * scenario.scenario.tick_us)
        self.truth = truth
        self.clock_ns = clock_ns
        # Lockstep at most this many times real time (0: as fast as the machine allows).
        self.speed_factor = float(speed_factor)
        self._pace_origin = None  # (wall ns, time_usec) of the first state sent, for the cap
        # Lockstep: the flight times (µs) still to pause at, soonest last (popped as reached).
        self._pauses_us = pause_times_us(pause_at_s, pacing, self.end_usec)
        self.pauses = 0  # counted: pauses taken
        self.timeout_ms = int(scenario.sitl.vehicle_timeout_ms)
        # Lockstep: the state of a tick is re-sent to a vehicle that has not answered it after
        # `sitl.retransmit_ms` of wall time (a lost datagram costs this, not the vehicle timeout).
        # Default 15 ms: above a loaded firmware's usual answer time (p99 tick ~2-5 ms here), well
        # under its 200 ms failsafe (the scenario check keeps it at most half of both timeouts).
        self.retransmit_ms = int(scenario.sitl.retransmit_ms)
        # Lockstep: the vehicles that have answered a tick still waiting for another are sent its
        # state again at half their failsafe timeout. A firmware takes a state it already
        # answered as the simulator alive (it re-sends its cached answer, the law is not stepped),
        # so a fleet waiting for one silent vehicle (up to sitl.vehicle_timeout_ms, 2 s) does
        # not go to failsafe vehicle by vehicle; a PX4 firmware in lockstep sees no time pass.
        self.keepalive_ms = max(1, int(scenario.firmware.failsafe_timeout_ms) // 2)
        self.on_timeout = scenario.sitl.on_timeout
        self.late_threshold_us = late_threshold_us
        self.states = [VehicleState(s) for s in self.sysids]
        self.commands = [ActuatorCommand(s) for s in self.sysids]
        self._init_commands()
        self.heard = [False] * self.n
        self.gate = LockstepGate(self.n, self.timeout_ms, clock_ns, self.sysids)
        self.pacer = RealtimePacer(self.tick_us, clock_ns=clock_ns,
                                   late_threshold_us=late_threshold_us)
        # counters, per vehicle
        self.answers = [0] * self.n
        self.rejected_answers = [0] * self.n  # actuator messages the link dropped (NaN, range)
        self.foreign_answers = [0] * self.n  # an actuator from another sysid on this link
        self.timeouts = [0] * self.n
        self.retransmits = [0] * self.n  # lockstep: states re-sent to a vehicle not yet answered
        self.keepalives = [0] * self.n  # lockstep: states re-sent to one that has (others wait)
        self.forwarded = 0
        self.last_answer_ns = [0] * self.n  # realtime: wall time of each vehicle's newest answer
        self._reported = [False] * self.n
        self._act_seen = [0] * self.n  # HIL_ACTUATOR_CONTROLS counted in by the link
        self._act_delivered = [0] * self.n  # of which the link delivered (passed its checks)
        self._act_ok = [0] * self.n
        self._answered_now: list[int] = []  # lockstep: vehicles whose answer to this tick came
        # in since the loop last looked (it steps them at once, backend.vehicle_steps)
        self.early_step = bool(scenario.sitl.early_step)
        self.stop_signal: int | None = None
        # The mavlink_bridge router: vehicle links receive the other vehicles' DEBUG_FLOAT_ARRAY
        # (neighbour states "NBR", telemetry "FORM") and what a GCS sends them; GCS outputs receive
        # everything the firmwares send except the per-tick actuator answers.

        self.router = Router()
        for s_, ln in zip(self.sysids, self.links):
            self.router.add_link(ln, name=f"vehicle{s_}", broadcast_msgids=VEHICLE_BROADCAST_MSGIDS)
        for k, ln in enumerate(self.gcs_links):
            self.router.add_link(ln, name=f"gcs{k}")
        self._handlers = [self._make_handler(i) for i in range(self.n)]
        self._gcs_handlers = [self._make_gcs_handler(k) for k in range(len(self.gcs_links))]
        # epoll straight (Linux): `selectors` builds a key object list per wake-up; here a
        # wake-up costs one poll and a dict look-up per ready fd, whatever N is.
        self._ep = select.epoll() if hasattr(select, "epoll") else None
        self._sel = None if self._ep is not None else selectors.DefaultSelector()
        self._fd_index: dict = {}
        for i, ln in enumerate(self.links):
            self._watch(i, ln.fds())
        # A tcpin GCS output's fds change as clients come and go: re-registered after its polls.
        self._gcs_fds: dict = {}  # k → (fd_generation, fds) of the tcpin GCS links
        for k, ln in enumerate(self.gcs_links):
            self._watch(self.n + k, ln.fds())
            if ln.kind == "tcpin":
                self._gcs_fds[k] = (ln.fd_generation, ln.fds())

    def _watch(self, i: int, fds) -> None:
        for fd in fds:
            self._fd_index[fd] = i
            if self._ep is not None:
                self._ep.register(fd, select.EPOLLIN)
            else:
                self._sel.register(fd, selectors.EVENT_READ, i)

    def _poll_gcs(self, k: int) -> None:
        ln = self.gcs_links[k]
        ln.poll(self._gcs_handlers[k])
        if k in self._gcs_fds and self._gcs_fds[k][0] != ln.fd_generation:
            # all re-registered: a closed client's fd number may be the next client's
            for fd in self._gcs_fds[k][1]:
                self._fd_index.pop(fd, None)
                try:
                    if self._ep is not None:
                        self._ep.unregister(fd)
                    else:
                        self._sel.unregister(fd)
                except (OSError, KeyError, ValueError):
                    pass  # closed: the kernel already dropped it
            self._watch(self.n + k, ln.fds())
            self._gcs_fds[k] = (ln.fd_generation, ln.fds())

    def _init_commands(self) -> None:
        """Before a vehicle's first answer its command is the trim (JSBSim) or level flight."""
        for i in range(self.n):
            self._trim_command(i)

    def _trim_command(self, i: int) -> None:
        """Vehicle i's command to its trim: surfaces and throttle as trimmed (JSBSim), or wings
        level at its initial flight-path angle, its airspeed held (kinematic)."""
        c = self.commands[i]
        trim = getattr(self.backend, "trim_cmd", None)
        if trim is not None:
            c.aileron, c.elevator, c.throttle, c.rudder = (float(x) for x in trim[i])
        c.phi_c_rad = 0.0
        c.gamma_c_rad = float(self.scenario.vehicles[i].gamma_rad)
        c.airspeed_c_m_s = 0.0
        c.time_usec = -1

    # -- message handling ---------------------------------------------------------------------
    def _make_handler(self, i: int):
        cmd = self.commands[i]
        sysid = self.sysids[i]
        link = self.links[i]
        router = self.router
        gate = self.gate
        lockstep = self.pacing == "lockstep"
        answered = self._answered_now

        def handler(msg, obj) -> None:
            mid = msg.get_msgId()
            if mid == _MSG_HIL_ACTUATOR_CONTROLS:
                self._act_delivered[i] += 1
                if obj.sysid != sysid:
                    self.foreign_answers[i] += 1
                    return
                if lockstep:
                    if not gate.answer(i, obj.time_usec):
                        return
                    answered.append(i)  # its first answer: the command of this tick is final
                elif obj.time_usec < cmd.time_usec or obj.time_usec > self.backend.time_usec:
                    return  # realtime: keep the newest answer to a state already sent
                cmd.time_usec = obj.time_usec
                cmd.lockstep = obj.lockstep
                cmd.armed = obj.armed
                cmd.aileron = obj.aileron
                cmd.elevator = obj.elevator
                cmd.throttle = obj.throttle
                cmd.rudder = obj.rudder
                cmd.phi_c_rad = obj.phi_c_rad
                cmd.gamma_c_rad = obj.gamma_c_rad
                cmd.airspeed_c_m_s = obj.airspeed_c_m_s
                cmd.pwm_us[:] = obj.pwm_us
                self.answers[i] += 1
                self.last_answer_ns[i] = self.clock_ns()
                return
            if mid == _MSG_HEARTBEAT and not self.heard[i]:
                if msg.get_srcSystem() == sysid:
                    self.heard[i] = True
                else:
                    log.warning("port of vehicle %d: heartbeat from system %d ignored",
                                sysid, msg.get_srcSystem())
            if mid in _NO_FORWARD:
                return  # the lockstep answers stay here (each firmware's own tlog has them)
            self.forwarded += router.route(link, msg)

        return handler

    def _make_gcs_handler(self, k: int):
        link = self.gcs_links[k]
        router = self.router

        def handler(msg, obj) -> None:
            self.forwarded += router.route(link, msg)

        return handler

    def poll_all(self) -> None:
        """Drain every link (start-up and tests; the loops use `poll_ready`)."""
        for i in range(self.n):
            self._poll_vehicle(i)
        for k in range(len(self.gcs_links)):
            self._poll_gcs(k)

    def poll_ready(self, timeout_s: float, max_datagrams: int = 4096) -> None:
        """Wait up to timeout_s for input, then drain only the links that have some: the cost
        per wake-up is that of the ready links, not of all N (no scanning). `max_datagrams` = 1
        (the lockstep wait): read one datagram per ready vehicle link and let the (level-
        triggered) selector report what is left, which saves the read that finds a socket empty."""
        n = self.n
        if self._ep is not None:
            idx = self._fd_index
            ready = [idx[fd] for fd, _ in self._ep.poll(max(0.0, timeout_s))]
        else:
            ready = [key.data for key, _ in self._sel.select(max(0.0, timeout_s))]
        for k in ready:
            if k < n:
                self._poll_vehicle(k, max_datagrams)
            else:
                self._poll_gcs(k - n)

    def _poll_vehicle(self, i: int, max_datagrams: int = 4096) -> None:
        ln = self.links[i]
        ln.poll(self._handlers[i], max_datagrams)
        # Actuator messages the link refused (NaN, out of range) are answers all the same:
        # counted as rejected, the vehicle keeps its last good command.
        seen = ln.counters.in_by_type.get("HIL_ACTUATOR_CONTROLS", 0)
        if seen != self._act_seen[i]:
            dropped = (seen - self._act_seen[i]) - (self._act_delivered[i] - self._act_ok[i])
            self._act_seen[i] = seen
            self._act_ok[i] = self._act_delivered[i]
            if dropped > 0:
                self._rejected(i, dropped)

    def _rejected(self, i: int, dropped: int) -> None:
        self.rejected_answers[i] += dropped
        if self.rejected_answers[i] == dropped:
            log.warning("vehicle %d: actuator message with non-finite or out-of-range values "
                        "rejected (last command held; further ones counted)", self.sysids[i])
        if self.pacing == "lockstep":
            self.gate.accept_held(i)
        self.last_answer_ns[i] = self.clock_ns()

    def flush_all(self) -> None:
        for ln in self.links:
            ln.flush()
        self.flush_gcs()

    def flush_gcs(self) -> None:
        for ln in self.gcs_links:
            ln.flush()

    # -- start -------------------------------------------------------------------------------------
    def wait_heartbeats(self, timeout_s: float = 0.0) -> None:
        """Block until every vehicle's firmware sent a HEARTBEAT (timeout 0: wait for ever)."""
        t_end = time.monotonic() + timeout_s if timeout_s > 0 else math.inf
        last_note = time.monotonic()
        while not all(self.heard):
            if self.stop_signal is not None:
                return
            now = time.monotonic()
            if now > t_end:
                missing = [s for s, h in zip(self.sysids, self.heard) if not h]
                raise UserError(f"no HEARTBEAT from vehicle(s) {', '.join(map(str, missing))} "
                                f"within {timeout_s:g} s")
            if now - last_note > 10.0:
                missing = [s for s, h in zip(self.sysids, self.heard) if not h]
                log.info("waiting for the HEARTBEAT of vehicle(s) %s", missing)
                last_note = now
            self.poll_ready(min(0.1, t_end - now))
            self.flush_all()

    # -- the loop -----------------------------------------------------------------------------
    def _send_states(self) -> None:
        for i in range(self.n):
            self._send_state(i)
        self.flush_gcs()

    def _send_state(self, i: int) -> None:
        st = self.states[i]
        self.backend.write_state(i, st)
        # Sent with the forwarded frames queued ahead of it on this link, in one datagram.
        self.links[i].send_state(st)

    def _record(self, tick: int) -> None:
        if self.truth is not None:
            self.truth.record(tick, self.backend.time_usec, self.backend.truth)

    def _timeout(self, i: int, waited_ms: float) -> bool:
        """Vehicle i is overdue: report it; returns True when the flight must stop."""
        self.timeouts[i] += 1
        if not self._reported[i]:
            log.warning("vehicle %d did not answer within %d ms (t = %.3f s): %s", self.sysids[i],
                        self.timeout_ms, self.backend.time_usec / 1e6,
                        _TIMEOUT_ACTION[self.on_timeout])
            self._reported[i] = True
        if self.on_timeout == "trim":
            # What a Pixhawk's IO co-processor does when the FMU stops updating it: its failsafe
            # outputs, here the trim, instead of whatever deflection the servos last had (a held
            # aileron can roll the aircraft over).
            self._trim_command(i)
        return self.on_timeout == "stop"

    def run(self) -> SimResult:
        t_wall0 = time.perf_counter()
        t_cpu0 = time.process_time()
        tick = 0
        self._record(0)
        try:
            if self.pacing == "lockstep":
                status, reason, tick = self._run_lockstep()
            else:
                set_timer_slack_ns(TIMER_SLACK_NS)
                status, reason, tick = self._run_realtime()
        finally:
            self.flush_all()
        wall = time.perf_counter() - t_wall0
        return SimResult(status, reason, tick, self.backend.time_usec, wall, self.counters(),
                         time.process_time() - t_cpu0)

    def _stop_status(self):
        if self.stop_signal == signal.SIGTERM:
            return EXIT_SIGTERM, "stopped by SIGTERM"
        return EXIT_SIGINT, "stopped by SIGINT"

    def _run_lockstep(self):
        """The lockstep loop: wait for every vehicle's answer to the tick's state, step, send the
        next states; returns (exit code, reason, ticks flown)."""
        # Step each vehicle as soon as its own answer is in (a backend whose vehicles share
        # nothing inside a step; JSBSim): the step leaves the tick's critical path but for the
        # vehicle that answers last. Only an answer the gate took as the tick's first is final;
        # a held command (rejected, lost) can still be replaced by a late good answer, so those
        # vehicles are stepped when the tick is complete, as every vehicle was before.
        split = self.backend.vehicle_steps and self.early_step
        gate, answered_now = self.gate, self._answered_now
        stepped = [False] * self.n
        tick = 0
        self._send_states()
        self._open_tick(split)
        # Retransmission (a lost state or answer must not stall the fleet for the vehicle
        # timeout): every `sitl.retransmit_ms` of wall time without a complete tick, the tick's
        # state is sent again to each vehicle that has not answered it. The firmware answers a
        # state it has already answered with its cached answer, without stepping again
        # (idempotent), so the flight stays deterministic; the vehicle timeout still catches a
        # dead firmware.
        retransmit_ns = self.retransmit_ms * 1_000_000
        keepalive_ns = self.keepalive_ms * 1_000_000
        sent_ns = kept_ns = self.clock_ns()
        while True:
            if split and answered_now:
                self._step_answered(stepped)
            if gate.complete:
                if gate.all_lost:
                    # Nobody is waited for, so the loop does not wait on the links: read them
                    # anyway, or no vehicle is ever heard again (each flew to the end on its
                    # held or trim command after a 300 ms stall of a CI machine, 2026-12-25).
                    self.poll_ready(0.0)
                tick += 1
                end = self._complete_tick(tick, split, stepped)
                if end is not None:
                    return (*end, tick)
                sent_ns = kept_ns = gate.opened_ns
                continue
            if self.stop_signal is not None:
                return (*self._stop_status(), tick)
            if gate.overdue():
                end = self._overdue()
                if end is not None:
                    return (*end, tick)
                continue
            now = self.clock_ns()
            if now - sent_ns >= retransmit_ns:
                self._resend_state(gate, answered=False)
                sent_ns = now
            if now - kept_ns >= keepalive_ns:
                self._resend_state(gate, answered=True)
                kept_ns = now
            self.flush_gcs()  # vehicle links: the forwarded frames leave with the next state
            remaining_ns = min(gate.timeout_ns - (now - gate.opened_ns),
                               sent_ns + retransmit_ns - now, kept_ns + keepalive_ns - now)
            self.poll_ready(min(0.05, max(0, remaining_ns) / 1e9), 1)

    def _open_tick(self, split: bool) -> None:
        """The gate opens on the states just sent; an early-stepping backend begins the step."""
        self.gate.begin(self.backend.time_usec)
        self._answered_now.clear()
        if split:
            self.backend.begin_step(self.tick_us)

    def _complete_tick(self, tick: int, split: bool, stepped: list) -> tuple | None:
        """Every answer is in: step every vehicle, then send every state (measured 2x faster
        than sending each state as soon as its vehicle is stepped: fewer wake-ups and context
        switches on both sides; the last tick sends nothing), record tick `tick`, open the next.
        Returns (exit code, reason) when the flight ends here, else None."""
        backend = self.backend
        last = backend.time_usec + self.tick_us >= self.end_usec
        if split:
            self._step_the_rest(stepped)
        else:
            backend.step(self.tick_us, self.commands)
        if not last:
            if self.speed_factor > 0.0:
                self._cap_speed(backend.time_usec)
            if self._pauses_us and backend.time_usec >= self._pauses_us[-1]:
                self._pause(backend.time_usec)
            send_state = self._send_state
            for i in range(self.n):
                send_state(i)
        self._record(tick)
        if backend.fault is not None:
            return EXIT_FAULT, backend.fault
        if last:
            return EXIT_DONE, "end of scenario"
        self.flush_gcs()
        self._open_tick(split)
        if self.stop_signal is not None:
            return self._stop_status()
        return None

    def _pause(self, time_usec: int) -> None:
        """`--pause-at`: stop this process (SIGSTOP) before the states of `time_usec` are sent.
        The GCS outputs get what is queued for them first, so a ground station sees the flight
        up to the pause. After SIGCONT the tick goes on as any stalled one (the speed cap counts
        from the resumption; the vehicle timeout from the states sent then)."""
        while self._pauses_us and time_usec >= self._pauses_us[-1]:
            self._pauses_us.pop()
        self.pauses += 1
        self.flush_gcs()
        log.warning("paused at t = %.3f s before its states (SIGSTOP); SIGCONT resumes",
                    time_usec / 1e6)  # a logging stream handler flushes each line
        os.kill(os.getpid(), signal.SIGSTOP)
        log.warning("resumed at t = %.3f s", time_usec / 1e6)

    def _cap_speed(self, time_usec: int) -> None:
        """`speed_factor`: hold the next states until the wall clock since the first state has
        reached (time_usec − its time) / speed_factor. A tick that is already late is not
        waited for, and the lateness is not made up by flying faster afterwards than the cap."""
        now = self.clock_ns()
        if self._pace_origin is None:
            self._pace_origin = (now, time_usec - self.tick_us)
        wall0_ns, t0_usec = self._pace_origin
        wait_ns = wall0_ns + (time_usec - t0_usec) * 1000.0 / self.speed_factor - now
        if wait_ns > 0:
            time.sleep(wait_ns / 1e9)
        else:  # late (a slow tick, a stall, SIGSTOP): the cap counts from here
            self._pace_origin = (now, time_usec)

    def _overdue(self) -> tuple | None:
        """Some vehicle is past the vehicle timeout. Drain the sockets before blaming anyone:
        when the simulator itself stalled (descheduled under load, SIGSTOP) the answers are
        waiting in the buffers, and the wall clock has run past the timeout without any vehicle
        being late. Returns (exit code, reason) when the flight must stop, else None."""
        gate = self.gate
        self.poll_ready(0.0)
        if gate.complete:
            return None
        for i in gate.overdue():
            if self._timeout(i, self.timeout_ms):
                return (EXIT_FAULT, f"vehicle {self.sysids[i]} did not answer within "
                        f"{self.timeout_ms} ms at t = {self.backend.time_usec / 1e6:.3f} s")
            gate.mark_lost(i)
        return None

    def _step_answered(self, stepped: list) -> None:
        """Step the vehicles whose answer to this tick has come since the loop last looked."""
        backend, commands = self.backend, self.commands
        for i in self._answered_now:
            backend.step_vehicle(i, commands[i])
            stepped[i] = True
        self._answered_now.clear()

    def _step_the_rest(self, stepped: list) -> None:
        """The tick is complete: step the vehicles not stepped yet (held commands), finish."""
        backend, commands = self.backend, self.commands
        for i in range(self.n):
            if not stepped[i]:
                backend.step_vehicle(i, commands[i])
            stepped[i] = False
        backend.finish_step()

    def _resend_state(self, gate, *, answered: bool) -> None:
        """The current tick's state again: to each vehicle that has not answered it (a
        retransmission, counted in `retransmits`), or to each that has, but one given up as lost
        (a keepalive, counted in `keepalives`: the simulator is alive, waiting for another)."""
        counts = self.keepalives if answered else self.retransmits
        for i in range(self.n):
            if gate.answered[i] == answered and not gate.lost[i]:
                self.links[i].send_state(self.states[i])
                counts[i] += 1

    def _run_realtime(self):
        backend, pacer, tick_us = self.backend, self.pacer, self.tick_us
        commands = self.commands
        timeout_ns = self.timeout_ms * 1_000_000
        tick = 0
        pacer.start()
        now = self.clock_ns()
        self.last_answer_ns = [now] * self.n
        pacer.mark(0)
        self._send_states()
        while True:
            # Wait for the next deadline: block on the sockets until ~1 ms before it (epoll has
            # ms resolution), then sleep the rest precisely (timer slack set to 1 µs).
            k = tick + 1
            while True:
                rem = pacer.remaining_ns(k)
                if rem <= 0:
                    break
                if rem > 1_500_000:
                    self.poll_ready((rem - 1_200_000) / 1e9)
                    self.flush_all()
                else:
                    time.sleep(rem / 1e9)
            pacer.mark(k)
            self.poll_ready(0.0)
            last = backend.time_usec + tick_us >= self.end_usec
            backend.step(tick_us, commands)
            if not last:
                for i in range(self.n):
                    self._send_state(i)
            tick = k
            self._record(tick)
            if backend.fault is not None:
                return EXIT_FAULT, backend.fault, tick
            if backend.time_usec >= self.end_usec:
                return EXIT_DONE, "end of scenario", tick
            if self.stop_signal is not None:
                return (*self._stop_status(), tick)
            now = self.clock_ns()
            for i in range(self.n):
                if now - self.last_answer_ns[i] > timeout_ns:
                    if self._timeout(i, (now - self.last_answer_ns[i]) / 1e6):
                        return (EXIT_FAULT, f"vehicle {self.sysids[i]} did not answer within "
                                f"{self.timeout_ms} ms at t = {backend.time_usec / 1e6:.3f} s",
                                tick)
                    self.last_answer_ns[i] = now  # report again only after another timeout
            self.flush_gcs()

    # -- report ----------------------------------------------------------------------------------
    def counters(self) -> dict:
        per = {}
        bc = self.backend.counters()
        guard = bc.get("commands", {})
        for i, s in enumerate(self.sysids):
            g = guard.get(str(s), {})
            per[str(s)] = {
                "answers": self.answers[i],
                "rejected_messages": self.rejected_answers[i],
                "rejected_values": g.get("rejected", 0),
                "clamped_values": g.get("clamped", 0),
                "stale_answers": self.gate.stale[i],
                "foreign_answers": self.foreign_answers[i],
                "timeouts": self.timeouts[i],
                "retransmits": self.retransmits[i],
                "keepalives": self.keepalives[i],
                "duplicate_answers": self.gate.duplicates[i],
                # Every link counter (a superset of dropped / msgs_in / msgs_out): CRC, parse and
                # truncation errors too, so a test can account for every rejected input.
                "link": self.links[i].counters.as_dict(),
            }
        out = {"pacing": self.pacing, "backend": self.backend.name, "vehicles": per,
               "forwarded": self.forwarded, "pauses": self.pauses,
               "gcs_links": [ln.counters.as_dict() for ln in self.gcs_links]}
        if self.pacing == "realtime":
            out["realtime"] = self.pacer.summary()
        for k, v in bc.items():
            if k != "commands":
                out[k] = v
        return out

    def close(self) -> None:
        (self._ep or self._sel).close()
        self.router.close()
        for ln in self.links + self.gcs_links:
            ln.close()


# ---------------------------------------------------------------------------------------------
# the process
# ---------------------------------------------------------------------------------------------

def open_links(scenario, *, base_port: int, host: str = "127.0.0.1", tlog_dir: Path | None = None,
               gcs_urls: Sequence[str] = ()):
    """One udpin link per vehicle at host:(base_port + i) (0: any free port), plus GCS outputs."""

    links, gcs = [], []
    try:
        for i, v in enumerate(scenario.vehicles):
            port = 0 if base_port == 0 else base_port + i
            if port > 65535:
                raise UserError(f"port {port} for vehicle {v.sysid} is above 65535 "
                                f"(--base-port {base_port} with {scenario.n_vehicles} vehicles)")
            tlog = None if tlog_dir is None else Path(tlog_dir) / f"sim-vehicle{v.sysid}.tlog"
            try:
                # Only vehicle v's firmware talks on its link: frames of other system ids are
                # dropped and counted (`unknown_sender`) and cannot take the link's peer over.
                links.append(open_link(f"udpin:{host}:{port}", sysid=v.sysid, compid=SIM_COMPID,
                                       tlog_path=tlog, allowed_sysids=(v.sysid,)))
            except UserError as exc:
                raise UserError(f"vehicle {v.sysid}: cannot open its simulator link on "
                                f"{host}:{port}: {exc}") from None
        for k, url in enumerate(gcs_urls):
            tlog = None if tlog_dir is None else Path(tlog_dir) / f"sim-gcs{k}.tlog"
            gcs.append(open_link(url, sysid=GCS_SYSID, compid=SIM_COMPID, tlog_path=tlog))
    except BaseException:
        for ln in links + gcs:
            ln.close()
        raise
    return links, gcs


def write_ports_file(path: Path, sysids: Sequence[int], links: Sequence) -> None:
    write_json_atomic(path, {"vehicles": {str(s): ln.local_port for s, ln in zip(sysids, links)}})


def _flight_meta(scenario, backend, pacing: str, status: int, reason: str, **more) -> dict:
    """The truth's and the summary's metadata: which flight, how it ended, then `more`."""
    return {"scenario": scenario.scenario.name, "path": scenario.path, "backend": backend.name,
            "pacing": pacing, "status": status, "reason": reason, **more}


def _save_truth_of_broken_flight(truth, truth_path, backend, scenario, pacing) -> None:
    """The flight ended on an exception (which goes on up): the ground truth recorded until then
    is still written, marked as such, so that the flight's folder keeps what it flew. A failure
    to write it is logged, not raised: the exception that ended the flight is the one to see."""
    meta = _flight_meta(scenario, backend, pacing, 1, "the simulator stopped on an error",
                        ticks=truth.count * truth.every)
    try:
        truth.save(truth_path, backend.sysids, meta)
    except UserError as exc:
        log.error("%s", exc)


def run_sim(scenario, *, backend_name: str | None = None, pacing: str = "lockstep",
            base_port: int | None = None, ports_file: Path | None = None,
            gcs_urls: Sequence[str] = (), truth_path: Path | None = None, truth_every: int = 1,
            tlog_dir: Path | None = None, duration_s: float | None = None,
            connect_timeout_s: float = 0.0, summary_path: Path | None = None,
            started_path: Path | None = None, speed_factor: float = 0.0,
            pause_at_s: Sequence[float] = ()) -> SimResult:
    """The whole process: backend, links, heartbeats, loop, files. Returns the result.

    `speed_factor`: lockstep at most that many times real time (0: as fast as it can).
    `pause_at_s`: lockstep flight times at which the process stops itself (SIGSTOP) until SIGCONT.
    `started_path`: written (`{"flying": true}`) once every vehicle's HEARTBEAT has been heard,
    before the first state goes out: from then on a firmware that dies is one vehicle that stops
    answering (the simulator flies it on `sitl.on_timeout`), not a flight that never began."""
    check_speed_factor(speed_factor, pacing)  # before anything is opened
    check_pause_at(pause_at_s, pacing)  # and again against the flight's end, once known
    for path, what in ((ports_file, "--ports-file"), (started_path, "--started-file"),
                       (summary_path, "--summary"), (truth_path, "--truth")):
        if path is not None:
            check_folder(Path(path).parent, f"{what} {path}")
    if tlog_dir is not None:
        check_folder(Path(tlog_dir), "--tlog-dir")
    rx_kernel.warm_up_once()  # the datagram scan loaded before the first answer arrives
    tx_kernel.warm_up_once()  # and the state's frames before the first state is sent
    backend = make_backend(scenario, backend_name)
    backend.reset()
    base = scenario.sitl.base_port if base_port is None else base_port
    end_usec = (scenario.n_ticks * scenario.scenario.tick_us if duration_s is None
                else int(round(duration_s * 1e6)) // backend.tick_us * backend.tick_us)
    if end_usec <= 0:
        raise UserError(f"duration {duration_s} s is shorter than one tick")
    check_pause_at(pause_at_s, pacing, end_usec)
    truth = (TruthRecorder(backend.n, end_usec // backend.tick_us, truth_every)
             if truth_path is not None else None)
    links, gcs = open_links(scenario, base_port=base, tlog_dir=tlog_dir, gcs_urls=gcs_urls)
    sim = Simulator(scenario, backend, links, pacing=pacing, gcs_links=gcs, end_usec=end_usec,
                    truth=truth, speed_factor=speed_factor, pause_at_s=pause_at_s)

    def on_signal(signum, frame):
        sim.stop_signal = signum

    # The handlers stay until the files are written: a second SIGINT or a SIGTERM that comes
    # while the tlogs close and the truth is written (seconds on a loaded machine) must not cut
    # them short. SIGKILL still stops it at once.
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = _fly_then_close(sim, scenario, backend, links, pacing, truth, truth_path,
                                 ports_file, started_path, connect_timeout_s)
        meta = _flight_meta(scenario, backend, pacing, result.status, result.reason,
                            ticks=result.ticks, time_usec=result.time_usec, wall_s=result.wall_s,
                            cpu_s=result.cpu_s,
                            # simulated seconds over the wall seconds of the simulator's run,
                            # first tick to last
                            real_time_factor=round(result.realtime_factor, 3),
                            counters=result.counters)
        if truth is not None:
            truth.save(truth_path, backend.sysids, meta)
        if summary_path is not None:
            Path(summary_path).write_text(json.dumps(meta, indent=1, default=str))
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return result


def _fly_then_close(sim, scenario, backend, links, pacing, truth, truth_path, ports_file,
                    started_path, connect_timeout_s) -> SimResult:
    """Wait for the heartbeats, fly, close every link; a flight that ends on an exception still
    writes the ground truth it recorded."""
    result = None
    try:
        if ports_file is not None:
            write_ports_file(ports_file, backend.sysids, links)
        log.info("simulator: %d vehicles (%s, %s) on ports %s; waiting for heartbeats",
                 backend.n, backend.name, pacing, [ln.local_port for ln in links])
        sim.wait_heartbeats(connect_timeout_s)
        if started_path is not None and sim.stop_signal is None:
            write_json_atomic(started_path, {"flying": True})
        if sim.stop_signal is not None:
            status, reason = sim._stop_status()
            result = SimResult(status, reason + " (before the flight)", 0, 0, 0.0, sim.counters())
        else:
            result = sim.run()
    finally:
        try:
            sim.close()
        finally:
            if result is None and truth is not None and truth.count:
                _save_truth_of_broken_flight(truth, truth_path, backend, scenario, pacing)
    return result
