"""Robot models: energy, closed forms against the general chain, the factorized form."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.simulation import rk4_step

from .conftest import goal_of, random_input, random_state


def _integrate_energy(arm, x0, T=2.0, h=1e-3):
    x = x0.copy()
    e0 = arm.energy(x)
    worst = 0.0
    for _ in range(int(T / h)):
        x = rk4_step(arm.dynamics, x, np.zeros(arm.n), h)
        worst = max(worst, abs(arm.energy(x) - e0))
    return worst / max(1.0, abs(e0))


@pytest.mark.parametrize("arm", [
    slmpc.robots.one_link(friction=0.0),
    slmpc.robots.two_link(friction=0.0, m=[1.3, 0.7], lc=[0.3, 0.6]),
    slmpc.robots.planar_chain(3, friction=0.0, m=[1.0, 0.5, 0.3]),
    slmpc.robots.planar_chain(6, friction=0.0),
], ids=["one_link", "two_link", "chain3", "chain6"])
def test_energy_is_conserved_without_friction_and_input(arm, rng):
    x0 = np.concatenate([rng.uniform(-1.5, 1.5, arm.n), rng.uniform(-1, 1, arm.n)])
    assert _integrate_energy(arm, x0) < 1e-7


def test_friction_dissipates_energy(rng):
    arm = slmpc.robots.two_link(friction=0.5)
    x = np.array([0.3, -0.2, 1.0, -1.0])
    energies = [arm.energy(x)]
    for _ in range(500):
        x = rk4_step(arm.dynamics, x, np.zeros(2), 1e-3)
        energies.append(arm.energy(x))
    assert np.all(np.diff(energies) <= 1e-12)


def test_planar_chain_two_equals_two_link_closed_form(rng):
    params = dict(m=[1.3, 0.6], l=[0.9, 0.7], lc=[0.35, 0.4], inertia=[0.07, 0.03], friction=[0.2, 0.05])
    closed, general = slmpc.robots.two_link(**params), slmpc.robots.planar_chain(2, **params)
    q, qd = rng.uniform(-3, 3, (50, 2)), rng.uniform(-3, 3, (50, 2))
    np.testing.assert_allclose(general.mass_matrix(q), closed.mass_matrix(q), atol=1e-14)
    np.testing.assert_allclose(general.coriolis_matrix(q, qd), closed.coriolis_matrix(q, qd), atol=1e-14)
    np.testing.assert_allclose(general.gravity(q), closed.gravity(q), atol=1e-13)
    x, u = np.hstack([q, qd]), rng.normal(size=(50, 2))
    np.testing.assert_allclose(general.dynamics(x, u), closed.dynamics(x, u), atol=1e-12)


def test_planar_chain_one_equals_one_link(rng):
    a, b = slmpc.robots.one_link(m=2.0, lc=0.3), slmpc.robots.planar_chain(1, m=2.0, lc=0.3)
    x, u = rng.normal(size=(20, 2)), rng.normal(size=(20, 1))
    np.testing.assert_allclose(a.dynamics(x, u), b.dynamics(x, u), atol=1e-13)


def test_one_link_matches_section_2_1():
    arm = slmpc.robots.one_link(m=2.0, l=1.0, lc=0.4, inertia=0.05, friction=0.0, gravity=9.81)
    q = np.array([0.3])
    assert arm.mass_matrix(q)[0, 0] == pytest.approx(2.0 * 0.4**2 + 0.05)
    assert arm.gravity(q)[0] == pytest.approx(2.0 * 0.4 * 9.81 * np.cos(0.3))


@pytest.mark.parametrize("n", [2, 4, 7])
def test_mass_matrix_spd_and_christoffel_skew(n, rng):
    arm = slmpc.robots.planar_chain(n)
    q, qd = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
    D = arm.mass_matrix(q)
    np.testing.assert_allclose(D, D.T, atol=1e-14)
    assert np.linalg.eigvalsh(D).min() > 0
    h = 1e-6
    Ddot = (arm.mass_matrix(q + h * qd) - arm.mass_matrix(q - h * qd)) / (2 * h)
    N = Ddot - 2 * arm.coriolis_matrix(q, qd)
    np.testing.assert_allclose(N, -N.T, atol=1e-7)


@pytest.mark.parametrize("n", [1, 3, 5])
def test_gravity_is_gradient_of_potential(n, rng):
    arm = slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 2, n))
    q = rng.uniform(-2, 2, n)
    h = 1e-6
    grad = [(arm.potential_energy(q + h * e) - arm.potential_energy(q - h * e)) / (2 * h) for e in np.eye(n)]
    np.testing.assert_allclose(arm.gravity(q), grad, atol=1e-7)


def test_lagrangian_oracle_for_chain(rng):
    """Independent oracle: D q'' + C q' + g from finite differences of the Lagrangian."""
    arm = slmpc.robots.planar_chain(3, friction=0.0, m=[1.0, 0.7, 0.4])
    q, qd, qdd = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)

    def L(q, qd):
        return 0.5 * qd @ arm.mass_matrix(q) @ qd - arm.potential_energy(q)

    h = 1e-5
    e = np.eye(3)
    dL_dq = np.array([(L(q + h * ei, qd) - L(q - h * ei, qd)) / (2 * h) for ei in e])

    def dL_dqd(q, qd):
        return arm.mass_matrix(q) @ qd

    # d/dt dL/dqd along the motion (q, qd, qdd)
    ddt = (dL_dqd(q + h * qd, qd + h * qdd) - dL_dqd(q - h * qd, qd - h * qdd)) / (2 * h)
    tau = ddt - dL_dq
    ours = arm.mass_matrix(q) @ qdd + arm.coriolis_matrix(q, qd) @ qd + arm.gravity(q)
    np.testing.assert_allclose(ours, tau, atol=1e-6)


