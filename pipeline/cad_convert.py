"""One face to B-spline arrays without ``BRepBuilderAPI_NurbsConvert``.

``fast_face(face, topo)`` converts the face's surface with
``GeomConvert.SurfaceToBSplineSurface`` (analytic surfaces trimmed to the
face's UV bounds; B-spline surfaces kept), each edge's 3D curve with
``GeomConvert.CurveToBSplineCurve`` on the trimmed curve, and maps every
pcurve into the new parameters in closed form:

- OCCT converts conics (circles, ellipses; the angular directions of
  cylinders, cones, spheres, tori, revolutions) into rational quadratic arcs
  whose knots are the angles and whose parameter inside a span [a, b] obeys
  tan((theta - (a + b) / 2) / 2) = (2 lam - 1) tan((b - a) / 4),
  lam = (t - a) / (b - a) (the tangent-half-angle map, ``_Trig``); every
  other conversion used here keeps the parameter.
- A pcurve is then the composition R^-1(P(h(t))) of the surface's map R,
  the old pcurve P and the edge's map h. Where that is a B-spline in closed
  form it is built exactly: iso lines (constants), lines and 2D conics in an
  unchanged parametrisation, and a line of slope +-1 along an angular
  direction of the surface under a conic edge (piecewise Moebius: a rational
  B-spline of degree 1). Degenerate edges (a point in 3D) take the straight
  UV segment. Anything else is fitted (banded least squares, numpy) to a quarter
  of the edge tolerance in 3D.
- OCCT may convert a periodic surface into another period than the face's
  UV box (angles from 5.579 for a box from -0.704): the map then adds the
  whole periods (``_Trig.shift``, ``_period_shift``), so the face's pcurves
  still map in closed form (laptop case: 101 faces went to NurbsConvert
  before; read 5.80 -> 5.47 s, 267 -> 208 edges whose tolerance had to be
  raised).
- A surface or curve whose conversion does not follow the expected map
  (checked at a few points against OCCT's own evaluation) raises
  ``NotExact``: the caller converts that face with NurbsConvert as before.

Nothing is committed to the topology until the whole face has converted.
Part of the read stage: imports OCP (lazily).
"""

from __future__ import annotations

import numpy as np

from .nurbs import Curve, Surface, basis_derivs, curve_points, surface_points

__all__ = ["NotExact", "fast_face", "surface_arrays", "curve_arrays"]

_VERIFY = (0.173, 0.5, 0.811)  # fractions of a domain where conversions are checked against OCCT


class NotExact(Exception):
    """The face needs OCCT's NurbsConvert."""


# --------------------------------------------------------------------------
# Parameter maps


class _Trig:
    """OCCT's conic parametrisation: new parameter t <-> angle, spans at ``breaks``.

    ``shift``: a whole number of periods between the angles of the face (its
    pcurves) and those of the converted surface, which OCCT may normalize into
    another period (laptop case: 101 faces whose UV box starts below 0); the
    surface is periodic there, so the angle th of the face is th + shift of it.
    ``b_face``: the span joins in the face's angles."""

    def __init__(self, knots, shift: float = 0.0):
        b = np.unique(knots)
        self.b = b
        self.key = tuple(b.tolist())
        self.shift = float(shift)
        self.b_face = b - self.shift if self.shift else b

    def _span(self, x):
        b = self.b
        k = np.clip(np.searchsorted(b, x, side="right") - 1, 0, len(b) - 2)
        a, c = b[k], b[k + 1]
        return a, c, np.tan((c - a) / 4.0)

    def to_old(self, t):
        t = np.asarray(t, dtype=np.float64)
        a, c, q = self._span(t)
        lam = (t - a) / (c - a)
        th = 0.5 * (a + c) + 2.0 * np.arctan((2.0 * lam - 1.0) * q)
        return th - self.shift if self.shift else th

    def to_new(self, th):
        th = np.asarray(th, dtype=np.float64)
        if self.shift:
            th = th + self.shift
        eps = 1e-9 * (1.0 + abs(self.b[-1] - self.b[0]))
        if th.size and (th.min() < self.b[0] - eps or th.max() > self.b[-1] + eps):
            # a pcurve in another period of a periodic surface than the face's UV box
            raise NotExact("pcurve outside the converted surface's angular range")
        a, c, q = self._span(th)
        lam = 0.5 * (np.tan(0.5 * (th - 0.5 * (a + c))) / q + 1.0)
        return a + lam * (c - a)


