"""Forward and inverse kinematics of URDF arms (slmpc.kinematics), checked against
oracles the module does not use: Pinocchio's full (unreduced) model of the URDF with its
own workspace, MuJoCo's import of the same URDF, finite differences, SciPy's bounded
minimizer and the triangle inequality for the workspace's reach."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

import slmpc  # noqa: E402
from slmpc.errors import (  # noqa: E402
    ArgumentTypeError,
    ParameterError,
    ShapeError,
    UnknownKeywordError,
    UnknownOptionError,
    UnreachableGoalError,
)
from slmpc.kinematics import InverseKinematics, forward, frame_jacobian, joint_goal  # noqa: E402

try:
    from slmpc.models.robot_data import robot_urdf

    PANDA_URDF = robot_urdf("panda_description/urdf/panda.urdf")
except Exception:  # example-robot-data missing
    PANDA_URDF = None
pytestmark = pytest.mark.skipif(PANDA_URDF is None, reason="example-robot-data not installed")

TCP = "panda_hand_tcp"


@pytest.fixture(scope="module")
def panda():
    return slmpc.robots.load("panda")


@pytest.fixture(scope="module")
def full_model():
    """The Panda's whole URDF, fingers included: nothing of the arm's reduced model."""
    return pin.buildModelFromUrdf(str(PANDA_URDF))


def placement(full, arm, q, frame=TCP):
    """``(position, rotation)`` of ``frame`` by ``updateFramePlacements`` on the full model
    (fingers at 0, where the arm locks them)."""
    data = full.createData()
    q_full = pin.neutral(full)
    for name, value in zip(arm.joint_names, q):
        q_full[full.joints[full.getJointId(name)].idx_q] = value
    pin.forwardKinematics(full, data, q_full)
    pin.updateFramePlacements(full, data)
    oMf = data.oMf[full.getFrameId(frame)]
    return oMf.translation.copy(), oMf.rotation.copy()


def angle_between(R_a, R_b) -> float:
    """The rotation angle of ``R_a^T R_b`` [rad], from its trace."""
    return float(np.arccos(np.clip(0.5 * (np.trace(R_a.T @ R_b) - 1.0), -1.0, 1.0)))


def random_configurations(arm, count, seed):
    return np.random.default_rng(seed).uniform(arm.q_min, arm.q_max, size=(count, arm.n))


def within_limits(arm, q) -> bool:
    return bool(np.all(q >= arm.q_min) and np.all(q <= arm.q_max))


# -- forward kinematics and the frame Jacobian ----------------------------------------------

def test_forward_matches_the_full_urdf_model_and_batches(panda, full_model):
    qs = random_configurations(panda, 20, seed=1)
    P, R = forward(panda, qs, TCP)
    assert P.shape == (20, 3) and R.shape == (20, 3, 3)
    for q, p, rot in zip(qs, P, R):
        p_ref, R_ref = placement(full_model, panda, q)
        assert np.allclose(p, p_ref, atol=1e-12) and np.allclose(rot, R_ref, atol=1e-12)
    p0, R0 = forward(panda, qs[0], TCP)
    assert p0.shape == (3,) and R0.shape == (3, 3) and np.array_equal(p0, P[0])
    P_grid, _ = forward(panda, qs.reshape(4, 5, 7), "panda_link4")
    assert P_grid.shape == (4, 5, 3) and np.allclose(P_grid[1, 2], forward(panda, qs[7], "panda_link4")[0])


@pytest.mark.parametrize("frame", [TCP, "panda_link4", "panda_joint6"])
def test_frame_jacobian_against_finite_differences_of_forward(panda, frame):
    h = 1e-6
    for q in random_configurations(panda, 5, seed=2):
        J = frame_jacobian(panda, q, frame)
        assert J.shape == (6, 7)
        fd = np.empty((6, 7))
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = h
            (p_plus, R_plus), (p_minus, R_minus) = forward(panda, q + dq, frame), forward(panda, q - dq, frame)
            fd[:3, j] = (p_plus - p_minus) / (2 * h)
            fd[3:, j] = pin.log3(R_plus @ R_minus.T) / (2 * h)  # world-frame angular velocity
        assert np.allclose(J, fd, atol=1e-7), np.abs(J - fd).max()
    stacked = frame_jacobian(panda, random_configurations(panda, 3, seed=3), frame)
    assert stacked.shape == (3, 6, 7)


# -- inverse kinematics: reachable goals ------------------------------------------------------

def test_100_random_reachable_position_goals_are_reached_well_under_a_millimetre(panda, full_model):
    targets = random_configurations(panda, 100, seed=4)
    goals = np.array([placement(full_model, panda, q)[0] for q in targets])
    ik = InverseKinematics(panda, TCP)
    q_home = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    errors, independent = [], []
    for k, goal in enumerate(goals):
        result = ik.solve(goal, q_near=q_home, seed=k)
        assert within_limits(panda, result.q)
        errors.append(result.position_error)
        independent.append(np.linalg.norm(placement(full_model, panda, result.q)[0] - goal))
    assert max(errors) < 1e-4
    assert max(independent) < 1e-4  # 0.1 mm by the full model's updateFramePlacements
    assert np.allclose(errors, independent, atol=1e-12)


def test_position_and_orientation_goals_are_reached(panda, full_model):
    ik = InverseKinematics(panda, TCP)
    q_near = np.zeros(7)
    for k, q in enumerate(random_configurations(panda, 30, seed=5)):
        p_goal, R_goal = placement(full_model, panda, q)
        result = ik.solve(p_goal, R_goal, q_near=q_near, seed=k)
        p, R = placement(full_model, panda, result.q)
        assert within_limits(panda, result.q)
        assert np.linalg.norm(p - p_goal) < 1e-4 and result.position_error < 1e-4
        assert angle_between(R_goal, R) < 1e-3 and result.orientation_error < 1e-3
        assert np.isclose(angle_between(R_goal, R), result.orientation_error, atol=1e-6)


def test_link7_pose_goals_agree_with_mujoco(panda):
    mujoco = pytest.importorskip("mujoco")
    from slmpc.plants.mujoco import MujocoPlant

    plant = MujocoPlant(panda)
    m, d = plant.mj_model, plant.mj_data
    body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "panda_link7")

    def mujoco_pose(q):
        d.qpos[plant.qpos_index] = q
        mujoco.mj_kinematics(m, d)
        return d.xpos[body].copy(), d.xmat[body].reshape(3, 3).copy()

    ik = InverseKinematics(panda, "panda_link7")
    for k, q in enumerate(random_configurations(panda, 10, seed=6)):
        p_goal, R_goal = mujoco_pose(q)
        result = ik.solve(p_goal, R_goal, seed=k)
        p, R = mujoco_pose(result.q)
        assert np.linalg.norm(p - p_goal) < 1e-4 and angle_between(R_goal, R) < 1e-3


def test_q_near_picks_the_solution_nearest_it(panda, full_model):
    rng = np.random.default_rng(7)
    ik = InverseKinematics(panda, TCP)
    middle = 0.5 * (panda.q_min + panda.q_max)
    for k in range(5):
        q_near = middle + 0.5 * (panda.q_max - panda.q_min) * rng.uniform(-0.6, 0.6, 7)
        nudged = q_near + rng.uniform(-0.03, 0.03, 7)
        goal = placement(full_model, panda, nudged)[0]
        result = ik.solve(goal, q_near=q_near, seed=k)
        # the nudged configuration reaches the goal at |delta| from q_near; the nearest
        # solution is no farther (to second order in delta)
        assert result.distance <= 1.02 * np.linalg.norm(nudged - q_near) + 1e-6
        assert np.isclose(result.distance, np.linalg.norm(result.q - q_near))
        # every start's solution reaches the goal, and none is nearer than the one returned
        assert result.solutions.shape[1] == 7 and np.array_equal(result.solutions[0], result.q)
        distances = np.linalg.norm(result.solutions - q_near, axis=1)
        assert np.all(np.diff(distances) >= 0)
        for q in result.solutions:
            assert np.linalg.norm(placement(full_model, panda, q)[0] - goal) < 1e-4
        assert len(result.solutions) >= 2  # random starts reached it too: a real choice was made


def test_joint_weights_change_which_solution_is_nearest(panda, full_model):
    goal = placement(full_model, panda, random_configurations(panda, 1, seed=8)[0])[0]
    q_near = np.zeros(7)
    plain = InverseKinematics(panda, TCP).solve(goal, q_near=q_near, seed=0)
    weights = np.array([100.0, 1, 1, 1, 1, 1, 1])
    weighted = InverseKinematics(panda, TCP, joint_weights=weights).solve(goal, q_near=q_near, seed=0)
    assert np.isclose(weighted.distance, np.sqrt(weights @ (weighted.q - q_near) ** 2))
    # the same starts reach the same solutions, ranked by another distance ...
    assert len(plain.solutions) >= 2
    assert sorted(map(tuple, weighted.solutions)) == sorted(map(tuple, plain.solutions))
    # ... so the first joint moves no more: 100 a^2 + r_a <= 100 b^2 + r_b and
    # a^2 + r_a >= b^2 + r_b give a^2 <= b^2
    assert abs(weighted.q[0] - q_near[0]) <= abs(plain.q[0] - q_near[0]) + 1e-12


def test_seeded_solves_repeat_and_the_first_start_is_q_near(panda, full_model):
    goal = placement(full_model, panda, random_configurations(panda, 1, seed=9)[0])[0]
    ik = InverseKinematics(panda, TCP)
    a, b = ik.solve(goal, seed=3), ik.solve(goal, seed=3)
    assert np.array_equal(a.q, b.q) and a.restart == b.restart and a.total_iterations == b.total_iterations
    assert a.starts == 12
    # a goal already met at q_near: the first start wins at once
    q_near = random_configurations(panda, 1, seed=10)[0]
    at = ik.solve(placement(full_model, panda, q_near)[0], q_near=q_near, stop_at_first=True)
    assert at.restart == 0 and at.starts == 1 and at.iterations == 0 and np.array_equal(at.q, q_near)


def test_joint_goal_is_the_configuration_for_a_task_space_goal(panda, full_model):
    cmd = slmpc.robots.inner_pd(panda, kp=20.0, kd=5.0)  # a wrapped arm is accepted as the arm
    q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    goal = [0.45, 0.2, 0.4]
    q = joint_goal(cmd, goal, TCP, q_near=q0)
    assert q.shape == (7,) and within_limits(panda, q)
    assert np.linalg.norm(placement(full_model, panda, q)[0] - goal) < 1e-4
    assert np.array_equal(q, joint_goal(panda, goal, TCP, q_near=q0))
    R_down = np.diag([1.0, -1.0, -1.0])  # the hand pointing straight down
    q_down = joint_goal(panda, goal, TCP, q_near=q0, orientation=R_down)
    p, R = placement(full_model, panda, q_down)
    assert np.linalg.norm(p - goal) < 1e-4 and angle_between(R_down, R) < 1e-3


# -- unreachable goals --------------------------------------------------------------------

def test_a_goal_3_m_away_raises_with_the_closest_distance(panda):
    from scipy.optimize import minimize

    goal = np.array([0.0, 3.0, 0.333])
    with pytest.raises(UnreachableGoalError, match=r"goal position \[0\.0, 3\.0, 0\.333\] m is not reachable .* "
                                                   r"closest the frame came is 2\.\d+ m away") as info:
        InverseKinematics(panda, TCP).solve(goal, seed=0)
    err = info.value
    assert isinstance(err, ParameterError) and isinstance(err, ValueError)
    assert err.q.shape == (7,) and within_limits(panda, err.q)
    assert np.isclose(np.linalg.norm(forward(panda, err.q, TCP)[0] - goal), err.closest_distance, atol=1e-12)
    assert np.array_equal(err.goal, goal) and err.orientation_error is None
    # lower bound: every point the TCP reaches lies within the sum of the link offsets
    # after the shoulder (joints 1 and 2 meet at [0, 0, 0.333]) of the shoulder
    m = panda.pin_model
    shoulder = m.jointPlacements[1].translation + m.jointPlacements[2].translation
    reach = sum(np.linalg.norm(m.jointPlacements[j].translation) for j in range(3, m.njoints))
    reach += np.linalg.norm(m.frames[m.getFrameId(TCP)].placement.translation)
    assert err.closest_distance >= np.linalg.norm(goal - shoulder) - reach
    # upper reference: SciPy's bounded quasi-Newton minimum of the distance, from 5 starts
    bounds = list(zip(panda.q_min, panda.q_max))
    best = min(minimize(lambda q: np.linalg.norm(forward(panda, q, TCP)[0] - goal), q0, method="L-BFGS-B",
                        bounds=bounds).fun for q0 in random_configurations(panda, 5, seed=11))
    assert err.closest_distance <= best + 1e-4
    assert abs(err.closest_distance - best) < 1e-3
    # the error pickles with its attributes (tuning workers send errors between processes)
    again = pickle.loads(pickle.dumps(err))
    assert again.closest_distance == err.closest_distance and np.array_equal(again.q, err.q)


def test_an_unreachable_orientation_names_both_errors():
    # a planar chain turns about z only: every frame's rotation is Rz(theta), and a goal
    # rotated a quarter turn about x is pi/2 from all of them, at any position
    from slmpc.models.urdf import planar_chain_urdf

    arm = slmpc.robots.from_urdf(planar_chain_urdf(slmpc.robots.planar_chain(2, l=[0.8, 0.5])))
    quarter_about_x = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    with pytest.raises(UnreachableGoalError, match=r"with the given orientation .* orientation error of 1\.57 rad "
                                                   r"\(tolerance 0\.0001 m, 0\.001 rad\)") as info:
        InverseKinematics(arm, "link2").solve([0.0, 0.8, 0.0], quarter_about_x, seed=0)
    assert info.value.orientation_error >= np.pi / 2 - 1e-9
    assert info.value.closest_distance < 1e-4  # the position itself is reachable (link 1 straight up)


# -- bad input -------------------------------------------------------------------------------

def test_bad_inputs_raise_typed_errors_naming_the_argument(panda):
    ik = InverseKinematics(panda, TCP)
    with pytest.raises(ShapeError, match=r"position has shape \(2,\), expected \(3,\)"):
        ik.solve([0.3, 0.2])
    with pytest.raises(ShapeError, match=r"orientation has shape \(3,\), expected \(3, 3\)"):
        ik.solve([0.3, 0.2, 0.5], orientation=[0.0, 0.0, 1.0])
    with pytest.raises(ParameterError, match=r"orientation must be a rotation matrix"):
        ik.solve([0.3, 0.2, 0.5], orientation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ShapeError, match=r"q_near has shape \(6,\), expected \(7,\)"):
        ik.solve([0.3, 0.2, 0.5], q_near=np.zeros(6))
    with pytest.raises(ParameterError, match=r"position must be finite"):
        ik.solve([0.3, np.nan, 0.5])
    with pytest.raises(ParameterError, match=r"restarts must be >= 0, got -1"):
        ik.solve([0.3, 0.2, 0.5], restarts=-1)
    with pytest.raises(ArgumentTypeError, match=r"seed must be None or an integer"):
        ik.solve([0.3, 0.2, 0.5], seed=1.5)
    with pytest.raises(UnknownKeywordError, match=r"did you mean 'q_near'"):
        ik.solve([0.3, 0.2, 0.5], q_neer=np.zeros(7))
    with pytest.raises(ShapeError, match=r"q has shape \(3,\), expected \(7,\) or \(\.\.\., 7\).*panda_joint1"):
        forward(panda, np.zeros(3), TCP)
    with pytest.raises(ParameterError, match=r"tolerance must be a finite number > 0, got 0.0"):
        InverseKinematics(panda, TCP, tolerance=0.0)
    with pytest.raises(ShapeError, match=r"joint_weights has shape \(2,\), expected \(7,\)"):
        InverseKinematics(panda, TCP, joint_weights=[1.0, 2.0])


def test_an_unknown_frame_names_the_closest_and_a_few_valid_ones(panda):
    with pytest.raises(UnknownOptionError, match=r"unknown frame 'panda_hnad_tcp' \(did you mean 'panda_hand_tcp'\?\);"
                                                 r" panda has 26 frames, among them 'panda_hand_tcp'"):
        InverseKinematics(panda, "panda_hnad_tcp")
    with pytest.raises(UnknownOptionError, match=r"unknown frame 'tool0'"):
        forward(panda, np.zeros(7), "tool0")
    with pytest.raises(ArgumentTypeError, match=r"frame must be a frame name \(str\), got int 7"):
        frame_jacobian(panda, np.zeros(7), 7)


def test_a_model_without_a_urdf_is_refused():
    with pytest.raises(ArgumentTypeError, match=r"model must be a URDF arm .* got TwoLink"):
        InverseKinematics(slmpc.robots.two_link(), "tip")
    soft = slmpc.robots.load("king_louie_arm")
    with pytest.raises(ArgumentTypeError, match=r"got SoftArm"):
        forward(soft, np.zeros(soft.n), "tip")
