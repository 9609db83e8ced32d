"""Compiled (numba) kernels behind ``cad_tolerance.honest_tolerances`` and
``scale.trimmed_bbox``: the parameters and points of every edge use at once.

Both functions sample every pcurve (and the edge's 3D curve) of a read
artifact at the same parameters: a cosine-spaced set over the use's range
plus a few per knot span of both curves. Done per use with numpy that was
about 20 small numpy calls per use (6.7 s of the laptop case's 16.3 s read);
these kernels take the CSR arrays of the ``uses`` / ``edges`` groups and do
all uses in one call:

* ``use_params``: the sample parameters of a list of uses, flat with offsets
  (the same floating-point operations as the numpy code they replace, so the
  same values).
* ``nurbs_kernels.csr_curve_points`` (the NURBS evaluator's): points of
  CSR-stored curves at those parameters.
* ``segment_max_distance``: each use's largest same-parameter distance.

Contributor notes: ``cache=True`` without ``fastmath`` / ``parallel``, as in
``nurbs_kernels``. No kernel here calls a compiled function of another file
(numba's cache does not notice a change to one): the curve points are
``nurbs_kernels``' kernel, called from Python.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .nurbs_kernels import csr_curve_points

__all__ = ["patch_uses", "segment_max_distance", "use_params", "use_samples"]


@njit(cache=True, error_model="numpy")
def _clip(v, lo, hi):
    """``np.clip`` of one value (NaN in, NaN out)."""
    if np.isnan(v) or np.isnan(lo) or np.isnan(hi):
        return np.nan
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True, error_model="numpy")
def _range_knots(j, uses, ranges, pk, pkoff, edge_curve, ek, ekoff, buf):
    """Sorted distinct knots of use j's pcurve and 3D curve clipped into its
    range (``np.unique(np.clip(...))``, NaNs collapsed as np.unique does)
    into buf; returns their count."""
    k = uses[j]
    a = ranges[k, 0]
    b = ranges[k, 1]
    lo = b if b < a else a  # Python's min(a, b) / max(a, b)
    hi = b if b > a else a
    m = 0
    for i in range(pkoff[k], pkoff[k + 1]):
        buf[m] = _clip(pk[i], lo, hi)
        m += 1
    c = edge_curve[j]
    if c >= 0:
        for i in range(ekoff[c], ekoff[c + 1]):
            buf[m] = _clip(ek[i], lo, hi)
            m += 1
    s = np.sort(buf[:m])
    n = 0
    for i in range(m):
        v = s[i]
        if n > 0:
            w = buf[n - 1]
            if v == w or (np.isnan(v) and np.isnan(w)):
                continue
        buf[n] = v
        n += 1
    return n


@njit(cache=True, error_model="numpy")
def use_params(uses, ranges, pk, pkoff, edge_curve, ek, ekoff, x, per_span, short, sort, rev):
    """Sample parameters of the uses ``uses`` (flat) and their offsets.

    Use j (use ``uses[j]`` of range (a, b)) gets ``a + (b - a) * x`` and
    ``per_span`` points inside every span of the distinct knots of its
    pcurve (knots ``pk[pkoff[k]:pkoff[k+1]]``) and of its 3D curve
    ``edge_curve[j]`` (none when < 0) clipped into the range; only the
    first and last of ``a + (b - a) * x`` where ``short[j]``. With ``sort``
    each use's parameters are sorted, then reversed where ``rev[j]``.
    """
    J = uses.shape[0]
    off = np.zeros(J + 1, np.int64)
    nbuf = 1
    for j in range(J):
        k = uses[j]
        m = pkoff[k + 1] - pkoff[k]
        c = edge_curve[j]
        if c >= 0:
            m += ekoff[c + 1] - ekoff[c]
        if m > nbuf:
            nbuf = m
    buf = np.empty(nbuf)
    S = per_span.shape[0]
    X = x.shape[0]
    for j in range(J):
        if short[j]:
            off[j + 1] = off[j] + min(X, 2)
        else:
            n = _range_knots(j, uses, ranges, pk, pkoff, edge_curve, ek, ekoff, buf)
            off[j + 1] = off[j] + X + max(n - 1, 0) * S
    t = np.empty(off[J])
    for j in range(J):
        k = uses[j]
        a = ranges[k, 0]
        b = ranges[k, 1]
        o = off[j]
        if short[j]:
            t[o] = a + (b - a) * x[0]
            if X > 1:
                t[o + 1] = a + (b - a) * x[X - 1]
            continue
        for i in range(X):
            t[o + i] = a + (b - a) * x[i]
        o += X
        n = _range_knots(j, uses, ranges, pk, pkoff, edge_curve, ek, ekoff, buf)
        for i in range(n - 1):
            d = buf[i + 1] - buf[i]
            for q in range(S):
                t[o] = buf[i] + d * per_span[q]
                o += 1
        if sort:
            seg = np.sort(t[off[j]:off[j + 1]])
            m = seg.shape[0]
            for i in range(m):
                t[off[j] + i] = seg[m - 1 - i] if rev[j] else seg[i]
    return t, off


@njit(cache=True, error_model="numpy")
def segment_max_distance(p, q, off, point, at_point):
    """Per segment j the largest |p[i] - q[i]| over ``off[j]:off[j+1]``
    (``point[j]`` for q where ``at_point[j]``), NaN if any is NaN: the values
    of ``np.linalg.norm(p - q, axis=1).max()``."""
    J = off.shape[0] - 1
    out = np.empty(J)
    for j in range(J):
        best = -np.inf
        for i in range(off[j], off[j + 1]):
            if at_point[j]:
                dx, dy, dz = p[i, 0] - point[j, 0], p[i, 1] - point[j, 1], p[i, 2] - point[j, 2]
            else:
                dx, dy, dz = p[i, 0] - q[i, 0], p[i, 1] - q[i, 1], p[i, 2] - q[i, 2]
            d = np.sqrt(dx * dx + dy * dy + dz * dz)
            if np.isnan(d):
                best = d
                break
            if d > best:
                best = d
        out[j] = best
    return out


# --------------------------------------------------------------------------
# Python side: the CSR arrays of a read artifact's groups


def _concat_ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``np.concatenate([np.arange(a, b) for a, b in zip(starts, ends)])`` (empty where b <= a)."""
    n = np.maximum(ends - starts, 0)
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    before = np.cumsum(n) - n
    return np.repeat(starts - before, n) + np.arange(total, dtype=np.int64)


