"""atlas stage: bake, pack with gutters, index map, SAE; CLI chain and export;
the Table-1 baselines of nmcompile.analysis against the shipped atlas."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from _normalmaps import DEFAULT_MODELS, SLOW_MODELS, analytic_patches, run_analysis, run_atlas
from conftest import model_path
from nmcompile.analysis import NAMES, baselines
from nmcompile.artifact import known_schemas
from nmcompile.atlas import SAE_NAMES, AtlasOptions, atlas, bake_patch, pack_rects
from nmcompile.errors import OptionsError
from nmcompile.nurbs import surface_derivs, surface_normals
from nmcompile.sae import QUANT_BOUND_DEG, angle_deg, bilinear, normal_table, patch_samples, quantize, sample_count
from nmcompile.model import patch_surface
from nmcompile.stretch import StretchOptions, stretch
from nmcompile.texfit import texfit, texture_surface

SAE_MAX_DEG = 6.0          # sane range at 11.25 deg per texel (paper: 2.75 .. 4.85)
HALF16 = 0.06              # degrees: float16 rounding of a unit normal (measured < 0.03)


def _check(p, r, f, a, dense_patches=6):
    P = len(p["degree_u"])
    o = AtlasOptions()
    g = o.gutter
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
    # most patches well inside 0.01 texel (measured 0.947 of the wheel rim's .. all); on a
    # 7-patch soup one patch is already 14 %, so the share is taken with one patch of slack
    assert (a.bake_residual >= 0.01).sum() <= max(1, 0.1 * len(a.bake_residual))
    # dense check: baked texels = exact normal at the inverted (u, v), and
    # t(u, v) = the texel centre, re-evaluated independently
    off = p["poles_offsets"]
    atlas64 = a.normals.astype(np.float64)
    decoded = a.table[a.index_map].astype(np.float64)
    for i in rng.choice(P, size=min(P, dense_patches), replace=False):
        s = patch_surface(p, i)
        tex = f.tex_poles[off[i]:off[i + 1]].astype(float).reshape(s.shape[0], s.shape[1], 2)
        _, u, v, _ = bake_patch(s, p["domain"][i], r.grid[i], r.size[i], tex, AtlasOptions())
        Yc, Xc = np.mgrid[0:H[i], 0:W[i]]
        t = surface_derivs(texture_surface(s, tex), u.ravel(), v.ravel(), 0)[0, 0][:, :2]
        t = t * np.maximum(r.size[i] - 1, 1)
        assert np.abs(t - np.stack([Xc.ravel(), Yc.ravel()], -1)).max() <= max(0.01, 1.05 * f.border_error[i] + 1e-4)
        exact = surface_normals(s, u.ravel(), v.ravel())
        baked = a.normals[y0[i]:y0[i] + H[i], x0[i]:x0[i] + W[i]].reshape(-1, 3).astype(np.float64)
        assert angle_deg(exact, baked).max() < HALF16
        # the per-patch SAE (measured on the patch's own padded texture) is
        # the SAE of lookups on the packed atlas, hardware and software
        n = sample_count(W[i], H[i], o.sae_samples, o.sae_max_samples)
        U, V, n_exact, w = patch_samples(s, p["domain"][i], n)
        tc = surface_derivs(texture_surface(s, tex), U, V, 0)[0, 0][:, :2] * np.maximum(r.size[i] - 1, 1)
        xs = x0[i] + np.clip(tc[:, 0], -g, W[i] - 1 + g - 1e-9)
        ys = y0[i] + np.clip(tc[:, 1], -g, H[i] - 1 + g - 1e-9)
        for k, tex_atlas in (("nurbs", atlas64), ("nurbs_quantized", decoded)):
            sae = np.sqrt(np.sum(w * angle_deg(n_exact, bilinear(tex_atlas, xs, ys)) ** 2) / w.sum())
            assert abs(sae - a.patch_sae[k][i]) <= 1e-9 * max(1.0, sae), (k, i)
        assert abs(w.sum() - a.patch_area[i]) <= 1e-12 * a.patch_area[i]
    # SAE: what ships only; finite, sane
    assert set(a.sae) == set(a.patch_sae) == set(SAE_NAMES)
    for k, v in a.sae.items():
        assert np.isfinite(v) and 0 <= v < SAE_MAX_DEG, (k, v)
    for k, v in a.patch_sae.items():
        assert np.isfinite(v).all() and (v >= 0).all()
    # model level: the area-weighted RMS of the patches
    for k in SAE_NAMES:
        assert np.isclose(a.sae[k], np.sqrt(np.sum(a.patch_area * a.patch_sae[k] ** 2) / a.patch_area.sum()),
                          rtol=1e-12, atol=0)


def test_analytic_sae_about_zero():
    g, f = analytic_patches()
    r = stretch(g, StretchOptions())
    t = texfit(g, r.grid, r.size)
    a = atlas(g, r.grid, r.size, t.tex_poles)
    _check(g, r, t, a, dense_patches=3)
    assert a.patch_sae["nurbs"][f["plane"]] < 1e-6 and tuple(a.rects[f["plane"], 2:]) == (2, 2)
    assert a.patch_sae["nurbs"][f["cylinder"]] < 0.3     # measured 0.13
    assert a.patch_sae["nurbs"][f["sphere"]] < 0.3       # measured 0.22
    b = baselines(g, r.grid, r.size, t.tex_poles, a)
    _check_baselines(a, b)
    assert b.patch_sae["grid"][f["sphere"]] < 0.1        # measured 0.06
    assert b.patch_sae["grid"][f["plane"]] < 1e-6 and b.patch_sae["uniform"][f["plane"]] < 1e-6
    # without an atlas the baselines run it: the same figures
    b2 = baselines(g, r.grid, r.size, t.tex_poles)
    assert all(np.array_equal(b.patch_sae[k], b2.patch_sae[k]) for k in NAMES) and b.sae == b2.sae


def _check_baselines(a, b):
    """The analysis baselines: every Table-1 figure, finite and sane, measured on
    the same samples as the atlas (same area weights), the NURBS ones the atlas's."""
    assert tuple(b.patch_sae) == tuple(b.sae) == NAMES
    assert np.array_equal(b.patch_area, a.patch_area)
    for k in SAE_NAMES:
        assert b.sae[k] == a.sae[k] and np.array_equal(b.patch_sae[k], a.patch_sae[k])
    for k in NAMES:
        assert np.isfinite(b.sae[k]) and 0 <= b.sae[k] < SAE_MAX_DEG, (k, b.sae[k])
        assert np.isfinite(b.patch_sae[k]).all() and (b.patch_sae[k] >= 0).all(), k
        assert np.isclose(b.sae[k], np.sqrt(np.sum(b.patch_area * b.patch_sae[k] ** 2) / b.patch_area.sum()),
                          rtol=1e-12, atol=0), k
    u = b.sae["uniform"]
    assert b.stretch_over_uniform == (b.sae["nurbs"] / u if u > 0 else None)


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
    print(f"\n{name}: atlas {a.normals.shape[0]}x1024, utilization {a.utilization:.3f}; SAE NURBS "
          f"{s['nurbs']:.2f}/{s['nurbs_quantized']:.2f} deg; bake residual {a.bake_residual.max():.1e}")


