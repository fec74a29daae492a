"""Offset-free MPC: the Kalman filter with integrating disturbances, and what it removes.

Oracles: the steady-state gain of the time-varying filter on an LTI model against
scipy's discrete Riccati solution; the equilibrium under a joint force against the
dynamics (it must hold still); zero steady offset under a constant disturbance and a
wrong model on every linearization; the PBH detectability test against systems whose
unobservable mode is known.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

import slmpc
from slmpc import config
from slmpc.errors import ConfigError, DetectabilityError, ParameterError
from slmpc.estimation import KalmanEstimator
from slmpc.models.base import JointBlock, Model
from slmpc.simulation import Plant, Sensor, disturbance_profile

from .conftest import random_state


class LinearArm(Model):
    """Two decoupled damped masses on springs, ``x = [q, q']``: an LTI model with joint forces."""

    def __init__(self):
        self.n, self.nx, self.nu, self.name = 2, 4, 2, "linear"
        self.u_min, self.u_max = np.full(2, -10.0), np.full(2, 10.0)
        self.partition = (JointBlock("a", (0, 2), (0,)), JointBlock("b", (1, 3), (1,)))
        self.A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-4.0, 1.0, -0.5, 0], [1.0, -3.0, 0, -0.4]])
        self.B = np.array([[0, 0], [0, 0], [1.0, 0], [0, 0.5]])

    def factorized(self, x):
        return self.A, self.B, np.zeros(4)

    def joint_force_input(self, x):
        return np.array([[0, 0], [0, 0], [1.0, 0], [0, 1.0]])


def inner_pd_arm(**arm):
    return slmpc.robots.inner_pd(slmpc.robots.two_link(**arm), kp=5.0, kd=1.0)


# -- the filter ----------------------------------------------------------------------------
@pytest.mark.parametrize("disturbance", ["none", "input"])
def test_steady_state_gain_is_the_riccati_gain(disturbance):
    model = LinearArm()
    est = KalmanEstimator(model, 0.05, measured="position", disturbance=disturbance, noise=[1e-2, 2e-2],
                          process_noise=0.5, disturbance_rate=0.3)
    Phi, _ = est.discrete_model(np.zeros(4), np.zeros(2))
    P = sla.solve_discrete_are(Phi.T, est.C.T, est.W, est.V)
    K_ss = P @ est.C.T @ np.linalg.inv(est.C @ P @ est.C.T + est.V)
    rng = np.random.default_rng(0)
    u = np.zeros(2)
    for _ in range(600):
        est.update(rng.normal(0, 1e-2, 2), u)
    np.testing.assert_allclose(est.gain, K_ss, rtol=1e-6, atol=1e-10)


def test_filter_finds_a_constant_joint_torque_from_angles_alone():
    model = inner_pd_arm()
    est = KalmanEstimator(model, 0.02)
    goal = model.goal_state([0.3, 0.2])
    u = model.equilibrium_input(goal)
    torque = np.array([0.5, -0.3])
    plant = Plant(model, goal, disturbance=lambda t, x: torque)
    rng = np.random.default_rng(1)
    ds = []
    for k in range(400):
        e = est.update(plant.x[:2] + 1e-3 * rng.standard_normal(2), None if k == 0 else u)
        ds.append(e.d)
        plant.step(u, 0.02)
    np.testing.assert_allclose(np.mean(ds[-100:], axis=0), torque, atol=0.03)
    assert np.all(np.abs(e.x - plant.x)[:2] < 5e-3)


@pytest.mark.parametrize("gain", ["kalman", "steady"])
def test_delayed_measurements_are_predicted_forward(gain):
    model = inner_pd_arm()
    est0, est3 = KalmanEstimator(model, 0.02, gain=gain), KalmanEstimator(model, 0.02, delay=3, gain=gain)
    plant = Plant(model, model.goal_state([0.0, 0.0]))
    history = [plant.x.copy()]
    u = np.array([0.4, -0.2])
    err0, err3, naive = [], [], []
    for k in range(120):
        x = plant.x.copy()
        e0 = est0.update(x[:2], None if k == 0 else u)
        e3 = est3.update(history[max(0, len(history) - 4)][:2], None if k == 0 else u)
        if k > 60:
            err0.append(abs(e0.x[0] - x[0]))
            err3.append(abs(e3.x[0] - x[0]))
            naive.append(abs(history[max(0, len(history) - 4)][0] - x[0]))
        plant.step(u, 0.02)
        history.append(plant.x.copy())
    # the delayed filter tracks the present, much better than taking the old reading
    assert max(err3) < 0.2 * max(naive) + 1e-6 and max(err0) < 1e-3


def test_detectability_rejects_more_disturbances_than_measurements():
    with pytest.raises(DetectabilityError, match=r"2 disturbances but only 1 measured outputs: offset-free "
                                                 r"estimation needs nd <= ny"):
        KalmanEstimator(inner_pd_arm(), 0.02, measured=[0])


