"""Vectorized rational B-spline (NURBS) evaluation.

This is the single numpy evaluator for curves and surfaces used by every stage
and by the previewer.  No OCP import here: the read stage converts OCCT
geometry into :class:`Curve` / :class:`Surface`.

Conventions
-----------
* Homogeneous control points ``Pw`` store ``(w*x, w*y, w*z, w)`` (2D curves:
  ``(w*u, w*v, w)``).  Non-rational geometry has ``w == 1``.
* Knot vectors are full (multiplicities repeated), clamped or unclamped
  (periodic geometry made non-periodic gives unclamped knots).  With ``n``
  poles and degree ``p`` the valid domain is ``[knots[p], knots[n]]``;
  parameters are clipped into it.
* Spans are right-continuous: a parameter equal to an interior knot is
  evaluated on the span to its right (as Piegl & Tiller A2.1 and OCCT do), the
  domain end on the last non-empty span.
* Degree 0 and 1 work (derivatives above the degree are exactly zero).

Accuracy: derivatives are evaluated relative to a local pole (the surface
caches its span-local, translated control nets on first use; treat ``Pw`` as
immutable), so they do not cancel at the scale of the absolute coordinates.
This matters on small patches far from the origin with dense knots, where
it is more accurate than OCCT (checked against exact rational arithmetic in
the tests).

Algorithms: Piegl & Tiller, *The NURBS Book*, A2.1 (spans), A2.3 (basis
functions and derivatives), A3.2/A3.6 (derivatives of the homogeneous
curve/surface) and A4.2/A4.4 (quotient rule for rational derivatives).  Curves are vectorized over
the parameters in numpy; bases and surfaces run in the compiled kernels
of :mod:`nmcompile.nurbs_kernels` (most calls carry a few dozen
points, where numpy's per-call overhead dominated).

Derivative arrays: ``curve_derivs`` returns ``CK[k]`` = d^k C/dt^k with shape
``(nder+1, N, dim)``.  ``surface_derivs`` returns ``SKL[k, l]`` =
d^{k+l} S / du^k dv^l with shape ``(nder+1, nder+1, N, 3)``; unlike A4.4 the
full square is filled (``k + l`` may exceed ``nder``; e.g. ``nder=1`` gives
``Suv`` in ``SKL[1, 1]``), all entries are exact.

Normals and singular points
---------------------------
The normal is ``Su x Sv`` normalized, negated when ``Surface.reversed``.
Where it is (relatively) zero -- a collapsed row/column of poles (sphere
pole, cone apex, degenerate patch edge) or parallel first derivatives -- the
normal is taken from the limit approached from inside the domain, using the
first-order Taylor expansion of the cross product:

    N(u, v + h) = Su x Sv + h (Suv x Sv + Su x Svv) + O(h^2)
    N(u + h, v) = Su x Sv + h (Suu x Sv + Su x Suv) + O(h^2)

A point is singular when ``|Su x Sv| * du * dv <= SINGULAR_TOL * D *
max(|Su| du, |Sv| dv)`` (``du``, ``dv`` the domain lengths, ``D`` the diagonal
of the control-point box), i.e. the normalized distance to the degeneracy is
below ``SINGULAR_TOL`` (1e-8, about sqrt(machine eps), which balances the
cancellation error of the cross product against the truncation of the limit).
At a singular point, if ``Su`` is the vanishing derivative (relative to
``Sv``) the limit direction is ``sign(h) (Suv x Sv + Su x Svv)`` with ``h``
stepping in ``v`` towards the domain centre; if ``Sv`` vanishes,
``sign(h) (Suu x Sv + Su x Suv)`` with ``h`` stepping in ``u``.  This is the
exact limit normal (e.g. the radial direction at a sphere pole).  If that is
still degenerate (higher-order degeneracy), the combined step in ``u`` and
``v`` towards the centre is tried, then the plain normal at points moved
towards the domain centre by 1e-6, 1e-4, 1e-2 and 0.25 of the domain;
finally (a fully collapsed patch) ``+z``.  The result is never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from math import comb

import numpy as np

from nmcompile import nurbs_kernels as kernels

__all__ = [
    "Curve",
    "Surface",
    "SINGULAR_TOL",
    "find_spans",
    "basis_derivs",
    "curve_derivs",
    "curve_points",
    "surface_derivs",
    "surface_derivs_grid",
    "surface_points",
    "surface_points_grid",
    "surface_normals",
    "surface_normals_grid",
    "surface_normals_grids",
    "normals_from_derivs",
]

SINGULAR_TOL = 1e-8


# --------------------------------------------------------------------------
# data classes
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    """B-spline/NURBS curve; ``dim = Pw.shape[1] - 1`` (2 or 3)."""

    degree: int
    knots: np.ndarray  # (n + degree + 1,) float64
    Pw: np.ndarray  # (n, dim + 1) homogeneous

    def __post_init__(self):
        knots = np.ascontiguousarray(self.knots, dtype=np.float64)
        Pw = np.ascontiguousarray(self.Pw, dtype=np.float64)
        object.__setattr__(self, "knots", knots)
        object.__setattr__(self, "Pw", Pw)
        p = int(self.degree)
        object.__setattr__(self, "degree", p)
        if p < 0:
            raise ValueError("degree must be >= 0")
        if Pw.ndim != 2 or Pw.shape[1] < 2:
            raise ValueError(f"Pw must be (n, dim+1), got {Pw.shape}")
        n = Pw.shape[0]
        if knots.shape != (n + p + 1,):
            raise ValueError(f"need {n + p + 1} knots for {n} poles of degree {p}, got {knots.shape}")
        if n < p + 1:
            raise ValueError("need at least degree+1 poles")
        if (knots[1:] < knots[:-1]).any():
            raise ValueError("knots must be non-decreasing")
        if not knots[n] > knots[p]:
            raise ValueError("empty parameter domain")

    @property
    def dim(self) -> int:
        return self.Pw.shape[1] - 1

    @property
    def n_poles(self) -> int:
        return self.Pw.shape[0]

    @property
    def rational(self) -> bool:
        return not np.all(self.Pw[:, -1] == 1.0)

    @property
    def domain(self) -> tuple[float, float]:
        return float(self.knots[self.degree]), float(self.knots[self.n_poles])


@dataclass(frozen=True)
class Surface:
    """Tensor-product B-spline/NURBS surface, ``Pw[i_u, j_v] = (wx, wy, wz, w)``."""

    degree_u: int
    degree_v: int
    knots_u: np.ndarray
    knots_v: np.ndarray
    Pw: np.ndarray  # (nu, nv, 4)
    reversed: bool = False  # face orientation: flips the normal

    def __post_init__(self):
        ku = np.ascontiguousarray(self.knots_u, dtype=np.float64)
        kv = np.ascontiguousarray(self.knots_v, dtype=np.float64)
        Pw = np.ascontiguousarray(self.Pw, dtype=np.float64)
        object.__setattr__(self, "knots_u", ku)
        object.__setattr__(self, "knots_v", kv)
        object.__setattr__(self, "Pw", Pw)
        pu, pv = int(self.degree_u), int(self.degree_v)
        object.__setattr__(self, "degree_u", pu)
        object.__setattr__(self, "degree_v", pv)
        object.__setattr__(self, "reversed", bool(self.reversed))
        if pu < 0 or pv < 0:
            raise ValueError("degrees must be >= 0")
        if Pw.ndim != 3 or Pw.shape[2] != 4:
            raise ValueError(f"Pw must be (nu, nv, 4), got {Pw.shape}")
        nu, nv = Pw.shape[:2]
        if ku.shape != (nu + pu + 1,) or kv.shape != (nv + pv + 1,):
            raise ValueError("knot vector lengths do not match poles and degrees")
        if nu < pu + 1 or nv < pv + 1:
            raise ValueError("need at least degree+1 poles in each direction")
        if (ku[1:] < ku[:-1]).any() or (kv[1:] < kv[:-1]).any():  # np.diff's call cost 8 us
            raise ValueError("knots must be non-decreasing")
        if not (ku[nu] > ku[pu] and kv[nv] > kv[pv]):
            raise ValueError("empty parameter domain")

    @property
    def shape(self) -> tuple[int, int]:
        return self.Pw.shape[0], self.Pw.shape[1]

    @property
    def rational(self) -> bool:
        return not np.all(self.Pw[..., 3] == 1.0)

    @property
    def domain(self) -> tuple[float, float, float, float]:
        nu, nv = self.shape
        return (
            float(self.knots_u[self.degree_u]),
            float(self.knots_u[nu]),
            float(self.knots_v[self.degree_v]),
            float(self.knots_v[nv]),
        )

    @cached_property
    def _local_nets(self):
        """Per span pair (a0, b0) = (span_u - p_u, span_v - p_v): the local
        net Pw[a0:a0+pu+1, b0:b0+pv+1] translated by its first pole (in
        homogeneous form), and that pole.  Shapes ((nu-pu)*(nv-pv),
        (pu+1)*(pv+1), 4) and ((nu-pu)*(nv-pv), 3).  Translating before the
        basis sums keeps derivatives from cancelling at the scale of the
        absolute coordinates; caching it takes the work off every call."""
        pu, pv = self.degree_u, self.degree_v
        nu, nv = self.shape
        a0 = np.arange(nu - pu)
        b0 = np.arange(nv - pv)
        ia = (a0[:, None, None, None] + np.arange(pu + 1)[None, None, :, None])
        ib = (b0[None, :, None, None] + np.arange(pv + 1)[None, None, None, :])
        L = self.Pw[ia, ib]  # (na, nb, pu+1, pv+1, 4)
        L = L.reshape((nu - pu) * (nv - pv), (pu + 1) * (pv + 1), 4)
        ref4 = L[:, 0, :] / L[:, 0, 3:]
        ref4[:, 3] = 0.0
        L = L - L[..., 3:] * ref4[:, None, :]
        return np.ascontiguousarray(L), np.ascontiguousarray(ref4[:, :3])

    @cached_property
    def _is_rational(self) -> bool:
        return self.rational

    def scale(self) -> float:
        """Diagonal of the bounding box of the (Euclidean) control points."""
        return self._scale

    @cached_property
    def _scale(self) -> float:
        w = self.Pw[..., 3:]
        P = (self.Pw[..., :3] / w).reshape(-1, 3)
        d = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
        return d if d > 0 else 1.0


# --------------------------------------------------------------------------
# basis functions
# --------------------------------------------------------------------------


def find_spans(knots, degree, n_poles, t) -> np.ndarray:
    """Vectorized A2.1: span index ``i`` with ``knots[i] <= t < knots[i+1]``.

    ``t`` is clipped into ``[knots[p], knots[n]]``; ``t == knots[n]`` maps to
    the last non-empty span.  Returns int64 array shaped like ``t``.
    """
    knots = np.asarray(knots, dtype=np.float64)
    p, n = int(degree), int(n_poles)
    t = np.asarray(t, dtype=np.float64)
    t0, t1 = knots[p], knots[n]
    inner = knots[p : n + 1]
    # right-continuous span within the domain breakpoints
    s = np.searchsorted(inner, np.clip(t, t0, t1), side="right") - 1
    # at/after the end: last span of non-zero length
    last = int(np.searchsorted(inner, t1, side="left")) - 1
    s = np.minimum(s, last)
    s = np.maximum(s, 0)
    return (s + p).astype(np.int64)


def basis_derivs(knots, degree, n_poles, t, nder):
    """A2.3 at every parameter (compiled: ``nurbs_kernels.span_basis``).

    Returns ``(spans (N,), ders (N, nder+1, degree+1))`` where
    ``ders[:, k, j]`` is the k-th derivative of basis function
    ``N_{span-degree+j, degree}`` at ``t``.  ``t`` is clipped into the domain
    (the span rules of ``find_spans``).
    """
    t = np.ascontiguousarray(np.asarray(t, dtype=np.float64).ravel())
    return kernels.span_basis(np.ascontiguousarray(knots, dtype=np.float64), int(degree), int(n_poles), t, int(nder))


# --------------------------------------------------------------------------
# rational quotient rules
# --------------------------------------------------------------------------


def _rational_curve(Aw: np.ndarray) -> np.ndarray:
    """A4.2 on homogeneous derivatives ``Aw (K, N, dim+1)`` -> ``(K, N, dim)``."""
    K = Aw.shape[0]
    A = Aw[..., :-1]
    w = Aw[..., -1:]
    inv_w0 = 1.0 / w[0]
    CK = np.empty_like(A)
    for k in range(K):
        v = A[k].copy()
        for i in range(1, k + 1):
            v -= comb(k, i) * w[i] * CK[k - i]
        CK[k] = v * inv_w0
    return CK


def _rational_surface(Aw: np.ndarray, rational: bool) -> np.ndarray:
    """A4.4 (full square) on ``Aw (K, K, ..., 4)`` -> ``(K, K, ..., 3)``."""
    if not rational:
        # w == 1 everywhere: its derivatives vanish, nothing to divide
        return np.ascontiguousarray(Aw[..., :3])
    K = Aw.shape[0]
    A = Aw[..., :3]
    w = Aw[..., 3:]
    inv_w0 = 1.0 / w[0, 0]
    SKL = np.empty_like(A)
    for k in range(K):
        for l in range(K):
            v = A[k, l].copy()
            for j in range(1, l + 1):
                v -= comb(l, j) * w[0, j] * SKL[k, l - j]
            for i in range(1, k + 1):
                v -= comb(k, i) * w[i, 0] * SKL[k - i, l]
                for j in range(1, l + 1):
                    v -= (comb(k, i) * comb(l, j)) * w[i, j] * SKL[k - i, l - j]
            SKL[k, l] = v * inv_w0
    return SKL


# --------------------------------------------------------------------------
# curves
# --------------------------------------------------------------------------


def curve_derivs(c: Curve, t, nder: int = 0) -> np.ndarray:
    """Derivatives ``CK[k] = d^k C / dt^k``, shape ``(nder+1, N, dim)``."""
    t = np.asarray(t, dtype=np.float64).ravel()
    p = c.degree
    span, ders = basis_derivs(c.knots, p, c.n_poles, t, nder)
    idx = span[:, None] - p + np.arange(p + 1)[None, :]  # (N, p+1)
    Pw = c.Pw[idx]  # (N, p+1, dim+1)
    # translate by the first local pole (exact algebra, see _local_frame)
    ref = Pw[:, 0, :-1] / Pw[:, 0, -1:]
    Pw[..., :-1] -= Pw[..., -1:] * ref[:, None, :]
    Aw = np.einsum("nkj,njd->knd", ders, Pw)
    CK = _rational_curve(Aw)
    CK[0] += ref
    return CK


def curve_points(c: Curve, t) -> np.ndarray:
    """Points ``(N, dim)``."""
    return curve_derivs(c, t, 0)[0]


# --------------------------------------------------------------------------
# surfaces: scattered parameters
# --------------------------------------------------------------------------


def surface_derivs(s: Surface, u, v, nder: int = 0, chunk: int = 8192) -> np.ndarray:
    """``SKL[k, l] = d^{k+l} S / du^k dv^l`` at scattered ``(u[i], v[i])``.

    Shape ``(nder+1, nder+1, N, 3)``.  ``chunk`` is kept for callers of the
    numpy evaluator; the compiled kernel needs no chunks."""
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    if u.shape != v.shape:
        u, v = np.broadcast_arrays(u, v)
    L, refs = s._local_nets
    nu, nv = s.shape
    return kernels.surface_derivs(s.knots_u, s.knots_v, s.degree_u, s.degree_v, nu, nv, L, refs,
                                  s._is_rational, np.ascontiguousarray(u), np.ascontiguousarray(v), int(nder))


def surface_points(s: Surface, u, v, chunk: int = 8192) -> np.ndarray:
    """Points ``(N, 3)`` at scattered parameters."""
    return surface_derivs(s, u, v, 0, chunk)[0, 0]


# --------------------------------------------------------------------------
# surfaces: tensor-product grid
# --------------------------------------------------------------------------


def surface_derivs_grid(s: Surface, u, v, nder: int = 0, dim: int = 3, mixed: bool = True) -> np.ndarray:
    """Derivatives on the grid ``u (Nu,) x v (Nv,)``.

    Shape ``(nder+1, nder+1, Nu, Nv, dim)``: the first ``dim`` coordinates
    (2: a texture surface's (s, t), whose third is 0); ``mixed=False`` leaves
    the mixed derivatives out (NaN), for callers that need only the pure
    ones.  The basis is computed once per axis, then contracted per grid
    point on its span-local net; each coordinate's bits are the same
    whatever ``dim`` and ``mixed``."""
    u = np.ascontiguousarray(np.asarray(u, dtype=np.float64).ravel())
    v = np.ascontiguousarray(np.asarray(v, dtype=np.float64).ravel())
    L, refs = s._local_nets
    nu, nv = s.shape
    K = nder + 1
    if dim not in (2, 3):
        raise ValueError(f"dim must be 2 or 3, got {dim}")
    SKL = kernels.surface_derivs_grid(s.knots_u, s.knots_v, s.degree_u, s.degree_v, nu, nv, L, refs,
                                      s._is_rational, u, v, int(nder), int(dim), bool(mixed))
    return SKL.reshape(K, K, u.shape[0], v.shape[0], dim)


def surface_points_grid(s: Surface, u, v) -> np.ndarray:
    """Points ``(Nu, Nv, 3)`` on a parameter grid."""
    return surface_derivs_grid(s, u, v, 0)[0, 0]


# --------------------------------------------------------------------------
# normals
# --------------------------------------------------------------------------


def _singular_mask(s: Surface, Su, Sv, N):
    """Points where the normal is (relatively) undefined, see module doc."""
    u0, u1, v0, v1 = s.domain
    du, dv = u1 - u0, v1 - v0
    D = s.scale()
    a2 = np.einsum("ij,ij->i", Su, Su) * (du * du)
    b2 = np.einsum("ij,ij->i", Sv, Sv) * (dv * dv)
    nn2 = np.einsum("ij,ij->i", N, N) * (du * dv) ** 2
    ref2 = (D * SINGULAR_TOL) ** 2 * np.maximum(a2, b2)
    return ~(nn2 > ref2) | ~np.isfinite(nn2)


def _limit_normals(s: Surface, u, v) -> np.ndarray:
    """Un-oriented unit normals at singular points, from the limit (see doc)."""
    u0, u1, v0, v1 = s.domain
    du, dv = u1 - u0, v1 - v0
    D = s.scale()
    M = u.shape[0]
    SKL = surface_derivs(s, u, v, 2)
    Su, Sv = SKL[1, 0], SKL[0, 1]
    Suu, Suv, Svv = SKL[2, 0], SKL[1, 1], SKL[0, 2]
    # step direction towards the domain centre (+1 at the exact centre)
    hu = np.where(u <= 0.5 * (u0 + u1), 1.0, -1.0)
    hv = np.where(v <= 0.5 * (v0 + v1), 1.0, -1.0)
    dN_du = np.cross(Suu, Sv) + np.cross(Su, Suv)  # d(Su x Sv)/du
    dN_dv = np.cross(Suv, Sv) + np.cross(Su, Svv)  # d(Su x Sv)/dv
    a = np.linalg.norm(Su, axis=-1) * du
    b = np.linalg.norm(Sv, axis=-1) * dv
    # Su vanishes -> step in v; Sv vanishes -> step in u
    cand1 = np.where((a <= b)[:, None], hv[:, None] * dN_dv, hu[:, None] * dN_du)
    # combined step (normalized parameter units)
    cand2 = hu[:, None] * dN_du * du + hv[:, None] * dN_dv * dv
    out = np.zeros((M, 3))
    done = np.zeros(M, dtype=bool)
    # in normalized parameters (s = u/du, t = v/dv) these derivatives are
    # of size ~D^2 unless degenerate
    step1 = np.where(a <= b, dv, du)
    for cand, scl in ((cand1, step1), (cand2, 1.0)):
        nrm = np.linalg.norm(cand, axis=-1)
        ok = ~done & np.isfinite(nrm) & (nrm * (du * dv) * scl > SINGULAR_TOL * D * D)
        out[ok] = cand[ok] / nrm[ok][:, None]
        done |= ok
    # fall back: plain normal at points moved towards the centre
    for f in (1e-6, 1e-4, 1e-2, 0.25):
        if done.all():
            break
        idx = np.nonzero(~done)[0]
        uu = u[idx] + hu[idx] * f * du
        vv = v[idx] + hv[idx] * f * dv
        S1 = surface_derivs(s, uu, vv, 1)
        Nn = np.cross(S1[1, 0], S1[0, 1])
        sing = _singular_mask(s, S1[1, 0], S1[0, 1], Nn)
        nrm = np.linalg.norm(Nn, axis=-1)
        good = ~sing & (nrm > 0)
        out[idx[good]] = Nn[good] / nrm[good][:, None]
        done[idx[good]] = True
    out[~done] = (0.0, 0.0, 1.0)
    return out


def normals_from_derivs(s: Surface, u, v, Su, Sv) -> np.ndarray:
    """Unit oriented normals ``(N, 3)`` from first derivatives (flat arrays)."""
    return _normals(s, Su, Sv, lambda idx: (u[idx], v[idx]))


def _normals(s: Surface, Su, Sv, params_of) -> np.ndarray:
    """``normals_from_derivs``, with the parameters of the singular rows
    (indices ``idx``) from ``params_of(idx)``: a grid's are made only where
    needed.  The cross product, the singular test (``_singular_mask``) and
    the unit vector are one compiled pass (``kernels.unit_normals``) with the
    bits of the numpy steps it replaced (``test_compiled_unit_normals``)."""
    u0, u1, v0, v1 = s.domain
    du, dv = u1 - u0, v1 - v0
    n, sing = kernels.unit_normals(np.ascontiguousarray(Su, dtype=np.float64),
                                   np.ascontiguousarray(Sv, dtype=np.float64),
                                   du * du, dv * dv, (du * dv) ** 2, (s.scale() * SINGULAR_TOL) ** 2)
    if sing.any():
        idx = np.nonzero(sing)[0]
        n[idx] = _limit_normals(s, *params_of(idx))
    if s.reversed:
        n = -n
    return n


def surface_normals(s: Surface, u, v, chunk: int = 8192) -> np.ndarray:
    """Unit normals ``(N, 3)`` at scattered parameters (``Su x Sv``, flipped
    when ``s.reversed``; limit normal at singular points)."""
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    if u.shape != v.shape:
        u, v = np.broadcast_arrays(u, v)
    u0, u1, v0, v1 = s.domain
    u = np.clip(u, u0, u1)
    v = np.clip(v, v0, v1)
    SKL = surface_derivs(s, u, v, 1, chunk)
    return normals_from_derivs(s, u, v, SKL[1, 0], SKL[0, 1])


def surface_normals_grid(s: Surface, u, v) -> np.ndarray:
    """Unit normals ``(Nu, Nv, 3)`` on the grid ``u x v``."""
    return surface_normals_grids(s, [(u, v)])[0]


def surface_normals_grids(s: Surface, grids) -> list[np.ndarray]:
    """``surface_normals_grid`` of each ``(u, v)`` of ``grids``: the same
    bits, with the derivatives of all grids one compiled call
    (``kernels.surface_derivs_grids``) and their normals one pass: the calls
    per grid cost more than a small grid's arithmetic (the stretch stage's
    20 grids per patch: car body stage 3.7 -> 1.6 s in one run)."""
    u0, u1, v0, v1 = s.domain
    us = [np.asarray(u, dtype=np.float64).ravel() for u, _ in grids]
    vs = [np.asarray(v, dtype=np.float64).ravel() for _, v in grids]
    nus, nvs = np.array([len(u) for u in us]), np.array([len(v) for v in vs])
    sizes = nus * nvs
    starts = np.cumsum(sizes) - sizes
    ucat, vcat = np.clip(np.concatenate(us), u0, u1), np.clip(np.concatenate(vs), v0, v1)
    uoff, voff = np.concatenate([[0], np.cumsum(nus)]), np.concatenate([[0], np.cumsum(nvs)])
    L, refs = s._local_nets
    nu, nv = s.shape
    SKL = kernels.surface_derivs_grids(s.knots_u, s.knots_v, s.degree_u, s.degree_v, nu, nv, L, refs,
                                       s._is_rational, ucat, uoff, vcat, voff, 1, 3, False)

    def params_of(idx):  # flat rows -> (grid, row, column) -> (u, v)
        g = np.searchsorted(starts, idx, side="right") - 1
        r = idx - starts[g]
        return ucat[uoff[g] + r // nvs[g]], vcat[voff[g] + r % nvs[g]]

    n = _normals(s, SKL[1, 0], SKL[0, 1], params_of)
    return [n[a:a + k].reshape(a_, b_, 3) for a, k, a_, b_ in zip(starts.tolist(), sizes.tolist(), nus.tolist(),
                                                                    nvs.tolist())]


# --------------------------------------------------------------------------
# many patches in one call (CSR)


def linspaces(start: np.ndarray, stop: np.ndarray, n: int) -> np.ndarray:
    """(P, n): ``np.linspace(start[i], stop[i], n)`` for every i, with its bits (numpy's own array
    form takes another path for every row as soon as one row has a zero step)."""
    start, stop = np.asarray(start, np.float64), np.asarray(stop, np.float64)
    div = n - 1
    delta = stop - start
    y = np.broadcast_to(np.arange(n, dtype=np.float64), (len(start), n))
    if div <= 0:
        return np.array(start[:, None] + 0.0 * y)
    step = delta / div
    zero = step == 0
    out = np.where(zero[:, None], (y / div) * delta[:, None], y * step[:, None]) + start[:, None]
    out[:, -1] = stop
    return out


def _csr(k: dict) -> tuple:
    return k["pu"], k["pv"], k["nu"], k["nv"], k["ku"], k["kuo"], k["kv"], k["kvo"], k["Pw"], k["po"]


def knot_domains(k: dict, which) -> np.ndarray:
    """(G, 4) ``Surface.domain`` of patches ``which`` (kernel arrays ``k``: ``model.Patches.kernel_arrays``)."""
    which = np.asarray(which, np.int64)
    ku, kuo, kv, kvo = k["ku"], k["kuo"], k["kv"], k["kvo"]
    return np.column_stack([ku[kuo[which] + k["pu"][which]], ku[kuo[which] + k["nu"][which]],
                            kv[kvo[which] + k["pv"][which]], kv[kvo[which] + k["nv"][which]]])


def csr_derivs_grids(k: dict, which, u, uoff, v, voff, nder: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``surface_derivs_grid(surface(which[g]), u[uoff[g]:uoff[g+1]], v[voff[g]:voff[g+1]], nder)`` of every
    g in one compiled call, grid after grid (row-major), mixed derivatives NaN: SKL (nder+1, nder+1,
    rows, 3) with the bits of the one-surface calls, and each patch's ``Surface.scale()``."""
    return kernels.csr_surface_derivs_grids(*_csr(k), np.asarray(which, np.int64),
                                            np.ascontiguousarray(u, np.float64), np.asarray(uoff, np.int64),
                                            np.ascontiguousarray(v, np.float64), np.asarray(voff, np.int64),
                                            int(nder))


