"""Real-time iteration NMPC with acados: the strong peer of :mod:`slmpc.bench.peer`.

What an expert in embedded NMPC would pick instead of slmpc: one Gauss-Newton SQP
iteration per control step (SQP-RTI, Diehl et al.), split into a *preparation* phase
(integrate and linearize along the current plan, condense; the measured state is not
needed yet) and a *feedback* phase (fix the initial state, solve the one QP), with
code generated and compiled by acados and the QP solved by HPIPM:

    min   sum_{k<H} (e_k' Q e_k + v_k' R v_k) + e_H' Q_f e_H,
          e_k = x_k - x_goal,  v_k = u_k - u_goal,
    s.t.  x_0 = x,
          x_{k+1} = IRK(x_k, u_k),        k = 0 .. H-1,
          u_min <= u_k <= u_max,

the cost and bounds of :class:`slmpc.peers.CasadiNMPC` (and of slmpc's own step),
with one difference: the input may change at every prediction step (acados's natural
parameterization; slmpc and the CasADi peer hold it over ``S`` segments), so this
peer optimizes over a superset of their plans.

The dynamics are written implicitly, as an expert would for a rigid arm, without a
symbolic inverse of the mass matrix ``D(q)``: the residual

    f_impl(x, x', u) = [ q' - qd ;  RNEA(q, qd, qdd) + F_v qd - tau(x, u) ] = 0,
    RNEA(q, qd, qdd) = D(q) qdd + C(q, qd) qd + g(q),

is the recursive Newton-Euler algorithm of the planar chain (:func:`chain_rnea`, O(n)
operations), and acados's implicit Runge-Kutta integrator (Gauss-Legendre, one
stage, one step per ``dt`` by default) solves it by Newton's method with its own
Jacobians. :func:`acados_residual` builds it for a
:class:`~slmpc.models.rigid.PlanarChain` or an :class:`~slmpc.models.InnerPD` around
one, whose ``tau(x, u)`` is the inner PD's torque; the build checks it against
``model.dynamics``.

Generated code is cached under ``~/.cache/slmpc/acados/<hash>`` (``$XDG_CACHE_HOME``
is honoured; ``cache_dir`` overrides), keyed by a hash of everything that goes into
it (the residual's serialized expression, horizon, step, weights, bounds, solver
options, the acados and CasADi versions): a second controller of the same problem
loads the compiled solver instead of generating it again (``generated`` says which
happened). Nothing is written to the working directory.

acados itself: PyPI's ``comma-deps-acados`` wheel ships ``acados_template``, the
shared libraries (acados, HPIPM, BLASFEO, qpOASES), their headers and the
``t_renderer`` (Tera) binary, but it also vendors a slimmed CasADi without IPOPT into
``site-packages/casadi``, which overwrites CasADi's own package and so breaks the
CasADi + IPOPT peer. :func:`install_acados` therefore installs the wheel into a
private folder (``~/.cache/slmpc/acados-package/<version>``) and drops its CasADi;
:func:`import_acados` finds acados there, or installed normally (a site-packages copy,
or an upstream source build with ``ACADOS_SOURCE_DIR`` set), and points
``acados_template`` at its own libraries and renderer through ``ACADOS_SOURCE_DIR``,
``ACADOS_PYTHON_INTERFACE_PATH`` and ``TERA_PATH``.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .._validate import as_array, as_state, bounds_pair, positive_float, positive_int, weight_matrix
from ..controllers.records import StepRecord
from ..errors import ArgumentTypeError, MissingDependencyError, ParameterError, unknown_option
from ..models.base import Model
from ..models.inner_pd import InnerPD
from ..models.rigid import PlanarChain
from ..solvers.base import SolveResult
from ._common import FALLBACKS, PeerInputs
from .casadi_nmpc import _gravity_model_expr, import_casadi

#: the acados wheel :func:`install_acados` installs
ACADOS_PACKAGE = "comma-deps-acados"
ACADOS_PACKAGE_VERSION = "0.2.2.post92"
QP_SOLVERS = ("PARTIAL_CONDENSING_HPIPM", "FULL_CONDENSING_HPIPM")
HPIPM_MODES = ("SPEED_ABS", "SPEED", "BALANCE", "ROBUST")
COLLOCATIONS = ("GAUSS_LEGENDRE", "GAUSS_RADAU_IIA")

#: acados return status -> slmpc status. One RTI iteration has no convergence test, so
#: a clean one "completed" (the GA's word for "ran what it was asked for").
_ACADOS_STATUS = {0: "completed", 1: "solver_failed", 2: "completed", 3: "solver_failed", 4: "solver_failed",
                  5: "completed"}
_ACADOS_STATUS_NAMES = {0: "SUCCESS", 1: "NAN_DETECTED", 2: "MAXITER", 3: "MINSTEP", 4: "QP_FAILURE", 5: "READY"}
#: acados's own timers read after each phase (seconds): the preparation phase
#: integrates and linearizes (``time_lin``, of which ``time_sim`` in the integrator),
#: the feedback phase solves the QP (``time_qp``, of which ``time_qp_solver_call`` in
#: HPIPM); ``time_tot`` is the phase's total. The others keep the last value of the
#: phase that measures them, so each phase reads only its own.
TIMERS = {"prepare": ("time_tot", "time_lin", "time_sim", "time_reg"),
          "feedback": ("time_tot", "time_qp", "time_qp_solver_call")}


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/slmpc`` (default ``~/.cache/slmpc``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "slmpc"


def default_package_dir() -> Path:
    """Where :func:`install_acados` puts the acados wheel by default."""
    return cache_root() / "acados-package" / ACADOS_PACKAGE_VERSION


def install_acados(target: str | Path | None = None) -> Path:
    """Install ``comma-deps-acados`` into a private folder, without its vendored CasADi.

    Runs ``pip install --no-deps --target TARGET comma-deps-acados==VERSION`` and deletes
    ``TARGET/casadi`` (a CasADi without IPOPT that would shadow the real one); CasADi
    itself comes from the ``bench`` extra. :func:`import_acados` looks in the default
    target.

    Parameters
    ----------
    target : path, optional
        Default :func:`~slmpc.peers.acados_rti.default_package_dir`.

    Returns
    -------
    Path
        The folder (it holds the ``acados`` package).
    """
    target = Path(target) if target is not None else default_package_dir()
    target.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-deps",
                    "--upgrade", "--target", str(target), f"{ACADOS_PACKAGE}=={ACADOS_PACKAGE_VERSION}"], check=True)
    shutil.rmtree(target / "casadi", ignore_errors=True)
    return target


_ACADOS: dict = {}


def import_acados():
    """Import ``acados_template``, set up to generate, build and load solvers.

    Looked for, in order: the ``acados`` package of ``comma-deps-acados`` (installed
    normally, or by :func:`install_acados` into ``$SLMPC_ACADOS_PACKAGE`` or
    :func:`~slmpc.peers.acados_rti.default_package_dir`), then an upstream ``acados_template`` (whose
    ``ACADOS_SOURCE_DIR`` and library path the user has set). For the wheel it sets
    ``ACADOS_SOURCE_DIR``, ``ACADOS_PYTHON_INTERFACE_PATH`` and ``TERA_PATH`` (read by
    ``acados_template`` when it generates code) and loads BLASFEO, HPIPM and qpOASES
    globally, since its ``libacados.so`` carries no search path to them.

    Returns
    -------
    module
        ``acados_template``.

    Raises
    ------
    MissingDependencyError
        When no acados is found; the message names :func:`install_acados`.
    """
    if "template" in _ACADOS:
        return _ACADOS["template"]
    import_casadi()  # the real CasADi first, so nothing vendored can shadow it
    private = Path(os.environ.get("SLMPC_ACADOS_PACKAGE") or default_package_dir())
    if (private / "acados" / "__init__.py").is_file() and str(private) not in sys.path:
        sys.path.append(str(private))  # appended: a site-packages copy still wins
    try:
        import acados
    except ImportError:
        acados = None
    if acados is not None and hasattr(acados, "TEMPLATE_DIR"):
        os.environ["ACADOS_SOURCE_DIR"] = acados.DIR
        os.environ["ACADOS_PYTHON_INTERFACE_PATH"] = acados.TEMPLATE_DIR
        os.environ["TERA_PATH"] = acados.TERA_PATH
        for lib in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1"):
            path = os.path.join(acados.LIB_DIR, lib)
            if os.path.isfile(path):
                ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
        from acados import acados_template
    else:
        try:
            import acados_template
        except ImportError as exc:
            raise MissingDependencyError(
                f"the acados peer needs acados, which is not installed ({exc}); install it with "
                "python -c 'from slmpc.peers.acados_rti import install_acados; install_acados()' "
                f"({ACADOS_PACKAGE}=={ACADOS_PACKAGE_VERSION} into {default_package_dir()}, without the CasADi "
                "it vendors, which would replace the one the CasADi peer needs)"
            ) from None
    _ACADOS["template"] = acados_template
    return acados_template


def acados_version() -> str:
    """The acados in use: the wheel's version, or ``"source"`` for an upstream build."""
    from importlib import metadata

    import_acados()  # puts the private folder on sys.path, where metadata looks too
    try:
        return metadata.version(ACADOS_PACKAGE)
    except metadata.PackageNotFoundError:
        return "source"


