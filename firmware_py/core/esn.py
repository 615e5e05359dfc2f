"""Critic echo state network (27) and its tuning law (36)–(42), literal and stable modes.

Notation (docs/controller.md, ../shared/paper/equations.md §5): ℑ = [e; f̃] ∈ ℜ⁶, reservoir
b ∈ ℜⁿ, z = [ℑ; b], M = Ŵ3 z (the critic's estimate of ∇V*), C = blkdiag(I3, G_s),
P_τ = C R_τ⁻¹ Cᵀ, P_d = K R_d⁻¹ Kᵀ, P̄ = P_τ − P_d, H = −½ P̄ M.

Every term of dŴ3/dt is rank one, c zᵀ with a 6-vector c, so over one tick (z frozen) the weight
ODE reduces to a 6-dimensional ODE for M: Ŵ3(s) = Ŵ3(0) + a(s) zᵀ, M(s) = M(0) + ‖z‖² a(s),
ȧ = c(M). The stable mode integrates that small ODE with sub-steps (and the damping term exactly)
for the cost of scalar maths, then applies one rank-one update to Ŵ3.

Reservoir: W = [W1 W2] is one CSR matrix acting on z_prev = [ℑ; b], so (27) needs one sparse
matvec per tick. Each row of W2 holds max(1, round(density·n)) entries at distinct random columns,
each row of W1 max(1, round(density·6)); values uniform in [−1, 1]; W2 is scaled to spectral radius
`spectral_radius` (largest |eigenvalue| from ARPACK), W1 by `input_scale`; generator
numpy.random.default_rng(esn.seed). Storage is 12 bytes per non-zero (float64 + int32), never a
dense n×n array. The matvec writes into preallocated buffers (scipy's csr_matvec, y += A x, or a
numpy take/multiply/add.reduceat fallback that relies on every row being non-empty).

Policies (32)(33): τ̂* = −½ R_τ⁻¹ Cᵀ M = [f_id*; u_s*], d̂ = ½ R_d⁻¹ Kᵀ M. e_H (34) in closed form.
Γ (39) = 0 if ∇L3ᵀ H < 0 else 1, ∇L3 = 2 Q_ℑ ℑ.

Modes (esn.mode):
* ``literal``: (42) exactly as printed, T2 with its printed plus sign, explicit Euler at the tick:
  Ŵ3 ← Ŵ3 + dt·c(M) zᵀ, b ← b + dt·ḃ.
* ``stable``: the changes measured in docs/controller.md, each switchable (esn.stable_*):
  T2 with the damping sign, integrated exactly (rate λσ‖z‖²/(1+‖z‖²)); the gradient and T3
  normalised by (1 + ‖H‖²‖z‖²) (normalised LMS), T1 by (1 + ‖z‖² tr P̄); `substeps` explicit
  sub-steps of the 6-dimensional M-ODE per tick; projection of Ŵ3 onto ‖Ŵ3‖_F ≤ w3_max. The
  path-parameter rescaling is applied by the caller, which hands in G_s (third column of G divided
  by esn.theta_scale).

Bounded policy (esn.policy = "bounded", a departure from the paper; docs/controller.md "The
bounded policy"): the input cost τᵀR_ττ is replaced by W(τ) = Σ_j 2 R_j ∫₀^τ_j λ_j atanh(v/λ_j) dv
(Abu-Khalaf & Lewis), so τ̂*_j = −λ_j tanh(D_j/λ_j), D = ½ R⁻¹ Cᵀ M, and W(τ̂*) + Mᵀ C τ̂* =
−2 Σ_j R_j λ_j² ln cosh(D_j/λ_j) enters e_H; H = C τ̂* + K d̂ (= ∂e_H/∂M), T1 = Γλ(−∂(∇L3ᵀH)/∂M).
λ_j (E_LAMB) come from the command limits each tick (`esn_set_bounds`); R_j (E_RJ) = r_τ, or
r_τ/λ_j² with esn.weighting = "limits"; esn.drift = "backstepping" adds the feedback's own error
dynamics A ℑ = [−k1 e + f̃; −e − k3 f̃] to H and Mᵀ A ℑ to e_H. The quadratic law's code path is
not touched: `_terms` hands over to `_terms_bounded` on one flag test.

Compiled core: the kernels below (numba, nopython, cached) are the one source of (27), (32)–(42):
`esn_evaluate` (z, M = Ŵ3 z, (32)(33), H, e_H (34), Γ (39)) and `esn_advance` (the CSR matvec of
(27), the weight ODE of (42) through `_terms` / `_rate_literal` / `_rate_stable` /
`_weight_step`, the rank-one Ŵ3 update, the reservoir step, the projection). They work on two
blocks allocated once:
* EF (float64): the E_* slots below (parameters, flags, the 6-vectors M, τ̂*, d̂, H, the ℑ and
  G_s of the last evaluate, e_H, Γ, ‖Ŵ3‖, ‖z‖², scratch), then Ŵ3 (6 × (6+n), row-major),
  z = [ℑ; b] (6+n), the drive W1 ℑ + W2 b (n) and the CSR values (nnz);
* EI (int32): n, nnz, the CSR row pointers (n+1) and column indices (nnz).
`CriticESN` is the readable layer: its attributes are views over these blocks. Every sum is in
the order of the pure-Python reference it replaced (scipy's csr_matvec row loop; M = Ŵ3 z, ‖z‖²
and ‖Ŵ3‖_F through BLAS dgemv / ddot, as numpy.dot did), so the compiled law reproduces it bit
for bit (hil_tests/unit/test_core_equivalence.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .blocks import FSlot, _layout, guard_cache


@dataclass
class StableOptions:
    damp_t2: bool = True        # T2 as −λσ M zᵀ (σ-modification sign), exact exponential decay
    normalise: bool = True      # divide gradient/T3 by (1+‖H‖²‖z‖²), T1 by (1+‖P̄∇L3‖‖z‖²/‖∇L3‖)
    project: bool = True        # ‖Ŵ3‖_F ≤ w3_max after each tick


def row_counts(n: int, density: float) -> tuple[int, int]:
    """(k1, k2): the non-zeros per reservoir row in W1 (of 6 inputs) and in W2 (of n units)."""
    return max(1, int(round(density * 6))), max(1, int(round(density * n)))


def _build_reservoir(n: int, density: float, rho: float, input_scale: float, seed: int):
    """CSR arrays (data, indices, indptr) of [W1 W2] (n × (6+n)) and the W2 scaling used."""
    rng = np.random.default_rng(seed)
    k1, k2 = row_counts(n, density)
    rows_idx = []
    rows_val = []
    w2_rows = []
    for _ in range(n):
        c1 = np.sort(rng.choice(6, size=k1, replace=False))
        c2 = np.sort(rng.choice(n, size=k2, replace=False))
        v1 = rng.uniform(-1.0, 1.0, size=k1) * input_scale
        v2 = rng.uniform(-1.0, 1.0, size=k2)
        rows_idx.append((c1, c2))
        rows_val.append((v1, v2))
        w2_rows.append((c2, v2))
    # spectral radius of W2 (sparse): ARPACK for large n, dense eigvals for tiny ones
    import scipy.sparse as sp
    indptr2 = np.arange(0, n * k2 + 1, k2)
    W2 = sp.csr_matrix((np.concatenate([v for _, v in w2_rows]),
                        np.concatenate([c for c, _ in w2_rows]), indptr2), shape=(n, n))
    if n <= 16:
        radius = float(np.max(np.abs(np.linalg.eigvals(W2.toarray()))))
    else:
        from scipy.sparse.linalg import eigs
        radius = float(np.abs(eigs(W2, k=1, which="LM", v0=np.ones(n),
                                   return_eigenvectors=False, maxiter=20 * n)[0]))
    scale = rho / radius if radius > 0 else 0.0
    data = np.empty(n * (k1 + k2))
    indices = np.empty(n * (k1 + k2), dtype=np.int32)
    indptr = np.arange(0, n * (k1 + k2) + 1, k1 + k2, dtype=np.int32)
    for r in range(n):
        (c1, c2), (v1, v2) = rows_idx[r], rows_val[r]
        s = r * (k1 + k2)
        indices[s:s + k1] = c1
        indices[s + k1:s + k1 + k2] = c2 + 6
        data[s:s + k1] = v1
        data[s + k1:s + k1 + k2] = v2 * scale
    return data, indices, indptr, scale



# ---------------------------------------------------------------- EF header layout
_E, E_HDR = _layout([
    ("E_ALPHA", 1), ("E_BETA", 1), ("E_LAM", 1), ("E_SIGMA", 1), ("E_Q", 1), ("E_R_TAU", 1),
    ("E_R_D", 1), ("E_Q_L3", 1), ("E_W3_MAX", 1), ("E_W3_RUNAWAY", 1),
    # flags (0/1) and the sub-step count
    ("E_LITERAL", 1), ("E_T1", 1), ("E_T2", 1), ("E_T3", 1), ("E_SUBSTEPS", 1),
    ("E_DAMP_T2", 1), ("E_NORMALISE", 1), ("E_PROJECT", 1),
    # bounded policy (esn.policy = bounded, a departure from the paper): flag, f_id* bound (m/s),
    # fraction of the command limits, and the six bounds λ_j of τ̂* = [f_id*; u_s*] in use
    ("E_BOUNDED", 1), ("E_FID_MAX", 1), ("E_BOUND_FRAC", 1), ("E_LAMB", 6),
    # its input weights R_j (6): r_τ each (esn.weighting = uniform) or r_τ/λ_j² (limits)
    ("E_WLIMITS", 1), ("E_RJ", 6),
    # the feedback's own error dynamics in its Hamiltonian (esn.drift = backstepping): flag, k1, k3
    ("E_DRIFT", 1), ("E_K1", 1), ("E_K3", 1),
    # state of the last evaluate
    ("E_M", 6), ("E_TAU", 6), ("E_DHAT", 3), ("E_H", 6), ("E_IPREV", 6), ("E_G", 9),
    ("E_EH", 1), ("E_GAMMA_OP", 1), ("E_W3_NORM", 1), ("E_Z_NORM2", 1), ("E_PROJECTIONS", 1),
    ("E_HAVE_EVAL", 1),
    # scratch of the weight step: working M, rate c, H and ½P̄∇L3 of _terms
    ("E_SM", 6), ("E_SC", 6), ("E_SH", 6), ("E_SPL", 6), ("E_SA", 6),
    # scratch of the bounded policy: τ̂*(M) and sech²(D_j/λ_j)
    ("E_STAU", 6), ("E_SSECH", 6),
])
E_ALPHA = _E["E_ALPHA"]
E_BETA = _E["E_BETA"]
E_LAM = _E["E_LAM"]
E_SIGMA = _E["E_SIGMA"]
E_Q = _E["E_Q"]
E_R_TAU = _E["E_R_TAU"]
E_R_D = _E["E_R_D"]
E_Q_L3 = _E["E_Q_L3"]
E_W3_MAX = _E["E_W3_MAX"]
E_W3_RUNAWAY = _E["E_W3_RUNAWAY"]
E_LITERAL = _E["E_LITERAL"]
E_T1 = _E["E_T1"]
E_T2 = _E["E_T2"]
E_T3 = _E["E_T3"]
E_SUBSTEPS = _E["E_SUBSTEPS"]
E_DAMP_T2 = _E["E_DAMP_T2"]
E_NORMALISE = _E["E_NORMALISE"]
E_PROJECT = _E["E_PROJECT"]
E_BOUNDED = _E["E_BOUNDED"]
E_FID_MAX = _E["E_FID_MAX"]
E_BOUND_FRAC = _E["E_BOUND_FRAC"]
E_LAMB = _E["E_LAMB"]
E_WLIMITS = _E["E_WLIMITS"]
E_RJ = _E["E_RJ"]
E_DRIFT = _E["E_DRIFT"]
E_K1 = _E["E_K1"]
E_K3 = _E["E_K3"]
E_STAU = _E["E_STAU"]
E_SSECH = _E["E_SSECH"]
E_M = _E["E_M"]
E_TAU = _E["E_TAU"]
E_DHAT = _E["E_DHAT"]
E_H = _E["E_H"]
E_IPREV = _E["E_IPREV"]
E_G = _E["E_G"]
E_EH = _E["E_EH"]
E_GAMMA_OP = _E["E_GAMMA_OP"]
E_W3_NORM = _E["E_W3_NORM"]
E_Z_NORM2 = _E["E_Z_NORM2"]
E_PROJECTIONS = _E["E_PROJECTIONS"]
E_HAVE_EVAL = _E["E_HAVE_EVAL"]
E_SM = _E["E_SM"]
E_SC = _E["E_SC"]
E_SH = _E["E_SH"]
E_SPL = _E["E_SPL"]
E_SA = _E["E_SA"]
EI_HDR = 2  # EI = [n, nnz, indptr (n+1), indices (nnz)]


@dataclass(frozen=True)
class ESNSizes:
    """The sizes of one critic's blocks, from its reservoir size and density alone (what
    `CriticESN` allocates, without drawing the reservoir or solving for its spectral radius:
    tools/analysis/pixhawk_fit.py counts a tick's work from these)."""
    n: int
    nnz: int   # non-zeros of [W1 W2]: n (k1 + k2)
    m: int     # 6 + n, the length of z = [z_i; b] and a row of Ŵ3
    ef_len: int  # float64 block: header, Ŵ3 (6 m), z (m), drive (n), CSR values (nnz)
    ei_len: int  # int32 block: header, row pointers (n + 1), column indices (nnz)

    @property
    def storage_bytes(self) -> int:
        return 8 * self.ef_len + 4 * self.ei_len


