"""Cameras, camera paths, and the per-patch view terms of a frame.

``view_errors`` turns the pixel tolerance into the geometric error each patch
may have (step 1 of a frame) and culls patches outside the frustum or facing
away (step 3), all vectorized over patches from the bounding spheres and
normal cones of the ``.nmpack``.

Example::

    cam = auto_camera(scene.bounds, (1024, 768), fov_deg=35)
    v = view_errors(cam, scene.spheres, scene.cones, scene.two_sided, pixel_error=0.67)
    v.error[v.visible]

Contributor notes:

* The distance of a patch is that of its nearest visible point
  (``nearest.nearest_visible``, a lower bound from a coarse proxy of the
  surface), at least that of its bounding sphere's nearest point and at
  least the near plane: conservative, a patch never gets more error than
  its nearest visible point allows. The sphere alone put the eye inside
  3-27 patch spheres in every held-out close-up, and those patches were
  asked for errors at the near plane.
* Normal-mapped shading hides errors along the view direction; the visible
  error is the geometric error times sin(alpha), the largest sine of the
  angle between the view ray and a normal of the cone (widened by the
  angle the sphere subtends).  ``min_sin`` (0.1) caps the relaxation at
  10x: a patch seen exactly head-on would otherwise get any error at all,
  and its outline against neighbours would then show.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from nmcompile.errors import BadInputError, OptionsError


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; ``fov_deg`` is the vertical field of view."""

    eye: tuple
    target: tuple
    up: tuple = (0.0, 0.0, 1.0)
    fov_deg: float = 35.0
    width: int = 1024
    height: int = 768
    near: float = 1e-3
    far: float = 1e4

    def validate(self) -> None:
        if not (0.5 <= self.fov_deg <= 170):
            raise OptionsError("preview: --fov must be between 0.5 and 170 degrees")
        if not (8 <= self.width <= 8192 and 8 <= self.height <= 8192):
            raise OptionsError("preview: --size must be between 8x8 and 8192x8192")
        f = np.asarray(self.target, float) - np.asarray(self.eye, float)
        scale = max(1.0, float(np.abs(self.eye).max()), float(np.abs(self.target).max()))
        if not np.linalg.norm(f) > 1e-9 * scale:  # round-off of an interpolated path counts as the same point
            raise OptionsError("preview: the eye and the target are the same point")
        if np.linalg.norm(np.cross(f, np.asarray(self.up, float))) < 1e-9 * np.linalg.norm(f):
            raise OptionsError("preview: the up vector is parallel to the view direction")

    def basis(self):
        """Right, true up, forward unit vectors."""
        f = np.asarray(self.target, float) - np.asarray(self.eye, float)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, float))
        r /= np.linalg.norm(r)
        return r, np.cross(r, f), f

    def view_matrix(self) -> np.ndarray:
        r, u, f = self.basis()
        e = np.asarray(self.eye, float)
        M = np.eye(4)
        M[0, :3], M[1, :3], M[2, :3] = r, u, -f
        M[:3, 3] = -M[:3, :3] @ e
        return M

    def projection(self) -> np.ndarray:
        t = 1.0 / np.tan(np.radians(self.fov_deg) / 2)
        a = self.width / self.height
        n, f = self.near, self.far
        P = np.zeros((4, 4))
        P[0, 0], P[1, 1] = t / a, t
        P[2, 2], P[2, 3] = (f + n) / (n - f), 2 * f * n / (n - f)
        P[3, 2] = -1.0
        return P

    def with_depth_range(self, centre, radius) -> "Camera":
        """Near and far planes that hold a sphere (depth precision)."""
        d = float(np.dot(np.asarray(centre) - np.asarray(self.eye), self.basis()[2]))
        far = max(d + radius * 1.01, radius * 1e-3)
        near = max(d - radius * 1.01, far * 1e-4)
        return Camera(self.eye, self.target, self.up, self.fov_deg, self.width, self.height, near, far)


def auto_camera(bounds, size=(1024, 768), fov_deg: float = 35.0,
                direction=(1.0, -1.6, 0.9), up=(0.0, 0.0, 1.0), points=None, fill: float = 0.9) -> Camera:
    """A camera looking from ``direction`` that frames the model.

    With ``points`` (the model's framing points, ``Scene.proxy.framing_points``)
    the view is centred on their image and the eye comes as close as lets
    them all fit ``fill`` of the image's width or height, whichever binds
    (held-out models framed by their bounding sphere filled about 40 %).
    Without, the whole bounding sphere is framed."""
    centre, radius = bounds
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    half = np.radians(fov_deg) / 2
    half = min(half, np.arctan(np.tan(half) * size[0] / size[1]))
    dist = radius / np.sin(half) * 1.02
    eye = np.asarray(centre) + d * dist
    cam = Camera(tuple(eye), tuple(centre), tuple(up), fov_deg, int(size[0]), int(size[1]))
    if points is not None and len(points) and 0 < fill <= 1:
        cam = _fit(cam, np.asarray(points, float), d, fill)
    return cam.with_depth_range(centre, radius)


