"""What a controller records about each step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..solvers.base import FALLBACK_STATUSES, Status

__all__ = ["FALLBACK_STATUSES", "StepRecord"]


@dataclass
class StepRecord:
    """One control step.

    Attributes
    ----------
    step : int
        Index of the step since the last reset.
    u : (nu,) array
        The input returned.
    status : Status
        Solver status when the solver chose ``u`` (a :class:`~slmpc.solvers.Status`,
        equal to its string); one of :data:`FALLBACK_STATUSES`
        when a fallback policy did: ``"fallback"`` (a numerical failure or a failed
        solve), ``"invalid_state"`` (a non-finite measured state) or ``"error"`` (an
        unexpected exception); ``message`` says what happened.
    success : bool
    message : str
    cost : float
        Predicted cost of the chosen plan (NaN for controllers without one).
    linearize_time, solve_time : float
        Seconds spent building the step's problem and solving it.
    iterations, evaluations : int
    disturbance : (nd,) array or None
        The estimated joint disturbance the step predicted with (offset-free MPC).
    limit_violation : (nx,) array or None
        With joint limits (``MPC(limits=...)``): how far the state the step started from
        (the measured state, or the estimate with an estimator) lay past each state's
        limit, ``max(0, lo - x, x - hi)`` (0 inside, and on states without a limit).
    predicted_limit_violation : (nx,) array or None
        The same, the largest over the applied plan's prediction ``x_1 ... x_H`` (None
        when no plan was applied: a fallback).
    """

    step: int
    u: np.ndarray
    status: Status
    success: bool
    message: str = ""
    cost: float = float("nan")
    linearize_time: float = 0.0
    solve_time: float = 0.0
    iterations: int = 0
    evaluations: int = 0
    disturbance: np.ndarray | None = None
    limit_violation: np.ndarray | None = None
    predicted_limit_violation: np.ndarray | None = None
