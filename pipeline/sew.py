"""Stage 3, sew: the edge polylines of all patches joined into one non-manifold graph.

Graph vertices (3D), seam edges ("chains": polylines between two graph
vertices, stored once) and, for every seam edge, its incidences: the
(patch, loop, direction) that use it, each with the UV polyline on its patch
at the chain's own points. Loops become ordered lists of incidences.
Layout: ``schemas/nmcompile.sew-1.0.json``.

Example::

    from nmcompile.sew import sew, SewOptions
    s = sew(polyline_groups, SewOptions(sew_tol="1e-5x"))
    s["report"]                       # seam/free/manifold/non-manifold counts
    s["chains"]["point"][s["chains"]["point_offsets"][0]:s["chains"]["point_offsets"][1]]

Algorithm
---------
1. CAD adjacency first: an edge used by two or more uses (or a seam, or a
   pole edge) is one chain, its polyline shared as it is; its uses are the
   incidences (UV polylines from the polyline stage, same vertices).
2. Edges with a single use ("free" in the file: IGES soups, one-face-per-shell
   STEP) are sewn geometrically within ``sew_tol``:
   a. their end vertices are clustered (every pair closer than sew_tol is
      joined, union-find, cluster position = mean);
   b. T-junctions: where a cluster lies within sew_tol of the interior of a
      free polyline (not one of its own ends) the polyline is split there
      (a point is inserted at the projection, its UV linearly interpolated);
   c. the pieces between clusters are grouped by their (unordered) end
      clusters and matched when each lies within sew_tol + 2 chord_tol of the
      other (both directions, point to polyline);
   d. matched pieces become one chain: the piece with most points gives the
      shared 3D points, every other side gets UV at those points by projecting
      them onto its own polyline (monotone along it) and interpolating its UV.
      The distance between the two sides is recorded per incidence
      (``incidences/gap_mm``) and in ``max_gap_closed_mm`` (it includes the
      two samplings' chord difference, up to 2 chord_tol, besides the gap in
      the file).

Chain endpoints are graph vertices with the cluster (or CAD vertex) position;
the polyline's own end points are replaced by them, so every chain meeting at
a vertex shares its position exactly.

Contributor notes
-----------------
* Cluster position: the mean (moves each side by at most half the gap) was
  chosen over "lowest id wins" (moves one side by the whole gap); both are
  deterministic.
* Merging the two sides' vertices into a union would keep both samplings but
  doubles the points for nothing: both are within chord_tol of the same curve.
* Default sew_tol 1e-5x: with it, free / manifold / non-manifold counts
  equal OCCT's BRepBuilderAPI_Sewing (non-manifold mode, same tolerance) on
  propeller_shaft (0/48/0), race_car_nose (23/316/3), sunglasses_lens
  (6/15/0) and the sample surface_soup (43/8/0). The bearing soup (metres
  declared as mm, bbox 0.16) needs 1e-5 mm (25/450/0 both); at the default
  1.6e-6 mm ours leaves 29/452/2 where OCCT finds 25/451/1 (OCCT also widens
  by the vertex tolerances, up to 2e-3 there).
* ``mode="topology"`` skips step 2 (free edges stay free); ``"geometric"`` sews
  every non-degenerate edge geometrically, ignoring the file's adjacency.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from .options import StageOptions, option
from .scale import resolve_length
from .stage import Stage, StageData

__all__ = ["SewOptions", "sew", "summary"]

MODES = ("auto", "topology", "geometric")


@dataclass(frozen=True)
class SewOptions(StageOptions):
    """Options of the sew stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "sew"
    sew_tol: str = option("1e-5x", "Modelling tolerance for geometric sewing: mm, or a multiple of the model's "
                          "extent (default 1e-5x: 0.015 mm on a 1.5 m car nose).", kind="length")
    mode: str = option("auto", "auto: CAD adjacency, then geometric sewing of the remaining free edges; "
                       "topology: adjacency only; geometric: geometry only.", choices=MODES)


class _UF:
    """Union-find whose representative is the smallest member (deterministic)."""

    def __init__(self, n):
        self.p = np.arange(n)

    def find(self, a):
        p = self.p
        r = a
        while p[r] != r:
            r = p[r]
        while p[a] != r:
            p[a], a = r, p[a]
        return r

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            lo, hi = min(ra, rb), max(ra, rb)
            self.p[hi] = lo

    def roots(self):
        return np.array([self.find(i) for i in range(len(self.p))], dtype=np.int64)


