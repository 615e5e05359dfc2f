"""sitl.kinematic_backend: model (1) behind the backend interface, reading φ_c and γ_c."""
import math

import numpy as np
import pytest

from firmware_py.base.structs import ActuatorCommand, VehicleState
from firmware_py.scenario import load_scenario
from sitl.disturbance import Disturbance
from sitl.kinematic import KinematicFleet
from sitl.kinematic_backend import KinematicBackend


@pytest.fixture
def scenario():
    return load_scenario("paper-b")


def test_it_flies_exactly_the_fleet_with_the_same_commands_and_wind(scenario):
    b = KinematicBackend(scenario)
    fleet = KinematicFleet(scenario)
    dist = Disturbance(scenario.disturbance, scenario.n_vehicles)
    wind = np.zeros((scenario.n_vehicles, 3))
    cmds = [ActuatorCommand(v.sysid) for v in scenario.vehicles]
    phi = np.array([0.2, -0.1, 0.05])
    gam = np.array([0.05, 0.0, -0.05])
    for i, c in enumerate(cmds):
        c.phi_c_rad, c.gamma_c_rad = phi[i], gam[i]
        c.aileron = 0.9  # ignored: model (1) has no surfaces
    for _ in range(500):
        dist.eval_into(fleet.time_usec, wind)
        fleet.step(2000, phi, gam, wind)
        b.step(2000, cmds)
    assert b.time_usec == fleet.time_usec == 1_000_000
    np.testing.assert_array_equal(b.truth[:, 0:6], fleet.state)
    np.testing.assert_array_equal(b.truth[:, 11:14], wind)


def test_state_message_fields(scenario):
    b = KinematicBackend(scenario)
    cmds = [ActuatorCommand(v.sysid) for v in scenario.vehicles]
    cmds[0].phi_c_rad = 0.3
    for _ in range(10):
        b.step(2000, cmds)
    st = VehicleState()
    b.write_state(0, st)
    row = b.truth[0]
    assert st.sysid == scenario.vehicles[0].sysid and st.time_usec == 20_000
    assert (st.x_m, st.y_m, st.z_m) == tuple(row[0:3])
    assert st.yaw_rad == row[3] and st.gamma_rad == row[4] and st.airspeed_m_s == row[5]
    assert st.roll_rad == pytest.approx(0.3)
    # a level right turn: yaw rate about ψ̇ cos φ > 0 in body axes
    psi_dot = 9.80665 * math.tan(0.3) / 30.0
    assert st.yawspeed_rad_s == pytest.approx(psi_dot * math.cos(0.3), rel=1e-3)
    assert b.frame.paper_from_geodetic(st.lat_deg, st.lon_deg, st.alt_m) == pytest.approx(
        tuple(row[0:3]), abs=1e-6)
    # ground velocity = air velocity + wind
    v = row[5]
    assert st.vx_m_s == pytest.approx(v * math.cos(row[3]) * math.cos(row[4]) + row[11])


def test_nan_and_out_of_range_roll_and_path_commands_are_counted_and_the_flight_goes_on(scenario):
    b = KinematicBackend(scenario)
    cmds = [ActuatorCommand(v.sysid) for v in scenario.vehicles]
    cmds[0].phi_c_rad = 0.1
    b.step(2000, cmds)
    cmds[0].phi_c_rad = math.nan
    cmds[1].gamma_c_rad = 2.0  # beyond limits.gamma_max_rad
    for _ in range(20):
        b.step(2000, cmds)
    assert b.guard.rejected.tolist() == [20, 0, 0]
    assert b.guard.clamped.tolist() == [0, 20, 0]
    assert b.cmd[0, 0] == pytest.approx(0.1)  # last good roll command held
    assert b.cmd[1, 1] == pytest.approx(scenario.limits.gamma_max_rad)
    assert b.fault is None and np.isfinite(b.truth).all()
    b.reset()
    assert b.time_usec == 0 and b.guard.rejected.sum() == 0


def _airspeeds(tau_s: float, v_c: float, steps: int, bad_at: int | None = None):
    sc = load_scenario("paper-b", {"sitl.kinematic_airspeed_tau_s": tau_s})
    b = KinematicBackend(sc)
    cmds = [ActuatorCommand(v.sysid) for v in sc.vehicles]
    for c in cmds:
        c.airspeed_c_m_s = v_c
    cmds[2].airspeed_c_m_s = 0.0  # vehicle 3 sends no airspeed command
    for k in range(steps):
        cmds[1].airspeed_c_m_s = math.nan if k == bad_at else v_c
        b.step(2000, cmds)
    return b


def test_without_a_time_constant_the_airspeed_command_is_ignored_as_in_model_1():
    b = _airspeeds(0.0, 40.0, 500)
    np.testing.assert_array_equal(b.truth[:, 5], 30.0)
    assert b.guard.rejected.sum() == 0


def test_the_airspeed_hold_is_the_exact_first_order_response_and_zero_means_no_command():
    tau, t = 3.0, 1.0
    b = _airspeeds(tau, 40.0, 500, bad_at=100)
    want = 40.0 + (30.0 - 40.0) * math.exp(-t / tau)
    assert b.truth[0, 5] == pytest.approx(want, rel=1e-12)
    # one step of vehicle 2's 500 had a non-finite command: rejected, counted, V held there
    assert b.guard.rejected[1] == 1 and b.guard.rejected[0] == 0
    assert b.truth[1, 5] < b.truth[0, 5] and b.truth[1, 5] > 30.0
    assert b.truth[2, 5] == 30.0  # V_c = 0: no command, V held
