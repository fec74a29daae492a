"""Hardware in the loop: the fixed-rate loop against a MuJoCo "robot" process over UDP on loopback.

:func:`run_hil` starts the robot process (:func:`~slmpc.realtime.robot.serve`), builds
the controller of a config, warms it up, and runs :func:`~slmpc.realtime.loop.run_loop`
against a :class:`~slmpc.realtime.udp.UdpRobot`; with ``kill_at`` in the fault plan
the loop runs in a process of its own, which is killed. Both processes stop by
themselves; only ``127.0.0.1`` is used.

Timing, on one CLOCK_MONOTONIC: the robot ticks at ``epoch + k period`` (send the state
sampled at the tick, take the commands that arrived, step the plant one period); the
loop's slots are ``PHASE`` of a period later, so a cycle reads the state of the same
tick; the command must be ready ``deadline`` (default ``DEADLINE``) of a period after
the slot, so that it reaches the robot before its next tick (``PHASE + DEADLINE < 1``),
else the controller's fallback goes out; an anytime controller's whole step gets
``budget`` (default ``BUDGET``) of a period (``MPC(..., time_budget=...)``). The robot
applies a command at its next tick: measurement to applied is one period.
"""

from __future__ import annotations

import gc
import json
import math
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import config as configs
from ..errors import ParameterError, SolverError, unknown_option
from ..plants.base import mujoco_module
from ..reporting import machine_info, pyplot, save_figure, to_jsonable
from .clock import MonotonicClock
from .faults import FAULTS, FaultPlan, StallingController, garbage_packet
from .interface import ControllerAdapter
from .loop import LoopResult, run_loop
from .os_settings import realtime_settings
from .robot import GRACE, serve
from .udp import LOOPBACK, UdpRobot

#: fractions of the period: the loop's slot after the robot's tick, the command's
#: deadline after the slot, an anytime controller's step budget
PHASE, DEADLINE, BUDGET = 0.1, 0.85, 0.4
#: seconds without a valid command before the robot holds (default)
TIMEOUT = 0.05
#: the SCHED_FIFO priority tried by default (low: above time-sharing, below the kernel's threads)
FIFO_PRIORITY = 10
#: controller steps run before the loop (first-call costs: caches, compilation)
WARMUP = 20

__all__ = ["BUDGET", "DEADLINE", "PHASE", "TIMEOUT", "HilResult", "load_spec", "plot_hil", "run_hil"]


def load_spec(config, solver: str | None = None):
    """The :class:`~slmpc.config.RunSpec` of ``config``, with ``[controller] solver`` replaced by ``solver``."""
    raw = configs.load_toml(config)
    if solver is not None:
        raw.setdefault("controller", {})["solver"] = solver
    if "reference" in raw:
        raise configs.ConfigError("slmpc hil runs a config's fixed goal; a [reference] to track is for slmpc run "
                                  "(the HIL loop does not carry the reference's time yet)")
    return configs.build(raw)


