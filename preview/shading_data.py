"""Per-triangle data of the renderer's ``p2-parallax`` normal-map lookup.

The fragment shader reads the normal map where the view ray meets the
triangle's P2 surface, the quadratic triangle through its corners and, per
edge, the surface point closest to the edge's midpoint.  Its texture
coordinates there come, per triangle, from whichever of two quadratic (P2)
interpolations over the triangle is closer to t at the surface (``kind``,
chosen by ``table_is_closer``): of st itself, from the corners' st and t at
those midpoints (kind 0), or of (u, v), from the corners' and the
midpoints' (u, v), then t of that (u, v), read bilinearly from a table of
t over the patch's domain (``st_table``; kind 2).  All of it is computed
here once per mesh in float64 (translation invariant, so independent of
the eye), for all of a frame's new meshes at once (``batch``: one compiled
call per Newton step of every projection), and sent as flat vertex
attributes (``constants``; ``triangle_constants`` for one mesh).

With barycentrics ``B`` of the pixel on the flat triangle and ``d`` the unit
view ray:

- the P2 surface over barycentrics ``b`` is the flat point plus
  ``O(b) = 4 sum_{i<j} b_i b_j c_ij``, ``c_ij`` the closest surface point
  minus the edge's midpoint;
- the ray meets it where ``F(b) = b - B + h(O(b)) = 0``, ``h(x)`` being the
  barycentric step of ``x`` projected onto the triangle's plane along the
  ray (``x - (x.N / d.N) d``, through the in-plane gradients ``g_0, g_1``
  of ``b_0, b_1``);
- ``NEWTON_STEPS`` Newton steps on ``F`` (a 2x2 system: ``I + dh/db``)
  from ``B``; each step stops at the triangle's edge (``k = min(1, min over
  db_k < 0 of b_k / -db_k)``): beyond it, which grazing rays reach, the P2
  extrapolation is no surface, and unclamped such rays read flipped texels
  (2-3 % of the pixels of two wheel_rim fillets at 4 px were more than
  90 deg off);
- the interpolated quantity there (atlas texels, or table cells):
  ``q = q_2 + dq_0 b_0 + dq_1 b_1 + 4 sum_{i<j} b_i b_j delta_ij``,
  ``dq_k = q_k - q_2`` and ``delta_ij = q_ij - (q_i + q_j) / 2``; this is
  ``sum_i q_i b_i (2 b_i - 1) + sum_{i<j} 4 b_i b_j q_ij``;
- st: kind 0, q clamped to the patch's texel-centre box; kind 2, the table
  at q, bilinear, whose samples are clamped to that box when it is built.
  Either way a lookup never reads the gutter or a neighbour.

How it got here, each step emulated on the same triangles by
``bench/bench_compare.py --emulate`` (4 px, normal map on every triangle;
normal-map over per-vertex error) and then measured as rendered:

- Until 0.7.2 the shader took one step onto the tangent plane of the
  triangle's Phong tessellation (shape factor 1/2).  The ray meets a curved
  triangle far from where that plane says when it is not nearly
  perpendicular to it, and neither the height (the P2 surface's instead of
  Phong's) nor more such steps changed that.  Newton on the P2 surface:
  headphone 0.457 -> 0.251, propeller 0.477 -> 0.334, as1 0.488 -> 0.388
  with 3 steps (one step: 0.324, 0.376, 0.506; six: the same as three).
- P2 st missed t at the exact hit by 0.13-0.2 texel on the sunglasses lens,
  whose texture map bends over its big triangles, where t at the
  P2-interpolated (u, v) missed by 0.02.  The table alone: lens 0.491 ->
  0.253 and car body 0.208 -> 0.121, but filleted part 0.116 -> 0.326 and
  laptop case 0.164 -> 0.407: on a rational quarter circle (u, v) is the
  less even of the two and st, which follows the angle, the more.  With the
  choice: filleted part 0.099, lens 0.253, car body 0.120, laptop case
  0.164, nist_ctc_02 0.204 (P2 st 0.208, the table 0.282).
- The table has ``TABLE_SAMPLES`` 4 per texel and direction: its bilinear
  read misses t by 0.004 texel on average and 0.03 at most on the lens (2
  samples: 0.015 and 0.14, though the lens measured 0.236 with them, by
  chance; 8: 0.001 and 0.008, for 0.259).  The laptop case's table is
  4.5 MB of float32 and builds in 0.16 s.

Triangles whose vertex normals are good enough (``vertex_normals_suffice``)
are shaded with them instead, interpolated at the shifted barycentrics
``b`` (the shader takes the normal's change from the screen derivatives of
the barycentrics and of the interpolated normal, both linear in the
point): ``nmpreview --compare`` NM/V, 4 px and 0.67 px, before -> after
(0.4.2 packs, before stretch's ``bend_deg``):
wheel_rim 0.41 -> 0.37 and 0.53 -> 0.30; sunglasses_lens 0.67 -> 0.62 and
2.81 -> 1.59; tail_section 0.36 -> 0.36 and 0.35 -> 0.28; as1, headphone
and car_body unchanged.

The lookup follows ``bench/bench_compare.py``'s ``triangle_emulation``
(``p2_newton+choice``) and ``lookup`` here exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from nmcompile.nurbs import csr_derivs, csr_derivs_grids, csr_normals, csr_points, knot_domains, linspaces

EDGES = ((0, 1), (1, 2), (2, 0))
N_CONST = 32  # floats per triangle (8 vec4)
NEWTON_STEPS = 3  # onto the P2 surface; measured 1 / 2 / 3 / 6 (module doc): 3 is where it stops gaining
NEWTON_DONE = 1e-6  # ... or fewer, once a step moves the barycentrics less than this
TABLE_SAMPLES = 4  # st table samples per texel and direction (module doc)
TABLE_WIDTH = 4096  # the st table texture's width; a patch's samples run on across rows
# a triangle is shaded with its vertex normals (at the parallax-shifted point)
# where their interpolation misses the surface's normal by at most this share
# of the patch's normal-map error (its SAE), on patches whose SAE is at least
# VERTEX_FLOOR_DEG (below it the normal map is the better of the two: measured
# on as1's cubic cylinders, SAE 0.03 deg, vertex normals exact to 0.02 deg at
# the edge midpoints still lost 0.48 -> 0.57 of per-vertex error at 4 px)
VERTEX_SHARE = 0.5
VERTEX_FLOOR_DEG = 0.25
# ... and whose corner normals spread at most this much (the parallax step
# onto the Phong surface is only as good as the triangle is small against
# the curvature; measured with no limit / 20 / 8: filleted_part 0.249 /
# 0.244 / 0.244 of per-vertex error at 4 px, wheel_rim 0.26 / 0.26 / 0.264
# at 0.67 px; and with no vertex shading at all: wheel_rim 0.288,
# sunglasses_lens 1.11 at 0.67 px, against 0.26 and 0.975 with it)
VERTEX_SPREAD_DEG = 20.0
CONSTANT_DEG = 1e-4  # vertex normals this close everywhere: a constant normal, exact per vertex


def kernels_of(s) -> dict:
    """One ``nurbs.Surface`` as the CSR kernels take patches (``model.Patches.kernel_arrays``)."""
    nu, nv = s.Pw.shape[:2]
    i64 = lambda *x: np.array(x, np.int64)  # noqa: E731
    return dict(pu=i64(s.degree_u), pv=i64(s.degree_v), nu=i64(nu), nv=i64(nv), ku=s.knots_u, kuo=i64(0, len(s.knots_u)),
                kv=s.knots_v, kvo=i64(0, len(s.knots_v)), Pw=np.ascontiguousarray(s.Pw.reshape(-1, 4)),
                po=i64(0, nu * nv), reversed=np.array([s.reversed]))


def _runs(pp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The CSR groups of points whose patches ``pp`` come in runs: (patch of each run, offsets)."""
    if not len(pp):
        return np.zeros(0, np.int64), np.zeros(1, np.int64)
    start = np.flatnonzero(np.concatenate([[True], pp[1:] != pp[:-1]]))
    return pp[start], np.append(start, len(pp)).astype(np.int64)


