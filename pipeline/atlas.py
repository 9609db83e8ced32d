"""Stage 7, atlas: bake every patch's normal texture, measure it, pack them into one atlas.

Per patch (texture ``W x H`` texels from the stretch stage, texture surface
t(u, v) from texfit):

1. every texel centre (x, y) is inverted: the piecewise bilinear grid map is
   inverted exactly (cell search + bilinear Newton) for a start, then Newton
   on t refines (u, v) until ``|t(u, v) - (x, y)|`` is below ``newton_tol``
   texel; (u, v) may leave the trimmed domain into the rest of the surface
   (texels outside the trimmed region still get the surface normal);
2. the texel gets the exact unit normal there, oriented as the face;
3. patches are packed (``packing``: skyline by default, or shelves; tallest
   first) into an atlas ``width`` (1024) texels wide and as tall as needed,
   each with a ``gutter`` of
   replicated border texels: any bilinear lookup at texel coordinates in
   [-gutter, W-1+gutter) x [-gutter, H-1+gutter) reads only the patch's own
   texels and equals the clamp-to-edge lookup, so filtering never mixes two
   patches (the artefact the paper leaves open);
4. the index map for software shading: every atlas texel's normal as a
   uint16 index into the 8,192-entry table of :mod:`nmcompile.sae`;
5. the SAE of what ships, over dense samples of each patch: the NURBS
   texture read back continuously (the float16 atlas, hardware filtering)
   and quantized (through the index map and table, software shading).

Steps 1, 2 and 5 are per patch (``bake_patches``): the stage runs them
through the patch cache and workers; ``atlas`` only places the bakes,
builds the index map and sums the patches' SAE.  The Table-1 baselines
(the stretch grid looked up directly, the uniform parametrization) are not
part of the asset: :mod:`nmcompile.analysis` measures them.

Atlas texture coordinates: for patch p with ``rect = (x0, y0, W, H)`` (the
texture proper, gutter outside it) and texture coordinate (s, t) in [0, 1]
from the texture surface, the texel-centre coordinate is
``X = x0 + s * (W - 1)``, ``Y = y0 + t * (H - 1)``; a GPU samples at
``((X + 0.5) / atlas_width, (Y + 0.5) / atlas_height)``.

Example::

    from nmcompile.atlas import atlas, AtlasOptions
    res = atlas(geometry, grid, size, tex_poles, AtlasOptions())
    res.normals        # (atlas_height, 1024, 3) float16
    res.rects          # (P, 4) int32 x0, y0, W, H
    res.sae            # {"nurbs": .., "nurbs_quantized": ..} model-level SAE, degrees

Contributor notes:

* Packing: skyline (tallest first, lowest then leftmost position) against
  shelves (rows), same order; utilization measured: race car 0.332 vs 0.274
  at 11.25 deg, 0.586 vs 0.398 at 5.625; repatch 0.140 vs 0.126.  The bound
  with 1-texel gutters is only 0.50 .. 0.74 (tiny textures: a 2x2 patch
  takes 4x4), and the atlas is at least as tall as the tallest patch, which
  caps small models (patches are not rotated: that would need a flag per
  patch in the pack format).  Ties are broken by index: deterministic.
* The bake start is the exact inverse of t's own piecewise bilinear image
  on a 33 x 33 parameter grid, then damped Newton on t (a step is halved
  until the residual drops).  Measured: starting from the stretch grid's
  inverse instead left texels up to 3 texels off where the fit is blended
  towards uniform (t then differs from the grid), and undamped Newton threw
  a corner texel that t cannot quite reach across the whole domain (19
  texels off).  Texels just outside t's image (the fit follows the border to
  ~1e-3 texel) end at the closest point found; ``bake_residual`` records it.
* The SAE samples are cell midpoints of ``n x n`` cells over the trimmed
  domain rectangle, ``n = max(sae_samples, 4 * max(W, H))`` (at least four
  samples per texel), weighted by the surface area ``|Su x Sv| du dv``.
  Samples are not clipped by the trimming loops: the texture covers the
  whole rectangle, and the read artifact's loops are not carried here.
* The SAE is measured per patch on the patch's own texture padded with the
  gutter (``sae.read_back``): a lookup clamped into the gutter reads the
  same texels there as on the packed atlas, so the figures are those of a
  lookup on the atlas (up to the rounding of the texel offset: 2e-13 deg
  per patch measured; the tests check it) and are cached and computed in
  parallel with the bake.  Atlas schema 1.0 measured six variants (grid and
  uniform too) in a serial loop over the packed atlas after the bakes, each
  lookup converting the whole atlas to float64, again on every recompile:
  on the wheel rim the stage took 9.0-9.8 s CPU (4.0-4.8 s with every bake
  from the patch cache), now 6.4-7.5 s (0.1-0.2 s).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .atlas_kernels import invert_cells
from .errors import OptionsError
from .options import StageOptions, option
from .nurbs import surface_derivs, surface_derivs_grid, surface_normals
from .nurbs_kernels import newton_texels
from .polyline import linear_patches
from .sae import (angle_deg, area_rms, normal_table, pad, patch_samples, quantize, sample_axes, sample_count,
                  texture_sq)
from .model import GRID_BYTES, Patches, carried_forward, patch_surface
from .patchwork import map_patches
from .stage import Stage, StageData
from .stretch import uniform_sweeps
from .texfit import texture_surface

__all__ = ["AtlasOptions", "AtlasResult", "atlas", "pack_rects", "invert_grid", "bake_patch", "bake_patches",
           "SAE_NAMES", "STAGE"]

# The SAE figures the atlas ships: NURBS texture, continuous and through the table.
SAE_NAMES = ("nurbs", "nurbs_quantized")


@dataclass(frozen=True)
class AtlasOptions(StageOptions):
    """Options of the atlas stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "atlas"
    width: int = option(1024, "Atlas width, texels.", ge=8, le=65536)
    gutter: int = option(1, "Replicated border texels around every patch (>= 1, which bilinear filtering needs).",
                         ge=1, le=16)
    newton_iters: int = option(12, "Newton steps on t per texel.", ge=0, le=100)
    newton_tol: float = option(1e-6, "Stop when |t(u, v) - texel centre| is below this, texels.", gt=0)
    sae_samples: int = option(32, "Least SAE samples per direction and patch.", ge=2, le=1024)
    sae_max_samples: int = option(256, "Cap on the SAE samples per direction.", ge="@sae_samples", le=4096)
    packing: str = option("skyline", "Rectangle packing: skyline or shelf.", choices=("skyline", "shelf"))


