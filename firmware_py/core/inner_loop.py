"""Inner attitude/airspeed loop: the formation law's roll and flight-path commands to surfaces.

The formation law (model (1)) commands a roll angle φ_c and a flight-path angle γ_c and assumes a
held airspeed V. A 6-DoF aircraft needs four surfaces for that:

    aileron  = kp_φ eφ + ∫ki_φ eφ − kd_φ p                  roll-angle hold   (eφ = φ_c − φ)
    elevator = trim + kp_γ eγ + ∫ki_γ eγ − kd_γ q + ff (1/cosφ − 1)
                                                            flight-path hold  (eγ = γ_c − γ)
    throttle = trim + ff_γ (γ_c − γ_trim) + kp_V eV + ∫ki_V eV
                                                            airspeed hold     (eV = V_ref − V)
               (trim: the throttle that trims the aircraft at V_ref on the flight path γ_trim,
               the vehicle's initial γ; ff_γ: the extra throttle per rad of climb)
    rudder   = −k_r r_hp + k_ar · aileron                   yaw damper (washed-out yaw rate r_hp)
                                                            plus aileron-rudder interconnect

The energy hold (`tecs_speed_1_s` = k_V > 0; 0, every scenario's default, is the PI above): the
split of TECS (total energy control), in flight-path units. With V̇_c = k_V eV and V̇ the inertial
acceleration along the flight path (the ground velocity differenced, low-passed at 0.1 s):

    elevator: eγ above replaced by the balance   eγ − (V̇_c − V̇)/g
    throttle: eV above replaced by the total     eV + (g eγ − V̇)/k_V   (= (g/k_V)(eγ + (V̇_c − V̇)/g))

so a speed error is first flown off by pitch, which has no engine lag, while the throttle holds the
total energy; with eγ = 0 and V̇ = 0 the throttle's law is the PI's, so its gains keep their
meaning. On the J3Cub the PI overshoots a speed step by 60 %, this by 2–4 % at k_V 1–2; flown
through the stack it trades the along-track error for altitude error, which is why it is off
(docs/controller.md, "The energy hold, flown").

Sign conventions (normalised outputs, what `ActuatorCommand` carries): aileron +1 rolls right,
elevator +1 pitches the nose up, rudder +1 yaws the nose right, throttle in [0, 1]. The simulator
maps these to its aircraft (JSBSim's `fcs/elevator-cmd-norm` is + nose down, so it negates).

Command prefilter: φ_c and γ_c first pass a first-order low-pass of time constant
`command_filter_s` (0.1 s: 10 rad/s, far above the formation law's 0.2–0.6 rad/s loops). On the
JSBSim flights the law's commands carry tick-to-tick noise (the white-noise part of the (64)
gust moves V and γ every 2 ms); a high-gain roll loop would turn it into bang-bang aileron. The
tracking errors e_phi, e_gamma are taken against the filtered commands, which are what the
loop is asked to follow.

Anti-windup: each integrator's contribution is clamped to ±`integrator_limit`, and an integrator
does not integrate while its output is saturated in the direction the error would push it
(conditional integration); a non-finite integrator keeps its last value.

PWM as a Pixhawk emits for a plane (ArduPlane/PX4 channel order): ch1 aileron, ch2 elevator,
ch3 throttle, ch4 rudder; surfaces 1500 ± 500 µs, throttle 1000..2000 µs; ch5–8 at 1500 µs.

For the kinematic backend `passthrough=True`: φ_c and γ_c go straight out and the surfaces idle.

Compiled core: `inner_step` (numba, nopython, cached) is the one source of the four holds above,
on fixed-size blocks allocated once per loop: P (the gains of GAIN_FIELDS, then the reference
airspeed, the γ limit and γ_trim), S (integrators, washout, prefilter) and O (surfaces, errors,
PWM). The gains and states are properties over those slots, so `set_gain` and every attribute
read work as before. `update` allocates nothing that survives the call.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from .blocks import FSlot, guard_cache

PWM_MIN_US = 1000
PWM_MAX_US = 2000
PWM_MID_US = 1500
N_PWM = 8


@njit(cache=True)
def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class InnerLoopOutput:
    """Preallocated result of one inner-loop update."""

    __slots__ = ("aileron", "elevator", "throttle", "rudder", "phi_c_rad", "gamma_c_rad",
                 "pwm_us", "e_phi_rad", "e_gamma_rad", "e_airspeed_m_s")

    def __init__(self) -> None:
        self.aileron = 0.0
        self.elevator = 0.0
        self.throttle = 0.0
        self.rudder = 0.0
        self.phi_c_rad = 0.0
        self.gamma_c_rad = 0.0
        self.pwm_us = [PWM_MID_US, PWM_MID_US, PWM_MIN_US, PWM_MID_US,
                       PWM_MID_US, PWM_MID_US, PWM_MID_US, PWM_MID_US]
        self.e_phi_rad = 0.0
        self.e_gamma_rad = 0.0
        self.e_airspeed_m_s = 0.0


@njit(cache=True)
def surface_pwm_us(x: float) -> int:
    """Normalised surface in [-1, 1] → 1000..2000 µs (1500 centre); ties to even, as round()."""
    return int(np.rint(PWM_MID_US + 500.0 * _clamp(x, -1.0, 1.0)))


@njit(cache=True)
def throttle_pwm_us(x: float) -> int:
    """Throttle in [0, 1] → 1000..2000 µs."""
    return int(np.rint(PWM_MIN_US + 1000.0 * _clamp(x, 0.0, 1.0)))


# Block layouts: P = GAIN_FIELDS in order (InnerLoop.GAIN_FIELDS), then these; S; O.
(IL_ROLL_KP, IL_ROLL_KI, IL_ROLL_KD, IL_PITCH_KP, IL_PITCH_KI, IL_PITCH_KD, IL_TURN_PITCH_FF,
 IL_THROTTLE_GAMMA_FF, IL_SPEED_KP, IL_SPEED_KI, IL_YAW_DAMPER_K, IL_YAW_WASHOUT_S,
 IL_AILERON_RUDDER, IL_INTEGRATOR_LIMIT, IL_THROTTLE_TRIM, IL_ELEVATOR_TRIM,
 IL_ALTITUDE_HOLD_1_S, IL_COMMAND_FILTER_S, IL_TECS_SPEED_1_S, IL_AIRSPEED_REF, IL_GAMMA_MAX,
 IL_GAMMA_TRIM) = range(22)
IL_NP = 22
(S_ROLL_INT, S_PITCH_INT, S_SPEED_INT, S_YAW_LP, S_PHI_F, S_PHI_F_SET, S_GAMMA_F, S_VX, S_VY,
 S_VZ, S_V_SET, S_ACCEL_F) = range(12)
IL_NS = 12
G_M_S2 = 9.80665  # standard gravity: the energy rates' V̇/g
ACCEL_FILTER_S = 0.1  # low-pass of the differenced ground velocity (the energy hold's V̇)
(O_AIL, O_ELEV, O_THR, O_RUD, O_E_PHI, O_E_GAMMA, O_E_V, O_PWM0, O_PWM1, O_PWM2,
 O_PWM3) = range(11)
IL_NO = 11


@njit(cache=True)
def _track_accel(S, dt_s, gamma, yaw, vx, vy, vz) -> None:
    """V̇ into S[S_ACCEL_F]: the inertial acceleration along the flight path, the ground velocity
    differenced tick to tick and low-passed (as an autopilot takes it from its accelerometers: a
    gust moves the airspeed, not this). Run in both holds, so that the energy hold starts warm."""
    if S[S_V_SET] != 0.0 and dt_s > 0.0:
        cg = math.cos(gamma)
        a = ((vx - S[S_VX]) * cg * math.cos(yaw) + (vy - S[S_VY]) * cg * math.sin(yaw)
             + (vz - S[S_VZ]) * math.sin(gamma)) / dt_s
        S[S_ACCEL_F] += (a - S[S_ACCEL_F]) * (dt_s / (ACCEL_FILTER_S + dt_s))
    S[S_VX] = vx
    S[S_VY] = vy
    S[S_VZ] = vz
    S[S_V_SET] = 1.0


@njit(cache=True)
def inner_step(P, S, O, dt_us, phi_c_rad, gamma_c_rad, phi, gamma, p, q, r, v, vx, vy, vz, yaw,
               integrate):
    """One step of the four holds (module docstring) into O; 1 (nothing changed) when an input
    is not finite, else 0. vx, vy, vz: the ground velocity (m/s, z up), yaw (rad): the energy
    hold's V̇."""
    if not (math.isfinite(phi_c_rad) and math.isfinite(gamma_c_rad) and math.isfinite(phi)
            and math.isfinite(gamma) and math.isfinite(p) and math.isfinite(q)
            and math.isfinite(r) and math.isfinite(v) and math.isfinite(vx)
            and math.isfinite(vy) and math.isfinite(vz) and math.isfinite(yaw)):
        return 1
    dt_s = dt_us * 1e-6
    lim = P[IL_INTEGRATOR_LIMIT]

    _track_accel(S, dt_s, gamma, yaw, vx, vy, vz)
    kv = P[IL_TECS_SPEED_1_S]
    e_v = P[IL_AIRSPEED_REF] - v

    # Command prefilter.
    if S[S_PHI_F_SET] == 0.0:
        S[S_PHI_F] = phi_c_rad
        S[S_GAMMA_F] = gamma_c_rad
        S[S_PHI_F_SET] = 1.0
    tau = P[IL_COMMAND_FILTER_S]
    if tau > 0.0:
        k = dt_s / (tau + dt_s)
        S[S_PHI_F] += (phi_c_rad - S[S_PHI_F]) * k
        S[S_GAMMA_F] += (gamma_c_rad - S[S_GAMMA_F]) * k
    else:
        S[S_PHI_F] = phi_c_rad
        S[S_GAMMA_F] = gamma_c_rad
    phi_c_rad = S[S_PHI_F]
    gamma_c_rad = S[S_GAMMA_F]

    # Roll-angle hold.
    e_phi = phi_c_rad - phi
    a_raw = P[IL_ROLL_KP] * e_phi + S[S_ROLL_INT] - P[IL_ROLL_KD] * p
    ail = _clamp(a_raw, -1.0, 1.0)
    if integrate and not ((a_raw >= 1.0 and e_phi > 0.0) or (a_raw <= -1.0 and e_phi < 0.0)):
        S[S_ROLL_INT] = _clamp(S[S_ROLL_INT] + P[IL_ROLL_KI] * e_phi * dt_s, -lim, lim)

    # Flight-path hold; the 1/cosφ − 1 term is the extra lift a banked turn needs.
    # The energy hold (kv > 0, TECS's split): the elevator holds the balance of flight path and
    # speed, eγ − (V̇_c − V̇)/g with V̇_c = kv eV, so that a speed error is first flown off by
    # pitch, which has no engine lag; the throttle (below) holds the total energy rate.
    e_gamma = gamma_c_rad - gamma
    e_pitch = e_gamma - (kv * e_v - S[S_ACCEL_F]) / G_M_S2 if kv > 0.0 else e_gamma
    c = math.cos(phi)
    turn = (1.0 / c - 1.0) if c > 0.2 else 4.0
    e_raw = (P[IL_ELEVATOR_TRIM] + P[IL_PITCH_KP] * e_pitch + S[S_PITCH_INT]
             - P[IL_PITCH_KD] * q + P[IL_TURN_PITCH_FF] * turn)
    elev = _clamp(e_raw, -1.0, 1.0)
    if integrate and not ((e_raw >= 1.0 and e_pitch > 0.0) or (e_raw <= -1.0 and e_pitch < 0.0)):
        S[S_PITCH_INT] = _clamp(S[S_PITCH_INT] + P[IL_PITCH_KI] * e_pitch * dt_s, -lim, lim)

    # Airspeed hold; with the energy hold, on the total energy rate error (eγ + (V̇_c − V̇)/g)
    # in m/s of speed, eV + (g eγ − V̇)/kv: the PI gains keep their meaning for a speed error.
    e_t = e_v + (G_M_S2 * e_gamma - S[S_ACCEL_F]) / kv if kv > 0.0 else e_v
    t_raw = (P[IL_THROTTLE_TRIM] + P[IL_THROTTLE_GAMMA_FF] * (gamma_c_rad - P[IL_GAMMA_TRIM])
             + P[IL_SPEED_KP] * e_t + S[S_SPEED_INT])
    thr = _clamp(t_raw, 0.0, 1.0)
    if integrate and not ((t_raw >= 1.0 and e_t > 0.0) or (t_raw <= 0.0 and e_t < 0.0)):
        S[S_SPEED_INT] = _clamp(S[S_SPEED_INT] + P[IL_SPEED_KI] * e_t * dt_s, -lim, lim)

    # Yaw damper: wash out the steady turn rate (a coordinated turn has r ≠ 0) and damp the
    # rest; the aileron-rudder interconnect counters adverse yaw.
    tau = P[IL_YAW_WASHOUT_S]
    if tau > 0.0:
        S[S_YAW_LP] += (r - S[S_YAW_LP]) * (dt_s / (tau + dt_s))
    r_hp = r - S[S_YAW_LP]
    rud = _clamp(-P[IL_YAW_DAMPER_K] * r_hp + P[IL_AILERON_RUDDER] * ail, -1.0, 1.0)

    O[O_AIL] = ail
    O[O_ELEV] = elev
    O[O_THR] = thr
    O[O_RUD] = rud
    O[O_E_PHI] = e_phi
    O[O_E_GAMMA] = e_gamma
    O[O_E_V] = e_v
    O[O_PWM0] = surface_pwm_us(ail)
    O[O_PWM1] = surface_pwm_us(elev)
    O[O_PWM2] = throttle_pwm_us(thr)
    O[O_PWM3] = surface_pwm_us(rud)
    return 0


