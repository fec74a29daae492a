"""Tracking a reference: the Reference class, per-step references in every step problem
and solver, the input that follows a reference, and the closed loop.

Oracles: analytic sine derivatives; the NumPy rollout of each step problem against the
compiled condensing, the compiled GA rollout and the LTV condensing; scipy's L-BFGS-B
on the rollout cost against the QP; the model's own dynamics for the tracking input;
a constant reference against the fixed-goal code path; the goal repeated over the
horizon (today's behaviour) as the closed-loop baseline.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.optimize import minimize

import slmpc
from slmpc.errors import ArgumentTypeError, ParameterError, ShapeError, UnknownOptionError
from slmpc.models import InnerPD, TwoLink
from slmpc.problem import LTVProblem
from slmpc.reference import Reference
from slmpc.solvers.qp import condense, segment_layout

from .test_qp import random_problem


def _with_path(problem, rng):
    """``problem`` with a random reference per prediction step."""
    J, ns = problem.x0.shape
    nb, H = problem.block_inputs, problem.horizon
    x_path = rng.standard_normal((J, H + 1, ns))
    u_path = 0.2 * rng.standard_normal((J, H, nb))
    pad = problem.index.inputs < 0
    u_path[:, :, pad[0] if pad.ndim == 1 else False] = 0.0
    u_path = np.where(pad[:, None, :], 0.0, u_path)
    return dataclasses.replace(problem, x_path=x_path, u_path=u_path, x_ref=x_path[:, -1], u_ref=u_path[:, -1])


# -- the reference ------------------------------------------------------------------------
def test_sine_reference_has_the_analytic_derivatives():
    ref = Reference.sine(center=[0.1, -0.2], amplitude=[0.3, 0.2], frequency=0.5, phase=[0.0, 1.0], duration=4)
    t = np.linspace(0.05, 3.9, 37)
    q, qd, qdd, u = ref.sample(t)
    w = np.pi
    arg = w * t[:, None] + np.array([0.0, 1.0])
    np.testing.assert_allclose(q, [0.1, -0.2] + np.array([0.3, 0.2]) * np.sin(arg), atol=1e-6)
    np.testing.assert_allclose(qd, np.array([0.3, 0.2]) * w * np.cos(arg), atol=1e-4)
    np.testing.assert_allclose(qdd, -np.array([0.3, 0.2]) * w**2 * np.sin(arg), atol=2e-2)
    assert u is None


def test_reference_holds_its_ends_at_rest_and_interpolates_linearly():
    ref = Reference([0.0, 1.0, 3.0], [[0.0], [1.0], [0.0]], interpolation="linear")
    q, qd, qdd, _ = ref.sample([-1.0, 0.5, 2.0, 5.0])
    np.testing.assert_allclose(q[:, 0], [0.0, 0.5, 0.5, 0.0])
    np.testing.assert_allclose(qd[:, 0], [0.0, 1.0, -0.5, 0.0])
    np.testing.assert_allclose(qdd, 0.0)


def test_function_reference_matches_the_function():
    ref = Reference.from_function(lambda t: [np.sin(t), t**2], duration=2.0)
    q, qd, _, _ = ref.sample([0.3, 1.7])
    np.testing.assert_allclose(q, [[np.sin(0.3), 0.09], [np.sin(1.7), 1.7**2]], atol=1e-9)
    np.testing.assert_allclose(qd, [[np.cos(0.3), 0.6], [np.cos(1.7), 3.4]], atol=1e-6)


@pytest.mark.parametrize("suffix", [".csv", ".npz"])
def test_reference_files_round_trip(tmp_path, suffix):
    t = np.linspace(0, 2, 9)
    q = np.stack([np.sin(t), np.cos(t)], axis=1)
    qd = np.stack([np.cos(t), -np.sin(t)], axis=1)
    path = tmp_path / f"ref{suffix}"
    if suffix == ".csv":
        np.savetxt(path, np.column_stack([t, q, qd]), delimiter=",", header="t,q0,q1,qd0,qd1", comments="")
    else:
        np.savez(path, t=t, q=q, qd=qd)
    ref = Reference.load(path)
    direct = Reference(t, q, qd)
    tt = np.linspace(0, 2, 31)
    np.testing.assert_allclose(ref.sample(tt)[0], direct.sample(tt)[0], atol=1e-12)
    np.testing.assert_allclose(ref.sample(tt)[1], direct.sample(tt)[1], atol=1e-12)


@pytest.mark.parametrize("make, error, match", [
    (lambda: Reference([0.0], [[0.0]]), ShapeError, "at least 2"),
    (lambda: Reference([0.0, 0.0], [[0.0], [1.0]]), ParameterError, "strictly increasing"),
    (lambda: Reference([0.0, 1.0], [[0.0], [1.0], [2.0]]), ShapeError, "positions"),
    (lambda: Reference([0.0, 1.0], [[0.0], [np.nan]]), ParameterError, "positions"),
    (lambda: Reference([0.0, 1.0], [[0.0], [1.0]], velocities=[[0.0, 1.0]]), ShapeError, "velocities"),
    (lambda: Reference([0.0, 1.0], [[0.0], [1.0]], interpolation="quintic"), UnknownOptionError, "interpolation"),
    (lambda: Reference.from_function(3.0, duration=1.0), ArgumentTypeError, "callable"),
    (lambda: Reference.load("missing.csv"), ParameterError, "does not exist"),
    (lambda: Reference.sine(center=[0.0, 0.0], amplitude=[0.1, 0.2, 0.3], frequency=1.0), ShapeError,
     "amplitude must be a number or one per joint"),
])
def test_bad_references_raise_typed_errors(make, error, match):
    with pytest.raises(error, match=match):
        make()


def test_a_malformed_reference_file_is_a_clear_error(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("t,q0\n0.0,0.1\n1.0,oops\n")
    with pytest.raises(ParameterError, match="not a table of numbers"):
        Reference.load(path)


def test_a_reference_for_other_joints_is_refused():
    mpc = slmpc.MPC(TwoLink(), linearization="fixed_state", solver="qp", dt=0.02, horizon=10, segments=5)
    ref = Reference.sine(center=[0.0, 0.0, 0.0], amplitude=0.1, frequency=0.5)
    with pytest.raises(ShapeError, match="3 joint"):
        mpc.step(np.zeros(4), ref, t=0.0)


# -- the step problems with a reference per step ---------------------------------------------
def test_compiled_condensing_with_a_path_equals_the_numpy_condensing():
    rng = np.random.default_rng(5)
    problem = _with_path(random_problem(rng, J=3, ns=3, nb=2, H=9, S=4, pad=True), rng)
    from slmpc.solvers import _qp_kernels as kernels

    cq = condense(problem)
    m = problem.model
    P, q, const = kernels.condense_blocks(m.Ad, m.Bd, m.cd, problem.x0, problem.x_refs, problem.u_refs, problem.Q,
                                          problem.R, problem.Q_f, segment_layout(9, 4)[0], 4)
    np.testing.assert_allclose(P, cq.P, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(q, cq.q, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(const, cq.const, rtol=1e-12)
    # and the condensed cost is the rollout's cost
    Z = rng.uniform(-0.3, 0.3, (problem.n_blocks, 4 * problem.block_inputs))
    Z[-1, -1::2] = 0.0  # padding
    rolled = problem.rollout(Z.reshape(problem.n_blocks, 1, 4, problem.block_inputs))[0][:, 0]
    np.testing.assert_allclose(cq.objective(Z), rolled, rtol=1e-10)


def test_the_qp_with_a_path_is_the_minimum_of_the_rollout_cost():
    rng = np.random.default_rng(7)
    problem = _with_path(random_problem(rng, J=1, ns=3, nb=2, H=10, S=5, bound=0.3), rng)
    result = slmpc.solvers.QPSolver().solve(problem)
    assert result.success

    def cost(z):
        return float(problem.rollout(z.reshape(1, 1, 5, 2))[0][0, 0])

    bounds = list(zip(np.tile(problem.lo[0], 5), np.tile(problem.hi[0], 5)))
    ref = minimize(cost, np.zeros(10), method="L-BFGS-B", bounds=bounds, options={"ftol": 1e-14, "gtol": 1e-10})
    np.testing.assert_allclose(result.u.ravel(), ref.x, atol=2e-5)
    assert result.cost == pytest.approx(ref.fun, rel=1e-8)


def test_compiled_ga_rollout_with_a_path_equals_the_numpy_rollout():
    pytest.importorskip("numba")
    from slmpc.solvers.ga_numba import CompiledGeneticSolver

    rng = np.random.default_rng(11)
    for problem in (random_problem(rng, J=4, ns=2, nb=1, H=12, S=4), random_problem(rng, J=2, ns=3, nb=2, H=7, S=3)):
        problem = _with_path(problem, rng)
        U = rng.uniform(-1, 1, (problem.n_blocks, 29, problem.segments, problem.block_inputs))
        np.testing.assert_allclose(CompiledGeneticSolver().evaluate_population(problem, U), problem.evaluate(U),
                                   rtol=1e-12, atol=1e-12)


def test_ltv_condensing_with_a_path_matches_its_rollout():
    rng = np.random.default_rng(13)
    H, S, nx, nu = 8, 4, 3, 2
    As = np.eye(nx) + 0.1 * rng.standard_normal((H, nx, nx))
    Bs = 0.3 * rng.standard_normal((H, nx, nu))
    cs = 0.05 * rng.standard_normal((H, nx))
    x_path, u_path = rng.standard_normal((1, H + 1, nx)), 0.1 * rng.standard_normal((1, H, nu))
    problem = LTVProblem(As, Bs, cs, rng.standard_normal((1, nx)), x_path[:, -1], u_path[:, -1], np.eye(nx)[None],
                         0.1 * np.eye(nu)[None], 2 * np.eye(nx)[None], -np.ones((1, nu)), np.ones((1, nu)), H, S, nx,
                         nu, None, x_path, u_path)
    P, q, const = problem.condense()
    for _ in range(3):
        z = rng.standard_normal(S * nu)
        rolled = problem.rollout(z.reshape(1, 1, S, nu))[0][0, 0]
        assert 0.5 * z @ P @ z + q @ z + const == pytest.approx(rolled, rel=1e-10)


# -- the input that follows a reference --------------------------------------------------------
@pytest.mark.parametrize("make", [lambda: TwoLink(), lambda: InnerPD(TwoLink(), kp=20.0, kd=3.0),
                                  lambda: slmpc.robots.planar_chain(4)])
def test_tracking_input_makes_the_model_follow_the_reference(make):
    model = make()
    rng = np.random.default_rng(2)
    n = model.position_indices.size
    x_r = np.concatenate([0.5 * rng.standard_normal(n), 0.3 * rng.standard_normal(n)])
    xdot_r = np.concatenate([x_r[n:], 0.7 * rng.standard_normal(n)])
    u = model.tracking_input(x_r, xdot_r)
    np.testing.assert_allclose(model.dynamics(x_r, u), xdot_r, atol=1e-9)
    # the generic least-squares form of the base class says the same
    np.testing.assert_allclose(slmpc.models.base.Model.tracking_input(model, x_r, xdot_r), u, atol=1e-9)


def test_tracking_input_at_rest_is_the_equilibrium_input():
    model = InnerPD(TwoLink(), kp=5.0, kd=1.0)
    x = model.goal_state([0.3, -0.4])
    np.testing.assert_allclose(model.tracking_input(x, np.zeros(4)), model.equilibrium_input(x), atol=1e-12)


# -- the controller ---------------------------------------------------------------------------
CASES = [("coupled_torque", "qp"), ("fixed_state", "qp"), ("taylor", "qp"), ("fixed_state", "ga_numba"),
         ("coupled_torque", "ga")]


@pytest.mark.parametrize("linearization, solver", CASES + [("taylor", "qp_trajectory")])
def test_a_constant_reference_plans_exactly_as_the_fixed_goal(linearization, solver):
    model = InnerPD(TwoLink(), kp=5.0, kd=1.0)
    along = "trajectory" if solver.endswith("trajectory") else "start"
    solver = solver.split("_trajectory")[0]
    goal = model.goal_state([0.3, 0.8])
    ref = Reference([0.0, 10.0], [[0.3, 0.8], [0.3, 0.8]], interpolation="linear")
    runs = []
    for g in (goal, ref):
        mpc = slmpc.MPC(model, linearization=linearization, solver=solver, dt=0.02, horizon=15, segments=5,
                        Q=[100, 100, 10, 10], R=0.01, u_min=-3, u_max=3, linearize_along=along,
                        **({"seed": 0, "population": 32, "generations": 5} if solver.startswith("ga") else {}))
        x = model.goal_state([-0.5, 0.2])
        us = []
        for k in range(5):
            us.append(mpc.step(x, g, t=0.02 * k) if isinstance(g, Reference) else mpc.step(x, g))
            x = x + 0.02 * model.dynamics(x, us[-1])
        runs.append(np.array(us))
    np.testing.assert_allclose(runs[1], runs[0], rtol=1e-9, atol=1e-10)


def _sine():
    return Reference.sine(center=[0.3, 0.8], amplitude=[0.4, 0.3], frequency=0.2, duration=6.0)


@pytest.mark.parametrize("linearization, solver", [("coupled_torque", "qp"), ("fixed_state", "qp"),
                                                   ("coupled_torque", "ga_numba")])
def test_section_3_4_controller_tracks_a_smooth_trajectory(linearization, solver):
    """The PD + MPC of section 3.4 on the two-link arm: under 0.01 rad RMS once
    converged, and clearly better than the goal repeated over the horizon."""
    model = InnerPD(TwoLink(), kp=5.0, kd=1.0)
    ref = _sine()
    errors = {}
    for preview in (True, False):
        mpc = slmpc.MPC(model, linearization=linearization, solver=solver, dt=0.02, horizon=25, segments=5,
                        Q=[100, 100, 10, 10], R=0.01, u_min=-3.14, u_max=3.14,
                        **({"seed": 0} if solver.startswith("ga") else {}))
        run = slmpc.simulate(model, mpc, model.goal_state(ref.positions([0.0])[0]), ref, 6.0, preview=preview,
                             tracking_after=2.0)
        errors[preview] = run.tracking_error(2.0)["rms"]
        assert run.summary()["tracking"]["rms"] == pytest.approx(errors[preview])
    assert errors[True] < 0.01
    assert errors[False] > 5 * errors[True]


def test_soft_arm_tracks_a_slow_sinusoid():
    model = slmpc.robots.load("king_louie_arm", joints=2)
    n = model.position_indices.size
    ref = Reference.sine(center=np.full(n, 0.2), amplitude=np.full(n, 0.15), frequency=0.1, duration=8.0)
    mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.02, horizon=25, segments=5)
    run = slmpc.simulate(model, mpc, model.goal_state(ref.positions([0.0])[0]), ref, 8.0, tracking_after=2.0)
    fixed = slmpc.simulate(model, mpc, model.goal_state(ref.positions([0.0])[0]), ref, 8.0, preview=False,
                           tracking_after=2.0)
    assert run.tracking_error(2.0)["rms"] < fixed.tracking_error(2.0)["rms"]
    assert run.tracking_error(2.0)["rms"] < 0.02


def test_offset_free_tracking_ends_without_offset():
    """A constant torque on the plant, positions measured: the estimated disturbance
    shifts the whole reference's input, so the end of a move has no offset."""
    model = InnerPD(TwoLink(), kp=5.0, kd=1.0)
    ref = Reference([0.0, 2.0, 6.0], [[-0.2, 0.3], [0.3, 0.8], [0.3, 0.8]])
    mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.02, horizon=25, segments=5,
                    Q=[100, 100, 10, 10], R=0.01, u_min=-3.14, u_max=3.14, estimator="kalman")
    plant = slmpc.simulation.Plant(model, model.goal_state([-0.2, 0.3]), disturbance=lambda t, x: np.array([0.4, -0.3]))
    run = slmpc.simulate(plant, mpc, model.goal_state([-0.2, 0.3]), ref, 8.0)
    assert run.final_position_error < 1e-3


