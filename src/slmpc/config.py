"""TOML run configurations: parse, validate, build.

A config has the tables

- ``[robot]``: ``model`` (a builder or preset name of :mod:`slmpc.robots`) and that
  builder's parameters (``n``, ``m``, ``l``, ``lc``, ``inertia``, ``friction``, ...);
- ``[plant]`` (optional): parameter overrides for the true plant (model mismatch),
  plus ``engine`` (``"slmpc"``, the default RK4 plant, or ``"mujoco"``) and
  ``substeps``;
- ``[inner_pd]`` (optional): ``kp``, ``kd``, ``gravity_compensation``, ``q_min``,
  ``q_max``: the section-3.4 inner loop; the controller's input becomes ``q_cmd``;
- ``[controller]``: ``type = "mpc" | "pd"``; for ``mpc`` the :class:`slmpc.MPC`
  arguments (``linearization``, ``solver``, ``dt``, ``horizon``, ``segments``, ``Q``,
  ``R``, ``Q_f``, ``u_min``, ``u_max``, ``discretization``, ``integrator``,
  ``fallback``; joint limits ``limits = "soft" | "hard"`` with ``q_min``, ``q_max``,
  ``qd_max``, ``limit_weight``, the limits defaulting to the URDF's) and a solver table (``[controller.ga]`` with ``population``,
  ``generations``, ``parents``, ``mutation_rate``, ``mutation_scale``, ``seed``, ...);
  for ``pd`` ``kp``, ``kd`` (torque PD) or nothing with ``[inner_pd]`` (the inner loop
  alone), and ``dt``;
- ``[task]``: ``x0``, ``goal`` (joint angles or full states), ``duration``,
  ``tolerance``, ``time_limit`` (optional wall-clock seconds: the run ends there with
  its steps so far, status ``"time_limit"``);
- ``[plant] disturbance`` (N m per joint, constant) and ``[disturbance]`` (optional):
  an external joint torque on the plant: ``type = "constant" | "step" | "sinusoid"``,
  ``value``, ``time`` (the step's), ``frequency`` [Hz], ``offset``;
- ``[sensor]`` (optional): what the controller is given: ``measured = "position" |
  "state"``, ``noise`` (standard deviation), ``resolution`` (encoder counts per
  revolution), ``delay`` (steps), ``seed``;
- ``[estimator]`` (optional): offset-free MPC, ``type = "kalman" | "none"``,
  ``disturbance = "input" | "none"``, ``noise`` (default the sensor's),
  ``process_noise``, ``disturbance_rate``, ``d_max``, ``linearization``,
  ``gain = "kalman" | "steady"`` (:class:`slmpc.estimation.KalmanEstimator`; it measures what ``[sensor]`` measures,
  with its delay);
- ``[tune]``, ``[sweep]`` (optional): read by ``slmpc tune`` and ``slmpc sweep``
  (:mod:`slmpc.tuning`), ignored by a run.

Every unknown key is an error naming the closest valid key; every bad value is a
:class:`~slmpc.errors.ConfigError` naming its key.
"""

from __future__ import annotations

import inspect
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import robots
from ._validate import weight_matrix
from .controllers import MPC, PD, Setpoint
from .controllers.mpc import CONTROLLER_OPTIONS
from .problem import OCP
from .errors import ConfigError, SlmpcError, closest
from .models.base import Model
from .models.rigid import RigidArm
from .solvers import SOLVERS, solver_options

TABLES = {"robot", "plant", "inner_pd", "controller", "task", "sensor", "estimator", "disturbance", "reference"}
#: tables read by other commands (slmpc tune, slmpc sweep); a run ignores them
OTHER_TABLES = {"tune", "sweep"}
#: [controller] keys of an MPC: the problem's fields and the controller's own options,
#: read from their declarations so that a config can never drift from the API
MPC_KEYS = {"type", *(set(OCP.fields()) - {"model"}), *CONTROLLER_OPTIONS}
PD_KEYS = {"type", "kp", "kd", "dt", "gravity_compensation"}
TASK_KEYS = {"x0", "goal", "duration", "tolerance", "time_limit", "ee_goal", "frame"}
#: [reference] keys of each type (besides "type" and "after")
REFERENCE_TYPES = {"waypoints": {"times", "positions", "velocities", "interpolation"},
                   "sine": {"center", "amplitude", "frequency", "phase", "duration"},
                   "file": {"file", "interpolation"},
                   "circle": {"frame", "radius", "frequency", "plane", "keep_orientation", "duration", "rate"}}
