"""The terminal weight ``terminal="lqr"``: the Riccati cost-to-go at the goal.

Oracles: on a linear model without active bounds, a horizon of any length with the
exact cost-to-go as terminal weight gives the infinite-horizon LQR law (Bellman's
principle of optimality; ``scipy.linalg.solve_discrete_are``); in closed loop, the
open-loop unstable torque-driven chain that ``Q_f = Q`` lets drift off is held.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl

import slmpc
from slmpc.discretization import DISCRETIZATIONS
from slmpc.errors import UnknownOptionError
from slmpc.models.base import FactorizedModel


def _unstable_linear():
    A = np.array([[0.0, 1.0], [4.0, -0.2]])  # an inverted pendulum, linearized
    B = np.array([[0.0], [1.0]])
    return FactorizedModel(lambda x: A, lambda x: B, 2, 1, name="unstable"), A, B


@pytest.mark.parametrize("horizon", [3, 12])
def test_lqr_terminal_weight_gives_the_infinite_horizon_lqr_law(horizon):
    model, A, B = _unstable_linear()
    Q, R, dt = np.diag([10.0, 1.0]), np.array([[0.1]]), 0.05
    mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=dt, horizon=horizon, segments=horizon,
                    Q=Q, R=R, terminal="lqr")
    Ad, Bd, _ = DISCRETIZATIONS["zoh"](A[None], B[None], np.zeros((1, 2)), dt)
    P = sl.solve_discrete_are(Ad[0], Bd[0], Q, R)
    K = np.linalg.solve(R + Bd[0].T @ P @ Bd[0], Bd[0].T @ P @ Ad[0])
    for x in ([0.1, 0.0], [-0.05, 0.3]):
        u = mpc.step(np.array(x), np.zeros(2))
        np.testing.assert_allclose(u, -K @ np.array(x), rtol=1e-6, atol=1e-9)
    # the given Q_f (here Q) is not the cost-to-go: the law differs
    plain = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=dt, horizon=horizon, segments=horizon,
                      Q=Q, R=R)
    assert abs(plain.step(np.array([0.1, 0.0]), np.zeros(2))[0] - (-K @ [0.1, 0.0])[0]) > 1e-4


def test_torque_driven_chain_is_held_with_the_lqr_terminal_weight():
    """The 7-joint chain at torque level (open-loop unstable): Taylor-QP with Q_f = Q
    comes within 0.04 rad and drifts off again; with the LQR weight it stays."""
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    q0, qg = np.full(n, -0.3), np.full(n, 0.2)
    ends = {}
    for terminal in ("Q_f", "lqr"):
        mpc = slmpc.MPC(arm, linearization="taylor", solver="qp", dt=0.01, horizon=50, segments=10,
                        Q=[100.0] * n + [1.0] * n, R=0.01, u_min=-150, u_max=150, terminal=terminal)
        run = slmpc.simulate(arm, mpc, arm.goal_state(q0), arm.goal_state(qg), 3.0)
        ends[terminal] = np.abs(run.x[-1, :n] - qg).max()
    assert ends["lqr"] < 0.01 < 0.1 < ends["Q_f"]


def test_terminal_option_is_checked():
    with pytest.raises(UnknownOptionError, match="terminal"):
        slmpc.MPC(slmpc.robots.two_link(), terminal="riccati")
