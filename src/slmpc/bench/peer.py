"""The peer benchmark: slmpc against full nonlinear MPC (CasADi + IPOPT), acados
SQP-RTI and a plain Taylor-LTV + OSQP MPC.

Every controller runs the same closed loop in the same process, one after the other
(the fast ones in several rounds):
one of the tasks below, the plant integrated by RK4 (10 substeps per control period)
on the same model the controllers use. Reported per controller: the per-step time
(linearize + solve, or acados's preparation + feedback; median and p99) and each
phase apart, the closed-loop cost, the final position error, and the ratios of the
median step and of the cost against each peer.

The peers (the same horizon, cost ``Q, R, Q_f`` and bounds as slmpc's steps):

- ``CasADi+IPOPT`` (:class:`slmpc.peers.CasadiNMPC`, the reference of the ratios):
  multiple shooting with one RK4 step per interval, IPOPT (MUMPS) with a Gauss-Newton
  Hessian, tol 1e-6, warm-started from the shifted previous solution (primal and
  dual), ``S`` input segments as slmpc. The full run of the zig-zag task also times
  the same NLP compiled by CasADi's JIT (row ``CasADi+IPOPT jit``).
- ``acados SQP-RTI`` (:class:`slmpc.peers.AcadosRTI`): one Gauss-Newton SQP iteration
  per step on implicit dynamics (the recursive Newton-Euler residual, IRK
  Gauss-Legendre with one stage and one step per ``dt``), HPIPM on the partially
  condensed QP (``SPEED_ABS``), the generated code cached under
  ``~/.cache/slmpc/acados``. The input may change at every prediction step (acados's
  natural parameterization, a superset of the ``S``-segment plans). Its step is the
  full RTI step, preparation + feedback; both phases are reported (``lin|prep``,
  ``solve|fb``), with acados's own timers in the JSON. ``--acados-full`` adds the same
  solver with full condensing. Without acados the row says "not installed"
  (:func:`slmpc.peers.acados_rti.install_acados` installs it).
- ``Taylor-LTV+OSQP`` (:class:`slmpc.peers.OsqpLTV`): the textbook script, a rollout
  under the shifted plan, CasADi Jacobians of the RK4 step along it, the sparse QP in
  states and inputs by OSQP (eps 1e-5, warm-started), ``S`` segments.

The tasks (``--task``; each written into the JSON):

- ``zigzag`` (default): ``inner_pd(planar_chain(7), kp=5, kd=1)`` with the chain's
  defaults (1 kg, 1 m links, centre of mass at mid-link, slender-rod inertia, friction
  0.1), exact gravity compensation, the joint command bounded to ``[-pi, pi]``; from
  the arm straight and horizontal at rest to ``q_goal = (0.4, -0.3, -0.3, 0.3, 0.3,
  -0.3, -0.3)`` rad; ``Q = diag(10 I_7, I_7)``, ``Q_f = Q``, ``R = 0.1 I_7``;
  ``dt = 0.02`` s, ``H = 50``, ``S = 10``; 6 s of closed loop, 1 s with ``--quick``;
  with the PD alone and the GAs (population 256, 20 generations, seed 0, mutation
  scale 0.01, rate 0.05) besides the QP steps.
- ``chain``: the coupled-arm chain of :mod:`slmpc.bench.coupled` at torque level,
  ``planar_chain(7, m=1, l=0.3, lc=0.15, inertia=0.01, friction=0.1)``, torques
  bounded to +-150 N m, every joint from -0.3 to 0.2 rad at rest;
  ``Q = diag(100 I_7, I_7)``, ``R = 0.01 I_7``, ``Q_f = 50 Q``; ``dt = 0.01`` s,
  ``H = 50``, ``S = 10``; 3 s (0.5 s quick). ``Q_f = 50 Q`` (the stage weight over the
  horizon) because with ``Q_f = Q`` the finite-horizon optimum itself does not hold
  the goal: CasADi + IPOPT solved to tolerance drifts off it and ends 0.37 rad away
  after 3 s, acados 0.27 rad (measured).
- ``chain-pd``: the same chain under the inner PD (``kp = 20``, ``kd = 5``, exact
  gravity compensation), the command bounded to ``[-pi, pi]``. The PD makes it stiff
  (``dt |lambda|_max`` about 17.5 at the start and the goal), beyond the stability of
  one RK4 step (2.8): the two RK4 peers predict with 8 RK4 steps per ``dt`` here
  (with one, the LTV prediction blew up and OSQP called every QP primal infeasible);
  acados's implicit integrator needs no more than its one step.

Timing: on the wall clock (``step ms``), and the process's CPU time per step
(``CPU ms``: steadier on a shared machine). Every controller first runs 3 untimed
steps (JIT compilation, caches) and is then reset. The controllers whose closed loop
takes under ``ROUND_LIMIT_S`` run it ``--rounds`` times (default 3), each round in
another order, and their statistics are over all those steps (each round's median in
the JSON): the ratios then hold the machine's drift on both sides. One BLAS thread (see below). The
machine, its load average and the package versions go in the JSON.

Targets (the project's speed goals): slmpc >= 30x faster per step than CasADi + IPOPT with a
closed-loop cost <= 1.10x; >= 5x faster than acados SQP-RTI (its full step) at <= 1.05x
its cost, and >= 10x faster than the Taylor-LTV + OSQP script.

Usage::

    python benchmarks/bench_peer.py [--task zigzag|chain|chain-pd] [--quick] [--duration SECONDS]
                                    [--out PATH] [--peer-free] [--jit | --no-jit] [--acados-full]
                                    [--no-progress]

Writes ``benchmarks/results/peer.json`` for the zig-zag task, ``peer_<task>.json`` for
the others (``_quick`` before ``.json`` with ``--quick``) and prints a Rich table.
Needs the ``bench`` extra (``pip install '.[bench]'``).
"""

