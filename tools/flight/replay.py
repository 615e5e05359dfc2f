"""Replay of a .tlog: re-execution through a fresh firmware, and playback to a ground station.

Re-execution (what PX4's replay module does for its estimator): the simulator → firmware messages
of one vehicle are taken from the log in order and fed, with the log's timestamps as the clock, to
a fresh `VehicleLoop` on a fake link (no sockets are read, nothing sleeps), built from the run's
scenario (the `scenario.toml` next to the log: the parameters the flight started with) and the
log's own PARAM_SETs. Its ActuatorCommand outputs are compared with the logged ones, message by
message, at wire precision (float32 surfaces, integer PWM): with nothing changed they must all be
equal; the first that is not is named with its tick and the difference. With `--param` the new
outputs and the firmware's tracking-error metrics are shown beside the logged ones.

Which messages are the firmware's inputs: in a log of vehicle V's simulator link
(`sim-vehicleV.tlog` written by the simulator, or `firmwareV_sim.tlog` written by the firmware)
every frame whose sender is not V's firmware: the simulator's frames (system id V, component
`SIM_COMPID`) and the frames the simulator's router forwarded (other vehicles' NBR, a GCS's
PARAM_SET / COMMAND_LONG).
The firmware's outputs are the frames of system id V from another component. This project's
vehicle states are recognised by their LOCAL_POSITION_NED_COV layout marker (`covariance[0] =
STATE_LAYOUT_VERSION`, `covariance[6]` = the vehicle's system id).

The loop is driven as `firmware_py.runtime.app.Host` drives it in lockstep: each input is polled
at its logged time (a firmware-side log stamps each frame when the firmware's poll read it); a
completed state is ticked on just before the firmware's next logged output (a poll drains every
frame waiting, so the inputs logged between the state and the tick's first output were all there
when the law ran); and where the log shows the firmware sending an actuator command that answers
no new state (the failsafe command of a timer tick), a timer tick is run at that logged time, so
failsafe entries and their commands replay too.

Playback: `playback(log, url, speed)` sends every decoded record's frame, unchanged (sender,
sequence, signature), to `url` at `speed` times the log's own spacing.

Damaged logs: the reader (`mavlink_bridge.read_tlog`) skips corrupt stretches and stops at a
truncated record; whatever it could read is replayed, then `ReplayReport.log_error` names the byte
offset and the reason in one line.
"""
from __future__ import annotations

import gc
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_py.base.constants import CONTROLLER_KINDS, TICK_US
from firmware_py.base.errors import UserError
from firmware_py.core.params import PARAMS, check_value
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.mav_port import MavPort
from firmware_py.runtime.vehicle import STEP_REANSWER, VehicleLoop
from firmware_py.scenario import load_scenario, parse_override
from mavlink_bridge import codec, dialect, open_link, read_tlog
from mavlink_bridge.frames import FastMessage
from mavlink_bridge.link import actuator_wire
from mavlink_bridge.transport import MAX_READS_PER_POLL
from tools.analysis.metrics import AXES, TrackingMetrics
from tools.flight.scenario_toml import rebuild

SIM_COMPID = 51  # sitl.sim.SIM_COMPID

_HSQ = 115  # HIL_STATE_QUATERNION
_LPNC = 64  # LOCAL_POSITION_NED_COV
_HAC = 93  # HIL_ACTUATOR_CONTROLS
_SOR = 36  # SERVO_OUTPUT_RAW
_DFA = 350  # DEBUG_FLOAT_ARRAY

# HIL_ACTUATOR_CONTROLS controls[0..6] (controls[6], the kinematic airspeed command, is 0
# unless the scenario holds the kinematic airspeed: mavlink_bridge/codec.py)
ACT_FIELDS = ("aileron", "elevator", "throttle", "rudder", "phi_c_rad", "gamma_c_rad",
              "airspeed_c_m_s")


# ----------------------------------------------------------------------------------------------
# reading a log
# ----------------------------------------------------------------------------------------------