def esn_sizes(n: int, density: float) -> ESNSizes:
    k1, k2 = row_counts(n, density)
    nnz = n * (k1 + k2)
    m = 6 + n
    return ESNSizes(n, nnz, m, E_HDR + 6 * m + m + n + nnz, EI_HDR + n + 1 + nnz)


@njit(cache=True)
def esn_views(EF, EI):
    """(n, Ŵ3 (6 × (6+n)), z, drive, CSR values, row pointers, column indices): views."""
    n = EI[0]
    nnz = EI[1]
    m = 6 + n
    o = E_HDR
    W3 = EF[o:o + 6 * m].reshape(6, m)
    o += 6 * m
    z = EF[o:o + m]
    o += m
    drive = EF[o:o + n]
    o += n
    data = EF[o:o + nnz]
    indptr = EI[EI_HDR:EI_HDR + n + 1]
    indices = EI[EI_HDR + n + 1:EI_HDR + n + 1 + nnz]
    return n, W3, z, drive, data, indptr, indices


@njit(cache=True)
def csr_matvec(n, indptr, indices, data, x, y):
    """y = [W1 W2] x, row by row in index order (scipy's csr_matvec loop)."""
    for i in range(n):
        s = 0.0
        for jj in range(indptr[i], indptr[i + 1]):
            s += data[jj] * x[indices[jj]]
        y[i] = s


