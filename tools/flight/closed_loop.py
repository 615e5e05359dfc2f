"""The in-process kinematic closed loop: N FormationControllers and the kinematic fleet, no MAVLink.

Each tick k (time_usec = k · tick_us):
1. the switching graph gives the current topology;
2. every controller i gets its own state (the fleet's row at tick k), the neighbours' published
   rows from tick k−1 (one tick old, as they would arrive over the network; at tick 0 nobody has
   published yet, so every neighbour is invalid and its a_ij is zeroed), and its adjacency row;
   with controller.path_sync = consensus also the neighbours' θ_j of tick k−1 (the NBR rows'
   theta_rad; with wire_float32 as the wire carries it, a float32 pair hi + lo);
3. every controller publishes its row (and θ) for tick k+1 to read;
4. the fleet steps one tick with the commands φ_c, γ_c and the wind of (64) at tick k (held).
The Table III metrics are accumulated on every tick; the time series are stored every
`record_every` ticks. A divergence (a controller reporting `out.diverged`, a non-finite state or
command, or an error beyond `blowup_m`) ends the run: the result says when, which vehicle and the
first non-finite quantity, and keeps the series up to that tick. Nothing is hidden: the metrics of
a diverged run are those of the ticks flown, and `diverged` is set.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numba import njit

from firmware_py.base.errors import UserError
from firmware_py.core.blocks import (
    FM_PUB,
    I_SYNC_ACTIVE,
    I_SYNC_ON,
    O_AIRSPEED_CORR,
    O_DIVERGED,
    O_E,
    O_GAMMA_C,
    O_PHI_C,
    O_THETA,
    guard_cache,
)
from firmware_py.core.formation import ControlOutput, FormationController, formation_step
from firmware_py.core.graph import SwitchingGraph
from sitl.disturbance import Disturbance
from sitl.kinematic import KinematicFleet
from tools.analysis.metrics import TrackingMetrics

# Series stored every `record_every` ticks, name -> shape after (T, N).
SERIES = {
    "state": (6,), "e_m": (3,), "ftilde_m_s": (3,), "u": (3,), "u_fb": (3,), "u_ff": (3,),
    "fid_ff": (3,), "wind_m_s": (3,), "target_m": (3,),
    "phi_c_rad": (), "gamma_c_rad": (), "mu_rad_s2": (), "theta_rad": (), "theta_dot_rad_s": (),
    "w3_norm": (), "e_h": (), "gamma_op": (), "ff_share": (),
}
_SCALARS = ("phi_c_rad", "gamma_c_rad", "mu_rad_s2", "theta_rad", "theta_dot_rad_s",
            "w3_norm", "e_h", "gamma_op", "ff_share")
_VECTORS = ("e_m", "ftilde_m_s", "u", "u_fb", "u_ff", "fid_ff")

BLOWUP_M = 1e5  # a tracking error beyond 100 km is a divergence even while still finite
# A wall-clock deadline (`deadline_s`) is checked every this many ticks: a tick costs ~0.1–1 ms of
# Python, so the check (one time.monotonic() call) is free and the overrun is a fraction of a
# second at most.
DEADLINE_CHECK_TICKS = 256


class RunTimedOut(TimeoutError):
    """A run stopped at its wall-clock deadline (`run_closed_loop(deadline_s=...)`, and the
    campaign's SITL runner when `formation fly` times out). Not a divergence: the run did not
    end, so it has no result; what is known is how far it got."""

    def __init__(self, message: str, *, sim_s_run: float | None = None,
                 sim_s_planned: float | None = None):
        super().__init__(message)
        self.sim_s_run = sim_s_run
        self.sim_s_planned = sim_s_planned


@dataclass
class ClosedLoopResult:
    kind: str
    scenario_name: str
    sysids: tuple[int, ...]
    tick_us: int
    n_ticks_planned: int
    n_ticks_run: int = 0
    metrics: dict = field(default_factory=dict)
    diverged: bool = False
    diverged_at_s: float | None = None
    diverged_vehicle: int | None = None
    first_nonfinite: str | None = None
    divergence_reason: str | None = None
    rejected_inputs: list[int] = field(default_factory=list)
    refused_switches: int = 0
    wall_s: float = 0.0
    record_every: int = 10
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    series: dict[str, np.ndarray] = field(default_factory=dict)

    def __getattr__(self, name):  # result.e_m, result.state, ... are the series
        series = self.__dict__.get("series", {})
        if name in series:
            return series[name]
        raise AttributeError(name)

    def save_series(self, path) -> None:
        """The decimated time series as a compressed .npz (t_s, sysids and every SERIES array)."""
        try:
            np.savez_compressed(path, t_s=self.t_s, sysids=np.array(self.sysids), **self.series)
        except OSError as exc:
            raise UserError(f"cannot write {path}: {exc.strerror or exc}") from None

    def summary(self) -> dict:
        """JSON-ready divergence and bookkeeping facts (what metrics.json records beside
        metrics)."""
        return {
            "diverged": self.diverged,
            "diverged_at_s": self.diverged_at_s,
            "diverged_vehicle": self.diverged_vehicle,
            "first_nonfinite": self.first_nonfinite,
            "divergence_reason": self.divergence_reason,
            "sim_s_run": self.n_ticks_run * self.tick_us * 1e-6,
            "sim_s_planned": self.n_ticks_planned * self.tick_us * 1e-6,
            "rejected_inputs": list(self.rejected_inputs),
            "refused_switches": self.refused_switches,
            "wall_s": round(self.wall_s, 3),
        }


def _first_nonfinite_state(row: np.ndarray) -> str | None:
    names = ("x_m", "y_m", "z_m", "psi_rad", "gamma_rad", "airspeed_m_s")
    for k, name in enumerate(names):
        if not math.isfinite(row[k]):
            return f"state.{name}"
    return None


@njit(cache=True)
def _laws_tick(Fs, IBs, EFs, EIs, Os, t_us, own_in, nbr_in, nbr_valid, adjacency, th_in,
               sync_on, no_theta, adj_row, nbr_next, th_next, phi_c, gamma_c, v_ref, v_cmd,
               e_now, rejected, blowup_m):
    """Steps 2–3 of the module docstring for every vehicle, compiled, and the tick's divergence
    check: the loop over the controllers that `run_closed_loop` otherwise writes out in Python,
    with each controller's `FormationController.update` (its `formation_step` on its own blocks)
    and `publish_into` inlined. The same operations in the same order, so the same bits.
    Returns the index of the first vehicle whose controller reported a divergence (its outputs
    and the later vehicles' left as they are, as the Python loop breaks there); else -2 when a
    command is non-finite or an error is beyond `blowup_m` or non-finite (the caller names
    which); else -1."""
    n = own_in.shape[0]
    for i in range(n):
        for j in range(n):  # np.multiply(adjacency[i], nbr_valid): the bool taken as 1.0 / 0.0
            adj_row[j] = adjacency[i, j] * (1.0 if nbr_valid[j] else 0.0)
        adj_row[i] = 0.0
        IB = IBs[i]
        O = Os[i]
        if sync_on[i]:
            IB[I_SYNC_ACTIVE] = IB[I_SYNC_ON]
            status = formation_step(Fs[i], IB, EFs[i], EIs[i], O, t_us, own_in[i], nbr_in,
                                    nbr_valid, adj_row, th_in)
        else:
            IB[I_SYNC_ACTIVE] = 0
            status = formation_step(Fs[i], IB, EFs[i], EIs[i], O, t_us, own_in[i], nbr_in,
                                    nbr_valid, adj_row, no_theta)
        if O[O_DIVERGED] != 0.0:
            return i
        if status != 0:
            rejected[i] += 1
        F = Fs[i]
        for q in range(4):
            for c in range(3):
                nbr_next[i, q, c] = F[FM_PUB + 3 * q + c]
        th_next[i] = O[O_THETA]
        phi_c[i] = O[O_PHI_C]
        gamma_c[i] = O[O_GAMMA_C]
        v_cmd[i] = v_ref[i] + O[O_AIRSPEED_CORR]
        for c in range(3):
            e_now[i, c] = O[O_E + c]
    return -1 if _tick_ok(phi_c, gamma_c, e_now, blowup_m) else -2


@njit(cache=True)
def _tick_ok(phi_c, gamma_c, e_now, blowup_m):
    """The tick's divergence check: every command finite and every |error| ≤ blowup_m (NaN
    fails `<=`, so this also catches a non-finite error)."""
    for i in range(e_now.shape[0]):
        if not (math.isfinite(phi_c[i]) and math.isfinite(gamma_c[i])):
            return False
        for c in range(3):
            if not abs(e_now[i, c]) <= blowup_m:
                return False
    return True


# _laws_tick has formation_step, a kernel of another file, compiled into it
guard_cache(__file__, _laws_tick, _tick_ok)


def _name_divergence(n, phi_c, gamma_c, e_now, blowup_m, t_us):
    """The rare path of the tick's divergence check: (vehicle, quantity, reason, time) of the
    first vehicle with a non-finite command, or a non-finite error or one beyond blowup_m;
    None if there is none."""
    for i in range(n):
        if not (math.isfinite(phi_c[i]) and math.isfinite(gamma_c[i])):
            return (i, "phi_c_rad" if not math.isfinite(phi_c[i]) else "gamma_c_rad",
                    "non-finite command", t_us)
        if not np.isfinite(e_now[i]).all():
            return (i, "e_m", "non-finite tracking error", t_us)
        if np.abs(e_now[i]).max() > blowup_m:
            return (i, "e_m", f"tracking error beyond {blowup_m:g} m", t_us)
    return None  # only a NaN blowup_m fails every `<=` with nothing to name


def _compiled_laws(ctrls) -> bool:
    """Whether the controllers' tick can run as `_laws_tick`: every one a FormationController
    whose update and publish_into are the class's own. A test's recording subclass or wrapper
    keeps the Python loop, which calls its methods."""
    return all(isinstance(c, FormationController)
               and type(c).update is FormationController.update
               and type(c).publish_into is FormationController.publish_into for c in ctrls)


def run_closed_loop(scenario, kind: str, *, progress: Callable[[int], None] | None = None,  # noqa: C901, PLR0915 -- the closed-loop simulation; not split yet
                    record_every: int = 10, blowup_m: float = BLOWUP_M,
                    progress_every: int = 500, controller_factory=None,
                    wire_float32: bool = False, deadline_s: float | None = None,
                    airspeed_tau_s: float | None = None) -> ClosedLoopResult:
    """Fly `scenario` with every vehicle under controller `kind`; see the module docstring.

    `progress(n)` is called with the number of ticks done since its last call (tqdm's `update`).
    `controller_factory(scenario, index, kind)` builds each vehicle's controller (default:
    `FormationController`); tests pass a subclass that records what it was given.
    `wire_float32=True` rounds to float32 whatever the full stack carries as float32 over
    MAVLink (docs/contracts.md, mavlink_bridge/codec.py): each controller's own state
    [x, y, z, ψ, γ, V] (LOCAL_POSITION_NED_COV), the neighbours' rows e, f̃, ė, f̃̇ (NBR) and the
    commands φ_c, γ_c the fleet flies (HIL_ACTUATOR_CONTROLS). With it the loop is the full
    stack's lockstep flight on the kinematic backend, bit for bit; without it (the default)
    everything stays float64. The proposed law amplifies that rounding (docs/reproduction.md,
    "Sensitivity to float32 rounding"), so a like-for-like comparison with the stack needs it.
    `deadline_s` (a `time.monotonic()` instant) stops the run with RunTimedOut once passed,
    checked every DEADLINE_CHECK_TICKS ticks (cooperative: works in a Dask worker thread, where
    no signal can interrupt it).
    `airspeed_tau_s` (None: the scenario's `sitl.kinematic_airspeed_tau_s`, whose default 0 is
    model (1), V held; 0: model (1) whatever the scenario says) gives every vehicle an airspeed
    hold,
    V̇ = (V_ref + ΔV_i − V)/τ, exact for ΔV_i held over the tick, with V_ref its scenario airspeed
    and ΔV_i the path-parameter coordination's airspeed correction (ControlOutput
    .airspeed_corr_m_s, 0 unless controller.path_sync = consensus). Model (1) has no speed input,
    so there the coordination cannot move a vehicle along the path (docs/controller.md); this is
    the in-process stand-in for the JSBSim aircraft's airspeed loop, and the same hold as the
    full stack's kinematic backend with that scenario field (with `wire_float32` the command is
    rounded like controls[6], so the two stay the same flight bit for bit).
    """

    if record_every < 1:
        raise ValueError("record_every must be >= 1")
    if airspeed_tau_s is None:
        airspeed_tau_s = float(scenario.sitl.kinematic_airspeed_tau_s) or None
    elif airspeed_tau_s == 0.0:
        airspeed_tau_s = None
    n = scenario.n_vehicles
    tick_us = int(scenario.scenario.tick_us)
    dt_s = tick_us * 1e-6
    n_ticks = scenario.n_ticks
    sysids = tuple(v.sysid for v in scenario.vehicles)
    res = ClosedLoopResult(kind=kind, scenario_name=scenario.scenario.name, sysids=sysids,
                           tick_us=tick_us, n_ticks_planned=n_ticks, record_every=record_every)

    factory = controller_factory or FormationController
    ctrls = [factory(scenario, i, kind) for i in range(n)]
    outs = [ControlOutput() for _ in range(n)]
    graph = SwitchingGraph(scenario.graph, n)
    fleet = KinematicFleet(scenario)
    wind_model = Disturbance(scenario.disturbance, n, sample_us=tick_us)
    metrics = TrackingMetrics(n, float(scenario.scenario.transient_s))

    # Preallocated loop buffers.
    nbr_prev = np.zeros((n, 4, 3))
    nbr_next = np.zeros((n, 4, 3))
    nbr_valid = np.zeros(n, dtype=bool)
    # path-parameter coordination: the neighbours' θ_j as published (one tick old, like the rows)
    sync_on = [bool(getattr(getattr(c, "sync", None), "enabled", False)) for c in ctrls]
    th_prev = np.zeros(n)
    th_next = np.zeros(n)
    th_wire = np.zeros(n)
    # wire_float32: the float32 images of what crosses MAVLink, and their float64 views
    own_f32 = np.zeros((n, 6), dtype=np.float32)
    own_wire = np.zeros((n, 6))
    nbr_f32 = np.zeros((n, 4, 3), dtype=np.float32)
    nbr_wire = np.zeros((n, 4, 3))
    cmd_f32 = np.zeros(n, dtype=np.float32)
    phi_max = float(scenario.limits.phi_max_rad)
    gamma_max = float(scenario.limits.gamma_max_rad)
    adj_row = np.zeros(n)
    phi_c = np.zeros(n)
    gamma_c = np.zeros(n)
    v_ref = np.array([float(v.airspeed_m_s) for v in scenario.vehicles])
    v_cmd = np.zeros(n)
    if airspeed_tau_s is not None:
        if not (airspeed_tau_s > 0.0 and math.isfinite(airspeed_tau_s)):
            raise ValueError(f"airspeed_tau_s must be a positive time, got {airspeed_tau_s!r}")
        v_gain = 1.0 - math.exp(-dt_s / airspeed_tau_s)
    wind = np.zeros((n, 3))
    e_now = np.zeros((n, 3))
    n_rec = n_ticks // record_every + 1
    rec = {name: np.full((n_rec, n, *shape), np.nan) for name, shape in SERIES.items()}
    t_rec = np.full(n_rec, np.nan)
    rejected = np.zeros(n, dtype=np.int64)  # inputs each controller refused, either path
    compiled = _compiled_laws(ctrls)
    if compiled:  # the blocks of every controller, and what _laws_tick fills
        blocks = (tuple(c.F for c in ctrls), tuple(c.IB for c in ctrls),
                  tuple(c._EF for c in ctrls), tuple(c._EI for c in ctrls),
                  tuple(o.O for o in outs))
        sync_flags = np.array(sync_on, dtype=bool)
        no_theta = np.zeros(n)

    k_rec = 0
    since_progress = 0
    wall0 = time.perf_counter()
    k = 0
    for k in range(n_ticks):
        if deadline_s is not None and k % DEADLINE_CHECK_TICKS == 0 and \
                time.monotonic() > deadline_s:
            sim_s = k * dt_s
            raise RunTimedOut(f"wall-clock deadline passed after {time.perf_counter() - wall0:.3g}"
                              f" s of the loop, at {sim_s:g} of {n_ticks * dt_s:g} s simulated",
                              sim_s_run=sim_s, sim_s_planned=n_ticks * dt_s)
        t_us = k * tick_us
        graph.update(t_us)
        adjacency = graph.adjacency
        state = fleet.state
        if wire_float32:  # what the firmware reads off LOCAL_POSITION_NED_COV and the NBR rows
            np.copyto(own_f32, state, casting="same_kind")
            np.copyto(own_wire, own_f32)
            np.copyto(nbr_f32, nbr_prev, casting="same_kind")
            np.copyto(nbr_wire, nbr_f32)
            own_in, nbr_in = own_wire, nbr_wire
            for i in range(n):  # NBR theta_rad: float32 hi + float32 lo (mavlink_bridge/codec)
                hi = float(np.float32(th_prev[i]))
                th_wire[i] = hi + float(np.float32(th_prev[i] - hi))
            th_in = th_wire
        else:
            own_in, nbr_in, th_in = state, nbr_prev, th_prev
        bad = None
        if compiled:
            i_bad = _laws_tick(*blocks, t_us, own_in, nbr_in, nbr_valid, adjacency, th_in,
                               sync_flags, no_theta, adj_row, nbr_next, th_next, phi_c, gamma_c,
                               v_ref, v_cmd, e_now, rejected, blowup_m)
            if i_bad >= 0:
                o = outs[i_bad]
                at = o.diverged_at_usec
                bad = (i_bad, o.first_nonfinite or "controller", "controller reported divergence",
                       at if at is not None and at >= 0 else t_us)
            elif i_bad == -2:
                bad = _name_divergence(n, phi_c, gamma_c, e_now, blowup_m, t_us)
        for i in range(0 if compiled else n):  # the same step, through each controller's methods
            np.multiply(adjacency[i], nbr_valid, out=adj_row)
            adj_row[i] = 0.0
            if sync_on[i]:
                status = ctrls[i].update(t_us, own_in[i], nbr_in, nbr_valid, adj_row, outs[i],
                                         nbr_theta=th_in)
            else:
                status = ctrls[i].update(t_us, own_in[i], nbr_in, nbr_valid, adj_row, outs[i])
            o = outs[i]
            if o.diverged:
                at = o.diverged_at_usec
                bad = (i, o.first_nonfinite or "controller", "controller reported divergence",
                       at if at is not None and at >= 0 else t_us)
                break
            if status != 0:
                rejected[i] += 1
            ctrls[i].publish_into(nbr_next[i])
            th_next[i] = o.theta_rad
            phi_c[i] = o.phi_c_rad
            gamma_c[i] = o.gamma_c_rad
            v_cmd[i] = v_ref[i] + o.airspeed_corr_m_s
            e_now[i] = o.e_m
        if bad is None and not compiled and not _tick_ok(phi_c, gamma_c, e_now, blowup_m):
            bad = _name_divergence(n, phi_c, gamma_c, e_now, blowup_m, t_us)
        if bad is not None:
            i, qty, reason, at_us = bad
            res.diverged = True
            res.diverged_at_s = at_us * 1e-6
            res.diverged_vehicle = sysids[i]
            res.first_nonfinite = qty
            res.divergence_reason = reason
            break

        metrics.update(t_us * 1e-6, e_now, dt_s)
        wind_model.eval_into(t_us, wind)  # the wind of (64) held over this tick's step
        if k % record_every == 0:
            t_rec[k_rec] = t_us * 1e-6
            rec["state"][k_rec] = state
            rec["wind_m_s"][k_rec] = wind
            for i in range(n):
                o = outs[i]
                for name in _VECTORS:
                    rec[name][k_rec, i] = getattr(o, name)
                for name in _SCALARS:
                    rec[name][k_rec, i] = getattr(o, name)
                rec["target_m"][k_rec, i] = state[i, 0:3] - o.e_m
            k_rec += 1

        nbr_prev, nbr_next = nbr_next, nbr_prev
        th_prev, th_next = th_next, th_prev
        nbr_valid[...] = True
        if wire_float32:  # HIL_ACTUATOR_CONTROLS controls[4], controls[5] are float32
            np.copyto(cmd_f32, phi_c, casting="same_kind")
            np.copyto(phi_c, cmd_f32)
            np.copyto(cmd_f32, gamma_c, casting="same_kind")
            np.copyto(gamma_c, cmd_f32)
            # the simulator clamps to [limits] as it reads them (sitl.backend.CommandGuard): a
            # saturated command can round up past its limit by half a float32 ulp
            np.clip(phi_c, -phi_max, phi_max, out=phi_c)
            np.clip(gamma_c, -gamma_max, gamma_max, out=gamma_c)
            if airspeed_tau_s is not None:  # controls[6] is float32 too
                np.copyto(cmd_f32, v_cmd, casting="same_kind")
                np.copyto(v_cmd, cmd_f32)
        fleet.step(tick_us, phi_c, gamma_c, wind)
        if airspeed_tau_s is not None:  # the airspeed hold (see the docstring), after the step
            for i in range(n):
                fleet.state[i, 5] += v_gain * (v_cmd[i] - fleet.state[i, 5])
        if not math.isfinite(fleet.state.sum()):  # rare path: name the vehicle and quantity
            for i in range(n):
                q = _first_nonfinite_state(fleet.state[i])
                if q is not None:
                    break
            res.diverged = True
            res.diverged_at_s = (t_us + tick_us) * 1e-6
            res.diverged_vehicle = sysids[i]
            res.first_nonfinite = q
            res.divergence_reason = "non-finite vehicle state"
            k += 1
            break
        since_progress += 1
        if progress is not None and since_progress >= progress_every:
            progress(since_progress)
            since_progress = 0
    else:
        k = n_ticks
    if progress is not None and since_progress:
        progress(since_progress)

    res.n_ticks_run = k if res.diverged else n_ticks
    res.wall_s = time.perf_counter() - wall0
    res.metrics = metrics.as_dict(sysids)
    res.rejected_inputs = [int(getattr(c, "rejected_inputs", r)) for c, r in zip(ctrls, rejected)]
    res.refused_switches = int(getattr(graph, "refused_switches", 0))
    res.t_s = t_rec[:k_rec].copy()
    res.series = {name: arr[:k_rec].copy() for name, arr in rec.items()}
    return res
