"""The condensed step QP solved by each QP package: time, accuracy and GFLOP/s.

Step QPs are sampled from closed loops, so they carry real states, warm starts and
active bounds: each task runs ``MPC(solver="qp")`` (batched backend: an exact solver,
so the warm starts are the shifted optima any exact backend would hand itself) under
every linearization, reaching a goal and then, half way through the steps, going back
to the start (a new goal makes the shifted plan a poor start for a few steps), with the
input limited to a command box around the motion (the start-goal range of each joint
widened by a margin); it records each step's problem and the warm start the MPC handed
the solver. Tasks:

- ``chain7``: ``planar_chain(7)`` (m 1, l 0.3, lc 0.15, inertia 0.01, friction 0.1)
  under the inner PD (kp 20, kd 5), between -0.3 and 0.2 rad on every joint, dt
  0.01 s, H = 50, S = 10: Fixed State and Taylor give one block of 70 variables,
  Coupled Torque 7 blocks of 10;
- ``two_link``: the two-link arm under the inner PD (kp 20, kd 5), dt 0.02 s, H = 50,
  S = 10 (20 variables; 2 blocks of 10);
- ``panda``: the Panda (Pinocchio) under the inner PD (kp 20, kd 6), the reach of
  ``examples/panda_reach.toml`` and back, dt 0.02 s, H = 25, S = 5 (35 variables;
  7 blocks of 5).

Every step QP is condensed once by the compiled kernel (timed: the condensing part of
the step) and then solved, in closed-loop order so that warm starts carry over, by
each peer in its strongest form: set up once, updated each step, warm-started:

- ``batched``: slmpc's compiled projected Newton (``box_qp_blocks``);
- ``osqp``: OSQP as ``QPSolver(backend="osqp")`` runs it (one problem, blocks on the
  diagonal, updated and warm-started from the shifted plan);
- ``daqp``, ``piqp``, ``proxqp``: ``slmpc.solvers._dense_backends``.

Every class is measured twice: ``warm`` as above, and ``cold``: every QP from the
goal's input on every segment (``QPSolver``'s cold start) and every peer told so (DAQP
with an empty active set, OSQP and ProxQP without their previous solution), as with
``warm_start=False`` or on the first step after a reset.

Each solution is checked against a certified optimum (:func:`certified_optimum`):
a peer is *correct* on a class when it solved every QP with a cost gap
``(J(z) - J*) / (1 + |J*|)`` of at most ``GAP_TOL`` (relative to the step's cost, or
absolute where that cost is below one, as near the goal, where it falls to 1e-10 and
rounding alone would make a relative gap large) and bounds violated by at most
``BOUND_TOL`` (before the clipping that ``QPSolver`` applies); a peer that is not
correct does not win. The whole ``QPSolver.solve`` (condense, solve, roll out; the
batched backend's fused kernel) is timed too, for the backends ``QPSolver`` offers.

Times: ``--passes`` passes over each class's sequence, the peers in turns, each pass
with fresh workspaces; per QP the fastest pass (the least disturbed on a shared
machine), then the median and the 99th percentile over the QPs but the first (where
the workspaces are set up). GFLOP/s: the counted flops of the step
(:mod:`slmpc.analysis.qp_flops`: condensing plus the last exact solve) over the step's
time, median over the QPs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

#: a peer's answer is correct within these
GAP_TOL = 1e-6
BOUND_TOL = 1e-6
LINEARIZATIONS = ("fixed_state", "taylor", "coupled_torque")
PEERS = ("batched", "osqp", "daqp", "piqp", "proxqp")
#: (eps_abs, eps_rel) of the iterative peers that QPSolver does not run (OSQP runs at
#: QPSolver's defaults): PIQP's own defaults; ProxQP's relative test scales with the
#: norms of the data, which are large here (eps_rel = 1e-7 stopped it 0.5 % above the
#: optimum), so it runs on an absolute tolerance alone, as by its default
PEER_EPS = {"piqp": (1e-8, 1e-9), "proxqp": (1e-8, 0.0)}
#: QPSolver backends timed end to end
SOLVER_BACKENDS = ("batched", "osqp", "daqp", "auto")


@dataclass(frozen=True)
class Task:
    """A closed loop whose step QPs are sampled."""

    robot: str
    dt: float
    horizon: int
    segments: int
    steps: int  # closed-loop steps, half towards the goal and half back to the start
    margin: float  # [rad] of the command box around the motion

    def model_start_goal(self):
        """``(model, x0, goal)``: the inner-PD model with its command box."""
        import slmpc

        if self.robot == "chain7":
            arm = slmpc.robots.planar_chain(7, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
            q0, qg, gains = np.full(7, -0.3), np.full(7, 0.2), (20.0, 5.0)
        elif self.robot == "two_link":
            arm = slmpc.robots.two_link()
            q0, qg, gains = np.array([-1.2, 0.5]), np.array([0.3, 0.8]), (20.0, 5.0)
        else:
            arm = slmpc.robots.load("panda")
            q0 = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
            qg, gains = np.array([0.5, -0.3, 0.3, -1.8, 0.4, 1.9, 0.3]), (20.0, 6.0)
        box = np.minimum(q0, qg) - self.margin, np.maximum(q0, qg) + self.margin
        model = slmpc.robots.inner_pd(arm, kp=gains[0], kd=gains[1], q_min=box[0], q_max=box[1])
        return model, model.goal_state(q0), model.goal_state(qg)

    def weights(self, n: int) -> dict:
        """The MPC's ``Q`` and ``R`` for ``n`` joints."""
        velocity = 10.0 if self.robot == "panda" else 1.0
        return dict(Q=[100.0] * n + [velocity] * n, R=0.01)


