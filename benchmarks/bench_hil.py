"""Hardware in the loop: deadlines at 100 and 500 Hz, and what the robot does under faults.

    python benchmarks/bench_hil.py            # 60 s runs, 20 s at 500 Hz, 6 s per fault
    python benchmarks/bench_hil.py --quick    # a few seconds each (smoke test)

Each run is :func:`slmpc.realtime.hil.run_hil`: the config's controller in the fixed-rate
loop, its plant in a MuJoCo robot process, UDP on loopback between them.

Deadline runs (no fault): the two-link arm of ``examples/two_link.toml`` (Coupled
Torque, GA with the step's budget 0.4 of the period) at 100 Hz; the Panda of
``examples/hil_panda.toml`` (Taylor, QP) at 100 Hz, and with Coupled Torque and the QP
(``examples/panda_reach.toml``, which the one-period actuation delay of a robot keeps
from its goal: the final error column); the two-link arm with Coupled Torque and the
QP at 500 Hz, sleeping to each deadline and busy-waiting its last 0.3 ms
(``spin``). Recorded: missed slots (late commands and slots skipped after an
overrun), p50/p99/p99.9/max of the controller's compute time and of the
measurement-to-command latency, wake-up jitter, the final joint error, the load average
and the CPU time the hypervisor stole from this VM during the run (``/proc/stat``).

Fault runs (two-link, QP, 100 Hz, watchdog 50 ms), each against the fault-free run:
random loss (5 %), loss bursts (150 ms every 2 s), 20 ms added latency, a 200 ms
controller stall, the controller process killed at 2 s, garbage packets (20 % of
cycles, every kind in turn). Recorded: watchdog holds and releases, whether each hold
began within the timeout, bad commands applied (must be 0), rejected packets by
reason, and the worst joint excursion from the fault-free run (run twice: the
difference between the two is the floor, what timing alone changes).

Results: ``benchmarks/results/hil/hil.json`` and the deadline plots of each run beside
it. Benchmarks measure; they assert no time.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads: small matrices
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from slmpc.realtime.faults import FAULTS  # noqa: E402
from slmpc.realtime.hil import plot_hil, run_hil  # noqa: E402
from slmpc.reporting import console, load_average, machine_info, print_table, to_jsonable  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "hil"
#: (name, config, solver, rate [Hz], seconds, seconds with --quick, spin [s])
DEADLINE_RUNS = [
    ("two_link GA 100 Hz", "examples/two_link.toml", None, 100.0, 60.0, 3.0, 0.0),
    ("panda Taylor-QP 100 Hz", "examples/hil_panda.toml", None, 100.0, 60.0, 3.0, 0.0),
    ("panda CT-QP 100 Hz", "examples/panda_reach.toml", "qp", 100.0, 20.0, 2.0, 0.0),
    ("two_link CT-QP 500 Hz", "examples/two_link.toml", "qp", 500.0, 20.0, 2.0, 0.0),
    ("two_link CT-QP 500 Hz spin 0.3 ms", "examples/two_link.toml", "qp", 500.0, 20.0, 2.0, 3e-4),
]
FAULT_CONFIG, FAULT_SOLVER, FAULT_RATE, FAULT_SECONDS = "examples/two_link.toml", "qp", 100.0, 6.0


def steal_seconds() -> float:
    """CPU time the hypervisor took from this VM so far (``/proc/stat`` steal, all CPUs) [s];
    NaN where there is no such field."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def measure_deadlines(quick: bool) -> list[dict]:
    """One fault-free run per :data:`DEADLINE_RUNS` entry: its summary, plots written."""
    rows = []
    for name, config, solver, rate, seconds, short, spin in DEADLINE_RUNS:
        load_before, steal_before = load_average(), steal_seconds()
        result = run_hil(ROOT / config, rate=rate, duration=short if quick else seconds, solver=solver, spin=spin)
        steal = steal_seconds() - steal_before
        folder = RESULTS / name.replace(" ", "_")
        plot_hil(result, folder)
        summary = result.summary()
        summary.pop("machine")
        rows.append({"name": name, "load_before": load_before, "load_after": load_average(), "steal_s": steal,
                     **summary})
    return rows