def _old(m, x):
    return x if m is None else m.to_old(x)


def _new(m, x):
    return x if m is None else m.to_new(x)


# --------------------------------------------------------------------------
# OCCT objects to arrays


def surface_arrays(bs):
    """(deg_u, deg_v, knots_u, knots_v, homogeneous poles (nu, nv, 4), rational) of a Geom_BSplineSurface."""
    if bs.IsUPeriodic() or bs.IsVPeriodic():
        bs = bs.Copy()  # OCP returns the most derived type: a Geom_BSplineSurface
        if bs.IsUPeriodic():
            bs.SetUNotPeriodic()
        if bs.IsVPeriodic():
            bs.SetVNotPeriodic()
    nu, nv = bs.NbUPoles(), bs.NbVPoles()
    poles = bs.Poles()
    rational = bs.IsURational() or bs.IsVRational()
    xyz = np.array([[poles.Value(i, j).Coord() for j in range(1, nv + 1)] for i in range(1, nu + 1)],
                   dtype=np.float64).reshape(nu, nv, 3)
    if rational:
        weights = bs.Weights()
        w = np.array([[weights.Value(i, j) for j in range(1, nv + 1)] for i in range(1, nu + 1)],
                     dtype=np.float64).reshape(nu, nv, 1)
    else:
        w = np.ones((nu, nv, 1))
    pw = np.concatenate([xyz * w, w], axis=2)
    ku, kv = bs.UKnotSequence(), bs.VKnotSequence()
    knots_u = np.array([ku.Value(i) for i in range(ku.Lower(), ku.Upper() + 1)])
    knots_v = np.array([kv.Value(i) for i in range(kv.Lower(), kv.Upper() + 1)])
    return bs.UDegree(), bs.VDegree(), knots_u, knots_v, pw, rational


def curve_arrays(bs, dim: int):
    """(degree, full knot vector, homogeneous poles (n, dim + 1)) of an OCCT
    B-spline curve in 3D or 2D, made non-periodic first."""
    if bs.IsPeriodic():
        bs = bs.Copy()
        bs.SetNotPeriodic()
    n = bs.NbPoles()
    poles, rational = bs.Poles(), bs.IsRational()
    xy = np.array([poles.Value(i).Coord() for i in range(1, n + 1)], dtype=np.float64).reshape(n, dim)
    if rational:
        weights = bs.Weights()
        w = np.array([weights.Value(i) for i in range(1, n + 1)], dtype=np.float64).reshape(n, 1)
    else:
        w = np.ones((n, 1))
    ks = bs.KnotSequence()
    return bs.Degree(), np.array([ks.Value(i) for i in range(ks.Lower(), ks.Upper() + 1)]), np.concatenate([xy * w, w], 1)


# --------------------------------------------------------------------------
# Surfaces


_TRIG_DIRS = {"Geom_Plane": ("", ""), "Geom_CylindricalSurface": ("T", ""), "Geom_ConicalSurface": ("T", ""),
              "Geom_SphericalSurface": ("T", "T"), "Geom_ToroidalSurface": ("T", "T"),
              "Geom_SurfaceOfRevolution": ("T", "B"), "Geom_SurfaceOfLinearExtrusion": ("B", ""),
              "Geom_BSplineSurface": ("", ""), "Geom_BezierSurface": ("", "")}
_CONIC = ("Geom_Circle", "Geom_Ellipse")
_SAME = ("Geom_BSplineCurve", "Geom_BezierCurve", "Geom_Line")


def _basis_kind(curve) -> str:
    name = type(curve).__name__
    if name == "Geom_TrimmedCurve":
        return _basis_kind(curve.BasisCurve())
    if name in _CONIC:
        return "T"
    if name in _SAME:
        return ""
    raise NotExact(f"basis curve {name}")