@njit(cache=True)
def _log_cosh(s):
    """ln cosh s without overflow, and without cancellation near 0."""
    a = abs(s)
    if a < 1e-4:
        return 0.5 * a * a - a * a * a * a / 12.0
    return a + math.log1p(math.exp(-2.0 * a)) - math.log(2.0)


@njit(cache=True)
def _policy_bounded(EF, M, g, tau, sech2):
    """The bounded policy τ̂*_j = −λ_j tanh(D_j/λ_j), D = ½ R⁻¹ Cᵀ M = ½ R⁻¹ [M_e; G_sᵀ M_f] with
    R = diag(R_j) (E_RJ), into tau (6), sech²(D_j/λ_j) into sech2 (6); returns
    Σ_j R_j λ_j² ln cosh(D_j/λ_j): the non-quadratic cost and the input term of the Hamiltonian
    together are W(τ̂*) + Mᵀ C τ̂* = −2 Σ_j R_j λ_j² ln cosh(D_j/λ_j) (module docstring).
    A bound λ_j = +inf gives the quadratic component τ̂*_j = −D_j (the limit λ → ∞)."""
    lc = 0.0
    for j in range(6):
        rj = EF[E_RJ + j]
        if j < 3:
            cm = M[j]
        else:
            k = j - 3
            cm = g[k] * M[3] + g[3 + k] * M[4] + g[6 + k] * M[5]
        dj = 0.5 * cm / rj
        lj = EF[E_LAMB + j]
        if math.isfinite(lj):
            sj = dj / lj
            t = math.tanh(sj)
            tau[j] = -lj * t
            sech2[j] = 1.0 - t * t
            lc += rj * lj * lj * _log_cosh(sj)
        else:
            tau[j] = -dj
            sech2[j] = 1.0
            lc += 0.5 * rj * dj * dj
    return lc