TASKS = {
    "chain7": Task("chain7", 0.01, 50, 10, 300, 0.2),
    "two_link": Task("two_link", 0.02, 50, 10, 200, 0.2),
    "panda": Task("panda", 0.02, 25, 5, 200, 0.1),
}


@dataclass
class StepQP:
    """One sampled step: its problem, the MPC's warm start and the condensed QP."""

    problem: object
    warm: np.ndarray | None
    P: np.ndarray
    q: np.ndarray
    const: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    z0: np.ndarray
    condense_s: float = float("inf")


class _Recorder:
    """Wraps the MPC's solver and keeps each step's problem and warm start."""

    def __init__(self, solver):
        self.solver = solver
        self.steps: list = []

    def solve(self, problem, warm=None, **kwargs):
        self.steps.append((problem, None if warm is None else np.array(warm)))
        return self.solver.solve(problem, warm=warm, **kwargs)

    def __getattr__(self, name):
        if name == "solver":
            raise AttributeError(name)
        return getattr(self.solver, name)


def condensed(problem):
    """``(P, q, const, lo, hi)`` of ``problem`` by the compiled kernel."""
    from slmpc.solvers.qp import _kernels, segment_layout

    m, S = problem.model, problem.segments
    P, q, const = _kernels().condense_blocks(m.Ad, m.Bd, m.cd, problem.x0, problem.x_refs, problem.u_refs, problem.Q,
                                             problem.R, problem.Q_f, segment_layout(problem.horizon, S)[0], S)
    return P, q, const, np.tile(problem.lo, (1, S)), np.tile(problem.hi, (1, S))


