"""Stage 2, polyline: every trimming edge as a 3D polyline with a proven chord bound.

Each edge's 3D curve becomes a polyline whose Hausdorff distance to the exact
curve is at most ``chord_tol`` (mm), and every edge use gets the matching UV
polyline on its patch, vertex for vertex at the same curve parameters
(``schemas/nmcompile.polyline-1.2.json``).

Example::

    from nmcompile.read import read
    from nmcompile.polyline import polyline, PolylineOptions
    r = read("model.step")
    g = polyline(r.groups, PolylineOptions(chord_tol="1e-4x"), r.attrs["extent_mm"])
    g["edges"]["points"][g["edges"]["point_offsets"][7]:g["edges"]["point_offsets"][8]]

How the bound is proven
-----------------------
The part of the edge curve inside its range is split at its interior knots
into Bezier pieces (homogeneous control points, obtained exactly by
interpolating the homogeneous curve at p+1 Chebyshev nodes of the piece; a
polynomial of degree p is determined by p+1 values, the Bernstein collocation
matrix is inverted once per degree). All pieces of all edges of one degree
are then refined together, vectorized: a piece is accepted when a bound B on
the distance between the curve piece and its chord is <= chord_tol,
otherwise it is split in two by de Casteljau (homogeneous, exact). The bound
is the smaller of

* convex hull: the piece lies in the convex hull of its (Euclidean) control
  points (positive weights), the distance to the chord segment is convex, so
  the curve is within ``max_i dist(P_i, chord)``; and every point of the chord
  is within the same distance of the curve (the curve crosses every plane
  normal to the chord, inside that tube), so this bounds the Hausdorff
  distance both ways;
* second derivative (polynomial pieces only): ``|C(s) - L(s)| <= max|C''| / 8``
  on [0, 1] with ``max|C''| <= p (p-1) max_i |P_i - 2 P_i+1 + P_i+2|``
  (the hodograph's control polygon); exact for parabolas, where the hull
  bound is twice too large.

Polyline vertices are the exact curve points at the piece ends (evaluated by
``nurbs.curve_points``), UV vertices the pcurve at the same parameters.
Because some files carry a tangential parameter slip between pcurve and 3D
curve (S(pcurve(t)) up to 3.7e-3 mm from C(t) on repatch_hpdc), 3D positions
always come from the 3D curve, never from the surface.

UV chords
---------
The tessellator triangulates each patch in (u, v) with the UV polylines as
constraints and puts the triangles on S(u, v), so the mesh follows the
surface image S((1-s) uv_a + s uv_b) of each UV chord, not the 3D chord. The
statement kept is: on every use of every non-degenerate edge, the surface
image of each UV chord is within ``chord_tol`` of the exact 3D curve (beyond
the file's own gap between S(pcurve) and the curve at the chord's two ends).
Distance to the *curve*, not to the 3D chord: the curve is part of the
trimmed face, so a point of S(UV chord) outside the trim is then within
chord_tol of the trimmed face (the 3D chord would add its own chord_tol).
It is sampled, not proven: the image at 9 points (s = k/8) against the curve
piece as a 16-segment polyline (exact points of its Bezier form); a piece
whose inner samples exceed the end gaps by more than 0.97 chord_tol (the
margin covers the peak of a bulge between samples, <= 1.6 %) is bisected
(de Casteljau, 3D bound re-checked), for all uses of the edge at once: the
new vertex is shared by the 3D polyline and every UV side. Chords along
which S is affine in the parameter (affine patches; iso lines in a direction
of degree 1 with equal weights: plane, cylinder and cone lines) are not
sampled: their image is the straight chord between the images of the ends,
within the 3D bound plus the end gaps. At most 16 rounds; what was measured
is recorded (``edges/uv_dist``, ``info/uv_chord_max_mm``, ``uv_gap_max_mm``,
``uv_points``, ``uv_rounds``; attributes ``uv_chord_max_mm`` and
``uv_points``).

Measured (chord_tol 1e-4x, before -> after): surface image of a UV chord at
most 4.21 -> 0.94 chord_tol on race_car_nose (16 points added to 8,730),
2.94 -> 1.07 (gap 1.07) on repatch_hpdc (9 added to 4,010), 0.65 / 0.57 /
0.97 on wheel_rim / laptop_case / tail_section (none added). CPU time of the
stage 1.2-2x (wheel_rim 0.37 -> 0.95 s, race_car_nose 0.44 -> 0.72 s;
laptop_case about 1.0x: its chords are mostly plane and cylinder lines).

Contributor notes
-----------------
* Measured on the 11 shared models + samples (chord_tol 1e-4x): the hull
  bound alone gives 1.00-1.12x the vertices of min(hull, second
  derivative) (bearing 1.12, lens 1.06, others <= 1.03); the second
  derivative bound alone cannot handle rational pieces (circles are the most
  common curves). Dense sampling (>= 1000 samples per edge) finds the worst
  polyline at 57-99.8% of chord_tol per model (0 on the all-line PCB): the
  bound is tight where it matters.
* Bezier extraction by Boehm knot insertion would be exact too, but needs a
  Python loop over knots per edge; collocation at Chebyshev nodes is one
  vectorized evaluation per edge and its conditioning (degree <= 12 here) is
  far below the margin (1e-9 relative) kept on the accept test.
* A UV criterion in parameter space (extra vertices where a pcurve bulges
  from its UV chord by more than 1e-3 of the patch's parameter box) was
  tried and dropped: it fixed none of the 4 patches whose UV loops are not
  simple at the finest level (headband 243/260, race car 17, laptop 676:
  crossing or touching pcurves in the files themselves) and made the laptop
  case 4x slower. The criterion kept (section "UV chords") is in 3D, on the
  surface image, in mm against chord_tol.
* A degenerate (pole) edge is one 3D point (its vertex) stored twice, with
  the UV segment between its pcurve's ends.
* Default ``chord_tol = "1e-4x"`` (1e-4 of the bounding-box diagonal): about
  220 vertices on a circle of diameter = the model size, 22 on one a
  hundredth of it. An absolute value in mm is given as a number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar
from math import comb

import numpy as np

from .errors import BadInputError, OptionsError
from .options import StageOptions, option
from .scale import resolve_length
from .stage import Stage, StageData
from .model import ReadModel
from .nurbs import Curve, curve_derivs, curve_points, surface_points

__all__ = ["PolylineOptions", "polyline", "summary", "STAGE"]

MAX_DEPTH = 48  # bisections of one Bezier piece (2^-48 of its parameter span)
ACCEPT_MARGIN = 1e-9  # relative safety margin on the accept test


@dataclass(frozen=True)
class PolylineOptions(StageOptions):
    """Options of the polyline stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "polyline"
    chord_tol: str = option("1e-4x", "Max distance polyline-curve: mm, or a multiple of the model's extent ('1e-4x').",
                            kind="length")


