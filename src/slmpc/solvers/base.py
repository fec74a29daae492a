"""The contract every solver keeps: one status vocabulary, one result type, a protocol.

A solver is built from its options, set up once from the problem description
(:class:`~slmpc.problem.OCP`), then called every control step::

    solver = SOLVERS[name](**options)
    solver.setup(ocp)
    result = solver.solve(step_problem, warm=None, budget=None)
    solver.reset()        # forget warm starts and reseed, as at set-up

and declares what it can do in ``Solver.capabilities``, so the controller asks
the solver instead of checking its type. A new solver is one module with a
:class:`Solver` subclass and one line in :data:`slmpc.solvers.SOLVERS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np


class Status(StrEnum):
    """How a solve (or a control step) ended. Members compare equal to their strings.

    ``success`` follows from the status alone (:attr:`Status.success`):

    ====================  =======  =============================================================
    status                success  meaning
    ====================  =======  =============================================================
    ``solved``            yes      converged to the solver's tolerance (an exact solver)
    ``completed``         yes      ran every iteration it was asked for (the GA's fixed number of
                                   generations, section 5.1: a GA has no convergence test)
    ``time_limit``        yes      an anytime solver stopped at its time budget and returned the
                                   best candidate found (finite, inside the bounds)
    ``max_iterations``    no       an iterative solver hit its iteration limit before converging
    ``infeasible``        no       the problem has no solution (a box QP never is; kept for
                                   solvers with general constraints)
    ``solver_failed``     no       numerical failure: non-finite data, no finite candidate, ...
    ``fallback``          no       (controller) a failed step: the fallback policy chose ``u``
    ``invalid_state``     no       (controller) the measured state held NaN or infinity
    ``error``             no       (controller) an unexpected exception inside the step
    ====================  =======  =============================================================
    """

    SOLVED = "solved"
    COMPLETED = "completed"
    TIME_LIMIT = "time_limit"
    MAX_ITERATIONS = "max_iterations"
    INFEASIBLE = "infeasible"
    SOLVER_FAILED = "solver_failed"
    FALLBACK = "fallback"
    INVALID_STATE = "invalid_state"
    ERROR = "error"

    @property
    def success(self) -> bool:
        """Whether a result with this status may be applied."""
        return self in _SUCCESS


_SUCCESS = frozenset({Status.SOLVED, Status.COMPLETED, Status.TIME_LIMIT})
#: statuses of a step whose input a fallback policy chose
FALLBACK_STATUSES = (Status.FALLBACK, Status.INVALID_STATE, Status.ERROR)


@dataclass(frozen=True)
class Capabilities:
    """What a solver can do, declared by its class.

    Attributes
    ----------
    nonlinear : bool
        Accepts the full nonlinear step problem (``linearization="none"``); otherwise
        it needs a linearized one.
    parallel_blocks : bool
        Solves the blocks of a Coupled-Torque problem as independent problems (all at
        once or in parallel), Theorem 5.3's structure.
    anytime : bool
        Honours a time budget, returning the best candidate so far when it runs out.
    exact : bool
        Returns the optimum of the (convex) step problem to a tolerance.
    coupling_iterations : bool
        Runs the cooperative iterations of Coupled Torque on coupled arms
        (:mod:`slmpc.solvers.cooperative`).
    """

    nonlinear: bool = False
    parallel_blocks: bool = True
    anytime: bool = False
    exact: bool = False
    coupling_iterations: bool = False


@dataclass
class SolveResult:
    """What every solver returns for one control step.

    Attributes
    ----------
    u : (S, nu) array
        The optimal (or best found) input per segment.
    cost : float
        Predicted cost of ``u`` on the solver's model.
    status : Status
        How the solve ended; a plain string is converted (an unknown one is an error).
    message : str
        What happened, in words (a backend's own status string is quoted here).
    iterations : int
        Generations (GA) or solver iterations (QP).
    evaluations : int
        Candidate rollouts evaluated.
    solve_time : float
        Seconds spent in the solver.
    x_pred : (H + 1, nx) array or None
        Predicted states under ``u`` on the solver's model.
    blocks : (J, S, nb) array or None
        The solution in block layout (warm start of the next step).
    info : dict
        Solver-specific details (backend, residuals, per-block iterations, ...).
    """

    u: np.ndarray
    cost: float
    status: Status
    message: str = ""
    iterations: int = 0
    evaluations: int = 0
    solve_time: float = 0.0
    x_pred: np.ndarray | None = None
    blocks: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        if type(self.status) is not Status:  # Enum's call costs as much for a member
            self.status = Status(self.status)

    @property
    def success(self) -> bool:
        """``status.success``: the input may be applied."""
        return self.status.success

    @property
    def u0(self) -> np.ndarray:
        """The input to apply now: the first segment."""
        return self.u[0]


class Solver:
    """Base of every solver of the step problem.

    Subclasses set ``name`` and ``capabilities``, take their options as
    keyword arguments of ``__init__`` (validated there; the option names are what
    configs accept in ``[controller.<name>]``) and implement :meth:`solve`.
    """

    name: str = "solver"
    capabilities: Capabilities = Capabilities()

    def setup(self, ocp) -> None:
        """Prepare for the problems of ``ocp`` (an :class:`~slmpc.problem.OCP`): sizes
        are known from here on, so workspaces can be made once. The default keeps it."""
        self.ocp = ocp

    def solve(self, problem, warm=None, budget: float | None = None, u_start=None) -> SolveResult:
        """Solve one step problem.

        Parameters
        ----------
        problem : LinearProblem or NonlinearProblem
        warm : (J, S, nb) array, optional
            Warm start (the previous solution, shifted by one step).
        budget : float, optional
            Seconds this solve may take (anytime solvers); ``None``: the solver's own.
        u_start : (nu,) array, optional
            The input being applied now; default ``problem.u_start``.
        """
        raise NotImplementedError

    def reset(self) -> None:
        """Forget what earlier solves left (warm data, random stream position)."""


__all__ = ["Capabilities", "FALLBACK_STATUSES", "SolveResult", "Solver", "Status"]
