"""The one typed translation between the project's structs and MAVLink 2 messages (common dialect).

Layouts (also in docs/mavlink.md); every float on the wire is float32 unless said otherwise.

Simulator → firmware, one `VehicleState` = two messages with the same `time_usec`, sent in one
datagram, `LOCAL_POSITION_NED_COV` first and `HIL_STATE_QUATERNION` last (the state is complete,
and handed over, when the HIL_STATE_QUATERNION arrives):

  HIL_STATE_QUATERNION (115)   PX4's simulator convention, integer precision, for GCS / other tools
    time_usec                  state time (µs, exact)
    attitude_quaternion        [w, x, y, z] from roll, pitch, yaw (ZYX, NED→FRD)
    roll/pitch/yawspeed        body FRD rates, rad/s
    lat, lon                   degE7 (int32, ~1.1 cm), alt mm MSL (int32)
    vx, vy, vz                 ground velocity NED, cm/s (int16: clamped to ±327.67 m/s)
    ind_airspeed, true_airspeed cm/s (uint16: clamped to 0..655.35 m/s); ind = true here
    xacc, yacc, zacc           0 (no accelerations are carried)
  LOCAL_POSITION_NED_COV (64)  the float channel the controller reads
    time_usec                  same as the HIL_STATE_QUATERNION
    x, y, z                    float32 NED position about the scenario origin, m (z = −altitude)
    vx, vy, vz                 float32 NED ground velocity, m/s
    ax, ay, az                 0
    covariance[0]              STATE_LAYOUT_VERSION (1.0): marks this project's slot use
    covariance[1]              γ, flight-path angle, rad (not in HIL_STATE_QUATERNION at all)
    covariance[2]              true airspeed V, m/s (float32 instead of uint16 cm/s)
    covariance[3..5]           roll, pitch, yaw (= ψ, not wrapped) rad, float32: exact at pitch ±90°
                               where the quaternion loses precision, and ψ keeps its turns
    covariance[6]              the vehicle's system id (the state is sent by the simulator)
    covariance[7..44]          0;  estimator_type 0 (so MAVLink 2 trims the trailing zeros)

Firmware → simulator, one `ActuatorCommand` = `SERVO_OUTPUT_RAW` then `HIL_ACTUATOR_CONTROLS`
(the lockstep token), in one datagram:

  SERVO_OUTPUT_RAW (36)        time_usec = low 32 bits of the answered state's time_usec (uint32),
                               servo1..8_raw = pwm_us[0..7], port 0, servo9..16 = 0
  HIL_ACTUATOR_CONTROLS (93)   time_usec = the answered state's time_usec
    controls[0..3]             aileron, elevator, throttle, rudder (normalised)
    controls[4], controls[5]   φ_c, γ_c in rad (read by the kinematic backend)
    controls[6]                airspeed command V_c in m/s (the kinematic backend's airspeed hold,
                               sitl.kinematic_airspeed_tau_s > 0; 0 = none, as every firmware
                               before 2026-12-17 sent; receive range [0, AIRSPEED_MAX_M_S])
    controls[7..15]            0
    mode                       MAV_MODE_FLAG_HIL_ENABLED | MAV_MODE_FLAG_SAFETY_ARMED when armed
    flags                      bit 0 = lockstep (HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP)

Firmware → firmware, `NeighbourState` = DEBUG_FLOAT_ARRAY (350), name "NBR",
array_id = NBR_LAYOUT_VERSION (1), time_usec = the sender's tick time, sysid = header source:
  data[0..2] e_m, [3..5] ftilde_m_s, [6..8] edot_m_s, [9..11] ftilde_dot_m_s2,
  [12] θ high part (float32(θ)), [13] topology, [14] valid (1.0/0.0),
  [15] θ low part (θ − float32(θ)): θ grows without bound, float32 alone would lose 1e-4 rad
  at θ ≈ 1000; the pair carries ~1e-12 relative.  data[16..57] = 0 (trimmed on the wire).

Firmware → GCS, `FormationTelemetry` = DEBUG_FLOAT_ARRAY name "FORM",
array_id = FORM_LAYOUT_VERSION:
  data[0..2] e_m, [3..5] ftilde_m_s, [6] w3_norm, [7] e_h, [8] gamma_op, [9] ff_share,
  [10] controller (0 proposed, 1 backstepping, 2 dob), [11] failsafe (1.0/0.0).

Receive checks (a failing message is dropped, counted under the reason, never returned):
`non_finite` (any NaN/Inf float), `out_of_range` (see the `_check_*` bounds below), `bad_layout`
(an unknown layout version / name), `incomplete` (a HIL_STATE_QUATERNION whose float channel of the
same time_usec did not arrive first).
"""
from __future__ import annotations

