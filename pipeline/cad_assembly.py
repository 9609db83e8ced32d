"""Loading a CAD file into placed parts: STEP / IGES through XCAF, or a BREP.

``load_model(path, fmt)`` reads the file with OCCT's reader for its format
(``detect_format``) and walks the XCAF document's assembly tree into
``Leaf`` records, one per placed part: its located shape, the name path,
the 3x4 placement, the part colour and the per-face colours (sRGB + alpha).
It also reports the length unit the file declares (informative: coordinates
come out in millimetres). The model's size is measured on the converted
trimmed faces (``scale.trimmed_bbox``), not with ``BRepBndLib`` here: OCCT's
box follows control points (tail_section: z +-1079 mm, faces +-164 mm).

Before OCCT sees a file, ``scan_file`` checks its text: truncated or
inconsistent files (a STEP file without ``END-ISO-10303-21;``, an IGES file
whose Terminate section does not count its lines) and numbers that are not
finite or absurdly large (NaN, ``1.E999`` and ``1e308`` made OCCT's reader
hang) are refused, naming the entity. After the transfer, ``_face_faults``
accounts for every face entity of the file: one that did not become a face,
or that OCCT built from broken data (a dangling reference, a curve it could
not make), is listed with its entity id and the reason, so that no face
vanishes silently.

Separate from the face conversion (``cad_faces``) because this is about the
document -- assembly structure, names, colours, placements, units, the
file's entities -- and not about geometry; part of the read stage, so it may
import OCP (lazily, inside the functions, so importing the package stays
cheap).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cad_faces import NUMBER_LIMIT
from .errors import BadInputError
from .occt_console import captured_stdout, occt_reason

__all__ = ["FORMATS", "FaceFaults", "FileScan", "Leaf", "detect_format", "load_model", "scan_file"]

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
    leaves: list[Leaf] = []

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
        leaves.append(Leaf("/".join(part_path), located, _trsf_matrix(loc), color, face_colors(label)))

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
                broken = _guarded(path, _broken_step_faces, {}, reader, scan)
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
        faults = _guarded(path, _face_faults, FaceFaults(missing=[r for r in broken.values()]),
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


# --------------------------------------------------------------------------
# The file's text, checked before OCCT reads it

# A number beyond NUMBER_LIMIT (1e10; 10,000 km if the file's unit is mm) is
# a placeholder for infinity, not a coordinate; NaN, 1.E999 and 1e308 made
# OCCT's reader hang. cad_faces holds the converted geometry to the same.

_STEP_STRING = re.compile(rb"'[^']*'")
_STEP_COMMENT = re.compile(rb"/\*.*?\*/", re.S)
_STEP_INSTANCE = re.compile(rb"#(\d+)\s*=\s*\(?\s*([A-Za-z_]\w*)?")
_STEP_FACE = re.compile(rb"#\d+\s*=\s*(?:ADVANCED_FACE|FACE_SURFACE)\s*\(")
_STEP_REF = re.compile(rb"#(\d+)")
_STEP_FACES = (b"ADVANCED_FACE", b"FACE_SURFACE")
_STEP_SHELLS = (b"CLOSED_SHELL", b"OPEN_SHELL", b"CONNECTED_FACE_SET")
# Candidates, searched in text with e/d/D made "E" and in lower-cased text:
# literal-led patterns scan 4 MB in about 5 ms, a character class in 50.
_EXPONENT = re.compile(rb"E\+?0*[1-9]\d")  # an exponent of 10 or more
_AS_E = bytes.maketrans(b"edD", b"EEE")
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?|[-+]?(?:nan|inf(?:inity)?)", re.I)
_IGES_FACES = {143, 144, 510}
_IGES_SURFACES = {108, 114, 118, 120, 122, 128, 140, 190, 192, 194, 196, 198}


@dataclass
class FileScan:
    """What ``scan_file`` learnt from a file's text; the entity table (ids,
    types, references, by OCCT's entity number) is built only when a face
    problem has to be traced (``entities``)."""

    fmt: str
    n_faces: int = 0  # STEP: its ADVANCED_FACE / FACE_SURFACE instances
    data: bytes = b""  # STEP: the DATA section with strings and comments blanked
    plines: list = field(default_factory=list)  # IGES: parameter lines
    dlines: list = field(default_factory=list)  # IGES: directory lines
    _table: tuple | None = None

    def entities(self):
        """(labels, types, children, parents): lists indexed by entity number (1-based; 0 unused).

        STEP numbers instances in file order; IGES entity n is directory
        entry 2n-1. STEP children are every ``#id`` an instance names; IGES
        children the pointer parameters of the entity types faces are made
        of (``_iges_slots``: any integer would take a degree 3 for DE 3).
        """
        if self._table is None:
            labels, types, refs = [""], [b""], [[]]
            if self.fmt == "step":
                for seg in self.data.split(b";"):
                    m = _STEP_INSTANCE.search(seg)
                    if m:
                        labels.append(f"#{m[1].decode()} {(m[2] or b'?').decode()}")
                        types.append(m[2] or b"")
                        refs.append([int(r) for r in _STEP_REF.findall(seg, m.end())])
                number = {int(l.split()[0][1:]): i for i, l in enumerate(labels) if i}  # STEP id -> entity number
                children = [[number[r] for r in rs if r in number] for rs in refs]
            else:
                nd = len(self.dlines)
                for de in range(1, nd, 2):
                    t, params = _iges_params(self, de)
                    labels.append(f"DE {de} (type {t})")
                    types.append(t)
                    refs.append(params)
                children = [[(int(ps[i]) + 1) // 2 for i, _ in _iges_slots(t, ps) if i < len(ps) and
                             _iges_pointer(ps[i], nd)] for t, ps in zip(types, refs)]
                number = {}
            parents: list = [[] for _ in labels]
            for i, cs in enumerate(children):
                for c in cs:
                    parents[c].append(i)
            self._table = labels, types, children, parents, refs, number
        return self._table[:4]

    def label(self, num: int) -> str:
        labels = self.entities()[0]
        return labels[num] if 0 < num < len(labels) else f"entity {num}"

    def is_face(self, num: int) -> bool:
        _, types, _, parents = self.entities()
        if self.fmt == "step":
            return types[num] in _STEP_FACES
        # an IGES surface is a face of its own only when nothing (a 144 trimming it) points to it
        return types[num] in _IGES_FACES or types[num] in _IGES_SURFACES and not parents[num]

    def reach(self, num: int, up: bool, hit=None, limit: int = 4000) -> list:
        """Entities above (``up``) or below ``num``, itself included, for which
        ``hit`` holds (default: face entities; going up stops at them)."""
        _, types, children, parents = self.entities()
        hit = hit or self.is_face
        links, seen, todo, out = parents if up else children, {num}, [num], []
        while todo and len(seen) < limit:
            n = todo.pop()
            if hit(n):
                out.append(n)
                if up:
                    continue  # above a face: shells, not other faces
            for m in links[n]:
                # A PCURVE names its basis surface first: a broken surface is its
                # own face's problem, not that of the neighbours sharing an edge.
                if m not in seen and not (up and types[m] == b"PCURVE" and children[m][:1] == [n]):
                    seen.add(m)
                    todo.append(m)
        return sorted(out)


def scan_file(path: Path, fmt: str) -> FileScan:
    """Check the file's text before OCCT reads it (BadInputError when it is
    truncated, inconsistent or holds a non-finite or absurd number)."""
    if fmt not in ("step", "iges"):
        return FileScan(fmt)  # .brep: OCCT's own format, read as it is
    raw = path.read_bytes()
    if not raw.strip():
        raise BadInputError(f"{path}: empty file")
    if fmt == "step" and b"ISO-10303-21" not in raw[:4096]:
        raise BadInputError(f"{path}: not a STEP file (no ISO-10303-21 header)")
    if fmt == "iges" and not any(len(line) >= 73 and line[72:73] in b"SG" for line in raw[:8192].splitlines()):
        raise BadInputError(f"{path}: not an IGES file (no Start or Global section)")
    return _scan_step(path, raw) if fmt == "step" else _scan_iges(path, raw)


def _scan_step(path: Path, raw: bytes) -> FileScan:
    text = _STEP_COMMENT.sub(b"", _STEP_STRING.sub(b"''", raw))  # strings and comments may hold anything
    if not text.rstrip().endswith(b"END-ISO-10303-21;"):
        raise BadInputError(f"{path}: truncated STEP file: it does not end with END-ISO-10303-21;")
    a, b = text.find(b"DATA;"), text.rfind(b"ENDSEC;")
    if a < 0 or b < a:
        raise BadInputError(f"{path}: inconsistent STEP file: no DATA section")
    data = text[a + 5:b]
    if data.count(b";") < data.count(b"="):  # with strings gone, "=" only starts an instance
        raise BadInputError(f"{path}: inconsistent STEP file: an entity instance has no closing ';'")
    odd = _odd_number(data)
    if odd:
        pos, token, value = odd
        m = _STEP_INSTANCE.search(data, data.rfind(b";", 0, pos) + 1)
        name = f"#{m[1].decode()} {(m[2] or b'?').decode()}" if m and m.start() < pos else "an entity"
        raise BadInputError(f"{path}: {name}: {_number_problem(name, token, value)}")
    return FileScan("step", len(_STEP_FACE.findall(data)), data=data)


def _scan_iges(path: Path, raw: bytes) -> FileScan:
    lines = raw.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    sec = bytes(line[72] if len(line) > 72 else 32 for line in lines)  # column 73: the section letter
    if not sec.endswith(b"T"):
        raise BadInputError(f"{path}: truncated IGES file: no Terminate (T) section at its end")
    m = re.match(rb"S\s*(\d+)\s*G\s*(\d+)\s*D\s*(\d+)\s*P\s*(\d+)", lines[-1])
    have = [sec.count(c) for c in b"SGDP"]
    if not m or [int(x) for x in m.groups()] != have or not re.fullmatch(rb"F?S*G+D*P*T", sec) or have[2] % 2:
        said = "/".join(m.groups()[i].decode() for i in range(4)) if m else "?"
        raise BadInputError(f"{path}: truncated or inconsistent IGES file: its Terminate section counts {said} "
                            f"S/G/D/P lines, the file has {'/'.join(map(str, have))}")
    scan = FileScan("iges", plines=[l for l, c in zip(lines, sec) if c == ord("P")],
                    dlines=[l for l, c in zip(lines, sec) if c == ord("D")])
    odd = _odd_number(b"".join(l[:64].ljust(64) for l in scan.plines))  # the parameter data: columns 1-64
    if odd:
        pos, token, value = odd
        de = int(scan.plines[pos // 64][64:72] or 0)
        t = int(scan.dlines[de - 1][:8]) if 0 < de <= len(scan.dlines) else "?"
        name = f"DE {de} (type {t})"
        raise BadInputError(f"{path}: {name}: {_number_problem('POINT' if t == 116 else '', token, value)}")
    return scan


def _number_problem(name: str, token: str, value: float) -> str:
    what = "coordinate" if "POINT" in name else "number"
    return f"{what} {token} is " + (f"out of range (|x| > {NUMBER_LIMIT:g})" if np.isfinite(value) else "not finite")


def _odd_number(data: bytes):
    """The first number in ``data`` that is not finite or beyond NUMBER_LIMIT:
    (position, text, value), or None.

    Only candidates are parsed -- an exponent of 10 or more, 11 or more
    integer digits, a nan / inf word -- so 4 MB of text take about 50 ms
    instead of a float() per number.
    """
    a = np.frombuffer(data, np.uint8)
    edge = np.diff(((a >= 48) & (a <= 57)).astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    start, end = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)
    start = start[end - start >= 11]
    prev = a[np.maximum(start - 1, 0)] | 32  # lower case; "." and "#" stay themselves
    # integer parts only: not fraction digits (after "."), #ids or the digits of a name
    start = start[(start == 0) | ~(((prev >= 97) & (prev <= 122)) | (prev == 46) | (prev == 35))]
    cands = {m.start() for m in _EXPONENT.finditer(data.translate(_AS_E))}
    cands.update(start.tolist())
    low = data.lower()
    cands.update(m.start() for word in (b"nan", b"inf") for m in re.finditer(word, low))
    for pos in sorted(cands):
        s = pos
        while s > 0 and data[s - 1] in b"0123456789.+-":
            s -= 1
        m = _NUMBER.match(data, s)
        if not m or m.end() <= pos:
            continue
        before, after = data[s - 1:s] if s else b"", data[m.end():m.end() + 1]
        if before.isalnum() or before in (b"_", b".", b"#") or after.isalnum() or after in (b"_", b".", b"("):
            continue  # part of a name, an enumeration or a reference
        value = float(m[0].replace(b"D", b"E").replace(b"d", b"e"))
        if not np.isfinite(value) or abs(value) > NUMBER_LIMIT:
            return s, m[0].decode(), value
    return None


def _iges_params(scan: FileScan, de: int):
    """(entity type, its parameters as byte strings, the type first) of directory entry ``de``."""
    d1, d2 = scan.dlines[de - 1], scan.dlines[de]
    first, count = int(d1[8:16] or 0), int(d2[24:32] or 0)
    text = b"".join(l[:64] for l in scan.plines[max(first - 1, 0):first - 1 + count])
    return int(d1[:8] or 0), [p.strip() for p in text.split(b";")[0].split(b",")]


def _iges_slots(t, p: list) -> list:
    """(index, optional) of the directory pointers among the parameters ``p``
    of an IGES entity of type ``t``, for the types faces are built from."""
    n = lambda i: int(p[i]) if len(p) > i and p[i].isdigit() else 0  # noqa: E731 -- a count parameter
    if t == 144:  # surface, N1, N2, outer boundary (when N1 = 1), N2 inner boundaries
        return [(1, 0)] + [(4, 0)] * bool(n(2)) + [(5 + i, 0) for i in range(n(3))]
    if t == 142:  # creation, surface, curve in (u,v), curve in space
        return [(2, 0), (3, 1), (4, 1)]
    if t == 143:  # type, surface, N, N boundaries
        return [(2, 0)] + [(4 + i, 0) for i in range(n(3))]
    if t == 510:  # surface, N, outer flag, N loops
        return [(1, 0)] + [(4 + i, 0) for i in range(n(2))]
    if t in (102, 402):  # N, N curves / members
        return [(2 + i, 0) for i in range(n(1))]
    if t == 514:  # N, N (face, orientation)
        return [(2 + 2 * i, 0) for i in range(n(1))]
    if t == 186:  # shell, orientation, N, N (void shell, orientation)
        return [(1, 0)] + [(4 + 2 * i, 0) for i in range(n(3))]
    if t in (118, 120):  # two curves (ruled surface) / axis and generatrix
        return [(1, 0), (2, 0)]
    if t == 122:  # directrix
        return [(1, 0)]
    if t == 140:  # offset indicator (4), distance, surface
        return [(5, 0)]
    out, i = [], 0
    if t == 504:  # N, N (curve, start vertex list, index, end vertex list, index)
        out = [(2 + 5 * k + j, 0) for k in range(n(1)) for j in (0, 1, 3)]
    elif t == 508:  # N, N (type, edge or vertex list, index, orientation, K, K (iso flag, pcurve))
        i = 2
        for _ in range(n(1)):
            out.append((i + 1, 0))
            out += [(i + 6 + 2 * k, 1) for k in range(n(i + 4))]
            i += 5 + 2 * n(i + 4)
    elif t == 141:  # type, preference, surface, N, N (curve, sense, K, K parameter curves)
        out, i = [(3, 0)], 5
        for _ in range(n(4)):
            out += [(i, 0)] + [(i + 3 + k, 1) for k in range(n(i + 2))]
            i += 3 + n(i + 2)
    return out


def _iges_pointer(value: bytes, nd: int, optional: bool = False) -> bool:
    """Is ``value`` a directory pointer of the file (0 allowed when ``optional``)?"""
    if not value.isdigit():
        return False
    v = int(value)
    return (v == 0 and optional) or (v % 2 == 1 and v < nd)


# --------------------------------------------------------------------------
# Face accounting: every face entity of the file becomes a face, or is listed


@dataclass
class FaceFaults:
    """The file's faces that must not become patches.

    ``rejected``: transferred faces (placement stripped) built from broken
    entities, with ``reason(face)``; ``missing``: reasons for face entities
    that never became a face (listed as skipped faces without a face id).
    """

    rejected: object = None  # TopTools_IndexedMapOfShape, or None
    reasons: list = field(default_factory=list)
    missing: list = field(default_factory=list)

    def reason(self, face):
        if self.rejected is None:
            return None
        from OCP.TopLoc import TopLoc_Location

        k = self.rejected.FindIndex(face.Located(TopLoc_Location()))
        return self.reasons[k - 1] if k else None


def _check_messages(check_list):
    """({entity number: fail messages}, {entity number: warnings}) of an OCCT check list."""
    fails: dict = {}
    warnings: dict = {}
    while check_list.More():
        c, num = check_list.Value(), check_list.Number()
        for out, n, get in ((fails, c.NbFails(), c.CFail), (warnings, c.NbWarnings(), c.CWarning)):
            if num > 0 and n:
                out.setdefault(num, []).extend(" ".join(get(i).split()) for i in range(1, n + 1))
        check_list.Next()
    return fails, warnings


def _broken_step_faces(reader, scan: FileScan) -> dict:
    """STEP faces whose entities failed to load (a dangling or self reference,
    a wrong entity type): {entity number: reason}; they are taken out of their
    shells so that the transfer leaves them out, and are listed as missing.

    Load failures outside geometry and topology (units, PMI, presentation:
    306 of them on nist_ctc_02) concern no face and are left alone.
    """
    ws = reader.ChangeReader().WS()
    model = ws.Model()
    fails, _ = _check_messages(ws.ModelCheckList(False))
    fails = {n: m for n, m in fails.items()
             if model.Value(n).DynamicType().Name().startswith(("StepGeom_", "StepShape_"))}
    if not fails:
        return {}
    labels, types, _, _ = scan.entities()
    if len(labels) - 1 != model.NbEntities():
        log.debug("STEP entity table (%d) does not match OCCT's (%d)", len(labels) - 1, model.NbEntities())
        return {}
    refs, known = scan._table[4:6]
    broken: dict = {}
    for num, msgs in sorted(fails.items()):
        for f in scan.reach(num, up=True):
            broken.setdefault(f, f"{scan.label(f)}: not transferred: {_detail(scan, f, num, msgs)}")
        if types[num] in _STEP_SHELLS:  # its face list names something that is not a face
            for r in refs[num]:
                k = known.get(r)
                if k is None or types[k] not in _STEP_FACES + (b"ORIENTED_FACE",):
                    what = "is not defined" if k is None else f"is {types[k].decode() or 'unknown'}, not a face"
                    broken.setdefault(-r, f"#{r}: not transferred: {scan.label(num)} lists it as a face, but it {what}")
    _drop_from_shells(model, {n for n in broken if n > 0})
    return broken


def _entity_numbers(model):
    """{id(Python wrapper): entity number} for every entity of ``model``, and the wrappers.

    OCP's model.Number(entity) answers 0 for entities handed back from Python,
    so entities are named by the identity of their (unique, kept alive) wrappers.
    """
    ents = [model.Value(i) for i in range(1, model.NbEntities() + 1)]
    return {id(e): i for i, e in enumerate(ents, 1)}, ents


def _drop_from_shells(model, numbers: set) -> None:
    from OCP.StepShape import StepShape_ConnectedFaceSet, StepShape_HArray1OfFace, StepShape_OrientedFace

    number, ents = _entity_numbers(model)
    for e in ents:
        faces = e.CfsFaces() if isinstance(e, StepShape_ConnectedFaceSet) else None
        if faces is None:
            continue
        items = [faces.Value(i) for i in range(faces.Lower(), faces.Upper() + 1)]
        keep = [f for f in items if f is not None and number.get(
            id(f.FaceElement() if isinstance(f, StepShape_OrientedFace) else f)) not in numbers]
        if keep and len(keep) < len(items):
            arr = StepShape_HArray1OfFace(1, len(keep))
            for i, f in enumerate(keep, 1):
                arr.SetValue(i, f)
            e.SetCfsFaces(arr)


def _iges_faces(reader, model, number: dict, scan: FileScan):
    """(IGES face entities OCCT should transfer: {number}, {number: reason} for
    those with a dangling pointer, which OCCT drops without a word: an outer
    boundary pointing nowhere left the untrimmed surface)."""
    types = [0] + [model.Value(i).TypeNumber() for i in range(1, model.NbEntities() + 1)]
    faces = {i for i, t in enumerate(types) if t in _IGES_FACES}
    for i in range(1, reader.NbRootsForTransfer() + 1):  # free surfaces are faces too
        n = number.get(id(reader.RootForTransfer(i)), 0)
        if types[n] in _IGES_SURFACES:
            faces.add(n)
    nd, bad = len(scan.dlines), {}
    for n in sorted((i for i, t in enumerate(types) if t in (142, 143, 144, 510)), key=lambda i: (types[i] != 142, i)):
        t, p = _iges_params(scan, 2 * n - 1)
        for i, optional in _iges_slots(t, p):
            v = p[i] if i < len(p) else b""
            if not _iges_pointer(v, nd, optional):
                bad[n] = f"parameter {i} ({v.decode() or 'missing'}) of DE {2 * n - 1} points to no entity"
            elif t in (143, 144) and (int(v) + 1) // 2 in bad:
                bad[n] = bad[(int(v) + 1) // 2]
    return faces, {n: r for n, r in bad.items() if n in faces}


def _face_faults(reader, fmt: str, scan: FileScan, leaves, broken: dict) -> FaceFaults:
    """Every face entity of the file either is a transferred face or is listed.

    Cheap when the file is sound: no transfer failure, no face OCCT says it
    left out, as many faces as face entities. Otherwise each transferred face
    is traced to its entity (the transfer's bindings) and faces built from
    entities whose sub-entities failed (a B-spline curve of degree 0 left a
    face with its natural, unbounded limits) are rejected.
    """
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopTools import TopTools_IndexedMapOfShape

    ws = (reader.ChangeReader() if fmt == "step" else reader).WS()
    model, tp = ws.Model(), ws.TransferReader().TransientProcess()
    faces, placed = TopTools_IndexedMapOfShape(), []  # every transferred face, placement stripped; as placed
    for leaf in leaves:
        exp = TopExp_Explorer(leaf.shape, TopAbs_FACE)
        while exp.More():
            if faces.Add(exp.Current().Located(TopLoc_Location())) > len(placed):
                placed.append(exp.Current())
            exp.Next()
    fails, warnings = _check_messages(tp.CheckList(False))
    lost = [n for n, w in warnings.items() if any("not mapped" in x or "not translated" in x for x in w)]
    number, ents = _entity_numbers(model) if fmt == "iges" or fails or lost or broken else ({}, [])
    if fmt == "step":
        expected, bad = scan.n_faces - sum(n > 0 for n in broken), dict(broken)
    else:
        want, bad = _iges_faces(reader, model, number, scan)
        expected = len(want)
    missing = sorted(bad.items()) if fmt == "step" else []
    if not fails and not lost and faces.Extent() == expected and (fmt == "step" or not bad):
        return FaceFaults(missing=[r for _, r in missing])
    if not number:
        number, ents = _entity_numbers(model)
    if fmt == "step":
        labels, types, _, _ = scan.entities()
        if len(labels) - 1 != model.NbEntities():  # cannot trace: say what is known
            lost_n = max(expected - faces.Extent(), 0)
            note = f"{lost_n} face entities of the file were not transferred" if lost_n else None
            return FaceFaults(missing=[r for _, r in missing] + ([note] if note else []))
        want = {i for i, t in enumerate(types) if t in _STEP_FACES} - set(broken)
    owner: dict = {}  # face index -> entity number
    tr = ws.TransferReader()
    for k in range(1, faces.Extent() + 1):  # O(faces x bindings) inside OCCT: 1.7 s for 1,008 faces
        # bound as placed (IGES 124 transforms), or part-local (STEP assemblies)
        n = number.get(id(tr.EntityFromShapeResult(placed[k - 1], 1)), 0) or \
            number.get(id(tr.EntityFromShapeResult(faces.FindKey(k), 1)), 0)
        if n and n not in want:  # IGES binds a trimmed face to its surface too: the face entity above it
            above = scan.reach(n, up=True, hit=want.__contains__)
            n = above[0] if len(above) == 1 else n
        if n:
            owner[k] = n
    traced: dict = {}  # face entity -> the failure at or below it, root causes first
    for n in sorted(fails, key=lambda n: (bool(scan.reach(n, up=False, hit=lambda m: m != n and m in fails)), n)):
        for f in scan.reach(n, up=True):
            traced.setdefault(f, _detail(scan, f, n, fails[n]))
    if fmt == "iges":
        traced.update({n: r for n, r in bad.items() if n not in traced})
    rejected, reasons = TopTools_IndexedMapOfShape(), []
    for k, n in sorted(owner.items()):
        if n in traced:
            rejected.Add(faces.FindKey(k))
            reasons.append(f"{scan.label(n)}: built from broken entities: {traced[n]}")
    got = set(owner.values())
    for n in sorted(want - got):
        missing.append((n, f"{scan.label(n)}: not transferred: {traced.get(n) or _why_lost(scan, n, fails, warnings)}"))
    log.debug("face accounting: %d faces, %d face entities, %d traced, %d rejected, %d missing",
              faces.Extent(), expected, len(owner), len(reasons), len(missing))
    return FaceFaults(rejected if reasons else None, reasons, [r for _, r in missing])


def _why_lost(scan: FileScan, n: int, fails: dict, warnings: dict) -> str:
    """What OCCT said about a face entity that did not become a face: a
    failure below it, its own warnings, else a failure above it (a solid)."""
    _, _, _, parents = scan.entities()
    todo, seen, above = list(parents[n]), set(), None
    while todo and above is None:
        m = todo.pop()
        above = m if m in fails else None
        seen.add(m)
        todo.extend(p for p in parents[m] if p not in seen)
    below = scan.reach(n, up=False, hit=fails.__contains__)
    for m, msgs in [(m, fails[m]) for m in below[:1]] + [(n, warnings.get(n)), (above, fails.get(above))]:
        if msgs:
            return _detail(scan, n, m, msgs)
    return "OCCT gave no reason"


def _detail(scan: FileScan, face: int, n: int, msgs: list) -> str:
    """OCCT's messages about entity ``n``, named unless it is the face itself."""
    text = "; ".join(dict.fromkeys(msgs))
    return text if n == face else f"{scan.label(n)}: {text}"
