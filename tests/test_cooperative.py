"""Iterated Coupled Torque: the cooperative iterations never raise the coupled cost and
approach the centralized optimum; the frozen coupling (k = 0) stays exactly the thesis's."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.errors import ParameterError
from slmpc.linearization.blocks import partition_blocks
from slmpc.models.base import JointBlock
from slmpc.solvers import QPSolver
from slmpc.solvers.cooperative import block_variables, cooperate, full_plan
from slmpc.solvers.qp import box_qp


def _random_coupled(rng, joints=4, per_joint=2, segments=3):
    """A random convex coupled QP with box bounds and a joint partition of its inputs."""
    nu = joints
    n = segments * nu
    M = rng.standard_normal((n, n))
    P = M @ M.T + 0.3 * np.eye(n)  # strongly coupled: dense off-diagonal blocks
    q = 3.0 * rng.standard_normal(n)
    lo, hi = np.full(n, -1.0), np.full(n, 1.0)
    index = partition_blocks(tuple(JointBlock(f"j{j}", (j,), (j,)) for j in range(joints)))
    var, mask = block_variables(index, segments, nu)
    return P, q, lo, hi, var, mask


def _box(Pb, qb, lob, hib, zb):
    return box_qp(Pb, qb, lob, hib, np.clip(zb, lob, hib), 1e-12, 1e-13, 500)[0]


def _assert_falls_feasibly_to_the_optimum(run, P, q, lo, hi):
    """Every cost no higher than the last, the plan inside the bounds, and the last cost
    the centralized box QP's optimum."""
    costs = np.array(run.costs)
    assert np.all(np.diff(costs) <= 1e-12 * np.abs(costs[:-1]).max())
    assert np.all(run.z >= lo - 1e-12) and np.all(run.z <= hi + 1e-12)
    z_opt = box_qp(P[None], q[None], lo[None], hi[None], np.zeros((1, q.size)), 1e-13, 1e-14, 1000)[0][0]
    best = 0.5 * z_opt @ P @ z_opt + q @ z_opt
    assert costs[-1] - best <= 1e-6 * max(1.0, abs(best))