def _surface(face):
    """(Geom_BSplineSurface, (map_u, map_v), old surface, uv bounds)."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepTools import BRepTools
    from OCP.Geom import Geom_RectangularTrimmedSurface
    from OCP.GeomConvert import GeomConvert

    surf = BRep_Tool.Surface_s(face)
    name = type(surf).__name__
    if name not in _TRIG_DIRS:
        raise NotExact(f"surface {name}")
    umin, umax, vmin, vmax = BRepTools.UVBounds_s(face)
    if not all(np.isfinite((umin, umax, vmin, vmax))) or umax <= umin or vmax <= vmin:
        raise NotExact("UV bounds")
    if name == "Geom_BSplineSurface":
        return surf, (None, None), surf, (umin, umax, vmin, vmax)
    dirs = list(_TRIG_DIRS[name])
    if "B" in dirs:
        dirs = [_basis_kind(surf.BasisCurve()) if d == "B" else d for d in dirs]
    if name == "Geom_BezierSurface":
        bs = GeomConvert.SurfaceToBSplineSurface_s(surf)
    else:
        bs = GeomConvert.SurfaceToBSplineSurface_s(Geom_RectangularTrimmedSurface(surf, umin, umax, vmin, vmax))
    ku, kv = bs.UKnotSequence(), bs.VKnotSequence()
    kn = [np.array([k.Value(i) for i in range(k.Lower(), k.Upper() + 1)]) for k in (ku, kv)]
    periods = (surf.UPeriod() if surf.IsUPeriodic() else None, surf.VPeriod() if surf.IsVPeriodic() else None)
    maps = tuple(_Trig(k, _period_shift(k, lo, per)) if d == "T" else None
                 for d, k, lo, per in zip(dirs, kn, (umin, vmin), periods))
    # the maps checked at a few points against OCCT's own evaluation
    u0, u1, v0, v1 = bs.Bounds()
    size = _size_of(bs)
    # (the old parameters of the three fractions per direction in one call each: the check
    # decides only whether the map holds)
    un, vn = [u0 + fu * (u1 - u0) for fu in _VERIFY], [v0 + fv * (v1 - v0) for fv in _VERIFY]
    uo, vo = (x if m is None else m.to_old(x).tolist() for m, x in zip(maps, (un, vn)))
    for i in range(len(_VERIFY)):
        for j in range(len(_VERIFY)):
            if bs.Value(un[i], vn[j]).Distance(surf.Value(uo[i], vo[j])) > 1e-9 * size:
                raise NotExact(f"{name}: parametrisation not as expected")
    return bs, maps, surf, (umin, umax, vmin, vmax)


def _period_shift(knots, face_lo: float, period) -> float:
    """The whole number of periods from the face's first angle to the converted surface's
    first knot (0 unless the surface is periodic there and OCCT normalized the angles)."""
    if not period:
        return 0.0
    k0 = float(np.min(knots))
    n = round((k0 - face_lo) / period)
    if n and abs(face_lo + n * period - k0) <= 1e-9 * (1.0 + abs(k0)):
        return n * period
    return 0.0


def _size_of(g) -> float:
    try:
        n = g.NbUPoles()
        poles = g.Poles()
        xyz = np.array([poles.Value(i, j).Coord() for i in (1, n) for j in (1, g.NbVPoles())])
    except AttributeError:
        n = g.NbPoles()
        poles = g.Poles()
        xyz = np.array([poles.Value(i).Coord() for i in (1, n)])
    return 1.0 + float(np.abs(xyz).max())


# --------------------------------------------------------------------------
# Edges


def edge_curve(edge):
    """(degree, knots, pw, map, range) of an edge's 3D curve converted, or NotExact."""
    from OCP.BRep import BRep_Tool
    from OCP.Geom import Geom_TrimmedCurve
    from OCP.GeomConvert import GeomConvert

    first, last = BRep_Tool.Range_s(edge)
    curve = BRep_Tool.Curve_s(edge, 0.0, 0.0)
    if curve is None:
        raise NotExact("edge without a 3D curve")
    kind = _basis_kind(curve)
    if type(curve).__name__ == "Geom_BSplineCurve":
        bs = curve
    else:
        bs = GeomConvert.CurveToBSplineCurve_s(Geom_TrimmedCurve(curve, first, last))
    deg, knots, pw = curve_arrays(bs, 3)
    h = _Trig(knots[deg:len(knots) - deg]) if kind == "T" else None
    if h is not None and not (abs(h.b[0] - first) <= 1e-12 * (1 + abs(first)) and abs(h.b[-1] - last) <= 1e-12 * (1 + abs(last))):
        raise NotExact("conic conversion range")
    size = 1.0 + float(np.abs(pw[:, :3] / pw[:, 3:]).max())
    for fr in _VERIFY:
        t = first + fr * (last - first)
        if bs.Value(t).Distance(curve.Value(float(_old(h, t)))) > 1e-9 * size:
            raise NotExact("edge curve parametrisation not as expected")
    return deg, knots, pw, h, (first, last)