@dataclass
class HilResult:
    """One HIL run.

    Attributes
    ----------
    config, rate, duration, timeout : as given
    faults : FaultPlan
    loop : LoopResult or None
        ``None`` when the controller process was killed (its records died with it).
    robot : dict
        The robot process's log: ``t``, ``x``, ``u``, ``hold`` per tick, ``latency``
        (command arrival minus the stamp of the state it answered), ``rejected`` by
        reason, ``accepted``, ``lost``, watchdog trips, releases, events and hold
        delays, ``bad_applied``, ``late_ticks``.
    controller : dict
        The loop side's counts: ``sent``, ``garbage_sent``, ``rejected`` states,
        ``notes`` (OS settings), ``killed``.
    goal : (nx,) array
    """

    config: str
    rate: float
    duration: float
    timeout: float
    faults: FaultPlan
    loop: LoopResult | None
    robot: dict
    controller: dict
    goal: np.ndarray
    machine: dict = field(default_factory=dict)

    def outcome(self) -> dict:
        """What the robot did: holds (and whether each began within the timeout plus a
        tick), recovery, bad commands applied, the largest joint speed and how far a held
        arm moved."""
        r = self.robot
        period = r["period"]
        delays = np.array(r["hold_delays"])
        x, hold = r["x"], r["hold"]
        n = x.shape[1] // 2
        moved = 0.0
        if hold.any():
            starts = np.flatnonzero(hold & ~np.r_[False, hold[:-1]])
            for s in starts:
                end = s + np.argmax(~hold[s:]) if (~hold[s:]).any() else hold.size
                moved = max(moved, float(np.abs(x[s:end, :n] - x[s, :n]).max()))
        events = r["watchdog_events"]
        return {
            "watchdog_trips": r["watchdog_trips"], "watchdog_releases": r["watchdog_releases"],
            "hold_within_timeout": bool(np.all(delays <= self.timeout + 1.5 * period)),
            "worst_hold_delay_ms": 1e3 * float(delays.max()) if delays.size else 0.0,
            "held_at_end": bool(hold[-1]) if hold.size else False,
            "recovered": bool(events) and events[-1][1] == "release",
            "bad_applied": r["bad_applied"],
            "rejected": r["rejected"], "lost": r["lost"],
            "hold_excursion_rad": moved,
            "max_joint_speed": float(np.abs(x[:, n:2 * n]).max()) if x.size else 0.0,
            "final_error_rad": float(np.abs(x[-1, :n] - self.goal[:n]).max()) if x.size else float("nan"),
        }

    def summary(self) -> dict:
        """A JSON-ready summary: settings, deadline statistics, robot outcome, machine."""
        lat = self.robot["latency"]
        robot_latency = {k: 1e3 * float(v) for k, v in zip(("p50", "p99", "p99.9"),
                                                            np.percentile(lat, [50, 99, 99.9]))} if lat.size else {}
        return to_jsonable({
            "config": self.config, "rate": self.rate, "duration": self.duration, "timeout": self.timeout,
            "faults": self.faults.as_dict(), "deadlines": self.loop.stats if self.loop is not None else None,
            "command_arrival_latency_ms": robot_latency, "robot_late_ticks": self.robot["late_ticks"],
            "robot_ticks": self.robot["ticks"], "outcome": self.outcome(),
            "controller": {k: v for k, v in self.controller.items()}, "machine": self.machine,
        })

    def save(self, out) -> list[Path]:
        """Write ``records.npz`` (per-cycle and per-tick records), ``summary.json`` and the plots."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {f"robot_{k}": np.asarray(self.robot[k]) for k in ("t", "x", "u", "hold", "latency")}
        if self.loop is not None:
            arrays.update({f"cycle_{k}": v for k, v in self.loop.log.arrays().items()})
        np.savez(out / "records.npz", **arrays)
        (out / "summary.json").write_text(json.dumps(self.summary(), indent=2))
        return [out / "records.npz", out / "summary.json", *plot_hil(self, out)]


class _ControllerSide:
    """The loop's process: the controller built and warmed up, then run against the robot."""

    def __init__(self, config: str, solver, rate: float, plan: FaultPlan, deadline: float, budget: float,
                 spin: float = 0.0):
        self.spec = load_spec(config, solver)
        self.rate, self.plan = rate, plan
        self.clock = MonotonicClock(spin)
        controller = self.spec.controller
        period = 1.0 / rate
        for _ in range(WARMUP):
            controller.step(self.spec.x0, self.spec.goal)
        if hasattr(controller, "reset"):
            controller.reset()
        anytime = getattr(getattr(getattr(controller, "solver", None), "capabilities", None), "anytime", False)
        if plan.stall_at >= 0:
            controller = StallingController(controller, math.inf, plan.stall_for, self.clock)
        self.stalling = controller if plan.stall_at >= 0 else None
        self.adapter = ControllerAdapter(controller, self.spec.goal, deadline=deadline,
                                         time_budget=budget * period if anytime else None, clock=self.clock)

    def run(self, port: int, epoch: float, duration: float, status=None, cpu=None, fifo=None) -> tuple:
        spec, plan = self.spec, self.plan
        rng = np.random.default_rng(plan.seed)
        model = spec.model
        counter = iter(range(10**9))

        def garbage(previous):
            if rng.random() >= plan.garbage:
                return None
            return garbage_packet(next(counter), previous, model.nu, model.u_max, rng)[1]
        robot = UdpRobot((LOOPBACK, port), model.nx, model.nu, clock=self.clock,
                         garbage=garbage if plan.garbage > 0 else None)
        period = 1.0 / self.rate
        try:
            gc.collect()  # before the first slot is chosen: run_loop's own collection is then short
            robot.open(timeout=5.0)
            now = self.clock.now()
            start = epoch + (math.floor((now - epoch) / period) + 2) * period + PHASE * period
            end = epoch + duration
            cycles = max(1, math.floor((end - start) / period))
            if self.stalling is not None:
                self.stalling.at = epoch + plan.stall_at
            every = max(1, round(self.rate / 5))

            def on_cycle(log):
                if status is not None and log.n % every == 0:
                    status(_status_line(log, period, start, duration - (start - epoch)))
            with realtime_settings(cpu=cpu, fifo_priority=fifo, lock_memory=fifo is not None) as notes:
                loop = run_loop(self.adapter, robot, self.rate, cycles=cycles, clock=self.clock, start=start,
                                on_cycle=on_cycle)
            loop.notes = notes
        finally:
            robot.close()
        counts = {"sent": robot.sent, "garbage_sent": robot.garbage_sent, "rejected": dict(robot.decoder.rejected),
                  "notes": loop.notes, "killed": False, "time_budget": getattr(self.adapter.controller,
                                                                               "time_budget", None)}
        return loop, counts


