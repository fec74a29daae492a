"""Compiled kernels of the batched QP backend (Numba).

Per-block routines, and kernels that loop over the ``J`` blocks in compiled code:

- :func:`condense_blocks`: the condensed Hessian, gradient and constant of every block
  (the quantities of :func:`slmpc.solvers.qp.condense`, by a backward recursion over
  the segments, :func:`_condense_backward`, instead of matrix powers: an independent
  second implementation). :func:`condense_blocks_forward` does the same by the forward
  recursion (:func:`_condense_one`, what the solver ran before: two to three times the
  work on one large block), kept as a third implementation for the tests.
- :func:`box_qp_blocks`: ``min 1/2 z'Pz + q'z, lo <= z <= hi`` per block, projected
  Newton then a primal active-set method if it stalls (the method of
  :func:`slmpc.solvers.qp.box_qp`, with scalar loops and a small Cholesky, so an
  iteration allocates nothing).
- :func:`rollout_blocks`: predicted states and cost of one candidate per block.
- :func:`solve_blocks`: all three fused, plus the scatter to full vectors: one call
  per control step (the hot path of ``QPSolver(backend="batched")``).

This module imports Numba at import time; :mod:`slmpc.solvers.qp` imports it on first
use (loading the compiled kernels takes a while).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .._kernel_flags import FASTMATH
from ..models._chain_pass import chain_adjoint_pass, chain_mass_blocks, chain_mass_direction

#: Armijo constant of the projected line search
ARMIJO = 1e-4
#: backtracking halvings before a projected Newton line search gives up
MAX_HALVINGS = 30
#: projected Newton iterations before the active-set method takes over
NEWTON_ITERS = 25
#: unknowns from which a Cholesky factorization calls LAPACK (:func:`_factor`): below it
#: the scalar loop, which allocates nothing, is as fast (10 unknowns: equal; 20: the loop)
LAPACK_MIN = 32
#: states per block from which the condensing's products call BLAS (``np.dot``): its
#: call costs a few tenths of a microsecond, more than the loops on Coupled Torque's
#: blocks of two or four states; on the 14 states of a 7-joint block it takes half
#: their time (measured)
BLAS_MIN_STATES = 8
#: status codes of the kernels
SOLVED, MAX_ITER, FAILED, NON_FINITE = 0, 1, 2, 3


# ----------------------------------------------------------------------------------------
# per block
@njit(cache=True, fastmath=FASTMATH)
def _product(W, Ab, rows, inner, out):
    """``out[:rows] = W[:rows, :inner] @ Ab`` (``Ab (inner, ns)``), no views made."""
    cols = Ab.shape[1]
    for r in range(rows):
        for b in range(cols):
            acc = 0.0
            for a in range(inner):
                acc += W[r, a] * Ab[a, b]
            out[r, b] = acc


@njit(cache=True, fastmath=FASTMATH)
def _add_gradient_sensitivity(Mj, G, X, ncol):
    """``Mj[:ncol] += 2 G[:, :ncol]' X[:ns]``: a term of ``dq/dx0``."""
    ns, cols = G.shape[0], X.shape[1]
    for a in range(ns):
        for col in range(ncol):
            g2 = 2.0 * G[a, col]
            if g2 != 0.0:
                for b in range(cols):
                    Mj[col, b] += g2 * X[a, b]


@njit(cache=True, fastmath=FASTMATH)
def _weighted_columns(W, G, rows, ncol, out):
    """``out[:rows, :ncol] = W[:rows, :rows] G[:rows, :ncol]``, in axpy order, the zeros of
    ``W`` (a diagonal weight) skipped."""
    for a in range(rows):
        for col in range(ncol):
            out[a, col] = 0.0
        for b in range(rows):
            w = W[a, b]
            if w != 0.0:
                for col in range(ncol):
                    out[a, col] += w * G[b, col]


@njit(cache=True, fastmath=FASTMATH)
def _segment_workspace(seg, segments, ns, nb):
    """The buffers of :func:`_condense_one`, made once per call of a batched kernel:
    segment starts ``(S + 1,)``, then ``Phi (Lmax + 1, ns, m)``, ``d (Lmax + 1, ns)``,
    ``Q Phi (Lmax, ns, m)``, ``M_L (Lmax + 1, m, m)``, ``My (m, m)`` and four
    ``(m,)``/``(ns,)`` vectors, ``m = ns + nb``, and on blocks of ``BLAS_MIN_STATES`` states or
    more the ``(m, m)`` product of :func:`_segment_powers` and :func:`_condense_backward`."""
    H = seg.shape[0]
    first = np.zeros(segments + 1, dtype=np.int64)
    for k in range(H):
        first[seg[k] + 1] = k + 1
    for s in range(1, segments + 1):
        first[s] = max(first[s], first[s - 1])
    Lmax = 0
    for s in range(segments):
        Lmax = max(Lmax, first[s + 1] - first[s])
    m = ns + nb
    return (first, np.zeros((Lmax + 1, ns, m)), np.zeros((Lmax + 1, ns)), np.zeros((max(Lmax, 1), ns, m)),
            np.zeros((Lmax + 1, m, m)), np.empty((m, m)), np.empty(m), np.empty(m), np.empty(m), np.empty(ns),
            np.empty((ns, ns)), np.empty((ns, ns)), np.empty((m, ns)),
            np.empty((m, m)) if ns >= BLAS_MIN_STATES else np.empty((0, 0)))


@njit(cache=True, fastmath=FASTMATH)
def _segment_powers(A, B, c, Q, Phi, d, QPhi, Mcum, T):
    """A segment's step maps for every length ``i = 0 .. Lmax``: ``Phi_i = [A^i,
    sum_{j<i} A^j B]`` (``(ns, m)``), ``d_i = sum_{j<i} A^j c``, ``Q Phi_i`` and the
    cumulative cost ``M_i = sum_{k<i} Phi_k' Q Phi_k`` (``(m, m)``), ``m = ns + nb`` (``T (m, m)``:
    scratch of the BLAS products, used from ``BLAS_MIN_STATES`` states on)."""
    ns, nb = B.shape
    m = ns + nb
    Lmax = Phi.shape[0] - 1
    Phi[0] = 0.0
    d[0] = 0.0
    Mcum[0] = 0.0
    for a in range(ns):
        Phi[0, a, a] = 1.0
    blas = ns >= BLAS_MIN_STATES  # the two products by BLAS (see BLAS_MIN_STATES)
    # loops in axpy order (the innermost runs along a row: it vectorizes), zeros of Q
    # (a diagonal weight) and of A skipped
    for i in range(Lmax):
        QPhi[i] = 0.0
        for a in range(ns):
            for b in range(ns):
                w = Q[a, b]
                if w != 0.0:
                    for col in range(m):
                        QPhi[i, a, col] += w * Phi[i, b, col]
        if blas:  # M_{i+1} = M_i + Phi_i' (Q Phi_i), symmetric to rounding: made exactly so
            np.dot(Phi[i].T, QPhi[i], T)
            for r in range(m):
                for col in range(r, m):
                    v = Mcum[i, r, col] + 0.5 * (T[r, col] + T[col, r])
                    Mcum[i + 1, r, col] = v
                    Mcum[i + 1, col, r] = v
        else:
            Mcum[i + 1] = Mcum[i]
            for a in range(ns):
                for r in range(m):
                    p = Phi[i, a, r]
                    if p != 0.0:
                        for col in range(r, m):
                            Mcum[i + 1, r, col] += p * QPhi[i, a, col]
            for r in range(m):
                for col in range(r + 1, m):
                    Mcum[i + 1, col, r] = Mcum[i + 1, r, col]
        # Phi_{i+1} = A Phi_i + [0, B],  d_{i+1} = A d_i + c
        if blas:
            np.dot(A, Phi[i], Phi[i + 1])
        else:
            Phi[i + 1] = 0.0
            for a in range(ns):
                for b in range(ns):
                    w = A[a, b]
                    if w != 0.0:
                        for col in range(m):
                            Phi[i + 1, a, col] += w * Phi[i, b, col]
        for a in range(ns):
            for b in range(nb):
                Phi[i + 1, a, ns + b] += B[a, b]
            acc = c[a]
            for b in range(ns):
                acc += A[a, b] * d[i, b]
            d[i + 1, a] = acc


@njit(cache=True, fastmath=FASTMATH)
def _segment_cost(Mcum, QPhi, d, Q, R, x_ref, u_ref, k0, L, My, lin, e):
    """A segment's stage cost as a quadratic in ``y = [x_b; u]`` under the free response
    ``d_i`` of its ``L`` steps from step ``k0``: fills ``My (m, m)`` (``M_L + L R`` in the
    input block) and ``lin (m,)``, and returns its constant (references as in
    :func:`_condense_one`; ``e (ns,)`` is scratch)."""
    ns, nb = Q.shape[0], R.shape[0]
    m = ns + nb
    moving_x, moving_u = x_ref.shape[0] > 1, u_ref.shape[0] > 1
    for r in range(m):
        for col in range(m):
            My[r, col] = Mcum[L, r, col]
        lin[r] = 0.0
    for a in range(nb):
        for b in range(nb):
            My[ns + a, ns + b] += L * R[a, b]
    const = 0.0
    for i in range(L):
        k = k0 + i
        kx = k if moving_x else 0
        for a in range(ns):
            e[a] = d[i, a] - x_ref[kx, a]
        for r in range(m):
            acc = 0.0
            for a in range(ns):
                acc += QPhi[i, a, r] * e[a]
            lin[r] += acc
        for a in range(ns):
            acc = 0.0
            for b in range(ns):
                acc += Q[a, b] * e[b]
            const += e[a] * acc
        ku = k if moving_u else 0
        for a in range(nb):
            acc = 0.0
            for b in range(nb):
                acc += R[a, b] * u_ref[ku, b]
            lin[ns + a] -= acc
            const += u_ref[ku, a] * acc
    return const