from __future__ import annotations

import os

# Small-matrix work (7x7 inverses, 3x3 expm per joint) is slower with a BLAS thread pool:
# on the 2-core machine OpenBLAS's second thread turned a 0.3 ms Coupled-Torque
# linearization into 8-50 ms steps (measured). run() pins BLAS to this many threads
# through threadpoolctl (benchmarks/bench_peer.py also sets it before NumPy loads).
BLAS_THREADS = int(os.environ.get("OPENBLAS_NUM_THREADS", "1"))

import argparse
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import slmpc
from slmpc import reporting
from slmpc._validate import positive_int
from slmpc.errors import MissingDependencyError, unknown_option
from slmpc.solvers import SOLVERS

from . import results_dir

HERE = Path.cwd()
RESULTS = results_dir()

N_JOINTS = 7
KP, KD = 5.0, 1.0
Q_START = np.zeros(N_JOINTS)
Q_GOAL = np.array([0.4, -0.3, -0.3, 0.3, 0.3, -0.3, -0.3])
STATE_WEIGHT = np.r_[np.full(N_JOINTS, 10.0), np.full(N_JOINTS, 1.0)]
INPUT_WEIGHT = 0.1
DT, HORIZON, SEGMENTS = 0.02, 50, 10
POPULATION, GENERATIONS, SEED = 256, 20, 0
# The GA's defaults (mutation_scale 0.1 of the input range, rate 0.2) never improved on
# the goal's input in 20 generations on this 70-variable problem (FS-GA's closed loop
# equalled the PD's); a 5-point grid on FS/Taylor over 3 s picked these.
MUTATION_SCALE, MUTATION_RATE = 0.01, 0.05
DURATION, QUICK_DURATION = 6.0, 1.0
WARMUP_STEPS = 3
TARGET_SPEEDUP, TARGET_COST_RATIO = 30.0, 1.10
TARGET_SPEEDUP_ACADOS, TARGET_COST_RATIO_ACADOS = 5.0, 1.05
TARGET_SPEEDUP_LTV = 10.0
#: closed loops per controller (the fast ones: see ``ROUND_LIMIT_S``); the speed of a
#: shared VM drifts within a minute (acados's step read 1.0 and 1.45 ms in two runs
#: minutes apart while slmpc's stayed put), and one loop per controller, one after the
#: other, put that drift into the ratios
ROUNDS = 3
#: controllers whose first closed loop took longer than this [s] run once
ROUND_LIMIT_S = 10.0
PEER = "CasADi+IPOPT"
PEER_JIT = "CasADi+IPOPT jit"
PEER_ACADOS = "acados SQP-RTI"
PEER_ACADOS_FULL = "acados SQP-RTI full cond."
PEER_LTV = "Taylor-LTV+OSQP"