def sample(task: Task, linearization: str, steps: int | None = None) -> list[StepQP]:
    """The step QPs of ``task``'s closed loop under ``linearization``."""
    import slmpc
    from slmpc.simulation.plant import Plant

    model, start, goal = task.model_start_goal()
    mpc = slmpc.MPC(model, linearization=linearization, solver="qp", backend="batched", dt=task.dt,
                    horizon=task.horizon, segments=task.segments, **task.weights(model.nu))
    recorder = mpc.solver = _Recorder(mpc.solver)
    plant = Plant(model, start)
    x, steps = start, steps or task.steps
    for k in range(steps):
        x = plant.step(mpc.step(x, goal if k < steps // 2 else start), task.dt)
    out = []
    for problem, warm in recorder.steps:
        P, q, const, lo, hi = condensed(problem)
        J = problem.n_blocks
        z0 = np.tile(problem.u_ref, (1, problem.segments)) if warm is None else warm.reshape(J, -1)
        out.append(StepQP(problem, warm, P, q, const, lo, hi, np.clip(z0, lo, hi)))
    return out


# ----------------------------------------------------------------------------------------
def certified_optimum(P, q, lo, hi) -> tuple[np.ndarray, float]:
    """The optimum of ``J`` box QPs with a KKT certificate.

    The batched NumPy solver at a tight tolerance proposes the active set; the free
    variables are then solved for exactly (``P_FF z_F = -(q_F + P_FB z_B)``). The
    certificate does not depend on how the active set was found: the free variables
    inside their bounds, zero gradient on them, and on each bound a multiplier of the
    right sign make ``z`` the unique minimizer of a strictly convex QP.

    Returns
    -------
    z : (J, n) array
    kkt : float
        The largest certificate violation relative to ``max(|Pz|, |q|)`` (rounding
        level for a certified optimum).
    """
    from slmpc.solvers.qp import box_qp

    z = box_qp(P, q, lo, hi, np.clip(np.zeros_like(q), lo, hi), 1e-13, 1e-15, 2000)[0]
    worst = 0.0
    for j in range(q.shape[0]):
        bound = (z[j] <= lo[j]) | (z[j] >= hi[j])
        zb = np.where(z[j] <= lo[j], lo[j], np.where(z[j] >= hi[j], hi[j], z[j]))
        free = ~bound
        if free.any():
            rhs = -(q[j][free] + P[j][np.ix_(free, bound)] @ zb[bound])
            zb[free] = np.linalg.solve(P[j][np.ix_(free, free)], rhs)
        g = P[j] @ zb + q[j]
        scale = max(np.abs(P[j] @ zb).max(), np.abs(q[j]).max(), 1e-300)
        inside = np.maximum(lo[j] - zb, zb - hi[j])[free]
        wrong_sign = np.where(zb <= lo[j], np.maximum(-g, 0.0), np.where(zb >= hi[j], np.maximum(g, 0.0), 0.0))
        violation = max(np.abs(g[free]).max(initial=0.0) / scale, np.max(inside, initial=0.0),
                        wrong_sign.max() / scale)
        worst = max(worst, float(violation))
        z[j] = zb
    return z, worst


def step_cost(qp: StepQP, z: np.ndarray) -> float:
    """The step's cost (summed over blocks) at ``z (J, n)``."""
    return float(np.sum(0.5 * np.einsum("jn,jnm,jm->j", z, qp.P, z) + np.einsum("jn,jn->j", qp.q, z) + qp.const))


# ----------------------------------------------------------------------------------------
def make_peer(name: str, warm: bool = True):
    """``solve(P, q, lo, hi, z0, cold) -> (z, iterations, solved)`` of peer ``name``,
    with its own persistent workspace; ``warm=False``: no warm start at all."""
    from slmpc.solvers import _dense_backends as dense
    from slmpc.solvers.qp import QPSolver, _kernels

    reference = QPSolver(warm_start=warm)
    if name == "batched":
        kernels, eps = _kernels(), reference.tolerances("batched")

        def solve(P, q, lo, hi, z0, cold):
            z, iterations, codes, _ = kernels.box_qp_blocks(P, q, lo, hi, z0, *eps, reference.max_iter)
            return z, int(iterations.max()), bool(codes.max() == 0)
    elif name == "osqp":
        solver = QPSolver(backend="osqp", warm_start=warm)

        def solve(P, q, lo, hi, z0, cold):
            z, iterations, _, success, _ = solver._solve_osqp(P, q, lo, hi, z0, cold, {})
            return z, iterations, success
    else:
        eps = PEER_EPS.get(name, reference.tolerances(name))
        backend = dense.DENSE_BACKENDS[name](*eps, reference.max_iter, warm)

        def solve(P, q, lo, hi, z0, cold):
            out = backend.solve(P, q, lo, hi, cold)
            return out.z, int(out.iterations.max()), bool(out.codes.max() == 0)
    return solve


def _quantiles(values) -> dict:
    a = np.asarray(values, dtype=float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def measure_class(qps: list[StepQP], peers=PEERS, passes: int = 5, backends=SOLVER_BACKENDS,
                  warm: bool = True) -> dict:
    """Every peer on one class of step QPs (one task and linearization), warm-started
    or (``warm=False``) each from the cold start."""
    from slmpc.analysis.qp_flops import box_qp_solve_flops, condensing_flops
    from slmpc.solvers.qp import QPSolver

    z_star, kkt = zip(*(certified_optimum(qp.P, qp.q, qp.lo, qp.hi) for qp in qps))
    best = [step_cost(qp, z) for qp, z in zip(qps, z_star)]
    flops = []
    for qp, z in zip(qps, z_star):
        free = (z > qp.lo) & (z < qp.hi)
        flops.append(condensing_flops(qp.problem) + sum(box_qp_solve_flops(qp.q.shape[1], int(f.sum())) for f in free))
    times = {name: np.full(len(qps), np.inf) for name in peers}
    answers = {name: [None] * len(qps) for name in peers}
    solver_times = {b: np.full(len(qps), np.inf) for b in backends}
    for _ in range(passes):
        for i, qp in enumerate(qps):  # condensing, timed alone
            t0 = time.perf_counter()
            condensed(qp.problem)
            qp.condense_s = min(qp.condense_s, time.perf_counter() - t0)
        for name in peers:
            solve = make_peer(name, warm)
            for i, qp in enumerate(qps):
                z0 = qp.z0 if warm else np.clip(np.tile(qp.problem.u_ref, (1, qp.problem.segments)), qp.lo, qp.hi)
                t0 = time.perf_counter()
                answer = solve(qp.P, qp.q, qp.lo, qp.hi, z0, qp.warm is None or not warm)
                times[name][i] = min(times[name][i], time.perf_counter() - t0)
                answers[name][i] = answer
        for backend in backends:
            solver = QPSolver(backend=backend, warm_start=warm)
            for i, qp in enumerate(qps):
                t0 = time.perf_counter()
                solver.solve(qp.problem, warm=qp.warm if warm else None)
                solver_times[backend][i] = min(solver_times[backend][i], time.perf_counter() - t0)
    condense_s = np.array([qp.condense_s for qp in qps])
    first = qps[0].problem
    out = {"blocks": first.n_blocks, "variables": first.segments * first.block_inputs, "qps": len(qps),
           "active_fraction": float(np.mean([np.mean((z <= qp.lo) | (z >= qp.hi)) for qp, z in zip(qps, z_star)])),
           "reference_kkt": float(max(kkt)), "flops": _quantiles(flops),
           "condense_us": _quantiles(1e6 * condense_s[1:]),
           "peers": {}, "qpsolver_us": {b: _quantiles(1e6 * t[1:]) for b, t in solver_times.items()}}
    for name in peers:
        gaps, violations, iterations, solved = [], [], [], 0
        for qp, (z, its, ok), f_star in zip(qps, answers[name], best):
            solved += ok
            iterations.append(its)
            if not np.all(np.isfinite(z)):
                gaps.append(np.inf)
                violations.append(np.inf)
                continue
            violations.append(float(np.max(np.maximum(qp.lo - z, z - qp.hi))))
            gaps.append((step_cost(qp, np.clip(z, qp.lo, qp.hi)) - f_star) / (1.0 + abs(f_star)))
        step_s = condense_s + times[name]
        correct = solved == len(qps) and max(gaps) <= GAP_TOL and max(violations) <= BOUND_TOL
        out["peers"][name] = {
            "solve_us": _quantiles(1e6 * times[name][1:]), "step_us": _quantiles(1e6 * step_s[1:]),
            "gflops": float(np.median(np.array(flops[1:]) / step_s[1:]) / 1e9), "iterations": _quantiles(iterations),
            "solved": solved, "max_gap": float(max(gaps)), "max_bound_violation": float(max(violations)),
            "correct": bool(correct),
        }
    correct = {n: r for n, r in out["peers"].items() if r["correct"]}
    out["fastest"] = min(correct, key=lambda n: correct[n]["solve_us"]["median"]) if correct else None
    return out


START = ("warm", "cold")


def run(tasks=tuple(TASKS), linearizations=LINEARIZATIONS, peers=PEERS, passes: int = 5, steps: int | None = None,
        starts=START, progress=None) -> dict:
    """Sample and measure every class; the JSON-ready result."""
    classes = {}
    for task in tasks:
        for lin in linearizations:
            qps = sample(TASKS[task], lin, steps)
            for start in starts:
                classes[f"{task} {lin} {start}"] = {"task": task, "linearization": lin, "start": start,
                                                    **measure_class(qps, peers, passes, warm=start == "warm")}
            if progress is not None:
                progress.advance()
    return {"benchmark": "qp_backends", "gap_tol": GAP_TOL, "bound_tol": BOUND_TOL, "passes": passes,
            "peer_eps": PEER_EPS, "tasks": {t: vars(TASKS[t]) for t in tasks}, "classes": classes}


COLUMNS = ("class", "blocks x n", "peer", "solve us med / p99", "step us med / p99", "GFLOP/s", "iters",
           "max gap", "max bound viol.", "correct", "speed vs batched")
SOLVER_COLUMNS = ("class", "blocks x n", *(f"QPSolver {b} us med / p99" for b in SOLVER_BACKENDS))


def rows(result: dict) -> list[list[str]]:
    """One row per class and peer."""
    table = []
    for name, c in result["classes"].items():
        base = c["peers"].get("batched", {}).get("solve_us", {}).get("median")
        for peer, r in c["peers"].items():
            mark = "yes" if r["correct"] else "NO"
            if peer == c["fastest"]:
                mark += " (fastest)"
            ratio = f"{base / r['solve_us']['median']:.2f}x" if base else ""
            table.append([name, f"{c['blocks']} x {c['variables']}", peer,
                          f"{r['solve_us']['median']:.1f} / {r['solve_us']['p99']:.1f}",
                          f"{r['step_us']['median']:.1f} / {r['step_us']['p99']:.1f}", f"{r['gflops']:.2f}",
                          f"{r['iterations']['median']:.0f}", f"{r['max_gap']:.1e}",
                          f"{r['max_bound_violation']:.1e}", mark, ratio])
    return table


def solver_rows(result: dict) -> list[list[str]]:
    """One row per class: the whole ``QPSolver.solve`` per backend."""
    return [[name, f"{c['blocks']} x {c['variables']}",
             *(f"{c['qpsolver_us'][b]['median']:.1f} / {c['qpsolver_us'][b]['p99']:.1f}" for b in c["qpsolver_us"])]
            for name, c in result["classes"].items()]


def main(argv=None) -> dict:
    """The command line: measure, write the JSON file, print the two tables; the result."""
    import argparse
    import importlib.metadata
    import json
    import sys
    from pathlib import Path

    from slmpc.reporting import Progress, console, machine_info, print_table, to_jsonable

    from . import results_dir

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="*", default=list(TASKS), choices=list(TASKS))
    parser.add_argument("--linearizations", nargs="*", default=list(LINEARIZATIONS), choices=list(LINEARIZATIONS))
    parser.add_argument("--starts", nargs="*", default=list(START), choices=list(START))
    parser.add_argument("--passes", type=int, default=5, help="timed passes over each class (default 5)")
    parser.add_argument("--steps", type=int, default=None, help="closed-loop steps per class (default: the task's)")
    parser.add_argument("--output", type=Path, default=None,
                        help="JSON file (default benchmarks/results/qp_backends.json)")
    args = parser.parse_args(argv)
    total = len(args.tasks) * len(args.linearizations)
    with Progress(sys.stderr.isatty(), transient=True) as bar, bar.task("step QPs", total):
        result = run(args.tasks, args.linearizations, PEERS, args.passes, args.steps, args.starts, progress=bar)
    result["machine"] = machine_info()
    result["machine"]["qp_packages"] = {d: importlib.metadata.version(d) for d in ("daqp", "piqp", "proxsuite", "osqp")}
    output = args.output or results_dir() / "qp_backends.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(to_jsonable(result), indent=2))
    out = console()
    print_table(out, "Condensed step QPs: solve and step (condense + solve) per peer", COLUMNS, rows(result),
                left=(0, 2, 9))
    print_table(out, "The whole QPSolver.solve (condense, solve, roll out) per backend", SOLVER_COLUMNS,
                solver_rows(result), left=(0,))
    out.print(f"wrote {output}")
    return result


__all__ = ["GAP_TOL", "PEERS", "TASKS", "StepQP", "Task", "certified_optimum", "main", "make_peer",
           "measure_class", "run", "sample"]
