"""Stage 6, texfit: the grid parametrization as a NURBS texture surface t(u, v).

Per patch, t has the same degrees, knot vectors and weights as the patch
(``t = sum R_ij T_ij`` with the patch's rational basis R), so the runtime
evaluates position and texture coordinate with one set of basis functions:
5D control points (x, y, z, s, t) and one weight each.  The control points
are fitted by least squares (Piegl & Tiller ch. 9) to the piecewise bilinear
grid parametrization of the stretch stage, sampled densely.

Example::

    from nmcompile.texfit import texfit, TexfitOptions
    fit = texfit(geometry, grid, size, TexfitOptions())
    fit.tex_poles       # (NP, 2) float32, (s, t) in [0, 1] per pole
    fit.max_error       # (P,) texels, over the dense samples

Texture coordinates: ``s = x / (W - 1)``, ``t = y / (H - 1)`` of the texel-
centre coordinates of the stretch stage, so (0, 0) and (1, 1) are the centres
of the corner texels of the patch texture.

Contributor notes:

* Separable solve.  With samples on a tensor grid the rational fit is made
  linear and separable by fitting the homogeneous coordinates:
  ``sum N_i(u) N_j(v) Q_ij = g(u, v) W(u, v)`` with ``Q_ij = w_ij T_ij`` and
  ``W`` the patch's denominator; then ``Q = S_u (g W) S_v^T`` with one small
  weighted least-squares operator per direction.  The residual is weighted
  by ``W^2`` relative to the plain fit, a mild reweighting; for non-rational
  patches (W = 1) it is the plain least-squares fit.  A dense solve over
  the tensor-product basis was not tried: the largest patches (254 x 49
  poles, 1,000+ samples per side) would need matrices of gigabytes.
* Sampling.  "More control points than the grid can determine": instead of
  the 17 x 17 vertices, t is fitted to the bilinear grid sampled at 33
  uniform parameters per direction merged with p+2 in every knot span
  inside the domain.  Uniform samples alone left the dense end spans of a
  race-car patch without data (its end control points came out equal, the
  Jacobian 0 at the border).  Control points with no support in the
  trimmed domain get the value of the nearest supported one (they are
  never evaluated inside the domain).
* Regularization: a weak (1e-6) second-divided-difference term over the
  Greville abscissae (zero on linear functions, so bilinear maps are still
  reproduced exactly) keeps basis functions that barely reach into the
  trimmed domain bounded: with a plain SVD pseudo-inverse (rcond 1e-10) one
  race-car patch fitted with errors of 5,800 texels.
* Folds: the fit of a strongly stretched grid can fold where the grid has
  kinks a low-degree spline cannot follow.  t is linear in the data, so the
  fit of the uniform map is computed alongside and the smallest blend
  ``(1-mu) fit + mu uniform_fit`` (mu in FIT_BLENDS) with a positive Jacobian
  on the 65 x 65 check grid is kept; ``blend`` records mu (measured: 6 of 55
  race-car patches of the test subset, 7 of 22 propeller patches, 0 on most
  mechanical models).
* Border.  Samples on the domain border get ``border_weight`` (default 100)
  so that t follows the texture rectangle (measured border error up to
  0.026 texel, wheel rim).  Heavier was worse: on the wheel rim 1,000 gave a
  border error of 1.35 texels and 24 blended fits, 10,000 gave 5.1 texels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .model import GRID_BYTES, Patches, carried_forward, patch_surface
from .nurbs import Surface, basis_derivs, surface_derivs_grid
from .options import StageOptions, option
from .patchwork import map_patches
from .polyline import linear_patches
from .stage import Stage, StageData
from .stretch import uniform_grid
from .texfit_kernels import grid_lookup_outer

FIT_BLENDS = (0.0, 0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0)

__all__ = ["TexfitOptions", "TexfitResult", "texfit", "texture_surface", "grid_lookup", "grid_lookup_grid",
           "sample_params"]


@dataclass(frozen=True)
class TexfitOptions(StageOptions):
    """Options of the texfit stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "texfit"
    min_samples: int = option(33, "Uniform fit samples per direction (two per grid cell plus the end), merged "
                              "with p+2 samples in every knot span.", ge=2, le=4097)
    max_samples: int = option(4097, "Cap on the fit samples per direction.", ge="@min_samples", le=16385)
    border_weight: float = option(100.0, "Least-squares weight of the samples on the domain border "
                                  "(1 = unweighted).", gt=0)
    regularization: float = option(1e-6, "Weight of a second-difference smoothing of the control points, "
                                   "relative to the data term: keeps control points of basis functions that "
                                   "barely reach into the domain bounded.", ge=0, lt=1)
    check_samples: int = option(65, "Samples per direction for the reported fit error and orientation check.",
                                ge=2, le=1025)


