"""Compiled (numba) kernels behind :mod:`nmcompile.preview.tessellate`.

One patch is a handful of calls: ``prepare`` (trim box, kd-tree, CDT
plane, trim segments, inner corners and cell-side constraints, the
boundary's offsets, the first CDT input), then per check pass the CDT
(``pythoncdt``, from Python) and ``check`` (inside/outside regions,
positions, the check pass's samples and errors), ``split`` between passes
(new points, split constraints, the next CDT input), and ``finish`` (folds,
orientation, compaction, normals, texture coordinates).  The numpy steps
of ``tessellate.py`` (``_kd_cells``, ``_inner_corners``, ``_triangulate``,
``_inside_regions``, ``_trim_pieces``, ``_triangle_errors``,
``_split_failing``, ``_cancel_folds``, ``_finish``) are the reference: these kernels run the
same algorithms point by point, cell by cell, triangle by triangle.

Same bytes as the reference, where it can be had: the surface evaluator is
``nmcompile.nurbs_kernels``' (A2.1 + A2.3, the span-local nets translated by
their first pole, A4.4), copied here (no njit function calls one defined in
another file: numba's on-disk cache goes stale across files) and cut to
what is used (S, Su, Sv; the w column only when rational), with the same
operations in the same order; the sums follow numpy's orders as measured
(``np.linalg.norm``: left to right; ``np.einsum`` over 3 terms
``"...d,...d"``: (x0 y0 + x2 y2) + x1 y1, over ``"kj,mjd"``: left to right;
``np.mean``: left to right, then divided).  The kd cells' grids share the
basis of each u and v line and the v-contraction of each span pair along
a v line (``surface_derivs_grid``'s trick, the same numbers).  The
connected components of ``_inside_regions`` are a union-find here (only
the grouping is used; the area sums run in triangle order, as bincount).

``cache=True``, ``error_model="numpy"``, no fastmath, no parallel (the
rules of ``nmcompile.nurbs_kernels``).  The helpers that allocate nothing
and return no array (the bases, contractions, point-in-loop and segment
tests, ``_emit``, ``_find``) are compiled with ``_nrt=False``: numba's
reference counts of their array arguments cost atomic operations at every
call (``bench/bench_tessellate.py --impl`` with the old module: 3-12 %
more triangles per second, the same meshes).  ``_surface`` and ``_unpack``
keep them: they return views.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["surface_nets", "kd_cells", "prepare", "cdt_input", "check", "split", "finish", "inside",
           "inside_regions", "triangle_errors", "cancel_folds", "surface_d1", "limit_normal", "surface_block",
           "vertices_eval", "work", "tess_begin", "tess_step", "trim_with_pieces"]


# --------------------------------------------------------------------------
# the surface evaluator (nmcompile.nurbs_kernels, same algebra)
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def _span(knots, p, n, t):
    """A2.1 with the clipping rules of ``nurbs.find_spans``; returns (span, t)."""
    t0 = knots[p]
    t1 = knots[n]
    if t < t0:
        t = t0
    elif t > t1:
        t = t1
    lo, hi = p, n
    while lo < hi:
        mid = (lo + hi) // 2
        if knots[mid] < t1:
            lo = mid + 1
        else:
            hi = mid
    last = lo - 1
    lo, hi = p, n + 1
    while lo < hi:
        mid = (lo + hi) // 2
        if knots[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    s = lo - 1
    if s > last:
        s = last
    if s < p:
        s = p
    return s, t


@njit(cache=True, error_model="numpy", _nrt=False)
def _basis(knots, p, span, t, nder, ders, ndu, a, left, right):
    """A2.3 into ders[0:nder+1, 0:p+1] (work arrays passed in)."""
    for k in range(nder + 1):
        for j in range(p + 1):
            ders[k, j] = 0.0
    if p == 0:
        ders[0, 0] = 1.0
        return
    ndu[0, 0] = 1.0
    for j in range(1, p + 1):
        left[j] = t - knots[span + 1 - j]
        right[j] = knots[span + j] - t
        saved = 0.0
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    for j in range(p + 1):
        ders[0, j] = ndu[j, p]
    kmax = min(nder, p)
    for r in range(p + 1):
        s1, s2 = 0, 1
        a[0, 0] = 1.0
        for k in range(1, kmax + 1):
            d = 0.0
            rk = r - k
            pk = p - k
            if r >= k:
                a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                d = a[s2, 0] * ndu[rk, pk]
            j1 = 1 if rk >= -1 else -rk
            j2 = k - 1 if (r - 1) <= pk else p - r
            for j in range(j1, j2 + 1):
                a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                d += a[s2, j] * ndu[rk + j, pk]
            if r <= pk:
                a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                d += a[s2, k] * ndu[r, pk]
            ders[k, r] = d
            s1, s2 = s2, s1
    fac = float(p)
    for k in range(1, kmax + 1):
        for j in range(p + 1):
            ders[k, j] *= fac
        fac *= p - k


# ``_basis1`` unrolled at degrees 1-3 (the patches' usual degrees), generated
# from its loops: the same operations in the same order, on scalars


@njit(cache=True, error_model="numpy", inline="always")
def _basis_p1(knots, span, t, nder, ders, row):
    """``_basis1`` at degree 1, unrolled (generated: the same operations in the same order)."""
    left1 = t - knots[span + 0]
    right1 = knots[span + 1] - t
    ndu_1_0 = right1 + left1
    temp = 1.0 / ndu_1_0
    ndu_0_1 = 0.0 + right1 * temp
    saved1_0 = left1 * temp
    ndu_1_1 = saved1_0
    ders[row, 0, 0] = ndu_0_1
    ders[row, 0, 1] = ndu_1_1
    if nder:
        inv0 = 1.0 / ndu_1_0
        d = 0.0
        d += -inv0 * 1.0
        ders[row, 1, 0] = d * 1.0
        d = 0.0
        d = inv0 * 1.0
        ders[row, 1, 1] = d * 1.0


@njit(cache=True, error_model="numpy", inline="always")
def _basis_p2(knots, span, t, nder, ders, row):
    """``_basis1`` at degree 2, unrolled (generated: the same operations in the same order)."""
    left1 = t - knots[span + 0]
    right1 = knots[span + 1] - t
    ndu_1_0 = right1 + left1
    temp = 1.0 / ndu_1_0
    ndu_0_1 = 0.0 + right1 * temp
    saved1_0 = left1 * temp
    ndu_1_1 = saved1_0
    left2 = t - knots[span + -1]
    right2 = knots[span + 2] - t
    ndu_2_0 = right1 + left2
    temp = ndu_0_1 / ndu_2_0
    ndu_0_2 = 0.0 + right1 * temp
    saved2_0 = left2 * temp
    ndu_2_1 = right2 + left1
    temp = ndu_1_1 / ndu_2_1
    ndu_1_2 = saved2_0 + right2 * temp
    saved2_1 = left1 * temp
    ndu_2_2 = saved2_1
    ders[row, 0, 0] = ndu_0_2
    ders[row, 0, 1] = ndu_1_2
    ders[row, 0, 2] = ndu_2_2
    if nder:
        inv0 = 1.0 / ndu_2_0
        inv1 = 1.0 / ndu_2_1
        d = 0.0
        d += -inv0 * ndu_0_1
        ders[row, 1, 0] = d * 2.0
        d = 0.0
        d = inv0 * ndu_0_1
        d += -inv1 * ndu_1_1
        ders[row, 1, 1] = d * 2.0
        d = 0.0
        d = inv1 * ndu_1_1
        ders[row, 1, 2] = d * 2.0


@njit(cache=True, error_model="numpy", inline="always")
def _basis_p3(knots, span, t, nder, ders, row):
    """``_basis1`` at degree 3, unrolled (generated: the same operations in the same order)."""
    left1 = t - knots[span + 0]
    right1 = knots[span + 1] - t
    ndu_1_0 = right1 + left1
    temp = 1.0 / ndu_1_0
    ndu_0_1 = 0.0 + right1 * temp
    saved1_0 = left1 * temp
    ndu_1_1 = saved1_0
    left2 = t - knots[span + -1]
    right2 = knots[span + 2] - t
    ndu_2_0 = right1 + left2
    temp = ndu_0_1 / ndu_2_0
    ndu_0_2 = 0.0 + right1 * temp
    saved2_0 = left2 * temp
    ndu_2_1 = right2 + left1
    temp = ndu_1_1 / ndu_2_1
    ndu_1_2 = saved2_0 + right2 * temp
    saved2_1 = left1 * temp
    ndu_2_2 = saved2_1
    left3 = t - knots[span + -2]
    right3 = knots[span + 3] - t
    ndu_3_0 = right1 + left3
    temp = ndu_0_2 / ndu_3_0
    ndu_0_3 = 0.0 + right1 * temp
    saved3_0 = left3 * temp
    ndu_3_1 = right2 + left2
    temp = ndu_1_2 / ndu_3_1
    ndu_1_3 = saved3_0 + right2 * temp
    saved3_1 = left2 * temp
    ndu_3_2 = right3 + left1
    temp = ndu_2_2 / ndu_3_2
    ndu_2_3 = saved3_1 + right3 * temp
    saved3_2 = left1 * temp
    ndu_3_3 = saved3_2
    ders[row, 0, 0] = ndu_0_3
    ders[row, 0, 1] = ndu_1_3
    ders[row, 0, 2] = ndu_2_3
    ders[row, 0, 3] = ndu_3_3
    if nder:
        inv0 = 1.0 / ndu_3_0
        inv1 = 1.0 / ndu_3_1
        inv2 = 1.0 / ndu_3_2
        d = 0.0
        d += -inv0 * ndu_0_2
        ders[row, 1, 0] = d * 3.0
        d = 0.0
        d = inv0 * ndu_0_2
        d += -inv1 * ndu_1_2
        ders[row, 1, 1] = d * 3.0
        d = 0.0
        d = inv1 * ndu_1_2
        d += -inv2 * ndu_2_2
        ders[row, 1, 2] = d * 3.0
        d = 0.0
        d = inv2 * ndu_2_2
        ders[row, 1, 3] = d * 3.0



@njit(cache=True, error_model="numpy", inline="always")
def _basis1(knots, p, span, t, nder, ders, row, ndu, inv, left, right):
    """``_basis`` for nder <= 1 into ders[row] (no views in the hot loops:
    each costs two atomic reference counts), the same numbers: A2.3's first
    derivatives are (1 / ndu[p, r-1]) ndu[r-1, p-1] - (1 / ndu[p, r])
    ndu[r, p-1], times p (each reciprocal once; -1.0 / x is -(1.0 / x))."""
    if p == 3:
        _basis_p3(knots, span, t, nder, ders, row)
        return
    if p == 2:
        _basis_p2(knots, span, t, nder, ders, row)
        return
    if p == 1:
        _basis_p1(knots, span, t, nder, ders, row)
        return
    _basis_any(knots, p, span, t, nder, ders, row, ndu, inv, left, right)


@njit(cache=True, error_model="numpy", _nrt=False)
def _basis_any(knots, p, span, t, nder, ders, row, ndu, inv, left, right):
    """``_basis1`` at any degree (a call: degrees 0 and 4+ are rare)."""
    if p == 0:
        ders[row, 0, 0] = 1.0
        if nder:
            ders[row, 1, 0] = 0.0
        return
    ndu[0, 0] = 1.0
    for j in range(1, p + 1):
        left[j] = t - knots[span + 1 - j]
        right[j] = knots[span + j] - t
        saved = 0.0
        for r in range(j):
            ndu[j, r] = right[r + 1] + left[j - r]
            temp = ndu[r, j - 1] / ndu[j, r]
            ndu[r, j] = saved + right[r + 1] * temp
            saved = left[j - r] * temp
        ndu[j, j] = saved
    for j in range(p + 1):
        ders[row, 0, j] = ndu[j, p]
    if nder:
        for r in range(p):
            inv[r] = 1.0 / ndu[p, r]
        fac = float(p)
        for r in range(p + 1):
            d = 0.0
            if r >= 1:
                d = inv[r - 1] * ndu[r - 1, p - 1]
            if r <= p - 1:
                d += -inv[r] * ndu[r, p - 1]
            ders[row, 1, r] = d * fac


@njit(cache=True, error_model="numpy")
def surface_nets(Pw, pu, pv):
    """(L, ref, rational, scale): ``Surface._local_nets``, ``Surface.rational``
    and ``Surface.scale()`` of a surface with homogeneous poles Pw (nu, nv, 4)."""
    nu, nv = Pw.shape[0], Pw.shape[1]
    na, nb = nu - pu, nv - pv
    m = (pu + 1) * (pv + 1)
    L = np.empty((na * nb, m, 4))
    ref = np.empty((na * nb, 3))
    for a0 in range(na):
        for b0 in range(nb):
            pair = a0 * nb + b0
            w0 = Pw[a0, b0, 3]
            r0 = Pw[a0, b0, 0] / w0
            r1 = Pw[a0, b0, 1] / w0
            r2 = Pw[a0, b0, 2] / w0
            ref[pair, 0] = r0
            ref[pair, 1] = r1
            ref[pair, 2] = r2
            for i in range(pu + 1):
                for j in range(pv + 1):
                    q = i * (pv + 1) + j
                    w = Pw[a0 + i, b0 + j, 3]
                    L[pair, q, 0] = Pw[a0 + i, b0 + j, 0] - w * r0
                    L[pair, q, 1] = Pw[a0 + i, b0 + j, 1] - w * r1
                    L[pair, q, 2] = Pw[a0 + i, b0 + j, 2] - w * r2
                    L[pair, q, 3] = w - w * 0.0
    rational = False
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(nu):
        for j in range(nv):
            w = Pw[i, j, 3]
            if w != 1.0:
                rational = True
            for c in range(3):
                x = Pw[i, j, c] / w
                if x < lo[c]:
                    lo[c] = x
                if x > hi[c]:
                    hi[c] = x
    d0, d1, d2 = hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]
    D = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if not D > 0:
        D = 1.0
    return L, ref, rational, D


@njit(cache=True, error_model="numpy")
def surface_block(Pw, ku, kv, pu, pv):
    """One surface as the kernels read it, one float64 array: a header of 10
    (degrees, pole counts, the lengths of the knots u, knots v, local nets
    and their first poles, rational 0/1, scale: ``surface_nets``), then
    those four arrays (flat).  A batch's surfaces are their blocks
    concatenated (``tessellate._table``: one numpy call); ``_index`` finds
    them."""
    L, ref, rational, D = surface_nets(Pw, pu, pv)
    n = _HEAD + ku.shape[0] + kv.shape[0] + L.size + ref.size
    out = np.empty(n)
    out[0], out[1], out[2], out[3] = pu, pv, Pw.shape[0], Pw.shape[1]
    out[4], out[5], out[6], out[7] = ku.shape[0], kv.shape[0], L.size, ref.size
    out[8] = 1.0 if rational else 0.0
    out[9] = D
    a = _HEAD
    out[a:a + ku.shape[0]] = ku
    a += ku.shape[0]
    out[a:a + kv.shape[0]] = kv
    a += kv.shape[0]
    out[a:a + L.size] = L.ravel()
    a += L.size
    out[a:a + ref.size] = ref.ravel()
    return out


_HEAD = 10


@njit(cache=True, error_model="numpy")
def _index(BLK):
    """Where each surface block of a joined table starts: (BLK, starts)."""
    starts = np.empty(BLK.shape[0] // _HEAD + 1, np.int64)
    n = 0
    a = 0
    while a < BLK.shape[0]:
        starts[n] = a
        n += 1
        a += _HEAD + int(BLK[a + 4]) + int(BLK[a + 5]) + int(BLK[a + 6]) + int(BLK[a + 7])
    return BLK, starts[:n].copy()


@njit(cache=True, error_model="numpy", inline="always")
def _tcontract(L, pair, pu, pv, nl, nc, bv, row, T):
    """T[aa, l, c]: the v sums of the local net with the bases bv[row]
    (``_contract``'s first half; the components' sums interleaved, each
    in the same order as there, the v index unrolled at degrees 1-3 in v:
    the same numbers)."""
    nb = pv + 1
    if pv == 1:
        for aa in range(pu + 1):
            q = aa * 2
            for l in range(nl):
                w0 = bv[row, l, 0]
                w1 = bv[row, l, 1]
                T[aa, l, 0] = ((0.0 + w0 * L[pair, q + 0, 0]) + w1 * L[pair, q + 1, 0])
                T[aa, l, 1] = ((0.0 + w0 * L[pair, q + 0, 1]) + w1 * L[pair, q + 1, 1])
                T[aa, l, 2] = ((0.0 + w0 * L[pair, q + 0, 2]) + w1 * L[pair, q + 1, 2])
                T[aa, l, 3] = ((0.0 + w0 * L[pair, q + 0, 3]) + w1 * L[pair, q + 1, 3]) if nc == 4 else 0.0
    elif pv == 2:
        for aa in range(pu + 1):
            q = aa * 3
            for l in range(nl):
                w0 = bv[row, l, 0]
                w1 = bv[row, l, 1]
                w2 = bv[row, l, 2]
                T[aa, l, 0] = (((0.0 + w0 * L[pair, q + 0, 0]) + w1 * L[pair, q + 1, 0]) + w2 * L[pair, q + 2, 0])
                T[aa, l, 1] = (((0.0 + w0 * L[pair, q + 0, 1]) + w1 * L[pair, q + 1, 1]) + w2 * L[pair, q + 2, 1])
                T[aa, l, 2] = (((0.0 + w0 * L[pair, q + 0, 2]) + w1 * L[pair, q + 1, 2]) + w2 * L[pair, q + 2, 2])
                T[aa, l, 3] = (((0.0 + w0 * L[pair, q + 0, 3]) + w1 * L[pair, q + 1, 3]) + w2 * L[pair, q + 2, 3]) if nc == 4 else 0.0
    elif pv == 3:
        for aa in range(pu + 1):
            q = aa * 4
            for l in range(nl):
                w0 = bv[row, l, 0]
                w1 = bv[row, l, 1]
                w2 = bv[row, l, 2]
                w3 = bv[row, l, 3]
                T[aa, l, 0] = ((((0.0 + w0 * L[pair, q + 0, 0]) + w1 * L[pair, q + 1, 0]) + w2 * L[pair, q + 2, 0]) + w3 * L[pair, q + 3, 0])
                T[aa, l, 1] = ((((0.0 + w0 * L[pair, q + 0, 1]) + w1 * L[pair, q + 1, 1]) + w2 * L[pair, q + 2, 1]) + w3 * L[pair, q + 3, 1])
                T[aa, l, 2] = ((((0.0 + w0 * L[pair, q + 0, 2]) + w1 * L[pair, q + 1, 2]) + w2 * L[pair, q + 2, 2]) + w3 * L[pair, q + 3, 2])
                T[aa, l, 3] = ((((0.0 + w0 * L[pair, q + 0, 3]) + w1 * L[pair, q + 1, 3]) + w2 * L[pair, q + 2, 3]) + w3 * L[pair, q + 3, 3]) if nc == 4 else 0.0
    else:
        _tcontract_any(L, pair, pu, pv, nl, nc, bv, row, T)


@njit(cache=True, error_model="numpy", _nrt=False)
def _tcontract_any(L, pair, pu, pv, nl, nc, bv, row, T):
    """``_tcontract`` at any degree in v (a call: 4+ is rare)."""
    nb = pv + 1
    for aa in range(pu + 1):
        for l in range(nl):
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            a3 = 0.0
            for b in range(nb):
                wb = bv[row, l, b]
                q = aa * nb + b
                a0 += wb * L[pair, q, 0]
                a1 += wb * L[pair, q, 1]
                a2 += wb * L[pair, q, 2]
                if nc == 4:
                    a3 += wb * L[pair, q, 3]
            T[aa, l, 0] = a0
            T[aa, l, 1] = a1
            T[aa, l, 2] = a2
            T[aa, l, 3] = a3


@njit(cache=True, error_model="numpy", inline="always")
def _point(T, bu, row, pu, nder, rational, ref, pair, A, out, o):
    """out[o] = S, and with nder, out[o + 1] = Su, out[o + 2] = Sv, with the
    bases bu[row] (``_contract``'s second half and A4.4, the terms that are
    used, the sums interleaved as in ``_tcontract``; A: unused work)."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    s3 = 0.0
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    u3 = 0.0
    v0 = 0.0
    v1 = 0.0
    v2 = 0.0
    v3 = 0.0
    for aa in range(pu + 1):
        b0 = bu[row, 0, aa]
        s0 += b0 * T[aa, 0, 0]
        s1 += b0 * T[aa, 0, 1]
        s2 += b0 * T[aa, 0, 2]
        if rational:
            s3 += b0 * T[aa, 0, 3]
        if nder:
            b1 = bu[row, 1, aa]
            u0 += b1 * T[aa, 0, 0]
            u1 += b1 * T[aa, 0, 1]
            u2 += b1 * T[aa, 0, 2]
            v0 += b0 * T[aa, 1, 0]
            v1 += b0 * T[aa, 1, 1]
            v2 += b0 * T[aa, 1, 2]
            if rational:
                u3 += b1 * T[aa, 0, 3]
                v3 += b0 * T[aa, 1, 3]
    if not rational:
        out[o, 0] = s0 + ref[pair, 0]
        out[o, 1] = s1 + ref[pair, 1]
        out[o, 2] = s2 + ref[pair, 2]
        if nder:
            out[o + 1, 0] = u0
            out[o + 1, 1] = u1
            out[o + 1, 2] = u2
            out[o + 2, 0] = v0
            out[o + 2, 1] = v1
            out[o + 2, 2] = v2
    else:
        inv_w0 = 1.0 / s3
        x0 = s0 * inv_w0
        x1 = s1 * inv_w0
        x2 = s2 * inv_w0
        if nder:
            out[o + 2, 0] = (v0 - v3 * x0) * inv_w0
            out[o + 2, 1] = (v1 - v3 * x1) * inv_w0
            out[o + 2, 2] = (v2 - v3 * x2) * inv_w0
            out[o + 1, 0] = (u0 - u3 * x0) * inv_w0
            out[o + 1, 1] = (u1 - u3 * x1) * inv_w0
            out[o + 1, 2] = (u2 - u3 * x2) * inv_w0
        out[o, 0] = x0 + ref[pair, 0]
        out[o, 1] = x1 + ref[pair, 1]
        out[o, 2] = x2 + ref[pair, 2]