def test_detectability_rejects_an_unseen_integrator():
    # a horizontal link measured by its rate only: the angle is an integrator nobody sees
    link = slmpc.robots.one_link(gravity=0.0)
    with pytest.raises(DetectabilityError, match=r"not detectable at x_ref: its mode lambda = 1"):
        KalmanEstimator(link, 0.02, measured=[1], disturbance="none")
    KalmanEstimator(link, 0.02, measured=[0], disturbance="none")  # the angle: fine


def test_a_model_without_joint_forces_needs_disturbance_none():
    with pytest.raises(ParameterError, match=r"disturbance='input' needs joint forces, and model 'counterexample'"):
        KalmanEstimator(slmpc.robots.counterexample(), 0.02, measured="state")


def test_disturbance_bound_defaults_to_the_inputs_authority():
    model = inner_pd_arm()
    est = KalmanEstimator(model, 0.02)
    np.testing.assert_allclose(est.d_max, model.kp * (model.u_max - model.u_min))
    torque_arm = slmpc.robots.two_link(tau_max=[20.0, 8.0])
    np.testing.assert_allclose(KalmanEstimator(torque_arm, 0.02).d_max, [40.0, 16.0])
    assert np.all(np.isinf(KalmanEstimator(slmpc.robots.two_link(), 0.02).d_max))  # unbounded torques


# -- the compiled step against its NumPy twin and scipy ------------------------------------------
def _augmented_expm(A, G, dt):
    """scipy's exponential of the whole augmented matrix: the rows of the state."""
    n, m = G.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, G
    return sla.expm(dt * M)[:n]


@pytest.mark.parametrize("scale", [1e-3, 1.0, 40.0, 3000.0])
@pytest.mark.parametrize("n, m", [(1, 1), (4, 3), (14, 8)])
def test_block_exponential_equals_scipy_expm(scale, n, m):
    from slmpc.estimation._kalman_kernels import PADE13, zoh_augmented

    rng = np.random.default_rng(n + m)
    # stable (as a damped arm is) and up to ||dt A|| ~ 100, so 0 to 5 squarings; the constant
    # columns far larger than A (gravity in the held constant)
    A = scale * (rng.standard_normal((n, n)) - 1.5 * np.sqrt(n) * np.eye(n))
    G = 1e3 * rng.standard_normal((n, m))
    out = np.empty((n, n + m))
    zoh_augmented(A, G, 0.01, PADE13, out)
    ref = _augmented_expm(A, G, 0.01)
    for block in (slice(0, n), slice(n, n + m)):  # E and H, each to its own scale
        np.testing.assert_allclose(out[:, block], ref[:, block], rtol=0, atol=1e-12 * np.abs(ref[:, block]).max())


def test_block_exponential_of_the_chain_and_of_non_finite_input():
    from slmpc.estimation._kalman_kernels import PADE13, zoh_augmented

    model = slmpc.robots.inner_pd(slmpc.robots.planar_chain(7, m=1.0, l=0.3, lc=0.15, inertia=0.01), kp=20.0,
                                  kd=5.0)
    x = np.concatenate([np.full(7, -0.3), np.linspace(-2, 2, 7)])
    A, B, c = model.factorized(x)
    G = np.column_stack([model.joint_force_from(x, (A, B, c)), B @ x[:7] + c])  # ||dt A||_1 ~ 75: stiff
    out = np.empty((14, 22))
    zoh_augmented(A, G, 0.01, PADE13, out)
    ref = _augmented_expm(A, G, 0.01)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
    A[3, 2] = np.nan
    zoh_augmented(A, G, 0.01, PADE13, out)
    assert np.all(np.isnan(out))


def _filter_case(case):
    """``(model, estimator options, x0, u(t), disturbance(t, x))`` of a twin run."""
    two = inner_pd_arm()
    jump = lambda t, x: np.array([3.0, -2.0]) if t > 0.6 else np.zeros(2)  # noqa: E731 - a contact begins
    wobble = lambda t: two.equilibrium_input(two.goal_state([0.3, 0.2])) + 0.2 * np.sin(3 * t)  # noqa: E731
    if case == "chain":
        chain = slmpc.robots.inner_pd(slmpc.robots.planar_chain(7, m=1.0, l=0.3, lc=0.15, inertia=0.01), kp=20.0,
                                      kd=5.0)
        return (chain, {}, chain.goal_state(np.full(7, -0.3)), lambda t: np.full(7, 0.2) + 0.1 * np.sin(5 * t),
                lambda t, x: np.where(np.arange(7) < 3, 5.0, 0.0) * (t > 0.3))
    if case == "soft":
        soft = slmpc.robots.load("king_louie_arm")
        x0 = soft.goal_state(np.zeros(soft.n))
        u0 = soft.equilibrium_input(soft.goal_state(np.full(soft.n, 0.2)))
        return soft, {}, x0, lambda t: u0, None
    if case == "state":
        return LinearArm(), {"measured": "state", "noise": [1e-3, 1e-3, 1e-2, 1e-2]}, np.zeros(4), \
            lambda t: np.array([np.sin(4 * t), 1.0]), None
    opts = {"taylor": {"linearization": "taylor"}, "delay": {"delay": 2}, "none": {"disturbance": "none"},
            "saturated": {"d_max": [0.2, 0.1]}, "fixed_state": {}}[case]
    return two, opts, two.goal_state([0.0, 0.1]), wobble, None if case == "none" else jump


