"""Benchmark: points + unit normals per second on real B-spline faces.

    python bench/bench_nurbs.py [--quick]

(a) OCP per point (GeomLProp_SLProps: SetParameters, Value, Normal in a
    Python loop), (b) nmcompile.nurbs scattered path (surface_derivs in
    chunks of 8192 + normals), (c) grid path (surface_derivs_grid + normals),
all in the same run on the same faces.  Also checks that the three agree.
"""

from __future__ import annotations

import os
import sys
import time

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

from OCP.BRep import BRep_Tool
from OCP.BRepAdaptor import BRepAdaptor_Surface
from OCP.GeomAbs import GeomAbs_BSplineSurface
from OCP.GeomConvert import GeomConvert
from OCP.GeomLProp import GeomLProp_SLProps
from OCP.IFSelect import IFSelect_RetDone
from OCP.IGESControl import IGESControl_Reader
from OCP.Message import Message, Message_Gravity
from OCP.STEPControl import STEPControl_Reader
from OCP.TopAbs import TopAbs_FACE
from OCP.TopExp import TopExp_Explorer
from OCP.TopoDS import TopoDS

from nmcompile import nurbs as nb

MODELS = "/work/shared/models"
# (model, index among its B-spline faces: the one with the most poles)
CASES = [
    "sunglasses_lens_pythonocc.igs",
    "repatch_hpdc_analysissitus.stp",
    "headphone_headband_ploopy.step",
    "propeller_shaft_bladex.iges",
]


def load(name):
    printers = Message.DefaultMessenger_s().Printers()
    for i in range(printers.Lower(), printers.Upper() + 1):
        printers.Value(i).SetTraceLevel(Message_Gravity.Message_Fail)
    ext = os.path.splitext(name)[1].lower()
    r = STEPControl_Reader() if ext in (".stp", ".step") else IGESControl_Reader()
    assert r.ReadFile(os.path.join(MODELS, name)) == IFSelect_RetDone
    r.TransferRoots()
    return r.OneShape()


def bspline_faces(shape):
    ex = TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():
        f = TopoDS.Face_s(ex.Current())
        ex.Next()
        if BRep_Tool.Surface_s(f) is None:
            continue
        if BRepAdaptor_Surface(f).GetType() == GeomAbs_BSplineSurface:
            yield GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(f))


def to_nurbs(bs):
    if bs.IsUPeriodic() or bs.IsVPeriodic():
        bs = bs.Copy()
        if bs.IsUPeriodic():
            bs.SetUNotPeriodic()
        if bs.IsVPeriodic():
            bs.SetVNotPeriodic()
    nu, nv = bs.NbUPoles(), bs.NbVPoles()
    Pw = np.empty((nu, nv, 4))
    for i in range(nu):
        for j in range(nv):
            p = bs.Pole(i + 1, j + 1)
            w = bs.Weight(i + 1, j + 1)
            Pw[i, j] = (w * p.X(), w * p.Y(), w * p.Z(), w)

    def seq(a):
        return np.array([a.Value(i) for i in range(a.Lower(), a.Upper() + 1)])

    return nb.Surface(bs.UDegree(), bs.VDegree(), seq(bs.UKnotSequence()), seq(bs.VKnotSequence()), Pw)


def occ_eval(gs, u, v):
    props = GeomLProp_SLProps(gs, 1, 1e-9)
    P = np.empty((len(u), 3))
    N = np.empty((len(u), 3))
    for i in range(len(u)):
        props.SetParameters(float(u[i]), float(v[i]))
        p = props.Value()
        P[i] = p.X(), p.Y(), p.Z()
        if props.IsNormalDefined():
            n = props.Normal()
            N[i] = n.X(), n.Y(), n.Z()
        else:
            N[i] = np.nan
    return P, N


