"""The optimal-control problem of every control step, described once.

:class:`OCP` is the description: the model, the step ``dt``, the horizon and its
segments, the weights of eq. (3.7), the input bounds, and how each step's model is
made (linearization, discretization, integrator), and the joint limits on the
predicted states (:mod:`slmpc.problem.limits`). It validates itself once and
nothing mutates it (its arrays are read-only). What a step needs that does not change
between steps (the joint partition's block layout, each block's share of the weights
and bounds, the warm start's shift) is made once by :meth:`OCP.create_data`, the
workspace (the model/data split of Pinocchio and Crocoddyl). Every step,
:meth:`OCP.transcribe` turns the measured state, the goal and the input being applied
into the step problem a solver takes:

    ocp = OCP.create(model, linearization="coupled_torque", dt=0.02, horizon=25, ...)
    data = ocp.create_data()
    problem = ocp.transcribe(data, x, x_goal, u_start)      # a LinearProblem
    result = solver.solve(problem, warm=ocp.shift(data, previous.blocks))
"""

from __future__ import annotations

import math

import dataclasses
import inspect
from dataclasses import dataclass

import numpy as np

from .._validate import as_array, bounds_pair, positive_float, positive_int, weight_matrix
from ..discretization import DISCRETIZATIONS, DiscreteBlocks
from ..errors import ArgumentTypeError, NonFiniteModelError, ParameterError, ShapeError, unknown_option
from ..linearization import LINEARIZATIONS
from ..limits import check_ocp
from ..linearization.blocks import AffineBlocks, BlockIndex, full_block, partition_blocks
from ..models.base import Model
from ._coupled_torque_kernel import METHODS, OK, PADE6, PADE13, chain_coupled_torque_step, coupled_torque_step
from ._target_kernel import offset_target
from .chain_coupling import ChainCoupling, SemiImplicitStep, check_coupling_model
from .limits import StateLimits, joint_limits, state_bounds
from .step import LinearProblem, NonlinearProblem, segment_of_step, shift_matrix

#: the step models an OCP can transcribe: chapter 4's linearizations, or the full model
STEP_MODELS = (*LINEARIZATIONS, "none")
#: where the step's model is linearized
LINEARIZE_ALONG = ("start", "trajectory")
INTEGRATORS = ("rk4", "euler")
#: where the terminal weight comes from
TERMINALS = ("Q_f", "lqr")
#: the input coordinates of the cooperative iterations (coupling_iterations > 0)
COUPLING_COORDINATES = ("input", "mass")
#: under terminal="lqr", the weight is made again when the goal's positions moved more than this [rad]
LQR_REFRESH = 0.05


