"""Path-parameter coordination: a saturated consensus on the θ_i of the formation (an addition to
the paper, docs/controller.md "Path-parameter coordination", docs/decisions.md).

The paper's law gives every UAV its own path parameter θ_i and uses µ_i = θ̈_i as a control input:
the virtual target p0(θ_i) slides along the path towards the vehicle. Nothing ties the θ_i
together, so a fleet can have every e_i ≈ 0 and still be out of shape (tools/shape.py). This is
the virtual-target synchronisation of coordinated path following (Ghabcheloo, Aguiar, Pascoal et
al.; Xargay et al.): each vehicle corrects its path speed by

    c_i = −c_max,i · tanh( k_θ Σ_j a_ij (θ_i − θ_j) / c_max,i ),   c_max,i = frac · |ϕ_i|

over the formation's own switching graph (a_ij of the current topology, with the neighbours that
are not valid — silent, timed out, not flying the formation, or with a non-finite θ_j — already
zeroed), and additionally keeps |ϕ_i + c_i| ≤ theta_dot_max. Near consensus it is the linear
Laplacian term −k_θ Σ a_ij (θ_i − θ_j); far from it, a path-speed change of at most `frac` of the
vehicle's own path speed. The target's path speed is θ̇_i = ϕ_i + c_i (commands.PathParameter);
the law's kinematics use the same ϕ_i + c_i, so e_i evolves as the law predicts.

Why it cannot fight the tracking law: along the path the law moves the target, not the vehicle
(the along-track direction of ḟ is G's third column, µ). A θ̇ correction alone would be undone by µ
in a few 1/k1. So the same correction is handed to the vehicle as an airspeed correction,

    ΔV_i = |p0'(θ_i)| · c_i      (m/s; |ΔV_i| ≤ frac · |p0'| |ϕ_i|, i.e. frac of its speed)

that the inner loop adds to its airspeed reference (JSBSim). Target and vehicle then change speed
together, and e_i does not see the coordination beyond the speed loop's lag. Model (1) holds the
airspeed (V̇ = 0): there ΔV has nowhere to go, and the coordination cannot move the vehicles along
the path (measured, docs/controller.md).

Damping (`path_sync_damping_s` τ_d > 0; 0, the default, is the term above exactly). Through
the airspeed hold (a lag of seconds) and the law's own along-track tracking, the proportional
term alone makes an underdamped loop, and more k_θ makes the spacing swing (measured on
jsbsim-b, docs/controller.md). With τ_d the consensus acts on D + τ_d·Ḋ,

    c_i = −c_max,i · tanh( k_θ (D_i + τ_d Ḋ_i) / c_max,i ),   D_i = Σ_j a_ij (θ_i − θ_j)

where Ḋ_i is the tick-to-tick difference of D_i through a first-order filter of DAMP_FILTER_S.
The difference is taken only between two ticks with the same neighbours (the same count, weight
sum and index-weighted sum of the weights) and dt > 0; otherwise (a neighbour lost or back, a
topology switch, a rejoin's dt = 0, the first tick) the rate starts again from 0, so a changed
graph gives no derivative kick. State, 4 floats (the block's SYNC_STATE): the last D, the
filtered Ḋ, the last neighbour signature (count + weight sum + 10⁶ · index-weighted sum), and
1.0 when the last D is valid for a difference.

Lag (`path_sync_lag_s` τ_c > 0; 0, the default, is the term above exactly). The vehicle takes
ΔV_i through its airspeed hold, seconds late, while θ̇_i takes c_i at once: for those seconds the
target runs ahead of (or behind) the vehicle, and e_i carries the difference until the law's µ
pulls the target back. With τ_c the target's correction is the commanded one through a
first-order lag, dc_t/dt = (c_i − c_t)/τ_c, so that target and vehicle change speed together as
far as a first-order model of the hold says (benchmarks/airspeed_step.py identifies it on the
airframe); ΔV_i is still |p0'| · c_i, the command. State, 1 float (SYNC_STATE[4]): c_t.

Pure: no clock, no I/O; `update` writes into `out`. `path_sync_s` is the compiled kernel (the
one source of the term), which `formation_step` calls with the controller's blocks.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from .blocks import guard_cache

MODES = ("none", "consensus")
# The filter on the rate of the disagreement: θ_j arrive once a tick (one tick old, and in real
# time sometimes held), while the along-track swings to damp have periods of 10–30 s (jsbsim-b);
# 1 s removes the tick-to-tick steps and costs 12–32° of phase at those periods.
DAMP_FILTER_S = 1.0


class SyncOutput:
    """The coordination's outputs of one tick (preallocated)."""

    __slots__ = ("theta_dot_corr_rad_s", "airspeed_corr_m_s", "disagreement_rad", "neighbours")

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.theta_dot_corr_rad_s = 0.0   # c_i
        self.airspeed_corr_m_s = 0.0      # ΔV_i
        self.disagreement_rad = 0.0       # Σ_j a_ij (θ_i − θ_j) / Σ_j a_ij (0 with no neighbour)
        self.neighbours = 0               # neighbours used this tick


