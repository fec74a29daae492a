"""Dense QP solvers of other packages on the condensed step QP (the ``qp`` extra).

Each class solves ``J`` independent box QPs ``min 1/2 z'P_j z + q_j'z`` subject to
``lo_j <= z <= hi_j`` with one package's dense solver and the strongest use its
interface allows: one workspace per block, set up once per problem size, then updated
with the step's numbers and warm-started every step.

- :class:`DAQPBox`: DAQP (a dual active-set method on the Cholesky factor of ``P``),
  the bounds as its simple bounds. Hot-started from the active set of its own last
  solve, which DAQP keeps when the data are updated (a dual method takes no primal
  start; the shifted plan is not used). ``QPSolver(backend="daqp")``.
- :class:`PIQPBox`: PIQP's dense interface (a proximal interior-point method), the
  bounds as ``x_l, x_u``. An interior-point method has no warm start; set up once and
  updated.
- :class:`ProxQPBox`: ProxSuite's dense ProxQP (a proximal augmented Lagrangian) with
  ``box_constraints`` (``l_box, u_box``), started from its previous primal and dual
  solution (``WARM_START_WITH_PREVIOUS_RESULT``: the duals too, which the shifted
  plan does not give).

PIQP and ProxQP lost to DAQP and to the batched projected Newton on every class of
step QP that ``benchmarks/bench_qp_backends.py`` measures, so
:class:`~slmpc.solvers.qp.QPSolver` does not offer them; the benchmark runs them.

Every class returns the batched backend's status codes (0 solved, 1 iteration limit,
2 failed), the package's own status per block for the message, and the projected
gradient residual of :func:`~slmpc.solvers.qp.box_qp`, computed here so that every
backend reports the same measure.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import NamedTuple

import numpy as np
from numba import njit

from .._optional import require

#: status codes shared with the batched backend
SOLVED, MAX_ITERATIONS, FAILED = 0, 1, 2


class BoxSolution(NamedTuple):
    """What a dense backend returns for ``J`` blocks of ``n`` variables.

    Attributes
    ----------
    z : (J, n) array
        Solutions (finite wherever ``codes`` is 0).
    iterations : (J,) int array
    codes : (J,) int array
        0 solved, 1 iteration limit, 2 failed.
    residual : (J,) array
        ``max|r|`` of the projected gradient at ``z``, a variable within ``eps_abs`` of
        a bound counting as at it (inf where the data or ``z`` are not finite).
    raw : list of str
        The package's status of each block.
    """

    z: np.ndarray
    iterations: np.ndarray
    codes: np.ndarray
    residual: np.ndarray
    raw: list


@njit(cache=True)
def projected_residual(P: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, z: np.ndarray,
                       band: float = 0.0) -> np.ndarray:
    """``max|r|`` per block, ``r`` the gradient ``Pz + q`` less its outward part at a bound.

    Compiled: a dozen NumPy calls would cost more than DAQP's solve of a small block.

    Parameters
    ----------
    P : (J, n, n) array
    q, lo, hi, z : (J, n) arrays
    band : float
        A variable within ``band`` of a bound is at it (a solver that holds a bound as an
        equality lands on it to rounding, not always exactly).

    Returns
    -------
    (J,) array
        ``inf`` for a block whose ``P``, ``q`` or ``z`` holds a non-finite value
        (each entry of ``P`` and ``z`` enters the gradient).
    """
    J, n = q.shape
    out = np.zeros(J)
    for j in range(J):
        res = 0.0
        for i in range(n):
            g = q[j, i]
            for col in range(n):
                g += P[j, i, col] * z[j, col]
            if not np.isfinite(g):
                res = np.inf
                break
            if z[j, i] <= lo[j, i] + band:
                g = min(g, 0.0)
            if z[j, i] >= hi[j, i] - band:
                g = max(g, 0.0)
            res = max(res, abs(g))
        out[j] = res
    return out


class DenseBoxQP(ABC):
    """One package's dense solver on ``J`` box QPs (see the module docstring).

    Parameters
    ----------
    eps_abs, eps_rel : float
        Tolerances, as each subclass maps them onto its package's settings.
    max_iter : int
        Iteration limit per block.
    warm_start : bool
        Warm-start each block from the package's state after its previous solve.

    Raises
    ------
    MissingDependencyError
        The package is not installed.
    """

    #: import name of the package; name of the backend
    package = ""
    name = ""

    def __init__(self, eps_abs: float, eps_rel: float, max_iter: int, warm_start: bool = True):
        self.module = require(self.package, f"the {self.name!r} QP backend")
        self.eps_abs, self.eps_rel, self.max_iter = float(eps_abs), float(eps_rel), int(max_iter)
        self.warm_start = bool(warm_start)
        self.reset()

    def reset(self) -> None:
        """Drop the workspaces (the next solve sets them up again)."""
        self._blocks: list = []
        self._key: tuple | None = None

    def solve(self, P: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, cold: bool = False) -> BoxSolution:
        """Solve every block.

        Parameters
        ----------
        P : (J, n, n) array
            Symmetric positive definite Hessians.
        q, lo, hi : (J, n) arrays
            Gradients and bounds (``+-inf`` allowed).
        cold : bool
            Start every block from scratch (no usable warm start). None of the three
            packages is started from the MPC's shifted plan: DAQP's method is dual, and
            ProxQP's previous result carries the duals too.

        Returns
        -------
        BoxSolution
        """
        J, n = q.shape
        fresh = self._key != (J, n)
        if fresh:
            self._blocks = [self._create(n) for _ in range(J)]
            self._key = (J, n)
        cold = cold or not self.warm_start
        z = np.empty((J, n))
        iterations = np.zeros(J, dtype=np.int64)
        codes = np.zeros(J, dtype=np.int64)
        raw = []
        for j, work in enumerate(self._blocks):
            try:
                z[j], iterations[j], codes[j], status = self._solve_block(work, P[j], q[j], lo[j], hi[j], fresh, cold)
            except (ValueError, RuntimeError) as exc:  # the package refused the data: a failed block
                z[j], codes[j], status = np.nan, FAILED, f"{type(exc).__name__}: {exc}"
            raw.append(status)
        residual = projected_residual(P, q, lo, hi, z, self.eps_abs)
        for j in np.flatnonzero(np.isinf(residual) & (codes == SOLVED)):  # some packages take NaN without complaint
            codes[j] = FAILED
            raw[j] += " (the QP or its solution holds non-finite values)"
        if codes.max() != SOLVED:
            self._key = None  # a failed block's workspace may hold anything: set up afresh next time
        return BoxSolution(z, iterations, codes, residual, raw)

    def _configure(self, settings) -> None:
        """Tolerances, iteration limit and silence on a settings object with PIQP's and
        ProxQP's attribute names."""
        settings.eps_abs, settings.eps_rel = self.eps_abs, self.eps_rel
        settings.max_iter, settings.verbose = self.max_iter, False

    @abstractmethod
    def _create(self, n: int):
        """A fresh workspace for one block of ``n`` variables."""

    @abstractmethod
    def _solve_block(self, work, P, q, lo, hi, fresh: bool, cold: bool):
        """``(z, iterations, code, status string)`` of one block; ``fresh``: set ``work`` up."""


