"""Shared helpers of the runtime unit tests: a scenario, a deterministic stand-in law, a null port.

The stand-in law is not a mock of the formation law's maths: the runtime tests check scheduling,
budgets, failsafe, parameters and neighbours, and need a law whose output they can predict and
whose cost they control (`cost_ns` per update on the fake clock). The real law is exercised by
`test_runtime_tick_real_law` and the flight tests.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from firmware_py.base.structs import NeighbourState, VehicleState
from firmware_py.runtime.clock import FakeClock
from firmware_py.runtime.vehicle import VehicleLoop
from firmware_py.scenario import load_scenario


class StandInOutput:
    def __init__(self) -> None:
        self.phi_c_rad = 0.0
        self.gamma_c_rad = 0.0
        self.theta_rad = 0.0
        self.e_m = np.zeros(3)
        self.ftilde_m_s = np.zeros(3)
        self.w3_norm = 0.0
        self.e_h = 0.0
        self.gamma_op = 0
        self.ff_share = 0.0
        self.diverged = False
        self.first_nonfinite = ""


class StandInLaw:
    """φ_c = 0.1 rad, γ_c = 0.02 rad; records its inputs; charges `cost_ns` on the clock."""

    def __init__(self, clock: FakeClock, cost_ns: int = 0) -> None:
        self.clock = clock
        self.cost_ns = cost_ns
        self.kind = "proposed"
        self.calls = 0
        self.last_adj = None
        self.last_valid = None
        self.params = None  # the last ParamValues snapshot pushed by the loop
        self.param_pushes = 0
        self.rejoin_requests = 0
        self.rejoins_before_update = 0  # rejoin_requests as the last update() saw it
        self.raise_next = False

    def set_kind(self, kind: str) -> None:
        self.kind = kind

    def apply_params(self, p) -> None:
        self.params = p
        self.param_pushes += 1

    def request_rejoin(self) -> None:
        self.rejoin_requests += 1

    def update(self, time_usec, own, nbr, nbr_valid, adjacency_row, out) -> int:
        if self.raise_next:
            raise FloatingPointError("stand-in failure")
        self.calls += 1
        self.rejoins_before_update = self.rejoin_requests
        self.clock.t_ns += self.cost_ns
        self.last_time = time_usec
        self.last_own = own.copy()
        self.last_adj = adjacency_row.copy()
        self.last_valid = nbr_valid.copy()
        self.last_nbr = nbr.copy()
        out.phi_c_rad = 0.1
        out.gamma_c_rad = 0.02
        out.e_m[:] = own[:3] * 0.0 + 1.0
        return 0

    def publish_into(self, row) -> None:
        row[...] = 0.5


def scenario(name: str = "jsbsim-a", **overrides):
    return load_scenario(name, overrides or None)


def state(sysid: int = 1, time_usec: int = 0, z_m: float = 500.0, airspeed: float = 30.0,
          roll: float = 0.0) -> VehicleState:
    st = VehicleState(sysid)
    st.time_usec = time_usec
    st.x_m, st.y_m, st.z_m = 0.0, 0.0, z_m
    st.yaw_rad = 1.57
    st.roll_rad = roll
    st.airspeed_m_s = airspeed
    st.lat_deg, st.lon_deg, st.alt_m = 47.4, 8.5, z_m
    return st


def neighbour(sysid: int, value: float = 1.0, valid: bool = True) -> NeighbourState:
    ns = NeighbourState(sysid)
    ns.e_m = [value, value, value]
    ns.ftilde_m_s = [value] * 3
    ns.edot_m_s = [value] * 3
    ns.ftilde_dot_m_s2 = [value] * 3
    ns.valid = valid
    return ns


def make_loop(sc=None, sysid: int = 1, law_cost_ns: int = 0, pacing: str = "lockstep",
              gcs: bool = False, report_lines=None):
    sc = sc or scenario()
    clock = FakeClock()
    sim = FakePort()
    gports = [FakePort()] if gcs else []
    law = StandInLaw(clock, law_cost_ns)
    loop = VehicleLoop(sc, sysid, clock, sim_port=sim, gcs_ports=gports, pacing=pacing,
                       gc_mode="never", controller=law, controller_out=StandInOutput(),
                       log=lambda text: None, report_lines=report_lines)
    loop.start()
    return loop, clock, sim, law, gports


def feed_tick(loop, sim, clock, k: int, st=None, advance_us: int = 2000) -> None:
    """Deliver the simulator's state k and run the lockstep tick it triggers."""
    st = st or state(loop.sysid, k * 2000)
    st.time_usec = k * 2000
    sim.push_state(st)
    loop.poll()
    loop.tick(loop.rx_state.time_usec)
    clock.advance_us(advance_us)


