"""The planar chain's coupled Fixed-State model stepped semi-implicitly, and a cost's
adjoint pass over it, in ``O(N)`` a step (Numba): the coupled model never formed.

The exact discretization of the coupled Fixed-State model, ``expm`` of a dense ``2N x 2N``
matrix, has no structure an ``O(N)`` product could use: applied without being formed it
takes 12 to 96 structured products a step (``slmpc.bench.coupled``, section
``matrix_free``). One semi-implicit Euler step takes one. With the model frozen at
``(q0, q0')`` (``D0``, ``C0``, ``g0``; the inner PD's gains ``K_p``, ``K_d``, or none at
torque level) the step, implicit in the joint-diagonal terms (the PD and the viscous
friction ``F_v``) and explicit in the Coriolis term, is

    (D0 + h (F_v + K_d) + h^2 K_p) v+ = (D0 - h C0) v + h (b o u - K_p q - g_eff)
    q+ = q + h v+

with ``b = K_p`` (inner PD) or ones (torque), ``g_eff = g0 - g_hat0`` (the frozen
gravity, less the PD's compensation). At ``h |lambda|`` of 17 (the inner-PD chains'
fastest mode at 10 ms) the implicit part keeps the step stable where an explicit one
grows 16-fold; the explicit Coriolis term is the slow one.

Everything a step needs is ``O(N)`` (:mod:`slmpc.models._chain_recursions` for the
absolute-angle products):

- In joint angles ``D0`` is a rank-3 semiseparable matrix plus its diagonal: for ``i >
  j``, ``D[i, j] = D[i, i] + P_i' (R_i - R_j)`` with ``P_i = sum_(a >= i) f_a (cos, sin)
  theta_a`` and ``R_i = sum_(b < i) l_b (cos, sin) theta_b``, so ``D[i, j] = u_i' w_j``
  with ``u_i = (D[i, i] + P_i' R_i, -P_i)``, ``w_j = (1, R_j)`` (:func:`joint_generators`).
- Adding a diagonal keeps that structure, and the Cholesky factor of such a matrix is
  semiseparable too (``Lc[a, b] = u_a' h_b`` below the diagonal, one recursion over a
  ``3 x 3`` running sum: :func:`step_factor`); a solve is two sweeps.
- ``(D0 - dt C0) v`` and ``(D0 - dt C0') v``: two sweeps each in absolute angles, the
  mass matrix's and the Coriolis term's running sums merged (:func:`_explicit_apply`).

:func:`chain_adjoint_pass` is :func:`slmpc.solvers._qp_kernels._adjoint_pass` with this
step in place of the formed model's products (diagonal weights only: a dense ``Q`` would
make a step ``O(N^2)`` again); the tests compare the two on the dense matrices of the same
step (:func:`semi_implicit_matrices`).
"""

from __future__ import annotations

import numpy as np
from numba import njit



@njit(cache=True)
def joint_generators(l, f, kappa, c, s, d, u, w):
    """The joint-angle mass matrix's diagonal ``d (N,)`` and the generators ``u, w (N, 3)``
    of its lower part (``D[i, j] = u_i' w_j``, ``i > j``) from the absolute-angle ones
    (:func:`~slmpc.models._chain_recursions.chain_generators`) and the cosines and sines
    of the absolute angles, in ``O(N)``."""
    n = c.shape[0]
    r0, r1 = 0.0, 0.0  # R_i = sum_(b < i) l_b (cos, sin) theta_b
    for i in range(n):
        w[i, 0], w[i, 1], w[i, 2] = 1.0, r0, r1
        r0 += l[i] * c[i]
        r1 += l[i] * s[i]
    p0, p1, below = 0.0, 0.0, 0.0  # P_(i+1), D[i+1, i+1]
    for i in range(n - 1, -1, -1):
        # D[i, i] = D[i+1, i+1] + kappa_i + 2 l_i (cos, sin)' P_(i+1)
        dii = below + kappa[i] + 2.0 * l[i] * (c[i] * p0 + s[i] * p1)
        p0 += f[i] * c[i]
        p1 += f[i] * s[i]
        d[i] = dii
        u[i, 0] = dii + p0 * w[i, 1] + p1 * w[i, 2]
        u[i, 1], u[i, 2] = -p0, -p1
        below = dii


