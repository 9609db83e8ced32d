"""Loading a CAD file into placed parts: STEP / IGES through XCAF, or a BREP.

``load_model(path, fmt)`` reads the file with OCCT's reader for its format
(``detect_format``) and walks the XCAF document's assembly tree into
``Leaf`` records, one per placed part: its located shape, the name path,
the 3x4 placement, the part colour and the per-face colours (sRGB + alpha).
It also reports the length unit the file declares (informative: coordinates
come out in millimetres). The model's size is measured on the converted
trimmed faces (``scale.trimmed_bbox``), not with ``BRepBndLib`` here: OCCT's
box follows control points (tail_section: z +-1079 mm, faces +-164 mm).

Before OCCT sees a file, ``cad_scan.scan_file`` checks its text
(truncated, inconsistent or non-finite input is refused, naming the
entity); after the transfer, ``cad_faults.face_faults`` accounts for every
face entity of the file, so that no face vanishes silently.

Separate from the face conversion (``cad_faces``) because this is about the
document -- assembly structure, names, colours, placements, units, the
file's entities -- and not about geometry; part of the read stage, so it may
import OCP (lazily, inside the functions, so importing the package stays
cheap).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cad_faults import FaceFaults, broken_step_faces, face_faults
from .cad_scan import scan_file
from .errors import BadInputError
from .occt_console import captured_stdout, occt_reason

__all__ = ["FORMATS", "Leaf", "detect_format", "load_model"]

log = logging.getLogger("nmcompile.read")

FORMATS = {".step": "step", ".stp": "step", ".p21": "step", ".iges": "iges", ".igs": "iges",
           ".brep": "brep", ".brp": "brep"}


def detect_format(path: Path, fmt: str) -> str:
    """``fmt`` unless "auto": then from the extension, else from the first bytes."""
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
class Leaf:
    """A placed part: its part-local shape, placement and names."""

    name_path: str
    shape: object  # located TopoDS_Shape
    transform: np.ndarray  # 3x4
    color: tuple | None
    face_colors: object  # _FaceColors of the part's faces
    part: int = 0  # index of the first leaf placing the same part (itself if it is the first)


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
    from OCP.TopTools import TopTools_IndexedMapOfShape
    from OCP.XCAFDoc import XCAFDoc_DocumentTool, XCAFDoc_ShapeTool

    shape_tool = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    color_tool = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    leaves: list[Leaf] = []
    parts = TopTools_IndexedMapOfShape()  # unlocated part shapes, in first-placed order
    first_leaf: list[int] = []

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
        # the same TShape placed again is the same part (instancing in the export)
        k = parts.FindIndex(shape.Located(TopLoc_Location()))
        if k == 0:
            k = parts.Add(shape.Located(TopLoc_Location()))
            first_leaf.append(len(leaves))
        leaves.append(Leaf("/".join(part_path), located, _trsf_matrix(loc), color, face_colors(label),
                           first_leaf[k - 1]))

    roots = TDF_LabelSequence()
    shape_tool.GetFreeShapes(roots)
    for i in range(1, roots.Length() + 1):
        root = roots.Value(i)
        walk(root, TopLoc_Location(), [_label_name(root) or f"root{i}"], None)
    return leaves


def load_model(path: Path, fmt: str):
    """Read the file; return (placed leaves, the unit the file declares, its
    modelling tolerance in mm, its ``FaceFaults``).

    The file's text is checked first (``scan_file``: truncated, inconsistent
    or non-finite input is refused before OCCT reads it). The tolerance is
    what the file says its geometry is accurate to (0.0 when it says
    nothing): the IGES global section's minimum resolution, or the largest
    STEP ``UNCERTAINTY_MEASURE_WITH_UNIT`` of its representation contexts
    (``_declared_tolerance``). STEP faces whose entities failed to load are
    taken out of their shells before the transfer, so that OCCT cannot half
    repair them (a face with a broken bound came back split into six).
    OCCT's console output goes to the log (``captured_stdout``).
    """
    scan = scan_file(path, fmt)  # before OCP is even imported: a refused file costs no OCCT time

    from OCP.IFSelect import IFSelect_RetDone
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDocStd import TDocStd_Document
    from OCP.UnitsMethods import UnitsMethods_LengthUnit
    from OCP.XCAFDoc import XCAFDoc_DocumentTool

    unit, tolerance = "unknown", 0.0
    if fmt == "brep":
        from OCP.BRep import BRep_Builder
        from OCP.BRepTools import BRepTools
        from OCP.TopoDS import TopoDS_Shape

        shape = TopoDS_Shape()
        with captured_stdout() as out:
            ok = BRepTools.Read_s(shape, str(path), BRep_Builder())
        if not ok or shape.IsNull():
            raise BadInputError(f"{path}: not a readable OCCT .brep file {occt_reason(out['text'])}".strip())
        ident = np.hstack([np.eye(3), np.zeros((3, 1))])
        leaf = Leaf(path.stem, shape, ident, None, _FaceColors())
        return [leaf], "mm (assumed: .brep has no unit)", 0.0, FaceFaults()

    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    # Coordinates come out in millimetres whatever the file declares.
    XCAFDoc_DocumentTool.SetLengthUnit_s(doc, 1.0, UnitsMethods_LengthUnit.UnitsMethods_LengthUnit_Millimeter)
    broken: dict = {}
    with captured_stdout() as out:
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
            if fmt == "step":
                broken = _guarded(path, broken_step_faces, {}, reader, scan)
            transferred = reader.Transfer(doc)
            tolerance = _declared_tolerance(reader, fmt)
        else:
            transferred = False
    if status != IFSelect_RetDone:
        reason = occt_reason(out["text"]) or f"OCCT status {status.name}"
        raise BadInputError(f"{path}: unreadable {fmt.upper()} file: {reason}")
    if not transferred:
        raise BadInputError(f"{path}: OCCT could not transfer the {fmt.upper()} model: {occt_reason(out['text'])}")
    with captured_stdout():
        leaves = _xcaf_leaves(doc)
        faults = _guarded(path, face_faults, FaceFaults(missing=[r for r in broken.values()]),
                          reader, fmt, scan, leaves, broken)
    return leaves, unit, tolerance, faults


def _guarded(path: Path, fn, fallback, *args):
    """``fn(*args)``; a failure of the face accounting itself (not of the model)
    is a warning, so that it can never stop a read that OCCT managed."""
    try:
        return fn(*args)
    except Exception as exc:  # an OCP surprise on an odd file: say so, read on
        log.warning("%s: the file's faces could not be accounted for (%s: %s)", path, type(exc).__name__, exc)
        return fallback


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


def _declared_tolerance(reader, fmt: str) -> float:
    """The modelling tolerance the file declares, in mm (0.0: none, or unreadable).

    IGES: the global section's "minimum user-intended resolution" (parameter
    19) in model units, times the unit's size in mm. Measured: 1e-4 on the
    bearing soup (whose coordinates are metres declared as mm), 0.0186 mm on
    the propeller, 1.7e-6 mm on files OCCT wrote. STEP: the largest
    uncertainty of its representation contexts, times the file's length unit
    in mm (``StepData_StepModel.LocalLengthUnit``, set by the transfer):
    1e-6 mm on race_car_nose, 0.0254-0.111 mm over tail_section's four parts.
    Informative for the sew stage's automatic tolerance, which also looks at
    the edges' tolerances (a file's declaration alone can be far too small).
    """
    try:
        if fmt == "iges":
            g = reader.IGESModel().GlobalSection()
            value = g.Resolution() * g.UnitValue()
        else:
            from OCP.StepBasic import StepBasic_UncertaintyMeasureWithUnit

            model = reader.ChangeReader().WS().Model()
            it = model.Entities()
            it.SelectType(StepBasic_UncertaintyMeasureWithUnit().DynamicType(), True)
            found = []
            while it.More():  # one entity per representation context: a handful
                found.append(float(it.Value().ValueComponent()))
                it.Next()
            value = max(found, default=0.0) * float(model.LocalLengthUnit())
        return float(value) if np.isfinite(value) and value > 0 else 0.0
    except Exception as exc:  # informative: a file without it sews with the edges' tolerances
        log.debug("declared tolerance not found: %s", exc)
        return 0.0
