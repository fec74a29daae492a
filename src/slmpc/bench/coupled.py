"""Coupled Torque on coupled arms: frozen coupling (the thesis's) against iterated.

Sections:

- ``convergence``: closed loops on the 7-joint chain (the task of
  :mod:`slmpc.bench.step_breakdown`, under the inner PD and at torque level with
  bounds +-150 N m), the Panda (Pinocchio model, MuJoCo plant) and the King-Louie-like
  soft arm, for ``coupling_iterations`` k = 0 (frozen), 1, 2, 3 and, as references,
  Fixed-State and Taylor QP: final error, closed-loop cost and its ratio to Taylor's,
  the median step time.
- ``scaling``: on planar chains of N = 4 ... 64 joints (one step problem each, under
  the inner PD), the frozen step, the coupled set-up (the full problem condensed once),
  the mass coordinates' set-up (``mass_blocks``: a step response of the coupled model
  per joint) and one cooperative iteration timed apart from it, in the model's inputs
  and in the mass coordinates, with fitted exponents in N and each iteration fitted as
  ``a N + b N^2`` (the quadratic term is the dense coupled model's passes).
- ``convergence`` also runs ``coupling_coordinates="mass"`` (k = 1, 2, 3) where the
  model declares its input coordinates (not the soft arm).
- ``conditioning``: why the iterations converge fast on some tasks and not at all on
  others. At each task's start, the coupled problem's Hessian ``P`` against the
  joints' own blocks the iterations use (each joint's frozen Coupled-Torque Hessian,
  and, for comparison, ``P``'s own diagonal blocks): the condition number of ``P`` in
  that block metric, which sets the rate of any method that moves each joint by its own
  block (unconstrained, block Jacobi with exact line search cuts the cost gap by at
  worst ``((kappa - 1) / (kappa + 1))^2`` an iteration), and the cost gap to the
  centralized optimum left after 1, 2, 3 and 30 cooperative iterations from the
  frozen plan. Beside them, the plain Jacobi iteration along the prediction
  (:mod:`slmpc.analysis.jacobi`: each joint re-plans its own cost): its rate and the
  gaps it leaves, which may grow. And how stiff the coupled Fixed-State model is over
  one step (``fastest_mode_per_step``, ``max |lambda| dt``, and explicit Euler's growth
  ``max |1 + lambda dt|``): what a pass that applied the model without forming its
  exponential would have to integrate, and how many products with the model the exact
  step takes that way (``matrix_free_products_per_step``, SciPy's ``expm_multiply``).

- ``matrix_free``: what a pass linear in N would pay: one product with the coupled
  model applied in ``O(N)`` (``slmpc.models._chain_recursions``) against the formed
  step's dense product, N = 4 ... 64, the products an exact step takes that way, and
  the break-even N extrapolated.
- ``semi_implicit``: ``coupling_model="semi_implicit"`` (the coupled model stepped
  semi-implicitly and applied in ``O(N)``, :mod:`slmpc.problem.chain_coupling`) against
  the formed Fixed-State model, N = 4 ... 256: one iteration, the iterations' set-up and
  the whole control step (median and p99), under the inner PD in the model's inputs and
  at torque level in the mass coordinates; ``convergence`` runs it on the 7-joint chains.

``--section NAME`` (repeatable) runs only those sections; they replace theirs in the
results JSON (``slmpc.reporting.write_results``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

import slmpc

ROOT = Path(__file__).resolve().parents[3]
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "coupled"
ITERATIONS = (0, 1, 2, 3)


def _takes(model, **options) -> bool:
    """Whether iterated Coupled Torque takes ``options`` on ``model``."""
    try:
        slmpc.problem.OCP.create(model, coupling_iterations=1, **options)
    except slmpc.errors.ParameterError:
        return False
    return True


def _mass_coordinates(model) -> bool:
    """Whether iterated Coupled Torque can run in the model's mass coordinates."""
    return _takes(model, coupling_coordinates="mass")


def _semi_implicit(model) -> bool:
    """Whether iterated Coupled Torque can take ``coupling_model="semi_implicit"``."""
    return _takes(model, coupling_model="semi_implicit")


def _controllers(model, ga: bool = False, **mpc):
    out = {f"CT k={k}": dict(linearization="coupled_torque", coupling_iterations=k, solver="qp") for k in ITERATIONS}
    if _mass_coordinates(model):
        for k in ITERATIONS[1:]:
            out[f"CT mass k={k}"] = dict(linearization="coupled_torque", coupling_iterations=k, solver="qp",
                                         coupling_coordinates="mass")
    if ga:  # the compiled GA, frozen and iterated (the iterations run the NumPy GA on the coupled model)
        for k in (0, 2):
            out[f"CT-GA k={k}"] = dict(linearization="coupled_torque", coupling_iterations=k, solver="ga_numba",
                                       population=64, generations=20)
    if _semi_implicit(model):  # the coupled model applied in O(N): planar chains
        for k in ITERATIONS[1:]:
            out[f"CT semi-implicit k={k}"] = dict(linearization="coupled_torque", coupling_iterations=k,
                                                  solver="qp", coupling_model="semi_implicit")
        if not getattr(model, "kp", np.zeros(1)).any():  # its mass coordinates: torque level
            for k in ITERATIONS[1:]:
                out[f"CT semi-implicit mass k={k}"] = dict(linearization="coupled_torque", coupling_iterations=k,
                                                           solver="qp", coupling_model="semi_implicit",
                                                           coupling_coordinates="mass")
    out["FS-QP"] = dict(linearization="fixed_state", solver="qp")
    out["Taylor-QP along the trajectory"] = dict(linearization="taylor", solver="qp", linearize_along="trajectory")
    out["Taylor-QP"] = dict(linearization="taylor", solver="qp")
    return {name: (lambda opts=opts: slmpc.MPC(model, **opts, **mpc)) for name, opts in out.items()}


