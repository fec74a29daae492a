"""Coupled Torque's per-joint blocks of a planar chain in ``O(N)`` (Numba), no dense model.

Eq. (4.4) keeps, for joint ``j``, its own rows and columns of the Fixed-State model
``x' = A x + B u + c`` and freezes the rest of its row as a constant. On a chain (state
``[q; q']``, one input per joint) those are

    [[0, 1], [-delta_j k_j, -(gamma_j + delta_j (F_v + K_d)_j)]],   [0; delta_j b_j],
    frozen: [0; r_j - (own share)],  r = D^-1 (b o u - K_p q - (C + F_v + K_d) q' + g_hat - g)

with ``delta = diag(D^-1)``, ``gamma = diag(D^-1 C)``, ``k = K_p`` (zeros at torque
level) and ``b = K_p`` (ones). Forming ``A`` costs ``O(N^3)`` a step
(:mod:`slmpc.models._chain_kernels`); the three vectors cost ``O(N)``:

- In absolute angles ``D = L' K L`` with ``K`` rank-2 semiseparable plus a diagonal and
  its Cholesky factor ``Lk`` semiseparable (``Lk[a, b] = p_a' h_b``,
  :mod:`slmpc.models._chain_recursions`). With ``Phi_a = I - h_a p_a' / lam_a``, ``(Lk^-1)[m,
  a] = -p_m' Phi_(m-1) ... Phi_(a+1) h_a / (lam_m lam_a)``, so every partial row sum
  ``sum_(a < i) (K^-1)[i, a] x_a`` is ``omega_i' xi_i`` with ``xi`` a forward recursion
  (``xi_(i+1) = Phi_i xi_i + h_i x_i' / lam_i``) and ``omega_i = -p_i / lam_i^2 + Phi_i' G_i
  h_i / lam_i``, ``G`` a backward one (``G_(i-1) = p_i p_i' / lam_i^2 + Phi_i' G_i Phi_i``).
- ``delta_j = (e_j - e_(j-1))' K^-1 (e_j - e_(j-1))`` (``L^-1`` is a difference), from
  ``K^-1``'s diagonal ``(1 + h_i' G_i h_i) / lam_i^2`` and sub-diagonal.
- ``D^-1 C = L^-1 K^-1 S W L`` with ``S = M o sin(theta_a - theta_b)`` antisymmetric and
  rank-2 semiseparable (``S[a, b] = alpha_a' beta_b``, ``a < b``) and ``W`` the absolute
  rates, so ``gamma_j = rho_j - rho_(j-1) + Z[j-1, j-1]`` with ``Z = K^-1 S W`` and
  ``rho_i = sum_(b >= i) Z[i, b]``, itself partial row sums of ``K^-1`` against
  ``alpha``, ``beta`` and a third sequence.

The dense kernel (``_chain_kernels`` then ``problem._coupled_torque_kernel``) is the tests'
oracle; both agree to rounding.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._chain_recursions import _absolute_factor, _coriolis_apply, _mass_solve_factored


@njit(cache=True)
def _transitions(f, c, s, h, lam):
    """``Phi (N, 2, 2)`` and ``omega (N, 2)`` of the factor ``(h, lam)`` (``p_a = f_a (c_a,
    s_a)``), and ``K^-1``'s diagonal ``(N,)`` and sub-diagonal ``(N,)`` (``[i, i-1]``, 0 at
    ``i = 0``)."""
    n = c.shape[0]
    Phi = np.empty((n, 2, 2))
    omega = np.empty((n, 2))
    diag, sub = np.empty(n), np.zeros(n)
    G = np.zeros((2, 2))  # G_i = sum_(m > i) Psi' p_m p_m' Psi / lam_m^2
    T = np.empty((2, 2))
    for i in range(n - 1, -1, -1):
        p0, p1 = f[i] * c[i], f[i] * s[i]
        for a in range(2):
            for b in range(2):
                Phi[i, a, b] = (1.0 if a == b else 0.0) - h[i, a] * (p0 if b == 0 else p1) / lam[i]
        Gh0 = G[0, 0] * h[i, 0] + G[0, 1] * h[i, 1]
        Gh1 = G[1, 0] * h[i, 0] + G[1, 1] * h[i, 1]
        li2 = lam[i] * lam[i]
        diag[i] = (1.0 + h[i, 0] * Gh0 + h[i, 1] * Gh1) / li2
        # omega_i = -p_i / lam_i^2 + Phi_i' G_i h_i / lam_i
        omega[i, 0] = -p0 / li2 + (Phi[i, 0, 0] * Gh0 + Phi[i, 1, 0] * Gh1) / lam[i]
        omega[i, 1] = -p1 / li2 + (Phi[i, 0, 1] * Gh0 + Phi[i, 1, 1] * Gh1) / lam[i]
        # G_(i-1) = p_i p_i' / lam_i^2 + Phi_i' G_i Phi_i
        for a in range(2):
            for b in range(2):
                T[a, b] = G[a, 0] * Phi[i, 0, b] + G[a, 1] * Phi[i, 1, b]
        for a in range(2):
            for b in range(2):
                G[a, b] = Phi[i, 0, a] * T[0, b] + Phi[i, 1, a] * T[1, b]
        G[0, 0] += p0 * p0 / li2
        G[0, 1] += p0 * p1 / li2
        G[1, 0] += p1 * p0 / li2
        G[1, 1] += p1 * p1 / li2
    for i in range(1, n):  # (K^-1)[i, i-1] = omega_i' h_(i-1) / lam_(i-1)
        sub[i] = (omega[i, 0] * h[i - 1, 0] + omega[i, 1] * h[i - 1, 1]) / lam[i - 1]
    return Phi, omega, diag, sub


@njit(cache=True, inline="always")
def _lower_sums(Phi, omega, h, lam, X, out):
    """``out[i, :] = sum_(a < i) (K^-1)[i, a] X[a, :]`` for ``X (N, m)``: ``omega_i' xi_i``
    with ``xi_(i+1) = Phi_i xi_i + h_i X_i' / lam_i`` (``xi (2, m)``)."""
    n, m = X.shape
    xi = np.zeros((2, m))
    for i in range(n):
        for k in range(m):
            out[i, k] = omega[i, 0] * xi[0, k] + omega[i, 1] * xi[1, k]
        for k in range(m):
            x0 = Phi[i, 0, 0] * xi[0, k] + Phi[i, 0, 1] * xi[1, k] + h[i, 0] * X[i, k] / lam[i]
            x1 = Phi[i, 1, 0] * xi[0, k] + Phi[i, 1, 1] * xi[1, k] + h[i, 1] * X[i, k] / lam[i]
            xi[0, k], xi[1, k] = x0, x1


