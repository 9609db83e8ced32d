"""The nearest point of each patch that the camera can see: the distance its error comes from.

A patch's bounding sphere is a poor stand-in for it close up: with the eye
inside the sphere, its nearest point is behind the eye, the distance falls
to the near plane, and a 318 mm patch 50 mm away was asked for 2e-5 mm
(a held-out close-up ran 15 minutes without a frame). So every patch also
gets a proxy: its surface on a coarse grid over the trim box
(``ProxyOptions.cells`` x ``cells`` cells, two triangles each), and the
proxy's sag, the largest distance between a cell's surface centre and the
centre of its bilinear quad, doubled. Per frame, ``nearest_visible`` takes
the proxy triangles that can be in view (not wholly behind the near plane,
not wholly beyond one side plane of the frustum) and, for each, the larger
of its distance from the eye and its nearest vertex depth: no point of the
triangle is nearer than that, and no visible point is nearer than the near
plane. The least over a patch's triangles, less its sag, bounds the
distance of every visible point of the patch from below; a patch none of
whose triangles can be in view is culled (tighter than its sphere).

The grid covers the untrimmed surface of the trim box, which holds the
trimmed face: a bound for the face too, conservative where the trim cuts
much away.  The grid points inside the trim loops and the Seam Graph's
points are the model's *framing points* (``auto_camera`` fits them on
screen).

Example::

    proxy = patch_proxy(scene.geometry, scene.patches["domain"], loops_uv, loop_offsets, loop_patch)
    d = nearest_visible(cam, proxy)   # (P,) mm, inf where no proxy triangle is in view

Contributor notes:

* Point samples with a cover radius (half a cell's 3D diagonal) were the
  first try: on a 318 mm patch an 8 x 8 grid gives a radius of ~28 mm, so
  any eye closer than that fell back to the near plane. Triangles with
  their sag measure the same grid to the surface's curvature instead of its
  size (0 on planes).
* Both kernels are compiled (numba): the distance runs every frame over
  about 128 triangles per patch (129k on the car body, ~1 ms).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from nmcompile.errors import OptionsError
from nmcompile.nurbs import surface_points_grid


@dataclass(frozen=True)
class ProxyOptions:
    """cells: grid cells per parameter direction of a patch's proxy (8: 128
    triangles a patch; the sag falls as 1/cells^2)."""

    cells: int = 8

    def validate(self) -> None:
        if not (1 <= self.cells <= 64):
            raise OptionsError("preview: proxy cells must be in 1..64")


@dataclass
class PatchProxy:
    triangles: np.ndarray  # (T, 3, 3) float64, grouped by patch
    offsets: np.ndarray  # (P + 1,) int64: patch i's triangles are triangles[offsets[i]:offsets[i + 1]]
    sag: np.ndarray  # (P,) mm the surface may lie off its proxy
    framing_points: np.ndarray  # (N, 3) grid points inside the trim, and the loops' points
    size: np.ndarray | None = None  # (P,) the patch's bounding-sphere radius, mm

    @property
    def margin(self) -> np.ndarray:
        """The sag, and 1e-3 of the patch's size on top: a surface that
        bulges between the sag's samples still counts as in view."""
        return self.sag + (0.0 if self.size is None else 1e-3 * self.size)