@njit(cache=True)
def _terms_bounded(EF, M, I, g, H, pl):
    """`_terms` for the bounded policy: H = C τ̂* + K d̂ (= ∂e_H/∂M), the Hamiltonian with the
    non-quadratic input cost e_H = ℑᵀQℑ − 2 Σ_j R_j λ_j² ln cosh(D_j/λ_j) + ¼ r_d⁻¹ ‖M_e‖², Γ (39)
    on ∇L3ᵀ H, pl = −∂(∇L3ᵀ H)/∂M = q_l3 (C R⁻¹ S Cᵀ − P_d) ℑ with S = diag sech²(D_j/λ_j).
    Returns (e_H, Γ, 4 (ℑᵀQℑ − e_H)) so that T3 = λ (e_H − ℑᵀQℑ) H as in the quadratic case.
    With E_DRIFT the feedback's error dynamics A ℑ join H and e_H (T3 keeps the policy part)."""
    tau = EF[E_STAU:E_STAU + 6]
    sech2 = EF[E_SSECH:E_SSECH + 6]
    lc = _policy_bounded(EF, M, g, tau, sech2)
    rd = 1.0 / EF[E_R_D]
    for r in range(3):
        H[r] = tau[r] + 0.5 * rd * M[r]                       # τ̂*_e + d̂
        H[3 + r] = g[3 * r] * tau[3] + g[3 * r + 1] * tau[4] + g[3 * r + 2] * tau[5]
    iqi = EF[E_Q] * (I[0] * I[0] + I[1] * I[1] + I[2] * I[2] + I[3] * I[3] + I[4] * I[4]
                     + I[5] * I[5])
    e_h = iqi - 2.0 * lc + 0.25 * rd * (M[0] * M[0] + M[1] * M[1] + M[2] * M[2])
    e_h_policy = e_h
    if EF[E_DRIFT] != 0.0:
        # ℑ̇ = A ℑ + C τ̂* + K d̂ with the feedback's own part A ℑ = [−k1 e + f̃; −e − k3 f̃] ((9),
        # (13) without the neighbours' terms): H += A ℑ, e_H += Mᵀ A ℑ
        k1 = EF[E_K1]; k3 = EF[E_K3]
        for r in range(3):
            ae = -k1 * I[r] + I[3 + r]
            af = -I[r] - k3 * I[3 + r]
            H[r] += ae
            H[3 + r] += af
            e_h += M[r] * ae + M[3 + r] * af
    k = 2.0 * EF[E_Q_L3]
    dot = k * (I[0] * H[0] + I[1] * H[1] + I[2] * H[2] + I[3] * H[3] + I[4] * H[4]
               + I[5] * H[5])
    gamma = 0.0 if dot < 0.0 else 1.0                         # (39)
    ql = EF[E_Q_L3]
    for r in range(3):
        pl[r] = ql * (sech2[r] / EF[E_RJ + r] - rd) * I[r]
    # R⁻¹ S Gᵀ ℑ_f, then G of it
    s0 = sech2[3] / EF[E_RJ + 3] * (g[0] * I[3] + g[3] * I[4] + g[6] * I[5])
    s1 = sech2[4] / EF[E_RJ + 4] * (g[1] * I[3] + g[4] * I[4] + g[7] * I[5])
    s2 = sech2[5] / EF[E_RJ + 5] * (g[2] * I[3] + g[5] * I[4] + g[8] * I[5])
    for r in range(3):
        pl[3 + r] = ql * (g[3 * r] * s0 + g[3 * r + 1] * s1 + g[3 * r + 2] * s2)
    return e_h, gamma, 4.0 * (iqi - e_h_policy)


@njit(cache=True)
def _terms(EF, M, I, g, H, pl):
    """H, e_H (34), Γ (39) and the rate pieces for critic output M, ℑ = I, G_s = g (9).
    Writes H (6) and pl = ½ P̄ ∇L3 = q_l3 P̄ ℑ (6); returns (e_H, Γ, Mᵀ P̄ M).
    The bounded policy (E_BOUNDED) has its own Hamiltonian: `_terms_bounded`."""
    if EF[E_BOUNDED] != 0.0:
        return _terms_bounded(EF, M, I, g, H, pl)
    rt = 1.0 / EF[E_R_TAU]
    rd = 1.0 / EF[E_R_D]
    me0 = M[0]; me1 = M[1]; me2 = M[2]; mf0 = M[3]; mf1 = M[4]; mf2 = M[5]
    # Gᵀ M_f
    ge0 = g[0] * mf0 + g[3] * mf1 + g[6] * mf2
    ge1 = g[1] * mf0 + g[4] * mf1 + g[7] * mf2
    ge2 = g[2] * mf0 + g[5] * mf1 + g[8] * mf2
    # P̄ M = [(rt − rd) M_e; rt G Gᵀ M_f],  H = −½ P̄ M
    ce = rt - rd
    H[0] = -0.5 * (ce * me0)
    H[1] = -0.5 * (ce * me1)
    H[2] = -0.5 * (ce * me2)
    H[3] = -0.5 * (rt * (g[0] * ge0 + g[1] * ge1 + g[2] * ge2))
    H[4] = -0.5 * (rt * (g[3] * ge0 + g[4] * ge1 + g[5] * ge2))
    H[5] = -0.5 * (rt * (g[6] * ge0 + g[7] * ge1 + g[8] * ge2))
    mpm = ce * (me0 * me0 + me1 * me1 + me2 * me2) + rt * (ge0 * ge0 + ge1 * ge1 + ge2 * ge2)
    iqi = EF[E_Q] * (I[0] * I[0] + I[1] * I[1] + I[2] * I[2] + I[3] * I[3] + I[4] * I[4]
                     + I[5] * I[5])
    e_h = iqi - 0.25 * mpm                                    # (34), closed form
    k = 2.0 * EF[E_Q_L3]
    dot = k * (I[0] * H[0] + I[1] * H[1] + I[2] * H[2] + I[3] * H[3] + I[4] * H[4]
               + I[5] * H[5])                                 # ∇L3ᵀ H
    gamma = 0.0 if dot < 0.0 else 1.0                         # (39)
    # ½ P̄ ∇L3 = q_l3 P̄ ℑ
    gi0 = g[0] * I[3] + g[3] * I[4] + g[6] * I[5]
    gi1 = g[1] * I[3] + g[4] * I[4] + g[7] * I[5]
    gi2 = g[2] * I[3] + g[5] * I[4] + g[8] * I[5]
    ql = EF[E_Q_L3]
    pl[0] = ql * ce * I[0]
    pl[1] = ql * ce * I[1]
    pl[2] = ql * ce * I[2]
    pl[3] = ql * rt * (g[0] * gi0 + g[1] * gi1 + g[2] * gi2)
    pl[4] = ql * rt * (g[3] * gi0 + g[4] * gi1 + g[5] * gi2)
    pl[5] = ql * rt * (g[6] * gi0 + g[7] * gi1 + g[8] * gi2)
    return e_h, gamma, mpm


