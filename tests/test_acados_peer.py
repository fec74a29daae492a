"""The acados SQP-RTI peer (slmpc.peers.acados_rti): its implicit residual is slmpc's
model, it reaches goals at the cost of the CasADi + IPOPT NMPC solved to tolerance (an
independent oracle), its generated code is cached, and the benchmark says "not
installed" instead of crashing when acados is missing."""

from __future__ import annotations

import numpy as np
import pytest

import slmpc
from slmpc.errors import ArgumentTypeError, MissingDependencyError, ParameterError, UnknownOptionError
from slmpc.peers import acados_rti
from slmpc.peers.acados_rti import AcadosRTI, acados_residual, chain_rnea

from .test_casadi_peer import ORACLE_MODELS

try:
    import casadi
except ImportError:  # the bench extra is optional
    casadi = None

try:
    acados_rti.import_acados()
    ACADOS_MISSING = None
except MissingDependencyError as exc:
    ACADOS_MISSING = str(exc)

needs_casadi = pytest.mark.skipif(casadi is None, reason="needs the bench extra (casadi)")
needs_acados = pytest.mark.skipif(ACADOS_MISSING is not None, reason=f"acados is not installed: {ACADOS_MISSING}")

R = slmpc.robots
N = 3
#: a short torque-level reach of a 3-joint chain: every joint from -0.3 to 0.2 rad
TASK = dict(dt=0.02, horizon=20, Q=[100.0] * N + [1.0] * N, R=0.01, Q_f=20 * np.diag([100.0] * N + [1.0] * N),
            u_min=-60.0, u_max=60.0)
DURATION = 1.5


def _chain():
    return R.planar_chain(N, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)


