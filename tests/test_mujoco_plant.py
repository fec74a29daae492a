"""MujocoPlant: the Plant interface, the inner PD at the plant rate, options and errors."""

from __future__ import annotations

import numpy as np
import pytest

from slmpc._optional import prefer_headless_gl

prefer_headless_gl()  # MuJoCo reads MUJOCO_GL once, at its first import: EGL when there is no display

mujoco = pytest.importorskip("mujoco")

import slmpc  # noqa: E402
from slmpc.errors import ArgumentTypeError, NonFiniteStateError, ShapeError, UnknownOptionError  # noqa: E402
from slmpc.plants import MujocoPlant, planar_mjcf  # noqa: E402

X0 = np.array([-1.2, 0.5, 0.0, 0.0])


def _pd_model():
    return slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)


def test_interface_matches_plant():
    model = _pd_model()
    plant = MujocoPlant(model, X0, substeps=4)
    assert plant.model is model and plant.nx == 4
    assert np.array_equal(plant.x, X0) and plant.t == 0.0
    x = plant.step(np.array([0.3, 0.8]), 0.02)
    assert x.shape == (4,) and np.array_equal(x, plant.x)
    assert plant.t == pytest.approx(0.02)
    assert plant.mj_model.opt.timestep == pytest.approx(0.005)
    plant.x = np.zeros(4)
    plant.t = 0.0
    assert np.array_equal(plant.x, np.zeros(4)) and plant.t == 0.0
    plant.reset(X0)
    assert np.array_equal(plant.x, X0) and plant.t == 0.0
    assert "MujocoPlant" in repr(plant)


def test_derivative_is_the_models_and_leaves_the_state(rng):
    """The shared MuJoCo plant base gives the rigid plant the soft plant's ``derivative``:
    MuJoCo's x' equals slmpc's dynamics, and the plant's own state is untouched."""
    model = _pd_model()
    plant = MujocoPlant(model, X0)
    x, u = rng.uniform(-1, 1, 4), rng.uniform(-1, 1, 2)
    np.testing.assert_allclose(plant.derivative(x, u), model.dynamics(x, u), rtol=1e-9, atol=1e-9)
    assert np.array_equal(plant.x, X0) and plant.act_index.size == 0


def test_inner_pd_runs_at_the_plant_rate():
    """Each substep holds tau = Kp (q_cmd - q) - Kd q' + g_hat(q) from that substep's
    state: one substep's torque is exactly the PD of the state it started from, and the
    run converges (first order in the substep) to the continuous PD of slmpc's model."""
    model = _pd_model()
    u = np.array([0.3, 0.8])
    plant = MujocoPlant(model, X0, substeps=1)
    plant.step(u, 0.001)
    assert np.allclose(plant.tau, model.torque(X0, u), rtol=0, atol=1e-14)
    reference = slmpc.Plant(model, X0, substeps=50)
    for _ in range(25):
        xr = reference.step(u, 0.02)
    gaps = []
    for substeps in (10, 100):
        p = MujocoPlant(model, X0, substeps=substeps)
        for _ in range(25):
            xm = p.step(u, 0.02)
        gaps.append(np.abs(xm - xr).max())
    assert gaps[1] < gaps[0] / 5          # ~10x smaller for 10x more substeps (zero-order hold)
    assert gaps[1] < 1e-3


def test_inputs_are_clipped_to_the_model_bounds():
    arm = slmpc.robots.two_link(tau_max=2.0)
    plant = MujocoPlant(arm, X0)
    plant.step(np.array([50.0, -50.0]), 0.01)
    assert np.allclose(plant.tau, [2.0, -2.0])
    clipped = MujocoPlant(arm, X0)
    clipped.step(np.array([2.0, -2.0]), 0.01)
    assert np.array_equal(plant.x, clipped.x)


def test_disturbance_is_an_external_joint_torque():
    arm = slmpc.robots.two_link()
    w = np.array([0.7, -0.4])
    pushed = MujocoPlant(arm, X0, disturbance=lambda t, x: w)
    shifted = MujocoPlant(arm, X0)
    for _ in range(10):
        a = pushed.step(np.zeros(2), 0.01)
        b = shifted.step(w, 0.01)
    assert np.allclose(a, b, atol=1e-12)
    ours = slmpc.Plant(arm, X0, disturbance=lambda t, x: w)
    for _ in range(10):
        c = ours.step(np.zeros(2), 0.01)
    assert np.allclose(a, c, atol=1e-10)