import math
import struct

from pymavlink.dialects.v20 import common as mavlink

from firmware_py.base.structs import (
    ActuatorCommand,
    FormationTelemetry,
    NeighbourState,
    VehicleState,
)

STATE_LAYOUT_VERSION = 1.0
NBR_LAYOUT_VERSION = 1
FORM_LAYOUT_VERSION = 1
NBR_NAME = b"NBR"
FORM_NAME = b"FORM"

MSG_HIL_STATE_QUATERNION = mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
MSG_LOCAL_POSITION_NED_COV = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED_COV
MSG_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
MSG_SERVO_OUTPUT_RAW = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
MSG_DEBUG_FLOAT_ARRAY = mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY
MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT

MODE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MODE_HIL = mavlink.MAV_MODE_FLAG_HIL_ENABLED
FLAG_LOCKSTEP = 1

# Receive bounds, with the margins that let float32 rounding and a saturating firmware through.
SURFACE_LIMIT = 1.05  # |aileron|, |elevator|, |rudder| ≤ 1 plus 5 % margin
THROTTLE_MIN, THROTTLE_MAX = -0.05, 1.05
PWM_MIN_US, PWM_MAX_US = 800, 2200
ROLL_LIMIT_RAD = math.pi + 1e-3
PITCH_LIMIT_RAD = math.pi / 2 + 1e-3
PHI_C_LIMIT_RAD = math.pi
GAMMA_C_LIMIT_RAD = math.pi / 2
AIRSPEED_MAX_M_S = 600.0

_F32 = struct.Struct("<f")
# The smallest magnitude a float32 cast rounds to infinity (2^128 − 2^103: halfway between FLT_MAX
# and 2^128, which round-half-even sends up). struct's "f" refuses a finite value at or beyond it
# (OverflowError); a C autopilot's cast to float gives ±inf.
F32_OVERFLOW = 2.0**128 - 2.0**103

# Wire-order packers (field order = pymavlink's unpacker format of each message).
_HSQ = mavlink.MAVLink_hil_state_quaternion_message.unpacker  # <Q4ffffiiihhhHHhhh
_LPNC = mavlink.MAVLink_local_position_ned_cov_message.unpacker  # <Qfffffffff45fB
_HAC = mavlink.MAVLink_hil_actuator_controls_message.unpacker  # <QQ16fB
_SOR = mavlink.MAVLink_servo_output_raw_message.unpacker  # <IHHHHHHHHBHHHHHHHH
_DFA = mavlink.MAVLink_debug_float_array_message.unpacker  # <QH10s58f
_COV_ZEROS = (0.0,) * 38
_CTRL_ZEROS = (0.0,) * 9
_SERVO_HI_ZEROS = (0,) * 8
# NBR and FORM packed without their all-zero data tails: the link trims trailing zeros from every
# payload, so the frame is the same as of the full 58-float payload (test_fastpath.py checks
# both against pymavlink's pack)
_NBR_HEAD = struct.Struct("<QH10s16f")
_FORM_HEAD = struct.Struct("<QH10s12f")
_SOR_HEAD = struct.Struct("<IHHHHHHHH")  # servo1..8; port and servo9..16 are 0
_SOR_TAIL = bytes(_SOR.size - _SOR_HEAD.size)

# the reasons a typed message is dropped (keys of Counters.dropped, with the link-level ones)
DROP_NON_FINITE = "non_finite"
DROP_OUT_OF_RANGE = "out_of_range"
DROP_BAD_LAYOUT = "bad_layout"
DROP_INCOMPLETE = "incomplete"


def f32(x: float) -> float:
    """The float32 value `x` becomes on the wire (for tests and for precision reasoning)."""
    return _F32.unpack(_F32.pack(x))[0]


def wire_f32(x: float) -> float:
    """`x` as a C cast to float puts it on the wire: ±inf beyond float32's range, else itself
    (struct then rounds it as the cast does)."""
    return math.copysign(math.inf, x) if abs(x) >= F32_OVERFLOW else x


