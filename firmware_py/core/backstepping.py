"""Backstepping feedback (9) and (13) with its guards.

Model quantities (equations.md §2), for speed V, heading ψ, flight-path angle γ, path parameter
rate ϕ and path derivatives p0', p0'' at the UAV's own θ:

    f = V [cψ cγ, sψ cγ, sγ] − p0' ϕ,   F = −p0'' ϕ²,
    G = [[−V sψ cγ, −V cψ sγ, −r_x'], [V cψ cγ, −V sψ sγ, −r_y'], [0, V cγ, −r_z']]

Virtual control (9): f_id^a = −k2 Σ_j a_ij (e_i − e_j) − k1 e_i + Δṗ_i.
Feedback (13):
    u^a = −G⁻¹ { k2 Σ_j a_ij [(e_i − e_j) + (f̃_i − f̃_j)]
                 + k2 f̃_i/‖f̃_i‖²_g · e_iᵀ Σ_j a_ij (f̃_i − f̃_j)
                 + F + k3 f̃ + e − ḟ_id }

Guards (the paper is silent on all four):
* f̃/‖f̃‖²: the denominator is max(‖f̃‖², g²) with g = controller.ftilde_guard_m_s. Below g the
  term becomes k2 f̃/g² · (…), which goes to zero with f̃ instead of blowing up; its magnitude is
  bounded by k2 |eᵀ Σ a (f̃_i − f̃_j)| / g everywhere.
* ḟ_id: analytic derivative of (9), ḟ_id^a = −k2 Σ a_ij (ė_i − ė_j) − k1 ė_i + Δp̈_i, with the
  unknown disturbance dropped, ė_i ≈ f_i − Δṗ_i (the DOB controller adds its estimate d̂), and the
  neighbours' ė_j from their one-tick-old NeighbourState. The feed-forward part of f_id (f_id* of
  the ESN, or −d̂ of the DOB) has no analytic derivative: the caller differentiates it with a
  first-order filter of bandwidth controller.fid_filter_hz (see formation.py).
* The cross-coupling term's gain. The term is c·f̃ with c = k2 eᵀΣ a_ij(f̃_i − f̃_j)/max(‖f̃‖², g²),
  a gain on f̃ beside k3. It is large where the vehicle's own f̃ is small and its e and its
  neighbours' f̃ are not, as after a rejoin: measured 4500/s on jsbsim-b (k3 = 0.6). Above 2/dt
  (1000/s at the 2 ms tick) the discrete loop flips sign every tick: φ_c, γ_c and µ chatter
  between their limits. Below that, a c ≫ k3 still holds f̃ at 0, which takes the unit e-term's
  stiffness out of the e/f̃ loop: e then settles near d/(k1 + Σa k2), 10–14 m in jsbsim-b's
  wind, a second equilibrium that keeps c large (docs/controller.md "Rejoin"). So |c| ≤ cross_k3·k3
  (controller.cross_gain_max_k3, default 10; 0 leaves the paper's term uncapped). Where the cap
  binds, the term cancels part of the k2 eᵀΣ(f̃_i − f̃_j) of the Lyapunov derivative instead of
  all of it. Counted in I_CROSS_CAPPED.
* G⁻¹: G is singular when the UAV flies perpendicular to the path tangent (det G ∝ V² cγ v̂·p0')
  or when V cγ → 0. The inverse is the Tikhonov-damped one, G⁺ = (GᵀG + ε² I)⁻¹ Gᵀ with
  ε = controller.g_min_singular: each singular value s is inverted as s/(s² + ε²), equal to 1/s
  to relative 1e-6 once s > 1000 ε, and never more than 1/(2ε). The commands that follow are
  saturated (commands.py), so a near-singular G gives finite, bounded outputs.
Compiled core: `kinematics_s`, `damped_solve`, `consensus`, `virtual_control_s` and `feedback_s`
(numba, nopython, cached) are the one source of these equations; the controller's compiled step
calls them on scalars, and `kinematics`, `Backstepping` are the readable layer (their gains are
views over the BS_* slots of the controller's F block, blocks.py).
"""
from __future__ import annotations