def patch_proxy(surfaces, domain, loop_uv, loop_offsets, loop_patch,
                options: ProxyOptions = ProxyOptions()) -> PatchProxy:
    """The proxy of every patch: ``surfaces`` (P ``nurbs.Surface``), ``domain``
    (P, 4) u0, u1, v0, v1 of each trim box, and the finest trim loops (CSR
    ``loop_uv`` (N, 2) over ``loop_offsets``, ``loop_patch`` per loop, sorted)."""
    options.validate()
    P = len(surfaces)
    n = options.cells
    t = np.linspace(0.0, 1.0, n + 1)
    tm = (np.arange(n) + 0.5) / n
    grids = np.empty((P, n + 1, n + 1, 3))
    sag = np.zeros(P)
    uv = np.empty((P, n + 1, n + 1, 2))
    for i, s in enumerate(surfaces):  # one grid evaluation per patch
        u0, u1, v0, v1 = (float(x) for x in domain[i])
        u, v = u0 + (u1 - u0) * t, v0 + (v1 - v0) * t
        X = surface_points_grid(s, u, v)
        C = surface_points_grid(s, u0 + (u1 - u0) * tm, v0 + (v1 - v0) * tm)
        bilinear = 0.25 * (X[:-1, :-1] + X[1:, :-1] + X[:-1, 1:] + X[1:, 1:])
        sag[i] = 2.0 * float(np.linalg.norm(C - bilinear, axis=-1).max()) if n else 0.0
        grids[i] = X
        uv[i, ..., 0], uv[i, ..., 1] = np.meshgrid(u, v, indexing="ij")
    a, b = grids[:, :-1, :-1], grids[:, 1:, :-1]
    c, d = grids[:, 1:, 1:], grids[:, :-1, 1:]
    tri = np.stack([np.stack([a, b, c], -2), np.stack([a, c, d], -2)], 3)  # (P, n, n, 2, 3, 3)
    tri = tri.reshape(P, -1, 3, 3).reshape(-1, 3, 3)
    offsets = np.arange(P + 1, dtype=np.int64) * (2 * n * n)
    # framing points: the grid inside the trim, and the loops themselves
    first = np.searchsorted(loop_patch, np.arange(P + 1), side="left").astype(np.int64)
    inside = _inside_loops(uv.reshape(P, -1, 2), np.ascontiguousarray(loop_uv, np.float64),
                           np.asarray(loop_offsets, np.int64), first)
    return PatchProxy(triangles=np.ascontiguousarray(tri), offsets=offsets, sag=sag,
                      framing_points=grids.reshape(P, -1, 3)[inside])


def scene_proxy(scene, options: ProxyOptions = ProxyOptions()) -> PatchProxy:
    """``patch_proxy`` of a ``Scene``, against the Seam Graph's finest loops."""
    from nmcompile.seamcut import cut

    cu = cut(scene.seam, 0.0)
    proxy = patch_proxy(scene.geometry, scene.patches["domain"], cu["uv"], cu["loop_offsets"], cu["loop_patch"],
                        options)
    proxy.framing_points = np.concatenate([proxy.framing_points, np.asarray(cu["xyz"], np.float64)])
    proxy.size = np.asarray(scene.spheres[:, 3], np.float64)
    return proxy


def nearest_visible(cam, proxy: PatchProxy) -> np.ndarray:
    """(P,) a lower bound of the distance from the eye of every point of the
    patch that can be in view, at least ``cam.near``; inf where no proxy
    triangle, widened by its margin (``PatchProxy.margin``), is in view:
    the patch cannot be seen."""
    R, U, F = cam.basis()
    ty = np.tan(np.radians(cam.fov_deg) / 2)
    tx = ty * cam.width / cam.height
    frame = np.stack([np.asarray(cam.eye, float), R, U, F])
    return _nearest(proxy.triangles, proxy.offsets, proxy.margin, frame, float(tx), float(ty), float(cam.near))


@nb.njit(cache=True, error_model="numpy")
def _inside_loops(uv, loop_uv, loop_offsets, first_loop):
    """(P, M) bool: even-odd of each patch's grid points against its loops."""
    P, M = uv.shape[0], uv.shape[1]
    out = np.zeros((P, M), np.bool_)
    for i in range(P):
        for k in range(M):
            x, y = uv[i, k, 0], uv[i, k, 1]
            odd = False
            for lo in range(first_loop[i], first_loop[i + 1]):
                a, b = loop_offsets[lo], loop_offsets[lo + 1]
                for j in range(a, b):
                    j2 = j + 1 if j + 1 < b else a  # closed: last back to first
                    ax, ay = loop_uv[j, 0], loop_uv[j, 1]
                    bx, by = loop_uv[j2, 0], loop_uv[j2, 1]
                    if (ay > y) != (by > y):
                        if x < ax + (y - ay) * (bx - ax) / (by - ay):
                            odd = not odd
            out[i, k] = odd
    return out


