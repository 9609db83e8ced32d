"""Tests for nmcompile.nurbs: against OCP (OCCT 7.9) on every real model,
against scipy, and on synthetic edge cases (unclamped knots, degree 0/1,
singular points).

Tolerance policy: every comparison with OCP asserts, per sample,
``|ours - occ| <= 1e-9 * max(|occ|, R / (du^k dv^l))`` for the derivative
d^{k+l}S/du^k dv^l (k = l = 0: the point), where ``R`` is the largest
control-point norm and ``du``, ``dv`` the domain lengths: the quantity's own
magnitude, or -- where it is (nearly) zero, e.g. Suv of a ruled surface,
which both evaluators then only get to rounding level -- the magnitude of
the terms it is computed from.  Normals are compared directly (unit
vectors).  Nothing else is loosened.  Run ``pytest -s`` to see the maxima.

The OCP helpers here are for tests and benches only (production code must
not import OCP outside the read stage).
"""

from __future__ import annotations

import functools
import os
from fractions import Fraction
from math import comb

import numpy as np
import pytest

from nmcompile import nurbs as nb

from conftest import SHARED_MODELS  # noqa: E402

MODELS_DIR = str(SHARED_MODELS)
TOL = 1e-9
# Normals at singular points (where OCCT has none): asserted to TOL against
# the exact limit (rational arithmetic, 1e-12 inside); the comparison with
# OCCT's normals extrapolated to the limit is limited by OCCT's own rounding
# near the singularity (measured 2e-9 .. 2e-7 depending on the step).
OCC_SING_TOL = 1e-6
# near-singular samples (degeneracy a hair off the sample): the limit is not
# defined below that scale (see compare_surface)
NEAR_SING_TOL = 1e-4
N_PARAMS = 50

# The three odd files have no surfaces to compare (tests/test_read.py covers them).
from conftest import GOOD_SHARED, sweep  # noqa: E402

ALL_MODELS = sweep(GOOD_SHARED)

# collected maxima, printed at the end with -s
REPORT: dict[str, float] = {}


def _record(key, value):
    REPORT[key] = max(REPORT.get(key, 0.0), float(value))


@pytest.fixture(scope="module", autouse=True)
def _print_report():
    yield
    if REPORT:
        print("\n--- nurbs vs reference: max errors (|d| / max(|ref|, typical)) ---")
        for k in sorted(REPORT):
            print(f"  {k:55s} {REPORT[k]:.3e}")


# ==========================================================================
# OCP helpers (tests/bench only)
# ==========================================================================

occ = pytest.importorskip("OCP")

from OCP.BRep import BRep_Tool  # noqa: E402
from OCP.BRepAdaptor import BRepAdaptor_Surface  # noqa: E402
from OCP.BRepBuilderAPI import BRepBuilderAPI_NurbsConvert  # noqa: E402
from OCP.Geom import Geom_BSplineCurve, Geom_BSplineSurface, Geom_TrimmedCurve  # noqa: E402
from OCP.Geom2d import Geom2d_BSplineCurve, Geom2d_TrimmedCurve  # noqa: E402
from OCP.Geom2dConvert import Geom2dConvert  # noqa: E402
from OCP.GeomAbs import (  # noqa: E402
    GeomAbs_BSplineSurface,
    GeomAbs_Cone,
    GeomAbs_Sphere,
)
from OCP.GeomConvert import GeomConvert  # noqa: E402
from OCP.GeomLProp import GeomLProp_SLProps  # noqa: E402
from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec, gp_Vec2d  # noqa: E402
from OCP.IFSelect import IFSelect_RetDone  # noqa: E402
from OCP.IGESControl import IGESControl_Reader  # noqa: E402
from OCP.Message import Message, Message_Gravity  # noqa: E402
from OCP.STEPControl import STEPControl_Reader  # noqa: E402
from OCP.TColgp import TColgp_Array2OfPnt  # noqa: E402
from OCP.TColStd import (  # noqa: E402
    TColStd_Array1OfInteger,
    TColStd_Array1OfReal,
    TColStd_Array2OfReal,
)
from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE, TopAbs_REVERSED  # noqa: E402
from OCP.TopExp import TopExp_Explorer  # noqa: E402
from OCP.TopoDS import TopoDS  # noqa: E402


def _quiet_occt():
    printers = Message.DefaultMessenger_s().Printers()
    for i in range(printers.Lower(), printers.Upper() + 1):
        printers.Value(i).SetTraceLevel(Message_Gravity.Message_Fail)


@functools.lru_cache(maxsize=None)
def load_shape(name: str):
    """Read a STEP/IGES model; None when it fails to load."""
    _quiet_occt()
    path = os.path.join(MODELS_DIR, name)
    ext = os.path.splitext(name)[1].lower()
    reader = STEPControl_Reader() if ext in (".stp", ".step") else IGESControl_Reader()
    if reader.ReadFile(path) != IFSelect_RetDone:
        return None
    reader.TransferRoots()
    shape = reader.OneShape()
    return None if shape.IsNull() else shape


def iter_faces(shape):
    ex = TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():
        yield TopoDS.Face_s(ex.Current())
        ex.Next()


def iter_edges(shape):
    ex = TopExp_Explorer(shape, TopAbs_EDGE)
    while ex.More():
        yield TopoDS.Edge_s(ex.Current())
        ex.Next()


def face_type(face):
    if BRep_Tool.Surface_s(face) is None:  # triangulation-only faces
        return None
    try:
        return BRepAdaptor_Surface(face).GetType()
    except Exception:  # faces without a surface (tessellated STEP)
        return None


def _knot_seq(arr) -> np.ndarray:
    return np.array([arr.Value(i) for i in range(arr.Lower(), arr.Upper() + 1)])


def surface_to_nurbs(bs, reversed_: bool = False) -> nb.Surface:
    """Geom_BSplineSurface -> nurbs.Surface (periodic: made non-periodic on a copy)."""
    if bs.IsUPeriodic() or bs.IsVPeriodic():
        bs = bs.Copy()  # OCP returns the dynamic type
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
    return nb.Surface(
        bs.UDegree(),
        bs.VDegree(),
        _knot_seq(bs.UKnotSequence()),
        _knot_seq(bs.VKnotSequence()),
        Pw,
        reversed=reversed_,
    )


def curve_to_nurbs(bc) -> nb.Curve:
    """Geom_BSplineCurve or Geom2d_BSplineCurve -> nurbs.Curve."""
    two_d = isinstance(bc, Geom2d_BSplineCurve)
    if bc.IsPeriodic():
        bc = bc.Copy()
        bc.SetNotPeriodic()
    n = bc.NbPoles()
    dim = 2 if two_d else 3
    Pw = np.empty((n, dim + 1))
    for i in range(n):
        p = bc.Pole(i + 1)
        w = bc.Weight(i + 1)
        xyz = (p.X(), p.Y()) if two_d else (p.X(), p.Y(), p.Z())
        Pw[i, :dim] = np.multiply(w, xyz)
        Pw[i, dim] = w
    return nb.Curve(bc.Degree(), _knot_seq(bc.KnotSequence()), Pw)