@njit(cache=True, error_model="numpy", inline="always")
def _eval(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, nder, bu, bv, ndu, inv, left, right, T, A, out, o):
    """S (and Su, Sv with nder) at one scattered (u, v) into out[o:o+3]
    (bu (1, 2, pu+1), bv (1, 2, pv+1), inv, ndu, left, right, T, A: work)."""
    su, tu = _span(ku, pu, nu, u)
    sv, tv = _span(kv, pv, nv, v)
    _basis1(ku, pu, su, tu, nder, bu, 0, ndu, inv, left, right)
    _basis1(kv, pv, sv, tv, nder, bv, 0, ndu, inv, left, right)
    pair = (su - pu) * (nv - pv) + (sv - pv)
    _tcontract(L, pair, pu, pv, nder + 1, 4 if rational else 3, bv, 0, T)
    _point(T, bu, 0, pu, nder, rational, ref, pair, A, out, o)


# a False that is no literal: numba compiles a function again for every
# literal argument value (``_eval_many`` is called with texture and without)
_NO = np.zeros(1, np.bool_)


@njit(cache=True, error_model="numpy", _nrt=False)
def _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, W, out, tL, tref, trational, tex, st):
    """S, Su, Sv at every (u[i], v[i]) into out[i] (n, 3, 3), and with
    ``tex`` the texture coordinates of the surface with the same knots and
    nets tL / tref into st[i] (the same bases).  The one place the evaluator
    is inlined (inlined at every call, it cost numba a minute more to
    compile): callers batch their points."""
    bu, bv, ndu, inv, left, right, T, A, o1 = W[0], W[1], W[2], W[3], W[4], W[5], W[6], W[7], W[8]
    for i in range(u.shape[0]):
        su, tu = _span(ku, pu, nu, u[i])
        sv, tv = _span(kv, pv, nv, v[i])
        _basis1(ku, pu, su, tu, 1, bu, 0, ndu, inv, left, right)
        _basis1(kv, pv, sv, tv, 1, bv, 0, ndu, inv, left, right)
        pair = (su - pu) * (nv - pv) + (sv - pv)
        _tcontract(L, pair, pu, pv, 2, 4 if rational else 3, bv, 0, T)
        _point(T, bu, 0, pu, 1, rational, ref, pair, A, out[i], 0)
        if tex:
            _tcontract(tL, pair, pu, pv, 1, 4 if trational else 3, bv, 0, T)
            _point(T, bu, 0, pu, 0, trational, tref, pair, A, o1, 0)
            st[i, 0] = o1[0, 0]
            st[i, 1] = o1[0, 1]


@njit(cache=True, error_model="numpy", _nrt=False)
def _line_set(knots, p, n, c, dc, f, sp, b, ndu, inv, left, right):
    """Spans sp[i] and bases b[i] (nder 1) of the kd grid lines c + dc f[i]."""
    for i in range(f.shape[0]):
        s_, t_ = _span(knots, p, n, c + dc * f[i])
        sp[i] = s_
        _basis1(knots, p, s_, t_, 1, b, i, ndu, inv, left, right)


@njit(cache=True, error_model="numpy")
def surface_d1(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, nder):
    """(N, 3, 3): S, Su, Sv at scattered (u[i], v[i]) (nder 0: S only, the rest 0)."""
    out = np.zeros((u.shape[0], 3, 3))
    W = work(max(pu, pv) + 1, 1)
    _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, W, out, L, ref, rational, _NO[0], W[16])
    if not nder:
        out[:, 1:] = 0.0
    return out


@njit(cache=True, error_model="numpy")
def work(P, n1):
    """Scratch arrays of the evaluations (one set per batch: allocations cost
    more than a patch's few points): bases of one point (1, 2, P) for u and
    v, the A2.3 triangle, reciprocals, knot differences, v sums, the
    contraction's A, one point's S/Su/Sv, the kd grid's bases (n1, 2, P) and
    spans per line, its samples' S/Su/Sv and distances, a gap, the check
    pass's 7 (u, v) and two gaps, the grid's fractions np.linspace(0, 1, n1).
    P: the largest degree + 1; n1: samples + 1."""
    return (np.zeros((1, 2, P)), np.zeros((1, 2, P)), np.empty((P, P)), np.empty(P), np.empty(P), np.empty(P),
            np.empty((P, 2, 4)), np.empty((3, 4)), np.empty((3, 3)), np.zeros((n1, 2, P)), np.zeros((n1, 2, P)),
            np.empty(n1, np.int64), np.empty(n1, np.int64), np.empty((3 * n1 * n1, 3)), np.empty(n1 * n1),
            np.empty(3), np.empty((7, 2)), np.empty(3), np.empty(3),
            _linspace(0.0, 1.0, n1) if n1 >= 2 else np.zeros(n1))


@njit(cache=True, error_model="numpy")
def vertices_eval(ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, u, v,
                  W):
    """At every (u[i], v[i]) (C arrays): the position (n, 3), Su and Sv
    (n, 2, 3) and the texture coordinates (n, 2) (``finish``'s normals and
    texture, computed where the vertex is made).  The texture takes the
    geometry's bases when it has the same knots and degrees (the pack's 5D
    patches do)."""
    N = u.shape[0]
    same = pu == tpu and pv == tpv and nu == tnu and nv == tnv
    if same:
        for i in range(ku.shape[0]):
            same = same and ku[i] == tku[i]
        for i in range(kv.shape[0]):
            same = same and kv[i] == tkv[i]
    OUT = np.empty((N, 3, 3))
    ST = np.empty((N, 2))
    _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, W, OUT, tL, tref, trational, same, ST)
    if not same:
        OUT2 = np.empty((N, 3, 3))
        _eval_many(tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, u, v, W, OUT2, tL, tref, trational, _NO[0], ST)
        for i in range(N):
            ST[i, 0] = OUT2[i, 0, 0]
            ST[i, 1] = OUT2[i, 0, 1]
    S = np.empty((N, 3))
    D1 = np.empty((N, 2, 3))
    for i in range(N):
        for c in range(3):
            S[i, c] = OUT[i, 0, c]
            D1[i, 0, c] = OUT[i, 1, c]
            D1[i, 1, c] = OUT[i, 2, c]
    return S, D1, ST


