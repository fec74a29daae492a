"""Compiled kernel of the interior point of state-limited step QPs (Numba).

:func:`interior_point_blocks` runs, block after block, the method of
:func:`slmpc.solvers.constrained.interior_point` (its NumPy reference, vectorized over the
blocks) with scalar loops. It uses the rows' structure: a state row of step ``k`` is
zero in the columns of the segments that start at or after ``k``, so each row is stored
with its ``width``, the columns up to its last non-zero. The Newton matrix
``P + C' E^-1 C`` is built from the rows grouped by width, one matrix product (BLAS) per
group on its leading columns, about a third of the dense product's work; rows with one
non-zero (the input bounds) only touch the diagonal. The predictor and the corrector
solve with it by LU (LAPACK), as the reference does: late iterations make it nearly
singular, where a Cholesky factorization can fail on rounding.

This module imports Numba at import time; :mod:`slmpc.solvers.constrained` imports it
on first use.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: fraction of the step to the boundary (as the NumPy reference's)
TO_BOUNDARY = 0.995


@njit(cache=True)
def _rows_times(C, width, z, out):
    """``out = C z`` over each row's width."""
    for r in range(C.shape[0]):
        acc = 0.0
        for c in range(width[r]):
            acc += C[r, c] * z[c]
        out[r] = acc


@njit(cache=True)
def _rows_transposed_times(C, width, y, out):
    """``out = C' y`` over each row's width."""
    out[:] = 0.0
    for r in range(C.shape[0]):
        yr = y[r]
        if yr != 0.0:
            for c in range(width[r]):
                out[c] += C[r, c] * yr


@njit(cache=True)
def _direction(C, width, soft, K, r_d, r_p, r_s, r_yw, r_vs, y, w, s, v, E_inv, h, tmp, rhs, dz, Cdz, dy, dw, ds, dv):
    """The Newton direction for the complementarity right-hand sides ``r_yw``, ``r_vs``;
    False (and no direction) when the right-hand side is not finite."""
    m = C.shape[0]
    for r in range(m):
        hr = -r_p[r] - r_yw[r] / y[r]
        if soft[r]:
            hr += (r_vs[r] + s[r] * r_s[r]) / v[r]
        h[r] = hr
        tmp[r] = E_inv[r] * hr
    _rows_transposed_times(C, width, tmp, rhs)
    for a in range(rhs.shape[0]):
        rhs[a] -= r_d[a]
    if not np.all(np.isfinite(rhs)):
        return False
    dz[:] = np.linalg.solve(K, rhs)
    _rows_times(C, width, dz, Cdz)
    for r in range(m):
        dy[r] = E_inv[r] * (h[r] - Cdz[r])
        dw[r] = -(r_yw[r] + w[r] * dy[r]) / y[r]
        if soft[r]:
            dv[r] = r_s[r] - dy[r]
            ds[r] = -(r_vs[r] + s[r] * dv[r]) / v[r]
        else:
            dv[r] = 0.0
            ds[r] = 0.0
    return True


@njit(cache=True)
def _longest(soft, w, dw, y, dy, s, ds, v, dv) -> float:
    """The longest step that keeps ``w, y`` (and the soft rows' ``s, v``) non-negative."""
    a = np.inf
    for r in range(w.shape[0]):
        if dw[r] < 0.0:
            a = min(a, -w[r] / dw[r])
        if dy[r] < 0.0:
            a = min(a, -y[r] / dy[r])
        if soft[r]:
            if ds[r] < 0.0:
                a = min(a, -s[r] / ds[r])
            if dv[r] < 0.0:
                a = min(a, -v[r] / dv[r])
    return a


