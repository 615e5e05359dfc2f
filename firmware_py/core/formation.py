"""The formation controller of one UAV: backstepping feedback + ESN zero-sum feedforward.

`FormationController(scenario, index, kind)`, kind ∈ {proposed, backstepping, dob}:
* ``backstepping``: (9) and (13) with τ* ≡ 0 (the conventional baseline [3]).
* ``dob``: the same with a disturbance observer cancelled in the virtual control (dob.py).
* ``proposed``: (9)+(13) plus the critic ESN's feedforward τ̂* = [f_id*; u*] (esn.py).

One tick, `update(time_usec, own, nbr, nbr_valid, adjacency_row, out)`:
1. Check the inputs: a non-finite own state, a non-positive airspeed or a time going backwards
   rejects the whole tick (counted in `rejected_inputs`, `out` keeps the previous commands, return
   1); a valid neighbour whose row or weight is non-finite is dropped for this tick (counted,
   return 1, the rest of the tick runs).
2. Advance the internal states over the elapsed time dt (time_usec − previous time_usec) with the
   rates stored at the previous tick: θ, ϕ (exact for µ held), the reservoir b and Ŵ3 (esn.py),
   the observer ζ (dob.py) and the derivative filter of the feed-forward part of f_id.
3. Evaluate at the UAV's own θ: e = p − Δp − p0(θ), f, F, G, f_id = f_id^a + ff where ff is the
   previous tick's f_id* (proposed; the loop ℑ ↔ f_id* is broken with the sampled value) or −d̂
   (dob), f̃ = f − f_id, ḟ_id (backstepping.py), u^a (13); proposed: ℑ = [e; f̃], the ESN gives
   f_id* (used next tick) and u*; u = u^a + u*; the commands (commands.py).
4. Divergence check: the first non-finite (or runaway: |e| > 1e6 m, ‖Ŵ3‖_F > esn.w3_runaway)
   quantity, in the order θ, ϕ, e, f̃, u_fb, ESN reservoir, Ŵ3, e_H, u_ff, u, latches `out.diverged`,
   `out.diverged_at_usec`, `out.first_nonfinite`; from then on the controller commands wings
   level (φ_c = 0, γ_c = 0, µ = 0) and returns 2 on every tick until `reset()`.

Path-parameter rescaling (stable mode): the ESN sees G_s = G with its third column divided by
esn.theta_scale (the path parameter measured in units of 1/theta_scale rad), and its u_s3 is
turned back into µ* = u_s3 / theta_scale. The feedback (13) is invariant to that rescaling, so it
is applied to the learning part only.

`ff_share` = ‖u*‖ / (‖u^a‖ + ‖u*‖): the learned feedforward's share of the control signal.

Compiled core: one tick is one call of `formation_step(F, I, EF, EI, O, time_usec, own, nbr,
nbr_valid, adjacency_row)` (numba, nopython, cached), which calls the equation kernels of
paths.py, offsets.py, backstepping.py, dob.py, commands.py and esn.py; the blocks are those of
blocks.py, allocated once in `__init__`. `FormationController` and `ControlOutput` are the
readable layer: their attributes (and those of .bs, .cmd, .theta, .dob, .esn) are views over the
blocks, so the Python API is unchanged. The first tick after a start in flight calls `rejoin`
(same module) inside the step.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import blocks as B
from . import offsets as _offsets_module  # noqa: F401 -- imported for its deferred kernels
from . import paths as _paths_module  # noqa: F401 -- imported for its deferred kernels

B.compile_deferred()  # paths' and offsets' kernels become numba dispatchers before the names
# below are bound (blocks.py, "deferred kernels")
from .backstepping import (
    Backstepping,
    consensus,
    feedback_s,
    kinematics_s,
    virtual_control_s,
)
from .blocks import (
    FM_FF_FILT,
    FM_FF_PREV,
    FM_FID_STAR,
    FM_FILTER_W,
    FM_GS,
    FM_I,
    FM_PP,
    FM_PUB,
    FM_RAMP_S,
    FM_THETA_SCALE,
    I_DIV_AT,
    I_DIV_WHAT,
    I_DIVERGED,
    I_DOB_STARTED,
    I_FF_STARTED,
    I_GUARD_ACTIVE,
    I_HAS_LAST,
    I_INDEX,
    I_KIND,
    I_LAST_T,
    I_N,
    I_N_CHANGES,
    I_OFF_ALOCAL,
    I_OFF_BASE,
    I_OFF_CHT,
    I_OFF_DELTA,
    I_PATH_KIND,
    I_REJ_INPUTS,
    I_REJ_NBRS,
    I_REJOIN_PENDING,
    I_REJOINED_AT,
    I_SAT_GAMMA,
    I_SAT_MU,
    I_SAT_PHI,
    I_SYNC_ACTIVE,
    I_SYNC_ON,
    I_SYNC_REJ,
    I_TH_CLIPPED,
    I_TICKS,
    KIND_DOB,
    KIND_PROPOSED,
    KINDS,
    NONFINITE_NAMES,
    O_AIRSPEED_CORR,
    O_DIV_AT,
    O_DIVERGED,
    O_E,
    O_E_H,
    O_FF_SHARE,
    O_FID_FF,
    O_FIRST_NONFINITE,
    O_FT,
    O_GAMMA_C,
    O_GAMMA_OP,
    O_MU,
    O_PHI_C,
    O_SIZE,
    O_THETA,
    O_THETA_DOT,
    O_THETA_SYNC,
    O_U,
    O_U_FB,
    O_U_FF,
    O_W3_NORM,
    BSlot,
    FSlot,
    ISlot,
    guard_cache,
)
from .commands import G_M_S2, CommandMapper, PathParameter, command_map, theta_advance
from .coordination import PathSync, path_sync_s
from .dob import DisturbanceObserver, dob_advance, dob_evaluate
from .esn import (
    E_BOUNDED,
    E_EH,
    E_GAMMA_OP,
    E_TAU,
    E_W3_NORM,
    E_W3_RUNAWAY,
    E_Z_NORM2,
    CriticESN,
    StableOptions,
    esn_advance,
    esn_evaluate,
    esn_set_bounds,
)
from .offsets import FormationOffsets, offsets_eval
from .paths import make_path, path_eval

__all__ = ["E_RUNAWAY_M", "KINDS", "ControlOutput", "FormationController", "StableOptions"]

E_RUNAWAY_M = 1e6
REJOIN_ITERATIONS = 30
RAMP_PEAK_RATE = 1.875  # the smoothstep's steepest slope, ds/dτ at τ = 1/2 (30/16)
REJOIN_MAX_STEP_M = 200.0  # a Newton step moves the target at most this far along the path
HERMITE_PEAK_ACCEL = 3.9402  # max |H1''| of the ramp's velocity part, at τ = 0.2427
# the ramp's velocity part asks for at most this share of the lateral acceleration of a turn at
# the bank limit, g·tan(φ_max); the rest is the path's own turn and the error part's
REJOIN_ACCEL_SHARE = 0.75


def _OSlot(idx: int, cast=float) -> FSlot:
    """A property over slot `idx` of ControlOutput.O, read as `cast`."""
    return FSlot(idx, "O", cast)


class _NameSlot(FSlot):
    """ControlOutput.first_nonfinite: the slot holds the index of the name in NONFINITE_NAMES."""

    def __init__(self, idx: int):
        super().__init__(idx, "O")

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return NONFINITE_NAMES[int(obj.O[self.idx])]

    def __set__(self, obj, value):
        obj.O[self.idx] = NONFINITE_NAMES.index(value)


class ControlOutput:
    """Preallocated output of one tick (see docs/contracts.md): a view over the block O."""

    __slots__ = ("O", "e_m", "ftilde_m_s", "u", "u_fb", "u_ff", "fid_ff")

    phi_c_rad = _OSlot(O_PHI_C)
    gamma_c_rad = _OSlot(O_GAMMA_C)
    mu_rad_s2 = _OSlot(O_MU)
    theta_rad = _OSlot(O_THETA)
    theta_dot_rad_s = _OSlot(O_THETA_DOT)
    w3_norm = _OSlot(O_W3_NORM)
    e_h = _OSlot(O_E_H)
    gamma_op = _OSlot(O_GAMMA_OP)
    ff_share = _OSlot(O_FF_SHARE)
    diverged = _OSlot(O_DIVERGED, bool)
    diverged_at_usec = _OSlot(O_DIV_AT, int)
    theta_sync_rad_s = _OSlot(O_THETA_SYNC)  # path-sync θ̇ correction c_i applied this tick
    airspeed_corr_m_s = _OSlot(O_AIRSPEED_CORR)  # its airspeed correction ΔV_i (JSBSim)
    first_nonfinite = _NameSlot(O_FIRST_NONFINITE)

    def __init__(self):
        self.O = np.zeros(O_SIZE)
        self.e_m = self.O[O_E:O_E + 3]
        self.ftilde_m_s = self.O[O_FT:O_FT + 3]
        self.u = self.O[O_U:O_U + 3]
        self.u_fb = self.O[O_U_FB:O_U_FB + 3]
        self.u_ff = self.O[O_U_FF:O_U_FF + 3]
        self.fid_ff = self.O[O_FID_FF:O_FID_FF + 3]
        self.reset()

    def reset(self) -> None:
        self.O.fill(0.0)
        self.O[O_DIV_AT] = -1.0


# ---------------------------------------------------------------- compiled tick
@njit(cache=True)
def _finite3(a, b, c):
    return math.isfinite(a) and math.isfinite(b) and math.isfinite(c)


@njit(cache=True)
def _clip(x, lo, hi):
    """max(lo, min(hi, x)) with Python's builtin semantics (first argument kept on ties)."""
    m = x if x < hi else hi
    return m if m > lo else lo


