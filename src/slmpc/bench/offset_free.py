"""Offset-free MPC on the robot a lab has: what the estimator removes, and what it costs.

Sections (each a measure function returning plain data; plots and the table apart):

- ``sweep``: ``slmpc sweep`` over the grid of ``examples/two_link.toml`` (link masses
  -20/0/+20 %, a constant 0.5 N m on both joints, two starts), without and with the
  estimator (``examples/two_link_offset_free.toml``: angles measured with 1e-3 rad
  noise): how many points end within 0.05 and 0.01 rad.
- ``monte_carlo``: 200 random plants (link masses +-30 %, friction +-100 %, a constant
  +-0.5 N m per joint, start +-0.2 rad), with and without offset-free action.
- ``panda``: the Panda in MuJoCo whose link masses are 15 % above the controller's
  model, angles measured with 1e-3 rad noise: final error and the jitter at rest.
- ``soft``: the King-Louie-like soft arm whose stiffness is 20 % above the model's.
- ``blocked``: the two-link arm blocked for 2 s by a rigid block in MuJoCo, then
  released: the disturbance estimate against its bound, the overshoot after release.
- ``overhead``: the estimator's share of a Coupled-Torque QP step on the 7-joint chain
  (the task of :mod:`slmpc.bench.step_breakdown`), with and without, interleaved; split
  into the filter's share and the controller's own (:func:`~slmpc.bench.offset_free.measure_overhead`).
- ``overhead_paired``: the same share on the same states: a controller without an
  estimator solves each step at the estimate the estimated controller's step gave
  (:func:`~slmpc.bench.offset_free.measure_overhead_paired`); ``overhead`` compares two
  closed loops, which on this chain follow different trajectories.
- ``overhead_iterated``, ``overhead_paired_iterated``: both on the iterated Coupled-Torque
  step (``coupling_iterations=3``).

``quick=True`` shrinks every section (for the tests); the figures of the note come
from the full run: ``python benchmarks/bench_offset_free.py``. ``--section NAME`` runs
only those sections and replaces theirs in the results JSON, keeping the others.
"""

from __future__ import annotations

import copy
import tempfile
import time
from pathlib import Path

import numpy as np

import slmpc
from slmpc import config
from slmpc.estimation import CoupledTorqueKalman, Estimate, KalmanEstimator
from slmpc.simulation import Sensor

ROOT = Path(__file__).resolve().parents[3]
EXAMPLES = ROOT / "examples"
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "offset_free"
TIGHT, LOOSE = 0.01, 0.05


def _sweep_rows(cfg: dict, monte_carlo: int | None, workers: int) -> list[dict]:
    from slmpc.tuning import sweep
    from slmpc.tuning.toml_writer import dump_toml

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.toml"
        path.write_text(dump_toml(cfg))
        result = sweep(path, monte_carlo=monte_carlo, workers=workers, out=Path(tmp) / "out", progress=False)
    return result.rows


def _variants(quick: bool) -> dict[str, dict]:
    """The offset-free config and the same without its estimator (the full state, noisy)."""
    free = config.load_toml(EXAMPLES / "two_link_offset_free.toml")
    plain = copy.deepcopy(free)
    plain["sensor"] = {"measured": "state", "noise": free["sensor"]["noise"], "seed": 0}
    plain["estimator"] = {"type": "none"}
    for cfg in (free, plain):
        cfg["task"]["tolerance"] = LOOSE
        if quick:
            cfg["task"]["duration"] = 1.0
    return {"without estimator": plain, "offset-free": free}


def _count(rows: list[dict]) -> dict:
    err = np.array([r.get("final_position_error", np.inf) for r in rows], dtype=float)
    err = np.where(np.isfinite(err), err, np.inf)
    return {"points": len(rows), "within_0.05": int(np.sum(err <= LOOSE)), "within_0.01": int(np.sum(err <= TIGHT)),
            "median_error": float(np.median(err)) if len(err) else float("nan"),
            "worst_error": float(err.max()) if len(err) else float("nan"), "errors": err.tolist()}


