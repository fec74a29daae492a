"""Coupled Torque that holds on coupled arms: cooperative iterations over the joints.

The thesis's Coupled Torque (eq. 4.4) freezes every joint's coupling at ``x_start`` and
``u_start`` and solves the joints apart. On a strongly coupled chain the frozen coupling
is wrong within a fraction of the horizon and the plan with it. The cooperative
distributed-MPC scheme of Stewart, Venkat, Rawlings, Wright & Pannocchia (2010,
"Cooperative distributed model predictive control") keeps the per-joint structure and
removes the error: starting from the frozen-coupling plan, every iteration

1. gives each joint the *whole* coupled cost (the Fixed-State linearization of the full
   model at ``x_start``, condensed to ``1/2 z'P z + q'z``) as a function of its own
   inputs only, the other joints' plans held: a small box QP per joint, all of them
   independent (solved at once, batched over the joints);
2. moves to the best point of the segment between the present plan and the joints'
   best responses taken together: ``z + alpha d`` with ``d`` the stacked best
   responses' steps and ``alpha`` in ``[0, 1]`` minimizing the quadratic exactly.

Each best response lowers the cost in its own inputs, so ``d`` is a descent direction
and the coupled cost never increases; the equal-weights convex combination of Stewart
et al. is the point ``alpha = 1 / J`` of the same segment, so this step is at least as
good. Every plan is a convex combination of feasible plans, so bounds hold throughout.
The iterates approach the centralized (Fixed-State QP) optimum.

Each joint's best response takes the coupled cost's gradient and, as its curvature, the
Hessian of its own frozen-coupling block (the Coupled-Torque QP solved just before: the
joint alone, as the thesis decouples it). Any positive definite choice keeps every step a
descent step and the centralized optimum the only fixed point; the exact choice, the
coupled Hessian's own blocks, needs the coupled problem condensed (what a failed frozen
solve falls back to). The compiled solver never condenses the coupled problem: each
iteration's gradient and curvature come from one adjoint pass over the coupled model
(``O(H nx^2)``, ``_qp_kernels.cooperate_model``); :func:`cooperate` here, on the
condensed ``P``, is its NumPy oracle. Under ``coupling_model="semi_implicit"`` the pass
is over a planar chain's coupled model applied in ``O(N)`` a step
(``_qp_kernels.cooperate_chain``, :mod:`slmpc.problem.chain_coupling`), and the mass
coordinates' blocks are :func:`double_integrator_blocks`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: a step ``alpha`` below this, or a cost change below this share, ends the iteration early
_STALL = 1e-12


@dataclass
class CooperativeResult:
    """The outcome of the iterations.

    Attributes
    ----------
    z : (n,) array
        The plan, ``z[s nu + i] = U[s, i]``.
    costs : list of float
        The coupled cost before the first iteration and after each one (non-increasing).
    steps : list of float
        The convex step ``alpha`` of each iteration.
    iterations : int
        Iterations run (fewer than asked when the plan stopped changing).
    """

    z: np.ndarray
    costs: list
    steps: list
    iterations: int


def block_variables(index, segments: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """``(var (J, S nb), mask)``: the full plan's index of each block variable
    ``(s, b) -> s nu + inputs[j, b]`` (0 where padding, ``mask`` False there)."""
    inputs = index.inputs  # (J, nb), -1 = padding
    J, nb = inputs.shape
    s = np.arange(segments)[None, :, None]
    var = s * nu + np.maximum(inputs, 0)[:, None, :]
    mask = np.broadcast_to((inputs >= 0)[:, None, :], var.shape)
    return var.reshape(J, segments * nb), mask.reshape(J, segments * nb)


def full_plan(blocks: np.ndarray, n: int, targets: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """A plan in the block layout ``(J, S, nb)`` as the full plan ``(n,)``, ``n = S nu``
    (what ``LinearProblem.to_full`` gives, flattened; padding dropped).

    ``targets, sources``: ``var[mask]`` and ``mask.ravel()`` of :func:`block_variables`,
    made once per layout (the iterated step calls this every step).
    """
    plan = np.zeros(n)
    plan[targets] = np.asarray(blocks, dtype=float).reshape(-1)[sources]
    return plan


def cooperate(P: np.ndarray, q: np.ndarray, const: float, lo: np.ndarray, hi: np.ndarray, z0: np.ndarray,
              var: np.ndarray, mask: np.ndarray, iterations: int, box_solver,
              blocks: np.ndarray | None = None, coordinates: np.ndarray | None = None,
              mass_blocks: np.ndarray | None = None) -> CooperativeResult:
    """Run ``iterations`` cooperative iterations from the plan ``z0``.

    Parameters
    ----------
    P : (n, n) array; q : (n,) array; const : float
        The coupled condensed cost ``1/2 z'P z + q'z + const``.
    lo, hi : (n,) arrays
        Bounds of the plan.
    z0 : (n,) array
        The start (the frozen-coupling plan), inside the bounds.
    var, mask : (J, m) arrays
        Each joint's variables in the plan (:func:`block_variables`).
    iterations : int
    box_solver : callable
        ``(P (J, m, m), q (J, m), lo, hi, z0) -> z (J, m)``: the batched box QP.
    blocks : (J, m, m) array, optional
        The Hessian each joint gives its own inputs in its best response (Coupled
        Torque's, the joint alone: what the solver passes); default ``P``'s diagonal
        blocks (the exact best response). Any positive definite choice keeps the
        cost non-increasing and the centralized optimum as the only fixed point.
    coordinates : (nu, nu) array, optional
        ``T0`` of ``coupling_coordinates="mass"`` (one input per joint, ``var[j, s] =
        s nu + j``): each iteration first steps every joint by Newton's step on its own
        block of the Hessian in ``v`` (``z = (I_S kron T0) v``), along an exact line
        search cut where the plan meets a bound; where the cut binds, the box best
        responses' step too (not without ``blocks``), and the lower of the two
        (``_qp_kernels.cooperate_model`` compiled).
    mass_blocks : (nu, S, S) array, optional
        The joints' Hessians in ``v`` for those Newton steps; default the exact ones
        (``T' P T``'s own blocks). :func:`double_integrator_blocks` gives those of
        ``coupling_model="semi_implicit"`` (``_qp_kernels.cooperate_chain`` compiled).
    """
    z = np.clip(np.asarray(z0, dtype=float), lo, hi)
    J, m = var.shape
    # each joint's own block of the Hessian (constant over the iterations); padding is a
    # unit-Hessian variable held at zero by its bounds
    own = P[var[:, :, None], var[:, None, :]] if blocks is None else np.asarray(blocks, dtype=float)
    Pb = own * (mask[:, :, None] & mask[:, None, :])
    pad = ~mask
    Pb[:, np.arange(m), np.arange(m)] += pad
    lob = np.where(mask, lo[var], 0.0)
    hib = np.where(mask, hi[var], 0.0)

    def cost(v):
        return float(0.5 * v @ P @ v + q @ v + const)

    boxed = blocks is not None or coordinates is None
    if coordinates is not None:
        T = np.kron(np.eye(m), np.asarray(coordinates, dtype=float))
        Pv = T.T @ P @ T
        mass = [Pv[np.ix_(var[j], var[j])] for j in range(J)] if mass_blocks is None else list(mass_blocks)
    costs, steps = [cost(z)], []
    done = 0
    for _ in range(iterations):
        g = P @ z + q
        alpha, slope, curvature, cut, d = 0.0, 0.0, 0.0, True, None
        if coordinates is not None:  # the joints' Newton steps in v, cut at the bounds
            gv = T.T @ g
            dv = np.zeros_like(z)
            for j in range(J):
                dv[var[j]] = -np.linalg.solve(mass[j], gv[var[j]])
            d = T @ dv
            curvature, slope = float(d @ P @ d), float(g @ d)
            if curvature > 0.0 and slope < 0.0:
                exact = -slope / curvature
                with np.errstate(divide="ignore", invalid="ignore"):
                    room = np.where(d > 0, (hi - z) / d, np.where(d < 0, (lo - z) / d, np.inf))
                alpha = min(exact, max(float(room.min()), 0.0))
                cut = alpha < exact
                alpha = alpha if alpha >= _STALL else 0.0
        if boxed and cut:
            zb = np.where(mask, z[var], 0.0)
            # joint j's own cost with the others held: 1/2 v'P_jj v + (g_j - P_jj z_j)'v
            qb = np.where(mask, g[var], 0.0) - np.einsum("jab,jb->ja", Pb, zb)
            best = box_solver(Pb, qb, lob, hib, zb)
            d_box = np.zeros_like(z)
            np.add.at(d_box, var[mask], (best - zb)[mask])
            curvature_b, slope_b = float(d_box @ P @ d_box), float(g @ d_box)
            alpha_b = min(1.0, -slope_b / curvature_b) if curvature_b > 0.0 and slope_b < 0.0 else 0.0
            alpha_b = alpha_b if alpha_b >= _STALL else 0.0
            if alpha_b > 0.0 and (alpha == 0.0 or alpha_b * slope_b + 0.5 * alpha_b**2 * curvature_b
                                  < alpha * slope + 0.5 * alpha**2 * curvature):
                alpha, d = alpha_b, d_box
        if alpha == 0.0:
            break
        z = np.clip(z + alpha * d, lo, hi)  # inside the bounds already (a convex combination, or cut)
        done += 1
        costs.append(cost(z))
        steps.append(alpha)
        if costs[-2] - costs[-1] <= _STALL * max(1.0, abs(costs[-2])):
            break
    return CooperativeResult(z, costs, steps, done)


def double_integrator_blocks(T0: np.ndarray, Q: np.ndarray, R: np.ndarray, Q_f: np.ndarray, seg: np.ndarray,
                             S: int, dt: float, friction: np.ndarray) -> np.ndarray:
    """Each joint's Hessian in the mass coordinates ``v`` (``z = (I_S kron T0) v``) as its
    own double integrator in ``p = T0' q``, formed densely: ``(nu, S, S)``, NumPy.

    With ``T0 = chol(D0)`` the frozen chain without its Coriolis term is ``p'' = v - T0^-1
    F_v T0^-T p'``; the block of joint ``j`` is its damped double integrator's (damping
    ``c_j = (T0^-1 F_v T0^-T)_jj``, stepped semi-implicitly: ``p'+ = (p' + dt v) / (1 + dt
    c_j)``, ``p+ = p + dt p'+``) under the ``(j, j)`` entries of ``T0^-1 Q T0^-T``
    (positions, rates; ``Q_f``'s likewise, with its cross term) and of ``T0' R T0``, in
    the cost's convention (``2 (sum_(0<k<H) e'Q e + e_H'Q_f
    e_H) + 2 n_s`` times the input weight). The oracle of
    ``slmpc.models._chain_pass.chain_mass_blocks``, which makes the same in ``O(N)``.
    """
    n = T0.shape[0]
    H = seg.shape[0]
    Ti = np.linalg.inv(T0)

    def inner(W):
        return np.diag(Ti @ W @ Ti.T)

    wq, wv = inner(Q[:n, :n]), inner(Q[n:, n:])
    fq, fqv, fv = inner(Q_f[:n, :n]), inner(Q_f[:n, n:]), inner(Q_f[n:, n:])
    wr = np.diag(T0.T @ R @ T0)
    damping = inner(np.diag(np.asarray(friction, dtype=float)))
    steps = np.bincount(seg, minlength=S).astype(float)
    out = np.empty((n, S, S))
    for j in range(n):
        Gp, Gv = np.zeros((H + 1, S)), np.zeros((H + 1, S))
        for s in range(S):
            pp = pv = 0.0
            for k in range(H):
                pv = (pv + dt * (seg[k] == s)) / (1.0 + dt * damping[j])
                pp += dt * pv
                Gp[k + 1, s], Gv[k + 1, s] = pp, pv
        Kq, Kv = Gp[1:H].T @ Gp[1:H], Gv[1:H].T @ Gv[1:H]
        gp, gv = Gp[H], Gv[H]
        term = fq[j] * np.outer(gp, gp) + fqv[j] * (np.outer(gp, gv) + np.outer(gv, gp)) + fv[j] * np.outer(gv, gv)
        out[j] = 2.0 * (wq[j] * Kq + wv[j] * Kv + term) + 2.0 * np.diag(steps) * wr[j]
    return out
