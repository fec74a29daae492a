"""The genetic algorithm of section 5.1, compiled with numba (solver ``"ga_numba"``).

Same algorithm, options and first population (warm start, equilibrium input, applied
input, perturbations of the warm start, uniform samples) as
:class:`~slmpc.solvers.GeneticSolver` (the NumPy reference, see
:mod:`slmpc.solvers.ga`). Everything inside the generation loop is compiled:
population evaluation (rollout and cost, step (b)), selection (a stable sort per
block), mating (each element of a child from one of ``parents`` random parents of the
elite pool, step (c)), mutation and clipping (step (d)); with the default stream the
first population is drawn in compiled code too.

Parallelism (Theorem 5.3). Under Coupled Torque the ``J`` blocks are independent GAs;
they run on the cores at once (``prange`` over blocks), each block's population stored
contiguously with the candidate axis innermost, so each line of the state update
``x <- Ad x + Bd u + cd`` is a vector loop over candidates. Fixed State has one block
and runs on one core.

Workspace. The buffers the loop writes (two population buffers, their costs, sort
indices, rollout states, draw buffers) live in a :class:`GAWorkspace` made once per
problem size and reused across steps (the description stays apart from the workspace);
a generation allocates nothing in compiled code.

Randomness (``stream``), all of it from the solver's ``numpy.random.Generator``:

``"reference"``
    Mirrors :class:`~slmpc.solvers.ga.GeneticSolver`'s draws exactly: each generation draws the parents
    (``integers``), the parent of each element (``integers``), the mutation mask
    (``random(out=...)``) and the mutation sizes (``standard_normal(out=...)``) from
    the generator in the reference's order and shapes, then runs the compiled kernels
    on them. With the same seed, ``u``, ``blocks``, ``iterations`` and the
    generator's state afterwards are bit-identical to :class:`~slmpc.solvers.ga.GeneticSolver` on a
    :class:`~slmpc.problem.step.LinearProblem`; ``cost`` and ``x_pred`` come from the compiled rollout and
    agree to rounding (about ``1e-15`` relative; tested to ``1e-12``). Caveats: the
    costs inside the loop are the reference's sums, not necessarily rounded the same
    way, so two *different* candidates whose costs agree to the last bit could be
    ranked the other way (never observed; identical candidates tie in both and keep
    their index order); ``Generator.integers`` has no ``out`` argument, so the two
    integer draws allocate one array each per generation; and the draws run serially
    in NumPy and dominate the step time. (numba can draw from a ``Generator`` passed
    to compiled code, with the same stream, but one scalar at a time it was about
    three times slower than NumPy's vectorized draws.)
``"blocks"`` (default)
    At the start of each step one 64-bit seed per block is drawn from the generator;
    each block then draws from its own splitmix64 stream inside the compiled,
    parallel loop: its first population, the parents by ``floor(u * n_pool)``, the parent of each element
    by Lemire's multiply-shift on the high 32 bits of one draw and the mutation
    decision on its low 32 bits (``< mutation_rate * 2**32``), the mutation size from
    a ziggurat sampler (Marsaglia & Tsang 2000) read in order from a small per-block
    buffer, so that mutating costs no branch. The same distributions as the reference
    (up to a bias below ``2**-32`` in the parent choice and a rate rounded to
    ``2**-32``), a different stream: results are statistically equivalent to
    :class:`~slmpc.solvers.ga.GeneticSolver` (tested against the exact optimum of an unconstrained
    problem, and the operators against their distributions), not equal. Seeded runs
    are bit-identical across repeats and across thread counts, because each block's
    stream and arithmetic do not depend on which thread runs it, and across
    ``time_budget`` settings that do not stop early (the stream state lives in the
    workspace, so one compiled call of all generations equals one call each).

Both streams give bit-identical results for any ``threads``. ``fastmath`` is off
(each candidate's cost is one fixed floating-point expression wherever it sits).

:class:`~slmpc.solvers.NonlinearProblem` (``linearization="none"``) is delegated to the
NumPy reference (its rollout calls the model's Python dynamics, which cannot be
compiled generically); the result then says ``info["delegated"] = True``. So is a
problem with joint limits (``state_limits``, :mod:`slmpc.problem.limits`): the
reference adds their penalty to every candidate's cost, the kernels do not.
"""

from __future__ import annotations