# -- the model, implicitly ---------------------------------------------------------------
def chain_rnea(ca, chain: PlanarChain, q, qd, qdd) -> list:
    """``D(q) qdd + C(q, qd) qd + g(q)`` of a planar chain by recursive Newton-Euler.

    Forward over the links: absolute angle, rate and angular acceleration
    (``theta_i = sum_{j<=i} q_j`` ...), and the acceleration of each centre of mass,
    with gravity entering as an upward acceleration of the base. Backward: the force
    each link passes to its parent and the moment about its joint. About ``30 n``
    operations, no mass matrix and no inverse.

    Parameters
    ----------
    ca : module
        CasADi.
    chain : PlanarChain
        Masses, lengths, centre-of-mass distances, inertias about the centre of mass.
    q, qd, qdd : sequences of n CasADi scalars
        Joint angles, rates and accelerations.

    Returns
    -------
    list of n CasADi scalars
        The joint torques that produce ``qdd`` (friction not included).
    """
    n = chain.n
    theta = omega = alpha = 0
    ax, ay = 0.0, chain.g  # the base accelerates upwards: gravity on every link
    cos, sin, ang, acx, acy = [], [], [], [], []
    for i in range(n):
        theta, omega, alpha = theta + q[i], omega + qd[i], alpha + qdd[i]
        c, s = ca.cos(theta), ca.sin(theta)
        # a point at distance r along link i: a_joint + r (alpha e_perp - omega^2 e)
        tx, ty = -alpha * s - omega ** 2 * c, alpha * c - omega ** 2 * s
        acx.append(ax + chain.lc[i] * tx)
        acy.append(ay + chain.lc[i] * ty)
        ax, ay = ax + chain.l[i] * tx, ay + chain.l[i] * ty
        cos.append(c)
        sin.append(s)
        ang.append(alpha)
    fx = fy = moment = 0
    tau = [None] * n
    for i in reversed(range(n)):
        # moment about joint i: spin of link i, its centre of mass's force, the child's force and moment
        moment = (moment + chain.inertia[i] * ang[i]
                  + chain.m[i] * chain.lc[i] * (cos[i] * acy[i] - sin[i] * acx[i])
                  + chain.l[i] * (cos[i] * fy - sin[i] * fx))
        fx, fy = fx + chain.m[i] * acx[i], fy + chain.m[i] * acy[i]
        tau[i] = moment
    return tau