class PathSync:
    """`PathSync(controller_section, limits_section, n, index)`; `update(...)` once per tick."""

    def __init__(self, controller_section, limits_section, n: int, index: int) -> None:
        mode = str(controller_section.path_sync)
        if mode not in MODES:
            raise ValueError(f"controller.path_sync {mode!r}: expected one of {', '.join(MODES)}")
        self.mode = mode
        self.enabled = mode == "consensus"
        self.gain = float(controller_section.path_sync_gain_1_s)
        self.frac = float(controller_section.path_sync_max_frac)
        self.theta_dot_max = float(limits_section.theta_dot_max_rad_s)
        self.damping_s = float(controller_section.path_sync_damping_s)
        self.lag_s = float(controller_section.path_sync_lag_s)
        self.state = np.zeros(5)  # the damping's and the lag's (module docstring)
        self.n = int(n)
        self.index = int(index)
        self.rejected = 0  # neighbours dropped for a non-finite θ_j (counted, per tick)

    def update(self, theta: float, phi: float, path_speed_m_per_rad: float,
               nbr_theta: np.ndarray, a_row: np.ndarray, out: SyncOutput,
               dt_s: float = 0.0) -> int:
        """c_i and ΔV_i from the own θ_i, ϕ_i, |p0'(θ_i)| and the neighbours' θ_j with weights
        a_row[j] (0: not a neighbour this tick), `dt_s` after the last call (the damping's
        difference and the lag's step; 0: none). Returns 1 if a neighbour's θ_j was rejected
        (non-finite; it is left out), else 0. Mode none, or no neighbour: c = ΔV = 0.
        The checked entry over `path_sync_s`, the kernel the compiled step calls."""
        out.theta_dot_corr_rad_s = 0.0
        out.airspeed_corr_m_s = 0.0
        out.disagreement_rad = 0.0
        out.neighbours = 0
        if not self.enabled:
            return 0
        c, dv, disagreement, used, rejected = path_sync_s(
            float(theta), float(phi), float(path_speed_m_per_rad),
            np.asarray(nbr_theta, dtype=np.float64), np.asarray(a_row, dtype=np.float64),
            self.n, self.index, self.gain, self.frac, self.theta_dot_max, self.damping_s,
            self.lag_s, float(dt_s), self.state)
        self.rejected += rejected
        out.theta_dot_corr_rad_s = c
        out.airspeed_corr_m_s = dv
        out.disagreement_rad = disagreement
        out.neighbours = used
        return 1 if rejected else 0


@njit(cache=True)
def path_sync_s(theta, phi, path_speed, nbr_theta, a_row, n, me, gain, frac, theta_dot_max,
                damping_s, lag_s, dt, state):
    """The coordination term (module docstring): returns (the target's c_i, ΔV_i, mean
    disagreement, neighbours used, neighbours rejected for a non-finite θ_j or weight).
    `state` (float64[5]): [0:4] the damping's, read and written only when damping_s > 0; [4]
    the target's lagged correction, read and written only when lag_s > 0."""
    c, dv, disagreement, used, rejected = _sync_command(
        theta, phi, path_speed, nbr_theta, a_row, n, me, gain, frac, theta_dot_max, damping_s,
        dt, state)
    if lag_s <= 0.0:
        return c, dv, disagreement, used, rejected
    # The target's correction follows the commanded one through the airspeed hold's lag (module
    # docstring, "Lag"): dc_t/dt = (c − c_t)/τ_c, exact for c held over the tick; dt = 0 (a
    # rejoin, the first tick) holds it. Kept inside the θ̇ band of this tick's ϕ.
    ct = state[4]
    if dt > 0.0:
        ct += (1.0 - math.exp(-dt / lag_s)) * (c - ct)
    ct = _in_theta_dot_band(ct, phi, theta_dot_max)
    if not math.isfinite(ct):
        ct = 0.0
    state[4] = ct
    return ct, dv, disagreement, used, rejected


@njit(cache=True)
def _sync_command(theta, phi, path_speed, nbr_theta, a_row, n, me, gain, frac, theta_dot_max,
                  damping_s, dt, state):
    """The commanded correction c_i and its ΔV_i (the term of the module docstring), with the
    mean disagreement and the neighbours used and rejected."""
    rejected = 0
    s = 0.0
    deg = 0.0
    sig_j = 0.0
    used = 0
    for j in range(n):
        w = a_row[j]
        if j == me or w == 0.0:
            continue
        tj = nbr_theta[j]
        if not (math.isfinite(tj) and math.isfinite(w)):
            rejected += 1
            continue
        s += w * (theta - tj)
        deg += w
        sig_j += w * (j + 1)
        used += 1
    if used == 0 or not (math.isfinite(theta) and math.isfinite(phi)):
        state[3] = 0.0  # no D this tick: the next rate starts again
        return 0.0, 0.0, 0.0, used, rejected
    disagreement = s / deg if deg != 0.0 else 0.0
    arg = gain * s
    if damping_s > 0.0:
        sig = used + deg + 1e6 * sig_j
        if state[3] != 0.0 and state[2] == sig and dt > 0.0:
            state[1] += dt / (DAMP_FILTER_S + dt) * ((s - state[0]) / dt - state[1])
        else:
            state[1] = 0.0
        state[0] = s
        state[2] = sig
        state[3] = 1.0
        arg = gain * (s + damping_s * state[1])
    cmax = frac * abs(phi)
    if cmax <= 0.0:
        return 0.0, 0.0, disagreement, used, rejected
    c = _in_theta_dot_band(-cmax * math.tanh(arg / cmax), phi, theta_dot_max)
    dv = path_speed * c if (c != 0.0 and math.isfinite(path_speed)) else 0.0
    return c, dv, disagreement, used, rejected


@njit(cache=True)
def _in_theta_dot_band(c, phi, theta_dot_max):
    """c limited so that the corrected path speed ϕ + c stays inside ±theta_dot_max, and never
    pushed past 0 by it (a ϕ already beyond the limit gets no correction that way)."""
    hi = theta_dot_max - phi
    lo = -theta_dot_max - phi
    if c > hi:
        return max(0.0, hi)
    if c < lo:
        return min(0.0, lo)
    return c
guard_cache(__file__, path_sync_s, _sync_command, _in_theta_dot_band)
