"""A planar chain's Coupled-Torque blocks in O(N) (``slmpc.models._chain_ct``) against
extended precision, the dense kernel on the chain's factorization, and the closed loop on
the dense path."""

from __future__ import annotations

import mpmath
import numpy as np
import pytest

import slmpc
from slmpc.linearization.blocks import partition_blocks
from slmpc.models._chain_ct import chain_inverse_diagonals
from slmpc.models._chain_recursions import chain_generators
from slmpc.problem._coupled_torque_kernel import (METHODS, OK, PADE6, PADE13, chain_coupled_torque_step,
                                                  coupled_torque_step)
from slmpc.problem.chain_coupling import ChainCoupling


def _chain(rng, n):
    return slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 1.5, n), l=rng.uniform(0.2, 0.4, n),
                                     lc=rng.uniform(0.05, 0.15, n), inertia=rng.uniform(0.005, 0.02, n),
                                     friction=rng.uniform(0.05, 0.2, n))


@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_inverse_diagonals_against_extended_precision(n):
    """``diag(D^-1)`` and ``diag(D^-1 C)`` by the recursions against the same products in
    40-digit arithmetic, to what the mass matrix's conditioning allows."""
    rng = np.random.default_rng(n)
    arm = _chain(rng, n)
    q, qd = rng.uniform(-1.5, 1.5, n), rng.normal(size=n)
    delta, gamma, ok = chain_inverse_diagonals(*chain_generators(arm.m, arm.l, arm.lc, arm.inertia), q, qd)
    assert ok
    D, C = arm.mass_matrix(q), arm.coriolis_matrix(q, qd)
    with mpmath.workdps(40):
        Di = mpmath.matrix(D.tolist()) ** -1
        P = Di * mpmath.matrix(C.tolist())
        want_delta = np.array([float(Di[i, i]) for i in range(n)])
        want_gamma = np.array([float(P[i, i]) for i in range(n)])
    tol = 50 * np.finfo(float).eps * np.linalg.cond(D)
    np.testing.assert_allclose(delta, want_delta, rtol=tol, atol=0)
    np.testing.assert_allclose(gamma, want_gamma, rtol=0, atol=tol * np.abs(want_gamma).max())


def test_inverse_diagonals_say_when_the_mass_matrix_is_not_positive_definite():
    arm = slmpc.robots.planar_chain(3)
    l, f, kappa = chain_generators(arm.m, arm.l, arm.lc, arm.inertia)
    *_, ok = chain_inverse_diagonals(l, f, -kappa, np.zeros(3), np.zeros(3))
    assert not ok


@pytest.mark.parametrize("n", [1, 2, 7, 30])
@pytest.mark.parametrize("case", ["torque", "inner PD", "inner PD, no compensation"])
@pytest.mark.parametrize("method", ["zoh", "euler"])
def test_blocks_equal_the_dense_kernels(n, case, method):
    """Every output of ``chain_coupled_torque_step`` against ``coupled_torque_step`` on the
    chain's dense factorization, with a joint force that enters as the input does."""
    rng = np.random.default_rng(100 + n)
    arm = _chain(rng, n)
    model = {"torque": arm, "inner PD": slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0),
             "inner PD, no compensation": slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0,
                                                                gravity_compensation=False)}[case]
    parts = ChainCoupling.of(model)
    index = partition_blocks(model.partition)
    for _ in range(3):
        x, u, force = np.r_[rng.uniform(-1, 1, n), rng.normal(size=n)], rng.normal(size=n), rng.normal(size=n)
        A, B, c = model.factorized(x)
        want = coupled_torque_step(A, B, c, x, u, np.zeros(2 * n), force, index.states, index.inputs, 0.01,
                                   METHODS[method], PADE6, PADE13, True)
        got = chain_coupled_torque_step(*parts.generators, arm.friction, arm._mu, arm.g, parts.kp, parts.kd,
                                        parts.gain, parts.compensated, x, u, force, index.states, 0.01,
                                        METHODS[method], PADE6, PADE13)
        assert got[-1] == want[-1] == OK
        # both round as the mass matrix's conditioning says (test_inverse_diagonals_...)
        tol = 50 * np.finfo(float).eps * np.linalg.cond(arm.mass_matrix(x[:n]))
        # the frozen coupling is a difference: it rounds as the terms it subtracts
        terms = max(1.0, np.abs(A @ x).max(), np.abs(B @ u).max(), np.abs(B @ force).max())
        for k, (a, b) in enumerate(zip(got[:-1], want[:-1])):
            assert a.shape == b.shape
            scale = terms if k in (2, 5) else max(1.0, np.abs(b).max())
            np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale)


def test_the_controller_takes_the_chains_blocks_and_closes_the_same_loop():
    """Under Coupled Torque on a planar chain the step's blocks come from the recursions
    (no factorization formed); the closed loop equals the dense path's to rounding, with a
    disturbance estimate in the loop; arms and options that need the dense model keep it."""
    from slmpc.estimation import KalmanEstimator

    n = 12
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    options = dict(linearization="coupled_torque", solver="qp", dt=0.01, horizon=30, segments=6,
                   Q=[100.0] * n + [1.0] * n, R=0.01)
    fast = slmpc.MPC(model, estimator=KalmanEstimator(model, 0.01, gain="steady"), **options)
    dense = slmpc.MPC(model, estimator=KalmanEstimator(model, 0.01, gain="steady"), **options)
    assert fast.data.chain_blocks is not None
    dense.data.chain_blocks = None  # the dense kernel on the chain's factorization
    x0, goal = np.r_[np.full(n, -0.3), np.zeros(n)], np.r_[np.full(n, 0.2), np.zeros(n)]
    plant = slmpc.simulation.Plant(model, x0, disturbance=lambda t, x: np.full(n, 0.3))
    for _ in range(40):
        u = fast.step(plant.x[:n], goal)
        np.testing.assert_allclose(u, dense.step(plant.x[:n], goal), rtol=0, atol=1e-8)
        assert fast.data.factorization is None and dense.data.factorization is not None
        plant.step(u, 0.01)
    assert np.abs(fast.estimate.d).max() > 0.05  # the disturbance entered the blocks
    panda = slmpc.robots.inner_pd(slmpc.robots.load("panda"), kp=20.0, kd=6.0)
    assert slmpc.MPC(panda, solver="qp").data.chain_blocks is None
    assert slmpc.MPC(arm, solver="qp", coupling_iterations=1).data.chain_blocks is None  # formed coupled model
    assert slmpc.MPC(arm, solver="qp", coupling_iterations=1, coupling_model="semi_implicit").data.chain_blocks \
        is not None
    assert slmpc.MPC(arm, solver="qp", linearization="fixed_state").data.chain_blocks is None