@nb.njit(cache=True, error_model="numpy")
def _point_triangle(px, py, pz, T):
    """Distance from p to triangle T (3, 3) (Ericson, Real-Time Collision Detection 5.1.5), in scalars."""
    ax, ay, az = T[0, 0], T[0, 1], T[0, 2]
    abx, aby, abz = T[1, 0] - ax, T[1, 1] - ay, T[1, 2] - az
    acx, acy, acz = T[2, 0] - ax, T[2, 1] - ay, T[2, 2] - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    s, t = 0.0, 0.0  # the closest point is a + s ab + t ac
    if d1 <= 0.0 and d2 <= 0.0:
        pass
    else:
        bpx, bpy, bpz = px - T[1, 0], py - T[1, 1], pz - T[1, 2]
        d3 = abx * bpx + aby * bpy + abz * bpz
        d4 = acx * bpx + acy * bpy + acz * bpz
        cpx, cpy, cpz = px - T[2, 0], py - T[2, 1], pz - T[2, 2]
        d5 = abx * cpx + aby * cpy + abz * cpz
        d6 = acx * cpx + acy * cpy + acz * cpz
        vc = d1 * d4 - d3 * d2
        vb = d5 * d2 - d1 * d6
        va = d3 * d6 - d5 * d4
        if d3 >= 0.0 and d4 <= d3:
            s = 1.0
        elif vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
            s = d1 / (d1 - d3)
        elif d6 >= 0.0 and d5 <= d6:
            t = 1.0
        elif vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
            t = d2 / (d2 - d6)
        elif va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
            w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
            s, t = 1.0 - w, w
        else:
            den = va + vb + vc
            if den > 0.0:  # else degenerate: a point or a segment, take a
                s, t = vb / den, vc / den
    ex = apx - s * abx - t * acx
    ey = apy - s * aby - t * acy
    ez = apz - s * abz - t * acz
    return np.sqrt(ex * ex + ey * ey + ez * ez)


@nb.njit(cache=True, error_model="numpy")
def _nearest(tri, offsets, margin, frame, tx, ty, near):
    P = len(offsets) - 1
    ex, ey, ez = frame[0, 0], frame[0, 1], frame[0, 2]
    kx = 1.0 / np.sqrt(1.0 + tx * tx)
    ky = 1.0 / np.sqrt(1.0 + ty * ty)
    out = np.full(P, np.inf)
    z = np.empty(3)
    x = np.empty(3)
    y = np.empty(3)
    for i in range(P):
        r = margin[i]
        best = np.inf
        for t in range(offsets[i], offsets[i + 1]):
            for k in range(3):
                qx, qy, qz = tri[t, k, 0] - ex, tri[t, k, 1] - ey, tri[t, k, 2] - ez
                x[k] = qx * frame[1, 0] + qy * frame[1, 1] + qz * frame[1, 2]
                y[k] = qx * frame[2, 0] + qy * frame[2, 1] + qz * frame[2, 2]
                z[k] = qx * frame[3, 0] + qy * frame[3, 1] + qz * frame[3, 2]
            zmin = min(z[0], z[1], z[2])
            if max(z[0], z[1], z[2]) + r < near:
                continue  # wholly behind the near plane
            out_side = False
            for sx in (1.0, -1.0):  # the four side planes, each widened by the margin
                if min((sx * x[0] - tx * z[0]) * kx, (sx * x[1] - tx * z[1]) * kx,
                       (sx * x[2] - tx * z[2]) * kx) > r:
                    out_side = True
                if min((sx * y[0] - ty * z[0]) * ky, (sx * y[1] - ty * z[1]) * ky,
                       (sx * y[2] - ty * z[2]) * ky) > r:
                    out_side = True
            if out_side:
                continue
            d = max(_point_triangle(ex, ey, ez, tri[t]), zmin) - r
            if d < best:
                best = d
        if best < np.inf:
            out[i] = max(best, near)
    return out