import time

import numpy as np

from .._validate import checked_keywords, positive_float, positive_int
from ..errors import ParameterError, ShapeError, unknown_option
from ..problem import LinearProblem
from .base import SolveResult
from .ga import GeneticSolver, ga_result

STREAMS = ("blocks", "reference")
NORMAL_BUFFER = 256  #: normals kept per block between refills (blocks stream), at least 2 P


def _kernels():
    # imported on first use: compiling (or loading the cache of) the kernels takes a while
    from . import _ga_kernels

    return _ga_kernels


def upper_weight(W: np.ndarray) -> np.ndarray:
    """``(J, n, n)`` weights -> the upper triangle of ``W + W'`` with ``W``'s diagonal.

    ``d' W d = sum_{a <= c} U[a, c] d_a d_c`` for ``U = upper_weight(W)``, for any
    (not necessarily symmetric) ``W``.
    """
    U = np.triu(W + W.transpose(0, 2, 1))
    n = W.shape[-1]
    U[:, np.arange(n), np.arange(n)] = W[:, np.arange(n), np.arange(n)]
    return np.ascontiguousarray(U)


class GAWorkspace:
    """Buffers of the compiled GA for one problem size (see the module docstring).

    Parameters
    ----------
    J, P, S, nb, ns, H, parents, elitism : int
        Blocks, population, segments, inputs and states per block, horizon, parents
        per child, candidates kept unchanged.

    Attributes
    ----------
    pop : (2, J, S, nb, P) array
        Two population buffers (current and next generation).
    cost : (2, J, P) array
    umask, znorm : (J, P - elitism, S, nb) arrays
        The reference stream's uniform and normal draws of one generation.
    """

    def __init__(self, J: int, P: int, S: int, nb: int, ns: int, H: int, parents: int, elitism: int):
        self.key = (J, P, S, nb, ns, H, parents, elitism)
        n_child = P - elitism
        self.pop = np.zeros((2, J, S, nb, P))
        self.cost = np.zeros((2, J, P))
        self.order = np.zeros((J, P), dtype=np.int64)
        self.tmp = np.zeros((J, P), dtype=np.int64)
        self.ukeys = np.zeros((J, 2, P), dtype=np.uint64)
        self.hist = np.zeros((J, 8, 256), dtype=np.int64)
        self.par = np.zeros((J, P, parents), dtype=np.int64)
        self.lo = np.zeros((J, nb))
        self.hi = np.zeros((J, nb))
        self.sigma = np.zeros((J, nb))
        self.umask = np.zeros((J, n_child, S, nb))
        self.znorm = np.zeros((J, n_child, S, nb))
        self.no_chosen = np.zeros((1, 1, 1), dtype=np.int64)
        self.no_which = np.zeros((1, 1, 1, 1), dtype=np.int64)
        self.rstate = np.zeros(J, dtype=np.uint64)
        self.zbuf = np.zeros((J, max(NORMAL_BUFFER, 2 * P)))
        self.zpos = np.zeros(J, dtype=np.int64)
        self.Ad = np.zeros((J, ns, ns))
        self.Bd = np.zeros((J, ns, nb))
        self.cd = np.zeros((J, ns))
        self.x0 = np.zeros((J, ns))
        self.xr = np.zeros((J, H + 1, ns))  # the reference of each prediction step
        self.ur = np.zeros((J, H, nb))
        self.WQ = np.zeros((J, ns, ns))
        self.WR = np.zeros((J, nb, nb))
        self.WQf = np.zeros((J, ns, ns))
        self.seg = np.zeros(H, dtype=np.int64)
        self.xbuf = np.zeros((J, 2, ns, P))
        self.ebuf = np.zeros((J, ns, P))
        self.vbuf = np.zeros((J, nb, P))
        self.xpred = np.zeros((H + 1, J, ns))
        self.seeds = np.zeros((J, 3, S, nb))
        self.lo_f = np.zeros((J, nb))
        self.hi_f = np.zeros((J, nb))
        #: the rollout's arguments, in the kernels' order
        self.model_args = (self.Ad, self.Bd, self.cd, self.x0, self.xr, self.ur, self.WQ, self.WR, self.WQf,
                           self.seg, self.xbuf, self.ebuf, self.vbuf)
        self.configure(elitism, 1, 1, 0.0)

    def configure(self, elitism: int, n_pool: int, parents: int, mutation_rate: float) -> None:
        """Set the GA's parameters for :meth:`advance`."""
        threshold = np.uint64(min(int(mutation_rate * 2**32), 2**32))
        self._head = (self.pop, self.cost, self.order, self.tmp, self.ukeys, self.hist, self.par, self.lo, self.hi,
                      self.sigma, int(elitism), int(n_pool), int(parents), float(mutation_rate), threshold)
        self._tail = (self.umask, self.znorm, self.rstate, self.zbuf, self.zpos) + self.model_args
        self._init = (self.seeds, 0, 0, self.lo_f, self.hi_f)

    def set_initial(self, n_seeds: int, n_pert: int) -> None:
        """Candidates of the first population: ``n_seeds`` rows of ``seeds``, then
        ``n_pert`` perturbations of ``seeds[:, 0]``, then uniform on ``[lo_f, hi_f]``."""
        self._init = (self.seeds, int(n_seeds), int(n_pert), self.lo_f, self.hi_f)

    def advance(self, kernels, n_gen: int, start: int, mode: int, evaluate_first: bool, chosen=None,
                which=None, initialize: bool = False) -> None:
        """Run ``kernels.advance`` on this workspace (see there)."""
        kernels.advance(n_gen, start, mode, evaluate_first, *self._head,
                        self.no_chosen if chosen is None else chosen, self.no_which if which is None else which,
                        *self._tail, initialize, *self._init)

    @classmethod
    def for_problem(cls, problem: LinearProblem, population: int, parents: int, elitism: int) -> GAWorkspace:
        ns = problem.x0.shape[1]
        return cls(problem.n_blocks, population, problem.segments, problem.block_inputs, ns, problem.horizon,
                   parents, elitism)

    def load(self, problem: LinearProblem, sigma: np.ndarray) -> None:
        """Copy the step's model, weights and bounds in (no reallocation)."""
        m = problem.model
        for dst, src in ((self.Ad, m.Ad), (self.Bd, m.Bd), (self.cd, m.cd), (self.x0, problem.x0),
                         (self.xr, problem.x_refs), (self.ur, problem.u_refs), (self.WQ, upper_weight(problem.Q)),
                         (self.WR, upper_weight(problem.R)), (self.WQf, upper_weight(problem.Q_f)),
                         (self.lo, problem.lo), (self.hi, problem.hi), (self.sigma, sigma), (self.seg, problem.seg)):
            np.copyto(dst, src)