@pytest.mark.parametrize("seed", range(6))
def test_cost_never_increases_and_approaches_the_centralized_optimum(seed):
    rng = np.random.default_rng(seed)
    P, q, lo, hi, var, mask = _random_coupled(rng)
    z0 = rng.uniform(-1, 1, q.size)
    run = cooperate(P, q, 0.0, lo, hi, z0, var, mask, 200, _box)
    _assert_falls_feasibly_to_the_optimum(run, P, q, lo, hi)
    # and each step is at least Stewart et al.'s equal-weights convex combination
    assert all(alpha >= 0 for alpha in run.steps)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_iterations_equal_the_numpy_iterations(seed):
    """The compiled loop (the solver's) against :func:`cooperate` with the same batched
    box QP: the same plans, costs and steps, iteration by iteration; padded joints too."""
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.cooperative import _STALL

    rng = np.random.default_rng(10 + seed)
    P, q, lo, hi, var, mask = _random_coupled(rng, joints=3 + seed % 2, segments=2 + seed)
    if seed == 3:  # a padded layout: one joint owns two inputs, the others one
        index = partition_blocks((JointBlock("a", (0,), (0, 1)), JointBlock("b", (1,), (2,)),
                                  JointBlock("c", (2,), (3,))))
        var, mask = block_variables(index, 5, 4)
    z0 = rng.uniform(-1, 1, q.size)
    eps = (1e-12, 1e-13, 500)

    def box(Pb, qb, lob, hib, zb):
        return kernels.box_qp_blocks(Pb, qb, lob, hib, np.clip(zb, lob, hib), *eps)[0]

    for iterations in (1, 3, 40):
        ref = cooperate(P, q, 0.5, lo, hi, z0, var, mask, iterations, box)
        z, costs, steps, done, status = kernels.cooperate_blocks(P, q, 0.5, lo, hi, z0, np.zeros((0, 0, 0)), var,
                                                                 mask, iterations, _STALL, *eps)
        assert done == ref.iterations and status == 0
        np.testing.assert_allclose(z, ref.z, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(costs[: done + 1], ref.costs, rtol=1e-11)
        np.testing.assert_allclose(steps[:done], ref.steps, rtol=1e-9, atol=1e-12)


def _random_model(rng, dense_q: bool, moving: bool, joints=3, ns=6, horizon=12, segments=4):
    """A random stable one-block model, its cost, its condensed QP (``condense_blocks``:
    the backward recursion, an implementation independent of the adjoint passes) and
    a joint partition of its inputs."""
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.qp import segment_layout

    nu = joints
    A = rng.standard_normal((ns, ns))
    A *= 0.97 / max(abs(np.linalg.eigvals(A)))
    B, c, x0 = rng.standard_normal((ns, nu)), 0.2 * rng.standard_normal(ns), rng.standard_normal(ns)
    M = rng.standard_normal((ns, ns))
    Q = M @ M.T / ns + 0.2 * np.eye(ns) if dense_q else np.diag(rng.uniform(0.5, 2.0, ns))
    R = np.diag(rng.uniform(0.05, 0.5, nu))
    Q_f = 3.0 * (M.T @ M) / ns + np.eye(ns)
    x_ref = rng.standard_normal((horizon + 1 if moving else 1, ns))
    u_ref = rng.standard_normal((horizon if moving else 1, nu))
    seg = segment_layout(horizon, segments)[0]
    model = (A, B, c, x0, x_ref, u_ref, Q, R, Q_f)
    P, q, const = kernels.condense_blocks(*(np.ascontiguousarray(a)[None] for a in model), seg, segments)
    index = partition_blocks(tuple(JointBlock(f"j{j}", (j,), (j,)) for j in range(joints)))
    var, mask = block_variables(index, segments, nu)
    lo, hi = np.full(segments * nu, -1.5), np.full(segments * nu, 1.5)
    return model, seg, P[0], q[0], float(const[0]), lo, hi, var, mask


def _own_blocks(rng, var):
    """Positive definite joint Hessians other than the coupled Hessian's own blocks
    (as Coupled Torque's frozen blocks are)."""
    J, m = var.shape
    W = rng.standard_normal((J, m, m))
    return np.einsum("jab,jcb->jac", W, W) + m * np.eye(m)[None]


@pytest.mark.parametrize("dense_q, moving", [(False, False), (True, False), (False, True)])
def test_iterations_on_the_model_equal_the_iterations_on_its_condensed_hessian(dense_q, moving):
    """``cooperate_model`` (adjoint passes, no Hessian) against :func:`cooperate` on the
    condensed QP with the same joint Hessians: the same plans, costs and steps, and its
    states and cost are the final plan's rollout."""
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.cooperative import _STALL

    rng = np.random.default_rng(7 + 3 * dense_q + moving)
    model, seg, P, q, const, lo, hi, var, mask = _random_model(rng, dense_q, moving)
    blocks = _own_blocks(rng, var)
    z0 = rng.uniform(-1, 1, q.size)
    eps = (1e-12, 1e-13, 500)

    def box(Pb, qb, lob, hib, zb):
        return kernels.box_qp_blocks(Pb, qb, lob, hib, np.clip(zb, lob, hib), *eps)[0]

    for iterations in (1, 4, 30):
        ref = cooperate(P, q, const, lo, hi, z0, var, mask, iterations, box, blocks)
        z, costs, steps, done, status, started, cost, X = kernels.cooperate_model(
            *model, seg, lo, hi, z0, np.zeros(0), blocks, var, mask, iterations, _STALL, *eps)
        assert done == ref.iterations and status == 0 and started == 0
        np.testing.assert_allclose(z, ref.z, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(costs[: done + 1], ref.costs, rtol=1e-10)
        np.testing.assert_allclose(steps[:done], ref.steps, rtol=1e-8, atol=1e-11)
        rolled, X_ref = kernels.rollout_blocks(*(np.ascontiguousarray(a)[None] for a in model), seg,
                                               z.reshape(1, seg.max() + 1, -1))
        assert cost == pytest.approx(float(rolled[0]), rel=1e-10)
        np.testing.assert_allclose(X, X_ref[:, 0, :], rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_other_joint_hessians_keep_the_cost_falling_to_the_centralized_optimum(seed):
    """Joint Hessians other than the coupled ones (Coupled Torque's own, in the solver)
    still give a descent step each iteration: the cost never increases, and the one
    fixed point is the centralized box QP's optimum."""
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.cooperative import _STALL

    rng = np.random.default_rng(40 + seed)
    model, seg, P, q, const, lo, hi, var, mask = _random_model(rng, seed == 1, seed == 2)
    z, costs, steps, done, status, _, cost, _ = kernels.cooperate_model(
        *model, seg, lo, hi, rng.uniform(-1, 1, q.size), np.zeros(0), _own_blocks(rng, var), var, mask, 20000,
        0.0, 1e-12, 1e-13, 500)
    trace = costs[: done + 1]
    assert done > 10 and np.all(np.diff(trace) <= 1e-10 * abs(trace[0]))
    optimum = box_qp(P[None], q[None], lo[None], hi[None], np.zeros((1, q.size)), 1e-13, 1e-14, 500)[0][0]
    best = 0.5 * optimum @ P @ optimum + q @ optimum + const
    assert cost == pytest.approx(best, rel=1e-7, abs=1e-9)
    np.testing.assert_allclose(z, optimum, atol=1e-5)


def test_the_model_iterations_start_from_the_warm_plan_only_where_it_is_lower_and_finite():
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.cooperative import _STALL

    rng = np.random.default_rng(3)
    model, seg, P, q, const, lo, hi, var, mask = _random_model(rng, False, False)
    blocks = _own_blocks(rng, var)
    optimum = box_qp(P[None], q[None], lo[None], hi[None], np.zeros((1, q.size)), 1e-13, 1e-14, 500)[0][0]
    far = np.clip(optimum + 1.0, lo, hi)

    def started(z0, warm):
        return kernels.cooperate_model(*model, seg, lo, hi, z0, warm, blocks, var, mask, 1, _STALL, 1e-12, 1e-13,
                                       500)[5]

    assert started(far, optimum) == 1
    assert started(optimum, far) == 0
    bad = optimum.copy()
    bad[2] = np.nan
    assert started(far, bad) == 0


def _chain_problem(iterations):
    n = 5
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=30, segments=6,
                     Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=iterations)
    x = np.concatenate([np.full(n, -0.3), 0.5 * np.ones(n)])
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    return ctrl, ctrl.build_problem(x, goal, ctrl.goal_input(goal))


def test_iterations_lower_the_coupled_cost_towards_fixed_state_qp():
    costs = []
    for k in (0, 1, 3, 300):  # block Jacobi steps: slow from a cold start; in closed loop warm starts carry it
        ctrl, problem = _chain_problem(k)
        result = QPSolver().solve(problem)
        coupled = problem.coupled if problem.coupled is not None else _chain_problem(1)[1].coupled
        costs.append(coupled.predict(coupled.to_blocks(result.u))[0])
        if k:
            trace = result.info["coupling"]["costs"]
            assert np.all(np.diff(trace) <= 1e-9 * abs(trace[0]))
            assert trace[-1] == pytest.approx(costs[-1], rel=1e-9)
    assert costs[0] > costs[1] > costs[2] >= costs[3]
    ctrl, problem = _chain_problem(1)
    fs = slmpc.MPC(ctrl.model, linearization="fixed_state", solver="qp", dt=0.01, horizon=30, segments=6,
                   Q=ctrl.Q, R=ctrl.R).build_problem(problem.coupled.x0[0], problem.coupled.x_ref[0],
                                                      ctrl.goal_input(problem.coupled.x_ref[0]))
    optimum = QPSolver().solve(fs).cost
    assert costs[3] == pytest.approx(optimum, rel=1e-3)


def test_zero_iterations_is_the_frozen_coupling_exactly():
    ctrl0, p0 = _chain_problem(0)
    assert p0.coupled is None and p0.iterations == 0
    plain = slmpc.MPC(ctrl0.model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=30, segments=6,
                      Q=ctrl0.Q, R=ctrl0.R)
    x = p0.x0
    a, b = QPSolver().solve(p0), QPSolver().solve(plain.build_problem(
        np.concatenate([np.full(5, -0.3), 0.5 * np.ones(5)]), np.concatenate([np.full(5, 0.2), np.zeros(5)]),
        plain.goal_input(np.concatenate([np.full(5, 0.2), np.zeros(5)]))))
    np.testing.assert_array_equal(a.u, b.u)
    assert x.shape == (5, 2)


def test_iterated_coupled_torque_reaches_where_frozen_fails():
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    x0 = np.concatenate([np.full(n, -0.3), np.zeros(n)])
    goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
    errors = {}
    for k in (0, 3):
        ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=50, segments=10,
                         Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=k)
        errors[k] = slmpc.simulate(model, ctrl, x0, goal, 3.0).final_position_error
    assert errors[0] > 0.3 and errors[3] < 0.05


def test_coupling_iterations_are_checked():
    model = slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)
    with pytest.raises(ParameterError, match=r"coupling_iterations iterates Coupled Torque's coupling; "
                                             r"linearization is 'fixed_state'"):
        slmpc.MPC(model, linearization="fixed_state", solver="qp", coupling_iterations=2)
    slmpc.MPC(model, solver="ga", coupling_iterations=2)  # every registered solver iterates the coupling
    with pytest.raises(ParameterError, match=r"coupling_iterations must be >= 0"):
        slmpc.MPC(model, solver="qp", coupling_iterations=-1)


