"""The plain Jacobi iteration over the joints, measured: why iterated Coupled Torque is cooperative.

The simplest way to let the thesis's Coupled Torque (eq. 4.4) see its coupling move is a
Jacobi iteration: solve every joint apart on its own model, recompute each joint's
coupling along the plan's *predicted* trajectory (time-varying over the horizon instead
of frozen at ``x_start``, ``u_start``), and solve again. With the coupling from an
``O(N)`` inverse-dynamics pass, each such iteration is linear in ``N``. Its fixed point,
though, is where every joint is content with its *own* cost given the others' plans (a
Nash point of the joints), not the coupled optimum, and nothing makes it contract.

This module states that iteration exactly in the linearized setting of one control step,
so that it can be measured rather than argued. Joint ``j`` keeps its Coupled-Torque block
(``x_j = x_free_j + G_j z_j``, cost ``1/2 z_j'P_j z_j + q_j'z_j``, condensed); the
coupling is whatever makes the block reproduce the coupled (Fixed-State) model's
prediction of the last plan, ``d_j = X_j(z) - (x_free_j + G_j z_j)`` per prediction step,
held while joint ``j`` re-plans:

    z_j+ = argmin_{lo <= v <= hi} 1/2 v'P_j v + (q_j + 2 sum_k G_jk' W_jk d_jk)'v,

with ``W_jk`` the block's weight at step ``k`` (``Q``, ``Q_f`` at the last). The
iteration is affine in the plan where no bound binds: :func:`jacobi_map` gives its matrix,
whose spectral radius is the rate (above one it diverges), and the best rate any fixed
relaxation ``z <- (1 - w) z + w z+`` reaches. :func:`jacobi` runs it, bounds included,
and reports the coupled cost at each iterate, which is free to rise.

The iterated Coupled Torque the controller runs (:mod:`slmpc.solvers.cooperative`)
gives every joint the whole coupled cost instead and steps along the joints' responses
together, so its cost never rises; what it pays is the coupled model's sensitivities, an
``O(H nx^2)`` pass an iteration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import positive_int
from ..errors import ParameterError, ShapeError
from ..solvers.cooperative import block_variables
from ..solvers.qp import condense


@dataclass
class JacobiResult:
    """The iterates of :func:`jacobi`.

    Attributes
    ----------
    plans : list of (n,) arrays
        The start and each iterate, in the full plan's layout ``z[s nu + i] = U[s, i]``.
    costs : list of float
        The coupled (centralized) cost of each plan: not monotone in general.
    """

    plans: list
    costs: list


class _Layout:
    """The condensed blocks and the coupled model of one iterated Coupled-Torque step."""

    def __init__(self, problem):
        if problem.coupled is None:
            raise ParameterError("problem has no coupled model; build it with coupling_iterations >= 1 "
                                 f"(got iterations={problem.iterations})")
        self.blocks = condense(problem)  # (J, ...) the joints' own Coupled-Torque blocks
        self.full = condense(problem.coupled)  # one block: the coupled Fixed-State model
        J, Hp1, ns, m = self.blocks.G.shape
        self.H, self.S, self.nu = Hp1 - 1, problem.segments, problem.nu
        self.n = self.S * self.nu
        self.var, self.mask = block_variables(problem.index, self.S, self.nu)
        self.states = problem.index.states  # (J, ns), -1 = padding
        # each block's weight at every prediction step (Q for 0 < k < H, Q_f at H, none at 0)
        W = np.zeros((J, Hp1, ns, ns))
        W[:, 1:self.H] = problem.Q[:, None]
        W[:, self.H] = problem.Q_f
        self.W = W
        self.P = self.full.P[0]
        self.q = self.full.q[0]
        self.const = float(self.full.const[0])

    def cost(self, z: np.ndarray) -> float:
        return float(0.5 * z @ self.P @ z + self.q @ z + self.const)

    def gather(self, z: np.ndarray) -> np.ndarray:
        """The full plan ``(n,)`` as block plans ``(J, m)`` (zero in padding)."""
        return np.where(self.mask, z[self.var], 0.0)

    def coupled_states(self, z: np.ndarray) -> np.ndarray:
        """The coupled prediction of plan ``z`` gathered by blocks: ``(J, H + 1, ns)``."""
        X = self.full.x_free[0] + self.full.G[0] @ z  # (H + 1, nx)
        return np.where(self.states[:, None, :] >= 0, X[:, np.maximum(self.states, 0)].transpose(1, 0, 2), 0.0)

    def linear_terms(self, z: np.ndarray) -> np.ndarray:
        """Each joint's linear term with the coupling held along ``z``'s prediction: ``(J, m)``."""
        zb = self.gather(z)
        own = self.blocks.x_free + np.einsum("jkan,jn->jka", self.blocks.G, zb)
        d = self.coupled_states(z) - own
        return self.blocks.q + 2.0 * np.einsum("jkan,jkab,jkb->jn", self.blocks.G, self.W, d)

    def scatter(self, zb: np.ndarray, z: np.ndarray) -> np.ndarray:
        out = z.copy()
        out[self.var[self.mask]] = zb[self.mask]
        return out


def jacobi(problem, z0: np.ndarray, iterations: int, box_solver=None) -> JacobiResult:
    """Run ``iterations`` plain Jacobi iterations along the prediction from the plan ``z0``.

    Parameters
    ----------
    problem : LinearProblem
        An iterated Coupled-Torque step (``coupled`` set: what ``MPC.build_problem``
        makes with ``coupling_iterations >= 1``).
    z0 : (n,) array
        The start, ``n = S nu``.
    iterations : int
    box_solver : callable, optional
        ``(P (J, m, m), q (J, m), lo, hi, z0) -> z (J, m)``: the joints' box QPs. Default
        none: the bounds are ignored (the affine iteration of :func:`jacobi_map`).

    Returns
    -------
    JacobiResult
    """
    iterations = positive_int(iterations, "iterations", minimum=0)
    lay = _Layout(problem)
    z = np.asarray(z0, dtype=float).copy()
    if z.shape != (lay.n,):
        raise ShapeError(f"z0 has shape {z.shape}, expected ({lay.n},) for {lay.S} segments of {lay.nu} inputs")
    plans, costs = [z.copy()], [lay.cost(z)]
    for _ in range(iterations):
        z = _iterate(lay, z, box_solver)
        plans.append(z)
        costs.append(lay.cost(z))
    return JacobiResult(plans, costs)


def _iterate(lay: _Layout, z: np.ndarray, box_solver=None) -> np.ndarray:
    """One Jacobi iteration from the plan ``z``: every joint's best response at once."""
    qb = lay.linear_terms(z)
    if box_solver is None:
        zb = -np.linalg.solve(lay.blocks.P, qb[..., None])[..., 0]
    else:
        zb = np.asarray(box_solver(lay.blocks.P, qb, lay.blocks.lo, lay.blocks.hi, lay.gather(z)), dtype=float)
    return lay.scatter(zb, z)


