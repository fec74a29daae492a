"""Compiled kernels of :class:`slmpc.solvers.ga_numba.CompiledGeneticSolver`.

Kept apart from the solver class so that ``import slmpc`` does not import numba; the
solver imports this module when it is built.

Layout (the population axis innermost, so every inner loop runs over candidates and
vectorizes):

- ``pop``  : ``(2, J, S, nb, P)`` two population buffers (current, next),
- ``cost`` : ``(2, J, P)`` their costs,
- ``xbuf`` : ``(J, 2, ns, P)`` the rolled-out state (two time levels),
- ``ebuf`` : ``(J, ns, P)``, ``vbuf`` : ``(J, nb, P)`` state and input deviations.

Every array is written by exactly one block, so the ``prange`` over blocks has no
races and the result does not depend on the number of threads. ``fastmath`` is off:
each candidate's cost is the same floating-point expression in the same order
wherever it sits in the population, so identical candidates get identical costs and
the stable sort reproduces the reference GA's ranking.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

#: ``stream`` codes
REFERENCE = 0
BLOCKS = 1

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_S11 = np.uint64(11)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_S32 = np.uint64(32)
_LOW32 = np.uint64(0xFFFFFFFF)
_TWO53 = 1.0 / 9007199254740992.0  # 2**-53
_MASK52 = np.uint64(0xFFFFFFFFFFFFF)
_S8 = np.uint64(8)
_S9 = np.uint64(9)
_ONE = np.uint64(1)
_BYTE = np.uint64(0xFF)
_SIGN = np.uint64(0x8000000000000000)
_ALL_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)


def _ziggurat_tables(layers: int = 256, r: float = 3.6541528853610088, v: float = 0.00492867323399):
    """Marsaglia & Tsang's (2000) ziggurat for the standard normal, 52-bit integer form.

    Layer ``i >= 1`` spans ``[0, x_i]`` with ``f`` between ``fi[i]`` and ``fi[i - 1]``;
    layer 0 is the base strip with the tail beyond ``r``. ``ki[i]`` is the accepted
    fraction (times ``2**52``) of layer ``i``, ``wi[i] = x_i / 2**52``.
    """
    scale = 2.0**52
    ki = np.zeros(layers, dtype=np.uint64)
    wi = np.zeros(layers)
    fi = np.zeros(layers)
    dn = tn = r
    q = v / np.exp(-0.5 * dn * dn)
    ki[0] = np.uint64((dn / q) * scale)
    ki[1] = 0
    wi[0] = q / scale
    wi[layers - 1] = dn / scale
    fi[0] = 1.0
    fi[layers - 1] = np.exp(-0.5 * dn * dn)
    for i in range(layers - 2, 0, -1):
        dn = np.sqrt(-2.0 * np.log(v / dn + np.exp(-0.5 * dn * dn)))
        ki[i + 1] = np.uint64((dn / tn) * scale)
        tn = dn
        fi[i] = np.exp(-0.5 * dn * dn)
        wi[i] = dn / scale
    return ki, wi, fi, r


_ZIG_K, _ZIG_W, _ZIG_F, _ZIG_R = _ziggurat_tables()


@njit(cache=True, inline="always")
def _splitmix(state):
    """One step of splitmix64: ``(new_state, 64 random bits)``."""
    s = state + _GOLDEN
    z = s
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return s, z ^ (z >> _S31)


@njit(cache=True, inline="always")
def _uniform(bits):
    """64 random bits -> a double in ``[0, 1)`` (53 bits)."""
    return np.float64(bits >> _S11) * _TWO53


@njit(cache=True)
def argsort_stable(key, order, tmp, ukey, ukey2, hist):
    """Stable ascending argsort of ``key (n,)`` into ``order (n,)``, as
    ``numpy.argsort(key, kind="stable")`` (``-0.0 == 0.0``, NaN last, ties in index order).

    LSD radix sort on 8-bit digits of an order-preserving ``uint64`` image of the keys:
    no data-dependent branches, unlike a comparison sort on the unpredictable costs
    of a GA population; digits that all keys share are skipped. ``tmp (n,)``,
    ``ukey, ukey2 (n,) uint64`` and ``hist (8, 256)`` are scratch.
    """
    n = key.shape[0]
    bits = key.view(np.uint64)
    for i in range(n):
        f = key[i]
        if f != f:
            u = _ALL_ONES  # every NaN last, in index order
        elif f == 0.0:
            u = _SIGN  # -0.0 ties with 0.0
        else:
            b = bits[i]
            u = ~b if b & _SIGN else b | _SIGN
        ukey[i] = u
        order[i] = i
    for d in range(8):
        for t in range(256):
            hist[d, t] = 0
    for i in range(n):
        u = ukey[i]
        for d in range(8):
            hist[d, np.int64((u >> np.uint64(8 * d)) & _BYTE)] += 1
    sk, dk, si, di = ukey, ukey2, order, tmp
    in_tmp = False
    for d in range(8):
        shift = np.uint64(8 * d)
        h = hist[d]
        shared = False
        total = 0
        for t in range(256):
            c = h[t]
            if c == n:
                shared = True
            h[t] = total
            total += c
        if shared:
            continue
        for i in range(n):
            digit = np.int64((sk[i] >> shift) & _BYTE)
            pos = h[digit]
            h[digit] = pos + 1
            dk[pos] = sk[i]
            di[pos] = si[i]
        sk, dk = dk, sk
        si, di = di, si
        in_tmp = not in_tmp
    if in_tmp:
        for i in range(n):
            order[i] = tmp[i]


@njit(cache=True)
def _deviation_cost(acc, W, z, ref, d, p0, p1):
    """``d = z - ref`` and ``acc += d' W d`` for candidates ``p0:p1``.

    ``W`` is the upper triangle of ``Q + Q'`` (diagonal: ``Q``'s). The diagonal is
    fused with the subtraction; exact zeros off the diagonal are skipped.
    """
    n = W.shape[0]
    for a in range(n):
        za, da, ra, w = z[a], d[a], ref[a], W[a, a]
        for p in range(p0, p1):
            t = za[p] - ra
            da[p] = t
            acc[p] += w * t * t
    for a in range(n):
        da = d[a]
        for c in range(a + 1, n):
            w = W[a, c]
            if w != 0.0:
                dc = d[c]
                for p in range(p0, p1):
                    acc[p] += w * da[p] * dc[p]


@njit(cache=True)
def _evaluate_general(j, b, p0, p1, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf, ebuf, vbuf):
    """Rollout of any block size, one vector pass over the candidates per matrix entry."""
    ns = Ad.shape[1]
    nb = Bd.shape[2]
    H = seg.shape[0]
    acc = cost[b, j]
    A, B, c = Ad[j], Bd[j], cd[j]
    e, v = ebuf[j], vbuf[j]
    for p in range(p0, p1):
        acc[p] = 0.0
    x = xbuf[j, 0]
    for a in range(ns):
        xa, x0a = x[a], x0[j, a]
        for p in range(p0, p1):
            xa[p] = x0a
    for k in range(H):
        x = xbuf[j, k % 2]
        xn = xbuf[j, (k + 1) % 2]
        u = pop[b, j, seg[k]]
        _deviation_cost(acc, WQ[j], x, xr[j, k], e, p0, p1)
        _deviation_cost(acc, WR[j], u, ur[j, k], v, p0, p1)
        for a in range(ns):
            xna, ca, w = xn[a], c[a], A[a, 0]
            xl = x[0]
            for p in range(p0, p1):
                xna[p] = ca + w * xl[p]
            for l in range(1, ns):
                w = A[a, l]
                if w != 0.0:
                    xl = x[l]
                    for p in range(p0, p1):
                        xna[p] += w * xl[p]
            for i in range(nb):
                w = B[a, i]
                if w != 0.0:
                    ui = u[i]
                    for p in range(p0, p1):
                        xna[p] += w * ui[p]
    _deviation_cost(acc, WQf[j], xbuf[j, H % 2], xr[j, H], e, p0, p1)


@njit(cache=True)
def _evaluate_2x1(j, b, p0, p1, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf):
    """Rollout of a block of 2 states and 1 input (a hard joint under Coupled Torque).

    One fused vector pass over the candidates per prediction step: the thesis's
    27 flops per joint, candidate and step (``rollout_kernel_flops``).
    """
    H = seg.shape[0]
    acc = cost[b, j]
    a00, a01, a10, a11 = Ad[j, 0, 0], Ad[j, 0, 1], Ad[j, 1, 0], Ad[j, 1, 1]
    b0, b1, c0, c1 = Bd[j, 0, 0], Bd[j, 1, 0], cd[j, 0], cd[j, 1]
    q00, q01, q11, r00 = WQ[j, 0, 0], WQ[j, 0, 1], WQ[j, 1, 1], WR[j, 0, 0]
    f00, f01, f11 = WQf[j, 0, 0], WQf[j, 0, 1], WQf[j, 1, 1]
    x0r, x1r = xbuf[j, 0, 0], xbuf[j, 0, 1]
    s0, s1 = x0[j, 0], x0[j, 1]
    for p in range(p0, p1):
        acc[p] = 0.0
        x0r[p] = s0
        x1r[p] = s1
    for k in range(H):
        u = pop[b, j, seg[k], 0]
        r0, r1, ru = xr[j, k, 0], xr[j, k, 1], ur[j, k, 0]
        for p in range(p0, p1):
            y0 = x0r[p]
            y1 = x1r[p]
            up = u[p]
            e0 = y0 - r0
            e1 = y1 - r1
            vv = up - ru
            acc[p] += q00 * e0 * e0 + q01 * e0 * e1 + q11 * e1 * e1 + r00 * vv * vv
            x0r[p] = c0 + a00 * y0 + a01 * y1 + b0 * up
            x1r[p] = c1 + a10 * y0 + a11 * y1 + b1 * up
    r0, r1 = xr[j, H, 0], xr[j, H, 1]
    for p in range(p0, p1):
        e0 = x0r[p] - r0
        e1 = x1r[p] - r1
        acc[p] += f00 * e0 * e0 + f01 * e0 * e1 + f11 * e1 * e1


@njit(cache=True)
def _evaluate_block(j, b, p0, p1, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf, ebuf, vbuf):
    """Roll out candidates ``p0:p1`` of block ``j`` in buffer ``b``; write ``cost[b, j, p0:p1]``.

    Same recursion and cost as :meth:`LinearProblem.rollout`: for ``k < H``,
    ``cost += e'Qe + v'Rv`` and ``x <- Ad x + Bd u + cd`` with ``u`` the input of
    segment ``seg[k]``; then ``cost += e_H' Q_f e_H``. The references are per step:
    ``xr (J, H + 1, ns)``, ``ur (J, H, nb)`` (a fixed goal repeated).
    """
    # unsigned candidate indices: numba then emits no negative-index wraparound test,
    # and LLVM vectorizes the loops over candidates
    q0, q1 = np.uint64(p0), np.uint64(p1)
    if Ad.shape[1] == 2 and Bd.shape[2] == 1:
        _evaluate_2x1(j, b, q0, q1, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf)
    else:
        _evaluate_general(j, b, q0, q1, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf, ebuf, vbuf)


@njit(cache=True)
def standard_normal(state):
    """One standard normal from a splitmix64 stream (ziggurat): ``(state, z)``."""
    while True:
        state, bits = _splitmix(state)
        idx = np.int64(bits & _BYTE)
        sign = (bits >> _S8) & _ONE
        rabs = (bits >> _S9) & _MASK52
        x = np.float64(rabs) * _ZIG_W[idx]
        if sign:
            x = -x
        if rabs < _ZIG_K[idx]:
            return state, x
        if idx == 0:
            while True:  # the tail beyond r
                state, b1 = _splitmix(state)
                state, b2 = _splitmix(state)
                xx = -np.log1p(-_uniform(b1)) / _ZIG_R
                yy = -np.log1p(-_uniform(b2))
                if yy + yy > xx * xx:
                    return state, (-(_ZIG_R + xx) if sign else _ZIG_R + xx)
        state, b1 = _splitmix(state)
        if (_ZIG_F[idx - 1] - _ZIG_F[idx]) * _uniform(b1) + _ZIG_F[idx] < np.exp(-0.5 * x * x):
            return state, x


@njit(cache=True)
def normals(seed, n):
    """``n`` standard normals from the splitmix64 stream ``seed`` (for testing the sampler)."""
    out = np.empty(n)
    state = np.uint64(seed)
    for i in range(n):
        state, out[i] = standard_normal(state)
    return out


@njit(cache=True)
def _generation_block(j, src, mode, pop, cost, order, tmp, ukeys, hist, par, lo, hi, sigma, elitism, n_pool, parents,
                      rate, threshold, chosen, which, umask, znorm, rstate, zbuf, zpos):
    """Selection, mating and mutation of block ``j``: buffer ``src`` -> ``1 - src``.

    ``mode == REFERENCE`` reads the draws ``chosen (J, C, m)``, ``which, umask, znorm
    (J, C, S, nb)`` made by :class:`GeneticSolver`'s code path; ``mode == BLOCKS``
    draws from the block's splitmix64 stream ``rstate[j]``. Children are not
    evaluated here.
    """
    dst = 1 - src
    S, nb = pop.shape[2], pop.shape[3]
    argsort_stable(cost[src, j], order[j], tmp[j], ukeys[j, 0], ukeys[j, 1], hist[j])
    cur, nxt = pop[src, j], pop[dst, j]
    rank = order[j]
    for r in range(elitism):
        q = rank[r]
        for s in range(S):
            for i in range(nb):
                nxt[s, i, r] = cur[s, i, q]
        cost[dst, j, r] = cost[src, j, q]
    if mode == REFERENCE:
        _breed_reference(j, cur, nxt, rank, par[j, 0], lo, hi, sigma, elitism, parents, rate, chosen, which, umask,
                         znorm)
    else:
        _breed_blocks(j, cur, nxt, rank, par[j], lo, hi, sigma, elitism, n_pool, parents, threshold, rstate, zbuf,
                      zpos)


@njit(cache=True)
def _breed_reference(j, cur, nxt, rank, mine, lo, hi, sigma, elitism, parents, rate, chosen, which, umask, znorm):
    """Children from the reference GA's draws (``stream="reference"``)."""
    S, nb, P = cur.shape[0], cur.shape[1], cur.shape[2]
    for ch in range(P - elitism):
        col = elitism + ch
        for k in range(parents):
            mine[k] = rank[chosen[j, ch, k]]
        for s in range(S):
            for i in range(nb):
                val = cur[s, i, mine[which[j, ch, s, i]]]
                if umask[j, ch, s, i] < rate:
                    val = val + sigma[j, i] * znorm[j, ch, s, i]
                nxt[s, i, col] = min(max(val, lo[j, i]), hi[j, i])


