"""sitl.jsbsim_backend: real JSBSim J3Cubs, trimmed, stepped at a multiple of the tick, wind,
command guard and signs."""
import math
import tomllib

import numpy as np
import pytest

from firmware_py.base.errors import UserError
from firmware_py.base.structs import ActuatorCommand, VehicleState
from firmware_py.scenario import SCENARIO_DIR, load_scenario, scenario_from_dict
from sitl.jsbsim_backend import FT, JSBSimBackend, check_aircraft, substeps_per_tick

CALM = {"disturbance.model": "none"}


def _doc(name="jsbsim-b"):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


def _trim_commands(b):
    cmds = [ActuatorCommand(s) for s in b.sysids]
    for i, c in enumerate(cmds):
        c.aileron, c.elevator, c.throttle, c.rudder = (float(x) for x in b.trim_cmd[i])
    return cmds


@pytest.fixture(scope="module")
def calm_b():
    b = JSBSimBackend(load_scenario("jsbsim-b", CALM))
    b.reset()
    return b


def test_trimmed_j3cub_holds_30_m_s_and_its_altitude_hands_off(calm_b):
    b = calm_b
    b.reset()
    z0 = b.truth[:, 2].copy()
    cmds = _trim_commands(b)
    for _ in range(2500):  # 5 s
        b.step(2000, cmds)
    assert b.fault is None
    assert np.all(np.abs(b.truth[:, 5] - 30.0) < 0.5), b.truth[:, 5]
    assert np.all(np.abs(b.truth[:, 2] - z0) < 3.0), b.truth[:, 2] - z0
    assert np.all(np.abs(b.truth[:, 9]) < math.radians(3.0))  # wings level
    # flying east (ψ0 = π/2): 5 s at 30 m/s is ~150 m of y
    assert np.all(np.abs(b.truth[:, 1] - np.array([v.position_m[1] for v in b.scenario.vehicles])
                         - 150.0) < 5.0)
    assert b.time_usec == 5_000_000


def test_engines_are_running_after_trim(calm_b):
    calm_b.reset()
    for fdm in calm_b.fdms:
        assert fdm["propulsion/engine/propeller-rpm"] > 500.0
    # the trim throttle of the J3Cub at 30 m/s level is the scenario's inner-loop trim
    assert calm_b.trim_cmd[:, 2] == pytest.approx(calm_b.scenario.inner_loop.throttle_trim,
                                                  abs=0.02)


def test_state_fields_are_paper_frame_and_geodetic(calm_b):
    b = calm_b
    b.reset()
    st = VehicleState()
    b.write_state(0, st)
    v = b.scenario.vehicles[0]
    assert st.sysid == v.sysid and st.time_usec == 0
    assert (st.x_m, st.y_m, st.z_m) == pytest.approx(v.position_m, abs=0.05)
    assert st.vy_m_s == pytest.approx(30.0, abs=0.1)  # east
    assert st.yaw_rad == pytest.approx(math.pi / 2, abs=1e-3)
    assert st.airspeed_m_s == pytest.approx(30.0, abs=1e-3)
    assert st.gamma_rad == pytest.approx(0.0, abs=1e-3)
    assert st.alt_m == pytest.approx(b.scenario.origin.alt_m + v.position_m[2], abs=0.05)
    assert b.frame.paper_from_geodetic(st.lat_deg, st.lon_deg, st.alt_m) == pytest.approx(
        v.position_m, abs=0.05)
    assert st.is_finite()


@pytest.mark.parametrize("channel,rate_index,sign", [("aileron", 9, +1), ("elevator", 10, +1),
                                                     ("rudder", 11, +1)])
def test_command_signs_follow_the_px4_convention(calm_b, channel, rate_index, sign):
    """aileron + rolls right (p > 0), elevator + pitches up (q > 0), rudder + yaws right (r > 0)."""
    b = calm_b
    b.reset()
    cmds = _trim_commands(b)
    setattr(cmds[0], channel, getattr(cmds[0], channel) + 0.2)
    for _ in range(100):
        b.step(2000, cmds)
    rate = b._raw[0][rate_index]
    assert sign * rate > 0.02, rate


def test_nan_and_out_of_range_commands_are_rejected_or_clamped_counted_and_the_flight_goes_on(
        calm_b):
    b = calm_b
    b.reset()
    cmds = _trim_commands(b)
    good_throttle = cmds[1].throttle
    cmds[1].throttle = math.nan
    cmds[2].aileron = 3.0
    for _ in range(50):
        b.step(2000, cmds)
    assert b.guard.rejected.tolist() == [0, 50, 0]
    assert b.guard.clamped.tolist() == [0, 0, 50]
    assert b.cmd[1, 2] == pytest.approx(good_throttle)  # the last good throttle is held
    assert b.cmd[2, 0] == 1.0
    assert b.fault is None and np.isfinite(b.truth).all()
    b.reset()
    assert b.guard.rejected.sum() == 0


