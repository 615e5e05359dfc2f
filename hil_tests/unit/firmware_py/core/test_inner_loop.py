"""Inner loop: signs, anti-windup, integrator limits, guards, PWM, pass-through, no allocation."""
from __future__ import annotations

import math
import tracemalloc

import pytest

from firmware_py.base.structs import VehicleState
from firmware_py.core.inner_loop import (
    InnerLoop,
    InnerLoopOutput,
    surface_pwm_us,
    throttle_pwm_us,
)
from hil_tests.support.runtime_fakes import scenario


def _loop(**gains):
    sec = scenario().inner_loop.as_dict()
    sec.update(gains)
    return InnerLoop(sec, 30.0)


def _st(roll=0.0, gamma=0.0, v=30.0, p=0.0, q=0.0, r=0.0):
    st = VehicleState(1)
    st.roll_rad, st.gamma_rad, st.airspeed_m_s = roll, gamma, v
    st.rollspeed_rad_s, st.pitchspeed_rad_s, st.yawspeed_rad_s = p, q, r
    return st


def test_signs_follow_the_actuator_convention():
    il, out = _loop(), InnerLoopOutput()
    il.update(2000, 0.2, 0.0, _st(), out)
    assert out.aileron > 0  # roll right for a right-roll command
    il.reset()
    il.update(2000, 0.0, 0.05, _st(), out)
    assert out.elevator > 0  # nose up to climb
    assert out.throttle > il.throttle_trim  # climbing needs power
    il.reset()
    il.update(2000, 0.0, 0.0, _st(v=25.0), out)
    assert out.throttle > il.throttle_trim  # too slow: more throttle
    il.reset()
    il.update(2000, 0.0, 0.0, _st(r=0.3), out)
    assert out.rudder < 0  # yawing right: the damper pushes left


def test_integrator_limit_and_conditional_anti_windup():
    il, out = (_loop(roll_kp=0.0, roll_kd=0.0, roll_ki=10.0, integrator_limit=0.25,
                     command_filter_s=0.0), InnerLoopOutput())
    for _ in range(5000):
        il.update(2000, 0.5, 0.0, _st(), out)
    assert il.roll_int == pytest.approx(0.25)  # clamped at the limit
    assert out.aileron == pytest.approx(0.25)
    # a saturated output does not integrate further in the saturating direction
    il2, out2 = (_loop(roll_kp=5.0, roll_ki=1.0, roll_kd=0.0, command_filter_s=0.0),
                 InnerLoopOutput())
    for _ in range(500):
        il2.update(2000, 1.0, 0.0, _st(), out2)
    assert out2.aileron == 1.0 and il2.roll_int == 0.0
    # ... but it unwinds when the error changes sign
    il2.update(2000, -0.1, 0.0, _st(), out2)
    assert il2.roll_int < 0.0


def test_command_prefilter_is_a_first_order_lag():
    il, out = _loop(command_filter_s=0.1), InnerLoopOutput()
    il.update(2000, 0.0, 0.0, _st(), out)
    for _ in range(50):  # 0.1 s = one time constant
        il.update(2000, 0.3, 0.0, _st(), out)
    # after one time constant a first-order lag has covered 1 − 1/e of the step
    assert il.phi_f_rad == pytest.approx(0.3 * (1 - math.exp(-1)), rel=0.02)
    assert out.e_phi_rad == pytest.approx(il.phi_f_rad)


def test_frozen_integrators_when_told():
    il, out = _loop(), InnerLoopOutput()
    il.update(2000, 0.2, 0.05, _st(v=28.0), out)
    snap = (il.roll_int, il.pitch_int, il.speed_int)
    for _ in range(100):
        il.update(2000, 0.2, 0.05, _st(v=28.0), out, integrate=False)
    assert (il.roll_int, il.pitch_int, il.speed_int) == snap


@pytest.mark.parametrize("field", ["roll", "gamma", "v", "p", "q", "r"])
def test_non_finite_input_rejected_outputs_kept(field):
    il, out = _loop(), InnerLoopOutput()
    il.update(2000, 0.1, 0.02, _st(), out)
    before = (out.aileron, out.elevator, out.throttle, out.rudder, list(out.pwm_us))
    ints = (il.roll_int, il.pitch_int, il.speed_int)
    assert il.update(2000, 0.1, 0.02, _st(**{field: math.nan}), out) == 1
    assert il.rejected_inputs == 1
    assert (out.aileron, out.elevator, out.throttle, out.rudder, list(out.pwm_us)) == before
    assert (il.roll_int, il.pitch_int, il.speed_int) == ints
    assert il.update(2000, math.inf, 0.0, _st(), out) == 1


