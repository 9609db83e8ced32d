"""OCCT faces to B-spline patches, trimming loops and the shared topology.

``collect_faces`` turns every face of every placed part (``cad_assembly.Leaf``)
into a patch record -- its B-spline surface as arrays, its trimming loops as
ordered edge ``Use``s with their pcurves, parameter domain, tolerance,
orientation and material -- or a listed skip; ``Topology`` numbers the
edges and vertices the faces share, with each edge's 3D B-spline.

Separate from the document loading (``cad_assembly``) because this is the
geometry: conversion to B-splines and topology, whatever file it came
from. Part of the read stage, so it may import OCP (lazily).

Notes:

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
- Only finite geometry becomes a patch, edge or vertex: a number that is not
  finite or beyond ``NUMBER_LIMIT`` (OCCT's stand-in for infinity is 2e100:
  an unbounded plane's natural limits) skips the face with the reason, so no
  NaN reaches the artifact and the model's size comes from real faces only.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .occt_console import captured_stdout

log = logging.getLogger("nmcompile.read")

__all__ = ["NUMBER_LIMIT", "Topology", "Use", "collect_faces", "convert_face"]

NUMBER_LIMIT = 1e10  # mm, and parameter units; the file's text is held to the same (cad_assembly)


def _finite(what: str, *arrays) -> None:
    """Raise ValueError unless every number is finite and within NUMBER_LIMIT."""
    for a in arrays:
        a = np.asarray(a, dtype=np.float64)
        # one reduction: max propagates NaN, and NaN or inf fails the comparison
        if a.size and not np.abs(a).max() <= NUMBER_LIMIT:
            raise ValueError(f"{what} has non-finite or out-of-range numbers (beyond {NUMBER_LIMIT:g})")


def collect_faces(leaves: list, topo: Topology, material: Callable, reject: Callable | None = None,
                  jobs: int = 1) -> tuple[list[dict], list[tuple]]:
    """Every distinct face of the placed ``leaves``: (patches, skipped).

    A patch is a dict (face_id, instance, surface, loops, domain, tolerance,
    reversed, material, surface_type); ``material(rgba or None)`` gives its
    material index. A face that cannot become a patch -- or for which
    ``reject(face)`` gives a reason (built from broken file entities:
    ``cad_faults.FaceFaults``) -- is listed in ``skipped`` as (face_id,
    instance, reason). Face ids count distinct located faces in traversal
    order, skipped ones included. ``jobs`` > 1 converts the faces in that
    many processes (``cad_parallel``), with the same result.
    """
    from OCP.BRep import BRep_Tool
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.TopTools import TopTools_IndexedMapOfShape

    from .cad_parallel import convert_faces

    face_map = TopTools_IndexedMapOfShape()
    found: list[tuple] = []  # (face_id, instance, face, leaf, surface type, why skipped): face None when skipped
    with captured_stdout():
        for inst, leaf in enumerate(leaves):
            exp = TopExp_Explorer(leaf.shape, TopAbs_FACE)
            while exp.More():
                face = TopoDS.Face_s(exp.Current())
                exp.Next()
                if face_map.FindIndex(face):
                    continue
                face_id = face_map.Add(face) - 1
                why = reject(face) if reject else None
                if why:
                    found.append((face_id, inst, None, None, None, why))
                    continue
                surf = BRep_Tool.Surface_s(face)
                stype = _surface_type(face, surf)
                if surf is None or stype == "OtherSurface":
                    found.append((face_id, inst, None, None, None, "no surface (tessellated-only face)"))
                    continue
                found.append((face_id, inst, face, leaf, stype, None))
        converted = iter(convert_faces([f[2] for f in found if f[2] is not None], topo, _convert, jobs))
    patches: list[dict] = []
    skipped: list[tuple] = []
    for face_id, inst, face, leaf, stype, why in found:
        if face is None:
            skipped.append((face_id, inst, why))
            continue
        kind, result = next(converted)
        if kind == "skip":
            skipped.append((face_id, inst, result))
            continue
        surface, loops, domain, tol = result
        rgba = leaf.face_colors.get(face, leaf.color)
        patches.append(dict(face_id=face_id, instance=inst, surface=surface, loops=loops, domain=domain,
                            tolerance=tol, reversed=face.Orientation() == TopAbs_REVERSED,
                            material=material(rgba), surface_type=stype))
    return patches, skipped


def _convert(face, topo: Topology) -> tuple:
    """("ok", (surface, loops, domain, tolerance)) of one face, or ("skip", the reason)."""
    try:
        return "ok", convert_face(face, topo)
    except Exception as exc:  # any OCCT failure is reported per face
        return "skip", f"conversion failed: {' '.join(str(exc).split()) or type(exc).__name__}"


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


def _curve_arrays(bs, dim: int):
    """(degree, full knot vector, homogeneous poles (n, dim + 1)) of an OCCT
    B-spline curve in 3D or 2D, made non-periodic first."""
    if bs.IsPeriodic():
        bs = bs.Copy()
        bs.SetNotPeriodic()
    n = bs.NbPoles()
    poles, rational = bs.Poles(), bs.IsRational()
    weights = bs.Weights() if rational else None
    pw = np.empty((n, dim + 1))
    for i in range(1, n + 1):
        p = poles.Value(i)
        w = weights.Value(i) if rational else 1.0
        xy = (p.X(), p.Y(), p.Z()) if dim == 3 else (p.X(), p.Y())
        pw[i - 1] = (*(c * w for c in xy), w)
    ks = bs.KnotSequence()
    return bs.Degree(), np.array([ks.Value(i) for i in range(ks.Lower(), ks.Upper() + 1)]), pw


def _bspline_curve3d(curve, first, last):
    from OCP.Geom import Geom_BSplineCurve, Geom_TrimmedCurve
    from OCP.GeomConvert import GeomConvert

    if not isinstance(curve, Geom_BSplineCurve):
        # Lines are infinite: trim before conversion (STACK-NOTES).
        curve = GeomConvert.CurveToBSplineCurve_s(Geom_TrimmedCurve(curve, first, last))
    return _curve_arrays(curve, 3)


def _bspline_curve2d(curve, first, last):
    from OCP.Geom2d import Geom2d_BSplineCurve, Geom2d_TrimmedCurve
    from OCP.Geom2dConvert import Geom2dConvert

    if not isinstance(curve, Geom2d_BSplineCurve):
        curve = Geom2dConvert.CurveToBSplineCurve_s(Geom2d_TrimmedCurve(curve, first, last))
    return _curve_arrays(curve, 2)


@dataclass
class Use:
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


def _chain(uses: list[Use]) -> list[Use]:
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


class Topology:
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
            p = BRep_Tool.Pnt_s(v)
            rec = ((p.X(), p.Y(), p.Z()), BRep_Tool.Tolerance_s(v))
            _finite("a vertex", rec[0], rec[1])  # checked before it enters the table
            idx = self.vertex_map.Add(v)
            self.vertices.append(rec)
        return idx - 1

    def prepare_edge(self, edge, pending: dict) -> dict:
        """The record of an edge for ``cad_convert``: the table's, or a new one kept in ``pending``
        (its 3D curve converted by GeomConvert, with its parameter map) until ``commit_edge``."""
        from OCP.BRep import BRep_Tool
        from OCP.TopAbs import TopAbs_FORWARD
        from OCP.TopExp import TopExp
        from OCP.TopoDS import TopoDS

        from .cad_convert import edge_curve

        idx = self.edge_map.FindIndex(edge)
        if idx:
            return self.edges[idx - 1]
        fwd = TopoDS.Edge_s(edge.Oriented(TopAbs_FORWARD))
        for key, rec in pending.items():
            if key.IsSame(fwd):
                return rec
        v0 = self.vertex(TopExp.FirstVertex_s(fwd))
        v1 = self.vertex(TopExp.LastVertex_s(fwd))
        first, last = BRep_Tool.Range_s(fwd)
        degenerate = BRep_Tool.Degenerated_s(fwd)
        tol = BRep_Tool.Tolerance_s(fwd)
        if degenerate:
            p = np.array(self.vertices[v0][0])
            deg, knots, pw, h = 1, np.array([first, first, last, last]), np.array([[*p, 1.0], [*p, 1.0]]), None
        else:
            deg, knots, pw, h, _ = edge_curve(fwd)
        _finite("an edge curve", knots, pw, (first, last, tol))
        rec = dict(degree=deg, knots=knots, pw=pw, range=(first, last), vertices=(v0, v1), tolerance=tol,
                   degenerate=degenerate, seam=False, faces=set(), map=h, shape=fwd)
        pending[fwd] = rec
        return rec

    def commit_edge(self, rec) -> int:
        """Index of a prepared edge record, added to the table when new."""
        if isinstance(rec, int):
            return rec
        idx = self.edge_map.FindIndex(rec["shape"])
        if idx:
            return idx - 1
        idx = self.edge_map.Add(rec["shape"]) - 1
        self.edges.append(rec)
        return idx

    def edge(self, orig_edge, conv_edge) -> int:
        """Index of an original edge; its geometry taken from the converted edge (NurbsConvert)."""
        from OCP.BRep import BRep_Tool
        from OCP.TopAbs import TopAbs_FORWARD
        from OCP.TopExp import TopExp
        from OCP.TopoDS import TopoDS

        from .cad_convert import NotExact, edge_curve

        idx = self.edge_map.FindIndex(orig_edge)
        if idx:
            return idx - 1
        fwd = TopoDS.Edge_s(orig_edge.Oriented(TopAbs_FORWARD))
        v0 = self.vertex(TopExp.FirstVertex_s(fwd))
        v1 = self.vertex(TopExp.LastVertex_s(fwd))
        ce = TopoDS.Edge_s(conv_edge.Oriented(TopAbs_FORWARD))
        first, last = BRep_Tool.Range_s(ce)
        # The flag lives on the original edge; conversion may not carry it.
        degenerate = BRep_Tool.Degenerated_s(orig_edge) or BRep_Tool.Degenerated_s(ce)
        h = None
        if degenerate:
            p = np.array(self.vertices[v0][0])
            deg, knots, pw = 1, np.array([first, first, last, last]), np.array([[*p, 1.0], [*p, 1.0]])
        else:
            curve = BRep_Tool.Curve_s(ce, 0.0, 0.0)
            deg, knots, pw = _bspline_curve3d(curve, first, last)
            # Faces converted without NurbsConvert may share this edge only when
            # NurbsConvert's curve is GeomConvert's (then its parameter map is known).
            try:
                d2, k2, p2, h, _ = edge_curve(fwd)
                if not (d2 == deg and k2.shape == knots.shape and p2.shape == pw.shape
                        and np.allclose(k2, knots, rtol=0, atol=1e-12 * (1 + np.abs(knots).max()))
                        and np.allclose(p2, pw, rtol=0, atol=1e-10 * (1 + np.abs(pw).max()))):
                    h = "unknown"
            except NotExact:
                h = "unknown"
        tol = BRep_Tool.Tolerance_s(orig_edge)
        _finite("an edge curve", knots, pw, (first, last, tol))  # before it enters the table
        idx = self.edge_map.Add(orig_edge) - 1
        self.edges.append(dict(degree=deg, knots=knots, pw=pw, range=(first, last), vertices=(v0, v1),
                               tolerance=tol, degenerate=degenerate, seam=False, faces=set(), map=h, shape=fwd))
        return idx


def convert_face(face, topo: Topology):
    """One face to (surface arrays, loops of uses, domain). Raises on failure.

    ``cad_convert.fast_face`` first (GeomConvert and closed-form pcurves);
    NurbsConvert only for the faces it cannot do exactly.
    """
    from OCP.TopAbs import TopAbs_FORWARD as _FWD
    from OCP.TopoDS import TopoDS as _TopoDS

    from .cad_convert import NotExact, fast_face

    try:
        return fast_face(_TopoDS.Face_s(face.Oriented(_FWD)), topo, _finite)
    except Exception as exc:  # NotExact, or an OCCT failure: OCCT's own conversion decides
        log.debug("face converted by NurbsConvert: %s", exc if isinstance(exc, NotExact) else repr(exc))
    return _nurbs_convert_face(face, topo)


def _nurbs_convert_face(face, topo: Topology):
    """One face through BRepBuilderAPI_NurbsConvert (the faces ``fast_face`` cannot do)."""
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
    _finite("the surface", surface[2], surface[3], surface[4], (umin, umax, vmin, vmax))
    if surface[5] and not (surface[4][..., 3] > 0).all():
        raise ValueError("the surface has a zero or negative weight")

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
            _finite(f"the pcurve of edge {eid}", knots, pw, (first, last))
            rev = ne.Orientation() == TopAbs_REVERSED
            seam = BRep_Tool.IsClosed_s(ne, nface)
            use = Use(eid, rev, seam, topo.edges[eid]["degenerate"], (first, last), deg, knots, pw)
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
    tol = BRep_Tool.Tolerance_s(nface)
    _finite("the face tolerance", tol)
    return surface, loops, (umin, umax, vmin, vmax), tol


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


# GeomAdaptor's type of these surface classes, without building an adaptor (66 us a face)
_GEOM_TYPES = {"Geom_Plane": "Plane", "Geom_CylindricalSurface": "Cylinder", "Geom_ConicalSurface": "Cone",
               "Geom_SphericalSurface": "Sphere", "Geom_ToroidalSurface": "Torus",
               "Geom_BezierSurface": "BezierSurface", "Geom_BSplineSurface": "BSplineSurface",
               "Geom_SurfaceOfRevolution": "Revolution", "Geom_SurfaceOfLinearExtrusion": "Extrusion"}


def _surface_type(face, surf=None) -> str:
    """OCCT's GeomAbs_SurfaceType of the face's surface without its prefix (``Plane``,
    ``Cylinder``, ..., ``Revolution`` and ``Extrusion`` for the surfaces of revolution and of
    linear extrusion); ``surf``: its ``BRep_Tool.Surface_s``, if at hand."""
    name = _GEOM_TYPES.get(type(surf).__name__) if surf is not None else None
    if name:
        return name
    from OCP.BRepAdaptor import BRepAdaptor_Surface

    name = str(BRepAdaptor_Surface(face).GetType()).split(".")[-1]
    return name.replace("GeomAbs_", "").replace("SurfaceOf", "")