def test_wind_of_64_is_set_as_north_east_down():
    sc = load_scenario("jsbsim-b", {"disturbance.noise_std_m_s": [0.0, 0.0, 0.0]})
    b = JSBSimBackend(sc)
    b.reset()
    cmds = _trim_commands(b)
    b.step(2000, cmds)
    # at t = 0: w = (5 sin 0, 3 cos 0, 3 cos 0) = (0, 3, 3) m/s, z up → wind-down = −3 m/s
    f = b.fdms[0]
    assert f["atmosphere/wind-north-fps"] * FT == pytest.approx(0.0, abs=1e-9)
    assert f["atmosphere/wind-east-fps"] * FT == pytest.approx(3.0)
    assert f["atmosphere/wind-down-fps"] * FT == pytest.approx(-3.0)
    assert b.truth[0, 11:14] == pytest.approx([0.0, 3.0, 3.0])
    # a steady 3 m/s updraft alone (z up): the trimmed aircraft climbs with the air mass
    sc = load_scenario("jsbsim-b", {"disturbance.noise_std_m_s": [0.0, 0.0, 0.0],
                                    "disturbance.amplitude_m_s": [0.0, 0.0, 3.0],
                                    "disturbance.omega_rad_s": [0.0, 0.0, 0.0]})
    b = JSBSimBackend(sc)
    b.reset()
    for _ in range(1500):
        b.step(2000, cmds)
    assert b.truth[0, 8] > 2.0, b.truth[0, 8]


def test_physics_rate_is_a_whole_multiple_of_the_tick():
    assert substeps_per_tick(500, 2000) == 1
    assert substeps_per_tick(1500, 2000) == 3
    with pytest.raises(UserError, match="whole multiple"):
        substeps_per_tick(700, 2000)
    b = JSBSimBackend(load_scenario("jsbsim-b", {**CALM, "jsbsim.physics_hz": 1000}))
    b.reset()
    cmds = _trim_commands(b)
    for _ in range(10):
        b.step(2000, cmds)
    assert b.frames_per_tick == 2
    assert b.fdms[0]["simulation/sim-time-sec"] == pytest.approx(0.020)
    b.step(1000, cmds)  # half a tick is one whole JSBSim frame at 1 kHz: allowed
    assert b.fdms[0]["simulation/sim-time-sec"] == pytest.approx(0.021)
    with pytest.raises(UserError, match="whole multiple"):
        b.step(1500, cmds)  # 1.5 frames: refused


def test_unknown_aircraft_is_one_line_error():
    with pytest.raises(UserError) as e:
        JSBSimBackend(load_scenario("jsbsim-b", {"jsbsim.aircraft": "NoSuchPlane"}))
    assert "unknown JSBSim aircraft 'NoSuchPlane'" in str(e.value)
    assert "\n" not in str(e.value)
    for bad in ("", "../J3Cub", "J3Cub/J3Cub"):
        with pytest.raises(UserError):
            check_aircraft(bad)


def test_a_state_the_aircraft_cannot_fly_fails_the_trim_with_one_line(capfd):
    doc = _doc()
    doc["vehicle"][1]["gamma_rad"] = -0.35  # −20° at 30 m/s: far steeper than its idle glide
    b = JSBSimBackend(scenario_from_dict(doc, "steep.toml"))
    with pytest.raises(UserError) as e:
        b.reset()
    msg = str(e.value)
    assert "vehicle 2" in msg and "trim failed" in msg and "\n" not in msg
    out = capfd.readouterr()
    assert "Trim" not in out.out and "trimmable" not in out.out  # JSBSim's chatter is silenced


def test_psi_is_the_air_relative_course_not_the_nose_heading(calm_b):
    """A rudder kick skids the J3Cub: its nose swings right before its velocity does. The state's
    ψ (model (1)'s) follows the air-relative velocity; `heading_rad` keeps the nose."""
    b = calm_b
    b.reset()
    cmds = _trim_commands(b)
    cmds[0].rudder += 0.5
    for _ in range(250):  # 0.5 s
        b.step(2000, cmds)
    t = b.truth[0]
    names = list(__import__("sitl.backend", fromlist=["x"]).TRUTH_FIELDS)
    heading = t[names.index("heading_rad")]
    course = math.atan2(t[7] - t[12], t[6] - t[11])
    assert t[3] == pytest.approx(course, abs=1e-9)
    assert heading - t[3] > math.radians(2.0), (math.degrees(heading), math.degrees(t[3]))
    st = VehicleState()
    b.write_state(0, st)
    assert st.yaw_rad == t[3]