# --------------------------------------------------------------------------
# Bezier extraction and refinement


_INV_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _collocation(p: int):
    """Chebyshev nodes on [0,1] and the inverse Bernstein collocation matrix."""
    if p not in _INV_CACHE:
        s = 0.5 * (1.0 - np.cos(np.pi * (np.arange(p + 1) + 0.5) / (p + 1)))
        M = np.array([[comb(p, j) * si ** j * (1 - si) ** (p - j) for j in range(p + 1)] for si in s])
        _INV_CACHE[p] = (s, np.linalg.inv(M))
    return _INV_CACHE[p]


def _bezier_pieces(c: Curve, r0: float, r1: float):
    """Homogeneous Bezier pieces (K, p+1, 4) of c on [r0, r1] and their ranges (K, 2)."""
    p = c.degree
    k = c.knots
    inner = np.unique(k[(k > r0) & (k < r1)])
    brk = np.concatenate([[r0], inner, [r1]])
    # drop pieces shorter than 1e-13 of the range (knots a rounding apart)
    keep = np.concatenate([[True], np.diff(brk) > 1e-13 * (r1 - r0)])
    keep[-1] = True
    brk = brk[keep]
    if len(brk) > 2 and brk[-1] - brk[-2] <= 1e-13 * (r1 - r0):
        brk = np.delete(brk, -2)
    a, b = brk[:-1], brk[1:]
    s, Minv = _collocation(p)
    t = (a[:, None] + (b - a)[:, None] * s[None, :]).ravel()
    lift = Curve(p, k, np.concatenate([c.Pw, np.ones((c.n_poles, 1))], axis=1)) if c.dim == 3 else None
    H = curve_derivs(lift, t, 0)[0][:, :4].reshape(len(a), p + 1, 4)  # homogeneous values
    B = np.einsum("ij,kjd->kid", Minv, H)
    return B, np.stack([a, b], axis=1)


