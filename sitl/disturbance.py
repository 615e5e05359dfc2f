"""The paper's disturbance (64): a deterministic gust plus seeded Gaussian noise, per vehicle.

    w_x = A_x sin(ω_x t) + ξ_x,   w_y = A_y cos(ω_y t) + ξ_y,   w_z = A_z cos(ω_z t) + ξ_z

with A = (5, 3, 3) m/s and ω = (0.1, 0.1, 0.5) rad/s in the paper (the `[disturbance]` section
holds them, the sin/cos choice per axis, a `scale` on the deterministic part and the noise
standard deviation, which the paper does not give). Frame: the paper's (x north, y east, z up),
m/s. The deterministic part is the same for every vehicle (one wind field over a few hundred
metres); the noise ξ is independent per vehicle and per axis.

Backend-neutral: the kinematic and the JSBSim backends both call `eval_into(time_usec, out)`.
Deterministic per (noise_seed, sample): the noise is held over a sample period (`sample_us`,
one 2 ms tick by default) and sample k is a pure function of (noise_seed, k), whatever the order
or the rate of the calls (a 1 kHz physics loop and a 500 Hz loop see the same noise). Samples are
drawn in blocks of `block_samples` into a buffer allocated once, from a generator seeded by
(noise_seed, block index), so a call allocates nothing except, once per block, the generator.
The per-call arithmetic is one compiled kernel, `wind_into`: a few µs less per tick than the
numpy calls it replaced, the same operations in the same order (libm's sin, which numpy's
float64 sin is on this project's machines: docs/decisions.md).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from firmware_py.base.constants import TICK_US

_PHASES = ("sin", "cos")


def _get(section, key):
    """Read a field from a scenario Section (attribute view) or a plain dict."""
    if isinstance(section, dict):
        return section[key]
    return getattr(section, key)


class Disturbance:
    """Wind of (64) for `n_vehicles` vehicles: `eval_into(time_usec, out[N, 3])`."""

    def __init__(self, disturbance_section, n_vehicles: int, *, sample_us: int = TICK_US,
                 block_samples: int = 1024) -> None:
        if n_vehicles < 1:
            raise ValueError("n_vehicles must be >= 1")
        if sample_us < 1 or block_samples < 1:
            raise ValueError("sample_us and block_samples must be >= 1")
        self.n_vehicles = int(n_vehicles)
        self.model = _get(disturbance_section, "model")
        self.enabled = self.model != "none"
        scale = float(_get(disturbance_section, "scale"))
        self.amplitude_m_s = np.asarray(_get(disturbance_section, "amplitude_m_s"), float) * scale
        self.omega_rad_s = np.asarray(_get(disturbance_section, "omega_rad_s"), float)
        phase = list(_get(disturbance_section, "phase"))
        if len(phase) != 3 or any(p not in _PHASES for p in phase):
            raise ValueError(f"phase must be 3 of {_PHASES}, got {phase!r}")
        # cos(x) = sin(x + π/2): one formula for both readings.
        self.phase_rad = np.array([0.0 if p == "sin" else math.pi / 2 for p in phase])
        self.noise_std_m_s = np.asarray(_get(disturbance_section, "noise_std_m_s"), float)
        self.noise_seed = int(_get(disturbance_section, "noise_seed"))
        self.sample_us = int(sample_us)
        self.block_samples = int(block_samples)
        # Preallocated: one block of unit normal samples and the deterministic part.
        self._block = np.empty((self.block_samples, self.n_vehicles, 3))
        self._block_index = -1
        # Load the compiled kernel here, once, before the flight, not in its first step: from
        # numba's cache that takes 1-1.6 s of CPU in a fresh process (its typing registry), and a
        # lockstep simulator stalled that long on its first tick made every firmware report
        # "failsafe: no state for 200 ms" at t = 0 of every flight. Same argument types as
        # eval_into's call; the result is thrown away.
        if self.enabled:
            scratch = np.zeros((self.n_vehicles, 3))
            wind_into(scratch, np.zeros((self.n_vehicles, 3)), self.noise_std_m_s,
                      self.omega_rad_s, self.phase_rad, self.amplitude_m_s, 0.0)

    def reset(self) -> None:
        self._block_index = -1

    def _load_block(self, b: int) -> None:
        # A generator per block, seeded by (seed, block): sample k depends only on (seed, k).
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.noise_seed, b])))
        rng.standard_normal(out=self._block)
        self._block_index = b

    def deterministic_into(self, time_usec: int, out3: np.ndarray) -> np.ndarray:
        """The noise-free part of (64) at `time_usec` into out3[3]."""
        for c in range(3):
            out3[c] = gust(self.omega_rad_s, self.phase_rad, self.amplitude_m_s,
                           time_usec * 1e-6, c)
        return out3

    def eval_into(self, time_usec: int, out: np.ndarray) -> np.ndarray:
        """Fill out[N, 3] with the wind (m/s, paper frame) at `time_usec`."""
        if not self.enabled:
            out[...] = 0.0
            return out
        if time_usec < 0:
            raise ValueError(f"time_usec must be >= 0, got {time_usec}")
        k = int(time_usec) // self.sample_us
        b, j = divmod(k, self.block_samples)
        if b != self._block_index:
            self._load_block(b)
        wind_into(out, self._block[j], self.noise_std_m_s, self.omega_rad_s, self.phase_rad,
                  self.amplitude_m_s, time_usec * 1e-6)
        return out


@njit(cache=True)
def wind_into(out, noise, noise_std, omega, phase, amplitude, t_s):
    """(64) into out[N, 3]: amplitude·sin(ω t + phase) + noise·σ per vehicle and axis, with
    noise[N, 3] this sample's unit normals (cos is sin with the phase π/2)."""
    for c in range(3):
        det = gust(omega, phase, amplitude, t_s, c)
        for i in range(out.shape[0]):
            out[i, c] = noise[i, c] * noise_std[c] + det


@njit(cache=True)
def gust(omega, phase, amplitude, t_s, c):
    """The deterministic part of (64) on axis c at t_s: amplitude·sin(ω t + phase)."""
    return math.sin(omega[c] * t_s + phase[c]) * amplitude[c]
