"""Joint-space references: a goal that moves with time.

A :class:`Reference` gives the joint positions ``q_r(t)`` (``(n,)``), their velocities
and accelerations, and optionally a feed-forward input ``u_ff(t)``. Given one, the MPC
predicts along it: prediction step ``k`` of the step at time ``t`` aims at
``q_r(t + k dt)`` with velocity ``q_r'(t + k dt)``, and its input is penalised
relative to the input that follows the reference there (:meth:`Model.tracking_input
<slmpc.models.base.Model.tracking_input>`: inverse dynamics for a rigid arm, the
command whose PD torque does it under an inner PD, the holding pressures of a soft
arm; or ``u_ff`` when given). Before its first time and after its last the reference
holds its end positions at rest.

Make one from samples, a function or a file::

    ref = Reference([0, 1, 2], [[0, 0], [0.5, -0.2], [0.5, -0.2]])       # cubic spline
    ref = Reference.sine(center=[0, 0], amplitude=[0.3, 0.2], frequency=0.25)
    ref = Reference.from_function(lambda t: [np.sin(t), 0.0], duration=10)
    ref = Reference.load("trajectory.csv")   # columns t, q0..q(n-1) [, qd0.. , u0..]

and give it to :func:`slmpc.simulate` as the goal, or to :meth:`MPC.step
<slmpc.controllers.mpc.MPC.step>` with the step's time.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._validate import as_array, positive_float
from .errors import ArgumentTypeError, ParameterError, ShapeError, unknown_option

INTERPOLATIONS = ("cubic", "linear")
#: relative step of the central differences of a function reference
_FD_STEP = 1e-4


class Reference:
    """A joint-space trajectory ``q_r(t)``, sampled and interpolated.

    Parameters
    ----------
    times : (T,) array
        Strictly increasing sample times [s], ``T >= 2``.
    positions : (T, n) array
        Joint positions at ``times`` [rad].
    velocities : (T, n) array, optional
        Joint velocities at ``times``; given, the interpolation is cubic Hermite
        (positions and velocities both matched); otherwise they are the derivative of
        the interpolant.
    inputs : (T, nu) array, optional
        Feed-forward inputs at ``times`` (interpolated linearly); default: each
        step's input reference is the model's :meth:`tracking_input
        <slmpc.models.base.Model.tracking_input>`.
    interpolation : str
        ``"cubic"`` (default: a twice-differentiable spline, not-a-knot ends) or
        ``"linear"`` (piecewise linear, velocities piecewise constant, no
        acceleration).

    Raises
    ------
    ShapeError, ParameterError
        Mismatched shapes, non-finite samples, times not increasing.
    """

    def __init__(self, times, positions, velocities=None, inputs=None, interpolation: str = "cubic"):
        t = np.asarray(as_array(times, "times", None), dtype=float).ravel()
        if t.size < 2:
            raise ShapeError(f"times needs at least 2 samples, got {t.size}")
        if np.any(np.diff(t) <= 0):
            raise ParameterError("times must be strictly increasing")
        q = np.atleast_2d(np.asarray(as_array(positions, "positions", None), dtype=float))
        if q.ndim != 2 or q.shape[0] != t.size:
            raise ShapeError(f"positions must be (T, n) with T = {t.size} samples, got shape {q.shape}")
        if not isinstance(interpolation, str) or interpolation not in INTERPOLATIONS:
            raise unknown_option("interpolation", interpolation, INTERPOLATIONS)
        self.times, self.n, self.interpolation = t, q.shape[1], interpolation
        self._q = q
        self._qd = None if velocities is None else self._samples(velocities, "velocities", self.n)
        self._u = None if inputs is None else self._samples(inputs, "inputs", None)
        self._spline = self._fit()

    @classmethod
    def from_function(cls, q, duration: float, velocity=None, inputs=None, rate: float = 1000.0) -> Reference:
        """A reference from a function ``q(t) -> (n,)`` on ``[0, duration]``.

        It is sampled at ``rate`` Hz (default 1 kHz) with its velocities (from
        ``velocity(t)`` when given, else central differences of ``q``), and
        interpolated by cubic Hermite splines between the samples.
        """
        if not callable(q):
            raise ArgumentTypeError(f"q must be a callable t -> (n,) positions, got {type(q).__name__}")
        duration = positive_float(duration, "duration")
        rate = positive_float(rate, "rate")
        t = np.linspace(0.0, duration, max(int(np.ceil(duration * rate)) + 1, 2))
        pos = np.array([np.asarray(q(tk), dtype=float).ravel() for tk in t])
        if velocity is not None:
            vel = np.array([np.asarray(velocity(tk), dtype=float).ravel() for tk in t])
        else:
            h = _FD_STEP * max(1.0, duration)
            vel = np.array([(np.asarray(q(tk + h), dtype=float) - np.asarray(q(tk - h), dtype=float)).ravel()
                            / (2 * h) for tk in t])
        u = None if inputs is None else np.array([np.asarray(inputs(tk), dtype=float).ravel() for tk in t])
        return cls(t, pos, vel, u)

    @classmethod
    def sine(cls, center, amplitude, frequency, phase=0.0, duration: float | None = None,
             rate: float = 200.0) -> Reference:
        """``q_r(t) = center + amplitude sin(2 pi frequency t + phase)`` per joint
        (scalars broadcast), with its exact velocity, on ``[0, duration]`` (default
        ten periods)."""
        c = np.atleast_1d(np.asarray(as_array(center, "center", None), dtype=float))
        a, ph = (_per_joint(value, name, c.shape) for value, name in ((amplitude, "amplitude"), (phase, "phase")))
        f = positive_float(frequency, "frequency")
        duration = 10.0 / f if duration is None else positive_float(duration, "duration")
        t = np.linspace(0.0, duration, max(int(np.ceil(duration * rate)) + 1, 2))
        w = 2 * np.pi * f
        arg = w * t[:, None] + ph
        return cls(t, c + a * np.sin(arg), a * w * np.cos(arg))

    @classmethod
    def load(cls, path, interpolation: str = "cubic", n: int | None = None) -> Reference:
        """A reference from a file.

        ``.npz``: arrays ``t`` (``(T,)``), ``q`` (``(T, n)``), optionally ``qd`` and
        ``u``. ``.csv``: a header row naming the columns ``t``, ``q0 ... q{n-1}``,
        optionally ``qd0 ...`` and ``u0 ...`` (comma-separated, ``#`` comments).
        """
        path = Path(path)
        if not path.is_file():
            raise ParameterError(f"reference file {str(path)!r} does not exist")
        if path.suffix == ".npz":
            with np.load(path) as data:
                missing = {"t", "q"} - set(data.files)
                if missing:
                    raise ParameterError(f"reference file {str(path)!r} lacks the arrays {sorted(missing)} "
                                         f"(has {sorted(data.files)})")
                get = {k: np.array(data[k], dtype=float) for k in data.files}
            return cls(get["t"], get["q"], get.get("qd"), get.get("u"), interpolation)
        if path.suffix != ".csv":
            raise ParameterError(f"reference file {str(path)!r}: expected a .csv or .npz file")
        with path.open() as fh:
            header = next((line for line in fh if line.strip() and not line.startswith("#")), "")
        names = [h.strip() for h in header.split(",")]
        try:
            table = np.loadtxt(path, delimiter=",", comments="#", skiprows=1, ndmin=2)
        except ValueError as exc:
            raise ParameterError(f"reference file {str(path)!r} is not a table of numbers under its header: "
                                 f"{exc}") from None
        if table.shape[1] != len(names) or "t" not in names:
            raise ParameterError(f"reference file {str(path)!r}: the header must name every column, one of them "
                                 f"'t' (got {names} for {table.shape[1]} columns)")

        def columns(prefix):
            cols = sorted((int(h[len(prefix):]), i) for i, h in enumerate(names)
                          if h.startswith(prefix) and h[len(prefix):].isdigit())
            return table[:, [i for _, i in cols]] if cols else None

        q = columns("q")
        if q is None:
            raise ParameterError(f"reference file {str(path)!r} has no position columns q0, q1, ...")
        return cls(table[:, names.index("t")], q, columns("qd"), columns("u"), interpolation)

    # ------------------------------------------------------------------------------------
    @property
    def duration(self) -> float:
        """The last sample time [s]."""
        return float(self.times[-1])

    @property
    def has_inputs(self) -> bool:
        """Whether the reference carries feed-forward inputs."""
        return self._u is not None

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """``(q (T, n), qd (T, n), qdd (T, n), u (T, nu) or None)`` at times ``t`` (``(T,)``):
        the end positions at rest outside ``[times[0], times[-1]]``."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        inside = (t >= self.times[0]) & (t <= self.times[-1])
        tc = np.clip(t, self.times[0], self.times[-1])
        if self.interpolation == "linear" and self._qd is None:
            idx = np.clip(np.searchsorted(self.times, tc, side="right") - 1, 0, self.times.size - 2)
            h = self.times[idx + 1] - self.times[idx]
            slope = (self._q[idx + 1] - self._q[idx]) / h[:, None]
            q = self._q[idx] + slope * (tc - self.times[idx])[:, None]
            qd, qdd = slope, np.zeros_like(q)
        else:
            q, qd, qdd = self._spline(tc), self._spline(tc, 1), self._spline(tc, 2)
        qd = np.where(inside[:, None], qd, 0.0)
        qdd = np.where(inside[:, None], qdd, 0.0)
        u = None
        if self._u is not None:
            u = np.stack([np.interp(tc, self.times, self._u[:, i]) for i in range(self._u.shape[1])], axis=1)
        return q, qd, qdd, u

    def positions(self, t) -> np.ndarray:
        """``(T, n)`` joint positions at times ``t``."""
        return self.sample(t)[0]

    def states(self, model, t) -> tuple[np.ndarray, np.ndarray]:
        """``(x_r (T, nx), xdot_r (T, nx))``: the model's reference state at times ``t``
        (:meth:`Model.goal_state <slmpc.models.base.Model.goal_state>` at ``q_r``, with
        the velocities ``q_r'``) and its rate (``q_r'``, ``q_r''``, zero elsewhere)."""
        self.check_model(model)
        q, qd, qdd, _ = self.sample(t)
        pos, vel = model.position_indices, model.velocity_indices
        x = np.array([model.goal_state(qk) for qk in q])
        xdot = np.zeros_like(x)
        xdot[:, pos] = qd
        if vel.size:
            x[:, vel] = qd
            xdot[:, vel] = qdd
        return x, xdot

    def check_model(self, model) -> None:
        """A :class:`~slmpc.errors.ShapeError` unless ``model`` has this reference's joints."""
        n = model.position_indices.size
        if n != self.n:
            raise ShapeError(f"the reference has {self.n} joint(s) but the model {model.name!r} has {n}")
        if self._u is not None and self._u.shape[1] != model.nu:
            raise ShapeError(f"the reference's inputs have {self._u.shape[1]} columns but the model "
                             f"{model.name!r} has {model.nu} inputs")

    def __repr__(self) -> str:
        return (f"<Reference {self.n} joint(s), {self.times.size} samples over [{self.times[0]:g}, "
                f"{self.times[-1]:g}] s, {self.interpolation}>")

    # ------------------------------------------------------------------------------------
    def _samples(self, value, name: str, width: int | None) -> np.ndarray:
        arr = np.atleast_2d(np.asarray(as_array(value, name, None), dtype=float))
        if arr.shape[0] != self.times.size or (width is not None and arr.shape[1] != width):
            want = f"({self.times.size}, {width if width is not None else 'nu'})"
            raise ShapeError(f"{name} must be {want}, got shape {arr.shape}")
        return arr

    def _fit(self):
        from scipy.interpolate import CubicHermiteSpline, CubicSpline

        if self._qd is not None:
            return CubicHermiteSpline(self.times, self._q, self._qd, axis=0)
        if self.interpolation == "cubic":
            if self.times.size == 2:
                return CubicSpline(self.times, self._q, axis=0, bc_type="clamped")
            return CubicSpline(self.times, self._q, axis=0)
        return None


def _per_joint(value, name: str, shape) -> np.ndarray:
    """``value`` as an array of ``shape`` (a number for every joint), or a ShapeError."""
    arr = np.asarray(as_array(value, name, None), dtype=float)
    try:
        return np.broadcast_to(arr, shape)
    except ValueError:
        raise ShapeError(f"{name} must be a number or one per joint ({shape[0]}), got shape {arr.shape}") from None


def as_reference(value, name: str = "reference") -> Reference:
    """``value`` if it is a :class:`Reference`, else a typed error naming ``name``."""
    if not isinstance(value, Reference):
        raise ArgumentTypeError(f"{name} must be an slmpc.Reference, got {type(value).__name__}")
    return value


__all__ = ["INTERPOLATIONS", "Reference", "as_reference"]