@njit(cache=True)
def _hold_safe(F, I, O):
    """Wings level, the latched divergence reported, no path-speed correction; return code 2."""
    O[O_PHI_C] = 0.0
    O[O_GAMMA_C] = 0.0
    O[O_MU] = 0.0
    O[O_THETA_SYNC] = 0.0
    O[O_AIRSPEED_CORR] = 0.0
    F[B.TH_DOT_CORR] = 0.0
    O[O_DIVERGED] = 1.0
    O[O_DIV_AT] = I[I_DIV_AT]
    O[O_FIRST_NONFINITE] = I[I_DIV_WHAT]
    return 2


@njit(cache=True)
def _dist2(kind, pp, th, r0, r1, r2):
    v = path_eval(kind, pp, th)
    return (v[0] - r0) ** 2 + (v[1] - r1) ** 2 + (v[2] - r2) ** 2


# A first tick after t = 0 is a firmware (re)started in flight. θ0 is the paper's initial
# condition at t = 0 only: kept there, the virtual target would be where the formation was at
# the start (kilometres away) and the vehicle would chase it through the consensus for
# seconds. Instead θ is placed where the vehicle is: the point of the path nearest to
# p − Δp(t), found by Newton's method on (p0(θ) − r)·p0'(θ) = 0 from the nominal
# θ0 + θ̇0·t, and θ̇ is the vehicle's speed along the path, (v·p0')/|p0'|².
@njit(cache=True)
def rejoin(F, I, time_usec, x, y, zp, psi, gam, V, start):
    t_s = time_usec * 1e-6
    n = I[I_N]
    nch = I[I_N_CHANGES]
    base = F[I[I_OFF_BASE]:I[I_OFF_BASE] + 3 * n]
    cht = F[I[I_OFF_CHT]:I[I_OFF_CHT] + nch]
    delta = F[I[I_OFF_DELTA]:I[I_OFF_DELTA] + 3 * n * nch]
    d = offsets_eval(base, cht, delta, n, F[FM_RAMP_S], t_s, I[I_INDEX])
    r0 = x - d[0]; r1 = y - d[1]; r2 = zp - d[2]
    kind = I[I_PATH_KIND]
    pp = F[FM_PP:FM_PP + 6]
    # Newton's start: the nominal θ0 + θ̇0·t, or (a rejoin of a running law, `start` finite) where
    # its own θ would be now
    th_nom = F[B.TH_THETA0] + F[B.TH_THETA_DOT0] * t_s if not math.isfinite(start) else start
    best = th_nom
    best_d2 = _dist2(kind, pp, th_nom, r0, r1, r2)
    th = th_nom
    for _ in range(REJOIN_ITERATIONS):
        v = path_eval(kind, pp, th)
        q0 = v[0] - r0; q1 = v[1] - r1; q2 = v[2] - r2
        g = q0 * v[3] + q1 * v[4] + q2 * v[5]
        speed2 = v[3] ** 2 + v[4] ** 2 + v[5] ** 2
        h = speed2 + q0 * v[6] + q1 * v[7] + q2 * v[8]
        if not (math.isfinite(g) and math.isfinite(h)) or speed2 <= 0.0:
            break
        step = g / h if h > 0.0 else g / speed2  # away from a maximum of the distance
        max_step = REJOIN_MAX_STEP_M / math.sqrt(speed2)
        step = _clip(step, -max_step, max_step)
        th -= step
        d2_now = _dist2(kind, pp, th, r0, r1, r2)
        if d2_now < best_d2:
            best = th
            best_d2 = d2_now
        if abs(step) * math.sqrt(speed2) < 1e-6:
            break
    v = path_eval(kind, pp, best)
    speed2 = v[3] ** 2 + v[4] ** 2 + v[5] ** 2
    cg = math.cos(gam)
    v0 = V * math.cos(psi) * cg; v1 = V * math.sin(psi) * cg; v2 = V * math.sin(gam)
    phi = F[B.TH_THETA_DOT0]
    if speed2 > 0.0:
        phi = (v0 * v[3] + v1 * v[4] + v2 * v[5]) / speed2
    F[B.TH_THETA] = best
    tdm = F[B.TH_THETA_DOT_MAX]
    F[B.TH_PHI] = _clip(phi, -tdm, tdm)
    I[I_REJOINED_AT] = time_usec
    if F[B.RJ_RAMP_S] > 0.0:
        # the ramp starts from the error the law would see now, e = p − Δp − p0(θ), and its
        # velocity error ė = f − Δṗ, with the f its first tick computes (formation_step; used
        # when rejoin_ramp_start = velocity)
        f, _, _ = kinematics_s(V, psi, gam, v[3], v[4], v[5], v[6], v[7], v[8], F[B.TH_PHI])
        _start_rejoin_ramp(F, I, t_s, r0 - v[0], r1 - v[1], r2 - v[2],
                           f[0] - d[3], f[1] - d[4], f[2] - d[5])
    if F[B.RJ_GATE_M] > 0.0:
        I[B.I_RJ_JOINING] = 1  # out of its neighbours' formation until it is in its slot


