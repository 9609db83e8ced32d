"""Bounding spheres of the pack stage enclose the trimmed patch, and are tight.

``nmcompile.pack.bounding_spheres`` bounds the surface over the trim's
parameter box by the poles of that sub-patch (knot insertion) and the
Seam Graph loop points; the previewer uses ``patches/bounding_sphere``
as it is.
"""

from __future__ import annotations

import numpy as np
import pytest

from nmcompile.artifact import read_artifact
from nmcompile.pack_codec import read_pack
from nmcompile.model import Patches
from nmcompile.nurbs import Curve, curve_points, surface_points_grid
from nmcompile.pack import _restriction, bounding_spheres


def _loop_rows(seam):
    """Per loop row: its patch, (u, v) and 3D position."""
    lp = seam["loops"]
    patch = lp["patch"][np.repeat(np.arange(len(lp["patch"])), np.diff(lp["row_offsets"]))]
    return patch, seam["incidences"]["uv"][lp["row"]], seam["points"]["position"][lp["row_point"]]


@pytest.mark.parametrize("name,n", [("wheel_rim.step", 32), ("filleted_part.step", 32), ("surface_soup.iges", 64),
                                    pytest.param("car_body.step", 64, marks=pytest.mark.slow)])
def test_spheres_enclose_the_trimmed_patch(compiled, name, n):
    """Every loop point and an n x n grid of the surface over the loops'
    parameter box (the previewer's own geometry, from the float32 control
    points: small patches far from the origin test the rounding margin)
    lies inside the pack's sphere; no sphere is larger than the
    control-point sphere and some are much smaller."""
    g = read_pack(compiled(name)).groups  # positions and UV as the previewer decodes them
    p = Patches(g["patches"])
    seam = {k: g[f"seamgraph/{k}"] for k in ("loops", "incidences", "points")}
    sph = p["bounding_sphere"]
    row_patch, uv, xyz = _loop_rows(seam)
    worst = 0.0
    for i in range(p.n_patches):
        m = row_patch == i
        lo, hi = uv[m].min(0), uv[m].max(0)
        grid = surface_points_grid(p.surface(i), np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
        X = np.concatenate([xyz[m], grid.reshape(-1, 3)])
        worst = max(worst, float((np.linalg.norm(X - sph[i, :3], axis=1) / sph[i, 3]).max()))
    assert worst <= 1.0, worst
    cp = p["control_points"][:, :3].astype(np.float64)
    off = p["poles_offsets"]
    pole_r = np.array([np.linalg.norm(cp[off[i]:off[i + 1]] - 0.5 * (cp[off[i]:off[i + 1]].min(0)
                                                                        + cp[off[i]:off[i + 1]].max(0)), axis=1).max()
                       for i in range(p.n_patches)])
    # never larger than the control-point sphere, except to hold loop points off the surface:
    # sewn (the gap) and quantized (sqrt(3)/2 position grid steps, pack_codec)
    step = read_artifact(compiled(name)).attrs["seamgraph/points/position_step_mm"]
    slack = float(np.max(g["seamgraph/incidences"]["gap_mm"], initial=0.0)) + np.sqrt(3) / 2 * step
    assert np.all(sph[:, 3] <= pole_r * (1 + 1e-5) + 2.0 ** -21 * np.linalg.norm(sph, axis=1) + slack)
    if name == "wheel_rim.step":
        assert np.sum(sph[:, 3] < 0.7 * pole_r) >= 10


def _seam_of_square(lo, hi):
    """Seam Graph groups with one patch and one square loop over [lo, hi]^2."""
    uv = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], float)
    return dict(loops=dict(patch=np.zeros(1, np.int32), row_offsets=np.array([0, 4]), row=np.arange(4),
                           row_point=np.arange(4)),
                incidences=dict(uv=uv), points=dict(position=np.column_stack([uv, np.zeros(4)])))


def _patch(degree, knots, Pw, domain):
    nu, nv = Pw.shape[:2]
    return dict(degree_u=np.array([degree]), degree_v=np.array([degree]), n_poles_u=np.array([nu]),
                n_poles_v=np.array([nv]), knots_u=knots, knots_u_offsets=np.array([0, len(knots)]), knots_v=knots,
                knots_v_offsets=np.array([0, len(knots)]), poles=Pw.reshape(-1, 4),
                poles_offsets=np.array([0, nu * nv]), reversed=np.zeros(1, np.uint8), domain=np.array([domain]))


def test_plane_with_a_huge_untrimmed_extent():
    """A plane converted as +-1000 mm, trimmed to a 2 mm square: the sphere
    is the square's (plus 1 %), not the control points' (1414 mm)."""
    x = np.array([-1000.0, 1000.0])
    X, Y = np.meshgrid(x, x, indexing="ij")
    Pw = np.stack([X, Y, np.zeros_like(X), np.ones_like(X)], axis=-1)
    s = bounding_spheres(_patch(1, np.array([-1000.0, -1000, 1000, 1000]), Pw, [-1, 1, -1, 1]), _seam_of_square(-1, 1))
    assert np.allclose(s[0, :3], 0, atol=1e-9)
    assert np.sqrt(2) <= s[0, 3] <= 1.011 * np.sqrt(2)


def test_restriction_is_exact_and_its_hull_holds_the_curve():
    """The restricted, refined poles define the same curve over [a, b]
    (random degrees, knots with multiplicities, clamped or not, rational),
    and the curve stays inside their box."""
    rng = np.random.default_rng(7)
    done = 0
    for _ in range(400):
        p = int(rng.integers(1, 6))
        n = int(rng.integers(p + 1, p + 8))
        inner = np.sort(rng.choice(np.round(rng.random(4), 2), n - p - 1))
        if rng.random() < 0.5:
            U = np.r_[[0.0] * (p + 1), inner, [1.0] * (p + 1)]
        else:
            U = np.r_[np.sort(rng.uniform(-0.5, 0, p + 1)), inner, np.sort(rng.uniform(1, 1.5, p + 1))]
        if not U[n] > U[p] or np.unique(U[1:-1], return_counts=True)[1].max() > p:
            continue
        w = rng.uniform(0.3, 2.0, n)
        Pw = np.column_stack([rng.random((n, 3)) * w[:, None], w])
        a, b = np.sort(rng.uniform(U[p], U[n], 2))
        if rng.random() < 0.3:
            a = float(rng.choice(U[p:n + 1]))
        if rng.random() < 0.3:
            b = U[n]
        if not b > a:
            continue
        Q = _restriction(U, p, a, b, 8) @ Pw
        t = np.linspace(a, b, 101)
        C = curve_points(Curve(p, U, Pw), t)
        # the restricted curve: a and b have multiplicity p, 7 knots between
        inner_r = np.linspace(a, b, 9)[1:-1]
        Ur = np.sort(np.r_[[a] * (p + 1), U[(U > a) & (U < b)],
                           inner_r[~np.isin(inner_r, U)], [b] * (p + 1)])
        assert np.allclose(curve_points(Curve(p, Ur, Q), t), C, atol=1e-10)
        X = Q[:, :3] / Q[:, 3:]
        assert np.all(C >= X.min(0) - 1e-12) and np.all(C <= X.max(0) + 1e-12)
        done += 1
    assert done > 200
