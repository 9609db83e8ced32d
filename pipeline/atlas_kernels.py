"""Compiled (numba) kernels of the atlas stage's bake and its SAE read-back.

Per patch the bake inverts the texture surface's bilinear image at every
texel and reads the shipped texture back at every SAE sample (at least four
per texel).  In numpy both were passes over arrays of (point, cell) pairs or
samples with a temporary per operation: on the wheel rim ``invert_grid`` took
1.5 s and the read-back 1.3 s of a 6 s stage.  The kernels do the same
arithmetic in the same order per element, so their results are the numpy
code's bits, atan2 excepted: the kernels' is the C library's, numpy's the
CPU's (SVML on AVX-512 machines, 1 ulp off on 8 % of arguments), so the
test's reference takes libm's (``tests/test_atlas.py`` keeps the numpy
versions as the reference and compares them on real patches).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["invert_cells", "readback_angles"]


@njit(cache=True, error_model="numpy")
def _clip(x, lo, hi):
    # np.clip's semantics, NaN included (it stays NaN)
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@njit(cache=True, error_model="numpy")
def invert_cells(grid, pts):
    """Grid coordinates (ga, gb) whose piecewise bilinear image of ``grid``
    ((n+1, n+1, 2)) is each point of ``pts`` ((M, 2)): the lowest-index cell
    (i * n + j) whose box holds the point and where 20 clipped Newton steps
    from the cell's centre land inside it; points in no cell take the
    nearest grid vertex (the first of equals)."""
    n = grid.shape[0] - 1
    M = pts.shape[0]
    ga = np.empty(M)
    gb = np.empty(M)
    for m in range(M):
        qx, qy = pts[m, 0], pts[m, 1]
        hit = False
        for ci in range(n * n):
            i, j = ci // n, ci % n
            Ax, Ay = grid[i, j, 0], grid[i, j, 1]
            Bx, By = grid[i + 1, j, 0], grid[i + 1, j, 1]
            Cx, Cy = grid[i + 1, j + 1, 0], grid[i + 1, j + 1, 1]
            Dx, Dy = grid[i, j + 1, 0], grid[i, j + 1, 1]
            if qx < min(min(Ax, Bx), min(Cx, Dx)) - 1e-9 or qx > max(max(Ax, Bx), max(Cx, Dx)) + 1e-9:
                continue
            if qy < min(min(Ay, By), min(Cy, Dy)) - 1e-9 or qy > max(max(Ay, By), max(Cy, Dy)) + 1e-9:
                continue
            a = 0.5
            b = 0.5
            for _ in range(20):
                f0 = (1 - a) * (1 - b) * Ax + a * (1 - b) * Bx + a * b * Cx + (1 - a) * b * Dx - qx
                f1 = (1 - a) * (1 - b) * Ay + a * (1 - b) * By + a * b * Cy + (1 - a) * b * Dy - qy
                fa0 = (1 - b) * (Bx - Ax) + b * (Cx - Dx)
                fa1 = (1 - b) * (By - Ay) + b * (Cy - Dy)
                fb0 = (1 - a) * (Dx - Ax) + a * (Cx - Bx)
                fb1 = (1 - a) * (Dy - Ay) + a * (Cy - By)
                det = fa0 * fb1 - fa1 * fb0
                if not abs(det) > 1e-300:
                    det = 1e-300
                da = (f0 * fb1 - f1 * fb0) / det
                db = (fa0 * f1 - fa1 * f0) / det
                a = _clip(a - da, -0.5, 1.5)
                b = _clip(b - db, -0.5, 1.5)
            f0 = (1 - a) * (1 - b) * Ax + a * (1 - b) * Bx + a * b * Cx + (1 - a) * b * Dx - qx
            f1 = (1 - a) * (1 - b) * Ay + a * (1 - b) * By + a * b * Cy + (1 - a) * b * Dy - qy
            eps = 1e-7
            if (a >= -eps and a <= 1 + eps and b >= -eps and b <= 1 + eps
                    and abs(f0) < 1e-7 and abs(f1) < 1e-7):
                ga[m] = i + _clip(a, 0.0, 1.0)
                gb[m] = j + _clip(b, 0.0, 1.0)
                hit = True
                break
        if not hit:
            best = -1
            bd = 0.0
            for k in range((n + 1) * (n + 1)):
                dx = qx - grid[k // (n + 1), k % (n + 1), 0]
                dy = qy - grid[k // (n + 1), k % (n + 1), 1]
                d = dx * dx + dy * dy
                if best < 0 or d < bd:
                    best, bd = k, d
            ga[m] = best // (n + 1)
            gb[m] = best % (n + 1)
    return ga, gb


@njit(cache=True, error_model="numpy")
def readback_angles(tex, x, y, exact):
    """Angles (radians) between ``exact`` ((N, 3)) and the bilinear lookup of
    ``tex`` ((H, W, 3) float64) at texel-centre coordinates (x, y), as
    ``sae.angle_deg(exact, sae.bilinear(tex, x, y))`` before its degrees:
    both vectors normalized (a zero one stays zero), 2 atan2(|a-b|, |a+b|)."""
    H, W = tex.shape[0], tex.shape[1]
    N = x.shape[0]
    out = np.empty(N)
    for k in range(N):
        x0 = min(max(int(np.floor(x[k])), 0), W - 1)
        y0 = min(max(int(np.floor(y[k])), 0), H - 1)
        x1 = min(x0 + 1, W - 1)
        y1 = min(y0 + 1, H - 1)
        fx = x[k] - x0
        fy = y[k] - y0
        b0 = ((1 - fx) * (1 - fy) * tex[y0, x0, 0] + fx * (1 - fy) * tex[y0, x1, 0]
              + (1 - fx) * fy * tex[y1, x0, 0] + fx * fy * tex[y1, x1, 0])
        b1 = ((1 - fx) * (1 - fy) * tex[y0, x0, 1] + fx * (1 - fy) * tex[y0, x1, 1]
              + (1 - fx) * fy * tex[y1, x0, 1] + fx * fy * tex[y1, x1, 1])
        b2 = ((1 - fx) * (1 - fy) * tex[y0, x0, 2] + fx * (1 - fy) * tex[y0, x1, 2]
              + (1 - fx) * fy * tex[y1, x0, 2] + fx * fy * tex[y1, x1, 2])
        a0, a1, a2 = exact[k, 0], exact[k, 1], exact[k, 2]
        na = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        nb = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
        if na > 0:
            a0, a1, a2 = a0 / na, a1 / na, a2 / na
        else:
            a0, a1, a2 = 0.0, 0.0, 0.0
        if nb > 0:
            b0, b1, b2 = b0 / nb, b1 / nb, b2 / nb
        else:
            b0, b1, b2 = 0.0, 0.0, 0.0
        d0, d1, d2 = a0 - b0, a1 - b1, a2 - b2
        s0, s1, s2 = a0 + b0, a1 + b1, a2 + b2
        out[k] = 2.0 * np.arctan2(np.sqrt(d0 * d0 + d1 * d1 + d2 * d2), np.sqrt(s0 * s0 + s1 * s1 + s2 * s2))
    return out
