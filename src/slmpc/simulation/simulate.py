"""Closed-loop simulation: ``u = controller.step(x, x_goal)``, ``x = plant.step(u, dt)``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .._validate import as_array, checked_keywords, positive_float, weight_matrix
from ..solvers.base import FALLBACK_STATUSES, Status
from ..errors import ArgumentTypeError
from ..limits import Deadline, TimeUp, check_simulation, eta_text
from ..models.base import Model
from .plant import Plant
from ..reference import Reference
from .sensor import Sensor

DIVERGENCE_LIMIT = 1e6


def position_indices(model: Model) -> np.ndarray:
    """The state indices that are positions (joint angles) of ``model``
    (``Model.position_indices``)."""
    return np.asarray(model.position_indices, dtype=int)


@dataclass
class SimulationResult:
    """A closed-loop run.

    Attributes
    ----------
    t : (steps + 1,) array
    x : (steps + 1, nx) array
    u : (steps, nu) array
    solve_time, linearize_time : (steps,) arrays
        Seconds per step.
    stage_cost : (steps,) array
        ``dt (e^T Q e + v^T R v)`` per step.
    cost : float
        Accumulated closed-loop cost (sum of ``stage_cost`` + terminal ``e^T Q_f e``).
    status : list of str
        Each step's controller status.
    x_goal : (nx,) array
    diverged : bool
        The state left the finite range (non-finite or above 1e6) and the run stopped.
    positions : (np,) int array
        Which states are joint positions.
    x_ref : (steps + 1, nx) array or None
        Tracking (``x_goal`` a :class:`~slmpc.reference.Reference`): the reference
        state at each time; errors are then measured from it, and ``x_goal`` is its
        last row.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    solve_time: np.ndarray
    linearize_time: np.ndarray
    stage_cost: np.ndarray
    cost: float
    status: list
    x_goal: np.ndarray
    diverged: bool
    positions: np.ndarray
    dt: float
    info: dict = field(default_factory=dict)
    x_ref: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return len(self.u)

    @property
    def final_state_error(self) -> float:
        """``||x_final - x_goal||`` (from the reference's point at the end when tracking)."""
        return float(np.linalg.norm(self.x[-1] - self._goal_rows()[-1]))

    @property
    def final_position_error(self) -> float:
        """Euclidean norm of the final joint-position error [rad]."""
        return float(np.linalg.norm((self.x[-1] - self._goal_rows()[-1])[self.positions]))

    def position_error(self) -> np.ndarray:
        """``(steps + 1,)`` norm of the joint-position error over time (from the
        reference when tracking)."""
        return np.linalg.norm((self.x - self._goal_rows())[:, self.positions], axis=1)

    def tracking_error(self, after: float = 0.0) -> dict:
        """``{"rms", "max"}`` [rad] of the per-joint position error from the reference
        (or the goal) over ``t >= after``: the RMS over joints and times, and the
        largest absolute error of any joint."""
        e = (self.x - self._goal_rows())[:, self.positions][self.t >= after - 1e-12]
        if e.size == 0:
            return {"rms": 0.0, "max": 0.0, "after": float(after)}
        return {"rms": float(np.sqrt(np.mean(e**2))), "max": float(np.abs(e).max()), "after": float(after)}

    def _goal_rows(self) -> np.ndarray:
        return self.x_ref[: len(self.x)] if self.x_ref is not None else self.x_goal[None]

    def overshoot(self) -> float:
        """Largest overshoot past the goal, relative to each joint's travel, in percent
        (max over joints with travel above 1e-6 rad)."""
        q = self.x[:, self.positions]
        q0, qg = q[0], self.x_goal[self.positions]
        travel = qg - q0
        worst = 0.0
        for j in range(q.shape[1]):
            if abs(travel[j]) > 1e-6:
                past = (q[:, j] - qg[j]) * np.sign(travel[j])
                worst = max(worst, 100.0 * float(past.max()) / abs(travel[j]))
        return max(worst, 0.0)

    def settling_time(self, band: float = 0.02) -> float:
        """First time after which every joint stays within ``band`` of its travel
        (2 % default) of the goal; ``inf`` if it never settles."""
        q = self.x[:, self.positions]
        qg = self.x_goal[self.positions]
        tol = np.maximum(band * np.abs(qg - q[0]), 1e-3)
        inside = np.all(np.abs(q - qg) <= tol, axis=1)
        if not inside[-1]:
            return math.inf
        outside = np.flatnonzero(~inside)
        return float(self.t[outside[-1] + 1]) if outside.size else 0.0

    def summary(self, tolerance: float = 0.05) -> dict:
        """The JSON summary of ``slmpc run --json`` (a run stopped by its time limit
        is no success: ``status`` says ``"time_limit"``)."""
        st = self.solve_time * 1e3
        tot = (self.solve_time + self.linearize_time) * 1e3
        status = self.info.get("status", "completed")
        success = (not self.diverged) and self.final_position_error <= tolerance and status == "completed"
        return {
            "success": bool(success),
            "status": status,
            "final_state_error": self.final_state_error,
            "final_position_error": self.final_position_error,
            "cost": float(self.cost),
            "steps": int(self.steps),
            "duration": float(self.t[-1]),
            "solve_time_ms": _stats(st),
            "step_time_ms": _stats(tot),
            # a reach's measures; a reference has no single move to overshoot or settle
            "overshoot_percent": self.overshoot() if self.x_ref is None else None,
            "settling_time": self.settling_time() if self.x_ref is None else None,
            "diverged": bool(self.diverged),
            "fallback_steps": int(sum(s in FALLBACK_STATUSES for s in self.status)),
            "tolerance": float(tolerance),
            **({"tracking": self.tracking_error(self.info.get("tracking_after", 0.0))}
               if self.x_ref is not None else {}),
        }