@dataclass
class LogContents:
    path: Path
    size: int
    entries: list  # [(t_us, msg)] in file order (decoded common-dialect messages)
    records: int
    decoded: int
    undecoded: dict
    n_errors: int
    first_error: tuple[int, str] | None  # (byte offset, reason)
    stop_reason: str | None
    vehicles: dict[int, int]  # sysid → number of this project's states for it in the log
    outputs: dict[int, int]  # sysid → number of HIL_ACTUATOR_CONTROLS its firmware sent
    foreign: list = field(default_factory=list)  # [(t_us, index into entries, frame, msgid)]

    def all_frames(self):
        """(t_us, frame bytes, msgid) of every CRC-valid record, decoded or not, in file order."""
        k = 0
        foreign = self.foreign
        for i, (ts, msg) in enumerate(self.entries):
            while k < len(foreign) and foreign[k][1] <= i:
                yield foreign[k][0], foreign[k][2], foreign[k][3]
                k += 1
            yield ts, bytes(msg.get_msgbuf()), msg.get_msgId()
        for ts, _, frame, msgid in foreign[k:]:
            yield ts, frame, msgid

    def error_line(self) -> str | None:
        """One line naming where and why the log is damaged (None for a clean log)."""
        if self.records == 0 and self.size > 0:
            why = self.stop_reason or (self.first_error[1] if self.first_error else "")
            return (f"{self.path}: not a tlog: no MAVLink record at byte 0"
                    + (f" ({why})" if why else ""))
        if self.size == 0:
            return f"{self.path}: empty file"
        if self.first_error is not None:
            off, why = self.first_error
            more = f" ({self.n_errors} corrupt stretches in all)" if self.n_errors > 1 else ""
            tail = f"; then {self.stop_reason}" if self.stop_reason else ""
            return f"{self.path}: at byte {off}: {why}{more}{tail}"
        if self.stop_reason:
            return f"{self.path}: {self.stop_reason}"
        return None


@contextmanager
def _gc_paused():
    """Python's cyclic collector off for the block, as it was after it. Reading a log builds one
    live object per record into a growing list (421 000 for a 120 s firmware log), and every
    collection the allocations trigger walks what has survived so far: 60 % of the read
    (1.5 → 0.7 s for that log). The messages and their frames hold no reference cycles, so
    there is nothing for a collection to free in them."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def read_log(path: Path | str) -> LogContents:
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, expected a .tlog file")
    # lazy: the per-tick messages are FastMessages, their pymavlink object built only if a field
    # is read (the re-execution reads them through `unpacked()` and the link's own parser)
    reader = read_tlog(path, lazy=True)  # UserError (one line) when it cannot be opened
    with _gc_paused():
        return _read_entries(path, reader)


def _read_entries(path: Path, reader) -> LogContents:
    """Every record of the log, in order, with the vehicles it holds states and outputs of."""
    entries = []
    # Frames of other dialects (ArduPilot's AHRS2, …): kept raw, in order, for playback only.
    raw_frames: list = []
    reader.on_undecoded = lambda ts, frame, msgid: raw_frames.append((ts, len(entries), frame,
                                                                      msgid))
    vehicles: dict[int, int] = {}
    outputs: dict[int, int] = {}
    for ts, msg in reader:
        entries.append((ts, msg))
        mid = msg.get_msgId()
        if mid == _LPNC:
            sysid = state_sysid(msg, codec)
            if sysid is not None:
                vehicles[sysid] = vehicles.get(sysid, 0) + 1
        elif mid == _HAC and msg.get_srcComponent() != SIM_COMPID:
            outputs[msg.get_srcSystem()] = outputs.get(msg.get_srcSystem(), 0) + 1
    return LogContents(path, reader.size, entries, reader.records, reader.decoded,
                       dict(reader.undecoded), reader.n_errors,
                       reader.errors[0] if reader.errors else None, reader.stop_reason,
                       vehicles, outputs, raw_frames)


def state_sysid(msg, codec) -> int | None:
    """The vehicle of one of this project's LOCAL_POSITION_NED_COV states, else None."""
    unpacked = getattr(type(msg), "unpacked", None)
    if unpacked is not None:  # a FastMessage: covariance[k] is field 10 + k of the wire tuple
        t = unpacked(msg)
        if t[10] != codec.STATE_LAYOUT_VERSION:
            return None
        s = t[16]
    else:
        cov = msg.covariance
        if len(cov) < 7 or cov[0] != codec.STATE_LAYOUT_VERSION:
            return None
        s = cov[6]
    if not (s == s and 1 <= s <= 255 and s == int(s)):
        return None
    return int(s)


