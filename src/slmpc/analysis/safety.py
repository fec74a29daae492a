"""The thesis's safety claim, measured: what each controller does when the arm hits something.

Chapter 1 and sections 3.2-3.4 motivate the method by safety: high PD gains make a
robot "move through any obstacles with great force", while weak joint springs whose
other end MPC pulls (section 3.4), and soft inflatable arms, should move as fast yet
stay gentle in an unplanned collision. Here each controller drives a reach in MuJoCo,
first in free space, then with an obstacle across the path that the controller's
model knows nothing about (:mod:`slmpc.plants.scenes`):

- a rigid **block**, and a compliant **body**: the effective mass and stiffness of
  ISO/TS 15066 Annex A's lower arm and wrist (2 kg, 40 N/mm) on a spring-damper
  (damping ratio 0.3, a choice: the standard's body model has no damper);
- on the two-link arm of section 2.1, the Panda (Pinocchio model, MuJoCo's import
  of the same URDF) and the King-Louie-like soft arm.

Controllers (rigid arms): the **high-gain PD** of section 3.2, the **low-gain PD
alone**, **low-gain PD + MPC** (Fixed State, Coupled Torque, Taylor: MPC chooses the
PD's setpoint, section 3.4) and **torque-level MPC** (Taylor, MPC on the bare arm).
Both PDs are joint PDs with gravity compensation running at the plant rate
(:func:`slmpc.robots.inner_pd` with a constant setpoint, the goal). Gains are swept as
a bandwidth ``omega`` and damping ratio ``zeta`` per joint, ``k_p = omega^2 M_jj(q_0)``,
``k_d = 2 zeta omega M_jj(q_0)``, so one setting means the same on every arm. Soft arm:
the **PD on pressures** (section 3.2's traditional controller, gains in multiples of
each joint's stiffness) and **MPC** on the pressures (the three linearizations). The
MPCs use the exact QP (the GA's optimum, without its search noise) with
``dt = 0.02 s``, ``H = 25``, ``S = 5``.

Metrics: free-space **reach time** (every joint within 0.05 rad of the goal for the
rest of the run), then with the obstacle: **peak contact force** (MuJoCo's contact
solution, ``mj_contactForce``, every 1 ms plant step), **impulse** over the first
0.5 s of contact, **peak obstacle displacement** (the body), and the **force 2 s after
first contact** (does it keep pushing?). Equal speed is judged on the Pareto front of
peak force against reach time: the high-gain PD's front, interpolated at a PD + MPC
setting's reach time, is the force a PD as fast would have hit with.

PD + MPC with the offset-free estimator (:mod:`slmpc.estimation`, angles measured) runs
with Fixed State: whether its integrating action, bounded by the inputs' authority,
makes it push harder into the obstacle than plain PD + MPC.

Layers: :func:`measure_safety` (runs, plain data), :func:`plot_pareto`,
:func:`plot_force` (figures), :func:`prose_safety` (Markdown and verdict),
:func:`safety` (all of it into a folder: table, plots, JSON) and
:func:`section_safety` (a section of the reproduction report).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..reporting import NO_PROGRESS, machine_info, pyplot, save_figure, to_jsonable

#: reach tolerance [rad] and the windows of the contact metrics [s]
REACH_TOL = 0.05
IMPULSE_WINDOW = 0.5
SUSTAINED_AFTER = 2.0
#: MuJoCo's step [s] for every run (the plant rate)
PLANT_STEP = 0.001
#: MPC settings shared by every arm
MPC_DT, MPC_HORIZON, MPC_SEGMENTS = 0.02, 25, 5
PD_DT = 0.02                 # the joint PDs run inside the plant; this is only how often the setpoint is given
PRESSURE_PD_DT = 0.01
FREE_DURATION, CONTACT_DURATION = 3.0, 4.5
OBSTACLES = ("block", "body")
LINEARIZATIONS = ("fixed_state", "coupled_torque", "taylor")
LABELS = {"fixed_state": "Fixed State", "coupled_torque": "Coupled Torque", "taylor": "Taylor"}
#: gain grids: (omega [rad/s], zeta) of the joint PDs; soft arm: (s_p, s_d) multiples of the joint stiffness
HIGH_GAINS = {"quick": ((5.0, 0.7), (10.0, 0.7), (25.0, 0.7)),
              "full": ((4.0, 0.7), (6.0, 0.7), (10.0, 0.7), (16.0, 0.7), (25.0, 0.7), (40.0, 0.7), (10.0, 1.0))}
LOW_GAINS = {"quick": ((1.5, 0.7), (3.0, 0.7)),
             "full": ((1.0, 0.7), (2.0, 0.7), (3.0, 0.7), (2.0, 1.2))}
PRESSURE_GAINS = {"quick": ((1.0, 0.3), (3.0, 0.3), (8.0, 0.3)),
                  "full": ((0.5, 0.3), (1.0, 0.3), (2.0, 0.3), (3.0, 0.3), (5.0, 0.3), (8.0, 0.3), (3.0, 0.5))}
#: the controller families, in table order
FAMILIES = ("high-gain PD", "low-gain PD", "PD + MPC (Fixed State)", "PD + MPC (Coupled Torque)",
            "PD + MPC (Taylor)", "PD + offset-free MPC (Fixed State)", "torque MPC (Taylor)", "PD on pressures", "MPC (Fixed State)",
            "MPC (Coupled Torque)", "MPC (Taylor)")
MPC_FAMILIES = tuple(f for f in FAMILIES if "MPC" in f and not f.startswith("torque"))


@dataclass
class Reach:
    """One arm and its reach.

    Attributes
    ----------
    name : str
    model : Model
        The torque-driven arm (rigid) or the soft arm with direct pressure input.
    q0, q_goal : (n,) arrays
    half_size : (3,) array
        The obstacle's half-lengths (thickness along the path first) [m].
    note : str
    """

    name: str
    model: object
    q0: np.ndarray
    q_goal: np.ndarray
    half_size: tuple
    note: str
    soft: bool = False

    @property
    def x0(self) -> np.ndarray:
        return self.model.goal_state(self.q0) if self.soft else np.r_[self.q0, np.zeros_like(self.q0)]

    @property
    def x_goal(self) -> np.ndarray:
        return self.model.goal_state(self.q_goal) if self.soft else np.r_[self.q_goal, np.zeros_like(self.q_goal)]


@dataclass
class Candidate:
    """One controller at one gain setting: how to build it and its plant's model."""

    family: str
    gains: str
    build: object                # () -> (plant model, controller)
    info: dict = field(default_factory=dict)