class FakePort:
    """A port for tests: inputs are queued with `push_*`, outputs recorded in `sent` as
    (kind, payload) tuples."""

    def __init__(self) -> None:
        self.inbox: list[tuple[str, tuple]] = []
        self.sent: list[tuple[str, Any]] = []

    # inputs
    def push_state(self, st) -> None:
        from firmware_py.base.structs import VehicleState

        copy = VehicleState(st.sysid)
        copy.copy_from(st)
        self.inbox.append(("state", (copy,)))

    def push_neighbour(self, ns) -> None:
        import copy

        self.inbox.append(("neighbour", (copy.deepcopy(ns),)))

    def fds(self) -> list:
        return []  # nothing to select on: the test drives the loop

    def push(self, kind: str, *args) -> None:
        self.inbox.append((kind, args))

    def poll(self, loop, max_datagrams=None) -> None:
        items, self.inbox = self.inbox, []
        for kind, args in items:
            if kind == "state":
                loop.on_state(args[0], self)
            elif kind == "neighbour":
                loop.on_neighbour(args[0], self)
            elif kind == "param_request_list":
                loop.on_param_request_list(self)
            elif kind == "param_request_read":
                loop.on_param_request_read(self, *args)
            elif kind == "param_set":
                loop.on_param_set(self, *args)
            elif kind == "command_long":
                loop.on_command_long(self, *args)
            elif kind == "gcs":  # (message type, message object): gcs_protocol.py
                loop.gcs_protocol.on_message(self, *args)
            else:
                raise ValueError(kind)

    def of(self, kind: str) -> list:
        return [p for k, p in self.sent if k == kind]

    # outputs
    def send_actuator(self, cmd) -> None:
        self.sent.append(("actuator", (cmd.time_usec, cmd.aileron, cmd.elevator, cmd.throttle,
                                       cmd.rudder, cmd.phi_c_rad, cmd.gamma_c_rad, cmd.armed,
                                       tuple(cmd.pwm_us))))

    def send_neighbour(self, ns) -> None:
        self.sent.append(("neighbour", (ns.time_usec, tuple(ns.e_m), ns.valid)))

    def send_answer(self, ns, cmd=None) -> None:
        self.send_neighbour(ns)
        if cmd is not None:
            self.send_actuator(cmd)

    def send_telemetry(self, t) -> None:
        self.sent.append(("telemetry", (t.time_usec, tuple(t.e_m), t.controller, t.failsafe)))

    def send_heartbeat(self, base_mode: int, custom_mode: int, system_status: int) -> None:
        self.sent.append(("heartbeat", (base_mode, custom_mode, system_status)))

    def send_sys_status(self, load_permille: int, failsafe: bool, errors: int) -> None:
        self.sent.append(("sys_status", (load_permille, failsafe, errors)))

    def send_attitude(self, ms, roll, pitch, yaw, p, q, r) -> None:
        self.sent.append(("attitude", (ms, roll, pitch, yaw)))

    def send_global_position(self, ms, st) -> None:
        self.sent.append(("global_position", (ms, st.lat_deg, st.lon_deg, st.alt_m)))

    def send_statustext(self, severity: int, text: str) -> None:
        self.sent.append(("statustext", (severity, text)))

    def send_param_value(self, name: str, value: float, mav_type: int, count: int,
                         index: int) -> None:
        self.sent.append(("param_value", (name, value, mav_type, count, index)))

    def send_command_ack(self, command: int, result: int, target_sysid: int = 0,
                         target_compid: int = 0) -> None:
        self.sent.append(("command_ack", (command, result)))

    def send_named_value_float(self, ms: int, name: str, value: float) -> None:
        self.sent.append(("named_value_float", (name, value)))

    def send_gcs(self, name: str, *fields) -> None:
        self.sent.append(("gcs", (name, fields)))

    def send_protocol_version(self, version: int, min_version: int, max_version: int) -> None:
        self.sent.append(("gcs", ("protocol_version", (version, min_version, max_version))))

    def send_development(self, name: str, *fields) -> None:
        self.sent.append(("gcs", (name, fields)))
