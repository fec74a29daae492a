"""The exact QP solver: condensing, optimality, LQR, warm starts, failures, closed loop."""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are
from scipy.optimize import minimize

import slmpc
from slmpc.discretization import DiscreteBlocks
from slmpc.errors import ArgumentTypeError, ParameterError, UnknownOptionError
from slmpc.linearization.blocks import BlockIndex
from slmpc.solvers import SOLVERS, GeneticSolver, LinearProblem
from slmpc.solvers.qp import QPSolver, box_qp, condense, matrix_powers, optimality_gap, segment_layout

pytest.importorskip("osqp")
numba_missing = importlib.util.find_spec("numba") is None

#: every way the solver can run on a bounded problem
SOLVER_VARIANTS = {
    "osqp": dict(backend="osqp"),
    "batched_jit": dict(backend="batched", jit=True),
    "batched_numpy": dict(backend="batched", jit=False),
}


def random_problem(rng, J=3, ns=3, nb=2, H=8, S=3, bound=0.4, pad=False) -> LinearProblem:
    """A random block problem; ``pad`` makes the last block's last input padding."""
    A = np.eye(ns) + 0.1 * rng.standard_normal((J, ns, ns))
    B = 0.5 * rng.standard_normal((J, ns, nb))
    c = 0.1 * rng.standard_normal((J, ns))
    M = rng.standard_normal((J, ns, ns))
    Q = M @ M.transpose(0, 2, 1) + 0.1 * np.eye(ns)
    N = rng.standard_normal((J, nb, nb))
    R = 0.1 * (N @ N.transpose(0, 2, 1)) + 0.05 * np.eye(nb)
    Mf = rng.standard_normal((J, ns, ns))
    Q_f = Mf @ Mf.transpose(0, 2, 1)
    states = np.arange(J * ns).reshape(J, ns)
    inputs = np.arange(J * nb).reshape(J, nb)
    lo = -bound * (1 + rng.random((J, nb)))
    hi = bound * (1 + rng.random((J, nb)))
    u_ref = 0.2 * rng.standard_normal((J, nb))
    nu = J * nb
    if pad:
        inputs[-1, -1] = -1
        nu -= 1
        B[-1, :, -1] = 0.0
        R[-1, -1, :] = R[-1, :, -1] = 0.0
        R[-1, -1, -1] = 1.0
        lo[-1, -1] = hi[-1, -1] = u_ref[-1, -1] = 0.0
    index = BlockIndex(states, inputs, tuple(f"b{j}" for j in range(J)))
    model = DiscreteBlocks(A, B, c, index, 0.1, "zoh")
    return LinearProblem(model, 2.0 * rng.standard_normal((J, ns)), rng.standard_normal((J, ns)), u_ref, Q, R,
                         Q_f, lo, hi, H, S, J * ns, nu)


def central_gradient(problem, Ub, h=1e-3):
    """Gradient of the rolled-out cost by central differences (exact for a quadratic)."""
    J = problem.n_blocks
    grad = np.zeros_like(Ub)
    for idx in np.ndindex(*Ub.shape[1:]):
        up, down = Ub.copy(), Ub.copy()
        up[(slice(None),) + idx] += h
        down[(slice(None),) + idx] -= h
        grad[(slice(None),) + idx] = (problem.evaluate(up[:, None]) - problem.evaluate(down[:, None]))[:, 0] / (2 * h)
    return grad.reshape(J, -1)


def sub_problem(problem, j) -> LinearProblem:
    """Block ``j`` of ``problem`` as a problem of its own."""
    m = problem.model
    idx = BlockIndex(m.index.states[j : j + 1], m.index.inputs[j : j + 1], (m.index.names[j],))
    disc = DiscreteBlocks(m.Ad[j : j + 1], m.Bd[j : j + 1], m.cd[j : j + 1], idx, m.dt, m.method)
    take = lambda a: a[j : j + 1]  # noqa: E731
    return LinearProblem(disc, take(problem.x0), take(problem.x_ref), take(problem.u_ref), take(problem.Q),
                         take(problem.R), take(problem.Q_f), take(problem.lo), take(problem.hi), problem.horizon,
                         problem.segments, problem.nx, problem.nu)


