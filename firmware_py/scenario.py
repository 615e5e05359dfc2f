"""Scenario files: one TOML file per flight, read by every process of the project.

A scenario holds every number of a flight: the leader path, the disturbance, the graph and its
switches, the formation offsets, the controller and ESN gains, the vehicles' initial states, and the
simulator and firmware settings. The paper leaves many numbers open; the scenario files mark those
with a comment, and this module only checks what is there.

The schema below is the single declaration of every field: its type, default, range or choices and
unit (in the name). `load_scenario` checks a file against it and fails before any flight with one
line that names the file, the field and what was expected (`ScenarioError`). Overrides in dotted
form (`esn.sigma=1.0`) are applied before the check, so `formation replay --param` and campaign
sweeps go through the same checks as a file.

Pure data: no clock, no I/O beyond reading the one file.
"""
from __future__ import annotations

import copy
import difflib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from firmware_py.base.constants import CONTROLLER_KINDS, TICK_US
from firmware_py.base.errors import UserError

REQUIRED = object()  # sentinel default: the field must be present


class ScenarioError(UserError, ValueError):
    """A scenario file or override that does not satisfy the schema. `str()` is one line."""


@dataclass(frozen=True)
class Field:
    kind: str  # "float", "int", "bool", "str", "vec3", "floats", "matrix", "table"
    default: Any = REQUIRED
    lo: float | None = None  # inclusive bounds for numbers (each element for vectors)
    hi: float | None = None
    choices: tuple[str, ...] | None = None
    lo_open: bool = False  # True: the lower bound itself is not allowed (strictly positive)
    doc: str = ""
    unit: str = ""  # SI unit ("1/s", "rad", ...); a field served as a MAVLink parameter has one


def _pos(default: Any = REQUIRED, hi: float | None = None, doc: str = "", unit: str = "") -> Field:
    """A strictly positive float."""
    return Field("float", default, lo=0.0, hi=hi, lo_open=True, doc=doc, unit=unit)


def _nonneg(default: Any = REQUIRED, hi: float | None = None, doc: str = "",
            unit: str = "") -> Field:
    return Field("float", default, lo=0.0, hi=hi, doc=doc, unit=unit)


def _real(default: Any, lo: float, hi: float, doc: str, unit: str = "") -> Field:
    """A float in the closed range [lo, hi]: the fields served as MAVLink parameters, whose range
    a GCS shows and checks (a gain of 1e6 on a 2 ms tick is a typo, not a tuning)."""
    return Field("float", default, lo=lo, hi=hi, doc=doc, unit=unit)


# Leader path families and the parameters each takes (all floats, all required unless defaulted).
PATH_PARAMS: dict[str, dict[str, Field]] = {
    # Scenario A: x0 = 0, y0 = y_rate*θ, z0 = z0_m - descent_rate*θ until θ_kink, then level at
    # z0_m - descent_rate*θ_kink; the kink is blended over ±kink_blend_rad (see core/paths.py).
    "paper_a_descent": {
        "y_rate_m_per_rad": Field("float", 32.0),
        "z0_m": Field("float", 500.0),
        "descent_m_per_rad": Field("float", 20.0),
        "theta_kink_rad": _pos(5.0),
        "kink_blend_rad": _pos(0.5),
    },
    # Scenario B: x0 = ax cos θ, y0 = ay sin 2θ, z0 = z_m (a figure-eight).
    "paper_b_lissajous": {
        "ax_m": _pos(1000.0),
        "ay_m": _pos(1500.0),
        "z_m": Field("float", 1000.0),
    },
    # A straight line through origin_m along unit direction (dx, dy, dz), speed_m_per_rad per θ.
    "line": {
        "x0_m": Field("float", 0.0),
        "y0_m": Field("float", 0.0),
        "z0_m": Field("float", 500.0),
        "dx": Field("float", 0.0),
        "dy": Field("float", 1.0),
        "dz": Field("float", 0.0),
        "speed_m_per_rad": _pos(30.0),
    },
}

CONTROLLERS = CONTROLLER_KINDS  # the schema's choices for controller.kind

