"""Stage 5, stretch: a signal-stretch parametrization of every patch's normal map.

Per patch, on a regular grid of 17x17 parameter-space vertices spanning the
trimmed ``domain`` (16x16 cells), this stage computes (DESIGN.md, "Signal
stretch, restated"):

* ``S(a, b)``, the arclength of the unit normal along the straight segment
  a -> b (sum of the angles between normals at ``substeps`` steps), for every
  grid edge: the 16x17 u-edges, the 17x16 v-edges and the two diagonals of
  every cell;
* the bend of every edge: what linear interpolation between its end
  normals misses at its middle (``_bend``); an edge whose bend is d needs
  ``sqrt(d / bend_deg)`` texels, so its signal is raised to
  ``max(S, r sqrt(d / bend_deg))`` (``bend_deg=0``: the paper's S alone);
* ``S_umax`` / ``S_vmax`` (largest total S along a grid row / column) and the
  texture size ``max(2, ceil(S/r) + 1)`` texels at ``resolution`` r;
* the 1D signal-stretch start ``P_ij = (Pu_ij, Pv_ij)``;
* the minimization of ``E(P) = sum over edges (|P_i - P_j| - S_ij / r)^2``
  with the border fixed on the rectangle, sweeping until no vertex moves more
  than ``tolerance`` (0.1) texel, never folding a cell.

Texture coordinates are in *texel-centre units*: the patch texture has
``W x H`` texels whose centres sit at x = 0..W-1, y = 0..H-1, and the border
of the parametrization is the rectangle [0, W-1] x [0, H-1].  So bilinear
filtering anywhere inside the parametrization only reads this patch's texels
(W-1 intervals of the ``ceil(S/r) + 1`` texels cover the signal at r).

Example::

    from nmcompile.read import read
    from nmcompile.stretch import stretch, StretchOptions
    res = stretch(read("part.step").groups["patches"], StretchOptions(resolution=11.25))
    res.grid          # (P, 17, 17, 2) float64, texel-centre coordinates
    res.size          # (P, 2) int32 texture width (u) and height (v)
    res.sweeps        # (P,) sweeps from the signal-stretch start

Contributor notes (what was measured, ``bench/bench_normalmaps.py``):

* Grid edges.  The energy sums over the axis edges *and both diagonals of
  every cell* (the 8-neighbour 1-ring; the diagonals' targets are the normal
  arclength along the diagonal segments, the same definition).  Axis edges
  alone leave shearing a cell free of cost.  Measured on the race car nose
  (11.25 deg): with diagonals 2.17 / 2.43 sweeps, SAE grid 1.04, NURBS 0.92
  deg; axis edges only 2.10 / 2.19 sweeps, SAE grid 1.10, NURBS 0.87 deg --
  a wash on these small textures; the diagonals were kept for the better
  grid SAE and because they pin the shear mode (``diagonals=False`` exists).
* Update rule.  The local energy of a vertex x against its 1-ring,
  ``sum_k (|x - X_k| - L_k)^2``, is majorized at the current position z by the
  isotropic quadratic ``sum_k |x - X_k - L_k e_k|^2`` (e_k the unit vector
  from X_k to z; SMACOF).  Its minimizer ``x* = mean_k(X_k + L_k e_k)`` is one
  closed-form step, and because the majorizer is isotropic every point
  ``z + w (x* - z)`` with ``0 < w < 2`` lowers the energy: over-relaxation is
  free of risk.  Vertices of the same colour of the 4-colouring (i mod 2,
  j mod 2) share no edge and no cell, so one colour is updated at once for
  all patches (vectorized), the total energy drops by the sum of the local
  drops, and a fold check on a cell blames exactly one vertex.
  Measured alternatives (``bench/bench_normalmaps.py``, mean sweeps to the
  0.1-texel criterion over the non-flat patches, stretch start / uniform
  start, 11.25 deg): Gauss-Seidel w = 1.0: race car 2.17 / 2.43, propeller
  4.62 / 9.52, car body sample 1.01 / 1.25; w = 1.6: 2.48 / 2.88, 4.19 / 8.86,
  1.04 / 1.39; w = 1.8: 2.66 / 3.00, 4.71 / 10.95, 1.07 / 1.48; Jacobi
  (all vertices at once, w = 1): about as many sweeps but 458 / 505 / 960
  folded cells (no fold guard is possible when all four corners of a cell
  move) and no guaranteed descent.  Over-relaxation lowers the energy a
  little more per sweep but does not stop sooner, and with w = 1.6 one patch
  stopped while the next sweep still moved a vertex 0.24 texel; the default
  is therefore w = 1.0, the plain local minimization of the paper.  A global
  quasi-Newton solve (L-BFGS on the whole energy) was not adopted: its
  iterations are not "sweeps" and it needs a barrier to keep cells positive.
  Honest caveat: our textures are small (median a few texels at 11.25 deg),
  so moves fall under 0.1 texel after 1 to 5 sweeps, far fewer than the
  paper's 39.4 / 56.6; from the uniform start the criterion stops while the
  energy is still 1.3 to 3.8 times that of the stretch start's result (race
  car 12,914 vs 4,006 texel^2), which is the measured case for the 1D start.
* No fold-overs: a cell is positive when all four corner cross products are
  above ``MIN_CROSS`` texel^2 (a strictly convex, counter-clockwise quad; the
  bilinear map of such a quad is injective).  A step that would break a cell
  is halved up to 6 times, then dropped.  The 1D start itself can fold (rows
  stretched differently); it is blended with the uniform grid
  (``(1-l) start + l uniform``, smallest l of 0, 0.05, 0.1, 0.25, 0.5, 1 that
  is fold-free; the uniform grid always is).  Rows or columns of zero
  total S are uniform; nowhere is a zero S divided by.
* The bend (not in the paper).  The normal arclength S counts how far the
  normal travels, not how straight: a shallow cone's normals run on a small
  circle, a torus's and a sphere's along their parallels too, and bilinear
  filtering between texels cuts the circle's chord.  Measured on wheel_rim:
  a conical annulus whose normal turns 44.6 deg (5 texels at 11.25 deg, 90
  deg of azimuth each) read back 1.44 deg mean at the exact texture
  coordinates, ten times its neighbours; sunglasses_lens' 16 x 16-pole
  lenses, 0.45 deg at 5 x 3 texels, worse than per-vertex shading at
  0.67 px.  With ``bend_deg`` 0.1 (speed and path curvature both, measured
  at each edge's middle): wheel_rim 13,986 -> 18,584 texels, pack +7.6 %,
  nmpreview --compare NM/V 0.37 -> 0.30 at 4 px and 0.30 -> 0.26 at 0.67 px;
  sunglasses_lens 91 -> 810 texels, pack +13 %, 0.62 -> 0.49 and 1.59 ->
  0.98.  Measured and not kept: 0.25 (wheel_rim 0.32 / 0.28, sunglasses
  0.54 / 1.13, still worse than per-vertex there); the perpendicular bend
  alone (off the great circle, not the speed): wheel_rim 16,640 texels but
  0.37 / 0.35, the uneven speed within an edge being the same kind of
  error.  The raised targets are not all met by any grid: one more sweep
  after convergence moved up to 0.18 texel (race car nose, 2 of 51
  patches; 0.1 on the paper's S).
* Flat patches (both S_umax and S_vmax below ``flat_deg``) get 2x2 texels and
  the uniform parametrization, 0 sweeps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .errors import OptionsError
from .model import Patches, carried_forward, patch_surface
from .options import StageOptions, option
from .patchwork import map_patches
from .stage import Stage, StageData
from .nurbs import Surface, surface_normals_grid, surface_normals_grids
from .polyline import linear_patches
from .stretch_kernels import bend_angles, normal_angles

__all__ = ["StretchOptions", "StretchResult", "stretch", "edge_signal", "start_parametrization",
           "minimize", "energy", "cell_min_cross", "patch_surface", "N_CELLS", "MIN_CROSS"]

N_CELLS = 16          # grid cells per direction (17 x 17 vertices)
MIN_CROSS = 1e-6      # smallest corner cross product (texel^2) of a positive cell
_BLENDS = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0)
# neighbour offsets of the 8-neighbour 1-ring (axis edges first)
_OFFSETS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1), (1, -1), (-1, 1))


@dataclass(frozen=True)
class StretchOptions(StageOptions):
    """Options of the stretch stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "stretch"
    resolution: float = option(11.25, "Degrees of normal change per texel (the paper also uses 5.625).", gt=0)
    substeps: int = option(8, "Normal samples per grid edge for the arclength S (measured against 64: "
                           "S_umax within 0.9 % at 8, 0.3 % at 16, for half the time of 16).", ge=1, le=256)
    tolerance: float = option(0.1, "Convergence: stop when no vertex moved more than this, texels.", gt=0)
    max_sweeps: int = option(2000, "Hard cap on sweeps (reached = not converged, recorded).", ge=1, le=100_000)
    relax: float = option(1.0, "Over-relaxation w of the local step, 0 < w < 2 (1: the paper's plain local "
                          "minimization).", gt=0, lt=2)
    method: str = option("gauss-seidel", "gauss-seidel (multicolour) or jacobi (measured only).",
                         choices=("gauss-seidel", "jacobi"))
    diagonals: bool = option(True, "Include the cell diagonals in the energy.")
    flat_deg: float = option(0.01, "A patch whose S_umax and S_vmax are both below this (degrees) is flat: "
                             "2x2 texels, uniform parametrization.", ge=0)
    bend_deg: float = option(0.1, "Largest bend of the normal's path within one texel, degrees: an edge "
                             "whose middle normal misses the interpolation of its end normals by d "
                             "gets at least sqrt(d / bend_deg) texels (a cone's or torus's normals run on a "
                             "small circle, which bilinear filtering cuts: 0 keeps the plain arclength).", ge=0)
    max_texels: int = option(512, "Cap on the texture width/height, texels.", ge=2, le=1000)
    max_total_texels: int = option(1 << 20, "Refuse (exit 64) a resolution that needs more texels than this in all: "
                                   "the atlas bake grows with them (about 0.2 ms per texel today; 0.001 deg asked "
                                   "2.7 M texels of the 61-patch filleted part and 24 M of the wheel rim).", ge=4)
    uniform_start: bool = option(True, "Also minimize from the uniform grid to count its sweeps (for the "
                                 "report; the result does not depend on it).")


