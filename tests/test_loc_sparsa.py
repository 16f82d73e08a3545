"""SpaRSA for the complex l2,1 problem, checked against an independent convex solver."""

import numpy as np
import pytest

from sdr_reader.localization import sparsa as sp


def _problem(seed, m=30, P=50, K=2, support=(3, 17, 41), noise=0.01):
    rng = np.random.default_rng(seed)
    A = (rng.standard_normal((m, K * P)) + 1j * rng.standard_normal((m, K * P))) / np.sqrt(m)
    x = np.zeros((K, P), complex)
    x[:, list(support)] = rng.standard_normal((K, len(support))) + 1j * rng.standard_normal((K, len(support)))
    y = A @ x.ravel() + noise * (rng.standard_normal(m) + 1j * rng.standard_normal(m))
    return A, y, x


def test_group_shrink_is_the_prox():
    v = np.array([[3.0 + 4j, 0.1], [0.0, 0.1j]])
    out = sp.group_shrink(v, 1.0)
    assert np.allclose(out[:, 0], v[:, 0] * (1 - 1 / 5))
    assert np.allclose(out[:, 1], 0)


@pytest.mark.parametrize("seed,K", [(0, 1), (1, 2), (2, 3)])
def test_sparsa_matches_reference_solver(seed, K):
    A, y, x = _problem(seed, K=K)
    tau = 0.1 * sp.tau_max(A, y, K)
    s = sp.sparsa_group(A, y, tau, K, tol=1e-10, max_iter=20000)
    f = sp.fista_group(A, y, tau, K, max_iter=20000)
    assert s.converged
    assert s.objective == pytest.approx(f.objective, rel=1e-7)
    assert np.abs(s.x - f.x).max() < 1e-5
    found = set(np.flatnonzero(s.group_norms > 1e-8).tolist())
    assert found <= {3, 17, 41} and len(found) >= 2


def test_optimality_conditions():
    A, y, _ = _problem(5)
    tau = 0.2 * sp.tau_max(A, y, 2)
    s = sp.sparsa_group(A, y, tau, 2, tol=1e-11, max_iter=20000)
    g = (A.conj().T @ (y - A @ s.x.ravel())).reshape(2, -1)   # -gradient
    gn = np.sqrt(np.sum(np.abs(g) ** 2, axis=0))
    act = s.group_norms > 1e-9
    assert np.all(gn[~act] <= tau * (1 + 1e-6))                 # zero groups: |grad| <= tau
    xn = s.x[:, act] / s.group_norms[act]
    assert np.allclose(g[:, act], tau * xn, atol=1e-6 * tau)    # active: grad = tau x/|x|


def test_tau_max_gives_zero():
    A, y, _ = _problem(7)
    s = sp.sparsa_group(A, y, sp.tau_max(A, y, 2) * 1.0001, 2)
    assert np.all(s.group_norms == 0)


def test_cvxpy_if_installed():
    cp = pytest.importorskip("cvxpy")
    A, y, _ = _problem(8, m=12, P=10, support=(2, 7))
    tau = 0.1 * sp.tau_max(A, y, 2)
    X = cp.Variable((2, 10), complex=True)
    obj = 0.5 * cp.sum_squares(y - A @ cp.vec(X.T)) + tau * cp.sum(cp.norm(X, 2, axis=0))
    cp.Problem(cp.Minimize(obj)).solve()
    s = sp.sparsa_group(A, y, tau, 2, tol=1e-10, max_iter=20000)
    assert s.objective == pytest.approx(sp.objective(A, y, X.value, tau), rel=1e-4)