@njit(cache=True)
def _breed_blocks(j, cur, nxt, rank, mine, lo, hi, sigma, elitism, n_pool, parents, threshold, rstate, zbuf, zpos):
    """Children from block ``j``'s splitmix64 stream (``stream="blocks"``).

    First the parents of every child (``mine (P, m)``), then element by element with
    the children innermost, so the stores run along contiguous memory.
    """
    S, nb, P = cur.shape[0], cur.shape[1], cur.shape[2]
    state = rstate[j]
    zrow = zbuf[j]
    zp = zpos[j]
    nz = zrow.shape[0]
    m = np.uint64(parents)
    for col in range(elitism, P):
        for k in range(parents):
            state, bits = _splitmix(state)
            q = np.int64(_uniform(bits) * n_pool)
            mine[col, k] = rank[min(q, n_pool - 1)]
    for s in range(S):
        for i in range(nb):
            if zp + P > nz:  # too few normals left for this row: refill (nz >= P)
                for t in range(nz):
                    state, zrow[t] = standard_normal(state)
                zp = 0
            src, dst = cur[s, i], nxt[s, i]
            lo_i, hi_i, sig = lo[j, i], hi[j, i], sigma[j, i]
            for col in range(elitism, P):
                state, bits = _splitmix(state)
                # high 32 bits pick the parent (Lemire), low 32 bits decide the mutation
                val = src[mine[col, np.int64(((bits >> _S32) * m) >> _S32)]]
                # branch-free: an element that does not mutate adds 0 * z and keeps its value
                hit = (bits & _LOW32) < threshold
                val = val + np.float64(hit) * sig * zrow[zp]
                zp += np.int64(hit)
                dst[col] = min(max(val, lo_i), hi_i)
    rstate[j] = state
    zpos[j] = zp