def nurbs_to_occ(s: nb.Surface):
    """nurbs.Surface -> Geom_BSplineSurface (to check synthetic cases with OCCT)."""
    def knots_mults(k):
        vals, mults = np.unique(k, return_counts=True)
        K = TColStd_Array1OfReal(1, len(vals))
        M = TColStd_Array1OfInteger(1, len(vals))
        for i, (a, m) in enumerate(zip(vals, mults)):
            K.SetValue(i + 1, float(a))
            M.SetValue(i + 1, int(m))
        return K, M

    nu, nv = s.shape
    P = TColgp_Array2OfPnt(1, nu, 1, nv)
    W = TColStd_Array2OfReal(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            w = s.Pw[i, j, 3]
            x = s.Pw[i, j, :3] / w
            P.SetValue(i + 1, j + 1, gp_Pnt(*map(float, x)))
            W.SetValue(i + 1, j + 1, float(w))
    Ku, Mu = knots_mults(s.knots_u)
    Kv, Mv = knots_mults(s.knots_v)
    return Geom_BSplineSurface(P, W, Ku, Kv, Mu, Mv, s.degree_u, s.degree_v)


def occ_surface_d2(gs, u, v):
    """OCP D2 at each (u, v): dict of (N, 3) arrays and OCP normals (NaN if undefined)."""
    P, d1u, d1v = gp_Pnt(), gp_Vec(), gp_Vec()
    d2u, d2v, d2uv = gp_Vec(), gp_Vec(), gp_Vec()
    out = {k: np.empty((len(u), 3)) for k in ("S", "Su", "Sv", "Suu", "Svv", "Suv", "n")}
    props = GeomLProp_SLProps(gs, 1, 1e-9)
    for i, (a, b) in enumerate(zip(u, v)):
        gs.D2(float(a), float(b), P, d1u, d1v, d2u, d2v, d2uv)
        out["S"][i] = P.X(), P.Y(), P.Z()
        out["Su"][i] = d1u.X(), d1u.Y(), d1u.Z()
        out["Sv"][i] = d1v.X(), d1v.Y(), d1v.Z()
        out["Suu"][i] = d2u.X(), d2u.Y(), d2u.Z()
        out["Svv"][i] = d2v.X(), d2v.Y(), d2v.Z()
        out["Suv"][i] = d2uv.X(), d2uv.Y(), d2uv.Z()
        props.SetParameters(float(a), float(b))
        if props.IsNormalDefined():
            n = props.Normal()
            out["n"][i] = n.X(), n.Y(), n.Z()
        else:
            out["n"][i] = np.nan
    return out


def occ_curve_d2(gc, t, dim):
    if dim == 2:
        P, V1, V2 = gp_Pnt2d(), gp_Vec2d(), gp_Vec2d()
        get = lambda q: (q.X(), q.Y())  # noqa: E731
    else:
        P, V1, V2 = gp_Pnt(), gp_Vec(), gp_Vec()
        get = lambda q: (q.X(), q.Y(), q.Z())  # noqa: E731
    out = np.empty((3, len(t), dim))
    for i, a in enumerate(t):
        gc.D2(float(a), P, V1, V2)
        out[0, i], out[1, i], out[2, i] = get(P), get(V1), get(V2)
    return out


def rel_err(a, b, floor=0.0):
    """max_i |a_i - b_i| / max(|b_i|, floor)  (see module docstring)."""
    a = np.asarray(a, dtype=float).reshape(-1, np.shape(a)[-1])
    b = np.asarray(b, dtype=float).reshape(-1, np.shape(b)[-1])
    if a.shape[0] == 0:
        return 0.0
    mag = np.linalg.norm(b, axis=1)
    d = np.linalg.norm(a - b, axis=1)
    return float((d / np.maximum(np.maximum(mag, floor), 1e-300)).max())


def rel_errs(a, b, floor=0.0):
    """Per-sample |a_i - b_i| / max(|b_i|, floor)."""
    a = np.asarray(a, dtype=float).reshape(-1, np.shape(a)[-1])
    b = np.asarray(b, dtype=float).reshape(-1, np.shape(b)[-1])
    mag = np.linalg.norm(b, axis=1)
    return np.linalg.norm(a - b, axis=1) / np.maximum(np.maximum(mag, floor), 1e-300)


# ---- exact reference (rational arithmetic) --------------------------------
# Floats are exact rationals: evaluating the B-spline with fractions gives
# the exact value of the surface the arrays describe.  Used to arbitrate
# where OCCT and nurbs disagree by more than TOL.


def exact_basis(knots, p, span, t, nder):
    """Exact N^(k)_{span-p+j, p}(t), j = 0..p, k = 0..nder (Cox-de Boor)."""
    U = [Fraction(float(x)) for x in knots]
    t = Fraction(float(t))

    @functools.lru_cache(maxsize=None)
    def D(i, q, k):
        if q == 0:
            return Fraction(int(k == 0 and i == span))
        a = Fraction(0)
        if k == 0:
            if U[i + q] != U[i]:
                a += (t - U[i]) / (U[i + q] - U[i]) * D(i, q - 1, 0)
            if U[i + q + 1] != U[i + 1]:
                a += (U[i + q + 1] - t) / (U[i + q + 1] - U[i + 1]) * D(i + 1, q - 1, 0)
        else:
            if U[i + q] != U[i]:
                a += Fraction(q) / (U[i + q] - U[i]) * D(i, q - 1, k - 1)
            if U[i + q + 1] != U[i + 1]:
                a -= Fraction(q) / (U[i + q + 1] - U[i + 1]) * D(i + 1, q - 1, k - 1)
        return a

    return [[D(span - p + j, p, k) for j in range(p + 1)] for k in range(nder + 1)]


def exact_surface_derivs(s: nb.Surface, u, v, nder=2):
    """Exact SKL[(k, l)] (as float arrays) at one parameter pair."""
    pu, pv = s.degree_u, s.degree_v
    su = int(nb.find_spans(s.knots_u, pu, s.shape[0], np.array([u]))[0])
    sv = int(nb.find_spans(s.knots_v, pv, s.shape[1], np.array([v]))[0])
    u0, u1, v0, v1 = s.domain
    Bu = exact_basis(s.knots_u, pu, su, min(max(u, u0), u1), nder)
    Bv = exact_basis(s.knots_v, pv, sv, min(max(v, v0), v1), nder)
    A = {}
    for k in range(nder + 1):
        for l in range(nder + 1):
            acc = [Fraction(0)] * 4
            for a in range(pu + 1):
                for b in range(pv + 1):
                    c = Bu[k][a] * Bv[l][b]
                    if c:
                        P = s.Pw[su - pu + a, sv - pv + b]
                        for d in range(4):
                            acc[d] += c * Fraction(float(P[d]))
            A[k, l] = acc
    S = {}
    for k in range(nder + 1):
        for l in range(nder + 1):
            x = A[k, l][:3]
            for i in range(k + 1):
                for j in range(l + 1):
                    if i or j:
                        c = comb(k, i) * comb(l, j) * A[i, j][3]
                        x = [xi - c * yi for xi, yi in zip(x, S[k - i, l - j])]
            S[k, l] = [xi / A[0, 0][3] for xi in x]
    return {kl: np.array([float(c) for c in val]) for kl, val in S.items()}


def _pole_radius(Pw):
    """Largest |control point| (rounding errors scale with it)."""
    X = Pw[..., :-1] / Pw[..., -1:]
    return float(np.linalg.norm(X.reshape(-1, X.shape[-1]), axis=1).max())


def sample_params(s: nb.Surface, n, rng):
    u0, u1, v0, v1 = s.domain
    u = rng.uniform(u0, u1, n)
    v = rng.uniform(v0, v1, n)
    # always include the corners (domain-end spans)
    u[:4] = (u0, u1, u0, u1)
    v[:4] = (v0, v0, v1, v1)
    return u, v


QUANTS = (("S", (0, 0)), ("Su", (1, 0)), ("Sv", (0, 1)), ("Suu", (2, 0)), ("Svv", (0, 2)), ("Suv", (1, 1)))


def _extrapolated_occ_normal(gs, s, u, v, h=1e-6):
    """OCCT normal at the limit towards (u, v) from inside: 3-point Richardson
    extrapolation of the normals at distances h, 2h, 4h (fraction of the
    domain) towards the centre.  Accurate to ~1e-9 near a singular point."""
    u0, u1, v0, v1 = s.domain
    su = np.where(u <= 0.5 * (u0 + u1), 1.0, -1.0) * (u1 - u0)
    sv = np.where(v <= 0.5 * (v0 + v1), 1.0, -1.0) * (v1 - v0)
    n = [occ_surface_d2(gs, u + f * h * su, v + f * h * sv)["n"] for f in (1, 2, 4)]
    r = (8 * n[0] - 6 * n[1] + n[2]) / 3
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def _exact_limit_normal(s, u, v, h=1e-12):
    """Exact (rational arithmetic) Su x Sv at the points moved h (fraction of
    the domain) towards the centre: the limit normal up to O(h)."""
    u0, u1, v0, v1 = s.domain
    out = np.empty((len(u), 3))
    for i in range(len(u)):
        uu = u[i] + (h if u[i] <= 0.5 * (u0 + u1) else -h) * (u1 - u0)
        vv = v[i] + (h if v[i] <= 0.5 * (v0 + v1) else -h) * (v1 - v0)
        ex = exact_surface_derivs(s, uu, vv, 1)
        N = np.cross(ex[1, 0], ex[0, 1])
        out[i] = N / np.linalg.norm(N)
    return out


def compare_surface(gs, s: nb.Surface, rng, n=N_PARAMS, tag="faces"):
    """Compare our scattered evaluator with OCP D2 and normals; returns the
    max errors (asserting is left to the caller).

    Samples where OCCT and we differ by more than TOL are arbitrated with the
    exact (rational arithmetic) value: the error then recorded for that
    sample is ours vs exact (and OCCT's own error is recorded too)."""
    u, v = sample_params(s, n, rng)
    ref = occ_surface_d2(gs, u, v)
    SKL = nb.surface_derivs(s, u, v, 2)
    # characteristic magnitude of d^{k+l}S/du^k dv^l on this surface
    R = _pole_radius(s.Pw)
    u0, u1, v0, v1 = s.domain
    fl = {kl: R / ((u1 - u0) ** kl[0] * (v1 - v0) ** kl[1]) for _, kl in QUANTS}
    per = {key: rel_errs(SKL[kl], ref[key], fl[kl]) for key, kl in QUANTS}
    bad = np.zeros(len(u), dtype=bool)
    for e in per.values():
        bad |= e > TOL
    for i in np.nonzero(bad)[0][:10]:
        ex = exact_surface_derivs(s, u[i], v[i])
        for key, kl in QUANTS:
            occ_e = rel_errs(ref[key][i : i + 1], ex[kl][None], fl[kl])[0]
            our_e = rel_errs(SKL[kl][i : i + 1], ex[kl][None], fl[kl])[0]
            if per[key][i] > TOL:
                _record(f"{tag}: {key} OCCT vs exact (arbitrated samples)", occ_e)
                _record(f"{tag}: {key} ours vs exact (arbitrated samples)", our_e)
                _record(f"{tag}: arbitrated samples", REPORT.get(f"{tag}: arbitrated samples", 0) + 1)
            per[key][i] = our_e
    errs = {key: float(e.max(initial=0.0)) for key, e in per.items()}

    n_ours = nb.surface_normals(s, u, v)
    assert np.all(np.isfinite(n_ours))
    sign = -1.0 if s.reversed else 1.0
    # singular samples (apex / pole / collapsed edge hit by a corner sample):
    # OCCT's normal there is undefined or decided by rounding noise; ours is
    # the limit from inside: compare with OCCT's extrapolated limit.
    sing = nb._singular_mask(s, SKL[1, 0], SKL[0, 1], np.cross(SKL[1, 0], SKL[0, 1]))
    ok = np.all(np.isfinite(ref["n"]), axis=1) & ~sing
    errs["normal"] = rel_err(n_ours[ok], sign * ref["n"][ok])
    if sing.any():
        # Reference: the exact normal (rational arithmetic) at h, 2h, 4h
        # (h = 1e-5 or 2e-6 of the domain) towards the centre, Richardson-extrapolated
        # to h -> 0 (truncation ~h^3).  "Clean" singular samples: Su x Sv
        # vanishes in floating point (collapsed row / column up to rounding,
        # whose ulp-level offsets contribute ~1e-16/h): asserted to TOL.
        # Otherwise the degeneracy lies a hair (relative 1e-16..1e-8) off the
        # sample (e.g. a converted cone whose apex is not exactly on the
        # boundary): below that scale the normal turns; ours is the normal
        # of the bulk (the direction of d(Su x Sv)): asserted to NEAR_SING_TOL.
        us, vs = u[sing], v[sing]
        Su, Sv = SKL[1, 0][sing], SKL[0, 1][sing]
        meas = np.linalg.norm(np.cross(Su, Sv), axis=1) * (u1 - u0) * (v1 - v0) / (
            s.scale() * np.maximum(np.linalg.norm(Su, axis=1) * (u1 - u0), np.linalg.norm(Sv, axis=1) * (v1 - v0))
        )
        # (two step sizes: the larger one has less rounding, the smaller one
        # less truncation where the normal turns fast; the better one counts)
        e_lim = np.full(len(us), np.inf)
        for h in (1e-5, 2e-6):
            d = [_exact_limit_normal(s, us, vs, f * h) for f in (1, 2, 4)]
            lim = (8 * d[0] - 6 * d[1] + d[2]) / 3
            lim /= np.linalg.norm(lim, axis=1, keepdims=True)
            e_lim = np.minimum(e_lim, rel_errs(n_ours[sing], sign * lim))
        clean = meas <= 1e-15
        if clean.any():
            errs["normal at singular samples vs exact limit"] = float(e_lim[clean].max())
        if (~clean).any():
            errs["normal at near-singular samples vs exact limit"] = float(e_lim[~clean].max())
            _record(f"{tag}: near-singular samples", REPORT.get(f"{tag}: near-singular samples", 0) + (~clean).sum())
        lim = _extrapolated_occ_normal(gs, s, u[sing], v[sing])
        errs["normal at singular samples vs OCCT extrapolated"] = rel_err(n_ours[sing], sign * lim)
        _record(f"{tag}: singular samples", REPORT.get(f"{tag}: singular samples", 0) + sing.sum())
    for k, e in errs.items():
        _record(f"{tag}: {k}", e)
    return errs


def _assert_errs(errs, what):
    for k, e in errs.items():
        tol = {
            "normal at singular samples vs OCCT extrapolated": OCC_SING_TOL,
            "normal at near-singular samples vs exact limit": NEAR_SING_TOL,
        }.get(k, TOL)
        assert e <= tol, f"{what}: {k} rel err {e:.3e}"


# ==========================================================================
# real models
# ==========================================================================


def _bspline_faces(shape):
    for face in iter_faces(shape):
        if face_type(face) == GeomAbs_BSplineSurface:
            gs = GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(face))
            yield face, gs