@njit(cache=True)
def step_factor(d, delta, u, w, h, lam):
    """The Cholesky factor of ``D + diag(delta)`` (``D`` given by :func:`joint_generators`):
    ``Lc[a, b] = u_a' h_b`` below the diagonal, ``lam`` on it, into ``h (N, 3)`` and ``lam
    (N,)``; False where a pivot is not positive (then incomplete)."""
    n = d.shape[0]
    P = np.zeros((3, 3))  # sum_(b < a) h_b h_b'
    t = np.empty(3)
    for a in range(n):
        for i in range(3):
            t[i] = P[i, 0] * u[a, 0] + P[i, 1] * u[a, 1] + P[i, 2] * u[a, 2]
        pivot = d[a] + delta[a] - (u[a, 0] * t[0] + u[a, 1] * t[1] + u[a, 2] * t[2])
        if not pivot > 0.0:
            return False
        lam[a] = np.sqrt(pivot)
        for i in range(3):
            h[a, i] = (w[a, i] - t[i]) / lam[a]
        for i in range(3):
            for j in range(3):
                P[i, j] += h[a, i] * h[a, j]
    return True


@njit(cache=True, inline="always")
def _step_solve(u, h, lam, y, offset):
    """``y[offset:offset + N] <- (Lc Lc')^-1 y[...]`` in place (:func:`step_factor`'s
    factor), two sweeps."""
    n = lam.shape[0]
    r0, r1, r2 = 0.0, 0.0, 0.0
    for a in range(n):
        inv = 1.0 / lam[a]  # off the sweep's chain of dependent sums: it overlaps with it
        ya = (y[offset + a] - (u[a, 0] * r0 + u[a, 1] * r1 + u[a, 2] * r2)) * inv
        y[offset + a] = ya
        r0 += h[a, 0] * ya
        r1 += h[a, 1] * ya
        r2 += h[a, 2] * ya
    r0, r1, r2 = 0.0, 0.0, 0.0
    for a in range(n - 1, -1, -1):
        inv = 1.0 / lam[a]
        ya = (y[offset + a] - (h[a, 0] * r0 + h[a, 1] * r1 + h[a, 2] * r2)) * inv
        y[offset + a] = ya
        r0 += u[a, 0] * ya
        r1 += u[a, 1] * ya
        r2 += u[a, 2] * ya


@njit(cache=True)
def chain_operator(l, f, kappa, friction, kp, kd, b, tau, r_diag, q0, qd0, dt):
    """What every step of the chain's semi-implicit Fixed-State model at ``(q0, q0')``
    shares, made once (``O(N)``): ``(chain, ok)`` with ``chain = (l, f, c, s, w_abs, d, u,
    w, h, lam, kp, b, tau, r_diag, dt)``, the absolute-angle generators, the absolute
    angles' cosines, sines and rates, :func:`joint_generators`' ``D0``, the factor of
    ``D0 + dt (F_v + K_d) + dt^2 K_p`` (:func:`step_factor`; ``ok`` False where it fails),
    what the pass reads as it is given (``kp, kd (N,)`` the inner PD's gains, zeros at
    torque level; ``b (N,)`` the input's gain, ``K_p`` or ones; ``tau (N,)`` the constant
    torque; ``r_diag (N,)`` the input weight's diagonal), and ``D0``'s own Cholesky factor
    ``(h0, lam0)``, the mass coordinates ``T0``, with each joint's damping there,
    ``diag(T0^-1 (F_v + K_d) T0^-T)`` (:func:`chain_mass_blocks`), and last the
    absolute-angle diagonal ``kappa`` (the pass's products, :func:`_explicit_apply`)."""
    n = q0.shape[0]
    th = np.cumsum(q0)
    c, s = np.cos(th), np.sin(th)
    d, u, w = np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    joint_generators(l, f, kappa, c, s, d, u, w)
    delta = dt * (friction + kd) + dt * dt * kp
    h, lam = np.empty((n, 3)), np.empty(n)
    ok = step_factor(d, delta, u, w, h, lam)
    h0, lam0 = np.empty((n, 3)), np.empty(n)  # D0's own factor: the mass coordinates' T0
    ok = ok and step_factor(d, np.zeros(n), u, w, h0, lam0)
    damping = _inverse_weights(u, h0, lam0, friction + kd) if ok else np.zeros(n)
    return (l, f, c, s, np.cumsum(qd0), d, u, w, h, lam, kp, b, tau, r_diag, dt, h0, lam0, damping, kappa), ok


