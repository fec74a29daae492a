"""The CasADi + IPOPT peer (slmpc.peers.casadi_nmpc): its model is slmpc's model, its
cost is slmpc's cost, it reaches goals, and a failed solve falls back to a finite input."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import slmpc
from slmpc.errors import ArgumentTypeError, ParameterError, UnknownOptionError
from slmpc.peers.casadi_nmpc import CasadiNMPC, casadi_dynamics, import_casadi
from slmpc.solvers import NonlinearProblem

try:
    import casadi
except ImportError:  # the bench extra is optional; only the missing-package test runs
    casadi = None

pytestmark = pytest.mark.skipif(casadi is None, reason="needs the bench extra (casadi)")

R = slmpc.robots

ORACLE_MODELS = {
    "inner_pd_chain7": lambda: R.inner_pd(R.planar_chain(7), kp=5.0, kd=1.0),
    "inner_pd_two_link": lambda: R.inner_pd(R.two_link(m=[1.2, 0.8], l=[1.0, 0.7], lc=[0.45, 0.3],
                                                        inertia=[0.1, 0.04]), kp=[6.0, 3.0], kd=[1.0, 0.5]),
    "inner_pd_chain4_clipped": lambda: R.inner_pd(R.planar_chain(4, tau_max=[30.0, 20.0, 8.0, 2.0]),
                                                  kp=[8, 6, 4, 2], kd=1.0),
    "inner_pd_no_gravity_comp": lambda: R.inner_pd(R.planar_chain(3), kp=5.0, kd=1.0,
                                                   gravity_compensation=False),
    "inner_pd_gravity_mismatch": lambda: R.inner_pd(R.planar_chain(3, m=[1.0, 0.8, 0.5]), kp=5.0, kd=1.0,
                                                    gravity_compensation=R.planar_chain(3, m=1.1)),
    "planar_chain5_torque": lambda: R.planar_chain(5, m=[1.0, 0.9, 0.8, 0.7, 0.6], l=[0.5, 0.4, 0.4, 0.3, 0.3],
                                                   friction=[0.1, 0.2, 0.1, 0.05, 0.0]),
    "two_link_torque": lambda: R.two_link(),
    "one_link_torque": lambda: R.one_link(m=2.0, l=0.5),
}


@pytest.mark.parametrize("name", sorted(ORACLE_MODELS))
def test_casadi_dynamics_equal_slmpc_dynamics(name):
    # the oracle: CasADi's symbolic f(x, u) is slmpc's model.dynamics, to 1e-10
    model = ORACLE_MODELS[name]()
    f = casadi_dynamics(model)
    rng = np.random.default_rng(7)
    for _ in range(25):
        x = rng.standard_normal(model.nx) * np.r_[np.full(model.nx // 2, 1.5), np.full(model.nx // 2, 2.0)]
        u = rng.uniform(-3.0, 3.0, model.nu) if isinstance(model, slmpc.models.InnerPD) \
            else rng.uniform(-20.0, 20.0, model.nu)
        mine = np.asarray(f(x, u), dtype=float).ravel()
        ref = model.dynamics(x, u)
        np.testing.assert_allclose(mine, ref, rtol=1e-10, atol=1e-10)


def test_clipped_torque_is_exercised():
    # the clipped model's oracle above is only meaningful if some torques saturate
    model = ORACLE_MODELS["inner_pd_chain4_clipped"]()
    rng = np.random.default_rng(7)
    x, u = rng.standard_normal(model.nx) * 1.5, rng.uniform(-3.0, 3.0, model.nu)
    raw = model.kp * (u - x[:4]) - model.kd * x[4:] + model.arm.gravity(x[:4])
    assert np.any(np.abs(raw) > model.arm.u_max)


def test_unsupported_model_needs_dynamics():
    model = R.counterexample()
    with pytest.raises(ArgumentTypeError, match="pass dynamics=callable"):
        casadi_dynamics(model)
    M = np.array([[3.0, -1.0], [9.0, -4.0]])
    f = casadi_dynamics(model, dynamics=lambda x, u: casadi.mtimes(casadi.DM(M), x) * u[0])
    x, u = np.array([0.3, -0.2]), np.array([0.7])
    np.testing.assert_allclose(np.asarray(f(x, u)).ravel(), model.dynamics(x, u), rtol=1e-12, atol=1e-14)
    with pytest.raises(ParameterError, match="disagree with Counterexample.dynamics"):
        CasadiNMPC(model, horizon=5, dynamics=lambda x, u: casadi.mtimes(casadi.DM(M), x) * u[0] + 1.0)
    with pytest.raises(ParameterError, match=r"has shape \(3, 1\), expected \(2, 1\)"):
        casadi_dynamics(model, dynamics=lambda x, u: casadi.vertcat(x, u))


class _OddChain(slmpc.models.rigid.PlanarChain):
    """A chain whose gravity is not the closed form the CasADi model writes."""

    def gravity(self, q):
        return 1.5 * super().gravity(q)


def test_unidentified_gravity_or_dynamics_are_refused():
    model = R.inner_pd(R.planar_chain(3), kp=5.0, kd=1.0, gravity_compensation=_OddChain(3))
    with pytest.raises(ArgumentTypeError, match="gravity model must be a PlanarChain's gravity or none"):
        casadi_dynamics(model)
    with pytest.raises(ParameterError, match="disagree with _OddChain.dynamics"):
        CasadiNMPC(_OddChain(2), horizon=5)


def _two_link():
    return R.inner_pd(R.two_link(), kp=5.0, kd=1.0)


def test_cost_and_prediction_are_slmpc_problem():
    # IPOPT's objective and predicted states are slmpc's NonlinearProblem (RK4, same
    # segments and cost) evaluated at the plan IPOPT returns: same NLP, written twice
    model = _two_link()
    Q, Rw, Qf = np.diag([10.0, 8.0, 1.0, 0.5]), np.diag([0.2, 0.1]), np.diag([20.0, 20.0, 2.0, 2.0])
    H, S, dt = 12, 4, 0.05
    ctrl = CasadiNMPC(model, dt=dt, horizon=H, Q=Q, R=Rw, Q_f=Qf, segments=S, u_min=-1.0, u_max=1.5)
    x = np.array([0.1, -0.2, 0.3, 0.0])
    x_goal = np.array([0.9, 0.4, 0.0, 0.0])
    ctrl.step(x, x_goal)
    res = ctrl.last_result
    assert res.success and res.status == "solved"
    assert res.u.shape == (S, 2) and np.all(res.u >= -1.0) and np.all(res.u <= 1.5)
    assert np.any(np.isclose(res.u, 1.5, atol=1e-6)) or np.any(np.isclose(res.u, -1.0, atol=1e-6))  # a bound binds
    u_goal = model.equilibrium_input(x_goal)
    prob = NonlinearProblem(model, dt, "rk4", x, x_goal, u_goal[None], Q, Rw, Qf, np.full((1, 2), -1.0),
                            np.full((1, 2), 1.5), H, S, 4, 2)
    cost, X = prob.predict(res.u[None])
    assert cost == pytest.approx(res.cost, rel=1e-7)
    np.testing.assert_allclose(res.x_pred, X, atol=1e-7)
    # and it is a minimum: random feasible plans and small perturbations all cost more
    rng = np.random.default_rng(3)
    others = np.clip(res.u[None] + 0.05 * rng.standard_normal((200, S, 2)), -1.0, 1.5)
    others = np.concatenate([others, rng.uniform(-1.0, 1.5, (200, S, 2))])
    assert np.all(prob.evaluate(others[None])[0] >= res.cost - 1e-7)


def test_reaches_goal_on_two_link_and_beats_pd():
    model = _two_link()
    x0, x_goal = np.zeros(4), np.array([0.8, -0.5, 0.0, 0.0])
    Q, Rw = np.diag([10.0, 10.0, 1.0, 1.0]), 0.1 * np.eye(2)
    ctrl = CasadiNMPC(model, dt=0.05, horizon=20, Q=Q, R=Rw, segments=5)
    res = slmpc.simulate(model, ctrl, x0, x_goal, 3.0, Q=Q, R=Rw)
    assert res.final_position_error < 0.02
    assert all(s in ("solved", "acceptable") for s in res.status)
    assert all(r.iterations > 0 and r.solve_time > 0 for r in ctrl.records)
    pd = slmpc.simulate(model, slmpc.Setpoint(model, dt=0.05), x0, x_goal, 3.0, Q=Q, R=Rw)
    assert res.cost < 0.9 * pd.cost
    # the warm start shifts the plan by one prediction step
    assert np.allclose(ctrl._shift_u.sum(axis=1), 1.0)
    steps = np.array([r.iterations for r in ctrl.records])
    assert np.median(steps[1:]) <= steps[0]


def test_free_input_every_step():
    model = _two_link()
    ctrl = CasadiNMPC(model, dt=0.05, horizon=10, Q=np.diag([10.0, 10.0, 1.0, 1.0]), R=0.1)
    assert ctrl.segments == 10
    u = ctrl.step(np.zeros(4), np.array([0.5, 0.2, 0.0, 0.0]))
    assert ctrl.last_result.u.shape == (10, 2) and np.all(np.isfinite(u))
    # the shift of a free plan is a pure shift with the last input repeated
    expect = np.eye(10, k=1)
    expect[-1, -1] = 1.0
    np.testing.assert_array_equal(ctrl._shift_u, expect)
    # the next step starts from the solution shifted by one step, at the measured state
    X, U = ctrl.last_result.x_pred, ctrl.last_result.u
    x_new = X[1] + 0.01
    w0, lam_x0, lam_g0 = ctrl._initial_guess(x_new, np.zeros(2))
    Xw, Uw = w0[: 11 * 4].reshape(11, 4), w0[11 * 4:].reshape(10, 2)
    np.testing.assert_array_equal(Xw[0], x_new)
    np.testing.assert_allclose(Xw[1:], np.vstack([X[2:], X[-1:]]), atol=1e-12)
    np.testing.assert_allclose(Uw, np.vstack([U[1:], U[-1:]]), atol=1e-7)  # U clipped by <= 1e-8
    lam_g = ctrl._warm["lam_g"].reshape(11, 4)
    np.testing.assert_array_equal(lam_g0.reshape(11, 4), np.vstack([lam_g[1:], lam_g[-1:]]))
    assert lam_x0.shape == (11 * 4 + 10 * 2,) and np.all(lam_x0[: 11 * 4] == 0)


@pytest.mark.parametrize("limit", [{"max_iter": 1}, {"max_cpu_time": 1e-9}])
def test_failure_falls_back_to_finite_held_input(limit):
    model = _two_link()
    x_goal = np.array([1.0, -0.5, 0.0, 0.0])
    ctrl = CasadiNMPC(model, dt=0.05, horizon=15, segments=5, Q=np.diag([10.0, 10.0, 1.0, 1.0]), R=0.1,
                      warm_start_duals=False, **limit)
    u0 = ctrl.step(np.zeros(4), x_goal)
    rec = ctrl.records[-1]
    assert rec.status == "fallback" and not rec.success
    want = "max_iterations" if "max_iter" in limit else "time_limit"
    assert want in rec.message
    np.testing.assert_allclose(u0, model.equilibrium_input(x_goal))  # nothing held yet: the goal's input
    u1 = ctrl.step(np.array([0.05, 0.0, 0.1, 0.0]), x_goal)
    assert ctrl.records[-1].status == "fallback"
    np.testing.assert_array_equal(u1, u0)  # held
    assert np.all(np.isfinite(u1))


def test_bad_arguments():
    model = _two_link()
    with pytest.raises(ParameterError, match=r"segments must be <= horizon \(5\), got 6"):
        CasadiNMPC(model, horizon=5, segments=6)
    with pytest.raises(UnknownOptionError, match="did you mean 'exact'"):
        CasadiNMPC(model, horizon=5, hessian="exakt")
    with pytest.raises(ArgumentTypeError, match="ipopt_options must be a dict"):
        CasadiNMPC(model, horizon=5, ipopt_options=[("tol", 1.0)])
    with pytest.raises(ArgumentTypeError, match="model must be an slmpc Model"):
        CasadiNMPC("two_link")
    ctrl = CasadiNMPC(model, horizon=5)
    with pytest.raises(slmpc.ShapeError, match=r"x has shape \(3,\), expected \(4,\)"):
        ctrl.step(np.zeros(3), np.zeros(4))


@pytest.mark.skipif(False, reason="runs with or without casadi")
def test_missing_casadi_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "casadi", None)  # makes `import casadi` raise ImportError
    with pytest.raises(ImportError, match=r"pip install '\.\[bench\]'"):
        import_casadi()


def test_bench_peer_runs_and_writes_json(tmp_path, monkeypatch):
    # a smoke run of benchmarks/bench_peer.py on a shrunken problem (no timing asserts)
    import io
    import json

    from rich.console import Console

    from slmpc.bench import peer as bench

    for name, value in {"HORIZON": 6, "SEGMENTS": 3, "POPULATION": 8, "GENERATIONS": 2, "WARMUP_STEPS": 1}.items():
        monkeypatch.setattr(bench, name, value)
    out = tmp_path / "peer.json"
    printed = io.StringIO()
    result = bench.run(duration=3 * bench.DT, out=out, progress=False, jit=False, rounds=2,
                       console=Console(file=printed, width=200))
    saved = json.loads(out.read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"]))
    labels = [r["label"] for r in saved["rows"]]
    assert labels[0] == "PD alone" and labels[-1] == bench.PEER
    assert {"FS-GA", "CT-GA", "Taylor-GA"} <= set(labels)
    peer = saved["rows"][-1]
    assert peer["speedup_median"] == pytest.approx(1.0) and peer["cost_ratio"] == pytest.approx(1.0)
    for r in saved["rows"]:
        assert r["steps"] == 3 and np.isfinite(r["cost"]) and r["step_ms"]["median"] > 0
        assert r["cost_ratio"] == pytest.approx(r["cost"] / peer["cost"])
        # every closed loop this short is fast: each controller ran in both rounds, the
        # same closed loop (seeded), its statistics over both
        assert r["rounds"] == 2 and len(r["step_ms_rounds"]) == 2 and not any(k.startswith("_") for k in r)
        assert r["cost_rounds"][0] == pytest.approx(r["cost_rounds"][1], rel=1e-9)
        assert min(r["step_ms_rounds"]) <= r["step_ms"]["max"] and r["step_ms"]["max"] >= max(r["step_ms_rounds"])
    m = saved["machine"]
    assert m["cpu_count"] >= 1 and m["versions"]["casadi"] == casadi.__version__
    assert "7-joint reach" in printed.getvalue() and "CasADi+IPOPT" in printed.getvalue()
