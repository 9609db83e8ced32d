"""Shared helpers of test_polyline / test_sew / test_seamgraph: the three
stages run once per model and session (they are fast; reading is not)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points
from nmcompile.seamcut import cut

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


def edge_samples(r, pl, per_seg):
    """Exact 3D curve samples per edge: per_seg samples in every polyline segment."""
    m = ReadModel(r.groups)
    e = pl["edges"]
    off = e["point_offsets"]
    out = {}
    s = np.linspace(0.0, 1.0, per_seg + 1)[:-1]
    for i in range(m.n_edges):
        t = e["params"][off[i]:off[i + 1]]
        if m.edge_degenerate[i]:
            out[i] = e["points"][off[i]:off[i] + 1]
            continue
        ts = np.concatenate([(t[:-1, None] + np.diff(t)[:, None] * s[None]).ravel(), t[-1:]])
        out[i] = curve_points(m.edge_curve(i), ts)
    return out


def near_segments_dist(S, Xc, k=8):
    A, D = Xc[:-1], Xc[1:] - Xc[:-1]
    k = min(k, len(A))
    _, idx = cKDTree(A + 0.5 * D).query(S, k=k)
    idx = idx.reshape(len(S), k)
    a, d = A[idx], D[idx]
    dd = np.einsum("nkd,nkd->nk", d, d)
    t = np.clip(np.einsum("nkd,nkd->nk", S[:, None] - a, d) / np.where(dd > 0, dd, 1.0), 0, 1)
    return np.linalg.norm(S[:, None] - (a + t[..., None] * d), axis=2).min(1)


def edge_bounds(pl, sg, e):
    """(E,) the bound of every edge: the lowest error of the patches whose loops use it."""
    u = pl["uses"]
    lp = pl["loops"]
    loop_of_use = np.repeat(np.arange(len(lp["use_offsets"]) - 1), np.diff(lp["use_offsets"]))
    patch_of_use = sg["loops"]["patch"][loop_of_use]
    e = np.broadcast_to(np.asarray(e, dtype=np.float64), (len(sg["patches"]["face_id"]),))
    b = np.full(int(u["edge"].max()) + 1, np.inf)
    np.minimum.at(b, u["edge"], e[patch_of_use])
    return b


def check_cut(pl, sg, e, samples, data_bad=frozenset()):
    """(problems, worst Hausdorff / bound, the cut) of the cut at ``e``, one error
    for all or one per patch: Hausdorff from the exact curve samples to the cut
    within each edge's bound (+ chord_tol + the sewing gap), simple and
    non-crossing UV loops (patches in ``data_bad`` excepted), both sides of
    every seam on the same points."""
    probs = []
    c = cut(sg, e)
    chord = float(pl["info"]["chord_tol_mm"][0])
    inc = sg["incidences"]
    gap_of_loop = np.zeros(len(sg["loops"]["patch"]))
    np.maximum.at(gap_of_loop, inc["loop"], inc["gap_mm"])
    bound = edge_bounds(pl, sg, e)
    u = pl["uses"]
    uoff = pl["loops"]["use_offsets"]
    off = c["loop_offsets"]
    scale = float(np.abs(sg["points"]["position"]).max()) + 1.0
    worst = 0.0
    for k, L in enumerate(c["loop_id"]):
        X = c["xyz"][off[k]:off[k + 1]]
        Xc = np.concatenate([X, X[:1]])
        edges = u["edge"][uoff[L]:uoff[L + 1]]
        S = np.concatenate([samples[int(j)] for j in edges])
        allowed = np.concatenate([np.full(len(samples[int(j)]), bound[j]) for j in edges]) + chord + gap_of_loop[L]
        d = near_segments_dist(S, Xc)
        hard = d > allowed
        if hard.any():
            d[hard] = point_polyline_dist(S[hard], Xc)
        worst = max(worst, float((d / allowed).max()))
        over = d > allowed + 1e-9 * scale
        if over.any():
            i = int(np.argmax(d - allowed))
            probs.append(f"loop {L}: Hausdorff {d[i]:.6g} > bound {allowed[i]:.6g}")
    probs += [f"patch {P}: {n} crossing UV segment pairs" for P, n in uv_crossings(c).items() if P not in data_bad]
    seqs: dict[int, list] = {}
    ic = c["incidence"]
    order = np.argsort(ic, kind="stable")
    ids, starts = np.unique(ic[order], return_index=True)
    for i, a, b in zip(ids, starts, np.append(starts[1:], len(order))):
        roots = c["root"][order[a:b]]
        seqs.setdefault(int(inc["chain"][i]), []).append((roots[::-1][:-1] if inc["reversed"][i] else roots[1:]).tolist())
    probs += [f"chain {ch}: sides differ" for ch, ss in seqs.items() if any(s != ss[0] for s in ss[1:])]
    return probs, worst, c


def uv_crossings(c) -> dict:
    """{patch: pairs of its cut UV segments that meet, other than loop neighbours}."""
    off = c["loop_offsets"]
    out = {}
    for P in np.unique(c["loop_patch"]):
        segs, nxt_of, base = [], [], 0
        for k in np.nonzero(c["loop_patch"] == P)[0]:
            Q = c["uv"][off[k]:off[k + 1]]
            Q = Q[np.any(Q != np.roll(Q, 1, axis=0), axis=1)] if len(Q) > 1 else Q
            segs.append(np.stack([Q, np.roll(Q, -1, axis=0)], 1))
            nxt_of.append(np.roll(base + np.arange(len(Q)), -1))
            base += len(Q)
        nxt = np.concatenate(nxt_of)
        pr = segments_cross(np.concatenate(segs))
        n = int((~((nxt[pr[:, 0]] == pr[:, 1]) | (nxt[pr[:, 1]] == pr[:, 0]))).sum())
        if n:
            out[int(P)] = n
    return out