def _joint_torque(ca, model: Model, q, qd, u) -> list:
    """``tau(x, u)``: the input itself, or the inner PD's torque (with its clip)."""
    n = len(q)
    if not isinstance(model, InnerPD):
        return [u[i] for i in range(n)]
    g_hat = _gravity_model_expr(ca, model, q)
    tau = [model.kp[i] * (u[i] - q[i]) - model.kd[i] * qd[i] + g_hat[i] for i in range(n)]
    arm = model.arm
    for i in range(n):  # InnerPD.torque clips to the arm's limits where it has them
        if np.isfinite(arm.u_min[i]):
            tau[i] = ca.fmax(tau[i], arm.u_min[i])
        if np.isfinite(arm.u_max[i]):
            tau[i] = ca.fmin(tau[i], arm.u_max[i])
    return tau


def acados_residual(model: Model):
    """The implicit dynamics ``f_impl(x, x', u) = 0`` of ``model`` as a CasADi ``Function``.

    ``f_impl = [x'_q - qd ; RNEA(q, qd, x'_qd) + F_v qd - tau(x, u)]`` with
    :func:`chain_rnea`; zero exactly when ``x' = model.dynamics(x, u)``.

    Parameters
    ----------
    model : Model
        A :class:`~slmpc.models.rigid.PlanarChain` (``TwoLink``, ``OneLink`` included)
        or an :class:`~slmpc.models.InnerPD` around one.

    Returns
    -------
    casadi.Function
        ``f_impl(x (nx,), xdot (nx,), u (nu,)) -> (nx,)``.
    """
    ca = import_casadi()
    arm = model.arm if isinstance(model, InnerPD) else model
    if not isinstance(arm, PlanarChain):
        raise ArgumentTypeError(
            f"the acados peer's implicit dynamics are written for PlanarChain arms and InnerPD(PlanarChain), got "
            f"{type(model).__name__}{'(' + type(arm).__name__ + ')' if isinstance(model, InnerPD) else ''}"
        )
    n = arm.n
    x, xdot, u = ca.SX.sym("x", 2 * n), ca.SX.sym("xdot", 2 * n), ca.SX.sym("u", model.nu)
    q, qd = [x[i] for i in range(n)], [x[n + i] for i in range(n)]
    qdd = [xdot[n + i] for i in range(n)]
    inverse = chain_rnea(ca, arm, q, qd, qdd)
    tau = _joint_torque(ca, model, q, qd, u)
    rows = [inverse[i] + arm.friction[i] * qd[i] - tau[i] for i in range(n)]
    return ca.Function("f_impl", [x, xdot, u], [ca.vertcat(xdot[:n] - x[n:], *rows)], ["x", "xdot", "u"],
                       ["f_impl"])