def _tasks(quick: bool):
    n = 7
    arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
    q0, qg = np.full(n, -0.3), np.full(n, 0.2)
    weights = dict(dt=0.01, horizon=50, segments=10, Q=[100.0] * n + [1.0] * n, R=0.01)
    tasks = {
        "7-joint chain, inner PD": (slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0), None, q0, qg, weights, 3.0),
        # open-loop unstable at torque level: the LQR terminal weight makes the short horizon hold
        "7-joint chain, torque": (arm, None, q0, qg, {**weights, "u_min": -150.0, "u_max": 150.0,
                                                      "terminal": "lqr"}, 3.0),
    }
    panda = slmpc.robots.inner_pd(slmpc.robots.load("panda"), kp=20.0, kd=6.0)
    tasks["Panda (MuJoCo plant)"] = (panda, "mujoco", np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]),
                                     np.array([0.5, -0.3, 0.3, -1.8, 0.4, 1.9, 0.3]),
                                     dict(dt=0.02, horizon=25, segments=5, Q=[100.0] * 7 + [10.0] * 7, R=0.01), 4.0)
    soft = slmpc.robots.load("king_louie_arm")
    k = soft.n
    tasks["soft arm"] = (soft, None, np.zeros(k), np.array([0.4, -0.3, 0.3, 0.2]),
                         dict(dt=0.02, horizon=25, segments=5,
                              Q=np.concatenate([np.full(k, 100.0), np.full(k, 1.0), np.zeros(2 * k)]),
                              R=np.full(2 * k, 1e-10)), 6.0)
    if quick:
        tasks = {name: (*t[:5], 0.3) for name, t in list(tasks.items())[:2]}
    return tasks


def measure_convergence(quick: bool = False, progress=None) -> dict:
    """Every controller on every task."""
    from slmpc.plants import mujoco_plant

    out = {}
    for task, (model, engine, q0, qg, mpc, duration) in _tasks(quick).items():
        x0, goal = model.goal_state(q0), model.goal_state(qg)
        rows = {}
        for name, make in _controllers(model, ga=task.endswith("inner PD"), **mpc).items():
            plant = mujoco_plant(model, x0) if engine == "mujoco" else model
            with np.errstate(all="ignore"):
                res = slmpc.simulate(plant, make(), x0, goal, duration)
            step = (res.solve_time + res.linearize_time)[5:] * 1e3
            rows[name] = {"final_error": res.final_position_error, "cost": float(res.cost),
                          "reached": bool(res.final_position_error < 0.05 and not res.diverged),
                          "fallbacks": int(res.summary()["fallback_steps"]),
                          "step_ms": float(np.median(step)) if step.size else float("nan")}
            if progress is not None:
                progress.advance()
        ref = rows["Taylor-QP"]["cost"]
        for r in rows.values():
            r["cost_vs_taylor"] = r["cost"] / ref if np.isfinite(ref) and ref > 0 else float("nan")
        out[task] = rows
    return out


def measure_scaling(sizes=(4, 8, 16, 32, 64), repeats: int = 5) -> dict:
    """Time of the frozen step, of the coupled iterations' set-up and of one cooperative
    iteration against N, and the fitted exponents.

    The frozen step is the whole QP solve of a step problem (best of ``repeats``). The
    iterations are the compiled solver's (``_qp_kernels.cooperate_model``, on the coupled
    model by adjoint passes, the joints' Hessians the frozen blocks'): one iteration is
    the time of 5 iterations less that of 1, over the iterations run; the set-up is a
    call with none (the start's pass). ``condensed_setup_ms`` is what the condensed form
    (the NumPy path, and the fall-back of a failed frozen step) pays first: the coupled
    problem condensed. The exponents are least-squares slopes of ``log time`` against
    ``log N``.
    """
    from slmpc.solvers import QPSolver
    from slmpc.solvers.cooperative import _STALL, block_variables
    from slmpc.solvers.qp import _kernels, segment_layout

    kernels = _kernels()
    out = {}
    for n in sizes:
        arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
        model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0)
        x = np.concatenate([np.full(n, -0.3), 0.3 * np.ones(n)])
        goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
        ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=50, segments=10,
                         Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=1)
        problem = ctrl.build_problem(x, goal, ctrl.goal_input(goal))
        alone = dataclasses.replace(problem, coupled=None, iterations=0)  # the thesis's frozen step
        solver = QPSolver()
        frozen_result = solver.solve(alone)
        frozen = min(_timed(lambda: solver.solve(alone)) for _ in range(repeats))
        full, S = problem.coupled, problem.segments
        m, seg = full.model, segment_layout(full.horizon, S)[0]

        def condensed():
            return kernels.condense_blocks(m.Ad, m.Bd, m.cd, full.x0, full.x_refs, full.u_refs, full.Q, full.R,
                                           full.Q_f, seg, S)

        condensed()
        condensed_setup = min(_timed(condensed) for _ in range(repeats))
        lo, hi = np.tile(full.lo, (1, S))[0], np.tile(full.hi, (1, S))[0]
        var, mask = block_variables(problem.index, S, n)
        blocks = np.ascontiguousarray(frozen_result.info["block_hessians"])
        arrays = tuple(np.ascontiguousarray(a[0]) for a in (m.Ad, m.Bd, m.cd, full.x0, full.x_refs, full.u_refs,
                                                             full.Q, full.R, full.Q_f))
        z0 = np.clip(np.tile(full.u_ref[0], S), lo, hi)

        def iterate(k):
            return kernels.cooperate_model(*arrays, seg, lo, hi, z0, np.zeros(0), blocks, var, mask, k, _STALL,
                                           1e-9, 1e-10, 200)

        T0 = slmpc.problem.OCP.create(model, coupling_iterations=1, coupling_coordinates="mass").coordinates(x)

        def mass():  # the set-up of coupling_coordinates="mass": a step response per joint
            return kernels.mass_blocks(arrays[0], arrays[1], arrays[6], arrays[7], arrays[8], seg, T0, S)

        def iterate_mass(k):  # coupling_coordinates="mass": the set-up is in every call, the difference drops it
            return kernels.cooperate_model(*arrays, seg, lo, hi, z0, np.zeros(0), blocks, var, mask, k, _STALL,
                                           1e-9, 1e-10, 200, T0)

        mass()
        mass_setup = min(_timed(mass) for _ in range(repeats))
        out[n] = {"frozen_ms": 1e3 * frozen, "condensed_setup_ms": 1e3 * condensed_setup,
                  "mass_setup_ms": 1e3 * mass_setup}
        for key, fn in (("", iterate), ("mass_", iterate_mass)):
            runs = {}
            for k in (0, 1, 5):
                fn(k)
                runs[k] = min((_timed(lambda k=k: fn(k)), int(fn(k)[3])) for _ in range(repeats))
            done = max(runs[5][1] - runs[1][1], 1)
            out[n].update({f"{key}per_iteration_ms": 1e3 * max(runs[5][0] - runs[1][0], 0.0) / done,
                           f"{key}iterations_timed": done})
            if not key:
                out[n]["coupled_setup_ms"] = 1e3 * runs[0][0]
    sizes = np.asarray(list(out), dtype=float)
    slope = {key: float(np.polyfit(np.log(sizes), np.log([max(out[n][key], 1e-9) for n in out]), 1)[0])
             for key in TIMES}
    return {"sizes": out, "exponents": slope,
            "per_iteration_fit": {key: _linear_quadratic(sizes, [out[n][key] for n in out])
                                  for key in ("per_iteration_ms", "mass_per_iteration_ms")}}