def jacobi_map(problem) -> tuple[np.ndarray, np.ndarray]:
    """The unconstrained Jacobi iteration as an affine map ``z+ = M z + h``.

    Parameters
    ----------
    problem : LinearProblem
        As :func:`jacobi`.

    Returns
    -------
    M : (n, n) array
    h : (n,) array
    """
    lay = _Layout(problem)
    eye = np.eye(lay.n)
    h = _iterate(lay, np.zeros(lay.n))
    # affine: the columns are the responses to unit plans, less h
    M = np.stack([_iterate(lay, eye[i]) - h for i in range(lay.n)], axis=1)
    return M, h


def jacobi_rate(problem) -> dict:
    """How fast the unconstrained Jacobi iteration contracts at this step.

    Returns
    -------
    dict
        ``spectral_radius`` of :func:`jacobi_map`'s ``M`` (above 1: it diverges),
        ``relaxed_radius`` and ``relaxation``: the smallest radius of ``(1 - w) I + w M``
        over ``w`` in ``(0, 1]`` (a grid of 1000) and its ``w``, and
        ``iterations_per_decade`` at the relaxed radius (``inf`` where it does not
        contract).
    """
    M, _ = jacobi_map(problem)
    lam = np.linalg.eigvals(M)
    omegas = np.linspace(1e-3, 1.0, 1000)
    radii = np.abs(1.0 - omegas[:, None] + omegas[:, None] * lam[None]).max(axis=1)
    best = int(np.argmin(radii))
    relaxed = float(radii[best])
    return {"spectral_radius": float(np.abs(lam).max()), "relaxed_radius": relaxed,
            "relaxation": float(omegas[best]),
            "iterations_per_decade": _per_decade(relaxed)}


def _per_decade(radius: float) -> float:
    """Iterations to cut an error tenfold at a rate ``radius`` (0 where one is exact)."""
    if radius >= 1.0:
        return float("inf")
    return float(np.log(10.0) / -np.log(radius)) if radius > 0.0 else 0.0


__all__ = ["JacobiResult", "jacobi", "jacobi_map", "jacobi_rate"]
