"""Complex group-sparse least squares: SpaRSA (Wright, Nowak, Figueiredo, IEEE TSP 2009).

Problem (seed eq. 3.25-3.26)::

    minimise  0.5 || y - A x ||_2^2 + tau sum_p || x[:, p] ||_2

``A``: complex (m, K P), the K blocks [A^(0) A^(1) ... A^(K-1)] of P columns each (eq. 3.23);
``x`` is handled as a (K, P) array whose row k is the block s^(k) (eq. 3.22), so group p is
column p (the same grid point in every propagation path). ``x.ravel()`` is the stacked s~.

The solver iterates ``x+ = prox_{tau/alpha}(x - A^H (A x - y) / alpha)`` with
Barzilai-Borwein ``alpha`` and the non-monotone acceptance test of SpaRSA; ``fista_group``
is an accelerated proximal-gradient reference run with a fixed 1/L step, used by the tests
to check SpaRSA against an independent solver of the same convex problem.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class GroupSolution:
    """``x``: (K, P) complex solution; ``objective``; ``n_iter``; ``converged``."""

    x: np.ndarray
    objective: float
    n_iter: int
    converged: bool

    @property
    def group_norms(self) -> np.ndarray:
        """(P,) l2 norm of each group (grid point) across the K paths."""
        return np.sqrt(np.sum(np.abs(self.x) ** 2, axis=0))


def group_shrink(v: np.ndarray, t: float) -> np.ndarray:
    """Proximal map of t ||.||_{2,1} on (K, P): scale each column by max(0, 1 - t/||col||)."""
    nrm = np.sqrt(np.sum(np.abs(v) ** 2, axis=0))
    scale = np.maximum(0.0, 1.0 - t / np.maximum(nrm, 1e-300))
    return v * scale[None, :]


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Matrix-vector product without BLAS threading (einsum's own loop): on small, wide
    matrices on a loaded machine this is several times faster than a threaded gemv."""
    return np.einsum("ij,j->i", M, v)


def _sq(v: np.ndarray) -> float:
    """Squared l2 norm without BLAS (np.vdot calls a threaded zdotc, slow under contention)."""
    return float(np.sum(v.real ** 2 + v.imag ** 2))


def objective(A: np.ndarray, y: np.ndarray, x: np.ndarray, tau: float) -> float:
    """0.5 ||y - A x||^2 + tau ||x||_{2,1} for x (K, P)."""
    r = _mv(A, x.ravel()) - y
    return float(0.5 * _sq(r) + tau * np.sum(np.sqrt(np.sum(np.abs(x) ** 2, axis=0))))


def tau_max(A: np.ndarray, y: np.ndarray, K: int) -> float:
    """Smallest tau for which x = 0 is optimal: max_p || (A^H y)[:, p] ||_2."""
    g = _mv(np.ascontiguousarray(A.conj().T), np.asarray(y).ravel()).reshape(K, -1)
    return float(np.max(np.sqrt(np.sum(np.abs(g) ** 2, axis=0))))


def _check(A, y, K):
    A = np.asarray(A)
    y = np.asarray(y).ravel()
    if A.ndim != 2 or A.shape[0] != y.size:
        raise ValueError("sparsa: A must be (m, K*P) with m = len(y)")
    if A.shape[1] % K:
        raise ValueError("sparsa: the number of columns must be a multiple of K")
    return A, y


def sparsa_group(A: np.ndarray, y: np.ndarray, tau: float, K: int = 1,
                 x0: Optional[np.ndarray] = None, max_iter: int = 2000, tol: float = 1e-7,
                 memory: int = 5, sigma: float = 1e-2, eta: float = 2.0,
                 alpha_min: float = 1e-30, alpha_max: float = 1e30) -> GroupSolution:
    """SpaRSA for the complex l2,1 problem above.

    ``memory``: the non-monotone window M (objective must fall below the max of the last M
    values minus ``sigma alpha / 2 ||dx||^2``); ``eta``: factor by which alpha grows on
    rejection. Stops when the relative change of x is below ``tol``.
    """
    A, y = _check(A, y, K)
    P = A.shape[1] // K
    x = np.zeros((K, P), dtype=complex) if x0 is None else np.array(x0, dtype=complex).reshape(K, P)
    AH = np.ascontiguousarray(A.conj().T)
    Ax = _mv(A, x.ravel())
    grad = _mv(AH, Ax - y).reshape(K, P)
    f_hist = [objective(A, y, x, tau)]
    alpha = 1.0
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        f_ref = max(f_hist[-memory:])
        while True:
            x_new = group_shrink(x - grad / alpha, tau / alpha)
            dx = x_new - x
            Adx = _mv(A, dx.ravel())
            Ax_new = Ax + Adx
            r = Ax_new - y
            f_new = float(0.5 * _sq(r)
                          + tau * np.sum(np.sqrt(np.sum(np.abs(x_new) ** 2, axis=0))))
            dd = _sq(dx)
            if f_new <= f_ref - 0.5 * sigma * alpha * dd or alpha >= alpha_max:
                break
            alpha = min(alpha * eta, alpha_max)
        grad_new = _mv(AH, r).reshape(K, P)
        x, Ax, grad = x_new, Ax_new, grad_new
        f_hist.append(f_new)
        nx = float(np.sqrt(_sq(x)))
        if dd == 0.0 or np.sqrt(dd) <= tol * max(nx, 1e-300):
            converged = True
            break
        alpha = _sq(Adx) / dd        # Barzilai-Borwein
        alpha = min(max(alpha, alpha_min), alpha_max)
    return GroupSolution(x, f_hist[-1], it, converged)


def fista_group(A: np.ndarray, y: np.ndarray, tau: float, K: int = 1, max_iter: int = 50000,
                tol: float = 1e-10) -> GroupSolution:
    """Reference solver: FISTA (Beck-Teboulle) with step 1/L, L = ||A||_2^2, restarted
    when the objective increases; run until the relative change of x is below ``tol``."""
    A, y = _check(A, y, K)
    P = A.shape[1] // K
    L = float(np.linalg.norm(A, 2) ** 2)
    AH = np.ascontiguousarray(A.conj().T)
    x = np.zeros((K, P), dtype=complex)
    z = x.copy()
    t = 1.0
    f_prev = objective(A, y, x, tau)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        g = _mv(AH, _mv(A, z.ravel()) - y).reshape(K, P)
        x_new = group_shrink(z - g / L, tau / L)
        f_new = objective(A, y, x_new, tau)
        if f_new > f_prev:            # adaptive restart keeps it monotone
            t = 1.0
            z = x.copy()
            continue
        t_new = 0.5 * (1 + np.sqrt(1 + 4 * t * t))
        z = x_new + ((t - 1) / t_new) * (x_new - x)
        dx = np.linalg.norm(x_new - x)
        x, t, f_prev = x_new, t_new, f_new
        if dx <= tol * max(np.linalg.norm(x), 1e-300):
            converged = True
            break
    return GroupSolution(x, f_prev, it, converged)