@dataclass
class TexfitResult:
    tex_poles: np.ndarray      # (NP, 2) float32 normalized (s, t), same order as poles
    max_error: np.ndarray      # (P,) max |t - grid| in texels over check samples
    rms_error: np.ndarray      # (P,) RMS |t - grid| in texels
    vertex_error: np.ndarray   # (P,) max |t - grid| at the 17x17 vertices, texels
    border_error: np.ndarray   # (P,) max distance of t on the domain border to its side
    min_jacobian: np.ndarray   # (P,) min det(ds/du, dt/dv) * (u1-u0)(v1-v0), normalized (> 0: no fold)
    bytes_nurbs: np.ndarray    # (P,) bytes of the float32 (s, t) control points
    blend: np.ndarray          # (P,) blend towards the fitted uniform map (0: pure fit)


def grid_lookup_grid(grid: np.ndarray, domain, us, vs) -> np.ndarray:
    """``grid_lookup(grid, domain, us[:, None], vs[None, :])``, compiled (the same bits)."""
    n = grid.shape[0] - 1
    u0, u1, v0, v1 = (float(x) for x in domain)
    a = np.clip((np.asarray(us, dtype=np.float64) - u0) / (u1 - u0) * n, 0.0, n)
    b = np.clip((np.asarray(vs, dtype=np.float64) - v0) / (v1 - v0) * n, 0.0, n)
    return grid_lookup_outer(np.ascontiguousarray(grid, dtype=np.float64), a, b)


def grid_lookup(grid: np.ndarray, domain, u, v) -> np.ndarray:
    """Piecewise bilinear grid parametrization of ONE patch at parameters
    ``u``, ``v`` (broadcast); ``grid`` (n+1, n+1, 2) spans ``domain``."""
    n = grid.shape[0] - 1
    u0, u1, v0, v1 = (float(x) for x in domain)
    a = np.clip((np.asarray(u, dtype=np.float64) - u0) / (u1 - u0) * n, 0.0, n)
    b = np.clip((np.asarray(v, dtype=np.float64) - v0) / (v1 - v0) * n, 0.0, n)
    a, b = np.broadcast_arrays(a, b)
    i = np.minimum(np.floor(a).astype(np.int64), n - 1)
    j = np.minimum(np.floor(b).astype(np.int64), n - 1)
    fa = (a - i)[..., None]
    fb = (b - j)[..., None]
    return ((1 - fa) * (1 - fb) * grid[i, j] + fa * (1 - fb) * grid[i + 1, j]
            + (1 - fa) * fb * grid[i, j + 1] + fa * fb * grid[i + 1, j + 1])


