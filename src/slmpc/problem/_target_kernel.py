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
def offset_target(u_0, S, d, lo, hi, inputs, out, refs):
    """``out = min(max(u_0 + S d, lo), hi)`` (``u_0, lo, hi, out (nu,)``, ``S (nu, nd)``,
    ``d (nd,)``; ``lo <= hi``) and the same by blocks, ``refs[j, 0, b] = out[inputs[j, b]]``
    (``inputs (J, nb)``, -1 = padding, which gets 0; ``refs (J, 1, nb)``). Returns whether
    ``u_0 + S d`` is finite (the outputs are then incomplete)."""
    nu, nd = S.shape
    for i in range(nu):
        acc = u_0[i]
        for j in range(nd):
            acc += S[i, j] * d[j]
        if not np.isfinite(acc):
            return False
        out[i] = min(max(acc, lo[i]), hi[i])
    J, nb = inputs.shape
    for j in range(J):
        for b in range(nb):
            r = inputs[j, b]
            refs[j, 0, b] = out[r] if r >= 0 else 0.0
    return True