REFERENCE_KEYS = {"type", "after", *(k for keys in REFERENCE_TYPES.values() for k in keys)}
INNER_PD_KEYS = {"kp", "kd", "gravity_compensation", "q_min", "q_max"}
PLANT_KEYS = {"engine", "substeps", "disturbance"}
#: [sensor]: what the controller is given (slmpc.simulation.Sensor)
SENSOR_KEYS = {"measured", "noise", "resolution", "delay", "seed"}
#: [estimator]: offset-free MPC (slmpc.estimation.KalmanEstimator); the sensor's
#: measured, noise and delay are the estimator's too unless set here
ESTIMATOR_KEYS = {"type", "disturbance", "noise", "process_noise", "disturbance_rate", "d_max", "linearization",
                  "gain"}
#: [disturbance]: a time-varying external joint torque on the plant
DISTURBANCE_KEYS = {"type", "value", "time", "frequency", "offset"}
ENGINES = ("slmpc", "mujoco")


@dataclass
class RunSpec:
    """A validated, built run: everything :func:`slmpc.simulate` needs."""

    model: Model
    plant_model: Model
    controller: object
    x0: np.ndarray
    goal: np.ndarray
    duration: float
    tolerance: float
    engine: str = "slmpc"
    substeps: int = 10
    raw: dict = field(default_factory=dict)
    time_limit: float | None = None
    sensor: object | None = None
    disturbance: object | None = None
    tracking_after: float = 0.0

    def make_plant(self):
        """The plant object for :func:`slmpc.simulate`."""
        if self.engine == "mujoco":
            try:
                from .plants.mujoco import mujoco_plant
            except ImportError as exc:
                raise ConfigError(
                    f"[plant] engine = 'mujoco' needs the robots extra (pip install '.[robots]'): {exc}"
                ) from None
            return mujoco_plant(self.plant_model, self.x0, substeps=self.substeps, disturbance=self.disturbance)
        if self.disturbance is not None:
            from .simulation import Plant

            return Plant(self.plant_model, self.x0, substeps=self.substeps, disturbance=self.disturbance)
        return self.plant_model


