"""A Kalman filter on the successive linearization, with integrating disturbances.

The model is augmented with one constant generalized force per joint (Pannocchia &
Rawlings 2003; Maeder, Borrelli & Morari 2009, "Linear offset-free model predictive
control"):

    x' = f(x, u) + F(x) d,    d' = 0 (+ a slow random walk),    y = C x + v,

``F(x)`` the model's :meth:`~slmpc.models.base.Model.joint_force_input` (a torque on a
rigid arm's or a soft arm's joints; for the section-3.4 inner PD, the torque the PD
works against). Every step the filter linearizes the augmented model at its estimate
(Fixed State, eq. 4.2: ``A(x) x + B(x) u + c(x)``, exact at the estimate; or the
Taylor Jacobian), discretizes it exactly over ``dt`` (zero-order hold), predicts and
corrects with the measurement: joint positions only (an encoder, the default) or the
full state. A constant disturbance or a constant model error then shows up in ``d``,
and an MPC that predicts with ``d`` and aims at the equilibrium under ``d`` ends
without a steady offset.

Detectability. Offset-free estimation needs the augmented pair to be detectable:
``rank [[I - A, -F], [C, 0]] = nx + nd`` at the operating point (for integrating
disturbances; with ``nd <= ny``). :meth:`KalmanEstimator.check_detectable` tests the
discrete augmented pair by the Hautus (PBH) test on every mode with ``|lambda| >= 1``
and says which mode cannot be seen.

Windup. The estimate of ``d`` is kept inside a box ``|d_j| <= d_max_j``: by default
the largest joint force the inputs can produce or cancel (``|(F^+ B)|`` times the input
range, at the operating point: the inner PD's ``K_p (q_max - q_min)``, a torque arm's
torque range); a force beyond it cannot be cancelled anyway. So while the arm is
blocked by an obstacle the integrating action stops growing at the bound instead of
pushing ever harder.

Cost. Under Fixed State the prediction starts where the controller transcribed its
last step, so the model's factorization there is the controller's (not computed
again). The rest of a step (the exponential of the augmented model, the prediction of
the covariance, the change test, the correction) is one compiled call
(``slmpc.estimation._kalman_kernels``), which takes the exponential by its blocks. On
the 7-joint chain under a Coupled-Torque QP step of 0.30 ms the filter's update takes
0.05 ms inside the control loop, against 0.16 ms for the NumPy step
(``benchmarks/bench_offset_free.py``, section ``overhead``). ``jit=False`` runs the
NumPy step, the independent implementation the compiled one is tested against.
``gain="steady"`` keeps a constant gain (the steady-state Kalman gain at ``x_ref``) and
predicts the mean by one linearly implicit Euler step: no covariance, no exponential.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .._validate import as_array, checked_keywords, positive_float, positive_int
from ..discretization._expm import expm
from ..errors import ArgumentTypeError, DetectabilityError, ParameterError, unknown_option
from ..models.base import Model

MEASURED = ("position", "state")
DISTURBANCES = ("input", "none")
LINEARIZATIONS = ("fixed_state", "taylor")
GAINS = ("kalman", "steady")
#: ``jump_threshold``'s default: the change test under the Kalman gain, none under the steady one
AUTO = "auto"
#: the change test's level under ``jump_threshold="auto"`` and the Kalman gain
DEFAULT_JUMP_THRESHOLD = 0.999
#: innovations whose mean the windowed jump test looks at
JUMP_WINDOW = 5
#: floor of the measurement noise's standard deviation (a noise of 0 would make the
#: innovation covariance singular)
NOISE_FLOOR = 1e-9
#: what the compiled step is given for the model when it only corrects
NO_MODEL = (np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0)), np.zeros(0))


def _measurement(y, ny: int) -> np.ndarray:
    """``y`` checked as :func:`~slmpc._validate.as_array` checks it (``(ny,)``, finite),
    without its general conversion when it is a float array already (each step's case)."""
    # a finite sum means finite entries (NaN and inf propagate); an overflowing sum is checked in full
    if type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (ny,) and math.isfinite(y.sum()):
        return y  # only read
    return as_array(y, "y", (ny,))


@functools.cache
def _kernels():
    """The compiled step (imported on first use: loading it takes a while)."""
    from . import _kalman_kernels

    return _kalman_kernels


@dataclass(slots=True)
class Estimate:
    """The estimator's output for one step.

    Attributes
    ----------
    x : (nx,) array
        The state estimate at the time of the control step.
    d : (nd,) array
        The disturbance estimate (empty without a disturbance model).
    saturated : (nd,) bool array
        Which disturbance estimates sit at their bound ``d_max``.
    """

    x: np.ndarray
    d: np.ndarray
    saturated: np.ndarray


class KalmanEstimator:
    """Estimate the state and joint disturbances from joint positions (or the state).

    Parameters
    ----------
    model : Model
        The controller's model (the same the MPC predicts with).
    dt : float
        Sample time [s] (the MPC's ``dt``).
    measured : str or sequence of int
        ``"position"`` (default: the joint angles, an encoder), ``"state"``, or the
        state indices that are measured.
    disturbance : str
        ``"input"`` (default): one integrating joint force per joint (needs the
        model's ``joint_force_input``); ``"none"``: a plain Kalman filter of ``x``.
    noise : float or (ny,) array
        Standard deviation of the measurement noise [rad, rad/s, ...]; default 1e-3.
    process_noise : float
        Standard deviation of the unmodelled acceleration [rad/s^2 per sqrt(s)]
        (white noise on the rate rows; the position rows get its integral); default 1.
        Other states (bladder pressures) get ``process_noise`` times their scale
        (``p_max`` for pressures).
    disturbance_rate : float
        How fast the disturbance may drift: standard deviation of its random walk
        [force units per sqrt(s)]; default 1. Larger follows changes faster and is
        noisier.
    d_max : float or (nd,) array, optional
        Bound of ``|d|`` (windup, module docstring); default from the input bounds,
        ``inf`` where the inputs are unbounded.
    delay : int
        Measurement delay in steps: a measurement describes the state ``delay``
        steps ago; the filter runs at that time and its estimate is predicted
        forward over the inputs applied since.
    linearization : str
        ``"fixed_state"`` (default) or ``"taylor"``: how the filter linearizes.
    x_ref : (nx,) array, optional
        Where the detectability check is made; default the model's rest state at
        zero angles.
    gain : str
        ``"kalman"`` (default): the Kalman gain of the covariance propagated every step
        (the linearization at each estimate). ``"steady"``: the steady-state Kalman gain
        of the linearization at ``x_ref``, from its discrete algebraic Riccati equation
        (made once), and the mean predicted by one linearly implicit Euler step of the
        linearization at the estimate (``x+ = x + (I - dt A)^-1 dt f``: the model's
        equilibria are its fixed points, so the filter settles where the exact one does
        and MPC stays offset-free; A-stable for a stiff model): no covariance and no
        matrix exponential per step, the cheapest filter. Its gain is the Kalman gain only
        near ``x_ref``; it has no change test, and no large start covariance either, so it
        learns a disturbance at the pace of its steady gain: raise ``disturbance_rate``
        (3 settles the two-link arm's constant torque within a few seconds) for speed.
    jump_threshold : float, None or "auto"
        ``"auto"`` (default): 0.999 under ``gain="kalman"``, none under ``gain="steady"``
        (the test restarts the disturbance's covariance, which a constant gain does not
        carry; a value there is a ``ParameterError``). Change detection: when the
        normalized innovation squared exceeds the ``jump_threshold`` quantile of its
        chi-square distribution on two steps in a row, or the mean of the last five
        innovations does (a slow jump: a released arm starting to move), the disturbance
        has jumped (a contact begins or ends, a payload is picked up): its estimate
        restarts from zero with its initial covariance, so it follows within a few steps
        instead of at the slow random-walk rate, and a force that held an arm against an
        obstacle does not fling it past the goal once the obstacle is gone; ``None``
        turns this off.
    jit : bool
        Run each step as one compiled kernel (``True``, the default:
        ``slmpc.estimation._kalman_kernels``), or in NumPy (``False``: slower, the
        independent second implementation the tests compare it with).

    Notes
    -----
    ``z``, ``P`` and ``gain`` (the estimate, its covariance and the last Kalman gain)
    are the filter's own arrays, overwritten every step; :meth:`update` returns copies.
    """

    @checked_keywords
    def __init__(self, model: Model, dt: float, measured="position", disturbance: str = "input", noise=1e-3,
                 process_noise: float = 1.0, disturbance_rate: float = 1.0, d_max=None, delay: int = 0,
                 linearization: str = "fixed_state", x_ref=None, jump_threshold: float | str | None = AUTO,
                 jit: bool = True, gain: str = "kalman"):
        if not isinstance(model, Model):
            raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
        for label, value, choices in (("disturbance", disturbance, DISTURBANCES),
                                      ("linearization", linearization, LINEARIZATIONS), ("gain", gain, GAINS)):
            if not isinstance(value, str) or value not in choices:
                raise unknown_option(f"estimator {label}", value, choices)
        if not isinstance(jit, (bool, np.bool_)):
            raise ArgumentTypeError(f"jit must be a bool, got {type(jit).__name__} {jit!r}")
        self.jit = bool(jit)
        self.model, self.dt = model, positive_float(dt, "dt")
        self.measured_indices = self._measured(measured)
        self.measured = measured if isinstance(measured, str) else "indices"
        self.disturbance, self.linearization = disturbance, linearization
        self.delay = positive_int(delay, "delay", 0)
        nx = model.nx
        if disturbance == "input" and model.joint_force_input(np.zeros(nx)) is None:
            raise ParameterError(f"disturbance='input' needs joint forces, and model {model.name!r} declares none "
                                 "(joint_force_input); use disturbance='none'")
        self.nd = model.position_indices.size if disturbance == "input" else 0
        self.ny = self.measured_indices.size
        self.noise = self._per_output(noise, "noise")
        self.process_noise = positive_float(process_noise, "process_noise", allow_zero=True)
        self.disturbance_rate = positive_float(disturbance_rate, "disturbance_rate", allow_zero=True)
        x_ref = model.goal_state(np.zeros(model.position_indices.size)) if x_ref is None \
            else as_array(x_ref, "x_ref", (nx,))
        self.d_max = self._bound(d_max, x_ref)
        self.C = np.zeros((self.ny, nx + self.nd))
        self.C[np.arange(self.ny), self.measured_indices] = 1.0
        self.V = np.diag(np.maximum(self.noise, NOISE_FLOOR) ** 2)
        self.steady = gain == "steady"
        if isinstance(jump_threshold, str) and jump_threshold == AUTO:
            jump_threshold = None if self.steady else DEFAULT_JUMP_THRESHOLD
        elif jump_threshold is not None:
            if isinstance(jump_threshold, (str, bool)) or not isinstance(jump_threshold, (int, float, np.floating)) \
                    or not 0.0 < float(jump_threshold) < 1.0:
                raise ParameterError(f"jump_threshold must be a probability in (0, 1), None or 'auto', got "
                                     f"{jump_threshold!r}")
            if self.steady:
                raise ParameterError(f"jump_threshold={jump_threshold!r} needs gain='kalman': the change test "
                                     "restarts the disturbance's covariance, and the steady gain carries none (use "
                                     "jump_threshold=None)")
        from scipy.stats import chi2

        self.jump_threshold = jump_threshold
        self.jump_reset = True
        self._nis_limit = math.inf if jump_threshold is None else float(chi2.ppf(jump_threshold, self.ny))
        self.W = self._process_covariance()
        self.check_detectable(x_ref)
        self._steady = self._steady_gain(x_ref) if self.steady else None
        self._force_scale = self._scale_of_force() if self.steady else None
        self.reset()

    # -- set-up ----------------------------------------------------------------------------
    def _measured(self, measured) -> np.ndarray:
        nx = self.model.nx
        if isinstance(measured, str):
            if measured not in MEASURED:
                raise unknown_option("measured", measured, MEASURED)
            return np.asarray(self.model.position_indices if measured == "position" else np.arange(nx), dtype=int)
        try:
            idx = np.asarray(measured, dtype=int).ravel()
        except (TypeError, ValueError):
            raise ArgumentTypeError(f"measured must be 'position', 'state' or state indices, got {measured!r}") \
                from None
        if idx.size == 0 or np.any(idx < 0) or np.any(idx >= nx) or np.unique(idx).size != idx.size:
            raise ParameterError(f"measured indices must be distinct state indices in [0, {nx}), got {idx.tolist()}")
        return idx

    def _per_output(self, value, name: str) -> np.ndarray:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (self.ny,)).copy() if np.ndim(value) == 0 \
            else as_array(value, name, (self.ny,))
        if np.any(arr < 0) or not np.all(np.isfinite(arr)):
            raise ParameterError(f"{name} must be finite and >= 0, got {value!r}")
        return arr

    def _state_scale(self) -> np.ndarray:
        """A scale per state: 1 for angles and rates, ``p_max`` for pressures."""
        scale = np.ones(self.model.nx)
        p_max = getattr(self.model, "p_max", None)
        n = self.model.position_indices.size
        if p_max is not None and self.model.nx > 2 * n:
            scale[2 * n:] = float(p_max)
        return scale

    def _process_covariance(self) -> np.ndarray:
        nx, nd, dt = self.model.nx, self.nd, self.dt
        n = self.model.position_indices.size
        sigma = self.process_noise * self._state_scale()
        w = np.empty(nx)
        if nx >= 2 * n:
            w[:n] = (sigma[:n] * dt**1.5 / np.sqrt(3.0)) ** 2  # the integral of white acceleration noise
            w[n:] = sigma[n:] ** 2 * dt
        else:
            w[:] = sigma**2 * dt
        W = np.zeros((nx + nd, nx + nd))
        W[np.arange(nx), np.arange(nx)] = np.maximum(w, 1e-18)
        W[nx + np.arange(nd), nx + np.arange(nd)] = max(self.disturbance_rate**2 * dt, 1e-18)
        return W

    def _bound(self, d_max, x_ref) -> np.ndarray:
        if self.nd == 0:
            return np.zeros(0)
        if d_max is not None:
            arr = np.broadcast_to(np.asarray(d_max, dtype=float), (self.nd,)).copy() if np.ndim(d_max) == 0 \
                else as_array(d_max, "d_max", (self.nd,))
            if np.any(~(arr > 0)):
                raise ParameterError(f"d_max must be > 0 (inf allowed), got {d_max!r}")
            return arr
        _, B, _ = self.model.factorized(x_ref)
        F = self.model.joint_force_input(x_ref)
        authority = np.linalg.pinv(F) @ B  # the joint force each input produces
        width = self.model.u_max - self.model.u_min
        with np.errstate(invalid="ignore"):
            reach = np.abs(authority) @ np.where(np.isfinite(width), width, np.inf)
        return np.where(np.isfinite(reach) & (reach > 0), reach, np.inf)

    def _steady_gain(self, x_ref) -> tuple[np.ndarray, np.ndarray]:
        """``(K, P)``: the steady-state Kalman gain and the corrected covariance of the
        linearization at ``x_ref`` (its equilibrium input held), from the filter's discrete
        algebraic Riccati equation ``P- = Phi (P- - P- C'(C P- C' + V)^-1 C P-) Phi' + W``."""
        import scipy.linalg

        Phi, _ = self.discrete_model(x_ref, self.model.equilibrium_input(x_ref))
        try:
            with np.errstate(all="raise"):
                prior = scipy.linalg.solve_discrete_are(Phi.T, self.C.T, self.W, self.V)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as exc:
            raise ParameterError(f"gain='steady': the filter's Riccati equation at x_ref has no stabilizing "
                                 f"solution ({exc}); give process_noise and disturbance_rate > 0, or use "
                                 "gain='kalman'") from None
        S = self.C @ prior @ self.C.T + self.V
        K = np.linalg.solve(S, self.C @ prior).T  # P- C' S^-1 (S and P- symmetric)
        P = prior - K @ S @ K.T
        return np.ascontiguousarray(K), 0.5 * (P + P.T)

    # -- the linearized augmented model ----------------------------------------------------
    def linearized(self, x: np.ndarray, u: np.ndarray, factorization=None):
        """``(A, B, c, F)``: ``x' = A x + B u + c + F d`` near ``x`` (exact at ``x``).

        ``factorization``: the model's ``(A, B, c)`` at ``x`` when the controller has
        it already (Fixed State)."""
        model = self.model
        if self.linearization == "taylor":
            f, A, B = model.taylor_terms(x, u)
            c = f - A @ x - B @ u
            F = model.joint_force_input(x) if self.nd else None
        else:
            if factorization is None:
                factorization = model.factorized(x)
            A, B, c = factorization
            F = model.joint_force_from(x, factorization) if self.nd else None
        return A, B, c, (np.zeros((model.nx, 0)) if F is None else F)

    def discrete_model(self, x: np.ndarray, u: np.ndarray, factorization=None):
        """``(Phi, cst)``: ``z+ = Phi z + cst`` for ``z = [x, d]`` with ``u`` held over ``dt``.

        One exact exponential of ``[[A, F, B u + c], [0, 0, 0]]`` (the input enters
        through the constant: it is known and held), of the whole matrix: the compiled
        step computes it by blocks (``_kalman_kernels.zoh_augmented``).
        ``factorization``: as :meth:`linearized`."""
        A, B, c, F = self.linearized(x, u, factorization)
        nx, nd = self.model.nx, self.nd
        size = nx + nd + 1
        aug = np.zeros((size, size))
        aug[:nx, :nx] = A
        aug[:nx, nx: nx + nd] = F
        aug[:nx, -1] = B @ u + c
        aug *= self.dt
        E = expm(aug)
        nz = nx + nd
        return E[:nz, :nz], E[:nz, -1]

    def check_detectable(self, x_ref, u_ref=None) -> None:
        """Raise :class:`~slmpc.errors.DetectabilityError` unless the augmented model
        is detectable from the measurement at ``x_ref`` (PBH test on every mode of the
        discrete augmented model with ``|lambda| >= 1``)."""
        x_ref = as_array(x_ref, "x_ref", (self.model.nx,))
        if u_ref is None:
            u_ref = self.model.equilibrium_input(x_ref)
        Phi, _ = self.discrete_model(x_ref, np.asarray(u_ref, dtype=float))
        nz = Phi.shape[0]
        if self.nd > self.ny:
            raise DetectabilityError(
                f"disturbance model {self.disturbance!r} has {self.nd} disturbances but only {self.ny} measured "
                f"outputs: offset-free estimation needs nd <= ny; measure more states or model fewer disturbances")
        for lam in np.linalg.eigvals(Phi):
            if abs(lam) < 1.0 - 1e-9:
                continue
            pbh = np.vstack([lam * np.eye(nz) - Phi, self.C])
            if np.linalg.matrix_rank(pbh, tol=1e-8 * max(1.0, np.abs(pbh).max())) < nz:
                raise DetectabilityError(
                    f"the augmented model (disturbance={self.disturbance!r}, measured={self.measured!r}: state "
                    f"indices {self.measured_indices.tolist()}) is not detectable at x_ref: its mode lambda = "
                    f"{complex(lam):.4g} cannot be seen in the measurement; measure more states (measured='state') "
                    "or model fewer disturbances")

    # -- running -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the estimate (the next measurement initializes it)."""
        self.z: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.gain: np.ndarray | None = None
        self._inputs: list[np.ndarray] = []  # the last delay + 1 inputs applied
        self._window = np.zeros((JUMP_WINDOW, self.ny))  # the last innovations, a ring (the windowed test)
        # [innovations in the window, its next slot, consecutive steps whose innovation
        # failed the chi-square test]
        self._counters = np.zeros(3, dtype=np.int64)
        self._state_key = b""  # the bytes of the estimate's state (is a factorization at it?)
        self.jumps = 0

    @property
    def initialized(self) -> bool:
        return self.z is not None

    def _initialize(self, y: np.ndarray) -> None:
        """Start from the first measurement: at rest, the unmeasured states at what holds
        the measured angles (rates zero, holding pressures), no disturbance."""
        model, nx = self.model, self.model.nx
        if self.measured == "state":
            x = y.copy()
        elif self.measured == "position":
            x = np.asarray(model.goal_state(y), dtype=float)
        else:
            x = np.asarray(model.goal_state(np.zeros(model.position_indices.size)), dtype=float)
            x[self.measured_indices] = y
        self.z = np.concatenate([x, np.zeros(self.nd)])
        scale = self._state_scale()
        p0 = np.concatenate([(scale * 1.0) ** 2, np.full(self.nd, 1.0)])
        p0[self.measured_indices] = np.maximum(self.noise, NOISE_FLOOR) ** 2
        if self.nd:
            finite = np.isfinite(self.d_max)
            p0[nx:] = np.where(finite, np.where(finite, self.d_max, 1.0) ** 2 / 9.0, 100.0)
        self.P = np.diag(p0)
        self.gain = np.zeros((nx + self.nd, self.ny))
        self._P0_dd = p0[nx:].copy()
        if self._steady is not None:  # the constant gain and its covariance from the start
            self.gain, self.P = self._steady[0].copy(), self._steady[1].copy()

    def update(self, y, u_applied, factorization=None) -> Estimate:
        """One step: predict over the last ``dt`` with the input applied, correct with ``y``.

        Parameters
        ----------
        y : (ny,) array
            The measurement (of the state ``delay`` steps ago).
        u_applied : (nu,) array or None
            The input applied over the last interval (``None`` at the first call).
        factorization : tuple, optional
            ``(x, (A, B, c))``: the model's factorization at some state, e.g. the one
            the controller transcribed its last step at; used when ``x`` is the state
            this prediction starts from (it saves computing it again).

        Returns
        -------
        Estimate
            At the time of the step (predicted forward over ``delay`` steps).
        """
        if self._force_scale is not None and self.jit and self.delay == 0 and self.z is not None \
                and u_applied is not None and type(y) is np.ndarray and y.dtype == np.float64 and y.shape == (self.ny,):
            return self._update_steady(y, u_applied, factorization)  # y's finiteness: checked there
        y = _measurement(y, self.ny)
        nx = self.model.nx
        if self.z is None:
            self._initialize(y)
        elif u_applied is not None:
            self._inputs.append(np.array(u_applied, dtype=float))
            predict = len(self._inputs) > self.delay
            u = self._inputs[-self.delay - 1] if predict else None
            known = None
            if predict and factorization is not None and self.delay == 0 \
                    and np.asarray(factorization[0]).tobytes() == self._state_key:
                known = factorization[1]  # the controller's, at the estimate
            if self.steady:
                self._step_steady(y, u, known)
            elif self.jit:
                self._step_compiled(y, u, known)
            else:
                if predict:
                    self._predict(u, known)
                self._correct(y)
        if len(self._inputs) > self.delay + 1:
            del self._inputs[: len(self._inputs) - self.delay - 1]
        z = self.z
        self._state_key = z[:nx].tobytes()
        for u in self._inputs[len(self._inputs) - self.delay:] if self.delay else ():
            Phi, cst = self.discrete_model(z[:nx], u)
            z = Phi @ z + cst
        d = z[nx:].copy()
        return Estimate(z[:nx].copy(), d, np.abs(d) >= self.d_max * (1 - 1e-12))

    def _scale_of_force(self) -> np.ndarray | None:
        """The model's :meth:`~slmpc.models.base.Model.joint_force_scale` when it serves
        the steady step (``(nd,)``, finite, ``nd = nu``, under Fixed State), else ``None``."""
        model = self.model
        if self.linearization != "fixed_state" or self.nd == 0 or self.nd != model.nu:
            return None
        scale = model.joint_force_scale()
        if scale is None:
            return None
        scale = np.ascontiguousarray(scale, dtype=float)
        return scale if scale.shape == (self.nd,) and np.all(np.isfinite(scale)) else None

    def _update_steady(self, y: np.ndarray, u_applied, factorization) -> Estimate:
        """:meth:`update` of the compiled steady-state filter without a delay (each step's
        case once started) for a float ``(ny,)`` measurement, on a model that declares
        its force scale: the same step as :meth:`_step_steady`, the force folded into the
        input and the estimate written out by the kernel; no input history is kept (none
        is needed). A measurement that is not finite makes the
        step's result not finite: only then is ``y`` checked, for its typed error."""
        model = self.model
        nx, nu = model.nx, model.nu
        u = u_applied if type(u_applied) is np.ndarray and u_applied.dtype == np.float64 \
            and u_applied.shape == (nu,) else np.array(u_applied, dtype=float)
        known = None
        if factorization is not None and np.asarray(factorization[0]).tobytes() == self._state_key:
            known = factorization[1]  # the controller's, at the estimate
        A, B, c = model.factorized(self.z[:nx]) if known is None else known
        x, d, saturated = np.empty(nx), np.empty(self.nd), np.empty(self.nd, dtype=np.bool_)
        if not _kernels().steady_update(A, B, c, self._force_scale, u, self.dt, self.z, self.gain,
                                        self.measured_indices, y, self.d_max, x, d, saturated):
            _measurement(y, self.ny)  # the typed error naming y, when y is the cause
            raise np.linalg.LinAlgError("the steady-state filter's step is singular or not finite: reset() the "
                                        "estimator")
        self._state_key = x.tobytes()
        return Estimate(x, d, saturated)

    def _step_compiled(self, y: np.ndarray, u: np.ndarray | None, factorization) -> None:
        """Predict (with ``u``, unless ``None``) and correct in one call of the kernel."""
        kernels = _kernels()
        predict = u is not None
        if predict:
            A, B, c, F = map(np.ascontiguousarray, self.linearized(self.z[: self.model.nx], u, factorization))
        else:
            A, B, c, F, u = NO_MODEL
        code = kernels.kalman_step(
            A, B, c, F, u, self.dt, kernels.PADE13, predict, self.z, self.P, self.W, self.measured_indices, self.V,
            y, self.d_max, self._P0_dd, self._nis_limit, self.jump_reset, self._window, self._counters, self.gain)
        if code == kernels.NOT_DEFINITE:
            raise np.linalg.LinAlgError("the Kalman filter's innovation covariance is not positive definite "
                                        "(a non-finite covariance): reset() the estimator")
        self.jumps += code == kernels.JUMPED

    def _step_steady(self, y: np.ndarray, u: np.ndarray | None, factorization) -> None:
        """The steady-state filter's step (``gain="steady"``): compiled, or in NumPy
        with ``jit=False`` (the second implementation the tests compare it with)."""
        nx = self.model.nx
        predict = u is not None
        if predict:
            A, B, c, F = map(np.ascontiguousarray, self.linearized(self.z[:nx], u, factorization))
        else:
            A, B, c, F, u = NO_MODEL
        if self.jit:
            ok = _kernels().steady_step(A, B, c, F, u, self.dt, predict, self.z, self.gain, self.measured_indices, y,
                                        self.d_max)
        else:
            z = self.z.copy()
            if predict:
                f = A @ z[:nx] + B @ u + c + F @ z[nx:]
                try:
                    z[:nx] += np.linalg.solve(np.eye(nx) - self.dt * A, self.dt * f)
                except np.linalg.LinAlgError:
                    z[:] = np.nan
            z += self.gain @ (y - z[self.measured_indices])
            z[nx:] = np.clip(z[nx:], -self.d_max, self.d_max)
            ok = bool(np.all(np.isfinite(z)))
            if ok:
                self.z[:] = z
        if not ok:
            raise np.linalg.LinAlgError("the steady-state filter's step is singular or not finite: reset() the "
                                        "estimator")

    def _predict(self, u: np.ndarray, factorization=None) -> None:
        Phi, cst = self.discrete_model(self.z[: self.model.nx], u, factorization)
        self.z[:] = Phi @ self.z + cst
        self.P[:] = Phi @ self.P @ Phi.T + self.W

    def _correct(self, y: np.ndarray) -> None:
        # C selects measured states: C P C' and P C' are slices of P, no products
        idx, P = self.measured_indices, self.P
        PCt = P[:, idx]
        S = PCt[idx] + self.V
        nu = y - self.z[idx]
        if self.nd and self._nis_limit < math.inf:
            count = self._counters
            count[2] = count[2] + 1 if nu @ np.linalg.solve(S, nu) > self._nis_limit else 0
            # a slow jump (a release: the arm starts moving) shows as a run of innovations of
            # one sign; their mean over a window is tested on the same chi-square level
            self._window[count[1]] = nu
            count[1] = (count[1] + 1) % JUMP_WINDOW
            count[0] = min(count[0] + 1, JUMP_WINDOW)
            biased = False
            if count[0] == JUMP_WINDOW:
                mean = self._window.mean(axis=0)
                biased = JUMP_WINDOW * (mean @ np.linalg.solve(S, mean)) > self._nis_limit
            if count[2] >= 2 or biased:  # twice in a row, or a biased run: a jump, not an outlier
                nx = self.model.nx
                P = P.copy()
                P[nx:, :] = 0.0
                P[:, nx:] = 0.0
                P[nx:, nx:] = np.diag(self._P0_dd)
                if self.jump_reset:
                    self.z[nx:] = 0.0  # what held before the jump says nothing of what holds after it
                PCt = P[:, idx]
                S = PCt[idx] + self.V
                count[:] = 0
                self.jumps += 1
        K = np.linalg.solve(S, PCt.T).T  # P C' S^-1 (S symmetric)
        self.z += K @ nu
        P = P - K @ PCt.T  # (I - K C) P with the optimal gain
        self.P[:] = 0.5 * (P + P.T)
        self.gain[:] = K
        if self.nd:
            nx = self.model.nx
            self.z[nx:] = np.clip(self.z[nx:], -self.d_max, self.d_max)