@njit(cache=True)
def _row_groups(C, width):
    """The rows ordered for :func:`_newton_matrix`: ``(single, col, groups, order)`` with
    ``single`` the rows of one non-zero (in column ``col``), ``order`` the others sorted by
    width and ``groups (g, 3)`` their runs ``(start, stop, width)`` in ``order``."""
    m = C.shape[0]
    nonzeros = np.zeros(m, dtype=np.int64)
    col = np.zeros(m, dtype=np.int64)
    for r in range(m):
        for c in range(width[r]):
            if C[r, c] != 0.0:
                nonzeros[r] += 1
                col[r] = c
    single = np.flatnonzero(nonzeros == 1)
    multi = np.flatnonzero(nonzeros > 1)
    order = multi[np.argsort(width[multi], kind="mergesort")]
    groups = np.zeros((order.shape[0], 3), dtype=np.int64)
    g = 0
    for i in range(order.shape[0]):
        if i == 0 or width[order[i]] != width[order[i - 1]]:
            groups[g, 0] = i
            groups[g, 2] = width[order[i]]
            g += 1
        groups[g - 1, 1] = i + 1
    return single, col[single], groups[:g], order


@njit(cache=True)
def _newton_matrix(P, C, E_inv, single, col, groups, order, K):
    """``K = P + C' diag(E_inv) C`` (full), by width groups (see the module docstring)."""
    K[:, :] = P
    for i in range(single.shape[0]):
        r = single[i]
        c = col[i]
        K[c, c] += E_inv[r] * C[r, c] * C[r, c]
    for g in range(groups.shape[0]):
        start, stop, W = groups[g, 0], groups[g, 1], groups[g, 2]
        rows = np.empty((stop - start, W))
        for i in range(start, stop):
            r = order[i]
            root = np.sqrt(E_inv[r])
            for c in range(W):
                rows[i - start, c] = root * C[r, c]
        K[:W, :W] += np.dot(rows.T, rows)


