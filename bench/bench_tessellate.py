"""Tessellation throughput, ours against OCCT's BRepMesh, side by side in one run (issue 14).

    .venv/bin/python bench/bench_tessellate.py [MODEL ...] [--levels 1e-2,1e-3] [--packs bench/out]
        [--impl path/to/tessellate.py] [--repeat 3] [--oracle] [--first-frame]

Default models: the sample car body, wheel rim and filleted part (each
compiled into ``--packs`` when its .nmpack is not there yet).  For every
model and level r, with e = r x size (size: the read stage's extent as the
pack records it, one number for both tessellators):

* the Seam Graph cut at e for every patch (``seamcut.cut``; timed apart, it
  is not tessellation: "cut s");
* ours, "many": every patch with loops tessellated against that cut in one
  ``tessellate_many`` call; "one": one ``tessellate`` call per patch (as
  ``preview.lod.tessellate_cut`` and ``Lod`` call it today); triangles,
  seconds, triangles/s and the largest self-measured error
  (``PatchMesh.error``) / e;
* BRepMesh: ``BRepMesh_IncrementalMesh(shape, e, False, 0.5, False)`` on the
  whole model (``BRepTools.Clean_s`` first; one thread), triangles over all
  faces, seconds, triangles/s;
* the ratio of the throughputs, ours / BRepMesh (>= 1 is issue 14's target).

Timings are the best of ``--repeat`` runs of each, interleaved (the machine
is shared: the best run is the one least disturbed), per-surface caches
warm (a first frame pays them once: see ``--first-frame``).
``--impl FILE`` adds columns for another tessellate module (e.g. a copy of
the old ``preview/tessellate.py``) on the same cut, one call per patch: its
triangles, seconds, error, and how many patches' meshes differ from ours.
``--oracle`` measures both with ``tests/occt_oracle.py`` (the distance of
samples to the *trimmed* OCCT face, as ``bench_lod.py``; slow).
``--first-frame`` times the previewer's first frame (``Lod.frame``, fresh
scene: surfaces and caches built in it) on the orbit camera of
``bench_preview.py`` at 1024x768, both shadings.

Nothing is asserted: the numbers are printed.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

# one thread, as BRepMesh here: no BLAS threads spinning on the other core after a numpy call
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import nmcompile  # noqa: E402,F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT / "tests"))
DEFAULT_MODELS = ("car_body.step", "wheel_rim.step", "filleted_part.step")


def load_impl(path: str):
    spec = importlib.util.spec_from_file_location(f"tess_impl_{abs(hash(path))}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def patch_args(scene, cu):
    """Per patch with loops: the arguments of ``tessellate`` (as ``tessellate_cut``)."""
    lp, off = cu["loop_patch"], cu["loop_offsets"]
    first = np.searchsorted(lp, np.arange(scene.n_patches), side="left")
    last = np.searchsorted(lp, np.arange(scene.n_patches), side="right")
    out = []
    for i in np.nonzero(last > first)[0]:
        lo, hi = int(off[first[i]]), int(off[last[i]])
        out.append((int(i), scene.geometry[i], scene.texture[i], cu["uv"][lo:hi], off[first[i]:last[i] + 1] - lo,
                    cu["xyz"][lo:hi], cu["root"][lo:hi]))
    return out


def run_ours(tess, args, e, repeat=1):
    best, meshes = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        m = {a[0]: tess(*a[1:], e) for a in args}
        best = min(best, time.perf_counter() - t)
        meshes = m
    return meshes, best


def many_args(scene, cu):
    """``tessellate_many``'s arguments for every patch with loops in the cut."""
    lp = cu["loop_patch"]
    first = np.searchsorted(lp, np.arange(scene.n_patches), side="left")
    last = np.searchsorted(lp, np.arange(scene.n_patches), side="right")
    sel = np.nonzero(last > first)[0]
    return sel, ([scene.geometry[i] for i in sel], [scene.texture[i] for i in sel], cu["uv"], cu["loop_offsets"],
                 np.column_stack([first[sel], last[sel]]), cu["xyz"], cu["root"])


