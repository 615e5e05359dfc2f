"""Critic ESN: (34) against its closed form, the gradient against finite differences, the
sparse storage at reservoir 1000, the block sizes, the matvec, the spectral radius, T2's
sign."""
import numpy as np
import pytest

from firmware_py.core.esn import CriticESN, esn_sizes
from hil_tests.support.core_scenarios import paper_b, random_critic_state


def _esn(n=100, **kw):
    return CriticESN(paper_b(n, **kw).esn)


@pytest.mark.parametrize("n, density", [(100, 0.1), (1000, 0.01), (37, 0.05), (8, 0.9)])
def test_esn_sizes_are_what_the_critic_allocates(n, density):
    # the Pixhawk fit counts a tick from esn_sizes without drawing the reservoir
    esn = _esn(n, density=density)
    size = esn_sizes(n, density)
    assert (size.n, size.nnz, size.m) == (esn.n, esn.data.size, esn.z.size)
    assert esn.W3.shape == (6, size.m) and esn.nnz == size.nnz
    assert (size.ef_len, size.ei_len) == (esn.EF.size, esn.EI.size)
    assert size.storage_bytes == esn.storage_bytes()


def _mats(esn, G):
    C = np.zeros((6, 6)); C[:3, :3] = np.eye(3); C[3:, 3:] = G
    K = np.zeros((6, 3)); K[:3] = np.eye(3)
    Rt = esn.r_tau * np.eye(6); Rd = esn.r_d * np.eye(3)
    Pt = C @ np.linalg.inv(Rt) @ C.T; Pd = K @ np.linalg.inv(Rd) @ K.T
    return C, K, Rt, Rd, Pt, Pd