def _converted_faces(shape, per_type, rng):
    """NurbsConvert'ed non-B-spline faces, at most per_type of each type."""
    by_type: dict = {}
    for face in iter_faces(shape):
        t = face_type(face)
        if t is None or t == GeomAbs_BSplineSurface:
            continue
        by_type.setdefault(t, []).append(face)
    for t, faces in sorted(by_type.items(), key=lambda kv: int(kv[0])):
        idx = rng.permutation(len(faces))[:per_type]
        for i in sorted(idx):
            face = faces[i]
            conv = BRepBuilderAPI_NurbsConvert(face, True)
            nf = TopoDS.Face_s(conv.Shape())
            gs = GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(nf))
            yield t, nf, gs


def _check_model_faces(name, max_faces=None, n_params=N_PARAMS):
    shape = load_shape(name)
    assert shape is not None, f"{name}: does not load"
    rng = np.random.default_rng(12345)
    faces = list(_bspline_faces(shape))
    worst = {}
    checked = 0
    if faces:
        sel = range(len(faces))
        if max_faces is not None and len(faces) > max_faces:
            sel = sorted(rng.permutation(len(faces))[:max_faces])
        for i in sel:
            face, gs = faces[i]
            s = surface_to_nurbs(gs, face.Orientation() == TopAbs_REVERSED)
            errs = compare_surface(gs, s, rng, n_params, tag="B-spline faces")
            for k, e in errs.items():
                worst[k] = max(worst.get(k, 0.0), e)
            checked += 1
    # analytic faces converted to (rational, possibly unclamped) NURBS
    for _t, nf, gs in _converted_faces(shape, 3, rng):
        s = surface_to_nurbs(gs, nf.Orientation() == TopAbs_REVERSED)
        errs = compare_surface(gs, s, rng, n_params, tag="converted analytic faces")
        for k, e in errs.items():
            worst[k] = max(worst.get(k, 0.0), e)
        checked += 1
    assert checked, f"{name}: no faces with a surface"
    _assert_errs(worst, name)
    return checked


