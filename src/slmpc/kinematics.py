"""Forward and inverse kinematics of URDF arms: task-space goals.

A goal given as an end-effector pose (a frame's position, optionally its orientation)
becomes a joint goal here, for the controllers, which work in joint space:

>>> import numpy as np, slmpc
>>> from slmpc.kinematics import joint_goal, forward
>>> arm = slmpc.robots.load("panda")
>>> q_goal = joint_goal(arm, [0.4, 0.2, 0.5], "panda_hand_tcp", q_near=np.zeros(7))
>>> position, rotation = forward(arm, q_goal, "panda_hand_tcp")   # within 0.1 mm of the goal

Everything is computed by Pinocchio on the arm's own ``pinocchio.Model`` (its
``pin_model``, the reduced model of the controlled joints, locked joints folded in), so
the kinematics are those of the dynamics the controllers use.

- :func:`forward` gives a frame's world position and rotation, :func:`frame_jacobian`
  its ``(6, n)`` Jacobian in Pinocchio's ``LOCAL_WORLD_ALIGNED`` convention (linear
  velocity of the frame's origin, then angular velocity, both in world axes).
- :class:`InverseKinematics` solves for ``q`` by damped least squares with
  Levenberg-Marquardt's adaptive damping, inside the URDF's joint limits, from several
  starts (the first from ``q_near``, the others drawn at random within the limits from a
  seeded ``numpy.random.Generator``), and of the solutions that reach the tolerance
  returns the one nearest ``q_near``. A goal that no start reaches raises
  :class:`~slmpc.errors.UnreachableGoalError`. The search is local from each start, so
  that error can also mean a reachable goal every start missed (on the Panda, none of
  400 random pose goals with the default 12 starts); more ``restarts`` settle it.

Frames are named as in the URDF (links, joints, and Pinocchio's frames of fixed joints;
``forward(arm, q, "panda_hand_tcp")``). A model wrapping a URDF arm (an
:class:`~slmpc.models.inner_pd.InnerPD` of one) is accepted as the arm itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._optional import require
from ._validate import as_array, as_seed, checked_keywords, per_joint, positive_float, positive_int
from .errors import ArgumentTypeError, ParameterError, ShapeError, UnknownOptionError, UnreachableGoalError, closest
from .models.urdf import UrdfArm

#: how many valid frame names an unknown-frame message lists
_LISTED_FRAMES = 6
#: half-width [rad] of the range random starts are drawn from for a joint without limits
_UNBOUNDED_RANGE = np.pi


def _pin():
    return require("pinocchio", "slmpc.kinematics")


def urdf_arm(model) -> UrdfArm:
    """The :class:`~slmpc.models.urdf.UrdfArm` of ``model``: itself, or the arm it wraps.

    Parameters
    ----------
    model : UrdfArm, or a model with an ``arm`` attribute leading to one (``InnerPD``)

    Raises
    ------
    ArgumentTypeError
        When no URDF arm is found (a closed-form planar chain, a soft arm of one).
    """
    arm, seen = model, 0
    while not isinstance(arm, UrdfArm) and hasattr(arm, "arm") and seen < 8:
        arm, seen = arm.arm, seen + 1
    if not isinstance(arm, UrdfArm):
        raise ArgumentTypeError(
            "model must be a URDF arm (slmpc.robots.from_urdf, a URDF preset such as 'panda') or a model "
            f"wrapping one (inner_pd); got {type(model).__name__}, which has no frames to place"
        )
    return arm


def frame_index(model, frame) -> int:
    """Pinocchio's index of the frame named ``frame`` in ``model``'s ``pinocchio.Model``.

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
    frame : str
        A URDF link or joint name, or another frame Pinocchio made (``panda_hand_tcp``).

    Returns
    -------
    int

    Raises
    ------
    ArgumentTypeError
        When ``frame`` is not a string.
    UnknownOptionError
        When the model has no such frame; the message names the closest frame and a few
        valid ones (the bodies of the last joints first).
    """
    pin_model = urdf_arm(model).pin_model
    if not isinstance(frame, str):
        raise ArgumentTypeError(f"frame must be a frame name (str), got {type(frame).__name__} {frame!r}")
    if pin_model.existFrame(frame):
        return int(pin_model.getFrameId(frame))
    body = _pin().FrameType.BODY
    bodies = [f.name for f in reversed(pin_model.frames) if f.type == body]
    names = [f.name for f in pin_model.frames]
    listed = ", ".join(repr(b) for b in bodies[:_LISTED_FRAMES])
    raise UnknownOptionError(
        f"unknown frame {frame!r}{closest(frame, names)}; {urdf_arm(model).name} has {len(names)} frames, "
        f"among them {listed}"
    )


def _frame_inputs(model, q, frame):
    """``(arm, frame_id, q, configurations (m, n), workspace)`` of a kinematics call on
    ``q (..., n)``, checked."""
    arm = urdf_arm(model)
    fid = frame_index(arm, frame)
    q = as_array(q, "q")
    if q.ndim == 0 or q.shape[-1] != arm.n:
        raise ShapeError(f"q has shape {q.shape}, expected ({arm.n},) or (..., {arm.n}): "
                         f"one angle per joint of {arm.name} ({', '.join(arm.joint_names)})")
    return arm, fid, q, np.ascontiguousarray(q.reshape(-1, arm.n)), arm.pin_model.createData()


@checked_keywords
def forward(model, q, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """The world placement of ``frame`` at configuration ``q`` (forward kinematics).

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
    q : (n,) or (..., n) array
        Joint positions [rad or m]; stacked configurations give stacked placements.
    frame : str
        A frame of the model (a URDF link or joint name).

    Returns
    -------
    position : (3,) or (..., 3) array
        The frame's origin in the world frame [m].
    rotation : (3, 3) or (..., 3, 3) array
        Its orientation: the columns are the frame's axes in world coordinates.
    """
    pin = _pin()
    arm, fid, q, flat, data = _frame_inputs(model, q, frame)
    position = np.empty((flat.shape[0], 3))
    rotation = np.empty((flat.shape[0], 3, 3))
    for i, qi in enumerate(flat):
        pin.forwardKinematics(arm.pin_model, data, qi)
        placement = pin.updateFramePlacement(arm.pin_model, data, fid)
        position[i] = placement.translation
        rotation[i] = placement.rotation
    lead = q.shape[:-1]
    return position.reshape(lead + (3,)), rotation.reshape(lead + (3, 3))


@checked_keywords
def frame_jacobian(model, q, frame: str) -> np.ndarray:
    """The Jacobian of ``frame`` at ``q``, in world-aligned axes (``LOCAL_WORLD_ALIGNED``).

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
    q : (n,) or (..., n) array
        Joint positions.
    frame : str
        A frame of the model.

    Returns
    -------
    (6, n) or (..., 6, n) array
        Rows 0-2 map ``q'`` to the velocity of the frame's origin [m/s], rows 3-5 to the
        frame's angular velocity [rad/s], both in world coordinates: ``dp/dq`` is the
        first block, and ``R(q + dq) R(q)^T = exp([J_w dq]_x)`` to first order.
    """
    pin = _pin()
    arm, fid, q, flat, data = _frame_inputs(model, q, frame)
    out = np.empty((flat.shape[0], 6, arm.n))
    for i, qi in enumerate(flat):
        out[i] = pin.computeFrameJacobian(arm.pin_model, data, qi, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    return out.reshape(q.shape[:-1] + (6, arm.n))


def _rotation(value, name: str) -> np.ndarray:
    R = as_array(value, name)
    if R.shape != (3, 3):
        raise ShapeError(f"{name} has shape {R.shape}, expected (3, 3): a rotation matrix whose columns are the "
                         "frame's axes in world coordinates (pinocchio.rpy.rpyToMatrix makes one from roll, "
                         "pitch, yaw)")
    defect = float(np.abs(R.T @ R - np.eye(3)).max())
    if defect > 1e-6 or np.linalg.det(R) < 0:
        raise ParameterError(f"{name} must be a rotation matrix (R^T R = I, det R = +1), got one with "
                             f"max |R^T R - I| = {defect:.3g} and det R = {np.linalg.det(R):.6g}")
    return R


@dataclass(frozen=True)
class IKResult:
    """What :meth:`InverseKinematics.solve` returns: a configuration that reaches the goal.

    Attributes
    ----------
    q : (n,) array
        The joint configuration, inside the joint limits.
    position_error : float
        ``|p(q) - p_goal|`` [m].
    orientation_error : float
        Angle of ``R_goal^T R(q)`` [rad]; 0 when no orientation was asked for.
    iterations : int
        Damped least-squares iterations of the start that gave ``q``.
    total_iterations : int
        Iterations over every start run.
    restart : int
        Which start gave ``q``: 0 the start at ``q_near``, ``k >= 1`` the ``k``-th
        random start.
    starts : int
        How many starts were run.
    distance : float
        Weighted joint distance ``sqrt(sum w_j (q_j - q_near_j)^2)`` of ``q`` from ``q_near``.
    solutions : (k, n) array
        Every configuration that reached the tolerance (one per successful start), nearest
        ``q_near`` first: ``solutions[0]`` is ``q``.
    """

    q: np.ndarray
    position_error: float
    orientation_error: float
    iterations: int
    total_iterations: int
    restart: int
    starts: int
    distance: float
    solutions: np.ndarray


@dataclass(frozen=True)
class _Descent:
    """One start's outcome: where it ended, its errors and iterations."""

    q: np.ndarray
    position_error: float
    orientation_error: float
    iterations: int
    reached: bool
    cost: float


