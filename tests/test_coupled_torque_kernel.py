"""The compiled Coupled-Torque, Fixed-State and Taylor step models against their NumPy reference.

:meth:`slmpc.problem.OCP.discrete_model` makes a Coupled-Torque or Fixed-State step in
one compiled call (:mod:`slmpc.problem._coupled_torque_kernel`), Taylor's too from the
model's ``taylor_terms``; the reference is :func:`slmpc.linearization.coupled_torque`
(or ``fixed_state``, ``taylor``) then
:data:`slmpc.discretization.DISCRETIZATIONS`.
Both must give the same blocks to rounding, on every model's layout (padded or not),
under both discretizations, with and without a joint disturbance, and the same typed
errors when something is not finite.
"""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.discretization import DISCRETIZATIONS
from slmpc.errors import NonFiniteModelError, ParameterError
from slmpc.linearization import LINEARIZATIONS
from slmpc.models import JointBlock
from slmpc.problem import OCP
from slmpc.problem._coupled_torque_kernel import METHODS

from .conftest import random_input, random_state

DT = 0.01
#: agreement of the blocks: the gathers and the exponential are the same operations
#: (exact), the coupling's sums may round differently from BLAS's
RTOL = 1e-12


def _padded_model():
    """A user model whose joint blocks differ in size (3, 2 and 1 states; 1, 2 and no
    inputs): every block is padded to 3 states and 2 inputs, with cross-block coupling."""
    nx, nu = 6, 3

    def A(x):
        M = 0.3 * np.cos(np.add.outer(x, 0.5 * x))
        return M - 2.0 * np.eye(nx)

    def B(x):
        return 0.5 + 0.2 * np.sin(np.add.outer(x, np.arange(nu)))

    def c(x):
        return 0.1 * np.sin(x)

    partition = [JointBlock("a", (0, 2, 4), (0,)), JointBlock("b", (1, 3), (1, 2)), JointBlock("c", (5,), ())]
    return slmpc.robots.from_factorized(A, B, nx=nx, nu=nu, c=c, partition=partition, name="padded")


def _reference(ocp, data, x, u, d=None):
    """``(lin, Ad, Bd, cd)`` of the NumPy path (what ``discrete_model`` did before the kernel)."""
    model = ocp.model
    if ocp.linearization == "coupled_torque":
        lin = LINEARIZATIONS["coupled_torque"](model, x, u, index=data.index)
    else:
        lin = LINEARIZATIONS[ocp.linearization](model, x, u)
    c = lin.c
    if d is not None:
        c = c + data.index.gather_state(model.joint_force_input(x) @ d)
    Ad, Bd, cd = DISCRETIZATIONS[ocp.discretization](lin.A, lin.B, c, ocp.dt)
    return lin, Ad, Bd, cd


def _close(actual, expected):
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=RTOL * scale)


def _check(model, rng, discretization, disturbance=False, draws=3, linearization="coupled_torque"):
    ocp = OCP.create(model, linearization=linearization, dt=DT, horizon=4, segments=2,
                     discretization=discretization)
    data = ocp.create_data()
    for _ in range(draws):
        x, u = random_state(model, rng, 0.7), random_input(model, rng)
        d = rng.standard_normal(len(model.partition)) if disturbance else None
        disc = ocp.discrete_model(data, x, u, d)
        lin, Ad, Bd, cd = _reference(ocp, data, x, u, d)
        for got, want in ((disc.Ad, Ad), (disc.Bd, Bd), (disc.cd, cd)):
            assert got.shape == want.shape and got.flags.c_contiguous
            _close(got, want)
        # what the estimator reads: the step model and the factorization at x
        x_s, lin_s, Ad_s, Bd_s, cd_s = data.step_model
        assert np.array_equal(x_s, x) and isinstance(lin_s, type(lin)) and lin_s.index is data.index
        assert lin_s.method == linearization and (lin_s.nx, lin_s.nu) == (model.nx, model.nu)
        if data.chain_blocks is None:  # the same arithmetic as the reference
            np.testing.assert_array_equal(lin_s.A, lin.A)
            np.testing.assert_array_equal(lin_s.B, lin.B)
        else:  # a planar chain's blocks by O(N) recursions: the same to rounding
            _close(lin_s.A, lin.A)
            _close(lin_s.B, lin.B)
        _close(lin_s.c, lin.c)
        np.testing.assert_array_equal(lin_s.x_start, x)
        np.testing.assert_array_equal(lin_s.u_start, u)
        assert Ad_s is disc.Ad and Bd_s is disc.Bd and cd_s is disc.cd
        if linearization == "taylor" or data.chain_blocks is not None:  # no factorization of the model was made
            assert data.factorization is None
            continue
        assert np.array_equal(data.factorization[0], x)
        for got, want in zip(data.factorization[1], model.factorized(x)):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