# --------------------------------------------------------------------------
# Pcurves


def _pcurve_function(c2d, dim=2):
    """(kind, numpy evaluator s -> (N, 2), extra) of an OCCT 2D curve in its own parameter."""
    from OCP.Geom2dConvert import Geom2dConvert

    name = type(c2d).__name__
    if name == "Geom2d_TrimmedCurve":
        return _pcurve_function(c2d.BasisCurve())
    if name == "Geom2d_Line":
        l = c2d.Lin2d()
        p0 = np.array(l.Location().Coord())
        d = np.array(l.Direction().Coord())
        return "line", (lambda s: p0 + np.multiply.outer(np.asarray(s, dtype=np.float64), d)), (p0, d)
    if name in ("Geom2d_Circle", "Geom2d_Ellipse"):
        if name == "Geom2d_Circle":
            g = c2d.Circ2d()
            rx = ry = g.Radius()
        else:
            g = c2d.Elips2d()
            rx, ry = g.MajorRadius(), g.MinorRadius()
        ax = g.Axis()
        c = np.array(ax.Location().Coord())
        X = np.array(ax.XDirection().Coord()) * rx
        Y = np.array(ax.YDirection().Coord()) * ry
        return "conic", (lambda s: c + np.multiply.outer(np.cos(s), X) + np.multiply.outer(np.sin(s), Y)), None
    if name == "Geom2d_BezierCurve":
        c2d = Geom2dConvert.CurveToBSplineCurve_s(c2d)
        name = "Geom2d_BSplineCurve"
    if name == "Geom2d_BSplineCurve":
        deg, knots, pw = curve_arrays(c2d, 2)
        cv = Curve(deg, knots, pw)
        return "bspline", (lambda s: curve_points(cv, s)), (deg, knots, pw)
    raise NotExact(f"pcurve {name}")


def _merge(breaks, extra):
    """``breaks`` with the ``extra`` values that are not within rounding of one of them, sorted."""
    b = np.asarray(breaks, dtype=np.float64)
    eps = 1e-10 * (1.0 + np.abs(b).max())
    add = [x for x in extra if np.abs(b - x).min() > eps]
    return np.unique(np.concatenate([b, add]))


def _line_pcurve(F, first, last):
    a, b = F(np.array([first, last]))
    return 1, np.array([first, first, last, last]), np.array([[*a, 1.0], [*b, 1.0]])


def _moebius_pcurve(F, breaks):
    """Degree-1 rational B-spline through F at ``breaks``, each piece a linear fraction (matched at its middle)."""
    t = np.asarray(breaks)
    mids = 0.5 * (t[:-1] + t[1:])
    vals, vm = F(t), F(mids)
    # the varying coordinate: the one that changes most
    j = int(np.argmax(np.abs(vals[-1] - vals[0]) + np.abs(vm - vals[:-1]).max(0)))
    f0, f1, fm = vals[:-1, j], vals[1:, j], vm[:, j]
    den = fm - f1
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (f0 - fm) / den
    if not (np.isfinite(r).all() and (r > 0).all()):
        raise NotExact("Moebius pcurve")
    w = np.concatenate([[1.0], np.cumprod(r)])
    w /= w.max()
    knots = np.concatenate([[t[0]], t, [t[-1]]])
    pw = np.column_stack([vals * w[:, None], w])
    # check the other coordinate is constant, and the fraction at quarter points
    other = vals[:, 1 - j]
    if np.abs(other - other[0]).max() > 1e-12 * (1.0 + np.abs(other).max()):
        raise NotExact("Moebius pcurve with two varying coordinates")
    q = t[:-1] + 0.25 * (t[1:] - t[:-1])
    lam = 0.25
    approx = (w[:-1] * (1 - lam) * f0 + w[1:] * lam * f1) / (w[:-1] * (1 - lam) + w[1:] * lam)
    if np.abs(approx - F(q)[:, j]).max() > 1e-11 * (1.0 + np.abs(vals[:, j]).max()):
        raise NotExact("Moebius pcurve check")
    return 1, knots, pw