class InverseKinematics:
    """Joint configurations that place a frame at a goal position (and orientation).

    Built once per arm and frame (the description and a Pinocchio workspace); each
    :meth:`solve` is one goal.

    Method: damped least squares on the frame's error, with Levenberg-Marquardt's
    adaptive damping (the damping shrinks after a step that reduces the error as the
    linear model predicted and grows after one that does not, Nielsen's rule). The
    residual is the position error ``p(q) - p_goal`` [m], and with an orientation goal
    also ``w_o log3(R_goal^T R(q))`` (``w_o = orientation_weight`` [m/rad]); position and
    orientation are kept apart, not in one ``log6``, so the tolerance in metres means
    the same with or without an orientation. Each step respects the joint limits: a joint
    at a limit whose step would push it further is held and the step recomputed for the
    others, and what remains is clipped into the limits. A start stops once both errors
    are within tolerance, at ``max_iterations``, or when it stalls (a step shorter than
    ``1e-10`` rad, or damping ``1e12`` times the first step's curvature): a local minimum,
    which under the joint limits is usually a configuration pressed against one of them.

    Starts: the first at ``q_near``; then ``restarts`` random ones, the best placed of
    ``candidates`` configurations drawn uniformly within the limits (ranked by the same
    weighted residual), so that fewer starts are wasted in a far-off local minimum.

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
        The arm; its ``q_min``, ``q_max`` are the joint limits (URDF ``<limit>``).
    frame : str
        The frame to place (a URDF link or joint name, e.g. ``"panda_hand_tcp"``).
    tolerance : float
        Position error [m] for a solution to count (default ``1e-4``).
    orientation_tolerance : float
        Orientation error [rad] for a solution to count when an orientation is asked for
        (default ``1e-3``).
    orientation_weight : float
        Metres of position error that weigh as much as one radian of orientation error in
        the least-squares residual (default ``0.2``); it shapes the path, not the solution.
    max_iterations : int
        Iterations per start (default 100).
    restarts : int
        Random starts after the one at ``q_near`` (default 11); :meth:`solve` can override.
    candidates : int
        Uniform draws within the limits that the random starts are picked from, the best
        placed first (default 512; forward kinematics of one costs about 2 us, an
        iteration of a start about 50 us).
    joint_weights : float or (n,) array
        Weights ``w_j > 0`` of the joint distance to ``q_near`` that picks among
        solutions (default 1).

    Attributes
    ----------
    arm : UrdfArm
    frame : str
    frame_id : int
        Pinocchio's index of ``frame``.
    q_min, q_max : (n,) arrays
        The joint limits every solution lies within.
    """

    @checked_keywords
    def __init__(self, model, frame: str, tolerance: float = 1e-4, orientation_tolerance: float = 1e-3,
                 orientation_weight: float = 0.2, max_iterations: int = 100, restarts: int = 11,
                 candidates: int = 512, joint_weights=1.0):
        pin = _pin()
        self.arm = urdf_arm(model)
        self.frame = frame
        self.frame_id = frame_index(self.arm, frame)
        self.tolerance = positive_float(tolerance, "tolerance")
        self.orientation_tolerance = positive_float(orientation_tolerance, "orientation_tolerance")
        self.orientation_weight = positive_float(orientation_weight, "orientation_weight")
        self.max_iterations = positive_int(max_iterations, "max_iterations")
        self.restarts = positive_int(restarts, "restarts", minimum=0)
        self.candidates = positive_int(candidates, "candidates")
        self.joint_weights = per_joint(joint_weights, "joint_weights", self.arm.n, positive=True)
        self.q_min = np.array(self.arm.q_min, dtype=float)
        self.q_max = np.array(self.arm.q_max, dtype=float)
        self._pin_model = self.arm.pin_model
        self._eye = np.eye(self.arm.n)
        self._data = self._pin_model.createData()
        self._world_aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._pin = pin

    # -- one start ----------------------------------------------------------------------
    def _residual(self, q, position, orientation):
        """``(r, J_r, position_error, orientation_error)`` at ``q``: the weighted residual
        ``(3,)`` or ``(6,)`` and its Jacobian ``(3 or 6, n)``."""
        pin = self._pin
        J = pin.computeFrameJacobian(self._pin_model, self._data, q, self.frame_id, self._world_aligned)
        placement = self._data.oMf[self.frame_id]
        r_pos = placement.translation - position
        position_error = float(np.sqrt(r_pos @ r_pos))
        if orientation is None:
            return r_pos, J[:3], position_error, 0.0
        R = placement.rotation
        log = pin.log3(orientation.T @ R)
        # d log3(R_g^T R) = Jlog3 R^T omega_world (a right perturbation by the body rate)
        J_rot = pin.Jlog3(orientation.T @ R) @ R.T @ J[3:]
        w = self.orientation_weight
        J[3:] = w * J_rot
        return np.concatenate([r_pos, w * log]), J, position_error, float(np.sqrt(log @ log))

    def _reached(self, position_error: float, orientation_error: float) -> bool:
        return position_error < self.tolerance and orientation_error < self.orientation_tolerance

    def _limited_step(self, q, gradient, hessian, damping):
        """The damped Gauss-Newton step from ``q``, ``-(H + damping I)^-1 g`` with the joints
        held that sit at a limit and would step out of it; what remains is clipped into the
        limits. Holding joint ``j`` zeroes its row and column of ``H`` and its ``g_j``."""
        at_lower, at_upper = q <= self.q_min, q >= self.q_max
        held = (at_lower & (gradient > 0)) | (at_upper & (gradient < 0))  # descent leaves the box
        for _ in range(q.size):
            free = ~held
            step = -np.linalg.solve(hessian * np.outer(free, free) + damping * self._eye, gradient * free)
            leaving = free & ((at_lower & (step < 0)) | (at_upper & (step > 0)))
            if not leaving.any():
                break
            held |= leaving
        return np.clip(q + step, self.q_min, self.q_max) - q

    def _descend(self, q0, position, orientation) -> _Descent:
        """Levenberg-Marquardt from ``q0`` (clipped into the limits)."""
        q = np.clip(np.asarray(q0, dtype=float), self.q_min, self.q_max)
        r, J, p_err, o_err = self._residual(q, position, orientation)
        cost = 0.5 * float(r @ r)
        damping, growth = None, 2.0
        iterations = 0
        while not self._reached(p_err, o_err) and iterations < self.max_iterations:
            iterations += 1
            gradient, hessian = J.T @ r, J.T @ J
            if damping is None:
                # Nielsen's start, and a floor: J^T J is singular for a redundant arm (n > 6)
                scale = max(float(np.max(np.diag(hessian))), 1e-12)
                damping, floor = 1e-3 * scale, 1e-10 * scale
            step = self._limited_step(q, gradient, hessian, damping)
            if float(np.sqrt(step @ step)) < 1e-10 or damping > 1e12 * scale:
                break  # a local minimum (or a joint-limit corner): another start may do better
            predicted = -float(gradient @ step + 0.5 * step @ hessian @ step)
            trial = q + step
            r_new, J_new, p_new, o_new = self._residual(trial, position, orientation)
            cost_new = 0.5 * float(r_new @ r_new)
            ratio = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if ratio > 0:
                q, r, J, p_err, o_err, cost = trial, r_new, J_new, p_new, o_new, cost_new
                damping = max(floor, damping * max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3))
                growth = 2.0
            else:
                damping *= growth
                growth *= 2.0
        return _Descent(q, p_err, o_err, iterations, self._reached(p_err, o_err), cost)

    # -- several starts -----------------------------------------------------------------
    def _random_starts(self, count: int, center, rng, position, orientation) -> np.ndarray:
        """``count`` random starts within the limits: the best placed of ``candidates``
        uniform draws (nearest the goal by the weighted residual), best first."""
        if count == 0:
            return np.zeros((0, self.arm.n))
        lo = np.where(np.isfinite(self.q_min), self.q_min, center - _UNBOUNDED_RANGE)
        hi = np.where(np.isfinite(self.q_max), self.q_max, center + _UNBOUNDED_RANGE)
        draws = rng.uniform(lo, hi, size=(max(count, self.candidates), self.arm.n))
        pin, model, data = self._pin, self._pin_model, self._data
        misfit = np.empty(draws.shape[0])
        for i, q in enumerate(draws):
            pin.forwardKinematics(model, data, q)
            placement = pin.updateFramePlacement(model, data, self.frame_id)
            offset = placement.translation - position
            misfit[i] = offset @ offset
            if orientation is not None:
                cos_angle = 0.5 * (float(np.sum(orientation * placement.rotation)) - 1.0)
                misfit[i] += (self.orientation_weight * np.arccos(min(1.0, max(-1.0, cos_angle)))) ** 2
        return draws[np.argsort(misfit, kind="stable")[:count]]

    def _default_q_near(self) -> np.ndarray:
        lo, hi = self.q_min, self.q_max
        mid = 0.5 * (lo + hi)
        return np.where(np.isfinite(mid), mid, np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi, 0.0)))

    @checked_keywords
    def solve(self, position, orientation=None, q_near=None, restarts: int | None = None, seed: int | None = None,
              stop_at_first: bool = False) -> IKResult:
        """A configuration placing the frame at ``position`` (and ``orientation``).

        Parameters
        ----------
        position : (3,) array
            Goal of the frame's origin in the world frame [m].
        orientation : (3, 3) array, optional
            Goal rotation (columns: the frame's axes in world coordinates); default none,
            only the position is asked for.
        q_near : (n,) array, optional
            The configuration to stay near: the first start (clipped into the limits),
            and the reference that picks among solutions. Default the middle of the
            joint limits.
        restarts : int, optional
            Random starts after the one at ``q_near`` (default the constructor's).
        seed : int, optional
            Seed of the random starts (``numpy.random.default_rng(seed)``): the same seed
            gives the same result.
        stop_at_first : bool
            Stop at the first start that reaches the goal (for a goal that moves a little
            at every step, from the last solution) instead of running every start and
            keeping the solution nearest ``q_near`` (default False).

        Returns
        -------
        IKResult

        Raises
        ------
        UnreachableGoalError
            When no start reaches the tolerance; it carries the closest position error
            reached (``closest_distance`` [m]) and that configuration (``q``).
        ShapeError, ParameterError, ArgumentTypeError
            For a malformed goal, ``q_near``, ``restarts`` or ``seed``.
        """
        n = self.arm.n
        position = as_array(position, "position", (3,))
        orientation = None if orientation is None else _rotation(orientation, "orientation")
        q_near = self._default_q_near() if q_near is None else as_array(q_near, "q_near", (n,))
        restarts = self.restarts if restarts is None else positive_int(restarts, "restarts", minimum=0)
        if not isinstance(stop_at_first, bool):
            raise ArgumentTypeError(f"stop_at_first must be a bool, got {type(stop_at_first).__name__}")
        rng = np.random.default_rng(as_seed(seed))
        outcomes = [(0, self._descend(q_near, position, orientation))]
        if not (stop_at_first and outcomes[0][1].reached):
            for k, start in enumerate(self._random_starts(restarts, q_near, rng, position, orientation), start=1):
                outcomes.append((k, self._descend(start, position, orientation)))
                if stop_at_first and outcomes[-1][1].reached:
                    break
        total = sum(d.iterations for _, d in outcomes)
        reached = [(k, d) for k, d in outcomes if d.reached]
        if not reached:
            raise self._unreachable(position, orientation, [d for _, d in outcomes])
        distances = [float(np.sqrt(self.joint_weights @ (d.q - q_near) ** 2)) for _, d in reached]
        order = np.argsort(distances, kind="stable")
        k, best = reached[order[0]]
        return IKResult(q=best.q.copy(), position_error=best.position_error,
                        orientation_error=best.orientation_error, iterations=best.iterations,
                        total_iterations=total, restart=k, starts=len(outcomes), distance=distances[order[0]],
                        solutions=np.array([reached[i][1].q for i in order]))

    def _unreachable(self, position, orientation, descents) -> UnreachableGoalError:
        best = min(descents, key=lambda d: d.cost)
        goal = f"goal position {np.round(position, 4).tolist()} m"
        reached = f"the closest the frame came is {best.position_error:.4g} m away"
        tolerance = f"{self.tolerance:g} m"
        if orientation is not None:
            goal += " with the given orientation"
            reached += f" with an orientation error of {best.orientation_error:.3g} rad"
            tolerance += f", {self.orientation_tolerance:g} rad"
        return UnreachableGoalError(
            f"{goal} is not reachable by frame {self.frame!r} of {self.arm.name} within its joint limits: "
            f"{reached} (tolerance {tolerance}) after {len(descents)} starts, at q = {np.round(best.q, 4).tolist()}",
            closest_distance=best.position_error, q=best.q.copy(), goal=position.copy(),
            orientation_error=best.orientation_error if orientation is not None else None,
        )


