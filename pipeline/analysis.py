"""Table-1 baselines: what the shipped NURBS normal atlas is measured against.

The atlas stage computes only what ships (the NURBS texture and its SAE,
continuous and quantized).  The paper's Table 1 also compares it with

* ``grid``: the stretch grid's piecewise bilinear parametrization looked up
  directly (the 2,312-byte-per-patch representation the NURBS texture
  replaces), baked by inverting the grid map at every texel centre;
* ``uniform``: the uniform parametrization with the same texel budget
  (texel (x, y) at ``u0 + x / (W-1) (u1-u0)``, likewise v), which shows
  what the signal stretch gains;

each read back continuously (float16, as the atlas stores normals) and
quantized (through the 8192-entry table, as the index map stores them).
This module bakes those textures and measures them exactly as the atlas
stage measures the NURBS texture: the same SAE samples, the same gutter and
clamping (``sae.read_back``), the same area weights.  It writes nothing and
no stage depends on it; ``nmcompile report`` and bench/bench_normalmaps.py
use it.

Example::

    from nmcompile.analysis import baselines
    from nmcompile.atlas import atlas
    at = atlas(patches, st.grid, st.size, tf.tex_poles)
    b = baselines(patches, st.grid, st.size, tf.tex_poles, at)
    b.sae                  # {"grid": .., "grid_quantized": .., "nurbs": .., ..} degrees
    b.patch_sae["uniform"] # (P,) degrees
    b.stretch_over_uniform # sae["nurbs"] / sae["uniform"], None when 0

Contributor notes:

* Per patch, everything is vectorised over texels and samples; the loop
  over patches remains because every patch has its own surface (degrees,
  knots) and texture size.  The NURBS figures are not recomputed: they come
  from the atlas result (``at``), or from ``atlas`` itself when none is
  given.
* The samples and area weights are recomputed here with
  ``sae.patch_samples`` (the atlas keeps only their per-patch sums); they
  are the same function of the same inputs, so ``patch_area`` equals the
  atlas's bit for bit, which the tests check (affine patches: both take
  ``atlas.affine_area``, the closed form the atlas bakes them with).
* Quantized baselines quantize the float64 normals, as the index map does
  for the NURBS texture, so grid, uniform and NURBS are quantized alike.
  Before this module (atlas schema 1.0) the grid and uniform variants
  quantized their float16 textures instead.  Measured change: wheel rim
  grid_quantized 1.2637 -> 1.2634 deg, uniform_quantized 1.1503 -> 1.1505;
  on the analytic cylinder, whose normals lie on a cell boundary (z = 0),
  where float16 rounding picks the cell, grid_quantized 1.815 -> 1.902.
  The continuous figures are unchanged (to 1e-13 deg).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .atlas import AtlasOptions, AtlasResult, affine_area, atlas, invert_grid
from .model import Patches
from .polyline import linear_patches
from .nurbs import surface_normals
from .sae import area_rms, normal_table, patch_samples, sample_count, texture_sq
from .texfit import grid_lookup

__all__ = ["BASELINES", "NAMES", "Baselines", "baselines", "grid_texture", "uniform_texture"]

# The baseline parametrizations, each continuous and quantized.
BASELINES = ("grid", "uniform")
# Every Table-1 SAE figure, in report order.
NAMES = ("grid", "grid_quantized", "nurbs", "nurbs_quantized", "uniform", "uniform_quantized")


@dataclass
class Baselines:
    patch_sae: dict = field(default_factory=dict)   # NAMES -> (P,) degrees
    patch_area: np.ndarray = None                    # (P,) SAE weight of each patch
    sae: dict = field(default_factory=dict)          # NAMES -> model-level degrees

    @property
    def stretch_over_uniform(self) -> float | None:
        """SAE of the shipped NURBS texture over that of the uniform parametrization."""
        u = self.sae["uniform"]
        return self.sae["nurbs"] / u if u > 0 else None


def grid_texture(s, domain, grid: np.ndarray, size) -> np.ndarray:
    """(H, W, 3) normals at the inverse of the piecewise bilinear grid map
    at every texel centre (rows = y)."""
    W, H = int(size[0]), int(size[1])
    Y, X = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = invert_grid(grid, domain, X.ravel(), Y.ravel())
    return surface_normals(s, u, v).reshape(H, W, 3)


def uniform_texture(s, domain, size) -> np.ndarray:
    """(H, W, 3) normals of the uniform parametrization: texel column x at
    ``u0 + x / (W-1) (u1-u0)``, row y likewise in v."""
    W, H = int(size[0]), int(size[1])
    u0, u1, v0, v1 = (float(x) for x in domain)
    ut = u0 + np.arange(W) / max(W - 1, 1) * (u1 - u0)
    vt = v0 + np.arange(H) / max(H - 1, 1) * (v1 - v0)
    Vt, Ut = np.meshgrid(vt, ut, indexing="ij")            # rows = y (v)
    return surface_normals(s, Ut.ravel(), Vt.ravel()).reshape(H, W, 3)


def baselines(patches: dict, grid: np.ndarray, size: np.ndarray, tex_poles: np.ndarray,
              at: AtlasResult | None = None, options: AtlasOptions = AtlasOptions()) -> Baselines:
    """The Table-1 SAE figures of every patch and of the model (see module doc).

    patches, grid, size, tex_poles: as ``atlas`` takes them; at: that atlas
    (its NURBS figures are reused; None runs ``atlas``); options: the atlas
    options it was made with (gutter, SAE samples).
    """
    options.validate()
    if at is None:
        at = atlas(patches, grid, size, tex_poles, options)
    geo = Patches(patches)
    P = geo.n_patches
    g = options.gutter
    table = normal_table()
    area = np.zeros(P)
    sq = {f"{b}{q}": np.zeros(P) for b in BASELINES for q in ("", "_quantized")}
    affine = linear_patches(patches)[0]
    for i in range(P):  # inherent: each patch has its own surface
        s, d = geo.surface(i), geo["domain"][i]
        W, H = int(size[i, 0]), int(size[i, 1])
        U, V, exact, w = patch_samples(s, d, sample_count(W, H, options.sae_samples, options.sae_max_samples))
        area[i] = w.sum()
        if affine[i] and affine_area(s, d) > 0:  # the atlas's closed form, bit for bit
            area[i] = affine_area(s, d)
        u0, u1, v0, v1 = (float(x) for x in d)
        scale = np.array([max(W - 1, 1), max(H - 1, 1)], dtype=np.float64)
        # texel-centre coordinates of the samples and the baked texture, per parametrization
        coords = {"grid": grid_lookup(grid[i], d, U, V),
                  "uniform": np.stack([(U - u0) / (u1 - u0) * scale[0], (V - v0) / (v1 - v0) * scale[1]], axis=-1)}
        baked = {"grid": grid_texture(s, d, grid[i], size[i]), "uniform": uniform_texture(s, d, size[i])}
        for b in BASELINES:
            sq[b][i], sq[f"{b}_quantized"][i] = texture_sq(exact, w, coords[b], baked[b], g, table)
    patch_sae, sae = area_rms(sq, area)
    for k in ("nurbs", "nurbs_quantized"):       # what ships: measured by the atlas stage
        patch_sae[k], sae[k] = at.patch_sae[k], at.sae[k]
    return Baselines(patch_sae={k: patch_sae[k] for k in NAMES}, patch_area=area,
                     sae={k: sae[k] for k in NAMES})