@njit(cache=True, fastmath=FASTMATH)
def _condense_one(A, B, c, x0, x_ref, u_ref, Q, R, Q_f, seg, Pj, qj, G, Gn, WG, f, xn, xf, Wf, ws, Mj):
    """Fill ``Pj (n, n)`` and ``qj (n,)`` (zeroed by the caller); return the constant.

    ``x_ref`` is ``(1, ns)`` (a fixed goal) or ``(H + 1, ns)`` (a reference per
    prediction step); ``u_ref`` is ``(1, nb)`` or ``(H, nb)``. ``Q``, ``R`` and
    ``Q_f`` are symmetric. With ``Mj`` of shape ``(n, ns)`` (zeroed by the caller; shape
    ``(0, ns)`` skips it) also fills the gradient's sensitivity to the start state,
    ``q(x0') = q(x0) + Mj (x0' - x0)``, by carrying ``d x_b / d x0`` along.

    The input is constant on each segment, so the recursion runs over segments, not
    steps: inside a segment of ``L`` steps that starts at ``x_b`` with input ``u``,
    ``x_{b+i} = Phi_i [x_b; u] + d_i`` with ``Phi_i = [A^i, sum_{j<i} A^j B]`` and
    ``d_i = sum_{j<i} A^j c``, so the segment's state cost is the quadratic
    ``y' M_L y + 2 y' m + const`` of ``y = [x_b; u]`` with ``M_L = sum_{i<L} Phi_i' Q Phi_i``,
    made once per step for every segment length. The horizon's sensitivities
    ``G_b = dx_b / dz`` are then propagated once per segment by ``A^L``; this does
    ``H / S`` times less work than a step-by-step recursion (the independent
    matrix-power form is :func:`slmpc.solvers.qp.condense`).
    """
    ns, nb = B.shape
    H = seg.shape[0]
    n = Pj.shape[0]
    S = n // nb
    m = ns + nb
    moving_x = x_ref.shape[0] > 1
    first, Phi, d, QPhi, Mcum, My, lin, t, Mt, e, Ab, An, MA, T = ws  # t = [f_b; 0], Mt = My t + lin
    sens = Mj.shape[0] > 0  # Ab = d x_b / d x0, MA = d Mt / d x0
    _segment_powers(A, B, c, Q, Phi, d, QPhi, Mcum, T)
    for a in range(ns):
        xf[a] = x0[a]
    if sens:
        for a in range(ns):
            for b in range(ns):
                Ab[a, b] = 1.0 if a == b else 0.0
    G[:, :] = 0.0
    const = 0.0
    for s in range(S):
        k0, L = first[s], first[s + 1] - first[s]
        off = s * nb
        ncol = off  # columns of G that can be non-zero (segments already entered)
        # the segment's cost in y = [x_b; u]: My, lin, and its constant
        const += _segment_cost(Mcum, QPhi, d, Q, R, x_ref, u_ref, k0, L, My, lin, e)
        # y = T z + t with T = [G_b; E_s], t = [f_b; 0]
        for r in range(m):
            t[r] = xf[r] if r < ns else 0.0
        for r in range(m):
            acc = lin[r]
            for a in range(ns):
                acc += My[r, a] * t[a]
            Mt[r] = acc  # My t + lin
        for a in range(ns):
            const += t[a] * (Mt[a] + lin[a])  # t'My t + 2 t'lin
        if sens:
            _product(My, Ab, m, ns, MA)
            _add_gradient_sensitivity(Mj, G, MA, ncol)
            for a in range(nb):
                for b in range(ns):
                    Mj[off + a, b] += 2.0 * MA[ns + a, b]
        # WG = Mxx G (ns x ncol); P += 2 G' Mxx G (upper), 2 G' Mxu at the segment's columns
        _weighted_columns(My, G, ns, ncol, WG)
        for a in range(ns):
            for col in range(ncol):
                gac = G[a, col]
                if gac != 0.0:
                    g2 = 2.0 * gac
                    for col2 in range(col, ncol):
                        Pj[col, col2] += g2 * WG[a, col2]
                    for b in range(nb):
                        Pj[col, off + b] += g2 * My[a, ns + b]
                    qj[col] += g2 * Mt[a]
        for a in range(nb):
            qj[off + a] += 2.0 * Mt[ns + a]
            for b in range(a, nb):
                Pj[off + a, off + b] += 2.0 * My[ns + a, ns + b]
        # propagate over the segment: G <- A^L G + C_L E_s, f <- A^L f + d_L
        _weighted_columns(Phi[L], G, ns, ncol, Gn)  # Phi_x G, then the segment's own Gamma
        for a in range(ns):
            acc = d[L, a]
            for b in range(ns):
                acc += Phi[L, a, b] * xf[b]
            xn[a] = acc
            for b in range(nb):
                Gn[a, off + b] = Phi[L, a, ns + b]
        for a in range(ns):
            xf[a] = xn[a]
            for col in range(off + nb):
                G[a, col] = Gn[a, col]
        if sens:  # Ab <- A^L Ab
            _product(Phi[L], Ab, ns, ns, An)
            for a in range(ns):
                for b in range(ns):
                    Ab[a, b] = An[a, b]
    # terminal cost on x_H = G z + f
    kx = H if moving_x else 0
    for a in range(ns):
        f[a] = xf[a] - x_ref[kx, a]
    for a in range(ns):
        acc = 0.0
        for b in range(ns):
            acc += Q_f[a, b] * f[b]
        Wf[a] = acc
        const += f[a] * acc
    _weighted_columns(Q_f, G, ns, n, WG)
    for a in range(ns):
        wfa = 2.0 * Wf[a]
        for col in range(n):
            gac = G[a, col]
            if gac != 0.0:
                qj[col] += gac * wfa
                g2 = 2.0 * gac
                for col2 in range(col, n):
                    Pj[col, col2] += g2 * WG[a, col2]
    if sens:  # M += 2 G' Q_f Ab
        _product(Q_f, Ab, ns, ns, An)
        _add_gradient_sensitivity(Mj, G, An, n)
    for col in range(n):
        for col2 in range(col + 1, n):
            Pj[col2, col] = Pj[col, col2]
    return const


@njit(cache=True, fastmath=FASTMATH)
def _backward_workspace(segments, ns, nb):
    """The buffers of :func:`_condense_backward`, made once per call of a batched kernel
    and shared by its blocks (a block's call would otherwise allocate sixteen arrays)."""
    S, m = segments, ns + nb
    return (np.empty((S, m, m)), np.empty((S, m)), np.empty(m), np.empty((S + 1, ns)), np.empty(ns), np.empty(ns),
            np.empty((ns, ns)), np.empty((ns, m)), np.empty((nb, m)), np.empty((S, nb, ns)),
            np.empty((max(S - 1, 1), ns, nb)), np.empty((nb, ns)), np.empty((nb, ns)), np.empty((nb, nb)),
            np.empty((ns, ns)), np.empty((ns, ns)))