def measure_sweep(quick: bool = False, workers: int = 2) -> dict:
    """Grid sweep, without and with the estimator."""
    out = {}
    for name, cfg in _variants(quick).items():
        if quick:
            cfg["sweep"]["grid"] = {"m": [0.0, 20.0], "disturbance": [0.5]}
        out[name] = _count(_sweep_rows(cfg, None, workers))
    return out


def measure_monte_carlo(samples: int = 200, quick: bool = False, workers: int = 2) -> dict:
    """Monte Carlo over masses, friction, constant torques and starts, without and with."""
    out = {}
    for name, cfg in _variants(quick).items():
        cfg["sweep"]["monte_carlo"]["samples"] = samples
        out[name] = _count(_sweep_rows(cfg, samples, workers))
    return out


# ----------------------------------------------------------------------------------------
def _run(model, plant, x0, goal, duration, estimator, linearization="fixed_state", noise=1e-3, **mpc):
    ctrl = slmpc.MPC(model, linearization=linearization, solver="qp", estimator=estimator, **mpc)
    sensor = Sensor(plant.model if hasattr(plant, "model") else plant,
                    measured="position" if estimator is not None else "state", noise=noise, seed=0)
    return slmpc.simulate(plant, ctrl, x0, goal, duration, sensor=sensor), ctrl


def _outcome(res, tail_s: float = 1.0) -> dict:
    dt = res.dt
    tail = max(1, int(round(tail_s / dt)))
    q = res.x[-tail:][:, res.positions]
    return {"final_error": res.final_position_error,
            "tail_mean_error": float(np.mean(res.position_error()[-tail:])),
            "jitter_rms": float(np.sqrt(np.mean((q - q.mean(axis=0)) ** 2))),
            "fallbacks": int(res.summary()["fallback_steps"]), "t": res.t.tolist(),
            "error": res.position_error().tolist()}


