"""Per-triangle data of the renderer's ``p2-parallax`` normal-map lookup.

The fragment shader reads the normal map where the view ray meets the
triangle's P2 surface, the quadratic triangle through its corners and, per
edge, the surface point closest to the edge's midpoint, with texture
coordinates interpolated quadratically (P2) over the triangle, from its
corners' st and those midpoints' st.  Both need per-triangle constants,
computed here once per mesh in float64 (translation invariant, so
independent of the eye) and sent as flat vertex attributes
(``triangle_constants``).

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
- texture coordinates there, in atlas texels:
  ``st = st_lin(B) + dst_0 (b_0 - B_0) + dst_1 (b_1 - B_1) + 4 sum_{i<j}
  b_i b_j delta_ij``, ``dst_k = st_k - st_2`` and ``delta_ij = st_ij -
  (st_i + st_j) / 2``; this is ``sum_i st_i b_i (2 b_i - 1) + sum_{i<j} 4
  b_i b_j st_ij``.

Until 0.7.2 the shader took one step onto the tangent plane of the
triangle's Phong tessellation (shape factor 1/2) instead.  The ray meets a
curved triangle far from where that plane says when it is not nearly
perpendicular to it, and neither the height (the P2 surface's instead of
Phong's, emulated) nor more such steps changed that.  Emulated on the same
triangles by ``bench/bench_compare.py --emulate`` (4 px, normal map on
every triangle; normal-map over per-vertex error): headphone 0.457 -> 0.251,
propeller 0.477 -> 0.334, as1 0.488 -> 0.388 with 3 Newton steps (one step:
0.324, 0.376, 0.506; six: the same as three); the sunglasses lens
unchanged (0.49: its error is the P2 st's, 0.15 texel from the exact hit's).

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
(``p2_newton+p2_st``) and ``lookup`` here exactly.
"""

from __future__ import annotations

import numpy as np
from nmcompile.nurbs import surface_derivs, surface_normals, surface_points

EDGES = ((0, 1), (1, 2), (2, 0))
N_CONST = 32  # floats per triangle (8 vec4)
NEWTON_STEPS = 3  # onto the P2 surface; measured 1 / 2 / 3 / 6 (module doc): 3 is where it stops gaining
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


