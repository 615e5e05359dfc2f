"""A controller whose first tick comes after t = 0 (a firmware restarted in flight) places its
virtual target where the vehicle is; one that starts at t = 0 keeps the paper's θ0."""
import math

import numpy as np
import pytest

from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.scenario import load_scenario
from hil_tests.support.geometry import nearest_on_path


def _vehicle_near_path(sc, c, index, t_s, theta_true, off_m):
    """An own state on the target point p0(θ_true) + Δp(t) displaced by off_m, flying along the
    path at 30 m/s."""
    p, d1, _ = c.path.derivatives(theta_true)
    dp, dpd, dpdd = np.zeros(3), np.zeros(3), np.zeros(3)
    c.offsets.eval_into(t_s, index, dp, dpd, dpdd)
    psi = math.atan2(d1[1], d1[0])
    gamma = math.atan2(d1[2], math.hypot(d1[0], d1[1]))
    pos = p + dp + np.asarray(off_m)
    return np.array([pos[0], pos[1], pos[2], psi, gamma, 30.0])


@pytest.mark.parametrize("name,t_s,lag", [("jsbsim-b", 50.0, 0.93), ("paper-b", 30.0, 1.1),
                                          ("jsbsim-a", 60.0, 0.95), ("paper-a", 8.0, 0.9)])
def test_first_tick_in_flight_places_the_target_at_the_nearest_point(name, t_s, lag):
    # the placement itself, without a rejoin ramp (with one the law's first e is 0:
    # test_rejoin_ramp_starts_with_no_error_…)
    sc = load_scenario(name, {"controller.rejoin_ramp_s": 0.0})
    index = 1
    c = FormationController(sc, index)
    lead = sc.leader
    # The formation is not where θ0 + θ̇0·t would put it (lag ≠ 1), and the vehicle is off
    # its target by 4 m across the path.
    theta_true = lead.theta0_rad + lead.theta_dot0_rad_s * t_s * lag
    _, d1, _ = c.path.derivatives(theta_true)
    across = np.cross(d1, [0.0, 0.0, 1.0])
    across = 4.0 * across / np.linalg.norm(across)
    own = _vehicle_near_path(sc, c, index, t_s, theta_true, across)
    n = sc.n_vehicles
    out = ControlOutput()
    rc = c.update(int(t_s * 1e6), own, np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n), out)
    assert rc == 0 and c.rejoined_at_usec == int(t_s * 1e6)
    dp, dpd, dpdd = np.zeros(3), np.zeros(3), np.zeros(3)
    c.offsets.eval_into(t_s, index, dp, dpd, dpdd)
    th_grid, d_grid = nearest_on_path(c.path, own[:3] - dp, theta_true, 0.5, 200_001)
    assert float(np.linalg.norm(out.e_m)) == pytest.approx(d_grid, abs=0.05)
    assert float(np.linalg.norm(out.e_m)) == pytest.approx(4.0, abs=0.2)
    speed = float(np.linalg.norm(d1))
    assert abs(c.theta.theta - th_grid) * speed < 0.1  # metres along the path
    # θ̇: the vehicle's speed along the path, 30 m/s over |p0'|
    assert c.theta.phi == pytest.approx(min(30.0 / speed, sc.limits.theta_dot_max_rad_s), rel=0.02)


@pytest.mark.parametrize("name", ["paper-b", "jsbsim-b"])
def test_first_tick_at_zero_keeps_the_papers_initial_condition(name):
    sc = load_scenario(name)
    c = FormationController(sc, 0)
    n = sc.n_vehicles
    v = sc.vehicles[0]
    own = np.array([*v.position_m, v.psi_rad, v.gamma_rad, v.airspeed_m_s])
    out = ControlOutput()
    c.update(0, own, np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n), out)
    assert c.rejoined_at_usec == -1
    assert c.theta.theta == sc.leader.theta0_rad
    assert out.theta_rad == sc.leader.theta0_rad