def _clamp_int(x: float, lo: int, hi: int) -> int:
    v = int(round(x))
    return lo if v < lo else hi if v > hi else v


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# ---------------------------------------------------------------------------------------------
# encode: struct → wire payloads (fast path used by Link) and → pymavlink messages (for tools)
# ---------------------------------------------------------------------------------------------

# The state's payloads without their always-zero tails (covariance[7..44], estimator_type;
# xacc..zacc): MAVLink 2 trims trailing zeros anyway, so the frame is the same, and the packers
# have 17 / 15 fields instead of 57 / 18 (the link's per-tick send path).
_LPNC_HEAD = struct.Struct("<Q9f7f")
_HSQ_HEAD = struct.Struct("<Q4ffffiiihhhHH")
_LPNC_TAIL = bytes(_LPNC.size - _LPNC_HEAD.size)
_HSQ_TAIL = bytes(_HSQ.size - _HSQ_HEAD.size)
_I32_MIN, _I32_MAX = -2**31, 2**31 - 1
_sin, _cos = math.sin, math.cos


def state_payloads_head(s: VehicleState) -> tuple:
    """`state_payloads` without the all-zero tails (the link trims them in any case)."""
    roll, pitch, yaw = s.roll_rad, s.pitch_rad, s.yaw_rad
    cr, sr = _cos(roll / 2), _sin(roll / 2)
    cp, sp = _cos(pitch / 2), _sin(pitch / 2)
    cy, sy = _cos(yaw / 2), _sin(yaw / 2)
    vx, vy, vz, v = s.vx_m_s, s.vy_m_s, s.vz_m_s, s.airspeed_m_s
    lpnc = _LPNC_HEAD.pack(s.time_usec, s.x_m, s.y_m, -s.z_m, vx, vy, -vz, 0.0, 0.0, 0.0,
                           STATE_LAYOUT_VERSION, s.gamma_rad, v, roll, pitch, yaw, float(s.sysid))
    # min/max of round(): the same integers as _clamp_int (round of a finite float is an int)
    tas = min(max(round(v * 100.0), 0), 65535)
    hsq = _HSQ_HEAD.pack(s.time_usec,
                         cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
                         s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s,
                         min(max(round(s.lat_deg * 1e7), _I32_MIN), _I32_MAX),
                         min(max(round(s.lon_deg * 1e7), _I32_MIN), _I32_MAX),
                         min(max(round(s.alt_m * 1000.0), _I32_MIN), _I32_MAX),
                         min(max(round(vx * 100.0), -32767), 32767),
                         min(max(round(vy * 100.0), -32767), 32767),
                         min(max(round(-vz * 100.0), -32767), 32767),
                         tas, tas)
    return lpnc, hsq


def state_payloads(s: VehicleState) -> tuple:
    """(LOCAL_POSITION_NED_COV payload, HIL_STATE_QUATERNION payload), wire order, untrimmed.

    The caller has checked `s.is_finite()` (the integer fields cannot carry NaN)."""
    lpnc, hsq = state_payloads_head(s)
    return lpnc + _LPNC_TAIL, hsq + _HSQ_TAIL


def actuator_payloads(a: ActuatorCommand) -> tuple:
    """(SERVO_OUTPUT_RAW payload, HIL_ACTUATOR_CONTROLS payload), wire order.

    The servo outputs are rounded (ties to even) and held in uint16's range. The caller has
    checked that they are finite (round() of a NaN raises ValueError)."""
    pwm = list(map(round, a.pwm_us[:8]))
    if min(pwm) < 0 or max(pwm) > 65535:  # rare: clamp only then (the per-tick send path)
        pwm = [min(max(v, 0), 65535) for v in pwm]
    sor = _SOR_HEAD.pack(a.time_usec & 0xFFFFFFFF, *pwm) + _SOR_TAIL
    hac = _HAC.pack(a.time_usec, FLAG_LOCKSTEP if a.lockstep else 0,
                    a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad,
                    a.airspeed_c_m_s, *_CTRL_ZEROS, MODE_HIL | (MODE_ARMED if a.armed else 0))
    return sor, hac


