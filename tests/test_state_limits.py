"""Joint position and velocity limits as (soft) state constraints (:mod:`slmpc.problem.limits`,
:mod:`slmpc.solvers.constrained`).

Oracles: scipy's SLSQP on the same QP, built independently (the objective from
:func:`~slmpc.solvers.qp.condense` of the problem without limits, the state rows from
rollouts of unit plans); the KKT conditions checked directly (feasibility, and
non-negative multipliers found by NNLS on the active rows); the exact-penalty theorem
(soft equals hard once ``rho`` exceeds the largest multiplier, and differs below it);
penalties recomputed by hand from rollouts; a closed loop under a disturbance that
pushes a joint into its limit.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import block_diag
from scipy.optimize import minimize, nnls

import slmpc
from slmpc import config
from slmpc.errors import ConfigError, ParameterError, ShapeError, UnknownOptionError
from slmpc.problem import OCP, LTVProblem
from slmpc.problem.limits import DEFAULT_LIMIT_WEIGHT, StateLimits, joint_limits, violation
from slmpc.simulation import disturbance_profile
from slmpc.solvers import CompiledGeneticSolver, GeneticSolver, QPSolver, Status
from slmpc.solvers.qp import condense

ARM = slmpc.robots.two_link(tau_max=30.0)
Q = [100.0, 100.0, 1.0, 1.0]
LIMITS = dict(q_min=[-0.6, -0.4], q_max=[0.55, 0.35], qd_max=[1.8, 1.8])
#: (start, goal): goals beyond the limits, starts moving towards them
CASES = [(np.array([0.4, 0.0, 1.5, 0.0]), ARM.goal_state([0.9, 0.5])),
         (np.array([0.3, 0.25, 0.5, 1.0]), ARM.goal_state([0.7, 0.8])),
         (np.array([0.5, -0.2, 0.0, 0.0]), ARM.goal_state([-0.5, 0.6]))]
STEP_MODELS = [("fixed_state", "start"), ("coupled_torque", "start"), ("taylor", "start"),
               ("fixed_state", "trajectory")]


def step_problem(linearization, along, x0, goal, limits="hard", arm=ARM, **kw):
    """``(ocp, problem)``: the step at ``x0``; along the trajectory, at the last plan's."""
    kw = {**dict(horizon=20, segments=4, Q=Q, R=1e-2, **LIMITS), **kw}
    ocp = OCP.create(arm, linearization=linearization, limits=limits, linearize_along=along, **kw)
    data = ocp.create_data()
    problem = ocp.transcribe(data, x0, goal)
    if along == "trajectory":
        first = QPSolver().solve(problem)
        problem = ocp.transcribe(data, x0, goal, guess=(first.x_pred, first.u))
        assert isinstance(problem, LTVProblem)
    return ocp, problem


def state_rows(problem, ocp):
    """``(A, lb, ub, P, q)`` of the QP in ``z = blocks.ravel()``, independently of the
    solver: the states from rollouts of unit plans, the cost from ``condense``."""
    free = dataclasses.replace(problem, state_limits=None)
    J, S, nb = problem.n_blocks, problem.segments, problem.block_inputs
    n = J * S * nb
    if isinstance(problem, LTVProblem):
        P, q, _ = free.condense()
    else:
        cq = condense(free)
        P, q = block_diag(*cq.P), cq.q.ravel()
    X0 = free.predict(np.zeros((J, S, nb)))[1]
    G = np.stack([free.predict(np.eye(n)[i].reshape(J, S, nb))[1] - X0 for i in range(n)], axis=-1)
    lo, hi = ocp.state_bounds()
    bounded = np.isfinite(lo) | np.isfinite(hi)
    A = G[1:, bounded].reshape(-1, n)
    lb = (lo[bounded] - X0[1:, bounded]).ravel()
    ub = (hi[bounded] - X0[1:, bounded]).ravel()
    return A, lb, ub, P, q