def test_stretch_beats_uniform_on_freeform(read_model):
    """The baseline that justifies the method: same texel budget, uniform
    parametrization.  On the strongly curved freeform models the signal
    stretch lowers the SAE (measured: race car 0.36x, propeller 0.26x)."""
    for name in ("race_car_nose_ansys.stp", "propeller_shaft_bladex.iges"):
        c = run_analysis(read_model, name)
        a, b = c["atlas"], c["baselines"]
        _check_baselines(a, b)
        s = b.sae
        print(f"\n{name}: SAE grid {s['grid']:.2f}/{s['grid_quantized']:.2f}, NURBS {s['nurbs']:.2f}/"
              f"{s['nurbs_quantized']:.2f}, uniform {s['uniform']:.2f}/{s['uniform_quantized']:.2f} deg")
        assert b.stretch_over_uniform < 0.8, (name, s)


@pytest.mark.parametrize("gutter", [1, 2])
def test_pack_rects(gutter):
    """Shelf and skyline packing: every rectangle (gutter included) inside the
    atlas, none overlapping, the height tight; deterministic; the skyline
    (the default) no taller than the shelves on random sets sized like real
    patch textures (log-normal: many small, a few large; measured 0.68x the
    shelf height on average over 30 sets, never taller).  Not a guarantee:
    on sizes uniform in 2..59 the skyline was taller on 7 of 30 sets, by up
    to 2.4 %."""
    width = 256
    for seed in range(4):
        rng = np.random.default_rng(seed)
        size = np.clip(np.exp(rng.normal(2.5, 0.9, (80, 2))), 2, 200).astype(np.int32)
        size[:5] = (2, 2)                                      # ties: the index breaks them
        heights = {}
        for method in ("shelf", "skyline"):
            rects, AH = pack_rects(size, width, gutter, method)
            again = pack_rects(size.copy(), width, gutter, method)
            assert np.array_equal(rects, again[0]) and AH == again[1]
            assert rects.dtype == np.int32 and np.array_equal(rects[:, 2:], size)
            x0, y0, W, H = (rects[:, k].astype(int) - (gutter if k < 2 else 0) for k in range(4))
            W, H = W + 2 * gutter, H + 2 * gutter               # gutters included
            assert (x0 >= 0).all() and (x0 + W <= width).all() and (y0 >= 0).all()
            assert (y0 + H).max() == AH
            paint = np.zeros((AH, width), dtype=np.int64)
            for i in range(len(size)):
                paint[y0[i]:y0[i] + H[i], x0[i]:x0[i] + W[i]] += 1
            assert paint.max() == 1, method
            heights[method] = AH
        assert heights["skyline"] <= heights["shelf"], (seed, heights)
    assert pack_rects(np.zeros((0, 2), np.int32), width, gutter)[1] == 0
    with pytest.raises(OptionsError, match="wider than the atlas"):
        pack_rects(np.array([[width - 2 * gutter + 1, 4]]), width, gutter)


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
    assert art.version == known_schemas()["nmcompile.atlas"][-1] and set(art.attrs["sae_deg"]) == set(SAE_NAMES)
    assert {f"sae_{k}" for k in SAE_NAMES} <= set(pa) and not any(
        k.startswith(("sae_grid", "sae_uniform")) for k in pa)            # baselines: nmcompile.analysis
    assert not any(k.startswith(("sae_grid", "sae_uniform")) or k == "stretch_over_uniform"
                   for k in art.attrs["stats"])
    assert _nm("check", d / "m.atlas.h5").returncode == 0
    # a stage given the wrong artifact kind fails with a data error, one line
    bad = _nm("stage", "atlas", d / "m.stretch.h5", "-o", d / "x.h5")
    assert bad.returncode == 65 and len(bad.stderr.strip().splitlines()) == 1