LINEARIZATIONS = (("FS", "fixed_state"), ("CT", "coupled_torque"), ("Taylor", "taylor"))


@dataclass(frozen=True)
class Task:
    """One reaching task of the benchmark (see the module's docstring)."""

    name: str
    model: str
    make_model: Callable[[], slmpc.Model]
    q_start: np.ndarray
    q_goal: np.ndarray
    state_weight: np.ndarray
    input_weight: float
    terminal_factor: float
    dt: float
    horizon: int
    segments: int
    duration: float
    quick_duration: float
    u_bounds: tuple[float, float] | None = None
    thesis_controllers: bool = False  # the PD alone and the GAs too
    rk4_substeps: int = 1  # of the RK4 peers' prediction: enough for RK4 to stay stable

    def weights(self):
        """``(Q, R, Q_f)`` as matrices."""
        Q = np.diag(self.state_weight)
        return Q, self.input_weight * np.eye(len(self.q_goal)), self.terminal_factor * Q

    def describe(self) -> dict:
        """The task's facts for the JSON."""
        return {"name": self.name, "model": self.model, "q_start": self.q_start.tolist(),
                "q_goal": self.q_goal.tolist(), "Q_diag": self.state_weight.tolist(), "R": self.input_weight,
                "Q_f": "Q" if self.terminal_factor == 1.0 else f"{self.terminal_factor:g} Q",
                "u_bounds": list(self.u_bounds) if self.u_bounds else [-np.pi, np.pi], "dt": self.dt,
                "horizon": self.horizon, "segments": self.segments, "plant": "RK4, 10 substeps, same model",
                "rk4_peer_substeps": self.rk4_substeps, "warmup_steps": WARMUP_STEPS}


def _chain():
    return slmpc.robots.planar_chain(N_JOINTS, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)


def _zigzag_task() -> Task:
    # made when asked, from the module's constants (a smoke test shrinks them)
    return Task("zigzag", f"inner_pd(planar_chain({N_JOINTS}), kp={KP}, kd={KD})",
                lambda: slmpc.robots.inner_pd(slmpc.robots.planar_chain(N_JOINTS), kp=KP, kd=KD),
                Q_START, Q_GOAL, STATE_WEIGHT, INPUT_WEIGHT, 1.0, DT, HORIZON, SEGMENTS, DURATION, QUICK_DURATION,
                thesis_controllers=True)


_CHAIN = dict(q_start=np.full(N_JOINTS, -0.3), q_goal=np.full(N_JOINTS, 0.2),
              state_weight=np.r_[np.full(N_JOINTS, 100.0), np.full(N_JOINTS, 1.0)], input_weight=0.01,
              terminal_factor=50.0, dt=0.01, horizon=50, segments=10, duration=3.0, quick_duration=0.5)
_CHAIN_MODEL = f"planar_chain({N_JOINTS}, m=1, l=0.3, lc=0.15, inertia=0.01, friction=0.1)"
#: the tasks by name, each made when asked
TASKS: dict[str, Callable[[], Task]] = {
    "zigzag": _zigzag_task,
    "chain": lambda: Task("chain", f"{_CHAIN_MODEL}, torque +-150 N m", _chain, u_bounds=(-150.0, 150.0),
                          **_CHAIN),
    "chain-pd": lambda: Task("chain-pd", f"inner_pd({_CHAIN_MODEL}, kp=20, kd=5)",
                             lambda: slmpc.robots.inner_pd(_chain(), kp=20.0, kd=5.0), rk4_substeps=8, **_CHAIN),
}


