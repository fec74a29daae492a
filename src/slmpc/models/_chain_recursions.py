"""The planar chain's ``D``, ``D^-1`` and ``C`` applied in ``O(N)`` (Numba), never formed.

In absolute angles ``theta = L q`` the chain's mass matrix is ``K = M o cos(theta_a -
theta_b) + diag(I_z)`` with ``D = L' K L`` (:class:`slmpc.models.rigid.PlanarChain`).
The link-pair coefficients are semiseparable: for ``a < b``, ``M[a, b] = l_a f_b`` with
``f_b = m_b lc_b + l_b sum_(i > b) m_i`` (the mass beyond link ``b`` acts at its far
joint). With ``cos(theta_a - theta_b) = cos theta_a cos theta_b + sin theta_a sin
theta_b``, ``K`` is a rank-2 semiseparable matrix plus a diagonal, and so are the
products that matter:

- ``K x``: two running sums from each end, ``O(N)``; ``D x = L' K (L x)``, the products
  with ``L`` and ``L'`` being prefix and suffix sums.
- ``K^-1 y``: the Cholesky factor of such a matrix is semiseparable too, ``Lk[a, b] =
  p_a' h_b`` below the diagonal (``p_a = f_a (cos theta_a, sin theta_a)``), and its
  generators come from one recursion over a ``2 x 2`` running sum; the triangular solves
  are two more. ``D^-1 b = L^-1 K^-1 L'^-1 b``, ``L^-1`` a difference.
- ``C v``: ``C = L' (M o sin(theta_a - theta_b)) diag(L q') L``, the same running sums
  with the sine's two terms; ``C' v`` from ``M o sin`` being antisymmetric.

These are what a pass over the coupled Fixed-State model would need to apply it without
forming it; ``slmpc.bench.coupled`` times one such product against the formed model's
dense one. The semi-implicit step that such a pass takes (``coupling_model="semi_implicit"``)
is :mod:`slmpc.models._chain_pass`; Coupled Torque's own blocks in ``O(N)`` are
:mod:`slmpc.models._chain_ct`. The sweeps are inlined into their callers (``inline="always"``) and make no
views: called apart, or slicing, each array's reference count costs more than a short
chain's sweep. The dense matrices of :class:`~slmpc.models.rigid.PlanarChain` are the tests'
oracle.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._kernel_flags import FASTMATH


def chain_generators(m, l, lc, inertia):
    """``(l, f, kappa)``: the semiseparable generators of the chain's absolute-angle mass
    matrix (``M[a, b] = l_a f_b`` for ``a < b``) and its diagonal ``kappa = diag(M) +
    I_z``, each ``(N,)``."""
    m, l, lc, inertia = (np.asarray(v, dtype=float) for v in (m, l, lc, inertia))
    beyond = np.concatenate([np.cumsum(m[::-1])[::-1][1:], [0.0]])  # sum_(i > b) m_i
    return l.copy(), m * lc + l * beyond, m * lc**2 + l**2 * beyond + inertia


@njit(cache=True, inline="always")
def _absolute_product(l, f, kappa, c, s, x, out):
    """``out = K x`` with ``K = M o cos(theta_a - theta_b) + diag(kappa - diag M)``,
    ``c, s`` the cosines and sines of ``theta``."""
    n = c.shape[0]
    sc, ss = 0.0, 0.0  # sum_(b > a) f_b (cos, sin) theta_b x_b
    for a in range(n - 1, -1, -1):
        out[a] = kappa[a] * x[a] + l[a] * (c[a] * sc + s[a] * ss)
        sc += f[a] * c[a] * x[a]
        ss += f[a] * s[a] * x[a]
    sc, ss = 0.0, 0.0  # sum_(b < a) l_b (cos, sin) theta_b x_b
    for a in range(n):
        out[a] += f[a] * (c[a] * sc + s[a] * ss)
        sc += l[a] * c[a] * x[a]
        ss += l[a] * s[a] * x[a]


@njit(cache=True, inline="always")
def _sine_product(l, f, c, s, y, out):
    """``out = (M o sin(theta_a - theta_b)) y`` (``sin(ta - tb) = sin ta cos tb - cos ta sin tb``)."""
    n = c.shape[0]
    sc, ss = 0.0, 0.0
    for a in range(n - 1, -1, -1):
        out[a] = l[a] * (s[a] * sc - c[a] * ss)
        sc += f[a] * c[a] * y[a]
        ss += f[a] * s[a] * y[a]
    sc, ss = 0.0, 0.0
    for a in range(n):
        out[a] += f[a] * (s[a] * sc - c[a] * ss)
        sc += l[a] * c[a] * y[a]
        ss += l[a] * s[a] * y[a]


@njit(cache=True, inline="always")
def _absolute_factor(l, f, kappa, c, s, h, lam):
    """The semiseparable Cholesky factor of ``K``: ``Lk[a, b] = p_a' h_b`` below the
    diagonal (``p_a = f_a (c_a, s_a)``), ``lam`` on it, into ``h (N, 2)`` and ``lam
    (N,)``, ``O(N)``. False where a pivot is not positive (then incomplete)."""
    n = c.shape[0]
    P00, P01, P11 = 0.0, 0.0, 0.0  # sum_(b < a) h_b h_b'
    for a in range(n):
        p0, p1 = f[a] * c[a], f[a] * s[a]
        Pp0, Pp1 = P00 * p0 + P01 * p1, P01 * p0 + P11 * p1
        pivot = kappa[a] - (p0 * Pp0 + p1 * Pp1)
        if not pivot > 0.0:
            return False
        lam[a] = np.sqrt(pivot)
        h[a, 0] = (l[a] * c[a] - Pp0) / lam[a]
        h[a, 1] = (l[a] * s[a] - Pp1) / lam[a]
        P00 += h[a, 0] * h[a, 0]
        P01 += h[a, 0] * h[a, 1]
        P11 += h[a, 1] * h[a, 1]
    return True


@njit(cache=True, inline="always")
def _mass_solve_factored(f, c, s, h, lam, y):
    """``y <- D^-1 y`` in place from :func:`_absolute_factor`'s factor: ``L^-1 Lk'^-1
    Lk^-1 L'^-1``, four sweeps."""
    n = c.shape[0]
    for a in range(n - 1):  # L'^-1: differences from the tip
        y[a] -= y[a + 1]
    r0, r1 = 0.0, 0.0  # Lk w = y: w_a = (y_a - p_a' sum_(b < a) h_b w_b) / lam_a
    for a in range(n):
        y[a] = (y[a] - f[a] * (c[a] * r0 + s[a] * r1)) / lam[a]
        r0 += h[a, 0] * y[a]
        r1 += h[a, 1] * y[a]
    r0, r1 = 0.0, 0.0  # Lk' z = w: z_a = (w_a - h_a' sum_(c > a) p_c z_c) / lam_a
    for a in range(n - 1, -1, -1):
        y[a] = (y[a] - (h[a, 0] * r0 + h[a, 1] * r1)) / lam[a]
        r0 += f[a] * c[a] * y[a]
        r1 += f[a] * s[a] * y[a]
    for a in range(n - 1, 0, -1):  # L^-1: differences from the base
        y[a] -= y[a - 1]