@pytest.mark.parametrize("solver", ["ga", "ga_numba"])
def test_ga_iterations_never_raise_the_coupled_cost(solver):
    from slmpc.solvers import SOLVERS

    ctrl, problem = _chain_problem(4)
    result = SOLVERS[solver](population=32, generations=10, seed=3).solve(problem)
    trace = np.array(result.info["coupling"]["costs"])
    assert np.all(np.diff(trace) <= 1e-9 * abs(trace[0]))
    assert trace[-1] < trace[0]  # the frozen plan is improved on the coupled model
    coupled = problem.coupled
    assert result.cost == pytest.approx(coupled.predict(coupled.to_blocks(result.u))[0], rel=1e-9)
    assert np.all(result.u >= ctrl.u_min - 1e-12) and np.all(result.u <= ctrl.u_max + 1e-12)


@pytest.mark.parametrize("padded", [False, True])
def test_full_plan_scatters_the_blocks_as_the_layout_says(padded, rng):
    """The iterated step's warm start: a block plan made full by the joints' variable map,
    against the layout's definition walked entry by entry (padding dropped)."""
    joints = (JointBlock("a", (0, 2), (0, 2)), JointBlock("b", (1, 3), (1,))) if padded else \
        tuple(JointBlock(f"j{j}", (j,), (j,)) for j in range(3))
    index = partition_blocks(joints)
    nu = sum(len(j.inputs) for j in joints)
    segments = 4
    J, nb = index.inputs.shape
    var, mask = block_variables(index, segments, nu)
    blocks = rng.standard_normal((J, segments, nb))
    want = np.zeros(segments * nu)
    for j in range(J):
        for s in range(segments):
            for b in range(nb):
                if index.inputs[j, b] >= 0:
                    want[s * nu + index.inputs[j, b]] = blocks[j, s, b]
    got = full_plan(blocks, segments * nu, var[mask], mask.ravel())
    np.testing.assert_array_equal(got, want)
    assert (index.inputs < 0).any() == padded