@dataclass
class StretchResult:
    """Arrays of the stretch stage (P patches)."""

    grid: np.ndarray            # (P, 17, 17, 2) float64 texel-centre coords
    size: np.ndarray            # (P, 2) int32 (width along u, height along v)
    s_max: np.ndarray           # (P, 2) float64 S_umax, S_vmax in degrees
    flat: np.ndarray            # (P,) uint8
    sweeps: np.ndarray          # (P,) int32 from the signal-stretch start
    sweeps_uniform: np.ndarray  # (P,) int32 from a uniform start (-1: not run)
    converged: np.ndarray       # (P,) uint8
    energy_start: np.ndarray    # (P,) float64
    energy_end: np.ndarray      # (P,) float64
    start_blend: np.ndarray     # (P,) float64 uniform blend of the start
    edge_signal: dict = field(default_factory=dict)  # "u","v","d1","d2" in degrees


# --------------------------------------------------------------------------
# geometry


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (degrees) between unit vectors, stable for small and large angles:
    2 atan2(|a - b|, |a + b|) (one compiled pass, ``stretch_kernels``)."""
    shape = np.broadcast_shapes(a.shape, b.shape)[:-1]
    a, b = (np.ascontiguousarray(np.broadcast_to(x, shape + (3,))).reshape(-1, 3) for x in (a, b))
    return normal_angles(a, b).reshape(shape)


def _bend(nrm: np.ndarray, m: int, axis: int) -> np.ndarray:
    """Per edge of ``m`` substeps along ``axis`` of the normal samples: the
    angle (degrees) between the normal at the edge's middle and the
    normalized mean of its end normals, what linear interpolation between
    the ends misses there (0 on a great circle walked at even speed; a
    small circle bends off the chord, an uneven speed shifts along it, and
    both errors fall with the square of the texel spacing)."""
    nrm = np.moveaxis(nrm, axis, 0)
    a, c, b = nrm[0:-1:m], nrm[m // 2::m], nrm[m::m]
    shape = a.shape[:-1]
    a, c, b = (np.ascontiguousarray(x).reshape(-1, 3) for x in (a, c, b))
    return np.moveaxis(bend_angles(a, c, b).reshape(shape), 0, axis)


def _bent(S: np.ndarray, bend: np.ndarray, r: float, bend_deg: float) -> np.ndarray:
    """The edge signal in degrees, raised where the path's bend needs more
    texels than its arclength: max(S, r sqrt(bend / bend_deg))."""
    if bend_deg <= 0:
        return S
    return np.maximum(S, r * np.sqrt(np.maximum(bend, 0.0) / bend_deg))


def extruded(patches: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per patch: S(u, v) = C(u) + f(v) d (an extrusion along v: cylinders,
    extruded profiles), and the same with u and v swapped.  Its normal then
    depends on u alone, so the edge signal is one iso-line's."""
    _, lin_u, lin_v = linear_patches(patches)
    P = len(lin_u)
    off, Pw = patches["poles_offsets"], patches["poles"]
    if not P:
        return lin_v, lin_u
    E = Pw[:, :3] / Pw[:, 3:]
    nu, nv = patches["n_poles_u"].astype(np.int64), patches["n_poles_v"].astype(np.int64)
    size = np.linalg.norm(np.maximum.reduceat(E, off[:-1]) - np.minimum.reduceat(E, off[:-1]), axis=1)
    out = []
    for lin, along_v in ((lin_v, True), (lin_u, False)):
        i = np.flatnonzero(lin)
        cnt = nu[i] if along_v else nv[i]
        start = np.cumsum(cnt) - cnt
        pid = np.repeat(i, cnt)
        j = np.arange(int(cnt.sum())) - np.repeat(start, cnt)
        a = off[pid] + (2 * j if along_v else j)  # the pole at f = 0 of each line
        d = E[a + (1 if along_v else nv[pid])] - E[a]  # its translation to f = 1
        worst = np.zeros(P)
        np.maximum.at(worst, pid, np.abs(d - d[np.repeat(start, cnt)]).max(axis=1) if len(d) else np.zeros(0))
        ext = lin.copy()
        ext[i] = (worst[i] <= 1e-12 * size[i]) & (np.linalg.norm(d[start], axis=1) > 1e-9 * size[i])
        out.append(ext)
    return out[0], out[1]


