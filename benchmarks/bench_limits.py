"""Joint limits on the 7-joint chain: solve time with and without them, and how far the arm
and the prediction cross them.

    python benchmarks/bench_limits.py [--steps N] [--output PATH]

The chain of ``benchmarks/bench_qp.py`` (``planar_chain(7)`` under the inner PD, dt 0.02 s,
H = 50, S = 10, the same start, goal and weights), with a constant torque the controller
does not know pushing joint 1 up, and the limits ``q_1 <= 0.3`` rad (the goal asks for
0.4: the limit stays active) and ``|q'| <= 1`` rad/s on every joint (active while the arm
moves). Each configuration runs the same closed loop; each is timed on the same machine
in the same run, the first step (compilation, set-up) left out. Reported per
configuration: the solve time (``SolveResult.solve_time``: condensing, solve, prediction)
median and p99, interior-point iterations, the share of steps solved, the largest
violation of the measured state and of the applied predictions, the largest multiplier of
the limits (the penalty is exact while ``rho`` exceeds it), the final position error.
Wall-clock times and the thread CPU time of the solve (``cpu p99``: immune to
preemption on a loaded machine) are both reported; ``ratio`` is the CPU-time median against
the same configuration without limits. Writes ``benchmarks/results/limits.json``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import slmpc  # noqa: E402
from slmpc.bench import results_dir  # noqa: E402
from slmpc.bench.qp import DT, HORIZON, N_LINKS, SEGMENTS, CpuTimed, arm, environment, start_and_goal, stats  # noqa: E402
from slmpc.simulation.plant import Plant  # noqa: E402
from slmpc.simulation.sensor import disturbance_profile  # noqa: E402

Q_MAX_1 = 0.3
QD_MAX = 1.0
#: name -> (linearization, solver, limits, solver options)
CONFIGS = {
    "CT-QP": ("coupled_torque", "qp", "none", {}),
    "CT-QP soft": ("coupled_torque", "qp", "soft", {}),
    "CT-QP hard": ("coupled_torque", "qp", "hard", {}),
    "FS-QP": ("fixed_state", "qp", "none", {}),
    "FS-QP soft": ("fixed_state", "qp", "soft", {}),
    "FS-QP hard": ("fixed_state", "qp", "hard", {}),
    "CT-GA": ("coupled_torque", "ga", "none", dict(population=64, generations=20)),
    "CT-GA soft": ("coupled_torque", "ga", "soft", dict(population=64, generations=20)),
}


def limits_of(limits: str) -> dict:
    if limits == "none":
        return {}
    return dict(limits=limits, q_max=np.where(np.arange(N_LINKS) == 0, Q_MAX_1, np.inf), qd_max=QD_MAX)


def run_config(linearization, solver, limits, options, steps, push) -> dict:
    """One closed loop: times, iterations, statuses and violations per step."""
    n = N_LINKS
    mpc = slmpc.MPC(arm(), linearization=linearization, solver=solver, dt=DT, horizon=HORIZON, segments=SEGMENTS,
                    Q=[100.0] * n + [1.0] * n, R=0.01, **limits_of(limits), **options)
    timed = mpc.solver = CpuTimed(mpc.solver)
    x0, goal = start_and_goal()
    plant = Plant(arm(), x0, substeps=10, disturbance=disturbance_profile("constant", value=[push] + [0.0] * (n - 1)))
    x = plant.x
    X = [x]
    solve_ms, multipliers = [], []
    wall = time.perf_counter()
    for _ in range(steps):
        u = mpc.step(x, goal)
        record, result = mpc.records[-1], mpc.last_result
        solve_ms.append(record.solve_time * 1e3)
        if record.success and result is not None and "limit_multiplier" in result.info:
            multipliers.append(result.info["limit_multiplier"])
        x = plant.step(u, DT)
        X.append(x)
    wall = time.perf_counter() - wall
    X = np.array(X)
    # violations of the same limits whether the controller knew them or not
    lo = np.r_[np.full(n, -np.inf), np.full(n, -QD_MAX)]
    hi = np.r_[np.where(np.arange(n) == 0, Q_MAX_1, np.inf), np.full(n, QD_MAX)]
    measured = slmpc.problem.limits.violation(X, lo, hi)
    predicted = [r.predicted_limit_violation for r in mpc.records if r.predicted_limit_violation is not None]
    predicted = np.array(predicted) if predicted else np.zeros((1, 2 * n))
    return {
        "linearization": linearization, "solver": solver, "limits": limits, "options": options, "steps": steps,
        "first_solve_ms": solve_ms[0], "solve_ms": stats(np.array(solve_ms[1:])),
        "solve_cpu_ms": stats(np.array(timed.cpu_ms[1:])),
        "iterations_median": float(np.median([r.iterations for r in mpc.records[1:]])),
        "solved_share": float(np.mean([r.success for r in mpc.records])), "fallbacks": mpc.fallbacks,
        "max_position_violation": float(measured[:, :n].max()),
        "max_velocity_violation": float(measured[:, n:].max()),
        "max_predicted_violation": float(predicted.max()),
        "max_multiplier": float(max(multipliers)) if multipliers else None,  # the QP's
        "final_position_error": float(np.linalg.norm((X[-1] - goal)[:n])),
        "wall_s": wall,
    }


def print_table(results: dict, push: float) -> None:
    print(f"planar_chain({N_LINKS}) + inner PD, H {HORIZON}, S {SEGMENTS}, dt {DT}; {push} N m on joint 1; "
          f"limits q_1 <= {Q_MAX_1}, |q'| <= {QD_MAX}")
    header = (f"{'configuration':13s} {'median ms':>9s} {'p99 ms':>8s} {'cpu med':>8s} {'cpu p99':>8s} {'ratio':>6s} "
              f"{'iters':>5s} {'solved':>6s} "
              f"{'q viol':>7s} {'qd viol':>7s} {'pred viol':>9s} {'max mult':>9s} {'|q err|':>7s}")
    print(header)
    print("-" * len(header))
    for name, r in results.items():
        base = results.get(name.replace(" soft", "").replace(" hard", ""))
        ratio = r["solve_cpu_ms"]["median"] / base["solve_cpu_ms"]["median"] if base else float("nan")
        mult = "-" if r["max_multiplier"] is None else f"{r['max_multiplier']:9.3g}"
        print(f"{name:13s} {r['solve_ms']['median']:9.3f} {r['solve_ms']['p99']:8.3f} {r['solve_cpu_ms']['median']:8.3f} "
              f"{r['solve_cpu_ms']['p99']:8.3f} {ratio:6.1f} "
              f"{r['iterations_median']:5.0f} {r['solved_share']:6.1%} {r['max_position_violation']:7.4f} "
              f"{r['max_velocity_violation']:7.4f} {r['max_predicted_violation']:9.2e} {mult:>9s} "
              f"{r['final_position_error']:7.4f}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="closed-loop control steps per configuration")
    parser.add_argument("--push", type=float, default=5.0, help="constant torque on joint 1 [N m]")
    parser.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS), metavar="NAME")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args(argv)
    results = {name: run_config(*CONFIGS[name], args.steps, args.push) for name in args.configs}
    print_table(results, args.push)
    out = {"environment": environment(), "arm": f"planar_chain({N_LINKS}) + inner_pd", "horizon": HORIZON,
           "segments": SEGMENTS, "dt": DT, "push": args.push, "q_max_1": Q_MAX_1, "qd_max": QD_MAX,
           "results": results}
    path = args.output or results_dir() / "limits.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2, default=float))
    print("wrote", path)
    return out


if __name__ == "__main__":
    main()
