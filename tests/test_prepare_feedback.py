"""The real-time-iteration split: prepare before the measurement, feedback only solves."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import slmpc
from slmpc.solvers import QPSolver


def _ctrl(linearization="coupled_torque", n=4, **kw):
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    kw.setdefault("split", True)
    return slmpc.MPC(model, linearization=linearization, solver="qp", dt=0.01, horizon=30, segments=6,
                     Q=[100.0] * n + [1.0] * n, R=0.01, **kw), n


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
def test_feedback_solves_the_prepared_problem_from_the_measured_state(linearization):
    ctrl, n = _ctrl(linearization)
    x = np.concatenate([np.full(n, -0.3), np.zeros(n)])
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    ctrl.step(x, goal)
    x_hat = ctrl.last_result.x_pred[1]
    u_prev = ctrl.records[-1].u.copy()
    assert ctrl.prepare(goal)
    x_meas = x_hat + 0.01 * np.random.default_rng(0).standard_normal(2 * n)  # the arm is not where predicted
    u = ctrl.feedback(x_meas, goal)
    # oracle: the problem linearized at the predicted state, started from the measured one
    oracle_ctrl, _ = _ctrl(linearization, split=False)
    problem = oracle_ctrl.build_problem(x_hat, goal, u_prev)
    problem = replace(problem, x0=problem.index.gather_state(x_meas))
    ref = QPSolver(backend="batched").solve(problem)
    np.testing.assert_allclose(u, np.clip(ref.u0, ctrl.u_min, ctrl.u_max), atol=1e-6)
    assert ctrl.records[-1].success and "prepared" in ctrl.records[-1].message


def test_closed_loop_with_the_split_reaches_like_step():
    ctrl, n = _ctrl("fixed_state")
    x0 = np.concatenate([np.full(n, -0.3), np.zeros(n)])
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    plant = slmpc.simulation.Plant(ctrl.model, x0)
    x = x0.copy()
    for _ in range(200):
        u = ctrl.feedback(x, goal)
        x = plant.step(u, ctrl.dt)
        ctrl.prepare(goal)
    assert np.abs(x[:n] - goal[:n]).max() < 1e-3
    assert sum("prepared" in r.message for r in ctrl.records) >= 190


def test_without_a_prepared_step_feedback_is_step():
    ctrl, n = _ctrl("fixed_state", estimator="kalman")
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    ctrl.step(np.full(n, -0.3), goal)
    assert not ctrl.prepare(goal)  # an estimator: the split is not offered
    u = ctrl.feedback(np.full(n, -0.3), goal)
    assert np.all(np.isfinite(u)) and "prepared" not in ctrl.records[-1].message


def test_the_split_is_off_by_default():
    ctrl, n = _ctrl("fixed_state", split=False)
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    ctrl.step(np.zeros(2 * n), goal)
    assert not ctrl.prepare(goal)


def test_reset_forgets_a_prepared_step():
    ctrl, n = _ctrl("fixed_state")
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    ctrl.step(np.zeros(2 * n), goal)
    assert ctrl.prepare(goal)
    ctrl.reset()
    ctrl.feedback(np.zeros(2 * n), goal)
    assert "prepared" not in ctrl.records[-1].message and len(ctrl.records) == 1


def test_compiled_sensitivity_of_the_gradient_is_exact():
    """q(x0') = q(x0) + M (x0' - x0): the compiled segment condensing's M against a
    second condensing at another start state (q is affine in x0, P does not move)."""
    import dataclasses

    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.qp import segment_layout

    from .test_qp import random_problem

    rng = np.random.default_rng(12)
    for shape in (dict(J=3, ns=3, nb=2, H=9, S=4, pad=True), dict(J=1, ns=4, nb=2, H=12, S=3)):
        p = random_problem(rng, **shape)
        m, seg = p.model, segment_layout(p.horizon, p.segments)[0]
        P, q, _, M = kernels.condense_blocks_sensitivity(m.Ad, m.Bd, m.cd, p.x0, p.x_refs, p.u_refs, p.Q, p.R,
                                                        p.Q_f, seg, p.segments)
        dx = rng.standard_normal(p.x0.shape)
        moved = dataclasses.replace(p, x0=p.x0 + dx)
        P2, q2, _ = kernels.condense_blocks(m.Ad, m.Bd, m.cd, moved.x0, p.x_refs, p.u_refs, p.Q, p.R, p.Q_f, seg,
                                            p.segments)
        np.testing.assert_allclose(q + np.einsum("jnb,jb->jn", M, dx), q2, rtol=1e-11, atol=1e-10)
        np.testing.assert_array_equal(P, P2)
