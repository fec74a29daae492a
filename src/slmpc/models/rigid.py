"""Rigid ("hard") robot arms, thesis section 2.1 as corrected in docs/thesis-errata.md (E1-E4).

All arms follow the standard manipulator equation

    D(q) q'' + C(q, q') q' + F_v q' + g(q) = tau (+ tau_ext),

with the state ``x = [q, q']`` and input ``u = tau``. The thesis's eq. (2.1) moves
``C q'`` and ``g`` to the right-hand side without flipping their signs (E1); eq. (2.3)
has its block rows swapped (E4). The first-order form used here is the corrected one:

    x' = [[0, I], [0, -D^-1 (C + F_v)]] x + [[0], [D^-1]] tau + [[0], [-D^-1 g]].

Angles are measured from the horizontal, gravity points along -y, and joint ``j > 1``
is measured relative to link ``j - 1`` (as in eq. 2.2; E3).

Every function here accepts stacked arrays ``(..., n)``: a GA population rolls out in
one call.
"""

from __future__ import annotations

import math

from abc import abstractmethod

import numpy as np

from .._validate import bounds_pair, checked_keywords, per_joint, positive_float, positive_int
from ..errors import ParameterError, ShapeError
from ..limits import check_chain
from ._chain_kernels import chain_factorized_pd
from .base import JointBlock, Model


def _rigid_partition(n: int) -> tuple[JointBlock, ...]:
    return tuple(JointBlock(f"joint{j + 1}", (j, n + j), (j,)) for j in range(n))