def _bound(B: np.ndarray) -> np.ndarray:
    """Upper bound of the Hausdorff distance between each piece and its chord."""
    w = B[..., 3:]
    P = B[..., :3] / w
    A, E = P[:, :1], P[:, -1:]
    d = E - A
    dd = np.einsum("kid,kid->ki", d, d)
    t = np.einsum("kid,kid->ki", P - A, d) / np.where(dd > 0, dd, 1.0)
    t = np.clip(t, 0.0, 1.0)
    hull = np.linalg.norm(P - (A + t[..., None] * d), axis=2).max(axis=1)
    p = B.shape[1] - 1
    if p >= 2:
        poly = np.all(np.abs(w[:, :, 0] - w[:, :1, 0]) <= 1e-14 * np.abs(w[:, :1, 0]), axis=1)
        d2 = np.linalg.norm(P[:, 2:] - 2 * P[:, 1:-1] + P[:, :-2], axis=2).max(axis=1) * (p * (p - 1) / 8.0)
        hull = np.where(poly, np.minimum(hull, d2), hull)
    return hull


def _bezier_points(B: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points (K, len(s), 3) of the pieces B at the piece parameters s in [0, 1] (exact curve points)."""
    p = B.shape[1] - 1
    M = np.array([comb(p, j) * s ** j * (1 - s) ** (p - j) for j in range(p + 1)]).T  # (n+1, p+1)
    H = np.einsum("sj,kjd->ksd", M, B)
    return H[..., :3] / H[..., 3:]


def _split(B: np.ndarray):
    """de Casteljau at s = 1/2: left and right halves (homogeneous)."""
    p = B.shape[1] - 1
    L = np.empty_like(B)
    R = np.empty_like(B)
    W = B.copy()
    L[:, 0] = W[:, 0]
    R[:, p] = W[:, p]
    for r in range(1, p + 1):
        W = 0.5 * (W[:, :-1] + W[:, 1:])
        L[:, r] = W[:, 0]
        R[:, p - r] = W[:, -1]
    return L, R


def _refine(B: np.ndarray, rng: np.ndarray, owner: np.ndarray, tol: float, scale: np.ndarray):
    """Split pieces until their bound is <= tol. Returns (pieces, ranges, owners, bounds, failed owners)."""
    out_B, out_r, out_o, out_b = [], [], [], []
    failed = np.zeros(0, dtype=np.int64)
    for depth in range(MAX_DEPTH + 1):
        if len(B) == 0:
            break
        bnd = _bound(B)
        ok = bnd + ACCEPT_MARGIN * scale[owner] <= tol
        if depth == MAX_DEPTH:
            failed = np.unique(owner[~ok])
            ok[:] = True
        out_B.append(B[ok])
        out_r.append(rng[ok])
        out_o.append(owner[ok])
        out_b.append(bnd[ok])
        B, rng, owner = B[~ok], rng[~ok], owner[~ok]
        if len(B) == 0:
            break
        Lb, Rb = _split(B)
        mid = 0.5 * (rng[:, 0] + rng[:, 1])
        B = np.concatenate([Lb, Rb])
        rng = np.concatenate([np.stack([rng[:, 0], mid], 1), np.stack([mid, rng[:, 1]], 1)])
        owner = np.concatenate([owner, owner])
    if not out_r:
        return B[:0], np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), failed
    return np.concatenate(out_B), np.concatenate(out_r), np.concatenate(out_o), np.concatenate(out_b), failed


def _refine_3d(B, rng, own, tol, scale):
    """_refine, raising when an edge does not reach the bound: [pieces, ranges, owners, bounds]."""
    Bk, r, o, b, failed = _refine(B, rng, own, tol, scale)
    if len(failed):
        raise BadInputError(f"polyline: edge {int(failed[0])}: chord bound {tol:g} mm not reached "
                            f"after {MAX_DEPTH} bisections ({len(failed)} such edges)")
    return [Bk, r, o, b]


# --------------------------------------------------------------------------
# UV chords: the surface image of each UV chord against the exact 3D curve

UV_SAMPLES = 8  # intervals of a UV chord sampled on the surface (its 7 inner points and both ends)
CURVE_SAMPLES = 16  # the exact curve of a piece as a polyline of this many segments (measure of distance)
MIN_CHORD_TOL = 1e-6  # x extent: 100x finer than the default, 10x its points
UV_ACCEPT = 0.97  # accept an excess <= UV_ACCEPT * chord_tol (the sampling misses <= 1.6% of a bulge)
UV_ROUNDS = 16  # bisection rounds of the UV criterion at most
_ROWS = 4096  # rows per chunk of the distance computation


def _groups(keys: np.ndarray):
    """(order, [(key, slice of order)]) of equal keys: one vectorized evaluation per key."""
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    cut = np.flatnonzero(np.diff(k)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(k)]])
    return order, [(int(k[a]), slice(int(a), int(b))) for a, b in zip(starts, ends)] if len(k) else []


def _polyline_dist(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distances (R, s) of the points X (R, s, 3) to the polylines C (R, m+1, 3), row by row: to the
    two segments at the nearest vertex of C (C samples a smooth curve densely; elsewhere an upper bound)."""
    out = np.empty(X.shape[:2])
    m = C.shape[1] - 1
    for a in range(0, len(X), _ROWS):
        x, c = X[a:a + _ROWS], C[a:a + _ROWS]
        cc = np.einsum("rmd,rmd->rm", c, c)
        d2 = cc[:, None] - 2 * np.einsum("rsd,rmd->rsm", x, c)  # |x - c|^2 - |x|^2
        j = np.argmin(d2, axis=2)  # (r, s)
        best = None
        for k0 in (np.maximum(j - 1, 0), np.minimum(j, m - 1)):
            A = np.take_along_axis(c, k0[..., None], axis=1)  # (r, s, 3)
            D = np.take_along_axis(c, k0[..., None] + 1, axis=1) - A
            W = x - A
            dd = np.einsum("rsd,rsd->rs", D, D)
            t = np.clip(np.einsum("rsd,rsd->rs", W, D) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
            W -= t[..., None] * D
            e = np.einsum("rsd,rsd->rs", W, W)
            best = e if best is None else np.minimum(best, e)
        out[a:a + _ROWS] = np.sqrt(best)
    return out


class _UVChords:
    """Samples of S(UV chord) of the uses of edges against the edges' exact 3D curves."""

    def __init__(self, m: ReadModel, groups: dict):
        self.m = m
        loop_of_use = np.repeat(np.arange(m.n_loops), np.diff(groups["loops"]["use_offsets"]))
        self.use_patch = groups["loops"]["patch"][loop_of_use].astype(np.int64)
        ue = np.asarray(m.use_edge, np.int64)
        self.by_edge = np.argsort(ue, kind="stable")
        self.uoff = np.zeros(m.n_edges + 1, np.int64)
        np.cumsum(np.bincount(ue, minlength=m.n_edges), out=self.uoff[1:])
        self.affine, self.lin_u, self.lin_v = linear_patches(groups["patches"])
        self._pc: dict = {}
        self._sf: dict = {}

    def uses(self, e: int) -> np.ndarray:
        return self.by_edge[self.uoff[e]:self.uoff[e + 1]]

    def pcurve(self, j: int) -> Curve:
        if j not in self._pc:
            pc = self.m.pcurve(j)
            if pc.dim != 2:
                raise BadInputError(f"polyline: use {j} (edge {int(self.m.use_edge[j])}): "
                                    f"pcurve has dimension {pc.dim}")
            self._pc[j] = pc
        return self._pc[j]

    def _surface(self, P: int):
        if P not in self._sf:
            self._sf[P] = self.m.surface(P)
        return self._sf[P]

    def distances(self, UVa: np.ndarray, UVb: np.ndarray, patch: np.ndarray, C: np.ndarray):
        """Distances (R, UV_SAMPLES + 1) of the surface image of the UV chords [UVa, UVb] on ``patch``
        to the curve pieces C (R, m+1, 3); and which rows were sampled. Chords along which the surface
        is an affine map of the parameter (affine patches; iso lines in a direction of degree 1 with
        equal weights) are not sampled: their image is the 3D chord between the images of the ends."""
        du, dv = UVb[:, 0] - UVa[:, 0], UVb[:, 1] - UVa[:, 1]
        straight = self.affine[patch] | ((du == 0) & self.lin_v[patch]) | ((dv == 0) & self.lin_u[patch])
        d = np.zeros((len(patch), UV_SAMPLES + 1))
        rows = np.flatnonzero(~straight)
        s = np.linspace(0.0, 1.0, UV_SAMPLES + 1)
        UV = UVa[rows, None] + (UVb - UVa)[rows, None] * s[None, :, None]  # (r, S+1, 2)
        X = np.empty((len(rows), UV_SAMPLES + 1, 3))
        order, groups = _groups(patch[rows])
        for P, sl in groups:
            q = order[sl]
            X[q] = surface_points(self._surface(P), UV[q, :, 0].ravel(), UV[q, :, 1].ravel()).reshape(len(q), -1, 3)
        d[rows] = _polyline_dist(X, C[rows])
        return d, ~straight


def linear_patches(pa: dict):
    """Per patch: S is affine in (u, v); S is affine in v along every iso-u line; in u along iso-v."""
    du, dv = pa["degree_u"], pa["degree_v"]
    nu, nv = pa["n_poles_u"].astype(np.int64), pa["n_poles_v"].astype(np.int64)
    off, Pw = pa["poles_offsets"], pa["poles"]
    w = Pw[:, 3]
    pid = np.repeat(np.arange(len(du)), np.diff(off))
    k = np.arange(len(w)) - off[pid]  # pole index iu * nv + iv in its patch
    # degree 1 with two poles in v: linear along v when each row's two weights agree (likewise u)
    lin_v = (dv == 1) & (nv == 2)
    lin_u = (du == 1) & (nu == 2)
    odd = (k % np.maximum(nv[pid], 1) == 1) & lin_v[pid]
    bad = np.zeros(len(du), bool)
    np.logical_or.at(bad, pid[odd], w[np.flatnonzero(odd)] != w[np.flatnonzero(odd) - 1])
    lin_v &= ~bad
    second = (k >= nv[pid]) & lin_u[pid]
    bad = np.zeros(len(du), bool)
    idx = np.flatnonzero(second)
    np.logical_or.at(bad, pid[idx], w[idx] != w[idx - nv[pid[idx]]])
    lin_u &= ~bad
    # affine: bilinear, equal weights, a parallelogram of poles
    aff = lin_u & lin_v
    i = np.flatnonzero(aff)
    o = off[i]
    E = Pw[:, :3] / Pw[:, 3:]
    skew = np.linalg.norm(E[o] + E[o + 3] - E[o + 1] - E[o + 2], axis=1)
    size = np.linalg.norm(E[o + 3] - E[o], axis=1) + np.linalg.norm(E[o + 2] - E[o + 1], axis=1)
    aff[i] = (skew <= 1e-12 * size) & (w[o] == w[o + 3])
    return aff, lin_u, lin_v


def _assemble(pieces: dict):
    """All pieces in edge order: ranges, owners, bounds, degree and index in ``pieces``."""
    if not pieces:
        z = np.zeros(0, np.int64)
        return np.zeros((0, 2)), z, np.zeros(0), z, z
    r = np.concatenate([q[1] for q in pieces.values()])
    o = np.concatenate([q[2] for q in pieces.values()])
    b = np.concatenate([q[3] for q in pieces.values()])
    deg = np.concatenate([np.full(len(q[1]), p, np.int64) for p, q in pieces.items()])
    idx = np.concatenate([np.arange(len(q[1])) for q in pieces.values()])
    order = np.lexsort((r[:, 0], o))
    return r[order], o[order], b[order], deg[order], idx[order]


def _refine_uv(pieces: dict, uvc: _UVChords, edge_range: np.ndarray, tol: float, scale: np.ndarray):
    """Bisect the pieces whose UV chords' surface image strays beyond the bound (the 3D bound kept).

    -> (pieces in edge order as _assemble gives them, UV polyline of every use of a non-degenerate
    edge {use: (n, 2)}, per edge the largest sampled distance and the largest end gap over its
    uses, rounds that split something)."""
    E = len(edge_range)
    check = np.zeros(E, bool)
    for q in pieces.values():
        check[q[2]] = True
    uv: dict = {}
    edge_d, edge_g = np.zeros(E), np.zeros(E)
    rounds = 0
    c_samples = np.linspace(0.0, 1.0, CURVE_SAMPLES + 1)
    for rnd in range(UV_ROUNDS + 1):
        r, o, b, deg, idx = asm = _assemble(pieces)
        n_pieces = np.bincount(o, minlength=E)
        poff = np.zeros(E + 1, np.int64)
        np.cumsum(n_pieces, out=poff[1:])
        edges = np.flatnonzero(check)
        if not len(edges):
            break
        # UV polylines of the uses of the edges to check: pcurve at the piece ends
        ua, ub, rp, patch = [], [], [], []
        for e in edges:
            q0, q1 = poff[e], poff[e + 1]
            t = np.append(r[q0:q1, 0], r[q1 - 1, 1])
            t[0], t[-1] = edge_range[e]
            for j in uvc.uses(e):
                uv[int(j)] = p = curve_points(uvc.pcurve(int(j)), t)
                ua.append(p[:-1])
                ub.append(p[1:])
                rp.append(np.arange(q0, q1))
                patch.append(np.full(q1 - q0, uvc.use_patch[j]))
        if not rp:
            break
        row_piece = np.concatenate(rp)
        # the exact curve over each piece to check, as a fine polyline (Bezier form, no re-evaluation)
        sel = np.unique(row_piece)
        C = np.empty((len(r), CURVE_SAMPLES + 1, 3))
        for p in np.unique(deg[sel]):
            k = sel[deg[sel] == p]
            C[k] = _bezier_points(pieces[int(p)][0][idx[k]], c_samples)
        d, sampled = uvc.distances(np.concatenate(ua), np.concatenate(ub), np.concatenate(patch), C[row_piece])
        gap = np.maximum(d[:, 0], d[:, -1])
        excess = np.maximum(d[:, 1:-1].max(axis=1) - gap, 0.0)
        edge_d[edges] = edge_g[edges] = 0.0
        row_edge = o[row_piece][sampled]
        np.maximum.at(edge_d, row_edge, d[sampled].max(axis=1))
        np.maximum.at(edge_g, row_edge, gap[sampled])
        bad = np.zeros(len(r), bool)
        np.logical_or.at(bad, row_piece, excess > UV_ACCEPT * tol)
        check[:] = False
        if rnd == UV_ROUNDS or not bad.any():
            break
        rounds += 1
        check[o[bad]] = True
        for p in np.unique(deg[bad]):
            split = idx[bad & (deg == p)]
            Bq, rq, oq, _ = (a[split] for a in pieces[int(p)])
            L, Rt = _split(Bq)
            mid = 0.5 * (rq[:, 0] + rq[:, 1])
            new = _refine_3d(np.concatenate([L, Rt]),
                             np.concatenate([np.stack([rq[:, 0], mid], 1), np.stack([mid, rq[:, 1]], 1)]),
                             np.concatenate([oq, oq]), tol, scale)
            keep = np.ones(len(pieces[int(p)][1]), bool)
            keep[split] = False
            pieces[int(p)] = [np.concatenate([a[keep], n]) for a, n in zip(pieces[int(p)], new)]
    return asm, uv, edge_d, edge_g, rounds


# --------------------------------------------------------------------------
# the stage


def polyline(groups: dict, options: PolylineOptions, extent_mm: float) -> dict:
    """Read-artifact groups -> polyline-artifact groups (see the module docstring).

    ``extent_mm`` (the read stage's measure of the model) scales a relative
    ``chord_tol``. The resolved tolerance in mm is returned as
    ``groups["info"]["chord_tol_mm"]`` (one value), so later stages need
    nothing but the groups.
    """
    options.validate()
    m = ReadModel(groups)
    tol = resolve_length(options.chord_tol, extent_mm, "polyline", "chord_tol")
    if not tol >= MIN_CHORD_TOL * extent_mm:  # points grow as 1/sqrt(tol), and every later stage with them
        raise OptionsError(f"polyline: chord_tol {options.chord_tol} ({tol:.3g} mm) is finer than "
                           f"{MIN_CHORD_TOL:g}x the model's extent ({MIN_CHORD_TOL * extent_mm:.3g} mm)")
    E = m.n_edges
    e = groups["edges"]
    vpos = groups["vertices"]["position"]

    # Bezier pieces of every non-degenerate edge, grouped by degree
    curves = [None] * E
    by_deg: dict[int, list] = {}
    for i in range(E):
        if m.edge_degenerate[i]:
            continue
        c = m.edge_curve(i)
        curves[i] = c
        if c.dim != 3:
            raise BadInputError(f"polyline: edge {i}: 3D curve has dimension {c.dim}")
        if np.any(c.Pw[:, 3] <= 0):
            raise BadInputError(f"polyline: edge {i}: non-positive weights, no chord bound possible")
        r0, r1 = m.edge_range[i]
        if not r1 > r0:
            raise BadInputError(f"polyline: edge {i}: empty parameter range [{r0}, {r1}]")
        B, rng = _bezier_pieces(c, float(r0), float(r1))
        by_deg.setdefault(c.degree, []).append((i, B, rng))

    scale = np.ones(E)
    for i in range(E):
        if curves[i] is not None:
            P = curves[i].Pw[:, :3] / curves[i].Pw[:, 3:]
            scale[i] = max(1.0, float(np.abs(P).max()))
    pieces = {}  # degree -> [Bezier pieces, ranges, owners, bounds]
    for p in sorted(by_deg):
        items = by_deg[p]
        B = np.concatenate([x[1] for x in items])
        rng = np.concatenate([x[2] for x in items])
        own = np.concatenate([np.full(len(x[2]), x[0], np.int64) for x in items])
        pieces[p] = _refine_3d(B, rng, own, tol, scale)

    # the surface image of every UV chord (section "UV chords" of the module docstring)
    n_before = sum(len(q[1]) for q in pieces.values())
    uvc = _UVChords(m, groups)
    (r, o, b, _, _), uv_of, uv_dist, uv_gap, rounds = _refine_uv(pieces, uvc, m.edge_range, tol, scale)
    n_uv = len(r) - n_before

    # per edge: parameters = piece starts + the range end
    n_pieces = np.bincount(o, minlength=E)
    n_pts = np.where(m.edge_degenerate, 2, n_pieces + 1)
    off = np.zeros(E + 1, np.int64)
    np.cumsum(n_pts, out=off[1:])
    params = np.empty(off[-1])
    points = np.empty((off[-1], 3))
    piece_off = np.zeros(E + 1, np.int64)
    np.cumsum(n_pieces, out=piece_off[1:])
    edge_bound = np.zeros(E)
    if len(b):
        np.maximum.at(edge_bound, o, b)
    for i in range(E):
        a0, a1 = off[i], off[i + 1]
        if m.edge_degenerate[i]:
            params[a0:a1] = m.edge_range[i]
            points[a0:a1] = vpos[e["vertices"][i, 0]]
            continue
        q0, q1 = piece_off[i], piece_off[i + 1]
        params[a0:a1 - 1] = r[q0:q1, 0]
        params[a1 - 1] = r[q1 - 1, 1]
        params[a0] = m.edge_range[i, 0]
        params[a1 - 1] = m.edge_range[i, 1]
        points[a0:a1] = curve_points(curves[i], params[a0:a1])

    # uses: UV at the same parameters, in edge order
    U = m.n_uses
    use_edge = m.use_edge
    u_n = n_pts[use_edge]
    uoff = np.zeros(U + 1, np.int64)
    np.cumsum(u_n, out=uoff[1:])
    uv = np.empty((uoff[-1], 2))
    for j in range(U):
        ei = int(use_edge[j])
        if j in uv_of:  # non-degenerate edges: the UV polylines measured
            uv[uoff[j]:uoff[j + 1]] = uv_of[j]
        else:
            uv[uoff[j]:uoff[j + 1]] = curve_points(uvc.pcurve(j), params[off[ei]:off[ei + 1]])
    if not np.all(np.isfinite(uv)) or not np.all(np.isfinite(points)):
        bad = int(np.nonzero(~np.isfinite(points).all(1))[0][0]) if not np.isfinite(points).all() else -1
        raise BadInputError(f"polyline: non-finite polyline point (edge index from point {bad})")

    L = m.n_loops
    loop_of_use = np.repeat(np.arange(L, dtype=np.int32), np.diff(groups["loops"]["use_offsets"]))
    pa = groups["patches"]
    out = {
        "patches": dict(face_id=pa["face_id"], instance=pa["instance"], reversed=pa["reversed"],
                        domain=pa["domain"], loop_offsets=pa["loop_offsets"]),
        "loops": dict(patch=groups["loops"]["patch"], outer=groups["loops"]["outer"],
                      use_offsets=groups["loops"]["use_offsets"]),
        "uses": dict(edge=use_edge, reversed=groups["uses"]["reversed"], seam=groups["uses"]["seam"],
                     degenerate=groups["uses"]["degenerate"],
                     patch=groups["loops"]["patch"][loop_of_use].astype(np.int32),
                     loop=loop_of_use, uv=uv, uv_offsets=uoff),
        "edges": dict(points=points, params=params, point_offsets=off, vertices=e["vertices"],
                      tolerance=e["tolerance"], degenerate=e["degenerate"], seam=e["seam"],
                      faces=e["faces"], face_offsets=e["face_offsets"], bound=edge_bound,
                      uv_dist=uv_dist),
        "vertices": dict(position=groups["vertices"]["position"], tolerance=groups["vertices"]["tolerance"]),
        "info": dict(chord_tol_mm=np.array([tol]), uv_chord_max_mm=np.array([uv_dist.max(initial=0.0)]),
                     uv_gap_max_mm=np.array([uv_gap.max(initial=0.0)]), uv_points=np.array([n_uv], np.int64),
                     uv_rounds=np.array([rounds], np.int64)),
    }
    return out


def summary(groups: dict, attrs: dict) -> dict:
    """Counts for ``nmcompile info`` of a polyline artifact."""
    e = groups["edges"]
    n = np.diff(e["point_offsets"])
    return dict(
        edges=int(len(n)),
        uses=int(len(groups["uses"]["edge"])),
        polyline_points=int(n.sum()),
        max_points_per_edge=int(n.max()) if len(n) else 0,
        chord_tol_mm=attrs.get("chord_tol_mm"),
        max_bound_mm=float(e["bound"].max()) if len(n) else 0.0,
        uv_chord_max_mm=attrs.get("uv_chord_max_mm"),
        uv_points=attrs.get("uv_points"),
    )


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: PolylineOptions, ctx=None) -> StageData:
    """Polylines of the read stage's edges and uses."""
    rd = inputs["read"]
    groups = polyline(rd.groups, options, rd.attrs["extent_mm"])
    attrs = dict(source_file=rd.attrs.get("source_file", ""), bbox_mm=rd.attrs["bbox_mm"],
                 extent_mm=rd.attrs["extent_mm"], chord_tol_mm=float(groups["info"]["chord_tol_mm"][0]),
                 uv_chord_max_mm=float(groups["info"]["uv_chord_max_mm"][0]),
                 uv_points=int(groups["info"]["uv_points"][0]))
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    return {k: data.attrs[k] for k in ("chord_tol_mm", "uv_chord_max_mm", "uv_points") if k in data.attrs}


STAGE = Stage(name="polyline", schema="nmcompile.polyline", inputs=("read",), options=PolylineOptions, run=run,
              stats=stats, help="Edges to 3D polylines within chord_tol, uses to matching UV polylines.")
