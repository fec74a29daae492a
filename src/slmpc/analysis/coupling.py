"""Report section: where Coupled Torque's frozen coupling fails, and the iterated form holds.

Chapter 4 presents Coupled Torque as the linearization that makes the method scale:
each joint solved apart, its coupling to the others frozen at ``x_start``, ``u_start``
(eq. 4.4), and chapter 7 concludes it is feasible "for even the most complicated
robots". Each joint's model keeps only its own diagonal of ``D^-1``, so on a strongly
coupled chain the frozen coupling is wrong within a fraction of the horizon. This
section closes the loop on three arms where that shows, the 7-joint chain under the
inner PD and at torque level and the King-Louie-like soft arm, with the thesis's frozen
coupling (``k = 0``), with ``k`` cooperative iterations (:mod:`slmpc.solvers.cooperative`)
and, where the arm has them, with one iteration a step in the mass coordinates
(``coupling_coordinates="mass"``), and on the planar chains on the coupled model applied
in ``O(N)`` (``coupling_model="semi_implicit"``: three iterations in the model's inputs,
one in the mass coordinates at torque level), the exact QP throughout, against Taylor-QP.

Layers: :func:`measure_coupling` (runs), :func:`measure_jacobi` (the plain Jacobi
iteration's rate at each start), :func:`plot_coupling` (figure),
:func:`prose_coupling` (Markdown and verdict), :func:`section_coupling` (the section).
"""

from __future__ import annotations

import numpy as np

from ..reporting import NO_PROGRESS, pyplot
from .report import Section, figure, md_table, save_figure

ITERATIONS = (0, 1, 2, 3)
#: reached: the final joint error below this [rad]
REACHED = 0.05


def _tasks(quick: bool):
    from .. import robots

    n = 7
    arm = robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    chain = robots.inner_pd(arm, kp=20.0, kd=5.0)
    soft = robots.load("king_louie_arm")
    k = soft.n
    return {
        "7-joint chain, inner PD": (chain, np.full(n, -0.3), np.full(n, 0.2),
                                    dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01),
                                    1.5 if quick else 3.0),
        # open-loop unstable at torque level: the LQR terminal weight makes the short horizon hold
        "7-joint chain, torque": (arm, np.full(n, -0.3), np.full(n, 0.2),
                                  dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01,
                                       u_min=-150.0, u_max=150.0, terminal="lqr"), 1.5 if quick else 3.0),
        "soft arm": (soft, np.zeros(k), np.array([0.4, -0.3, 0.3, 0.2]),
                     dict(dt=0.02, horizon=25, segments=5,
                          Q=np.concatenate([np.full(k, 100.0), np.full(k, 1.0), np.zeros(2 * k)]),
                          R=np.full(2 * k, 1e-10)), 2.0 if quick else 6.0),
    }


#: the iterated form in mass coordinates (one iteration a step), where the model has them
MASS = "CT mass k=1"
#: the iterations on the coupled model applied in O(N) (planar chains): label -> options
SEMI = {"CT semi-implicit k=3": dict(coupling_iterations=3, coupling_model="semi_implicit"),
        "CT semi-implicit mass k=1": dict(coupling_iterations=1, coupling_model="semi_implicit",
                                          coupling_coordinates="mass")}


def _takes(model, **options) -> bool:
    """Whether iterated Coupled Torque takes ``options`` (at least one iteration) on ``model``."""
    from ..errors import ParameterError
    from ..problem import OCP

    try:
        OCP.create(model, **{"coupling_iterations": 1, **options})
    except ParameterError:
        return False
    return True


def _has_mass_coordinates(model) -> bool:
    return _takes(model, coupling_coordinates="mass")