def _point_seg(X, A, B):
    """Distance of X (n,3) to segments A,B (n,3) and the fraction along them."""
    d = B - A
    dd = np.einsum("ij,ij->i", d, d)
    t = np.clip(np.einsum("ij,ij->i", X - A, d) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    return np.linalg.norm(X - (A + t[:, None] * d), axis=1), t


def _to_polyline(X, P):
    """For points X (n,3) and polyline P (m,3): distance, segment index, fraction."""
    m = len(P) - 1
    if m < 1:
        return np.linalg.norm(X - P[0], axis=1), np.zeros(len(X), int), np.zeros(len(X))
    n = len(X)
    A = np.repeat(P[:-1][None], n, 0).reshape(-1, 3)
    B = np.repeat(P[1:][None], n, 0).reshape(-1, 3)
    d, t = _point_seg(np.repeat(X, m, 0), A, B)
    d = d.reshape(n, m)
    k = d.argmin(1)
    return d[np.arange(n), k], k, t.reshape(n, m)[np.arange(n), k]


def sew(groups: dict, options: SewOptions, extent_mm: float) -> tuple[dict, dict]:
    """Polyline-artifact groups -> (sew-artifact groups, sewing report); see the module docstring.

    ``extent_mm`` (the read stage's measure of the model) scales a relative ``sew_tol``.
    """
    options.validate()
    tol = resolve_length(options.sew_tol, extent_mm, "sew", "sew_tol")
    chord = float(groups["info"]["chord_tol_mm"][0])
    e, u, lp = groups["edges"], groups["uses"], groups["loops"]
    E, U = len(e["vertices"]), len(u["edge"])
    eoff, uoff = e["point_offsets"], u["uv_offsets"]
    vpos = groups["vertices"]["position"]
    V = len(vpos)
    degen = e["degenerate"].astype(bool)
    uses_per_edge = np.bincount(u["edge"], minlength=E)
    if options.mode == "topology":
        free = np.zeros(E, bool)
    elif options.mode == "geometric":
        free = (uses_per_edge >= 1) & ~degen & (e["seam"] == 0)
    else:
        free = (uses_per_edge == 1) & ~degen
    edge_uses = [[] for _ in range(E)]
    for j in range(U):
        edge_uses[int(u["edge"][j])].append(j)

    # ---- vertex clusters (only vertices of free edges move)
    uf = _UF(V)
    fv = np.unique(e["vertices"][free]) if free.any() else np.zeros(0, np.int64)
    max_gap = 0.0
    if len(fv) > 1:
        pairs = cKDTree(vpos[fv]).query_pairs(tol, output_type="ndarray")
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        for a, b in pairs:
            uf.union(int(fv[a]), int(fv[b]))
        if len(pairs):
            max_gap = float(np.linalg.norm(vpos[fv[pairs[:, 0]]] - vpos[fv[pairs[:, 1]]], axis=1).max())
    root = uf.roots()
    used_v = np.zeros(V, bool)
    used_v[e["vertices"][uses_per_edge > 0].ravel()] = True
    croots = np.unique(root[used_v])
    gid = -np.ones(V, np.int64)
    gid[croots] = np.arange(len(croots))
    vgid = gid[root]  # graph vertex of each read vertex
    G = len(croots)
    gpos = np.zeros((G, 3))
    cnt = np.zeros(G)
    ok = used_v
    np.add.at(gpos, vgid[ok], vpos[ok])
    np.add.at(cnt, vgid[ok], 1)
    gpos /= np.maximum(cnt, 1)[:, None]

    # ---- T-junction splits of free polylines
    splits = [[] for _ in range(E)]  # (segment k, fraction, graph vertex)
    free_ids = np.nonzero(free)[0]
    if len(free_ids):
        fg = np.unique(vgid[e["vertices"][free_ids].ravel()])
        tree = cKDTree(gpos[fg])
        seg_e = np.concatenate([np.full(eoff[i + 1] - eoff[i] - 1, i) for i in free_ids])
        seg_k = np.concatenate([np.arange(eoff[i + 1] - eoff[i] - 1) for i in free_ids])
        A = e["points"][eoff[seg_e] + seg_k]
        B = e["points"][eoff[seg_e] + seg_k + 1]
        mid = 0.5 * (A + B)
        rad = 0.5 * np.linalg.norm(B - A, axis=1) + tol
        cand = tree.query_ball_point(mid, rad)
        ci = np.array([s for s, c in enumerate(cand) for _ in c], np.int64)
        cv = np.array([x for c in cand for x in sorted(c)], np.int64)
        if len(ci):
            gv = fg[cv]
            d, t = _point_seg(gpos[gv], A[ci], B[ci])
            own = vgid[e["vertices"][seg_e[ci]]]
            keep = (d <= tol) & (gv != own[:, 0]) & (gv != own[:, 1])
            ci, gv, d, t = ci[keep], gv[keep], d[keep], t[keep]
            # one split per (edge, vertex): the closest segment
            order = np.lexsort((t, seg_k[ci], d, gv, seg_e[ci]))
            ci, gv, t = ci[order], gv[order], t[order]
            first = np.ones(len(ci), bool)
            first[1:] = (seg_e[ci][1:] != seg_e[ci][:-1]) | (gv[1:] != gv[:-1])
            for s, g_, tt in zip(ci[first], gv[first], t[first]):
                splits[int(seg_e[s])].append((int(seg_k[s]), float(tt), int(g_)))
                max_gap = max(max_gap, float(_point_seg(gpos[g_][None], A[s][None], B[s][None])[0][0]))

    # ---- pieces of free edges: (edge, point array, t-param array, end graph vertices, uv per use)
    pieces = []  # dicts
    edge_pieces = [[] for _ in range(E)]
    for i in free_ids:
        P = e["points"][eoff[i]:eoff[i + 1]]
        j = edge_uses[i]
        UVs = [u["uv"][uoff[jj]:uoff[jj + 1]] for jj in j]
        # positions along the polyline as "k + fraction"
        sp = sorted(splits[i], key=lambda x: (x[0] + x[1], x[2]))
        s_pos = [0.0] + [k + f for k, f, _ in sp] + [float(len(P) - 1)]
        s_g = [int(vgid[e["vertices"][i, 0]])] + [g_ for _, _, g_ in sp] + [int(vgid[e["vertices"][i, 1]])]
        for a in range(len(s_pos) - 1):
            p0, p1 = s_pos[a], s_pos[a + 1]
            if p1 - p0 <= 1e-12 and a not in (0, len(s_pos) - 2):
                continue
            inner = np.arange(int(np.floor(p0)) + 1, int(np.ceil(p1)))
            inner = inner[(inner > p0 + 1e-9) & (inner < p1 - 1e-9)]
            pos = np.concatenate([[p0], inner.astype(float), [p1]])
            kk = np.minimum(np.floor(pos).astype(int), len(P) - 2)
            ff = pos - kk
            X = P[kk] * (1 - ff)[:, None] + P[kk + 1] * ff[:, None]
            uvs = [q[kk] * (1 - ff)[:, None] + q[kk + 1] * ff[:, None] for q in UVs]
            pid = len(pieces)
            pieces.append(dict(edge=int(i), X=X, g0=s_g[a], g1=s_g[a + 1], uvs=uvs, uses=j))
            edge_pieces[i].append(pid)

    # ---- match pieces with the same end vertices
    NPc = len(pieces)
    puf = _UF(NPc)
    gaps = np.zeros(NPc)
    groups_by_key: dict[tuple, list] = {}
    for pid, pc in enumerate(pieces):
        key = (min(pc["g0"], pc["g1"]), max(pc["g0"], pc["g1"]))
        groups_by_key.setdefault(key, []).append(pid)
    match_tol = tol + 2 * chord
    for key in sorted(groups_by_key):
        ids = groups_by_key[key]
        for ai in range(len(ids)):
            for bi in range(ai + 1, len(ids)):
                a, b = pieces[ids[ai]], pieces[ids[bi]]
                da = _to_polyline(a["X"], b["X"])[0].max()
                db = _to_polyline(b["X"], a["X"])[0].max()
                if max(da, db) <= match_tol:
                    puf.union(ids[ai], ids[bi])
    proot = puf.roots() if NPc else np.zeros(0, np.int64)

    # ---- chains
    ch_pts, ch_edge, ch_degen = [], [], []
    interior = []  # positions of interior points
    n_interior = 0
    inc = []  # (chain, patch, loop, reversed, uv, gap, use)
    use_incs = [[] for _ in range(U)]  # incidences of a use, in the use's edge order

    def add_chain(g0, g1, Xin, edge_id, dg):
        nonlocal n_interior
        k = len(Xin)
        ids = np.concatenate([[g0], G + n_interior + np.arange(k), [g1]]).astype(np.int64)
        interior.append(Xin)
        n_interior += k
        ch_pts.append(ids)
        ch_edge.append(edge_id)
        ch_degen.append(dg)
        return len(ch_pts) - 1

    for i in range(E):
        if uses_per_edge[i] == 0 or free[i]:
            continue
        P = e["points"][eoff[i]:eoff[i + 1]]
        g0, g1 = int(vgid[e["vertices"][i, 0]]), int(vgid[e["vertices"][i, 1]])
        c = add_chain(g0, g1, P[1:-1] if not degen[i] else P[:0], i, bool(degen[i]))
        for j in edge_uses[i]:
            uv = u["uv"][uoff[j]:uoff[j + 1]]
            if degen[i]:
                uv = uv[[0, -1]]
            inc.append((c, int(u["patch"][j]), int(u["loop"][j]), int(u["reversed"][j]), uv, 0.0))
            use_incs[j].append(len(inc) - 1)

    rep_chain = {}
    members: dict[int, list] = {}
    for pid in range(NPc):
        members.setdefault(int(proot[pid]), []).append(pid)
    piece_inc = {}
    for r in sorted(members):
        ids = members[r]
        rep = max(ids, key=lambda q: (len(pieces[q]["X"]), -q))
        R = pieces[rep]
        c = add_chain(R["g0"], R["g1"], R["X"][1:-1], R["edge"], False)
        rep_chain[r] = c
        Xr = R["X"]
        for q in ids:
            pc = pieces[q]
            if q == rep:
                uvs, same, gap = pc["uvs"], True, 0.0
            else:
                same = (pc["g0"], pc["g1"]) == (R["g0"], R["g1"]) if R["g0"] != R["g1"] else True
                Y = pc["X"] if same else pc["X"][::-1]
                if R["g0"] == R["g1"]:  # closed: orient by the first interior point
                    d1 = _to_polyline(Xr[1:2], Y)[0] if len(Xr) > 2 else 0
                    d2 = _to_polyline(Xr[1:2], Y[::-1])[0] if len(Xr) > 2 else 0
                    if np.all(d2 < d1):
                        same, Y = False, Y[::-1]
                d, k, f = _to_polyline(Xr, Y)
                s = np.maximum.accumulate(k + f)
                s[0], s[-1] = 0.0, len(Y) - 1.0
                kk = np.minimum(np.floor(s).astype(int), len(Y) - 2)
                ff = s - kk
                uvs = []
                for q_uv in pc["uvs"]:
                    Q = q_uv if same else q_uv[::-1]
                    uvs.append(Q[kk] * (1 - ff)[:, None] + Q[kk + 1] * ff[:, None])
                gap = float(max(d.max(), _to_polyline(Y, Xr)[0].max()))
            gaps[q] = gap
            max_gap = max(max_gap, gap) if q != rep else max_gap
            for jj, uvq in zip(pc["uses"], uvs):
                rev = int(u["reversed"][jj]) ^ (0 if same else 1)
                inc.append((c, int(u["patch"][jj]), int(u["loop"][jj]), rev, uvq, gap))
                piece_inc[(q, jj)] = len(inc) - 1
    for i in free_ids:
        for jj in edge_uses[i]:
            use_incs[jj] = [piece_inc[(q, jj)] for q in edge_pieces[i]]

    # ---- loops: incidences in loop order
    L = len(lp["patch"])
    loop_inc = []
    for l in range(L):
        seq = []
        for j in range(lp["use_offsets"][l], lp["use_offsets"][l + 1]):
            ii = use_incs[j]
            seq.extend(ii[::-1] if u["reversed"][j] else ii)
        loop_inc.append(seq)

    C = len(ch_pts)
    c_off = np.zeros(C + 1, np.int64)
    np.cumsum([len(x) for x in ch_pts], out=c_off[1:])
    points = np.concatenate([gpos] + [x for x in interior if len(x)]) if (G or n_interior) else np.zeros((0, 3))
    inc_chain = np.array([x[0] for x in inc], np.int32)
    i_off = np.zeros(len(inc) + 1, np.int64)
    np.cumsum([len(x[4]) for x in inc], out=i_off[1:])
    inc_uv = np.concatenate([x[4] for x in inc]) if inc else np.zeros((0, 2))
    l_off = np.zeros(L + 1, np.int64)
    np.cumsum([len(x) for x in loop_inc], out=l_off[1:])
    n_inc = np.bincount(inc_chain, minlength=C)
    ch_degen = np.array(ch_degen, bool)
    real = ~ch_degen
    report = dict(
        seam_edges=int(real.sum()),
        free_edges=int((real & (n_inc == 1)).sum()),
        manifold_edges=int((real & (n_inc == 2)).sum()),
        nonmanifold_edges=int((real & (n_inc > 2)).sum()),
        degenerate_edges=int(ch_degen.sum()),
        graph_vertices=int(G),
        max_gap_closed_mm=float(max_gap),
        sew_tol_mm=float(tol),
        sewn_geometrically=int(len(free_ids)),
        t_junction_splits=int(sum(len(s) for s in splits)),
    )
    pa = groups["patches"]
    return {
        "patches": dict(face_id=pa["face_id"], instance=pa["instance"], reversed=pa["reversed"],
                        domain=pa["domain"], loop_offsets=pa["loop_offsets"]),
        "loops": dict(patch=lp["patch"], outer=lp["outer"],
                      incidence=np.array([x for s in loop_inc for x in s], np.int32), incidence_offsets=l_off),
        "points": dict(position=points, graph_vertex=(np.arange(len(points)) < G).astype(np.uint8)),
        "chains": dict(point=np.concatenate(ch_pts) if ch_pts else np.zeros(0, np.int64), point_offsets=c_off,
                       edge=np.array(ch_edge, np.int32), degenerate=ch_degen.astype(np.uint8),
                       incidences=n_inc.astype(np.int32)),
        "incidences": dict(chain=inc_chain, patch=np.array([x[1] for x in inc], np.int32),
                           loop=np.array([x[2] for x in inc], np.int32),
                           reversed=np.array([x[3] for x in inc], np.uint8), uv=inc_uv, uv_offsets=i_off,
                           gap_mm=np.array([x[5] for x in inc], np.float64)),
        "info": dict(chord_tol_mm=groups["info"]["chord_tol_mm"], sew_tol_mm=np.array([tol])),
    }, report


def summary(groups: dict, attrs: dict) -> dict:
    """The sewing report, for ``nmcompile info``."""
    rep = {k: attrs[k] for k in ("seam_edges", "free_edges", "manifold_edges", "nonmanifold_edges",
                                 "degenerate_edges", "graph_vertices", "max_gap_closed_mm", "sew_tol_mm")
           if k in attrs}
    rep["points"] = int(len(groups["points"]["position"]))
    rep["patches"] = int(len(groups["patches"]["face_id"]))
    return rep


# --------------------------------------------------------------------------
# the stage

REPORT_KEYS = ("seam_edges", "free_edges", "manifold_edges", "nonmanifold_edges", "degenerate_edges",
               "graph_vertices", "max_gap_closed_mm", "sew_tol_mm", "sewn_geometrically", "t_junction_splits")


def run(inputs: dict, options: SewOptions, ctx=None) -> StageData:
    """Sew the polyline stage's result; the attrs carry the sewing report."""
    pl = inputs["polyline"]
    groups, report = sew(pl.groups, options, pl.attrs["extent_mm"])
    attrs = dict(report, source_file=pl.attrs.get("source_file", ""), bbox_mm=pl.attrs["bbox_mm"],
                 extent_mm=pl.attrs["extent_mm"], chord_tol_mm=float(pl.attrs["chord_tol_mm"]))
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    """The sewing report and the chord tolerance it sewed at."""
    return {k: data.attrs[k] for k in sorted(REPORT_KEYS + ("chord_tol_mm",))}


STAGE = Stage(name="sew", schema="nmcompile.sew", inputs=("polyline",), options=SewOptions, run=run, stats=stats,
              help="Join the polylines of adjacent patches into one non-manifold graph.")
