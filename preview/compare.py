"""``nmpreview --compare``: the appearance-preserving claim, measured per pixel.

A reference frame tessellates every patch very finely (``reference_pixel_error``,
default 0.1 px) and writes each pixel's patch id and (u, v); each covered
pixel's (u, v) is then moved to where the pixel centre's ray meets the exact
surface (Newton; ``pixels_reference_ray_hit`` counts them, the others keep
the fine mesh's) and the exact unit normal of the NURBS is evaluated there
(one vectorized call per patch).  The test frame, at the requested pixel error,
is rendered twice on the same triangulation, with interpolated vertex
normals and with normals from the normal map, and once more with normal maps
on their own sin(alpha)-relaxed triangulation.  Per pixel, the angle between
rendered and exact normal is taken; the mean and 95th percentile are
reported.  No measurement buffer is multisampled (an id or a normal averaged
over an edge is no patch's and no normal's).

Which pixels count, and how many do not (every figure says):

- ``pixels_reference``: the pixels the reference frame covers.
- headline (``mean_deg``, ``p95_deg``, ``pixels``): the reference pixels
  whose test pixel shows the *same patch* -- the shading error.  The others
  are ``pixels_dropped`` = ``pixels_other_patch`` (the test frame shows
  another patch there: a seam, crease or occlusion edge moved within the
  pixel tolerance) + ``pixels_uncovered`` (the test frame shows nothing
  there: its silhouette moved inwards).  ``pixels + pixels_dropped ==
  pixels_reference`` always.
- ``covered``: every reference pixel the test frame covers (other-patch
  pixels included, measured against the exact normal at the reference
  point: what the viewer sees against what the exact surface shows).
  Dropping the other-patch pixels biases the headline low wherever seams
  are dense (the wheel rim: 8.9 % of its reference pixels at 4 px, 16 % at
  8 px); ``covered`` is the unbiased figure, and includes the normal jump
  of every crease that moved (wheel rim at 4 px: 4.84 deg per vertex
  against 3.11 on the same-patch pixels).
- ``pixels_extra``: test pixels outside the reference frame (its silhouette
  moved outwards); never measured (no exact normal there).

Angles are unsigned (|n . n_exact|) only on two-sided patches, whose back
may be seen; on the others a normal pointing the wrong way counts as the
angle it is.

``decompose=True`` adds ``decomposition``: where the normal-map error of the
same-patch pixels comes from (see :func:`decompose_frame`).

Example::

    res = compare(scene, renderer, camera, pixel_error=0.67)
    res["vertex"]["mean_deg"], res["normalmap"]["p95_deg"], res["pixels_dropped"]
"""

from __future__ import annotations

import dataclasses

import numpy as np
from nmcompile.nurbs import surface_derivs, surface_normals, surface_points

from .lod import Lod, LodOptions

SHADINGS = ("vertex", "normalmap", "normalmap_relaxed")