def _far_off_start(ramp_s, t_s=50.0, across_m=0.0, heading_off_rad=0.0, over=None):
    """jsbsim-b's UAV 2, first tick at t_s (a restarted firmware), `across_m` metres across the
    path from its target point and its heading `heading_off_rad` off the path's. The ramp is
    `ramp_s` long whatever the error, and no gate (unless `over` says otherwise)."""
    fields = {"controller.rejoin_ramp_s": ramp_s, "controller.rejoin_ramp_speed_m_s": 0.0,
              "controller.rejoin_gate_m": 0.0}
    fields.update(over or {})
    sc = load_scenario("jsbsim-b", fields)
    index = 1
    c = FormationController(sc, index)
    lead = sc.leader
    theta_true = lead.theta0_rad + lead.theta_dot0_rad_s * t_s
    _, d1, _ = c.path.derivatives(theta_true)
    across = np.cross(d1, [0.0, 0.0, 1.0])
    own = _vehicle_near_path(sc, c, index, t_s, theta_true,
                             across_m * across / np.linalg.norm(across))
    own[3] += heading_off_rad
    return sc, c, own


def test_rejoin_ramp_starts_with_no_error_and_hands_over_the_whole_error_at_its_end():
    # 30 m across the path and 25° off its heading: without the ramp the law sees e ≈ 30 m at
    # once (and saturates); with it the law sees e = 0, and the vehicle's own target reaches its
    # slot along the ramp, the ramp off at T. The velocity error is the law's from the start.
    T = 20.0
    rest = {"controller.rejoin_ramp_start": "rest"}
    sc, c, own = _far_off_start(T, across_m=30.0, heading_off_rad=math.radians(25.0), over=rest)
    _, c0, own0 = _far_off_start(0.0, across_m=30.0, heading_off_rad=math.radians(25.0),
                                 over=rest)
    n = sc.n_vehicles
    out, out0 = ControlOutput(), ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    t0_us = 50_000_000
    assert c0.update(t0_us, own0, *args, out0) == 0
    assert float(np.linalg.norm(out0.e_m)) == pytest.approx(30.0, abs=1.0)
    assert c0.rejoin_ramp_active == 0
    assert c.update(t0_us, own, *args, out) == 0
    assert c.rejoin_ramp_active == 1
    assert float(np.linalg.norm(out.e_m)) < 1e-9
    row, row0 = np.zeros((4, 3)), np.zeros((4, 3))
    c.publish_into(row)  # e, f̃, ė, f̃̇
    c0.publish_into(row0)
    assert np.allclose(row[2], row0[2])  # the ramp starts at rest: ė is the rejoin's own
    # the same vehicle held where it is: half the error at mid-ramp, all of it at the end
    c.update(t0_us + int(T / 2 * 1e6), own, *args, out)
    assert c.rejoin_ramp_active == 1
    t_end_us = t0_us + int(T * 1e6)
    c.update(t_end_us - 2000, own, *args, out)
    assert c.rejoin_ramp_active == 1
    c.update(t_end_us, own, *args, out)
    assert c.rejoin_ramp_active == 0