def pick_vehicle(log: LogContents, sysid: int | None) -> int:
    """The vehicle to re-execute: the one asked for, or the log's only one."""
    if not log.vehicles:
        raise UserError(f"{log.path}: holds no simulator-to-firmware messages of this project's "
                        f"vehicles ({log.decoded} messages read"
                        + (f", {sum(log.undecoded.values())} of other dialects" if log.undecoded
                           else "") + "): nothing to re-execute")
    if sysid is None:
        if len(log.vehicles) > 1:
            raise UserError(f"{log.path}: holds states of vehicles "
                            f"{', '.join(map(str, sorted(log.vehicles)))}: choose one with --sysid")
        return next(iter(log.vehicles))
    if sysid not in log.vehicles:
        raise UserError(f"{log.path}: holds no simulator-to-firmware messages of vehicle {sysid} "
                        f"(it is the log of vehicle "
                        f"{', '.join(map(str, sorted(log.vehicles)))})")
    return sysid


def find_scenario(log_path: Path, scenario: str | None):
    """The scenario the logged flight was flown with: `--scenario`, else the run folder's."""

    if scenario is not None:
        return load_scenario(scenario)
    for folder in (log_path.parent, log_path.parent.parent):
        cand = folder / "scenario.toml"
        if cand.exists():
            return load_scenario(str(cand))
    raise UserError(f"{log_path}: no scenario.toml in its run folder: give --scenario FILE "
                    "(the scenario the flight was flown with)")


def param_overrides(params: list[str]) -> dict[str, Any]:
    """`--param` values: MAVLink parameter ids (FORM_K1=2) or scenario fields (esn.sigma=1)."""

    by_name = {p.name: p for p in PARAMS}
    out: dict[str, Any] = {}
    for text in params:
        name, value = parse_override(text)
        spec = by_name.get(name.upper()) if "." not in name else None
        if spec is not None:
            if spec.source.startswith("vehicle."):
                raise UserError(f"--param {text}: {spec.name} is the logged vehicle's own; "
                                f"it cannot be changed for a re-execution")
            if spec.name == "FORM_KIND" and isinstance(value, (int, float)) \
                    and value in range(len(CONTROLLER_KINDS)):
                value = CONTROLLER_KINDS[int(value)]
            elif spec.name != "FORM_KIND":
                reason = check_value(spec, value)
                if reason is not None:
                    raise UserError(f"--param {text}: {reason}")
            out[spec.source] = value
        elif "." in name:
            out[name] = value
        else:
            raise UserError(f"--param {text}: unknown parameter {name!r} (a MAVLink id such as "
                            f"FORM_K1 or a scenario field such as esn.sigma)")
    return out


# ----------------------------------------------------------------------------------------------
# re-execution
# ----------------------------------------------------------------------------------------------