@pytest.mark.parametrize("case", ["fixed_state", "taylor", "delay", "none", "saturated", "chain", "soft", "state"])
def test_compiled_step_equals_the_numpy_step(case):
    """The kernel and the NumPy filter, fed the same readings: same estimates, covariances,
    gains and jumps at every step (a jump of the disturbance, the bound and a delay included)."""
    model, opts, x0, inputs, disturbance = _filter_case(case)
    dt = 0.01 if case == "chain" else 0.02
    compiled, numpy_twin = KalmanEstimator(model, dt, **opts), KalmanEstimator(model, dt, jit=False, **opts)
    plant = Plant(model, x0, disturbance=disturbance) if disturbance else Plant(model, x0)
    rng = np.random.default_rng(4)
    u, saturated = None, False
    for k in range(120):
        y = plant.x[compiled.measured_indices] + 1e-3 * rng.standard_normal(compiled.ny)
        a, b = compiled.update(y, u), numpy_twin.update(y, u)
        # two exponentials (Pade [13/13] by blocks, [6/6] of the whole matrix) and two orders
        # of summation: equal to rounding, as carried through 120 filter steps; the soft arm's
        # constant (3e6, its pressures) costs the whole-matrix [6/6] 1e-10 against scipy's expm
        # (the kernel is within 3e-15 of it there)
        tol = 1e-6 if case == "soft" else 1e-8
        for name in ("x", "d"):
            ref = getattr(b, name)
            np.testing.assert_allclose(getattr(a, name), ref, rtol=tol, atol=tol * (1 + np.abs(ref).max(initial=0)),
                                       err_msg=name)
        np.testing.assert_array_equal(a.saturated, b.saturated)
        for name in ("P", "gain"):
            ref = getattr(numpy_twin, name)
            np.testing.assert_allclose(getattr(compiled, name), ref, rtol=tol, atol=tol * np.abs(ref).max(),
                                       err_msg=name)
        assert compiled.jumps == numpy_twin.jumps
        saturated |= bool(a.saturated.any())
        u = inputs(k * dt)
        plant.step(u, dt)
    if case in ("fixed_state", "taylor", "chain"):
        assert compiled.jumps >= 1  # the jump branch was taken
    assert saturated == (case == "saturated")  # the bound was reached, and only there


@pytest.mark.parametrize("case", ["alone", "in_mpc", "soft"])
def test_compiled_coupled_torque_filter_equals_its_numpy_twin(case):
    """The per-joint filters' kernel and their NumPy form, fed the same readings: the same
    estimates, covariances and jumps at every step, linearizing on their own ("alone",
    the soft arm's four-state blocks) or predicting with the controller's transcription
    ("in_mpc", where the constant already holds F d); a contact at 0.6 s is a jump."""
    from slmpc.estimation import CoupledTorqueKalman

    model = slmpc.robots.load("king_louie_arm") if case == "soft" else inner_pd_arm()
    n, dt = model.position_indices.size, 0.02
    compiled, numpy_twin = CoupledTorqueKalman(model, dt), CoupledTorqueKalman(model, dt, jit=False)
    x0 = model.goal_state(np.zeros(n))
    goal = model.goal_state(np.linspace(0.3, 0.1, n))
    contact = (lambda t, x: np.where(np.arange(n) == 0, 3.0, -2.0) * (t > 0.6)) if case != "soft" else None
    plant = Plant(model, x0, disturbance=contact) if contact else Plant(model, x0)
    ctrls = [slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=dt, horizon=20, segments=4,
                       estimator=est) for est in (compiled, numpy_twin)] if case == "in_mpc" else None
    rng = np.random.default_rng(5)
    u = None
    for k in range(100):
        y = plant.x[model.position_indices] + 1e-3 * rng.standard_normal(n)
        if ctrls is None:
            a, b = compiled.update(y, u), numpy_twin.update(y, u)
            u = model.equilibrium_input(goal) + 0.2 * np.sin(3 * k * dt)
        else:
            u, u_twin = (c.step(y, goal) for c in ctrls)
            a, b = ctrls[0].estimate, ctrls[1].estimate
            np.testing.assert_allclose(u, u_twin, rtol=1e-8, atol=1e-10)
        tol = 1e-6 if case == "soft" else 1e-9
        for name in ("x", "d"):
            ref = getattr(b, name)
            np.testing.assert_allclose(getattr(a, name), ref, rtol=tol, atol=tol * (1 + np.abs(ref).max()),
                                       err_msg=name)
        np.testing.assert_allclose(compiled.P, numpy_twin.P, rtol=tol, atol=tol * np.abs(numpy_twin.P).max())
        assert compiled.jumps == numpy_twin.jumps and compiled.restarts == numpy_twin.restarts == 0
        plant.step(u, dt)
    if contact:
        assert compiled.jumps >= 1  # the jump branch was taken
    with pytest.raises(slmpc.ArgumentTypeError, match=r"jit must be a bool, got int 1"):
        CoupledTorqueKalman(model, dt, jit=1)


