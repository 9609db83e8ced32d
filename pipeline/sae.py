"""Signal approximation error (SAE) and the 8,192-entry normal table.

Used by the atlas stage (and the report / benchmarks).  No stage of its own.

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
  samples of each patch.

Example::

    from nmcompile.sae import normal_table, quantize, bilinear, angle_deg
    idx = quantize(normals)          # uint16
    back = normal_table()[idx]       # within QUANT_BOUND_DEG of normals
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["N_AZIMUTH", "N_ELEVATION", "STEP_DEG", "QUANT_BOUND_DEG", "normal_table", "quantize",
           "bilinear", "angle_deg", "rms"]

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
