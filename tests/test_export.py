"""glTF 2.0 export (``nmcompile export``, ``preview.gltf``), checked on the files it writes.

* the Khronos glTF-Validator (npm ``gltf-validator`` in tools/node, ``make
  setup``): 0 errors and 0 warnings, .glb and .gltf;
* every level welds by position into a closed surface on the closed solids
  (0 boundary, 0 non-manifold and 0 inconsistent edges);
* units (positions are the pack's box / 1000), unit tangents orthogonal to
  the normals with w = +-1, same bytes twice, the CLI's exit codes;
* the normal map shades like the exact surface: the viewer's lookup
  (bilinear, interpolated T/B/N) against the exact normal at random points;
* every level within its error of the trimmed OCCT face (``occt_oracle``,
  a seeded subset of the patches of the filleted part).

Plus a real browser: three.js's GLTFLoader in headless Chromium against
nmpreview's frame of the same triangles and camera.

Default-run cost about 25 s on one core besides compiling the packs (which
the rest of the suite shares); the wheel rim at the default levels (1e-4x
finest), as .gltf at resolution 2, is ``-m slow``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from conftest import GOOD_SHARED, ROOT
from nmcompile.preview.gltf import (
    ExportOptions,
    accessor,
    build_level,
    drawn_normals,
    export_gltf,
    image_size,
    read_glb,
)
from nmcompile.errors import OptionsError
from nmcompile.preview.meshio import edge_counts, weld

NODE_TOOLS = ROOT / "tools" / "node"


def validate(path) -> dict:
    """The validator's report of ``path`` (a dict, as validate.mjs prints it)."""
    node = shutil.which("node")
    if node is None or not (NODE_TOOLS / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the glTF validator is not installed: run `make setup` (npm ci --prefix tools/node)")
    r = subprocess.run([node, str(NODE_TOOLS / "validate.mjs"), str(path)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def assert_valid(path):
    rep = validate(path)
    issues = rep["issues"]
    bad = [m for m in issues["messages"] if m["severity"] <= 1]
    print(f"\n{Path(path).name}: validator {issues['numErrors']} errors, {issues['numWarnings']} warnings, "
          f"{issues['numInfos']} infos ({sorted({m['code'] for m in issues['messages']})})")
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, bad[:10]
    return rep


def run_cli(*args) -> int:
    """``nmcompile ARGS`` in process (the exit code)."""
    from nmcompile.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    return exc.value.code


def node_matrix(nd) -> np.ndarray:
    """4x4 of a node's translation / rotation (what the export writes; no scale or matrix)."""
    assert "matrix" not in nd and "scale" not in nd
    M = np.eye(4)
    x, y, z, w = nd.get("rotation", [0.0, 0.0, 0.0, 1.0])
    M[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    M[:3, 3] = nd.get("translation", [0.0, 0.0, 0.0])
    return M


class Prim(NamedTuple):
    """One primitive as a part node draws it (world positions in m, CAD axes)."""

    xyz: np.ndarray  # (n, 3) float64
    tri: np.ndarray  # (m, 3) int64
    normal: np.ndarray
    tangent: np.ndarray | None  # (n, 4); None in a primitive drawn with its vertex normals
    primitive: dict  # the glTF primitive
    patches: list  # the node's instance's patches, in the primitive's order
    faces: list  # their face ids
    instance: int


def levels_of(doc, buf) -> list[list[Prim]]:
    """Per level (scene): every part node's primitives, positions and vectors moved by the node
    transforms below the root (CAD axes, not the root's +Y up turn)."""
    out = []
    for sc in doc["scenes"]:
        prims = []
        root = doc["nodes"][sc["nodes"][0]]
        stack = [(c, np.eye(4)) for c in root.get("children", [])]
        while stack:
            i, parent = stack.pop(0)
            nd = doc["nodes"][i]
            M = parent @ node_matrix(nd)
            stack.extend((c, M) for c in nd.get("children", []))
            if "mesh" in nd:
                own = nd.get("extras", {}).get("nmcompile", {})
                for p in doc["meshes"][nd["mesh"]]["primitives"]:
                    a = p["attributes"]
                    xyz = accessor(doc, buf, a["POSITION"]).astype(np.float64) @ M[:3, :3].T + M[:3, 3]
                    n = accessor(doc, buf, a["NORMAL"]).astype(np.float64) @ M[:3, :3].T
                    t = None
                    if "TANGENT" in a:
                        t = accessor(doc, buf, a["TANGENT"]).astype(np.float64)
                        t[:, :3] = t[:, :3] @ M[:3, :3].T
                    # a shared mesh: the node lists this instance's patches, primitive by primitive
                    x = p["extras"]["nmcompile"]
                    patches, faces = x["patch"], x["face_id"]
                    if "mesh_of_instance" in own:
                        k = doc["meshes"][nd["mesh"]]["primitives"].index(p)
                        patches, faces = own["patch"][k], own["face_id"][k]
                    prims.append(Prim(xyz, accessor(doc, buf, p["indices"]).reshape(-1, 3).astype(np.int64), n, t,
                                      p, patches, faces, own.get("instance", -1)))
        out.append(prims)
    return out


def welded(prims):
    xyz = np.concatenate([p[0] for p in prims])
    base = np.cumsum([0] + [len(p[0]) for p in prims])[:-1]
    tri = np.concatenate([p[1] + b for p, b in zip(prims, base)])
    _, t, keep = weld(xyz, tri)
    return edge_counts(t[keep])


WHEEL_ERRORS = "1e-2x,1e-3x,3e-4x"


@pytest.fixture(scope="module")
def wheel(compiled, tmp_path_factory):
    """The wheel rim exported through the CLI at 1e-2x, 1e-3x and 3e-4x (the default
    finest level, 1e-4x, costs 6 s more: test_wheel_rim_default_levels, -m slow)."""
    pack = compiled("wheel_rim.step")
    out = tmp_path_factory.mktemp("export") / "wheel_rim.glb"
    assert run_cli("export", pack, "-o", out, "--errors", WHEEL_ERRORS, "-q") == 0
    return pack, out


def test_wheel_rim_glb_is_valid_and_watertight(wheel):
    check_wheel(*wheel, [3e-4, 1e-3, 1e-2])


def check_wheel(pack, out, rel):
    from nmcompile.preview.scene import load_scene

    rep = assert_valid(out)
    doc, buf = read_glb(out.read_bytes()) if out.suffix == ".glb" else (None, None)
    if doc is None:  # .gltf: the JSON and its .bin
        doc = json.loads(out.read_text())
        buf = (out.parent / doc["buffers"][0]["uri"]).read_bytes()
    scene = load_scene(pack)
    lv = doc["extras"]["nmcompile"]["levels"]
    assert [x["error_rel"] for x in lv] == pytest.approx(rel)
    assert rep["info"]["totalTriangleCount"] == sum(x["triangles"] for x in lv)  # every level's meshes
    # the pack's instance name paths are the node tree of every level
    names = [nd.get("name") for nd in doc["nodes"]]
    assert scene.instance_names and all(names.count(p.split("/")[-1]) >= len(lv) for p in scene.instance_names)
    # MSFT_lod: the finest level's root names the coarser roots, finest first, with one coverage each
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    assert root["extensions"]["MSFT_lod"]["ids"] == [doc["scenes"][k]["nodes"][0] for k in (1, 2)]
    cov = root["extras"]["MSFT_screencoverage"]
    assert len(cov) == 3 and cov[0] > cov[1] > cov[2] == 0
    bbox = np.asarray(scene.attrs["bbox_mm"]) / 1000.0
    for k, prims in enumerate(levels_of(doc, buf)):
        c = welded(prims)
        xyz = np.concatenate([p[0] for p in prims])
        tris = sum(len(p[1]) for p in prims)
        print(f"level {k}: {tris} triangles, welded {c}")
        assert tris == lv[k]["triangles"]
        assert c["boundary"] == 0, (k, c)
        assert c["non_manifold"] == 0 and c["inconsistent"] == 0, (k, c)
        # metres: the box of every level is the pack's box / 1000, within the level's error or
        # 1e-3 of the size (the pack's box is sampled on a grid: it misses the rim's y extremes
        # by 0.17 mm; a mm export would be 1000x off)
        tol = max(1e-3 * float(np.linalg.norm(bbox[1] - bbox[0])), 1e-3 * lv[k]["error_mm"])
        assert np.allclose(xyz.min(0), bbox[0], atol=tol) and np.allclose(xyz.max(0), bbox[1], atol=tol), k
        for p in prims:  # a normal-mapped primitive has TANGENT and TEXCOORD_0, a vertex-normal one neither
            n, t, mt = p.normal, p.tangent, doc["materials"][p.primitive["material"]]
            assert np.abs(np.linalg.norm(n, axis=1) - 1).max() < 1e-6
            assert (t is None) == ("normalTexture" not in mt) == ("TEXCOORD_0" not in p.primitive["attributes"])
            if t is None:
                continue
            assert np.abs(np.linalg.norm(t[:, :3], axis=1) - 1).max() < 1e-6
            assert np.abs(np.einsum("ij,ij->i", n, t[:, :3])).max() < 1e-6
            assert set(np.unique(t[:, 3]).tolist()) <= {-1.0, 1.0}


def test_small_models_gltf_and_glb_valid(compiled, tmp_path):
    """filleted part (closed) and surface soup (open, two-sided) through the CLI, .gltf
    and .glb, two levels: valid, watertight where closed; the .gltf's buffers
    and images are files beside it."""
    for name, closed, suffixes in (("filleted_part.step", True, (".glb",)),
                                   ("surface_soup.iges", False, (".glb", ".gltf"))):
        pack = compiled(name)
        stem = Path(name).stem
        for suffix in suffixes:
            out = tmp_path / f"{stem}{suffix}"
            assert run_cli("export", pack, "-o", out, "--errors", "1e-2x,1e-3x", "-q") == 0
            assert_valid(out)
        if ".gltf" in suffixes:
            doc = json.loads((tmp_path / f"{stem}.gltf").read_text())
            assert doc["buffers"][0]["uri"] == f"{stem}.bin" and (tmp_path / f"{stem}.bin").is_file()
            assert [im["uri"] for im in doc["images"]] == [f"{stem}_lod0.png", f"{stem}_lod1.png"]
            assert all((tmp_path / im["uri"]).is_file() for im in doc["images"])
        gdoc, buf = read_glb((tmp_path / f"{stem}.glb").read_bytes())
        assert any(m.get("doubleSided") for m in gdoc["materials"]) == (not closed)
        for prims in levels_of(gdoc, buf):
            c = welded(prims)
            if closed:
                assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0, c
            else:
                assert c["boundary"] > 0 and c["non_manifold"] == 0


def test_export_is_deterministic(compiled, tmp_path):
    from nmcompile.preview.scene import load_scene

    pack = compiled("surface_soup.iges")
    opts = ExportOptions(errors=("1e-2x", "2e-3x"))
    a = export_gltf(load_scene(pack), opts, name="surface_soup").glb_bytes()
    b = export_gltf(load_scene(pack), opts, name="surface_soup").glb_bytes()
    assert hashlib.sha256(a).hexdigest() == hashlib.sha256(b).hexdigest()
    # the order the errors are given in does not matter: levels are finest first
    c = export_gltf(load_scene(pack), ExportOptions(errors=("2e-3x", "1e-2x")), name="surface_soup").glb_bytes()
    assert c == a


def _bilinear(img, u, v):
    """glTF's texture lookup: UV (0, 0) is the first texel's corner, clamp to edge, linear."""
    H, W = img.shape[:2]
    x = np.clip(u * W - 0.5, 0, W - 1)
    y = np.clip(v * H - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy) + img[y1, x0] * (1 - fx) * fy
            + img[y1, x1] * fx * fy)


def _unit(a):
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def test_normal_map_shading(compiled):
    """At the coarse level (1e-2x) of the wheel rim: at a random point of every
    triangle, the normal a viewer reconstructs (bilinear lookup of the 8-bit map,
    T, B = cross(N, T) w and N interpolated and normalized; the interpolated
    vertex normals on the triangles drawn without the map) against the exact
    normal the map means to give there: at the surface point closest to the
    drawn point (Newton from the interpolated parameter), or at that parameter
    where the two normals part by more than CLOSEST_DEG (``drawn_normals``). Measured: mean
    0.36 deg, p95 1.3; the interpolated vertex normals alone: mean 1.76, p95 5.8."""
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    scene = load_scene(compiled("wheel_rim.step"))
    lev = build_level(scene, 1e-2 * recorded_extent(scene.attrs), 1)
    img = lev.image.astype(np.float64) / 127.5 - 1.0
    IH, IW = image_size(scene, 1)
    assert img.shape[:2] == (IH, IW) and IH & (IH - 1) == 0
    rect = scene.patches["atlas_rect"].astype(np.float64)
    rng = np.random.default_rng(3)
    err_map, err_vertex, err_drawn_vertex = [], [], []
    for i, m in sorted(lev.meshes.items()):
        T, w = lev.tangent[i]
        N = m.normal
        B = np.cross(N, T) * w[:, None]
        x0, y0, W, H = rect[i]
        tex = np.column_stack([(x0 + m.st[:, 0] * (W - 1) + 0.5) / IW, (y0 + m.st[:, 1] * (H - 1) + 0.5) / IH])
        b = rng.dirichlet(np.ones(3), size=len(m.triangles))

        def at(a):
            return np.einsum("nj,njd->nd", b, a[m.triangles])

        exact = drawn_normals(scene.geometry[i], at(m.uv), at(m.xyz))
        t = at(tex)
        c = _bilinear(img, t[:, 0], t[:, 1])
        seen = _unit(_unit(at(T)) * c[:, :1] + _unit(at(B)) * c[:, 1:2] + _unit(at(N)) * c[:, 2:3])
        seen[~lev.mapped[i]] = _unit(at(N))[~lev.mapped[i]]

        def deg(a):
            return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, exact), -1, 1)))
        err_drawn_vertex.append(deg(seen)[~lev.mapped[i]])
        err_map.append(deg(seen))
        err_vertex.append(deg(_unit(at(N))))
    em, ev = np.concatenate(err_map), np.concatenate(err_vertex)
    print(f"\nnormal map: mean {em.mean():.3f} median {np.median(em):.3f} p95 {np.quantile(em, 0.95):.3f} deg; "
          f"vertex normals: mean {ev.mean():.3f} median {np.median(ev):.3f} p95 {np.quantile(ev, 0.95):.3f} deg "
          f"over {len(em)} points")
    assert em.mean() < 0.6 and np.quantile(em, 0.95) < 1.5 and em.mean() < 0.4 * ev.mean()
    # the triangles drawn with their vertex normals (a third of them) stay near the 0.25 deg of
    # the rule (measured at the edge midpoints and centroid) at random points: mean 0.07, max 0.33
    ed = np.concatenate(err_drawn_vertex)
    print(f"vertex-normal triangles: {len(ed)}, mean {ed.mean():.3f} max {ed.max():.3f} deg")
    assert len(ed) > 0.1 * len(em) and ed.mean() < 0.1 and ed.max() < 0.5