def exact_normals(scene, id_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit NURBS normals at the (patch, u, v) of every covered pixel."""
    cover = id_image[..., 3] > 0.5
    pid = np.rint(id_image[..., 0][cover]).astype(np.int64)
    u, v = id_image[..., 1][cover].astype(np.float64), id_image[..., 2][cover].astype(np.float64)
    out = np.zeros(id_image.shape[:2] + (3,))
    out[cover] = _per_patch(pid, lambda i, k: surface_normals(scene.geometry[i], u[k], v[k]), 3)
    return out, cover


def _per_patch(pid, fn, dim):
    """fn(patch, rows) for the rows of every patch: one vectorized call per patch."""
    out = np.zeros((len(pid), dim))
    if not len(pid):
        return out
    order = np.argsort(pid, kind="stable")
    ps = pid[order]
    cuts = np.flatnonzero(np.diff(ps)) + 1
    for rows in np.split(order, cuts):
        out[rows] = fn(int(pid[rows[0]]), rows)
    return out


def _unit(a):
    a = np.asarray(a, dtype=np.float64)
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-30)


def _angle(a, b, unsigned=None):
    """Degrees between (N, 3) arrays; ``unsigned`` (N,) bool takes |cos| there."""
    c = np.einsum("ij,ij->i", _unit(a), _unit(b))
    if unsigned is not None:
        c = np.where(unsigned, np.abs(c), c)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _stats(a: np.ndarray) -> dict:
    return {"mean_deg": float(a.mean()) if len(a) else 0.0,
            "p95_deg": float(np.percentile(a, 95)) if len(a) else 0.0, "pixels": len(a)}


def _render(renderer, meshes, cam, mode):
    """A measurement buffer, never multisampled."""
    return renderer.render(meshes, cam, mode, msaa=False)


def pixel_rays(cam) -> np.ndarray:
    """(H, W, 3) unit view rays through the pixel centres (row 0 at the top, as ``render`` returns)."""
    R, U, F = cam.basis()
    ty = np.tan(np.radians(cam.fov_deg) / 2)
    tx = ty * cam.width / cam.height
    x = ((np.arange(cam.width) + 0.5) / cam.width * 2 - 1) * tx
    y = (1 - (np.arange(cam.height) + 0.5) / cam.height * 2) * ty
    d = F[None, None] + x[None, :, None] * R[None, None] + y[:, None, None] * U[None, None]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def ray_hits(s, u, v, eye, d, max_move, iters: int = 5):
    """(u, v) where the rays ``eye + lam d`` (d (N, 3) unit) meet surface s,
    by Newton from (u, v); ``ok`` where it converged to within 1e-3 of
    ``max_move`` (N,) and moved by at most ``max_move`` (else the start is kept)."""
    u0 = np.array(u, dtype=np.float64)
    v0 = np.array(v, dtype=np.float64)
    e = np.asarray(eye, dtype=np.float64)
    P0 = surface_points(s, u0, v0)
    lam = np.einsum("ij,ij->i", P0 - e, d)
    u1, v1 = u0.copy(), v0.copy()
    lo_u, hi_u, lo_v, hi_v = s.domain
    live = np.arange(len(u0))
    for _ in range(iters):
        if not len(live):
            break
        D = surface_derivs(s, u1[live], v1[live], 1)
        dl = d[live]
        F = D[0, 0] - e - lam[live, None] * dl
        a, b, c = D[1, 0], D[0, 1], -dl  # columns of the Jacobian; Cramer's rule
        bc = np.cross(b, c)
        det = np.einsum("ij,ij->i", a, bc)
        det = np.where(np.abs(det) > 1e-300, det, np.inf)
        du = -np.einsum("ij,ij->i", F, bc) / det
        dv = -np.einsum("ij,ij->i", a, np.cross(F, c)) / det
        dlam = -np.einsum("ij,ij->i", a, np.cross(b, F)) / det
        u1[live] = np.clip(u1[live] + du, lo_u, hi_u)
        v1[live] = np.clip(v1[live] + dv, lo_v, hi_v)
        lam[live] += dlam
        moved = np.linalg.norm(a * du[:, None] + b * dv[:, None], axis=1)
        live = live[moved > 1e-5 * max_move[live]]
    P1 = surface_points(s, u1, v1)
    F = np.linalg.norm(P1 - e - lam[:, None] * d, axis=1)
    ok = (F <= 1e-3 * max_move) & (np.linalg.norm(P1 - P0, axis=1) <= max_move) & (lam > 0)
    return np.where(ok, u1, u0), np.where(ok, v1, v0), ok


class Reference:
    """The reference frame: patch id, (u, v), exact normal per pixel.

    The fine frame's (u, v) are interpolated over its triangles, so they are
    themselves up to ``reference_pixel_error`` off the pixel's ray (and
    their normal then off by that much of the view offset: 20-30 % of the
    per-vertex error of the test frame at 0.67 px on some models).  With
    ``ray_hit`` every covered pixel's (u, v) is moved to where the pixel
    centre's ray meets the exact surface (``ray_hits``: Newton, kept where it
    converges within 4 reference pixels of the start; ``refined`` counts them)."""

    def __init__(self, scene, renderer, cam, reference_pixel_error, ray_hit: bool = True):
        lod = Lod(scene, LodOptions(pixel_error=reference_pixel_error, normal_mapped=False))
        meshes, stats = lod.frame(cam)
        ids = _render(renderer, meshes, cam, "surface-id")
        self.cover = ids[..., 3] > 0.5
        self.pid = np.rint(ids[..., 0]).astype(np.int64)
        self.refined = 0
        if ray_hit and self.cover.any():
            ids = ids.astype(np.float64)
            d = pixel_rays(cam)[self.cover]
            pid = self.pid[self.cover]
            u, v = ids[..., 1][self.cover], ids[..., 2][self.cover]
            depth = np.einsum("ij,j->i", surface_points_per_patch(scene, pid, u, v) - np.asarray(cam.eye), cam.basis()[2])
            pix = 2 * np.maximum(depth, cam.near) * np.tan(np.radians(cam.fov_deg) / 2) / cam.height
            hit = _per_patch(pid, lambda i, k: np.column_stack(ray_hits(scene.geometry[i], u[k], v[k], cam.eye, d[k],
                                                                        4 * reference_pixel_error * pix[k])), 3)
            ids[..., 1][self.cover], ids[..., 2][self.cover] = hit[:, 0], hit[:, 1]
            self.refined = int(hit[:, 2].sum())
        self.ids = ids
        self.exact, _ = exact_normals(scene, ids)
        self.triangles = int(stats["triangles"])


def surface_points_per_patch(scene, pid, u, v) -> np.ndarray:
    return _per_patch(pid, lambda i, k: surface_points(scene.geometry[i], u[k], v[k]), 3)


def _measure(scene, ref: Reference, test_ids: np.ndarray, img: np.ndarray) -> dict:
    """The figures of one shading (module doc): headline over same-patch
    pixels, ``covered`` over all pixels both frames cover, the counts."""
    tcover = test_ids[..., 3] > 0.5
    tpid = np.rint(test_ids[..., 0]).astype(np.int64)
    both = ref.cover & tcover
    same = both & (tpid == ref.pid)
    two = np.asarray(scene.two_sided, bool)
    unsigned = np.zeros(ref.cover.shape, bool)
    unsigned[both] = two[ref.pid[both]] | two[tpid[both]]
    ang = np.zeros(ref.cover.shape)
    ang[both] = _angle(img[..., :3][both], ref.exact[both], unsigned[both])
    n_ref = int(ref.cover.sum())
    other = int((both & ~same).sum())
    uncovered = int((ref.cover & ~tcover).sum())
    out = _stats(ang[same])
    out.update(pixels_dropped=other + uncovered, pixels_other_patch=other, pixels_uncovered=uncovered,
               pixels_extra=int((tcover & ~ref.cover).sum()), covered=_stats(ang[both]))
    assert out["pixels"] + out["pixels_dropped"] == n_ref
    return out


def compare(scene, renderer, cam, pixel_error: float = 0.67, reference_pixel_error: float = 0.1,
            decompose: bool = False, ray_hit: bool = True) -> dict:
    """Mean and 95th-percentile normal angle, per-vertex and normal-map shading
    (module doc: which pixels count; ``decompose``: where the error comes
    from; ``ray_hit``: the reference normal where the pixel's ray meets the
    exact surface, see ``Reference``)."""
    ref = Reference(scene, renderer, cam, reference_pixel_error, ray_hit)
    # both shadings on the same triangulation (the paper's claim) ...
    lod = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=False))
    meshes, stats = lod.frame(cam)
    test_ids = _render(renderer, meshes, cam, "surface-id")
    out = {}
    imgs = {}
    for name, mode in (("vertex", "normals-vertex"), ("normalmap", "normals-map")):
        imgs[name] = _render(renderer, meshes, cam, mode)
        out[name] = _measure(scene, ref, test_ids, imgs[name])
    # ... and normal maps on their own, sin(alpha)-relaxed triangulation
    lod_r = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=True))
    relaxed, rstats = lod_r.frame(cam)
    out["normalmap_relaxed"] = _measure(scene, ref, _render(renderer, relaxed, cam, "surface-id"),
                                        _render(renderer, relaxed, cam, "normals-map"))
    out["normalmap_relaxed"]["triangles"] = int(rstats["triangles"])
    out["triangles"] = int(stats["triangles"])
    out["reference_triangles"] = ref.triangles
    out["pixel_error"] = pixel_error
    out["reference_pixel_error"] = reference_pixel_error
    out["pixels_reference"] = int(ref.cover.sum())
    out["pixels_reference_ray_hit"] = ref.refined
    out["pixels_dropped"] = {k: out[k]["pixels_dropped"] for k in SHADINGS}
    v = out["vertex"]["mean_deg"]
    out["ratio"] = {k: (out[k]["mean_deg"] / v if v > 0 else None) for k in ("normalmap", "normalmap_relaxed")}
    if decompose:
        out["decomposition"] = decompose_frame(scene, renderer, cam, ref, meshes, test_ids, imgs)
    return out


# --------------------------------------------------------------------------
# where the normal-map error comes from


def baked_atlas(scene) -> tuple[np.ndarray, np.ndarray]:
    """The atlas re-baked in float64 from the pack's own surfaces: every texel
    centre inverted through the runtime's texture NURBS (as the atlas stage
    bakes it), then the exact normal.  Returns (atlas (AH, AW, 3) float64,
    largest inversion residual per patch, texels).  Cached on the scene."""
    cached = scene.__dict__.get("_compare_bake64")
    if cached is not None:
        return cached
    from nmcompile.atlas import _newton_t, invert_grid
    from nmcompile.nurbs import surface_derivs_grid
    from nmcompile.sae import pad

    g = int(scene.attrs.get("gutter", 1))
    out = scene.atlas_normals.astype(np.float64)
    rect = scene.patches["atlas_rect"]
    dom = scene.patches["domain"]
    resid = np.zeros(scene.n_patches)
    for i in range(scene.n_patches):  # each patch its own surface
        x0, y0, W, H = (int(x) for x in rect[i])
        s, st = scene.geometry[i], scene.texture[i]
        Y, X = np.mgrid[0:H, 0:W].astype(np.float64)
        scale = np.array([max(W - 1, 1), max(H - 1, 1)], dtype=np.float64)
        u0, u1, v0, v1 = (float(x) for x in dom[i])
        tg = surface_derivs_grid(st, np.linspace(u0, u1, 33), np.linspace(v0, v1, 33), 0)[0, 0]
        su, sv = invert_grid(tg[..., :2] * scale, dom[i], X.ravel(), Y.ravel())
        u, v, res = _newton_t(st, scale, su, sv, X.ravel(), Y.ravel(), 12, 1e-6, s.domain)
        resid[i] = float(res.max()) if len(res) else 0.0
        out[y0 - g:y0 + H + g, x0 - g:x0 + W + g] = pad(surface_normals(s, u, v).reshape(H, W, 3), g)
    scene.__dict__["_compare_bake64"] = (out, resid)
    return out, resid


def _bilinear(atlas, scene, pid, s, t):
    """The GPU's lookup of the 'normals-map' mode: texel-centre coordinates
    ``x0 + s (W - 1)``, bilinear, clamped at the atlas border only."""
    from nmcompile.sae import bilinear

    rect = scene.patches["atlas_rect"].astype(np.float64)[pid]
    AH, AW = atlas.shape[:2]
    X = np.clip(rect[:, 0] + s * (rect[:, 2] - 1), 0, AW - 1)
    Y = np.clip(rect[:, 1] + t * (rect[:, 3] - 1), 0, AH - 1)
    return bilinear(atlas, X, Y)


def _nearest_lut(scene, pid, s, t):
    """The 'lut' mode: the index map's nearest texel into the 8,192-normal table."""
    rect = scene.patches["atlas_rect"].astype(np.float64)[pid]
    AH, AW = scene.index_map.shape[:2]
    X = np.clip(np.floor(rect[:, 0] + s * (rect[:, 2] - 1) + 0.5).astype(np.int64), 0, AW - 1)
    Y = np.clip(np.floor(rect[:, 1] + t * (rect[:, 3] - 1) + 0.5).astype(np.int64), 0, AH - 1)
    return np.asarray(scene.table, dtype=np.float64)[scene.index_map[Y, X]]