def scipy_solution(problem, ocp, rho=None):
    """scipy's SLSQP on the QP with hard state rows, or (``rho``) with slacks ``s >= 0``
    on every row and ``rho * sum(s)`` in the cost; the plan ``z``."""
    A, lb, ub, P, q = state_rows(problem, ocp)
    S, n, m = problem.segments, q.size, lb.size
    blo, bhi = np.tile(problem.lo, (1, S)).ravel(), np.tile(problem.hi, (1, S)).ravel()
    scale = 1.0 / np.abs(P).max()
    fl, fu = np.isfinite(lb), np.isfinite(ub)
    ns = 0 if rho is None else m  # the slacks follow z
    Ws = np.eye(m)[:, :ns]

    def rows(v):
        z, s = v[:n], v[n:]
        return np.r_[(A @ z + Ws @ s - lb)[fl], (ub - A @ z + Ws @ s)[fu]]

    jac = np.vstack([np.hstack([A, Ws])[fl], np.hstack([-A, Ws])[fu]])
    weight = np.full(ns, 0.0 if rho is None else rho)
    result = minimize(lambda v: scale * (0.5 * v[:n] @ P @ v[:n] + q @ v[:n] + weight @ v[n:]),
                      np.r_[np.clip(np.zeros(n), blo, bhi), np.ones(ns)],
                      jac=lambda v: scale * np.r_[P @ v[:n] + q, weight], method="SLSQP",
                      bounds=list(zip(blo, bhi)) + [(0.0, None)] * ns,
                      constraints=[{"type": "ineq", "fun": rows, "jac": lambda v: jac}],
                      options=dict(ftol=1e-13, maxiter=2000))
    assert result.success, result.message
    return result.x[:n]


def kkt_residual(problem, ocp, z, tol=1e-7):
    """``(infeasibility, stationarity)`` of ``z``: how far it lies outside the rows, and
    the least ``|P z + q - A_act' lambda|`` over multipliers ``lambda >= 0`` of its active
    rows (inputs bounds included), relative to ``|q|``."""
    A, lb, ub, P, q = state_rows(problem, ocp)
    S = problem.segments
    blo, bhi = np.tile(problem.lo, (1, S)).ravel(), np.tile(problem.hi, (1, S)).ravel()
    Az = A @ z
    infeasible = max(np.max(lb - Az, initial=0.0), np.max(Az - ub, initial=0.0), np.max(blo - z), np.max(z - bhi))
    eye = np.eye(z.size)
    normals = [A[Az - lb <= tol], -A[ub - Az <= tol], eye[z - blo <= tol], -eye[bhi - z <= tol]]
    N = np.vstack(normals)
    _, rnorm = nnls(N.T, P @ z + q) if N.size else (None, np.linalg.norm(P @ z + q))
    return infeasible, rnorm / max(1.0, np.abs(q).max())


# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("linearization,along", STEP_MODELS)
@pytest.mark.parametrize("case", range(len(CASES)))
def test_hard_limits_qp_is_scipys_solution(linearization, along, case):
    ocp, problem = step_problem(linearization, along, *CASES[case])
    result = QPSolver().solve(problem)
    assert result.status is Status.SOLVED, result.message
    z = result.blocks.ravel()
    reference = scipy_solution(problem, ocp)
    assert np.abs(z - reference).max() <= 1e-5 * (1.0 + np.abs(reference).max())
    infeasible, stationarity = kkt_residual(problem, ocp, z)
    assert infeasible <= 1e-8 and stationarity <= 1e-6
    # the limits matter: without them the plan leaves them, and some rows are active
    free = QPSolver().solve(dataclasses.replace(problem, state_limits=None))
    lo, hi = ocp.state_bounds()
    assert violation(free.x_pred[1:], lo, hi).max() > 0.05
    assert result.info["limit_multiplier"] > 1.0
    # the result's prediction and cost are the rollout's
    cost, X = problem.predict(result.blocks)
    assert np.allclose(X, result.x_pred, atol=1e-10) and cost == pytest.approx(result.cost, rel=1e-10)