class ReplayLink:
    """The fake link a MavPort reads and writes in a re-execution.

    Input messages are parsed by a real `mavlink_bridge` Link (`feed_message`: the same checks
    and decoded structs as in flight; a frame the lazy log reader has parsed and CRC-checked is
    not parsed and checked again); outputs are kept, not sent. The parsing Link is bound to a
    loopback port that nothing talks to and that is never read."""

    def __init__(self, sysid: int) -> None:
        self.parser = open_link("udpin:127.0.0.1:0", sysid=sysid, compid=1)
        self.mav = self.parser.mav
        self.url = "replay"
        self.pending: list = []  # messages of the log reader
        self.pending_datagram = False  # the pending messages came in one datagram
        self.pending_fast = True  # every pending message is a FastMessage (its frame checked)
        self.actuators: list[tuple] = []  # wire-precision keys, see actuator_key
        self.neighbours: list[tuple[int, tuple, bool]] = []  # (time_usec, e_m, valid)

    datagram_link = False  # fed by the replay, never selected on

    @property
    def neighbour_sink(self):
        return self.parser.neighbour_sink

    @neighbour_sink.setter
    def neighbour_sink(self, sink) -> None:  # the parsing Link's, as a flight's link's
        self.parser.neighbour_sink = sink

    def fds(self):
        return []

    def add(self, msg) -> None:
        """One logged input for the next poll."""
        self.pending.append(msg)
        if type(msg) is not FastMessage:
            self.pending_fast = False

    def poll(self, handler, max_datagrams: int = MAX_READS_PER_POLL) -> int:
        """As `Link.poll`: the pending logged messages, each fed as the datagram it came in, at
        most `max_datagrams` of them (the rest wait for the next poll). `pending_datagram`
        says that the pending messages are one datagram's frames (`reexecute`): they are fed
        together, as the link read them, when each is a frame the log reader checked."""
        n = 0
        if self.pending_datagram:
            self.pending_datagram = False
            frames, self.pending = self.pending, []
            fast, self.pending_fast = self.pending_fast, True
            if fast:
                return self.parser.feed(b"".join([f._frame for f in frames]), handler)
        elif len(self.pending) <= max_datagrams:
            frames, self.pending = self.pending, []
            self.pending_fast = True
        else:
            frames, self.pending = self.pending[:max_datagrams], self.pending[max_datagrams:]
            self.pending_fast = all(type(f) is FastMessage for f in self.pending)
        for f in frames:
            n += self.parser.feed_message(f, handler)
        return n

    # outputs
    def send_actuator(self, a, flush=True) -> bool:
        # the key of the encoded payloads, unpacked as the receiver does (no pymavlink objects)
        payloads = actuator_wire(a)
        if type(payloads) is str:  # refused (non-finite, beyond float32), as the flight's link did
            return False
        sor, hac = payloads
        self.actuators.append(wire_actuator_key(_HAC_UNPACK(hac), _SOR_UNPACK(sor)))
        return True

    def send_neighbour(self, n, flush=True) -> bool:
        self.neighbours.append((n.time_usec, tuple(n.e_m), bool(n.valid)))
        return True

    def send_answer(self, n, a=None) -> bool:
        """As `Link.send_answer`: the neighbour state, then the command unless None."""
        self.send_neighbour(n)
        return True if a is None else self.send_actuator(a)

    def send_telemetry(self, t, flush=True) -> bool:
        return True

    def send_heartbeat(self, *a, **k) -> None:
        pass

    def send(self, msg, flush=True) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.parser.close()


def actuator_key(hac, sor) -> tuple:
    """What an actuator message says, as the wire carries it (float32 controls, integer PWM)."""
    pwm = (sor.servo1_raw, sor.servo2_raw, sor.servo3_raw, sor.servo4_raw, sor.servo5_raw,
           sor.servo6_raw, sor.servo7_raw, sor.servo8_raw) if sor is not None else None
    return (int(hac.time_usec), int(hac.flags), int(hac.mode),
            tuple(hac.controls[:len(ACT_FIELDS)]), pwm)


_HAC_UNPACK = dialect.MAVLink_hil_actuator_controls_message.unpacker.unpack
_SOR_UNPACK = dialect.MAVLink_servo_output_raw_message.unpacker.unpack


def wire_actuator_key(hac: tuple, sor: tuple | None) -> tuple:
    """`actuator_key` from the unpacked payloads (wire order: HIL_ACTUATOR_CONTROLS time_usec,
    flags, controls[16], mode; SERVO_OUTPUT_RAW time_usec, servo1..8, …): the same tuple."""
    return (int(hac[0]), int(hac[1]), int(hac[18]), hac[2:2 + len(ACT_FIELDS)],
            sor[1:9] if sor is not None else None)


def describe_difference(logged: tuple, new: tuple) -> str:
    if logged[0] != new[0]:
        return f"answers time_usec {new[0]} instead of {logged[0]}"
    parts = []
    for k, name in enumerate(ACT_FIELDS):
        a, b = logged[3][k], new[3][k]
        if a != b:
            parts.append(f"{name} {b:.9g} vs logged {a:.9g} (Δ {b - a:+.3g})")
    if logged[4] != new[4] and logged[4] is not None and new[4] is not None:
        d = [f"ch{i + 1} {b} vs {a}" for i, (a, b) in enumerate(zip(logged[4], new[4])) if a != b]
        parts.append("PWM " + ", ".join(d))
    if logged[1] != new[1]:
        parts.append(f"flags {new[1]} vs {logged[1]}")
    if logged[2] != new[2]:
        parts.append(f"mode {new[2]} vs {logged[2]}")
    return "; ".join(parts) or "differs"