def task(name: str = "zigzag"):
    """``(model, x0, x_goal, Q, R)`` of a task (default the 7-joint zig-zag reach)."""
    spec = TASKS[name]()
    model = spec.make_model()
    Q, R, _ = spec.weights()
    return model, model.goal_state(spec.q_start), model.goal_state(spec.q_goal), Q, R


def controllers(model, Q, R, peer_free: bool = False, jit: bool = False, spec: Task | None = None,
                acados_full: bool = False):
    """``[(label, family, description, factory)]``: every controller of the run."""
    spec = spec or TASKS["zigzag"]()
    _, _, Q_f = spec.weights()
    bounds = {} if spec.u_bounds is None else {"u_min": spec.u_bounds[0], "u_max": spec.u_bounds[1]}
    common = {"dt": spec.dt, "horizon": spec.horizon, "segments": spec.segments, "Q": Q, "R": R, "Q_f": Q_f,
              **bounds}
    out = []
    if spec.thesis_controllers:
        out.append(("PD alone", "slmpc", {"controller": "Setpoint"}, lambda: slmpc.Setpoint(model, dt=spec.dt)))
    ga = {"population": POPULATION, "generations": GENERATIONS, "seed": SEED, "mutation_scale": MUTATION_SCALE,
          "mutation_rate": MUTATION_RATE}
    solvers = (("ga", "GA", ga), ("ga_numba", "GA numba", ga), ("qp", "QP", {}))
    for solver, tag, opts in solvers if spec.thesis_controllers else solvers[2:]:
        if solver not in SOLVERS:
            continue
        for short, lin in LINEARIZATIONS:
            desc = {"controller": "MPC", "linearization": lin, "solver": solver, **opts}
            out.append((f"{short}-{tag}", "slmpc", desc,
                        lambda lin=lin, solver=solver, opts=opts: slmpc.MPC(model, lin, solver, **common, **opts)))
    from slmpc.peers import AcadosRTI, CasadiNMPC, OsqpLTV

    peer = {key: value for key, value in common.items() if key != "segments"}
    S, H = spec.segments, spec.horizon
    acados = {"controller": "AcadosRTI", "segments": H, "integrator": "IRK Gauss-Legendre, 1 stage, 1 step",
              "hpipm_mode": "SPEED_ABS"}
    out.append((PEER_ACADOS, "peer", {**acados, "qp_solver": "PARTIAL_CONDENSING_HPIPM"},
                lambda: AcadosRTI(model, **peer)))
    if acados_full:
        out.append((PEER_ACADOS_FULL, "peer-extra", {**acados, "qp_solver": "FULL_CONDENSING_HPIPM"},
                    lambda: AcadosRTI(model, qp_solver="FULL_CONDENSING_HPIPM", **peer)))
    rk4 = {"substeps": spec.rk4_substeps}
    out.append((PEER_LTV, "peer", {"controller": "OsqpLTV", "segments": S, "eps": 1e-5, **rk4},
                lambda: OsqpLTV(model, segments=S, **rk4, **peer)))
    out.append((PEER, "peer", {"controller": "CasadiNMPC", "segments": S, "hessian": "gauss-newton", **rk4},
                lambda: CasadiNMPC(model, segments=S, **rk4, **peer)))
    if jit:
        out.append((PEER_JIT, "peer-extra", {"controller": "CasadiNMPC", "segments": S,
                                             "hessian": "gauss-newton", "jit": True, **rk4},
                    lambda: CasadiNMPC(model, segments=S, jit=True, **rk4, **peer)))
    if peer_free:
        out.append((f"{PEER} (S=H)", "peer-extra", {"controller": "CasadiNMPC", "segments": H, **rk4},
                    lambda: CasadiNMPC(model, segments=None, **rk4, **peer)))
    return out


class Timed:
    """A controller with each ``step`` timed twice: wall clock and process CPU time.

    The wall clock is the figure a real-time loop sees; the CPU time (all threads of
    this process) does not count time the process spent descheduled, so it is the
    steadier figure on a shared machine.
    """

    def __init__(self, controller):
        self.controller = controller
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def __getattr__(self, name):
        return getattr(self.controller, name)

    def step(self, x, x_goal):
        c0, t0 = time.process_time(), time.perf_counter()
        u = self.controller.step(x, x_goal)
        self.wall.append(time.perf_counter() - t0)
        self.cpu.append(time.process_time() - c0)
        return u

    def reset(self):
        self.wall, self.cpu = [], []
        self.controller.reset()