@pytest.mark.parametrize("linearization,along", STEP_MODELS)
def test_soft_limits_are_exact_above_the_largest_multiplier(linearization, along):
    x0, goal = CASES[0]
    ocp, hard_problem = step_problem(linearization, along, x0, goal, limits="hard")
    hard = QPSolver().solve(hard_problem)
    multiplier = hard.info["limit_multiplier"]
    _, soft_problem = step_problem(linearization, along, x0, goal, limits="soft", limit_weight=2.0 * multiplier)
    soft = QPSolver().solve(soft_problem)
    assert soft.status is Status.SOLVED
    assert np.abs(soft.blocks - hard.blocks).max() <= 1e-5 * (1.0 + np.abs(hard.blocks).max())
    assert soft.info["limit_violation"] <= 1e-8 and soft.cost == pytest.approx(hard.cost, rel=1e-7)
    # below it the penalty is cheaper than the limit: the plan crosses it, for less cost
    _, weak_problem = step_problem(linearization, along, x0, goal, limits="soft", limit_weight=0.3 * multiplier)
    weak = QPSolver().solve(weak_problem)
    assert weak.info["limit_violation"] > 1e-4 and weak.cost < hard.cost
    assert weak.info["limit_multiplier"] == pytest.approx(0.3 * multiplier, rel=1e-6)  # capped at rho
    # the soft cost is the quadratic plus rho times the violations, as a rollout gives it
    lo, hi = ocp.state_bounds()
    quadratic = dataclasses.replace(weak_problem, state_limits=None).predict(weak.blocks)[0]
    assert weak.cost == pytest.approx(quadratic + 0.3 * multiplier * violation(weak.x_pred[1:], lo, hi).sum(),
                                      rel=1e-10)


def test_a_state_past_its_limit_is_infeasible_hard_and_solved_soft():
    # moving fast past q_max with bounded torque: no plan brings it back at step 1
    x0 = np.array([0.7, 0.0, 3.0, 0.0])
    goal = ARM.goal_state([0.5, 0.0])
    for linearization in ("fixed_state", "coupled_torque"):
        _, hard_problem = step_problem(linearization, "start", x0, goal, limits="hard")
        hard = QPSolver().solve(hard_problem)
        assert hard.status is Status.INFEASIBLE and not hard.success, hard.message
        assert np.all(np.isfinite(hard.u)) and np.all(np.abs(hard.u) <= 30.0)
        assert "no plan keeps the limits" in hard.message
        ocp, soft_problem = step_problem(linearization, "start", x0, goal, limits="soft")
        soft = QPSolver().solve(soft_problem)
        assert soft.status is Status.SOLVED
        assert soft.info["limit_violation"] > 0.1
        # it is the minimizer of the quadratic plus the L1 penalty (scipy with slacks; SLSQP
        # converges on a moderate rho)
        ocp, soft_problem = step_problem(linearization, "start", x0, goal, limits="soft", limit_weight=100.0)
        soft = QPSolver().solve(soft_problem)
        reference = scipy_solution(soft_problem, ocp, rho=100.0)
        assert np.abs(soft.blocks.ravel() - reference).max() <= 1e-5 * (1.0 + np.abs(reference).max())


def test_each_block_bounds_its_own_joint():
    ocp = OCP.create(ARM, linearization="coupled_torque", limits="soft", **LIMITS)
    data = ocp.create_data()
    limits = data.state_limits
    lo, hi = ocp.state_bounds()
    assert np.array_equal(limits.lo, lo[data.index.states]) and np.array_equal(limits.hi, hi[data.index.states])
    assert np.array_equal(lo, [-0.6, -0.4, -1.8, -1.8]) and np.array_equal(hi, [0.55, 0.35, 1.8, 1.8])
    assert data.full_limits.lo.shape == (1, 4) and limits.weight == DEFAULT_LIMIT_WEIGHT