def patch_uses(groups: dict):
    """Every patch's edge uses in the order ``ReadModel`` walks them (patch
    i's loops, each loop's uses): ``(uses, loop_off, patch_loop_off)``.

    Loop ``l`` of that walk has the uses ``uses[loop_off[l]:loop_off[l+1]]``,
    patch i the loops ``patch_loop_off[i]`` to ``patch_loop_off[i+1]`` of
    it, so its uses start at ``loop_off[patch_loop_off[i]]``.
    """
    loff = np.asarray(groups["patches"]["loop_offsets"], np.int64)
    uoff = np.asarray(groups["loops"]["use_offsets"], np.int64)
    loops = _concat_ranges(loff[:-1], loff[1:])
    uses = _concat_ranges(uoff[loops], uoff[loops + 1])
    loop_off = np.zeros(len(loops) + 1, np.int64)
    np.cumsum(np.maximum(uoff[loops + 1] - uoff[loops], 0), out=loop_off[1:])
    patch_loop_off = np.zeros(len(loff), np.int64)
    np.cumsum(np.maximum(loff[1:] - loff[:-1], 0), out=patch_loop_off[1:])
    return uses, loop_off, patch_loop_off


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def use_samples(groups: dict, uses: np.ndarray, x: np.ndarray, per_span: np.ndarray, short=None,
                sort: bool = False, rev=None, edge_points: bool = False):
    """Sample the pcurves of ``uses`` (see ``use_params``) in one pass.

    Returns ``(t, off, uv, q)``: the parameters (flat, use j's at
    ``off[j]:off[j+1]``), the pcurves' points there and, with
    ``edge_points``, the 3D curves' (NaN rows for degenerate edges; else
    ``q`` is None).
    """
    U, E = groups["uses"], groups["edges"]
    uses = _i64(uses)
    J = len(uses)
    edge = _i64(U["edge"])[uses]
    edge_curve = np.where(np.asarray(E["degenerate"]).astype(bool)[edge], -1, edge).astype(np.int64)
    short = np.zeros(J, np.bool_) if short is None else np.ascontiguousarray(short, np.bool_)
    rev = np.zeros(J, np.bool_) if rev is None else np.ascontiguousarray(rev, np.bool_)
    pk, pkoff = _f64(U["knots"]), _i64(U["knots_offsets"])
    ek, ekoff = _f64(E["knots"]), _i64(E["knots_offsets"])
    t, off = use_params(uses, _f64(U["range"]).reshape(-1, 2), pk, pkoff, edge_curve, ek, ekoff, _f64(x),
                        _f64(per_span), short, bool(sort), rev)
    uv = csr_curve_points(pk, pkoff, _f64(U["poles"]), _i64(U["poles_offsets"]), _i64(U["degree"]), uses, t, off)
    q = None
    if edge_points:
        q = csr_curve_points(ek, ekoff, _f64(E["poles"]), _i64(E["poles_offsets"]), _i64(E["degree"]),
                             edge_curve, t, off)
    return t, off, uv, q
