"""``nmpreview --compare``: the appearance-preserving claim, measured per pixel.

A reference frame tessellates every patch very finely (``reference_pixel_error``,
default 0.1 px) and writes each pixel's patch id and (u, v); the exact unit
normal of the NURBS there is then evaluated for every covered pixel (one
vectorized call per patch).  The test frame, at the requested pixel error,
is rendered twice on the same triangulation (only pixels showing the same
patch as the reference count): with interpolated vertex
normals and with normals from the normal map.  Per pixel covered in both,
the angle between rendered and exact normal is taken; the mean and 95th
percentile are reported.

Example::

    res = compare(scene, camera, pixel_error=0.67)
    res["vertex"]["mean_deg"], res["normalmap"]["p95_deg"]
"""

from __future__ import annotations

import numpy as np

from nmcompile.nurbs import surface_normals

from .lod import Lod, LodOptions


def exact_normals(scene, id_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit NURBS normals at the (patch, u, v) of every covered pixel."""
    cover = id_image[..., 3] > 0.5
    pid = np.rint(id_image[..., 0][cover]).astype(np.int64)
    u, v = id_image[..., 1][cover].astype(np.float64), id_image[..., 2][cover].astype(np.float64)
    N = np.zeros((len(pid), 3))
    order = np.argsort(pid, kind="stable")
    bounds = np.searchsorted(pid[order], np.arange(scene.n_patches + 1))
    for i in np.unique(pid):  # one vectorized evaluation per patch
        rows = order[bounds[i]:bounds[i + 1]]
        N[rows] = surface_normals(scene.geometry[i], u[rows], v[rows])
    out = np.zeros(id_image.shape[:2] + (3,))
    out[cover] = N
    return out, cover


def _angles(rendered, exact, mask, two_sided_flip=True):
    r = rendered[..., :3][mask].astype(np.float64)
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-30)
    e = exact[mask]
    c = np.einsum("ij,ij->i", r, e)
    if two_sided_flip:
        c = np.abs(c)  # two-sided patches may be seen from their back
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def _same_patch(a, b):
    """Pixels where both frames show the same patch (silhouettes and
    occlusion edges can differ between triangulations: not a shading error)."""
    return (a[..., 3] > 0.5) & (np.rint(a[..., 0]) == np.rint(b[..., 0]))


def _measure(img, exact, cover) -> dict:
    both = cover & (img[..., 3] > 0.5)
    a = _angles(img, exact, both)
    return {"mean_deg": float(a.mean()) if len(a) else 0.0,
            "p95_deg": float(np.percentile(a, 95)) if len(a) else 0.0, "pixels": int(both.sum())}


def compare(scene, renderer, cam, pixel_error: float = 0.67, reference_pixel_error: float = 0.1) -> dict:
    """Mean and 95th-percentile normal angle, per-vertex and normal-map shading."""
    ref_lod = Lod(scene, LodOptions(pixel_error=reference_pixel_error, normal_mapped=False))
    ref_meshes, ref_stats = ref_lod.frame(cam)
    ids = renderer.render(ref_meshes, cam, "surface-id")
    exact, cover = exact_normals(scene, ids)
    # both shadings on the same triangulation (the paper's claim) ...
    lod = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=False))
    meshes, stats = lod.frame(cam)
    out = {}
    same = cover & _same_patch(renderer.render(meshes, cam, "surface-id"), ids)
    for name, mode in (("vertex", "normals-vertex"), ("normalmap", "normals-map")):
        out[name] = _measure(renderer.render(meshes, cam, mode), exact, same)
    # ... and normal maps on their own, sin(alpha)-relaxed triangulation
    lod = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=True))
    relaxed, rstats = lod.frame(cam)
    same_r = cover & _same_patch(renderer.render(relaxed, cam, "surface-id"), ids)
    out["normalmap_relaxed"] = _measure(renderer.render(relaxed, cam, "normals-map"), exact, same_r)
    out["normalmap_relaxed"]["triangles"] = int(rstats["triangles"])
    out["triangles"] = int(stats["triangles"])
    out["reference_triangles"] = int(ref_stats["triangles"])
    out["pixel_error"] = pixel_error
    return out