def _status_line(log, period: float, start: float, duration: float) -> str:
    n = log.n
    t = log.scheduled[n - 1] - start + period
    late, skipped = int(log.late[:n].sum()), int(log.skipped[:n].sum())
    latency = 1e3 * float(np.median(log.latency[max(0, n - 200):]))
    compute = 1e3 * float(np.max(log.compute[max(0, n - 200): n]))
    return (f"{t:6.1f}/{duration:.0f} s  rate {n / t:6.1f} Hz  late {late}  skipped {skipped}  "
            f"latency p50 {latency:5.2f} ms  compute max {compute:5.2f} ms")


def _controller_process(args: dict, conn) -> None:
    side = _ControllerSide(**args)
    conn.send(("ready",))
    if not conn.poll(60.0):
        return
    _, port, epoch, duration = conn.recv()
    loop, counts = side.run(port, epoch, duration)
    conn.send(("done", loop.stats, counts))


def _receive(conn, process, what: str, wait: float):
    """The next message of ``process``; a process that died or stays silent for
    ``wait`` s raises :class:`~slmpc.errors.SolverError`."""
    deadline = time.monotonic() + wait
    while not conn.poll(0.1):
        if not process.is_alive():
            raise SolverError(f"the {what} process ended (exit code {process.exitcode}) before it answered")
        if time.monotonic() > deadline:
            raise SolverError(f"the {what} process sent nothing within {wait:.0f} s")
    return conn.recv()