class RigidArm(Model):
    """Base class of torque-driven rigid arms with ``x = [q, q']``, ``u = tau``.

    Subclasses implement :meth:`mass_matrix`, :meth:`coriolis_matrix`,
    :meth:`gravity` and :meth:`potential_energy`, each on stacked arrays.

    Attributes
    ----------
    n : int
        Number of joints; ``nx = 2 n``, ``nu = n``.
    friction : (n,) array
        Viscous friction coefficients, the diagonal of ``F_v``.
    """

    vectorized = True

    def _init_rigid(self, n: int, friction, tau_max, name: str) -> None:
        self.n = n
        self.nx = 2 * n
        self.nu = n
        self.friction = per_joint(friction, "friction", n, default=0.0, nonnegative=True)
        if tau_max is None:
            self.u_min, self.u_max = bounds_pair(None, None, n)
        else:
            tmax = per_joint(tau_max, "tau_max", n, positive=True)
            self.u_min, self.u_max = -tmax, tmax.copy()
        self.partition = _rigid_partition(n)
        self.name = name

    # -- dynamics ------------------------------------------------------------------------
    @abstractmethod
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``D(q)``: ``(..., n)`` -> ``(..., n, n)``, symmetric positive definite."""

    @abstractmethod
    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``C(q, q')`` of Christoffel symbols, ``(..., n, n)``; ``D' - 2C`` is skew."""

    @abstractmethod
    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalized gravity ``g(q)`` (left-hand side of the manipulator equation)."""

    @abstractmethod
    def gravity_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``dg/dq`` (``(n, n)``): central differences of :meth:`gravity`; arms with a
        closed form override it."""
        q = np.asarray(q, dtype=float)
        h = 1e-6 * np.maximum(1.0, np.abs(q))
        out = np.empty((self.n, self.n))
        for i in range(self.n):
            dq = np.zeros(self.n)
            dq[i] = h[i]
            out[:, i] = (self.gravity(q + dq) - self.gravity(q - dq)) / (2 * h[i])
        return out

    def potential_energy(self, q: np.ndarray) -> np.ndarray:
        """Gravitational potential energy, ``(...,)``."""

    def kinetic_energy(self, x: np.ndarray) -> np.ndarray:
        """``0.5 q'^T D(q) q'`` for stacked states ``(..., 2n)``."""
        q, qd = x[..., : self.n], x[..., self.n :]
        return 0.5 * np.einsum("...i,...ij,...j->...", qd, self.mass_matrix(q), qd)

    def energy(self, x: np.ndarray) -> np.ndarray:
        """Total mechanical energy (kinetic + potential)."""
        return self.kinetic_energy(x) + self.potential_energy(x[..., : self.n])

    def bias(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``C(q, q') q' + F_v q' + g(q)``, everything but ``D q''``."""
        C = self.coriolis_matrix(q, qd)
        return np.einsum("...ij,...j->...i", C, qd) + self.friction * qd + self.gravity(q)

    def acceleration(self, q, qd, tau, tau_ext=None) -> np.ndarray:
        """Forward dynamics ``q'' = D^-1 (tau + tau_ext - C q' - F_v q' - g)``."""
        rhs = tau - self.bias(q, qd)
        if tau_ext is not None:
            rhs = rhs + tau_ext
        return np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0]

    def dynamics(self, x, u, tau_ext=None):
        """``x' = [q', q'']`` for stacked ``x (..., 2n)`` and ``u = tau (..., n)``."""
        x = np.asarray(x, dtype=float)
        q, qd = x[..., : self.n], x[..., self.n :]
        qdd = self.acceleration(q, qd, np.asarray(u, dtype=float), tau_ext)
        return np.concatenate([qd, qdd], axis=-1)

    def factorized(self, x):
        """Corrected eq. (2.3): ``A = [[0, I], [0, -D^-1 (C + F_v)]]``, ``B = [[0], [D^-1]]``,
        ``c = [0; -D^-1 g]`` (the thesis folds ``g`` into ``u``)."""
        n = self.n
        q, qd = x[:n], x[n:]
        Dinv = np.linalg.inv(self.mass_matrix(q))
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, n:] = -Dinv @ (self.coriolis_matrix(q, qd) + np.diag(self.friction))
        B = np.zeros((2 * n, n))
        B[n:, :] = Dinv
        c = np.zeros(2 * n)
        c[n:] = -Dinv @ self.gravity(q)
        return A, B, c

    def equilibrium_input(self, x_goal):
        """The torque holding ``q_goal`` at rest: ``g(q_goal)`` (clipped to the bounds)."""
        return self.clip_input(self.gravity(np.asarray(x_goal, dtype=float)[: self.n]))

    def tracking_input(self, x_r, xdot_r):
        """Inverse dynamics along the reference: ``D(q) q'' + C(q, q') q' + F_v q' + g(q)``
        at ``x_r = [q, q']`` with ``q''`` from ``xdot_r`` (clipped to the bounds)."""
        n = self.n
        x_r, xdot_r = np.asarray(x_r, dtype=float), np.asarray(xdot_r, dtype=float)
        q, qd = x_r[:n], x_r[n:]
        return self.clip_input(self.mass_matrix(q) @ xdot_r[n:] + self.bias(q, qd))

    def joint_force_from(self, x, factorization) -> np.ndarray:
        """``B`` itself: a joint torque enters as the input torque does."""
        return factorization[1]

    def joint_force_scale(self) -> np.ndarray:
        """Ones: :meth:`joint_force_from` is ``B`` itself."""
        return np.ones(self.nu)

    def input_coordinates(self, x) -> np.ndarray:
        """The lower Cholesky factor ``L`` of ``D(q) = L L'`` (:meth:`~slmpc.models.base.Model.input_coordinates`)."""
        return np.linalg.cholesky(self.mass_matrix(np.asarray(x, dtype=float)[: self.n]))

    def joint_force_input(self, x) -> np.ndarray:
        """``[[0], [D^-1(q)]]`` (``(2n, n)``): a joint torque enters as the input does."""
        n = self.n
        F = np.zeros((2 * n, n))
        F[n:] = np.linalg.inv(self.mass_matrix(np.asarray(x, dtype=float)[:n]))
        return F