def neighbour_payload(n: NeighbourState) -> bytes:
    """The NBR payload. A value float32 cannot hold (a law running away while still finite in
    float64) goes on the wire as ±inf, as a C autopilot's cast sends it, like a NaN: the
    receivers drop the message as non-finite (counted there), never the sender's tick."""
    e, f, ed, fd = n.e_m, n.ftilde_m_s, n.edot_m_s, n.ftilde_dot_m_s2
    th = n.theta_rad
    try:
        th_hi = f32(th) if math.isfinite(th) else th
        th_lo = th - th_hi if math.isfinite(th) else 0.0
        return _NBR_HEAD.pack(n.time_usec, NBR_LAYOUT_VERSION, NBR_NAME,
                              e[0], e[1], e[2], f[0], f[1], f[2], ed[0], ed[1], ed[2], fd[0],
                              fd[1], fd[2], th_hi, float(n.topology), 1.0 if n.valid else 0.0,
                              th_lo)
    except OverflowError:
        th_hi = wire_f32(th)
        th_lo = th - th_hi if math.isfinite(th_hi) else 0.0
        return _NBR_HEAD.pack(n.time_usec, NBR_LAYOUT_VERSION, NBR_NAME,
                              *map(wire_f32, (*e, *f, *ed, *fd)), th_hi, float(n.topology),
                              1.0 if n.valid else 0.0, th_lo)


def telemetry_payload(t: FormationTelemetry) -> bytes:
    """The FORM payload; a value float32 cannot hold (‖Ŵ3‖ of a running-away law) is sent as
    ±inf, as `neighbour_payload` does."""
    e, f = t.e_m, t.ftilde_m_s
    values = (e[0], e[1], e[2], f[0], f[1], f[2], t.w3_norm, t.e_h, float(t.gamma_op),
              t.ff_share, float(t.controller), 1.0 if t.failsafe else 0.0)
    try:
        return _FORM_HEAD.pack(t.time_usec, FORM_LAYOUT_VERSION, FORM_NAME, *values)
    except OverflowError:
        return _FORM_HEAD.pack(t.time_usec, FORM_LAYOUT_VERSION, FORM_NAME,
                               *map(wire_f32, values))


def _msg_from_payload(cls, payload: bytes):
    """Build the pymavlink message of `payload` (wire order) the way pymavlink's decoder does."""
    t = cls.unpacker.unpack(payload)
    values, k = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.array_lengths):  # both in wire order
        if n == 0 or isinstance(t[k], bytes):
            v = t[k]
            k += 1
        else:
            v = list(t[k:k + n])
            k += n
        values[name] = v.rstrip(b"\x00") if isinstance(v, bytes) else v
    out = [values[n] for n in cls.fieldnames]
    return cls(*out)


def encode_state(s: VehicleState) -> tuple:
    """(LOCAL_POSITION_NED_COV, HIL_STATE_QUATERNION) pymavlink messages; ValueError if
    non-finite."""
    if not s.is_finite():
        raise ValueError("VehicleState has a non-finite field")
    lpnc, hsq = state_payloads(s)
    return (_msg_from_payload(mavlink.MAVLink_local_position_ned_cov_message, lpnc),
            _msg_from_payload(mavlink.MAVLink_hil_state_quaternion_message, hsq))


def encode_actuator(a: ActuatorCommand) -> tuple:
    """(SERVO_OUTPUT_RAW, HIL_ACTUATOR_CONTROLS) pymavlink messages."""
    sor, hac = actuator_payloads(a)
    return (_msg_from_payload(mavlink.MAVLink_servo_output_raw_message, sor),
            _msg_from_payload(mavlink.MAVLink_hil_actuator_controls_message, hac))


def encode_neighbour(n: NeighbourState):
    return _msg_from_payload(mavlink.MAVLink_debug_float_array_message,
                             neighbour_payload(n).ljust(_DFA.size, b"\x00"))


def encode_telemetry(t: FormationTelemetry):
    return _msg_from_payload(mavlink.MAVLink_debug_float_array_message,
                             telemetry_payload(t).ljust(_DFA.size, b"\x00"))


# ---------------------------------------------------------------------------------------------
# decode: pymavlink message → struct, in place; returns None when fine, else a drop reason
# ---------------------------------------------------------------------------------------------

def _all_finite(values) -> bool:
    # One C-level pass: NaN and ±Inf propagate through a sum; wire values are float32 (≤ 3.4e38),
    # so a sum of ≤ 58 of them cannot overflow a float64.
    return math.isfinite(sum(values))


