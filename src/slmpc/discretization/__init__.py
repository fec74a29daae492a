"""Discretization of a linearized model over one MPC step ``dt``.

- ``"euler"``: explicit Euler, ``x+ = (I + dt A) x + dt B u + dt c`` (what section 5.2
  counts).
- ``"zoh"``: the exact step for an input held constant over ``dt``, by the matrix
  exponential of the augmented matrix ``[[A, B, c], [0, 0, 0]]``. Unlike the thesis's
  analytic solutions (4.3)/(4.5) it needs no ``A^-1``, which does not exist without an
  inner PD (docs/thesis-errata.md, E11).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import checked_keywords, positive_float
from ..errors import ArgumentTypeError, unknown_option
from ..linearization.blocks import AffineBlocks, BlockIndex
from ._expm import expm


@dataclass(frozen=True)
class DiscreteBlocks:
    """``x[k+1] = Ad x[k] + Bd u[k] + cd`` per block: ``(J, ns, ns)``, ``(J, ns, nb)``, ``(J, ns)``.

    ``applied``: the same model in a form applied without the matrices, where one is
    kept (iterated Coupled Torque's ``coupling_model="semi_implicit"``:
    :class:`~slmpc.problem.chain_coupling.SemiImplicitStep`), else ``None``."""

    Ad: np.ndarray
    Bd: np.ndarray
    cd: np.ndarray
    index: BlockIndex
    dt: float
    method: str
    applied: object = None


def euler(A, B, c, dt):
    """Explicit Euler on stacked blocks."""
    eye = np.broadcast_to(np.eye(A.shape[-1]), A.shape)
    return eye + dt * A, dt * B, dt * c


#: block size from which :func:`zoh` exponentiates by blocks (``_block_expm``): below it
#: the whole augmented matrix is as cheap (Coupled Torque's 2-state joints)
BLOCK_FORM_SIZE = 4


def zoh(A, B, c, dt):
    """Exact zero-order-hold step on stacked blocks via ``expm([[A, B, c], [0, 0, 0]] dt)``.

    One compiled call for the whole stack (a Coupled-Torque step has one small block per
    joint), agreeing with :func:`scipy.linalg.expm` to rounding: for blocks of
    ``BLOCK_FORM_SIZE`` states or more, scaling and squaring with Padé [13/13] on the
    blocks of the augmented matrix (``slmpc.discretization._block_expm``: its products
    cost ``ns^2 (ns + nb + 1)``, a third of the whole matrix's on the 7-joint chain);
    below, Padé [6/6] on the whole augmented matrix (``slmpc.discretization._expm``).
    """
    ns, nb = A.shape[-1], B.shape[-1]
    if ns >= BLOCK_FORM_SIZE and A.ndim == 3:
        from ._block_expm import PADE13, zoh_stack

        G = np.concatenate([B, np.asarray(c, dtype=float)[..., None]], axis=-1)
        E = zoh_stack(np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(G, dtype=float), float(dt), PADE13)
        return E[..., :ns], E[..., ns: ns + nb], E[..., -1]
    size = ns + nb + 1
    aug = np.zeros(A.shape[:-2] + (size, size))
    aug[..., :ns, :ns] = A
    aug[..., :ns, ns : ns + nb] = B
    aug[..., :ns, -1] = c
    aug *= dt
    E = expm(aug)
    return E[..., :ns, :ns], E[..., :ns, ns : ns + nb], E[..., :ns, -1]


DISCRETIZATIONS = {"euler": euler, "zoh": zoh}


@checked_keywords
def discretize(lin: AffineBlocks, dt: float, method: str = "zoh") -> DiscreteBlocks:
    """Discretize every block of ``lin`` over ``dt`` seconds by ``method``."""
    if not isinstance(lin, AffineBlocks):
        raise ArgumentTypeError(f"lin must be the AffineBlocks of slmpc.linearize, got {type(lin).__name__}")
    if not isinstance(method, str) or method not in DISCRETIZATIONS:
        raise unknown_option("discretization", method, DISCRETIZATIONS)
    dt = positive_float(dt, "dt", allow_zero=True)
    Ad, Bd, cd = DISCRETIZATIONS[method](lin.A, lin.B, lin.c, dt)
    return DiscreteBlocks(np.ascontiguousarray(Ad), np.ascontiguousarray(Bd), np.ascontiguousarray(cd),
                          lin.index, dt, method)
