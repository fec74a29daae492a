"""Flop counts of the exact QP's step: condensing and solving the box QP.

The conventions of :mod:`slmpc.analysis.flops`: a multiplication, an addition or a
subtraction is one flop (a square root too); nothing is fused.

Condensing (:func:`condensing_flops`) counts what the compiled kernel
``slmpc.solvers._qp_kernels.condense_blocks`` executes (its backward recursion), per
block (``m = ns + nb``, ``L`` the segments' lengths, ``Lmax`` the longest, ``n = S nb``):

- once, for ``i < Lmax``: ``Q Phi_i`` (``2 ns^2 m``), the upper triangle of
  ``M_{i+1} = M_i + Phi_i' Q Phi_i`` (``ns m (m + 1)``), ``Phi_{i+1} = A Phi_i + [0, B]``
  and ``d_{i+1} = A d_i + c`` (``2 ns^2 m + ns nb + 2 ns^2``);
- forward, per segment: ``M_L + L R`` (``2 nb^2``); per step of it the linear term and
  the constant (``ns + m (2 ns + 1) + 2 ns^2 + 2 ns + 2 nb^2 + 3 nb``), under a fixed
  goal only for a segment whose length differs from the one before (the kernel keeps
  the last segment's cost for a run of equal lengths); then the
  segment's constant into the total (``1``); ``My t + lin``
  (``2 ns m``), ``t'(My t + 2 lin)`` (``3 ns``) and the free response's next state
  (``2 ns^2``); then the terminal cost (``ns + 2 ns^2 + 2 ns``);
- backward, per segment: ``V [Phi_x, Gamma]`` (``2 ns^2 m``), ``K`` and the diagonal
  block (``2 nb ns m + nb^2``), the gradient (``nb (2 ns + 1)``), the adjoint
  (``2 ns^2``), ``V <- M_xx + Phi_x' V Phi_x`` (``2 ns^3``) and its symmetrization
  (``ns (ns - 1)``);
- below the diagonal, ``S (S - 1) / 2`` blocks of ``nb^2 (2 ns + 1)``, and the carried
  products: with one segment length the powers ``Phi_x^k Gamma`` (``2 (S - 2) ns^2 nb``),
  otherwise ``(S - 1) (S - 2) / 2`` products ``Y Phi_x`` (``2 nb ns^2``).

Matrices are counted dense (the kernel skips exact zeros of ``M_L``, ``A^L`` and
``G``, which these dense products rarely have).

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

    ns, nb = problem.x0.shape[1], problem.block_inputs
    H, S = problem.horizon, problem.segments
    lengths = np.bincount(segment_of_step(H, S), minlength=S)
    m = ns + nb
    setup = int(lengths.max()) * (2 * ns * ns * m + ns * m * (m + 1) + 2 * ns * ns * m + ns * nb + 2 * ns * ns)
    per_step = ns + m * (2 * ns + 1) + 2 * ns * ns + 2 * ns + 2 * nb * nb + 3 * nb
    fixed = problem.x_refs.shape[1] == 1 and problem.u_refs.shape[1] == 1
    made = [not (fixed and s > 0 and lengths[s] == lengths[s - 1]) for s in range(S)]
    forward = sum((2 * nb * nb + int(L) * per_step if new else 0) + 1 + 2 * ns * m + 3 * ns + 2 * ns * ns
                  for L, new in zip(lengths, made))
    terminal = ns + 2 * ns * ns + 2 * ns
    backward = S * (2 * ns * ns * m + 2 * nb * ns * m + nb * nb + nb * (2 * ns + 1) + 2 * ns * ns + 2 * ns**3
                    + ns * (ns - 1))
    pairs = S * (S - 1) // 2
    below = pairs * nb * nb * (2 * ns + 1)
    if np.all(lengths == lengths[0]):
        below += 2 * max(S - 2, 0) * ns * ns * nb
    else:
        below += (S - 1) * (S - 2) // 2 * 2 * nb * ns * ns
    return int(problem.n_blocks * (setup + forward + terminal + backward + below))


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