def test_compiled_step_refuses_a_covariance_gone_bad():
    est = KalmanEstimator(inner_pd_arm(), 0.02)
    est.update([0.1, 0.2], None)
    est.P[0, 0] = np.nan
    with pytest.raises(np.linalg.LinAlgError, match=r"innovation covariance is not positive definite"):
        est.update([0.1, 0.2], [0.1, 0.2])
    with pytest.raises(slmpc.ArgumentTypeError, match=r"jit must be a bool, got str 'yes'"):
        KalmanEstimator(inner_pd_arm(), 0.02, jit="yes")


# -- the target ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["torque", "inner_pd", "soft"])
def test_equilibrium_under_a_joint_force_holds_still(name):
    model = {"torque": slmpc.robots.two_link(), "inner_pd": inner_pd_arm(),
             "soft": slmpc.robots.load("king_louie_arm")}[name]
    n = model.position_indices.size
    goal = model.goal_state(np.linspace(0.3, -0.1, n))
    d = np.linspace(0.4, -0.2, n)
    x_eq, u_eq = model.equilibrium(goal, d)
    np.testing.assert_array_equal(x_eq[model.position_indices], goal[model.position_indices])
    np.testing.assert_allclose(model.dynamics(x_eq, u_eq, tau_ext=d), 0.0, atol=1e-9 * max(1, np.abs(u_eq).max()))


# -- offset-free closed loops ----------------------------------------------------------------
def _mismatched_run(linearization, solver, estimator, duration=5.0, **opts):
    model = inner_pd_arm()
    arm = model.arm
    plant = slmpc.robots.inner_pd(slmpc.robots.two_link(m=[1.0, 1.25], friction=0.2), kp=5.0, kd=1.0,
                                  gravity_compensation=arm)
    opts = {"horizon": 20, "segments": 4, **opts}
    ctrl = slmpc.MPC(model, linearization=linearization, solver=solver, dt=0.02, Q=[100, 100, 10, 10], R=0.01,
                     estimator=estimator, **opts)
    x0, goal = np.array([-0.6, 0.4, 0, 0]), np.array([0.3, 0.8, 0, 0])
    sensor = Sensor(plant, measured="position") if estimator else None
    return slmpc.simulate(plant, ctrl, x0, goal, duration, sensor=sensor,
                          disturbance=disturbance_profile("constant", [0.5, -0.3]))


def test_without_an_estimator_the_wrong_model_leaves_an_offset():
    assert _mismatched_run("coupled_torque", "qp", None, 5.0).final_position_error > 0.03


@pytest.mark.parametrize("linearization, solver", [("coupled_torque", "qp"), ("fixed_state", "qp"),
                                                   ("taylor", "qp"), ("coupled_torque", "ga_numba"),
                                                   ("none", "ga")])
def test_zero_steady_offset_under_constant_disturbance_and_model_error(linearization, solver):
    opts = {"population": 24, "generations": 8} if solver.startswith("ga") else {}
    if linearization == "none":  # the full model's rollout is slow in NumPy: a shorter horizon
        opts.update(horizon=10, segments=2)
    free = _mismatched_run(linearization, solver, "kalman", 8.0, **opts)
    err = free.position_error()
    # the GA's plan is a random search: judge its offset by the mean of the last second
    offset = err[-50:].mean() if solver.startswith("ga") else err[-1]
    # (the GA on the full model with a short horizon leaves ~1e-2 of plan noise; 0.09 without an estimator)
    assert offset < ({"none": 2e-2}.get(linearization, 1e-2) if solver.startswith("ga") else 5e-4)
    if not solver.startswith("ga"):  # still shrinking: the offset goes to zero, it does not settle
        assert err[-1] < 0.5 * err[int(5.0 / 0.02)]
    assert free.summary()["fallback_steps"] == 0


def test_offset_free_torque_level_and_soft():
    arm = slmpc.robots.two_link(friction=0.1)
    plant_arm = slmpc.robots.two_link(m=[1.0, 1.2], friction=0.3)
    ctrl = slmpc.MPC(arm, linearization="fixed_state", solver="qp", dt=0.02, horizon=20, segments=4,
                     Q=[100, 100, 10, 10], R=1e-3, u_min=-40, u_max=40, estimator="kalman")
    res = slmpc.simulate(plant_arm, ctrl, [0.0, 0.0, 0, 0], [0.4, 0.3, 0, 0], 8.0)
    assert res.final_position_error < 5e-4

    soft = slmpc.robots.load("king_louie_arm")
    stiffer = slmpc.robots.soft_arm(soft.arm, stiffness=1.2 * soft.stiffness, gamma_plus=soft.gamma_plus,
                                    gamma_minus=soft.gamma_minus, alpha_plus=soft.alpha_plus,
                                    alpha_minus=soft.alpha_minus, p_max=soft.p_max)
    n = soft.n
    ctrl = slmpc.MPC(soft, linearization="fixed_state", solver="qp", dt=0.02, horizon=25, segments=5,
                     Q=np.concatenate([np.full(n, 100.0), np.full(n, 1.0), np.full(2 * n, 0.0)]),
                     R=np.full(2 * n, 1e-10), estimator="kalman")
    goal = soft.goal_state(np.array([0.4, -0.3, 0.3, 0.2]))
    res = slmpc.simulate(stiffer, ctrl, soft.goal_state(np.zeros(n)), goal, 8.0)
    assert res.final_position_error < 0.01  # 0.10 rad without the estimator


