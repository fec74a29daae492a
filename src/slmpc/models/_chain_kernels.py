"""Compiled factorization of the planar chain (Numba): the per-step model of eq. (4.1).

:class:`slmpc.models.rigid.PlanarChain` evaluates ``D``, ``C`` and ``g`` in closed form
through absolute angles, ``X = L^T X_theta L`` with ``L`` the lower-triangular ones; in
NumPy a step's factorization is some twenty small array operations. Here it is one call:
the products with ``L`` are suffix sums (``(L^T X L)[i, j] = sum_{a >= i, b >= j}
X[a, b]``), and ``D`` is inverted once (for the inner PD by a Cholesky factorization in
plain loops). The NumPy methods stay the reference (the tests compare both).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _suffix_sums(X, out):
    """``out = L^T X L`` (``out[i, j] = sum_{a >= i, b >= j} X[a, b]``)."""
    n = X.shape[0]
    for i in range(n - 1, -1, -1):
        row = 0.0
        for j in range(n - 1, -1, -1):
            row += X[i, j]
            out[i, j] = row + (out[i + 1, j] if i + 1 < n else 0.0)


@njit(cache=True)
def _gravity_torque(gravity, mu, th):
    """The joints' gravity torques ``g (n,)`` at the absolute angles ``th``: suffix sums
    of ``gravity mu_a cos(th_a)`` from the tip down."""
    n = th.shape[0]
    g = np.empty(n)
    acc = 0.0
    for a in range(n - 1, -1, -1):
        acc += gravity * mu[a] * np.cos(th[a])
        g[a] = acc
    return g


@njit(cache=True)
def _chain_matrices(M, mu, inertia, friction, gravity, q, qd):
    """``(D, C + F_v, g)`` at ``x = [q, q']``."""
    n = q.shape[0]
    th = np.cumsum(q)
    w = np.cumsum(qd)
    Dth = np.empty((n, n))
    Cth = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            delta = th[a] - th[b]
            Dth[a, b] = M[a, b] * np.cos(delta)
            Cth[a, b] = M[a, b] * np.sin(delta) * w[b]
        Dth[a, a] += inertia[a]
    D = np.empty((n, n))
    C = np.empty((n, n))
    _suffix_sums(Dth, D)
    _suffix_sums(Cth, C)
    g = _gravity_torque(gravity, mu, th)
    for a in range(n):
        C[a, a] += friction[a]
    return D, C, g


@njit(cache=True)
def chain_mass_factor(M, inertia, q):
    """``(L, ok)``: the lower Cholesky factor of the chain's ``D(q) = L L'`` (its input
    coordinates: :meth:`~slmpc.models.base.Model.input_coordinates`), ``D`` as
    :func:`_chain_matrices` makes it; ``ok`` False where a pivot is not positive or not
    finite (``L`` then incomplete)."""
    n = q.shape[0]
    th = np.cumsum(q)
    Dth = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            Dth[a, b] = M[a, b] * np.cos(th[a] - th[b])
        Dth[a, a] += inertia[a]
    D = np.empty((n, n))
    _suffix_sums(Dth, D)
    L = np.zeros((n, n))
    return L, _cholesky_lower(D, L)


@njit(cache=True)
def _cholesky_lower(D, L):
    """The lower Cholesky factor of the symmetric ``D`` into ``L`` (zero above), in plain
    loops; False (``L`` incomplete) where a pivot is not positive or not finite."""
    n = D.shape[0]
    for a in range(n):
        for b in range(a + 1):
            acc = D[a, b]
            for p in range(b):
                acc -= L[a, p] * L[b, p]
            if a == b:
                if not (acc > 0.0 and acc < np.inf):
                    return False
                L[a, a] = np.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    return True


@njit(cache=True)
def _chain_terms(M, mu, inertia, friction, gravity, q, qd):
    """``(D^-1, D^-1 (C + F_v), D^-1 g)`` at ``x = [q, q']`` by LAPACK's inverse and
    BLAS's products."""
    D, C, g = _chain_matrices(M, mu, inertia, friction, gravity, q, qd)
    Dinv = np.linalg.inv(D)
    return Dinv, Dinv @ C, Dinv @ g


@njit(cache=True)
def _cholesky_solve_columns(D, X):
    """Overwrite ``X (n, k)`` with ``D^-1 X`` for the symmetric positive definite ``D``
    (left intact), by a Cholesky factorization and triangular solves in plain loops: no
    LAPACK or BLAS call, whose set-up costs more than this arithmetic on a few joints and
    much more when the control loop finds it out of cache. False (``X`` incomplete) where
    a pivot is not positive or not finite."""
    n, k = X.shape
    L = np.zeros((n, n))
    if not _cholesky_lower(D, L):
        return False
    for col in range(k):  # L Y = R, then L' X = Y, column by column
        for a in range(n):
            acc = X[a, col]
            for p in range(a):
                acc -= L[a, p] * X[p, col]
            X[a, col] = acc / L[a, a]
        for a in range(n - 1, -1, -1):
            acc = X[a, col]
            for p in range(a + 1, n):
                acc -= L[p, a] * X[p, col]
            X[a, col] = acc / L[a, a]
    return True


@njit(cache=True)
def _cholesky_terms(D, C, g):
    """``(D^-1, D^-1 C, D^-1 g, ok)`` by :func:`_cholesky_solve_columns` on ``[I, C, g]``.
    ``ok`` is False where a pivot is not positive (or not finite), or the result not
    finite: the caller then takes LAPACK's inverse, as :func:`chain_factorized` does."""
    n = D.shape[0]
    X = np.zeros((n, 2 * n + 1))
    for a in range(n):
        X[a, a] = 1.0
        for b in range(n):
            X[a, n + b] = C[a, b]
        X[a, 2 * n] = g[a]
    if not _cholesky_solve_columns(D, X):
        return X[:, :n], X[:, n:2 * n], X[:, 2 * n], False
    for a in range(n):
        if not np.isfinite(X[a, a]):
            return X[:, :n], X[:, n:2 * n], X[:, 2 * n], False
    return X[:, :n], X[:, n:2 * n], X[:, 2 * n], True


@njit(cache=True)
def chain_factorized(M, mu, inertia, friction, gravity, q, qd):
    """``(A (2n, 2n), B (2n, n), c (2n,))`` of ``x' = A x + B u + c`` at ``x = [q, q']``.

    ``A = [[0, I], [0, -D^-1 (C + F_v)]]``, ``B = [[0], [D^-1]]``, ``c = [0; -D^-1 g]``
    with ``M``, ``mu`` the chain's link-pair coefficients (see ``PlanarChain``).
    """
    n = q.shape[0]
    Dinv, DC, Dg = _chain_terms(M, mu, inertia, friction, gravity, q, qd)
    A = np.zeros((2 * n, 2 * n))
    B = np.zeros((2 * n, n))
    c = np.zeros(2 * n)
    for i in range(n):
        A[i, n + i] = 1.0
        c[n + i] = -Dg[i]
        for j in range(n):
            A[n + i, n + j] = -DC[i, j]
            B[n + i, j] = Dinv[i, j]
    return A, B, c


@njit(cache=True)
def chain_factorized_pd(M, mu, inertia, friction, gravity, x, kp, kd, compensate):
    """The factorization of the chain at ``x = [q, q'] (2n,)`` under the joint PD
    ``tau = K_p (u - q) - K_d q' + g_hat(q)`` (:class:`slmpc.models.InnerPD`), ``g_hat`` the chain's own gravity
    (``compensate``) or zero.

    ``A = A0 - B0 [K_p, K_d]``, ``B = B0 K_p``, ``c = c0 + B0 g_hat`` of
    :func:`chain_factorized`'s ``(A0, B0, c0)``, entry by entry, with ``D^-1`` and its
    products from :func:`_cholesky_terms` (the same numbers to rounding);
    ``c = -D^-1 g + D^-1 g_hat`` is exactly zero under compensation (the NumPy
    composition leaves rounding there, its ``g_hat`` being computed apart).
    """
    n = M.shape[0]
    D, C, g = _chain_matrices(M, mu, inertia, friction, gravity, x[:n], x[n:])
    Dinv, DC, Dg, ok = _cholesky_terms(D, C, g)
    if not ok:
        Dinv = np.linalg.inv(D)
        DC = Dinv @ C
        Dg = Dinv @ g
    A = np.zeros((2 * n, 2 * n))
    B = np.zeros((2 * n, n))
    c = np.zeros(2 * n)
    for i in range(n):
        A[i, n + i] = 1.0
        c[n + i] = -Dg[i] + (Dg[i] if compensate else 0.0)
        for j in range(n):
            A[n + i, j] = 0.0 - Dinv[i, j] * kp[j]
            A[n + i, n + j] = -DC[i, j] - Dinv[i, j] * kd[j]
            B[n + i, j] = Dinv[i, j] * kp[j]
    return A, B, c


@njit(cache=True)
def chain_factorized_along(M, mu, inertia, friction, gravity, X, kp, kd, pd, compensate):
    """:func:`chain_factorized` (``pd`` False) or :func:`chain_factorized_pd` at each of
    ``K`` finite points ``X (K, 2n)``: ``(A (K, 2n, 2n), B (K, 2n, n), c (K, 2n))``."""
    K, n = X.shape[0], M.shape[0]
    A, B, c = np.empty((K, 2 * n, 2 * n)), np.empty((K, 2 * n, n)), np.empty((K, 2 * n))
    for k in range(K):
        if pd:
            A[k], B[k], c[k] = chain_factorized_pd(M, mu, inertia, friction, gravity, X[k].copy(), kp, kd, compensate)
        else:
            A[k], B[k], c[k] = chain_factorized(M, mu, inertia, friction, gravity, X[k, :n].copy(), X[k, n:].copy())
    return A, B, c