@njit(cache=True)
def _start_rejoin_ramp(F, I, t_s, e0, e1, e2, ed0, ed1, ed2):
    """The ramp from the error e0 at t_s, and from the velocity error ė0 when it starts from the
    vehicle's velocity (RJ_FROM_VELOCITY; else from rest, v0 = 0). Its error part takes
    rejoin_ramp_s, or longer where that would ask for more than rejoin_ramp_speed_m_s (the
    smoothstep's peak rate is RAMP_PEAK_RATE·e0/T); its velocity part takes Tv, long enough that
    its acceleration stays within REJOIN_ACCEL_SHARE of a turn at the bank limit; the ramp ends
    when both have (T = max of the two)."""
    F[B.RJ_T0_S] = t_s
    F[B.RJ_E0] = e0
    F[B.RJ_E0 + 1] = e1
    F[B.RJ_E0 + 2] = e2
    from_velocity = F[B.RJ_FROM_VELOCITY] != 0.0
    F[B.RJ_V0] = ed0 if from_velocity else 0.0
    F[B.RJ_V0 + 1] = ed1 if from_velocity else 0.0
    F[B.RJ_V0 + 2] = ed2 if from_velocity else 0.0
    T = F[B.RJ_RAMP_S]
    v_top = F[B.RJ_SPEED_M_S]
    if v_top > 0.0:
        T = max(T, RAMP_PEAK_RATE * math.sqrt(e0 * e0 + e1 * e1 + e2 * e2) / v_top)
    # the velocity part's acceleration peaks at HERMITE_PEAK_ACCEL·|v0|/Tv: Tv from its share of
    # g·tan(φ_max) (0 for a ramp from rest: no velocity part)
    a_share = REJOIN_ACCEL_SHARE * G_M_S2 * math.tan(F[B.CMD_PHI_MAX])
    v0n = math.sqrt(F[B.RJ_V0] ** 2 + F[B.RJ_V0 + 1] ** 2 + F[B.RJ_V0 + 2] ** 2)
    Tv = HERMITE_PEAK_ACCEL * v0n / a_share
    F[B.RJ_TV_S] = Tv
    F[B.RJ_T_S] = max(T, Tv)
    I[B.I_RJ_ACTIVE] = 1