import math

from numba import njit

from . import blocks as B
from .blocks import FSlot, ISlot, guard_cache


@njit(cache=True)
def kinematics_s(V, psi, gamma, rx, ry, rz, ddx, ddy, ddz, phi):
    """(f, F, G) of equations.md §2 as tuples: f (3), F (3), G row-major (9); r = p0', dd = p0''."""
    cp = math.cos(psi); sp = math.sin(psi)
    cg = math.cos(gamma); sg = math.sin(gamma)
    f = (V * cp * cg - rx * phi, V * sp * cg - ry * phi, V * sg - rz * phi)
    p2 = phi * phi
    F = (-ddx * p2, -ddy * p2, -ddz * p2)
    G = (-V * sp * cg, -V * cp * sg, -rx,
         V * cp * cg, -V * sp * sg, -ry,
         0.0, V * cg, -rz)
    return f, F, G


def kinematics(V: float, psi: float, gamma: float, dp0, ddp0, phi: float):
    """(f, F, G) as tuples: f (3), F (3), G row-major (9)."""
    return kinematics_s(float(V), float(psi), float(gamma), float(dp0[0]), float(dp0[1]),
                        float(dp0[2]), float(ddp0[0]), float(ddp0[1]), float(ddp0[2]), float(phi))


@njit(cache=True)
def damped_solve(G, v0, v1, v2, eps):
    """x = (GᵀG + ε²I)⁻¹ Gᵀ v for G row-major (9 floats), by Cramer's rule on the SPD matrix."""
    g0, g1, g2, g3, g4, g5, g6, g7, g8 = G
    # w = Gᵀ v
    w0 = g0 * v0 + g3 * v1 + g6 * v2
    w1 = g1 * v0 + g4 * v1 + g7 * v2
    w2 = g2 * v0 + g5 * v1 + g8 * v2
    e2 = eps * eps
    a00 = g0 * g0 + g3 * g3 + g6 * g6 + e2
    a01 = g0 * g1 + g3 * g4 + g6 * g7
    a02 = g0 * g2 + g3 * g5 + g6 * g8
    a11 = g1 * g1 + g4 * g4 + g7 * g7 + e2
    a12 = g1 * g2 + g4 * g5 + g7 * g8
    a22 = g2 * g2 + g5 * g5 + g8 * g8 + e2
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv = 1.0 / det
    return ((c00 * w0 + c01 * w1 + c02 * w2) * inv,
            (c01 * w0 + c11 * w1 + c12 * w2) * inv,
            (c02 * w0 + c12 * w1 + c22 * w2) * inv)


@njit(cache=True)
def consensus(x0, x1, x2, nbr, k, a_row, index):
    """Σ_j a_ij (x_i − x_j) with x_j = nbr[j, k, :] (one tick old)."""
    s0 = s1 = s2 = 0.0
    for j in range(a_row.shape[0]):
        if j == index:
            continue
        a = a_row[j]
        if a == 0.0:
            continue
        s0 += a * (x0 - nbr[j, k, 0])
        s1 += a * (x1 - nbr[j, k, 1])
        s2 += a * (x2 - nbr[j, k, 2])
    return s0, s1, s2


@njit(cache=True)
def virtual_control_s(k1, k2, e, dp_dot, s_e):
    """f_id^a of (9), −k2 Σ a (e_i − e_j) − k1 e_i + Δṗ_i; with (ė, Δp̈, Σ a(ė_i − ė_j)) its rate."""
    return (-k2 * s_e[0] - k1 * e[0] + dp_dot[0],
            -k2 * s_e[1] - k1 * e[1] + dp_dot[1],
            -k2 * s_e[2] - k1 * e[2] + dp_dot[2])