def measure_coupling(quick: bool = False, progress=None) -> dict:
    """Final error, closed-loop cost and error trace of each controller on each arm."""
    from ..controllers import MPC
    from ..simulation import simulate

    progress = progress or NO_PROGRESS
    tasks = _tasks(quick)
    out = {}
    with progress.task("Coupled Torque: frozen vs iterated", len(tasks) * (len(ITERATIONS) + 4)):
        for name, (model, q0, qg, opts, duration) in tasks.items():
            x0, goal = model.goal_state(q0), model.goal_state(qg)
            runs = {}
            controllers = {f"CT k={k}": dict(linearization="coupled_torque", coupling_iterations=k)
                           for k in ITERATIONS}
            if _has_mass_coordinates(model):
                controllers[MASS] = dict(linearization="coupled_torque", coupling_iterations=1,
                                         coupling_coordinates="mass")
            for label, semi in SEMI.items():
                if _takes(model, **semi):
                    controllers[label] = dict(linearization="coupled_torque", **semi)
            controllers["Taylor-QP"] = dict(linearization="taylor")
            for label, lin in controllers.items():
                res = simulate(model, MPC(model, solver="qp", **lin, **opts), x0, goal, duration)
                runs[label] = {"final_error": res.final_position_error, "cost": float(res.cost),
                               "t": res.t.tolist(), "error": res.position_error().tolist()}
                progress.advance()
            ref = runs["Taylor-QP"]["cost"]
            for r in runs.values():
                r["cost_vs_taylor"] = r["cost"] / ref
            out[name] = runs
    return out


def measure_jacobi(quick: bool = False) -> dict:
    """At each arm's start: the rate of the plain Jacobi iteration along the prediction
    (:func:`slmpc.analysis.jacobi.jacobi_rate`), the iteration that would keep Coupled
    Torque linear in N."""
    from ..controllers import MPC
    from .jacobi import jacobi_rate

    out = {}
    for name, (model, q0, qg, opts, _) in _tasks(quick).items():
        x0, goal = model.goal_state(q0), model.goal_state(qg)
        ctrl = MPC(model, solver="qp", linearization="coupled_torque", coupling_iterations=1, **opts)
        out[name] = jacobi_rate(ctrl.build_problem(x0, goal, ctrl.goal_input(goal)))
    return out


def plot_coupling(data: dict, out_dir):
    """Joint-position error over time, one panel per arm."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(data), figsize=(5.0 * len(data), 3.4), squeeze=False)
    for ax, (name, runs) in zip(axes[0], data.items()):
        for label, r in runs.items():
            ax.semilogy(r["t"], np.maximum(r["error"], 1e-9), label=label,
                        ls="--" if label == "Taylor-QP" else "-")
        ax.axhline(REACHED, color="k", lw=0.6, ls=":")
        ax.set(title=name, xlabel="t [s]", ylabel="joint-position error [rad]")
        ax.legend(fontsize=7)
    return save_figure(fig, out_dir, "coupling_iterations")


def prose_coupling(data: dict, path, jacobi: dict | None = None) -> tuple[str, str, str]:
    """``(body, verdict, reason)``; ``jacobi`` (:func:`measure_jacobi`), where given,
    adds why the iterations are cooperative rather than plain Jacobi."""
    rows = []
    for name, runs in data.items():
        for label, r in runs.items():
            rows.append([name, label, r["final_error"], "yes" if r["final_error"] < REACHED else "no",
                         r["cost_vs_taylor"]])
    table = md_table(["arm", "controller", "final error [rad]", "reached", "cost / Taylor-QP's"], rows)
    frozen_fails = [n for n, runs in data.items() if runs["CT k=0"]["final_error"] >= REACHED]

    def reached(name, label):
        return label in data[name] and data[name][label]["final_error"] < REACHED

    own = [n for n in frozen_fails if any(reached(n, f"CT k={k}") for k in ITERATIONS[1:])]
    linear = [n for n in frozen_fails if any(reached(n, label) for label in SEMI)]
    mass = [n for n in frozen_fails if reached(n, MASS) and n not in own]
    iterated_holds = [n for n in frozen_fails if n in own or n in mass]
    body = f"""Coupled Torque (eq. 4.4) solves each joint apart with its coupling to the others frozen at
`x_start`, `u_start`; chapter 7 concludes it makes the method feasible "for even the most
complicated robots". Each joint's model keeps only its own diagonal of `D^-1`, so on a
strongly coupled chain the frozen coupling is wrong within a fraction of the horizon. The
closed loops below use the exact QP throughout: the thesis's frozen coupling (`k = 0`),
`k` cooperative iterations (each joint's best response to the whole coupled cost, solved
apart, then the best convex step: `coupling_iterations=k`), the same with one iteration a
step in the mass coordinates where the arm has them (`coupling_coordinates="mass"`: the
joints stepped in the torques whose mass matrix is the identity), on the planar chains the
same iterations on the coupled model stepped semi-implicitly and applied in `O(N)` a step
(`coupling_model="semi_implicit"`), and Taylor-QP as reference.

