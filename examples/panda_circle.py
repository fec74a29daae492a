"""Task-space tracking on the Panda: the hand round a circle, in MuJoCo (panda_circle.toml).

Runs the config through the Python API, then measures what the task is about, the hand's
distance from the circle (the joint reference only serves it), and plots the hand's path
against the circle.

    python examples/panda_circle.py examples/panda_circle.toml [--duration S] [--plot circle.png]

Needs the robots extra (``pip install '.[robots]'``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import slmpc
from slmpc import config
from slmpc.kinematics import PLANES, circle_reference, forward


def run(path, duration: float | None = None, plot: str | None = None) -> dict:
    """Track the config's circle; return the run's JSON summary with the hand's errors [m]."""
    spec = config.load(path)
    ref_tab = spec.raw["reference"]
    if duration is not None:
        spec.duration = duration
    model, frame = spec.model, ref_tab["frame"]
    q0 = spec.x0[model.position_indices]
    _, circle = circle_reference(model, frame, q0, ref_tab["radius"], ref_tab["frequency"], ref_tab["duration"],
                                 plane=ref_tab.get("plane", "yz"), rate=20.0)  # only the circle is used here
    result = slmpc.simulate(spec.make_plant(), spec.controller, spec.x0, spec.goal, spec.duration,
                            tracking_after=spec.tracking_after)
    hand = forward(model, result.x[:, model.position_indices], frame)[0]
    error = np.linalg.norm(hand - circle(result.t), axis=1)
    after = result.t >= min(spec.tracking_after, result.t[-1])
    summary = result.summary(spec.tolerance)
    summary["hand_error_m"] = {"rms": float(np.sqrt(np.mean(error[after] ** 2))), "max": float(error[after].max())}
    if plot:
        import matplotlib.pyplot as plt

        a, b = PLANES[ref_tab.get("plane", "yz")]
        t = np.linspace(0, 1 / ref_tab["frequency"], 200)
        fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
        ax[0].plot(*circle(t)[:, [a, b]].T, "k--", label="reference circle")
        ax[0].plot(*hand[:, [a, b]].T, label="hand (MuJoCo)")
        ax[0].set_aspect("equal")
        ax[0].set_xlabel(f"{'xyz'[a]} [m]")
        ax[0].set_ylabel(f"{'xyz'[b]} [m]")
        ax[0].legend()
        ax[1].plot(result.t, 1e3 * error)
        ax[1].axvline(spec.tracking_after, color="grey", lw=0.8)
        ax[1].set_xlabel("t [s]")
        ax[1].set_ylabel("hand distance from the circle [mm]")
        fig.suptitle(f"Panda, {ref_tab['radius'] * 200:g} cm circle at {ref_tab['frequency']:g} Hz: RMS "
                     f"{1e3 * summary['hand_error_m']['rms']:.2f} mm after t = {spec.tracking_after:g} s")
        fig.tight_layout()
        fig.savefig(plot, dpi=120)
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("--duration", type=float, default=None)
    parser.add_argument("--plot", default=None, help="write the path and error plot here")
    args = parser.parse_args(argv)
    summary = run(args.config, args.duration, args.plot)
    print(json.dumps(summary))
    return 0 if summary["success"] else 1


if __name__ == "__main__":
    sys.exit(main())
