"""Joint position and velocity limits: state constraints of the step problem.

An :class:`~slmpc.problem.OCP` may bound each joint's position, ``q_min <= q <= q_max``,
and speed, ``|q'| <= qd_max`` (``(n,)`` arrays, ``+-inf`` where a joint has no limit;
by default the model's own, read from the URDF, when ``limits`` is not ``"none"``).
They bound the predicted states ``x_1 ... x_H`` of every step (``x_0`` is measured:
nothing the plan does changes it). ``limits`` says how:

``"soft"``
    an exact L1 penalty: the QP gets one slack ``s >= 0`` per bounded state and step,
    ``lo - s <= x_k <= hi + s``, and the cost ``rho * sum(s)`` (:mod:`slmpc.solvers.constrained`).
    Always feasible, whatever the measured state: a disturbance that pushes the arm past a
    limit makes the plan come back as fast as it can, never an infeasible step.
``"hard"``
    inequality rows on the predicted states; infeasible (status ``"infeasible"``, the
    controller falls back) when no plan keeps them, e.g. when the arm already is past a
    limit faster than the inputs can bring it back within one step.

The GAs take both as the penalty ``rho * sum_k sum_i max(0, lo_i - x_k,i, x_k,i - hi_i)``
added to each candidate's cost, with the same ``rho`` (:meth:`StateLimits.penalty`).

Exactness. The penalty is exact (the soft problem has the hard problem's solution
whenever the hard one is feasible) when ``rho`` exceeds the largest Lagrange multiplier
of the hard constraints (Nocedal & Wright, *Numerical Optimization*, 2nd ed., section 17.2):
the cost a unit relaxation of one bound at one step would save. The constrained QP
reports that multiplier each step (``SolveResult.info["limit_multiplier"]``; in the soft
problem it is capped at ``rho``: reaching it means no plan keeps the limits, and the plan
crosses them as little as the penalty's trade with the cost allows). It grows as a
problem nears infeasibility (a joint braking at its torque limit to stop at a position
limit): with ``Q = 100`` on the angles it reached about 2e4 on the two-link arm and 3e3
on the 7-joint chain (``benchmarks/bench_limits.py``), against 1e2 to 1e3 with room to
spare. :data:`DEFAULT_LIMIT_WEIGHT` (1e5) keeps a margin of five over the largest seen;
scale it with ``Q``. A larger ``rho`` changes no solution where the hard problem is
feasible, and costs the interior point a few iterations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import positive_float
from ..errors import ArgumentTypeError, ParameterError, ShapeError, unknown_option
from ..linearization.blocks import BlockIndex

#: how an OCP treats its state limits
LIMIT_MODES = ("none", "soft", "hard")
#: the exact-penalty weight rho when none is given (see the module docstring)
DEFAULT_LIMIT_WEIGHT = 1e5


def joint_state_indices(model) -> tuple[np.ndarray, np.ndarray | None]:
    """``(positions (n,), velocities (n,) or None)``: where a model keeps its joints'
    positions and speeds in ``x``.

    The speeds follow the positions (``x = [q, q', ...]``: rigid arms, the inner PD, soft
    arms) when the model has ``n`` joints, its positions are the first ``n`` states and
    ``nx >= 2 n``; a model without joints (every state a "position") has none.
    """
    pos = np.asarray(model.position_indices, dtype=np.int64)
    n = getattr(model, "n", None)
    if isinstance(n, (int, np.integer)) and pos.size == n and np.array_equal(pos, np.arange(n)) \
            and model.nx >= 2 * n:
        return pos, np.arange(n, 2 * n)
    return pos, None


def model_joint_limits(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(q_min, q_max, qd_max)`` of the model, ``(n,)`` each: its own limits (a URDF
    arm's ``q_min``, ``q_max``, ``qd_max``; those of the arm an inner PD wraps), ``+-inf``
    where it has none."""
    n = np.asarray(model.position_indices).size
    out = []
    for name, default in (("q_min", -np.inf), ("q_max", np.inf), ("qd_max", np.inf)):
        value = None
        for owner in (model, getattr(model, "arm", None)):
            value = getattr(owner, name, None) if owner is not None else None
            if value is not None:
                break
        arr = np.full(n, default) if value is None else np.asarray(value, dtype=float)
        out.append(arr if arr.shape == (n,) else np.full(n, default))
    return out[0], out[1], out[2]


def _joint_vector(value, name: str, n: int, default: np.ndarray) -> np.ndarray:
    """A per-joint limit: a number (every joint) or ``n`` numbers, ``+-inf`` allowed."""
    if value is None:
        return np.array(default, dtype=float)
    if isinstance(value, (str, bytes, bool)):
        raise ArgumentTypeError(f"{name} must be a number or {n} numbers (one per joint), got "
                                f"{type(value).__name__} {value!r}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"{name} must be a number or {n} numbers (one per joint), got "
                                f"{type(value).__name__}") from None
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ShapeError(f"{name} has shape {arr.shape}, expected ({n},): one limit per joint")
    if np.any(np.isnan(arr)):
        raise ParameterError(f"{name} must not hold NaN, got {arr.tolist()}")
    return arr


def joint_limits(model, q_min=None, q_max=None, qd_max=None, limits: str = "none",
                 limit_weight=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, str, float]:
    """Validate an OCP's limit arguments (:meth:`slmpc.problem.OCP.create`).

    Parameters
    ----------
    model : Model
    q_min, q_max : float or (n,) array, optional
        Position limits per joint (``n = model.position_indices.size``; a model without
        joints bounds every state this way); default the model's own
        (:func:`model_joint_limits`).
    qd_max : float or (n,) array, optional
        Speed limits ``|q'| <= qd_max`` (``> 0``); default the model's own.
    limits : str
        ``"none"``, ``"soft"`` or ``"hard"`` (the module docstring).
    limit_weight : float, optional
        The penalty weight ``rho > 0``; default :data:`DEFAULT_LIMIT_WEIGHT`.

    Returns
    -------
    q_min, q_max, qd_max : (n,) arrays
        ``+-inf`` everywhere with ``limits="none"``.
    limits : str
    limit_weight : float

    Raises
    ------
    UnknownOptionError
        ``limits`` is not one of :data:`LIMIT_MODES`.
    ShapeError, ArgumentTypeError, ParameterError
        A bad limit (wrong length, not numbers, NaN, ``q_min > q_max``, a lower limit of
        ``+inf``, ``qd_max <= 0``); a limit given with ``limits="none"``; speed limits on a
        model without joint speeds; no finite limit at all with ``"soft"``/``"hard"``.
    """
    if not isinstance(limits, str) or limits not in LIMIT_MODES:
        raise unknown_option("limits", limits, LIMIT_MODES)
    weight = DEFAULT_LIMIT_WEIGHT if limit_weight is None else positive_float(limit_weight, "limit_weight")
    pos, vel = joint_state_indices(model)
    n = pos.size
    if limits == "none":
        given = [name for name, v in (("q_min", q_min), ("q_max", q_max), ("qd_max", qd_max)) if v is not None]
        if given:
            raise ParameterError(f"{', '.join(given)} given but limits='none': set limits='soft' (an exact "
                                 f"penalty) or 'hard' (constraints) to apply them")
        inf = np.full(n, np.inf)
        return -inf, inf.copy(), inf.copy(), limits, weight
    own = model_joint_limits(model)
    lo = _joint_vector(q_min, "q_min", n, own[0])
    hi = _joint_vector(q_max, "q_max", n, own[1])
    vmax = _joint_vector(qd_max, "qd_max", n, own[2])
    for arr, label, bad in ((lo, "q_min", np.inf), (hi, "q_max", -np.inf)):
        if np.any(arr == bad):
            raise ParameterError(f"{label} must be a number or {-bad}, got {arr.tolist()}")
    if np.any(lo > hi):
        j = int(np.argmax(lo > hi))
        raise ParameterError(f"q_min must be <= q_max for every joint; at joint {j} q_min={lo[j]} > q_max={hi[j]}")
    if np.any(vmax <= 0):
        raise ParameterError(f"qd_max must be > 0 for every joint (|q'| <= qd_max), got {vmax.tolist()}")
    if vel is None and np.any(np.isfinite(vmax)):
        raise ParameterError(f"qd_max given, but model {model.name!r} keeps no joint speeds in its state "
                             f"(nx={model.nx}); bound its states with q_min and q_max")
    if not (np.isfinite(lo).any() or np.isfinite(hi).any() or np.isfinite(vmax).any()):
        raise ParameterError(f"limits={limits!r} needs at least one finite limit: give q_min, q_max or qd_max "
                             f"(model {model.name!r} has none of its own)")
    return lo, hi, vmax, limits, weight


def state_bounds(model, q_min, q_max, qd_max) -> tuple[np.ndarray, np.ndarray]:
    """``(x_lo, x_hi)``, ``(nx,)``: the joint limits as bounds on the state, ``+-inf``
    on the states they leave free."""
    pos, vel = joint_state_indices(model)
    lo, hi = np.full(model.nx, -np.inf), np.full(model.nx, np.inf)
    lo[pos], hi[pos] = q_min, q_max
    if vel is not None:
        lo[vel], hi[vel] = -np.asarray(qd_max), qd_max
    return lo, hi


def violation(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``max(0, lo - x, x - hi)`` elementwise: how far each state lies past its limit
    (``x`` of shape ``(..., m)``, ``lo`` and ``hi`` broadcastable to it)."""
    with np.errstate(invalid="ignore"):
        return np.maximum(np.maximum(lo - x, x - hi), 0.0)


@dataclass(frozen=True)
class StateLimits:
    """The state limits of one step problem, by blocks (what solvers read).

    Attributes
    ----------
    lo, hi : (J, ns) arrays
        Bounds of each block's states, ``+-inf`` where a state is free (padding too);
        under Coupled Torque each block bounds its own joint's states.
    weight : float
        The exact-penalty weight ``rho``.
    hard : bool
        Constraints (``limits="hard"``) rather than the penalty (``"soft"``); the GAs
        use the penalty either way.
    """

    lo: np.ndarray
    hi: np.ndarray
    weight: float
    hard: bool = False

    @classmethod
    def for_blocks(cls, index: BlockIndex, x_lo: np.ndarray, x_hi: np.ndarray, weight: float,
                   hard: bool) -> StateLimits:
        """The full-state bounds ``(nx,)`` in ``index``'s block layout (read-only)."""
        pad = index.states < 0
        flat = np.maximum(index.states, 0)
        lo = np.where(pad, -np.inf, np.asarray(x_lo, dtype=float)[flat])
        hi = np.where(pad, np.inf, np.asarray(x_hi, dtype=float)[flat])
        lo.flags.writeable = hi.flags.writeable = False
        return cls(lo, hi, float(weight), bool(hard))

    @property
    def bounded(self) -> np.ndarray:
        """``(J, ns)`` bool: the states with a finite bound (the QP's constrained rows)."""
        return np.isfinite(self.lo) | np.isfinite(self.hi)

    def _shaped(self, X: np.ndarray):
        """``lo, hi`` broadcastable to block states ``X`` of shape ``(K, J, ..., ns)``."""
        shape = (self.lo.shape[0],) + (1,) * (X.ndim - 3) + (self.lo.shape[1],)
        return self.lo.reshape(shape), self.hi.reshape(shape)

    def violation(self, X: np.ndarray) -> np.ndarray:
        """How far predicted block states lie past their limits.

        Parameters
        ----------
        X : (K, J, ..., ns) array
            States by step and block (a rollout's ``(H + 1, J, P, ns)``, or ``(H + 1, J, ns)``).

        Returns
        -------
        (K, J, ..., ns) array
            ``max(0, lo - x, x - hi)``, NaN where ``x`` is.
        """
        lo, hi = self._shaped(X)
        return violation(X, lo, hi)

    def penalty(self, X: np.ndarray) -> np.ndarray:
        """The exact L1 penalty ``rho * sum_{k>=1} sum_i violation`` of block states.

        Parameters
        ----------
        X : (H + 1, J, ..., ns) array

        Returns
        -------
        (J, ...) array
            ``inf`` where a state is not finite (a diverged rollout).
        """
        total = self.weight * self.violation(X[1:]).sum(axis=(0, -1))
        return np.where(np.isfinite(total), total, np.inf)


def penalized(limits: StateLimits | None, cost: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(cost + penalty, X)`` of a rollout (``cost (J, P)``, ``X (H + 1, J, P, ns)``);
    ``(cost, X)`` unchanged without limits. The last line of every step problem's rollout."""
    if limits is None:
        return cost, X
    return cost + limits.penalty(X), X


__all__ = ["DEFAULT_LIMIT_WEIGHT", "LIMIT_MODES", "StateLimits", "joint_limits", "joint_state_indices",
           "model_joint_limits", "penalized", "state_bounds", "violation"]