def _extruded_signal(s: Surface, domain, substeps: int, n: int, along_v: bool, r: float = 1.0,
                     bend_deg: float = 0.0) -> dict:
    """``edge_signal`` of an extrusion: the normal varies along one parameter only,
    so the edges across it carry no signal and the diagonals carry the edges' own."""
    u0, u1, v0, v1 = (float(x) for x in domain)
    m = int(substeps)
    if along_v:  # normal depends on u
        nrm = surface_normals_grid(s, np.linspace(u0, u1, n * m + 1), [0.5 * (v0 + v1)])[:, 0]
    else:
        nrm = surface_normals_grid(s, [0.5 * (u0 + u1)], np.linspace(v0, v1, n * m + 1))[0]
    line = _angles(nrm[1:], nrm[:-1]).reshape(n, m).sum(axis=1)  # (n,)
    if m > 1 and bend_deg > 0:
        line = _bent(line, _bend(nrm, m, 0), r, bend_deg)
    diag = np.repeat(line[:, None], n, axis=1) if along_v else np.repeat(line[None, :], n, axis=0)
    if along_v:
        return {"u": np.repeat(line[:, None], n + 1, axis=1), "v": np.zeros((n + 1, n)), "d1": diag, "d2": diag.copy()}
    return {"u": np.zeros((n, n + 1)), "v": np.repeat(line[None, :], n + 1, axis=0), "d1": diag, "d2": diag.copy()}


