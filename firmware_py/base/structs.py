"""The project's own fixed message structs: what crosses a process boundary, in SI units.

These are plain slotted classes with no pymavlink in them, so that `firmware_py` and `sitl` can use
them without importing pymavlink. `mavlink_bridge.codec` translates them to and from MAVLink 2
messages (common dialect) in one place. A struct is allocated once by its owner and filled in place
every tick (`codec.decode_into`), so the loop makes no new struct per message.

Frames (see docs/decisions.md, "Frames"): the paper's frame is x north, y east, z up (altitude),
heading ψ from north, clockwise positive, flight-path angle γ positive climbing. It is local NED
with z negated, about the scenario's origin (lat, lon, alt). Body rates are FRD (roll, pitch, yaw).
"""
from __future__ import annotations

import math
import operator

# Number of floats a NeighbourState carries (the DEBUG_FLOAT_ARRAY layout, see codec.py).
NEIGHBOUR_FLOATS = 16


class VehicleState:
    """Simulator → firmware: one vehicle's state at `time_usec` (HIL_STATE_QUATERNION + float
    channel)."""

    __slots__ = (
        "sysid", "time_usec",
        "x_m", "y_m", "z_m",  # paper frame: north, east, up
        "vx_m_s", "vy_m_s", "vz_m_s",  # ground velocity, paper frame
        "roll_rad", "pitch_rad", "yaw_rad",  # Euler angles; yaw = heading ψ
        "gamma_rad",  # flight-path angle γ (air-relative for the kinematic model)
        "rollspeed_rad_s", "pitchspeed_rad_s", "yawspeed_rad_s",  # body FRD rates
        "airspeed_m_s",  # true airspeed V
        "lat_deg", "lon_deg", "alt_m",  # geodetic, for GCS messages
    )

    def __init__(self, sysid: int = 0) -> None:
        self.sysid = sysid
        self.time_usec = 0
        for name in self.__slots__[2:]:
            setattr(self, name, 0.0)

    def is_finite(self) -> bool:
        return all(map(math.isfinite, _VS_FLOATS(self)))

    def copy_from(self, other: "VehicleState") -> None:
        # one attrgetter call and one unpacking (no generator, no getattr/setattr per field);
        # the targets are __slots__ in order (checked below the class)
        (self.sysid, self.time_usec, self.x_m, self.y_m, self.z_m,
         self.vx_m_s, self.vy_m_s, self.vz_m_s, self.roll_rad, self.pitch_rad, self.yaw_rad,
         self.gamma_rad, self.rollspeed_rad_s, self.pitchspeed_rad_s, self.yawspeed_rad_s,
         self.airspeed_m_s, self.lat_deg, self.lon_deg, self.alt_m) = _VS_ALL(other)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, VehicleState) and all(
            getattr(self, n) == getattr(other, n) for n in self.__slots__)

    def __repr__(self) -> str:
        return ("VehicleState(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__)
                + ")")


_VS_ALL = operator.attrgetter(*VehicleState.__slots__)
_VS_FLOATS = operator.attrgetter(*VehicleState.__slots__[2:])
assert VehicleState.copy_from.__code__.co_names[-len(VehicleState.__slots__):] \
    == VehicleState.__slots__, "copy_from must assign every slot, in __slots__ order"


class ActuatorCommand:
    """Firmware → simulator: the answer to the state of `time_usec` (HIL_ACTUATOR_CONTROLS).

    Normalised surfaces in [-1, 1] and throttle in [0, 1] for the JSBSim backend; `phi_c_rad` and
    `gamma_c_rad` are the roll and flight-path commands that the kinematic backend reads;
    `airspeed_c_m_s` the airspeed it holds when its scenario has `sitl.kinematic_airspeed_tau_s`
    > 0 (0: no command, as before); `pwm_us` are the eight servo outputs 1000..2000 µs as a
    Pixhawk would emit (SERVO_OUTPUT_RAW).
    """

    __slots__ = ("sysid", "time_usec", "lockstep",
                 "aileron", "elevator", "throttle", "rudder",
                 "phi_c_rad", "gamma_c_rad", "airspeed_c_m_s", "armed", "pwm_us")

    def __init__(self, sysid: int = 0) -> None:
        self.sysid = sysid
        self.time_usec = 0
        self.lockstep = True
        self.aileron = 0.0
        self.elevator = 0.0
        self.throttle = 0.0
        self.rudder = 0.0
        self.phi_c_rad = 0.0
        self.gamma_c_rad = 0.0
        self.airspeed_c_m_s = 0.0
        self.armed = True
        self.pwm_us = [1500, 1500, 1000, 1500, 1500, 1500, 1500, 1500]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ActuatorCommand) and all(
            getattr(self, n) == getattr(other, n) for n in self.__slots__)

    def __repr__(self) -> str:
        return ("ActuatorCommand(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__)
                + ")")


class NeighbourState:
    """Firmware → firmware, every tick: what the neighbours' laws (9) and (13) need of UAV `sysid`.

    `e_m` = e_i, `ftilde_m_s` = f̃_i, `edot_m_s` = ė_i estimate (f_i − Δṗ_i) and `ftilde_dot_m_s2`
    = its derivative estimate (for ḟ_id), `theta_rad` the vehicle's path parameter, `topology` the
    graph index it uses, `valid` False when the sender is in failsafe.
    """

    __slots__ = ("sysid", "time_usec", "e_m", "ftilde_m_s", "edot_m_s", "ftilde_dot_m_s2",
                 "theta_rad", "topology", "valid")

    def __init__(self, sysid: int = 0) -> None:
        self.sysid = sysid
        self.time_usec = 0
        self.e_m = [0.0, 0.0, 0.0]
        self.ftilde_m_s = [0.0, 0.0, 0.0]
        self.edot_m_s = [0.0, 0.0, 0.0]
        self.ftilde_dot_m_s2 = [0.0, 0.0, 0.0]
        self.theta_rad = 0.0
        self.topology = 0
        self.valid = True

    def __eq__(self, other: object) -> bool:
        return isinstance(other, NeighbourState) and all(
            getattr(self, n) == getattr(other, n) for n in self.__slots__)

    def __repr__(self) -> str:
        return ("NeighbourState(" + ", ".join(f"{n}={getattr(self, n)!r}" for n in self.__slots__)
                + ")")


class FormationTelemetry:
    """Firmware → GCS: the formation errors and the learning's health, a few times a second."""

    __slots__ = ("sysid", "time_usec", "e_m", "ftilde_m_s", "w3_norm", "e_h", "gamma_op",
                 "ff_share", "controller", "failsafe")

    def __init__(self, sysid: int = 0) -> None:
        self.sysid = sysid
        self.time_usec = 0
        self.e_m = [0.0, 0.0, 0.0]
        self.ftilde_m_s = [0.0, 0.0, 0.0]
        self.w3_norm = 0.0  # ‖Ŵ3‖_F
        self.e_h = 0.0  # Hamiltonian residual (34)
        self.gamma_op = 0  # operator Γ (39)
        self.ff_share = 0.0  # share of the learned feedforward in ‖u‖
        self.controller = 0  # 0 proposed, 1 backstepping, 2 dob
        self.failsafe = False

    def __eq__(self, other: object) -> bool:
        return isinstance(other, FormationTelemetry) and all(
            getattr(self, n) == getattr(other, n) for n in self.__slots__)