@njit(cache=True, fastmath=FASTMATH)
def _condense_backward(A, B, c, x0, x_ref, u_ref, Q, R, Q_f, seg, Pj, qj, ws, bw, Mj):
    """:func:`_condense_one` by a backward recursion: the same ``Pj``, ``qj``, ``Mj`` and
    constant (its arguments, less the forward sensitivities' buffers, and its own
    buffers ``bw`` from :func:`_backward_workspace`), in fewer operations for blocks of
    many states.

    On the segments (``y_s = [x_s; u_s]``, ``x_{s+1} = Phi_x x_s + Gamma u_s + d``, the
    stage cost ``y' M_s y + 2 y' l_s`` as in :func:`_condense_one`), the cost-to-go
    ``V_S = Q_f``, ``V_s = M_xx + Phi_x' V_{s+1} Phi_x`` gives the Hessian without the
    sensitivities of every state to every input: the diagonal blocks
    ``2 (M_uu + Gamma' V_{s+1} Gamma)``, and below them ``2 K_i Phi_x^(i-j-1) Gamma_j``
    with ``K_i = M_ux + Gamma_i' V_{i+1} Phi_x``. The gradient comes from the adjoint of
    the free response (``rho_S = Q_f (f_S - x_ref)``, ``rho_s = (M t + l)_x + Phi_x'
    rho_{s+1}``: ``q_s = 2 ((M t + l)_u + Gamma' rho_{s+1})``), its start-state
    sensitivity is ``2 K_s Psi_s`` with ``Psi_s = d f_s / d x0``. Per step this costs
    ``S (2 ns^3 + ...) + S^2 / 2 (ns^2 nb + ns nb^2)`` against the forward form's
    ``S^3 ns nb^2 / 3``: on the 7-joint chain's one block (ns 14, nb 7, S 10) about half.
    """
    ns, nb = B.shape
    H = seg.shape[0]
    n = Pj.shape[0]
    S = n // nb
    m = ns + nb
    moving_x = x_ref.shape[0] > 1
    first, Phi, d, QPhi, Mcum = ws[0], ws[1], ws[2], ws[3], ws[4]
    e, T = ws[9], ws[13]
    sens = Mj.shape[0] > 0
    _segment_powers(A, B, c, Q, Phi, d, QPhi, Mcum, T)
    # forward: the free response f_s, each segment's cost M_s (My) and M_s t_s + l_s (Mt)
    My, Mt, lin, f, rho, rho_n, V, VPhi, KG, K, Wk, Y, Yn, Hij, Psi, Psn = bw
    for a in range(ns):
        f[0, a] = x0[a]
    const = 0.0
    # under a fixed goal a segment's cost depends on its length only: made once per length
    fixed = not moving_x and u_ref.shape[0] == 1
    last_L, seg_const = -1, 0.0
    for s in range(S):
        k0, L = first[s], first[s + 1] - first[s]
        if fixed and L == last_L:
            My[s] = My[s - 1]  # lin holds the last segment's still
        else:
            seg_const = _segment_cost(Mcum, QPhi, d, Q, R, x_ref, u_ref, k0, L, My[s], lin, e)
            last_L = L
        const += seg_const
        for r in range(m):
            acc = lin[r]
            for a in range(ns):
                acc += My[s, r, a] * f[s, a]
            Mt[s, r] = acc
        for a in range(ns):
            const += f[s, a] * (Mt[s, a] + lin[a])  # t'M t + 2 t'l with t = [f_s; 0]
        PhiL = Phi[L]
        for a in range(ns):
            acc = d[L, a]
            for b in range(ns):
                acc += PhiL[a, b] * f[s, b]
            f[s + 1, a] = acc
    kx = H if moving_x else 0
    for a in range(ns):
        e[a] = f[S, a] - x_ref[kx, a]
    for a in range(ns):
        acc = 0.0
        for b in range(ns):
            acc += Q_f[a, b] * e[b]
        rho[a] = acc
        const += e[a] * acc
    # backward: V, K_s, the diagonal blocks and the gradient (loops in axpy order, or two
    # BLAS products per segment on large blocks: T = Phi' V Phi holds both Phi_x' V Phi_x
    # and Gamma' V Phi)
    blas = ns >= BLAS_MIN_STATES
    V[:, :] = Q_f  # VPhi = V [Phi_x, Gamma]; KG = Gamma' VPhi + M_u.: [K_s, the diagonal block]
    for s in range(S - 1, -1, -1):
        L = first[s + 1] - first[s]
        PhiL = Phi[L]
        off = s * nb
        if blas:
            np.dot(V, PhiL, VPhi)
            np.dot(PhiL.T, VPhi, T)
            for a in range(nb):
                for b in range(m):
                    KG[a, b] = My[s, ns + a, b] + T[ns + a, b]
        else:
            VPhi[:, :] = 0.0
            for a in range(ns):
                for k in range(ns):
                    v = V[a, k]
                    if v != 0.0:
                        for b in range(m):
                            VPhi[a, b] += v * PhiL[k, b]
            for a in range(nb):
                for b in range(m):
                    KG[a, b] = My[s, ns + a, b]
                for k in range(ns):
                    g = PhiL[k, ns + a]
                    if g != 0.0:
                        for b in range(m):
                            KG[a, b] += g * VPhi[k, b]
        for a in range(nb):
            for b in range(ns):
                K[s, a, b] = KG[a, b]
            for b in range(nb):
                Pj[off + a, off + b] = KG[a, ns + b] + KG[b, ns + a] if b < a else 2.0 * KG[a, ns + b]
            acc = Mt[s, ns + a]
            for k in range(ns):
                acc += PhiL[k, ns + a] * rho[k]
            qj[off + a] = 2.0 * acc
        for a in range(nb):  # symmetric to rounding: make it exactly so
            for b in range(a):
                Pj[off + b, off + a] = Pj[off + a, off + b]
        for a in range(ns):  # rho <- (M t + l)_x + Phi_x' rho
            acc = Mt[s, a]
            for k in range(ns):
                acc += PhiL[k, a] * rho[k]
            rho_n[a] = acc
        for a in range(ns):
            rho[a] = rho_n[a]
        if blas:  # V <- M_xx + Phi_x' V Phi_x, symmetric to rounding: made exactly so
            for a in range(ns):
                for b in range(a + 1):
                    v = My[s, a, b] + 0.5 * (T[a, b] + T[b, a])
                    V[a, b] = v
                    V[b, a] = v
            continue
        for a in range(ns):  # V <- M_xx + Phi_x' V Phi_x
            for b in range(ns):
                V[a, b] = My[s, a, b]
        for k in range(ns):
            for a in range(ns):
                p = PhiL[k, a]
                if p != 0.0:
                    for b in range(ns):
                        V[a, b] += p * VPhi[k, b]
        for a in range(ns):  # symmetric to rounding: make it exactly so
            for b in range(a):
                v = 0.5 * (V[a, b] + V[b, a])
                V[a, b] = v
                V[b, a] = v
    uniform = True
    for j in range(S):
        uniform = uniform and first[j + 1] - first[j] == first[1] - first[0]
    if uniform and blas and S > 1:  # as below, each block row's K_i W_k in one BLAS product
        PhiL = Phi[first[1] - first[0]]
        PhiX = np.empty((ns, ns))
        WT = np.empty((S - 1, nb, ns))  # W_k'
        for a in range(ns):
            for b in range(ns):
                PhiX[a, b] = PhiL[a, b]
            for b in range(nb):
                WT[0, b, a] = PhiL[a, ns + b]
        for k in range(1, S - 1):
            np.dot(WT[k - 1], PhiX.T, WT[k])
        Ws = WT.reshape((S - 1) * nb, ns)
        prod = np.empty(((S - 1) * nb, nb))  # row k nb + b: (W_k' K_i')[b], for the block row i
        for i in range(1, S):
            np.dot(Ws[:i * nb], K[i].T, prod[:i * nb])
            for j in range(i):
                row = (i - 1 - j) * nb
                for a in range(nb):
                    for b in range(nb):
                        v = 2.0 * prod[row + b, a]
                        Pj[i * nb + a, j * nb + b] = v
                        Pj[j * nb + b, i * nb + a] = v
        S_rows = 0
    elif uniform:  # one segment length: the block (i, j) = 2 K_i W_(i-j-1), W_k = Phi_x^k Gamma
        PhiL = Phi[first[1] - first[0]]
        for a in range(ns):
            for b in range(nb):
                Wk[0, a, b] = PhiL[a, ns + b]
        for k in range(1, S - 1):
            Wk[k] = 0.0
            for a in range(ns):
                for c2 in range(ns):
                    p = PhiL[a, c2]
                    if p != 0.0:
                        for b in range(nb):
                            Wk[k, a, b] += p * Wk[k - 1, c2, b]
        for i in range(1, S):
            for j in range(i):
                W = Wk[i - 1 - j]
                for a in range(nb):
                    for b in range(nb):
                        acc = 0.0
                        for k in range(ns):
                            acc += K[i, a, k] * W[k, b]
                        Pj[i * nb + a, j * nb + b] = 2.0 * acc
                        Pj[j * nb + b, i * nb + a] = 2.0 * acc
        S_rows = 0
    else:
        S_rows = S
    # below the diagonal, row by row: Y = K_i Phi_x^(i-j-1) carried back over the
    # segments, the block (i, j) = 2 Y Gamma_j
    for i in range(1, S_rows):
        for a in range(nb):
            for b in range(ns):
                Y[a, b] = K[i, a, b]
        for j in range(i - 1, -1, -1):
            PhiL = Phi[first[j + 1] - first[j]]
            Hij[:, :] = 0.0
            for a in range(nb):
                for k in range(ns):
                    y = Y[a, k]
                    if y != 0.0:
                        for b in range(nb):
                            Hij[a, b] += y * PhiL[k, ns + b]
            for a in range(nb):
                for b in range(nb):
                    Pj[i * nb + a, j * nb + b] = 2.0 * Hij[a, b]
                    Pj[j * nb + b, i * nb + a] = 2.0 * Hij[a, b]
            if j > 0:
                Yn[:, :] = 0.0
                for a in range(nb):
                    for k in range(ns):
                        y = Y[a, k]
                        if y != 0.0:
                            for b in range(ns):
                                Yn[a, b] += y * PhiL[k, b]
                Y[:, :] = Yn
    if sens:  # dq_s/dx0 = 2 K_s Psi_s, Psi_0 = I, Psi_{s+1} = Phi_x Psi_s
        Psi[:, :] = 0.0
        for a in range(ns):
            Psi[a, a] = 1.0
        for s in range(S):
            for a in range(nb):
                for b in range(ns):
                    acc = 0.0
                    for k in range(ns):
                        acc += K[s, a, k] * Psi[k, b]
                    Mj[s * nb + a, b] = 2.0 * acc
            L = first[s + 1] - first[s]
            for a in range(ns):
                for b in range(ns):
                    acc = 0.0
                    for k in range(ns):
                        acc += Phi[L, a, k] * Psi[k, b]
                    Psn[a, b] = acc
            for a in range(ns):
                for b in range(ns):
                    Psi[a, b] = Psn[a, b]
    return const


@njit(cache=True, fastmath=FASTMATH)
def _factor_lapack(M, idx, m):
    """:func:`_factor` from ``LAPACK_MIN`` unknowns on: ``potrf`` on the gathered lower
    triangle (a function of its own: the exception handling stays out of the loop's path)."""
    if m == M.shape[0]:  # every unknown, in order (idx ascends): M itself, which Numba copies
        W = M
    else:
        W = np.empty((m, m))
        for a in range(m):  # potrf reads this triangle only (Numba's wrapper: 'U' in F order)
            ia = idx[a]
            for b in range(a + 1):
                W[a, b] = M[ia, idx[b]]
    try:
        F = np.linalg.cholesky(W)
    except Exception:  # noqa: BLE001 - Numba raises LinAlgError: not positive definite
        return False, W
    for a in range(m):
        if not F[a, a] > 0.0:  # a NaN in M leaves NaN on the diagonal, which potrf accepts
            return False, F
    return True, F


@njit(cache=True, fastmath=FASTMATH)
def _factor(M, idx, m, L):
    """``(ok, F)``: the lower Cholesky factor ``F[:m, :m]`` of ``M[idx[:m], idx[:m]]``
    (row-major; its strict upper part not read); ``ok`` False if it is not positive
    definite to working precision (or not finite).

    From ``LAPACK_MIN`` unknowns on, LAPACK's ``potrf`` (NumPy's ``cholesky`` in Numba,
    :func:`_factor_lapack`), ``F`` a new array: blocked and vectorized, it takes about
    half the time of the loop below on the 70 unknowns of the 7-joint chain's one block,
    the copies included (measured). Below, the loop into ``L`` (``F`` is ``L``), which
    allocates nothing: the small blocks of Coupled Torque."""
    if m >= LAPACK_MIN:
        return _factor_lapack(M, idx, m)
    for a in range(m):
        ia = idx[a]
        for b in range(a + 1):
            acc = M[ia, idx[b]]
            for col in range(b):
                acc -= L[a, col] * L[b, col]
            if a == b:
                if not acc > 0.0:
                    return False, L
                L[a, a] = np.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    return True, L


@njit(cache=True, fastmath=FASTMATH)
def _cholesky_solve(M, rhs, idx, m, L, y):
    """Solve ``M[idx, idx] y = rhs[idx]`` into ``y[:m]``; False if not positive definite
    (``L (n, n)``: the factor's buffer for small systems, :func:`_factor`)."""
    ok, F = _factor(M, idx, m, L)
    if not ok:
        return False
    for a in range(m):
        y[a] = rhs[idx[a]]
    _substitute(F, m, y)
    return True


@njit(cache=True, fastmath=FASTMATH)
def _substitute(L, m, y):
    """``y[:m] <- (L L')^-1 y[:m]`` in place: the two triangular solves with the lower
    Cholesky factor ``L``."""
    for a in range(m):
        acc = y[a]
        for col in range(a):
            acc -= L[a, col] * y[col]
        y[a] = acc / L[a, a]
    for a in range(m - 1, -1, -1):
        acc = y[a]
        for col in range(a + 1, m):
            acc -= L[col, a] * y[col]
        y[a] = acc / L[a, a]


@njit(cache=True, fastmath=FASTMATH)
def _box_workspace(J, n):
    """The per-call buffers of the batched box QPs: ``iterations, status, residual``
    (``(J,)``) and one block's scratch ``g, d, zt, y`` (``(n,)``), ``L (n, n)`` and
    ``free (n,)``."""
    return (np.zeros(J, dtype=np.int64), np.zeros(J, dtype=np.int64), np.zeros(J), np.empty(n), np.empty(n),
            np.empty(n), np.empty(n), np.empty((n, n)), np.empty(n, dtype=np.int64))


@njit(cache=True, fastmath=FASTMATH)
def _gradient_and_residual(P, q, lo, hi, z, g):
    """``g = P z + q``; return ``(max|r|, max|Pz|)`` with ``r`` the projected gradient."""
    n = q.shape[0]
    res = 0.0
    pzmax = 0.0
    for i in range(n):
        acc = 0.0
        for col in range(n):
            acc += P[i, col] * z[col]
        g[i] = acc + q[i]
        pzmax = max(pzmax, abs(acc))
        # the dual residual: a bound absorbs a gradient pointing outward
        gi = g[i]
        if z[i] <= lo[i]:
            gi = min(gi, 0.0)
        if z[i] >= hi[i]:
            gi = max(gi, 0.0)
        res = max(res, abs(gi))
    return res, pzmax


