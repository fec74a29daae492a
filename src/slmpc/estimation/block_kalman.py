"""The Kalman filter of :mod:`.kalman` on Coupled Torque's own blocks: one small filter per joint.

Under Coupled Torque (eq. 4.4) the controller's step model is one block per joint,
the cross-joint coupling frozen into each block's constant. This filter predicts with
that very model: each joint's state and its integrating disturbance, ``[s_j, d_j]``,
follow the block's discrete step (``Ad_j``, ``Bd_j``, ``cd_j``: what the MPC
transcribed at the estimate one step ago) and ``Gamma_j``, the block's response to its
own joint force; each joint measures its own angle. So an estimate costs a few
``(J, m, m)`` products and no model evaluation or matrix exponential of the whole arm:
it is linear in the number of joints, like the controller, and the joints' filters are
independent. A step is one compiled call (``_kalman_kernels.block_kalman_step``; the
NumPy form, ``jit=False``, is its test oracle); where a joint's force enters as its
input does (rigid arms, the inner PD), ``Gamma_j`` is the controller's own ``Bd_j``
scaled, with no exponential at all. What the frozen coupling gets wrong within a step is what the disturbance
estimates absorb; at rest both models agree with the arm, so the offset goes to zero as
with the full filter (:class:`~slmpc.estimation.KalmanEstimator`, which remains the
choice for Fixed State and Taylor controllers and for full-state measurements).

It is used through the controller: ``slmpc.MPC(..., linearization="coupled_torque",
estimator=CoupledTorqueKalman(model, dt))`` (or ``estimator="coupled_torque_kalman"``).

Where it holds is where Coupled Torque holds: on weakly coupled arms (the two-link arm
under the inner PD: offset-free to a few 1e-3 rad where the full filter reaches 1e-4).
On a strongly coupled chain (the 7-joint benchmark chain, where frozen Coupled Torque
itself misses the goal) the frozen coupling misleads the joints' filters; a filter whose
estimate stops being finite restarts from the measurement (counted in ``restarts``)
rather than hand on NaN, and the full filter is the one to use there.
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import checked_keywords, positive_float
from ..discretization._expm import expm
from ..errors import ArgumentTypeError, ParameterError
from ..linearization import LINEARIZATIONS
from ..linearization.blocks import partition_blocks
from ..models.base import Model
from .kalman import JUMP_WINDOW, NOISE_FLOOR, Estimate, KalmanEstimator, _measurement


class CoupledTorqueKalman:
    """Per-joint Kalman filters with integrating joint disturbances on the CT blocks.

    Parameters
    ----------
    model : Model
        The controller's model; every joint block must own exactly one joint angle and
        one joint force (rigid arms, the inner PD, soft arms).
    dt : float
    noise, process_noise, disturbance_rate, d_max, jump_threshold
        As :class:`~slmpc.estimation.KalmanEstimator` (angles measured).
    jit : bool
        Run each step as one compiled kernel (``True``, the default:
        ``_kalman_kernels.block_kalman_step``), or in NumPy (``False``: the independent
        second implementation the tests compare it with).
    """

    linearization = "coupled_torque"
    delay = 0
    disturbance = "input"

    @checked_keywords
    def __init__(self, model: Model, dt: float, noise=1e-3, process_noise: float = 1.0,
                 disturbance_rate: float = 1.0, d_max=None, jump_threshold: float | None = 0.999,
                 jit: bool = True):
        if not isinstance(model, Model):
            raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
        if not isinstance(jit, (bool, np.bool_)):
            raise ArgumentTypeError(f"jit must be a bool, got {type(jit).__name__} {jit!r}")
        self.jit = bool(jit)
        # the full filter's checks and defaults (detectability, d_max, noise, covariances)
        full = KalmanEstimator(model, dt, noise=noise, process_noise=process_noise,
                               disturbance_rate=disturbance_rate, d_max=d_max, jump_threshold=jump_threshold)
        self.model, self.dt = model, positive_float(dt, "dt")
        self.index = partition_blocks(model.partition)
        positions = np.asarray(model.position_indices, dtype=int)
        J, ns = self.index.states.shape
        self.position_slot = np.empty(J, dtype=int)
        for j in range(J):
            hits = [k for k, i in enumerate(self.index.states[j]) if i in set(positions.tolist())]
            if len(hits) != 1:
                raise ParameterError(f"joint block {self.index.names[j]!r} owns {len(hits)} joint angles; the "
                                     "Coupled-Torque filter needs exactly one per block")
            self.position_slot[j] = hits[0]
        if positions.size != J:
            raise ParameterError(f"the model has {positions.size} joint angles and {J} joint blocks; the "
                                 "Coupled-Torque filter needs one of each per joint")
        self.full = full
        self.ny = self.nd = J
        self.measured_indices = positions
        self.noise, self.d_max = full.noise, full.d_max
        var = np.maximum(self.noise, NOISE_FLOOR) ** 2
        self._V = var
        w_state = np.diag(full.W)[: model.nx]
        self._W = np.zeros((J, ns + 1, ns + 1))
        states = np.maximum(self.index.states, 0)
        self._W[:, np.arange(ns), np.arange(ns)] = np.where(self.index.states >= 0, w_state[states], 0.0)
        self._W[:, ns, ns] = full.W[-1, -1]
        self._nis_limit = full._nis_limit
        self._x_out = np.zeros(model.nx)
        self.reset()

    def reset(self) -> None:
        self.z: np.ndarray | None = None  # (J, ns + 1): each joint's block state and disturbance
        self.P: np.ndarray | None = None
        self._surprised = np.zeros(self.nd, dtype=int)
        self._window: list[np.ndarray] = []
        # the compiled step's ring of normalized innovations and its [filled, next slot]
        self._ring = np.zeros((JUMP_WINDOW, self.nd))
        self._counters = np.zeros(2, dtype=np.int64)
        self.jumps = 0
        self.restarts = 0

    def _initialize(self, y: np.ndarray) -> None:
        x = np.asarray(self.model.goal_state(y), dtype=float)
        J, ns = self.index.states.shape
        self.z = np.concatenate([self.index.gather_state(x), np.zeros((J, 1))], axis=1)
        self.P = np.zeros((J, ns + 1, ns + 1))
        self.P[:, np.arange(ns), np.arange(ns)] = np.where(self.index.states >= 0, 1.0, 0.0)
        self.P[np.arange(J), self.position_slot, self.position_slot] = self._V
        finite = np.isfinite(self.d_max)
        self.P[:, ns, ns] = np.where(finite, np.where(finite, self.d_max, 1.0) ** 2 / 9.0, 100.0)
        self._P0_dd = self.P[:, ns, ns].copy()
        self._surprised[:] = 0
        self._window.clear()
        self._counters[:] = 0
        self._x_out[:] = self.index.scatter_state(self.z[:, :-1], self.model.nx)

    @property
    def x(self) -> np.ndarray:
        """(nx,) array: the state estimate (a copy)."""
        return self._x_out.copy()

    def _blocks_at(self, x, step_model, u, factorization=None):
        """``(lin, Ad, Bd, cd, holds_d, F)`` at the estimate ``x``: the controller's
        transcription (and its factorization) when it was made there, else made here."""
        model = self.model
        key = x.tobytes()  # equal bytes, equal states (cheaper than comparing the arrays)
        if step_model is not None and step_model[0].tobytes() == key:
            _, lin, Ad, Bd, cd = step_model
            holds_d = True  # the transcription's constant holds F d at the estimate
        else:  # no transcription at this state (a fallback step): linearize here
            lin = LINEARIZATIONS["coupled_torque"](model, x, u, index=self.index)
            from ..discretization import zoh

            Ad, Bd, cd = zoh(lin.A, lin.B, lin.c, self.dt)
            holds_d = False
        if factorization is not None and factorization[0].tobytes() == key:
            F = model.joint_force_from(x, factorization[1])
        else:
            F = model.joint_force_input(x)
        return lin, Ad, Bd, cd, holds_d, F

    def _step_model(self, step_model, u: np.ndarray, factorization=None):
        """``(Ad, Bd, cd, Gamma, holds_d)`` of the blocks at the present estimate."""
        x = self.x
        lin, Ad, Bd, cd, holds_d, F = self._blocks_at(x, step_model, u, factorization)
        J, ns = self.index.states.shape
        Fb = np.where(self.index.states >= 0, F[np.maximum(self.index.states, 0), np.arange(J)[:, None]], 0.0)
        aug = np.zeros((J, ns + 1, ns + 1))
        aug[:, :ns, :ns] = lin.A
        aug[:, :ns, ns] = Fb
        Gamma = expm(aug * self.dt)[:, :ns, ns]
        return Ad, Bd, cd, Gamma, holds_d

    def update(self, y, u_applied, step_model=None, factorization=None) -> Estimate:
        """Predict with the controller's last step model and ``u_applied``, correct with
        the measured angles ``y`` (``(n,)``); see :meth:`~slmpc.estimation.kalman.KalmanEstimator.update`.

        ``step_model``: ``(x, lin, Ad, Bd, cd)``, the controller's last transcription
        (``OCPData.step_model``); ``factorization``: ``(x, (A, B, c))``, the model's
        factorization it was made from (``OCPData.factorization``). Each is used when
        its ``x`` is the estimate this prediction starts from."""
        y = _measurement(y, self.ny)
        if self.z is None:
            self._initialize(y)
        elif u_applied is not None:
            u = np.ascontiguousarray(u_applied, dtype=float)
            if self.jit:
                finite = self._step_compiled(y, u, step_model, factorization)
            else:
                self._predict(u, step_model, factorization)
                self._correct(y)
                finite = np.all(np.isfinite(self.z)) and np.all(np.isfinite(self.P))
                self._x_out[:] = self.index.scatter_state(self.z[:, :-1], self.model.nx)
            if not finite:
                # the frozen coupling can mislead a joint's filter on a strongly coupled
                # arm: start again from the measurement rather than hand on NaN
                self.restarts += 1
                self._initialize(y)
        d = self.z[:, -1].copy()
        return Estimate(self._x_out.copy(), d, np.abs(d) >= self.d_max * (1 - 1e-12))

    def _step_compiled(self, y: np.ndarray, u: np.ndarray, step_model, factorization) -> bool:
        """Predict and correct in one call of the kernel; whether the result is finite."""
        from . import _kalman_kernels as kernels

        lin, Ad, Bd, cd, holds_d, F = self._blocks_at(self._x_out, step_model, u, factorization)
        code = kernels.block_kalman_step(
            Ad, Bd, cd, lin.A, lin.B, np.ascontiguousarray(F, dtype=float), u, self.dt, kernels.PADE13, True, holds_d,
            self.index.states, self.index.inputs, self.z, self.P, self._W, self.position_slot, self._V, y,
            self.d_max, self._P0_dd, self._nis_limit, self._surprised, self._ring, self._counters, self._x_out)
        if code < 0:
            return False
        self.jumps += code
        return True

    def _predict(self, u: np.ndarray, step_model, factorization=None) -> None:
        Ad, Bd, cd, Gamma, holds_d = self._step_model(step_model, u, factorization)
        J, ns = Ad.shape[:2]
        s, d = self.z[:, :-1], self.z[:, -1]
        ub = self.index.gather_input(u)
        # the controller's constant holds F d at the estimate already (the coupled force,
        # all joints'): d enters the mean through it, the covariance through Gamma
        s_next = np.einsum("jab,jb->ja", Ad, s) + np.einsum("jab,jb->ja", Bd, ub) + cd
        if not holds_d:
            s_next = s_next + Gamma * d[:, None]
        Phi = np.zeros((J, ns + 1, ns + 1))
        Phi[:, :ns, :ns] = Ad
        Phi[:, :ns, ns] = Gamma
        Phi[:, ns, ns] = 1.0
        self.z = np.concatenate([s_next, d[:, None]], axis=1)
        self.P = Phi @ self.P @ Phi.transpose(0, 2, 1) + self._W

    def _correct(self, y: np.ndarray) -> None:
        J = self.nd
        m = self.position_slot
        Pm = self.P[np.arange(J), :, m]  # (J, ns + 1): P C'
        S = Pm[np.arange(J), m] + self._V
        nu = y - self.z[np.arange(J), m]
        nis = nu**2 / S
        self._surprised = np.where(nis > self._nis_limit, self._surprised + 1, 0)
        self._window.append(nu / np.sqrt(S))
        if len(self._window) > JUMP_WINDOW:
            del self._window[0]
        biased = np.zeros(J, dtype=bool)
        if len(self._window) == JUMP_WINDOW and math.isfinite(self._nis_limit):
            biased = JUMP_WINDOW * np.mean(self._window, axis=0) ** 2 > self._nis_limit
        jump = (self._surprised >= 2) | biased
        if np.any(jump):  # restart those joints' disturbance estimates (see KalmanEstimator)
            ns = self.P.shape[1] - 1
            self.P[jump, ns, :] = 0.0
            self.P[jump, :, ns] = 0.0
            self.P[jump, ns, ns] = self._P0_dd[jump]
            self.z[jump, ns] = 0.0
            self._surprised[jump] = 0
            self.jumps += int(jump.sum())
            self._window.clear()
            Pm = self.P[np.arange(J), :, m]
            S = Pm[np.arange(J), m] + self._V
        K = Pm / S[:, None]
        self.z = self.z + K * nu[:, None]
        self.P = self.P - K[:, :, None] * Pm[:, None, :]
        self.P = 0.5 * (self.P + self.P.transpose(0, 2, 1))
        self.z[:, -1] = np.clip(self.z[:, -1], -self.d_max, self.d_max)