# a subsample keeps the default run short; every model is covered
@pytest.mark.parametrize("name", ALL_MODELS)
def test_model_faces_vs_occ(name):
    _check_model_faces(name, max_faces=40, n_params=N_PARAMS)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL_MODELS)
def test_model_faces_vs_occ_all(name, request):
    _check_model_faces(name, max_faces=None, n_params=N_PARAMS)


def _check_model_curves(name, max_edges=None, n_params=20):
    shape = load_shape(name)
    assert shape is not None, f"{name}: does not load"
    rng = np.random.default_rng(777)
    edges = [e for e in iter_edges(shape) if not BRep_Tool.Degenerated_s(e)]
    assert edges, f"{name}: no edges"
    if max_edges is not None and len(edges) > max_edges:
        edges = [edges[i] for i in sorted(rng.permutation(len(edges))[:max_edges])]
    worst = {}
    done = 0
    for e in edges:
        c3 = BRep_Tool.Curve_s(e, 0.0, 0.0)
        if c3 is None:
            continue
        f, l = BRep_Tool.Range_s(e)
        if not l > f:
            continue
        bc = GeomConvert.CurveToBSplineCurve_s(Geom_TrimmedCurve(c3, f, l))
        c = curve_to_nurbs(bc)
        t0, t1 = c.domain
        t = np.concatenate([[t0, t1], rng.uniform(t0, t1, n_params - 2)])
        ref = occ_curve_d2(bc, t, 3)
        CK = nb.curve_derivs(c, t, 2)
        R = _pole_radius(c.Pw)
        for k, key in enumerate(("C", "C'", "C''")):
            err = rel_err(CK[k], ref[k], R / (t1 - t0) ** k)
            worst[key] = max(worst.get(key, 0.0), err)
            _record(f"edge 3D curves: {key}", err)
        done += 1
    # pcurves (2D) of the first faces
    n2 = 0
    for face in iter_faces(shape):
        if face_type(face) is None:
            continue
        for e in iter_edges(face):
            c2 = BRep_Tool.CurveOnSurface_s(e, face, 0.0, 0.0)
            if c2 is None:
                continue
            f, l = BRep_Tool.Range_s(e, face)
            if not l > f:
                continue
            bc = Geom2dConvert.CurveToBSplineCurve_s(Geom2d_TrimmedCurve(c2, f, l))
            c = curve_to_nurbs(bc)
            assert c.dim == 2
            t0, t1 = c.domain
            t = np.concatenate([[t0, t1], rng.uniform(t0, t1, n_params - 2)])
            ref = occ_curve_d2(bc, t, 2)
            CK = nb.curve_derivs(c, t, 2)
            R = _pole_radius(c.Pw)
            for k, key in enumerate(("C", "C'", "C''")):
                err = rel_err(CK[k], ref[k], R / (t1 - t0) ** k)
                worst["2D " + key] = max(worst.get("2D " + key, 0.0), err)
                _record(f"pcurves (2D): {key}", err)
            n2 += 1
        if max_edges is not None and n2 >= max_edges // 4:
            break
    assert done > 0
    for k, e in worst.items():
        assert e <= TOL, f"{name}: {k} rel err {e:.3e}"


@pytest.mark.parametrize("name", ALL_MODELS)
def test_model_curves_vs_occ(name):
    _check_model_curves(name, max_edges=120)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL_MODELS)
def test_model_curves_vs_occ_all(name, request):
    _check_model_curves(name, max_edges=None)


def test_broken_and_odd_models_are_recognized():
    assert load_shape("broken_header_dme_ansys.stp") is None
    for name in ("odd_tessellated_nist_ftc_08.stp", "odd_wireframe_only_analysissitus.igs"):
        shape = load_shape(name)
        assert shape is not None
        assert not list(_bspline_faces(shape))


# --------------------------------------------------------------------------
# singular points on real geometry
# --------------------------------------------------------------------------


def _analytic_faces(name, kind):
    shape = load_shape(name)
    return [f for f in iter_faces(shape) if face_type(f) == kind]


def _check_sphere_face(face):
    """All normals of a converted sphere face are radial (sign fixed by
    orientation), on a grid including the domain boundary (poles if any)."""
    sph = BRepAdaptor_Surface(face).Sphere()
    C = sph.Location()
    C = np.array([C.X(), C.Y(), C.Z()])
    R = sph.Radius()
    # gp_Sphere: Su x Sv points outwards for a direct frame
    outward = 1.0 if sph.Direct() else -1.0
    conv = BRepBuilderAPI_NurbsConvert(face, True)
    nf = TopoDS.Face_s(conv.Shape())
    gs = GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(nf))
    rev = nf.Orientation() == TopAbs_REVERSED
    s = surface_to_nurbs(gs, rev)
    u0, u1, v0, v1 = s.domain
    u = np.linspace(u0, u1, 41)
    v = np.linspace(v0, v1, 41)
    n = nb.surface_normals_grid(s, u, v)
    P = nb.surface_points_grid(s, u, v)
    assert np.all(np.isfinite(n))
    radial = (P - C) / R
    assert np.abs(np.linalg.norm(P - C, axis=-1) - R).max() <= 1e-9 * R
    expect = radial * outward * (-1.0 if rev else 1.0)
    err = np.linalg.norm(n - expect, axis=-1).max()
    _record("sphere faces: normal vs radial (grid)", err)
    assert err <= 1e-9
    # scattered path, including the boundary rows
    uu, vv = np.meshgrid(u, v, indexing="ij")
    n2 = nb.surface_normals(s, uu.ravel(), vv.ravel())
    assert np.abs(n2 - n.reshape(-1, 3)).max() <= 1e-12
    # does the surface reach a pole?  (a collapsed boundary row)
    S_edge = nb.surface_points_grid(s, u, np.array([v0, v1]))
    span = np.ptp(S_edge, axis=0).max(axis=-1)
    S_edge_u = nb.surface_points_grid(s, np.array([u0, u1]), v)
    span_u = np.ptp(S_edge_u, axis=1).max(axis=-1)
    return bool((span < 1e-9 * R).any() or (span_u < 1e-9 * R).any())


def test_real_sphere_faces_normals():
    n_pole = 0
    n = 0
    for name in ("repatch_hpdc_analysissitus.stp", "nist_ctc_02_ap242.stp"):
        for face in _analytic_faces(name, GeomAbs_Sphere):
            n_pole += _check_sphere_face(face)
            n += 1
    assert n >= 6
    _record("sphere faces: count with a pole", n_pole)