def test_rejoin_ramp_is_the_offsets_smoothstep_with_its_derivatives():
    from firmware_py.core import blocks as B
    from firmware_py.core.formation import _with_rejoin_ramp

    F = np.zeros(B.F_FIXED)
    I = np.zeros(B.I_SIZE, dtype=np.int64)
    T = 10.0
    F[B.RJ_T_S] = T  # this rejoin's duration (rejoin sets it from RJ_RAMP_S and the top speed)
    F[B.RJ_T0_S] = 3.0
    e0 = np.array([12.0, -5.0, 2.0])
    F[B.RJ_E0:B.RJ_E0 + 3] = e0
    I[B.I_RJ_ACTIVE] = 1
    zero = (0.0,) * 9
    at = lambda t: np.array(_with_rejoin_ramp(F, I, zero, t))  # noqa: E731
    assert np.allclose(at(3.0), np.r_[e0, 0, 0, 0, 0, 0, 0])  # the error, at rest
    assert np.allclose(at(8.0)[:3], e0 / 2)  # the smoothstep's midpoint
    h = 1e-4
    for t in (3.5, 6.0, 9.0, 12.9):
        r = at(t)
        assert np.allclose((at(t + h)[:3] - at(t - h)[:3]) / (2 * h), r[3:6], atol=1e-6)
        assert np.allclose((at(t + h)[3:6] - at(t - h)[3:6]) / (2 * h), r[6:], atol=1e-5)
    assert np.abs(np.array([at(3.0 + T * k / 200)[6:] for k in range(200)])).max() <= \
        5.78 * np.abs(e0).max() / T ** 2  # the demand the docstring promises
    assert np.allclose(at(13.0 - 1e-9), 0.0, atol=1e-6)  # C2 into the slot
    assert I[B.I_RJ_ACTIVE] == 1
    assert np.array_equal(at(13.0), np.zeros(9)) and I[B.I_RJ_ACTIVE] == 0


def test_rejoin_ramp_from_velocity_starts_with_no_velocity_error_and_keeps_its_turn():
    """rejoin_ramp_start = velocity: 30 m across the path and 25° off its heading, the law sees
    e = 0 and ė = 0 at the rejoin (from rest it sees the vehicle's ~13 m/s across the path);
    the ramp's velocity part takes Tv = 3.94·|v0| / (¾·g·tan φ_max) (its acceleration at most
    that share of a turn at the bank limit), and the ramp ends when both parts have."""
    from firmware_py.core import blocks as B
    from firmware_py.core.commands import G_M_S2
    from firmware_py.core.formation import HERMITE_PEAK_ACCEL, REJOIN_ACCEL_SHARE

    T = 20.0
    sc, c, own = _far_off_start(T, across_m=30.0, heading_off_rad=math.radians(25.0),
                                over={"controller.rejoin_ramp_start": "velocity"})
    _, cr, ownr = _far_off_start(T, across_m=30.0, heading_off_rad=math.radians(25.0),
                                 over={"controller.rejoin_ramp_start": "rest"})
    n = sc.n_vehicles
    out, outr = ControlOutput(), ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    t0_us = 50_000_000
    assert c.update(t0_us, own, *args, out) == 0 and cr.update(t0_us, ownr, *args, outr) == 0
    row, rowr = np.zeros((4, 3)), np.zeros((4, 3))
    c.publish_into(row)  # e, f̃, ė, f̃̇
    cr.publish_into(rowr)
    assert float(np.linalg.norm(row[0])) < 1e-9 and float(np.linalg.norm(row[2])) < 1e-9
    v0 = float(np.linalg.norm(rowr[2]))  # from rest, ė is the vehicle's own velocity error
    assert v0 == pytest.approx(30.0 * math.sin(math.radians(25.0)), rel=0.05)
    assert np.allclose(c.F[B.RJ_V0:B.RJ_V0 + 3], rowr[2])
    a_share = REJOIN_ACCEL_SHARE * G_M_S2 * math.tan(sc.limits.phi_max_rad)
    assert c.F[B.RJ_TV_S] == pytest.approx(HERMITE_PEAK_ACCEL * v0 / a_share, rel=1e-9)
    assert c.F[B.RJ_T_S] == max(T, c.F[B.RJ_TV_S])
    assert cr.F[B.RJ_V0:B.RJ_V0 + 3].tolist() == [0.0, 0.0, 0.0]  # from rest: no velocity part


