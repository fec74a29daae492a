"""Flop counts of the exact QP's step: condensing and solving the box QP.

The conventions of :mod:`slmpc.analysis.flops`: a multiplication, an addition or a
subtraction is one flop (a square root too); nothing is fused.

Condensing (:func:`condensing_flops`) counts what the compiled kernel
``slmpc.solvers._qp_kernels.condense_blocks`` executes: per block, a forward
recursion over the ``H + 1`` prediction steps that carries the sensitivities ``G_k``
only on the columns of the segments already entered (``ncol_k = nb (seg(k - 1) + 1)``
columns at step ``k``), adds ``2 G_k' W f_k`` to ``q`` and the upper triangle of
``2 G_k' W G_k`` to ``P``, and skips the exact zeros of ``W`` (``Q`` or ``Q_f``) and
of ``Ad`` in the products with ``G`` (as the kernel does). Per block, at step ``k``
(``ncol`` columns, ``z(M)`` the nonzeros of ``M``):

- ``f = x - x_ref``: ``ns``; ``W f``: ``2 ns^2``; ``W G``: ``2 z(W) ncol``;
  the constant: ``2 ns``;
- ``q += 2 G' W f`` and ``P += 2 G' W G`` (upper triangle): ``ns (1 + 3 ncol + ncol (ncol + 1))``;
- for ``k < H`` the input cost on the step's segment, ``2 nb + nb (nb + 1) + 1``, and
  the propagation ``x <- A x + c``, ``G <- A G + B E_s``: ``2 ns^2 + 2 z(A) ncol' + ns nb``
  (``ncol'`` the columns after the step's segment entered);

plus ``2 nb^2 + 2 nb`` once for ``R u_ref``.

The solve (:func:`box_qp_solve_flops`) is counted as the least work of an exact solve,
whatever the method: one Cholesky factorization of the Hessian on the optimum's free
variables and its two triangular solves, with the right-hand side that the bounded
variables give. Every exact method ends with such a step (the batched solver's last
Newton step, DAQP's final working set); the iterations that find the active set are
the methods' own and are not counted, so one count serves every backend and GFLOP/s
compare like with like (a faster backend has proportionally more GFLOP/s).
"""

from __future__ import annotations

import numpy as np

from .._validate import positive_int


def _nonzeros(M: np.ndarray) -> np.ndarray:
    return np.count_nonzero(np.asarray(M), axis=(-2, -1))


def condensing_flops(problem) -> int:
    """Flops the compiled kernel executes to condense ``problem``'s blocks.

    Parameters
    ----------
    problem : LinearProblem

    Returns
    -------
    int
        Summed over the blocks (see the module docstring).
    """
    from ..problem import segment_of_step

    m = problem.model
    ns, nb = problem.x0.shape[1], problem.block_inputs
    H = problem.horizon
    seg = segment_of_step(H, problem.segments)
    # columns of G entered before step k, k = 0 .. H
    ncol = np.concatenate([[0], nb * (seg + 1)])
    nz_Q, nz_Qf, nz_A = _nonzeros(problem.Q), _nonzeros(problem.Q_f), _nonzeros(m.Ad)
    per_step = lambda c: ns + 2 * ns * ns + 2 * ns + ns * (1 + 3 * c + c * (c + 1))  # noqa: E731
    body = sum(per_step(int(c)) for c in ncol)  # independent of the block but for W's nonzeros
    total = 0
    for j in range(problem.n_blocks):
        weights = 2 * nz_Q[j] * int(ncol[:H].sum()) + 2 * nz_Qf[j] * int(ncol[H])
        inputs = H * (2 * nb + nb * (nb + 1) + 1)
        propagate = H * (2 * ns * ns + ns * nb) + 2 * nz_A[j] * int(ncol[1:].sum())
        total += body + weights + inputs + propagate + 2 * nb * nb + 2 * nb
    return int(total)


def box_qp_solve_flops(n: int, free: int) -> int:
    """Flops of the last exact step of a box QP of ``n`` variables, ``free`` of them
    off their bounds at the optimum: a Cholesky factorization of the ``free x free``
    Hessian (``m^3/3 + m^2/2 + m/6``), the right-hand side ``q_F + P_FB z_B``
    (``2 m (n - m)``) and two triangular solves (``2 m^2``).

    Parameters
    ----------
    n : int
    free : int
        ``0 <= free <= n``.

    Returns
    -------
    int
    """
    n = positive_int(n, "n")
    m = int(free)
    if not 0 <= m <= n:
        from ..errors import ParameterError

        raise ParameterError(f"free must be between 0 and n = {n}, got {free}")
    return (2 * m**3 + 3 * m**2 + m) // 6 + 2 * m * (n - m) + 2 * m * m


__all__ = ["box_qp_solve_flops", "condensing_flops"]