def test_levels_within_error_of_trimmed_face(compiled, tmp_path):
    """Every level of the filleted part within e + chord_tol + sewing gap of the
    trimmed OCCT face (the bound of tests/test_trimmed_error.py for seam
    triangles, taken for all), at the centroid and edge midpoints of the
    triangles of a seeded third of the patches, read back from the GLB
    (float32 metres)."""
    name = "filleted_part.step"
    out = tmp_path / "f.glb"
    assert run_cli("export", compiled(name), "-o", out, "-q") == 0
    assert_within_trimmed_faces(name, compiled(name), out)


def assert_within_trimmed_faces(name, pack, out, share=0.34, slack_mm=0.0):
    """Every level of ``out`` within e + chord_tol + gap (+ ``slack_mm``) of the trimmed OCCT
    faces of each node's instance, on a seeded ``share`` of the patches."""
    from nmcompile.preview.scene import load_scene
    from occt_oracle import sample_triangles
    from test_trimmed_error import faces_of

    doc, buf = read_glb(out.read_bytes())
    scene = load_scene(pack)
    faces = faces_of(name)
    chord = float(scene.attrs["chord_tol_mm"])
    gap = np.zeros(scene.n_patches)
    np.maximum.at(gap, scene.seam["incidences"]["patch"], scene.seam["incidences"]["gap_mm"])
    rng = np.random.default_rng(7)
    pick = set(np.nonzero(rng.random(scene.n_patches) < share)[0].tolist())
    lv = doc["extras"]["nmcompile"]["levels"]
    for k, prims in enumerate(levels_of(doc, buf)):
        e = lv[k]["error_mm"]
        worst = 0.0
        n_pts = 0
        for xyz, tri, _, _, p, patches, fids, _ in prims:
            x = p["extras"]["nmcompile"]
            fv = x["first_vertex"] + [len(xyz)]
            ft = x["first_triangle"] + [len(tri)]
            for j, (patch, fid) in enumerate(zip(patches, fids)):
                if patch not in pick:
                    continue
                t = tri[ft[j]:ft[j + 1]] - fv[j]
                pts, _, _ = sample_triangles(xyz[fv[j]:fv[j + 1]] * 1000.0, t, 0, rng)
                d, _ = faces.distances(int(fid), pts, instance=int(scene.patches["instance"][patch]))
                bound = e + chord + gap[patch] + slack_mm + 1e-6 * 1000.0 * np.abs(xyz).max()  # + float32 metres
                worst = max(worst, float((d / bound).max()))
                n_pts += len(pts)
        print(f"level {k} (e {e:.4g} mm): {n_pts} samples, max distance / bound {worst:.3f}")
        assert n_pts > 0 and worst <= 1.0


