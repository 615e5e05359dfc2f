"""The firmware's parameter table, declared once: what the MAVLink parameter protocol serves.

Each parameter has a MAVLink id (at most 16 characters), a type (`REAL32` or `INT32`, the two
`MAV_PARAM_TYPE`s used), a unit, an inclusive range, a default (taken from the scenario when it
names a scenario field) and a description. `ParamValues` is the frozen snapshot the loop reads;
`param_defaults(scenario)` builds the first one from a scenario; `check_value` is the one bounds
check (used by the store before it accepts a PARAM_SET).

Pure data: no clock, no I/O, no pymavlink. Mutable loop state lives elsewhere (runtime/).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

# MAV_PARAM_TYPE values (common.xml) for the two types the table uses.
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

REAL32 = "REAL32"
INT32 = "INT32"

# Controller kinds, in the order of FormationTelemetry.controller (0 proposed, 1 backstepping, 2 dob).
CONTROLLER_KINDS = ("proposed", "backstepping", "dob")


@dataclass(frozen=True)
class ParamSpec:
    name: str  # MAVLink param_id, <= 16 characters
    type: str  # REAL32 | INT32
    unit: str
    lo: float
    hi: float
    default: float  # used when `source` is None
    description: str
    source: str | None = None  # "section.field" of the scenario that gives the default
    reboot: bool = False  # True: accepted and stored, takes effect on the next start only

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.type == INT32 else MAV_PARAM_TYPE_REAL32


def _r(name: str, unit: str, lo: float, hi: float, default: float, desc: str,
       source: str | None = None) -> ParamSpec:
    return ParamSpec(name, REAL32, unit, lo, hi, default, desc, source)


def _i(name: str, unit: str, lo: int, hi: int, default: int, desc: str,
       source: str | None = None, reboot: bool = False) -> ParamSpec:
    return ParamSpec(name, INT32, unit, lo, hi, default, desc, source, reboot)


# The table. Ranges are the scenario schema's where it has one, otherwise what keeps the loop sane
# (a gain of 1e6 on a 2 ms tick would be a typo, not a tuning).
PARAMS: tuple[ParamSpec, ...] = (
    _r("FORM_K1", "1/s", 1e-6, 1e6, 1.0, "backstepping gain k1 of (9)", "controller.k1"),
    _r("FORM_K2", "1/s", 1e-6, 1e6, 1.0, "consensus gain k2 of (9) and (13)", "controller.k2"),
    _r("FORM_K3", "1/s", 1e-6, 1e6, 1.0, "velocity-error gain k3 of (13)", "controller.k3"),
    _i("FORM_KIND", "", 0, 2, 0, "controller: 0 proposed, 1 backstepping, 2 dob (also by "
       "MAV_CMD_DO_SET_MODE)", "controller.kind"),
    _r("ESN_LAMBDA", "", 1e-9, 1e6, 10.0, "critic learning rate λ of (36)-(41)", "esn.lambda_"),
    _r("ESN_SIGMA", "", 0.0, 1e6, 10.0, "σ-modification weight σ of (40)", "esn.sigma"),
    _r("ESN_ALPHA", "", 1e-9, 1e6, 10.0, "reservoir leak α of (27)", "esn.alpha"),
    _r("ESN_BETA", "s", 1e-9, 1e6, 10.0, "reservoir time constant β of (27)", "esn.beta"),
    _i("ESN_RESERVOIR", "", 1, 5000, 100, "reservoir size n (read only at start-up)",
       "esn.reservoir", reboot=True),
    _r("DOB_GAIN", "1/s", 1e-6, 1e4, 5.0, "disturbance-observer gain ℓ (dob baseline)",
       "dob.gain_1_s"),
    _r("IL_ROLL_KP", "1/rad", 0.0, 100.0, 30.0, "roll hold: aileron per rad of roll error",
       "inner_loop.roll_kp"),
    _r("IL_ROLL_KI", "1/(rad s)", 0.0, 20.0, 0.5, "roll hold: integral gain", "inner_loop.roll_ki"),
    _r("IL_ROLL_KD", "s/rad", 0.0, 5.0, 0.5, "roll hold: damping per rad/s of roll rate",
       "inner_loop.roll_kd"),
    _r("IL_PITCH_KP", "1/rad", 0.0, 50.0, 8.0, "flight-path hold: elevator per rad of γ error",
       "inner_loop.pitch_kp"),
    _r("IL_PITCH_KI", "1/(rad s)", 0.0, 20.0, 1.0, "flight-path hold: integral gain",
       "inner_loop.pitch_ki"),
    _r("IL_PITCH_KD", "s/rad", 0.0, 5.0, 0.1, "flight-path hold: damping per rad/s of pitch rate",
       "inner_loop.pitch_kd"),
    _r("IL_PITCH_FF", "1/rad", 0.0, 20.0, 0.55, "flight-path hold: elevator per rad of (1/cosφ - 1) "
       "turn compensation", "inner_loop.turn_pitch_ff"),
    _r("IL_YAW_WO", "s", 0.0, 60.0, 1.0, "yaw damper washout time constant",
       "inner_loop.yaw_washout_s"),
    _r("IL_AIL_RUD", "", 0.0, 2.0, 0.0, "rudder per unit aileron (adverse-yaw interconnect)",
       "inner_loop.aileron_rudder"),
    _r("IL_ALT_K", "1/s", 1e-3, 10.0, 0.2, "failsafe altitude hold gain: γ_c = k Δz / V",
       "inner_loop.altitude_hold_1_s"),
    _r("IL_CMD_TAU", "s", 0.0, 10.0, 0.1, "low-pass time constant of the roll and flight-path "
       "commands", "inner_loop.command_filter_s"),
    _r("IL_THR_GFF", "1/rad", 0.0, 100.0, 5.8, "throttle per rad of flight-path command",
       "inner_loop.throttle_gamma_ff"),
    _r("IL_SPD_KP", "s/m", 0.0, 5.0, 0.3, "airspeed hold: throttle per m/s of error",
       "inner_loop.speed_kp"),
    _r("IL_SPD_KI", "1/m", 0.0, 5.0, 0.06, "airspeed hold: integral gain", "inner_loop.speed_ki"),
    _r("IL_YAW_K", "s/rad", 0.0, 5.0, 0.6, "yaw damper: rudder per rad/s of washed-out yaw rate",
       "inner_loop.yaw_damper_k"),
    _r("IL_INT_LIM", "", 0.0, 1.0, 0.3, "limit of each integrator's contribution (normalised)",
       "inner_loop.integrator_limit"),
    _r("IL_THR_TRIM", "", 0.0, 1.0, 0.57, "throttle at the reference airspeed",
       "inner_loop.throttle_trim"),
    _r("IL_ELEV_TRIM", "", -1.0, 1.0, 0.0, "elevator trim (normalised, + nose up)",
       "inner_loop.elevator_trim"),
    _r("LIM_PHI_MAX", "rad", 0.01, 1.5, 0.7854, "roll command limit", "limits.phi_max_rad"),
    _r("LIM_GAMMA_MAX", "rad", 0.01, 1.5, 0.5236, "flight-path command limit",
       "limits.gamma_max_rad"),
    _i("FW_NBR_TMO_MS", "ms", 1, 60_000, 100, "a neighbour silent this long leaves the graph",
       "firmware.neighbour_timeout_ms"),
    _i("FW_FS_TMO_MS", "ms", 1, 60_000, 200, "no simulator state this long: failsafe",
       "firmware.failsafe_timeout_ms"),
    _i("FW_TELEM_HZ", "Hz", 1, 100, 10, "rate of ATTITUDE, GLOBAL_POSITION_INT, FORM telemetry",
       None),
    _i("SYSID_THISMAV", "", 1, 250, 1, "this vehicle's MAVLink system id (read only)", None,
       reboot=True),
)

BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMS}
INDEX: dict[str, int] = {p.name: i for i, p in enumerate(PARAMS)}

assert all(len(p.name) <= 16 for p in PARAMS), "MAVLink param ids are at most 16 characters"


def _scenario_value(scenario: Any, source: str) -> Any:
    section, field = source.split(".")
    value = getattr(getattr(scenario, section), field)
    if field == "kind":
        value = CONTROLLER_KINDS.index(value)
    return value


def check_value(spec: ParamSpec, value: float) -> str | None:
    """None when `value` is acceptable for `spec`, else a one-line reason (for the STATUSTEXT)."""
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return f"{spec.name}: not a finite number"
    if spec.type == INT32 and float(value) != float(int(value)):
        return f"{spec.name}: expected an integer, got {value:g}"
    if value < spec.lo or value > spec.hi:
        return f"{spec.name}: {value:g} outside [{spec.lo:g}, {spec.hi:g}]"
    return None


class ParamValues:
    """The values the loop reads, one attribute per parameter (`values.FORM_K1`).

    The loop never writes it; the parameter store replaces values only in `apply`, once per tick
    between ticks, so a tick always sees one consistent set.
    """

    __slots__ = tuple(p.name for p in PARAMS)

    def get(self, name: str) -> float:
        return getattr(self, name)

    def as_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in self.__slots__}


def param_defaults(scenario: Any = None, sysid: int = 1) -> ParamValues:
    """The starting values: each parameter's scenario field when a scenario is given, else its default."""
    values = ParamValues()
    for spec in PARAMS:
        v: Any = spec.default
        if scenario is not None and spec.source is not None:
            try:
                v = _scenario_value(scenario, spec.source)
            except AttributeError:
                v = spec.default  # a field the scenario schema does not (yet) have
        if spec.name == "SYSID_THISMAV":
            v = sysid
        v = int(v) if spec.type == INT32 else float(v)
        # The scenario's ranges are wider than some of the table's; clamp so the served value is
        # always settable back (a GCS that re-sends every parameter must not be refused).
        v = min(max(v, spec.lo), spec.hi)
        setattr(values, spec.name, int(v) if spec.type == INT32 else float(v))
    return values
