"""three.js in headless Chromium: the frame of a glTF file at nmpreview's camera, and the
per-pixel normal error of such frames against the exact surface (tests/test_export.py,
bench/bench_export.py).

``browser_frame(glb, cam, scene_index, mode, workdir)`` serves ``tools/node/render.html``
and the file on localhost and returns the RGBA frame; ``mode`` "normals" (view-space
normals with the normal map), "nomap" (without), "shaded", "shaded-nomap", "face-id"
(read with ``frame_faces``).
``exact_normals(scene, meshes, cam)``: per pixel, the exact normal of the surface
point nmpreview sees there (its ``surface-id`` frame); ``normal_error(img, exact,
mask, cam)``: the angle in degrees between a "normals" frame and those.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NODE_TOOLS = ROOT / "tools" / "node"


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                  "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--virtual-time-budget=60000", "--dump-dom"]
_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # CAD (z up) -> glTF (y up), the root node's rotation


def browser_frame(glb: Path, cam, level: int, mode: str, workdir: Path, light=None, precise: bool = False) -> np.ndarray:
    """(H, W, 4) uint8 frame of ``glb``'s scene ``level`` rendered by three.js in headless
    Chromium (tools/node/render.html) at nmpreview's camera ``cam`` (mm, z up); ``light``:
    the point (mm) the shaded modes' light shines from, the eye by default; ``precise``:
    float32 in [0, 1] read from a float render target instead (no 8-bit step)."""
    import base64
    import functools
    import http.server
    import io
    import threading
    from urllib.parse import urlencode

    from PIL import Image

    exe = shutil.which("chromium") or shutil.which("chromium-headless-shell")
    if exe is None or not (NODE_TOOLS / "node_modules" / "three").is_dir():
        raise RuntimeError("the browser check needs chromium and three.js: run `make setup`")
    www = workdir / "www"
    www.mkdir(exist_ok=True)
    shutil.copy(NODE_TOOLS / "render.html", www / "render.html")
    if not (www / "node_modules").exists():
        (www / "node_modules").symlink_to(NODE_TOOLS / "node_modules")
    shutil.copy(glb, www / glb.name)
    handler = functools.partial(_QuietHandler, directory=str(www))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        g = lambda p: ",".join(repr(float(x)) for x in _Y_UP @ np.asarray(p, float))
        q = urlencode(dict(model=glb.name, w=cam.width, h=cam.height, fov=cam.fov_deg, eye=g(np.asarray(cam.eye) / 1e3),
                           target=g(np.asarray(cam.target) / 1e3), up=g(cam.up), near=cam.near / 1e3,
                           far=cam.far / 1e3, mode=mode, scene=level,
                           **({} if light is None else {"light": g(np.asarray(light) / 1e3)}),
                           **({"float": 1} if precise else {})))
        # on a loaded machine the page can still be loading three.js when
        # chromium dumps the DOM ("pending"): try again, with a fresh profile
        for attempt in range(3):
            prof = workdir / f"profile-{mode}-{level}-{attempt}"
            r = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}",
                                f"http://127.0.0.1:{srv.server_address[1]}/render.html?{q}"],
                               capture_output=True, text=True, timeout=120)
            text = r.stdout.split('<pre id="out">', 1)[-1].split("</pre>", 1)[0]
            if text.startswith(("data:image/png;base64,", "data:application/octet-stream;base64,")):
                break
    finally:
        srv.shutdown()
    if text.startswith("data:application/octet-stream;base64,"):
        px = np.frombuffer(base64.b64decode(text.split(",", 1)[1]), "<f4").reshape(cam.height, cam.width, 4)
        return px[::-1].copy()  # GL rows run bottom to top
    if not text.startswith("data:image/png;base64,"):
        raise RuntimeError(f"the page gave no frame: {text[:300]!r} {r.stderr[-500:]}")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(text.split(",", 1)[1]))).convert("RGBA"))


class _QuietHandler(__import__("http.server").server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def exact_normals(scene, meshes, cam):
    """(covered mask (H, W), exact unit normals (H, W, 3)) of the surface nmpreview draws from ``meshes``."""
    mask, exact, _ = exact_frame(scene, meshes, cam)
    return mask, exact


def exact_frame(scene, meshes, cam):
    """``exact_normals`` and the CAD face id seen at each pixel (H, W), -1 where none."""
    from nmcompile.nurbs import surface_normals
    from nmcompile.preview.render import Renderer

    ren = Renderer(scene)
    sid = ren.render(meshes, cam, "surface-id")
    ren.release()
    mask = sid[..., 3] > 0.5  # float framebuffer cleared to 0: a covered pixel has alpha 1
    ys, xs = np.nonzero(mask)
    exact = np.zeros(sid.shape[:2] + (3,))
    pid = np.rint(sid[ys, xs, 0]).astype(int)
    for p in np.unique(pid):
        k = pid == p
        exact[ys[k], xs[k]] = surface_normals(scene.geometry[p], sid[ys[k], xs[k], 1], sid[ys[k], xs[k], 2])
    face = np.full(mask.shape, -1, np.int64)
    face[ys, xs] = np.asarray(scene.patches["face_id"], np.int64)[pid]
    return mask, exact, face


def frame_faces(img) -> np.ndarray:
    """The CAD face id (H, W) of each pixel of a "face-id" frame, -1 where none."""
    rgb = img[..., :3].astype(np.int64)
    face = rgb[..., 0] + 256 * rgb[..., 1] + 65536 * rgb[..., 2] - 1
    return np.where(img[..., 3] > 0, face, -1)


def frame_normals(img, cam) -> np.ndarray:
    """World-space unit normals (H, W, 3) of a "normals" frame (view space: x right, y up, z to the eye)."""
    R, U, F = cam.basis()
    nv = img[..., :3].astype(np.float64) * (1.0 if img.dtype.kind == "f" else 1 / 255.0) * 2 - 1
    world = nv[..., :1] * R + nv[..., 1:2] * U - nv[..., 2:3] * F
    return world / np.maximum(np.linalg.norm(world, axis=-1, keepdims=True), 1e-12)


def normal_error(img, exact, mask, cam, unoriented: bool = False) -> np.ndarray:
    """Degrees between the frame's normals and ``exact`` on ``mask``; ``unoriented``: either
    side of the surface (a two-sided material turns the normal towards the eye)."""
    # a NaN normal (a degenerate vertex normal, seen in a float read-back) counts as 90 deg off
    c = np.nan_to_num(np.einsum("ijk,ijk->ij", frame_normals(img, cam), exact)[mask], nan=0.0)
    return np.degrees(np.arccos(np.clip(np.abs(c) if unoriented else c, -1, 1)))