@njit(cache=True)
def _rate_literal(EF, M, I, g, H, pl, c):
    """c(M) of dŴ3/dt = c zᵀ, (42) as printed, into c (6)."""
    e_h, gamma, mpm = _terms(EF, M, I, g, H, pl)
    lam = EF[E_LAM]
    for r in range(6):
        c[r] = -lam * e_h * H[r]                              # gradient (36)
    if EF[E_T2] != 0.0:                                       # T2 (40), printed sign
        ls = lam * EF[E_SIGMA]
        for r in range(6):
            c[r] += ls * M[r]
    if EF[E_T3] != 0.0:                                       # T3 (41) = λ(−¼ Mᵀ P̄ M) H
        k = -0.25 * lam * mpm
        for r in range(6):
            c[r] += k * H[r]
    if EF[E_T1] != 0.0 and gamma != 0.0:                      # T1 (38) = Γ λ ½ P̄ ∇L3
        for r in range(6):
            c[r] += lam * pl[r]


@njit(cache=True)
def _trace_pbar(EF, g):
    """tr P̄ of the PSD part: 3 |1/r_τ − 1/r_d| + ‖G_s‖²_F / r_τ (bounded policy: with its R_j,
    Σ_e |1/R_j − 1/r_d| + Σ_k ‖G_s[:, k]‖² / R_k, an upper bound as sech² ≤ 1)."""
    if EF[E_BOUNDED] != 0.0:
        rd = 1.0 / EF[E_R_D]
        t = 0.0
        for j in range(3):
            t += abs(1.0 / EF[E_RJ + j] - rd)
            t += (g[j] * g[j] + g[3 + j] * g[3 + j] + g[6 + j] * g[6 + j]) / EF[E_RJ + 3 + j]
        return t
    return (3.0 * abs(1.0 / EF[E_R_TAU] - 1.0 / EF[E_R_D])
            + (g[0] * g[0] + g[1] * g[1] + g[2] * g[2] + g[3] * g[3] + g[4] * g[4]
               + g[5] * g[5] + g[6] * g[6] + g[7] * g[7] + g[8] * g[8]) / EF[E_R_TAU])


@njit(cache=True)
def _rate_stable(EF, M, I, g, z2, H, pl, c):
    """Ṁ/‖z‖² = c(M) of the stable mode, without T2 when damped (integrated exactly by the
    caller), into c (6). Normalised: gradient and T3 ÷ (1 + ‖H‖²‖z‖²) (normalised LMS), T1 ÷
    (1 + ‖z‖² tr P̄) (docs/controller.md)."""
    e_h, gamma, mpm = _terms(EF, M, I, g, H, pl)
    lam = EF[E_LAM]
    normalise = EF[E_NORMALISE] != 0.0
    if normalise:
        h2 = H[0] * H[0] + H[1] * H[1] + H[2] * H[2] + H[3] * H[3] + H[4] * H[4] + H[5] * H[5]
        ng = 1.0 + h2 * z2
        n1 = 1.0 + z2 * _trace_pbar(EF, g)
    else:
        ng = n1 = 1.0
    k = -lam * e_h / ng
    if EF[E_T3] != 0.0:
        k += -0.25 * lam * mpm / ng
    for r in range(6):
        c[r] = k * H[r]
    if EF[E_T1] != 0.0 and gamma != 0.0:
        k1 = lam / n1
        for r in range(6):
            c[r] += k1 * pl[r]
    if EF[E_T2] != 0.0 and EF[E_DAMP_T2] == 0.0:
        ls = lam * EF[E_SIGMA] / (1.0 + z2) if normalise else lam * EF[E_SIGMA]
        for r in range(6):
            c[r] += ls * M[r]


