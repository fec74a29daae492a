"""The Taylor-LTV + OSQP peer (slmpc.peers.osqp_ltv): it reaches goals at the cost of the
CasADi + IPOPT NMPC solved to tolerance (an independent oracle), its prediction is the
linearization of the model it rolls out, and a failed solve falls back to a finite input."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.errors import ParameterError, UnknownOptionError

try:
    import casadi
except ImportError:  # the bench extra is optional
    casadi = None

pytestmark = pytest.mark.skipif(casadi is None, reason="needs the bench extra (casadi)")

R = slmpc.robots
N = 3
TASK = dict(dt=0.02, horizon=20, segments=5, Q=[100.0] * N + [1.0] * N, R=0.01,
            Q_f=20 * np.diag([100.0] * N + [1.0] * N), u_min=-60.0, u_max=60.0)


def _chain():
    return R.planar_chain(N, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)


def _ends(model):
    return model.goal_state(np.full(N, -0.3)), model.goal_state(np.full(N, 0.2))


def test_reaches_the_goal_at_the_cost_of_the_nlp_solved_to_tolerance():
    from slmpc.peers import CasadiNMPC, OsqpLTV

    model = _chain()
    x0, goal = _ends(model)
    Q, R_ = np.diag(TASK["Q"]), TASK["R"] * np.eye(N)
    ltv = slmpc.simulate(model, OsqpLTV(model, **TASK), x0, goal, 1.5, Q=Q, R=R_)
    nlp = slmpc.simulate(model, CasadiNMPC(model, tol=1e-8, **TASK), x0, goal, 1.5, Q=Q, R=R_)
    assert ltv.final_position_error < 0.01
    assert set(ltv.status) == {"solved"}
    assert ltv.cost == pytest.approx(nlp.cost, rel=0.01)
    assert np.all(np.abs(ltv.u) <= 60.0 + 1e-9)


def _rk4(model, x, u, h):
    k1 = model.dynamics(x, u)
    k2 = model.dynamics(x + 0.5 * h * k1, u)
    k3 = model.dynamics(x + 0.5 * h * k2, u)
    k4 = model.dynamics(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def test_the_prediction_is_the_taylor_expansion_along_the_rollout():
    """The first step linearizes along the goal's input held from x: its predicted states
    are the rollout of the first-order expansion of NumPy's RK4 step (central finite
    differences) along that trajectory, for the plan's inputs."""
    from slmpc.peers import OsqpLTV

    model = _chain()
    x0, goal = _ends(model)
    ctrl = OsqpLTV(model, **TASK)
    ctrl.step(x0, goal)
    plan = ctrl.last_result
    h, eps, nx = TASK["dt"], 1e-6, model.nx
    ubar = np.clip(model.equilibrium_input(goal), -60, 60)
    u_steps = plan.u[slmpc.problem.segment_of_step(TASK["horizon"], TASK["segments"])]
    xbar, x = x0.copy(), x0.copy()
    for k, u in enumerate(u_steps):
        A = np.column_stack([(_rk4(model, xbar + eps * e, ubar, h) - _rk4(model, xbar - eps * e, ubar, h)) / (2 * eps)
                             for e in np.eye(nx)])
        B = np.column_stack([(_rk4(model, xbar, ubar + eps * e, h) - _rk4(model, xbar, ubar - eps * e, h)) / (2 * eps)
                             for e in np.eye(N)])
        nominal = _rk4(model, xbar, ubar, h)
        x = nominal + A @ (x - xbar) + B @ (u - ubar)
        xbar = nominal
        np.testing.assert_allclose(plan.x_pred[k + 1], x, atol=1e-4, err_msg=f"prediction step {k + 1}")
    assert np.abs(plan.x_pred[-1] - xbar).max() > 0.1  # the plan moved far from the rollout


def test_a_failed_solve_falls_back_to_a_finite_input_inside_the_bounds():
    from slmpc.peers import OsqpLTV

    model = _chain()
    x0, goal = _ends(model)
    ctrl = OsqpLTV(model, max_iter=1, **TASK)
    u = ctrl.step(x0, goal)
    rec = ctrl.records[-1]
    assert rec.status == "fallback" and not rec.success
    assert "fell back to 'hold'" in rec.message
    np.testing.assert_allclose(u, np.clip(model.equilibrium_input(goal), -60, 60))


def test_bad_options_name_what_was_expected():
    from slmpc.peers import OsqpLTV

    with pytest.raises(ParameterError, match="segments must be <= horizon \\(20\\), got 30"):
        OsqpLTV(_chain(), **{**TASK, "segments": 30})
    with pytest.raises(UnknownOptionError, match="fallback"):
        OsqpLTV(_chain(), fallback="zero", **TASK)
