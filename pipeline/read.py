"""Stage 1, read: a STEP / IGES / BREP model to B-spline patches and their trims.

The only module that imports OCP (Open CASCADE). Everything after this stage
works on the arrays it returns, through ``nmcompile.nurbs``.

Example::

    from nmcompile.read import read, ReadOptions
    result = read("model.step", ReadOptions(strict=False))
    result.groups["patches"]["degree_u"]     # one entry per patch
    result.skipped                            # [(face_id, instance, reason)]

What it produces (layout: ``schemas/nmcompile.read-1.0.json``):

- every face of every placed instance becomes a patch: degrees, full knot
  vectors, homogeneous poles (w*x, w*y, w*z, w), the rational flag, the face
  orientation and its parameter domain;
- its trimming loops (outer first) as ordered edge uses, each with its pcurve
  as a 2D B-spline in the same parameter as the edge's 3D curve;
- every edge (per placed instance) with its 3D B-spline, range, vertices,
  tolerance, and the patches that use it in the CAD topology;
- instances (name path, placement), materials (sRGB + alpha, names).

Contributor notes:

- Faces are converted one by one with ``BRepBuilderAPI_NurbsConvert``;
  converting the whole shape at once corrupted pcurves on a filleted
  revolved part (STACK-NOTES). Each converted edge is mapped back to its
  original edge with ``ModifiedShape`` so the topology (shared edges between
  faces) survives conversion.
- Uses are chained into loops by UV end points rather than trusting
  ``BRepTools_WireExplorer`` (which dropped edges on some faces) or the
  stored order of the wire.
- Periodic knot vectors are made non-periodic on a copy (exact, but
  unclamped): the evaluator supports unclamped knots.
- OCCT prints to the process's stdout; the read runs with file descriptor 1
  redirected so its chatter ends up in our log, never in a farm's output.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
from dataclasses import dataclass, field
from typing import ClassVar
from pathlib import Path

import numpy as np

from .errors import BadInputError, MissingInputError
from .options import StageOptions, option
from .scale import model_extent
from .stage import Stage, StageData

log = logging.getLogger("nmcompile.read")

FORMATS = {".step": "step", ".stp": "step", ".p21": "step", ".iges": "iges", ".igs": "iges",
           ".brep": "brep", ".brp": "brep"}
DEFAULT_MATERIAL = ("default", (0.8, 0.8, 0.8, 1.0))


@dataclass(frozen=True)
class ReadOptions(StageOptions):
    """Options of the read stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "read"
    strict: bool = option(False, "A face that cannot become a patch is an error instead of a listed, skipped face.")
    format: str = option("auto", "auto (from the file extension, then the file's first bytes), step, iges or brep.",
                         choices=("auto", "step", "iges", "brep"))


@dataclass
class ReadResult(StageData):
    skipped: list = field(default_factory=list)  # (face_id, instance, reason)


# --------------------------------------------------------------------------
# OCCT console capture


@contextlib.contextmanager
def _captured_stdout():
    """Redirect fd 1 (where OCCT's printers write) to a temp file; yield a reader."""
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    buf = tempfile.TemporaryFile(mode="w+b")
    os.dup2(buf.fileno(), 1)
    box = {"text": ""}
    try:
        yield box
    finally:
        try:
            sys.stdout.flush()
        except Exception:
            pass
        os.dup2(saved, 1)
        os.close(saved)
        buf.seek(0)
        box["text"] = buf.read().decode("utf-8", "replace")
        buf.close()
        for line in box["text"].splitlines():
            if line.strip():
                log.debug("OCCT: %s", line.rstrip())


def _occt_reason(text: str) -> str:
    """The most telling line OCCT printed (for one-line errors)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)  # OCCT colours its errors on a tty
    lines = [l.strip(" *") for l in text.splitlines() if l.strip(" *")]
    for key in ("Undefined Parsing", "Error", "error", "Fail", "fail"):
        for l in lines:
            if key in l:
                return l[:200]
    return lines[-1][:200] if lines else ""


# --------------------------------------------------------------------------
# Loading into an XCAF document (or a plain shape for .brep)


def _detect_format(path: Path, fmt: str) -> str:
    if fmt != "auto":
        return fmt
    ext = path.suffix.lower()
    if ext in FORMATS:
        return FORMATS[ext]
    head = path.open("rb").read(2048)
    if b"ISO-10303-21" in head:
        return "step"
    if b"DBRep_DrawableShape" in head or b"CASCADE Topology" in head:
        return "brep"
    if len(head) > 72 and head[72:73] in (b"S", b"G"):
        return "iges"
    raise BadInputError(f"{path}: unknown model format (expected .step/.stp, .iges/.igs or .brep)")


@dataclass
class _Leaf:
    """A placed part: its part-local shape, placement and names."""

    name_path: str
    shape: object  # located TopoDS_Shape
    transform: np.ndarray  # 3x4
    color: tuple | None
    face_colors: object  # _FaceColors of the part's faces


class _FaceColors:
    """Face -> rgba by the face's TShape (placements stripped on both sides)."""

    def __init__(self):
        from OCP.TopTools import TopTools_IndexedMapOfShape

        self.map = TopTools_IndexedMapOfShape()
        self.rgba: list = []

    def add(self, face, rgba):
        from OCP.TopLoc import TopLoc_Location

        face = face.Located(TopLoc_Location())
        if self.map.FindIndex(face) == 0:
            self.map.Add(face)
            self.rgba.append(rgba)

    def get(self, face, default):
        from OCP.TopLoc import TopLoc_Location

        k = self.map.FindIndex(face.Located(TopLoc_Location()))
        return self.rgba[k - 1] if k else default