@njit(cache=True)
def _weight_step(EF, dt_s, a):
    """The 6-vector a of Ŵ3 += a zᵀ for this tick into a; False when nothing moves."""
    M0 = EF[E_M:E_M + 6]
    I = EF[E_IPREV:E_IPREV + 6]
    g = EF[E_G:E_G + 9]
    H = EF[E_SH:E_SH + 6]
    pl = EF[E_SPL:E_SPL + 6]
    c = EF[E_SC:E_SC + 6]
    z2 = EF[E_Z_NORM2]
    if z2 <= 0.0:
        return False
    if EF[E_LITERAL] != 0.0:
        _rate_literal(EF, M0, I, g, H, pl, c)
        for r in range(6):
            a[r] = dt_s * c[r]
        return True
    # stable: sub-stepped M-ODE, Ṁ = ‖z‖² c(M); T2 damping exact per sub-step
    substeps = int(EF[E_SUBSTEPS])
    h = dt_s / substeps
    M = EF[E_SM:E_SM + 6]
    for r in range(6):
        M[r] = M0[r]
    if EF[E_T2] != 0.0 and EF[E_DAMP_T2] != 0.0:
        # T2 with the damping sign: Ṁ = −λσ ‖z‖² M (÷ (1 + ‖z‖²) when normalised), exact
        rate = EF[E_LAM] * EF[E_SIGMA] * z2 / ((1.0 + z2) if EF[E_NORMALISE] != 0.0 else 1.0)
        decay = math.exp(-rate * h)
    else:
        decay = 1.0
    for _ in range(substeps):
        _rate_stable(EF, M, I, g, z2, H, pl, c)
        for r in range(6):
            M[r] = M[r] * decay + z2 * h * c[r]
    for r in range(6):
        a[r] = (M[r] - M0[r]) / z2
    return True


@njit(cache=True)
def esn_advance(EF, EI, dt_s):
    """Integrate b (27) and Ŵ3 (42) over dt_s from the state of the last evaluate."""
    if EF[E_HAVE_EVAL] == 0.0 or dt_s <= 0.0:
        return
    n, W3, z, drive, data, indptr, indices = esn_views(EF, EI)
    # the weight step and the reservoir step both use z of the last evaluate (explicit
    # Euler): first the drive W1 ℑ + W2 b and the rank-one weight update, then b in place.
    csr_matvec(n, indptr, indices, data, z, drive)
    a = EF[E_SA:E_SA + 6]
    if _weight_step(EF, dt_s, a):
        m = 6 + n
        for r in range(6):
            ar = a[r]
            if ar != 0.0:
                for i in range(m):
                    W3[r, i] += z[i] * ar
    # reservoir (27): b ← (1 − kα) b + k (W1 ℑ + W2 b), k = dt/β
    k = dt_s / EF[E_BETA]
    keep = 1.0 - k * EF[E_ALPHA]
    for i in range(n):
        drive[i] = drive[i] * k
        z[6 + i] = z[6 + i] * keep + drive[i]
    if EF[E_LITERAL] == 0.0 and EF[E_PROJECT] != 0.0:
        w = EF[E_HDR:E_HDR + 6 * (6 + n)]
        nrm = math.sqrt(np.dot(w, w))
        if nrm > EF[E_W3_MAX] and math.isfinite(nrm):  # a non-finite norm is reported, not hidden
            s = EF[E_W3_MAX] / nrm
            for i in range(w.shape[0]):
                w[i] = w[i] * s
            EF[E_PROJECTIONS] += 1.0


@njit(cache=True)
def esn_evaluate(EF, EI, I, g):
    """z = [ℑ; b], M = Ŵ3 z, policies (32)(33), H, e_H (34), Γ (39). I: ℑ (6), g: G_s (9)."""
    n, W3, z, drive, data, indptr, indices = esn_views(EF, EI)
    for r in range(6):
        z[r] = I[r]
    M = EF[E_M:E_M + 6]
    np.dot(W3, z, M)                                          # M = Ŵ3 z (BLAS dgemv)
    for r in range(6):
        EF[E_IPREV + r] = I[r]
    for r in range(9):
        EF[E_G + r] = g[r]
    Ip = EF[E_IPREV:E_IPREV + 6]
    gp = EF[E_G:E_G + 9]
    e_h, gamma, _ = _terms(EF, M, Ip, gp, EF[E_H:E_H + 6], EF[E_SPL:E_SPL + 6])
    EF[E_EH] = e_h
    EF[E_GAMMA_OP] = gamma
    if EF[E_BOUNDED] != 0.0:                                  # τ̂*_j = −λ_j tanh(D_j/λ_j)
        _policy_bounded(EF, M, gp, EF[E_TAU:E_TAU + 6], EF[E_SSECH:E_SSECH + 6])
    else:
        rt = 0.5 / EF[E_R_TAU]                                # (32) τ̂* = −½ R_τ⁻¹ Cᵀ M
        EF[E_TAU] = -rt * M[0]; EF[E_TAU + 1] = -rt * M[1]; EF[E_TAU + 2] = -rt * M[2]
        EF[E_TAU + 3] = -rt * (gp[0] * M[3] + gp[3] * M[4] + gp[6] * M[5])
        EF[E_TAU + 4] = -rt * (gp[1] * M[3] + gp[4] * M[4] + gp[7] * M[5])
        EF[E_TAU + 5] = -rt * (gp[2] * M[3] + gp[5] * M[4] + gp[8] * M[5])
    rd = 0.5 / EF[E_R_D]                                      # (33) d̂ = ½ R_d⁻¹ Kᵀ M
    EF[E_DHAT] = rd * M[0]; EF[E_DHAT + 1] = rd * M[1]; EF[E_DHAT + 2] = rd * M[2]
    EF[E_Z_NORM2] = np.dot(z, z)                              # BLAS ddot
    w = EF[E_HDR:E_HDR + 6 * (6 + n)]
    EF[E_W3_NORM] = math.sqrt(np.dot(w, w))
    EF[E_HAVE_EVAL] = 1.0