def _points(K: dict, pp, u, v) -> np.ndarray:
    which, off = _runs(pp)
    return csr_points(K, which, u, v, off)


def _closest(K: dict, pp: np.ndarray, u, v, P, iters: int = 8, tol: float = 1e-10):
    """``closest_points`` of points on patches ``pp`` (runs) of the CSR patches ``K``: one
    compiled evaluation per Newton step for all of them, each point's steps its own."""
    u = np.array(u, dtype=np.float64)
    v = np.array(v, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    dom = knot_domains(K, pp)
    lo_u, hi_u, lo_v, hi_v = dom.T
    scale = np.maximum(np.maximum(hi_u - lo_u, hi_v - lo_v), 1e-300)
    k = np.arange(len(u))
    for _ in range(iters):
        if not len(k):
            break
        which, off = _runs(pp[k])
        D, _ = csr_derivs(K, which, u[k], v[k], off, 2)
        r = P[k] - D[0, 0]
        Su, Sv = D[1, 0], D[0, 1]
        a, b, c = (np.einsum("ij,ij->i", x, y) for x, y in ((Su, Su), (Su, Sv), (Sv, Sv)))
        f, g = np.einsum("ij,ij->i", Su, r), np.einsum("ij,ij->i", Sv, r)
        an, bn, cn = (x - np.einsum("ij,ij->i", r, y) for x, y in ((a, D[2, 0]), (b, D[1, 1]), (c, D[0, 2])))
        newton = (an > 0) & (an * cn - bn * bn > 1e-12 * (a * c + 1e-300))
        a, b, c = np.where(newton, an, a), np.where(newton, bn, b), np.where(newton, cn, c)
        det = a * c - b * b
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            du = np.nan_to_num((c * f - b * g) / det, nan=0.0, posinf=0.0, neginf=0.0)
            dv = np.nan_to_num((a * g - b * f) / det, nan=0.0, posinf=0.0, neginf=0.0)
        un, vn = np.clip(u[k] + du, lo_u[k], hi_u[k]), np.clip(v[k] + dv, lo_v[k], hi_v[k])
        moved = np.maximum(np.abs(un - u[k]), np.abs(vn - v[k])) > tol * scale[k]
        u[k], v[k] = un, vn
        k = k[moved]
    return u, v


def closest_points(s, u, v, P, iters: int = 8, tol: float = 1e-10):
    """(u, v) of the surface points closest to P (N, 3): Newton on the squared
    distance from (u, v) (Gauss-Newton where its Hessian is not positive
    definite), clamped to the surface's domain; a point stops once its step
    is below ``tol`` of the domain.  Full Newton, not Gauss-Newton alone: the
    midpoints of coarse chords lie millimetres off a curved surface, where
    Gauss-Newton converges only linearly."""
    return _closest(kernels_of(s), np.zeros(len(np.atleast_1d(u)), np.int64), u, v, P, iters, tol)


@dataclass(frozen=True)
class Batch:
    """The triangles of one or many patch meshes, mesh after mesh: per triangle
    its patch in the CSR patches ``geometry`` / ``texture``
    (``model.Patches.kernel_arrays``; ``patch``) and in the scene
    (``scene_patch``: the st table's and the atlas rectangles' index), and
    its corners' points ``V``, normals ``N``, (u, v) ``UV`` and st ``ST``
    (T, 3, .); ``surface_of(patch)``: the ``nurbs.Surface`` (asked for only
    at singular points, for their limit normals).  Everything per mesh of a
    frame is computed for all its new meshes at once, in a few compiled
    calls (car body orbit: 150 new meshes a frame, each 1-2 ms of numpy
    calls when done one by one)."""

    geometry: dict
    texture: dict | None
    patch: np.ndarray
    scene_patch: np.ndarray
    V: np.ndarray
    N: np.ndarray
    UV: np.ndarray
    ST: np.ndarray
    surface_of: object

    @property
    def T(self) -> int:
        return len(self.patch)


def batch(geometry: dict, texture: dict | None, items, surface_of) -> tuple[Batch, np.ndarray]:
    """The ``Batch`` of ``items`` ((patch, scene patch, mesh), ...) and each mesh's
    first triangle (offsets, len(items) + 1)."""
    tris = [np.asarray(m.triangles, dtype=np.int64) for _, _, m in items]
    counts = np.array([len(t) for t in tris], np.int64)
    toff = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def cat(name, d):
        parts = [np.asarray(getattr(m, name), dtype=np.float64)[t] for (_, _, m), t in zip(items, tris) if len(t)]
        return np.concatenate(parts) if parts else np.zeros((0, 3, d))

    b = Batch(geometry, texture, np.repeat([p for p, _, _ in items], counts).astype(np.int64),
              np.repeat([q for _, q, _ in items], counts).astype(np.int64),
              cat("xyz", 3), cat("normal", 3), cat("uv", 2), cat("st", 2), surface_of)
    return b, toff


def one(geometry, texture, m, scene_patch: int = 0) -> Batch:
    """One patch mesh ``m`` on the ``nurbs.Surface`` ``geometry`` (texture ``texture`` or None)."""
    return batch(kernels_of(geometry), None if texture is None else kernels_of(texture), [(0, scene_patch, m)],
                 lambda _: geometry)[0]


def _per_corner(b: Batch, k: int) -> np.ndarray:
    """Each triangle's patch, once per point of k points per triangle (triangle-major)."""
    return np.repeat(b.patch, k)


@dataclass(frozen=True)
class Midpoints:
    """Per triangle and edge (0-1, 1-2, 2-0), the surface point closest to the
    edge's midpoint: its (u, v) (T, 3, 2), point (T, 3, 3) and st in [0, 1] (T, 3, 2)."""

    uv: np.ndarray
    xyz: np.ndarray
    st: np.ndarray


def midpoints(b: Batch) -> Midpoints:
    """``Midpoints`` of every triangle of ``b`` (st zero without a texture):
    Newton projection of each edge's 3D midpoint, from its uv midpoint."""
    T = b.T
    if not T:
        return Midpoints(np.zeros((0, 3, 2)), np.zeros((0, 3, 3)), np.zeros((0, 3, 2)))
    P = np.stack([0.5 * (b.V[:, i] + b.V[:, j]) for i, j in EDGES], 1).reshape(-1, 3)
    uv = np.stack([0.5 * (b.UV[:, i] + b.UV[:, j]) for i, j in EDGES], 1).reshape(-1, 2)
    pp = _per_corner(b, 3)
    u, v = _closest(b.geometry, pp, uv[:, 0], uv[:, 1], P)
    xyz = _points(b.geometry, pp, u, v)
    st = _points(b.texture, pp, u, v)[:, :2] if b.texture is not None else np.zeros((3 * T, 2))
    return Midpoints(np.column_stack([u, v]).reshape(T, 3, 2), xyz.reshape(T, 3, 3), st.reshape(T, 3, 2))


def edge_midpoint_uv(geometry, m) -> np.ndarray:
    """(T, 3, 2) parameters of the surface points closest to the midpoints
    of each triangle's edges (0-1, 1-2, 2-0) of patch mesh ``m``: ``midpoints``' (u, v)."""
    return midpoints(one(geometry, None, m)).uv


def edge_midpoints(geometry, texture, m) -> Midpoints:
    """``midpoints`` of patch mesh ``m``."""
    return midpoints(one(geometry, texture, m))


@dataclass(frozen=True)
class StTable:
    """t(u, v) of every patch sampled on a grid over its domain (``st_table``):
    ``values`` (rows, TABLE_WIDTH, 2) float32 atlas texel coordinates, patch
    after patch, each grid row-major (u outer); per patch its first sample
    ``offset``, grid ``size`` (n_u, n_v) and ``domain`` (u0, u1, v0, v1)."""

    values: np.ndarray
    offset: np.ndarray
    size: np.ndarray
    domain: np.ndarray

    def cells(self, i, uv: np.ndarray) -> np.ndarray:
        """(u, v) (N, 2) of patch i (one, or one per point) in its grid's cells: sample (a, b) is at (a, b)."""
        i = np.broadcast_to(np.asarray(i, np.int64), (len(uv),))
        u0, u1, v0, v1 = self.domain[i].T
        nu, nv = self.size[i].T
        return np.column_stack([(uv[:, 0] - u0) / np.maximum(u1 - u0, 1e-300) * (nu - 1),
                                (uv[:, 1] - v0) / np.maximum(v1 - v0, 1e-300) * (nv - 1)])

    def read(self, offset: np.ndarray, size: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The shader's bilinear read at cells ``g`` (N, 2), per point its patch's
        ``offset`` (N,) and ``size`` (N, 2): texel coordinates (N, 2)."""
        flat = self.values.reshape(-1, 2)
        hi = size.astype(np.float64) - 1
        g = np.clip(g, 0.0, hi)
        a = np.minimum(np.floor(g), hi - 1).astype(np.int64)
        f = g - a
        at = lambda da, db: flat[offset + (a[:, 0] + da) * size[:, 1] + a[:, 1] + db].astype(np.float64)  # noqa: E731
        return ((1 - f[:, :1]) * ((1 - f[:, 1:]) * at(0, 0) + f[:, 1:] * at(0, 1))
                + f[:, :1] * ((1 - f[:, 1:]) * at(1, 0) + f[:, 1:] * at(1, 1)))


def st_table(patches, rects, samples: int = TABLE_SAMPLES) -> StTable:
    """t(u, v) of every patch (``model.Patches``) on a grid of ``samples`` x W + 1 by
    ``samples`` x H + 1 points over its domain (W x H its atlas rectangle ``rects``,
    (P, 4) x0, y0, W, H), in atlas texel coordinates clamped to its texel-centre
    box; all grids in one compiled call."""
    rects = np.asarray(rects, dtype=np.float64)
    P = len(rects)
    if not P:
        return StTable(np.zeros((1, TABLE_WIDTH, 2), np.float32), np.zeros(0, np.int64), np.zeros((0, 2), np.int64),
                       np.zeros((0, 4)))
    k = patches.kernel_arrays(texture=True)
    which = np.arange(P)
    dom = knot_domains(k, which)
    size = np.column_stack([samples * np.maximum(rects[:, 2], 1) + 1,
                            samples * np.maximum(rects[:, 3], 1) + 1]).astype(np.int64)
    u, uoff = _ragged_linspaces(dom[:, 0], dom[:, 1], size[:, 0])
    v, voff = _ragged_linspaces(dom[:, 2], dom[:, 3], size[:, 1])
    SKL, _ = csr_derivs_grids(k, which, u, uoff, v, voff, 0)
    st = SKL[0, 0][:, :2]
    n = size[:, 0] * size[:, 1]
    owner = np.repeat(which, n)
    x0, y0, W, H = (rects[owner, c] for c in range(4))
    tex = np.column_stack([np.clip(x0 + st[:, 0] * (W - 1), x0, x0 + np.maximum(W - 1, 0)),
                           np.clip(y0 + st[:, 1] * (H - 1), y0, y0 + np.maximum(H - 1, 0))])
    total = int(n.sum())
    rows = -(-total // TABLE_WIDTH)
    values = np.zeros((rows * TABLE_WIDTH, 2), np.float32)
    values[:total] = tex
    offset = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
    return StTable(values.reshape(rows, TABLE_WIDTH, 2), offset, size, dom)


def fitting_st_table(patches, rects, max_rows: int) -> StTable:
    """``st_table`` with ``TABLE_SAMPLES``, or 2 or 1 samples where that would be
    more than ``max_rows`` rows (the texture's height limit), or for no patch
    at all (the lookup then takes P2 st on every triangle)."""
    for samples in dict.fromkeys((TABLE_SAMPLES, 2, 1)):
        table = st_table(patches, rects, samples)
        if table.values.shape[0] <= max_rows:
            return table
    return st_table(patches, np.asarray(rects)[:0])


def _ragged_linspaces(lo: np.ndarray, hi: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.linspace(lo[i], hi[i], n[i])`` of every i, one after the other, and their offsets:
    one ``linspaces`` call per distinct count (a few: the atlas rectangles' sizes)."""
    off = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    out = np.empty(int(off[-1]))
    for c in np.unique(n):
        sel = np.flatnonzero(n == c)
        out[off[sel][:, None] + np.arange(c)] = linspaces(lo[sel], hi[sel], int(c))
    return out, off


def _p2(b, corners, mids):
    """P2 interpolation at barycentrics b (3,) of per-triangle corner values (T, 3, k) and edge-midpoint values (T, 3, k)."""
    q = np.einsum("k,tkd->td", b * (2 * b - 1), corners)
    for e, (i, j) in enumerate(EDGES):
        q = q + 4 * b[i] * b[j] * mids[:, e]
    return q


TEST_POINTS = np.array([[0.5, 0.25, 0.25], [0.25, 0.5, 0.25], [0.25, 0.25, 0.5]])


def _rects(rects, scene_patch) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle its atlas rectangle's origin (x0, y0) and texel scale (W - 1, H - 1)."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)[scene_patch]
    return r[:, 0:2], r[:, 2:4] - 1


def closer_by_table(b: Batch, mids: Midpoints, table: StTable, rects) -> np.ndarray:
    """(T,) bool: whether st read from the table at the P2-interpolated (u, v)
    misses t at the surface point closest to the P2 surface's point by less
    than the P2-interpolated st does, the larger miss of three interior points
    (``TEST_POINTS``), in texels.  Where the texture bends over a big triangle
    (the sunglasses lens) the table is closer; where (u, v) is the less even
    of the two, as on a rational quarter circle whose st follows the angle
    (the filleted part's fillets), P2 st is.  ``rects``: the atlas
    rectangles, indexed by ``b.scene_patch``."""
    T = b.T
    if not T:
        return np.zeros(0, bool)
    org, sc = _rects(rects, b.scene_patch)
    k = len(TEST_POINTS)
    per = lambda f: np.stack([f(w) for w in TEST_POINTS], 1).reshape(T * k, -1)  # noqa: E731  triangle-major
    X = per(lambda w: _p2(w, b.V, mids.xyz))
    uvq = per(lambda w: _p2(w, b.UV, mids.uv))
    stq = per(lambda w: _p2(w, b.ST, mids.st)) * np.repeat(sc, k, 0)
    pp = _per_corner(b, k)
    u, v = _closest(b.geometry, pp, uvq[:, 0], uvq[:, 1], X)
    exact = _points(b.texture, pp, u, v)[:, :2] * np.repeat(sc, k, 0)
    sp = np.repeat(b.scene_patch, k)
    read = table.read(table.offset[sp], table.size[sp], table.cells(sp, uvq)) - np.repeat(org, k, 0)
    miss_st = np.linalg.norm(stq - exact, axis=1).reshape(T, k).max(axis=1)
    miss_table = np.linalg.norm(read - exact, axis=1).reshape(T, k).max(axis=1)
    return miss_table < miss_st


def table_is_closer(geometry, texture, m, mids: Midpoints, table: StTable, i: int, rect) -> np.ndarray:
    """``closer_by_table`` of patch i's mesh ``m`` (``nurbs.Surface`` geometry and texture)."""
    rects = np.zeros((i + 1, 4))
    rects[i] = rect
    return closer_by_table(one(geometry, texture, m, i), mids, table, rects)


def constants(b: Batch, mids: Midpoints, table: StTable, rects, use_table: np.ndarray) -> np.ndarray:
    """(T, N_CONST) float64 per-triangle constants of the lookup (module
    doc): g_0, g_1 (per length), c_01, c_12, c_20 (lengths), then, per
    triangle, q_2, dq_0, dq_1, delta_01, delta_12, delta_20 of the quantity it
    interpolates: table cells where ``use_table``, else atlas texels; the
    triangle's kind (2: the table, 0: P2 st; ``render`` sets 1 where
    ``vertex_normals_suffice``); and its patch's table row, grid size and
    column of its first sample (kind 2) or the texel-centre box of its atlas rectangle (x0, y0, x0 + W -
    1, y0 + H - 1) that P2 st is clamped to.  ``rects``: the atlas
    rectangles (x0, y0, W, H), indexed by ``b.scene_patch``; texel
    coordinates are ``x0 + s (W - 1)``."""
    T = b.T
    out = np.zeros((T, N_CONST))
    if not T:
        return out
    org, sc = _rects(rects, b.scene_patch)
    use = np.asarray(use_table, bool)
    sp = b.scene_patch
    V = b.V
    G = table.cells(np.repeat(sp, 3), b.UV.reshape(-1, 2)).reshape(T, 3, 2)
    GM = table.cells(np.repeat(sp, 3), mids.uv.reshape(-1, 2)).reshape(T, 3, 2)
    Q = np.where(use[:, None, None], G, org[:, None] + b.ST * sc[:, None])
    QM = np.where(use[:, None, None], GM, org[:, None] + mids.st * sc[:, None])
    e1, e2 = V[:, 0] - V[:, 2], V[:, 1] - V[:, 2]
    a11, a12, a22 = (np.einsum("nd,nd->n", p, q) for p, q in ((e1, e1), (e1, e2), (e2, e2)))
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) > 1e-300, det, np.inf)  # degenerate: no shift
    out[:, 0:3] = (a22[:, None] * e1 - a12[:, None] * e2) / det[:, None]
    out[:, 3:6] = (a11[:, None] * e2 - a12[:, None] * e1) / det[:, None]
    out[:, 15:17], out[:, 17:19], out[:, 19:21] = Q[:, 2], Q[:, 0] - Q[:, 2], Q[:, 1] - Q[:, 2]
    for k, (i, j) in enumerate(EDGES):
        out[:, 6 + 3 * k:9 + 3 * k] = mids.xyz[:, k] - 0.5 * (V[:, i] + V[:, j])
        out[:, 21 + 2 * k:23 + 2 * k] = QM[:, k] - 0.5 * (Q[:, i] + Q[:, j])
    out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    out[:, 27] = np.where(use, 2.0, 0.0)
    out[:, 28:30], out[:, 30:32] = org, org + np.maximum(sc, 0)
    # the first sample's row and column: each exact in float32 (a flat offset would not be past 2^24)
    out[use, 28], out[use, 31] = np.divmod(table.offset[sp[use]], TABLE_WIDTH)
    out[use, 29:31] = table.size[sp[use]]
    return out


def triangle_constants(m, mids: Midpoints, table: StTable, i: int, rect, use_table: np.ndarray) -> np.ndarray:
    """``constants`` of patch i's mesh ``m`` (atlas rectangle ``rect``)."""
    tri = np.asarray(m.triangles, dtype=np.int64)
    T = len(tri)
    f = lambda name: np.asarray(getattr(m, name), dtype=np.float64)[tri]  # noqa: E731
    b = Batch({}, None, np.zeros(T, np.int64), np.full(T, i, np.int64), f("xyz"), np.zeros((T, 3, 3)), f("uv"),
              f("st"), None)
    rects = np.zeros((i + 1, 4))
    rects[i] = rect
    return constants(b, mids, table, rects, use_table)


def vertex_normals_suffice(geometry, m, sae_deg: float, uvm=None) -> np.ndarray:
    """(T,) 1.0 where triangle t of patch mesh ``m`` is shaded with its vertex
    normals instead of the normal map: ``vertex_normals_good`` with the patch's SAE."""
    b = one(geometry, None, m)
    mid_uv = midpoints(b).uv if uvm is None else np.asarray(uvm, dtype=np.float64)
    return vertex_normals_good(b, mid_uv, np.full(b.T, float(sae_deg))).astype(np.float64)


def vertex_normals_good(b: Batch, mid_uv: np.ndarray, sae_deg: np.ndarray) -> np.ndarray:
    """(T,) bool: the largest angle between the normalized mean of the corner
    normals and the surface's normal, at the surface points closest to the
    edge midpoints (``mid_uv``) and to the centroid, is at most
    ``VERTEX_SHARE`` x the patch's SAE (``sae_deg``, per triangle), the SAE is
    at least ``VERTEX_FLOOR_DEG`` and the corner normals spread at most
    ``VERTEX_SPREAD_DEG``; or the normal is constant (that angle and the
    corners' spread at most ``CONSTANT_DEG``: planes, where the normal map
    could only add its quantization).  Where the normal map is coarse for its patch (a
    shallow cone whose normal turns 45 deg on a small circle gets 5 texels,
    and bilinear filtering cuts the circle: 1.4 deg at the exact st) while
    the triangles are fine, the vertex normals are the better normals."""
    if not b.T:
        return np.zeros(0, bool)
    worst, spread = normal_deviation(b, mid_uv)
    deg = np.where(sae_deg >= VERTEX_FLOOR_DEG, VERTEX_SHARE * sae_deg, -np.inf)  # below the floor: constant only
    return vertex_normals_within(worst, spread, deg)


def vertex_normals_within(worst, spread, deg) -> np.ndarray:
    """(T,) bool: triangles whose vertex normals do (``vertex_normal_deviation``'s
    ``worst`` and ``spread``): within ``deg`` of the surface with corner normals
    spread at most ``VERTEX_SPREAD_DEG``, or a constant normal (both at most
    ``CONSTANT_DEG``). The previewer (``vertex_normals_suffice``) and the glTF
    export (``ExportOptions.vertex_deg``) differ only in ``deg``."""
    # a constant normal (planes: corners and surface alike) is exact per
    # vertex, whatever deg; matching the surface at the measured points is
    # not enough there (nlerp is exact at a cylinder's radial projections, but
    # a quarter cylinder in two triangles is no plane)
    constant = (worst <= CONSTANT_DEG) & (spread <= CONSTANT_DEG)
    return constant | ((worst <= deg) & (spread <= VERTEX_SPREAD_DEG))


def normal_deviation(b: Batch, mid_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle of ``b``: (the largest angle in degrees between the
    normalized mean of its corner normals and the surface's normal, at the surface
    points closest to the edge midpoints (``mid_uv``) and to the centroid; the largest angle
    between two of its corner normals)."""
    T = b.T
    if not T:
        return np.zeros(0), np.zeros(0)
    N = b.N
    uc, vc = _closest(b.geometry, b.patch, b.UV[:, :, 0].mean(axis=1), b.UV[:, :, 1].mean(axis=1), b.V.mean(axis=1))
    uv = np.concatenate([np.asarray(mid_uv, dtype=np.float64), np.column_stack([uc, vc])[:, None]], axis=1)
    which, off = _runs(_per_corner(b, 4))
    exact = csr_normals(b.geometry, which, uv[..., 0].ravel(), uv[..., 1].ravel(), off, b.surface_of).reshape(T, 4, 3)
    mean = [N[:, a] + N[:, c] for a, c in EDGES] + [N.sum(axis=1)]
    worst = np.zeros(T)
    for k in range(4):
        h = mean[k] / np.maximum(np.linalg.norm(mean[k], axis=1, keepdims=True), 1e-30)
        c = np.abs(np.einsum("nd,nd->n", h, exact[:, k]))  # the orientation does not matter here
        worst = np.maximum(worst, np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))
    return worst, np.max([_angle_deg(N[:, a], N[:, c]) for a, c in EDGES], axis=0)


def vertex_normal_deviation(geometry, m, uvm=None) -> tuple[np.ndarray, np.ndarray]:
    """``normal_deviation`` of patch mesh ``m`` (``nurbs.Surface`` geometry)."""
    b = one(geometry, None, m)
    return normal_deviation(b, midpoints(b).uv if uvm is None else np.asarray(uvm, dtype=np.float64))


def _angle_deg(a, b):
    c = np.einsum("nd,nd->n", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def shift_share(b: np.ndarray, db: np.ndarray) -> np.ndarray:
    """(K,) the share k in [0, 1] of a barycentric shift db (K, 3) from b (K, 3)
    that stays on the triangle (the shader's clamp: b + k db >= 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(db < 0, b / np.maximum(-db, 1e-30), 1e30)
    return np.clip(room.min(axis=1), 0.0, 1.0)


def lookup(const: np.ndarray, table: StTable, b: np.ndarray, d: np.ndarray,
           steps: int = NEWTON_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """The shader's lookup in numpy: per pixel the triangle's constants
    (K, N_CONST), the barycentrics B on the flat triangle (K, 3) and the unit
    view ray d (K, 3); (st in atlas texels, barycentrics where the ray meets
    the P2 surface), both (K, .).  A triangle of kind 1 (vertex normals) is
    read as kind 0 here: the shader does not read the map there."""
    g0, g1 = const[:, 0:3], const[:, 3:6]
    c = [const[:, 6 + 3 * k:9 + 3 * k] for k in range(3)]
    dl = [const[:, 21 + 2 * k:23 + 2 * k] for k in range(3)]
    N = np.cross(g0, g1)
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300)
    dn = np.einsum("nd,nd->n", d, N)
    dn = np.where(np.abs(dn) > 1e-6, dn, np.where(dn < 0, -1e-6, 1e-6))

    def h(x):  # x projected onto the triangle's plane along the ray, as a step of (b_0, b_1)
        y = x - (np.einsum("nd,nd->n", x, N) / dn)[:, None] * d
        return np.einsum("nd,nd->n", g0, y), np.einsum("nd,nd->n", g1, y)

    B = np.asarray(b, dtype=np.float64)
    x = B.copy()
    live = (np.abs(const[:, 6:15]) > 0).any(axis=1)  # a flat triangle is its own P2 surface
    for _ in range(steps):
        b0, b1, b2 = x[:, 0:1], x[:, 1:2], x[:, 2:3]
        O = 4 * (b0 * b1 * c[0] + b1 * b2 * c[1] + b2 * b0 * c[2])
        O0 = 4 * (b1 * c[0] - b1 * c[1] + (b2 - b0) * c[2])  # dO/db_0 with b_2 = 1 - b_0 - b_1
        O1 = 4 * (b0 * c[0] + (b2 - b1) * c[1] - b0 * c[2])
        f0, f1 = h(O)
        f0, f1 = x[:, 0] - B[:, 0] + f0, x[:, 1] - B[:, 1] + f1
        (p0, q0), (p1, q1) = h(O0), h(O1)
        m00, m01, m10, m11 = 1 + p0, p1, q0, 1 + q1
        det = m00 * m11 - m01 * m10
        det = np.where(np.abs(det) > 1e-12, det, 1e-12)
        s0 = -(m11 * f0 - m01 * f1) / det
        s1 = -(m00 * f1 - m10 * f0) / det
        db = np.column_stack([s0, s1, -s0 - s1]) * live[:, None]
        k = shift_share(x, db)
        x = np.maximum(x + k[:, None] * db, 0.0)
        x /= x.sum(axis=1, keepdims=True)
        live &= np.abs(db).max(axis=1) * k >= NEWTON_DONE  # the shader's break: converged
    q = const[:, 15:17] + const[:, 17:19] * x[:, 0:1] + const[:, 19:21] * x[:, 1:2]
    q = q + 4 * sum((x[:, i] * x[:, j])[:, None] * dl[k] for k, (i, j) in enumerate(EDGES))
    st = np.clip(q, const[:, 28:30], const[:, 30:32])
    tab = const[:, 27] > 1.5
    if tab.any():
        offset = const[tab, 28].astype(np.int64) * TABLE_WIDTH + const[tab, 31].astype(np.int64)
        st[tab] = table.read(offset, const[tab, 29:31].astype(np.int64), q[tab])
    return st, x
