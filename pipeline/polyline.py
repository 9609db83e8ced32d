"""Stage 2, polyline: every trimming edge as a 3D polyline with a proven chord bound.

Each edge's 3D curve becomes a polyline whose Hausdorff distance to the exact
curve is at most ``chord_tol`` (mm), and every edge use gets the matching UV
polyline on its patch, vertex for vertex at the same curve parameters
(``schemas/nmcompile.polyline-1.0.json``).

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
* A UV criterion (extra vertices where a pcurve bulges from its UV chord
  by more than 1e-3 of the patch's parameter box) was tried and dropped:
  it fixed none of the 4 patches whose UV loops are not simple at the
  finest level (headband 243/260, race car 17, laptop 676: crossing or
  touching pcurves in the files themselves) and made the laptop case 4x
  slower.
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

from .errors import BadInputError
from .options import StageOptions, option
from .scale import resolve_length
from .stage import Stage, StageData
from .model import ReadModel
from .nurbs import Curve, curve_derivs, curve_points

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
    """Split pieces until their bound is <= tol. Returns (ranges, owners, bounds, failed owners)."""
    out_r, out_o, out_b = [], [], []
    failed = np.zeros(0, dtype=np.int64)
    for depth in range(MAX_DEPTH + 1):
        if len(B) == 0:
            break
        bnd = _bound(B)
        ok = bnd + ACCEPT_MARGIN * scale[owner] <= tol
        if depth == MAX_DEPTH:
            failed = np.unique(owner[~ok])
            ok[:] = True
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
        return np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), failed
    return np.concatenate(out_r), np.concatenate(out_o), np.concatenate(out_b), failed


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
    ranges, owners, bounds = [], [], []
    for p in sorted(by_deg):
        items = by_deg[p]
        B = np.concatenate([x[1] for x in items])
        rng = np.concatenate([x[2] for x in items])
        own = np.concatenate([np.full(len(x[2]), x[0], np.int64) for x in items])
        r, o, b, failed = _refine(B, rng, own, tol, scale)
        if len(failed):
            raise BadInputError(f"polyline: edge {int(failed[0])}: chord bound {tol:g} mm not reached "
                                f"after {MAX_DEPTH} bisections ({len(failed)} such edges)")
        ranges.append(r)
        owners.append(o)
        bounds.append(b)
    if ranges:
        r = np.concatenate(ranges)
        o = np.concatenate(owners)
        b = np.concatenate(bounds)
        order = np.lexsort((r[:, 0], o))
        r, o, b = r[order], o[order], b[order]
    else:
        r, o, b = np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0)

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
        t = params[off[ei]:off[ei + 1]]
        pc = m.pcurve(j)
        if pc.dim != 2:
            raise BadInputError(f"polyline: use {j} (edge {ei}): pcurve has dimension {pc.dim}")
        uv[uoff[j]:uoff[j + 1]] = curve_points(pc, t)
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
                      faces=e["faces"], face_offsets=e["face_offsets"], bound=edge_bound),
        "vertices": dict(position=groups["vertices"]["position"], tolerance=groups["vertices"]["tolerance"]),
        "info": dict(chord_tol_mm=np.array([tol])),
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
    )


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: PolylineOptions, ctx=None) -> StageData:
    """Polylines of the read stage's edges and uses."""
    rd = inputs["read"]
    groups = polyline(rd.groups, options, rd.attrs["extent_mm"])
    attrs = dict(source_file=rd.attrs.get("source_file", ""), bbox_mm=rd.attrs["bbox_mm"],
                 extent_mm=rd.attrs["extent_mm"], chord_tol_mm=float(groups["info"]["chord_tol_mm"][0]))
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    return {"chord_tol_mm": data.attrs["chord_tol_mm"]}


STAGE = Stage(name="polyline", schema="nmcompile.polyline", inputs=("read",), options=PolylineOptions, run=run,
              stats=stats, help="Edges to 3D polylines within chord_tol, uses to matching UV polylines.")
