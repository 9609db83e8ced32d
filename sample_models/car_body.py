"""Freeform car-body shell of 1,008 sewn bicubic B-spline patches -> car_body.step.

Construction:

* nine cross-sections along the car (front bumper, bonnet, cowl, windscreen
  header, roof, C-pillar, boot lid, rear) each give sill, door bulge, beltline,
  tumblehome/greenhouse and crown points; they are blended along the length
  (cubic splines in x) and around the section (cubic splines in the section
  parameter) into a smooth shape function;
* a uniform C2 bicubic B-spline control net (NU+3) x (NV+3) is sampled from the
  shape function (a "lofted" class-A-like skin: sides, bonnet, windscreen,
  roof, rear window and boot in one surface);
* the B-spline is cut at every knot into NU x NV Bezier-form patches
  (GeomConvert_BSplineSurfaceToBezierSurface), each written as its own
  bicubic B-spline surface (poles rounded to 0.01 mm: identical on shared
  boundaries, short numbers in the file);
* the patches are sewn (BRepBuilderAPI_Sewing) into one open shell, so
  neighbouring patches share their boundary edges (C1/G1 across them).

The STEP file is written without p-curves (write.surfacecurve.mode = 0, as many
CAD exporters do) to keep it compact; readers rebuild them.

Run from anywhere: ``python sample_models/car_body.py``; writes next to itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from scipy.interpolate import CubicSpline  # noqa: E402

from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace, BRepBuilderAPI_Sewing  # noqa: E402
from OCP.Geom import Geom_BSplineSurface  # noqa: E402
from OCP.GeomConvert import GeomConvert_BSplineSurfaceToBezierSurface  # noqa: E402
from OCP.gp import gp_Pnt  # noqa: E402
from OCP.TColgp import TColgp_Array2OfPnt  # noqa: E402
from OCP.TColStd import TColStd_Array1OfInteger, TColStd_Array1OfReal  # noqa: E402
from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL  # noqa: E402

from _common import count, out_path, print_report, report, write_step  # noqa: E402

NU = 24   # patches around the section (sill -> roof -> sill)
NV = 42   # patches along the car
ROUND = 2  # decimals (mm) of the patch poles (0.01 mm)

# station x, crown height zt, beltline zsh, half width W, sill height zs  [mm]
STATIONS = np.array([
    (0.0,    560.0, 500.0, 760.0, 300.0),   # front bumper
    (350.0,  760.0, 700.0, 850.0, 260.0),   # bonnet leading edge
    (900.0,  880.0, 820.0, 895.0, 250.0),   # bonnet
    (1500.0, 950.0, 880.0, 910.0, 250.0),   # cowl
    (2050.0, 1370.0, 905.0, 905.0, 250.0),  # windscreen header
    (2700.0, 1420.0, 915.0, 900.0, 250.0),  # roof
    (3300.0, 1260.0, 935.0, 895.0, 250.0),  # C-pillar / rear window
    (3850.0, 1010.0, 950.0, 870.0, 260.0),  # boot lid
    (4400.0, 860.0, 840.0, 800.0, 300.0),   # rear
])


def section_points(zt, zsh, W, zs):
    """Eleven (y, z) points, left sill -> crown -> right sill."""
    g = np.clip((zt - zsh) / 400.0, 0.0, 1.0)  # 0 on the bonnet, 1 under the roof
    right = [
        (0.93 * W, zs),                                # sill
        (0.99 * W, zs + 0.45 * (zsh - zs)),            # door bulge
        (0.97 * W, zsh),                               # beltline / shoulder
        (W * (0.95 - 0.2 * g), zsh + 0.55 * (zt - zsh)),  # tumblehome
        (W * 0.55, zt - 0.1 * (zt - zsh) - 8.0),       # roof / bonnet side
    ]
    pts = [(-y, z) for y, z in right] + [(0.0, zt)] + [(y, z) for y, z in reversed(right)]
    return np.array(pts)


def shape_function():
    """(s, t) in [0,1]^2 -> xyz: s around the section, t along the car."""
    xs = STATIONS[:, 0]
    secs = np.array([section_points(*row[1:]) for row in STATIONS])  # (9, 11, 2)
    n_pts = secs.shape[1]
    # along the car: smooth blend of every section point
    along = CubicSpline(xs, secs, axis=0, bc_type="natural")
    s_knots = np.linspace(0.0, 1.0, n_pts)

    def f(s, t):
        x = xs[0] + t * (xs[-1] - xs[0])
        sec = along(x)                          # (11, 2)
        around = CubicSpline(s_knots, sec, axis=0, bc_type="natural")
        yz = around(s)
        return np.column_stack([np.full(len(np.atleast_1d(s)), x), yz])
    return f


def greville(n_spans: int, degree: int = 3) -> np.ndarray:
    knots = np.concatenate([np.zeros(degree), np.linspace(0, 1, n_spans + 1), np.ones(degree)])
    n_poles = n_spans + degree
    return np.array([knots[i + 1:i + 1 + degree].mean() for i in range(n_poles)])


def bspline_surface(poles: np.ndarray, nu_spans: int, nv_spans: int, degree: int = 3) -> Geom_BSplineSurface:
    nu, nv = poles.shape[:2]
    arr = TColgp_Array2OfPnt(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            arr.SetValue(i + 1, j + 1, gp_Pnt(*map(float, poles[i, j])))

    def knots(n_spans):
        k = TColStd_Array1OfReal(1, n_spans + 1)
        m = TColStd_Array1OfInteger(1, n_spans + 1)
        for i in range(n_spans + 1):
            k.SetValue(i + 1, i / n_spans)
            m.SetValue(i + 1, degree + 1 if i in (0, n_spans) else 1)
        return k, m

    uk, um = knots(nu_spans)
    vk, vm = knots(nv_spans)
    return Geom_BSplineSurface(arr, uk, vk, um, vm, degree, degree)


def build():
    f = shape_function()
    gs, gt = greville(NU), greville(NV)
    net = np.stack([f(gs, t) for t in gt], axis=1)  # (NU+3, NV+3, 3)
    skin = bspline_surface(net, NU, NV)

    conv = GeomConvert_BSplineSurfaceToBezierSurface(skin)
    assert conv.NbUPatches() == NU and conv.NbVPatches() == NV
    sew = BRepBuilderAPI_Sewing(1e-3)
    for i in range(1, NU + 1):
        for j in range(1, NV + 1):
            bez = conv.Patch(i, j)
            p = np.array([[[bez.Pole(a, b).X(), bez.Pole(a, b).Y(), bez.Pole(a, b).Z()]
                           for b in range(1, 5)] for a in range(1, 5)])
            patch = bspline_surface(np.round(p, ROUND) + 0.0, 1, 1)
            sew.Add(BRepBuilderAPI_MakeFace(patch, 1e-6).Face())
    sew.Perform()
    shell = sew.SewedShape()
    n_faces, n_shells = count(shell, TopAbs_FACE), count(shell, TopAbs_SHELL)
    if n_faces != NU * NV or n_shells != 1:
        raise RuntimeError(f"sewing gave {n_faces} faces in {n_shells} shells")
    return shell


def main() -> None:
    shell = build()
    step = write_step(shell, out_path("car_body.step"), "car_body", pcurves=False)
    print_report(report(step))


if __name__ == "__main__":
    main()
