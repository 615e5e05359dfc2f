"""tools/analysis/shape.py: the formation's shape error, checked against geometry built by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_py.core.offsets import FormationOffsets
from firmware_py.core.paths import make_path
from firmware_py.scenario import load_scenario
from tools.analysis.shape import format_shape, shape_error_m, shape_summary


def _offsets(sc, t_s):
    """Δp[T, N, 3] of the scenario at the times t_s."""
    return FormationOffsets(sc.formation, sc.n_vehicles).positions_m(t_s)


@pytest.fixture(scope="module")
def paper_a():
    return load_scenario("paper-a")  # offsets that change at t = 6 s (a ramp)


def test_a_fleet_exactly_in_formation_has_no_shape_error_through_a_reconfiguration(paper_a):
    t = np.linspace(0.0, 14.0, 141)
    rng = np.random.default_rng(1)
    common = rng.normal(0.0, 500.0, (len(t), 1, 3))  # anywhere, on or off the path
    pos = common + _offsets(paper_a, t)
    assert np.max(shape_error_m(paper_a, t, pos)) < 1e-9


def test_one_uav_displaced_by_d_is_off_by_two_thirds_of_d_and_the_others_by_one_third(paper_a):
    t = np.array([0.0, 7.0, 12.0])  # before, during and after the offsets' ramp
    pos = _offsets(paper_a, t) + 100.0
    d = np.array([3.0, -4.0, 12.0])  # |d| = 13 m
    pos[:, 1] += d
    s = shape_error_m(paper_a, t, pos)
    np.testing.assert_allclose(s[:, 1], 13.0 * 2 / 3, rtol=1e-12)
    np.testing.assert_allclose(s[:, [0, 2]], 13.0 / 3, rtol=1e-12)


def test_zero_tracking_errors_at_different_path_parameters_are_a_shape_error(paper_a):
    """What Table III cannot see: every e_i = p_i − Δp_i − p0(θ_i) is exactly 0, but the UAVs'
    θ_i differ, so the formation is not kept. The shape error is the spread of p0(θ_i)."""
    path = make_path(paper_a.leader.path, paper_a.leader.params)
    t = np.array([2.0])
    theta = np.array([1.0, 1.3, 0.8])
    p0 = np.zeros((3, 3))
    d1, d2 = np.zeros(3), np.zeros(3)
    for i, th in enumerate(theta):
        path.eval_into(float(th), p0[i], d1, d2)
    pos = (_offsets(paper_a, t)[0] + p0)[None]  # e_i = 0 for every UAV
    s = shape_error_m(paper_a, t, pos)[0]
    np.testing.assert_allclose(s, np.linalg.norm(p0 - p0.mean(axis=0), axis=1), rtol=1e-12)
    assert s.min() > 1.0  # paper-a's path moves 32 m per rad in y: metres apart, all e_i = 0
    summary = shape_summary(paper_a, (1, 2, 3), np.array([20.0]), pos, theta[None])
    assert summary["theta_spread_final_rad"] == pytest.approx(0.5)


def test_a_sample_with_an_unknown_position_is_skipped_not_counted(paper_a):
    t = np.array([0.0, 20.0, 30.0, 40.0])  # transient_s of paper-a is below 20 s
    assert paper_a.scenario.transient_s < 20.0
    pos = _offsets(paper_a, t)
    pos[1, 0] += [0.0, 30.0, 0.0]  # 20 s: UAV 1 30 m off → 20 m
    pos[2, 2] += [0.0, 0.0, 90.0]  # 30 s: UAV 3 90 m off → 60 m, but UAV 2's position unknown
    pos[2, 1] = np.nan
    s = shape_error_m(paper_a, t, pos)
    assert np.isnan(s[2]).all() and np.isfinite(s[[0, 1, 3]]).all()
    summary = shape_summary(paper_a, (1, 2, 3), t, pos)
    assert summary["max_m"] == pytest.approx(20.0)  # the 60 m sample is not known: not counted
    assert summary["final_m"] == pytest.approx(0.0, abs=1e-9)
    assert summary["per_uav_max_m"]["1"] == pytest.approx(20.0)
    assert "theta_spread_final_rad" not in summary


def test_no_steady_state_sample_gives_nan_not_zero(paper_a):
    t = np.array([0.0])  # only the transient
    pos = _offsets(paper_a, t)
    summary = shape_summary(paper_a, (1, 2, 3), t, pos)
    assert math.isnan(summary["max_m"]) and summary["final_m"] == pytest.approx(0.0, abs=1e-9)
    line = format_shape("proposed", summary, paper_a.scenario.transient_s)
    assert "nan" not in line  # said in words, not as a number
    assert f"no sample after the {paper_a.scenario.transient_s:g} s transient" in line


def test_positions_of_the_wrong_shape_are_refused_in_one_line(paper_a):
    with pytest.raises(ValueError, match=r"expected \[T, N, 3\] with T = 2, got \[2, 3\]"):
        shape_error_m(paper_a, np.zeros(2), np.zeros((2, 3)))


def test_the_shape_among_the_uavs_flying_the_formation(paper_a):
    """`shape_error_among_m`: where all fly it is the fleet's shape error, bit for bit; a UAV
    that left is not in it (nor in the mean), and a sample with one UAV flying has none."""
    from tools.analysis.shape import shape_error_among_m

    t = np.array([0.0, 20.0, 30.0, 40.0])
    pos = _offsets(paper_a, t) + 50.0
    pos[:, 1] += [0.0, 0.0, 300.0]  # UAV 2 far off its slot all along
    pos[3, 2] += [6.0, 0.0, 0.0]  # 40 s: UAV 3 6 m off
    flying = np.ones((4, 3), dtype=bool)
    s_all = shape_error_m(paper_a, t, pos)
    assert shape_error_among_m(paper_a, t, pos, flying).tobytes() == s_all.tobytes()
    flying[2:, 1] = False  # UAV 2 left at 30 s
    flying[1, 1:] = False  # 20 s: UAV 1 alone
    s = shape_error_among_m(paper_a, t, pos, flying)
    assert s[0].tobytes() == s_all[0].tobytes() and np.isnan(s[1]).all()
    assert np.isnan(s[2:, 1]).all()
    np.testing.assert_allclose(s[2, [0, 2]], 0.0, atol=1e-9)  # the two that fly are in shape
    np.testing.assert_allclose(s[3, [0, 2]], 3.0, rtol=1e-12)  # 6 m apart: 3 m from their mean
    summary = shape_summary(paper_a, (1, 2, 3), t, pos, flying=flying)
    assert summary["left"] and summary["max_m"] > 190.0
    assert summary["flying_max_m"] == pytest.approx(3.0) == summary["flying_final_m"]
    line = format_shape("dob", summary, paper_a.scenario.transient_s)
    assert "among the UAVs still flying the formation max 3 m, 3 m at the end" in line
    whole = shape_summary(paper_a, (1, 2, 3), t, pos, flying=np.ones((4, 3), dtype=bool))
    assert not whole["left"] and whole["flying_max_m"] == whole["max_m"]
    assert "still flying" not in format_shape("dob", whole, paper_a.scenario.transient_s)
    with pytest.raises(ValueError, match=r"flying: expected \[T, N\] = \[4, 3\], got \[4, 2\]"):
        shape_error_among_m(paper_a, t, pos, flying[:, :2])