def _loop(model, controller):
    Q = np.diag(TASK["Q"])
    return slmpc.simulate(model, controller, model.goal_state(np.full(N, -0.3)), model.goal_state(np.full(N, 0.2)),
                          DURATION, Q=Q, R=TASK["R"] * np.eye(N))


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh code cache for this module: the first build generates, later ones load."""
    return tmp_path_factory.mktemp("acados-cache")


@pytest.fixture(scope="module")
def first(cache):
    """The first controller built into the fresh cache (it generates and compiles)."""
    return AcadosRTI(_chain(), cache_dir=cache, **TASK)


# -- the implicit dynamics -----------------------------------------------------------------
@needs_casadi
@pytest.mark.parametrize("name", sorted(n for n in ORACLE_MODELS if "no_gravity" not in n))
def test_residual_is_zero_at_the_models_dynamics_and_only_there(name):
    model = ORACLE_MODELS[name]()
    f_impl = acados_residual(model)
    rng = np.random.default_rng(7)
    lo = np.where(np.isfinite(model.u_min), model.u_min, -2.0)
    hi = np.where(np.isfinite(model.u_max), model.u_max, 2.0)
    for _ in range(5):
        x = rng.uniform(-1.5, 1.5, model.nx)
        u = rng.uniform(lo, hi)
        xdot = np.asarray(model.dynamics(x, u))
        r = np.asarray(f_impl(x, xdot, u)).ravel()
        assert np.abs(r).max() < 1e-9 * (1 + np.abs(xdot).max())
        wrong = xdot + 1e-3 * rng.standard_normal(model.nx)
        assert np.abs(np.asarray(f_impl(x, wrong, u))).max() > 1e-6


@needs_casadi
def test_rnea_is_the_closed_form_inverse_dynamics():
    """RNEA(q, qd, qdd) = D(q) qdd + C(q, qd) qd + g(q) with the chain's closed forms, and
    its Jacobian in qdd is the mass matrix."""
    chain = R.planar_chain(5, m=[1.0, 0.9, 0.8, 0.7, 0.6], l=[0.5, 0.4, 0.4, 0.3, 0.3], lc=[0.2, 0.25, 0.1, 0.15, 0.3],
                           inertia=[0.02, 0.01, 0.03, 0.01, 0.005])
    n = chain.n
    q, qd, qdd = (casadi.SX.sym(s, n) for s in ("q", "qd", "qdd"))
    tau = casadi.vertcat(*chain_rnea(casadi, chain, [q[i] for i in range(n)], [qd[i] for i in range(n)],
                                     [qdd[i] for i in range(n)]))
    f = casadi.Function("rnea", [q, qd, qdd], [tau, casadi.jacobian(tau, qdd)])
    rng = np.random.default_rng(3)
    for _ in range(5):
        qv, qdv, qddv = rng.uniform(-2, 2, (3, n))
        got, D = (np.asarray(v) for v in f(qv, qdv, qddv))
        want = chain.mass_matrix(qv) @ qddv + chain.coriolis_matrix(qv, qdv) @ qdv + chain.gravity(qv)
        np.testing.assert_allclose(got.ravel(), want, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(D, chain.mass_matrix(qv), rtol=1e-12, atol=1e-12)


@needs_casadi
def test_other_models_are_refused_by_name():
    with pytest.raises(ArgumentTypeError, match="PlanarChain arms and InnerPD.*got Counterexample"):
        acados_residual(R.counterexample())


# -- the controller --------------------------------------------------------------------------
@needs_acados
def test_reaches_the_goal_at_the_cost_of_the_nlp_solved_to_tolerance(first):
    """One RTI iteration per step against IPOPT to 1e-8 on the same problem (the input
    free at every step, as acados's): the closed loops' costs agree to 1 %."""
    from slmpc.peers import CasadiNMPC

    model = _chain()
    rti = _loop(model, first)
    nlp = _loop(model, CasadiNMPC(model, segments=None, tol=1e-8, **TASK))
    assert rti.final_position_error < 0.01
    assert nlp.final_position_error < 0.01
    assert set(rti.status) == {"completed"}
    assert rti.cost == pytest.approx(nlp.cost, rel=0.01)
    assert np.all(np.abs(rti.u) <= 60.0 + 1e-9)


@needs_acados
def test_a_second_build_loads_the_cached_solver(first, cache):
    lib = next(first.code_dir.glob("libacados_ocp_solver_*.so"))
    built = lib.stat().st_mtime_ns
    again = AcadosRTI(_chain(), cache_dir=cache, **TASK)
    assert first.generated and not again.generated
    assert again.code_dir == first.code_dir
    assert lib.stat().st_mtime_ns == built
    other = AcadosRTI(_chain(), cache_dir=cache, **{**TASK, "R": 0.02})
    assert other.generated and other.code_dir != first.code_dir


@needs_acados
def test_prepare_then_feedback_is_the_step(first, cache):
    """The phases called apart give the inputs of the full step, and each is timed."""
    model = _chain()
    x0, goal = model.goal_state(np.full(N, -0.3)), model.goal_state(np.full(N, 0.2))
    split = AcadosRTI(model, cache_dir=cache, **TASK)
    first.reset()
    x = x0.copy()
    for _ in range(10):
        u_full = first.step(x, goal)
        split.prepare(goal)
        u_split = split.feedback(x)
        np.testing.assert_array_equal(u_full, u_split)
        x = model.dynamics(x, u_full) * TASK["dt"] + x
    rec = split.records[-1]
    assert rec.linearize_time > 0 and rec.solve_time > 0
    timing = split.timings[-1]
    assert timing["prepare"] >= timing["prepare_time_tot"] > 0
    assert timing["feedback"] >= timing["feedback_time_tot"] > 0
    assert split.last_result.x_pred.shape == (TASK["horizon"] + 1, 2 * N)


@needs_acados
def test_bad_options_name_what_was_expected(cache):
    with pytest.raises(UnknownOptionError, match="qp_solver"):
        AcadosRTI(_chain(), qp_solver="QPOASES", cache_dir=cache)
    with pytest.raises(ParameterError, match="qp_warm_start must be 0, 1 or 2, got 3"):
        AcadosRTI(_chain(), qp_warm_start=3, cache_dir=cache)
    with pytest.raises(ParameterError, match="cond_horizon must be <= horizon \\(20\\), got 30"):
        AcadosRTI(_chain(), horizon=20, cond_horizon=30, cache_dir=cache)


# -- the benchmark without acados ----------------------------------------------------------
@needs_casadi
def test_the_benchmark_row_says_not_installed(monkeypatch):
    from slmpc.bench import peer

    def missing():
        raise MissingDependencyError("the acados peer needs acados, which is not installed (test)")

    monkeypatch.setattr(acados_rti, "import_acados", missing)
    model, x0, x_goal, Q, R_ = peer.task("chain")
    plan = [p for p in peer.controllers(model, Q, R_, spec=peer.TASKS["chain"]()) if p[0] in (peer.PEER,
                                                                                            peer.PEER_ACADOS)]
    rows = [peer.run_one(*p, model, x0, x_goal, Q, R_, 0.02, dt=0.01) for p in plan]
    peer.compare(rows)
    result = {"task": {"name": "chain", "horizon": 50, "segments": 10, "dt": 0.01, "steps": 2}, "machine": {},
              "rows": rows}
    cols, cells = peer.table_rows(result)
    acados_row = next(c for c in cells if c[0] == peer.PEER_ACADOS)
    assert acados_row[1] == "not installed"
    assert len(acados_row) == len(cols)
    assert "speedup_vs_acados_median" not in rows[0]
