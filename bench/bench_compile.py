"""Benchmark: the whole compile against the static mesh a user would make instead.

    python bench/bench_compile.py [MODEL ...] [--quick | --all] [--scaling [--copies-of MODEL]]

Per model, side by side in one run, each measurement in its own process
(so peak memory is that job's alone):
- seconds per stage of `nmcompile compile` (fresh work folder, `-j 1`);
- total compile time against OCCT's read + BRepMesh_IncrementalMesh at the
  same chordal tolerance (the polyline stage's), as a ratio, and the
  geometric mean of the ratios (``ratio_time``: the build call against the
  read and mesh calls; the build's read child pays its own interpreter and
  OCP import, about 1.5 s, while OCCT's side has OCP imported before its
  clock starts);
- the same from each side's first import (``ratio_command``: our driver's
  import + the build against OCP's import + the read and mesh), as a user
  timing ``nmcompile model.step`` against a script that meshes with OCCT
  sees it;
- peak RSS of the compile (the process and its supervised read child)
  against OCCT's read + mesh: ``ratio_memory`` from the sum of the two
  processes' own peaks (a bound), ``ratio_memory_tree`` from the job's
  whole process tree sampled from outside every 10 ms (what it held at once,
  the bench's own interpreter included);
- .nmpack bytes against that mesh (float32 positions + normals, uint32
  indices), against cadquery's GLB export at the same tolerance and against
  gltfpack at its defaults on that GLB;
- `-j 2` against `-j 1` on every model with more than 1,000 patches, and
  whether the two packs are the same bytes.
`--scaling` compiles 1, 4 and 16 placed copies of filleted_part (or
`--copies-of MODEL`) and prints milliseconds per patch and peak memory.
Issue 12's targets: time ratio at most 2.0 per model and 1.5 geometric
mean; -j 2 at least 1.7x; bytes ratio at most 0.25; memory at most 2x.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT.parent / "shared" / "models"
DEFAULT = [ROOT / "sample_models" / "filleted_part.step", ROOT / "sample_models" / "wheel_rim.step",
           MODELS / "repatch_hpdc_analysissitus.stp", MODELS / "race_car_nose_ansys.stp"]


def occt_mesh(path: Path, deflection: float, glb: Path):
    """Seconds, mesh bytes (f32 pos+normal, u32 index), GLB bytes (written to ``glb``),
    triangles, the peak RSS (MB) once meshed (before the GLB export) and the
    seconds of importing OCP's modules that the read and mesh need."""
    t_imp = time.perf_counter()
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
    import_s = t0 - t_imp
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
    peak = sum(peak_mb())
    try:
        import cadquery as cq

        asm = cq.Assembly(cq.Shape.cast(shape))
        asm.save(str(glb), tolerance=deflection, angularTolerance=0.5)
        glb_bytes = glb.stat().st_size
    except Exception as exc:  # cadquery's exporter is not ours to fix
        print(f"  (GLB export failed: {type(exc).__name__}: {exc})", file=sys.stderr)
        glb_bytes = None
    return seconds, mesh_bytes, glb_bytes, tris, peak, import_s


def compile_once(model: Path, out: Path, work: Path, jobs: int = 1):
    """Seconds of the build, its result and the seconds of importing the driver before it."""
    t_imp = time.perf_counter()
    from nmcompile.build import build
    from nmcompile.stage import RunContext

    t0 = time.perf_counter()
    res = build(model, out, {}, work_dir=work, ctx=RunContext(jobs=jobs))
    return time.perf_counter() - t0, res, t0 - t_imp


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
    """Seconds per patch and peak memory for N placed copies of a model: should stay flat."""
    for n in ns:
        src = copies(model, n, tmp / f"copies{n}.step")
        row = in_process("compile", src, tmp / f"copies{n}.nmpack", tmp / f"wc{n}", 1)
        print(json.dumps(dict(model=model.name, copies=n, patches=row["patches"], compile_s=round(row["seconds"], 2),
                              ms_per_patch=round(1000 * row["seconds"] / row["patches"], 1),
                              peak_mb=round(row["peak_mb"]))), flush=True)


