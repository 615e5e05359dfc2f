"""Leader paths p0(θ) with analytic first and second derivatives.

Three families (parameters declared in `firmware_py.scenario.PATH_PARAMS`):

* ``paper_a_descent`` (Scenario A): x0 = 0, y0 = y_rate·θ, z0 = z0_m − descent·s(θ).
  The paper descends until t = 5 s and then flies level: a kink in z0 at θ_kink, where p0'' would
  be a Dirac and ḟ_id unbounded. The kink is smoothed by replacing θ in the descent by a C2
  "soft clamp" s(θ): s'(θ) = 1 − S(τ), τ = (θ − θ_kink + b) / (2b), where S is the quintic
  smoothstep 6τ⁵ − 15τ⁴ + 10τ³ (S, S' continuous, S'(0) = S'(1) = 0) and b = kink_blend_rad.
  So s = θ before θ_kink − b, s = θ_kink after θ_kink + b (the blend is symmetric, so the level
  altitude is exactly z0_m − descent·θ_kink, as in the paper), and s, s', s'' are continuous: the
  path is C2, its curvature continuous. Inside the blend s(θ) = θ_kink − b + 2b·(τ − I(τ)),
  I(τ) = τ⁶ − 3τ⁵ + 2.5τ⁴ = ∫₀^τ S.
* ``paper_b_lissajous`` (Scenario B): x0 = ax cos θ, y0 = ay sin 2θ, z0 = z_m.
* ``line``: origin + speed·θ·d̂ (d̂ = (dx, dy, dz) normalised).

`position(theta)` allocates (for tools); `eval_into(theta, p, dp, ddp)` fills three float64[3]
buffers in place and allocates nothing (scalar maths only).

Compiled core: the one source of every family's maths is `path_eval(kind, pp, theta)`, which
the controller's compiled step calls directly; a family is an integer `kind` (PATH_*) and a
parameter vector `pp` (float64[PATH_NP], layout per family below). The classes are the readable
layer over it. The kernels are deferred (blocks.deferred_kernel): plain Python, the same source,
until the compiled step's module is imported, then numba (nopython, cached) — so a process that
only loads a scenario imports no numba.
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from .blocks import deferred_kernel

# Family codes and parameter layouts (pp) of the compiled evaluation.
PATH_PAPER_A = 0   # pp = [y_rate, z0, descent, theta_kink, blend]
PATH_PAPER_B = 1   # pp = [ax, ay, z]
PATH_LINE = 2      # pp = [o_x, o_y, o_z, v_x, v_y, v_z]
PATH_NP = 6


@deferred_kernel
def smoothstep5(t):
    """Quintic smoothstep S, its integral I = ∫₀ᵗ S and its derivative S' on t ∈ [0, 1]."""
    t2 = t * t
    t3 = t2 * t
    s = t3 * (10.0 + t * (-15.0 + 6.0 * t))
    integ = t2 * t2 * (2.5 + t * (-3.0 + t))
    ds = 30.0 * t2 * (1.0 - t) * (1.0 - t)
    return s, integ, ds


@deferred_kernel
def soft_clamp(theta_kink, b, theta):
    """s(θ), s'(θ), s''(θ) of path A's C2 kink blend (module docstring)."""
    lo = theta_kink - b
    if theta <= lo:
        return theta, 1.0, 0.0
    if theta >= theta_kink + b:
        return theta_kink, 0.0, 0.0
    tau = (theta - lo) / (2.0 * b)
    s, integ, ds = smoothstep5(tau)
    return lo + 2.0 * b * (tau - integ), 1.0 - s, -ds / (2.0 * b)


@deferred_kernel
def path_eval(kind, pp, theta):
    """p0(θ), p0'(θ), p0''(θ) as 9 floats for family `kind` with parameters `pp`."""
    if kind == PATH_PAPER_A:
        s, ds, dds = soft_clamp(pp[3], pp[4], theta)
        d = pp[2]
        return (0.0, pp[0] * theta, pp[1] - d * s,
                0.0, pp[0], -d * ds,
                0.0, 0.0, -d * dds)
    if kind == PATH_PAPER_B:
        c = math.cos(theta)
        s = math.sin(theta)
        c2 = math.cos(2.0 * theta)
        s2 = math.sin(2.0 * theta)
        ax = pp[0]
        ay = pp[1]
        return (ax * c, ay * s2, pp[2],
                -ax * s, 2.0 * ay * c2, 0.0,
                -ax * c, -4.0 * ay * s2, 0.0)
    # PATH_LINE
    return (pp[0] + pp[3] * theta, pp[1] + pp[4] * theta, pp[2] + pp[5] * theta,
            pp[3], pp[4], pp[5], 0.0, 0.0, 0.0)