@njit(cache=True)
def _initialize_block(j, b, pop, lo, hi, sigma, seeds, n_seeds, n_pert, lo_f, hi_f, rstate):
    """The first population of block ``j`` in buffer ``b``, from the block's stream.

    As :meth:`GeneticSolver.initial_population`: candidates ``0 .. n_seeds - 1`` are
    ``seeds[j]`` (warm start, equilibrium input, applied input), the next ``n_pert``
    are the warm start (``seeds[j, 0]``) plus ``sigma`` times a normal, the rest are
    uniform on ``[lo_f, hi_f]``; all clipped to ``[lo, hi]``.
    """
    S, nb, P = pop.shape[2], pop.shape[3], pop.shape[4]
    state = rstate[j]
    cand = pop[b, j]
    for p in range(P):
        for s in range(S):
            for i in range(nb):
                if p < n_seeds:
                    val = seeds[j, p, s, i]
                elif p < n_seeds + n_pert:
                    state, z = standard_normal(state)
                    val = seeds[j, 0, s, i] + sigma[j, i] * z
                else:
                    state, bits = _splitmix(state)
                    val = lo_f[j, i] + (hi_f[j, i] - lo_f[j, i]) * _uniform(bits)
                cand[s, i, p] = min(max(val, lo[j, i]), hi[j, i])
    rstate[j] = state