def csr_points(k: dict, which, u, v, off) -> np.ndarray:
    """``surface_points(surface(which[g]), u[off[g]:off[g+1]], v[...])`` of every g in one compiled call
    (rows, 3), the same bits."""
    return kernels.csr_surface_points(*_csr(k), np.asarray(which, np.int64), np.ascontiguousarray(u, np.float64),
                                      np.ascontiguousarray(v, np.float64), np.asarray(off, np.int64))


def csr_derivs(k: dict, which, u, v, off, nder: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``surface_derivs(surface(which[g]), u[off[g]:off[g+1]], v[...], nder)`` of every g in one compiled
    call: SKL (nder+1, nder+1, rows, 3) with the same bits, and each patch's ``Surface.scale()``."""
    return kernels.csr_surface_derivs(*_csr(k), np.asarray(which, np.int64), np.ascontiguousarray(u, np.float64),
                                      np.ascontiguousarray(v, np.float64), np.asarray(off, np.int64), int(nder))


def csr_normals(k: dict, which, u, v, off, surface_of) -> np.ndarray:
    """``surface_normals(surface_of(which[g]), u[off[g]:off[g+1]], v[...])`` of every g (rows, 3): the
    derivatives and the unit normals in two compiled calls, with the bits of the one-surface calls;
    ``surface_of(i)`` is asked for only where a patch has singular points, for their limit normals."""
    which = np.asarray(which, np.int64)
    off = np.asarray(off, np.int64)
    dom = knot_domains(k, which)
    sizes = np.diff(off)
    u = np.clip(np.asarray(u, np.float64), np.repeat(dom[:, 0], sizes), np.repeat(dom[:, 1], sizes))
    v = np.clip(np.asarray(v, np.float64), np.repeat(dom[:, 2], sizes), np.repeat(dom[:, 3], sizes))
    SKL, scale = csr_derivs(k, which, u, v, off, 1)
    return _csr_unit_normals(k, which, dom, scale, SKL, off, surface_of,
                             lambda g, rows: (u[off[g] + rows], v[off[g] + rows]))


def _csr_unit_normals(k: dict, which, dom, scale, SKL, off, surface_of, params_of) -> np.ndarray:
    """The unit normals of CSR rows (patch ``which[g]``: rows ``off[g]:off[g+1]``) from their first
    derivatives ``SKL``, oriented; ``params_of(g, rows)``: the (u, v) of group g's singular rows
    (offsets within the group), for their limit normals."""
    du, dv = dom[:, 1] - dom[:, 0], dom[:, 3] - dom[:, 2]
    n, sing = kernels.unit_normals_segments(SKL[1, 0], SKL[0, 1], off, du * du, dv * dv, (du * dv) ** 2,
                                            (scale * SINGULAR_TOL) ** 2)
    sizes = np.diff(off)
    if sing.any():
        owner = np.repeat(np.arange(len(which)), sizes)
        for g in np.unique(owner[sing]).tolist():
            rows = np.flatnonzero(sing[off[g]:off[g + 1]])
            n[off[g] + rows] = _limit_normals(surface_of(int(which[g])), *params_of(g, rows))
    flip = np.repeat(k["reversed"][which], sizes)
    n[flip] = -n[flip]
    return n


def csr_normals_grids(k: dict, which, u, uoff, v, voff, surface_of) -> np.ndarray:
    """``surface_normals_grid(surface_of(which[g]), u[uoff[g]:uoff[g+1]], v[voff[g]:voff[g+1]])`` of every g,
    flat (rows, 3), grid after grid: the derivatives and the unit normals of all grids in two compiled
    calls, with the bits of the one-surface calls. ``surface_of(i)`` (patch i's ``Surface``) is asked for
    only where a grid has singular points, for their limit normals."""
    which = np.asarray(which, np.int64)
    dom = knot_domains(k, which)
    nus, nvs = np.diff(uoff), np.diff(voff)
    u = np.clip(np.asarray(u, np.float64), np.repeat(dom[:, 0], nus), np.repeat(dom[:, 1], nus))
    v = np.clip(np.asarray(v, np.float64), np.repeat(dom[:, 2], nvs), np.repeat(dom[:, 3], nvs))
    SKL, scale = csr_derivs_grids(k, which, u, uoff, v, voff, 1)
    off = np.concatenate([[0], np.cumsum(nus * nvs)]).astype(np.int64)
    return _csr_unit_normals(k, which, dom, scale, SKL, off, surface_of,
                             lambda g, rows: (u[uoff[g]:uoff[g + 1]][rows // nvs[g]],
                                              v[voff[g]:voff[g + 1]][rows % nvs[g]]))