def _fit(cam: Camera, X: np.ndarray, d: np.ndarray, fill: float) -> Camera:
    """The eye along ``d`` from a target, as near as keeps every point
    within ``fill`` of the half-widths; the target re-centred on the
    points' image (twice: the centring moves the depths a little)."""
    ty = np.tan(np.radians(cam.fov_deg) / 2)
    tx = ty * cam.width / cam.height
    R, U, _ = cam.basis()
    target = np.asarray(cam.target, float)
    for _ in range(3):
        q = X - target
        depth_off = q @ d  # towards the eye
        a, b = q @ R, q @ U
        D = float(np.max(depth_off + np.maximum(np.abs(a) / (fill * tx), np.abs(b) / (fill * ty))))
        depth = D - depth_off
        if not np.all(depth > 0):
            break
        xa, yb = a / depth, b / depth  # image coordinates, tan units
        shift = 0.5 * (xa.max() + xa.min()), 0.5 * (yb.max() + yb.min())
        # move the target (and the eye with it) so the image's box is centred
        target = target + R * shift[0] * D + U * shift[1] * D
    q = X - target
    depth_off = q @ d
    D = float(np.max(depth_off + np.maximum(np.abs(q @ R) / (fill * tx), np.abs(q @ U) / (fill * ty))))
    return Camera(tuple(target + d * D), tuple(target), cam.up, cam.fov_deg, cam.width, cam.height)


@dataclass
class ViewTerms:
    visible: np.ndarray  # (P,) bool
    error: np.ndarray  # (P,) geometric error allowed, mm (inf where culled)
    distance: np.ndarray  # (P,) distance to the sphere's nearest point
    pixel_size: np.ndarray  # (P,) mm per pixel at that distance
    sin_alpha: np.ndarray  # (P,) visible-error factor (1 for per-vertex shading)
    frustum_culled: int = 0
    backface_culled: int = 0


def view_errors(cam: Camera, spheres, cones, two_sided, pixel_error: float,
                normal_mapped: bool = False, min_sin: float = 0.1, nearest=None) -> ViewTerms:
    """Allowed error per patch and the visible set (steps 1 and 3 of a frame).

    nearest: (P,) a lower bound of the distance of each patch's visible
    points (``nearest.nearest_visible``; inf: none can be in view, the patch
    is frustum-culled): the distance the error comes from where it is
    farther than the sphere's nearest point."""
    if not (pixel_error > 0):
        raise OptionsError("preview: --pixel-error must be positive")
    c, r = spheres[:, :3], spheres[:, 3]
    eye = np.asarray(cam.eye, float)
    R, U, F = cam.basis()
    rel = c - eye
    # frustum: the sphere against the four side planes and near/far
    ty = np.tan(np.radians(cam.fov_deg) / 2)
    tx = ty * cam.width / cam.height
    z = rel @ F
    x = rel @ R
    y = rel @ U
    inside = (z + r > cam.near) & (z - r < cam.far)
    for t, comp in ((tx, x), (ty, y)):
        k = 1.0 / np.sqrt(1 + t * t)  # plane normals (+-1, -t) normalized
        inside &= (comp - t * z) * k < r
        inside &= (-comp - t * z) * k < r
    # back faces: every normal of the cone looks away from every point of the sphere
    dist_c = np.linalg.norm(rel, axis=1)
    w = -rel / np.maximum(dist_c, 1e-300)[:, None]  # towards the eye
    phi = np.arccos(np.clip(np.einsum("ij,ij->i", cones[:, :3], w), -1, 1))
    gamma = np.where(dist_c > r, np.arcsin(np.clip(r / np.maximum(dist_c, 1e-300), 0, 1)), np.pi)
    back = (phi > np.pi / 2 + cones[:, 3] + gamma) & ~np.asarray(two_sided, bool)
    visible = inside & ~back
    if nearest is not None:  # no part of the patch's proxy in view: it cannot be seen
        nearest = np.asarray(nearest, float)
        inside &= np.isfinite(nearest)
        visible = inside & ~back
    dist = np.maximum(dist_c - r, cam.near)
    if nearest is not None:
        dist = np.where(np.isfinite(nearest), np.maximum(dist, nearest), dist)
    pix = 2 * dist * ty / cam.height
    if normal_mapped:
        # angles between view ray and cone normals span [phi - b, phi + b]
        b = cones[:, 3] + np.where(np.isfinite(gamma), gamma, np.pi)
        lo, hi = np.clip(phi - b, 0, np.pi), np.clip(phi + b, 0, np.pi)
        s = np.where((lo <= np.pi / 2) & (hi >= np.pi / 2), 1.0, np.maximum(np.sin(lo), np.sin(hi)))
        s = np.maximum(s, min_sin)
    else:
        s = np.ones(len(r))
    err = np.where(visible, pixel_error * pix / s, np.inf)
    return ViewTerms(visible=visible, error=err, distance=dist, pixel_size=pix, sin_alpha=s,
                     frustum_culled=int((~inside).sum()), backface_culled=int((inside & back).sum()))