def _stats(ms: np.ndarray) -> dict:
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "mean": float(ms.mean()),
            "max": float(ms.max())}


def run_one(label, family, desc, factory, model, x0, x_goal, Q, R, duration, dt: float = DT) -> dict:
    """Build, warm up (compiles, caches) and run one controller; its row of the table.

    A peer whose package is missing gives a row with ``not_installed`` (the reason)
    and no figures.
    """
    t0 = time.perf_counter()
    try:
        ctrl = Timed(factory())
    except MissingDependencyError as exc:
        return {"label": label, "family": family, **desc, "not_installed": str(exc)}
    build = time.perf_counter() - t0
    slmpc.simulate(model, ctrl, x0, x_goal, WARMUP_STEPS * dt, Q=Q, R=R)
    ctrl.reset()
    t0 = time.perf_counter()
    res = slmpc.simulate(model, ctrl, x0, x_goal, duration, Q=Q, R=R)
    wall = time.perf_counter() - t0
    step = (res.solve_time + res.linearize_time) * 1e3
    n = res.steps
    statuses: dict[str, int] = {}
    for s in res.status:
        statuses[s] = statuses.get(s, 0) + 1
    iters = [r.iterations for r in ctrl.records]
    raw = {"step_ms": step, "step_wall_ms": np.asarray(ctrl.wall[:n]) * 1e3,
           "step_cpu_ms": np.asarray(ctrl.cpu[:n]) * 1e3, "linearize_ms": res.linearize_time * 1e3,
           "solve_ms": res.solve_time * 1e3}
    row = {
        "label": label, "family": family, **desc,
        "build_s": float(getattr(ctrl, "build_time", build)),
        "steps": int(res.steps),
        **{key: _stats(values) for key, values in raw.items()},
        "_raw": raw,
        "cost": float(res.cost),
        "final_position_error": res.final_position_error,
        "final_state_error": res.final_state_error,
        "fallback_steps": int(statuses.get("fallback", 0)),
        "statuses": statuses,
        "iterations_median": float(np.median(iters)) if iters else 0.0,
        "diverged": bool(res.diverged),
        "wall_s": wall,
    }
    timings = getattr(ctrl.controller, "timings", None)
    if timings:  # acados: its own timers of each phase
        row["_timers"] = {key: np.array([t[key] for t in timings[:n]]) * 1e3 for key in timings[0] if key != "status"}
        row["acados_timers_ms"] = {key: _stats(values) for key, values in row["_timers"].items()}
        row["generated"] = bool(ctrl.controller.generated)
    return row


def merge_rounds(rounds: list[dict]) -> dict:
    """One controller's row from its runs in several rounds: the timing statistics over
    all their steps together, each round's median step beside them (``step_ms_rounds``),
    the rest (cost, errors: the same closed loop each time) from the first; the raw
    per-step arrays dropped."""
    row = {key: value for key, value in rounds[0].items() if not key.startswith("_")}
    if "_raw" not in rounds[0]:
        return row
    for key in rounds[0]["_raw"]:
        row[key] = _stats(np.concatenate([r["_raw"][key] for r in rounds]))
    if "_timers" in rounds[0]:
        row["acados_timers_ms"] = {key: _stats(np.concatenate([r["_timers"][key] for r in rounds]))
                                   for key in rounds[0]["_timers"]}
    row["rounds"] = len(rounds)
    row["step_ms_rounds"] = [r["step_ms"]["median"] for r in rounds]
    row["cost_rounds"] = [r["cost"] for r in rounds]
    return row