@njit(cache=True)
def esn_set_bounds(EF, u1_max, u2_max, us3_max, k1, k3):
    """The bounded policy's λ_j for this tick: |f_id*_j| ≤ fid_max_m_s, and each u_s* channel ≤
    bound_frac × its command range (u1 = g tanφ/V, u2 = κγ, u_s3 = θ̈·theta_scale: the caller
    gives the ranges, from the command limits and V). k1, k3: the feedback gains of the drift."""
    EF[E_K1] = k1
    EF[E_K3] = k3
    f = EF[E_BOUND_FRAC]
    EF[E_LAMB] = EF[E_FID_MAX]; EF[E_LAMB + 1] = EF[E_FID_MAX]; EF[E_LAMB + 2] = EF[E_FID_MAX]
    EF[E_LAMB + 3] = f * u1_max
    EF[E_LAMB + 4] = f * u2_max
    EF[E_LAMB + 5] = f * us3_max
    # weighting = limits: R_j = r_τ/λ_j² (each channel's full bound costs the same, Bryson's rule)
    for j in range(6):
        lj = EF[E_LAMB + j]
        if EF[E_WLIMITS] != 0.0 and math.isfinite(lj) and lj > 0.0:
            EF[E_RJ + j] = EF[E_R_TAU] / (lj * lj)
        else:
            EF[E_RJ + j] = EF[E_R_TAU]


def _ESlot(idx: int, cast=float) -> FSlot:
    """A float (or int/bool with `cast`) property over slot `idx` of the ESN's EF block."""
    return FSlot(idx, "EF", cast)