@pytest.mark.parametrize("discretization", sorted(METHODS))
def test_kernel_matches_the_numpy_path_on_every_model(any_model, discretization, linearization, rng):
    _check(any_model, rng, discretization, linearization=linearization)


@pytest.mark.parametrize("discretization", sorted(METHODS))
def test_kernel_matches_the_numpy_path_on_padded_blocks(discretization, rng):
    model = _padded_model()
    index = OCP.create(model, linearization="coupled_torque").create_data().index
    assert (index.states < 0).any() and (index.inputs < 0).any()  # the layout is padded
    _check(model, rng, discretization)


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
@pytest.mark.parametrize("discretization", sorted(METHODS))
@pytest.mark.parametrize("name", ["inner_pd", "soft_arm"])
def test_kernel_matches_the_numpy_path_under_a_disturbance(name, discretization, linearization, rng):
    arm = slmpc.robots.planar_chain(3)
    model = slmpc.robots.inner_pd(arm, kp=10.0, kd=2.0) if name == "inner_pd" else \
        slmpc.robots.soft_arm(arm, stiffness=8.0, gamma_plus=2e-4)
    _check(model, rng, discretization, disturbance=True, linearization=linearization)


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
def test_the_benchmark_arm_steps_as_before(linearization, rng):
    """The 7-joint chain of the step benchmark: whole step problems agree."""
    arm = slmpc.robots.planar_chain(7, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    _check(slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0), rng, "zoh", draws=5, linearization=linearization)


def _poisoned(where: str, bad: float):
    """A two-link user model whose factorization holds ``bad`` in an own block of ``A``,
    a cross term of ``A`` (it lands in the coupling ``c``) or in ``B``."""
    base = slmpc.robots.two_link()

    def A(x):
        M = base.factorized(x)[0].copy()
        if where == "own":
            M[2, 2] = bad
        elif where == "cross":
            M[2, 1] = bad
        return M

    def B(x):
        M = base.factorized(x)[1].copy()
        if where == "B":
            M[3, 1] = bad
        return M

    return slmpc.robots.from_factorized(A, B, 4, 2, c=lambda x: base.factorized(x)[2], partition=base.partition)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("linearization,where,matrix", [("coupled_torque", "own", "A"), ("coupled_torque", "cross", "c"),
                                                        ("coupled_torque", "B", "B"), ("fixed_state", "cross", "A"),
                                                        ("fixed_state", "B", "B"), ("taylor", "B", "A")])
def test_non_finite_linearization_raises_as_the_numpy_path(linearization, where, matrix, bad):
    ocp = OCP.create(_poisoned(where, bad), linearization=linearization, dt=DT, horizon=4, segments=2)
    with pytest.raises(NonFiniteModelError, match=f"linearization '{linearization}' produced non-finite values "
                                                  f"in {matrix}$"), np.errstate(all="ignore"):
        ocp.discrete_model(ocp.create_data(), np.array([0.1, 0.2, 0.0, 0.0]), np.zeros(2))


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
def test_non_finite_discretization_raises_as_the_numpy_path(linearization):
    """Finite blocks whose exponential overflows: the discretization stage is named."""
    ocp = OCP.create(_poisoned("own", 1e5), linearization=linearization, dt=DT, horizon=4, segments=2)
    with pytest.raises(NonFiniteModelError, match="discretization 'zoh' produced non-finite values in Ad$"), \
            np.errstate(all="ignore"):
        ocp.discrete_model(ocp.create_data(), np.array([0.1, 0.2, 0.0, 0.0]), np.zeros(2))


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state", "taylor"])
@pytest.mark.parametrize("which", ["x_start", "u_start"])
def test_non_finite_start_raises_as_the_numpy_path(which, linearization):
    model = slmpc.robots.two_link()
    ocp = OCP.create(model, linearization=linearization, dt=DT, horizon=4, segments=2)
    x, u = np.array([0.1, 0.2, 0.0, 0.0]), np.zeros(2)
    (x if which == "x_start" else u)[0] = np.nan
    with pytest.raises(ParameterError, match=f"{which} must be finite"):
        ocp.discrete_model(ocp.create_data(), x, u)