def _stats(ms: np.ndarray) -> dict:
    if ms.size == 0:
        return {"median": 0.0, "p99": 0.0, "max": 0.0}
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


@checked_keywords
def simulate(plant, controller, x0, x_goal, duration: float, *, substeps: int = 10, disturbance=None,
             Q=None, R=None, progress: bool = False, time_limit: float | None = None,
             sensor=None, preview: bool = True, tracking_after: float = 0.0) -> SimulationResult:
    """Run ``controller`` on ``plant`` from ``x0`` towards ``x_goal`` for ``duration`` seconds.

    (About 85 lines, most of them this docstring; the run's rows live in ``_Log``.)

    Parameters
    ----------
    plant : Model or Plant
        The true system (may differ from the controller's model).
    controller
        Anything with ``dt`` and ``step(x, x_goal) -> u``.
    x0 : (nx,) array
    x_goal : (nx,) array or Reference
        The goal, or a :class:`~slmpc.reference.Reference` to track (the closed-loop
        cost and errors are then measured from the reference at each time).
    duration : float
        Seconds; ``round(duration / dt)`` control steps.
    substeps : int
        RK4 substeps per control period when ``plant`` is a Model.
    disturbance : callable, optional
        ``(t, x) -> (n,)`` external joint torque on the plant.
    Q, R : optional
        Weights of the closed-loop cost; default the controller's (identity and zero
        for controllers without one).
    progress : bool
        Show a progress bar (Rich); after the first steps it shows the time left.
    time_limit : float, optional
        Wall-clock seconds: past them the run ends with the steps so far, ``info["status"]``
        ``"time_limit"`` and no success (checked between steps; on the main thread a
        step still running is interrupted too, see :class:`slmpc.limits.Deadline`).
    sensor : Sensor, optional
        What the controller is given (:class:`slmpc.simulation.Sensor`: encoder
        angles or the state, noise, quantization, delay). Default: the exact state.
        A controller with an estimator is given the measurement; one without needs
        the state (``measured="state"``).
    preview : bool
        Tracking: give a controller that takes a reference
        (``supports_reference``) the reference itself and the time, so it predicts
        along it (default); ``False``, or a controller without that, gets the
        reference's current point as a fixed goal each step (the goal repeated over
        the horizon).
    tracking_after : float
        Tracking: the errors of the summary count from this time on [s] (once the
        start transient has passed).

    Returns
    -------
    SimulationResult
        ``info["status"]``: ``"completed"`` or ``"time_limit"``.

    Raises
    ------
    SizeLimitError
        The run's rows (``round(duration / dt)`` steps) would not fit in memory.
    """
    if not hasattr(controller, "step") or not hasattr(controller, "dt"):
        raise ArgumentTypeError(f"controller must have step(x, x_goal) and dt, got {type(controller).__name__}")
    plant = _start_plant(plant, x0, substeps, disturbance)
    model = plant.model
    nx, nu = model.nx, model.nu
    dt = float(controller.dt)
    duration = positive_float(duration, "duration")
    steps = check_simulation(duration, dt, nx, nu)
    time_limit = None if time_limit is None else positive_float(time_limit, "time_limit")
    Qw, Rw, Qf = _cost_weights(controller, Q, R, nx, nu)
    reference, x_ref, u_ref = _goal_rows(x_goal, model, steps, dt)
    x_goal = x_ref[-1]
    previewed = reference is not None and bool(preview) and getattr(controller, "supports_reference", False)

    log = _Log(steps, nx, nu, plant.x)
    measure = _measurement(controller, sensor, model)
    bar = _progress(progress, steps)
    n, stopped, shown_at = 0, False, 0.0
    with Deadline(time_limit) as deadline:
        try:
            for k in range(steps):
                if deadline.expired():
                    stopped = True
                    break
                x = log.X[k]
                if previewed:
                    u = np.asarray(controller.step(measure(x), reference, t=k * dt), dtype=float)
                else:
                    u = np.asarray(controller.step(measure(x), x_ref[min(k, len(x_ref) - 1)]), dtype=float)
                log.record(k, controller, u)
                e, v = x - x_ref[min(k, len(x_ref) - 1)], u - u_ref[min(k, len(u_ref) - 1)]
                with np.errstate(over="ignore", invalid="ignore"):  # a huge dt or state: an infinite cost
                    log.stage[k] = dt * (e @ Qw @ e + v @ Rw @ v)
                log.X[k + 1] = plant.step(u, dt)
                n = k + 1
                bar.advance()
                if _left_range(log.X[n]):
                    break
                if bar.enabled and deadline.elapsed >= shown_at + ETA_PERIOD_S:  # seconds per step so far
                    shown_at = deadline.elapsed
                    bar.update(description=f"simulating, {eta_text(n, steps, shown_at, time_limit)}")
        except TimeUp:  # the limit passed inside a step: that step is dropped
            stopped = True
    bar.close()
    info = {"status": "time_limit" if stopped else "completed", "steps_planned": steps}
    if stopped:
        info["message"] = f"stopped at the time limit of {time_limit:g} s after {n} of {steps} steps"
    if reference is not None:
        info["tracking_after"] = positive_float(tracking_after, "tracking_after", allow_zero=True)
        info["preview"] = previewed
    result = log.result(n, dt, x_goal, Qf, position_indices(model), info)
    if reference is not None:
        result.x_ref = x_ref[: n + 1]
        e = result.x[-1] - result.x_ref[-1]
        result.cost = float(log.stage[:n].sum() + e @ Qf @ e) if np.all(np.isfinite(e)) else math.inf
    return result


