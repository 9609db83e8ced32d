"""Benchmark: the whole compile against the static mesh a user would make instead.

    python bench/bench_compile.py [MODEL ...] [--quick]

Per model, side by side in one run:
- seconds per stage of `nmcompile compile` (fresh work folder);
- total compile time against OCCT's read + BRepMesh_IncrementalMesh at the
  same chordal tolerance (the polyline stage's), as a ratio;
- .nmpack bytes against that mesh (float32 positions + normals, uint32
  indices) and against cadquery's GLB export at the same tolerance.
Then, on the first model, -j 2 against -j 1. `--scaling` compiles 1, 4 and
16 placed copies of filleted_part and prints milliseconds per patch.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT.parent / "shared" / "models"
DEFAULT = [ROOT / "sample_models" / "filleted_part.step", ROOT / "sample_models" / "wheel_rim.step",
           MODELS / "repatch_hpdc_analysissitus.stp", MODELS / "race_car_nose_ansys.stp"]


def occt_mesh(path: Path, deflection: float):
    """Seconds, mesh bytes (f32 pos+normal, u32 index), GLB bytes."""
    import cadquery as cq
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS

    t0 = time.perf_counter()
    r = STEPControl_Reader() if path.suffix.lower() in (".stp", ".step") else IGESControl_Reader()
    r.ReadFile(str(path))
    r.TransferRoots()
    shape = r.OneShape()
    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, deflection, False, 0.5, False)
    seconds = time.perf_counter() - t0
    nodes = tris = 0
    exp = TopExp_Explorer(shape, TopAbs_FACE)
    while exp.More():
        tri = BRep_Tool.Triangulation_s(TopoDS.Face_s(exp.Current()), TopLoc_Location())
        if tri is not None:
            nodes += tri.NbNodes()
            tris += tri.NbTriangles()
        exp.Next()
    mesh_bytes = nodes * 24 + tris * 12
    with tempfile.TemporaryDirectory() as d:
        glb = Path(d) / "m.glb"
        try:
            asm = cq.Assembly(cq.Shape.cast(shape))
            asm.save(str(glb), tolerance=deflection, angularTolerance=0.5)
            glb_bytes = glb.stat().st_size
        except Exception as exc:  # cadquery's exporter is not ours to fix
            print(f"  (GLB export failed: {type(exc).__name__}: {exc})")
            glb_bytes = None
    return seconds, mesh_bytes, glb_bytes, tris


def compile_once(model: Path, out: Path, work: Path, jobs: int = 1):
    from nmcompile.build import build
    from nmcompile.stage import RunContext

    t0 = time.perf_counter()
    res = build(model, out, {}, work_dir=work, ctx=RunContext(jobs=jobs))
    return time.perf_counter() - t0, res


def copies(model: Path, n: int, out: Path) -> Path:
    """A STEP of n placed copies of `model` (a row, one bbox apart)."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRep import BRep_Builder
    from OCP.BRepBndLib import BRepBndLib
    from OCP.gp import gp_Trsf, gp_Vec
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Reader, STEPControl_Writer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS_Compound

    r = STEPControl_Reader()
    r.ReadFile(str(model))
    r.TransferRoots()
    shape = r.OneShape()
    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box, False)
    x0, _, _, x1, _, _ = box.Get()
    comp, b = TopoDS_Compound(), BRep_Builder()
    b.MakeCompound(comp)
    for i in range(n):
        t = gp_Trsf()
        t.SetTranslation(gp_Vec(1.2 * (x1 - x0) * i, 0, 0))
        b.Add(comp, shape.Moved(TopLoc_Location(t)))
    w = STEPControl_Writer()
    w.Transfer(comp, STEPControl_AsIs)
    w.Write(str(out))
    return out


