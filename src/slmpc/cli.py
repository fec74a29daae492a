"""The ``slmpc`` command line (Typer + Rich): a thin layer over the library.

Exit status, the same for every command (:data:`EXIT_CODES`):

- 0: done (``slmpc run``: the goal was reached);
- 1: it ran but did not get there: ``slmpc run`` missed the goal, stopped at its
  time limit or the run failed; a command was interrupted (Ctrl-C or SIGTERM;
  ``slmpc tune`` resumes when run again, what finished is kept), or a ``slmpc tune``
  worker process crashed;
- 2: bad input: a bad config, argument or option, a missing file, a size that cannot
  fit in memory (:mod:`slmpc.limits`), or a missing optional dependency (the message
  says what to install);
- 3: an internal error (a bug): one line names the exception and where it was raised,
  and the file holding the traceback (``slmpc --debug ...`` prints it instead).

Typer and Rich live here only: the library's long runs show progress through
:class:`slmpc.reporting.Progress`, and its results are plain data that this module
turns into tables (:func:`slmpc.reporting.print_table`, complete also when the output
is a file or a pipe) or, with ``--json``, one JSON object on stdout.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import tempfile
import traceback
import warnings
from pathlib import Path

import click
import typer
from rich.console import Console

from .errors import SizeLimitError, SlmpcError
from .reporting import print_table, to_jsonable

#: exit status of a run that did not reach its goal, of bad input, of an internal error
EXIT_MISSED, EXIT_BAD_INPUT, EXIT_INTERNAL = 1, 2, 3
EXIT_CODES = {0: "done (slmpc run: the goal was reached)",
              EXIT_MISSED: "ran but did not get there: goal missed, time limit, run failed, interrupted, "
                           "a worker crashed",
              EXIT_BAD_INPUT: "bad input: config, argument, option, file, a size that cannot fit, a missing extra",
              EXIT_INTERNAL: "internal error (a bug): one line names it and the traceback's file (--debug prints it)"}
#: set by ``slmpc --debug`` (or SLMPC_DEBUG=1): print tracebacks of internal errors
DEBUG_ENV = "SLMPC_DEBUG"

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Model predictive control of robots by successive linearization.",
                  epilog="Exit status (every command): " + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items())
                         + ".")
console = Console()
err_console = Console(stderr=True, soft_wrap=True)
_state = {"debug": False}


@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", help="print the traceback of an internal error "
                                                                "(exit status 3) instead of saving it to a file")):
    """Model predictive control of robots by successive linearization."""
    _state["debug"] = debug or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def _fail(message: str, code: int = EXIT_BAD_INPUT):
    """Print ``error: message`` to stderr and exit with ``code``."""
    from rich.markup import escape

    err_console.print(f"[bold red]error:[/] {escape(message)}", highlight=False)
    raise typer.Exit(code)


def _note(message: str) -> None:
    """One ``note:`` line on stderr."""
    from rich.markup import escape

    err_console.print(f"[yellow]note:[/] {escape(message)}", highlight=False)


def _internal_error(exc: BaseException):
    """Exit 3 with one line naming ``exc`` and where it was raised; the traceback goes to
    a file (printed with ``--debug``)."""
    text = "".join(traceback.format_exception(exc))
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name}" if frames else ""
    line = f"internal error: {type(exc).__name__}: {exc}{where}"
    if _state["debug"]:
        sys.stderr.write(text)
        _fail(line, EXIT_INTERNAL)
    fd, path = tempfile.mkstemp(prefix="slmpc-traceback-", suffix=".txt")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    _fail(f"{line}; traceback in {path} (slmpc --debug ... prints it)", EXIT_INTERNAL)


def _command(*args, **kwargs):
    """``app.command`` with the exit codes of the module docstring: a typed slmpc error
    is bad input (2), running out of memory too (a size the checks did not foresee),
    Ctrl-C or SIGTERM an interruption (1), any other exception an internal error (3).
    Warnings of the library (a capped ``--workers``) are one ``note:`` line each."""
    def decorate(fn):
        @functools.wraps(fn)
        def guarded(*a, **kw):
            from .limits import WorkerCapWarning, sigterm_as_interrupt

            with warnings.catch_warnings(), sigterm_as_interrupt():
                warnings.simplefilter("always", WorkerCapWarning)
                shown = warnings.showwarning

                def show(message, category, *rest):
                    if issubclass(category, WorkerCapWarning):
                        return _note(str(message))
                    return shown(message, category, *rest)

                warnings.showwarning = show
                try:
                    return fn(*a, **kw)
                except (typer.Exit, typer.Abort, click.exceptions.Exit, click.ClickException, click.exceptions.Abort):
                    raise
                except SlmpcError as exc:
                    _fail(str(exc))
                except MemoryError as exc:
                    _fail(f"out of memory ({exc or 'MemoryError'}): the config's sizes are too large for this "
                          f"machine; lower them or set SLMPC_MEMORY_LIMIT lower to have them refused up front")
                except KeyboardInterrupt:
                    _fail("interrupted", EXIT_MISSED)
                except Exception as exc:  # noqa: BLE001 - the point: one line and exit 3 for any bug
                    _internal_error(exc)
        return app.command(*args, **kwargs)(guarded)
    return decorate


def _fmt(value) -> str:
    """A table cell: yes/no, ``never`` for an infinite time, four digits."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isinf(value):
            return "never"
        return f"{value:.4g}"
    return str(value)


