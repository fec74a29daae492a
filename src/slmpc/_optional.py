"""Optional dependencies: the packages of slmpc's extras.

``robots`` (Pinocchio, MuJoCo, example-robot-data), ``bench`` (CasADi) and ``tune``
(Optuna, Dask's ``distributed``). ``import slmpc`` never needs them; the modules that do
import them through :func:`require`, which names the missing package and the extra that
installs it. NumPy, SciPy, Numba and OSQP are ordinary dependencies and are imported
directly.
"""

from __future__ import annotations

import importlib
import os
import sys

from .errors import MissingDependencyError

__all__ = ["MissingDependencyError", "prefer_headless_gl", "require"]

#: import name -> (PyPI name, slmpc extra)
_PACKAGES = {
    "pinocchio": ("pin", "robots"),
    "mujoco": ("mujoco", "robots"),
    "example_robot_data": ("example-robot-data", "robots"),
    "casadi": ("casadi", "bench"),
    "daqp": ("daqp", "qp"),
    "piqp": ("piqp", "qp"),
    "proxsuite": ("proxsuite", "qp"),
    "optuna": ("optuna", "tune"),
    "distributed": ("distributed", "tune"),
}


def require(module: str, feature: str):
    """Import ``module`` or raise :class:`MissingDependencyError` naming what to install.

    Parameters
    ----------
    module : str
        Import name (``"pinocchio"``, ``"mujoco"``).
    feature : str
        What needs it, for the message (``"from_urdf"``).
    """
    if module == "mujoco":
        prefer_headless_gl()
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        dist, extra = _PACKAGES.get(module, (module, None))
        hint = f"pip install 'slmpc[{extra}]' (or pip install {dist})" if extra else f"pip install {dist}"
        raise MissingDependencyError(f"{feature} needs the {dist!r} package, which is not installed ({exc}); "
                                     f"{hint}") from None


def prefer_headless_gl() -> None:
    """Pick a headless OpenGL backend for MuJoCo's renderer before MuJoCo is imported.

    MuJoCo reads ``MUJOCO_GL`` once, at import. Without a display its default (GLFW)
    cannot open a context, so on Linux without ``DISPLAY`` default to EGL (an explicit
    ``MUJOCO_GL`` always wins).
    """
    if "mujoco" in sys.modules or "MUJOCO_GL" in os.environ:
        return
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"
