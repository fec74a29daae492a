"""The step QP with joint limits on the predicted states: a dense interior-point method.

:meth:`QPSolver.solve <slmpc.solvers.qp.QPSolver.solve>` comes here when the step problem
carries :class:`~slmpc.problem.limits.StateLimits`. The QP is condensed as the box QP is
(:func:`~slmpc.solvers.qp.condense`): per block the cost is ``1/2 z'P z + q'z + const``
of the segment inputs ``z``, and the predicted states are affine in them,
``x_k = f_k + G_k z`` (``CondensedQP.states``). Every bound becomes a row ``c'z >= d``:
the input bounds (always hard) and, for every bounded state ``i`` of a block and every
step ``k = 1 ... H`` (``x_0`` is measured), ``G_k,i z >= lo_i - f_k,i`` and
``-G_k,i z >= f_k,i - hi_i``.

- Hard limits (``limits="hard"``): the rows are constraints.
- Soft limits (``"soft"``): each state row gets a slack, ``c'z + s >= d``, ``s >= 0``,
  with ``rho * s`` added to the cost; at the optimum ``s`` is the row's violation, so the
  cost is the exact L1 penalty of :meth:`StateLimits.penalty
  <slmpc.problem.limits.StateLimits.penalty>` (the GA's). Always feasible.

Method: Mehrotra's predictor-corrector primal-dual interior point (Nocedal & Wright,
*Numerical Optimization*, 2nd ed., section 16.6), batched over the blocks
(under Coupled Torque each block's limits are its own joint's: the blocks stay
independent). The slacks and their multipliers are eliminated from each Newton system,
which is the ``n x n`` matrix ``P + C' E^-1 C`` (``E`` diagonal), so a slack costs one
row, never a variable; each block's objective is scaled to ``max|P| = 1`` and each row to
unit norm (its slack's cost scaled with it, which keeps the penalty). It stops when the
dual residual, the primal residual and the complementarity gap of every block are below
``eps`` times their scale (the solver's batched-backend tolerance, at least
``IPM_MIN_EPS``), usually in 10 to 30 iterations, with the exact multipliers. The
compiled kernel (``slmpc.solvers._ipm_kernels``, ``QPSolver(jit=None)``, the default)
runs the blocks one after the other and skips each row's zero tail; :func:`interior_point`
is its NumPy reference (``jit=False``).

A hard problem whose iterations do not converge is checked by a phase-1 solve (the least
total violation, the same method with every state row soft): when that is positive, no
plan keeps the limits and the status is ``"infeasible"`` (the controller falls back);
otherwise ``"max_iterations"``.

Why not OSQP: on these condensed problems with active state limits ADMM needed 3,000 to
12,000 iterations at ``eps = 1e-7`` (more than 50,000 for soft limits under Coupled
Torque), and its polishing failed on Fixed State (two-link arm, ``H = 20``, ``S = 4``).
An interior point has no warm start worth the name: the shifted plan only seeds ``z``.

``info["limit_multiplier"]`` is the largest multiplier of the state rows in the cost's
units: the penalty is exact when ``rho`` exceeds it (the soft problem caps it at ``rho``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..problem import LTVProblem
from ..problem.limits import StateLimits
from .base import SolveResult, Status
from .qp import CondensedQP, condense

#: iterations before a block counts as not converged (the solver's max_iter caps it too)
IPM_MAX_ITER = 100
#: tolerances are never asked tighter than this (rounding on the scaled problem)
IPM_MIN_EPS = 1e-10
#: fraction of the step to the boundary of the positive orthant
_TO_BOUNDARY = 0.995
#: a phase-1 total violation above this (in the states' units) is an infeasible problem
INFEASIBLE_VIOLATION = 1e-7
#: ``lo == hi`` inputs are widened by this share to keep an interior
_FIXED_WIDTH = 1e-9


def condensed_with_states(problem) -> CondensedQP:
    """The condensed QP of a step problem with its state map ``x_k = f_k + G_k z``.

    A :class:`~slmpc.problem.LinearProblem` by :func:`~slmpc.solvers.qp.condense`; an
    :class:`~slmpc.problem.LTVProblem` by its own condensing and the forward recursion
    ``G_{k+1} = A_k G_k + B_k E_seg(k)``, ``f_{k+1} = A_k f_k + c_k`` (one block).
    """
    if not isinstance(problem, LTVProblem):
        return condense(problem)
    P, q, const = problem.condense()
    H, S, nx, nu = problem.horizon, problem.segments, problem.nx, problem.nu
    G = np.zeros((H + 1, nx, S * nu))
    f = np.empty((H + 1, nx))
    f[0] = problem.x0[0]
    for k, s in enumerate(problem.seg):
        G[k + 1] = problem.As[k] @ G[k]
        G[k + 1, :, s * nu:(s + 1) * nu] += problem.Bs[k]
        f[k + 1] = problem.As[k] @ f[k] + problem.cs[k]
    lo, hi = np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S))
    return CondensedQP(P[None], q[None], np.array([const]), lo, hi, G[None], f[None])


@dataclass(frozen=True)
class LimitRows:
    """The rows ``C z (+ s) >= d`` of every block's QP, scaled to unit norm.

    Attributes
    ----------
    C : (J, m, n) array; d : (J, m) array
    soft : (J, m) bool array
        Rows with a slack.
    norm : (J, m) array
        Each row's norm before scaling (a row's multiplier in the original units is the
        scaled one divided by it).
    state : (J, m) bool array
        Rows of state limits (the rest: input bounds and placeholders).
    width : (J, m) int array
        Each row's columns up to its last non-zero (a state row of step ``k`` is zero in
        the segments that start at or after ``k``; the compiled kernel skips them).
    """

    C: np.ndarray
    d: np.ndarray
    soft: np.ndarray
    norm: np.ndarray
    state: np.ndarray
    width: np.ndarray


def limit_rows(cq: CondensedQP, limits: StateLimits, pad: np.ndarray) -> LimitRows:
    """The inequality rows of the step QPs (see the module docstring).

    Parameters
    ----------
    cq : CondensedQP
        With ``G (J, H + 1, ns, n)`` and ``x_free (J, H + 1, ns)``.
    limits : StateLimits
    pad : (J, n) bool array
        Padded inputs: no rows (their cost holds them at 0).

    Returns
    -------
    LimitRows
        Rows of states the other blocks bound but this one does not, and of infinite
        input bounds, are placeholders ``0 z >= -1`` (blocks share one row count).
    """
    J, H1, ns, n = cq.G.shape
    lo_f, hi_f = np.isfinite(limits.lo), np.isfinite(limits.hi)
    lo_i, hi_i = np.flatnonzero(lo_f.any(axis=0)), np.flatnonzero(hi_f.any(axis=0))
    G, f = cq.G[:, 1:], cq.x_free[:, 1:]  # steps 1..H
    # state rows: G_k,i z >= lo_i - f_k,i and -G_k,i z >= f_k,i - hi_i
    rows_lo = G[:, :, lo_i].reshape(J, -1, n)
    d_lo = (limits.lo[:, None, lo_i] - f[:, :, lo_i]).reshape(J, -1)
    real_lo = np.broadcast_to(lo_f[:, None, lo_i], (J, H1 - 1, lo_i.size)).reshape(J, -1)
    rows_hi = -G[:, :, hi_i].reshape(J, -1, n)
    d_hi = (f[:, :, hi_i] - limits.hi[:, None, hi_i]).reshape(J, -1)
    real_hi = np.broadcast_to(hi_f[:, None, hi_i], (J, H1 - 1, hi_i.size)).reshape(J, -1)
    # input rows: z >= lo, -z >= -hi; fixed inputs widened, to keep an interior
    width = np.where(cq.lo == cq.hi, _FIXED_WIDTH * (1.0 + np.abs(cq.lo)), 0.0)
    eye = np.broadcast_to(np.eye(n), (J, n, n))
    in_lo, in_hi = np.isfinite(cq.lo) & ~pad, np.isfinite(cq.hi) & ~pad
    C = np.concatenate([rows_lo, rows_hi, eye, -eye], axis=1)
    d = np.concatenate([d_lo, d_hi, cq.lo - width, -(cq.hi + width)], axis=1)
    real = np.concatenate([real_lo, real_hi, in_lo, in_hi], axis=1)
    state = np.zeros(real.shape, dtype=bool)
    state[:, :rows_lo.shape[1] + rows_hi.shape[1]] = True
    C = np.where(real[..., None], C, 0.0)
    d = np.where(real, d, -1.0)
    norm = np.linalg.norm(C, axis=2)
    norm = np.where(norm > 0.0, norm, 1.0)
    soft = state & real & (not limits.hard)
    nonzero = C != 0.0
    width = np.where(nonzero.any(axis=2), n - np.argmax(nonzero[..., ::-1], axis=2), 0)
    return LimitRows(C / norm[..., None], d / norm, soft, norm, state & real, width.astype(np.int64))


@dataclass
class InteriorPointResult:
    """Per block: the solution ``z (J, n)``, the rows' multipliers ``y (J, m)`` and slacks
    ``s (J, m)``, ``iterations (J,)`` and ``converged (J,)``."""

    z: np.ndarray
    y: np.ndarray
    s: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray


def interior_point(P, q, C, d, soft, cost, z0, eps: float = 1e-9, max_iter: int = IPM_MAX_ITER):
    """``J`` QPs ``min 1/2 z'P z + q'z + cost's``, ``C z + s >= d``, ``s >= 0`` (``s = 0`` on
    rows that are not ``soft``) at once, by Mehrotra's predictor-corrector.

    Parameters
    ----------
    P : (J, n, n) array
        Symmetric positive definite.
    q : (J, n) array
    C : (J, m, n) array; d : (J, m) array
    soft : (J, m) bool array
    cost : (J, m) array
        The slacks' cost (read on soft rows, ``> 0``).
    z0 : (J, n) array
        Start point (need not be feasible).
    eps : float
        Relative tolerance of the residuals and of the gap.
    max_iter : int

    Returns
    -------
    InteriorPointResult
    """
    J, m, n = C.shape
    sf = soft.astype(float)
    z = np.array(z0, dtype=float)
    CT = C.transpose(0, 2, 1)
    Cz = (C @ z[..., None])[..., 0]
    s = np.where(soft, np.maximum(d - Cz, 0.0) + 1.0, 0.0)
    w = np.maximum(Cz + s - d, 1.0)
    y = np.where(soft, np.minimum(1.0, 0.5 * cost), 1.0)
    v = np.where(soft, cost - y, 1.0)  # 1: a placeholder on hard rows, never read
    pairs = m + soft.sum(axis=1)
    iterations = np.zeros(J, dtype=np.int64)
    converged = np.zeros(J, dtype=bool)
    active = np.ones(J, dtype=bool)
    qmax = np.abs(q).max(axis=1)
    dmax = 1.0 + np.abs(d).max(axis=1)
    cmax = 1.0 + np.where(soft, cost, 0.0).max(axis=1)
    eye = np.eye(n)
    for it in range(max_iter + 1):
        Pz = (P @ z[..., None])[..., 0]
        r_d = Pz + q - (CT @ y[..., None])[..., 0]
        r_p = (C @ z[..., None])[..., 0] + s - d - w
        r_s = np.where(soft, cost - y - v, 0.0)
        gap = (y * w).sum(axis=1) + (sf * v * s).sum(axis=1)
        objective = 0.5 * np.einsum("jn,jn->j", z, Pz) + np.einsum("jn,jn->j", q, z) + (sf * cost * s).sum(axis=1)
        done = ((np.abs(r_d).max(axis=1) <= eps * (1.0 + np.maximum(qmax, np.abs(Pz).max(axis=1))))
                & (np.abs(r_p).max(axis=1) <= eps * dmax) & (np.abs(r_s).max(axis=1) <= eps * cmax)
                & (gap <= eps * (1.0 + np.abs(objective))))
        converged |= active & done
        active &= ~done
        if not active.any() or it == max_iter:
            break
        iterations[active] += 1
        mu = gap / pairs
        E_inv = 1.0 / (w / y + sf * s / v)
        K = P + (CT * E_inv[:, None, :]) @ C + 1e-13 * eye

        def direction(r_yw, r_vs):
            h = -r_p + sf * (r_vs + s * r_s) / v - r_yw / y
            dz = np.linalg.solve(K, (-r_d + (CT @ (E_inv * h)[..., None])[..., 0])[..., None])[..., 0]
            dy = E_inv * (h - (C @ dz[..., None])[..., 0])
            dw = -(r_yw + w * dy) / y
            dv = np.where(soft, r_s - dy, 0.0)
            ds = np.where(soft, -(r_vs + s * dv) / v, 0.0)
            return dz, dy, dw, ds, dv

        def longest(dw, dy, ds, dv):
            with np.errstate(divide="ignore", invalid="ignore"):
                ratios = [np.where(dx < 0.0, -x / dx, np.inf).min(axis=1) for x, dx in ((w, dw), (y, dy))]
                ratios += [np.where(soft & (dx < 0.0), -x / dx, np.inf).min(axis=1) for x, dx in ((s, ds), (v, dv))]
            return np.minimum.reduce(ratios)

        # predictor (affine scaling), then the corrector with Mehrotra's centering
        dz, dy, dw, ds, dv = direction(y * w, sf * v * s)
        a = np.minimum(1.0, longest(dw, dy, ds, dv))[:, None]
        mu_aff = (((w + a * dw) * (y + a * dy)).sum(axis=1) + (sf * (s + a * ds) * (v + a * dv)).sum(axis=1)) / pairs
        sigma = (np.clip(mu_aff / np.maximum(mu, 1e-300), 0.0, 1.0) ** 3)[:, None]
        dz, dy, dw, ds, dv = direction(y * w + dw * dy - sigma * mu[:, None],
                                       sf * (v * s + ds * dv - sigma * mu[:, None]))
        a = np.where(active, np.minimum(1.0, _TO_BOUNDARY * longest(dw, dy, ds, dv)), 0.0)[:, None]
        z, y, w = z + a * dz, y + a * dy, w + a * dw
        s, v = np.where(soft, s + a * ds, 0.0), np.where(soft, v + a * dv, 1.0)
    return InteriorPointResult(z, y, s, iterations, converged)


@lru_cache(maxsize=1)
def _kernels():
    """The compiled kernel (imported on first use: loading it takes a while)."""
    from . import _ipm_kernels

    return _ipm_kernels


def run_interior_point(P, q, rows: LimitRows, soft, cost, z0, eps: float, max_iter: int = IPM_MAX_ITER,
                       jit: bool = True) -> InteriorPointResult:
    """:func:`interior_point` on ``rows``, compiled (``jit``, the default: the kernel of
    ``slmpc.solvers._ipm_kernels``, which skips each row's zero tail) or by the NumPy
    reference."""
    if not jit:
        return interior_point(P, q, rows.C, rows.d, soft, cost, z0, eps, max_iter)
    out = _kernels().interior_point_blocks(np.ascontiguousarray(P), np.ascontiguousarray(q),
                                           np.ascontiguousarray(rows.C), np.ascontiguousarray(rows.d),
                                           np.ascontiguousarray(soft), np.ascontiguousarray(cost, dtype=float),
                                           rows.width, np.ascontiguousarray(z0, dtype=float), float(eps),
                                           int(max_iter))
    return InteriorPointResult(*out)


def least_violation(P, rows: LimitRows, z0, eps: float, jit: bool = True) -> np.ndarray:
    """``(J,)``: the least total violation of the state rows over plans inside the input
    bounds (phase 1 of a hard problem; ``P`` only regularizes, scaled far down)."""
    J, m, n = rows.C.shape
    cost = np.where(rows.state, rows.norm, 0.0)  # a slack in unit rows times the norm: the violation
    tiny = 1e-8 * P / np.maximum(np.abs(P).max(axis=(1, 2)), 1e-300)[:, None, None]
    run = run_interior_point(tiny, np.zeros((J, n)), rows, rows.state, cost, z0, eps, jit=jit)
    return (cost * run.s).sum(axis=1)


def solve_limited(solver, problem, warm, t0: float) -> SolveResult:
    """The step QP of ``problem`` (a Linear or LTV problem with ``state_limits``) for the
    :class:`~slmpc.solvers.qp.QPSolver` ``solver`` (its tolerances, as the batched
    backend's, and its iteration limit, capped at :data:`IPM_MAX_ITER`).

    Returns
    -------
    SolveResult
        ``cost``: the predicted cost with the limits' penalty (what the GA's rollout
        gives); ``x_pred (H + 1, nx)``; ``info`` holds ``backend`` (``"interior_point"``),
        ``limits`` (``"soft"``/``"hard"``), ``limit_violation`` (the largest predicted
        violation), ``limit_multiplier``, ``block_iterations``, ``block_costs``.
    """
    limits = problem.state_limits
    J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
    z0, _ = solver._start_point(problem, warm)
    cq = condensed_with_states(problem)
    info: dict = {"backend": "interior_point", "limits": "hard" if limits.hard else "soft"}
    z0 = np.clip(z0, cq.lo, cq.hi)
    if not all(np.all(np.isfinite(a)) for a in (cq.P, cq.q, cq.G, cq.x_free)):
        return solver._failed(problem, z0, "solver_failed", "the condensed QP holds non-finite values", t0, info)
    pad = np.tile(problem.index.inputs < 0, (1, S)) if not isinstance(problem, LTVProblem) else \
        np.zeros_like(z0, dtype=bool)
    rows = limit_rows(cq, limits, pad)
    # independent blocks: scaling each one's objective keeps its minimizer and gives every
    # block the same weight in the relative tolerances (as the box QP does)
    scale = 1.0 / np.maximum(np.abs(cq.P).max(axis=(1, 2)), 1e-300)
    eps = max(IPM_MIN_EPS, solver.tolerances("batched")[1], solver.tolerances("batched")[0])
    cost = limits.weight * rows.norm * scale[:, None]
    jit = solver._use_jit()
    info["jit"] = jit
    run = run_interior_point(cq.P * scale[:, None, None], cq.q * scale[:, None], rows, rows.soft, cost, z0, eps,
                             min(solver.max_iter, IPM_MAX_ITER), jit)
    multiplier = np.where(rows.state, run.y / (rows.norm * scale[:, None]), 0.0)
    iterations = int(run.iterations.max())
    info.update(block_iterations=run.iterations, limit_multiplier=float(multiplier.max(initial=0.0)))
    kind = "hard" if limits.hard else "soft (exact L1 penalty)"
    message = (f"interior point on {J} block(s) of {S * nb} variables, {int(rows.state.sum())} {kind} state-limit "
               f"rows: ")
    if not run.converged.all():
        bad = np.flatnonzero(~run.converged)
        status = Status.MAX_ITERATIONS
        if limits.hard:
            violation = least_violation(cq.P, rows, z0, eps, jit)
            info["least_violation"] = violation
            if np.any(violation[bad] > INFEASIBLE_VIOLATION):
                status = Status.INFEASIBLE
                bad = bad[violation[bad] > INFEASIBLE_VIOLATION]
        detail = ("no plan keeps the limits" if status is Status.INFEASIBLE else
                  f"not converged in {iterations} iterations")
        return solver._failed(problem, z0, status, f"{message}{status} in block(s) {bad.tolist()} ({detail})", t0,
                              info, iterations)
    z = np.clip(run.z, cq.lo, cq.hi)
    X = cq.states(z)  # (H + 1, J, ns)
    costs = cq.objective(z) + limits.penalty(X)
    info["block_costs"] = costs
    info["limit_violation"] = float(limits.violation(X[1:]).max(initial=0.0))
    Ub = z.reshape(J, S, nb)
    return SolveResult(u=problem.to_full(Ub), cost=float(costs.sum()), status=Status.SOLVED,
                       message=f"{message}solved in {iterations} iterations", iterations=iterations,
                       evaluations=0, solve_time=time.perf_counter() - t0,
                       x_pred=problem.index.scatter_state(X, problem.nx), blocks=Ub, info=info)


__all__ = ["IPM_MAX_ITER", "InteriorPointResult", "LimitRows", "condensed_with_states", "interior_point",
           "least_violation", "limit_rows", "run_interior_point", "solve_limited"]