def machine_info() -> dict:
    """:func:`slmpc.reporting.machine_info` (with CasADi's version and the commit), under
    this benchmark's older key names too, the registered solvers and acados's version."""
    info = reporting.machine_info(reporting.CORE_PACKAGES + ("casadi",), commit=True)
    info.update(cpu_model=info["cpu"], cpu_count=info["cores"], cpus_available=info["cores_usable"],
                load_average_start=info["load_average"], git_commit=info["commit"],
                solvers_registered=sorted(SOLVERS))
    from slmpc.peers.acados_rti import acados_version

    try:
        info["acados"] = acados_version()
    except MissingDependencyError:
        info["acados"] = None
    return info


def _measured(rows: list[dict]) -> list[dict]:
    return [r for r in rows if "not_installed" not in r]


def compare(rows: list[dict]) -> None:
    """Add the ratios against the peers (in place): against CasADi + IPOPT without a
    suffix, ``_vs_acados`` and ``_vs_ltv`` against the other two when they ran."""
    rows = _measured(rows)
    ref = next(r for r in rows if r["label"] == PEER)
    jit = next((r for r in rows if r["label"] == PEER_JIT), None)
    acados = next((r for r in rows if r["label"] == PEER_ACADOS), None)
    ltv = next((r for r in rows if r["label"] == PEER_LTV), None)
    for r in rows:
        if jit is not None:
            r["speedup_vs_jit_median"] = jit["step_ms"]["median"] / r["step_ms"]["median"]
            r["cost_ratio_vs_jit"] = r["cost"] / jit["cost"]
        r["speedup_median"] = ref["step_ms"]["median"] / r["step_ms"]["median"]
        r["speedup_p99"] = ref["step_ms"]["p99"] / r["step_ms"]["p99"]
        r["speedup_cpu_median"] = ref["step_cpu_ms"]["median"] / max(r["step_cpu_ms"]["median"], 1e-6)
        r["cost_ratio"] = r["cost"] / ref["cost"]
        if acados is not None:
            r["speedup_vs_acados_median"] = acados["step_ms"]["median"] / r["step_ms"]["median"]
            r["cost_ratio_vs_acados"] = r["cost"] / acados["cost"]
        if ltv is not None:
            r["speedup_vs_ltv_median"] = ltv["step_ms"]["median"] / r["step_ms"]["median"]
        if r["family"] == "slmpc" and r.get("controller") == "MPC":
            r["meets_speed_target"] = bool(r["speedup_median"] >= TARGET_SPEEDUP)
            r["meets_cost_target"] = bool(r["cost_ratio"] <= TARGET_COST_RATIO)
            if acados is not None:
                r["meets_acados_target"] = bool(r["speedup_vs_acados_median"] >= TARGET_SPEEDUP_ACADOS
                                                and r["cost_ratio_vs_acados"] <= TARGET_COST_RATIO_ACADOS)
            if ltv is not None:
                r["meets_ltv_target"] = bool(r["speedup_vs_ltv_median"] >= TARGET_SPEEDUP_LTV)


def _mark(r: dict, key: str) -> str:
    return "" if key not in r else ("ok" if r[key] else "MISS")