#: the timed quantities of the scaling section
TIMES = ("frozen_ms", "per_iteration_ms", "mass_per_iteration_ms", "coupled_setup_ms", "condensed_setup_ms",
         "mass_setup_ms")


def _linear_quadratic(sizes: np.ndarray, times) -> dict:
    """``t(N) = a N + b N^2`` fitted to ``times`` by non-negative least squares (relative
    errors: each size weighs alike), and the quadratic term's share of ``t`` at each size:
    how much of an iteration is the coupled model's pass (``O(H nx^2)``, ``nx = 2 N``)."""
    import scipy.optimize

    t = np.asarray(times, dtype=float)
    basis = np.stack([sizes, sizes ** 2], axis=1) / t[:, None]
    (a, b), _ = scipy.optimize.nnls(basis, np.ones_like(t))
    return {"a_ms_per_joint": float(a), "b_ms_per_joint_squared": float(b),
            "quadratic_share": {int(N): float(b * N * N / (a * N + b * N * N)) if a + b > 0 else 0.0 for N in sizes}}


def measure_matrix_free(sizes=(4, 8, 16, 32, 64), repeats: int = 5) -> dict:
    """What a pass linear in N would pay on planar chains of N joints, measured: one
    product with the coupled Fixed-State model applied in ``O(N)`` and never formed
    (``slmpc.models._chain_recursions.fixed_state_product``: a solve with ``D``, a
    product with ``C``; its cosines, factor and gravity made once) against one product with the formed
    exact step ``[Ad, Bd, cd]`` (``2N x (3N + 1)``, what the iterations' passes do), both
    in compiled loops (best of ``repeats``, per product); and how many products the
    exact step takes matrix-free (``_exact_step_products``) at torque level and
    under the inner PD (kp 20, kd 5). ``ratio`` is that count times the matrix-free
    product over the dense one: above 1 the matrix-free pass is the slower."""
    from slmpc.discretization import zoh
    from slmpc.models._chain_recursions import (chain_generators, fixed_state_operator, repeat_dense_product,
                                                repeat_fixed_state_apply)

    out = {}
    for n in sizes:
        arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
        x0 = np.concatenate([np.full(n, -0.3), 0.3 * np.ones(n)])
        l, f, kappa = chain_generators(arm.m, arm.l, arm.lc, arm.inertia)
        A, B, c = arm.factorized(x0)
        Ad, Bd, cd = (v[0] for v in zoh(A[None], B[None], c[None], 0.01))
        step = np.ascontiguousarray(np.concatenate([Ad, Bd, cd[:, None]], axis=1))
        x, u = np.ones(2 * n), np.ones(n)
        v = np.concatenate([x, u, [1.0]])
        count = max(1, int(2e5 / (n * n)))

        c_, s_, w_, h_, lam_, g0_, _ = fixed_state_operator(l, f, kappa, arm._mu, arm.g, x0[:n], x0[n:])

        def free():  # the operator made once, as a control step would; each product allocates nothing
            return repeat_fixed_state_apply(l, f, arm.friction, c_, s_, w_, h_, lam_, g0_, x, u, count)

        def dense():
            return repeat_dense_product(step, v, count)

        free(), dense()
        t_free = min(_timed(free) for _ in range(repeats)) / count
        t_dense = min(_timed(dense) for _ in range(repeats)) / count
        products = {"torque": _exact_step_products(arm, x0, 0.01)[0],
                    "inner PD": _exact_step_products(slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0), x0, 0.01)[0]}
        out[n] = {"matrix_free_product_us": 1e6 * t_free, "dense_product_us": 1e6 * t_dense,
                  "products_per_step": products,
                  "ratio": {k: p * t_free / t_dense for k, p in products.items()}}
    return {"sizes": out, "break_even": _break_even(out)}


