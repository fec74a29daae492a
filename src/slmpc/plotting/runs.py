"""Figures comparing closed-loop runs: joint angles, inputs, cost, solve time."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..reporting import pyplot as _pyplot


def plot_runs(runs: dict, out_dir, inputs: dict | None = None, input_label: str = "input") -> list[Path]:
    """Write one PNG per quantity comparing several runs.

    Parameters
    ----------
    runs : dict of name -> SimulationResult
    out_dir : path
        Created if missing.
    inputs : dict of name -> (steps, nu) array, optional
        What to plot as the input of each run (default ``result.u``), e.g. the joint
        torques the inner PD produced.
    input_label : str

    Returns
    -------
    list of Path
        The files written.
    """
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    names = list(runs)
    first = runs[names[0]]
    npos = len(first.positions)

    fig, axes = plt.subplots(npos, 1, figsize=(8, 2.2 * npos + 0.6), sharex=True, squeeze=False)
    for j in range(npos):
        ax = axes[j, 0]
        for name in names:
            r = runs[name]
            ax.plot(r.t, r.x[:, r.positions[j]], label=name)
        if getattr(first, "x_ref", None) is not None:  # tracking: the reference itself
            ax.plot(first.t, first.x_ref[: len(first.t), first.positions[j]], color="k", ls="--", lw=0.8,
                    label="reference" if j == 0 else None)
        else:
            ax.axhline(first.x_goal[first.positions[j]], color="k", ls="--", lw=0.8, label="goal" if j == 0 else None)
        ax.set_ylabel(f"q{j + 1} [rad]")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Joint angles")
    fig.tight_layout()
    paths.append(_save(fig, out / "joint_angles.png", plt))

    fig, axes = plt.subplots(npos, 1, figsize=(8, 2.2 * npos + 0.6), sharex=True, squeeze=False)
    for name in names:
        r = runs[name]
        u = inputs[name] if inputs and name in inputs else r.u
        for j in range(min(u.shape[1], npos)):
            axes[j, 0].step(r.t[:-1], u[:, j], where="post", label=name)
    for j in range(npos):
        axes[j, 0].set_ylabel(f"{input_label} {j + 1}")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(input_label.capitalize())
    fig.tight_layout()
    paths.append(_save(fig, out / "inputs.png", plt))

    fig, ax = plt.subplots(figsize=(8, 3.2))
    for name in names:
        r = runs[name]
        ax.plot(r.t[:-1], np.cumsum(r.stage_cost), label=name)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("accumulated cost")
    ax.set_yscale("symlog")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, out / "cost.png", plt))

    fig, ax = plt.subplots(figsize=(8, 3.2))
    for name in names:
        r = runs[name]
        ax.plot(r.t[:-1], 1e3 * (r.solve_time + r.linearize_time), label=name, lw=0.8)
    ax.axhline(1e3 * first.dt, color="k", ls="--", lw=0.8, label="control period")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("step time [ms]")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, out / "solve_time.png", plt))
    return paths


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
