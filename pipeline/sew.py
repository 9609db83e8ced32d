"""Stage 3, sew: the edge polylines of all patches joined into one non-manifold graph.

Graph vertices (3D), seam edges ("chains": polylines between two graph
vertices, stored once) and, for every seam edge, its incidences: the
(patch, loop, direction) that use it, each with the UV polyline on its patch
at the chain's own points. Loops become ordered lists of incidences.
Layout: ``schemas/nmcompile.sew-1.3.json``.

Example::

    from nmcompile.sew import sew, SewOptions
    s, report = sew(polyline_groups, SewOptions(sew_tol="1e-5x"), extent_mm)
    report["free_edges"], report["manifold_edges"]   # seam/free/manifold/non-manifold counts
    s["chains"]["point"][s["chains"]["point_offsets"][0]:s["chains"]["point_offsets"][1]]

Algorithm
---------
``sew`` is a sequence of steps (functions of this module, each testable alone):

1. CAD adjacency first: an edge used by two or more uses (or a seam, or a
   pole edge) is one chain, its polyline shared as it is; its uses are the
   incidences (UV polylines from the polyline stage, same vertices)
   (:func:`cad_chains`; :func:`edges_to_sew` picks the edges left to step 2).
2. Edges with a single use ("free" in the file: IGES soups, one-face-per-shell
   STEP) are sewn geometrically within ``sew_tol`` (default ``"auto"``: from
   the model, :func:`sewing_tolerance`; reported as ``sew_tol_mm`` and
   ``sew_tol_source``):
   a. their end vertices are clustered (every pair closer than sew_tol is
      joined, union-find, cluster position = mean); a vertex also stands for
      its edges' curve ends, which can lie up to the vertex's tolerance from
      it (:func:`cluster_vertices`);
   b. T-junctions: where a cluster lies within sew_tol + the polyline's own
      bound (``edges/bound``: the vertex is on its exact curve, the polyline
      up to that far from it) of the interior of a free polyline (not one of
      its own ends, and farther than sew_tol from both of its ends) the
      polyline is split there (a point is inserted at the projection, its UV
      linearly interpolated) (:func:`t_junctions`, :func:`split_pieces`);
   c. the pieces between clusters are grouped by their (unordered) end
      clusters; candidates lie within sew_tol + both polylines' bounds of each
      other (both directions, point to polyline); the closest candidate pairs
      are sewn first, each piece once, and a piece left over joins a seam
      only if it is a candidate of every side already there (a real
      non-manifold edge) (:func:`match_pieces`);
   d. matched pieces become one chain: the piece with most points gives the
      shared 3D points, every other side gets UV at those points by projecting
      them onto its own polyline (monotone along it) and interpolating its UV
      (:func:`sewn_chains`, :func:`side_on`).
      The distance between the two sides is recorded per incidence
      (``incidences/gap_mm``) and in ``max_gap_closed_mm`` (it includes the
      two samplings' chord difference, up to 2 chord_tol, besides the gap in
      the file).
3. Loops become their incidences in loop order (:func:`loop_incidences`); the
   artifact's arrays and the report are assembled from the built
   :class:`Graph` (:func:`sew_groups`, :func:`sew_report`).
4. Orientation (:func:`orient_patches`, recorded by :func:`apply_orientation`):
   soups and one-face-per-shell files come with each face oriented on its
   own. Seen from its outward side a patch lies to the left of its loops
   (outer loops CCW in UV, ``patches/reversed``: outward is -(Su x Sv)), so
   two patches on a manifold seam (a non-degenerate chain with exactly two
   incidences) agree when they run it in opposite directions
   (:func:`seam_signs`; 0 disagreements on every CAD solid of the dev set).
   Over the manifold seams each connected component gets one orientation,
   propagated along a spanning tree from its lowest patch (the flips are
   the XOR along the tree path), then inverted as a whole if that keeps
   more patches as the file has them (a tie keeps the lowest patch's).
   Patches on a seam the tree cannot satisfy (a non-orientable cycle), on
   a non-manifold seam, or with a periodic seam that runs one way twice
   are ``ambiguous``. A closed component (no free or non-manifold seam,
   nothing ambiguous) with any geometrically sewn or disagreeing seam is
   turned outward: its signed volume (:func:`cone_volumes`, by Green's
   theorem over the UV loops, needs the read artifact's surfaces) must be
   positive; a component whose seams all come from the file's adjacency
   and agree is the file's own shell and keeps its orientation (closed
   solids: 0 flips). ``patches/reversed`` then holds the corrected
   orientation, ``patches/flipped`` what changed and ``patches/two_sided``
   the patches whose back can be seen: ambiguous ones, those of open
   components and of closed ones whose volume is too small to tell
   (below :data:`VOLUME_REL_MIN` of the cones' absolute sum).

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
* Measured against OCCT's BRepBuilderAPI_Sewing (tests/test_sew_occt.py),
  free/manifold/non-manifold edges, OCCT in non-manifold mode (its
  manifold-mode free count in brackets), default chord_tol 1e-4x:

  ============== ======== ============== ============= ============
  soup           sew_tol  OCCT           ours before   ours now
  ============== ======== ============== ============= ============
  bearing        1e-5x    25/451/1 (25)  29/452/2      25/450/0
  bearing        1e-4x    25/450/0 (25)  25/450/0      25/450/0
  bearing        auto     25/450/0 (25)  25/451/0      25/451/0
  propeller      1e-5x    0/48/0 (0)     0/48/0        0/48/0
  propeller      auto     0/48/0 (0)     0/48/0        0/48/0
  propeller      1e-3x    0/48/0 (0)     0/38/5        0/48/0
  race_car_nose  1e-5x    23/316/3 (26)  23/316/3      20/320/3
  race_car_nose  1e-4x    28/310/8 (23)  21/308/9      21/320/3
  race_car_nose  1e-3x    47/288/22 (23) 20/256/25     20/321/4
  surface_soup   all      43/8/0 (43)    43/8/0        43/8/0
  ============== ======== ============== ============= ============

  (auto: bearing 1.6e-4 mm = 1e-3x, from its vertices' tolerances, capped;
  propeller 0.032 mm from its vertices' tolerances (IGES resolution
  0.0186 mm); race car and soup 1e-5x, their files declaring 1e-6 mm and
  1.7e-6 mm.) What made ours worse: (1) vertices clustered by the file's
  vertex positions only, while on the bearing 20 of 1,882 curve ends lie
  beyond 1e-5x from their vertex (OCCT treats vertices as balls of their
  tolerance); (2) every candidate pair within tol + 2 chord_tol was united,
  so at large tolerances two distinct curves near a third made one spurious
  non-manifold seam (the propeller's 5 at 1e-3x); (3) T-junctions were
  looked for within sew_tol of the polyline, which is up to chord_tol away
  from the curve the vertex lies on (a held-out impeller at 0.01 mm has
  chord_tol ~0.03 mm); (4) a T-junction split near a polyline's end cut a
  sliver piece (4 non-manifold seams of zero-length pieces on the race car
  once (3) was fixed).
* ``sew_tol="auto"``: the held-out 277-surface impeller kept 2,267 free edges
  at the former default 1e-5x, while OCCT at 0.01 mm leaves 33: soups need
  the model's own tolerance. Files' declarations alone are unreliable (1e-6
  mm on race_car_nose, 1.7e-6 mm on files OCCT wrote); OCCT's IGES healing
  raises vertex tolerances to the gaps it closed, hence the 90th percentile
  of the free edges' vertex tolerances; 1e-5x stays the floor and 1e-3x caps
  it. The file's declared tolerance is the read artifact's
  ``model_tolerance_mm`` (the stage's second input).
* ``mode="topology"`` skips step 2 (free edges stay free); ``"geometric"`` sews
  every non-degenerate edge but seams geometrically, ignoring the file's adjacency.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components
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
    sew_tol: str = option("auto", "Modelling tolerance for geometric sewing: auto (from the model: the file's "
                          "declared tolerance, its vertices' tolerances, at least 1e-5x and at most 1e-3x of its "
                          "extent), mm, or a multiple of the model's extent like 1e-5x.", kind="length")
    mode: str = option("auto", "auto: CAD adjacency, then geometric sewing of the remaining free edges; "
                       "topology: adjacency only; geometric: geometry only.", choices=MODES)

    def validate(self) -> None:
        # "auto" is the one sew_tol that is not a length: check the rest as usual
        StageOptions.validate(self if not _is_auto(self.sew_tol) else dataclasses.replace(self, sew_tol="1x"))


def _is_auto(value) -> bool:
    return isinstance(value, str) and value.strip().lower() == "auto"


# sew_tol="auto": the largest of what the model says about itself, within [AUTO_MIN, AUTO_MAX] x extent
AUTO_MIN, AUTO_MAX, AUTO_VERTEX_QUANTILE = 1e-5, 1e-3, 90.0


def sewing_tolerance(value, extent_mm: float, model_tolerance_mm: float, vertex_tol) -> tuple[float, str]:
    """(sew_tol in mm, where it came from) for the option value ``value``.

    A number or ``"Nx"`` is the tolerance (``"option"``). ``"auto"`` takes the
    largest of: the file's declared modelling tolerance (read attribute
    ``model_tolerance_mm``: IGES resolution, STEP uncertainty), the
    ``AUTO_VERTEX_QUANTILE`` percentile of the tolerances of the vertices
    of the edges to sew (OCCT's healing raises them to the gaps it closed
    inside each face; the read stage to the measured pcurve deviations),
    and ``AUTO_MIN`` x extent; then at most ``AUTO_MAX`` x extent.
    """
    if not _is_auto(value):
        return resolve_length(value, extent_mm, "sew", "sew_tol"), "option"
    vt = np.asarray(vertex_tol, np.float64)
    cands = [(AUTO_MIN * extent_mm, f"{AUTO_MIN:g}x extent (the least auto takes)"),
             (float(model_tolerance_mm or 0.0), "the file's declared tolerance"),
             (float(np.percentile(vt, AUTO_VERTEX_QUANTILE)) if len(vt) else 0.0,
              f"the {AUTO_VERTEX_QUANTILE:g}th percentile of the free edges' vertex tolerances")]
    tol, why = max(cands, key=lambda c: c[0])
    if tol > AUTO_MAX * extent_mm:
        tol, why = AUTO_MAX * extent_mm, f"{why}, capped at {AUTO_MAX:g}x extent"
    return float(tol), f"auto: {why}"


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


@dataclass
class Clusters:
    """Graph vertices: ``vgid`` the graph vertex of each read vertex, ``gpos`` their positions."""

    vgid: np.ndarray  # (V,) int64, -1 for a vertex no used edge touches
    gpos: np.ndarray  # (G, 3)
    max_gap: float    # largest distance between two vertices joined


@dataclass
class Splits:
    """T-junction splits, sorted by edge then position along it: one point each,
    at fraction ``frac`` of segment ``seg`` of free edge ``edge``, on graph vertex ``vertex``."""

    edge: np.ndarray    # int64
    seg: np.ndarray     # int64
    frac: np.ndarray    # float64
    vertex: np.ndarray  # int64
    gap: np.ndarray     # float64: distance from the vertex to the polyline

    def __len__(self):
        return len(self.edge)

    def of_edge(self, i):
        """(positions as "segment + fraction", graph vertices) of edge i's splits, in order."""
        lo, hi = np.searchsorted(self.edge, [i, i + 1])
        return self.seg[lo:hi] + self.frac[lo:hi], self.vertex[lo:hi]