def test_blocked_arm_keeps_its_disturbance_estimate_bounded_and_returns():
    """A wall (a stiff spring) stops joint 1 for 2 s; then it is gone."""
    model = inner_pd_arm()
    wall_at, goal_q = 0.0, np.array([0.4, 0.3])

    def wall(t, x):
        push = -2000.0 * (x[0] - wall_at) - 20.0 * x[2] if (t < 2.0 and x[0] > wall_at) else 0.0
        return np.array([push, 0.0])

    ctrl = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.02, horizon=20, segments=4,
                     Q=[100, 100, 10, 10], R=0.01, estimator="kalman")
    res = slmpc.simulate(model, ctrl, [-0.4, 0.3, 0, 0], model.goal_state(goal_q), 8.0, disturbance=wall,
                         sensor=Sensor(model, noise=1e-3))
    d_hat = res.info["disturbance_estimate"]
    d_max = ctrl.estimator.d_max
    assert np.all(np.abs(d_hat) <= d_max + 1e-9)
    t = res.t[:-1]
    q1 = res.x[:-1, 0]
    assert np.all(q1[t < 1.9] < wall_at + 0.02)  # held at the wall
    after = t > 2.0
    travel = goal_q[0] - wall_at
    overshoot = max(0.0, (q1[after] - goal_q[0]).max()) / travel
    assert overshoot <= 0.10
    assert ctrl.estimator.jumps >= 1  # the release was seen as a jump of the disturbance
    assert res.final_position_error < 5e-3


# -- the sensor --------------------------------------------------------------------------------
def test_sensor_delay_quantization_and_seeded_noise():
    model = inner_pd_arm()
    s = Sensor(model, delay=2, resolution=4096)
    xs = [np.array([0.1 * k, -0.05 * k, 1.0, 2.0]) for k in range(5)]
    ys = [s.measure(x) for x in xs]
    step = 2 * np.pi / 4096
    np.testing.assert_allclose(ys[4], np.round(xs[2][:2] / step) * step)
    np.testing.assert_allclose(ys[0], ys[1])  # the first reading until the delay has passed
    a, b = Sensor(model, noise=1e-3, seed=5), Sensor(model, noise=1e-3, seed=5)
    np.testing.assert_array_equal(a.measure(xs[3]), b.measure(xs[3]))
    full = Sensor(model, measured="state", noise=[0, 0, 0, 0])
    np.testing.assert_array_equal(full.measure(xs[3]), xs[3])


def test_simulate_refuses_a_position_sensor_for_a_state_controller():
    model = inner_pd_arm()
    ctrl = slmpc.MPC(model, solver="qp", horizon=10, segments=2)
    with pytest.raises(slmpc.ArgumentTypeError, match=r"the sensor gives 2 values \(position\) but the controller"):
        slmpc.simulate(model, ctrl, np.zeros(4), np.zeros(4), 0.1, sensor=Sensor(model))


def test_non_finite_measurement_falls_back_without_touching_the_estimate():
    model = inner_pd_arm()
    ctrl = slmpc.MPC(model, solver="qp", horizon=10, segments=2, estimator="kalman", on_invalid_state="fallback")
    ctrl.step([0.1, 0.2], np.zeros(4))
    z = ctrl.estimator.z.copy()
    u = ctrl.step([np.nan, 0.2], np.zeros(4))
    assert ctrl.records[-1].status == "invalid_state" and np.all(np.isfinite(u))
    np.testing.assert_array_equal(ctrl.estimator.z, z)
    with pytest.raises(slmpc.ShapeError):
        ctrl.step(np.zeros(4), np.zeros(4))  # the full state, where the estimator measures angles


# -- configs --------------------------------------------------------------------------------
def _cfg(**tables):
    cfg = config.load_toml("examples/two_link_offset_free.toml")
    cfg.pop("sweep")
    for name, table in tables.items():
        if table is None:
            cfg.pop(name, None)
        else:
            cfg[name] = table
    return cfg


def test_config_builds_the_estimator_from_the_sensor():
    spec = config.build(_cfg(sensor={"measured": "position", "noise": 2e-3, "delay": 1}))
    est = spec.controller.estimator
    assert isinstance(est, KalmanEstimator) and est.delay == 1 and est.ny == 2
    np.testing.assert_allclose(est.noise, 2e-3)
    assert spec.sensor.delay == 1


