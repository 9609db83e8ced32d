"""Tessellate one trimmed patch to a geometric error, crack-free against its neighbours.

1. A kd-tree over the parameter rectangle of the patch's trim loops: every
   cell is sampled on a (k+1)^2 grid and compared with its two triangles
   (split along the (u0, v0)-(u1, v1) diagonal); a cell whose largest
   distance (``_deviation``) exceeds the error is split along the u or v line through that
   sample (across the direction whose iso-lines sag most from their chords;
   where neither sags, across its longer side in 3D), until the bound
   holds.  All cells
   of one depth are evaluated in one vectorized call.
2. The corners of the leaf cells that lie inside the trim region, and the
   loop points of the current Seam Graph cut, go into a constrained Delaunay
   triangulation (``pythoncdt``) with the loop segments and the sides of the
   kd cells clear of the trim as constraints; triangles whose centroid is
   outside the region (even-odd over the trim segments) are dropped.  Where
   trim segments cross (a file's loop doubling back on itself, as on two
   planes of the headband), the CDT splits them, and the pieces stay walls
   between regions (``_trim_pieces``).  A kd corner nearer a trim segment
   than the error (converted by the segment's own (u, v)-per-mm length:
   ``_corner_gaps``) is left out: it may lie across the segment's 3D chord.
   On a plane whose loop points the Seam Graph moved, the loops are taken
   where the points are in 3D when that turns fewer triangles over
   (``_plane_uv``).
3. A check pass samples every triangle (centroid, three inner points,
   three points a tenth of the way in from the sides' midpoints, the
   midpoints of inner edges) against the surface at the same barycentric
   parameters (where that gap is mostly tangential, against the surface
   point one foot step away: ``_projected_deviation``); triangles still
   above the error get their worst sample as a new vertex, and the CDT is
   redone (``refine_passes`` times at most).
   The measured error is the largest sampled distance of the final mesh.

Boundary vertices take their 3D position from the Seam Graph (``seam_xyz``),
so both patches along a seam use the same points and no crack opens.
Across patches, two triangles on the same three Seam Graph points are a fin
with no inside and both go (``cancel_fins``, run on a whole cut or frame).
Texture coordinates come from the texture NURBS (same knots and weights as
the geometry), normals from the exact surface normal.

Example::

    mesh = tessellate(geometry, texture, loops_uv, loop_offsets, seam_xyz, seam_id,
                      error=0.05, options=TessellateOptions())
    mesh.xyz, mesh.triangles, mesh.error

Contributor notes:

* Split direction: across the longer 3D side made fillet cylinders split
  along their straight axis, which does not reduce the error (filleted part
  face 46, a quarter cylinder of radius 1.5 mm and 42 mm long: 364 triangles
  against BRepMesh's 10). Across the larger iso-line sag, at equal measured
  error against the trimmed OCCT face (``bench/bench_lod.py``, one run):
  ours / BRepMesh triangles at 1e-2x and 1e-3x went from 0.60 / 1.59 to
  0.60 / 0.68 on the wheel rim, 0.76 / 3.96 to 0.66 / 1.23 on the filleted
  part and 0.69 / 1.07 to 0.69 / 0.75 on the race car nose; measured maxima
  stayed within e (0.96-1.00e).
* CDT library: ``pythoncdt`` (MPL-2.0, exact predicates, accepts numpy
  buffers) over Shewchuk's ``triangle`` (whose licence forbids commercial
  use, which our users are) and over a Delaunay-then-recover-edges scheme on
  scipy (which needs Steiner points on seams, i.e. T-junctions against the
  neighbour).
* The parameter plane is scaled before the CDT so that the median kd leaf
  is square.  Scaling by the mean 3D speeds instead made Delaunay connect
  the long thin cells of ruled surfaces (wheel rim, 1e-4 x) across columns:
  the check pass then needed 9+ passes and still left 1.5x the error.
* Distance estimate. The surface point against the mesh point with the
  same barycentric parameters, measured along the surface normal there (at
  least 0.3 of the whole gap: ``_deviation``). The whole gap (the old
  estimate, an upper bound of the true distance) counts how far the
  parametrization slides along the surface, which is no error of the mesh:
  on unevenly parametrized B-splines it refined 2-8x past the error. At
  equal measured maximum error against the trimmed OCCT face (all <= 1.0e;
  ours before -> after, triangles): race car nose 1e-2x 1,815 -> 451,
  1e-3x 6,576 -> 3,184; sunglasses lens 1e-3x 2,111 -> 653; filleted
  part 1e-3x 1,368 -> 1,120; wheel rim 1e-3x 10,390 -> 9,708. Normal
  share alone (0.0) was measured at 1.25e on the race car nose; 0.5 gave
  10-25 % more triangles than 0.3. The kd-tree's start grid went from 8 x
  8 knot-aligned cells to 2 x 2 at the same time (the lens's untrimmed
  B-splines had 128 triangles each at any error: 924 at 1e-2x against
  BRepMesh's 120; now 78-126).
* Foot steps (check pass only, ``_projected_deviation``). Where the 0.3
  share decides, the gap is mostly the parametrization sliding along the
  surface; two Gauss-Newton steps from (u, v) towards the mesh point's
  foot give surface points whose nearest distance (x ``FOOT_MARGIN`` 1.05,
  for the triangle between samples) replaces the share when smaller. On
  the car body at 1e-4x, 188 of 1,008 small patches beside trim chords
  whose surface image strays up to 18e from the 3D chord kept failing at
  1.1-4e by the share while the oracle measured them within e; they ran
  all 16 passes. Uniform cuts over the 15 development and sample models,
  old -> new triangles (time, min of 5, old and new alternating), the
  oracle's maximum over the trimmed faces unchanged within 0.003e where
  the test bounds it: car body 1e-4x 20,566 -> 10,580 (0.33 -> 0.09 s),
  race car nose 1e-4x 25,755 -> 24,911 (0.75 -> 0.32 s), sunglasses lens
  1e-4x 7,138 -> 6,932 (0.16 -> 0.08 s), nist_ctc_02 1e-4x 33,448 ->
  31,344; 1e-2x and 1e-3x within 2 %. Patches short of target by the
  check pass's own estimate (other than "offset"), over all 15 models at
  1e-2x, 1e-3x and 1e-4x: 215 -> 1, on the bearing (2 with the samples
  near the sides below). One step left 16 on the car body (1.01-1.11x);
  without the margin the race car's interior maximum went from 0.998e to
  1.006e. Seven samples do not see a
  triangle's largest distance exactly in either estimate: 200 samples per
  triangle find 1.036e on one surface soup triangle (its seven samples at
  most 0.98e, the normal component deciding, before and after) and 1.001e
  / 1.008e on race car nose patch 9. The same step in the kd-tree's
  estimate (numpy reference, one step): car body 1e-4x 11,242 -> 11,262,
  lens 1e-4x 6,932 -> 6,858 triangles; not kept.
* Samples a tenth of the way in from each side's midpoint (``_BARY``'s
  last three). With only the centroid, three inner points and the
  midpoints of inner sides, the strip along a trim segment went unseen:
  a surface soup triangle there measured 1.04e against the trimmed face
  at 1e-2x (24 oracle samples per triangle; the check pass measured that
  patch at 0.993e).
  Over the 15 models at 1e-2x, 1e-3x and 1e-4x they cost at most 0.3 %
  more triangles, but 4.2 % on the propeller at 1e-3x (955 -> 995) and
  1.7 % on the soup at 1e-2x (119 -> 121); the soup's worst / bound went
  1.023 -> 0.908 at 1e-2x and 1.019 -> 0.996 at 1e-4x.
* Triangles facing away from the face, uniform cuts at 1e-2x / 1e-3x over
  the 15 development and sample models. Corner gaps: headband 1e-3x 78 ->
  16, nist_ctc_02 15 -> 0, repatch 9 -> 0, race car 9 -> 4, with 0-2.6 %
  fewer triangles. Moved plane loops: laptop case planes 24 -> 3 and 3 ->
  0, pcb board 4 -> 0, with 1-3.5 % fewer triangles. Tried and rejected:
  moved loops on every plane (the wheel rim's coarse mixed seed 110 opened
  a zero-area hole on plane 15, where a moved point lay on its neighbours'
  chord and the CDT's sliver there was peeled); flipping a pinched patch's
  ear in the CDT instead of ``cancel_fins`` (it made 3D-doubled edges
  elsewhere: a vertex joined to both (u, v) copies of a pinch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pythoncdt as cdt

from nmcompile.errors import OptionsError
from nmcompile.nurbs import SINGULAR_TOL, Surface, surface_derivs, surface_normals, surface_points
from nmcompile.seamcut import crossing_patches

from . import tessellate_kernels as _k

# the least share of the parametric gap counted as error (see ``_deviation``)
_TANGENTIAL_SHARE = 0.3
# barycentric sample points of the check pass: centroid and three inner points
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6],
                  [0.45, 0.45, 0.1], [0.1, 0.45, 0.45], [0.45, 0.1, 0.45]])


@dataclass(frozen=True)
class TessellateOptions:
    """Options of the tessellation.

    samples: grid intervals per cell side for the kd-tree's error estimate
        (4: 25 samples per cell).
    max_depth: deepest kd-tree split (a cell is at least 2^-max_depth of the
        loops' parameter box).
    start_cells: the kd-tree starts from up to this many cells per direction,
        cut at knots (2: a patch with many knot spans is not forced into an
        8 x 8 grid, 128 triangles, whatever its error; the check pass samples
        every triangle again).
    refine_passes: check-and-insert passes after the CDT.
    """

    samples: int = 4
    max_depth: int = 18
    start_cells: int = 2
    refine_passes: int = 16

    def validate(self) -> None:
        if not (2 <= self.samples <= 16):
            raise OptionsError("tessellate: samples must be in 2..16")
        if not (1 <= self.max_depth <= 40):
            raise OptionsError("tessellate: max_depth must be in 1..40")
        if not (1 <= self.start_cells <= 64):
            raise OptionsError("tessellate: start_cells must be in 1..64")
        if not (0 <= self.refine_passes <= 64):
            raise OptionsError("tessellate: refine_passes must be in 0..64")


@dataclass
class PatchMesh:
    """One patch's triangulation."""

    uv: np.ndarray  # (n, 2) parameters
    xyz: np.ndarray  # (n, 3) positions, mm
    normal: np.ndarray  # (n, 3) unit normals, oriented as the face
    st: np.ndarray  # (n, 2) texture coordinates in [0, 1]
    triangles: np.ndarray  # (m, 3) int32, counter-clockwise seen from the normal side
    seam_point: np.ndarray  # (n,) Seam Graph point id (after collapse) or -1 inside
    error: float  # measured largest distance, mm
    target: float  # the error asked for, mm
    crossings: int = 0  # vertices the CDT added where trim segments crossed
    folds: int = 0  # triangle pairs dropped as folds (see ``_cancel_folds``)
    # why ``error`` is above ``target``: "" (it is not), "offset" (by the
    # offset of its Seam Graph vertices from the surface alone: a sewing gap,
    # a collapsed seam), "stalled" (the check pass stopped gaining, see
    # ``_stalled``) or "passes" (``refine_passes`` ran out)
    short_of_target: str = ""
    fins: int = 0  # triangles dropped as fins with another patch (see ``cancel_fins``)


def _span_cuts(knots, lo, hi, n_max):
    """Up to n_max cells over [lo, hi], with knot values as cut candidates."""
    k = np.unique(knots[(knots > lo) & (knots < hi)])
    cuts = np.concatenate([[lo], k, [hi]])
    if len(cuts) - 1 > n_max:
        cuts = cuts[np.round(np.linspace(0, len(cuts) - 1, n_max + 1)).astype(int)]
    return cuts


def _kd_cells(s: Surface, box, error, o: TessellateOptions):
    """Leaf cells (k, 4) = u0, u1, v0, v1 whose two triangles are within ``error``."""
    u0, u1, v0, v1 = box
    cu = _span_cuts(s.knots_u, u0, u1, o.start_cells)
    cv = _span_cuts(s.knots_v, v0, v1, o.start_cells)
    U0, V0 = np.meshgrid(cu[:-1], cv[:-1], indexing="ij")
    U1, V1 = np.meshgrid(cu[1:], cv[1:], indexing="ij")
    cells = np.column_stack([U0.ravel(), U1.ravel(), V0.ravel(), V1.ravel()])
    min_du = (u1 - u0) * 2.0 ** -o.max_depth
    min_dv = (v1 - v0) * 2.0 ** -o.max_depth
    k = o.samples
    f = np.linspace(0.0, 1.0, k + 1)
    A, B = np.meshgrid(f, f, indexing="ij")  # a along u, b along v
    A, B = A.ravel(), B.ravel()
    lower = A >= B
    leaves = []
    for _ in range(o.max_depth + 1):
        if not len(cells):
            break
        du = cells[:, 1] - cells[:, 0]
        dv = cells[:, 3] - cells[:, 2]
        uu = cells[:, :1] + du[:, None] * A
        vv = cells[:, 2:3] + dv[:, None] * B
        SKL = surface_derivs(s, uu.ravel(), vv.ravel(), 1)
        S = SKL[0, 0].reshape(len(cells), -1, 3)
        P00, Pm0, P0m, Pmm = S[:, 0], S[:, k * (k + 1)], S[:, k], S[:, -1]
        a, b = A[None, :, None], B[None, :, None]
        lin_lo = P00[:, None] + a * (Pm0 - P00)[:, None] + b * (Pmm - Pm0)[:, None]
        lin_hi = P00[:, None] + b * (P0m - P00)[:, None] + a * (Pmm - P0m)[:, None]
        lin = np.where(lower[None, :, None], lin_lo, lin_hi)
        d = _deviation(S - lin, SKL[1, 0].reshape(S.shape), SKL[0, 1].reshape(S.shape))
        worst = d.argmax(1)
        split = (d.max(1) > error) & ((du > min_du) | (dv > min_dv))
        leaves.append(cells[~split])
        if not split.any():
            break
        c, w = cells[split], worst[split]
        S_c = S[split]
        len_u = np.linalg.norm(S_c[:, k * (k + 1)] - S_c[:, 0], axis=1) + np.linalg.norm(S_c[:, -1] - S_c[:, k], axis=1)
        len_v = np.linalg.norm(S_c[:, k] - S_c[:, 0], axis=1) + np.linalg.norm(S_c[:, -1] - S_c[:, k * (k + 1)], axis=1)
        fa = np.clip(A[w], 0.25, 0.75)
        fb = np.clip(B[w], 0.25, 0.75)
        # split where the surface bends: across the direction whose iso-lines
        # sag most from their chords (a cylinder: across its circles, not its
        # straight axis, however long); where neither sags (a twist), across
        # the longer side in 3D
        G = S_c.reshape(len(c), k + 1, k + 1, 3)  # [cell, i along u, j along v]
        t = f[None, :, None, None]
        sag_u = np.linalg.norm(G - ((1 - t) * G[:, :1] + t * G[:, -1:]), axis=3).max((1, 2))
        sag_v = np.linalg.norm(G - ((1 - t.transpose(0, 2, 1, 3)) * G[:, :, :1] + t.transpose(0, 2, 1, 3) * G[:, :, -1:]),
                               axis=3).max((1, 2))
        bends = np.maximum(sag_u, sag_v) > 0.25 * d.max(1)[split]
        along_u = np.where(bends, sag_u >= sag_v, len_u >= len_v)  # True: a u line
        along_u = np.where(c[:, 1] - c[:, 0] <= min_du, False, np.where(c[:, 3] - c[:, 2] <= min_dv, True, along_u))
        us = c[:, 0] + fa * (c[:, 1] - c[:, 0])
        vs = c[:, 2] + fb * (c[:, 3] - c[:, 2])
        first = c.copy()
        second = c.copy()
        first[along_u, 1] = us[along_u]
        second[along_u, 0] = us[along_u]
        first[~along_u, 3] = vs[~along_u]
        second[~along_u, 2] = vs[~along_u]
        cells = np.concatenate([first, second])
    return np.concatenate(leaves) if leaves else np.zeros((0, 4))


def _deviation(gap, Su, Sv):
    """How far a point of the mesh is from the surface, estimated from
    ``gap`` = S(u, v) - (the mesh point at the same parameters): its
    component along the surface normal there, but at least
    ``_TANGENTIAL_SHARE`` of the whole gap (the normal component alone
    missed the error on strongly bent triangles: race car nose, 1.25e
    measured against the trimmed face). The whole gap where the normal is
    undefined (a pole)."""
    normal, full = _gap_parts(gap, Su, Sv)
    return np.maximum(normal, _TANGENTIAL_SHARE * full)


def _gap_parts(gap, Su, Sv):
    """(normal component, whole gap) of each gap; the whole gap twice
    where the normal is undefined (a pole)."""
    n = np.cross(Su, Sv)
    ln = np.linalg.norm(n, axis=-1)
    full = np.linalg.norm(gap, axis=-1)
    ok = ln > 1e-12 * np.linalg.norm(Su, axis=-1) * np.linalg.norm(Sv, axis=-1)
    return np.where(ok, np.abs(np.einsum("...d,...d->...", gap, n)) / np.where(ok, ln, 1.0), full), full


def _projected_deviation(s: Surface, suv, S, Su, Sv, mesh_point, gap=None):
    """``_deviation`` of the samples at parameters ``suv`` (surface points S,
    Su, Sv) from ``mesh_point`` (``gap``: S - mesh_point as the caller
    computed it), except where its share of the whole gap decides: there
    the gap is mostly the parametrization sliding along the surface, and
    ``FOOT_STEPS`` Gauss-Newton steps from (u, v) towards the mesh point's
    foot give surface points whose nearest distance p (x ``FOOT_MARGIN``)
    bounds the distance to the surface; the estimate is then the share, but
    no more than p, and at least the normal component. The same arithmetic
    as the kernels' ``_gap_parts``, ``_foot_step`` and ``_projected``."""
    gap = S - mesh_point if gap is None else gap
    normal, full = _gap_parts(gap, Su, Sv)
    shared = _TANGENTIAL_SHARE * full
    out = np.maximum(normal, shared)
    step = shared > normal
    if not step.any():
        return out
    u0, u1, v0, v1 = s.domain
    uv, mp = suv[step], mesh_point[step]
    solved, u, v = _foot_steps(gap[step], Su[step], Sv[step], uv[:, 0], uv[:, 1], u0, u1, v0, v1)
    u, v, mp = u[solved], v[solved], mp[solved]
    p = None
    for it in range(_k.FOOT_STEPS):
        if it:
            _, u, v = _foot_steps(foot[0, 0] - mp, foot[1, 0], foot[0, 1], u, v, u0, u1, v0, v1)
        foot = surface_derivs(s, u, v, 1) if len(u) else np.zeros((2, 2, 0, 3))
        q = np.linalg.norm(foot[0, 0] - mp, axis=-1)
        p = q if p is None else np.where((q < p) | (q != q), q, p)
    p = np.where(p != p, p, _k.FOOT_MARGIN * p)
    sh, nm = shared[step][solved], normal[step][solved]
    q = np.where(sh <= p, sh, p)
    at = np.nonzero(step)
    at = tuple(x[solved] for x in at)
    out[at] = np.where(p != p, p, np.where(nm >= q, nm, q))
    return out


def _foot_steps(g, Su, Sv, u, v, u0, u1, v0, v1):
    """The kernels' ``_foot_step`` on arrays: (solved, u', v'), unsolved
    points where they were."""
    a = (Su[:, 0] * Su[:, 0] + Su[:, 1] * Su[:, 1]) + Su[:, 2] * Su[:, 2]
    b = (Su[:, 0] * Sv[:, 0] + Su[:, 1] * Sv[:, 1]) + Su[:, 2] * Sv[:, 2]
    c = (Sv[:, 0] * Sv[:, 0] + Sv[:, 1] * Sv[:, 1]) + Sv[:, 2] * Sv[:, 2]
    r0 = -((Su[:, 0] * g[:, 0] + Su[:, 1] * g[:, 1]) + Su[:, 2] * g[:, 2])
    r1 = -((Sv[:, 0] * g[:, 0] + Sv[:, 1] * g[:, 1]) + Sv[:, 2] * g[:, 2])
    det = a * c - b * b
    solved = det > 1e-12 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        du = (c * r0 - b * r1) / det
        dv = (a * r1 - b * r0) / det
    return (solved, np.where(solved, np.minimum(np.maximum(u + du, u0), u1), u),
            np.where(solved, np.minimum(np.maximum(v + dv, v0), v1), v))


def _inside(pts, seg_a, seg_b):
    """Even-odd point-in-region test of pts (n, 2) against segments a -> b."""
    inside = np.zeros(len(pts), bool)
    for lo in range(0, len(pts), 2048):
        p = pts[lo:lo + 2048]
        ya, yb = seg_a[None, :, 1], seg_b[None, :, 1]
        py = p[:, 1:2]
        straddle = (ya > py) != (yb > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = seg_a[None, :, 0] + (py - ya) * (seg_b[None, :, 0] - seg_a[None, :, 0]) / (yb - ya)
        inside[lo:lo + 2048] = (np.count_nonzero(straddle & (p[:, :1] < x), axis=1) % 2) == 1
    return inside


def _clear_of_segments(pts, seg_a, seg_b, gaps):
    """(n,) bool: every point farther than ``gaps[s]`` from every segment s."""
    out = np.ones(len(pts), bool)
    d = seg_b - seg_a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    for lo in range(0, len(pts), 2048):
        p = pts[lo:lo + 2048, None, :]
        t = np.clip(np.einsum("nij,ij->ni", p - seg_a[None], d) / dd, 0, 1)
        q = seg_a[None] + t[..., None] * d[None]
        out[lo:lo + 2048] = (np.linalg.norm(p - q, axis=2) > gaps[None]).all(1)
    return out


def _corner_gaps(seg_a, seg_b, xyz_a, xyz_b, error, gap):
    """Per trim segment, how near a kd corner may come to it (plane units):
    the error converted by the segment's own plane-per-mm length (at most a
    quarter of its length, at least ``gap``). A corner within the sag of
    the trim curve from its 3D chord lands across the chord in 3D, and its
    sliver to the chord faces away (nist_ctc_02 at 1e-3x: corners on the
    domain side v = 1, 3e-6 inside the loop's points there but 0.49e
    outside their chord in 3D: 15 triangles facing away, cosine -1)."""
    luv = np.linalg.norm(seg_b - seg_a, axis=1)
    l3 = np.linalg.norm(xyz_b - xyz_a, axis=1)
    sag = np.where(l3 > 0, np.minimum(0.25 * luv, error * luv / np.where(l3 > 0, l3, 1.0)), 0.0)
    return np.maximum(sag, gap)


def _cell_edges(corners, usable, cells):
    """Corner-id segments along the sides of ``cells``, split at every usable
    corner lying on a side (the hanging corners of smaller neighbours):
    collinear overlapping constraints are what the CDT cannot resolve."""
    if not len(cells):
        return np.zeros((0, 2), np.int64)
    ids = np.nonzero(usable)[0]
    out = []
    for axis in (0, 1):  # axis 0: sides along u (v constant); axis 1: along v
        lines, line = np.unique(corners[ids, 1 - axis], return_inverse=True)
        places, place = np.unique(corners[ids, axis], return_inverse=True)
        key = line.ravel() * (len(places) + 1) + place.ravel()  # exact: corners share split values
        order = np.argsort(key)
        key, key_id = key[order], ids[order]
        if axis == 0:
            sides = np.concatenate([cells[:, [2, 0, 1]], cells[:, [3, 0, 1]]])  # v, u0, u1
        else:
            sides = np.concatenate([cells[:, [0, 2, 3]], cells[:, [1, 2, 3]]])  # u, v0, v1
        li = np.searchsorted(lines, sides[:, 0]) * (len(places) + 1)
        a = np.searchsorted(key, li + np.searchsorted(places, sides[:, 1]))
        b = np.searchsorted(key, li + np.searchsorted(places, sides[:, 2]))
        n = b - a
        step = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        i0 = np.repeat(a, n) + step
        out.append(np.column_stack([key_id[i0], key_id[i0 + 1]]))
    e = np.concatenate(out)
    return np.unique(np.sort(e, axis=1), axis=0)


def _hits_rect(lo, hi, seg_a, seg_b):
    """(k,) bool: some segment meets the rectangle [lo, hi] (Liang-Barsky, vectorized)."""
    hit = np.zeros(len(lo), bool)
    d = seg_b - seg_a
    for c0 in range(0, len(lo), 512):
        L, H = lo[c0:c0 + 512, None, :], hi[c0:c0 + 512, None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (L - seg_a[None]) / d[None]
            t2 = (H - seg_a[None]) / d[None]
        tmin = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
        tmax = np.where(np.isnan(t1), np.inf, np.maximum(t1, t2))
        # a segment parallel to an axis must lie within that slab
        par = d[None] == 0
        inside_slab = (seg_a[None] >= L) & (seg_a[None] <= H)
        tmin = np.where(par, np.where(inside_slab, -np.inf, np.inf), tmin)
        tmax = np.where(par, np.where(inside_slab, np.inf, -np.inf), tmax)
        t0 = np.maximum(tmin.max(2), 0.0)
        t1_ = np.minimum(tmax.min(2), 1.0)
        hit[c0:c0 + 512] = (t0 <= t1_).any(1)
    return hit


def _inside_regions(tri, V, trim, seg_a, seg_b):
    """(t,) bool: triangles inside the trim region.  Triangles joined across
    non-trim edges form regions; each region is in or out as a whole, by
    the area-weighted even-odd vote of its centroids (a centroid test alone
    misjudged slivers along collinear boundary points, leaving T-joints)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = len(tri)
    E = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    n = int(V.shape[0]) + 1
    code = E[:, 0] * n + E[:, 1]
    ts = np.sort(trim, axis=1)
    wall = np.isin(code, ts[:, 0] * n + ts[:, 1])
    owner = np.tile(np.arange(t), 3)
    order = np.argsort(code, kind="stable")
    c, o, w = code[order], owner[order], wall[order]
    pair = (c[1:] == c[:-1]) & ~w[1:]
    g = coo_matrix((np.ones(int(pair.sum())), (o[:-1][pair], o[1:][pair])), shape=(t, t))
    k, label = connected_components(g, directed=False)
    P = V[tri]
    area = 0.5 * np.abs((P[:, 1, 0] - P[:, 0, 0]) * (P[:, 2, 1] - P[:, 0, 1])
                        - (P[:, 1, 1] - P[:, 0, 1]) * (P[:, 2, 0] - P[:, 0, 0]))
    ins = _inside(P.mean(1), seg_a, seg_b)
    keep = (np.bincount(label, area * ins, k) > 0.5 * np.bincount(label, area, k))[label]
    # a flat sliver on collinear boundary points (ulps off a domain side) with
    # an open non-trim side is no surface: dropping it makes the boundary run
    # through the middle point, as on the neighbour
    side = np.linalg.norm(P[:, [1, 2, 0]] - P, axis=2).max(1)
    flat = area <= 1e-9 * side * side
    while (keep & flat).any():  # slivers nest in fans: peel from the outside
        kc = np.tile(keep, 3)
        _, inv_k = np.unique(code[kc], return_inverse=True)
        inv_k = inv_k.ravel()
        open_side = np.zeros(len(code), bool)
        open_side[kc] = (np.bincount(inv_k)[inv_k] == 1) & ~wall[kc]
        peel = keep & flat & open_side.reshape(3, t).any(0)
        if not peel.any():
            break
        keep &= ~peel
    return keep


def _trim_pieces(t, trim) -> np.ndarray:
    """(k, 2) the pieces the CDT split trim edges into where constraints
    cross or overlap: walls as much as the trim edges themselves (without
    them a region leaks through the crossing, and a self-crossing loop's
    outside is voted in with the inside)."""
    if not t.piece_to_originals_count():
        return np.zeros((0, 2), np.int64)
    n = int(max(t.vertices_count(), 1))
    ts = np.sort(trim, axis=1)
    walls = set((ts[:, 0] * n + ts[:, 1]).tolist())
    out = [(k.v1, k.v2) for k, originals in t.piece_to_originals.items()
           if any(min(o.v1, o.v2) * n + max(o.v1, o.v2) in walls for o in originals)]
    return np.array(out, np.int64).reshape(-1, 2)


def _triangulate(verts, edges, seg_a, seg_b, n_trim):
    """CDT of verts (n, 2) with constraint edges, kept where the trim segments
    seg_a -> seg_b say inside (even-odd at each centroid: the CDT's own hole
    detection would count the kd cell constraints as walls too).  Returns
    triangles and all vertices (crossing constraints may add some)."""
    # the CDT refuses points a few ulps apart: merge them on a 1e-11 grid
    # (the plane is normalized to unit size) and keep the first as representative
    _, first, inv = np.unique(np.round(verts / 1e-11), axis=0, return_index=True, return_inverse=True)
    rep = np.sort(first)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    to_cdt = rank[inv.ravel()]
    e = to_cdt[edges]
    is_trim = np.arange(len(e)) < n_trim  # the first n_trim edges are the loops'
    ok = e[:, 0] != e[:, 1]
    e, is_trim = e[ok], is_trim[ok]
    t = cdt.Triangulation(cdt.VertexInsertionOrder.AUTO, cdt.IntersectingConstraintEdges.TRY_RESOLVE, 0.0)
    t.insert_vertices(np.ascontiguousarray(verts[rep], dtype=np.float64))
    t.insert_edges(np.ascontiguousarray(e, dtype=np.uint32))
    t.erase_super_triangle()
    tri = t.triangles_array()["vertices"].astype(np.int64)
    v = t.vertices_array()
    V = np.column_stack([v["x"], v["y"]])
    if len(tri):
        tri = tri[_inside_regions(tri, V, np.concatenate([e[is_trim], _trim_pieces(t, e[is_trim])]), seg_a, seg_b)]
    # back to the caller's indices; crossing vertices follow the input ones
    back = np.concatenate([rep, len(verts) + np.arange(len(V) - len(rep))])
    return back[tri], np.concatenate([verts, V[len(rep):]])


def _plane_uv(geometry, loop_uv, loop_offsets, patch_loops, seam_xyz):
    """loop_uv, with the points of planar patches (bilinear, equal weights,
    a parallelogram of poles) that the Seam Graph moved off their (u, v)
    image put where their 3D point is, and which patches changed. A
    collapse moves a point in 3D and keeps its (u, v) corner; on a plane a
    triangle the CDT spans from it can then face away in 3D although it
    turns the right way in (u, v) (laptop case at 1e-2x: 24 plane
    triangles facing away, cosine -1, at tabs and slots narrower than the
    error). On a plane the map is affine and exact both ways, so the CDT
    then works on the 3D loop. The callers use the moved loops only for a
    plane whose mesh on its own loops turns triangles over, whose moved
    loops are usable (``_usable_moves``), and only where that turns fewer
    over (``_better``): on every plane, the wheel rim's coarse mixed cut
    seed 110 opened a zero-area hole on plane 15 (a moved point on the
    chord of its two neighbours, its sliver peeled)."""
    n = len(geometry)
    frames = [_plane_frame(g) for g in geometry]  # cached on each surface
    aff = np.array([f is not None for f in frames], bool)
    none = np.zeros(n, bool)
    if not aff.any():
        return loop_uv, none
    F = np.zeros((n, 13))
    F[:, 11:] = 1.0
    F[aff] = np.stack([f for f in frames if f is not None])
    E00, A, B, lo, span = F[:, 0:3], F[:, 3:6], F[:, 6:9], F[:, 9:11], F[:, 11:13]
    start = loop_offsets[patch_loops[:, 0]]
    count = loop_offsets[patch_loops[:, 1]] - start
    j = np.repeat(np.arange(n), np.where(aff, count, 0))
    rows = _ranges(start[aff], count[aff])
    ab = (loop_uv[rows] - lo[j]) / span[j]
    S = E00[j] + ab[:, :1] * A[j] + ab[:, 1:] * B[j]
    d = seam_xyz[rows] - E00[j]
    size = np.linalg.norm(A[j], axis=1) + np.linalg.norm(B[j], axis=1)
    moved = np.linalg.norm(seam_xyz[rows] - S, axis=1) > 1e-9 * size
    if not moved.any():
        return loop_uv, none
    rows, j, d = rows[moved], j[moved], d[moved]
    aa, bb = np.einsum("ij,ij->i", A[j], A[j]), np.einsum("ij,ij->i", B[j], B[j])
    ab_, da, db = np.einsum("ij,ij->i", A[j], B[j]), np.einsum("ij,ij->i", d, A[j]), np.einsum("ij,ij->i", d, B[j])
    det = aa * bb - ab_ * ab_
    out = np.array(loop_uv, dtype=np.float64, copy=True)
    out[rows, 0] = lo[j, 0] + (bb * da - ab_ * db) / det * span[j, 0]
    out[rows, 1] = lo[j, 1] + (aa * db - ab_ * da) / det * span[j, 1]
    changed = np.zeros(n, bool)
    changed[j] = True
    return out, changed


def _usable_moves(geometry, moved_uv, loop_offsets, patch_loops, patches) -> np.ndarray:
    """(k,) bool per patch of ``patches``: its moved loops (``_plane_uv``)
    neither cross nor touch (a slot closed to a slit), meet no point again
    further along (a spike, a pinch), and stay on the patch's domain (a
    point moved onto another face's corner). Where they do, the CDT's
    regions are not the face's (laptop case at 1e-2x, without this: 4 planes
    went empty and 46 seam edges opened)."""
    patches = np.asarray(patches, dtype=np.int64)
    n_loops = patch_loops[patches, 1] - patch_loops[patches, 0]
    loops = _ranges(patch_loops[patches, 0], n_loops)
    lens = loop_offsets[loops + 1] - loop_offsets[loops]
    q = moved_uv[_ranges(loop_offsets[loops], lens)]
    lp = np.repeat(np.arange(len(patches)), n_loops)
    off = np.concatenate([[0], np.cumsum(lens)])
    bad = crossing_patches(dict(loop_offsets=off, uv=q, loop_patch=lp), len(patches))
    owner = np.repeat(lp, lens)
    nxt = np.arange(1, len(q) + 1)
    nxt[off[1:] - 1] = off[:-1]
    keep = (q != q[nxt]).any(1)
    _, first_at, counts = np.unique(np.column_stack([owner[keep], q[keep]]), axis=0, return_index=True,
                                    return_counts=True)
    np.logical_or.at(bad, owner[keep][first_at[counts > 1]], True)
    F = np.stack([_plane_frame(geometry[k]) for k in patches.tolist()])
    t = (q - F[owner, 9:11]) / F[owner, 11:13]
    np.logical_or.at(bad, owner[((t < -1e-9) | (t > 1 + 1e-9)).any(1)], True)
    return ~bad


def _plane_frame(s: Surface):
    """A planar patch's map as 13 numbers (origin, u and v edge vectors of
    its parallelogram of poles, the parameters' start and span), or None
    where the surface is not one (bilinear, equal weights, a
    parallelogram); cached on the surface, as ``_table_of``."""
    if "_plane_frame" not in s.__dict__:
        f = None
        if s.degree_u == 1 and s.degree_v == 1 and s.Pw.shape[:2] == (2, 2):
            w = s.Pw[:, :, 3]
            if (w == w[0, 0]).all():
                E = s.Pw[:, :, :3] / w[..., None]
                skew = np.linalg.norm(E[0, 0] + E[1, 1] - E[1, 0] - E[0, 1])
                if skew <= 1e-12 * (np.linalg.norm(E[1, 1] - E[0, 0]) + np.linalg.norm(E[0, 1] - E[1, 0])):
                    f = np.concatenate([E[0, 0], E[1, 0] - E[0, 0], E[0, 1] - E[0, 0],
                                        [s.knots_u[1], s.knots_v[1]],
                                        [s.knots_u[2] - s.knots_u[1], s.knots_v[2] - s.knots_v[1]]])
        s.__dict__["_plane_frame"] = f
    return s.__dict__["_plane_frame"]


def _ranges(start, count) -> np.ndarray:
    """The concatenated ranges start[i] .. start[i] + count[i] - 1."""
    return np.repeat(start, count) + np.arange(int(np.sum(count))) - np.repeat(np.cumsum(count) - count, count)


def _turned_over(meshes) -> np.ndarray:
    """Per mesh, its triangles facing away from their vertex normals (a cosine below -0.2)."""
    n_tri = np.array([len(m.triangles) for m in meshes], np.int64)
    if not n_tri.sum():
        return n_tri
    n_vert = np.array([len(m.xyz) for m in meshes])
    tri = np.concatenate([m.triangles for m in meshes]).astype(np.int64)
    tri += np.repeat(np.cumsum(n_vert) - n_vert, n_tri)[:, None]
    P = np.concatenate([m.xyz for m in meshes])[tri]
    f = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    v = np.concatenate([m.normal for m in meshes])[tri].sum(1)
    away = np.einsum("ij,ij->i", f, v) < -0.2 * np.linalg.norm(f, axis=1) * np.linalg.norm(v, axis=1)
    return np.bincount(np.repeat(np.arange(len(meshes)), n_tri), away, len(meshes)).astype(np.int64)


def _better(first: "PatchMesh", second: "PatchMesh") -> "PatchMesh":
    """The mesh of the plane's moved loops where it turns fewer triangles over and draws something."""
    before, after = _turned_over([first, second])
    return second if len(second.triangles) and after < before else first


def _planes_to_redo(geometry, meshes, moved_uv, changed, loop_offsets, patch_loops) -> list:
    """The patches to tessellate again on their moved loops (``_plane_uv``):
    changed, turning triangles over on their own loops, usable moved loops."""
    cand = np.nonzero(changed)[0]
    if len(cand):
        cand = cand[_turned_over([meshes[j] for j in cand.tolist()]) > 0]
    if len(cand):
        cand = cand[_usable_moves(geometry, moved_uv, loop_offsets, patch_loops, cand)]
    return cand.tolist()


def tessellate(geometry: Surface, texture: Surface, loop_uv: np.ndarray, loop_offsets: np.ndarray,
               seam_xyz: np.ndarray, seam_id: np.ndarray, error: float,
               options: TessellateOptions = TessellateOptions()) -> PatchMesh:
    """Triangulate one patch trimmed by its loops of the current cut.

    loop_uv (n, 2) / seam_xyz (n, 3) / seam_id (n,): the loops' points in
    order, ``loop_offsets`` CSR over loops (each loop implicitly closed).
    The steps of ``tessellate_reference``, compiled (``tessellate_kernels``);
    ``tessellate_many`` does many patches in one go.
    """
    options.validate()
    _check_error(error)
    loop_uv = np.asarray(loop_uv, dtype=np.float64)
    if len(loop_uv) < 3:
        return _empty(error)
    loop_offsets = np.asarray(loop_offsets, dtype=np.int64)
    return tessellate_many([geometry], [texture], loop_uv, loop_offsets, np.array([[0, len(loop_offsets) - 1]]),
                           seam_xyz, seam_id, np.array([float(error)]), options)[0]


def tessellate_many(geometry, texture, loop_uv, loop_offsets, patch_loops, seam_xyz, seam_id, errors,
                    options: TessellateOptions = TessellateOptions()) -> list[PatchMesh]:
    """``tessellate`` of many patches at once: the same meshes, with the work
    of all patches in a few compiled calls (a call per patch costs more than
    a patch of a few triangles).

    geometry, texture: the n patches' surfaces; loop_uv (N, 2), seam_xyz
    (N, 3), seam_id (N,): the points of all loops, ``loop_offsets`` CSR over
    all loops (a Seam Graph cut's ``uv``, ``xyz``, ``root``,
    ``loop_offsets``); patch_loops (n, 2): patch j's loops are
    ``patch_loops[j, 0]`` to ``patch_loops[j, 1] - 1``; errors: (n,) or one.
    """
    options.validate()
    n = len(geometry)
    errors = np.ascontiguousarray(np.broadcast_to(np.asarray(errors, dtype=np.float64), (n,)))
    if not n:
        return []
    _check_error(errors.min() if np.isfinite(errors).all() else np.nan)
    loop_offsets = np.asarray(loop_offsets, dtype=np.int64)
    patch_loops = np.asarray(patch_loops, dtype=np.int64).reshape(n, 2)
    seam_xyz = np.asarray(seam_xyz, dtype=np.float64)
    loop_uv = np.asarray(loop_uv, dtype=np.float64)
    seam_id = np.asarray(seam_id, dtype=np.int64)
    rev = np.array([s.reversed for s in geometry], dtype=np.bool_)
    meshes = _run(_table(geometry), _table(texture), rev, loop_uv, loop_offsets, patch_loops, seam_xyz, seam_id,
                  errors, options)
    moved, changed = _plane_uv(geometry, loop_uv, loop_offsets, patch_loops, seam_xyz)
    redo = _planes_to_redo(geometry, meshes, moved, changed, loop_offsets, patch_loops)
    if redo:
        again = _run(_table([geometry[j] for j in redo]), _table([texture[j] for j in redo]), rev[redo], moved,
                     loop_offsets, patch_loops[redo], seam_xyz, seam_id, errors[redo], options)
        for j, m in zip(redo, again):
            meshes[j] = _better(meshes[j], m)
    return meshes


_WHY = ("", "offset", "stalled", "passes")


def _check_error(error):
    if not (error > 0 and math.isfinite(error)):
        raise OptionsError("tessellate: error must be a positive number")


def _run(G, X, rev, luv, off, pl, sxyz, sid, errors, o: TessellateOptions) -> list[PatchMesh]:
    """``tess_begin``, then rounds of the CDT (here: one pythoncdt
    triangulation per patch going on, as ``_triangulate``) and ``tess_step``
    until every patch is done; one PatchMesh per patch (its arrays its own)."""
    active, H, SF, SI, SO, CV, EC = _k.tess_begin(G, X, luv, off, pl, errors, sxyz, sid, o.samples, o.max_depth,
                                                  o.start_cells, _TANGENTIAL_SHARE, o.refine_passes)
    elist = errors.tolist()
    out = [None] * len(elist)
    p = 0
    new, ins, cross = cdt.Triangulation, cdt.VertexInsertionOrder.AUTO, cdt.IntersectingConstraintEdges.TRY_RESOLVE
    while len(active):
        # the CDT of each patch going on: its triangles (pythoncdt's structured
        # array: vertices, neighbours) and the vertices it added where
        # constraints cross (it keeps its input's coordinates and order)
        tris, extras, n_tri, n_extra, pieces, n_piece = [], [], [], [], [], []
        a = b = 0
        for _, ca, ea in active.tolist():
            t = new(ins, cross, 0.0)
            t.insert_vertices(CV[a:ca])
            t.insert_edges(EC[b:ea])
            t.erase_super_triangle()
            ta = t.triangles_array()
            tris.append(ta.view(np.uint32))  # its raw words: concatenating structured arrays costs more
            n_tri.append(len(ta))
            if t.vertices_count() == ca - a:
                n_extra.append(0)
            else:
                extra = t.vertices_array()[ca - a:]
                extras.append(extra)
                n_extra.append(len(extra))
            if t.piece_to_originals_count():  # constraints crossed or overlapped: trim_with_pieces
                pc = [(k.v1, k.v2, o.v1, o.v2) for k, originals in t.piece_to_originals.items() for o in originals]
                pieces.append(np.array(pc, np.int64))
                n_piece.append(len(pc))
            else:
                n_piece.append(0)
            a, b = ca, ea
        TRI6 = (np.concatenate(tris) if len(tris) > 1 else tris[0]).reshape(-1, 6)
        EXTRA = np.frombuffer(np.concatenate(extras), np.float64).reshape(-1, 2) if extras else _NO_EXTRA
        PIECES = np.concatenate(pieces) if pieces else _NO_PIECES
        meta, merr, TRI, UV, XYZ, NRM, ST, SEAM, active, CV, EC, SF, SI = _k.tess_step(
            active, p, TRI6, EXTRA, np.array(n_tri), np.array(n_extra), PIECES, np.array(n_piece, np.int64),
            SF, SI, SO, H, G, X, rev, errors,
            o.refine_passes, _TANGENTIAL_SHARE, SINGULAR_TOL, _STALL_WINDOW, _STALL_GAIN, _STALL_GROWTH)
        merr = merr.tolist()
        meta = meta.tolist()
        if len(meta) == 1 and not meta[0][1]:  # the arrays are that patch's alone
            d, _, n_cross, folds, why, _, _ = meta[0]
            out[d] = PatchMesh(UV, XYZ, NRM, ST, TRI, SEAM, merr[0], elist[d], n_cross, folds, _WHY[why])
        else:
            a = c = 0
            for (d, status, n_cross, folds, why, b, dd), err in zip(meta, merr):
                out[d] = _empty(elist[d]) if status else PatchMesh(
                    UV[a:b].copy(), XYZ[a:b].copy(), NRM[a:b].copy(), ST[a:b].copy(), TRI[c:dd].copy(),
                    SEAM[a:b].copy(), err, elist[d], n_cross, folds, _WHY[why])
                a, c = b, dd
        p += 1
    return [m if m is not None else _empty(e) for m, e in zip(out, elist)]


_NO_EXTRA = np.zeros((0, 2))
_NO_PIECES = np.zeros((0, 4), np.int64)


def _table_of(s: Surface):
    """The kernels' view of one surface (``tessellate_kernels.surface_block``:
    ``Surface._local_nets``, ``rational`` and ``scale()``, without their numpy
    calls), cached on the surface."""
    t = s.__dict__.get("_tessellate_block")
    if t is None:
        t = s.__dict__["_tessellate_block"] = _k.surface_block(s.Pw, s.knots_u, s.knots_v, s.degree_u, s.degree_v)
    return t


def _table(surfaces):
    """The kernels' table of many surfaces: their blocks joined."""
    return np.concatenate([_table_of(s) for s in surfaces])


def tessellate_reference(geometry: Surface, texture: Surface, loop_uv: np.ndarray, loop_offsets: np.ndarray,
               seam_xyz: np.ndarray, seam_id: np.ndarray, error: float,
               options: TessellateOptions = TessellateOptions()) -> PatchMesh:
    """``tessellate`` on the numpy steps of this module (the reference the
    compiled kernels are checked against: same triangles, same bytes on the
    models measured).  The steps, each arrays in and arrays out: ``_trim_box``, ``_kd_cells``,
    ``_plane`` (the CDT's scaled parameter plane), ``_trim_edges`` (loop
    points merged, loop segments), ``_inner_corners`` (kd corners and cell
    sides as constraints), ``_refine`` (CDT and check passes, with
    ``_split_failing``), ``_finish`` (orientation, normals, texture).
    """
    options.validate()
    if not (error > 0 and np.isfinite(error)):
        raise OptionsError("tessellate: error must be a positive number")
    loop_uv = np.asarray(loop_uv, dtype=np.float64)
    if len(loop_uv) < 3:
        return _empty(error)
    loop_offsets = np.asarray(loop_offsets, dtype=np.int64)
    mesh = _reference(geometry, texture, loop_uv, loop_offsets, seam_xyz, seam_id, error, options)
    pl = np.array([[0, len(loop_offsets) - 1]])
    moved, changed = _plane_uv([geometry], loop_uv, loop_offsets, pl, np.asarray(seam_xyz, dtype=np.float64))
    if _planes_to_redo([geometry], [mesh], moved, changed, loop_offsets, pl):
        mesh = _better(mesh, _reference(geometry, texture, moved, loop_offsets, seam_xyz, seam_id, error, options))
    return mesh


def _reference(geometry, texture, loop_uv, loop_offsets, seam_xyz, seam_id, error, options) -> PatchMesh:
    """``tessellate_reference`` on the given loops."""
    box = _trim_box(geometry, loop_uv)
    if box is None:
        return _empty(error)
    cells = _kd_cells(geometry, box, error, options)
    origin, scale = _plane(cells, box)
    P = _to_plane(loop_uv, origin, scale)
    keep_v, e = _trim_edges(P, loop_offsets)
    B = P[keep_v]
    if len(e) < 3:
        return _empty(error)
    inner_uv, constraints = _inner_corners(cells, origin, scale, B, e,
                                           np.asarray(seam_xyz, dtype=np.float64)[keep_v], error)
    res = _refine(geometry, B, loop_uv[keep_v], np.asarray(seam_xyz, dtype=np.float64)[keep_v], e, inner_uv,
                  constraints, origin, scale, error, options.refine_passes)
    if res is None:
        return _empty(error)
    tri, uv, xyz, err_t, crossings, why = res
    mesh = _finish(geometry, texture, uv, xyz, tri, np.asarray(seam_id)[keep_v], err_t, error, crossings)
    mesh.short_of_target = why if mesh.error > mesh.target else ""
    return mesh


def _trim_box(s: Surface, loop_uv):
    """(u0, u1, v0, v1): the loops' parameter box inside the surface's domain, or None if empty."""
    d0 = np.asarray(s.domain)
    lo = np.maximum(loop_uv.min(0), d0[[0, 2]])
    hi = np.minimum(loop_uv.max(0), d0[[1, 3]])
    if np.any(hi <= lo):
        return None
    return (lo[0], hi[0], lo[1], hi[1])


_LIBM_LOG = np.frompyfunc(lambda x: math.log(x) if x > 0 else (-math.inf if x == 0 else math.nan), 1, 1)


def _plane(cells, box):
    """Origin and per-axis scale of the CDT's plane: the median leaf cell is
    square (the cells carry the error metric, and Delaunay on near-square
    cells keeps them), within the unit square (the box's longer side in
    (u, v) is the unit)."""
    lo = np.array([box[0], box[2]])
    hi = np.array([box[1], box[3]])
    # the C library's log and exp, as in the compiled kernel: numpy's are the
    # CPU's (SVML on AVX-512, 1 ulp off libm's on 5 % of exp's arguments), and
    # one ulp of the plane's scale moves the CDT's ties
    logs = _LIBM_LOG((cells[:, 1] - cells[:, 0]) / (cells[:, 3] - cells[:, 2])).astype(np.float64)
    ratio = math.exp(float(np.median(logs)))
    scale = np.array([1.0, ratio]) if ratio <= 1 else np.array([1.0 / ratio, 1.0])
    return lo, scale / (hi - lo).max()


def _to_plane(uv, origin, scale):
    return (uv - origin) * scale


def _trim_edges(P, loop_offsets):
    """Loop points in the plane (n, 2) merged where they coincide (a collapsed
    spike; the CDT treats points a few ulps apart as duplicates: merged on a
    1e-11 grid): the kept points' indices (first of each) and the loop
    segments (k, 2) between kept points, unique, each loop closed."""
    n_loop = len(P)
    nxt = np.arange(1, n_loop + 1)
    nxt[loop_offsets[1:] - 1] = loop_offsets[:-1]
    _, first, inv = np.unique(np.round(P / 1e-11), axis=0, return_index=True, return_inverse=True)
    keep_v = np.sort(first)
    remap = np.empty(len(first), np.int64)
    remap[np.argsort(first)] = np.arange(len(first))
    vid = remap[inv.ravel()]  # loop point -> CDT vertex
    e = np.column_stack([vid, vid[nxt]])
    e = e[e[:, 0] != e[:, 1]]
    if len(e):
        e = np.unique(np.sort(e, axis=1), axis=0)
    return keep_v, e


def _inner_corners(cells, origin, scale, B, e, bnd_xyz, error):
    """The kd corners inside the trim region and away from its segments
    (their (u, v); ``_corner_gaps``), and the constraints: the loop segments ``e`` followed by
    the sides of the cells clear of every trim segment, as indices into the
    CDT's vertices (B, then the inner corners).  Delaunay over the bare
    corners ties thin cells across columns; their sides keep them."""
    seg_a, seg_b = B[e[:, 0]], B[e[:, 1]]
    corners, cid = np.unique(np.concatenate([cells[:, [0, 2]], cells[:, [1, 2]], cells[:, [1, 3]], cells[:, [0, 3]]]),
                             axis=0, return_inverse=True)
    cid = cid.ravel().reshape(4, -1).T  # (k, 4) corner ids, counter-clockwise
    C = _to_plane(corners, origin, scale)
    gap = 1e-7 * float((B.max(0) - B.min(0)).max())
    ok = _inside(C, seg_a, seg_b)
    ok[ok] = _clear_of_segments(C[ok], seg_a, seg_b,
                                _corner_gaps(seg_a, seg_b, bnd_xyz[e[:, 0]], bnd_xyz[e[:, 1]], error, gap))
    lo_c = _to_plane(cells[:, [0, 2]], origin, scale) - gap
    hi_c = _to_plane(cells[:, [1, 3]], origin, scale) + gap
    clear = ok[cid].all(1) & ~_hits_rect(lo_c, hi_c, seg_a, seg_b)
    index = np.cumsum(ok) - 1 + len(B)
    ce = _cell_edges(corners, ok, cells[clear])
    ce = index[ce] if len(ce) else ce
    return corners[ok], (np.concatenate([e, ce]) if len(ce) else e)


def _refine(s: Surface, B, bnd_uv, bnd_xyz, e, inner_uv, constraints, origin, scale, error, passes):
    """CDT, then check passes: the failing triangles' longest inner sides are
    split (``_split_failing``) and the CDT redone, ``passes`` times at most.
    Returns triangles, (u, v), positions (the boundary's from the Seam
    Graph), per-triangle errors, the CDT's crossing vertices and why the
    passes stopped short ("offset", "stalled", "passes"); None when nothing
    is inside."""
    seg_a, seg_b = B[e[:, 0]], B[e[:, 1]]
    nb = len(B)
    # how far the Seam Graph puts each boundary vertex off this surface (the file's gap, the cut's moves)
    bnd_off = bnd_xyz - surface_points(s, bnd_uv[:, 0], bnd_uv[:, 1])
    history = []  # (largest fixable error, triangles) after each pass
    for p in range(passes + 1):
        verts = np.concatenate([B, _to_plane(inner_uv, origin, scale)])
        tri, all_v = _triangulate(verts, constraints, seg_a, seg_b, len(e))
        n_in = len(verts)
        extra = all_v[n_in:]  # intersections of crossing trim segments
        uv = np.concatenate([bnd_uv, inner_uv, extra / scale + origin])
        xyz = np.empty((len(uv), 3))
        xyz[:nb] = bnd_xyz
        xyz[nb:] = surface_points(s, uv[nb:, 0], uv[nb:, 1]) if len(uv) > nb else 0
        if not len(tri):
            return None
        off = np.zeros_like(xyz)
        off[:nb] = bnd_off
        err_t, fixable, worst_uv, inner_side = _triangle_errors(s, uv, xyz, tri, e, off)
        bad = fixable > error
        history.append((float(fixable.max()), len(tri)))
        if not bad.any():
            why = "offset"  # above target, if at all, by its boundary vertices' offset alone
            break
        why = "stalled" if _stalled(history) else "passes"
        if p == passes or why == "stalled":
            break
        new_uv, constraints = _split_failing(tri[bad], inner_side[bad], worst_uv[bad], _to_plane(uv, origin, scale),
                                             uv, n_in, constraints)
        inner_uv = np.concatenate([inner_uv, new_uv])
    return tri, uv, xyz, err_t, len(extra), why


_STALL_WINDOW, _STALL_GAIN, _STALL_GROWTH = 4, 0.05, 6.0


def _stalled(history, window: int = _STALL_WINDOW, gain: float = _STALL_GAIN, growth: float = _STALL_GROWTH) -> bool:
    """Over the last ``window`` passes the triangles grew ``growth``-fold and
    the largest error fell by less than ``gain`` of it: what is left is not
    the interior's (a triangle on a trim segment whose surface image strays
    from its 3D chord keeps that share at its samples however often it is
    split: tail section face 341 doubled its triangles every pass, 18,065
    after 16 passes against BRepMesh's 8, at 1.62e from the 4th pass on).
    ``history``: (largest error, triangles) per pass. A plain "no gain in 3
    passes" stopped four filleted-part patches at 1e-4x that were still
    converging (measured maximum 1.56e against 1.07e). The patch then
    reports the error it reached (``PatchMesh.short_of_target``)."""
    if len(history) <= window:
        return False
    (e0, n0), (e1, n1) = history[-1 - window], history[-1]
    return e1 > (1 - gain) * e0 and n1 > growth * n0


def _split_failing(tb, inner_side, worst_uv, T_plane, uv, n_in, constraints):
    """New (u, v) points for the failing triangles ``tb``: the midpoint of the
    longest inner side of each (Rivara-like; inserting the worst sample alone
    let Delaunay re-form long slivers), else its worst sample; a split
    constraint side becomes two constraints through its midpoint.  New
    points get ids from ``n_in`` on, midpoints first."""
    T = T_plane[tb]
    side = np.linalg.norm(T[:, [1, 2, 0]] - T, axis=2)  # side k: vertex k -> k+1
    ends_a, ends_b = tb, tb[:, [1, 2, 0]]
    side = np.where(inner_side & (ends_a < n_in) & (ends_b < n_in), side, -1.0)
    k = side.argmax(1)
    r = np.arange(len(tb))
    has = side[r, k] > 0
    sa, sb = ends_a[r, k][has], ends_b[r, k][has]
    pair = np.unique(np.sort(np.column_stack([sa, sb]), axis=1), axis=0)
    mid = 0.5 * (uv[pair[:, 0]] + uv[pair[:, 1]])
    new_id = n_in + np.arange(len(mid))
    cs = np.sort(constraints, axis=1)
    code = cs[:, 0] * (n_in + 1) + cs[:, 1]
    pcode = pair[:, 0] * (n_in + 1) + pair[:, 1]
    hit = np.isin(code, pcode)
    if hit.any():
        m_id = new_id[np.searchsorted(pcode, code[hit])]  # pcode is sorted (np.unique)
        constraints = np.concatenate([cs[~hit], np.column_stack([cs[hit, 0], m_id]),
                                      np.column_stack([m_id, cs[hit, 1]])])
    return np.concatenate([mid, worst_uv[~has]]), constraints


def _finish(geometry: Surface, texture: Surface, uv, xyz, tri, bnd_id, err_t, error, crossings) -> PatchMesh:
    """The mesh of the used vertices: triangles counter-clockwise seen from
    the face's normal side (counter-clockwise in (u, v) faces along Su x Sv;
    a reversed face flips), exact normals, texture coordinates from the
    texture NURBS."""
    n_tri = len(tri)
    tri = _cancel_folds(tri, bnd_id)
    folds = (n_tri - len(tri)) // 2
    if geometry.reversed:
        tri = tri[:, ::-1]
    used = np.zeros(len(uv), bool)
    used[tri.ravel()] = True
    new_index = np.cumsum(used) - 1
    tri = new_index[tri].astype(np.int32)
    uv, xyz = uv[used], xyz[used]
    seam_point = np.full(len(used), -1, np.int64)
    seam_point[:len(bnd_id)] = bnd_id
    seam_point = seam_point[used]
    d = np.asarray(geometry.domain)
    uvc = np.column_stack([np.clip(uv[:, 0], d[0], d[1]), np.clip(uv[:, 1], d[2], d[3])])
    normal = surface_normals(geometry, uvc[:, 0], uvc[:, 1])
    st = surface_points(texture, uvc[:, 0], uvc[:, 1])[:, :2]
    return PatchMesh(uv=uv, xyz=xyz, normal=normal, st=st, triangles=tri, seam_point=seam_point,
                     error=float(err_t.max()) if len(err_t) else 0.0, target=float(error), crossings=crossings,
                     folds=folds)


def _cancel_folds(tri, bnd_id):
    """Drop pairs of triangles on the same three 3D points with opposite
    orientation: a fold, where the CDT joined an inner point to both UV ends
    of a pole around a point between them, or where a closed seam is down to
    two points and no inner point is needed at this error (a cylinder wall
    whose circles are diameters folds flat: every triangle has its mirror
    and the patch draws nothing, its surface within the error of the doubled
    seams). Together they cover nothing; welded by position they made edges
    with four triangles."""
    if not len(tri):
        return tri
    wid = np.arange(int(tri.max()) + 1, dtype=np.int64)
    k = min(len(bnd_id), len(wid))
    b = np.asarray(bnd_id[:k], dtype=np.int64)
    wid[:k] = np.where(b >= 0, len(wid) + b, wid[:k])  # one id per 3D seam point
    W = wid[tri]
    order = np.argsort(W, axis=1, kind="stable")
    even = ((order[:, 1] - order[:, 0]) % 3) == 1  # a rotation of the sorted order
    key = np.sort(W, axis=1)
    distinct = (key[:, 0] != key[:, 1]) & (key[:, 1] != key[:, 2])
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    n_even = np.bincount(inv, even & distinct, len(cnt))
    fold = distinct & (cnt[inv] == 2) & (n_even[inv] == 1)
    return tri[~fold]


def cancel_fins(meshes: dict, group=None) -> tuple[dict, int]:
    """The meshes without fins: two triangles of different patches on the
    same three Seam Graph points.  The patches' seams stay shared, but both
    span the same chord to the same third seam point, so together they are a
    sheet with no inside; welded by position, its chords had four triangles.
    Two patches on either side of a seam, both pinched at one of its ends
    (a narrow ring and a short cylinder whose seam lines collapsed onto the
    same point, both drawing the ear of the seam there; wheel rim with the
    seamgraph stage's fold rule, errors in [1e-2, 1e-1]x, seed 105:
    patches 210 and 214 at point 283). ``_cancel_folds`` is the same
    within one patch. Dropping both leaves the chords with two triangles
    each and the seam segment between them with none.

    The flat rectangle of a cylinder hole at 1e-2x is the common case: its
    two half-cylinders, their semicircles down to a diameter each, both draw
    it (nist_ctc_02: 128 such triangles, 32 of the 36 non-manifold edges of
    its uniform cut; the headband's 16 and the pcb board's 4 are all fins).

    ``meshes``: {patch: PatchMesh}; ``group`` (optional, per patch id): only
    patches of one group pair up (the instances of an assembly: each keeps
    its own closed mesh). Returns the meshes (a patch without fins keeps its
    PatchMesh object; one with fins gets a copy without them, its unused
    vertices dropped, ``fins`` counting them) and the triangles dropped."""
    drawn = [(i, m) for i, m in meshes.items() if len(m.triangles)]
    if not drawn:
        return meshes, 0
    # every drawn triangle's Seam Graph points, all patches in one array
    n_tri = np.array([len(m.triangles) for _, m in drawn])
    n_vert = np.array([len(m.seam_point) for _, m in drawn])
    tri = np.concatenate([m.triangles for _, m in drawn]).astype(np.int64)
    tri += np.repeat(np.cumsum(n_vert) - n_vert, n_tri)[:, None]
    k = np.sort(np.concatenate([m.seam_point for _, m in drawn])[tri], axis=1)
    ok = (k[:, 0] >= 0) & (k[:, 0] != k[:, 1]) & (k[:, 1] != k[:, 2])
    if not ok.any():
        return meshes, 0
    K = k[ok]
    O = np.repeat(np.array([i for i, _ in drawn], np.int64), n_tri)[ok]
    I = (np.arange(len(tri)) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri))[ok]
    _, inv, cnt = np.unique(K, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    pair = cnt[inv] == 2
    if not pair.any():
        return meshes, 0
    # the two of a pair in different patches (of one group): the owners differ
    lo = np.full(len(cnt), np.iinfo(np.int64).max)
    hi = np.full(len(cnt), -1)
    np.minimum.at(lo, inv, O)
    np.maximum.at(hi, inv, O)
    fin = pair & (lo[inv] != hi[inv])
    if group is not None:
        g = np.asarray(group)
        fin &= g[lo[inv]] == g[hi[inv]]
    if not fin.any():
        return meshes, 0
    out = dict(meshes)
    for i in np.unique(O[fin]).tolist():
        m = meshes[i]
        keep = np.ones(len(m.triangles), bool)
        keep[I[fin & (O == i)]] = False
        used = np.zeros(len(m.xyz), bool)
        used[m.triangles[keep].ravel()] = True
        new_index = (np.cumsum(used) - 1).astype(m.triangles.dtype)
        out[i] = replace(m, uv=m.uv[used], xyz=m.xyz[used], normal=m.normal[used], st=m.st[used],
                         triangles=new_index[m.triangles[keep]], seam_point=m.seam_point[used],
                         fins=int((~keep).sum()))
    return out, int(fin.sum())


def _triangle_errors(s: Surface, uv, xyz, tri, boundary_edges, offset):
    """Per triangle: the largest sampled distance, the largest part of it that
    more vertices can remove, and the parameters where that is. ``offset``:
    each vertex's position less its surface point (non-zero on the boundary
    only). A triangle on boundary vertices that sit off the surface (a sewing
    gap, a collapsed seam) carries their offset interpolated; no inner vertex
    changes that, so the check pass splits by the rest (the distance of the
    triangle on the vertices' surface points). On the models measured this
    changed no triangle count; where splitting does not converge for other
    reasons, ``_stalled`` stops it."""
    bary = _BARY
    # midpoints of edges that are not trim segments (those are the seam's own chords)
    m = len(tri)
    e_all = np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], axis=1)  # (m, 3, 2)
    es = np.sort(e_all, axis=2)
    code = es[..., 0] * (len(uv) + 1) + es[..., 1]
    bcode = np.sort(boundary_edges, axis=1)
    bcode = bcode[:, 0] * (len(uv) + 1) + bcode[:, 1]
    inner_edge = ~np.isin(code, bcode)
    mids = np.array([[0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]])
    W = np.concatenate([bary, mids])  # (7, 3)
    UVt = uv[tri]  # (m, 3, 2)
    Xt = xyz[tri]
    suv = np.einsum("kj,mjd->mkd", W, UVt)
    lin = np.einsum("kj,mjd->mkd", W, Xt)
    SKL = surface_derivs(s, suv[..., 0].ravel(), suv[..., 1].ravel(), 1)
    S = SKL[0, 0].reshape(m, len(W), 3)
    Su, Sv = SKL[1, 0].reshape(S.shape), SKL[0, 1].reshape(S.shape)
    ow = np.einsum("kj,mjd->mkd", W, offset[tri])
    d = _projected_deviation(s, suv, S, Su, Sv, lin)
    fix = _projected_deviation(s, suv, S, Su, Sv, lin - ow, S - lin + ow)
    d[:, len(bary):] = np.where(inner_edge, d[:, len(bary):], 0.0)
    fix[:, len(bary):] = np.where(inner_edge, fix[:, len(bary):], 0.0)
    w = fix.argmax(1)
    r = np.arange(m)
    return d.max(1), fix[r, w], suv[r, w], inner_edge


def _empty(error) -> PatchMesh:
    z2, z3 = np.zeros((0, 2)), np.zeros((0, 3))
    return PatchMesh(uv=z2, xyz=z3, normal=z3, st=z2, triangles=np.zeros((0, 3), np.int32),
                     seam_point=np.zeros(0, np.int64), error=0.0, target=float(error))