def test_factorized_form_reproduces_dynamics(any_model, rng):
    for _ in range(5):
        x, u = random_state(any_model, rng), random_input(any_model, rng)
        A, B, c = any_model.factorized(x)
        np.testing.assert_allclose(A @ x + B @ u + c, any_model.dynamics(x, u), atol=1e-10)


def test_batched_dynamics_equal_single_calls(any_model, rng):
    X = np.stack([random_state(any_model, rng) for _ in range(4)])
    U = np.stack([random_input(any_model, rng) for _ in range(4)])
    single = np.stack([any_model.dynamics(x, u) for x, u in zip(X, U)])
    np.testing.assert_allclose(any_model.dynamics_batch(X, U), single, atol=1e-12)


def test_taylor_terms_along_equal_single_calls(any_model, rng):
    """``taylor_terms_along`` (compiled on the planar chains, bare and under the inner PD)
    against ``taylor_terms`` point by point, at random points and at points whose PD
    torque is clipped (the kernel declines those: they take the reference path)."""
    model = any_model
    X = np.array([random_state(model, rng, 0.7) for _ in range(6)])
    U = np.array([random_input(model, rng) for _ in range(6)])
    from slmpc.models.inner_pd import InnerPD

    if isinstance(model, InnerPD):  # commands far from the angles: the PD's torque meets its bounds
        U[:2] = np.asarray(model.u_max, dtype=float)
        X[:2, : model.n] = -np.asarray(model.u_max, dtype=float)
    f, A, B = model.taylor_terms_along(X, U)
    assert f.shape == (6, model.nx) and A.shape == (6, model.nx, model.nx) and B.shape == (6, model.nx, model.nu)
    for k in range(6):
        for got, want in zip((f[k], A[k], B[k]), model.taylor_terms(X[k], U[k])):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_factorized_along_equal_single_calls(any_model, rng):
    """``factorized_along`` (compiled on the planar chains, bare and under the inner PD)
    against ``factorized`` state by state; a non-finite state takes the per-state path."""
    model = any_model
    X = np.array([random_state(model, rng, 0.7) for _ in range(5)])
    for states in (X, np.vstack([X, np.full((1, model.nx), np.nan)])):
        with np.errstate(all="ignore"):
            try:
                want = [model.factorized(x) for x in states]
            except Exception as exc:  # a model that refuses the NaN state refuses it along a path too
                with pytest.raises(type(exc)):
                    model.factorized_along(states)
                continue
            A, B, c = model.factorized_along(states)
        assert A.shape == (len(states), model.nx, model.nx) and B.shape == (len(states), model.nx, model.nu)
        for k, (Ak, Bk, ck) in enumerate(want):
            for got, ref in zip((A[k], B[k], c[k]), (Ak, Bk, ck)):
                np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * max(1.0, np.nanmax(np.abs(ref), initial=0)))