@checked_keywords
def joint_goal(model, ee_goal, frame: str, q_near=None, orientation=None, seed: int | None = 0,
               **options) -> np.ndarray:
    """The joint goal that places ``frame`` at ``ee_goal``: inverse kinematics in one call.

    For a task given in task space (``[task] ee_goal``, ``frame``): the controllers then
    regulate to ``x_goal = [q, 0]``.

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
    ee_goal : (3,) array
        Goal position of the frame's origin in the world frame [m].
    frame : str
        The frame to place (e.g. ``"panda_hand_tcp"``).
    q_near : (n,) array, optional
        Where to stay near (the start configuration); default the middle of the limits.
    orientation : (3, 3) array, optional
        Goal rotation of the frame.
    seed : int, optional
        Seed of the random starts (default 0, so the same goal gives the same ``q``).
    **options
        Keywords of :class:`InverseKinematics` (``tolerance``, ``restarts``,
        ``max_iterations``, ...).

    Returns
    -------
    (n,) array
        Joint positions within the limits.

    Raises
    ------
    UnreachableGoalError
        When the goal is out of reach (the message says how close the frame came).
    """
    solver = InverseKinematics(model, frame, **options)
    return solver.solve(ee_goal, orientation=orientation, q_near=q_near, seed=seed).q