@njit(cache=True, fastmath=FASTMATH)
def _box_qp_one(P, q, lo, hi, z, eps_abs, eps_rel, max_iter, g, d, zt, L, y, free):
    """Box QP from ``z`` (projected, then updated in place).

    Projected Newton first (a Newton step on the variables not held at a bound by an
    outward gradient, Armijo backtracking along the projection arc): it changes many
    bounds per iteration and usually finishes in a few. If its line search stalls
    (ill-conditioned ``P``, wrong active-set guesses) or it runs ``NEWTON_ITERS``
    iterations, a primal active-set method takes over from the current point; that
    one changes one bound per step but terminates finitely.

    Returns ``(iterations, status, residual)``.
    """
    n = q.shape[0]
    for i in range(n):
        z[i] = min(max(z[i], lo[i]), hi[i])
    qmax = 0.0
    for i in range(n):
        qmax = max(qmax, abs(q[i]))
    it = 0
    while True:
        res, pzmax = _gradient_and_residual(P, q, lo, hi, z, g)
        if res <= eps_abs + eps_rel * max(pzmax, qmax):
            return it, SOLVED, res
        if it >= max_iter:
            return it, MAX_ITER, res
        if it >= NEWTON_ITERS:
            break
        it += 1
        m = 0
        for i in range(n):
            if not ((z[i] <= lo[i] and g[i] > 0.0) or (z[i] >= hi[i] and g[i] < 0.0)):
                free[m] = i
                m += 1
        for i in range(n):
            zt[i] = -g[i]
            d[i] = 0.0
        if not _cholesky_solve(P, zt, free, m, L, y):
            return it, FAILED, res
        for a in range(m):
            d[free[a]] = y[a]
        alpha = 1.0
        accepted = False
        for _ in range(MAX_HALVINGS):
            gdelta = 0.0
            for i in range(n):
                zt[i] = min(max(z[i] + alpha * d[i], lo[i]), hi[i])
                gdelta += g[i] * (zt[i] - z[i])
            quad = 0.0
            for i in range(n):
                di = zt[i] - z[i]
                if di != 0.0:
                    acc = 0.0
                    for col in range(n):
                        acc += P[i, col] * (zt[col] - z[col])
                    quad += di * acc
            if gdelta < 0.0 and gdelta + 0.5 * quad <= ARMIJO * gdelta:
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        for i in range(n):
            z[i] = zt[i]
    return _active_set_one(P, q, lo, hi, z, eps_abs, eps_rel, max_iter, it, qmax, g, d, L, y, free)


@njit(cache=True, fastmath=FASTMATH)
def _active_set_one(P, q, lo, hi, z, eps_abs, eps_rel, max_iter, it, qmax, g, d, L, y, free):
    """Primal active-set method for the box QP from the feasible ``z`` (in place).

    The working set holds variables fixed at a bound. Each iteration minimizes over
    the others (one Cholesky solve) and steps towards that minimizer up to the first
    bound it meets, which joins the working set; at a minimizer, the working
    variables whose multiplier has the wrong sign leave it.
    """
    n = q.shape[0]
    state = np.zeros(n, dtype=np.int64)  # 0 free, -1 at lo, +1 at hi
    _gradient_and_residual(P, q, lo, hi, z, g)
    for i in range(n):
        if lo[i] == hi[i] or (z[i] <= lo[i] and g[i] > 0.0):
            state[i] = -1
        elif z[i] >= hi[i] and g[i] < 0.0:
            state[i] = 1
    at_minimizer = False
    while True:
        res, pzmax = _gradient_and_residual(P, q, lo, hi, z, g)
        tol = eps_abs + eps_rel * max(pzmax, qmax)
        if res <= tol:
            return it, SOLVED, res
        if it >= max_iter:
            return it, MAX_ITER, res
        if at_minimizer:
            dropped = 0
            for i in range(n):
                if state[i] != 0 and lo[i] < hi[i] and state[i] * g[i] > tol:
                    state[i] = 0
                    dropped += 1
            if dropped == 0:  # a minimizer whose multipliers are right: optimal to rounding
                return it, SOLVED, res
        it += 1
        m = 0
        for i in range(n):
            if state[i] == 0:
                free[m] = i
                m += 1
        for i in range(n):
            d[i] = -g[i]
        if not _cholesky_solve(P, d, free, m, L, y):
            return it, FAILED, res
        alpha = 1.0
        block = -1
        side = 0
        for a in range(m):
            i = free[a]
            if y[a] < 0.0 and lo[i] > -np.inf:
                t = (lo[i] - z[i]) / y[a]
                if t < alpha:
                    alpha, block, side = t, i, -1
            elif y[a] > 0.0 and hi[i] < np.inf:
                t = (hi[i] - z[i]) / y[a]
                if t < alpha:
                    alpha, block, side = t, i, 1
        alpha = max(alpha, 0.0)
        for a in range(m):
            i = free[a]
            z[i] = min(max(z[i] + alpha * y[a], lo[i]), hi[i])
        if block >= 0:
            z[block] = lo[block] if side < 0 else hi[block]
            state[block] = side
        at_minimizer = block < 0


@njit(cache=True, fastmath=FASTMATH)
def _rollout_one(A, B, c, x0, x_ref, u_ref, Q, R, Q_f, seg, U, X, e, v, Bu, ucost):
    """Fill ``X (H + 1, ns)`` under ``U (S, nb)``; return the cost (references as in
    :func:`_condense_one`; ``Bu (S, ns)`` and ``ucost (S,)`` are scratch).

    The input holds over a segment, so ``B u_s + c`` is made once per segment, and under
    a fixed input reference so is its cost; a diagonal ``Q`` (the usual weight) costs
    ``ns`` per step instead of ``ns^2``: a third of the time of the plain loop on the
    7-joint chain's one block (measured)."""
    ns, nb = B.shape
    H = seg.shape[0]
    S = U.shape[0]
    diagonal = True
    for a in range(ns):
        for b in range(ns):
            if a != b and Q[a, b] != 0.0:
                diagonal = False
    moving_x, moving_u = x_ref.shape[0] > 1, u_ref.shape[0] > 1
    for s in range(S):
        for a in range(ns):
            acc = c[a]
            for b in range(nb):
                acc += B[a, b] * U[s, b]
            Bu[s, a] = acc
        ucost[s] = np.nan  # not made yet
    for a in range(ns):
        X[0, a] = x0[a]
    cost = 0.0
    for k in range(H):
        kx = k if moving_x else 0
        if diagonal:
            for a in range(ns):
                ea = X[k, a] - x_ref[kx, a]
                cost += Q[a, a] * ea * ea
        else:
            for a in range(ns):
                e[a] = X[k, a] - x_ref[kx, a]
            for a in range(ns):
                acc = 0.0
                for b in range(ns):
                    acc += Q[a, b] * e[b]
                cost += e[a] * acc
        s = seg[k]
        uc = ucost[s]
        if moving_u or uc != uc:
            ku = k if moving_u else 0
            for a in range(nb):
                v[a] = U[s, a] - u_ref[ku, a]
            uc = 0.0
            for a in range(nb):
                acc = 0.0
                for b in range(nb):
                    acc += R[a, b] * v[b]
                uc += v[a] * acc
            ucost[s] = uc
        cost += uc
        for a in range(ns):
            acc = Bu[s, a]
            for b in range(ns):
                acc += A[a, b] * X[k, b]
            X[k + 1, a] = acc
    kx = H if moving_x else 0
    for a in range(ns):
        e[a] = X[H, a] - x_ref[kx, a]
    for a in range(ns):
        acc = 0.0
        for b in range(ns):
            acc += Q_f[a, b] * e[b]
        cost += e[a] * acc
    return cost


# ----------------------------------------------------------------------------------------
# batched over blocks
@njit(cache=True, fastmath=FASTMATH)
def _condense_all(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments, sensitivity, forward=False):
    J, ns, nb = Bd.shape
    n = segments * nb
    P = np.zeros((J, n, n))
    q = np.zeros((J, n))
    const = np.zeros(J)
    M = np.zeros((J, n if sensitivity else 0, ns))
    G, Gn, WG = np.empty((ns, n)), np.empty((ns, n)), np.empty((ns, n))
    f, xn, xf, Wf = np.empty(ns), np.empty(ns), np.empty(ns), np.empty(ns)
    ws = _segment_workspace(seg, segments, ns, nb)
    bw = _backward_workspace(segments, ns, nb)
    for j in range(J):
        if forward:
            const[j] = _condense_one(Ad[j], Bd[j], cd[j], x0[j], x_ref[j], u_ref[j], Q[j], R[j], Q_f[j], seg,
                                     P[j], q[j], G, Gn, WG, f, xn, xf, Wf, ws, M[j])
        else:
            const[j] = _condense_backward(Ad[j], Bd[j], cd[j], x0[j], x_ref[j], u_ref[j], Q[j], R[j], Q_f[j], seg,
                                          P[j], q[j], ws, bw, M[j])
    return P, q, const, M


@njit(cache=True, fastmath=FASTMATH)
def condense_blocks(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments):
    """Condensed QP of every block.

    Parameters
    ----------
    Ad : (J, ns, ns) array; Bd : (J, ns, nb) array; cd, x0 : (J, ns) arrays
    x_ref : (J, 1, ns) or (J, H + 1, ns) array
        The goal, or the reference at each prediction step.
    u_ref : (J, 1, nb) or (J, H, nb) array
    Q, Q_f : (J, ns, ns) arrays; R : (J, nb, nb) array
    seg : (H,) int array
        Segment of each prediction step (non-decreasing).
    segments : int

    Returns
    -------
    P : (J, n, n) array; q : (J, n) array; const : (J,) array
        ``cost(z) = 1/2 z'P z + q'z + const`` with ``n = segments * nb``.
    """
    P, q, const, _ = _condense_all(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments, False)
    return P, q, const


@njit(cache=True, fastmath=FASTMATH)
def condense_blocks_sensitivity(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments):
    """:func:`condense_blocks` and ``M (J, n, ns)``, the gradient's sensitivity to the
    start state: ``q(x0') = q(x0) + M (x0' - x0)`` (the real-time-iteration split
    condenses before the measurement and only moves ``q`` with it)."""
    return _condense_all(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments, True)


@njit(cache=True, fastmath=FASTMATH)
def condense_blocks_forward(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments):
    """:func:`condense_blocks_sensitivity` by the forward recursion (:func:`_condense_one`):
    the second implementation the tests compare the backward one with."""
    return _condense_all(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, segments, True, True)


@njit(cache=True, fastmath=FASTMATH)
def box_qp_blocks(P, q, lo, hi, z0, eps_abs, eps_rel, max_iter):
    """Projected Newton on every block's box QP.

    Parameters
    ----------
    P : (J, n, n) array
        Symmetric positive definite Hessians.
    q, lo, hi, z0 : (J, n) arrays
        Gradients, bounds (``+-inf`` allowed) and start points.
    eps_abs, eps_rel : float
        Stop when the projected gradient ``r`` (``g_i`` on free variables, its
        inward part at a bound) satisfies ``max|r| <= eps_abs + eps_rel max(|Pz|, |q|)``.
    max_iter : int

    Returns
    -------
    z : (J, n) array
    iterations : (J,) int array
    status : (J,) int array
        0 solved, 1 iteration limit, 2 a reduced Hessian not positive definite.
    residual : (J,) array
        The final ``max|r|``.
    """
    J, n = q.shape
    z = z0.copy()
    iterations, status, residual, g, d, zt, y, L, free = _box_workspace(J, n)
    for j in range(J):
        iterations[j], status[j], residual[j] = _box_qp_one(P[j], q[j], lo[j], hi[j], z[j], eps_abs, eps_rel,
                                                            max_iter, g, d, zt, L, y, free)
    return z, iterations, status, residual


