"""atlas stage: bake, pack with gutters, index map, SAE; CLI chain and export."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from _normalmaps import DEFAULT_MODELS, SLOW_MODELS, analytic_patches, run_atlas
from conftest import model_path
from nmcompile.atlas import AtlasOptions, atlas, bake_patch
from nmcompile.errors import OptionsError
from nmcompile.nurbs import surface_derivs, surface_normals
from nmcompile.sae import QUANT_BOUND_DEG, angle_deg, bilinear, normal_table, quantize
from nmcompile.model import patch_surface
from nmcompile.stretch import StretchOptions, stretch
from nmcompile.texfit import texfit, texture_surface

SAE_MAX_DEG = 6.0          # sane range at 11.25 deg per texel (paper: 2.75 .. 4.85)
HALF16 = 0.06              # degrees: float16 rounding of a unit normal (measured < 0.03)


def _check(p, r, f, a, dense_patches=6):
    P = len(p["degree_u"])
    g = AtlasOptions().gutter
    AH, AW = a.normals.shape[:2]
    assert AW == 1024 and a.normals.dtype == np.float16 and a.index_map.dtype == np.uint16
    # rectangles: sizes from stretch; gutters included they never overlap
    assert np.array_equal(a.rects[:, 2:], r.size)
    x0, y0, W, H = (a.rects[:, k].astype(int) for k in range(4))
    assert (x0 - g >= 0).all() and (x0 + W + g <= AW).all() and (y0 - g >= 0).all() and (y0 + H + g <= AH).all()
    paint = np.zeros((AH, AW), dtype=np.int64)
    for i in range(P):
        paint[y0[i] - g:y0[i] + H[i] + g, x0[i] - g:x0[i] + W[i] + g] += 1
    assert paint.max() == 1                                   # no overlap
    assert ((paint == 1) == (a.owner >= 0)).all()
    util = (W * H).sum() / (AH * AW)
    assert abs(util - a.utilization) < 1e-12 and 0 < util <= 1
    # gutters: bilinear lookups anywhere in [-g, W-1+g) read only the patch's
    # texels and equal the clamp-to-edge lookup
    rng = np.random.default_rng(0)
    for i in range(P):
        X = rng.uniform(-g, W[i] - 1 + g - 1e-9, 64)
        Y = rng.uniform(-g, H[i] - 1 + g - 1e-9, 64)
        X[:4] = [-g, W[i] - 1 + g - 1e-9, -g, W[i] - 1]
        Y[:4] = [-g, H[i] - 1 + g - 1e-9, H[i] - 1, -g]
        xs, ys = x0[i] + X, y0[i] + Y
        for xx in (np.floor(xs).astype(int), np.floor(xs).astype(int) + 1):
            for yy in (np.floor(ys).astype(int), np.floor(ys).astype(int) + 1):
                ok = (xx < AW) & (yy < AH)
                w = ((xx - xs) < 1) & ((yy - ys) < 1)            # texels with weight possibly > 0
                assert (a.owner[yy[ok & w], xx[ok & w]] == i).all()
        free = bilinear(a.normals, xs, ys)
        clamp = bilinear(a.normals, x0[i] + np.clip(X, 0, W[i] - 1), y0[i] + np.clip(Y, 0, H[i] - 1))
        assert np.allclose(free, clamp, atol=1e-12)
    # index map decodes within the quantization bound
    own = a.owner >= 0
    dec = a.table[a.index_map[own]]
    assert angle_deg(dec, a.normals[own].astype(np.float64)).max() <= QUANT_BOUND_DEG + HALF16
    # unit normals
    nn = np.linalg.norm(a.normals[own].astype(np.float64), axis=-1)
    assert np.abs(nn - 1).max() < 2e-3
    # bake inversion within 0.01 texel -- except where t itself does not
    # reach the rectangle's side (texfit's border_error, measured up to 0.026
    # texel on the wheel rim): there the closest point is within that reach
    assert (a.bake_residual <= np.maximum(0.01, 1.05 * f.border_error + 1e-4)).all()
    assert (a.bake_residual < 0.01).mean() > 0.9          # measured 0.947 (wheel rim) .. 1
    # dense check: baked texels = exact normal at the inverted (u, v), and
    # t(u, v) = the texel centre, re-evaluated independently
    off = p["poles_offsets"]
    for i in rng.choice(P, size=min(P, dense_patches), replace=False):
        s = patch_surface(p, i)
        tex = f.tex_poles[off[i]:off[i + 1]].astype(float).reshape(s.shape[0], s.shape[1], 2)
        _, _, u, v, _ = bake_patch(s, p["domain"][i], r.grid[i], r.size[i], tex, AtlasOptions())
        Yc, Xc = np.mgrid[0:H[i], 0:W[i]]
        t = surface_derivs(texture_surface(s, tex), u.ravel(), v.ravel(), 0)[0, 0][:, :2]
        t = t * np.maximum(r.size[i] - 1, 1)
        assert np.abs(t - np.stack([Xc.ravel(), Yc.ravel()], -1)).max() <= max(0.01, 1.05 * f.border_error[i] + 1e-4)
        exact = surface_normals(s, u.ravel(), v.ravel())
        baked = a.normals[y0[i]:y0[i] + H[i], x0[i]:x0[i] + W[i]].reshape(-1, 3).astype(np.float64)
        assert angle_deg(exact, baked).max() < HALF16
    # SAE: finite, sane, quantized not below the float error by much
    for k, v in a.sae.items():
        assert np.isfinite(v) and 0 <= v < SAE_MAX_DEG, (k, v)
    for k, v in a.patch_sae.items():
        assert np.isfinite(v).all() and (v >= 0).all()


def test_analytic_sae_about_zero():
    g, f = analytic_patches()
    r = stretch(g, StretchOptions())
    t = texfit(g, r.grid, r.size)
    a = atlas(g, r.grid, r.size, t.tex_poles)
    _check(g, r, t, a, dense_patches=3)
    assert a.patch_sae["nurbs"][f["plane"]] < 1e-6 and tuple(a.rects[f["plane"], 2:]) == (2, 2)
    assert a.patch_sae["nurbs"][f["cylinder"]] < 0.3     # measured 0.13
    assert a.patch_sae["nurbs"][f["sphere"]] < 0.3       # measured 0.22
    assert a.patch_sae["grid"][f["sphere"]] < 0.1        # measured 0.06


def test_quantization_bound_on_random_normals():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(200000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    table = normal_table()
    assert table.shape == (8192, 3) and np.allclose(np.linalg.norm(table, axis=1), 1, atol=1e-6)
    err = angle_deg(table[quantize(n)], n)
    assert err.max() <= QUANT_BOUND_DEG + 1e-4
    assert err.max() > 0.9 * QUANT_BOUND_DEG          # the bound is tight
    # poles and the azimuth seam
    special = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [1, -1e-12, 0], [-1, 1e-12, 0.0]])
    assert angle_deg(table[quantize(special)], special).max() <= QUANT_BOUND_DEG


@pytest.mark.parametrize("name", DEFAULT_MODELS)
def test_real_models(read_model, name):
    c = run_atlas(read_model, name)
    a = c["atlas"]
    _check(c["patches"], c["stretch"], c["texfit"], a)
    s = a.sae
    print(f"\n{name}: atlas {a.normals.shape[0]}x1024, utilization {a.utilization:.3f}; SAE grid "
          f"{s['grid']:.2f}/{s['grid_quantized']:.2f}, NURBS {s['nurbs']:.2f}/{s['nurbs_quantized']:.2f}, "
          f"uniform {s['uniform']:.2f} deg; bake residual {a.bake_residual.max():.1e}")


def test_stretch_beats_uniform_on_freeform(read_model):
    """The baseline that justifies the method: same texel budget, uniform
    parametrization.  On the strongly curved freeform models the signal
    stretch lowers the SAE (measured: race car 0.36x, propeller 0.26x)."""
    for name in ("race_car_nose_ansys.stp", "propeller_shaft_bladex.iges"):
        a = run_atlas(read_model, name)["atlas"]
        assert a.sae["nurbs"] < 0.8 * a.sae["uniform"], (name, a.sae)


def test_options_validated():
    g, _ = analytic_patches()
    r = stretch(g, StretchOptions())
    t = texfit(g, r.grid, r.size)
    for kw, word in ((dict(gutter=0), "gutter"), (dict(width=4), "width"), (dict(packing="x"), "packing")):
        with pytest.raises(OptionsError, match=f"^atlas: {word}"):
            atlas(g, r.grid, r.size, t.tex_poles, AtlasOptions(**kw))


def _nm(*args):
    return subprocess.run([sys.executable, "-m", "nmcompile.cli.main", *map(str, args)],
                          capture_output=True, text=True)


def test_cli_chain_deterministic_and_export(tmp_path):
    """stage stretch -> texfit -> atlas on a real model, twice: byte-identical
    artifacts; they validate; --export-dir writes EXR (equal to the atlas)
    and PNG."""
    import OpenEXR
    from PIL import Image

    from nmcompile.artifact import read_artifact, sha256_file

    src = model_path("sunglasses_lens_pythonocc.igs")
    hashes = []
    for run in ("a", "b"):
        d = tmp_path / run
        d.mkdir()
        for cmd in (("read", src, d / "m.read.h5"), ("stretch", d / "m.read.h5", d / "m.stretch.h5"),
                    ("texfit", d / "m.stretch.h5", d / "m.texfit.h5"),
                    ("atlas", d / "m.texfit.h5", d / "m.atlas.h5", "--export-dir", d / "img")):
            extra = list(cmd[3:])
            res = _nm("stage", cmd[0], cmd[1], "-o", cmd[2], *extra)
            assert res.returncode == 0, res.stderr
        hashes.append([sha256_file(d / f"m.{s}.h5") for s in ("stretch", "texfit", "atlas")])
    assert hashes[0] == hashes[1]
    d = tmp_path / "a"
    art = read_artifact(d / "m.atlas.h5", schema="nmcompile.atlas")
    n = art.groups["atlas"]["normals"]
    with OpenEXR.File(str(d / "img" / "m.atlas.normals.exr")) as f:
        px = f.channels()["RGB"].pixels
    assert px.dtype == np.float16 and np.array_equal(px, n)
    png = np.asarray(Image.open(d / "img" / "m.atlas.normals.png"))
    assert png.shape == n.shape and png.dtype == np.uint8
    assert np.abs(png / 255.0 - (n.astype(float) * 0.5 + 0.5)).max() <= 0.5 / 255 + 1e-3
    # what the pack stage needs is there
    pa = art.groups["patches_atlas"]
    assert pa["control_points"].dtype == np.float32 and pa["control_points"].shape[1] == 5
    assert art.groups["atlas"]["table"].shape == (8192, 3)
    assert set(art.attrs["sae_deg"]) >= {"grid", "grid_quantized", "nurbs", "nurbs_quantized", "uniform"}
    assert _nm("check", d / "m.atlas.h5").returncode == 0
    # a stage given the wrong artifact kind fails with a data error, one line
    bad = _nm("stage", "atlas", d / "m.stretch.h5", "-o", d / "x.h5")
    assert bad.returncode == 65 and len(bad.stderr.strip().splitlines()) == 1


def test_cli_bad_option(tmp_path):
    res = _nm("stage", "stretch", tmp_path / "missing.h5", "-o", tmp_path / "o.h5")
    assert res.returncode == 66
    (tmp_path / "x.h5").write_bytes(b"")
    res = _nm("stage", "stretch", tmp_path / "x.h5", "-o", tmp_path / "o.h5", "--resolution", "0")
    assert res.returncode == 64 and "stretch: resolution must be > 0 degrees" in res.stderr


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [11.25, 5.625])
@pytest.mark.parametrize("name", DEFAULT_MODELS + SLOW_MODELS)
def test_all_models_full(read_model, name, resolution):
    c = run_atlas(read_model, name, resolution, full=True)
    _check(c["patches"], c["stretch"], c["texfit"], c["atlas"], dense_patches=20)