def test_full_sphere_poles():
    """A full OCC sphere (BRepPrimAPI) converted: both poles are collapsed rows."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeSphere
    from OCP.gp import gp_Ax2, gp_Dir

    sh = BRepPrimAPI_MakeSphere(gp_Ax2(gp_Pnt(1, 2, 3), gp_Dir(0.3, -0.2, 1.0)), 7.5).Shape()
    faces = [f for f in iter_faces(sh) if face_type(f) == GeomAbs_Sphere]
    assert faces
    assert all(_check_sphere_face(f) for f in faces)


def test_real_cone_faces_and_apex():
    """Real cone faces (converted) vs OCP, plus a cone with an apex."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCone

    rng = np.random.default_rng(3)
    faces = _analytic_faces("nist_ctc_02_ap242.stp", GeomAbs_Cone)[:10]
    assert faces
    for face in faces:
        conv = BRepBuilderAPI_NurbsConvert(face, True)
        nf = TopoDS.Face_s(conv.Shape())
        gs = GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(nf))
        s = surface_to_nurbs(gs, nf.Orientation() == TopAbs_REVERSED)
        errs = compare_surface(gs, s, rng, 30, tag="cone faces")
        _assert_errs(errs, "cone face")
    # apex: cone with r1 = 0, axis z, half angle atan(r2/h)
    r2, h = 3.0, 4.0
    sh = BRepPrimAPI_MakeCone(0.0, r2, h).Shape()
    cones = [f for f in iter_faces(sh) if face_type(f) == GeomAbs_Cone]
    assert len(cones) == 1
    conv = BRepBuilderAPI_NurbsConvert(cones[0], True)
    nf = TopoDS.Face_s(conv.Shape())
    gs = GeomConvert.SurfaceToBSplineSurface_s(BRep_Tool.Surface_s(nf))
    s = surface_to_nurbs(gs, nf.Orientation() == TopAbs_REVERSED)
    u0, u1, v0, v1 = s.domain
    u = np.linspace(u0, u1, 33)
    v = np.linspace(v0, v1, 17)
    P = nb.surface_points_grid(s, u, v)
    n = nb.surface_normals_grid(s, u, v)
    assert np.all(np.isfinite(n))
    # exact cone normal: radial component cos(a), axial -sin(a) (outward);
    # generators are u = const, take their azimuth at the non-apex end
    a = np.arctan2(r2, h)
    rho = np.hypot(P[..., 0], P[..., 1])
    apex = rho < 1e-9 * h
    assert apex.any(), "expected the apex on the converted cone"
    far = np.argmax(rho.max(axis=0))
    phi = np.arctan2(P[:, far, 1], P[:, far, 0])
    expect = np.empty_like(n)
    expect[..., 0] = (np.cos(a) * np.cos(phi))[:, None]
    expect[..., 1] = (np.cos(a) * np.sin(phi))[:, None]
    expect[..., 2] = -np.sin(a)
    sgn = np.sign(np.sum(n[~apex] * expect[~apex], axis=-1))
    assert np.all(sgn == sgn[0])  # consistent orientation
    err = np.linalg.norm(n - sgn[0] * expect, axis=-1).max()
    _record("apex cone: normal vs exact (incl. apex)", err)
    assert err <= 1e-9


# ==========================================================================
# synthetic cases
# ==========================================================================


def _random_knots(rng, n, p, clamped, a=0.0, b=1.0, repeat_interior=True):
    m = n + p + 1
    if clamped:
        inner = np.sort(rng.uniform(a, b, n - p - 1))
        if repeat_interior and len(inner) >= 2 and p >= 2:
            inner[1] = inner[0]  # a double interior knot
        k = np.concatenate([[a] * (p + 1), inner, [b] * (p + 1)])
    else:
        k = np.sort(rng.uniform(a - 1.0, b + 1.0, m))
        k[p], k[n] = a, b
        k = np.sort(k)
    assert k.shape == (m,)
    return k


def _random_surface(rng, pu, pv, nu, nv, clamped=True, rational=True, reversed_=False):
    ku = _random_knots(rng, nu, pu, clamped)
    kv = _random_knots(rng, nv, pv, clamped)
    P = rng.normal(size=(nu, nv, 3)) * 10
    w = rng.uniform(0.3, 2.5, size=(nu, nv, 1)) if rational else np.ones((nu, nv, 1))
    return nb.Surface(pu, pv, ku, kv, np.concatenate([P * w, w], axis=-1), reversed_)


def test_find_spans_edge_cases():
    k = np.array([0, 0, 0, 1, 2, 2, 3, 3, 3], float)  # p = 2, n = 6
    t = np.array([-1, 0, 0.5, 1, 1.5, 2, 2.5, 3, 4])
    s = nb.find_spans(k, 2, 6, t)
    assert s.tolist() == [2, 2, 2, 3, 3, 5, 5, 5, 5]
    # unclamped: domain [k[p], k[n]] = [2, 5]
    k = np.arange(9, dtype=float)  # p = 2, n = 6
    s = nb.find_spans(k, 2, 6, np.array([0, 2, 2.5, 4, 5, 7]))
    assert s.tolist() == [2, 2, 2, 4, 5, 5]
    # degree 0
    k = np.array([0, 1, 2, 3], float)
    assert nb.find_spans(k, 0, 3, np.array([0, 0.5, 1, 2.9, 3])).tolist() == [0, 0, 1, 2, 2]
    # end knot of multiplicity > p + 1 (zero-length spans at the end)
    k = np.array([0, 0, 1, 1, 1, 1], float)  # p = 1, n = 4: domain [0, 1]
    assert nb.find_spans(k, 1, 4, np.array([1.0])).tolist() == [1]


@pytest.mark.parametrize("p", [0, 1, 2, 3, 5])
@pytest.mark.parametrize("clamped", [True, False])
def test_basis_vs_scipy(p, clamped):
    from scipy.interpolate import BSpline

    rng = np.random.default_rng(p + 10 * clamped)
    n = p + 6
    k = _random_knots(rng, n, p, clamped, repeat_interior=True)
    t0, t1 = k[p], k[n]
    t = np.concatenate([[t0, t1], rng.uniform(t0, t1, 200)])
    nder = p + 2
    span, ders = nb.basis_derivs(k, p, n, t, nder)
    assert ders.shape == (len(t), nder + 1, p + 1)
    # partition of unity
    assert np.allclose(ders[:, 0].sum(axis=1), 1.0, atol=1e-13)
    # each basis function vs scipy (right-continuous on the closed-open span)
    for j in range(p + 1):
        idx = span - p + j
        for i in np.unique(idx):
            sel = idx == i
            c = np.zeros(n)
            c[i] = 1.0
            spl = BSpline(k, c, p, extrapolate=True)
            tt = t[sel]
            for d in range(min(nder, p) + 1):
                ref = spl(tt, nu=d) if d else spl(tt)
                got = ders[sel, d, j]
                scale = max(1.0, np.abs(ref).max())
                assert np.abs(got - ref).max() <= 1e-10 * scale, (j, i, d)
    # derivatives above the degree vanish
    assert np.all(ders[:, p + 1 :] == 0.0)