def run_many(tess_many, sel, margs, e):
    t = time.perf_counter()
    m = tess_many(*margs, e)
    return dict(zip(sel.tolist(), m)), time.perf_counter() - t


def brepmesh(model: Path, d: float):
    from bench_trimming import occt_shape
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS

    shape = occt_shape(model)
    BRepTools.Clean_s(shape)
    t = time.perf_counter()
    BRepMesh_IncrementalMesh(shape, d, False, 0.5, False)
    dt = time.perf_counter() - t
    n = 0
    ex = TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():
        tri = BRep_Tool.Triangulation_s(TopoDS.Face_s(ex.Current()), TopLoc_Location())
        if tri is not None:
            n += tri.NbTriangles()
        ex.Next()
    return n, dt


def same_triangles(a, b) -> int:
    """Patches whose meshes differ (triangles or vertex positions)."""
    bad = 0
    for i in a:
        ma, mb = a[i], b[i]
        if ma.triangles.shape != mb.triangles.shape or not np.array_equal(ma.triangles, mb.triangles) \
                or not np.allclose(ma.xyz, mb.xyz, rtol=0, atol=1e-9 * (1 + np.abs(ma.xyz).max(initial=0))):
            bad += 1
    return bad


def oracle_max(faces, scene, meshes):
    from bench_lod import mean_area, measured_max

    fid, inst = scene.patches["face_id"], scene.patches["instance"]
    items = [(int(fid[i]), int(inst[i]), meshes[i].xyz, meshes[i].triangles, meshes[i].uv) for i in sorted(meshes)]
    return measured_max(faces, items, 1, area_ref=mean_area(items))[0]