def closest_points(s, u, v, P, iters: int = 8):
    """(u, v) of the surface points closest to P (N, 3), Gauss-Newton from (u, v)."""
    u = np.array(u, dtype=np.float64)
    v = np.array(v, dtype=np.float64)
    lo_u, hi_u, lo_v, hi_v = s.domain
    for _ in range(iters):
        D = surface_derivs(s, u, v, 1)
        r = P - D[0, 0]
        Su, Sv = D[1, 0], D[0, 1]
        a, b, c = (np.einsum("ij,ij->i", x, y) for x, y in ((Su, Su), (Su, Sv), (Sv, Sv)))
        f, g = np.einsum("ij,ij->i", Su, r), np.einsum("ij,ij->i", Sv, r)
        det = a * c - b * b
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        u = np.clip(u + (c * f - b * g) / det, lo_u, hi_u)
        v = np.clip(v + (a * g - b * f) / det, lo_v, hi_v)
    return u, v


def pixel_terms(scene, renderer, cam, ref, meshes: dict, test_ids: np.ndarray, imgs: dict) -> dict:
    """Per same-patch pixel of a test frame, the normals ``decompose_frame``
    compares (each (N, 3)) and what they are looked up at: ``n_ref`` (the
    reference point's exact normal), ``n_uv`` (exact, at the interpolated
    (u, v)), ``n_q`` (exact, at the surface point q closest to the
    triangle's point), ``vertex`` / ``normalmap`` (as rendered), ``bake_q``
    / ``bake_st`` (the float64 re-bake read at t(q) / at the interpolated
    st), ``atlas_st`` / ``atlas_q`` / ``atlas_uv`` (the shipped float16
    atlas read at st / t(q) / t(u, v)), ``lut`` (the index map at st), and
    ``pid``, ``two_sided``, ``uv``, ``uv_q``, ``p`` (the triangle's point),
    ``shift_texels`` (|st - t(q)|), ``mask`` (the pixels, (H, W) bool)."""
    cover = test_ids[..., 3] > 0.5
    tpid = np.rint(test_ids[..., 0]).astype(np.int64)
    same = ref.cover & cover & (tpid == ref.pid)
    pid = tpid[same]
    c0 = np.asarray(scene.bounds[0], dtype=np.float64)

    def attr(fn):  # render a per-vertex 2-vector in the surface-id buffer's (u, v) slots
        m2 = {i: dataclasses.replace(m, uv=np.ascontiguousarray(fn(m), dtype=np.float64)) for i, m in meshes.items()}
        img = _render(renderer, m2, cam, "surface-id")
        return img[..., 1][same].astype(np.float64), img[..., 2][same].astype(np.float64)

    s_lin, t_lin = attr(lambda m: m.st)
    px, py = attr(lambda m: (m.xyz - c0)[:, :2])
    pz, _ = attr(lambda m: np.column_stack([(m.xyz - c0)[:, 2], np.zeros(len(m.xyz))]))
    P = np.column_stack([px, py, pz]) + c0
    uc, vc = test_ids[..., 1][same].astype(np.float64), test_ids[..., 2][same].astype(np.float64)
    UVq = _per_patch(pid, lambda i, k: np.column_stack(closest_points(scene.geometry[i], uc[k], vc[k], P[k])), 2)
    uq, vq = UVq[:, 0], UVq[:, 1]
    st_q = _per_patch(pid, lambda i, k: surface_points(scene.texture[i], uq[k], vq[k])[:, :2], 2)
    st_uv = _per_patch(pid, lambda i, k: surface_points(scene.texture[i], uc[k], vc[k])[:, :2], 2)
    a64, _ = baked_atlas(scene)
    a16 = scene.atlas_normals
    rect = scene.patches["atlas_rect"][pid].astype(np.float64)
    return dict(
        mask=same, pid=pid, two_sided=np.asarray(scene.two_sided, bool)[pid],
        uv=np.column_stack([uc, vc]), uv_q=UVq, p=P, st=np.column_stack([s_lin, t_lin]), st_q=st_q,
        n_ref=ref.exact[same],
        n_uv=_per_patch(pid, lambda i, k: surface_normals(scene.geometry[i], uc[k], vc[k]), 3),
        n_q=_per_patch(pid, lambda i, k: surface_normals(scene.geometry[i], uq[k], vq[k]), 3),
        vertex=imgs["vertex"][..., :3][same].astype(np.float64),
        normalmap=imgs["normalmap"][..., :3][same].astype(np.float64),
        bake_q=_bilinear(a64, scene, pid, st_q[:, 0], st_q[:, 1]),
        bake_st=_bilinear(a64, scene, pid, s_lin, t_lin),
        atlas_st=_bilinear(a16, scene, pid, s_lin, t_lin),
        atlas_q=_bilinear(a16, scene, pid, st_q[:, 0], st_q[:, 1]),
        atlas_uv=_bilinear(a16, scene, pid, st_uv[:, 0], st_uv[:, 1]),
        lut=_nearest_lut(scene, pid, s_lin, t_lin),
        shift_texels=np.hypot((s_lin - st_q[:, 0]) * (rect[:, 2] - 1), (t_lin - st_q[:, 1]) * (rect[:, 3] - 1)),
    )