def test_compiled_quadratic_is_the_quadratic_form(rng):
    from slmpc.solvers import _qp_kernels as kernels

    for n in (1, 7, 70):
        M = rng.standard_normal((n, n))
        P, q, z = M @ M.T, rng.standard_normal(n), rng.standard_normal(n)
        want = 0.5 * z @ P @ z + q @ z
        assert kernels.quadratic(P, q, z) == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert np.isnan(kernels.quadratic(P, q, np.full(n, np.nan)))


# -- the mass coordinates (coupling_coordinates="mass") -----------------------------------------
def _coordinates(rng, nu):
    """A random lower-triangular change of input variables (as a mass matrix's Cholesky factor)."""
    T0 = np.tril(0.4 * rng.standard_normal((nu, nu)))
    T0[np.arange(nu), np.arange(nu)] = rng.uniform(0.5, 1.5, nu)
    return T0


@pytest.mark.parametrize("dense_q, moving, horizon", [(False, False, 12), (True, False, 12), (False, True, 13)])
def test_mass_blocks_are_the_coupled_hessians_blocks_in_those_coordinates(dense_q, moving, horizon):
    """``mass_blocks`` (step responses of the model, never the condensed Hessian) against
    the blocks of ``T' P T`` with ``P`` from the condensing: equal segments (the
    prefix-sum form) and uneven ones (13 steps on 4 segments: the general form)."""
    from slmpc.solvers import _qp_kernels as kernels

    rng = np.random.default_rng(21 + dense_q + 2 * moving)
    model, seg, P, q, const, lo, hi, var, mask = _random_model(rng, dense_q, moving, horizon=horizon)
    A, B, c, x0, x_ref, u_ref, Q, R, Q_f = model
    S, nu = seg.max() + 1, B.shape[1]
    T0 = _coordinates(rng, nu)
    M, L, ok = kernels.mass_blocks(A, B, Q, R, Q_f, seg, T0, S)
    T = np.kron(np.eye(S), T0)
    Pv = T.T @ P @ T
    assert ok
    for j in range(nu):
        np.testing.assert_allclose(M[j], Pv[np.ix_(var[j], var[j])], rtol=1e-10, atol=1e-10 * np.abs(Pv).max())
        np.testing.assert_allclose(np.tril(L[j]) @ np.tril(L[j]).T, M[j], rtol=1e-10, atol=1e-12 * np.abs(M[j]).max())