def _goal_rows(x_goal, model: Model, steps: int, dt: float):
    """``(reference or None, x_ref (K, nx), u_ref (K, nu))``: a fixed goal (``K = 1``),
    or a reference sampled at each step's time (``K = steps + 1``)."""
    if isinstance(x_goal, Reference):
        t = dt * np.arange(steps + 1)
        x_r, xdot_r = x_goal.states(model, t)
        u_ff = x_goal.sample(t)[3]
        u_r = u_ff if u_ff is not None else np.array([model.tracking_input(a, b) for a, b in zip(x_r, xdot_r)])
        return x_goal, x_r, u_r
    x_goal = as_array(x_goal, "x_goal", (model.nx,))
    return None, x_goal[None], np.asarray(model.equilibrium_input(x_goal), dtype=float)[None]


class _Log:
    """A run's rows, filled step by step, and the :class:`SimulationResult` they make."""

    def __init__(self, steps: int, nx: int, nu: int, x0):
        self.X = np.empty((steps + 1, nx))
        self.X[0] = x0
        self.U = np.zeros((steps, nu))
        self.solve_t = np.zeros(steps)
        self.lin_t = np.zeros(steps)
        self.stage = np.zeros(steps)
        self.status: list = []
        self.estimates: list = []

    def record(self, k: int, controller, u: np.ndarray) -> None:
        """Step ``k``'s input and what the controller's record says of it."""
        self.U[k] = u
        rec = controller.records[-1] if getattr(controller, "records", None) else None
        if rec is None:
            self.status.append(Status.SOLVED)  # a controller without records: a plain law
            return
        self.solve_t[k], self.lin_t[k] = rec.solve_time, rec.linearize_time
        self.status.append(rec.status)
        if getattr(rec, "disturbance", None) is not None:
            self.estimates.append(rec.disturbance)

    def result(self, n: int, dt: float, x_goal, Qf, positions, info: dict) -> SimulationResult:
        """The first ``n`` steps as a :class:`SimulationResult` (terminal cost added)."""
        X, U = self.X[: n + 1], self.U[:n]
        diverged = _left_range(X[-1])
        e = X[-1] - x_goal
        terminal = float(e @ Qf @ e) if np.all(np.isfinite(e)) else math.inf
        cost = float(self.stage[:n].sum()) + terminal
        if self.estimates:
            info["disturbance_estimate"] = np.array(self.estimates[:n])
        return SimulationResult(np.arange(n + 1) * dt, X, U, self.solve_t[:n], self.lin_t[:n], self.stage[:n],
                                cost if np.isfinite(cost) else math.inf, self.status[:n], x_goal, diverged,
                                positions, dt, info)


