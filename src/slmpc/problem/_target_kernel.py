"""The offset-free target input in one compiled call (Numba).

Under an estimated joint disturbance ``d`` every step moves the goal's equilibrium
input to ``clip(u_0 + S d)`` (:meth:`slmpc.problem.OCP.target`, with ``(u_0, S)`` the
goal's :meth:`~slmpc.models.base.Model.equilibrium_sensitivity`). In NumPy that is a
product, a sum, two clips and a finiteness test: five calls whose overhead is most of
an offset-free step's extra time. Here it is one.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def offset_target(u_0, S, d, lo, hi, out):
    """``out = min(max(u_0 + S d, lo), hi)`` (``u_0, lo, hi, out (nu,)``, ``S (nu, nd)``,
    ``d (nd,)``; ``lo <= hi``). Returns whether ``u_0 + S d`` is finite (``out`` is then
    incomplete)."""
    nu, nd = S.shape
    for i in range(nu):
        acc = u_0[i]
        for j in range(nd):
            acc += S[i, j] * d[j]
        if not np.isfinite(acc):
            return False
        out[i] = min(max(acc, lo[i]), hi[i])
    return True