def _label_name(label):
    from OCP.TDataStd import TDataStd_Name

    # FindAttribute on a missing name segfaulted (STACK-NOTES): test first.
    if not label.IsAttribute(TDataStd_Name.GetID_s()):
        return None
    n = TDataStd_Name()
    label.FindAttribute(TDataStd_Name.GetID_s(), n)
    return n.Get().ToExtString()


def _label_color(color_tool, label):
    from OCP.Quantity import Quantity_ColorRGBA, Quantity_TOC_sRGB
    from OCP.XCAFDoc import XCAFDoc_ColorGen, XCAFDoc_ColorSurf, XCAFDoc_ColorTool

    for kind in (XCAFDoc_ColorSurf, XCAFDoc_ColorGen):
        c = Quantity_ColorRGBA()
        if XCAFDoc_ColorTool.GetColor_s(label, kind, c):
            rgb = c.GetRGB().Values(Quantity_TOC_sRGB)
            return (round(rgb[0], 6), round(rgb[1], 6), round(rgb[2], 6), round(c.Alpha(), 6))
    return None


def _trsf_matrix(loc) -> np.ndarray:
    t = loc.Transformation()
    return np.array([[t.Value(i, j) for j in range(1, 5)] for i in range(1, 4)], dtype=np.float64)


def _xcaf_leaves(doc):
    from OCP.TDF import TDF_Label, TDF_LabelSequence
    from OCP.TopLoc import TopLoc_Location
    from OCP.XCAFDoc import XCAFDoc_DocumentTool, XCAFDoc_ShapeTool

    shape_tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    color_tool = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    leaves: list[_Leaf] = []

    def face_colors(label):
        subs = TDF_LabelSequence()
        XCAFDoc_ShapeTool.GetSubShapes_s(label, subs)
        out = _FaceColors()
        for i in range(1, subs.Length() + 1):
            sl = subs.Value(i)
            c = _label_color(color_tool, sl)
            if c is None:
                continue
            sub = XCAFDoc_ShapeTool.GetShape_s(sl)
            from OCP.TopAbs import TopAbs_FACE
            from OCP.TopExp import TopExp_Explorer

            exp = TopExp_Explorer(sub, TopAbs_FACE)
            while exp.More():
                out.add(exp.Current(), c)
                exp.Next()
        return out

    def walk(label, loc, path, inherited):
        name = _label_name(label) or "part"
        color = _label_color(color_tool, label) or inherited
        if XCAFDoc_ShapeTool.IsAssembly_s(label):
            comps = TDF_LabelSequence()
            XCAFDoc_ShapeTool.GetComponents_s(label, comps, False)
            for i in range(1, comps.Length() + 1):
                comp = comps.Value(i)
                ref = TDF_Label()
                XCAFDoc_ShapeTool.GetReferredShape_s(comp, ref)
                cloc = loc.Multiplied(XCAFDoc_ShapeTool.GetLocation_s(comp))
                cname = _label_name(comp) or _label_name(ref) or "component"
                ccolor = _label_color(color_tool, comp) or color
                walk(ref, cloc, path + [cname], ccolor)
            return
        shape = XCAFDoc_ShapeTool.GetShape_s(label)
        if shape.IsNull():
            return
        part_path = path if path else [name]
        located = shape.Moved(loc)
        leaves.append(_Leaf("/".join(part_path), located, _trsf_matrix(loc), color, face_colors(label)))

    roots = TDF_LabelSequence()
    shape_tool.GetFreeShapes(roots)
    for i in range(1, roots.Length() + 1):
        root = roots.Value(i)
        walk(root, TopLoc_Location(), [_label_name(root) or f"root{i}"], None)
    return leaves