def test_taylor_terms_along_take_the_reference_where_the_pd_torque_is_clipped(rng):
    """Under torque bounds the compiled batch declines the points whose PD torque is
    clipped; those take ``taylor_terms`` (numerical derivatives through the clip)."""
    from slmpc.models._chain_taylor import chain_taylor_along

    arm = slmpc.robots.planar_chain(3, tau_max=100.0)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    X = np.array([random_state(model, rng, 0.3) for _ in range(5)])
    X[:, 3:] = 0.0  # at rest: the torque is K_p (u - q) + g(q), |g| < 50 N m
    U = X[:, :3] + np.array([[0.0], [0.0], [10.0], [-10.0], [12.0]])  # the last three: |K_p (u - q)| >= 200 N m
    ok = chain_taylor_along(arm._M, arm._mu, arm.inertia, arm.friction, arm.g, X, U, model.kp, model.kd,
                            model._g_hat_arm is arm, arm.u_min, arm.u_max)[3]
    assert ok[:2].all() and not ok[2:].any()
    f, A, B = model.taylor_terms_along(X, U)
    for k in range(5):
        for got, want in zip((f[k], A[k], B[k]), model.taylor_terms(X[k], U[k])):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_chain_taylor_declines_non_finite_terms():
    """The compiled Taylor terms say ``ok`` False where they are not finite (a velocity
    whose square overflows), so that the caller takes its reference path."""
    from slmpc.models._chain_taylor import chain_taylor

    arm = slmpc.robots.planar_chain(3)
    q, u, none = np.array([0.1, -0.2, 0.3]), np.array([1.0, -2.0, 0.5]), np.zeros(0)
    for qd, finite in ((np.array([0.5, -1.0, 0.2]), True), (np.array([0.5, 1e200, 0.0]), False)):
        f, A, B, ok = chain_taylor(arm._M, arm._mu, arm.inertia, arm.friction, arm.g, q, qd, u, none, none, False,
                                   arm.u_min, arm.u_max)
        assert ok == finite == bool(np.isfinite(f).all() and np.isfinite(A).all() and np.isfinite(B).all())


def test_equilibrium_input_holds_the_goal(any_model, rng):
    x_goal = goal_of(any_model, rng)
    u = any_model.equilibrium_input(x_goal)
    assert np.all(u >= any_model.u_min) and np.all(u <= any_model.u_max)
    if np.all(u > any_model.u_min) and np.all(u < any_model.u_max):
        f = any_model.dynamics(x_goal, u)
        np.testing.assert_allclose(f, 0.0, atol=1e-9 * max(1.0, np.abs(x_goal).max()))