ASSEMBLY = [m for m in ("as1_assembly_pythonocc.stp",) if m in GOOD_SHARED]


@pytest.mark.parametrize("name", ASSEMBLY)
def test_instances_share_their_part_mesh(compiled, tmp_path, name):
    """as1 places 5 parts 18 times: each level writes 5 meshes, every part node carries its
    instance's placement (the pack's transform, as translation + unit rotation), and each
    instance, drawn through its node from the shared mesh, is within its level's error of its
    own trimmed OCCT faces and welds closed; the GLB is well under the un-instanced one's bytes."""
    from nmcompile.preview.scene import load_scene

    pack = compiled(name)
    out, flat = tmp_path / "a.glb", tmp_path / "flat.glb"
    assert run_cli("export", pack, "-o", out, "--errors", "1e-2x,1e-3x", "-q") == 0
    assert_valid(out)
    scene = load_scene(pack)
    parts = np.unique(scene.instance_parts)
    n_inst = len(scene.instance_names)
    assert len(parts) < n_inst
    doc, buf = read_glb(out.read_bytes())
    assert len(doc["meshes"]) == 2 * len(parts)
    for L, prims in enumerate(levels_of(doc, buf)):
        assert sorted({p.instance for p in prims}) == list(range(n_inst))
        for k in range(n_inst):
            mine = [p for p in prims if p.instance == k]
            # a patch is in one primitive or two (its normal-mapped and vertex-normal triangles)
            assert sorted({q for p in mine for q in p.patches}) == np.nonzero(scene.patches["instance"] == k)[0].tolist()
            c = welded(mine)
            assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0, (L, k, c)
    for nd in doc["nodes"]:
        k = nd.get("extras", {}).get("nmcompile", {}).get("instance")
        if k is None:
            continue
        assert abs(np.linalg.norm(nd.get("rotation", [0, 0, 0, 1])) - 1) < 1e-9
        M = node_matrix(nd)
        T = scene.instance_transforms[k]
        assert np.allclose(M[:3, :3], T[:, :3], atol=1e-12) and np.allclose(M[:3, 3], T[:, 3] * 1e-3, atol=1e-12)
    # the shared mesh moves by rigid placements: the bound gains the pack's pole tolerance (chord_tol / 8)
    assert_within_trimmed_faces(name, pack, out, share=0.5, slack_mm=float(scene.attrs["chord_tol_mm"]) / 8)
    assert run_cli("export", pack, "-o", flat, "--errors", "1e-2x,1e-3x", "--no-instancing", "-q") == 0
    assert_valid(flat)
    fdoc, _ = read_glb(flat.read_bytes())
    assert len(fdoc["meshes"]) == 2 * n_inst
    print(f"{name}: {out.stat().st_size} bytes instanced, {flat.stat().st_size} not")
    assert out.stat().st_size < 0.6 * flat.stat().st_size


