"""Taylor-LTV MPC with OSQP, written plainly: the textbook peer of :mod:`slmpc.bench.peer`.

What a practitioner writes in an afternoon with CasADi and OSQP: each step, roll the
nonlinear model out from the measured state under the previous plan shifted by one
step, linearize the discrete dynamics along that trajectory (a first-order Taylor
expansion at every prediction step: a linear time-varying model), and solve the
resulting sparse QP in states and inputs with OSQP, set up once and then updated and
warm-started:

    min   sum_{k<H} (e_k' Q e_k + v_k' R v_k) + e_H' Q_f e_H,
          e_k = x_k - x_goal,  v_k = U_seg(k) - u_goal,
    s.t.  x_0 = x,
          x_{k+1} = A_k x_k + B_k U_seg(k) + c_k,     k = 0 .. H-1,
          u_min <= U_s <= u_max,

with ``A_k, B_k`` the Jacobians of one RK4 step of :func:`~slmpc.peers.casadi_dynamics`
at the rolled-out ``(xbar_k, ubar_k)`` and ``c_k = Phi(xbar_k, ubar_k) - A_k xbar_k -
B_k ubar_k``. The cost, bounds and segments are those of
:class:`~slmpc.peers.CasadiNMPC` and of slmpc's own step. Nothing is condensed or
compiled: the Jacobians come from CasADi's automatic differentiation (one mapped
function over the horizon), the QP keeps the states as variables.

Needs the ``bench`` extra (CasADi) and ``osqp`` (a core dependency of slmpc).
"""

from __future__ import annotations

import time

import numpy as np

from .._validate import as_array, as_state, bounds_pair, positive_float, positive_int, weight_matrix
from ..controllers.records import StepRecord
from ..errors import ArgumentTypeError, ParameterError, unknown_option
from ..models.base import Model
from ..problem import segment_of_step, shift_matrix
from ..solvers.base import SolveResult
from ._common import FALLBACKS, PeerInputs
from .casadi_nmpc import _check_dynamics, casadi_dynamics, import_casadi

#: OSQP's infinity; bounds beyond it are clipped
OSQP_INFTY = 1e30