@deferred_kernel
def path_tangents_into(kind, pp, theta, p_out, dp_out):
    """p_out[T, 3], dp_out[T, 3] = p0(θ[T]), p0'(θ[T]); NaN where θ is not finite."""
    for k in range(theta.shape[0]):
        th = theta[k]
        if not math.isfinite(th):
            for j in range(3):
                p_out[k, j] = dp_out[k, j] = math.nan
            continue
        x0, x1, x2, d0, d1, d2, _a0, _a1, _a2 = path_eval(kind, pp, th)
        p_out[k, 0] = x0
        p_out[k, 1] = x1
        p_out[k, 2] = x2
        dp_out[k, 0] = d0
        dp_out[k, 1] = d1
        dp_out[k, 2] = d2


class LeaderPath:
    """Base class: subclasses set `kind` and `pp` (the compiled evaluation's inputs)."""

    name = "base"
    kind = -1

    def __init__(self) -> None:
        self.pp = np.zeros(PATH_NP)

    def _eval(self, theta: float) -> tuple[float, ...]:
        return path_eval(self.kind, self.pp, float(theta))

    def eval_into(self, theta: float, p: np.ndarray, dp: np.ndarray, ddp: np.ndarray) -> None:
        v = self._eval(float(theta))
        p[0] = v[0]; p[1] = v[1]; p[2] = v[2]
        dp[0] = v[3]; dp[1] = v[4]; dp[2] = v[5]
        ddp[0] = v[6]; ddp[1] = v[7]; ddp[2] = v[8]

    def positions(self, theta: np.ndarray) -> np.ndarray:
        """p0(θ) [..., 3] of θ of any shape (NaN where θ is not finite; allocates, for tools)."""
        theta = np.asarray(theta, dtype=np.float64)
        return self.tangents(theta.reshape(-1))[0].reshape(*theta.shape, 3)

    def tangents(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p0(θ), p0'(θ)) [T, 3] each of θ[T] (NaN where θ is not finite; for tools)."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        p, dp = np.empty((theta.shape[0], 3)), np.empty((theta.shape[0], 3))
        path_tangents_into(self.kind, self.pp, theta, p, dp)
        return p, dp

    def position(self, theta: float) -> np.ndarray:
        v = self._eval(float(theta))
        return np.array(v[0:3], dtype=np.float64)

    def derivatives(self, theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p, p', p'') as new arrays (for tools and tests)."""
        v = self._eval(float(theta))
        return (np.array(v[0:3]), np.array(v[3:6]), np.array(v[6:9]))


class PaperADescent(LeaderPath):
    name = "paper_a_descent"
    kind = PATH_PAPER_A

    def __init__(self, y_rate_m_per_rad: float, z0_m: float, descent_m_per_rad: float,
                 theta_kink_rad: float, kink_blend_rad: float):
        super().__init__()
        self.y_rate = float(y_rate_m_per_rad)
        self.z0 = float(z0_m)
        self.descent = float(descent_m_per_rad)
        self.theta_kink = float(theta_kink_rad)
        self.blend = float(kink_blend_rad)
        self.pp[:5] = (self.y_rate, self.z0, self.descent, self.theta_kink, self.blend)

    def soft_clamp(self, theta: float) -> tuple[float, float, float]:
        """s(θ), s'(θ), s''(θ) of the C2 blend (see the module docstring)."""
        return soft_clamp(self.theta_kink, self.blend, float(theta))


class PaperBLissajous(LeaderPath):
    name = "paper_b_lissajous"
    kind = PATH_PAPER_B

    def __init__(self, ax_m: float, ay_m: float, z_m: float):
        super().__init__()
        self.ax = float(ax_m)
        self.ay = float(ay_m)
        self.z = float(z_m)
        self.pp[:3] = (self.ax, self.ay, self.z)


class Line(LeaderPath):
    name = "line"
    kind = PATH_LINE

    def __init__(self, x0_m: float, y0_m: float, z0_m: float, dx: float, dy: float, dz: float,
                 speed_m_per_rad: float):
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        if not norm > 0.0 or not math.isfinite(norm):
            raise ValueError("line path: direction (dx, dy, dz) must be a non-zero finite vector")
        k = float(speed_m_per_rad) / norm
        super().__init__()
        self.o = (float(x0_m), float(y0_m), float(z0_m))
        self.v = (dx * k, dy * k, dz * k)
        self.pp[:6] = (*self.o, *self.v)


_FAMILIES = {cls.name: cls for cls in (PaperADescent, PaperBLissajous, Line)}


def make_path(name: str, params: Mapping[str, float]) -> LeaderPath:
    """Build a leader path from its family name and (checked) parameters."""
    try:
        cls = _FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown leader path {name!r}; "
                         f"expected one of {', '.join(_FAMILIES)}") from None
    return cls(**{k: float(v) for k, v in params.items()})
