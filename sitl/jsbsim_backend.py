"""The JSBSim backend: one `jsbsim.FGFDMExec` per vehicle, trimmed at the scenario's initial state.

Aircraft: the scenario's `jsbsim.aircraft`, default `J3Cub`, one of the aircraft the `jsbsim`
package ships (`<jsbsim root>/aircraft/NAME/NAME.xml`). Why the J3Cub (measured with this
package, JSBSim 1.3.3, 500 m, still air; see docs/sitl.md): it trims level at the paper's 30 m/s
with throttle 0.57 and α ≈ −0.5°, well above its stall (it still trims at 18.5 m/s, so a 30 m/s
turn may pull n = (30/18.5)² ≈ 2.6 g), it reaches 46 m/s level at full throttle (climb margin:
+5° at 30 m/s needs throttle 0.89), and it holds a −3° glide with throttle 0.23 (−6° is beyond its
idle glide: trim fails). The c172p also trims at 30 m/s but at α ≈ 8°, 6° from its stall angle
(it needs α ≈ 14° at 25.7 m/s): 30 m/s is the bottom of its speed range, not its cruise.

Stepping: `physics_hz` must be a whole multiple of the tick rate (500 Hz at the 2 ms tick);
each `step(dt_us)` runs dt_us·physics_hz/10⁶ JSBSim frames. Anything else is refused.

Trim: `simulation/do_simple_trim = 1` (JSBSim's full trim) at the initial airspeed, heading and
flight-path angle, in still air, engines running (`propulsion/set-running = -1`). JSBSim's
`run_ic()` clears the atmosphere's wind, so the disturbance (64) starts at t = 0 after the trim, as
a gust on a trimmed aircraft. A trim failure means the aircraft cannot fly that state: a one-line
`UserError`, never a flight. The trim's pitch-trim setting stays in place like a trim tab; the
firmware's elevator command adds to it, so elevator 0 is trimmed.

Commands (the ActuatorCommand convention, PX4's): aileron +1 rolls right, elevator +1 pitches the
nose up, rudder +1 yaws the nose right, throttle 0..1. JSBSim's own signs differ for elevator and
rudder (measured: +`fcs/elevator-cmd-norm` pitches down, +`fcs/rudder-cmd-norm` yaws left), so
those two are negated here, in one place.

State: the paper-frame position, ground velocity, roll and pitch (Euler), body rates, true
airspeed, lat/lon/alt, and model (1)'s ψ and γ: the azimuth and the climb angle of the
air-relative velocity (not the nose's yaw and pitch, which differ by the sideslip and the angle
of attack; the nose's yaw is the truth column `heading_rad`). `yaw_rad` of the state carries
that ψ, unwrapped.

Wind: the paper's disturbance (64) from `sitl.disturbance.Disturbance`, paper frame (z up), set
every tick as `atmosphere/wind-north-fps`, `-east-fps`, `-down-fps` (down = −z).
"""
from __future__ import annotations

import contextlib
import ctypes
import io
import math
import os
import sys
from typing import Sequence

import numpy as np

from firmware_py.base.errors import UserError
from firmware_py.base.geo import LocalFrame
from firmware_py.base.structs import ActuatorCommand, VehicleState
from sitl.backend import Backend, CommandGuard
from sitl.disturbance import Disturbance

FT = 0.3048  # m per ft

# (ActuatorCommand attribute, lo, hi) in the order of the command buffer's columns.
CHANNELS = (("aileron", -1.0, 1.0), ("elevator", -1.0, 1.0),
            ("throttle", 0.0, 1.0), ("rudder", -1.0, 1.0))
# JSBSim property and sign per channel (see the module docstring for the measured signs).
_CMD_PROPS = (("fcs/aileron-cmd-norm", 1.0), ("fcs/elevator-cmd-norm", -1.0),
              ("fcs/throttle-cmd-norm", 1.0), ("fcs/rudder-cmd-norm", -1.0))
_STATE_PROPS = (
    "position/lat-geod-deg", "position/long-gc-deg", "position/h-sl-ft",
    "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
    "velocities/vt-fps", "position/h-agl-ft", "gear/wow",
)
_WIND_PROPS = ("atmosphere/wind-north-fps", "atmosphere/wind-east-fps", "atmosphere/wind-down-fps")


def jsbsim_root() -> str:
    import jsbsim

    return jsbsim.get_default_root_dir()