def table_rows(result: dict) -> tuple[list[str], list[list[str]]]:
    """The header and cells of a result's table (time: linearize + solve per step, wall clock;
    acados: preparation + feedback)."""
    measured = _measured(result["rows"])
    with_jit = any("speedup_vs_jit_median" in r for r in measured)
    with_acados = any("speedup_vs_acados_median" in r for r in measured)
    with_ltv = any("speedup_vs_ltv_median" in r for r in measured)
    cols = ["controller", "step ms median", "step ms p99", "lin|prep ms", "solve|fb ms", "CPU ms median",
            "x faster median", "x faster p99", "x faster CPU", *(["x faster than jit peer"] if with_jit else []),
            *(["x faster than acados", "cost / acados"] if with_acados else []),
            *(["x faster than LTV+OSQP"] if with_ltv else []),
            "closed-loop cost", "cost / peer", "final err rad", "fallbacks", "targets: IPOPT speed, cost; acados; LTV"]
    rows = []
    for r in result["rows"]:
        if "not_installed" in r:
            rows.append([r["label"], "not installed", *[""] * (len(cols) - 3), r["not_installed"].split(" (")[0]])
            continue
        extra = [f"{r['speedup_vs_jit_median']:.1f}"] if with_jit else []
        if with_acados:
            extra += [f"{r['speedup_vs_acados_median']:.2f}", f"{r['cost_ratio_vs_acados']:.3f}"]
        if with_ltv:
            extra.append(f"{r['speedup_vs_ltv_median']:.1f}")
        if "meets_speed_target" in r:
            marks = "; ".join(m for m in (f"{_mark(r, 'meets_speed_target')}, {_mark(r, 'meets_cost_target')}",
                                          _mark(r, "meets_acados_target"), _mark(r, "meets_ltv_target")) if m)
        else:
            marks = "reference" if r["label"] == PEER else ""
        rows.append([r["label"], f"{r['step_ms']['median']:.3f}", f"{r['step_ms']['p99']:.3f}",
                     f"{r['linearize_ms']['median']:.3f}", f"{r['solve_ms']['median']:.3f}",
                     f"{r['step_cpu_ms']['median']:.3f}", f"{r['speedup_median']:.1f}", f"{r['speedup_p99']:.1f}",
                     f"{r['speedup_cpu_median']:.1f}", *extra, f"{r['cost']:.4g}", f"{r['cost_ratio']:.3f}",
                     f"{r['final_position_error']:.3g}", str(r["fallback_steps"]), marks])
    return cols, rows


def print_table(result: dict, console=None) -> None:
    """Print a result's table on ``console`` (default a new one; never cut in a log file)."""
    t, m = result["task"], result["machine"]
    title = (f"7-joint reach ({t.get('name', 'zigzag')}) vs the peers: H={t['horizon']}, S={t['segments']}, "
             f"dt={t['dt']}, {t['steps']} steps; {m['cpu_model']}, {m['cpus_available']} cores, "
             f"load {m['load_average_start'][0]:.1f}" if m.get("load_average_start") else "")
    cols, rows = table_rows(result)
    reporting.print_table(console or reporting.console(), title, cols, rows,
                          left=(0, len(cols) - 1))