def load_toml(path) -> dict:
    """Read a TOML file; a syntax error is a :class:`ConfigError` with its line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {str(path)!r}: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"malformed TOML in {path.name}: {exc}") from None


def _check_keys(table: dict, allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(
                f"unknown key {key!r} in [{where}]{closest(key, allowed)}; valid keys: {', '.join(sorted(allowed))}"
            )


def _table(cfg: dict, name: str, required: bool = False) -> dict:
    value = cfg.get(name)
    if value is None:
        if required:
            raise ConfigError(f"missing table [{name}]")
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"[{name}] must be a table, got {type(value).__name__}")
    return dict(value)


def _builder(name) -> tuple[str, object]:
    if not isinstance(name, str):
        raise ConfigError(f"[robot] model must be a string, got {type(name).__name__}")
    table = {**robots.BUILDERS, **robots.PRESETS}
    if name not in table:
        raise ConfigError(f"unknown robot model {name!r}{closest(name, table)}; expected one of "
                          f"{', '.join(sorted(table))}")
    return name, table[name]


def _build_robot(spec: dict, where: str) -> Model:
    spec = dict(spec)
    if "model" not in spec:
        raise ConfigError(f"[{where}] needs a 'model' key naming the robot")
    name, builder = _builder(spec.pop("model"))
    params = inspect.signature(builder).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
        _check_keys(spec, set(params) | {"model"}, where)
    try:
        return builder(**spec)
    except SlmpcError as exc:
        raise ConfigError(f"[{where}] {exc}") from None
    except TypeError as exc:  # a missing required argument such as planar_chain's n
        raise ConfigError(f"[{where}] {exc}") from None


def _vector(value, key: str, model: Model) -> np.ndarray:
    """A state from a config: nx values, or the joint angles (:meth:`Model.goal_state`:
    at rest, with whatever else a joint's state holds at equilibrium)."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} must be a list of numbers, got {value!r}") from None
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{key} must be a flat list of finite numbers, got {value!r}")
    n = model.position_indices.size
    if arr.shape == (model.nx,):
        return arr
    if n < model.nx and arr.shape == (n,):
        return np.asarray(model.goal_state(arr), dtype=float)
    sizes = f"{model.nx} (full state)" + (f" or {n} (joint angles)" if n < model.nx else "")
    raise ConfigError(f"{key} has {arr.size} values, expected {sizes}")


def build(cfg: dict) -> RunSpec:
    """Validate a parsed config and build the run it describes."""
    if not isinstance(cfg, dict):
        raise ConfigError("a config must be a TOML table")
    _check_keys(cfg, TABLES | OTHER_TABLES, "top level")
    robot = _table(cfg, "robot", required=True)
    plant_tab = _table(cfg, "plant")
    inner = _table(cfg, "inner_pd")
    ctrl = _table(cfg, "controller", required=True)
    task = _table(cfg, "task", required=True)

    model = _build_robot(robot, "robot")
    engine = plant_tab.pop("engine", "slmpc")
    if engine not in ENGINES:
        raise ConfigError(f"[plant] engine must be one of {', '.join(ENGINES)}, got {engine!r}{closest(engine, ENGINES)}")
    substeps = plant_tab.pop("substeps", 10)
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ConfigError(f"[plant] substeps must be an integer >= 1, got {substeps!r}")
    disturbance = _disturbance(plant_tab.pop("disturbance", None), _table(cfg, "disturbance"), model)
    if plant_tab:
        plant_model = _build_robot({**robot, **plant_tab}, "plant")
    else:
        plant_model = model

    if inner:
        _check_keys(inner, INNER_PD_KEYS, "inner_pd")
        if not isinstance(model, RigidArm):
            raise ConfigError(f"[inner_pd] needs a torque-driven rigid robot, [robot] model is {model.name!r}")
        if "kp" not in inner or "kd" not in inner:
            raise ConfigError("[inner_pd] needs both kp and kd")
        try:
            model = robots.inner_pd(model, **inner)
            plant_model = robots.inner_pd(plant_model, **{**inner, "gravity_compensation":
                                                           inner.get("gravity_compensation", True) and model.arm})
        except SlmpcError as exc:
            raise ConfigError(f"[inner_pd] {exc}") from None

    _check_keys(task, TASK_KEYS, "task")
    for key in ("x0", "duration"):
        if key not in task:
            raise ConfigError(f"[task] needs {key!r}")
    x0 = _vector(task["x0"], "[task] x0", model)
    reference_tab = _table(cfg, "reference")
    goals = [k for k in ("goal", "ee_goal") if k in task] + (["[reference]"] if reference_tab else [])
    if len(goals) != 1:
        raise ConfigError("give exactly one of [task] goal (joint angles), [task] ee_goal (an end-effector position, "
                          f"with frame) or a [reference] table to track; got {goals or 'none'}")
    if "frame" in task and "ee_goal" not in task:
        raise ConfigError("[task] frame names the frame of ee_goal; without an ee_goal it has no use")
    if "goal" in task:
        goal = _vector(task["goal"], "[task] goal", model)
    elif "ee_goal" in task:
        goal = _ee_goal(task, model, x0)
    else:
        goal = _reference(reference_tab, model, x0)
    duration = _positive(task["duration"], "[task] duration")
    tolerance = _positive(task.get("tolerance", 0.05), "[task] tolerance")
    time_limit = _positive(task["time_limit"], "[task] time_limit") if "time_limit" in task else None

    controller = _build_controller(ctrl, model)
    sensor_tab, estimator_tab = _table(cfg, "sensor"), _table(cfg, "estimator")
    sensor = _sensor(sensor_tab, model) if sensor_tab else None
    if estimator_tab:
        _attach_estimator(controller, estimator_tab, sensor_tab, model)
    if sensor is not None and getattr(controller, "estimator", None) is None and sensor.measured != "state":
        raise ConfigError("[sensor] measured = 'position' needs an [estimator] (type = 'kalman'): the controller "
                          "without one needs the full state")
    after = _positive(reference_tab["after"], "[reference] after") if "after" in reference_tab else 0.0
    return RunSpec(model, plant_model, controller, x0, goal, duration, tolerance, engine, substeps, cfg,
                   time_limit=time_limit, sensor=sensor, disturbance=disturbance, tracking_after=after)


def _ee_goal(task: dict, model: Model, x0: np.ndarray) -> np.ndarray:
    """``[task] ee_goal`` (with ``frame``) as the joint goal state by inverse kinematics,
    starting from (and staying near) the angles of ``x0``."""
    if "frame" not in task:
        raise ConfigError("[task] ee_goal needs frame = \"...\" (the frame to place, e.g. \"panda_hand_tcp\")")
    from .errors import UnreachableGoalError
    from .kinematics import joint_goal

    try:
        q = joint_goal(model, task["ee_goal"], task["frame"], q_near=x0[model.position_indices])
    except UnreachableGoalError as exc:
        raise ConfigError(f"[task] ee_goal: {exc}") from None
    except SlmpcError as exc:
        raise ConfigError(f"[task] {exc}") from None
    return np.asarray(model.goal_state(q), dtype=float)


def _reference(table: dict, model: Model, x0: np.ndarray):
    """The ``[reference]`` table as a :class:`~slmpc.reference.Reference` (``type``
    ``"waypoints"``, ``"sine"``, ``"file"`` or ``"circle"``: a task-space circle of a
    URDF arm's frame, starting at ``x0``)."""
    from .reference import Reference

    table = dict(table)
    kind = table.pop("type", "waypoints")
    if kind not in REFERENCE_TYPES:
        raise ConfigError(f"[reference] type must be one of {', '.join(REFERENCE_TYPES)}, got {kind!r}"
                          f"{closest(str(kind), tuple(REFERENCE_TYPES))}")
    table.pop("after", None)  # read by the summary
    _check_keys(table, REFERENCE_TYPES[kind], "reference")
    try:
        if kind == "waypoints":
            for key in ("times", "positions"):
                if key not in table:
                    raise ConfigError(f"[reference] type = 'waypoints' needs {key!r}")
            return Reference(**table)
        if kind == "sine":
            return Reference.sine(**table)
        if kind == "file":
            if "file" not in table:
                raise ConfigError("[reference] type = 'file' needs file = \"path.csv\" (or .npz)")
            return Reference.load(table["file"], table.get("interpolation", "cubic"))
        from .kinematics import circle_reference

        for key in ("frame", "radius", "frequency", "duration"):
            if key not in table:
                raise ConfigError(f"[reference] type = 'circle' needs {key!r}")
        return circle_reference(model, q_start=x0[model.position_indices], **table)[0]
    except SlmpcError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"[reference] {exc}") from None