@dataclass
class ReplayReport:
    log: LogContents
    sysid: int
    overrides: dict
    states_fed: int = 0
    timer_ticks: int = 0
    reanswers: int = 0  # cached answers re-sent for states the simulator re-sent
    logged: list = field(default_factory=list)  # actuator keys, in order
    replayed: list = field(default_factory=list)
    logged_nbr: list = field(default_factory=list)  # (time_usec, e_m, valid)
    replayed_nbr: list = field(default_factory=list)
    first_diff: int | None = None  # index into logged/replayed
    wall_s: float = 0.0
    cpu_s: float = 0.0  # this process's CPU over the same re-execution (load-independent)
    first_state_usec: int = -1  # time_usec of the first and last states fed
    last_state_usec: int = -1
    loop_errors: int = 0
    tick_us: int = TICK_US
    transient_s: float = 0.0
    realtime: bool = False  # the logged firmware ran in real time (no lockstep flag)

    @property
    def flown_s(self) -> float:
        """Simulated seconds the states fed span."""
        return max(0, self.last_state_usec - self.first_state_usec) / 1e6

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds re-executed per wall second."""
        return self.flown_s / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def cpu_us_per_state(self) -> float:
        """CPU µs per state fed: one firmware tick with its received frames, as re-executed."""
        return self.cpu_s / self.states_fed * 1e6 if self.states_fed else 0.0

    @property
    def compared(self) -> int:
        return min(len(self.logged), len(self.replayed))

    @property
    def exact(self) -> bool:
        return self.first_diff is None and len(self.logged) == self.compared > 0

    @property
    def log_error(self) -> str | None:
        return self.log.error_line()

    def verdict(self) -> str:
        n = self.compared
        if not self.logged:
            return (f"vehicle {self.sysid}: the log holds no actuator message of its firmware to "
                    f"compare with ({self.states_fed} states fed)")
        if self.realtime and self.first_diff is not None:
            return (f"vehicle {self.sysid}: the log was flown in real time (no lockstep flag in "
                    f"its actuator messages): its ticks ran on the firmware's clock, not on the "
                    f"states, so a re-execution cannot reproduce them (first difference at "
                    f"message {self.first_diff + 1}); fly in lockstep to replay exactly")
        if self.first_diff is not None:
            k = self.first_diff
            lg, nw = self.logged[k], self.replayed[k]
            tick = lg[0] // self.tick_us if self.tick_us else lg[0]
            return (f"vehicle {self.sysid}: DIFFERS from actuator message {k + 1} of "
                    f"{len(self.logged)} (tick {tick}, t = {lg[0] / 1e6:.3f} s): "
                    f"{describe_difference(lg, nw)}")
        if len(self.replayed) < len(self.logged):
            return (f"vehicle {self.sysid}: the first {n} actuator messages are reproduced "
                    f"exactly, but the replay sent only {len(self.replayed)} of the "
                    f"{len(self.logged)} logged")
        extra = len(self.replayed) - len(self.logged)
        note = (f" (the replay made {extra} more: the log ends before their answers)"
                if extra > 0 else "")
        return (f"vehicle {self.sysid}: all {n} logged actuator messages reproduced exactly"
                f"{note}")


def reexecution_scenario(scenario, sysid: int, overrides: dict | None):
    """The scenario with the overrides applied, checked (a bad value is a one-line
    ScenarioError), and holding vehicle `sysid`."""
    if overrides:
        scenario = rebuild(scenario, overrides)
    if sysid not in [v.sysid for v in scenario.vehicles]:
        raise UserError(f"vehicle {sysid} is not in the scenario {scenario.path}")
    return scenario


def reexecute(log: LogContents, sysid: int, scenario, *, overrides: dict | None = None,  # noqa: C901, PLR0915 -- one loop with the state of the replay in its locals: split into methods it re-executed 3-4 % slower (2026-12-24)
              progress=None, progress_every: int = 500) -> ReplayReport:
    """Feed vehicle `sysid`'s logged inputs to a fresh firmware and compare the outputs.

    `progress(done, total)`, if given, is called with the number of log entries processed so far
    and the log's entry count, every `progress_every` entries and once at the end."""

    scenario = reexecution_scenario(scenario, sysid, overrides)
    rep = ReplayReport(log, sysid, dict(overrides or {}), tick_us=scenario.scenario.tick_us,
                       transient_s=scenario.scenario.transient_s)
    first_ts = next((ts for ts, _ in log.entries), 0)
    clock = FakeClock(start_ns=first_ts * 1000)
    link = ReplayLink(sysid)
    port = MavPort(link, sysid, "replay")
    loop = VehicleLoop(scenario, sysid, clock, sim_port=port, pacing="lockstep",
                       gc_mode="never", log=lambda text: None)
    loop.start()
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    pending_sor = None
    last_state_usec = None
    answered_last = False
    tick_due = False  # a state was polled; its tick runs before the firmware's next output
    last_in_ns = clock.t_ns
    pending_ts = None  # the stamp of the inputs waiting in link.pending (None: none wait)

    def feed_pending() -> None:
        # The inputs logged with one stamp since the last feed: the compiled receive path logs a
        # datagram's frames with one read of the clock, so they are fed as that one datagram.
        nonlocal tick_due, pending_ts
        link.pending_datagram = len(link.pending) > 1
        pending_ts = None
        loop.poll()
        if loop.have_new_state:
            tick_due = True

    def state_tick() -> None:
        nonlocal tick_due, last_state_usec, answered_last
        tick_due = False
        clock.t_ns = last_in_ns
        rep.states_fed += 1
        last_state_usec = loop.rx_state.time_usec
        if rep.first_state_usec < 0:
            rep.first_state_usec = last_state_usec
        rep.last_state_usec = last_state_usec
        answered_last = False
        loop.lockstep_step(timer_due=False)  # the firmware process's own dispatch: a tick

    n_entries = len(log.entries)
    # A log of this vehicle's link alone holds no other vehicle's state: its LOCAL_POSITION_NED_COV
    # need not be decoded to tell (log.vehicles counts the states of each sysid)
    other_states = any(s != sysid for s in log.vehicles)
    try:
        for n_entry, (ts, msg) in enumerate(log.entries):
            # At the top, so that outputs (which `continue` below) are counted as done too.
            if progress is not None and n_entry % progress_every == 0:
                progress(n_entry, n_entries)
            mid = msg.get_msgId()
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if pending_ts is not None and (ts != pending_ts or (src == sysid
                                                                and comp != SIM_COMPID)):
                feed_pending()
            if src == sysid and comp != SIM_COMPID:  # an output of the logged firmware
                if tick_due:
                    # Everything polled up to now was drained before the tick's law ran.
                    state_tick()
                if mid == _SOR:
                    pending_sor = msg.unpacked()
                elif mid == _HAC:
                    key = wire_actuator_key(msg.unpacked(), pending_sor)
                    pending_sor = None
                    rep.logged.append(key)
                    if answered_last or key[0] != last_state_usec:
                        # Not the answer to a new state. As the firmware's lockstep loop does
                        # (runtime/app.py): a re-sent state of the tick already answered gets the
                        # cached answer again; otherwise it is a timer tick's (failsafe) command.
                        clock.t_ns = ts * 1000
                        if loop.lockstep_step(timer_due=True) == STEP_REANSWER:
                            rep.reanswers += 1
                        else:
                            rep.timer_ticks += 1
                    answered_last = True
                elif mid == _DFA and msg.name == "NBR":
                    # what the link's decoder (decode_neighbour_t) would accept and take of it:
                    # time_usec, e_m, valid
                    t = msg.unpacked()
                    if codec.neighbour_refusal(t) is None:
                        rep.logged_nbr.append((t[0], t[3:6], t[17] == 1.0))
                continue
            if mid == _LPNC and other_states and state_sysid(msg, codec) not in (None, sysid):
                continue  # another vehicle's state (a log of several links)
            clock.t_ns = last_in_ns = ts * 1000
            link.add(msg)
            pending_ts = ts
        if pending_ts is not None:
            feed_pending()
        if tick_due:
            state_tick()  # the log ends after a state: its answer is the replay's extra one
        if progress is not None:
            progress(n_entries, n_entries)
    finally:
        link.close()
    rep.wall_s = time.perf_counter() - wall0
    rep.cpu_s = time.process_time() - cpu0
    rep.realtime = bool(rep.logged) and not any(k[1] & 1 for k in rep.logged)
    rep.replayed = link.actuators
    rep.replayed_nbr = link.neighbours
    rep.loop_errors = loop.count.errors
    for k in range(rep.compared):
        if rep.logged[k] != rep.replayed[k]:
            rep.first_diff = k
            break
    return rep


