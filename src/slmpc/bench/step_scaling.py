"""How the whole QP control step grows with the number of joints (Theorems 5.1-5.2).

Planar chains of ``N = 4 ... 256`` links (m 1, l 0.3, lc 0.15, inertia 0.01, friction
0.1) under the low-gain inner PD (kp 20, kd 5), H 50, S 10, dt 0.01, QP solver. For
each N and linearization, a short closed loop from ``q = -0.3`` towards ``0.2`` rad;
the whole ``MPC.step`` (what a user waits for) is timed after a warm-up, alternating the
linearizations step by step so the machine's load falls on all alike. The exponent is
the least-squares slope of ``log(median step)`` against ``log N`` (over every size, and
over N <= 64): the thesis's flop counts predict 1 for Coupled Torque (the joints apart)
and 2 for Fixed State (the product with the full model's matrices; its QP grows faster
still, so on large N the measured slope is above 2). ``coupled_torque`` takes a planar
chain's blocks by ``O(N)`` recursions (``slmpc.models._chain_ct``);
``coupled_torque_dense`` is the same step from the chain's dense factorization (what every
other arm takes, ``O(N^3)`` to form), beside it as the peer.

    python benchmarks/bench_step_scaling.py [--sizes 4 8 16 32 64 128 256] [--steps 40]
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "step_scaling.json"
SIZES = (4, 8, 16, 32, 64, 128, 256)
LINEARIZATIONS = ("coupled_torque", "coupled_torque_dense", "fixed_state")
WARMUP = 5


def _controller(n: int, linearization: str):
    import slmpc

    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
    dense = linearization == "coupled_torque_dense"
    ctrl = slmpc.MPC(model, linearization="coupled_torque" if dense else linearization, solver="qp", dt=0.01,
                     horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01)
    if dense:
        ctrl.data.chain_blocks = None  # the blocks from the dense factorization
    return model, ctrl


def measure(sizes=SIZES, steps: int = 40, progress=None) -> dict:
    """Per N and linearization: median and p99 of the whole step [ms]; the fitted exponents."""
    from slmpc.simulation import Plant

    out = {}
    for n in sizes:
        runs = {}
        for lin in LINEARIZATIONS:
            model, ctrl = _controller(n, lin)
            x = model.goal_state(np.full(n, -0.3))
            runs[lin] = [ctrl, Plant(model, x), x, model.goal_state(np.full(n, 0.2)), []]
        for k in range(steps + WARMUP):
            for lin, run in runs.items():  # alternating, step by step
                ctrl, plant, x, goal, times = run
                t0 = time.perf_counter()
                u = ctrl.step(x, goal)
                if k >= WARMUP:
                    times.append(1e3 * (time.perf_counter() - t0))
                run[2] = plant.step(u, 0.01)
            if progress is not None:
                progress.advance()
        out[n] = {lin: {"median": float(np.median(r[4])), "p99": float(np.percentile(r[4], 99)),
                        "fallbacks": int(r[0].fallbacks)} for lin, r in runs.items()}
    N = np.asarray(list(out), dtype=float)

    def slope(lin, keep):
        return float(np.polyfit(np.log(N[keep]), np.log([out[n][lin]["median"] for n in out])[keep], 1)[0])

    exponents = {lin: slope(lin, N > 0) for lin in LINEARIZATIONS}
    small = N <= 64
    return {"sizes": list(out), "steps": steps, "results": out, "exponents": exponents,
            "exponents_to_64": {lin: slope(lin, small) for lin in LINEARIZATIONS} if small.sum() >= 2 else {}}


def main(argv=None) -> dict:
    """Command line of ``benchmarks/bench_step_scaling.py``."""
    import argparse

    from rich.console import Console

    from slmpc.reporting import Progress, machine_info, print_table, to_jsonable

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    with Progress(sys.stderr.isatty(), transient=True) as bar, \
            bar.task("step scaling", len(args.sizes) * (args.steps + WARMUP)):
        result = measure(args.sizes, args.steps, bar)
    result["machine"] = machine_info()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(to_jsonable(result), indent=1))
    rows = [[str(n)] + [f"{r[lin]['median']:.3f} / {r[lin]['p99']:.3f}" for lin in LINEARIZATIONS]
            for n, r in result["results"].items()]
    rows.append(["exponent"] + [f"{result['exponents'][lin]:.2f}" for lin in LINEARIZATIONS])
    if result["exponents_to_64"]:
        rows.append(["exponent, N <= 64"] + [f"{result['exponents_to_64'][lin]:.2f}" for lin in LINEARIZATIONS])
    print_table(Console(), "Whole QP step against N (median / p99 ms)",
                ("N", "Coupled Torque (O(N) blocks)", "Coupled Torque (dense blocks)", "Fixed State"), rows)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
