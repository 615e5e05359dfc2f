"""Backstepping: G and F against finite differences of f, and the guards of (13)."""
import math

import numpy as np
import pytest

from firmware_py.core.backstepping import Backstepping, damped_solve, kinematics
from firmware_py.core.paths import make_path
from firmware_py.scenario import PATH_PARAMS, Section


def _path(name):
    return make_path(name, {k: f.default for k, f in PATH_PARAMS[name].items()})


def _f(path, V, psi, gam, theta, phi):
    _, dp, ddp = path.derivatives(theta)
    f, F, G = kinematics(V, psi, gam, dp, ddp, phi)
    return np.array(f), np.array(F), np.array(G).reshape(3, 3)


@pytest.mark.parametrize("name", ["paper_b_lissajous", "paper_a_descent", "line"])
def test_G_and_F_match_finite_differences_along_a_trajectory(name):
    """ḟ = F + G u along (ψ̇, γ̇, ϕ̇) = u, θ̇ = ϕ: central differences of f in time."""
    path = _path(name)
    rng = np.random.default_rng(3)
    V = 30.0
    for _ in range(20):
        psi, gam = rng.uniform(-3, 3), rng.uniform(-0.4, 0.4)
        theta, phi = rng.uniform(0.0, 8.0), rng.uniform(-1.0, 1.0)
        u = rng.uniform(-1, 1, 3)
        h = 1e-6

        def at(t, psi=psi, gam=gam, theta=theta, phi=phi, u=u):
            return _f(path, V, psi + u[0] * t, gam + u[1] * t,
                      theta + phi * t + 0.5 * u[2] * t * t, phi + u[2] * t)[0]
        fdot_fd = (at(h) - at(-h)) / (2 * h)
        _, F, G = _f(path, V, psi, gam, theta, phi)
        np.testing.assert_allclose(F + G @ u, fdot_fd, rtol=1e-5,
                                   atol=1e-4 * (1 + abs(fdot_fd).max()))


def _bs(guard=0.05, eps=1e-3, k3=100.0, cross_k3=10.0):
    return Backstepping(Section("controller", {"k1": 100.0, "k2": 0.1, "k3": k3,
                                               "ftilde_guard_m_s": guard, "g_min_singular": eps,
                                               "cross_gain_max_k3": cross_k3}))


def test_damped_inverse_equals_inverse_when_well_conditioned():
    rng = np.random.default_rng(1)
    for _ in range(50):
        G = rng.normal(size=(3, 3)) * 30
        if np.linalg.cond(G) > 1e3:
            continue
        v = rng.normal(size=3)
        x = np.array(damped_solve(tuple(G.ravel()), *v, 1e-3))
        exact = np.linalg.solve(G, v)
        # each singular value s is inverted as s/(s²+ε²): relative error ≤ (ε/s_min)²
        s_min = np.linalg.svd(G, compute_uv=False).min()
        bound = (1e-3 / s_min) ** 2 * np.linalg.norm(exact) * 1.01 + 1e-13
        assert np.linalg.norm(x - exact) <= bound


def test_near_singular_G_gives_finite_bounded_output():
    """UAV flying perpendicular to the path tangent: det G → 0."""
    eps = 1e-3
    # ψ = 0 (north), path tangent p0' = (0, 3000, 0) (east): v̂ · p0' = 0 ⇒ G singular
    f, F, G = kinematics(30.0, 0.0, 0.0, (0.0, 3000.0, 0.0), (0.0, 0.0, 0.0), 0.01)
    assert abs(np.linalg.det(np.array(G).reshape(3, 3))) < 1e-6
    v = (100.0, -50.0, 20.0)
    x = damped_solve(G, *v, eps)
    assert all(math.isfinite(c) for c in x)
    assert np.linalg.norm(x) <= np.linalg.norm(v) / (2 * eps) + 1e-9
    # and the full feedback stays finite
    u = _bs(eps=eps).feedback(G, F, (1.0, 2.0, 3.0), (0.5, 0.1, 0.0), (0.0,) * 3, (0.1, 0, 0),
                              (0.0,) * 3)
    assert all(math.isfinite(c) for c in u)
    assert np.linalg.norm(u) < 1e7


def test_ftilde_guard_as_norm_goes_to_zero():
    bs = _bs(guard=0.05)
    G = tuple((np.eye(3) * 30).ravel())
    e = (5.0, -3.0, 1.0)
    s_ft = (2.0, -1.0, 0.5)
    outs = []
    for n in (1e-1, 1e-3, 1e-8, 1e-300, 0.0):
        ft = (n, 0.0, 0.0)
        u = bs.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), s_ft, (0, 0, 0))
        assert all(math.isfinite(c) for c in u)
        outs.append(np.array(u))
    # bounded as ‖f̃‖ → 0 and continuous: the guarded cross term vanishes with f̃
    assert max(np.linalg.norm(o) for o in outs) < 10.0
    np.testing.assert_allclose(outs[-2], outs[-1], atol=1e-12)
    # above the guard, the term is the paper's exact f̃/‖f̃‖²
    ft = (0.3, 0.1, 0.0)
    u = np.array(bs.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), s_ft, (0, 0, 0)))
    n2 = 0.3 ** 2 + 0.1 ** 2
    cross = 0.1 * np.dot(e, s_ft) / n2
    v = 0.1 * np.array(s_ft) + cross * np.array(ft) + 100.0 * np.array(ft) + np.array(e)
    # G = 30 I: the damped inverse differs from 1/30 by the factor 1/(1 + ε²/900)
    np.testing.assert_allclose(u, -np.linalg.solve(np.array(G).reshape(3, 3), v), rtol=1e-8)
    assert bs.guard_active == 4  # the four calls below the guard (0.1 is above)