def _crossings(G, k, values, first, last, n=257, iters=50) -> list:
    """Parameters in (first, last) where coordinate k of G crosses one of ``values`` (bisection, vectorized)."""
    t = np.linspace(first, last, n)
    g = G(t)[:, k]
    d = g[:, None] - np.asarray(values)[None, :]
    i, j = np.nonzero(np.sign(d[:-1]) * np.sign(d[1:]) < 0)
    if not len(i):
        return []
    lo, hi, target = t[i], t[i + 1], np.asarray(values)[j]
    slo = np.sign(g[i] - target)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        sm = np.sign(G(mid)[:, k] - target)
        same = sm == slo
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    return (0.5 * (lo + hi)).tolist()


def _lsq_banded(knots, p, n, ts, Y):
    """Least-squares poles (n, 2) of the B-spline (knots, p) through samples Y(ts), the end poles interpolated
    (normal equations, banded: each row has p + 1 consecutive basis functions)."""
    from scipy.linalg import solveh_banded

    span, ders = basis_derivs(knots, p, n, ts, 0)
    idx = span[:, None] - p + np.arange(p + 1)
    N = ders[:, 0, :]
    P = np.zeros((n, 2))
    P[0], P[-1] = Y[0], Y[-1]
    Yr = Y - N * (idx == 0) @ np.ones((p + 1, 1)) * P[0] - N * (idx == n - 1) @ np.ones((p + 1, 1)) * P[-1]
    ab = np.zeros((p + 1, n))
    for i in range(p + 1):
        for j in range(i + 1):
            np.add.at(ab, (i - j, idx[:, j]), N[:, i] * N[:, j])
    rhs = np.zeros((n, 2))
    np.add.at(rhs, idx.ravel(), (N[..., None] * Yr[:, None, :]).reshape(-1, 2))
    P[1:-1] = solveh_banded(ab[:, 1:-1], rhs[1:-1], lower=True)
    return P


def _fit_pcurve(F, first, last, hard, soft, surf: Surface, tol3d: float, degree: int, rounds: int = 8):
    """Least-squares polynomial B-spline (ends interpolated) for F on [first, last], within ``tol3d`` in 3D.

    ``hard``: breakpoints where F may be only continuous (multiplicity ``degree``);
    ``soft``: (value, multiplicity) of its other knots; spans still off after a fit are split."""
    p = degree
    eps = 1e-9 * (last - first)
    kept: list = []  # (value, multiplicity), at least eps apart and from the ends; hard ones first
    for x, mult in [(x, p) for x in np.unique(hard)] + [(x, m) for x, m in soft]:
        if first + eps < x < last - eps and all(abs(x - y) > eps for y, _ in kept):
            kept.append((x, mult))
    interior0 = np.concatenate([np.zeros(0)] + [np.full(m, x) for x, m in kept])
    added = np.zeros(0)
    m = p + 4
    fr = (np.arange(1, m + 1) - 0.5) / m
    fr2 = np.arange(m + 1) / m
    for _ in range(rounds):
        interior = np.sort(np.concatenate([interior0, added]))
        knots = np.concatenate([np.full(p + 1, first), interior, np.full(p + 1, last)])
        n = len(knots) - p - 1
        kn = np.unique(knots)
        ts = np.concatenate([[first], (kn[:-1, None] + np.diff(kn)[:, None] * fr).ravel(), [last]])
        P = _lsq_banded(knots, p, n, ts, F(ts))
        # the error, in 3D, at the knots and between the samples
        tc = (kn[:-1, None] + np.diff(kn)[:, None] * fr2).ravel()
        span, ders = basis_derivs(knots, p, n, tc, 0)
        uv = np.einsum("nj,njd->nd", ders[:, 0, :], P[span[:, None] - p + np.arange(p + 1)])
        ex = F(tc)
        err = np.linalg.norm(surface_points(surf, uv[:, 0], uv[:, 1]) - surface_points(surf, ex[:, 0], ex[:, 1]), axis=1)
        bad = err.reshape(len(kn) - 1, m + 1).max(1) > tol3d
        if not bad.any():
            return p, knots, np.column_stack([P, np.ones(n)])
        mids = 0.5 * (kn[:-1] + kn[1:])[bad & (np.diff(kn) > 4 * eps)]
        if not len(mids):
            break
        added = np.concatenate([added, mids])
    raise NotExact(f"pcurve fit did not converge ({err.max():.3g} > {tol3d:.3g} mm, {n} poles, degree {p})")


