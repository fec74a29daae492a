"""Compiled step of :class:`~slmpc.estimation.KalmanEstimator` (Numba).

A control step of the filter is one call of :func:`kalman_step`: the exact
discretization of the augmented model, the prediction of the estimate and its
covariance, the chi-square change detection and the correction. In NumPy the same
step is some forty small array calls, each costing more in Python than in arithmetic
(on the 7-joint chain, 0.16 ms in the control loop against a Coupled-Torque QP step of
0.30 ms; this call and its Python wrapper, 0.05 ms). The NumPy path of the estimator
(``KalmanEstimator(..., jit=False)``) is the independent second implementation the
tests compare this one with.

- :func:`~slmpc.discretization._block_expm.zoh_augmented` (imported from
  :mod:`slmpc.discretization._block_expm`, where its method is described): the exact
  discretization of the augmented model ``[[A, F, B u + c], [0, 0, 0]]`` by its blocks.
- :func:`kalman_step`: the fused predict / detect / correct.
- :func:`block_kalman_step`: the same for the per-joint filters of
  :class:`~slmpc.estimation.CoupledTorqueKalman`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..discretization._block_expm import PADE13, THETA13, zoh_augmented  # noqa: F401 - re-exported

#: return codes of :func:`kalman_step`
STEPPED, JUMPED, NOT_DEFINITE = 0, 1, 2


# ----------------------------------------------------------------------------------------
@njit(cache=True)
def _cholesky(S, L):
    """Lower Cholesky factor of the symmetric positive definite ``S`` into ``L``; False if not SPD."""
    n = S.shape[0]
    for j in range(n):
        acc = S[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            return False
        L[j, j] = math.sqrt(acc)
        for i in range(j + 1, n):
            acc = S[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / L[j, j]
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _cho_solve(L, v, out):
    """``out = S^-1 v`` with ``S = L L'``."""
    n = L.shape[0]
    for i in range(n):
        acc = v[i]
        for k in range(i):
            acc -= L[i, k] * out[k]
        out[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = out[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * out[k]
        out[i] = acc / L[i, i]


@njit(cache=True)
def _mahalanobis(L, v, tmp):
    """``v' S^-1 v`` with ``S = L L'``."""
    n = L.shape[0]
    total = 0.0
    for i in range(n):
        acc = v[i]
        for k in range(i):
            acc -= L[i, k] * tmp[k]
        tmp[i] = acc / L[i, i]
        total += tmp[i] * tmp[i]
    return total


@njit(cache=True)
def _predict(A, B, c, F, u, dt, b, z, P, W):
    """``z, P`` one step ahead: ``z+ = Phi z + cst``, ``P+ = Phi P Phi' + W`` with
    ``Phi = [[E, Gamma], [0, I]]`` from :func:`zoh_augmented` of ``[A, F, B u + c]``."""
    nx, nd = F.shape
    nz = nx + nd
    G = np.empty((nx, nd + 1))
    for i in range(nx):
        for j in range(nd):
            G[i, j] = F[i, j]
        acc = c[i]
        for j in range(u.shape[0]):
            acc += B[i, j] * u[j]
        G[i, nd] = acc
    Phi = np.empty((nx, nz + 1))  # [E | Gamma | the step of the constant]: the rows of x
    zoh_augmented(A, G, dt, b, Phi)
    x_next = np.empty(nx)
    for i in range(nx):
        acc = Phi[i, nz]
        for j in range(nz):
            acc += Phi[i, j] * z[j]
        x_next[i] = acc
    z[:nx] = x_next
    # P+ = [[L Phi_x', L_d], [L_d', P_dd]] + W with L = Phi_x P (nx, nz), by BLAS
    Phi_x = np.ascontiguousarray(Phi[:, :nz])
    Lx = np.dot(Phi_x, P)
    P[:nx, :nx] = np.dot(Lx, Phi_x.T)
    P[:nx, nx:] = Lx[:, nx:]
    P[nx:, :nx] = Lx[:, nx:].T
    for i in range(nz):
        for j in range(nz):
            P[i, j] += W[i, j]
    for i in range(nx):  # symmetric to rounding: make it exactly so
        for j in range(i):
            P[j, i] = P[i, j]


@njit(cache=True)
def kalman_step(A, B, c, F, u, dt, b, predict, z, P, W, measured, V, y, d_max, P0_dd, nis_limit, jump_reset,
                window, counters, gain):
    """One filter step, in place: :data:`STEPPED`, :data:`JUMPED` (a jump of the disturbance
    was detected and its estimate restarted) or :data:`NOT_DEFINITE` (the innovation
    covariance is not positive definite: a non-finite covariance; ``z`` is left predicted).

    Parameters
    ----------
    A (nx, nx), B (nx, nu), c (nx,), F (nx, nd), u (nu,)
        The linearization at ``z[:nx]`` (``x' = A x + B u + c + F d``) and the input
        held over the step; used when ``predict`` (else they may be empty).
    dt : float
    b : (14,) array
        :data:`PADE13`.
    predict : bool
        Predict before correcting (False: correct only, a delayed filter's first steps).
    z : (nz,) array; P : (nz, nz) array
        Estimate and covariance, ``nz = nx + nd``; overwritten.
    W : (nz, nz) array; V : (ny, ny) array
        Process and measurement noise covariances.
    measured : (ny,) int array
        The measured state indices (all ``< nx``).
    y : (ny,) array
    d_max, P0_dd : (nd,) arrays
        The disturbance bound and the disturbance's initial variances (its restart).
    nis_limit : float
        Chi-square level of the change test (``inf``: no test).
    jump_reset : bool
        On a jump, restart the disturbance estimate from zero (else only its covariance).
    window : (n_window, ny) array; counters : (3,) int array
        The last innovations (a ring) and ``[filled, next slot, consecutive surprises]``.
    gain : (nz, ny) array
        Receives the Kalman gain.

    The method is that of ``KalmanEstimator._predict`` and ``._correct`` (NumPy).
    """
    nz, nd = z.shape[0], d_max.shape[0]
    nx = nz - nd
    ny = measured.shape[0]
    if predict:
        _predict(A, B, c, F, u, dt, b, z, P, W)
    S = np.empty((ny, ny))
    for a in range(ny):
        for k in range(ny):
            S[a, k] = P[measured[a], measured[k]] + V[a, k]
    Ls = np.empty((ny, ny))
    if not _cholesky(S, Ls):
        return NOT_DEFINITE
    nu = np.empty(ny)
    for a in range(ny):
        nu[a] = y[a] - z[measured[a]]
    tmp = np.empty(ny)
    jumped = False
    if nd > 0 and np.isfinite(nis_limit):
        n_window = window.shape[0]
        counters[2] = counters[2] + 1 if _mahalanobis(Ls, nu, tmp) > nis_limit else 0
        window[counters[1]] = nu
        counters[1] = (counters[1] + 1) % n_window
        counters[0] = min(counters[0] + 1, n_window)
        biased = False
        if counters[0] == n_window:
            mean = np.zeros(ny)
            for r in range(n_window):
                for a in range(ny):
                    mean[a] += window[r, a] / n_window
            biased = n_window * _mahalanobis(Ls, mean, tmp) > nis_limit
        if counters[2] >= 2 or biased:
            # P's disturbance rows restart (S, the measured states' block, is unchanged)
            for i in range(nz):
                for j in range(nx, nz):
                    P[i, j] = 0.0
                    P[j, i] = 0.0
            for j in range(nd):
                P[nx + j, nx + j] = P0_dd[j]
                if jump_reset:
                    z[nx + j] = 0.0
            counters[:] = 0
            jumped = True
    # K = P C' S^-1; z += K nu; P -= K (P C')'
    PCt = np.empty((nz, ny))
    for i in range(nz):
        for a in range(ny):
            PCt[i, a] = P[i, measured[a]]
    for i in range(nz):
        _cho_solve(Ls, PCt[i], gain[i])
        acc = 0.0
        for a in range(ny):
            acc += gain[i, a] * nu[a]
        z[i] += acc
    for i in range(nz):
        for j in range(i + 1):
            acc = 0.0
            for a in range(ny):
                acc += gain[i, a] * PCt[j, a]
            P[i, j] -= acc
            if j != i:
                P[j, i] = P[i, j]
    for j in range(nd):
        z[nx + j] = min(max(z[nx + j], -d_max[j]), d_max[j])
    return JUMPED if jumped else STEPPED


# ----------------------------------------------------------------------------------------
# the per-joint filters of CoupledTorqueKalman
#: relative residual under which a joint force counts as a multiple of the block's input
PARALLEL_TOLERANCE = 1e-12


@njit(cache=True)
def _multiple_of_input(G, B, inputs):
    """``alpha`` with ``G = alpha B[:, 0]`` for a block of one input whose continuous input
    column ``B`` is parallel to its joint force ``G (ns,)`` (a rigid arm's torque; the
    inner PD's command, ``F = B K_p^-1``), else NaN. ``Gamma = int_0^dt exp(A s) ds G`` is
    linear in ``G``, so then ``Gamma = alpha Bd[:, 0]``: the controller's own
    discretization, exactly, and no exponential here."""
    ns = G.shape[0]
    if inputs.shape[0] != 1 or inputs[0] < 0:
        return np.nan
    bb, gb, gg = 0.0, 0.0, 0.0
    for a in range(ns):
        bb += B[a, 0] * B[a, 0]
        gb += G[a] * B[a, 0]
        gg += G[a] * G[a]
    if not bb > 0.0:
        return np.nan
    alpha = gb / bb
    res = 0.0
    for a in range(ns):
        r = G[a] - alpha * B[a, 0]
        res += r * r
    return alpha if res <= PARALLEL_TOLERANCE**2 * gg else np.nan


@njit(cache=True)
def block_kalman_step(Ad, Bd, cd, A, B, F, u, dt, b, predict, holds_d, states, inputs, z, P, W, slot, V, y, d_max,
                      P0_dd, nis_limit, surprised, window, counters, x_out):
    """One step of every joint's filter, in place: the number of joints whose
    disturbance jump was detected (their estimate restarted), or ``-1`` when an
    estimate or covariance is not finite afterwards (the caller restarts the filter).

    Parameters
    ----------
    Ad (J, ns, ns), Bd (J, ns, nb), cd (J, ns)
        The blocks' discrete step (the controller's transcription); used when ``predict``.
    A, B : (J, ns, ns), (J, ns, nb) arrays
        The blocks' continuous ``A`` and ``B``: with each block's column of the joint
        force, ``Gamma_j = int_0^dt exp(A_j s) ds F_j`` (``alpha Bd_j`` where
        ``F_j = alpha B_j``, else by :func:`zoh_augmented`).
    F : (nx, J) array
        The joint force input at the estimate (column ``j``: joint ``j``'s).
    u : (nu,) array
        The input held over the step.
    dt : float; b : :data:`PADE13`
    predict : bool
        Predict before correcting (False: correct only).
    holds_d : bool
        ``cd`` holds ``F d`` at the estimate already (the controller's offset-free
        transcription): ``d`` enters the mean through it, the covariance through ``Gamma``.
    states, inputs : (J, ns), (J, nb) int arrays
        The block layout (-1 = padding).
    z : (J, ns + 1) array; P, W : (J, ns + 1, ns + 1) arrays
        Each joint's ``[s_j, d_j]``, its covariance and process noise.
    slot : (J,) int array
        The block slot of each joint's measured angle.
    V : (J,) array
        The angles' measurement variances.
    y : (J,) array
    d_max, P0_dd : (J,) arrays
        The disturbance bounds and initial variances (a restart's).
    nis_limit : float
        Chi-square level of the change test (``inf``: none).
    surprised : (J,) int array
        Consecutive steps whose innovation failed the test, per joint.
    window : (n_window, J) array; counters : (2,) int array
        The last normalized innovations (a ring) and ``[filled, next slot]``.
    x_out : (nx,) array
        Receives the state estimate.

    The method is that of ``CoupledTorqueKalman._predict`` and ``._correct`` (NumPy).
    """
    J, ns1 = z.shape
    ns = ns1 - 1
    nb = inputs.shape[1]
    if predict:
        G = np.empty((ns, 1))
        EG = np.empty((ns, ns + 1))
        Gamma = np.empty(ns)
        Phi = np.zeros((ns1, ns1))
        T = np.empty((ns1, ns1))
        for j in range(J):
            for a in range(ns):
                i = states[j, a]
                G[a, 0] = F[i, j] if i >= 0 else 0.0
            alpha = _multiple_of_input(G[:, 0], B[j], inputs[j])
            if np.isfinite(alpha):  # the joint force enters as the block's input does
                for a in range(ns):
                    Gamma[a] = alpha * Bd[j, a, 0]
            else:
                zoh_augmented(A[j], G, dt, b, EG)
                for a in range(ns):
                    Gamma[a] = EG[a, ns]
            d = z[j, ns]
            s_next = np.empty(ns)
            for a in range(ns):
                acc = cd[j, a]
                for k in range(ns):
                    acc += Ad[j, a, k] * z[j, k]
                for k in range(nb):
                    i = inputs[j, k]
                    if i >= 0:
                        acc += Bd[j, a, k] * u[i]
                if not holds_d:
                    acc += Gamma[a] * d
                s_next[a] = acc
            for a in range(ns):
                z[j, a] = s_next[a]
            # P <- Phi P Phi' + W, Phi = [[Ad, Gamma], [0, 1]]
            for a in range(ns):
                for k in range(ns):
                    Phi[a, k] = Ad[j, a, k]
                Phi[a, ns] = Gamma[a]
            Phi[ns, ns] = 1.0
            for a in range(ns1):
                for k in range(ns1):
                    acc = 0.0
                    for m in range(ns1):
                        acc += Phi[a, m] * P[j, m, k]
                    T[a, k] = acc
            for a in range(ns1):
                for k in range(ns1):
                    acc = W[j, a, k]
                    for m in range(ns1):
                        acc += T[a, m] * Phi[k, m]
                    P[j, a, k] = acc
    # the change test: per joint, on the normalized innovation
    Pm = np.empty((J, ns1))
    S = np.empty(J)
    nu = np.empty(J)
    for j in range(J):
        m = slot[j]
        for a in range(ns1):
            Pm[j, a] = P[j, a, m]
        S[j] = Pm[j, m] + V[j]
        nu[j] = y[j] - z[j, m]
        if not S[j] > 0.0:
            return -1
    n_window = window.shape[0]
    jumps = 0
    if np.isfinite(nis_limit):
        for j in range(J):
            surprised[j] = surprised[j] + 1 if nu[j] * nu[j] / S[j] > nis_limit else 0
            window[counters[1], j] = nu[j] / math.sqrt(S[j])
        counters[1] = (counters[1] + 1) % n_window
        counters[0] = min(counters[0] + 1, n_window)
        for j in range(J):
            biased = False
            if counters[0] == n_window:
                mean = 0.0
                for r in range(n_window):
                    mean += window[r, j]
                mean /= n_window
                biased = n_window * mean * mean > nis_limit
            if surprised[j] >= 2 or biased:
                for a in range(ns1):
                    P[j, ns, a] = 0.0
                    P[j, a, ns] = 0.0
                P[j, ns, ns] = P0_dd[j]
                z[j, ns] = 0.0
                surprised[j] = 0
                jumps += 1
        if jumps:
            counters[0] = 0
            for j in range(J):
                m = slot[j]
                for a in range(ns1):
                    Pm[j, a] = P[j, a, m]
                S[j] = Pm[j, m] + V[j]
    # K = P C' / S; z += K nu; P -= K (P C')', symmetric
    finite = True
    for j in range(J):
        for a in range(ns1):
            z[j, a] += Pm[j, a] / S[j] * nu[j]
        for a in range(ns1):
            for k in range(a + 1):
                v = 0.5 * ((P[j, a, k] - Pm[j, a] / S[j] * Pm[j, k]) + (P[j, k, a] - Pm[j, k] / S[j] * Pm[j, a]))
                P[j, a, k] = v
                P[j, k, a] = v
                if not np.isfinite(v):
                    finite = False
        z[j, ns] = min(max(z[j, ns], -d_max[j]), d_max[j])
        for a in range(ns1):
            if not np.isfinite(z[j, a]):
                finite = False
        for a in range(ns):
            i = states[j, a]
            if i >= 0:
                x_out[i] = z[j, a]
    return jumps if finite else -1


# ----------------------------------------------------------------------------------------
# the steady-state filter
@njit(cache=True)
def implicit_euler_step(A, B, c, F, u, dt, z, out):
    """The mean's step of the steady-state filter: ``x+ = x + (I - dt A)^-1 dt f`` with
    ``f = A x + B u + c + F d`` at ``z = [x, d]`` (the linearly implicit Euler step of the
    linearization, exact in ``f`` at ``x``; ``d`` held). Written into ``out[:nx]``;
    False when ``I - dt A`` is singular.

    An equilibrium (``f = 0``) is a fixed point, as it is for the exact exponential, so
    the steady state the filter settles at is the model's own; the step is A-stable, so
    a stiff model (a chain under a stiff joint PD) stays stable at any ``dt``.
    """
    nx = A.shape[0]
    nd = F.shape[1]
    M = np.empty((nx, nx))
    r = np.empty(nx)
    for i in range(nx):
        acc = c[i]
        for j in range(nx):
            acc += A[i, j] * z[j]
            M[i, j] = -dt * A[i, j]
        M[i, i] += 1.0
        for j in range(B.shape[1]):
            acc += B[i, j] * u[j]
        for j in range(nd):
            acc += F[i, j] * z[nx + j]
        r[i] = dt * acc
    # Gaussian elimination with partial pivoting on M delta = r
    for k in range(nx):
        p = k
        for i in range(k + 1, nx):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if not abs(M[p, k]) > 0.0:
            return False
        if p != k:
            for j in range(nx):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            r[k], r[p] = r[p], r[k]
        for i in range(k + 1, nx):
            f = M[i, k] / M[k, k]
            if f != 0.0:
                for j in range(k + 1, nx):
                    M[i, j] -= f * M[k, j]
                r[i] -= f * r[k]
    for i in range(nx - 1, -1, -1):
        acc = r[i]
        for j in range(i + 1, nx):
            acc -= M[i, j] * out[j]
        out[i] = acc / M[i, i]
    for i in range(nx):
        out[i] += z[i]
    return True


@njit(cache=True)
def steady_step(A, B, c, F, u, dt, predict, z, gain, measured, y, d_max):
    """One step of the steady-state filter, in place: the mean predicted by
    :func:`implicit_euler_step` (when ``predict``), corrected by the constant ``gain``
    (``(nz, ny)``) with the innovation ``y - z[measured]``, the disturbance kept inside
    ``+-d_max``. Returns False (``z`` unchanged) when the step is singular or its result
    is not finite."""
    nz, nd = z.shape[0], d_max.shape[0]
    nx = nz - nd
    zn = np.empty(nz)
    if predict:
        if not implicit_euler_step(A, B, c, F, u, dt, z, zn):
            return False
    else:
        zn[:nx] = z[:nx]
    return _steady_correct(zn, z, gain, measured, y, d_max)


@njit(cache=True)
def _steady_correct(zn, z, gain, measured, y, d_max):
    """The correction of :func:`steady_step`: ``zn[:nx]`` holds the predicted state;
    ``d`` is carried from ``z``, both corrected and ``d`` clipped, and ``z`` overwritten
    (False and ``z`` unchanged when the result is not finite)."""
    nz, nd = z.shape[0], d_max.shape[0]
    nx = nz - nd
    ny = measured.shape[0]
    for j in range(nd):
        zn[nx + j] = z[nx + j]
    nu = np.empty(ny)
    for a in range(ny):
        nu[a] = y[a] - zn[measured[a]]
    finite = True
    for i in range(nz):
        acc = zn[i]
        for a in range(ny):
            acc += gain[i, a] * nu[a]
        zn[i] = acc
        finite = finite and np.isfinite(acc)
    if not finite:
        return False
    for j in range(nd):
        zn[nx + j] = min(max(zn[nx + j], -d_max[j]), d_max[j])
    z[:] = zn
    return True


@njit(cache=True)
def steady_update(A, B, c, scale, u, dt, z, gain, measured, y, d_max, x_out, d_out, saturated):
    """:func:`steady_step` with a prediction, for a model whose joint force enters as its
    input does, scaled (``F = B diag(scale)``, ``nd = nu``): ``B u + F d = B (u + scale d)``,
    so no force matrix is made. The estimate is written out: ``x_out`` (``(nx,)``) and
    ``d_out`` (``(nd,)``) copies of ``z``'s parts, ``saturated[j]`` whether ``d_j`` sits at
    its bound (``|d_j| >= d_max_j (1 - 1e-12)``, the test of
    :class:`~slmpc.estimation.kalman.Estimate`). Returns False (``z`` and the outputs
    unchanged) as :func:`steady_step` does."""
    nz, nd = z.shape[0], d_max.shape[0]
    nx = nz - nd
    v = np.empty(nd)
    for j in range(nd):
        v[j] = u[j] + scale[j] * z[nx + j]
    zn = np.empty(nz)
    if not implicit_euler_step(A, B, c, np.empty((nx, 0)), v, dt, z, zn):
        return False
    if not _steady_correct(zn, z, gain, measured, y, d_max):
        return False
    for i in range(nx):
        x_out[i] = z[i]
    for j in range(nd):
        d_out[j] = z[nx + j]
        saturated[j] = abs(z[nx + j]) >= d_max[j] * (1 - 1e-12)
    return True