@dataclass
class Piece:
    """A free edge's polyline between two consecutive clusters/splits, with every use's UV on it."""

    edge: int
    X: np.ndarray     # (n, 3)
    g0: int           # graph vertex at X[0]
    g1: int           # graph vertex at X[-1]
    uvs: list         # (n, 2) per use, in ``uses`` order
    uses: list        # use ids of the edge


@dataclass
class Graph:
    """Chains and incidences as they are built (chain ends are graph vertices 0..G-1;
    interior points are numbered after them in the order chains are added)."""

    G: int
    point: list = field(default_factory=list)       # per chain: its point ids
    edge: list = field(default_factory=list)        # per chain: the polyline edge it comes from
    degenerate: list = field(default_factory=list)  # per chain
    interior: list = field(default_factory=list)    # per chain: its interior positions
    n_interior: int = 0
    inc: list = field(default_factory=list)         # (chain, patch, loop, reversed, uv, gap)

    def add_chain(self, g0, g1, Xin, edge_id, degenerate) -> int:
        """A chain from graph vertex g0 to g1 through the new interior points Xin; -> its id."""
        k = len(Xin)
        ids = np.concatenate([[g0], self.G + self.n_interior + np.arange(k), [g1]]).astype(np.int64)
        self.interior.append(Xin)
        self.n_interior += k
        self.point.append(ids)
        self.edge.append(edge_id)
        self.degenerate.append(degenerate)
        return len(self.point) - 1

    def add_incidence(self, chain, patch, loop, rev, uv, gap) -> int:
        """A side of ``chain`` on a patch's loop, with UV at the chain's points; -> its id."""
        self.inc.append((chain, patch, loop, rev, uv, gap))
        return len(self.inc) - 1


