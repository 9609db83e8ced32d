"""IGES "surface soup": independent trimmed surfaces, no solid topology -> surface_soup.iges.

Faces (each written on its own as an IGES 144 trimmed surface: untrimmed
surface + 142 curve-on-surface boundaries, no 186/514/510 B-rep entities, so
nothing is shared between faces):

* an S-bent intake duct: B-spline loft (closed sections, one periodic face
  with a seam) from a circle to a rounded rectangle to an offset ellipse, with
  three inspection holes through its wall (inner trimming loops);
* the duct's mounting flange: a plane with a rounded-square outer boundary,
  the duct opening and four bolt holes (five inner loops);
* a wing panel: upper and lower skins lofted through cambered aerofoil
  sections (B-spline), the upper skin with two access holes, a leading-edge
  lip panel between them (trimmed cylinder);
* a conical nose-cone with a vent hole, and an untrimmed spherical cap.

Run from anywhere: ``python sample_models/surface_soup.py``; writes next to itself.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import cadquery as cq  # noqa: E402
from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut  # noqa: E402
from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeEdge, BRepBuilderAPI_MakeWire  # noqa: E402
from OCP.BRepOffsetAPI import BRepOffsetAPI_ThruSections  # noqa: E402
from OCP.GeomAPI import GeomAPI_Interpolate  # noqa: E402
from OCP.gp import gp_Pnt  # noqa: E402
from OCP.TColgp import TColgp_HArray1OfPnt  # noqa: E402
from OCP.TopAbs import TopAbs_SHELL  # noqa: E402

from _common import (  # noqa: E402
    count, faces, faces_with_inner_loops, out_path, print_report, report, shared_edge_count,
    write_iges,
)


def spline_wire(points, periodic: bool):
    arr = TColgp_HArray1OfPnt(1, len(points))
    for i, p in enumerate(points):
        arr.SetValue(i + 1, gp_Pnt(*map(float, p)))
    it = GeomAPI_Interpolate(arr, periodic, 1e-6)
    it.Perform()
    return BRepBuilderAPI_MakeWire(BRepBuilderAPI_MakeEdge(it.Curve()).Edge()).Wire()


def loft(wires):
    ts = BRepOffsetAPI_ThruSections(False, False, 1e-6)
    for w in wires:
        ts.AddWire(w)
    ts.CheckCompatibility(False)
    ts.Build()
    return ts.Shape()


def cut(shape, tools):
    for t in tools:
        op = BRepAlgoAPI_Cut(shape, t.wrapped)
        op.Build()
        assert op.IsDone()
        shape = op.Shape()
    return shape


# ---------------------------------------------------------------- duct
def duct_faces():
    n = 24

    def section(z, cx, a, b, k):
        # superellipse |x/a|^k + |y/b|^k = 1 (k = 2 ellipse, larger: rounder rectangle)
        pts = []
        for i in range(n):
            t = 2 * math.pi * i / n
            c, s = math.cos(t), math.sin(t)
            x = a * math.copysign(abs(c) ** (2.0 / k), c)
            y = b * math.copysign(abs(s) ** (2.0 / k), s)
            pts.append((cx + x, y, z))
        return spline_wire(pts, periodic=True)

    duct = loft([
        section(0.0, 0.0, 60.0, 60.0, 2.0),      # circular inlet
        section(150.0, 25.0, 75.0, 45.0, 4.0),   # rounded rectangle
        section(300.0, 70.0, 55.0, 35.0, 2.0),   # offset elliptic outlet
    ])
    holes = [
        cq.Solid.makeCylinder(9.0, 200.0, cq.Vector(30.0, -100.0, 150.0), cq.Vector(0, 1, 0)),   # through both walls
        cq.Solid.makeCylinder(6.0, 120.0, cq.Vector(0.0, 0.0, 80.0), cq.Vector(-1, 0, 0.15)),     # -x wall
    ]
    return faces(cut(duct, holes))


def flange_face():
    outer = cq.Workplane("XY").rect(200.0, 200.0).extrude(1.0).edges("|Z").fillet(25.0)
    plate = outer.faces("<Z").workplane().pushPoints([(70, 70), (-70, 70), (70, -70), (-70, -70)]).hole(12.0)
    plate = plate.faces("<Z").workplane().hole(120.0)
    return plate.faces("<Z").val().wrapped  # the z = 0 face: 1 outer + 5 inner loops


# ---------------------------------------------------------------- wing
def aerofoil(chord, thick, camber, x0, y, z0, upper: bool, n=13):
    pts = []
    for i in range(n):
        b = math.pi * i / (n - 1)
        xc = 0.5 * (1 - math.cos(b))  # cosine spacing, 0 = leading edge
        yt = 5 * thick * (0.2969 * math.sqrt(xc) - 0.126 * xc - 0.3516 * xc ** 2
                          + 0.2843 * xc ** 3 - 0.1036 * xc ** 4)
        yc = camber * 4 * xc * (1 - xc)
        zz = yc + (yt if upper else -yt)
        pts.append((x0 + chord * xc, y, z0 + chord * zz))
    return pts


def wing_faces():
    spans = [(0.0, 260.0, 0.0), (350.0, 200.0, 40.0), (700.0, 130.0, 95.0)]  # y, chord, sweep
    upper = loft([spline_wire(aerofoil(c, 0.12, 0.03, sx, y, 400.0, True)[1:], False) for y, c, sx in spans])
    lower = loft([spline_wire(aerofoil(c, 0.12, 0.03, sx, y, 400.0, False)[1:], False) for y, c, sx in spans])
    access = [
        cq.Solid.makeCylinder(22.0, 200.0, cq.Vector(110.0, 180.0, 300.0)),
        cq.Solid.makeBox(60.0, 40.0, 200.0, cq.Vector(90.0, 420.0, 300.0)),
    ]
    out = faces(cut(upper, access)) + faces(lower)
    # leading-edge lip: a trimmed cylinder patch ahead of the skins, with a drain slot
    lip = cq.Solid.makeCylinder(12.0, 300.0, cq.Vector(-30.0, 50.0, 400.0), cq.Vector(0, 1, 0))
    lip_face = [f for f in lip.Faces() if f.geomType() == "CYLINDER"][0]
    # drain slots through both flanks (the face's seam line is on top, z = 412)
    slot = cq.Workplane("YZ", origin=(-60.0, 200.0, 400.0)).slot2D(60.0, 8.0).extrude(60.0).val()
    out += faces(cut(lip_face.wrapped, [slot]))
    return out


# ---------------------------------------------------------------- nose cone, cap
def nose_faces():
    cone = cq.Solid.makeCone(50.0, 15.0, 90.0, cq.Vector(400.0, -200.0, 0.0), cq.Vector(0, 0, 1))
    cone_face = [f for f in cone.Faces() if f.geomType() == "CONE"][0]
    vent = cq.Solid.makeCylinder(8.0, 120.0, cq.Vector(400.0, -320.0, 40.0), cq.Vector(0, 1, 0))
    vent_only_near = cq.Solid.makeBox(200.0, 100.0, 200.0, cq.Vector(300.0, -320.0, -50.0))
    hole = vent.intersect(vent_only_near)  # only through the -y side
    cap = cq.Solid.makeSphere(15.0, cq.Vector(400.0, -200.0, 90.0), angleDegrees1=0, angleDegrees2=90)
    cap_face = [f for f in cap.Faces() if f.geomType() == "SPHERE"][0]
    return faces(cut(cone_face.wrapped, [hole])) + [cap_face.wrapped]


def build():
    return duct_faces() + [flange_face()] + wing_faces() + nose_faces()


def main() -> None:
    face_list = build()
    iges = write_iges(face_list, out_path("surface_soup.iges"), brep_mode=0)
    info = report(iges)
    print_report(info)
    if info["shells"] != 0 or info["solids"] != 0 or info["shared_edges"] != 0:
        raise RuntimeError("surface soup must read back as independent faces")
    if info["faces_with_inner_loops"] < 3:
        raise RuntimeError("expected several faces with inner trimming loops")


if __name__ == "__main__":
    main()
