"""The plain Jacobi iteration along the prediction (slmpc.analysis.jacobi): exact where
the joints do not couple, and the iteration it states by condensed blocks equals the one
a user would write with rollouts of each joint's own model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import slmpc
from slmpc.analysis.jacobi import jacobi, jacobi_map, jacobi_rate
from slmpc.errors import ParameterError, ShapeError
from slmpc.solvers.cooperative import block_variables
from slmpc.solvers.qp import box_qp, condense, segment_layout


def _step(n=3, horizon=12, segments=4, **extra):
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=horizon,
                     segments=segments, Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=1,
                     terminal="lqr", **extra)
    x0 = np.concatenate([np.full(n, -0.3), 0.2 * np.ones(n)])
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    return ctrl.build_problem(x0, goal, ctrl.goal_input(goal))


def _decoupled(problem):
    """``problem`` whose coupled model is its joints' own blocks side by side: no coupling."""
    idx = problem.index
    J, ns = idx.states.shape
    nx, nu = problem.nx, problem.nu
    A, B, c = np.zeros((1, nx, nx)), np.zeros((1, nx, nu)), np.zeros((1, nx))
    Q, Q_f, R = np.zeros((1, nx, nx)), np.zeros((1, nx, nx)), np.zeros((1, nu, nu))
    x0, xr, ur = np.zeros((1, nx)), np.zeros((1, nx)), np.zeros((1, nu))
    m = problem.model
    for j in range(J):
        s, i = idx.states[j], idx.inputs[j]
        A[0][np.ix_(s, s)], B[0][np.ix_(s, i)], c[0, s] = m.Ad[j], m.Bd[j], m.cd[j]
        Q[0][np.ix_(s, s)], Q_f[0][np.ix_(s, s)], R[0][np.ix_(i, i)] = problem.Q[j], problem.Q_f[j], problem.R[j]
        x0[0, s], xr[0, s], ur[0, i] = problem.x0[j], problem.x_ref[j], problem.u_ref[j]
    full = problem.coupled
    model = dataclasses.replace(full.model, Ad=A, Bd=B, cd=c)
    coupled = dataclasses.replace(full, model=model, x0=x0, x_ref=xr, u_ref=ur, Q=Q, Q_f=Q_f, R=R, x_path=None,
                                  u_path=None)
    return dataclasses.replace(problem, coupled=coupled)


def test_without_coupling_one_iteration_is_the_optimum_from_any_start():
    problem = _decoupled(_step())
    n = problem.segments * problem.nu
    M, h = jacobi_map(problem)
    assert np.abs(M).max() < 1e-9 * max(1.0, np.abs(h).max())
    full = condense(problem.coupled)
    optimum = -np.linalg.solve(full.P[0], full.q[0])
    start = np.random.default_rng(0).uniform(-1.0, 1.0, n)
    run = jacobi(problem, start, 2)
    np.testing.assert_allclose(run.plans[1], optimum, rtol=1e-8, atol=1e-8 * np.abs(optimum).max())
    np.testing.assert_allclose(run.plans[2], run.plans[1], atol=1e-9 * np.abs(optimum).max())
    assert jacobi_rate(problem)["spectral_radius"] < 1e-9


