"""A firmware restarted in flight, on the JSBSim airframe, in one process: where does it come back?

    python3 benchmarks/rejoin_jsbsim.py [--kind KIND] [--out-s 10.5 10.8 11.1] [--trim-s 7]
                                        [--fault restart|disarm] [--end-s 90]
                                        [--set SECTION.FIELD=VALUE ...] [--trace-every-s S]

The full stack's kill-and-restart (hil_tests/faults/test_hil_faults.py) depends on the wall-clock
instant of the kill, so each flight comes back from somewhere else (22–159 m off its path,
docs/controller.md "From further off"). This flies the same fault deterministically, without
MAVLink or processes: the jsbsim-b scenario's three J3Cubs in `JSBSimBackend`, each with its
own `FormationController` and `InnerLoop` (the firmware's law and inner loop, the NBR rows and θ_j
one tick old, as in lockstep), the victim (UAV 3) on trim from `out_s` for `trim_s` (a dead
firmware: the simulator flies its trim command, its neighbours drop it), then a fresh controller
and inner loop (a restarted firmware: its first tick is after t = 0, so it rejoins). Not the stack
bit for bit (no float32 wire rounding, no failsafe stage); the same airframe, laws and gains.
`--fault disarm` flies a re-arm instead: throttle cut and surfaces centred while out (the law and
the inner loop running on, its NBR row invalid), then `request_rejoin` on the running law.

For each out_s it prints: how far from its slot the victim came back (its formation origin
against the others' mean, at its return), the time until it is within 2 m of its slot for good,
its max |e| over the last 10 s, the others' max |e| after the return (and over the flight before
the fault, past the transient), and the share of ticks after the return with the bank command at
its limit. Prints figures; asserts nothing.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from firmware_py.base.structs import ActuatorCommand, VehicleState  # noqa: E402
from firmware_py.core.formation import ControlOutput, FormationController  # noqa: E402
from firmware_py.core.graph import SwitchingGraph  # noqa: E402
from firmware_py.core.inner_loop import InnerLoop, InnerLoopOutput  # noqa: E402
from firmware_py.core.offsets import FormationOffsets  # noqa: E402
from firmware_py.scenario import load_scenario  # noqa: E402
from hil_tests.support.outage_loop import time_back_s  # noqa: E402
from sitl.jsbsim_backend import JSBSimBackend  # noqa: E402


def _inner(sc, i: int) -> InnerLoop:
    v = sc.vehicles[i]
    return InnerLoop(sc.inner_loop, v.airspeed_m_s, gamma_max_rad=sc.limits.gamma_max_rad,
                     gamma_trim_rad=v.gamma_rad)


def fly(sc, kind: str, victim: int, out_s: float, trim_s: float, end_s: float,  # noqa: C901, PLR0912, PLR0915 -- one scripted flight, read top to bottom
        fault: str = "restart") -> dict:
    n = sc.n_vehicles
    tick = int(sc.scenario.tick_us)
    dt = tick * 1e-6
    backend = JSBSimBackend(sc)
    backend.reset()
    ctrls = [FormationController(sc, i, kind) for i in range(n)]
    inners = [_inner(sc, i) for i in range(n)]
    outs = [ControlOutput() for _ in range(n)]
    iouts = [InnerLoopOutput() for _ in range(n)]
    cmds = [ActuatorCommand(s) for s in backend.sysids]
    states = [VehicleState() for _ in range(n)]
    graph = SwitchingGraph(sc.graph, n)
    offsets = FormationOffsets(sc.formation, n)
    v_ref = [float(v.airspeed_m_s) for v in sc.vehicles]
    nbr_prev, nbr_next = np.zeros((n, 4, 3)), np.zeros((n, 4, 3))
    th_prev, th_next = np.zeros(n), np.zeros(n)
    valid_prev, valid_next = np.zeros(n, bool), np.zeros(n, bool)
    adj = np.zeros(n)
    own = np.zeros(6)
    dp, dpd, dpdd = np.zeros(3), np.zeros(3), np.zeros(3)
    k_out, k_back = int(round(out_s / dt)), int(round((out_s + trim_s) / dt))
    ts, slot, err, sat, phis = [], [], [], [], []
    phi_max = float(sc.limits.phi_max_rad)
    for k in range(int(round(end_s / dt))):
        t_us = k * tick
        graph.update(t_us)
        A = graph.adjacency
        for i in range(n):
            backend.write_state(i, states[i])
        for i in range(n):
            st = states[i]
            if i == victim and k == k_back:
                if fault == "restart":  # the restarted firmware: a fresh law and inner loop
                    ctrls[i] = FormationController(sc, i, kind)
                    inners[i] = _inner(sc, i)
                else:  # re-armed: the running law rejoins (vehicle.py, on the valid edge)
                    ctrls[i].request_rejoin()
            disarmed = fault == "disarm" and i == victim and k_out <= k < k_back
            if fault == "restart" and i == victim and k_out <= k < k_back:  # dead: trim, no row
                valid_next[i] = False
                c = cmds[i]
                c.aileron, c.elevator, c.throttle, c.rudder = (float(x)
                                                               for x in backend.trim_cmd[i])
                continue
            own[:] = (st.x_m, st.y_m, st.z_m, st.yaw_rad, st.gamma_rad, st.airspeed_m_s)
            np.multiply(A[i], valid_prev, out=adj)
            adj[i] = 0.0
            o = outs[i]
            ctrls[i].update(t_us, own, nbr_prev, valid_prev, adj, o, nbr_theta=th_prev)
            if o.diverged:
                raise SystemExit(f"UAV {i + 1} diverged at t = {t_us / 1e6:.3f} s")
            ctrls[i].publish_into(nbr_next[i])
            th_next[i] = o.theta_rad
            valid_next[i] = not disarmed and not ctrls[i].joining
            dv = float(o.airspeed_corr_m_s)
            inners[i].airspeed_ref_m_s = v_ref[i] + (dv if math.isfinite(dv) else 0.0)
            io = iouts[i]
            inners[i].update(tick, o.phi_c_rad, o.gamma_c_rad, st, io)
            c = cmds[i]
            if disarmed:  # throttle cut, surfaces centred; the law and inner loop run on
                c.aileron = c.elevator = c.throttle = c.rudder = 0.0
            else:
                c.aileron, c.elevator, c.throttle, c.rudder = (io.aileron, io.elevator,
                                                               io.throttle, io.rudder)
            if i == victim and k >= k_back:
                sat.append(abs(o.phi_c_rad) >= 0.999 * phi_max)
        if k % 50 == 0:
            origin = np.zeros((n, 3))
            for i in range(n):
                offsets.eval_into(t_us * 1e-6, i, dp, dpd, dpdd)
                origin[i] = (states[i].x_m, states[i].y_m, states[i].z_m) - dp
            others = [j for j in range(n) if j != victim]
            ts.append(t_us * 1e-6)
            slot.append(float(np.linalg.norm(origin[victim] - origin[others].mean(axis=0))))
            err.append([float(np.linalg.norm(o.e_m)) for o in outs])
            phis.append(outs[victim].phi_c_rad)
        backend.step(tick, cmds)
        if backend.fault is not None:
            raise SystemExit(backend.fault)
        nbr_prev, nbr_next = nbr_next, nbr_prev
        th_prev, th_next = th_next, th_prev
        valid_prev, valid_next = valid_next, valid_prev
    backend.close()
    ts, slot, err = np.array(ts), np.array(slot), np.array(err)
    back_s = out_s + trim_s
    after = ts >= back_s
    t_in = time_back_s(ts, slot, back_s)  # within 2 m for good, as the slot tests measure it
    others = [j for j in range(n) if j != victim]
    back_e = float(slot[after][0])
    return {"out_s": out_s, "back_e_m": back_e, "in_slot_after_s": t_in,
            "victim_last10_max_e_m": float(err[ts >= end_s - 10, victim].max()),
            "others_after_max_e_m": float(err[after][:, others].max()),
            "others_before_max_e_m": float(err[(ts > sc.scenario.transient_s) & (ts < out_s)]
                                           [:, others].max()) if out_s > sc.scenario.transient_s
            else math.nan,
            "bank_saturated_share": float(np.mean(sat)) if sat else math.nan,
            "series": (ts, slot, err[:, victim], np.array(phis))}


def _bad(text: str) -> int:
    print(f"rejoin_jsbsim.py: {text}", file=sys.stderr)
    return 2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="jsbsim-b")
    ap.add_argument("--kind", default=None, help="controller (default: the scenario's)")
    ap.add_argument("--out-s", type=float, nargs="+", default=[10.5, 10.8, 11.1])
    ap.add_argument("--trim-s", type=float, default=7.0,
                    help="how long the victim is out (on trim, or gliding when disarmed)")
    ap.add_argument("--fault", choices=("restart", "disarm"), default="restart",
                    help="restart: its firmware dead, the simulator flies its trim, then a fresh "
                         "firmware; disarm: throttle cut and surfaces centred, then re-armed")
    ap.add_argument("--end-s", type=float, default=90.0)
    ap.add_argument("--trace-every-s", type=float, default=0.0,
                    help="also print the victim's slot error, |e| and bank command this often")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    a = ap.parse_args()
    from firmware_py.base.errors import UserError
    from tools.flight.replay import param_overrides
    from tools.flight.scenario_toml import rebuild
    try:
        sc = load_scenario(a.scenario)
        if a.set:
            sc = rebuild(sc, param_overrides(a.set))
    except UserError as exc:  # a ScenarioError too: one line naming what was wrong
        return _bad(str(exc))
    late = [t for t in a.out_s if t < 0.0 or t + a.trim_s + 10.0 > a.end_s]
    if late or a.trim_s <= 0.0:
        return _bad(f"--out-s {late[0] if late else a.out_s[0]:g}: out at t >= 0 for --trim-s "
                    f"{a.trim_s:g} s > 0, leaving at least 10 s of flight before --end-s "
                    f"{a.end_s:g}")
    kind = a.kind or sc.controller.kind
    what = "on trim" if a.fault == "restart" else "disarmed"
    print(f"{a.scenario}, {kind}, UAV 3 {what} for {a.trim_s} s from each out_s, flown to "
          f"{a.end_s} s; set: {a.set or '-'}")
    for out_s in a.out_s:
        c0 = time.process_time()
        r = fly(sc, kind, sc.n_vehicles - 1, out_s, a.trim_s, a.end_s, a.fault)
        print(f"out {out_s:5.2f} s: back {r['back_e_m']:6.1f} m from its slot, in its slot "
              f"{r['in_slot_after_s']:5.1f} s after, its max |e| over the last 10 s "
              f"{r['victim_last10_max_e_m']:6.1f} m, the others' after its return "
              f"{r['others_after_max_e_m']:5.2f} m (before {r['others_before_max_e_m']:.2f}), "
              f"bank at its limit {100 * r['bank_saturated_share']:4.1f} % "
              f"({time.process_time() - c0:.0f} s CPU)", flush=True)
        if a.trace_every_s > 0:
            ts, slot, e, phi = r["series"]
            step = max(1, int(round(a.trace_every_s / (ts[1] - ts[0]))))
            for j in range(0, ts.size, step):
                print(f"    t {ts[j]:6.1f} s  slot {slot[j]:6.1f} m  |e| {e[j]:6.1f} m  "
                      f"phi_c {math.degrees(phi[j]):6.1f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