@njit(cache=True)
def _with_rejoin_ramp(F, I, d, t_s):
    """(Δp + r, Δṗ + ṙ, Δp̈ + r̈) of a rejoin ramp under way (`controller.rejoin_ramp_s` = T):
    r(t) = e0·(1 − s(τ)), τ = (t − t0)/T, s the quintic smoothstep 10τ³ − 15τ⁴ + 6τ⁵ that the
    offsets' reconfiguration ramps use (offsets.py). A rejoin becomes a reconfiguration of the
    vehicle's own offset, from where it is (the law sees e = 0 at the rejoin, not e0) to its
    slot, C2 at both ends; the law tracks it with r's derivatives as feed-forward, so its demand
    is the ramp's (≤ 1.875 e0/T of speed, ≤ 5.8 e0/T² of acceleration) instead of k1·e0 at
    once. T is this rejoin's (RJ_T_S: rejoin_ramp_s, stretched by `rejoin` so that the speed
    stays within rejoin_ramp_speed_m_s, or longer for its velocity part). From rest
    (rejoin_ramp_start = rest) the rejoin's velocity error is the law's at once; from the
    vehicle's velocity, r also carries v0·Tv·H1(τv) below, so the law sees ė = 0 too and the
    target turns from the vehicle's own velocity to the ramp's within an acceleration budget,
    where a J3Cub asked for the whole velocity error at once flew at the bank limit in a limit
    cycle (docs/controller.md). Done (I_RJ_ACTIVE = 0) at τ ≥ 1."""
    T = F[B.RJ_T_S]
    tau = (t_s - F[B.RJ_T0_S]) / T if T > 0.0 else 1.0
    if tau >= 1.0:
        I[B.I_RJ_ACTIVE] = 0
        return d
    if tau < 0.0:
        tau = 0.0
    t2 = tau * tau; t3 = t2 * tau; t4 = t3 * tau; t5 = t4 * tau
    h = 1.0 - 10.0 * t3 + 15.0 * t4 - 6.0 * t5       # 1 − s(τ)
    hd = (-30.0 * t2 + 60.0 * t3 - 30.0 * t4) / T     # its time derivatives
    hdd = (-60.0 * tau + 180.0 * t2 - 120.0 * t3) / (T * T)
    e0 = F[B.RJ_E0]; e1 = F[B.RJ_E0 + 1]; e2 = F[B.RJ_E0 + 2]
    # from the velocity error v0 (RJ_V0, 0 for a ramp from rest): + v0·Tv·H1(τv), the quintic
    # Hermite basis with H1(0) = 0, H1'(0) = 1 and H1 = H1' = H1'' = 0 at τv = 1, over
    # Tv (RJ_TV_S ≤ T: _start_rejoin_ramp)
    Tv = F[B.RJ_TV_S]
    tv = (t_s - F[B.RJ_T0_S]) / Tv if Tv > 0.0 else 1.0
    g = gd = gdd = 0.0
    if tv < 1.0:
        if tv < 0.0:
            tv = 0.0
        v2_ = tv * tv; v3_ = v2_ * tv; v4_ = v3_ * tv; v5_ = v4_ * tv
        g = Tv * (tv - 6.0 * v3_ + 8.0 * v4_ - 3.0 * v5_)
        gd = 1.0 - 18.0 * v2_ + 32.0 * v3_ - 15.0 * v4_
        gdd = (-36.0 * tv + 96.0 * v2_ - 60.0 * v3_) / Tv
    v0 = F[B.RJ_V0]; v1 = F[B.RJ_V0 + 1]; v2 = F[B.RJ_V0 + 2]
    return (d[0] + e0 * h + v0 * g, d[1] + e1 * h + v1 * g, d[2] + e2 * h + v2 * g,
            d[3] + e0 * hd + v0 * gd, d[4] + e1 * hd + v1 * gd, d[5] + e2 * hd + v2 * gd,
            d[6] + e0 * hdd + v0 * gdd, d[7] + e1 * hdd + v1 * gdd, d[8] + e2 * hdd + v2 * gdd)