def _rollout_jacobi(problem, z, box):
    """One Jacobi iteration written with rollouts: each joint's own block model driven by
    the per-step disturbance that makes it reproduce the coupled prediction of ``z``, its
    own cost's quadratic recovered from cost evaluations (exact: the cost is quadratic)."""
    full, S, nu, H = problem.coupled, problem.segments, problem.nu, problem.horizon
    seg = segment_layout(H, S)[0]
    U = z.reshape(S, nu)
    A, B, c = full.model.Ad[0], full.model.Bd[0], full.model.cd[0]
    X = [full.x0[0]]
    for k in range(H):
        X.append(A @ X[-1] + B @ U[seg[k]] + c)
    X = np.array(X)
    var, mask = block_variables(problem.index, S, nu)
    out = z.copy()
    m = problem.model
    for j, (s, i) in enumerate(zip(problem.index.states, problem.index.inputs)):
        Xj, Uj = X[:, s], U[:, i]
        e = Xj[1:] - (Xj[:-1] @ m.Ad[j].T + Uj[seg] @ m.Bd[j].T + m.cd[j])  # the coupling, per step

        def cost(v, j=j, s=s, e=e):
            x, total = problem.x0[j].copy(), 0.0
            V = v.reshape(S, len(i))
            for k in range(H):
                if k:
                    total += (x - problem.x_ref[j]) @ problem.Q[j] @ (x - problem.x_ref[j])
                du = V[seg[k]] - problem.u_ref[j]
                total += du @ problem.R[j] @ du
                x = m.Ad[j] @ x + m.Bd[j] @ V[seg[k]] + m.cd[j] + e[k]
            return total + (x - problem.x_ref[j]) @ problem.Q_f[j] @ (x - problem.x_ref[j])

        k = S * len(i)
        eye = np.eye(k)
        base = cost(np.zeros(k))
        grad = np.array([(cost(eye[a]) - cost(-eye[a])) / 2.0 for a in range(k)])
        hess = np.array([[cost(eye[a] + eye[b]) - cost(eye[a]) - cost(eye[b]) + base for b in range(k)]
                         for a in range(k)])
        lo, hi = np.tile(problem.lo[j], S), np.tile(problem.hi[j], S)
        v = box(hess[None], grad[None], lo[None], hi[None], np.clip(z[var[j]], lo, hi)[None])[0]
        out[var[j][mask[j]]] = v[mask[j]]
    return out


@pytest.mark.parametrize("bounded", [False, True])
def test_condensed_iteration_equals_the_rollout_iteration(bounded):
    problem = _step()
    if bounded:  # bounds that bind at the start: each joint's box QP then meets them
        problem = dataclasses.replace(problem, lo=np.full_like(problem.lo, -0.35), hi=np.full_like(problem.hi, 0.3))

    def box(P, q, lo, hi, z0):
        return box_qp(P, q, lo, hi, z0, 1e-13, 1e-14, 500)[0]

    n = problem.segments * problem.nu
    z = np.clip(np.random.default_rng(1).uniform(-0.4, 0.4, n), -0.35 if bounded else -1, 0.3 if bounded else 1)
    run = jacobi(problem, z, 2, box if bounded else None)
    unbounded = (lambda P, q, lo, hi, z0: -np.linalg.solve(P, q[..., None])[..., 0])
    for k in range(2):
        expected = _rollout_jacobi(problem, run.plans[k], box if bounded else unbounded)
        np.testing.assert_allclose(run.plans[k + 1], expected, rtol=1e-6, atol=1e-6)
    if bounded:
        assert np.any(np.isclose(run.plans[1], 0.3)) or np.any(np.isclose(run.plans[1], -0.35))


def test_the_map_is_the_unconstrained_iteration():
    problem = _step()
    M, h = jacobi_map(problem)
    z = np.random.default_rng(2).uniform(-1.0, 1.0, h.size)
    run = jacobi(problem, z, 3)
    for k in range(3):
        np.testing.assert_allclose(run.plans[k + 1], M @ run.plans[k] + h, rtol=1e-9, atol=1e-9)
    rate = jacobi_rate(problem)
    assert rate["spectral_radius"] == pytest.approx(np.abs(np.linalg.eigvals(M)).max())
    assert rate["relaxed_radius"] <= rate["spectral_radius"] + 1e-12


def test_refuses_a_step_without_its_coupled_model_and_a_plan_of_the_wrong_shape():
    problem = _step()
    with pytest.raises(ParameterError, match="problem has no coupled model"):
        jacobi(dataclasses.replace(problem, coupled=None), np.zeros(12), 1)
    with pytest.raises(ShapeError, match=r"z0 has shape \(5,\), expected \(12,\)"):
        jacobi(problem, np.zeros(5), 1)
    with pytest.raises(ParameterError, match="iterations"):
        jacobi(problem, np.zeros(12), -1)