@njit(cache=True, inline="always")
def _explicit_apply(l, f, kappa, c, s, wa, dt, v, offset, transpose, y, out):
    """``out = (D0 - dt C0) v[offset:offset + N]``, or with ``transpose`` ``(D0 - dt C0')
    v``, in two sweeps (``y (N,)`` work). In absolute angles ``D0 - dt C0 = L' (K - dt S
    W) L`` and ``D0 - dt C0' = L' (K + dt W S) L`` (``S = M o sin(theta_a - theta_b)``,
    ``W`` the absolute rates): the cosine's and the sine's running sums merge, two a
    sweep, and ``L``, ``L'`` ride along as a prefix and a suffix sum."""
    n = c.shape[0]
    acc, a1, a2 = 0.0, 0.0, 0.0
    for a in range(n):  # y = L v, and the part below the diagonal
        acc += v[offset + a]
        y[a] = acc
        t = 0.0 if transpose else dt * wa[a] * acc
        if transpose:  # f_a [(c_a + dt w_a s_a) sum l c y + (s_a - dt w_a c_a) sum l s y]
            out[a] = f[a] * ((c[a] + dt * wa[a] * s[a]) * a1 + (s[a] - dt * wa[a] * c[a]) * a2) + kappa[a] * acc
            a1 += l[a] * c[a] * acc
            a2 += l[a] * s[a] * acc
        else:  # f_a [c_a sum l (c y + s t) + s_a sum l (s y - c t)], t = dt w y
            out[a] = f[a] * (c[a] * a1 + s[a] * a2) + kappa[a] * acc
            a1 += l[a] * (c[a] * acc + s[a] * t)
            a2 += l[a] * (s[a] * acc - c[a] * t)
    a1, a2, tail = 0.0, 0.0, 0.0
    for a in range(n - 1, -1, -1):  # the part above the diagonal, then L' (a suffix sum)
        ya = y[a]
        if transpose:
            out[a] += l[a] * ((c[a] + dt * wa[a] * s[a]) * a1 + (s[a] - dt * wa[a] * c[a]) * a2)
            a1 += f[a] * c[a] * ya
            a2 += f[a] * s[a] * ya
        else:
            t = dt * wa[a] * ya
            out[a] += l[a] * (c[a] * a1 + s[a] * a2)
            a1 += f[a] * (c[a] * ya + s[a] * t)
            a2 += f[a] * (s[a] * ya - c[a] * t)
        tail += out[a]
        out[a] = tail


@njit(cache=True, inline="always")
def _step(l, f, kappa, c, s, wa, u, h, lam, dt, kp, b, tau, x, k, U, srow, X, y, r):
    """``x <- step(x, U[srow])`` and ``X[k + 1] = x``: ``r = (D0 - dt C0) v + dt (b o u
    - K_p q + tau)``, ``v+ = M^-1 r``, ``q+ = q + dt v+`` (``tau (N,)`` the constant
    torque, zero in a homogeneous pass; ``x (2N,)`` a buffer, not a view of ``X``)."""
    n = c.shape[0]
    _explicit_apply(l, f, kappa, c, s, wa, dt, x, n, False, y, r)
    for a in range(n):
        r[a] += dt * (b[a] * U[srow, a] - kp[a] * x[a] + tau[a])
    _step_solve(u, h, lam, r, 0)
    for a in range(n):
        x[a] += dt * r[a]
        x[n + a] = r[a]
        X[k + 1, a] = x[a]
        X[k + 1, n + a] = r[a]