@njit(cache=True, fastmath=FASTMATH)
def rollout_blocks(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, U):
    """States and cost of one candidate per block.

    Parameters
    ----------
    U : (J, S, nb) array
        (other arguments as :func:`condense_blocks`)

    Returns
    -------
    cost : (J,) array
    X : (H + 1, J, ns) array
    """
    J, ns, nb = Bd.shape
    H = seg.shape[0]
    X = np.empty((J, H + 1, ns))
    cost = np.zeros(J)
    e, v = np.empty(ns), np.empty(nb)
    Bu, ucost = np.empty((U.shape[1], ns)), np.empty(U.shape[1])
    for j in range(J):
        cost[j] = _rollout_one(Ad[j], Bd[j], cd[j], x0[j], x_ref[j], u_ref[j], Q[j], R[j], Q_f[j], seg, U[j],
                               X[j], e, v, Bu, ucost)
    return cost, X.transpose(1, 0, 2).copy()


# ----------------------------------------------------------------------------------------
# a step linearized along a trajectory (one block, a model per prediction step)
@njit(cache=True, fastmath=FASTMATH)
def condense_ltv(As, Bs, cs, x0, x_ref, u_ref, Q, R, Q_f, seg, segments):
    """:meth:`slmpc.problem.ltv.LTVProblem.condense` compiled: ``(P (n, n), q (n,),
    const)`` of ``1/2 z'P z + q'z + const``, ``n = S nu``, by the same forward recursion
    (``G_{k+1} = A_k G_k + B_k E_seg(k)``, ``f_{k+1} = A_k f_k + c_k``), each product
    over the columns of the segments begun so far only (the others of ``G`` are zero).

    Parameters
    ----------
    As : (H, nx, nx); Bs : (H, nx, nu); cs : (H, nx) arrays
    x0 : (nx,) array
    x_ref : (K, nx) array, ``K`` 1 or ``H + 1``; u_ref : (K, nu) array, ``K`` 1 or ``H``
    Q, Q_f : (nx, nx) arrays; R : (nu, nu) array
    seg : (H,) int array, non-decreasing; segments : int
    """
    H, nx, nu = Bs.shape
    n = segments * nu
    G, Gn, WG = np.zeros((nx, n)), np.zeros((nx, n)), np.empty((nx, n))
    f, fn, e = x0.copy(), np.empty(nx), np.empty(nx)
    P, q = np.zeros((n, n)), np.zeros(n)
    const = 0.0
    active = 0  # G's columns that may be nonzero: the inputs of the segments begun
    for k in range(H + 1):
        W = Q_f if k == H else Q
        kx = min(k, x_ref.shape[0] - 1)
        for a in range(nx):
            e[a] = f[a] - x_ref[kx, a]
        for a in range(nx):
            acc = 0.0
            for b in range(nx):
                acc += W[a, b] * e[b]
            const += e[a] * acc
        if active:  # the state's cost in the inputs: 2 G'WG (upper triangle), 2 (WG)'e
            _weighted_columns(W, G, nx, active, WG)
            for i in range(active):
                for j in range(i, active):
                    acc = 0.0
                    for a in range(nx):
                        acc += G[a, i] * WG[a, j]
                    P[i, j] += 2.0 * acc
                acc = 0.0
                for a in range(nx):
                    acc += WG[a, i] * e[a]
                q[i] += 2.0 * acc
        if k == H:
            break
        s = seg[k]
        ku = min(k, u_ref.shape[0] - 1)
        off = s * nu
        for a in range(nu):
            acc = 0.0
            for b in range(nu):
                P[off + a, off + b] += 2.0 * R[a, b] if a <= b else 0.0
                acc += R[a, b] * u_ref[ku, b]
            q[off + a] -= 2.0 * acc
            const += u_ref[ku, a] * acc
        begun = max(active, off + nu)
        _weighted_columns(As[k], G, nx, active, Gn)  # A_k G over the columns begun, then B_k's
        for a in range(nx):
            for col in range(active, begun):
                Gn[a, col] = 0.0
            for i in range(nu):
                Gn[a, off + i] += Bs[k, a, i]
            acc = cs[k, a]
            for b in range(nx):
                acc += As[k, a, b] * f[b]
            fn[a] = acc
        G, Gn = Gn, G
        f, fn = fn, f
        active = begun
    for i in range(n):
        for j in range(i):
            P[i, j] = P[j, i]
    return P, q, const


@njit(cache=True, fastmath=FASTMATH)
def rollout_ltv(As, Bs, cs, x0, x_ref, u_ref, Q, R, Q_f, seg, U):
    """:meth:`slmpc.problem.ltv.LTVProblem.rollout` of one candidate ``U (S, nu)``
    compiled: ``(cost, X (H + 1, nx))`` (arguments as :func:`condense_ltv`). The loop is
    :func:`_rollout_one`'s with a model per step; the two are kept apart on purpose: a
    shared helper for the weighted errors, not inlined, slowed the Coupled-Torque batched
    solve from 45 to 73 us (measured)."""
    H, nx, nu = Bs.shape
    X = np.empty((H + 1, nx))
    for a in range(nx):
        X[0, a] = x0[a]
    e, v = np.empty(nx), np.empty(nu)
    cost = 0.0
    for k in range(H + 1):
        W = Q_f if k == H else Q
        kx = min(k, x_ref.shape[0] - 1)
        for a in range(nx):
            e[a] = X[k, a] - x_ref[kx, a]
        for a in range(nx):
            for b in range(nx):
                cost += e[a] * W[a, b] * e[b]
        if k == H:
            break
        s = seg[k]
        ku = min(k, u_ref.shape[0] - 1)
        for a in range(nu):
            v[a] = U[s, a] - u_ref[ku, a]
        for a in range(nu):
            for b in range(nu):
                cost += v[a] * R[a, b] * v[b]
        for a in range(nx):
            acc = cs[k, a]
            for b in range(nx):
                acc += As[k, a, b] * X[k, b]
            for b in range(nu):
                acc += Bs[k, a, b] * U[s, b]
            X[k + 1, a] = acc
    return cost, X


@njit(cache=True, fastmath=FASTMATH)
def solve_blocks(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, lo_b, hi_b, states, inputs, seg, segments, nx, nu,
                 z0, eps_abs, eps_rel, max_iter):
    """Condense, solve and roll out every block; scatter to full vectors.

    One compiled function (about 100 lines) on purpose: it is the whole per-step hot
    path of the batched QP, so its workspace is allocated once per call here and the
    per-block stages share it without passing a dozen buffers between functions.

    Parameters
    ----------
    lo_b, hi_b : (J, nb) arrays
        Input bounds per block (repeated over segments).
    states, inputs : (J, ns), (J, nb) int arrays
        The block index maps (-1 = padding).
    z0 : (J, n) array
        Start points (projected onto the bounds).
    (other arguments as :func:`condense_blocks` and :func:`box_qp_blocks`)

    Returns
    -------
    Ub : (J, S, nb) array
    u : (S, nu) array
    x_pred : (H + 1, nx) array
    costs : (J,) array
    iterations, status : (J,) int arrays
        Status codes: 0 solved, 1 iteration limit, 2 failed, 3 non-finite data.
    residual : (J,) array
    unbounded : bool
        Every (non-padding) bound infinite: each block solved by one Cholesky solve.
    worst, most_iterations : int
        ``status.max()`` and ``iterations.max()``.
    largest_residual : float
        ``residual.max()`` (NaN if one is): the caller needs these three, and a NumPy
        reduction each costs more than the whole loop here.
    hessians : (J, n, n) array
        Every block's condensed Hessian (iterated Coupled Torque's joint Hessians).
    """
    J, ns, nb = Bd.shape
    H = seg.shape[0]
    n = segments * nb
    unbounded = True
    for j in range(J):
        for a in range(nb):
            if inputs[j, a] >= 0 and (np.isfinite(lo_b[j, a]) or np.isfinite(hi_b[j, a])):
                unbounded = False
    qj = np.empty(n)
    lo, hi = np.empty(n), np.empty(n)
    ws = _segment_workspace(seg, segments, ns, nb)
    bw = _backward_workspace(segments, ns, nb)
    no_sensitivity = np.zeros((0, ns))
    g, d, zt, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    L = np.empty((n, n))
    free = np.empty(n, dtype=np.int64)
    e, v = np.empty(ns), np.empty(nb)
    Bu, ucost = np.empty((segments, ns)), np.empty(segments)
    Xb = np.empty((H + 1, ns))
    Z = np.empty((J, n))
    hessians = np.empty((J, n, n))
    costs = np.zeros(J)
    iterations = np.zeros(J, dtype=np.int64)
    status = np.zeros(J, dtype=np.int64)
    residual = np.zeros(J)
    u = np.zeros((segments, nu))
    x_pred = np.zeros((H + 1, nx))
    for j in range(J):
        Pj = hessians[j]  # condensed in place: the joint Hessians handed back are these
        Pj[:, :] = 0.0
        qj[:] = 0.0
        _condense_backward(Ad[j], Bd[j], cd[j], x0[j], x_ref[j], u_ref[j], Q[j], R[j], Q_f[j], seg, Pj, qj, ws, bw,
                           no_sensitivity)
        finite = True
        for i in range(n):
            if not np.isfinite(qj[i]):
                finite = False
            for col in range(n):
                if not np.isfinite(Pj[i, col]):
                    finite = False
        z = Z[j]
        for s in range(segments):
            for a in range(nb):
                lo[s * nb + a] = lo_b[j, a]
                hi[s * nb + a] = hi_b[j, a]
        for i in range(n):
            z[i] = min(max(z0[j, i], lo[i]), hi[i])
        if not finite:
            status[j] = NON_FINITE
            costs[j] = np.nan
        elif unbounded:
            for i in range(n):
                free[i] = i
                zt[i] = -qj[i]
            if _cholesky_solve(Pj, zt, free, n, L, y):
                res = 0.0
                for i in range(n):
                    z[i] = min(max(y[i], lo[i]), hi[i])  # padding stays at its bound 0
                for i in range(n):
                    acc = qj[i]
                    for col in range(n):
                        acc += Pj[i, col] * z[col]
                    if lo[i] < hi[i]:
                        res = max(res, abs(acc))
                residual[j] = res
            else:
                status[j] = FAILED
        else:
            iterations[j], status[j], residual[j] = _box_qp_one(Pj, qj, lo, hi, z, eps_abs, eps_rel, max_iter,
                                                                g, d, zt, L, y, free)
        if status[j] != NON_FINITE:
            costs[j] = _rollout_one(Ad[j], Bd[j], cd[j], x0[j], x_ref[j], u_ref[j], Q[j], R[j], Q_f[j], seg,
                                    z.reshape(segments, nb), Xb, e, v, Bu, ucost)
            for k in range(H + 1):
                for a in range(ns):
                    if states[j, a] >= 0:
                        x_pred[k, states[j, a]] = Xb[k, a]
        for s in range(segments):
            for a in range(nb):
                if inputs[j, a] >= 0:
                    u[s, inputs[j, a]] = z[s * nb + a]
    worst, most_iterations, largest_residual = _worst(status, iterations, residual)
    return (Z.reshape(J, segments, nb), u, x_pred, costs, iterations, status, residual, unbounded, worst,
            most_iterations, largest_residual, hessians)