def _samples_1d(knots, p: int, n_poles: int, lo: float, hi: float, options) -> np.ndarray:
    """Fit parameters on [lo, hi]: ``min_samples`` uniform ones (two per
    grid cell) merged with ``p + 2`` per knot span inside the domain, so
    that short spans (dense knots near an end) get samples too."""
    k = np.unique(knots[p:n_poles + 1])
    k = np.unique(np.clip(k, lo, hi))
    per = p + 2
    spans = max(1, len(k) - 1)
    if spans * per + options.min_samples > options.max_samples:
        per = max(2, (options.max_samples - options.min_samples) // spans)
    t = [np.linspace(lo, hi, options.min_samples)]
    if len(k) >= 2:
        f = np.linspace(0.0, 1.0, per + 1)[:-1]
        t.append((k[:-1, None] + (k[1:] - k[:-1])[:, None] * f[None, :]).ravel())
    t = np.unique(np.concatenate(t + [np.array([lo, hi])]))
    return t[(t >= lo) & (t <= hi)]


def sample_params(s: Surface, domain, options: "TexfitOptions"):
    """The u and v fit parameters of one patch."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    nu, nv = s.shape
    return (_samples_1d(s.knots_u, s.degree_u, nu, u0, u1, options),
            _samples_1d(s.knots_v, s.degree_v, nv, v0, v1, options))


def _greville(knots, p: int, n_poles: int) -> np.ndarray:
    if p == 0:
        return 0.5 * (knots[:n_poles] + knots[1:n_poles + 1])
    idx = np.arange(n_poles)[:, None] + 1 + np.arange(p)[None, :]
    return knots[idx].mean(axis=1)


def _basis_matrix(knots, p, n_poles, t) -> np.ndarray:
    span, ders = basis_derivs(knots, p, n_poles, t, 0)
    A = np.zeros((len(t), n_poles))
    cols = span[:, None] - p + np.arange(p + 1)[None, :]
    np.put_along_axis(A, cols, ders[:, 0, :], axis=1)
    return A


def _fill_unsupported(T: np.ndarray, support: np.ndarray) -> np.ndarray:
    """Give control points without support in the domain the value of the
    nearest supported one (index distance, deterministic)."""
    if support.all() or not support.any():
        return T
    ii, jj = np.nonzero(support)
    I, J = np.indices(support.shape)
    d = (I[..., None] - ii) ** 2 + (J[..., None] - jj) ** 2
    k = np.argmin(d, axis=-1)
    out = T.copy()
    miss = ~support
    out[miss] = T[ii[k[miss]], jj[k[miss]]]
    return out


def texture_surface(s: Surface, tex: np.ndarray) -> Surface:
    """The texture surface as a ``nurbs.Surface`` with poles (s, t, 0):
    same knots and weights as ``s``; ``tex`` (nu, nv, 2) Euclidean."""
    w = s.Pw[..., 3]
    Pw = np.zeros_like(s.Pw)
    Pw[..., 0] = tex[..., 0] * w
    Pw[..., 1] = tex[..., 1] * w
    Pw[..., 3] = w
    return Surface(s.degree_u, s.degree_v, s.knots_u, s.knots_v, Pw)


def _smoother(A: np.ndarray, d: np.ndarray, reg: float, xi: np.ndarray) -> np.ndarray:
    """Weighted, lightly regularized least-squares operator (n, c):
    ``(A^T D^2 A + lam R^T R)^-1 A^T D^2`` with R the second divided
    difference of the control points over their Greville abscissae ``xi``
    (zero on functions linear in the parameter, which are reproduced) and
    ``lam = reg * trace(A^T D^2 A) / n``."""
    n = A.shape[1]
    AtD = A.T * (d * d)[None, :]
    M = AtD @ A
    tr = float(np.trace(M)) / n
    if n >= 3 and reg > 0:
        span = max(float(xi[-1] - xi[0]), 1e-300)
        h = np.maximum(np.diff(xi) / span, 1e-6)       # normalized, never 0
        R = np.zeros((n - 2, n))
        k = np.arange(n - 2)
        R[k, k] = 1.0 / h[:-1]
        R[k, k + 1] = -1.0 / h[:-1] - 1.0 / h[1:]
        R[k, k + 2] = 1.0 / h[1:]
        R *= (1.0 / np.sqrt((R * R).sum(axis=1)))[:, None]
        M = M + reg * tr * (R.T @ R)
    M = M + 1e-14 * tr * np.eye(n)
    return np.linalg.solve(M, AtD)


def _fit_one(s: Surface, domain, grid, size, options: TexfitOptions):
    """Normalized texture control points (nu, nv, 2) of the grid and of the
    uniform parametrization (the fit is linear in the data)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    nu, nv = s.shape
    us, vs = sample_params(s, domain, options)
    cu, cv = len(us), len(vs)
    G = grid_lookup_grid(grid, domain, us, vs)                     # (cu, cv, 2) texels
    scale = np.maximum(size.astype(np.float64) - 1.0, 1.0)
    G = G / scale                                                  # normalized
    Gu = np.empty_like(G)                                          # uniform, normalized
    Gu[..., 0] = ((us - u0) / (u1 - u0))[:, None]
    Gu[..., 1] = ((vs - v0) / (v1 - v0))[None, :]
    Au = _basis_matrix(s.knots_u, s.degree_u, nu, us)
    Av = _basis_matrix(s.knots_v, s.degree_v, nv, vs)
    w = s.Pw[..., 3]
    Wd = Au @ w @ Av.T                                             # denominator (cu, cv)
    du = np.ones(cu)
    dv = np.ones(cv)
    du[[0, -1]] = options.border_weight
    dv[[0, -1]] = options.border_weight
    pu = _smoother(Au, du, options.regularization, _greville(s.knots_u, s.degree_u, nu))
    pv = _smoother(Av, dv, options.regularization, _greville(s.knots_v, s.degree_v, nv))
    support = (np.abs(Au).sum(axis=0) > 0)[:, None] & (np.abs(Av).sum(axis=0) > 0)[None, :]
    out = []
    for data in (G, Gu):
        C = data * Wd[..., None]
        Q = np.stack([pu @ C[..., k] @ pv.T for k in range(2)], axis=-1)
        out.append(_fill_unsupported(Q / w[..., None], support))
    return out


def _uniform_affine(s: Surface, domain) -> np.ndarray:
    """Texture poles (2, 2, 2) of the uniform map of a bilinear patch in closed form:
    the poles sit at the knot ends (Greville abscissae of degree 1), so t there
    is their normalized parameter, also where the trimmed domain is smaller."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    gu = (s.knots_u[1:3] - u0) / (u1 - u0)
    gv = (s.knots_v[1:3] - v0) / (v1 - v0)
    T = np.empty((2, 2, 2))
    T[..., 0] = gu[:, None]
    T[..., 1] = gv[None, :]
    return T


def _check_params(lo: float, hi: float, m: int) -> np.ndarray:
    """m check parameters over [lo, hi], the two ends moved 1e-9 of the
    width inside: on a domain that ends at a knot, the derivative at the
    very end is the next span's, whose poles no sample of this patch
    constrains (a cylinder's 2 pi knot on the propeller shaft read 0 or 0.7
    there on a 1e-12 change of the grid)."""
    t = np.linspace(lo, hi, m)
    eps = 1e-9 * (hi - lo)
    t[0], t[-1] = lo + eps, hi - eps
    return t


def _jacobians(s: Surface, domain, T: np.ndarray, m: int):
    """t and its u/v derivatives on an m x m check grid (normalized units)."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    D = surface_derivs_grid(texture_surface(s, T), _check_params(u0, u1, m), _check_params(v0, v1, m), 1,
                            dim=2, mixed=False)
    return D[0, 0], D[1, 0], D[0, 1]