def test_joint_limits_and_contacts_are_options():
    pytest.importorskip("pinocchio")
    from slmpc.models.urdf import planar_chain_urdf

    arm = slmpc.robots.from_urdf(planar_chain_urdf(slmpc.robots.one_link(), limit=0.5), gravity=[0, -9.81, 0])
    free = MujocoPlant(arm, np.array([0.4, 0.0]))
    limited = MujocoPlant(arm, np.array([0.4, 0.0]), joint_limits=True)
    for _ in range(50):
        free.step(np.array([20.0]), 0.01)
        limited.step(np.array([20.0]), 0.01)
    assert free.x[0] > 1.0                 # driven far past the 0.5 rad limit
    assert limited.x[0] < 0.6              # the limit constraint holds it near 0.5
    contacts = MujocoPlant(arm, np.zeros(2), contacts=True)
    assert not contacts.mj_model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    assert free.mj_model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONTACT)


def test_simulate_accepts_a_mujoco_plant_and_resets_it():
    model = _pd_model()
    plant = MujocoPlant(model, np.zeros(4))
    plant.step(np.zeros(2), 0.1)
    ctrl = slmpc.Setpoint(model, dt=0.02)
    result = slmpc.simulate(plant, ctrl, X0, np.array([0.3, 0.8, 0, 0]), 0.2)
    assert np.array_equal(result.x[0], X0)         # simulate set the plant's state
    assert plant.t == pytest.approx(0.2)
    assert result.steps == 10


def test_errors_name_the_argument():
    with pytest.raises(ArgumentTypeError, match="plant model must be an slmpc Model, got str"):
        MujocoPlant("two_link")
    with pytest.raises(ArgumentTypeError, match="MujocoPlant needs a rigid arm"):
        MujocoPlant(slmpc.robots.counterexample())
    with pytest.raises(ArgumentTypeError, match="disturbance must be a callable"):
        MujocoPlant(slmpc.robots.two_link(), disturbance=3.0)
    with pytest.raises(UnknownOptionError, match="unknown integrator 'rk5'.*did you mean 'rk4'"):
        MujocoPlant(slmpc.robots.two_link(), integrator="rk5")
    plant = MujocoPlant(slmpc.robots.two_link())
    with pytest.raises(ShapeError, match=r"x0 has shape \(3,\), expected \(4,\)"):
        plant.x = np.zeros(3)
    with pytest.raises(NonFiniteStateError, match="x0 holds non-finite values"):
        plant.x = np.array([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ArgumentTypeError, match="arm must be a PlanarChain"):
        planar_mjcf(slmpc.robots.counterexample())


@pytest.mark.parametrize("integrator", ["euler", "implicit", "implicitfast"])
def test_other_integrators_track_rk4(integrator):
    arm = slmpc.robots.two_link()
    rk4 = MujocoPlant(arm, X0, substeps=20)
    other = MujocoPlant(arm, X0, substeps=20, integrator=integrator)
    for _ in range(20):
        a = rk4.step(np.zeros(2), 0.01)
        b = other.step(np.zeros(2), 0.01)
    assert np.abs(a - b).max() < 5e-2       # first-order methods, 0.5 ms steps, 0.2 s
    assert np.abs(a - b).max() > 0          # and they are different methods


def test_steady_gain_filter_holds_the_panda_with_a_wrong_model():
    """Offset-free MPC with the steady-state filter on the Panda in MuJoCo whose links are
    15 % heavier than the controller's model, angles with 1e-3 rad noise: the issue's
    final error (< 5e-3 rad) and jitter at rest (< 2e-3 rad RMS)."""
    pytest.importorskip("pinocchio")
    from slmpc.bench.offset_free import _outcome
    from slmpc.estimation import KalmanEstimator
    from slmpc.plants import mujoco_plant
    from slmpc.simulation import Sensor

    model = slmpc.robots.inner_pd(slmpc.robots.load("panda"), kp=20.0, kd=6.0)
    heavy = slmpc.robots.inner_pd(slmpc.robots.load("panda", mass_scale=1.15), kp=20.0, kd=6.0,
                                  gravity_compensation=model.arm)
    x0 = model.goal_state([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    goal = model.goal_state([0.5, -0.3, 0.3, -1.8, 0.4, 1.9, 0.3])
    ctrl = slmpc.MPC(model, linearization="fixed_state", solver="qp", dt=0.02, horizon=25, segments=5,
                     Q=[100.0] * 7 + [10.0] * 7, R=0.01,
                     estimator=KalmanEstimator(model, 0.02, gain="steady", disturbance_rate=3.0))
    plant = mujoco_plant(heavy, x0)
    res = slmpc.simulate(plant, ctrl, x0, goal, 6.0, sensor=Sensor(heavy, measured="position", noise=1e-3, seed=0))
    out = _outcome(res)
    assert out["final_error"] < 5e-3 and out["jitter_rms"] < 2e-3 and out["fallbacks"] == 0
