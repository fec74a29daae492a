"""The step problem linearized along a trajectory: a linear time-varying (LTV) model.

Fixed State and Taylor linearize once, at the measured state, and hold that model over
the whole horizon. Real-time-iteration schemes linearize instead along the previous
step's prediction shifted by one step: step ``k`` of the horizon uses the model at the
state and input the last plan predicted for it,

    x[k+1] = A_k x[k] + B_k u[seg(k)] + c_k,    k = 0 ... H-1,

so the prediction is accurate where the arm will be, not only where it is.
:meth:`slmpc.problem.OCP.transcribe` makes an :class:`LTVProblem` when the OCP's
``linearize_along`` is ``"trajectory"`` and a previous plan exists.

The cost is the same finite-horizon quadratic as :class:`~slmpc.problem.LinearProblem`'s,
on one block. :meth:`LTVProblem.condense` eliminates the states by the forward
recursion ``G_{k+1} = A_k G_k + B_k E_seg(k)``, ``f_{k+1} = A_k f_k + c_k`` (``G`` the
sensitivities to the segment inputs, ``f`` the free response).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..linearization.blocks import BlockIndex, full_block
from .limits import StateLimits, penalized
from .step import StepProblem


@dataclass
class LTVProblem(StepProblem):
    """One control step on a time-varying linear model, one block.

    Attributes
    ----------
    As : (H, nx, nx) array; Bs : (H, nx, nu) array; cs : (H, nx) array
        The discrete model of each prediction step.
    x0, x_ref : (1, nx) arrays
    u_ref, lo, hi : (1, nu) arrays
    Q, Q_f : (1, nx, nx) arrays; R : (1, nu, nu) array
    horizon, segments, nx, nu : int
    u_start : (nu,) array or None
    x_path : (1, H + 1, nx) array or None; u_path : (1, H, nu) array or None
        Tracking: the reference of each prediction step.
    state_limits : StateLimits or None
        Joint limits on the predicted states (one block); the rollout's cost carries
        their penalty.
    """

    As: np.ndarray
    Bs: np.ndarray
    cs: np.ndarray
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
    coupled = None
    iterations = 0
    n_blocks = 1

    @property
    def index(self) -> BlockIndex:
        return full_block(self.nx, self.nu)

    def rollout(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(1, P, S, nu)`` candidates -> costs ``(1, P)`` and states ``(H + 1, 1, P, nx)``."""
        P = U.shape[1]
        x = np.broadcast_to(self.x0[0], (P, self.nx)).copy()
        X = np.empty((self.horizon + 1, 1, P, self.nx))
        X[0, 0] = x
        cost = np.zeros(P)
        xs, us, Q, R = self.x_refs[0], self.u_refs[0], self.Q[0], self.R[0]
        for k, s in enumerate(self.seg):
            u = U[0, :, s, :]
            e, v = x - xs[min(k, len(xs) - 1)], u - us[min(k, len(us) - 1)]
            cost += np.einsum("pi,pi->p", e @ Q, e) + np.einsum("pi,pi->p", v @ R, v)
            x = x @ self.As[k].T + u @ self.Bs[k].T + self.cs[k]
            X[k + 1, 0] = x
        e = x - xs[-1]
        cost += np.einsum("pi,pi->p", e @ self.Q_f[0], e)
        return penalized(self.state_limits, cost[None], X)

    def to_full(self, Ub: np.ndarray) -> np.ndarray:
        return Ub[0]

    def to_blocks(self, U: np.ndarray) -> np.ndarray:
        return np.asarray(U, dtype=float)[None]

    def _full_states(self, Xb: np.ndarray) -> np.ndarray:
        return Xb[:, 0, :]

    def condense(self) -> tuple[np.ndarray, np.ndarray, float]:
        """``(P (n, n), q (n,), const)``: the cost as ``1/2 z'P z + q'z + const`` of the
        segment inputs ``z[s nu + i] = U[s, i]``."""
        H, S, nx, nu = self.horizon, self.segments, self.nx, self.nu
        n = S * nu
        seg = self.seg
        Q, R, Qf = self.Q[0], self.R[0], self.Q_f[0]
        xs, us = self.x_refs[0], self.u_refs[0]
        G = np.zeros((nx, n))
        f = self.x0[0].copy()
        P = np.zeros((n, n))
        q = np.zeros(n)
        const = 0.0
        for k in range(H):
            e = f - xs[min(k, len(xs) - 1)]
            if k:  # stage cost of x_k (x_0 is fixed: a constant)
                QG = Q @ G
                P += 2.0 * G.T @ QG
                q += 2.0 * QG.T @ e
            const += float(e @ Q @ e)
            s = seg[k]
            ur = us[min(k, len(us) - 1)]
            cols = slice(s * nu, (s + 1) * nu)
            P[cols, cols] += 2.0 * R
            q[cols] -= 2.0 * R @ ur
            const += float(ur @ R @ ur)
            G = self.As[k] @ G
            G[:, cols] += self.Bs[k]
            f = self.As[k] @ f + self.cs[k]
        e = f - xs[-1]
        QG = Qf @ G
        P += 2.0 * G.T @ QG
        q += 2.0 * QG.T @ e
        const += float(e @ Qf @ e)
        return 0.5 * (P + P.T), q, const