def _break_even(sizes: dict) -> dict:
    """Where the matrix-free exact step would catch up, extrapolated: ``t_free = a + b N``
    and ``t_dense = c N^2`` fitted (least squares) to the measured products, the count of
    products a step taken at the largest N (on these chains it does not fall with N), and
    ``N`` solving ``count (a + b N) = c N^2``."""
    N = np.asarray(list(sizes), dtype=float)
    free = np.array([r["matrix_free_product_us"] for r in sizes.values()])
    dense = np.array([r["dense_product_us"] for r in sizes.values()])
    a, b = np.linalg.lstsq(np.stack([np.ones_like(N), N], axis=1), free, rcond=None)[0]
    c = float(dense @ N**2 / (N**2 @ N**2))
    last = sizes[list(sizes)[-1]]["products_per_step"]
    out = {"free_us": [float(a), float(b)], "dense_us_per_N2": c}
    for model, count in last.items():  # c N^2 - count b N - count a = 0, the positive root
        out[model] = float((count * b + np.sqrt((count * b) ** 2 + 4.0 * c * count * a)) / (2.0 * c))
    return out


#: iterations of the conditioning section's gap curves, and the counts its tables report
CURVE = 30
GAPS = (1, 2, 3, 30)


def _block_metric(var, mask, blocks, n: int) -> np.ndarray:
    """The block-diagonal ``(n, n)`` matrix of the joints' ``blocks`` (padding left out)."""
    M = np.zeros((n, n))
    for j in range(var.shape[0]):
        keep = mask[j]
        rows = var[j][keep]
        M[np.ix_(rows, rows)] = np.asarray(blocks[j])[np.ix_(keep, keep)]
    return M


def measure_conditioning(quick: bool = False) -> dict:
    """Per task (``_tasks``), at its start state: ``kappa_P`` (the coupled condensed
    Hessian's condition number), ``kappa_frozen_blocks`` and ``kappa_exact_blocks``
    (its condition number in the metric of the joints' frozen Coupled-Torque Hessians,
    which the iterations use, and of its own diagonal blocks: the generalized
    eigenvalues of ``P v = lambda M v``), ``iterations_per_decade`` (what unconstrained
    block Jacobi with exact line search needs at worst to cut the cost gap tenfold in the
    frozen metric, ``ln 10 / (-2 ln((kappa - 1) / (kappa + 1)))``), and ``gap_after``:
    the cost gap to the centralized box-QP optimum after k cooperative iterations from
    the frozen plan (:func:`slmpc.solvers.cooperative.cooperate`, the compiled solver's
    NumPy oracle), as a share of the frozen plan's gap. Where the model declares its
    input coordinates: ``kappa_mass_blocks``, the condition number of ``P`` in them
    against its own blocks there, and ``mass_gap_after``, the gaps of the iterations of
    ``coupling_coordinates="mass"``."""
    import scipy.linalg

    from slmpc.analysis.jacobi import jacobi, jacobi_rate
    from slmpc.solvers import QPSolver
    from slmpc.solvers.cooperative import block_variables, cooperate, full_plan
    from slmpc.solvers.qp import _kernels, condense

    kernels = _kernels()

    def box(P, q, lo, hi, z0):
        return kernels.box_qp_blocks(np.ascontiguousarray(P), np.ascontiguousarray(q), np.ascontiguousarray(lo),
                                     np.ascontiguousarray(hi), np.array(z0, dtype=float), 1e-10, 1e-12, 500)[0]

    out = {}
    for task, (model, _, q0, qg, mpc, _) in _tasks(quick).items():
        x0, goal = model.goal_state(q0), model.goal_state(qg)
        ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", coupling_iterations=1, **mpc)
        problem = ctrl.build_problem(x0, goal, ctrl.goal_input(goal))
        frozen = QPSolver().solve(dataclasses.replace(problem, coupled=None, iterations=0))
        full = condense(problem.coupled)
        P, q, const, lo, hi = full.P[0], full.q[0], float(full.const[0]), full.lo[0], full.hi[0]
        n = q.size
        var, mask = block_variables(problem.index, problem.segments, model.nu)
        blocks = np.asarray(frozen.info["block_hessians"])
        z0 = np.clip(full_plan(frozen.blocks, n, var[mask], mask.ravel()), lo, hi)
        z_opt = box(P[None], q[None], lo[None], hi[None], z0[None])[0]

        def cost(z):
            return float(0.5 * z @ P @ z + q @ z + const)

        best = cost(z_opt)
        gap0 = cost(z0) - best
        T0 = slmpc.problem.OCP.create(model, coupling_iterations=1, coupling_coordinates="mass").coordinates(x0) \
            if _mass_coordinates(model) else None

        def curve(costs):  # the gap share after 0 ... CURVE iterations (held once the iterations stall)
            costs = list(costs) + [costs[-1]] * (CURVE + 1 - len(costs))
            return [(c - best) / gap0 if gap0 > 0 else 0.0 for c in costs[:CURVE + 1]]

        # one run of CURVE iterations each: the first k of them are the k-iteration run's
        curves = {"cooperative": curve(cooperate(P, q, const, lo, hi, z0, var, mask, CURVE, box, blocks=blocks).costs),
                  "jacobi": curve(jacobi(problem, z0, CURVE, box).costs)}
        if T0 is not None:
            curves["mass"] = curve(cooperate(P, q, const, lo, hi, z0, var, mask, CURVE, box, blocks=blocks,
                                             coordinates=T0).costs)
        gaps, jacobi_gaps = ({k: curves[name][k] for k in GAPS} for name in ("cooperative", "jacobi"))
        mass_gaps = {k: curves["mass"][k] for k in GAPS} if T0 is not None else {}
        own = P[var[:, :, None], var[:, None, :]]
        kappa = {}
        for name, used in (("frozen_blocks", blocks), ("exact_blocks", own)):
            lam = scipy.linalg.eigh(P, _block_metric(var, mask, used, n), eigvals_only=True)
            kappa[name] = float(lam[-1] / lam[0])
        if T0 is not None:  # P in the mass coordinates, against its own blocks there
            T = np.kron(np.eye(problem.segments), T0)
            Pv = T.T @ P @ T
            lam = scipy.linalg.eigh(Pv, _block_metric(var, mask, Pv[var[:, :, None], var[:, None, :]], n),
                                    eigvals_only=True)
            kappa["mass_blocks"] = float(lam[-1] / lam[0])
        lam = np.linalg.eigvalsh(P)
        rate = (kappa["frozen_blocks"] - 1.0) / (kappa["frozen_blocks"] + 1.0)
        # how stiff the coupled Fixed-State model is over one step: a pass that applied it
        # without forming its exponential would need to integrate these modes stably
        modes = np.linalg.eigvals(model.factorized(x0)[0]) * mpc["dt"]
        products = _exact_step_products(model, x0, mpc["dt"])
        out[task] = {"kappa_P": float(lam[-1] / lam[0]), "kappa_frozen_blocks": kappa["frozen_blocks"],
                     "kappa_exact_blocks": kappa["exact_blocks"], "kappa_mass_blocks": kappa.get("mass_blocks"),
                     "mass_gap_after": mass_gaps or None,
                     "iterations_per_decade": float(np.log(10.0) / (-2.0 * np.log(rate))) if rate > 0 else 0.0,
                     "frozen_gap": gap0, "optimum": best, "gap_after": gaps,
                     "jacobi": jacobi_rate(problem), "jacobi_gap_after": jacobi_gaps, "gap_curves": curves,
                     "fastest_mode_per_step": float(np.abs(modes).max()),
                     "euler_growth_per_step": float(np.abs(1.0 + modes).max()),
                     "matrix_free_products_per_step": products[0], "norm_estimate_products": products[1],
                     "bounds_active_at_optimum": int(np.sum((z_opt <= lo + 1e-9) | (z_opt >= hi - 1e-9)))}
    return out