def test_bad_input_exit_codes(compiled, tmp_path, capsys):
    pack = compiled("surface_soup.iges")
    assert run_cli("export", tmp_path / "missing.nmpack", "-o", tmp_path / "a.glb") == 66
    junk = tmp_path / "junk.nmpack"
    junk.write_bytes(b"not an hdf5 file at all")
    assert run_cli("export", junk, "-o", tmp_path / "a.glb") == 65
    assert run_cli("export", pack, "-o", pack) == 64  # .nmpack is not an output format
    copy = tmp_path / "in.glb"
    shutil.copy(pack, copy)  # a pack named .glb, exported over itself
    assert run_cli("export", copy, "-o", copy) == 73
    side = tmp_path / "m.bin"
    shutil.copy(pack, side)  # a .gltf whose buffer file would overwrite the input
    assert run_cli("export", side, "-o", tmp_path / "m.gltf") == 73
    assert copy.read_bytes() == side.read_bytes() == Path(pack).read_bytes()
    for bad in ("1e-2x,abc", "", "0", "1e-2x,1e-2x", "1e-9x"):
        assert run_cli("export", pack, "-o", tmp_path / "b.glb", "--errors", bad) == 64, bad
    assert run_cli("export", pack, "-o", tmp_path / "b.glb", "--resolution", "3") == 64
    for bad in (("--errors", "1e-2x", "--distances", "3x"), ("--distances", "0"), ("--distances", "abc"),
                ("--distances", "3x", "--pixel-error", "0"), ("--distances", "3x", "--fov", "0")):
        assert run_cli("export", pack, "-o", tmp_path / "b.glb", *bad) == 64, bad
    assert run_cli("export", pack, "-o", tmp_path / "nofolder" / "b.glb") == 73
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and all(ln.startswith("nmcompile: error:") for ln in lines), lines
    assert "export" in err and not (tmp_path / "b.glb").exists()


