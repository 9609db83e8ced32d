"""Stage 4, seamgraph: the multiresolution Seam Graph of the sewn polylines.

A sequence of simplification steps on the sewn graph (Guthe, Meseth & Klein
2002), ordered by error, gives every point the error at which it disappears;
a *cut* at any error e is then a mask over flat arrays, no re-simplification
(:func:`nmcompile.seamcut.cut`, re-exported here).
Layout: ``schemas/nmcompile.seamgraph-1.2.json``.

Example::

    from nmcompile.seamgraph import seamgraph, SeamGraphOptions, cut
    g = seamgraph(sew_groups, SeamGraphOptions(), extent_mm, read_groups["patches"])
    c = cut(g, 0.5)            # every patch's loops at error 0.5 mm
    c["loop_patch"], c["xyz"][c["loop_offsets"][0]:c["loop_offsets"][1]], c["vanished"]

The steps
---------
* point removal: an interior point of a chain is dropped, its two neighbours
  joined; the same on every side of the chain (one point list per chain);
* vertex collapse: a chain reduced to one segment between graph vertices v
  and w is contracted, v moving onto w (3D only: the UV polygons of the
  patches keep v's corner, whose 3D position becomes w's, so no UV polygon
  changes and no triangulation can break; the contracted chain is a
  zero-length seam, like a pole edge).

Cost: the one-sided Hausdorff distance from the ORIGINAL sewn polyline to
the simplified one, measured per segment against the original points it
replaces (the distance to a segment is convex along each original segment,
so its maximum over the original polyline is at the original points: this is
exact for that correspondence and an upper bound of the distance to the
whole simplified graph). The priority queue holds a cheap upper bound

* removal of p between a and b: max(h(a,p), h(p,b)) + dist(p, [a, b]),
* collapse of v onto w: max(h of the segments at v) + |v - w|,

(h = current error of a segment; an upper bound of the 3D part only, see
"Surface image of the UV segments") and the exact cost is computed only for the
step popped; when it exceeds the next key in the queue, the step goes back
with its exact cost as key (lazy evaluation), so steps are applied in
nearly ascending exact cost. Errors stored are the running maximum along
the sequence, so a cut at e is exactly the state after a prefix of the sequence: the state that
every step's checks were made against.

Surface image of the UV segments
--------------------------------
The tessellator puts a patch's triangles on S(u, v) inside the cut's UV
loops, so a removal must also keep the surface image of the new UV segment
(a, b) on every incident patch near the trim: the exact cost of a removal is
the larger of the 3D cost and, over the live incident patches, the largest
distance FROM the image S((1-t) uv_a + t uv_b) (8 points, t = (k + 1/2)/8)
TO the original polyline a..b, less the largest gap G = |S(uv) - position|
of the original points a..b on that patch (the file's and the sewing's own
offset of that side). That direction is the one a mesh hanging over the trim
violates (the 3D cost bounds the other one: original to simplified). So at a
single e every cut UV segment's image is within e + G of the original
polyline, e + G + chord_tol of the exact curve (sampled: ``test_uv_chords``
checks it with denser random samples against the exact curves). Where S is
affine along the segment (affine patch; an iso line in a direction of degree
1 with equal weights) the image is a straight chord and its cost is that
chord's 3D cost, without evaluation. Costs are measured at the pop (lazy, as
the 3D cost), for every stale removal of the popped step's chain together,
one surface evaluation per patch (and for all first removals of the graph
in one evaluation per patch), and kept per slot until a neighbour changes
(``uv_val`` / ``uv_ver`` against the slot's version). The geometry comes from
the read artifact (the stage's second input): the sewn groups carry no
surfaces. A vertex collapse moves v in 3D and keeps its UV corner, so the
images of the UV segments do not change; their cost is kept in ``seg_uv``.

Measured (default options; CPU time, 2 busy cores, before -> after):
race_car_nose 1.45 -> 2.29 s (1.58x), wheel_rim 6.0 -> 7.4 s (1.22x),
laptop_case 10.1 -> 14.0 s (1.38x). Cut vertices at 1e-4/1e-3/1e-2 x size:
race_car_nose 2057/602/148 -> 2080/640/144, laptop_case 20360/8068/2477 ->
20400/8068/2477, wheel_rim unchanged within 6. Without the UV term the
surface image of race_car_nose's cut UV segments strays up to 1.73 mm at
e = 0.145 mm (12x); with it, 0.98 (e + chord_tol) beyond the gap.

UV validity: a removal is refused (until its neighbourhood changes) when, on
any non-vanished patch using the chain, another current UV point of that
patch lies inside or on the triangle (a, p, b) -- given a simple polygon set
this is equivalent to the new segment crossing nothing and no loop ending up
on the other side. So every cut at a single e has simple, non-crossing UV
loops (tested on all models).

Topology: a step is also refused (``_doubles_ok``, ``_contacts_ok``) when the
loops drawn afterwards would run along one 3D segment more often than any
seam there has sides (a circle down to a diameter, run by both its patches),
or when a vertex collapse brings two patches that share no seam into
contact at two points apart from segments both run (the two faces of a
plate thinner than the error, meeting at a slot's corners). Either would
give a welded edge with four triangles; with them every single-error cut
of a closed solid welds into a closed 2-manifold (wheel rim at 1e-2, 2e-2
and 5e-2 x size: 1, 1 and 3 non-manifold edges before, 0 after; patches
vanished at those errors: 50/100/164 before, 43/78/147 after, triangles
+0.1 % at 1e-2). The checks run only where a new segment lands on an
existing one or the collapse joins patches that were apart.

Folds: a removal is also refused (``_fold_ok``, ``seamgraph_kernels.fold_in_lens``)
when the new chord a-b would turn a patch over: a point q of the patch on
its side of the chord, within half the chord's length of it in 3D, with
the triangle (a, b, q) counter-clockwise in (u, v) but facing away from
the surface normal (Su x Sv at a, b and q) in 3D by more than a cosine of
0.1. A narrow torus or fillet band whose seam chord sags more than the band
is wide is that case: every triangle the tessellator can span across it
faces backwards, and no diagonal choice helps (edge flips fixed 1 of 71 on
the wheel rim). Triangles facing away from their vertex normals in uniform
cuts, before -> after, wheel rim: 71 -> 16 of 2,926 -> 3,230 at 1e-2x
(the 16 left are edge-on, cosines -0.15 to -0.01), 2 -> 0 of 9,708 ->
9,722 at 1e-3x. Points far from the chord in (u, v) (over 4 chord lengths)
but near in 3D are across a periodic seam or a pole and are not tested;
nor are points nearly on the chord's (u, v) line (under 0.05), whose side
is noise. Tried: 0.001 instead of 0.05, for the headband's strips 0.002
wide in u; no model got better, and the headband went from 16 to 20
triangles facing away at 1e-3x and from 2,156 to 2,408 triangles at 1e-2x.
The coarse mixed cut that the rule's removal order made non-manifold
(wheel rim seed 105: two pinched patches drawing one ear) is cleaned up by
the tessellator's ``cancel_fins``.

A loop with fewer than 3 points left is dropped from the cut (a hole closed);
a patch vanishes when its outer loop drops or all its outer loop's points
collapse onto one 3D point; ``patches/vanish_error`` records that error.

Code: :class:`SimplifyState` (the state, from the sew groups and the read patches) ->
:func:`initial_queue` (every possible step with its bound) -> :func:`simplify`
(the pop loop; :func:`apply_remove` / :func:`apply_collapse` change the
state) -> :func:`seamgraph_groups` (the artifact's arrays).

Contributor notes
-----------------
* Per-chain versus global monotone errors: a cut at one e is a prefix of
  the global sequence only with the global running maximum; per chain maxima
  give smaller errors but a cut mixes states never checked together, and the
  UV guarantee is lost.
* Each part of the graph (points and patches shared) has a queue of its own,
  and the global sequence is the parts' sequences merged smallest head
  first (``seamgraph_spread``), so that parts run in -j processes with the
  bytes of one. Lazy evaluation's requeue compares with the part's own head:
  with one global queue, exact ties between mirrored features made a part's
  order depend on other parts' queues (0.7.1; models of one part unchanged).
* Re-queueing a popped step by its exact cost (lazy evaluation) changed no
  cut count on the laptop case, headband or AS1 (steps already come in
  nearly ascending exact cost); it is kept because it costs nothing.
* The UV test first counted every point near the line of a thin triangle as
  inside (an absolute epsilon): straight UV edges (cylinder/plane lines)
  could then never lose a point; laptop case at 0.01x: 26.9k cut edge nodes
  against OCCT's 25.0k. Restricting to the triangle's box and an epsilon
  relative to its own size: 11.5k.
* The runtime cut with a different e per patch (a seam takes the smallest e
  of its visible patches) mixes prefixes; its Hausdorff bound still holds
  per chain, the UV guarantee is only proven for a single e.
* Rejected removals are retried only when a neighbour on their own chain
  changes (not when other chains of the patch change): simpler and cheaper;
  not measured against the alternative.
* Graph vertices collapse only along a chain already reduced to one
  segment, and UV-refused removals can block that, so some patches never
  vanish (``vanish_error`` inf) below max_error.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .model import Patches
from .nurbs import surface_normals, surface_points
from .options import StageOptions, option
from .polyline import linear_patches
from .seamcut import cut  # noqa: F401  (the runtime's half of the Seam Graph)
from .seamgraph_kernels import (fold_free, loop_points, on_one_point, patch_touch, slot_dist, span_dist, touch_apart,
                                uv_clear)
from .seamgraph_spread import simplify_parts
from .scale import resolve_length
from .stage import Stage, StageData

__all__ = ["SeamGraphOptions", "seamgraph", "cut", "summary"]

_REMOVE, _COLLAPSE = 0, 1
UV_SAMPLES = 8  # points of a new UV segment sampled on each curved incident patch
_T = (np.arange(UV_SAMPLES) + 0.5) / UV_SAMPLES


@dataclass(frozen=True)
class SeamGraphOptions(StageOptions):
    """Options of the seamgraph stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "seamgraph"
    max_error: str = option("0.1x", "Stop simplifying beyond this error: mm, or a multiple of the model's extent "
                            "(coarser levels are useless).", kind="length")
    collapse_vertices: bool = option(True, "Allow vertex collapses (needed for patches to vanish); "
                                     "false: only chain points are removed.")


