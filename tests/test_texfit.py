"""texfit stage: NURBS texture surfaces fitted to the grid parametrization."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from _normalmaps import DEFAULT_MODELS, SLOW_MODELS, analytic_patches, run_texfit
from nmcompile.errors import OptionsError
from nmcompile.nurbs import surface_derivs, surface_derivs_grid
from nmcompile.model import patch_surface
from nmcompile.stretch import StretchOptions, stretch
from nmcompile.texfit import TexfitOptions, grid_lookup, texfit, texture_surface

# measured bounds (pytest -s prints the figures): the fit follows the grid
# to a fraction of a texel where it is not blended towards uniform (the
# propeller's blades have the most blended fits: 7 of 22 patches)
FIT_RMS_BOUND = 0.5        # texels, mean RMS over a model's unblended patches
BORDER_BOUND = 0.05        # texels at 11.25 deg/texel, t on the domain border vs its side; a texel
                           # is half as wide at 5.625, so the same fit is twice the texels there
                           # (wheel rim at 5.625: 0.052)


def _check(p, r, f, resolution: float = 11.25):
    P = len(p["degree_u"])
    assert f.tex_poles.dtype == np.float32 and f.tex_poles.shape == (int(p["poles_offsets"][-1]), 2)
    assert np.isfinite(f.tex_poles).all()
    assert np.array_equal(f.bytes_nurbs, np.diff(p["poles_offsets"]) * 8)
    # no fold: positive Jacobian on the check samples
    assert (f.min_jacobian > 0).all()
    # t reproduces the grid within the measured bound; border on the rectangle
    pure = f.blend == 0
    assert pure.mean() > 0.6
    assert float(f.rms_error[pure].mean()) < FIT_RMS_BOUND
    assert (f.border_error < BORDER_BOUND * max(1.0, 11.25 / resolution)).all()
    # an independent re-evaluation of the stored float32 fit at random points
    rng = np.random.default_rng(0)
    off = p["poles_offsets"]
    for i in rng.choice(P, size=min(P, 8), replace=False):
        s = patch_surface(p, i)
        d = p["domain"][i]
        T = f.tex_poles[off[i]:off[i + 1]].astype(float).reshape(s.shape[0], s.shape[1], 2)
        u = rng.uniform(d[0], d[1], 200)
        v = rng.uniform(d[2], d[3], 200)
        t = surface_derivs(texture_surface(s, T), u, v, 0)[0, 0][:, :2] * (r.size[i] - 1)
        g = grid_lookup(r.grid[i], d, u, v)
        assert np.linalg.norm(t - g, axis=-1).max() <= f.max_error[i] * 1.5 + 0.05


def test_reproduces_what_it_can_represent(read_model):
    """A bilinear map of (u, v) is in the space of every non-rational patch
    of degree >= 1: the fit reproduces it to rounding (float32)."""
    c = run_texfit(read_model, DEFAULT_MODELS[0])
    p = c["patches"]
    nonrat = np.nonzero(p["rational"] == 0)[0][:12]
    assert len(nonrat)
    rng = np.random.default_rng(1)
    for i in nonrat:
        d = p["domain"][i]
        size = np.array([9, 7])
        a = np.linspace(0, 1, 17)
        A, B = np.meshgrid(a, a, indexing="ij")
        k = rng.uniform(-0.2, 0.2)
        grid = np.stack([(A + k * A * B) * 8, (B + 0.1 * A * B) * 6], axis=-1) / np.array([1 + k, 1.1])
        sub = {kk: vv for kk, vv in p.items()}
        f = texfit({kk: (vv[i:i + 1] if kk in ("degree_u", "degree_v", "n_poles_u", "n_poles_v", "domain",
                                               "reversed", "rational") else vv) for kk, vv in sub.items()}
                   | _single(p, i), grid[None], size[None])
        assert f.max_error[0] < 1e-4 and f.vertex_error[0] < 1e-4, (i, f.max_error[0])


def _single(p, i):
    out = {}
    for k in ("knots_u", "knots_v", "poles"):
        off = p[f"{k}_offsets"]
        out[k] = p[k][off[i]:off[i + 1]]
        out[f"{k}_offsets"] = np.array([0, off[i + 1] - off[i]], dtype=np.int64)
    for k in ("degree_u", "degree_v", "n_poles_u", "n_poles_v", "domain", "reversed", "rational"):
        out[k] = p[k][i:i + 1]
    return out


def test_analytic():
    g, _ = analytic_patches()
    r = stretch(g, StretchOptions())
    f = texfit(g, r.grid, r.size)
    _check(g, r, f)
    assert f.max_error[0] < 1e-9          # plane: uniform grid, bilinear patch


@pytest.mark.parametrize("name", DEFAULT_MODELS)
def test_real_models(read_model, name):
    c = run_texfit(read_model, name)
    p, r, f = c["patches"], c["stretch"], c["texfit"]
    _check(p, r, f)
    print(f"\n{name}: fit max {f.max_error.max():.3f} texels, mean RMS {f.rms_error.mean():.3f}, "
          f"blended {(f.blend > 0).sum()}/{len(f.blend)}, border {f.border_error.max():.4f}, "
          f"bytes/patch {f.bytes_nurbs.mean():.0f} (grid 2312)")


def test_deterministic(read_model):
    c = run_texfit(read_model, DEFAULT_MODELS[0])
    f2 = texfit(c["patches"], c["stretch"].grid, c["stretch"].size)
    assert hashlib.sha256(f2.tex_poles.tobytes()).digest() == hashlib.sha256(c["texfit"].tex_poles.tobytes()).digest()


def test_options_validated():
    g, _ = analytic_patches()
    r = stretch(g, StretchOptions())
    for kw, word in ((dict(min_samples=1), "min_samples"), (dict(border_weight=0), "border_weight"),
                     (dict(regularization=-1), "regularization")):
        with pytest.raises(OptionsError, match=f"^texfit: {word}"):
            texfit(g, r.grid, r.size, TexfitOptions(**kw))


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [11.25, 5.625])
@pytest.mark.parametrize("name", DEFAULT_MODELS + SLOW_MODELS)
def test_all_models_full(read_model, name, resolution):
    c = run_texfit(read_model, name, resolution, full=True)
    _check(c["patches"], c["stretch"], c["texfit"], resolution)


def test_compiled_grid_lookup_is_the_numpy_one(read_model):
    """``grid_lookup_grid`` (compiled, on a tensor grid of parameters) gives
    ``grid_lookup``'s bits on real stretch grids, at the fit's and the
    check's parameters and at parameters past the domain (clamped)."""
    from nmcompile.texfit import _check_params, grid_lookup_grid, sample_params

    c = run_texfit(read_model, DEFAULT_MODELS[0])
    p, r = c["patches"], c["stretch"]
    for i in range(0, len(p["degree_u"]), 5):
        d = p["domain"][i]
        s = patch_surface(p, i)
        us, vs = sample_params(s, d, TexfitOptions())
        for a, b in ((us, vs), (_check_params(d[0], d[1], 65), _check_params(d[2], d[3], 65)),
                     (np.linspace(d[0] - 1, d[1] + 1, 9), np.linspace(d[2] - 1, d[3] + 1, 7))):
            ref = grid_lookup(r.grid[i], d, a[:, None], b[None, :])
            assert np.array_equal(grid_lookup_grid(r.grid[i], d, a, b), ref), i