@njit(cache=True, parallel=True)
def advance(n_gen, start, mode, evaluate_first, pop, cost, order, tmp, ukeys, hist, par, lo, hi, sigma, elitism,
            n_pool, parents,
            rate, threshold, chosen, which, umask, znorm, rstate, zbuf, zpos,
            Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf, ebuf, vbuf,
            initialize, seeds, n_seeds, n_pert, lo_f, hi_f):
    """Run ``n_gen`` generations from buffer ``start``; each block on its own thread.

    With ``initialize``, buffer ``start`` is first filled with the first population
    from the block streams (``_initialize_block``). With ``evaluate_first``, every
    candidate of buffer ``start`` is then evaluated (``n_gen = 0`` only evaluates). With
    ``mode == REFERENCE``, ``n_gen`` must be at most 1 (the draws cover one
    generation). The population ends in buffer ``(start + n_gen) % 2``. (One parallel
    kernel for everything: each ``parallel=True`` function costs seconds to compile.)
    """
    J, P = pop.shape[1], pop.shape[4]
    for j in prange(J):
        if initialize:
            _initialize_block(j, start, pop, lo, hi, sigma, seeds, n_seeds, n_pert, lo_f, hi_f, rstate)
        if evaluate_first:
            _evaluate_block(j, start, 0, P, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg, xbuf, ebuf, vbuf)
        for g in range(n_gen):
            src = (start + g) % 2
            _generation_block(j, src, mode, pop, cost, order, tmp, ukeys, hist, par, lo, hi, sigma, elitism,
                              n_pool, parents, rate, threshold, chosen, which, umask, znorm, rstate, zbuf, zpos)
            _evaluate_block(j, 1 - src, elitism, P, pop, cost, Ad, Bd, cd, x0, xr, ur, WQ, WR, WQf, seg,
                            xbuf, ebuf, vbuf)


@njit(cache=True)
def predict_states(Ub, Ad, Bd, cd, x0, seg, X):
    """States of one candidate per block: ``Ub (J, S, nb)`` -> ``X (H + 1, J, ns)``."""
    J, ns, nb = Ad.shape[0], Ad.shape[1], Bd.shape[2]
    H = seg.shape[0]
    for j in range(J):
        for a in range(ns):
            X[0, j, a] = x0[j, a]
        for k in range(H):
            s = seg[k]
            for a in range(ns):
                t = cd[j, a]
                for l in range(ns):
                    t += Ad[j, a, l] * X[k, j, l]
                for i in range(nb):
                    t += Bd[j, a, i] * Ub[j, s, i]
                X[k + 1, j, a] = t