__all__ = ["PLANES", "IKResult", "InverseKinematics", "circle_reference", "forward", "frame_index", "frame_jacobian",
           "joint_goal", "task_reference", "urdf_arm"]


#: largest joint step [rad] between consecutive samples of a task-space path before
#: the IK is taken to have jumped to another branch
_MAX_PATH_STEP = 0.2
PLANES = {"xy": (0, 1), "yz": (1, 2), "xz": (0, 2)}


def task_reference(model, frame: str, times, positions, q_start, orientation=None, **options):
    """A joint :class:`~slmpc.reference.Reference` that moves ``frame`` along a task-space path.

    Each sample is solved by :class:`InverseKinematics` from the previous solution
    (``stop_at_first``, so the joint path stays on one branch and continuous); the
    joint path is then a cubic Hermite spline whose velocities are the frame
    Jacobian's least-squares solution of the path's velocity (central differences).

    Parameters
    ----------
    model : UrdfArm or InnerPD of one
    frame : str
    times : (T,) array
        Increasing sample times [s].
    positions : (T, 3) array
        The frame's path in the world frame [m].
    q_start : (n,) array
        The configuration the path starts near (the arm's start).
    orientation : (3, 3) array, optional
        A fixed orientation to keep along the path; default position only.
    **options
        Keywords of :class:`InverseKinematics`.

    Returns
    -------
    Reference

    Raises
    ------
    UnreachableGoalError
        A sample out of reach (the message names its time).
    ParameterError
        The IK jumped by more than 0.2 rad between two samples (a singularity or a
        joint limit on the way: sample the path more finely or move it).
    """
    from .reference import Reference

    t = as_array(times, "times", None).ravel()
    P = as_array(positions, "positions", (t.size, 3))
    solver = InverseKinematics(model, frame, **options)
    q = as_array(q_start, "q_start", (solver.arm.n,))
    qs = np.empty((t.size, q.size))
    for k, p in enumerate(P):
        try:
            q_new = solver.solve(p, orientation=orientation, q_near=q, stop_at_first=True, seed=k).q
        except UnreachableGoalError as exc:
            exc.args = (f"task path at t = {t[k]:g} s: {exc.args[0]}",)
            raise
        if k and np.abs(q_new - q).max() > _MAX_PATH_STEP:
            raise ParameterError(f"task path at t = {t[k]:g} s: the joint solution jumped by "
                                 f"{np.abs(q_new - q).max():.3g} rad from the last sample (a singularity or a joint "
                                 "limit on the way); sample the path more finely or move it")
        qs[k] = q = q_new
    v = np.gradient(P, t, axis=0)
    w = np.zeros_like(v)  # a fixed orientation: no angular velocity
    qd = np.empty_like(qs)
    for k in range(t.size):
        J = frame_jacobian(model, qs[k], frame)
        J, target = (J, np.concatenate([v[k], w[k]])) if orientation is not None else (J[:3], v[k])
        qd[k] = np.linalg.lstsq(J, target, rcond=None)[0]
    return Reference(t, qs, qd)