def _positive(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{key} must be a number > 0, got {value!r}")
    return float(value)


def _build_controller(ctrl: dict, model: Model):
    kind = ctrl.get("type", "mpc")
    if kind not in ("mpc", "pd"):
        raise ConfigError(f"[controller] type must be 'mpc' or 'pd', got {kind!r}{closest(str(kind), ('mpc', 'pd'))}")
    if kind == "pd":
        _check_keys(ctrl, PD_KEYS, "controller")
        dt = _positive(ctrl.get("dt", 0.01), "[controller] dt")
        try:
            if isinstance(model, RigidArm):
                if "kp" not in ctrl or "kd" not in ctrl:
                    raise ConfigError("[controller] type = 'pd' on a torque-driven robot needs kp and kd")
                return PD(model, ctrl["kp"], ctrl["kd"], dt=dt,
                          gravity_compensation=ctrl.get("gravity_compensation", True))
            if "kp" in ctrl or "kd" in ctrl:
                raise ConfigError("[controller] kp/kd are set by [inner_pd] when the robot has an inner PD; "
                                  "type = 'pd' then commands the goal to the inner loop alone")
            return Setpoint(model, dt=dt)
        except SlmpcError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"[controller] {exc}") from None

    solver = ctrl.get("solver", "ga")
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise ConfigError(f"[controller] solver must be one of {', '.join(sorted(SOLVERS))}, got {solver!r}"
                          f"{closest(str(solver), SOLVERS)}")
    solver_tables = {s for s in SOLVERS}
    _check_keys(ctrl, MPC_KEYS | solver_tables, "controller")
    options = {}
    for name in solver_tables:
        if name in ctrl:
            tab = ctrl.pop(name)
            if not isinstance(tab, dict):
                raise ConfigError(f"[controller.{name}] must be a table")
            if name == solver:
                _check_keys(tab, solver_options(solver) - {"rng"}, f"controller.{name}")
                options = tab
    ctrl.pop("type", None)
    if "time_budget" in options:
        raise ConfigError(f"[controller.{solver}] time_budget is the whole step's: set it in [controller]")
    if "time_budget" in ctrl and not SOLVERS[solver].capabilities.anytime:
        raise ConfigError(f"[controller] time_budget is not supported by solver {solver!r} (not an anytime solver)")
    for key, dim, definite in (("Q", model.nx, "semi"), ("R", model.nu, "positive"), ("Q_f", model.nx, "semi")):
        if key in ctrl:
            try:
                weight_matrix(ctrl[key], key, dim, what="a state" if key != "R" else "an input", definite=definite)
            except SlmpcError as exc:
                raise ConfigError(f"[controller] {exc}") from None
    try:
        return MPC(model, **ctrl, **options)
    except SlmpcError as exc:
        raise ConfigError(f"[controller] {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"[controller] {exc}") from None


def load(path) -> RunSpec:
    """Read, validate and build a config file (a ``[reference] file`` is relative to it)."""
    cfg = load_toml(path)
    ref = cfg.get("reference")
    if isinstance(ref, dict) and isinstance(ref.get("file"), str) and not Path(ref["file"]).is_absolute():
        ref["file"] = str(Path(path).resolve().parent / ref["file"])
    return build(cfg)


# ----------------------------------------------------------------------------------------
# the robot a lab has: disturbances, sensors, estimators
def _disturbance(constant, table: dict, model: Model):
    """The plant's external joint torque ``(t, x) -> (n,)`` from ``[plant] disturbance``
    (a constant per joint) and/or a ``[disturbance]`` table; ``None`` without either."""
    from .simulation import disturbance_profile

    n = model.position_indices.size
    parts = []
    if constant is not None:
        parts.append(_profile(disturbance_profile, "[plant] disturbance", kind="constant", value=constant, n=n))
    if table:
        _check_keys(table, DISTURBANCE_KEYS, "disturbance")
        kind = table.pop("type", "constant")
        parts.append(_profile(disturbance_profile, "[disturbance]", kind=kind, n=n, **table))
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    return lambda t, x: sum(part(t, x) for part in parts)


def _profile(builder, where: str, **kwargs):
    try:
        value = np.asarray(kwargs.get("value", 0.0), dtype=float)
        if value.ndim > 1 or (value.ndim == 1 and value.size != kwargs["n"]):
            raise ConfigError(f"{where} value must be a number or {kwargs['n']} numbers (N m per joint), "
                              f"got {kwargs.get('value')!r}")
        return builder(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{where} {exc}") from None
    except SlmpcError as exc:
        raise ConfigError(f"{where} {exc}") from None


def _sensor(table: dict, model: Model):
    from .simulation import Sensor

    _check_keys(table, SENSOR_KEYS, "sensor")
    try:
        return Sensor(model, **table)
    except SlmpcError as exc:
        raise ConfigError(f"[sensor] {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"[sensor] {exc}") from None


def _attach_estimator(controller, table: dict, sensor_tab: dict, model: Model) -> None:
    """Give the MPC the estimator of ``[estimator]`` (``type = "none"``: none)."""
    from .estimation import ESTIMATORS

    _check_keys(table, ESTIMATOR_KEYS, "estimator")
    table = dict(table)
    kind = table.pop("type", "kalman")
    if kind == "none":
        return
    if not isinstance(kind, str) or kind not in ESTIMATORS:
        raise ConfigError(f"[estimator] type must be one of none, {', '.join(ESTIMATORS)}, got {kind!r}"
                          f"{closest(str(kind), [*ESTIMATORS, 'none'])}")
    if not isinstance(controller, MPC):
        raise ConfigError("[estimator] needs [controller] type = 'mpc'")
    measured = sensor_tab.get("measured", "position")
    table.setdefault("noise", sensor_tab.get("noise", 1e-3) or 1e-3)
    try:
        controller.estimator = controller._estimator(ESTIMATORS[kind](model, controller.dt, measured=measured,
                                                                      delay=sensor_tab.get("delay", 0), **table))
    except SlmpcError as exc:
        raise ConfigError(f"[estimator] {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"[estimator] {exc}") from None