# ----------------------------------------------------------------------------------------
# condensing
def test_matrix_powers_by_doubling():
    A = np.random.default_rng(0).standard_normal((2, 3, 3)) * 0.5
    powers = matrix_powers(A, 13)
    for k in range(14):
        np.testing.assert_allclose(powers[k], np.linalg.matrix_power(A, k)[()], rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("H, S", [(8, 3), (7, 7), (9, 1), (25, 5)])
def test_segment_layout_counts_every_step_once(H, S):
    seg, counts, upper, lower = segment_layout(H, S)
    assert counts.sum() == H and np.all(counts >= 1)
    # G_H[:, s] sums A^j B over the n_s steps of segment s
    np.testing.assert_array_equal(upper[H] - lower[H], counts)


@pytest.mark.parametrize("pad", [False, True])
def test_condensed_cost_and_states_equal_the_rollout(pad):
    rng = np.random.default_rng(1)
    problem = random_problem(rng, pad=pad)
    cq = condense(problem)
    U = rng.standard_normal((problem.n_blocks, 5, problem.segments, problem.block_inputs))
    cost, X = problem.rollout(U)
    for p in range(5):
        z = U[:, p].reshape(problem.n_blocks, -1)
        np.testing.assert_allclose(cq.objective(z), cost[:, p], rtol=1e-11)
        np.testing.assert_allclose(cq.states(z), X[:, :, p], rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(cq.P, cq.P.transpose(0, 2, 1))
    assert np.all(np.linalg.eigvalsh(cq.P) > 0)


@pytest.mark.skipif(numba_missing, reason="numba not installed")
@pytest.mark.parametrize("ns, nb, H, S", [(3, 2, 11, 4), (3, 2, 12, 4), (14, 7, 50, 10), (9, 3, 23, 4), (2, 1, 7, 7),
                                          (4, 2, 9, 1)])
def test_compiled_condensing_equals_matrix_power_condensing(ns, nb, H, S):
    """The backward recursion (the one the solver runs) and the forward one against the
    matrix-power form: uneven segments (11 steps in 4) and even ones (its shortcut), one
    step per segment, one segment, a padded input, blocks large enough for the BLAS
    products (``BLAS_MIN_STATES``: 14 states, even; 9 states, uneven); and the two
    recursions' start-state sensitivities of the gradient against each other."""
    from slmpc.solvers import _qp_kernels as kernels

    rng = np.random.default_rng(2 + ns + H)
    problem = random_problem(rng, J=2 if ns > 10 else 4, ns=ns, nb=nb, H=H, S=S, pad=True)
    cq = condense(problem)
    m = problem.model
    args = (m.Ad, m.Bd, m.cd, problem.x0, problem.x_refs, problem.u_refs, problem.Q, problem.R, problem.Q_f,
            segment_layout(H, S)[0], S)
    P, q, const = kernels.condense_blocks(*args)
    P_f, q_f, const_f, M_f = kernels.condense_blocks_forward(*args)
    _, _, _, M = kernels.condense_blocks_sensitivity(*args)
    for got in ((P, q, const), (P_f, q_f, const_f)):
        np.testing.assert_allclose(got[0], cq.P, rtol=1e-12, atol=1e-10 * np.abs(cq.P).max())
        np.testing.assert_allclose(got[1], cq.q, rtol=1e-12, atol=1e-10 * np.abs(cq.q).max())
        np.testing.assert_allclose(got[2], cq.const, rtol=1e-12)
    np.testing.assert_array_equal(P, P.transpose(0, 2, 1))
    np.testing.assert_allclose(M, M_f, rtol=1e-12, atol=1e-12 * np.abs(M_f).max())


@pytest.mark.skipif(numba_missing, reason="numba not installed")
@pytest.mark.parametrize("n", [12, 40])
def test_compiled_cholesky_on_both_paths_against_numpy(n):
    """``_factor`` below ``LAPACK_MIN`` (its own loop) and from it on (LAPACK on the
    gathered matrix, every unknown or a subset): the solve against NumPy's, and a matrix
    that is not positive definite, or holds a NaN, is refused on either path."""
    from slmpc.solvers import _qp_kernels as kernels

    assert (n >= kernels.LAPACK_MIN) == (n == 40)
    rng = np.random.default_rng(n)
    G = rng.standard_normal((n, n))
    M = G @ G.T + 0.1 * np.eye(n)
    rhs = rng.standard_normal(n)
    L, y = np.zeros((n, n)), np.zeros(n)
    subset = np.flatnonzero(rng.random(n) < 0.85)  # gathered (on LAPACK's path if it is long enough)
    for idx in (np.arange(n), subset):
        m = len(idx)
        assert kernels._cholesky_solve(M, rhs, np.concatenate([idx, np.zeros(n - m, dtype=np.int64)]), m, L, y)
        np.testing.assert_allclose(y[:m], np.linalg.solve(M[np.ix_(idx, idx)], rhs[idx]), rtol=1e-9, atol=1e-12)
    factors, ok = kernels.cholesky_blocks(M[None])
    assert ok[0]
    np.testing.assert_allclose(factors[0], np.linalg.cholesky(M), rtol=1e-10, atol=1e-12)
    indefinite = M - (np.linalg.eigvalsh(M)[0] + 1.0) * np.eye(n)  # its smallest eigenvalue -1
    bad = M.copy()
    bad[n - 1, 0] = bad[0, n - 1] = np.nan
    for wrong in (indefinite, bad):
        assert not kernels._cholesky_solve(wrong, rhs, np.arange(n), n, L, y)
        assert not kernels.cholesky_blocks(wrong[None])[1][0]


@pytest.mark.skipif(numba_missing, reason="numba not installed")
def test_prefactored_box_qp_equals_the_box_qp():
    """The split's feedback solver (the Hessian factorized ahead, the unconstrained
    minimizer taken where it is inside the bounds) against the batched box QP: blocks
    with the minimizer inside, outside, on padding held at zero, and one whose Hessian
    is refused by the factorization (``ok`` False: the box QP's own path)."""
    from slmpc.solvers import _qp_kernels as kernels

    rng = np.random.default_rng(12)
    J, n = 5, 8
    M = rng.standard_normal((J, n, n))
    P = M @ M.transpose(0, 2, 1) + 0.5 * np.eye(n)
    q = rng.standard_normal((J, n))
    lo, hi = np.full((J, n), -1.0), np.full((J, n), 1.0)
    q[0] *= 1e-3  # its minimizer well inside
    q[1] *= 50.0  # several bounds active
    lo[2, -1] = hi[2, -1] = 0.0  # padding
    P[2, -1, :] = P[2, :, -1] = 0.0
    P[2, -1, -1] = 1.0
    q[2, -1] = 0.0
    q[2] *= 1e-3
    z0 = np.zeros((J, n))
    L, ok = kernels.cholesky_blocks(P)
    np.testing.assert_allclose(L @ L.transpose(0, 2, 1), P, atol=1e-12)
    ok[4] = False
    got = kernels.box_qp_blocks_prefactored(P, L, ok, q, lo, hi, z0, 1e-12, 1e-13, 500)
    ref = kernels.box_qp_blocks(P, q, lo, hi, z0, 1e-12, 1e-13, 500)
    np.testing.assert_allclose(got[0], ref[0], atol=1e-9)
    assert np.all(got[2] == 0) and got[1][0] == 1 and got[1][2] == 1 and got[1][1] >= 1
    assert np.all(np.abs(ref[0][0]) < 1.0) and np.any(np.abs(ref[0][1]) == 1.0)  # inside; bounds active
    np.testing.assert_allclose(got[3], 0.0, atol=1e-8)
    _, bad = kernels.cholesky_blocks(-P[:1])
    assert not bad[0]


# ----------------------------------------------------------------------------------------
# optimality
@pytest.mark.parametrize("variant", sorted(SOLVER_VARIANTS))
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_optimum_satisfies_kkt_of_the_rollout_cost_and_beats_scipy(variant, seed):
    rng = np.random.default_rng(seed)
    problem = random_problem(rng, pad=seed == 5)
    result = QPSolver(**SOLVER_VARIANTS[variant]).solve(problem)
    assert result.success and result.status == "solved", result.message
    Ub = result.blocks
    lo, hi = problem.lo[:, None, :], problem.hi[:, None, :]
    assert np.all(Ub >= lo) and np.all(Ub <= hi)
    at_lo, at_hi = np.isclose(Ub, lo, atol=1e-6), np.isclose(Ub, hi, atol=1e-6)
    assert at_lo.any() or at_hi.any(), "the test problem should have active bounds"
    # KKT with the gradient of the rolled-out cost (an oracle independent of condensing)
    g = central_gradient(problem, Ub).reshape(Ub.shape)
    scale = np.abs(g).max()
    free = ~(at_lo | at_hi)
    assert np.all(np.abs(g[free]) <= 1e-5 * scale)
    assert np.all(g[at_lo] >= -1e-5 * scale) and np.all(g[at_hi] <= 1e-5 * scale)
    # reference: L-BFGS-B on the rolled-out cost, from the same bounds
    shape = Ub.shape
    bounds = list(zip(np.broadcast_to(lo, shape).ravel(), np.broadcast_to(hi, shape).ravel()))
    ref = minimize(lambda z: problem.evaluate(z.reshape(shape)[:, None]).sum(),
                   np.clip(np.zeros(Ub.size), *np.array(bounds).T), method="L-BFGS-B", bounds=bounds,
                   options=dict(ftol=1e-15, gtol=1e-10, maxiter=5000))
    assert result.cost <= ref.fun * (1 + 1e-7)
    np.testing.assert_allclose(result.cost, ref.fun, rtol=1e-5)
    np.testing.assert_allclose(Ub.ravel(), ref.x, atol=2e-3)
    # the reported cost and prediction are the problem's own
    cost, x_pred = problem.predict(Ub)
    np.testing.assert_allclose(result.cost, cost, rtol=1e-10)
    np.testing.assert_allclose(result.x_pred, x_pred, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(result.u, problem.to_full(Ub))


def test_backends_agree_on_a_bounded_problem():
    problem = random_problem(np.random.default_rng(6), J=5, ns=2, nb=1, H=20, S=6)
    exact = QPSolver(backend="batched", jit=False).solve(problem)
    jit = QPSolver(backend="batched").solve(problem)
    np.testing.assert_allclose(jit.blocks, exact.blocks, rtol=1e-9, atol=1e-10)
    # OSQP: exact to its tolerances (cost), inputs to the flatness of the cost; polished: exact
    plain = QPSolver(backend="osqp").solve(problem)
    np.testing.assert_allclose(plain.info["block_costs"], exact.info["block_costs"], rtol=1e-7)
    np.testing.assert_allclose(plain.blocks, exact.blocks, atol=3e-3)
    polished = QPSolver(backend="osqp", polish=True).solve(problem)
    np.testing.assert_allclose(polished.blocks, exact.blocks, atol=1e-8)


@pytest.mark.parametrize("variant", sorted(SOLVER_VARIANTS))
def test_blocks_solved_together_equal_each_block_solved_alone(variant):
    problem = random_problem(np.random.default_rng(7), J=4, ns=2, nb=2, H=12, S=4)
    solver = QPSolver(**SOLVER_VARIANTS[variant])
    together = solver.solve(problem)
    atol = 1e-4 if variant == "osqp" else 1e-10
    for j in range(problem.n_blocks):
        alone = QPSolver(**SOLVER_VARIANTS[variant]).solve(sub_problem(problem, j))
        np.testing.assert_allclose(together.blocks[j], alone.blocks[0], atol=atol)
        rtol = 1e-7 if variant == "osqp" else 1e-10
        np.testing.assert_allclose(together.info["block_costs"][j], alone.cost, rtol=rtol)


def test_numpy_box_qp_hits_bounds_exactly_and_counts_iterations():
    rng = np.random.default_rng(8)
    M = rng.standard_normal((3, 6, 6))
    P = M @ M.transpose(0, 2, 1) + np.eye(6)
    q = 5 * rng.standard_normal((3, 6))
    lo, hi = -np.ones((3, 6)), np.ones((3, 6))
    z, iterations, status, residual = box_qp(P, q, lo, hi, np.zeros((3, 6)), 1e-12, 0.0, 50)
    assert np.all(status == 0) and np.all(residual <= 1e-12) and np.all(iterations >= 1)
    assert np.any((z == lo) | (z == hi))
    g = np.einsum("jnm,jm->jn", P, z) + q
    np.testing.assert_allclose(z, np.clip(z - g, lo, hi), atol=1e-12)


def _ill_conditioned(rng, J=4, n=12):
    U = np.linalg.qr(rng.standard_normal((J, n, n)))[0]
    P = (U * np.logspace(-1, 9, n)[None, None, :]) @ U.transpose(0, 2, 1)
    P = 0.5 * (P + P.transpose(0, 2, 1))
    return P, 1e5 * rng.standard_normal((J, n)), -np.ones((J, n)), np.ones((J, n))


def test_box_qp_is_exact_on_ill_conditioned_problems(monkeypatch):
    from slmpc.solvers import qp as qp_module

    P, q, lo, hi = _ill_conditioned(np.random.default_rng(13))
    z0 = np.zeros_like(q)
    newton = box_qp(P, q, lo, hi, z0, 1e-9, 1e-12, 500)
    monkeypatch.setattr(qp_module, "NEWTON_ITERS", 0)  # the active-set method alone
    active_set = box_qp(P, q, lo, hi, z0, 1e-9, 1e-12, 500)
    results = [newton, active_set]
    if not numba_missing:
        from slmpc.solvers import _qp_kernels as kernels

        results.append(kernels.box_qp_blocks(P, q, lo, hi, z0, 1e-9, 1e-12, 500))
    for z, iterations, status, residual in results:
        assert np.all(status == 0)
        # optimality certificate: feasible, and the projected gradient vanishes
        g = np.einsum("jnm,jm->jn", P, z) + q
        r = np.where(z <= lo, np.minimum(g, 0), np.where(z >= hi, np.maximum(g, 0), g))
        scale = np.maximum(np.abs(q).max(axis=1), np.abs(g - q).max(axis=1))
        assert np.all(np.abs(r).max(axis=1) <= 1e-9 * scale)
        assert np.all((z >= lo) & (z <= hi))
        np.testing.assert_allclose(z, newton[0], atol=1e-7)
    assert np.any((newton[0] == lo) | (newton[0] == hi)) and np.any(np.abs(newton[0]) < 1)


# ----------------------------------------------------------------------------------------
# unbounded: closed form against LQR
def _linear_system():
    A = np.array([[1.02, 0.1, 0.0], [0.0, 0.97, 0.2], [0.05, 0.0, 0.9]])
    B = np.array([[0.0, 0.1], [0.1, 0.0], [0.05, 0.2]])
    Q = np.diag([10.0, 1.0, 3.0])
    R = np.array([[0.5, 0.1], [0.1, 0.3]])
    return A, B, Q, R


def _lqr_problem(H, Q_f, x0, x_ref, u_ref):
    A, B, Q, R = _linear_system()
    c = x_ref - A @ x_ref - B @ u_ref  # (x_ref, u_ref) is an equilibrium
    index = BlockIndex(np.arange(3)[None], np.arange(2)[None], ("all",))
    model = DiscreteBlocks(A[None], B[None], c[None], index, 0.1, "zoh")
    inf = np.full((1, 2), np.inf)
    return LinearProblem(model, x0[None], x_ref[None], u_ref[None], Q[None], R[None], Q_f[None], -inf, inf,
                         H, H, 3, 2)


def _lqr_input(x0, x_ref, u_ref):
    A, B, Q, R = _linear_system()
    P = solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return u_ref - K @ (x0 - x_ref), P


X0, X_REF, U_REF = np.array([1.0, -0.5, 0.3]), np.array([0.2, 0.1, -0.1]), np.array([0.3, -0.2])


@pytest.mark.parametrize("jit", [True, False])
@pytest.mark.parametrize("H", [1, 5, 30])
def test_first_input_is_lqr_feedback_with_dare_terminal_weight(H, jit):
    if jit and numba_missing:
        pytest.skip("numba not installed")
    u_lqr, P = _lqr_input(X0, X_REF, U_REF)
    result = QPSolver(jit=jit, backend="batched").solve(_lqr_problem(H, P, X0, X_REF, U_REF))
    assert result.success and result.info["backend"] == "closed_form" and result.iterations == 0
    np.testing.assert_allclose(result.u[0], u_lqr, rtol=1e-9, atol=1e-11)


def test_first_input_approaches_lqr_with_stage_weight_as_terminal_weight():
    u_lqr, _ = _lqr_input(X0, X_REF, U_REF)
    Q = _linear_system()[2]
    errors = [np.abs(QPSolver().solve(_lqr_problem(H, Q, X0, X_REF, U_REF)).u[0] - u_lqr).max()
              for H in (3, 10, 20, 40, 80)]
    assert errors[0] > 1e-2  # a short horizon is visibly off
    assert all(a > 3 * b for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 1e-8


@pytest.mark.parametrize("variant", sorted(SOLVER_VARIANTS))
def test_iterative_backends_reproduce_lqr_with_inactive_bounds(variant):
    u_lqr, P = _lqr_input(X0, X_REF, U_REF)
    problem = dataclasses.replace(_lqr_problem(12, P, X0, X_REF, U_REF), lo=np.full((1, 2), -50.0),
                                  hi=np.full((1, 2), 50.0))
    result = QPSolver(**SOLVER_VARIANTS[variant]).solve(problem)
    assert result.info["backend"] != "closed_form"
    np.testing.assert_allclose(result.u[0], u_lqr, atol=1e-5)


def test_mpc_with_qp_on_a_linear_model_is_lqr():
    A = np.array([[0.0, 1.0], [2.0, -0.5]])  # unstable
    B = np.array([[0.0], [1.0]])
    dt = 0.05
    aug = np.zeros((3, 3))
    aug[:2, :2], aug[:2, 2:] = A, B
    E = expm(aug * dt)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    Q, R = np.diag([10.0, 1.0]), np.array([[0.1]])
    P = solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    model = slmpc.robots.from_factorized(lambda x: A, lambda x: B, nx=2, nu=1)
    mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=dt, horizon=15, segments=15, Q=Q, R=R,
                    Q_f=P)
    x = np.array([0.4, -0.3])
    u = mpc.step(x, np.zeros(2))
    assert mpc.records[-1].status == "solved"
    np.testing.assert_allclose(u, -K @ x, rtol=1e-9)


# ----------------------------------------------------------------------------------------
# warm start, setup once
def _two_link():
    return slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)


CL_X0 = np.array([-1.2, 0.5, 0.0, 0.0])
CL_GOAL = np.array([0.3, 0.8, 0.0, 0.0])
CL_OPTIONS = dict(dt=0.02, horizon=25, segments=5, Q=[100, 100, 1, 1], R=0.01)


@pytest.mark.parametrize("linearization, backend", [("coupled_torque", "batched"), ("fixed_state", "osqp")])
def test_warm_start_reduces_iterations(linearization, backend):
    totals = {}
    for warm in (True, False):
        model = _two_link()
        mpc = slmpc.MPC(model, linearization=linearization, solver="qp", backend=backend, warm_start=warm,
                        **CL_OPTIONS)
        slmpc.simulate(model, mpc, CL_X0, CL_GOAL, 1.5)
        assert all(r.status == "solved" for r in mpc.records)
        totals[warm] = sum(r.iterations for r in mpc.records)
    assert totals[True] < 0.9 * totals[False]


def test_osqp_is_set_up_once_per_problem_size():
    rng = np.random.default_rng(9)
    solver = QPSolver(backend="osqp")
    first = solver.solve(random_problem(rng, J=2))
    second = solver.solve(random_problem(rng, J=2), warm=first.blocks)
    third = solver.solve(random_problem(rng, J=3))
    assert first.info["setup"] and not second.info["setup"] and third.info["setup"]
    assert all(r.success for r in (first, second, third))
    # updated data, not the first problem's: matches a fresh solver on the same problem
    rng = np.random.default_rng(9)
    random_problem(rng, J=2)
    fresh = QPSolver(backend="osqp").solve(random_problem(rng, J=2))
    np.testing.assert_allclose(second.blocks, fresh.blocks, atol=1e-5)


# ----------------------------------------------------------------------------------------
# failures and arguments
@pytest.mark.parametrize("variant", sorted(SOLVER_VARIANTS))
def test_non_finite_problem_fails_with_a_finite_input(variant):
    problem = random_problem(np.random.default_rng(10))
    bad = dataclasses.replace(problem, model=dataclasses.replace(problem.model, Ad=problem.model.Ad * np.nan))
    result = QPSolver(**SOLVER_VARIANTS[variant]).solve(bad)
    assert not result.success and result.status == "solver_failed"
    assert "non-finite" in result.message
    assert np.all(np.isfinite(result.u))


@pytest.mark.parametrize("variant", ["osqp", "batched_jit", "batched_numpy"])
def test_iteration_limit_is_a_failed_status_inside_the_bounds(variant):
    # one vocabulary for every backend: OSQP's own string is quoted in the message only
    problem = random_problem(np.random.default_rng(11))
    result = QPSolver(max_iter=1, **SOLVER_VARIANTS[variant]).solve(problem)
    assert not result.success and result.status == "max_iterations"
    if variant == "osqp":
        assert "maximum iterations reached" in result.message
    full_lo, full_hi = problem.to_full(np.repeat(problem.lo[:, None], 3, 1)), problem.to_full(
        np.repeat(problem.hi[:, None], 3, 1))
    assert np.all(np.isfinite(result.u)) and np.all(result.u >= full_lo) and np.all(result.u <= full_hi)


def test_mpc_falls_back_when_the_qp_fails():
    model = _two_link()
    mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", backend="osqp", max_iter=1, **CL_OPTIONS)
    u = mpc.step(CL_X0, CL_GOAL)
    record = mpc.records[-1]
    assert record.status == "fallback" and "maximum iterations reached" in record.message
    np.testing.assert_allclose(u, mpc.goal_input(CL_GOAL))


def test_qp_is_registered_and_rejects_bad_options():
    assert SOLVERS["qp"] is QPSolver
    with pytest.raises(UnknownOptionError, match=r"unknown QP backend 'osq' \(did you mean 'osqp'\?\)"):
        QPSolver(backend="osq")
    with pytest.raises(ParameterError, match=r"eps_abs must be a finite number > 0, got -1"):
        QPSolver(eps_abs=-1)
    with pytest.raises(ParameterError, match=r"max_iter must be >= 1, got 0"):
        QPSolver(max_iter=0)
    with pytest.raises(ArgumentTypeError, match=r"warm_start must be a bool, got str 'yes'"):
        QPSolver(warm_start="yes")
    with pytest.raises(ArgumentTypeError, match=r"jit must be a bool or None, got int 1"):
        QPSolver(jit=1)
    with pytest.raises(ArgumentTypeError, match=r"unexpected keyword argument 'eps_ab' \(did you mean 'eps_abs'\?\)"):
        slmpc.MPC(_two_link(), solver="qp", eps_ab=1e-6)


def test_qp_needs_a_linear_problem():
    with pytest.raises(ArgumentTypeError, match=r"solver 'qp' needs a linearized model; linearization='none'"):
        slmpc.MPC(_two_link(), linearization="none", solver="qp", **CL_OPTIONS)
    problem = slmpc.MPC(_two_link(), linearization="none", **CL_OPTIONS).build_problem(CL_X0, CL_GOAL, np.zeros(2))
    with pytest.raises(ArgumentTypeError, match=r"needs a LinearProblem .* got NonlinearProblem"):
        QPSolver().solve(problem)


# ----------------------------------------------------------------------------------------
# the GA against the optimum
def test_ga_lands_within_a_few_percent_of_the_qp_and_never_below():
    problem = random_problem(np.random.default_rng(12), J=2, ns=2, nb=1, H=10, S=3)
    qp = QPSolver().solve(problem)
    gaps = []
    for seed in range(3):
        ga = GeneticSolver(population=200, generations=120, seed=seed).solve(problem)
        gaps.append(optimality_gap(problem, ga, qp))
    assert min(gaps) >= -1e-9
    assert max(gaps) < 0.03
    assert optimality_gap(problem, qp, qp) == 0.0


# ----------------------------------------------------------------------------------------
# closed loop
@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque", "taylor"])
def test_qp_mpc_drives_the_two_link_arm_to_the_goal(linearization):
    model = _two_link()
    mpc = slmpc.MPC(model, linearization=linearization, solver="qp", **CL_OPTIONS)
    result = slmpc.simulate(model, mpc, CL_X0, CL_GOAL, 4.0)
    assert not result.diverged
    assert result.final_position_error < 0.05
    assert all(s == "solved" for s in result.status)
    assert np.all(np.abs(result.u) <= np.pi + 1e-12)


def test_benchmark_script_runs_and_writes_json(tmp_path, monkeypatch):
    import json
    import os

    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):  # the script sets them; restore after
        monkeypatch.setenv(var, os.environ.get(var, "1"))
    from slmpc.bench import qp as bench

    out = tmp_path / "qp.json"
    report = bench.main(["--steps", "3", "--numpy-steps", "2", "--gap-samples", "1", "--output", str(out),
                         "--configs", "CT-QP batched", "FS-QP osqp"])
    saved = json.loads(out.read_text())
    assert saved["results"].keys() == {"CT-QP batched", "FS-QP osqp"}
    for r in saved["results"].values():
        assert r["steps"] == 3 and r["success_rate"] == 1.0 and r["solve_ms"]["median"] > 0
    assert saved["ga_gap"]["default (64 x 20)"]["min"] >= -1e-9
    assert report["horizon"] == 50 and report["segments"] == 10


class _Transcribed(QPSolver):
    """The QP solver under another type: :meth:`MPC.step` then builds the step's
    ``LinearProblem`` and calls :meth:`QPSolver.solve`, the path the direct one must equal."""


def _direct_and_transcribed(model, linearization, estimator=lambda: None, **options):
    direct = slmpc.MPC(model, linearization=linearization, solver="qp", estimator=estimator(), **options)
    transcribed = slmpc.MPC(model, linearization=linearization, solver="qp", estimator=estimator(), **options)
    transcribed.solver.__class__ = _Transcribed
    return direct, transcribed


def _closed_loop_states(model, ctrl, x0, goal, steps: int) -> list:
    """The plant's states along ``steps`` steps of ``ctrl`` from ``x0`` (dt 0.01)."""
    plant = slmpc.simulation.Plant(model, x0)
    states = []
    for _ in range(steps):
        states.append(plant.x.copy())
        plant.step(ctrl.step(plant.x, goal), 0.01)
    return states


def _assert_numpy_path_agrees(model, direct, options, states, goal):
    """The NumPy solver (``jit=False``) gives ``direct``'s commands on ``states``; returns
    that controller."""
    numpy = slmpc.MPC(model, linearization="coupled_torque", solver="qp", jit=False, **options)
    direct.reset()
    for x in states:
        np.testing.assert_allclose(numpy.step(x, goal), direct.step(x, goal), rtol=1e-7, atol=1e-7)
    return numpy


def _assert_same_steps(direct, transcribed, states, goal, measure=lambda x: x):
    """Both controllers on the same states: the same commands, plans, costs and records;
    returns how many steps took the direct path (``data.step_model`` left empty)."""
    took = 0
    for x in states:
        u_d, u_t = direct.step(measure(x), goal), transcribed.step(measure(x), goal)
        np.testing.assert_allclose(u_d, u_t, rtol=0, atol=1e-12)
        a, b = direct.records[-1], transcribed.records[-1]
        assert (a.status, a.message, a.iterations) == (b.status, b.message, b.iterations)
        np.testing.assert_allclose(a.cost, b.cost, rtol=1e-12)
        if a.disturbance is not None:
            np.testing.assert_allclose(a.disturbance, b.disturbance, rtol=0, atol=1e-12)
        r_d, r_t = direct.last_result, transcribed.last_result
        if r_t is not None and r_t.x_pred is not None:
            np.testing.assert_allclose(r_d.x_pred, r_t.x_pred, rtol=0, atol=1e-10)
            np.testing.assert_allclose(r_d.blocks, r_t.blocks, rtol=0, atol=1e-12)
            assert r_d.info["backend"] == r_t.info["backend"]
            assert ("coupling" in r_d.info) == ("coupling" in r_t.info)
            if "coupling" in r_t.info:  # the iterations: the same start, steps and costs
                c_d, c_t = r_d.info["coupling"], r_t.info["coupling"]
                assert c_d["start"] == c_t["start"] and c_d["iterations"] == c_t["iterations"]
                np.testing.assert_allclose(c_d["costs"], c_t["costs"], rtol=1e-12)
        took += direct.data.step_model is None
        assert transcribed.data.step_model is not None or transcribed.ocp.linearization == "taylor" \
            or a.status != "solved"
    return took


@pytest.mark.parametrize("linearization, iterations", [("coupled_torque", 0), ("coupled_torque", 2),
                                                       ("fixed_state", 0), ("taylor", 0)])
def test_direct_step_equals_the_transcribed_step_on_every_model(any_model, linearization, iterations):
    """``OCP.direct_step`` + ``QPSolver.solve_direct`` (no problem object) against
    ``transcribe`` + ``solve`` over a closed loop: the same commands and records, frozen
    and iterated Coupled Torque (the coupled problem's cooperative iterations) alike."""
    from .conftest import random_state

    model = any_model
    rng = np.random.default_rng(3)
    direct, transcribed = _direct_and_transcribed(model, linearization, dt=0.02, horizon=12, segments=4,
                                                  coupling_iterations=iterations)
    goal = random_state(model, rng, 0.3)
    plant = slmpc.simulation.Plant(model, random_state(model, rng, 0.3))
    states = []
    for _ in range(12):
        states.append(plant.x.copy())
        plant.step(transcribed.step(plant.x, goal), 0.02)
    transcribed.reset()
    took = _assert_same_steps(direct, transcribed, states, goal)
    compiled = direct.ocp._step_kernel(direct.data, states[-1], direct.goal_input(goal), None)[0] is not None
    assert took == (len(states) if compiled else 0)


def test_direct_step_equals_the_transcribed_step_offset_free_and_at_torque_level():
    """The 7-joint chain under the inner PD with the steady-state filter (the estimate and
    the target under it), and the torque-level chain whose bounds the plan meets."""
    from slmpc.estimation import KalmanEstimator

    arm = slmpc.robots.planar_chain(7, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    options = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * 7 + [1.0] * 7, R=0.01)
    direct, transcribed = _direct_and_transcribed(model, "coupled_torque",
                                                  lambda: KalmanEstimator(model, 0.01, gain="steady"), **options)
    x0, goal = np.r_[np.full(7, -0.3), np.zeros(7)], np.r_[np.full(7, 0.2), np.zeros(7)]
    plant = slmpc.simulation.Plant(model, x0, disturbance=lambda t, x: np.full(7, 0.3))
    states = []
    for _ in range(40):
        states.append(plant.x.copy())
        plant.step(transcribed.step(plant.x[:7], goal), 0.01)
    assert np.abs(transcribed.estimate.d).max() > 0.05  # the target moved with the estimate
    transcribed.reset()
    assert _assert_same_steps(direct, transcribed, states, goal, measure=lambda x: x[:7]) == len(states)

    direct, transcribed = _direct_and_transcribed(model, "coupled_torque", coupling_iterations=3, **options)
    plant = slmpc.simulation.Plant(model, x0)
    states = []
    for _ in range(30):
        states.append(plant.x.copy())
        plant.step(transcribed.step(plant.x, goal), 0.01)
    transcribed.reset()
    assert _assert_same_steps(direct, transcribed, states, goal) == len(states)

    for linearization in ("fixed_state", "taylor"):
        direct, transcribed = _direct_and_transcribed(arm, linearization, u_min=-20.0, u_max=20.0, **options)
        plant = slmpc.simulation.Plant(arm, x0)
        states = []
        for _ in range(30):
            states.append(plant.x.copy())
            plant.step(transcribed.step(plant.x, goal), 0.01)
        assert np.any(np.abs(np.array([r.u[0] for r in transcribed.records])) >= 20.0 - 1e-9)  # bounds active
        transcribed.reset()
        assert _assert_same_steps(direct, transcribed, states, goal) == len(states)


def test_direct_step_equals_the_transcribed_step_in_mass_coordinates():
    """Iterated Coupled Torque in the mass coordinates on the torque-driven chain, its
    bounds met: the direct step (coordinates from ``direct_step``) and the transcribed one
    (from the problem) give the same commands, plans and iterations, and the NumPy
    solver (``jit=False``: the oracle on the condensed Hessian) the same commands."""
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    options = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01, u_min=-60.0, u_max=60.0,
                   terminal="lqr", coupling_iterations=2, coupling_coordinates="mass")
    direct, transcribed = _direct_and_transcribed(arm, "coupled_torque", **options)
    x0, goal = arm.goal_state(np.full(n, -0.3)), arm.goal_state(np.full(n, 0.2))
    states = _closed_loop_states(arm, transcribed, x0, goal, 25)
    assert transcribed.last_result.info["coupling"]["coordinates"] == "mass"
    assert np.any(np.abs(np.array([r.u for r in transcribed.records])) >= 60.0 - 1e-9)  # bounds active
    transcribed.reset()
    assert _assert_same_steps(direct, transcribed, states, goal) == len(states)
    _assert_numpy_path_agrees(arm, direct, options, states[:8], goal)


def test_direct_step_is_not_taken_where_the_step_needs_its_problem():
    """Joint limits, another backend and the NumPy solver go through ``transcribe``; a
    Coupled-Torque estimator reads the block model it leaves out. The plain and the
    iterated step take the direct path."""
    from slmpc.estimation import CoupledTorqueKalman

    model = _two_link()
    direct = ({}, {"coupling_iterations": 2})
    for options in ({"limits": "soft", "q_max": [1.0, 1.0]}, {"backend": "osqp"}, {"jit": False},
                    {"estimator": CoupledTorqueKalman(model, CL_OPTIONS["dt"])}, *direct):
        mpc = slmpc.MPC(model, linearization="coupled_torque", solver="qp", **{**CL_OPTIONS, **options})
        mpc.step(CL_X0[:2] if "estimator" in options else CL_X0, CL_GOAL)
        assert mpc.records[-1].status == "solved", options
        assert (mpc.data.step_model is None) == (options in direct), options