@njit(cache=True)
def chain_adjoint_pass(chain, x0, x_ref, u_ref, q_diag, Q_f, seg, U, X, grad, hom):
    """The cost of the plan ``U (S, N)`` on the chain's semi-implicit model and its
    gradient ``grad (S, N)`` by the adjoint, ``X (H + 1, 2N)`` receiving the states: as
    ``_qp_kernels._adjoint_pass`` (``hom = 1``: the model; ``0``: its homogeneous part,
    whose cost is ``1/2 d'P d`` and gradient ``P d``) with a diagonal ``Q`` (``q_diag
    (2N,)``) and ``R`` (in ``chain``), ``O(H N)``; the terminal weight ``Q_f (2N, 2N)`` may
    be full (one product a pass). ``chain``: :func:`chain_operator`'s tuple.

    Costate ``lam_H = 2 Q_f e_H``, ``lam_k = 2 Q e_k + A' lam_(k+1)``; with ``mu = lam_v +
    dt lam_q`` and ``nu = M^-1 mu``, ``A' lam = (lam_q - dt K_p nu, (D0 - dt C0') nu)`` and
    ``B' lam = dt b o nu``."""
    l, f, c, s, wa, d, u, w, h, lam, kp, b, tau, r_diag, dt = chain[:15]
    kappa = chain[18]
    n = d.shape[0]
    H = seg.shape[0]
    moving_x, moving_u = x_ref.shape[0] > 1, u_ref.shape[0] > 1
    y, r = np.empty(n), np.empty(n)
    t = np.empty(n)
    for a in range(n):
        t[a] = hom * tau[a]
    x = np.empty(2 * n)
    for a in range(2 * n):
        x[a] = hom * x0[a]
        X[0, a] = x[a]
    for k in range(H):
        _step(l, f, kappa, c, s, wa, u, h, lam, dt, kp, b, t, x, k, U, seg[k], X, y, r)
    grad[:, :] = 0.0
    cost = 0.0
    lq, lv = np.empty(n), np.empty(n)  # the costate lam_(k+1)
    nu = np.empty(n)
    kx = H if moving_x else 0
    e = np.empty(2 * n)
    for a in range(2 * n):
        e[a] = X[H, a] - hom * x_ref[kx, a]
    for a in range(2 * n):
        acc = 0.0
        for k in range(2 * n):
            acc += Q_f[a, k] * e[k]
        cost += e[a] * acc
        if a < n:
            lq[a] = 2.0 * acc
        else:
            lv[a - n] = 2.0 * acc
    for k in range(H - 1, -1, -1):
        sk = seg[k]
        ku = k if moving_u else 0
        for a in range(n):
            v = U[sk, a] - hom * u_ref[ku, a]
            cost += r_diag[a] * v * v
            grad[sk, a] += 2.0 * r_diag[a] * v
        for a in range(n):  # nu = M^-1 (lam_v + dt lam_q)
            nu[a] = lv[a] + dt * lq[a]
        _step_solve(u, h, lam, nu, 0)
        for a in range(n):
            grad[sk, a] += dt * b[a] * nu[a]
        _explicit_apply(l, f, kappa, c, s, wa, dt, nu, 0, True, y, r)  # (D0 - dt C0') nu
        kx = k if moving_x else 0
        for a in range(n):
            eq = X[k, a] - hom * x_ref[kx, a]
            ev = X[k, n + a] - hom * x_ref[kx, n + a]
            cost += q_diag[a] * eq * eq + q_diag[n + a] * ev * ev
            lq[a] = 2.0 * q_diag[a] * eq + lq[a] - dt * kp[a] * nu[a]
            lv[a] = 2.0 * q_diag[n + a] * ev + r[a]
    return cost