def edges_to_sew(mode: str, uses_per_edge, degenerate, seam) -> np.ndarray:
    """Which edges are sewn geometrically (bool per edge) in sewing ``mode``."""
    if mode == "topology":
        return np.zeros(len(uses_per_edge), bool)
    if mode == "geometric":
        return (uses_per_edge >= 1) & ~degenerate & (seam == 0)
    return (uses_per_edge == 1) & ~degenerate


def cluster_vertices(vpos, edge_vertices, free, used, tol, ends=None) -> Clusters:
    """Graph vertices: free-edge vertices closer than tol joined (union-find), each at its members' mean.

    ``ends`` (E, 2, 3), when given, are the edges' own end points (their
    polylines' first and last points, on the exact curves): a file's vertex
    can sit off the curve ends it joins by up to its tolerance (measured: up
    to 2.9e-5x extent on the bearing soup, 20 of 1,882 ends beyond 1e-5x),
    so two vertices are also joined when an end of an edge of one lies
    within tol of the other or of an end of an edge of the other (OCCT
    treats a vertex as the ball of its tolerance for the same reason).
    """
    V = len(vpos)
    uf = _UF(V)
    # only vertices of free edges move
    fv = np.unique(edge_vertices[free]) if free.any() else np.zeros(0, np.int64)
    max_gap = 0.0
    node_pos, node_v = vpos[fv], fv
    if ends is not None and free.any():
        fe = np.nonzero(free)[0]
        node_pos = np.concatenate([node_pos, ends[fe].reshape(-1, 3)])
        node_v = np.concatenate([node_v, edge_vertices[fe].reshape(-1)])
    if len(node_pos) > 1:
        pairs = cKDTree(node_pos).query_pairs(tol, output_type="ndarray")
        pairs = pairs[node_v[pairs[:, 0]] != node_v[pairs[:, 1]]]
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # union order fixed: deterministic roots
        for a, b in pairs:
            uf.union(int(node_v[a]), int(node_v[b]))
        if len(pairs):
            max_gap = float(np.linalg.norm(node_pos[pairs[:, 0]] - node_pos[pairs[:, 1]], axis=1).max())
    root = uf.roots()
    used_v = np.zeros(V, bool)
    used_v[edge_vertices[used].ravel()] = True
    croots = np.unique(root[used_v])
    gid = -np.ones(V, np.int64)
    gid[croots] = np.arange(len(croots))
    vgid = gid[root]
    G = len(croots)
    gpos = np.zeros((G, 3))
    cnt = np.zeros(G)
    np.add.at(gpos, vgid[used_v], vpos[used_v])
    np.add.at(cnt, vgid[used_v], 1)
    gpos /= np.maximum(cnt, 1)[:, None]
    return Clusters(vgid, gpos, max_gap)