# ----------------------------------------------------------------------------------------
def closed_loop(linearization, limits, duration=2.0, **kw):
    """The two-link arm towards 0.5 rad on joint 1, 0.05 rad inside its limit, under a
    constant 8 N m the controller does not know, pushing joint 1 into the limit."""
    goal = ARM.goal_state([0.5, 0.0])
    kw = dict(q_max=[0.55, np.inf], **kw) if limits != "none" else kw
    mpc = slmpc.MPC(ARM, linearization=linearization, solver="qp", dt=0.02, horizon=25, segments=5, Q=Q, R=1e-3,
                    limits=limits, **kw)
    run = slmpc.simulate(ARM, mpc, np.zeros(4), goal, duration,
                         disturbance=disturbance_profile("constant", value=[8.0, 0.0]))
    return mpc, run


#: the stated bounds of the measured violation in that closed loop [rad]: Fixed State
#: predicts the arm well; Coupled Torque freezes the coupling, sees the limit later and
#: brakes at the torque limit (the penalty is exact: where it lets the prediction cross,
#: no plan could keep it)
VIOLATION_BOUND = {"fixed_state": 0.02, "coupled_torque": 0.1}


@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque"])
def test_soft_limits_hold_a_pushed_joint_and_never_fail(linearization):
    mpc, run = closed_loop(linearization, "soft")
    assert mpc.fallbacks == 0 and all(r.status is Status.SOLVED for r in mpc.records)
    measured = np.array([r.limit_violation for r in mpc.records])
    predicted = np.array([r.predicted_limit_violation for r in mpc.records])
    assert measured.shape == predicted.shape == (len(mpc.records), 4)
    assert np.all(measured[:, 1:] == 0.0) and np.all(predicted[:, 1:] == 0.0)  # only q_1 is limited
    assert measured.max() <= VIOLATION_BOUND[linearization]
    # the record is the violation of the state the step started from
    assert np.allclose(measured[:, 0], np.maximum(run.x[:-1, 0] - 0.55, 0.0))
    assert run.x[:, 0].max() <= 0.55 + VIOLATION_BOUND[linearization]
    # without the limit, the disturbance holds the arm well past it
    _, free = closed_loop(linearization, "none")
    assert free.x[-1, 0] > 0.55 + 0.05


def test_hard_limits_fall_back_where_soft_ones_solve():
    # Coupled Torque sees the limit late (its frozen coupling): past it, hard limits
    # leave no plan, and the controller falls back; soft ones keep solving
    mpc, _ = closed_loop("coupled_torque", "hard", duration=1.0)
    failed = [r for r in mpc.records if not r.success]
    assert failed and all(r.status is Status.FALLBACK and r.predicted_limit_violation is None for r in failed)
    assert "status 'infeasible'" in failed[0].message and "no plan keeps the limits" in failed[0].message
    assert failed[0].limit_violation[0] > 0.0  # past the limit when it failed


# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque", "none"])
def test_ga_penalty_is_rho_times_the_rollouts_violation(linearization):
    x0, goal = CASES[0]
    ocp = OCP.create(ARM, linearization=linearization, limits="soft", horizon=20, segments=4, Q=Q, limit_weight=7.0,
                     **LIMITS)
    problem = ocp.transcribe(ocp.create_data(), x0, goal)
    free = dataclasses.replace(problem, state_limits=None)
    rng = np.random.default_rng(3)
    U = rng.uniform(-30.0, 30.0, (problem.n_blocks, 16, problem.segments, problem.block_inputs))
    cost, X = problem.rollout(U)
    base, X_free = free.rollout(U)
    assert np.array_equal(X, X_free)
    lo, hi = ocp.state_bounds()
    by_hand = np.array([7.0 * violation(problem.predict(U[:, p])[1][1:], lo, hi).sum() for p in range(16)])
    assert np.allclose(cost.sum(axis=0) - base.sum(axis=0), by_hand, rtol=1e-10)
    assert by_hand.max() > 0