def edge_signal(s: Surface, domain, substeps: int = 8, n: int = N_CELLS, r: float = 1.0,
                bend_deg: float = 0.0) -> dict:
    """Normal arclength S (degrees) along every grid edge of one patch.

    Returns ``{"u": (n, n+1), "v": (n+1, n), "d1": (n, n), "d2": (n, n)}``:
    ``u[i, j]`` is S from vertex (i, j) to (i+1, j), ``v[i, j]`` from (i, j) to
    (i, j+1), ``d1[i, j]`` from (i, j) to (i+1, j+1) and ``d2[i, j]`` from
    (i, j+1) to (i+1, j).
    """
    u0, u1, v0, v1 = (float(x) for x in domain)
    m = int(substeps)
    ug = np.linspace(u0, u1, n + 1)
    vg = np.linspace(v0, v1, n + 1)
    uf = np.linspace(u0, u1, n * m + 1)
    vf = np.linspace(v0, v1, n * m + 1)
    # diagonals: parameters (n, n, m+1)
    t = np.linspace(0.0, 1.0, m + 1)
    du, dv = (u1 - u0) / n, (v1 - v0) / n
    # the diagonals' k-th substep points are a tensor grid (u of cell i, v of cell
    # j at that substep): a grid evaluation per substep and direction gives the
    # scattered evaluation's bits with the basis made once per axis, not per point
    ks = np.arange(n)
    grids = [(uf, vg), (ug, vf)]
    for k in range(m + 1):  # substeps (9), each a whole grid
        uk = u0 + (ks + t[k]) * du
        grids += [(uk, v0 + (ks + t[k]) * dv), (uk, v0 + (ks + 1 - t[k]) * dv)]
    nu_, nv_, *diag = surface_normals_grids(s, grids)          # (nm+1, n+1, 3), (n+1, nm+1, 3)
    Su = _angles(nu_[1:], nu_[:-1]).reshape(n, m, n + 1).sum(axis=1)
    Sv = _angles(nv_[:, 1:], nv_[:, :-1]).reshape(n + 1, n, m).sum(axis=2)
    nd = np.stack([np.stack(diag[0::2], axis=2), np.stack(diag[1::2], axis=2)])  # (2, n, n, m+1, 3)
    Sd = _angles(nd[..., 1:, :], nd[..., :-1, :]).sum(axis=-1)
    if m > 1 and bend_deg > 0:
        Su = _bent(Su, _bend(nu_, m, 0), r, bend_deg)
        Sv = _bent(Sv, _bend(nv_, m, 1), r, bend_deg)
        Sd = _bent(Sd, _bend(nd, m, 3)[..., 0], r, bend_deg)
    return {"u": Su, "v": Sv, "d1": Sd[0], "d2": Sd[1]}