@njit(cache=True)
def feedback_s(k2, k3, guard2, eps, cross_k3, G, F, e, ft, s_e, s_ft, fdot_id):
    """u^a of (13) with the guarded f̃/‖f̃‖², the cross-coupling gain capped at cross_k3·k3
    (cross_k3 = 0: uncapped); returns (u (3), 1 if the ‖f̃‖ guard was active, 1 if the cap was)."""
    n2 = ft[0] * ft[0] + ft[1] * ft[1] + ft[2] * ft[2]
    hit = 0
    if n2 < guard2:
        hit = 1
        n2 = guard2
    # the cross-coupling term is `cross`·f̃: a gain on f̃ beside k3 (the module docstring's cap)
    cross = k2 * (e[0] * s_ft[0] + e[1] * s_ft[1] + e[2] * s_ft[2]) / n2
    capped = 0
    cross_max = cross_k3 * k3
    if cross_max > 0.0 and abs(cross) > cross_max:
        cross = math.copysign(cross_max, cross)
        capped = 1
    v0 = k2 * (s_e[0] + s_ft[0]) + cross * ft[0] + F[0] + k3 * ft[0] + e[0] - fdot_id[0]
    v1 = k2 * (s_e[1] + s_ft[1]) + cross * ft[1] + F[1] + k3 * ft[1] + e[1] - fdot_id[1]
    v2 = k2 * (s_e[2] + s_ft[2]) + cross * ft[2] + F[2] + k3 * ft[2] + e[2] - fdot_id[2]
    x = damped_solve(G, v0, v1, v2, eps)
    return (-x[0], -x[1], -x[2]), hit, capped


def _t3(x):
    return (float(x[0]), float(x[1]), float(x[2]))


class Backstepping:
    """Feedback part of the controller: (9), its rate, and (13). Gains: views over BS_* slots."""

    k1 = FSlot(B.BS_K1)
    k2 = FSlot(B.BS_K2)
    k3 = FSlot(B.BS_K3)
    guard2 = FSlot(B.BS_GUARD2)
    eps = FSlot(B.BS_EPS)
    cross_k3 = FSlot(B.BS_CROSS_K3)
    cross_capped = ISlot(B.I_CROSS_CAPPED)  # ticks where the cross-coupling gain was capped
    guard_active = ISlot(B.I_GUARD_ACTIVE)  # ticks where ‖f̃‖ < guard (for telemetry)

    def __init__(self, controller_section, blocks=None):
        self.F, self.I = blocks if blocks is not None else B.new_blocks()
        c = controller_section
        self.k1 = float(c.k1)
        self.k2 = float(c.k2)
        self.k3 = float(c.k3)
        self.guard2 = float(c.ftilde_guard_m_s) ** 2
        self.eps = float(c.g_min_singular)
        self.cross_k3 = float(c.cross_gain_max_k3)
        self.guard_active = 0
        self.cross_capped = 0

    def reset(self) -> None:
        self.guard_active = 0
        self.cross_capped = 0

    def consensus(self, x, nbr, k: int, a_row, index: int):
        """Σ_j a_ij (x_i − x_j) with x_j = nbr[j, k, :] (one tick old)."""
        return consensus(float(x[0]), float(x[1]), float(x[2]), nbr, int(k), a_row, int(index))

    def virtual_control(self, e, dp_dot, s_e):
        """f_id^a of (9) given the consensus sum s_e = Σ a (e_i − e_j)."""
        return virtual_control_s(self.k1, self.k2, _t3(e), _t3(dp_dot), _t3(s_e))

    def virtual_control_rate(self, edot, dp_ddot, s_edot):
        """ḟ_id^a: (9) differentiated, s_edot = Σ a (ė_i − ė_j)."""
        return self.virtual_control(edot, dp_ddot, s_edot)

    def feedback(self, G, F, e, ft, s_e, s_ft, fdot_id):
        """u^a of (13). s_e, s_ft: consensus sums of e and f̃; fdot_id: ḟ_id (3)."""
        u, hit, capped = feedback_s(self.k2, self.k3, self.guard2, self.eps, self.cross_k3,
                                    tuple(float(g) for g in G), _t3(F), _t3(e), _t3(ft),
                                    _t3(s_e), _t3(s_ft), _t3(fdot_id))
        self.I[B.I_GUARD_ACTIVE] += hit
        self.I[B.I_CROSS_CAPPED] += capped
        return u


guard_cache(__file__, kinematics_s, damped_solve, consensus, virtual_control_s, feedback_s)