SCHEMA: dict[str, dict[str, Field]] = {
    "scenario": {
        "name": Field("str"),
        "description": Field("str", ""),
        "backend": Field("str", "kinematic", choices=("kinematic", "jsbsim")),
        "duration_s": _pos(),
        "tick_us": Field("int", TICK_US, lo=100, hi=100_000),
        "transient_s": _nonneg(5.0, doc="metrics: max fluctuation and offset are taken after this"),
        "seed": Field("int", 1, lo=0, hi=2**31 - 1,
                      doc="reserved: no random source reads it (the wind's noise is "
                          "disturbance.noise_seed, the reservoir's esn.seed; a campaign's `seed` "
                          "axis sets this and noise_seed)"),
    },
    "origin": {
        "lat_deg": Field("float", 47.397742, lo=-90.0, hi=90.0),
        "lon_deg": Field("float", 8.545594, lo=-180.0, hi=180.0),
        "alt_m": Field("float", 0.0, lo=-500.0, hi=10_000.0),
    },
    "leader": {
        "path": Field("str", choices=tuple(PATH_PARAMS)),
        "theta0_rad": Field("float", 0.0),
        "theta_dot0_rad_s": Field("float", 0.0),
        "params": Field("table", {}),
    },
    "disturbance": {
        "model": Field("str", "paper64", choices=("paper64", "none")),
        "scale": _nonneg(1.0, hi=100.0, doc="multiplies the deterministic part of (64)"),
        "amplitude_m_s": Field("vec3", [5.0, 3.0, 3.0], lo=0.0, hi=1000.0),
        "omega_rad_s": Field("vec3", [0.1, 0.1, 0.5], lo=0.0, hi=1000.0),
        # (64): w_x = A_x sin(ω_x t), w_y = A_y cos(ω_y t), w_z = A_z cos(ω_z t)
        "phase": Field("strs3", ["sin", "cos", "cos"], choices=("sin", "cos")),
        "noise_std_m_s": Field("vec3", [0.5, 0.5, 0.5], lo=0.0, hi=100.0),
        "noise_seed": Field("int", 7, lo=0, hi=2**31 - 1),
    },
    "controller": {
        "kind": Field("str", "proposed", choices=CONTROLLERS,
                      doc="controller: 0 proposed, 1 backstepping, 2 dob (also by "
                          "MAV_CMD_DO_SET_MODE)"),
        "k1": _real(REQUIRED, 1e-6, 1e6, "backstepping gain k1 of (9)", "1/s"),
        "k2": _real(REQUIRED, 1e-6, 1e6, "consensus gain k2 of (9) and (13)", "1/s"),
        "k3": _real(REQUIRED, 1e-6, 1e6, "velocity-error gain k3 of (13)", "1/s"),
        "kappa_1_s": _pos(1.0, hi=1e3, doc="pitch-loop constant κ of model (1)"),
        "ftilde_guard_m_s": _pos(0.05, doc="f̃/‖f̃‖² of (13) is replaced by f̃/max(‖f̃‖², guard²)"),
        # (13)'s cross-coupling term k2 f̃/‖f̃‖² · eᵀΣ a_ij(f̃_i − f̃_j) acts on f̃ as a gain of
        # k2 eᵀΣ(…)/‖f̃‖²; capped at this many k3 (backstepping.py, docs/controller.md)
        "cross_gain_max_k3": Field("float", 10.0, lo=0.0, hi=1e6,
                                   doc="the gain (13)'s cross-coupling term puts on f̃ is at most "
                                       "this many k3 (0: uncapped, the paper's literal term)"),
        "g_min_singular": _pos(1e-3, doc="smallest singular value of G_i used in its inverse"),
        "fid_filter_hz": _pos(20.0, doc="bandwidth of the derivative filter on f_id* (ḟ_id)"),
        # Path-parameter coordination (an addition to the paper, core/coordination.py): none = the
        # paper's law (each θ_i on its own); consensus =
        # θ̇_i += −c_max tanh(k Σ a_ij(θ_i − θ_j)/c_max) with c_max = path_sync_max_frac·|θ̇_i|,
        # and the same correction as an airspeed change.
        "path_sync": Field("str", "none", choices=("none", "consensus"),
                           doc="path-parameter coordination: none (paper) or consensus"),
        "path_sync_gain_1_s": _pos(0.2, hi=100.0,
                                   doc="consensus gain k_θ (1/s) on Σ a_ij (θ_i − θ_j)"),
        "path_sync_max_frac": Field("float", 0.05, lo=0.0, hi=0.5, lo_open=True,
                                    doc="|θ̇ correction| ≤ this fraction of the own |θ̇| (and of V)"),
        # 0: the proportional consensus above; > 0: it acts on D + τ_d·dD/dt (D = Σ a_ij(θ_i −
        # θ_j), dD/dt filtered), damping the along-track loop through the airspeed hold
        "path_sync_damping_s": Field("float", 0.0, lo=0.0, hi=100.0,
                                     doc="damping time constant τ_d (s) of the consensus "
                                         "(0: none)"),
        # 0: the target's path speed takes the correction c at once; > 0: through a first-order
        # lag of τ_c, a model of the airspeed hold that carries ΔV to the vehicle
        "path_sync_lag_s": Field("float", 0.0, lo=0.0, hi=100.0,
                                 doc="lag τ_c (s) of the target's path-speed correction "
                                     "(0: none)"),
        "rejoin_ramp_s": Field("float", 0.0, lo=0.0, hi=600.0, unit="s",
                               doc="a vehicle back in the formation flies from where it is to "
                                   "its slot along a C2 ramp of this many seconds (0: the law "
                                   "takes the whole error at once)"),
        "rejoin_ramp_speed_m_s": Field("float", 0.0, lo=0.0, hi=100.0, unit="m/s",
                                       doc="the rejoin ramp is stretched beyond rejoin_ramp_s "
                                           "so that it asks for at most this speed towards "
                                           "the slot (0: rejoin_ramp_s whatever the error)"),
        # rest: the ramp starts at rest (ṙ(0) = 0), the rejoin's velocity error is the law's at
        # once; velocity: it starts at the vehicle's own velocity error and brings it to 0 within
        # 3/4 of the acceleration of a turn at the bank limit (core/formation.py, the ramp)
        "rejoin_ramp_start": Field("str", "rest", choices=("rest", "velocity"),
                                   doc="the rejoin ramp starts at rest (the law takes the "
                                       "velocity error at once) or at the vehicle's velocity"),
        "rejoin_gate_m": Field("float", 0.0, lo=0.0, hi=1e4, unit="m",
                               doc="a vehicle back in the formation is out of its neighbours' "
                                   "consensus and coordination (its neighbour state invalid) "
                                   "until its ramp is flown and it is within this many metres "
                                   "of its slot (0: in from the rejoin on)"),
    },
    "esn": {
        "reservoir": Field("int", 100, lo=1, hi=5000,
                           doc="reservoir size n (read only at start-up)"),
        "alpha": _real(10.0, 1e-9, 1e6, "reservoir leak α of (27)"),
        "beta": _real(10.0, 1e-9, 1e6, "reservoir time constant β of (27)", "s"),
        "lambda_": _real(10.0, 1e-9, 1e6, "critic learning rate λ of (36)-(41)"),
        "sigma": _real(10.0, 0.0, 1e6, "σ-modification weight σ of (40)"),
        "q": _pos(1.0, doc="Q = q I6"),
        "r_tau": _pos(1.0, doc="R_τ = r_tau I6"),
        "r_d": _pos(1.0, doc="R_d = r_d I3"),
        "q_l3": _pos(1.0, doc="Q_ℑ = q_l3 I6 in L3 = ℑᵀQ_ℑℑ"),
        "density": Field("float", 0.1, lo=0.0, hi=1.0, lo_open=True),
        "spectral_radius": _nonneg(0.9, hi=10.0),
        "input_scale": _nonneg(0.1, hi=100.0),
        "seed": Field("int", 42, lo=0, hi=2**31 - 1),
        "mode": Field("str", "stable", choices=("stable", "literal")),
        "t1": Field("bool", True),
        "t2": Field("bool", True),
        "t3": Field("bool", True),
        "substeps": Field("int", 1, lo=1, hi=1000),
        "theta_scale": _pos(1.0, doc="path-parameter rescaling used by the stable mode"),
        "w3_max": _pos(1e3, doc="projection radius of ‖Ŵ3‖_F in the stable mode"),
        # stable-mode changes, each switchable for the study in docs/controller.md
        "stable_damp_t2": Field("bool", True, doc="T2 with the damping sign, integrated exactly"),
        "stable_normalise": Field("bool", True, doc="normalised gradient, T3 and T1"),
        "stable_project": Field("bool", True, doc="project Ŵ3 onto ‖Ŵ3‖_F ≤ w3_max"),
        "w3_runaway": _pos(1e6, doc="‖Ŵ3‖_F beyond this is reported as a divergence"),
        # A departure from the paper (docs/controller.md "The bounded policy"): quadratic = (32) as
        # printed; bounded = the constrained-input game of Abu-Khalaf & Lewis, τ̂*_j =
        # −λ_j tanh(D_j/λ_j), D = ½ R_τ⁻¹ Cᵀ M, with its non-quadratic cost in e_H, H and T1.
        "policy": Field("str", "quadratic", choices=("quadratic", "bounded"),
                        doc="feedforward policy: quadratic (paper, (32)) or bounded (tanh)"),
        "bound_frac": Field("float", 0.5, lo=0.0, hi=1.0, lo_open=True,
                            doc="bounded policy: |u*_j| ≤ this fraction of channel j's command "
                                "limit (φ, γ, µ)"),
        "fid_max_m_s": _pos(5.0, hi=1e3, doc="bounded policy: |f_id*_j| ≤ this (m/s)"),
        "weighting": Field("str", "uniform", choices=("uniform", "limits"),
                           doc="bounded policy's input weights: uniform (R_j = r_tau) or limits "
                               "(R_j = r_tau/λ_j², each channel normalised by its bound)"),
        "drift": Field("str", "none", choices=("none", "backstepping"),
                       doc="bounded policy's Hamiltonian: none (paper, ℑ̇ = Cτ + Kd) or "
                           "backstepping (+ the feedback's own error dynamics Aℑ)"),
    },
    "dob": {
        "gain_1_s": _real(5.0, 1e-6, 1e4, "disturbance-observer gain ℓ: d̂̇ = ℓ (d − d̂) "
                          "(dob baseline)", "1/s"),
    },
    "limits": {
        "phi_max_rad": _real(0.7854, 0.01, 1.5, "roll command limit", "rad"),
        "gamma_max_rad": _real(0.5236, 0.01, 1.5, "flight-path command limit", "rad"),
        "mu_max_rad_s2": _pos(10.0),
        "theta_dot_max_rad_s": _pos(10.0),
    },
    "graph": {
        "topologies": Field("matrices"),
        "initial": Field("int", 0, lo=0, hi=1000),
        "dwell_s": _nonneg(1.0),
        "switch_t_s": Field("floats", [], lo=0.0),
        "switch_to": Field("ints", [], lo=0, hi=1000),
    },
    "formation": {
        "offsets_m": Field("matrix", doc="rows: vehicles, columns: x, y, z offsets Δp_i at t=0"),
        "change_t_s": Field("floats", [], lo=0.0),
        "change_offsets_m": Field("matrices", []),
        "change_ramp_s": _pos(5.0, doc="offsets blend to the new set over this time (C2 smooth)"),
    },
    "jsbsim": {
        "aircraft": Field("str", "J3Cub"),
        "physics_hz": Field("int", 500, lo=500, hi=20_000),
        "trim": Field("bool", True),
    },
    "inner_loop": {
        # Defaults: tuned on JSBSim's J3Cub at 30 m/s, 500 m, with the (64) gusts
        # (docs/firmware.md).
        "roll_kp": _real(30.0, 0.0, 100.0, "roll hold: aileron per rad of roll error", "1/rad"),
        "roll_ki": _real(0.5, 0.0, 20.0, "roll hold: integral gain", "1/(rad s)"),
        "roll_kd": _real(0.5, 0.0, 5.0, "roll hold: damping per rad/s of roll rate", "s/rad"),
        "pitch_kp": _real(8.0, 0.0, 50.0, "flight-path hold: elevator per rad of γ error",
                          "1/rad"),
        "pitch_ki": _real(1.0, 0.0, 20.0, "flight-path hold: integral gain", "1/(rad s)"),
        "pitch_kd": _real(0.1, 0.0, 5.0, "flight-path hold: damping per rad/s of pitch rate",
                          "s/rad"),
        "speed_kp": _real(0.3, 0.0, 5.0, "airspeed hold: throttle per m/s of error", "s/m"),
        "speed_ki": _real(0.15, 0.0, 5.0, "airspeed hold: integral gain", "1/m"),
        "yaw_damper_k": _real(0.6, 0.0, 5.0, "yaw damper: rudder per rad/s of washed-out yaw "
                              "rate", "s/rad"),
        "integrator_limit": _real(0.3, 0.0, 1.0, "limit of each integrator's contribution "
                                  "(normalised)"),
        "throttle_trim": _real(0.57, 0.0, 1.0, "throttle that trims V at the vehicle's initial γ"),
        "elevator_trim": _real(0.0, -1.0, 1.0, "elevator trim (normalised, + nose up)"),
        "turn_pitch_ff": _real(0.55, 0.0, 20.0, "flight-path hold: elevator per (1/cos φ − 1), "
                               "the lift a bank needs", "1/rad"),
        "throttle_gamma_ff": _real(5.8, 0.0, 100.0, "throttle per rad of γ_c − γ_trim (J3Cub: "
                                   "0.25 per 2.5°)", "1/rad"),
        "yaw_washout_s": _real(1.0, 0.0, 60.0, "yaw-damper washout time constant", "s"),
        "aileron_rudder": _real(0.0, 0.0, 2.0, "rudder per unit aileron (adverse-yaw "
                                "interconnect)"),
        "altitude_hold_1_s": _real(0.2, 1e-3, 10.0, "failsafe altitude hold gain: γ_c = k Δz / V",
                                   "1/s"),
        "command_filter_s": _real(0.1, 0.0, 10.0, "low-pass time constant of the roll and "
                                  "flight-path commands", "s"),
        "tecs_speed_1_s": _real(0.0, 0.0, 5.0, "energy hold (TECS split): speed error to "
                                "acceleration demand, V̇_c = k eV; 0: the airspeed PI alone",
                                "1/s"),
    },
    "sitl": {
        "base_port": Field("int", 4560, lo=0, hi=65535),
        "vehicle_timeout_ms": Field("int", 2000, lo=1, hi=600_000),
        "on_timeout": Field("str", "hold", choices=("hold", "trim", "stop")),
        # Lockstep: a tick's state is re-sent to a vehicle that has not answered it after this
        # much wall time, so a lost datagram costs this, not the vehicle timeout (sitl/sim.py).
        # At most half of both timeouts (cross-field check below).
        "retransmit_ms": Field("int", 15, lo=1, hi=60_000),
        # Lockstep: a vehicle is stepped as soon as its own answer to the tick is in, while the
        # others still compute (sitl/sim.py); false steps every vehicle when the tick is complete.
        # The same flight bit for bit either way (test_jsbsim.py, test_hil_flights.py).
        "early_step": Field("bool", True, doc="lockstep: step each vehicle as soon as its "
                            "answer is in (false: all when the tick is complete; same flight)"),
        # The kinematic backend's airspeed: 0 = model (1) exactly (V̇ = 0, the paper's); τ > 0 = a
        # first-order hold of the firmware's airspeed command, V̇ = (V_c − V)/τ, so that the
        # path-parameter coordination's ΔV can move a vehicle along the path (issue 12).
        "kinematic_airspeed_tau_s": _nonneg(0.0, hi=100.0, unit="s",
                                            doc="kinematic backend: airspeed hold time constant "
                                                "(0: V held, model (1))"),
    },
    "firmware": {
        "neighbour_timeout_ms": Field("int", 100, lo=1, hi=60_000, unit="ms",
                                      doc="a neighbour silent this long leaves the graph"),
        "failsafe_timeout_ms": Field("int", 200, lo=1, hi=60_000, unit="ms",
                                     doc="no simulator state this long: failsafe"),
        "telemetry_hz": Field("int", 10, lo=1, hi=100, unit="Hz",
                              doc="rate of ATTITUDE, GLOBAL_POSITION_INT, FORM telemetry"),
    },
}