@njit(cache=True, inline="always")
def _inverse_apply(f, c, s, h, lam, y):
    """``y <- K^-1 y`` in place from the factor (two sweeps)."""
    n = c.shape[0]
    r0, r1 = 0.0, 0.0
    for a in range(n):
        y[a] = (y[a] - f[a] * (c[a] * r0 + s[a] * r1)) / lam[a]
        r0 += h[a, 0] * y[a]
        r1 += h[a, 1] * y[a]
    r0, r1 = 0.0, 0.0
    for a in range(n - 1, -1, -1):
        y[a] = (y[a] - (h[a, 0] * r0 + h[a, 1] * r1)) / lam[a]
        r0 += f[a] * c[a] * y[a]
        r1 += f[a] * s[a] * y[a]


@njit(cache=True)
def chain_inverse_diagonals(l, f, kappa, q, qd):
    """``(delta, gamma, ok)``: ``diag(D^-1)`` and ``diag(D^-1 C)`` (each ``(N,)``) of the
    chain at ``(q, q')``, in ``O(N)``; ``ok`` False where ``D`` is not positive definite."""
    n = q.shape[0]
    th = np.cumsum(q)
    c, s = np.cos(th), np.sin(th)
    h, lam = np.empty((n, 2)), np.empty(n)
    if not _absolute_factor(l, f, kappa, c, s, h, lam):
        return np.zeros(n), np.zeros(n), False
    delta, gamma = _inverse_diagonals(l, f, c, s, np.cumsum(qd), h, lam)
    return delta, gamma, True