@dataclass
class AtlasResult:
    normals: np.ndarray        # (AH, AW, 3) float16 object-space unit normals
    index_map: np.ndarray      # (AH, AW) uint16 into table
    table: np.ndarray          # (8192, 3) float32
    rects: np.ndarray          # (P, 4) int32 x0, y0, W, H (texture proper)
    owner: np.ndarray          # (AH, AW) int32 patch of each texel incl. gutter, -1 empty
    bake_residual: np.ndarray  # (P,) max |t(u,v) - texel centre| over the texels, texels
    patch_sae: dict = field(default_factory=dict)   # SAE_NAMES -> (P,) degrees
    patch_area: np.ndarray = None                    # (P,) SAE weight of each patch
    sae: dict = field(default_factory=dict)          # SAE_NAMES -> model-level degrees
    utilization: float = 0.0


# --------------------------------------------------------------------------
# packing


def pack_rects(size: np.ndarray, width: int, gutter: int, method: str = "skyline"):
    """Pack textures ``size`` (P, 2) with gutters into a ``width``-wide atlas.

    "skyline" (default): tallest first, each at the lowest position of the
    skyline (leftmost on ties); "shelf": rows of decreasing height.
    Returns (rects (P, 4) int32 of the textures proper, atlas height)."""
    P = len(size)
    w = size[:, 0].astype(np.int64) + 2 * gutter
    h = size[:, 1].astype(np.int64) + 2 * gutter
    if P and w.max() > width:
        raise OptionsError(f"atlas: a patch texture ({int(w.max())} texels with gutters) is wider "
                           f"than the atlas ({width})")
    order = np.lexsort((np.arange(P), -w, -h))
    rects = np.zeros((P, 4), dtype=np.int32)
    if method == "shelf":
        x = y = shelf = 0
        for i in order:  # sequential by nature (a running cursor), P steps
            if x + w[i] > width:
                y += shelf
                x = shelf = 0
            rects[i] = (x + gutter, y + gutter, size[i, 0], size[i, 1])
            x += w[i]
            shelf = max(shelf, h[i])
        return rects, int(y + shelf)
    sky = np.zeros(width, dtype=np.int64)
    for i in order:  # sequential by nature: each placement changes the skyline
        base = np.lib.stride_tricks.sliding_window_view(sky, int(w[i])).max(axis=1)
        x = int(np.argmin(base))                     # lowest, leftmost
        y = int(base[x])
        sky[x:x + w[i]] = y + h[i]
        rects[i] = (x + gutter, y + gutter, size[i, 0], size[i, 1])
    return rects, int(sky.max()) if P else 0