# Sections that every scenario file must have (the others take their defaults).
REQUIRED_SECTIONS = ("scenario", "leader", "controller", "graph", "formation")


class Section:
    """Read-only attribute view of one checked section."""

    def __init__(self, name: str, values: dict[str, Any]):
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_values", values)

    def __getattr__(self, key: str) -> Any:
        if key.startswith("_"):  # not a field; and while unpickling, `_values` is not there yet
            raise AttributeError(key)
        try:
            return self._values[key]
        except KeyError:
            raise AttributeError(f"scenario section [{self._name}] has no field {key!r}") from None

    def __reduce__(self):
        # picklable (a scenario goes to the worker processes of `formation reproduce`)
        return (Section, (self._name, self._values))

    def __setattr__(self, key: str, value: Any) -> None:
        raise AttributeError("scenario sections are read-only")

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)

    def __repr__(self) -> str:
        return f"Section({self._name}, {self._values})"


@dataclass(frozen=True)
class Vehicle:
    sysid: int
    position_m: tuple[float, float, float]  # paper frame: x north, y east, z up
    psi_rad: float
    gamma_rad: float
    airspeed_m_s: float


VEHICLE_FIELDS: dict[str, Field] = {
    "sysid": Field("int", lo=1, hi=250, doc="this vehicle's MAVLink system id (read only)"),
    "position_m": Field("vec3", None, lo=-1e7, hi=1e7),
    "initial_error_m": Field("vec3", [0.0, 0.0, 0.0], lo=-1e5, hi=1e5),
    "psi_rad": Field("float", lo=-10.0, hi=10.0),
    "gamma_rad": Field("float", 0.0, lo=-1.5, hi=1.5),
    "airspeed_m_s": _pos(30.0, hi=400.0),
}