def reaches(quick: bool = False) -> list[Reach]:
    """The three arms and their reaches."""
    from .. import robots

    two = robots.two_link(tau_max=50.0)
    panda = robots.load("panda")
    q_ready = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
    soft = robots.load("king_louie_arm", joints=2 if quick else 4)
    n = soft.n
    return [
        Reach("two-link", two, np.array([-1.0, 0.6]), np.array([0.4, 0.6]), (0.05, 0.12, 0.12),
              "two_link(tau_max = 50 N m), shoulder -1.0 -> 0.4 rad, elbow held at 0.6 rad"),
        Reach("Panda", panda, q_ready + np.r_[-0.9, np.zeros(6)], q_ready + np.r_[0.9, np.zeros(6)],
              (0.05, 0.12, 0.12), "panda (URDF torque limits), base joint -0.9 -> 0.9 rad at the ready pose"),
        Reach("soft arm", soft, np.zeros(n), np.array([0.6, 0.2, 0.2, 0.0])[:n], (0.04, 0.1, 0.1),
              f"king_louie_arm(joints = {n}), direct pressure input, from rest at q = 0", soft=True),
    ]


def pd_gains(arm, q0, omega: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint gains of bandwidth ``omega`` and damping ratio ``zeta``:
    ``k_p = omega^2 M_jj(q0)``, ``k_d = 2 zeta omega M_jj(q0)``, each ``(n,)``."""
    inertia = np.diag(arm.mass_matrix(np.asarray(q0, dtype=float))).copy()
    return omega ** 2 * inertia, 2.0 * zeta * omega * inertia


def candidates(reach: Reach, quick: bool = False) -> list[Candidate]:
    """Every controller and gain setting compared on ``reach``."""
    from .. import robots
    from ..controllers import MPC, Setpoint
    from ..controllers.pressure_pd import PressurePD

    grid = "quick" if quick else "full"
    n = reach.model.n
    out = []
    if reach.soft:
        soft = reach.model
        # velocity weight as on the rigid arms: with 50 (chosen while OSQP's failed steps
        # held the last command) the exact step's approach creeps, 3.8 s to 0.04 rad
        Q = np.r_[np.full(n, 100.0), np.full(n, 10.0), np.zeros(2 * n)]
        for sp, sd in PRESSURE_GAINS[grid]:
            out.append(Candidate("PD on pressures", f"s_p={sp:g}, s_d={sd:g}", lambda sp=sp, sd=sd: (
                soft, PressurePD.from_torque_gains(soft, sp * soft.stiffness, sd * soft.stiffness, dt=PRESSURE_PD_DT)),
                {"s_p": sp, "s_d": sd}))
        for lin in LINEARIZATIONS:
            out.append(Candidate(f"MPC ({LABELS[lin]})", "-", lambda lin=lin: (soft, MPC(
                soft, linearization=lin, solver="qp", dt=MPC_DT, horizon=MPC_HORIZON, segments=MPC_SEGMENTS, Q=Q,
                R=0.01 / soft.p_max ** 2))))
        return out
    arm = reach.model
    Q = np.r_[np.full(n, 100.0), np.full(n, 10.0)]

    def joint_pd(omega, zeta):
        kp, kd = pd_gains(arm, reach.q0, omega, zeta)
        return robots.inner_pd(arm, kp=kp, kd=kd)

    def label(omega, zeta):
        kp, kd = pd_gains(arm, reach.q0, omega, zeta)
        return f"w={omega:g}, z={zeta:g} (kp1={kp[0]:.3g}, kd1={kd[0]:.3g})"

    for w, z in HIGH_GAINS[grid]:
        out.append(Candidate("high-gain PD", label(w, z), lambda w=w, z=z: (
            (m := joint_pd(w, z)), Setpoint(m, dt=PD_DT)), {"omega": w, "zeta": z}))
    for w, z in LOW_GAINS[grid]:
        out.append(Candidate("low-gain PD", label(w, z), lambda w=w, z=z: (
            (m := joint_pd(w, z)), Setpoint(m, dt=PD_DT)), {"omega": w, "zeta": z}))
        for lin in LINEARIZATIONS:
            out.append(Candidate(f"PD + MPC ({LABELS[lin]})", label(w, z), lambda w=w, z=z, lin=lin: (
                (m := joint_pd(w, z)), MPC(m, linearization=lin, solver="qp", dt=MPC_DT, horizon=MPC_HORIZON,
                                           segments=MPC_SEGMENTS, Q=Q, R=0.01)), {"omega": w, "zeta": z}))
        # with the offset-free estimator (angles measured): does its integrating action push harder?
        out.append(Candidate("PD + offset-free MPC (Fixed State)", label(w, z), lambda w=w, z=z: (
            (m := joint_pd(w, z)), MPC(m, linearization="fixed_state", solver="qp", dt=MPC_DT, horizon=MPC_HORIZON,
                                       segments=MPC_SEGMENTS, Q=Q, R=0.01, estimator="kalman")),
            {"omega": w, "zeta": z}))
    out.append(Candidate("torque MPC (Taylor)", "-", lambda: (arm, MPC(
        arm, linearization="taylor", solver="qp", dt=MPC_DT, horizon=MPC_HORIZON, segments=MPC_SEGMENTS, Q=Q,
        R=1e-3))))
    return out


# -- one run and its metrics -------------------------------------------------------------------

def run_case(reach: Reach, candidate: Candidate, obstacle, duration: float) -> dict:
    """One closed loop of ``candidate`` on ``reach`` with ``obstacle`` (an
    :class:`~slmpc.plants.scenes.Obstacle` or None) for ``duration`` seconds.

    Returns ``t (K+1,)``, ``q (K+1, n)`` at the control rate and ``t_plant``,
    ``force`` [N], ``displacement`` [m] at the plant rate.
    """
    from ..plants.scenes import scene_plant
    from ..simulation import simulate

    model, controller = candidate.build()
    substeps = max(1, int(round(controller.dt / PLANT_STEP)))
    plant = scene_plant(model, obstacle, reach.x0, substeps=substeps)
    result = simulate(plant, controller, reach.x0, reach.x_goal, duration)
    n = reach.model.n
    h = controller.dt / substeps
    return {"t": result.t, "q": result.x[:, :n], "t_plant": h * np.arange(1, len(plant.force_log) + 1),
            "force": np.asarray(plant.force_log), "displacement": np.asarray(plant.displacement_log),
            "diverged": bool(result.diverged)}


def reach_time(t, q, q_goal, tol: float = REACH_TOL) -> float:
    """First time after which every joint stays within ``tol`` of ``q_goal`` (``inf``: never)."""
    inside = np.all(np.abs(np.asarray(q) - q_goal) <= tol, axis=1)
    if not inside[-1]:
        return math.inf
    outside = np.flatnonzero(~inside)
    return float(t[outside[-1] + 1]) if outside.size else 0.0


def contact_metrics(run: dict, threshold: float | None = None) -> dict:
    """Contact time, peak force, impulse over ``IMPULSE_WINDOW``, peak displacement and
    the force ``SUSTAINED_AFTER`` seconds after the first contact (nan when the run
    ends earlier, or when the arm never touches)."""
    from ..plants.scenes import CONTACT_THRESHOLD

    threshold = CONTACT_THRESHOLD if threshold is None else threshold
    t, f = run["t_plant"], run["force"]
    touching = np.flatnonzero(f > threshold)
    nan = math.nan
    if touching.size == 0:
        return {"contact": False, "t_contact": nan, "peak_force": 0.0, "impulse": 0.0, "peak_displacement": 0.0,
                "force_after_2s": 0.0}
    t_c = float(t[touching[0]])
    h = float(t[1] - t[0]) if len(t) > 1 else PLANT_STEP
    window = (t >= t_c) & (t < t_c + IMPULSE_WINDOW)
    late = np.abs(t - (t_c + SUSTAINED_AFTER)) <= 0.05
    return {"contact": True, "t_contact": t_c, "peak_force": float(f.max()), "impulse": float(f[window].sum() * h),
            "peak_displacement": float(np.max(np.abs(run["displacement"]))),
            "force_after_2s": float(f[late].mean()) if late.any() and t[-1] >= t_c + SUSTAINED_AFTER else nan}


# -- measuring -------------------------------------------------------------------------------------

def measure_safety(quick: bool = False, progress=None) -> dict:
    """Every reach, controller and scene (plain data).

    Returns
    -------
    dict
        ``rows`` (one per arm, controller setting and obstacle: ``arm``, ``family``,
        ``gains``, ``obstacle``, ``reach_time``, the :func:`contact_metrics`),
        ``traces`` (``(arm, obstacle, family, gains) -> (t - t_contact, force)`` at the
        plant rate, for the force plot), ``reaches`` (name -> note), ``region``
        (the ISO body region's values) and ``settings``.
    """
    from ..plants.scenes import LOWER_ARM, obstacle_across_path

    progress = progress or NO_PROGRESS
    rows, traces, notes = [], {}, {}
    for reach in reaches(quick):
        notes[reach.name] = reach.note
        cands = candidates(reach, quick)
        obstacles = {kind: obstacle_across_path(reach.model, reach.q0, reach.q_goal, kind, half_size=reach.half_size)
                     for kind in OBSTACLES}
        with progress.task(f"safety: {reach.name}", total=len(cands) * (1 + len(OBSTACLES))):
            for cand in cands:
                free = run_case(reach, cand, None, FREE_DURATION)
                t_reach = reach_time(free["t"], free["q"], reach.q_goal)
                progress.advance()
                for kind, obstacle in obstacles.items():
                    run = run_case(reach, cand, obstacle, CONTACT_DURATION)
                    metrics = contact_metrics(run)
                    rows.append({"arm": reach.name, "family": cand.family, "gains": cand.gains, **cand.info,
                                 "obstacle": kind, "reach_time": t_reach, **metrics,
                                 "diverged": free["diverged"] or run["diverged"]})
                    if metrics["contact"]:
                        keep = run["t_plant"] >= metrics["t_contact"] - 0.1
                        step = 5  # every 5 ms is enough for a picture
                        traces[reach.name, kind, cand.family, cand.gains] = (
                            run["t_plant"][keep][::step] - metrics["t_contact"], run["force"][keep][::step])
                    progress.advance()
    region = {"name": LOWER_ARM.name, "effective_mass_kg": LOWER_ARM.effective_mass,
              "stiffness_N_per_mm": LOWER_ARM.stiffness / 1e3, "damping_ratio": LOWER_ARM.damping_ratio,
              "damping_Ns_per_m": LOWER_ARM.damping, "quasi_static_limit_N": LOWER_ARM.quasi_static_force,
              "transient_limit_N": LOWER_ARM.transient_force}
    settings = {"quick": quick, "plant_step_s": PLANT_STEP, "mpc": {"dt": MPC_DT, "horizon": MPC_HORIZON,
                "segments": MPC_SEGMENTS, "solver": "qp"}, "free_duration_s": FREE_DURATION,
                "contact_duration_s": CONTACT_DURATION, "reach_tolerance_rad": REACH_TOL,
                "impulse_window_s": IMPULSE_WINDOW, "sustained_after_s": SUSTAINED_AFTER}
    return {"rows": rows, "traces": traces, "reaches": notes, "region": region, "settings": settings}


# -- equal speed: the high-gain PD's front at a given reach time --------------------------------

def pd_front_force(rows: list[dict], arm: str, obstacle: str, t_reach: float, family: str = "high-gain PD"):
    """Peak force of ``family`` interpolated at reach time ``t_reach`` (linear in reach
    time between the swept settings that reach). Returns ``(force, inside)``: ``inside``
    is False when ``t_reach`` lies outside the swept range (the nearest setting's force
    is returned then)."""
    pts = sorted((r["reach_time"], r["peak_force"]) for r in rows
                 if r["arm"] == arm and r["obstacle"] == obstacle and r["family"] == family
                 and math.isfinite(r["reach_time"]))
    if not pts or not math.isfinite(t_reach):
        return math.nan, False
    ts, fs = np.array([p[0] for p in pts]), np.array([p[1] for p in pts])
    inside = bool(ts[0] <= t_reach <= ts[-1])
    return float(np.interp(t_reach, ts, fs)), inside


def equal_speed(data: dict) -> list[dict]:
    """Per arm, obstacle and MPC setting: its peak force over the baseline's at the same reach time.

    The baseline is the high-gain PD (rigid arms) or the PD on pressures (soft arm).
    """
    rows = data["rows"]
    out = []
    for r in rows:
        if r["family"] not in MPC_FAMILIES:
            continue
        base = "PD on pressures" if r["family"].startswith("MPC (") else "high-gain PD"
        f_pd, inside = pd_front_force(rows, r["arm"], r["obstacle"], r["reach_time"], base)
        ratio = r["peak_force"] / f_pd if f_pd and math.isfinite(f_pd) and f_pd > 0 else math.nan
        out.append({"arm": r["arm"], "obstacle": r["obstacle"], "family": r["family"], "gains": r["gains"],
                    "reach_time": r["reach_time"], "peak_force": r["peak_force"], "baseline": base,
                    "baseline_force": f_pd, "ratio": ratio, "inside": inside})
    return out


# -- plots -------------------------------------------------------------------------------------------

_MARKERS = {"high-gain PD": ("tab:red", "o"), "low-gain PD": ("tab:gray", "s"),
            "PD + MPC (Fixed State)": ("tab:blue", "^"), "PD + MPC (Coupled Torque)": ("tab:green", "v"),
            "PD + MPC (Taylor)": ("tab:purple", "D"), "PD + offset-free MPC (Fixed State)": ("tab:cyan", "P"),
            "torque MPC (Taylor)": ("black", "X"),
            "PD on pressures": ("tab:red", "o"), "MPC (Fixed State)": ("tab:blue", "^"),
            "MPC (Coupled Torque)": ("tab:green", "v"), "MPC (Taylor)": ("tab:purple", "D")}


def _shared_legend(fig, axes) -> None:
    """One legend for every panel, each label once, to the right of the figure."""
    handles, labels = [], []
    for ax in axes.ravel():
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)


def _limits(ax, region: dict, vertical: bool = False) -> None:
    line = ax.axvline if vertical else ax.axhline
    line(region["transient_limit_N"], color="tab:orange", ls="--", lw=1, label="ISO/TS 15066 transient")
    line(region["quasi_static_limit_N"], color="tab:orange", ls=":", lw=1, label="ISO/TS 15066 quasi-static")


def plot_pareto(data: dict, folder) -> Path:
    """Peak contact force against free-space reach time, one point per controller and gain
    setting, a panel per arm and obstacle; the ISO limits as lines. Controllers that never
    reach sit at the right edge (open marker)."""
    plt = pyplot()
    arms = list(data["reaches"])
    fig, axes = plt.subplots(len(OBSTACLES), len(arms), figsize=(4.6 * len(arms), 3.9 * len(OBSTACLES)),
                             squeeze=False)
    for j, arm in enumerate(arms):
        for i, kind in enumerate(OBSTACLES):
            ax = axes[i, j]
            rows = [r for r in data["rows"] if r["arm"] == arm and r["obstacle"] == kind]
            edge = 1.05 * FREE_DURATION
            for fam in FAMILIES:
                pts = [r for r in rows if r["family"] == fam]
                if not pts:
                    continue
                colour, marker = _MARKERS[fam]
                xs = [r["reach_time"] if math.isfinite(r["reach_time"]) else edge for r in pts]
                ys = [max(r["peak_force"], 0.1) for r in pts]
                ax.scatter(xs, ys, color=colour, marker=marker, label=fam, s=36,
                           facecolors=[colour if math.isfinite(r["reach_time"]) else "none" for r in pts])
                if fam in ("high-gain PD", "PD on pressures"):
                    order = np.argsort(xs)
                    ax.plot(np.array(xs)[order], np.array(ys)[order], color=colour, lw=0.8, alpha=0.6)
            _limits(ax, data["region"])
            ax.set_yscale("log")
            ax.set_xlim(0, edge * 1.04)
            ax.set_title(f"{arm}, {kind}", fontsize=10)
            ax.set_xlabel("free-space reach time [s] (right edge: never)")
            ax.set_ylabel("peak contact force [N]")
            ax.grid(alpha=0.3, which="both")
    _shared_legend(fig, axes)
    fig.suptitle("Peak contact force vs free-space reach time (one point per controller and gain setting)")
    path = save_figure(fig, Path(folder) / "safety_pareto.png")
    return path


def _picked(data: dict, arm: str, kind: str) -> list[tuple[str, str]]:
    """The runs the force plot shows for one panel: each MPC family at its fastest setting,
    the high-gain PD as fast as the fastest PD + MPC (nearest reach time), the fastest
    low-gain PD, the torque MPC."""
    rows = [r for r in data["rows"] if r["arm"] == arm and r["obstacle"] == kind and r["contact"]]
    picks = []
    mpc = [r for r in rows if r["family"] in MPC_FAMILIES]
    target = min((r["reach_time"] for r in mpc), default=math.inf)
    for fam in FAMILIES:
        fam_rows = [r for r in rows if r["family"] == fam]
        if not fam_rows:
            continue
        if fam in ("high-gain PD", "PD on pressures") and math.isfinite(target):
            best = min(fam_rows, key=lambda r: abs(r["reach_time"] - target))
        else:
            best = min(fam_rows, key=lambda r: r["reach_time"])
        picks.append((fam, best["gains"]))
    return picks


def plot_force(data: dict, folder) -> Path:
    """Contact force over time from the first contact, a panel per arm and obstacle."""
    plt = pyplot()
    arms = list(data["reaches"])
    fig, axes = plt.subplots(len(OBSTACLES), len(arms), figsize=(4.6 * len(arms), 3.6 * len(OBSTACLES)),
                             squeeze=False)
    for j, arm in enumerate(arms):
        for i, kind in enumerate(OBSTACLES):
            ax = axes[i, j]
            for fam, gains in _picked(data, arm, kind):
                t, f = data["traces"][arm, kind, fam, gains]
                colour, _ = _MARKERS[fam]
                ax.plot(t, np.maximum(f, 0.1), color=colour, lw=1, label=f"{fam}")
            _limits(ax, data["region"])
            ax.set_yscale("log")
            ax.set_ylim(0.3, None)
            ax.set_xlim(-0.1, SUSTAINED_AFTER + 0.4)
            ax.axvline(SUSTAINED_AFTER, color="0.5", lw=0.8)
            ax.set_title(f"{arm}, {kind}", fontsize=10)
            ax.set_xlabel("time since first contact [s]")
            ax.set_ylabel("contact force [N]")
            ax.grid(alpha=0.3, which="both")
    _shared_legend(fig, axes)
    fig.suptitle("Contact force through the collision (fastest setting of each controller; high-gain PD "
                 "at the fastest MPC's reach time)")
    return save_figure(fig, Path(folder) / "safety_force.png")


# -- tables and prose ------------------------------------------------------------------------------

#: table columns: key -> header
COLUMNS = {"arm": "arm", "obstacle": "obstacle", "family": "controller", "gains": "gains",
           "reach_time": "reach [s]", "t_contact": "contact at [s]", "peak_force": "peak F [N]",
           "impulse": "impulse 0.5 s [N s]", "peak_displacement": "peak disp. [mm]",
           "force_after_2s": "F after 2 s [N]"}


def format_cell(key: str, value) -> str:
    """One table cell."""
    if isinstance(value, float):
        if math.isinf(value):
            return "never"
        if math.isnan(value):
            return "-"
        if key == "peak_displacement":
            return f"{1e3 * value:.1f}"
        return f"{value:.3g}"
    return str(value)


def table_rows(rows: list[dict]) -> list[list[str]]:
    """The results table's cells (:data:`COLUMNS` order)."""
    return [[format_cell(k, r.get(k, "")) for k in COLUMNS] for r in rows]


def print_safety(rows: list[dict], console=None) -> None:
    """Print the results as a table on ``console`` (the CLI's; default a new one)."""
    from ..reporting import console as new_console
    from ..reporting import print_table

    print_table(console or new_console(), "Unplanned collisions: contact force per controller (MuJoCo)",
                list(COLUMNS.values()), table_rows(rows), left=range(4))


def _verdict_cells(data: dict) -> list[dict]:
    """Per arm and obstacle: the MPC settings' force ratio to the baseline at equal reach time."""
    cells = []
    eq = equal_speed(data)
    for arm in data["reaches"]:
        for kind in OBSTACLES:
            pts = [e for e in eq if e["arm"] == arm and e["obstacle"] == kind and math.isfinite(e["ratio"])]
            inside = [e for e in pts if e["inside"]]
            use = inside or pts
            if not use:
                cells.append({"arm": arm, "obstacle": kind, "n": 0})
                continue
            ratios = np.array([e["ratio"] for e in use])
            best = min(use, key=lambda e: e["ratio"])
            cells.append({"arm": arm, "obstacle": kind, "n": len(use), "inside": bool(inside),
                          "median_ratio": float(np.median(ratios)), "min_ratio": float(ratios.min()),
                          "max_ratio": float(ratios.max()), "best": best, "below": int(np.sum(ratios < 1.0)),
                          "baseline": use[0]["baseline"]})
    return cells


def _pushers(data: dict) -> list[dict]:
    """Per family, the largest force 2 s after the first contact, over arms, obstacles and settings."""
    out = {}
    for r in data["rows"]:
        f = r["force_after_2s"]
        if isinstance(f, float) and math.isfinite(f):
            key = (r["arm"], r["family"])
            if key not in out or f > out[key]["force"]:
                out[key] = {"arm": r["arm"], "family": r["family"], "force": f, "gains": r["gains"],
                            "obstacle": r["obstacle"], "peak": r["peak_force"]}
    return list(out.values())


#: the families PD + MPC is compared with
BASELINES = ("high-gain PD", "PD on pressures")


def _max_sustained(data: dict, families) -> float:
    """The largest force 2 s after the first contact among ``families`` (0 when none)."""
    vals = [r["force_after_2s"] for r in data["rows"] if r["family"] in families
            and isinstance(r["force_after_2s"], float) and math.isfinite(r["force_after_2s"])]
    return max(vals, default=0.0)


def prose_safety(data: dict, figures=()) -> tuple[str, str, str]:
    """The Markdown of the results and the verdict on the claim: ``(body, verdict, reason)``."""
    from .report import md_table

    region = data["region"]
    cells = _verdict_cells(data)
    lines = [
        "Collision scenes in MuJoCo (`slmpc.plants.scenes`): an obstacle the controller's model knows nothing "
        "about is put across the free-space path of a reach, a rigid block and a compliant body with "
        f"ISO/TS 15066 Annex A's values for the {region['name'].split(' (')[0]}: effective mass "
        f"{region['effective_mass_kg']:g} kg, effective spring constant {region['stiffness_N_per_mm']:g} N/mm "
        f"(Table A.3), maximum permissible force {region['quasi_static_limit_N']:g} N quasi-static and "
        f"{region['transient_limit_N']:g} N transient (Table A.2, transient = 2 x quasi-static). Annex A's body "
        f"model has no damper: damping ratio {region['damping_ratio']:g} "
        f"({region['damping_Ns_per_m']:.0f} N s/m) is this experiment's choice. Contact force is MuJoCo's contact "
        f"solution (`mj_contactForce`) every {1e3 * data['settings']['plant_step_s']:g} ms.",
        "",
        "Arms: " + "; ".join(f"**{k}**: {v}" for k, v in data["reaches"].items()) + ".",
        "",
        "Equal free-space speed: each PD + MPC setting's peak force over the baseline's (high-gain PD; PD on "
        "pressures on the soft arm) interpolated at the same reach time on the baseline's swept front:",
        "",
    ]
    table = []
    for c in cells:
        if c["n"] == 0:
            table.append([c["arm"], c["obstacle"], "-", "-", "-", "no MPC setting reached the goal"])
            continue
        b = c["best"]
        table.append([c["arm"], c["obstacle"], c["n"], f"{c['min_ratio']:.2f} - {c['max_ratio']:.2f}",
                      f"{c['median_ratio']:.2f}",
                      f"{b['family']} {b['gains']}: {b['peak_force']:.3g} N vs {b['baseline_force']:.3g} N at "
                      f"{b['reach_time']:.2f} s" + ("" if c["inside"] else " (outside the baseline's swept range)")])
    lines.append(md_table(["arm", "obstacle", "MPC settings", "force ratio (range)", "median", "best"], table))
    pushers = sorted(_pushers(data), key=lambda p: -p["force"])
    lines += ["", "Force 2 s after the first contact (the largest per arm and controller):", "",
              md_table(["arm", "controller", "F after 2 s [N]", "setting", "obstacle", "peak F [N]"],
                       [[p["arm"], p["family"], f"{p['force']:.3g}", p["gains"], p["obstacle"], f"{p['peak']:.3g}"]
                        for p in pushers])]
    for fig_path in figures:
        lines += ["", f"![{Path(fig_path).stem}](figures/{Path(fig_path).name})"]
    body = "\n".join(lines)
    measured = [c for c in cells if c["n"]]
    wins = [c for c in measured if c["median_ratio"] < 1.0]
    under = [c for c in measured if c["best"]["peak_force"] <= region["transient_limit_N"]]
    if measured and len(wins) == len(measured) and len(under) == len(measured):
        verdict = "reproduced"
    elif wins:
        verdict = "partly"
    else:
        verdict = "not"
    reason = (f"at equal reach time PD + MPC's median peak force is below the baseline's in {len(wins)} of "
              f"{len(measured)} arm/obstacle pairs; its best setting stays under the {region['transient_limit_N']:g} N "
              f"transient limit in {len(under)} of them; after 2 s of contact it still pushes with up to "
              f"{_max_sustained(data, MPC_FAMILIES):.3g} N (the baselines: {_max_sustained(data, BASELINES):.3g} N)")
    return body, verdict, reason


# -- the two entry points -----------------------------------------------------------------------

def _summary(data: dict) -> dict:
    return {"settings": data["settings"], "region": data["region"], "reaches": data["reaches"],
            "rows": data["rows"], "equal_speed": equal_speed(data), "machine": machine_info()}


def safety(out_dir, quick: bool = False, progress=None) -> tuple[list[dict], list[Path]]:
    """Run the experiment and write ``safety.md`` (table and verdict), ``safety_pareto.png``,
    ``safety_force.png`` and ``safety.json`` into ``out_dir``.

    Returns the rows (as :func:`measure_safety`) and the paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = measure_safety(quick, progress)
    figures = [plot_pareto(data, out), plot_force(data, out)]
    body, verdict, reason = prose_safety(data, [])
    from .report import md_table

    table = md_table(list(COLUMNS.values()), table_rows(data["rows"]))
    text = (f"# Unplanned collisions: the thesis's safety claim, measured\n\n{body}\n\n"
            + "\n\n".join(f"![{p.stem}]({p.name})" for p in figures)
            + f"\n\n**Verdict: {verdict}** — {reason}\n\n## All runs\n\n{table}\n")
    md = out / "safety.md"
    md.write_text(text, encoding="utf-8")
    summary = _summary(data)
    summary["verdict"], summary["reason"] = verdict, reason
    js = out / "safety.json"
    js.write_text(json.dumps(to_jsonable(summary), indent=1), encoding="utf-8")
    return data["rows"], [md, *figures, js]


def section_safety(out_dir, quick: bool = False, progress=None):
    """Report section (:class:`~slmpc.analysis.report.Section`): the safety claim."""
    from .report import Section

    data = measure_safety(quick, progress)
    folder = Path(out_dir) / "figures"
    figures = [plot_pareto(data, folder), plot_force(data, folder)]
    body, verdict, reason = prose_safety(data, figures)
    return Section("safety", "6. Chapter 1, sections 3.2-3.4 — unplanned collisions: is low-gain PD + MPC gentler?",
                   body, verdict, reason, figures, to_jsonable(_summary(data)))


__all__ = ["Candidate", "Reach", "candidates", "contact_metrics", "equal_speed", "measure_safety", "pd_front_force",
           "pd_gains", "plot_force", "plot_pareto", "print_safety", "prose_safety", "reach_time", "reaches",
           "run_case", "safety", "section_safety"]