# --------------------------------------------------------------------------
# inversion


def invert_grid(grid: np.ndarray, domain, px: np.ndarray, py: np.ndarray):
    """Parameters (u, v) whose piecewise bilinear grid image is (px, py).

    grid (n+1, n+1, 2) must be fold-free (stretch guarantees it).  Each
    point takes the lowest-index cell whose box holds it and where clipped
    Newton on the cell's bilinear map lands inside; points not inside any
    cell (outside the rectangle) take the nearest vertex.  Compiled
    (``atlas_kernels.invert_cells``): the numpy version paired every texel
    with every cell whose box held it, 1.5 s of the wheel rim's 6 s stage."""
    n = grid.shape[0] - 1
    u0, u1, v0, v1 = (float(x) for x in domain)
    pts = np.ascontiguousarray(np.stack([np.ravel(px), np.ravel(py)], axis=-1), dtype=np.float64)
    ga, gb = invert_cells(np.ascontiguousarray(grid, dtype=np.float64), pts)
    u = u0 + ga / n * (u1 - u0)
    v = v0 + gb / n * (v1 - v0)
    return u, v


def _newton_t(st, scale, u, v, tx, ty, iters, tol, kdom):
    """Damped Newton on the texture surface: (u, v) with t(u, v) = (tx, ty)
    texels.  A step is halved (up to 6 times) until the residual drops, so a
    texel that t cannot reach (just outside its image) stays at the closest
    point found instead of being thrown across the domain.  Compiled per
    texel (``nurbs_kernels.newton_texels``): a patch has a few dozen texels,
    where numpy's per-call overhead was most of the bake."""
    L, refs = st._local_nets
    nu, nv = st.shape
    f64 = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    return newton_texels(st.knots_u, st.knots_v, st.degree_u, st.degree_v, nu, nv, L, refs,
                         st._is_rational, f64(scale), f64(u), f64(v), f64(tx), f64(ty), int(iters),
                         float(tol), f64(kdom))


def bake_patch(s, domain, grid, size, tex, options: AtlasOptions):
    """Bake one patch: returns (normals (H, W, 3), u, v (H, W) of the
    inversion of t, residual (H, W) texels).  Row = y.  ``grid`` (the
    stretch grid) only sets the resolution of the start's bilinear image."""
    W, H = int(size[0]), int(size[1])
    Y, X = np.mgrid[0:H, 0:W].astype(np.float64)
    st = texture_surface(s, tex)
    scale = np.array([max(W - 1, 1), max(H - 1, 1)], dtype=np.float64)
    # start: invert t's own piecewise bilinear image on a 33 x 33 grid (t may
    # differ from the stretch grid by a few texels where the fit is blended)
    u0, u1, v0, v1 = (float(x) for x in domain)
    m = 2 * (grid.shape[0] - 1)
    tg = surface_derivs_grid(st, np.linspace(u0, u1, m + 1), np.linspace(v0, v1, m + 1), 0, dim=2)[0, 0]
    su, sv = invert_grid(tg[..., :2] * scale, domain, X.ravel(), Y.ravel())
    u, v, res = _newton_t(st, scale, su, sv, X.ravel(), Y.ravel(),
                          options.newton_iters, options.newton_tol, s.domain)
    n_nurbs = surface_normals(s, u, v)
    return n_nurbs.reshape(H, W, 3), u.reshape(H, W), v.reshape(H, W), res.reshape(H, W)


def affine_area(s, domain) -> float:
    """The SAE weight of an affine patch in closed form: |Su x Sv| times its
    domain's area (the sum of ``sae.patch_samples``' weights, up to rounding;
    ``analysis`` uses this too, so both report the same bits)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    D = surface_derivs(s, [0.5 * (u0 + u1)], [0.5 * (v0 + v1)], 1)
    return float(np.linalg.norm(np.cross(D[1, 0, 0], D[0, 1, 0]))) * (u1 - u0) * (v1 - v0)


def _affine_bake(s, domain, W: int, H: int, table: np.ndarray) -> dict | None:
    """``bake_patches``' result for an affine patch (a planar parallelogram,
    about half the patches of a machined part) in closed form: the normal
    is one vector, so no texel needs inverting and every SAE sample reads
    that vector back; the sums are its float16 and table errors times the
    patch area.  None when the patch is degenerate (no normal)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    area = affine_area(s, domain)
    if not area > 0:
        return None
    n = surface_normals(s, [0.5 * (u0 + u1)], [0.5 * (v0 + v1)])  # (1, 3)
    half = n.astype(np.float16).astype(np.float64)
    shipped = (half, table[quantize(half[None])][0])
    sq = [area * float(angle_deg(n, t)[0]) ** 2 for t in shipped]
    return {"nurbs": np.broadcast_to(n[0], (H, W, 3)).copy(), "residual": np.float64(0.0),
            "sae_area": np.float64(area), **{f"sae_sq_{k}": np.float64(v) for k, v in zip(SAE_NAMES, sq)}}