def test_cli_bad_option(tmp_path):
    res = _nm("stage", "stretch", tmp_path / "missing.h5", "-o", tmp_path / "o.h5")
    assert res.returncode == 66
    (tmp_path / "x.h5").write_bytes(b"")
    res = _nm("stage", "stretch", tmp_path / "x.h5", "-o", tmp_path / "o.h5", "--resolution", "0")
    assert res.returncode == 64 and "stretch: resolution must be > 0" in res.stderr


@pytest.mark.slow
@pytest.mark.parametrize("resolution", [11.25, 5.625])
@pytest.mark.parametrize("name", DEFAULT_MODELS + SLOW_MODELS)
def test_all_models_full(read_model, name, resolution):
    c = run_atlas(read_model, name, resolution, full=True)
    _check(c["patches"], c["stretch"], c["texfit"], c["atlas"], dense_patches=20)


# --------------------------------------------------------------------------
# the compiled bake and read-back against their numpy versions (the reference)


def _invert_grid_numpy(grid, px, py):
    """The numpy ``invert_grid`` the kernel replaced: grid coordinates (ga, gb)."""
    n = grid.shape[0] - 1
    pts = np.stack([np.ravel(px), np.ravel(py)], axis=-1).astype(np.float64)
    M = len(pts)
    c00, c10 = grid[:-1, :-1].reshape(-1, 2), grid[1:, :-1].reshape(-1, 2)
    c11, c01 = grid[1:, 1:].reshape(-1, 2), grid[:-1, 1:].reshape(-1, 2)
    lo = np.minimum(np.minimum(c00, c10), np.minimum(c11, c01)) - 1e-9
    hi = np.maximum(np.maximum(c00, c10), np.maximum(c11, c01)) + 1e-9
    pi, ci = np.nonzero(((pts[:, None, :] >= lo[None]) & (pts[:, None, :] <= hi[None])).all(axis=-1))
    q = pts[pi]
    A, B, C, D = c00[ci], c10[ci], c11[ci], c01[ci]
    a = np.full(len(pi), 0.5)
    b = np.full(len(pi), 0.5)

    def image(a, b):
        return ((1 - a)[:, None] * (1 - b)[:, None] * A + a[:, None] * (1 - b)[:, None] * B
                + a[:, None] * b[:, None] * C + (1 - a)[:, None] * b[:, None] * D - q)

    for _ in range(20):
        f = image(a, b)
        fa = (1 - b)[:, None] * (B - A) + b[:, None] * (C - D)
        fb = (1 - a)[:, None] * (D - A) + a[:, None] * (C - B)
        det = fa[:, 0] * fb[:, 1] - fa[:, 1] * fb[:, 0]
        det = np.where(np.abs(det) > 1e-300, det, 1e-300)
        a = np.clip(a - (f[:, 0] * fb[:, 1] - f[:, 1] * fb[:, 0]) / det, -0.5, 1.5)
        b = np.clip(b - (fa[:, 0] * f[:, 1] - fa[:, 1] * f[:, 0]) / det, -0.5, 1.5)
    f = image(a, b)
    eps = 1e-7
    ok = (a >= -eps) & (a <= 1 + eps) & (b >= -eps) & (b <= 1 + eps) & (np.abs(f).max(axis=-1) < 1e-7)
    found = np.full(M, -1, dtype=np.int64)
    sel = np.nonzero(ok)[0]
    sel = sel[np.lexsort((ci[sel], pi[sel]))]
    chosen = sel[np.unique(pi[sel], return_index=True)[1]]
    found[pi[chosen]] = chosen
    ga, gb = np.empty(M), np.empty(M)
    hit = found >= 0
    k = found[hit]
    ga[hit] = ci[k] // n + np.clip(a[k], 0, 1)
    gb[hit] = ci[k] % n + np.clip(b[k], 0, 1)
    if (~hit).any():
        V = grid.reshape(-1, 2)
        nv = np.argmin(((pts[~hit][:, None, :] - V[None]) ** 2).sum(-1), axis=1)
        ga[~hit], gb[~hit] = nv // (n + 1), nv % (n + 1)
    return ga, gb