def semi_implicit_matrices(D, C, friction, kp, kd, b, tau, dt):
    """``(Ad (2N, 2N), Bd (2N, N), cd (2N,))``: the semi-implicit step formed densely from
    ``D0``, ``C0`` (without friction), ``F_v``, the PD's gains and ``b``, ``tau`` (each
    ``(N,)``), NumPy: the tests' oracle for :func:`chain_adjoint_pass`, and what the
    formed model's pass takes to be timed beside it."""
    n = D.shape[0]
    M = D + np.diag(dt * (friction + kd) + dt * dt * kp)
    Minv = np.linalg.inv(M)
    V = np.hstack([-dt * Minv * kp, Minv @ (D - dt * C)])  # v+ = V x + ...
    Ad = np.vstack([np.hstack([np.eye(n), np.zeros((n, n))]) + dt * V, V])
    Bv = dt * Minv * b
    Bd = np.vstack([dt * Bv, Bv])
    cv = dt * Minv @ tau
    return Ad, Bd, np.concatenate([dt * cv, cv])


# -- the mass coordinates: z = (I_S kron T0) v with T0 = chol(D0), semiseparable ---------------
@njit(cache=True, inline="always")
def _factor_apply(u, h0, lam0, x, xo, out, oo):
    """``out[oo:oo + N] = T0 x[xo:xo + N]``, ``T0[a, b] = u_a' h0_b`` below the diagonal and
    ``lam0`` on it: one sweep."""
    n = lam0.shape[0]
    r0, r1, r2 = 0.0, 0.0, 0.0
    for a in range(n):
        xa = x[xo + a]
        out[oo + a] = lam0[a] * xa + u[a, 0] * r0 + u[a, 1] * r1 + u[a, 2] * r2
        r0 += h0[a, 0] * xa
        r1 += h0[a, 1] * xa
        r2 += h0[a, 2] * xa


@njit(cache=True, inline="always")
def _factor_transpose_apply(u, h0, lam0, y, yo, out, oo):
    """``out[oo:oo + N] = T0' y[yo:yo + N]``: one sweep from the tip."""
    n = lam0.shape[0]
    r0, r1, r2 = 0.0, 0.0, 0.0
    for a in range(n - 1, -1, -1):
        ya = y[yo + a]
        out[oo + a] = lam0[a] * ya + h0[a, 0] * r0 + h0[a, 1] * r1 + h0[a, 2] * r2
        r0 += u[a, 0] * ya
        r1 += u[a, 1] * ya
        r2 += u[a, 2] * ya


@njit(cache=True)
def _inverse_weights(u, h0, lam0, weight):
    """``diag(T0^-1 diag(weight) T0^-T)`` (``(N,)``) in ``O(N)``: with ``Phi_a = I - h0_a
    u_a' / lam0_a`` the forward substitution's transition, ``(T0^-1)[j, k] = -u_j' Phi_(j-1)
    ... Phi_(k+1) h0_k / (lam0_j lam0_k)`` below the diagonal, so the weighted row norms
    are ``(weight_j + u_j' S_j u_j) / lam0_j^2`` with ``S_(j+1) = Phi_j S_j Phi_j' +
    weight_j h0_j h0_j' / lam0_j^2``."""
    n = lam0.shape[0]
    out = np.empty(n)
    S = np.zeros((3, 3))
    Phi, T = np.empty((3, 3)), np.empty((3, 3))
    for j in range(n):
        acc = weight[j]
        for a in range(3):
            for b in range(3):
                acc += u[j, a] * S[a, b] * u[j, b]
        out[j] = acc / (lam0[j] * lam0[j])
        for a in range(3):
            for b in range(3):
                Phi[a, b] = (1.0 if a == b else 0.0) - h0[j, a] * u[j, b] / lam0[j]
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for k in range(3):
                    acc += Phi[a, k] * S[k, b]
                T[a, b] = acc
        scale = weight[j] / (lam0[j] * lam0[j])
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for k in range(3):
                    acc += T[a, k] * Phi[b, k]
                S[a, b] = acc + scale * h0[j, a] * h0[j, b]
    return out


@njit(cache=True)
def _factor_weights(u, h0, lam0, weight):
    """``diag(T0' diag(weight) T0)`` (``(N,)``): ``weight_j lam0_j^2 + h0_j' (sum_(a > j)
    weight_a u_a u_a') h0_j``, one sweep from the tip."""
    n = lam0.shape[0]
    out = np.empty(n)
    S = np.zeros((3, 3))
    for j in range(n - 1, -1, -1):
        acc = weight[j] * lam0[j] * lam0[j]
        for a in range(3):
            for b in range(3):
                acc += h0[j, a] * S[a, b] * h0[j, b]
        out[j] = acc
        for a in range(3):
            for b in range(3):
                S[a, b] += weight[j] * u[j, a] * u[j, b]
    return out