def _exact_step_products(model, x, dt: float) -> tuple[int, int]:
    """``(per_step, estimate)``: how many products with the coupled Fixed-State model
    (at ``x``, ``[[A, B, c], [0, 0, 0]] dt``) one exact prediction step takes when the
    model is only applied, never formed: SciPy's ``expm_multiply`` (Al-Mohy & Higham's
    truncated Taylor series with scaling), counted through a ``LinearOperator``.
    ``per_step`` are the single products of the propagation; ``estimate`` the block
    products of its norm estimates, which one control step could share over the
    horizon."""
    from scipy.sparse.linalg import LinearOperator, expm_multiply

    A, B, c = model.factorized(x)
    nx, nu = B.shape
    M = np.zeros((nx + nu + 1, nx + nu + 1))
    M[:nx, :nx], M[:nx, nx:nx + nu], M[:nx, -1] = A, B, c
    M *= dt
    count = {"single": 0, "block": 0}

    def counted(kind, product):
        def apply(v):
            count[kind] += 1 if v.ndim == 1 else v.shape[1]
            return product(v)
        return apply

    op = LinearOperator(M.shape, matvec=counted("single", lambda v: M @ v), dtype=float,
                        rmatvec=counted("block", lambda v: M.T @ v), matmat=counted("block", lambda V: M @ V),
                        rmatmat=counted("block", lambda V: M.T @ V))
    v = np.concatenate([x, np.asarray(model.equilibrium_input(x), dtype=float), [1.0]])
    expm_multiply(op, v, traceA=float(np.trace(M)))
    return count["single"], count["block"]


def plot_conditioning(conditioning: dict, out_dir) -> Path:
    """The conditioning section's gap curves, a panel per task: the cost gap to the
    centralized optimum, as a share of the frozen plan's, after each iteration from the
    frozen plan, for the cooperative iterations (in the model's inputs and, where the
    model has them, in mass coordinates) and plain Jacobi. Written to
    ``out_dir/iterations.png``."""
    from slmpc.reporting import pyplot, save_figure

    plt = pyplot()
    tasks = list(conditioning)
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.2), sharey=True, squeeze=False)
    styles = {"cooperative": ("cooperative, model's inputs", "C0", "-"),
              "mass": ("cooperative, mass coordinates", "C2", "-"), "jacobi": ("plain Jacobi", "C3", "--")}
    for ax, task in zip(axes[0], tasks):
        for name, gaps in conditioning[task]["gap_curves"].items():
            label, color, line = styles[name]
            ax.semilogy(np.arange(len(gaps)), np.maximum(np.asarray(gaps, dtype=float), 1e-16), line, color=color,
                        label=label)
        ax.axhline(1.0, color="0.6", lw=0.8)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("iterations from the frozen plan")
    axes[0][0].set_ylabel("cost gap / frozen plan's")
    axes[0][0].legend(fontsize=7)
    return save_figure(fig, Path(out_dir) / "iterations.png")