def _angle_deg_libm(a, b):
    """``sae.angle_deg`` with the C library's atan2, the compiled kernels':
    numpy's arctan2 is the CPU's (SVML on AVX-512 machines, 1 ulp off libm's
    on 8 % of arguments)."""
    import math

    na = np.linalg.norm(a, axis=-1, keepdims=True)
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    a = np.divide(a, na, out=np.zeros_like(a), where=na > 0)
    b = np.divide(b, nb, out=np.zeros_like(b), where=nb > 0)
    t = np.frompyfunc(math.atan2, 2, 1)(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return np.degrees(2.0 * t.astype(np.float64))


def test_compiled_bake_is_the_numpy_bake(read_model):
    """``atlas_kernels`` give the numpy code's bits on real patches: the
    inversion of t's bilinear image at every texel (and at points outside
    it, which take the nearest vertex), and the SAE read-back angles of
    both shipped encodings (with libm's atan2; within 2 ulp of numpy's)."""
    from nmcompile.atlas import invert_grid
    from nmcompile.atlas_kernels import readback_angles
    from nmcompile.nurbs import surface_derivs_grid
    from nmcompile.sae import _gutter_coords, pad, read_back

    c = run_atlas(read_model, "race_car_nose_ansys.stp")
    geo, st, tf = c["patches"], c["stretch"], c["texfit"]
    off = geo["poles_offsets"]
    table = normal_table()
    checked = outside = 0
    for i in range(0, len(geo["degree_u"]), 7):
        s = patch_surface(geo, i)
        W, H = (int(x) for x in st.size[i])
        tex = tf.tex_poles[off[i]:off[i + 1]].astype(np.float64).reshape(s.shape[0], s.shape[1], 2)
        t = texture_surface(s, tex)
        u0, u1, v0, v1 = (float(x) for x in geo["domain"][i])
        m = 2 * (st.grid[i].shape[0] - 1)
        scale = np.array([max(W - 1, 1), max(H - 1, 1)], dtype=np.float64)
        tg = surface_derivs_grid(t, np.linspace(u0, u1, m + 1), np.linspace(v0, v1, m + 1), 0)[0, 0][..., :2] * scale
        Y, X = np.mgrid[-1:H + 1, -1:W + 1].astype(np.float64)   # a ring of points outside the texture
        px, py = X.ravel() + 0.01, Y.ravel() - 0.01
        ga, gb = _invert_grid_numpy(tg, px, py)
        u, v = invert_grid(tg, (u0, u1, v0, v1), px, py)
        assert np.array_equal(u, u0 + ga / m * (u1 - u0)) and np.array_equal(v, v0 + gb / m * (v1 - v0)), i
        outside += int(((ga % 1 == 0) & (gb % 1 == 0)).sum())
        n = sample_count(W, H, 32, 256)
        U, V, exact, w = patch_samples(s, geo["domain"][i], n)
        nn = bake_patch(s, geo["domain"][i], st.grid[i], st.size[i], tex, AtlasOptions())[0]
        tc = surface_derivs(t, U, V, 0)[0, 0][:, :2] * scale
        padded = pad(nn, 1)
        for enc in (padded.astype(np.float16), table[quantize(padded)]):
            shipped = read_back(enc, tc, 1)
            near = angle_deg(exact, shipped)
            ref = _angle_deg_libm(exact, shipped)
            x, y = _gutter_coords(enc, tc, 1)
            got = np.degrees(readback_angles(np.ascontiguousarray(enc, dtype=np.float64), x, y, exact))
            assert np.array_equal(got, ref), i
            assert np.all(np.abs(got - near) <= 2 * np.spacing(np.abs(near))), i
        checked += 1
    assert checked >= 5 and outside > 0
