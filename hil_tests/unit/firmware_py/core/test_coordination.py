"""Path-parameter coordination (core/coordination.py, controller.path_sync): a saturated consensus
on the neighbours' θ_j, an additive θ̇ correction and the matching airspeed correction; none is
the paper's law, untouched."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.coordination import PathSync, SyncOutput
from firmware_py.core.formation import ControlOutput, FormationController
from firmware_py.scenario import ScenarioError, load_scenario
from hil_tests.support.core_scenarios import fixed_neighbours, own_state, paper_b


def _sync(path_sync="consensus", gain=0.05, frac=0.05, theta_dot_max=0.05, n=3, index=0,
          **fields):
    """A PathSync of paper-b with these settings; `fields`: more `controller.path_sync_*`
    fields by their suffix (damping_s=…, lag_s=…)."""
    sc = paper_b(overrides={"controller.path_sync": path_sync,
                            "controller.path_sync_gain_1_s": gain,
                            "controller.path_sync_max_frac": frac,
                            "limits.theta_dot_max_rad_s": theta_dot_max,
                            **{f"controller.path_sync_{k}": v for k, v in fields.items()}})
    return PathSync(sc.controller, sc.limits, n, index)


A_ROW = np.array([0.0, 1.0, 1.0])


def test_consensus_is_the_laplacian_term_near_agreement():
    s, out = _sync(), SyncOutput()
    th = np.array([0.0, 0.1001, 0.0999])
    assert s.update(0.1, 0.01, 3000.0, th, A_ROW, out) == 0
    # Σ a_ij (θ_i − θ_j) = 0 here; a small lead over both neighbours slows this one down
    assert out.theta_dot_corr_rad_s == pytest.approx(0.0, abs=1e-15)
    s.update(0.1 + 1e-4, 0.01, 3000.0, th, A_ROW, out)
    assert out.theta_dot_corr_rad_s == pytest.approx(-0.05 * 2e-4, rel=1e-3)
    assert out.airspeed_corr_m_s == pytest.approx(3000.0 * out.theta_dot_corr_rad_s)
    assert out.neighbours == 2 and out.disagreement_rad == pytest.approx(1e-4)


def test_consensus_correction_is_saturated_to_a_fraction_of_theta_dot():
    s, out = _sync(frac=0.05), SyncOutput()
    th = np.array([0.0, 5.0, 5.0])  # far behind both neighbours
    s.update(0.0, 0.01, 3000.0, th, A_ROW, out)
    assert 0.0 < out.theta_dot_corr_rad_s <= 0.05 * 0.01
    assert out.theta_dot_corr_rad_s == pytest.approx(0.05 * 0.01, rel=1e-9)
    assert abs(out.airspeed_corr_m_s) <= 0.05 * 0.01 * 3000.0 + 1e-12  # ≤ 5 % of 30 m/s
    s.update(10.0, -0.01, 3000.0, th, A_ROW, out)  # ahead, flying the path backwards
    assert out.theta_dot_corr_rad_s == pytest.approx(-0.05 * 0.01, rel=1e-9)


def test_consensus_respects_theta_dot_max():
    s, out = _sync(frac=0.5, theta_dot_max=0.05), SyncOutput()
    th = np.array([0.0, 5.0, 5.0])
    s.update(0.0, 0.049, 3000.0, th, A_ROW, out)  # ϕ + c would exceed 0.05
    assert 0.049 + out.theta_dot_corr_rad_s <= 0.05 + 1e-15
    s.update(0.0, 0.05, 3000.0, th, A_ROW, out)  # at the limit: no push beyond it
    assert out.theta_dot_corr_rad_s == 0.0


def test_consensus_rejects_and_counts_a_non_finite_neighbour_theta():
    s, out = _sync(), SyncOutput()
    th = np.array([0.0, math.nan, 0.2])
    assert s.update(0.1, 0.01, 3000.0, th, A_ROW, out) == 1
    assert s.rejected == 1 and out.neighbours == 1
    assert out.disagreement_rad == pytest.approx(-0.1)  # only neighbour 2 used
    th[1] = math.inf
    assert s.update(0.1, 0.01, 3000.0, th, A_ROW, out) == 1 and s.rejected == 2


def test_consensus_drops_a_neighbour_with_zero_weight_and_has_no_term_alone():
    s, out = _sync(), SyncOutput()
    th = np.array([0.0, 3.0, 0.1])
    s.update(0.1, 0.01, 3000.0, th, np.array([0.0, 0.0, 1.0]), out)  # 1 dropped (invalid)
    assert out.neighbours == 1 and out.theta_dot_corr_rad_s == 0.0
    s.update(0.1, 0.01, 3000.0, th, np.zeros(3), out)  # nobody: no correction
    assert out.neighbours == 0 and out.theta_dot_corr_rad_s == 0.0
    assert out.airspeed_corr_m_s == 0.0


def test_path_sync_none_gives_no_correction():
    s, out = _sync("none"), SyncOutput()
    assert not s.enabled
    assert s.update(0.0, 0.01, 3000.0, np.array([0.0, 5.0, 5.0]), A_ROW, out) == 0
    assert out.theta_dot_corr_rad_s == 0.0 and out.airspeed_corr_m_s == 0.0


def test_path_sync_schema_rejects_unknown_mode_and_bad_ranges():
    for bad in ({"controller.path_sync": "average"}, {"controller.path_sync_max_frac": 0.0},
                {"controller.path_sync_max_frac": 0.6}, {"controller.path_sync_gain_1_s": -1.0}):
        with pytest.raises(ScenarioError):
            paper_b(overrides=bad)


def test_path_sync_defaults_per_scenario():
    for name in ("paper-a", "paper-b", "paper-b-rd"):
        assert load_scenario(name).controller.path_sync == "none"
    for name in ("jsbsim-a", "jsbsim-b"):
        assert load_scenario(name).controller.path_sync == "consensus"


def _run(sc, nbr_theta, ticks=50, index=0):
    c = FormationController(sc, index, "backstepping")
    out = ControlOutput()
    own = own_state(sc, index)
    nbr, valid, adj = fixed_neighbours()
    thetas = []
    for k in range(ticks):
        own[1] += 0.06
        if nbr_theta is None:
            c.update(k * 2000, own, nbr, valid, adj, out)
        else:
            c.update(k * 2000, own, nbr, valid, adj, out, nbr_theta=nbr_theta)
        thetas.append((out.theta_rad, out.theta_dot_rad_s, out.phi_c_rad, out.mu_rad_s2,
                       out.theta_sync_rad_s))
    return c, thetas


def test_path_sync_none_ignores_neighbour_theta_bit_for_bit():
    sc = paper_b()
    _, ref = _run(sc, None)
    _, got = _run(sc, np.array([0.0, 0.5, -0.3]))
    assert got == ref  # exact: the paper's law is untouched
    assert all(r[4] == 0.0 for r in ref)


def test_path_sync_correction_is_integrated_into_theta():
    sc = paper_b(overrides={"controller.path_sync": "consensus"})
    c_none, ref = _run(paper_b(), None, ticks=2)
    c, got = _run(sc, np.array([0.0, 1.0, 1.0]), ticks=2)  # both neighbours far ahead
    corr = got[0][4]
    assert corr > 0.0  # catch up
    assert corr == pytest.approx(0.05 * abs(got[0][1]), rel=1e-9)  # saturated at 5 % of ϕ
    # tick 1's θ: the paper's θ plus c·dt (the µ of the two runs differs from tick 0 on, through
    # the kinematics that see ϕ + c; their θ contribution ½µdt² is far below c·dt here)
    dtheta = got[1][0] - ref[1][0]
    assert dtheta == pytest.approx(corr * 0.002, rel=0.05)


def test_path_sync_update_allocates_nothing():
    import tracemalloc

    s, out = _sync(), SyncOutput()
    th = np.array([0.0, 0.2, 0.3])
    for _ in range(10):
        s.update(0.1, 0.01, 3000.0, th, A_ROW, out)
    tracemalloc.start(1)
    try:
        for k in range(2000):
            s.update(0.1 + 1e-5 * k, 0.01, 3000.0, th, A_ROW, out)
        snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    assert [t for t in snap.traces if t.domain == np.lib.tracemalloc_domain] == []


def test_closed_loop_passes_the_neighbours_theta_one_tick_old():
    from tools.flight.closed_loop import run_closed_loop

    seen = []  # (vehicle, tick time, nbr_theta copy, own θ out)

    class _Rec(FormationController):
        def update(self, t, own, nbr, valid, adj, out, nbr_theta=None):
            rc = super().update(t, own, nbr, valid, adj, out, nbr_theta=nbr_theta)
            seen.append((self.index, t, None if nbr_theta is None else nbr_theta.copy(),
                         out.theta_rad))
            return rc

    sc = paper_b(overrides={"controller.path_sync": "consensus", "scenario.duration_s": 0.02})
    run_closed_loop(sc, "backstepping", controller_factory=_Rec)
    by = {(i, t): (th_in, th_out) for i, t, th_in, th_out in seen}
    assert all(th_in is not None for th_in, _ in by.values())
    for (i, t), (th_in, _) in by.items():
        if t == 0:
            continue
        for j in range(3):
            if j != i:
                assert th_in[j] == by[(j, t - 2000)][1]  # θ_j published at the previous tick
    sc_none = paper_b(overrides={"scenario.duration_s": 0.01})
    seen.clear()
    run_closed_loop(sc_none, "backstepping", controller_factory=_Rec)
    assert all(th_in is None for _, _, th_in, _ in seen)  # none: not even passed


# --------------------------------------------------------------------------- damping (τ_d)
def _damped(damping_s):
    return _sync(frac=0.5, theta_dot_max=1.0, damping_s=damping_s)


def _drift(s, rate_rad_s, ticks, dt=0.002, a_row=A_ROW):
    """θ_i moving away from two fixed neighbours at `rate_rad_s`: the corrections c, per tick."""
    out, cs = SyncOutput(), []
    th = np.array([0.0, 0.1, 0.1])
    for k in range(ticks):
        s.update(0.1 + rate_rad_s * k * dt, 0.01, 3000.0, th, a_row, out, dt_s=dt)
        cs.append(out.theta_dot_corr_rad_s)
    return np.array(cs)


def test_no_damping_is_the_proportional_term_exactly():
    """τ_d = 0 (the schema default) is the term as it was: the same c, bit for bit, whatever
    dt says, and its state is never touched."""
    plain, zero = _sync(gain=0.05, frac=0.5, theta_dot_max=1.0), _damped(0.0)
    a, b = _drift(plain, 1e-4, 500), _drift(zero, 1e-4, 500)
    assert np.array_equal(a, b) and not zero.state.any()


def test_damping_adds_tau_times_the_rate_of_the_disagreement():
    """θ_i drifting away at r: D = 2 (θ_i − θ_j) grows at 2r, and after the 1 s filter the
    correction is k_θ (D + τ_d · 2r), against k_θ D without damping."""
    r, tau, dt, ticks = 1e-4, 5.0, 0.002, 5000  # 10 s: the filter has settled (e^-10)
    c_p = _drift(_damped(0.0), r, ticks, dt)
    c_d = _drift(_damped(tau), r, ticks, dt)
    extra = c_d[-1] - c_p[-1]
    assert extra == pytest.approx(-0.05 * tau * 2 * r, rel=1e-3)
    assert abs(c_d[0] - c_p[0]) == 0.0  # the first tick has no rate yet


def test_damping_gives_no_kick_when_the_neighbours_change():
    """A neighbour lost (or a topology switch) changes D at once: the rate starts again from 0
    instead of differentiating the step."""
    s, out = _damped(5.0), SyncOutput()
    th = np.array([0.0, 0.1, 0.3])
    for _ in range(100):  # agreement held: rate 0
        s.update(0.2, 0.01, 3000.0, th, A_ROW, out, dt_s=0.002)
    s.update(0.2, 0.01, 3000.0, th, np.array([0.0, 1.0, 0.0]), out, dt_s=0.002)  # UAV 3 gone
    plain = SyncOutput()
    _damped(0.0).update(0.2, 0.01, 3000.0, th, np.array([0.0, 1.0, 0.0]), plain, dt_s=0.002)
    assert out.theta_dot_corr_rad_s == plain.theta_dot_corr_rad_s  # D alone, no rate term
    assert s.state[1] == 0.0


def test_damping_restarts_after_dt_zero_and_after_no_neighbour():
    s, out = _damped(5.0), SyncOutput()
    _drift(s, 1e-4, 200)
    assert s.state[1] != 0.0
    s.update(0.5, 0.01, 3000.0, np.array([0.0, 0.1, 0.1]), A_ROW, out, dt_s=0.0)  # a rejoin
    assert s.state[1] == 0.0
    _drift(s, 1e-4, 200)
    s.update(0.5, 0.01, 3000.0, np.array([0.0, 0.1, 0.1]), np.zeros(3), out, dt_s=0.002)
    assert s.state[3] == 0.0 and out.theta_dot_corr_rad_s == 0.0  # nobody to agree with


def test_damping_schema_range():
    with pytest.raises(ScenarioError, match="path_sync_damping_s"):
        paper_b(overrides={"controller.path_sync_damping_s": -1.0})
    with pytest.raises(ScenarioError, match="path_sync_damping_s"):
        paper_b(overrides={"controller.path_sync_damping_s": float("nan")})


# --------------------------------------------------------------------------- the target's lag (τ_c)
def _lagged(lag_s):
    return _sync(frac=0.5, theta_dot_max=1.0, lag_s=lag_s)


def _held_step(s, ticks, dt=0.002, a_row=A_ROW):
    """θ_i held 0.01 rad ahead of both neighbours from the first tick: (c_t, ΔV) per tick."""
    out, cs, dvs = SyncOutput(), [], []
    th = np.array([0.0, 0.1, 0.1])
    for _ in range(ticks):
        s.update(0.11, 0.01, 3000.0, th, a_row, out, dt_s=dt)
        cs.append(out.theta_dot_corr_rad_s)
        dvs.append(out.airspeed_corr_m_s)
    return np.array(cs), np.array(dvs)


def test_no_lag_is_the_term_exactly():
    """τ_c = 0 (the schema default): the same c and ΔV as before, bit for bit; the lag's state
    is never touched."""
    plain, zero = _sync(gain=0.05, frac=0.5, theta_dot_max=1.0), _lagged(0.0)
    a, b = _held_step(plain, 300), _held_step(zero, 300)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert zero.state[4] == 0.0
    assert np.array_equal(b[1], 3000.0 * b[0])  # without a lag ΔV = |p0'| c


def test_lag_moves_the_target_through_a_first_order_lag_and_commands_the_vehicle_at_once():
    """A held disagreement commands c at once: ΔV = |p0'| c from the first tick, while the
    target's correction follows c (1 − e^(−t/τ_c)), 63 % at τ_c, exactly for a held command."""
    tau, dt = 1.0, 0.002
    c_cmd, dv_cmd = _held_step(_sync(gain=0.05, frac=0.5, theta_dot_max=1.0), 2000, dt)
    c_t, dv = _held_step(_lagged(tau), 2000, dt)
    assert np.array_equal(dv, dv_cmd)  # the vehicle's command is not lagged
    c = c_cmd[0]
    assert c < 0.0 and np.all(c_cmd == c)  # ahead of both: slow down, the same c every tick
    t = dt * np.arange(1, 2001)
    np.testing.assert_allclose(c_t, c * (1.0 - np.exp(-t / tau)), rtol=1e-9)
    assert c_t[499] == pytest.approx(c * (1.0 - math.exp(-1.0)), rel=1e-9)  # t = τ_c