def _blas_limits(threads: int):
    """Limit the BLAS pools of already-loaded libraries (threadpoolctl, if installed)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return None
    return threadpool_limits(limits=threads, user_api="blas")


def run(quick: bool = False, duration: float | None = None, out: str | Path | None = None,
        progress: bool = True, peer_free: bool = False, jit: bool | None = None, console=None,
        task_name: str = "zigzag", acados_full: bool = False, rounds: int = ROUNDS) -> dict:
    """Run the peer benchmark, write its JSON, print its table; return the result.

    Parameters
    ----------
    quick : bool
        A short closed loop (the task's ``quick_duration``; the problem itself is
        unchanged).
    duration : float, optional
        Closed-loop seconds (overrides the task's and ``quick``'s).
    out : path, optional
        JSON path; default ``benchmarks/results/peer.json`` for the zig-zag task,
        ``peer_<task>.json`` for the others (``_quick`` before ``.json`` when quick).
    progress : bool
        Rich progress bar over the controllers.
    peer_free : bool
        Also run the CasADi peer with the input free at every step (``S = H``).
    jit : bool, optional
        Also run the CasADi peer with its NLP compiled to C by CasADi's JIT (a C
        compiler, about 30 s of compiling); default: in the zig-zag task's full run
        when ``cc`` is on the path.
    task_name : str
        A key of ``TASKS``.
    acados_full : bool
        Also run acados with full condensing (``FULL_CONDENSING_HPIPM``).
    rounds : int
        Closed loops of each controller whose first one took at most ``ROUND_LIMIT_S``
        seconds (the rounds after the first in rotating orders; the statistics are over
        all their steps, each round's median in ``step_ms_rounds``).
    """
    rounds = positive_int(rounds, "rounds")
    from slmpc.peers.casadi_nmpc import import_casadi

    if task_name not in TASKS:
        raise unknown_option("task", task_name, TASKS)
    import_casadi()  # fail early, naming the extra, when CasADi is missing
    spec = TASKS[task_name]()
    duration = float(duration if duration is not None else (spec.quick_duration if quick else spec.duration))
    model, x0, x_goal, Q, R = task(task_name)
    if jit is None:
        jit = not quick and spec.thesis_controllers and shutil.which("cc") is not None
    plan = controllers(model, Q, R, peer_free=peer_free, jit=jit, spec=spec, acados_full=acados_full)
    info = machine_info()
    runs: dict[str, list[dict]] = {label: [] for label, *_ in plan}
    limits = _blas_limits(BLAS_THREADS)
    info["blas_threads"] = BLAS_THREADS
    try:
        with reporting.Progress(progress, transient=True, console=console) as bar, \
                bar.task("controllers", len(plan)):
            for label, family, desc, factory in plan:
                bar.update(description=label)
                runs[label].append(run_one(label, family, desc, factory, model, x0, x_goal, Q, R, duration,
                                           dt=spec.dt))
                bar.advance()
        # the fast controllers again, each round in another order, so that a drift of the
        # shared machine's speed falls on all of them alike (the slow peers, whose ratios
        # are large, run once)
        again = [entry for entry in plan if "wall_s" in runs[entry[0]][0] and runs[entry[0]][0]["wall_s"] <= ROUND_LIMIT_S]
        for r in range(1, rounds if again else 1):
            shift = r % len(again)
            with reporting.Progress(progress, transient=True, console=console) as bar, \
                    bar.task(f"round {r + 1} of {rounds}", len(again)):
                for label, family, desc, factory in again[shift:] + again[:shift]:
                    bar.update(description=label)
                    runs[label].append(run_one(label, family, desc, factory, model, x0, x_goal, Q, R, duration,
                                               dt=spec.dt))
                    bar.advance()
    finally:
        if limits is not None:
            limits.restore_original_limits()
    rows = [merge_rounds(runs[label]) for label, *_ in plan]
    compare(rows)
    info["load_average_end"] = reporting.load_average()
    steps = _measured(rows)[0]["steps"]
    described = {**spec.describe(), "duration": duration, "steps": steps}
    if spec.thesis_controllers:
        described["ga"] = {"population": POPULATION, "generations": GENERATIONS, "seed": SEED}
    result = {
        "benchmark": "peer",
        "quick": bool(quick),
        "task": described,
        "targets": {"speedup_median": TARGET_SPEEDUP, "cost_ratio": TARGET_COST_RATIO,
                    "speedup_vs_acados_median": TARGET_SPEEDUP_ACADOS,
                    "cost_ratio_vs_acados": TARGET_COST_RATIO_ACADOS, "speedup_vs_ltv_median": TARGET_SPEEDUP_LTV},
        "machine": info,
        "rows": rows,
    }
    stem = "peer" if task_name == "zigzag" else f"peer_{task_name}"
    path = Path(out) if out is not None else RESULTS / f"{stem}{'_quick' if quick else ''}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print_table(result, console)
    if console is None:
        print(f"wrote {path}")
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="zigzag", choices=sorted(TASKS), help="the reaching task (default zigzag)")
    parser.add_argument("--quick", action="store_true", help="a short closed loop (zigzag 1 s, chain 0.5 s)")
    parser.add_argument("--duration", type=float, default=None, help="closed-loop seconds")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/peer[_TASK][_quick].json)")
    parser.add_argument("--peer-free", action="store_true", help="also run the CasADi peer with S = H")
    parser.add_argument("--jit", dest="jit", action="store_true", default=None,
                        help="also run the JIT-compiled CasADi peer (default: zigzag's full run only)")
    parser.add_argument("--no-jit", dest="jit", action="store_false", help="skip the JIT-compiled peer")
    parser.add_argument("--acados-full", action="store_true", help="also run acados with full condensing")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--rounds", type=int, default=ROUNDS,
                        help=f"closed loops of each fast controller, in rotating orders (default {ROUNDS})")
    args = parser.parse_args(argv)
    run(quick=args.quick, duration=args.duration, out=args.out, progress=not args.no_progress,
        peer_free=args.peer_free, jit=args.jit, task_name=args.task, acados_full=args.acados_full,
        rounds=args.rounds)
    return 0


if __name__ == "__main__":
    sys.exit(main())
