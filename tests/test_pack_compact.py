"""The compact .nmpack (schema nmcompile.pack 2.x, issue 12): quantized Seam Graph and control points,
old packs still read.

Real compiles of the sample models (the session's ``compiled`` packs). The
2.1 pack decoded by ``pack_codec.read_pack`` is held against the seamgraph
stage artifact of the same build (the float64 values a 1.1 pack stored):
positions within sqrt(3)/2 grid steps (step <= chord_tol / 64), UV moving
the surface by <= chord_tol / 64, errors rounded up by < 2^-10, one grid
point per Seam Graph point; and against the atlas stage artifact (the
float32 control points 1.1 and 2.0 stored): the surfaces, evaluated densely,
move by <= sqrt(3)/2 pole grid steps, the texture maps by <= sqrt(2)/2 *
2^-10 texel. A 1.1 pack and a 2.0 and a 2.2 pack of the same arrays (written through
``write_artifact`` with their schemas, the old writers) still read
everywhere; a newer major version is refused in one line naming the file.
And the bytes: 2.3 under 0.9x the 2.2 pack of the same build, and at most
a quarter of OCCT's static mesh at the same tolerance (issue 12).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import model_path

from nmcompile.artifact import read_artifact, write_artifact
from nmcompile.nurbs import surface_points
from nmcompile.pack_codec import (ERROR_MANTISSA_BITS, POSITION_STEP_OF_TOL, TEX_TEXEL_BITS, UV_MOVE_OF_TOL, VERSION,
                                  expand_2_3, layout_1_1, read_pack)

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
MODELS = ("filleted_part.step", "wheel_rim.step")


def stage_seamgraph(pack):
    """The seamgraph stage artifact of the build that made ``pack`` (float64, as 1.1 stored it)."""
    work = pack.parent / ".nmcompile" / pack.stem
    (path,) = work.glob("*.seamgraph.*.h5")
    return read_artifact(path, schema="nmcompile.seamgraph")


def stage_atlas(pack):
    """The atlas stage artifact of the build that made ``pack`` (the float32 control points 2.0 stored)."""
    work = pack.parent / ".nmcompile" / pack.stem
    (path,) = work.glob("*.atlas.*.h5")
    return read_artifact(path, schema="nmcompile.atlas")


def as_2_2(pack, path):
    """``pack`` (2.3) written as a 2.2 pack: its stored groups with 2.3's codes undone (the 2.2
    writer: the 2.2 schema as it is)."""
    from nmcompile.pack_codec import TEX_TEXEL_BITS, TEX_TEXEL_BITS_2_1, _net_residuals, _undo_net_residuals

    raw = read_artifact(pack)
    problems = []
    groups = expand_2_3(raw.groups, problems)
    assert not problems
    # 2.2's texture grid is 2^-12 texel: the same values, 4x the integers
    p = groups["patches"]
    q = _undo_net_residuals(p["control_points_delta"], p["poles_offsets"], p["n_poles_v"])
    q[:, 3:] <<= TEX_TEXEL_BITS_2_1 - TEX_TEXEL_BITS
    p["control_points_delta"] = _net_residuals(q, p["poles_offsets"], p["n_poles_v"])
    write_artifact(path, "nmcompile.pack", groups, params=raw.params, inputs=raw.inputs, attrs=raw.attrs,
                   version="2.2")
    return path


def as_2_0(pack, path):
    """``pack`` (2.3) written as a 2.0 pack: its 2.2 groups with the decoded float32 control points
    in place of the coded ones, without 2.2's instance placements (the 2.0 writer: the 2.0 schema
    as it is)."""
    raw, dec = read_artifact(pack), read_pack(pack)
    groups = {g: dict(ds) for g, ds in layout_1_1(expand_2_3(raw.groups, [])).items()}
    del groups["patches"]["control_points_delta"]
    groups["patches"]["control_points"] = dec.groups["patches"]["control_points"]
    attrs = {k: v for k, v in raw.attrs.items() if not k.startswith("patches/")}
    write_artifact(path, "nmcompile.pack", groups, params=raw.params, inputs=raw.inputs, attrs=attrs, version="2.0")
    return path


def as_1_1(art, path):
    """The decoded arrays of ``art`` written as a 1.1 pack (the 1.x writer: the 1.1 schema as it is)."""
    write_artifact(path, "nmcompile.pack", layout_1_1(art.groups), params=art.params, inputs=art.inputs,
                   attrs=art.attrs, version="1.1")
    return path


@pytest.fixture(scope="module", params=MODELS)
def built(request, compiled):
    pack = compiled(request.param)
    return pack, read_pack(pack), stage_seamgraph(pack)


def test_positions_are_within_the_grid_bound(built):
    pack, art, seam = built
    tol = art.attrs["chord_tol_mm"]
    step = read_artifact(pack).attrs["seamgraph/points/position_step_mm"]
    assert math.log2(step) == round(math.log2(step)) and step <= tol * POSITION_STEP_OF_TOL
    exact = seam.groups["points"]["position"]
    got = art.groups["seamgraph/points"]["position"]
    assert got.dtype == np.float64 and got.shape == exact.shape
    err = np.linalg.norm(got - exact, axis=1).max()
    print(f"\n{pack.name}: step {step:.3g} mm = chord_tol / {tol / step:.0f}, "
          f"max position error {err:.3g} mm = chord_tol / {tol / err:.0f}")
    assert np.abs(got - exact).max() <= 0.5 * step and err <= math.sqrt(3) / 2 * step


def test_shared_points_stay_shared(built):
    """One grid point per Seam Graph point: points equal in float64 are equal decoded, distinct
    ones stay distinct, and every seam side reads its chain's points."""
    _, art, seam = built
    exact = seam.groups["points"]["position"]
    got = art.groups["seamgraph/points"]["position"]
    _, inv_exact = np.unique(exact, axis=0, return_inverse=True)
    _, inv_got = np.unique(got, axis=0, return_inverse=True)
    # the same partition of the points (labels aside): as many classes as (exact, decoded) pairs
    pairs = np.unique(np.column_stack([inv_exact.ravel(), inv_got.ravel()]), axis=0)
    assert len(pairs) == inv_exact.max() + 1 == inv_got.max() + 1
    for g in ("loops", "chains"):
        for k, v in seam.groups[g].items():
            assert np.array_equal(art.groups[f"seamgraph/{g}"][k], v), (g, k)


