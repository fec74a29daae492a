"""Linearization along the predicted trajectory: the time-varying step problem."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.errors import ParameterError
from slmpc.problem import LTVProblem
from slmpc.solvers import GeneticSolver, QPSolver


def _arm(n=4):
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    return slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)


def _random_ltv(rng, H=9, S=3, nx=4, nu=2):
    A = np.eye(nx) + 0.1 * rng.standard_normal((H, nx, nx))
    B = rng.standard_normal((H, nx, nu))
    c = 0.1 * rng.standard_normal((H, nx))
    M = rng.standard_normal((nx, nx))
    Q = (M @ M.T + np.eye(nx))[None]
    R = np.diag(rng.uniform(0.1, 1.0, nu))[None]
    return LTVProblem(A, B, c, rng.standard_normal((1, nx)), rng.standard_normal((1, nx)), rng.standard_normal((1, nu)),
                      Q, R, 2.0 * Q, np.full((1, nu), -1.0), np.full((1, nu), 1.0), H, S, nx, nu)


def test_condensed_cost_equals_the_rollout():
    rng = np.random.default_rng(0)
    problem = _random_ltv(rng)
    P, q, const = problem.condense()
    U = rng.uniform(-1, 1, (1, 5, problem.segments, problem.nu))
    z = U[0].reshape(5, -1)
    np.testing.assert_allclose(0.5 * np.einsum("pi,ij,pj->p", z, P, z) + z @ q + const, problem.evaluate(U)[0],
                               rtol=1e-10)


@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("H, S", [(9, 3), (10, 10), (7, 1)])
def test_compiled_condensing_and_rollout_equal_numpy(H, S, moving):
    """``condense_ltv`` and ``rollout_ltv`` against ``LTVProblem.condense`` and
    ``rollout`` (the NumPy reference), with fixed and moving references, uneven and
    one-step segments; and the condensed cost against the compiled rollout."""
    from slmpc.solvers import _qp_kernels as kernels

    rng = np.random.default_rng(H + S + moving)
    problem = _random_ltv(rng, H=H, S=S)
    if moving:
        problem.x_path = rng.standard_normal((1, H + 1, problem.nx))
        problem.u_path = rng.standard_normal((1, H, problem.nu))
    arrays = (problem.As, problem.Bs, problem.cs, problem.x0[0], problem.x_refs[0], problem.u_refs[0], problem.Q[0],
              problem.R[0], problem.Q_f[0], problem.seg)
    P, q, const = kernels.condense_ltv(*arrays, S)
    P_ref, q_ref, const_ref = problem.condense()
    np.testing.assert_allclose(P, P_ref, rtol=1e-12, atol=1e-12 * np.abs(P_ref).max())
    np.testing.assert_allclose(q, q_ref, rtol=1e-12, atol=1e-12 * np.abs(q_ref).max())
    assert const == pytest.approx(const_ref, rel=1e-12)
    np.testing.assert_array_equal(P, P.T)
    U = rng.uniform(-1, 1, (S, problem.nu))
    cost, X = kernels.rollout_ltv(*arrays, U)
    cost_ref, X_ref = problem.rollout(U[None, None])
    np.testing.assert_allclose(X, X_ref[:, 0, 0], rtol=1e-12, atol=1e-12)
    assert cost == pytest.approx(cost_ref[0, 0], rel=1e-12)
    z = U.reshape(-1)
    assert 0.5 * z @ P @ z + q @ z + const == pytest.approx(cost, rel=1e-10)


def test_compiled_trajectory_step_equals_numpy():
    """The trajectory-linearized QP step with the compiled kernels and with ``jit=False``
    (NumPy condensing, box QP and rollout) over a closed loop: the same commands."""
    model = _arm(4)
    x0, goal = np.concatenate([np.full(4, -0.3), np.zeros(4)]), np.concatenate([np.full(4, 0.2), np.zeros(4)])
    options = dict(dt=0.01, horizon=20, segments=5, Q=[100.0] * 4 + [1.0] * 4, R=0.01, linearize_along="trajectory",
                   u_min=-0.1, u_max=0.3)
    fast = slmpc.MPC(model, linearization="taylor", solver="qp", **options)
    numpy = slmpc.MPC(model, linearization="taylor", solver="qp", jit=False, **options)
    plant = slmpc.simulation.Plant(model, x0)
    bounded = 0
    for _ in range(40):
        u = fast.step(plant.x, goal)
        np.testing.assert_allclose(u, numpy.step(plant.x, goal), rtol=0, atol=1e-9)
        a, b = fast.last_result, numpy.last_result
        assert a.iterations == b.iterations and a.cost == pytest.approx(b.cost, rel=1e-9)
        np.testing.assert_allclose(a.x_pred, b.x_pred, rtol=0, atol=1e-9)
        bounded += bool(np.any(np.isclose(a.u, 0.3)) or np.any(np.isclose(a.u, -0.1)))
        plant.step(u, 0.01)
    assert "along the trajectory" in fast.records[-1].message and bounded  # the LTV step, bounds met


def test_constant_matrices_give_the_time_invariant_problem():
    model = _arm(3)
    x = np.concatenate([np.full(3, -0.2), 0.1 * np.ones(3)])
    goal = np.concatenate([np.full(3, 0.2), np.zeros(3)])
    ctrl = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.01, horizon=20, segments=4,
                     Q=[100.0] * 3 + [1.0] * 3, R=0.01)
    lti = ctrl.build_problem(x, goal, ctrl.goal_input(goal))
    H = lti.horizon
    m = lti.model
    ltv = LTVProblem(np.repeat(m.Ad, H, 0), np.repeat(m.Bd, H, 0), np.repeat(m.cd, H, 0), lti.x0, lti.x_ref, lti.u_ref,
                     lti.Q, lti.R, lti.Q_f, lti.lo, lti.hi, H, lti.segments, lti.nx, lti.nu)
    a, b = QPSolver(backend="batched").solve(lti), QPSolver().solve(ltv)  # both exact to rounding
    assert b.success and b.cost == pytest.approx(a.cost, rel=1e-8)
    np.testing.assert_allclose(b.u, a.u, atol=1e-6)
    ga = GeneticSolver(population=16, generations=3).solve(ltv)  # the GA takes it as well
    assert ga.success and ga.cost >= b.cost - 1e-9 * abs(b.cost)


def test_trajectory_linearized_taylor_reaches_and_uses_the_last_plan():
    model = _arm(5)
    x0 = np.concatenate([np.full(5, -0.3), np.zeros(5)])
    goal = np.concatenate([np.full(5, 0.2), np.zeros(5)])
    ctrl = slmpc.MPC(model, linearization="taylor", solver="qp", dt=0.01, horizon=30, segments=6,
                     Q=[100.0] * 5 + [1.0] * 5, R=0.01, linearize_along="trajectory")
    res = slmpc.simulate(model, ctrl, x0, goal, 2.5)
    assert res.final_position_error < 1e-3 and res.summary()["fallback_steps"] == 0
    assert "along the trajectory" in ctrl.records[-1].message  # after the first step: the LTV problem


def test_linearize_along_is_checked():
    with pytest.raises(ParameterError, match=r"linearize_along='trajectory' linearizes Fixed State or Taylor"):
        slmpc.MPC(_arm(2), linearization="coupled_torque", linearize_along="trajectory")
    with pytest.raises(slmpc.UnknownOptionError, match=r"unknown linearize_along 'path'"):
        slmpc.MPC(_arm(2), linearization="taylor", linearize_along="path")
