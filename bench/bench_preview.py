"""Previewer benchmark, side by side in one run.

1. The paper's Table 2 on a freeform model (default: the sample car body):
   a 12-frame orbit that approaches the model, budgets 1,000 new / 10,000
   updated triangles, per-vertex against normal-map shading (normal-mapped
   LOD uses the sin(alpha) relaxation): maximum triangles, the first
   frame's CPU time and the mean CPU time per later frame outside
   rasterization (LOD and vertex data), the mean draw time and frames per
   second on this machine's OpenGL, Seam Graph cuts per frame, maximum
   visible error in pixels, and memory (vertex + index bytes of the largest
   frame, and the process's peak RSS).
2. Our tessellation against OCCT's BRepMesh_IncrementalMesh at the same
   chordal error (x bbox diagonal), triangles per model.
3. Tessellation throughput: triangles per second of a full first frame.

    .venv/bin/python bench/bench_preview.py [PACK.nmpack MODEL.step] [--frames 12] [--size 1024x768]

Without arguments it compiles sample_models/car_body.step into bench/out/.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))


def orbit(scene, frames, size):
    from nmcompile.preview.view import Camera

    c, r = scene.bounds
    cams = []
    for k, a in enumerate(np.linspace(0, np.pi, frames)):
        d = 3.0 - 1.8 * k / max(frames - 1, 1)
        eye = c + r * d * np.array([np.cos(a), np.sin(a), 0.45])
        cams.append(Camera(tuple(eye), tuple(c), (0, 0, 1), 35, *size).with_depth_range(c, r))
    return cams


def table2(scene, renderer, cams, shading):
    """The orbit's frames: LOD and vertex data, with the normal-map lookup's
    per-triangle constants (CPU, outside rasterization; until 0.7.2 the bench
    timed those constants inside the draw), apart from the draw (llvmpipe's
    rasterization, MSAA resolve, read-back)."""
    from nmcompile.preview.lod import Lod, LodOptions

    lod = Lod(scene, LodOptions(pixel_error=0.67, normal_mapped=shading != "vertex",
                                budget_new=1000, budget_updated=10000))
    tris, cpu, wall, draw, err, mem, cuts = [], [], [], [], [], [], []
    for cam in cams:
        t, c = time.perf_counter(), time.process_time()
        meshes, st = lod.frame(cam)
        renderer.vertex_arrays(meshes, cam.eye)
        if shading != "vertex" and renderer.lookup == "p2-parallax":
            renderer.triangle_arrays(meshes, cam.eye)  # the lookup's per-triangle constants: CPU, not the draw
        cpu.append((time.process_time() - c) * 1e3)
        t1 = time.perf_counter()
        renderer.render(meshes, cam, shading)
        draw.append((time.perf_counter() - t1) * 1e3)
        wall.append((time.perf_counter() - t) * 1e3)
        tris.append(st["triangles"])
        err.append(st["max_error_px"])
        cuts.append(st["cuts"])
        mem.append(st["vertices"] * 64 + st["triangles"] * 12)
    later = slice(1, None) if len(cams) > 1 else slice(None)
    return dict(max_triangles=max(tris), first_cpu_ms=cpu[0], mean_cpu_ms=float(np.mean(cpu[later])),
                mean_draw_ms=float(np.mean(draw[later])), fps=1e3 / float(np.mean(wall[later])),
                max_error_px=max(err), mean_cuts=float(np.mean(cuts[later])), max_buffer_mb=max(mem) / 2**20)


def ours_at_chordal(scene, e):
    from nmcompile.preview.lod import Lod, LodOptions

    lod = Lod(scene, LodOptions(normal_mapped=False))
    lod.applied[:] = e
    cu, f, l = lod._cut(np.ones(scene.n_patches, bool))
    t = time.perf_counter()
    n = sum(len(m.triangles) for m in lod._tessellate(cu, f, l, range(scene.n_patches)).values())
    return n, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("pack", nargs="?")
    ap.add_argument("model", nargs="?")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", default="1024x768")
    a = ap.parse_args()
    size = tuple(int(x) for x in a.size.split("x"))
    model = Path(a.model) if a.model else ROOT / "sample_models" / "car_body.step"
    pack = Path(a.pack) if a.pack else ROOT / "bench" / "out" / "car_body.nmpack"
    if not pack.exists():
        pack.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "nmcompile.cli.main", str(model), "-o", str(pack), "-q"], check=True)

    from bench_tessellate import brepmesh

    from nmcompile.preview.render import Renderer
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    scene = load_scene(pack)
    renderer = Renderer(scene)
    cams = orbit(scene, a.frames, size)
    print(f"# Table 2 ({pack.name}, {scene.n_patches} patches, {a.frames} frames at {size[0]}x{size[1]}, "
          f"budgets 1,000 new / 10,000 updated)")
    print(f"renderer: {renderer.ctx.info['GL_RENDERER']}, {renderer.samples}x MSAA")
    print("| shading | max triangles | first frame CPU ms | mean CPU ms outside rasterization | mean draw ms | "
          "fps | cuts per frame | max visible error px | max buffers MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for shading in ("vertex", "normalmap"):
        r = table2(scene, renderer, cams, shading)
        print(f"| {shading} | {r['max_triangles']:,} | {r['first_cpu_ms']:.0f} | {r['mean_cpu_ms']:.0f} | "
              f"{r['mean_draw_ms']:.0f} | {r['fps']:.1f} | {r['mean_cuts']:.1f} | {r['max_error_px']:.2f} | "
              f"{r['max_buffer_mb']:.2f} |")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    # one size for both (the read stage's extent, as the pack records it): OCCT's own box
    # follows control points and was up to 2.9x the geometry's (issue 11)
    print("\n# triangles at one chordal error (x the recorded extent, for both): ours (Seam Graph cut + kd/CDT) "
          "vs BRepMesh; ours on a fresh scene (surface caches built in the call)")
    print("| error | ours | ours s fresh | ours s warm | BRepMesh | BRepMesh s | triangles ours / BRepMesh | "
          "ours tri/s fresh | ours tri/s warm | BRepMesh tri/s | throughput warm ours / BRepMesh |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for rel in (1e-2, 1e-3, 1e-4):
        scene = load_scene(pack)
        e = rel * recorded_extent(scene.attrs)
        n, dt = ours_at_chordal(scene, e)
        _, dw = ours_at_chordal(scene, e)  # again: the surfaces' kernel tables are built
        m, dm = brepmesh(model, e)
        print(f"| {rel:g} | {n:,} | {dt:.3f} | {dw:.3f} | {m:,} | {dm:.3f} | {n / max(m, 1):.2f} | {n / dt:,.0f} | "
              f"{n / dw:,.0f} | {m / dm:,.0f} | {(n / dw) / (m / dm):.2f} |")


if __name__ == "__main__":
    main()
