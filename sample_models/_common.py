"""Shared helpers for the sample-model scripts.

Every script in this folder imports this module (the script's own folder is
on ``sys.path`` when it is run as ``python sample_models/<name>.py``).  The
helpers give:

* byte-stable STEP / IGES writing: the header timestamp, author, organisation
  and the exporter's own file name are pinned to fixed values, so re-running a
  script on the same OCP version reproduces the committed file exactly;
* a read-back report (face count, surface types, shells, validity, bbox) that
  every script prints after writing, and that ``make_all.py`` collects.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.BRepBndLib import BRepBndLib
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepTools import BRepTools
from OCP.Bnd import Bnd_Box
from OCP.GeomAbs import (
    GeomAbs_BezierSurface,
    GeomAbs_BSplineSurface,
    GeomAbs_Cone,
    GeomAbs_Cylinder,
    GeomAbs_OffsetSurface,
    GeomAbs_OtherSurface,
    GeomAbs_Plane,
    GeomAbs_Sphere,
    GeomAbs_SurfaceOfExtrusion,
    GeomAbs_SurfaceOfRevolution,
    GeomAbs_Torus,
)
from OCP.IFSelect import IFSelect_RetDone
from OCP.IGESControl import IGESControl_Controller, IGESControl_Reader, IGESControl_Writer
from OCP.Interface import Interface_Static
from OCP.STEPControl import STEPControl_AsIs, STEPControl_Controller, STEPControl_Reader, STEPControl_Writer
from OCP.TCollection import TCollection_HAsciiString
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_SHELL, TopAbs_SOLID, TopAbs_WIRE
from OCP.TopExp import TopExp
from OCP.TopoDS import TopoDS, TopoDS_Shape
from OCP.TopTools import (
    TopTools_IndexedDataMapOfShapeListOfShape,
    TopTools_IndexedMapOfShape,
)

HERE = Path(__file__).resolve().parent

# Fixed header values: keep the files byte-stable across regenerations.
FIXED_STEP_TIMESTAMP = "2024-01-01T00:00:00"
FIXED_IGES_DATE = "20240101.000000"  # IGES global section 18 / 25 (YYYYMMDD.HHNNSS)
AUTHOR = "nmcompile"
ORGANIZATION = "nmcompile sample models"

SURFACE_TYPE_NAMES = {
    GeomAbs_Plane: "Plane",
    GeomAbs_Cylinder: "Cylinder",
    GeomAbs_Cone: "Cone",
    GeomAbs_Sphere: "Sphere",
    GeomAbs_Torus: "Torus",
    GeomAbs_BezierSurface: "BezierSurface",
    GeomAbs_BSplineSurface: "BSplineSurface",
    GeomAbs_SurfaceOfRevolution: "SurfaceOfRevolution",
    GeomAbs_SurfaceOfExtrusion: "SurfaceOfExtrusion",
    GeomAbs_OffsetSurface: "OffsetSurface",
    GeomAbs_OtherSurface: "OtherSurface",
}


def out_path(name: str) -> Path:
    """Output path next to the scripts, whatever the current directory."""
    return HERE / name


def as_occ(shape) -> TopoDS_Shape:
    """Accept a cadquery Shape/Workplane or a raw TopoDS_Shape."""
    if hasattr(shape, "val"):  # cq.Workplane
        shape = shape.val()
    if hasattr(shape, "wrapped"):  # cq.Shape
        shape = shape.wrapped
    return shape


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------

def write_step(shape, path: Path, product_name: str, pcurves: bool = True) -> Path:
    """Write a STEP AP214 file with a pinned header (byte-stable).

    ``pcurves=False`` writes edges without their 2-D parameter-space curves
    (``write.surfacecurve.mode = 0``), as several CAD exporters do; readers
    then rebuild them by projection.
    """
    shape = as_occ(shape)
    STEPControl_Controller.Init_s()
    Interface_Static.SetCVal_s("write.step.schema", "AP214IS")
    Interface_Static.SetCVal_s("write.step.unit", "MM")
    Interface_Static.SetIVal_s("write.surfacecurve.mode", 1 if pcurves else 0)
    Interface_Static.SetCVal_s("write.step.product.name", product_name)
    writer = STEPControl_Writer()
    if writer.Transfer(shape, STEPControl_AsIs) != IFSelect_RetDone:
        raise RuntimeError(f"STEP transfer failed for {path}")
    if writer.Write(str(path)) != IFSelect_RetDone:
        raise RuntimeError(f"STEP write failed for {path}")
    _pin_step_header(path, product_name)
    return path


def _pin_step_header(path: Path, product_name: str) -> None:
    """Replace the FILE_NAME record (timestamp, author, organisation) with fixed
    values and pin the PRODUCT name (OCC appends a per-process counter)."""
    text = path.read_text()
    m = re.search(r"FILE_NAME\(.*?\);\n", text, flags=re.S)
    if not m:
        raise RuntimeError(f"no FILE_NAME header in {path}")
    file_name = (
        f"FILE_NAME('{path.name}','{FIXED_STEP_TIMESTAMP}',('{AUTHOR}'),\n"
        f"  ('{ORGANIZATION}'),'Open CASCADE STEP processor','nmcompile sample_models'\n"
        f"  ,'');\n"
    )
    text = text[: m.start()] + file_name + text[m.end():]
    text, n = re.subn(r"PRODUCT\('(?:[^']|'')*',\s*'(?:[^']|'')*'",
                      f"PRODUCT('{product_name}','{product_name}'", text, count=1)
    if n != 1:
        raise RuntimeError(f"no PRODUCT entity in {path}")
    path.write_text(text)


def write_iges(shapes, path: Path, brep_mode: int = 0, pcurves: bool = True) -> Path:
    """Write IGES; ``brep_mode`` 0 = faces as trimmed surfaces (144), 1 = BRep (186/514).

    ``shapes`` is one shape or an iterable of shapes, each added separately.
    """
    IGESControl_Controller.Init_s()
    Interface_Static.SetIVal_s("write.surfacecurve.mode", 1 if pcurves else 0)
    Interface_Static.SetCVal_s("write.iges.header.author", AUTHOR)
    Interface_Static.SetCVal_s("write.iges.header.company", ORGANIZATION)
    Interface_Static.SetCVal_s("write.iges.header.product", path.stem)
    Interface_Static.SetCVal_s("write.iges.header.receiver", "nmcompile")
    writer = IGESControl_Writer("MM", brep_mode)
    if not isinstance(shapes, (list, tuple)):
        shapes = [shapes]
    for s in shapes:
        if not writer.AddShape(as_occ(s)):
            raise RuntimeError(f"IGES AddShape failed for {path}")
    writer.ComputeModel()
    model = writer.Model()
    gs = model.GlobalSection()
    gs.SetDate(TCollection_HAsciiString(FIXED_IGES_DATE))
    gs.SetLastChangeDate(TCollection_HAsciiString(FIXED_IGES_DATE))
    gs.SetFileName(TCollection_HAsciiString(path.name))
    gs.SetAuthorName(TCollection_HAsciiString(AUTHOR))      # default: the login name
    gs.SetCompanyName(TCollection_HAsciiString(ORGANIZATION))
    model.SetGlobalSection(gs)
    if not writer.Write(str(path)):
        raise RuntimeError(f"IGES write failed for {path}")
    _pin_iges_dates(path)
    return path


def _pin_iges_dates(path: Path) -> None:
    """Belt and braces: any remaining 15H<date> in the global section is pinned."""
    lines = path.read_text().splitlines(keepends=True)
    out = []
    for ln in lines:
        if len(ln) >= 73 and ln[72] == "G":
            body = re.sub(r"15H\d{8}\.\d{6}", "15H" + FIXED_IGES_DATE, ln[:72])
            ln = body + ln[72:]
        out.append(ln)
    path.write_text("".join(out))


# --------------------------------------------------------------------------
# Reading back / reporting
# --------------------------------------------------------------------------

def read_back(path: Path) -> TopoDS_Shape:
    path = Path(path)
    if path.suffix.lower() in (".step", ".stp"):
        reader = STEPControl_Reader()
    else:
        IGESControl_Controller.Init_s()
        reader = IGESControl_Reader()
    if reader.ReadFile(str(path)) != IFSelect_RetDone:
        raise RuntimeError(f"cannot read {path}")
    reader.TransferRoots()
    return reader.OneShape()


def count(shape, kind) -> int:
    m = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, kind, m)
    return m.Extent()


def faces(shape):
    m = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(shape, TopAbs_FACE, m)
    return [TopoDS.Face_s(m.FindKey(i)) for i in range(1, m.Extent() + 1)]


def surface_types(shape) -> Counter:
    return Counter(SURFACE_TYPE_NAMES.get(BRepAdaptor_Surface(f).GetType(), "?") for f in faces(shape))


def shared_edge_count(shape) -> int:
    """Number of edges bounding two or more faces (0 for a surface soup)."""
    emap = TopTools_IndexedDataMapOfShapeListOfShape()
    TopExp.MapShapesAndAncestors_s(shape, TopAbs_EDGE, TopAbs_FACE, emap)
    return sum(1 for i in range(1, emap.Extent() + 1) if emap.FindFromIndex(i).Size() > 1)


def faces_with_inner_loops(shape) -> int:
    n = 0
    for f in faces(shape):
        if count(f, TopAbs_WIRE) > 1:
            n += 1
    return n


def bbox(shape):
    box = Bnd_Box()
    BRepBndLib.AddOptimal_s(shape, box, False, False)
    x0, y0, z0, x1, y1, z1 = box.Get()
    return (x0, y0, z0), (x1, y1, z1)


def report(path: Path) -> dict:
    """Read ``path`` back with OCP and summarise it."""
    path = Path(path)
    shape = read_back(path)
    (x0, y0, z0), (x1, y1, z1) = bbox(shape)
    info = {
        "file": path.name,
        "bytes": path.stat().st_size,
        "faces": count(shape, TopAbs_FACE),
        "shells": count(shape, TopAbs_SHELL),
        "solids": count(shape, TopAbs_SOLID),
        "edges": count(shape, TopAbs_EDGE),
        "shared_edges": shared_edge_count(shape),
        "faces_with_inner_loops": faces_with_inner_loops(shape),
        "valid": bool(BRepCheck_Analyzer(shape).IsValid()),
        "surface_types": dict(sorted(surface_types(shape).items())),
        "bbox_mm": [round(v, 2) + 0.0 for v in (x0, y0, z0, x1, y1, z1)],
    }
    return info


def print_report(info: dict) -> None:
    kb = info["bytes"] / 1024
    print(f"{info['file']}: {kb:.0f} KiB, faces={info['faces']} shells={info['shells']} "
          f"solids={info['solids']} edges={info['edges']} shared_edges={info['shared_edges']} "
          f"inner-loop faces={info['faces_with_inner_loops']} valid={info['valid']}")
    print(f"  surface types: {info['surface_types']}")
    print(f"  bbox (mm): {info['bbox_mm']}")