@njit(cache=True)
def _terminal_weights(u, h0, lam0, Q_f):
    """Each joint's ``2 x 2`` share of the terminal weight in ``p = T0' q``: the entries
    ``(j, j)`` of ``T0^-1 Q_f[qq] T0^-T``, ``T0^-1 Q_f[qv] T0^-T`` and ``T0^-1 Q_f[vv]
    T0^-T``, ``(N, 3)``. A diagonal ``Q_f`` by :func:`_inverse_weights` (``O(N)``); a full
    one by ``2N`` solves with ``T0`` (``O(N^2)``, its own size)."""
    n = lam0.shape[0]
    diagonal = True
    for a in range(2 * n):
        for b in range(2 * n):
            diagonal = diagonal and (a == b or Q_f[a, b] == 0.0)
    out = np.zeros((n, 3))
    if diagonal:
        wq, wv = np.empty(n), np.empty(n)
        for a in range(n):
            wq[a], wv[a] = Q_f[a, a], Q_f[n + a, n + a]
        out[:, 0] = _inverse_weights(u, h0, lam0, wq)
        out[:, 2] = _inverse_weights(u, h0, lam0, wv)
        return out
    # Y = T0^-1 [Q_qq Q_qv Q_vv] column by column, then the diagonals of Y T0^-T = (T0^-1 Y')'
    for blk in range(3):
        ro, co = (0, 0) if blk == 0 else ((0, n) if blk == 1 else (n, n))
        Y = np.empty((n, n))
        col = np.empty(n)
        for k in range(n):
            for a in range(n):
                col[a] = Q_f[ro + a, co + k]
            _lower_solve(u, h0, lam0, col)
            for a in range(n):
                Y[a, k] = col[a]
        for j in range(n):  # (T0^-1 Y[j, :]')_j
            for a in range(n):
                col[a] = Y[j, a]
            _lower_solve(u, h0, lam0, col)
            out[j, blk] = col[j]
    return out


@njit(cache=True, inline="always")
def _lower_solve(u, h0, lam0, y):
    """``y <- T0^-1 y`` in place (forward substitution, one sweep)."""
    n = lam0.shape[0]
    r0, r1, r2 = 0.0, 0.0, 0.0
    for a in range(n):
        ya = (y[a] - (u[a, 0] * r0 + u[a, 1] * r1 + u[a, 2] * r2)) / lam0[a]
        y[a] = ya
        r0 += h0[a, 0] * ya
        r1 += h0[a, 1] * ya
        r2 += h0[a, 2] * ya