@pytest.mark.parametrize("with_blocks", [True, False])
def test_mass_coordinate_iterations_on_the_model_equal_the_numpy_iterations(with_blocks):
    """``cooperate_model`` with ``T0`` against :func:`cooperate` with ``coordinates``: the
    same plans, costs and steps; bounds tight enough that the mass step is cut, so that
    both candidates are taken in turn (with the box best responses given)."""
    from slmpc.solvers import _qp_kernels as kernels
    from slmpc.solvers.cooperative import _STALL

    rng = np.random.default_rng(31 + with_blocks)
    model, seg, P, q, const, lo, hi, var, mask = _random_model(rng, False, False)
    lo, hi = 0.4 * lo, 0.4 * hi
    T0 = _coordinates(rng, model[1].shape[1])
    blocks = _own_blocks(rng, var) if with_blocks else None
    z0 = rng.uniform(-0.5, 0.5, q.size)
    eps = (1e-12, 1e-13, 500)

    def box(Pb, qb, lob, hib, zb):
        return kernels.box_qp_blocks(Pb, qb, lob, hib, np.clip(zb, lob, hib), *eps)[0]

    for iterations in (1, 4, 25):
        ref = cooperate(P, q, const, lo, hi, z0, var, mask, iterations, box, blocks, coordinates=T0)
        z, costs, steps, done, status, started, cost, X = kernels.cooperate_model(
            *model, seg, lo, hi, z0, np.zeros(0), np.zeros((0, 0, 0)) if blocks is None else blocks, var, mask,
            iterations, _STALL, *eps, T0)
        assert done == ref.iterations and status == 0
        np.testing.assert_allclose(z, ref.z, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(costs[: done + 1], ref.costs, rtol=1e-10)
        np.testing.assert_allclose(steps[:done], ref.steps, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("seed", range(4))
def test_mass_coordinate_iterations_never_raise_the_cost_and_reach_the_optimum(seed):
    """On random strongly coupled box QPs and random coordinates: every iterate feasible,
    the cost never up, and the limit the centralized box QP's optimum (the box best
    responses take over where the mass step is cut at a bound)."""
    rng = np.random.default_rng(40 + seed)
    P, q, lo, hi, var, mask = _random_coupled(rng)
    T0 = _coordinates(rng, var.shape[0])
    own = P[var[:, :, None], var[:, None, :]]
    run = cooperate(P, q, 0.0, lo, hi, rng.uniform(-1, 1, q.size), var, mask, 400, _box, own, coordinates=T0)
    _assert_falls_feasibly_to_the_optimum(run, P, q, lo, hi)


def test_mass_coordinates_reach_the_torque_driven_chain_where_input_coordinates_do_not():
    """The 7-joint chain at torque level (bounds +-150 N m, LQR terminal weight): one
    cooperative iteration a step in the mass coordinates reaches the goal at about
    Taylor-QP's closed-loop cost; in the model's own inputs it does not (the coupled
    Hessian's condition number in the joints' metric is 1e6 there)."""
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    options = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01, u_min=-150.0, u_max=150.0,
                   terminal="lqr")
    x0, goal = arm.goal_state(np.full(n, -0.3)), arm.goal_state(np.full(n, 0.2))
    runs = {}
    for name, opts in {"taylor": dict(linearization="taylor"),
                       "input": dict(coupling_iterations=1),
                       "mass": dict(coupling_iterations=1, coupling_coordinates="mass")}.items():
        ctrl = slmpc.MPC(arm, solver="qp", **{"linearization": "coupled_torque", **opts}, **options)
        runs[name] = slmpc.simulate(arm, ctrl, x0, goal, 3.0)
    assert runs["input"].final_position_error > 0.1
    assert runs["mass"].final_position_error < 0.02
    assert runs["mass"].cost <= 1.10 * runs["taylor"].cost
    assert runs["mass"].summary()["fallback_steps"] == 0


def test_coupling_coordinates_are_checked():
    from slmpc.errors import ArgumentTypeError, UnknownOptionError

    model = slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)
    with pytest.raises(UnknownOptionError, match=r"coupling_coordinates"):
        slmpc.MPC(model, solver="qp", coupling_iterations=1, coupling_coordinates="massive")
    with pytest.raises(ParameterError, match=r"with coupling_iterations=0 there are none"):
        slmpc.MPC(model, solver="qp", coupling_coordinates="mass")
    with pytest.raises(ArgumentTypeError, match=r"needs solver='qp', got 'ga'"):
        slmpc.MPC(model, solver="ga", coupling_iterations=1, coupling_coordinates="mass")
    soft = slmpc.robots.load("king_louie_arm", joints=2)
    with pytest.raises(ParameterError, match=r"one input per joint"):
        slmpc.MPC(soft, solver="qp", coupling_iterations=1, coupling_coordinates="mass")
    ctrl = slmpc.MPC(model, solver="qp", coupling_iterations=1, coupling_coordinates="mass")
    x = np.array([0.3, -0.2, 0.1, 0.0])
    T = ctrl.ocp.coordinates(x)  # the arm's mass matrix factor over the PD gains
    D = slmpc.robots.two_link().mass_matrix(x[:2])
    np.testing.assert_allclose((5.0 * T) @ (5.0 * T).T, D, rtol=1e-12)
    assert np.allclose(T, np.tril(T))
    # the chains' compiled factor against NumPy's Cholesky of the NumPy mass matrix
    chain = slmpc.robots.planar_chain(5, m=[1.0, 0.8, 0.6, 0.5, 0.3], l=0.3, lc=0.15, inertia=0.01)
    rng = np.random.default_rng(2)
    for _ in range(4):
        q = rng.uniform(-2.0, 2.0, 5)
        L = chain.input_coordinates(np.r_[q, np.zeros(5)])
        np.testing.assert_allclose(L, np.linalg.cholesky(chain.mass_matrix(q)), rtol=1e-12, atol=1e-14)


def test_mass_coordinates_that_fail_at_a_state_leave_that_step_in_the_models_inputs():
    """Where the model's coordinates cannot be made (a mass matrix not positive definite
    there, here forced), the step iterates in the model's own inputs: solved, finite,
    and recorded as such."""
    n = 3
    arm = slmpc.robots.planar_chain(n)
    ctrl = slmpc.MPC(arm, linearization="coupled_torque", solver="qp", dt=0.01, horizon=20, segments=4,
                     coupling_iterations=1, coupling_coordinates="mass", u_min=-50.0, u_max=50.0)
    x0, goal = arm.goal_state(np.full(n, -0.2)), arm.goal_state(np.full(n, 0.2))
    ctrl.step(x0, goal)
    assert ctrl.last_result.info["coupling"]["coordinates"] == "mass"

    def broken(x):
        raise np.linalg.LinAlgError("Matrix is not positive definite")

    arm.input_coordinates = broken
    assert ctrl.ocp.coordinates(x0) is None
    u = ctrl.step(x0, goal)
    assert ctrl.records[-1].status == "solved" and np.all(np.isfinite(u))
    assert ctrl.last_result.info["coupling"]["coordinates"] == "input"