def closest_points(s, u, v, P, iters: int = 8, tol: float = 1e-10):
    """(u, v) of the surface points closest to P (N, 3): Newton on the squared
    distance from (u, v) (Gauss-Newton where its Hessian is not positive
    definite), clamped to the surface's domain; a point stops once its step
    is below ``tol`` of the domain.  Full Newton, not Gauss-Newton alone: the
    midpoints of coarse chords lie millimetres off a curved surface, where
    Gauss-Newton converges only linearly."""
    u = np.array(u, dtype=np.float64)
    v = np.array(v, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    lo_u, hi_u, lo_v, hi_v = s.domain
    scale = max(hi_u - lo_u, hi_v - lo_v, 1e-300)
    k = np.arange(len(u))
    for _ in range(iters):
        if not len(k):
            break
        D = surface_derivs(s, u[k], v[k], 2)
        r = P[k] - D[0, 0]
        Su, Sv = D[1, 0], D[0, 1]
        a, b, c = (np.einsum("ij,ij->i", x, y) for x, y in ((Su, Su), (Su, Sv), (Sv, Sv)))
        f, g = np.einsum("ij,ij->i", Su, r), np.einsum("ij,ij->i", Sv, r)
        an, bn, cn = (x - np.einsum("ij,ij->i", r, y) for x, y in ((a, D[2, 0]), (b, D[1, 1]), (c, D[0, 2])))
        newton = (an > 0) & (an * cn - bn * bn > 1e-12 * (a * c + 1e-300))
        a, b, c = np.where(newton, an, a), np.where(newton, bn, b), np.where(newton, cn, c)
        det = a * c - b * b
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        du = np.nan_to_num((c * f - b * g) / det, nan=0.0, posinf=0.0, neginf=0.0)
        dv = np.nan_to_num((a * g - b * f) / det, nan=0.0, posinf=0.0, neginf=0.0)
        un, vn = np.clip(u[k] + du, lo_u, hi_u), np.clip(v[k] + dv, lo_v, hi_v)
        moved = np.maximum(np.abs(un - u[k]), np.abs(vn - v[k])) > tol * scale
        u[k], v[k] = un, vn
        k = k[moved]
    return u, v


def edge_midpoint_uv(geometry, m) -> np.ndarray:
    """(T, 3, 2) parameters of the surface points closest to the midpoints
    of each triangle's edges (0-1, 1-2, 2-0): Newton projection of the 3D
    midpoint, from the uv midpoint."""
    tri = np.asarray(m.triangles, dtype=np.int64)
    T = len(tri)
    if not T:
        return np.zeros((0, 3, 2))
    X = np.asarray(m.xyz, dtype=np.float64)[tri]
    UV = np.asarray(m.uv, dtype=np.float64)[tri]
    P = np.concatenate([0.5 * (X[:, a] + X[:, b]) for a, b in EDGES])
    uv = np.concatenate([0.5 * (UV[:, a] + UV[:, b]) for a, b in EDGES])
    u, v = closest_points(geometry, uv[:, 0], uv[:, 1], P)
    return np.column_stack([u, v]).reshape(3, T, 2).transpose(1, 0, 2)


def edge_midpoint_st(geometry, texture, m, uv=None) -> np.ndarray:
    """(T, 3, 2) texture coordinates in [0, 1] at ``edge_midpoint_uv`` (or
    at ``uv``, its result): t(u, v)."""
    uv = (edge_midpoint_uv(geometry, m) if uv is None else uv).reshape(-1, 2)
    if not len(uv):
        return np.zeros((0, 3, 2))
    return surface_points(texture, uv[:, 0], uv[:, 1])[:, :2].reshape(-1, 3, 2)


def edge_midpoint_xyz(geometry, m, uv=None) -> np.ndarray:
    """(T, 3, 3) the surface points at ``edge_midpoint_uv`` (or at ``uv``, its
    result): the P2 surface's midpoints."""
    uv = (edge_midpoint_uv(geometry, m) if uv is None else uv).reshape(-1, 2)
    if not len(uv):
        return np.zeros((0, 3, 3))
    return surface_points(geometry, uv[:, 0], uv[:, 1]).reshape(-1, 3, 3)


def triangle_constants(m, mid_st: np.ndarray, mid_xyz: np.ndarray, rect) -> np.ndarray:
    """(T, N_CONST) float64 per-triangle constants of the lookup (module doc):
    g_0, g_1 (per length), dst_0, dst_1 (texels), 0, 0, c_01, c_12, c_20
    (lengths), delta_01, delta_12, delta_20 (texels), 0 (``render`` sets it
    to ``vertex_normals_suffice``), and the texel-centre box of the patch's
    atlas rectangle (x0, y0, x0 + W - 1, y0 + H - 1), which the shifted
    lookup is clamped to.  ``mid_st`` / ``mid_xyz``: st in [0, 1] and the
    points of the surface points closest to the edges' midpoints (T, 3, 2 /
    3); ``rect``: the patch's atlas rectangle (x0, y0, W, H); texel
    coordinates are ``x0 + s (W - 1)``."""
    tri = np.asarray(m.triangles, dtype=np.int64)
    T = len(tri)
    out = np.zeros((T, N_CONST))
    if not T:
        return out
    x0, y0, W, H = (float(x) for x in rect)
    sc = np.array([W - 1, H - 1], dtype=np.float64)
    org = np.array([x0, y0], dtype=np.float64)
    V = np.asarray(m.xyz, dtype=np.float64)[tri]
    ST = org + np.asarray(m.st, dtype=np.float64)[tri] * sc
    MID = org + mid_st * sc
    e1, e2 = V[:, 0] - V[:, 2], V[:, 1] - V[:, 2]
    a11, a12, a22 = (np.einsum("nd,nd->n", p, q) for p, q in ((e1, e1), (e1, e2), (e2, e2)))
    det = a11 * a22 - a12 * a12
    det = np.where(np.abs(det) > 1e-300, det, np.inf)  # degenerate: no shift
    out[:, 0:3] = (a22[:, None] * e1 - a12[:, None] * e2) / det[:, None]
    out[:, 3:6] = (a11[:, None] * e2 - a12[:, None] * e1) / det[:, None]
    out[:, 6:8], out[:, 8:10] = ST[:, 0] - ST[:, 2], ST[:, 1] - ST[:, 2]
    for k, (i, j) in enumerate(EDGES):
        out[:, 12 + 3 * k:15 + 3 * k] = np.asarray(mid_xyz, dtype=np.float64)[:, k] - 0.5 * (V[:, i] + V[:, j])
        out[:, 21 + 2 * k:23 + 2 * k] = MID[:, k] - 0.5 * (ST[:, i] + ST[:, j])
    out[:, 28:32] = (x0, y0, x0 + W - 1, y0 + H - 1)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def vertex_normals_suffice(geometry, m, sae_deg: float, uvm=None) -> np.ndarray:
    """(T,) 1.0 where triangle t is shaded with its vertex normals instead of
    the normal map (constant 27): the largest angle between the normalized
    mean of the corner normals and the surface's normal, at the surface
    points closest to the edge midpoints and to the centroid, is at most
    ``VERTEX_SHARE`` x the patch's SAE, the SAE is at least
    ``VERTEX_FLOOR_DEG`` and the corner normals spread at most
    ``VERTEX_SPREAD_DEG``; or the normal is constant (that angle and the
    corners' spread at most ``CONSTANT_DEG``: planes, where the normal map
    could only add its quantization).  Where the normal map is coarse for its patch (a
    shallow cone whose normal turns 45 deg on a small circle gets 5 texels,
    and bilinear filtering cuts the circle: 1.4 deg at the exact st) while
    the triangles are fine, the vertex normals are the better normals."""
    if not len(m.triangles):
        return np.zeros(0)
    worst, spread = vertex_normal_deviation(geometry, m, uvm)
    deg = VERTEX_SHARE * sae_deg if sae_deg >= VERTEX_FLOOR_DEG else -np.inf  # below the floor: constant only
    return vertex_normals_within(worst, spread, deg).astype(np.float64)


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


def vertex_normal_deviation(geometry, m, uvm=None) -> tuple[np.ndarray, np.ndarray]:
    """Per triangle of patch mesh ``m``: (the largest angle in degrees between the
    normalized mean of its corner normals and the surface's normal, at the surface
    points closest to the edge midpoints and to the centroid; the largest angle
    between two of its corner normals)."""
    tri = np.asarray(m.triangles, dtype=np.int64)
    T = len(tri)
    if not T:
        return np.zeros(0), np.zeros(0)
    N = np.asarray(m.normal, dtype=np.float64)[tri]
    X = np.asarray(m.xyz, dtype=np.float64)[tri]
    UV = np.asarray(m.uv, dtype=np.float64)[tri]
    uvm = edge_midpoint_uv(geometry, m) if uvm is None else uvm
    uc, vc = closest_points(geometry, UV[:, :, 0].mean(axis=1), UV[:, :, 1].mean(axis=1), X.mean(axis=1))
    u = np.concatenate([uvm[:, :, 0].T.ravel(), uc])
    v = np.concatenate([uvm[:, :, 1].T.ravel(), vc])
    exact = surface_normals(geometry, u, v).reshape(4, T, 3)
    mean = [N[:, a] + N[:, b] for a, b in EDGES] + [N.sum(axis=1)]
    worst = np.zeros(T)
    for k in range(4):
        h = mean[k] / np.maximum(np.linalg.norm(mean[k], axis=1, keepdims=True), 1e-30)
        c = np.abs(np.einsum("nd,nd->n", h, exact[k]))  # the orientation does not matter here
        worst = np.maximum(worst, np.degrees(np.arccos(np.clip(c, 0.0, 1.0))))
    return worst, np.max([_angle_deg(N[:, a], N[:, b]) for a, b in EDGES], axis=0)


def _angle_deg(a, b):
    c = np.einsum("nd,nd->n", a, b) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def shift_share(b: np.ndarray, db: np.ndarray) -> np.ndarray:
    """(K,) the share k in [0, 1] of a barycentric shift db (K, 3) from b (K, 3)
    that stays on the triangle (the shader's clamp: b + k db >= 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(db < 0, b / np.maximum(-db, 1e-30), 1e30)
    return np.clip(room.min(axis=1), 0.0, 1.0)


def lookup(const: np.ndarray, st_texel: np.ndarray, b: np.ndarray, d: np.ndarray,
           steps: int = NEWTON_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """The shader's lookup in numpy: per pixel the triangle's constants
    (K, N_CONST), the linearly interpolated st in texels (K, 2), the
    barycentrics B on the flat triangle (K, 3) and the unit view ray d (K, 3);
    (st in texels, barycentrics where the ray meets the P2 surface), both (K, ·)."""
    g0, g1 = const[:, 0:3], const[:, 3:6]
    c = [const[:, 12 + 3 * k:15 + 3 * k] for k in range(3)]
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
        db = np.column_stack([s0, s1, -s0 - s1])
        x = np.maximum(x + shift_share(x, db)[:, None] * db, 0.0)
        x /= x.sum(axis=1, keepdims=True)
    st = st_texel + const[:, 6:8] * (x[:, 0:1] - B[:, 0:1]) + const[:, 8:10] * (x[:, 1:2] - B[:, 1:2])
    st = st + 4 * sum((x[:, i] * x[:, j])[:, None] * dl[k] for k, (i, j) in enumerate(EDGES))
    return np.clip(st, const[:, 28:30], const[:, 30:32]), x


def lookup_st(const: np.ndarray, st_texel: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``lookup``'s texture coordinates alone (texels)."""
    return lookup(const, st_texel, b, d)[0]