# -- configs ---------------------------------------------------------------------------------
from slmpc import config as cfgmod  # noqa: E402
from slmpc.errors import ConfigError  # noqa: E402

_BASE = {"robot": {"model": "two_link"}, "inner_pd": {"kp": 5.0, "kd": 1.0},
         "controller": {"type": "mpc", "linearization": "fixed_state", "solver": "qp", "dt": 0.02,
                        "horizon": 10, "segments": 5},
         "task": {"x0": [0.3, 0.8], "duration": 0.1}}


def _cfg(**tables):
    cfg = {k: dict(v) for k, v in _BASE.items()}
    for name, table in tables.items():
        if table is None:
            cfg.pop(name, None)
        else:
            cfg[name] = {**cfg.get(name, {}), **table}
    return cfg


def test_reference_tables_build_references():
    spec = cfgmod.build(_cfg(reference={"type": "sine", "center": [0.3, 0.8], "amplitude": 0.2, "frequency": 0.5,
                                        "after": 1.5}))
    assert isinstance(spec.goal, Reference) and spec.tracking_after == 1.5
    np.testing.assert_allclose(spec.goal.positions([0.5])[0], [0.3 + 0.2 * np.sin(np.pi / 2), 0.8 + 0.2])
    spec = cfgmod.build(_cfg(reference={"times": [0, 1], "positions": [[0.3, 0.8], [0.5, 0.6]],
                                        "interpolation": "linear"}))
    np.testing.assert_allclose(spec.goal.positions([0.5])[0], [0.4, 0.7])