def require_finite(stage: str, **arrays) -> None:
    """Raise :class:`~slmpc.errors.NonFiniteModelError` naming ``stage`` and the array
    that holds NaN or infinity."""
    for name, arr in arrays.items():
        if not np.isfinite(arr).all():
            raise NonFiniteModelError(f"{stage} produced non-finite values in {name}")


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class OCP:
    """The finite-horizon problem each control step solves (description only).

    Build it with :meth:`OCP.create`, which validates every argument; the fields are
    then normalized (full weight matrices, ``(nu,)`` bounds) and read-only.

    Attributes
    ----------
    model : Model
        The controller's model.
    dt : float
        Control period and prediction step [s].
    horizon : int
        Prediction steps ``H``.
    segments : int
        Pieces of constant input over the horizon (the thesis's ``S``), ``1 <= S <= H``.
    Q, Q_f : (nx, nx) arrays
        State and terminal weights (positive semi-definite).
    R : (nu, nu) array
        Weight of ``u - u_goal`` (positive definite).
    u_min, u_max : (nu,) arrays
        Input bounds (``-inf``/``+inf`` allowed).
    linearization : str
        ``"coupled_torque"`` (eq. 4.4), ``"fixed_state"`` (4.2), ``"taylor"`` or
        ``"none"`` (the full nonlinear model, section 3.3).
    discretization : str
        ``"zoh"`` (exact) or ``"euler"`` (section 5.2's count), for linearized steps.
    integrator : str
        ``"rk4"`` or ``"euler"``: the rollout of the full model (``"none"``).
    linearize_along : str
        ``"start"`` (default): one model at the measured state for the whole horizon;
        ``"trajectory"`` (Fixed State, Taylor): each prediction step linearized at the
        last plan's prediction shifted by one step (:mod:`slmpc.problem.ltv`).
    coupling_iterations : int
        Under Coupled Torque: cooperative iterations that lower the coupled
        (Fixed-State) cost after the frozen-coupling solve (:mod:`slmpc.solvers.cooperative`);
        0 (default) is the thesis's frozen coupling exactly.
    coupling_coordinates : str
        The inputs the cooperative iterations step each joint in: ``"input"`` (default:
        the model's own, each joint's best response a box QP on its frozen block) or
        ``"mass"``: the model's :meth:`~slmpc.models.base.Model.input_coordinates` at the
        step's state (torques whose joint-space mass matrix is the identity), each joint
        stepped by Newton's step on its own block of the coupled Hessian there, cut at the
        bounds (the box step where that cut binds). On a torque-driven chain the joints'
        inputs are strongly coupled through ``D^-1``; in these coordinates hardly
        (``benchmarks/bench_coupled.py``, section ``conditioning``). Needs one input per
        joint, a model that declares the coordinates (rigid arms, the inner PD) and the QP.
    coupling_model : str
        The coupled model the cooperative iterations lower the cost of: ``"fixed_state"``
        (default: the Fixed-State model at the step's state, discretized as
        ``discretization`` says, formed: each iteration ``O(H N^2)``) or
        ``"semi_implicit"``: the same frozen model stepped by semi-implicit Euler
        (implicit in the joint PD and the friction, explicit in the Coriolis term) and
        applied without being formed, ``O(N)`` a step, so each iteration is ``O(H N)``
        and the set-up makes no ``2N x 2N`` exponential (:mod:`slmpc.problem.chain_coupling`).
        Planar chains (at torque level, or under an inner PD compensating their own
        gravity or none), ``coupling_coordinates="input"``, diagonal ``Q`` and ``R``.
    terminal : str
        ``"Q_f"`` (default): the terminal weight is ``Q_f``. ``"lqr"``: it is the
        infinite-horizon cost-to-go of the model linearized at the goal (the solution
        of the discrete algebraic Riccati equation with ``Q``, ``R`` and ``dt``; under
        Coupled Torque each joint's block of it), the standard stabilizing terminal
        cost: with it a short horizon holds an open-loop unstable arm (a torque-driven
        chain above its joints) where ``Q_f = Q`` lets it drift off. Made once per goal
        (again when the goal's positions move by more than 0.05 rad).
    q_min, q_max, qd_max : (n,) arrays
        Joint limits on the predicted states, ``q_min <= q <= q_max`` and
        ``|q'| <= qd_max`` (``+-inf``: no limit; all infinite with ``limits="none"``).
    limits : str
        ``"none"`` (default), ``"soft"`` (an exact L1 penalty with slacks: always
        feasible) or ``"hard"`` (constraints): :mod:`slmpc.problem.limits`.
    limit_weight : float
        The penalty weight ``rho``; exact when it exceeds the hard constraints'
        largest multiplier.
    """

    model: Model
    dt: float
    horizon: int
    segments: int
    Q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    linearization: str = "coupled_torque"
    discretization: str = "zoh"
    integrator: str = "rk4"
    coupling_iterations: int = 0
    linearize_along: str = "start"
    terminal: str = "Q_f"
    q_min: np.ndarray | None = None
    q_max: np.ndarray | None = None
    qd_max: np.ndarray | None = None
    limits: str = "none"
    limit_weight: float | None = None
    coupling_coordinates: str = "input"
    coupling_model: str = "fixed_state"

    @classmethod
    def create(cls, model: Model, linearization: str = "coupled_torque", dt: float = 0.02, horizon: int = 25,
               segments: int = 5, Q=None, R=None, Q_f=None, u_min=None, u_max=None, discretization: str = "zoh",
               integrator: str = "rk4", coupling_iterations: int = 0, linearize_along: str = "start",
               terminal: str = "Q_f", q_min=None, q_max=None, qd_max=None, limits: str = "none",
               limit_weight=None, coupling_coordinates: str = "input", coupling_model: str = "fixed_state") -> OCP:
        """A validated OCP. ``Q`` (default identity), ``R`` (default ``1e-3 I``) and
        ``Q_f`` (default ``Q``) may be scalars, diagonals or full matrices; ``u_min``
        and ``u_max`` default to the model's bounds. With ``limits="soft"`` or
        ``"hard"``, ``q_min``, ``q_max``, ``qd_max`` (numbers or ``(n,)`` arrays)
        default to the model's own joint limits (a URDF's) and ``limit_weight`` to
        :data:`~slmpc.problem.limits.DEFAULT_LIMIT_WEIGHT`
        (:func:`~slmpc.problem.limits.joint_limits`). Every bad argument is a typed
        error naming it (:mod:`slmpc.errors`)."""
        if not isinstance(model, Model):
            raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
        for label, value, choices in (("linearization", linearization, STEP_MODELS),
                                      ("discretization", discretization, DISCRETIZATIONS),
                                      ("integrator", integrator, INTEGRATORS)):
            if not isinstance(value, str) or value not in choices:
                raise unknown_option(label, value, choices)
        dt = positive_float(dt, "dt")
        horizon = positive_int(horizon, "horizon")
        segments = positive_int(segments, "segments")
        if segments > horizon:
            raise ParameterError(f"segments must be <= horizon ({horizon}), got {segments}")
        nx, nu = model.nx, model.nu
        check_ocp(nx, horizon, segments)  # before create_data makes the (S, S) shift
        Q = weight_matrix(1.0 if Q is None else Q, "Q", nx, what="a state", definite="semi")
        R = weight_matrix(1e-3 if R is None else R, "R", nu, what="an input", definite="positive")
        Q_f = Q.copy() if Q_f is None else weight_matrix(Q_f, "Q_f", nx, what="a state", definite="semi")
        lo, hi = bounds_pair(model.u_min if u_min is None else u_min, model.u_max if u_max is None else u_max, nu)
        coupling_iterations = positive_int(coupling_iterations, "coupling_iterations", 0)
        if coupling_iterations and linearization != "coupled_torque":
            raise ParameterError(f"coupling_iterations iterates Coupled Torque's coupling; linearization is "
                                 f"{linearization!r} (use coupling_iterations=0, or linearization='coupled_torque')")
        if not isinstance(linearize_along, str) or linearize_along not in LINEARIZE_ALONG:
            raise unknown_option("linearize_along", linearize_along, LINEARIZE_ALONG)
        if linearize_along == "trajectory" and linearization not in ("fixed_state", "taylor"):
            raise ParameterError(f"linearize_along='trajectory' linearizes Fixed State or Taylor along the last "
                                 f"prediction; linearization is {linearization!r}")
        if not isinstance(terminal, str) or terminal not in TERMINALS:
            raise unknown_option("terminal", terminal, TERMINALS)
        q_lo, q_hi, qd_hi, limits, limit_weight = joint_limits(model, q_min, q_max, qd_max, limits, limit_weight)
        if limits != "none" and coupling_iterations:
            raise ParameterError(f"coupling_iterations ({coupling_iterations}) iterate a box-constrained coupled "
                                 f"QP, which has no state limits; with limits={limits!r} use coupling_iterations=0")
        _check_coordinates(model, coupling_coordinates, coupling_iterations)
        check_coupling_model(model, coupling_model, coupling_iterations, coupling_coordinates, Q, R)
        return cls(model, dt, horizon, segments, _frozen(Q), _frozen(R), _frozen(Q_f), _frozen(lo), _frozen(hi),
                   linearization, discretization, integrator, coupling_iterations, linearize_along, terminal,
                   _frozen(q_lo), _frozen(q_hi), _frozen(qd_hi), limits, limit_weight, coupling_coordinates,
                   coupling_model)

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        """The names of the description's fields (what a config's ``[controller]``
        may set of it, with ``model`` coming from ``[robot]``)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @property
    def nonlinear(self) -> bool:
        """Whether each step keeps the full nonlinear model (``linearization="none"``)."""
        return self.linearization == "none"

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x_lo, x_hi)``, ``(nx,)``: the joint limits as bounds on the state
        (``+-inf`` where free, everywhere with ``limits="none"``)."""
        return state_bounds(self.model, self.q_min, self.q_max, self.qd_max)

    # ------------------------------------------------------------------------------------
    def create_data(self) -> OCPData:
        """The per-step workspace: everything constant across steps, made once."""
        model = self.model
        if self.linearization == "coupled_torque":
            index = partition_blocks(model.partition)
        else:
            index = full_block(model.nx, model.nu)
        pad_u = index.inputs < 0
        R = index.gather_matrix(self.R, "u", "u")
        R[:, np.arange(R.shape[1]), np.arange(R.shape[1])] += pad_u  # padded inputs: unit weight, fixed at 0
        lo = np.where(pad_u, 0.0, self.u_min[np.maximum(index.inputs, 0)])
        hi = np.where(pad_u, 0.0, self.u_max[np.maximum(index.inputs, 0)])
        blocks = {"Q": index.gather_matrix(self.Q, "x", "x"), "R": R, "Q_f": index.gather_matrix(self.Q_f, "x", "x"),
                  "lo": lo, "hi": hi}
        for arr in blocks.values():
            arr.flags.writeable = False
        data = OCPData(index=index, shift=shift_matrix(self.horizon, self.segments), **blocks)
        data.no_force = (np.zeros(model.nx), np.zeros(0))
        if self.linearization == "coupled_torque" and \
                (not self.coupling_iterations or self.coupling_model == "semi_implicit"):
            # a planar chain's blocks in O(N) (nothing downstream needs the dense model)
            data.chain_blocks = ChainCoupling.of(model) if _joint_blocks(index, model) else None
        if self.coupling_model == "semi_implicit":
            data.chain_coupling = check_coupling_model(model, self.coupling_model, self.coupling_iterations,
                                                       self.coupling_coordinates, self.Q, self.R)
            data.r_diag = np.ascontiguousarray(np.diag(self.R), dtype=float)
        data.no_refs = np.zeros((index.n_blocks, 1, index.inputs.shape[1]))
        scale = model.joint_force_scale() if self.linearization != "taylor" else None
        if scale is not None:
            scale = np.ascontiguousarray(scale, dtype=float)
            if scale.shape == (model.nu,) and model.nu == model.position_indices.size and np.isfinite(scale).all():
                data.force_scale = scale
        if self.limits != "none":
            x_lo, x_hi = self.state_bounds()
            hard = self.limits == "hard"
            data.state_limits = StateLimits.for_blocks(index, x_lo, x_hi, self.limit_weight, hard)
            data.full_limits = StateLimits.for_blocks(full_block(model.nx, model.nu), x_lo, x_hi,
                                                      self.limit_weight, hard)
        return data

    def goal_input(self, data: OCPData, x_goal: np.ndarray) -> np.ndarray:
        """The equilibrium input of ``x_goal``, clipped to the bounds (cached per goal).

        Raises :class:`~slmpc.errors.NonFiniteModelError` when the model gives a
        non-finite one.
        """
        key = np.asarray(x_goal, dtype=float).tobytes()
        if data.goal_key != key:
            u = np.clip(np.asarray(self.model.equilibrium_input(x_goal), dtype=float), self.u_min, self.u_max)
            require_finite("the model's equilibrium_input at x_goal", u_goal=u)
            u.flags.writeable = False
            data.goal_key, data.u_goal = key, u
        return data.u_goal

    def terminal_weight(self, data: OCPData, x_goal: np.ndarray, u_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(Q_f (nx, nx), Q_f by blocks (J, ns, ns))``: the given terminal weight, or
        under ``terminal="lqr"`` the Riccati cost-to-go at the goal (cached per goal;
        where the linearization there is not stabilizable, ``Q_f``)."""
        if self.terminal == "Q_f":
            return self.Q_f, data.Q_f
        cached = data.terminal_cache
        pos = self.model.position_indices
        if cached is None or np.abs(cached[0][pos] - np.asarray(x_goal)[pos]).max() > LQR_REFRESH:
            full = self._lqr(np.asarray(x_goal, dtype=float), np.asarray(u_goal, dtype=float))
            blocks = data.index.gather_matrix(full, "x", "x")
            for arr in (full, blocks):
                arr.flags.writeable = False
            cached = data.terminal_cache = (np.array(x_goal, dtype=float), full, blocks)
        return cached[1], cached[2]

    def _lqr(self, x_goal: np.ndarray, u_goal: np.ndarray) -> np.ndarray:
        import scipy.linalg

        A, B = self.model.jacobian(x_goal, u_goal)
        nx = self.model.nx
        Ad, Bd, _ = DISCRETIZATIONS["zoh"](A[None], B[None], np.zeros((1, nx)), self.dt)
        try:
            with np.errstate(all="raise"):
                P = scipy.linalg.solve_discrete_are(Ad[0], Bd[0], self.Q, self.R)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            return np.array(self.Q_f)
        if not np.all(np.isfinite(P)):
            return np.array(self.Q_f)
        return 0.5 * (P + P.T)

    def target(self, data: OCPData, x_goal: np.ndarray, disturbance: np.ndarray | None = None):
        """``(x_target, u_target)``: the goal and the input that holds it, under the
        estimated joint ``disturbance`` (:meth:`~slmpc.models.base.Model.equilibrium`); without one, the
        goal and its cached equilibrium input. Clipped to the bounds."""
        return self._target(data, x_goal, disturbance)[:2]

    def _target(self, data: OCPData, x_goal: np.ndarray, disturbance, refs=None):
        """:meth:`target` and whether ``refs`` (``(J, 1, nb)``, optional) holds the target
        input by blocks (the compiled target writes it too: :meth:`direct_step`'s
        ``u_refs``)."""
        if disturbance is None:
            return x_goal, self.goal_input(data, x_goal), False
        key = np.asarray(x_goal, dtype=float).tobytes()
        if data.sensitivity is None or data.sensitivity[0] != key:
            # clipping to the model's bounds, then to the problem's, is one clip to these
            lo = np.clip(self.model.u_min, self.u_min, self.u_max)
            hi = np.clip(self.model.u_max, self.u_min, self.u_max)
            linear = self.model.equilibrium_sensitivity(x_goal)
            if linear is not None:  # as the compiled target takes them
                linear = tuple(np.ascontiguousarray(a, dtype=float) for a in linear)
            data.sensitivity = (key, linear, lo, hi)
        linear = data.sensitivity[1]
        if linear is not None:  # the equilibrium is linear in d: no solve per step
            u_0, S = linear
            u_t = np.empty(u_0.shape[0])
            d = disturbance if _float_vector(disturbance, S.shape[1]) else as_array(disturbance, "disturbance",
                                                                                    (S.shape[1],))
            filled = refs is not None
            if not offset_target(u_0, S, d, data.sensitivity[2], data.sensitivity[3], data.index.inputs,
                                 u_t, refs if filled else data.no_refs):
                with np.errstate(all="ignore"):
                    u_t = u_0 + S @ d
                require_finite("the model's equilibrium under the disturbance", u_target=u_t)
            return np.asarray(x_goal, dtype=float), u_t, filled
        x_t, u_t = self.model.equilibrium(x_goal, disturbance)
        u_t = np.clip(np.asarray(u_t, dtype=float), self.u_min, self.u_max)
        require_finite("the model's equilibrium under the disturbance", x_target=x_t, u_target=u_t)
        return np.asarray(x_t, dtype=float), u_t, False

    def reference_window(self, data: OCPData, reference, t: float) -> tuple[np.ndarray, np.ndarray]:
        """``(x_path (H + 1, nx), u_path (H, nu))``: a :class:`~slmpc.reference.Reference`
        over the horizon of the step at time ``t`` [s].

        Step ``k`` aims at the reference state at ``t + k dt`` (positions, velocities,
        :meth:`Model.goal_state <slmpc.models.base.Model.goal_state>` elsewhere) with
        the input that follows it there (the reference's feed-forward, or
        :meth:`Model.tracking_input <slmpc.models.base.Model.tracking_input>`),
        clipped to the bounds. Points on the grid ``t = i dt`` are computed once per
        reference and kept in ``data`` (a step then computes one new point).
        """
        model, H, dt = self.model, self.horizon, self.dt
        cache = data.reference_cache
        if cache is None or cache[0] is not reference:
            reference.check_model(model)
            cache = data.reference_cache = (reference, {})
        points = cache[1]
        i0 = round(t / dt)
        on_grid = abs(t - i0 * dt) <= 1e-9 * max(1.0, abs(t))
        keys = range(i0, i0 + H + 1)
        if not on_grid or any(k not in points for k in keys):
            times = t + dt * np.arange(H + 1) if not on_grid else dt * np.asarray([k for k in keys if k not in points])
            x_r, xdot_r = reference.states(model, times)
            u_ff = reference.sample(times)[3]
            u_r = np.clip(u_ff, self.u_min, self.u_max) if u_ff is not None else \
                np.array([model.tracking_input(xk, xdk) for xk, xdk in zip(x_r, xdot_r)])
            require_finite("the reference", x_path=x_r, u_path=u_r)
            if not on_grid:
                return x_r, u_r[:H]
            if len(points) > 100_000:  # a very long run: forget the past
                points.clear()
            for k, xk, uk in zip((k for k in keys if k not in points), x_r, u_r):
                points[k] = (xk, uk)
        x_path = np.array([points[k][0] for k in keys])
        u_path = np.array([points[k][1] for k in keys[:-1]])
        return x_path, u_path

    def transcribe(self, data: OCPData, x: np.ndarray, x_goal: np.ndarray, u_start: np.ndarray | None = None,
                   disturbance: np.ndarray | None = None, guess=None, reference=None):
        """The step problem at the measured state ``x`` (step (i) of section 3.4).

        Parameters
        ----------
        data : OCPData
            From :meth:`create_data`.
        x, x_goal : (nx,) arrays
            Measured state and goal (checked by the caller).
        u_start : (nu,) array, optional
            The input being applied (Coupled Torque freezes the coupling with it, the
            Taylor expansion is taken at it); default the goal's equilibrium input.
        disturbance : (n,) array, optional
            An estimated constant joint force (offset-free MPC, :mod:`slmpc.estimation`):
            the prediction carries ``F(x) d`` as a constant of every linearization (or
            in the full model's rollout), and the cost aims at the equilibrium under it.
        guess : tuple, optional
            ``(x_pred (H + 1, nx), U (S, nu))``: the last step's plan, for
            ``linearize_along="trajectory"`` (without one the step is linearized at
            ``x`` as usual).
        reference : tuple, optional
            ``(x_path (H + 1, nx), u_path (H, nu))`` from :meth:`reference_window`:
            tracking; each prediction step aims at its own point (``x_goal`` is then
            ignored: the path's last point is the terminal goal). Under a
            disturbance the whole path is shifted by the correction of the target
            at its last point.

        Returns
        -------
        LinearProblem or NonlinearProblem

        Raises
        ------
        NonFiniteModelError
            The linearization or its discretization holds NaN or infinity (the stage
            and matrix are named).
        """
        path = None
        if reference is None:
            x_goal, u_goal = self.target(data, x_goal, disturbance)
        else:
            path = self._path(reference, disturbance)
            x_goal, u_goal = path[0][-1], path[1][-1]
        if u_start is None:
            u_start = u_goal if path is None else path[1][0]
        Q_f, Q_f_blocks = self.terminal_weight(data, x_goal, u_goal)
        if self.nonlinear:
            model = self.model if disturbance is None else Disturbed(self.model, disturbance)
            return NonlinearProblem(model, self.dt, self.integrator, x, x_goal, u_goal[None], self.Q, self.R,
                                    Q_f, self.u_min[None], self.u_max[None], self.horizon, self.segments,
                                    self.model.nx, self.model.nu, u_start, *_one_block(path),
                                    state_limits=data.full_limits)
        if self.linearize_along == "trajectory" and guess is not None:
            return self._along(data, x, x_goal, u_goal, u_start, disturbance, guess, path, Q_f)
        disc = self.discrete_model(data, x, u_start, disturbance)
        idx = data.index
        coupled = self._coupled(data, x, x_goal, u_goal, u_start, disturbance, path, Q_f) \
            if self.coupling_iterations else None
        blocks = (None, None) if path is None else \
            (idx.gather_state(path[0]).transpose(1, 0, 2).copy(), idx.gather_input(path[1]).transpose(1, 0, 2).copy())
        return LinearProblem(disc, idx.gather_state(x), idx.gather_state(x_goal), idx.gather_input(u_goal),
                             data.Q, data.R, Q_f_blocks, data.lo, data.hi, self.horizon, self.segments,
                             self.model.nx, self.model.nu, u_start, coupled, self.coupling_iterations, *blocks,
                             state_limits=data.state_limits, coordinates=self.coordinates(x) if coupled else None)

    def direct_step(self, data: OCPData, x: np.ndarray, x_goal: np.ndarray, u_start: np.ndarray | None = None,
                    disturbance: np.ndarray | None = None):
        """The arrays of :meth:`transcribe`'s problem for a compiled solve, without the
        :class:`~slmpc.problem.step.LinearProblem` around them: what a step on a fixed
        goal waits for, where building that object and reading it back cost as much
        as the linearization.

        Same arguments as :meth:`transcribe`. Returns ``(Ad, Bd, cd, x0, x_refs,
        u_refs, Q_f, coupled)`` by blocks (``x0 (J, ns)``, ``x_refs (J, 1, ns)``,
        ``u_refs (J, 1, nb)``, ``Q_f (J, ns, ns)``; the weights and bounds are
        ``data``'s), the same numbers as the problem's; ``coupled``, under iterated
        Coupled Torque, the coupled problem's ``(Ad, Bd, cd, x0, x_refs, u_refs, Q, R,
        Q_f, lo, hi)`` (one block) and the iterations' input coordinates
        (:meth:`coordinates`), else ``None``. ``None`` where the step needs
        :meth:`transcribe`: the nonlinear model, joint limits,
        a linearization along the trajectory, and whatever the compiled step model
        declines (``_step_model_compiled``; the NumPy path then names the
        failure). It leaves ``data.factorization`` as :meth:`transcribe` does and
        ``data.step_model`` empty: an estimator that predicts with the block model
        (``CoupledTorqueKalman``) needs :meth:`transcribe`.
        """
        if self.nonlinear or data.state_limits is not None or self.linearize_along == "trajectory" \
                or self.linearization not in LINEARIZATIONS:
            return None
        idx = data.index
        u_refs = np.empty((idx.n_blocks, 1, idx.inputs.shape[1])) if disturbance is not None else None
        x_goal, u_goal, gathered = self._target(data, np.asarray(x_goal, dtype=float), disturbance, u_refs)
        Q_f_full, Q_f = self.terminal_weight(data, x_goal, u_goal)
        u_start = u_goal if u_start is None else u_start
        blocks, factorization = self._step_kernel(data, x, u_start, disturbance)
        if blocks is None:
            return None
        coupled = None
        if self.coupling_iterations and self.coupling_model == "semi_implicit":  # applied, not formed: O(N)
            chain = data.chain_coupling.operator(x, disturbance, data.r_diag, self.dt)
            if chain is None:
                return None
            step = SemiImplicitStep(chain, data.chain_coupling, x.copy(), disturbance, self.dt,
                                    self.coupling_coordinates == "mass")
            coupled = (step, None, None, x[None], x_goal[None, None], u_goal[None, None], self.Q[None],
                       self.R[None], Q_f_full[None], self.u_min[None], self.u_max[None], None)
        elif self.coupling_iterations:  # the full Fixed-State model, as _coupled makes it
            full = data.coupled_index
            if full is None:
                full = data.coupled_index = full_block(self.model.nx, self.model.nu)
            disc = self._coupled_compiled(data, full, x, u_start, disturbance, factorization)
            if disc is None:
                return None
            coupled = (disc.Ad, disc.Bd, disc.cd, x[None], x_goal[None, None], u_goal[None, None], self.Q[None],
                       self.R[None], Q_f_full[None], self.u_min[None], self.u_max[None], self.coordinates(x))
        data.step_model = None
        # a fixed goal is gathered once; its target input moves with an estimated
        # disturbance (then the compiled target gathered it)
        refs = data.direct_refs
        x_key = x_goal.tobytes()
        if refs is None or refs[0] != x_key:
            refs = (x_key, idx.gather_state(x_goal)[:, None, :], None, None)
        if gathered:
            refs = (*refs[:2], None, u_refs)
        else:
            u_key = u_goal.tobytes()
            if refs[2] != u_key:
                refs = (*refs[:2], u_key, idx.gather_input(u_goal)[:, None, :])
        data.direct_refs = refs
        return blocks[3], blocks[4], blocks[5], idx.gather_state(x), refs[1], refs[3], Q_f, coupled

    def _path(self, reference, disturbance):
        """A reference window, checked, and shifted under a disturbance by the target's
        correction at its last point (exact for a path that ends at rest)."""
        x_path, u_path = (np.asarray(a, dtype=float) for a in reference)
        H, nx, nu = self.horizon, self.model.nx, self.model.nu
        if x_path.shape != (H + 1, nx) or u_path.shape != (H, nu):
            raise ShapeError(f"reference must be (x_path ({H + 1}, {nx}), u_path ({H}, {nu})), got "
                             f"{x_path.shape} and {u_path.shape}")
        if disturbance is not None:
            x_end = x_path[-1]
            x_t, u_t = self.model.equilibrium(x_end, disturbance)
            u_0 = self.model.equilibrium(x_end)[1]
            x_path = x_path + (np.asarray(x_t, dtype=float) - x_end)
            u_path = np.clip(u_path + (np.asarray(u_t, dtype=float) - u_0), self.u_min, self.u_max)
            require_finite("the reference under the disturbance", x_path=x_path, u_path=u_path)
        return x_path, u_path

    def _along(self, data: OCPData, x, x_goal, u_goal, u_start, disturbance, guess, path=None, Q_f=None):
        """The LTV step problem along the last plan shifted by one step (:mod:`.ltv`)."""
        from .ltv import LTVProblem

        x_pred, U = guess
        H, nx, nu = self.horizon, self.model.nx, self.model.nu
        seg = segment_of_step(H, self.segments)
        steps = U[seg]  # (H, nu): the last plan's input at each of its steps
        points = np.vstack([x[None], x_pred[2:H + 1], x_pred[H:H + 1]])[:H]  # shifted, the last repeated
        inputs = np.vstack([steps[1:], steps[-1:]])
        if self.linearization == "taylor":  # every point's terms at once (Model.taylor_terms_along)
            f, A, B = (np.asarray(t, dtype=float) for t in self.model.taylor_terms_along(points, inputs))
            c = f - np.einsum("kij,kj->ki", A, points) - np.einsum("kij,kj->ki", B, inputs)
        else:  # Model.factorized_along
            A, B, c = (np.asarray(t, dtype=float) for t in self.model.factorized_along(points))
        if disturbance is not None:
            for k in range(H):
                c[k] = c[k] + self.model.joint_force_term(points[k], disturbance)
        require_finite("the linearization along the trajectory", A=A, B=B, c=c)
        Ad, Bd, cd = DISCRETIZATIONS[self.discretization](A, B, c, self.dt)
        require_finite(f"discretization {self.discretization!r}", Ad=Ad, Bd=Bd, cd=cd)
        data.factorization = None
        Q_f = self.Q_f if Q_f is None else Q_f
        return LTVProblem(Ad, Bd, cd, x[None], np.asarray(x_goal, dtype=float)[None], u_goal[None], self.Q[None],
                          self.R[None], Q_f[None], self.u_min[None], self.u_max[None], H, self.segments, nx, nu,
                          u_start, *_one_block(path), state_limits=data.full_limits)

    def _coupled(self, data: OCPData, x, x_goal, u_goal, u_start, disturbance, path=None,
                 Q_f=None) -> LinearProblem:
        """The step on the full Fixed-State model (one block), from the factorization the
        Coupled-Torque transcription just made."""
        full = data.coupled_index
        if full is None:
            full = data.coupled_index = full_block(self.model.nx, self.model.nu)
        if self.coupling_model == "semi_implicit":
            # formed for the problem's predictions and NumPy path, applied for the compiled iterations
            x = np.ascontiguousarray(x, dtype=float)
            Ad, Bd, cd = data.chain_coupling.matrices(x, disturbance, self.dt)
            require_finite("the coupled model of iterated Coupled Torque", Ad=Ad, Bd=Bd, cd=cd)
            chain = data.chain_coupling.operator(x, disturbance, data.r_diag, self.dt)
            applied = None if chain is None else \
                SemiImplicitStep(chain, data.chain_coupling, x.copy(), disturbance, self.dt,
                                 self.coupling_coordinates == "mass")
            disc = DiscreteBlocks(Ad[None], Bd[None], cd[None], full, self.dt, "semi_implicit", applied)
        else:
            _, factorization = data.factorization
            disc = self._coupled_compiled(data, full, x, u_start, disturbance, factorization)
        if disc is None:  # the NumPy path: what the kernel declines, and the errors it names
            lin = LINEARIZATIONS["fixed_state"](self.model, x, u_start, factorization=factorization)
            c = lin.c
            if disturbance is not None:
                c = c + self.model.joint_force_term(x, disturbance, factorization)[None]
            Ad, Bd, cd = DISCRETIZATIONS[self.discretization](lin.A, lin.B, c, self.dt)
            require_finite("the coupled model of iterated Coupled Torque", Ad=Ad, Bd=Bd, cd=cd)
            disc = DiscreteBlocks(np.ascontiguousarray(Ad), np.ascontiguousarray(Bd), np.ascontiguousarray(cd), full,
                                  self.dt, self.discretization)
        Q_f = self.Q_f if Q_f is None else Q_f
        return LinearProblem(disc, x[None], np.asarray(x_goal, dtype=float)[None], u_goal[None], self.Q[None],
                             self.R[None], Q_f[None], self.u_min[None], self.u_max[None], self.horizon,
                             self.segments, self.model.nx, self.model.nu, u_start, None, 0, *_one_block(path))

    def _coupled_compiled(self, data: OCPData, full, x, u_start, disturbance, factorization) -> DiscreteBlocks | None:
        """Iterated Coupled Torque's coupled model (Fixed State's, one block) in one call of
        the step kernel, or ``None`` for the NumPy path (input it does not take as it
        comes, a non-finite value)."""
        method = METHODS.get(self.discretization)
        nx, nu = self.model.nx, self.model.nu
        if method is None or not _float_vector(x, nx) or not _float_vector(u_start, nu) or \
                not (isinstance(factorization, tuple) and len(factorization) == 3):
            return None
        A, B, c = factorization
        if not (_float_array(A, (nx, nx)) and _float_array(B, (nx, nu)) and _float_vector(c, nx)):
            return None
        extra, force = self._force(data, x, disturbance, factorization)
        if extra is None:
            return None
        *_, Ad, Bd, cd, status = coupled_torque_step(A, B, c, x, u_start, extra, force, full.states, full.inputs,
                                                     self.dt, method, PADE6, PADE13, False)
        return DiscreteBlocks(Ad, Bd, cd, full, self.dt, self.discretization) if status == OK else None

    def discrete_model(self, data: OCPData, x: np.ndarray, u_start: np.ndarray,
                       disturbance: np.ndarray | None = None) -> DiscreteBlocks:
        """The step's linearized model at ``(x, u_start)``, discretized over ``dt``;
        a joint ``disturbance`` adds the constant ``F(x) d`` to every block."""
        factorization = None
        if self.linearization in ("coupled_torque", "fixed_state", "taylor"):
            fast, factorization = self._step_model_compiled(data, x, u_start, disturbance)
            if fast is not None:
                return fast
            if factorization is None and self.linearization != "taylor":
                factorization = self.model.factorized(x)
        if self.linearization == "coupled_torque":
            lin = LINEARIZATIONS["coupled_torque"](self.model, x, u_start, index=data.index,
                                                   factorization=factorization)
        elif self.linearization == "fixed_state":
            lin = LINEARIZATIONS["fixed_state"](self.model, x, u_start, factorization=factorization)
        else:
            lin = LINEARIZATIONS[self.linearization](self.model, x, u_start)
        # the estimator of the next step linearizes at this state: it takes it from here
        data.factorization = None if factorization is None else (x, factorization)
        c = lin.c
        if disturbance is not None:
            # a constant over the step: under Coupled Torque part of the frozen coupling
            c = c + data.index.gather_state(self.model.joint_force_term(x, disturbance, factorization))
        require_finite(f"linearization {self.linearization!r}", A=lin.A, B=lin.B, c=c)
        Ad, Bd, cd = DISCRETIZATIONS[self.discretization](lin.A, lin.B, c, self.dt)
        require_finite(f"discretization {self.discretization!r}", Ad=Ad, Bd=Bd, cd=cd)
        # a Coupled-Torque estimator predicts with this very step model
        data.step_model = (x, lin, Ad, Bd, cd)
        return DiscreteBlocks(np.ascontiguousarray(Ad), np.ascontiguousarray(Bd), np.ascontiguousarray(cd),
                              lin.index, self.dt, self.discretization)

    def _step_model_compiled(self, data: OCPData, x, u_start, disturbance):
        """``(DiscreteBlocks or None, factorization or None)``: :meth:`discrete_model`
        under Coupled Torque, or Fixed State or Taylor (the one-block layout, no coupling
        frozen: the model's factorization, or the Jacobians and ``f - J_x x - J_u u``), in
        one compiled call (:mod:`slmpc.problem._coupled_torque_kernel`).

        ``None`` leaves the step to the NumPy path (the reference; given the
        factorization when one was made): for anything the kernel does not take as it
        comes (a start that is not a float ``(nx,)``/``(nu,)`` array, a factorization
        of other types or shapes) and whenever it met a non-finite value, so that the
        same typed error names the same stage and matrix as before.
        """
        blocks, factorization = self._step_kernel(data, x, u_start, disturbance)
        if blocks is None:
            return None, factorization
        Ab, Bb, cb, Ad, Bd, cd = blocks
        idx = data.index
        lin = AffineBlocks(Ab, Bb, cb, idx, self.model.nx, self.model.nu, self.linearization, x.copy(),
                           u_start.copy())
        data.step_model = (x, lin, Ad, Bd, cd)  # what the NumPy path leaves for the estimator (see there)
        return DiscreteBlocks(Ad, Bd, cd, idx, self.dt, self.discretization), factorization

    def _step_kernel(self, data: OCPData, x, u_start, disturbance):
        """``((Ab, Bb, cb, Ad, Bd, cd) or None, factorization or None)``: the compiled
        call of :meth:`_step_model_compiled`, which leaves ``data.factorization`` (see
        :meth:`discrete_model`) and nothing else."""
        method = METHODS.get(self.discretization)
        model = self.model
        nx, nu = model.nx, model.nu
        if method is None or not _float_vector(x, nx) or not _float_vector(u_start, nu):
            return None, None
        if data.chain_blocks is not None:
            blocks = self._chain_step_kernel(data, x, u_start, disturbance, method)
            if blocks is not None:
                data.factorization = None  # never formed: an estimator makes its own
                return blocks, None
        taylor = self.linearization == "taylor"
        if taylor:
            terms = model.taylor_terms(x, u_start)
            if not (isinstance(terms, tuple) and len(terms) == 3):
                return None, None
            f, A, B = terms
            if not (_float_vector(f, nx) and _float_array(A, (nx, nx)) and _float_array(B, (nx, nu))):
                f, A, B = (np.ascontiguousarray(t) if isinstance(t, np.ndarray) else t for t in terms)
                if not (_float_vector(f, nx) and _float_array(A, (nx, nx)) and _float_array(B, (nx, nu))):
                    return None, None
            c = f - A @ x - B @ u_start  # as the linearization stage makes it (the tests compare both paths)
            factorization = None  # the estimator's factorization is the model's, not these
        else:
            factorization = model.factorized(x)
            if not (isinstance(factorization, tuple) and len(factorization) == 3):
                return None, factorization
            A, B, c = factorization
            if not (_float_array(A, (nx, nx)) and _float_array(B, (nx, nu)) and _float_vector(c, nx)):
                return None, factorization
        extra, force = self._force(data, x, disturbance, factorization)
        if extra is None:
            return None, factorization
        idx = data.index
        coupled = self.linearization == "coupled_torque"
        *blocks, status = coupled_torque_step(A, B, c, x, u_start, extra, force, idx.states, idx.inputs, self.dt,
                                              method, PADE6, PADE13, coupled)
        if status != OK:
            return None, factorization
        data.factorization = None if factorization is None else (x, factorization)
        return blocks, factorization

    def _chain_step_kernel(self, data: OCPData, x, u_start, disturbance, method):
        """Coupled Torque's ``(Ab, Bb, cb, Ad, Bd, cd)`` of a planar chain in ``O(N)``
        (``slmpc.models._chain_ct``: ``diag(D^-1)``, ``diag(D^-1 C)`` and the model's
        right-hand side by recursions, the dense model never formed), the same blocks as
        :func:`coupled_torque_step` on the chain's factorization to rounding; ``None``
        where the dense path must decide (a disturbance without the force scale, ``D``
        not positive definite, a non-finite value: its errors name the stage)."""
        parts = data.chain_blocks
        force = data.no_force[1]
        if disturbance is not None:
            scale = data.force_scale
            if scale is None or not _float_vector(disturbance, scale.shape[0]):
                return None
            force = scale * disturbance
        arm = parts.arm
        *blocks, status = chain_coupled_torque_step(*parts.generators, arm.friction, arm._mu, arm.g, parts.kp,
                                                    parts.kd, parts.gain, parts.compensated, x, u_start, force,
                                                    data.index.states, self.dt, method, PADE6, PADE13)
        return blocks if status == OK else None

    def _force(self, data: OCPData, x, disturbance, factorization):
        """The step kernel's ``(extra, force)`` for a ``disturbance``: none, ``force = s d``
        (``data.force_scale``, with the model's factorization), or ``extra = F d``;
        ``(None, None)`` where ``F d`` is not a float ``(nx,)`` array."""
        if disturbance is None:
            return data.no_force
        scale = data.force_scale
        if scale is not None and factorization is not None and _float_vector(disturbance, scale.shape[0]):
            return data.no_force[0], scale * disturbance
        extra = self.model.joint_force_term(x, disturbance, factorization)
        if not _float_vector(extra, self.model.nx):
            return None, None
        return extra, data.no_force[1]

    def coordinates(self, x: np.ndarray) -> np.ndarray | None:
        """The cooperative iterations' input coordinates at ``x`` under
        ``coupling_coordinates="mass"`` (the model's :meth:`~slmpc.models.base.Model.input_coordinates`,
        ``(nu, nu)``, finite and invertible), else ``None``; ``None`` too where the model's
        are not (a mass matrix not positive definite there): that step iterates in the
        model's own inputs."""
        if self.coupling_coordinates != "mass":
            return None
        nu = self.model.nu
        try:
            T = self.model.input_coordinates(x)
            if not _float_array(T, (nu, nu)):
                T = np.ascontiguousarray(T, dtype=float)
        except (np.linalg.LinAlgError, ValueError, TypeError):
            return None
        if T.shape != (nu, nu) or not math.isfinite(T.sum()) or not (T.diagonal() != 0.0).all():
            return None
        return T

    def shift(self, data: OCPData, blocks: np.ndarray | None) -> np.ndarray | None:
        """The previous step's plan ``(J, S, nb)`` shifted by one step: the warm start
        (``None`` when there is none or its layout does not match)."""
        if blocks is None or blocks.shape != (data.n_blocks, self.segments, data.block_inputs):
            return None
        return np.matmul(data.shift, blocks)  # (S, S) @ (J, S, nb), broadcast over the blocks


@dataclass(eq=False)
class OCPData:
    """The per-step workspace of an :class:`OCP` (made by :meth:`OCP.create_data`).

    Attributes
    ----------
    index : BlockIndex
        The block layout of the step problems (the joint partition under Coupled
        Torque, one block otherwise).
    Q, Q_f : (J, ns, ns) arrays; R : (J, nb, nb) array
        Each block's share of the weights (read-only).
    lo, hi : (J, nb) arrays
        Input bounds per block, padding fixed to 0 (read-only).
    shift : (S, S) array
        The warm start's shift by one prediction step.
    goal_key, u_goal
        The last goal and its equilibrium input (a cache).
    factorization : tuple or None
        ``(x, (A, B, c))``: the model's factorization at the last transcribed state
        (Fixed State and Coupled Torque), which the estimator's next prediction reuses.
    step_model : tuple or None
        ``(x, AffineBlocks, Ad, Bd, cd)``: the last step's linearized and discretized
        model by blocks, the prediction model of a Coupled-Torque estimator.
    reference_cache : tuple or None
        ``(reference, {i: (x_r, u_r)})``: the points of the reference being tracked
        on the grid ``t = i dt`` (:meth:`OCP.reference_window`).
    terminal_cache : tuple or None
        ``(x_goal, Q_f, Q_f by blocks)`` under ``terminal="lqr"`` (:meth:`OCP.terminal_weight`).
    sensitivity : tuple or None
        ``(goal key, (u_0, S) or None)``: the goal's equilibrium input and its
        sensitivity to a joint disturbance (:meth:`Model.equilibrium_sensitivity
        <slmpc.models.base.Model.equilibrium_sensitivity>`), and the bounds the target
        is clipped to, for offset-free targets.
    direct_refs : tuple or None
        ``(goal key, x_refs, target input key, u_refs)``: the last goal and target input
        by blocks, as :meth:`OCP.direct_step` hands them on (a cache).
    coupled_index : BlockIndex or None
        The one-block layout of iterated Coupled Torque's coupled model (made on first use).
    no_force : tuple
        ``(zeros (nx,), empty (0,))``: the step kernel's ``extra`` and ``force`` without a
        disturbance (never written).
    no_refs : (J, 1, nb) array
        Scratch for the compiled target's input by blocks when it is not asked for.
    force_scale : (nu,) array or None
        The model's :meth:`~slmpc.models.base.Model.joint_force_scale` where the step
        kernel takes a disturbance as ``force = s d`` (finite, ``nu = n``, a
        factorization-based linearization), else ``None`` (``extra = F d``).
    state_limits, full_limits : StateLimits or None
        The joint limits in the block layout, and on the full state (one block: the
        nonlinear and trajectory-linearized problems); ``None`` with ``limits="none"``.
    chain_coupling : ChainCoupling or None
        Under ``coupling_model="semi_implicit"``: the chain's parts of the applied
        coupled model (:class:`~slmpc.problem.chain_coupling.ChainCoupling`).
    r_diag : (nu,) array or None
        ``R``'s diagonal, what that model's pass weighs the inputs with.
    chain_blocks : ChainCoupling or None
        Under Coupled Torque on a planar chain, where nothing downstream needs the dense
        model (no iterations, or ``coupling_model="semi_implicit"``): the chain's parts,
        from which each step's blocks come in ``O(N)`` (``OCP._chain_step_kernel``).
    """

    index: BlockIndex
    Q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    shift: np.ndarray
    goal_key: bytes | None = None
    u_goal: np.ndarray | None = None
    factorization: tuple | None = None
    step_model: tuple | None = None
    reference_cache: tuple | None = None
    terminal_cache: tuple | None = None
    sensitivity: tuple | None = None
    direct_refs: tuple | None = None
    coupled_index: BlockIndex | None = None
    state_limits: StateLimits | None = None
    full_limits: StateLimits | None = None
    no_force: tuple | None = None
    no_refs: np.ndarray | None = None
    force_scale: np.ndarray | None = None
    chain_coupling: object = None
    r_diag: np.ndarray | None = None
    chain_blocks: object = None

    @property
    def n_blocks(self) -> int:
        return self.index.n_blocks

    @property
    def block_inputs(self) -> int:
        return self.lo.shape[1]


def _check_coordinates(model: Model, coordinates, iterations: int) -> None:
    """``coupling_coordinates`` checked: a known value; ``"mass"`` with iterations to
    run, one input per joint (in order) and a model that declares the coordinates."""
    if not isinstance(coordinates, str) or coordinates not in COUPLING_COORDINATES:
        raise unknown_option("coupling_coordinates", coordinates, COUPLING_COORDINATES)
    if coordinates == "input":
        return
    if not iterations:
        raise ParameterError("coupling_coordinates='mass' sets the inputs of the cooperative iterations; with "
                             "coupling_iterations=0 there are none (set coupling_iterations >= 1)")
    inputs = partition_blocks(model.partition).inputs
    if inputs.shape != (model.nu, 1) or not np.array_equal(inputs[:, 0], np.arange(model.nu)):
        raise ParameterError(f"coupling_coordinates='mass' needs one input per joint, in order; model "
                             f"{model.name!r} has {model.nu} inputs on {inputs.shape[0]} joints")
    x = model.goal_state(np.zeros(model.position_indices.size))
    T = model.input_coordinates(x)
    if T is None or np.shape(T) != (model.nu, model.nu):
        raise ParameterError(f"coupling_coordinates='mass' needs the model's input_coordinates; model "
                             f"{model.name!r} declares none (rigid arms and the inner PD do)")


def _joint_blocks(index: BlockIndex, model: Model) -> bool:
    """Whether ``index`` is one block per joint, ``(q_j, q'_j)`` and input ``j`` (what the
    chain's ``O(N)`` blocks give)."""
    n = model.nu
    return model.nx == 2 * n and index.states.shape == (n, 2) and index.inputs.shape == (n, 1) and \
        np.array_equal(index.states[:, 0], np.arange(n)) and np.array_equal(index.states[:, 1], n + np.arange(n)) \
        and np.array_equal(index.inputs[:, 0], np.arange(n))


def _float_vector(v, n: int) -> bool:
    """Whether ``v`` is already a C-contiguous float ``(n,)`` array (no conversion needed)."""
    return type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (n,) and v.flags.c_contiguous


def _float_array(M, shape: tuple[int, int]) -> bool:
    """Whether ``M`` is already a C-contiguous float array of ``shape``."""
    return type(M) is np.ndarray and M.dtype == np.float64 and M.shape == shape and M.flags.c_contiguous


def _one_block(path) -> tuple:
    """``(x_path (1, H + 1, nx), u_path (1, H, nu))`` of a one-block problem, or
    ``(None, None)`` for a fixed goal."""
    if path is None:
        return None, None
    return np.asarray(path[0], dtype=float)[None], np.asarray(path[1], dtype=float)[None]


class Disturbed(Model):
    """A model under a constant joint force: ``f(x, u) + F(x) d`` (the full-model
    rollout of offset-free MPC). Everything else is the wrapped model's."""

    def __init__(self, model: Model, d: np.ndarray):
        self.base, self.d = model, np.asarray(d, dtype=float)
        self.nx, self.nu, self.name = model.nx, model.nu, model.name
        self.u_min, self.u_max, self.partition = model.u_min, model.u_max, model.partition
        # rigid and soft arms take an external joint torque in their (vectorized) dynamics
        self._tau_ext = "tau_ext" in inspect.signature(model.dynamics).parameters
        self.vectorized = bool(model.vectorized and self._tau_ext)

    def factorized(self, x):
        A, B, c = self.base.factorized(x)
        return A, B, c + self.base.joint_force_input(x) @ self.d

    def dynamics(self, x, u):
        if self._tau_ext:
            return self.base.dynamics(x, u, tau_ext=self.d)
        return self.base.dynamics(x, u) + self.base.joint_force_input(x) @ self.d