def incremental(tmp: Path, n_faces: int = 200):
    """Recompile after one face changed (patch cache warm) against a clean compile."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_compile import _soup_with_one_face_changed

    a, b = _soup_with_one_face_changed(tmp, n_faces)
    compile_once(a, tmp / "a.nmpack", tmp / "winc")
    t_inc, res, _ = compile_once(b, tmp / "b.nmpack", tmp / "winc")
    t_full, _, _ = compile_once(b, tmp / "b_full.nmpack", tmp / "wfull")
    same = (tmp / "b.nmpack").read_bytes() == (tmp / "b_full.nmpack").read_bytes()
    print(json.dumps(dict(model=f"car_body {n_faces} faces, one scaled", incremental_s=round(t_inc, 2),
                          full_s=round(t_full, 2), ratio=round(t_inc / t_full, 2), patch_reuse=res.patch_reuse,
                          identical=same)), flush=True)


def tree_peak_mb(proc) -> float:
    """The largest resident memory (MB) of process ``proc`` and all its
    children at once, sampled from outside every 10 ms until it exits
    (psutil; a thread inside would stop the compile from forking its read
    child). The compile's parent and its read child overlap only while the
    read runs, so the sum of their own peaks (``peak_mb``) bounds this from above."""
    import psutil

    me, mb = psutil.Process(proc.pid), 0.0
    while proc.poll() is None:
        total = 0
        try:
            for p in [me, *me.children(recursive=True)]:
                try:
                    total += p.memory_info().rss
                except psutil.Error:  # a child that just exited
                    pass
        except psutil.Error:  # the job itself just exited
            break
        mb = max(mb, total / 2**20)
        time.sleep(0.01)
    return mb


def peak_mb() -> tuple[float, float]:
    """Peak RSS (MB) of this process and of its largest finished child (the read stage's);
    their sum bounds the job's peak from above."""
    return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0)


def child(args) -> int:
    """One measurement in this (fresh) process; prints one JSON line."""
    logging.basicConfig(level=logging.ERROR)
    if args[0] == "compile":
        model, out, work, jobs = Path(args[1]), Path(args[2]), Path(args[3]), int(args[4])
        secs, res, import_s = compile_once(model, out, work, jobs)
        from nmcompile.artifact import read_artifact

        art = read_artifact(out)
        row = dict(seconds=secs, stages={st.name: st.seconds for st in res.stages},
                   patches=int(len(art.groups["patches"]["degree_u"])), chord_tol_mm=float(art.attrs["chord_tol_mm"]),
                   import_s=import_s)
    else:
        secs, mesh_bytes, glb_bytes, tris, peak, import_s = occt_mesh(Path(args[1]), float(args[2]), Path(args[3]))
        row = dict(seconds=secs, mesh_bytes=mesh_bytes, glb_bytes=glb_bytes, triangles=tris, peak_mb=peak,
                   import_s=import_s)
        print("BENCH " + json.dumps(row), flush=True)
        return 0
    row["peak_mb"] = sum(peak_mb())
    print("BENCH " + json.dumps(row), flush=True)
    return 0


def in_process(*args) -> dict:
    """Run ``child(args)`` in a fresh Python; its JSON row."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen([sys.executable, __file__, "--child", *map(str, args)], stdout=out, stderr=err, text=True)
        tree = tree_peak_mb(p)
        p.wait()
        out.seek(0)
        err.seek(0)
        rows = [ln for ln in out.read().splitlines() if ln.startswith("BENCH ")]
        if p.returncode or not rows:
            raise SystemExit(f"bench_compile: {args[0]} {args[1]} failed:\n{err.read()[-2000:]}")
    return dict(json.loads(rows[-1][6:]), tree_peak_mb=tree)


def gltfpack_default(glb: Path) -> int | None:
    """Bytes of gltfpack at its defaults (quantized, not simplified) on a GLB; None without node."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from bench_export import gltfpack_bin

        out = glb.with_suffix(".gltfpack.glb")
        subprocess.run(gltfpack_bin() + ["-i", str(glb), "-o", str(out)], check=True, capture_output=True)
        return out.stat().st_size
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"  (gltfpack failed: {exc})")
        return None