@pytest.mark.parametrize("tables, message", [
    ({"sensor": {"measured": "position", "nois": 1e-3}}, r"unknown key 'nois' in \[sensor\] \(did you mean 'noise'\?\)"),
    ({"sensor": {"measured": "angles"}}, r"\[sensor\] unknown sensor measured 'angles'"),
    ({"sensor": {"noise": -1.0}}, r"\[sensor\] noise must be finite and >= 0"),
    ({"estimator": {"type": "kalmann"}}, r"\[estimator\] type must be one of none, kalman, coupled_torque_kalman, got 'kalmann'"),
    ({"estimator": {"disturbance_rate": -2.0}}, r"\[estimator\] disturbance_rate must be"),
    ({"estimator": {"type": "none"}}, r"\[sensor\] measured = 'position' needs an \[estimator\]"),
    ({"disturbance": {"type": "ramp"}}, r"\[disturbance\] unknown disturbance type 'ramp'"),
    ({"disturbance": {"type": "step", "value": [1, 2, 3]}}, r"\[disturbance\] value must be a number or 2 numbers"),
])
def test_bad_reality_tables_are_config_errors(tables, message):
    with pytest.raises(ConfigError, match=message):
        config.build(_cfg(**tables))


def test_config_disturbances_reach_the_plant():
    cfg = _cfg(disturbance={"type": "step", "value": [0.5, 0.0], "time": 1.0})
    cfg["plant"] = {"disturbance": [0.0, 0.25]}
    spec = config.build(cfg)
    plant = spec.make_plant()
    np.testing.assert_allclose(plant.disturbance(0.5, None), [0.0, 0.25])
    np.testing.assert_allclose(plant.disturbance(1.5, None), [0.5, 0.25])


def test_coupled_torque_filter_is_offset_free_where_coupled_torque_holds():
    from slmpc.estimation import CoupledTorqueKalman

    est = CoupledTorqueKalman(inner_pd_arm(), 0.02)
    res = _mismatched_run("coupled_torque", "qp", est, 8.0)
    assert res.final_position_error < 1e-2 and res.summary()["fallback_steps"] == 0
    assert est.restarts == 0
    lumped = LinearArm()
    lumped.partition = (JointBlock("all", (0, 1, 2, 3), (0, 1)),)  # both joints in one block
    with pytest.raises(ParameterError, match=r"joint block 'all' owns 2 joint angles"):
        CoupledTorqueKalman(lumped, 0.02)


@pytest.mark.parametrize("make", [lambda: slmpc.robots.two_link(),
                                  lambda: slmpc.robots.inner_pd(slmpc.robots.planar_chain(4), kp=5.0, kd=1.0),
                                  lambda: slmpc.robots.load("king_louie_arm", joints=2),
                                  lambda: slmpc.robots.planar_chain(3, tau_max=5.0)])
def test_offset_free_target_from_the_cached_sensitivity_is_the_models_equilibrium(make):
    """OCP.target solves the equilibrium under d once per goal (u_0 + S d, clipped)
    where the model says it is linear in d; the model's own equilibrium is the oracle,
    including where the bounds clip it."""
    from slmpc.problem import OCP

    model = make()
    ocp = OCP.create(model, linearization="fixed_state")
    data = ocp.create_data()
    rng = np.random.default_rng(4)
    n = model.position_indices.size
    for _ in range(4):
        x_goal = model.goal_state(0.5 * rng.standard_normal(n))
        for d in (2.0 * rng.standard_normal(n), 50.0 * rng.standard_normal(n)):
            x_t, u_t = ocp.target(data, x_goal, d)
            x_e, u_e = model.equilibrium(x_goal, d)
            np.testing.assert_allclose(u_t, np.clip(u_e, ocp.u_min, ocp.u_max), atol=1e-12)
            np.testing.assert_allclose(x_t, x_e, atol=1e-12)


def test_offset_free_target_refuses_a_bad_disturbance():
    """The compiled target names what is wrong: a disturbance that makes the target
    non-finite (NaN, an overflow) is the model's equilibrium failing; one of the wrong
    shape is the caller's error."""
    from slmpc.errors import NonFiniteModelError, ShapeError
    from slmpc.problem import OCP

    model = slmpc.robots.inner_pd(slmpc.robots.planar_chain(3), kp=5.0, kd=1.0)
    ocp = OCP.create(model, linearization="coupled_torque")
    data = ocp.create_data()
    x_goal = model.goal_state(np.full(3, 0.2))
    for d in (np.array([0.1, np.nan, 0.0]), np.array([1e308, -1e308, 0.0]) * 10):
        with pytest.raises(NonFiniteModelError, match="u_target"):
            ocp.target(data, x_goal, d)
    with pytest.raises(ShapeError, match="disturbance has shape"):
        ocp.target(data, x_goal, np.zeros(4))
    _, u_t = ocp.target(data, x_goal, [0.1, 0.2, 0.3])  # a list: converted
    np.testing.assert_allclose(u_t, model.equilibrium(x_goal, np.array([0.1, 0.2, 0.3]))[1], atol=1e-12)


