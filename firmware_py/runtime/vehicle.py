"""One vehicle's firmware loop: receive → formation law → inner loop → send, every 2000 µs.

`VehicleLoop` knows nothing of pymavlink: it talks to `Port`s (see ports.py). A port delivers
decoded inputs by calling the loop's `on_*` methods from `port.poll(loop)` and offers `send_*`
methods for outputs. `mav_port.MavPort` is the real one on a `mavlink_bridge` link; the unit tests
use a fake port and a fake clock, which makes every tick deterministic.

Tick (one `tick(time_usec)`):
  rx     drain every port (states, neighbours, parameters, commands); apply queued parameter sets
  law    formation law (`FormationController.update`) on the last good state and the neighbours
  inner  inner loop: φ_c, γ_c → aileron, elevator, throttle, rudder, PWM
  tx     NeighbourState, then the ActuatorCommand answering the state (the lockstep token)
  gcs    rate-limited: HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, ATTITUDE, GLOBAL_POSITION_INT and the
         FORM telemetry at FW_TELEM_HZ (or the GCS's intervals), perf NAMED_VALUE_FLOATs 1 Hz,
         queued PARAM_VALUEs, HOME_POSITION when it changes (the GCS protocol: gcs_protocol.py)
Each stage is timed into a `PerfCounter` against its budget (budgets.py); the whole tick too.

Pacing: `run_lockstep` ticks once per simulator state (the state's `time_usec` is the clock);
real time ticks on absolute 2 ms deadlines of the firmware's own clock (both driven by
`runtime/app.py`'s `Host`: `lockstep_step` and `Host.realtime_pass`). In both, 200 ms
without a good state is the failsafe (failsafe.py), during which the loop keeps ticking on its
own clock so that the vehicle is still commanded and the GCS still hears it.

The loop never raises on input: a non-finite state is rejected and counted (the last good state
is used), a bad parameter is refused, an unknown command is answered UNSUPPORTED, and an exception
inside the law is caught, counted in `errors` and answered with the failsafe command.
"""
from __future__ import annotations

import math
import sys
from typing import Any, Sequence

import numpy as np

from firmware_py.base.constants import CONTROLLER_KINDS
from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)
from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.core.graph import SwitchingGraph
from firmware_py.core.inner_loop import InnerLoop, InnerLoopOutput
from firmware_py.core.params import PARAMS, param_defaults
from firmware_py.runtime import ports as P
from firmware_py.runtime.budgets import scaled_budgets
from firmware_py.runtime.counters import CounterRegistry, LoopCounters
from firmware_py.runtime.failsafe import Failsafe
from firmware_py.runtime.gc_policy import GcPolicy
from firmware_py.runtime.gcs_protocol import GcsProtocol
from firmware_py.runtime.intake import StateIntake
from firmware_py.runtime.neighbours import NeighbourGraph
from firmware_py.runtime.param_store import ParamStore
from firmware_py.runtime.perf import PerfCounter
from firmware_py.runtime.scheduler import Scheduler
from firmware_py.runtime.tracking import TrackingStats

STAGES = ("rx", "law", "inner", "tx", "gcs")
# What `lockstep_step` did.
STEP_NONE, STEP_TICK, STEP_REANSWER, STEP_TIMER = 0, 1, 2, 3
# SYS_STATUS errors_count1: the inputs this firmware refused (its own and its neighbours').
SYS_STATUS_ERROR_COUNTERS = ("rejected_states", "neighbours_rejected")
PARAMS_PER_TICK = 4  # PARAM_VALUEs streamed per tick after a PARAM_REQUEST_LIST
# A state whose time_usec is more than one tick after the law's last step (states skipped: real
# time under load, or lost) is integrated in sub-steps of at most one tick, holding the newest
# inputs, so that θ and the learning states follow time_usec without one explicit step over the
# whole gap (k3 = 100 /s makes a step of ≳ 20 ms unstable: measured, a realtime flight whose
# firmware missed 94 states in one gap oscillated in θ up to 1.5 km of error). At most this many
# sub-steps per state (bounds the catch-up compute); a longer gap is split into equal steps.
MAX_SUBSTEPS = 64


