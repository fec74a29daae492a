"""Fixed State (4.2), Coupled Torque (4.4) and Taylor linearizations."""

from __future__ import annotations

import numpy as np

from .._validate import as_array, checked_keywords
from ..errors import ArgumentTypeError, unknown_option
from ..models.base import Model
from .blocks import AffineBlocks, BlockIndex, full_block, partition_blocks


def _start(model: Model, x_start, u_start):
    """Checked ``(x_start (nx,), u_start (nu,))``; a non-finite or misshapen start is a typed error."""
    if not isinstance(model, Model):
        raise ArgumentTypeError(f"model must be an slmpc Model, got {type(model).__name__}")
    x = as_array(x_start, "x_start", (model.nx,))
    u = model.equilibrium_input(x) if u_start is None else as_array(u_start, "u_start", (model.nu,))
    return x, u


def _given_factorization(model: Model, factorization) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A caller's ``(A, B, c)`` checked against the model's sizes."""
    shapes = ((model.nx, model.nx), (model.nx, model.nu), (model.nx,))
    try:
        A, B, c = (np.asarray(m, dtype=float) for m in factorization)
    except (TypeError, ValueError):
        raise ArgumentTypeError(f"factorization must be the model's (A, B, c), got {type(factorization).__name__}") \
            from None
    for name, arr, shape in zip("ABc", (A, B, c), shapes):
        if arr.shape != shape:
            raise ArgumentTypeError(f"factorization {name} has shape {arr.shape}, expected {shape}")
    return A, B, c


@checked_keywords
def fixed_state(model: Model, x_start, u_start=None, factorization=None) -> AffineBlocks:
    """Eq. (4.2): ``x' = A(x_start) x + B(x_start) u + c(x_start)``, one block.

    ``u_start`` is unused (kept for a uniform signature). ``factorization``: the
    model's ``(A, B, c)`` at ``x_start`` when the caller has it already."""
    x, u = _start(model, x_start, u_start)
    A, B, c = model.factorized(x) if factorization is None else _given_factorization(model, factorization)
    return AffineBlocks(A[None], B[None], c[None], full_block(model.nx, model.nu), model.nx, model.nu,
                        "fixed_state", x, u)


@checked_keywords
def coupled_torque(model: Model, x_start, u_start=None, index: BlockIndex | None = None,
                   factorization=None) -> AffineBlocks:
    """Eq. (4.4): each joint keeps its own blocks of ``A(x_start)``, ``B(x_start)``; the
    coupling ``A_nondiag x_start + B_nondiag u_start`` (+ ``c``) becomes a constant.

    Parameters
    ----------
    model : Model
        Any model; its ``partition`` says which states and inputs each joint owns.
    x_start : (nx,) array
    u_start : (nu,) array, optional
        The input being applied when the step starts (default: the equilibrium
        input at ``x_start``).
    index : BlockIndex, optional
        The partition's block layout, ``partition_blocks(model.partition)``: a
        controller makes it once at set-up and passes it every step.
    factorization : tuple, optional
        The model's ``(A, B, c)`` at ``x_start`` when the caller has it already.
    """
    x, u = _start(model, x_start, u_start)
    A, B, c = model.factorized(x) if factorization is None else _given_factorization(model, factorization)
    if index is None:
        index = partition_blocks(model.partition)
    elif not isinstance(index, BlockIndex) or index.n_blocks != len(model.partition):
        raise ArgumentTypeError(f"index must be the BlockIndex of the model's {len(model.partition)}-block "
                                f"partition (partition_blocks(model.partition)), got {type(index).__name__}")
    Ab = index.gather_matrix(A, "x", "x")
    Bb = index.gather_matrix(B, "x", "u")
    # coupling: the full A x_s + B u_s minus what each joint's own blocks produce
    own = np.einsum("jik,jk->ji", Ab, index.gather_state(x)) + np.einsum("jik,jk->ji", Bb, index.gather_input(u))
    cb = index.gather_state(A @ x + B @ u + c) - own
    cb = np.where(index.states >= 0, cb, 0.0)
    return AffineBlocks(Ab, Bb, cb, index, model.nx, model.nu, "coupled_torque", x, u)


@checked_keywords
def taylor(model: Model, x_start, u_start=None) -> AffineBlocks:
    """First-order Taylor expansion of ``f`` at ``(x_start, u_start)``, one block:
    ``x' = J_x x + J_u u + (f(x_s, u_s) - J_x x_s - J_u u_s)``."""
    x, u = _start(model, x_start, u_start)
    f, Jx, Ju = model.taylor_terms(x, u)
    c = f - Jx @ x - Ju @ u
    return AffineBlocks(Jx[None], Ju[None], c[None], full_block(model.nx, model.nu), model.nx, model.nu,
                        "taylor", x, u)


LINEARIZATIONS = {"fixed_state": fixed_state, "coupled_torque": coupled_torque, "taylor": taylor}


@checked_keywords
def linearize(model: Model, x_start, u_start=None, method: str = "coupled_torque") -> AffineBlocks:
    """Linearize ``model`` at ``x_start`` by ``method`` (one of ``LINEARIZATIONS``)."""
    try:
        scheme = LINEARIZATIONS[method]
    except (KeyError, TypeError):
        raise unknown_option("linearization", method, LINEARIZATIONS) from None
    return scheme(model, x_start, u_start)