# --------------------------------------------------------------------------
# small helpers with numpy's orders of operations
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", _nrt=False)
def _norm3(x, y, z):
    return np.sqrt(x * x + y * y + z * z)


@njit(cache=True, error_model="numpy", _nrt=False)
def _nanmax(a, b):
    """np.maximum of two floats (NaN propagates)."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@njit(cache=True, error_model="numpy", _nrt=False)
def _gap_parts(g0, g1, g2, su0, su1, su2, sv0, sv1, sv2):
    """(normal component, whole gap) of one gap with its Su, Sv; where the
    normal is undefined (a pole) the whole gap twice, as ``_deviation``
    counts it there."""
    n0 = su1 * sv2 - su2 * sv1
    n1 = su2 * sv0 - su0 * sv2
    n2 = su0 * sv1 - su1 * sv0
    ln = _norm3(n0, n1, n2)
    full = _norm3(g0, g1, g2)
    ok = ln > 1e-12 * _norm3(su0, su1, su2) * _norm3(sv0, sv1, sv2)
    if not ok:
        return full, full
    return np.abs((g0 * n0 + g2 * n2) + g1 * n1) / ln, full


@njit(cache=True, error_model="numpy", _nrt=False)
def _deviation(g0, g1, g2, su0, su1, su2, sv0, sv1, sv2, share):
    """``tessellate._deviation`` of one gap with its Su, Sv."""
    normal, full = _gap_parts(g0, g1, g2, su0, su1, su2, sv0, sv1, sv2)
    return _nanmax(normal, share * full)


@njit(cache=True, error_model="numpy")
def _linspace(a, b, num):
    """np.linspace(a, b, num) (num >= 2)."""
    out = np.empty(num)
    step = (b - a) / (num - 1)
    for i in range(num):
        out[i] = i * step + a
    out[num - 1] = b
    return out


# below this many items the sorts are insertion sorts (the same order: stable
# sorts agree; a patch's arrays are mostly a few dozen long, where numpy's
# sorts cost more in allocations than in comparisons)
_SMALL = 32


@njit(cache=True, error_model="numpy")
def _argsort(x):
    """np.argsort(x, kind="mergesort"): stable."""
    n = x.shape[0]
    if n > _SMALL:
        return np.argsort(x, kind="mergesort")
    o = np.arange(n)
    for i in range(1, n):
        k = o[i]
        v = x[k]
        j = i - 1
        while j >= 0 and x[o[j]] > v:
            o[j + 1] = o[j]
            j -= 1
        o[j + 1] = k
    return o


@njit(cache=True, error_model="numpy")
def _sort(x):
    """np.sort(x) (equal items are equal: any order)."""
    n = x.shape[0]
    if n > _SMALL:
        return np.sort(x)
    o = x.copy()
    for i in range(1, n):
        v = o[i]
        j = i - 1
        while j >= 0 and o[j] > v:
            o[j + 1] = o[j]
            j -= 1
        o[j + 1] = v
    return o


@njit(cache=True, error_model="numpy")
def _lexorder(x, y):
    """Indices sorted by (x, y, index): np.lexsort((y, x)), stable."""
    n = x.shape[0]
    if n > _SMALL:
        o = np.argsort(y, kind="mergesort")
        o2 = np.argsort(x[o], kind="mergesort")
        return o[o2]
    o = np.arange(n)
    for i in range(1, n):
        k = o[i]
        j = i - 1
        while j >= 0 and (x[o[j]] > x[k] or (x[o[j]] == x[k] and y[o[j]] > y[k])):
            o[j + 1] = o[j]
            j -= 1
        o[j + 1] = k
    return o


@njit(cache=True, error_model="numpy")
def _grid_merge(P):
    """The 1e-11 grid merge of ``_trim_edges`` / ``_triangulate``: (first, rank)
    with ``first`` the sorted indices of the first point of every group of
    points equal on the grid and ``rank[i]`` the position of point i's group
    in ``first``."""
    n = P.shape[0]
    rx = np.empty(n)
    ry = np.empty(n)
    for i in range(n):
        rx[i] = np.rint(P[i, 0] / 1e-11)
        ry[i] = np.rint(P[i, 1] / 1e-11)
    o = _lexorder(rx, ry)
    head = np.empty(n, np.int64)
    is_first = np.zeros(n, np.bool_)
    for k in range(n):
        i = o[k]
        if k > 0 and rx[i] == rx[o[k - 1]] and ry[i] == ry[o[k - 1]]:
            head[i] = head[o[k - 1]]
        else:
            head[i] = i
            is_first[i] = True
    pos = np.empty(n, np.int64)
    nf = 0
    for i in range(n):
        if is_first[i]:
            pos[i] = nf
            nf += 1
    first = np.empty(nf, np.int64)
    rank = np.empty(n, np.int64)
    for i in range(n):
        if is_first[i]:
            first[pos[i]] = i
        rank[i] = pos[head[i]]
    return first, rank


@njit(cache=True, error_model="numpy")
def _unique_codes(codes):
    s = _sort(codes)
    n = 0
    for i in range(s.shape[0]):
        if i == 0 or s[i] != s[i - 1]:
            s[n] = s[i]
            n += 1
    return s[:n].copy()


@njit(cache=True, error_model="numpy", _nrt=False)
def _contains(sorted_codes, c):
    i = np.searchsorted(sorted_codes, c)
    return i < sorted_codes.shape[0] and sorted_codes[i] == c


# --------------------------------------------------------------------------
# step 1: the kd-tree
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _span_cuts(knots, lo, hi, n_max):
    n_in = 0
    for x in knots:
        if x > lo and x < hi:
            n_in += 1
    if n_in == 0:
        cuts = np.empty(2)
        cuts[0] = lo
        cuts[1] = hi
        return cuts
    inner = _sort(knots[(knots > lo) & (knots < hi)])
    k = _unique_codes(inner)
    cuts = np.empty(k.shape[0] + 2)
    cuts[0] = lo
    cuts[1:-1] = k
    cuts[-1] = hi
    if cuts.shape[0] - 1 > n_max:
        f = _linspace(0.0, float(cuts.shape[0] - 1), n_max + 1)
        sel = np.empty(n_max + 1)
        for i in range(n_max + 1):
            sel[i] = cuts[int(np.rint(f[i]))]
        cuts = sel
    return cuts


@njit(cache=True, error_model="numpy")
def kd_cells(ku, kv, pu, pv, nu, nv, L, ref, rational, box, error, k, max_depth, start_cells, share, W):
    """``tessellate._kd_cells``: leaf cells (n, 4) = u0, u1, v0, v1 whose two
    triangles are within ``error``, in the reference's order (by depth; the
    first halves of a depth's splits before the second halves)."""
    u0, u1, v0, v1 = box[0], box[1], box[2], box[3]
    cu = _span_cuts(ku, u0, u1, start_cells)
    cv = _span_cuts(kv, v0, v1, start_cells)
    ncu, ncv = cu.shape[0] - 1, cv.shape[0] - 1
    cells = np.empty((ncu * ncv, 4))
    for i in range(ncu):
        for j in range(ncv):
            c = cells[i * ncv + j]
            c[0] = cu[i]
            c[1] = cu[i + 1]
            c[2] = cv[j]
            c[3] = cv[j + 1]
    min_du = (u1 - u0) * 2.0 ** -max_depth
    min_dv = (v1 - v0) * 2.0 ** -max_depth
    f = W[19]  # np.linspace(0, 1, k + 1)
    n1 = k + 1
    nq = n1 * n1
    ndu, inv, left, right, T, A = W[2], W[3], W[4], W[5], W[6], W[7]
    G, d, gap = W[13], W[14], W[15]  # G rows 3q, 3q+1, 3q+2: S, Su, Sv at sample q = i * n1 + j
    nc = 4 if rational else 3
    leaves = np.empty((max(16, 2 * cells.shape[0]), 4))
    n_leaves = 0
    # the lines' spans and bases, kept per set of a cell's u (v) lines, and the
    # v sums along each v line (with the span pair they are for): both halves
    # of a cell split across u have its v lines (c2 + dv f[j], the same
    # numbers), across v its u lines, so a set is handed down (copied into
    # the next depth's sets: memory by depth, not by tree). cset[:, 0] / [:, 1]:
    # a cell's u / v set, -1: to compute
    n = cells.shape[0]
    USP = np.empty((n, n1), np.int64)
    UB = np.empty((n, n1, 2, pu + 1))
    VSP = np.empty((n, n1), np.int64)
    VB = np.empty((n, n1, 2, pv + 1))
    TC = np.empty((n, n1, pu + 1, 2, 4))
    TCP = np.empty((n, n1), np.int64)
    n_us = 0
    n_vs = 0
    cset = np.full((n, 2), -1, np.int64)
    for _depth in range(max_depth + 1):
        n = cells.shape[0]
        if n == 0:
            break
        split = np.zeros(n, np.bool_)
        along = np.zeros(n, np.bool_)
        cut_at = np.empty(n)
        n_split = 0
        for ci in range(n):
            c0, c1, c2, c3 = cells[ci, 0], cells[ci, 1], cells[ci, 2], cells[ci, 3]
            du = c1 - c0
            dv = c3 - c2
            us, vs = cset[ci, 0], cset[ci, 1]
            if us < 0:
                us = n_us
                n_us += 1
                cset[ci, 0] = us
                _line_set(ku, pu, nu, c0, du, f, USP[us], UB[us], ndu, inv, left, right)
            if vs < 0:
                vs = n_vs
                n_vs += 1
                cset[ci, 1] = vs
                _line_set(kv, pv, nv, c2, dv, f, VSP[vs], VB[vs], ndu, inv, left, right)
                TCP[vs] = -1
            bu_c = UB[us]
            bv_c = VB[vs]
            for j in range(n1):
                last = -1
                Tj = TC[vs, j]
                for i in range(n1):
                    pair = (USP[us, i] - pu) * (nv - pv) + (VSP[vs, j] - pv)
                    if pair != last:
                        if TCP[vs, j] != pair:
                            _tcontract(L, pair, pu, pv, 2, nc, bv_c, j, Tj)
                            TCP[vs, j] = pair
                        last = pair
                    _point(Tj, bu_c, i, pu, 1, rational, ref, pair, A, G, 3 * (i * n1 + j))
            P00 = 0
            Pm0 = 3 * (k * n1)
            P0m = 3 * k
            Pmm = 3 * (nq - 1)
            best = -np.inf
            w = 0
            for i in range(n1):
                a = f[i]
                for j in range(n1):
                    b = f[j]
                    q = i * n1 + j
                    g = 3 * q
                    for cc in range(3):
                        if a >= b:
                            lin = G[P00, cc] + a * (G[Pm0, cc] - G[P00, cc]) + b * (G[Pmm, cc] - G[Pm0, cc])
                        else:
                            lin = G[P00, cc] + b * (G[P0m, cc] - G[P00, cc]) + a * (G[Pmm, cc] - G[P0m, cc])
                        gap[cc] = G[g, cc] - lin
                    dq = _deviation(gap[0], gap[1], gap[2], G[g + 1, 0], G[g + 1, 1], G[g + 1, 2],
                                    G[g + 2, 0], G[g + 2, 1], G[g + 2, 2], share)
                    d[q] = dq
                    if q == 0 or (best == best and (dq > best or dq != dq)):
                        best = dq
                        w = q
            if best > error and (du > min_du or dv > min_dv):
                split[ci] = True
                n_split += 1
                # the split line: across the larger iso-line sag, else the longer side
                len_u = (_norm3(G[Pm0, 0] - G[P00, 0], G[Pm0, 1] - G[P00, 1], G[Pm0, 2] - G[P00, 2])
                         + _norm3(G[Pmm, 0] - G[P0m, 0], G[Pmm, 1] - G[P0m, 1], G[Pmm, 2] - G[P0m, 2]))
                len_v = (_norm3(G[P0m, 0] - G[P00, 0], G[P0m, 1] - G[P00, 1], G[P0m, 2] - G[P00, 2])
                         + _norm3(G[Pmm, 0] - G[Pm0, 0], G[Pmm, 1] - G[Pm0, 1], G[Pmm, 2] - G[Pm0, 2]))
                wi, wj = w // n1, w % n1
                fa = min(max(f[wi], 0.25), 0.75)
                fb = min(max(f[wj], 0.25), 0.75)
                sag_u = -np.inf
                sag_v = -np.inf
                for i in range(n1):
                    t = f[i]
                    for j in range(n1):
                        g = 3 * (i * n1 + j)
                        g0 = 3 * j  # (0, j)
                        gk = 3 * (k * n1 + j)  # (k, j)
                        x = G[g, 0] - ((1 - t) * G[g0, 0] + t * G[gk, 0])
                        y = G[g, 1] - ((1 - t) * G[g0, 1] + t * G[gk, 1])
                        z = G[g, 2] - ((1 - t) * G[g0, 2] + t * G[gk, 2])
                        sag_u = _nanmax(sag_u, _norm3(x, y, z))
                        tj = f[j]
                        h0 = 3 * (i * n1)  # (i, 0)
                        hk = 3 * (i * n1 + k)  # (i, k)
                        x = G[g, 0] - ((1 - tj) * G[h0, 0] + tj * G[hk, 0])
                        y = G[g, 1] - ((1 - tj) * G[h0, 1] + tj * G[hk, 1])
                        z = G[g, 2] - ((1 - tj) * G[h0, 2] + tj * G[hk, 2])
                        sag_v = _nanmax(sag_v, _norm3(x, y, z))
                if _nanmax(sag_u, sag_v) > 0.25 * best:
                    au = sag_u >= sag_v
                else:
                    au = len_u >= len_v
                if du <= min_du:
                    au = False
                elif dv <= min_dv:
                    au = True
                along[ci] = au
                cut_at[ci] = c0 + fa * du if au else c2 + fb * dv
            else:
                if n_leaves == leaves.shape[0]:
                    grown = np.empty((2 * leaves.shape[0], 4))
                    grown[:n_leaves] = leaves[:n_leaves]
                    leaves = grown
                leaves[n_leaves] = cells[ci]
                n_leaves += 1
        if n_split == 0:
            break
        nxt = np.empty((2 * n_split, 4))
        nset = np.full((2 * n_split, 2), -1, np.int64)
        USP2 = np.empty((2 * n_split, n1), np.int64)
        UB2 = np.empty((2 * n_split, n1, 2, pu + 1))
        VSP2 = np.empty((2 * n_split, n1), np.int64)
        VB2 = np.empty((2 * n_split, n1, 2, pv + 1))
        TC2 = np.empty((2 * n_split, n1, pu + 1, 2, 4))
        TCP2 = np.empty((2 * n_split, n1), np.int64)
        n_us = 0
        n_vs = 0
        m = 0
        for ci in range(n):
            if split[ci]:
                nxt[m] = cells[ci]
                nxt[m + n_split] = cells[ci]
                if along[ci]:  # a u line: new u lines, the same v lines
                    nxt[m, 1] = cut_at[ci]
                    nxt[m + n_split, 0] = cut_at[ci]
                    vs = cset[ci, 1]
                    VSP2[n_vs] = VSP[vs]
                    VB2[n_vs] = VB[vs]
                    TC2[n_vs] = TC[vs]
                    TCP2[n_vs] = TCP[vs]
                    nset[m, 1] = n_vs
                    nset[m + n_split, 1] = n_vs
                    n_vs += 1
                else:
                    nxt[m, 3] = cut_at[ci]
                    nxt[m + n_split, 2] = cut_at[ci]
                    us = cset[ci, 0]
                    USP2[n_us] = USP[us]
                    UB2[n_us] = UB[us]
                    nset[m, 0] = n_us
                    nset[m + n_split, 0] = n_us
                    n_us += 1
                m += 1
        cells = nxt
        cset = nset
        USP, UB, VSP, VB, TC, TCP = USP2, UB2, VSP2, VB2, TC2, TCP2
    return leaves[:n_leaves].copy()