def test_uv_moves_the_surface_within_budget(built):
    pack, art, seam = built
    from nmcompile.model import Patches

    tol = art.attrs["chord_tol_mm"]
    inc, exact_inc = art.groups["seamgraph/incidences"], seam.groups["incidences"]
    uv, exact = inc["uv"], exact_inc["uv"]
    assert uv.dtype == np.float64 and uv.shape == exact.shape
    row_patch = np.repeat(inc["patch"], np.diff(inc["uv_offsets"]))
    geo = Patches(art.groups["patches"])
    worst = 0.0
    for i in np.unique(row_patch):
        r = row_patch == i
        s = geo.surface(int(i))
        moved = np.linalg.norm(surface_points(s, uv[r, 0], uv[r, 1]) - surface_points(s, exact[r, 0], exact[r, 1]),
                               axis=1)
        worst = max(worst, float(moved.max()))
    print(f"\n{pack.name}: UV moves the surface by at most {worst:.3g} mm = chord_tol / {tol / worst:.0f}")
    # the codec measured it on the float64 poles; the pack's float32 poles move it by ~1e-7 relative more
    assert worst <= tol * UV_MOVE_OF_TOL * (1 + 1e-3)
    assert np.all(inc["gap_mm"] >= exact_inc["gap_mm"])


