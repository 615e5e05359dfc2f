"""The bounded policy (esn.policy = "bounded", a departure from the paper, docs/controller.md
"Bounded policy"): τ̂*_j = −λ_j tanh(D_j/λ_j), D = ½ R_τ⁻¹ Cᵀ M, with the non-quadratic input cost
W(τ) = 2 r_τ Σ ∫₀^τ_j λ_j atanh(v/λ_j) dv of Abu-Khalaf & Lewis (2005) in the Hamiltonian.

Checked: the policy never leaves its bounds (any M, also huge); e_H equals its definition
Mᵀ(Aℑ + Cτ̂* + Kd̂) + ℑᵀQℑ + W(τ̂*) − d̂ᵀR_d d̂ (A = 0 unless esn.drift = backstepping; R_τ per
channel with esn.weighting = limits) with W integrated numerically (quadrature); H = ∂e_H/∂M and
pl = −∂(∇L3ᵀH)/∂M by finite differences; large bounds give the quadratic law back; the
closed loop stays within the bounds on every tick and the default is unchanged; the schema
refuses a bad value in one line.
"""
import math

import numpy as np
import pytest

from firmware_py.core.esn import CriticESN
from firmware_py.core.formation import FormationController
from firmware_py.scenario import ScenarioError, learning_law, load_scenario
from hil_tests.support.core_scenarios import paper_b, random_critic_state
from tools.flight.closed_loop import run_closed_loop

BOUNDS_U = (0.2, 0.07, 0.003)   # u1, u2, u_s3 ranges as FormationController would give them
K1, K3 = 0.2, 0.6               # the drift's feedback gains (jsbsim-b's)


def _esn(n=60, *, frac=0.5, fid=5.0, **kw):
    esn = CriticESN(paper_b(n, policy="bounded", bound_frac=frac, fid_max_m_s=fid, **kw).esn)
    esn.set_bounds(*BOUNDS_U, K1, K3)
    return esn


def _lam(esn):
    return np.array([esn.fid_max] * 3 + [esn.bound_frac * b for b in BOUNDS_U])


def _W(tau, lam, rj):
    """The non-quadratic cost Σ_j 2 R_j ∫₀^τ_j λ_j atanh(v/λ_j) dv (adaptive quadrature)."""
    from scipy.integrate import quad
    return sum(2.0 * r * quad(lambda v, l=l: l * math.atanh(v / l), 0.0, t,
                                  epsabs=1e-11, epsrel=1e-10, limit=200)[0]
               for t, l, r in zip(tau, lam, rj))


@pytest.mark.parametrize("weighting", ["uniform", "limits"])
def test_policy_never_exceeds_its_bounds(weighting):
    esn = _esn(weighting=weighting)
    lam = _lam(esn)
    rng = np.random.default_rng(3)
    for scale in (1e-3, 1.0, 1e3, 1e8):
        for _ in range(20):
            I, G = random_critic_state(esn, rng, w_scale=scale)
            esn.evaluate(I, tuple(G.ravel()))
            assert np.all(np.isfinite(esn.tau))
            assert np.all(np.abs(esn.tau) <= lam)
            assert math.isfinite(esn.e_h)


@pytest.mark.parametrize("drift", ["none", "backstepping"])
@pytest.mark.parametrize("weighting", ["uniform", "limits"])
@pytest.mark.parametrize("r", [(1.0, 1.0), (1.0, 2.0), (0.5, 1.0)])
def test_eh_is_the_hamiltonian_with_the_non_quadratic_cost(r, weighting, drift):
    esn = _esn(r_tau=r[0], r_d=r[1], weighting=weighting, drift=drift)
    lam = _lam(esn)
    Rj = np.full(6, esn.r_tau) if weighting == "uniform" else esn.r_tau / lam ** 2
    np.testing.assert_allclose(esn.rj, Rj, rtol=1e-15)
    rng = np.random.default_rng(7)
    for _ in range(5):
        I, G = random_critic_state(esn, rng, w_scale=0.5)
        esn.evaluate(I, tuple(G.ravel()))
        z = np.concatenate([I, esn.b])
        M = esn.W3 @ z
        C = np.zeros((6, 6)); C[:3, :3] = np.eye(3); C[3:, 3:] = G
        K = np.zeros((6, 3)); K[:3] = np.eye(3)
        D = 0.5 / Rj * (C.T @ M)
        tau = -lam * np.tanh(D / lam)
        dh = 0.5 / esn.r_d * K.T @ M
        np.testing.assert_allclose(esn.tau, tau, rtol=1e-12, atol=1e-15)
        H = C @ tau + K @ dh
        if drift == "backstepping":                         # + A ℑ of the feedback (9), (13)
            A = np.kron(np.array([[-K1, 1.0], [-1.0, -K3]]), np.eye(3))
            H = H + A @ I
        np.testing.assert_allclose(esn.H, H, rtol=1e-10, atol=1e-12)
        eh = M @ H + esn.q * I @ I + _W(tau, lam, Rj) - esn.r_d * dh @ dh
        assert abs(esn.e_h - eh) < 1e-6 * (1 + abs(eh))