@pytest.mark.parametrize("p", [0, 1, 2, 4])
@pytest.mark.parametrize("clamped", [True, False])
@pytest.mark.parametrize("rational", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_curve_vs_occ_synthetic(p, clamped, rational, dim):
    from OCP.Geom import Geom_BSplineCurve as GC
    from OCP.Geom2d import Geom2d_BSplineCurve as GC2
    from OCP.TColgp import TColgp_Array1OfPnt, TColgp_Array1OfPnt2d

    rng = np.random.default_rng(100 * p + 10 * clamped + rational + dim)
    n = p + 5
    k = _random_knots(rng, n, p, clamped)
    X = rng.normal(size=(n, dim)) * 5
    w = rng.uniform(0.4, 2.0, (n, 1)) if rational else np.ones((n, 1))
    c = nb.Curve(p, k, np.concatenate([X * w, w], axis=1))
    if p == 0:
        # OCCT has no degree-0 curves: compare with the piecewise constant
        t = np.linspace(*c.domain, 101)
        got = nb.curve_derivs(c, t, 2)
        span = nb.find_spans(k, 0, n, t)
        assert np.allclose(got[0], X[span], rtol=0, atol=1e-14)
        assert np.all(got[1:] == 0)
        return
    vals, mults = np.unique(k, return_counts=True)
    K = TColStd_Array1OfReal(1, len(vals))
    M = TColStd_Array1OfInteger(1, len(vals))
    for i, (a, m) in enumerate(zip(vals, mults)):
        K.SetValue(i + 1, float(a))
        M.SetValue(i + 1, int(m))
    W = TColStd_Array1OfReal(1, n)
    if dim == 3:
        P = TColgp_Array1OfPnt(1, n)
        for i in range(n):
            P.SetValue(i + 1, gp_Pnt(*map(float, X[i])))
    else:
        P = TColgp_Array1OfPnt2d(1, n)
        for i in range(n):
            P.SetValue(i + 1, gp_Pnt2d(*map(float, X[i])))
    for i in range(n):
        W.SetValue(i + 1, float(w[i, 0]))
    gc = (GC if dim == 3 else GC2)(P, W, K, M, p)
    t0, t1 = c.domain
    t = np.concatenate([[t0, t1], rng.uniform(t0, t1, 100)])
    ref = occ_curve_d2(gc, t, dim)
    got = nb.curve_derivs(c, t, 2)
    assert got.shape == (3, len(t), dim)
    R = _pole_radius(c.Pw)
    for d in range(3):
        err = rel_err(got[d], ref[d], R / (t1 - t0) ** d)
        _record(f"synthetic curves: C^({d})", err)
        assert err <= TOL, (d, err)
    # clipping outside the domain
    out = nb.curve_derivs(c, np.array([t0 - 5, t1 + 5]), 0)[0]
    assert np.allclose(out, got[0][:2], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "pu,pv,clamped,rational",
    [
        (1, 1, True, False),
        (1, 3, False, True),
        (2, 2, True, True),
        (3, 2, False, False),
        (3, 3, False, True),
        (5, 4, True, True),
    ],
)
def test_surface_vs_occ_synthetic(pu, pv, clamped, rational):
    rng = np.random.default_rng(pu * 7 + pv * 3 + clamped + 2 * rational)
    s = _random_surface(rng, pu, pv, pu + 4, pv + 5, clamped, rational)
    gs = nurbs_to_occ(s)
    errs = compare_surface(gs, s, rng, 200, tag="synthetic surfaces")
    _assert_errs(errs, "synthetic")


def test_grid_scattered_chunking_agree():
    rng = np.random.default_rng(5)
    for clamped, rational, (pu, pv) in [(True, True, (3, 2)), (False, True, (2, 3)), (False, False, (1, 1))]:
        s = _random_surface(rng, pu, pv, 9, 8, clamped, rational)
        u0, u1, v0, v1 = s.domain
        u = np.concatenate([[u0, u1], rng.uniform(u0, u1, 37)])
        v = np.concatenate([[v0, v1], rng.uniform(v0, v1, 23)])
        G = nb.surface_derivs_grid(s, u, v, 3)
        assert G.shape == (4, 4, len(u), len(v), 3)
        uu, vv = np.meshgrid(u, v, indexing="ij")
        S1 = nb.surface_derivs(s, uu.ravel(), vv.ravel(), 3)
        S2 = nb.surface_derivs(s, uu.ravel(), vv.ravel(), 3, chunk=7)
        assert S1.shape == (4, 4, uu.size, 3)
        scale = np.abs(S1).max(axis=(2, 3), keepdims=True) + 1e-300
        assert (np.abs(G.reshape(S1.shape) - S1) / scale).max() <= 1e-12
        assert np.array_equal(S1, S2)
        for dim, mixed in ((2, False), (3, False), (2, True)):  # fewer coordinates, no mixed: the same bits
            Gp = nb.surface_derivs_grid(s, u, v, 3, dim=dim, mixed=mixed)
            assert Gp.shape == (4, 4, len(u), len(v), dim)
            for k in range(4):
                for l in range(4):
                    if mixed or not (k and l):
                        assert np.array_equal(Gp[k, l].view(np.uint64), G[k, l, ..., :dim].view(np.uint64)), (k, l)
                    else:
                        assert np.isnan(Gp[k, l]).all()
        ng = nb.surface_normals_grid(s, u, v)
        ns = nb.surface_normals(s, uu.ravel(), vv.ravel(), chunk=11)
        assert np.abs(ng.reshape(-1, 3) - ns).max() <= 1e-12
        pts = nb.surface_points(s, uu.ravel(), vv.ravel())
        assert np.abs(pts - nb.surface_points_grid(s, u, v).reshape(-1, 3)).max() <= 1e-12 * np.abs(pts).max()


def test_reversed_flips_normal_and_clipping():
    rng = np.random.default_rng(9)
    s = _random_surface(rng, 3, 3, 6, 6, False, True)
    r = nb.Surface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.Pw, reversed=True)
    u = rng.uniform(*s.domain[:2], 50)
    v = rng.uniform(*s.domain[2:], 50)
    assert np.array_equal(nb.surface_normals(s, u, v), -nb.surface_normals(r, u, v))
    u0, u1, v0, v1 = s.domain
    a = nb.surface_points(s, np.array([u0 - 1, u1 + 1]), np.array([v0 - 1, v1 + 1]))
    b = nb.surface_points(s, np.array([u0, u1]), np.array([v0, v1]))
    assert np.array_equal(a, b)
    assert s.domain == (s.knots_u[3], s.knots_u[6], s.knots_v[3], s.knots_v[6])


def test_degree0_and_degree1_surfaces():
    # degree (0, 1): piecewise constant in u, linear in v
    ku = np.array([0.0, 0.5, 1.0])
    kv = np.array([0.0, 0.0, 1.0, 1.0])
    X = np.array([[[0, 0, 0], [0, 1, 0]], [[1, 0, 1], [1, 1, 1]]], float)
    s = nb.Surface(0, 1, ku, kv, np.concatenate([X, np.ones((2, 2, 1))], axis=-1))
    u = np.array([0.2, 0.7, 1.0])
    v = np.array([0.25, 0.5, 1.0])
    SKL = nb.surface_derivs(s, u, v, 2)
    assert np.allclose(SKL[0, 0], [[0, 0.25, 0], [1, 0.5, 1], [1, 1, 1]])
    assert np.all(SKL[1:] == 0)  # d/du of a degree-0 direction
    assert np.allclose(SKL[0, 1], [[0, 1, 0]] * 3)
    assert np.all(SKL[0, 2] == 0)
    # bilinear, rational-weighted plane: normal is constant
    kk = np.array([0.0, 0.0, 1.0, 1.0])
    X = np.array([[[0, 0, 0], [0, 2, 0]], [[3, 0, 0], [3, 2, 0]]], float)
    w = np.array([[[1.0], [2.0]], [[0.5], [1.5]]])
    s = nb.Surface(1, 1, kk, kk, np.concatenate([X * w, w], axis=-1))
    g = np.linspace(0, 1, 9)
    n = nb.surface_normals_grid(s, g, g)
    assert np.allclose(n, [0, 0, 1], atol=1e-14)


def _fan_surface(rational=True):
    """Biquadratic patch whose v = v0 row of poles collapses to one point."""
    rng = np.random.default_rng(21)
    nu, nv = 5, 4
    X = np.zeros((nu, nv, 3))
    for i in range(nu):
        ang = 0.35 * i
        for j in range(nv):
            r = 2.0 * j
            X[i, j] = (r * np.cos(ang), r * np.sin(ang), 0.3 * r * r + 0.2 * i * j)
    X[:, 0] = (0.5, -0.25, 1.0)  # collapsed row (apex)
    w = rng.uniform(0.5, 1.5, (nu, nv, 1)) if rational else np.ones((nu, nv, 1))
    ku = np.array([0, 0, 0, 0.4, 0.7, 1, 1, 1.0])
    kv = np.array([0, 0, 0, 0.6, 1, 1, 1.0])  # clamped at v0: row 0 is S(u, v0)
    return nb.Surface(2, 2, ku, kv, np.concatenate([X * w, w], axis=-1))