def t_junctions(points, point_offsets, edge_vertices, free_ids, vgid, gpos, tol, bound=0.0) -> Splits:
    """Where a free edge's graph vertex lies within tol of another free edge's interior: split it there.

    The vertex lies on its own exact curve; the polyline it is compared with
    deviates from its curve by up to ``bound`` (per edge, or one number): a
    vertex within ``tol`` of the curve is within ``tol + bound`` of the
    polyline, which is what is tested.
    """
    none = Splits(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
    if not len(free_ids):
        return none
    eoff = point_offsets
    fg = np.unique(vgid[edge_vertices[free_ids].ravel()])
    tree = cKDTree(gpos[fg])
    seg_e = np.concatenate([np.full(eoff[i + 1] - eoff[i] - 1, i) for i in free_ids])
    seg_k = np.concatenate([np.arange(eoff[i + 1] - eoff[i] - 1) for i in free_ids])
    A = points[eoff[seg_e] + seg_k]
    B = points[eoff[seg_e] + seg_k + 1]
    # candidates: vertices in the ball around each segment, widened by tol
    reach = tol + np.broadcast_to(np.asarray(bound, np.float64), (len(point_offsets) - 1,))[seg_e]
    cand = tree.query_ball_point(0.5 * (A + B), 0.5 * np.linalg.norm(B - A, axis=1) + reach)
    ci = np.array([s for s, c in enumerate(cand) for _ in c], np.int64)
    cv = np.array([x for c in cand for x in sorted(c)], np.int64)
    if not len(ci):
        return none
    gv = fg[cv]
    d, t = _point_seg(gpos[gv], A[ci], B[ci])
    own = vgid[edge_vertices[seg_e[ci]]]
    keep = (d <= reach[ci]) & (gv != own[:, 0]) & (gv != own[:, 1])  # a polyline's own ends split nothing
    # a split lands inside: farther than tol from both ends of the polyline (a vertex that projects
    # onto an end is beyond it, or a vertex the clustering left apart: a piece there would be a sliver)
    X = A[ci] + t[:, None] * (B[ci] - A[ci])
    first, last = points[eoff[seg_e[ci]]], points[eoff[seg_e[ci] + 1] - 1]
    keep &= (np.linalg.norm(X - first, axis=1) > tol) & (np.linalg.norm(X - last, axis=1) > tol)
    ci, gv, d, t = ci[keep], gv[keep], d[keep], t[keep]
    # one split per (edge, vertex): the closest segment
    order = np.lexsort((t, seg_k[ci], d, gv, seg_e[ci]))
    ci, gv, d, t = ci[order], gv[order], d[order], t[order]
    first = np.ones(len(ci), bool)
    first[1:] = (seg_e[ci][1:] != seg_e[ci][:-1]) | (gv[1:] != gv[:-1])
    ci, gv, d, t = ci[first], gv[first], d[first], t[first]
    # along each edge by position, then vertex
    order = np.lexsort((gv, seg_k[ci] + t, seg_e[ci]))
    ci, gv, d, t = ci[order], gv[order], d[order], t[order]
    return Splits(seg_e[ci].astype(np.int64), seg_k[ci].astype(np.int64), t, gv, d)


def split_pieces(points, point_offsets, edge_vertices, free_ids, edge_uses, use_uv, uv_offsets, vgid,
                 splits: Splits) -> list[Piece]:
    """Free polylines cut at their ends and splits into pieces, UV of every use interpolated at the cuts."""
    pieces = []
    eoff, uoff = point_offsets, uv_offsets
    for i in free_ids:
        P = points[eoff[i]:eoff[i + 1]]
        j = edge_uses[i]
        UVs = [use_uv[uoff[jj]:uoff[jj + 1]] for jj in j]
        # positions along the polyline as "k + fraction"
        sp_pos, sp_g = splits.of_edge(i)
        s_pos = [0.0] + [float(x) for x in sp_pos] + [float(len(P) - 1)]
        s_g = [int(vgid[edge_vertices[i, 0]])] + [int(x) for x in sp_g] + [int(vgid[edge_vertices[i, 1]])]
        for a in range(len(s_pos) - 1):
            p0, p1 = s_pos[a], s_pos[a + 1]
            if p1 - p0 <= 1e-12 and a not in (0, len(s_pos) - 2):
                continue  # two splits at one place
            inner = np.arange(int(np.floor(p0)) + 1, int(np.ceil(p1)))
            inner = inner[(inner > p0 + 1e-9) & (inner < p1 - 1e-9)]
            pos = np.concatenate([[p0], inner.astype(float), [p1]])
            kk = np.minimum(np.floor(pos).astype(int), len(P) - 2)
            ff = pos - kk
            X = P[kk] * (1 - ff)[:, None] + P[kk + 1] * ff[:, None]
            uvs = [q[kk] * (1 - ff)[:, None] + q[kk + 1] * ff[:, None] for q in UVs]
            pieces.append(Piece(int(i), X, s_g[a], s_g[a + 1], uvs, j))
    return pieces


def piece_distance(a: Piece, b: Piece) -> float:
    """Two-sided distance of two pieces: the larger of each one's points to the other's polyline."""
    return float(max(_to_polyline(a.X, b.X)[0].max(), _to_polyline(b.X, a.X)[0].max()))


def match_pieces(pieces: list[Piece], tol: float, bound=0.0) -> np.ndarray:
    """Seam of each piece (lowest piece id of its group, int64).

    Candidates share their (unordered) end graph vertices and lie within
    ``tol + bound[a] + bound[b]`` of each other both ways (``bound``: each
    edge's polyline-to-curve bound, or one number; two polylines of curves
    ``tol`` apart are that far apart at most). Among candidates the closest
    pairs are sewn first, each piece once (like OCCT, which pairs every
    section with its best partner); a piece left over joins the seam whose
    every member is a candidate of it (a real non-manifold edge: three faces
    on one curve), the closest such seam. So two distinct curves that are
    both within tolerance of a third (a thin strip, a narrow slot) pair with
    their true partners instead of making one spurious non-manifold seam.
    """
    n = len(pieces)
    if not n:
        return np.zeros(0, np.int64)
    bnd = np.broadcast_to(np.asarray(bound, np.float64), (max(pc.edge for pc in pieces) + 1,))
    seam = np.arange(n, dtype=np.int64)
    by_ends: dict[tuple, list] = {}
    for pid, pc in enumerate(pieces):
        by_ends.setdefault((min(pc.g0, pc.g1), max(pc.g0, pc.g1)), []).append(pid)
    for key in sorted(by_ends):
        ids = by_ends[key]
        if len(ids) < 2:
            continue
        cand = {}
        for ai in range(len(ids)):
            for bi in range(ai + 1, len(ids)):
                a, b = ids[ai], ids[bi]
                d = piece_distance(pieces[a], pieces[b])
                if d <= tol + bnd[pieces[a].edge] + bnd[pieces[b].edge]:
                    cand[(a, b)] = d
        members: dict[int, list] = {}
        for (a, b), d in sorted(cand.items(), key=lambda kv: (kv[1], kv[0])):
            if a not in members and b not in members:
                members[a] = members[b] = [a, b]
        for c in ids:
            if c in members:
                continue
            best = None
            for m in {id(v): v for v in members.values()}.values():
                ds = [cand.get((min(c, x), max(c, x))) for x in m]
                if all(x is not None for x in ds) and (best is None or max(ds) < best[0]):
                    best = (max(ds), m)
            if best is not None:
                best[1].append(c)
                members[c] = best[1]
        for m in {id(v): v for v in members.values()}.values():
            seam[m] = min(m)
    return seam


def cad_chains(graph: Graph, e: dict, u: dict, free, uses_per_edge, edge_uses, vgid) -> list[list]:
    """One chain per edge the file's adjacency already shares (its polyline as is); -> incidences of each use."""
    eoff, uoff = e["point_offsets"], u["uv_offsets"]
    degen = e["degenerate"].astype(bool)
    use_incs = [[] for _ in range(len(u["edge"]))]  # incidences of a use, in the use's edge order
    for i in range(len(free)):
        if uses_per_edge[i] == 0 or free[i]:
            continue
        P = e["points"][eoff[i]:eoff[i + 1]]
        g0, g1 = int(vgid[e["vertices"][i, 0]]), int(vgid[e["vertices"][i, 1]])
        c = graph.add_chain(g0, g1, P[1:-1] if not degen[i] else P[:0], i, bool(degen[i]))
        for j in edge_uses[i]:
            uv = u["uv"][uoff[j]:uoff[j + 1]]
            if degen[i]:
                uv = uv[[0, -1]]  # a pole: its chain has only the two ends
            use_incs[j].append(graph.add_incidence(c, int(u["patch"][j]), int(u["loop"][j]),
                                                   int(u["reversed"][j]), uv, 0.0))
    return use_incs


def side_on(R: Piece, pc: Piece) -> tuple[list, bool, float]:
    """(UV of each of pc's uses at R's points, pc runs the same way as R, gap between the two)."""
    Xr = R.X
    same = (pc.g0, pc.g1) == (R.g0, R.g1) if R.g0 != R.g1 else True
    Y = pc.X if same else pc.X[::-1]
    if R.g0 == R.g1 and len(Xr) > 3:
        # closed: both ends on one vertex, so the direction is the one along which R's interior points
        # project in rising order (a point's distance to a polyline does not depend on its direction)
        def rising(Z):
            _, k, f = _to_polyline(Xr[1:-1], Z)
            return int(np.sum(np.diff(k + f) > 0))

        if rising(Y[::-1]) > rising(Y):
            same, Y = False, Y[::-1]
    # project R's points onto Y, monotone along it, ends on ends
    d, k, f = _to_polyline(Xr, Y)
    s = np.maximum.accumulate(k + f)
    s[0], s[-1] = 0.0, len(Y) - 1.0
    kk = np.minimum(np.floor(s).astype(int), len(Y) - 2)
    ff = s - kk
    uvs = []
    for q_uv in pc.uvs:
        Q = q_uv if same else q_uv[::-1]
        uvs.append(Q[kk] * (1 - ff)[:, None] + Q[kk + 1] * ff[:, None])
    gap = float(max(d.max(), _to_polyline(Y, Xr)[0].max()))
    return uvs, same, gap


def sewn_chains(graph: Graph, pieces: list[Piece], seam_of, u: dict, use_incs: list[list], gpos=None) -> float:
    """One chain per group of matched pieces (the piece with most points gives the 3D points);
    fills ``use_incs`` of the free uses; -> the largest gap closed. Every side's gap includes
    how far the chain's ends (graph vertices at ``gpos``, cluster means) are from its own ends."""
    max_gap = 0.0
    members: dict[int, list] = {}
    for pid in range(len(pieces)):
        members.setdefault(int(seam_of[pid]), []).append(pid)
    piece_inc = {}
    for r in sorted(members):
        ids = members[r]
        rep = max(ids, key=lambda q: (len(pieces[q].X), -q))
        R = pieces[rep]
        c = graph.add_chain(R.g0, R.g1, R.X[1:-1], R.edge, False)
        for q in ids:
            pc = pieces[q]
            if q == rep:
                uvs, same, gap = pc.uvs, True, 0.0
            else:
                uvs, same, gap = side_on(R, pc)
            if gpos is not None:
                ends = (pc.X[0], pc.X[-1]) if same else (pc.X[-1], pc.X[0])
                gap = max(gap, float(np.linalg.norm(ends[0] - gpos[R.g0])), float(np.linalg.norm(ends[1] - gpos[R.g1])))
            max_gap = max(max_gap, gap)
            for jj, uvq in zip(pc.uses, uvs):
                rev = int(u["reversed"][jj]) ^ (0 if same else 1)
                piece_inc[(q, jj)] = graph.add_incidence(c, int(u["patch"][jj]), int(u["loop"][jj]), rev, uvq, gap)
    # a free use runs through its edge's pieces in order
    for q, pc in enumerate(pieces):
        for jj in pc.uses:
            use_incs[jj].append(piece_inc[(q, jj)])
    return max_gap


def loop_incidences(use_offsets, use_reversed, use_incs: list[list]) -> list[list]:
    """Each loop's incidences in loop order (a reversed use runs through its pieces backwards)."""
    loop_inc = []
    for l in range(len(use_offsets) - 1):
        seq = []
        for j in range(use_offsets[l], use_offsets[l + 1]):
            ii = use_incs[j]
            seq.extend(ii[::-1] if use_reversed[j] else ii)
        loop_inc.append(seq)
    return loop_inc


def sew_groups(groups: dict, graph: Graph, gpos, loop_inc: list[list], tol: float) -> dict:
    """The sew artifact's groups from the built graph (patches and loops carried over)."""
    G, inc, ch_pts = graph.G, graph.inc, graph.point
    C, L = len(ch_pts), len(loop_inc)
    c_off = np.zeros(C + 1, np.int64)
    np.cumsum([len(x) for x in ch_pts], out=c_off[1:])
    points = (np.concatenate([gpos] + [x for x in graph.interior if len(x)]) if (G or graph.n_interior)
              else np.zeros((0, 3)))
    inc_chain = np.array([x[0] for x in inc], np.int32)
    i_off = np.zeros(len(inc) + 1, np.int64)
    np.cumsum([len(x[4]) for x in inc], out=i_off[1:])
    inc_uv = np.concatenate([x[4] for x in inc]) if inc else np.zeros((0, 2))
    l_off = np.zeros(L + 1, np.int64)
    np.cumsum([len(x) for x in loop_inc], out=l_off[1:])
    n_inc = np.bincount(inc_chain, minlength=C)
    pa, lp = groups["patches"], groups["loops"]
    return {
        "patches": dict(face_id=pa["face_id"], instance=pa["instance"], reversed=pa["reversed"],
                        domain=pa["domain"], loop_offsets=pa["loop_offsets"]),
        "loops": dict(patch=lp["patch"], outer=lp["outer"],
                      incidence=np.array([x for s in loop_inc for x in s], np.int32), incidence_offsets=l_off),
        "points": dict(position=points, graph_vertex=(np.arange(len(points)) < G).astype(np.uint8)),
        "chains": dict(point=np.concatenate(ch_pts) if ch_pts else np.zeros(0, np.int64), point_offsets=c_off,
                       edge=np.array(graph.edge, np.int32),
                       degenerate=np.array(graph.degenerate, bool).astype(np.uint8),
                       incidences=n_inc.astype(np.int32)),
        "incidences": dict(chain=inc_chain, patch=np.array([x[1] for x in inc], np.int32),
                           loop=np.array([x[2] for x in inc], np.int32),
                           reversed=np.array([x[3] for x in inc], np.uint8), uv=inc_uv, uv_offsets=i_off,
                           gap_mm=np.array([x[5] for x in inc], np.float64)),
        "info": dict(chord_tol_mm=groups["info"]["chord_tol_mm"], sew_tol_mm=np.array([tol])),
    }


# --------------------------------------------------------------------------
# orientation (step 4)


@dataclass
class Orientation:
    """What :func:`orient_patches` decided, per patch and for the report."""

    flip: np.ndarray          # (P,) bool: the patch's outward normal is the other side of the file's
    ambiguous: np.ndarray     # (P,) bool: its seams disagree whatever it does (or a non-manifold seam)
    two_sided: np.ndarray     # (P,) bool: ambiguous, or in an open component (its back can be seen)
    component: np.ndarray     # (P,) int64: patches joined by manifold seams
    closed: np.ndarray        # (K,) bool per component: no free / non-manifold seam, nothing ambiguous
    volume: np.ndarray        # (K,) signed volume after the flips, mm^3 (nan: not measured)
    violations_before: int    # manifold seams between non-ambiguous patches run the same way, file's orientation
    violations_after: int     # the same with the flips


def seam_signs(inc_chain, inc_patch, inc_reversed, patch_reversed) -> np.ndarray:
    """(I,) +1 / -1: the direction in which each incidence's loop runs its chain, seen from the patch's
    outward side.

    Loops are counter-clockwise in UV for the outer loop (inner loops
    clockwise): seen from the ``Su x Sv`` side the region lies to the left
    of its loops. An incidence runs its chain forward (``reversed`` 0) or
    backward; a reversed patch (outward normal ``-(Su x Sv)``) sees it the
    other way round. Two patches on a manifold seam are oriented
    consistently (one surface, one outward side) exactly when their signs
    differ: each lies to the left of its own direction of travel.
    """
    inc_patch = np.asarray(inc_patch, np.int64)
    return ((1 - 2 * np.asarray(inc_reversed, np.int64)) *
            (1 - 2 * np.asarray(patch_reversed, np.int64)[inc_patch]))


def manifold_seams(degenerate, inc_chain, inc_patch):
    """Manifold seams (non-degenerate chains with exactly two incidences): (chain ids, (M, 2) incidence ids),
    and the free and non-manifold chain masks."""
    C = len(degenerate)
    inc_chain = np.asarray(inc_chain, np.int64)
    n = np.bincount(inc_chain, minlength=C)
    real = ~np.asarray(degenerate, bool)
    man = real & (n == 2)
    order = np.argsort(inc_chain, kind="stable")
    start = np.zeros(C + 1, np.int64)
    np.cumsum(n, out=start[1:])
    ids = np.nonzero(man)[0]
    pair = np.stack([order[start[ids]], order[start[ids] + 1]], axis=1) if len(ids) else np.zeros((0, 2), np.int64)
    return ids, pair, real & (n == 1), real & (n > 2)


def orientation_violations(groups: dict, reversed_=None, exclude=None) -> int:
    """Manifold seams whose two patches run it the same way (inconsistent orientation).

    ``groups``: sew (or seamgraph) groups; ``reversed_`` the patches'
    orientation to check (default: ``patches/reversed``); seams touching a
    patch of ``exclude`` (bool per patch) are not counted.
    """
    inc, ch = groups["incidences"], groups["chains"]
    rev = groups["patches"]["reversed"] if reversed_ is None else reversed_
    _, pair, _, _ = manifold_seams(ch["degenerate"], inc["chain"], inc["patch"])
    s = seam_signs(inc["chain"], inc["patch"], inc["reversed"], rev)
    bad = s[pair[:, 0]] == s[pair[:, 1]]
    if exclude is not None and len(pair):
        ex = np.asarray(exclude, bool)
        bad &= ~(ex[inc["patch"][pair[:, 0]]] | ex[inc["patch"][pair[:, 1]]])
    return int(bad.sum())


def _gauss(n: int, m: int):
    """Composite Gauss-Legendre on [0, 1]: m pieces of n nodes (nodes, weights)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * (x + 1.0)
    k = np.arange(m)[:, None]
    return ((k + x[None]) / m).ravel(), np.tile(0.5 * w / m, m)


def loop_rings(groups: dict, max_points: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every loop's UV polygon in loop order (its incidences' UV, a reversed incidence backwards):
    (UV points, CSR offsets per loop, patch of each loop). Loops of more than ``max_points``
    points are subsampled evenly (their first point kept)."""
    lp, inc = groups["loops"], groups["incidences"]
    li, loff = lp["incidence"].astype(np.int64), lp["incidence_offsets"]
    uo = inc["uv_offsets"]
    n = np.diff(uo)[li]
    rev = inc["reversed"][li].astype(bool)
    # the UV row of every point of every loop entry, a reversed incidence read backwards
    base = np.repeat(uo[li], n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    k = np.where(np.repeat(rev, n), np.repeat(n - 1, n) - k, k)
    row = base + k
    entry_loop = np.repeat(np.arange(len(loff) - 1), np.diff(loff))
    point_loop = np.repeat(entry_loop, n)
    cnt = np.bincount(point_loop, minlength=len(loff) - 1)
    off = np.zeros(len(cnt) + 1, np.int64)
    np.cumsum(cnt, out=off[1:])
    step = np.maximum(1, -(-cnt // max_points))
    pos = np.arange(len(row)) - off[point_loop]
    keep = (pos % step[point_loop]) == 0
    row, point_loop = row[keep], point_loop[keep]
    cnt = np.bincount(point_loop, minlength=len(loff) - 1)
    off = np.zeros(len(cnt) + 1, np.int64)
    np.cumsum(cnt, out=off[1:])
    return inc["uv"][row], off, lp["patch"].astype(np.int64)


def cone_volumes(groups: dict, surfaces: dict, reversed_, centre, nodes: int = 6, pieces: int = 4,
                 which=None) -> np.ndarray:
    """(P,) signed volume of the cone from ``centre[p]`` over each trimmed patch, outward as ``reversed_`` says.

    (1/3) of the flux of (x - c) through the patch: the integral over the
    trimmed UV region R of f = (1/3) (S - c) . (Su x Sv), negated for a
    reversed patch. By Green's theorem it is the loop integral of F dv with
    F(u, v) the integral of f from the domain's u_min to u (composite Gauss,
    ``pieces`` x ``nodes`` points per loop point), so no point-in-loop test
    and no triangulation are needed; poles (zero-length in 3D, a segment of
    constant v in UV) contribute nothing, periodic seams cancel. Over a
    closed shell the cones' sum is its volume, whatever the centres (one per
    component); positive when it is oriented outward.
    """
    from .model import Patches
    from .nurbs import surface_derivs

    uv, off, loop_patch = loop_rings(groups)
    P = len(reversed_)
    out = np.zeros(P)
    geo = Patches(surfaces)
    t, w = _gauss(nodes, pieces)
    pt_loop = np.repeat(np.arange(len(off) - 1), np.diff(off))
    pt_patch = loop_patch[pt_loop]
    order = np.argsort(pt_patch, kind="stable")
    bounds = np.searchsorted(pt_patch[order], np.arange(P + 1))
    for p in (range(P) if which is None else np.nonzero(which)[0]):  # ``which``: only those patches (others 0)
        rows = order[bounds[p]:bounds[p + 1]]
        if not len(rows):
            continue
        s = geo.surface(p)
        d0, d1, e0, e1 = s.domain
        q = np.column_stack([np.clip(uv[rows, 0], d0, d1), np.clip(uv[rows, 1], e0, e1)])
        u0 = float(q[:, 0].min())
        su = u0 + (q[:, 0:1] - u0) * t[None]          # (n, k) integration points along u
        sv = np.repeat(q[:, 1:2], len(t), axis=1)
        D = surface_derivs(s, su.ravel(), sv.ravel(), 1)
        f = np.einsum("ij,ij->i", D[0, 0] - centre[p], np.cross(D[1, 0], D[0, 1])) / 3.0
        F = (f.reshape(su.shape) * w[None]).sum(1) * (q[:, 0] - u0)
        # trapezoid rule around each closed loop
        lo = pt_loop[rows]
        nxt = np.arange(len(rows)) + 1
        last = np.r_[lo[1:] != lo[:-1], True]
        first_of = np.searchsorted(lo, lo, side="left")
        nxt = np.where(last, first_of, nxt)
        out[p] = 0.5 * np.sum((F + F[nxt]) * (q[nxt, 1] - q[:, 1]))
    return np.where(np.asarray(reversed_, bool), -out, out)


def orient_patches(groups: dict, sewn=None, surfaces: dict | None = None) -> Orientation:
    """Consistent outward orientation of the sewn patches (step 4); see the module docstring.

    ``groups``: the sew groups (``patches/reversed`` the file's
    orientation); ``sewn`` (C,) bool: the chains sewn by geometry (None: all);
    ``surfaces``: the read artifact's ``patches`` group, to measure the
    volume of closed components (None: closed components keep the
    orientation of most of their patches, as open ones do).
    """
    pa, inc, ch = groups["patches"], groups["incidences"], groups["chains"]
    P = len(pa["face_id"])
    rev0 = np.asarray(pa["reversed"], bool)
    C = len(ch["degenerate"])
    sewn = np.ones(C, bool) if sewn is None else np.asarray(sewn, bool)
    ids, pair, free, nonman = manifold_seams(ch["degenerate"], inc["chain"], inc["patch"])
    ip = np.asarray(inc["patch"], np.int64)
    s = seam_signs(inc["chain"], ip, inc["reversed"], rev0)
    a, b = ip[pair[:, 0]], ip[pair[:, 1]]
    need = s[pair[:, 0]] == s[pair[:, 1]]          # True: exactly one of a, b must flip
    ambiguous = np.zeros(P, bool)
    ambiguous[ip[nonman[inc["chain"]]]] = True      # three or more sheets on one seam: no one outward side
    self_edge = a == b                              # a periodic seam of one patch
    ambiguous[a[self_edge & need]] = True           # it would have to flip against itself
    a, b, need, eid = a[~self_edge], b[~self_edge], need[~self_edge], ids[~self_edge]
    # components over manifold seams; a spanning tree from each component's lowest patch (a virtual
    # root P joins them), the flips propagated along it by pointer jumping (XOR of the tree path)
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(P, P)).tocsr()
    K, comp = connected_components(g, directed=False) if P else (0, np.zeros(0, np.int64))
    comp = comp.astype(np.int64)
    lowest = np.full(K, P, np.int64)
    np.minimum.at(lowest, comp, np.arange(P))
    ra = np.concatenate([a, np.full(K, P)])
    rb = np.concatenate([b, lowest])
    tree = coo_matrix((np.ones(len(ra)), (ra, rb)), shape=(P + 1, P + 1)).tocsr()
    _, pred = breadth_first_order(tree, P, directed=False, return_predecessors=True)
    pred = pred[:P].astype(np.int64)
    key = np.minimum(a, b) * (P + 1) + np.maximum(a, b)
    ko = np.argsort(key, kind="stable")
    ks, ns = key[ko], need[ko]
    node = np.arange(P)
    is_root = pred == P
    tk = np.minimum(node, pred) * (P + 1) + np.maximum(node, pred)
    hit = np.clip(np.searchsorted(ks, tk), 0, max(len(ks) - 1, 0))
    par = np.where(is_root, False, ns[hit] if len(ks) else False)
    anc = np.where(is_root, node, pred)
    flip = par.copy()
    while np.any(anc != anc[anc]):
        flip = flip ^ flip[anc]
        anc = anc[anc]
    # seams the tree could not satisfy: their patches are ambiguous (a non-orientable cycle)
    viol = (flip[a] ^ flip[b]) != need
    ambiguous[a[viol]] = True
    ambiguous[b[viol]] = True
    # a component keeps most of its patches as the file has them (a tie keeps its lowest patch)
    size = np.bincount(comp, minlength=K)
    nflip = np.bincount(comp, weights=flip.astype(np.float64), minlength=K)
    flip ^= (2 * nflip > size)[comp]
    # closed components face outward: positive volume (a component whose seams all come from the file's
    # adjacency and agree is the file's own shell: its orientation stands)
    bad_c = np.zeros(K, bool)
    np.logical_or.at(bad_c, comp[ip[(free | nonman)[inc["chain"]]]], True)
    np.logical_or.at(bad_c, comp[ambiguous], True)
    closed = ~bad_c
    trusted = np.ones(K, bool)
    np.logical_and.at(trusted, comp[a], ~(need | sewn[eid]))
    volume = np.full(K, np.nan)
    undecided = np.zeros(K, bool)
    todo = closed & ~trusted
    if surfaces is not None and todo.any():
        rev = rev0 ^ flip
        pts = groups["points"]["position"]
        # centre of each component: mean of its chains' points (small moments: small cancellation)
        n_uv = np.diff(inc["uv_offsets"])
        cp = np.repeat(ip, n_uv)
        k = np.arange(int(n_uv.sum())) - np.repeat(inc["uv_offsets"][:-1], n_uv)
        chain_pts = ch["point"][np.repeat(ch["point_offsets"][np.asarray(inc["chain"], np.int64)], n_uv) + k]
        centre_c = np.zeros((K, 3))
        cnt = np.bincount(comp[cp], minlength=K).astype(np.float64)
        np.add.at(centre_c, comp[cp], pts[chain_pts])
        centre_c /= np.maximum(cnt, 1)[:, None]
        want = todo[comp]
        cv = cone_volumes(groups, surfaces, rev, centre_c[comp], which=want)
        volume[todo] = np.bincount(comp[want], weights=cv[want], minlength=K)[todo]
        scale = np.bincount(comp[want], weights=np.abs(cv[want]), minlength=K)
        undecided = todo & ~(np.abs(np.nan_to_num(volume)) > VOLUME_REL_MIN * scale)
        outward = todo & ~undecided & (np.nan_to_num(volume) < 0)
        flip ^= outward[comp]
        volume[outward] = -volume[outward]
    two_sided = ambiguous | (~closed | undecided)[comp]
    rev1 = rev0 ^ flip
    return Orientation(flip=flip, ambiguous=ambiguous, two_sided=two_sided, component=comp, closed=closed,
                       volume=volume,
                       violations_before=orientation_violations(groups, rev0, ambiguous),
                       violations_after=orientation_violations(groups, rev1, ambiguous))


# a closed component's volume is trusted when above this share of the sum of its cones' absolute volumes
VOLUME_REL_MIN = 1e-3


def apply_orientation(out: dict, ori: Orientation) -> None:
    """The sew groups' patches take the orientation: ``reversed`` flipped where ``flip``, with
    ``flipped`` and ``two_sided`` recorded beside it."""
    pa = out["patches"]
    pa["reversed"] = (np.asarray(pa["reversed"], bool) ^ ori.flip).astype(np.uint8)
    pa["flipped"] = ori.flip.astype(np.uint8)
    pa["two_sided"] = ori.two_sided.astype(np.uint8)


def orientation_report(ori: Orientation) -> dict:
    """The orientation step's counts for the sewing report."""
    return dict(flipped_patches=int(ori.flip.sum()), ambiguous_patches=int(ori.ambiguous.sum()),
                two_sided_patches=int(ori.two_sided.sum()), shell_components=int(len(ori.closed)),
                closed_components=int(ori.closed.sum()),
                orientation_violations_before=int(ori.violations_before),
                orientation_violations_after=int(ori.violations_after))


def sew_report(out: dict, max_gap: float, tol: float, sewn: int, splits: int) -> dict:
    """Seam / free / manifold / non-manifold counts of the sew groups, and what sewing did."""
    ch = out["chains"]
    n_inc = ch["incidences"]
    degen = ch["degenerate"].astype(bool)
    real = ~degen
    return dict(
        seam_edges=int(real.sum()),
        free_edges=int((real & (n_inc == 1)).sum()),
        manifold_edges=int((real & (n_inc == 2)).sum()),
        nonmanifold_edges=int((real & (n_inc > 2)).sum()),
        degenerate_edges=int(degen.sum()),
        graph_vertices=int(out["points"]["graph_vertex"].sum()),
        max_gap_closed_mm=float(max_gap),
        sew_tol_mm=float(tol),
        sewn_geometrically=int(sewn),
        t_junction_splits=int(splits),
    )


def sew(groups: dict, options: SewOptions, extent_mm: float, model_tolerance_mm: float = 0.0,
        surfaces: dict | None = None) -> tuple[dict, dict]:
    """Polyline-artifact groups -> (sew-artifact groups, sewing report); see the module docstring.

    ``extent_mm`` (the read stage's measure of the model) scales a relative
    ``sew_tol``; ``model_tolerance_mm`` (the read stage's
    ``model_tolerance_mm``, 0.0 if unknown) is one input of ``sew_tol="auto"``
    (:func:`sewing_tolerance`); ``surfaces`` (the read artifact's
    ``patches`` group) lets the orientation step turn closed sewn
    components outward (:func:`orient_patches`; the stage always passes it).
    """
    options.validate()
    chord = float(groups["info"]["chord_tol_mm"][0])
    e, u = groups["edges"], groups["uses"]
    E = len(e["vertices"])
    uses_per_edge = np.bincount(u["edge"], minlength=E)
    free = edges_to_sew(options.mode, uses_per_edge, e["degenerate"].astype(bool), e["seam"])
    free_ids = np.nonzero(free)[0]
    vtol = groups["vertices"].get("tolerance", np.zeros(len(groups["vertices"]["position"])))
    tol, tol_source = sewing_tolerance(options.sew_tol, extent_mm, model_tolerance_mm,
                                       vtol[np.unique(e["vertices"][free_ids])] if len(free_ids) else [])
    # each polyline's own deviation from its curve (the polyline stage's proven bound), else chord_tol
    bound = np.asarray(e["bound"], np.float64) if "bound" in e else chord
    edge_uses = [[] for _ in range(E)]
    for j, i in enumerate(u["edge"]):
        edge_uses[int(i)].append(j)

    off = e["point_offsets"]
    ends = np.stack([e["points"][off[:-1]], e["points"][off[1:] - 1]], axis=1) if E else np.zeros((0, 2, 3))
    cl = cluster_vertices(groups["vertices"]["position"], e["vertices"], free, uses_per_edge > 0, tol, ends)
    splits = t_junctions(e["points"], e["point_offsets"], e["vertices"], free_ids, cl.vgid, cl.gpos, tol, bound)
    pieces = split_pieces(e["points"], e["point_offsets"], e["vertices"], free_ids, edge_uses,
                          u["uv"], u["uv_offsets"], cl.vgid, splits)
    seam_of = match_pieces(pieces, tol, bound)
    graph = Graph(len(cl.gpos))
    use_incs = cad_chains(graph, e, u, free, uses_per_edge, edge_uses, cl.vgid)
    sewn_gap = sewn_chains(graph, pieces, seam_of, u, use_incs, cl.gpos)
    loop_inc = loop_incidences(groups["loops"]["use_offsets"], u["reversed"], use_incs)

    out = sew_groups(groups, graph, cl.gpos, loop_inc, tol)
    ori = orient_patches(out, free[out["chains"]["edge"]] if len(out["chains"]["edge"]) else None, surfaces)
    apply_orientation(out, ori)
    max_gap = max([cl.max_gap, sewn_gap] + [float(x) for x in splits.gap])
    rep = sew_report(out, max_gap, tol, len(free_ids), len(splits))
    rep.update(orientation_report(ori))
    rep["sew_tol_source"] = tol_source
    return out, rep


def summary(groups: dict, attrs: dict) -> dict:
    """The sewing report, for ``nmcompile info``."""
    rep = {k: attrs[k] for k in ("seam_edges", "free_edges", "manifold_edges", "nonmanifold_edges",
                                 "degenerate_edges", "graph_vertices", "max_gap_closed_mm", "sew_tol_mm",
                                 "sew_tol_source", "flipped_patches", "ambiguous_patches", "two_sided_patches",
                                 "orientation_violations_before", "orientation_violations_after")
           if k in attrs}
    rep["points"] = int(len(groups["points"]["position"]))
    rep["patches"] = int(len(groups["patches"]["face_id"]))
    return rep


# --------------------------------------------------------------------------
# the stage

REPORT_KEYS = ("seam_edges", "free_edges", "manifold_edges", "nonmanifold_edges", "degenerate_edges",
               "graph_vertices", "max_gap_closed_mm", "sew_tol_mm", "sew_tol_source", "sewn_geometrically",
               "t_junction_splits", "flipped_patches", "ambiguous_patches", "two_sided_patches", "shell_components",
               "closed_components", "orientation_violations_before", "orientation_violations_after")


def run(inputs: dict, options: SewOptions, ctx=None) -> StageData:
    """Sew the polyline stage's result (surfaces for the orientation from the read stage's);
    the attrs carry the sewing report."""
    pl = inputs["polyline"]
    rd = inputs["read"]
    groups, report = sew(pl.groups, options, pl.attrs["extent_mm"], float(rd.attrs["model_tolerance_mm"]),
                         rd.groups["patches"])
    attrs = dict(report, source_file=pl.attrs.get("source_file", ""), bbox_mm=pl.attrs["bbox_mm"],
                 extent_mm=pl.attrs["extent_mm"], chord_tol_mm=float(pl.attrs["chord_tol_mm"]))
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    """The sewing report and the chord tolerance it sewed at."""
    return {k: data.attrs[k] for k in sorted(REPORT_KEYS + ("chord_tol_mm",))}


def warnings(st: dict) -> list[str]:
    """What a user should hear about the model's topology (issue 13, class 10):
    an open surface, seams where more than two patches meet, patches whose
    orientation had to be flipped or could not be decided."""
    out = []
    if st.get("free_edges"):
        opened = st.get("shell_components", 0) - st.get("closed_components", 0)
        out.append(f"{st['free_edges']} free seam edges: {opened} of {st.get('shell_components', 0)} shells are open")
    if st.get("nonmanifold_edges"):
        out.append(f"{st['nonmanifold_edges']} non-manifold seam edges (more than two patches meet)")
    if st.get("flipped_patches"):
        out.append(f"{st['flipped_patches']} patches flipped to agree with their neighbours")
    if st.get("ambiguous_patches"):
        out.append(f"{st['ambiguous_patches']} patches of ambiguous orientation, shaded two-sided")
    return out


STAGE = Stage(name="sew", schema="nmcompile.sew", inputs=("polyline", "read"), options=SewOptions, run=run, stats=stats,
              warnings=warnings,
              help="Join the polylines of adjacent patches into one non-manifold graph; orient the patches consistently.")