# --------------------------------------------------------------------------
# step 2: the CDT's plane, trim segments, inner corners
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _plane(cells, box):
    """``tessellate._plane``: origin (2,) and scale (2,)."""
    n = cells.shape[0]
    lg = np.empty(n)
    for i in range(n):
        lg[i] = np.log((cells[i, 1] - cells[i, 0]) / (cells[i, 3] - cells[i, 2]))
    lg = _sort(lg)
    if n % 2:
        med = lg[n // 2]
    else:
        med = (lg[n // 2 - 1] + lg[n // 2]) / 2
    ratio = np.exp(med)
    origin = np.array([box[0], box[2]])
    ext = max(box[1] - box[0], box[3] - box[2])
    scale = np.empty(2)
    if ratio <= 1:
        scale[0] = 1.0 / ext
        scale[1] = ratio / ext
    else:
        scale[0] = (1.0 / ratio) / ext
        scale[1] = 1.0 / ext
    return origin, scale


@njit(cache=True, error_model="numpy")
def _to_plane(uv, origin, scale):
    out = np.empty((uv.shape[0], 2))
    for i in range(uv.shape[0]):
        out[i, 0] = (uv[i, 0] - origin[0]) * scale[0]
        out[i, 1] = (uv[i, 1] - origin[1]) * scale[1]
    return out


@njit(cache=True, error_model="numpy")
def _trim_edges(P, loop_offsets):
    """``tessellate._trim_edges``: kept point indices and the unique loop segments."""
    n = P.shape[0]
    nxt = np.empty(n, np.int64)
    for i in range(n):
        nxt[i] = i + 1
    for j in range(1, loop_offsets.shape[0]):
        nxt[loop_offsets[j] - 1] = loop_offsets[j - 1]
    keep_v, vid = _grid_merge(P)
    nk = keep_v.shape[0]
    codes = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        a, b = vid[i], vid[nxt[i]]
        if a != b:
            codes[m] = min(a, b) * (nk + 1) + max(a, b)
            m += 1
    u = _unique_codes(codes[:m])
    e = np.empty((u.shape[0], 2), np.int64)
    for i in range(u.shape[0]):
        e[i, 0] = u[i] // (nk + 1)
        e[i, 1] = u[i] % (nk + 1)
    return keep_v, e


@njit(cache=True, error_model="numpy", _nrt=False)
def _inside1(px, py, ax, ay, bx, by):
    """Even-odd test of one point against segments a -> b (``tessellate._inside``)."""
    cnt = 0
    for s in range(ax.shape[0]):
        ya, yb = ay[s], by[s]
        if (ya > py) != (yb > py):
            x = ax[s] + (py - ya) * (bx[s] - ax[s]) / (yb - ya)
            if px < x:
                cnt += 1
    return cnt % 2 == 1


@njit(cache=True, error_model="numpy")
def inside(pts, seg_a, seg_b):
    """``tessellate._inside``: even-odd point-in-region test of pts (n, 2)."""
    ax, ay = seg_a[:, 0].copy(), seg_a[:, 1].copy()
    bx, by = seg_b[:, 0].copy(), seg_b[:, 1].copy()
    out = np.empty(pts.shape[0], np.bool_)
    for i in range(pts.shape[0]):
        out[i] = _inside1(pts[i, 0], pts[i, 1], ax, ay, bx, by)
    return out


@njit(cache=True, error_model="numpy", _nrt=False)
def _far_from_segments(px, py, ax, ay, dx, dy, dd, gaps):
    """Farther than gaps[s] from every segment s (``tessellate._clear_of_segments``)."""
    for s in range(ax.shape[0]):
        t = ((px - ax[s]) * dx[s] + (py - ay[s]) * dy[s]) / dd[s]
        t = min(max(t, 0.0), 1.0)
        qx = ax[s] + t * dx[s]
        qy = ay[s] + t * dy[s]
        ex, ey = px - qx, py - qy
        if not np.sqrt(ex * ex + ey * ey) > gaps[s]:
            return False
    return True


@njit(cache=True, error_model="numpy", _nrt=False)
def _hits_rect(lx, ly, hx, hy, ax, ay, dx, dy):
    """Some segment meets the rectangle [l, h] (``tessellate._hits_rect``)."""
    inf = np.inf
    for s in range(ax.shape[0]):
        if dx[s] == 0:
            if ax[s] >= lx and ax[s] <= hx:
                tmin_x, tmax_x = -inf, inf
            else:
                tmin_x, tmax_x = inf, -inf
        else:
            t1 = (lx - ax[s]) / dx[s]
            t2 = (hx - ax[s]) / dx[s]
            tmin_x, tmax_x = min(t1, t2), max(t1, t2)
        if dy[s] == 0:
            if ay[s] >= ly and ay[s] <= hy:
                tmin_y, tmax_y = -inf, inf
            else:
                tmin_y, tmax_y = inf, -inf
        else:
            t1 = (ly - ay[s]) / dy[s]
            t2 = (hy - ay[s]) / dy[s]
            tmin_y, tmax_y = min(t1, t2), max(t1, t2)
        t0 = max(max(tmin_x, tmin_y), 0.0)
        t1_ = min(min(tmax_x, tmax_y), 1.0)
        if t0 <= t1_:
            return True
    return False


@njit(cache=True, error_model="numpy", _nrt=False)
def _emit(lst, pa, pb, codes, n_codes, base):
    """Codes of the segments between consecutive corners lst[pa..pb]."""
    for r in range(pa, pb):
        x, y = lst[r], lst[r + 1]
        codes[n_codes] = min(x, y) * base + max(x, y)
        n_codes += 1
    return n_codes


@njit(cache=True, error_model="numpy")
def _inner_corners(cells, origin, scale, B, e, bxyz, error):
    """``tessellate._inner_corners``: (u, v) of the usable kd corners (clear
    of each trim segment by ``tessellate._corner_gaps``) and the
    constraints (the loop segments, then the clear cells' sides)."""
    ns = e.shape[0]
    ax, ay = np.empty(ns), np.empty(ns)
    bx, by = np.empty(ns), np.empty(ns)
    dx, dy, dd = np.empty(ns), np.empty(ns), np.empty(ns)
    for s in range(ns):
        ax[s], ay[s] = B[e[s, 0], 0], B[e[s, 0], 1]
        bx[s], by[s] = B[e[s, 1], 0], B[e[s, 1], 1]
        dx[s], dy[s] = bx[s] - ax[s], by[s] - ay[s]
        dd[s] = max(dx[s] * dx[s] + dy[s] * dy[s], 1e-300)
    k = cells.shape[0]
    # the corners, unique and sorted by (u, v); cid: the four of each cell, counter-clockwise
    X = np.empty(4 * k)
    Y = np.empty(4 * k)
    for i in range(k):
        X[i], Y[i] = cells[i, 0], cells[i, 2]
        X[k + i], Y[k + i] = cells[i, 1], cells[i, 2]
        X[2 * k + i], Y[2 * k + i] = cells[i, 1], cells[i, 3]
        X[3 * k + i], Y[3 * k + i] = cells[i, 0], cells[i, 3]
    o = _lexorder(X, Y)
    inv = np.empty(4 * k, np.int64)
    nc = 0
    for r in range(4 * k):
        i = o[r]
        if r > 0 and X[i] == X[o[r - 1]] and Y[i] == Y[o[r - 1]]:
            inv[i] = nc - 1
        else:
            inv[i] = nc
            nc += 1
    corners = np.empty((nc, 2))
    for r in range(4 * k):
        corners[inv[r], 0] = X[r]
        corners[inv[r], 1] = Y[r]
    bmin0, bmax0 = np.inf, -np.inf
    bmin1, bmax1 = np.inf, -np.inf
    for i in range(B.shape[0]):
        bmin0, bmax0 = min(bmin0, B[i, 0]), max(bmax0, B[i, 0])
        bmin1, bmax1 = min(bmin1, B[i, 1]), max(bmax1, B[i, 1])
    gap = 1e-7 * max(bmax0 - bmin0, bmax1 - bmin1)
    gaps = np.empty(ns)
    for s in range(ns):
        luv = np.sqrt(dx[s] * dx[s] + dy[s] * dy[s])
        g0 = bxyz[e[s, 1], 0] - bxyz[e[s, 0], 0]
        g1 = bxyz[e[s, 1], 1] - bxyz[e[s, 0], 1]
        g2 = bxyz[e[s, 1], 2] - bxyz[e[s, 0], 2]
        l3 = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        sag = min(0.25 * luv, error * luv / l3) if l3 > 0 else 0.0
        gaps[s] = max(sag, gap)
    C = _to_plane(corners, origin, scale)
    ok = np.empty(nc, np.bool_)
    for i in range(nc):
        ok[i] = _inside1(C[i, 0], C[i, 1], ax, ay, bx, by) and \
            _far_from_segments(C[i, 0], C[i, 1], ax, ay, dx, dy, dd, gaps)
    n_ok = 0
    index = np.empty(nc, np.int64)
    for i in range(nc):
        if ok[i]:
            n_ok += 1
        index[i] = n_ok - 1 + B.shape[0]
    inner_uv = np.empty((n_ok, 2))
    for i in range(nc):
        if ok[i]:
            inner_uv[index[i] - B.shape[0]] = corners[i]
    # positions of the usable corners along lines of constant u (sorted by (u, v): corner
    # order) and constant v (sorted by (v, u))
    ids = np.empty(n_ok, np.int64)
    m = 0
    for i in range(nc):
        if ok[i]:
            ids[m] = i
            m += 1
    pos_uv = np.full(nc, -1, np.int64)
    for r in range(n_ok):
        pos_uv[ids[r]] = r
    ov = _lexorder(corners[ids, 1].copy(), corners[ids, 0].copy())
    vu_ids = ids[ov]
    pos_vu = np.full(nc, -1, np.int64)
    for r in range(n_ok):
        pos_vu[vu_ids[r]] = r
    codes = np.empty(0, np.int64)
    n_codes = 0
    base = nc + 1
    for ci in range(k):
        c00, c10, c11, c01 = inv[ci], inv[k + ci], inv[2 * k + ci], inv[3 * k + ci]
        if not (ok[c00] and ok[c10] and ok[c11] and ok[c01]):
            continue
        lx = (cells[ci, 0] - origin[0]) * scale[0] - gap
        ly = (cells[ci, 2] - origin[1]) * scale[1] - gap
        hx = (cells[ci, 1] - origin[0]) * scale[0] + gap
        hy = (cells[ci, 3] - origin[1]) * scale[1] + gap
        if _hits_rect(lx, ly, hx, hy, ax, ay, dx, dy):
            continue
        need = (pos_vu[c10] - pos_vu[c00]) + (pos_vu[c11] - pos_vu[c01]) \
            + (pos_uv[c01] - pos_uv[c00]) + (pos_uv[c11] - pos_uv[c10])
        if n_codes + need > codes.shape[0]:
            grown = np.empty(max(2 * codes.shape[0], n_codes + need, 64), np.int64)
            grown[:n_codes] = codes[:n_codes]
            codes = grown
        n_codes = _emit(vu_ids, pos_vu[c00], pos_vu[c10], codes, n_codes, base)
        n_codes = _emit(vu_ids, pos_vu[c01], pos_vu[c11], codes, n_codes, base)
        n_codes = _emit(ids, pos_uv[c00], pos_uv[c01], codes, n_codes, base)
        n_codes = _emit(ids, pos_uv[c10], pos_uv[c11], codes, n_codes, base)
    u = _unique_codes(codes[:n_codes])
    cons = np.empty((ns + u.shape[0], 2), np.int64)
    cons[:ns] = e
    for i in range(u.shape[0]):
        cons[ns + i, 0] = index[u[i] // base]
        cons[ns + i, 1] = index[u[i] % base]
    return inner_uv, cons


@njit(cache=True, error_model="numpy")
def _cdt_input(B, inner_uv, origin, scale, constraints, n_trim):
    """``tessellate._triangulate``'s input side: the CDT's vertices (the grid
    merge of B and the inner points in the plane), the representatives, the
    CDT's edges (uint32) and its trim edges."""
    nb, ni = B.shape[0], inner_uv.shape[0]
    if ni == 0:  # B is merged already (``_trim_edges``): each point its own representative
        verts = B
        rep = np.arange(nb)
        to_cdt = rep
        cverts = B
    else:
        verts = np.empty((nb + ni, 2))
        verts[:nb] = B
        verts[nb:] = _to_plane(inner_uv, origin, scale)
        rep, to_cdt = _grid_merge(verts)
        cverts = verts[rep].copy()
    ne = constraints.shape[0]
    ecdt = np.empty((ne, 2), np.uint32)
    trim = np.empty((ne, 2), np.int64)
    m = 0
    mt = 0
    for i in range(ne):
        a, b = to_cdt[constraints[i, 0]], to_cdt[constraints[i, 1]]
        if a != b:
            ecdt[m, 0] = a
            ecdt[m, 1] = b
            m += 1
            if i < n_trim:
                trim[mt, 0] = a
                trim[mt, 1] = b
                mt += 1
    return verts, rep, cverts, ecdt[:m].copy(), trim[:mt].copy()


@njit(cache=True, error_model="numpy")
def cdt_input(B, inner_uv, origin, scale, constraints, n_trim):
    return _cdt_input(B, inner_uv, origin, scale, constraints, n_trim)


@njit(cache=True, error_model="numpy", inline="always")
def prepare(ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, loop_uv,
            loop_offsets, seam_xyz, seam_id, error, samples, max_depth, start_cells, share, W):
    """Steps 1-2 of ``tessellate`` up to the first CDT: status (0: go on, 1: the
    loops' box is empty, 2: fewer than 3 trim segments), origin, scale, kept
    loop points, B (their plane points), e (trim segments), the inner (u, v),
    the constraints, the boundary's (u, v), positions, Seam Graph ids and
    offsets from the surface, their Su, Sv and texture coordinates
    (``vertices_eval``) and the first CDT input (``cdt_input``)."""
    z1 = np.zeros(0)
    z2 = np.zeros((0, 2))
    zi = np.zeros((0, 2), np.int64)
    z0 = np.zeros(0, np.int64)
    z3 = np.zeros((0, 3))
    d0, d1, d2, d3 = ku[pu], ku[nu], kv[pv], kv[nv]
    lo0, lo1 = np.inf, np.inf
    hi0, hi1 = -np.inf, -np.inf
    for i in range(loop_uv.shape[0]):
        lo0, hi0 = min(lo0, loop_uv[i, 0]), max(hi0, loop_uv[i, 0])
        lo1, hi1 = min(lo1, loop_uv[i, 1]), max(hi1, loop_uv[i, 1])
    box = np.array([max(lo0, d0), min(hi0, d1), max(lo1, d2), min(hi1, d3)])
    empty = (z1, z1, z0, z2, zi, z2, zi, z2, z3, z0, z3, np.zeros((0, 2, 3)), z2, z2, z0, z2,
             np.zeros((0, 2), np.uint32), zi)
    if box[1] <= box[0] or box[3] <= box[2]:
        return (1,) + empty
    cells = kd_cells(ku, kv, pu, pv, nu, nv, L, ref, rational, box, error, samples, max_depth, start_cells, share, W)
    origin, scale = _plane(cells, box)
    P = _to_plane(loop_uv, origin, scale)
    keep_v, e = _trim_edges(P, loop_offsets)
    if e.shape[0] < 3:
        return (2,) + empty
    B = P[keep_v]
    bnd_xyz = seam_xyz[keep_v]
    inner_uv, cons = _inner_corners(cells, origin, scale, B, e, bnd_xyz, error)
    nb = keep_v.shape[0]
    bnd_uv = loop_uv[keep_v]
    bnd_id = np.empty(nb, np.int64)
    for i in range(nb):
        bnd_id[i] = seam_id[keep_v[i]]
    S, bnd_d1, bnd_st = vertices_eval(ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv, tnu, tnv, tL,
                                      tref, trational, bnd_uv[:, 0].copy(), bnd_uv[:, 1].copy(), W)
    bnd_off = np.empty((nb, 3))
    for i in range(nb):
        for c in range(3):
            bnd_off[i, c] = bnd_xyz[i, c] - S[i, c]
    verts, rep, cverts, ecdt, trim = _cdt_input(B, inner_uv, origin, scale, cons, e.shape[0])
    return (0, origin, scale, keep_v, B, e, inner_uv, cons, bnd_uv, bnd_xyz, bnd_id, bnd_off, bnd_d1, bnd_st, verts,
            rep, cverts, ecdt, trim)


# --------------------------------------------------------------------------
# step 2b: inside/outside regions of the CDT
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", _nrt=False)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, error_model="numpy")
def inside_regions(tri, vx, vy, trim, seg_a, seg_b):
    """``tessellate._inside_regions``: (t,) bool, triangles inside the trim region
    (regions joined across non-trim edges, the area-weighted even-odd vote of
    their centroids, flat slivers with an open non-trim side peeled)."""
    t = tri.shape[0]
    n = vx.shape[0] + 1
    tc = np.empty(trim.shape[0], np.int64)
    for i in range(trim.shape[0]):
        a, b = np.int64(trim[i, 0]), np.int64(trim[i, 1])
        tc[i] = min(a, b) * n + max(a, b)
    tc = _sort(tc)
    code = np.empty(3 * t, np.int64)
    for k in range(3):
        for i in range(t):
            a, b = np.int64(tri[i, k]), np.int64(tri[i, (k + 1) % 3])
            code[k * t + i] = min(a, b) * n + max(a, b)
    wall = np.empty(3 * t, np.bool_)
    for j in range(3 * t):
        wall[j] = _contains(tc, code[j])
    order = _argsort(code)
    parent = np.arange(t)
    for r in range(1, 3 * t):
        j0, j1 = order[r - 1], order[r]
        if code[j0] == code[j1] and not wall[j1]:
            ra, rb = _find(parent, j0 % t), _find(parent, j1 % t)
            if ra != rb:
                if ra < rb:
                    parent[rb] = ra
                else:
                    parent[ra] = rb
    ns = seg_a.shape[0]
    ax, ay = seg_a[:, 0].copy(), seg_a[:, 1].copy()
    bx, by = seg_b[:, 0].copy(), seg_b[:, 1].copy()
    area = np.empty(t)
    flat = np.empty(t, np.bool_)
    s_in = np.zeros(t)
    s_all = np.zeros(t)
    root = np.empty(t, np.int64)
    for i in range(t):
        i0, i1, i2 = tri[i, 0], tri[i, 1], tri[i, 2]
        x0, y0, x1, y1, x2, y2 = vx[i0], vy[i0], vx[i1], vy[i1], vx[i2], vy[i2]
        ar = 0.5 * np.abs((x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0))
        area[i] = ar
        cx = ((x0 + x1) + x2) / 3
        cy = ((y0 + y1) + y2) / 3
        ins = _inside1(cx, cy, ax, ay, bx, by)
        r = _find(parent, i)
        root[i] = r
        s_in[r] += ar * (1.0 if ins else 0.0)
        s_all[r] += ar
        side = -np.inf
        for ex, ey in ((x1 - x0, y1 - y0), (x2 - x1, y2 - y1), (x0 - x2, y0 - y2)):
            side = _nanmax(side, np.sqrt(ex * ex + ey * ey))
        flat[i] = ar <= 1e-9 * side * side
    keep = np.empty(t, np.bool_)
    any_flat = False
    for i in range(t):
        keep[i] = s_in[root[i]] > 0.5 * s_all[root[i]]
        any_flat = any_flat or (keep[i] and flat[i])
    if not any_flat:
        return keep
    open_side = np.zeros(3 * t, np.bool_)
    while True:
        for j in range(3 * t):
            open_side[j] = False
        r = 0
        while r < 3 * t:
            s = r
            while s + 1 < 3 * t and code[order[s + 1]] == code[order[r]]:
                s += 1
            cnt = 0
            for q in range(r, s + 1):
                if keep[order[q] % t]:
                    cnt += 1
            if cnt == 1:
                for q in range(r, s + 1):
                    j = order[q]
                    if keep[j % t] and not wall[j]:
                        open_side[j] = True
            r = s + 1
        peeled = False
        for i in range(t):
            if keep[i] and flat[i] and (open_side[i] or open_side[t + i] or open_side[2 * t + i]):
                keep[i] = False
                peeled = True
        if not peeled:
            break
        more = False
        for i in range(t):
            more = more or (keep[i] and flat[i])
        if not more:
            break
    return keep


# --------------------------------------------------------------------------
# step 3: the check pass
# --------------------------------------------------------------------------


# the check pass's samples (``tessellate._BARY``, then the edge midpoints)
_W = np.array([[1 / 3, 1 / 3, 1 / 3], [0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6],
               [0.45, 0.45, 0.1], [0.1, 0.45, 0.45], [0.45, 0.1, 0.45],
               [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])
_NIN = 7  # samples inside; the last three are the midpoints of sides 0-1, 1-2, 2-0
_NSAMP = 10


@njit(cache=True, error_model="numpy", _nrt=False)
def _foot_step(g0, g1, g2, su0, su1, su2, sv0, sv1, sv2, u, v, u0, u1, v0, v1):
    """One Gauss-Newton step from (u, v) towards the foot of the mesh point
    S(u, v) - g: (solved, u', v') within the knot domain."""
    a = (su0 * su0 + su1 * su1) + su2 * su2
    b = (su0 * sv0 + su1 * sv1) + su2 * sv2
    c = (sv0 * sv0 + sv1 * sv1) + sv2 * sv2
    r0 = -((su0 * g0 + su1 * g1) + su2 * g2)
    r1 = -((sv0 * g0 + sv1 * g1) + sv2 * g2)
    det = a * c - b * b
    if not (det > 1e-12 * a * c):
        return False, u, v
    du = (c * r0 - b * r1) / det
    dv = (a * r1 - b * r0) / det
    return True, min(max(u + du, u0), u1), min(max(v + dv, v0), v1)


# the foot steps' distance counts this much more: it bounds the distance at
# the sample, and the estimate also covers the triangle between samples
FOOT_MARGIN = 1.05
# Gauss-Newton steps towards the foot (one left 16 car body patches at
# 1e-4x short of target, at 1.01-1.11x; two leave none)
FOOT_STEPS = 2


@njit(cache=True, error_model="numpy", _nrt=False)
def _projected(normal, shared, p):
    """``_deviation`` where its share decided: the share, but no more than
    FOOT_MARGIN x the distance p to the nearest surface point the foot steps
    reached (a real surface point: p bounds the distance to the surface),
    and at least the normal component."""
    if p != p:
        return p
    p = FOOT_MARGIN * p
    q = shared if shared <= p else p
    return normal if normal >= q else q


@njit(cache=True, error_model="numpy")
def triangle_errors(ku, kv, pu, pv, nu, nv, L, ref, rational, uv, xyz, tri, boundary_edges, offset, share, W):
    """``tessellate._triangle_errors``: per triangle the largest sampled
    distance, its fixable part, the (u, v) of the worst fixable sample, and
    which sides are inner (not trim segments).  The samples are evaluated in
    one batch (``_eval_many``), their foot steps (``tessellate._projected_deviation``)
    in a second; an inner side's midpoint once for both its
    triangles: its (u, v), chord point and offset are (x + y) + 0 in the one
    and (y + x) + 0 or (0 + y) + x in the other, the same numbers."""
    m = tri.shape[0]
    n = uv.shape[0] + 1
    bc = np.empty(boundary_edges.shape[0], np.int64)
    for i in range(boundary_edges.shape[0]):
        a, b = boundary_edges[i, 0], boundary_edges[i, 1]
        bc[i] = min(a, b) * n + max(a, b)
    bc = _sort(bc)
    nz = np.zeros(uv.shape[0], np.bool_)  # vertices off the surface (offset != 0)
    for v in range(offset.shape[0]):
        nz[v] = offset[v, 0] != 0 or offset[v, 1] != 0 or offset[v, 2] != 0
    err = np.empty(m)
    fixable = np.empty(m)
    worst_uv = np.empty((m, 2))
    inner = np.empty((m, 3), np.bool_)
    g, h = W[17], W[18]
    sides = np.empty(3 * m, np.int64)  # side k of triangle i at 3 i + k: its edge's id
    for i in range(m):
        for k in range(3):
            a, b = tri[i, k], tri[i, (k + 1) % 3]
            c = min(a, b) * n + max(a, b)
            sides[3 * i + k] = c
            inner[i, k] = not _contains(bc, c)
    order = _argsort(sides)
    n_edges = 0
    last = -1
    for r in range(3 * m):
        c = sides[order[r]]
        if r == 0 or c != last:
            n_edges += 1
            last = c
        sides[order[r]] = n_edges - 1
    # the samples: sid[i, q] its index (-1: a trim segment's midpoint, not sampled)
    sid = np.empty((m, _NSAMP), np.int64)
    edge_sample = np.full(n_edges, -1, np.int64)
    su = np.empty(_NSAMP * m)
    sv = np.empty(_NSAMP * m)
    ns = 0
    for i in range(m):
        t0, t1, t2 = tri[i, 0], tri[i, 1], tri[i, 2]
        for q in range(_NSAMP):
            if q >= _NIN:
                if not inner[i, q - _NIN]:
                    sid[i, q] = -1
                    continue
                ed = sides[3 * i + q - _NIN]
                if edge_sample[ed] >= 0:
                    sid[i, q] = edge_sample[ed]
                    continue
                edge_sample[ed] = ns
            w0, w1, w2 = _W[q, 0], _W[q, 1], _W[q, 2]
            su[ns] = (w0 * uv[t0, 0] + w1 * uv[t1, 0]) + w2 * uv[t2, 0]
            sv[ns] = (w0 * uv[t0, 1] + w1 * uv[t1, 1]) + w2 * uv[t2, 1]
            sid[i, q] = ns
            ns += 1
    OUT = np.empty((ns, 3, 3))
    _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, su[:ns], sv[:ns], W, OUT, L, ref, rational, _NO[0], W[16])
    # each sample's gap to the mesh point (g) and to the point on the
    # vertices' surface points (h, where a vertex is off the surface): the
    # normal component and the whole gap (``_gap_parts``)
    gn = np.empty(ns)
    gf = np.empty(ns)
    hn = np.empty(ns)
    hf = np.empty(ns)
    mesh_pt = np.empty((ns, 2, 3))  # the mesh point, and the point on the vertices' surface points
    gaps = np.empty((ns, 2, 3))  # g and h
    has_h = np.zeros(ns, np.bool_)
    done = np.zeros(ns, np.bool_)
    for i in range(m):
        t0, t1, t2 = tri[i, 0], tri[i, 1], tri[i, 2]
        off_t = nz[t0] or nz[t1] or nz[t2]
        for q in range(_NSAMP):
            k = sid[i, q]
            if k < 0 or done[k]:
                continue
            w0, w1, w2 = _W[q, 0], _W[q, 1], _W[q, 2]
            out = OUT[k]
            for c in range(3):
                lin = (w0 * xyz[t0, c] + w1 * xyz[t1, c]) + w2 * xyz[t2, c]
                ow = (w0 * offset[t0, c] + w1 * offset[t1, c]) + w2 * offset[t2, c]
                g[c] = out[0, c] - lin
                h[c] = g[c] + ow
                mesh_pt[k, 0, c] = lin
                mesh_pt[k, 1, c] = lin - ow
                gaps[k, 0, c] = g[c]
                gaps[k, 1, c] = h[c]
            gn[k], gf[k] = _gap_parts(g[0], g[1], g[2], out[1, 0], out[1, 1], out[1, 2], out[2, 0], out[2, 1],
                                      out[2, 2])
            has_h[k] = off_t  # no vertex off the surface: the offset term is 0 and fx is d
            if off_t:
                hn[k], hf[k] = _gap_parts(h[0], h[1], h[2], out[1, 0], out[1, 1], out[1, 2], out[2, 0], out[2, 1],
                                          out[2, 2])
            done[k] = True
    # where the share of the whole gap decides, the gap is mostly the
    # parametrization sliding along the surface: Gauss-Newton steps towards
    # the mesh point's foot give surface points whose distance is a truer
    # bound (``tessellate._projected_deviation``)
    pu_ = np.empty(2 * ns)
    pv_ = np.empty(2 * ns)
    req = np.empty(2 * ns, np.int64)
    nr = 0
    for k in range(ns):
        for w in range(2):
            if w == 1 and not has_h[k]:
                continue
            nrm, full = (gn[k], gf[k]) if w == 0 else (hn[k], hf[k])
            if not (share * full > nrm):
                continue
            out = OUT[k]
            ok, uu, vv = _foot_step(gaps[k, w, 0], gaps[k, w, 1], gaps[k, w, 2], out[1, 0], out[1, 1], out[1, 2],
                                    out[2, 0], out[2, 1], out[2, 2], su[k], sv[k], ku[pu], ku[nu], kv[pv], kv[nv])
            if ok:
                pu_[nr] = uu
                pv_[nr] = vv
                req[nr] = 2 * k + w
                nr += 1
    P2 = np.empty((nr, 3, 3))
    best = np.full(nr, np.inf)
    for it in range(FOOT_STEPS):
        if not nr:
            break
        if it:
            for r in range(nr):
                k, w = req[r] // 2, req[r] % 2
                ok, uu, vv = _foot_step(P2[r, 0, 0] - mesh_pt[k, w, 0], P2[r, 0, 1] - mesh_pt[k, w, 1],
                                        P2[r, 0, 2] - mesh_pt[k, w, 2], P2[r, 1, 0], P2[r, 1, 1], P2[r, 1, 2],
                                        P2[r, 2, 0], P2[r, 2, 1], P2[r, 2, 2], pu_[r], pv_[r], ku[pu], ku[nu],
                                        kv[pv], kv[nv])
                pu_[r], pv_[r] = uu, vv
        _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, pu_[:nr], pv_[:nr], W, P2, L, ref, rational, _NO[0],
                   W[16])
        for r in range(nr):
            k, w = req[r] // 2, req[r] % 2
            p = _norm3(P2[r, 0, 0] - mesh_pt[k, w, 0], P2[r, 0, 1] - mesh_pt[k, w, 1], P2[r, 0, 2] - mesh_pt[k, w, 2])
            if p < best[r] or p != p:
                best[r] = p
    sd = np.empty(ns)
    sf = np.empty(ns)
    for k in range(ns):
        if done[k]:
            sd[k] = _nanmax(gn[k], share * gf[k])
            sf[k] = _nanmax(hn[k], share * hf[k]) if has_h[k] else sd[k]
    for r in range(nr):
        k, w = req[r] // 2, req[r] % 2
        p = best[r]
        if w == 0:
            sd[k] = _projected(gn[k], share * gf[k], p)
            if not has_h[k]:
                sf[k] = sd[k]
        else:
            sf[k] = _projected(hn[k], share * hf[k], p)
    for i in range(m):
        t0, t1, t2 = tri[i, 0], tri[i, 1], tri[i, 2]
        dmax = -np.inf
        fbest = 0.0
        wbest = 0
        for q in range(_NSAMP):
            k = sid[i, q]
            if k < 0:  # 0 at a trim segment's midpoint
                d = 0.0
                fx = 0.0
            else:
                d = sd[k]
                fx = sf[k]
            dmax = _nanmax(dmax, d)
            if q == 0 or (fbest == fbest and (fx > fbest or fx != fx)):
                fbest = fx
                wbest = q
        err[i] = dmax
        fixable[i] = fbest
        w0, w1, w2 = _W[wbest, 0], _W[wbest, 1], _W[wbest, 2]
        worst_uv[i, 0] = (w0 * uv[t0, 0] + w1 * uv[t1, 0]) + w2 * uv[t2, 0]
        worst_uv[i, 1] = (w0 * uv[t0, 1] + w1 * uv[t1, 1]) + w2 * uv[t2, 1]
    return err, fixable, worst_uv, inner


@njit(cache=True, error_model="numpy")
def check(tri_cdt, vx, vy, rep, n_in, trim, B, e, ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv,
          tnu, tnv, tL, tref, trational, bnd_uv, inner_uv, bnd_xyz, bnd_off, bnd_d1, bnd_st, origin, scale, error,
          share, W):
    """After one CDT (``tri_cdt`` over its vertices vx, vy): the triangles
    inside (in the caller's vertex ids: the CDT input, then its crossing
    vertices), all (u, v), positions (the boundary's from the Seam Graph),
    Su and Sv, texture coordinates, per triangle the error, its fixable
    part, the worst sample's (u, v) and inner sides, the crossing vertices,
    the largest fixable error and whether any triangle is above ``error``."""
    t = tri_cdt.shape[0]
    ns = e.shape[0]
    seg_a = np.empty((ns, 2))
    seg_b = np.empty((ns, 2))
    for s in range(ns):
        seg_a[s] = B[e[s, 0]]
        seg_b[s] = B[e[s, 1]]
    keep = inside_regions(tri_cdt, vx, vy, trim, seg_a, seg_b) if t else np.zeros(0, np.bool_)
    n_rep = rep.shape[0]
    n_extra = vx.shape[0] - n_rep
    nk = 0
    for i in range(t):
        if keep[i]:
            nk += 1
    tri = np.empty((nk, 3), np.int64)
    m = 0
    for i in range(t):
        if keep[i]:
            for k in range(3):
                c = np.int64(tri_cdt[i, k])
                tri[m, k] = rep[c] if c < n_rep else n_in + (c - n_rep)
            m += 1
    nb, ni = bnd_uv.shape[0], inner_uv.shape[0]
    nuv = nb + ni + n_extra
    uv = np.empty((nuv, 2))
    uv[:nb] = bnd_uv
    uv[nb:nb + ni] = inner_uv
    for j in range(n_extra):
        uv[nb + ni + j, 0] = vx[n_rep + j] / scale[0] + origin[0]
        uv[nb + ni + j, 1] = vy[n_rep + j] / scale[1] + origin[1]
    S, D1, ST = vertices_eval(ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv, tnu, tnv, tL, tref,
                              trational, uv[nb:, 0].copy(), uv[nb:, 1].copy(), W)
    xyz = np.empty((nuv, 3))
    d1 = np.empty((nuv, 2, 3))
    st = np.empty((nuv, 2))
    xyz[:nb] = bnd_xyz
    d1[:nb] = bnd_d1
    st[:nb] = bnd_st
    xyz[nb:] = S
    d1[nb:] = D1
    st[nb:] = ST
    if nk == 0:
        return (tri, uv, xyz, d1, st, np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros((0, 3), np.bool_),
                n_extra, 0.0, False)
    off = np.zeros((nuv, 3))
    off[:nb] = bnd_off
    err, fixable, worst_uv, inner = triangle_errors(ku, kv, pu, pv, nu, nv, L, ref, rational, uv, xyz, tri, e, off,
                                                    share, W)
    fmax = -np.inf
    bad = False
    for i in range(nk):
        fmax = _nanmax(fmax, fixable[i])
        bad = bad or fixable[i] > error
    return tri, uv, xyz, d1, st, err, fixable, worst_uv, inner, n_extra, fmax, bad


@njit(cache=True, error_model="numpy")
def split(tri, fixable, error, inner, worst_uv, uv, origin, scale, n_in, constraints, inner_uv, B, n_trim):
    """``tessellate._split_failing`` on the triangles above ``error``, then the
    next CDT input: (inner (u, v), constraints, ``cdt_input``'s five)."""
    m = tri.shape[0]
    nbad = 0
    for i in range(m):
        if fixable[i] > error:
            nbad += 1
    base = n_in + 1
    pcodes = np.empty(nbad, np.int64)
    np_ = 0
    lone = np.empty((nbad, 2))
    nl = 0
    for i in range(m):
        if not fixable[i] > error:
            continue
        best = -np.inf
        kb = 0
        for k in range(3):
            a, b = tri[i, k], tri[i, (k + 1) % 3]
            if inner[i, k] and a < n_in and b < n_in:
                ex = (uv[b, 0] - origin[0]) * scale[0] - (uv[a, 0] - origin[0]) * scale[0]
                ey = (uv[b, 1] - origin[1]) * scale[1] - (uv[a, 1] - origin[1]) * scale[1]
                side = np.sqrt(ex * ex + ey * ey)
            else:
                side = -1.0
            if k == 0 or (best == best and (side > best or side != side)):
                best = side
                kb = k
        if best > 0:
            a, b = tri[i, kb], tri[i, (kb + 1) % 3]
            pcodes[np_] = min(a, b) * base + max(a, b)
            np_ += 1
        else:
            lone[nl] = worst_uv[i]
            nl += 1
    pc = _unique_codes(pcodes[:np_])
    npair = pc.shape[0]
    ni = inner_uv.shape[0]
    new_inner = np.empty((ni + npair + nl, 2))
    new_inner[:ni] = inner_uv
    for j in range(npair):
        a, b = pc[j] // base, pc[j] % base
        for c in range(2):
            new_inner[ni + j, c] = 0.5 * (uv[a, c] + uv[b, c])
    new_inner[ni + npair:] = lone[:nl]
    nc = constraints.shape[0]
    hit = np.zeros(nc, np.bool_)
    nh = 0
    for i in range(nc):
        a, b = constraints[i, 0], constraints[i, 1]
        if _contains(pc, min(a, b) * base + max(a, b)):
            hit[i] = True
            nh += 1
    if nh:
        cons = np.empty((nc + nh, 2), np.int64)
        r = 0
        for i in range(nc):
            if not hit[i]:
                a, b = constraints[i, 0], constraints[i, 1]
                cons[r, 0], cons[r, 1] = min(a, b), max(a, b)
                r += 1
        h = 0
        for i in range(nc):
            if hit[i]:
                a, b = constraints[i, 0], constraints[i, 1]
                mid = n_in + np.searchsorted(pc, min(a, b) * base + max(a, b))
                cons[r + h, 0], cons[r + h, 1] = min(a, b), mid
                cons[r + nh + h, 0], cons[r + nh + h, 1] = mid, max(a, b)
                h += 1
    else:
        cons = constraints.copy()
    verts, rep, cverts, ecdt, trim = _cdt_input(B, new_inner, origin, scale, cons, n_trim)
    return new_inner, cons, verts, rep, cverts, ecdt, trim


# --------------------------------------------------------------------------
# finish: folds, orientation, compaction, normals, texture
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def cancel_folds(tri, bnd_id):
    """``tessellate._cancel_folds``: the triangles that are not folds."""
    m = tri.shape[0]
    if m == 0:
        return tri.copy()
    nid = 0
    for i in range(m):
        for k in range(3):
            nid = max(nid, tri[i, k] + 1)
    wid = np.arange(nid)
    kk = min(bnd_id.shape[0], nid)
    for i in range(kk):
        if bnd_id[i] >= 0:
            wid[i] = nid + bnd_id[i]
    K0 = np.empty(m, np.int64)
    K1 = np.empty(m, np.int64)
    K2 = np.empty(m, np.int64)
    even = np.empty(m, np.bool_)
    distinct = np.empty(m, np.bool_)
    for i in range(m):
        w = (wid[tri[i, 0]], wid[tri[i, 1]], wid[tri[i, 2]])
        # stable argsort of three
        o0, o1, o2 = 0, 1, 2
        if w[o1] < w[o0]:
            o0, o1 = o1, o0
        if w[o2] < w[o1]:
            o1, o2 = o2, o1
            if w[o1] < w[o0]:
                o0, o1 = o1, o0
        even[i] = ((o1 - o0) % 3) == 1
        K0[i], K1[i], K2[i] = w[o0], w[o1], w[o2]
        distinct[i] = K0[i] != K1[i] and K1[i] != K2[i]
    o = _argsort(K2)
    o = o[_argsort(K1[o])]
    o = o[_argsort(K0[o])]
    fold = np.zeros(m, np.bool_)
    r = 0
    while r < m:
        s = r
        while s + 1 < m and K0[o[s + 1]] == K0[o[r]] and K1[o[s + 1]] == K1[o[r]] and K2[o[s + 1]] == K2[o[r]]:
            s += 1
        if s - r + 1 == 2:
            ne = 0
            for q in range(r, s + 1):
                if even[o[q]] and distinct[o[q]]:
                    ne += 1
            if ne == 1:
                for q in range(r, s + 1):
                    if distinct[o[q]]:
                        fold[o[q]] = True
        r = s + 1
    nk = 0
    for i in range(m):
        if not fold[i]:
            nk += 1
    out = np.empty((nk, 3), np.int64)
    j = 0
    for i in range(m):
        if not fold[i]:
            out[j] = tri[i]
            j += 1
    return out


@njit(cache=True, error_model="numpy")
def finish(tri, uv, xyz, d1, st, bnd_id, reversed_, ku, kv, pu, pv, nu, nv, D, singular_tol):
    """``tessellate._finish`` less the limit normals: triangles (int32,
    counter-clockwise from the normal side), (u, v), positions, unit normals
    (from each vertex's Su, Sv: ``vertices_eval``), texture coordinates and
    Seam Graph ids of the used vertices, the folds dropped, and the vertices
    whose normal is singular (``limit_normal``, then oriented, is theirs)."""
    n_tri = tri.shape[0]
    kept = cancel_folds(tri, bnd_id)
    folds = (n_tri - kept.shape[0]) // 2
    m = kept.shape[0]
    nuv = uv.shape[0]
    used = np.zeros(nuv, np.bool_)
    for i in range(m):
        for k in range(3):
            used[kept[i, k]] = True
    new_index = np.empty(nuv, np.int64)
    n = 0
    for i in range(nuv):
        if used[i]:
            n += 1
        new_index[i] = n - 1
    tri32 = np.empty((m, 3), np.int32)
    for i in range(m):
        for k in range(3):
            tri32[i, k] = new_index[kept[i, 2 - k] if reversed_ else kept[i, k]]
    uv_o = np.empty((n, 2))
    xyz_o = np.empty((n, 3))
    st_o = np.empty((n, 2))
    seam = np.empty(n, np.int64)
    normal = np.zeros((n, 3))
    sing = np.empty(n, np.int64)
    n_sing = 0
    nb = bnd_id.shape[0]
    du, dv = ku[nu] - ku[pu], kv[nv] - kv[pv]
    ref2 = (D * singular_tol) * (D * singular_tol)
    sgn = -1.0 if reversed_ else 1.0
    for i in range(nuv):
        if not used[i]:
            continue
        j = new_index[i]
        uv_o[j] = uv[i]
        xyz_o[j] = xyz[i]
        st_o[j] = st[i]
        seam[j] = bnd_id[i] if i < nb else -1
        su0, su1, su2 = d1[i, 0, 0], d1[i, 0, 1], d1[i, 0, 2]
        sv0, sv1, sv2 = d1[i, 1, 0], d1[i, 1, 1], d1[i, 1, 2]
        n0 = su1 * sv2 - su2 * sv1
        n1 = su2 * sv0 - su0 * sv2
        n2 = su0 * sv1 - su1 * sv0
        a2 = ((su0 * su0 + su2 * su2) + su1 * su1) * (du * du)
        b2 = ((sv0 * sv0 + sv2 * sv2) + sv1 * sv1) * (dv * dv)
        nn_sq = (n0 * n0 + n2 * n2) + n1 * n1
        nn2 = nn_sq * ((du * dv) * (du * dv))
        if not (nn2 > ref2 * _nanmax(a2, b2)) or not np.isfinite(nn2):
            sing[n_sing] = j
            n_sing += 1
        nn = np.sqrt(nn_sq)
        if nn > 0:
            normal[j, 0] = sgn * (n0 / nn)
            normal[j, 1] = sgn * (n1 / nn)
            normal[j, 2] = sgn * (n2 / nn)
    return tri32, uv_o, xyz_o, normal, st_o, seam, folds, sing[:n_sing].copy()


# --------------------------------------------------------------------------
# limit normals (``nurbs._limit_normals``) at the vertices ``finish`` flags
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _binomials(K):
    c = np.zeros((K, K))
    for k in range(K):
        c[k, 0] = 1.0
        for i in range(1, k + 1):
            c[k, i] = c[k - 1, i - 1] + (c[k - 1, i] if i < k else 0.0)
    return c


@njit(cache=True, error_model="numpy", _nrt=False)
def _contract(L, ref, pair, pu, pv, K, bu, bv, rational, binom, T, Aw, out):
    """``nurbs_kernels._contract`` at one point: out (K, K, 3)."""
    nb = pv + 1
    for aa in range(pu + 1):
        for l in range(K):
            for c in range(4):
                acc = 0.0
                for b in range(nb):
                    acc += bv[l, b] * L[pair, aa * nb + b, c]
                T[aa, l, c] = acc
    for k in range(K):
        for l in range(K):
            for c in range(4):
                acc = 0.0
                for aa in range(pu + 1):
                    acc += bu[k, aa] * T[aa, l, c]
                Aw[k, l, c] = acc
    if not rational:
        for k in range(K):
            for l in range(K):
                for c in range(3):
                    out[k, l, c] = Aw[k, l, c]
    else:
        inv_w0 = 1.0 / Aw[0, 0, 3]
        for k in range(K):
            for l in range(K):
                for c in range(3):
                    v = Aw[k, l, c]
                    for j in range(1, l + 1):
                        v -= binom[l, j] * Aw[0, j, 3] * out[k, l - j, c]
                    for ii in range(1, k + 1):
                        v -= binom[k, ii] * Aw[ii, 0, 3] * out[k - ii, l, c]
                        for j in range(1, l + 1):
                            v -= binom[k, ii] * binom[l, j] * Aw[ii, j, 3] * out[k - ii, l - j, c]
                    out[k, l, c] = v * inv_w0
    for c in range(3):
        out[0, 0, c] += ref[pair, c]


@njit(cache=True, error_model="numpy")
def _derivs2(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v):
    """SKL (3, 3, 3) at one point (``nurbs_kernels.surface_derivs`` with nder 2)."""
    K = 3
    out = np.empty((K, K, 3))
    bu = np.zeros((K, pu + 1))
    bv = np.zeros((K, pv + 1))
    pmax = max(pu, pv) + 1
    ndu = np.empty((pmax, pmax))
    a = np.empty((2, pmax))
    left = np.empty(pmax)
    right = np.empty(pmax)
    T = np.empty((pu + 1, K, 4))
    Aw = np.empty((K, K, 4))
    su, tu = _span(ku, pu, nu, u)
    sv, tv = _span(kv, pv, nv, v)
    _basis(ku, pu, su, tu, 2, bu, ndu, a, left, right)
    _basis(kv, pv, sv, tv, 2, bv, ndu, a, left, right)
    pair = (su - pu) * (nv - pv) + (sv - pv)
    _contract(L, ref, pair, pu, pv, K, bu, bv, rational, _binomials(K), T, Aw, out)
    return out


@njit(cache=True, error_model="numpy", _nrt=False)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, error_model="numpy")
def limit_normal(ku, kv, pu, pv, nu, nv, L, ref, rational, D, singular_tol, u, v, out):
    """``nurbs._limit_normals`` at one (u, v) into out (3,): the un-oriented unit
    normal from the limit of Su x Sv (its derivative along the direction that
    does not vanish, then the combined step), else the plain normal at
    points moved towards the domain centre, else +z."""
    u0, u1, v0, v1 = ku[pu], ku[nu], kv[pv], kv[nv]
    du, dv = u1 - u0, v1 - v0
    SKL = _derivs2(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v)
    hu = 1.0 if u <= 0.5 * (u0 + u1) else -1.0
    hv = 1.0 if v <= 0.5 * (v0 + v1) else -1.0
    Su, Sv = SKL[1, 0], SKL[0, 1]
    Suu, Suv, Svv = SKL[2, 0], SKL[1, 1], SKL[0, 2]
    x0, x1, x2 = _cross(Suu[0], Suu[1], Suu[2], Sv[0], Sv[1], Sv[2])
    y0, y1, y2 = _cross(Su[0], Su[1], Su[2], Suv[0], Suv[1], Suv[2])
    nu0, nu1, nu2 = x0 + y0, x1 + y1, x2 + y2  # d(Su x Sv)/du
    x0, x1, x2 = _cross(Suv[0], Suv[1], Suv[2], Sv[0], Sv[1], Sv[2])
    y0, y1, y2 = _cross(Su[0], Su[1], Su[2], Svv[0], Svv[1], Svv[2])
    nv0, nv1, nv2 = x0 + y0, x1 + y1, x2 + y2  # d(Su x Sv)/dv
    a = _norm3(Su[0], Su[1], Su[2]) * du
    b = _norm3(Sv[0], Sv[1], Sv[2]) * dv
    if a <= b:
        c0, c1, c2 = hv * nv0, hv * nv1, hv * nv2
        step1 = dv
    else:
        c0, c1, c2 = hu * nu0, hu * nu1, hu * nu2
        step1 = du
    lim = singular_tol * D * D
    nrm = _norm3(c0, c1, c2)
    if np.isfinite(nrm) and nrm * (du * dv) * step1 > lim:
        out[0], out[1], out[2] = c0 / nrm, c1 / nrm, c2 / nrm
        return
    c0 = hu * nu0 * du + hv * nv0 * dv
    c1 = hu * nu1 * du + hv * nv1 * dv
    c2 = hu * nu2 * du + hv * nv2 * dv
    nrm = _norm3(c0, c1, c2)
    if np.isfinite(nrm) and nrm * (du * dv) * 1.0 > lim:
        out[0], out[1], out[2] = c0 / nrm, c1 / nrm, c2 / nrm
        return
    ref2 = (D * singular_tol) * (D * singular_tol)
    pmax = max(pu, pv) + 1
    W1 = work(pmax, 1)
    S3 = np.empty((1, 3, 3))
    S1 = S3[0]
    for f in (1e-6, 1e-4, 1e-2, 0.25):
        uu = u + hu * f * du
        vv = v + hv * f * dv
        _eval_many(ku, kv, pu, pv, nu, nv, L, ref, rational, np.array([uu]), np.array([vv]), W1, S3, L, ref, rational,
                   _NO[0], W1[16])
        su0, su1, su2 = S1[1, 0], S1[1, 1], S1[1, 2]
        sv0, sv1, sv2 = S1[2, 0], S1[2, 1], S1[2, 2]
        n0, n1, n2 = _cross(su0, su1, su2, sv0, sv1, sv2)
        a2 = ((su0 * su0 + su2 * su2) + su1 * su1) * (du * du)
        b2 = ((sv0 * sv0 + sv2 * sv2) + sv1 * sv1) * (dv * dv)
        nn2 = ((n0 * n0 + n2 * n2) + n1 * n1) * ((du * dv) * (du * dv))
        sing = not (nn2 > ref2 * _nanmax(a2, b2)) or not np.isfinite(nn2)
        nrm = _norm3(n0, n1, n2)
        if not sing and nrm > 0:
            out[0], out[1], out[2] = n0 / nrm, n1 / nrm, n2 / nrm
            return
    out[0], out[1], out[2] = 0.0, 0.0, 1.0


# --------------------------------------------------------------------------
# many patches: ``tess_begin`` (steps 1-2 of every patch), then rounds of the
# CDT (pythoncdt, from Python: ``tessellate._cdt``) and ``tess_step`` (the
# check pass, then ``split`` or ``finish``) over the patches still going
# --------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _pack(SF, nf, SI, ni_, SO, j, origin, scale, B, inner_uv, bnd_uv, bnd_xyz, bnd_off, bnd_d1, bnd_st, cverts, e,
          cons, bnd_id, rep, trim):
    """Patch j's state between rounds, appended to the float and int
    buffers SF / SI at nf / ni_ (grown as needed); SO[j]: where it starts in
    each and its sizes (``_unpack``).  Returns SF, its new end, SI, its new end."""
    nb, ni, nc = B.shape[0], inner_uv.shape[0], cverts.shape[0]
    ne, ncs, nr, nt = e.shape[0], cons.shape[0], rep.shape[0], trim.shape[0]
    fsz = 4 + 18 * nb + 2 * ni + 2 * nc
    isz = 2 * ne + 2 * ncs + nb + nr + 2 * nt
    SF = _grow1(SF, nf, fsz)
    SI = _grow1(SI, ni_, isz)
    SO[j, 0], SO[j, 1], SO[j, 2], SO[j, 3], SO[j, 4] = nf, ni_, nb, ni, ne
    SO[j, 5], SO[j, 6], SO[j, 7], SO[j, 8] = ncs, nr, nc, nt
    a = nf
    SF[a:a + 2] = origin
    SF[a + 2:a + 4] = scale
    a += 4
    for arr in (B.ravel(), inner_uv.ravel(), bnd_uv.ravel(), bnd_xyz.ravel(), bnd_off.ravel(), bnd_d1.ravel(),
                bnd_st.ravel(), cverts.ravel()):
        SF[a:a + arr.shape[0]] = arr
        a += arr.shape[0]
    b = ni_
    for arr in (e.ravel(), cons.ravel(), bnd_id, rep, trim.ravel()):
        SI[b:b + arr.shape[0]] = arr
        b += arr.shape[0]
    return SF, a, SI, b


@njit(cache=True, error_model="numpy")
def _unpack(SF, SI, SO, j):
    """Patch j's state (``_pack``), views: origin, scale, B, e, inner (u, v),
    constraints, the boundary's (u, v), positions, Seam Graph ids, offsets,
    Su/Sv, texture coordinates, the CDT's representatives, its vertices and
    its trim edges."""
    a, b, nb, ni, ne, ncs, nr, nc, nt = SO[j, 0], SO[j, 1], SO[j, 2], SO[j, 3], SO[j, 4], SO[j, 5], SO[j, 6], \
        SO[j, 7], SO[j, 8]
    origin = SF[a:a + 2]
    scale = SF[a + 2:a + 4]
    a += 4
    B = SF[a:a + 2 * nb].reshape((nb, 2))
    a += 2 * nb
    inner_uv = SF[a:a + 2 * ni].reshape((ni, 2))
    a += 2 * ni
    bnd_uv = SF[a:a + 2 * nb].reshape((nb, 2))
    a += 2 * nb
    bnd_xyz = SF[a:a + 3 * nb].reshape((nb, 3))
    a += 3 * nb
    bnd_off = SF[a:a + 3 * nb].reshape((nb, 3))
    a += 3 * nb
    bnd_d1 = SF[a:a + 6 * nb].reshape((nb, 2, 3))
    a += 6 * nb
    bnd_st = SF[a:a + 2 * nb].reshape((nb, 2))
    a += 2 * nb
    cverts = SF[a:a + 2 * nc].reshape((nc, 2))
    e = SI[b:b + 2 * ne].reshape((ne, 2))
    b += 2 * ne
    cons = SI[b:b + 2 * ncs].reshape((ncs, 2))
    b += 2 * ncs
    bnd_id = SI[b:b + nb]
    b += nb
    rep = SI[b:b + nr]
    b += nr
    trim = SI[b:b + 2 * nt].reshape((nt, 2))
    return origin, scale, B, e, inner_uv, cons, bnd_uv, bnd_xyz, bnd_id, bnd_off, bnd_d1, bnd_st, rep, cverts, trim


@njit(cache=True, error_model="numpy", _nrt=False)
def _stalled(he, hn, count, window, gain, growth):
    """``tessellate._stalled`` on the first ``count`` passes' (error, triangles)."""
    if count <= window:
        return False
    e0, n0 = he[count - 1 - window], hn[count - 1 - window]
    e1, n1 = he[count - 1], hn[count - 1]
    return e1 > (1 - gain) * e0 and n1 > growth * n0


@njit(cache=True, error_model="numpy")
def _grow(buf, n, extra):
    if n + extra <= buf.shape[0]:
        return buf
    new = np.empty((max(2 * buf.shape[0], n + extra), buf.shape[1]), buf.dtype)
    new[:n] = buf[:n]
    return new


@njit(cache=True, error_model="numpy")
def _grow1(buf, n, extra):
    if n + extra <= buf.shape[0]:
        return buf
    new = np.empty(max(2 * buf.shape[0], n + extra), buf.dtype)
    new[:n] = buf[:n]
    return new


@njit(cache=True, error_model="numpy")
def _surface(S, j):
    """Surface j of an ``_index``ed table: knots u, knots v, degrees, pole
    counts, local nets, their first poles, rational, scale (views)."""
    BLK, starts = S
    a = starts[j]
    pu, pv, nu, nv = int(BLK[a]), int(BLK[a + 1]), int(BLK[a + 2]), int(BLK[a + 3])
    lku, lkv, lL, lref = int(BLK[a + 4]), int(BLK[a + 5]), int(BLK[a + 6]), int(BLK[a + 7])
    npair = (nu - pu) * (nv - pv)
    m = (pu + 1) * (pv + 1)
    b = a + _HEAD
    ku = BLK[b:b + lku]
    b += lku
    kv = BLK[b:b + lkv]
    b += lkv
    L = BLK[b:b + lL].reshape((npair, m, 4))
    b += lL
    ref = BLK[b:b + lref].reshape((npair, 3))
    return ku, kv, pu, pv, nu, nv, L, ref, BLK[a + 8] != 0.0, BLK[a + 9]


@njit(cache=True, error_model="numpy", _nrt=False)
def _max_degree(S):
    BLK, starts = S  # an ``_index``ed table
    m = 0
    for a in starts:
        m = max(m, int(BLK[a]), int(BLK[a + 1]))
    return m


@njit(cache=True, error_model="numpy")
def tess_begin(G, X, LUV, OFF, PL, ERR, SXYZ, SID, samples, max_depth, start_cells, share, passes):
    """Steps 1-2 of patch j = 0..n-1 (``prepare``): geometry G[j] and texture
    X[j] (surface tables), the loops PL[j, 0] .. PL[j, 1] - 1 of the loop
    offsets OFF into the points LUV (positions SXYZ, Seam Graph ids SID),
    error ERR[j].  Returns the patches going on (the others are empty) with
    their first CDT input (rows: patch id, the end of its vertices in CV, of
    its edges in EC; each starts where the previous row ends), the passes'
    history H (n, 2, passes + 1: largest fixable error, triangles), the
    state of the patches going on (``_pack``: SF, SI, SO), CV and EC."""
    n = ERR.shape[0]
    G = _index(G)
    X = _index(X)
    W = work(max(_max_degree(G), _max_degree(X)) + 1, samples + 1)
    SF = np.empty(1024)
    SI = np.empty(1024, np.int64)
    SO = np.zeros((n, 9), np.int64)
    nsf = np.int64(0)
    nsi = np.int64(0)
    active = np.empty((n, 3), np.int64)
    na = 0
    CV = np.empty((64, 2))
    EC = np.empty((64, 2), np.uint32)
    ncv = np.int64(0)
    nec = np.int64(0)
    for j in range(n):
        a, b = OFF[PL[j, 0]], OFF[PL[j, 1]]
        if b - a < 3:
            continue
        loff = OFF[PL[j, 0]:PL[j, 1] + 1] - a
        ku, kv, pu, pv, nu, nv, L, ref, rational, D = _surface(G, j)
        tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, _tD = _surface(X, j)
        (st, origin, scale, keep_v, B, e, inner_uv, cons, bnd_uv, bnd_xyz, bnd_id, bnd_off, bnd_d1, bnd_st, verts, rep,
         cverts, ecdt, trim) = prepare(ku, kv, pu, pv, nu, nv, L, ref, rational, tku, tkv, tpu, tpv, tnu, tnv, tL, tref,
                                       trational, LUV[a:b], loff, SXYZ[a:b], SID[a:b], ERR[j], samples, max_depth,
                                       start_cells, share, W)
        if st:
            continue
        SF, nsf, SI, nsi = _pack(SF, nsf, SI, nsi, SO, j, origin, scale, B, inner_uv, bnd_uv, bnd_xyz, bnd_off, bnd_d1,
                                 bnd_st, cverts, e, cons, bnd_id, rep, trim)
        CV = _grow(CV, ncv, cverts.shape[0])
        EC = _grow(EC, nec, ecdt.shape[0])
        CV[ncv:ncv + cverts.shape[0]] = cverts
        EC[nec:nec + ecdt.shape[0]] = ecdt
        ncv += cverts.shape[0]
        nec += ecdt.shape[0]
        active[na, 0] = j
        active[na, 1] = ncv
        active[na, 2] = nec
        na += 1
    H = np.empty((n, 2, passes + 1))
    return active[:na].copy(), H, SF[:nsf], SI[:nsi], SO, CV[:ncv].copy(), EC[:nec].copy()


@njit(cache=True, error_model="numpy")
def trim_with_pieces(trim, pieces, n):
    """``tessellate._trim_pieces``: trim edges (k, 2) plus the CDT's pieces of
    them (rows of ``pieces``: piece v1, v2, one original edge's v1, v2) over
    n vertices: where constraints cross, the pieces are the walls."""
    if pieces.shape[0] == 0:
        return trim
    tc = np.empty(trim.shape[0], np.int64)
    for i in range(trim.shape[0]):
        tc[i] = min(trim[i, 0], trim[i, 1]) * n + max(trim[i, 0], trim[i, 1])
    tc = _sort(tc)
    keep = np.zeros(pieces.shape[0], np.bool_)
    for i in range(pieces.shape[0]):
        keep[i] = _contains(tc, min(pieces[i, 2], pieces[i, 3]) * n + max(pieces[i, 2], pieces[i, 3]))
    out = np.empty((trim.shape[0] + keep.sum(), 2), np.int64)
    out[:trim.shape[0]] = trim
    m = trim.shape[0]
    for i in range(pieces.shape[0]):
        if keep[i]:
            out[m, 0] = pieces[i, 0]
            out[m, 1] = pieces[i, 1]
            m += 1
    return out


@njit(cache=True, error_model="numpy")
def tess_step(active, p, TRI6, EXTRA, n_tri, n_extra, PIECES, n_piece, SF, SI, SO, H, G, X, REV, ERR, passes, share,
              singular_tol, window, gain, growth):
    """Pass p of the patches ``active`` (rows as ``tess_begin``'s; the i-th
    patch's CDT gave n_tri[i] triangles of TRI6 (t, 6: vertices, then
    neighbours) over its input vertices and the n_extra[i] crossing vertices
    of EXTRA, and split constraints into the n_piece[i] rows of PIECES (as
    ``trim_with_pieces``), each after the previous patch's): the check pass, then the next
    CDT input (``split``; its state goes to new buffers, SO[j] is updated) or
    ``finish`` and the limit normals.  Returns the finished patches' rows (patch id, status: 0 a mesh,
    1 empty; crossings, folds, why: 0 "", 1 "offset", 2 "stalled", 3 "passes";
    the end of its vertices, of its triangles) and measured errors, their
    triangles (int32, per-patch vertex ids), (u, v), positions, normals,
    texture coordinates and Seam Graph ids, then the patches going on, their
    CDT input and their state (as ``tess_begin``)."""
    k = active.shape[0]
    G = _index(G)
    X = _index(X)
    W = work(max(_max_degree(G), _max_degree(X)) + 1, 1)
    nxt = np.empty((k, 3), np.int64)
    nn = 0
    CV = np.empty((64, 2))
    EC = np.empty((64, 2), np.uint32)
    ncv = np.int64(0)
    nec = np.int64(0)
    meta = np.zeros((k, 7), np.int64)
    merr = np.zeros(k)
    nd = 0
    t_at = 0
    x_at = 0
    pc_at = 0
    SF2 = np.empty(1024)
    SI2 = np.empty(1024, np.int64)
    nsf = np.int64(0)
    nsi = np.int64(0)
    TRI = np.empty((64, 3), np.int32)
    UV = np.empty((64, 2))
    XYZ = np.empty((64, 3))
    NRM = np.empty((64, 3))
    ST = np.empty((64, 2))
    SEAM = np.empty(64, np.int64)
    nt = np.int64(0)
    nv_ = np.int64(0)
    for i in range(k):
        j = active[i, 0]
        error = ERR[j]
        tri6 = TRI6[t_at:t_at + n_tri[i]]
        extra = EXTRA[x_at:x_at + n_extra[i]]
        pieces = PIECES[pc_at:pc_at + n_piece[i]]
        t_at += n_tri[i]
        x_at += n_extra[i]
        pc_at += n_piece[i]
        (origin, scale, B, e, inner_uv, cons, bnd_uv, bnd_xyz, bnd_id, bnd_off, bnd_d1, bnd_st, rep, cverts,
         trim) = _unpack(SF, SI, SO, j)
        ku, kv, pu, pv, nu, nv, L, ref, rational, D = _surface(G, j)
        tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, _tD = _surface(X, j)
        V = cverts if extra.shape[0] == 0 else np.concatenate((cverts, extra))
        vx, vy = V[:, 0], V[:, 1]
        n_in = B.shape[0] + inner_uv.shape[0]
        walls = trim_with_pieces(trim, pieces, V.shape[0] + 1)
        tri, uv, xyz, d1, st_v, err_t, fixable, worst_uv, inner_side, n_cross, fmax, bad = check(
            tri6[:, :3], vx, vy, rep, n_in, walls, B, e, ku, kv, pu, pv, nu, nv, L, ref, rational,
            tku, tkv, tpu, tpv, tnu, tnv, tL, tref, trational, bnd_uv, inner_uv, bnd_xyz, bnd_off, bnd_d1, bnd_st,
            origin, scale, error, share, W)
        if tri.shape[0] == 0:
            meta[nd, 0] = j
            meta[nd, 1] = 1  # empty
            meta[nd, 5] = nv_
            meta[nd, 6] = nt
            nd += 1
            continue
        H[j, 0, p] = fmax
        H[j, 1, p] = tri.shape[0]
        if not bad:
            w = 1
        else:
            w = 2 if _stalled(H[j, 0], H[j, 1], p + 1, window, gain, growth) else 3
            if p < passes and w == 3:
                inner_uv, cons, _verts, rep, cverts, ecdt, trim = split(tri, fixable, error, inner_side, worst_uv, uv,
                                                                        origin, scale, n_in, cons, inner_uv, B,
                                                                        e.shape[0])
                SF2, nsf, SI2, nsi = _pack(SF2, nsf, SI2, nsi, SO, j, origin, scale, B, inner_uv, bnd_uv, bnd_xyz,
                                           bnd_off, bnd_d1, bnd_st, cverts, e, cons, bnd_id, rep, trim)
                CV = _grow(CV, ncv, cverts.shape[0])
                EC = _grow(EC, nec, ecdt.shape[0])
                CV[ncv:ncv + cverts.shape[0]] = cverts
                EC[nec:nec + ecdt.shape[0]] = ecdt
                ncv += cverts.shape[0]
                nec += ecdt.shape[0]
                nxt[nn, 0] = j
                nxt[nn, 1] = ncv
                nxt[nn, 2] = nec
                nn += 1
                continue
        tri32, uv_o, xyz_o, normal, st_o, seam, nf, sing = finish(tri, uv, xyz, d1, st_v, bnd_id, REV[j], ku, kv, pu,
                                                                  pv, nu, nv, D, singular_tol)
        sgn = -1.0 if REV[j] else 1.0
        for q in sing:  # a pole or a collapsed side: the limit normal (``nurbs._limit_normals``)
            u = min(max(uv_o[q, 0], ku[pu]), ku[nu])
            v = min(max(uv_o[q, 1], kv[pv]), kv[nv])
            limit_normal(ku, kv, pu, pv, nu, nv, L, ref, rational, D, singular_tol, u, v, normal[q])
            for c in range(3):
                normal[q, c] = sgn * normal[q, c]
        m, kk = tri32.shape[0], uv_o.shape[0]
        TRI = _grow(TRI, nt, m)
        UV = _grow(UV, nv_, kk)
        XYZ = _grow(XYZ, nv_, kk)
        NRM = _grow(NRM, nv_, kk)
        ST = _grow(ST, nv_, kk)
        SEAM = _grow1(SEAM, nv_, kk)
        TRI[nt:nt + m] = tri32
        UV[nv_:nv_ + kk] = uv_o
        XYZ[nv_:nv_ + kk] = xyz_o
        NRM[nv_:nv_ + kk] = normal
        ST[nv_:nv_ + kk] = st_o
        SEAM[nv_:nv_ + kk] = seam
        nt += m
        nv_ += kk
        mx = -np.inf
        for q in range(err_t.shape[0]):
            mx = _nanmax(mx, err_t[q])
        meta[nd, 0] = j
        merr[nd] = mx
        meta[nd, 2] = n_cross
        meta[nd, 3] = nf
        meta[nd, 4] = w if mx > error else 0
        meta[nd, 5] = nv_
        meta[nd, 6] = nt
        nd += 1
    if nd == 1:  # one patch's own arrays (its mesh keeps them): no spare capacity
        return (meta[:nd].copy(), merr[:nd].copy(), TRI[:nt].copy(), UV[:nv_].copy(), XYZ[:nv_].copy(),
                NRM[:nv_].copy(), ST[:nv_].copy(), SEAM[:nv_].copy(), nxt[:nn].copy(), CV[:ncv].copy(),
                EC[:nec].copy(), SF2[:nsf], SI2[:nsi])
    return (meta[:nd].copy(), merr[:nd].copy(), TRI[:nt], UV[:nv_], XYZ[:nv_], NRM[:nv_], ST[:nv_], SEAM[:nv_],
            nxt[:nn].copy(), CV[:ncv].copy(), EC[:nec].copy(), SF2[:nsf], SI2[:nsi])
