"""Compiled Taylor linearization of the torque-driven planar chain (Numba).

The Taylor step model needs ``f(x, u)`` and its Jacobians at the same point. In NumPy
(:meth:`slmpc.models.rigid.PlanarChain.jacobian` and ``dynamics``) that is two mass
matrices, an inverse, the bias twice and some thirty small array operations; here it is
one call that shares them: the chain's matrices in absolute angles (``theta = L q``,
``X = L^T X_theta L`` by suffix sums, as in ``slmpc.models._chain_kernels``), one
Cholesky factorization of ``D`` for the acceleration and both Jacobian blocks, and the
closed-form inverse-dynamics derivatives of
:meth:`~slmpc.models.rigid.PlanarChain.inverse_dynamics_derivatives`, and under the inner
PD the chain rule through its torque. The NumPy methods stay the reference (the tests
compare both).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._chain_kernels import _cholesky_solve_columns, _gravity_torque, _suffix_sums


@njit(cache=True)
def chain_taylor(M, mu, inertia, friction, gravity, q, qd, u, kp, kd, compensate, tau_min, tau_max):
    """``(f (2n,), Jx (2n, 2n), Ju (2n, n), ok)`` of ``x' = f(x, u)`` at ``x = [q, q']``.

    Torque-driven (``kp`` empty): ``u = tau``, ``f = [q', q'']`` with ``q'' = D^-1 (tau -
    C q' - F_v q' - g)``; ``Jx = [[0, I], [-D^-1 dtau/dq, -D^-1 dtau/dq']]`` (the
    inverse-dynamics derivatives at that ``q''``), ``Ju = [[0], [D^-1]]``. Under the inner
    PD (``kp``, ``kd`` of shape ``(n,)``): ``u`` is the command, ``tau = K_p (u - q) - K_d
    q' (+ g(q) if compensate)`` and the chain rule through it; ``ok`` is False when that
    torque reaches ``tau_min`` or ``tau_max`` (clipped: the caller differentiates
    numerically). ``M``, ``mu``: the chain's link-pair coefficients (see
    ``PlanarChain``). ``ok`` is also False when ``D`` is not positive definite (the
    caller's NumPy path raises the linear-algebra error) and when the terms are not
    finite (checked here: three NumPy reductions in the caller cost more than the rest
    of its call).
    """
    n = q.shape[0]
    pd = kp.shape[0] > 0
    th = np.cumsum(q)
    w = np.cumsum(qd)
    Sth = np.empty((n, n))  # M o sin(theta_a - theta_b)
    Cth = np.empty((n, n))  # M o cos(theta_a - theta_b)
    for a in range(n):
        for b in range(n):
            delta = th[a] - th[b]
            Sth[a, b] = M[a, b] * np.sin(delta)
            Cth[a, b] = M[a, b] * np.cos(delta)
    X = np.empty((n, n))
    for a in range(n):
        for b in range(n):
            X[a, b] = Cth[a, b]
        X[a, a] += inertia[a]
    D = np.empty((n, n))
    _suffix_sums(X, D)
    # the bias in absolute angles: h = (M o sin Dth) w^2 + g mu o cos theta, tau_bias = L^T h + F_v q'
    h = np.empty(n)
    for a in range(n):
        acc = gravity * mu[a] * np.cos(th[a])
        for b in range(n):
            acc += Sth[a, b] * w[b] * w[b]
        h[a] = acc
    tau = np.empty(n)
    g = _gravity_torque(gravity, mu, th)
    for a in range(n):
        if pd:
            tau[a] = kp[a] * (u[a] - q[a]) - kd[a] * qd[a] + (g[a] if compensate else 0.0)
        else:
            tau[a] = u[a]
    f = np.empty(2 * n)
    Jx = np.zeros((2 * n, 2 * n))
    Ju = np.zeros((2 * n, n))
    if pd:
        for a in range(n):
            if tau[a] <= tau_min[a] or tau[a] >= tau_max[a]:
                return f, Jx, Ju, False
    # q'' first (the derivatives are taken at it), then the Jacobian blocks
    first = np.empty((n, 1))
    acc = 0.0
    for a in range(n - 1, -1, -1):
        acc += h[a]
        first[a, 0] = tau[a] - acc - friction[a] * qd[a]
    if not _cholesky_solve_columns(D, first):
        return f, Jx, Ju, False
    qdd = first[:, 0]
    acc_abs = np.cumsum(qdd)
    # dh/dtheta and dh/dw (module docstring of rigid.PlanarChain.inverse_dynamics_derivatives)
    Hth = np.empty((n, n))
    Hw = np.empty((n, n))
    for a in range(n):
        row = 0.0
        for c in range(n):
            if c == a:
                Hth[a, c] = 0.0
            else:
                k = Sth[a, c] * acc_abs[c] - Cth[a, c] * w[c] * w[c]
                Hth[a, c] = k
                row += k
            Hw[a, c] = 2.0 * Sth[a, c] * w[c]
        Hth[a, a] = -(row + gravity * mu[a] * np.sin(th[a]))
    dq = np.empty((n, n))
    dqd = np.empty((n, n))
    _suffix_sums(Hth, dq)
    _suffix_sums(Hw, dqd)
    for a in range(n):
        dqd[a, a] += friction[a]
    if pd:  # the torque's own dependence on the state: d(-tau)/dx enters like dtau_id/dx
        for a in range(n):
            dq[a, a] += kp[a]
            dqd[a, a] += kd[a]
        if compensate:  # dg/dq = -L^T diag(g mu o sin theta) L
            Gth = np.zeros((n, n))
            for a in range(n):
                Gth[a, a] = -gravity * mu[a] * np.sin(th[a])
            dg = np.empty((n, n))
            _suffix_sums(Gth, dg)
            for a in range(n):
                for b in range(n):
                    dq[a, b] -= dg[a, b]
    # D^-1 [dtau/dq, dtau/dq', I]
    rest = np.empty((n, 3 * n))
    for a in range(n):
        for b in range(n):
            rest[a, b] = dq[a, b]
            rest[a, n + b] = dqd[a, b]
            rest[a, 2 * n + b] = 1.0 if a == b else 0.0
    _cholesky_solve_columns(D, rest)
    for a in range(n):
        f[a] = qd[a]
        f[n + a] = qdd[a]
        Jx[a, n + a] = 1.0
        for b in range(n):
            Jx[n + a, b] = -rest[a, b]
            Jx[n + a, n + b] = -rest[a, n + b]
            Ju[n + a, b] = rest[a, 2 * n + b] * (kp[b] if pd else 1.0)
    return f, Jx, Ju, bool(np.isfinite(f.sum() + Jx.sum() + Ju.sum()))


@njit(cache=True)
def chain_taylor_along(M, mu, inertia, friction, gravity, X, U, kp, kd, compensate, tau_min, tau_max):
    """:func:`chain_taylor` at each of ``K`` points, ``X (K, 2n)``, ``U (K, n)``: ``(f (K,
    2n), Jx (K, 2n, 2n), Ju (K, 2n, n), ok (K,))``, ``ok[k]`` as there (False where the
    point's terms are not finite: the caller takes its reference path there)."""
    K, n = U.shape
    f, Jx, Ju = np.empty((K, 2 * n)), np.empty((K, 2 * n, 2 * n)), np.empty((K, 2 * n, n))
    ok = np.zeros(K, dtype=np.bool_)
    for k in range(K):
        fk, Jxk, Juk, okk = chain_taylor(M, mu, inertia, friction, gravity, X[k, :n].copy(), X[k, n:].copy(),
                                         U[k].copy(), kp, kd, compensate, tau_min, tau_max)
        f[k], Jx[k], Ju[k] = fk, Jxk, Juk
        ok[k] = okk
    return f, Jx, Ju, ok