def check_aircraft(name: str) -> None:
    """Refuse an aircraft that the jsbsim package does not ship, before JSBSim prints anything."""
    root = jsbsim_root()
    if (not name or "/" in name or "\\" in name or name.startswith(".")
            or not os.path.isfile(os.path.join(root, "aircraft", name, name + ".xml"))):
        raise UserError(f"unknown JSBSim aircraft {name!r}: not in {os.path.join(root, 'aircraft')}"
                        " (J3Cub is the default; c172p, pa28 also fit 30 m/s)")


def substeps_per_tick(physics_hz: int, dt_us: int) -> int:
    """JSBSim frames per dt_us; refuses a rate that is not a whole multiple of 1/dt."""
    frames = physics_hz * dt_us
    if physics_hz <= 0 or dt_us <= 0 or frames % 1_000_000:
        raise UserError(f"jsbsim.physics_hz = {physics_hz} is not a whole multiple of the "
                        f"{dt_us} µs tick ({1e6 / dt_us:g} Hz)")
    return frames // 1_000_000


def _libc_fflush() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _quiet_stdout():
    """JSBSim's C++ side prints to fd 1 (banner, 'Trim Failed' chatter): silence it here so a
    failure is the one line we raise. Python's own stdout is flushed first."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no fd 1 (unusual embedding): nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    py_stdout = sys.stdout
    try:
        os.dup2(devnull, 1)
        sys.stdout = io.StringIO()  # the jsbsim module may print through Python's sys.stdout too
        yield
    finally:
        sys.stdout = py_stdout
        _libc_fflush()  # std::cout goes through C stdio's buffer: empty it into /dev/null first
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


class JSBSimBackend(Backend):
    name = "jsbsim"

    def __init__(self, scenario, disturbance=None) -> None:
        super().__init__(scenario)
        import jsbsim

        js = scenario.jsbsim
        self.aircraft = js.aircraft
        check_aircraft(self.aircraft)
        self.physics_hz = int(js.physics_hz)
        self.frames_per_tick = substeps_per_tick(self.physics_hz, self.tick_us)
        self.do_trim = bool(js.trim)
        self.frame = LocalFrame.from_origin(scenario.origin)
        if disturbance is None:
            disturbance = Disturbance(scenario.disturbance, self.n)
        self.disturbance = disturbance
        self.wind = np.zeros((self.n, 3))  # paper frame, m/s, at the current step
        self.guard = CommandGuard(CHANNELS, self.sysids)
        self._cmd_rows = [[0.0] * len(CHANNELS) for _ in range(self.n)]  # last good command
        self.trim_cmd = np.zeros((self.n, len(CHANNELS)))  # the trim, ActuatorCommand signs
        self._raw = [[0.0] * len(_STATE_PROPS) for _ in range(self.n)]  # last JSBSim read-out
        self._truth_list = self.truth.tolist()  # the same rows as plain floats
        self._psi = [0.0] * self.n  # unwrapped ψ of the air-relative velocity, per vehicle
        self._no_faults = [None] * self.n
        self._faults = [None] * self.n  # this tick's fault per vehicle (None: none)
        self._frames = self.frames_per_tick  # JSBSim frames of the step under way
        self._wind_rows = self.wind.tolist()
        self._step_end_usec = 0

        jsbsim.FGJSBBase().debug_lvl = 0  # no banner per FGFDMExec
        root = jsbsim_root()
        self.fdms = []
        with _quiet_stdout():
            for _ in range(self.n):
                fdm = jsbsim.FGFDMExec(root, None)
                fdm.set_debug_level(0)
                if not fdm.load_model(self.aircraft):
                    raise UserError(f"JSBSim could not load aircraft {self.aircraft!r}")
                fdm.set_dt(1.0 / self.physics_hz)
                self.fdms.append(fdm)
        pm = [f.get_property_manager() for f in self.fdms]
        # Property nodes resolved once: the hot loop does no string look-ups.
        self._cmd_nodes = [[p.get_node(name, True) for name, _ in _CMD_PROPS] for p in pm]
        self._state_nodes = [[p.get_node(name, True) for name in _STATE_PROPS] for p in pm]
        self._wind_nodes = [[p.get_node(name, True) for name in _WIND_PROPS] for p in pm]
        self._cmd_sign = tuple(s for _, s in _CMD_PROPS)

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        import jsbsim

        self.time_usec = 0
        self.fault = None
        self.guard.rejected[:] = 0
        self.guard.clamped[:] = 0
        for i, (fdm, v) in enumerate(zip(self.fdms, self.scenario.vehicles)):
            lat, lon, alt = self.frame.geodetic_from_paper(*v.position_m)
            fdm["ic/lat-geod-deg"] = lat
            fdm["ic/long-gc-deg"] = lon
            fdm["ic/h-sl-ft"] = alt / FT
            fdm["ic/vt-fps"] = v.airspeed_m_s / FT
            fdm["ic/psi-true-rad"] = v.psi_rad
            fdm["ic/gamma-rad"] = v.gamma_rad
            fdm["ic/phi-rad"] = 0.0
            trim_failed = ic_failed = False
            with _quiet_stdout():
                fdm["propulsion/set-running"] = -1  # every engine running, as in flight
                fdm["fcs/mixture-cmd-norm"] = 1.0
                ic_failed = not fdm.run_ic()
                if self.do_trim and not ic_failed:
                    try:
                        fdm["simulation/do_simple_trim"] = 1
                    except jsbsim.TrimFailureError:
                        # JSBSim prints its own report when this exception object is freed: let
                        # that happen here, inside the silenced block, and raise afterwards.
                        trim_failed = True
                elif not self.do_trim:
                    fdm["fcs/throttle-cmd-norm"] = self.scenario.inner_loop.throttle_trim
            if ic_failed:
                raise UserError(f"vehicle {v.sysid}: JSBSim refused the initial conditions")
            if trim_failed:
                raise UserError(
                    f"vehicle {v.sysid}: {self.aircraft} cannot fly the initial state "
                    f"(V = {v.airspeed_m_s:g} m/s, gamma = {math.degrees(v.gamma_rad):.2f} "
                    f"deg, z = {v.position_m[2]:g} m): JSBSim trim failed")
            for k, (node, sign) in enumerate(zip(self._cmd_nodes[i], self._cmd_sign)):
                self.trim_cmd[i, k] = sign * node.get_double_value()
        self._cmd_rows = self.trim_cmd.tolist()
        # unwrap from the scenario's ψ0
        self._psi = [float(v.psi_rad) for v in self.scenario.vehicles]
        # The aircraft is trimmed in still air; the wind of (64) is applied from the first step
        # on (JSBSim integrates the ground velocity, so the wind arrives as a gust on the airspeed).
        self.wind[:] = 0.0
        self.disturbance.reset()
        self._read_truth()

    def _apply_wind(self) -> None:
        for i, (wx, wy, wz) in enumerate(self.wind.tolist()):
            wn, we, wd = self._wind_nodes[i]
            wn.set_double_value(wx / FT)
            we.set_double_value(wy / FT)
            wd.set_double_value(-wz / FT)  # paper z up → NED down

    # A tick in three parts, so that a lockstep simulator can step a vehicle as soon as its
    # answer is in, while the other firmwares still compute theirs (sim.py): `begin_step` (the
    # wind of (64) at the tick's start, for every vehicle), `step_vehicle(i, command)` once per
    # vehicle in any order, `finish_step` (the clock, the truth, the first fault by vehicle
    # index). The vehicles share nothing inside a tick, so the order changes no bit of it.
    # `step` is the three in index order.
    vehicle_steps = True

    def step(self, dt_us: int, commands: Sequence[ActuatorCommand]) -> None:
        self.begin_step(dt_us)
        for i in range(self.n):
            self.step_vehicle(i, commands[i])
        self.finish_step()

    def begin_step(self, dt_us: int) -> None:
        self._frames = (self.frames_per_tick if dt_us == self.tick_us
                        else substeps_per_tick(self.physics_hz, dt_us))
        # Wind of (64) at the start of the step, held over it (its fastest term is 0.5 rad/s).
        self.disturbance.eval_into(self.time_usec, self.wind)
        self._apply_wind()
        self._wind_rows = self.wind.tolist()
        self._step_end_usec = self.time_usec + dt_us
        self._faults[:] = self._no_faults

    def step_vehicle(self, i: int, command: ActuatorCommand) -> None:
        row = self._cmd_rows[i]
        self.guard.apply(i, command, row)
        ail, elev, thr, rud = row
        n_ail, n_elev, n_thr, n_rud = self._cmd_nodes[i]
        n_ail.set_double_value(ail)  # the signs of _CMD_PROPS: JSBSim's elevator and rudder
        n_elev.set_double_value(-elev)  # are the opposite of PX4's
        n_thr.set_double_value(thr)
        n_rud.set_double_value(-rud)
        run = self.fdms[i].run
        for _ in range(self._frames):
            run()
        self._faults[i] = self._read_vehicle(i, self._wind_rows[i], self._step_end_usec)

    def finish_step(self) -> None:
        self.time_usec = self._step_end_usec
        self.truth[:] = self._truth_list
        self._first_fault()

    def _first_fault(self) -> None:
        if self.fault is None:
            for msg in self._faults:
                if msg is not None:
                    self.fault = msg
                    return

    @property
    def cmd(self) -> np.ndarray:
        """The last good command per vehicle (aileron, elevator, throttle, rudder), a copy."""
        return np.array(self._cmd_rows)

    # ------------------------------------------------------------------------------------------
    def _read_truth(self) -> None:
        wind = self.wind.tolist()
        for i in range(self.n):
            self._faults[i] = self._read_vehicle(i, wind[i], self.time_usec)
        self.truth[:] = self._truth_list
        self._first_fault()

    def _read_vehicle(self, i: int, w, time_usec: int) -> str | None:
        """Vehicle i's truth row from JSBSim; returns what is wrong with its state (None: fine)."""
        # Plain floats here (numpy scalar arithmetic costs ~10x more per operation); the numpy
        # `truth` row is written once.
        s = [node.get_double_value() for node in self._state_nodes[i]]
        self._raw[i] = s
        # firmware_py.base.geo's flat-earth mapping, inlined (this runs per vehicle per tick)
        f = self.frame
        x = math.radians(s[0] - f.lat0_deg) * f._m_per_rad_lat
        y = math.radians(s[1] - f.lon0_deg) * f._m_per_rad_lon
        z = s[2] * FT - f.alt0_m
        vn, ve, vd = s[3] * FT, s[4] * FT, s[5] * FT
        v_air = s[12] * FT
        # Model (1)'s γ and ψ are those of the air-relative velocity (the wind adds to it):
        # γ its climb angle, ψ its azimuth. ψ is not the nose's Euler yaw: the J3Cub skids by up
        # to 16° (rms 7°) in 35° turns, and a controller fed the nose heading limit-cycles at full
        # bank (measured on jsbsim-b); ψ is kept unwrapped (it counts turns, as model (1) does).
        climb_air = -vd - w[2]
        an, ae = vn - w[0], ve - w[1]
        if v_air > 1.0:
            gamma = math.asin(max(-1.0, min(1.0, climb_air / v_air)))
            course = math.atan2(ae, an) if an * an + ae * ae > 1e-6 else s[8]
        else:  # (not flying) keep the nose's angles
            gamma, course = 0.0, s[8]
        prev = self._psi[i]
        psi = prev + (course - prev + math.pi) % (2.0 * math.pi) - math.pi
        self._psi[i] = psi
        self._truth_list[i] = (x, y, z, psi, gamma, v_air, vn, ve, -vd, s[6], s[7],
                               w[0], w[1], w[2], s[8])
        if not math.isfinite(sum(s)):  # a NaN or an infinity anywhere propagates
            return (f"vehicle {self.sysids[i]}: non-finite JSBSim state at "
                    f"t = {time_usec / 1e6:.3f} s")
        if s[13] <= 0.0 or s[14] > 0.0:  # below the terrain, or a wheel on it
            return f"vehicle {self.sysids[i]}: hit the ground at t = {time_usec / 1e6:.3f} s"
        return None

    def write_state(self, i: int, st: VehicleState) -> None:
        s = self._raw[i]
        t = self._truth_list[i]
        st.sysid = self.sysids[i]
        st.time_usec = self.time_usec
        st.x_m, st.y_m, st.z_m = t[0], t[1], t[2]
        st.vx_m_s, st.vy_m_s, st.vz_m_s = t[6], t[7], t[8]
        st.roll_rad, st.pitch_rad, st.yaw_rad = t[9], t[10], t[3]
        st.gamma_rad = t[4]
        st.rollspeed_rad_s, st.pitchspeed_rad_s, st.yawspeed_rad_s = s[9], s[10], s[11]
        st.airspeed_m_s = t[5]
        st.lat_deg, st.lon_deg, st.alt_m = s[0], s[1], s[2] * FT

    def counters(self) -> dict:
        out = super().counters()
        out["aircraft"] = self.aircraft
        out["trim_command"] = {str(s): dict(zip([c[0] for c in CHANNELS],
                                                map(float, self.trim_cmd[i])))
                               for i, s in enumerate(self.sysids)}
        return out