@njit(cache=True)
def mass_product(l, f, kappa, q, x):
    """``D(q) x`` (``(N,)``) in ``O(N)``."""
    th = np.cumsum(q)
    y = np.cumsum(x)  # L x
    z = np.empty(q.shape[0])
    _absolute_product(l, f, kappa, np.cos(th), np.sin(th), y, z)
    for a in range(q.shape[0] - 2, -1, -1):  # L' z
        z[a] += z[a + 1]
    return z


@njit(cache=True)
def mass_solve(l, f, kappa, q, b):
    """``(D(q)^-1 b (N,), ok)`` in ``O(N)``, the factorization included; ``ok`` False
    where ``D`` is not positive definite to working precision."""
    n = q.shape[0]
    th = np.cumsum(q)
    c, s = np.cos(th), np.sin(th)
    h, lam = np.empty((n, 2)), np.empty(n)
    y = b.copy()
    if not _absolute_factor(l, f, kappa, c, s, h, lam):
        return y, False
    _mass_solve_factored(f, c, s, h, lam, y)
    return y, True


@njit(cache=True, inline="always")
def _coriolis_apply(l, f, friction, c, s, w, v, offset, transpose, y, z):
    """``z = (C + F_v) v`` (or the transpose's product) from the cosines, sines and
    absolute rates ``w``, ``v`` the ``N`` entries of ``v`` from ``offset`` (no view made:
    in a compiled loop a view's reference count costs more than a short chain's sweep);
    ``y`` is work (``(N,)``)."""
    n = c.shape[0]
    acc = 0.0
    for a in range(n):  # L v
        acc += v[offset + a]
        y[a] = acc * (1.0 if transpose else w[a])
    _sine_product(l, f, c, s, y, z)
    if transpose:  # (M o sin)' = -(M o sin), then diag(w)
        for a in range(n):
            z[a] *= -w[a]
    for a in range(n - 2, -1, -1):  # L'
        z[a] += z[a + 1]
    for a in range(n):
        z[a] += friction[a] * v[offset + a]


