"""DAQP, PIQP and ProxQP on box QPs (slmpc.solvers._dense_backends), QPSolver's
``"daqp"`` backend and its OSQP fallbacks, the step-QP benchmark's certified optimum,
and the flop counts of the condensed step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

import slmpc
from slmpc.analysis.qp_flops import box_qp_solve_flops, condensing_flops
from slmpc.errors import MissingDependencyError, ParameterError
from slmpc.solvers import _dense_backends as dense
from slmpc.solvers.base import SolveResult
from slmpc.solvers.qp import QPSolver

from .test_qp import CL_GOAL, CL_OPTIONS, CL_X0, _two_link, random_problem

BACKENDS = sorted(dense.DENSE_BACKENDS)
#: how close each backend's cost comes to the optimum (active set: rounding;
#: interior point and augmented Lagrangian: their tolerances)
COST_RTOL = {"daqp": 1e-12, "piqp": 1e-7, "proxqp": 1e-7}
EPS = {"daqp": (1e-9, 1e-10), "piqp": (1e-9, 1e-10), "proxqp": (1e-9, 0.0)}


def backend(name, **kwargs):
    pytest.importorskip(dense.DENSE_BACKENDS[name].package)
    return dense.DENSE_BACKENDS[name](*EPS[name], 1000, **kwargs)


def random_box_qps(rng, J=3, n=8, unbounded=()):
    """``J`` strictly convex box QPs with some bounds active at the optimum; the
    variables in ``unbounded`` get infinite bounds."""
    M = rng.standard_normal((J, n, n))
    P = M @ M.transpose(0, 2, 1) + 0.5 * np.eye(n)
    q = 3.0 * rng.standard_normal((J, n))
    lo = -0.5 - rng.random((J, n))
    hi = 0.5 + rng.random((J, n))
    lo[:, list(unbounded)], hi[:, list(unbounded)] = -np.inf, np.inf
    return P, q, lo, hi


def scipy_box_qp(P, q, lo, hi):
    """Each block by L-BFGS-B (an independent method), to rounding-level tolerances."""
    out = []
    for Pj, qj, lj, hj in zip(P, q, lo, hi):
        res = minimize(lambda z: 0.5 * z @ Pj @ z + qj @ z, np.clip(np.zeros_like(qj), lj, hj),
                       jac=lambda z: Pj @ z + qj, method="L-BFGS-B",
                       bounds=[(None if np.isinf(a) else a, None if np.isinf(b) else b) for a, b in zip(lj, hj)],
                       options={"ftol": 1e-15, "gtol": 1e-11, "maxiter": 10000})
        out.append(res.x)
    return np.array(out)


def cost(P, q, z):
    return 0.5 * np.einsum("jn,jnm,jm->j", z, P, z) + np.einsum("jn,jn->j", q, z)


# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", BACKENDS)
def test_backend_matches_scipy_on_random_box_qps(name):
    rng = np.random.default_rng(0)
    P, q, lo, hi = random_box_qps(rng, unbounded=(1,))
    out = backend(name).solve(P, q, lo, hi)
    assert np.all(out.codes == 0) and np.all(out.iterations >= 1)
    z = np.clip(out.z, lo, hi)
    reference = scipy_box_qp(P, q, lo, hi)
    assert np.any(np.isclose(reference, lo) | np.isclose(reference, hi))  # some bounds are active
    np.testing.assert_allclose(cost(P, q, z), cost(P, q, reference), rtol=COST_RTOL[name], atol=1e-9)
    np.testing.assert_allclose(z, reference, atol=1e-4)
    assert np.all(out.residual <= 1e-4) and all(isinstance(s, str) for s in out.raw)


@pytest.mark.parametrize("name", BACKENDS)
def test_updated_workspace_solves_the_new_data(name):
    rng = np.random.default_rng(1)
    solver = backend(name)
    first = random_box_qps(rng)
    second = random_box_qps(rng)
    solver.solve(*first)
    again = solver.solve(*second)
    fresh = backend(name).solve(*second)
    P, q, lo, hi = second
    np.testing.assert_allclose(cost(P, q, np.clip(again.z, lo, hi)), cost(P, q, np.clip(fresh.z, lo, hi)),
                               rtol=COST_RTOL[name], atol=1e-9)


def test_daqp_hot_start_takes_fewer_iterations_on_a_nearby_problem():
    rng = np.random.default_rng(2)
    P, q, lo, hi = random_box_qps(rng, J=1, n=30)
    nearby = q + 1e-3 * rng.standard_normal(q.shape)
    hot = backend("daqp")
    hot.solve(P, q, lo, hi)
    warm = hot.solve(P, nearby, lo, hi)
    cold = backend("daqp").solve(P, nearby, lo, hi)
    cold_again = backend("daqp")
    cold_again.solve(P, q, lo, hi)
    told_cold = cold_again.solve(P, nearby, lo, hi, cold=True)
    assert warm.iterations[0] < min(cold.iterations[0], told_cold.iterations[0])
    np.testing.assert_allclose(warm.z, cold.z, atol=1e-10)


@pytest.mark.parametrize("name", BACKENDS)
def test_non_finite_data_fail_the_block_and_the_next_solve_recovers(name):
    rng = np.random.default_rng(3)
    P, q, lo, hi = random_box_qps(rng, J=2)
    solver = backend(name)
    solver.solve(P, q, lo, hi)
    bad = P.copy()
    bad[1, 2, 3] = bad[1, 3, 2] = np.nan  # DAQP takes this without complaint
    out = solver.solve(bad, q, lo, hi)
    assert out.codes[0] == dense.SOLVED and out.codes[1] != dense.SOLVED and np.isinf(out.residual[1])
    if name == "daqp":  # DAQP calls it optimal: the residual tells
        assert out.codes[1] == dense.FAILED and "non-finite" in out.raw[1]
    good = solver.solve(P, q, lo, hi)
    assert np.all(good.codes == 0)
    np.testing.assert_allclose(good.z[1], backend(name).solve(P, q, lo, hi).z[1], atol=1e-6)


def test_daqp_iteration_limit_is_a_status():
    rng = np.random.default_rng(4)
    P, q, lo, hi = random_box_qps(rng, J=1, n=30)
    pytest.importorskip("daqp")
    out = dense.DAQPBox(1e-9, 0.0, 1).solve(P, q, lo, hi)
    assert out.codes[0] == dense.MAX_ITERATIONS and "iteration limit" in out.raw[0]


def test_daqp_refusing_an_indefinite_hessian_is_a_failure_not_the_old_answer():
    rng = np.random.default_rng(5)
    P, q, lo, hi = random_box_qps(rng, J=1)
    solver = backend("daqp")
    solver.solve(P, q, lo, hi)
    out = solver.solve(-P, q, lo, hi)  # DAQP keeps the old QP when it refuses
    assert out.codes[0] == dense.FAILED and "refused" in out.raw[0]


def test_projected_residual_is_zero_at_the_optimum_and_inf_for_nan():
    rng = np.random.default_rng(6)
    P, q, lo, hi = random_box_qps(rng)
    z = scipy_box_qp(P, q, lo, hi)
    z = np.where(np.isclose(z, lo, atol=1e-9), lo, np.where(np.isclose(z, hi, atol=1e-9), hi, z))
    assert np.all(dense.projected_residual(P, q, lo, hi, z) < 1e-6)
    moved = z.copy()
    moved[:, 0] += 0.1
    assert np.all(dense.projected_residual(P, q, lo, hi, moved) > 1e-3)
    moved[1, 4] = np.nan
    assert np.isinf(dense.projected_residual(P, q, lo, hi, moved)[1])


def test_missing_package_names_the_extra(monkeypatch):
    import importlib

    real = importlib.import_module

    def no_daqp(name, *args):
        if name == "daqp":
            raise ImportError("No module named 'daqp'")
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", no_daqp)
    with pytest.raises(MissingDependencyError, match=r"the 'daqp' QP backend needs the 'daqp' package.*pip install"):
        dense.DAQPBox(1e-9, 0.0, 10)


# ----------------------------------------------------------------------------------------
# QPSolver(backend="daqp") and the fallbacks
daqp_missing = pytest.mark.skipif(__import__("importlib").util.find_spec("daqp") is None, reason="daqp not installed")


@daqp_missing
@pytest.mark.parametrize("pad", [False, True])
@pytest.mark.parametrize("jit", [None, False])
def test_daqp_backend_equals_batched_polished_osqp_and_scipy(pad, jit):
    problem = random_problem(np.random.default_rng(20), J=3, ns=3, nb=2, H=10, S=4, pad=pad)
    result = QPSolver(backend="daqp", jit=jit).solve(problem)
    assert result.success and result.status == "solved" and result.info["backend"] == "daqp", result.message
    assert "DAQP" in result.message and result.info["residual"] < 1e-8
    exact = QPSolver(backend="batched", jit=False).solve(problem)
    polished = QPSolver(backend="osqp", polish=True).solve(problem)
    np.testing.assert_allclose(result.blocks, exact.blocks, atol=1e-9)
    np.testing.assert_allclose(result.blocks, polished.blocks, atol=1e-7)
    np.testing.assert_allclose(result.info["block_costs"], exact.info["block_costs"], rtol=1e-10)
    lo, hi = problem.lo[:, None, :], problem.hi[:, None, :]
    assert np.any(np.isclose(result.blocks, lo) | np.isclose(result.blocks, hi))  # active bounds
    # scipy on the rolled-out cost (independent of condensing)
    shape = result.blocks.shape
    bounds = list(zip(np.broadcast_to(lo, shape).ravel(), np.broadcast_to(hi, shape).ravel()))
    ref = minimize(lambda z: problem.evaluate(z.reshape(shape)[:, None]).sum(), np.clip(np.zeros(result.blocks.size),
                   *np.array(bounds).T), method="L-BFGS-B", bounds=bounds,
                   options=dict(ftol=1e-15, gtol=1e-10, maxiter=5000))
    assert result.cost <= ref.fun * (1 + 1e-9)
    np.testing.assert_allclose(result.cost, ref.fun, rtol=1e-6)


@daqp_missing
@pytest.mark.parametrize("linearization", ["fixed_state", "coupled_torque"])
def test_daqp_backend_on_real_step_problems_matches_batched(linearization):
    from slmpc.bench import qp_backends

    qps = qp_backends.sample(qp_backends.TASKS["two_link"], linearization, steps=40)
    daqp, batched = QPSolver(backend="daqp"), QPSolver(backend="batched")
    active = 0
    for qp in qps:
        a, b = daqp.solve(qp.problem, warm=qp.warm), batched.solve(qp.problem, warm=qp.warm)
        assert a.success and b.success
        np.testing.assert_allclose(a.blocks, b.blocks, atol=1e-8)
        np.testing.assert_allclose(a.cost, b.cost, rtol=1e-10)
        lo, hi = qp.problem.lo[:, None], qp.problem.hi[:, None]
        active += int(np.any(np.isclose(a.blocks, lo) | np.isclose(a.blocks, hi)))
    assert active > 0  # the command box is reached on some steps


@daqp_missing
def test_daqp_closed_loop_reaches_the_goal_and_hot_starts():
    totals = {}
    for warm in (True, False):
        model = _two_link()
        mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", backend="daqp", warm_start=warm, **CL_OPTIONS)
        x = slmpc.simulate(model, mpc, CL_X0, CL_GOAL, 1.5).x[-1]
        assert all(r.status == "solved" for r in mpc.records)
        assert np.abs(x[:2] - CL_GOAL[:2]).max() < 0.05
        totals[warm] = sum(r.iterations for r in mpc.records)
    assert totals[True] < totals[False]


@daqp_missing
def test_a_failed_daqp_block_falls_back_to_osqp(monkeypatch):
    problem = random_problem(np.random.default_rng(21), J=2)
    solver = QPSolver(backend="daqp")
    solver.solve(problem)  # sets the workspace up

    def refuse(*args):
        raise RuntimeError("refused")

    monkeypatch.setattr(solver._daqp, "_solve_block", refuse)
    result = solver.solve(problem)
    exact = QPSolver(backend="batched").solve(problem)
    assert result.success and result.info["fallback"] == "osqp"
    assert result.message.startswith("DAQP failed in block(s) [0, 1] (RuntimeError: refused); OSQP: solved")
    np.testing.assert_allclose(result.info["block_costs"], exact.info["block_costs"], rtol=1e-6)


@daqp_missing
def test_daqp_failures_are_statuses_with_a_finite_input_inside_the_bounds():
    problem = random_problem(np.random.default_rng(22))
    limited = QPSolver(backend="daqp", max_iter=1).solve(problem)  # DAQP, then OSQP, out of iterations
    assert not limited.success and limited.status == "max_iterations" and "iteration limit" in limited.message
    bad = dataclasses.replace(problem, model=dataclasses.replace(problem.model, Ad=problem.model.Ad * np.nan))
    failed = QPSolver(backend="daqp").solve(bad)
    assert not failed.success and failed.status == "solver_failed" and "non-finite" in failed.message
    for result in (limited, failed):
        assert np.all(np.isfinite(result.u))
        U = problem.to_blocks(result.u)
        assert np.all(U >= problem.lo[:, None] - 1e-12) and np.all(U <= problem.hi[:, None] + 1e-12)


def test_auto_runs_batched_on_one_block_and_falls_back_to_osqp(monkeypatch):
    one = random_problem(np.random.default_rng(23), J=1)
    solver = QPSolver()
    assert solver.backend_for(one) == "batched" and solver.solve(one).info["backend"] == "batched"

    def fail(self, problem, z0, t0):
        return SolveResult(u=np.zeros((problem.segments, problem.nu)), cost=float("nan"), status="max_iterations",
                           message="projected Newton: max_iterations", info={"backend": "batched"})

    monkeypatch.setattr(QPSolver, "_solve_jit", fail)
    result = QPSolver().solve(one)
    reference = QPSolver(backend="osqp").solve(one)
    assert result.success and result.info["fallback"] == "osqp" and result.info["backend"] == "osqp"
    assert result.message.startswith("batched: max_iterations (projected Newton: max_iterations); OSQP: solved")
    np.testing.assert_allclose(result.u, reference.u)


def test_daqp_backend_without_daqp_names_the_extra(monkeypatch):
    import importlib

    real = importlib.import_module
    monkeypatch.setattr(importlib, "import_module",
                        lambda name, *a: (_ for _ in ()).throw(ImportError("no daqp")) if name == "daqp"
                        else real(name, *a))
    with pytest.raises(MissingDependencyError, match=r'QPSolver\(backend="daqp"\) needs the \'daqp\' package'):
        QPSolver(backend="daqp")


# ----------------------------------------------------------------------------------------
def test_certified_optimum_matches_scipy_with_a_rounding_level_certificate():
    from slmpc.bench.qp_backends import certified_optimum

    P, q, lo, hi = random_box_qps(np.random.default_rng(7), J=4, n=10, unbounded=(0,))
    z, kkt = certified_optimum(P, q, lo, hi)
    assert kkt < 1e-12
    np.testing.assert_allclose(z, scipy_box_qp(P, q, lo, hi), atol=1e-5)
    assert np.all(cost(P, q, z) <= cost(P, q, scipy_box_qp(P, q, lo, hi)) + 1e-12)


def test_benchmark_measures_every_peer_on_a_short_closed_loop():
    pytest.importorskip("daqp"), pytest.importorskip("piqp"), pytest.importorskip("proxsuite")
    from slmpc.bench import qp_backends

    qps = qp_backends.sample(qp_backends.TASKS["two_link"], "coupled_torque", steps=6)
    assert len(qps) == 6 and qps[0].warm is None and all(qp.warm is not None for qp in qps[1:])
    out = qp_backends.measure_class(qps, passes=1)
    assert out["blocks"] == 2 and out["variables"] == 10 and out["reference_kkt"] < 1e-12
    assert set(out["peers"]) == set(qp_backends.PEERS) and out["fastest"] in qp_backends.PEERS
    for name in ("batched", "daqp"):  # the exact ones
        r = out["peers"][name]
        assert r["correct"] and r["solved"] == 6 and r["max_gap"] < 1e-10 and r["gflops"] > 0
    assert out["flops"]["median"] > 0 and out["qpsolver_us"]["batched"]["median"] > 0


# ----------------------------------------------------------------------------------------
def kernel_loop_flops(problem) -> int:
    """Flops of the backward condensing kernel counted by walking its loops (dense)."""
    from slmpc.problem import segment_of_step

    J, ns, nb = problem.model.Bd.shape
    H, S = problem.horizon, problem.segments
    m = ns + nb
    lengths = np.bincount(segment_of_step(H, S), minlength=S)
    total = 0
    for _ in range(J):
        flops = 0
        for _i in range(int(lengths.max())):  # _segment_powers
            flops += ns * ns * m * 2  # Q Phi_i
            for _a in range(ns):
                for r in range(m):
                    flops += 2 * (m - r)  # M_{i+1}[r, r:]
            flops += ns * ns * m * 2 + ns * nb  # Phi_{i+1}
            flops += ns * 2 * ns  # d_{i+1}
        fixed = problem.x_refs.shape[1] == 1 and problem.u_refs.shape[1] == 1
        last = -1
        for L in lengths:  # forward
            if not (fixed and L == last):  # under a fixed goal, once per run of equal lengths
                flops += 2 * nb * nb  # L R
                for _k in range(int(L)):
                    flops += ns  # e
                    flops += m * (2 * ns + 1)  # lin
                    flops += ns * (2 * ns + 2)  # e' Q e
                    flops += nb * (2 * nb + 3)  # R u_ref, lin, const
            last = L
            flops += 1  # the segment's constant into the total
            flops += m * 2 * ns  # My t + lin
            flops += 3 * ns  # t'(My t + 2 lin)
            flops += ns * 2 * ns  # f_{s+1}
        flops += ns + ns * (2 * ns + 2)  # terminal e, rho, const
        for _s in range(S):  # backward
            flops += ns * ns * m * 2  # V [Phi_x, Gamma]
            flops += nb * ns * m * 2  # K and the diagonal block
            flops += nb * nb  # the diagonal block's entries
            flops += nb * (2 * ns + 1)  # q
            flops += ns * 2 * ns  # rho
            flops += ns * ns * ns * 2  # V
            flops += 2 * (ns * (ns - 1) // 2)  # symmetrized
        uniform = bool(np.all(lengths == lengths[0]))
        if uniform:
            flops += max(S - 2, 0) * ns * ns * nb * 2  # Phi_x^k Gamma
        for i in range(1, S):
            for j in range(i - 1, -1, -1):
                flops += nb * nb * (2 * ns + 1)  # the block (i, j)
                if not uniform and j > 0:
                    flops += nb * ns * ns * 2  # Y Phi_x
        total += flops
    return total


@pytest.mark.parametrize("shape", [dict(J=1, ns=4, nb=2, H=9, S=3), dict(J=3, ns=2, nb=1, H=12, S=4),
                                   dict(J=1, ns=3, nb=2, H=11, S=4)])
def test_condensing_flops_match_a_count_of_the_kernel_loops(shape):
    problem = random_problem(np.random.default_rng(8), **shape)
    assert condensing_flops(problem) == kernel_loop_flops(problem)


def test_solve_flops_count_cholesky_and_two_triangular_solves():
    # m = 2: sqrt; divide; multiply, subtract, sqrt (5); forward and back 4 + 4; q_F + P_FB z_B: 2 * 2 * 1
    assert box_qp_solve_flops(3, 2) == 5 + 8 + 4
    assert box_qp_solve_flops(4, 0) == 0
    assert box_qp_solve_flops(1, 1) == 1 + 2
    with pytest.raises(ParameterError, match=r"free must be between 0 and n = 3, got 4"):
        box_qp_solve_flops(3, 4)
