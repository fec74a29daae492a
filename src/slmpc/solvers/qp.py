"""The exact solver of a linearized step: a convex QP in the segment inputs.

With a linear(ized) model, the quadratic cost of eq. (3.7) and box bounds on the
input, the step problem ``slmpc.solvers.problem.LinearProblem`` is a convex QP.
Condensing eliminates the states: for each block, with ``z = vec(U)`` the ``S * nb``
segment inputs (row-major, ``z[s * nb + i] = U[s, i]``),

    x_k = A^k x0 + sum_{j<k} A^j c + G_k z,
    G_k[:, s] = sum_{i < k, seg(i) = s} A^(k-1-i) B,

so the cost is ``1/2 z'P z + q'z + const`` with

    P = 2 (sum_{k=1}^{H-1} G_k' Q G_k + G_H' Q_f G_H + blockdiag_s(n_s R)),
    q = 2 (sum_{k=1}^{H-1} G_k' Q f_k + G_H' Q_f f_H - [n_s R u_ref]_s),

``f_k`` the free response minus the goal and ``n_s`` the steps of segment ``s``.
``P`` is positive definite whenever ``R`` is (every segment has at least one step).

Backends:

- ``"osqp"``: one OSQP problem (``osqp`` 1.x) with the blocks' Hessians on the
  diagonal, set up once per problem size and then updated (``Px``, ``q``, ``l``, ``u``)
  and warm-started each step. The fallback: ``"auto"`` and ``"daqp"`` hand it a step
  they failed.
- ``"batched"``: every block's box QP at once by projected Newton (a Newton step on
  the variables not held at a bound, Armijo backtracking along the projection arc;
  exact once the active set is found, usually in a few iterations), with a primal
  active-set method taking over where projected Newton stalls (see :func:`~slmpc.solvers.qp.box_qp`).
  Compiled with Numba (one fused kernel per step: condense, solve, roll out); the
  vectorized NumPy version (``jit=False``) is its independent second implementation.
  What ``"auto"`` runs, for one block (Fixed State, Taylor) and several (Coupled
  Torque): the fastest correct solver of every warm-started class of step QPs in
  ``benchmarks/bench_qp_backends.py`` (against OSQP, DAQP, PIQP and ProxQP).
- ``"daqp"``: DAQP's dual active-set method on each block (the ``qp`` extra;
  ``slmpc.solvers._dense_backends``), set up once per problem size, then updated and
  hot-started from its last active set; OSQP solves the step when DAQP fails. The
  fastest where every step starts cold (``warm_start=False``) on one block with many
  active bounds (the 70 variables of a 7-joint chain: 2.1 to 2.3 times batched's speed);
  about half as fast as batched when warm-started.

With every bound infinite the QP is solved in closed form (``P z = -q``, batched).

Condensing squares the conditioning of the horizon's sensitivities: with an unstable
``A`` and a long horizon (``H`` of a few hundred steps) ``P`` becomes ill-conditioned
and the solution loses digits (about ``1e-5`` relative on the LQR test at ``H = 160``
for a spectral radius of 1.07).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .._validate import checked_keywords, positive_float, positive_int
from ..errors import ArgumentTypeError, ShapeError, unknown_option
from ..problem import LinearProblem, LTVProblem, segment_of_step
from ..problem.chain_coupling import SemiImplicitStep
from .base import Capabilities, SolveResult, Solver, Status
from .cooperative import _STALL, CooperativeResult, block_variables, cooperate, double_integrator_blocks, full_plan

BACKENDS = ("auto", "osqp", "batched", "daqp")
#: OSQP's infinity; bounds beyond it are clipped
OSQP_INFTY = 1e30
#: default (eps_abs, eps_rel) per backend
_DEFAULT_EPS = {"osqp": (1e-7, 1e-7), "batched": (1e-9, 1e-10)}
_BATCHED_STATUS = {0: Status.SOLVED, 1: Status.MAX_ITERATIONS, 2: Status.SOLVER_FAILED, 3: Status.SOLVER_FAILED}
_ARMIJO = 1e-4
_MAX_HALVINGS = 30
#: projected Newton iterations before the active-set method takes over
NEWTON_ITERS = 25


# ----------------------------------------------------------------------------------------
# condensing
@dataclass(frozen=True)
class CondensedQP:
    """The condensed QP of every block: ``cost_j(z) = 1/2 z'P_j z + q_j'z + const_j``.

    Attributes
    ----------
    P : (J, n, n) array
        Symmetric positive definite Hessians, ``n = S * nb``.
    q : (J, n) array
    const : (J,) array
    lo, hi : (J, n) arrays
        Bounds of ``z`` (the input bounds repeated over segments).
    G : (J, H + 1, ns, n) array
        State sensitivities ``dx_k / dz``.
    x_free : (J, H + 1, ns) array
        Free response (``z = 0``).
    """

    P: np.ndarray
    q: np.ndarray
    const: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    G: np.ndarray | None = None
    x_free: np.ndarray | None = None

    def objective(self, z: np.ndarray) -> np.ndarray:
        """``(J, n)`` -> ``(J,)`` costs."""
        return 0.5 * np.einsum("jn,jnm,jm->j", z, self.P, z) + np.einsum("jn,jn->j", self.q, z) + self.const

    def states(self, z: np.ndarray) -> np.ndarray:
        """``(J, n)`` -> predicted block states ``(H + 1, J, ns)``."""
        X = self.x_free + np.einsum("jkan,jn->jka", self.G, z)
        return X.transpose(1, 0, 2)


@lru_cache(maxsize=32)
def segment_layout(horizon: int, segments: int):
    """Index arrays of the segment structure.

    Returns
    -------
    seg : (H,) int array
        Segment of each step.
    counts : (S,) int array
        Steps per segment.
    upper, lower : (H + 1, S) int arrays
        ``G_k[:, s] = C[upper[k, s]] - C[lower[k, s]]`` with ``C_m = sum_{j<m} A^j B``.
    """
    seg = segment_of_step(horizon, segments)
    counts = np.bincount(seg, minlength=segments)
    first = np.searchsorted(seg, np.arange(segments), side="left")
    end = first + counts
    k = np.arange(horizon + 1)[:, None]
    upper = np.maximum(k - first[None, :], 0)
    lower = np.maximum(k - end[None, :], 0)
    for arr in (seg, counts, upper, lower):
        arr.setflags(write=False)
    return seg, counts, upper, lower


def matrix_powers(A: np.ndarray, n: int) -> np.ndarray:
    """``A^0 ... A^n`` of stacked matrices by doubling: ``(J, m, m)`` -> ``(n + 1, J, m, m)``."""
    out = np.empty((n + 1,) + A.shape)
    out[0] = np.eye(A.shape[-1])
    if n >= 1:
        out[1] = A
    known = 2
    while known <= n:
        power = out[known - 1] @ A  # A^known
        m = min(known, n + 1 - known)
        out[known : known + m] = out[:m] @ power
        known += m
    return out


def condense(problem: LinearProblem, keep_states: bool = True) -> CondensedQP:
    """The condensed QP of ``problem``, vectorized over blocks (see the module docstring).

    Parameters
    ----------
    problem : LinearProblem
    keep_states : bool
        Keep ``G`` and the free response (for predicted states).

    Returns
    -------
    CondensedQP
    """
    Ad, Bd, cd = problem.model.Ad, problem.model.Bd, problem.model.cd
    J, ns, nb = Bd.shape
    H, S = problem.horizon, problem.segments
    n = S * nb
    _, counts, upper, lower = segment_layout(H, S)
    powers = matrix_powers(Ad, H)  # (H+1, J, ns, ns)
    cum_B = np.zeros((J, H + 1, ns, nb))
    cum_B[:, 1:] = np.cumsum(powers[:H] @ Bd, axis=0).transpose(1, 0, 2, 3)
    # G[j, k, :, s, :] = C[upper[k, s]] - C[lower[k, s]]
    G = (cum_B[:, upper] - cum_B[:, lower]).transpose(0, 1, 3, 2, 4).reshape(J, H + 1, ns, n)
    cum_c = np.zeros((H + 1, J, ns))
    cum_c[1:] = np.cumsum(np.einsum("kjab,jb->kja", powers[:H], cd), axis=0)
    x_free = (np.einsum("kjab,jb->kja", powers, problem.x0) + cum_c).transpose(1, 0, 2)  # (J, H+1, ns)
    f = x_free - problem.x_refs  # (J, H+1, ns); a fixed goal broadcasts
    # weights per step: Q for k < H, Q_f at k = H
    WG = np.concatenate([problem.Q[:, None] @ G[:, 1:H], problem.Q_f[:, None] @ G[:, H:]], axis=1)  # (J, H, ns, n)
    Wf = np.concatenate([np.einsum("jab,jkb->jka", problem.Q, f[:, :H]),
                         np.einsum("jab,jb->ja", problem.Q_f, f[:, H])[:, None]], axis=1)  # (J, H+1, ns)
    G1 = G[:, 1:].reshape(J, H * ns, n)
    P = 2.0 * (G1.transpose(0, 2, 1) @ WG.reshape(J, H * ns, n))
    q = 2.0 * np.einsum("jrn,jr->jn", G1, Wf[:, 1:].reshape(J, H * ns))
    u_refs = problem.u_refs  # (J, 1 or H, nb)
    Rur = np.einsum("jab,jkb->jka", problem.R, u_refs)
    Pv = P.reshape(J, S, nb, S, nb)
    diag = np.arange(S)
    Pv[:, diag, :, diag, :] += 2.0 * counts[:, None, None, None] * problem.R[None]
    if u_refs.shape[1] == 1:
        q.reshape(J, S, nb)[...] -= 2.0 * counts[None, :, None] * Rur
        input_const = H * np.einsum("jka,jka->j", u_refs, Rur)
    else:  # each segment's sum of its steps' R u_ref_k
        seg = segment_of_step(H, S)
        np.add.at(q.reshape(J, S, nb), (slice(None), seg), -2.0 * Rur)
        input_const = np.einsum("jka,jka->j", u_refs, Rur)
    const = np.einsum("jka,jka->j", f, Wf) + input_const
    P = 0.5 * (P + P.transpose(0, 2, 1))
    lo = np.tile(problem.lo, (1, S))
    hi = np.tile(problem.hi, (1, S))
    if keep_states:
        return CondensedQP(P, q, const, lo, hi, G, x_free)
    return CondensedQP(P, q, const, lo, hi)


# ----------------------------------------------------------------------------------------
# box QP, NumPy
def box_qp(P, q, lo, hi, z0, eps_abs: float = 1e-9, eps_rel: float = 1e-10, max_iter: int = 200):
    """``J`` box QPs ``min 1/2 z'P z + q'z, lo <= z <= hi`` at once (NumPy reference of
    the batched backend; the compiled kernel runs the same method block by block).

    Projected Newton first: each iteration takes the Newton step on the variables not
    held at a bound by an outward gradient (the others stay put) and backtracks along
    the projection arc ``clip(z + alpha d)`` until the Armijo condition holds; it changes
    many bounds per iteration. A block whose line search stalls (ill-conditioned ``P``)
    or that runs ``NEWTON_ITERS`` iterations switches to a primal active-set method
    from its current point: minimize over the variables outside the working set, step
    to the first bound met (it joins the set), and at a minimizer release the working
    variables whose multiplier has the wrong sign. That method terminates finitely.

    One function of about 115 lines on purpose: it is the NumPy reference that the
    compiled kernel is tested against, and reads best as the method written out in
    one place, both phases vectorized across blocks with the same masks.

    Parameters
    ----------
    P : (J, n, n) array
        Symmetric positive definite Hessians.
    q, lo, hi, z0 : (J, n) arrays
        Gradients, bounds (``+-inf`` allowed) and start points.
    eps_abs, eps_rel : float
        Stop a block when its projected gradient ``r`` (``g_i`` on free variables, its
        inward part at a bound) satisfies ``max|r| <= eps_abs + eps_rel max(|Pz|, |q|)``
        (OSQP's dual residual test; the bounds hold exactly), or when the active-set
        method reaches a minimizer whose multipliers all have the right sign.
    max_iter : int

    Returns
    -------
    z : (J, n) array
    iterations : (J,) int array
    status : (J,) int array
        0 solved, 1 iteration limit.
    residual : (J,) array
        The final ``max|r|``.
    """
    J, n = q.shape
    z = np.clip(z0, lo, hi)
    iterations = np.zeros(J, dtype=np.int64)
    status = np.ones(J, dtype=np.int64)
    active = np.ones(J, dtype=bool)
    newton = np.ones(J, dtype=bool)  # phase: projected Newton, else active set
    state = np.zeros((J, n), dtype=np.int64)  # working set: 0 free, -1 at lo, +1 at hi
    at_minimizer = np.zeros(J, dtype=bool)
    residual = np.zeros(J)
    qmax = np.abs(q).max(axis=1)
    eye = np.eye(n)
    rows = np.arange(J)

    def enter_active_set(which, g):
        state[which] = np.where((lo == hi) | ((z <= lo) & (g > 0)), -1, np.where((z >= hi) & (g < 0), 1, 0))[which]
        at_minimizer[which] = False
        newton[which] = False

    while True:
        Pz = np.einsum("jnm,jm->jn", P, z)
        g = Pz + q
        r = np.where(z <= lo, np.minimum(g, 0.0), g)
        r = np.where(z >= hi, np.maximum(r, 0.0), r)
        res = np.abs(r).max(axis=1)
        residual = np.where(active, res, residual)
        tol = eps_abs + eps_rel * np.maximum(np.abs(Pz).max(axis=1), qmax)
        done = active & (res <= tol)
        status[done] = 0
        active &= ~done & (iterations < max_iter)
        enter_active_set(active & newton & (iterations >= NEWTON_ITERS), g)
        # active-set blocks at a minimizer release wrong-sign multipliers, or are optimal
        at_min = active & ~newton & at_minimizer
        release = at_min[:, None] & (state != 0) & (lo < hi) & (state * g > tol[:, None])
        state[release] = 0
        optimal = at_min & ~release.any(axis=1)
        status[optimal] = 0
        active &= ~optimal
        if not active.any():
            break
        iterations[active] += 1
        fixed = np.where(newton[:, None], ((z <= lo) & (g > 0)) | ((z >= hi) & (g < 0)), state != 0)
        free = ~fixed
        M = np.where(free[:, :, None] & free[:, None, :], P, 0.0) + eye * fixed[:, :, None]
        d = np.linalg.solve(M, np.where(free, -g, 0.0)[..., None])[..., 0]
        d[~active] = 0.0
        z_new = z.copy()
        # projected Newton blocks: backtracking along the projection arc
        pending = active & newton
        alpha = np.ones(J)
        for _ in range(_MAX_HALVINGS):
            if not pending.any():
                break
            zt = np.clip(z + alpha[:, None] * d, lo, hi)
            delta = zt - z
            gdelta = np.einsum("jn,jn->j", g, delta)
            decrease = gdelta + 0.5 * np.einsum("jn,jnm,jm->j", delta, P, delta)
            ok = pending & (gdelta < 0) & (decrease <= _ARMIJO * gdelta)
            z_new[ok] = zt[ok]
            pending &= ~ok
            alpha = np.where(pending, 0.5 * alpha, alpha)
        enter_active_set(pending, g)  # a stalled line search: no move, switch method
        # active-set blocks: step to the first bound met
        step = active & ~newton & ~pending
        if step.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                t_lo = np.where(free & (d < 0) & np.isfinite(lo), (lo - z) / d, np.inf)
                t_hi = np.where(free & (d > 0) & np.isfinite(hi), (hi - z) / d, np.inf)
            t = np.minimum(t_lo, t_hi)
            block = t.argmin(axis=1)
            t_min = t[rows, block]
            hit = step & (t_min < 1.0)
            z_step = np.clip(z + np.clip(t_min, 0.0, 1.0)[:, None] * d, lo, hi)
            side = np.where(t_lo[rows, block] <= t_hi[rows, block], -1, 1)
            jj, bb = rows[hit], block[hit]
            z_step[jj, bb] = np.where(side[hit] < 0, lo[jj, bb], hi[jj, bb])
            state[jj, bb] = side[hit]
            z_new[step] = z_step[step]
            at_minimizer[step] = ~hit[step]
        z = z_new
    return z, iterations, status, residual


# ----------------------------------------------------------------------------------------
#: "no warm plan" / "no joint Hessians given" for the cooperative kernels
_NO_PLAN = np.zeros(0)
_NO_BLOCKS = np.zeros((0, 0, 0))
_NO_COORDINATES = np.zeros((0, 0))


@lru_cache(maxsize=1)
def _kernels():
    """The compiled kernels (imported on first use: loading them takes a while)."""
    from . import _qp_kernels

    return _qp_kernels


def _batched_outcome(block_iterations, codes, n, worst=None, iterations=None):
    """``(iterations, status, success, message)`` of a batched solve; ``worst`` and
    ``iterations``, the largest code and iteration count, when the kernel gave them."""
    worst = int(codes.max()) if worst is None else worst
    status = _BATCHED_STATUS[worst]
    message = f"projected Newton on {len(codes)} block(s) of {n} variables: {status}"
    if worst:
        message += f" in block(s) {np.flatnonzero(codes == worst).tolist()}"
    if worst == 3:
        message += " (the condensed QP holds non-finite values)"
    return (int(block_iterations.max()) if iterations is None else iterations), status, worst == 0, message


#: OSQP's status strings -> slmpc's statuses (anything else: solver_failed); the raw
#: string is kept in the message
_OSQP_STATUS = {"maximum iterations reached": Status.MAX_ITERATIONS,
                "primal infeasible": Status.INFEASIBLE, "primal infeasible inaccurate": Status.INFEASIBLE,
                "dual infeasible": Status.INFEASIBLE, "dual infeasible inaccurate": Status.INFEASIBLE}


def _triu_pattern(n: int, blocks: int):
    """CSC pattern of ``blocks`` dense upper-triangular ``n x n`` diagonal blocks.

    Returns the within-block ``(rows, cols)`` of each stored entry in column order, and
    the global ``indices`` and ``indptr``.
    """
    cols = np.repeat(np.arange(n), np.arange(1, n + 1))
    rows = np.concatenate([np.arange(c + 1) for c in range(n)])
    indices = (rows[None, :] + n * np.arange(blocks)[:, None]).ravel()
    per_col = np.tile(np.arange(1, n + 1), blocks)
    indptr = np.concatenate([[0], np.cumsum(per_col)])
    return rows, cols, indices.astype(np.int64), indptr.astype(np.int64)


class QPSolver(Solver):
    """Exact solver of a ``slmpc.solvers.problem.LinearProblem`` (a convex QP).

    Parameters
    ----------
    eps_abs, eps_rel : float, optional
        Absolute and relative tolerances of the dual residual (OSQP's, and the batched
        solver's projected-gradient test, see :func:`~slmpc.solvers.qp.box_qp`). Default ``1e-7, 1e-7``
        for OSQP and ``1e-9, 1e-10`` for the batched solver, whose Newton steps reach
        rounding level at no extra cost once the active set is found. OSQP (ADMM) meets
        its tolerance but can sit a fraction of a percent above the optimum in cost on
        ill-conditioned Fixed State problems; the batched solver is exact to rounding.
    max_iter : int
        Iteration limit (OSQP iterations, or batched-solver iterations per block).
    warm_start : bool
        Start from the previous (shifted) solution; off, every solve starts cold.
    backend : str
        ``"auto"`` (batched, and OSQP for a step it fails), ``"osqp"``, ``"batched"`` or
        ``"daqp"`` (the ``qp`` extra). DAQP takes ``eps_abs`` as its primal tolerance
        (its stationarity is exact on its working set).
    polish : bool
        OSQP solution polishing. Off by default: osqp 1.x prints "Polishing not
        needed" on every solve without active bounds, whatever ``verbose`` says
        (osqp/osqp#785). Polishing makes OSQP's solution exact once its active set
        is right.
    jit : bool or None
        Batched backend compiled with Numba (``None``, the default, or ``True``), or
        the vectorized NumPy implementation (``False``: slower, an independent
        second implementation for cross-checks).

    Notes
    -----
    The cold start (no warm start, or ``warm_start=False``) is the goal's equilibrium
    input on every segment, clipped to the bounds. For OSQP, ``warm_start=False`` also
    turns off OSQP's own reuse of the previous solution.

    A solve that does not reach its tolerance returns ``success=False`` and the
    solver's status (OSQP's status string, or ``"max_iterations"`` /
    ``"solver_failed"``), with a finite ``u`` inside the bounds; the MPC then falls back.
    """

    name = "qp"
    capabilities = Capabilities(nonlinear=False, parallel_blocks=True, anytime=False, exact=True,
                                coupling_iterations=True)

    @checked_keywords
    def __init__(self, eps_abs: float | None = None, eps_rel: float | None = None, max_iter: int = 10000,
                 warm_start: bool = True, backend: str = "auto", polish: bool = False, jit: bool | None = None):
        self.eps_abs = None if eps_abs is None else positive_float(eps_abs, "eps_abs")
        self.eps_rel = None if eps_rel is None else positive_float(eps_rel, "eps_rel", allow_zero=True)
        self.max_iter = positive_int(max_iter, "max_iter")
        for value, label in ((warm_start, "warm_start"), (polish, "polish")):
            if not isinstance(value, (bool, np.bool_)):
                raise ArgumentTypeError(f"{label} must be a bool, got {type(value).__name__} {value!r}")
        if jit is not None and not isinstance(jit, (bool, np.bool_)):
            raise ArgumentTypeError(f"jit must be a bool or None, got {type(jit).__name__} {jit!r}")
        if not isinstance(backend, str) or backend not in BACKENDS:
            raise unknown_option("QP backend", backend, BACKENDS)
        if backend == "daqp":
            from .._optional import require

            require("daqp", 'QPSolver(backend="daqp")')
        self.warm_start = bool(warm_start)
        self.polish = bool(polish)
        self.backend = backend
        self.jit = jit
        self.reset()

    def setup(self, ocp) -> None:
        """Keep the description; refuse a problem whose condensed QPs cannot fit in memory
        (:func:`slmpc.limits.check_solver`)."""
        from ..limits import check_solver

        check_solver(self, ocp)
        super().setup(ocp)

    def reset(self) -> None:
        """Drop the OSQP and DAQP workspaces (the next solve sets them up again)."""
        self._osqp = None
        self._daqp = None
        self._osqp_key: tuple | None = None
        self._pattern = None
        # iterated Coupled Torque's (block index, (S, nu), var, mask)
        self._coupled_layout: tuple | None = None

    # ------------------------------------------------------------------------------------
    def backend_for(self, problem: LinearProblem) -> str:
        """The backend that solves ``problem`` first: ``"osqp"``, ``"batched"`` or ``"daqp"``."""
        return "batched" if self.backend == "auto" else self.backend

    def tolerances(self, backend: str) -> tuple[float, float]:
        """``(eps_abs, eps_rel)`` that ``backend`` runs with."""
        default = _DEFAULT_EPS["osqp" if backend == "osqp" else "batched"]
        return (default[0] if self.eps_abs is None else self.eps_abs,
                default[1] if self.eps_rel is None else self.eps_rel)

    def _use_jit(self) -> bool:
        return self.jit is not False

    @checked_keywords
    def solve(self, problem: LinearProblem, warm=None, budget: float | None = None, u_start=None) -> SolveResult:
        """Solve the step's QP.

        Parameters
        ----------
        problem : LinearProblem
        warm : (J, S, nb) array, optional
            Warm start (the previous solution, shifted); used when ``warm_start``.
        budget, u_start : optional
            Unused (the QP is not an anytime solver; interface of every solver).

        Returns
        -------
        SolveResult
            ``u (S, nu)``, ``cost`` (the predicted cost of ``u``), ``x_pred (H + 1, nx)``,
            ``blocks (J, S, nb)``; ``info`` holds ``backend``, ``residual`` (the dual
            residual: projected gradient, or OSQP's), ``block_iterations``, ``block_costs``
            and ``block_hessians`` (``(J, S nb, S nb)``, each block's condensed Hessian).
            A problem with ``state_limits`` is solved by the interior point of
            :mod:`slmpc.solvers.constrained` (rows on its predicted states), whatever the backend.
        """
        t0 = time.perf_counter()
        if isinstance(problem, (LinearProblem, LTVProblem)) and problem.state_limits is not None:
            from .constrained import solve_limited

            return solve_limited(self, problem, warm, t0)
        if isinstance(problem, LTVProblem):
            return self._solve_ltv(problem, warm, t0)
        if not isinstance(problem, LinearProblem):
            raise ArgumentTypeError(
                f"the QP solver needs a LinearProblem (a linearized model), got {type(problem).__name__}; "
                "with linearization='none' use solver='ga'"
            )
        z0, cold = self._start_point(problem, warm)
        backend = self.backend_for(problem)
        use_jit = self._use_jit()
        if backend == "batched" and use_jit:
            result = self._solve_jit(problem, z0, t0)
        else:
            result = self._solve_stepwise(problem, z0, cold, backend, use_jit, t0)
        if self.backend == "auto" and not result.success:
            result = self._fall_back_to_osqp(problem, z0, cold, use_jit, t0, result)
        if problem.coupled is not None and problem.iterations > 0:
            if not result.success or not np.all(np.isfinite(result.u)):
                # the frozen blocks failed (an unstable block at torque level): the iterations
                # only need a feasible start, the warm start or the goal's input
                start = problem.to_full(np.clip(z0, np.tile(problem.lo, (1, problem.segments)),
                                                np.tile(problem.hi, (1, problem.segments)))
                                        .reshape(problem.n_blocks, problem.segments, problem.block_inputs))
                result = SolveResult(u=start, cost=float("nan"), status=Status.SOLVED,
                                     message=f"frozen coupling failed ({result.status}: {result.message}); "
                                             "iterating from the warm start", info=result.info)
            result = self._cooperate(problem, result, t0, None if cold else z0)
        return result

    def _fall_back_to_osqp(self, problem, z0, cold, use_jit, t0, failed: SolveResult) -> SolveResult:
        """OSQP on a step the batched solver failed (``info["fallback"]``, both messages)."""
        result = self._solve_stepwise(problem, z0, cold, "osqp", use_jit, t0)
        result.info["fallback"] = "osqp"
        result.message = f"batched: {failed.status} ({failed.message}); {result.message}"
        return result

    def _cooperate(self, problem: LinearProblem, frozen: SolveResult, t0: float, warm=None) -> SolveResult:
        """Iterated Coupled Torque: lower the coupled cost from the frozen-coupling plan,
        or from the last step's plan shifted (``warm``, block layout ``(J, S nb)``) when
        that is lower on the coupled cost, so that iterations add up over the steps
        (:mod:`slmpc.solvers.cooperative`); the result's cost and prediction are the
        coupled model's, ``info["coupling"]`` the costs and steps of the iterations."""
        full = problem.coupled
        m = full.model
        # coupling_model="semi_implicit": the chain's model applied where the compiled path takes it
        coupled = (m.Ad if m.applied is None or full.state_limits is not None else m.applied, m.Bd, m.cd, full.x0,
                   full.x_refs, full.u_refs, full.Q, full.R, full.Q_f, full.lo, full.hi)
        return self._cooperate_on(coupled, problem.index, full.horizon, problem.segments, problem.iterations, frozen,
                                  t0, warm, full, problem.coordinates)

    def _cooperate_on(self, coupled: tuple, index, horizon: int, S: int, iterations: int, frozen: SolveResult,
                      t0: float, warm=None, full: LinearProblem | None = None,
                      coordinates: np.ndarray | None = None) -> SolveResult:
        """:meth:`_cooperate` on the coupled problem's arrays ``(Ad, Bd, cd, x0, x_refs,
        u_refs, Q, R, Q_f, lo, hi)`` (one block) and the frozen step's block layout
        ``index``; ``full``, the coupled problem itself, for the NumPy path (``jit=False``)
        and its state limits (``None``: the compiled path, which needs neither).

        Each joint's best response takes the coupled cost's gradient and the Hessian of
        its own frozen-coupling block (``frozen.info["block_hessians"]``; the coupled
        Hessian's own blocks where those are missing or not finite). Compiled and
        without state limits, the iterations run on the coupled model itself
        (``_qp_kernels.cooperate_model``: adjoint passes, the coupled problem never
        condensed); otherwise on its condensed Hessian (``cooperate_blocks``, or
        :func:`~slmpc.solvers.cooperative.cooperate` in NumPy), the same iterates.
        ``coordinates``: the input coordinates of ``coupling_coordinates="mass"``
        (:meth:`OCP.coordinates <slmpc.problem.ocp.OCP.coordinates>`), or ``None``.
        Under ``coupling_model="semi_implicit"`` the direct step hands on the chain's
        applied model (a :class:`~slmpc.problem.chain_coupling.SemiImplicitStep` for
        ``Ad``): compiled, the iterations pass over it in ``O(N)`` a step
        (``_qp_kernels.cooperate_chain``); otherwise over the same model formed."""
        Ad, Bd, cd, x0, x_refs, u_refs, Q, R, Q_f, full_lo, full_hi = coupled
        applied = isinstance(Ad, SemiImplicitStep)  # coupling_model="semi_implicit", applied
        semi = applied or (full is not None and full.model.method == "semi_implicit")  # or formed
        step_model = Ad if applied else None
        nu = R.shape[2]
        seg = segment_layout(horizon, S)[0]
        jit = self._use_jit() or full is None
        layout = self._coupled_layout
        bounds = (full_lo[0].tobytes(), full_hi[0].tobytes())
        if layout is None or layout[0] is not index or layout[1] != (S, nu) or layout[6] != bounds:
            # the joints' variables and the plan's bounds: made once per layout and bounds
            var, mask = block_variables(index, S, nu)
            lo, hi = np.tile(full_lo[0], S), np.tile(full_hi[0], S)
            layout = self._coupled_layout = (index, (S, nu), var, mask, var[mask], mask.reshape(-1), bounds, lo, hi)
        var, mask, lo, hi = layout[2], layout[3], layout[7], layout[8]
        eps = self.tolerances("batched")
        blocks = frozen.info.get("block_hessians")
        if not (isinstance(blocks, np.ndarray) and blocks.shape == (var.shape[0], var.shape[1], var.shape[1])
                and math.isfinite(blocks.sum())):
            blocks = None  # a failed frozen solve: the coupled Hessian's own blocks
        else:
            blocks = np.ascontiguousarray(blocks, dtype=float)
        start, started = frozen.u.reshape(-1), "frozen"
        shifted = None if warm is None else full_plan(warm, S * nu, layout[4], layout[5])
        cost = None
        mass = coordinates is not None
        if applied and not (jit and (blocks is not None or step_model.mass)):
            # NumPy, or a failed frozen solve in the model's inputs: the same model formed
            Ad, Bd, cd = step_model.matrices()
            coordinates = step_model.coordinates()
            mass = coordinates is not None
            applied = False
        if applied:  # the chain's model applied in O(N) a step, never formed (_chain_pass)
            z, costs, steps, done, _, from_warm, cost, x_pred = _kernels().cooperate_chain(
                step_model.chain, x0[0], x_refs[0], u_refs[0], Q[0], R[0], Q_f[0], seg, lo, hi, start,
                _NO_PLAN if shifted is None else shifted, _NO_BLOCKS if blocks is None else blocks, var, mask,
                iterations, _STALL, *eps, self.max_iter, step_model.mass)
            mass = step_model.mass
            run = CooperativeResult(z, costs[: done + 1].tolist(), steps[:done].tolist(), int(done))
            started = "warm" if from_warm else started
            U = z.reshape(S, nu)
            cost = float(cost)
        elif jit and (blocks is not None or mass) and (full is None or full.state_limits is None):
            # the kernel clips the warm plan and takes it only where it is finite
            z, costs, steps, done, _, from_warm, cost, x_pred = _kernels().cooperate_model(
                Ad[0], Bd[0], cd[0], x0[0], x_refs[0], u_refs[0], Q[0], R[0], Q_f[0], seg, lo, hi, start,
                _NO_PLAN if shifted is None else shifted, _NO_BLOCKS if blocks is None else blocks, var, mask,
                iterations, _STALL, *eps, self.max_iter, _NO_COORDINATES if coordinates is None else coordinates)
            run = CooperativeResult(z, costs[: done + 1].tolist(), steps[:done].tolist(), int(done))
            started = "warm" if from_warm else started
            U = z.reshape(S, nu)  # inside the bounds: the kernel's iterates are clipped
            cost = float(cost)
        else:
            if shifted is not None:
                shifted = np.minimum(np.maximum(shifted, lo), hi)
                if not math.isfinite(shifted.sum()):
                    shifted = None
            if jit:
                P, q, const = _kernels().condense_blocks(Ad, Bd, cd, x0, x_refs, u_refs, Q, R, Q_f, seg, S)
            else:
                cq = condense(full)
                P, q, const = cq.P, cq.q, cq.const
            quadratic = _kernels().quadratic if jit else _quadratic
            if shifted is not None and not (quadratic(P[0], q[0], start) <= quadratic(P[0], q[0], shifted)):
                start, started = shifted, "warm"
            if jit:
                z, costs, steps, done, _ = _kernels().cooperate_blocks(
                    P[0], q[0], float(const[0]), lo, hi, start, _NO_BLOCKS if blocks is None else blocks, var, mask,
                    iterations, _STALL, *eps, self.max_iter)
                run = CooperativeResult(z, costs[: done + 1].tolist(), steps[:done].tolist(), int(done))
            else:
                def box(Pb, qb, lob, hib, zb):
                    return box_qp(Pb, qb, lob, hib, np.clip(zb, lob, hib), *eps, self.max_iter)[0]

                # the semi-implicit model's mass coordinates: its joints' double-integrator blocks
                own = None if step_model is None or not mass else double_integrator_blocks(
                    coordinates, Q[0], R[0], Q_f[0], seg, S, step_model.dt, step_model.parts.arm.friction)
                run = cooperate(P[0], q[0], float(const[0]), lo, hi, start, var, mask, iterations, box, blocks,
                                coordinates, own)
            U = np.minimum(np.maximum(run.z.reshape(S, nu), full_lo[0]), full_hi[0])
            if jit and (full is None or full.state_limits is None):  # compiled: the NumPy rollout costs more
                costs, X = _kernels().rollout_blocks(Ad, Bd, cd, x0, x_refs, u_refs, Q, R, Q_f, seg, U[None])
                cost, x_pred = float(costs.sum()), X[:, 0, :].copy()  # one block holding every state, in order
            else:
                cost, x_pred = full.predict(U[None])
        info = dict(frozen.info, coupling={"costs": run.costs, "steps": run.steps, "iterations": run.iterations,
                                           "frozen_block_cost": frozen.cost, "start": started,
                                           "joint_hessians": "frozen blocks" if blocks is not None else "coupled",
                                           "coordinates": "mass" if mass else "input",
                                           "model": "semi_implicit" if semi else "fixed_state",
                                           "applied": applied})
        return SolveResult(u=U, cost=cost, status=frozen.status,
                           message=f"{frozen.message}; {run.iterations} cooperative iteration(s), coupled cost "
                                   f"{run.costs[0]:.6g} -> {run.costs[-1]:.6g}",
                           iterations=frozen.iterations + run.iterations, solve_time=time.perf_counter() - t0,
                           x_pred=x_pred, blocks=index.gather_input(U).transpose(1, 0, 2), info=info)

    def _solve_ltv(self, problem, warm, t0: float) -> SolveResult:
        """A step linearized along a trajectory (:class:`~slmpc.problem.LTVProblem`):
        condensed by its forward recursion, solved by the batched box QP (one block)."""
        S, nu = problem.segments, problem.nu
        jit = self._use_jit()
        if jit:  # compiled: NumPy's fifty small products per step cost milliseconds
            kernels = _kernels()
            arrays = (problem.As, problem.Bs, problem.cs, problem.x0[0], problem.x_refs[0], problem.u_refs[0],
                      problem.Q[0], problem.R[0], problem.Q_f[0], problem.seg)
            P, q, const = kernels.condense_ltv(*arrays, S)
        else:
            P, q, const = problem.condense()
        lo, hi = np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S))
        if warm is not None and self.warm_start and np.shape(warm) == (1, S, nu) and np.all(np.isfinite(warm)):
            z0 = np.asarray(warm, dtype=float).reshape(1, S * nu)
        else:
            z0 = np.tile(problem.u_ref, (1, S))
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(q))):
            return self._failed(problem, z0, "solver_failed", "the condensed QP holds non-finite values", t0,
                                {"backend": "ltv"})
        eps = self.tolerances("batched")
        qp = kernels.box_qp_blocks if jit else box_qp
        z, block_iterations, codes, residual = qp(P[None], q[None], lo, hi, np.clip(z0, lo, hi), *eps, self.max_iter)
        iterations, status, success, message = _batched_outcome(block_iterations, codes, S * nu)
        z = np.clip(z, lo, hi)
        U = z.reshape(S, nu)
        if jit and problem.state_limits is None:
            cost, x_pred = kernels.rollout_ltv(*arrays, U)
        else:
            cost, x_pred = problem.predict(U[None])
        info = {"backend": "ltv", "residual": float(residual.max()), "block_iterations": block_iterations}
        return SolveResult(u=U, cost=cost, status=status, message=f"{message} (linearized along the trajectory)",
                           iterations=iterations, solve_time=time.perf_counter() - t0, x_pred=x_pred,
                           blocks=U[None], info=info)

    def _start_point(self, problem: LinearProblem, warm) -> tuple[np.ndarray, bool]:
        """``(z0 (J, S nb), cold)``: the shifted warm start when usable, else the goal's
        equilibrium input on every segment (``cold=True``)."""
        return self._start(problem.n_blocks, problem.segments, problem.block_inputs, problem.u_ref, warm)

    def _start(self, J: int, S: int, nb: int, u_ref: np.ndarray, warm) -> tuple[np.ndarray, bool]:
        """:meth:`_start_point` of ``J`` blocks of ``S`` segments of ``nb`` inputs,
        ``u_ref (J, nb)`` the goal's input."""
        if warm is not None and (warm.shape if type(warm) is np.ndarray else np.shape(warm)) != (J, S, nb):
            raise ShapeError(f"warm has shape {np.shape(warm)}, expected ({J}, {S}, {nb}): (blocks, segments, "
                             f"inputs per block) of this problem")
        if self.warm_start and warm is not None:
            try:
                warm = np.asarray(warm, dtype=float)
            except (TypeError, ValueError):
                raise ArgumentTypeError(f"warm must be an array of numbers, got {type(warm).__name__}") from None
            # a finite sum means finite entries (NaN and inf propagate); only a sum that is
            # not finite needs the entries tested (an overflow, or a bad warm start)
            if math.isfinite(warm.sum()) or np.isfinite(warm).all():
                return warm.reshape(J, S * nb), False
        return np.tile(u_ref, (1, S)), True

    def _solve_stepwise(self, problem: LinearProblem, z0, cold: bool, backend: str, use_jit: bool, t0: float):
        """Condense, solve by ``backend`` (or in closed form without bounds), roll out."""
        J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
        lo, hi = np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S))
        z0 = np.clip(z0, lo, hi)
        pad = np.tile(problem.index.inputs < 0, (1, S))
        if np.all((np.isinf(lo) & np.isinf(hi)) | pad):
            backend = "closed_form"
        info: dict = {"backend": backend, "jit": use_jit}
        seg = segment_layout(problem.horizon, S)[0]
        model = problem.model
        cq = None
        if use_jit:
            P, q, _ = _kernels().condense_blocks(model.Ad, model.Bd, model.cd, problem.x0, problem.x_refs,
                                                 problem.u_refs, problem.Q, problem.R, problem.Q_f, seg, S)
        else:
            cq = condense(problem)
            P, q = cq.P, cq.q
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(q))):
            return self._failed(problem, z0, "solver_failed", "the condensed QP holds non-finite values", t0, info)
        info["block_hessians"] = P
        z, iterations, status, success, message = self._solve_condensed(backend, P, q, lo, hi, z0, cold, pad, info)
        if not np.all(np.isfinite(z)):
            return self._failed(problem, z0, status if not success else "solver_failed",
                                message + "; the solution is not finite", t0, info, iterations)
        z = np.clip(z, lo, hi)
        Ub = z.reshape(J, S, nb)
        if use_jit:
            costs, X = _kernels().rollout_blocks(model.Ad, model.Bd, model.cd, problem.x0, problem.x_refs,
                                                 problem.u_refs, problem.Q, problem.R, problem.Q_f, seg, Ub)
        else:
            costs, X = cq.objective(z), cq.states(z)
        info["block_costs"] = costs
        return SolveResult(
            u=problem.to_full(Ub), cost=float(costs.sum()), status=status, message=message,
            iterations=iterations, evaluations=0, solve_time=time.perf_counter() - t0,
            x_pred=problem.index.scatter_state(X, problem.nx), blocks=Ub, info=info,
        )

    def _solve_condensed(self, backend, P, q, lo, hi, z0, cold, pad, info):
        """``(z, iterations, status, success, message)`` of the condensed QPs; fills
        ``info["residual"]`` and ``info["block_iterations"]``."""
        J, n = q.shape
        if backend == "closed_form":
            z = np.clip(np.linalg.solve(P, -q[..., None])[..., 0], lo, hi)  # padding stays at 0
            info["residual"] = float(np.where(pad, 0.0, np.abs(np.einsum("jnm,jm->jn", P, z) + q)).max())
            info["block_iterations"] = np.zeros(J, dtype=np.int64)
            return z, 0, "solved", True, "closed form (every bound infinite)"
        if backend == "batched":
            z, block_iterations, codes, residual = box_qp(P, q, lo, hi, z0, *self.tolerances("batched"),
                                                          self.max_iter)
            info["residual"] = float(residual.max())
            info["block_iterations"] = block_iterations
            return (z, *_batched_outcome(block_iterations, codes, n))
        if backend == "daqp":
            return self._solve_daqp(P, q, lo, hi, z0, cold, info)
        z, iterations, status, success, message = self._solve_osqp(P, q, lo, hi, z0, cold, info)
        info["block_iterations"] = np.full(J, iterations, dtype=np.int64)
        return z, iterations, status, success, message

    def _solve_daqp(self, P, q, lo, hi, z0, cold, info):
        """DAQP on each block (``slmpc.solvers._dense_backends.DAQPBox``); where a
        block fails, OSQP solves the step (``info["fallback"]``)."""
        if self._daqp is None:
            from ._dense_backends import DAQPBox

            self._daqp = DAQPBox(*self.tolerances("daqp"), self.max_iter, self.warm_start)
        J, n = q.shape
        out = self._daqp.solve(P, q, lo, hi, cold)
        if out.codes.max() == 0:
            info["residual"] = float(out.residual.max())
            info["block_iterations"] = out.iterations
            iterations = int(out.iterations.max())
            return out.z, iterations, Status.SOLVED, True, f"DAQP: {J} block(s) of {n} variables solved in " \
                                                            f"{iterations} iterations"
        failed = np.flatnonzero(out.codes).tolist()
        info["fallback"] = "osqp"
        info["daqp_status"] = out.raw
        z, iterations, status, success, message = self._solve_osqp(P, q, lo, hi, z0, cold, info)
        info["block_iterations"] = np.full(J, iterations, dtype=np.int64)
        return z, iterations, status, success, f"DAQP failed in block(s) {failed} ({out.raw[failed[0]]}); {message}"

    # ------------------------------------------------------------------------------------
    def _solve_jit(self, problem: LinearProblem, z0: np.ndarray, t0: float) -> SolveResult:
        """The fused compiled path: condense, solve and roll out every block in one call."""
        model = problem.model
        result = self._solve_blocks(model.Ad, model.Bd, model.cd, problem.x0, problem.x_refs, problem.u_refs,
                                    problem.Q, problem.R, problem.Q_f, problem.lo, problem.hi, problem.index,
                                    problem.horizon, problem.segments, problem.nx, problem.nu, z0, t0)
        if not result.success and not np.all(np.isfinite(result.u)):
            return self._failed(problem, z0, result.status, result.message, t0, result.info, result.iterations)
        return result

    def solve_direct(self, arrays: tuple, data, warm=None) -> SolveResult | None:
        """:meth:`solve` on the arrays of :meth:`OCP.direct_step <slmpc.problem.ocp.OCP.direct_step>`
        (``data``: the controller's :class:`~slmpc.problem.ocp.OCPData`), the same
        result without the problem object; ``None`` where :meth:`solve` would do more
        than the compiled batched solve (another backend, ``jit=False``) or the solve
        failed (:meth:`solve` then falls back and names the failure)."""
        t0 = time.perf_counter()
        if self.backend not in ("auto", "batched") or not self._use_jit():
            return None
        ocp = self.ocp
        Ad, Bd, cd, x0, x_refs, u_refs, Q_f, coupled = arrays
        z0, cold = self._start(data.n_blocks, ocp.segments, data.block_inputs, u_refs[:, 0], warm)
        result = self._solve_blocks(Ad, Bd, cd, x0, x_refs, u_refs, data.Q, data.R, Q_f, data.lo, data.hi,
                                    data.index, ocp.horizon, ocp.segments, ocp.model.nx, ocp.model.nu, z0, t0)
        if not result.success:
            return None
        if coupled is not None:  # iterated Coupled Torque, from the frozen plan as in solve
            result = self._cooperate_on(coupled[:11], data.index, ocp.horizon, ocp.segments, ocp.coupling_iterations,
                                        result, t0, None if cold else z0, coordinates=coupled[11])
        return result

    def _solve_blocks(self, Ad, Bd, cd, x0, x_refs, u_refs, Q, R, Q_f, lo, hi, index, horizon: int, S: int,
                      nx: int, nu: int, z0, t0: float) -> SolveResult:
        """The compiled batched solve of every block (``_qp_kernels.solve_blocks``) and its
        result; a failed one has ``x_pred`` and ``blocks`` unset."""
        (Ub, u, x_pred, costs, block_iterations, codes, residual, unbounded, worst, most_iterations,
         largest_residual, hessians) = _kernels().solve_blocks(
            Ad, Bd, cd, x0, x_refs, u_refs, Q, R, Q_f, lo, hi, index.states, index.inputs,
            segment_layout(horizon, S)[0], S, nx, nu, z0, *self.tolerances("batched"), self.max_iter)
        n = S * lo.shape[1]
        if unbounded and worst == 0:
            iterations, status, success, message = 0, "solved", True, "closed form (every bound infinite)"
        else:
            iterations, status, success, message = _batched_outcome(block_iterations, codes, n, worst,
                                                                    most_iterations)
        info = {"backend": "closed_form" if unbounded else "batched", "jit": True, "residual": largest_residual,
                "block_iterations": block_iterations, "block_costs": costs, "block_hessians": hessians}
        if not success:
            return SolveResult(u=u, cost=float(costs.sum()), status=status, message=message,
                               iterations=iterations, solve_time=time.perf_counter() - t0, info=info)
        return SolveResult(u=u, cost=float(costs[0] if len(costs) == 1 else costs.sum()), status=status,
                           message=message, iterations=iterations, evaluations=0,
                           solve_time=time.perf_counter() - t0, x_pred=x_pred, blocks=Ub, info=info)

    def _failed(self, problem, z0, status, message, t0, info, iterations=0) -> SolveResult:
        """A failed solve: a finite input inside the bounds (the start point), ``success=False``."""
        J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
        z = np.clip(np.where(np.isfinite(z0), z0, 0.0), np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S)))
        z = np.where(np.isfinite(z), z, 0.0)
        return SolveResult(u=problem.to_full(z.reshape(J, S, nb)), cost=float("nan"), status=status,
                           message=message, iterations=iterations, solve_time=time.perf_counter() - t0,
                           info=info)

    def _solve_osqp(self, P, q, lo, hi, z0, cold, info):
        """One OSQP problem with the blocks' Hessians on the diagonal (set up once per size)."""
        import osqp
        J, n = q.shape
        # blocks are independent: scaling each one's objective keeps its minimizer and
        # gives every block the same weight in OSQP's (relative) tolerances
        scale = 1.0 / np.maximum(np.abs(P).max(axis=(1, 2)), 1e-300)
        P, q = P * scale[:, None, None], q * scale[:, None]
        key = (J, n)
        if self._osqp_key != key:
            import scipy.sparse as sp

            rows, cols, indices, indptr = _triu_pattern(n, J)
            self._pattern = (rows, cols)
            Px = P[:, rows, cols].ravel()
            P_csc = sp.csc_matrix((Px, indices, indptr), shape=(J * n, J * n))
            eps_abs, eps_rel = self.tolerances("osqp")
            solver = osqp.OSQP()
            solver.setup(P_csc, q.ravel(), sp.identity(J * n, format="csc"),
                         np.maximum(lo.ravel(), -OSQP_INFTY), np.minimum(hi.ravel(), OSQP_INFTY),
                         eps_abs=eps_abs, eps_rel=eps_rel, max_iter=self.max_iter,
                         polishing=self.polish, warm_starting=self.warm_start, verbose=False)
            self._osqp, self._osqp_key = solver, key
            info["setup"] = True
        else:
            rows, cols = self._pattern
            self._osqp.update(q=q.ravel(), l=np.maximum(lo.ravel(), -OSQP_INFTY), u=np.minimum(hi.ravel(), OSQP_INFTY),
                              Px=P[:, rows, cols].ravel())
            info["setup"] = False
        if self.warm_start and not cold:
            self._osqp.warm_start(x=z0.ravel())
        result = self._osqp.solve(raise_error=False)
        raw = str(result.info.status)
        success = result.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        status = Status.SOLVED if success else _OSQP_STATUS.get(raw, Status.SOLVER_FAILED)
        info["residual"] = float(result.info.dual_res)
        info["osqp_prim_res"] = float(result.info.prim_res)
        info["osqp_status_polish"] = int(result.info.status_polish)
        info["osqp_run_time"] = float(result.info.run_time)
        message = f"OSQP: {raw} in {result.info.iter} iterations ({J} block(s) of {n} variables)"
        x = result.x
        if x is None or np.size(x) != J * n:  # no solution at all: a failure, never a crash
            x, success = np.full(J * n, np.nan), False
            status = Status.SOLVER_FAILED if status.success else status
        return np.array(x, dtype=float).reshape(J, n), int(result.info.iter), status, success, message