def _use_pcurve(c2d, first, last, h, maps, surf: Surface, degenerate: bool, tol3d: float):
    """(degree, knots, pw) of the pcurve in the new surface's and edge's parameters."""
    kind, P, extra = _pcurve_function(c2d)
    mu, mv = maps

    def F(t):
        uv = P(_old(h, t))
        return np.column_stack([_new(mu, uv[..., 0]), _new(mv, uv[..., 1])])

    if kind == "line":
        p0, d = extra
        varying = [abs(x) > 1e-15 for x in d]
        if degenerate and sum(varying) <= 1:
            return _line_pcurve(F, first, last)  # a point in 3D: the straight UV segment, any parameter
        if h is None:
            # unchanged, or along a direction the surface keeps (or so nearly that the map is linear there)
            lin = _line_pcurve(F, first, last)
            q = first + np.array(_VERIFY) * (last - first)
            ends = lin[2][:, :2]
            seg = ends[0] + np.multiply.outer((q - first) / (last - first), ends[1] - ends[0])
            if np.abs(seg - F(q)).max() <= 1e-12 * (1.0 + np.abs(ends).max()):
                return lin
        else:
            k = int(np.argmax(np.abs(d)))
            if maps[k] is not None and abs(abs(d[k]) - 1.0) < 1e-9:
                # conic edge along an angular direction: piecewise Moebius
                extra_t = [float(h.to_new(s)) for s in ((maps[k].b_face - p0[k]) / d[k])
                           if h.b[0] < s < h.b[-1]]  # where the edge crosses a surface span join
                try:
                    return _moebius_pcurve(F, _merge(h.b, extra_t))
                except NotExact:
                    pass
    elif kind == "conic" and mu is None and mv is None and h is not None:
        from OCP.Geom2d import Geom2d_TrimmedCurve
        from OCP.Geom2dConvert import Geom2dConvert

        bs = Geom2dConvert.CurveToBSplineCurve_s(Geom2d_TrimmedCurve(c2d, first, last))
        deg, knots, pw = curve_arrays(bs, 2)
        if tuple(np.unique(knots).tolist()) == h.key:
            return deg, knots, pw
    elif kind == "bspline" and mu is None and mv is None and h is None:
        return extra
    # no closed form: fitted, with the edge map's joins and the crossings of the surface's span joins
    # as C0 knots, and the old pcurve's knots kept
    hard = list(h.b) if h is not None else []
    G = lambda t: P(_old(h, t))  # noqa: E731  (old UV)
    for k, mk in enumerate(maps):
        if mk is not None and len(mk.b) > 2:
            hard += _crossings(G, k, mk.b_face[1:-1], first, last)
    soft = []
    degree = 5
    if kind == "bspline":
        d0, k0, _ = extra
        degree = max(3, d0)
        kb, mult = np.unique(k0, return_counts=True)
        soft = list(zip(_new(h, kb).tolist() if h is not None else kb.tolist(),
                        np.minimum(mult + degree - d0, degree).tolist()))
    return _fit_pcurve(F, first, last, hard, soft, surf, tol3d, degree)