def bake_patches(geometry: dict, grid: np.ndarray, size: np.ndarray, tex_poles: np.ndarray,
                 options: AtlasOptions = AtlasOptions()) -> list[dict]:
    """Per-patch bakes and their SAE, independent of the other patches (so
    they can be cached per patch and spread over workers): the ``nurbs``
    normal texture (H, W, 3), the largest inversion ``residual``, the SAE
    weight ``sae_area`` and ``sae_sq_<name>`` = sum(w * angle**2) for each
    of ``SAE_NAMES``."""
    off = geometry["poles_offsets"]
    table = normal_table()
    affine = linear_patches(geometry)[0]
    out = []
    for i in range(len(geometry["degree_u"])):  # inherent: each patch has its own surface
        s = patch_surface(geometry, i)
        d = geometry["domain"][i]
        W, H = int(size[i, 0]), int(size[i, 1])
        if affine[i]:
            bake = _affine_bake(s, d, W, H, table)
            if bake is not None:
                out.append(bake)
                continue
        tex = tex_poles[off[i]:off[i + 1]].astype(np.float64).reshape(s.shape[0], s.shape[1], 2)
        nn, _, _, res = bake_patch(s, d, grid[i], size[i], tex, options)
        n = sample_count(W, H, options.sae_samples, options.sae_max_samples)
        U, V, exact, w = patch_samples(s, d, n)
        scale = np.array([max(W - 1, 1), max(H - 1, 1)], dtype=np.float64)
        # on the samples' grid: the scattered evaluation's bits, the basis computed once per axis
        tc = surface_derivs_grid(texture_surface(s, tex), *sample_axes(d, n), 0, dim=2)[0, 0].reshape(-1, 2) * scale
        sq = texture_sq(exact, w, tc, nn, options.gutter, table)
        out.append({"nurbs": nn, "residual": np.float64(res.max()), "sae_area": np.float64(w.sum()),
                    **{f"sae_sq_{k}": np.float64(v) for k, v in zip(SAE_NAMES, sq)}})
    return out


# --------------------------------------------------------------------------
# main


def atlas(geometry: dict, grid: np.ndarray, size: np.ndarray, tex_poles: np.ndarray,
          options: AtlasOptions = AtlasOptions(), bakes: list[dict] | None = None) -> AtlasResult:
    """Bake and pack the normal atlas of every patch (see module doc).

    geometry: read-style ``patches`` arrays; grid (P, 17, 17, 2) and size
    (P, 2) from stretch; tex_poles (NP, 2) normalized (s, t) from texfit.
    bakes: the patches' ``bake_patches`` results when computed elsewhere
    (the compile driver caches and distributes them); None bakes here.
    """
    options.validate()
    if bakes is None:
        bakes = bake_patches(geometry, grid, size, tex_poles, options)
    P = len(geometry["degree_u"])
    g = options.gutter
    rects, AH = pack_rects(size, options.width, g, options.packing)
    AH = max(AH, 1)
    AW = options.width
    owner = np.full((AH, AW), -1, dtype=np.int32)
    exact = np.zeros((AH, AW, 3))          # float64 NURBS-baked normals
    for i in range(P):  # placing precomputed bakes
        x0, y0, W, H = (int(x) for x in rects[i])
        ys, xs = slice(y0 - g, y0 + H + g), slice(x0 - g, x0 + W + g)
        exact[ys, xs] = pad(bakes[i]["nurbs"], g)
        owner[ys, xs] = i
    normals = exact.astype(np.float16)
    # of the stored float16 normals, so a 2.3 pack (which derives it) decodes the same map
    index_map = quantize(normals.astype(np.float64))
    index_map[owner < 0] = 0
    residual = np.array([float(b["residual"]) for b in bakes], dtype=np.float64)
    # model-level SAE: area-weighted RMS over all patches, from the per-patch sums
    area = np.array([float(b["sae_area"]) for b in bakes], dtype=np.float64)
    sq = {k: np.array([float(b[f"sae_sq_{k}"]) for b in bakes], dtype=np.float64) for k in SAE_NAMES}
    patch_sae, sae = area_rms(sq, area)
    texels = float((size[:, 0].astype(np.int64) * size[:, 1]).sum())
    return AtlasResult(normals=normals, index_map=index_map, table=normal_table(), rects=rects, owner=owner,
                       bake_residual=residual, patch_sae=patch_sae, patch_area=area, sae=sae,
                       utilization=texels / float(AH * AW))


