"""Signal approximation error (SAE) and the 8,192-entry normal table.

Used by the atlas stage (the shipped NURBS figures) and by
:mod:`nmcompile.analysis` (the grid and uniform baselines).  No stage of its
own.

* The normal table: 64 elevation x 128 azimuth steps of 2.8125 degrees.
  Entry ``k = e * 128 + a`` is the unit vector at polar angle
  ``(e + 0.5) * 2.8125`` degrees from +z and azimuth ``(a + 0.5) * 2.8125``
  degrees from +x towards +y (the centre of its cell).  ``quantize`` maps a
  normal to the entry of the cell containing it, so the decoded normal is
  within half the cell's diagonal, ``2.8125 * sqrt(2) / 2 = 1.989`` degrees
  (``QUANT_BOUND_DEG``), of the input.
* ``bilinear``: the texture lookup of a GPU with bilinear filtering, in
  texel-centre coordinates (texel (i, j) has its centre at x = i, y = j).
* SAE (DESIGN.md): the area-weighted RMS, in degrees, of the angle between
  the exact unit normal and the normalized bilinear read-back, over dense
  samples of each patch.  ``patch_samples`` gives those samples (exact
  normals and area weights), ``read_back`` the lookup of a patch texture
  padded with its gutter, which reads the same texels as a lookup on the
  packed atlas, so every patch is measured on its own (cached, in parallel).

Example::

    from nmcompile.sae import normal_table, quantize, bilinear, angle_deg
    idx = quantize(normals)          # uint16
    back = normal_table()[idx]       # within QUANT_BOUND_DEG of normals
    U, V, exact, w = patch_samples(surface, domain, sample_count(W, H, 32, 256))
    ang = angle_deg(exact, read_back(pad(texture, 1), texel_coords, 1))
    sae = rms(ang, w)
"""

from __future__ import annotations

import math

import numpy as np

from .atlas_kernels import readback_angles
from .nurbs import normals_from_derivs, surface_derivs_grid, surface_normals

__all__ = ["N_AZIMUTH", "N_ELEVATION", "STEP_DEG", "QUANT_BOUND_DEG", "normal_table", "quantize",
           "bilinear", "angle_deg", "rms", "sample_count", "sample_axes", "patch_samples", "pad", "read_back",
           "texture_sq", "area_rms"]

N_AZIMUTH = 128
N_ELEVATION = 64
STEP_DEG = 360.0 / N_AZIMUTH            # 2.8125
QUANT_BOUND_DEG = STEP_DEG * math.sqrt(2.0) / 2.0


def normal_table() -> np.ndarray:
    """(8192, 3) float32 unit normals, index ``e * 128 + a``."""
    th = np.radians((np.arange(N_ELEVATION) + 0.5) * STEP_DEG)
    ph = np.radians((np.arange(N_AZIMUTH) + 0.5) * STEP_DEG)
    T, F = np.meshgrid(th, ph, indexing="ij")
    n = np.stack([np.sin(T) * np.cos(F), np.sin(T) * np.sin(F), np.cos(T)], axis=-1)
    return n.reshape(-1, 3).astype(np.float32)


def quantize(n: np.ndarray) -> np.ndarray:
    """Index (uint16) of the table cell containing each normal (..., 3).
    A zero vector maps to entry 0."""
    n = np.asarray(n, dtype=np.float64)
    r = np.linalg.norm(n, axis=-1)
    z = np.divide(n[..., 2], r, out=np.ones_like(r), where=r > 0)
    th = np.degrees(np.arccos(np.clip(z, -1.0, 1.0)))
    ph = np.degrees(np.arctan2(n[..., 1], n[..., 0])) % 360.0
    e = np.clip(np.floor(th / STEP_DEG).astype(np.int64), 0, N_ELEVATION - 1)
    a = np.floor(ph / STEP_DEG).astype(np.int64) % N_AZIMUTH
    return (e * N_AZIMUTH + a).astype(np.uint16)


def bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``tex`` (rows = y, columns = x, C channels) at
    texel-centre coordinates; reads texels floor(x), floor(x)+1 (and y).
    Coordinates must lie in [0, width-1] x [0, height-1]."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    H, W = tex.shape[:2]
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 1)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    t = tex.astype(np.float64, copy=False)
    return ((1 - fx) * (1 - fy) * t[y0, x0] + fx * (1 - fy) * t[y0, x1]
            + (1 - fx) * fy * t[y1, x0] + fx * fy * t[y1, x1])


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between two (not necessarily unit) vector arrays."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    a = np.divide(a, na, out=np.zeros_like(a), where=na > 0)
    b = np.divide(b, nb, out=np.zeros_like(b), where=nb > 0)
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1)))


def rms(angles: np.ndarray, weights: np.ndarray) -> float:
    """Weighted RMS; 0 when the total weight is 0."""
    w = float(np.sum(weights))
    return math.sqrt(float(np.sum(weights * angles ** 2)) / w) if w > 0 else 0.0