def _det(Ju, Jv):
    return Ju[..., 0] * Jv[..., 1] - Ju[..., 1] * Jv[..., 0]


def _check_one(s: Surface, domain, grid, size, T32, options: TexfitOptions):
    u0, u1, v0, v1 = (float(x) for x in domain)
    st = texture_surface(s, T32.astype(np.float64))
    m = options.check_samples
    us = _check_params(u0, u1, m)
    vs = _check_params(v0, v1, m)
    D = surface_derivs_grid(st, us, vs, 1, dim=2, mixed=False)
    scale = np.maximum(size.astype(np.float64) - 1.0, 1.0)
    t = D[0, 0] * scale
    G = grid_lookup_grid(grid, domain, us, vs)
    err = np.linalg.norm(t - G, axis=-1)
    n = grid.shape[0] - 1
    ug = np.linspace(u0, u1, n + 1)
    vg = np.linspace(v0, v1, n + 1)
    tv = surface_derivs_grid(st, ug, vg, 0, dim=2)[0, 0] * scale
    verr = np.linalg.norm(tv - grid, axis=-1).max()
    W1, H1 = scale
    berr = max(np.abs(t[0, :, 0]).max(), np.abs(t[-1, :, 0] - W1).max(),
               np.abs(t[:, 0, 1]).max(), np.abs(t[:, -1, 1] - H1).max())
    det = _det(D[1, 0], D[0, 1]) * (u1 - u0) * (v1 - v0)
    return err.max(), math.sqrt(float((err ** 2).mean())), verr, berr, det.min()


