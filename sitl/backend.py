"""The interface both simulator backends implement, and the guard on the firmwares' commands.

A backend flies the scenario's N vehicles. The simulator process (`sitl.sim`) drives it:

    backend.reset()                         # every vehicle at its initial state, time_usec = 0
    backend.write_states(states)            # fill one VehicleState per vehicle (paper + geodetic)
    backend.step(dt_us, commands)           # advance by dt_us with one ActuatorCommand per vehicle
    backend.truth                           # float64[N, len(TRUTH_FIELDS)] ground truth,
                                            # paper frame
    backend.fault                           # None, or a one-line description of a fatal fault

Commands go through `CommandGuard` first: a non-finite value is rejected (the vehicle keeps its
last good value for that channel) and an out-of-range value is clamped; both are counted per
vehicle and logged (the first of each kind per vehicle, then a summary), and the flight goes on.
"""
from __future__ import annotations

import logging
import math
import operator
from abc import ABC, abstractmethod
from typing import Sequence

import numpy as np

from firmware_py.base.structs import ActuatorCommand, VehicleState

log = logging.getLogger("sitl")

# Ground-truth columns, paper frame (x north, y east, z up), SI units. The first six are the
# state of model (1) (the layout of `KinematicFleet.state`), so both backends' truth compare.
# ψ and γ are model (1)'s: the azimuth and climb angle of the AIR-relative velocity (for JSBSim
# they differ from the nose's Euler yaw and pitch by the sideslip and the angle of attack);
# `heading_rad` is the nose's Euler yaw (what a compass shows).
TRUTH_FIELDS = (
    "x_m", "y_m", "z_m", "psi_rad", "gamma_rad", "airspeed_m_s",
    "vx_m_s", "vy_m_s", "vz_m_s", "roll_rad", "pitch_rad",
    "wind_x_m_s", "wind_y_m_s", "wind_z_m_s", "heading_rad",
)
N_TRUTH = len(TRUTH_FIELDS)


class CommandGuard:
    """Checks the firmware's commands at the boundary: rejects non-finite values, clamps ranges.

    `channels` is a tuple of (attribute name, lo, hi). `apply(i, cmd, out)` writes the checked
    values of vehicle i into the list `out` (one entry per channel); a rejected value keeps what
    `out` held (the last good value). Counters: `rejected[i]`, `clamped[i]` (per vehicle).
    """

    def __init__(self, channels: Sequence[tuple[str, float, float]], sysids: Sequence[int]) -> None:
        self.channels = tuple(channels)
        self.sysids = tuple(sysids)
        n = len(self.sysids)
        self.rejected = np.zeros(n, dtype=np.int64)
        self.clamped = np.zeros(n, dtype=np.int64)
        names = [c[0] for c in self.channels]
        get = operator.attrgetter(*names)
        self._get = get if len(names) > 1 else (lambda c: (get(c),))
        self._bounds = tuple((lo, hi) for _, lo, hi in self.channels)

    def apply(self, i: int, cmd: ActuatorCommand, out: list) -> None:
        vals = self._get(cmd)
        try:  # fast path: every value a number within its range (NaN fails every comparison)
            for v, (lo, hi) in zip(vals, self._bounds):
                if not lo <= v <= hi:
                    break
            else:
                out[:] = vals
                return
        except TypeError:
            pass
        for k, (name, lo, hi) in enumerate(self.channels):
            v = vals[k]
            try:
                v = float(v)
            except (TypeError, ValueError):
                v = math.nan
            if not math.isfinite(v):
                self.rejected[i] += 1
                if self.rejected[i] == 1:
                    log.warning("vehicle %d: non-finite %s=%r rejected (last good value kept; "
                                "further rejections counted)", self.sysids[i], name, v)
                continue
            if v < lo or v > hi:
                self.clamped[i] += 1
                if self.clamped[i] == 1:
                    log.warning("vehicle %d: %s=%g outside [%g, %g] clamped (further clamps "
                                "counted)", self.sysids[i], name, v, lo, hi)
                v = lo if v < lo else hi
            out[k] = v

    def summary(self) -> dict[str, dict[str, int]]:
        return {str(s): {"rejected": int(self.rejected[i]), "clamped": int(self.clamped[i])}
                for i, s in enumerate(self.sysids)}


class Backend(ABC):
    """N vehicles behind one interface. Subclasses allocate everything in `__init__`."""

    name = "base"

    def __init__(self, scenario) -> None:
        self.scenario = scenario
        self.sysids = tuple(v.sysid for v in scenario.vehicles)
        self.n = len(self.sysids)
        self.tick_us = int(scenario.scenario.tick_us)
        self.time_usec = 0
        self.truth = np.zeros((self.n, N_TRUTH))
        self.fault: str | None = None
        self.guard: CommandGuard  # set by the subclass (its channels)

    @abstractmethod
    def reset(self) -> None:
        """Every vehicle at the scenario's initial state; time_usec = 0; counters cleared."""

    # A backend whose vehicles share nothing inside a step may also offer the step in parts
    # (`vehicle_steps = True`: begin_step(dt_us), step_vehicle(i, command) once per vehicle in
    # any order, finish_step()), which the lockstep simulator uses to step a vehicle as soon as
    # its answer is in. The parts in index order are `step`, bit for bit.
    vehicle_steps = False

    @abstractmethod
    def step(self, dt_us: int, commands: Sequence[ActuatorCommand]) -> None:
        """Advance every vehicle by dt_us with commands[i] (already the held one if it is late)."""

    @abstractmethod
    def write_state(self, i: int, state: VehicleState) -> None:
        """Fill `state` (sysid, time_usec, paper-frame and geodetic fields) for vehicle i."""

    def write_states(self, states: Sequence[VehicleState]) -> None:
        for i in range(self.n):
            self.write_state(i, states[i])

    def counters(self) -> dict:
        return {"commands": self.guard.summary()}

    def close(self) -> None:  # noqa: B027 -- optional hook: a no-op for backends with nothing to free
        pass