class PlanarChain(RigidArm):
    """A planar serial chain of ``n`` revolute links in the vertical plane.

    General dynamics in closed form through absolute link angles
    ``theta = L q`` (``L`` lower-triangular ones): with the link-pair coefficients
    ``M = W^T diag(m) W`` (``W[i, a]`` is the lever of link ``a`` in the centre of mass
    of link ``i``),

        D(q)    = L^T (M o cos(theta_a - theta_b) + diag(I_z)) L
        C(q,q') = L^T (M o sin(theta_a - theta_b)) diag(L q') L      (Christoffel form)
        g(q)    = L^T (g mu o cos theta),  mu = m^T W.

    At ``n = 2`` this equals the closed form of eq. (2.2) to round-off.

    Parameters
    ----------
    n : int
        Number of links.
    m, l, lc, inertia, friction : float or (n,) array
        Link masses [kg], lengths [m], joint-to-centre-of-mass distances [m], moments
        of inertia about the centre of mass (z axis) [kg m^2], viscous friction
        [N m s/rad]. Defaults: 1 kg, 1 m, l/2, m l^2 / 12 (a slender rod), 0.1.
    gravity : float
        Gravitational acceleration [m/s^2], default 9.81.
    tau_max : float or (n,) array, optional
        Symmetric torque limits [N m] used as input bounds (default unbounded).
    """

    @checked_keywords
    def __init__(self, n: int, m=1.0, l=1.0, lc=None, inertia=None, friction=0.1,
                 gravity: float = 9.81, tau_max=None, name: str | None = None):
        n = positive_int(n, "n")
        check_chain(n)  # before the (n, n) coefficient matrices
        self.m = per_joint(m, "m", n, positive=True)
        self.l = per_joint(l, "l", n, positive=True)
        self.lc = per_joint(lc, "lc", n, default=self.l / 2, nonnegative=True)
        if np.any(self.lc > self.l):
            raise ParameterError(f"lc must be <= l for every link, got lc={self.lc.tolist()}, l={self.l.tolist()}")
        self.inertia = per_joint(inertia, "inertia", n, default=self.m * self.l**2 / 12, nonnegative=True)
        # a link with no inertia about its own joint makes D(q) singular for every q
        about_joint = self.m * self.lc**2 + self.inertia
        if np.any(about_joint <= 0):
            bad = int(np.argmax(about_joint <= 0))
            raise ParameterError(
                f"link {bad + 1} has zero inertia about its joint (m lc^2 + inertia = 0 with lc={self.lc[bad]}, "
                f"inertia={self.inertia[bad]}): the mass matrix would be singular; give lc > 0 or inertia > 0"
            )
        self.g = positive_float(gravity, "gravity", allow_zero=True)
        self._init_rigid(n, friction, tau_max, name or f"planar_chain({n})")
        W = np.zeros((n, n))
        for i in range(n):
            W[i, :i] = self.l[:i]
            W[i, i] = self.lc[i]
        self._M = W.T @ np.diag(self.m) @ W
        self._mu = self.m @ W
        self._L = np.tril(np.ones((n, n)))

    def _theta(self, q):
        return np.cumsum(q, axis=-1)

    def factorized(self, x):
        """Corrected eq. (2.3) in one compiled call (``slmpc.models._chain_kernels``), for
        this class and for ``TwoLink`` and ``OneLink``, whose closed-form matrices are the
        chain's (equal to rounding: the tests compare them); other subclasses keep
        :meth:`RigidArm.factorized`."""
        x = np.asarray(x, dtype=float)
        # a non-finite state: the NumPy form, whose matrices carry the NaN where it
        # enters (the kernel's LAPACK inverse would raise on it instead)
        if type(self) not in _CHAIN_KERNEL_TYPES or not math.isfinite(x.sum()):
            return super().factorized(x)
        from ._chain_kernels import chain_factorized

        n = self.n
        return chain_factorized(self._M, self._mu, self.inertia, self.friction, self.g,
                                np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:]))

    def input_coordinates(self, x) -> np.ndarray:
        """The lower Cholesky factor of ``D(q)`` in one compiled call
        (``slmpc.models._chain_kernels.chain_mass_factor``) for the chains of
        :meth:`factorized`; others, and a state where it fails, take
        :meth:`RigidArm.input_coordinates`."""
        x = np.asarray(x, dtype=float)
        n = self.n
        if type(self) in _CHAIN_KERNEL_TYPES and math.isfinite(x[:n].sum()):
            from ._chain_kernels import chain_mass_factor

            L, ok = chain_mass_factor(self._M, self.inertia, np.ascontiguousarray(x[:n]))
            if ok:
                return L
        return super().input_coordinates(x)

    def pd_factorized(self, x, kp, kd, compensate: bool):
        """The factorization under the joint PD of :class:`~slmpc.models.InnerPD`,
        ``tau = K_p (u - q) - K_d q' + g_hat(q)`` with ``g_hat`` this chain's gravity
        (``compensate``) or zero, in one compiled call (``slmpc.models._chain_kernels``);
        ``None`` for subclasses other than ``TwoLink`` and ``OneLink``, whose own
        :meth:`factorized` the PD then composes with.

        Parameters
        ----------
        x : (2n,) array
        kp, kd : (n,) arrays
            The PD gains.
        compensate : bool

        Returns
        -------
        (A (2n, 2n), B (2n, n), c (2n,)) or None
        """
        if type(self) not in _CHAIN_KERNEL_TYPES:
            return None
        x = np.ascontiguousarray(x, dtype=float)
        if x.shape != (2 * self.n,):  # the kernel reads x[:n] and x[n:] unchecked
            raise ShapeError(f"x has shape {x.shape}, expected ({2 * self.n},)")
        if not math.isfinite(x.sum()):  # as factorized: the NumPy composition
            return None
        return chain_factorized_pd(self._M, self._mu, self.inertia, self.friction, self.g, x, kp, kd, compensate)

    def mass_matrix(self, q):
        th = self._theta(np.asarray(q, dtype=float))
        Dth = self._M * np.cos(th[..., :, None] - th[..., None, :]) + np.diag(self.inertia)
        return self._L.T @ Dth @ self._L

    def coriolis_matrix(self, q, qd):
        th = self._theta(np.asarray(q, dtype=float))
        omega = np.asarray(qd, dtype=float) @ self._L.T
        Cth = self._M * np.sin(th[..., :, None] - th[..., None, :]) * omega[..., None, :]
        return self._L.T @ Cth @ self._L

    def gravity(self, q):
        th = self._theta(np.asarray(q, dtype=float))
        return (self.g * self._mu * np.cos(th)) @ self._L

    def potential_energy(self, q):
        th = self._theta(np.asarray(q, dtype=float))
        return self.g * np.sum(self._mu * np.sin(th), axis=-1)

    def gravity_jacobian(self, q):
        """``dg/dq = -L^T diag(g mu o sin theta) L`` (``(n, n)``)."""
        th = self._theta(np.asarray(q, dtype=float))
        return -(self._L.T * (self.g * self._mu * np.sin(th))) @ self._L

    def inverse_dynamics_derivatives(self, q, qd, qdd) -> tuple[np.ndarray, np.ndarray]:
        """``(dtau/dq, dtau/dq')`` (each ``(n, n)``) of ``tau = D q'' + C q' + F_v q' + g``
        at ``(q, q', q'')``, in closed form.

        In absolute angles ``theta = L q`` (rates ``w = L q'``, ``a = L q''``),
        ``tau = L^T h + F_v q'`` with ``h = (M o cos Dth) a + (M o sin Dth) w^2 + I_z a
        + g mu o cos theta`` and ``Dth[a, b] = theta_a - theta_b``; so
        ``dh_a/dtheta_c = M_ac (sin Dth_ac a_c - cos Dth_ac w_c^2)`` off the diagonal,
        minus their row sum and ``g mu_a sin theta_a`` on it, ``dh_a/dw_c = 2 M_ac
        sin Dth_ac w_c``, and ``dtau/dq = L^T dh/dtheta L``, ``dtau/dq' = L^T dh/dw L + F_v``.
        """
        L = self._L
        th = self._theta(np.asarray(q, dtype=float))
        w, a = L @ np.asarray(qd, dtype=float), L @ np.asarray(qdd, dtype=float)
        delta = th[:, None] - th[None, :]
        S, C = self._M * np.sin(delta), self._M * np.cos(delta)
        K = S * a[None, :] - C * (w * w)[None, :]
        np.fill_diagonal(K, 0.0)
        H_th = K - np.diag(K.sum(axis=1) + self.g * self._mu * np.sin(th))
        H_w = 2.0 * S * w[None, :]
        return L.T @ H_th @ L, L.T @ H_w @ L + np.diag(self.friction)

    def jacobian(self, x, u, eps: float | None = None):
        """Analytic ``(df/dx, df/du)``: ``dq''/dq = -D^-1 dtau/dq``,
        ``dq''/dq' = -D^-1 dtau/dq'`` (:meth:`inverse_dynamics_derivatives` at the
        acceleration the torque gives), ``dq''/du = D^-1``. ``eps`` is ignored."""
        n = self.n
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        q, qd = x[:n], x[n:]
        Dinv = np.linalg.inv(self.mass_matrix(q))
        qdd = Dinv @ (u - self.bias(q, qd))
        dq, dqd = self.inverse_dynamics_derivatives(q, qd, qdd)
        Jx = np.zeros((2 * n, 2 * n))
        Jx[:n, n:] = np.eye(n)
        Jx[n:, :n] = -Dinv @ dq
        Jx[n:, n:] = -Dinv @ dqd
        Ju = np.zeros((2 * n, n))
        Ju[n:] = Dinv
        return Jx, Ju

    def taylor_terms(self, x, u):
        """``(f, df/dx, df/du)`` at ``(x, u)`` in one compiled call
        (``slmpc.models._chain_taylor``) for this class, ``TwoLink`` and ``OneLink``
        (as :meth:`factorized`); other subclasses, a non-finite point or a mass matrix
        that is not positive definite take
        :meth:`~slmpc.models.rigid.RigidArm.dynamics` and :meth:`jacobian` (the
        reference the tests compare the kernel with)."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        n = self.n
        if type(self) in _CHAIN_KERNEL_TYPES and x.shape == (2 * n,) and u.shape == (n,):
            from ._chain_taylor import chain_taylor

            x = x if x.flags.c_contiguous else np.ascontiguousarray(x)  # then its halves are too
            f, Jx, Ju, ok = chain_taylor(self._M, self._mu, self.inertia, self.friction, self.g, x[:n], x[n:], u,
                                         _NO_GAINS, _NO_GAINS, False, self.u_min, self.u_max)
            if ok:  # finite, too (the kernel checks)
                return f, Jx, Ju
        return super().taylor_terms(x, u)

    def factorized_along(self, X):
        """:meth:`~slmpc.models.base.Model.factorized_along` in one compiled call for the
        classes of :meth:`factorized` (a non-finite state: one call per state, as there)."""
        X = np.asarray(X, dtype=float)
        if type(self) not in _CHAIN_KERNEL_TYPES or X.ndim != 2 or X.shape[1:] != (2 * self.n,) \
                or not math.isfinite(X.sum()):
            return super().factorized_along(X)
        from ._chain_kernels import chain_factorized_along

        return chain_factorized_along(self._M, self._mu, self.inertia, self.friction, self.g, X, _NO_GAINS,
                                      _NO_GAINS, False, False)

    def taylor_terms_along(self, X, U):
        """:meth:`~slmpc.models.base.Model.taylor_terms_along` in one compiled call for the
        classes of :meth:`taylor_terms` (its reference path at the points it declines)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        n = self.n
        if type(self) not in _CHAIN_KERNEL_TYPES or X.ndim != 2 or X.shape[1:] != (2 * n,) or U.shape != (len(X), n):
            return super().taylor_terms_along(X, U)
        from ._chain_taylor import chain_taylor_along

        return self._taylor_terms_fill(X, U, chain_taylor_along(self._M, self._mu, self.inertia, self.friction, self.g,
                                                                X, U, _NO_GAINS, _NO_GAINS, False, self.u_min,
                                                                self.u_max))

    def joint_positions(self, q) -> np.ndarray:
        """Cartesian positions of the base, each joint and the tip: ``(..., n + 1, 2)``."""
        th = self._theta(np.asarray(q, dtype=float))
        steps = np.stack([self.l * np.cos(th), self.l * np.sin(th)], axis=-1)
        zero = np.zeros(steps.shape[:-2] + (1, 2))
        return np.concatenate([zero, np.cumsum(steps, axis=-2)], axis=-2)


