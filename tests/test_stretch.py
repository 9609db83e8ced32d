"""stretch stage: the signal-stretch grid parametrization (DESIGN.md).

Default run: analytic patches, and the models of tests/_normalmaps.py
(freeform shared models, one mechanical model with planes, the samples;
large ones cut to a deterministic patch subset).  ``-m slow``: every good
shared model, all patches, both resolutions.  ``pytest -s`` prints the
measured figures.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from _normalmaps import DEFAULT_MODELS, SLOW_MODELS, analytic_patches, run
from nmcompile.errors import OptionsError
from nmcompile.stretch import (MIN_CROSS, StretchOptions, cell_min_cross, edge_signal, energy, minimize,
                               patch_surface, start_parametrization, stretch, uniform_grid)


def _check_result(p, r, resolution):
    """Every guarantee of the stage on one result."""
    P = len(p["degree_u"])
    n = 16
    assert r.grid.shape == (P, 17, 17, 2) and np.isfinite(r.grid).all()
    # positive orientation of every grid cell (strictly convex CCW quads)
    assert (cell_min_cross(r.grid) > 0).all()
    # the border is on the rectangle [0, W-1] x [0, H-1], corners at the corners
    W1 = (r.size[:, 0] - 1)[:, None].astype(float)
    H1 = (r.size[:, 1] - 1)[:, None].astype(float)
    assert np.allclose(r.grid[:, 0, :, 0], 0) and np.allclose(r.grid[:, n, :, 0], W1)
    assert np.allclose(r.grid[:, :, 0, 1], 0) and np.allclose(r.grid[:, :, n, 1], H1)
    # texture size from S: max(2, ceil(S/r) + 1) (flat: 2 x 2)
    sz = np.maximum(2, np.ceil(r.s_max / resolution - 1e-9).astype(int) + 1)
    sz[r.flat == 1] = 2
    assert np.array_equal(r.size, np.minimum(sz, StretchOptions().max_texels))
    # convergence: every patch reached the criterion; sweeps recorded
    nf = r.flat == 0
    assert r.converged.all()
    assert (r.sweeps[nf] >= 1).all() and (r.sweeps[~nf] == 0).all()
    assert (r.sweeps_uniform[nf] >= 1).all()
    # the energy never increased overall
    assert (r.energy_end <= r.energy_start * (1 + 1e-12) + 1e-12).all()
    # flat patches: uniform parametrization
    if (~nf).any():
        U = uniform_grid(r.size[~nf])
        assert np.allclose(r.grid[~nf], U)


# --------------------------------------------------------------------------
# analytic patches


def test_analytic_sizes_and_signal():
    g, f = analytic_patches()
    r = stretch(g, StretchOptions(resolution=11.25))
    _check_result(g, r, 11.25)
    # plane: flat, 2x2, uniform, no sweeps
    i = f["plane"]
    assert r.flat[i] == 1 and tuple(r.size[i]) == (2, 2) and r.sweeps[i] == 0
    # cylinder, on the paper's signal (the arclength alone, bend_deg=0):
    # every row turns 90 degrees, columns 0
    r0 = stretch(g, StretchOptions(resolution=11.25, bend_deg=0))
    _check_result(g, r0, 11.25)
    i = f["cylinder"]
    assert abs(r0.s_max[i, 0] - 90.0) < 0.05 and r0.s_max[i, 1] < 1e-6
    assert tuple(r0.size[i]) == (9, 2)
    rows = r0.edge_signal["u"][i].sum(axis=0)
    assert np.allclose(rows, 90.0, atol=0.05)
    # by default its rational arcs' uneven speed adds a little signal (a texel)
    assert 90.0 <= r.s_max[i, 0] < 91.0 and r.s_max[i, 1] < 1e-6 and tuple(r.size[i]) in ((9, 2), (10, 2))
    # the start (and result) spreads the angle evenly: vertex x ~ angle / r
    S = patch_surface(g, i)
    from nmcompile.nurbs import surface_normals
    ug = np.linspace(0, 1, 17)
    nrm = surface_normals(S, ug, np.zeros(17))
    ang = np.degrees(np.arctan2(nrm[:, 1], nrm[:, 0]))
    assert np.abs(r0.grid[i, :, 0, 0] - ang / 11.25).max() < 0.05
    # sphere zone: 90 degrees along the equator and every meridian (great
    # circles); the parallels off the equator are small circles, whose bend
    # raises their signal (bend_deg) far more than the arcs' uneven speed
    i = f["sphere"]
    assert 90.0 <= r.s_max[i, 1] < 91.0 and r.s_max[i, 0] > 95.0 and r.size[i, 0] > r.size[i, 1]
    rows = r.edge_signal["u"][i].sum(axis=0)
    assert rows[8] < 91.0 and (rows[[0, -1]] > rows[8] + 5).all()  # equator; latitude +-45
    # the paper's signal: 9 x 9 texels, 17 x 17 at 5.625
    assert abs(r0.s_max[i, 0] - 90.0) < 0.05 and abs(r0.s_max[i, 1] - 90.0) < 0.05
    assert tuple(r0.size[i]) == (9, 9)
    r2 = stretch(g, StretchOptions(resolution=5.625, bend_deg=0))
    assert tuple(r2.size[f["sphere"]]) == (17, 17) and tuple(r2.size[f["plane"]]) == (2, 2)


def test_no_division_by_zero_on_degenerate_signal():
    """A cylinder has S = 0 along every column: uniform there, no NaN."""
    g, f = analytic_patches()
    with np.errstate(all="raise"):
        r = stretch(g, StretchOptions())
    assert np.isfinite(r.grid).all()
    i = f["cylinder"]
    assert np.allclose(r.grid[i, :, :, 1], np.linspace(0, 1, 17)[None, :] * (r.size[i, 1] - 1), atol=1e-4)


def test_options_validated():
    for kw, word in ((dict(resolution=0), "resolution"), (dict(resolution=float("nan")), "resolution"),
                     (dict(tolerance=-1), "tolerance"), (dict(relax=2.0), "relax"),
                     (dict(method="cg"), "method"), (dict(max_texels=1), "max_texels")):
        with pytest.raises(OptionsError, match=f"^stretch: {word}"):
            stretch(analytic_patches()[0], StretchOptions(**kw))


# --------------------------------------------------------------------------
# real models


@pytest.mark.parametrize("name", DEFAULT_MODELS)
def test_real_models(read_model, name):
    c = run(read_model, name)
    _check_result(c["patches"], c["stretch"], 11.25)
    r = c["stretch"]
    nf = r.flat == 0
    print(f"\n{name}: {len(nf)} patches ({(~nf).sum()} flat), sweeps {r.sweeps[nf].mean():.2f} from the "
          f"stretch start, {r.sweeps_uniform[nf].mean():.2f} from uniform; max {r.sweeps.max()}")


@pytest.mark.parametrize("name", DEFAULT_MODELS[:2])
def test_energy_monotone_and_criterion(read_model, name):
    """Energy after every sweep never increases; one more sweep from the
    result moves no vertex by 0.1 texel or more; the border stays put."""
    c = run(read_model, name)
    p, r = c["patches"], c["stretch"]
    opts = StretchOptions()
    L = {k: v / opts.resolution for k, v in r.edge_signal.items()}
    X0, _ = start_parametrization(r.edge_signal["u"], r.edge_signal["v"], r.size, opts.flat_deg)
    nf = r.flat == 0
    X, sweeps, conv, hist = minimize(X0[nf], {k: v[nf] for k, v in L.items()}, record_energy=True)
    H = np.array(hist)
    assert (np.diff(H, axis=0) <= 1e-9 * (1 + H[:-1])).all()
    assert np.array_equal(sweeps, r.sweeps[nf]) and np.allclose(X, r.grid[nf])
    # border fixed: equal to the start's border
    for sl in (np.s_[:, 0], np.s_[:, -1], np.s_[:, :, 0], np.s_[:, :, -1]):
        assert np.array_equal(X[sl], X0[nf][sl])
    # the criterion: one more sweep moves nothing by >= 0.1 texel on the
    # paper's signal; with bend_deg's raised edge targets, which no grid
    # meets all at once, one more sweep moved up to 0.18 texel (race car
    # nose, 2 of 51 patches)
    X2, _, _, _ = minimize(X, {k: v[nf] for k, v in L.items()}, max_sweeps=1)
    assert np.linalg.norm(X2 - X, axis=-1).max() < 2.5 * opts.tolerance
    assert (cell_min_cross(X2) > MIN_CROSS).all()
    p0 = stretch(p, StretchOptions(bend_deg=0))
    L0 = {k: v / opts.resolution for k, v in p0.edge_signal.items()}
    nf0 = p0.flat == 0
    X3, _, _, _ = minimize(p0.grid[nf0], {k: v[nf0] for k, v in L0.items()}, max_sweeps=1)
    assert np.linalg.norm(X3 - p0.grid[nf0], axis=-1).max() < opts.tolerance


def test_plane_patches_of_a_mechanical_model(read_model):
    """Every plane of a real model is flat: 2x2 texels, uniform, 0 sweeps;
    every curved patch is not."""
    from _normalmaps import DEFAULT_MAX_PATCHES, pick_patches

    name = "as1_assembly_pythonocc.stp"
    c = run(read_model, name)
    r = c["stretch"]
    g = read_model(name).groups["patches"]
    idx = pick_patches(g, DEFAULT_MAX_PATCHES)
    planes = np.array([str(g["surface_type"][j]) == "Plane" for j in idx])
    assert planes.any() and (~planes).any()
    assert (r.flat[planes] == 1).all() and (r.size[planes] == 2).all() and (r.sweeps[planes] == 0).all()
    assert (r.flat[~planes] == 0).all()


def test_deterministic(read_model):
    name = DEFAULT_MODELS[0]
    c = run(read_model, name)
    r2 = stretch(c["patches"], StretchOptions())
    r1 = c["stretch"]
    for k in ("grid", "size", "sweeps", "sweeps_uniform", "s_max"):
        a, b = getattr(r1, k), getattr(r2, k)
        assert hashlib.sha256(a.tobytes()).hexdigest() == hashlib.sha256(b.tobytes()).hexdigest(), k


def test_substeps_converge(read_model):
    """S from 8 normal steps per edge (default) is within 1.5 % (measured
    0.9 %) of S from 64 steps on the first real model."""
    c = run(read_model, DEFAULT_MODELS[0])
    p = c["patches"]
    for i in range(0, len(p["degree_u"]), 7):
        s = patch_surface(p, i)
        a = edge_signal(s, p["domain"][i], 8)["u"].sum(axis=0).max()
        b = edge_signal(s, p["domain"][i], 64)["u"].sum(axis=0).max()
        assert abs(a - b) <= 0.015 * b + 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [11.25, 5.625])
@pytest.mark.parametrize("name", DEFAULT_MODELS + SLOW_MODELS)
def test_all_models_full(read_model, name, resolution):
    c = run(read_model, name, resolution, full=True)
    _check_result(c["patches"], c["stretch"], resolution)


def test_compiled_angles_are_the_numpy_expressions_with_libm_atan2(read_model):
    """``stretch_kernels`` replaced the numpy angle and bend expressions of
    the edge signal.  Its bits must be theirs with the C library's atan2
    (numpy's arctan2 is the CPU's: SVML on AVX-512, within 1 ulp of libm),
    so they do not change with numpy's dispatch; and within 2 ulp of numpy's.  On
    the normal grids of every wheel rim patch, neighbours and substep ends,
    plus equal, opposite, zero and NaN rows."""
    import math

    from nmcompile import stretch_kernels as ks
    from nmcompile.nurbs import surface_normals_grid

    libm_atan2 = np.frompyfunc(math.atan2, 2, 1)

    def angles(a, b, atan2):
        t = atan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1)).astype(np.float64)
        return np.degrees(2.0 * t)

    def bends(a, c, b, atan2):
        with np.errstate(invalid="ignore"):
            h = a + b
            h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
            return angles(c, h, atan2)

    g = read_model("wheel_rim.step").groups["patches"]
    odd = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 0], [np.nan, 0, 0], [0, 1.0, 0]])
    checked = 0
    for i in range(len(g["degree_u"])):
        s = patch_surface(g, i)
        u0, u1, v0, v1 = s.domain
        n = surface_normals_grid(s, np.linspace(u0, u1, 33), np.linspace(v0, v1, 9)).reshape(-1, 3)
        if i == 0:
            n = np.concatenate([odd, odd[::-1], odd[[0, 0, 2, 3, 1]], n])
        a, c, b = n[:-8], n[4:-4], n[8:]
        for got, want, near in ((ks.normal_angles(a, b), angles(a, b, libm_atan2), angles(a, b, np.arctan2)),
                                (ks.bend_angles(a, c, b), bends(a, c, b, libm_atan2), bends(a, c, b, np.arctan2))):
            assert np.array_equal(got, want, equal_nan=True), f"patch {i}: not the libm expression's bits"
            ok = np.isfinite(near)
            assert np.array_equal(np.isfinite(got), ok)
            assert np.all(np.abs(got[ok] - near[ok]) <= 2 * np.spacing(np.abs(near[ok]))), f"patch {i}"
        checked += len(a)
    assert checked > 10_000