def test_inner_pd_torque_law_and_factorization(rng):
    arm = slmpc.robots.planar_chain(3)
    cmd = slmpc.robots.inner_pd(arm, kp=[4, 3, 2], kd=[1, 0.5, 0.2])
    x, u = rng.normal(size=6), rng.normal(size=3)
    tau = np.array([4, 3, 2]) * (u - x[:3]) - np.array([1, 0.5, 0.2]) * x[3:] + arm.gravity(x[:3])
    np.testing.assert_allclose(cmd.torque(x, u), tau)
    np.testing.assert_allclose(cmd.dynamics(x, u), arm.dynamics(x, tau))
    # chapter 4's A(x), B(x) for the PD form (docs/thesis-errata.md, E5), and c = 0 with exact gravity
    A, B, c = cmd.factorized(x)
    D = arm.mass_matrix(x[:3])
    Dinv = np.linalg.inv(D)
    Cm = arm.coriolis_matrix(x[:3], x[3:])
    np.testing.assert_allclose(A[3:, :3], -Dinv @ np.diag([4, 3, 2]), atol=1e-12)
    np.testing.assert_allclose(A[3:, 3:], -Dinv @ (Cm + np.diag(arm.friction) + np.diag([1, 0.5, 0.2])), atol=1e-12)
    np.testing.assert_allclose(B[3:], Dinv @ np.diag([4, 3, 2]), atol=1e-12)
    np.testing.assert_allclose(c, 0.0, atol=1e-12)
    # the command that holds a pose is the pose itself
    goal = np.array([0.3, -0.4, 0.2, 0, 0, 0])
    np.testing.assert_allclose(cmd.equilibrium_input(goal), goal[:3])


def test_inner_pd_with_wrong_gravity_model_shifts_the_equilibrium_command():
    arm = slmpc.robots.two_link(m=[1.0, 1.5])
    believed = slmpc.robots.two_link(m=[1.0, 1.0])
    cmd = slmpc.robots.inner_pd(arm, kp=5, kd=1, gravity_compensation=believed)
    goal = np.array([0.2, 0.5, 0, 0])
    u = cmd.equilibrium_input(goal)
    assert not np.allclose(u, goal[:2])
    np.testing.assert_allclose(cmd.dynamics(goal, u), 0.0, atol=1e-12)


@pytest.mark.parametrize("wrap", [False, True], ids=["torque", "command"])
def test_both_input_forms_are_controllable(wrap):
    arm = slmpc.robots.planar_chain(3)
    model = slmpc.robots.inner_pd(arm, kp=5, kd=1) if wrap else arm
    goal = np.array([0.3, -0.2, 0.4, 0, 0, 0])
    u = model.equilibrium_input(goal)
    A, B = model.jacobian(goal, u)
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(model.nx)])
    assert np.linalg.matrix_rank(ctrb, tol=1e-8) == model.nx


def test_counterexample_moves_along_orbits_of_the_saddle(rng):
    """z' = (M z) u keeps the invariant |a|^(-l2) |b|^(l1) of z' = M z in eigen-coordinates."""
    model = slmpc.robots.counterexample()
    lam, V = np.linalg.eig(model.M)
    Vinv = np.linalg.inv(V)

    def invariant(z):
        a, b = Vinv @ z
        return abs(a) ** (-lam[1]) * abs(b) ** lam[0]

    np.testing.assert_allclose(sorted(lam), [-2.3028, 1.3028], atol=1e-4)
    z = np.array([0.4, 0.9])
    inv0 = invariant(z)
    for k in range(400):
        u = np.array([np.sin(0.05 * k)])  # forward and backward
        z = rk4_step(model.dynamics, z, u, 1e-3)
        assert invariant(z) == pytest.approx(inv0, rel=1e-7)


def test_function_model_equals_factorized_model(rng):
    ref = slmpc.robots.two_link()
    f_model = slmpc.robots.from_function(ref.dynamics, nx=4, nu=2, partition=ref.partition)
    x, u = rng.normal(size=4), rng.normal(size=2)
    np.testing.assert_allclose(f_model.dynamics(x, u), ref.dynamics(x, u))
    A, B, c = f_model.factorized(x)
    np.testing.assert_allclose(A @ x + B @ u + c, ref.dynamics(x, u), atol=1e-6)