@njit(cache=True, fastmath=FASTMATH)
def _worst(status, iterations, residual):
    """``(status.max(), iterations.max(), residual.max())`` (NaN kept, as in ``np.max``): the
    caller needs these three, and a NumPy reduction each costs more than the loop."""
    worst, most_iterations, largest_residual = status[0], iterations[0], residual[0]
    for j in range(1, status.shape[0]):
        worst = max(worst, status[j])
        most_iterations = max(most_iterations, iterations[j])
        if np.isnan(residual[j]) or residual[j] > largest_residual:  # NaN stays, as in np.max
            if not np.isnan(largest_residual):
                largest_residual = residual[j]
    return worst, most_iterations, largest_residual


# ----------------------------------------------------------------------------------------
# iterated Coupled Torque
@njit(cache=True, fastmath=FASTMATH)
def quadratic(P, q, z):
    """``1/2 z'P z + q'z`` of one plan (``P (n, n)``, ``q, z (n,)``)."""
    n = q.shape[0]
    total = 0.0
    for i in range(n):
        acc = 0.0
        for col in range(n):
            acc += P[i, col] * z[col]
        total += z[i] * (0.5 * acc + q[i])
    return total


@njit(cache=True, fastmath=FASTMATH)
def _joint_blocks(P, blocks, lo, hi, var, mask):
    """``(Pb (J, m, m), lob, hib (J, m))``: each joint's Hessian and bounds in the
    cooperative iterations. ``blocks (J, m, m)``: the joints' own Hessians (Coupled
    Torque's, its joints alone); with ``blocks.shape[0] == 0``, ``P``'s diagonal
    blocks. Padding is a unit-Hessian variable held at zero by its bounds."""
    J, m = var.shape
    given = blocks.shape[0] == J
    Pb = np.zeros((J, m, m))
    lob, hib = np.zeros((J, m)), np.zeros((J, m))
    for j in range(J):
        for a in range(m):
            if mask[j, a]:
                lob[j, a], hib[j, a] = lo[var[j, a]], hi[var[j, a]]
                for b in range(m):
                    if mask[j, b]:
                        Pb[j, a, b] = blocks[j, a, b] if given else P[var[j, a], var[j, b]]
            else:
                Pb[j, a, a] = 1.0
    return Pb, lob, hib


@njit(cache=True, fastmath=FASTMATH)
def _best_responses(Pb, lob, hib, g, z, var, mask, d, work, eps_abs, eps_rel, max_iter):
    """Every joint's best response to the gradient ``g`` of the coupled cost at ``z``,
    the others held (a box QP each): fills the step ``d (n,)``; returns the worst of
    the box QPs' codes."""
    J, m = var.shape
    zb, qb, best, gw, dw, ztw, yw, Lw, free = work
    status = 0
    for i in range(d.shape[0]):
        d[i] = 0.0
    for j in range(J):
        for a in range(m):
            zb[a] = z[var[j, a]] if mask[j, a] else 0.0
        for a in range(m):  # joint j's own cost, the others held: (g_j - P_jj z_j)' v
            acc = g[var[j, a]] if mask[j, a] else 0.0
            for b in range(m):
                acc -= Pb[j, a, b] * zb[b]
            qb[a] = acc
        for a in range(m):
            best[a] = min(max(zb[a], lob[j, a]), hib[j, a])
        code = _box_qp_one(Pb[j], qb, lob[j], hib[j], best, eps_abs, eps_rel, max_iter, gw, dw, ztw, Lw, yw, free)[1]
        status = max(status, code)
        for a in range(m):
            if mask[j, a]:
                d[var[j, a]] += best[a] - zb[a]
    return status


@njit(cache=True, fastmath=FASTMATH)
def _convex_step(curvature, slope, stall):
    """The exact line search's step in ``[0, 1]`` along the joints' combined step
    (``slope = g'd``, ``curvature = d'P d``); 0 where the iterations stop: no descent,
    or a step below ``stall``."""
    if curvature <= 0.0 or slope >= 0.0:
        return 0.0
    alpha = min(1.0, -slope / curvature)
    return alpha if alpha >= stall else 0.0


@njit(cache=True)
def _response_workspace(m):
    """The buffers of :func:`_best_responses` for joints of ``m`` variables."""
    return (np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m),
            np.empty((m, m)), np.empty(m, dtype=np.int64))


@njit(cache=True, fastmath=FASTMATH)
def _adjoint_pass(A, AT, B, c, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, U, X, grad, work, h):
    """The cost of the plan ``U (S, nu)`` on one block's model and its gradient
    ``grad (S, nu)`` by the adjoint; ``X (H + 1, ns)`` receives the states.

    ``h = 1``: the model (references as in :func:`_rollout_one`, the same cost);
    ``h = 0``: its homogeneous part (from zero, without ``c`` and the references), whose
    cost is ``1/2 d'P d`` and gradient ``P d`` for the plan ``d`` and the condensed
    Hessian ``P``. Costate ``lam_H = 2 Q_f e_H``, ``lam_k = 2 Q e_k + A' lam_(k+1)``;
    ``dJ/du_k = 2 R v_k + B' lam_(k+1)``, summed over each segment's steps (``B'`` once
    per segment, on the sum of its costates). ``AT``: ``A`` transposed (C order: both
    sweeps read rows); ``q_diag (ns,)``: ``Q``'s diagonal where ``Q`` is diagonal, else
    ``(0,)``. ``work``: six ``(ns,)``/``(nu,)`` buffers."""
    ns, nu = B.shape
    H = seg.shape[0]
    e, v, lam, lam_n, bu, lam_sum = work
    moving_x, moving_u = x_ref.shape[0] > 1, u_ref.shape[0] > 1
    for a in range(ns):
        X[0, a] = h * x0[a]
    s_prev = -1
    for k in range(H):
        s = seg[k]
        if s != s_prev:  # B u + c, once per segment
            for a in range(ns):
                acc = h * c[a]
                for b in range(nu):
                    acc += B[a, b] * U[s, b]
                bu[a] = acc
            s_prev = s
        for a in range(ns):
            acc = bu[a]
            for b in range(ns):
                acc += A[a, b] * X[k, b]
            X[k + 1, a] = acc
    grad[:, :] = 0.0
    cost = 0.0
    kx = H if moving_x else 0
    for a in range(ns):
        e[a] = X[H, a] - h * x_ref[kx, a]
    for a in range(ns):
        acc = 0.0
        for b in range(ns):
            acc += Q_f[a, b] * e[b]
        cost += e[a] * acc
        lam[a] = 2.0 * acc
        lam_sum[a] = 0.0
    diagonal = q_diag.shape[0] == ns
    for k in range(H - 1, -1, -1):
        s = seg[k]
        for a in range(ns):  # lam holds lam_(k+1)
            lam_sum[a] += lam[a]
        ku = k if moving_u else 0
        for a in range(nu):
            v[a] = U[s, a] - h * u_ref[ku, a]
        for a in range(nu):
            acc = 0.0
            for b in range(nu):
                acc += R[a, b] * v[b]
            cost += v[a] * acc
            grad[s, a] += 2.0 * acc
        if k == 0 or seg[k - 1] != s:  # the segment's first step: B' (the sum of its costates)
            for b in range(ns):
                w = lam_sum[b]
                for a in range(nu):
                    grad[s, a] += B[b, a] * w
                lam_sum[b] = 0.0
        kx = k if moving_x else 0
        for a in range(ns):
            e[a] = X[k, a] - h * x_ref[kx, a]
        if diagonal:
            for a in range(ns):
                w = q_diag[a] * e[a]
                cost += e[a] * w
                lam_n[a] = 2.0 * w
        else:
            for a in range(ns):
                acc = 0.0
                for b in range(ns):
                    acc += Q[a, b] * e[b]
                cost += e[a] * acc
                lam_n[a] = 2.0 * acc
        for a in range(ns):
            acc = lam_n[a]
            for b in range(ns):
                acc += AT[a, b] * lam[b]
            lam_n[a] = acc
        for a in range(ns):
            lam[a] = lam_n[a]
    return cost