@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque"])
def test_ga_keeps_the_prediction_inside_where_a_plan_can(linearization):
    x0, goal = np.array([0.4, 0.0, 1.0, 0.0]), ARM.goal_state([0.8, 0.0])
    kw = dict(horizon=25, segments=5, Q=Q, q_max=[0.55, np.inf])
    _, hard_problem = step_problem(linearization, "start", x0, goal, limits="hard", **kw)
    assert QPSolver().solve(hard_problem).success  # a plan inside the limit exists
    _, problem = step_problem(linearization, "start", x0, goal, limits="soft", **kw)
    result = GeneticSolver(population=64, generations=40, seed=1).solve(problem)
    free = GeneticSolver(population=64, generations=40, seed=1).solve(dataclasses.replace(problem, state_limits=None))
    assert result.success
    assert result.x_pred[1:, 0].max() <= 0.55 + 1e-3
    assert free.x_pred[1:, 0].max() > 0.55 + 0.1
    # the compiled GA hands problems with limits to the NumPy GA: the same result
    compiled = CompiledGeneticSolver(population=64, generations=40, seed=1).solve(problem)
    assert compiled.info["delegated"] and np.array_equal(compiled.u, result.u) and compiled.cost == result.cost


def test_nonlinear_step_with_limits_carries_the_penalty():
    x0, goal = CASES[0]
    records = []
    for limits, kw in (("soft", LIMITS), ("none", {})):
        mpc = slmpc.MPC(ARM, linearization="none", solver="ga", horizon=20, segments=4, Q=Q, limits=limits,
                        population=48, generations=20, **kw)
        mpc.step(x0, goal)
        records.append((mpc.records[-1], mpc.last_result))
    (record, result), (_, free) = records
    assert record.success and record.predicted_limit_violation.shape == (4,)
    lo, hi = np.array([-0.6, -0.4, -1.8, -1.8]), np.array([0.55, 0.35, 1.8, 1.8])
    assert np.array_equal(record.predicted_limit_violation, violation(result.x_pred[1:], lo, hi).max(axis=0))
    assert record.predicted_limit_violation.max() <= 0.02 < violation(free.x_pred[1:], lo, hi).max()


# ----------------------------------------------------------------------------------------
def test_urdf_limits_are_the_default():
    arm = slmpc.robots.from_urdf(slmpc.models.urdf.planar_chain_urdf(slmpc.robots.planar_chain(3), limit=1.0))
    assert np.array_equal(arm.qd_max, np.full(3, 100.0))  # the URDF's velocity="100"
    mpc = slmpc.MPC(arm, solver="qp", limits="soft", horizon=10, segments=2)
    assert np.array_equal(mpc.ocp.q_min, -np.ones(3)) and np.array_equal(mpc.ocp.q_max, np.ones(3))
    assert np.array_equal(mpc.ocp.qd_max, np.full(3, 100.0))
    # one given limit replaces the URDF's, the others stay
    mpc = slmpc.MPC(arm, solver="qp", limits="hard", q_max=0.5, horizon=10, segments=2)
    assert np.array_equal(mpc.ocp.q_max, np.full(3, 0.5)) and np.array_equal(mpc.ocp.q_min, -np.ones(3))
    # an inner PD on the arm keeps the arm's limits
    pd = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    assert np.array_equal(OCP.create(pd, limits="soft").q_max, np.ones(3))
    # without limits="soft" or "hard" none apply, URDF or not
    assert np.all(np.isinf(slmpc.MPC(arm, solver="qp", horizon=10, segments=2).ocp.state_bounds()[1]))


def _cfg(**controller):
    return {"robot": {"model": "two_link", "tau_max": 30.0},
            "controller": {"type": "mpc", "solver": "qp", "horizon": 10, "segments": 2, **controller},
            "task": {"x0": [0.0, 0.0], "goal": [0.5, 0.0], "duration": 0.1}}


