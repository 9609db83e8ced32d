"""Compiled (numba) kernels of the seamgraph stage's simplification.

Each simplification step measures a handful of points: the distance of a
chain's original points to its new segment, whether another UV point of a
patch falls inside the triangle a collapse sweeps.  In numpy each of those
cost tens of microseconds of call overhead (``_seg_dist`` 144,000 calls,
``_uv_ok`` half of the stage on the laptop case).  The kernels do the same
arithmetic as the numpy code they replace.  ``point_in_triangle`` gives the
same answers; ``seg_dist`` sums its dot products left to right where numpy's
``@`` went through BLAS (whose order depends on the CPU it dispatches to), so
a few distances move in the last bit and a few steps of a large model come
out in another order (laptop case: 23 of 26,157 point errors, 6 parents).
The checks of a step over all of a chain's patches (``uv_clear``,
``fold_free``), the contact rule's per-patch points and segments
(``patch_touch``, ``touch_apart``) and the vanish test (``on_one_point``)
are single calls as well; they replaced Python loops and sets, and the wheel
rim's and laptop case's artifacts came out identical. ``span_dist`` reads a
step's span of original points itself (``seg_dist``'s arithmetic and its
largest value, bit for bit): gathering the span in numpy first cost the
laptop case's stage 5.5 -> 4.7 s (alternating in one process).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["seg_dist", "span_dist", "loop_points", "slot_dist", "on_one_point", "point_in_triangle", "fold_in_lens",
           "uv_clear", "fold_free", "patch_touch", "touch_apart"]


@njit(cache=True, error_model="numpy", _nrt=False)
def _point_seg(X, A, d0, d1, d2, dd):
    """Distance of the point X to the segment from A along (d0, d1, d2), ``dd`` its squared
    length: the arithmetic of every segment distance of this module, in one place."""
    w0, w1, w2 = X[0] - A[0], X[1] - A[1], X[2] - A[2]
    if dd <= 0:
        return np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    t = (w0 * d0 + w1 * d1 + w2 * d2) / dd
    t = min(max(t, 0.0), 1.0)
    e0 = X[0] - (A[0] + t * d0)
    e1 = X[1] - (A[1] + t * d1)
    e2 = X[2] - (A[2] + t * d2)
    return np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@njit(cache=True, error_model="numpy")
def seg_dist(X, A, B):
    """Distances of points X (n, 3) to the segment [A, B]."""
    n = X.shape[0]
    out = np.empty(n)
    d0, d1, d2 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    for i in range(n):
        out[i] = _point_seg(X[i], A, d0, d1, d2, dd)
    return out


@njit(cache=True, error_model="numpy")
def span_dist(pos, slot_point, a, b, A, B):
    """The largest ``seg_dist`` of the original points of slots a..b to the
    segment [A, B] (NaN if one is): a step's exact cost without gathering
    the span in numpy (``seg_dist``'s arithmetic, point by point)."""
    d0, d1, d2 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    dd = d0 * d0 + d1 * d1 + d2 * d2
    worst = -np.inf
    for q in range(a, b + 1):
        d = _point_seg(pos[slot_point[q]], A, d0, d1, d2, dd)
        if np.isnan(d):
            return np.nan
        if d > worst:
            worst = d
    return worst


@njit(cache=True, error_model="numpy")
def loop_points(loop_roff, loop_rows, lp, alive, row_slot, row_point, rep, gone_slot, mv, mw):
    """Distinct 3D points of loop lp after a step: its rows whose slot is alive
    and not ``gone_slot``, at their current point, graph vertex mv moved onto
    mw (mv < 0: none moved)."""
    r0, r1 = loop_roff[lp], loop_roff[lp + 1]
    pts = np.empty(r1 - r0, np.int64)
    m = 0
    for j in range(r0, r1):
        r = loop_rows[j]
        sl = row_slot[r]
        if alive[sl] and sl != gone_slot:
            x = rep[row_point[r]]
            pts[m] = mw if x == mv else x
            m += 1
    if m == 0:
        return 0
    pts = np.sort(pts[:m])
    n = 1
    for j in range(1, m):
        if pts[j] != pts[j - 1]:
            n += 1
    return n


@njit(cache=True, error_model="numpy")
def slot_dist(pos, rep, slot_point, s, a, b):
    """``seg_dist`` of slot s's original point to the segment between the current
    points of slots a and b (the removal bound: one point, no arrays)."""
    A = pos[rep[slot_point[a]]]
    B = pos[rep[slot_point[b]]]
    d0, d1, d2 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    return _point_seg(pos[slot_point[s]], A, d0, d1, d2, d0 * d0 + d1 * d1 + d2 * d2)


@njit(cache=True, error_model="numpy")
def on_one_point(rows, alive, row_slot, rep, row_point):
    """Whether the live rows of a loop all sit on one current 3D point (true when none is live)."""
    first = -1
    for r in rows:
        if alive[row_slot[r]]:
            p = rep[row_point[r]]
            if first < 0:
                first = p
            elif p != first:
                return False
    return True


@njit(cache=True, error_model="numpy", inline="always")
def _other_live(r, alive, row_slot, row_point, excl):
    """Row r's slot is alive and its point is none of the three in ``excl``."""
    if not alive[row_slot[r]]:
        return False
    pt = row_point[r]
    return pt != excl[0] and pt != excl[1] and pt != excl[2]


@njit(cache=True, error_model="numpy")
def point_in_triangle(uv, rows, alive, row_slot, row_point, excl, ta, ts, tb):
    """Whether a live UV point ``uv[rows]`` (its point not in ``excl``) lies in
    the triangle (ta, ts, tb), edges included up to 1e-12 of the longest edge
    squared.  A degenerate (zero-area) triangle contains nothing."""
    area = (ts[0] - ta[0]) * (tb[1] - ta[1]) - (ts[1] - ta[1]) * (tb[0] - ta[0])
    if area == 0.0:
        return False
    L2 = 0.0
    for p, q in ((ta, tb), (ts, ta), (tb, ts)):
        e = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2
        if e > L2:
            L2 = e
    eps = 1e-12 * L2
    m = 1e-9 * np.sqrt(L2)
    lo0 = min(ta[0], ts[0], tb[0]) - m
    lo1 = min(ta[1], ts[1], tb[1]) - m
    hi0 = max(ta[0], ts[0], tb[0]) + m
    hi1 = max(ta[1], ts[1], tb[1]) + m
    sg = 1.0 if area > 0 else -1.0
    for r in rows:
        if not _other_live(r, alive, row_slot, row_point, excl):
            continue
        x0, x1 = uv[r, 0], uv[r, 1]
        if not (x0 >= lo0 and x0 <= hi0 and x1 >= lo1 and x1 <= hi1):
            continue
        if (sg * ((ts[0] - ta[0]) * (x1 - ta[1]) - (ts[1] - ta[1]) * (x0 - ta[0])) >= -eps
                and sg * ((tb[0] - ts[0]) * (x1 - ts[1]) - (tb[1] - ts[1]) * (x0 - ts[0])) >= -eps
                and sg * ((ta[0] - tb[0]) * (x1 - tb[1]) - (ta[1] - tb[1]) * (x0 - tb[0])) >= -eps):
            return True
    return False


# the points a fold test looks at (``fold_in_lens``): off the chord's line in
# (u, v) by more than FOLD_UV_SPREAD and less than FOLD_UV_REACH chord
# lengths, and facing away by more than FOLD_FACING (the cosine)
FOLD_UV_SPREAD = 0.05
FOLD_UV_REACH = 4.0
FOLD_FACING = 0.1


@njit(cache=True, error_model="numpy")
def fold_in_lens(uv, rows, alive, row_slot, row_point, rep, pos, nrm, excl, ua, ub, A, B, Na, Nb, side):
    """Whether the chord a-b would fold the patch somewhere: a live UV point
    q = ``uv[rows]`` (its point not in ``excl``) on the patch's side of the
    chord (``side`` +1: left of a -> b in (u, v), -1: right; farther from
    its line than ``FOLD_UV_SPREAD`` of its length) and within half the
    chord's length of it in 3D, for which the triangle (a, b, q) turns one way in (u, v) and the other way
    in 3D (positions ``pos[rep[point]]``) about the surface normal (the sum
    of ``nrm`` at a, b and q, all Su x Sv).  A narrow band whose seam chord
    sags more than the band is wide is such a fold: every triangle the
    tessellator can span across it faces backwards."""
    e0, e1 = ub[0] - ua[0], ub[1] - ua[1]
    L2 = e0 * e0 + e1 * e1
    d0, d1, d2 = B[0] - A[0], B[1] - A[1], B[2] - A[2]
    D2 = d0 * d0 + d1 * d1 + d2 * d2
    if D2 == 0.0 or L2 == 0.0:
        return False
    for r in rows:
        if not _other_live(r, alive, row_slot, row_point, excl):
            continue
        w0, w1 = uv[r, 0] - ua[0], uv[r, 1] - ua[1]
        c = e0 * w1 - e1 * w0  # twice the signed (u, v) area
        if c * side < FOLD_UV_SPREAD * L2:  # outside, or nearly on the chord's line in (u, v)
            continue
        if c * side > FOLD_UV_REACH * L2:  # far in (u, v), near in 3D: across a periodic seam or a pole
            continue
        Q = pos[rep[row_point[r]]]
        q0, q1, q2 = Q[0] - A[0], Q[1] - A[1], Q[2] - A[2]
        # near the chord in 3D (the parametrization's scale says nothing: a
        # torus band 3 % of its chords wide spans 0.7-1.3 chords in (u, v))
        t = min(max((q0 * d0 + q1 * d1 + q2 * d2) / D2, 0.0), 1.0)
        g0, g1, g2 = q0 - t * d0, q1 - t * d1, q2 - t * d2
        if g0 * g0 + g1 * g1 + g2 * g2 > 0.25 * D2:
            continue
        n0 = d1 * q2 - d2 * q1
        n1 = d2 * q0 - d0 * q2
        n2 = d0 * q1 - d1 * q0
        if n0 * n0 + n1 * n1 + n2 * n2 <= 1e-24 * D2 * D2:
            continue
        m0, m1, m2 = Na[0] + Nb[0] + nrm[r, 0], Na[1] + Nb[1] + nrm[r, 1], Na[2] + Nb[2] + nrm[r, 2]
        s = n0 * m0 + n1 * m1 + n2 * m2
        # facing away, clearly: a fold lies in the tangent plane, turned over
        if s * side < -FOLD_FACING * np.sqrt((n0 * n0 + n1 * n1 + n2 * n2) * (m0 * m0 + m1 * m1 + m2 * m2)):
            return True
    return False


@njit(cache=True, error_model="numpy")
def uv_clear(cinc, cinc_off, c, inc_patch, vanished, ioff, coff, prow, poff, uv, alive, row_slot, row_point,
             excl, a, s, b):
    """``point_in_triangle`` on every live patch of chain c (its incidences
    ``cinc[cinc_off[c]:cinc_off[c + 1]]``), each with its own (u, v) of the
    slots a, s, b: true when no patch has another point in its triangle."""
    for k in range(cinc_off[c], cinc_off[c + 1]):
        i = cinc[k]
        P = inc_patch[i]
        if vanished[P]:
            continue
        base = ioff[i] - coff[c]
        if point_in_triangle(uv, prow[poff[P]:poff[P + 1]], alive, row_slot, row_point, excl,
                             uv[base + a], uv[base + s], uv[base + b]):
            return False
    return True


@njit(cache=True, error_model="numpy")
def fold_free(cinc, cinc_off, c, inc_patch, vanished, ioff, coff, prow, poff, inc_reversed, uv, alive, row_slot,
              row_point, rep, pos, nrm, excl, a, b, A, B):
    """``fold_in_lens`` of the chord a-b on every live patch of chain c: true
    when the chord folds none of them."""
    for k in range(cinc_off[c], cinc_off[c + 1]):
        i = cinc[k]
        P = inc_patch[i]
        if vanished[P]:
            continue
        base = ioff[i] - coff[c]
        if fold_in_lens(uv, prow[poff[P]:poff[P + 1]], alive, row_slot, row_point, rep, pos, nrm, excl,
                        uv[base + a], uv[base + b], A, B, nrm[base + a], nrm[base + b],
                        -1.0 if inc_reversed[i] else 1.0):
            return False
    return True


@njit(cache=True, error_model="numpy")
def patch_touch(loop_roff, loop_rows, l0, l1, alive, row_slot, row_point, rep, mv, mw):
    """A patch's live 3D points and 3D segments after graph vertex mv moves
    onto mw (mv < 0: nothing moves), over its loops l0..l1-1: sorted unique
    point ids, and sorted unique segment keys x * len(rep) + y (x < y) of
    consecutive points along each cyclic loop. Loops with fewer than 3 live
    rows draw nothing and do not count."""
    N = rep.shape[0]
    tot = loop_roff[l1] - loop_roff[l0]
    pts = np.empty(tot, np.int64)
    segs = np.empty(tot, np.int64)
    buf = np.empty(tot, np.int64)
    n_p = 0
    n_s = 0
    for lp in range(l0, l1):
        m = 0
        for k in range(loop_roff[lp], loop_roff[lp + 1]):
            r = loop_rows[k]
            if alive[row_slot[r]]:
                p = rep[row_point[r]]
                buf[m] = mw if p == mv else p
                m += 1
        if m < 3:
            continue
        for t in range(m):
            x, y = buf[t], buf[(t + 1) % m]
            pts[n_p] = x
            n_p += 1
            if x != y:
                segs[n_s] = min(x, y) * N + max(x, y)
                n_s += 1
    return np.unique(pts[:n_p]), np.unique(segs[:n_s])


@njit(cache=True, error_model="numpy")
def _common(a, b, out):
    """The values both sorted unique arrays hold, into ``out``; returns their count."""
    n = i = j = 0
    while i < a.shape[0] and j < b.shape[0]:
        if a[i] == b[j]:
            out[n] = a[i]
            n += 1
            i += 1
            j += 1
        elif a[i] < b[j]:
            i += 1
        else:
            j += 1
    return n


@njit(cache=True, error_model="numpy")
def touch_apart(pa, sa, pb, sb, N):
    """Whether two patches (``patch_touch`` of each) share at least two
    points and one of those is on no segment that both of them run."""
    shared = np.empty(min(pa.shape[0], pb.shape[0]), np.int64)
    n = _common(pa, pb, shared)
    if n < 2:
        return False
    segs = np.empty(min(sa.shape[0], sb.shape[0]), np.int64)
    m = _common(sa, sb, segs)
    on = np.sort(np.concatenate((segs[:m] // N, segs[:m] % N)))
    for k in range(n):
        q = np.searchsorted(on, shared[k])
        if q >= on.shape[0] or on[q] != shared[k]:
            return True
    return False