def decode_local_position_into(msg, s: VehicleState):
    """Fill the float channel part of `s` from LOCAL_POSITION_NED_COV."""
    c = msg.covariance
    if c[0] != STATE_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    if not (_all_finite((msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)) and _all_finite(c[1:7])):
        return DROP_NON_FINITE
    if not (0.0 <= c[2] <= AIRSPEED_MAX_M_S and abs(c[3]) <= ROLL_LIMIT_RAD
            and abs(c[4]) <= PITCH_LIMIT_RAD and abs(c[1]) <= PITCH_LIMIT_RAD
            and 0.0 <= c[6] <= 255.0 and c[6] == int(c[6])):
        return DROP_OUT_OF_RANGE
    s.time_usec = msg.time_usec
    s.sysid = int(c[6])
    s.x_m = msg.x
    s.y_m = msg.y
    s.z_m = -msg.z
    s.vx_m_s = msg.vx
    s.vy_m_s = msg.vy
    s.vz_m_s = -msg.vz
    s.gamma_rad = c[1]
    s.airspeed_m_s = c[2]
    s.roll_rad = c[3]
    s.pitch_rad = c[4]
    s.yaw_rad = c[5]
    return None


def decode_hil_state_into(msg, s: VehicleState):
    """Fill the rest of `s` from HIL_STATE_QUATERNION (the float channel must be in `s` already)."""
    q = msg.attitude_quaternion
    if not (_all_finite(q) and _all_finite((msg.rollspeed, msg.pitchspeed, msg.yawspeed))):
        return DROP_NON_FINITE
    qn = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    if not (abs(qn - 1.0) < 1e-3 and abs(msg.lat) <= 900000000 and abs(msg.lon) <= 1800000000):
        return DROP_OUT_OF_RANGE
    if msg.time_usec != s.time_usec:
        return DROP_INCOMPLETE
    s.rollspeed_rad_s = msg.rollspeed
    s.pitchspeed_rad_s = msg.pitchspeed
    s.yawspeed_rad_s = msg.yawspeed
    s.lat_deg = msg.lat * 1e-7
    s.lon_deg = msg.lon * 1e-7
    s.alt_m = msg.alt * 1e-3
    return None


def decode_servo_into(msg, a: ActuatorCommand):
    p = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw,
         msg.servo5_raw, msg.servo6_raw, msg.servo7_raw, msg.servo8_raw)
    for v in p:
        if v < PWM_MIN_US or v > PWM_MAX_US:
            return DROP_OUT_OF_RANGE
    pw = a.pwm_us
    for i in range(8):
        pw[i] = p[i]
    return None


def _actuator_in_range(c) -> bool:
    """controls[0..6] (finite) within the receive bounds: surfaces, throttle, φ_c, γ_c, V_c."""
    return (abs(c[0]) <= SURFACE_LIMIT and abs(c[1]) <= SURFACE_LIMIT
            and THROTTLE_MIN <= c[2] <= THROTTLE_MAX and abs(c[3]) <= SURFACE_LIMIT
            and abs(c[4]) <= PHI_C_LIMIT_RAD and abs(c[5]) <= GAMMA_C_LIMIT_RAD
            and 0.0 <= c[6] <= AIRSPEED_MAX_M_S)


def decode_actuator_into(msg, a: ActuatorCommand):
    c = msg.controls
    if not _all_finite(c[:7]):
        return DROP_NON_FINITE
    if not _actuator_in_range(c):
        return DROP_OUT_OF_RANGE
    a.sysid = msg.get_srcSystem()
    a.time_usec = msg.time_usec
    a.lockstep = bool(msg.flags & FLAG_LOCKSTEP)
    a.armed = bool(msg.mode & MODE_ARMED)
    a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad = c[:6]
    a.airspeed_c_m_s = c[6]
    return None