# ----------------------------------------------------------------------------------------------
# what a changed parameter would have done
# ----------------------------------------------------------------------------------------------

def nbr_metrics(samples: list, tick_us: int, transient_s: float) -> dict | None:
    """Table III metrics of the firmware's own tracking error (its NBR e_m, valid ticks only)."""
    import numpy as np


    rows = [(t, e) for t, e, valid in samples if valid]
    if not rows:
        return None
    m = TrackingMetrics(1, transient_s)
    t_us = np.array([t for t, _ in rows], dtype=np.int64)
    t0 = int(t_us[0])
    t_s = (t_us - t0) * 1e-6 if t0 > 0 else t_us * 1e-6  # from the first valid tick
    e = np.array([e for _, e in rows], dtype=np.float64).reshape(len(rows), 1, 3)
    m.update_ticks(t_s, e, np.arange(len(rows)), tick_us * 1e-6)
    arr = m.arrays()
    return {axis: {name: float(arr[name][0, k]) for name in arr} for k, axis in enumerate(AXES)}


def output_differences(rep: ReplayReport) -> dict:
    """Per actuator channel, over the compared messages that answer the same tick: the logged and
    the new outputs' mean and max |·| side by side, and max and RMS of (new − logged)."""
    out = {}
    pairs = [(rep.logged[i][3], rep.replayed[i][3]) for i in range(rep.compared)
             if rep.replayed[i][0] == rep.logged[i][0]]
    if not pairs:
        return out
    for k, name in enumerate(ACT_FIELDS):
        old = [a[k] for a, _ in pairs]
        new = [b[k] for _, b in pairs]
        diffs = [b - a for a, b in zip(old, new)]
        out[name] = {"n": len(pairs),
                     "logged_mean": sum(old) / len(old), "new_mean": sum(new) / len(new),
                     "logged_max_abs": max(abs(v) for v in old),
                     "new_max_abs": max(abs(v) for v in new),
                     "max_abs": max(abs(d) for d in diffs),
                     "rms": math.sqrt(sum(d * d for d in diffs) / len(diffs))}
    return out