# --------------------------------------------------------------------------
# energy, orientation


def _edge_vectors(X: np.ndarray, diagonals: bool):
    """Edge vectors of the grid, in the layout of ``edge_signal``."""
    out = [X[:, 1:, :] - X[:, :-1, :], X[:, :, 1:] - X[:, :, :-1]]
    if diagonals:
        out.append(X[:, 1:, 1:] - X[:, :-1, :-1])
        out.append(X[:, 1:, :-1] - X[:, :-1, 1:])
    return out


def energy(X: np.ndarray, L: dict, diagonals: bool = True) -> np.ndarray:
    """E(P) per patch: X (P, 17, 17, 2), L target lengths in texels."""
    keys = ("u", "v", "d1", "d2") if diagonals else ("u", "v")
    E = np.zeros(X.shape[0])
    for vec, k in zip(_edge_vectors(X, diagonals), keys):
        E += ((np.linalg.norm(vec, axis=-1) - L[k]) ** 2).sum(axis=(1, 2))
    return E


def cell_min_cross(X: np.ndarray) -> np.ndarray:
    """Smallest corner cross product of every cell (P, 16, 16); > 0 means the
    cell is a strictly convex counter-clockwise quad."""
    c = [X[:, :-1, :-1], X[:, 1:, :-1], X[:, 1:, 1:], X[:, :-1, 1:]]  # CCW
    out = None
    for k in range(4):
        a = c[(k + 1) % 4] - c[k]
        b = c[(k - 1) % 4] - c[k]
        cr = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        out = cr if out is None else np.minimum(out, cr)
    return out


def _neighbour_targets(L: dict, diagonals: bool) -> np.ndarray:
    """Target length to each 1-ring neighbour, (P, 17, 17, 8); NaN = none."""
    P = L["u"].shape[0]
    n1 = L["u"].shape[1] + 1
    T = np.full((P, n1, n1, 8), np.nan)
    T[:, :-1, :, 0] = L["u"]
    T[:, 1:, :, 1] = L["u"]
    T[:, :, :-1, 2] = L["v"]
    T[:, :, 1:, 3] = L["v"]
    if diagonals:
        T[:, :-1, :-1, 4] = L["d1"]
        T[:, 1:, 1:, 5] = L["d1"]
        T[:, :-1, 1:, 6] = L["d2"]
        T[:, 1:, :-1, 7] = L["d2"]
    return T