def measure_panda(quick: bool = False) -> dict:
    """The Panda in MuJoCo, link masses +15 %, angles with 1e-3 rad noise."""
    from slmpc.plants import mujoco_plant

    model = slmpc.robots.inner_pd(slmpc.robots.load("panda"), kp=20.0, kd=6.0)
    heavy = slmpc.robots.inner_pd(slmpc.robots.load("panda", mass_scale=1.15), kp=20.0, kd=6.0,
                                  gravity_compensation=model.arm)
    x0 = model.goal_state([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    goal = model.goal_state([0.5, -0.3, 0.3, -1.8, 0.4, 1.9, 0.3])
    n = model.n
    opts = dict(dt=0.02, horizon=25, segments=5, Q=[100.0] * n + [10.0] * n, R=0.01)
    duration = 1.0 if quick else 6.0
    out = {}
    for name, est in (("without estimator", None), ("offset-free", "kalman")):
        plant = mujoco_plant(heavy, x0)
        res, _ = _run(model, plant, x0, goal, duration, est, **opts)
        out[name] = _outcome(res)
    return out


def measure_soft(quick: bool = False) -> dict:
    """The King-Louie-like soft arm, stiffness +20 %."""
    soft = slmpc.robots.load("king_louie_arm")
    stiffer = slmpc.robots.soft_arm(soft.arm, stiffness=1.2 * soft.stiffness, gamma_plus=soft.gamma_plus,
                                    gamma_minus=soft.gamma_minus, alpha_plus=soft.alpha_plus,
                                    alpha_minus=soft.alpha_minus, p_max=soft.p_max)
    n = soft.n
    Q = np.concatenate([np.full(n, 100.0), np.full(n, 1.0), np.zeros(2 * n)])
    x0, goal = soft.goal_state(np.zeros(n)), soft.goal_state(np.array([0.4, -0.3, 0.3, 0.2]))
    out = {}
    for name, est in (("without estimator", None), ("offset-free", "kalman")):
        res, _ = _run(soft, stiffer, x0, goal, 1.0 if quick else 8.0, est, dt=0.02, horizon=25, segments=5, Q=Q,
                      R=np.full(2 * n, 1e-10))
        out[name] = _outcome(res)
    return out


class _Released:
    """A scene plant whose obstacle disappears ``hold`` seconds after the first contact."""

    def __init__(self, plant, hold: float):
        self.plant, self.hold, self.contact_at, self.released_at = plant, hold, None, None

    def __getattr__(self, name):
        return getattr(self.plant, name)

    def step(self, u, dt):
        x = self.plant.step(u, dt)
        p = self.plant
        if self.contact_at is None and max(p.force_log[-p.substeps:], default=0.0) > 0.0:
            self.contact_at = p.t
        if self.released_at is None and self.contact_at is not None and p.t >= self.contact_at + self.hold:
            p.mj_model.geom_contype[p._geom] = 0
            p.mj_model.geom_conaffinity[p._geom] = 0
            self.released_at = p.t
        return x


def measure_blocked(quick: bool = False) -> dict:
    """Two-link arm (inner PD), a rigid block across the reach for 2 s after contact."""
    from slmpc.plants.scenes import obstacle_across_path, scene_plant

    model = slmpc.robots.inner_pd(slmpc.robots.two_link(), kp=5.0, kd=1.0)
    q0, qg = np.array([-0.6, 0.4]), np.array([0.4, 0.6])
    x0, goal = model.goal_state(q0), model.goal_state(qg)
    obstacle = obstacle_across_path(model, q0, qg, "block", fraction=0.5)
    out = {}
    for name, est in (("without estimator", None), ("offset-free", "kalman")):
        plant = _Released(scene_plant(model, obstacle, x0), hold=2.0)
        res, ctrl = _run(model, plant, x0, goal, 2.0 if quick else 7.0, est, dt=0.02, horizon=25, segments=5,
                         Q=[100, 100, 10, 10], R=0.01)
        row = _outcome(res)
        d = res.info.get("disturbance_estimate")
        travel = np.abs(qg - q0)
        if plant.released_at is not None:
            after = res.t[:-1] >= plant.released_at
            past = (res.x[:-1][after][:, :2] - qg) * np.sign(qg - q0)
            row["overshoot_percent"] = float(100 * max(0.0, (past / travel).max())) if after.any() else 0.0
        row.update(contact_at=plant.contact_at, released_at=plant.released_at)
        if d is not None:
            d_max = ctrl.estimator.d_max
            row.update(d_max=d_max.tolist(), d_peak=np.abs(d).max(axis=0).tolist(),
                       within_bound=bool(np.all(np.abs(d) <= d_max + 1e-9)), jumps=int(ctrl.estimator.jumps),
                       disturbance=d.tolist())
        out[name] = row
    return out


# ----------------------------------------------------------------------------------------
class _FixedEstimate:
    """An "estimator" that hands on the measured state and a constant joint force: what the
    controller's own offset-free action costs (the target under ``d``, ``F d`` in the
    prediction) with no filter at all."""

    linearization = None

    def __init__(self, model, dt: float, d: np.ndarray):
        self.ny, self.nd, self.dt, self.d = model.nx, d.size, dt, d
        self.d_max = np.full(d.size, np.inf)

    def reset(self) -> None:
        pass

    def update(self, y, u_applied, *_):
        return Estimate(np.array(y, dtype=float), self.d.copy(), np.zeros(self.nd, dtype=bool))


#: the variant that isolates the controller's share (``_FixedEstimate``)
NO_FILTER = "no filter: true state, fixed d"
#: the per-joint filters on Coupled Torque's own blocks (``CoupledTorqueKalman``)
PER_JOINT = "offset-free, per-joint filters"
#: the steady-state filter (``KalmanEstimator(gain="steady")``: a constant gain, no covariance)
STEADY = "offset-free, steady gain"
#: the variants of the overhead sections: name -> estimator for (model, dt)
OVERHEAD_VARIANTS = {
    "without estimator": lambda model, dt: None,
    "offset-free": lambda model, dt: KalmanEstimator(model, dt),
    "offset-free, NumPy filter": lambda model, dt: KalmanEstimator(model, dt, jit=False),
    PER_JOINT: lambda model, dt: CoupledTorqueKalman(model, dt),
    STEADY: lambda model, dt: KalmanEstimator(model, dt, gain="steady", disturbance_rate=3.0),
    NO_FILTER: lambda model, dt: _FixedEstimate(model, dt, np.full(model.n, 0.05)),
}


#: consecutive steps of one variant in the interleaved overhead runs
OVERHEAD_BLOCK = 10


def _overhead_runs(model, goal, x0, variants: dict, steps: int, coupling_iterations: int, times: dict,
                   filter_times=None) -> dict:
    """Closed-loop CT-QP runs on the chain, one per variant (``name -> estimator``),
    interleaved: ``OVERHEAD_BLOCK`` steps of one variant, then as many of the next (in
    an order that rotates), so that all see the same load of a shared machine while each
    still runs a stretch of steps on its own, as a controller does. Each step's time (ms,
    past the warm-up) goes into ``times[name]``; with ``filter_times`` each filter's
    ``update`` is timed too (a shim around it: runs of their own, so that the whole steps
    are timed without it). Returns each run's final position error."""
    from slmpc.bench.step_breakdown import DT, HORIZON, SEGMENTS, WARMUP

    n = model.n
    runs = {}
    for name, est in variants.items():
        ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=DT, horizon=HORIZON,
                         segments=SEGMENTS, Q=[100.0] * n + [1.0] * n, R=0.01, estimator=est,
                         coupling_iterations=coupling_iterations)
        if filter_times is not None:
            ctrl.estimator.update = _timed(est.update, filter_times.setdefault(name, []))
        runs[name] = (ctrl, slmpc.simulation.Plant(model, x0), isinstance(est, (KalmanEstimator, CoupledTorqueKalman)))
    names = list(runs)
    state = {name: x0.copy() for name in names}
    for start in range(0, steps, OVERHEAD_BLOCK):
        turn = (start // OVERHEAD_BLOCK) % len(names)
        for name in names[turn:] + names[:turn]:
            ctrl, plant, angles = runs[name]
            x = state[name]
            for k in range(start, min(start + OVERHEAD_BLOCK, steps)):
                t0 = time.perf_counter()
                u = ctrl.step(x[:n] if angles else x, goal)
                if k >= WARMUP:
                    times[name].append(1e3 * (time.perf_counter() - t0))
                x = plant.step(u, DT)
            state[name] = x
    for v in (filter_times or {}).values():
        del v[:WARMUP]
    for name, (ctrl, _, _) in runs.items():  # how the filters fared: their jumps and restarts
        est = ctrl.estimator
        if hasattr(est, "jumps"):
            times.setdefault("_filter_events", {})[name] = {"jumps": int(est.jumps),
                                                           "restarts": int(getattr(est, "restarts", 0))}
    return {name: float(np.abs(x[:n] - goal[:n]).max()) for name, x in state.items()}


def _timed(update, into: list):
    def timed(*args):
        t0 = time.perf_counter()
        out = update(*args)
        into.append(1e3 * (time.perf_counter() - t0))
        return out

    return timed


def measure_overhead(steps: int = 300, rounds: int = 3, coupling_iterations: int = 0) -> dict:
    """Whole CT-QP step on the 7-joint chain with and without the estimator, interleaved
    (``coupling_iterations``: the iterated form, which reaches the goal on this chain).

    Variants (``OVERHEAD_VARIANTS``): without an estimator (the full state measured);
    offset-free with the compiled filter (the default) and with its NumPy twin
    (``jit=False``, the filter before it was compiled); ``PER_JOINT``, the filters on
    Coupled Torque's own blocks; ``STEADY``, the steady-state filter (a constant gain and
    a linearly implicit Euler prediction); and ``NO_FILTER``, the true
    state and a constant ``d`` with no filter, whose excess over the plain step is the
    controller's own share of offset-free MPC (the target under ``d`` and ``F d`` in the
    prediction). ``filter_in_step_ms``: the filter's ``update`` inside the closed loop,
    timed in runs of their own.
    """
    from slmpc.bench.step_breakdown import DT, KD, KP, N_LINKS

    arm = slmpc.robots.planar_chain(N_LINKS, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=KP, kd=KD)
    x0 = np.concatenate([np.full(N_LINKS, -0.3), np.zeros(N_LINKS)])
    goal = np.concatenate([np.full(N_LINKS, 0.2), np.zeros(N_LINKS)])
    times = {name: [] for name in OVERHEAD_VARIANTS}
    for _ in range(rounds):
        final_error = _overhead_runs(model, goal, x0, {k: make(model, DT) for k, make in OVERHEAD_VARIANTS.items()},
                                     steps, coupling_iterations, times)
    events = times.pop("_filter_events", {})
    base = float(np.median(times["without estimator"]))
    stats = {}
    for name, v in times.items():
        median = float(np.median(v))
        stats[name] = {"median": median, "p99": float(np.percentile(v, 99)), "ratio_median": median / base,
                       "added_percent": 100 * (median / base - 1), "final_error": final_error[name],
                       **events.get(name, {})}
    filters = ("offset-free", "offset-free, NumPy filter", PER_JOINT, STEADY)
    filter_times: dict = {}
    _overhead_runs(model, goal, x0, {k: OVERHEAD_VARIANTS[k](model, DT) for k in filters}, steps,
                   coupling_iterations, {k: [] for k in filters}, filter_times)
    for name, v in filter_times.items():
        stats[name]["filter_in_step_ms"] = float(np.median(v))
        stats[name]["filter_in_step_p99_ms"] = float(np.percentile(v, 99))
    free = stats["offset-free"]
    # each filter's share from its own update, timed in the loop, against the plain step: the
    # whole-step difference also holds how each filter's estimates steer the closed loop
    for name in filters:
        stats[name]["filter_share_percent"] = 100 * stats[name]["filter_in_step_ms"] / base
        stats[name]["estimator_percent"] = stats[name]["filter_share_percent"] + stats[NO_FILTER]["added_percent"]
    return {**stats, "ratio_median": free["ratio_median"], "added_percent": free["added_percent"],
            "coupling_iterations": coupling_iterations,
            "controller_share_percent": stats[NO_FILTER]["added_percent"],
            "filter_share_percent": free["added_percent"] - stats[NO_FILTER]["added_percent"]}


#: the filters of the paired overhead runs (``measure_overhead_paired``)
PAIRED = (STEADY, "offset-free")


def measure_overhead_paired(steps: int = 300, rounds: int = 3, coupling_iterations: int = 0) -> dict:
    """What the estimator adds to a CT-QP step on the 7-joint chain, on the same states.

    ``measure_overhead`` compares two closed loops, and on this chain, where the frozen
    coupling oscillates, they follow different trajectories (other states, other solver
    iterations). Here each filter's controller drives the loop (angles measured), and a
    controller without an estimator solves the step at the estimate that step gave.
    The two take turns to go first, so that neither always runs on the caches the other
    warmed; on the steps the plain one goes first it takes the previous estimate. Both
    then solve one trajectory's problems, and the difference of their step times is the
    filter's update plus the controller's offset-free work (the target under ``d`` and
    ``F d`` in the prediction). Returns, per filter (``PAIRED``): both steps' median and
    p99 (ms), ``added_percent`` (of the medians), the median of the per-step differences
    (``paired_added_ms``, ``paired_added_percent``), and both controllers' mean solver
    iterations (the same work when these agree). ``same_iterations_*``: the same on the
    steps where both solvers took as many iterations, which leaves out the closed loop's
    own effect (an estimate that moves the target moves which bounds the plan meets) and
    keeps the filter's and the target's cost.
    """
    from slmpc.bench.step_breakdown import DT, HORIZON, KD, KP, N_LINKS, SEGMENTS, WARMUP

    arm = slmpc.robots.planar_chain(N_LINKS, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=KP, kd=KD)
    x0 = np.concatenate([np.full(N_LINKS, -0.3), np.zeros(N_LINKS)])
    goal = np.concatenate([np.full(N_LINKS, 0.2), np.zeros(N_LINKS)])
    common = {"linearization": "coupled_torque", "solver": "qp", "dt": DT, "horizon": HORIZON,
              "segments": SEGMENTS, "Q": [100.0] * N_LINKS + [1.0] * N_LINKS, "R": 0.01,
              "coupling_iterations": coupling_iterations}
    out = {"coupling_iterations": coupling_iterations}
    for name in PAIRED:
        t_est, t_plain, it_est, it_plain = [], [], [], []
        for _ in range(rounds):
            estimated = slmpc.MPC(model, estimator=OVERHEAD_VARIANTS[name](model, DT), **common)
            plain = slmpc.MPC(model, **common)
            plant, x, state = slmpc.simulation.Plant(model, x0), x0.copy(), x0.copy()
            for k in range(steps):
                if k % 2:
                    t0 = time.perf_counter()
                    plain.step(state, goal)
                    t1 = time.perf_counter()
                    u = estimated.step(x[:N_LINKS], goal)
                    t2 = time.perf_counter()
                    te, tp = t2 - t1, t1 - t0
                else:
                    t0 = time.perf_counter()
                    u = estimated.step(x[:N_LINKS], goal)
                    t1 = time.perf_counter()
                    state = estimated.estimate.x.copy()
                    t2 = time.perf_counter()
                    plain.step(state, goal)
                    te, tp = t1 - t0, time.perf_counter() - t2
                state = estimated.estimate.x.copy()
                if k >= WARMUP:
                    t_est.append(1e3 * te)
                    t_plain.append(1e3 * tp)
                    it_est.append(estimated.records[-1].iterations)
                    it_plain.append(plain.records[-1].iterations)
                x = plant.step(u, DT)
        te, tp = np.array(t_est), np.array(t_plain)
        same = np.array(it_est) == np.array(it_plain)  # the steps on which both solvers did the same work
        base = float(np.median(tp))
        out[name] = {"median": float(np.median(te)), "p99": float(np.percentile(te, 99)),
                     "plain_median": base, "plain_p99": float(np.percentile(tp, 99)),
                     "added_percent": 100 * (float(np.median(te)) / base - 1),
                     "paired_added_ms": float(np.median(te - tp)),
                     "paired_added_percent": 100 * float(np.median(te - tp)) / base,
                     "iterations_mean": float(np.mean(it_est)), "plain_iterations_mean": float(np.mean(it_plain)),
                     "same_iterations_steps": int(same.sum()), "steps": int(same.size),
                     "same_iterations_median": float(np.median(te[same])),
                     "same_iterations_plain_median": float(np.median(tp[same])),
                     "same_iterations_added_ms": float(np.median(te[same] - tp[same])),
                     "same_iterations_added_percent": 100 * float(np.median(te[same] - tp[same]))
                     / float(np.median(tp[same])),
                     "final_error": float(np.abs(x[:N_LINKS] - goal[:N_LINKS]).max())}
    return out


SECTIONS = ("sweep", "monte_carlo", "panda", "soft", "blocked", "overhead", "overhead_iterated", "overhead_paired",
            "overhead_paired_iterated")


def run(quick: bool = False, sections=SECTIONS, workers: int = 2, progress=None) -> dict:
    """Every section; ``{section: data}`` plus the machine."""
    from slmpc.reporting import machine_info

    measure = {"sweep": lambda: measure_sweep(quick, workers),
               "monte_carlo": lambda: measure_monte_carlo(8 if quick else 200, quick, workers),
               "panda": lambda: measure_panda(quick), "soft": lambda: measure_soft(quick),
               "blocked": lambda: measure_blocked(quick),
               "overhead": lambda: measure_overhead(60 if quick else 300, 1 if quick else 3),
               "overhead_iterated": lambda: measure_overhead(60 if quick else 300, 1 if quick else 2, 3),
               "overhead_paired": lambda: measure_overhead_paired(60 if quick else 300, 1 if quick else 3),
               "overhead_paired_iterated": lambda: measure_overhead_paired(60 if quick else 300, 1 if quick else 2, 3)}
    out = {"quick": quick, "machine": machine_info()}
    for name in sections:
        t0 = time.perf_counter()
        out[name] = measure[name]()
        out[name]["wall_s"] = time.perf_counter() - t0
        if progress is not None:
            progress.advance()
    return out


# ----------------------------------------------------------------------------------------
def rows(result: dict) -> list[list[str]]:
    """Table rows: section, variant, the section's figure."""
    table = []
    for name in ("sweep", "monte_carlo"):
        for variant, r in result.get(name, {}).items():
            if isinstance(r, dict) and "points" in r:
                table.append([name, variant, f"{r['within_0.01']}/{r['points']} within 0.01 rad, "
                              f"{r['within_0.05']}/{r['points']} within 0.05; worst {r['worst_error']:.2g} rad"])
    for name in ("panda", "soft"):
        for variant, r in result.get(name, {}).items():
            if isinstance(r, dict) and "final_error" in r:
                table.append([name, variant, f"final {r['final_error']:.2g} rad, jitter at rest "
                              f"{r['jitter_rms']:.2g} rad rms, {r['fallbacks']} fallbacks"])
    for variant, r in result.get("blocked", {}).items():
        if isinstance(r, dict) and "final_error" in r:
            extra = f", |d| peak {np.round(r['d_peak'], 2).tolist()} <= bound {np.round(r['d_max'], 1).tolist()}" \
                if "d_peak" in r else ""
            table.append(["blocked", variant, f"overshoot after release {r.get('overshoot_percent', float('nan')):.1f} %"
                          f" of the move, final {r['final_error']:.2g} rad{extra}"])
    for name, what in (("overhead", "CT-QP step, 7 joints"), ("overhead_iterated", "iterated CT-QP (k=3)")):
        if name in result:
            r = result[name]
            base = r["without estimator"]
            for variant in OVERHEAD_VARIANTS:
                if variant == "without estimator" or variant not in r:
                    continue
                v = r[variant]
                alone = f"; the filter in the step {v['filter_in_step_ms']:.3f} ms " \
                        f"({v['filter_share_percent']:.1f} %; with the controller's share " \
                        f"{v['estimator_percent']:.1f} %)" if "filter_in_step_ms" in v else ""
                if v.get("restarts") or v.get("jumps"):
                    alone += f"; {v.get('jumps', 0)} jumps, {v.get('restarts', 0)} restarts"
                table.append([name, f"{what}: {variant}",
                              f"{base['median']:.3f} -> {v['median']:.3f} ms median ({v['added_percent']:+.1f} %), "
                              f"p99 {base['p99']:.3f} -> {v['p99']:.3f} ms{alone}"])
            if "controller_share_percent" in r:
                table.append([name, f"{what}: offset-free, split",
                              f"the controller's own {r['controller_share_percent']:+.1f} % (target under d, F d), "
                              f"the filter's {r['filter_share_percent']:+.1f} %"])
    for name, what in (("overhead_paired", "CT-QP step, 7 joints"), ("overhead_paired_iterated", "iterated CT-QP (k=3)")):
        for variant in PAIRED:
            v = result.get(name, {}).get(variant)
            if v is None:
                continue
            table.append([name, f"{what}: {variant}, on the same states",
                          f"{v['plain_median']:.3f} -> {v['median']:.3f} ms median ({v['added_percent']:+.1f} %; "
                          f"per step {v['paired_added_ms'] * 1e3:.1f} us, {v['paired_added_percent']:+.1f} %), "
                          f"solver iterations {v['plain_iterations_mean']:.2f} / {v['iterations_mean']:.2f}"
                          + (f"; as many iterations on both ({v['same_iterations_steps']} of {v['steps']} steps): "
                             f"{v['same_iterations_added_ms'] * 1e3:.1f} us, {v['same_iterations_added_percent']:+.1f} %"
                             if "same_iterations_steps" in v else "")])
    return table


def plot(result: dict, out_dir: Path) -> list[Path]:
    """Error over time (Panda, soft arm, blocked arm) and the sweeps' final errors."""
    from slmpc.reporting import pyplot, save_figure

    plt = pyplot()
    paths = []
    runs = [(k, result[k]) for k in ("panda", "soft", "blocked") if k in result]
    if runs:
        fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.2), squeeze=False)
        for ax, (name, data) in zip(axes[0], runs):
            for variant, r in data.items():
                if isinstance(r, dict) and "error" in r:
                    ax.semilogy(r["t"], np.maximum(r["error"], 1e-7), label=variant)
            if name == "blocked" and data.get("offset-free", {}).get("released_at"):
                ax.axvline(data["offset-free"]["released_at"], color="grey", ls=":", label="released")
            ax.axhline(TIGHT, color="k", lw=0.6, ls="--")
            ax.set(title=name, xlabel="t [s]", ylabel="joint-position error [rad]")
            ax.legend(fontsize=7)
        paths.append(save_figure(fig, Path(out_dir) / "error_over_time.png"))
    mc = [(k, result[k]) for k in ("sweep", "monte_carlo") if k in result]
    if mc:
        fig, axes = plt.subplots(1, len(mc), figsize=(4.2 * len(mc), 3.2), squeeze=False)
        for ax, (name, data) in zip(axes[0], mc):
            for variant, r in data.items():
                if isinstance(r, dict) and "errors" in r:
                    e = np.maximum(np.asarray(r["errors"], dtype=float), 1e-7)
                    ax.hist(np.log10(e[np.isfinite(e)]), bins=30, alpha=0.6, label=variant)
            ax.axvline(np.log10(TIGHT), color="k", lw=0.6, ls="--")
            ax.set(title=f"{name}: final errors", xlabel="log10 final error [rad]", ylabel="points")
            ax.legend(fontsize=7)
        paths.append(save_figure(fig, Path(out_dir) / "final_errors.png"))
    return paths


def main(argv=None) -> dict:
    """Command line of ``benchmarks/bench_offset_free.py``: run, write the JSON and figures, print the table."""
    import argparse

    from rich.console import Console

    from slmpc.reporting import Progress, print_table, write_results

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    parser.add_argument("--section", action="append", choices=SECTIONS, help="only these (repeatable)")
    parser.add_argument("--workers", type=int, default=2, help="sweep worker processes (default 2)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the JSON and the plots")
    args = parser.parse_args(argv)
    sections = tuple(args.section or SECTIONS)
    import sys

    with Progress(sys.stderr.isatty(), transient=True) as bar, bar.task("offset-free", len(sections)):
        result = run(args.quick, sections, args.workers, progress=bar)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "offset_free_quick.json" if args.quick else "offset_free.json"
    path = args.out / name
    write_results(path, result, args.section and sections)
    figures = plot(result, args.out)
    console = Console()
    print_table(console, "Offset-free MPC", ("section", "variant", "result"), rows(result), left=(0, 1, 2))
    console.print(f"wrote {path} and {len(figures)} figures")
    return result


if __name__ == "__main__":
    main()