def test_config_limits():
    spec = config.build(_cfg(limits="soft", q_max=[0.55, 1.0], qd_max=2.0, limit_weight=1e4))
    ocp = spec.controller.ocp
    assert ocp.limits == "soft" and ocp.limit_weight == 1e4
    assert np.array_equal(ocp.q_max, [0.55, 1.0]) and np.array_equal(ocp.qd_max, [2.0, 2.0])
    assert {"limits", "q_min", "q_max", "qd_max", "limit_weight"} <= config.MPC_KEYS
    with pytest.raises(ConfigError, match=r"unknown key 'q_mx' in \[controller\] \(did you mean 'q_max'\?\)"):
        config.build(_cfg(limits="soft", q_mx=[0.5, 0.5]))
    with pytest.raises(ConfigError, match=r"\[controller\] q_max given but limits='none'"):
        config.build(_cfg(q_max=[0.5, 0.5]))
    with pytest.raises(ConfigError, match=r"\[controller\] unknown limits 'sof' \(did you mean 'soft'\?\)"):
        config.build(_cfg(limits="sof", q_max=0.5))


@pytest.mark.parametrize("kwargs,error,match", [
    (dict(limits="soft", q_min=[0.5, 0.0], q_max=[0.4, 1.0]), ParameterError,
     r"q_min must be <= q_max for every joint; at joint 0 q_min=0.5 > q_max=0.4"),
    (dict(limits="soft", q_max=[0.5, 0.5, 0.5]), ShapeError, r"q_max has shape \(3,\), expected \(2,\): one limit per joint"),
    (dict(limits="soft", q_max=[[0.5, 0.5]]), ShapeError, r"q_max has shape \(1, 2\), expected \(2,\)"),
    (dict(limits="soft", q_max="0.5"), slmpc.errors.ArgumentTypeError, r"q_max must be a number or 2 numbers"),
    (dict(limits="soft", q_min=[np.nan, 0.0]), ParameterError, r"q_min must not hold NaN"),
    (dict(limits="soft", q_min=np.inf), ParameterError, r"q_min must be a number or -inf"),
    (dict(limits="soft", qd_max=[1.0, 0.0]), ParameterError, r"qd_max must be > 0 for every joint"),
    (dict(limits="soft"), ParameterError, r"limits='soft' needs at least one finite limit"),
    (dict(limits="hrad", q_max=1.0), UnknownOptionError, r"unknown limits 'hrad' \(did you mean 'hard'\?\)"),
    (dict(qd_max=1.0), ParameterError, r"qd_max given but limits='none'"),
    (dict(limits="soft", q_max=1.0, limit_weight=0.0), ParameterError, r"limit_weight must be a finite number > 0"),
    (dict(limits="soft", q_max=1.0, coupling_iterations=2), ParameterError,
     r"coupling_iterations \(2\) iterate a box-constrained coupled QP"),
])
def test_bad_limits_are_typed_errors(kwargs, error, match):
    with pytest.raises(error, match=match):
        OCP.create(ARM, **kwargs)
    with pytest.raises(error, match=match):
        slmpc.MPC(ARM, solver="qp", **kwargs)


def test_speed_limits_need_joint_speeds():
    model = slmpc.robots.counterexample()  # no joints: its states are bounded by q_min, q_max
    lo, hi, *_ = joint_limits(model, q_max=[1.0, 2.0], limits="soft")
    assert np.array_equal(hi, [1.0, 2.0]) and np.all(np.isinf(lo))
    with pytest.raises(ParameterError, match=r"qd_max given, but model .* keeps no joint speeds"):
        joint_limits(model, qd_max=1.0, limits="soft")


def test_state_limits_violation_and_penalty_by_hand():
    limits = StateLimits(np.array([[-1.0, -np.inf]]), np.array([[1.0, 2.0]]), weight=3.0)
    X = np.array([[[5.0, 9.0]], [[1.5, -7.0]], [[-1.25, 2.5]]])  # (H + 1 = 3, J = 1, ns = 2)
    assert np.array_equal(limits.violation(X)[:, 0], [[4.0, 7.0], [0.5, 0.0], [0.25, 0.5]])
    assert limits.penalty(X)[0] == 3.0 * (0.5 + 0.25 + 0.5)  # x_0 is measured: not penalized
    assert np.isinf(limits.penalty(np.full((3, 1, 2), np.nan))[0])