@pytest.mark.parametrize("rational", [False, True])
def test_collapsed_row_limit_normal(rational):
    s = _fan_surface(rational)
    u0, u1, v0, v1 = s.domain
    u = np.linspace(u0, u1, 25)
    n_pole = nb.surface_normals(s, u, np.full_like(u, v0))
    assert np.all(np.isfinite(n_pole))
    assert np.allclose(np.linalg.norm(n_pole, axis=1), 1.0)
    # limit check: the plain cross product a little inside converges to it
    for h, tol in ((1e-4, 2e-3), (1e-6, 2e-5)):
        SKL = nb.surface_derivs(s, u, np.full_like(u, v0 + h * (v1 - v0)), 1)
        N = np.cross(SKL[1, 0], SKL[0, 1])
        N /= np.linalg.norm(N, axis=1, keepdims=True)
        assert np.abs(N - n_pole).max() <= tol
    # exact limit (rational arithmetic, 1e-12 inside) and OCCT extrapolated
    lim = _exact_limit_normal(s, u, np.full_like(u, v0))
    err = np.linalg.norm(n_pole - lim, axis=1).max()
    _record("collapsed row (synthetic): normal vs exact limit", err)
    assert err <= TOL
    gs = nurbs_to_occ(s)
    occ_lim = _extrapolated_occ_normal(gs, s, u, np.full_like(u, v0))
    assert np.linalg.norm(n_pole - occ_lim, axis=1).max() <= OCC_SING_TOL
    # grid path agrees, reversed flips
    ng = nb.surface_normals_grid(s, u, np.array([v0, 0.5 * (v0 + v1), v1]))
    assert np.abs(ng[:, 0] - n_pole).max() <= 1e-12
    r = nb.Surface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.Pw, reversed=True)
    assert np.array_equal(nb.surface_normals(r, u, np.full_like(u, v0)), -n_pole)


def test_collapsed_column_and_degenerate_patch():
    # transpose the fan: the u = u0 column collapses (Sv vanishes there)
    s = _fan_surface(True)
    t = nb.Surface(s.degree_v, s.degree_u, s.knots_v, s.knots_u, np.swapaxes(s.Pw, 0, 1))
    u0, u1, v0, v1 = t.domain
    v = np.linspace(v0, v1, 19)
    n_t = nb.surface_normals(t, np.full_like(v, u0), v)
    n_s = nb.surface_normals(s, v, np.full_like(v, s.domain[2]))
    # swapping u and v flips Su x Sv
    assert np.abs(n_t + n_s).max() <= 1e-12
    # collapsed row at the END of the domain (step goes backwards)
    f = nb.Surface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, s.Pw[:, ::-1])
    uu = np.linspace(*f.domain[:2], 11)
    ne = nb.surface_normals(f, uu, np.full_like(uu, f.domain[3]))
    SKL = nb.surface_derivs(f, uu, np.full_like(uu, f.domain[3] - 1e-6), 1)
    N = np.cross(SKL[1, 0], SKL[0, 1])
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    assert np.abs(N - ne).max() <= 1e-4
    # fully collapsed patch (all poles equal): never NaN
    Pw = np.ones((3, 3, 4))
    z = nb.Surface(2, 2, np.r_[0, 0, 0, 1, 1, 1.0], np.r_[0, 0, 0, 1, 1, 1.0], Pw)
    nz = nb.surface_normals_grid(z, np.linspace(0, 1, 4), np.linspace(0, 1, 4))
    assert np.all(np.isfinite(nz))
    assert np.allclose(np.linalg.norm(nz, axis=-1), 1.0)


def test_rational_quotient_rule_matches_formula():
    """Independent check of the surface quotient rule on a random patch via
    the homogeneous product rule: A = w*S  =>  A^(k,l) = sum C w^(i,j) S^(k-i,l-j)."""
    rng = np.random.default_rng(1)
    s = _random_surface(rng, 3, 2, 6, 5, False, True)
    u = rng.uniform(*s.domain[:2], 40)
    v = rng.uniform(*s.domain[2:], 40)
    SKL = nb.surface_derivs(s, u, v, 3)
    # homogeneous derivatives from the same kernel on Pw with w := 1 in 4th
    H = nb.Surface(3, 2, s.knots_u, s.knots_v, np.concatenate([s.Pw, np.ones(s.Pw.shape[:2] + (1,))], -1)[..., [0, 1, 2, 4]])
    W = nb.Surface(3, 2, s.knots_u, s.knots_v, np.concatenate([np.repeat(s.Pw[..., 3:], 3, -1), np.ones(s.Pw.shape[:2] + (1,))], -1))
    A = nb.surface_derivs(H, u, v, 3)
    w = nb.surface_derivs(W, u, v, 3)[..., :1]
    for k in range(4):
        for l in range(4):
            acc = np.zeros_like(A[0, 0])
            mag = np.zeros_like(A[0, 0])
            for i in range(k + 1):
                for j in range(l + 1):
                    term = comb(k, i) * comb(l, j) * w[i, j] * SKL[k - i, l - j]
                    acc += term
                    mag += np.abs(term)
            # relative to the size of the terms (A may be exactly 0)
            assert np.all(np.abs(acc - A[k, l]) <= 1e-12 * mag.max())


def test_compiled_unit_normals_are_the_numpy_steps(read_model):
    """``nurbs_kernels.unit_normals`` replaced np.cross, ``_singular_mask``
    and the masked unit division in every normal the compiler makes; its
    bits must be theirs (the build caches and packs stayed the same bytes).
    On the sample models' patches at grid points and their singular corners,
    plus hand-made zero, tiny and non-finite derivatives."""
    from nmcompile import nurbs_kernels as kn
    from nmcompile.model import patch_surface

    geo = read_model("wheel_rim.step").groups["patches"]
    rng = np.random.default_rng(7)
    checked = singular = 0
    for i in range(len(geo["degree_u"])):
        s = patch_surface(geo, i)
        u0, u1, v0, v1 = s.domain
        u = np.concatenate([[u0, u1], rng.uniform(u0, u1, 30)])
        v = np.concatenate([[v0, v1], rng.uniform(v0, v1, 30)])
        SKL = nb.surface_derivs_grid(s, u, v, 1)
        Su, Sv = SKL[1, 0].reshape(-1, 3), SKL[0, 1].reshape(-1, 3)
        if i == 0:  # zero, tiny, infinite and NaN rows
            Su[:4] = [[0, 0, 0], [1e-300, 0, 0], [np.inf, 0, 0], [np.nan, 1, 0]]
            Sv[:4] = [[0, 1, 0], [0, 1e-300, 0], [0, 1, 0], [0, 1, 0]]
        with np.errstate(invalid="ignore"):  # the non-finite rows
            N = np.cross(Su, Sv)
            want_sing = nb._singular_mask(s, Su, Sv, N)
            nn = np.sqrt(np.einsum("ij,ij->i", N, N))
            want = np.zeros_like(N)
            ok = nn > 0
            want[ok] = N[ok] / nn[ok][:, None]
        du, dv = u1 - u0, v1 - v0
        got, got_sing = kn.unit_normals(Su, Sv, du * du, dv * dv, (du * dv) ** 2, (s.scale() * nb.SINGULAR_TOL) ** 2)
        assert np.array_equal(got_sing, want_sing), f"patch {i}: singular rows differ"
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), f"patch {i}: normals differ in bits"
        checked += len(Su)
        singular += int(want_sing.sum())
    assert checked > 200_000 and singular > 0, (checked, singular)


