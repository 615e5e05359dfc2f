"""Leader paths: analytic p0', p0'' against finite differences, including across the kink."""
import numpy as np
import pytest

from firmware_py.core.paths import make_path
from firmware_py.scenario import PATH_PARAMS


def _defaults(name):
    return {k: f.default for k, f in PATH_PARAMS[name].items()}


def _fd_check(path, thetas, h=1e-5, tol=1e-5):
    p = np.zeros(3); dp = np.zeros(3); ddp = np.zeros(3)
    for th in thetas:
        path.eval_into(th, p, dp, ddp)
        pp, dpp, _ = path.derivatives(th + h)
        pm, dpm, _ = path.derivatives(th - h)
        np.testing.assert_allclose(p, path.position(th))
        scale = 1.0 + np.abs(dp).max()
        assert np.abs((pp - pm) / (2 * h) - dp).max() < tol * scale, th
        scale2 = 1.0 + np.abs(ddp).max()
        assert np.abs((dpp - dpm) / (2 * h) - ddp).max() < tol * 10 * scale2, th


@pytest.mark.parametrize("name", list(PATH_PARAMS))
def test_derivatives_match_finite_differences(name):
    path = make_path(name, _defaults(name))
    _fd_check(path, np.linspace(-3.0, 9.0, 97))


def test_kink_is_c2_and_level_altitude_exact():
    prm = _defaults("paper_a_descent")
    path = make_path("paper_a_descent", prm)
    tk, b = prm["theta_kink_rad"], prm["kink_blend_rad"]
    # derivatives right inside and across the blend edges and the kink itself
    _fd_check(path, [tk - b - 1e-3, tk - b + 1e-3, tk - 0.2, tk, tk + 0.2, tk + b - 1e-3,
                     tk + b + 1e-3], h=1e-6, tol=1e-4)
    # continuity of p, p', p'' at the blend edges (C2): one-sided values agree
    for edge in (tk - b, tk + b):
        lo = path.derivatives(edge - 1e-9)
        hi = path.derivatives(edge + 1e-9)
        for a, c in zip(lo, hi):
            np.testing.assert_allclose(a, c, atol=1e-6)
    # before the blend: the paper's descent; after: level at z0 - descent * theta_kink
    p = path.position(1.0)
    assert p[2] == pytest.approx(prm["z0_m"] - prm["descent_m_per_rad"] * 1.0)
    p = path.position(tk + b + 2.0)
    assert p[2] == pytest.approx(prm["z0_m"] - prm["descent_m_per_rad"] * tk)
    # p'' is bounded by descent/(2b)·max S' = descent·15/(16 b): no Dirac left
    ddz = max(abs(path.derivatives(t)[2][2]) for t in np.linspace(tk - b, tk + b, 201))
    assert ddz <= prm["descent_m_per_rad"] * 15.0 / (16.0 * b) + 1e-9


def test_lissajous_tangent_scale():
    path = make_path("paper_b_lissajous", _defaults("paper_b_lissajous"))
    _, dp, _ = path.derivatives(0.0)
    assert dp[1] == pytest.approx(3000.0)  # the ~3000 m/rad that makes P_tau badly scaled


def test_unknown_path_and_zero_direction_are_refused():
    with pytest.raises(ValueError, match="unknown leader path"):
        make_path("nope", {})
    prm = _defaults("line"); prm.update(dx=0.0, dy=0.0, dz=0.0)
    with pytest.raises(ValueError, match="direction"):
        make_path("line", prm)


def test_deferred_kernels_same_numbers_in_python_and_compiled():
    """paths' and offsets' kernels run as Python until the compiled step is imported
    (blocks.compile_deferred); both modes execute the same source and give the same bits."""
    import firmware_py.core.formation  # noqa: F401 -- imports compile the deferred kernels
    from firmware_py.core import offsets, paths

    rng = np.random.default_rng(4)
    for name in PATH_PARAMS:
        path = make_path(name, _defaults(name))
        for th in rng.uniform(-3.0, 9.0, 200).tolist() + [3.9, 4.0, 4.1]:
            assert paths.path_eval(path.kind, path.pp, th) == \
                paths.path_eval.py_func(path.kind, path.pp, th)
    base = rng.normal(size=9); cht = np.array([1.0, 2.5]); delta = rng.normal(size=18)
    for t in rng.uniform(0.0, 6.0, 200):
        for i in range(3):
            assert offsets.offsets_eval(base, cht, delta, 3, 2.0, t, i) == \
                offsets.offsets_eval.py_func(base, cht, delta, 3, 2.0, t, i)
    assert type(paths.path_eval).__name__ == "CPUDispatcher"


@pytest.mark.parametrize("name", list(PATH_PARAMS))
def test_positions_over_a_series_are_the_evaluation_at_each_theta(name):
    """`positions` (one compiled call over θ[T, N], for the analyses) gives `position` at each θ
    bit for bit, and NaN where θ is not finite (a tick whose θ is unknown)."""
    path = make_path(name, _defaults(name))
    theta = np.random.default_rng(9).uniform(-3.0, 9.0, (50, 3))
    theta[[4, 17], [1, 2]] = np.nan
    theta[30, 0] = np.inf
    got = path.positions(theta)
    assert got.shape == (50, 3, 3)
    for k in range(50):
        for i in range(3):
            if np.isfinite(theta[k, i]):
                assert got[k, i].tobytes() == path.position(theta[k, i]).tobytes()
            else:
                assert np.isnan(got[k, i]).all()


@pytest.mark.parametrize("name", list(PATH_PARAMS))
def test_tangents_over_a_series_are_the_derivatives_at_each_theta(name):
    path = make_path(name, _defaults(name))
    theta = np.random.default_rng(10).uniform(-3.0, 9.0, 60)
    theta[[3, 40]] = np.nan
    p, dp = path.tangents(theta)
    for k, th in enumerate(theta):
        if np.isnan(th):
            assert np.isnan(p[k]).all() and np.isnan(dp[k]).all()
            continue
        p_k, dp_k, _ = path.derivatives(th)
        assert p[k].tobytes() == p_k.tobytes() and dp[k].tobytes() == dp_k.tobytes()