def _load(path: Path, fmt: str):
    """Read the file; return (leaves, declared unit, occt text)."""
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.UnitsMethods import UnitsMethods_LengthUnit
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    unit = "unknown"
    if fmt == "brep":
        from OCP.BRep import BRep_Builder
        from OCP.BRepTools import BRepTools
        from OCP.TopoDS import TopoDS_Shape

        shape = TopoDS_Shape()
        with _captured_stdout() as out:
            ok = BRepTools.Read_s(shape, str(path), BRep_Builder())
        if not ok or shape.IsNull():
            raise BadInputError(f"{path}: not a readable OCCT .brep file {_occt_reason(out['text'])}".strip())
        ident = np.hstack([np.eye(3), np.zeros((3, 1))])
        return [_Leaf(path.stem, shape, ident, None, _FaceColors())], "mm (assumed: .brep has no unit)", out["text"]

    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    # Coordinates come out in millimetres whatever the file declares.
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 1.0, UnitsMethods_LengthUnit.UnitsMethods_LengthUnit_Millimeter)
    with _captured_stdout() as out:
        if fmt == "step":
            from OCP.STEPCAFControl import STEPCAFControl_Reader

            reader = STEPCAFControl_Reader()
        else:
            from OCP.IGESCAFControl import IGESCAFControl_Reader

            reader = IGESCAFControl_Reader()
        reader.SetColorMode(True)
        reader.SetNameMode(True)
        status = reader.ReadFile(str(path))
        if status == IFSelect_RetDone:
            unit = _declared_unit(reader, fmt)
            transferred = reader.Transfer(doc)
        else:
            transferred = False
    if status != IFSelect_RetDone:
        reason = _occt_reason(out["text"]) or f"OCCT status {status.name}"
        raise BadInputError(f"{path}: unreadable {fmt.upper()} file: {reason}")
    if not transferred:
        raise BadInputError(f"{path}: OCCT could not transfer the {fmt.upper()} model: {_occt_reason(out['text'])}")
    with _captured_stdout() as out2:
        leaves = _xcaf_leaves(doc)
    return leaves, unit, out["text"] + out2["text"]


def _declared_unit(reader, fmt: str) -> str:
    try:
        if fmt == "step":
            from OCP.TColStd import TColStd_SequenceOfAsciiString

            lu, au, su = (TColStd_SequenceOfAsciiString() for _ in range(3))
            reader.ChangeReader().FileUnits(lu, au, su)
            names = sorted({lu.Value(i).ToCString() for i in range(1, lu.Length() + 1)})
            return ",".join(names) or "unknown"
        return reader.IGESModel().GlobalSection().UnitName().ToCString() or "unknown"
    except Exception as exc:  # the unit is informative only
        log.debug("declared unit not found: %s", exc)
        return "unknown"


# --------------------------------------------------------------------------
# Geometry extraction


def _bspline_surface(face):
    from OCP.BRep import BRep_Tool
    from OCP.GeomConvert import GeomConvert

    surf = BRep_Tool.Surface_s(face)
    bs = GeomConvert.SurfaceToBSplineSurface_s(surf)
    if bs.IsUPeriodic() or bs.IsVPeriodic():
        bs = bs.Copy()  # OCP returns the most derived type: a Geom_BSplineSurface
        if bs.IsUPeriodic():
            bs.SetUNotPeriodic()
        if bs.IsVPeriodic():
            bs.SetVNotPeriodic()
    nu, nv = bs.NbUPoles(), bs.NbVPoles()
    poles = bs.Poles()
    weights = bs.Weights() if bs.IsURational() or bs.IsVRational() else None
    pw = np.empty((nu, nv, 4))
    for i in range(1, nu + 1):
        for j in range(1, nv + 1):
            p = poles.Value(i, j)
            w = weights.Value(i, j) if weights is not None else 1.0
            pw[i - 1, j - 1] = (p.X() * w, p.Y() * w, p.Z() * w, w)
    ku = bs.UKnotSequence()
    kv = bs.VKnotSequence()
    knots_u = np.array([ku.Value(i) for i in range(ku.Lower(), ku.Upper() + 1)])
    knots_v = np.array([kv.Value(i) for i in range(kv.Lower(), kv.Upper() + 1)])
    return bs.UDegree(), bs.VDegree(), knots_u, knots_v, pw, weights is not None


def _bspline_curve3d(curve, first, last):
    from OCP.Geom import Geom_BSplineCurve, Geom_TrimmedCurve
    from OCP.GeomConvert import GeomConvert

    bs = curve if isinstance(curve, Geom_BSplineCurve) else None
    if bs is None:
        # Lines are infinite: trim before conversion (STACK-NOTES).
        bs = GeomConvert.CurveToBSplineCurve_s(Geom_TrimmedCurve(curve, first, last))
    if bs.IsPeriodic():
        bs = bs.Copy()
        bs.SetNotPeriodic()
    n = bs.NbPoles()
    poles, rational = bs.Poles(), bs.IsRational()
    weights = bs.Weights() if rational else None
    pw = np.empty((n, 4))
    for i in range(1, n + 1):
        p = poles.Value(i)
        w = weights.Value(i) if rational else 1.0
        pw[i - 1] = (p.X() * w, p.Y() * w, p.Z() * w, w)
    ks = bs.KnotSequence()
    return bs.Degree(), np.array([ks.Value(i) for i in range(ks.Lower(), ks.Upper() + 1)]), pw