def _v_of(bs, cross, e, ft, s_ft):
    """v of (13) for G = 30 I and zero F, s_e, ḟ_id, with the cross-coupling gain `cross`."""
    return (bs.k2 * np.array(s_ft) + cross * np.array(ft) + bs.k3 * np.array(ft) + np.array(e))


def test_cross_coupling_gain_is_capped_at_cross_gain_max_k3_times_k3():
    """A rejoin's case (docs/controller.md "Rejoin"): the own f̃ small, e and the neighbours' f̃
    not, jsbsim-b's k2 = 0.1, k3 = 0.6. The term's gain k2 eᵀΣ(f̃_i − f̃_j)/g² is 4520/s, 9 per
    2 ms tick; capped, it is 10·k3 = 6/s with its sign, and the cap is counted."""
    G = tuple((np.eye(3) * 30).ravel())
    A = np.eye(3) * 30
    e = (7.8, 7.4, -5.65)
    ft = (-0.002, 0.004, 0.005)           # own f̃ under the 0.05 m/s guard
    s_ft = (6.05, 4.64, -5.58)            # Σ a (f̃_i − f̃_j): the neighbours' f̃ of ~4.6 m/s
    raw = 0.1 * np.dot(e, s_ft) / 0.05 ** 2
    assert 4000 < raw < 5000
    capped = _bs(k3=0.6, cross_k3=10.0)
    u = np.array(capped.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), s_ft, (0, 0, 0)))
    np.testing.assert_allclose(u, -np.linalg.solve(A, _v_of(capped, 6.0, e, ft, s_ft)),
                               rtol=1e-8)
    assert capped.cross_capped == 1
    # the opposite sign keeps its sign
    neg = tuple(-x for x in s_ft)
    u = np.array(capped.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), neg, (0, 0, 0)))
    np.testing.assert_allclose(u, -np.linalg.solve(A, _v_of(capped, -6.0, e, ft, neg)),
                               rtol=1e-8)
    assert capped.cross_capped == 2
    # 0: the paper's term, uncapped
    literal = _bs(k3=0.6, cross_k3=0.0)
    u = np.array(literal.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), s_ft, (0, 0, 0)))
    np.testing.assert_allclose(u, -np.linalg.solve(A, _v_of(literal, raw, e, ft, s_ft)),
                               rtol=1e-8)
    assert literal.cross_capped == 0
    # under the cap the term is the paper's, bit for bit
    small, ft_big = (0.5, 0.2, -0.1), (1.0, 1.0, 1.0)
    assert abs(0.1 * np.dot(e, small) / 3.0) < 0.6 * 10  # ‖f̃‖² = 3: the gain is 0.2/s
    a = literal.feedback(G, (0, 0, 0), e, ft_big, (0, 0, 0), small, (0, 0, 0))
    b = capped.feedback(G, (0, 0, 0), e, ft_big, (0, 0, 0), small, (0, 0, 0))
    assert a == b and capped.cross_capped == 2
    capped.reset()
    assert capped.cross_capped == 0


def test_cross_coupling_cap_follows_k3():
    """The cap is a multiple of k3, so a k3 tuned in flight (FORM_K3) moves it."""
    G = tuple((np.eye(3) * 30).ravel())
    e, ft, s_ft = (7.8, 7.4, -5.65), (-0.002, 0.004, 0.005), (6.05, 4.64, -5.58)
    bs = _bs(k3=0.6, cross_k3=10.0)
    bs.k3 = 2.0
    u = np.array(bs.feedback(G, (0, 0, 0), e, ft, (0, 0, 0), s_ft, (0, 0, 0)))
    np.testing.assert_allclose(u, -np.linalg.solve(np.eye(3) * 30, _v_of(bs, 20.0, e, ft, s_ft)),
                               rtol=1e-8)


def test_the_cap_is_the_mavlink_parameter_form_xcap_k3():
    """A GCS sets the cap as FORM_XCAP_K3; the law takes it between ticks (apply_params)."""
    from firmware_py.core import blocks as B
    from firmware_py.core.formation import FormationController
    from firmware_py.core.params import param_defaults
    from firmware_py.scenario import load_scenario

    sc = load_scenario("jsbsim-b")
    c = FormationController(sc, 0)
    p = param_defaults(sc, 1)
    assert p.FORM_XCAP_K3 == 10.0 == c.bs.cross_k3
    p.FORM_XCAP_K3 = 2.5
    c.apply_params(p)
    assert c.bs.cross_k3 == 2.5 == c.F[B.BS_CROSS_K3]