def measure_faults(quick: bool) -> list[dict]:
    """One run per fault of :data:`~slmpc.realtime.faults.FAULTS`, the first fault-free;
    the worst joint excursion is measured from that one."""
    seconds = 3.0 if quick else FAULT_SECONDS
    rows, reference = [], None
    # the fault-free run twice: the second says how far two runs differ with no fault
    for name in ["none", "none", *[f for f in FAULTS if f != "none"]]:
        result = run_hil(ROOT / FAULT_CONFIG, rate=FAULT_RATE, duration=seconds, solver=FAULT_SOLVER, faults=name)
        robot = result.robot
        n = robot["x"].shape[1] // 2
        if reference is None:
            reference = robot
        excursion = max(float(np.abs(np.interp(robot["t"], reference["t"], reference["x"][:, j])
                                     - robot["x"][:, j]).max()) for j in range(n))
        plot_hil(result, RESULTS / f"fault_{name}")
        summary = result.summary()
        summary.pop("machine")
        rows.append({"name": name if len(rows) != 1 else "none (repeat)", "excursion_rad": excursion,
                     "load": load_average(), **summary})
    return rows


def _q(stats: dict | None, key: str) -> list[str]:
    if not stats:
        return ["-"] * 3
    return [f"{stats[key][p]:.2f}" for p in ("p50", "p99", "p99.9")]


def deadline_table(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        d = r["deadlines"]
        out.append([r["name"], str(d["slots"]), f"{d['late']} ({d['late_descheduled']})", str(d["skipped"]),
                    f"{100 * d['missed_fraction']:.3f}",
                    *_q(d, "compute_ms"), *_q(d, "latency_ms"), f"{r['outcome']['final_error_rad']:.2g}",
                    f"{r['steal_s']:.2f}", f"{r['load_before'][0]:.1f}/{r['load_after'][0]:.1f}"])
    return out


def fault_table(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        o, d = r["outcome"], r["deadlines"]
        rejected = ", ".join(f"{k} {v}" for k, v in sorted(o["rejected"].items())) or "-"
        out.append([r["name"], str(d["missed"]) if d else "killed", str(o["watchdog_trips"]),
                    str(o["watchdog_releases"]), f"{o['worst_hold_delay_ms']:.0f}",
                    "yes" if o["hold_within_timeout"] else "NO", str(o["bad_applied"]), str(o["lost"]), rejected,
                    f"{r['excursion_rad']:.4f}", "hold" if o["held_at_end"] else "running"])
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few seconds per run")
    parser.add_argument("--output", type=Path, default=RESULTS / "hil.json")
    parser.add_argument("--skip-deadlines", action="store_true", help="only the fault runs")
    args = parser.parse_args(argv)
    out = console()
    deadlines = [] if args.skip_deadlines else measure_deadlines(args.quick)
    faults = measure_faults(args.quick)
    if deadlines:
        print_table(out, "HIL deadlines (ms; late (of which descheduled by the OS); steal = CPU seconds the "
                         "hypervisor took during the run; load = 1-min load average before/after)",
                    ["run", "slots", "late", "skipped", "missed %", "compute p50", "p99", "p99.9",
                     "meas->cmd p50", "p99", "p99.9", "final error rad", "steal s", "load"], deadline_table(deadlines))
    print_table(out, f"HIL faults (two-link CT-QP {FAULT_RATE:g} Hz, watchdog 50 ms)",
                ["fault", "missed", "holds", "releases", "worst hold delay ms", "hold in time", "bad applied",
                 "lost", "rejected", "excursion rad", "at end"], fault_table(faults))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(to_jsonable({"machine": machine_info(commit=True), "quick": args.quick,
                                                   "deadlines": deadlines, "faults": faults}), indent=1))
    out.print(f"results written to {args.output}")


if __name__ == "__main__":
    main()