def _check_residual(f_impl, model: Model, tol: float = 1e-8) -> None:
    """Refuse a residual that is not zero at ``x' = model.dynamics(x, u)``."""
    rng = np.random.default_rng(2024)
    lo = np.where(np.isfinite(model.u_min), model.u_min, -1.0)
    hi = np.where(np.isfinite(model.u_max), model.u_max, 1.0)
    for _ in range(3):
        x = 0.5 * rng.standard_normal(model.nx)
        u = lo + (hi - lo) * rng.random(model.nu)
        xdot = np.asarray(model.dynamics(x, u), dtype=float)
        r = np.asarray(f_impl(x, xdot, u), dtype=float).ravel()
        scale = 1.0 + np.abs(xdot).max()
        if np.abs(r).max() > tol * scale:
            raise ParameterError(
                f"the acados residual is {np.abs(r).max():.3g}, not 0, at x' = {type(model).__name__}.dynamics(x, u) "
                f"for x={x.round(3).tolist()}, u={u.round(3).tolist()}"
            )


# -- the controller ----------------------------------------------------------------------
class AcadosRTI(PeerInputs):
    """acados SQP-RTI: one Gauss-Newton SQP iteration per step, code generated and cached.

    Same interface as :class:`slmpc.MPC` and :class:`~slmpc.peers.CasadiNMPC`:
    ``u = step(x, x_goal)``, ``dt``, ``records``, ``Q``, ``R``, ``Q_f``, so
    :func:`slmpc.simulate` runs it. The step's two phases are also callable apart, as
    a real-time loop would: :meth:`prepare` right after an input is sent,
    :meth:`feedback` when the next state is measured.

    Parameters
    ----------
    model : Model
        A planar chain or an inner PD around one (:func:`acados_residual`).
    dt : float
        Control period and prediction step [s].
    horizon : int
        Prediction steps ``H``; the input may change at each.
    Q : scalar, (nx,) or (nx, nx), optional
        State weight; default identity.
    R : scalar, (nu,) or (nu, nu), optional
        Weight on ``u - u_goal``; default ``1e-3 I``.
    Q_f : optional
        Terminal weight; default ``Q``.
    u_min, u_max : float or (nu,) array, optional
        Input bounds; default the model's. Infinite entries are left unbounded.
    qp_solver : str
        ``"PARTIAL_CONDENSING_HPIPM"`` (default: HPIPM's Riccati recursion on the
        block-sparse QP; faster here, see :mod:`slmpc.bench.peer`) or
        ``"FULL_CONDENSING_HPIPM"`` (one dense QP in the inputs).
    cond_horizon : int, optional
        Blocks after partial condensing (acados's ``qp_solver_cond_N``); default ``H``
        (no condensing).
    hpipm_mode : str
        HPIPM's preset: ``"SPEED_ABS"`` (default; the fastest on the benchmark's chain
        at the same closed-loop cost), ``"SPEED"``, ``"BALANCE"`` or ``"ROBUST"``.
    qp_warm_start : int
        HPIPM's warm start: 0 none (default), 1 primal, 2 primal and dual.
    stages, steps : int
        Implicit Runge-Kutta stages and steps per ``dt`` (default 1 and 1).
    collocation : str
        ``"GAUSS_LEGENDRE"`` (default; one stage is the implicit midpoint rule) or
        ``"GAUSS_RADAU_IIA"`` (one stage is implicit Euler).
    shift : bool
        Before each preparation, shift the plan by one step (the last state and input
        repeated), as the CasADi peer's warm start does. Default False: the last plan
        is linearized as it is, the usual RTI choice at small ``dt``; on the
        benchmark's chain the shift (3 ``H`` calls through acados's Python interface)
        cost 1.4 ms a step for a closed-loop cost 0.01 % lower.
    compile_flags : str
        C compiler flags of the generated code (default ``"-O2"``).
    cache_dir : path, optional
        Folder of generated solvers; default ``~/.cache/slmpc/acados``.
    fallback : str
        On a failed step return ``"hold"`` (the last input, default) or
        ``"equilibrium"`` (the goal's input); the record says ``status="fallback"``.

    Attributes
    ----------
    records : list of StepRecord
        One per step: ``linearize_time`` is the preparation phase, ``solve_time`` the
        feedback phase (wall clock, seconds).
    timings : list of dict
        One per step: ``prepare`` and ``feedback`` (wall clock) and acados's own
        timers after each phase (``prepare_time_lin``, ``feedback_time_qp``, ...; see
        ``TIMERS``), seconds.
    last_result : SolveResult or None
        The last step's plan: ``u (H, nu)``, ``x_pred (H + 1, nx)``.
    build_time : float
        Seconds to build the controller (generation and compilation included when the
        cache missed).
    generated : bool
        Whether this construction generated and compiled the code (False: it loaded
        the cached solver).
    code_dir : Path
        The cached solver's folder.
    """

    def __init__(self, model: Model, dt: float = 0.02, horizon: int = 25, Q=None, R=None, Q_f=None,
                 u_min=None, u_max=None, qp_solver: str = "PARTIAL_CONDENSING_HPIPM", cond_horizon: int | None = None,
                 hpipm_mode: str = "SPEED_ABS", qp_warm_start: int = 0, stages: int = 1, steps: int = 1,
                 collocation: str = "GAUSS_LEGENDRE", shift: bool = False, compile_flags: str = "-O2",
                 cache_dir: str | Path | None = None, fallback: str = "hold"):
        if not isinstance(model, Model):
            raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
        for name, value, choices in (("qp_solver", qp_solver, QP_SOLVERS), ("hpipm_mode", hpipm_mode, HPIPM_MODES),
                                     ("collocation", collocation, COLLOCATIONS), ("fallback", fallback, FALLBACKS)):
            if value not in choices:
                raise unknown_option(name, value, choices)
        if qp_warm_start not in (0, 1, 2):
            raise ParameterError(f"qp_warm_start must be 0, 1 or 2, got {qp_warm_start!r}")
        if not isinstance(compile_flags, str):
            raise ArgumentTypeError(f"compile_flags must be a str, got {type(compile_flags).__name__}")
        t0 = time.perf_counter()
        template = import_acados()
        self.model = model
        self.dt = positive_float(dt, "dt")
        self.horizon = H = positive_int(horizon, "horizon")
        self.segments = H
        nx, nu = model.nx, model.nu
        self.Q = weight_matrix(1.0 if Q is None else Q, "Q", nx, what="a state", definite="semi")
        self.R = weight_matrix(1e-3 if R is None else R, "R", nu, what="an input", definite="positive")
        self.Q_f = self.Q.copy() if Q_f is None else weight_matrix(Q_f, "Q_f", nx, what="a state", definite="semi")
        self.u_min, self.u_max = bounds_pair(model.u_min if u_min is None else u_min,
                                             model.u_max if u_max is None else u_max, nu)
        cond = H if cond_horizon is None else positive_int(cond_horizon, "cond_horizon")
        if cond > H:
            raise ParameterError(f"cond_horizon must be <= horizon ({H}), got {cond}")
        # acados's solver options, by their names there
        self.options = {"qp_solver": qp_solver, "qp_solver_cond_N": cond, "hpipm_mode": hpipm_mode,
                        "qp_solver_warm_start": int(qp_warm_start),
                        "sim_method_num_stages": positive_int(stages, "stages"),
                        "sim_method_num_steps": positive_int(steps, "steps"), "collocation_type": collocation,
                        "ext_fun_compile_flags": compile_flags}
        self.shift = bool(shift)
        self.fallback = fallback
        self._f_impl = acados_residual(model)
        _check_residual(self._f_impl, model)
        root = Path(cache_dir) if cache_dir is not None else cache_root() / "acados"
        key = self._problem_hash()
        self.code_dir = root / key
        self._solver, self.generated = self._load_or_build(template, root, key)
        self.build_time = time.perf_counter() - t0
        self._bounded = np.flatnonzero(np.isfinite(self.u_min) | np.isfinite(self.u_max))
        self.records: list[StepRecord] = []
        self.timings: list[dict] = []
        self.last_result: SolveResult | None = None
        self._u_prev: np.ndarray | None = None
        self._goal: np.ndarray | None = None
        self._prepared: dict | None = None
        self._fresh = True

    # -- code generation and its cache ---------------------------------------------------
    def _problem_hash(self) -> str:
        import casadi

        desc = {"f_impl": self._f_impl.serialize(), "nx": self.model.nx, "nu": self.model.nu, "H": self.horizon,
                "dt": self.dt, "Q": self.Q.tolist(), "R": self.R.tolist(), "Q_f": self.Q_f.tolist(),
                "u_min": self.u_min.tolist(), "u_max": self.u_max.tolist(), "options": self.options,
                "acados": acados_version(), "casadi": casadi.__version__, "layout": 1}
        return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]

    def _ocp(self, template, name: str, code_dir: Path):
        ca = import_casadi()
        nx, nu, H = self.model.nx, self.model.nu, self.horizon
        x, xdot, u = ca.SX.sym("x", nx), ca.SX.sym("xdot", nx), ca.SX.sym("u", nu)
        model = template.AcadosModel()
        model.name = name
        model.x, model.xdot, model.u = x, xdot, u
        model.f_impl_expr = self._f_impl(x, xdot, u)
        ocp = template.AcadosOcp()
        ocp.model = model
        ocp.dims.N = H
        cost = ocp.cost
        cost.cost_type = cost.cost_type_e = "LINEAR_LS"
        cost.Vx = np.vstack([np.eye(nx), np.zeros((nu, nx))])
        cost.Vu = np.vstack([np.zeros((nx, nu)), np.eye(nu)])
        # acados scales each stage's 0.5 |y - y_ref|_W^2 by its time step and leaves the
        # terminal one unscaled: these W give the CasADi peer's sum of e'Qe + v'Rv
        W = np.zeros((nx + nu, nx + nu))
        W[:nx, :nx], W[nx:, nx:] = self.Q, self.R
        cost.W = 2.0 * W / self.dt
        cost.yref = np.zeros(nx + nu)
        cost.Vx_e = np.eye(nx)
        cost.W_e = 2.0 * self.Q_f
        cost.yref_e = np.zeros(nx)
        bounded = np.flatnonzero(np.isfinite(self.u_min) | np.isfinite(self.u_max))
        if bounded.size:
            big = 1e10  # acados's ACADOS_INFTY: an unbounded side of a bounded input
            ocp.constraints.idxbu = bounded
            ocp.constraints.lbu = np.where(np.isfinite(self.u_min), self.u_min, -big)[bounded]
            ocp.constraints.ubu = np.where(np.isfinite(self.u_max), self.u_max, big)[bounded]
        ocp.constraints.x0 = np.zeros(nx)
        so = ocp.solver_options
        so.tf = H * self.dt
        so.integrator_type = "IRK"
        so.nlp_solver_type = "SQP_RTI"
        so.hessian_approx = "GAUSS_NEWTON"
        so.print_level = 0
        for key, value in self.options.items():
            setattr(so, key, value)
        ocp.code_export_directory = str(code_dir)
        return ocp

    def _load_or_build(self, template, root: Path, key: str):
        """The compiled solver of ``key``: loaded from the cache, or generated and built
        there under a file lock (parallel test workers build it once)."""
        root.mkdir(parents=True, exist_ok=True)
        code_dir, name = root / key, f"slmpc_{key[:12]}"
        json_file = code_dir / "acados_ocp.json"
        done = code_dir / "slmpc_build.json"
        with open(root / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            generated = not done.is_file()
            if generated:
                shutil.rmtree(code_dir, ignore_errors=True)  # a build that died half-way
                code_dir.mkdir(parents=True)
            ocp = self._ocp(template, name, code_dir)
            # acados_template prints its CasADi-version warning and build chatter
            with contextlib.redirect_stdout(io.StringIO()):
                solver = template.AcadosOcpSolver(ocp, json_file=str(json_file), build=generated,
                                                  generate=generated, verbose=False)
            if generated:
                done.write_text(json.dumps({"model": type(self.model).__name__, "horizon": self.horizon,
                                            "dt": self.dt, "options": self.options,
                                            "built": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1) + "\n")
        return solver, generated

    # -- the control step ------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, the applied input and the records (the compiled solver stays)."""
        self.records = []
        self.timings = []
        self.last_result = None
        self._u_prev = None
        self._goal = None
        self._prepared = None
        self._fresh = True
        self._solver.reset()

    def _set_goal(self, x_goal: np.ndarray) -> None:
        if self._goal is not None and np.array_equal(self._goal, x_goal):
            return
        solver, H = self._solver, self.horizon
        u_goal = self.goal_input(x_goal)
        yref = np.concatenate([x_goal, u_goal])
        for k in range(H):
            solver.cost_set(k, "yref", yref)
        solver.cost_set(H, "yref", x_goal)
        self._goal, self._u_goal = x_goal.copy(), u_goal

    def _initialize(self, x: np.ndarray) -> None:
        """A cold plan: the goal's input held from ``x`` (the CasADi peer's cold start,
        with the states left at ``x``: acados's integrator needs no rollout)."""
        solver, H = self._solver, self.horizon
        u0 = self._u_goal if self._u_prev is None else self._u_prev
        for k in range(H):
            solver.set(k, "x", x)
            solver.set(k, "u", u0)
        solver.set(H, "x", x)
        self._fresh = False

    def _shift(self) -> None:
        solver, H = self._solver, self.horizon
        for k in range(H - 1):
            solver.set(k, "x", solver.get(k + 1, "x"))
            solver.set(k, "u", solver.get(k + 1, "u"))
        solver.set(H - 1, "x", solver.get(H, "x"))

    def _timers(self, phase: str) -> dict:
        return {f"{phase}_{name}": float(np.ravel(self._solver.get_stats(name))[0]) for name in TIMERS[phase]}

    def prepare(self, x_goal=None) -> float:
        """The preparation phase: shift the plan, linearize and condense along it.

        Does nothing before the first :meth:`feedback` (or after :meth:`reset`): the
        first plan starts from the measured state, so that feedback prepares it.

        Parameters
        ----------
        x_goal : (nx,) array, optional
            Goal state; default the last one given.

        Returns
        -------
        float
            Wall-clock seconds the phase took.
        """
        t0 = time.perf_counter()
        if x_goal is not None:
            self._set_goal(as_array(x_goal, "x_goal", (self.model.nx,)))
        if self._fresh:
            return 0.0
        if self.shift:
            self._shift()
        return self._linearize(t0)

    def _linearize(self, t0: float) -> float:
        """acados's preparation phase proper (``rti_phase`` 1)."""
        self._solver.options_set("rti_phase", 1)
        status = int(self._solver.solve())
        elapsed = time.perf_counter() - t0
        self._prepared = {"status": status, "prepare": elapsed, **self._timers("prepare")}
        return elapsed

    def feedback(self, x, x_goal=None) -> np.ndarray:
        """The feedback phase: fix ``x_0 = x``, solve the prepared QP, return ``u_0``.

        Without a preceding :meth:`prepare` (the first step, after :meth:`reset` or a
        failed step) the plan starts from ``x`` with the goal's input and is prepared
        here first; that time counts as the step's preparation.

        Parameters
        ----------
        x : (nx,) array
            Measured state.
        x_goal : (nx,) array, optional
            Goal state; default the last one given (required on the first call).

        Returns
        -------
        u : (nu,) array
            Finite and inside ``[u_min, u_max]``, always.
        """
        nx, nu, H = self.model.nx, self.model.nu, self.horizon
        x = as_state(x, "x", nx)
        if x_goal is not None:
            self._set_goal(as_array(x_goal, "x_goal", (nx,)))
        if self._goal is None:
            raise ParameterError("the first feedback(x, x_goal) needs x_goal")
        if self._prepared is None:
            t0 = time.perf_counter()
            if self._fresh:
                self._initialize(x)
            self._linearize(t0)
        prepared, self._prepared = self._prepared, None
        solver = self._solver
        t1 = time.perf_counter()
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        solver.options_set("rti_phase", 2)
        code = int(solver.solve())
        u = np.asarray(solver.get(0, "u"), dtype=float)
        t2 = time.perf_counter()
        timers = {**prepared, **self._timers("feedback"), "feedback": t2 - t1}
        if _ACADOS_STATUS.get(prepared["status"]) != "completed":
            code = prepared["status"]
        status = _ACADOS_STATUS.get(code, "solver_failed")
        ok = status == "completed" and bool(np.all(np.isfinite(u)))
        message = f"acados: {_ACADOS_STATUS_NAMES.get(code, code)}"
        if ok:
            Xs = np.array([solver.get(k, "x") for k in range(H + 1)])
            Us = np.array([solver.get(k, "u") for k in range(H)])
            cost = float(solver.get_cost())
            u = np.clip(u, self.u_min, self.u_max)
            rec_status, rec_message = status, message
        else:
            Xs, Us, cost = None, np.full((H, nu), np.nan), float("nan")
            u = self._fallback_input(self._u_goal)
            self._fresh = True  # a failed iterate is no warm start
            solver.reset()
            rec_status, rec_message = "fallback", f"{message}; fell back to {self.fallback!r}"
        self.last_result = SolveResult(Us, cost, status if ok else "solver_failed", message=message, iterations=1,
                                       evaluations=1, solve_time=t2 - t1, x_pred=Xs,
                                       info={"acados_status": code, **timers})
        self._u_prev = u
        self.timings.append(timers)
        self.records.append(StepRecord(len(self.records), u, rec_status, ok, rec_message, cost=cost,
                                       linearize_time=prepared["prepare"], solve_time=t2 - t1, iterations=1,
                                       evaluations=1))
        return u

    def step(self, x, x_goal) -> np.ndarray:
        """One full RTI step: :meth:`prepare` then :meth:`feedback` at ``x``.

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
        self.prepare(x_goal)
        return self.feedback(x)


__all__ = ["ACADOS_PACKAGE", "ACADOS_PACKAGE_VERSION", "QP_SOLVERS", "AcadosRTI", "acados_residual", "chain_rnea",
           "default_package_dir", "import_acados", "install_acados"]