def _quadratic(P: np.ndarray, q: np.ndarray, z: np.ndarray) -> float:
    """``1/2 z'P z + q'z`` (NaN for a non-finite plan; no floating-point warnings)."""
    with np.errstate(all="ignore"):
        return float(z @ (0.5 * (P @ z) + q))


class PreparedQP:
    """A step's QP condensed ahead of its measurement (the real-time-iteration split).

    The blocks' model, weights and bounds are those of the state the step was prepared
    at, ``x_hat``; the measured start state enters only the gradient, linearly:
    ``q(x0) = q(x_hat) + M (x0 - x_hat)`` with ``M = 2 (sum_k G_k' Q A^k + G_H' Q_f A^H)``
    per block. :meth:`solve` is the batched box QP with that gradient, and the first
    segment's command; the prediction is rolled out too (cheap next to condensing).
    """

    def __init__(self, problem: LinearProblem, warm, solver: QPSolver):
        self.problem, self.solver = problem, solver
        S = problem.segments
        self.seg = segment_layout(problem.horizon, S)[0]
        if solver._use_jit():  # the compiled segment condensing carries dq/dx0 along
            m = problem.model
            self.P, self.q, _, self.M = _kernels().condense_blocks_sensitivity(
                m.Ad, m.Bd, m.cd, problem.x0, problem.x_refs, problem.u_refs, problem.Q, problem.R, problem.Q_f,
                self.seg, S)
        else:
            cq = condense(problem)
            H = problem.horizon
            powers = matrix_powers(problem.model.Ad, H)  # (H + 1, J, ns, ns)
            G = cq.G  # (J, H + 1, ns, n)
            WG = np.concatenate([problem.Q[:, None] @ G[:, 1:H], problem.Q_f[:, None] @ G[:, H:]], axis=1)
            self.M = 2.0 * np.einsum("jkan,kjab->jnb", WG, powers[1:])
            self.P, self.q = cq.P, cq.q
        self.x_hat = problem.x0.copy()
        self.lo, self.hi = np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S))
        z0 = solver._start_point(problem, warm)[0]
        self.z0 = np.clip(z0, self.lo, self.hi)
        # the Hessian does not depend on the measurement: factorized now, the feedback of
        # a block whose unconstrained minimizer is inside its bounds is two triangular solves
        self.factors = _kernels().cholesky_blocks(self.P) if solver._use_jit() else None

    def solve(self, x: np.ndarray) -> SolveResult:
        """The step's plan for the measured state ``x`` (``(nx,)``)."""
        t0 = time.perf_counter()
        problem = self.problem
        x0 = problem.index.gather_state(x)
        eps = self.solver.tolerances("batched")
        J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
        if self.solver._use_jit():  # the gradient's move, the box QP and the rollout in one call
            m = problem.model
            z, block_iterations, codes, residual, costs, X, worst, most, largest = _kernels().feedback_blocks(
                self.P, *self.factors, self.q, self.M, x0, self.x_hat, self.lo, self.hi, self.z0, m.Ad, m.Bd, m.cd,
                problem.x_refs, problem.u_refs, problem.Q, problem.R, problem.Q_f, self.seg, *eps,
                self.solver.max_iter)
            Ub = z.reshape(J, S, nb)
            cost, x_pred = float(costs.sum()), problem.index.scatter_state(X, problem.nx)
            outcome = _batched_outcome(block_iterations, codes, S * nb, worst, most)
        else:
            q = self.q + np.einsum("jnb,jb->jn", self.M, x0 - self.x_hat)
            z, block_iterations, codes, residual = box_qp(self.P, q, self.lo, self.hi, self.z0, *eps,
                                                          self.solver.max_iter)
            Ub = np.clip(z, self.lo, self.hi).reshape(J, S, nb)
            from dataclasses import replace

            cost, x_pred = replace(problem, x0=x0).predict(Ub)
            outcome, largest = _batched_outcome(block_iterations, codes, S * nb), residual.max()
        iterations, status, _, message = outcome
        return SolveResult(u=problem.to_full(Ub), cost=cost, status=status, message=message, iterations=iterations,
                           solve_time=time.perf_counter() - t0, x_pred=x_pred, blocks=Ub,
                           info={"backend": "prepared", "residual": float(largest)})