# --------------------------------------------------------------------------
# the stage


def control_points(geo: dict, tex_poles: np.ndarray):
    """(NP, 5) float32 (x, y, z, s, t) and (NP,) float32 weights: the 5D NURBS the runtime evaluates."""
    pw = geo["poles"]
    w = pw[:, 3]
    cp = np.empty((len(pw), 5), dtype=np.float32)
    cp[:, :3] = pw[:, :3] / w[:, None]
    cp[:, 3:] = tex_poles
    return cp, w.astype(np.float32)


def atlas_stats(res, P, sweeps, sweeps_u, flat, bytes_nurbs, resolution) -> dict:
    nf = flat == 0
    sae = res.sae
    return {
        "patches": int(P),
        "atlas_width": int(res.normals.shape[1]),
        "atlas_height": int(res.normals.shape[0]),
        "utilization": float(res.utilization),
        "sae_nurbs_deg": sae["nurbs"], "sae_nurbs_quantized_deg": sae["nurbs_quantized"],
        "bytes_per_patch_grid": GRID_BYTES,
        "bytes_per_patch_nurbs": float(bytes_nurbs.mean()) if P else 0.0,
        "sweeps_stretch_start": float(sweeps[nf].mean()) if nf.any() else 0.0,
        "sweeps_uniform_start": uniform_sweeps(sweeps_u, nf),
        "bake_residual_max_texels": float(res.bake_residual.max()) if P else 0.0,
        "fixed_128_bytes": int(P) * 128 * 128 * 3,
        "atlas_rgb8_bytes": int(res.normals.shape[0] * res.normals.shape[1] * 3),
        "resolution_deg": float(resolution),
    }


def _bake_chunk(geo, extra, options):
    return bake_patches(geo, extra["grid"], extra["size"], geo["tex_poles"], options)


def run(inputs: dict, options: AtlasOptions, ctx=None) -> StageData:
    """Bake, pack and measure the normal atlas of the texfit stage's result."""
    tf_data = inputs["texfit"]
    g = tf_data.groups
    geo = Patches.of(g["patches"])
    st, tf = g["stretch"], g["texfit"]
    # The bakes are per patch: cached per patch and spread over workers by ctx.
    bakes = map_patches("atlas-bake", _bake_chunk, Patches(geo, tex_poles=tf["tex_poles"]),
                        {"grid": st["grid"], "size": st["size"]}, options, ctx, lambda r, sub: r, list)
    res = atlas(geo, st["grid"], st["size"], tf["tex_poles"], options, bakes=bakes)
    cp, w = control_points(geo, tf["tex_poles"])
    P = len(res.rects)
    pa = {"rect": res.rects, "control_points": cp, "weights": w, "bake_residual": res.bake_residual,
          "area": res.patch_area, "sweeps": st["sweeps"], "sweeps_uniform": st["sweeps_uniform"],
          "bytes_nurbs": tf["bytes_nurbs"]}
    for k, v in res.patch_sae.items():
        pa[f"sae_{k}"] = v
    resolution = float(tf_data.attrs["resolution_deg"])
    stats = atlas_stats(res, P, st["sweeps"], st["sweeps_uniform"], st["flat"], tf["bytes_nurbs"], resolution)
    stats["materials"] = int(len(g["materials"]["name"]))
    groups = dict(carried_forward(g), patches=geo, patches_atlas=pa,
                  atlas={"normals": res.normals, "index_map": res.index_map, "owner": res.owner, "table": res.table})
    attrs = {"resolution_deg": resolution, "atlas_width": int(res.normals.shape[1]),
             "atlas_height": int(res.normals.shape[0]), "gutter": int(options.gutter),
             "utilization": float(res.utilization), "sae_deg": res.sae, "stats": stats}
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    return data.attrs["stats"]


STAGE = Stage(name="atlas", schema="nmcompile.atlas", inputs=("texfit",), options=AtlasOptions, run=run,
              stats=stats, help="Bake the normal textures, pack the atlas, build the index map, measure the SAE.")