def _bspline_curve2d(curve, first, last):
    from OCP.Geom2d import Geom2d_BSplineCurve, Geom2d_TrimmedCurve
    from OCP.Geom2dConvert import Geom2dConvert

    bs = curve if isinstance(curve, Geom2d_BSplineCurve) else None
    if bs is None:
        bs = Geom2dConvert.CurveToBSplineCurve_s(Geom2d_TrimmedCurve(curve, first, last))
    if bs.IsPeriodic():
        bs = bs.Copy()
        bs.SetNotPeriodic()
    n = bs.NbPoles()
    poles, rational = bs.Poles(), bs.IsRational()
    weights = bs.Weights() if rational else None
    pw = np.empty((n, 3))
    for i in range(1, n + 1):
        p = poles.Value(i)
        w = weights.Value(i) if rational else 1.0
        pw[i - 1] = (p.X() * w, p.Y() * w, w)
    ks = bs.KnotSequence()
    return bs.Degree(), np.array([ks.Value(i) for i in range(ks.Lower(), ks.Upper() + 1)]), pw


@dataclass
class _Use:
    edge: int
    reversed: bool
    seam: bool
    degenerate: bool
    rng: tuple
    degree: int
    knots: np.ndarray
    pw: np.ndarray
    uv_start: np.ndarray = None
    uv_end: np.ndarray = None
    v_start: int = -1
    v_end: int = -1


def _chain(uses: list[_Use]) -> list[_Use]:
    """Order uses head to tail: by shared vertex first, then nearest in UV.

    The vertex decides (UV end points of broken sliver faces can point the
    wrong way); UV breaks ties between uses starting at the same vertex
    (seams, poles) and bridges files whose loops do not share vertices.
    """
    if len(uses) <= 2:
        return uses
    rest = list(range(1, len(uses)))
    order = [0]
    while rest:
        cur = uses[order[-1]]
        d = [float(np.linalg.norm(uses[k].uv_start - cur.uv_end)) + (0.0 if uses[k].v_start == cur.v_end else 1e300)
             for k in rest]
        if min(d) >= 1e300:
            d = [float(np.linalg.norm(uses[k].uv_start - cur.uv_end)) for k in rest]
        order.append(rest.pop(int(np.argmin(d))))
    return [uses[k] for k in order]


class _Topology:
    """Global edge and vertex tables, keyed by located OCCT shapes."""

    def __init__(self):
        from OCP.TopTools import TopTools_IndexedMapOfShape

        self.edge_map = TopTools_IndexedMapOfShape()
        self.vertex_map = TopTools_IndexedMapOfShape()
        self.edges: list[dict] = []
        self.vertices: list[tuple] = []

    def vertex(self, v) -> int:
        from OCP.BRep import BRep_Tool

        idx = self.vertex_map.FindIndex(v)
        if idx == 0:
            idx = self.vertex_map.Add(v)
            p = BRep_Tool.Pnt_s(v)
            self.vertices.append(((p.X(), p.Y(), p.Z()), BRep_Tool.Tolerance_s(v)))
        return idx - 1

    def edge(self, orig_edge, conv_edge) -> int:
        """Index of an original edge; its geometry taken from the converted edge."""
        from OCP.BRep import BRep_Tool
        from OCP.TopAbs import TopAbs_FORWARD
        from OCP.TopExp import TopExp
        from OCP.TopoDS import TopoDS

        idx = self.edge_map.FindIndex(orig_edge)
        if idx:
            return idx - 1
        idx = self.edge_map.Add(orig_edge) - 1
        fwd = TopoDS.Edge_s(orig_edge.Oriented(TopAbs_FORWARD))
        v0 = self.vertex(TopExp.FirstVertex_s(fwd))
        v1 = self.vertex(TopExp.LastVertex_s(fwd))
        ce = TopoDS.Edge_s(conv_edge.Oriented(TopAbs_FORWARD))
        first, last = BRep_Tool.Range_s(ce)
        # The flag lives on the original edge; conversion may not carry it.
        degenerate = BRep_Tool.Degenerated_s(orig_edge) or BRep_Tool.Degenerated_s(ce)
        if degenerate:
            p = np.array(self.vertices[v0][0])
            deg, knots, pw = 1, np.array([first, first, last, last]), np.array([[*p, 1.0], [*p, 1.0]])
        else:
            curve = BRep_Tool.Curve_s(ce, 0.0, 0.0)
            deg, knots, pw = _bspline_curve3d(curve, first, last)
        self.edges.append(dict(degree=deg, knots=knots, pw=pw, range=(first, last), vertices=(v0, v1),
                               tolerance=BRep_Tool.Tolerance_s(orig_edge), degenerate=degenerate,
                               seam=False, faces=set()))
        return idx


