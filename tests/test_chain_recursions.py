"""The planar chain's D, D^-1 and C applied in O(N) (slmpc.models._chain_recursions)
against the dense matrices of PlanarChain and the compiled Fixed-State factorization."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.models._chain_recursions import (chain_generators, coriolis_product, fixed_state_product, mass_product,
                                            mass_solve)


def _chain(n, rng):
    # uneven links, so that every generator term is exercised
    return slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 2.0, n), l=rng.uniform(0.2, 0.6, n),
                                     lc=rng.uniform(0.05, 0.2, n), inertia=rng.uniform(0.0, 0.02, n),
                                     friction=rng.uniform(0.0, 0.3, n))


def _generators(arm):
    return chain_generators(arm.m, arm.l, arm.lc, arm.inertia)


@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_products_and_solves_equal_the_dense_matrices(n):
    rng = np.random.default_rng(n)
    arm = _chain(n, rng)
    l, f, kappa = _generators(arm)
    q, qd, v = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.standard_normal(n)
    D = arm.mass_matrix(q)
    C = arm.coriolis_matrix(q, qd) + np.diag(arm.friction)
    scale = np.abs(D).max() * np.abs(v).max()
    np.testing.assert_allclose(mass_product(l, f, kappa, q, v), D @ v, atol=1e-12 * scale)
    x, ok = mass_solve(l, f, kappa, q, v)
    assert ok
    np.testing.assert_allclose(x, np.linalg.solve(D, v), rtol=1e-9, atol=1e-9 * np.abs(np.linalg.solve(D, v)).max())
    for transpose, matrix in ((False, C), (True, C.T)):
        np.testing.assert_allclose(coriolis_product(l, f, arm.friction, q, qd, v, transpose), matrix @ v,
                                   atol=1e-12 * max(1.0, np.abs(matrix).max() * np.abs(v).max()))


def test_fixed_state_product_equals_the_compiled_factorization():
    rng = np.random.default_rng(7)
    n = 7
    arm = _chain(n, rng)
    l, f, kappa = _generators(arm)
    x0 = rng.uniform(-1, 1, 2 * n)
    A, B, c = arm.factorized(x0)
    x, u = rng.uniform(-1, 1, 2 * n), rng.uniform(-5, 5, n)
    out, ok = fixed_state_product(l, f, kappa, arm.friction, arm._mu, arm.g, x0[:n], x0[n:], x, u)
    assert ok
    expected = A @ x + B @ u + c
    np.testing.assert_allclose(out, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_a_mass_matrix_that_is_not_positive_definite_is_reported():
    arm = _chain(3, np.random.default_rng(0))
    l, f, kappa = _generators(arm)
    _, ok = mass_solve(l, f, -kappa, np.zeros(3), np.ones(3))
    assert not ok
