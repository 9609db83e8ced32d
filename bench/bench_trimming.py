"""Benchmark of the trimming stages (polyline, sew, seamgraph) on the shared models.

    .venv/bin/python bench/bench_trimming.py [MODEL ...] [--models DIR]

Prints, per model: the time of each stage, and side by side, at a few linear
deflections d (multiples of the bbox diagonal), the polyline vertices of our
Seam Graph cut at e = d - chord_tol (whose distance to the exact curves is
<= d) against the edge-polygon nodes of OCCT's BRepMesh_IncrementalMesh at
linear deflection d (angular deflection 0.5 rad, its default). Both counted
per edge (an edge's end points once per edge), over non-degenerate edges.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ODD = {"broken_header_dme_ansys.stp", "odd_tessellated_nist_ftc_08.stp", "odd_wireframe_only_analysissitus.igs"}
DEFLECTIONS = (1e-4, 1e-3, 1e-2)  # x bbox diagonal


def occt_shape(path: Path):
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader

    rd = IGESControl_Reader() if path.suffix.lower() in (".igs", ".iges") else STEPControl_Reader()
    rd.ReadFile(str(path))
    rd.TransferRoots()
    return rd.OneShape()


def occt_edge_nodes(shape, deflection: float) -> int:
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
    from OCP.TopExp import TopExp
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS
    from OCP.TopTools import TopTools_IndexedDataMapOfShapeListOfShape

    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, deflection, False, 0.5, False)
    emap = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, emap)
    total = 0
    for i in range(1, emap.Extent() + 1):
        edge = TopoDS.Edge_s(emap.FindKey(i))
        if BRep_Tool.Degenerated_s(edge):
            continue
        faces = emap.FindFromIndex(i)
        for f in faces:
            loc = TopLoc_Location()
            tri = BRep_Tool.Triangulation_s(TopoDS.Face_s(f), loc)
            if tri is None:
                continue
            poly = BRep_Tool.PolygonOnTriangulation_s(edge, tri, loc)
            if poly is not None:
                total += poly.NbNodes()
                break
    return total


def our_edge_nodes(sg: dict, e: float) -> int:
    ch = sg["chains"]
    off = ch["point_offsets"]
    keep = sg["points"]["error"][ch["point"]] > e
    keep[off[:-1]] = keep[off[1:] - 1] = True
    per = np.add.reduceat(keep.astype(np.int64), off[:-1])
    return int(per[ch["degenerate"] == 0].sum())


def main(argv=None):
    sys.path.insert(0, str(ROOT))
    from nmcompile.polyline import PolylineOptions, polyline
    from nmcompile.read import read
    from nmcompile.seamgraph import SeamGraphOptions, seamgraph
    from nmcompile.sew import SewOptions, sew

    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--models-dir", default=str(ROOT.parent / "shared" / "models"))
    a = ap.parse_args(argv)
    folder = Path(a.models_dir)
    names = a.models or sorted(p.name for p in folder.iterdir()
                               if p.suffix.lower() in (".stp", ".step", ".igs", ".iges") and p.name not in ODD)
    hdr = f"{'model':36s} {'polyline s':>10s} {'sew s':>6s} {'seamgraph s':>11s}  " + "  ".join(
        f"{'d=%gx ours/OCCT' % d:>22s}" for d in DEFLECTIONS)
    print(hdr)
    for n in names:
        path = Path(n) if Path(n).exists() else folder / n
        r = read(path)
        bbox = r.attrs["bbox_mm"]
        diag = float(np.linalg.norm(np.subtract(bbox[1], bbox[0])))
        t0 = time.perf_counter()
        pl = polyline(r.groups, PolylineOptions(), r.attrs["extent_mm"])
        t1 = time.perf_counter()
        sw, _ = sew(pl, SewOptions(), r.attrs["extent_mm"], r.attrs["model_tolerance_mm"], r.groups["patches"])
        t2 = time.perf_counter()
        sg = seamgraph(sw, SeamGraphOptions(), r.attrs["extent_mm"], r.groups["patches"])
        t3 = time.perf_counter()
        chord = float(pl["info"]["chord_tol_mm"][0])
        cols = []
        shape = occt_shape(path)
        for d in DEFLECTIONS:
            lin = d * diag
            ours = our_edge_nodes(sg, max(lin - chord, 0.0))
            occ = occt_edge_nodes(shape, lin)
            cols.append(f"{ours:>10d} / {occ:<10d}")
        print(f"{path.name:36s} {t1 - t0:10.2f} {t2 - t1:6.2f} {t3 - t2:11.2f}  " + "  ".join(cols), flush=True)


if __name__ == "__main__":
    main()
