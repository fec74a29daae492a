"""Where a control step's time goes: the whole step next to its solve.

The task of the coupled-arm measurements: a 7-joint planar chain (m 1, l 0.3, lc 0.15,
inertia 0.01, friction 0.1 per link) under the low-gain inner PD (kp 20, kd 5), from
``q = -0.3`` to ``0.2`` rad on every joint, ``dt`` 0.01 s, horizon 50, 10 segments,
QP solver. Per closed-loop step it records what a user waits for (``MPC.step``, wall
clock) and, from the step's record, the transcription (linearize + discretize +
the step problem) and the solve. The plant (RK4) is not timed.

``--baseline-src DIR`` measures another checkout's ``src`` (e.g. a ``git worktree``
of an earlier commit) in the same run: both run in subprocesses, alternating round by
round, so that the machine's load falls on both alike and the ratio is fair.

The measuring half (:func:`measure`) uses only the public API that every version of
slmpc has, so this file can run as a script against an older ``slmpc``::

    python src/slmpc/bench/step_breakdown.py --worker LINEARIZATION STEPS
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

N_LINKS = 7
DT = 0.01
HORIZON = 50
SEGMENTS = 10
KP, KD = 20.0, 5.0
#: steps left out of the statistics (compilation, OSQP set-up, first warm starts)
WARMUP = 20
LINEARIZATIONS = ("coupled_torque", "fixed_state", "taylor")
#: the controllers measured: name -> (linearization, extra MPC options); the plain names
#: are the linearizations, ``iterated_ct_k3`` is Coupled Torque with three cooperative
#: iterations (``iterated_ct_k1`` one, ``mass_ct_k1`` one in mass coordinates), a ``+split`` suffix runs the real-time-iteration split (``MPC.prepare``
#: after each command, ``MPC.feedback`` at the next measurement: its time is the
#: step's latency)
VARIANTS = {"coupled_torque": ("coupled_torque", {}), "fixed_state": ("fixed_state", {}),
            "taylor": ("taylor", {}), "iterated_ct_k3": ("coupled_torque", {"coupling_iterations": 3}),
            "iterated_ct_k1": ("coupled_torque", {"coupling_iterations": 1}),
            "mass_ct_k1": ("coupled_torque", {"coupling_iterations": 1, "coupling_coordinates": "mass"})}
DEFAULT_OUTPUT = Path(__file__).resolve().parents[3] / "benchmarks" / "results" / "step.json"


def measure(variant: str, steps: int) -> dict:
    """Run the closed loop for ``steps`` steps; per-step times in milliseconds.

    ``variant``: a key of ``VARIANTS`` (this module), optionally with ``+split``.

    Returns
    -------
    dict
        ``step``, ``transcribe``, ``solve``: lists of per-step milliseconds (warm-up
        steps dropped; under the split, ``step`` is the feedback and ``prepare`` the
        preparation after it); ``final_error``: the largest joint error at the end
        [rad]; ``statuses``: how many steps ended with each status.
    """
    import numpy as np

    import slmpc
    from slmpc.simulation import Plant

    name, _, mode = variant.partition("+")
    linearization, options = VARIANTS[name]
    split = mode == "split"
    arm = slmpc.robots.planar_chain(N_LINKS, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=KP, kd=KD)
    ctrl = slmpc.MPC(model, linearization=linearization, solver="qp", dt=DT, horizon=HORIZON, segments=SEGMENTS,
                     Q=[100.0] * N_LINKS + [1.0] * N_LINKS, R=0.01, **options, **({"split": True} if split else {}))
    x = np.concatenate([np.full(N_LINKS, -0.3), np.zeros(N_LINKS)])
    goal = np.concatenate([np.full(N_LINKS, 0.2), np.zeros(N_LINKS)])
    plant = Plant(model, x)
    wall, prepare, statuses = [], [], {}
    for _ in range(steps):
        t0 = time.perf_counter()
        u = ctrl.feedback(x, goal) if split else ctrl.step(x, goal)
        wall.append(time.perf_counter() - t0)
        status = str(ctrl.records[-1].status)
        statuses[status] = statuses.get(status, 0) + 1
        if split:
            t0 = time.perf_counter()
            ctrl.prepare(goal)
            prepare.append(time.perf_counter() - t0)
        x = plant.step(u, DT)
    recs = ctrl.records[WARMUP:]
    ms = lambda values: [1e3 * v for v in values]  # noqa: E731
    out = {"step": ms(wall[WARMUP:]), "transcribe": ms(r.linearize_time for r in recs),
           "solve": ms(r.solve_time for r in recs), "final_error": float(np.abs(x[:N_LINKS] - goal[:N_LINKS]).max()),
           "statuses": statuses}
    if split:
        out["prepare"] = ms(prepare[WARMUP:])
    return out


def _worker_main(argv) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    print(json.dumps(measure(argv[0], int(argv[1]))))


# ----------------------------------------------------------------------------------------
def _run_worker(src: str | None, linearization: str, steps: int) -> dict:
    """One measurement in a fresh interpreter importing slmpc from ``src`` (None: this one)."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if src is not None:
        env["PYTHONPATH"] = str(src)
    else:
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[2])
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", linearization, str(steps)],
                         env=env, capture_output=True, text=True, check=True, timeout=1800)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _stats(values) -> dict:
    import numpy as np

    arr = np.asarray(values, dtype=float)
    return {"median": float(np.median(arr)), "p99": float(np.percentile(arr, 99)), "n": int(arr.size)}