def plot_semi_implicit(semi: dict, out_dir) -> Path:
    """The semi_implicit section against N, log-log: one iteration (left) and the whole
    step with one iteration (right), formed and applied, for each configuration, with a
    line of slope 1 for the eye. Written to ``out_dir/semi_implicit.png``."""
    from slmpc.reporting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    colors = dict(zip(semi["sizes"], ("C0", "C1", "C2")))
    for ax, key, title in ((axes[0], "per_iteration_ms", "one cooperative iteration"),
                           (axes[1], "step_ms", "whole step, one iteration (median)")):
        for name, per in semi["sizes"].items():
            N = np.array([float(n) for n in per])
            for model, line, label in (("fixed_state", "--", "formed"), ("semi_implicit", "-", "applied, O(N)")):
                ax.loglog(N, [per[n][model][key] for n in per], line, marker="o", ms=3, color=colors[name],
                          label=f"{name}: {label}")
        ref = np.array([N[0], N[-1]])
        lowest = min(min(r[m][key] for m in ("fixed_state", "semi_implicit")) for r in semi["sizes"][name].values())
        ax.loglog(ref, lowest * ref / ref[0], ":", color="0.5", label="slope 1")
        ax.set(title=title, xlabel="joints N", ylabel="ms")
    axes[0].legend(fontsize=6)
    return save_figure(fig, Path(out_dir) / "semi_implicit.png")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def measure_semi_implicit(sizes=(4, 8, 16, 32, 64, 128, 256), repeats: int = 5, steps: int = 30) -> dict:
    """``coupling_model="semi_implicit"`` against ``"fixed_state"`` on planar chains of N
    joints (m 1, l 0.3, lc 0.15, inertia 0.01, friction 0.1; H 50, S 10, dt 0.01; from q =
    -0.3, q' = 0.3 toward q = 0.2): under the inner PD (kp 20, kd 5) in the model's inputs,
    and at torque level (``Q_f = Q``) in the mass coordinates, with bounds +-150 N m and
    without.

    Per configuration and model: ``per_iteration_ms`` (the compiled iterations, 5 less
    1 over the iterations run, best of ``repeats``), ``setup_ms`` (what the iterations
    need first: the formed model's exact discretization, and in the mass coordinates its
    step response per joint, ``mass_blocks``; or the applied model's operator, ``O(N)``,
    and its double-integrator blocks, ``chain_mass_blocks``), and the whole control step
    with one iteration (``MPC.step`` from the same state, ``steps`` calls: median and
    p99). Fits: exponents in N and ``a N + b N^2`` per iteration (N <= 64, the issue's
    range, and all sizes)."""
    from slmpc.models._chain_pass import chain_mass_blocks
    from slmpc.solvers.cooperative import _STALL, block_variables
    from slmpc.solvers.qp import _kernels, segment_layout

    kernels = _kernels()
    # at +-150 N m the bounds bind from N = 32 on (each iteration then adds the box best
    # responses and their pass); without bounds every N does the same work an iteration
    configs = {"inner PD, input coordinates": ("input", True, 0.0), "torque, mass coordinates": ("mass", False, 150.0),
               "torque, mass coordinates, unbounded": ("mass", False, np.inf)}
    out = {name: {} for name in configs}
    for n in sizes:
        arm = slmpc.robots.planar_chain(n, m=1.0, l=0.3, lc=0.15, inertia=0.01, friction=0.1)
        x = np.concatenate([np.full(n, -0.3), 0.3 * np.ones(n)])
        goal = np.concatenate([np.full(n, 0.2), np.zeros(n)])
        for name, (coordinates, pd, bound) in configs.items():
            model = slmpc.robots.inner_pd(arm, kp=20.0, kd=5.0) if pd else arm
            bounds = {} if pd else {"u_min": -bound, "u_max": bound}
            row = {}
            for coupling in ("fixed_state", "semi_implicit"):
                ctrl = slmpc.MPC(model, linearization="coupled_torque", solver="qp", dt=0.01, horizon=50, segments=10,
                                 Q=[100.0] * n + [1.0] * n, R=0.01, coupling_iterations=1, coupling_model=coupling,
                                 coupling_coordinates=coordinates, **bounds)
                ocp, data = ctrl.ocp, ctrl.data
                arrays = ocp.direct_step(data, x, goal)
                frozen = ctrl.solver.solve_direct((*arrays[:7], None), data)
                blocks = np.ascontiguousarray(frozen.info["block_hessians"])
                coupled = arrays[7]
                _, _, _, x0, x_refs, u_refs, Q, R, Q_f, lo1, hi1, T0 = coupled
                S = ocp.segments
                seg = segment_layout(ocp.horizon, S)[0]
                lo, hi = np.tile(lo1[0], S), np.tile(hi1[0], S)
                var, mask = block_variables(data.index, S, n)
                z0 = np.ascontiguousarray(frozen.u.reshape(-1))
                ref = (x0[0], x_refs[0], u_refs[0], Q[0], R[0], Q_f[0], seg, lo, hi, z0, np.zeros(0), blocks, var,
                       mask)
                if coupling == "semi_implicit":
                    step = coupled[0]

                    def iterate(k, step=step, ref=ref):
                        return kernels.cooperate_chain(step.chain, *ref, k, _STALL, 1e-9, 1e-10, 200, step.mass)

                    def setup(step=step, x0=x0, Q_f=Q_f, seg=seg, S=S, data=data, ocp=ocp):
                        chain = data.chain_coupling.operator(x0[0], None, data.r_diag, ocp.dt)
                        if step.mass:
                            chain_mass_blocks(chain, np.diag(ocp.Q).copy(), Q_f[0], seg, S)
                else:
                    Ad, Bd, cd = coupled[:3]
                    formed = (np.ascontiguousarray(Ad[0]), np.ascontiguousarray(Bd[0]), np.ascontiguousarray(cd[0]))
                    T = np.zeros((0, 0)) if T0 is None else T0

                    def iterate(k, formed=formed, ref=ref, T=T):
                        return kernels.cooperate_model(*formed, *ref, k, _STALL, 1e-9, 1e-10, 200, T)

                    factorization = ocp.model.factorized(x)  # the frozen step's: not the iterations' set-up
                    u_goal = ctrl.goal_input(goal)

                    def setup(ocp=ocp, data=data, formed=formed, Q=Q, R=R, Q_f=Q_f, seg=seg, T=T, S=S,
                              factorization=factorization, u_goal=u_goal):
                        ocp._coupled_compiled(data, data.coupled_index, x, u_goal, None, factorization)
                        if T.shape[0]:
                            kernels.mass_blocks(*formed[:2], Q[0], R[0], Q_f[0], seg, T, S)

                runs = {}
                for k in (1, 5):
                    iterate(k)
                    runs[k] = min((_timed(lambda k=k: iterate(k)), int(iterate(k)[3])) for _ in range(repeats))
                done = max(runs[5][1] - runs[1][1], 1)
                setup()
                ctrl.reset()
                times = []
                for _ in range(steps):
                    t0 = time.perf_counter()
                    ctrl.step(x, goal)
                    times.append(time.perf_counter() - t0)
                times = 1e3 * np.asarray(times[2:])
                row[coupling] = {"per_iteration_ms": 1e3 * max(runs[5][0] - runs[1][0], 0.0) / done,
                                 "iterations_timed": done, "setup_ms": 1e3 * min(_timed(setup) for _ in range(repeats)),
                                 "step_ms": float(np.median(times)), "step_p99_ms": float(np.percentile(times, 99))}
            f, a = row["fixed_state"], row["semi_implicit"]
            row["per_iteration_ratio"] = a["per_iteration_ms"] / f["per_iteration_ms"]
            row["step_ratio"] = row["semi_implicit"]["step_ms"] / row["fixed_state"]["step_ms"]
            out[name][n] = row
    fits = {}
    for name, per in out.items():
        N = np.asarray(list(per), dtype=float)
        fits[name] = {}
        for coupling in ("fixed_state", "semi_implicit"):
            for key in ("per_iteration_ms", "setup_ms", "step_ms"):
                t = np.array([per[n][coupling][key] for n in per])
                small = N <= 64
                fits[name][f"{coupling}_{key}_exponent"] = float(np.polyfit(np.log(N), np.log(np.maximum(t, 1e-9)),
                                                                           1)[0])
                fits[name][f"{coupling}_{key}_exponent_to_64"] = float(np.polyfit(
                    np.log(N[small]), np.log(np.maximum(t[small], 1e-9)), 1)[0])
            t = [per[n][coupling]["per_iteration_ms"] for n in per]
            fits[name][f"{coupling}_per_iteration_fit_to_64"] = _linear_quadratic(N[N <= 64], np.asarray(t)[N <= 64])
            fits[name][f"{coupling}_per_iteration_fit"] = _linear_quadratic(N, t)
    return {"sizes": out, "fits": fits}