def run_hil(config, rate: float = 100.0, duration: float = 10.0, solver: str | None = None, faults=None,
            timeout: float = TIMEOUT, deadline: float = DEADLINE, budget: float = BUDGET, status=None,
            cpu: int | None = None, robot_cpu: int | None = None, fifo: int | None = FIFO_PRIORITY,
            spin: float = 0.0) -> HilResult:
    """Run the config's controller against its MuJoCo plant in a robot process, over UDP.

    About 90 lines, half of them this docstring: the set-up of the two processes, the
    loop and the teardown read best in the order they happen.

    Parameters
    ----------
    config : path
        A TOML run config (:mod:`slmpc.config`); its plant becomes a MuJoCo plant.
    rate : float
        Loop and robot rate [Hz].
    duration : float
        Seconds.
    solver : str, optional
        Replace the config's ``[controller] solver`` (e.g. ``"qp"``).
    faults : FaultPlan, str or None
        A plan, or the name of one of :data:`~slmpc.realtime.faults.FAULTS`.
    timeout : float
        The robot's watchdog timeout [s].
    deadline, budget : float
        Fractions of the period (module docstring).
    status : callable, optional
        ``status(line)`` about five times a second (a live status line).
    cpu, robot_cpu : int, optional
        Pin the loop, the robot process to a core (default: not pinned).
    fifo : int, optional
        Run the loop ``SCHED_FIFO`` at priority ``fifo`` and the robot one below (it
        stands in for other hardware and must not take the loop's CPU), their memory
        locked (best effort: the notes say what the OS allowed; ``None``: not tried).
    spin : float
        Seconds before each wake-up that the loop busy-waits instead of sleeping
        (:class:`~slmpc.realtime.clock.MonotonicClock`; 0: it sleeps to the deadline).
        It trims the scheduler's wake-up latency at the price of that much CPU a cycle:
        two-link CT-QP at 500 Hz on a loaded 2-core Intel VM missed 0.07-0.17 % of its
        slots with 0.3 ms against 0.20-0.43 % without; on a quiet AMD EPYC VM none either
        way (``benchmarks/bench_hil.py``).

    Returns
    -------
    HilResult
    """
    if isinstance(faults, str):
        if faults not in FAULTS:
            raise unknown_option("fault", faults, FAULTS)
        faults = FAULTS[faults]
    plan = faults if faults is not None else FaultPlan()
    if rate <= 0 or duration <= 0:
        raise ParameterError(f"rate and duration must be > 0, got {rate} and {duration}")
    if not (0.0 <= spin < 1.0 / rate):
        raise ParameterError(f"spin must be >= 0 and shorter than the period ({1.0 / rate:g} s), got {spin!r}")
    if 0 <= plan.kill_at and plan.kill_at >= duration:
        raise ParameterError(f"kill_at = {plan.kill_at} s is past the end of the run ({duration} s)")
    config = str(config)
    mujoco_module("slmpc hil (the robot process's plant)")
    spec = load_spec(config, solver)  # a bad config fails here, not in a child process
    # the robot stands in for other hardware: it must not take the loop's CPU, so it runs
    # one priority below the loop
    robot_fifo = None if fifo is None else max(1, fifo - 1)
    ctx = multiprocessing.get_context("spawn")
    robot_conn, robot_end = ctx.Pipe()
    robot = ctx.Process(target=serve, args=({"config": config, "solver": solver}, rate, duration, timeout,
                                            plan.as_dict(), robot_end, robot_fifo, robot_cpu), daemon=True)
    robot.start()
    child = None
    try:
        side = None
        if plan.kill_at >= 0:
            ctrl_conn, ctrl_end = ctx.Pipe()
            child = ctx.Process(target=_controller_process, args=(dict(config=config, solver=solver, rate=rate,
                                                                       plan=plan, deadline=deadline,
                                                                       budget=budget, spin=spin), ctrl_end),
                                daemon=True)
            child.start()
        else:
            side = _ControllerSide(config, solver, rate, plan, deadline, budget, spin)
        _, port = _receive(robot_conn, robot, "robot", 120.0)
        if child is not None:
            _receive(ctrl_conn, child, "controller", 120.0)
        epoch = time.monotonic() + 0.3
        robot_conn.send(("start", epoch))
        if child is not None:
            ctrl_conn.send(("start", port, epoch, duration))
            time.sleep(max(0.0, epoch + plan.kill_at - time.monotonic()))
            child.kill()
            child.join(5.0)
            loop, counts = None, {"killed": True, "killed_at": plan.kill_at, "notes": []}
            time.sleep(max(0.0, epoch + duration - time.monotonic()))
        else:
            loop, counts = side.run(port, epoch, duration, status=status, cpu=cpu, fifo=fifo)
        robot_conn.send(("stop",))
        _, log = _receive(robot_conn, robot, "robot", 10.0 + GRACE)
    finally:
        for proc in (robot, child):
            if proc is not None:
                proc.join(5.0)
                if proc.is_alive():
                    proc.kill()
                    proc.join(2.0)
    return HilResult(config, float(rate), float(duration), float(timeout), plan, loop, log, counts,
                     np.asarray(spec.goal), machine_info())


def plot_hil(result: HilResult, out) -> list[Path]:
    """``deadlines.png`` (compute time and latency per cycle against the period, their
    distributions) and ``joints.png`` (the robot's joints, holds shaded)."""
    plt = pyplot()
    out = Path(out)
    paths = []
    if result.loop is not None:
        log, period = result.loop.log, result.loop.period
        t = log.scheduled[: log.n] - log.scheduled[0]
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.6))
        a.plot(t, 1e3 * log.compute[: log.n], ".", ms=2, label="compute")
        a.plot(t, 1e3 * log.latency, ".", ms=2, label="measurement to command")
        late = log.late[: log.n]
        a.plot(t[late], 1e3 * log.latency[late], "rx", label=f"late ({late.sum()})")
        a.axhline(1e3 * period, color="k", lw=0.8, ls="--", label="period")
        a.set(xlabel="t [s]", ylabel="ms", title=f"{result.rate:g} Hz")
        a.legend(fontsize=7)
        for values, name in ((log.compute[: log.n], "compute"), (log.latency, "latency")):
            b.hist(1e3 * values, bins=80, histtype="step", label=name, log=True)
        b.axvline(1e3 * period, color="k", lw=0.8, ls="--")
        b.set(xlabel="ms", ylabel="cycles", title="distribution")
        b.legend(fontsize=7)
        paths.append(save_figure(fig, out / "deadlines.png"))
    r = result.robot
    n = r["x"].shape[1] // 2
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.plot(r["t"], r["x"][:, :n], lw=1)
    if r["hold"].any():
        ax.fill_between(r["t"], 0, 1, where=r["hold"], transform=ax.get_xaxis_transform(), color="r", alpha=0.15,
                        label="watchdog hold")
        ax.legend(fontsize=7)
    ax.set(xlabel="t [s]", ylabel="q [rad]", title="robot joints")
    paths.append(save_figure(fig, out / "joints.png"))
    return paths