def test_errors_are_rounded_up_by_less_than_the_mantissa_step(built):
    _, art, seam = built
    for g, k in (("points", "error"), ("patches", "vanish_error")):
        exact, got = seam.groups[g][k], art.groups[f"seamgraph/{g}"][k]
        assert got.dtype == np.float64
        assert np.array_equal(np.isinf(got), np.isinf(exact))
        fin = np.isfinite(exact)
        assert np.all(got[fin] >= exact[fin])
        assert np.all(got[fin] <= exact[fin] * (1 + 2.0 ** -ERROR_MANTISSA_BITS))


def test_cuts_keep_the_seams_of_a_slightly_lower_error(built):
    """A cut of the 2.1 pack at error e keeps the points of a 1.1 cut at some e' in
    [e / (1 + 2^-10), e] (here: between the cuts at those two errors)."""
    from nmcompile.seamgraph import cut

    _, art, seam = built
    new = {g: art.groups[f"seamgraph/{g}"] for g in ("patches", "loops", "points", "chains", "incidences")}
    for e in np.quantile(seam.groups["points"]["error"][np.isfinite(seam.groups["points"]["error"])], [0.2, 0.6]):
        got = set(cut(new, e)["point"].tolist())
        lo = set(cut(seam.groups, e / (1 + 2.0 ** -ERROR_MANTISSA_BITS))["point"].tolist())
        hi = set(cut(seam.groups, e)["point"].tolist())
        assert hi <= got <= lo


@pytest.mark.parametrize("name", MODELS)
def test_welded_preview_mesh_stays_watertight(compiled, name):
    """A closed solid's cut at 1e-3 x its size, tessellated by the previewer from the 2.1 pack and
    welded by exact position: no boundary, no non-manifold edge, consistent orientation."""
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.preview.meshio import concatenate, edge_counts, weld
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    scene = load_scene(compiled(name))
    e = np.full(scene.n_patches, 1e-3 * recorded_extent(scene.attrs))
    xyz, tri, _ = concatenate(tessellate_cut(scene, e)[0])
    _, t, keep = weld(xyz, tri)
    c = edge_counts(t[keep])
    assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0, c


def test_two_compiles_give_identical_bytes(compiled, tmp_path):
    """A second compile of the same model in a fresh work folder: the same .nmpack, byte for byte."""
    from nmcompile.build import build

    first = compiled("filleted_part.step")
    out = tmp_path / "again.nmpack"
    build(model_path("filleted_part.step"), out, {}, work_dir=tmp_path / "work")
    assert hashlib.sha256(out.read_bytes()).hexdigest() == hashlib.sha256(first.read_bytes()).hexdigest()


def test_the_compact_pack_is_smaller_than_1_1(built, tmp_path):
    """Against the 1.1 pack of this build: the stage's float64 Seam Graph and the float32 control points
    as 0.3.0 stored them."""
    pack, art, seam = built
    cp = stage_atlas(pack).groups["patches_atlas"]["control_points"]
    exact = dataclasses.replace(art, groups={g: ({k: seam.groups[g.split("/", 1)[1]][k] for k in ds}
                                                 if g.startswith("seamgraph/") else
                                                 dict(ds, control_points=cp) if g == "patches" else ds)
                                             for g, ds in art.groups.items()})
    old = as_1_1(exact, tmp_path / "old.nmpack")
    a, b = pack.stat().st_size, old.stat().st_size
    print(f"\n{pack.name}: {VERSION} {a} bytes, 1.1 {b} bytes ({a / b:.2f})")
    assert a < 0.6 * b