class VehicleLoop:
    def __init__(self, scenario, sysid: int, clock, *, sim_port=None, gcs_ports: Sequence = (),
                 pacing: str = "lockstep", gc_mode: str = "slack", controller=None,
                 controller_out=None, log=None, report_lines=None) -> None:
        sysids = [v.sysid for v in scenario.vehicles]
        if sysid not in sysids:
            raise ValueError(f"system id {sysid} is not a vehicle of the scenario "
                             f"(its vehicles: {', '.join(map(str, sysids))})")
        if pacing not in ("lockstep", "realtime"):
            raise ValueError(f"pacing must be lockstep or realtime, got {pacing!r}")
        self.scenario = scenario
        self.sysid = sysid
        self.index = sysids.index(sysid)
        self.n = len(sysids)
        self.clock = clock
        self.pacing = pacing
        self.tick_us = int(scenario.scenario.tick_us)
        # Extra lines for the perf report from the layer above (the firmware command adds the
        # Pixhawk-fit estimate, tools/analysis/pixhawk_fit.py): a callable, asked per report.
        self.report_lines = report_lines
        self.log = log or (lambda text: print(f"[firmware {sysid}] {text}", file=sys.stderr))
        vehicle = scenario.vehicles[self.index]

        # Parameters (frozen between ticks) and the objects they feed.
        self.params = param_defaults(scenario, sysid)
        self.store = ParamStore(self.params)
        kind = CONTROLLER_KINDS[self.params.FORM_KIND]
        if controller is None:
            controller = FormationController(scenario, self.index, kind)
            controller_out = ControlOutput()
        self.controller = controller
        self.cout = controller_out
        self.kind = kind
        self.graph = SwitchingGraph(scenario.graph, self.n)
        self.jsbsim = scenario.scenario.backend == "jsbsim"
        # The kinematic backend holds an airspeed command only when its scenario asks for it
        # (sitl.kinematic_airspeed_tau_s > 0); otherwise controls[6] stays 0, as before.
        self.kinematic_airspeed = (not self.jsbsim
                                   and float(scenario.sitl.kinematic_airspeed_tau_s) > 0.0)
        self.inner = InnerLoop.of_vehicle(scenario, self.index)
        self.airspeed_ref_m_s = float(vehicle.airspeed_m_s)
        self.iout = InnerLoopOutput()
        self.neighbours = NeighbourGraph(sysids, self.index, self.params.FW_NBR_TMO_MS * 1000,
                                         strict=pacing == "lockstep")
        self.failsafe = Failsafe(self.params.FW_FS_TMO_MS * 1000)
        self.scheduler = Scheduler(clock, self.tick_us)
        self.gc = GcPolicy(gc_mode)

        self._allocate(sysid, pacing)
        self.sim_port = sim_port
        self.gcs_ports = list(gcs_ports)
        self.ports = ([sim_port] if sim_port is not None else []) + self.gcs_ports
        self.telemetry_ports = self.ports  # the simulator's router forwards to its GCS outputs

        self.armed = True  # the scenarios start airborne
        self.started = False
        self.ticks = 0
        self.last_error = ""
        self.param_queue: list[tuple[Any, int]] = []  # (port, index) PARAM_VALUEs to stream
        self.tracking = TrackingStats(int(round(scenario.scenario.transient_s * 1e6)))
        self.stop = False
        self._last_tick_usec = -1
        # Own-clock due times (µs) of the rate-limited GCS messages, in the order they are tried.
        self._due_us = {"heartbeat": 0, "sys_status": 0, "perf": 0, "attitude": 0,
                        "position": 0, "telemetry": 0}
        self.last_tick_ns = 0
        self._divergence_reported = False
        # Flying the formation law (False after the GCS mode LEAVE; failsafe is apart, in
        # `failsafe.active`). A neighbour state is the formation's only while this is True.
        self.in_formation = True
        # The formation contract (issue 12, docs/controller.md "Leaving the formation"): the NBR
        # `valid` flag is `flies_formation()`; a False → True edge asks the law to rejoin where
        # the vehicle is. The neighbours' θ_j go to a law whose coordination is on.
        self._sync_on = bool(getattr(getattr(self.controller, "sync", None), "enabled", False))
        self._law_ok = True
        self._published_valid = True  # flies_formation() at the last NBR sent
        self.formation_groups = 1  # connected groups of the formation as this vehicle sees it
        # what the last split count was computed from (_report_split recounts only on a change)
        self._split_dropouts = self._split_returns = self._split_topology = -1
        self._split_own_in = False
        # told once: a restarted simulator; this vehicle joining (_report_joining)
        self._sim_restart_told = self._joining_told = False
        self.gcs_protocol = GcsProtocol(self)  # modes, rates, home, requests: gcs_protocol.py
        self.counters = self._register_counters()

    def _allocate(self, sysid: int, pacing: str) -> None:
        """Every buffer, message and counter of the tick, made once (nothing is made per tick)."""
        # inputs of the law
        self.own = np.zeros(6)
        self.nbr = np.zeros((self.n, 4, 3))
        self.nbr_valid = np.zeros(self.n, dtype=bool)
        self.adj_row = np.zeros(self.n)
        self.pub_row = np.zeros((4, 3))
        self.nbr_theta = np.zeros(self.n)  # the neighbours' θ_j (path-parameter coordination)

        # messages
        self.state = VehicleState(sysid)  # last good state
        self.count = LoopCounters()  # the loop's own counters (counters.py declares them)
        self.intake = StateIntake(sysid, pacing == "lockstep", self.count)
        self._law_usec = -1  # time_usec of the law's last step (sub-steps over gaps)
        # The law was passed over since its last step (failsafe, told to leave, no state): its
        # next step is a rejoin where the vehicle is, never an integration over the time out.
        self._law_skipped = False
        self._rejoin_asked_usec = -1  # the tick whose law step was asked to rejoin
        self.cmd = ActuatorCommand(sysid)
        self.cmd.lockstep = pacing == "lockstep"
        # The time of the scenario's last state: the simulator sends none after it (its last tick
        # is stepped unanswered), so once it is answered, silence is the flight's end, not a loss
        # of the simulator. A simulator flying longer sends states past it, and the failsafe
        # watches again; one flying shorter never sends it.
        self.final_state_usec = (self.scenario.n_ticks - 1) * self.tick_us
        self._end_reported = False
        self.nstate = NeighbourState(sysid)
        self.telem = FormationTelemetry(sysid)

        budgets = scaled_budgets(self.tick_us)
        self.perf = {name: PerfCounter(name, budgets[name]) for name in STAGES}
        self._stage_perf = tuple(self.perf[s] for s in STAGES)  # rx, law, inner, tx, gcs
        self.perf_tick = PerfCounter("tick", self.tick_us, keep_history=True)
        self.perf_gc = PerfCounter("gc", budgets["gcs"])

    def _register_counters(self) -> CounterRegistry:
        """Every counter of this firmware, in report order (the loop's own, then its parts')."""
        reg = CounterRegistry()
        reg.register("ticks", lambda: self.ticks, "ticks run")
        reg.register("misses", lambda: self.misses, "deadline misses + compute misses")
        reg.register("deadline_misses", lambda: self.scheduler.misses,
                     "real time: ticks that ended after the next deadline")
        reg.register("skipped", lambda: self.scheduler.skipped,
                     "real time: deadlines skipped after a miss")
        reg.register("schedule_shifts", lambda: self.scheduler.shifts,
                     "real time: schedule moved half a tick off the states' arrival")
        reg.register_loop(self.count)
        nb, fs, st = self.neighbours, self.failsafe, self.store
        reg.register("neighbours_received", lambda: nb.received, "neighbour states received")
        reg.register("neighbours_rejected", lambda: nb.rejected,
                     "neighbour states rejected (non-finite, unknown sender)")
        reg.register("neighbour_dropouts", lambda: nb.dropouts, "neighbours timed out")
        reg.register("neighbour_returns", lambda: nb.returns, "neighbours back after a timeout")
        reg.register("failsafe_entries", lambda: fs.entries, "failsafe entries")
        reg.register("params_accepted", lambda: st.accepted, "PARAM_SETs accepted")
        reg.register("params_refused", lambda: st.refused, "PARAM_SETs refused")
        reg.register("gc_collections", lambda: self.gc.collections, "garbage collections run")
        reg.register("inner_rejected", lambda: self.inner.rejected_inputs,
                     "inner-loop inputs rejected (non-finite)")
        # the law's own guard counts (a test's stand-in controller that keeps none adds 0)
        reg.register("law_cross_capped",
                     lambda: getattr(self.controller, "cross_gain_capped", 0),
                     "ticks where (13)'s cross-coupling gain was capped (core/backstepping.py)")
        # MavPort's own counts (a port that keeps none, as the tests' fakes, adds 0)
        ports = self.ports
        reg.register("foreign_states", lambda: sum(getattr(p, "foreign_states", 0) for p in ports),
                     "simulator states of another system id: dropped")
        reg.register("ignored_messages", lambda: sum(getattr(p, "ignored", 0) for p in ports),
                     "messages of a kind this firmware does not use")
        return reg

    # ----------------------------------------------------------------------------- inputs
    # The intake's view for the drivers (Host, replay): is a state waiting, and which.
    @property
    def have_new_state(self) -> bool:
        return self.intake.have_new_state

    @property
    def rx_state(self) -> VehicleState:
        return self.intake.pending

    @property
    def resend_pending(self) -> bool:
        return self.intake.resend_pending

    def now_us(self) -> int:
        return self.clock.now_ns() // 1000

    def on_state(self, st: VehicleState, port=None) -> None:
        """A simulator state (a port decoded HIL_STATE_QUATERNION + LOCAL_POSITION_NED_COV).

        Only the newest state is used; the rules are intake.py's. In lockstep a state with the
        time of the last answered one is the simulator's retransmission: it asks for the cached
        answer again (`resend_pending`, see `reanswer`)."""
        self.intake.offer(st)
        back = self.intake.time_went_back_usec
        if back >= 0 and not self._sim_restart_told:
            # a simulator restarted mid-flight starts its time again: its states are refused
            # (older than the ones answered) and the GCS is told once (issue 12)
            self._sim_restart_told = True
            self._statustext(P.MAV_SEVERITY_CRITICAL,
                             f"state time {self.intake.answered_usec / 1e6:.0f}->"
                             f"{back / 1e6:.0f} s: sim restarted? refused"[:50])

    def on_neighbour(self, ns: NeighbourState, port=None) -> None:
        # Lockstep: a neighbour's age is simulator time (its tick's time_usec against ours), so
        # a simulator that stalls does not age anyone and the flight stays deterministic. Real
        # time: arrival on the own clock.
        self.neighbours.on_neighbour(ns, ns.time_usec if self.pacing == "lockstep"
                                     else self.now_us())

    def on_neighbour_rows(self, count: int, sysids, times_us, valid, rows) -> None:
        """`on_neighbour` of a datagram's NBR rows as the receive path's arrays
        (`NeighbourGraph.on_rows`): the same stamps, one clock read for them in real time."""
        self.neighbours.on_rows(count, sysids, times_us, valid, rows,
                                None if self.pacing == "lockstep" else self.now_us())

    def on_param_request_list(self, port) -> None:
        self.param_queue = [(port, i) for i in range(len(PARAMS))]

    def on_param_request_read(self, port, name: str, index: int) -> None:
        found = self.store.lookup(name, index)
        if found is None:
            self._statustext(P.MAV_SEVERITY_WARNING, f"param {name or index}: no such parameter",
                             port)
            return
        i, pname = found
        self._send_param(port, i)

    def on_param_set(self, port, name: str, value: float) -> None:
        ok, v, reason = self.store.request_set(name, value)
        if reason is not None and not ok and not math.isfinite(v):
            self._statustext(P.MAV_SEVERITY_WARNING, f"param set refused: {reason}", port)
            return
        if not ok:
            self._statustext(P.MAV_SEVERITY_WARNING, f"param set refused: {reason}", port)
        i = self.store.lookup(name, -1)[0]
        port.send_param_value(name, float(v), PARAMS[i].mav_type, len(PARAMS), i)

    def on_command_long(self, port, command: int, params: Sequence[float], target_system: int = 0,
                        src_sysid: int = 0, src_compid: int = 0) -> None:
        if target_system not in (0, self.sysid):
            return  # for another vehicle (the router broadcast it)
        if self.gcs_protocol.on_command_long(port, command, params, src_sysid, src_compid):
            return  # modes, message requests and intervals, home (gcs_protocol.py)
        result = P.MAV_RESULT_UNSUPPORTED
        if command == P.MAV_CMD_COMPONENT_ARM_DISARM:
            # param1 is 1 (arm) or 0 (disarm), as ArduPilot and PX4 read it; anything else
            # (NaN, ±inf, 0.5) is refused, not taken as a disarm
            if params[0] in (0.0, 1.0):
                arm = params[0] == 1.0
                if arm != self.armed:
                    self.armed = arm
                    self._statustext(P.MAV_SEVERITY_NOTICE, "armed" if arm else "disarmed")
                result = P.MAV_RESULT_ACCEPTED
            else:
                self._statustext(P.MAV_SEVERITY_WARNING,
                                 f"arm/disarm: param1 {params[0]:g} is not 0 or 1", port)
                result = P.MAV_RESULT_DENIED
        elif command == P.MAV_CMD_USER_1:
            for line in self.perf_report_lines():
                self._statustext(P.MAV_SEVERITY_INFO, line[:50], port)
            result = P.MAV_RESULT_ACCEPTED
        port.send_command_ack(command, result, src_sysid, src_compid)

    # ----------------------------------------------------------------------------- formation
    def set_in_formation(self, flag: bool, text: str | None = None) -> None:
        """Leave (False) or rejoin (True) the formation: the GCS mode LEAVE, or a law mode
        (gcs_protocol.py). Its NBR rows say `valid = False` while out (flies_formation); back
        in, the law is not caught up over the time out (no sub-steps): it rejoins."""
        flag = bool(flag)
        if flag == self.in_formation:
            return
        self.in_formation = flag  # back in: the law's next step rejoins (_law_skipped)
        self._statustext(P.MAV_SEVERITY_NOTICE, text or (
            "rejoining the formation" if flag else "left the formation (neighbour state invalid)"))

    def flies_formation(self, failsafe_active: bool) -> bool:
        """The formation contract (design.md): this vehicle's neighbour state is valid only while
        it is armed, not in failsafe, its law neither diverged nor failed, and it has not been
        told to leave."""
        return (not failsafe_active and self.armed and self.in_formation and self._law_ok
                and not getattr(self.cout, "diverged", False))

    def _counted_in_formation(self, flies: bool) -> bool:
        """Whether its neighbours count it (its NBR `valid`): it flies the formation and is not
        joining, i.e. a vehicle back but not yet in its slot (controller.rejoin_gate_m) flies the
        law and hears its neighbours, but they do not count it until it is there (core)."""
        return flies and not getattr(self.controller, "joining", False)

    # ----------------------------------------------------------------------------- params
    def _parameters_update(self) -> None:
        """The one place parameter values reach the objects that use them, between ticks (PX4's
        `parameters_update()`): after the store applied a set, every consumer takes the whole
        frozen snapshot through its own setter. ESN_RESERVOIR and SYSID_THISMAV are stored and
        take effect at the next start (declared `reboot`)."""
        p = self.params
        self.controller.apply_params(p)
        self.inner.apply_params(p)
        kind = CONTROLLER_KINDS[int(p.FORM_KIND)]
        if kind != self.kind:
            self.controller.set_kind(kind)
            self.kind = kind
            self._statustext(P.MAV_SEVERITY_NOTICE, f"controller: {kind}")
        self.neighbours.timeout_us = int(p.FW_NBR_TMO_MS) * 1000
        self.failsafe.timeout_us = int(p.FW_FS_TMO_MS) * 1000

    def _send_param(self, port, i: int) -> None:
        spec = PARAMS[i]
        port.send_param_value(spec.name, float(self.store.value_of(spec.name)), spec.mav_type,
                              len(PARAMS), i)

    # ----------------------------------------------------------------------------- outputs
    def _statustext(self, severity: int, text: str, port=None) -> None:
        targets = [port] if port is not None else self.telemetry_ports
        for p in targets:
            p.send_statustext(severity, text)
        if port is None:
            self.log(text)

    # ----------------------------------------------------------------------------- the tick
    def poll(self) -> None:
        for p in self.ports:
            p.poll(self)

    def poll_lockstep(self, sim_readable: bool) -> None:
        """The lockstep host's poll, before `lockstep_step`: the simulator's port is read only
        when the host's selector found it readable, and then one datagram (the simulator sends
        one per vehicle and tick and waits for its answer; a second one waiting keeps the
        level-triggered selector ready, so the next pass reads it). That saves the read that
        would only find the socket empty. Every other port is drained, as `poll` does."""
        sp = self.sim_port
        for p in self.ports:
            if p is not sp:
                p.poll(self)
            elif sim_readable:
                p.poll(self, 1)

    def tick(self, time_usec: int | None = None, timer: bool = False,
             polled_ns: int | None = None) -> None:
        """One tick. `time_usec`: the tick's time (lockstep: the state's); None in real time,
        where it is the newest state's time (the answer must name the state it used).
        `timer=True` (lockstep, no state this tick_us): only inputs, failsafe and GCS, plus the
        failsafe command when in failsafe; the law does not step on a state it already used.
        `polled_ns`: the clock's reading before the driver polled this tick's inputs itself (the
        lockstep host polls, then ticks), so that the rx stage and the tick count that receive
        path as they do when the tick polls (real time); the tick then does not poll again.
        None: the tick's own start, and the tick polls.

        The stages run in this order, each timed into its PerfCounter: rx, law, inner, tx, gcs."""
        clock = self.clock
        pr, pl, pi, pt, pg = self._stage_perf
        # each stage's time is recorded from the clock readings the tick takes anyway
        # (PerfCounter.record(t_end - t_begin): what begin/end would compute, two calls fewer)
        t0 = clock.now_ns() if polled_ns is None else polled_ns
        new_state = self._rx_stage(t0 // 1000, poll=polled_ns is None)
        if new_state and timer:
            # A state that arrived between the driver's poll and this timer tick's own poll (a
            # driver that gives no polled_ns, the replay; the lockstep host's tick does not poll):
            # answer it now (a timer tick would consume it unanswered, and the lockstep would
            # stall into the failsafe 200 ms later).
            timer = False
            time_usec = self.intake.pending.time_usec
        t1 = clock.now_ns()
        pr.record(t1 - t0)

        sim_time = self.state.time_usec if time_usec is None else time_usec
        fs = self.failsafe.active
        # Real time, no new state since the last tick (the simulator is late, or its state is
        # lost): the law and the inner loop are not stepped on the state they already used (their
        # integration follows the state's time_usec); the held answer is sent again, as a
        # flight controller keeps driving its outputs.
        hold = (time_usec is None and not new_state and not fs
                and self.intake.answered_usec >= 0 and self.failsafe.have_state)
        if hold:
            self.count.held_ticks += 1
        if timer and (not fs or self.pacing == "lockstep"):
            # Lockstep: the simulator is not stepping (it waits, or is gone), so there is no tick
            # to command; a failsafe there is reported (STATUSTEXT, HEARTBEAT CRITICAL) but sends
            # no actuator or neighbour message that could stand in for the answer of the current
            # tick. When states come back the first one clears it before the law runs.
            self._gcs(sim_time)
            return
        phi_c, gamma_c = self._law_stage(sim_time, hold, fs)
        t2 = clock.now_ns()
        pl.record(t2 - t1)

        self._inner_stage(sim_time, phi_c, gamma_c, hold, new_state, fs)
        t3 = clock.now_ns()
        pi.record(t3 - t2)

        self._tx_stage(sim_time, time_usec, new_state, fs)
        t4 = clock.now_ns()
        pt.record(t4 - t3)

        self._gcs(sim_time)
        t5 = clock.now_ns()
        pg.record(t5 - t4)
        dt = t5 - t0
        self.last_tick_ns = dt
        self.perf_tick.record(dt)
        if dt > self.tick_us * 1000:
            self.count.compute_misses += 1
        self.ticks += 1

    def _rx_stage(self, now_us: int, poll: bool = True) -> bool:
        """Drain the ports (unless the driver just did: `poll` False), take the newest state, run
        the failsafe's clock, apply queued parameter sets. True when a state (good or rejected)
        came for this tick."""
        if poll:
            self.poll()
        intake = self.intake
        new_state = intake.take()
        if new_state:
            if not intake.bad:
                self.state.copy_from(intake.pending)
                st = self.state
                if self.failsafe.good_state(now_us, st.z_m, st.airspeed_m_s):
                    self.inner.airspeed_ref_m_s = self.airspeed_ref_m_s
                    self._statustext(P.MAV_SEVERITY_NOTICE, "failsafe cleared: state is back")
            self.cmd.time_usec = intake.pending.time_usec
        if intake.answered_usec == self.final_state_usec:
            self._report_end(now_us)
        elif self.failsafe.check(now_us):
            self.inner.airspeed_ref_m_s = self.failsafe.hold_airspeed_m_s
            self._statustext(P.MAV_SEVERITY_CRITICAL,
                             f"failsafe: no state for {self.failsafe.timeout_us // 1000} ms, "
                             "wings level, holding altitude and airspeed")
        if self.store.apply():
            self._parameters_update()
        return new_state

    def _report_end(self, now_us: int) -> None:
        """The scenario's last state is answered: where the failsafe would start, say once that
        the flight is over instead (a lockstep PX4 sees its time stop with the simulator's)."""
        fs = self.failsafe
        if not self._end_reported and now_us - fs.last_good_us > fs.timeout_us:
            self._end_reported = True
            self._statustext(P.MAV_SEVERITY_NOTICE,
                             f"scenario over at t={self.final_state_usec / 1e6:.3f}s: no failsafe")

    def _law_stage(self, sim_time: int, hold: bool, fs: bool) -> tuple[float, float]:
        """The formation law's (φ_c, γ_c); skipped in failsafe (its inputs are stale) and after
        the GCS mode LEAVE, which hold wings level and an altitude instead."""
        st = self.state
        if hold:
            return self.cmd.phi_c_rad, self.cmd.gamma_c_rad
        if not fs and self.failsafe.have_state and self.in_formation:
            try:
                self._run_law(sim_time)
                self._law_ok = True
                return self.cout.phi_c_rad, self.cout.gamma_c_rad
            except Exception as exc:  # the loop never raises: count, report once, fall back
                self._law_ok = False  # not flying the formation: NBR valid = False
                self.count.errors += 1
                if self.count.errors == 1:
                    self.last_error = f"{type(exc).__name__}: {exc}"
                    self._statustext(P.MAV_SEVERITY_ERROR, f"law error: {self.last_error}"[:50])
                return 0.0, self.inner.hold_altitude_gamma(self.failsafe.hold_z_m, st.z_m)
        self._law_skipped = self._law_usec >= 0
        hold_z_m = self.failsafe.hold_z_m if self.in_formation else self.gcs_protocol.hold_z_m
        return 0.0, self.inner.hold_altitude_gamma(hold_z_m, st.z_m)

    def _inner_stage(self, sim_time: int, phi_c: float, gamma_c: float, hold: bool,
                     new_state: bool, fs: bool) -> None:
        """Inner loop and mixing into the actuator command (a held answer stays as it is)."""
        io = self.iout
        rc = 1 if hold else self.inner.update(self._dt_us(sim_time), phi_c, gamma_c, self.state,
                                              io, integrate=not fs)
        if (rc == 0 and new_state and not fs and self.jsbsim
                and sim_time >= self.tracking.after_us):
            self.tracking.add(io.e_phi_rad, io.e_gamma_rad, io.e_airspeed_m_s)
        cmd = self.cmd
        cmd.phi_c_rad = phi_c
        cmd.gamma_c_rad = gamma_c
        if self.kinematic_airspeed:
            cmd.airspeed_c_m_s = self.inner.airspeed_ref_m_s
        cmd.armed = self.armed
        if hold:
            return  # the held answer, unchanged
        pwm = cmd.pwm_us
        if self.armed:
            cmd.aileron = io.aileron
            cmd.elevator = io.elevator
            cmd.throttle = io.throttle
            cmd.rudder = io.rudder
            for k in range(4):
                pwm[k] = io.pwm_us[k]
        else:  # disarmed: throttle cut, surfaces centred (a Pixhawk's disarmed PWM)
            cmd.aileron = cmd.elevator = cmd.rudder = 0.0
            cmd.throttle = 0.0
            pwm[0] = pwm[1] = pwm[3] = 1500
            pwm[2] = 1000

    def _tx_stage(self, sim_time: int, time_usec: int | None, new_state: bool,
                  fs: bool) -> None:
        """Neighbour state first, then the actuator answer (lockstep determinism)."""
        sp = self.sim_port
        if sp is None or not self.failsafe.have_state:
            # nothing to answer before the first good state (an inner loop on a zero state
            # would ask for full throttle)
            return
        ns = self.nstate
        ns.time_usec = sim_time
        flies = self.flies_formation(fs)
        if flies and not self._published_valid:
            # back in the formation (re-armed, failsafe cleared, told to rejoin): the law places
            # its θ where the vehicle is at its next tick; the coordination does the rest
            rejoin = getattr(self.controller, "request_rejoin", None)
            if (rejoin is not None and self._rejoin_asked_usec != sim_time
                    and getattr(self.controller, "rejoined_at_usec", -1) != sim_time):
                rejoin()
        self._published_valid = flies
        ns.valid = self._counted_in_formation(flies)
        ns.topology = self.graph.index
        if new_state or time_usec is None or fs:
            cmd = self.cmd
            if not new_state:
                cmd.time_usec = sim_time
            sp.send_answer(ns, cmd)
            if new_state and not self.intake.bad:
                self.intake.answered(cmd.time_usec)
        else:
            sp.send_answer(ns)

    def lockstep_step(self, timer_due: bool, polled_ns: int | None = None) -> int:
        """What a lockstep driver does with this loop once its inputs are polled (the firmware
        process's Host, the replay): a new state is ticked on; a re-sent state of the tick
        already answered gets the cached answer; otherwise, when `timer_due` (no state for a
        tick's worth of time), a timer tick (failsafe, GCS). `polled_ns`: when the driver began
        that poll (`tick`). Returns which (STEP_*)."""
        if self.intake.have_new_state:
            self.tick(self.intake.pending.time_usec, polled_ns=polled_ns)
            return STEP_TICK
        if self.intake.resend_pending:
            self.reanswer()
            return STEP_REANSWER
        if timer_due:
            self.tick(self.state.time_usec if self.failsafe.have_state else 0, timer=True,
                      polled_ns=polled_ns)
            return STEP_TIMER
        return STEP_NONE

    def reanswer(self) -> bool:
        """Lockstep: the simulator re-sent the state this loop last answered (its answer, or the
        state, was lost). Send the cached NeighbourState and ActuatorCommand of that tick again,
        unchanged and without stepping the law or the inner loop, so the tick's answer is the one
        it would have been without the loss. A retransmitted state is the simulator alive and
        waiting: it counts as a good state for the failsafe. Returns True when it sent."""
        intake = self.intake
        intake.resend_pending = False
        sp = self.sim_port
        answered = intake.answered_usec
        if sp is None or answered < 0 or self.cmd.time_usec != answered:
            return False
        st = self.state
        if self.failsafe.good_state(self.now_us(), st.z_m, st.airspeed_m_s):
            self.inner.airspeed_ref_m_s = self.airspeed_ref_m_s
            self._statustext(P.MAV_SEVERITY_NOTICE, "failsafe cleared: state is back")
        sp.send_answer(self.nstate, self.cmd)
        self.count.reanswers += 1
        return True

    def _dt_us(self, sim_time: int) -> int:
        last = self._last_tick_usec
        self._last_tick_usec = sim_time
        if last < 0:
            return self.tick_us
        dt = sim_time - last
        if dt <= 0 or dt > 10 * self.tick_us:
            return self.tick_us  # a repeated or far-away time: one nominal tick
        return dt

    def _run_law(self, time_usec: int) -> None:
        st = self.state
        self.own[...] = (st.x_m, st.y_m, st.z_m, st.yaw_rad, st.gamma_rad, st.airspeed_m_s)
        self.graph.update(time_usec)
        self.neighbours.fill(time_usec if self.pacing == "lockstep" else self.now_us(),
                             self.graph.adjacency, self.nbr, self.nbr_valid,
                             self.adj_row, self.nbr_theta)
        self._report_split()
        last = self._law_usec
        self._law_usec = time_usec
        gap = time_usec - last
        skipped, self._law_skipped = self._law_skipped, False
        if last >= 0 and (skipped or gap > self.failsafe.timeout_us):
            # One rule for every way back (failsafe cleared, LEAVE ended, states back after a
            # stop longer than the failsafe timeout): time the law did not fly is not integrated
            # in coarse sub-steps; the law rejoins where the vehicle is (dt = 0) on this step.
            rejoin = getattr(self.controller, "request_rejoin", None)
            if rejoin is not None:
                rejoin()
                self._rejoin_asked_usec = time_usec
            else:
                self._catch_up(last, gap)
        elif last >= 0 and gap > self.tick_us:
            self._catch_up(last, gap)
        rc = self._law_update(time_usec)
        if self._sync_on and (self.jsbsim or self.kinematic_airspeed):
            # the coordination's airspeed correction ΔV_i: the vehicle moves with its corrected
            # virtual target (core/coordination.py)
            dv = float(getattr(self.cout, "airspeed_corr_m_s", 0.0))  # a stand-in law has none
            self.inner.airspeed_ref_m_s = self.airspeed_ref_m_s + (dv if math.isfinite(dv)
                                                                   else 0.0)
        if getattr(self.controller, "rejoined_at_usec", -1) == time_usec:
            # started in flight: on its first tick (only), the law placed θ on the path where the
            # vehicle is (core)
            self._statustext(P.MAV_SEVERITY_NOTICE, f"rejoined at t={time_usec / 1e6:.1f}s "
                                                    f"theta={self.cout.theta_rad:.4g}")
        self._report_joining(time_usec)
        if rc != 0:
            self.count.law_rejections += 1
            if getattr(self.cout, "diverged", False) and not self._divergence_reported:
                self._divergence_reported = True
                self._statustext(P.MAV_SEVERITY_CRITICAL,
                                 f"law diverged: {getattr(self.cout, 'first_nonfinite', '')}"[:50])
        row = self.pub_row
        self.controller.publish_into(row)
        ns = self.nstate
        r0, r1, r2, r3 = row.tolist()  # Python floats, as float(row[i, k]) gives
        ns.e_m[:] = r0
        ns.ftilde_m_s[:] = r1
        ns.edot_m_s[:] = r2
        ns.ftilde_dot_m_s2[:] = r3
        ns.theta_rad = float(self.cout.theta_rad)

    def _law_update(self, time_usec: int) -> int:
        """One step of the law on the filled inputs (the neighbours' θ_j only to a law whose
        path-parameter coordination is on: `path_sync = none` and fakes are called as before)."""
        if self._sync_on:
            return self.controller.update(time_usec, self.own, self.nbr, self.nbr_valid,
                                          self.adj_row, self.cout, nbr_theta=self.nbr_theta)
        return self.controller.update(time_usec, self.own, self.nbr, self.nbr_valid,
                                      self.adj_row, self.cout)

    def _catch_up(self, last: int, gap: int) -> None:
        """States were skipped (real time under load) or lost: catch up in sub-steps of at most
        one tick (MAX_SUBSTEPS at most), holding the newest state and neighbours and the topology
        of the state's time, so that the law's integration follows time_usec."""
        tick = self.tick_us
        steps = min(-(-gap // tick), MAX_SUBSTEPS)
        self.count.gap_states += 1
        self.count.gap_substeps += steps - 1
        for j in range(1, steps):
            self._law_update(last + gap * j // steps)

    def _report_joining(self, time_usec: int) -> None:
        """The GCS is told when a vehicle back is held out of the formation until it is in its
        slot (controller.rejoin_gate_m), and when it is in again."""
        joining = bool(getattr(self.controller, "joining", False))
        if joining == self._joining_told:
            return
        self._joining_told = joining
        if joining:
            gate_m = float(self.params.FORM_RJ_GATE)  # the gate in effect (a GCS may set it)
            off_m = float(getattr(self.controller, "rejoin_error_m", math.nan))
            self._statustext(P.MAV_SEVERITY_NOTICE,
                             f"joining {off_m:.0f} m off: out until within {gate_m:g} m")
        else:
            self.count.slot_joins += 1
            self._statustext(P.MAV_SEVERITY_NOTICE, f"in its slot at t={time_usec / 1e6:.1f}s: "
                                                    "in formation")

    def _report_split(self) -> None:
        """A formation that falls apart keeps flying, group by group: the GCS is told once per
        split, and once when it is whole again."""
        nb = self.neighbours
        # out of its own count when its neighbours leave it out: all see the same groups
        own_in = self._counted_in_formation(self.flies_formation(False))
        # The groups depend only on who is present, the topology and this vehicle: every change
        # of presence counts a drop-out or a return, so those counters are the cache's key.
        if (nb.dropouts == self._split_dropouts and nb.returns == self._split_returns
                and self.graph.index == self._split_topology and own_in == self._split_own_in):
            return
        self._split_dropouts, self._split_returns = nb.dropouts, nb.returns
        self._split_topology, self._split_own_in = self.graph.index, own_in
        groups = nb.split_groups(self.graph.adjacency, own_in)
        if (groups > 1) != (self.formation_groups > 1):
            self._statustext(P.MAV_SEVERITY_WARNING if groups > 1 else P.MAV_SEVERITY_NOTICE,
                             f"formation split into {groups} groups" if groups > 1
                             else "formation whole again")
        self.formation_groups = groups

    # ----------------------------------------------------------------------------- GCS
    def _gcs(self, time_usec: int) -> None:
        """Rate-limited telemetry on the own clock; at most one kind of message per tick (plus
        queued PARAM_VALUEs), so the stage stays short."""
        now = self.now_us()
        due = self._due_us
        st = self.state
        ports = self.telemetry_ports
        ms = time_usec // 1000
        telem_us = 1_000_000 // max(1, self.params.FW_TELEM_HZ)
        iv = self.gcs_protocol.interval_us  # per stream: 0 = FW_TELEM_HZ (gcs_protocol.py)
        if now >= due["heartbeat"]:
            due["heartbeat"] = now + 1_000_000
            self._send_heartbeat()
        elif now >= due["sys_status"]:
            due["sys_status"] = now + 1_000_000
            load = self.perf_tick.avg_ns / (self.tick_us * 1.0)  # permille of the tick
            for p in ports:
                p.send_sys_status(int(min(1000, load)), self.failsafe.active,
                                  self.counters.total(SYS_STATUS_ERROR_COUNTERS))
        elif now >= due["perf"]:
            due["perf"] = now + 1_000_000
            self._send_perf_values(ms)
        elif not self.failsafe.have_state:
            pass
        elif now >= due["attitude"]:
            due["attitude"] = now + (iv["attitude"] or telem_us)
            for p in ports:
                p.send_attitude(ms, st.roll_rad, st.pitch_rad, st.yaw_rad, st.rollspeed_rad_s,
                                st.pitchspeed_rad_s, st.yawspeed_rad_s)
        elif now >= due["position"]:
            due["position"] = now + (iv["position"] or telem_us)
            for p in ports:
                p.send_global_position(ms, st)
        elif now >= due["telemetry"]:
            due["telemetry"] = now + (iv["telemetry"] or telem_us)
            self._send_formation_telemetry(time_usec)
        if self.param_queue:
            for _ in range(min(PARAMS_PER_TICK, len(self.param_queue))):
                port, i = self.param_queue.pop(0)
                self._send_param(port, i)
        self.gcs_protocol.service()  # HOME_POSITION when home changes

    def _send_heartbeat(self) -> None:
        base = P.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | P.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= P.MAV_MODE_FLAG_SAFETY_ARMED
        status = (P.MAV_STATE_CRITICAL if self.failsafe.active else
                  P.MAV_STATE_ACTIVE if self.armed else P.MAV_STATE_STANDBY)
        custom = self.gcs_protocol.custom_mode()
        for p in self.telemetry_ports:
            p.send_heartbeat(base, custom, status)

    def _send_formation_telemetry(self, time_usec: int) -> None:
        """FORM (DEBUG_FLOAT_ARRAY): the law's errors, learning and feedforward share."""
        t = self.telem
        t.time_usec = time_usec
        co = self.cout
        if co is not None:
            for k in range(3):
                t.e_m[k] = float(co.e_m[k])
                t.ftilde_m_s[k] = float(co.ftilde_m_s[k])
            t.w3_norm = float(co.w3_norm)
            t.e_h = float(co.e_h)
            t.gamma_op = int(co.gamma_op)
            t.ff_share = float(co.ff_share)
        t.controller = CONTROLLER_KINDS.index(self.kind)
        t.failsafe = self.failsafe.active
        for p in self.telemetry_ports:
            p.send_telemetry(t)

    def _send_perf_values(self, ms: int) -> None:
        """Perf counters live over MAVLink: NAMED_VALUE_FLOAT `T_AVG_US`, `T_MAX_US`, `T_MISS`
        and per stage `<stage>_MAXUS`, once a second."""
        pt = self.perf_tick
        values = (("T_AVG_US", pt.avg_ns / 1e3), ("T_MAX_US", pt.max_ns / 1e3),
                  ("T_MISS", float(self.counters.value("misses"))))
        for p in self.telemetry_ports:
            for name, v in values:
                p.send_named_value_float(ms, name, v)
            for s in STAGES:
                p.send_named_value_float(ms, f"{s.upper()}_MAXUS", self.perf[s].max_ns / 1e3)

    # ----------------------------------------------------------------------------- reports
    @property
    def misses(self) -> int:
        return self.scheduler.misses + self.count.compute_misses

    def perf_report_lines(self) -> list[str]:
        lines = [self.perf[s].line() for s in STAGES] + [self.perf_tick.line()]
        if self.perf_gc.events:
            lines.append(self.perf_gc.line())
        pt = self.perf_tick
        lines.append(f"tick p50 {pt.percentile_us(50):.1f} p99 {pt.percentile_us(99):.1f} "
                     f"p99.9 {pt.percentile_us(99.9):.1f} max {pt.max_ns / 1e3:.1f} us; "
                     f"gc {self.gc.mode}")
        lines.extend(self.counters.text_lines())
        if self.tracking.n:
            lines.append(self.tracking.line())
        if self.report_lines is not None:
            lines.extend(self.report_lines())
        return lines

    # ----------------------------------------------------------------------------- running
    def start(self) -> None:
        self.scheduler.start()
        self.started = True