def test_compiled_target_gathers_the_target_by_blocks_with_padding(rng):
    """``offset_target`` writes the clipped target and the same by blocks (padding 0), as
    NumPy's clip and ``BlockIndex.gather_input`` make them, on a padded layout."""
    from slmpc.linearization.blocks import BlockIndex
    from slmpc.problem._target_kernel import offset_target

    inputs = np.array([[0, 2], [1, -1], [3, -1]])
    index = BlockIndex(states=np.array([[0, 1], [2, -1], [3, 4]]), inputs=inputs, names=("a", "b", "c"))
    u_0, S, d = rng.standard_normal(4), rng.standard_normal((4, 3)), rng.standard_normal(3)
    lo, hi = np.full(4, -0.5), np.full(4, 0.5)
    out, refs = np.empty(4), np.full((3, 1, 2), np.nan)
    assert offset_target(u_0, S, d, lo, hi, inputs, out, refs)
    want = np.clip(u_0 + S @ d, lo, hi)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(refs, index.gather_input(out)[:, None, :])
    assert not offset_target(u_0, S, np.array([0.0, np.inf, 0.0]), lo, hi, inputs, out, refs)


def test_joint_force_term_is_the_force_matrix_times_the_force(any_model, rng):
    """``joint_force_term(x, d[, factorization])``, which every linearization adds under an
    estimated disturbance, against ``joint_force_input(x) @ d`` computed apart."""
    if any_model.joint_force_input(np.zeros(any_model.nx)) is None:
        return
    n = any_model.position_indices.size
    for _ in range(3):
        x, d = random_state(any_model, rng, 0.5), rng.standard_normal(n)
        want = any_model.joint_force_input(x) @ d
        np.testing.assert_allclose(any_model.joint_force_term(x, d), want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(any_model.joint_force_term(x, d, any_model.factorized(x)), want, rtol=1e-10,
                                   atol=1e-12)


# -- the steady-state filter (gain="steady") ---------------------------------------------------
@pytest.mark.parametrize("disturbance", ["none", "input"])
def test_steady_filter_runs_the_riccati_gain(disturbance):
    """Its constant gain is the Kalman gain of the filter's DARE at ``x_ref`` (scipy's
    solution), from the first step on."""
    model = LinearArm()
    est = KalmanEstimator(model, 0.05, measured="position", disturbance=disturbance, noise=[1e-2, 2e-2],
                          process_noise=0.5, disturbance_rate=0.3, gain="steady")
    Phi, _ = est.discrete_model(np.zeros(4), np.zeros(2))
    P = sla.solve_discrete_are(Phi.T, est.C.T, est.W, est.V)
    K_ss = P @ est.C.T @ np.linalg.inv(est.C @ P @ est.C.T + est.V)
    rng = np.random.default_rng(0)
    for k in range(5):
        est.update(rng.normal(0, 1e-2, 2), None if k == 0 else np.zeros(2))
        np.testing.assert_allclose(est.gain, K_ss, rtol=1e-9, atol=1e-12)
    # and the time-varying filter converges to the same gain
    tv = KalmanEstimator(model, 0.05, measured="position", disturbance=disturbance, noise=[1e-2, 2e-2],
                         process_noise=0.5, disturbance_rate=0.3)
    for _ in range(600):
        tv.update(rng.normal(0, 1e-2, 2), np.zeros(2))
    np.testing.assert_allclose(tv.gain, est.gain, rtol=1e-6, atol=1e-10)


def test_steady_filter_compiled_equals_numpy_and_predicts_by_implicit_euler(rng):
    """The compiled step against its NumPy twin over a run with a torque on the plant, and
    one step against ``x + (I - dt A)^-1 dt f`` written out."""
    model = inner_pd_arm()
    fast, slow = (KalmanEstimator(model, 0.02, gain="steady", disturbance_rate=3.0, jit=jit) for jit in (True, False))
    goal = model.goal_state([0.3, 0.2])
    plant = Plant(model, goal, disturbance=lambda t, x: np.array([0.5, -0.3]))
    u = model.equilibrium_input(goal)
    ds = []
    for k in range(400):
        y = plant.x[:2] + 1e-3 * rng.standard_normal(2)
        a, b = fast.update(y, None if k == 0 else u), slow.update(y, None if k == 0 else u)
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.d, b.d, rtol=0, atol=1e-10)
        ds.append(a.d)
        plant.step(u, 0.02)
    np.testing.assert_allclose(np.mean(ds[-100:], axis=0), [0.5, -0.3], atol=0.03)  # it found the torque
    z = fast.z.copy()
    A, B, c, F = fast.linearized(z[:4], u)
    f = A @ z[:4] + B @ u + c + F @ z[4:]
    want = z[:4] + np.linalg.solve(np.eye(4) - 0.02 * A, 0.02 * f)
    from slmpc.estimation import _kalman_kernels as kernels

    got = np.empty(4)
    assert kernels.implicit_euler_step(A, B, c, np.ascontiguousarray(F), u, 0.02, z, got)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


def test_steady_filter_holds_an_equilibrium_still():
    """An equilibrium under a joint force is a fixed point of its prediction (what makes MPC
    with it offset-free): the predicted state does not move."""
    model = inner_pd_arm()
    from slmpc.estimation import _kalman_kernels as kernels

    d = np.array([0.4, -0.2])
    x_eq, u_eq = model.equilibrium(model.goal_state([0.3, 0.2]), d)
    est = KalmanEstimator(model, 0.02, gain="steady")
    A, B, c, F = est.linearized(x_eq, u_eq)
    out = np.empty(4)
    assert kernels.implicit_euler_step(A, B, c, np.ascontiguousarray(F), u_eq, 0.02, np.concatenate([x_eq, d]), out)
    np.testing.assert_allclose(out, x_eq, atol=1e-12)