SECTIONS = ("convergence", "scaling", "conditioning", "matrix_free", "semi_implicit")


def run(quick: bool = False, progress=None, sections=SECTIONS) -> dict:
    """The ``sections`` asked for; ``{"convergence": ..., "scaling": ..., "conditioning": ...}``
    with the machine."""
    from slmpc.reporting import machine_info

    measure = {"convergence": lambda: measure_convergence(quick, progress),
               "scaling": lambda: measure_scaling((4, 8) if quick else (4, 8, 16, 32, 64), 2 if quick else 5),
               "conditioning": lambda: measure_conditioning(quick),
               "matrix_free": lambda: measure_matrix_free((4, 8) if quick else (4, 8, 16, 32, 64), 2 if quick else 5),
               "semi_implicit": lambda: measure_semi_implicit((4, 8) if quick else (4, 8, 16, 32, 64, 128, 256),
                                                              2 if quick else 5, 6 if quick else 30)}
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ValueError(f"sections has {unknown}, expected some of {list(SECTIONS)}")
    return {"quick": quick, "machine": machine_info(), **{name: measure[name]() for name in sections}}


def rows(result: dict) -> list[list[str]]:
    """Table rows of the convergence section: task, controller and its figures."""
    table = []
    for task, per in result["convergence"].items():
        for name, r in per.items():
            table.append([task, name, f"{r['final_error']:.3g}", "yes" if r["reached"] else "no",
                          f"{r['cost_vs_taylor']:.3g}", f"{r['step_ms']:.2f}", str(r["fallbacks"])])
    return table


COLUMNS = ("task", "controller", "final error [rad]", "reached", "cost / Taylor's", "step [ms]", "fallbacks")


def main(argv=None) -> dict:
    """Command line of ``benchmarks/bench_coupled.py``: run, write the JSON, print the tables."""
    import argparse

    from rich.console import Console

    from slmpc.reporting import Progress, print_table, write_results

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--section", action="append", choices=SECTIONS,
                        help="only these (repeatable); they replace theirs in the results JSON")
    args = parser.parse_args(argv)
    sections = tuple(args.section or SECTIONS)
    total = sum(len(_controllers(t[0], ga=name.endswith("inner PD"))) for name, t in _tasks(args.quick).items()) \
        if "convergence" in sections else 0
    with Progress(sys.stderr.isatty(), transient=True) as bar, bar.task("coupled torque", total):
        result = run(args.quick, bar, sections)
    args.out.mkdir(parents=True, exist_ok=True)
    path = write_results(args.out / ("coupled_quick.json" if args.quick else "coupled.json"), result,
                         args.section and sections)
    console = Console()
    if "convergence" in result:
        print_table(console, "Frozen and iterated Coupled Torque (QP)", COLUMNS, rows(result), left=(0, 1))
    if "scaling" in result:
        _print_scaling(console, result["scaling"])
    if "matrix_free" in result:
        free = [[str(n), f"{r['matrix_free_product_us']:.3f}", f"{r['dense_product_us']:.3f}"]
                + [f"{r['products_per_step'][k]} ({r['ratio'][k]:.3g}x)" for k in ("torque", "inner PD")]
                for n, r in result["matrix_free"]["sizes"].items()]
        even = result["matrix_free"]["break_even"]
        free.append(["break-even N (extrapolated)", "", ""] + [f"{even[k]:.0f}" for k in ("torque", "inner PD")])
        print_table(console, "The coupled model applied in O(N), not formed: one product, and an exact step's",
                    ("N", "matrix-free product [us]", "dense product [us]", "torque: products a step (time vs dense)",
                     "inner PD: products a step (time vs dense)"), free)
    if "semi_implicit" in result:
        _print_semi_implicit(console, result["semi_implicit"])
        console.print(f"wrote {plot_semi_implicit(result['semi_implicit'], args.out)}")
    if "conditioning" in result:
        _print_conditioning(console, result["conditioning"])
        console.print(f"wrote {plot_conditioning(result['conditioning'], args.out)}")
    console.print(f"wrote {path}")
    return result