def test_levels_at_viewing_distances(compiled, tmp_path):
    """--distances: each level's error is --pixel-error pixels at its distance on a
    1080-pixel-high screen at --fov, and the MSFT_screencoverage hints switch levels
    at those distances (the screen-height share the extent covers there)."""
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    pack = compiled("surface_soup.iges")
    out = tmp_path / "d.glb"
    assert run_cli("export", pack, "-o", out, "--distances", "10x,2x", "--pixel-error", "2", "--fov", "40", "-q") == 0
    assert_valid(out)
    extent = recorded_extent(load_scene(pack).attrs)
    doc, _ = read_glb(out.read_bytes())
    lv = doc["extras"]["nmcompile"]["levels"]
    height = 2 * np.tan(np.radians(20.0))  # the screen's height in mm per mm of distance
    want = [2 * height * d * extent / 1080 for d in (2, 10)]  # finest (nearest) first
    assert np.allclose([x["error_mm"] for x in lv], want, rtol=1e-12)
    cov = doc["nodes"][doc["scenes"][0]["nodes"][0]]["extras"]["MSFT_screencoverage"]
    assert np.isclose(cov[0], min(1.0, 1 / (height * 10)), rtol=1e-5) and cov[1] == 0.0


def test_options_validate():
    with pytest.raises(Exception, match="export"):
        ExportOptions(errors=()).validate()
    with pytest.raises(Exception, match="export"):
        ExportOptions(up="x").validate()
    for bad in (-0.1, 6.0, True, "0.25"):
        with pytest.raises(OptionsError, match="export: --vertex-normals"):
            ExportOptions(vertex_deg=bad).validate()
    e = ExportOptions(errors=("0.5", "1e-3x")).level_errors(1000.0, 0.01)
    assert e.tolist() == [0.5, 1.0]
    assert ExportOptions(errors=("1e-5x",)).level_errors(1000.0, 0.07).tolist() == [0.07]  # chord floor