def test_a_reference_file_is_read_relative_to_its_config(tmp_path):
    np.savez(tmp_path / "ref.npz", t=np.array([0.0, 1.0]), q=np.array([[0.3, 0.8], [0.4, 0.9]]))
    (tmp_path / "run.toml").write_text(
        '[robot]\nmodel = "two_link"\n[controller]\ntype = "mpc"\nlinearization = "fixed_state"\nsolver = "qp"\n'
        '[task]\nx0 = [0.3, 0.8]\nduration = 0.1\n[reference]\ntype = "file"\nfile = "ref.npz"\n'
        'interpolation = "linear"\n')
    spec = cfgmod.load(tmp_path / "run.toml")
    np.testing.assert_allclose(spec.goal.positions([0.5])[0], [0.35, 0.85])


@pytest.mark.parametrize("tables, match", [
    ({"reference": {"type": "sine", "center": [0, 0], "amplitude": 0.1, "frequency": 1.0, "radius": 2}},
     "unknown key 'radius' in \\[reference\\]"),
    ({"reference": {"type": "spline"}}, "type must be one of"),
    ({"reference": {"type": "sine", "center": [0, 0, 0], "amplitude": 0.1, "frequency": 1.0}}, None),
    ({"task": {"goal": [0.1, 0.2]}, "reference": {"type": "sine", "center": [0, 0], "amplitude": 0.1,
                                                  "frequency": 1.0}}, "exactly one of"),
    ({"task": {"frame": "tool"}}, "exactly one of"),
    ({"reference": {"type": "waypoints", "times": [0, 1]}}, "needs 'positions'"),
])
def test_bad_reference_tables_are_config_errors(tables, match):
    cfg = _cfg(**tables)
    if match is None:  # a reference of the wrong size is refused when the run starts
        spec = cfgmod.build(cfg)
        with pytest.raises(ShapeError, match="3 joint"):
            slmpc.simulate(spec.make_plant(), spec.controller, spec.x0, spec.goal, spec.duration)
        return
    with pytest.raises(ConfigError, match=match):
        cfgmod.build(cfg)