#: the torque-driven call of ``_chain_taylor.chain_taylor`` (no PD gains)
_NO_GAINS = np.zeros(0)


class TwoLink(PlanarChain):
    """The two-link arm of Figure 2.2 with the closed-form matrices of eq. (2.2).

    Eq. (2.2) prints ``C q'`` and ``g`` on the right-hand side with the standard
    matrices; here they sit on the left, as in the standard manipulator equation
    (docs/thesis-errata.md, E1). ``lc[1]`` is the distance from joint 2 to the centre of
    mass of link 2 (the thesis's variable table repeats the link-1 line by mistake; E2).
    Parameters as :class:`PlanarChain` with ``n = 2``.
    """

    @checked_keywords
    def __init__(self, m=1.0, l=1.0, lc=None, inertia=None, friction=0.1, gravity=9.81,
                 tau_max=None, name: str = "two_link"):
        super().__init__(2, m=m, l=l, lc=lc, inertia=inertia, friction=friction, gravity=gravity,
                         tau_max=tau_max, name=name)

    def mass_matrix(self, q):
        q = np.asarray(q, dtype=float)
        (m1, m2), (l1, _), (c1, c2), (i1, i2) = self.m, self.l, self.lc, self.inertia
        cos2 = np.cos(q[..., 1])
        d11 = m1 * c1**2 + m2 * (l1**2 + c2**2 + 2 * l1 * c2 * cos2) + i1 + i2
        d12 = m2 * (c2**2 + l1 * c2 * cos2) + i2
        if q.ndim == 1:  # one state (every control step): no stacking of 0-d arrays
            return np.array([[d11, d12], [d12, m2 * c2**2 + i2]])
        d22 = np.broadcast_to(m2 * c2**2 + i2, d11.shape)
        return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)

    def coriolis_matrix(self, q, qd):
        q, qd = np.asarray(q, dtype=float), np.asarray(qd, dtype=float)
        h = self.m[1] * self.l[0] * self.lc[1] * np.sin(q[..., 1])
        c11 = -h * qd[..., 1]
        c12 = -h * (qd[..., 0] + qd[..., 1])
        c21 = h * qd[..., 0]
        if q.ndim == 1 and qd.ndim == 1:
            return np.array([[c11, c12], [c21, 0.0]])
        c22 = np.zeros_like(c11)
        return np.stack([np.stack([c11, c12], -1), np.stack([c21, c22], -1)], -2)

    def gravity(self, q):
        q = np.asarray(q, dtype=float)
        (m1, m2), (l1, _), (c1, c2) = self.m, self.l, self.lc
        g2 = m2 * c2 * self.g * np.cos(q[..., 0] + q[..., 1])
        g1 = (m1 * c1 + m2 * l1) * self.g * np.cos(q[..., 0]) + g2
        if q.ndim == 1:
            return np.array([g1, g2])
        return np.stack([g1, g2], -1)


class OneLink(PlanarChain):
    """A single link (pendulum) pivoting in the vertical plane, section 2.1:
    ``(m lc^2 + I_z) q'' + f_v q' + m lc g cos(q) = tau``."""

    @checked_keywords
    def __init__(self, m=1.0, l=1.0, lc=None, inertia=None, friction=0.1, gravity=9.81,
                 tau_max=None, name: str = "one_link"):
        super().__init__(1, m=m, l=l, lc=lc, inertia=inertia, friction=friction, gravity=gravity,
                         tau_max=tau_max, name=name)

    def mass_matrix(self, q):
        q = np.asarray(q, dtype=float)
        d = self.m[0] * self.lc[0] ** 2 + self.inertia[0]
        return np.full(q.shape[:-1] + (1, 1), d)

    def coriolis_matrix(self, q, qd):
        q = np.asarray(q, dtype=float)
        return np.zeros(q.shape[:-1] + (1, 1))

    def gravity(self, q):
        q = np.asarray(q, dtype=float)
        return self.m[0] * self.lc[0] * self.g * np.cos(q)


#: the classes whose matrices are the planar chain's own, so its compiled kernels serve them
_CHAIN_KERNEL_TYPES = (PlanarChain, TwoLink, OneLink)