def circle_reference(model, frame: str, q_start, radius: float, frequency: float, duration: float,
                     plane: str = "yz", keep_orientation: bool = True, rate: float = 200.0, **options):
    """A joint reference that moves ``frame`` around a circle (a task-space tracking task).

    The circle lies in ``plane`` (``"xy"``, ``"yz"`` or ``"xz"`` of the world frame),
    passes through the frame's position at ``q_start`` (where it starts, at ``t = 0``)
    and has its centre ``radius`` back along the plane's first axis; the frame goes
    round it ``frequency`` times a second for ``duration`` seconds, keeping its
    orientation at ``q_start`` (``keep_orientation``). Sampled at ``rate`` Hz
    (:func:`task_reference`).

    Returns
    -------
    reference : Reference
    path : callable
        ``t -> (3,)``: the circle itself (the task-space reference, for errors and plots).
    """
    if plane not in PLANES:
        raise UnknownOptionError(f"unknown plane {plane!r}; expected one of {', '.join(PLANES)}")
    radius = positive_float(radius, "radius")
    frequency = positive_float(frequency, "frequency")
    duration = positive_float(duration, "duration")
    rate = positive_float(rate, "rate")
    q_start = as_array(q_start, "q_start", (urdf_arm(model).n,))
    p0, R0 = forward(model, q_start, frame)
    a, b = PLANES[plane]
    ea, eb = np.eye(3)[a], np.eye(3)[b]
    centre = p0 - radius * ea

    def path(t):
        t = np.asarray(t, dtype=float)[..., None]
        phase = 2 * np.pi * frequency * t
        return centre + radius * (np.cos(phase) * ea + np.sin(phase) * eb)

    times = np.linspace(0.0, duration, max(int(np.ceil(duration * rate)) + 1, 2))
    reference = task_reference(model, frame, times, path(times), q_start,
                               orientation=R0 if keep_orientation else None, **options)
    return reference, path