def texfit(geometry: dict, grid: np.ndarray, size: np.ndarray,
           options: TexfitOptions = TexfitOptions()) -> TexfitResult:
    """Fit every patch's texture surface.

    geometry: read-style ``patches`` arrays (degrees, knots, poles + offsets,
    domain); grid (P, 17, 17, 2) and size (P, 2) from the stretch stage.
    """
    options.validate()
    P = len(geometry["degree_u"])
    off = geometry["poles_offsets"]
    tex = np.zeros((int(off[-1]) if P else 0, 2), dtype=np.float32)
    stats = np.zeros((P, 5))
    blend = np.zeros(P)
    affine = linear_patches(geometry)[0]
    uniform = uniform_grid(size, grid.shape[1] - 1) if P else grid
    for i in range(P):  # inherent: each patch has its own basis matrices
        s = patch_surface(geometry, i)
        d = geometry["domain"][i]
        if affine[i] and np.array_equal(grid[i], uniform[i]):
            # a flat patch on its uniform grid: t is the bilinear map itself
            T = _uniform_affine(s, d).astype(np.float32)
            tex[off[i]:off[i + 1]] = T.reshape(-1, 2)
            blend[i] = 0.0
            stats[i] = _check_one(s, d, grid[i], size[i], T, options)
            continue
        Tg, Tu = _fit_one(s, d, grid[i], size[i], options)
        # fold-free: the smallest blend towards the fitted uniform map whose
        # Jacobian is positive on the check grid (t is linear in the data)
        jg = _jacobians(s, d, Tg, options.check_samples)
        ju = _jacobians(s, d, Tu, options.check_samples)
        T = Tu
        blend[i] = 1.0
        for mu in FIT_BLENDS:
            det = _det((1 - mu) * jg[1] + mu * ju[1], (1 - mu) * jg[2] + mu * ju[2])
            if det.min() > 0:
                T, blend[i] = (1 - mu) * Tg + mu * Tu, mu
                break
        T = T.astype(np.float32)
        tex[off[i]:off[i + 1]] = T.reshape(-1, 2)
        stats[i] = _check_one(s, d, grid[i], size[i], T, options)
    npoles = np.diff(off).astype(np.int64)
    return TexfitResult(tex_poles=tex, max_error=stats[:, 0], rms_error=stats[:, 1],
                        vertex_error=stats[:, 2], border_error=stats[:, 3], min_jacobian=stats[:, 4],
                        bytes_nurbs=npoles * 2 * 4, blend=blend)


# --------------------------------------------------------------------------
# the stage

TF_KEYS = ("max_error", "rms_error", "vertex_error", "border_error", "min_jacobian", "blend", "bytes_nurbs")


def texfit_stats(tf: dict) -> dict:
    P = len(tf["max_error"])
    return {
        "patches": P,
        "max_error_texels": float(tf["max_error"].max()) if P else 0.0,
        "mean_rms_error_texels": float(tf["rms_error"].mean()) if P else 0.0,
        "blended_patches": int((tf["blend"] > 0).sum()),
        "folded_patches": int((tf["min_jacobian"] <= 0).sum()),
        "bytes_per_patch_nurbs": float(tf["bytes_nurbs"].mean()) if P else 0.0,
        "bytes_per_patch_grid": GRID_BYTES,
    }


def _texfit_chunk(geo, extra, options):
    res = texfit(geo, extra["grid"], extra["size"], options)
    return {"tex_poles": res.tex_poles, **{k: getattr(res, k) for k in TF_KEYS}}


def _split(tf, geo):
    off = geo["poles_offsets"]
    return [{"tex_poles": tf["tex_poles"][off[j]:off[j + 1]], **{k: tf[k][j] for k in TF_KEYS}}
            for j in range(len(geo["degree_u"]))]


def _merge(per_patch):
    out = {"tex_poles": np.concatenate([d["tex_poles"] for d in per_patch]) if per_patch
           else np.zeros((0, 2), np.float32)}
    out.update({k: np.array([d[k] for d in per_patch]) for k in TF_KEYS})
    return out


def run(inputs: dict, options: TexfitOptions, ctx=None) -> StageData:
    """Fit every patch's texture surface to the stretch stage's grid (per patch: cached and spread by ``ctx``)."""
    sr = inputs["stretch"]
    from .stretch import STRETCH_KEYS

    geo = Patches.of(sr.groups["patches"])
    st = {k: sr.groups["stretch"][k] for k in STRETCH_KEYS}
    tf = map_patches("texfit", _texfit_chunk, geo, {"grid": st["grid"], "size": st["size"]}, options, ctx,
                     _split, _merge)
    groups = dict(carried_forward(sr.groups), patches=geo, stretch=st, texfit=tf)
    return StageData(groups, {"resolution_deg": float(sr.attrs["resolution_deg"]), "stats": texfit_stats(tf)})


def stats(data: StageData) -> dict:
    return data.attrs["stats"]


STAGE = Stage(name="texfit", schema="nmcompile.texfit", inputs=("stretch",), options=TexfitOptions, run=run,
              stats=stats, help="Fit NURBS texture surfaces t(u,v) to the grid parametrizations.")