def test_ee_goal_is_turned_into_the_joint_goal_by_ik():
    pytest.importorskip("pinocchio")
    from slmpc.kinematics import forward

    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    cfg = {"robot": {"model": "panda"}, "inner_pd": {"kp": 20.0, "kd": 6.0},
           "controller": {"type": "mpc", "linearization": "taylor", "solver": "qp", "dt": 0.02, "horizon": 10,
                          "segments": 5},
           "task": {"x0": q0, "ee_goal": [0.4, 0.2, 0.5], "frame": "panda_hand_tcp", "duration": 0.1}}
    spec = cfgmod.build(cfg)
    p, _ = forward(spec.model, spec.goal[:7], "panda_hand_tcp")
    assert np.linalg.norm(p - [0.4, 0.2, 0.5]) < 1e-3
    cfg["task"]["ee_goal"] = [3.0, 0.0, 0.5]
    with pytest.raises(ConfigError, match=r"ee_goal: .*closest the frame came is"):
        cfgmod.build(cfg)
    del cfg["task"]["frame"]
    with pytest.raises(ConfigError, match="needs frame"):
        cfgmod.build(cfg)


def test_panda_draws_a_10_cm_circle_in_mujoco_within_5_mm():
    """The example of issue 13: the hand's distance from the circle itself (not from the
    joint reference), measured on the MuJoCo plant."""
    pytest.importorskip("mujoco")
    pytest.importorskip("pinocchio")
    import runpy
    from pathlib import Path

    examples = Path(__file__).resolve().parent.parent / "examples"
    script = runpy.run_path(str(examples / "panda_circle.py"))
    summary = script["run"](examples / "panda_circle.toml", duration=4.0)
    assert summary["hand_error_m"]["rms"] < 5e-3
    assert summary["fallback_steps"] == 0