@njit(cache=True)
def formation_step(F, I, EF, EI, O, time_usec, own, nbr, nbr_valid, adjacency_row, nbr_theta):  # noqa: C901, PLR0915 -- one step function, steps 1-4 in one block as generated code has it
    """One tick of FormationController.update (the module docstring's steps 1–4); returns 0
    (fine), 1 (input rejected) or 2 (diverged)."""
    # ---- 1. inputs
    x = own[0]; y = own[1]; zp = own[2]; psi = own[3]; gam = own[4]; V = own[5]
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(zp) and math.isfinite(psi)
            and math.isfinite(gam) and math.isfinite(V)) or V <= 0.0:
        I[I_REJ_INPUTS] += 1
        return 1
    if I[I_HAS_LAST] != 0 and time_usec < I[I_LAST_T]:
        I[I_REJ_INPUTS] += 1
        return 1
    if I[I_DIVERGED] != 0:
        I[I_LAST_T] = time_usec
        I[I_HAS_LAST] = 1
        return _hold_safe(F, I, O)
    rc = 0
    n = I[I_N]
    me = I[I_INDEX]
    a = F[I[I_OFF_ALOCAL]:I[I_OFF_ALOCAL] + n]  # adjacency row with rejected neighbours dropped
    for j in range(n):
        w = adjacency_row[j]
        if j == me or not nbr_valid[j] or w == 0.0:
            a[j] = 0.0
            continue
        ok = math.isfinite(w)
        if ok:
            for k in range(4):
                if not _finite3(nbr[j, k, 0], nbr[j, k, 1], nbr[j, k, 2]):
                    ok = False
                    break
        if ok:
            a[j] = w
        else:
            a[j] = 0.0
            I[I_REJ_INPUTS] += 1
            I[I_REJ_NBRS] += 1
            rc = 1

    replaced = False
    if I[I_HAS_LAST] == 0 and time_usec > 0:
        rejoin(F, I, time_usec, x, y, zp, psi, gam, V, math.nan)
        I[I_REJOIN_PENDING] = 0
        replaced = True
    elif I[I_REJOIN_PENDING] != 0 and I[I_HAS_LAST] != 0:
        # request_rejoin(): from where its own θ would be now (ϕ held over the gap); the states
        # are not integrated over the gap (dt = 0)
        gap_s = (time_usec - I[I_LAST_T]) * 1e-6
        rejoin(F, I, time_usec, x, y, zp, psi, gam, V, F[B.TH_THETA] + F[B.TH_PHI] * gap_s)
        I[I_REJOIN_PENDING] = 0
        replaced = True

    # ---- 2. advance internal states over dt
    dt = 0.0 if (I[I_HAS_LAST] == 0 or replaced) else (time_usec - I[I_LAST_T]) * 1e-6
    I[I_LAST_T] = time_usec
    I[I_HAS_LAST] = 1
    I[I_TICKS] += 1
    kind = I[I_KIND]
    if dt > 0.0:
        th, ph, clipped = theta_advance(F[B.TH_THETA], F[B.TH_PHI], F[B.TH_MU],
                                        F[B.TH_DOT_CORR], dt, F[B.TH_THETA_DOT_MAX])
        F[B.TH_THETA] = th
        F[B.TH_PHI] = ph
        I[I_TH_CLIPPED] += clipped
        if kind == KIND_PROPOSED:
            esn_advance(EF, EI, dt)
        dob_advance(F, I[I_DOB_STARTED] != 0, dt)
        # first-order filter on the feed-forward part of f_id, exact for a held input
        kf = 1.0 - math.exp(-F[FM_FILTER_W] * dt)
        for k in range(3):
            F[FM_FF_FILT + k] += kf * (F[FM_FF_PREV + k] - F[FM_FF_FILT + k])

    # ---- 3. evaluate at the UAV's own θ
    th = F[B.TH_THETA]
    ph = F[B.TH_PHI]
    p = path_eval(I[I_PATH_KIND], F[FM_PP:FM_PP + 6], th)          # p0, p0', p0''
    nch = I[I_N_CHANGES]
    d = offsets_eval(F[I[I_OFF_BASE]:I[I_OFF_BASE] + 3 * n],
                     F[I[I_OFF_CHT]:I[I_OFF_CHT] + nch],
                     F[I[I_OFF_DELTA]:I[I_OFF_DELTA] + 3 * n * nch],
                     n, F[FM_RAMP_S], time_usec * 1e-6, me)          # Δp, Δṗ, Δp̈
    if I[B.I_RJ_ACTIVE] != 0:  # a rejoin ramp under way: its r, ṙ, r̈ on the offset
        d = _with_rejoin_ramp(F, I, d, time_usec * 1e-6)
    # path-parameter coordination (coordination.py): c_i from the neighbours' θ_j over the same
    # weights as the consensus (a); θ̇ = ϕ + c until the next tick (TH_DOT_CORR), and the law's
    # kinematics use the same ϕ + c. Off (path_sync = none, or no θ given): c = 0, the paper's law.
    c_sync = 0.0
    dv_sync = 0.0
    disagreement = 0.0  # mean θ_i − θ_j over the neighbours used (rad)
    speed = 0.0
    if I[I_SYNC_ACTIVE] != 0:
        speed = math.sqrt(p[3] * p[3] + p[4] * p[4] + p[5] * p[5])
        c_sync, dv_sync, disagreement, _, rej = path_sync_s(th, ph, speed, nbr_theta, a, n, me,
                                                 F[B.SYNC_GAIN], F[B.SYNC_FRAC],
                                                 F[B.TH_THETA_DOT_MAX], F[B.SYNC_DAMP_S],
                                                 F[B.SYNC_LAG_S], dt,
                                                 F[B.SYNC_STATE:B.SYNC_STATE + 5])
        if rej > 0:
            I[I_SYNC_REJ] += rej
            I[I_REJ_INPUTS] += 1
            rc = 1
    F[B.TH_DOT_CORR] = c_sync
    ph_k = ph + c_sync if c_sync != 0.0 else ph
    f, Fv, G = kinematics_s(V, psi, gam, p[3], p[4], p[5], p[6], p[7], p[8], ph_k)
    e = (x - d[0] - p[0], y - d[1] - p[1], zp - d[2] - p[2])       # (2)
    if I[B.I_RJ_JOINING] != 0 and I[B.I_RJ_ACTIVE] == 0:
        # the rejoin's gate (rejoin_gate_m): back in its neighbours' formation once its ramp is
        # flown and it is within the gate of its slot: across the path (its e, now that the
        # ramp no longer moves its offset) and along it (its θ's disagreement with theirs, in
        # metres of path); latched until the next rejoin
        gate = F[B.RJ_GATE_M]
        if gate <= 0.0 or (e[0] * e[0] + e[1] * e[1] + e[2] * e[2] <= gate * gate
                           and abs(disagreement) * speed <= gate):
            I[B.I_RJ_JOINING] = 0  # (a gate set to 0 meanwhile: no gate, in at once)
    dp_dot = (d[3], d[4], d[5])
    k1 = F[B.BS_K1]; k2 = F[B.BS_K2]
    s_e = consensus(e[0], e[1], e[2], nbr, 0, a, me)
    fid_a = virtual_control_s(k1, k2, e, dp_dot, s_e)               # (9)
    # the observer always runs, so that a switch to dob is bumpless
    dob_evaluate(F, I[I_DOB_STARTED] != 0, e[0], e[1], e[2], f[0], f[1], f[2],
                 d[3], d[4], d[5])
    I[I_DOB_STARTED] = 1
    if kind == KIND_DOB:
        dh0 = F[B.DOB_DHAT]; dh1 = F[B.DOB_DHAT + 1]; dh2 = F[B.DOB_DHAT + 2]
        ff = (-dh0, -dh1, -dh2)
        edot = (f[0] + dh0 - d[3], f[1] + dh1 - d[4], f[2] + dh2 - d[5])
    else:
        if kind == KIND_PROPOSED:
            ff = (F[FM_FID_STAR], F[FM_FID_STAR + 1], F[FM_FID_STAR + 2])
        else:
            ff = (0.0, 0.0, 0.0)
        edot = (f[0] - d[3], f[1] - d[4], f[2] - d[5])
    if I[I_FF_STARTED] == 0:
        for k in range(3):
            F[FM_FF_FILT + k] = ff[k]
        I[I_FF_STARTED] = 1
    for k in range(3):
        F[FM_FF_PREV + k] = ff[k]
    w = F[FM_FILTER_W]
    ff_dot = (w * (ff[0] - F[FM_FF_FILT]), w * (ff[1] - F[FM_FF_FILT + 1]),
              w * (ff[2] - F[FM_FF_FILT + 2]))
    fid = (fid_a[0] + ff[0], fid_a[1] + ff[1], fid_a[2] + ff[2])
    ft = (f[0] - fid[0], f[1] - fid[1], f[2] - fid[2])               # f̃ = f − f_id
    s_ed = consensus(edot[0], edot[1], edot[2], nbr, 2, a, me)
    fid_a_dot = virtual_control_s(k1, k2, edot, (d[6], d[7], d[8]), s_ed)
    fdot_id = (fid_a_dot[0] + ff_dot[0], fid_a_dot[1] + ff_dot[1], fid_a_dot[2] + ff_dot[2])
    s_ft = consensus(ft[0], ft[1], ft[2], nbr, 1, a, me)
    u_fb, hit, capped = feedback_s(k2, F[B.BS_K3], F[B.BS_GUARD2], F[B.BS_EPS],
                                   F[B.BS_CROSS_K3], G, Fv, e, ft, s_e, s_ft, fdot_id)  # (13)
    I[I_GUARD_ACTIVE] += hit
    I[B.I_CROSS_CAPPED] += capped

    u_ff0 = u_ff1 = u_ff2 = 0.0
    if kind == KIND_PROPOSED:
        Iv = F[FM_I:FM_I + 6]                                        # ℑ = [e; f̃]
        Iv[0] = e[0]; Iv[1] = e[1]; Iv[2] = e[2]; Iv[3] = ft[0]; Iv[4] = ft[1]; Iv[5] = ft[2]
        c = F[FM_THETA_SCALE]
        gs = F[FM_GS:FM_GS + 9]                                      # G_s: third column ÷ c
        gs[0] = G[0]; gs[1] = G[1]; gs[2] = G[2] / c
        gs[3] = G[3]; gs[4] = G[4]; gs[5] = G[5] / c
        gs[6] = G[6]; gs[7] = G[7]; gs[8] = G[8] / c
        if EF[E_BOUNDED] != 0.0:
            # bounded policy (esn.policy): each u_s* channel within bound_frac of its command
            # range at this tick's V and limits (commands.py: u1 = g tanφ/V, u2 = κ(γ_c − γ),
            # u_s3 = µ·c), and the feedback gains of its drift term (esn.drift)
            esn_set_bounds(EF, G_M_S2 * math.tan(F[B.CMD_PHI_MAX]) / V,
                           F[B.CMD_KAPPA] * F[B.CMD_GAMMA_MAX], F[B.CMD_MU_MAX] * c, k1,
                           F[B.BS_K3])
        esn_evaluate(EF, EI, Iv, gs)
        F[FM_FID_STAR] = EF[E_TAU]; F[FM_FID_STAR + 1] = EF[E_TAU + 1]
        F[FM_FID_STAR + 2] = EF[E_TAU + 2]
        u_ff0 = EF[E_TAU + 3]; u_ff1 = EF[E_TAU + 4]; u_ff2 = EF[E_TAU + 5] / c
    u0 = u_fb[0] + u_ff0; u1 = u_fb[1] + u_ff1; u2 = u_fb[2] + u_ff2

    # ---- 4. divergence check (before anything reaches the commands), in NONFINITE_NAMES order
    what = 0
    if not (math.isfinite(th) and abs(th) < 1e12):
        what = 1   # theta
    elif not math.isfinite(ph):
        what = 2   # theta_dot
    elif not _finite3(e[0], e[1], e[2]) or abs(e[0]) + abs(e[1]) + abs(e[2]) > E_RUNAWAY_M:
        what = 3   # e
    elif not _finite3(ft[0], ft[1], ft[2]):
        what = 4   # ftilde
    elif not _finite3(u_fb[0], u_fb[1], u_fb[2]):
        what = 5   # u_fb
    elif kind == KIND_PROPOSED and not math.isfinite(EF[E_Z_NORM2]):
        what = 6   # esn_reservoir_b
    elif kind == KIND_PROPOSED and not (EF[E_W3_NORM] <= EF[E_W3_RUNAWAY]):
        what = 7   # w3_hat
    elif kind == KIND_PROPOSED and not math.isfinite(EF[E_EH]):
        what = 8   # e_h
    elif not _finite3(u_ff0, u_ff1, u_ff2):
        what = 9   # u_ff
    elif not _finite3(u0, u1, u2):
        what = 10  # u
    if what != 0:
        I[I_DIVERGED] = 1
        I[I_DIV_AT] = time_usec
        I[I_DIV_WHAT] = what
        return _hold_safe(F, I, O)

    phi_c, gamma_c, mu, u1a, u2a, sp, sg, sm = command_map(
        u0, u1, u2, V, gam, F[B.CMD_PHI_MAX], F[B.CMD_GAMMA_MAX], F[B.CMD_MU_MAX],
        F[B.CMD_KAPPA])
    I[I_SAT_PHI] += sp; I[I_SAT_GAMMA] += sg; I[I_SAT_MU] += sm
    F[B.TH_MU] = mu

    # ---- outputs
    O[O_PHI_C] = phi_c
    O[O_GAMMA_C] = gamma_c
    O[O_MU] = mu
    O[O_THETA] = th
    O[O_THETA_DOT] = ph
    O[O_THETA_SYNC] = c_sync
    O[O_AIRSPEED_CORR] = dv_sync  # 0.0 exactly when the commanded c is 0 (path_sync_s)
    for k in range(3):
        O[O_E + k] = e[k]
        O[O_FT + k] = ft[k]
        O[O_U_FB + k] = u_fb[k]
        O[O_FID_FF + k] = ff[k]
    O[O_U_FF] = u_ff0; O[O_U_FF + 1] = u_ff1; O[O_U_FF + 2] = u_ff2
    O[O_U] = u0; O[O_U + 1] = u1; O[O_U + 2] = u2
    nfb = math.sqrt(u_fb[0] ** 2 + u_fb[1] ** 2 + u_fb[2] ** 2)
    nff = math.sqrt(u_ff0 * u_ff0 + u_ff1 * u_ff1 + u_ff2 * u_ff2)
    O[O_FF_SHARE] = nff / (nfb + nff) if nfb + nff > 0.0 else 0.0
    O[O_W3_NORM] = EF[E_W3_NORM]
    if kind == KIND_PROPOSED:
        O[O_E_H] = EF[E_EH]
        O[O_GAMMA_OP] = EF[E_GAMMA_OP]
    else:
        O[O_E_H] = 0.0
        O[O_GAMMA_OP] = 0.0
    O[O_DIVERGED] = 0.0
    O[O_DIV_AT] = -1.0
    O[O_FIRST_NONFINITE] = 0.0

    # ---- own NeighbourState: e, f̃, ė, f̃̇ = F + G u_applied − ḟ_id
    for k in range(3):
        F[FM_PUB + k] = e[k]
        F[FM_PUB + 3 + k] = ft[k]
        F[FM_PUB + 6 + k] = edot[k]
    F[FM_PUB + 9] = Fv[0] + G[0] * u1a + G[1] * u2a + G[2] * mu - fdot_id[0]
    F[FM_PUB + 10] = Fv[1] + G[3] * u1a + G[4] * u2a + G[5] * mu - fdot_id[1]
    F[FM_PUB + 11] = Fv[2] + G[6] * u1a + G[7] * u2a + G[8] * mu - fdot_id[2]
    return rc


