"""Block storage of linear models: one padded block per joint group.

Blocks of unequal size are padded to a common size. A padded state has zero rows
and columns in ``A``, zero rows in ``B`` and ``c``, starts at zero and stays zero
(under Euler and under the exact step alike); a padded input has a zero column in
``B`` and is fixed to zero by its bounds. Padding therefore changes nothing, and
every block can be rolled out in one batched operation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..models.base import JointBlock


@dataclass(frozen=True)
class BlockIndex:
    """Index maps of a padded block layout.

    Attributes
    ----------
    states : (J, ns) int array
        ``states[j, i]`` is the full-state index of block ``j``'s ``i``-th state, or
        -1 for padding.
    inputs : (J, nb) int array
        The same for inputs.
    names : tuple of str
    """

    states: np.ndarray
    inputs: np.ndarray
    names: tuple[str, ...]

    def __post_init__(self):
        # gathers are the hot path of every Coupled-Torque step: their flat indices
        # and padding masks are made once per layout, on first use
        object.__setattr__(self, "_gathers", {})

    @property
    def n_blocks(self) -> int:
        return self.states.shape[0]

    def gather_state(self, x: np.ndarray) -> np.ndarray:
        """``(..., nx)`` -> ``(..., J, ns)`` with zeros in padding."""
        return self._gather_vector(x, "x")

    def gather_input(self, u: np.ndarray) -> np.ndarray:
        """``(..., nu)`` -> ``(..., J, nb)`` with zeros in padding."""
        return self._gather_vector(u, "u")

    def _gather_vector(self, v, kind: str) -> np.ndarray:
        gather = self._gathers.get(kind)
        if gather is None:
            idx = self.states if kind == "x" else self.inputs
            gather = self._gathers[kind] = (np.maximum(idx, 0), idx >= 0, bool((idx >= 0).all()))
        flat, mask, dense = gather
        # take along the last axis is v[..., flat] without the fancy-indexing set-up
        out = np.asarray(v, dtype=float).take(flat, axis=-1)
        return out if dense else np.where(mask, out, 0.0)

    def scatter_state(self, xb: np.ndarray, nx: int) -> np.ndarray:
        """``(..., J, ns)`` -> ``(..., nx)``."""
        return self._scatter_vector(xb, "x", nx)

    def scatter_input(self, ub: np.ndarray, nu: int) -> np.ndarray:
        return self._scatter_vector(ub, "u", nu)

    def _scatter_vector(self, vb, kind: str, n: int) -> np.ndarray:
        key = ("scatter", kind, n)
        order = self._gathers.get(key)
        if order is None:  # the one-block layout in order (Fixed State, Taylor): a reshape
            idx = self.states if kind == "x" else self.inputs
            order = self._gathers[key] = (idx.shape[0] == 1 and idx.shape[1] == n
                                          and bool(np.array_equal(idx[0], np.arange(n))))
        if order:
            vb = np.asarray(vb, dtype=float)
            return vb.reshape(vb.shape[:-2] + (n,)).copy()
        return _scatter(vb, self.states if kind == "x" else self.inputs, n)

    def gather_matrix(self, M: np.ndarray, rows: str, cols: str) -> np.ndarray:
        """Per-block sub-matrices ``M[rows_j][:, cols_j]``, ``(J, r, c)``, zero-padded.

        ``rows`` and ``cols`` are ``"x"`` (state indices) or ``"u"`` (input indices).
        """
        M = np.asarray(M, dtype=float)
        key = (rows, cols, M.shape)
        gather = self._gathers.get(key)
        if gather is None:
            r = self.states if rows == "x" else self.inputs
            c = self.states if cols == "x" else self.inputs
            flat = np.maximum(r, 0)[:, :, None] * M.shape[1] + np.maximum(c, 0)[:, None, :]
            mask = (r >= 0)[:, :, None] & (c >= 0)[:, None, :]
            gather = self._gathers[key] = (flat, mask, bool(mask.all()))
        flat, mask, dense = gather
        out = M.ravel().take(flat)
        return out if dense else np.where(mask, out, 0.0)


def _scatter(vb, idx, n):
    vb = np.asarray(vb, dtype=float)
    out = np.zeros(vb.shape[:-2] + (n,))
    mask = idx >= 0
    out[..., idx[mask]] = vb[..., mask]
    return out


def partition_blocks(partition: tuple[JointBlock, ...]) -> BlockIndex:
    """The padded layout of a joint partition."""
    ns = max(len(b.states) for b in partition)
    nb = max(max((len(b.inputs) for b in partition), default=0), 1)
    states = -np.ones((len(partition), ns), dtype=np.int64)
    inputs = -np.ones((len(partition), nb), dtype=np.int64)
    for j, b in enumerate(partition):
        states[j, : len(b.states)] = b.states
        inputs[j, : len(b.inputs)] = b.inputs
    return BlockIndex(states, inputs, tuple(b.name for b in partition))


def full_block(nx: int, nu: int) -> BlockIndex:
    """One block holding every state and input (Fixed State, Taylor)."""
    return BlockIndex(np.arange(nx)[None, :], np.arange(nu)[None, :], ("all",))


@dataclass(frozen=True)
class AffineBlocks:
    """A continuous affine model ``x' = A x + B u + c`` stored by blocks.

    Attributes
    ----------
    A : (J, ns, ns) array
    B : (J, ns, nb) array
    c : (J, ns) array
    index : BlockIndex
    nx, nu : int
    method : str
        The linearization that produced it.
    x_start : (nx,) array
    u_start : (nu,) array
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    index: BlockIndex
    nx: int
    nu: int
    method: str
    x_start: np.ndarray
    u_start: np.ndarray

    def full(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The equivalent full matrices ``(A (nx, nx), B (nx, nu), c (nx,))``."""
        A = np.zeros((self.nx, self.nx))
        B = np.zeros((self.nx, self.nu))
        c = np.zeros(self.nx)
        for j in range(self.index.n_blocks):
            s = self.index.states[j][self.index.states[j] >= 0]
            i = self.index.inputs[j][self.index.inputs[j] >= 0]
            A[np.ix_(s, s)] = self.A[j][: len(s), : len(s)]
            B[np.ix_(s, i)] = self.B[j][: len(s), : len(i)]
            c[s] = self.c[j][: len(s)]
        return A, B, c

    def __call__(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Evaluate the linear model on full vectors: ``(nx,), (nu,) -> (nx,)``."""
        A, B, c = self.full()
        return A @ x + B @ u + c
