"""The finite-horizon problem of one control step, as the solvers see it.

The cost is the finite-horizon quadratic of eq. (3.7) on the deviation from the goal,
with the input penalised relative to the goal's equilibrium input (so that holding
the goal costs nothing; docs/thesis-errata.md, E5):

    J = sum_{k=0}^{H-1} (e_k^T Q e_k + v_k^T R v_k) + e_H^T Q_f e_H,
    e_k = x_k - x_goal,  v_k = u_k - u_goal.

The input is held constant on each of ``S`` segments of the horizon (section 5.1):
step ``k`` uses segment ``floor(k S / H)``. A candidate is an ``(S, nu)`` array, or in
block layout ``(J, S, nb)``: one ``(S, nb)`` plan per block of the linearization.

Two kinds of step problem share one interface (:class:`StepProblem`):
:class:`LinearProblem` (a linearized, discretized model by blocks, what every
linearization of chapter 4 gives) and :class:`NonlinearProblem` (the full model,
section 3.3's plain MPC). :meth:`slmpc.problem.OCP.transcribe` makes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..discretization import DiscreteBlocks
from ..linearization.blocks import BlockIndex
from .limits import StateLimits, penalized


@lru_cache(maxsize=64)
def _segment_of_step(horizon: int, segments: int) -> np.ndarray:
    seg = (np.arange(horizon) * segments) // horizon
    seg.flags.writeable = False
    return seg


def segment_of_step(horizon: int, segments: int) -> np.ndarray:
    """``(H,)`` int array: the segment that holds the input at each prediction step."""
    return _segment_of_step(int(horizon), int(segments))


@lru_cache(maxsize=64)
def shift_matrix(horizon: int, segments: int) -> np.ndarray:
    """``(S, S)`` matrix ``M`` with ``shifted = M @ plan``: the warm start of the next step.

    The plan is expanded to its ``H`` steps, shifted by one (the last step repeated),
    and each segment takes the mean of its steps; as that is linear in the plan it is
    one small matrix, made once per ``(H, S)``.
    """
    seg = segment_of_step(horizon, segments)
    shifted = np.concatenate([seg[1:], seg[-1:]])  # step k of the next plan is step k+1 of this one
    M = np.zeros((segments, segments))
    np.add.at(M, (seg, shifted), 1.0)
    M /= np.bincount(seg, minlength=segments)[:, None]
    M.flags.writeable = False
    return M


def shift_segments(Ub: np.ndarray, horizon: int) -> np.ndarray:
    """Shift a ``(J, S, nb)`` segment plan by one prediction step (warm start).

    The plan is expanded to its ``H`` steps, shifted by one (the last step repeated),
    and each segment takes the mean of its steps.
    """
    M = shift_matrix(int(horizon), Ub.shape[1])
    return np.einsum("ts,jsb->jtb", M, Ub)


class StepProblem:
    """What the two step problems share: sizes, the segment layout, layout changes.

    Attributes every step problem has: ``x0, x_ref`` (start and goal per block; the
    reference's last point when tracking), ``u_ref`` (the goal's equilibrium input per
    block), ``x_path, u_path`` (the reference at each prediction step, or ``None`` for a
    fixed goal), ``Q, R, Q_f`` (each block's
    weights), ``lo, hi`` (input bounds per block), ``horizon``, ``segments``, ``nx``,
    ``nu`` and ``u_start`` (the input being applied when the step starts, or None).
    """

    n_blocks: int
    horizon: int
    segments: int
    x_path = None
    u_path = None

    @property
    def tracking(self) -> bool:
        """Whether the goal moves over the horizon (a reference per prediction step)."""
        return self.x_path is not None

    @property
    def x_refs(self) -> np.ndarray:
        """``(J, K, ns)``: the goal of each prediction step, ``K = H + 1`` along a
        reference (``x_path``), ``K = 1`` for a fixed goal."""
        return np.asarray(self.x_path if self.x_path is not None else np.asarray(self.x_ref)[..., None, :])

    @property
    def u_refs(self) -> np.ndarray:
        """``(J, K, nb)``: the input reference of each step, ``K = H`` along a
        reference (``u_path``), ``K = 1`` otherwise."""
        return np.asarray(self.u_path if self.u_path is not None else np.asarray(self.u_ref)[..., None, :])

    @property
    def block_inputs(self) -> int:
        """Inputs per block ``nb`` (padded to the largest block)."""
        return self.lo.shape[-1]

    @property
    def seg(self) -> np.ndarray:
        """``(H,)``: the segment of each prediction step."""
        return segment_of_step(self.horizon, self.segments)

    def evaluate(self, U: np.ndarray) -> np.ndarray:
        """``(J, P, S, nb)`` candidates -> ``(J, P)`` costs."""
        return self.rollout(U)[0]

    def rollout(self, U: np.ndarray):
        raise NotImplementedError

    def predict(self, Ub: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost and full predicted states ``(H + 1, nx)`` of one block candidate ``(J, S, nb)``."""
        cost, X = self.rollout(Ub[:, None])
        return float(cost.sum()), self._full_states(X[:, :, 0, :])


