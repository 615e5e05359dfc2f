"""An in-process kinematic loop with one vehicle's firmware out for a while (tests only).

Like tools/flight/closed_loop.py (neighbours' rows and θ_j one tick old, model (1) with the
(64) wind), plus the airspeed hold of `run_closed_loop(airspeed_tau_s=...)`, and a fault on
one vehicle (`victim`, an index) between `out_s` and `back_s`:
* ``restart``: its firmware is dead: it publishes nothing (its neighbours drop it), the simulator
  flies it wings level at γ = 0 (`sitl.on_timeout = "trim"`), and at `back_s` a new
  FormationController starts (a restarted firmware: its first tick is after t = 0);
* ``disarm``: its law keeps running but it says `valid = False` (the firmware's flies_formation),
  and the wind-free airspeed drops to `disarm_airspeed_m_s` (a throttle cut, crudely); at
  `back_s` it is re-armed and its law is asked to rejoin (request_rejoin, as vehicle.py does on
  the valid edge).

`fly(...)` returns (t_s, slot_error_m[T]) of the victim, where the slot error is the distance of
its formation origin p − Δp from the mean origin of the others: 0 when it is in its slot of the
others' formation; with `with_error=True` also every vehicle's |e_i| (the law's own error, m,
[T, n]; a vehicle out of the formation keeps its last).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.core.graph import SwitchingGraph
from firmware_py.core.offsets import FormationOffsets
from sitl.disturbance import Disturbance
from sitl.kinematic import KinematicFleet


def fly(sc, kind: str, victim: int, out_s: float, back_s: float, end_s: float, *,  # noqa: PLR0915 -- one scripted flight, read top to bottom
        fault: str = "restart", airspeed_tau_s: float = 3.0, disarm_airspeed_m_s: float = 24.0,
        record_every: int = 50, with_error: bool = False):
    n = sc.n_vehicles
    tick = int(sc.scenario.tick_us)
    dt = tick * 1e-6
    ctrls = [FormationController(sc, i, kind) for i in range(n)]
    outs = [ControlOutput() for _ in range(n)]
    graph = SwitchingGraph(sc.graph, n)
    fleet = KinematicFleet(sc)
    wind_model = Disturbance(sc.disturbance, n, sample_us=tick)
    offsets = FormationOffsets(sc.formation, n)
    nbr_prev, nbr_next = np.zeros((n, 4, 3)), np.zeros((n, 4, 3))
    th_prev, th_next = np.zeros(n), np.zeros(n)
    valid_prev, valid_next = np.zeros(n, bool), np.zeros(n, bool)
    adj = np.zeros(n)
    phi_c, gamma_c, wind = np.zeros(n), np.zeros(n), np.zeros((n, 3))
    v_ref = np.array([v.airspeed_m_s for v in sc.vehicles], dtype=float)
    v_cmd = v_ref.copy()
    v_gain = 1.0 - math.exp(-dt / airspeed_tau_s)
    dp = np.zeros(3); dpd = np.zeros(3); dpdd = np.zeros(3)
    origin = np.zeros((n, 3))
    ts, slot, err = [], [], []
    k_out, k_back = int(round(out_s / dt)), int(round(back_s / dt))
    for k in range(int(round(end_s / dt))):
        t_us = k * tick
        graph.update(t_us)
        A = graph.adjacency
        state = fleet.state
        for i in range(n):
            out_now = i == victim and k_out <= k < k_back
            if i == victim and k == k_back:
                if fault == "restart":
                    ctrls[i] = FormationController(sc, i, kind)  # the restarted firmware
                else:
                    ctrls[i].request_rejoin()
            if out_now and fault == "restart":
                valid_next[i] = False
                phi_c[i] = 0.0
                gamma_c[i] = 0.0
                v_cmd[i] = v_ref[i]
                continue
            np.multiply(A[i], valid_prev, out=adj)
            adj[i] = 0.0
            o = outs[i]
            ctrls[i].update(t_us, state[i], nbr_prev, valid_prev, adj, o, nbr_theta=th_prev)
            assert not o.diverged, (i, t_us, o.first_nonfinite)
            ctrls[i].publish_into(nbr_next[i])
            th_next[i] = o.theta_rad
            # disarmed: the law runs, the row says invalid; back but not yet in its slot
            # (controller.rejoin_gate_m): the same, as vehicle.py publishes it
            valid_next[i] = not out_now and not ctrls[i].joining
            phi_c[i] = o.phi_c_rad
            gamma_c[i] = o.gamma_c_rad
            v_cmd[i] = (disarm_airspeed_m_s if out_now else v_ref[i]) + (
                0.0 if out_now else o.airspeed_corr_m_s)
        if k % record_every == 0:
            for i in range(n):
                offsets.eval_into(t_us * 1e-6, i, dp, dpd, dpdd)
                origin[i] = state[i, 0:3] - dp
            others = [j for j in range(n) if j != victim]
            ts.append(t_us * 1e-6)
            slot.append(float(np.linalg.norm(origin[victim] - origin[others].mean(axis=0))))
            err.append([float(np.linalg.norm(o.e_m)) for o in outs])
        wind_model.eval_into(t_us, wind)
        fleet.step(tick, phi_c, gamma_c, wind)
        for i in range(n):
            fleet.state[i, 5] += v_gain * (v_cmd[i] - fleet.state[i, 5])
        nbr_prev, nbr_next = nbr_next, nbr_prev
        th_prev, th_next = th_next, th_prev
        valid_prev, valid_next = valid_next, valid_prev
    if with_error:
        return np.array(ts), np.array(slot), np.array(err)
    return np.array(ts), np.array(slot)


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