def test_joint_positions_tip_of_straight_arm():
    arm = slmpc.robots.planar_chain(3, l=[1.0, 0.5, 0.25])
    pts = arm.joint_positions(np.array([np.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(pts[-1], [0.0, 1.75], atol=1e-14)


@pytest.mark.parametrize("n", [1, 3, 7, 12])
def test_compiled_taylor_terms_equal_the_numpy_dynamics_and_jacobian(n):
    """PlanarChain.taylor_terms (one compiled call) against its NumPy dynamics and
    closed-form Jacobian, and those against central differences; the inner PD's (in the
    kernel with its own or no gravity compensation, by the chain rule on the arm's
    kernel with a second arm's) against its own NumPy jacobian; TwoLink and OneLink in
    the kernels, a user's subclass and a clipped PD torque on the NumPy path."""
    from slmpc.models.base import Model
    from slmpc.models.rigid import PlanarChain, RigidArm

    rng = np.random.default_rng(30 + n)
    arm = slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 2.0, n), l=rng.uniform(0.2, 1.0, n), friction=0.2)
    pds = [slmpc.robots.inner_pd(arm, kp=rng.uniform(5, 30, n), kd=5.0, gravity_compensation=comp)
           for comp in (True, False, slmpc.robots.planar_chain(n, m=1.2))]
    for model in (arm, *pds):
        for _ in range(3):
            x, u = np.concatenate([rng.uniform(-2, 2, n), 3 * rng.standard_normal(n)]), rng.standard_normal(n)
            f, Jx, Ju = model.taylor_terms(x, u)
            Jx0, Ju0 = model.jacobian(x, u)
            np.testing.assert_allclose(f, model.dynamics(x, u), rtol=1e-10, atol=1e-10)
            for got, want in ((Jx, Jx0), (Ju, Ju0)):
                np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(want).max()))
            Jx_fd, Ju_fd = Model.jacobian(model, x, u)
            np.testing.assert_allclose(Jx, Jx_fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(Jx_fd).max()))
            np.testing.assert_allclose(Ju, Ju_fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(Ju_fd).max()))
    # TwoLink and OneLink take the kernels too (their closed forms are the chain's
    # matrices); another subclass keeps its own methods
    for closed in (slmpc.robots.two_link(friction=0.2), slmpc.robots.one_link()):
        x, u = rng.standard_normal(2 * closed.n), rng.standard_normal(closed.n)
        f, Jx, Ju = closed.taylor_terms(x, u)
        np.testing.assert_allclose(f, closed.dynamics(x, u), rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(Jx, closed.jacobian(x, u)[0], rtol=1e-9, atol=1e-9)
        for got, want in zip(closed.factorized(x), RigidArm.factorized(closed, x)):
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))

    class Stiffer(PlanarChain):
        def mass_matrix(self, q):
            return 2.0 * super().mass_matrix(q)

    own = Stiffer(2)
    x, u = rng.standard_normal(4), rng.standard_normal(2)
    f, Jx, Ju = own.taylor_terms(x, u)
    np.testing.assert_array_equal(f, own.dynamics(x, u))
    np.testing.assert_array_equal(Jx, own.jacobian(x, u)[0])
    np.testing.assert_array_equal(own.factorized(x)[0], RigidArm.factorized(own, x)[0])
    clipped = slmpc.robots.inner_pd(slmpc.robots.planar_chain(n, tau_max=0.5), kp=20.0, kd=5.0)
    x = np.concatenate([np.full(n, 1.0), np.zeros(n)])
    f, Jx, Ju = clipped.taylor_terms(x, np.zeros(n))  # the PD asks for 20 N m: clipped
    np.testing.assert_array_equal(Jx, clipped.jacobian(x, np.zeros(n))[0])