# --------------------------------------------------------------------------
# The face


def fast_face(face, topo, finite):
    """(surface arrays, loops of (is_outer, [Use]), domain, tolerance) without NurbsConvert, or NotExact."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepTools import BRepTools
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_REVERSED, TopAbs_WIRE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    from .cad_faces import Use, _chain

    bs, maps, _, _ = _surface(face)
    surface = surface_arrays(bs)
    finite("the surface", surface[2], surface[3], surface[4])
    if surface[5] and not (surface[4][..., 3] > 0).all():
        raise ValueError("the surface has a zero or negative weight")
    surf = Surface(surface[0], surface[1], surface[2], surface[3], surface[4])
    umin, umax, vmin, vmax = BRepTools.UVBounds_s(face)
    dom = (float(_new(maps[0], umin)), float(_new(maps[0], umax)), float(_new(maps[1], vmin)), float(_new(maps[1], vmax)))
    # within the surface's knot span (OCCT's UV box of the pcurves may pass it by rounding or loose boxes)
    ku, kv, (nu, nv) = surface[2], surface[3], surface[4].shape[:2]
    lo_u, hi_u, lo_v, hi_v = ku[surface[0]], ku[nu], kv[surface[1]], kv[nv]
    dom = (min(max(dom[0], lo_u), hi_u), max(min(dom[1], hi_u), lo_u), min(max(dom[2], lo_v), hi_v), max(min(dom[3], hi_v), lo_v))
    if not (dom[1] > dom[0] and dom[3] > dom[2]):
        raise NotExact("UV bounds outside the surface")
    finite("the surface", dom)

    new_edges = {}  # edge index or ("new", k) -> record, committed at the end
    outer = BRepTools.OuterWire_s(face)
    loops = []
    wexp = TopExp_Explorer(face, TopAbs_WIRE)
    while wexp.More():
        wire = wexp.Current()
        uses = []
        eexp = TopExp_Explorer(wire, TopAbs_EDGE)
        while eexp.More():
            e = TopoDS.Edge_s(eexp.Current())
            eexp.Next()
            rec = topo.prepare_edge(e, new_edges)
            first, last = BRep_Tool.Range_s(e, face)
            c2d = BRep_Tool.CurveOnSurface_s(e, face, 0.0, 0.0)
            if c2d is None:
                raise ValueError("an edge has no pcurve on the face")
            h = rec["map"]
            if h == "unknown":
                raise NotExact("edge converted by NurbsConvert")
            if not rec["degenerate"] and (abs(first - rec["range"][0]) > 1e-12 * (1 + abs(first))
                                          or abs(last - rec["range"][1]) > 1e-12 * (1 + abs(last))):
                raise NotExact("pcurve range differs from the edge's")
            if rec["degenerate"]:
                h = None
            tol3d = max(0.25 * rec["tolerance"], 1e-9)
            deg, knots, pw = _use_pcurve(c2d, first, last, h, maps, surf, rec["degenerate"], tol3d)
            finite("a pcurve", knots, pw, (first, last))
            rev = e.Orientation() == TopAbs_REVERSED
            seam = BRep_Tool.IsClosed_s(e, face)
            use = Use(rec, rev, seam, rec["degenerate"], (first, last), deg, knots, pw)
            ends = pw[[0, -1], :2] / pw[[0, -1], 2:]
            use.uv_start, use.uv_end = (ends[1], ends[0]) if rev else (ends[0], ends[1])
            v0, v1 = rec["vertices"]
            use.v_start, use.v_end = (v1, v0) if rev else (v0, v1)
            uses.append(use)
        if uses:
            loops.append((wire.IsSame(outer), uses))
        wexp.Next()
    if not loops:
        raise ValueError("face has no trimming loop")
    tol = BRep_Tool.Tolerance_s(face)
    finite("the face tolerance", tol)
    # commit: edges (and their vertices) enter the topology now, in first-use order
    for _, uses in loops:
        for u in uses:
            u.edge = topo.commit_edge(u.edge)
    loops = [(o, _chain(u)) for o, u in loops]
    loops.sort(key=lambda l: not l[0])
    return surface, loops, dom, tol
