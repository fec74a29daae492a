"""The model interface every robot implements.

A model is a description: nothing mutates it while a controller runs. It gives the
continuous dynamics ``x' = f(x, u)`` and the factorized form of eq. (4.1),

    f(x, u) = A(x) x + B(x) u + c(x),

where the affine term ``c`` holds what the thesis folds into ``u`` (gravity, or a
gravity-model error). The factorization is not unique; the one a model returns is
what Fixed State and Coupled Torque freeze. A model also names its **joint
partition**: which state and input indices belong to each joint, so that Coupled
Torque (eq. 4.4) can keep each joint's own blocks for any model.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from .._validate import as_array, bounds_pair, checked_keywords
from ..errors import ArgumentTypeError, NonFiniteModelError, ParameterError, ShapeError


@dataclass(frozen=True)
class JointBlock:
    """The state and input indices one joint owns.

    Attributes
    ----------
    name : str
        Joint name.
    states : tuple of int
        Indices into ``x`` (for a rigid joint ``(j, n + j)``: angle and rate).
    inputs : tuple of int
        Indices into ``u`` (for a rigid joint ``(j,)``; may be empty).
    """

    name: str
    states: tuple[int, ...]
    inputs: tuple[int, ...]


def check_partition(blocks, nx: int, nu: int) -> tuple[JointBlock, ...]:
    """Check that ``blocks`` partition ``range(nx)`` and ``range(nu)`` exactly."""
    if isinstance(blocks, (str, bytes)) or not hasattr(blocks, "__iter__"):
        raise ArgumentTypeError(f"partition must be a sequence of JointBlock, got {type(blocks).__name__}")
    blocks = tuple(blocks)
    for b in blocks:
        if not isinstance(b, JointBlock):
            raise ArgumentTypeError(f"partition must be a sequence of JointBlock, got an element of type "
                                    f"{type(b).__name__} ({b!r})")
    if not blocks:
        raise ParameterError("partition must hold at least one joint block")
    states = sorted(i for b in blocks for i in b.states)
    inputs = sorted(i for b in blocks for i in b.inputs)
    if states != list(range(nx)):
        raise ParameterError(
            f"partition states must cover each of the {nx} state indices exactly once, got {states}"
        )
    if inputs != list(range(nu)):
        raise ParameterError(
            f"partition inputs must cover each of the {nu} input indices exactly once, got {inputs}"
        )
    return blocks


class Model(ABC):
    """Base class of all slmpc models.

    Subclasses set ``nx``, ``nu``, ``u_min``, ``u_max``, ``partition``, ``name`` and
    implement :meth:`factorized` (and usually a faster :meth:`dynamics`).

    Attributes
    ----------
    nx, nu : int
        State and input dimensions.
    u_min, u_max : (nu,) arrays
        Input bounds (may be infinite).
    partition : tuple of JointBlock
        The joint partition used by Coupled Torque.
    inner_loop : str or None
        The loop the input commands, when the input is not the actuator's own
        quantity: ``"joint_pd"`` for a rigid arm under the section-3.4 PD (the input
        is a setpoint), ``None`` when it is (torques, input pressures).

    What the rest of slmpc uses of a model beyond its dynamics is declared here:
    :attr:`position_indices` (which states are joint angles), :meth:`goal_state`
    (a state from joint angles), :meth:`rest_input` (the input that makes no effort)
    and :meth:`equilibrium_input`; subclasses override what differs for them.
    """

    nx: int
    nu: int
    u_min: np.ndarray
    u_max: np.ndarray
    partition: tuple[JointBlock, ...]
    name: str = "model"
    #: True when :meth:`dynamics` accepts stacked ``(..., nx)`` / ``(..., nu)`` arrays.
    vectorized: bool = False
    inner_loop: str | None = None

    # -- required -----------------------------------------------------------------------
    @abstractmethod
    def factorized(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The factorized form of eq. (4.1) at ``x``.

        Parameters
        ----------
        x : (nx,) array

        Returns
        -------
        A : (nx, nx) array
        B : (nx, nu) array
        c : (nx,) array
            Affine term, so that ``f(x, u) = A x + B u + c``.
        """

    # -- provided -----------------------------------------------------------------------
    def dynamics(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Continuous dynamics ``x' = f(x, u)``; ``x`` is ``(nx,)``, ``u`` is ``(nu,)``."""
        A, B, c = self.factorized(x)
        return A @ x + B @ u + c

    def dynamics_batch(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """``f`` on stacked states ``(..., nx)`` and inputs ``(..., nu)``."""
        if self.vectorized:
            return self.dynamics(X, U)
        X = np.asarray(X, dtype=float)
        U = np.broadcast_to(U, X.shape[:-1] + (self.nu,))
        flat_x = X.reshape(-1, self.nx)
        flat_u = U.reshape(-1, self.nu)
        out = np.empty_like(flat_x)
        for i in range(flat_x.shape[0]):
            out[i] = self.dynamics(flat_x[i], flat_u[i])
        return out.reshape(X.shape)

    def jacobian(self, x: np.ndarray, u: np.ndarray, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
        """First-order Jacobians ``(df/dx, df/du)`` by central differences.

        Returns ``(nx, nx)`` and ``(nx, nu)`` arrays. Models with analytic derivatives
        override this.
        """
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if self.vectorized:
            return self._jacobian_batched(x, u, eps)
        Jx = np.empty((self.nx, self.nx))
        Ju = np.empty((self.nx, self.nu))
        for i in range(self.nx):
            h = eps * max(1.0, abs(x[i]))
            dx = np.zeros(self.nx)
            dx[i] = h
            Jx[:, i] = (self.dynamics(x + dx, u) - self.dynamics(x - dx, u)) / (2 * h)
        for i in range(self.nu):
            h = eps * max(1.0, abs(u[i]))
            du = np.zeros(self.nu)
            du[i] = h
            Ju[:, i] = (self.dynamics(x, u + du) - self.dynamics(x, u - du)) / (2 * h)
        return Jx, Ju

    def taylor_terms(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(f(x, u) (nx,), df/dx (nx, nx), df/du (nx, nu))``: what a Taylor expansion at
        ``(x, u)`` needs, from :meth:`dynamics` and :meth:`jacobian`. Models that compute
        them together for less override this."""
        Jx, Ju = self.jacobian(x, u)
        return np.asarray(self.dynamics(x, u), dtype=float), Jx, Ju

    def taylor_terms_along(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`taylor_terms` at each of ``K`` points ``X (K, nx)``, ``U (K, nu)``, stacked:
        ``(f (K, nx), df/dx (K, nx, nx), df/du (K, nx, nu))``, the linearization along a
        trajectory (``linearize_along="trajectory"``). Default: one call per point; models
        with a compiled form make them in one call."""
        terms = [self.taylor_terms(x, u) for x, u in zip(X, U)]
        return tuple(np.array([t[i] for t in terms], dtype=float) for i in range(3))

    def factorized_along(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`factorized` at each of ``K`` states ``X (K, nx)``, stacked: ``(A (K, nx, nx),
        B (K, nx, nu), c (K, nx))``, Fixed State along a trajectory. Default: one call per
        state; models with a compiled form make them in one call."""
        terms = [self.factorized(x) for x in X]
        return tuple(np.array([t[i] for t in terms], dtype=float) for i in range(3))

    def _taylor_terms_fill(self, X, U, terms):
        """``terms = (f, Jx, Ju, ok)`` of a compiled :meth:`taylor_terms_along`, with the
        points its kernel declined (``ok`` False: a clipped torque, a non-finite point)
        made by :meth:`taylor_terms`, the reference path."""
        f, Jx, Ju, ok = terms
        for k in np.flatnonzero(~ok):
            f[k], Jx[k], Ju[k] = self.taylor_terms(X[k], U[k])
        return f, Jx, Ju

    def _jacobian_batched(self, x: np.ndarray, u: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """The central differences of :meth:`jacobian` in one call of the vectorized
        dynamics (every perturbed state and input stacked)."""
        nx, nu = self.nx, self.nu
        hx = eps * np.maximum(1.0, np.abs(x))
        hu = eps * np.maximum(1.0, np.abs(u))
        m = nx + nu
        X = np.broadcast_to(x, (2 * m, nx)).copy()
        U = np.broadcast_to(u, (2 * m, nu)).copy()
        X[np.arange(nx), np.arange(nx)] += hx
        X[m + np.arange(nx), np.arange(nx)] -= hx
        U[nx + np.arange(nu), np.arange(nu)] += hu
        U[m + nx + np.arange(nu), np.arange(nu)] -= hu
        F = self.dynamics(X, U)
        diff = (F[:m] - F[m:]).T / (2 * np.concatenate([hx, hu]))
        return diff[:, :nx], diff[:, nx:]

    def equilibrium_input(self, x_goal: np.ndarray) -> np.ndarray:
        """The input that holds ``x_goal`` still: least-squares solution of ``f(x_goal, u) = 0``.

        The cost penalises ``u`` relative to this input (docs/thesis-errata.md, E6), so
        that holding the goal costs nothing. Clipped to the input bounds.
        """
        A, B, c = self.factorized(np.asarray(x_goal, dtype=float))
        rhs = -(A @ x_goal + c)
        if not (np.all(np.isfinite(B)) and np.all(np.isfinite(rhs))):
            # LAPACK would print an error and fail to converge on NaN/inf
            raise NonFiniteModelError(f"the factorized model of {self.name!r} is not finite at x_goal")
        u, *_ = np.linalg.lstsq(B, rhs, rcond=None)
        return np.clip(u, self.u_min, self.u_max)

    @property
    def position_indices(self) -> np.ndarray:
        """``(np,)`` int array: the state indices that are joint positions.

        Default: the first ``n`` states of a model with ``n`` joints and the state
        ``[q, q']`` (``nx == 2 n``), every state otherwise (a model without joints).
        """
        n = getattr(self, "n", None)
        if n is not None and self.nx == 2 * n:
            return np.arange(n)
        return np.arange(self.nx)

    @property
    def velocity_indices(self) -> np.ndarray:
        """``(n,)`` int array: the state indices that are joint velocities (the
        ``n`` states after the positions of a model with ``x = [q, q', ...]``), empty
        for a model without joints."""
        n = getattr(self, "n", None)
        if n is not None and self.nx >= 2 * n and np.array_equal(self.position_indices, np.arange(n)):
            return np.arange(n, 2 * n)
        return np.arange(0)

    def tracking_input(self, x_r: np.ndarray, xdot_r: np.ndarray) -> np.ndarray:
        """``(nu,)``: the input that makes the model follow a reference, ``f(x_r, u) = xdot_r``.

        The least-squares solution on the factorization ``f = A x + B u + c`` at
        ``x_r`` (``(nx,)``; its rate ``xdot_r`` ``(nx,)``): rows the input does not
        reach (the positions' rates) drop out, so for a rigid arm it is the inverse
        dynamics ``D q'' + C q' + F_v q' + g``, under an inner PD the command whose PD
        torque is that, for a soft arm the pressures that hold its reference pressures
        (the reference's rate of those is zero). ``xdot_r = 0`` gives
        :meth:`equilibrium_input`. Clipped to the input bounds.
        """
        x_r = np.asarray(x_r, dtype=float)
        A, B, c = self.factorized(x_r)
        rhs = np.asarray(xdot_r, dtype=float) - (A @ x_r + c)
        if not (np.all(np.isfinite(B)) and np.all(np.isfinite(rhs))):
            raise NonFiniteModelError(f"the factorized model of {self.name!r} is not finite at the reference")
        u, *_ = np.linalg.lstsq(B, rhs, rcond=None)
        return self.clip_input(u)

    def goal_state(self, q) -> np.ndarray:
        """``(nx,)``: the state at rest at joint positions ``q`` (``(np,)``).

        Default: ``q`` at :attr:`position_indices`, every other state zero; models
        with more state per joint (bladder pressures) override it.
        """
        idx = self.position_indices
        q = as_array(q, "q", (idx.size,))
        x = np.zeros(self.nx)
        x[idx] = q
        return x

    def rest_input(self, x=None) -> np.ndarray | None:
        """``(nu,)``: the input that makes no effort at state ``x`` (the ``"zero"``
        fallback of :class:`slmpc.MPC`), or ``None`` when it cannot be had (it
        needs ``x`` and ``x`` is missing or not finite). Default: ``u = 0``."""
        return np.zeros(self.nu)

    def joint_force_input(self, x) -> np.ndarray | None:
        """``(nx, n)``: how a generalized force on each joint (an external torque, a
        model error) enters ``x'`` at state ``x``, or ``None`` for a model without
        joint forces. The disturbance model of offset-free MPC
        (:mod:`slmpc.estimation`): ``x' = f(x, u) + F(x) d``."""
        return None

    def joint_force_from(self, x, factorization) -> np.ndarray | None:
        """:meth:`joint_force_input` at ``x`` given the model's ``(A, B, c)`` there:
        models whose force matrix is a piece of the factorization (a rigid arm's ``B``)
        take it from there instead of computing it again."""
        return self.joint_force_input(x)

    def joint_force_term(self, x, d, factorization=None) -> np.ndarray:
        """``F(x) d`` (``(nx,)``): what a constant joint force ``d`` (``(n,)``) adds to
        ``x'`` at ``x``, from :meth:`joint_force_from` given the model's ``(A, B, c)``
        there, else from :meth:`joint_force_input`. Every linearization that carries an
        estimated disturbance takes it from here, so all round it alike; models whose
        force enters as a scaled input (:meth:`joint_force_scale`) make no ``F``."""
        F = self.joint_force_input(x) if factorization is None else self.joint_force_from(x, factorization)
        return F @ d

    def input_coordinates(self, x) -> np.ndarray | None:
        """``T (nu, nu)``: inputs ``u = T v`` in which the joints act on the coupled arm as
        apart as they can, at state ``x``, or ``None`` (default) for a model without such
        coordinates. Iterated Coupled Torque with ``coupling_coordinates="mass"`` steps
        the joints in ``v`` (:mod:`slmpc.solvers.cooperative`). Rigid arms: the lower
        Cholesky factor of the joint-space mass matrix, ``D(q) = T T'`` (torque inputs);
        the inner PD: ``K_p^-1`` times the arm's."""
        return None

    def joint_force_scale(self) -> np.ndarray | None:
        """``s`` (``(nu,)``, ``nu = n``) for a model whose joint force enters as its input
        does, scaled: :meth:`joint_force_from` is ``B diag(s)`` for the factorization's
        ``B`` at every state, so ``B u + F d = B (u + s d)`` (the steady-state filter's
        step then makes no ``F``). ``None`` (default): no such relation."""
        return None

    def equilibrium(self, x_goal, d=None) -> tuple[np.ndarray, np.ndarray]:
        """``(x_eq, u_eq)``: the state and input that hold the positions of ``x_goal``
        at rest under a constant joint force ``d`` (``(n,)``, default none).

        The target of offset-free MPC: ``f(x_eq, u_eq) + F(x_eq) d = 0`` with the
        positions of ``x_goal``. Default: the state is ``x_goal`` and the input is the
        equilibrium input corrected by the least-squares ``B du = -F d`` (exact where
        the input acts on the rows the force acts on, as for rigid arms and the inner
        PD); models whose other states must move (bladder pressures) override it.
        Clipped to the input bounds.
        """
        x_goal = np.asarray(x_goal, dtype=float)
        u = np.asarray(self.equilibrium_input(x_goal), dtype=float)
        if d is None:
            return x_goal, u
        F = self.joint_force_input(x_goal)
        if F is None:
            raise ArgumentTypeError(f"model {self.name!r} declares no joint forces (joint_force_input), so it has "
                                    "no equilibrium under a joint disturbance")
        _, B, _ = self.factorized(x_goal)
        du, *_ = np.linalg.lstsq(B, -F @ np.asarray(d, dtype=float), rcond=None)
        return x_goal, self.clip_input(u + du)

    def equilibrium_sensitivity(self, x_goal) -> tuple[np.ndarray, np.ndarray] | None:
        """``(u_0 (nu,), S (nu, n))`` with :meth:`equilibrium` ``(x_goal, d) = (x_goal,
        clip(u_0 + S d))`` for every ``d``, or ``None`` where the equilibrium is not of
        that form (models whose other states move with ``d``). Offset-free MPC computes
        it once per goal instead of solving the equilibrium every step. Default: the
        least-squares ``S = -B^+ F`` of :meth:`equilibrium`'s default form; ``None``
        for a model that overrides :meth:`equilibrium` without overriding this."""
        if type(self).equilibrium is not Model.equilibrium:
            return None
        x_goal = np.asarray(x_goal, dtype=float)
        F = self.joint_force_input(x_goal)
        if F is None:
            return None
        _, B, _ = self.factorized(x_goal)
        S, *_ = np.linalg.lstsq(B, -F, rcond=None)
        return np.asarray(self.equilibrium_input(x_goal), dtype=float), S

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """``u`` clipped to the model's input bounds."""
        return np.clip(u, self.u_min, self.u_max)

    def _set_bounds(self, u_min, u_max) -> None:
        self.u_min, self.u_max = bounds_pair(u_min, u_max, self.nu)

    def check_state(self, x, name: str = "x") -> np.ndarray:
        """``x`` as a finite ``(nx,)`` array, or a typed error."""
        return as_array(x, name, (self.nx,))

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} nx={self.nx} nu={self.nu}>"


class FactorizedModel(Model):
    """A user model given by its factorized form, eq. (4.1): ``x' = A(x) x + B(x) u + c(x)``.

    Parameters
    ----------
    A, B : callables
        ``A(x) -> (nx, nx)``, ``B(x) -> (nx, nu)``.
    nx, nu : int
    c : callable, optional
        ``c(x) -> (nx,)`` affine term (default zero).
    partition : sequence of JointBlock, optional
        Default: one block holding everything (Coupled Torque then equals Fixed State).
    u_min, u_max : float or (nu,) array, optional
        Input bounds (default unbounded).
    name : str
    """

    @checked_keywords
    def __init__(self, A, B, nx: int, nu: int, c=None, partition=None, u_min=None, u_max=None,
                 name: str = "factorized"):
        from .._validate import positive_int

        self.nx = positive_int(nx, "nx")
        self.nu = positive_int(nu, "nu")
        for label, fn in (("A", A), ("B", B), ("c", c)):
            if fn is not None and not callable(fn):
                raise ParameterError(f"{label} must be a callable of x, got {type(fn).__name__}")
        self._A, self._B, self._c = A, B, c
        self.name = name
        self._set_bounds(u_min, u_max)
        if partition is None:
            partition = [JointBlock("all", tuple(range(self.nx)), tuple(range(self.nu)))]
        self.partition = check_partition(partition, self.nx, self.nu)

    def factorized(self, x):
        A = np.asarray(self._A(x), dtype=float)
        B = np.asarray(self._B(x), dtype=float)
        c = np.zeros(self.nx) if self._c is None else np.asarray(self._c(x), dtype=float)
        if A.shape != (self.nx, self.nx):
            raise ShapeError(f"A(x) returned shape {A.shape}, expected ({self.nx}, {self.nx})")
        if B.shape != (self.nx, self.nu):
            raise ShapeError(f"B(x) returned shape {B.shape}, expected ({self.nx}, {self.nu})")
        if c.shape != (self.nx,):
            raise ShapeError(f"c(x) returned shape {c.shape}, expected ({self.nx},)")
        return A, B, c


class FunctionModel(Model):
    """A user model given only as ``f(x, u)``.

    Its factorized form is the Taylor expansion at ``(x, 0)`` taken by finite
    differences: ``A = df/dx``, ``B = df/du``, ``c = f(x, 0) - A x``. So Fixed State
    and Coupled Torque on such a model freeze the Jacobian at the start state; give
    a :class:`FactorizedModel` to use the thesis's own factorization instead.
    """

    @checked_keywords
    def __init__(self, f, nx: int, nu: int, partition=None, u_min=None, u_max=None,
                 name: str = "function", vectorized: bool = False):
        from .._validate import positive_int

        if not callable(f):
            raise ParameterError(f"f must be a callable f(x, u), got {type(f).__name__}")
        self.nx = positive_int(nx, "nx")
        self.nu = positive_int(nu, "nu")
        self._f = f
        self.name = name
        self.vectorized = bool(vectorized)
        self._set_bounds(u_min, u_max)
        if partition is None:
            partition = [JointBlock("all", tuple(range(self.nx)), tuple(range(self.nu)))]
        self.partition = check_partition(partition, self.nx, self.nu)

    def dynamics(self, x, u):
        out = np.asarray(self._f(x, u), dtype=float)
        expected = np.shape(x)
        if out.shape != expected:
            raise ShapeError(f"f(x, u) returned shape {out.shape}, expected {expected}")
        return out

    def factorized(self, x):
        x = np.asarray(x, dtype=float)
        u0 = np.zeros(self.nu)
        A, B = self.jacobian(x, u0)
        c = self.dynamics(x, u0) - A @ x
        return A, B, c