{table}

{figure(path, "Joint-position error under frozen (k = 0) and iterated Coupled Torque, and Taylor-QP")}
"""
    if jacobi:
        rates = md_table(["arm", "spectral radius", "best relaxed radius", "iterations per decade"],
                         [[name, r["spectral_radius"], r["relaxed_radius"], r["iterations_per_decade"]]
                          for name, r in jacobi.items()])
        body += f"""
Why the iterations are cooperative. The simplest iteration would be plain Jacobi: every
joint re-plans its *own* cost with its coupling recomputed along the predicted trajectory.
With the coupling from an `O(N)` inverse-dynamics pass, its iterations would stay linear
in N. Its fixed point, though, is where each joint is content alone, not the coupled
optimum, and at each arm's start it contracts slowly or not at all (unconstrained, at the
best fixed relaxation too; `slmpc.analysis.jacobi`):

{rates}

The cooperative iterations give each joint the whole coupled cost instead. That takes a
pass over the coupled model: over the dense formed one, `O(H N^2)` an iteration. Applied
in `O(N)` without being formed, the *exact* step is slower than that dense pass on planar
chains up to N = 64 (`benchmarks/bench_coupled.py --section matrix_free`); stepped
semi-implicitly instead (`coupling_model="semi_implicit"`, the rows above), each
iteration is `O(H N)`, linear in N, and breaks even with the dense pass near N = 64
(`--section semi_implicit`). On a planar chain the frozen step's own blocks come in
`O(N)` too (`diag(D^-1)`, `diag(D^-1 C)` by recursions), so the whole step is linear in N
there (`benchmarks/bench_step_scaling.py`).
"""
    if frozen_fails and iterated_holds == frozen_fails:
        verdict = "partly"
        forms = [f"in the model's inputs (k <= {ITERATIONS[-1]}) on {_names(own)}"] if own else []
        if mass:
            forms.append(f"only in mass coordinates (k = 1) on {_names(mass)}")
        others = [n for n in frozen_fails if n not in linear]
        scaling = (f"on {_names(linear)} also with iterations linear in N (coupling_model='semi_implicit', the "
                   "coupled model applied in O(N)); " if linear else "")
        reason = (f"frozen Coupled Torque loses the goal on {_names(frozen_fails)}; iterated Coupled Torque "
                  f"reaches it on every one ({'; '.join(forms)}), the joints still solved apart, {scaling}"
                  + (f"on {_names(others)} only with iterations on the formed model, whose cost grows faster than N; "
                     if others else "")
                  + "but the thesis's frozen form, as written, holds on none of them (benchmarks/bench_coupled.py), "
                  "so the claim holds only in part")
    elif not frozen_fails:
        verdict, reason = "reproduced", "frozen Coupled Torque reaches the goal on every arm checked"
    else:
        verdict, reason = "not", f"neither frozen nor iterated Coupled Torque reaches on {_names(frozen_fails)}"
    return body, verdict, reason


def _names(arms) -> str:
    """Arm names quoted (they hold commas), the last joined by "and"."""
    quoted = [f'"{a}"' for a in arms]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} and {quoted[-1]}"


def section_coupling(out_dir, quick: bool = False, progress=None) -> Section:
    """Report section: frozen against iterated Coupled Torque."""
    data = measure_coupling(quick, progress)
    jacobi = measure_jacobi(quick)
    path = plot_coupling(data, out_dir)
    body, verdict, reason = prose_coupling(data, path, jacobi)
    numbers = {f"{arm}|{label}": {k: v for k, v in r.items() if k not in ("t", "error")}
               for arm, runs in data.items() for label, r in runs.items()}
    numbers.update({f"{arm}|plain Jacobi": r for arm, r in jacobi.items()})
    title = "7. Chapters 4 and 7, Coupled Torque on coupled arms — frozen coupling against iterated"
    return Section("coupling", title, body, verdict, reason, [path], numbers)