def first_frame(scene, tess_mod=None):
    from bench_preview import orbit

    import nmcompile.preview.lod as lod_mod

    rows = []
    for normal_mapped in (False, True):
        saved = lod_mod.tessellate
        if tess_mod is not None:
            lod_mod.tessellate = tess_mod.tessellate
        try:
            lod = lod_mod.Lod(scene, lod_mod.LodOptions(pixel_error=0.67, normal_mapped=normal_mapped,
                                                        budget_new=1000, budget_updated=10000))
            cam = orbit(scene, 24, (1024, 768))[0]
            t = time.perf_counter()
            _, st = lod.frame(cam)
            rows.append((normal_mapped, st["triangles"], time.perf_counter() - t, st["ms_tessellate"] / 1e3))
        finally:
            lod_mod.tessellate = saved
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="*", default=list(DEFAULT_MODELS))
    ap.add_argument("--levels", default="1e-2,1e-3")
    ap.add_argument("--packs", default=str(ROOT / "bench" / "out"))
    ap.add_argument("--impl", default=None, help="another tessellate.py to run on the same cuts")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs of each")
    ap.add_argument("--oracle", action="store_true", help="measure errors against the trimmed OCCT faces (slow)")
    ap.add_argument("--first-frame", action="store_true")
    a = ap.parse_args(argv)
    levels = [float(x) for x in a.levels.split(",")]

    from bench_lod import model_file, pack_of

    from nmcompile.preview import tessellate as ours_mod
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent
    from nmcompile.seamcut import cut

    other = load_impl(a.impl) if a.impl else None
    t = time.perf_counter()
    warm = load_scene(pack_of(model_file(a.models[0]), Path(a.packs)))
    w_args = patch_args(warm, cut(warm.seam, np.full(warm.n_patches, 1e-2 * recorded_extent(warm.attrs))))[:3]
    run_ours(ours_mod.tessellate, w_args, 1e-2 * recorded_extent(warm.attrs))
    print(f"warm-up (imports, numba cache load or compile): {time.perf_counter() - t:.2f} s")
    if a.first_frame:
        print("\n# first frame (Lod.frame, bench_preview orbit camera 0, 1024x768, budgets 1,000 / 10,000)")
        print("| model | impl | shading | triangles | frame s | tessellate s | triangles/s |")
        print("|---|---|---|---|---|---|---|")
        for name in a.models:
            path = pack_of(model_file(name), Path(a.packs))
            for label, mod in (("ours", None), ("impl", other)):
                if label == "impl" and other is None:
                    continue
                for nm, n, dt, dtt in first_frame(load_scene(path), mod):
                    print(f"| {Path(name).stem} | {label} | {'normalmap' if nm else 'vertex'} | {n:,} | {dt:.3f} | "
                          f"{dtt:.3f} | {n / max(dtt, 1e-9):,.0f} |", flush=True)
    print("\n# tessellation throughput at one chordal error e = r x size, ours vs BRepMesh (same run, one thread, "
          f"best of {a.repeat})")
    cols = ["model", "patches", "r", "e mm", "cut s", "ours triangles", "ours many s", "ours many tri/s",
            "ours one s", "ours one tri/s", "ours max err/e"]
    if other:
        cols += ["impl triangles", "impl s", "impl tri/s", "impl max err/e", "patches differing"]
    if a.oracle:
        cols += ["ours oracle err/e"] + (["impl oracle err/e"] if other else [])
    cols += ["BRepMesh triangles", "BRepMesh s", "BRepMesh tri/s", "ours many / BRepMesh tri/s",
             "ours one / BRepMesh tri/s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for name in a.models:
        model = model_file(name)
        scene = load_scene(pack_of(model, Path(a.packs)))
        size = recorded_extent(scene.attrs)
        faces = None
        if a.oracle:
            from occt_oracle import TrimmedFaces
            faces = TrimmedFaces(model)
        for r in levels:
            e = r * size
            t = time.perf_counter()
            cu = cut(scene.seam, np.full(scene.n_patches, e))
            t_cut = time.perf_counter() - t
            args = patch_args(scene, cu)
            sel, margs = many_args(scene, cu)
            run_many(ours_mod.tessellate_many, sel, margs, e)  # per-surface caches
            dt_m = dt_1 = dto = db = np.inf
            for _ in range(a.repeat):
                m, d = run_many(ours_mod.tessellate_many, sel, margs, e)
                dt_m = min(dt_m, d)
                m1, d = run_ours(ours_mod.tessellate, args, e)
                dt_1 = min(dt_1, d)
                if other:
                    mo, d = run_ours(other.tessellate, args, e)
                    dto = min(dto, d)
                nb, d = brepmesh(model, e)
                db = min(db, d)
            n = sum(len(x.triangles) for x in m.values())
            err = max((x.error for x in m.values()), default=0.0) / e
            row = [Path(name).stem, str(len(args)), f"{r:g}", f"{e:.4g}", f"{t_cut:.3f}", f"{n:,}", f"{dt_m:.3f}",
                   f"{n / dt_m:,.0f}", f"{dt_1:.3f}", f"{n / dt_1:,.0f}", f"{err:.3f}"]
            if other:
                no = sum(len(x.triangles) for x in mo.values())
                erro = max((x.error for x in mo.values()), default=0.0) / e
                row += [f"{no:,}", f"{dto:.3f}", f"{no / dto:,.0f}", f"{erro:.3f}", str(same_triangles(m, mo))]
            if a.oracle:
                row += [f"{oracle_max(faces, scene, m) / e:.3f}"]
                if other:
                    row += [f"{oracle_max(faces, scene, mo) / e:.3f}"]
            row += [f"{nb:,}", f"{db:.3f}", f"{nb / db:,.0f}", f"{(n / dt_m) / (nb / db):.2f}",
                    f"{(n / dt_1) / (nb / db):.2f}"]
            print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