def test_psi_is_unwrapped_through_south():
    doc = _doc()
    for v in doc["vehicle"]:
        v["psi_rad"] = math.pi - 0.02  # flying (almost) south
    doc["disturbance"]["model"] = "none"
    b = JSBSimBackend(scenario_from_dict(doc, "south.toml"))
    b.reset()
    cmds = _trim_commands(b)
    for c in cmds:
        c.aileron += 0.3  # bank right: ψ grows through π
    for _ in range(1500):
        b.step(2000, cmds)
    assert np.all(b.truth[:, 3] > math.pi + 0.05), b.truth[:, 3]  # not wrapped to −π


def test_touching_the_ground_is_a_fault_not_a_flight():
    doc = _doc()
    for v in doc["vehicle"]:
        v["position_m"] = [0.0, 0.0, 30.0]  # 30 m above the origin's terrain
    doc["vehicle"] = doc["vehicle"][:1]
    doc["formation"]["offsets_m"] = [[0.0, 0.0, 0.0]]
    doc["graph"]["topologies"] = [[[0]]]
    doc["disturbance"]["model"] = "none"
    b = JSBSimBackend(scenario_from_dict(doc, "low.toml"))
    b.reset()
    assert b.fault is None
    cmds = _trim_commands(b)
    cmds[0].elevator = -0.5  # nose down
    cmds[0].throttle = 0.0
    for _ in range(5000):
        b.step(2000, cmds)
        if b.fault:
            break
    assert b.fault is not None and "vehicle 1: hit the ground at t = " in b.fault
    assert b.time_usec < 10_000_000


def _varied_commands(b, k):
    """Trim plus a different small deflection per vehicle and tick (every channel moves)."""
    cmds = _trim_commands(b)
    for i, c in enumerate(cmds):
        w = 0.7 * k + 1.3 * i
        c.aileron += 0.05 * math.sin(w)
        c.elevator += 0.03 * math.cos(1.1 * w)
        c.throttle += 0.1 * math.sin(0.3 * w)
        c.rudder += 0.02 * math.cos(w)
    return cmds


def test_the_step_in_parts_in_any_vehicle_order_is_the_step_bit_for_bit():
    # The lockstep simulator steps a vehicle as soon as its answer is in (sitl/sim.py), so the
    # vehicles are stepped in answer order; with the wind of (64) on.
    whole, parts = (JSBSimBackend(load_scenario("jsbsim-b")) for _ in range(2))
    whole.reset()
    parts.reset()
    assert whole.vehicle_steps
    orders = ([2, 0, 1], [1, 2, 0], [0, 1, 2], [2, 1, 0])
    st_w, st_p = VehicleState(), VehicleState()
    for k in range(400):
        cmds = _varied_commands(whole, k)
        whole.step(2000, cmds)
        parts.begin_step(2000)
        for i in orders[k % len(orders)]:
            parts.step_vehicle(i, cmds[i])
        assert parts.time_usec == 2000 * k  # the clock moves when the step is finished
        parts.finish_step()
        assert parts.time_usec == whole.time_usec
        assert np.array_equal(parts.truth, whole.truth), k
        for i in range(whole.n):
            whole.write_state(i, st_w)
            parts.write_state(i, st_p)
            assert [getattr(st_p, f) for f in VehicleState.__slots__] == \
                [getattr(st_w, f) for f in VehicleState.__slots__]
    assert whole.fault is None and parts.fault is None
    assert np.abs(whole.wind).max() > 0.0  # the wind was on


def test_two_vehicles_hitting_the_ground_in_one_tick_name_the_first_in_any_step_order():
    doc = _doc()
    for v in doc["vehicle"]:
        v["position_m"] = [0.0, 0.0, 30.0]  # both 30 m above the origin's terrain, side by side
    doc["vehicle"] = doc["vehicle"][:2]
    doc["formation"]["offsets_m"] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    doc["graph"]["topologies"] = [[[0, 1], [1, 0]]]
    doc["graph"]["initial"] = 0
    doc["graph"]["switch_t_s"], doc["graph"]["switch_to"] = [], []
    doc["disturbance"]["model"] = "none"
    b = JSBSimBackend(scenario_from_dict(doc, "low2.toml"))
    b.reset()
    cmds = _trim_commands(b)
    for c in cmds:
        c.elevator, c.throttle = -0.5, 0.0  # nose down, the same for both
    for _ in range(5000):
        b.begin_step(2000)
        b.step_vehicle(1, cmds[1])
        b.step_vehicle(0, cmds[0])
        b.finish_step()
        if b.fault:
            break
    assert b.fault is not None and b.fault.startswith("vehicle 1: hit the ground at t = ")
    assert f"t = {b.time_usec / 1e6:.3f} s" in b.fault  # the time at the end of the step