def test_outputs_saturate_and_pwm_is_1000_to_2000():
    il, out = _loop(), InnerLoopOutput()
    il.update(2000, 1.5, 1.0, _st(roll=-1.0, gamma=-0.5, v=5.0, r=-10.0), out)
    assert -1 <= out.aileron <= 1 and -1 <= out.elevator <= 1 and 0 <= out.throttle <= 1
    assert all(1000 <= p <= 2000 for p in out.pwm_us)
    assert out.pwm_us[0] == 2000 and out.pwm_us[2] == 2000
    assert surface_pwm_us(-1.0) == 1000 and surface_pwm_us(0.0) == 1500
    assert surface_pwm_us(7.0) == 2000 and throttle_pwm_us(-1.0) == 1000
    assert throttle_pwm_us(0.5) == 1500


def test_kinematic_passthrough_sends_the_commands_straight_out():
    il, out = InnerLoop(scenario().inner_loop, 30.0, passthrough=True), InnerLoopOutput()
    il.update(2000, 0.3, -0.1, _st(roll=math.nan), out)
    assert (out.phi_c_rad, out.gamma_c_rad) == (0.3, -0.1)
    assert out.aileron == 0.0 and out.pwm_us[0] == 1500


def test_failsafe_altitude_hold_is_bounded():
    il = InnerLoop(scenario().inner_loop, 30.0, gamma_max_rad=0.1)
    assert il.hold_altitude_gamma(500.0, 500.0) == 0.0
    assert il.hold_altitude_gamma(500.0, 0.0) == 0.1
    assert il.hold_altitude_gamma(0.0, 500.0) == -0.1


def test_update_allocates_nothing_over_thousands_of_ticks():
    il, out = _loop(), InnerLoopOutput()
    st = _st(roll=0.1, gamma=0.01, v=29.0, p=0.01, q=0.02, r=0.03)
    for _ in range(100):
        il.update(2000, 0.2, 0.02, st, out)
    tracemalloc.start()
    for _ in range(100):  # the live floats of the state are now traced ones
        il.update(2000, 0.2, 0.02, st, out)
    snap0 = tracemalloc.take_snapshot()
    for k in range(5000):
        il.update(2000, 0.2 if k % 2 else -0.2, 0.02, st, out)
    snap1 = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in snap1.compare_to(snap0, "filename")
                if "inner_loop" in str(s.traceback))
    # a per-update leak would be >= 5000 x 32 B; what may differ is which few floats are live
    assert grown <= 10 * 32


def _moving(vx=30.0, vz=0.0, gamma=0.0, v=30.0):
    """A state flying along x (yaw 0) with ground velocity (vx, 0, vz)."""
    st = _st(gamma=gamma, v=v)
    st.vx_m_s, st.vy_m_s, st.vz_m_s, st.yaw_rad = vx, 0.0, vz, 0.0
    return st


def test_energy_hold_off_is_the_airspeed_pi_to_the_bit():
    # tecs_speed_1_s = 0 (every scenario's default): the accelerometer estimate is kept, but
    # no output depends on it, whatever the velocities do
    a, b = _loop(), _loop()
    oa, ob = InnerLoopOutput(), InnerLoopOutput()
    for k in range(300):
        a.update(2000, 0.1, 0.02, _moving(vx=30.0 + 0.01 * k, v=29.0), oa)
        b.update(2000, 0.1, 0.02, _moving(vx=30.0, v=29.0), ob)
        assert (oa.aileron, oa.elevator, oa.throttle, oa.rudder, oa.pwm_us) == \
            (ob.aileron, ob.elevator, ob.throttle, ob.rudder, ob.pwm_us)
    assert (a.pitch_int, a.speed_int) == (b.pitch_int, b.speed_int)