def test_compiled_chain_factorization_equals_the_numpy_form():
    """PlanarChain.factorized (one compiled call) against RigidArm.factorized on the
    chain's own NumPy D, C and g, and against the dynamics it factorizes."""
    from slmpc.models.rigid import RigidArm

    rng = np.random.default_rng(21)
    for n in (1, 3, 7, 12):
        arm = slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 2.0, n), l=rng.uniform(0.2, 1.0, n), friction=0.2)
        for _ in range(3):
            x, u = rng.standard_normal(2 * n), rng.standard_normal(n)
            A, B, c = arm.factorized(x)
            A0, B0, c0 = RigidArm.factorized(arm, x)
            for got, want in ((A, A0), (B, B0), (c, c0)):
                np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(want).max()))
            np.testing.assert_allclose(A @ x + B @ u + c, arm.dynamics(x, u), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("compensation", ["own", "none", "other arm"])
def test_compiled_inner_pd_factorization_equals_the_composition(compensation):
    """InnerPD on a planar chain (one compiled call, PlanarChain.pd_factorized, its
    D^-1 by a Cholesky factorization) against the NumPy composition with the chain's
    factorization (LAPACK's inverse): the same to rounding (c exactly zero under the
    arm's own gravity)."""
    rng = np.random.default_rng(5)
    for n in (1, 3, 7):
        arm = slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 2.0, n), l=rng.uniform(0.2, 1.0, n), friction=0.2)
        other = slmpc.robots.planar_chain(n, m=1.5, l=0.4)
        gravity = {"own": True, "none": False, "other arm": other}[compensation]
        model = slmpc.robots.inner_pd(arm, kp=rng.uniform(1.0, 20.0, n), kd=rng.uniform(0.0, 5.0, n),
                                      gravity_compensation=gravity)
        assert model._compiled == (compensation != "other arm")
        for _ in range(3):
            x, u = rng.standard_normal(2 * n), rng.standard_normal(n)
            A, B, c = model.factorized(x)
            A0, B0, c0 = model.composed_factorization(x)
            for got, want in ((A, A0), (B, B0), (c, c0)):
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * max(1.0, np.abs(A0).max()))
            if compensation == "own":
                assert not c.any()
            np.testing.assert_allclose(A @ x + B @ u + c, model.dynamics(x, u), rtol=1e-9, atol=1e-9)


def test_inner_pd_on_a_chain_subclass_composes_its_factorization():
    """A user's subclass of the chain keeps its own matrices: the PD is composed with
    them. The two-link arm, whose closed form is the chain's, takes the compiled call,
    equal to the composition to rounding."""
    from slmpc.models.rigid import PlanarChain

    class Heavier(PlanarChain):
        def mass_matrix(self, q):
            return 1.5 * super().mass_matrix(q)

    x = np.array([0.3, -0.2, 0.1, 0.4])
    model = slmpc.robots.inner_pd(Heavier(2), kp=5.0, kd=1.0)
    assert model.arm.pd_factorized(x, model.kp, model.kd, True) is None
    for got, want in zip(model.factorized(x), model.composed_factorization(x)):
        np.testing.assert_array_equal(got, want)
    two = slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)
    assert two.arm.pd_factorized(x, two.kp, two.kd, True) is not None
    for got, want in zip(two.factorized(x), two.composed_factorization(x)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(want).max()))


def test_compiled_inner_pd_factorization_fails_as_the_composition_on_a_non_finite_state():
    """A NaN angle: the compiled factorization and the composition both hand back the
    NumPy form's matrices, NaN where the angle enters (not a LAPACK error from inside a
    kernel), and the step problem names the bad start with its typed error."""
    from slmpc.errors import ParameterError
    from slmpc.problem import OCP

    model = slmpc.robots.inner_pd(slmpc.robots.planar_chain(3), kp=5.0, kd=1.0)
    x = np.array([np.nan, 0.0, 0.0, 0.0, 0.0, 0.0])
    (A, B, c), (A0, B0, c0) = model.factorized(x), model.composed_factorization(x)
    for got, want in ((A, A0), (B, B0), (c, c0)):
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        assert np.isnan(got).any()
    ocp = OCP.create(model, linearization="fixed_state")
    with pytest.raises(ParameterError, match="x_start must be finite"):
        ocp.discrete_model(ocp.create_data(), x, np.zeros(3))