def test_rejoin_ramp_velocity_part_is_the_quintic_hermite_with_its_derivatives():
    """r = e0·(1 − s(τ)) + v0·Tv·H1(τv): r(0) = e0, ṙ(0) = v0, r̈(0) = 0, all three 0 at the end,
    the analytic derivatives those of r, |r̈| of the velocity part ≤ HERMITE_PEAK_ACCEL·|v0|/Tv;
    the velocity part done at Tv while the error part goes on to T."""
    from firmware_py.core import blocks as B
    from firmware_py.core.formation import HERMITE_PEAK_ACCEL, _with_rejoin_ramp

    F = np.zeros(B.F_FIXED)
    I = np.zeros(B.I_SIZE, dtype=np.int64)
    T, Tv, t0 = 30.0, 12.0, 3.0
    F[B.RJ_T_S] = T
    F[B.RJ_TV_S] = Tv
    F[B.RJ_T0_S] = t0
    e0, v0 = np.array([12.0, -5.0, 2.0]), np.array([-9.0, 14.0, -1.5])
    F[B.RJ_E0:B.RJ_E0 + 3] = e0
    F[B.RJ_V0:B.RJ_V0 + 3] = v0
    I[B.I_RJ_ACTIVE] = 1
    zero = (0.0,) * 9
    at = lambda t: np.array(_with_rejoin_ramp(F, I, zero, t))  # noqa: E731
    assert np.allclose(at(t0), np.r_[e0, v0, 0, 0, 0])
    h = 1e-4
    for t in (3.5, 6.0, 9.0, 14.9, 15.1, 25.0):
        r = at(t)
        assert np.allclose((at(t + h)[:3] - at(t - h)[:3]) / (2 * h), r[3:6], atol=1e-6)
        assert np.allclose((at(t + h)[3:6] - at(t - h)[3:6]) / (2 * h), r[6:], atol=1e-5)
    F_e = F.copy()
    F_e[B.RJ_V0:B.RJ_V0 + 3] = 0.0  # the error part alone
    at_e = lambda t: np.array(_with_rejoin_ramp(F_e, I, zero, t))  # noqa: E731
    part_v = np.array([at(t0 + Tv * k / 400)[6:] - at_e(t0 + Tv * k / 400)[6:]
                       for k in range(401)])
    assert np.abs(part_v).max() <= HERMITE_PEAK_ACCEL * np.abs(v0).max() / Tv * 1.0001
    assert np.abs(part_v).max() >= 0.99 * HERMITE_PEAK_ACCEL * np.abs(v0).max() / Tv
    assert np.allclose(at(t0 + Tv - 1e-9), at_e(t0 + Tv - 1e-9), atol=1e-6)  # C2 at Tv
    assert np.array_equal(at(t0 + Tv + 1.0), at_e(t0 + Tv + 1.0))
    assert np.allclose(at(t0 + T - 1e-9), 0.0, atol=1e-6)
    assert np.array_equal(at(t0 + T), np.zeros(9)) and I[B.I_RJ_ACTIVE] == 0


def test_rejoin_ramp_is_on_for_the_airframes_and_off_for_the_paper():
    """The paper's scenarios keep the paper's rejoin (none: θ placed, the whole error at once);
    the JSBSim ones fly back along the 20 s ramp (docs/controller.md "Rejoin")."""
    for name in ("paper-a", "paper-b"):
        assert load_scenario(name).controller.rejoin_ramp_s == 0.0
    for name in ("jsbsim-a", "jsbsim-b"):
        assert load_scenario(name).controller.rejoin_ramp_s == 20.0


def _ramp_speed_max_m_s(c, t0_s):
    """The most speed the rejoin ramp under way asks for (|ṙ| over its duration)."""
    from firmware_py.core import blocks as B
    from firmware_py.core.formation import _with_rejoin_ramp

    F, I = c.F.copy(), c.IB.copy()
    T = F[B.RJ_T_S]
    return max(float(np.linalg.norm(_with_rejoin_ramp(F, I, (0.0,) * 9, t0_s + T * k / 400)[3:6]))
               for k in range(400))


