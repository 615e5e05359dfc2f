"""The firmware's parameter table, declared once: what the MAVLink parameter protocol serves.

Each parameter has a MAVLink id (at most 16 characters) and serves one field of the scenario
schema, which declares its type (`REAL32` or `INT32`, the two `MAV_PARAM_TYPE`s used), unit,
inclusive range, default and description: the parameter takes all of them from there.
`ParamValues` is the frozen snapshot the loop reads; `param_defaults(scenario)` builds the first
one from a scenario; `check_value` is the one bounds check (used by the store before it accepts a
PARAM_SET).

Pure data: no clock, no I/O, no pymavlink. Mutable loop state lives elsewhere (runtime/).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from firmware_py.scenario import REQUIRED, SCHEMA, VEHICLE_FIELDS, Field

# MAV_PARAM_TYPE values (common.xml) for the two types the table uses.
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

REAL32 = "REAL32"
INT32 = "INT32"


@dataclass(frozen=True)
class ParamSpec:
    name: str  # MAVLink param_id, <= 16 characters
    type: str  # REAL32 | INT32
    unit: str
    lo: float
    hi: float
    default: float | None  # the schema field's default; None where a scenario must give it
    description: str
    source: str  # "section.field" of the scenario schema ("vehicle.sysid": the vehicle's own)
    reboot: bool = False  # True: accepted and stored, takes effect on the next start only

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.type == INT32 else MAV_PARAM_TYPE_REAL32


# The table, in MAVLink index order: (param_id, the schema field it serves, reboot). Type, unit,
# range, default and description all come from that field (firmware_py/scenario.py), so the
# parameter a GCS sets and the field a scenario file sets cannot disagree.
_SERVED: tuple[tuple[str, str, bool], ...] = (
    ("FORM_K1", "controller.k1", False),
    ("FORM_K2", "controller.k2", False),
    ("FORM_K3", "controller.k3", False),
    ("FORM_XCAP_K3", "controller.cross_gain_max_k3", False),
    ("FORM_KIND", "controller.kind", False),
    ("ESN_LAMBDA", "esn.lambda_", False),
    ("ESN_SIGMA", "esn.sigma", False),
    ("ESN_ALPHA", "esn.alpha", False),
    ("ESN_BETA", "esn.beta", False),
    ("ESN_RESERVOIR", "esn.reservoir", True),
    ("DOB_GAIN", "dob.gain_1_s", False),
    ("IL_ROLL_KP", "inner_loop.roll_kp", False),
    ("IL_ROLL_KI", "inner_loop.roll_ki", False),
    ("IL_ROLL_KD", "inner_loop.roll_kd", False),
    ("IL_PITCH_KP", "inner_loop.pitch_kp", False),
    ("IL_PITCH_KI", "inner_loop.pitch_ki", False),
    ("IL_PITCH_KD", "inner_loop.pitch_kd", False),
    ("IL_PITCH_FF", "inner_loop.turn_pitch_ff", False),
    ("IL_YAW_WO", "inner_loop.yaw_washout_s", False),
    ("IL_AIL_RUD", "inner_loop.aileron_rudder", False),
    ("IL_ALT_K", "inner_loop.altitude_hold_1_s", False),
    ("IL_CMD_TAU", "inner_loop.command_filter_s", False),
    ("IL_THR_GFF", "inner_loop.throttle_gamma_ff", False),
    ("IL_SPD_KP", "inner_loop.speed_kp", False),
    ("IL_SPD_KI", "inner_loop.speed_ki", False),
    ("IL_TECS_KV", "inner_loop.tecs_speed_1_s", False),
    ("IL_YAW_K", "inner_loop.yaw_damper_k", False),
    ("IL_INT_LIM", "inner_loop.integrator_limit", False),
    ("IL_THR_TRIM", "inner_loop.throttle_trim", False),
    ("IL_ELEV_TRIM", "inner_loop.elevator_trim", False),
    ("LIM_PHI_MAX", "limits.phi_max_rad", False),
    ("LIM_GAMMA_MAX", "limits.gamma_max_rad", False),
    ("FW_NBR_TMO_MS", "firmware.neighbour_timeout_ms", False),
    ("FW_FS_TMO_MS", "firmware.failsafe_timeout_ms", False),
    ("FW_TELEM_HZ", "firmware.telemetry_hz", False),
    ("SYSID_THISMAV", "vehicle.sysid", True),
    # the rejoin (after the rest, so that the older parameters keep their indices)
    ("FORM_RJ_RAMP", "controller.rejoin_ramp_s", False),
    ("FORM_RJ_SPD", "controller.rejoin_ramp_speed_m_s", False),
    ("FORM_RJ_GATE", "controller.rejoin_gate_m", False),
    ("FORM_RJ_START", "controller.rejoin_ramp_start", False),
)


def schema_field(source: str) -> Field:
    """The schema field that a parameter serves."""
    section, name = source.split(".")
    return VEHICLE_FIELDS[name] if section == "vehicle" else SCHEMA[section][name]


def _spec(name: str, source: str, reboot: bool) -> ParamSpec:
    f = schema_field(source)
    default = None if f.default is REQUIRED else f.default
    if f.kind == "str":  # a choice, served as its index (FORM_KIND)
        assert f.choices is not None, source
        return ParamSpec(name, INT32, f.unit, 0, len(f.choices) - 1,
                         None if default is None else f.choices.index(default), f.doc, source,
                         reboot)
    if f.kind not in ("float", "int") or f.lo is None or f.hi is None or f.lo_open:
        raise AssertionError(f"{source}: a MAVLink parameter needs a number field with a closed "
                             "range")
    return ParamSpec(name, INT32 if f.kind == "int" else REAL32, f.unit, f.lo, f.hi, default,
                     f.doc, source, reboot)


PARAMS: tuple[ParamSpec, ...] = tuple(_spec(*served) for served in _SERVED)

BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PARAMS}
INDEX: dict[str, int] = {p.name: i for i, p in enumerate(PARAMS)}

assert all(len(p.name) <= 16 for p in PARAMS), "MAVLink param ids are at most 16 characters"


def _scenario_value(scenario: Any, source: str, sysid: int) -> Any:
    section, field = source.split(".")
    if section == "vehicle":
        return sysid
    value = getattr(getattr(scenario, section), field)
    if isinstance(value, str):  # a choice (FORM_KIND, FORM_RJ_START), served as its index
        value = schema_field(source).choices.index(value)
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


def param_defaults(scenario: Any, sysid: int = 1) -> ParamValues:
    """The starting values: each parameter's scenario field (the scenario was checked against the
    same ranges, so every served value can be set back as it is)."""
    values = ParamValues()
    for spec in PARAMS:
        v = _scenario_value(scenario, spec.source, sysid)
        setattr(values, spec.name, int(v) if spec.type == INT32 else float(v))
    return values