def test_a_1_1_pack_still_reads_everywhere(built, tmp_path):
    """The 1.1 layout of the same arrays (less 2.2's instance placements and parts): read_pack
    gives them back unchanged; check, info and the previewer take it and say what they say of
    the 2.2 pack."""
    pack, art, _ = built
    old = as_1_1(art, tmp_path / "old.nmpack")
    back = read_pack(old)
    assert back.version == "1.1"
    for g, ds in layout_1_1(art.groups).items():
        for k, v in ds.items():
            assert np.array_equal(back.groups[g][k], v), (g, k)

    def verdict(cmd, f):
        res = subprocess.run(NMCOMPILE + [cmd, str(f), "--json"], capture_output=True, text=True)
        out = json.loads(res.stdout) if res.returncode == 0 or cmd == "check" else None
        return res.returncode, out, res.stderr.replace(str(f), "FILE")

    (rc_old, chk_old, _), (rc_new, chk_new, _) = verdict("check", old), verdict("check", pack)
    assert rc_old == rc_new and chk_old["problems"] == chk_new["problems"], (chk_old, chk_new)
    assert chk_old["version"] == "1.1" and chk_new["version"] == VERSION
    (rc_old, a, err_old), (rc_new, b, err_new) = verdict("info", old), verdict("info", pack)
    assert rc_old == rc_new and err_old == err_new
    if rc_new == 0:
        assert a["version"] == "1.1" and b["version"] == VERSION
        for k in ("patches", "seam_vertices", "seam_edges", "free_edges", "sae_deg", "atlas"):
            assert a[k] == b[k], k
    if pack.name == "filleted_part.nmpack":
        png = tmp_path / "frame.png"
        res = subprocess.run(NMPREVIEW + [str(old), "-o", str(png), "--size", "64x48", "-q"], capture_output=True,
                             text=True)
        assert res.returncode == 0 and png.stat().st_size > 0, res.stderr


def test_a_newer_major_version_is_refused_in_one_line(compiled, tmp_path):
    pack = compiled("filleted_part.step")
    f = tmp_path / "future.nmpack"
    f.write_bytes(pack.read_bytes())
    with h5py.File(f, "r+") as h:
        h.attrs.create("schema_version", np.bytes_(b"3.0"), dtype=h5py.string_dtype("utf-8", 3))
    for cmd in (NMCOMPILE + ["info", str(f)], NMCOMPILE + ["check", str(f)],
                NMPREVIEW + [str(f), "-o", str(tmp_path / "x.png"), "--size", "64x48"]):
        res = subprocess.run(cmd, capture_output=True, text=True)
        lines = res.stderr.strip().splitlines()
        assert res.returncode != 0 and len(lines) == 1, res.stderr
        assert str(f) in lines[0] and "3.0" in lines[0] and "newer nmcompile" in lines[0], lines


def test_a_damaged_position_grid_is_refused_in_one_line(compiled, tmp_path):
    """Codec attributes that cannot decode (a NaN grid step) are named, with the file."""
    pack = compiled("filleted_part.step")
    art = read_artifact(pack)
    f = tmp_path / "bad-step.nmpack"
    write_artifact(f, "nmcompile.pack", art.groups, params=art.params, inputs=art.inputs,
                   attrs={**art.attrs, "seamgraph/points/position_step_mm": float("nan")})
    res = subprocess.run(NMCOMPILE + ["check", str(f)], capture_output=True, text=True)
    assert res.returncode == 65 and res.stderr.strip().splitlines() == [
        f"{f}: seamgraph/points/@position_step_mm: not a positive number (nan)"], res.stderr


