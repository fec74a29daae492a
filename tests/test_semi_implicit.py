"""``coupling_model="semi_implicit"``: the planar chain's coupled Fixed-State model stepped
semi-implicitly and applied in O(N) a step (``slmpc.models._chain_pass``), against the
same step formed densely (NumPy), the model's own factorization, the formed model's
compiled pass, and the centralized QP's optimum."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.errors import ParameterError, UnknownOptionError
from slmpc.models import _chain_pass as cp
from slmpc.models._chain_recursions import chain_generators
from slmpc.problem.chain_coupling import ChainCoupling
from slmpc.solvers import _qp_kernels as qk
from slmpc.solvers.cooperative import _STALL, block_variables, cooperate, double_integrator_blocks
from slmpc.solvers.qp import box_qp, condense

from .test_qp import _assert_numpy_path_agrees, _assert_same_steps, _closed_loop_states, _direct_and_transcribed


def _chain(rng, n):
    """A chain with uneven links, so that every generator matters."""
    return slmpc.robots.planar_chain(n, m=rng.uniform(0.5, 1.5, n), l=rng.uniform(0.2, 0.4, n),
                                     lc=rng.uniform(0.05, 0.15, n), inertia=rng.uniform(0.005, 0.02, n),
                                     friction=rng.uniform(0.05, 0.2, n))


def _operator(arm, x, kp, kd, gain, tau, r_diag, dt):
    n = arm.n
    chain, ok = cp.chain_operator(*chain_generators(arm.m, arm.l, arm.lc, arm.inertia), arm.friction, kp, kd, gain,
                                  tau, r_diag, np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:]), dt)
    assert ok
    return chain


@pytest.mark.parametrize("n", [1, 2, 5, 20])
def test_joint_generators_and_factor_are_the_mass_matrix(n):
    rng = np.random.default_rng(n)
    arm = _chain(rng, n)
    q = rng.uniform(-2.0, 2.0, n)
    D = arm.mass_matrix(q)
    l, f, kappa = chain_generators(arm.m, arm.l, arm.lc, arm.inertia)
    th = np.cumsum(q)
    d, u, w = np.empty(n), np.empty((n, 3)), np.empty((n, 3))
    cp.joint_generators(l, f, kappa, np.cos(th), np.sin(th), d, u, w)
    lower = np.tril(u @ w.T, -1)
    np.testing.assert_allclose(np.diag(d) + lower + lower.T, D, rtol=1e-12, atol=1e-12)
    delta = rng.uniform(0.0, 0.5, n)
    h, lam = np.empty((n, 3)), np.empty(n)
    assert cp.step_factor(d, delta, u, w, h, lam)
    Lc = np.diag(lam) + np.tril(u @ h.T, -1)
    np.testing.assert_allclose(Lc @ Lc.T, D + np.diag(delta), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Lc, np.linalg.cholesky(D + np.diag(delta)), rtol=1e-9, atol=1e-12)
    # not positive definite: said, not a NaN factor
    assert not cp.step_factor(d, -2.0 * d, u, w, h, lam)


@pytest.mark.parametrize("pd, dense_terminal, moving", [(False, False, False), (True, False, False),
                                                          (True, True, False), (False, True, True)])
def test_the_pass_is_the_formed_models_pass(pd, dense_terminal, moving):
    """The cost, states and gradient of ``chain_adjoint_pass`` against the formed model's
    ``_adjoint_pass`` on :func:`semi_implicit_matrices` (the whole model and its
    homogeneous part)."""
    rng = np.random.default_rng(3)
    n, H, S, dt = 9, 20, 4, 0.01
    arm = _chain(rng, n)
    x0 = np.r_[rng.uniform(-1, 1, n), rng.normal(size=n)]
    kp = rng.uniform(10, 30, n) if pd else np.zeros(n)
    kd = rng.uniform(1, 5, n) if pd else np.zeros(n)
    gain = kp.copy() if pd else np.ones(n)
    tau, r_diag = rng.normal(size=n), rng.uniform(0.01, 0.1, n)
    chain = _operator(arm, x0, kp, kd, gain, tau, r_diag, dt)
    q0, qd0 = x0[:n], x0[n:]
    Ad, Bd, cd = cp.semi_implicit_matrices(arm.mass_matrix(q0), arm.coriolis_matrix(q0, qd0), arm.friction, kp, kd,
                                           gain, tau, dt)
    seg = np.repeat(np.arange(S), H // S)
    U = rng.normal(size=(S, n))
    x_ref = rng.normal(size=(H + 1 if moving else 1, 2 * n))
    u_ref = rng.normal(size=(H if moving else 1, n))
    q_diag = rng.uniform(0.5, 2.0, 2 * n)
    M = rng.normal(size=(2 * n, 2 * n))
    Q_f = M @ M.T if dense_terminal else np.diag(rng.uniform(1, 5, 2 * n))
    work = tuple(np.empty(2 * n) for _ in range(6))
    for hom in (1.0, 0.0):
        X1, g1 = np.empty((H + 1, 2 * n)), np.empty((S, n))
        X2, g2 = np.empty((H + 1, 2 * n)), np.empty((S, n))
        c1 = cp.chain_adjoint_pass(chain, x0, x_ref, u_ref, q_diag, Q_f, seg, U, X1, g1, hom)
        c2 = qk._adjoint_pass(Ad, np.ascontiguousarray(Ad.T), Bd, cd, x0, x_ref, u_ref, np.diag(q_diag), q_diag,
                              np.diag(r_diag), Q_f, seg, U, X2, g2, work, hom)
        np.testing.assert_allclose(c1, c2, rtol=1e-12)
        np.testing.assert_allclose(X1, X2, rtol=0, atol=1e-12 * np.abs(X2).max())
        np.testing.assert_allclose(g1, g2, rtol=0, atol=1e-11 * np.abs(g2).max())


@pytest.mark.parametrize("case", ["torque", "inner PD", "inner PD, no compensation"])
def test_the_semi_implicit_step_is_the_fixed_state_model_to_first_order(case):
    """``(Ad - I) / dt``, ``Bd / dt`` and ``cd / dt`` approach the model's own Fixed-State
    factorization ``(A, B, c)`` (with a joint disturbance) at first order in ``dt``: the
    same frozen model, whatever the wrapping (gains, compensation, force)."""
    rng = np.random.default_rng(5)
    arm = _chain(rng, 5)
    model = {"torque": arm, "inner PD": slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0),
             "inner PD, no compensation": slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0,
                                                                gravity_compensation=False)}[case]
    x, d = rng.normal(size=10), rng.normal(size=5)
    A, B, c = model.factorized(x)
    c = c + model.joint_force_input(x) @ d
    parts = ChainCoupling.of(model)
    errors = []
    for dt in (1e-5, 1e-6):  # past the stiff modes' |lambda| dt
        Ad, Bd, cd = parts.matrices(x, d, dt)
        errors.append(max(np.abs((Ad - np.eye(10)) / dt - A).max(), np.abs(Bd / dt - B).max(),
                          np.abs(cd / dt - c).max()))
    assert 8.0 < errors[0] / errors[1] < 12.0  # first order: ten times smaller for a tenth of dt


def test_which_models_take_the_semi_implicit_model():
    arm = slmpc.robots.planar_chain(3)
    other = slmpc.robots.planar_chain(3, m=2.0)
    assert ChainCoupling.of(arm) is not None and ChainCoupling.of(slmpc.robots.two_link()) is not None
    assert ChainCoupling.of(slmpc.robots.inner_pd(arm, kp=5.0, kd=1.0, gravity_compensation=False)) is not None
    assert ChainCoupling.of(slmpc.robots.inner_pd(arm, kp=5.0, kd=1.0, gravity_compensation=other)) is None
    assert ChainCoupling.of(slmpc.robots.load("king_louie_arm", joints=2)) is None


def test_coupling_model_is_checked():
    arm = slmpc.robots.planar_chain(3)
    pd = slmpc.robots.inner_pd(arm, kp=5.0, kd=1.0)
    with pytest.raises(UnknownOptionError, match=r"coupling_model"):
        slmpc.MPC(arm, solver="qp", coupling_iterations=1, coupling_model="implicit")
    with pytest.raises(ParameterError, match=r"with coupling_iterations=0 there are none"):
        slmpc.MPC(arm, solver="qp", coupling_model="semi_implicit")
    with pytest.raises(ParameterError, match=r"planar chain"):
        slmpc.MPC(slmpc.robots.load("king_louie_arm", joints=2), solver="qp", coupling_iterations=1,
                  coupling_model="semi_implicit")
    with pytest.raises(ParameterError, match=r"under an inner PD"):
        slmpc.MPC(pd, solver="qp", coupling_iterations=1, coupling_model="semi_implicit",
                  coupling_coordinates="mass")
    Q = np.eye(6)
    Q[0, 1] = Q[1, 0] = 0.1
    with pytest.raises(ParameterError, match=r"diagonal Q"):
        slmpc.MPC(arm, solver="qp", coupling_iterations=1, coupling_model="semi_implicit", Q=Q)
    assert slmpc.MPC(arm, solver="qp").ocp.coupling_model == "fixed_state"


def test_mass_weights_and_blocks_are_their_dense_forms():
    """``_inverse_weights``, ``_factor_weights``, ``_terminal_weights`` and
    ``chain_mass_blocks`` (O(N)) against :func:`double_integrator_blocks` and the dense
    products with ``T0 = chol(D0)``."""
    rng = np.random.default_rng(7)
    n, H, S, dt = 12, 20, 4, 0.01
    arm = _chain(rng, n)
    x = np.r_[rng.uniform(-1, 1, n), rng.normal(size=n)]
    r_diag = rng.uniform(0.01, 0.1, n)
    chain = _operator(arm, x, np.zeros(n), np.zeros(n), np.ones(n), np.zeros(n), r_diag, dt)
    u, h0, lam0 = chain[6], chain[15], chain[16]
    T0 = np.linalg.cholesky(arm.mass_matrix(x[:n]))
    np.testing.assert_allclose(np.diag(lam0) + np.tril(u @ h0.T, -1), T0, rtol=1e-10, atol=1e-12)
    Ti = np.linalg.inv(T0)
    w = rng.uniform(0.5, 2.0, n)
    np.testing.assert_allclose(cp._inverse_weights(u, h0, lam0, w), np.diag(Ti @ np.diag(w) @ Ti.T), rtol=1e-9)
    np.testing.assert_allclose(cp._factor_weights(u, h0, lam0, w), np.diag(T0.T @ np.diag(w) @ T0), rtol=1e-10)
    np.testing.assert_allclose(chain[17], np.diag(Ti @ np.diag(arm.friction) @ Ti.T), rtol=1e-9)
    seg = np.repeat(np.arange(S), H // S)
    q_diag = rng.uniform(0.5, 2.0, 2 * n)
    M = rng.normal(size=(2 * n, 2 * n))
    for Q_f in (np.diag(rng.uniform(1, 5, 2 * n)), M @ M.T):
        blocks, L, ok = cp.chain_mass_blocks(chain, q_diag, Q_f, seg, S)
        assert ok
        dense = double_integrator_blocks(T0, np.diag(q_diag), np.diag(r_diag), Q_f, seg, S, dt, arm.friction)
        np.testing.assert_allclose(blocks, dense, rtol=1e-9, atol=1e-9 * np.abs(dense).max())
        np.testing.assert_allclose(L @ L.transpose(0, 2, 1), blocks, rtol=1e-10, atol=1e-10 * np.abs(dense).max())


def _coupled_step(model, mass=False, seed=0, iterations=3, **options):
    """The coupled problem of one transcribed step of iterated Coupled Torque under
    ``coupling_model="semi_implicit"``, from a random state, and what the kernels take."""
    rng = np.random.default_rng(seed)
    n = model.n
    defaults = dict(dt=0.01, horizon=20, segments=4, Q=[100.0] * n + [1.0] * n, R=0.01)
    ocp = slmpc.problem.OCP.create(model, linearization="coupled_torque", coupling_iterations=iterations,
                                   coupling_model="semi_implicit", coupling_coordinates="mass" if mass else "input",
                                   **{**defaults, **options})
    data = ocp.create_data()
    x = np.r_[rng.uniform(-0.5, 0.5, n), rng.normal(size=n)]
    problem = ocp.transcribe(data, x, model.goal_state(np.full(n, 0.3)))
    return ocp, problem


@pytest.mark.parametrize("mass", [False, True])
def test_applied_iterations_equal_the_numpy_iterations_on_the_formed_model(mass):
    """``cooperate_chain`` (the model applied) against :func:`cooperate` on the formed
    model's condensed Hessian: the same iterates, the cost never rising, the bounds held;
    in the mass coordinates with the same double-integrator blocks."""
    n = 6
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = arm if mass else slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    bounds = {"u_min": -40.0, "u_max": 40.0} if mass else {"u_min": -0.6, "u_max": 0.6}
    ocp, problem = _coupled_step(model, mass, **bounds)
    full, step = problem.coupled, problem.coupled.model.applied
    S, H = problem.segments, full.horizon
    seg = np.repeat(np.arange(S), H // S)
    frozen = slmpc.solvers.QPSolver().solve(problem.__class__(**{**problem.__dict__, "coupled": None,
                                                                 "iterations": 0}))
    blocks = np.ascontiguousarray(frozen.info["block_hessians"])
    var, mask = block_variables(problem.index, S, n)
    lo, hi = np.tile(full.lo[0], S), np.tile(full.hi[0], S)
    z0 = np.clip(frozen.u.reshape(-1), lo, hi)
    cq = condense(full)
    P, q, const = cq.P[0], cq.q[0], float(cq.const[0])

    def box(Pb, qb, lob, hib, zb):
        return box_qp(Pb, qb, lob, hib, np.clip(zb, lob, hib), 1e-12, 1e-13, 500)[0]

    T0 = step.coordinates()
    mb = double_integrator_blocks(T0, full.Q[0], full.R[0], full.Q_f[0], seg, S, 0.01, arm.friction) if mass else None
    for its in (1, 4, 12):
        oracle = cooperate(P, q, const, lo, hi, z0, var, mask, its, box, blocks, T0, mb)
        z, costs, steps, done, status, _, cost, X = qk.cooperate_chain(
            step.chain, full.x0[0], full.x_refs[0], full.u_refs[0], full.Q[0], full.R[0], full.Q_f[0], seg, lo, hi,
            z0, np.zeros(0), blocks, var, mask, its, _STALL, 1e-12, 1e-13, 500, mass)
        scale = max(np.abs(oracle.z).max(), 1.0)
        np.testing.assert_allclose(z, oracle.z, rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(costs[: done + 1], oracle.costs, rtol=1e-9)
        assert np.all(np.diff(costs[: done + 1]) <= 1e-12 * abs(costs[0]))
        assert np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12)
        assert status == 0
        np.testing.assert_allclose(cost, 0.5 * z @ P @ z + q @ z + const, rtol=1e-9)
        np.testing.assert_allclose(X, full.predict(z.reshape(1, S, n))[1], rtol=0, atol=1e-9 * np.abs(X).max())


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("mass", [False, True])
def test_applied_iterations_fall_to_the_centralized_optimum(seed, mass):
    """On random chains and states the applied iterations never raise the coupled cost and
    reach the centralized box QP's optimum on the same model: under the inner PD in the
    model's inputs with bounds that bind; at torque level in the mass coordinates with
    bounds that do not (where they bind, a torque-driven chain's iterations move by the
    box best responses, slowly, with exact blocks alike: ``test_applied_iterations_equal_
    the_numpy_iterations_on_the_formed_model`` holds their monotonicity there)."""
    rng = np.random.default_rng(10 + seed)
    n = 5
    arm = _chain(rng, n)
    model = arm if mass else slmpc.robots.inner_pd(arm, kp=15.0, kd=3.0)
    bounds = {"u_min": -1e3, "u_max": 1e3} if mass else {"u_min": -0.4, "u_max": 0.4}
    ocp, problem = _coupled_step(model, mass, seed=seed, iterations=400, **bounds)
    full, step = problem.coupled, problem.coupled.model.applied
    S, H = problem.segments, full.horizon
    seg = np.repeat(np.arange(S), H // S)
    frozen = slmpc.solvers.QPSolver().solve(problem.__class__(**{**problem.__dict__, "coupled": None,
                                                                 "iterations": 0}))
    var, mask = block_variables(problem.index, S, n)
    lo, hi = np.tile(full.lo[0], S), np.tile(full.hi[0], S)
    z0 = np.clip(frozen.u.reshape(-1), lo, hi)
    z, costs, steps, done, status, _, cost, _ = qk.cooperate_chain(
        step.chain, full.x0[0], full.x_refs[0], full.u_refs[0], full.Q[0], full.R[0], full.Q_f[0], seg, lo, hi, z0,
        np.zeros(0), np.ascontiguousarray(frozen.info["block_hessians"]), var, mask, 400, 1e-15, 1e-12, 1e-13, 500,
        mass)
    costs = costs[: done + 1]
    assert np.all(np.diff(costs) <= 1e-12 * abs(costs[0]))
    cq = condense(full)
    P, q, const = cq.P[0], cq.q[0], float(cq.const[0])
    z_opt = box_qp(P[None], q[None], lo[None], hi[None], z0[None], 1e-13, 1e-14, 2000)[0][0]
    best = 0.5 * z_opt @ P @ z_opt + q @ z_opt + const
    assert mass or np.any(np.isclose(z_opt, lo) | np.isclose(z_opt, hi))  # the bounds bind at the optimum
    assert costs[0] - best > 1e-3 * abs(best)  # the frozen plan was not the optimum
    assert cost - best <= 1e-6 * (costs[0] - best)


def test_direct_step_equals_the_transcribed_step_and_the_numpy_path():
    """Under ``coupling_model="semi_implicit"``, both paths of the controller (direct and
    transcribed) give the same commands, plans, costs and iterations; the NumPy solver
    (``jit=False``, the formed model condensed) the same commands; in the model's inputs
    under the inner PD and in the mass coordinates at torque level, bounds met."""
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    base = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=2,
                coupling_model="semi_implicit")
    cases = [(slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0), {"u_min": -0.25, "u_max": 0.25}),
             (arm, {"u_min": -60.0, "u_max": 60.0, "terminal": "lqr", "coupling_coordinates": "mass"})]
    for model, extra in cases:
        options = {**base, **extra}
        direct, transcribed = _direct_and_transcribed(model, "coupled_torque", **options)
        x0, goal = model.goal_state(np.full(n, -0.3)), model.goal_state(np.full(n, 0.2))
        states = _closed_loop_states(model, transcribed, x0, goal, 20)
        info = transcribed.last_result.info["coupling"]
        assert info["model"] == "semi_implicit" and info["applied"]
        assert np.any(np.abs(np.array([r.u for r in transcribed.records])) >= extra["u_max"] - 1e-9)
        transcribed.reset()
        assert _assert_same_steps(direct, transcribed, states, goal) == len(states)
        numpy = _assert_numpy_path_agrees(model, direct, options, states[:6], goal)
        assert numpy.last_result.info["coupling"]["applied"] is False


def test_semi_implicit_iterations_reach_both_seven_joint_tasks():
    """The issue's two 7-joint tasks: under the inner PD (input coordinates, three
    iterations) and at torque level (+-150 N m, LQR terminal weight; mass coordinates,
    one iteration) the applied model reaches the goal at no more than 1.10 times
    Taylor-QP's closed-loop cost, where the frozen coupling fails."""
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    base = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01)
    cases = [(slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0), {}, dict(coupling_iterations=3)),
             (arm, {"u_min": -150.0, "u_max": 150.0, "terminal": "lqr"},
              dict(coupling_iterations=1, coupling_coordinates="mass"))]
    for model, extra, iterated in cases:
        x0, goal = model.goal_state(np.full(n, -0.3)), model.goal_state(np.full(n, 0.2))
        runs = {}
        for name, opts in {"taylor": dict(linearization="taylor"), "frozen": dict(linearization="coupled_torque"),
                           "semi": dict(linearization="coupled_torque", coupling_model="semi_implicit",
                                        **iterated)}.items():
            with np.errstate(all="ignore"):
                runs[name] = slmpc.simulate(model, slmpc.MPC(model, solver="qp", **opts, **base, **extra), x0, goal,
                                            3.0)
        assert runs["frozen"].final_position_error > 0.1
        assert runs["semi"].final_position_error < 0.05
        assert runs["semi"].cost <= 1.10 * runs["taylor"].cost
        assert runs["semi"].summary()["fallback_steps"] == 0