@pytest.mark.parametrize("drift", ["none", "backstepping"])
@pytest.mark.parametrize("weighting", ["uniform", "limits"])
def test_h_and_t1_direction_are_the_derivatives_of_eh_and_of_the_lyapunov_rate(weighting, drift):
    esn = _esn(r_d=2.0, weighting=weighting, drift=drift)
    rng = np.random.default_rng(9)
    I, G = random_critic_state(esn, rng, w_scale=0.5)
    g = G.ravel()
    M = rng.normal(size=6) * 3.0
    H, eh, _, _, pl = esn._terms(M, I, g)
    eps = 1e-6
    for k in range(6):
        dM = np.zeros(6); dM[k] = eps
        Hp, ehp, *_ = esn._terms(M + dM, I, g)
        Hm, ehm, *_ = esn._terms(M - dM, I, g)
        assert abs((ehp - ehm) / (2 * eps) - H[k]) < 1e-5 * (1 + abs(H[k]))
        # ∇L3ᵀ H = 2 q_l3 ℑᵀ H; pl = −∂/∂M of it (T1 = λ pl: descent on L3's rate)
        dl = 2 * esn.q_l3 * (np.dot(I, Hp) - np.dot(I, Hm)) / (2 * eps)
        assert abs(-dl - pl[k]) < 1e-5 * (1 + abs(pl[k]))


def test_infinite_bounds_give_the_quadratic_policy_back():
    q = CriticESN(paper_b(60, r_d=2.0).esn)
    b = CriticESN(paper_b(60, r_d=2.0, policy="bounded").esn)
    b.lamb[:] = math.inf
    rng = np.random.default_rng(1)
    I, G = random_critic_state(q, rng)
    b.W3[...] = q.W3; b.b[...] = q.b
    for e in (q, b):
        e.evaluate(I, tuple(G.ravel()))
    np.testing.assert_allclose(b.tau, q.tau, rtol=1e-12)
    np.testing.assert_allclose(b.H, q.H, rtol=1e-12, atol=1e-14)
    assert abs(b.e_h - q.e_h) < 1e-9 * (1 + abs(q.e_h))
    for e in (q, b):
        e.advance(0.002)
    np.testing.assert_allclose(b.W3, q.W3, rtol=1e-9, atol=1e-15)


def test_closed_loop_feedforward_within_bounds_and_only_jsbsim_b_flies_the_variant():
    sc = load_scenario("paper-b", {"scenario.duration_s": 2.0, "scenario.transient_s": 1.0,
                                   "esn.reservoir": 50, "esn.density": 0.1,
                                   "esn.policy": "bounded", "esn.r_d": 2.0,
                                   "esn.drift": "backstepping"})
    ctrls = []

    def factory(scenario, i, kind):
        c = FormationController(scenario, i, kind)
        ctrls.append(c)
        return c

    res = run_closed_loop(sc, "proposed", record_every=1, controller_factory=factory)
    assert not res.diverged, res.summary()
    lim = sc.limits
    V = res.series["state"][..., 5]
    u1max = 9.80665 * math.tan(lim.phi_max_rad) / V
    frac = sc.esn.bound_frac
    uff = res.series["u_ff"]
    assert np.all(np.abs(uff[..., 0]) <= frac * u1max * (1 + 1e-12))
    assert np.all(np.abs(uff[..., 1]) <= frac * sc.controller.kappa_1_s * lim.gamma_max_rad)
    assert np.all(np.abs(uff[..., 2]) <= frac * lim.mu_max_rad_s2 * (1 + 1e-12))
    assert np.all(np.abs(res.series["fid_ff"]) <= sc.esn.fid_max_m_s)
    assert np.abs(res.series["fid_ff"]).max() > 0.0                # f_id* learns (r_d ≠ r_τ)
    assert all(c.esn.policy == "bounded" for c in ctrls)
    # the schema's default and the reproductions are the paper's law; jsbsim-b, the default
    # flight, flies the variant (issue 13), named as such by `formation fly`
    for name in ("paper-a", "paper-b", "jsbsim-a"):
        assert load_scenario(name).esn.policy == "quadratic", name
    jb = load_scenario("jsbsim-b").esn
    assert (jb.policy, jb.drift, jb.bound_frac) == ("bounded", "backstepping", 0.1)
    assert learning_law(jb).startswith("the bounded-policy variant")
    assert learning_law(load_scenario("paper-b").esn).startswith("the paper's law")


@pytest.mark.parametrize("field,value,expected", [
    ("esn.policy", "tanh", "one of"),
    ("esn.bound_frac", 1.5, "<= 1"),
    ("esn.bound_frac", 0.0, "> 0"),
    ("esn.fid_max_m_s", -1.0, "> 0"),
    ("esn.weighting", "bryson", "one of"),
    ("esn.weighting", "limits", "uniform unless esn.policy = bounded"),
    ("esn.drift", "backstepping", "none unless esn.policy = bounded"),
    ("esn.drift", "model", "one of"),
])
def test_schema_refuses_bad_values_in_one_line(field, value, expected):
    with pytest.raises(ScenarioError) as ei:
        load_scenario("paper-b", {field: value})
    msg = str(ei.value)
    assert "\n" not in msg and field in msg and "expected" in msg, msg
    assert expected in msg, msg