@dataclass
class LinearProblem(StepProblem):
    """One control step on a linearized, discretized model, by blocks.

    Attributes
    ----------
    model : DiscreteBlocks
        ``x[k+1] = Ad x[k] + Bd u[k] + cd`` per block.
    x0, x_ref : (J, ns) arrays
        Start state and goal per block (zero in padding).
    u_ref : (J, nb) array
        Equilibrium input per block.
    Q, Q_f : (J, ns, ns) arrays; R : (J, nb, nb) array
        Each block's share of the weights.
    lo, hi : (J, nb) arrays
        Input bounds per block (padding fixed to 0).
    horizon, segments : int
    nx, nu : int
    u_start : (nu,) array or None
        The input being applied when the step starts (seeds the GA's population).
    coupled : LinearProblem or None
        Under iterated Coupled Torque: the same step on the full (Fixed-State) model,
        one block, whose cost the cooperative iterations lower.
    iterations : int
        Cooperative iterations asked for (0: the thesis's frozen coupling).
    x_path : (J, H + 1, ns) array or None
        Tracking: the reference state of each prediction step (``x_ref`` is its last).
    u_path : (J, H, nb) array or None
        Tracking: the reference input of each step (``u_ref`` is its last).
    state_limits : StateLimits or None
        Joint position and speed limits on the predicted block states
        (:mod:`slmpc.problem.limits`); the rollout's cost carries their penalty.
    coordinates : (nu, nu) array or None
        Under ``coupling_coordinates="mass"``: the model's input coordinates at the
        step's state, in which the cooperative iterations step the joints.
    """

    model: DiscreteBlocks
    x0: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    horizon: int
    segments: int
    nx: int
    nu: int
    u_start: np.ndarray | None = None
    coupled: LinearProblem | None = None
    iterations: int = 0
    x_path: np.ndarray | None = None
    u_path: np.ndarray | None = None
    state_limits: StateLimits | None = None
    coordinates: np.ndarray | None = None

    @property
    def index(self) -> BlockIndex:
        return self.model.index

    @property
    def n_blocks(self) -> int:
        return self.x0.shape[0]

    def rollout(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Costs and states of candidates.

        Parameters
        ----------
        U : (J, P, S, nb) array

        Returns
        -------
        cost : (J, P) array
        X : (H + 1, J, P, ns) array
        """
        Ad, Bd, cd = self.model.Ad, self.model.Bd, self.model.cd
        J, P = U.shape[:2]
        x = np.broadcast_to(self.x0[:, None, :], (J, P, self.x0.shape[1])).copy()
        X = np.empty((self.horizon + 1,) + x.shape)
        X[0] = x
        cost = np.zeros((J, P))
        AdT, BdT = Ad.transpose(0, 2, 1), Bd.transpose(0, 2, 1)
        xs, us = self.x_refs, self.u_refs
        for k, s in enumerate(self.seg):
            u = U[:, :, s, :]
            e, v = x - xs[:, min(k, xs.shape[1] - 1), None], u - us[:, min(k, us.shape[1] - 1), None]
            cost += np.einsum("jpi,jpi->jp", e @ self.Q, e) + np.einsum("jpi,jpi->jp", v @ self.R, v)
            x = x @ AdT + u @ BdT + cd[:, None, :]
            X[k + 1] = x
        e = x - xs[:, -1, None]
        cost += np.einsum("jpi,jpi->jp", e @ self.Q_f, e)
        return penalized(self.state_limits, cost, X)

    def to_full(self, Ub: np.ndarray) -> np.ndarray:
        """One candidate per block ``(J, S, nb)`` -> full ``(S, nu)``."""
        return self.index.scatter_input(Ub.transpose(1, 0, 2), self.nu)

    def to_blocks(self, U: np.ndarray) -> np.ndarray:
        """Full ``(S, nu)`` -> ``(J, S, nb)``."""
        return self.index.gather_input(U).transpose(1, 0, 2)

    def _full_states(self, Xb: np.ndarray) -> np.ndarray:
        return self.index.scatter_state(Xb, self.nx)


@dataclass
class NonlinearProblem(StepProblem):
    """One control step on the full nonlinear model (section 3.3's plain MPC).

    Candidates are rolled out through ``model.dynamics_batch`` with explicit Euler or
    RK4 over each ``dt``. Same cost and segment layout as :class:`LinearProblem`, with
    a single block (so ``x0`` and ``x_ref`` are ``(nx,)``, ``u_ref``, ``lo`` and ``hi``
    are ``(1, nu)``; a reference is ``x_path (1, H + 1, nx)``, ``u_path (1, H, nu)``);
    ``state_limits`` (one block) adds its penalty to the cost.
    """

    model: object
    dt: float
    integrator: str
    x0: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    Q_f: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    horizon: int
    segments: int
    nx: int
    nu: int
    u_start: np.ndarray | None = None
    x_path: np.ndarray | None = None
    u_path: np.ndarray | None = None
    state_limits: StateLimits | None = None

    n_blocks = 1

    def _step(self, x, u):
        f, dt = self.model.dynamics_batch, self.dt
        if self.integrator == "euler":
            return x + dt * f(x, u)
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def rollout(self, U):
        """``(1, P, S, nu)`` candidates -> costs ``(1, P)`` (inf where the rollout
        diverged) and states ``(H + 1, 1, P, nx)``."""
        P = U.shape[1]
        x = np.broadcast_to(self.x0, (P, self.nx)).copy()
        X = np.empty((self.horizon + 1, 1, P, self.nx))
        X[0, 0] = x
        cost = np.zeros(P)
        xs, us = self.x_refs[None] if self.x_path is None else self.x_refs, self.u_refs
        with np.errstate(all="ignore"):
            for k, s in enumerate(self.seg):
                u = U[0, :, s, :]
                e, v = x - xs[0, min(k, xs.shape[1] - 1)], u - us[0, min(k, us.shape[1] - 1)]
                cost += np.einsum("pi,pi->p", e @ self.Q, e) + np.einsum("pi,pi->p", v @ self.R, v)
                x = self._step(x, u)
                X[k + 1, 0] = x
            e = x - xs[0, -1]
            cost += np.einsum("pi,pi->p", e @ self.Q_f, e)
        cost = np.where(np.isfinite(cost), cost, np.inf)
        return penalized(self.state_limits, cost[None], X)

    def to_full(self, Ub):
        return Ub[0]

    def to_blocks(self, U):
        return U[None]

    def _full_states(self, Xb: np.ndarray) -> np.ndarray:
        return Xb[:, 0, :]