@njit(cache=True)
def _interior_point_one(P, q, C, d, soft, cost, width, z, y, s, eps, max_iter):
    """One block, in place on ``z (n,)``, ``y (m,)``, ``s (m,)``; ``(iterations, converged)``."""
    m, n = C.shape
    rows = np.empty((17, m))  # the row vectors in one allocation
    w, v, Cz, r_p, r_s, E_inv, h, tmp, Cdz = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5], rows[6], rows[7], \
        rows[8]
    r_yw, r_vs, dy, dw, ds, dv, dy_a, dw_a = rows[9], rows[10], rows[11], rows[12], rows[13], rows[14], rows[15], \
        rows[16]
    more = np.empty((2, m))
    ds_a, dv_a = more[0], more[1]
    cols = np.empty((5, n))
    Pz, r_d, rhs, dz, dz_a = cols[0], cols[1], cols[2], cols[3], cols[4]
    K = np.empty((n, n))
    single, col, groups, order = _row_groups(C, width)
    _rows_times(C, width, z, Cz)
    pairs = m
    qmax, dmax, cmax = 0.0, 1.0, 1.0
    for a in range(n):
        qmax = max(qmax, abs(q[a]))
    for r in range(m):
        dmax = max(dmax, 1.0 + abs(d[r]))
        if soft[r]:
            pairs += 1
            cmax = max(cmax, 1.0 + cost[r])
            s[r] = max(d[r] - Cz[r], 0.0) + 1.0
            y[r] = min(1.0, 0.5 * cost[r])
            v[r] = cost[r] - y[r]
        else:
            s[r] = 0.0
            y[r] = 1.0
            v[r] = 1.0
        w[r] = max(Cz[r] + s[r] - d[r], 1.0)
    iterations = 0
    while True:
        _rows_times(C, width, z, Cz)
        _rows_transposed_times(C, width, y, r_d)
        pz_max, rd_max, objective = 0.0, 0.0, 0.0
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += P[a, b] * z[b]
            Pz[a] = acc
            r_d[a] = acc + q[a] - r_d[a]
            pz_max = max(pz_max, abs(acc))
            rd_max = max(rd_max, abs(r_d[a]))
            objective += z[a] * (0.5 * acc + q[a])
        rp_max, rs_max, gap = 0.0, 0.0, 0.0
        for r in range(m):
            r_p[r] = Cz[r] + s[r] - d[r] - w[r]
            rp_max = max(rp_max, abs(r_p[r]))
            gap += y[r] * w[r]
            if soft[r]:
                r_s[r] = cost[r] - y[r] - v[r]
                rs_max = max(rs_max, abs(r_s[r]))
                gap += v[r] * s[r]
                objective += cost[r] * s[r]
            else:
                r_s[r] = 0.0
        if (rd_max <= eps * (1.0 + max(qmax, pz_max)) and rp_max <= eps * dmax and rs_max <= eps * cmax
                and gap <= eps * (1.0 + abs(objective))):
            return iterations, True
        if iterations >= max_iter:
            return iterations, False
        iterations += 1
        mu = gap / pairs
        for r in range(m):
            E_inv[r] = 1.0 / (w[r] / y[r] + (s[r] / v[r] if soft[r] else 0.0))
        _newton_matrix(P, C, E_inv, single, col, groups, order, K)
        for a in range(n):
            K[a, a] += 1e-13
        if not np.all(np.isfinite(K)):
            return iterations, False
        # predictor
        for r in range(m):
            r_yw[r] = y[r] * w[r]
            r_vs[r] = v[r] * s[r] if soft[r] else 0.0
        if not _direction(C, width, soft, K, r_d, r_p, r_s, r_yw, r_vs, y, w, s, v, E_inv, h, tmp, rhs, dz_a, Cdz,
                          dy_a, dw_a, ds_a, dv_a):
            return iterations, False
        a_aff = min(1.0, _longest(soft, w, dw_a, y, dy_a, s, ds_a, v, dv_a))
        mu_aff = 0.0
        for r in range(m):
            mu_aff += (w[r] + a_aff * dw_a[r]) * (y[r] + a_aff * dy_a[r])
            if soft[r]:
                mu_aff += (s[r] + a_aff * ds_a[r]) * (v[r] + a_aff * dv_a[r])
        mu_aff /= pairs
        sigma = min(max(mu_aff / max(mu, 1e-300), 0.0), 1.0) ** 3
        # corrector
        for r in range(m):
            r_yw[r] = y[r] * w[r] + dw_a[r] * dy_a[r] - sigma * mu
            r_vs[r] = v[r] * s[r] + ds_a[r] * dv_a[r] - sigma * mu if soft[r] else 0.0
        if not _direction(C, width, soft, K, r_d, r_p, r_s, r_yw, r_vs, y, w, s, v, E_inv, h, tmp, rhs, dz, Cdz, dy,
                          dw, ds, dv):
            return iterations, False
        alpha = min(1.0, TO_BOUNDARY * _longest(soft, w, dw, y, dy, s, ds, v, dv))
        for a in range(n):
            z[a] += alpha * dz[a]
        for r in range(m):
            y[r] += alpha * dy[r]
            w[r] += alpha * dw[r]
            if soft[r]:
                s[r] += alpha * ds[r]
                v[r] += alpha * dv[r]


@njit(cache=True)
def interior_point_blocks(P, q, C, d, soft, cost, width, z0, eps, max_iter):
    """Every block's QP by :func:`_interior_point_one` (see
    :func:`slmpc.solvers.constrained.interior_point` for the problem and the arguments;
    ``width (J, m)`` is each row's columns up to its last non-zero).

    Returns
    -------
    z : (J, n) array; y, s : (J, m) arrays; iterations : (J,) int array; converged : (J,) bool array
    """
    J, m, n = C.shape
    z = z0.copy()
    y = np.empty((J, m))
    s = np.empty((J, m))
    iterations = np.zeros(J, dtype=np.int64)
    converged = np.zeros(J, dtype=np.bool_)
    for j in range(J):
        iterations[j], converged[j] = _interior_point_one(P[j], q[j], C[j], d[j], soft[j], cost[j], width[j], z[j],
                                                          y[j], s[j], eps, max_iter)
    return z, y, s, iterations, converged
