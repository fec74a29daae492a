"""Iterated Coupled Torque's coupled model applied in ``O(N)`` a step: planar chains.

``coupling_model="semi_implicit"`` (:class:`~slmpc.problem.OCP`) gives the cooperative
iterations the Fixed-State model frozen at the step's state, as ``"fixed_state"`` does,
stepped by semi-implicit Euler instead of the exact exponential
(``slmpc.models._chain_pass``): implicit in the joint PD and the viscous friction,
explicit in the Coriolis term. On a planar chain that step is applied without being
formed in ``O(N)``, so each iteration is ``O(H N)`` where the formed model's passes are
``O(H N^2)``; the set-up is ``O(N)`` too (no ``2N x 2N`` exponential). The frozen-coupling
solve the iterations start from is the thesis's, unchanged. With
``coupling_coordinates="mass"`` (torque level) the coordinates ``T0 = chol(D0)`` are
applied in ``O(N)`` too, and each joint's Hessian there is its own damped double
integrator's (``slmpc.models._chain_pass.chain_mass_blocks``).

What differs from the exact model is the discretization's error, first order in ``dt``;
``benchmarks/bench_coupled.py`` (section ``semi_implicit``) measures both the time
against N and the closed loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..models._chain_recursions import chain_generators
from ..models.base import Model

#: the coupled models the cooperative iterations can descend on
COUPLING_MODELS = ("fixed_state", "semi_implicit")


@dataclass(frozen=True)
class ChainCoupling:
    """A planar chain's parts of the semi-implicit coupled model, made once per OCP.

    Attributes
    ----------
    arm : PlanarChain
        The torque-driven chain.
    kp, kd, gain : (N,) arrays
        The inner PD's gains and the input's gain ``b`` (``K_p``); zeros, zeros and
        ones at torque level.
    compensated : bool
        Whether the PD compensates the chain's own gravity (then the frozen gravity
        cancels).
    generators : tuple of (N,) arrays
        ``(l, f, kappa)`` of ``slmpc.models._chain_recursions.chain_generators``.
    """

    arm: object
    kp: np.ndarray
    kd: np.ndarray
    gain: np.ndarray
    compensated: bool
    generators: tuple

    @classmethod
    def of(cls, model: Model) -> ChainCoupling | None:
        """The parts for ``model``: a planar chain (:class:`~slmpc.models.PlanarChain`,
        ``TwoLink``, ``OneLink``) at torque level, or under an :class:`~slmpc.models.InnerPD`
        that compensates its own gravity or none; ``None`` for any other model."""
        from ..models.inner_pd import InnerPD
        from ..models.rigid import _CHAIN_KERNEL_TYPES

        arm, pd = (model.arm, model) if isinstance(model, InnerPD) else (model, None)
        if type(arm) not in _CHAIN_KERNEL_TYPES:
            return None
        n = arm.n
        if pd is not None and pd._g_hat_arm not in (None, arm):
            return None  # a second arm's gravity: not the frozen term this model cancels
        gens = chain_generators(arm.m, arm.l, arm.lc, arm.inertia)
        if not _generates(arm, *gens):
            return None  # not the link-pair coefficients the recursions assume
        if pd is None:
            kp, kd, gain, compensated = np.zeros(n), np.zeros(n), np.ones(n), False
        else:
            kp, kd = np.array(pd.kp, dtype=float), np.array(pd.kd, dtype=float)
            gain, compensated = kp.copy(), pd._g_hat_arm is arm
        return cls(arm, kp, kd, gain, compensated, gens)

    def torque(self, q0: np.ndarray, disturbance: np.ndarray | None) -> np.ndarray:
        """The constant torque of the frozen model at ``q0``: ``g_hat(q0) - g(q0)`` plus a
        joint disturbance (``(N,)``, ``O(N)``)."""
        arm = self.arm
        tau = np.zeros(arm.n) if self.compensated else -_gravity(arm, q0)
        return tau if disturbance is None else tau + np.asarray(disturbance, dtype=float)

    def operator(self, x: np.ndarray, disturbance, r_diag: np.ndarray, dt: float):
        """``chain``, the tuple ``_qp_kernels.cooperate_chain`` passes over, at the state
        ``x (2N,)``, or ``None`` where the step's matrix is not positive definite."""
        from ..models._chain_pass import chain_operator

        n = self.arm.n
        q0, qd0 = np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:])
        chain, ok = chain_operator(*self.generators, self.arm.friction, self.kp, self.kd, self.gain,
                                   self.torque(q0, disturbance), r_diag, q0, qd0, float(dt))
        return chain if ok else None

    def matrices(self, x: np.ndarray, disturbance, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same step formed, ``(Ad (2N, 2N), Bd (2N, N), cd (2N,))``, from the arm's
        dense ``D`` and ``C`` (the NumPy path, and the tests' oracle)."""
        from ..models._chain_pass import semi_implicit_matrices

        arm, n = self.arm, self.arm.n
        q0, qd0 = x[:n], x[n:]
        return semi_implicit_matrices(arm.mass_matrix(q0), arm.coriolis_matrix(q0, qd0), arm.friction, self.kp,
                                      self.kd, self.gain, self.torque(q0, disturbance), dt)


@dataclass(frozen=True)
class SemiImplicitStep:
    """One step's coupled model under ``coupling_model="semi_implicit"``: the chain's
    operator (``chain``) and what forms it (:meth:`matrices`) where the iterations need
    the formed model (the NumPy path, a failed frozen solve)."""

    chain: tuple
    parts: ChainCoupling
    x: np.ndarray
    disturbance: np.ndarray | None
    dt: float
    mass: bool = False

    def matrices(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Ad (1, 2N, 2N), Bd (1, 2N, N), cd (1, 2N))``: the step formed, as one block."""
        Ad, Bd, cd = self.parts.matrices(self.x, self.disturbance, self.dt)
        return Ad[None], Bd[None], cd[None]

    def coordinates(self) -> np.ndarray | None:
        """Under ``coupling_coordinates="mass"``: ``T0 = chol(D0)`` formed (``(N, N)``), for
        the iterations on the formed model; else ``None``."""
        if not self.mass:
            return None
        return np.linalg.cholesky(self.parts.arm.mass_matrix(self.x[: self.parts.arm.n]))


def check_coupling_model(model: Model, coupling_model, iterations: int, coordinates: str, Q, R) -> ChainCoupling | None:
    """``coupling_model`` checked (a known value; ``"semi_implicit"`` with iterations to
    run, a planar chain, the mass coordinates only at torque level, and diagonal ``Q``,
    ``R``); the chain's parts for ``"semi_implicit"``, else ``None``."""
    from ..errors import unknown_option

    if not isinstance(coupling_model, str) or coupling_model not in COUPLING_MODELS:
        raise unknown_option("coupling_model", coupling_model, COUPLING_MODELS)
    if coupling_model == "fixed_state":
        return None
    if not iterations:
        raise ParameterError("coupling_model='semi_implicit' is the model of the cooperative iterations; with "
                             "coupling_iterations=0 there are none (set coupling_iterations >= 1)")
    parts = ChainCoupling.of(model)
    if parts is None:
        raise ParameterError(f"coupling_model='semi_implicit' applies a planar chain's model in O(N) (PlanarChain, "
                             f"at torque level or under an InnerPD compensating its own gravity or none); model "
                             f"{model.name!r} is not one (use coupling_model='fixed_state')")
    if coordinates == "mass" and parts.kp.any():
        raise ParameterError(f"coupling_model='semi_implicit' with coupling_coordinates='mass' steps each joint "
                             f"as a double integrator in T0 = chol(D0): a torque-driven chain's; model "
                             f"{model.name!r} is under an inner PD (use coupling_coordinates='input')")
    for name, W in (("Q", Q), ("R", R)):
        if np.count_nonzero(W - np.diag(np.diag(W))):
            raise ParameterError(f"coupling_model='semi_implicit' keeps each step O(N), which needs a diagonal "
                                 f"{name}; got one with off-diagonal entries")
    return parts


def _generates(arm, l, f, kappa) -> bool:
    """Whether the generators give the arm's link-pair matrix ``M`` (``M[a, b] = l_a f_b``
    above the diagonal, ``kappa = diag(M) + I_z``)."""
    M = np.asarray(arm._M, dtype=float)
    scale = max(float(np.abs(M).max()), 1.0)
    upper = np.triu(np.outer(l, f), 1)
    return bool(np.abs(np.triu(M, 1) - upper).max() <= 1e-12 * scale
                and np.abs(np.diag(M) + arm.inertia - kappa).max() <= 1e-12 * scale)


def _gravity(arm, q0):
    """The chain's gravity torques at ``q0`` in ``O(N)`` (suffix sums of ``g mu_a cos
    theta_a``)."""
    th = np.cumsum(q0)
    return np.cumsum((arm.g * arm._mu * np.cos(th))[::-1])[::-1]