def print_rows(rows: list[dict], title: str, columns: dict | None = None) -> None:
    """Print a list of dicts as a table (``columns`` maps key -> header), complete also
    when the output is redirected (:func:`slmpc.reporting.print_table`)."""
    if not rows:
        return
    columns = columns or {k: k for k in rows[0]}
    print_table(console, title, list(columns.values()), [[_fmt(row[k]) for k in columns] for row in rows])


@app.command()
def safety(quick: bool = typer.Option(False, "--quick", help="fewer gain settings, 2-joint soft arm (under 3 minutes)"),
           out: Path = typer.Option(Path("slmpc-safety"), "--out", help="folder for the table, plots and JSON"),
           progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars")):
    """Unplanned collisions in MuJoCo (chapter 1, sections 3.2-3.4): contact force of PD, PD + MPC, soft arm."""
    from .analysis.safety import print_safety
    from .analysis.safety import safety as run_safety
    from .reporting import Progress

    try:
        with Progress(progress, console=console) as bar:
            rows, paths = run_safety(out, quick=quick, progress=bar)
    except SlmpcError as exc:
        _fail(str(exc))
    print_safety(rows, console=console)
    console.print(f"table, plots and JSON written to [bold]{out}/[/]: " + ", ".join(Path(p).name for p in paths))


@app.command()
def hil(config: Path = typer.Argument(..., help="TOML run configuration (its plant runs in MuJoCo)"),
        rate: float = typer.Option(100.0, "--rate", help="loop and robot rate [Hz]"),
        duration: float = typer.Option(10.0, "--duration", help="seconds"),
        solver: str | None = typer.Option(None, "--solver", help="replace the config's solver (e.g. qp)"),
        fault: str = typer.Option("none", "--fault", help="none, loss_random, loss_burst, latency, stall, kill, "
                                                          "garbage"),
        out: Path = typer.Option(Path("slmpc-hil"), "--out", help="folder for records, statistics and plots"),
        spin: float = typer.Option(0.0, "--spin", help="seconds before each wake-up to busy-wait instead of "
                                                       "sleeping (e.g. 3e-4 at 500 Hz; default 0)"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON summary object (no status line)")):
    """Hardware in the loop: the controller at a fixed rate against a MuJoCo robot process over UDP on loopback.

    Exit status 0 the robot stayed safe (no bad command applied, holds within the watchdog timeout), 1 not, 2 bad input.
    """
    from .realtime.hil import hil_command

    try:
        code = hil_command(config, rate=rate, duration=duration, solver=solver, fault=fault, out=out, console=console,
                           as_json=as_json, spin=spin)
    except (SlmpcError, TimeoutError) as exc:
        _fail(str(exc))
    raise typer.Exit(code)


def _print_json(value) -> None:
    """One line of strict JSON on stdout (non-finite numbers as ``null``)."""
    sys.stdout.write(json.dumps(to_jsonable(value, nonfinite="null"), default=str) + "\n")


@_command()
def demo(out: Path = typer.Option(Path("slmpc-demo"), "--out", help="folder for plots and the summary"),
         duration: float = typer.Option(4.0, help="simulated seconds"),
         quick: bool = typer.Option(False, "--quick", help="smaller GA (for smoke tests)"),
         as_json: bool = typer.Option(False, "--json", help="print the table as one JSON object")):
    """Two-link arm: low-gain PD + Coupled-Torque GA MPC (section 3.4) vs the low gains alone and a high-gain PD."""
    from .demo import run_demo

    if not duration > 0 or not math.isfinite(duration):
        _fail(f"--duration must be a finite number > 0, got {duration}")
    if not as_json:
        console.print("[bold]slmpc demo[/]: two-link arm from q = (-1.2, 0.5) to (0.3, 0.8) rad")
    rows, paths = run_demo(out, duration=duration, quick=quick, progress=not as_json)
    if as_json:
        _print_json({"rows": rows, "paths": [str(p) for p in paths]})
        return
    print_rows(rows, "Two-link reach, 4 s" if duration == 4.0 else f"Two-link reach, {duration:g} s", {
        "controller": "controller", "final_position_error": "error [rad]",
        "overshoot_percent": "overshoot %", "settling_time": "settle [s]", "cost": "cost",
        "peak_torque": "peak tau [Nm]", "step_ms_median": "step [ms]"})
    console.print(f"plots and summary written to [bold]{out}/[/]: " + ", ".join(p.name for p in paths))


@_command()
def run(config: Path = typer.Argument(..., help="TOML run configuration"),
        out: Path | None = typer.Option(None, "--out", help="write trajectory, plots and summary here"),
        as_json: bool = typer.Option(False, "--json", help="print one JSON summary object"),
        animate: bool = typer.Option(False, "--animate", help="also write an animation (needs --out)"),
        progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar"),
        time_limit: float | None = typer.Option(None, "--time-limit", help="wall-clock seconds; the run ends "
                                                                           "there with its steps so far (default "
                                                                           "\\[task] time_limit, else none)")):
    """One closed-loop run from a TOML config.

    Exit status 0 goal reached, 1 missed (or stopped at the time limit), 2 bad input, 3 internal error.
    """
    from . import config as cfg
    from .simulation import simulate

    if animate and out is None:  # say so before the run, not after it
        _fail("--animate needs --out DIR to write the animation into")
    if time_limit is not None and not (time_limit > 0 and math.isfinite(time_limit)):
        _fail(f"--time-limit must be a finite number of seconds > 0, got {time_limit}")
    spec = cfg.load(config)
    plant = spec.make_plant()
    try:
        result = simulate(plant, spec.controller, spec.x0, spec.goal, spec.duration, substeps=spec.substeps,
                          progress=progress and not as_json, sensor=spec.sensor,
                          time_limit=time_limit if time_limit is not None else spec.time_limit,
                          tracking_after=spec.tracking_after)
    except SizeLimitError as exc:  # duration / dt
        _fail(f"[task] {exc}")
    except SlmpcError as exc:
        _fail(f"run failed: {exc}", code=EXIT_MISSED)
    summary = result.summary(spec.tolerance)
    summary["config"] = str(config)
    summary["controller"] = type(spec.controller).__name__
    if out is not None:
        from .plotting import plot_runs

        out.mkdir(parents=True, exist_ok=True)
        import numpy as np

        np.savez(out / "trajectory.npz", t=result.t, x=result.x, u=result.u, solve_time=result.solve_time,
                 linearize_time=result.linearize_time, x_goal=result.x_goal,
                 **({"x_ref": result.x_ref} if result.x_ref is not None else {}))
        plot_runs({config.stem: result}, out)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        if animate:
            try:
                from .plotting.animation import animate as make_animation
            except ImportError:
                _fail("--animate is not available in this installation")
            try:
                make_animation(result, spec.plant_model, out / "animation.gif")
            except SlmpcError as exc:  # e.g. MuJoCo missing for a URDF arm
                _fail(f"--animate: {exc}")
    if as_json:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        print_rows([{k: v for k, v in summary.items() if not isinstance(v, dict)}], f"run {config.name}")
        st = summary["solve_time_ms"]
        console.print(f"solve time per step: median {st['median']:.3g} ms, p99 {st['p99']:.3g} ms, "
                      f"max {st['max']:.3g} ms")
        if "tracking" in summary:
            tr = summary["tracking"]
            console.print(f"tracking error from t = {tr['after']:g} s: RMS {tr['rms']:.3g} rad, "
                          f"max {tr['max']:.3g} rad")
    if "message" in result.info:
        err_console.print(f"[yellow]{result.info['message']}[/]", highlight=False)
    raise typer.Exit(0 if summary["success"] else EXIT_MISSED)


@_command("soft-compare")
def soft_compare(out: Path = typer.Option(Path("slmpc-soft-compare"), "--out", help="folder for plots and JSON"),
                 quick: bool = typer.Option(False, "--quick", help="shorter runs, smaller GA"),
                 plant: str = typer.Option("model", help="'model' (slmpc's RK4 plant) or 'mujoco'"),
                 joints: int = typer.Option(4, help="joints of the King-Louie-like arm"),
                 seed: int = typer.Option(0, help="GA seed"),
                 as_json: bool = typer.Option(False, "--json", help="print the table as one JSON object")):
    """King-Louie-like soft arm: PD on pressures (fast, low gains) vs FS / CT / Taylor MPC (section 2.2, 3.2)."""
    from .analysis.soft_compare import print_soft_compare
    from .analysis.soft_compare import soft_compare as run_compare

    if plant not in ("model", "mujoco"):
        _fail(f"--plant must be 'model' or 'mujoco', got {plant!r}")
    rows, paths = run_compare(out, quick=quick, plant=plant, joints=joints, seed=seed)
    if as_json:
        _print_json({"rows": rows, "paths": [str(p) for p in paths]})
        return
    print_soft_compare(rows, console=console)
    console.print(f"plots and table written to [bold]{out}/[/]: " + ", ".join(Path(p).name for p in paths))


@_command()
def bench(quick: bool = typer.Option(False, "--quick", help="smoke run: fewer steps and sizes (under 3 minutes)"),
          out: Path | None = typer.Option(None, "--out", help="results folder (default benchmarks/results or "
                                                              "slmpc-bench)"),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
          as_json: bool = typer.Option(False, "--json", help="tables to stderr; print the summary as one JSON "
                                                             "object on stdout")):
    """The speed benchmark suite (chapter 5): per-step times, GA scaling and GFLOP/s, QP, CasADi peer."""
    import contextlib

    from .bench.suite import run_bench

    if not as_json:
        run_bench(quick=quick, out=out, progress=progress, console=console)
        return
    with contextlib.redirect_stdout(sys.stderr):  # the sections' own tables, too
        summary = run_bench(quick=quick, out=out, progress=progress, console=err_console)
    _print_json(summary)


@_command()
def reproduce(out: Path = typer.Option(Path("slmpc-reproduction"), "--out", help="folder for the report"),
              quick: bool = typer.Option(False, "--quick", help="small sweeps (a few minutes)"),
              progress: bool = typer.Option(True, "--progress/--no-progress", help="show progress bars"),
              as_json: bool = typer.Option(False, "--json", help="print the report's paths as one JSON object")):
    """Reproduce the thesis's claims (Theorem 4.1, 5.1-5.3, Figure 6.1, Corollary 6.9, Terry et al.) as one report."""
    from .analysis.reproduce import reproduce as run_reproduce

    report = Path(run_reproduce(out, quick=quick, progress=progress and not as_json))
    if as_json:
        _print_json({"report": report, "html": report.with_suffix(".html"), "results": report.parent / "results.json"})
        return
    console.print(f"report written to [bold]{report}[/] (and {Path(report).with_suffix('.html').name})")


# -- tuning and sweeps --------------------------------------------------------------------
# Rich reads "[tune]" in a help text as markup and drops it; a backslash before "[" keeps it.

@_command()
def tune(config: Path = typer.Argument(..., help="TOML run config with a \\[tune] table"),
         trials: int = typer.Option(20, "--trials", help="size the study should reach (trial 0, the hand-set "
                                                         "config, included); re-running resumes"),
         storage: str | None = typer.Option(None, "--storage", help="database URL (postgresql://..., sqlite:///...) "
                                                                    "or journal-file path; default a journal file "
                                                                    "beside the config"),
         study: str | None = typer.Option(None, "--study", help="study name (default \\[tune] study or the file stem)"),
         workers: int = typer.Option(1, "--workers", help="local worker processes on the same storage"),
         out: Path | None = typer.Option(None, "--out", help="folder for best.toml, plots and trials.csv"),
         as_json: bool = typer.Option(False, "--json", help="print one JSON summary object"),
         progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar")):
    """Tune Q, R, gains, horizon, GA sizes... over the config's \\[tune] space with Optuna.

    --workers is capped at the trials and at twice the usable CPUs (a note says so); workers stop with
    this process, and Ctrl-C or SIGTERM keeps the finished trials.
    Exit status 0 done, 1 interrupted (run it again to resume) or a worker crashed, 2 bad input, 3 internal error.
    """
    from .tuning import tune as run_tune

    result = run_tune(config, trials, storage=storage, study=study, workers=workers, out=out,
                      progress=progress and not as_json)
    if as_json:
        _print_json(result.summary())
    else:
        _tune_table(result)
        if result.best_trial is not None:
            console.print(f"best configuration (trial {result.best_trial}) written to "
                          f"[bold]{result.paths['best_toml']}[/]; plots and trials.csv beside it")
        if result.interrupted:
            console.print("[yellow]interrupted[/]: run the same command again to resume the study")
        for line in result.worker_errors:
            err_console.print(f"[red]{line}[/]")
    raise typer.Exit(EXIT_MISSED if result.interrupted or result.worker_errors else 0)


@_command()
def sweep(config: Path = typer.Argument(..., help="TOML run config (optionally with a \\[sweep] table)"),
          grid: list[str] | None = typer.Option(None, "--grid", help="NAME=V1,V2,... or NAME=\\[...] (repeatable; "
                                                                     "';' separates factors), e.g. m=-20,0,20"),
          monte_carlo: int | None = typer.Option(None, "--monte-carlo", help="N random points (\\[sweep.monte_carlo] "
                                                                            "ranges)"),
          scheduler: str | None = typer.Option(None, "--scheduler", help="address of a running Dask scheduler "
                                                                         "(default: a LocalCluster)"),
          workers: int = typer.Option(2, "--workers", help="LocalCluster worker processes (0: no Dask)"),
          seed: int = typer.Option(0, "--seed", help="seed of the Monte Carlo draws"),
          out: Path | None = typer.Option(None, "--out", help="folder for points.parquet and plots"),
          as_json: bool = typer.Option(False, "--json", help="print the success table as JSON"),
          progress: bool = typer.Option(True, "--progress/--no-progress", help="show a progress bar")):
    """Robustness of one controller under plant mismatch, disturbances and start states, on Dask.

    --workers is capped at the points and at twice the usable CPUs (a note says so); Ctrl-C or SIGTERM
    stops the workers and keeps the finished points.
    Exit status 0 done (failing points are results, not errors), 1 interrupted, 2 bad input, 3 internal error.
    """
    from .tuning import sweep as run_sweep

    result = run_sweep(config, grid=grid or None, monte_carlo=monte_carlo, scheduler=scheduler, workers=workers,
                       out=out, seed=seed, progress=progress and not as_json)
    if as_json:
        _print_json({"points": result.n_points, "planned": result.planned, "interrupted": result.interrupted,
                     "success_rate": result.success_rate, "counts": result.counts(),
                     "table": result.summary_rows(), "paths": {k: str(v) for k, v in result.paths.items()}})
    else:
        _sweep_table(result)
        console.print(f"points and plots written to [bold]{result.paths['table'].parent}/[/]")
        if result.interrupted:
            console.print(f"[yellow]interrupted[/]: {result.n_points} of {result.planned} points finished")
    raise typer.Exit(EXIT_MISSED if result.interrupted else 0)


def _tune_table(result) -> None:
    """Print the top trials of a :class:`~slmpc.tuning.TuneResult`, hand-set trial marked."""
    title = f"study {result.study_name}: top trials of {result.n_trials}"
    if result.baseline_value is not None and result.improvement is not None:
        title += f" (hand-set trial {result.baseline_trial}: {result.baseline_value:.4g}, " \
                 f"best improves by {100 * result.improvement:.1f} %)"
    rows = []
    for row in result.top[:10]:
        value = row["value"]
        text = " / ".join(f"{v:.4g}" for v in value) if isinstance(value, (list, tuple)) else f"{value:.4g}"
        rows.append([row["rank"], str(row["trial"]) + (" (hand-set)" if row["baseline"] else ""), text,
                     row["successes"], row["failures"], row["params"]])
    print_table(console, title, ["rank", "trial", "cost score" if not result.multi_objective else
                                 "cost score / step ms", "scenarios ok", "failures", "parameters"], rows,
                left=(0, 1, 3, 4, 5))


def _sweep_table(result) -> None:
    """Print the success table of a :class:`~slmpc.tuning.SweepResult`."""
    def num(v: float) -> str:
        return "-" if not math.isfinite(v) else f"{v:.4g}"

    rows = [[r["factor"], r["value"], r["points"], r["success"], f"{100 * r['rate']:.0f} %", num(r["median_cost"]),
             num(r["worst_cost"]), r["failures"]] for r in result.summary_rows()]
    print_table(console, result.title, ["factor", "value", "points", "success", "rate", "median cost",
                                        "worst finished cost", "failures"], rows, left=(0, 1, 7))


def main() -> None:
    """Entry point of the ``slmpc`` script.

    BLAS is limited to one thread: slmpc's matrices are small (blocks of a few states),
    where a threaded BLAS only adds synchronization, and on a loaded machine much more.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        app()


if __name__ == "__main__":
    main()