def prepare_feedback(problem: LinearProblem, warm, solver: QPSolver) -> PreparedQP:
    """Condense ``problem`` ahead of its measurement (:class:`PreparedQP`)."""
    return PreparedQP(problem, warm, solver)


def optimality_gap(problem: LinearProblem, result: SolveResult, reference: SolveResult) -> float:
    """Relative gap of ``result`` (e.g. the GA's) to ``reference`` (the QP optimum).

    Both inputs are re-evaluated on ``problem`` with :meth:`~slmpc.problem.step.StepProblem.predict`, so
    the gap compares like with like: ``(J(result) - J(qp)) / max(|J(qp)|, 1e-12)``.
    Non-negative up to the QP's tolerance; ``inf`` when ``result`` has no finite cost.

    Parameters
    ----------
    problem : LinearProblem
    result, reference : SolveResult
        Results of solvers on ``problem``.

    Returns
    -------
    float
    """
    if not isinstance(problem, LinearProblem):
        raise ArgumentTypeError(f"problem must be a LinearProblem, got {type(problem).__name__}")
    cost = problem.predict(problem.to_blocks(result.u))[0]
    best = problem.predict(problem.to_blocks(reference.u))[0]
    if not np.isfinite(cost):
        return float("inf")
    return float((cost - best) / max(abs(best), 1e-12))


__all__ = ["BACKENDS", "CondensedQP", "PreparedQP", "QPSolver", "box_qp", "condense", "matrix_powers",
           "optimality_gap", "prepare_feedback",
           "segment_layout"]