@pytest.mark.slow
def test_wheel_rim_default_levels(compiled, tmp_path):
    """The default levels (1e-4x finest), as .gltf at resolution 2: valid and watertight."""
    pack = compiled("wheel_rim.step")
    out = tmp_path / "w.gltf"
    assert run_cli("export", pack, "-o", out, "--resolution", "2", "-q") == 0
    check_wheel(pack, out, [1e-4, 1e-3, 1e-2])


# --------------------------------------------------------------------------
# a real browser: three.js's GLTFLoader in headless Chromium against nmpreview (tests/browser.py)

@pytest.mark.parametrize("name", ["wheel_rim.step"] + ASSEMBLY)
def test_browser_frame_matches_nmpreview(compiled, tmp_path, name):
    """The coarse level (1e-2x) of the wheel rim in three.js (headless
    Chromium, SwiftShader WebGL), view-space normals with the normal map,
    against nmpreview's frame of the same triangles and camera: the covered
    pixels overlap (IoU >= 0.98), and the browser's per-pixel normal is
    within a mean 1.5 deg of the exact normal of the surface point nmpreview
    sees there (its ``surface-id`` frame: patch and (u, v) per pixel).  Why
    1.5 deg: the 8-bit map (mean 0.3-0.4 deg, test_normal_map_shading) plus
    the 8-bit frame (a step of 1/255 in n * 0.5 + 0.5 is 0.45 deg per
    component).  Without the map the same pixels are worse by more than 2x
    (the map matters, and the frames line up). The assembly (as1) checks that three.js
    places the shared meshes where nmpreview draws the pack's placed patches; its planes and
    cylinders gain little from a map, so only the overlap and the 1.5 deg are asserted there."""
    from browser import browser_frame, exact_normals, normal_error
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.view import auto_camera
    from nmcompile.scale import recorded_extent
    from scipy.ndimage import binary_erosion

    pack = compiled(name)
    glb = tmp_path / "w.glb"
    assert run_cli("export", pack, "-o", glb, "--errors", "1e-2x", "-q") == 0
    scene = load_scene(pack)
    cam = auto_camera(scene.bounds, (320, 240), 35.0)
    mask_ref, exact = exact_normals(scene, tessellate_cut(scene, 1e-2 * recorded_extent(scene.attrs))[0], cam)
    errs = {}
    for mode in ("normals", "nomap"):
        img = browser_frame(glb, cam, 0, mode, tmp_path)
        shown = img[..., 3] > 0
        iou = (shown & mask_ref).sum() / (shown | mask_ref).sum()
        both = binary_erosion(shown & mask_ref, iterations=1)  # silhouette pixels rasterize differently
        ang = normal_error(img, exact, both, cam)
        errs[mode] = ang
        print(f"\nbrowser {mode}: IoU {iou:.4f} with nmpreview, normal error mean {ang.mean():.3f} p95 "
              f"{np.quantile(ang, 0.95):.3f} deg over {both.sum()} pixels")
        assert iou >= 0.98
    assert errs["normals"].mean() < 1.5
    if name == "wheel_rim.step":
        assert errs["normals"].mean() < 0.5 * errs["nomap"].mean()
