"""The paper's kinematic vehicle model (1) for N UAVs, stepped at the firmware's tick.

    ẋ = V cosψ cosγ + w_x,   ẏ = V sinψ cosγ + w_y,   ż = V sinγ + w_z
    ψ̇ = g tanφ_c / V,        γ̇ = κ (γ_c − γ),         V̇ = 0 (airspeed held)

State float64[N, 6] = [x_m, y_m, z_m, psi_rad, gamma_rad, airspeed_m_s], paper frame (x north,
y east, z up; ψ from north, clockwise positive). The path-parameter states θ_i, ϕ_i of (1) are
the controller's own (virtual) states and live in the firmware, not here.

Integration over one step h, with the commands and the wind held (zero-order hold, as a sampled
autopilot and a simulator frame hold them):
- ψ and γ exactly: ψ(t+s) = ψ + (g tanφ_c / V) s, γ(t+s) = γ_c + (γ − γ_c) e^{−κ s};
- position by Simpson's rule on the exact ψ(s), γ(s) at s = 0, h/2, h. Because ṗ does not depend on
  p, this is what classical RK4 gives for this triangular system (error O(h⁵) per step: at
  h = 2 ms and ψ̇ ≤ 0.4 rad/s, below 1e-12 m).
Commands that are not finite are rejected (counted in `rejected_commands`) and the previous
command is held; |φ_c| is clipped below π/2 so tan φ_c stays finite.
"""
from __future__ import annotations

import math

import numpy as np

G_M_S2 = 9.80665
PHI_ABS_MAX_RAD = 1.5  # ≈ 86°: keeps tan φ finite; the controller's own limit is much lower


class KinematicFleet:
    """N vehicles of model (1); `step(dt_us, phi_c, gamma_c, wind)` advances them in place."""

    def __init__(self, scenario) -> None:
        vehicles = scenario.vehicles
        self.n = len(vehicles)
        self.sysids = tuple(v.sysid for v in vehicles)
        self.kappa_1_s = float(scenario.controller.kappa_1_s)
        self.state = np.zeros((self.n, 6))
        self._initial = np.zeros((self.n, 6))
        for i, v in enumerate(vehicles):
            self._initial[i, 0:3] = v.position_m
            self._initial[i, 3] = v.psi_rad
            self._initial[i, 4] = v.gamma_rad
            self._initial[i, 5] = v.airspeed_m_s
        self.time_usec = 0
        self.rejected_commands = 0
        # Preallocated work buffers.
        self._phi = np.zeros(self.n)
        self._gamma_c = np.zeros(self.n)
        self._rate = np.zeros(self.n)
        self._dg = np.zeros(self.n)
        self._psi_s = np.zeros(self.n)
        self._gam_s = np.zeros(self.n)
        self._vel = np.zeros((self.n, 3))
        self._acc = np.zeros((self.n, 3))
        self._tmp = np.zeros(self.n)
        self._finite = np.zeros(self.n, dtype=bool)
        self._finite2 = np.zeros(self.n, dtype=bool)
        self.reset()

    def reset(self) -> None:
        self.state[...] = self._initial
        self._phi[...] = 0.0
        self._gamma_c[...] = self._initial[:, 4]
        self.time_usec = 0
        self.rejected_commands = 0

    def _velocity_at(self, s: float, weight: float) -> None:
        """Add weight × air-relative velocity at s seconds into the step to self._acc."""
        np.multiply(self._rate, s, out=self._psi_s)
        self._psi_s += self.state[:, 3]
        # γ(s) = γ_c + (γ − γ_c) e^{−κ s}
        np.multiply(self._dg, math.exp(-self.kappa_1_s * s), out=self._gam_s)
        self._gam_s += self._gamma_c
        v = self.state[:, 5]
        np.cos(self._gam_s, out=self._tmp)  # cos γ
        self._tmp *= v                      # V cos γ
        np.cos(self._psi_s, out=self._vel[:, 0])
        self._vel[:, 0] *= self._tmp
        np.sin(self._psi_s, out=self._vel[:, 1])
        self._vel[:, 1] *= self._tmp
        np.sin(self._gam_s, out=self._vel[:, 2])
        self._vel[:, 2] *= v
        self._vel *= weight
        self._acc += self._vel

    def step(self, dt_us: int, phi_c: np.ndarray, gamma_c: np.ndarray, wind: np.ndarray) -> None:
        """Advance every vehicle by dt_us with φ_c[N], γ_c[N] (rad) and wind[N, 3] (m/s) held."""
        if dt_us <= 0:
            raise ValueError(f"dt_us must be > 0, got {dt_us}")
        np.isfinite(phi_c, out=self._finite)
        np.isfinite(gamma_c, out=self._finite2)
        self._finite &= self._finite2
        if self._finite.all():
            np.minimum(phi_c, PHI_ABS_MAX_RAD, out=self._phi)
            np.maximum(self._phi, -PHI_ABS_MAX_RAD, out=self._phi)
            self._gamma_c[...] = gamma_c
        else:
            for i in range(self.n):  # rare path: keep the last good command of that vehicle
                if self._finite[i]:
                    self._phi[i] = min(max(phi_c[i], -PHI_ABS_MAX_RAD), PHI_ABS_MAX_RAD)
                    self._gamma_c[i] = gamma_c[i]
                else:
                    self.rejected_commands += 1
        h = dt_us * 1e-6
        v = self.state[:, 5]
        np.tan(self._phi, out=self._rate)
        self._rate *= G_M_S2
        self._rate /= v                                   # ψ̇ = g tanφ / V
        np.subtract(self.state[:, 4], self._gamma_c, out=self._dg)  # γ − γ_c
        # Simpson: Δp = h/6 (v0 + 4 v_mid + v1) + w h
        self._acc[...] = 0.0
        self._velocity_at(0.0, 1.0)
        self._velocity_at(0.5 * h, 4.0)
        self._velocity_at(h, 1.0)
        self._acc *= h / 6.0
        np.multiply(wind, h, out=self._vel)
        self._acc += self._vel
        # Column by column: an in-place ufunc on the strided (N, 3) view would allocate
        # numpy's iteration buffer (~48 kB) every tick; 1-D strided columns do not.
        for k in range(3):
            col = self.state[:, k]
            np.add(col, self._acc[:, k], out=col)
        # Exact attitude updates.
        np.multiply(self._rate, h, out=self._tmp)
        self.state[:, 3] += self._tmp
        np.multiply(self._dg, math.exp(-self.kappa_1_s * h), out=self._tmp)
        np.add(self._gamma_c, self._tmp, out=self.state[:, 4])
        self.time_usec += int(dt_us)
