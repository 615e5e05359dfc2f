"""Desired formation offsets Δp_i(t) with Δṗ_i and Δp̈_i.

The offsets start at `formation.offsets_m`; at each `change_t_s[k]` the formation moves to
`change_offsets_m[k]` over `change_ramp_s` seconds. The blend is a superposition of quintic
smoothsteps, Δp(t) = P₀ + Σ_k (P_k − P_{k−1}) S((t − t_k)/T), S(τ) = 6τ⁵ − 15τ⁴ + 10τ³ clamped to
[0, 1]: S, S', S'' are continuous (S'(0)=S'(1)=S''(0)=S''(1)=0), so Δp is C2 and Δp̈ (which enters
ḟ_id through (9)) has no jumps. Overlapping changes simply add, and after the last ramp
Δp = P_last exactly.

Compiled core: the one source of the blend is `offsets_eval`, on flat tables (base[N·3],
change_t[K], delta[K·N·3]) that the controller's compiled step also holds; a deferred kernel
(plain Python until the compiled step's module is imported, then numba; see paths.py).
"""
from __future__ import annotations

import numpy as np

from .blocks import deferred_kernel


@deferred_kernel
def offsets_eval(base, change_t, delta, n, ramp_s, t_s, i):
    """Δp_i(t), Δṗ_i(t), Δp̈_i(t) (9 floats): the superposed quintic smoothsteps above.
    base: P₀ flat [N·3]; change_t: t_k [K] (sorted); delta: P_k − P_{k−1} flat [K·N·3]."""
    x0 = base[3 * i]; x1 = base[3 * i + 1]; x2 = base[3 * i + 2]
    v0 = v1 = v2 = 0.0
    a0 = a1 = a2 = 0.0
    T = ramp_s
    for k in range(change_t.shape[0]):
        tk = change_t[k]
        if t_s <= tk:
            break
        o = 3 * (k * n + i)
        d0 = delta[o]; d1 = delta[o + 1]; d2 = delta[o + 2]
        tau = (t_s - tk) / T
        if tau >= 1.0:
            x0 += d0; x1 += d1; x2 += d2
            continue
        t2 = tau * tau
        s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
        ds = 30.0 * t2 * (1.0 - tau) * (1.0 - tau) / T
        dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (T * T)
        x0 += d0 * s; x1 += d1 * s; x2 += d2 * s
        v0 += d0 * ds; v1 += d1 * ds; v2 += d2 * ds
        a0 += d0 * dds; a1 += d1 * dds; a2 += d2 * dds
    return x0, x1, x2, v0, v1, v2, a0, a1, a2


@deferred_kernel
def offsets_positions_into(base, change_t, delta, n, ramp_s, t_s, out):
    """out[T, N, 3] = Δp_i(t_s[k]) for every k and i: `offsets_eval`'s positions over a series
    (offline analysis), in one call instead of one per sample and vehicle."""
    for k in range(t_s.shape[0]):
        for i in range(n):
            x0, x1, x2, _v0, _v1, _v2, _a0, _a1, _a2 = offsets_eval(base, change_t, delta, n,
                                                                     ramp_s, t_s[k], i)
            out[k, i, 0] = x0
            out[k, i, 1] = x1
            out[k, i, 2] = x2


class FormationOffsets:
    def __init__(self, formation_section, n_vehicles: int):
        base = np.asarray(formation_section.offsets_m, dtype=np.float64)
        if base.shape != (n_vehicles, 3):
            raise ValueError(f"formation.offsets_m: expected {n_vehicles} rows of 3, "
                             f"got {base.shape}")
        sets = [base] + [np.asarray(m, dtype=np.float64)
                         for m in formation_section.change_offsets_m]
        self.n = n_vehicles
        self.base = base.copy()
        self.change_t_s = tuple(float(t) for t in formation_section.change_t_s)
        # delta[k, i, :] = P_{k+1}[i] − P_k[i]
        self.delta = np.zeros((len(self.change_t_s), n_vehicles, 3))
        for k in range(len(self.change_t_s)):
            self.delta[k] = sets[k + 1] - sets[k]
        self.ramp_s = float(formation_section.change_ramp_s)
        # flat tables of the compiled evaluation
        self.base_flat = self.base.reshape(-1).copy()
        self.change_t = np.array(self.change_t_s, dtype=np.float64)
        self.delta_flat = self.delta.reshape(-1).copy()

    def reset(self) -> None:
        pass  # stateless: a function of time

    def eval_into(self, t_s: float, i: int, dp: np.ndarray, dp_dot: np.ndarray,
                  dp_ddot: np.ndarray) -> None:
        x0, x1, x2, v0, v1, v2, a0, a1, a2 = offsets_eval(
            self.base_flat, self.change_t, self.delta_flat, self.n, self.ramp_s, float(t_s), int(i))
        dp[0] = x0; dp[1] = x1; dp[2] = x2
        dp_dot[0] = v0; dp_dot[1] = v1; dp_dot[2] = v2
        dp_ddot[0] = a0; dp_ddot[1] = a1; dp_ddot[2] = a2

    def positions_m(self, t_s) -> np.ndarray:
        """Δp[T, N, 3] at the times t_s[T] (s), for offline analysis (allocates; not for a
        tick)."""
        t_s = np.ascontiguousarray(t_s, dtype=np.float64)
        out = np.empty((t_s.shape[0], self.n, 3))
        offsets_positions_into(self.base_flat, self.change_t, self.delta_flat, self.n,
                               self.ramp_s, t_s, out)
        return out
