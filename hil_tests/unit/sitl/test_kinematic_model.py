"""sitl.kinematic.KinematicFleet: model (1), exact attitude and Simpson/RK4 position, at 2 ms."""
import math
import tracemalloc

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from firmware_py.scenario import load_scenario
from sitl.kinematic import G_M_S2, KinematicFleet

TICK_US = 2000


def _make(n, psi, gamma, v, kappa=1.0, pos=(0.0, 0.0, 100.0)):
    from dataclasses import replace
    sc = load_scenario("paper-b", {"controller.kappa_1_s": kappa})
    vehicles = tuple(replace(sc.vehicles[0], sysid=i + 1, position_m=pos, psi_rad=psi,
                             gamma_rad=gamma, airspeed_m_s=v) for i in range(n))
    # The fleet reads only `vehicles` and `controller.kappa_1_s`: swapping the (frozen) vehicle
    # tuple gives N identical vehicles without writing an N×N graph into a scenario document.
    object.__setattr__(sc, "vehicles", vehicles)
    return KinematicFleet(sc)


def _run(fleet, seconds, phi, gamma_c, wind):
    n_steps = int(round(seconds * 1e6 / TICK_US))
    for _ in range(n_steps):
        fleet.step(TICK_US, phi, gamma_c, wind)


def test_straight_level_flight_moves_at_airspeed_along_heading():
    fleet = _make(1, psi=math.pi / 2, gamma=0.0, v=30.0)
    _run(fleet, 10.0, np.zeros(1), np.zeros(1), np.zeros((1, 3)))
    assert fleet.state[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert fleet.state[0, 1] == pytest.approx(300.0, rel=1e-12)
    assert fleet.state[0, 2] == pytest.approx(100.0, abs=1e-9)
    assert fleet.time_usec == 10_000_000


def test_coordinated_turn_matches_the_circle_of_model_1():
    v, phi, psi0 = 30.0, 0.4, 0.3
    fleet = _make(1, psi=psi0, gamma=0.0, v=v)
    t = 20.0
    _run(fleet, t, np.full(1, phi), np.zeros(1), np.zeros((1, 3)))
    w = G_M_S2 * math.tan(phi) / v  # positive roll turns right (ψ̇ > 0)
    x = (v / w) * (math.sin(psi0 + w * t) - math.sin(psi0))
    y = -(v / w) * (math.cos(psi0 + w * t) - math.cos(psi0))
    assert fleet.state[0, 3] == pytest.approx(psi0 + w * t, rel=1e-12)
    assert fleet.state[0, 0] == pytest.approx(x, abs=1e-6)
    assert fleet.state[0, 1] == pytest.approx(y, abs=1e-6)


def test_flight_path_angle_follows_the_first_order_pitch_loop_exactly():
    kappa, g0, gc = 2.0, 0.0, 0.2
    fleet = _make(1, psi=0.0, gamma=g0, v=25.0, kappa=kappa)
    _run(fleet, 3.0, np.zeros(1), np.full(1, gc), np.zeros((1, 3)))
    assert fleet.state[0, 4] == pytest.approx(gc + (g0 - gc) * math.exp(-kappa * 3.0), rel=1e-12)


def test_turning_climb_with_wind_matches_a_tight_reference_integration():
    v, kappa, phi, gc, wind = 30.0, 1.0, -0.3, 0.15, np.array([5.0, -3.0, 1.0])
    psi0, g0 = 1.0, -0.1
    fleet = _make(2, psi=psi0, gamma=g0, v=v, kappa=kappa)
    _run(fleet, 8.0, np.full(2, phi), np.full(2, gc), np.tile(wind, (2, 1)))

    def rhs(_t, s):
        x, y, z, psi, gam = s
        return [v * math.cos(psi) * math.cos(gam) + wind[0],
                v * math.sin(psi) * math.cos(gam) + wind[1],
                v * math.sin(gam) + wind[2], G_M_S2 * math.tan(phi) / v, kappa * (gc - gam)]

    ref = solve_ivp(rhs, (0, 8.0), [0, 0, 100.0, psi0, g0], rtol=1e-12, atol=1e-12,
                    method="DOP853").y[:, -1]
    for i in range(2):
        np.testing.assert_allclose(fleet.state[i, :5], ref, atol=1e-6)
    assert fleet.state[0, 5] == v  # airspeed held


def test_non_finite_command_is_rejected_counted_and_the_last_command_held():
    fleet = _make(2, psi=0.0, gamma=0.0, v=30.0)
    fleet.step(TICK_US, np.array([0.2, 0.2]), np.zeros(2), np.zeros((2, 3)))
    before = fleet.state.copy()
    fleet.step(TICK_US, np.array([np.nan, 0.2]), np.array([0.0, np.inf]), np.zeros((2, 3)))
    assert fleet.rejected_commands == 2
    assert np.isfinite(fleet.state).all()
    # A vehicle's (φ_c, γ_c) pair is taken only when both are finite: both vehicles held their
    # previous pair and kept turning at the previous rate.
    rate = G_M_S2 * math.tan(0.2) / 30.0
    np.testing.assert_allclose(fleet.state[:, 3] - before[:, 3], rate * 2e-3, rtol=1e-12)


def test_roll_command_beyond_the_physical_limit_is_clipped_so_tan_stays_finite():
    fleet = _make(1, psi=0.0, gamma=0.0, v=30.0)
    fleet.step(TICK_US, np.array([math.pi / 2]), np.zeros(1), np.zeros((1, 3)))
    assert np.isfinite(fleet.state).all()


def test_bad_step_length_is_refused():
    fleet = _make(1, psi=0.0, gamma=0.0, v=30.0)
    with pytest.raises(ValueError, match="dt_us"):
        fleet.step(0, np.zeros(1), np.zeros(1), np.zeros((1, 3)))


def test_reset_restores_the_scenario_initial_state():
    sc = load_scenario("paper-b")
    fleet = KinematicFleet(sc)
    s0 = fleet.state.copy()
    np.testing.assert_array_equal(s0[:, 0:3], [v.position_m for v in sc.vehicles])
    _run(fleet, 1.0, np.full(3, 0.1), np.zeros(3), np.ones((3, 3)))
    fleet.reset()
    np.testing.assert_array_equal(fleet.state, s0)
    assert fleet.time_usec == 0


def test_step_allocates_no_array_memory():
    # 1000 vehicles: any temporary array in step() would be ≥ 8 kB; views and floats are far less.
    n = 1000
    fleet = _make(n, psi=0.1, gamma=0.05, v=30.0)
    phi = np.full(n, 0.1)
    gc = np.full(n, 0.02)
    wind = np.ones((n, 3))
    fleet.step(TICK_US, phi, gc, wind)
    tracemalloc.start()
    try:
        start, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(2000):
            fleet.step(TICK_US, phi, gc, wind)
        end, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - start < 4000
    assert end - start < 1000


def _reference_step(state, held, phi_c, gamma_c, wind, h, kappa):
    """Model (1) over h for one fleet, in plain Python floats, in the operation order of the
    numpy version the kernel replaced (issue 11): the kernel must give these very bits."""
    from sitl.kinematic import PHI_ABS_MAX_RAD
    bad = 0
    for i in range(len(state)):
        if math.isfinite(phi_c[i]) and math.isfinite(gamma_c[i]):
            held[i] = (max(min(phi_c[i], PHI_ABS_MAX_RAD), -PHI_ABS_MAX_RAD), gamma_c[i])
        else:
            bad += 1
    for i, (x, y, z, psi, gam, v) in enumerate(state):
        phi, gc = held[i]
        rate = math.tan(phi) * G_M_S2 / v
        dg = gam - gc
        acc = [0.0, 0.0, 0.0]
        for s, w in ((0.0, 1.0), (0.5 * h, 4.0), (h, 1.0)):
            psi_s = rate * s + psi
            gam_s = dg * math.exp(-kappa * s) + gc
            vcg = math.cos(gam_s) * v
            acc[0] += math.cos(psi_s) * vcg * w
            acc[1] += math.sin(psi_s) * vcg * w
            acc[2] += math.sin(gam_s) * v * w
        state[i] = [x + (acc[0] * (h / 6.0) + wind[i][0] * h),
                    y + (acc[1] * (h / 6.0) + wind[i][1] * h),
                    z + (acc[2] * (h / 6.0) + wind[i][2] * h),
                    psi + rate * h, gc + dg * math.exp(-kappa * h), v]
    return bad


def test_the_compiled_step_is_the_equations_bit_for_bit_with_bad_commands_and_odd_steps():
    fleet = _make(4, psi=0.3, gamma=0.05, v=30.0, kappa=1.7)
    state = fleet.state.tolist()
    held = [(0.0, 0.05)] * 4
    rng = np.random.default_rng(11)
    rejected = 0
    for k in range(3000):
        phi = rng.uniform(-2.0, 2.0, 4)        # beyond ±PHI_ABS_MAX_RAD too
        gam = rng.uniform(-0.4, 0.4, 4)
        wind = rng.normal(0.0, 4.0, (4, 3))
        if k % 7 == 0:
            phi[k % 4] = np.nan
        if k % 11 == 0:
            gam[(k + 1) % 4] = -np.inf
        dt_us = TICK_US if k % 3 else int(rng.integers(1, 50_000))
        fleet.step(dt_us, phi, gam, wind)
        rejected += _reference_step(state, held, phi.tolist(), gam.tolist(), wind.tolist(),
                                    dt_us * 1e-6, 1.7)
    assert fleet.rejected_commands == rejected > 0
    assert np.array_equal(fleet.state, np.array(state))  # every bit