MAX_PATH_FRAMES = 100_000  # ~28 min at 60 fps; a million frames is a typo, not a flight


def load_path(path, bounds, size, fov_deg) -> list[Camera]:
    """Cameras of a path file.

    ``{"frames": 60, "relative": true, "keyframes": [{"eye": [..], "target": [..], "up": [..], "fov": 35}, ...]}``:
    keyframes are spread evenly over ``frames`` frames and interpolated
    linearly; with ``relative`` the coordinates are in model radii from the
    model's centre (so one path fits any model).

    Every interpolated camera is checked (finite, eye away from target, up
    not along the view, fov in range): a bad one is a BadInputError naming
    the file and the frame, never a blank frame.
    """
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        if not isinstance(doc, dict) or not isinstance(doc.get("keyframes"), list):
            raise ValueError("expected an object with a list of keyframes")
        keys = doc["keyframes"]
        frames = doc.get("frames", len(keys))
        if isinstance(frames, bool) or not isinstance(frames, (int, float)) or not np.isfinite(frames) \
                or frames != int(frames):
            raise ValueError(f"frames must be a whole number, got {json.dumps(frames)}")
        frames = int(frames)
        relative = bool(doc.get("relative", False))
        if len(keys) < 1 or frames < 1:
            raise ValueError("needs at least one keyframe and one frame")
        if frames > MAX_PATH_FRAMES or len(keys) > MAX_PATH_FRAMES:
            raise ValueError(f"{max(frames, len(keys)):,} frames or keyframes, more than the {MAX_PATH_FRAMES:,} "
                             "a path may have")
        centre, radius = bounds
        E, T, Up, Fov = [], [], [], []
        for k in keys:
            e = np.asarray(k["eye"], float)
            t = np.asarray(k.get("target", [0, 0, 0] if relative else centre), float)
            if e.shape != (3,) or t.shape != (3,):
                raise ValueError("eye and target need three numbers")
            if relative:
                e, t = centre + e * radius, centre + t * radius
            E.append(e)
            T.append(t)
            Up.append(np.asarray(k.get("up", [0, 0, 1]), float))
            Fov.append(float(k.get("fov", fov_deg)))
    except FileNotFoundError:
        raise BadInputError(f"{path}: no such camera path file") from None
    except RecursionError:
        raise BadInputError(f"{path}: not a camera path (JSON nested too deeply)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise BadInputError(f"{path}: not a camera path ({' '.join(str(exc).split())})") from None
    E, T, Up, Fov = map(np.asarray, (E, T, Up, Fov))
    if Up.ndim != 2 or Up.shape[1] != 3:
        raise BadInputError(f"{path}: not a camera path (up needs three numbers)")
    bad = ~np.isfinite(np.concatenate([E, T, Up, Fov[:, None]], axis=1)).all(axis=1)
    if bad.any():
        raise BadInputError(f"{path}: keyframe {int(np.argmax(bad))}: eye, target, up and fov must be finite numbers")
    pos = np.linspace(0, len(keys) - 1, frames) if frames > 1 else np.zeros(1)
    i0 = np.minimum(np.floor(pos).astype(int), len(keys) - 1)
    i1 = np.minimum(i0 + 1, len(keys) - 1)
    a = (pos - i0)[:, None]
    cams = []
    for j in range(frames):
        lerp = lambda X: (1 - a[j]) * X[i0[j]] + a[j] * X[i1[j]]  # noqa: E731
        fov = float((1 - a[j, 0]) * Fov[i0[j]] + a[j, 0] * Fov[i1[j]])
        cam = Camera(tuple(lerp(E)), tuple(lerp(T)), tuple(lerp(Up)), fov, int(size[0]), int(size[1]))
        if not np.isfinite(np.concatenate([cam.eye, cam.target, cam.up, [cam.fov_deg]])).all():
            raise BadInputError(f"{path}: frame {j}: eye, target, up and fov must be finite numbers")
        try:
            cam.validate()
        except OptionsError as exc:
            raise BadInputError(f"{path}: frame {j}: {str(exc).removeprefix('preview: ')}") from None
        cams.append(cam.with_depth_range(*bounds))
    return cams