def _local_targets(X, T, si, sj, n_nb):
    """Majorization minimizer mean_k(X_k + L_k e_k) for the vertices [si, sj]."""
    x = X[:, si, sj]
    acc = np.zeros_like(x)
    n = X.shape[1] - 1
    for k in range(n_nb):
        di, dj = _OFFSETS[k]
        ni = slice(si.start + di, si.stop + di, si.step)
        nj = slice(sj.start + dj, sj.stop + dj, sj.step)
        Xk = X[:, ni, nj]
        d = x - Xk
        r = np.linalg.norm(d, axis=-1, keepdims=True)
        e = np.divide(d, r, out=np.zeros_like(d), where=r > 1e-12)
        acc += Xk + T[:, si, sj, k][..., None] * e
    del n
    return acc / n_nb


def minimize(X0: np.ndarray, L: dict, *, tolerance: float = 0.1, max_sweeps: int = 2000,
             relax: float = 1.0, method: str = "gauss-seidel", diagonals: bool = True,
             active: np.ndarray | None = None, record_energy: bool = False):
    """Minimize E from X0 (P, 17, 17, 2) with the border fixed.

    Returns ``(X, sweeps (P,), converged (P,), history)``; ``history`` is a
    list of per-patch energies after each sweep when ``record_energy``.
    A patch stops (is frozen) after the first sweep in which no vertex moved
    more than ``tolerance``; that sweep is counted.
    """
    X = np.array(X0, dtype=np.float64, copy=True)
    P, n1 = X.shape[0], X.shape[1]
    n = n1 - 1
    T = _neighbour_targets(L, diagonals)
    n_nb = 8 if diagonals else 4
    act = np.ones(P, dtype=bool) if active is None else np.asarray(active, dtype=bool).copy()
    sweeps = np.zeros(P, dtype=np.int32)
    converged = ~act
    history = [energy(X, L, diagonals)] if record_energy else []
    colours = [(a, b) for a in (0, 1) for b in (0, 1)]
    for _ in range(int(max_sweeps)):
        if not act.any():
            break
        idx = np.nonzero(act)[0]
        Xa = X[idx]
        Ta = T[idx]
        move = np.zeros(len(idx))
        if method == "jacobi":
            inner = slice(1, n)
            tgt = _local_targets(Xa, Ta, inner, inner, n_nb)
            step = relax * (tgt - Xa[:, inner, inner])
            Xn = Xa.copy()
            Xn[:, inner, inner] += step
            move = np.linalg.norm(step, axis=-1).max(axis=(1, 2))
            Xa = Xn
        else:
            for a, b in colours:
                si, sj = slice(1 + a, n, 2), slice(1 + b, n, 2)
                x = Xa[:, si, sj]
                step = relax * (_local_targets(Xa, Ta, si, sj, n_nb) - x)
                scale = np.ones(x.shape[:-1])
                for _h in range(7):
                    trial = Xa.copy()
                    trial[:, si, sj] = x + scale[..., None] * step
                    cc = cell_min_cross(trial)                   # (Pa, n, n)
                    # incident cells of vertex (i, j): (i-1|i, j-1|j)
                    bad = np.zeros(x.shape[:-1], dtype=bool)
                    for ci in (-1, 0):
                        for cj in (-1, 0):
                            csi = slice(si.start + ci, si.stop + ci, 2)
                            csj = slice(sj.start + cj, sj.stop + cj, 2)
                            bad |= ~(cc[:, csi, csj] > MIN_CROSS)
                    if not bad.any():
                        break
                    scale = np.where(bad, 0.0 if _h == 5 else scale * 0.5, scale)
                Xa[:, si, sj] = x + scale[..., None] * step
                move = np.maximum(move, (np.linalg.norm(step, axis=-1) * scale).max(axis=(1, 2)))
        X[idx] = Xa
        sweeps[idx] += 1
        done = move < tolerance
        converged[idx[done]] = True
        act[idx[done]] = False
        if record_energy:
            history.append(energy(X, L, diagonals))
    return X, sweeps, converged, history