@pytest.mark.parametrize("across_m,expect_T_s", [(20.0, 20.0), (60.0, 1.875 * 60.0 / 2.5)])
def test_rejoin_ramp_is_stretched_to_keep_within_its_top_speed(across_m, expect_T_s):
    """rejoin_ramp_speed_m_s = 2.5: from 20 m the 20 s ramp asks for 1.9 m/s and is kept; from
    60 m it would ask for 5.6 m/s and is stretched to 45 s, which asks for 2.5 m/s."""
    from firmware_py.core import blocks as B

    sc, c, own = _far_off_start(20.0, across_m=across_m,
                                over={"controller.rejoin_ramp_speed_m_s": 2.5})
    n = sc.n_vehicles
    out = ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    t0_us = 50_000_000
    assert c.update(t0_us, own, *args, out) == 0
    assert c.F[B.RJ_T_S] == pytest.approx(expect_T_s, rel=1e-3)
    assert c.rejoin_error_m == pytest.approx(across_m, abs=0.5)  # what the GCS is told
    assert _ramp_speed_max_m_s(c, 50.0) <= max(2.5, 1.875 * across_m / 20.0) * 1.001
    t_end_us = t0_us + int(round(expect_T_s * 1e6))
    c.update(t_end_us - 2000, own, *args, out)
    assert c.rejoin_ramp_active == 1
    c.update(t_end_us + 2000, own, *args, out)
    assert c.rejoin_ramp_active == 0
    # speed 0: the ramp takes rejoin_ramp_s whatever the error
    _, c0, own0 = _far_off_start(20.0, across_m=across_m)
    c0.update(t0_us, own0, *args, out)
    assert c0.F[B.RJ_T_S] == 20.0
    # no ramp: the rejoin's error is the law's first |e|
    _, cn, ownn = _far_off_start(0.0, across_m=across_m)
    cn.update(t0_us, ownn, *args, out)
    assert cn.rejoin_error_m == pytest.approx(float(np.linalg.norm(out.e_m)))


def _gated(over=None):
    fields = {"controller.rejoin_gate_m": 10.0}
    fields.update(over or {})
    return _far_off_start(20.0, across_m=30.0, over=fields)


def test_rejoin_gate_holds_a_vehicle_out_until_its_ramp_is_flown_and_it_is_in_its_slot():
    """rejoin_gate_m = 10: out of the formation (`joining`) from its first tick; still out at
    the ramp's end while 30 m off; in once within 10 m; latched."""
    sc, c, own = _gated()
    n = sc.n_vehicles
    out = ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    t0_us = 50_000_000
    assert c.update(t0_us, own, *args, out) == 0
    assert c.joining and c.rejoin_ramp_active == 1
    assert float(np.linalg.norm(out.e_m)) < 1e-9  # in the ramp's own slot: e = 0, still out
    c.update(t0_us + 21_000_000, own, *args, out)  # the ramp done, held where it was: 30 m off
    assert c.rejoin_ramp_active == 0 and c.joining
    assert float(np.linalg.norm(out.e_m)) > 10.0
    # one tick later in its slot: its own state 4 m across the path from its target point
    t_in_s = 71.002
    theta = float(c.theta.theta)
    _, d1, _ = c.path.derivatives(theta)
    across = np.cross(d1, [0.0, 0.0, 1.0])
    own_in = _vehicle_near_path(sc, c, 1, t_in_s, theta, 4.0 * across / np.linalg.norm(across))
    c.update(int(t_in_s * 1e6), own_in, *args, out)
    assert float(np.linalg.norm(out.e_m)) < 10.0
    assert not c.joining
    c.update(int(t_in_s * 1e6) + 2000, own, *args, out)  # far again: in stays in
    assert not c.joining


