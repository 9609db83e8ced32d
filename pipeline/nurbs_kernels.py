"""Compiled (numba) kernels behind :mod:`nmcompile.nurbs`.

The numpy evaluator vectorized over the parameters of one call, but most
calls carry a few dozen points (a patch's texels, one Newton step, one
seam's samples), so the compile spent more time in numpy's per-call
overhead than in arithmetic: 96,000 calls of ~106 points on the laptop
case, 72-140 us each even at 4 points.  These kernels run the same
algorithms point by point in compiled loops:

* ``span_basis``: Piegl & Tiller A2.1 + A2.3 (right-continuous spans,
  clipped parameters, the last non-empty span at the domain end: the rules
  of ``nurbs.find_spans``).
* ``surface_derivs``: the tensor contraction on the span-local net
  translated by its first pole (``Surface._local_nets``), then A4.4 on the
  full square of derivatives.  Same algebra as the numpy version, so
  results agree to rounding (about 1e-15 relative); the order of the sums
  differs, so bytes may differ from the numpy evaluator's.  A polynomial
  net's weight column is neither contracted nor divided by (all ones).
* ``surface_derivs_grid`` / ``surface_derivs_grids``: the same on one
  tensor grid, or on several in one call (the stretch stage's 20 per
  patch), the v contraction shared along a run of u in one span; for the
  first 2 coordinates only (texture surfaces) and without the mixed
  derivatives if asked (normals and Jacobians need neither), each
  computed coordinate with the same bits.
* ``newton_texels``: the atlas bake's damped Newton inversion of a texture
  surface, the whole loop per texel (halving steps, the residual test).
* ``csr_curve_points``: points of many CSR-stored curves in one call (the
  read stage's tolerance check: every pcurve and edge curve of a model).
* ``unit_normals``: Su x Sv, its singular test and its unit vector, with
  the bits of the numpy steps they replace (``nurbs.normals_from_derivs``).
* ``csr_surface_derivs_grids`` / ``csr_surface_points`` /
  ``csr_surface_derivs``: grids, scattered points and their derivatives on
  many CSR-stored patches in one call, each patch's local nets made in the
  kernel (``local_nets``), with the bits of the one-surface kernels (the
  pack stage's cones and UV grids of every patch; the previewer's
  per-triangle lookup constants of every new mesh of a frame).

Contributor notes: ``cache=True`` keeps the compiled code in
``__pycache__`` so only the first process pays the compile (about 2 s per
kernel).  No ``fastmath`` and no ``parallel``: results must be the same
bytes on every run and every machine, and the callers spread work over
processes already.  The helpers called per point (``_span``, ``_basis``,
``_contract*``, ``_texel``, ``_grid_line``) are compiled with
``_nrt=False``: they allocate nothing and return no array, and numba's
reference counting of their array arguments (atomic increments and
decrements at every call and every row view, which LLVM does not remove
once a helper has branches) was most of their cost: a plane's point 420 ->
120 ns, the read stage's tolerance samples on the laptop case 1.16 ->
0.42 s, the same bits.  Measured and not kept: ``inline="always"`` on the
helpers (420 -> 380 ns: the counts stay).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["span_basis", "surface_derivs", "surface_derivs_grid", "surface_derivs_grids", "newton_texels",
           "csr_curve_points", "unit_normals", "local_nets", "csr_surface_derivs_grids", "csr_surface_points",
           "csr_surface_derivs", "unit_normals_segments"]


@njit(cache=True, error_model="numpy", _nrt=False)
def _span(knots, p, n, t):
    """A2.1 with the clipping rules of ``nurbs.find_spans``; returns (span, t)."""
    t0 = knots[p]
    t1 = knots[n]
    if t < t0:
        t = t0
    elif t > t1:
        t = t1
    # last span of non-zero length (the domain end evaluates on it)
    lo, hi = p, n
    while lo < hi:  # first index in [p, n] with knots[i] >= t1
        mid = (lo + hi) // 2
        if knots[mid] < t1:
            lo = mid + 1
        else:
            hi = mid
    last = lo - 1
    lo, hi = p, n + 1
    while lo < hi:  # first index in [p, n] with knots[i] > t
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


@njit(cache=True, error_model="numpy")
def span_basis(knots, p, n, t, nder):
    """Spans (N,) and basis derivatives (N, nder+1, p+1) at parameters t."""
    N = t.shape[0]
    spans = np.empty(N, np.int64)
    out = np.zeros((N, nder + 1, p + 1))
    ders = np.zeros((nder + 1, p + 1))
    ndu = np.empty((p + 1, p + 1))
    a = np.empty((2, p + 1))
    left = np.empty(p + 1)
    right = np.empty(p + 1)
    for i in range(N):
        s, ti = _span(knots, p, n, t[i])
        _basis(knots, p, s, ti, nder, ders, ndu, a, left, right)
        spans[i] = s
        out[i] = ders
    return spans, out


@njit(cache=True, error_model="numpy")
def _binomials(K):
    c = np.zeros((K, K))
    for k in range(K):
        c[k, 0] = 1.0
        for i in range(1, k + 1):
            c[k, i] = c[k - 1, i - 1] + (c[k - 1, i] if i < k else 0.0)
    return c


@njit(cache=True, error_model="numpy", _nrt=False)
def _contract(L, ref, pair, pu, pv, K, bu, bv, rational, binom, T, Aw, out, i):
    """out[:, :, i] = derivatives at one point from its local net and bases (all three coordinates)."""
    _contract_v(L, pair, pu, pv, K, bv, rational, 3, T)
    _contract_u(ref, pair, pu, K, bu, rational, True, binom, T, Aw, out, i)


@njit(cache=True, error_model="numpy", _nrt=False)
def _contract_v(L, pair, pu, pv, K, bv, rational, dim, T):
    """T[a, l, :] = the v-basis (derivative l) applied to row a of the local net:
    its first ``dim`` coordinates, and the weight if rational (a polynomial
    net's weights, all 1, are never read)."""
    nb = pv + 1
    nc = dim + 1 if rational else dim
    for aa in range(pu + 1):
        for l in range(K):
            for ci in range(nc):
                c = ci if ci < dim else 3
                acc = 0.0
                for b in range(nb):
                    acc += bv[l, b] * L[pair, aa * nb + b, c]
                T[aa, l, c] = acc


@njit(cache=True, error_model="numpy", _nrt=False)
def _contract_u(ref, pair, pu, K, bu, rational, mixed, binom, T, Aw, out, i):
    """out[:, :, i] from T (``_contract_v``) and the u-basis: the homogeneous
    derivatives, then the rational quotient rule, then the net's reference
    point, for the out.shape[3] first coordinates. ``mixed`` false: the
    mixed derivatives (k, l > 0) are left out (no pure one depends on them)."""
    dim = out.shape[3]
    if not rational:  # the sums straight into out: no weights, no quotient
        for k in range(K):
            for l in range(K):
                if k > 0 and l > 0 and not mixed:
                    continue
                for c in range(dim):
                    acc = 0.0
                    for aa in range(pu + 1):
                        acc += bu[k, aa] * T[aa, l, c]
                    out[k, l, i, c] = acc
        for c in range(dim):
            out[0, 0, i, c] += ref[pair, c]
        return
    for k in range(K):
        for l in range(K):
            if k > 0 and l > 0 and not mixed:
                continue
            for ci in range(dim + 1):
                c = ci if ci < dim else 3
                acc = 0.0
                for aa in range(pu + 1):
                    acc += bu[k, aa] * T[aa, l, c]
                Aw[k, l, c] = acc
    if K == 2:
        # the loop below for first derivatives, written out (binomials of 1
        # are exact factors): the same bits at twice the speed
        inv_w0 = 1.0 / Aw[0, 0, 3]
        w01, w10 = Aw[0, 1, 3], Aw[1, 0, 3]
        for c in range(dim):
            o00 = Aw[0, 0, c] * inv_w0
            o01 = (Aw[0, 1, c] - w01 * o00) * inv_w0
            o10 = (Aw[1, 0, c] - w10 * o00) * inv_w0
            if mixed:
                out[1, 1, i, c] = (((Aw[1, 1, c] - w01 * o10) - w10 * o01) - Aw[1, 1, 3] * o00) * inv_w0
            out[0, 0, i, c] = o00
            out[0, 1, i, c] = o01
            out[1, 0, i, c] = o10
    else:
        inv_w0 = 1.0 / Aw[0, 0, 3]
        for k in range(K):
            for l in range(K):
                if k > 0 and l > 0 and not mixed:
                    continue
                for c in range(dim):
                    v = Aw[k, l, c]
                    for j in range(1, l + 1):
                        v -= binom[l, j] * Aw[0, j, 3] * out[k, l - j, i, c]
                    for ii in range(1, k + 1):
                        v -= binom[k, ii] * Aw[ii, 0, 3] * out[k - ii, l, i, c]
                        for j in range(1, l + 1):
                            v -= binom[k, ii] * binom[l, j] * Aw[ii, j, 3] * out[k - ii, l - j, i, c]
                    out[k, l, i, c] = v * inv_w0
    for c in range(dim):
        out[0, 0, i, c] += ref[pair, c]


@njit(cache=True, error_model="numpy")
def surface_derivs(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, nder):
    """SKL (nder+1, nder+1, N, 3) at scattered (u[i], v[i])."""
    N = u.shape[0]
    K = nder + 1
    out = np.empty((K, K, N, 3))
    bu = np.zeros((K, pu + 1))
    bv = np.zeros((K, pv + 1))
    pmax = max(pu, pv) + 1
    ndu = np.empty((pmax, pmax))
    a = np.empty((2, pmax))
    left = np.empty(pmax)
    right = np.empty(pmax)
    T = np.empty((pu + 1, K, 4))
    Aw = np.empty((K, K, 4))
    binom = _binomials(K)
    for i in range(N):
        su, tu = _span(ku, pu, nu, u[i])
        sv, tv = _span(kv, pv, nv, v[i])
        _basis(ku, pu, su, tu, nder, bu, ndu, a, left, right)
        _basis(kv, pv, sv, tv, nder, bv, ndu, a, left, right)
        pair = (su - pu) * (nv - pv) + (sv - pv)
        _contract(L, ref, pair, pu, pv, K, bu, bv, rational, binom, T, Aw, out, i)
    return out


@njit(cache=True, error_model="numpy")
def surface_derivs_grid(ku, kv, pu, pv, nu, nv, L, ref, rational, u, v, nder, dim, mixed):
    """SKL (nder+1, nder+1, Nu*Nv, dim) on the grid u x v (row-major: u
    slow): the first ``dim`` coordinates; without ``mixed`` the mixed
    derivatives are NaN (not computed)."""
    Nu, Nv = u.shape[0], v.shape[0]
    K = nder + 1
    spu, BU = span_basis(ku, pu, nu, u, nder)
    spv, BV = span_basis(kv, pv, nv, v, nder)
    out = _grid_out(K, Nu * Nv, dim, mixed)
    T = np.empty((pu + 1, K, 4))
    Aw = np.empty((K, K, 4))
    binom = _binomials(K)
    for iv in range(Nv):
        _grid_line(L, ref, pu, pv, nv, K, rational, mixed, spu, spv[iv], BU, BV, iv, Nv, 0, binom, T, Aw, out)
    return out


@njit(cache=True, error_model="numpy")
def _grid_out(K, N, dim, mixed):
    """The grid kernels' output; the mixed derivatives NaN when not computed (never stale memory)."""
    out = np.empty((K, K, N, dim))
    if not mixed:
        out[1:, 1:] = np.nan
    return out


@njit(cache=True, error_model="numpy")
def surface_derivs_grids(ku, kv, pu, pv, nu, nv, L, ref, rational, u, uoff, v, voff, nder, dim, mixed):
    """``surface_derivs_grid`` of several grids ``u[uoff[g]:uoff[g+1]] x
    v[voff[g]:voff[g+1]]`` in one call: SKL (nder+1, nder+1, sum of Nu*Nv, dim),
    grid after grid, each row-major, with the bits of one call per grid."""
    K = nder + 1
    G = uoff.shape[0] - 1
    total = 0
    for g in range(G):
        total += (uoff[g + 1] - uoff[g]) * (voff[g + 1] - voff[g])
    out = _grid_out(K, total, dim, mixed)
    T = np.empty((pu + 1, K, 4))
    Aw = np.empty((K, K, 4))
    binom = _binomials(K)
    base = 0
    for g in range(G):
        spu, BU = span_basis(ku, pu, nu, u[uoff[g]:uoff[g + 1]], nder)
        spv, BV = span_basis(kv, pv, nv, v[voff[g]:voff[g + 1]], nder)
        Nv = spv.shape[0]
        for iv in range(Nv):
            _grid_line(L, ref, pu, pv, nv, K, rational, mixed, spu, spv[iv], BU, BV, iv, Nv, base, binom, T, Aw,
                       out)
        base += spu.shape[0] * Nv
    return out


@njit(cache=True, error_model="numpy", _nrt=False)
def _grid_line(L, ref, pu, pv, nv, K, rational, mixed, spu, spv, BU, BV, iv, Nv, base, binom, T, Aw, out):
    """The points of ``surface_derivs_grid`` at one v.  The v contraction
    depends on the point's v and on its u only through the u span: it is
    made once per run of points in one u span and reused, with the same
    sums in the same order as the scattered kernel's.  No reference counts
    (``_nrt=False``): the rows BU[iu], BV[iv] are views."""
    last = -1
    for iu in range(spu.shape[0]):
        pair = (spu[iu] - pu) * (nv - pv) + (spv - pv)
        if pair != last:
            _contract_v(L, pair, pu, pv, K, BV[iv], rational, out.shape[3], T)
            last = pair
        _contract_u(ref, pair, pu, K, BU[iu], rational, mixed, binom, T, Aw, out, base + iu * Nv + iv)


@njit(cache=True, error_model="numpy", _nrt=False)
def _texel(ku, kv, pu, pv, nu, nv, L, ref, rational, uu, vv, nder, sx, sy, bu, bv, ndu, a, left, right,
           T, Aw, binom, out):
    su, tu = _span(ku, pu, nu, uu)
    sv, tv = _span(kv, pv, nv, vv)
    _basis(ku, pu, su, tu, nder, bu, ndu, a, left, right)
    _basis(kv, pv, sv, tv, nder, bv, ndu, a, left, right)
    pair = (su - pu) * (nv - pv) + (sv - pv)
    _contract(L, ref, pair, pu, pv, nder + 1, bu, bv, rational, binom, T, Aw, out, 0)


@njit(cache=True, error_model="numpy")
def newton_texels(ku, kv, pu, pv, nu, nv, L, ref, rational, scale, u, v, tx, ty, iters, tol, dom):
    """Damped Newton per texel: (u, v) with t(u, v) * scale = (tx, ty).

    A step is halved (up to 6 times) until the residual drops; a texel that
    t cannot reach stays at the closest point found.  Returns u, v and the
    final residual in texels."""
    N = u.shape[0]
    u = u.copy()
    v = v.copy()
    res = np.empty(N)
    bu = np.zeros((2, pu + 1))
    bv = np.zeros((2, pv + 1))
    pmax = max(pu, pv) + 1
    ndu = np.empty((pmax, pmax))
    a = np.empty((2, pmax))
    left = np.empty(pmax)
    right = np.empty(pmax)
    T = np.empty((pu + 1, 2, 4))
    Aw = np.empty((2, 2, 4))
    binom = _binomials(2)
    D = np.empty((2, 2, 1, 3))
    for i in range(N):
        ui, vi = u[i], v[i]
        _texel(ku, kv, pu, pv, nu, nv, L, ref, rational, ui, vi, 0, scale[0], scale[1], bu, bv, ndu, a,
               left, right, T, Aw, binom, D)
        r0 = tx[i] - D[0, 0, 0, 0] * scale[0]
        r1 = ty[i] - D[0, 0, 0, 1] * scale[1]
        rn = np.hypot(r0, r1)
        for _ in range(iters):
            if rn < tol:
                break
            _texel(ku, kv, pu, pv, nu, nv, L, ref, rational, ui, vi, 1, scale[0], scale[1], bu, bv, ndu, a,
                   left, right, T, Aw, binom, D)
            ju0, ju1 = D[1, 0, 0, 0] * scale[0], D[1, 0, 0, 1] * scale[1]
            jv0, jv1 = D[0, 1, 0, 0] * scale[0], D[0, 1, 0, 1] * scale[1]
            det = ju0 * jv1 - ju1 * jv0
            if abs(det) > 1e-300:
                du = (r0 * jv1 - r1 * jv0) / det
                dv = (ju0 * r1 - ju1 * r0) / det
            else:
                du = 0.0
                dv = 0.0
            lam = 1.0
            for _h in range(7):
                un = min(max(ui + lam * du, dom[0]), dom[1])
                vn = min(max(vi + lam * dv, dom[2]), dom[3])
                _texel(ku, kv, pu, pv, nu, nv, L, ref, rational, un, vn, 0, scale[0], scale[1], bu, bv, ndu,
                       a, left, right, T, Aw, binom, D)
                q0 = tx[i] - D[0, 0, 0, 0] * scale[0]
                q1 = ty[i] - D[0, 0, 0, 1] * scale[1]
                qn = np.hypot(q0, q1)
                if qn < rn:
                    ui, vi, r0, r1, rn = un, vn, q0, q1, qn
                    break
                lam *= 0.5
        u[i] = ui
        v[i] = vi
        res[i] = rn
    return u, v, res


@njit(cache=True, error_model="numpy")
def csr_curve_points(knots, koff, poles, poff, degree, curves, t, toff):
    """Points (len(t), dim) of curve ``curves[j]`` at ``t[toff[j]:toff[j+1]]``.

    Curve c has degree ``degree[c]``, knots ``knots[koff[c]:koff[c+1]]`` and
    homogeneous poles ``poles[poff[c]:poff[c+1]]`` (dim + 1 columns). Rows
    of a segment whose curve is < 0 are left NaN.  The pole sum runs on the
    span-local poles translated by the first of them, then the rational
    divide, in the order of ``nurbs.curve_derivs``: the points agree with
    ``nurbs.curve_points`` to rounding (the read stage's tolerance check
    evaluates every pcurve and edge curve in one call through this).
    """
    D = poles.shape[1]
    dim = D - 1
    out = np.full((t.shape[0], dim), np.nan)
    pmax = 0
    for j in range(curves.shape[0]):
        c = curves[j]
        if c >= 0 and degree[c] > pmax:
            pmax = degree[c]
    ders = np.zeros((1, pmax + 1))
    ndu = np.empty((pmax + 1, pmax + 1))
    a = np.empty((2, pmax + 1))
    left = np.empty(pmax + 1)
    right = np.empty(pmax + 1)
    N = ders[0]
    ref = np.empty(dim)
    acc = np.empty(D)
    for j in range(curves.shape[0]):
        c = curves[j]
        if c < 0:
            continue
        p = degree[c]
        kn = knots[koff[c]:koff[c + 1]]
        P = poles[poff[c]:poff[c + 1]]
        n = P.shape[0]
        for i in range(toff[j], toff[j + 1]):
            s, ti = _span(kn, p, n, t[i])
            _basis(kn, p, s, ti, 0, ders, ndu, a, left, right)
            i0 = s - p
            w0 = P[i0, dim]
            for d in range(dim):
                ref[d] = P[i0, d] / w0
            for d in range(D):
                acc[d] = 0.0
            for r in range(p + 1):
                w = P[i0 + r, dim]
                for d in range(dim):
                    acc[d] += N[r] * (P[i0 + r, d] - w * ref[d])
                acc[dim] += N[r] * w
            inv_w = 1.0 / acc[dim]
            for d in range(dim):
                out[i, d] = acc[d] * inv_w + ref[d]
    return out


@njit(cache=True, error_model="numpy", _nrt=False)
def _dot3(a0, a1, a2, b0, b1, b2):
    """numpy's ``einsum("ij,ij->i")`` of one row of 3: it adds the products as (0 + 2) + 1."""
    return (a0 * b0 + a2 * b2) + a1 * b1


@njit(cache=True, error_model="numpy")
def unit_normals(Su, Sv, wu, wv, wn, ref):
    """Per row of the first derivatives Su, Sv (N, 3): the unit normal of
    Su x Sv (0 where it has no length) and whether it is singular:
    |N|^2 wn <= ref max(|Su|^2 wu, |Sv|^2 wv), or not finite (the test of
    ``nurbs._singular_mask``; wu = du^2, wv = dv^2, wn = (du dv)^2,
    ref = (D SINGULAR_TOL)^2).  ``np.cross``'s, ``einsum``'s and the
    division's bits, so a caller may replace them."""
    N = Su.shape[0]
    out = np.zeros((N, 3))
    sing = np.empty(N, np.bool_)
    for i in range(N):
        _unit_normal(Su, Sv, i, wu, wv, wn, ref, out, sing)
    return out, sing


@njit(cache=True, error_model="numpy")
def unit_normals_segments(Su, Sv, off, wu, wv, wn, ref):
    """``unit_normals`` of rows ``off[g]:off[g+1]`` with the constants ``wu[g]``, ``wv[g]``,
    ``wn[g]``, ``ref[g]`` of their patch: many patches' normals in one call, the same bits."""
    N = Su.shape[0]
    out = np.zeros((N, 3))
    sing = np.empty(N, np.bool_)
    for g in range(off.shape[0] - 1):
        for i in range(off[g], off[g + 1]):
            _unit_normal(Su, Sv, i, wu[g], wv[g], wn[g], ref[g], out, sing)
    return out, sing


@njit(cache=True, error_model="numpy", _nrt=False)
def _unit_normal(Su, Sv, i, wu, wv, wn, ref, out, sing):
    a0, a1, a2 = Su[i, 0], Su[i, 1], Su[i, 2]
    b0, b1, b2 = Sv[i, 0], Sv[i, 1], Sv[i, 2]
    n0 = a1 * b2 - a2 * b1
    n1 = a2 * b0 - a0 * b2
    n2 = a0 * b1 - a1 * b0
    la = _dot3(a0, a1, a2, a0, a1, a2) * wu
    lb = _dot3(b0, b1, b2, b0, b1, b2) * wv
    nn = _dot3(n0, n1, n2, n0, n1, n2)
    nn2 = nn * wn
    m = la if la >= lb else lb
    if la != la or lb != lb:
        m = np.nan
    sing[i] = not (nn2 > ref * m) or not np.isfinite(nn2)
    length = np.sqrt(nn)
    if length > 0:
        out[i, 0] = n0 / length
        out[i, 1] = n1 / length
        out[i, 2] = n2 / length


@njit(cache=True, error_model="numpy")
def local_nets(Pw, pu, pv):
    """(L, ref, rational, scale) of one surface with homogeneous poles Pw (nu, nv, 4):
    ``Surface._local_nets``, ``Surface.rational`` and ``Surface.scale()`` with their bits (the
    CSR kernels below make each patch's on the fly, where a ``Surface`` per patch would cost
    more in numpy calls than its evaluation). ``preview.tessellate_kernels.surface_nets`` is the
    same code on purpose: numba's cache keys a function by its own file, so a kernel calling
    into another file would keep stale machine code when that file changes."""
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
def csr_surface_derivs_grids(pu, pv, nu, nv, ku, kuo, kv, kvo, Pw, po, patches, u, uoff, v, voff, nder):
    """``surface_derivs_grid`` (3 coordinates, no mixed derivatives) of patch ``patches[g]`` on the
    grid ``u[uoff[g]:uoff[g+1]] x v[voff[g]:voff[g+1]]``, grid after grid, each row-major: SKL
    (nder+1, nder+1, sum of the grids' sizes, 3), and each patch's scale (``Surface.scale()``).

    Patch i has degrees pu[i], pv[i], nu[i] x nv[i] homogeneous poles ``Pw[po[i]:po[i+1]]``
    (row-major, (x w, y w, z w, w)) and knots ``ku[kuo[i]:kuo[i+1]]``, ``kv[kvo[i]:kvo[i+1]]``.
    Each grid is that one-surface kernel's call on the patch's local nets (its bits)."""
    K = nder + 1
    G = patches.shape[0]
    total = 0
    for g in range(G):
        total += (uoff[g + 1] - uoff[g]) * (voff[g + 1] - voff[g])
    out = _grid_out(K, total, 3, False)
    scale = np.empty(G)
    base = 0
    for g in range(G):
        i = patches[g]
        L, ref, rational, scale[g] = local_nets(Pw[po[i]:po[i + 1]].reshape(nu[i], nv[i], 4), pu[i], pv[i])
        SKL = surface_derivs_grid(ku[kuo[i]:kuo[i + 1]], kv[kvo[i]:kvo[i + 1]], pu[i], pv[i], nu[i], nv[i], L, ref,
                                  rational, u[uoff[g]:uoff[g + 1]], v[voff[g]:voff[g + 1]], nder, 3, False)
        n = SKL.shape[2]
        out[:, :, base:base + n] = SKL
        base += n
    return out, scale


@njit(cache=True, error_model="numpy")
def csr_surface_points(pu, pv, nu, nv, ku, kuo, kv, kvo, Pw, po, patches, u, v, off):
    """Points (len(u), 3): rows ``off[g]:off[g+1]`` on patch ``patches[g]`` (CSR patches as in
    ``csr_surface_derivs_grids``): ``surface_derivs`` (nder 0) on the patch's local nets."""
    out = np.empty((u.shape[0], 3))
    for g in range(patches.shape[0]):
        i = patches[g]
        L, ref, rational, _ = local_nets(Pw[po[i]:po[i + 1]].reshape(nu[i], nv[i], 4), pu[i], pv[i])
        a, b = off[g], off[g + 1]
        out[a:b] = surface_derivs(ku[kuo[i]:kuo[i + 1]], kv[kvo[i]:kvo[i + 1]], pu[i], pv[i], nu[i], nv[i], L, ref,
                                  rational, u[a:b], v[a:b], 0)[0, 0]
    return out


@njit(cache=True, error_model="numpy")
def csr_surface_derivs(pu, pv, nu, nv, ku, kuo, kv, kvo, Pw, po, patches, u, v, off, nder):
    """SKL (nder+1, nder+1, len(u), 3): rows ``off[g]:off[g+1]`` on patch ``patches[g]`` (CSR patches
    as in ``csr_surface_derivs_grids``): ``surface_derivs`` on the patch's local nets; and each
    patch's scale (``Surface.scale()``)."""
    K = nder + 1
    out = np.empty((K, K, u.shape[0], 3))
    scale = np.empty(patches.shape[0])
    for g in range(patches.shape[0]):
        i = patches[g]
        L, ref, rational, scale[g] = local_nets(Pw[po[i]:po[i + 1]].reshape(nu[i], nv[i], 4), pu[i], pv[i])
        a, b = off[g], off[g + 1]
        out[:, :, a:b] = surface_derivs(ku[kuo[i]:kuo[i + 1]], kv[kvo[i]:kvo[i + 1]], pu[i], pv[i], nu[i], nv[i], L,
                                        ref, rational, u[a:b], v[a:b], nder)
    return out, scale