def scaling(model: Path, tmp: Path, ns=(1, 4, 16)):
    """Seconds per patch for N placed copies of a model: should stay flat."""
    for n in ns:
        src = copies(model, n, tmp / f"copies{n}.step")
        secs, res = compile_once(src, tmp / f"copies{n}.nmpack", tmp / f"wc{n}")
        from nmcompile.artifact import read_artifact

        P = len(read_artifact(tmp / f"copies{n}.nmpack").groups["patches"]["face_id"])
        print(json.dumps(dict(model=model.name, copies=n, patches=P, compile_s=round(secs, 2),
                              ms_per_patch=round(1000 * secs / P, 1))), flush=True)


def incremental(tmp: Path, n_faces: int = 200):
    """Recompile after one face changed (patch cache warm) against a clean compile."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_compile import _soup_with_one_face_changed

    a, b = _soup_with_one_face_changed(tmp, n_faces)
    compile_once(a, tmp / "a.nmpack", tmp / "winc")
    t_inc, res = compile_once(b, tmp / "b.nmpack", tmp / "winc")
    t_full, _ = compile_once(b, tmp / "b_full.nmpack", tmp / "wfull")
    same = (tmp / "b.nmpack").read_bytes() == (tmp / "b_full.nmpack").read_bytes()
    print(json.dumps(dict(model=f"car_body {n_faces} faces, one scaled", incremental_s=round(t_inc, 2),
                          full_s=round(t_full, 2), ratio=round(t_inc / t_full, 2), patch_reuse=res.patch_reuse,
                          identical=same)), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--quick", action="store_true", help="only the sample models")
    ap.add_argument("--scaling", action="store_true", help="only the N-copies scaling run (filleted_part)")
    ap.add_argument("--incremental", action="store_true", help="only the one-face-changed rebuild")
    ap.add_argument("--all", action="store_true", help="every good model of shared/models and the samples")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.incremental:
        with tempfile.TemporaryDirectory() as tmp:
            incremental(Path(tmp))
        return 0
    if args.all:
        odd = {"broken_header_dme_ansys.stp", "odd_tessellated_nist_ftc_08.stp", "odd_wireframe_only_analysissitus.igs"}
        args.models = [str(p) for p in sorted(MODELS.iterdir()) if p.suffix.lower() in (".stp", ".step", ".igs", ".iges")
                       and p.name not in odd] + [str(p) for p in sorted((ROOT / "sample_models").glob("*.st*p"))]
    if args.scaling:
        with tempfile.TemporaryDirectory() as tmp:
            scaling(ROOT / "sample_models" / "filleted_part.step", Path(tmp))
        return 0
    models = [Path(m) for m in args.models] or (DEFAULT[:2] if args.quick else DEFAULT)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for m in models:
            out = tmp / f"{m.stem}.nmpack"
            secs, res = compile_once(m, out, tmp / f"w-{m.stem}")
            from nmcompile.artifact import read_artifact

            tol = float(read_artifact(out).attrs["chord_tol_mm"])
            ms, mesh_bytes, glb_bytes, tris = occt_mesh(m, tol)
            per = {s.name: round(s.seconds, 2) for s in res.stages}
            rows.append(dict(model=m.name, chord_tol_mm=tol, compile_s=round(secs, 2), stages=per,
                             occt_read_mesh_s=round(ms, 2), ratio_time=round(secs / ms, 1),
                             nmpack_bytes=out.stat().st_size, mesh_bytes=mesh_bytes, mesh_triangles=tris,
                             glb_bytes=glb_bytes, ratio_bytes_mesh=round(out.stat().st_size / mesh_bytes, 3),
                             ratio_bytes_glb=round(out.stat().st_size / glb_bytes, 3) if glb_bytes else None))
            print(json.dumps(rows[-1]), flush=True)
        # -j 2 against -j 1, side by side on the first model
        m = models[0]
        t1, _ = compile_once(m, tmp / "j1.nmpack", tmp / "wj1", jobs=1)
        t2, _ = compile_once(m, tmp / "j2.nmpack", tmp / "wj2", jobs=2)
        same = (tmp / "j1.nmpack").read_bytes() == (tmp / "j2.nmpack").read_bytes()
        print(json.dumps(dict(model=m.name, j1_s=round(t1, 2), j2_s=round(t2, 2), speedup=round(t1 / t2, 2),
                              identical=same)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