def _span_dist(st: "SimplifyState", a: int, b: int, A: np.ndarray, B: np.ndarray) -> float:
    """Largest distance of the original points of slots a..b to the segment [A, B] (compiled, no gathering)."""
    return span_dist(st.pos, st.slot_point, int(a), int(b), A, B)


def _dist_to_spans(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Distances (n, k) of points X (n, k, 3) to the polylines Y (n, L, 3) (row by row)."""
    if Y.shape[1] == 1:
        return np.linalg.norm(X - Y[:, :1], axis=2)
    A, D = Y[:, :-1], Y[:, 1:] - Y[:, :-1]  # (n, L-1, 3)
    dd = np.einsum("nmd,nmd->nm", D, D)
    W = X[:, :, None] - A[:, None]  # (n, k, L-1, 3)
    t = np.clip(np.einsum("nkmd,nmd->nkm", W, D) / np.where(dd > 0, dd, 1.0)[:, None], 0.0, 1.0)
    W -= t[..., None] * D[:, None]
    return np.sqrt(np.einsum("nkmd,nkmd->nkm", W, W).min(axis=2))


def uv_costs(st: "SimplifyState", slots: np.ndarray) -> np.ndarray:
    """UV part of the exact cost of removing each of ``slots`` (interior and alive) between its
    current neighbours a, b: on every live incident patch, the largest distance from the surface
    image of the new UV segment (UV_SAMPLES points) to the original polyline a..b, less the largest
    gap |S(uv) - position| of the original points a..b on that patch (module docstring, "Surface
    image of the UV segments"). One surface evaluation per patch for all of them; zeros without
    patch geometry."""
    n = len(slots)
    out = np.zeros(n)
    if st.geo is None or not n:
        return out
    c = st.slot_chain[slots]
    cnt = st.cinc_off[c + 1] - st.cinc_off[c]
    k = np.repeat(np.arange(n), cnt)  # one row per (slot, incidence of its chain)
    i = st.cinc[np.repeat(st.cinc_off[c], cnt) + np.arange(len(k)) - np.repeat(np.cumsum(cnt) - cnt, cnt)]
    P = st.inc_patch[i]
    live = ~st.vanished[P]
    k, i, P = k[live], i[live], P[live]
    a, b = st.prv[slots][k], st.nxt[slots][k]
    base = st.ioff[i] - st.coff[c[k]]  # incidence row of slot x: base + x
    ua, ub = st.uv[base + a], st.uv[base + b]
    straight = st.affine[P] | ((ua[:, 0] == ub[:, 0]) & st.lin_v[P]) | ((ua[:, 1] == ub[:, 1]) & st.lin_u[P])
    X = np.empty((len(k), UV_SAMPLES, 3))
    q = np.flatnonzero(~straight)
    order = q[np.argsort(P[q], kind="stable")]
    cuts = np.flatnonzero(np.diff(P[order])) + 1
    for g in np.split(order, cuts) if len(order) else []:
        uvs = ua[g, None] + _T[None, :, None] * (ub - ua)[g, None]  # (m, S, 2)
        X[g] = surface_points(st.surface(int(P[g[0]])), uvs[..., 0].ravel(), uvs[..., 1].ravel()).reshape(len(g), -1, 3)
    # per span length class (padding stays below 2x): distances to the original polylines a..b
    L = b - a + 1
    cls = np.ceil(np.log2(L)).astype(np.int64)
    d = np.empty(len(k))
    for lc in np.unique(cls):
        r = np.flatnonzero(cls == lc)
        span = np.minimum(a[r, None] + np.arange(int(L[r].max()))[None], b[r, None])  # (m, Lmax) slots
        Y = st.pos[st.slot_point[span]]
        G = st.row_gap[base[r, None] + span].max(axis=1)
        dr = np.empty(len(r))
        sr = straight[r]
        if sr.any():
            # the image is the 3D chord of the images of a and b: within G of the chord of the
            # original points a, b, whose distance to a..b is at most that of a..b to it
            Ys = Y[sr]
            E = Ys[:, -1] - Ys[:, 0]
            ee = np.einsum("nd,nd->n", E, E)
            W = Ys - Ys[:, :1]
            t = np.clip(np.einsum("nld,nd->nl", W, E) / np.where(ee > 0, ee, 1.0)[:, None], 0.0, 1.0)
            dr[sr] = np.linalg.norm(W - t[..., None] * E[:, None], axis=2).max(axis=1) + G[sr]
        if (~sr).any():
            dr[~sr] = _dist_to_spans(X[r[~sr]], Y[~sr]).max(axis=1)
        d[r] = dr - G
    np.maximum.at(out, k, d)
    return out


def uv_cost(st: "SimplifyState", s: int) -> float:
    """uv_costs of slot s, measured together with every other removal on its chain whose
    measure is out of date (their neighbours changed): one evaluation per patch for all."""
    if st.geo is None:
        return 0.0
    if st.uv_ver[s] == st.version[s]:
        return float(st.uv_val[s])
    c = int(st.slot_chain[s])
    if st.chain_affine[c] and st.rep[st.slot_point[st.prv[s]]] == st.slot_point[st.prv[s]] \
            and st.rep[st.slot_point[st.nxt[s]]] == st.slot_point[st.nxt[s]]:
        return 0.0  # affine images of unmoved ends: within the 3D cost (see uv_costs)
    q = np.arange(int(st.coff[c]) + 1, int(st.coff[c + 1]) - 1)
    q = q[st.alive[q] & (st.uv_ver[q] != st.version[q])]
    st.uv_val[q] = uv_costs(st, q)
    st.uv_ver[q] = st.version[q]
    return float(st.uv_val[s])


class SimplifyState:
    """The sewn graph as it is simplified: per chain slot its live neighbours (``prv``/``nxt``) and
    segment error, per point its error and the graph vertex it moved onto, per patch whether it vanished."""

    def __init__(self, g, collapse: bool = True, patches: dict | None = None):
        self.collapse = collapse  # vertex collapses allowed
        pts = g["points"]
        self.pos = np.ascontiguousarray(pts["position"], dtype=np.float64)  # the kernels' arithmetic is float64
        self.G = int(pts["graph_vertex"].sum())
        N = len(self.pos)
        ch = g["chains"]
        self.slot_point = ch["point"].astype(np.int64)
        self.coff = ch["point_offsets"]
        S = len(self.slot_point)
        C = len(self.coff) - 1
        self.slot_chain = np.repeat(np.arange(C), np.diff(self.coff))
        self.first = np.zeros(S, bool)
        self.last = np.zeros(S, bool)
        if C:
            self.first[self.coff[:-1]] = True
            self.last[self.coff[1:] - 1] = True
        self.nxt = np.arange(S) + 1
        self.prv = np.arange(S) - 1
        self.nxt[self.last] = -1
        self.prv[self.first] = -1
        self.alive = np.ones(S, bool)
        self.seg_err = np.zeros(S)
        self.err = np.full(N, np.inf)
        self.parent = -np.ones(N, np.int64)
        self.rep = np.arange(N)
        self.version = np.zeros(S, np.int64)  # candidate stamps per slot
        self.cversion = np.zeros(C, np.int64)
        inc = g["incidences"]
        self.inc_chain = inc["chain"].astype(np.int64)
        self.inc_patch = inc["patch"].astype(np.int64)
        self.inc_loop = inc["loop"].astype(np.int64)
        self.inc_reversed = inc["reversed"].astype(bool)
        self.ioff = inc["uv_offsets"]
        self.uv = inc["uv"]
        self.chain_incs = [[] for _ in range(C)]
        for i, c in enumerate(self.inc_chain):
            self.chain_incs[int(c)].append(i)
        self.cinc = np.argsort(self.inc_chain, kind="stable")  # incidences by chain (CSR)
        self.cinc_off = np.zeros(C + 1, np.int64)
        np.cumsum(np.bincount(self.inc_chain, minlength=C), out=self.cinc_off[1:])
        # rows: one per (incidence, chain slot)
        I = len(self.inc_chain)
        nrow = np.diff(self.ioff)
        self.row_inc = np.repeat(np.arange(I), nrow)
        self.row_slot = (self.coff[self.inc_chain][self.row_inc] + np.arange(len(self.row_inc))
                         - self.ioff[:-1][self.row_inc])
        self.row_point = self.slot_point[self.row_slot]
        P = len(g["patches"]["face_id"])
        order = np.argsort(self.inc_patch[self.row_inc], kind="stable")
        self.prow = order
        self.poff = np.zeros(P + 1, np.int64)
        np.cumsum(np.bincount(self.inc_patch[self.row_inc], minlength=P), out=self.poff[1:])
        self.vanished = np.zeros(P, bool)
        self.vanish_err = np.full(P, np.inf)
        # ends attached to each representative graph vertex
        self.ends = {}
        for c in range(C):
            for s in (int(self.coff[c]), int(self.coff[c + 1] - 1)):
                self.ends.setdefault(int(self.slot_point[s]), []).append(s)
        lp = g["loops"]
        self.loop_outer = lp["outer"].astype(bool)
        self.patch_loff = g["patches"]["loop_offsets"]
        # loop rows: incidence rows in loop order without each incidence's last row
        rows, roff = _loop_rows(g)
        self.loop_rows, self.loop_roff = rows, roff
        self.loop_alive = np.diff(roff).astype(np.int64)
        self.running = 0.0
        # seamgraph_spread's journal (None: not kept): the pop being processed, what it did
        # (("a", exact): applied; None: anything else), and the pop at which each point and
        # patch took the running error
        self.clock, self.event, self.err_at, self.vanish_at = None, None, None, None
        self.refused: dict = {}  # graph vertex -> chains whose collapse would double a segment there
        self.segs: dict = {}  # 3D segment (sorted point pair) -> first slots of the live segments on it
        self.adjacent = [set() for _ in range(len(g["patches"]["face_id"]))]  # patches sharing a chain
        for c in range(C):
            ps = {int(self.inc_patch[i]) for i in self.chain_incs[c]}
            for P in ps:
                self.adjacent[P] |= ps
        for a in np.flatnonzero(self.nxt >= 0):
            _key_add(self, int(a))
        self.seg_uv = np.zeros(S)  # the UV part of seg_err (surface image of the segment's UV chords)
        self.queued_uv: dict = {}  # UV part of the removals re-queued with their exact cost
        self.uv_val = np.zeros(S)  # UV part of the cost of removing the slot, measured at version uv_ver
        self.uv_ver = np.full(S, -1, np.int64)
        self.geo = None if patches is None else Patches.of(patches)
        if self.geo is not None:
            self._surfaces: dict = {}
            self.affine, self.lin_u, self.lin_v = linear_patches(self.geo)
            self.row_gap, self.row_normal = self._row_gaps()
            # chains all of whose patches are affine maps of (u, v)
            self.chain_affine = np.ones(C, bool)
            np.logical_and.at(self.chain_affine, self.inc_chain, self.affine[self.inc_patch])

    def surface(self, P: int):
        if P not in self._surfaces:
            self._surfaces[P] = self.geo.surface(P)
        return self._surfaces[P]

    def _row_gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Per incidence row: |S(uv) - position| of its original point (the file's and the sewing's gap
        between a patch's surface image and the seam it shares), and the unit normal Su x Sv there (the
        limit normal at poles; not flipped by the face's orientation), one evaluation per patch."""
        gap = np.zeros(len(self.row_inc))
        normal = np.zeros((len(self.row_inc), 3))
        for P in range(len(self.poff) - 1):
            rows = self.prow[self.poff[P]:self.poff[P + 1]]
            if len(rows):
                s = self.surface(P)
                X = surface_points(s, self.uv[rows, 0], self.uv[rows, 1])
                gap[rows] = np.linalg.norm(X - self.pos[self.row_point[rows]], axis=1)
                n = surface_normals(s, self.uv[rows, 0], self.uv[rows, 1])
                normal[rows] = np.nan_to_num(-n if s.reversed else n)
        return gap, normal

    def cur(self, s):
        """Current position of slot s (its point, or the graph vertex it moved onto)."""
        return self.pos[self.rep[self.slot_point[s]]]


def _loop_rows(g):
    """(incidence rows in each loop's order, each incidence without its last row; offsets per loop)."""
    inc = g["incidences"]
    lp = g["loops"]
    ioff = inc["uv_offsets"]
    li = lp["incidence"].astype(np.int64)
    n = ioff[li + 1] - ioff[li] - 1  # rows per incidence without the last one
    rev = inc["reversed"][li].astype(bool)
    total = int(n.sum())
    start = np.repeat(np.where(rev, ioff[li + 1] - 1, ioff[li]), n)
    step = np.repeat(np.where(rev, -1, 1), n)
    k = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    rows = start + step * k
    per_loop = np.add.reduceat(n, lp["incidence_offsets"][:-1]) if len(li) else np.zeros(0, np.int64)
    per_loop = np.where(np.diff(lp["incidence_offsets"]) > 0, per_loop, 0)
    roff = np.zeros(len(lp["patch"]) + 1, np.int64)
    np.cumsum(per_loop, out=roff[1:])
    return rows.astype(np.int64), roff


def seamgraph(groups: dict, options: SeamGraphOptions, extent_mm: float, patches: dict | None = None,
              jobs: int = 1) -> dict:
    """Sew-artifact groups -> seamgraph-artifact groups (see the module docstring).

    ``extent_mm`` (the read stage's measure of the model) scales a relative ``max_error``.
    ``patches``: the read artifact's ``patches`` group (the surfaces, same patch indices); with it
    the cost of a removal includes the surface image of the new UV segments (the stage always
    passes it; without it the cost is the 3D distance alone). The parts that share no point and no
    patch are simplified each with a queue of its own, in up to ``jobs`` processes
    (``seamgraph_spread``), with the same result whatever ``jobs`` is.
    """
    options.validate()
    max_error = resolve_length(options.max_error, extent_mm, "seamgraph", "max_error")
    st = SimplifyState(groups, options.collapse_vertices, patches)
    heap = initial_queue(st)
    steps = simplify_parts(st, heap, max_error, jobs)
    return seamgraph_groups(groups, st, steps)


# --------------------------------------------------------------------------
# the steps and their priority queue (entries: bound, kind, slot or chain*2+flip, version, exact)


def bound_remove(st: SimplifyState, s: int) -> float:
    """Upper bound of removing slot s: the worse neighbouring segment error plus s's distance to [a, b]."""
    a, b = st.prv[s], st.nxt[s]
    # a Python float: the queue compares keys at every push and pop, numpy scalars slowly (laptop case 6.8 -> 5.4 s)
    return float(max(st.seg_err[a], st.seg_err[s]) + slot_dist(st.pos, st.rep, st.slot_point, s, a, b))


def bound_collapse(st: SimplifyState, c: int, flip: int) -> float:
    """Upper bound of collapsing chain c (one segment v-w; flip: w onto v): worst segment at v plus |v - w|."""
    f, l = int(st.coff[c]), int(st.coff[c + 1] - 1)
    v, w = st.rep[st.slot_point[f]], st.rep[st.slot_point[l]]
    if flip:
        v, w = w, v
    h = max(st.seg_err[q] if st.first[q] else st.seg_err[st.prv[q]] for q in st.ends[v])
    return float(h + np.linalg.norm(st.pos[v] - st.pos[w]))


def push_remove(st: SimplifyState, heap: list, s: int) -> None:
    """Queue the removal of interior slot s (a new version: older entries of s go stale)."""
    if st.first[s] or st.last[s] or not st.alive[s]:
        return
    st.version[s] += 1
    heapq.heappush(heap, (bound_remove(st, s), _REMOVE, int(s), int(st.version[s]), 0))


def push_collapse(st: SimplifyState, heap: list, c: int) -> None:
    """Queue both collapses of chain c when it is one segment between two distinct graph vertices."""
    if not st.collapse:
        return
    f, l = int(st.coff[c]), int(st.coff[c + 1] - 1)
    st.cversion[c] += 1
    if st.nxt[f] != l or st.rep[st.slot_point[f]] == st.rep[st.slot_point[l]]:
        return
    for flip in (0, 1):
        heapq.heappush(heap, (bound_collapse(st, c, flip), _COLLAPSE, int(c) * 2 + flip, int(st.cversion[c]), 0))


def initial_queue(st: SimplifyState) -> list:
    """The queue of the unsimplified graph: every interior point's removal, every 1-segment chain's collapse."""
    heap: list = []
    for s in np.nonzero(~(st.first | st.last))[0]:
        push_remove(st, heap, int(s))
    for c in range(len(st.coff) - 1):
        push_collapse(st, heap, c)
    if st.geo is not None:  # the UV part of every first removal, in one evaluation per patch
        q = np.flatnonzero(~(st.first | st.last))
        st.uv_val[q] = uv_costs(st, q)
        st.uv_ver[q] = st.version[q]
    return heap


def simplify(st: SimplifyState, heap: list, max_error: float, pops: list | None = None) -> int:
    """Apply queued steps in (nearly) ascending cost up to max_error, updating ``st``; -> steps applied.

    The first step beyond max_error stays queued: a later call with a larger one goes on from here.
    ``pops``: a list that gets every popped entry and what it did (``seamgraph_spread``'s journal)."""
    steps = 0
    while heap:
        entry = heapq.heappop(heap)
        bound, kind, ident, ver, is_exact = entry
        if bound > max_error:
            heapq.heappush(heap, entry)
            if pops is not None:
                pops.append((entry, ("stop",)))
            break
        if pops is not None:
            st.clock, st.event = len(pops), None
        if kind == _REMOVE:
            steps += _try_remove(st, heap, bound, ident, ver, is_exact)
        else:
            steps += _try_collapse(st, heap, bound, ident, ver, is_exact)
        if pops is not None:
            pops.append((entry, st.event))
    return steps


def _try_remove(st: SimplifyState, heap: list, bound, s, ver, is_exact) -> bool:
    """Remove slot s if its queue entry is current, its exact cost still leads and the UV loops allow it."""
    if ver != st.version[s] or not st.alive[s]:
        return False
    if not is_exact:
        nb = bound_remove(st, s)
        if nb > bound:  # stale: a neighbouring segment changed since the push
            heapq.heappush(heap, (nb, _REMOVE, s, ver, 0))
            return False
    a, b = int(st.prv[s]), int(st.nxt[s])
    if is_exact:  # measured when it was queued; nothing around s changed since (same version)
        exact, uvc = bound, st.queued_uv.pop((s, ver), 0.0)
    else:
        exact = _span_dist(st, a, b, st.cur(a), st.cur(b))
        uvc = uv_cost(st, s)
        exact = max(exact, uvc)
    if _requeue(heap, exact, bound, is_exact, _REMOVE, s, ver):
        st.queued_uv[(s, ver)] = uvc
        return False
    if (not _uv_ok(st, s, a, b) or not _fold_ok(st, s, a, b)
            or not _doubles_ok(st, [(_seg_key(st, a, b), [a])], gone_slot=s)):
        return False
    apply_remove(st, heap, s, exact, uvc)
    return True


def apply_remove(st: SimplifyState, heap: list, s: int, exact: float, uv: float = 0.0) -> None:
    """Drop slot s from its chain (its neighbours joined at error ``exact``, of which ``uv`` from
    the surface image of the new UV segments) and queue what that changes."""
    a, b = int(st.prv[s]), int(st.nxt[s])
    st.running = max(st.running, exact)
    st.err[st.slot_point[s]] = st.running
    if st.clock is not None:
        st.event = ("a", exact)
        st.err_at[st.slot_point[s]] = st.clock
    _key_drop(st, a)
    _key_drop(st, s)
    st.alive[s] = False
    st.nxt[a], st.prv[b] = b, a
    _key_add(st, a)
    st.seg_err[a] = exact
    st.seg_uv[a] = uv
    c = int(st.slot_chain[s])
    for i in st.chain_incs[c]:
        st.loop_alive[st.inc_loop[i]] -= 1
    _check_vanish(st, {int(st.inc_patch[i]) for i in st.chain_incs[c]})
    push_remove(st, heap, a)
    push_remove(st, heap, b)
    if st.first[a] and st.last[b]:
        push_collapse(st, heap, c)
    _retry_refused(st, heap, (st.rep[st.slot_point[st.coff[c]]], st.rep[st.slot_point[st.coff[c + 1] - 1]]))


def _retry_refused(st: SimplifyState, heap: list, vertices) -> None:
    """Queue again the collapses that ``_collapse_doubles_ok`` refused at these graph vertices: the loops there changed."""
    again = set()
    for x in vertices:
        again |= st.refused.pop(int(x), set())
    for c in sorted(again):
        push_collapse(st, heap, c)


def _try_collapse(st: SimplifyState, heap: list, bound, ident, ver, is_exact) -> bool:
    """Collapse chain ident // 2 (flipped: ident odd) if its queue entry is current and its exact cost leads."""
    c, flip = ident // 2, ident % 2
    if ver != st.cversion[c]:
        return False
    f, l = int(st.coff[c]), int(st.coff[c + 1] - 1)
    v, w = st.rep[st.slot_point[f]], st.rep[st.slot_point[l]]
    if flip:
        v, w = w, v
    if v == w or st.nxt[f] != l:
        return False
    if not is_exact:
        nb = bound_collapse(st, c, flip)
        if nb > bound:
            heapq.heappush(heap, (nb, _COLLAPSE, ident, ver, 0))
            return False
    if not _collapse_doubles_ok(st, v, w):  # queued again when a step changes a chain at v or w
        st.refused.setdefault(int(v), set()).add(c)
        st.refused.setdefault(int(w), set()).add(c)
        return False
    exact = collapse_cost(st, v, w)
    if _requeue(heap, exact, bound, is_exact, _COLLAPSE, ident, ver):
        return False
    apply_collapse(st, heap, v, w, exact)
    return True


def _seg_key(st: SimplifyState, a: int, b: int) -> tuple:
    """The 3D segment of slots a, b: the sorted pair of their current points."""
    x, y = int(st.rep[st.slot_point[a]]), int(st.rep[st.slot_point[b]])
    return (x, y) if x <= y else (y, x)


def _segments_at(st: SimplifyState, ends) -> list:
    """The live segments (first slot) at these chain ends."""
    return [q if st.first[q] else int(st.prv[q]) for q in ends]


def _key_drop(st: SimplifyState, a: int) -> None:
    k = _seg_key(st, a, int(st.nxt[a]))
    if k[0] != k[1]:
        st.segs[k].discard(a)


def _key_add(st: SimplifyState, a: int) -> None:
    k = _seg_key(st, a, int(st.nxt[a]))
    if k[0] != k[1]:
        st.segs.setdefault(k, set()).add(a)


def _reps(st: SimplifyState, points, moved=None) -> np.ndarray:
    """Current 3D points of ``points``, with graph vertex v already on w where ``moved`` = (v, w)."""
    r = st.rep[points]
    if moved is not None:
        r = np.where(r == moved[0], moved[1], r)
    return r


def _traversals(st: SimplifyState, slots, gone_slot: int = -1, moved=None) -> int:
    """How many times the loops that are drawn after a step run along the
    segments starting at ``slots``: one per incidence of their chain, on a
    patch not vanished, where both the loop and its patch's outer loop keep
    3 distinct 3D points (with fewer, every triangle on the loop's points
    is degenerate or a fold). The step: slot ``gone_slot`` removed, or
    graph vertex v moved onto w, ``moved`` = (v, w)."""
    n = 0
    for a in slots:
        for i in st.chain_incs[int(st.slot_chain[a])]:
            P, lp = int(st.inc_patch[i]), int(st.inc_loop[i])
            if st.vanished[P] or _loop_points(st, lp, gone_slot, moved) < 3:
                continue
            outer = int(st.patch_loff[P])
            if outer != lp and st.loop_outer[outer] and _loop_points(st, outer, gone_slot, moved) < 3:
                continue
            n += 1
    return n


def _loop_points(st: SimplifyState, lp: int, gone_slot: int, moved) -> int:
    """Distinct 3D points of loop lp after the step (``seamgraph_kernels.loop_points``)."""
    mv, mw = (-1, -1) if moved is None else (int(moved[0]), int(moved[1]))
    return loop_points(st.loop_roff, st.loop_rows, int(lp), st.alive, st.row_slot, st.row_point, st.rep,
                       int(gone_slot), mv, mw)


def _doubles_ok(st: SimplifyState, new_segments, gone_slot: int = -1, moved=None) -> bool:
    """The step makes no 3D segment non-manifold: where a new segment
    (a key, the slots that will start it) lands on a segment that is already
    there, the loops tessellated afterwards may run along it at most twice
    in all (or no more often than one side alone did before: a seam of three
    patches stays). Without this a circle down to two points is a diameter
    run twice by both its patches, and welded it has four triangles (wheel
    rim at 1e-2 x size: patches 195 and 198 along points 258-259)."""
    for k, slots in new_segments:
        there = [a for a in st.segs.get(k, ()) if a not in slots]
        if not there:
            continue
        after = _traversals(st, there + list(slots), gone_slot, moved)
        if after > max(2, _traversals(st, there), _traversals(st, slots)):
            return False
    return True


def _collapse_doubles_ok(st: SimplifyState, v, w) -> bool:
    """``_doubles_ok`` and ``_contacts_ok`` for moving graph vertex v onto w."""
    moved = (v, w)
    keys: dict = {}
    for a in _segments_at(st, st.ends[v]):
        x, y = (int(r) for r in _reps(st, st.slot_point[[a, st.nxt[a]]], moved))
        if x != y:
            keys.setdefault((min(x, y), max(x, y)), []).append(a)
    return _doubles_ok(st, list(keys.items()), moved=moved) and _contacts_ok(st, v, w)


def _contacts_ok(st: SimplifyState, v, w) -> bool:
    """Two patches that share no seam may come to touch, after the collapse,
    only along segments both their loops run (a vanished fillet's two sides
    meeting) or at one point: at two points apart from such segments both
    may triangulate the chord between them, and welded it has four
    triangles (wheel rim at 5e-2 x size, where the allowed error passes the
    rim's 24 mm thickness: the top and bottom faces of a slot met at the
    slot's corners, and both drew the chord between two corners)."""
    near = []
    for x in (v, w):
        ps = set()
        for q in st.ends[x]:
            for i in st.chain_incs[int(st.slot_chain[q])]:
                if not st.vanished[st.inc_patch[i]]:
                    ps.add(int(st.inc_patch[i]))
        near.append(ps)
    pairs = [(a, b) for a in sorted(near[0] - near[1]) for b in sorted(near[1] - near[0])
             if b not in st.adjacent[a]]
    if not pairs:
        return True
    touch = {P: _patch_touch(st, P, (v, w)) for P in {x for pr in pairs for x in pr}}
    N = len(st.rep)
    return not any(touch_apart(*touch[a], *touch[b], N) for a, b in pairs)


def _patch_touch(st: SimplifyState, P: int, moved):
    """Patch P's live 3D points and 3D segments (``seamgraph_kernels.patch_touch``:
    sorted arrays, segments as keys), v on w where ``moved`` = (v, w).  Loops
    with fewer than 3 live points draw nothing and do not count.  All loops at
    once: this runs for every collapse that brings two patches near each other."""
    v, w = moved
    return patch_touch(st.loop_roff, st.loop_rows, int(st.patch_loff[P]), int(st.patch_loff[P + 1]), st.alive,
                       st.row_slot, st.row_point, st.rep, int(v), int(w))


def collapse_cost(st: SimplifyState, v, w) -> float:
    """Exact cost of moving graph vertex v onto w: the worst original point's distance to its moved segment."""
    W = st.pos[w]
    exact = 0.0
    for q in st.ends[v]:
        if st.first[q]:
            a, b = q, int(st.nxt[q])
            other = st.cur(b) if st.rep[st.slot_point[b]] != v else W
            exact = max(exact, _span_dist(st, a, b, W, other))
        else:
            a, b = int(st.prv[q]), q
            other = st.cur(a) if st.rep[st.slot_point[a]] != v else W
            exact = max(exact, _span_dist(st, a, b, other, W))
    return exact


def apply_collapse(st: SimplifyState, heap: list, v, w, exact: float) -> None:
    """Move graph vertex v onto w (at error ``exact``), re-measure the segments at v, queue what that changes."""
    st.running = max(st.running, exact)
    moved = st.ends.pop(v)
    for a in _segments_at(st, moved):
        _key_drop(st, a)
    st.err[v] = st.running
    st.parent[v] = w
    if st.clock is not None:
        st.event = ("a", exact)
        st.err_at[v] = st.clock
    st.rep[st.rep == v] = w
    for a in _segments_at(st, moved):
        _key_add(st, a)
    st.ends[w].extend(moved)
    # new segment errors (now that the move is done)
    touched = set()
    for q in moved:
        a, b = (q, int(st.nxt[q])) if st.first[q] else (int(st.prv[q]), q)
        # the UV segments do not change (v keeps its UV corner): their surface image's cost stays
        st.seg_err[a] = max(_span_dist(st, a, b, st.cur(a), st.cur(b)), st.seg_uv[a])
        touched.add(int(st.slot_chain[q]))
    pats = set()
    for cc in sorted(touched):
        lo, hi = int(st.coff[cc]), int(st.coff[cc + 1] - 1)
        if not st.last[st.nxt[lo]]:
            push_remove(st, heap, int(st.nxt[lo]))
        if not st.first[st.prv[hi]]:
            push_remove(st, heap, int(st.prv[hi]))
        push_collapse(st, heap, cc)
        pats.update(int(st.inc_patch[i]) for i in st.chain_incs[cc])
    _check_vanish(st, pats)
    _retry_refused(st, heap, (v, w))


def seamgraph_groups(groups: dict, st: SimplifyState, steps: int) -> dict:
    """The seamgraph artifact's groups: the sew groups plus point errors/parents, vanish errors and loop rows."""
    g = groups
    pa = g["patches"]
    return {
        "patches": dict(face_id=pa["face_id"], instance=pa["instance"], reversed=pa["reversed"],
                        flipped=pa["flipped"], two_sided=pa["two_sided"],
                        domain=pa["domain"], loop_offsets=pa["loop_offsets"], vanish_error=st.vanish_err),
        "loops": dict(patch=g["loops"]["patch"], outer=g["loops"]["outer"],
                      row=st.loop_rows, row_offsets=st.loop_roff,
                      row_point=st.row_point[st.loop_rows],
                      row_end=(st.first | st.last)[st.row_slot[st.loop_rows]].astype(np.uint8)),
        "points": dict(position=st.pos, graph_vertex=g["points"]["graph_vertex"], error=st.err,
                       parent=st.parent),
        "chains": dict(point=g["chains"]["point"], point_offsets=g["chains"]["point_offsets"],
                       degenerate=g["chains"]["degenerate"]),
        "incidences": dict(chain=g["incidences"]["chain"], patch=g["incidences"]["patch"],
                           loop=g["incidences"]["loop"], reversed=g["incidences"]["reversed"],
                           uv=g["incidences"]["uv"], uv_offsets=g["incidences"]["uv_offsets"],
                           gap_mm=g["incidences"]["gap_mm"]),
        "info": dict(chord_tol_mm=g["info"]["chord_tol_mm"], steps=np.array([steps], np.int64)),
    }


def _requeue(heap, exact, key, is_exact, kind, ident, ver) -> bool:
    """Lazy evaluation: when the exact cost of the popped step exceeds the
    next key in the queue (its part's own queue: ``seamgraph_spread``), put
    the step back with its exact cost as key."""
    if is_exact and exact <= key:
        return False
    if heap and exact > heap[0][0]:
        heapq.heappush(heap, (exact, kind, ident, ver, 1))
        return True
    return False


def _uv_ok(st: SimplifyState, s, a, b) -> bool:
    """No other current UV point of any live patch on the chain inside triangle (a, s, b)."""
    excl = np.array([st.slot_point[a], st.slot_point[s], st.slot_point[b]], dtype=np.int64)
    return uv_clear(st.cinc, st.cinc_off, int(st.slot_chain[s]), st.inc_patch, st.vanished, st.ioff, st.coff,
                    st.prow, st.poff, st.uv, st.alive, st.row_slot, st.row_point, excl, a, s, b)


def _fold_ok(st: SimplifyState, s, a, b) -> bool:
    """No live patch on the chain folded by the new chord a-b (``seamgraph_kernels.fold_in_lens``)."""
    if st.geo is None:
        return True
    excl = np.array([st.slot_point[a], st.slot_point[s], st.slot_point[b]], dtype=np.int64)
    return fold_free(st.cinc, st.cinc_off, int(st.slot_chain[s]), st.inc_patch, st.vanished, st.ioff, st.coff,
                     st.prow, st.poff, st.inc_reversed, st.uv, st.alive, st.row_slot, st.row_point, st.rep, st.pos,
                     st.row_normal, excl, a, b, st.cur(a), st.cur(b))


def _check_vanish(st: SimplifyState, patches) -> None:
    """Mark the patches whose outer loop is below 3 points or on one 3D point as vanished at the running error."""
    for P in sorted(patches):
        if st.vanished[P]:
            continue
        outer = int(st.patch_loff[P])  # the outer loop comes first
        if outer == int(st.patch_loff[P + 1]) or not st.loop_outer[outer]:
            continue
        if st.loop_alive[outer] < 3:
            st.vanished[P] = True
        elif on_one_point(st.loop_rows[st.loop_roff[outer]:st.loop_roff[outer + 1]], st.alive, st.row_slot,
                          st.rep, st.row_point):
            st.vanished[P] = True
        if st.vanished[P]:
            st.vanish_err[P] = st.running
            if st.clock is not None:
                st.vanish_at[P] = st.clock


def summary(groups: dict, attrs: dict) -> dict:
    """Counts for ``nmcompile info`` of a seamgraph artifact."""
    err = groups["points"]["error"]
    fin = err[np.isfinite(err)]
    lo = float(fin.min()) if len(fin) else 0.0
    hi = float(fin.max()) if len(fin) else 0.0
    out = dict(vertices=int(len(err)), seam_edges=int((groups["chains"]["degenerate"] == 0).sum()),
               min_error_mm=lo, max_error_mm=hi,
               patches=int(len(groups["patches"]["face_id"])),
               vanishing_patches=int(np.isfinite(groups["patches"]["vanish_error"]).sum()))
    levels = {}
    for e in ([0.0] + [float(x) for x in np.geomspace(max(lo, hi * 1e-4, 1e-300), hi, 4)] if hi > 0 else [0.0]):
        levels[f"{e:.6g}"] = cut(groups, e)["vertices"]
    out["vertices_at_error_mm"] = levels
    return out


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: SeamGraphOptions, ctx=None) -> StageData:
    """The multiresolution Seam Graph of the sew stage's result (surfaces from the read stage's)."""
    sw = inputs["sew"]
    groups = seamgraph(sw.groups, options, sw.attrs["extent_mm"], inputs["read"].groups["patches"],
                       jobs=getattr(ctx, "jobs", 1) or 1)
    err = groups["points"]["error"]
    fin = err[np.isfinite(err)]
    attrs = dict(source_file=sw.attrs.get("source_file", ""), bbox_mm=sw.attrs["bbox_mm"],
                 extent_mm=sw.attrs["extent_mm"], chord_tol_mm=float(sw.attrs["chord_tol_mm"]),
                 min_error_mm=float(fin.min()) if len(fin) else 0.0,
                 max_error_mm=float(fin.max()) if len(fin) else 0.0,
                 steps=int(groups["info"]["steps"][0]))
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    return {k: data.attrs[k] for k in ("chord_tol_mm", "max_error_mm", "min_error_mm", "steps")}


STAGE = Stage(name="seamgraph", schema="nmcompile.seamgraph", inputs=("sew", "read"), options=SeamGraphOptions, run=run,
              stats=stats, help="Multiresolution Seam Graph: point errors for crack-free cuts at any error.")
