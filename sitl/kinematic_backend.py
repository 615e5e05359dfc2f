"""The kinematic backend: the paper's model (1) (`sitl.kinematic.KinematicFleet`) behind the
same interface as the JSBSim backend, so the same firmware flies both.

It reads the roll and flight-path commands `phi_c_rad`, `gamma_c_rad` of each ActuatorCommand
(the surfaces and throttle are ignored: model (1) has no inner loop). A non-finite command is
rejected and one outside the scenario's `[limits]` (±phi_max_rad, ±gamma_max_rad) is clamped,
both counted per vehicle (`CommandGuard`); the flight goes on. The wind is the disturbance (64)
at the start of each step, held over it, as in `KinematicFleet.step`.

Airspeed: model (1) holds it (V̇ = 0), unless `sitl.kinematic_airspeed_tau_s` τ > 0: then after
each step V moves towards the command's `airspeed_c_m_s` V_c as V̇ = (V_c − V)/τ, exactly for V_c
held over the step (V += (1 − e^{−dt/τ}) (V_c − V), after the position update, as
`tools.flight.closed_loop.run_closed_loop(airspeed_tau_s=τ)` does). V_c = 0 (a firmware that
sends none) keeps V; a non-finite one is rejected and counted (the codec already drops it).

What a state carries for a point-mass model: roll = the commanded roll (the model turns at
g tanφ_c / V at once), pitch = γ (no angle of attack), body rates from the turn and γ̇.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from firmware_py.base.geo import LocalFrame
from firmware_py.base.structs import ActuatorCommand, VehicleState
from sitl.backend import Backend, CommandGuard
from sitl.disturbance import Disturbance
from sitl.kinematic import G_M_S2, KinematicFleet


class KinematicBackend(Backend):
    name = "kinematic"

    def __init__(self, scenario, disturbance=None) -> None:
        super().__init__(scenario)
        if disturbance is None:
            disturbance = Disturbance(scenario.disturbance, self.n)
        self.disturbance = disturbance
        self.fleet = KinematicFleet(scenario)
        self.frame = LocalFrame.from_origin(scenario.origin)
        lim = scenario.limits
        self.guard = CommandGuard(
            (("phi_c_rad", -lim.phi_max_rad, lim.phi_max_rad),
             ("gamma_c_rad", -lim.gamma_max_rad, lim.gamma_max_rad)), self.sysids)
        self._cmd_rows = [[0.0, 0.0] for _ in range(self.n)]  # last good [phi_c, gamma_c]
        self.wind = np.zeros((self.n, 3))
        self._phi = np.zeros(self.n)
        self._gam = np.zeros(self.n)
        self._gamma_rate = np.zeros(self.n)
        self._truth_list = self.truth.tolist()
        self._kappa = float(scenario.controller.kappa_1_s)
        self._airspeed_tau_s = float(scenario.sitl.kinematic_airspeed_tau_s)
        self.reset()

    def reset(self) -> None:
        self.fleet.reset()
        self.time_usec = 0
        self.fault = None
        self.guard.rejected[:] = 0
        self.guard.clamped[:] = 0
        for i in range(self.n):  # level flight at the initial γ until the first command
            self._cmd_rows[i] = [0.0, float(self.fleet.state[i, 4])]
        self._gamma_rate[:] = 0.0
        self.disturbance.reset()
        self.disturbance.eval_into(0, self.wind)
        self._fill_truth()

    def step(self, dt_us: int, commands: Sequence[ActuatorCommand]) -> None:
        self.disturbance.eval_into(self.time_usec, self.wind)
        rows = self._cmd_rows
        for i in range(self.n):
            self.guard.apply(i, commands[i], rows[i])
        self._phi[:] = [r[0] for r in rows]
        self._gam[:] = [r[1] for r in rows]
        self.fleet.step(dt_us, self._phi, self._gam, self.wind)
        if self._airspeed_tau_s > 0.0:
            self._hold_airspeed(dt_us, commands)
        self.time_usec = self.fleet.time_usec
        st = self.fleet.state
        np.subtract(self._gam, st[:, 4], out=self._gamma_rate)
        self._gamma_rate *= self._kappa  # γ̇ = κ (γ_c − γ) at the end of the step
        self._fill_truth()
        if self.fault is None and not np.isfinite(st).all():
            bad = int(np.flatnonzero(~np.isfinite(st).all(axis=1))[0])
            self.fault = (f"vehicle {self.sysids[bad]}: non-finite kinematic state at "
                          f"t = {self.time_usec / 1e6:.3f} s")

    def _hold_airspeed(self, dt_us: int, commands: Sequence[ActuatorCommand]) -> None:
        gain = 1.0 - math.exp(-dt_us * 1e-6 / self._airspeed_tau_s)
        st = self.fleet.state
        for i in range(self.n):
            v_c = commands[i].airspeed_c_m_s
            if not math.isfinite(v_c):
                self.guard.rejected[i] += 1
            elif v_c > 0.0:
                st[i, 5] += gain * (v_c - st[i, 5])

    def _fill_truth(self) -> None:
        st = self.fleet.state
        t = self.truth
        t[:, 0:6] = st
        cg = np.cos(st[:, 4])
        t[:, 6] = st[:, 5] * np.cos(st[:, 3]) * cg + self.wind[:, 0]
        t[:, 7] = st[:, 5] * np.sin(st[:, 3]) * cg + self.wind[:, 1]
        t[:, 8] = st[:, 5] * np.sin(st[:, 4]) + self.wind[:, 2]
        t[:, 9] = [r[0] for r in self._cmd_rows]
        t[:, 10] = st[:, 4]
        t[:, 11:14] = self.wind
        t[:, 14] = st[:, 3]  # no sideslip: the nose points along the air velocity
        self._truth_list = t.tolist()  # plain floats for write_state

    def write_state(self, i: int, s: VehicleState) -> None:
        row = self._truth_list[i]
        s.sysid = self.sysids[i]
        s.time_usec = self.time_usec
        s.x_m = row[0]
        s.y_m = row[1]
        s.z_m = row[2]
        s.yaw_rad = row[3]
        s.gamma_rad = row[4]
        s.airspeed_m_s = row[5]
        s.vx_m_s = row[6]
        s.vy_m_s = row[7]
        s.vz_m_s = row[8]
        s.roll_rad = row[9]
        s.pitch_rad = row[10]
        phi = row[9]
        psi_dot = G_M_S2 * math.tan(phi) / row[5]
        gdot = self._gamma_rate[i]
        # Body rates (FRD) of a coordinated turn at bank φ and pitch θ = γ:
        # p = −ψ̇ sinθ, q = γ̇ cosφ + ψ̇ sinφ cosθ, r = −γ̇ sinφ + ψ̇ cosφ cosθ.
        st_, ct = math.sin(row[10]), math.cos(row[10])
        sp, cp = math.sin(phi), math.cos(phi)
        s.rollspeed_rad_s = -psi_dot * st_
        s.pitchspeed_rad_s = gdot * cp + psi_dot * sp * ct
        s.yawspeed_rad_s = -gdot * sp + psi_dot * cp * ct
        s.lat_deg, s.lon_deg, s.alt_m = self.frame.geodetic_from_paper(row[0], row[1], row[2])

    @property
    def cmd(self) -> np.ndarray:
        """The last good [phi_c_rad, gamma_c_rad] per vehicle, a copy."""
        return np.array(self._cmd_rows)

    def counters(self) -> dict:
        out = super().counters()
        out["fleet_rejected_commands"] = int(self.fleet.rejected_commands)
        return out
