"""Disturbance-observer backstepping [34], reconstructed (the paper gives no equations).

A standard first-order observer on the error dynamics ė = f + d − Δṗ (equations.md §6):

    d̂ = ζ + ℓ e,   ζ̇ = −ℓ (f + d̂ − Δṗ)   ⇒   d̂̇ = ℓ (ė − f − d̂ + Δṗ) = ℓ (d − d̂),

so d̂ follows d through a first-order lag of bandwidth ℓ = dob.gain_1_s, without differentiating
e. The controller cancels it in the virtual control, f_id = f_id^a − d̂. ζ is initialised so that
d̂ = 0 on the first tick; ζ is integrated with explicit Euler at the tick (ℓ·dt ≪ 1).
"""
from __future__ import annotations

import numpy as np


class DisturbanceObserver:
    def __init__(self, dob_section):
        self.gain = float(dob_section.gain_1_s)
        self.zeta = np.zeros(3)
        self.d_hat = np.zeros(3)
        self._rate = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        self.zeta.fill(0.0)
        self.d_hat.fill(0.0)
        self._rate.fill(0.0)
        self._started = False

    def advance(self, dt_s: float) -> None:
        if not self._started or dt_s <= 0.0:
            return
        for k in range(3):
            self.zeta[k] += dt_s * self._rate[k]

    def evaluate(self, e, f, dp_dot) -> None:
        """d̂ = ζ + ℓ e for the current e; store ζ̇ for the next advance()."""
        l = self.gain
        if not self._started:
            for k in range(3):
                self.zeta[k] = -l * e[k]
            self._started = True
        for k in range(3):
            d = float(self.zeta[k]) + l * e[k]
            self.d_hat[k] = d
            self._rate[k] = -l * (f[k] + d - float(dp_dot[k]))