def _PSlot(idx: int, block: str = "P") -> FSlot:
    """A float property over slot `idx` of the loop's block `block` (P or S)."""
    return FSlot(idx, block)


class _PhiFSlot:
    """phi_f_rad: None until the first command (S_PHI_F_SET)."""

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return float(obj.S[S_PHI_F]) if obj.S[S_PHI_F_SET] else None

    def __set__(self, obj, value):
        if value is None:
            obj.S[S_PHI_F_SET] = 0.0
            obj.S[S_PHI_F] = 0.0
        else:
            obj.S[S_PHI_F_SET] = 1.0
            obj.S[S_PHI_F] = value


class InnerLoop:
    """Roll, flight-path and airspeed hold for one aircraft.

    `inner_loop_section` is the scenario's `[inner_loop]` (a `Section` or a mapping with the same
    fields); `airspeed_ref_m_s` the held airspeed V of model (1).
    """

    # Gains read from the scenario section (and, by the firmware, from its parameter table).
    GAIN_FIELDS = ("roll_kp", "roll_ki", "roll_kd", "pitch_kp", "pitch_ki", "pitch_kd",
                   "turn_pitch_ff", "throttle_gamma_ff", "speed_kp", "speed_ki", "yaw_damper_k",
                   "yaw_washout_s",
                   "aileron_rudder", "integrator_limit", "throttle_trim", "elevator_trim",
                   "altitude_hold_1_s", "command_filter_s", "tecs_speed_1_s")

    def __init__(self, inner_loop_section: Any, airspeed_ref_m_s: float,
                 passthrough: bool = False, gamma_max_rad: float = 0.5236,
                 gamma_trim_rad: float = 0.0) -> None:
        self.P = np.zeros(IL_NP)  # gains and references (compiled block, module docstring)
        self.S = np.zeros(IL_NS)  # states
        self.O = np.zeros(IL_NO)  # outputs of the last good step
        # A checked scenario section carries every gain (the schema fills in its defaults); a
        # plain dict (unit tests) must name them all: no second set of defaults here.
        get = (inner_loop_section.get if isinstance(inner_loop_section, dict)
               else lambda k: getattr(inner_loop_section, k))
        for name in self.GAIN_FIELDS:
            value = get(name)
            if value is None:
                raise ValueError(f"inner_loop: missing gain {name!r}")
            setattr(self, name, float(value))
        self.airspeed_ref_m_s = float(airspeed_ref_m_s)
        self.passthrough = bool(passthrough)
        self.gamma_max_rad = float(gamma_max_rad)
        self.gamma_trim_rad = float(gamma_trim_rad)
        self.rejected_inputs = 0
        self.reset()

    @classmethod
    def of_vehicle(cls, scenario: Any, index: int) -> "InnerLoop":
        """Vehicle `index`'s inner loop as its firmware starts it: the scenario's gains and γ
        limit, the vehicle's trim airspeed and flight-path angle; a passthrough of φ_c and γ_c
        unless the scenario flies JSBSim (the kinematic model takes the commands themselves)."""
        vehicle = scenario.vehicles[index]
        return cls(scenario.inner_loop, vehicle.airspeed_m_s,
                   passthrough=scenario.scenario.backend != "jsbsim",
                   gamma_max_rad=scenario.limits.gamma_max_rad, gamma_trim_rad=vehicle.gamma_rad)

    def reset(self) -> None:
        self.roll_int = 0.0  # integrator contributions, normalised surface units
        self.pitch_int = 0.0
        self.speed_int = 0.0
        self.yaw_lp_rad_s = 0.0  # low-passed yaw rate (the washout's memory)
        self.phi_f_rad = None  # prefiltered commands (None: start at the first command)
        self.gamma_f_rad = 0.0
        self.S[S_VX:S_ACCEL_F + 1] = 0.0  # V̇'s last velocity and filter: set on the next step

    def set_gain(self, name: str, value: float) -> None:
        """Change one gain by its schema name (tests and tools; the firmware uses apply_params)."""
        if name not in self.GAIN_FIELDS:
            raise KeyError(name)
        setattr(self, name, float(value))

    def apply_params(self, p) -> None:
        """Take the inner loop's MAVLink parameters (a `core.params.ParamValues`), between ticks:
        the one way a tuning reaches it in the firmware. Idempotent."""
        self.roll_kp = float(p.IL_ROLL_KP)
        self.roll_ki = float(p.IL_ROLL_KI)
        self.roll_kd = float(p.IL_ROLL_KD)
        self.pitch_kp = float(p.IL_PITCH_KP)
        self.pitch_ki = float(p.IL_PITCH_KI)
        self.pitch_kd = float(p.IL_PITCH_KD)
        self.turn_pitch_ff = float(p.IL_PITCH_FF)
        self.throttle_gamma_ff = float(p.IL_THR_GFF)
        self.speed_kp = float(p.IL_SPD_KP)
        self.speed_ki = float(p.IL_SPD_KI)
        self.yaw_damper_k = float(p.IL_YAW_K)
        self.yaw_washout_s = float(p.IL_YAW_WO)
        self.aileron_rudder = float(p.IL_AIL_RUD)
        self.integrator_limit = float(p.IL_INT_LIM)
        self.throttle_trim = float(p.IL_THR_TRIM)
        self.elevator_trim = float(p.IL_ELEV_TRIM)
        self.altitude_hold_1_s = float(p.IL_ALT_K)
        self.command_filter_s = float(p.IL_CMD_TAU)
        self.tecs_speed_1_s = float(p.IL_TECS_KV)
        self.gamma_max_rad = float(p.LIM_GAMMA_MAX)

    def hold_altitude_gamma(self, z_hold_m: float, z_m: float) -> float:
        """γ command that returns to `z_hold_m` with time constant 1/altitude_hold_1_s
        (failsafe)."""
        v = self.airspeed_ref_m_s if self.airspeed_ref_m_s > 1.0 else 1.0
        s = self.altitude_hold_1_s * (z_hold_m - z_m) / v
        g = self.gamma_max_rad
        return _clamp(s, -g, g)

    def update(self, dt_us: int, phi_c_rad: float, gamma_c_rad: float, state: Any,
               out: InnerLoopOutput, integrate: bool = True) -> int:
        """One step. `state` has roll_rad, pitch_rad, gamma_rad, rollspeed_rad_s,
        pitchspeed_rad_s, yawspeed_rad_s, airspeed_m_s, vx_m_s, vy_m_s, vz_m_s, yaw_rad (a
        `VehicleState`). Returns 0, or 1 when an
        input was not finite (outputs then keep their last values; counted in `rejected_inputs`).
        `integrate=False` freezes the integrators (failsafe on a stale state)."""
        out.phi_c_rad = phi_c_rad
        out.gamma_c_rad = gamma_c_rad
        if self.passthrough:
            return 0
        rc = inner_step(self.P, self.S, self.O, dt_us, phi_c_rad, gamma_c_rad, state.roll_rad,
                        state.gamma_rad, state.rollspeed_rad_s, state.pitchspeed_rad_s,
                        state.yawspeed_rad_s, state.airspeed_m_s, state.vx_m_s, state.vy_m_s,
                        state.vz_m_s, state.yaw_rad, integrate)
        if rc:
            self.rejected_inputs += 1
            return 1
        o = self.O.tolist()  # Python floats, as float(self.O[k]): one call, no numpy scalars
        out.aileron = o[O_AIL]
        out.elevator = o[O_ELEV]
        out.throttle = o[O_THR]
        out.rudder = o[O_RUD]
        out.e_phi_rad = o[O_E_PHI]
        out.e_gamma_rad = o[O_E_GAMMA]
        out.e_airspeed_m_s = o[O_E_V]
        pwm = out.pwm_us
        pwm[0] = int(o[O_PWM0])
        pwm[1] = int(o[O_PWM1])
        pwm[2] = int(o[O_PWM2])
        pwm[3] = int(o[O_PWM3])
        return 0