def decode_neighbour_into(msg, n: NeighbourState):
    d = msg.data
    if msg.array_id != NBR_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    if not _all_finite(d[:16]):
        return DROP_NON_FINITE
    topo, valid = d[13], d[14]
    if not (0.0 <= topo <= 255.0 and topo == int(topo) and (valid == 0.0 or valid == 1.0)):
        return DROP_OUT_OF_RANGE
    n.sysid = msg.get_srcSystem()
    n.time_usec = msg.time_usec
    e, f, ed, fd = n.e_m, n.ftilde_m_s, n.edot_m_s, n.ftilde_dot_m_s2
    e[0], e[1], e[2] = d[0], d[1], d[2]
    f[0], f[1], f[2] = d[3], d[4], d[5]
    ed[0], ed[1], ed[2] = d[6], d[7], d[8]
    fd[0], fd[1], fd[2] = d[9], d[10], d[11]
    n.theta_rad = d[12] + d[15]
    n.topology = int(topo)
    n.valid = valid == 1.0
    return None


def decode_telemetry_into(msg, t: FormationTelemetry):
    d = msg.data
    if msg.array_id != FORM_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    if not _all_finite(d[:12]):
        return DROP_NON_FINITE
    g, ctl, fs = d[8], d[10], d[11]
    if not (g >= 0.0 and g == int(g) and ctl in (0.0, 1.0, 2.0) and fs in (0.0, 1.0)
            and d[6] >= 0.0):
        return DROP_OUT_OF_RANGE
    t.sysid = msg.get_srcSystem()
    t.time_usec = msg.time_usec
    e, f = t.e_m, t.ftilde_m_s
    e[0], e[1], e[2] = d[0], d[1], d[2]
    f[0], f[1], f[2] = d[3], d[4], d[5]
    t.w3_norm, t.e_h = d[6], d[7]
    t.gamma_op = int(g)
    t.ff_share = d[9]
    t.controller = int(ctl)
    t.failsafe = fs == 1.0
    return None


def decode_into(msg, struct_obj):
    """Checked public entry: fill `struct_obj` from `msg`; returns None or the drop reason.

    VehicleState needs both messages, LOCAL_POSITION_NED_COV first; SERVO_OUTPUT_RAW fills only the
    PWM of an ActuatorCommand and HIL_ACTUATOR_CONTROLS the rest."""
    mid = msg.get_msgId()
    if isinstance(struct_obj, VehicleState):
        if mid == MSG_LOCAL_POSITION_NED_COV:
            return decode_local_position_into(msg, struct_obj)
        if mid == MSG_HIL_STATE_QUATERNION:
            return decode_hil_state_into(msg, struct_obj)
    elif isinstance(struct_obj, ActuatorCommand):
        if mid == MSG_HIL_ACTUATOR_CONTROLS:
            return decode_actuator_into(msg, struct_obj)
        if mid == MSG_SERVO_OUTPUT_RAW:
            return decode_servo_into(msg, struct_obj)
    elif mid == MSG_DEBUG_FLOAT_ARRAY:
        if isinstance(struct_obj, NeighbourState) and msg.name == "NBR":
            return decode_neighbour_into(msg, struct_obj)
        if isinstance(struct_obj, FormationTelemetry) and msg.name == "FORM":
            return decode_telemetry_into(msg, struct_obj)
    raise TypeError(f"no translation of {msg.get_type()} into {type(struct_obj).__name__}")


# ---------------------------------------------------------------------------------------------
# fast decode: the per-tick messages straight from their unpacked wire tuple (no pymavlink
# message object). Same checks, same order, same results as the message-based functions above
# (hil_tests/unit/test_bridge_fastpath.py compares both over random fields).
# ---------------------------------------------------------------------------------------------

# wire tuple layouts (pymavlink's unpacker format of each message; see the packers above)
#   LOCAL_POSITION_NED_COV: time_usec, x, y, z, vx, vy, vz, ax, ay, az, covariance[45], est_type
#   HIL_STATE_QUATERNION:   time_usec, q[4], rollspeed, pitchspeed, yawspeed, lat, lon, alt, ...
#   HIL_ACTUATOR_CONTROLS:  time_usec, flags, controls[16], mode
#   SERVO_OUTPUT_RAW:       time_usec, servo1..8, port, servo9..16
#   DEBUG_FLOAT_ARRAY:      time_usec, array_id, name (10 bytes), data[58]
_isfinite = math.isfinite


