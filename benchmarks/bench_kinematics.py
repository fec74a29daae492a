"""Inverse kinematics of the Panda's hand (``panda_hand_tcp``): accuracy, time, starts.

    python benchmarks/bench_kinematics.py [--position-goals N] [--pose-goals N] [--output PATH]

Goals are the forward kinematics of configurations drawn uniformly within the joint
limits (seeded), computed on Pinocchio's full model of the URDF, which the solver does not
use; the errors are measured on that model too. Each goal is solved from the Panda's home
configuration twice, back to back: every start run (the default, the solution nearest
``q_near``) and ``stop_at_first``. Writes ``benchmarks/results/kinematics.json``.
"""

import argparse
import json
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

import slmpc  # noqa: E402
from slmpc.bench import results_dir  # noqa: E402
from slmpc.errors import UnreachableGoalError  # noqa: E402
from slmpc.kinematics import InverseKinematics  # noqa: E402
from slmpc.models.robot_data import robot_urdf  # noqa: E402
from slmpc.reporting import console, machine_info, print_table, to_jsonable  # noqa: E402

FRAME = "panda_hand_tcp"
HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])


def full_model_pose(full, arm, q):
    """``(position, rotation)`` of ``FRAME`` on the unreduced model (fingers at 0)."""
    data = full.createData()
    q_full = pin.neutral(full)
    for name, value in zip(arm.joint_names, q):
        q_full[full.joints[full.getJointId(name)].idx_q] = value
    pin.framesForwardKinematics(full, data, q_full)
    oMf = data.oMf[full.getFrameId(FRAME)]
    return oMf.translation.copy(), oMf.rotation.copy()


def measure(arm, full, count: int, seed: int, orientation: bool) -> dict:
    """Solve ``count`` goals in both modes; per mode the errors, times and starts."""
    ik = InverseKinematics(arm, FRAME)
    targets = np.random.default_rng(seed).uniform(arm.q_min, arm.q_max, size=(count, arm.n))
    modes = {"all starts": False, "stop_at_first": True}
    rows = {mode: {"position_error": [], "orientation_error": [], "time": [], "restart": [], "starts": [],
                   "distance": [], "failures": 0, "orientation": orientation} for mode in modes}
    for k, target in enumerate(targets):
        p_goal, R_goal = full_model_pose(full, arm, target)
        for mode, stop in modes.items():
            t0 = time.perf_counter()
            try:
                result = ik.solve(p_goal, R_goal if orientation else None, q_near=HOME, seed=k, stop_at_first=stop)
            except UnreachableGoalError:
                rows[mode]["failures"] += 1
                continue
            elapsed = time.perf_counter() - t0
            p, R = full_model_pose(full, arm, result.q)
            angle = np.arccos(np.clip(0.5 * (np.trace(R_goal.T @ R) - 1.0), -1.0, 1.0))
            row = rows[mode]
            row["position_error"].append(float(np.linalg.norm(p - p_goal)))
            row["orientation_error"].append(float(angle))
            row["time"].append(elapsed)
            row["restart"].append(result.restart)
            row["starts"].append(result.starts)
            row["distance"].append(result.distance)
    return rows


def summary(rows: dict) -> dict:
    """Max and median errors, median and p99 time, the winning starts."""
    out = {}
    for mode, row in rows.items():
        t = np.array(row["time"])
        out[mode] = {
            "solved": len(t), "failures": row["failures"],
            "position_error_max": max(row["position_error"]), "position_error_median": np.median(row["position_error"]),
            "orientation_error_max": max(row["orientation_error"]) if row["orientation"] else None,
            "distance_to_q_near_median": np.median(row["distance"]),
            "time_median_ms": 1e3 * np.median(t), "time_p99_ms": 1e3 * np.percentile(t, 99),
            "won_by_q_near_start": int(np.sum(np.array(row["restart"]) == 0)),
            "winning_restart_max": int(max(row["restart"])),
            "starts_median": float(np.median(row["starts"])), "starts_max": int(max(row["starts"])),
        }
    return out


def print_summary(results: dict) -> None:
    rows = []
    for goals, modes in results.items():
        for mode, s in modes.items():
            rows.append([goals, mode, f"{s['solved']}/{s['solved'] + s['failures']}",
                         f"{s['position_error_max']:.2e}", f"{s['position_error_median']:.2e}",
                         "-" if s["orientation_error_max"] is None else f"{s['orientation_error_max']:.2e}",
                         f"{s['distance_to_q_near_median']:.3f}", f"{s['time_median_ms']:.2f}", f"{s['time_p99_ms']:.2f}",
                         f"{s['won_by_q_near_start']}", f"{s['winning_restart_max']}",
                         f"{s['starts_median']:g} / {s['starts_max']}"])
    print_table(console(), f"inverse kinematics of {FRAME} (errors on the full URDF model)",
                ["goals", "mode", "reached", "max |dp| m", "median |dp| m", "max angle rad", "median |q - q_near| rad", "median ms", "p99 ms",
                 "won by q_near start", "latest winning restart", "starts median / max"], rows, left=(0, 1))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--position-goals", type=int, default=100)
    parser.add_argument("--pose-goals", type=int, default=400)
    parser.add_argument("--output", default=None)
    args = parser.parse_args()
    arm = slmpc.robots.load("panda")
    full = pin.buildModelFromUrdf(str(robot_urdf("panda_description/urdf/panda.urdf")))
    results = {
        f"{args.position_goals} position goals": summary(measure(arm, full, args.position_goals, 0, False)),
        f"{args.pose_goals} pose goals": summary(measure(arm, full, args.pose_goals, 1, True)),
    }
    print_summary(results)
    path = args.output or results_dir() / "kinematics.json"
    with open(path, "w") as fh:
        json.dump(to_jsonable({"machine": machine_info(commit=True), "frame": FRAME, "q_near": HOME,
                               "results": results}), fh, indent=2)
    print("wrote", path)
