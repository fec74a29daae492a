"""The exact zero-order-hold step by the blocks of its exponential (Numba).

``expm(dt [[A, G], [0, 0]]) = [[E, H], [0, I]]``: ``E = exp(dt A)`` and
``H = int_0^dt exp(A s) ds G``, the exact step of ``x' = A x + G w`` for ``w`` held. Every
power and every polynomial of the augmented matrix keeps its form
(``[[X, Y], [0, sigma I]]``), so each product costs ``n^2 (n + m)`` instead of
``(n + m)^3``, and the scaling follows ``dt A`` alone (below). The Kalman filter's step
(``G = [F, B u + c]``) and the controller's discretization of one large block
(``G = [B, c]``, :func:`slmpc.discretization.zoh`) use it.

Method of :func:`zoh_augmented`: scaling and squaring with the [13/13] Padé
approximant (Higham, "The scaling and squaring method for the matrix exponential
revisited", SIAM J. Matrix Anal. Appl. 26, 2005: its evaluation in six products, and
its bound ``THETA13`` below which the backward error is under the unit roundoff). The
approximant's backward error is a power series in the matrix whose terms past degree
26 are ``c_k [[A^k, A^(k-1) G], [0, 0]]``; with ``||dt A||_1 <= THETA13`` the error of
the ``G`` block relative to ``||G||`` is bounded by the same series as that of ``A``,
so the norm of ``G`` (the held input and the model's constant, which can be large)
needs no squarings of its own. Tested against :func:`scipy.linalg.expm`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: coefficients b_0 .. b_13 of the [13/13] Padé approximant (Higham 2005, eq. 2.12)
PADE13 = np.array([64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
                   129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
                   40840800.0, 960960.0, 16380.0, 182.0, 1.0])
#: 1-norm of ``dt A`` up to which the [13/13] approximant needs no scaling (Higham 2005, table 2.3)
THETA13 = 5.371920351148152


# ----------------------------------------------------------------------------------------
# block upper-triangular matrices [[X, Y], [0, sigma I]], stored as T = [X | Y] (n, n + m)
@njit(cache=True)
def _times(L, R, sigma_r, out, LX):
    """``out = L R`` for ``L = [[L_X, L_Y], [0, .]]``, ``R = [[R_X, R_Y], [0, sigma_r I]]``:
    ``[L_X R_X | L_X R_Y + sigma_r L_Y]`` (the product's sigma is the caller's). ``LX (n, n)``:
    scratch for the contiguous ``L_X`` BLAS needs (at these sizes BLAS is twice the loops' speed)."""
    n, w = L.shape
    LX[:, :] = L[:, :n]
    np.dot(LX, R, out)
    if sigma_r != 0.0:
        for i in range(n):
            for j in range(n, w):
                out[i, j] += sigma_r * L[i, j]


@njit(cache=True)
def _even(out, add, M6, M4, M2, c6, c4, c2, c0):
    """``out = c6 M6 + c4 M4 + c2 M2 + c0 I`` (``I`` on the ``X`` block), added to ``out`` if ``add``."""
    n, w = out.shape
    for i in range(n):
        for j in range(w):
            term = c6 * M6[i, j] + c4 * M4[i, j] + c2 * M2[i, j]
            out[i, j] = out[i, j] + term if add else term
        out[i, i] += c0


@njit(cache=True)
def _solve_left(D, N):
    """Overwrite ``N (n, w)`` with ``D^-1 N`` for ``D (n, n)`` (destroyed): partial pivoting."""
    n, w = N.shape
    for k in range(n):
        p = k
        big = abs(D[k, k])
        for i in range(k + 1, n):
            if abs(D[i, k]) > big:
                big = abs(D[i, k])
                p = i
        if p != k:
            for j in range(n):
                D[k, j], D[p, j] = D[p, j], D[k, j]
            for j in range(w):
                N[k, j], N[p, j] = N[p, j], N[k, j]
        piv = D[k, k]
        for i in range(k + 1, n):
            f = D[i, k] / piv
            if f != 0.0:
                for j in range(k + 1, n):
                    D[i, j] -= f * D[k, j]
                for j in range(w):
                    N[i, j] -= f * N[k, j]
    for k in range(n - 1, -1, -1):
        inv = 1.0 / D[k, k]
        for j in range(w):
            N[k, j] *= inv
        for i in range(k):
            f = D[i, k]
            if f != 0.0:
                for j in range(w):
                    N[i, j] -= f * N[k, j]


@njit(cache=True)
def zoh_augmented(A, G, dt, b, out):
    """``out (n, n + m) = [E | H]`` with ``[[E, H], [0, I]] = expm(dt [[A, G], [0, 0]])``.

    ``A (n, n)``, ``G (n, m)``, ``b`` :data:`PADE13`. ``E = exp(dt A)`` and
    ``H = int_0^dt exp(A s) ds G``: the exact step of ``x' = A x + G w`` for ``w`` held.
    Non-finite input gives NaN. Method: module docstring.
    """
    n, m = G.shape
    w = n + m
    finite = True
    norm = 0.0
    for j in range(n):
        col = 0.0
        for i in range(n):
            col += abs(A[i, j])
            finite = finite and np.isfinite(A[i, j])
        norm = max(norm, col)
    for i in range(n):
        for j in range(m):
            finite = finite and np.isfinite(G[i, j])
    if not (finite and np.isfinite(dt)):
        out[:, :] = np.nan
        return
    norm *= dt
    s = 0
    if norm > THETA13:
        s = int(math.ceil(math.log2(norm / THETA13)))
    h = dt * 0.5**s
    M = np.empty((n, w))
    M2 = np.empty((n, w))
    M4 = np.empty((n, w))
    M6 = np.empty((n, w))
    T = np.empty((n, w))
    U = np.empty((n, w))
    V = np.empty((n, w))
    LX = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            M[i, j] = h * A[i, j]
        for j in range(m):
            M[i, n + j] = h * G[i, j]
    _times(M, M, 0.0, M2, LX)
    _times(M2, M2, 0.0, M4, LX)
    _times(M4, M2, 0.0, M6, LX)
    # U = M (M6 (b13 M6 + b11 M4 + b9 M2) + b7 M6 + b5 M4 + b3 M2 + b1 I)
    _even(T, False, M6, M4, M2, b[13], b[11], b[9], 0.0)
    _times(M6, T, 0.0, V, LX)
    _even(V, True, M6, M4, M2, b[7], b[5], b[3], b[1])
    _times(M, V, b[1], U, LX)
    # V = M6 (b12 M6 + b10 M4 + b8 M2) + b6 M6 + b4 M4 + b2 M2 + b0 I
    _even(T, False, M6, M4, M2, b[12], b[10], b[8], 0.0)
    _times(M6, T, 0.0, V, LX)
    _even(V, True, M6, M4, M2, b[6], b[4], b[2], b[0])
    # r = (V - U)^-1 (V + U); both have b0 I in the corner, so its blocks are
    # X = D_X^-1 N_X and Y = D_X^-1 (N_Y - D_Y)
    for i in range(n):
        for j in range(w):
            T[i, j] = V[i, j] - U[i, j]  # D
            U[i, j] = V[i, j] + U[i, j]  # N
        for j in range(n, w):
            U[i, j] -= T[i, j]
    LX[:, :] = T[:, :n]
    _solve_left(LX, U)
    for _ in range(s):  # [[X, Y], [0, I]]^2 = [[X^2, X Y + Y], [0, I]]
        _times(U, U, 1.0, T, LX)
        U, T = T, U
    out[:, :] = U


@njit(cache=True)
def zoh_stack(A, G, dt, b):
    """:func:`zoh_augmented` of every block: ``A (J, n, n)``, ``G (J, n, m)`` -> ``(J, n, n + m)``."""
    J, n, m = G.shape
    out = np.empty((J, n, n + m))
    for j in range(J):
        zoh_augmented(A[j], G[j], dt, b, out[j])
    return out