def test_info_json_reports_bytes_per_component(built):
    pack, _, _ = built
    res = subprocess.run(NMCOMPILE + ["info", str(pack), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    sb = json.loads(res.stdout)["stored_bytes"]
    size = pack.stat().st_size
    assert sum(sb["datasets"].values()) == sb["total"] == sum(sb["groups"].values()) <= size
    assert sb["metadata"] == size - sb["total"] and sb["metadata"] >= 0
    assert {"seamgraph/points/position_delta", "seamgraph/incidences/uv_delta", "atlas/normals_code",
            "patches/control_points_delta"} <= set(sb["datasets"])
    assert all(n >= 0 for n in sb["datasets"].values())
    print(f"\n{pack.name}: {size} bytes; per group {sb['groups']}, metadata {sb['metadata']}")


def _dense(s, d, n=33):
    u, v = np.meshgrid(np.linspace(d[0], d[1], n), np.linspace(d[2], d[3], n), indexing="ij")
    return surface_points(s, u.ravel(), v.ravel())


def test_control_points_move_the_surfaces_within_the_grid_bound(built):
    """Every pole within sqrt(3)/2 steps of its float32 value (step a power of two <= chord_tol / 64),
    the weights exact, and so every surface point (a convex combination of the poles, weights kept)
    within that bound too: measured on a 33 x 33 grid over each patch's domain."""
    from nmcompile.model import Patches

    pack, art, _ = built
    tol = art.attrs["chord_tol_mm"]
    step = read_artifact(pack).attrs["patches/pole_step_mm"]
    assert math.log2(step) == round(math.log2(step)) and step <= tol * POSITION_STEP_OF_TOL
    pa = stage_atlas(pack).groups["patches_atlas"]
    p = art.groups["patches"]
    exact, got = pa["control_points"], p["control_points"]
    assert got.dtype == np.float32 and got.shape == exact.shape
    assert np.array_equal(p["weights"], pa["weights"])
    pole = float(np.linalg.norm(got[:, :3].astype(np.float64) - exact[:, :3], axis=1).max())
    assert pole <= math.sqrt(3) / 2 * step
    before, after = Patches(dict(p, control_points=exact)), Patches(p)
    worst = 0.0
    for i in range(after.n_patches):
        moved = np.linalg.norm(_dense(after.surface(i), p["domain"][i]) - _dense(before.surface(i), p["domain"][i]),
                               axis=1)
        worst = max(worst, float(moved.max()))
    print(f"\n{pack.name}: pole step {step:.3g} mm = chord_tol / {tol / step:.0f}; poles move <= {pole / step:.3f} "
          f"steps, the surfaces <= {worst / step:.3f} steps = chord_tol / {tol / max(worst, 1e-300):.0f}")
    assert worst <= math.sqrt(3) / 2 * step * (1 + 1e-9) + 1e-12 * tol


def test_texture_coordinates_move_by_a_small_fraction_of_a_texel(built):
    """s, t on each patch's grid of <= 2^-10 texel of its texture: t(u, v), measured in that
    patch's texels on a 33 x 33 grid, moves by <= sqrt(2)/2 * 2^-10 texel (6.9e-4; the texture
    fit's own RMS errors are ~2e-2 texel)."""
    from nmcompile.model import Patches

    pack, art, _ = built
    p = art.groups["patches"]
    exact = stage_atlas(pack).groups["patches_atlas"]["control_points"]
    before, after = Patches(dict(p, control_points=exact)), Patches(p)
    scale = np.maximum(p["atlas_rect"][:, 2:4] - 1, 1)
    texel = 2.0 ** -TEX_TEXEL_BITS
    pole = np.abs(p["control_points"][:, 3:].astype(np.float64) - exact[:, 3:]) * np.repeat(
        scale, np.diff(p["poles_offsets"]), axis=0)
    assert pole.max() <= 0.5 * texel * (1 + 1e-6)
    worst = 0.0
    for i in range(after.n_patches):
        d = p["domain"][i]
        moved = (_dense(after.texture_surface(i), d) - _dense(before.texture_surface(i), d))[:, :2] * scale[i]
        worst = max(worst, float(np.linalg.norm(moved, axis=1).max()))
    print(f"\n{pack.name}: texture poles move <= {pole.max():.3g} texel, t(u, v) <= {worst:.3g} texel")
    assert worst <= math.sqrt(2) / 2 * texel * (1 + 1e-6)


def test_the_net_residuals_round_trip():
    """The parallelogram residuals of control-point nets decode to the same integers, damaged nets
    (a size not a multiple of n_poles_v) and empty ones included."""
    from nmcompile.pack_codec import _net_residuals, _undo_net_residuals

    rng = np.random.default_rng(3)
    sizes = [(3, 4), (1, 1), (0, 0), (5, 2), (2, 7)]
    nv = np.array([b for _, b in sizes] + [4])
    counts = [a * b for a, b in sizes] + [7]  # the last: 7 poles, n_poles_v 4
    off = np.concatenate([[0], np.cumsum(counts)])
    q = rng.integers(-2 ** 28, 2 ** 28, (off[-1], 5))
    z = _net_residuals(q, off, nv)
    assert z.dtype == np.uint32 and np.array_equal(_undo_net_residuals(z, off, nv), q)
    # a smooth net: residuals of a bilinear grid vanish but for the first row and column
    i, j = np.meshgrid(np.arange(6), np.arange(5), indexing="ij")
    lin = np.stack([1000 * i + 7 * j + 3] * 5, axis=-1).reshape(-1, 5)
    z = _net_residuals(lin, np.array([0, 30]), np.array([5]))
    assert np.count_nonzero(z.reshape(6, 5, 5)[1:, 1:]) == 0


@pytest.mark.parametrize("version", ["2.0", "2.2"])
def test_an_older_2_x_pack_still_reads_everywhere(built, tmp_path, version):
    """The 2.0 layout (float32 control points) and the 2.2 layout (before 2.3's codes) of the same
    pack: read_pack gives the same arrays (2.0: less 2.2's instance placements); check and info
    say what they say of the 2.3 pack."""
    pack, art, _ = built
    old = (as_2_0 if version == "2.0" else as_2_2)(pack, tmp_path / f"old-{version}.nmpack")
    back = read_pack(old)
    assert back.version == version and art.version == VERSION
    assert back.attrs == art.attrs
    for g, ds in (layout_1_1(art.groups) if version == "2.0" else art.groups).items():
        assert set(back.groups[g]) == set(ds), g
        for k, v in ds.items():
            assert np.asarray(back.groups[g][k]).dtype == np.asarray(v).dtype, (g, k)
            assert np.array_equal(back.groups[g][k], v), (g, k)
    for cmd in ("check", "info"):
        res = [subprocess.run(NMCOMPILE + [cmd, str(f), "--json"], capture_output=True, text=True) for f in (old, pack)]
        assert res[0].returncode == res[1].returncode == 0, (res[0].stderr, res[1].stderr)
        a, b = json.loads(res[0].stdout), json.loads(res[1].stdout)
        assert a["version"] == version and b["version"] == VERSION
        if cmd == "check":
            assert a["problems"] == b["problems"]
        else:
            for k in ("patches", "seam_vertices", "seam_edges", "free_edges", "sae_deg", "atlas"):
                assert a[k] == b[k], k
    if version == "2.2":
        print(f"\n{pack.name}: 2.3 {pack.stat().st_size} bytes, 2.2 {old.stat().st_size} bytes")
        assert pack.stat().st_size < 0.9 * old.stat().st_size


def test_the_normals_code_is_lossless():
    """Every float16 bit pattern of x, y and z (NaN, infinities, -0 and subnormals included) comes back
    bit for bit, and so do random unit normals; a damaged code is named, not decoded."""
    from nmcompile.pack_codec import decode_normals, encode_normals

    rng = np.random.default_rng(7)
    bits = np.concatenate([np.arange(2 ** 16), rng.integers(0, 2 ** 16, 5 * 2 ** 16)]).astype(np.uint16)
    n = rng.permutation(bits).view(np.float16).reshape(-1, 64, 3)
    problems = []
    back = decode_normals(encode_normals(n), problems)
    assert not problems and np.array_equal(back.view(np.uint16), n.view(np.uint16))
    unit = rng.normal(size=(40, 50, 3))
    unit = (unit / np.linalg.norm(unit, axis=-1, keepdims=True)).astype(np.float16)
    code = encode_normals(unit)
    assert np.array_equal(decode_normals(code, problems).view(np.uint16), unit.view(np.uint16)) and not problems
    code[3, 5, 0] += 2 ** 20
    decode_normals(code, problems)
    assert problems == ["atlas/normals_code: x or y codes beyond float16"]


def test_the_atlas_decodes_to_the_atlas_stage_normals_and_index_map(built):
    """The 2.3 atlas (coded normals, index map derived) is the atlas stage's, texel for texel."""
    pack, art, _ = built
    at = stage_atlas(pack).groups["atlas"]
    got = art.groups["atlas"]
    flipped = art.groups["seamgraph/patches"]["flipped"]
    if not np.any(flipped):
        assert np.array_equal(got["normals"].view(np.uint16), at["normals"].view(np.uint16))
        assert np.array_equal(got["index_map"], at["index_map"])


def test_float32_cones_and_spheres_contain_the_float64_ones():
    """Rounded cones hold every direction within the float64 cone (its rim sampled), rounded
    spheres every point of the float64 sphere (its surface sampled), and SAE only rounds up."""
    from nmcompile.pack_codec import round_up_cones, round_up_spheres

    rng = np.random.default_rng(11)
    axis = rng.normal(size=(500, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cone = np.column_stack([axis, rng.uniform(0, np.pi, 500)])
    cone[:5, 3] = [0.0, 1e-9, np.pi, np.pi - 1e-12, 1e-4]
    c32 = round_up_cones(cone)
    assert c32.dtype == np.float32
    # rim directions of each float64 cone
    t = rng.normal(size=(500, 3))
    t -= np.sum(t * axis, axis=1, keepdims=True) * axis
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    rim = np.cos(cone[:, 3:4]) * axis + np.sin(cone[:, 3:4]) * t
    a32 = c32[:, :3].astype(np.float64)
    ang = np.arccos(np.clip(np.sum(rim * a32, axis=1) / np.linalg.norm(a32, axis=1), -1, 1))
    assert np.all(ang <= np.minimum(c32[:, 3].astype(np.float64), np.pi) + 1e-12)
    centre = rng.uniform(-1e4, 1e4, (500, 3))
    sphere = np.column_stack([centre, rng.uniform(0, 1e3, 500) ** rng.choice([1.0, 0.2], 500)])
    s32 = round_up_spheres(sphere)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    far = centre + sphere[:, 3:4] * d
    assert np.all(np.linalg.norm(far - s32[:, :3].astype(np.float64), axis=1) <= s32[:, 3].astype(np.float64))


def test_implied_datasets_are_stored_where_they_differ(built):
    """The datasets 2.3 leaves out where the rest of the pack implies them come back as they were,
    and one that differs from its implication (an edited flag, an odd point id) is stored and
    comes back too."""
    from nmcompile.pack_codec import DERIVED, compact_2_3

    pack, _, _ = built
    groups = expand_2_3(read_artifact(pack).groups, [])
    stored = compact_2_3(groups)
    implied = [(g, n) for (g, n), _ in DERIVED if n not in stored[g] and f"{n}_delta" not in stored[g]
               and n.replace("offsets", "counts") not in stored[g]]
    assert len(implied) == len(DERIVED), implied  # a pack nmcompile writes implies every one
    edited = {g: dict(ds) for g, ds in groups.items()}
    edited["patches"]["rational"] = groups["patches"]["rational"] ^ 1
    edited["seamgraph/points"]["graph_vertex"] = groups["seamgraph/points"]["graph_vertex"].copy()
    edited["seamgraph/points"]["graph_vertex"][-1] ^= 1
    edited["seamgraph/loops"]["row_point"] = groups["seamgraph/loops"]["row_point"][::-1].copy()
    problems = []
    back = expand_2_3(compact_2_3(edited), problems)
    assert not problems
    assert {"rational", "graph_vertex", "row_point"} <= set(compact_2_3(edited)["patches"]) | set(
        compact_2_3(edited)["seamgraph/points"]) | set(compact_2_3(edited)["seamgraph/loops"])
    for g, ds in edited.items():
        for k, v in ds.items():
            if k not in ("normal_cone", "bounding_sphere", "sae_deg"):  # rounded up again
                assert np.array_equal(np.asarray(back[g][k]).view(np.uint8), np.asarray(v).view(np.uint8)) \
                    if np.asarray(v).dtype.kind == "f" else np.array_equal(back[g][k], v), (g, k)


def test_the_pack_is_under_a_quarter_of_the_static_mesh(built):
    """Issue 12's bytes target, against OCCT's own mesh of the model at the pack's chordal tolerance
    (BRepMesh_IncrementalMesh, 0.5 rad, as bench_compile): float32 positions and normals and uint32
    indices. 2.2 packs were 0.346 of it on the filleted part."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS

    pack, art, _ = built
    reader = STEPControl_Reader()
    reader.ReadFile(str(model_path(pack.stem + ".step")))
    reader.TransferRoots()
    shape = reader.OneShape()
    BRepTools.Clean_s(shape)
    BRepMesh_IncrementalMesh(shape, float(art.attrs["chord_tol_mm"]), False, 0.5, False)
    nodes = triangles = 0
    exp = TopExp_Explorer(shape, TopAbs_FACE)
    while exp.More():
        tri = BRep_Tool.Triangulation_s(TopoDS.Face_s(exp.Current()), TopLoc_Location())
        if tri is not None:
            nodes, triangles = nodes + tri.NbNodes(), triangles + tri.NbTriangles()
        exp.Next()
    mesh = nodes * 24 + triangles * 12
    ratio = pack.stat().st_size / mesh
    print(f"\n{pack.name}: {pack.stat().st_size} bytes, static mesh {mesh} ({triangles} triangles): {ratio:.3f}")
    assert triangles > 0 and ratio <= 0.25


_FIRST = {"n_poles_u": -5, "degree_u": 1000}


@pytest.mark.parametrize("group, name", [("patches", "n_poles_u"), ("patches", "degree_u"),
                                         ("atlas", "normals_code"), ("seamgraph/points", "parent_delta"),
                                         ("patches", "domain_code"), ("seamgraph/loops", "row_delta")])
def test_a_pack_whose_codes_do_not_decode_is_refused_in_one_line(compiled, tmp_path, group, name):
    """Edited 2.3 datasets written with a valid content hash (so only decoding can tell): info and
    the previewer refuse the file in one line naming it, exit 65, no internal error."""
    pack = compiled("filleted_part.step")
    art = read_artifact(pack)
    groups = {g: dict(ds) for g, ds in art.groups.items()}
    v = np.asarray(groups[group][name])
    if name in _FIRST:
        v = v.copy()
        v[0] = _FIRST[name]
    elif name == "domain_code":
        v = v ^ np.int64(0x7FF0000000000000)  # infinities and NaNs
    else:
        v = (v.astype(np.int64) + 2 ** 31 + 7).astype(v.dtype)  # differences summing past int32 / float16
    groups[group][name] = v
    f = tmp_path / f"edited-{name}.nmpack"
    write_artifact(f, art.schema, groups, params=art.params, inputs=art.inputs, attrs=art.attrs, version=art.version)
    for cmd in (NMCOMPILE + ["info", str(f)], NMPREVIEW + [str(f), "-o", str(tmp_path / "x.png"), "--size", "64x48"]):
        res = subprocess.run(cmd, capture_output=True, text=True)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 65 and len(lines) == 1 and str(f) in lines[0], res.stderr
        assert "internal error" not in res.stderr