class _Threads:
    """Set numba's thread count for a block of code, then restore it.

    At most one thread per block: a thread without a block would only add a barrier
    to wait at (Fixed State, one block, runs on the calling thread alone).
    """

    def __init__(self, numba, n: int | None, blocks: int):
        self.numba, self.n, self.blocks, self.prev = numba, n, blocks, None

    def __enter__(self):
        self.prev = self.numba.get_num_threads()
        n = min(self.prev if self.n is None else self.n, self.blocks)
        if n != self.prev:
            self.numba.set_num_threads(n)
        else:
            self.prev = None

    def __exit__(self, *exc):
        if self.prev is not None:
            self.numba.set_num_threads(self.prev)


class CompiledGeneticSolver(GeneticSolver):
    """The thesis's GA with the generation loop compiled by numba.

    Parameters
    ----------
    population, generations, parents, elite, elitism, mutation_rate, mutation_scale, seed, rng
        As :class:`~slmpc.solvers.GeneticSolver`; ``parents`` must be <= ``population``.
    time_budget : float or None
        Seconds per step (anytime GA): a generation starts only if the time spent so
        far plus the previous generation's duration (at first: the first population's
        evaluation) fits in the budget; then the best candidate so far is returned
        with status ``"time_limit"`` (still ``success=True`` when its cost is finite)
        and ``iterations`` the generations run. ``None`` (default): run all
        ``generations`` in one compiled call.
    threads : int or None
        Threads for the parallel loop over blocks; ``None`` uses numba's current
        count (``numba.get_num_threads()``, by default every core). Never more than
        one per block: Fixed State (one block) runs on the calling thread.
    stream : str
        ``"blocks"`` (default: one seeded stream per block, parallel) or
        ``"reference"`` (bit-identical to :class:`~slmpc.solvers.ga.GeneticSolver`, serial draws); see
        the module docstring.
    """

    name = "ga_numba"

    @checked_keywords
    def __init__(self, population: int = 64, generations: int = 20, parents: int = 2, elite: float = 0.25,
                 elitism: int = 2, mutation_rate: float = 0.2, mutation_scale: float = 0.1,
                 seed: int | None = 0, rng: np.random.Generator | None = None,
                 time_budget: float | None = None, threads: int | None = None, stream: str = "blocks"):
        super().__init__(population=population, generations=generations, parents=parents, elite=elite,
                         elitism=elitism, mutation_rate=mutation_rate, mutation_scale=mutation_scale, seed=seed,
                         rng=rng, time_budget=time_budget)
        if self.parents > self.population:
            raise ParameterError(f"parents must be <= population ({self.population}), got {self.parents}")
        if stream not in STREAMS:
            raise unknown_option("stream", stream, STREAMS)
        self.stream = stream
        self._k = _kernels()
        import numba

        self._numba = numba
        if threads is not None:
            threads = positive_int(threads, "threads")
            top = numba.config.NUMBA_NUM_THREADS
            if threads > top:
                raise ParameterError(f"threads must be <= {top} (numba's NUMBA_NUM_THREADS), got {threads}")
        self.threads = threads
        self._ws: GAWorkspace | None = None
        self._eval_ws: GAWorkspace | None = None

    # ------------------------------------------------------------------------------------
    @property
    def n_pool(self) -> int:
        """Size of the elite pool that parents children."""
        return max(self.parents, int(round(self.elite * self.population)), 1)

    def workspace(self, problem: LinearProblem) -> GAWorkspace:
        """The workspace for ``problem``'s size (made on first use, then reused)."""
        ns = problem.x0.shape[1]
        key = (problem.n_blocks, self.population, problem.segments, problem.block_inputs, ns, problem.horizon,
               self.parents, self.elitism)
        if self._ws is None or self._ws.key != key:
            self._ws = GAWorkspace.for_problem(problem, self.population, self.parents, self.elitism)
        return self._ws

    def evaluate_population(self, problem: LinearProblem, U: np.ndarray) -> np.ndarray:
        """Costs of candidates by the compiled rollout (what each generation runs).

        Parameters
        ----------
        problem : LinearProblem
        U : (J, P', S, nb) array

        Returns
        -------
        cost : (J, P') array
            Equal to ``problem.evaluate(U)`` up to rounding.
        """
        U = np.asarray(U, dtype=float)
        J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
        if U.ndim != 4 or U.shape[0] != J or U.shape[2:] != (S, nb):
            raise ShapeError(f"U has shape {U.shape}, expected ({J}, P, {S}, {nb}): (blocks, candidates, "
                             f"segments, inputs per block) of this problem")
        ws = self._eval_ws
        if ws is None or ws.key[:2] != (J, U.shape[1]) or ws.key[2:6] != (S, nb, problem.x0.shape[1],
                                                                          problem.horizon):
            ws = self._eval_ws = GAWorkspace.for_problem(problem, U.shape[1], 1, 0)
        ws.load(problem, np.zeros((J, nb)))
        np.copyto(ws.pop[0], U.transpose(0, 2, 3, 1))
        with _Threads(self._numba, self.threads, J):
            ws.advance(self._k, 0, 0, self._k.BLOCKS, True)
        return ws.cost[0].copy()

    def _first_population(self, ws: GAWorkspace, problem: LinearProblem, spread, warm, u_start) -> None:
        """Set up the block streams' first population (same composition as the reference's)."""
        J, S, nb, P = problem.n_blocks, problem.segments, problem.block_inputs, self.population
        if warm is not None and np.shape(warm) != (J, S, nb):
            raise ShapeError(f"warm has shape {np.shape(warm)}, expected ({J}, {S}, {nb}): (blocks, segments, "
                             f"inputs per block) of this problem")
        if u_start is not None and np.shape(u_start) != (problem.nu,):
            raise ShapeError(f"u_start has shape {np.shape(u_start)}, expected ({problem.nu},)")
        n = 0
        if warm is not None:
            ws.seeds[:, n] = warm
            n += 1
        ws.seeds[:, n] = problem.u_ref[:, None, :]
        n += 1
        if u_start is not None:
            ws.seeds[:, n] = problem.to_blocks(np.broadcast_to(u_start, (S, problem.nu)))
            n += 1
        ws.set_initial(n, (P - n) // 2 if warm is not None else 0)
        np.copyto(ws.lo_f, np.where(np.isfinite(problem.lo), problem.lo, problem.u_ref - spread))
        np.copyto(ws.hi_f, np.where(np.isfinite(problem.hi), problem.hi, problem.u_ref + spread))

    @checked_keywords
    def solve(self, problem, warm=None, budget: float | None = None, u_start=None) -> SolveResult:
        """Run the compiled GA on ``problem`` (see :meth:`~slmpc.solvers.ga.GeneticSolver.solve`).

        A :class:`~slmpc.solvers.NonlinearProblem`, or a problem with ``state_limits``,
        is solved by the NumPy reference (``info["delegated"]``).
        """
        if not isinstance(problem, LinearProblem) or problem.state_limits is not None:
            result = super().solve(problem, warm=warm, budget=budget, u_start=u_start)
            result.info["delegated"] = True
            return result
        t0 = time.perf_counter()
        budget = self.time_budget if budget is None else positive_float(budget, "budget")
        if u_start is None:
            u_start = problem.u_start
        k, rng = self._k, self.rng
        J, P, S, nb = problem.n_blocks, self.population, problem.segments, problem.block_inputs
        n_pool, n_child, m = self.n_pool, self.population - self.elitism, self.parents
        ws = self.workspace(problem)
        spread = self._spread(problem)
        ws.load(problem, self.mutation_scale * spread)
        ws.configure(self.elitism, n_pool, m, self.mutation_rate)
        reference = self.stream == "reference"
        mode = k.REFERENCE if reference else k.BLOCKS
        if reference:
            np.copyto(ws.pop[0], self.initial_population(problem, warm, u_start).transpose(0, 2, 3, 1))
        else:
            self._first_population(ws, problem, spread, warm, u_start)
            ws.rstate[:] = rng.integers(0, 2**64, size=J, dtype=np.uint64)
            ws.zpos[:] = ws.zbuf.shape[1]  # empty: refilled on first use
        cur, done, stopped = 0, 0, False
        with _Threads(self._numba, self.threads, J):
            if not reference and budget is None:
                # one compiled call: the first population, its evaluation and every generation
                ws.advance(k, self.generations, 0, mode, True, initialize=True)
                done = self.generations
                cur = done % 2
            else:
                t_eval = time.perf_counter()
                ws.advance(k, 0, 0, mode, True, initialize=not reference)
                last = time.perf_counter() - t_eval  # a generation costs about one evaluation
                for _ in range(self.generations):
                    start = time.perf_counter()
                    if budget is not None and start - t0 + last >= budget:  # it would not fit
                        stopped = True
                        break
                    if reference:
                        chosen = rng.integers(0, n_pool, size=(J, n_child, m))
                        which = rng.integers(0, m, size=(J, n_child, S, nb))
                        rng.random(out=ws.umask)
                        rng.standard_normal(out=ws.znorm)
                    else:
                        chosen = which = None
                    ws.advance(k, 1, cur, mode, False, chosen, which)
                    cur = 1 - cur
                    done += 1
                    last = time.perf_counter() - start
        cost = ws.cost[cur]
        best = np.argmin(cost, axis=1)
        best_blocks = ws.pop[cur][np.arange(J), :, :, best]
        # the best candidates' costs are already known; their states by a compiled rollout
        total = float(cost[np.arange(J), best].sum())
        k.predict_states(best_blocks, ws.Ad, ws.Bd, ws.cd, ws.x0, ws.seg, ws.xpred)
        x_pred = problem.index.scatter_state(ws.xpred, problem.nx)
        elapsed = time.perf_counter() - t0
        result = ga_result(problem, best_blocks, total, x_pred, done, stopped, budget, J, P,
                           evaluations=P * J * (1 + done) - self.elitism * J * done, elapsed=elapsed)
        if result.success:
            result.message = result.message.replace(" block(s)", f" block(s), compiled ({self.stream} stream)", 1)
        result.info.update(stream=self.stream, threads=min(self.threads or self._numba.get_num_threads(), J))
        if problem.coupled is not None and problem.iterations and result.success:
            result = self.cooperate(problem, result, t0)  # the NumPy GA's iterations
        return result
