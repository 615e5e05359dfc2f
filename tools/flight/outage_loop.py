"""An in-process formation with one vehicle out for a while: where does it come back?

N FormationControllers tick together as in tools/flight/closed_loop.py (the neighbours' NBR rows
and θ_j one tick old, each adjacency row masked by the rows' validity), on one of two airframes,
with a fault on one vehicle (`victim`, an index) between `out_s` and `back_s`:
* ``restart``: its firmware is dead. It publishes nothing (its neighbours drop it), the airframe
  flies what the simulator flies a vehicle that stopped answering (`sitl.on_timeout = "trim"`),
  and at `back_s` a new firmware starts: a fresh FormationController (its first tick is after
  t = 0, so it rejoins) and, on JSBSim, a fresh inner loop;
* ``disarm``: its law and inner loop run on, its NBR row says invalid (the firmware's
  flies_formation), and the airframe flies it disarmed; at `back_s` it is re-armed and its law
  asked to rejoin (`request_rejoin`, as vehicle.py does on the valid edge).
A vehicle back but not yet in its slot (`controller.rejoin_gate_m`) publishes invalid rows, as
vehicle.py does.

The two airframes:
* `KinematicAirframe`: model (1) with the (64) wind, plus the first-order airspeed hold of
  `run_closed_loop(airspeed_tau_s=...)` (model (1) holds V, so without one nothing moves a
  vehicle along its path). Dead: wings level at γ = 0 on its trim airspeed. Disarmed: the
  law's φ_c and γ_c, the wind-free airspeed dropping to `disarm_airspeed_m_s` (a throttle cut,
  crudely).
* `JSBSimAirframe`: the scenario's aircraft in `JSBSimBackend`, each flown by its firmware's
  InnerLoop. Dead: the aircraft's trim command. Disarmed: throttle cut and surfaces centred.

Not the full stack bit for bit: no MAVLink (no float32 wire rounding), no processes, no failsafe
stage. That is the point: the same fault, flown deterministically in one process, in seconds
(hil_tests/unit/firmware_py/core/test_rejoin_slot.py on model (1); benchmarks/rejoin_jsbsim.py
on the airframe). The full stack's fault tests land theirs on a chosen tick too, by pausing the
simulator (`formation sim --pause-at`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware_py.base.structs import ActuatorCommand, VehicleState
from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.core.graph import SwitchingGraph
from firmware_py.core.inner_loop import InnerLoop, InnerLoopOutput
from firmware_py.core.offsets import FormationOffsets
from sitl.disturbance import Disturbance
from sitl.kinematic import KinematicFleet

FAULTS = ("restart", "disarm")
# A bank command within this share of its limit counts as on the limit (the law's saturation
# returns the limit itself; the margin only keeps a rounding from hiding it)
BANK_AT_LIMIT = 0.999


class FlightFailed(RuntimeError):
    """The flight cannot go on: a controller reported a divergence, or the airframe a fault.
    Its text is one line naming which vehicle, or what, and when."""


@dataclass
class OutageFlight:
    """What `fly` recorded, every `record_every` ticks (`t_s`), and over every tick after the
    return."""
    t_s: np.ndarray  # [T] s
    slot_m: np.ndarray  # [T] the victim's formation origin p − Δp from the others' mean, m
    e_m: np.ndarray  # [T, n] every vehicle's |e_i| (the law's own error; one out keeps its last)
    victim_phi_c_rad: np.ndarray  # [T] the victim's bank command
    bank_at_limit_share: float  # of the ticks from its return, the victim's |φ_c| at its limit


class KinematicAirframe:
    """Model (1) with the (64) wind and a first-order airspeed hold (module docstring)."""

    def __init__(self, sc, *, airspeed_tau_s: float = 3.0,
                 disarm_airspeed_m_s: float = 24.0) -> None:
        n = sc.n_vehicles
        self.tick_us = int(sc.scenario.tick_us)
        self.fleet = KinematicFleet(sc)
        self.wind_model = Disturbance(sc.disturbance, n, sample_us=self.tick_us)
        self.wind = np.zeros((n, 3))
        self.phi_c, self.gamma_c = np.zeros(n), np.zeros(n)
        self.v_ref = np.array([v.airspeed_m_s for v in sc.vehicles], dtype=float)
        self.v_cmd = self.v_ref.copy()
        # V̇ = (V_cmd − V)/τ, exact for V_cmd held over the tick
        self.v_gain = 1.0 - math.exp(-self.tick_us * 1e-6 / airspeed_tau_s)
        self.disarm_airspeed_m_s = float(disarm_airspeed_m_s)

    def sense(self) -> None:
        pass  # the fleet's state rows are read where they are

    def own_state(self, i: int) -> np.ndarray:
        return self.fleet.state[i]

    def position_m(self, i: int) -> np.ndarray:
        return self.fleet.state[i, 0:3]

    def fly_dead(self, i: int) -> None:
        self.phi_c[i] = 0.0
        self.gamma_c[i] = 0.0
        self.v_cmd[i] = self.v_ref[i]

    def fly_law(self, i: int, out: ControlOutput, disarmed: bool) -> None:
        self.phi_c[i] = out.phi_c_rad
        self.gamma_c[i] = out.gamma_c_rad
        # a non-finite correction is dropped, as the firmware drops it (vehicle.py, _run_law)
        dv = float(out.airspeed_corr_m_s)
        self.v_cmd[i] = (self.disarm_airspeed_m_s if disarmed
                         else self.v_ref[i] + (dv if math.isfinite(dv) else 0.0))

    def restart(self, i: int) -> None:
        pass  # model (1) has no inner loop to start again

    def step(self, t_us: int) -> None:
        self.wind_model.eval_into(t_us, self.wind)  # the wind of (64) held over the tick
        self.fleet.step(self.tick_us, self.phi_c, self.gamma_c, self.wind)
        state = self.fleet.state
        for i in range(state.shape[0]):
            state[i, 5] += self.v_gain * (self.v_cmd[i] - state[i, 5])

    def close(self) -> None:
        pass


class JSBSimAirframe:
    """The scenario's aircraft in JSBSim, each under its firmware's inner loop (module
    docstring)."""

    def __init__(self, sc) -> None:
        from sitl.jsbsim_backend import JSBSimBackend  # JSBSim loads only for this airframe

        self.sc = sc
        n = sc.n_vehicles
        self.tick_us = int(sc.scenario.tick_us)
        self.backend = JSBSimBackend(sc)
        self.backend.reset()
        self.inners = [InnerLoop.of_vehicle(sc, i) for i in range(n)]
        self.iouts = [InnerLoopOutput() for _ in range(n)]
        self.cmds = [ActuatorCommand(s) for s in self.backend.sysids]
        self.states = [VehicleState() for _ in range(n)]
        self.v_ref = [float(v.airspeed_m_s) for v in sc.vehicles]
        self.own = np.zeros(6)
        self.pos = np.zeros(3)

    def sense(self) -> None:
        for i, st in enumerate(self.states):
            self.backend.write_state(i, st)

    def own_state(self, i: int) -> np.ndarray:
        st = self.states[i]
        self.own[:] = (st.x_m, st.y_m, st.z_m, st.yaw_rad, st.gamma_rad, st.airspeed_m_s)
        return self.own

    def position_m(self, i: int) -> np.ndarray:
        st = self.states[i]
        self.pos[:] = (st.x_m, st.y_m, st.z_m)
        return self.pos

    def fly_dead(self, i: int) -> None:
        c = self.cmds[i]
        c.aileron, c.elevator, c.throttle, c.rudder = (float(x) for x in self.backend.trim_cmd[i])

    def fly_law(self, i: int, out: ControlOutput, disarmed: bool) -> None:
        dv = float(out.airspeed_corr_m_s)
        inner = self.inners[i]
        inner.airspeed_ref_m_s = self.v_ref[i] + (dv if math.isfinite(dv) else 0.0)
        io = self.iouts[i]
        inner.update(self.tick_us, out.phi_c_rad, out.gamma_c_rad, self.states[i], io)
        c = self.cmds[i]
        if disarmed:  # throttle cut, surfaces centred; the law and the inner loop run on
            c.aileron = c.elevator = c.throttle = c.rudder = 0.0
        else:
            c.aileron, c.elevator, c.throttle, c.rudder = (io.aileron, io.elevator, io.throttle,
                                                           io.rudder)

    def restart(self, i: int) -> None:
        self.inners[i] = InnerLoop.of_vehicle(self.sc, i)

    def step(self, t_us: int) -> None:
        self.backend.step(self.tick_us, self.cmds)
        if self.backend.fault is not None:
            raise FlightFailed(f"JSBSim at t = {t_us / 1e6:.3f} s: {self.backend.fault}")

    def close(self) -> None:
        self.backend.close()


def fly(sc, kind: str, victim: int, out_s: float, back_s: float, end_s: float, *,  # noqa: PLR0915 -- one scripted flight, read top to bottom
        airframe=None, fault: str = "restart", record_every: int = 50) -> OutageFlight:
    """Fly `sc` under controller `kind` to `end_s`, vehicle `victim` out from `out_s` to `back_s`
    (module docstring); `airframe` (default: a KinematicAirframe of `sc`) is closed at the end.
    Raises FlightFailed when a controller diverges or the airframe fails."""
    if fault not in FAULTS:
        raise ValueError(f"fault {fault!r}: expected one of {', '.join(FAULTS)}")
    air = airframe if airframe is not None else KinematicAirframe(sc)
    n = sc.n_vehicles
    tick = int(sc.scenario.tick_us)
    dt = tick * 1e-6
    ctrls = [FormationController(sc, i, kind) for i in range(n)]
    outs = [ControlOutput() for _ in range(n)]
    graph = SwitchingGraph(sc.graph, n)
    offsets = FormationOffsets(sc.formation, n)
    nbr_prev, nbr_next = np.zeros((n, 4, 3)), np.zeros((n, 4, 3))
    th_prev, th_next = np.zeros(n), np.zeros(n)
    valid_prev, valid_next = np.zeros(n, bool), np.zeros(n, bool)
    adj = np.zeros(n)
    dp, dpd, dpdd = np.zeros(3), np.zeros(3), np.zeros(3)
    origin = np.zeros((n, 3))
    others = [j for j in range(n) if j != victim]
    phi_limit = BANK_AT_LIMIT * float(sc.limits.phi_max_rad)
    ts, slot, err, phis = [], [], [], []
    ticks_back = ticks_at_limit = 0
    k_out, k_back = int(round(out_s / dt)), int(round(back_s / dt))
    try:
        for k in range(int(round(end_s / dt))):
            t_us = k * tick
            graph.update(t_us)
            A = graph.adjacency
            air.sense()
            for i in range(n):
                if i == victim and k == k_back:
                    if fault == "restart":  # the restarted firmware: a fresh law (and inner loop)
                        ctrls[i] = FormationController(sc, i, kind)
                        air.restart(i)
                    else:  # re-armed: the running law rejoins
                        ctrls[i].request_rejoin()
                out_now = i == victim and k_out <= k < k_back
                if out_now and fault == "restart":  # dead: no row, the simulator's command
                    valid_next[i] = False
                    air.fly_dead(i)
                    continue
                np.multiply(A[i], valid_prev, out=adj)
                adj[i] = 0.0
                o = outs[i]
                ctrls[i].update(t_us, air.own_state(i), nbr_prev, valid_prev, adj, o,
                                nbr_theta=th_prev)
                if o.diverged:
                    raise FlightFailed(f"UAV {i + 1} diverged at t = {t_us / 1e6:.3f} s "
                                       f"({o.first_nonfinite or 'controller'})")
                ctrls[i].publish_into(nbr_next[i])
                th_next[i] = o.theta_rad
                valid_next[i] = not out_now and not ctrls[i].joining
                air.fly_law(i, o, disarmed=out_now)
                if i == victim and k >= k_back:
                    ticks_back += 1
                    ticks_at_limit += abs(o.phi_c_rad) >= phi_limit
            if k % record_every == 0:
                for i in range(n):
                    offsets.eval_into(t_us * 1e-6, i, dp, dpd, dpdd)
                    origin[i] = air.position_m(i) - dp
                ts.append(t_us * 1e-6)
                slot.append(float(np.linalg.norm(origin[victim] - origin[others].mean(axis=0))))
                err.append([float(np.linalg.norm(o.e_m)) for o in outs])
                phis.append(outs[victim].phi_c_rad)
            air.step(t_us)
            nbr_prev, nbr_next = nbr_next, nbr_prev
            th_prev, th_next = th_next, th_prev
            valid_prev, valid_next = valid_next, valid_prev
    finally:
        air.close()
    return OutageFlight(np.array(ts), np.array(slot), np.array(err), np.array(phis),
                        ticks_at_limit / ticks_back if ticks_back else math.nan)


def time_back_s(ts, slot, back_s: float, within_m: float = 2.0) -> float:
    """Seconds after back_s until the slot error is within `within_m` for good (NaN: never)."""
    after = ts >= back_s
    t, s = ts[after], slot[after]
    outside = np.flatnonzero(s > within_m)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == s.size - 1:
        return math.nan
    return float(t[last + 1] - back_s)