# --------------------------------------------------------------------------
# per-patch measurement


def sample_count(W: int, H: int, least: int, cap: int) -> int:
    """SAE samples per direction of a ``W x H``-texel patch: at least four
    per texel, no fewer than ``least``, no more than ``cap``."""
    return int(min(cap, max(least, 4 * max(W, H))))


def sample_axes(domain, n: int):
    """The u and v values of ``patch_samples``' grid (flat samples are u-major)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    return u0 + (np.arange(n) + 0.5) / n * (u1 - u0), v0 + (np.arange(n) + 0.5) / n * (v1 - v0)


def patch_samples(s, domain, n: int):
    """The SAE samples of one patch: cell midpoints of ``n x n`` cells over
    its domain rectangle.  Returns flat (U, V), the exact unit normals
    there (N, 3) and the area weights ``|Su x Sv| du dv`` (N,)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    us, vs = sample_axes(domain, n)
    D = surface_derivs_grid(s, us, vs, 1, mixed=False)
    area = np.linalg.norm(np.cross(D[1, 0], D[0, 1]), axis=-1) * ((u1 - u0) / n) * ((v1 - v0) / n)
    U, V = np.meshgrid(us, vs, indexing="ij")
    U, V = U.ravel(), V.ravel()
    a0, a1, b0, b1 = s.domain
    if a0 <= us[0] and us[-1] <= a1 and b0 <= vs[0] and vs[-1] <= b1:
        # the grid's own derivatives: the bits of surface_normals' scattered
        # evaluation (which would clip nothing here) without evaluating the points twice
        normals = normals_from_derivs(s, U, V, D[1, 0].reshape(-1, 3), D[0, 1].reshape(-1, 3))
    else:
        normals = surface_normals(s, U, V)
    return U, V, normals, area.ravel()


def pad(tex: np.ndarray, gutter: int) -> np.ndarray:
    """A patch texture (H, W, C) with ``gutter`` replicated border texels, as the atlas stores it."""
    return np.pad(tex, ((gutter, gutter), (gutter, gutter), (0, 0)), mode="edge")


def read_back(padded: np.ndarray, tc: np.ndarray, gutter: int) -> np.ndarray:
    """Bilinear lookup of a ``pad``-ded patch texture at texel-centre
    coordinates ``tc`` (N, 2) of the texture proper.  Coordinates are
    clamped into the gutter (t may overshoot the rectangle slightly); there
    the lookup reads exactly the texels it reads on the packed atlas."""
    return bilinear(padded, *_gutter_coords(padded, tc, gutter))


def _gutter_coords(padded: np.ndarray, tc: np.ndarray, gutter: int):
    """``read_back``'s coordinates on the padded texture, clamped into the gutter."""
    H, W = padded.shape[0] - 2 * gutter, padded.shape[1] - 2 * gutter
    x = gutter + np.clip(tc[:, 0], -gutter, W - 1 + gutter - 1e-9)
    y = gutter + np.clip(tc[:, 1], -gutter, H - 1 + gutter - 1e-9)
    return x, y


def texture_sq(exact: np.ndarray, w: np.ndarray, tc: np.ndarray, tex: np.ndarray, gutter: int,
               table: np.ndarray) -> tuple[float, float]:
    """``sum(w * angle**2)`` of one patch texture (H, W, 3) float64 at its SAE
    samples (exact normals, weights, texel-centre coordinates ``tc``), read
    back as the atlas ships it: float16 (hardware filtering) and through the
    index map's ``table`` (software shading)."""
    padded = pad(tex, gutter)
    x, y = _gutter_coords(padded, tc, gutter)
    exact = np.ascontiguousarray(exact, dtype=np.float64)
    half = padded.astype(np.float16)
    # compiled: the same per-sample bits as angle_deg(exact, read_back(t, tc, gutter)); the index
    # map quantizes the float16 normals (what a 2.3 pack stores and derives it from)
    return tuple(float(np.sum(w * np.degrees(readback_angles(np.ascontiguousarray(t, dtype=np.float64),
                                                             x, y, exact)) ** 2))
                 for t in (half, table[quantize(half.astype(np.float64))]))


def area_rms(sq: dict, area: np.ndarray) -> tuple[dict, dict]:
    """Per-patch sums ``sum(w * angle**2)`` and weights -> ({name: (P,) RMS
    degrees per patch}, {name: area-weighted RMS of the model})."""
    tot = float(area.sum())
    patch = {k: np.sqrt(np.divide(v, area, out=np.zeros(len(area)), where=area > 0)) for k, v in sq.items()}
    model = {k: (math.sqrt(float(v.sum()) / tot) if tot > 0 else 0.0) for k, v in sq.items()}
    return patch, model