@pytest.mark.parametrize("r", [(1.0, 1.0), (2.0, 0.5), (1e8, 1e8)])
def test_eh_form_34_equals_closed_form_and_policies(r):
    esn = _esn(r_tau=r[0], r_d=r[1])
    rng = np.random.default_rng(5)
    for _ in range(10):
        I, G = random_critic_state(esn, rng)
        esn.evaluate(I, tuple(G.ravel()))
        C, K, Rt, Rd, Pt, Pd = _mats(esn, G)
        z = np.concatenate([I, esn.b])
        M = esn.W3 @ z
        tau = -0.5 * np.linalg.inv(Rt) @ C.T @ M           # (32)
        dh = 0.5 * np.linalg.inv(Rd) @ K.T @ M             # (33)
        H = C @ tau + K @ dh
        Q = esn.q * np.eye(6)
        eh_34 = M @ H + I @ Q @ I + tau @ Rt @ tau - dh @ Rd @ dh
        eh_closed = I @ Q @ I - 0.25 * M @ Pt @ M + 0.25 * M @ Pd @ M
        scale = 1 + abs(eh_closed)
        assert abs(eh_34 - eh_closed) < 1e-9 * scale
        assert abs(esn.e_h - eh_closed) < 1e-9 * scale
        np.testing.assert_allclose(esn.tau, tau, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(esn.d_hat, dh, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(esn.H, H, rtol=1e-9, atol=1e-9)
        gam = 0.0 if (2 * esn.q_l3 * I) @ H < 0 else 1.0
        assert esn.gamma_op == gam


def test_gradient_term_matches_finite_difference_gradient():
    """(36): the gradient term is −λ ∂(½ e_H²)/∂Ŵ3 (checked entry by entry)."""
    esn = _esn(t1=False, t2=False, t3=False, mode="literal")
    rng = np.random.default_rng(11)
    I, G = random_critic_state(esn, rng)
    g = tuple(G.ravel())
    esn.evaluate(I, g)
    z = esn.z.copy()
    M = tuple(float(x) for x in esn.M)
    c = np.array(esn._rate_literal(M, tuple(I), g))
    law = np.outer(c, z)                                   # dŴ3/dt = c zᵀ

    def half_eh2(W):
        esn.W3[...] = W
        esn.evaluate(I, g)
        return 0.5 * esn.e_h ** 2

    W0 = esn.W3.copy()
    h = 1e-6
    idx = [(r, k) for r in range(6) for k in list(range(6)) + list(rng.choice(esn.n, 8) + 6)]
    for r, k in idx:
        Wp = W0.copy(); Wp[r, k] += h
        Wm = W0.copy(); Wm[r, k] -= h
        grad = (half_eh2(Wp) - half_eh2(Wm)) / (2 * h)
        assert law[r, k] == pytest.approx(-esn.lam * grad, rel=1e-5, abs=1e-6 * (1 + abs(grad)))


def test_t2_printed_sign_grows_and_damped_sign_decays():
    rng = np.random.default_rng(2)
    lit = _esn(mode="literal", t1=False, t3=False)
    I, G = random_critic_state(lit, rng)
    lit.evaluate(I, tuple(G.ravel()))
    M0 = lit.M.copy()
    z2 = lit.z_norm2
    # T2 alone (gradient cancelled by comparing against t2=False)
    c_with = np.array(lit._rate_literal(tuple(M0), tuple(I), tuple(G.ravel())))
    lit.t2 = False
    c_without = np.array(lit._rate_literal(tuple(M0), tuple(I), tuple(G.ravel())))
    np.testing.assert_allclose(c_with - c_without, lit.lam * lit.sigma * M0)  # +λσ M: growth
    # stable mode, T2 (damping, exact): M decays by exp(−λσ ‖z‖²/(1+‖z‖²) dt). T2 is isolated
    # by difference: one sub-step from the same state with T2 on and off; the other terms' step
    # z2·h·c(M0) is the same in both, so Ŵ3_on − Ŵ3_off = (M0 (a − 1)/‖z‖²) zᵀ.
    # (Before the compiled core this test replaced `_rate_stable` by zero, which a compiled
    # weight step cannot see.)
    ws = {}
    for t2 in (True, False):
        st = _esn(mode="stable", t1=False, t3=False, substeps=1, t2=t2)
        st.W3[...] = lit.W3; st.b[...] = lit.b
        st.evaluate(I, tuple(G.ravel()))
        st.advance(0.002)
        ws[t2] = st.W3.copy()
    a = np.exp(-st.lam * st.sigma * z2 / (1 + z2) * 0.002)
    np.testing.assert_allclose(ws[True] - ws[False], np.outer(M0 * (a - 1) / z2, lit.z),
                               rtol=1e-9, atol=1e-12)
    assert a < 1.0 and np.abs(ws[True] - ws[False]).max() > 1e-6  # a real decay, not nothing


def test_sparse_storage_at_1000_far_below_dense():
    esn = _esn(1000)
    assert esn.storage_bytes() < 1_000_000       # a dense float64 W2 alone is 8 MB
    for name, val in vars(esn).items():
        if isinstance(val, np.ndarray):
            assert val.size < 1000 * 1000 // 4, name  # no dense n×n array anywhere
    assert esn.nnz == 1000 * (10 + 1)


@pytest.mark.parametrize("use_scipy", [True, False])
def test_matvec_equals_dense_product(use_scipy):
    import scipy.sparse as sp
    sc = paper_b(200)
    esn = CriticESN(sc.esn, use_scipy=use_scipy)
    dense = sp.csr_matrix((esn.data, esn.indices, esn.indptr), shape=(200, 206)).toarray()
    x = np.random.default_rng(0).normal(size=206)
    y = np.zeros(200)
    esn.matvec_into(x, y)
    np.testing.assert_allclose(y, dense @ x, rtol=1e-12, atol=1e-12)
    # every row non-empty (the reduceat fallback needs it)
    assert (np.diff(esn.indptr) > 0).all()
    # W2's spectral radius is the configured one
    rho = np.abs(np.linalg.eigvals(dense[:, 6:])).max()
    assert rho == pytest.approx(sc.esn.spectral_radius, rel=1e-6)