# --------------------------------------------------------------------------
# start


def uniform_grid(size: np.ndarray, n: int = N_CELLS) -> np.ndarray:
    """Uniform parametrization (P, n+1, n+1, 2) of textures ``size`` (P, 2)."""
    t = np.linspace(0.0, 1.0, n + 1)
    W = (size[:, 0] - 1).astype(np.float64)[:, None, None]
    H = (size[:, 1] - 1).astype(np.float64)[:, None, None]
    X = np.empty((len(size), n + 1, n + 1, 2))
    X[..., 0] = t[None, :, None] * W
    X[..., 1] = t[None, None, :] * H
    return X


def start_parametrization(Su: np.ndarray, Sv: np.ndarray, size: np.ndarray, tiny: float):
    """1D signal-stretch start, blended with uniform until fold-free.

    Su (P, n, n+1), Sv (P, n+1, n) in degrees.  Returns (X, blend (P,)).
    """
    P, n = Su.shape[0], Su.shape[1]
    U = uniform_grid(size, n)
    cu = np.concatenate([np.zeros((P, 1, n + 1)), np.cumsum(Su, axis=1)], axis=1)  # (P, n+1, n+1)
    cv = np.concatenate([np.zeros((P, n + 1, 1)), np.cumsum(Sv, axis=2)], axis=2)
    tu, tv = cu[:, -1:, :], cv[:, :, -1:]
    ru = np.divide(cu, tu, out=np.zeros_like(cu), where=tu > tiny)
    rv = np.divide(cv, tv, out=np.zeros_like(cv), where=tv > tiny)
    lin = np.linspace(0.0, 1.0, n + 1)
    ru = np.where(tu > tiny, ru, lin[None, :, None])
    rv = np.where(tv > tiny, rv, lin[None, None, :])
    S = np.empty_like(U)
    S[..., 0] = ru * (size[:, 0] - 1)[:, None, None]
    S[..., 1] = rv * (size[:, 1] - 1)[:, None, None]
    X = U.copy()
    blend = np.ones(P)
    todo = np.ones(P, dtype=bool)
    for lam in _BLENDS:
        cand = (1 - lam) * S + lam * U
        ok = todo & (cell_min_cross(cand) > MIN_CROSS).all(axis=(1, 2))
        X[ok] = cand[ok]
        blend[ok] = lam
        todo &= ~ok
    return X, blend


# --------------------------------------------------------------------------
# main


def stretch(patches: dict, options: StretchOptions = StretchOptions()) -> StretchResult:
    """Signal-stretch parametrizations of every patch of a read-style
    ``patches`` group (needs degree_u/v, n_poles_u/v, knots_u/v(+_offsets),
    poles(+_offsets), reversed, domain)."""
    options.validate()
    n = N_CELLS
    P = len(patches["degree_u"])
    r = float(options.resolution)
    sig = {"u": np.zeros((P, n, n + 1)), "v": np.zeros((P, n + 1, n)),
           "d1": np.zeros((P, n, n)), "d2": np.zeros((P, n, n))}
    affine = linear_patches(patches)[0]  # one normal: no signal, in closed form
    ext_v, ext_u = extruded(patches)
    for i in np.flatnonzero(~affine):  # inherent: every patch has its own basis
        s = patch_surface(patches, i)
        if ext_v[i] or ext_u[i]:
            e = _extruded_signal(s, patches["domain"][i], options.substeps, n, bool(ext_v[i]), r, options.bend_deg)
        else:
            e = edge_signal(s, patches["domain"][i], options.substeps, n, r, options.bend_deg)
        for k in sig:
            sig[k][i] = e[k]
    for k in sig:  # round-off of the arclength sums must not flip sizes
        sig[k] = np.where(np.isfinite(sig[k]), np.maximum(sig[k], 0.0), 0.0)
    s_umax = sig["u"].sum(axis=1).max(axis=1) if P else np.zeros(0)
    s_vmax = sig["v"].sum(axis=2).max(axis=1) if P else np.zeros(0)
    flat = (s_umax < options.flat_deg) & (s_vmax < options.flat_deg)
    # 1e-9 guards ceil against arclengths landing a hair above a multiple of r
    w = np.ceil(s_umax / r - 1e-9).astype(np.int64) + 1
    h = np.ceil(s_vmax / r - 1e-9).astype(np.int64) + 1
    size = np.stack([np.clip(w, 2, options.max_texels), np.clip(h, 2, options.max_texels)], axis=1)
    size[flat] = 2
    size = size.astype(np.int32)
    L = {k: v / r for k, v in sig.items()}
    tiny = max(options.flat_deg, 1e-9)
    X0, blend = start_parametrization(sig["u"], sig["v"], size, tiny)
    U0 = uniform_grid(size, n)
    X0[flat] = U0[flat]
    blend[flat] = 1.0
    kw = dict(tolerance=options.tolerance, max_sweeps=options.max_sweeps, relax=options.relax,
              method=options.method, diagonals=options.diagonals)
    X, sweeps, conv, _ = minimize(X0, L, active=~flat, **kw)
    if options.uniform_start:
        _, sweeps_u, _, _ = minimize(U0, L, active=~flat, **kw)
    else:
        sweeps_u = np.full(P, -1, dtype=np.int32)
    return StretchResult(
        grid=X, size=size, s_max=np.stack([s_umax, s_vmax], axis=1).reshape(P, 2),
        flat=flat.astype(np.uint8), sweeps=sweeps, sweeps_uniform=sweeps_u.astype(np.int32),
        converged=conv.astype(np.uint8), energy_start=energy(X0, L, options.diagonals),
        energy_end=energy(X, L, options.diagonals), start_blend=blend, edge_signal=sig)