class OsqpLTV(PeerInputs):
    """Linear time-varying MPC: Taylor linearization along the shifted plan, OSQP.

    Same interface as :class:`slmpc.MPC`: ``u = step(x, x_goal)``, ``dt``, ``records``,
    ``Q``, ``R``, ``Q_f``, so :func:`slmpc.simulate` runs it.

    Parameters
    ----------
    model : Model
        The controller's model; its dynamics come from :func:`~slmpc.peers.casadi_dynamics`.
    dt : float
        Control period and prediction step [s].
    horizon : int
        Prediction steps ``H``.
    Q, R, Q_f : optional
        State weight (default identity), weight on ``u - u_goal`` (default
        ``1e-3 I``), terminal weight (default ``Q``).
    u_min, u_max : float or (nu,) array, optional
        Input bounds; default the model's.
    segments : int, optional
        Pieces of constant input over the horizon (slmpc's ``S``); default ``H``.
    substeps : int
        RK4 steps per ``dt`` in the prediction (default 1).
    eps : float
        OSQP's absolute and relative tolerances (default 1e-5).
    max_iter : int
        OSQP iteration limit per step (default 4000).
    fallback : str
        On a failed solve return ``"hold"`` (the last input, default) or
        ``"equilibrium"`` (the goal's input); the record says ``status="fallback"``.
    dynamics : callable, optional
        ``dynamics(x, u)`` on CasADi symbols (as :class:`~slmpc.peers.CasadiNMPC`).

    Attributes
    ----------
    records : list of StepRecord
        One per step: ``linearize_time`` is the rollout, the Jacobians and the QP's
        assembly; ``solve_time`` is OSQP's update and solve.
    last_result : SolveResult or None
        The last solve: ``u (S, nu)``, ``x_pred (H + 1, nx)`` (the LTV prediction).
    build_time : float
        Seconds spent building the functions and the QP's pattern (OSQP is set up at
        the first step, inside its solve time).
    """

    def __init__(self, model: Model, dt: float = 0.02, horizon: int = 25, Q=None, R=None, Q_f=None,
                 u_min=None, u_max=None, segments: int | None = None, substeps: int = 1, eps: float = 1e-5,
                 max_iter: int = 4000, fallback: str = "hold", dynamics=None):
        ca = import_casadi()
        if not isinstance(model, Model):
            raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
        if fallback not in FALLBACKS:
            raise unknown_option("fallback", fallback, FALLBACKS)
        t0 = time.perf_counter()
        self.model = model
        self.dt = positive_float(dt, "dt")
        self.horizon = H = positive_int(horizon, "horizon")
        self.segments = S = H if segments is None else positive_int(segments, "segments")
        if S > H:
            raise ParameterError(f"segments must be <= horizon ({H}), got {S}")
        nx, nu = model.nx, model.nu
        self.Q = weight_matrix(1.0 if Q is None else Q, "Q", nx, what="a state", definite="semi")
        self.R = weight_matrix(1e-3 if R is None else R, "R", nu, what="an input", definite="positive")
        self.Q_f = self.Q.copy() if Q_f is None else weight_matrix(Q_f, "Q_f", nx, what="a state", definite="semi")
        self.u_min, self.u_max = bounds_pair(model.u_min if u_min is None else u_min,
                                             model.u_max if u_max is None else u_max, nu)
        self.fallback = fallback
        self.eps = positive_float(eps, "eps")
        self.max_iter = positive_int(max_iter, "max_iter")
        f = casadi_dynamics(model, dynamics)
        _check_dynamics(f, model)

        # one RK4 step (substeps of it), its value and Jacobians mapped over the horizon
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        substeps = positive_int(substeps, "substeps")
        h, xe = self.dt / substeps, x
        for _ in range(substeps):
            k1 = f(xe, u)
            k2 = f(xe + 0.5 * h * k1, u)
            k3 = f(xe + 0.5 * h * k2, u)
            k4 = f(xe + h * k3, u)
            xe = xe + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        phi = ca.Function("phi", [x, u], [xe])
        self._rollout = phi.mapaccum(H)
        self._linearize = ca.Function("lin", [x, u], [xe, ca.jacobian(xe, x), ca.jacobian(xe, u)]).map(H)
        self._seg = segment_of_step(H, S)
        self._shift = shift_matrix(H, S)

        self._setup_qp()
        self.build_time = time.perf_counter() - t0
        self.records: list[StepRecord] = []
        self.last_result: SolveResult | None = None
        self._u_prev: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        self._z: np.ndarray | None = None

    def _setup_qp(self) -> None:
        """The QP in ``z = (x_0 .. x_H, U_0 .. U_{S-1})``: ``P`` and the pattern of ``A``
        are fixed, each step writes the Jacobians into ``A``; OSQP is set up at the first
        step, with that step's data (its scaling is computed from them)."""
        import scipy.sparse as sp

        nx, nu, H, S, seg = self.model.nx, self.model.nu, self.horizon, self.segments, self._seg
        nX = nx * (H + 1)
        counts = np.bincount(seg, minlength=S).astype(float)
        P = sp.block_diag([sp.kron(sp.identity(H), 2 * self.Q), 2 * self.Q_f,
                           sp.kron(sp.diags(counts), 2 * self.R)], format="csc")
        self._counts = counts
        rows, cols, self._n_lin = [], [], H * nx * (nx + nu)
        # the Jacobian entries first (their values change every step), in A_k, B_k order
        for k in range(H):
            r = nx + k * nx + np.repeat(np.arange(nx), nx)
            rows.append(r)
            cols.append(k * nx + np.tile(np.arange(nx), nx))
            rows.append(nx + k * nx + np.repeat(np.arange(nx), nu))
            cols.append(nX + seg[k] * nu + np.tile(np.arange(nu), nx))
        fixed_rows = [np.arange(nX), nX + np.arange(S * nu)]  # x_0 and x_{k+1}; U bounds
        fixed_cols = [np.arange(nX), nX + np.arange(S * nu)]
        rows, cols = np.concatenate(rows + fixed_rows), np.concatenate(cols + fixed_cols)
        n_rows = nX + S * nu
        # where each entry lands in A's CSC data (entries numbered 1.. survive conversion)
        order = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=(n_rows, nX + S * nu))
        self._perm = order.data.astype(np.int64) - 1
        self._A_values = np.ones(rows.size)
        self._pattern = order
        self._P = P
        self._l, self._u = np.zeros(n_rows), np.zeros(n_rows)
        self._l[nX:] = np.tile(np.maximum(self.u_min, -OSQP_INFTY), S)
        self._u[nX:] = np.tile(np.minimum(self.u_max, OSQP_INFTY), S)
        self._osqp = None
        self._nX = nX

    def _solve(self, q: np.ndarray):
        """Write this step's data into OSQP (set it up the first time) and solve."""
        import osqp
        import scipy.sparse as sp

        values = self._A_values[self._perm]
        if self._osqp is None:
            order = self._pattern
            A = sp.csc_matrix((values, order.indices, order.indptr), shape=order.shape)
            self._osqp = osqp.OSQP()
            self._osqp.setup(self._P, q, A, self._l, self._u, eps_abs=self.eps, eps_rel=self.eps,
                             max_iter=self.max_iter, polishing=False, warm_starting=True, verbose=False)
        else:
            self._osqp.update(q=q, l=self._l, u=self._u, Ax=values)
        if self._z is not None:
            self._osqp.warm_start(x=self._z)
        result = self._osqp.solve(raise_error=False)
        return result, result.info.status_val == osqp.SolverStatus.OSQP_SOLVED

    def reset(self) -> None:
        """Forget the plan, the applied input and the records."""
        self.records = []
        self.last_result = None
        self._u_prev = None
        self._plan = None
        self._z = None

    def _assemble(self, x: np.ndarray, x_goal: np.ndarray, u_goal: np.ndarray) -> np.ndarray:
        """Roll out, linearize along the rollout, write the QP's data; the linear term."""
        nx, nu, H, S = self.model.nx, self.model.nu, self.horizon, self.segments
        if self._plan is None:
            hold = u_goal if self._u_prev is None else self._u_prev
            plan = np.tile(hold, (S, 1))
        else:
            plan = self._shift @ self._plan
        ubar = plan[self._seg].T  # (nu, H)
        xbar = np.empty((nx, H))
        xbar[:, 0] = x
        with np.errstate(all="ignore"):
            xbar[:, 1:] = np.asarray(self._rollout(x, ubar), dtype=float)[:, :-1]
        if not np.all(np.isfinite(xbar)):
            xbar[:] = x[:, None]
        xn, Ja, Jb = (np.asarray(v, dtype=float) for v in self._linearize(xbar, ubar))
        A = Ja.reshape(nx, H, nx).transpose(1, 0, 2)  # (H, nx, nx): A_k
        B = Jb.reshape(nx, H, nu).transpose(1, 0, 2)
        c = xn.T - np.einsum("kij,jk->ki", A, xbar) - np.einsum("kij,jk->ki", B, ubar)
        lin = np.concatenate([(-A).reshape(H, -1), (-B).reshape(H, -1)], axis=1).ravel()
        self._A_values[: self._n_lin] = lin
        self._l[:nx] = self._u[:nx] = x
        self._l[nx:self._nX] = self._u[nx:self._nX] = c.ravel()
        q = np.concatenate([np.tile(-2 * self.Q @ x_goal, H), -2 * self.Q_f @ x_goal,
                            (-2 * self._counts[:, None] * (self.R @ u_goal)[None, :]).ravel()])
        return q

    def step(self, x, x_goal) -> np.ndarray:
        """The input to apply for the next ``dt``.

        Parameters
        ----------
        x : (nx,) array
            Measured state.
        x_goal : (nx,) array
            Goal state.

        Returns
        -------
        u : (nu,) array
            Finite and inside ``[u_min, u_max]``, always.
        """
        nx, nu, H, S = self.model.nx, self.model.nu, self.horizon, self.segments
        x = as_state(x, "x", nx)
        x_goal = as_array(x_goal, "x_goal", (nx,))
        t0 = time.perf_counter()
        u_goal = self.goal_input(x_goal)
        q = self._assemble(x, x_goal, u_goal)
        t1 = time.perf_counter()
        result, solved = self._solve(q)
        t2 = time.perf_counter()
        z = None if result.x is None else np.asarray(result.x, dtype=float)
        ok = solved and z is not None and bool(np.all(np.isfinite(z)))
        message = f"OSQP: {result.info.status} in {result.info.iter} iterations"
        if ok:
            Us = np.clip(z[self._nX:].reshape(S, nu), self.u_min, self.u_max)
            Xs = z[: self._nX].reshape(H + 1, nx)
            # the QP's objective without its constant: add it back for the plan's cost
            e, v = Xs - x_goal, Us - u_goal
            cost = float(np.einsum("ki,ij,kj->", e[:H], self.Q, e[:H]) + e[H] @ self.Q_f @ e[H]
                         + np.einsum("s,si,ij,sj->", self._counts, v, self.R, v))
            u, status, rec_status = Us[0], "solved", "solved"
            self._plan, self._z = Us, z
        else:
            Us, Xs, cost = np.full((S, nu), np.nan), None, float("nan")
            u, status, rec_status = self._fallback_input(u_goal), "solver_failed", "fallback"
            self._plan = self._z = None
            message += f"; fell back to {self.fallback!r}"
        self.last_result = SolveResult(Us, cost, status, message=message, iterations=int(result.info.iter),
                                       solve_time=t2 - t1, x_pred=Xs)
        self._u_prev = u
        self.records.append(StepRecord(len(self.records), u, rec_status, ok, message, cost=cost,
                                       linearize_time=t1 - t0, solve_time=t2 - t1,
                                       iterations=int(result.info.iter)))
        return u


__all__ = ["OsqpLTV"]