def best_of(fn, repeat):
    best = np.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(quick=False):
    n_occ = 5_000 if quick else 20_000
    n_sc = 50_000 if quick else 250_000
    g = 224 if quick else 500  # grid g x g
    rng = np.random.default_rng(0)
    print(f"numpy {np.__version__}; points+normals per second (best of 3); "
          f"OCP {n_occ} pts, scattered {n_sc} pts, grid {g}x{g}")
    hdr = f"{'face':42s} {'deg':>5s} {'poles':>8s} {'rat':>3s} | {'OCP':>9s} {'scattered':>10s} {'grid':>10s} | {'sc/OCP':>7s} {'grid/OCP':>8s} | {'max|dn|':>8s}"
    print(hdr)
    print("-" * len(hdr))
    rows = []
    for name in CASES:
        shape = load(name)
        faces = list(bspline_faces(shape))
        gs = max(faces, key=lambda f: f.NbUPoles() * f.NbVPoles())
        s = to_nurbs(gs)
        u0, u1, v0, v1 = s.domain
        u = rng.uniform(u0, u1, n_sc)
        v = rng.uniform(v0, v1, n_sc)
        ug = np.linspace(u0, u1, g)
        vg = np.linspace(v0, v1, g)

        t_occ, (P_occ, N_occ) = best_of(lambda: occ_eval(gs, u[:n_occ], v[:n_occ]), 1 if quick else 2)

        def scattered():
            SKL = nb.surface_derivs(s, u, v, 1)
            return SKL[0, 0], nb.surface_normals(s, u, v)

        def scattered_once():
            # points and normals from one derivative evaluation
            SKL = nb.surface_derivs(s, u, v, 1)
            n = nb._normals_from_derivs(s, u, v, SKL[1, 0], SKL[0, 1])
            return SKL[0, 0], n

        def grid():
            SKL = nb.surface_derivs_grid(s, ug, vg, 1)
            uu = np.repeat(ug, g)
            vv = np.tile(vg, g)
            n = nb._normals_from_derivs(s, uu, vv, SKL[1, 0].reshape(-1, 3), SKL[0, 1].reshape(-1, 3))
            return SKL[0, 0], n.reshape(g, g, 3)

        t_sc, (P_sc, N_sc) = best_of(scattered_once, 3)
        t_gr, (P_gr, N_gr) = best_of(grid, 3)
        # agreement
        ok = np.all(np.isfinite(N_occ), axis=1)
        dn = np.abs(N_sc[:n_occ][ok] - N_occ[ok]).max()
        Pg_sc = nb.surface_points(s, np.repeat(ug, g), np.tile(vg, g)).reshape(g, g, 3)
        assert np.abs(Pg_sc - P_gr).max() <= 1e-9 * max(1.0, np.abs(P_gr).max())
        assert np.abs(P_sc[:n_occ] - P_occ).max() <= 1e-9 * max(1.0, np.abs(P_occ).max())
        r_occ = n_occ / t_occ
        r_sc = n_sc / t_sc
        r_gr = g * g / t_gr
        label = f"{name[:30]} ({len(faces)} bs)"
        print(f"{label:42s} {s.degree_u},{s.degree_v:<3d} {s.shape[0]:>4d}x{s.shape[1]:<3d} {'y' if s.rational else 'n':>3s} | "
              f"{r_occ/1e6:7.3f} M {r_sc/1e6:8.2f} M {r_gr/1e6:8.2f} M | {r_sc/r_occ:6.1f}x {r_gr/r_occ:7.1f}x | {dn:8.1e}")
        rows.append((r_occ, r_sc, r_gr))
    a = np.array(rows)
    gm = np.exp(np.log(a).mean(axis=0))
    print("-" * len(hdr))
    print(f"{'geometric mean':42s} {'':>5s} {'':>8s} {'':>3s} | {gm[0]/1e6:7.3f} M {gm[1]/1e6:8.2f} M {gm[2]/1e6:8.2f} M | "
          f"{gm[1]/gm[0]:6.1f}x {gm[2]/gm[0]:7.1f}x |")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