@dataclass(frozen=True)
class Scenario:
    path: str  # where it came from ("<dict>" for in-memory scenarios)
    raw: dict[str, Any]  # the checked document, with defaults filled in (for run folders)
    sections: dict[str, Section] = field(repr=False)
    vehicles: tuple[Vehicle, ...]

    def __getattr__(self, key: str) -> Section:
        sections = object.__getattribute__(self, "sections")
        if key in sections:
            return sections[key]
        raise AttributeError(key)

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicles)

    @property
    def n_ticks(self) -> int:
        return int(round(self.scenario.duration_s * 1e6)) // self.scenario.tick_us


def field_error(where: str, key: str, expected: str, got: Any) -> ScenarioError:
    """The one-line error of a field that does not satisfy its schema (scenario files, campaign
    specs): names the file, the field, what was expected and what was given."""
    shown = repr(got)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return ScenarioError(f"{where}: field '{key}': expected {expected}, got {shown}")


def _check_number(where: str, key: str, spec: Field, value: Any, as_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise field_error(where, key, "an integer" if as_int else "a number", value)
    if as_int and not isinstance(value, int):
        raise field_error(where, key, "an integer", value)
    if not as_int:
        value = float(value)
        if not math.isfinite(value):
            raise field_error(where, key, "a finite number", value)
    below = spec.lo is not None and (value < spec.lo or (spec.lo_open and value == spec.lo))
    if below or (spec.hi is not None and value > spec.hi):
        parts = [] if spec.lo is None else [f"{'>' if spec.lo_open else '>='} {spec.lo:g}"]
        if spec.hi is not None:
            parts.append(f"<= {spec.hi:g}")
        raise field_error(where, key, "a value " + " and ".join(parts), value)
    return value


def _check_bool(where: str, key: str, spec: Field, value: Any) -> bool:
    if not isinstance(value, bool):
        raise field_error(where, key, "true or false", value)
    return value


def _check_str(where: str, key: str, spec: Field, value: Any) -> str:
    if not isinstance(value, str):
        raise field_error(where, key, "a string", value)
    if spec.choices is not None and value not in spec.choices:
        raise field_error(where, key, "one of " + ", ".join(spec.choices), value)
    return value


def _check_strs3(where: str, key: str, spec: Field, value: Any) -> list:
    if not isinstance(value, list) or len(value) != 3:
        raise field_error(where, key, "a list of 3 strings", value)
    elem = Field("str", choices=spec.choices)
    return [_check_str(where, f"{key}[{i}]", elem, v) for i, v in enumerate(value)]


def _check_table(where: str, key: str, spec: Field, value: Any) -> dict:
    if not isinstance(value, dict):
        raise field_error(where, key, "a table", value)
    return dict(value)


def _check_vec3(where: str, key: str, spec: Field, value: Any) -> list:
    if not isinstance(value, list) or len(value) != 3:
        raise field_error(where, key, "a list of 3 numbers", value)
    elem = Field("float", lo=spec.lo, hi=spec.hi)
    return [_check_number(where, f"{key}[{i}]", elem, v, False) for i, v in enumerate(value)]


def _check_numbers(where: str, key: str, spec: Field, value: Any) -> list:
    """kind "floats" or "ints": a list of numbers, each within the field's bounds."""
    if not isinstance(value, list):
        raise field_error(where, key, "a list of numbers", value)
    elem = Field(spec.kind[:-1], lo=spec.lo, hi=spec.hi)
    return [_check_number(where, f"{key}[{i}]", elem, v, spec.kind == "ints")
            for i, v in enumerate(value)]


def _check_matrix(where: str, key: str, spec: Field, value: Any) -> list:
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise field_error(where, key, "a non-empty list of rows", value)
    width = len(value[0])
    rows = []
    for i, row in enumerate(value):
        if len(row) != width:
            raise field_error(where, f"{key}[{i}]", f"a row of {width} numbers", row)
        rows.append([_check_number(where, f"{key}[{i}][{j}]", Field("float"), v, False)
                     for j, v in enumerate(row)])
    return rows


def _check_matrices(where: str, key: str, spec: Field, value: Any) -> list:
    if not isinstance(value, list):
        raise field_error(where, key, "a list of matrices", value)
    return [_check_matrix(where, f"{key}[{i}]", Field("matrix"), m) for i, m in enumerate(value)]


# one checker per schema field kind: (where, key, spec, value) → the checked value
_CHECKERS = {
    "float": lambda where, key, spec, value: _check_number(where, key, spec, value, False),
    "int": lambda where, key, spec, value: _check_number(where, key, spec, value, True),
    "bool": _check_bool, "str": _check_str, "strs3": _check_strs3, "table": _check_table,
    "vec3": _check_vec3, "floats": _check_numbers, "ints": _check_numbers,
    "matrix": _check_matrix, "matrices": _check_matrices,
}


def _check_value(where: str, key: str, spec: Field, value: Any) -> Any:
    check = _CHECKERS.get(spec.kind)
    if check is None:
        raise AssertionError(f"unknown field kind {spec.kind}")
    return check(where, key, spec, value)


LIST_ALL_MAX = 10  # an unknown key's error lists every known one up to this many


def _one_of(what: str, spec: dict[str, Field], key: str) -> str:
    """What an unknown `key` should have been: every name of `spec` when there are few, else the
    nearest ones (the error stays one short line, whatever the table grows to)."""
    names = list(spec)
    if len(names) <= LIST_ALL_MAX:
        return f"{what} ({', '.join(names)})"
    near = difflib.get_close_matches(key, names, n=4, cutoff=0.5)
    hint = (f"nearest {', '.join(near)}" if near
            else "none near it: SCHEMA in firmware_py/scenario.py")
    return f"{what} ({len(names)} of them; {hint})"


def _check_fields(where: str, prefix: str, spec: dict[str, Field], given: dict[str, Any],
                  unknown_expected: str) -> dict[str, Any]:
    """Check a table against its field specs: unknown keys refused, defaults filled in."""
    for key in given:
        if key not in spec:
            raise field_error(where, f"{prefix}.{key}", _one_of(unknown_expected, spec, key), key)
    out: dict[str, Any] = {}
    for key, fspec in spec.items():
        if key in given:
            out[key] = _check_value(where, f"{prefix}.{key}", fspec, given[key])
        elif fspec.default is REQUIRED:
            raise field_error(where, f"{prefix}.{key}",
                              "a value (the field is required)", "nothing")
        else:
            out[key] = fspec.default
    return out


def _check_section(where: str, name: str, given: Any) -> dict[str, Any]:
    spec = SCHEMA[name]
    if not isinstance(given, dict):
        raise field_error(where, name, "a table [" + name + "]", given)
    return _check_fields(where, name, spec, given, "one of the fields")


def _check_leader(where: str, leader: dict[str, Any]) -> None:
    spec = PATH_PARAMS[leader["path"]]
    leader["params"] = _check_fields(
        where, "leader.params", spec, leader["params"],
        f"a parameter of path '{leader['path']}'")


def _check_square(where: str, key: str, m: list[list[float]], n: int, symmetric: bool) -> None:
    if len(m) != n or any(len(r) != n for r in m):
        raise field_error(where, key, f"a {n}x{n} matrix (one row and column per vehicle)", m)
    for i in range(n):
        if symmetric and m[i][i] != 0.0:
            raise field_error(where, f"{key}[{i}][{i}]", "0 (no self-loops)", m[i][i])
        for j in range(n):
            if symmetric and (m[i][j] != m[j][i] or m[i][j] < 0.0):
                raise field_error(where, f"{key}[{i}][{j}]",
                                  "a symmetric non-negative weight", m[i][j])


def _check_esn(where: str, e: dict[str, Any]) -> None:
    """The bounded policy's options (esn.weighting, esn.drift) need esn.policy = bounded."""
    if e["weighting"] != "uniform" and e["policy"] != "bounded":
        raise field_error(where, "esn.weighting", "uniform unless esn.policy = bounded "
                          "(the weights R_j = r_tau/λ_j² need the bounds λ_j)", e["weighting"])
    if e["drift"] != "none" and e["policy"] != "bounded":
        raise field_error(where, "esn.drift", "none unless esn.policy = bounded", e["drift"])


def _check_cross(where: str, s: dict[str, dict[str, Any]], n: int) -> None:
    g = s["graph"]
    for k, topo in enumerate(g["topologies"]):
        _check_square(where, f"graph.topologies[{k}]", topo, n, symmetric=True)
    n_topo = len(g["topologies"])
    if n_topo == 0:
        raise field_error(where, "graph.topologies", "at least one adjacency matrix", [])
    if g["initial"] >= n_topo:
        raise field_error(where, "graph.initial", f"an index below {n_topo}", g["initial"])
    if len(g["switch_t_s"]) != len(g["switch_to"]):
        raise field_error(where, "graph.switch_to",
                    f"{len(g['switch_t_s'])} entries (one per switch_t_s)", g["switch_to"])
    for i, idx in enumerate(g["switch_to"]):
        if idx >= n_topo:
            raise field_error(where, f"graph.switch_to[{i}]", f"an index below {n_topo}", idx)
    if g["switch_t_s"] != sorted(g["switch_t_s"]):
        raise field_error(where, "graph.switch_t_s", "increasing times", g["switch_t_s"])
    f = s["formation"]
    if len(f["offsets_m"]) != n or len(f["offsets_m"][0]) != 3:
        raise field_error(where, "formation.offsets_m",
                          f"{n} rows of 3 numbers (x, y, z per vehicle)",
                    f["offsets_m"])
    if len(f["change_t_s"]) != len(f["change_offsets_m"]):
        raise field_error(where, "formation.change_offsets_m",
                    f"{len(f['change_t_s'])} matrices (one per change_t_s)", f["change_offsets_m"])
    for k, m in enumerate(f["change_offsets_m"]):
        if len(m) != n or len(m[0]) != 3:
            raise field_error(where, f"formation.change_offsets_m[{k}]",
                              f"{n} rows of 3 numbers", m)
    # A lost state must be re-sent (twice, for a second loss) before the simulator gives the
    # vehicle up (sitl.vehicle_timeout_ms) and before the firmware, waiting for it on its wall
    # clock, enters its failsafe (firmware.failsafe_timeout_ms).
    rt = s["sitl"]["retransmit_ms"]
    limit_ms = min(s["sitl"]["vehicle_timeout_ms"], s["firmware"]["failsafe_timeout_ms"]) // 2
    if rt > limit_ms:
        raise field_error(where, "sitl.retransmit_ms",
                    f"a value <= {limit_ms} (half of the smaller of sitl.vehicle_timeout_ms "
                    f"{s['sitl']['vehicle_timeout_ms']} and firmware.failsafe_timeout_ms "
                    f"{s['firmware']['failsafe_timeout_ms']})", rt)
    _check_esn(where, s["esn"])
    if s["jsbsim"]["physics_hz"] * s["scenario"]["tick_us"] % 1_000_000 != 0:
        raise field_error(where, "jsbsim.physics_hz",
                    f"a whole multiple of the tick rate {1e6 / s['scenario']['tick_us']:g} Hz",
                    s["jsbsim"]["physics_hz"])


def _apply_overrides(doc: dict[str, Any], overrides: Mapping[str, Any], where: str) -> None:
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if len(parts) < 2:
            raise field_error(where, dotted, "a dotted name SECTION.FIELD", dotted)
        node = doc
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise field_error(where, dotted, "a path through tables", dotted)
        node[parts[-1]] = value


def scenario_from_dict(doc: Mapping[str, Any], where: str = "<dict>",
                       overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Check a parsed scenario document (plus dotted overrides) and return the Scenario."""

    doc = copy.deepcopy(dict(doc))
    if overrides:
        _apply_overrides(doc, overrides, where)
    for key in doc:
        if key not in SCHEMA and key != "vehicle":
            raise field_error(where, key, "a section among " + ", ".join([*SCHEMA, "vehicle"]), key)
    for name in REQUIRED_SECTIONS:
        if name not in doc:
            raise field_error(where, name, f"a [{name}] section", "nothing")
    checked = {name: _check_section(where, name, doc.get(name, {})) for name in SCHEMA}
    _check_leader(where, checked["leader"])

    vdocs = doc.get("vehicle")
    if not isinstance(vdocs, list) or not vdocs:
        raise field_error(where, "vehicle", "one or more [[vehicle]] tables", vdocs)
    vehicles = []
    for i, vd in enumerate(vdocs):
        vw = f"vehicle[{i}]"
        if not isinstance(vd, dict):
            raise field_error(where, vw, "a table", vd)
        vehicles.append(_check_fields(where, vw, VEHICLE_FIELDS, vd,
                                      "one of " + ", ".join(VEHICLE_FIELDS)))
    sysids = [v["sysid"] for v in vehicles]
    if len(set(sysids)) != len(sysids):
        raise field_error(where, "vehicle.sysid", "distinct system ids", sysids)
    n = len(vehicles)
    _check_cross(where, checked, n)

    # Vehicles without an explicit position start at their formation slot plus initial_error_m:
    # p_i(0) = p0(θ(0)) + Δp_i(0) + e_i(0).
    from firmware_py.core.paths import make_path  # local import: paths are core maths

    path = make_path(checked["leader"]["path"], checked["leader"]["params"])
    p0 = path.position(checked["leader"]["theta0_rad"])
    out_vehicles = []
    for i, v in enumerate(vehicles):
        if v["position_m"] is None:
            off = checked["formation"]["offsets_m"][i]
            pos = tuple(float(p0[k] + off[k] + v["initial_error_m"][k]) for k in range(3))
        else:
            pos = tuple(v["position_m"])
        out_vehicles.append(Vehicle(v["sysid"], pos, v["psi_rad"], v["gamma_rad"],
                                    v["airspeed_m_s"]))
    raw = dict(checked)
    raw["vehicle"] = vehicles
    sections = {name: Section(name, values) for name, values in checked.items()}
    return Scenario(where, raw, sections, tuple(out_vehicles))


SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def learning_law(esn) -> str:
    """What the proposed controller's learning is, in words, from its `esn` section: the paper's
    law or this project's bounded-policy variant with its switches (issue 13: `formation fly`
    and `reproduce` name it, so no one takes the one for the other)."""
    if esn.policy == "quadratic":
        return f"the paper's law ((32), quadratic policy, {esn.mode} mode)"
    return (f"the bounded-policy variant (esn.policy = bounded, drift {esn.drift}, weighting "
            f"{esn.weighting}, bound_frac {esn.bound_frac:g}; not the paper's law: "
            "docs/controller.md \"The bounded policy\")")


def resolve_scenario_path(name_or_path: str) -> Path:
    """`paper-b` → scenarios/paper-b.toml; anything with a suffix or a slash is a path."""
    p = Path(name_or_path)
    if p.suffix or "/" in name_or_path:
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read and check a scenario; any problem raises ScenarioError with one line."""
    path = resolve_scenario_path(name_or_path)
    where = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{where}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{where}: cannot read: {exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
    return scenario_from_dict(doc, where, overrides)


def parse_override(text: str) -> tuple[str, Any]:
    """`esn.sigma=1.5` → ("esn.sigma", 1.5); values are read as TOML scalars or arrays."""
    if "=" not in text:
        raise ScenarioError(f"override '{text}': expected NAME=VALUE")
    name, value = text.split("=", 1)
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word: treat it as a string (e.g. controller.kind=dob)
    return name.strip(), parsed