def _print_scaling(console, scaling: dict) -> None:
    from slmpc.reporting import print_table

    fit = scaling["per_iteration_fit"]
    scale = [[str(n)] + [f"{r[key]:.3f}" for key in TIMES]
             + [f"{fit[key]['quadratic_share'][int(n)]:.2f}" for key in ("per_iteration_ms", "mass_per_iteration_ms")]
             for n, r in scaling["sizes"].items()]
    scale.append(["exponent"] + [f"{scaling['exponents'][key]:.2f}" for key in TIMES] + ["", ""])
    print_table(console, "Time against N (one step problem, best of repeats)",
                ("N", "frozen step [ms]", "per iteration [ms]", "mass: per iteration [ms]", "iterations' set-up [ms]",
                 "condensed set-up [ms]", "mass coordinates' set-up [ms]", "N^2 share of an iteration",
                 "mass: N^2 share"), scale)


def _print_semi_implicit(console, semi: dict) -> None:
    from slmpc.reporting import print_table

    for name, per in semi["sizes"].items():
        table = []
        for n, r in per.items():
            f, a = r["fixed_state"], r["semi_implicit"]
            table.append([str(n), f"{f['per_iteration_ms']:.4f}", f"{a['per_iteration_ms']:.4f}",
                          f"{r['per_iteration_ratio']:.2f}", f"{f['setup_ms']:.3f}", f"{a['setup_ms']:.3f}",
                          f"{f['step_ms']:.3f} / {f['step_p99_ms']:.3f}",
                          f"{a['step_ms']:.3f} / {a['step_p99_ms']:.3f}",
                          f"{r['step_ratio']:.2f}"])
        fit = semi["fits"][name]
        table.append(["exponent (N <= 64)"] + [f"{fit[f'{c}_per_iteration_ms_exponent_to_64']:.2f}"
                                               for c in ("fixed_state", "semi_implicit")]
                     + ["", f"{fit['fixed_state_setup_ms_exponent_to_64']:.2f}",
                        f"{fit['semi_implicit_setup_ms_exponent_to_64']:.2f}",
                        f"{fit['fixed_state_step_ms_exponent_to_64']:.2f}",
                        f"{fit['semi_implicit_step_ms_exponent_to_64']:.2f}", ""])
        print_table(console, f"coupling_model: formed Fixed State against semi-implicit applied in O(N) ({name})",
                    ("N", "formed: per iteration [ms]", "applied: per iteration [ms]", "ratio", "formed: set-up [ms]",
                     "applied: set-up [ms]", "formed: step, k = 1 [ms] (median / p99)",
                     "applied: step [ms] (median / p99)", "step ratio"), table)


def _print_conditioning(console, conditioning: dict) -> None:
    from slmpc.reporting import print_table

    cond = []
    for task, r in conditioning.items():
        mass = r.get("mass_gap_after")
        cond.append([task, f"{r['kappa_P']:.3g}", f"{r['kappa_frozen_blocks']:.3g}", f"{r['kappa_exact_blocks']:.3g}",
                     f"{r['iterations_per_decade']:.3g}"] + [f"{r['gap_after'][k]:.2g}" for k in (1, 3, 30)]
                    + ([f"{r['kappa_mass_blocks']:.3g}"] + [f"{mass[k]:.2g}" for k in (1, 3)] if mass else ["-"] * 3))
    print_table(console, "Why the iterations hold or not: the coupled Hessian against the joints' blocks (start state)",
                ("task", "kappa(P)", "kappa, frozen blocks", "kappa, P's blocks", "iterations / decade",
                 "gap after 1", "after 3", "after 30", "kappa, mass coordinates", "mass: gap after 1", "after 3"),
                cond, left=(0,))
    jac = [[task, f"{r['jacobi']['spectral_radius']:.4g}", f"{r['jacobi']['relaxed_radius']:.4g}",
            f"{r['jacobi']['relaxation']:.3g}", f"{r['jacobi']['iterations_per_decade']:.3g}"]
           + [f"{r['jacobi_gap_after'][k]:.2g}" for k in (1, 3, 30)] for task, r in conditioning.items()]
    print_table(console, "Plain Jacobi along the prediction (each joint its own cost; slmpc.analysis.jacobi)",
                ("task", "spectral radius", "best relaxed radius", "relaxation", "iterations / decade",
                 "gap after 1", "after 3", "after 30"), jac, left=(0,))
    stiff = [[task, f"{r['fastest_mode_per_step']:.3g}", f"{r['euler_growth_per_step']:.3g}",
              str(r["matrix_free_products_per_step"]), str(r["norm_estimate_products"])]
             for task, r in conditioning.items()]
    print_table(console, "The coupled Fixed-State model over one step",
                ("task", "max |lambda| dt", "explicit Euler: max |1 + lambda dt|",
                 "exact step, matrix-free: products", "its norm estimates: products"), stiff, left=(0,))


if __name__ == "__main__":
    main()
