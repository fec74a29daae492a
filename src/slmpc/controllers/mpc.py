"""The MPC controller of section 3.4: linearize, solve the finite-horizon problem, apply.

Each call of :meth:`MPC.step`

(i)   linearizes the model at the measured state (chapter 4) and discretizes it over
      ``dt`` (or, with ``linearization="none"``, keeps the full nonlinear model),
(ii)  solves the finite-horizon quadratic problem (3.7) over ``horizon`` steps with the
      input held on ``segments`` pieces,
(iii) returns the first piece's input, to apply for the next ``dt``.

The problem itself (model, horizon, weights, bounds, linearization) is an
:class:`~slmpc.problem.OCP`, set up once; the controller keeps the loop around it: the
warm start, the time budget and its reserve, the fallback policies and the records.

Wrap the arm with :func:`slmpc.robots.inner_pd` first to get the section-3.4 form
(MPC chooses the low-gain PD's setpoint); on a bare arm the same machinery is MPC on
torques.

Never a bad command
-------------------
Whatever happens inside a step, :meth:`MPC.step` returns a finite input inside
``[u_min, u_max]`` and its :class:`StepRecord` says what happened:

=================== ======================================================================
status              meaning
=================== ======================================================================
solver's            the solver's input was applied (``"solved"``, ``"completed"``,
                    ``"time_limit"``: a :class:`~slmpc.solvers.Status` whose ``success``
                    holds)
``"fallback"``      a numerical failure: the model, its linearization or discretization gave
                    NaN/inf or a singular matrix (``LinAlgError``, ``ArithmeticError``,
                    :class:`~slmpc.errors.NonFiniteModelError`), or the solver did not solve
                    (OSQP not solved, every GA candidate diverged: its status and message are
                    quoted); the fallback policy chose ``u``
``"invalid_state"`` the measured state held NaN/inf and ``on_invalid_state="fallback"``
``"error"``         any other exception inside the step (most likely a bug, in slmpc or in a
                    user model): the fallback input, the exception's type and text in the
                    message, its traceback logged once per type on the ``slmpc`` logger;
                    ``on_error="raise"`` re-raises it instead
=================== ======================================================================

A bad *argument* (wrong shape or type of ``x`` or ``x_goal``, a non-finite goal) is
the caller's error and raises a typed exception from :mod:`slmpc.errors`.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .._validate import as_array, as_state, checked_keywords, positive_float, positive_int
from ..errors import (ArgumentTypeError, NonFiniteModelError, NonFiniteStateError, ParameterError, SolverError,
                      unknown_keyword, unknown_option)
from ..models.base import Model
from ..reference import Reference
from ..problem import OCP, LinearProblem, shift_segments
from ..problem.limits import violation
from ..solvers import SolveResult, Status, solver_class, solver_options, solvers_for
from ..solvers.qp import QPSolver
from .records import StepRecord

logger = logging.getLogger("slmpc")

#: fallback policies, and the order each tries when its own input is not available
FALLBACKS = ("hold", "equilibrium", "zero")
_FALLBACK_ORDER = {"hold": ("hold", "equilibrium", "zero"), "equilibrium": ("equilibrium", "hold", "zero"),
                   "zero": ("zero", "hold", "equilibrium")}
INVALID_STATE_POLICIES = ("raise", "fallback")
ERROR_POLICIES = ("fallback", "raise")
#: the share of steps a time budget aims to hold, and the reserve's adaptation step
#: (a fraction of the budget)
BUDGET_QUANTILE = 0.99
BUDGET_QUANTILE_STEP = 0.01
#: failures of the numerics (not of the code): the step falls back with status "fallback"
NUMERICAL_FAILURES = (np.linalg.LinAlgError, ArithmeticError, SolverError, RuntimeWarning)
#: the controller's own options (beside the OCP's fields and the solver's options)
CONTROLLER_OPTIONS = ("solver", "fallback", "on_invalid_state", "on_error", "history", "time_budget", "split")

__all__ = ["CONTROLLER_OPTIONS", "FALLBACKS", "MPC", "shift_segments"]


class MPC:
    """Successive-linearization MPC.

    Parameters
    ----------
    model : Model
        The controller's model (may differ from the plant).
    linearization : str
        ``"coupled_torque"`` (default, eq. 4.4), ``"fixed_state"`` (4.2), ``"taylor"``
        or ``"none"`` (full nonlinear model, section 3.3).
    solver : str
        ``"ga"`` (section 5.1), ``"ga_numba"`` (the same GA compiled) or ``"qp"``
        (exact, for linearized models).
    dt : float
        Control period and prediction step [s].
    horizon : int
        Prediction steps ``H``.
    segments : int
        Pieces of constant input over the horizon (the thesis's ``S``), ``1 <= S <= H``.
    Q : scalar, (nx,) or (nx, nx), optional
        State weight (positive semi-definite); default identity.
    R : scalar, (nu,) or (nu, nu), optional
        Input weight on ``u - u_goal`` (positive definite); default ``1e-3 I``.
    Q_f : scalar, (nx,) or (nx, nx), optional
        Terminal weight; default ``Q``.
    u_min, u_max : float or (nu,) array, optional
        Input bounds; default the model's. ``-inf``/``+inf`` (unbounded) are allowed;
        the command is finite all the same.
    discretization : str
        ``"zoh"`` (exact, default) or ``"euler"``.
    integrator : str
        Rollout of the nonlinear model for ``linearization="none"``: ``"rk4"`` or ``"euler"``.
    fallback : str
        The input returned when a step fails (module docstring), always finite and
        inside the bounds:

        ``"hold"`` (default)
            the last command returned. It is what a successful solve chose one
            ``dt`` ago, so the command stays continuous (no step in torque or setpoint
            at a transient failure), and under an inner PD (section 3.4) a held
            setpoint is a stable equilibrium of the arm. Before the first command,
            ``"equilibrium"``. On a bare torque arm a held torque does not stabilize:
            prefer ``"equilibrium"`` or ``"zero"`` there for long outages.
        ``"equilibrium"``
            the goal's equilibrium input. On an :class:`~slmpc.models.InnerPD` model
            this is the inner PD alone commanding the goal (the baseline
            :class:`~slmpc.controllers.Setpoint`); on a torque arm the torque
            ``g(q_goal)``; on a soft arm the goal's holding pressures.
        ``"zero"``
            no effort: zero torque on a torque arm; ``u = 0`` on a soft arm, which
            vents both tubes (``p_in = 0``) under direct pressure control (with an
            inner pressure PD its terms remain, as ``u`` cannot go below 0); on an
            ``InnerPD`` model the *current joint angles* are commanded, so the PD
            only brakes (``tau = -K_d q' + g_hat(q)``) and the arm comes to rest where
            it is; on other models ``u = 0``.

        When the policy's input is not available (nothing held yet, the goal's
        equilibrium cannot be computed, the angles are NaN) the next in the order
        hold -> equilibrium -> zero is used (cyclically from the chosen one); the
        result is projected onto the bounds (NaN entries replaced by 0 first).
    on_invalid_state : str
        A measured state holding NaN/inf: ``"raise"`` (default) a
        :class:`~slmpc.errors.NonFiniteStateError`; ``"fallback"`` returns the
        fallback input with status ``"invalid_state"``.
    on_error : str
        An unexpected exception inside a step (not a numerical failure, see the module
        docstring): ``"fallback"`` (default) returns the fallback input with status
        ``"error"`` and logs the traceback once per exception type; ``"raise"``
        re-raises it (for development).
    history : int or None
        Keep only about the last ``history`` step records (between ``history`` and
        ``2 history``; the list is trimmed in halves) so a long-running controller
        uses bounded memory; ``None`` (default) keeps every record. The counters
        (``steps``, ``overruns``, ``fallbacks``, ...) count every step either way.
    linearize_along : str
        ``"start"`` (default): the model linearized at the measured state for the whole
        horizon (the thesis's); ``"trajectory"`` (Fixed State, Taylor): each prediction
        step linearized at the last plan's prediction shifted by one step, a time-varying
        model (:mod:`slmpc.problem.ltv`), as real-time-iteration schemes do.
    terminal : str
        ``"Q_f"`` (default) or ``"lqr"``: the terminal weight is the Riccati
        cost-to-go of the model linearized at the goal (:class:`~slmpc.problem.OCP`),
        which stabilizes short horizons on open-loop unstable arms.
    split : bool
        The real-time-iteration split (:meth:`~slmpc.controllers.mpc.MPC.prepare`, :meth:`~slmpc.controllers.mpc.MPC.feedback`): the step is
        linearized, discretized and condensed at the state the last plan predicts, before
        the measurement arrives, and the measurement only enters the QP's gradient, so
        the latency from measurement to command is the QP alone. Off by default
        (``feedback`` is then ``step``); the exact QP on time-invariant blocks, without
        an estimator.
    coupling_iterations : int
        Under Coupled Torque: cooperative iterations after the frozen-coupling solve,
        each lowering the coupled (Fixed-State) cost with the joints still solved
        apart (:mod:`slmpc.solvers.cooperative`); the iterated form holds on strongly
        coupled chains where the frozen one fails. 0 (default): the thesis's frozen
        coupling exactly.
    coupling_coordinates : str
        The inputs the cooperative iterations step each joint in: ``"input"``
        (default, the model's own) or ``"mass"``, the model's mass-normalized
        coordinates (:meth:`~slmpc.models.base.Model.input_coordinates`), in which a
        torque-driven chain's joints are nearly independent (:class:`~slmpc.problem.OCP`);
        needs ``solver="qp"``.
    coupling_model : str
        The coupled model the iterations descend on: ``"fixed_state"`` (default, formed:
        ``O(H N^2)`` an iteration) or ``"semi_implicit"``, a planar chain's Fixed-State
        model stepped semi-implicitly and applied in ``O(N)`` a step, so each iteration is
        ``O(H N)`` (:mod:`slmpc.problem.chain_coupling`); the QP runs it compiled.
    time_budget : float or None
        Seconds for the whole step, for an anytime solver (the GAs): the solver gets
        what transcription left of it, less a reserve for what may follow its last
        generation (wrap-up, a slower generation, the machine's jitter): a running
        estimate of the 99th percentile of how far past its own budget the solver
        ended (stochastic quantile tracking, at most a quarter of the budget), so
        that about 99 % of steps end inside the budget wherever the code runs. Steps
        over the budget are counted (``budget_overruns``). ``None`` (default): off.
    estimator : None, "kalman" or an estimator
        Offset-free MPC (:mod:`slmpc.estimation`): each step the estimator turns the
        measurement into a state and joint-disturbance estimate; the prediction
        carries the disturbance and the cost aims at the equilibrium under it, so a
        constant disturbance or model error leaves no steady offset. ``step(y,
        x_goal)`` then takes the estimator's measurement ``y`` (``(ny,)``: the joint
        angles by default). ``None`` (default): ``step`` takes the full state.
    q_min, q_max, qd_max : float or (n,) array, optional
        Joint limits on the prediction, ``q_min <= q <= q_max``, ``|q'| <= qd_max``;
        with ``limits`` ``"soft"`` or ``"hard"`` they default to the model's own (a
        URDF's position and velocity limits). Each record says how far the measured
        state and the prediction lay past them (:class:`StepRecord`).
    limits : str
        ``"none"`` (default), ``"soft"`` (an exact L1 penalty with slacks in the QP,
        always feasible: a disturbance that pushes the arm past a limit never makes a
        step infeasible) or ``"hard"`` (constraints; a step no plan can keep them in
        falls back). The GAs add the penalty to each candidate's cost either way
        (:mod:`slmpc.problem.limits`).
    limit_weight : float, optional
        The penalty weight ``rho`` (cost per unit of violation per step); exact when
        it exceeds the hard constraints' largest multiplier; default
        :data:`~slmpc.problem.limits.DEFAULT_LIMIT_WEIGHT`.
    **options
        Solver options, e.g. for the GA ``population``, ``generations``, ``parents``,
        ``elite``, ``elitism``, ``mutation_rate``, ``mutation_scale``, ``seed``.

    Attributes
    ----------
    ocp : OCP
        The problem description (every argument above but the controller's own).
    data : OCPData
        The per-step workspace, made at set-up and on :meth:`reset`.
    solver : Solver
    records : list of StepRecord
        One per call of :meth:`~slmpc.controllers.mpc.MPC.step` (the last ones only, with ``history``).
    last_result : SolveResult or None
    steps : int
        Steps since the last reset.
    overruns : int
        Steps whose linearize + solve time exceeded ``dt``; see ``overrun_fraction``.
    budget_overruns : int
        Steps whose linearize + solve time exceeded ``time_budget`` (0 without one).
    fallbacks : int
        Steps that returned a fallback input (status ``"fallback"``,
        ``"invalid_state"`` or ``"error"``).
    """

    @checked_keywords
    def __init__(self, model: Model, linearization: str = "coupled_torque", solver: str = "ga",
                 dt: float = 0.02, horizon: int = 25, segments: int = 5, Q=None, R=None, Q_f=None,
                 u_min=None, u_max=None, discretization: str = "zoh", integrator: str = "rk4",
                 fallback: str = "hold", on_invalid_state: str = "raise", on_error: str = "fallback",
                 history: int | None = None, time_budget: float | None = None, estimator=None,
                 coupling_iterations: int = 0, linearize_along: str = "start", split: bool = False,
                 terminal: str = "Q_f", q_min=None, q_max=None, qd_max=None, limits: str = "none",
                 limit_weight=None, coupling_coordinates: str = "input", coupling_model: str = "fixed_state",
                 **options):
        self.ocp = OCP.create(model, linearization=linearization, dt=dt, horizon=horizon, segments=segments,
                              Q=Q, R=R, Q_f=Q_f, u_min=u_min, u_max=u_max, discretization=discretization,
                              integrator=integrator, coupling_iterations=coupling_iterations,
                              linearize_along=linearize_along, terminal=terminal, q_min=q_min, q_max=q_max,
                              qd_max=qd_max, limits=limits, limit_weight=limit_weight,
                              coupling_coordinates=coupling_coordinates, coupling_model=coupling_model)
        for label, value, choices in (("fallback", fallback, FALLBACKS),
                                      ("on_invalid_state", on_invalid_state, INVALID_STATE_POLICIES),
                                      ("on_error", on_error, ERROR_POLICIES)):
            if not isinstance(value, str) or value not in choices:
                raise unknown_option(label, value, choices)
        cls = solver_class(solver)
        valid = solver_options(solver) - {"time_budget"}
        for key in options:
            if key not in valid:
                exc = unknown_keyword("MPC", key, [*OCP.fields(), *CONTROLLER_OPTIONS, *valid])
                exc.args = (f"{exc.args[0]}; options of solver {solver!r}: {', '.join(sorted(valid))}",)
                raise exc
        if self.ocp.nonlinear and not cls.capabilities.nonlinear:
            raise ArgumentTypeError(
                f"solver {solver!r} needs a linearized model; linearization='none' (the full nonlinear model) "
                f"needs one of the solvers {', '.join(repr(n) for n in solvers_for(nonlinear=True))}")
        if self.ocp.coupling_coordinates != "input" and solver != "qp":
            raise ArgumentTypeError(f"coupling_coordinates={self.ocp.coupling_coordinates!r} steps the joints by "
                                    f"Newton steps on the coupled QP; it needs solver='qp', got {solver!r}")
        if self.ocp.coupling_iterations and not cls.capabilities.coupling_iterations:
            raise ArgumentTypeError(
                f"coupling_iterations needs a solver that iterates the coupling "
                f"({', '.join(repr(n) for n, c in _capable('coupling_iterations'))}); solver {solver!r} is not one")
        if time_budget is not None:
            if not cls.capabilities.anytime:
                raise ArgumentTypeError(
                    f"time_budget needs an anytime solver ({', '.join(repr(n) for n, c in _anytime())}); "
                    f"solver {solver!r} is not one")
            time_budget = positive_float(time_budget, "time_budget")
        self.time_budget = time_budget
        self.solver_name = solver
        self.fallback = fallback
        self.on_invalid_state = on_invalid_state
        self.on_error = on_error
        self.history = None if history is None else positive_int(history, "history")
        self.solver = cls(**options)
        self.solver.setup(self.ocp)
        self.estimator = self._estimator(estimator)
        if not isinstance(split, (bool, np.bool_)):
            raise ArgumentTypeError(f"split must be a bool, got {type(split).__name__} {split!r}")
        self.split = bool(split)
        self._prepared = None
        self._logged: set[type] = set()
        self._limit_bounds = self.ocp.state_bounds() if self.ocp.limits != "none" else None
        self.reset()

    # the description's fields, read through (the OCP is the one place they live)
    model = property(lambda self: self.ocp.model, doc="The controller's model (``OCP.model``).")
    linearization = property(lambda self: self.ocp.linearization, doc="The step model (``OCP.linearization``).")
    dt = property(lambda self: self.ocp.dt, doc="Control period and prediction step [s].")
    horizon = property(lambda self: self.ocp.horizon, doc="Prediction steps ``H``.")
    segments = property(lambda self: self.ocp.segments, doc="Input segments ``S``.")
    Q = property(lambda self: self.ocp.Q, doc="``(nx, nx)`` state weight (read-only).")
    R = property(lambda self: self.ocp.R, doc="``(nu, nu)`` input weight (read-only).")
    Q_f = property(lambda self: self.ocp.Q_f, doc="``(nx, nx)`` terminal weight (read-only).")
    u_min = property(lambda self: self.ocp.u_min, doc="``(nu,)`` lower input bounds (read-only).")
    u_max = property(lambda self: self.ocp.u_max, doc="``(nu,)`` upper input bounds (read-only).")
    discretization = property(lambda self: self.ocp.discretization, doc="``zoh`` or ``euler``.")
    integrator = property(lambda self: self.ocp.integrator, doc="``rk4`` or ``euler`` (full model).")

    # ------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start, the applied input, the records and counters; reseed the solver."""
        self.records: list[StepRecord] = []
        self.steps = 0
        self.overruns = 0
        self.budget_overruns = 0
        self.fallbacks = 0
        self.last_result: SolveResult | None = None
        self._u_prev: np.ndarray | None = None
        self.data = self.ocp.create_data()
        self.solver.reset()
        self.estimate = None
        self._prepared = None  # a prepared step belongs to the run that made it
        if getattr(self, "estimator", None) is not None:
            self.estimator.reset()
        self._given: float | None = None  # the solver's budget this step
        self._reserve = 0.0  # estimate of the 99th percentile of the solve time past it

    @property
    def overrun_fraction(self) -> float:
        """Fraction of the steps that overran ``dt`` (0 before the first step)."""
        return self.overruns / self.steps if self.steps else 0.0

    @property
    def budget_overrun_fraction(self) -> float:
        """Fraction of the steps whose linearize + solve time exceeded ``time_budget``."""
        return self.budget_overruns / self.steps if self.steps else 0.0

    def goal_input(self, x_goal: np.ndarray) -> np.ndarray:
        """The equilibrium input of ``x_goal``, clipped to the controller's bounds
        (:meth:`~slmpc.problem.ocp.OCP.goal_input`). Raises :class:`~slmpc.errors.NonFiniteModelError`
        when the model gives a non-finite one."""
        return self.ocp.goal_input(self.data, x_goal)

    def build_problem(self, x: np.ndarray, x_goal: np.ndarray, u_start: np.ndarray):
        """The step's problem at ``x`` (:meth:`~slmpc.problem.ocp.OCP.transcribe`): linearized and
        discretized, or nonlinear. Raises :class:`~slmpc.errors.NonFiniteModelError`
        when the linearization or its discretization holds NaN or infinity."""
        return self.ocp.transcribe(self.data, x, x_goal, u_start)

    # ------------------------------------------------------------------------------------
    #: :func:`slmpc.simulate` hands it a :class:`~slmpc.reference.Reference` and the time
    supports_reference = True

    @checked_keywords
    def step(self, x, x_goal, t: float | None = None) -> np.ndarray:
        """The input to apply for the next ``dt``.

        Parameters
        ----------
        x : (nx,) array, or (ny,) with an estimator
            Measured state; with an ``estimator``, its measurement (the joint angles
            by default). NaN/inf: see ``on_invalid_state``.
        x_goal : (nx,) array or Reference
            Goal state (finite), or a :class:`~slmpc.reference.Reference` to track:
            the prediction then follows it over the horizon
            (:meth:`~slmpc.problem.ocp.OCP.reference_window`).
        t : float, optional
            The step's time on the reference [s]; default ``steps * dt`` (the time
            since the last :meth:`reset`). Ignored for a fixed goal.

        Returns
        -------
        u : (nu,) array
            Finite and inside ``[u_min, u_max]``, always; ``records[-1]`` says whether
            the solver chose it or a fallback did, and why.

        Raises
        ------
        ShapeError, ArgumentTypeError
            ``x`` or ``x_goal`` of the wrong shape or type.
        ParameterError
            ``x_goal`` not finite.
        NonFiniteStateError
            ``x`` not finite, with ``on_invalid_state="raise"``.
        """
        nx = self.ocp.model.nx
        t0 = time.perf_counter()
        x_goal, window = self._goal(x_goal, t)
        try:
            x = as_state(x, "x", nx) if self.estimator is None else as_state(x, "y", self.estimator.ny)
        except NonFiniteStateError as exc:
            if self.on_invalid_state == "raise":
                raise
            state = self.estimate.x if self.estimator is not None and self.estimate is not None else x
            u, used = self._fallback(np.array(state, dtype=float), x_goal)
            return self._finish(u, None, Status.INVALID_STATE, f"{exc}; {used}", t0, t0)
        result, failure, status = None, "", Status.FALLBACK
        t1 = t0
        with np.errstate(all="ignore"):
            try:
                if window is False:
                    raise NonFiniteModelError("the reference window could not be computed at this time")
                x, disturbance = self._estimate(x)
                result, t1 = self._solve(x, x_goal, t0, disturbance, window)
            except NUMERICAL_FAILURES as exc:
                failure = f"{type(exc).__name__}: {exc}"
            except Exception as exc:  # noqa: BLE001 - never a bad command; reported, logged, or re-raised
                if self.on_error == "raise":
                    raise
                status, failure = Status.ERROR, f"unexpected {type(exc).__name__}: {exc}"
                self._log_once(exc, failure)
            if t1 == t0:
                t1 = time.perf_counter()
        if result is not None:
            # np.clip's own semantics (NaN kept, bounds u_min <= u_max), without its dispatch
            u = np.minimum(np.maximum(result.u0, self.ocp.u_min), self.ocp.u_max)
            if result.success and np.isfinite(u).all():
                self.last_result = result
                return self._finish(u, result, result.status, result.message, t0, t1, x)
            failure = (f"solver {self.solver_name!r} status {str(result.status)!r}: {result.message}"
                       if not result.success else f"solver {self.solver_name!r} returned a non-finite input")
        self.last_result = None
        u, used = self._fallback(x, x_goal)
        return self._finish(u, result, status, f"{failure}; {used}", t0, t1, x)

    # -- the real-time-iteration split ------------------------------------------------------
    def prepare(self, x_goal, t: float | None = None) -> bool:
        """Everything of the next step that does not need its measurement, done now.

        Linearizes and discretizes at the state the last plan predicts for the next step
        (with the command just returned), and condenses the QP, keeping how its gradient
        depends on the start state; :meth:`~slmpc.controllers.mpc.MPC.feedback` then only updates that gradient
        with the measured state and solves. Returns whether a step was prepared: the
        exact QP on time-invariant blocks without an estimator or joint limits, with ``split=True``
        (otherwise :meth:`~slmpc.controllers.mpc.MPC.feedback` runs :meth:`~slmpc.controllers.mpc.MPC.step`).
        With a :class:`~slmpc.reference.Reference`, ``t`` is the next step's time on it
        (default ``steps * dt``, the time :meth:`step` would use next), and
        :meth:`feedback` uses the preparation for that reference and time only.
        """
        self._prepared = None
        window = None
        if isinstance(x_goal, Reference):
            t = self.steps * self.ocp.dt if t is None else float(as_array(t, "t", ()))
            key = (id(x_goal), t)
            x_goal, window = self._goal(x_goal, t)
            if window is False:
                return False
        else:
            x_goal = as_array(x_goal, "x_goal", (self.ocp.model.nx,))
            key = x_goal.tobytes()
        if not self.split or self.estimator is not None or self.solver_name != "qp" or self.last_result is None \
                or self.last_result.x_pred is None or self.ocp.coupling_iterations or self.ocp.limits != "none":
            return False
        from ..solvers.qp import prepare_feedback

        x_next = np.asarray(self.last_result.x_pred[1], dtype=float)
        try:
            with np.errstate(all="ignore"):
                problem = self.ocp.transcribe(self.data, x_next, x_goal, self._u_prev, reference=window)
                if not isinstance(problem, LinearProblem):
                    return False
                warm = self.ocp.shift(self.data, self.last_result.blocks)
                self._prepared = (key, prepare_feedback(problem, warm, self.solver))
        except NUMERICAL_FAILURES:
            self._prepared = None
        return self._prepared is not None

    @checked_keywords
    def feedback(self, x, x_goal, t: float | None = None) -> np.ndarray:
        """The step's command from a measurement, after :meth:`~slmpc.controllers.mpc.MPC.prepare`: only the QP is
        solved (the latency from measurement to command); without a prepared step (or
        for another goal) this is :meth:`~slmpc.controllers.mpc.MPC.step`. Same guarantees and records as
        :meth:`~slmpc.controllers.mpc.MPC.step`."""
        prepared = getattr(self, "_prepared", None)
        self._prepared = None
        if isinstance(x_goal, Reference):
            t_now = self.steps * self.ocp.dt if t is None else float(as_array(t, "t", ()))
            if prepared is None or prepared[0] != (id(x_goal), t_now):
                return self.step(x, x_goal, t)
        else:
            x_goal = as_array(x_goal, "x_goal", (self.ocp.model.nx,))
            if prepared is None or prepared[0] != x_goal.tobytes():
                return self.step(x, x_goal)
        t0 = time.perf_counter()
        try:
            x = as_state(x, "x", self.ocp.model.nx)
        except NonFiniteStateError:
            return self.step(x, x_goal, t)
        with np.errstate(all="ignore"):
            try:
                result = prepared[1].solve(x)
            except NUMERICAL_FAILURES:
                result = None
        if result is None or not result.success:
            return self.step(x, x_goal, t)
        u = np.minimum(np.maximum(result.u0, self.ocp.u_min), self.ocp.u_max)  # np.clip without its dispatch
        if not np.isfinite(u).all():
            return self.step(x, x_goal, t)
        self.last_result = result
        return self._finish(u, result, result.status, result.message + " (prepared)", t0, t0, x)

    def _goal(self, x_goal, t):
        """``(x_goal (nx,), window)``: a fixed goal and no window, or a reference's
        point now and its window over the horizon (``False`` when the model failed
        on it: the step falls back)."""
        if not isinstance(x_goal, Reference):
            return as_array(x_goal, "x_goal", (self.ocp.model.nx,)), None
        x_goal.check_model(self.ocp.model)
        t = self.steps * self.ocp.dt if t is None else float(as_array(t, "t", ()))
        try:
            with np.errstate(all="ignore"):
                window = self.ocp.reference_window(self.data, x_goal, t)
            return window[0][0], window
        except NUMERICAL_FAILURES:
            return x_goal.states(self.ocp.model, [t])[0][0], False

    def _estimate(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(x, d)``: the measured state and no disturbance, or the estimator's."""
        if self.estimator is None:
            return y, None
        # the filter's prediction starts where the last step was transcribed: when both
        # use the model's factorization there, it is computed once
        kind = getattr(self.estimator, "linearization", None)
        if kind == "coupled_torque":  # it predicts with the last step's own block model
            self.estimate = self.estimator.update(y, self._u_prev, self.data.step_model, self.data.factorization)
        elif kind == "fixed_state" and self.data.factorization is not None:
            self.estimate = self.estimator.update(y, self._u_prev, self.data.factorization)
        else:
            self.estimate = self.estimator.update(y, self._u_prev)
        return self.estimate.x, (self.estimate.d if self.estimate.d.size else None)

    def _solve(self, x: np.ndarray, x_goal: np.ndarray, t0: float,
               disturbance: np.ndarray | None = None, window=None) -> tuple[SolveResult, float]:
        """Transcribe and solve one step; ``(result, time the transcription ended)``."""
        if self._u_prev is not None:
            u_start = self._u_prev
        else:
            u_start = self.goal_input(x_goal) if window is None else window[1][0]
        previous = self.last_result.blocks if self.last_result is not None else None
        if window is None and type(self.solver) is QPSolver \
                and getattr(self.estimator, "linearization", None) != "coupled_torque":
            # the compiled QP on a fixed goal: its arrays straight from the step model, no
            # problem object (OCP.direct_step; a Coupled-Torque estimator reads that
            # model's blocks, which it leaves out); None: the general path below
            arrays = self.ocp.direct_step(self.data, x, x_goal, u_start, disturbance)
            if arrays is not None:
                t1 = time.perf_counter()
                result = self.solver.solve_direct(arrays, self.data, self.ocp.shift(self.data, previous))
                if result is not None:
                    return result, t1
        guess = None
        if self.ocp.linearize_along == "trajectory" and self.last_result is not None \
                and self.last_result.x_pred is not None:
            guess = (self.last_result.x_pred, self.last_result.u)
        problem = self.ocp.transcribe(self.data, x, x_goal, u_start, disturbance, guess, window)
        t1 = time.perf_counter()
        warm = self.ocp.shift(self.data, previous)
        budget = None
        if self.time_budget is not None:
            # the budget is the whole step's: the solver gets what is left of it, less a
            # reserve for what follows its last generation
            budget = self._given = max(self.time_budget - (t1 - t0) - self._reserve, 1e-9)
        return self.solver.solve(problem, warm=warm, budget=budget), t1

    def _log_once(self, exc: Exception, failure: str) -> None:
        if type(exc) not in self._logged:
            self._logged.add(type(exc))
            logger.error("MPC.step: %s; returning the %r fallback input (further %s are not logged)",
                         failure, self.fallback, type(exc).__name__, exc_info=True)

    def _finish(self, u, result, status: Status, message: str, t0: float, t1: float, x=None) -> np.ndarray:
        t2 = time.perf_counter()
        elapsed = t2 - t0
        self.overruns += elapsed > self.ocp.dt
        if self.time_budget is not None:
            self.budget_overruns += elapsed > self.time_budget
            if result is not None and result.status is Status.TIME_LIMIT and self._given is not None:
                # Robbins-Monro quantile tracking: settles where 1 % of the tails exceed it
                step = BUDGET_QUANTILE_STEP * self.time_budget
                late = (t2 - t1 - self._given) > self._reserve
                self._reserve += step * (BUDGET_QUANTILE if late else BUDGET_QUANTILE - 1.0)
                self._reserve = min(max(self._reserve, 0.0), 0.25 * self.time_budget)
        success = status.success
        self.fallbacks += not success
        self._u_prev = u.copy()  # the caller may write into the array it gets
        self.records.append(StepRecord(
            self.steps, u, status, success, message,
            cost=result.cost if result is not None else float("nan"),
            linearize_time=t1 - t0, solve_time=t2 - t1,
            iterations=result.iterations if result is not None else 0,
            evaluations=result.evaluations if result is not None else 0,
            disturbance=None if self.estimate is None else self.estimate.d.copy(),
            **self._violations(x, result),
        ))
        self.steps += 1
        if self.history is not None and len(self.records) >= 2 * self.history:
            del self.records[: len(self.records) - self.history]
        return u

    def _violations(self, x, result) -> dict:
        """The record's limit violations: of the state the step started from (``x``, the
        estimate with an estimator) and the largest over the plan's prediction."""
        if self._limit_bounds is None:
            return {}
        lo, hi = self._limit_bounds
        out = {}
        if x is not None and np.shape(x) == lo.shape:
            out["limit_violation"] = violation(np.asarray(x, dtype=float), lo, hi)
        if result is not None and result.success and result.x_pred is not None:
            out["predicted_limit_violation"] = violation(result.x_pred[1:], lo, hi).max(axis=0)
        return out

    def _estimator(self, estimator):
        """The estimator: ``None``, ``"kalman"`` (defaults for this model and ``dt``) or
        an estimator object made for the same ``dt``."""
        if estimator is None:
            return None
        if isinstance(estimator, str):
            from ..estimation import ESTIMATORS

            if estimator not in ESTIMATORS:
                raise unknown_option("estimator", estimator, ESTIMATORS)
            return ESTIMATORS[estimator](self.ocp.model, self.ocp.dt)
        if not callable(getattr(estimator, "update", None)) or not hasattr(estimator, "ny"):
            raise ArgumentTypeError(f"estimator must be None, 'kalman' or an estimator with update(y, u) and ny "
                                    f"(slmpc.estimation), got {type(estimator).__name__}")
        if abs(float(estimator.dt) - self.ocp.dt) > 1e-12 * self.ocp.dt:
            raise ParameterError(f"estimator dt ({estimator.dt}) must equal the controller's dt ({self.ocp.dt})")
        return estimator

    # ------------------------------------------------------------------------------------
    def fallback_input(self, x=None, x_goal=None, policy: str | None = None) -> np.ndarray:
        """The input of a fallback policy (see ``fallback``): finite, inside the bounds.

        Parameters
        ----------
        x : (nx,) array, optional
            The measured state (may hold NaN; used by ``"zero"`` on an inner PD).
        x_goal : (nx,) array, optional
            The goal (used by ``"equilibrium"``).
        policy : str, optional
            Default: the controller's ``fallback``.

        Returns
        -------
        u : (nu,) array
        """
        return self._fallback(x, x_goal, policy)[0]

    def _fallback(self, x, x_goal, policy: str | None = None) -> tuple[np.ndarray, str]:
        """``(u, what)``: the fallback input and a phrase saying which policy gave it."""
        policy = self.fallback if policy is None else policy
        if not isinstance(policy, str) or policy not in FALLBACKS:
            raise unknown_option("fallback", policy, FALLBACKS)
        nu = self.model.nu
        u, used = None, "zero input (no policy had one)"
        with np.errstate(all="ignore"):
            for name in _FALLBACK_ORDER[policy]:
                candidate = self._policy_input(name, x, x_goal)
                if candidate is not None and candidate.shape == (nu,) and np.all(np.isfinite(candidate)):
                    u = candidate
                    used = f"fell back to {name!r}" + ("" if name == policy else f" ({policy!r} had no input)")
                    break
        if u is None:
            u = np.zeros(nu)
        # bounds are never +inf below or -inf above (bounds_pair), so this is finite
        return np.clip(np.where(np.isfinite(u), u, 0.0), self.ocp.u_min, self.ocp.u_max), used

    def _policy_input(self, name: str, x, x_goal) -> np.ndarray | None:
        if name == "hold":
            return self._u_prev
        if name == "equilibrium":
            if x_goal is None:
                return None
            try:
                return self.goal_input(x_goal)
            except Exception:  # noqa: BLE001 - a fallback must not fail; the next policy is tried
                return None
        # "zero": no effort (what that is depends on the model: zero torque, vented
        # bladders, or for an inner loop the command that makes it only brake)
        return self.model.rest_input(x)


def _anytime():
    return _capable("anytime")


def _capable(capability: str):
    from ..solvers import SOLVERS

    return [(name, cls) for name, cls in SOLVERS.items() if getattr(cls.capabilities, capability)]
