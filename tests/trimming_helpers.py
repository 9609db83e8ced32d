"""Shared helpers of test_polyline / test_sew / test_seamgraph: the three
stages run once per model and session (they are fast; reading is not)."""

from __future__ import annotations

import numpy as np

_cache: dict = {}


def stages(read_model, name):
    """(read result, polyline groups, sew groups, seamgraph groups) of a model."""
    if name not in _cache:
        from nmcompile.polyline import PolylineOptions, polyline
        from nmcompile.seamgraph import SeamGraphOptions, seamgraph
        from nmcompile.sew import SewOptions, sew

        r = read_model(name)
        pl = polyline(r.groups, PolylineOptions(), r.attrs["extent_mm"])
        sw, report = sew(pl, SewOptions(), r.attrs["extent_mm"], r.attrs["model_tolerance_mm"], r.groups["patches"])
        sg = seamgraph(sw, SeamGraphOptions(), r.attrs["extent_mm"], r.groups["patches"])
        _cache[name] = (r, pl, sw, report, sg)
    return _cache[name]


def point_polyline_dist(X, P, chunk=4096):
    """Distance of points X (n,3) to the polyline through P (m,3), exact, chunked."""
    if len(P) == 1:
        return np.linalg.norm(X - P[0], axis=1)
    A, D = P[:-1], P[1:] - P[:-1]
    dd = np.einsum("ij,ij->i", D, D)
    out = np.empty(len(X))
    step = max(1, chunk * 64 // max(len(A), 1))
    for a in range(0, len(X), step):
        x = X[a:a + step, None, :]
        t = np.clip(np.einsum("nmd,md->nm", x - A[None], D) / np.where(dd > 0, dd, 1.0), 0, 1)
        d = np.linalg.norm(x - (A[None] + t[..., None] * D[None]), axis=2)
        out[a:a + step] = d.min(1)
    return out


def segments_cross(S, eps=0.0):
    """Pairs (i, j), i < j, of 2D segments S (n,2,2) that intersect (touching included).
    Candidates pruned by x-extent (sort and sweep, vectorized)."""
    n = len(S)
    if n < 2:
        return np.zeros((0, 2), int)
    x0 = S[:, :, 0].min(1)
    x1 = S[:, :, 0].max(1)
    order = np.argsort(x0, kind="stable")
    xs = x0[order]
    hi = np.searchsorted(xs, x1[order], side="right")
    cnt = hi - np.arange(n) - 1
    i = np.repeat(np.arange(n), np.maximum(cnt, 0))
    j = i + 1 + (np.arange(len(i)) - np.repeat(np.cumsum(np.maximum(cnt, 0)) - np.maximum(cnt, 0), np.maximum(cnt, 0)))
    a, b = order[i], order[j]
    y0 = S[:, :, 1].min(1)
    y1 = S[:, :, 1].max(1)
    m = (y0[a] <= y1[b]) & (y0[b] <= y1[a])
    a, b = a[m], b[m]
    p, r = S[a, 0], S[a, 1] - S[a, 0]
    q, s = S[b, 0], S[b, 1] - S[b, 0]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    o1 = cross(r, q - p)
    o2 = cross(r, q + s - p)
    o3 = cross(s, p - q)
    o4 = cross(s, p + r - q)
    hit = (o1 * o2 <= eps) & (o3 * o4 <= eps)
    # collinear pairs: need a real overlap of their extents
    col = (o1 == 0) & (o2 == 0)
    if col.any():
        rr = np.einsum("ij,ij->i", r, r)
        t0 = np.einsum("ij,ij->i", q - p, r) / np.where(rr > 0, rr, 1)
        t1 = np.einsum("ij,ij->i", q + s - p, r) / np.where(rr > 0, rr, 1)
        ov = (np.maximum(t0, t1) >= 0) & (np.minimum(t0, t1) <= 1)
        hit = np.where(col, ov, hit)
    pr = np.stack([np.minimum(a, b), np.maximum(a, b)], 1)[hit]
    return pr