def test_lag_holds_at_dt_zero_and_decays_with_no_neighbour():
    """dt = 0 (a rejoin's first step) does not move c_t; a vehicle left alone commands c = 0,
    and its target's correction decays to it through the same lag, not at once."""
    s, out = _lagged(1.0), SyncOutput()
    c_t, _ = _held_step(s, 500)
    held = c_t[-1]
    s.update(0.11, 0.01, 3000.0, np.array([0.0, 0.1, 0.1]), A_ROW, out, dt_s=0.0)
    assert out.theta_dot_corr_rad_s == held
    for _ in range(500):  # 1 s alone
        s.update(0.11, 0.01, 3000.0, np.array([0.0, 0.1, 0.1]), np.zeros(3), out, dt_s=0.002)
    assert out.airspeed_corr_m_s == 0.0 and out.neighbours == 0
    assert out.theta_dot_corr_rad_s == pytest.approx(held * math.exp(-1.0), rel=1e-9)


def test_lagged_target_stays_inside_theta_dot_max():
    """The band |ϕ + c_t| ≤ theta_dot_max holds for the lagged correction too, with ϕ changing
    under a correction that was built for the ϕ before."""
    s, out = _sync(frac=0.5, theta_dot_max=0.05, lag_s=1.0), SyncOutput()
    th = np.array([0.0, 5.0, 5.0])  # far behind: speed up, c > 0
    for _ in range(2000):
        s.update(0.0, 0.03, 3000.0, th, A_ROW, out, dt_s=0.002)
    assert out.theta_dot_corr_rad_s > 0.0
    s.update(0.0, 0.049, 3000.0, th, A_ROW, out, dt_s=0.002)  # ϕ near the limit now
    assert 0.049 + out.theta_dot_corr_rad_s <= 0.05 + 1e-15