def test_grids_in_one_call_are_the_grids_one_by_one(read_model):
    """``surface_derivs_grids`` and ``surface_normals_grids`` (the stretch
    stage's 20 grids per patch in one compiled call) give, grid by grid, the
    bits of one ``surface_derivs_grid`` / ``surface_normals_grid`` call per
    grid: on every patch of the wheel rim (rational arcs and tori) and the
    car body (bicubic), with grids of one point, lines, the domain's edges
    and parameters outside it (clipped); with 2 coordinates or without the
    mixed derivative, the same bits for what is computed."""
    from nmcompile import nurbs_kernels as kn
    from nmcompile.model import patch_surface

    rng = np.random.default_rng(11)
    checked = 0
    for name in ("wheel_rim.step", "car_body.step"):
        geo = read_model(name).groups["patches"]
        for i in range(len(geo["degree_u"])):
            s = patch_surface(geo, i)
            u0, u1, v0, v1 = s.domain
            grids = [(np.linspace(u0, u1, 17), np.linspace(v0, v1, 5)), ([0.5 * (u0 + u1)], [v1]),
                     (rng.uniform(u0 - 0.1 * (u1 - u0), u1, 7), np.sort(rng.uniform(v0, v1, 9))),
                     (np.array([u0, u1]), np.linspace(v0, v1, 3))]
            want = [nb.surface_normals_grid(s, u, v) for u, v in grids]
            got = nb.surface_normals_grids(s, grids)
            for g, w in zip(got, want):
                assert g.shape == w.shape and np.array_equal(g.view(np.uint64), w.view(np.uint64)), f"{name} patch {i}"
            us = [np.clip(np.asarray(u, float), u0, u1) for u, _ in grids]
            vs = [np.clip(np.asarray(v, float), v0, v1) for _, v in grids]
            L, refs = s._local_nets
            one = np.concatenate([nb.surface_derivs_grid(s, u, v, 1).reshape(2, 2, -1, 3) for u, v in zip(us, vs)], axis=2)
            for dim, mixed in ((3, True), (3, False), (2, False), (2, True)):
                SKL = kn.surface_derivs_grids(s.knots_u, s.knots_v, s.degree_u, s.degree_v, *s.shape, L, refs,
                                              s._is_rational, np.concatenate(us),
                                              np.cumsum([0] + [len(u) for u in us]), np.concatenate(vs),
                                              np.cumsum([0] + [len(v) for v in vs]), 1, dim, mixed)
                assert SKL.shape == (2, 2, one.shape[2], dim)
                for k, l in ((0, 0), (1, 0), (0, 1)) + (((1, 1),) if mixed else ()):
                    assert np.array_equal(SKL[k, l].view(np.uint64), one[k, l, :, :dim].view(np.uint64)), \
                        f"{name} patch {i}: derivative {k}{l} differs (dim {dim}, mixed {mixed})"
                assert mixed or np.isnan(SKL[1, 1]).all()
            checked += SKL.shape[2]
    assert checked > 100_000, checked


def test_many_patches_in_one_call_are_the_patches_one_by_one(read_model):
    """``csr_derivs_grids``, ``csr_points``, ``csr_derivs``, ``csr_normals`` and ``csr_normals_grids``
    (the pack stage's cones and UV grids of every patch, the previewer's lookup constants, in one
    compiled call) give, patch by patch, the bits of the one-surface calls, on every patch of the wheel rim (rational arcs and tori), the car body (bicubic) and the
    filleted part (singular corners: their limit normals), reversed faces included, on grids of one point, lines,
    the domain's edges and parameters outside it, and on patches given out of order or twice."""
    from nmcompile.model import Patches

    rng = np.random.default_rng(11)
    singular = scattered_singular = 0
    for name in ("wheel_rim.step", "car_body.step", "filleted_part.step"):
        geo = Patches.of(read_model(name).groups["patches"])
        k = geo.kernel_arrays()
        P = geo.n_patches
        which = np.concatenate([rng.permutation(P), [0, 0, P - 1], np.arange(P)])  # then every patch's corners
        us, vs, pts = [], [], []
        for g, i in enumerate(which.tolist()):
            u0, u1, v0, v1 = geo.surface(i).domain
            n_u, n_v = (1, 1) if g % 7 == 0 else (int(rng.integers(1, 6)), int(rng.integers(1, 6)))
            u = np.sort(rng.uniform(u0 - 0.1 * (u1 - u0), u1, n_u))
            v = np.sort(rng.uniform(v0, v1 + 0.1 * (v1 - v0), n_v))
            if g % 5 == 0 or g >= P + 3:
                u, v = np.array([u0, u1]), np.array([v0, v1])  # the corners: poles, apexes
            us.append(u)
            vs.append(v)
            if g >= P + 3:  # the corners again, scattered: the limit normals of csr_normals
                pts.append(np.array([[u0, v0], [u1, v0], [u0, v1], [u1, v1]]))
            else:
                pts.append(rng.uniform([u0, v0], [u1, v1], (int(rng.integers(0, 4)), 2)))
        uoff = np.concatenate([[0], np.cumsum([len(u) for u in us])])
        voff = np.concatenate([[0], np.cumsum([len(v) for v in vs])])
        poff = np.concatenate([[0], np.cumsum([len(p) for p in pts])])
        D, scale = nb.csr_derivs_grids(k, which, np.concatenate(us), uoff, np.concatenate(vs), voff, 1)
        N = nb.csr_normals_grids(k, which, np.concatenate(us), uoff, np.concatenate(vs), voff, geo.surface)
        flat = np.concatenate(pts)
        X = nb.csr_points(k, which, flat[:, 0], flat[:, 1], poff)
        DX, sc = nb.csr_derivs(k, which, flat[:, 0], flat[:, 1], poff, 2)
        NX = nb.csr_normals(k, which, flat[:, 0], flat[:, 1], poff, geo.surface)
        at = 0
        for g, i in enumerate(which.tolist()):
            s = geo.surface(i)
            rows = slice(at, at + len(us[g]) * len(vs[g]))
            want = nb.surface_derivs_grid(s, us[g], vs[g], 1).reshape(2, 2, -1, 3)
            for kl in ((0, 0), (1, 0), (0, 1)):
                assert np.array_equal(D[kl][rows].view(np.uint64), want[kl].view(np.uint64)), (name, i, kl)
            assert scale[g] == s.scale()
            Ng = nb.surface_normals_grid(s, us[g], vs[g]).reshape(-1, 3)
            assert np.array_equal(N[rows].view(np.uint64), Ng.view(np.uint64)), (name, i, "normals")
            p = pts[g]
            got = X[poff[g]:poff[g + 1]]
            assert np.array_equal(got.view(np.uint64), nb.surface_points(s, p[:, 0], p[:, 1]).view(np.uint64))
            one = one_d = nb.surface_derivs(s, p[:, 0], p[:, 1], 2)
            assert np.array_equal(DX[:, :, poff[g]:poff[g + 1]].view(np.uint64), one.view(np.uint64)), (name, i)
            assert sc[g] == s.scale()
            one = nb.surface_normals(s, p[:, 0], p[:, 1])
            assert np.array_equal(NX[poff[g]:poff[g + 1]].view(np.uint64), one.view(np.uint64)), (name, i)
            singular += int(nb._singular_mask(s, want[1, 0], want[0, 1], np.cross(want[1, 0], want[0, 1])).sum())
            scattered_singular += int(nb._singular_mask(s, one_d[1, 0], one_d[0, 1], np.cross(one_d[1, 0], one_d[0, 1])).sum())
            at = rows.stop
    assert singular > 0 and scattered_singular > 0  # the limit-normal paths were taken


def test_linspaces_are_numpys_linspace_row_by_row():
    """``nurbs.linspaces`` has the bits of ``np.linspace`` on every row, also beside a row of zero
    width (numpy's own array form then takes its zero-step path for every row)."""
    rng = np.random.default_rng(5)
    a = np.concatenate([rng.uniform(-10, 10, 50), [0.0, 1e-300, 3.0]])
    b = np.concatenate([a[:50] + rng.uniform(0, 5, 50) * 10.0 ** rng.integers(-12, 3, 50), [0.0, 2e-300, 3.0]])
    for n in (1, 2, 3, 17, 33):
        got = nb.linspaces(a, b, n)
        want = np.array([np.linspace(x, y, n) for x, y in zip(a, b)])
        assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), n
