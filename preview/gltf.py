"""glTF 2.0 export of an ``.nmpack``: crack-free LOD levels with tangent-space normal maps.

``nmcompile export MODEL.nmpack -o MODEL.glb`` (or ``-o MODEL.gltf``: JSON
beside ``MODEL.bin`` and one ``MODEL_lodK.png`` per level) writes, per LOD
level, every patch tessellated at that level's error against ONE Seam Graph
cut at that error (``lod.tessellate_cut``), so each level welds by position
into a closed surface on its own (closed solids: 0 boundary edges).

What the file holds:

* Levels: finest first. Level 0 is the scene's default (``scene`` 0) and
  the node that carries ``MSFT_lod`` (``ids``: the coarser levels' root
  nodes, in decreasing detail) with ``extras.MSFT_screencoverage``: one
  value per level, the smallest share of the screen *height* that the
  model's extent may cover while that level is drawn (its error stays below
  ``coverage_pixels`` pixels on a ``coverage_screen`` pixel screen;
  the coarsest level 0: never culled).  A viewer without ``MSFT_lod`` draws
  level 0, the finest; every level is also a plain scene of its own
  (``scenes[k]``), for viewers and tools that let a user pick a scene.
* Scene structure: per level a root node named after the model (rotated
  from the CAD's +Z up to glTF's +Y up unless ``up="y"``), beneath it one
  node per element of the instances' name paths (``"asm/sub/part"``), the
  part node with the instance's mesh.  Placements and instancing
  (``preview.instancing``, pack 2.2): a part node carries its instance's
  placement (translation in metres, unit rotation quaternion) and the mesh
  is in the part's own frame; instances of one part share one mesh per
  level (as1: 18 part nodes, 5 meshes; GLB 0.40x the un-instanced one).
  A node that draws another instance's mesh lists, in its ``extras``, its
  own patches and face ids in the order of each primitive's ``patch`` list.
  Instances whose seams are sewn to another instance's, mirrored or
  non-rigid placements, and packs before 2.2 keep world coordinates under
  an identity node, one mesh each.
* Units: positions in metres (the pack's millimetres x 0.001).
* Materials: one per pack material, two-sided flag and level:
  ``baseColorFactor`` the material's sRGB colour converted to linear (glTF
  stores linear factors), metallic 0, roughness 0.5; ``doubleSided`` for
  the pack's two-sided patches (open shells, ambiguous orientation); the
  level's normal texture.
* Attributes: POSITION, NORMAL (the exact NURBS normal), TANGENT (from the
  exact derivatives: the surface's direction of increasing texture s,
  dP/ds = (Su t_v - Sv t_u) / det J, made orthogonal to the normal; w the
  sign that makes cross(N, T) w point along increasing texture t),
  TEXCOORD_0 into the level's atlas image.
* Normal maps: one PNG per level (the pack's atlas layout, ``resolution``
  times as many texels per side).  Every texel a level's triangle covers
  holds the exact normal of the surface point closest to the point drawn
  there (Newton from the parameter interpolated like the texture
  coordinate) expressed in the frame a viewer
  interpolates there (T, B = cross(N, T) w and N interpolated per vertex and
  normalized, as three.js and the Khronos sample viewer do: the 3x3 system
  is solved, so a non-orthogonal interpolated frame still returns the exact
  normal).  Texels of a patch's block that no triangle covers take the
  frame and normal at the closest point of the patch's mesh (the border
  a bilinear lookup reaches across); every other texel the value of the
  nearest filled texel (gutters, so mipmaps do not fetch undefined texels).

Same pack and options give the same bytes (no time stamps; patches,
instances and materials in index order; PNGs with fixed zlib settings).

Example::

    scene = load_scene("wheel_rim.nmpack")
    ex = export_gltf(scene, ExportOptions(errors=("1e-2x", "1e-3x")), name="wheel_rim")
    ex.write("wheel_rim.glb")          # or .gltf: + wheel_rim.bin, wheel_rim_lod0.png, ...
    ex.levels[0]["triangles"], ex.levels[0]["error_mm"]
    doc, bin_ = read_glb(Path("wheel_rim.glb").read_bytes())
    xyz = accessor(doc, bin_, doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"])

Contributor notes:

* The texel's normal comes from the drawn point (the triangle's point
  under the texel), not from the pack's atlas (the exact normal at
  t^-1(texel centre)): no inversion of the texture map, so ``resolution``
  can supersample. Of the drawn point, the closest surface point's normal
  rather than the interpolated parameter's (whose point lies off the drawn
  point by up to the level's error along the surface): in the browser
  (bench_export's camera, float read-back, 1e-2x, mean error against the
  surface each pixel sees) the sunglasses lens went from 0.42 to 0.28 deg.
  Where the two normals part by more than CLOSEST_DEG the parameter's is
  kept: near a fillet's axis a coarse chord's closest point runs round the
  tube. Measured thresholds (wheel rim, filleted part, as1, car body): 2 deg
  6.11, 1.00, 1.52, 0.565; none (the parameter's alone) 6.15, 1.01, 1.53,
  0.564; 10 deg 6.06, 1.08, 1.38, 0.558; always the closest 6.11, 1.05, 1.30,
  0.525. 2 deg is never worse than the parameter's alone.
  Measured (tests/test_export.py ``test_normal_map_shading``: random
  points of every triangle, the viewer's bilinear lookup and interpolated
  frame against the exact normal there): wheel rim at 1e-2x, mean 0.41 deg
  (p95 1.17) against 1.64 deg (p95 5.17) for the interpolated vertex
  normals; at 1e-3x 0.31 against 0.52.  The floor is the 8-bit PNG (one
  step of a near-(0, 0, 1) normal is 0.45 deg): on flat-ish fine levels the
  map is no better than the vertex normals (filleted part at 1e-3x, 0.28
  against 0.19 deg), so the gain is at the coarse levels, where it matters.
* Vertex-normal primitives (``vertex_deg``): where the interpolated vertex
  normals are within 0.25 deg of the surface, or constant, the triangles
  go into a primitive whose material has no normal map; the 8-bit map would
  add 0.3-0.45 deg there. Threshold 0.25, 0.5 and 1.0 deg measured the same
  on the wheel rim and the filleted part (the 20 deg corner-spread rule
  decides); filleted part at 1e-2x: GLB 27.9 -> 24.2 KB, browser normal
  error where the face matches 0.74 -> 0.69 deg.
* An angular bound per level (re-tessellating patches whose corner normals
  spread more than A deg at (A / spread)^2 of the error, in the same cut) was
  measured and left out: at A = 60 deg as1's coarse level went from 792 to
  1,792 triangles and its rod from 17 deg to the read-back floor in the
  browser, but the race car nose went from 451 to 3,470 (its degenerate
  patches keep their spread at the poles) and the wheel rim from 2,926 to
  6,634; a coarse level is drawn where its error is under a pixel, and a
  user who wants round rods there asks for a smaller error.
* Texels that no triangle covers: copying the nearest covered texel failed
  where a patch covers no texel centre at all (slivers: every texel of
  the block then came from a neighbour); the closest point of the patch's
  border triangles has no such case.
* MSFT_lod on the root node (one switch for the whole model) rather than
  per part: a part switching alone would still be crack-free (parts are
  separate solids), but the pack has no per-part placement to size parts by.
* OCP is never imported here (only the read stage and the tests do).
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from nmcompile.errors import OptionsError
from nmcompile.files import atomic_write
from nmcompile.nurbs import surface_derivs, surface_normals
from nmcompile.scale import parse_length, recorded_extent

from .instancing import patches_of_instances, placements
from .shading_data import closest_points, vertex_normal_deviation, vertex_normals_within

__all__ = ["CLOSEST_DEG", "MAX_LEVELS", "Export", "ExportOptions", "accessor", "drawn_normals", "export_gltf", "read_glb"]

MAX_LEVELS = 8
CLOSEST_DEG = 2.0  # the bake takes the closest surface point's normal where it is this close to the parameter's
MIN_RELATIVE_ERROR = 1e-6  # below this triangle counts explode (errors x 1/10 -> triangles x ~10)
RESOLUTIONS = (1, 2, 4, 8)  # powers of two (mipmaps); 1024 x 8 = 8192 texels wide, the common GPU limit
_FLOAT, _U16, _U32 = 5126, 5123, 5125
_ARRAY, _ELEMENT = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP = 9729, 9987, 33071
_Z_UP_TO_Y_UP = [-0.7071067811865476, 0.0, 0.0, 0.7071067811865476]  # -90 deg about x: CAD +Z -> glTF +Y


@dataclass(frozen=True)
class ExportOptions:
    """Options of ``nmcompile export``.

    errors: one geometric error per LOD level, mm (``"0.5"``) or a multiple
        of the model's extent (``"1e-3x"``); levels are ordered finest first
        whatever the order given; 1 to MAX_LEVELS, each >= 1e-6x, distinct.
        An error below the pack's chord tolerance is raised to it (the seams
        cannot follow further, as in ``lod.Lod``).
    resolution: normal-map texels per side per texel of the pack's atlas
        (1, 2, 4 or 8); 2 or 4 also widen the pack's 1-texel gutters to 2 or 4 texels.
    up: "z" (CAD convention; the root node turns it into glTF's +Y up) or "y".
    coverage_pixels / coverage_screen: the MSFT_screencoverage hints keep a
        level's error below this many pixels on a screen this many pixels high
        (``--pixel-error``; 1080 px).
    distances: instead of ``errors``, one viewing distance per level (mm or a
        multiple of the extent, ``"3x"``): each level's error is
        ``coverage_pixels`` pixels at that distance, on a ``coverage_screen``
        pixel high screen with a vertical field of view of ``fov_deg``
        (nmpreview's 35 deg): e = P * 2 d tan(fov / 2) / H. The coverage hints
        then switch levels at those distances.
    roughness / metallic: the materials' PBR factors.
    instancing: instances that place the same part share one mesh per level
        (``preview.instancing``); False writes one mesh per instance (each
        still in its part's frame, with its placement on its node).
    vertex_deg: a triangle whose interpolated vertex normals are within this
        many degrees of the exact normal (at the surface points closest to its
        edge midpoints and centroid; corner normals spread <= 20 deg), or whose
        normal is constant, is drawn with its vertex normals, in a primitive
        whose material has no normal map: there the 8-bit map could only add
        its own error (0.2-0.45 deg). 0: only constant normals.
    """

    errors: tuple = ("1e-2x", "1e-3x", "1e-4x")
    resolution: int = 1
    up: str = "z"
    coverage_pixels: float = 1.0
    coverage_screen: int = 1080
    roughness: float = 0.5
    metallic: float = 0.0
    instancing: bool = True
    vertex_deg: float = 0.25
    distances: tuple = ()
    fov_deg: float = 35.0

    @property
    def n_levels(self) -> int:
        return len(self.distances) if self.distances else len(self.errors)

    def validate(self) -> None:
        if not isinstance(self.errors, (tuple, list)) or not (1 <= len(self.errors) <= MAX_LEVELS):
            raise OptionsError(f"export: --errors needs 1 to {MAX_LEVELS} errors, comma separated")
        for e in self.errors:
            parse_length(e, "export", "--errors")
        if not isinstance(self.distances, (tuple, list)) or len(self.distances) > MAX_LEVELS:
            raise OptionsError(f"export: --distances needs 1 to {MAX_LEVELS} distances, comma separated")
        for d in self.distances:
            if parse_length(d, "export", "--distances")[0] <= 0:
                raise OptionsError(f"export: --distances {d}: a distance must be > 0")
        if isinstance(self.fov_deg, bool) or not (isinstance(self.fov_deg, (int, float)) and 1 <= self.fov_deg <= 170):
            raise OptionsError(f"export: --fov must be 1 to 170 degrees, not {self.fov_deg!r}")
        if self.resolution not in RESOLUTIONS or isinstance(self.resolution, bool):
            raise OptionsError(f"export: --resolution must be {', '.join(map(str, RESOLUTIONS))} texels per "
                               f"pack texel, not {self.resolution!r}")
        if self.up not in ("z", "y"):
            raise OptionsError(f"export: --up must be 'z' or 'y', not {self.up!r}")
        if isinstance(self.coverage_pixels, bool) or not (isinstance(self.coverage_pixels, (int, float))
                                                          and np.isfinite(self.coverage_pixels)
                                                          and self.coverage_pixels > 0):
            raise OptionsError(f"export: --pixel-error must be > 0 pixels, not {self.coverage_pixels!r}")
        if not (isinstance(self.coverage_screen, int) and self.coverage_screen >= 1):
            raise OptionsError("export: coverage_screen must be a whole number of pixels >= 1")
        if not (0 <= self.roughness <= 1 and 0 <= self.metallic <= 1):
            raise OptionsError("export: roughness and metallic must be in [0, 1]")
        if not isinstance(self.instancing, bool):
            raise OptionsError(f"export: instancing must be True or False, not {self.instancing!r}")
        if isinstance(self.vertex_deg, bool) or not (isinstance(self.vertex_deg, (int, float))
                                                     and 0 <= self.vertex_deg <= 5):
            raise OptionsError(f"export: --vertex-normals must be a number of degrees in [0, 5], not {self.vertex_deg!r}")

    def level_errors(self, extent_mm: float, chord_tol_mm: float = 0.0) -> np.ndarray:
        """The levels' errors in mm, finest first (checked: >= 1e-6x, distinct)."""
        self.validate()
        flag, given = ("--distances", self.distances) if self.distances else ("--errors", self.errors)
        # mm per pixel at distance 1 mm, on the screen the coverage hints assume
        per_px = 2 * np.tan(np.radians(self.fov_deg) / 2) / self.coverage_screen
        mm = []
        for e in given:
            x, rel = parse_length(e, "export", flag)
            v = x * extent_mm if rel else x
            if self.distances:
                v = float(self.coverage_pixels) * per_px * v
            if v < MIN_RELATIVE_ERROR * extent_mm:
                raise OptionsError(f"export: {flag} {e}: {v:.3g} mm is below {MIN_RELATIVE_ERROR:g}x the "
                                   f"model's size ({extent_mm:.4g} mm)")
            mm.append(max(v, chord_tol_mm))
        mm = np.sort(np.array(mm, np.float64))
        if len(np.unique(mm)) != len(mm):
            raise OptionsError(f"export: {flag} {','.join(map(str, given))}: two levels have the same "
                               f"error ({', '.join(f'{v:.4g}' for v in mm)} mm, chord tolerance {chord_tol_mm:.4g} mm)")
        return mm


# --------------------------------------------------------------------------
# per-vertex frames


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0), n[..., 0]


def vertex_frames(geometry, texture, uv, normal):
    """Unit tangents (n, 3) orthogonal to ``normal`` along increasing texture s,
    and the handedness w (n,) (+-1) that makes cross(N, T) w point along
    increasing texture t, from the exact first derivatives of the surface and
    of its texture NURBS (one set of knots: the same parameters)."""
    d = np.asarray(geometry.domain)
    u = np.clip(uv[:, 0], d[0], d[1])
    v = np.clip(uv[:, 1], d[2], d[3])
    G = surface_derivs(geometry, u, v, 1)
    X = surface_derivs(texture, u, v, 1)
    Su, Sv = G[1, 0], G[0, 1]
    su, tu, sv, tv = X[1, 0][:, 0], X[1, 0][:, 1], X[0, 1][:, 0], X[0, 1][:, 1]
    det = su * tv - sv * tu
    sg = np.where(det < 0, -1.0, 1.0)[:, None]
    Ps = sg * (Su * tv[:, None] - Sv * tu[:, None])  # dP/ds up to a positive factor
    Pt = sg * (Sv * su[:, None] - Su * sv[:, None])  # dP/dt likewise
    N = normal
    cands = [Ps, Su, Sv]
    # last resort (collapsed derivatives): the axis least aligned with N
    ax = np.eye(3)[np.argmin(np.abs(N), axis=1)]
    cands.append(ax)
    T = np.zeros_like(N)
    done = np.zeros(len(N), bool)
    for c in cands:
        t = c - N * np.einsum("ij,ij->i", c, N)[:, None]
        t, ln = _unit(t)
        ok = ~done & np.isfinite(ln) & (ln > 1e-9 * (np.linalg.norm(c, axis=1) + 1e-300))
        T[ok] = t[ok]
        done |= ok
    w = np.where(np.einsum("ij,ij->i", np.cross(N, T), Pt) < 0, -1.0, 1.0)
    return T, w


# --------------------------------------------------------------------------
# one level


@dataclass
class _Level:
    error_mm: float
    meshes: dict  # {patch: PatchMesh}
    tangent: dict  # {patch: (T (n, 3), w (n,))}
    texel: dict  # {patch: (n, 2) texel-centre coordinates of the vertices in the level's image}
    image: np.ndarray  # (AH*r, AW*r, 3) uint8, tangent-space normals
    mapped: dict  # {patch: (T,) bool: the triangle is drawn with the normal map, not its vertex normals}


def _texel_xy(scene, meshes, r):
    """Texel-centre coordinates (n, 2) of every vertex in the export atlas (r x the pack's)."""
    rect = scene.patches["atlas_rect"].astype(np.float64)
    out = {}
    for i, m in meshes.items():
        x0, y0, W, H = rect[i]
        X = x0 + m.st[:, 0] * (W - 1)
        Y = y0 + m.st[:, 1] * (H - 1)
        out[i] = np.column_stack([(X + 0.5) * r - 0.5, (Y + 0.5) * r - 0.5])
    return out


def image_size(scene, r: int) -> tuple[int, int]:
    """(height, width) of a level's normal map: the pack's atlas x r, the height
    padded to a power of two (the width is 1024 x r): mipmaps on any GPU."""
    AH, AW = scene.atlas_normals.shape[:2]
    H = 1 << int(np.ceil(np.log2(max(AH, 1) * r)))
    return H, max(AW, 1) * r


def _bake(scene, meshes, tangent, txy, r):
    """The level's tangent-space normal map (AH*r, AW*r, 3) uint8 (see the module docstring)."""
    from scipy.ndimage import distance_transform_edt

    H, W = image_size(scene, r)
    out = np.zeros((H, W, 3))
    filled = np.zeros((H, W), bool)
    rect = scene.patches["atlas_rect"].astype(np.int64)
    for i in sorted(meshes):
        m = meshes[i]
        if not len(m.triangles):
            continue
        x0, y0, w0, h0 = rect[i]
        bx0, by0, bw, bh = x0 * r, y0 * r, w0 * r, h0 * r  # the patch's block of texels
        P = txy[i]
        tri = m.triangles.astype(np.int64)
        T, sgn = tangent[i]
        N = m.normal
        B = np.cross(N, T) * sgn[:, None]
        # --- covered texels: enumerate each triangle's bounding box of texel centres
        A, Bv, C = P[tri[:, 0]], P[tri[:, 1]], P[tri[:, 2]]
        lo = np.ceil(np.minimum(np.minimum(A, Bv), C) - 1e-9).astype(np.int64)
        hi = np.floor(np.maximum(np.maximum(A, Bv), C) + 1e-9).astype(np.int64)
        lo = np.maximum(lo, [bx0, by0])
        hi = np.minimum(hi, [bx0 + bw - 1, by0 + bh - 1])
        nx, ny = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        cnt = nx * ny
        k = np.repeat(np.arange(len(tri)), cnt)
        start = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        j = np.arange(int(cnt.sum())) - np.repeat(start, cnt)
        tx = lo[k, 0] + j % np.maximum(nx[k], 1)
        ty = lo[k, 1] + j // np.maximum(nx[k], 1)
        e1, e2 = Bv[k] - A[k], C[k] - A[k]
        q = np.column_stack([tx, ty]) - A[k]
        den = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            b1 = (q[:, 0] * e2[:, 1] - q[:, 1] * e2[:, 0]) / den
            b2 = (e1[:, 0] * q[:, 1] - e1[:, 1] * q[:, 0]) / den
            b0 = 1 - b1 - b2  # NaN where den is 0 (a degenerate UV triangle): never inside
        eps = 1e-9
        inside = (den != 0) & (b0 >= -eps) & (b1 >= -eps) & (b2 >= -eps)
        code = (ty - by0) * bw + (tx - bx0)
        sel = np.nonzero(inside)[0]
        # a texel on a shared edge is inside two triangles: the first one wins (deterministic)
        _, first = np.unique(code[sel], return_index=True)
        sel = sel[first]
        bary = np.column_stack([b0[sel], b1[sel], b2[sel]])
        ktri, kx, ky = k[sel], tx[sel], ty[sel]
        # --- the block's other texels: the closest point of the triangles touching the mesh's border
        have = np.zeros(bw * bh, bool)
        have[code[sel]] = True
        rest = np.nonzero(~have)[0]
        if len(rest):
            border = np.nonzero((m.seam_point[tri] >= 0).any(1))[0]
            if not len(border):
                border = np.arange(len(tri))
            qx, qy = rest % bw + bx0, rest // bw + by0
            kt2, bb2 = _closest_on_triangles(np.column_stack([qx, qy]).astype(np.float64), P, tri[border])
            ktri = np.concatenate([ktri, border[kt2]])
            bary = np.concatenate([bary, bb2])
            kx, ky = np.concatenate([kx, qx]), np.concatenate([ky, qy])
        corners = tri[ktri]  # (n, 3)

        def interp(a):
            return np.einsum("nj,njd->nd", bary, a[corners])

        n_exact = drawn_normals(scene.geometry[i], interp(m.uv), interp(m.xyz))
        Ti, _ = _unit(interp(T))
        Bi, _ = _unit(interp(B))
        Ni, _ = _unit(interp(N))
        M = np.stack([Ti, Bi, Ni], axis=2)  # columns T, B, N
        ok = np.abs(np.linalg.det(M)) > 1e-9
        c = np.zeros_like(n_exact)
        c[:, 2] = 1.0
        if ok.any():
            c[ok] = np.linalg.solve(M[ok], n_exact[ok][:, :, None])[:, :, 0]
        c, _ = _unit(c)
        out[ky, kx] = c
        filled[ky, kx] = True
    if filled.any() and not filled.all():
        # gutters: every other texel repeats its nearest filled texel
        iy, ix = distance_transform_edt(~filled, return_distances=False, return_indices=True)
        out = out[iy, ix]
    elif not filled.any():
        out[..., 2] = 1.0
    return np.clip(np.rint((out + 1.0) * 127.5), 0, 255).astype(np.uint8)


def _closest_on_triangles(q, P, tri, chunk=1 << 21):
    """For each point q (n, 2): the closest triangle of ``tri`` (into P (v, 2))
    and the barycentric coordinates of the closest point on its border
    (the points are outside every triangle: the closest point is on an edge)."""
    n, m = len(q), len(tri)
    best_d = np.full(n, np.inf)
    best_k = np.zeros(n, np.int64)
    best_b = np.zeros((n, 3))
    step = max(1, chunk // max(3 * m, 1))
    for a in range(0, n, step):
        b = min(n, a + step)
        Q = q[a:b, None, :]  # (c, 1, 2)
        dmin = np.full(b - a, np.inf)
        kmin = np.zeros(b - a, np.int64)
        bmin = np.zeros((b - a, 3))
        for e, (i0, i1) in enumerate(((0, 1), (1, 2), (2, 0))):
            p0, p1 = P[tri[:, i0]][None], P[tri[:, i1]][None]  # (1, m, 2)
            d = p1 - p0
            ll = np.einsum("cmk,cmk->cm", d, d)
            t = np.clip(np.einsum("cmk,cmk->cm", Q - p0, d) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
            dist = np.einsum("cmk,cmk->cm", Q - p0 - t[..., None] * d, Q - p0 - t[..., None] * d)
            kk = np.argmin(dist, axis=1)
            dd = dist[np.arange(b - a), kk]
            better = dd < dmin
            tt = t[np.arange(b - a), kk]
            dmin = np.where(better, dd, dmin)
            kmin = np.where(better, kk, kmin)
            bb = np.zeros((b - a, 3))
            bb[:, i0], bb[:, i1] = 1 - tt, tt
            bmin = np.where(better[:, None], bb, bmin)
        best_d[a:b], best_k[a:b], best_b[a:b] = dmin, kmin, bmin
    return best_k, best_b


def drawn_normals(geometry, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """The exact normal (n, 3) a texel holds for the drawn points ``xyz`` (n, 3) of a triangle,
    whose interpolated parameters are ``uv`` (n, 2): at the surface point closest to the drawn
    point (Newton from ``uv``), nearer than ``uv``'s own point to where a view ray meets the
    surface, unless the two normals part by more than CLOSEST_DEG (a coarse chord near a
    fillet's axis, where the closest point runs round the tube); then at ``uv``."""
    n = surface_normals(geometry, uv[:, 0], uv[:, 1])
    close = surface_normals(geometry, *closest_points(geometry, uv[:, 0], uv[:, 1], xyz))
    near = np.einsum("ij,ij->i", close, n) >= np.cos(np.radians(CLOSEST_DEG))
    n[near] = close[near]
    return n


def build_level(scene, error_mm: float, r: int, patches=None, vertex_deg: float = 0.25) -> _Level:
    """Tessellate every patch (or ``patches``: a bool mask; the others' blocks stay gutter)
    at ``error_mm`` against one cut, its frames, which triangles need the normal map
    (``ExportOptions.vertex_deg``) and the map (blocks of patches that need none stay gutter)."""
    from .lod import tessellate_cut

    e = np.full(scene.n_patches, float(error_mm))
    if patches is not None:
        e[~np.asarray(patches, bool)] = np.inf
    meshes, _ = tessellate_cut(scene, e)
    meshes = {i: m for i, m in meshes.items() if len(m.triangles)}
    tangent = {i: vertex_frames(scene.geometry[i], scene.texture[i], m.uv, m.normal) for i, m in meshes.items()}
    txy = _texel_xy(scene, meshes, r)
    mapped = {}
    for i, m in meshes.items():
        mapped[i] = ~vertex_normals_within(*vertex_normal_deviation(scene.geometry[i], m), vertex_deg)
    baked = {i: m for i, m in meshes.items() if mapped[i].any()}
    return _Level(float(error_mm), meshes, tangent, txy, _bake(scene, baked, tangent, txy, r), mapped)


# --------------------------------------------------------------------------
# the glTF document


def srgb_to_linear(c):
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img), "RGB").save(buf, format="PNG", optimize=False, compress_level=9)
    return buf.getvalue()


class _Buffer:
    """The binary chunk: 4-byte aligned views, one accessor each."""

    def __init__(self):
        self.parts, self.size = [], 0
        self.views, self.accessors = [], []

    def view(self, data: bytes, target=None) -> int:
        pad = (-self.size) % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        v = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            v["target"] = target
        self.parts.append(data)
        self.size += len(data)
        self.views.append(v)
        return len(self.views) - 1

    def accessor(self, a: np.ndarray, kind: str, target, minmax=False) -> int:
        comp = {np.dtype("<f4"): _FLOAT, np.dtype("<u2"): _U16, np.dtype("<u4"): _U32}[a.dtype]
        acc = {"bufferView": self.view(np.ascontiguousarray(a).tobytes(), target), "componentType": comp,
               "count": int(a.shape[0]), "type": kind}
        if minmax:
            acc["min"] = [float(x) for x in a.min(0)]
            acc["max"] = [float(x) for x in a.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.parts) + b"\0" * ((-self.size) % 4)


@dataclass
class Export:
    """An exported model: the glTF JSON, its binary buffer, one PNG per level."""

    doc: dict
    bin: bytes
    images: list
    levels: list = field(default_factory=list)  # per level: error_mm, triangles, vertices, max_error_mm

    def glb_bytes(self) -> bytes:
        doc = json.loads(json.dumps(self.doc))
        # images live in the binary chunk, after the geometry
        parts, size = [self.bin], len(self.bin)
        doc["bufferViews"] = list(doc["bufferViews"])
        for k, png in enumerate(self.images):
            pad = (-size) % 4
            parts.append(b"\0" * pad)
            size += pad
            doc["bufferViews"].append({"buffer": 0, "byteOffset": size, "byteLength": len(png)})
            doc["images"][k] = {"bufferView": len(doc["bufferViews"]) - 1, "mimeType": "image/png",
                                "name": doc["images"][k]["name"]}
            parts.append(png)
            size += len(png)
        parts.append(b"\0" * ((-size) % 4))
        body = b"".join(parts)
        doc["buffers"] = [{"byteLength": len(body)}]
        js = json.dumps(doc, separators=(",", ":"), sort_keys=True).encode("utf-8")
        js += b" " * ((-len(js)) % 4)
        total = 12 + 8 + len(js) + 8 + len(body)
        return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                + struct.pack("<II", len(body), 0x004E4942) + body)

    def files(self, path) -> dict:
        """{path: bytes} of what ``write(path)`` writes (.glb: one file; .gltf: + .bin and PNGs)."""
        path = Path(path)
        if path.suffix.lower() == ".glb":
            return {path: self.glb_bytes()}
        if path.suffix.lower() != ".gltf":
            raise OptionsError(f"export: {path}: the output must end in .glb or .gltf")
        doc = json.loads(json.dumps(self.doc))
        stem = path.stem
        out = {}
        bin_name = f"{stem}.bin"
        doc["buffers"] = [{"byteLength": len(self.bin), "uri": _uri(bin_name)}]
        out[path.with_name(bin_name)] = self.bin
        for k, png in enumerate(self.images):
            name = f"{stem}_lod{k}.png"
            doc["images"][k] = {"uri": _uri(name), "mimeType": "image/png", "name": doc["images"][k]["name"]}
            out[path.with_name(name)] = png
        out[path] = (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode("utf-8")
        return out

    def write(self, path) -> list:
        """Write atomically (each file whole or not at all; the .gltf last, so
        it never names a missing file). Returns the paths written."""
        files = self.files(path)
        for p, data in files.items():  # the .gltf (or .glb) is the last key
            atomic_write(p, lambda tmp, d=data: Path(tmp).write_bytes(d))
        return list(files)


def _uri(name: str) -> str:
    from urllib.parse import quote

    return quote(name)


def _name_tree(names):
    """Instance name paths -> [(parent path, element)] nodes in first-seen order, and each instance's node path."""
    order, seen = [], set()
    leaf = []
    for k, n in enumerate(names):
        parts = [p for p in str(n).split("/") if p] or [f"instance {k}"]
        for j in range(len(parts) - 1):
            key = tuple(parts[:j + 1])
            if key not in seen:
                seen.add(key)
                order.append(key)
        leaf.append(tuple(parts))
    return order, leaf


def export_gltf(scene, options: ExportOptions = ExportOptions(), name: str | None = None, instance_names=None,
                material_names=None) -> Export:
    """Export ``scene`` (``scene.load_scene``) as glTF 2.0 (see the module docstring)."""
    options.validate()
    attrs = scene.attrs
    extent = recorded_extent(attrs)
    errors = options.level_errors(extent, float(attrs.get("chord_tol_mm", 0.0)))
    r = options.resolution
    name = name or Path(str(attrs.get("source_file", scene.path))).stem or "model"
    P = scene.n_patches
    inst = np.asarray(scene.patches["instance"], np.int64)
    n_inst = int(inst.max()) + 1 if P else 0
    inames = list(scene.instance_names if instance_names is None else instance_names)[:n_inst]
    inames += [f"instance {k}" for k in range(len(inames), n_inst)]
    mat = np.asarray(scene.patches["material"], np.int64)
    fid = np.asarray(scene.patches["face_id"], np.int64)
    two = np.asarray(scene.two_sided, bool)
    mnames = list(scene.material_names if material_names is None else material_names)
    pl = placements(scene, options.instancing)
    by_inst = patches_of_instances(inst, n_inst)
    own = pl.prototype[inst] == inst if P else np.zeros(0, bool)  # patches whose meshes are written
    levels = [build_level(scene, e, r, own, float(options.vertex_deg)) for e in errors]

    buf = _Buffer()
    doc = {"asset": {"version": "2.0", "generator": _generator()}, "scene": 0, "scenes": [], "nodes": [],
           "meshes": [], "materials": [], "textures": [], "images": [],
           "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _CLAMP, "wrapT": _CLAMP}]}
    IH, IW = image_size(scene, r)
    stats = []
    roots = []
    for L, lev in enumerate(levels):
        doc["images"].append({"name": f"{name} normals lod{L}"})
        doc["textures"].append({"sampler": 0, "source": L, "name": f"{name} normals lod{L}"})
        mat_index = {}
        order, leaf = _name_tree(inames)
        node_of = {}
        root = {"name": name if L == 0 else f"{name} lod{L}", "children": []}
        if options.up == "z":
            root["rotation"] = list(_Z_UP_TO_Y_UP)
        doc["nodes"].append(root)
        root_id = len(doc["nodes"]) - 1
        roots.append(root_id)
        for key in order:
            nd = {"name": key[-1], "children": []}
            doc["nodes"].append(nd)
            node_of[key] = len(doc["nodes"]) - 1
            parent = doc["nodes"][node_of[key[:-1]]] if len(key) > 1 else root
            parent["children"].append(node_of[key])
        tri_total = vert_total = stored_tri = stored_vertex_tri = 0
        max_err = 0.0
        mesh_of = {}  # instance -> mesh index in this level
        for k in range(n_inst):
            j = int(pl.prototype[k])
            if j != k:  # draws its part's first instance's mesh, placed by its own node
                extras = {"instance": k, "mesh_of_instance": j}
                if j in mesh_of:
                    mesh_of[k] = mesh_of[j]
                    drawn = doc["meshes"][mesh_of[j]]
                    tri_total += drawn["extras"]["nmcompile"]["triangles"]
                    vert_total += drawn["extras"]["nmcompile"]["vertices"]
                    # this instance's patches (and faces) in the order of each primitive's "patch" list
                    mine = dict(zip(by_inst[j].tolist(), by_inst[k].tolist()))
                    extras["patch"] = [[mine[q] for q in pr["extras"]["nmcompile"]["patch"]]
                                       for pr in drawn["primitives"]]
                    extras["face_id"] = [[int(fid[q]) for q in x] for x in extras["patch"]]
                _place_node(doc, root, node_of, leaf[k], k, pl, mesh_of.get(k), extras)
                continue
            patches = [i for i in by_inst[k].tolist() if i in lev.meshes]
            groups = {}
            for i in patches:  # mapped triangles first: a patch's primitives in a fixed order
                for mapped in (True, False):
                    if (lev.mapped[i] == mapped).any():
                        groups.setdefault((int(mat[i]), bool(two[i]), not mapped), []).append(i)
            prims = []
            n_tri = n_vert = 0
            for (mi, ts, vertex), group in sorted(groups.items()):
                if (mi, ts, vertex) not in mat_index:
                    rgba = np.asarray(scene.patch_rgba[group[0]], np.float64)
                    lin = [round(float(x), 6) for x in srgb_to_linear(rgba[:3])] + [round(float(rgba[3]), 6)]
                    mname = mnames[mi] if 0 <= mi < len(mnames) else "default"
                    m = {"name": f"{mname}{' two-sided' if ts else ''}{' vertex-normals' if vertex else ''} lod{L}",
                         "pbrMetallicRoughness": {"baseColorFactor": lin, "metallicFactor": float(options.metallic),
                                                  "roughnessFactor": float(options.roughness)}}
                    if not vertex:
                        m["normalTexture"] = {"index": L}
                    if ts:
                        m["doubleSided"] = True
                    if lin[3] < 1:
                        m["alphaMode"] = "BLEND"
                    doc["materials"].append(m)
                    mat_index[(mi, ts, vertex)] = len(doc["materials"]) - 1
                xyz, nrm, tan, tex, tri = [], [], [], [], []
                base = 0
                first_v, first_t = [], []
                for i in group:
                    m = lev.meshes[i]
                    T, w = lev.tangent[i]
                    # this primitive's triangles of the patch, and the vertices they use
                    t_i = m.triangles.astype(np.int64)[lev.mapped[i] != vertex]
                    used, t_i = np.unique(t_i, return_inverse=True)
                    xyz.append(pl.patch_local(k, m.xyz[used]) * 1e-3)
                    nrm.append(pl.vector_local(k, m.normal[used]))
                    tan.append(np.column_stack([pl.vector_local(k, T[used]), w[used]]))
                    tex.append((lev.texel[i][used] + 0.5) / [IW, IH])  # texel centres -> [0, 1]
                    first_v.append(base)
                    first_t.append(sum(len(x) for x in tri))
                    tri.append(t_i.reshape(-1, 3) + base)
                    base += len(used)
                    max_err = max(max_err, float(m.error))
                xyz = np.concatenate(xyz).astype("<f4")
                nrm = _renorm(np.concatenate(nrm))
                tri = np.concatenate(tri)
                idx = tri.astype("<u2" if base < 65536 else "<u4").reshape(-1)
                attrs_ = {"POSITION": buf.accessor(xyz, "VEC3", _ARRAY, minmax=True),
                          "NORMAL": buf.accessor(nrm, "VEC3", _ARRAY)}
                if not vertex:
                    tan = np.concatenate(tan)
                    tan = np.column_stack([_renorm(tan[:, :3]), tan[:, 3]]).astype("<f4")
                    attrs_["TANGENT"] = buf.accessor(tan, "VEC4", _ARRAY)
                    attrs_["TEXCOORD_0"] = buf.accessor(np.concatenate(tex).astype("<f4"), "VEC2", _ARRAY)
                prims.append({"attributes": attrs_, "indices": buf.accessor(idx, "SCALAR", _ELEMENT),
                              "material": mat_index[(mi, ts, vertex)], "mode": 4,
                              # where each patch (and its CAD face) lies in the primitive, for tools that
                              # map triangles back to faces (and for the tests' trimmed-face oracle)
                              "extras": {"nmcompile": {"patch": group, "face_id": [int(fid[i]) for i in group],
                                                       "first_vertex": first_v, "first_triangle": first_t}}})
                n_tri += len(tri)
                n_vert += base
                stored_vertex_tri += len(tri) if vertex else 0
            tri_total += n_tri
            vert_total += n_vert
            stored_tri += n_tri
            if prims:
                doc["meshes"].append({"name": f"{leaf[k][-1]} lod{L}", "primitives": prims,
                                      "extras": {"nmcompile": {"triangles": n_tri, "vertices": n_vert}}})
                mesh_of[k] = len(doc["meshes"]) - 1
            _place_node(doc, root, node_of, leaf[k], k, pl, mesh_of.get(k), {"instance": k})
        info = {"level": L, "error_mm": float(errors[L]), "error_rel": float(errors[L] / extent),
                "triangles": int(tri_total), "vertices": int(vert_total), "stored_triangles": int(stored_tri),
                "stored_vertex_normal_triangles": int(stored_vertex_tri),
                "max_error_mm": max_err}
        root["extras"] = {"nmcompile": info}
        stats.append(dict(info))
        doc["scenes"].append({"name": f"{name} lod{L}", "nodes": [root_id]})
    for nd in doc["nodes"]:
        if "children" in nd and not nd["children"]:
            del nd["children"]
    if len(levels) > 1:
        # coverage (screen-height share of the extent) below which level k+1 is fine enough
        cov = [float(extent * options.coverage_pixels / (errors[k + 1] * options.coverage_screen))
               for k in range(len(levels) - 1)] + [0.0]
        cov = [round(min(c, 1.0), 6) for c in cov]
        r0 = doc["nodes"][roots[0]]
        r0["extensions"] = {"MSFT_lod": {"ids": roots[1:]}}
        r0["extras"]["MSFT_screencoverage"] = cov
        doc["extensionsUsed"] = ["MSFT_lod"]
    doc["extras"] = {"nmcompile": {"source_file": str(attrs.get("source_file", "")),
                                   "source_sha256": str(attrs.get("source_sha256", "")),
                                   "extent_mm": float(extent), "resolution": r,
                                   "levels": stats}}
    data = buf.data()
    doc["buffers"] = [{"byteLength": len(data)}]
    doc["bufferViews"] = buf.views
    doc["accessors"] = buf.accessors
    if not doc["meshes"]:
        raise OptionsError("export: the model has no triangles at these errors")
    return Export(doc=doc, bin=data, images=[png_bytes(lev.image) for lev in levels], levels=stats)


def _quaternion(R: np.ndarray) -> list:
    """Unit quaternion [x, y, z, w] of a rotation matrix (Shepperd's method: the largest
    of the four squared components first, so no division by a small number)."""
    t = np.trace(R)
    d = np.array([R[0, 0], R[1, 1], R[2, 2], t])
    k = int(np.argmax(d))
    if k == 3:
        w = np.sqrt(1.0 + t) / 2
        q = [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w]
    else:
        i, j, m = k, (k + 1) % 3, (k + 2) % 3
        a = np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[m, m], 0.0)) / 2
        q = [0.0, 0.0, 0.0, (R[m, j] - R[j, m]) / (4 * a)]
        q[i], q[j], q[m] = a, (R[j, i] + R[i, j]) / (4 * a), (R[m, i] + R[i, m]) / (4 * a)
    q = np.asarray(q, np.float64)
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return [float(x) for x in q]


def _place_node(doc, root, node_of, key, k, pl, mesh, extras) -> None:
    """The part node of instance k under its name path: its mesh and, if its mesh is in
    part-local coordinates, its placement (metres)."""
    nd = {"name": key[-1]}
    if pl.placed[k]:
        R, t = pl.rotation[k], pl.translation_mm[k] * 1e-3
        if np.any(t != 0):
            nd["translation"] = [float(x) for x in t]
        if not np.array_equal(R, np.eye(3)):
            nd["rotation"] = _quaternion(R)
    if mesh is not None:
        nd["mesh"] = mesh
    nd["extras"] = {"nmcompile": extras}
    doc["nodes"].append(nd)
    parent = doc["nodes"][node_of[key[:-1]]] if len(key) > 1 else root
    parent["children"].append(len(doc["nodes"]) - 1)


def _renorm(v):
    """float32 unit vectors: normalized in float64, rounded, normalized again in float32 (the
    validator's unit-length check is on the float32 values)."""
    v = np.asarray(v, np.float64)
    v = (v / np.linalg.norm(v, axis=1, keepdims=True)).astype("<f4")
    n = np.sqrt(np.einsum("ij,ij->i", v, v, dtype=np.float32))
    return (v / n[:, None]).astype("<f4")


def _generator() -> str:
    try:
        from nmcompile import __version__
    except ImportError:  # pragma: no cover
        __version__ = "?"
    return f"nmcompile {__version__} export"


# --------------------------------------------------------------------------
# reading back (tests, benchmarks)


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(JSON document, binary chunk) of a GLB file's bytes."""
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != 0x46546C67 or version != 2 or total != len(data):
        raise ValueError("not a glTF 2.0 binary file")
    jl, jt = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20:20 + jl].decode("utf-8"))
    off = 20 + jl
    b = b""
    if off < len(data):
        bl, bt = struct.unpack_from("<II", data, off)
        b = data[off + 8:off + 8 + bl]
    return doc, b


def accessor(doc: dict, buffer: bytes, index: int) -> np.ndarray:
    """One accessor's data (tightly packed views only, as ``export_gltf`` writes them)."""
    a = doc["accessors"][index]
    v = doc["bufferViews"][a["bufferView"]]
    dt = {_FLOAT: "<f4", _U16: "<u2", _U32: "<u4"}[a["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    arr = np.frombuffer(buffer, dt, a["count"] * n, v["byteOffset"] + a.get("byteOffset", 0))
    return arr.reshape(a["count"], n) if n > 1 else arr