def tracking_metrics(rep: ReplayReport) -> dict:
    """The firmware's tracking-error metrics (Table III, from its NBR e_m), logged and replayed."""
    return {"logged": nbr_metrics(rep.logged_nbr, rep.tick_us, rep.transient_s),
            "replayed": nbr_metrics(rep.replayed_nbr, rep.tick_us, rep.transient_s)}


def output_series(rep: ReplayReport) -> dict:
    """The logged and the re-executed actuator messages as arrays (a run folder's outputs.npz).

    `time_usec` / `replayed_time_usec`: the tick each message answers (its state's time; ticks
    of `tick_us`); `logged` / `replayed` [N, 6]: the channels named in `channels`, the float32
    values of the wire held exactly in float64; `*_pwm` [N, 8] (-1: no SERVO_OUTPUT_RAW before
    it); `*_flags`, `*_mode`. The two series are in message order; where both answer the same
    tick they are side by side at the same index."""
    import numpy as np

    def arrays(keys: list, prefix: str) -> dict:
        n = len(keys)
        out = {f"{prefix}time_usec": np.array([k[0] for k in keys], dtype=np.int64),
               f"{prefix}flags": np.array([k[1] for k in keys], dtype=np.int64),
               f"{prefix}mode": np.array([k[2] for k in keys], dtype=np.int64)}
        ctl = np.array([k[3] for k in keys], dtype=np.float64).reshape(n, len(ACT_FIELDS))
        pwm = np.array([k[4] if k[4] is not None else (-1,) * 8 for k in keys],
                       dtype=np.int32).reshape(n, 8)
        return out, ctl, pwm

    lg, lg_ctl, lg_pwm = arrays(rep.logged, "")
    nw, nw_ctl, nw_pwm = arrays(rep.replayed, "replayed_")
    return {**lg, **nw, "logged": lg_ctl, "replayed": nw_ctl, "logged_pwm": lg_pwm,
            "replayed_pwm": nw_pwm, "channels": np.array(ACT_FIELDS),
            "tick_us": np.int64(rep.tick_us), "sysid": np.int64(rep.sysid)}