# --------------------------------------------------------------------------
# the stage

STRETCH_KEYS = ("grid", "size", "s_max", "flat", "sweeps", "sweeps_uniform", "converged",
                "energy_start", "energy_end", "start_blend")


def uniform_sweeps(sweeps_uniform: np.ndarray, curved: np.ndarray) -> float | None:
    """Mean sweeps from the uniform start over the curved patches; None when not run (-1)."""
    ran = curved & (sweeps_uniform >= 0)
    if not curved.any():
        return 0.0
    return float(sweeps_uniform[ran].mean()) if ran.any() else None


def stretch_stats(st: dict) -> dict:
    nf = st["flat"] == 0
    size = st["size"].astype(np.int64)
    return {
        "patches": int(len(size)),
        "flat_patches": int((~nf).sum()),
        "texels": int((size[:, 0] * size[:, 1]).sum()),
        "sweeps_stretch_start": float(st["sweeps"][nf].mean()) if nf.any() else 0.0,
        "sweeps_uniform_start": uniform_sweeps(st["sweeps_uniform"], nf),
        "not_converged": int((st["converged"] == 0).sum()),
    }


def _stretch_chunk(geo, extra, options):
    res = stretch(geo, options)
    return {k: getattr(res, k) for k in STRETCH_KEYS}


def _split(st, geo):
    return [{k: v[j] for k, v in st.items()} for j in range(len(geo["degree_u"]))]


def _merge(per_patch):
    return {k: np.stack([d[k] for d in per_patch]) for k in STRETCH_KEYS}


def run(inputs: dict, options: StretchOptions, ctx=None) -> StageData:
    """Stretch every patch of the read stage's result (per patch: cached and spread by ``ctx``)."""
    rd = inputs["read"]
    geo = Patches.of(rd.groups["patches"])
    st = map_patches("stretch", _stretch_chunk, geo, {}, options, ctx, _split, _merge)
    texels = int(st["size"].astype(np.int64).prod(axis=1).sum())
    if texels > options.max_total_texels:  # before texfit and the atlas, whose work grows with texels
        raise OptionsError(f"stretch: --resolution {options.resolution:g} deg needs {texels:,} texels, more than "
                           f"stretch.max_total_texels {options.max_total_texels:,} (use a coarser resolution or "
                           f"--set stretch.max_total_texels=N)")
    groups = dict(carried_forward(rd.groups), patches=geo, stretch=st)
    return StageData(groups, {"resolution_deg": float(options.resolution), "stats": stretch_stats(st)})


def stats(data: StageData) -> dict:
    return data.attrs["stats"]


STAGE = Stage(name="stretch", schema="nmcompile.stretch", inputs=("read",), options=StretchOptions, run=run,
              stats=stats, help="Signal-stretch parametrization of every patch's normal map.")