@njit(cache=True, fastmath=FASTMATH)
def mass_blocks(A, B, Q, R, Q_f, seg, T0, S):
    """The coupled Hessian's diagonal blocks in the coordinates ``v`` of ``z = (I_S kron T0) v``
    (``T0 (nu, nu)``: :meth:`~slmpc.models.base.Model.input_coordinates`), one ``(S, S)``
    block per column of ``T0`` (a joint's input in those coordinates), and their lower
    Cholesky factors, without the coupled problem condensed.

    The model is time-invariant, so a joint's input held over a segment's steps
    ``[t0, t1)`` moves the states by ``g_s(k) = r(k - t0) - r(k - t1)``, with ``r(m) =
    sum_(i<m) A^i b`` its step response (``b = B T0[:, j]``, ``r(m <= 0) = 0``): one
    recursion per joint (``O(H ns^2)``). The blocks' entries are ``2 (sum_(0<k<H) g_s' Q
    g_t + g_s(H)' Q_f g_t(H))``, plus ``2 n_s b_R`` on the diagonal (``n_s`` the segment's
    steps, ``b_R = T0[:, j]' R T0[:, j]``). With segments of equal length ``l`` every
    ``g_s`` is ``g_0`` shifted by ``s l``, so the entry of ``(s, s + tau)`` is a prefix
    sum of ``g_0(k)' Q g_0(k - tau l)``: ``O(S H ns)`` per joint instead of
    ``O(S^2 H ns)``.

    Returns ``(M (nu, S, S), L (nu, S, S), ok)``: ``ok`` False where a block is not
    positive definite (``L`` then incomplete)."""
    ns, nu = B.shape
    H = seg.shape[0]
    t0 = np.zeros(S, dtype=np.int64)
    t1 = np.zeros(S, dtype=np.int64)
    for k in range(H - 1, -1, -1):
        t0[seg[k]] = k
    for k in range(H):
        t1[seg[k]] = k + 1
    ell = t1[0] - t0[0]
    equal = True
    for s in range(S):
        equal = equal and t1[s] - t0[s] == ell
    diagonal = True
    for a in range(ns):
        for b in range(ns):
            diagonal = diagonal and (a == b or Q[a, b] == 0.0)
    step = np.zeros((H + 1, ns))
    G = np.empty((1 if equal else S, H + 1, ns))
    W = np.empty((1 if equal else S, H + 1, ns))  # Q g (zero at k = 0 and k = H)
    term = np.empty((S, ns))  # Q_f g_s(H)
    gH = np.empty((S, ns))  # g_s(H)
    bw = np.empty(ns)
    M = np.zeros((nu, S, S))
    L = np.zeros((nu, S, S))
    every = np.arange(S)
    ok = True
    for j in range(nu):
        for a in range(ns):
            acc = 0.0
            for b in range(nu):
                acc += B[a, b] * T0[b, j]
            bw[a] = acc
        for m in range(H):  # the step response r(m + 1) = A r(m) + b
            for a in range(ns):
                acc = bw[a]
                for b in range(ns):
                    acc += A[a, b] * step[m, b]
                step[m + 1, a] = acc
        for s in range(G.shape[0]):
            for k in range(H + 1):
                i1, i2 = k - t0[s], k - t1[s]
                for a in range(ns):
                    G[s, k, a] = (step[i1, a] if i1 > 0 else 0.0) - (step[i2, a] if i2 > 0 else 0.0)
            for k in range(H + 1):
                for a in range(ns):
                    acc = 0.0
                    if 0 < k < H:
                        if diagonal:
                            acc = Q[a, a] * G[s, k, a]
                        else:
                            for b in range(ns):
                                acc += Q[a, b] * G[s, k, b]
                    W[s, k, a] = acc
        for s in range(S):  # the terminal state's share: g_s(H) and Q_f g_s(H)
            i1, i2 = H - t0[s], H - t1[s]
            for a in range(ns):
                gH[s, a] = (step[i1, a] if i1 > 0 else 0.0) - (step[i2, a] if i2 > 0 else 0.0)
            for a in range(ns):
                acc = 0.0
                for b in range(ns):
                    acc += Q_f[a, b] * gH[s, b]
                term[s, a] = acc
        if equal:
            G0, W0 = G[0], W[0]
            for tau in range(S):
                shift = tau * ell
                running = 0.0
                # entry (s, s + tau) = sum over k' in (shift, H - 1 - s l] of g_0(k') . Q g_0(k' - shift)
                for kk in range(shift + 1, H):
                    acc = 0.0
                    for a in range(ns):
                        acc += G0[kk, a] * W0[kk - shift, a]
                    running += acc
                    rest = H - 1 - kk  # = s l for the entries this prefix ends
                    if rest % ell == 0:
                        s0 = rest // ell
                        if s0 + tau < S:
                            M[j, s0, s0 + tau] = 2.0 * running
                            M[j, s0 + tau, s0] = 2.0 * running
        else:
            for s in range(S):
                for t in range(s, S):
                    acc = 0.0
                    for k in range(max(t0[s], t0[t]) + 1, H):  # both zero before their segments
                        for a in range(ns):
                            acc += G[s, k, a] * W[t, k, a]
                    M[j, s, t] = 2.0 * acc
                    M[j, t, s] = 2.0 * acc
        bR = 0.0
        for a in range(nu):
            for b in range(nu):
                bR += T0[a, j] * R[a, b] * T0[b, j]
        for s in range(S):
            for t in range(s, S):
                acc = 0.0
                for a in range(ns):
                    acc += gH[s, a] * term[t, a]
                M[j, s, t] += 2.0 * acc
                if t != s:
                    M[j, t, s] += 2.0 * acc
            M[j, s, s] += 2.0 * (t1[s] - t0[s]) * bR
        factored, F = _factor(M[j], every, S, L[j])
        if factored:
            L[j] = F  # F is L[j] itself below LAPACK_MIN unknowns
        ok = ok and factored
    return M, L, ok


@njit(cache=True, fastmath=FASTMATH)
def _mass_direction(T0, L, g, S, dv, d):
    """The joints' steps in the coordinates of :func:`mass_blocks`: ``dv_j = -M_j^-1 (T' g)_j``
    (each joint's Newton step on its own block, the others held), ``d = T dv`` (``n``)."""
    nu = T0.shape[0]
    for i in range(d.shape[0]):
        d[i] = 0.0
    for j in range(nu):
        for s in range(S):  # (T' g)[s, j]
            acc = 0.0
            for i in range(nu):
                acc += T0[i, j] * g[s * nu + i]
            dv[s] = -acc
        _substitute(L[j], S, dv)
        for s in range(S):
            for i in range(nu):
                d[s * nu + i] += T0[i, j] * dv[s]


@njit(cache=True, fastmath=FASTMATH)
def _feasible_step(z, d, lo, hi):
    """The largest ``alpha >= 0`` with ``lo <= z + alpha d <= hi`` (``inf`` when unlimited)."""
    alpha = np.inf
    for i in range(z.shape[0]):
        if d[i] > 0.0:
            alpha = min(alpha, (hi[i] - z[i]) / d[i])
        elif d[i] < 0.0:
            alpha = min(alpha, (lo[i] - z[i]) / d[i])
    return max(alpha, 0.0)


@njit(cache=True, fastmath=FASTMATH)
def cooperate_model(A, B, c, x0, x_ref, u_ref, Q, R, Q_f, seg, lo, hi, z0, z_warm, blocks, var, mask, iterations,
                    stall, eps_abs, eps_rel, max_iter, T0=np.zeros((0, 0))):
    """The cooperative iterations of :func:`cooperate_blocks` on the coupled model itself,
    without its condensed Hessian: each gradient and curvature by an adjoint pass
    (:func:`_adjoint_pass`, ``O(H ns^2)``), the joints' Hessians given (``blocks``,
    Coupled Torque's own). The NumPy oracle is :func:`slmpc.solvers.cooperative.cooperate`
    with the condensed ``P`` and the same ``blocks``.

    Parameters
    ----------
    A, B, c, x0, x_ref, u_ref, Q, R, Q_f : arrays
        The coupled model's one block (as one block of :func:`rollout_blocks`).
    seg : (H,) int array
    lo, hi, z0 : (n,) arrays
        Bounds of the plan (``n = S nu``) and the frozen-coupling plan.
    z_warm : (n,) or (0,) array
        The last step's plan shifted, taken instead of ``z0`` where it is finite and its
        coupled cost is lower (as ``QPSolver._cooperate_on``); ``(0,)``: none.
    blocks : (J, m, m) or (0, m, m) array
        The joints' Hessians of their box best responses (empty: none, with ``T0``).
    var, mask, iterations, stall, eps_abs, eps_rel, max_iter
        As :func:`cooperate_blocks`.
    T0 : (nu, nu) or (0, 0) array
        The input coordinates ``z = (I_S kron T0) v`` of ``coupling_coordinates="mass"``
        (one input per joint): every iteration first takes the joints' Newton steps on
        their own blocks in ``v`` (:func:`mass_blocks`, :func:`_mass_direction`), with
        an exact line search cut where the plan meets a bound; where that cut binds and
        ``blocks`` are given, the box best responses' step too, and the lower of the two.
        Either keeps the plan feasible and never raises the cost. Empty: the box best
        responses alone (the Stewart et al. iteration).

    Returns
    -------
    z : (n,) array
    costs, steps, done, status
        As :func:`cooperate_blocks` (the costs by the model: the same to rounding).
    started : int
        0: from ``z0``; 1: from ``z_warm``.
    cost : float; X : (H + 1, ns) array
        The final plan's coupled cost and states (updated along each step: both are
        affine, resp. quadratic, in the plan).
    """
    return _cooperate_core(A, B, c, _no_chain(), x0, x_ref, u_ref, Q, R, Q_f, seg, lo, hi, z0, z_warm, blocks, var,
                           mask, iterations, stall, eps_abs, eps_rel, max_iter, T0, False)


@njit(cache=True, fastmath=FASTMATH)
def cooperate_chain(chain, x0, x_ref, u_ref, Q, R, Q_f, seg, lo, hi, z0, z_warm, blocks, var, mask, iterations,
                    stall, eps_abs, eps_rel, max_iter, mass):
    """:func:`cooperate_model` on the planar chain's semi-implicit coupled model applied in
    ``O(N)`` a step (``chain``: ``slmpc.models._chain_pass.chain_operator``'s tuple;
    ``Q`` and ``R`` diagonal), never formed: each iteration ``O(H N)`` (and one product
    with ``Q_f``, ``O(N)`` where it is diagonal). ``mass``: the joints step first in the
    mass coordinates ``T0 = chol(D0)`` (torque level), on each joint's double-integrator
    block (``chain_mass_blocks``, ``O(N)`` to make), as ``T0`` does in
    :func:`cooperate_model`; the box best responses on ``blocks`` where the cut binds.
    Same returns."""
    nx = x0.shape[0]
    return _cooperate_core(np.zeros((0, 0)), np.zeros((nx, 0)), np.zeros(0), chain, x0, x_ref, u_ref, Q, R, Q_f,
                           seg, lo, hi, z0, z_warm, blocks, var, mask, iterations, stall, eps_abs, eps_rel, max_iter,
                           np.zeros((0, 0)), mass)


@njit(cache=True)
def _no_chain():
    """The ``chain`` of :func:`_cooperate_core` that holds none: it passes over the formed
    model."""
    return (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros((0, 3)),
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 0.0,
            np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))


@njit(cache=True, inline="always")
def _model_pass(A, AT, B, c, chain, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, U, X, grad, work, h):
    """:func:`_adjoint_pass` on the formed model, or on the chain's applied one where
    ``chain`` holds one (``chain_adjoint_pass``)."""
    if chain[0].shape[0] > 0:
        return chain_adjoint_pass(chain, x0, x_ref, u_ref, q_diag, Q_f, seg, U, X, grad, h)
    return _adjoint_pass(A, AT, B, c, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, U, X, grad, work, h)