@njit(cache=True)
def _inverse_diagonals(l, f, c, s, w, h, lam):
    """:func:`chain_inverse_diagonals` from the cosines and sines of the absolute angles,
    the absolute rates ``w`` and the factor ``(h, lam)`` (``_absolute_factor``)."""
    n = c.shape[0]
    delta, gamma = np.zeros(n), np.zeros(n)
    Phi, omega, kdiag, ksub = _transitions(f, c, s, h, lam)
    for j in range(n):
        delta[j] = kdiag[j] + ((kdiag[j - 1] - 2.0 * ksub[j]) if j > 0 else 0.0)
    # S[a, b] = alpha_a' beta_b (a < b): alpha_a = l_a (s_a, -c_a), beta_b = f_b (c_b, s_b)
    X = np.empty((n, 5))  # the sequences the partial row sums run over: alpha, beta, gamma_hat
    B0, B1 = np.zeros(n + 1), np.zeros(n + 1)  # B_i = sum_(b >= i) beta_b w_b
    for b in range(n - 1, -1, -1):
        B0[b] = B0[b + 1] + f[b] * c[b] * w[b]
        B1[b] = B1[b + 1] + f[b] * s[b] * w[b]
    A0, A1 = np.zeros(n + 1), np.zeros(n + 1)  # A_a = sum_(b < a) alpha_b w_b
    for a in range(n):
        A0[a + 1] = A0[a] + l[a] * s[a] * w[a]
        A1[a + 1] = A1[a] - l[a] * c[a] * w[a]
    for a in range(n):
        al0, al1 = l[a] * s[a], -l[a] * c[a]
        be0, be1 = f[a] * c[a], f[a] * s[a]
        X[a, 0], X[a, 1], X[a, 2], X[a, 3] = al0, al1, be0, be1
        X[a, 4] = al0 * B0[a + 1] + al1 * B1[a + 1] - (be0 * A0[a] + be1 * A1[a])
    low = np.empty((n, 5))
    _lower_sums(Phi, omega, h, lam, X, low)
    full = np.empty((n, 3))  # K^-1 beta (two columns) and K^-1 gamma_hat
    col = np.empty(n)
    for k in range(3):
        for a in range(n):
            col[a] = X[a, 2 + k]
        _inverse_apply(f, c, s, h, lam, col)
        for a in range(n):
            full[a, k] = col[a]
    rho, z = np.empty(n), np.empty(n)
    for i in range(n):
        up_b0, up_b1 = full[i, 0] - low[i, 2], full[i, 1] - low[i, 3]  # sum_(a >= i) (K^-1)[i, a] beta_a
        up_g = full[i, 2] - low[i, 4]
        rho[i] = low[i, 0] * B0[i] + low[i, 1] * B1[i] + up_g + up_b0 * A0[i] + up_b1 * A1[i]
        # (K^-1 S)[i, i] = low_i(alpha)' beta_i - alpha_i' (up_i(beta) - (K^-1)[i, i] beta_i)
        kss = low[i, 0] * X[i, 2] + low[i, 1] * X[i, 3] \
            - (X[i, 0] * (up_b0 - kdiag[i] * X[i, 2]) + X[i, 1] * (up_b1 - kdiag[i] * X[i, 3]))
        z[i] = kss * w[i]
    for j in range(n):
        gamma[j] = rho[j] - ((rho[j - 1] - z[j - 1]) if j > 0 else 0.0)
    return delta, gamma


@njit(cache=True)
def chain_coupled_torque_blocks(l, f, kappa, friction, mu, gravity, kp, kd, gain, compensated, x, u, force):
    """Eq. (4.4)'s blocks of the chain's Fixed-State model at ``(x, u)`` in ``O(N)``:
    ``(Ab (N, 2, 2), Bb (N, 2, 1), cb (N, 2), extra (N, 2), ok)``, as
    ``problem._coupled_torque_kernel.coupled_torque_step`` makes them from the dense model
    (joint ``j``'s states ``(q_j, q'_j)``, input ``u_j``); ``extra`` is each block's share of
    ``B force`` (a joint force entering as the input does; ``force`` empty for none).
    ``kp``, ``kd`` the inner PD's gains (zeros at torque level), ``gain`` the input's
    (``kp``, or ones), ``compensated`` whether the PD cancels the chain's gravity."""
    n = x.shape[0] // 2
    q, qd = x[:n], x[n:]
    Ab, Bb, cb = np.zeros((n, 2, 2)), np.zeros((n, 2, 1)), np.zeros((n, 2))
    extra = np.zeros((n, 2))
    th = np.cumsum(q)
    c, s = np.cos(th), np.sin(th)
    w = np.cumsum(qd)  # absolute rates
    h, lam = np.empty((n, 2)), np.empty(n)
    if not _absolute_factor(l, f, kappa, c, s, h, lam):
        return Ab, Bb, cb, extra, False
    delta, gamma = _inverse_diagonals(l, f, c, s, w, h, lam)
    # r = D^-1 (b o u - K_p q - (C + F_v + K_d) q' + g_hat - g)
    y, r = np.empty(n), np.empty(n)
    _coriolis_apply(l, f, friction, c, s, w, x, n, False, y, r)
    acc = 0.0
    g0 = np.empty(n)
    for a in range(n - 1, -1, -1):
        acc += gravity * mu[a] * c[a]
        g0[a] = acc
    for a in range(n):
        r[a] = gain[a] * u[a] - kp[a] * q[a] - r[a] - kd[a] * qd[a] - (0.0 if compensated else g0[a])
    _mass_solve_factored(f, c, s, h, lam, r)
    for j in range(n):
        a_vq = -delta[j] * kp[j]
        a_vv = -(gamma[j] + delta[j] * (friction[j] + kd[j]))
        b_v = delta[j] * gain[j]
        Ab[j, 0, 1] = 1.0
        Ab[j, 1, 0], Ab[j, 1, 1] = a_vq, a_vv
        Bb[j, 1, 0] = b_v
        cb[j, 1] = r[j] - (a_vq * q[j] + a_vv * qd[j] + b_v * u[j])
    if force.shape[0] > 0:
        for a in range(n):
            y[a] = gain[a] * force[a]
        _mass_solve_factored(f, c, s, h, lam, y)
        for j in range(n):
            extra[j, 1] = y[j]
    return Ab, Bb, cb, extra, True