def _convert_face(face, topo: _Topology):
    """One face to (surface arrays, loops of uses, domain). Raises on failure."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepBuilderAPI import BRepBuilderAPI_NurbsConvert
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_FORWARD, TopAbs_REVERSED, TopAbs_WIRE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.TopTools import TopTools_IndexedMapOfShape

    fwd_face = TopoDS.Face_s(face.Oriented(TopAbs_FORWARD))
    conv_edges = TopTools_IndexedMapOfShape()
    originals = []
    if _already_bspline(fwd_face):
        # Nothing to convert: NurbsConvert would only spend ~50 ms per face.
        nface = fwd_face
    else:
        conv = BRepBuilderAPI_NurbsConvert(fwd_face, True)
        if not conv.IsDone():
            raise ValueError("BRepBuilderAPI_NurbsConvert failed")
        nface = TopoDS.Face_s(conv.Shape())
    exp = TopExp_Explorer(fwd_face, TopAbs_EDGE)
    while exp.More():
        e = TopoDS.Edge_s(exp.Current())
        ne = e if nface is fwd_face else TopoDS.Edge_s(conv.ModifiedShape(e))
        if conv_edges.FindIndex(ne) == 0:
            conv_edges.Add(ne)
            originals.append(e)
        exp.Next()
    surface = _bspline_surface(nface)
    umin, umax, vmin, vmax = BRepTools.UVBounds_s(nface)

    outer = BRepTools.OuterWire_s(nface)
    loops = []
    wexp = TopExp_Explorer(nface, TopAbs_WIRE)
    while wexp.More():
        wire = wexp.Current()
        uses = []
        eexp = TopExp_Explorer(wire, TopAbs_EDGE)
        while eexp.More():
            ne = TopoDS.Edge_s(eexp.Current())
            k = conv_edges.FindIndex(ne)
            if k == 0:
                raise ValueError("edge lost in NURBS conversion")
            eid = topo.edge(originals[k - 1], ne)
            first, last = BRep_Tool.Range_s(ne, nface)
            c2d = BRep_Tool.CurveOnSurface_s(ne, nface, 0.0, 0.0)
            if c2d is None:
                raise ValueError(f"edge {eid} has no pcurve on the face")
            deg, knots, pw = _bspline_curve2d(c2d, first, last)
            rev = ne.Orientation() == TopAbs_REVERSED
            seam = BRep_Tool.IsClosed_s(ne, nface)
            use = _Use(eid, rev, seam, topo.edges[eid]["degenerate"], (first, last), deg, knots, pw)
            pa, pb = c2d.Value(first), c2d.Value(last)
            a, b = np.array([pa.X(), pa.Y()]), np.array([pb.X(), pb.Y()])
            use.uv_start, use.uv_end = (b, a) if rev else (a, b)
            v0, v1 = topo.edges[eid]["vertices"]
            use.v_start, use.v_end = (v1, v0) if rev else (v0, v1)
            uses.append(use)
            eexp.Next()
        if uses:
            loops.append((wire.IsSame(outer), _chain(uses)))
        wexp.Next()
    if not loops:
        raise ValueError("face has no trimming loop")
    loops.sort(key=lambda l: not l[0])  # outer loop first, stable otherwise
    return surface, loops, (umin, umax, vmin, vmax), BRep_Tool.Tolerance_s(nface)


def _already_bspline(face) -> bool:
    """True when the surface, every pcurve and every 3D curve is a B-spline or line.

    Lines convert exactly with the same parameter, so such a face keeps the
    SameParameter property without OCCT's conversion.
    """
    from OCP.BRep import BRep_Tool
    from OCP.Geom import Geom_BSplineCurve, Geom_BSplineSurface, Geom_Line
    from OCP.Geom2d import Geom2d_BSplineCurve, Geom2d_Line
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    if not isinstance(BRep_Tool.Surface_s(face), Geom_BSplineSurface):
        return False
    exp = TopExp_Explorer(face, TopAbs_EDGE)
    while exp.More():
        e = TopoDS.Edge_s(exp.Current())
        exp.Next()
        if not isinstance(BRep_Tool.CurveOnSurface_s(e, face, 0.0, 0.0), (Geom2d_BSplineCurve, Geom2d_Line)):
            return False
        if BRep_Tool.Degenerated_s(e):
            continue
        if not isinstance(BRep_Tool.Curve_s(e, 0.0, 0.0), (Geom_BSplineCurve, Geom_Line)):
            return False
    return True


def _surface_type(face) -> str:
    from OCP.BRepAdaptor import BRepAdaptor_Surface

    name = str(BRepAdaptor_Surface(face).GetType()).split(".")[-1]
    return name.replace("GeomAbs_", "").replace("SurfaceOf", "")


# --------------------------------------------------------------------------
# The stage


def read(path, options: ReadOptions = ReadOptions()) -> ReadResult:
    """Read a model file; every face becomes a patch (or a listed skip)."""
    options.validate()
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: no such file")
    try:
        path.open("rb").close()
    except OSError as exc:
        raise MissingInputError(f"{path}: cannot open: {exc.strerror}") from exc
    fmt = _detect_format(path, options.format)

    from OCP.BRep import BRep_Tool
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.TopTools import TopTools_IndexedMapOfShape

    leaves, unit, occt_text = _load(path, fmt)

    topo = _Topology()
    face_map = TopTools_IndexedMapOfShape()
    materials: dict[tuple, int] = {}
    material_names: list[str] = []
    patches: list[dict] = []
    skipped: list[tuple] = []

    def material(rgba):
        if rgba is None:
            rgba = DEFAULT_MATERIAL[1]
        if rgba not in materials:
            materials[rgba] = len(materials)
            material_names.append("default" if rgba == DEFAULT_MATERIAL[1] else
                                  "srgb_%02x%02x%02x_a%03d" % (*(int(round(c * 255)) for c in rgba[:3]), int(round(rgba[3] * 100))))
        return materials[rgba]

    with _captured_stdout() as out:
        for inst, leaf in enumerate(leaves):
            exp = TopExp_Explorer(leaf.shape, TopAbs_FACE)
            while exp.More():
                face = TopoDS.Face_s(exp.Current())
                exp.Next()
                if face_map.FindIndex(face):
                    continue
                face_id = face_map.Add(face) - 1
                stype = _surface_type(face)
                if BRep_Tool.Surface_s(face) is None or stype == "OtherSurface":
                    skipped.append((face_id, inst, "no surface (tessellated-only face)"))
                    continue
                try:
                    surface, loops, domain, tol = _convert_face(face, topo)
                except Exception as exc:  # any OCCT failure is reported per face
                    skipped.append((face_id, inst, f"conversion failed: {' '.join(str(exc).split()) or type(exc).__name__}"))
                    continue
                rgba = leaf.face_colors.get(face, leaf.color)
                patches.append(dict(face_id=face_id, instance=inst, surface=surface, loops=loops, domain=domain,
                                    tolerance=tol, reversed=face.Orientation() == TopAbs_REVERSED,
                                    material=material(rgba), surface_type=stype))
    occt_text += out["text"]
    bbox = _bbox(leaves)

    for face_id, inst, reason in skipped:
        log.warning("%s: face %d (instance %s) skipped: %s", path, face_id, leaves[inst].name_path, reason)
    if options.strict and skipped:
        f, i, r = skipped[0]
        raise BadInputError(f"{path}: face {f} cannot become a patch ({r}); {len(skipped)} such faces (--strict)")
    if not patches:
        what = (f"none of its {len(skipped)} faces could be converted (face {skipped[0][0]}: {skipped[0][2]})"
                if skipped else "it has no faces (wireframe or empty model)")
        raise BadInputError(f"{path}: no usable face: {what}")
    if not materials:
        material(None)

    groups = _assemble(patches, topo, leaves, materials, material_names, skipped)
    _honest_tolerances(groups)
    attrs = dict(source_file=path.name, source_format=fmt, source_unit=unit, length_unit="mm", bbox_mm=bbox,
                 extent_mm=model_extent(bbox))
    return ReadResult(groups=groups, attrs=attrs, skipped=skipped)


def _bbox(leaves) -> list:
    """Axis-aligned box of the model in mm (edge/vertex tolerances included)."""
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    for leaf in leaves:
        BRepBndLib.Add_s(leaf.shape, box, False)
    if box.IsVoid():
        return [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    x0, y0, z0, x1, y1, z1 = box.Get()
    return [[round(x0, 9), round(y0, 9), round(z0, 9)], [round(x1, 9), round(y1, 9), round(z1, 9)]]


def _csr(arrays, dtype, width=None):
    """Flat array + offsets from a list of arrays (CSR)."""
    lengths = [len(a) for a in arrays]
    offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    if arrays and sum(lengths):
        flat = np.concatenate([np.asarray(a, dtype=dtype) for a in arrays if len(a)])
    else:
        flat = np.zeros((0,) if width is None else (0, width), dtype=dtype)
    return flat, offsets


def _assemble(patches, topo, leaves, materials, material_names, skipped):
    P = len(patches)
    loops, uses = [], []
    for pi, p in enumerate(patches):
        for outer, luses in p["loops"]:
            loops.append((pi, outer, len(uses), len(luses)))
            for u in luses:
                uses.append(u)
                e = topo.edges[u.edge]
                e["faces"].add(pi)
                e["seam"] = e["seam"] or u.seam
    loop_counts = np.zeros(P, dtype=np.int64)
    for pi, *_ in loops:
        loop_counts[pi] += 1

    g = {}
    s = [p["surface"] for p in patches]
    ku, ku_off = _csr([x[2] for x in s], np.float64)
    kv, kv_off = _csr([x[3] for x in s], np.float64)
    pw, pw_off = _csr([x[4].reshape(-1, 4) for x in s], np.float64, 4)
    loop_off = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(loop_counts, out=loop_off[1:])
    g["patches"] = dict(
        face_id=np.array([p["face_id"] for p in patches], np.int32),
        instance=np.array([p["instance"] for p in patches], np.int32),
        surface_type=[p["surface_type"] for p in patches],
        degree_u=np.array([x[0] for x in s], np.int32),
        degree_v=np.array([x[1] for x in s], np.int32),
        n_poles_u=np.array([x[4].shape[0] for x in s], np.int32),
        n_poles_v=np.array([x[4].shape[1] for x in s], np.int32),
        knots_u=ku, knots_u_offsets=ku_off, knots_v=kv, knots_v_offsets=kv_off,
        poles=pw, poles_offsets=pw_off,
        rational=np.array([x[5] for x in s], np.uint8),
        reversed=np.array([p["reversed"] for p in patches], np.uint8),
        domain=np.array([p["domain"] for p in patches], np.float64).reshape(P, 4),
        tolerance=np.array([p["tolerance"] for p in patches], np.float64),
        material=np.array([p["material"] for p in patches], np.int32),
        loop_offsets=loop_off,
    )
    use_off = np.zeros(len(loops) + 1, dtype=np.int64)
    np.cumsum([l[3] for l in loops], out=use_off[1:])
    g["loops"] = dict(
        patch=np.array([l[0] for l in loops], np.int32),
        outer=np.array([l[1] for l in loops], np.uint8),
        use_offsets=use_off,
    )
    uk, uk_off = _csr([u.knots for u in uses], np.float64)
    up, up_off = _csr([u.pw for u in uses], np.float64, 3)
    g["uses"] = dict(
        edge=np.array([u.edge for u in uses], np.int32),
        reversed=np.array([u.reversed for u in uses], np.uint8),
        seam=np.array([u.seam for u in uses], np.uint8),
        degenerate=np.array([u.degenerate for u in uses], np.uint8),
        range=np.array([u.rng for u in uses], np.float64).reshape(-1, 2),
        degree=np.array([u.degree for u in uses], np.int32),
        knots=uk, knots_offsets=uk_off, poles=up, poles_offsets=up_off,
    )
    E = topo.edges
    ek, ek_off = _csr([e["knots"] for e in E], np.float64)
    ep, ep_off = _csr([e["pw"] for e in E], np.float64, 4)
    ef, ef_off = _csr([sorted(e["faces"]) for e in E], np.int32)
    g["edges"] = dict(
        degree=np.array([e["degree"] for e in E], np.int32),
        knots=ek, knots_offsets=ek_off, poles=ep, poles_offsets=ep_off,
        range=np.array([e["range"] for e in E], np.float64).reshape(-1, 2),
        vertices=np.array([e["vertices"] for e in E], np.int32).reshape(-1, 2),
        tolerance=np.array([e["tolerance"] for e in E], np.float64),
        degenerate=np.array([e["degenerate"] for e in E], np.uint8),
        seam=np.array([e["seam"] for e in E], np.uint8),
        faces=ef, face_offsets=ef_off,
    )
    g["vertices"] = dict(
        position=np.array([v[0] for v in topo.vertices], np.float64).reshape(-1, 3),
        tolerance=np.array([v[1] for v in topo.vertices], np.float64),
    )
    g["instances"] = dict(
        name=[l.name_path for l in leaves],
        transform=np.array([l.transform for l in leaves], np.float64).reshape(-1, 3, 4),
    )
    rgba = sorted(materials, key=materials.get)
    g["materials"] = dict(name=list(material_names), rgba=np.array(rgba, np.float32).reshape(-1, 4))
    g["skipped"] = dict(
        face_id=np.array([s[0] for s in skipped], np.int32),
        instance=np.array([s[1] for s in skipped], np.int32),
        reason=[s[2] for s in skipped],
    )
    return g


def _honest_tolerances(groups: dict, samples: int = 513, margin: float = 1.25) -> None:
    """Raise edge and vertex tolerances to the deviations the geometry has.

    Files declare tolerances their own pcurves do not keep (measured: up to
    316x on repatch_hpdc, 3,500x on nist_ctc_02, also per OCCT's own
    projection). Downstream stages sew and bound errors with these
    tolerances, so each edge's tolerance becomes at least `margin` times the
    largest same-parameter distance |S(pcurve(t)) - C(t)| over `samples`
    parameters of every use, spaced densest at the ends where the deviations
    spike (same-parameter distance bounds the distance to the curve as a
    set), and each vertex's at least the distance to the
    curve and pcurve ends that meet there. The file's values are kept as
    `declared_tolerance`.
    """
    from .model import ReadModel
    from .nurbs import curve_points, surface_points

    m = ReadModel(groups)
    e, v = groups["edges"], groups["vertices"]
    edge_dev = np.zeros(m.n_edges)
    vert_dev = np.zeros(len(v["position"]))
    vpos, evert = v["position"], e["vertices"]
    x = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, samples))
    per_span = np.linspace(0.0, 1.0, 17)[1:-1]
    curves = {}
    for i in range(m.n_patches):
        s = m.surface(i)
        uses = [k for loop in m.loops_of(i) for k in m.uses_of(loop)]
        if not uses:
            continue
        ts, uvs = [], []
        for k in uses:
            ed = int(m.use_edge[k])
            if ed not in curves:
                curves[ed] = None if m.edge_degenerate[ed] else m.edge_curve(ed)
            a, b = m.use_range[k]
            pc = m.pcurve(k)
            # Dense knot vectors make the deviation oscillate span by span:
            # sample every span of both curves, not only a uniform set.
            knots = pc.knots if curves[ed] is None else np.concatenate([pc.knots, curves[ed].knots])
            kn = np.unique(np.clip(knots, min(a, b), max(a, b)))
            inner = (kn[:-1, None] + np.diff(kn)[:, None] * per_span).ravel()
            t = np.concatenate([a + (b - a) * x, inner])
            ts.append(t)
            uvs.append(curve_points(pc, t))
        uv = np.concatenate(uvs)
        p_all = surface_points(s, uv[:, 0], uv[:, 1])
        off = np.cumsum([0] + [len(t) for t in ts])
        for j, k in enumerate(uses):
            ed = int(m.use_edge[k])
            c = curves[ed]
            p = p_all[off[j]:off[j + 1]]
            q = np.broadcast_to(vpos[evert[ed, 0]], p.shape) if c is None else curve_points(c, ts[j])
            edge_dev[ed] = max(edge_dev[ed], float(np.linalg.norm(p - q, axis=1).max()))
            v0, v1 = evert[ed]
            # the first `samples` entries run from range[0] to range[1]
            for vi, a_, b_ in ((v0, p[0], q[0]), (v1, p[samples - 1], q[samples - 1])):
                vert_dev[vi] = max(vert_dev[vi], float(np.linalg.norm(a_ - vpos[vi])), float(np.linalg.norm(b_ - vpos[vi])))
    e["declared_tolerance"] = e["tolerance"].copy()
    v["declared_tolerance"] = v["tolerance"].copy()
    e["tolerance"] = np.maximum(e["tolerance"], margin * edge_dev)
    v["tolerance"] = np.maximum(v["tolerance"], margin * vert_dev)
    raised = int(np.sum(e["tolerance"] > e["declared_tolerance"]))
    if raised:
        log.debug("%d of %d edges: tolerance raised to the measured pcurve deviation (max %.3g mm)",
                 raised, m.n_edges, float(e["tolerance"].max()))


def summary(groups: dict, attrs: dict) -> dict:
    """Counts for ``nmcompile info`` of a read artifact."""
    verts = groups["vertices"]["position"]
    return dict(
        patches=int(len(groups["patches"]["face_id"])),
        edges=int(len(groups["edges"]["degree"])),
        loops=int(len(groups["loops"]["patch"])),
        uses=int(len(groups["uses"]["edge"])),
        vertices=int(len(verts)),
        instances=int(len(groups["instances"]["name"])),
        materials=int(len(groups["materials"]["name"])),
        rational_patches=int(groups["patches"]["rational"].sum()),
        seam_edges=int(groups["edges"]["seam"].sum()),
        degenerate_edges=int(groups["edges"]["degenerate"].sum()),
        skipped_faces=int(len(groups["skipped"]["face_id"])),
        edges_tolerance_raised=int(np.sum(groups["edges"]["tolerance"] > groups["edges"]["declared_tolerance"])),
        max_edge_tolerance_mm=float(groups["edges"]["tolerance"].max()) if len(groups["edges"]["tolerance"]) else 0.0,
        bbox_mm=attrs.get("bbox_mm"),
        source_unit=attrs.get("source_unit"),
    )


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: ReadOptions, ctx=None) -> ReadResult:
    """The read stage on ``inputs["model"]`` (a model file path)."""
    return read(inputs["model"], options)


def stats(data: StageData) -> dict:
    return {k: data.attrs[k] for k in ("length_unit", "source_format", "source_unit")}


STAGE = Stage(name="read", schema="nmcompile.read", inputs=("model",), options=ReadOptions, run=run, stats=stats,
              help="Read a STEP / IGES / BREP model into B-spline patches and trims.")