@pytest.mark.parametrize("linearization", ["coupled_torque", "fixed_state"])
def test_steady_filter_leaves_no_offset_under_constant_disturbance_and_model_error(linearization):
    # a constant gain has no large start covariance to learn the disturbance fast: a
    # faster drift rate than the default (1) gives it the speed (1: 2e-3 rad at 8 s)
    est = KalmanEstimator(inner_pd_arm(), 0.02, gain="steady", disturbance_rate=3.0)
    free = _mismatched_run(linearization, "qp", est, 8.0)
    err = free.position_error()
    assert err[-1] < 5e-4
    assert err[-1] < 0.5 * err[int(5.0 / 0.02)]
    assert free.summary()["fallback_steps"] == 0


def test_steady_filter_options_are_checked():
    model = inner_pd_arm()
    with pytest.raises(ParameterError, match="jump_threshold=0.99 needs gain='kalman'"):
        KalmanEstimator(model, 0.02, gain="steady", jump_threshold=0.99)
    with pytest.raises(ParameterError, match="jump_threshold must be a probability"):
        KalmanEstimator(model, 0.02, gain="steady", jump_threshold="sometimes")
    with pytest.raises(slmpc.errors.UnknownOptionError, match="did you mean 'steady'"):
        KalmanEstimator(model, 0.02, gain="stedy")
    assert KalmanEstimator(model, 0.02).jump_threshold == 0.999
    assert KalmanEstimator(model, 0.02, gain="steady").jump_threshold is None
    spec = config.build(_cfg(sensor={"measured": "position"}, estimator={"gain": "steady"}))
    assert spec.controller.estimator.steady


def test_joint_force_scale_is_the_force_matrix_over_the_input_matrix(any_model, rng):
    """Where a model declares ``joint_force_scale`` (rigid arms, the inner PD on any of them),
    ``F(x) = B(x) diag(s)`` at random states, with ``F`` computed apart
    (``joint_force_input``, not from the factorization); the others declare none."""
    scale = any_model.joint_force_scale()
    if scale is None:
        return
    assert scale.shape == (any_model.nu,) == (any_model.position_indices.size,)
    for _ in range(3):
        x = random_state(any_model, rng, 0.5)
        _, B, _ = any_model.factorized(x)
        np.testing.assert_allclose(B * scale, any_model.joint_force_input(x), rtol=1e-10, atol=1e-12)
    for model in (slmpc.robots.two_link(), inner_pd_arm(), slmpc.robots.inner_pd(slmpc.robots.planar_chain(4), kp=8.0, kd=2.0)):
        assert model.joint_force_scale() is not None  # the fast step's models do declare it


def test_steady_filter_fast_step_equals_the_general_step(rng):
    """The step that folds the force into the input (``B (u + s d)``, the estimate written
    by the kernel) against the general compiled step (``F`` made, ``_force_scale`` off), over
    a closed loop on a 4-joint inner-PD chain that hands the filter its factorization."""
    model = slmpc.robots.inner_pd(slmpc.robots.planar_chain(4, m=1.0, l=0.3, lc=0.15), kp=15.0, kd=4.0)
    fast, general = (KalmanEstimator(model, 0.01, gain="steady", disturbance_rate=3.0) for _ in range(2))
    assert fast._force_scale is not None
    general._force_scale = None
    plant = Plant(model, model.goal_state(np.full(4, -0.2)), disturbance=lambda t, x: np.array([0.3, -0.2, 0.1, 0.0]))
    u = model.equilibrium_input(model.goal_state(np.full(4, 0.1)))
    used = 0
    for k in range(200):
        y = plant.x[:4] + 1e-3 * rng.standard_normal(4)
        a = fast.update(y, None if k == 0 else u, None if k == 0 else (fast_x, model.factorized(fast_x)))
        b = general.update(y, None if k == 0 else u)
        used += k > 0
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-11)
        np.testing.assert_allclose(a.d, b.d, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(a.saturated, b.saturated)
        fast_x = a.x
        plant.step(u, 0.01)
    assert used == 199 and np.abs(a.d).max() > 0.05  # it ran the fast step and learned a force


def test_steady_filter_fast_step_names_a_bad_measurement():
    """A NaN measurement in the fast step is refused by name and leaves the estimate as it was."""
    model = inner_pd_arm()
    est = KalmanEstimator(model, 0.02, gain="steady")
    u = model.equilibrium_input(model.goal_state([0.3, 0.2]))
    est.update(np.array([0.3, 0.2]), None)
    est.update(np.array([0.3, 0.2]), u)
    before = est.z.copy()
    with pytest.raises(ParameterError, match="y must be finite"):
        est.update(np.array([np.nan, 0.2]), u)
    np.testing.assert_array_equal(est.z, before)
    assert np.all(np.isfinite(est.update(np.array([0.3, 0.2]), u).x))