# (name, rendered or looked-up normal, against): the terms of ``decompose_frame``
TERMS = (
    ("vertex_total", "vertex", "n_ref"),
    ("normalmap_total", "normalmap", "n_ref"),
    ("view_offset", "n_q", "n_ref"),
    ("uv_interpolation", "n_uv", "n_q"),
    ("vertex_at_surface_point", "vertex", "n_q"),
    ("normalmap_at_surface_point", "normalmap", "n_q"),
    ("texel_interpolation", "bake_q", "n_q"),
    ("texcoord_interpolation", "bake_st", "bake_q"),
    ("float16", "atlas_st", "bake_st"),
    ("lut", "lut", "bake_st"),
    ("filtering", "normalmap", "atlas_st"),
    ("normalmap_lookup_at_uv_total", "atlas_uv", "n_ref"),
    ("normalmap_lookup_at_uv_at_surface_point", "atlas_uv", "n_q"),
    ("normalmap_lookup_at_surface_point_total", "atlas_q", "n_ref"),
)


def decompose_frame(scene, renderer, cam, ref, meshes: dict, test_ids: np.ndarray, imgs: dict) -> dict:
    """Where the error of the same-patch pixels comes from, mean degrees each
    (``TERMS``; the per-pixel normals are ``pixel_terms``').

    Per pixel: the reference (ray) point's exact normal ``n_ref``; the test
    triangle's point ``p`` (its interpolated position) and ``q``, the
    surface point closest to ``p`` ((u_q, v_q) by Gauss-Newton from the
    pixel's interpolated (u, v)); the pixel's interpolated texture
    coordinate ``st`` (what the GPU looks up) against ``t(u_q, v_q)``:

    - ``view_offset``: n(q) against n_ref.  The flat triangle lies up to the
      geometric error off the surface, so the pixel shows the surface point
      below it, not the one on the view ray: no shading of these triangles
      without a parallax correction avoids it (per-vertex shading neither).
    - ``uv_interpolation``: n(u, v) at the interpolated (u, v) against n(q):
      (u, v) interpolated linearly over a triangle is not the closest point.
    - ``vertex_at_surface_point`` / ``normalmap_at_surface_point``: each
      shading against n(q): its error with the view offset factored out.
    - ``texel_interpolation`` (a): the float64 re-bake (``baked_atlas``)
      read bilinearly at t(u_q, v_q), against n(q): the texel resolution.
    - ``texcoord_interpolation`` (e): the float64 bake at the interpolated
      ``st`` against at t(u_q, v_q): texture coordinates interpolated
      linearly over a triangle while t is not linear there.
    - ``float16`` (c): the shipped float16 atlas against the float64 bake, at ``st``.
    - ``lut``: the 'lut' mode's index map and 8,192-normal table (nearest)
      against the float64 bake at ``st``.
    - ``filtering``: the rendered normal-map normal against the float16
      atlas read by numpy's bilinear at ``st`` (the GPU's filter precision).
    - ``normalmap_lookup_at_uv_total`` / ``normalmap_lookup_at_surface_point_total``:
      the error against n_ref of a normal map read at t(u, v) of the
      interpolated (u, v) (per-pixel texture coordinates from (u, v)) and
      at t(u_q, v_q): what two renderer changes would reach;
      ``normalmap_lookup_at_uv_at_surface_point``: the first against n(q).

    Atlas-level (per texel): ``bake_vs_atlas`` (the shipped atlas against
    the re-bake: float16 plus any bake difference), ``bake_residual_texels``.
    """
    t = pixel_terms(scene, renderer, cam, ref, meshes, test_ids, imgs)
    out = {}
    for name, a, b in TERMS:
        ang = _angle(t[a], t[b], t["two_sided"])
        out[name + "_deg"] = float(ang.mean()) if len(ang) else 0.0
    out["texcoord_shift_texels"] = float(t["shift_texels"].mean()) if len(t["pid"]) else 0.0
    out["pixels"] = len(t["pid"])
    a64, resid = baked_atlas(scene)
    a16 = scene.atlas_normals.reshape(-1, 3)
    used = np.linalg.norm(a16.astype(np.float64), axis=1) > 0.5
    dq = _angle(a16[used], a64.reshape(-1, 3)[used])
    out["bake_vs_atlas_mean_deg"] = float(dq.mean()) if len(dq) else 0.0
    out["bake_vs_atlas_max_deg"] = float(dq.max()) if len(dq) else 0.0
    out["bake_residual_texels"] = float(resid.max()) if len(resid) else 0.0
    return out