def comparison_table(rep: ReplayReport, tm: dict | None = None, diffs: dict | None = None) -> str:
    """The folder's table.txt: the tracking error logged and replayed, then the outputs side by
    side (`tm`, `diffs`: `tracking_metrics(rep)` and `output_differences(rep)` when the caller
    has them already)."""
    tm = tracking_metrics(rep) if tm is None else tm
    logged, new = tm["logged"], tm["replayed"]
    lines = [f"tracking error of vehicle {rep.sysid} (its firmware's e, valid ticks; "
             f"transient {rep.transient_s:g} s)",
             f"{'axis':>4} {'metric':>16} {'logged':>12} {'replayed':>12}"]
    for axis in AXES:
        for name, label in (("iae", "IAE m·s"), ("max_fluctuation", "max fluct m"),
                            ("offset", "offset m")):
            a = logged[axis][name] if logged else float("nan")
            b = new[axis][name] if new else float("nan")
            lines.append(f"{axis:>4} {label:>16} {a:>12.5g} {b:>12.5g}")
    lines.append("")
    diffs = output_differences(rep) if diffs is None else diffs
    n = next(iter(diffs.values()))["n"] if diffs else 0
    lines.append(f"actuator outputs, logged vs replayed ({n} messages answering the same tick)")
    lines.append(f"{'output':>12} {'logged mean':>12} {'new mean':>12} {'logged max|·|':>14} "
                 f"{'new max|·|':>12} {'max |new − logged|':>19} {'RMS Δ':>11}")
    for name, d in diffs.items():
        lines.append(f"{name:>12} {d['logged_mean']:>12.5g} {d['new_mean']:>12.5g} "
                     f"{d['logged_max_abs']:>14.5g} {d['new_max_abs']:>12.5g} "
                     f"{d['max_abs']:>19.5g} {d['rms']:>11.5g}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# playback
# ----------------------------------------------------------------------------------------------

@dataclass
class PlaybackResult:
    sent: int = 0
    log_span_s: float = 0.0
    wall_s: float = 0.0
    worst_late_s: float = 0.0  # how far behind its scheduled time the latest frame went out


def playback(log: LogContents, url: str, speed: float, *, sysid: int = 255,
             max_s: float | None = None, sleep=time.sleep, clock=time.monotonic,
             progress=None, progress_every_s: float = 0.1) -> PlaybackResult:
    """Send the log's frames to `url` at `speed` times their logged spacing.

    `progress(sent, total)`, if given, is called with the frames sent so far and the number that
    will be sent (those within `max_s`), at most every `progress_every_s` of wall time (the clock
    is read for each frame anyway) and once at the end: a sparse log at 1x still moves the bar."""

    if not (speed > 0 and math.isfinite(speed)):
        raise UserError(f"--speed {speed}: expected a positive number")
    res = PlaybackResult()
    frames = list(log.all_frames())
    if not frames:
        return res
    t0_log = frames[0][0]
    if max_s is not None:
        # The loop below stops at the first frame past max_s: the same cut, counted up front.
        frames = frames[:next((k for k, (ts, _, _) in enumerate(frames)
                               if max(0.0, (ts - t0_log) * 1e-6) > max_s), len(frames))]
    total = len(frames)
    with open_link(url, sysid=sysid, compid=190) as link:
        if progress is not None:
            progress(0, total)  # before the clock starts: making the bar takes milliseconds
        t0 = clock()
        last_progress = t0
        for ts, frame, msgid in frames:
            rel = (ts - t0_log) * 1e-6
            if rel < 0:
                rel = 0.0  # a clock step backwards in the log: send at once, keep the order
            due = t0 + rel / speed
            now = clock()
            wait = due - now
            if progress is not None and now - last_progress >= progress_every_s:
                progress(res.sent, total)  # before the sleep: the bar moves while waiting too
                last_progress = now
            if wait > 0:
                sleep(wait)
            else:
                res.worst_late_s = max(res.worst_late_s, -wait)
            link.send_raw(frame, msgid)
            res.sent += 1
            res.log_span_s = rel
        res.wall_s = clock() - t0
        if progress is not None:
            progress(res.sent, total)
    return res