def compare(models: list[Path], tmp: Path) -> None:
    """The per-model table, then the geometric mean of the time ratios."""
    ratios, commands = [], []
    for m in models:
        out = tmp / f"{m.stem}.nmpack"
        ours = in_process("compile", m, out, tmp / f"w-{m.stem}", 1)
        occt = in_process("occt", m, ours["chord_tol_mm"], tmp / f"{m.stem}.glb")
        gp = gltfpack_default(tmp / f"{m.stem}.glb") if occt["glb_bytes"] else None
        nb = out.stat().st_size
        # as a user times the two commands: each side from its first import (ours: the
        # driver, whose read child imports OCP itself; OCCT's: OCP's modules)
        command = (ours["import_s"] + ours["seconds"]) / (occt["import_s"] + occt["seconds"])
        commands.append(command)
        ours_mb, occt_mb = ours["peak_mb"], occt["peak_mb"]
        row = dict(model=m.name, patches=ours["patches"], chord_tol_mm=round(ours["chord_tol_mm"], 6),
                   compile_s=round(ours["seconds"], 2), stages={k: round(v, 2) for k, v in ours["stages"].items()},
                   occt_read_mesh_s=round(occt["seconds"], 2), ratio_time=round(ours["seconds"] / occt["seconds"], 2),
                   ratio_command=round(command, 2),
                   compile_peak_mb=round(ours_mb), occt_peak_mb=round(occt_mb), ratio_memory=round(ours_mb / occt_mb, 2),
                   compile_tree_peak_mb=round(ours["tree_peak_mb"]),
                   ratio_memory_tree=round(ours["tree_peak_mb"] / occt_mb, 2),
                   nmpack_bytes=nb, mesh_bytes=occt["mesh_bytes"], mesh_triangles=occt["triangles"],
                   ratio_bytes_mesh=round(nb / occt["mesh_bytes"], 3),
                   ratio_bytes_glb=round(nb / occt["glb_bytes"], 3) if occt["glb_bytes"] else None,
                   ratio_bytes_gltfpack=round(nb / gp, 3) if gp else None)
        ratios.append(row["ratio_time"])
        if ours["patches"] > 1000:  # -j 2 against -j 1, side by side
            two = in_process("compile", m, tmp / f"{m.stem}.j2.nmpack", tmp / f"w2-{m.stem}", 2)
            row.update(j2_s=round(two["seconds"], 2), speedup_j2=round(ours["seconds"] / two["seconds"], 2),
                       j2_identical=out.read_bytes() == (tmp / f"{m.stem}.j2.nmpack").read_bytes())
        print(json.dumps(row), flush=True)
    if ratios:
        print(json.dumps(dict(models=len(ratios), geomean_ratio_time=round(math.exp(sum(map(math.log, ratios)) / len(ratios)), 2),
                              max_ratio_time=max(ratios),
                              geomean_ratio_command=round(math.exp(sum(map(math.log, commands)) / len(commands)), 2),
                              max_ratio_command=round(max(commands), 2))), flush=True)


def main():
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        return child(sys.argv[2:])
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--quick", action="store_true", help="only the sample models")
    ap.add_argument("--scaling", action="store_true", help="only the N-copies scaling run")
    ap.add_argument("--copies-of", default=str(ROOT / "sample_models" / "filleted_part.step"),
                    help="the model --scaling copies (e.g. sample_models/car_body.step: 16 copies, ~16,000 patches)")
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
                       and p.name not in odd] + [str(p) for p in sorted((ROOT / "sample_models").glob("*.st*p"))] + [str(ROOT / "sample_models" / "surface_soup.iges")]
    if args.scaling:
        with tempfile.TemporaryDirectory() as tmp:
            scaling(Path(args.copies_of), Path(tmp))
        return 0
    models = [Path(m) for m in args.models] or (DEFAULT[:2] if args.quick else DEFAULT)
    with tempfile.TemporaryDirectory() as tmp:
        compare(models, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