def test_rejoin_gate_counts_the_distance_along_the_path_to_the_neighbours_theta():
    """In its slot across the path (e = 0 after the ramp) but 30 m behind its neighbours along
    it (their θ): still out; level with them: in."""
    sc, c, own = _gated({"controller.rejoin_ramp_s": 0.0})  # no ramp: the gate at once
    n = sc.n_vehicles
    out = ControlOutput()
    valid = np.zeros(n, bool)
    valid[0] = True
    adj = np.zeros(n)
    adj[0] = 1.0
    t_us = 50_000_000
    own_on = own.copy()
    lead = sc.leader
    theta_true = lead.theta0_rad + lead.theta_dot0_rad_s * 50.0
    own_on[:] = _vehicle_near_path(sc, c, 1, 50.0, theta_true, np.zeros(3))
    speed = float(np.linalg.norm(c.path.derivatives(theta_true)[1]))
    theta_nbr = np.zeros(n)
    theta_nbr[0] = theta_true + 30.0 / speed  # 30 m ahead along the path
    c.update(t_us, own_on, np.zeros((n, 4, 3)), valid, adj, out, nbr_theta=theta_nbr)
    assert float(np.linalg.norm(out.e_m)) < 1.0 and c.joining
    theta_nbr[0] = float(c.theta.theta) + 2.0 / speed  # 2 m ahead
    c.update(t_us + 2000, own_on, np.zeros((n, 4, 3)), valid, adj, out, nbr_theta=theta_nbr)
    assert not c.joining


def test_no_gate_no_joining_and_a_running_law_is_out_from_its_rejoin_request():
    sc, c, own = _far_off_start(20.0, across_m=30.0)  # gate 0
    n = sc.n_vehicles
    out = ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    c.update(50_000_000, own, *args, out)
    assert not c.joining
    _, g, own_g = _gated()
    assert not g.joining
    g.request_rejoin()  # re-armed: out at once, so that the NBR row of this tick says so
    assert g.joining
    g.update(50_000_000, own_g, *args, out)
    assert g.joining
    g.reset()
    assert not g.joining


def test_rejoin_gate_and_top_speed_are_on_for_the_airframes_and_off_for_the_paper():
    for name in ("paper-a", "paper-b"):
        ctl = load_scenario(name).controller
        assert ctl.rejoin_gate_m == 0.0 and ctl.rejoin_ramp_speed_m_s == 0.0
    for name in ("jsbsim-a", "jsbsim-b"):
        ctl = load_scenario(name).controller
        assert ctl.rejoin_gate_m == 10.0 and ctl.rejoin_ramp_speed_m_s == 2.5
        assert ctl.rejoin_ramp_start == "velocity"


def test_the_rejoin_fields_are_mavlink_parameters_and_a_gate_set_to_0_lets_it_in():
    """FORM_RJ_RAMP, FORM_RJ_SPD, FORM_RJ_GATE and FORM_RJ_START serve the four fields (defaults the
    scenario's) and reach the law between ticks; a vehicle still joining when its gate is set
    to 0 is in the formation on the next tick (not held until its error is exactly 0)."""
    from firmware_py.core import blocks as B
    from firmware_py.core.params import param_defaults

    sc, c, own = _gated()
    p = param_defaults(sc, 2)
    assert (p.FORM_RJ_RAMP, p.FORM_RJ_SPD, p.FORM_RJ_GATE) == (20.0, 0.0, 10.0)
    assert p.FORM_RJ_START == 1 and c.F[B.RJ_FROM_VELOCITY] == 1.0  # "velocity", as an index
    n = sc.n_vehicles
    out = ControlOutput()
    args = (np.zeros((n, 4, 3)), np.zeros(n, bool), np.zeros(n))
    c.update(50_000_000, own, *args, out)
    c.update(71_000_000, own, *args, out)  # ramp done, 30 m off: still out
    assert c.joining
    p.FORM_RJ_RAMP, p.FORM_RJ_SPD, p.FORM_RJ_GATE, p.FORM_RJ_START = 30.0, 1.5, 0.0, 0
    c.apply_params(p)
    assert (c.F[B.RJ_RAMP_S], c.F[B.RJ_SPEED_M_S], c.F[B.RJ_GATE_M]) == (30.0, 1.5, 0.0)
    assert c.F[B.RJ_FROM_VELOCITY] == 0.0  # from rest, from the next rejoin
    c.update(71_002_000, own, *args, out)
    assert not c.joining
