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

The step is one compiled kernel (`kinematic_step`, numba, cached; issue 11: it was 22 % of
`formation reproduce paper-b` as numpy calls on [N] arrays). It does the same operations in the
same order per vehicle as the numpy version did, with the same libm functions, so a flight is
the same bit for bit (hil_tests/unit/sitl/test_kinematic_model.py checks it against a scalar
rendering of the equations above).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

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
        # the commands held since the last step (the last good one of each vehicle)
        self._phi = np.zeros(self.n)
        self._gamma_c = np.zeros(self.n)
        # The compiled step loaded now, once, not in the flight's first tick (disturbance.py's
        # constructor says why), on scratch copies of the same types: the fleet is not moved.
        n = self.n
        kinematic_step(self._initial.copy(), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                       np.zeros((n, 3)), 1e-3, self.kappa_1_s)
        self.reset()

    def reset(self) -> None:
        self.state[...] = self._initial
        self._phi[...] = 0.0
        self._gamma_c[...] = self._initial[:, 4]
        self.time_usec = 0
        self.rejected_commands = 0

    def step(self, dt_us: int, phi_c: np.ndarray, gamma_c: np.ndarray, wind: np.ndarray) -> None:
        """Advance every vehicle by dt_us with φ_c[N], γ_c[N] (rad) and wind[N, 3] (m/s) held."""
        if dt_us <= 0:
            raise ValueError(f"dt_us must be > 0, got {dt_us}")
        self.rejected_commands += kinematic_step(self.state, self._phi, self._gamma_c, phi_c,
                                                 gamma_c, wind, dt_us * 1e-6, self.kappa_1_s)
        self.time_usec += int(dt_us)


@njit(cache=True)
def kinematic_step(state, phi_held, gamma_c_held, phi_c, gamma_c, wind, h, kappa):
    """Model (1) over h seconds for every vehicle, in place on state[N, 6] (module docstring):
    the finite commands φ_c[i] (clipped to ±PHI_ABS_MAX_RAD) and γ_c[i] replace the held ones,
    a non-finite pair keeps vehicle i's held pair. Returns how many vehicles' commands were
    rejected. The order of every operation is the numpy version's (bit-for-bit the same flight)."""
    n = state.shape[0]
    bad = 0
    for i in range(n):
        if math.isfinite(phi_c[i]) and math.isfinite(gamma_c[i]):
            phi_held[i] = max(min(phi_c[i], PHI_ABS_MAX_RAD), -PHI_ABS_MAX_RAD)
            gamma_c_held[i] = gamma_c[i]
        else:
            bad += 1
    decay_mid = math.exp(-kappa * (0.5 * h))
    decay_end = math.exp(-kappa * h)
    for i in range(n):
        v = state[i, 5]
        psi = state[i, 3]
        rate = math.tan(phi_held[i]) * G_M_S2 / v        # ψ̇ = g tanφ / V
        gc = gamma_c_held[i]
        dg = state[i, 4] - gc                           # γ − γ_c
        # Simpson on the exact ψ(s), γ(s) at s = 0, h/2, h: Δp = h/6 (v0 + 4 v_mid + v1) + w h
        ax = 0.0
        ay = 0.0
        az = 0.0
        for s, decay, weight in ((0.0, 1.0, 1.0), (0.5 * h, decay_mid, 4.0),
                                 (h, decay_end, 1.0)):
            psi_s = rate * s + psi
            gam_s = dg * decay + gc                     # γ(s) = γ_c + (γ − γ_c) e^{−κ s}
            vcg = math.cos(gam_s) * v                   # V cos γ
            ax += math.cos(psi_s) * vcg * weight
            ay += math.sin(psi_s) * vcg * weight
            az += math.sin(gam_s) * v * weight
        sixth = h / 6.0
        state[i, 0] += ax * sixth + wind[i, 0] * h
        state[i, 1] += ay * sixth + wind[i, 1] * h
        state[i, 2] += az * sixth + wind[i, 2] * h
        # exact attitude updates
        state[i, 3] = psi + rate * h
        state[i, 4] = gc + dg * decay_end
    return bad