@njit(cache=True)
def coriolis_product(l, f, friction, q, qd, v, transpose):
    """``(C(q, q') + F_v) v``, or its transpose's product (``transpose``), in ``O(N)``."""
    th = np.cumsum(q)
    z, y = np.empty(q.shape[0]), np.empty(q.shape[0])
    _coriolis_apply(l, f, friction, np.cos(th), np.sin(th), np.cumsum(qd), v, 0, transpose, y, z)
    return z


@njit(cache=True)
def fixed_state_operator(l, f, kappa, mu, gravity, q0, qd0):
    """What every product with the chain's Fixed-State model at ``(q0, q0')`` shares, made
    once (``O(N)``): ``(c, s, w, h, lam, g0, ok)``, the cosines and sines of the absolute
    angles, the absolute rates, the factor of :func:`_absolute_factor` and the gravity
    torques."""
    n = q0.shape[0]
    th = np.cumsum(q0)
    c, s = np.cos(th), np.sin(th)
    h, lam = np.empty((n, 2)), np.empty(n)
    ok = _absolute_factor(l, f, kappa, c, s, h, lam)
    g0 = np.empty(n)
    acc = 0.0
    for a in range(n - 1, -1, -1):
        acc += gravity * mu[a] * c[a]
        g0[a] = acc
    return c, s, np.cumsum(qd0), h, lam, g0, ok


@njit(cache=True, inline="always")
def fixed_state_apply(l, f, friction, c, s, w, h, lam, g0, x, u, out, y, r):
    """``out = [q'; D0^-1 (u - (C0 + F_v) q' - g0)]`` for ``x = [q; q'] (2N,)``, ``u (N,)``:
    one product with the Fixed-State model (:func:`fixed_state_operator`'s parts), in
    ``O(N)`` and allocating nothing (``y, r (N,)`` work)."""
    n = c.shape[0]
    _coriolis_apply(l, f, friction, c, s, w, x, n, False, y, r)
    for a in range(n):
        r[a] = u[a] - r[a] - g0[a]
        out[a] = x[n + a]
    _mass_solve_factored(f, c, s, h, lam, r)
    for a in range(n):
        out[n + a] = r[a]


@njit(cache=True)
def fixed_state_product(l, f, kappa, friction, mu, gravity, q0, qd0, x, u):
    """One product with the chain's Fixed-State model at ``(q0, q0')``, made from scratch:
    ``(f (2N,), ok)`` (:func:`fixed_state_operator` then :func:`fixed_state_apply`)."""
    n = q0.shape[0]
    c, s, w, h, lam, g0, ok = fixed_state_operator(l, f, kappa, mu, gravity, q0, qd0)
    out = np.empty(2 * n)
    fixed_state_apply(l, f, friction, c, s, w, h, lam, g0, x, u, out, np.empty(n), np.empty(n))
    return out, ok


@njit(cache=True)
def repeat_fixed_state_apply(l, f, friction, c, s, w, h, lam, g0, x, u, repeats):
    """:func:`fixed_state_apply` ``repeats`` times (for timing without the call's
    overhead; the operator made once, as a control step would); returns the last
    result's sum."""
    n = c.shape[0]
    out, y, r = np.empty(2 * n), np.empty(n), np.empty(n)
    total = 0.0
    for _ in range(repeats):
        fixed_state_apply(l, f, friction, c, s, w, h, lam, g0, x, u, out, y, r)
        total = out.sum()
    return total


@njit(cache=True, fastmath=FASTMATH)
def repeat_dense_product(A, x, repeats):
    """``A x`` ``repeats`` times in plain loops, vectorized as the solvers' passes are
    (``FASTMATH``): the formed model's product, timed alike; returns the last result's
    sum."""
    n, k = A.shape
    out = np.empty(n)
    total = 0.0
    for _ in range(repeats):
        for i in range(n):
            acc = 0.0
            for j in range(k):
                acc += A[i, j] * x[j]
            out[i] = acc
        total = out.sum()
    return total