# ---------------------------------------------------------------- readable layer
class FormationController:
    rejected_inputs = ISlot(I_REJ_INPUTS, "IB")
    rejected_neighbours = ISlot(I_REJ_NBRS, "IB")
    rejected_neighbour_thetas = ISlot(I_SYNC_REJ, "IB")  # non-finite θ_j left out of the sync
    ticks = ISlot(I_TICKS, "IB")
    rejoined_at_usec = ISlot(I_REJOINED_AT, "IB")  # a first tick after t = 0: θ placed by rejoin
    rejoin_ramp_active = ISlot(B.I_RJ_ACTIVE, "IB")  # a rejoin ramp under way (rejoin_ramp_s)
    # back from a rejoin, not yet within rejoin_gate_m of its slot: its neighbour state is not
    # the formation's (the firmware publishes it invalid)
    joining = BSlot(B.I_RJ_JOINING, "IB")
    cross_gain_capped = ISlot(B.I_CROSS_CAPPED, "IB")  # ticks where (13)'s cross gain was capped
    _diverged = BSlot(I_DIVERGED, "IB")
    _div_at = ISlot(I_DIV_AT, "IB")
    _ff_started = BSlot(I_FF_STARTED, "IB")

    REJOIN_ITERATIONS = REJOIN_ITERATIONS
    REJOIN_MAX_STEP_M = REJOIN_MAX_STEP_M

    def __init__(self, scenario, index: int, kind: str | None = None, *,
                 stable_options: StableOptions | None = None, use_scipy: bool = True):
        self.sc = scenario
        self.index = int(index)
        self.n = n = scenario.n_vehicles
        if not 0 <= self.index < self.n:
            raise ValueError(f"vehicle index {index} out of range 0..{self.n - 1}")
        ctl = scenario.controller
        self.path = make_path(scenario.leader.path, scenario.leader.params)
        self.offsets = FormationOffsets(scenario.formation, n)
        nch = len(self.offsets.change_t_s)
        # ---- the blocks (blocks.py), allocated once
        o_alocal = B.F_FIXED
        o_base = o_alocal + n
        o_cht = o_base + 3 * n
        o_delta = o_cht + nch
        self.F, self.IB = B.new_blocks(n + 3 * n + nch + 3 * n * nch)
        F, IB = self.F, self.IB
        IB[I_INDEX] = self.index
        IB[I_N] = n
        IB[I_PATH_KIND] = self.path.kind
        IB[I_OFF_ALOCAL] = o_alocal
        IB[I_OFF_BASE] = o_base
        IB[I_N_CHANGES] = nch
        IB[I_OFF_CHT] = o_cht
        IB[I_OFF_DELTA] = o_delta
        F[FM_PP:FM_PP + 6] = self.path.pp
        F[o_base:o_cht] = self.offsets.base_flat
        F[o_cht:o_delta] = self.offsets.change_t
        F[o_delta:o_delta + 3 * n * nch] = self.offsets.delta_flat
        F[FM_RAMP_S] = self.offsets.ramp_s
        blocks = (F, IB)
        self.bs = Backstepping(ctl, blocks=blocks)
        self.esn = CriticESN(scenario.esn, use_scipy=use_scipy, stable_options=stable_options)
        self.dob = DisturbanceObserver(scenario.dob, blocks=blocks)
        self.cmd = CommandMapper(scenario.limits, float(ctl.kappa_1_s), blocks=blocks)
        self.theta = PathParameter(scenario.leader.theta0_rad, scenario.leader.theta_dot0_rad_s,
                                   scenario.limits.theta_dot_max_rad_s, blocks=blocks)
        self.theta_scale = float(scenario.esn.theta_scale) if scenario.esn.mode == "stable" else 1.0
        self.filter_w = 2.0 * math.pi * float(ctl.fid_filter_hz)
        self.sync = PathSync(ctl, scenario.limits, n, self.index)  # controller.path_sync
        IB[I_SYNC_ON] = 1 if self.sync.enabled else 0
        F[B.SYNC_GAIN] = self.sync.gain
        F[B.SYNC_FRAC] = self.sync.frac
        F[B.SYNC_DAMP_S] = self.sync.damping_s
        F[B.SYNC_LAG_S] = self.sync.lag_s
        F[B.RJ_RAMP_S] = float(ctl.rejoin_ramp_s)  # 0: no ramp, the rejoin as before
        F[B.RJ_SPEED_M_S] = float(ctl.rejoin_ramp_speed_m_s)  # 0: the ramp takes T whatever e0
        F[B.RJ_FROM_VELOCITY] = 1.0 if ctl.rejoin_ramp_start == "velocity" else 0.0
        F[B.RJ_GATE_M] = float(ctl.rejoin_gate_m)  # 0: in the formation from the rejoin on
        self._no_theta = np.zeros(n)  # the neighbour-θ argument of a tick given none
        F[FM_THETA_SCALE] = self.theta_scale
        F[FM_FILTER_W] = self.filter_w
        # views of the block (names of the pure-Python core)
        self.I = F[FM_I:FM_I + 6]                   # ℑ = [e; f̃]
        self.pub = F[FM_PUB:FM_PUB + 12].reshape(4, 3)  # own NeighbourState row: e, f̃, ė, f̃̇
        self.fid_star = F[FM_FID_STAR:FM_FID_STAR + 3]  # f_id* of the last tick (used this tick)
        self.ff_filt = F[FM_FF_FILT:FM_FF_FILT + 3]     # low-pass state of the ff part of f_id
        self.a_local = F[o_alocal:o_alocal + n]     # adjacency row with rejected neighbours dropped
        self._EF, self._EI = self.esn.EF, self.esn.EI
        self._step = formation_step
        self.set_kind(kind or ctl.kind)
        self.reset()

    # ------------------------------------------------------------------ control
    def set_kind(self, kind: str) -> None:
        """Switch the law in flight; the learning and observer states are kept (bumpless)."""
        if kind not in KINDS:
            raise ValueError(f"controller kind {kind!r}: expected one of {', '.join(KINDS)}")
        self.IB[I_KIND] = KINDS.index(kind)

    @property
    def kind(self) -> str:
        return KINDS[int(self.IB[I_KIND])]

    @property
    def last_time_usec(self) -> int | None:
        return int(self.IB[I_LAST_T]) if self.IB[I_HAS_LAST] else None

    @property
    def _div_what(self) -> str:
        return NONFINITE_NAMES[int(self.IB[I_DIV_WHAT])]

    def apply_params(self, p) -> None:
        """Take the law's MAVLink parameters (a `core.params.ParamValues`): the one way a tuning
        reaches the law between ticks, like PX4's `parameters_update()`. Idempotent: the same
        values leave every state as it is. The kind (FORM_KIND) switches through `set_kind`."""
        self.bs.k1 = float(p.FORM_K1)
        self.bs.k2 = float(p.FORM_K2)
        self.bs.k3 = float(p.FORM_K3)
        self.bs.cross_k3 = float(p.FORM_XCAP_K3)
        self.esn.lam = float(p.ESN_LAMBDA)
        self.esn.sigma = float(p.ESN_SIGMA)
        self.esn.alpha = float(p.ESN_ALPHA)
        self.esn.beta = float(p.ESN_BETA)
        self.dob.gain = float(p.DOB_GAIN)
        self.cmd.phi_max = float(p.LIM_PHI_MAX)
        self.cmd.gamma_max = float(p.LIM_GAMMA_MAX)
        # the rejoin's: the ramp's length and top speed take effect at the next rejoin, the gate
        # on the next tick (0 lets a vehicle still joining into the formation at once)
        self.F[B.RJ_RAMP_S] = float(p.FORM_RJ_RAMP)
        self.F[B.RJ_SPEED_M_S] = float(p.FORM_RJ_SPD)
        self.F[B.RJ_GATE_M] = float(p.FORM_RJ_GATE)
        self.F[B.RJ_FROM_VELOCITY] = float(p.FORM_RJ_START)  # index of rejoin_ramp_start

    def reset(self) -> None:
        self.esn.reset(); self.dob.reset(); self.bs.reset(); self.cmd.reset(); self.theta.reset()
        F, IB = self.F, self.IB
        self.pub.fill(0.0); self.fid_star.fill(0.0); self.ff_filt.fill(0.0)
        F[FM_FF_PREV:FM_FF_PREV + 3] = 0.0
        F[B.SYNC_STATE:B.SYNC_STATE + 5] = 0.0
        IB[I_FF_STARTED] = 0
        IB[I_HAS_LAST] = 0
        IB[I_LAST_T] = 0
        IB[I_REJOINED_AT] = -1
        IB[I_REJOIN_PENDING] = 0
        IB[B.I_RJ_ACTIVE] = 0
        IB[B.I_RJ_JOINING] = 0
        IB[I_SYNC_REJ] = 0
        IB[I_REJ_INPUTS] = 0
        IB[I_REJ_NBRS] = 0
        IB[I_TICKS] = 0
        IB[I_DIVERGED] = 0
        IB[I_DIV_AT] = -1
        IB[I_DIV_WHAT] = 0

    def publish_into(self, nbr_row: np.ndarray) -> None:
        """This vehicle's NeighbourState row: e, f̃, ė, f̃̇ (float64[4, 3])."""
        nbr_row[...] = self.pub

    @property
    def rejoin_error_m(self) -> float:
        """How far off its target point the vehicle was at its last rejoin: the ramp's e0, or
        (no ramp) |e| as published."""
        F = self.F
        v = F[B.RJ_E0:B.RJ_E0 + 3] if F[B.RJ_RAMP_S] > 0.0 else self.pub[0]
        return float(math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))

    def request_rejoin(self) -> None:
        """The vehicle comes back to the formation (re-armed, failsafe cleared after a gap, told
        to rejoin): its next tick places θ, ϕ where the vehicle is (as a firmware restarted in
        flight, `rejoin`) and does not integrate the law's states over the gap (dt = 0). From
        there the path-parameter coordination takes θ to the neighbours' at its bounded rate
        and the airspeed correction brings the vehicle into its slot (issue 12; a jump of θ to
        the neighbours' mean was measured worse: docs/controller.md "Rejoin")."""
        self.IB[I_REJOIN_PENDING] = 1
        if self.F[B.RJ_GATE_M] > 0.0:
            # out of the formation from now, not from the next tick: the NBR row of this tick
            # already says so (the compiled `rejoin` sets it again)
            self.IB[B.I_RJ_JOINING] = 1

    def update(self, time_usec: int, own: np.ndarray, nbr: np.ndarray, nbr_valid: np.ndarray,
               adjacency_row: np.ndarray, out: ControlOutput,
               nbr_theta: np.ndarray | None = None) -> int:
        """One tick (module docstring): one call of the compiled `formation_step`. `nbr_theta[N]`:
        the neighbours' published θ_j (the NBR rows' theta_rad), used by the path-parameter
        coordination only (controller.path_sync = consensus; None: no coordination this tick),
        with the same validity and weights as the consensus (a_local)."""
        IB = self.IB
        if nbr_theta is None:
            IB[I_SYNC_ACTIVE] = 0
            nbr_theta = self._no_theta
        else:
            IB[I_SYNC_ACTIVE] = IB[I_SYNC_ON]
        return self._step(self.F, IB, self._EF, self._EI, out.O, int(time_usec), own, nbr,
                          nbr_valid, adjacency_row, nbr_theta)


guard_cache(__file__, _finite3, _clip, _hold_safe, _dist2, rejoin, _start_rejoin_ramp,
            _with_rejoin_ramp, formation_step)