class CriticESN:
    """The critic ESN of one UAV: a view over its EF/EI blocks (module docstring)."""

    alpha = _ESlot(E_ALPHA)
    beta = _ESlot(E_BETA)
    lam = _ESlot(E_LAM)
    sigma = _ESlot(E_SIGMA)
    q = _ESlot(E_Q)
    r_tau = _ESlot(E_R_TAU)
    r_d = _ESlot(E_R_D)
    q_l3 = _ESlot(E_Q_L3)
    w3_max = _ESlot(E_W3_MAX)
    w3_runaway = _ESlot(E_W3_RUNAWAY)
    t1 = _ESlot(E_T1, bool)
    t2 = _ESlot(E_T2, bool)
    t3 = _ESlot(E_T3, bool)
    substeps = _ESlot(E_SUBSTEPS, int)
    e_h = _ESlot(E_EH)
    gamma_op = _ESlot(E_GAMMA_OP)
    w3_norm = _ESlot(E_W3_NORM)
    z_norm2 = _ESlot(E_Z_NORM2)
    projections = _ESlot(E_PROJECTIONS, int)
    _have_eval = _ESlot(E_HAVE_EVAL, bool)
    bound_frac = _ESlot(E_BOUND_FRAC)
    fid_max = _ESlot(E_FID_MAX)

    def __init__(self, esn_section, *, use_scipy: bool = True,
                 stable_options: StableOptions | None = None):
        """`use_scipy` is accepted for compatibility and ignored: the one matvec is the compiled
        CSR loop (`csr_matvec`, scipy's loop order)."""
        s = esn_section
        self.n = n = int(s.reservoir)
        data, indices, indptr, self.w2_scale = _build_reservoir(
            n, float(s.density), float(s.spectral_radius), float(s.input_scale), int(s.seed))
        sizes = esn_sizes(n, float(s.density))
        self.nnz = nnz = sizes.nnz
        self.EF = np.zeros(sizes.ef_len)
        self.EI = np.zeros(sizes.ei_len, dtype=np.int32)
        self.EI[0] = n
        self.EI[1] = nnz
        _, self.W3, self.z, self.drive, self.data, self.indptr, self.indices = esn_views(
            self.EF, self.EI)
        self.data[:] = data
        self.indptr[:] = indptr
        self.indices[:] = indices
        self.z_i = self.z[:6]
        self.b = self.z[6:]
        self._w3_flat = self.W3.reshape(-1)
        self.M = self.EF[E_M:E_M + 6]
        self.tau = self.EF[E_TAU:E_TAU + 6]            # τ̂* = [f_id*; u_s*]
        self.d_hat = self.EF[E_DHAT:E_DHAT + 3]
        self.H = self.EF[E_H:E_H + 6]
        self.alpha = float(s.alpha)
        self.beta = float(s.beta)
        self.lam = float(s.lambda_)
        self.sigma = float(s.sigma)
        self.q = float(s.q)
        self.r_tau = float(s.r_tau)
        self.r_d = float(s.r_d)
        self.q_l3 = float(s.q_l3)
        self.mode = str(s.mode)
        self.t1 = bool(s.t1)
        self.t2 = bool(s.t2)
        self.t3 = bool(s.t3)
        self.substeps = int(s.substeps)
        self.w3_max = float(s.w3_max)
        self.opts = stable_options or StableOptions(
            damp_t2=bool(s.stable_damp_t2), normalise=bool(s.stable_normalise),
            project=bool(s.stable_project))
        self.w3_runaway = float(s.w3_runaway)
        self.policy = str(s.policy)
        self.bound_frac = float(s.bound_frac)
        self.fid_max = float(s.fid_max_m_s)
        self.lamb = self.EF[E_LAMB:E_LAMB + 6]          # the bounded policy's λ_j in use
        # until a caller gives the command ranges (set_bounds, every tick in FormationController)
        # the u_s* channels are unbounded (quadratic); f_id* is bounded from the start
        self.lamb[:3] = self.fid_max
        self.lamb[3:] = math.inf
        self.weighting = str(s.weighting)
        self.EF[E_DRIFT] = 1.0 if str(s.drift) == "backstepping" else 0.0
        self.rj = self.EF[E_RJ:E_RJ + 6]                # its input weights R_j in use
        self.rj[:] = self.r_tau                         # (as esn_set_bounds sets them)
        if self.weighting == "limits":
            self.rj[:3] = self.r_tau / (self.fid_max * self.fid_max)
        self.use_scipy = bool(use_scipy)
        self.reset()

    @property
    def mode(self) -> str:
        return "literal" if self.EF[E_LITERAL] != 0.0 else "stable"

    @mode.setter
    def mode(self, value: str) -> None:
        self.EF[E_LITERAL] = 1.0 if value == "literal" else 0.0

    @property
    def policy(self) -> str:
        return "bounded" if self.EF[E_BOUNDED] != 0.0 else "quadratic"

    @policy.setter
    def policy(self, value: str) -> None:
        if value not in ("quadratic", "bounded"):
            raise ValueError(f"esn.policy {value!r}: expected quadratic or bounded")
        self.EF[E_BOUNDED] = 1.0 if value == "bounded" else 0.0

    @property
    def weighting(self) -> str:
        return "limits" if self.EF[E_WLIMITS] != 0.0 else "uniform"

    @weighting.setter
    def weighting(self, value: str) -> None:
        if value not in ("uniform", "limits"):
            raise ValueError(f"esn.weighting {value!r}: expected uniform or limits")
        self.EF[E_WLIMITS] = 1.0 if value == "limits" else 0.0

    def set_bounds(self, u1_max: float, u2_max: float, us3_max: float, k1: float = 0.0,
                   k3: float = 0.0) -> None:
        """λ_j of the bounded policy from the command ranges, the drift's gains (the compiled
        `esn_set_bounds`)."""
        esn_set_bounds(self.EF, float(u1_max), float(u2_max), float(us3_max), float(k1),
                       float(k3))

    @property
    def opts(self) -> StableOptions:
        EF = self.EF
        return StableOptions(damp_t2=EF[E_DAMP_T2] != 0.0, normalise=EF[E_NORMALISE] != 0.0,
                             project=EF[E_PROJECT] != 0.0)

    @opts.setter
    def opts(self, o: StableOptions) -> None:
        self.EF[E_DAMP_T2] = float(bool(o.damp_t2))
        self.EF[E_NORMALISE] = float(bool(o.normalise))
        self.EF[E_PROJECT] = float(bool(o.project))

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self.z.fill(0.0)
        self.W3.fill(0.0)
        self.M.fill(0.0)
        self.tau.fill(0.0)
        self.d_hat.fill(0.0)
        self.H.fill(0.0)
        self.EF[E_G:E_G + 9] = 0.0         # G_s of the last evaluate (row-major)
        self._have_eval = False
        self.e_h = 0.0
        self.gamma_op = 0.0
        self.w3_norm = 0.0
        self.z_norm2 = 0.0
        self.projections = 0

    def storage_bytes(self) -> int:
        """Bytes held by the network's blocks (the sparse reservoir, Ŵ3, z, the drive, the
        parameters and states): 12 bytes per non-zero (float64 value, int32 column)."""
        return int(self.EF.nbytes + self.EI.nbytes)

    def matvec_into(self, x: np.ndarray, y: np.ndarray) -> None:
        """y = [W1 W2] x, no allocation (the compiled CSR loop of the tick)."""
        csr_matvec(self.n, self.indptr, self.indices, self.data, x, y)

    # ------------------------------------------------------------------ maths (tools, tests)
    def _terms(self, M, I, g):
        """(H, e_h, gamma, mpm, pl) for critic output M, ℑ = I, G_s = g (9 floats):
        mpm = Mᵀ P̄ M and pl = ½ P̄ ∇L3 (the compiled `_terms`)."""
        H = np.zeros(6); pl = np.zeros(6)
        e_h, gamma, mpm = _terms(self.EF, np.asarray(M, dtype=np.float64),
                                 np.asarray(I, dtype=np.float64),
                                 np.asarray(g, dtype=np.float64), H, pl)
        return tuple(H.tolist()), e_h, gamma, mpm, tuple(pl.tolist())

    def _rate_literal(self, M, I, g):
        """c(M) of dŴ3/dt = c zᵀ, (42) as printed (the compiled `_rate_literal`)."""
        H = np.zeros(6); pl = np.zeros(6); c = np.zeros(6)
        _rate_literal(self.EF, np.asarray(M, dtype=np.float64), np.asarray(I, dtype=np.float64),
                      np.asarray(g, dtype=np.float64), H, pl, c)
        return c.tolist()

    def _rate_stable(self, M, I, g, z2):
        """Ṁ/‖z‖² = c(M) of the stable mode, without a damped T2 (the compiled `_rate_stable`)."""
        H = np.zeros(6); pl = np.zeros(6); c = np.zeros(6)
        _rate_stable(self.EF, np.asarray(M, dtype=np.float64), np.asarray(I, dtype=np.float64),
                     np.asarray(g, dtype=np.float64), float(z2), H, pl, c)
        return c.tolist()

    # ------------------------------------------------------------------ tick
    def advance(self, dt_s: float) -> None:
        """Integrate b (27) and Ŵ3 (42) over dt_s from the state of the last evaluate()."""
        esn_advance(self.EF, self.EI, float(dt_s))

    def evaluate(self, I, g) -> None:
        """z = [ℑ; b], M = Ŵ3 z, policies (32)(33), H, e_H (34), Γ (39). g: G_s row-major (9)."""
        esn_evaluate(self.EF, self.EI, np.asarray(I, dtype=np.float64),
                     np.asarray(g, dtype=np.float64))


guard_cache(__file__, esn_views, csr_matvec, _log_cosh, _policy_bounded, _terms_bounded, _terms,
            esn_set_bounds, _rate_literal, _trace_pbar, _rate_stable,
            _weight_step, esn_advance, esn_evaluate)