def deadline_rows(summary: dict) -> list[list[str]]:
    """Table rows of a run's summary: the p50/p99/p99.9/max of compute time, measurement
    to command latency, wake-up jitter (loop) and command arrival to the robot's tick."""
    rows = []
    deadlines = summary.get("deadlines") or {}
    for key, name in (("compute_ms", "compute"), ("compute_cpu_ms", "compute, CPU time"),
                      ("latency_ms", "measurement -> command"),
                      ("wake_jitter_ms", "wake-up jitter")):
        if key in deadlines:
            q = deadlines[key]
            rows.append([name, *(f"{q[p]:.3f}" for p in ("p50", "p99", "p99.9", "max"))])
    arrival = summary.get("command_arrival_latency_ms") or {}
    if arrival:
        rows.append(["measurement -> applied (robot tick)", *(f"{arrival[p]:.3f}" for p in ("p50", "p99", "p99.9")),
                     "-"])
    return rows


def hil_command(config, rate: float = 100.0, duration: float = 10.0, solver: str | None = None, fault: str = "none",
                timeout: float = TIMEOUT, out=Path("slmpc-hil"), live: bool = True, console=None,
                as_json: bool = False, spin: float = 0.0) -> int:
    """``slmpc hil``: run, show a live status line, write the records and plots, print the statistics
    (``as_json``: one line of strict JSON, the summary, and no status line).

    Returns
    -------
    int
        0: the run ended with the robot safe (no bad command applied, every hold within
        the timeout); 1: it did not.
    """
    import sys

    from ..reporting import console as new_console
    from ..reporting import print_table

    console = console if console is not None else new_console()
    shown = [False]

    def status(line: str) -> None:
        if live and not as_json:
            sys.stderr.write("\r" + line)
            sys.stderr.flush()
            shown[0] = True

    result = run_hil(config, rate=rate, duration=duration, solver=solver, faults=fault, timeout=timeout, status=status,
                     spin=spin)
    if shown[0]:
        sys.stderr.write("\n")
    paths = result.save(out)
    summary = result.summary()
    d, outcome = summary["deadlines"], summary["outcome"]
    safe = outcome["bad_applied"] == 0 and outcome["hold_within_timeout"]
    if as_json:
        summary["paths"] = [str(p) for p in paths]
        sys.stdout.write(json.dumps(to_jsonable(summary, nonfinite="null")) + "\n")
        return 0 if safe else 1
    print_table(console, f"hil {Path(config).name} at {rate:g} Hz, {duration:g} s, fault {fault!r} [ms]",
                ["", "p50", "p99", "p99.9", "max"], deadline_rows(summary))
    if d is not None:
        console.print(f"slots {d['slots']}, late {d['late']}, skipped {d['skipped']} "
                      f"({100 * d['missed_fraction']:.3f} % missed), fallbacks {d['fallbacks']}, rate held "
                      f"{d['rate_held']:.2f} Hz", highlight=False)
    else:
        console.print("controller process killed: its records died with it; the robot's are kept", highlight=False)
    console.print(f"robot: watchdog trips {outcome['watchdog_trips']}, releases {outcome['watchdog_releases']}, "
                  f"rejected {outcome['rejected'] or 0}, lost {outcome['lost']}, bad commands applied "
                  f"{outcome['bad_applied']}, final error {outcome['final_error_rad']:.3g} rad", highlight=False)
    for note in [*summary["controller"].get("notes", []), *(f"robot {n}" for n in result.robot.get("notes", []))]:
        console.print(f"note: {note}", highlight=False)
    console.print(f"records, statistics and plots written to {Path(out)}/: " + ", ".join(p.name for p in paths),
                  highlight=False)
    return 0 if safe else 1