@njit(cache=True)
def chain_mass_blocks(chain, q_diag, Q_f, seg, S):
    """Each joint's Hessian in the mass coordinates ``v`` (``z = (I_S kron T0) v``, ``T0 =
    chol(D0)``, torque level), as the joint's own double integrator: ``(M (N, S, S), L (N,
    S, S), ok)`` with ``L`` the lower Cholesky factors.

    In ``p = T0' q`` the frozen model without the Coriolis term is ``p'' = v - T0^-1 F_v
    T0^-T p'``, every joint apart but for the friction's off-diagonal entries; the cost's
    weights there are ``T0^-1 Q T0^-T`` (and ``Q_f``'s), ``T0' R T0`` on ``v``. Each
    joint's block is its damped double integrator's (damping ``c_j``, the friction's
    diagonal there; stepped as the pass steps, ``p'+ = (p' + dt v) / (1 + dt c_j)``, ``p+
    = p + dt p'+``) under the diagonals of those weights (:func:`_inverse_weights`,
    :func:`_factor_weights`, :func:`_terminal_weights`): ``O(N H S^2)``, against the exact
    blocks' step response per joint, ``O(H N^2)``. The Coriolis term and the
    off-diagonal entries are what the blocks leave out; any positive definite blocks keep
    each step a descent step (the line search is exact), so they cost iterations, never
    the cost's monotonicity."""
    u, h0, lam0, damping = chain[6], chain[15], chain[16], chain[17]
    r_diag, dt = chain[13], chain[14]
    n = lam0.shape[0]
    H = seg.shape[0]
    wq, wv = np.empty(n), np.empty(n)
    for a in range(n):
        wq[a], wv[a] = q_diag[a], q_diag[n + a]
    wq, wv = _inverse_weights(u, h0, lam0, wq), _inverse_weights(u, h0, lam0, wv)
    wf = _terminal_weights(u, h0, lam0, Q_f)
    wr = _factor_weights(u, h0, lam0, r_diag)
    steps = np.zeros(S)
    for k in range(H):
        steps[seg[k]] += 1.0
    Gp, Gv = np.zeros((H + 1, S)), np.zeros((H + 1, S))
    Kq, Kv = np.zeros((S, S)), np.zeros((S, S))
    M, L = np.empty((n, S, S)), np.zeros((n, S, S))
    ok = True
    for j in range(n):
        # the joint's damped double integrator's responses to a unit input over each segment
        decay = 1.0 / (1.0 + dt * damping[j])
        for sg in range(S):
            pp, pv = 0.0, 0.0
            for k in range(H):
                pv = (pv + (dt if seg[k] == sg else 0.0)) * decay
                pp += dt * pv
                Gp[k + 1, sg], Gv[k + 1, sg] = pp, pv
        for a in range(S):
            for b in range(S):
                aq, av = 0.0, 0.0
                for k in range(1, H):
                    aq += Gp[k, a] * Gp[k, b]
                    av += Gv[k, a] * Gv[k, b]
                Kq[a, b], Kv[a, b] = aq, av
        for a in range(S):
            for b in range(S):
                term = (wf[j, 0] * Gp[H, a] * Gp[H, b] + wf[j, 1] * (Gp[H, a] * Gv[H, b] + Gv[H, a] * Gp[H, b])
                        + wf[j, 2] * Gv[H, a] * Gv[H, b])
                M[j, a, b] = 2.0 * (wq[j] * Kq[a, b] + wv[j] * Kv[a, b] + term)
            M[j, a, a] += 2.0 * steps[a] * wr[j]
        for a in range(S):  # Cholesky
            for b in range(a + 1):
                acc = M[j, a, b]
                for k in range(b):
                    acc -= L[j, a, k] * L[j, b, k]
                if a == b:
                    if not acc > 0.0:
                        ok = False
                        acc = 1.0
                    L[j, a, a] = np.sqrt(acc)
                else:
                    L[j, a, b] = acc / L[j, b, b]
    return M, L, ok


@njit(cache=True, inline="always")
def chain_mass_direction(chain, L, g, S, gv, dv, d):
    """The joints' steps in the mass coordinates: ``dv_j = -M_j^-1 (T0' g)_j`` on
    :func:`chain_mass_blocks`' blocks, ``d = (I_S kron T0) dv`` (``(S N,)``), ``O(S N +
    N S^2)``; ``gv (S N,)``, ``dv (S,)`` work."""
    u, h0, lam0 = chain[6], chain[15], chain[16]
    n = lam0.shape[0]
    for sg in range(S):
        _factor_transpose_apply(u, h0, lam0, g, sg * n, gv, sg * n)
    for j in range(n):
        for sg in range(S):
            dv[sg] = -gv[sg * n + j]
        _cholesky_substitute(L, j, S, dv)
        for sg in range(S):
            gv[sg * n + j] = dv[sg]
    for sg in range(S):
        _factor_apply(u, h0, lam0, gv, sg * n, d, sg * n)


@njit(cache=True, inline="always")
def _cholesky_substitute(L, j, m, y):
    """``y <- (L_j L_j')^-1 y`` for the factor ``L[j] (m, m)``."""
    for a in range(m):
        acc = y[a]
        for k in range(a):
            acc -= L[j, a, k] * y[k]
        y[a] = acc / L[j, a, a]
    for a in range(m - 1, -1, -1):
        acc = y[a]
        for k in range(a + 1, m):
            acc -= L[j, k, a] * y[k]
        y[a] = acc / L[j, a, a]