def test_hil_refuses_a_reference_config_clearly():
    from pathlib import Path

    from slmpc.realtime.hil import load_spec

    with pytest.raises(ConfigError, match="slmpc hil runs a config's fixed goal"):
        load_spec(Path(__file__).resolve().parent.parent / "examples" / "two_link_tracking.toml")


def test_the_rti_split_prepares_along_a_reference():
    """prepare/feedback with a reference: the prepared step is the one of the next time
    on the reference, and the closed loop tracks as the whole step does."""
    model = InnerPD(TwoLink(), kp=5.0, kd=1.0)
    ref = _sine()
    runs = {}
    for split in (False, True):
        mpc = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.02, horizon=25, segments=5,
                        Q=[100, 100, 10, 10], R=0.01, u_min=-3.14, u_max=3.14, split=split)
        plant = slmpc.simulation.Plant(model, model.goal_state(ref.positions([0.0])[0]))
        x, errors, prepared = plant.x.copy(), [], 0
        for k in range(200):
            if split:
                prepared += mpc.prepare(ref)
                u = mpc.feedback(x, ref)
            else:
                u = mpc.step(x, ref)
            x = plant.step(u, 0.02)
            errors.append(np.abs(x[:2] - ref.positions([(k + 1) * 0.02])[0]).max())
        runs[split] = (np.sqrt(np.mean(np.square(errors[100:]))), prepared, mpc.records[-1].message)
    assert runs[True][1] >= 190 and runs[True][2].endswith("(prepared)")
    assert runs[True][0] < 0.01
    assert runs[True][0] == pytest.approx(runs[False][0], rel=0.3)