@pytest.mark.parametrize("limits", ["soft", "hard"])
@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque"])
def test_compiled_interior_point_is_the_numpy_reference(linearization, limits):
    # two implementations of one method: the same iterations, the same solution
    # feasible and infeasible problems alike
    for x0, goal in [*CASES, (np.array([0.7, 0.0, 3.0, 0.0]), ARM.goal_state([0.5, 0.0]))]:
        _, problem = step_problem(linearization, "start", x0, goal, limits=limits)
        compiled, reference = QPSolver(jit=True).solve(problem), QPSolver(jit=False).solve(problem)
        assert compiled.status is reference.status
        # the same iterations, to one: the last one's stopping test sits at the tolerance, where
        # rounding moves it (BLAS's kernels differ by CPU: an AMD EPYC gave 15 against 16)
        extra = np.abs(compiled.info["block_iterations"] - reference.info["block_iterations"]).max()
        assert extra <= 1
        assert compiled.cost == pytest.approx(reference.cost, rel=1e-8, nan_ok=True)  # NaN: infeasible
        # ill-conditioned late Newton steps: the plan moves along a flat valley of the cost by
        # about 1e-5 in that last iteration
        tol = 1e-6 if extra == 0 else 1e-4
        assert np.allclose(compiled.u, reference.u, rtol=tol, atol=tol)
        assert compiled.info["jit"] and not reference.info["jit"]


def test_padded_blocks_keep_their_limits_apart():
    # blocks of unequal size (padded states and inputs), limits on a model without joints:
    # q_min, q_max bound every state; the block QPs are still scipy's solution
    from slmpc.models import JointBlock

    A = np.array([[0.0, 1.0, 0.2], [-1.0, -0.3, 0.0], [0.1, 0.0, -0.5]])
    B = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.2], [0.0, 1.0, 0.5]])
    partition = (JointBlock("a", (0, 1), (0,)), JointBlock("b", (2,), (1, 2)))
    model = slmpc.robots.from_factorized(lambda x: A, lambda x: B, 3, 3, partition=partition, u_min=-2.0, u_max=2.0)
    ocp = OCP.create(model, linearization="coupled_torque", limits="hard", horizon=12, segments=3, dt=0.1,
                     q_min=[-np.inf, -0.5, -0.2], q_max=[0.3, 0.5, 0.2], R=0.05)
    problem = ocp.transcribe(ocp.create_data(), np.array([0.1, 0.4, 0.0]), np.array([1.0, 0.0, -1.0]))
    assert problem.state_limits.lo.shape == (2, 2) and np.isneginf(problem.state_limits.lo[1, 1])  # padding
    result = QPSolver().solve(problem)
    assert result.status is Status.SOLVED, result.message
    reference = scipy_solution(problem, ocp)
    assert np.abs(result.blocks.ravel() - reference).max() <= 1e-5 * (1.0 + np.abs(reference).max())
    assert result.info["limit_multiplier"] > 0.0


@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque"])
def test_limits_with_a_reference_path(linearization):
    # tracking: a reference that runs past the limits; the limited QP is still scipy's
    # solution of the path's cost (the rows do not depend on the reference)
    x0, goal = CASES[0]
    ocp, problem = step_problem(linearization, "start", x0, goal)
    H, index = problem.horizon, problem.index
    x_path = index.gather_state(np.linspace(x0, goal, H + 1)).transpose(1, 0, 2).copy()
    u_path = np.repeat(problem.u_ref[:, None, :], H, axis=1)
    problem = dataclasses.replace(problem, x_path=x_path, u_path=u_path, x_ref=x_path[:, -1], u_ref=u_path[:, -1])
    result = QPSolver().solve(problem)
    assert result.status is Status.SOLVED, result.message
    reference = scipy_solution(problem, ocp)
    assert np.abs(result.blocks.ravel() - reference).max() <= 1e-5 * (1.0 + np.abs(reference).max())
    assert result.cost == pytest.approx(problem.predict(result.blocks)[0], rel=1e-10)
