"""Cutting the Seam Graph at an error: the runtime's half of the Seam Graph.

The seamgraph stage (compile time) gives every point the error at which it
disappears; ``cut`` (run time) keeps, for given errors, the points still
present and returns each patch's trim loops as polylines. The previewer and
any exporter import this module alone: it needs numpy and the Seam Graph
groups of an ``.nmpack``, nothing of the compiler.

Example::

    c = cut(groups, 0.5)                       # every patch at 0.5 mm
    c = cut(groups, errors_per_patch)          # a mixed cut (inf: skip a patch)
    c["loop_patch"], c["xyz"][c["loop_offsets"][0]:c["loop_offsets"][1]], c["untangled"]

A mixed cut (one error per patch)
---------------------------------
Every point takes a *threshold*: the lowest error of the patches whose loops
use it, so both sides of a seam keep the same points and no crack opens.
Two things that hold for a cut at one error need care when errors differ:

* Hausdorff bound. A graph vertex v collapsed onto w moves on with w's own
  collapses; those must be allowed by v's threshold too, or the seams at v
  end up moved by steps their own error never allowed (race car nose: 1.15x
  the bound). A vertex follows its collapse path while every step's error is
  within the lowest threshold met along the path.
* Simple UV loops. The stage checked every removal against the state of the
  whole graph at that step's error; a mixed cut keeps points of a patch's
  low-error seams that were gone when a removal on its high-error seam was
  checked, so loops can cross (wheel rim: 2-8 crossings on one or two
  patches in 6 of 9 random cuts). Where a patch's loops cross, every point
  of that patch takes the patch's lowest threshold: its loops are then
  exactly the single-error state at that threshold, which the stage proved
  simple. The points are shared, so the patch's neighbours see the refined
  seams too (never one side alone) and are checked again; thresholds only
  go down, so this ends (at the latest at one error for all).
* Doubled segments. Where one side's seam lost its points and the
  neighbour's did not, the drawn loops can run along one 3D segment more
  often than the seams there have sides: welded, an edge with four
  triangles (wheel rim, errors in [1e-2, 1e-1] x size: 2-10 per cut). Such
  patches are refined the same way (``doubled_patches``); the stage refuses
  the steps that would double a segment at one error, so the end state is
  clean.

Contributor notes
-----------------
* Lowering only the seams of the crossing segments was rejected: the
  crossing a removal missed can involve any seam of the patch, and a
  partial lowering can create a crossing elsewhere; the whole patch at its
  lowest threshold is the smallest change with a proof behind it.
* The crossing test is a sort-and-sweep over segment x-extents with all
  patches in one array (each patch moved to its own x range), then exact
  orientation signs in float64 on the original UV: no Python loop over
  patches or segments.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cut", "crossing_patches", "doubled_patches"]

# rounds of the untangling loop; each strictly lowers some thresholds, and
# the last round puts every tangled patch at the lowest threshold there is
_MAX_ROUNDS = 32


def cut(groups: dict, e, *, untangle: bool = True) -> dict:
    """Every patch's loops at error ``e``: one mask over flat arrays, vectorized.

    ``e`` is one error for the whole model, or one error per patch (``inf``
    skips a patch). With ``untangle`` (the default) a mixed cut is refined
    where loops would cross (see the module notes); ``untangled`` lists the
    patches whose points took a lower threshold than their seams' own.

    Returns ``loop_offsets`` (CSR over the kept loops), ``loop_patch``,
    ``loop_outer``, ``loop_id`` (index in the artifact's loops), ``xyz``
    (3D points, mm), ``uv``, ``point`` (point id before collapse),
    ``incidence`` (of each point), ``root`` (point id after collapses),
    ``threshold`` (the error each point was cut at), ``vanished`` (bool per
    patch), ``untangled`` (patch ids) and ``vertices`` (distinct 3D points).
    """
    lp = groups["loops"]
    n_patches = len(groups["patches"]["vanish_error"])
    e_patch = np.broadcast_to(np.asarray(e, dtype=np.float64), (n_patches,))
    thr = point_thresholds(groups, e_patch)
    lowered = np.zeros(n_patches, bool)
    c = _cut_at(groups, thr, e_patch)
    if untangle and np.ndim(e) != 0:
        row_patch = lp["patch"][np.repeat(np.arange(len(lp["patch"])), np.diff(lp["row_offsets"]))]
        rp = lp["row_point"]
        for rnd in range(_MAX_ROUNDS):
            bad = crossing_patches(c, n_patches) | doubled_patches(c, groups, n_patches)
            if not bad.any():
                break
            rows = bad[row_patch]
            if rnd == _MAX_ROUNDS - 1:
                floor = np.full(n_patches, thr[rp[rows]].min())
            else:
                floor = np.full(n_patches, np.inf)
                np.minimum.at(floor, row_patch[rows], thr[rp[rows]])
            before = thr.copy()
            np.minimum.at(thr, rp[rows], floor[row_patch[rows]])
            if np.array_equal(before, thr):
                # already uniform and still crossing: only the global floor is left
                thr[rp[rows]] = np.minimum(thr[rp[rows]], thr[rp[rows]].min())
            lowered |= bad
            c = _cut_at(groups, thr, e_patch)
    c["untangled"] = np.nonzero(lowered)[0]
    return c


def point_thresholds(groups: dict, e_patch: np.ndarray) -> np.ndarray:
    """(N,) the error each point is cut at: the lowest of the patches using it."""
    pts, lp = groups["points"], groups["loops"]
    rp = lp["row_point"]
    loop_of_row = np.repeat(np.arange(len(lp["patch"])), np.diff(lp["row_offsets"]))
    thr = np.full(len(pts["error"]), np.inf)
    np.minimum.at(thr, rp, e_patch[lp["patch"][loop_of_row]])
    return thr


def _cut_at(groups: dict, thr: np.ndarray, e_patch: np.ndarray) -> dict:
    pts, lp, inc = groups["points"], groups["loops"], groups["incidences"]
    err, parent = pts["error"], pts["parent"]
    rp = lp["row_point"]
    roff = lp["row_offsets"]
    L = len(lp["patch"])
    loop_of_row = np.repeat(np.arange(L), np.diff(roff))
    keep = (lp["row_end"] == 1) | (err[rp] > thr[rp])
    n_kept = np.bincount(loop_of_row[keep], minlength=L)
    # follow collapses while each step is allowed by every threshold met on the way
    root = rp.copy()
    bound = thr[rp]
    while True:
        up = parent[root]
        mv = (up >= 0) & (err[root] <= bound)
        if not mv.any():
            break
        root = np.where(mv, up, root)
        bound = np.where(mv, np.minimum(bound, thr[np.where(mv, up, 0)]), bound)
    # a patch vanishes when its outer loop is gone in THIS cut: fewer than 3
    # points, or all on one or two 3D points (no area: its neighbours share
    # what is left). With one error for all that is when
    # patches/vanish_error <= e, or a little earlier (two points); with
    # mixed errors, a low-error neighbour keeps the patch.
    live = np.isfinite(e_patch)
    P = len(e_patch)
    outer_rows = keep & (lp["outer"][loop_of_row] == 1)
    pr = np.unique(lp["patch"][loop_of_row][outer_rows].astype(np.int64) * (len(err) + 1) + root[outer_rows])
    n_points = np.bincount(pr // (len(err) + 1), minlength=P)
    vanished = live & (n_points < 3)
    keep_loop = (n_kept >= 3) & ~vanished[lp["patch"]] & live[lp["patch"]]
    keep &= keep_loop[loop_of_row]
    pid = rp[keep]
    root = root[keep]
    kl = np.nonzero(keep_loop)[0]
    off = np.zeros(len(kl) + 1, np.int64)
    np.cumsum(n_kept[kl], out=off[1:])
    return dict(loop_offsets=off, loop_patch=lp["patch"][kl], loop_outer=lp["outer"][kl].astype(bool),
                loop_id=kl, xyz=pts["position"][root], uv=inc["uv"][lp["row"][keep]], point=pid,
                incidence=np.repeat(np.arange(len(inc["chain"])), np.diff(inc["uv_offsets"]))[lp["row"][keep]],
                root=root, threshold=thr[pid], vanished=vanished, vertices=int(len(np.unique(root))))


def crossing_patches(c: dict, n_patches: int) -> np.ndarray:
    """(P,) bool: the patch's cut UV loops cross or touch (segments of one
    patch meeting anywhere but at a shared loop point)."""
    off = c["loop_offsets"]
    uv = c["uv"]
    n = len(uv)
    bad = np.zeros(n_patches, bool)
    if n < 2:
        return bad
    lens = np.diff(off)
    loop_of = np.repeat(np.arange(len(lens)), lens)
    nxt = np.arange(1, n + 1)
    nxt[off[1:] - 1] = off[:-1]  # each loop closes on its first point
    a, b = np.arange(n), nxt
    nonzero = np.any(uv[a] != uv[b], axis=1)
    a, b = a[nonzero], b[nonzero]
    patch = c["loop_patch"][loop_of[a]]
    # each patch in its own x range: the sweep never pairs two patches
    lo = np.full((n_patches, 2), np.inf)
    hi = np.full((n_patches, 2), -np.inf)
    np.minimum.at(lo, patch, np.minimum(uv[a], uv[b]))
    np.maximum.at(hi, patch, np.maximum(uv[a], uv[b]))
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    ua = (uv[a] - lo[patch]) / span[patch]
    ub = (uv[b] - lo[patch]) / span[patch]
    x0 = np.minimum(ua[:, 0], ub[:, 0]) + 2.0 * patch
    x1 = np.maximum(ua[:, 0], ub[:, 0]) + 2.0 * patch
    order = np.argsort(x0, kind="stable")
    xs = x0[order]
    end = np.searchsorted(xs, x1[order], side="right")
    cnt = np.maximum(end - np.arange(len(order)) - 1, 0)
    i = np.repeat(np.arange(len(order)), cnt)
    j = i + 1 + np.arange(len(i)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    s, t = order[i], order[j]
    y0 = np.minimum(uv[a, 1], uv[b, 1])
    y1 = np.maximum(uv[a, 1], uv[b, 1])
    m = (y0[s] <= y1[t]) & (y0[t] <= y1[s])
    # segments that share a loop point (neighbours) or an equal UV end meet legitimately
    ea, eb, fa, fb = a[s], b[s], a[t], b[t]
    shared = (ea == fa) | (ea == fb) | (eb == fa) | (eb == fb)
    m &= ~shared
    s, t = s[m], t[m]
    if len(s) == 0:
        return bad
    p, r = uv[a[s]], uv[b[s]] - uv[a[s]]
    q, w = uv[a[t]], uv[b[t]] - uv[a[t]]
    same_end = np.zeros(len(s), bool)
    for x in (uv[a[s]], uv[b[s]]):
        for y in (uv[a[t]], uv[b[t]]):
            same_end |= np.all(x == y, axis=1)

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    o1, o2 = cross(r, q - p), cross(r, q + w - p)
    o3, o4 = cross(w, p - q), cross(w, p + r - q)
    hit = (np.sign(o1) * np.sign(o2) <= 0) & (np.sign(o3) * np.sign(o4) <= 0)
    col = (o1 == 0) & (o2 == 0)
    if col.any():
        rr = np.einsum("ij,ij->i", r, r)
        t0 = np.einsum("ij,ij->i", q - p, r) / rr
        t1 = np.einsum("ij,ij->i", q + w - p, r) / rr
        hit = np.where(col, (np.maximum(t0, t1) >= 0) & (np.minimum(t0, t1) <= 1), hit)
    hit &= ~(same_end & ~col)
    bad[patch[s[hit]]] = True
    return bad


def doubled_patches(c: dict, groups: dict, n_patches: int) -> np.ndarray:
    """(P,) bool: the patch's drawn loops run along a 3D segment that more
    loops run along than any seam there has sides (more than 2 on a closed
    solid): welded, that segment would have more than two triangles. A
    mixed cut makes them where one side's seam lost its points and its
    neighbour's did not (wheel rim, errors in [1e-2, 1e-1] x size: 2-8 such
    edges per cut). Loops with fewer than 3 distinct 3D points draw nothing
    (every triangle on them is degenerate or a fold) and do not count,
    except a hole down to 2 points in a patch that is still drawn: it is a
    slit, and the patch's triangles run its segment on both sides (wheel rim
    read with exactly mapped pcurves, branch issue12-fast-read, errors in
    [1e-2, 1e-1] x size, seed 105: plane 15's hole [86, 86, 25, 25] and both
    halves of its wall on segment 25-86, four triangles)."""
    off, root = c["loop_offsets"], c["root"]
    bad = np.zeros(n_patches, bool)
    n = len(root)
    if n < 2:
        return bad
    lens = np.diff(off)
    loop_of = np.repeat(np.arange(len(lens)), lens)
    nxt = np.arange(1, n + 1)
    nxt[off[1:] - 1] = off[:-1]
    N = int(root.max()) + 1
    pair = np.unique(loop_of.astype(np.int64) * N + root)
    distinct = np.bincount(pair // N, minlength=len(lens))
    a, b = root, root[nxt]
    outer = c["loop_outer"]
    outer_distinct = np.full(n_patches, 3)  # a patch without an outer loop: its holes bound what is drawn
    outer_distinct[c["loop_patch"][outer]] = distinct[outer]
    slit = ~outer & (distinct == 2) & (outer_distinct[c["loop_patch"]] >= 3)
    drawn = ((distinct >= 3) | slit)[loop_of] & (a != b)
    key = np.minimum(a, b).astype(np.int64) * N + np.maximum(a, b)
    key, idx = key[drawn], np.flatnonzero(drawn)
    if not len(key):
        return bad
    inc = groups["incidences"]
    sides = np.bincount(inc["chain"], minlength=int(inc["chain"].max()) + 1)[inc["chain"][c["incidence"][idx]]]
    u, k = np.unique(key, return_inverse=True)
    k = k.ravel()
    count = np.bincount(k, minlength=len(u))
    allowed = np.maximum(np.maximum.reduceat(sides[np.argsort(k, kind="stable")],
                                             np.r_[0, np.cumsum(count)[:-1]]), 2)
    over = count > allowed
    bad[c["loop_patch"][loop_of[idx[over[k]]]]] = True
    return bad