# The gains, references and states as properties over the blocks (one slot each).
for _k, _name in enumerate(InnerLoop.GAIN_FIELDS):
    setattr(InnerLoop, _name, _PSlot(_k))
InnerLoop.airspeed_ref_m_s = _PSlot(IL_AIRSPEED_REF)
InnerLoop.gamma_max_rad = _PSlot(IL_GAMMA_MAX)
InnerLoop.gamma_trim_rad = _PSlot(IL_GAMMA_TRIM)
InnerLoop.roll_int = _PSlot(S_ROLL_INT, "S")
InnerLoop.pitch_int = _PSlot(S_PITCH_INT, "S")
InnerLoop.speed_int = _PSlot(S_SPEED_INT, "S")
InnerLoop.yaw_lp_rad_s = _PSlot(S_YAW_LP, "S")
InnerLoop.phi_f_rad = _PhiFSlot()
InnerLoop.gamma_f_rad = _PSlot(S_GAMMA_F, "S")
InnerLoop.accel_m_s2 = _PSlot(S_ACCEL_F, "S")  # V̇ along the flight path (_track_accel)
assert InnerLoop.GAIN_FIELDS[IL_COMMAND_FILTER_S] == "command_filter_s"
assert InnerLoop.GAIN_FIELDS[IL_TECS_SPEED_1_S] == "tecs_speed_1_s"
assert InnerLoop.GAIN_FIELDS[IL_ROLL_KP] == "roll_kp" and len(InnerLoop.GAIN_FIELDS) == 19

guard_cache(__file__, _clamp, surface_pwm_us, throttle_pwm_us, _track_accel, inner_step)
