"""The Coupled-Torque step model in one compiled call (Numba).

Every Coupled-Torque control step turns the model's factorization at the measured
state into per-joint blocks (eq. 4.4: each joint's own blocks of ``A``, ``B``, the
coupling frozen as a constant) and discretizes each block over ``dt``. In NumPy that is
some thirty small array operations (gathers, two einsums, the augmented matrices of the
exponential, four finiteness checks), most of their time call overhead for blocks of
2 x 2. Here it is one call over the same arithmetic: the gathers and the coupling are
plain loops, and the exponential is :func:`slmpc.discretization._expm._expm_one`
itself, so ``Ad``, ``Bd``, ``cd`` are those of :func:`slmpc.discretization.zoh` on the
same blocks (the coupling sums may round differently from BLAS's).

:func:`slmpc.linearization.coupled_torque` followed by
:func:`slmpc.discretization.zoh` (or ``euler``) stays the reference: the tests compare
both, and :meth:`slmpc.problem.OCP.discrete_model` takes the reference path whenever
this kernel reports a non-finite value, so that the error raised names the stage and
matrix exactly as before.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..discretization import BLOCK_FORM_SIZE
from ..discretization._block_expm import PADE13, zoh_augmented
from ..discretization._expm import _PADE6, _expm_one
from ..models._chain_ct import chain_coupled_torque_blocks

#: status codes of :func:`coupled_torque_step`
OK, NON_FINITE_START, NON_FINITE_LINEARIZATION, NON_FINITE_DISCRETIZATION = 0, 1, 2, 3
#: discretization methods, as the kernel's ``method`` argument
METHODS = {"zoh": 0, "euler": 1}
PADE6 = _PADE6


@njit(cache=True)
def coupled_torque_step(A, B, c, x, u, extra, force, states, inputs, dt, method, coef, coef13, freeze=True):
    """Eq. (4.4)'s blocks of ``x' = A x + B u + c`` at ``(x, u)`` and their discretization.

    With ``freeze=False`` each block's constant is the model's own ``c`` (no coupling
    frozen into it): on the one-block layout, Fixed State's step model (eq. 4.2).

    Parameters
    ----------
    A : (nx, nx) array
    B : (nx, nu) array
    c : (nx,) array
        The model's factorization at ``x``.
    x : (nx,) array
        The state the coupling is frozen at.
    u : (nu,) array
        The input being applied (the coupling's input).
    extra : (nx,) array
        A constant added to every block's affine term before discretizing (the joint
        disturbance's ``F d``; zeros without one); not part of the returned ``cb``.
    force : (nu,) or (0,) array
        A joint force that enters as the input does, added as ``B force`` to ``extra``
        (the disturbance of a model whose ``F`` is ``B diag(s)``: ``force = s d``,
        :meth:`~slmpc.models.base.Model.joint_force_scale`; no ``F`` made); empty for none.
    states, inputs : (J, ns), (J, nb) int arrays
        The block index maps (-1 = padding).
    dt : float
    method : int
        ``METHODS["zoh"]`` (the exact step) or ``METHODS["euler"]``.
    coef : (7,) array
        The Padé [6/6] coefficients (``PADE6``): the whole augmented matrix of blocks
        under ``BLOCK_FORM_SIZE`` states, as :func:`slmpc.discretization.zoh` does.
    coef13 : (14,) array
        The Padé [13/13] coefficients (``PADE13``): the augmented matrix of larger
        blocks by its blocks (``_block_expm.zoh_augmented``), as ``zoh`` does too.

    Returns
    -------
    Ab : (J, ns, ns) array
    Bb : (J, ns, nb) array
    cb : (J, ns) array
        Each joint's own blocks and its frozen coupling ``(A x + B u + c) - Ab x_j -
        Bb u_j`` (zero in padding), without ``extra``.
    Ad : (J, ns, ns) array
    Bd : (J, ns, nb) array
    cd : (J, ns) array
        The blocks with ``cb + extra`` discretized over ``dt``.
    status : int
        ``OK``, or the first stage that held a non-finite value: ``NON_FINITE_START``
        (``x`` or ``u``), ``NON_FINITE_LINEARIZATION`` (``Ab``, ``Bb`` or ``cb + extra``),
        ``NON_FINITE_DISCRETIZATION``; the outputs are then incomplete.
    """
    J, ns = states.shape
    nb = inputs.shape[1]
    nx, nu = x.shape[0], u.shape[0]
    Ab = np.zeros((J, ns, ns))
    Bb = np.zeros((J, ns, nb))
    cb = np.zeros((J, ns))
    Ad = np.zeros((J, ns, ns))
    Bd = np.zeros((J, ns, nb))
    cd = np.zeros((J, ns))
    for i in range(nx):
        if not np.isfinite(x[i]):
            return Ab, Bb, cb, Ad, Bd, cd, NON_FINITE_START
    for i in range(nu):
        if not np.isfinite(u[i]):
            return Ab, Bb, cb, Ad, Bd, cd, NON_FINITE_START
    if force.shape[0] > 0:
        total = np.empty(nx)  # extra + B force
        for i in range(nx):
            acc = extra[i]
            for k in range(nu):
                acc += B[i, k] * force[k]
            total[i] = acc
        extra = total
    finite = True
    for j in range(J):
        for a in range(ns):
            r = states[j, a]
            if r < 0:
                continue  # padded state: zero row
            # the full right-hand side of this state, and this joint's own share of it
            full = 0.0
            for k in range(nx):
                full += A[r, k] * x[k]
            for k in range(nu):
                full += B[r, k] * u[k]
            full += c[r]
            own = 0.0
            for b in range(ns):
                s = states[j, b]
                if s >= 0:
                    Ab[j, a, b] = A[r, s]
                    own += A[r, s] * x[s]
            own_u = 0.0
            for b in range(nb):
                s = inputs[j, b]
                if s >= 0:
                    Bb[j, a, b] = B[r, s]
                    own_u += B[r, s] * u[s]
            cb[j, a] = full - (own + own_u) if freeze else c[r]
            # what is discretized: cb + extra, made again where needed (the same sum)
            if not np.isfinite(cb[j, a] + extra[r]):
                finite = False
            for b in range(ns):
                if not np.isfinite(Ab[j, a, b]):
                    finite = False
            for b in range(nb):
                if not np.isfinite(Bb[j, a, b]):
                    finite = False
    if not finite:
        return Ab, Bb, cb, Ad, Bd, cd, NON_FINITE_LINEARIZATION
    cbx = np.zeros((J, ns))  # what is discretized: cb + extra (zero in padding)
    for j in range(J):
        for a in range(ns):
            r = states[j, a]
            if r >= 0:
                cbx[j, a] = cb[j, a] + extra[r]
    status = discretize_blocks(Ab, Bb, cbx, states, dt, method, coef, coef13, Ad, Bd, cd)
    return Ab, Bb, cb, Ad, Bd, cd, status


@njit(cache=True)
def discretize_blocks(Ab, Bb, cbx, states, dt, method, coef, coef13, Ad, Bd, cd):
    """Each block ``x' = Ab x + Bb u + cbx`` discretized over ``dt`` into ``Ad``, ``Bd``,
    ``cd`` (as :func:`slmpc.discretization.zoh` or ``euler`` on the stacked blocks;
    padded states, ``states < 0``, stay zero); returns ``OK`` or
    ``NON_FINITE_DISCRETIZATION``. Arguments as :func:`coupled_torque_step`'s."""
    J, ns = states.shape
    nb = Bb.shape[2]
    if method == 1:
        for j in range(J):
            for a in range(ns):
                for b in range(ns):
                    Ad[j, a, b] = (1.0 if a == b else 0.0) + dt * Ab[j, a, b]
                for b in range(nb):
                    Bd[j, a, b] = dt * Bb[j, a, b]
                r = states[j, a]
                cd[j, a] = dt * cbx[j, a] if r >= 0 else 0.0
    elif ns >= BLOCK_FORM_SIZE:  # by the blocks of the augmented matrix, as zoh does
        Ablk = np.zeros((ns, ns))
        G = np.zeros((ns, nb + 1))
        out = np.empty((ns, ns + nb + 1))
        for j in range(J):
            for a in range(ns):
                r = states[j, a]
                for b in range(ns):
                    Ablk[a, b] = Ab[j, a, b] if r >= 0 else 0.0
                for b in range(nb):
                    G[a, b] = Bb[j, a, b] if r >= 0 else 0.0
                G[a, nb] = cbx[j, a] if r >= 0 else 0.0
            zoh_augmented(Ablk, G, dt, coef13, out)  # NaN where non-finite: caught below
            for a in range(ns):
                for b in range(ns):
                    Ad[j, a, b] = out[a, b]
                for b in range(nb):
                    Bd[j, a, b] = out[a, ns + b]
                cd[j, a] = out[a, ns + nb]
    else:
        # the augmented matrix [[A, B, c], [0, 0, 0]] dt of each block, as zoh builds it
        m = ns + nb + 1
        work = np.empty((6, m, m))  # one allocation for the exponential's six buffers
        M, E, P, T, N, D = work[0], work[1], work[2], work[3], work[4], work[5]
        for j in range(J):
            M[:, :] = 0.0
            for a in range(ns):
                r = states[j, a]
                if r < 0:
                    continue  # padded state: zero row
                for b in range(ns):
                    M[a, b] = Ab[j, a, b] * dt
                for b in range(nb):
                    M[a, ns + b] = Bb[j, a, b] * dt
                M[a, m - 1] = cbx[j, a] * dt
            for a in range(m):
                for b in range(m):
                    if not np.isfinite(M[a, b]):
                        return NON_FINITE_DISCRETIZATION
            _expm_one(M, E, P, T, N, D, coef)
            for a in range(ns):
                for b in range(ns):
                    Ad[j, a, b] = E[a, b]
                for b in range(nb):
                    Bd[j, a, b] = E[a, ns + b]
                cd[j, a] = E[a, m - 1]
    for j in range(J):
        for a in range(ns):
            if not np.isfinite(cd[j, a]):
                return NON_FINITE_DISCRETIZATION
            for b in range(ns):
                if not np.isfinite(Ad[j, a, b]):
                    return NON_FINITE_DISCRETIZATION
            for b in range(nb):
                if not np.isfinite(Bd[j, a, b]):
                    return NON_FINITE_DISCRETIZATION
    return OK


@njit(cache=True)
def chain_coupled_torque_step(l, f, kappa, friction, mu, gravity, kp, kd, gain, compensated, x, u, force, states,
                              dt, method, coef, coef13):
    """:func:`coupled_torque_step` on a planar chain without its dense model: the blocks
    in ``O(N)`` (``slmpc.models._chain_ct.chain_coupled_torque_blocks``) and
    :func:`discretize_blocks`; the same returns (the same blocks to rounding), the status
    ``NON_FINITE_LINEARIZATION`` also where ``D`` is not positive definite. ``states``:
    the one-joint blocks ``(q_j, q'_j)``."""
    n = x.shape[0] // 2
    Ab, Bb, cb, extra, ok = chain_coupled_torque_blocks(l, f, kappa, friction, mu, gravity, kp, kd, gain,
                                                        compensated, x, u, force)
    Ad, Bd, cd = np.zeros((n, 2, 2)), np.zeros((n, 2, 1)), np.zeros((n, 2))
    for i in range(x.shape[0]):
        ok = ok and np.isfinite(x[i])
    for i in range(n):
        ok = ok and np.isfinite(u[i])
    if not ok:
        return Ab, Bb, cb, Ad, Bd, cd, NON_FINITE_LINEARIZATION
    cbx = np.empty((n, 2))
    for j in range(n):
        for a in range(2):
            cbx[j, a] = cb[j, a] + extra[j, a]
            ok = ok and np.isfinite(cbx[j, a]) and np.isfinite(Ab[j, a, 0]) and np.isfinite(Ab[j, a, 1]) \
                and np.isfinite(Bb[j, a, 0])
    if not ok:
        return Ab, Bb, cb, Ad, Bd, cd, NON_FINITE_LINEARIZATION
    status = discretize_blocks(Ab, Bb, cbx, states, dt, method, coef, coef13, Ad, Bd, cd)
    return Ab, Bb, cb, Ad, Bd, cd, status