def test_energy_hold_flies_a_speed_error_off_by_pitch_first():
    # too slow on the commanded flight path: the PI only adds throttle; the energy hold also
    # lowers the nose (the balance eγ − kv eV / g), which has no engine lag
    pi, eh = _loop(command_filter_s=0.0), _loop(command_filter_s=0.0, tecs_speed_1_s=1.5)
    opi, oeh = InnerLoopOutput(), InnerLoopOutput()
    pi.update(2000, 0.0, 0.0, _moving(v=29.9), opi)
    eh.update(2000, 0.0, 0.0, _moving(v=29.9), oeh)
    assert oeh.throttle == opi.throttle > pi.throttle_trim  # no V̇ yet: the same throttle
    assert opi.elevator == 0.0
    assert oeh.elevator == pytest.approx(-eh.pitch_kp * 1.5 * 0.1 / 9.80665)
    assert oeh.e_gamma_rad == opi.e_gamma_rad == 0.0  # the reported error stays γ_c − γ


def test_energy_hold_throttle_is_on_the_total_energy_rate():
    # below the commanded flight path at the right speed: the climb the PI feeds forward only
    # through ff_γ is, for the energy hold, an energy-rate error too: g eγ / kv of speed
    pi, eh = _loop(command_filter_s=0.0), _loop(command_filter_s=0.0, tecs_speed_1_s=1.5)
    opi, oeh = InnerLoopOutput(), InnerLoopOutput()
    pi.update(2000, 0.0, 0.02, _moving(), opi)
    eh.update(2000, 0.0, 0.02, _moving(), oeh)
    assert oeh.throttle == pytest.approx(opi.throttle + eh.speed_kp * 9.80665 * 0.02 / 1.5)
    # ... and an acceleration already under way takes its share off: V̇ from the ground velocity
    # along the flight path (1 m/s² for 0.5 s, low-passed at 0.1 s), not from the airspeed
    eh2, o2 = _loop(command_filter_s=0.0, tecs_speed_1_s=1.5, speed_ki=0.0), InnerLoopOutput()
    eh3, o3 = _loop(command_filter_s=0.0, tecs_speed_1_s=1.5, speed_ki=0.0), InnerLoopOutput()
    for k in range(251):
        eh2.update(2000, 0.0, 0.0, _moving(vx=30.0 + 0.002 * k), o2)
        eh3.update(2000, 0.0, 0.0, _moving(vx=30.0), o3)
    assert eh3.throttle_trim == pytest.approx(o3.throttle)
    assert o3.throttle - o2.throttle == pytest.approx(eh2.speed_kp * 1.0 / 1.5, rel=0.01)


def test_energy_hold_velocity_guard_and_reset():
    il, out = _loop(tecs_speed_1_s=1.5), InnerLoopOutput()
    il.update(2000, 0.0, 0.0, _moving(), out)
    st = _moving()
    st.vz_m_s = math.nan
    assert il.update(2000, 0.0, 0.0, st, out) == 1 and il.rejected_inputs == 1
    for k in range(100):
        il.update(2000, 0.0, 0.0, _moving(vx=30.0 + 0.01 * k), out)
    il.reset()  # a reset forgets the last velocity: no acceleration from before it
    il.update(2000, 0.0, 0.0, _moving(vx=10.0), out)
    ref = _loop(tecs_speed_1_s=1.5)
    oref = InnerLoopOutput()
    ref.update(2000, 0.0, 0.0, _moving(vx=10.0), oref)
    assert (out.elevator, out.throttle) == (oref.elevator, oref.throttle)


@pytest.mark.parametrize("name,passthrough", [("jsbsim-b", False), ("paper-b", True)])
def test_a_vehicle_inner_loop_is_built_from_its_scenario(name, passthrough):
    """`InnerLoop.of_vehicle`, as a firmware starts it (runtime/vehicle.py) and the in-process
    outage loop restarts it: the scenario's gains and γ limit, the vehicle's trim, and a
    passthrough of the commands on the kinematic backend."""
    from firmware_py.scenario import load_scenario

    sc = load_scenario(name)
    il = InnerLoop.of_vehicle(sc, 2)
    v = sc.vehicles[2]
    assert il.passthrough is passthrough
    assert il.airspeed_ref_m_s == float(v.airspeed_m_s)
    assert il.gamma_trim_rad == float(v.gamma_rad)
    assert il.gamma_max_rad == float(sc.limits.gamma_max_rad)
    assert all(getattr(il, g) == float(getattr(sc.inner_loop, g)) for g in InnerLoop.GAIN_FIELDS)