def run(steps: int = 300, rounds: int = 3, linearizations=LINEARIZATIONS, baseline_src: str | None = None,
        progress=None) -> dict:
    """Measure every linearization (and the baseline, if given), alternating by round.

    Returns the JSON-ready result: per version and linearization the medians and p99
    of ``step``, ``transcribe`` and ``solve`` [ms], the step's time outside the solve,
    the final error and status counts; with a baseline, the ratios baseline / this.
    """
    versions = {"this": None} if baseline_src is None else {"this": None, "baseline": baseline_src}
    raw = {v: {lin: {"step": [], "transcribe": [], "solve": []} for lin in linearizations} for v in versions}
    extra = {v: {} for v in versions}
    for _ in range(rounds):
        for lin in linearizations:
            for version, src in versions.items():
                res = _run_worker(src, lin, steps)
                for key in res:
                    if key in ("step", "transcribe", "solve", "prepare"):
                        raw[version][lin].setdefault(key, []).extend(res[key])
                extra[version][lin] = {"final_error": res["final_error"], "statuses": res["statuses"]}
                if progress is not None:
                    progress.advance()
    results = {}
    for version in versions:
        results[version] = {}
        for lin in linearizations:
            data = raw[version][lin]
            outside = [s - v for s, v in zip(data["step"], data["solve"])]
            results[version][lin] = {**{k: _stats(v) for k, v in data.items()}, "outside_solve": _stats(outside),
                                     **extra[version][lin]}
    out = {"task": {"links": N_LINKS, "dt": DT, "horizon": HORIZON, "segments": SEGMENTS, "kp": KP, "kd": KD,
                    "solver": "qp", "steps": steps, "rounds": rounds, "warmup": WARMUP},
           "results": results}
    if baseline_src is not None:
        out["baseline_src"] = str(baseline_src)
        def ratio(lin, key):  # None where this version spends no time there (the split's transcription)
            mine = results["this"][lin].get(key, {}).get("median", 0.0)
            return results["baseline"][lin][key]["median"] / mine if mine > 0 else None

        out["ratios"] = {lin: {k: ratio(lin, k) for k in ("step", "transcribe", "solve", "outside_solve", "prepare")
                               if k in results["this"][lin]} for lin in linearizations}
    return out


def rows(result: dict) -> list[list[str]]:
    """Table rows: version, linearization, step / transcribe / solve / outside medians and p99."""
    table = []
    for version, per_lin in result["results"].items():
        for lin, r in per_lin.items():
            cell = lambda k: f"{r[k]['median']:.3f} / {r[k]['p99']:.3f}"  # noqa: E731
            table.append([version, lin, cell("step"), cell("transcribe"), cell("solve"), cell("outside_solve"),
                          cell("prepare") if "prepare" in r else "-", f"{r['final_error']:.2g}"])
    return table


COLUMNS = ("version", "linearization", "step [ms] med / p99", "transcribe", "solve", "step - solve",
           "prepare (split)", "final error [rad]")


def main(argv=None) -> dict:
    import argparse

    from slmpc.reporting import Progress, machine_info, print_table, to_jsonable

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps per run (default 300)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    parser.add_argument("--baseline-src", default=None, help="another checkout's src/ to measure beside this one")
    choices = (*VARIANTS, *(f"{v}+split" for v in VARIANTS))
    parser.add_argument("--linearization", action="append", choices=choices, metavar="VARIANT",
                        help=f"only these (repeatable; default the three linearizations): {', '.join(choices)}")
    parser.add_argument("--output", type=Path, default=DEFAULT_OUTPUT, help="JSON results file")
    args = parser.parse_args(argv)
    if args.steps <= WARMUP:
        parser.error(f"--steps must be > {WARMUP} (the warm-up steps are left out)")
    lins = tuple(args.linearization or LINEARIZATIONS)
    total = args.rounds * len(lins) * (2 if args.baseline_src else 1)
    with Progress(sys.stderr.isatty(), transient=True) as bar, bar.task("step breakdown", total):
        result = run(args.steps, args.rounds, lins, args.baseline_src, progress=bar)
    result["machine"] = machine_info()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(to_jsonable(result), indent=2))
    from rich.console import Console

    console = Console()
    print_table(console, "Whole control step vs solve (7-joint chain, inner PD, QP)", COLUMNS, rows(result),
                left=(0, 1))
    for lin, ratio in result.get("ratios", {}).items():
        parts = ", ".join(f"{k.replace('outside_solve', 'step - solve')} {v:.2f}x" for k, v in ratio.items()
                          if v is not None)
        console.print(f"{lin}: baseline / this = {parts}")
    console.print(f"wrote {args.output}")
    return result


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        _worker_main(sys.argv[2:])
    else:
        main()