def _measurement(controller, sensor, model: Model):
    """``x -> what the controller gets``: the state, or the sensor's measurement of it."""
    estimator = getattr(controller, "estimator", None)
    if sensor is None:
        if estimator is None:
            return lambda x: x
        sensor = Sensor(model, measured="state" if estimator.ny == model.nx else "position")
    if not callable(getattr(sensor, "measure", None)):
        raise ArgumentTypeError(f"sensor must be an slmpc.simulation.Sensor, got {type(sensor).__name__}")
    ny = estimator.ny if estimator is not None else model.nx
    if sensor.ny != ny:
        need = "an estimator that takes this measurement" if estimator is None else f"{ny} values"
        raise ArgumentTypeError(f"the sensor gives {sensor.ny} values ({sensor.measured}) but the controller needs "
                                f"{need}: give the MPC an estimator (estimator='kalman') or measure the state")
    sensor.reset()
    return sensor.measure


def _left_range(x: np.ndarray) -> bool:
    """The state is non-finite or above :data:`DIVERGENCE_LIMIT`: the run has diverged."""
    return not np.all(np.isfinite(x)) or np.abs(x).max() > DIVERGENCE_LIMIT


#: seconds between updates of the time left in the progress bar
ETA_PERIOD_S = 1.0


def _start_plant(plant, x0, substeps: int, disturbance):
    """A plant object at ``x0``, ``t = 0``: the given plant reset, or an RK4 plant of a model."""
    if isinstance(plant, Plant) or _is_plant(plant):
        if disturbance is not None:
            plant.disturbance = disturbance
        plant.x = as_array(x0, "x0", (plant.nx,)).copy()
        plant.t = 0.0
        return plant
    return Plant(plant, x0, substeps=substeps, disturbance=disturbance)


def _cost_weights(controller, Q, R, nx: int, nu: int):
    """``(Q, R, Q_f)`` of the closed-loop cost: the given ones, else the controller's
    (identity and zero for a controller without weights)."""
    Qw = weight_matrix(Q, "Q", nx, what="a state", definite="semi") if Q is not None \
        else getattr(controller, "Q", np.eye(nx))
    Rw = weight_matrix(R, "R", nu, what="an input", definite="semi") if R is not None \
        else getattr(controller, "R", np.zeros((nu, nu)))
    Qf = Qw if Q is not None else getattr(controller, "Q_f", Qw)
    return Qw, Rw, Qf


def _is_plant(obj) -> bool:
    """Duck-typed plant (e.g. :class:`slmpc.plants.MujocoPlant`): not a Model, and has
    ``step(u, dt)``, ``x``, ``t``, ``nx`` and ``model``."""
    return not isinstance(obj, Model) and callable(getattr(obj, "step", None)) and all(
        hasattr(obj, a) for a in ("x", "t", "nx", "model"))


def _progress(enabled: bool, total: int):
    """A transient bar over ``total`` steps (a no-op one when not ``enabled``)."""
    from ..reporting import Progress

    return Progress(enabled, transient=True).start("simulating", total)