def test_lag_schema_range():
    with pytest.raises(ScenarioError, match="path_sync_lag_s"):
        paper_b(overrides={"controller.path_sync_lag_s": -0.5})
    with pytest.raises(ScenarioError, match="path_sync_lag_s"):
        paper_b(overrides={"controller.path_sync_lag_s": float("inf")})


def test_lag_reaches_the_compiled_step():
    """Through FormationController: with τ_c the θ̇ correction the step applies starts at
    (1 − e^(−dt/τ_c)) of the unlagged one on the first tick with a dt, while the airspeed
    correction ΔV it hands the inner loop is the unlagged command."""
    theta = np.array([0.0, 1.0, 1.0])  # both neighbours far ahead: the saturated catch-up
    plain = paper_b(overrides={"controller.path_sync": "consensus"})
    lagged = paper_b(overrides={"controller.path_sync": "consensus",
                                "controller.path_sync_lag_s": 2.0})
    outs = {}
    for name, sc in (("plain", plain), ("lagged", lagged)):
        c = FormationController(sc, 0, "backstepping")
        own = own_state(sc, 0)
        nbr, valid, adj = fixed_neighbours()
        rows = []
        for k in range(3):
            out = ControlOutput()
            own[1] += 0.06
            assert c.update(k * 2000, own, nbr, valid, adj, out, nbr_theta=theta) == 0
            rows.append((out.theta_sync_rad_s, out.airspeed_corr_m_s))
        outs[name] = rows
    (c0, dv0), (c1, dv1) = outs["plain"][1], outs["lagged"][1]
    assert c0 > 0.0 and dv0 > 0.0
    assert outs["lagged"][0][0] == 0.0  # the first tick has no dt: c_t is held at 0
    assert c1 == pytest.approx(c0 * (1.0 - math.exp(-0.002 / 2.0)), rel=1e-6)
    assert dv1 == pytest.approx(dv0, rel=1e-6)