@njit(cache=True, fastmath=FASTMATH)
def _cooperate_core(A, B, c, chain, x0, x_ref, u_ref, Q, R, Q_f, seg, lo, hi, z0, z_warm, blocks, var, mask,
                    iterations, stall, eps_abs, eps_rel, max_iter, T0, chain_mass):
    """:func:`cooperate_model`'s iterations, on the formed model or the chain's
    (:func:`_model_pass`; ``chain_mass``: in its mass coordinates)."""
    ns, nu = x0.shape[0], R.shape[0]
    H = seg.shape[0]
    n = lo.shape[0]
    S = n // nu
    J, m = var.shape
    boxed = blocks.shape[0] == J
    Pb, lob, hib = _joint_blocks(np.zeros((0, 0)), blocks if boxed else np.zeros((J, m, m)), lo, hi, var, mask)
    work = _response_workspace(m)
    AT = np.ascontiguousarray(A.T)
    # the chain's Q is diagonal (its OCP checked): its diagonal read, not an O(ns^2) scan
    diagonal = True
    for a in range(ns if chain[0].shape[0] == 0 else 0):
        for b in range(ns):
            diagonal = diagonal and (a == b or Q[a, b] == 0.0)
    q_diag = np.empty(ns if diagonal else 0)
    for a in range(q_diag.shape[0]):
        q_diag[a] = Q[a, a]
    mass = T0.shape[0] == nu
    if mass:
        _, Lm, mass = mass_blocks(A, B, Q, R, Q_f, seg, T0, S)
    elif chain_mass:
        _, Lm, mass = chain_mass_blocks(chain, q_diag, Q_f, seg, S)
    else:
        Lm = np.zeros((0, 0, 0))
    dv, d2, gv = np.empty(S), np.empty(n), np.empty(n if chain_mass else 0)
    Xd2, Pd2 = np.empty((H + 1, ns)), np.empty((S, nu))
    pw = (np.empty(ns), np.empty(nu), np.empty(ns), np.empty(ns), np.empty(ns), np.empty(ns))
    X, Xd = np.empty((H + 1, ns)), np.empty((H + 1, ns))
    g, Pd = np.empty((S, nu)), np.empty((S, nu))
    z, d = np.empty(n), np.empty(n)
    for i in range(n):
        z[i] = min(max(z0[i], lo[i]), hi[i])
    cost = _model_pass(A, AT, B, c, chain, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, z.reshape((S, nu)), X, g, pw,
                       1.0)
    started = 0
    usable = z_warm.shape[0] == n
    for i in range(z_warm.shape[0]):
        usable = usable and np.isfinite(z_warm[i])
    if usable:
        for i in range(n):
            d[i] = min(max(z_warm[i], lo[i]), hi[i])
        warm_cost = _model_pass(A, AT, B, c, chain, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, d.reshape((S, nu)), Xd,
                                Pd, pw, 1.0)
        if not (cost <= warm_cost):
            z, d, X, Xd, g, Pd, cost, started = d, z, Xd, X, Pd, g, warm_cost, 1
    gf, Pdf = g.reshape(n), Pd.reshape(n)
    costs, steps = np.zeros(iterations + 1), np.zeros(max(iterations, 1))
    costs[0] = cost
    done, status = 0, 0
    Pd2f = Pd2.reshape(n)
    for _ in range(iterations):
        alpha, slope, curvature, cut = 0.0, 0.0, 0.0, True
        if mass:  # the joints' Newton steps in the mass coordinates, cut at the bounds
            if chain_mass:
                chain_mass_direction(chain, Lm, gf, S, gv, dv, d2)
            else:
                _mass_direction(T0, Lm, gf, S, dv, d2)
            half = _model_pass(A, AT, B, c, chain, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, d2.reshape((S, nu)), Xd2,
                                 Pd2, pw, 0.0)
            curvature = 2.0 * half
            for i in range(n):
                slope += gf[i] * d2[i]
            if curvature > 0.0 and slope < 0.0:
                exact = -slope / curvature
                alpha = min(exact, _feasible_step(z, d2, lo, hi))
                cut = alpha < exact
                if alpha < stall:
                    alpha = 0.0
        use_box = boxed and cut
        if use_box:
            status = max(status, _best_responses(Pb, lob, hib, gf, z, var, mask, d, work, eps_abs, eps_rel,
                                                 max_iter))
            half = _model_pass(A, AT, B, c, chain, x0, x_ref, u_ref, Q, q_diag, R, Q_f, seg, d.reshape((S, nu)), Xd, Pd,
                                 pw, 0.0)
            curvature_b, slope_b = 2.0 * half, 0.0
            for i in range(n):
                slope_b += gf[i] * d[i]
            alpha_b = _convex_step(curvature_b, slope_b, stall)
            # the lower of the two (the change of a quadratic along each step is exact)
            use_box = alpha_b > 0.0 and (alpha == 0.0 or alpha_b * slope_b + 0.5 * alpha_b * alpha_b * curvature_b
                                         < alpha * slope + 0.5 * alpha * alpha * curvature)
            if use_box:
                alpha, slope, curvature = alpha_b, slope_b, curvature_b
        if alpha == 0.0:
            break
        step, dX, dP = (d, Xd, Pdf) if use_box else (d2, Xd2, Pd2f)
        # the states and the gradient are affine in the plan: x + alpha dx, g + alpha P d
        for i in range(n):
            z[i] = min(max(z[i] + alpha * step[i], lo[i]), hi[i])
            gf[i] += alpha * dP[i]
        for k in range(H + 1):
            for a in range(ns):
                X[k, a] += alpha * dX[k, a]
        steps[done] = alpha
        done += 1
        cost += alpha * slope + 0.5 * alpha * alpha * curvature
        costs[done] = cost
        if costs[done - 1] - costs[done] <= stall * max(1.0, abs(costs[done - 1])):
            break
    return z, costs, steps, done, status, started, cost, X


@njit(cache=True, fastmath=FASTMATH)
def cooperate_blocks(P, q, const, lo, hi, z0, blocks, var, mask, iterations, stall, eps_abs, eps_rel, max_iter):
    """:func:`slmpc.solvers.cooperative.cooperate` compiled, each joint's best response
    by :func:`_box_qp_one`: the same iterations (the NumPy form is the tests' oracle).

    Parameters
    ----------
    P : (n, n) array; q : (n,) array; const : float
    lo, hi, z0 : (n,) arrays
    blocks : (J, m, m) or (0, m, m) array
        The joints' own Hessians (:func:`_joint_blocks`; empty: ``P``'s).
    var : (J, m) int array; mask : (J, m) bool array
        Each joint's variables in the plan (``cooperative.block_variables``).
    iterations : int
    stall : float
        ``cooperative._STALL``.
    eps_abs, eps_rel, max_iter
        The joints' box QPs' tolerances and iteration limit.

    Returns
    -------
    z : (n,) array
    costs : (iterations + 1,) array; steps : (iterations,) array
        Only the first ``done + 1`` and ``done`` entries are set.
    done : int
    status : int
        The worst of the joints' box-QP codes (0: every best response solved).
    """
    n = q.shape[0]
    J, m = var.shape
    z = np.empty(n)
    for i in range(n):
        z[i] = min(max(z0[i], lo[i]), hi[i])
    Pb, lob, hib = _joint_blocks(P, blocks, lo, hi, var, mask)
    work = _response_workspace(m)
    costs, steps = np.zeros(iterations + 1), np.zeros(max(iterations, 1))
    g = np.empty(n)
    Pz = np.empty(n)
    d = np.empty(n)

    def quad(v, Pv):
        acc = const
        for i in range(n):
            acc += 0.5 * v[i] * Pv[i] + q[i] * v[i]
        return acc

    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc += P[i, k] * z[k]
        Pz[i] = acc
    costs[0] = quad(z, Pz)
    done, status = 0, 0
    for _ in range(iterations):
        for i in range(n):
            g[i] = Pz[i] + q[i]
        status = max(status, _best_responses(Pb, lob, hib, g, z, var, mask, d, work, eps_abs, eps_rel, max_iter))
        curvature, slope = 0.0, 0.0
        for i in range(n):
            acc = 0.0
            for k in range(n):
                acc += P[i, k] * d[k]
            curvature += d[i] * acc
            slope += g[i] * d[i]
        alpha = _convex_step(curvature, slope, stall)
        if alpha == 0.0:
            break
        for i in range(n):
            z[i] = min(max(z[i] + alpha * d[i], lo[i]), hi[i])
        for i in range(n):
            acc = 0.0
            for k in range(n):
                acc += P[i, k] * z[k]
            Pz[i] = acc
        steps[done] = alpha
        done += 1
        costs[done] = quad(z, Pz)
        if costs[done - 1] - costs[done] <= stall * max(1.0, abs(costs[done - 1])):
            break
    return z, costs, steps, done, status


# ----------------------------------------------------------------------------------------
# the real-time-iteration split: the Hessian factorized at the preparation
@njit(cache=True, fastmath=FASTMATH)
def cholesky_blocks(P):
    """Lower Cholesky factors ``L (J, n, n)`` of every block's Hessian and ``ok (J,)``
    (False where one is not positive definite to working precision; its ``L`` unset)."""
    J, n = P.shape[0], P.shape[1]
    L = np.zeros((J, n, n))
    ok = np.ones(J, dtype=np.bool_)
    every = np.arange(n)
    for j in range(J):
        ok[j], F = _factor(P[j], every, n, L[j])
        if ok[j]:
            L[j] = F  # F is L[j] itself below LAPACK_MIN unknowns
    return L, ok


@njit(cache=True, fastmath=FASTMATH)
def box_qp_blocks_prefactored(P, L, ok, q, lo, hi, z0, eps_abs, eps_rel, max_iter):
    """:func:`box_qp_blocks` with the Hessians' factors made ahead: a block whose
    unconstrained minimizer ``-P^-1 q`` (two triangular solves with ``L``) lies inside
    its bounds takes it, the box QP's optimum then; the others (and blocks with
    ``ok`` False) run the projected Newton / active-set method from ``z0``. Same
    returns (an unconstrained block counts one iteration)."""
    J, n = q.shape
    z = z0.copy()
    iterations, status, residual, g, d, zt, y, Lw, free = _box_workspace(J, n)
    for j in range(J):
        inside = ok[j]
        if inside:
            for a in range(n):
                y[a] = -q[j, a]
            _substitute(L[j], n, y)
            for a in range(n):
                # strictly inside, or on a bound it equals (padding: lo = hi = 0)
                if not ((lo[j, a] < y[a] < hi[j, a]) or (lo[j, a] == hi[j, a] == y[a])):
                    inside = False
        if inside:
            for a in range(n):
                z[j, a] = y[a]
            iterations[j] = 1
            residual[j] = _gradient_and_residual(P[j], q[j], lo[j], hi[j], z[j], g)[0]
        else:
            iterations[j], status[j], residual[j] = _box_qp_one(P[j], q[j], lo[j], hi[j], z[j], eps_abs, eps_rel,
                                                                max_iter, g, d, zt, Lw, y, free)
    return z, iterations, status, residual


@njit(cache=True, fastmath=FASTMATH)
def feedback_blocks(P, L, ok, q_hat, M, x0, x_hat, lo, hi, z0, Ad, Bd, cd, x_ref, u_ref, Q, R, Q_f, seg,
                    eps_abs, eps_rel, max_iter):
    """The split's feedback in one call: the gradient moved to the measured start
    (``q = q_hat + M (x0 - x_hat)``), :func:`box_qp_blocks_prefactored`, and the plan's
    rollout (:func:`rollout_blocks`). Returns ``(z, iterations, status, residual, costs,
    X, worst, most_iterations, largest_residual)`` with ``X (H + 1, J, ns)`` and the last
    three as in :func:`solve_blocks`."""
    J, n = q_hat.shape
    ns = x0.shape[1]
    q = np.empty((J, n))
    for j in range(J):
        for a in range(n):
            acc = q_hat[j, a]
            for b in range(ns):
                acc += M[j, a, b] * (x0[j, b] - x_hat[j, b])
            q[j, a] = acc
    z, iterations, status, residual = box_qp_blocks_prefactored(P, L, ok, q, lo, hi, z0, eps_abs, eps_rel, max_iter)
    nb = Bd.shape[2]
    S = n // nb
    for j in range(J):
        for a in range(n):
            z[j, a] = min(max(z[j, a], lo[j, a]), hi[j, a])
    costs, X = rollout_blocks(Ad, Bd, cd, x0, x_ref, u_ref, Q, R, Q_f, seg, z.reshape(J, S, nb))
    worst, most_iterations, largest_residual = _worst(status, iterations, residual)
    return z, iterations, status, residual, costs, X, worst, most_iterations, largest_residual