#: DAQP exit flags -> codes (anything else below 1: failed)
_DAQP_CODES = {1: SOLVED, 2: SOLVED, -4: MAX_ITERATIONS}
_DAQP_FLAGS = {1: "optimal", 2: "soft optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
               -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial active set"}


class DAQPBox(DenseBoxQP):
    """DAQP on each block (``daqp.Model``), the bounds as simple bounds.

    ``eps_abs`` is DAQP's ``primal_tol`` (how far a bound may be violated before it
    enters the working set; :class:`~slmpc.solvers.qp.QPSolver` clips the solution onto
    the bounds). DAQP's stationarity is exact on its working set, so ``eps_rel`` has no
    counterpart; its multiplier tolerance keeps DAQP's default.
    """

    package = "daqp"
    name = "daqp"

    def _create(self, n: int):
        work = self.module.Model()
        # buffers of this block's data, filled in place: DAQP gets the same arrays each step
        work_data = (np.empty((n, n)), np.empty(n), np.empty(n), np.empty(n), np.zeros(n, dtype=np.int32))
        return work, work_data

    def _solve_block(self, work, P, q, lo, hi, fresh, cold):
        model, (H, f, upper, lower, sense) = work
        np.copyto(H, P)
        np.copyto(f, q)
        np.copyto(upper, hi)  # DAQP reads an infinite bound as none
        np.copyto(lower, lo)
        if fresh:
            flag = model.setup(H, f, np.zeros((0, H.shape[0])), upper, lower, sense)[0]
            model.settings = {"primal_tol": self.eps_abs, "iter_limit": self.max_iter}
        elif cold:
            sense[:] = 0  # every bound inactive: a start from scratch
            flag = model.update(H=H, f=f, bupper=upper, blower=lower, sense=sense)
        else:  # DAQP keeps its last active set across the update: the hot start
            flag = model.update(H=H, f=f, bupper=upper, blower=lower)
        if flag < 0:  # refused the data (P not positive definite): the model keeps the old QP
            return np.full(H.shape[0], np.nan), 0, FAILED, \
                f"DAQP refused the data, exit flag {int(flag)} ({_DAQP_FLAGS.get(int(flag), 'unknown')})"
        x, _, flag, info = model.solve()
        code = _DAQP_CODES.get(int(flag), FAILED if flag < 1 else SOLVED)
        return x, int(info["iterations"]), code, f"DAQP exit flag {int(flag)} ({_DAQP_FLAGS.get(int(flag), 'unknown')})"


class PIQPBox(DenseBoxQP):
    """PIQP's dense solver on each block, the bounds as ``x_l, x_u`` (no warm start:
    an interior-point method)."""

    package = "piqp"
    name = "piqp"

    def _create(self, n: int):
        solver = self.module.DenseSolver()
        self._configure(solver.settings)
        return solver

    def _solve_block(self, work, P, q, lo, hi, fresh, cold):
        H = P.T  # PIQP takes column-major matrices: the transpose of a symmetric P, uncopied
        if fresh:
            work.setup(H, q, x_l=lo, x_u=hi)
        else:
            work.update(P=H, c=q, x_l=lo, x_u=hi)
        status = work.solve()
        piqp = self.module
        code = (SOLVED if status == piqp.PIQP_SOLVED else
                MAX_ITERATIONS if status == piqp.PIQP_MAX_ITER_REACHED else FAILED)
        return np.array(work.result.x), int(work.result.info.iter), code, f"PIQP {status.name}"


class ProxQPBox(DenseBoxQP):
    """ProxSuite's dense ProxQP on each block, ``box_constraints`` on, started from its
    previous result."""

    package = "proxsuite"
    name = "proxqp"

    def _create(self, n: int):
        proxqp = self.module.proxqp
        qp = proxqp.dense.QP(n, 0, 0, True)
        self._configure(qp.settings)
        return qp

    def _solve_block(self, work, P, q, lo, hi, fresh, cold):
        proxqp = self.module.proxqp
        work.settings.initial_guess = proxqp.NO_INITIAL_GUESS if cold else proxqp.WARM_START_WITH_PREVIOUS_RESULT
        if fresh:
            work.init(P, q, None, None, None, None, None, lo, hi)
        else:
            work.update(H=P, g=q, l_box=lo, u_box=hi)
        work.solve()
        status = work.results.info.status
        code = (SOLVED if status == proxqp.PROXQP_SOLVED else
                MAX_ITERATIONS if status == proxqp.PROXQP_MAX_ITER_REACHED else FAILED)
        return np.array(work.results.x), int(work.results.info.iter), code, f"ProxQP {status.name}"


#: backend name -> class
DENSE_BACKENDS = {cls.name: cls for cls in (DAQPBox, PIQPBox, ProxQPBox)}


__all__ = ["BoxSolution", "DAQPBox", "DENSE_BACKENDS", "DenseBoxQP", "PIQPBox", "ProxQPBox",
           "projected_residual"]
