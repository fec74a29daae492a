"""What every experiment shares: machine facts, figures, progress bars, tables, JSON output.

The analysis report, the benchmarks, tuning, sweeps and long simulations all record
the machine they ran on, draw figures without a display, show progress on long runs,
print tables and write machine-readable results. Each of those needs lives here once.

Rich is imported lazily and only here, by :class:`Progress` and :func:`print_table`:
a Python user who asks a long run for a progress bar (``simulate(..., progress=True)``,
``reproduce(progress=True)``) gets the same bar as the command line, the benchmarks
return rows and print them through :func:`print_table` on the console they are given,
and nothing else below the CLI touches Rich.
"""

from __future__ import annotations

import math
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

#: the packages whose versions a result depends on
CORE_PACKAGES = ("numpy", "scipy", "numba", "osqp")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or ``platform.processor``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_versions(packages=CORE_PACKAGES) -> dict[str, str | None]:
    """``{name: version}`` of the Python, slmpc and each package (``None``: not installed)."""
    from . import __version__

    versions: dict[str, str | None] = {"python": platform.python_version(), "slmpc": __version__}
    for name in packages:
        try:
            versions[name] = __import__(name).__version__
        except ImportError:
            versions[name] = None
    return versions


def git_commit(short: bool = False) -> str | None:
    """The checkout's commit (``git rev-parse``), or ``None`` outside a git checkout."""
    args = ["git", "rev-parse", *(["--short"] if short else []), "HEAD"]
    try:
        out = subprocess.run(args, capture_output=True, text=True, cwd=Path(__file__).resolve().parent, timeout=5,
                             check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):  # no git, or not a checkout
        return None
    return out or None


def numba_threading() -> dict:
    """numba's thread count and threading layer (``{}`` without numba)."""
    try:
        import numba
    except ImportError:
        return {}
    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run yet
        layer = numba.config.THREADING_LAYER
    return {"numba_threads": int(numba.config.NUMBA_NUM_THREADS), "threading_layer": layer}


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info(packages=CORE_PACKAGES, commit: bool = False, numba: bool = False) -> dict:
    """What a measured figure depends on: CPU, cores (all and usable), load, platform,
    BLAS threads, package versions and the wall-clock time of the measurement.

    ``commit=True`` adds the checkout's ``commit``; ``numba=True`` adds
    :func:`numba_threading`'s ``numba_threads`` and ``threading_layer``.
    """
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    info = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "machine": platform.machine(),
        "platform": platform.platform(),
        "load_average": load_average(),
        "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "versions": package_versions(packages),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    if numba:
        info.update(numba_threading())
    if commit:
        info["commit"] = git_commit()
    return info


# ----------------------------------------------------------------------------------------
def pyplot():
    """matplotlib's pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Save ``fig`` to ``path`` (folders made as needed) and close it."""
    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------
def to_jsonable(value, nonfinite: str = "string"):
    """Numbers, arrays, paths and nested containers as plain JSON types.

    Parameters
    ----------
    value
        Anything built of dicts, lists, tuples, NumPy arrays and scalars, paths.
    nonfinite : str
        How ``inf`` and ``nan`` are written: ``"string"`` (``"inf"``, ``"nan"``: the
        value survives a round trip) or ``"null"`` (strict JSON readers).
    """
    if nonfinite not in ("string", "null"):
        raise ValueError(f"nonfinite must be 'string' or 'null', got {nonfinite!r}")
    if isinstance(value, dict):
        return {str(k): to_jsonable(v, nonfinite) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, nonfinite) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), nonfinite)
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        if math.isfinite(v):
            return v
        return str(v) if nonfinite == "string" else None
    if isinstance(value, Path):
        return str(value)
    return value


def write_results(path, result: dict, sections=None) -> Path:
    """Write a benchmark's ``result`` as JSON at ``path``.

    ``sections`` (names of ``result``'s entries): only those were run, so where ``path``
    already holds results they replace theirs there and the others are kept; the file's
    ``section_machines`` maps each replaced section to the machine it ran on
    (``result["machine"]``). Default: ``result`` replaces the file.
    """
    import json

    path = Path(path)
    if sections and path.exists():
        kept = json.loads(path.read_text())
        kept.update({k: result[k] for k in sections})
        kept.setdefault("section_machines", {}).update({k: result["machine"] for k in sections})
        result = kept
    path.write_text(json.dumps(to_jsonable(result), indent=1))
    return path


