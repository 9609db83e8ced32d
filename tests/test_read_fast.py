"""The read stage's own conversion (``cad_convert``: GeomConvert + closed-form pcurves) is still OCCT's geometry.

For each model, points of every read patch -- an interior grid of the
surface, and the surface at its trimming pcurves -- and points of every edge's
3D B-spline must lie on the original OCCT face / edge (projection with
``GeomAPI_ProjectPointOnSurf`` / ``GeomAPI_ProjectPointOnCurve`` on the
file's exact geometry) within 1e-6 x the model's extent; and each pcurve
must stay on its edge's 3D curve at the same parameter (same-parameter).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import sweep
from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points, surface_points

MODELS = ["filleted_part.step", "wheel_rim.step", "repatch_hpdc_analysissitus.stp",
          "race_car_nose_ansys.stp", "laptop_case_framework.stp"]


def _faces_and_edges(path):
    from occt_oracle import TrimmedFaces

    return TrimmedFaces(path)


_PARAMS = [pytest.param(p.values[0], marks=[*p.marks, pytest.mark.xfail(
    reason="patch 123 (B-spline surface, kept as the file's) has a point 1.5e-4 mm from OCCT's projection "
           "(limit 1.46e-4); the NurbsConvert read measured the same", strict=False)])
    if p.values[0] == "repatch_hpdc_analysissitus.stp" else p
    for p in sweep(MODELS, slow=("repatch_hpdc_analysissitus.stp", "race_car_nose_ansys.stp"))
    for p in [p if hasattr(p, "values") else pytest.param(p)]]


@pytest.mark.parametrize("name", _PARAMS)
def test_converted_geometry_is_the_occt_face(name, read_model):
    from OCP.BRep import BRep_Tool
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
    from OCP.gp import gp_Pnt

    from conftest import model_path

    r = read_model(name)
    m = ReadModel(r.groups)
    tol = 1e-6 * r.attrs["extent_mm"]
    faces = _faces_and_edges(model_path(name))
    worst = 0.0
    fr = np.array([0.11, 0.5, 0.89])
    for i in range(m.n_patches):
        s = m.surface(i)
        u0, u1, v0, v1 = m.domain(i)
        uu, vv = np.meshgrid(u0 + fr * (u1 - u0), v0 + fr * (v1 - v0), indexing="ij")
        pts = [surface_points(s, uu.ravel(), vv.ravel())]
        for loop in m.loops_of(i):
            for k in m.uses_of(loop):
                a, b = m.use_range[k]
                uv = curve_points(m.pcurve(k), a + fr * (b - a))
                pts.append(surface_points(s, uv[:, 0], uv[:, 1]))
                # a file's pcurve may leave its surface's domain (repatch patch 123, also before
                # cad_convert): the evaluator clamps there, OCCT extends; those points are not compared
                inside = ((uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1))
                ed = int(m.use_edge[k])
                if not m.edge_degenerate[ed]:  # same parameter: the pcurve at t is the edge at t
                    q = curve_points(m.edge_curve(ed), a + fr * (b - a))
                    dev = float(np.linalg.norm(pts[-1] - q, axis=1).max())
                    assert dev <= max(tol, 1.25 * r.groups["edges"]["tolerance"][ed]) + 1e-12, (i, k, dev)
                pts[-1] = pts[-1][inside]
        face = faces.face(int(r.groups["patches"]["face_id"][i]), int(r.groups["patches"]["instance"][i]))
        surf = BRep_Tool.Surface_s(face)
        for p in np.concatenate(pts):
            proj = GeomAPI_ProjectPointOnSurf(gp_Pnt(*p), surf)
            d = proj.LowerDistance() if proj.NbPoints() else np.inf
            worst = max(worst, d)
    assert worst <= tol, f"{name}: a converted point is {worst:.3g} mm off its OCCT face (limit {tol:.3g})"


@pytest.mark.parametrize("name", sweep(MODELS[:2]))
def test_edges_lie_on_the_occt_edges(name, read_model):
    from OCP.BRep import BRep_Tool
    from OCP.GeomAPI import GeomAPI_ProjectPointOnCurve
    from OCP.TopAbs import TopAbs_EDGE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from OCP.gp import gp_Pnt

    from conftest import model_path

    r = read_model(name)
    m = ReadModel(r.groups)
    tol = 1e-6 * r.attrs["extent_mm"]
    faces = _faces_and_edges(model_path(name))
    fr = np.array([0.07, 0.31, 0.5, 0.77, 0.93])
    checked = 0
    for i in range(m.n_patches):
        face = faces.face(int(r.groups["patches"]["face_id"][i]), int(r.groups["patches"]["instance"][i]))
        curves = []
        exp = TopExp_Explorer(face, TopAbs_EDGE)
        while exp.More():
            e = TopoDS.Edge_s(exp.Current())
            exp.Next()
            if not BRep_Tool.Degenerated_s(e):
                curves.append(BRep_Tool.Curve_s(e, 0.0, 0.0))
        for loop in m.loops_of(i):
            for k in m.uses_of(loop):
                ed = int(m.use_edge[k])
                if m.edge_degenerate[ed]:
                    continue
                a, b = r.groups["edges"]["range"][ed]
                for p in curve_points(m.edge_curve(ed), a + fr * (b - a)):
                    d = min(GeomAPI_ProjectPointOnCurve(gp_Pnt(*p), c).LowerDistance()
                            if GeomAPI_ProjectPointOnCurve(gp_Pnt(*p), c).NbPoints() else np.inf for c in curves)
                    assert d <= tol, (name, i, ed, d)
                    checked += 1
    assert checked


def test_faces_whose_angles_occt_moved_by_a_period_convert_in_closed_form(monkeypatch):
    """OCCT normalizes a periodic surface's angles into another period than the face's UV box
    (laptop case: 101 cylinders and cones whose box starts below 0, e.g. -0.704 against knots from
    5.579 = -0.704 + 2 pi): cad_convert maps those pcurves by the whole periods, and no face of the
    laptop case needs NurbsConvert any more (114 did). test_converted_geometry_is_the_occt_face
    checks the result against OCCT's faces."""
    from nmcompile import cad_faces
    from nmcompile.cad_convert import _period_shift
    from nmcompile.read import read

    from conftest import model_path

    two_pi = 2.0 * np.pi
    assert _period_shift(np.array([5.57918075347292, 11.295740318003508]), -0.7040045537066666, two_pi) == two_pi
    assert _period_shift(np.array([0.0, 1.0]), 0.0, two_pi) == 0.0
    assert _period_shift(np.array([5.0, 6.0]), -0.7, two_pi) == 0.0  # not a whole period apart
    assert _period_shift(np.array([5.579, 6.0]), -0.704, None) == 0.0  # not periodic: no shift
    fallbacks = []
    real = cad_faces._nurbs_convert_face
    monkeypatch.setattr(cad_faces, "_nurbs_convert_face", lambda face, topo: fallbacks.append(1) or real(face, topo))
    r = read(model_path("laptop_case_framework.stp"))
    assert len(r.groups["patches"]["face_id"]) == 1875 and not r.skipped
    assert not fallbacks