def decode_local_position_t(t, s: VehicleState):
    if t[10] != STATE_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    if not (_isfinite(sum(t[1:7])) and _isfinite(sum(t[11:17]))):
        return DROP_NON_FINITE
    sid = t[16]
    if not (0.0 <= t[12] <= AIRSPEED_MAX_M_S and abs(t[13]) <= ROLL_LIMIT_RAD
            and abs(t[14]) <= PITCH_LIMIT_RAD and abs(t[11]) <= PITCH_LIMIT_RAD
            and 0.0 <= sid <= 255.0 and sid == int(sid)):
        return DROP_OUT_OF_RANGE
    (s.time_usec, s.x_m, s.y_m, z, s.vx_m_s, s.vy_m_s, vz) = t[:7]
    s.z_m = -z
    s.vz_m_s = -vz
    s.sysid = int(sid)
    s.gamma_rad, s.airspeed_m_s, s.roll_rad, s.pitch_rad, s.yaw_rad = t[11:16]
    return None


def decode_hil_state_t(t, s: VehicleState):
    if not (_isfinite(sum(t[1:5])) and _isfinite(sum(t[5:8]))):
        return DROP_NON_FINITE
    qn = t[1] * t[1] + t[2] * t[2] + t[3] * t[3] + t[4] * t[4]
    if not (abs(qn - 1.0) < 1e-3 and abs(t[8]) <= 900000000 and abs(t[9]) <= 1800000000):
        return DROP_OUT_OF_RANGE
    if t[0] != s.time_usec:
        return DROP_INCOMPLETE
    s.rollspeed_rad_s, s.pitchspeed_rad_s, s.yawspeed_rad_s = t[5:8]
    s.lat_deg = t[8] * 1e-7
    s.lon_deg = t[9] * 1e-7
    s.alt_m = t[10] * 1e-3
    return None


def decode_servo_t(t, a: ActuatorCommand):
    p = t[1:9]
    if min(p) < PWM_MIN_US or max(p) > PWM_MAX_US:
        return DROP_OUT_OF_RANGE
    a.pwm_us[:] = p
    return None


def decode_actuator_t(t, sysid: int, a: ActuatorCommand):
    c = t[2:9]
    if not _isfinite(sum(c)):
        return DROP_NON_FINITE
    if not _actuator_in_range(c):
        return DROP_OUT_OF_RANGE
    a.sysid = sysid
    a.time_usec = t[0]
    a.lockstep = bool(t[1] & FLAG_LOCKSTEP)
    a.armed = bool(t[18] & MODE_ARMED)
    a.aileron, a.elevator, a.throttle, a.rudder, a.phi_c_rad, a.gamma_c_rad, \
        a.airspeed_c_m_s = c
    return None


def neighbour_refusal(t):
    """Why an NBR payload (its wire tuple) is refused (a DROP_* reason), or None: accepted."""
    if t[1] != NBR_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    if not _isfinite(sum(t[3:19])):
        return DROP_NON_FINITE
    topo, valid = t[16], t[17]
    if not (0.0 <= topo <= 255.0 and topo == int(topo) and (valid == 0.0 or valid == 1.0)):
        return DROP_OUT_OF_RANGE
    return None


def decode_neighbour_t(t, sysid: int, n: NeighbourState):
    why = neighbour_refusal(t)
    if why is not None:
        return why
    topo, valid = t[16], t[17]
    n.sysid = sysid
    n.time_usec = t[0]
    n.e_m[:] = t[3:6]
    n.ftilde_m_s[:] = t[6:9]
    n.edot_m_s[:] = t[9:12]
    n.ftilde_dot_m_s2[:] = t[12:15]
    n.theta_rad = t[15] + t[18]
    n.topology = int(topo)
    n.valid = valid == 1.0
    return None


def decode_telemetry_t(t, sysid: int, tel: FormationTelemetry):
    if t[1] != FORM_LAYOUT_VERSION:
        return DROP_BAD_LAYOUT
    d = t[3:15]
    if not _isfinite(sum(d)):
        return DROP_NON_FINITE
    g, ctl, fs = d[8], d[10], d[11]
    if not (g >= 0.0 and g == int(g) and ctl in (0.0, 1.0, 2.0) and fs in (0.0, 1.0)
            and d[6] >= 0.0):
        return DROP_OUT_OF_RANGE
    tel.sysid = sysid
    tel.time_usec = t[0]
    tel.e_m[:] = d[0:3]
    tel.ftilde_m_s[:] = d[3:6]
    tel.w3_norm, tel.e_h = d[6], d[7]
    tel.gamma_op = int(g)
    tel.ff_share = d[9]
    tel.controller = int(ctl)
    tel.failsafe = fs == 1.0
    return None