# ----------------------------------------------------------------------------------------
class Progress:
    """A progress display for long runs: a Rich bar per task, or nothing.

    ::

        with Progress(enabled) as bar:
            with bar.task("simulating", total=n):
                for ...:
                    bar.advance()

    ``enabled=False`` makes every call a no-op, so a run's code is the same with and
    without a bar. ``transient=True`` removes the bars when the run ends.
    """

    def __init__(self, enabled: bool = True, transient: bool = False, console=None):
        self.enabled = bool(enabled)
        self.transient = bool(transient)
        self.console = console
        self._bar = None
        self._task = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as RichProgress

            kwargs = {"transient": self.transient}
            if self.console is not None:
                kwargs["console"] = self.console
            self._bar = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), **kwargs)
            self._bar.start()
        return self

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.stop()
            self._bar = None

    def start(self, description: str, total: int) -> "Progress":
        """Show the bar and begin one task of ``total`` units without a ``with`` block
        (for a loop that can end early); :meth:`close` ends both."""
        self.__enter__()
        self._open = self.task(description, total)
        self._open.__enter__()
        return self

    def close(self) -> None:
        """End the task begun by :meth:`start` and hide the bar."""
        task, self._open = getattr(self, "_open", None), None
        if task is not None:
            task.__exit__(None, None, None)
        self.__exit__(None, None, None)

    def task(self, description: str, total: int):
        """Start a task of ``total`` units (context manager; its ``seconds`` is set on exit)."""
        return _Task(self, description, total)

    def advance(self, units: int = 1) -> None:
        """Count ``units`` more units of the current task done."""
        if self._bar is not None and self._task is not None:
            self._bar.advance(self._task, units)

    def update(self, completed: int | None = None, total: int | None = None, description: str | None = None):
        """Set the current task's completed count, total or description."""
        if self._bar is not None and self._task is not None:
            kwargs = {k: v for k, v in (("completed", completed), ("total", total), ("description", description))
                      if v is not None}
            self._bar.update(self._task, **kwargs)


class _Task:
    def __init__(self, progress: Progress, description: str, total: int):
        self.progress, self.description, self.total = progress, description, max(int(total), 1)
        self.t0 = 0.0
        self.seconds = 0.0

    def __enter__(self):
        self.t0 = time.perf_counter()
        p = self.progress
        if p._bar is not None:
            p._task = p._bar.add_task(self.description, total=self.total)
        return self

    def __exit__(self, *exc):
        p = self.progress
        if p._bar is not None and p._task is not None:
            p._bar.update(p._task, completed=self.total)
            p._task = None
        self.seconds = time.perf_counter() - self.t0


#: a progress display that shows nothing
NO_PROGRESS = Progress(False)


# ----------------------------------------------------------------------------------------
#: width a table may take when the output is a file or a pipe (no terminal to fit)
FILE_WIDTH = 400


def console(width: int | None = None):
    """A Rich console for standalone benchmark scripts (the CLI passes its own)."""
    from rich.console import Console

    return Console() if width is None else Console(width=width)


def print_table(console, title: str, columns, rows, left=(0,)) -> None:
    """Print ``rows`` (lists of cells, formatted as ``str``) as a Rich table on ``console``.

    Cells are never cut: on a terminal a long cell folds onto more lines; when the
    output is a file or a pipe (where Rich would assume 80 columns) the console is
    widened for this table to the table's natural width (at most ``FILE_WIDTH``),
    so ``slmpc bench > log.txt`` keeps every digit.

    Parameters
    ----------
    console : rich.console.Console
    title : str
    columns : sequence of str
        Header of each column.
    rows : iterable of sequences
    left : sequence of int
        Indices of the left-aligned columns (the others are right-aligned).
    """
    from rich.measure import Measurement
    from rich.table import Table

    table = Table(title=title)
    for i, name in enumerate(columns):
        table.add_column(str(name), justify="left" if i in left else "right", overflow="fold")
    for row in rows:
        table.add_row(*(str(c) for c in row))
    if console.is_terminal:
        console.print(table)
        return
    need = Measurement.get(console, console.options.update_width(FILE_WIDTH), table).maximum
    old = console.width
    try:
        console.width = max(old, min(need, FILE_WIDTH))
        console.print(table)
    finally:
        console.width = old
