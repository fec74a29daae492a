"""The low-gain inner joint PD loop of section 3.4.

Wrapping a torque-driven arm gives a model whose input is the joint command
``u = q_cmd``:

    tau = K_p (q_cmd - q) - K_d q' + g_hat(q).

With the arm's factorization ``f = A0 x + B0 tau + c0`` and ``K = [K_p, K_d]`` this is

    A = A0 - B0 K = [[0, I], [-D^-1 K_p, -D^-1 (C + F_v + K_d)]],
    B = B0 K_p    = [[0], [D^-1 K_p]],
    c = c0 + B0 g_hat = [0; D^-1 (g_hat - g)],

the corrected A(x), B(x) of chapter 4 (docs/thesis-errata.md, E5: the printed
``u = x_command + D^-1 g`` folds the affine term into ``u``; here it is kept as ``c``,
zero when the gravity model is exact).
"""

from __future__ import annotations

import numpy as np

from .._validate import bounds_pair, checked_keywords, per_joint
from ..errors import ArgumentTypeError
from .base import Model
from .rigid import _CHAIN_KERNEL_TYPES, RigidArm


class InnerPD(Model):
    """A rigid arm under a joint PD whose setpoint ``q_cmd`` is the input.

    Parameters
    ----------
    arm : RigidArm
        The torque-driven arm.
    kp, kd : float or (n,) array
        PD gains per joint [N m/rad], [N m s/rad]; ``kp > 0``, ``kd >= 0``.
    gravity_compensation : bool or RigidArm
        ``True`` (default) uses the arm's own ``g(q)`` as ``g_hat``; ``False`` none; a
        second arm uses that arm's gravity (a gravity-model mismatch).
    q_min, q_max : float or (n,) array, optional
        Bounds on the command [rad], the MPC's input bounds. Default: the arm's joint
        limits where it has finite ones (URDF arms), ``-pi, pi`` elsewhere.

    Notes
    -----
    Torques are clipped to the arm's torque limits when those are finite; the
    factorized form ignores the clipping (it is exact while unsaturated).
    """

    vectorized = True
    inner_loop = "joint_pd"

    @checked_keywords
    def __init__(self, arm: RigidArm, kp, kd, gravity_compensation=True, q_min=None, q_max=None):
        if not isinstance(arm, RigidArm):
            raise ArgumentTypeError(f"arm must be a RigidArm (a torque-driven rigid model), got {type(arm).__name__}")
        self.arm = arm
        self.n = arm.n
        self.nx = arm.nx
        self.nu = arm.n
        self.kp = per_joint(kp, "kp", arm.n, positive=True)
        self.kd = per_joint(kd, "kd", arm.n, nonnegative=True)
        # K = [K_p, K_d] is constant: made once, not in every step's factorization (the
        # gains are read-only so that it cannot go stale)
        self._gain = np.hstack([np.diag(self.kp), np.diag(self.kd)])
        for arr in (self.kp, self.kd, self._gain):
            arr.flags.writeable = False
        if isinstance(gravity_compensation, RigidArm):
            if gravity_compensation.n != arm.n:
                raise ArgumentTypeError(
                    f"gravity_compensation arm has {gravity_compensation.n} joints, expected {arm.n}"
                )
            self._g_hat = gravity_compensation.gravity
            self._g_hat_arm = gravity_compensation
        elif isinstance(gravity_compensation, bool):
            self._g_hat = arm.gravity if gravity_compensation else (lambda q: np.zeros_like(np.asarray(q, dtype=float)))
            self._g_hat_arm = arm if gravity_compensation else None
        else:
            raise ArgumentTypeError(
                f"gravity_compensation must be a bool or a RigidArm, got {type(gravity_compensation).__name__}"
            )
        limit_lo = np.asarray(getattr(arm, "q_min", np.full(arm.n, -np.inf)), dtype=float)
        limit_hi = np.asarray(getattr(arm, "q_max", np.full(arm.n, np.inf)), dtype=float)
        if q_min is None:
            q_min = np.where(np.isfinite(limit_lo), limit_lo, -np.pi)
        if q_max is None:
            q_max = np.where(np.isfinite(limit_hi), limit_hi, np.pi)
        self.u_min, self.u_max = bounds_pair(q_min, q_max, arm.n, names=("q_min", "q_max"))
        self.partition = arm.partition
        self.name = f"{arm.name}+inner_pd"
        self._clip = bool(np.any(np.isfinite(arm.u_min)) or np.any(np.isfinite(arm.u_max)))
        # an arm with a compiled factorization under this PD (a planar chain), when
        # g_hat is its own gravity or none: one call per step instead of the composition
        self._compiled = callable(getattr(arm, "pd_factorized", None)) and \
            (self._g_hat_arm is None or self._g_hat_arm is arm)

    # delegate the rigid-body terms, so analyses that need D, C, g work on wrapped arms
    def mass_matrix(self, q):
        return self.arm.mass_matrix(q)

    def coriolis_matrix(self, q, qd):
        return self.arm.coriolis_matrix(q, qd)

    def gravity(self, q):
        return self.arm.gravity(q)

    def energy(self, x):
        return self.arm.energy(x)

    def gravity_model(self, q):
        """``g_hat(q)``, the gravity the PD loop compensates."""
        return self._g_hat(q)

    def torque(self, x, u):
        """The PD torque ``K_p (u - q) - K_d q' + g_hat(q)`` for stacked ``x``, ``u``."""
        x = np.asarray(x, dtype=float)
        q, qd = x[..., : self.n], x[..., self.n :]
        tau = self.kp * (np.asarray(u, dtype=float) - q) - self.kd * qd + self._g_hat(q)
        return np.clip(tau, self.arm.u_min, self.arm.u_max) if self._clip else tau

    def dynamics(self, x, u, tau_ext=None):
        return self.arm.dynamics(x, self.torque(x, u), tau_ext)

    def jacobian(self, x, u, eps: float = 1e-6):
        """``(df/dx, df/du)`` by the chain rule through the PD torque,
        ``tau = K_p (u - q) - K_d q' + g_hat(q)``, on the arm's Jacobian: analytic
        where the arm's is and the torque is inside its bounds, central differences of
        the whole dynamics otherwise (a clipped torque, an arm without derivatives)."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        if type(self.arm).jacobian is Model.jacobian:
            return Model.jacobian(self, x, u, eps)
        n = self.n
        q = x[:n]
        tau = self.kp * (u - q) - self.kd * x[n:] + self._g_hat(q)
        if self._clip and np.any((tau <= self.arm.u_min) | (tau >= self.arm.u_max)):
            return Model.jacobian(self, x, u, eps)
        Jx_arm, Ju_arm = self.arm.jacobian(x, tau)
        dtau_dx = np.hstack([-np.diag(self.kp), -np.diag(self.kd)])
        if self._g_hat_arm is not None:
            dtau_dx[:, :n] += self._g_hat_arm.gravity_jacobian(q)
        return Jx_arm + Ju_arm @ dtau_dx, Ju_arm * self.kp

    def factorized_along(self, X):
        """:meth:`~slmpc.models.base.Model.factorized_along` in one compiled call where
        :meth:`factorized` has its compiled form (a planar chain, finite states)."""
        X = np.asarray(X, dtype=float)
        if not self._compiled or type(self.arm) not in _CHAIN_KERNEL_TYPES or X.ndim != 2 \
                or X.shape[1:] != (2 * self.n,) or not np.isfinite(X).all():
            return super().factorized_along(X)
        from ._chain_kernels import chain_factorized_along

        arm = self.arm
        return chain_factorized_along(arm._M, arm._mu, arm.inertia, arm.friction, arm.g, X, self.kp, self.kd, True,
                                      self._g_hat_arm is not None)

    def taylor_terms_along(self, X, U):
        """:meth:`~slmpc.models.base.Model.taylor_terms_along` in one compiled call on a
        planar chain (the case of :meth:`taylor_terms`'s kernel; its other paths at the
        points the kernel declines)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        n = self.n
        own = self._g_hat_arm is self.arm
        if type(self.arm).jacobian is Model.jacobian or type(self.arm) not in _CHAIN_KERNEL_TYPES \
                or not (own or self._g_hat_arm is None) or X.ndim != 2 or X.shape[1:] != (2 * n,) \
                or U.shape != (len(X), n):
            return super().taylor_terms_along(X, U)
        from ._chain_taylor import chain_taylor_along

        arm = self.arm
        return self._taylor_terms_fill(X, U, chain_taylor_along(arm._M, arm._mu, arm.inertia, arm.friction, arm.g, X,
                                                                U, self.kp, self.kd, own, arm.u_min, arm.u_max))

    def taylor_terms(self, x, u):
        """``(f, df/dx, df/du)`` by the chain rule of :meth:`jacobian` on the arm's
        ``taylor_terms`` at the PD torque (one compiled call for a planar chain);
        :meth:`dynamics` and :meth:`jacobian` where the torque is clipped or the arm
        has no derivatives of its own."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        n = self.n
        if type(self.arm).jacobian is Model.jacobian or x.shape != (2 * n,) or u.shape != (n,):
            return super().taylor_terms(x, u)
        own = self._g_hat_arm is self.arm
        if type(self.arm) in _CHAIN_KERNEL_TYPES and (own or self._g_hat_arm is None):
            from ._chain_taylor import chain_taylor

            arm = self.arm
            f, Jx, Ju, ok = chain_taylor(arm._M, arm._mu, arm.inertia, arm.friction, arm.g,
                                         np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:]), u, self.kp,
                                         self.kd, own, arm.u_min, arm.u_max)
            if ok:  # finite, too (the kernel checks)
                return f, Jx, Ju
        q = x[:n]
        tau = self.kp * (u - q) - self.kd * x[n:] + self._g_hat(q)
        if self._clip and np.any((tau <= self.arm.u_min) | (tau >= self.arm.u_max)):
            return super().taylor_terms(x, u)
        f, Jx_arm, Ju_arm = self.arm.taylor_terms(x, tau)
        Jx = Jx_arm.copy()
        Jx[:, :n] -= Ju_arm * self.kp
        Jx[:, n:] -= Ju_arm * self.kd
        if self._g_hat_arm is not None:
            Jx[:, :n] += Ju_arm @ self._g_hat_arm.gravity_jacobian(q)
        return f, Jx, Ju_arm * self.kp

    def factorized(self, x):
        """``(A (2n, 2n), B (2n, n), c (2n,))`` of the module docstring at ``x (2n,)``:
        the arm's compiled form under the PD where it has one
        (:meth:`PlanarChain.pd_factorized <slmpc.models.rigid.PlanarChain.pd_factorized>`),
        else the composition with the arm's factorization (:meth:`composed_factorization`)."""
        if self._compiled:
            out = self.arm.pd_factorized(x, self.kp, self.kd, self._g_hat_arm is not None)
            if out is not None:
                return out
        return self.composed_factorization(x)

    def composed_factorization(self, x):
        """``A = A0 - B0 K``, ``B = B0 K_p``, ``c = c0 + B0 g_hat`` (shapes as
        :meth:`factorized`) on the arm's ``(A0, B0, c0)`` at ``x (2n,)``: the reference
        of the compiled form, and the form of every other arm."""
        x = np.asarray(x, dtype=float)
        A0, B0, c0 = self.arm.factorized(x)
        A = A0 - B0 @ self._gain  # K = [K_p, K_d]: u enters as K_p u
        B = B0 * self.kp
        c = c0 + B0 @ self._g_hat(x[: self.n])
        return A, B, c

    def equilibrium_input(self, x_goal):
        """The command that holds ``q_goal``: ``q_goal + K_p^-1 (g - g_hat)(q_goal)``."""
        q = np.asarray(x_goal, dtype=float)[: self.n]
        return self.clip_input(q + (self.arm.gravity(q) - self._g_hat(q)) / self.kp)

    def tracking_input(self, x_r, xdot_r):
        """The command whose PD torque is the arm's inverse dynamics along the reference:
        ``q + K_p^-1 (tau_id + K_d q' - g_hat(q))`` (clipped to the bounds)."""
        x_r = np.asarray(x_r, dtype=float)
        q, qd = x_r[: self.n], x_r[self.n :]
        tau = self.arm.mass_matrix(q) @ np.asarray(xdot_r, dtype=float)[self.n :] + self.arm.bias(q, qd)
        return self.clip_input(q + (tau + self.kd * qd - self._g_hat(q)) / self.kp)

    def joint_force_input(self, x) -> np.ndarray:
        """The arm's: a joint torque adds to the torque the PD applies."""
        return self.arm.joint_force_input(x)

    def joint_force_from(self, x, factorization) -> np.ndarray:
        """``B K_p^-1`` (``B = B_0 K_p``): the arm's torque input matrix."""
        return factorization[1] / self.kp

    def joint_force_term(self, x, d, factorization=None) -> np.ndarray:
        """``B (K_p^-1 d)`` given the factorization (no ``F`` made), else the arm's."""
        if factorization is None:
            return self.arm.joint_force_input(x) @ d
        return factorization[1] @ (d / self.kp)

    def input_coordinates(self, x) -> np.ndarray:
        """``K_p^-1 L`` with ``L`` the arm's (the setpoints whose PD torques are the arm's
        coordinates: :meth:`~slmpc.models.base.Model.input_coordinates`)."""
        return self.arm.input_coordinates(x) / self.kp[:, None]

    def joint_force_scale(self) -> np.ndarray:
        """``K_p^-1``: :meth:`joint_force_from` is ``B K_p^-1``."""
        return 1.0 / self.kp

    def equilibrium(self, x_goal, d=None):
        """``(x_goal, q_goal + K_p^-1 (g - g_hat - d)(q_goal))``: the command whose PD
        torque, with ``d``, holds the goal (closed form of :meth:`~slmpc.models.base.Model.equilibrium`)."""
        x_goal = np.asarray(x_goal, dtype=float)
        u = self.equilibrium_input(x_goal) if d is None else self.clip_input(
            self.equilibrium_input(x_goal) - np.asarray(d, dtype=float) / self.kp)
        return x_goal, u

    def equilibrium_sensitivity(self, x_goal):
        """``(equilibrium_input(x_goal), -K_p^-1)``: :meth:`equilibrium` is linear in ``d``."""
        return np.asarray(self.equilibrium_input(x_goal), dtype=float), -np.diag(1.0 / self.kp)

    def rest_input(self, x=None):
        """The current joint angles as the command: the PD then only brakes
        (``tau = -K_d q' + g_hat(q)``) and the arm comes to rest where it is;
        ``None`` without a finite ``x``."""
        if x is None:
            return None
        q = np.asarray(x, dtype=float)[: self.n]
        return q.copy() if np.all(np.isfinite(q)) else None

    def joint_positions(self, q):
        return self.arm.joint_positions(q)
