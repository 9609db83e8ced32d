"""``nmpreview --mesh-out`` (binary PLY of a frame or of a cut) and the watertightness of cuts.

The PLY is read back with ``preview.meshio.read_ply`` and welded by exact
position (``weld``: seam vertices come from the Seam Graph, so one seam
point is bitwise the same on both patches); a closed solid (wheel_rim) must
then have no boundary and no non-manifold edge, and no two triangles may use
an edge in the same direction (orientation).  Mixed cuts: errors drawn
log-uniformly in [1e-3, 1e-2] x the model's size, seeded; 3 seeds here,
through the PLY path (test_preview sweeps 20 per closed model in process).
Every case prints its counts (``-s``).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from nmcompile.preview.lod import tessellate_cut
from nmcompile.preview.meshio import concatenate, edge_counts, read_ply, weld
from nmcompile.scale import recorded_extent

NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
MODEL = "wheel_rim.step"  # a closed solid


def run(*args):
    return subprocess.run(NMPREVIEW + [str(a) for a in args], capture_output=True, text=True)


@pytest.fixture(scope="module")
def pack(compiled):
    return compiled(MODEL)


@pytest.fixture(scope="module")
def scene(pack):
    from nmcompile.preview.scene import load_scene

    return load_scene(pack)


def mixed_errors(scene, seed):
    """Log-uniform in [1e-3, 1e-2] x size: the same draws as test_preview's mixed-cut sweep for one seed."""
    ext = recorded_extent(scene.attrs)
    return ext * 10 ** np.random.default_rng(seed).uniform(-3.0, -2.0, scene.n_patches)


def welded_counts(xyz, tri):
    _, t, keep = weld(xyz, tri)
    c = edge_counts(t[keep])
    c["degenerate"] = int((~keep).sum())
    return c


def write_errors(path, errors):
    path.write_text(json.dumps([None if not np.isfinite(x) else float(x) for x in errors]))
    return path


def test_ply_round_trip_is_exact(tmp_path):
    from nmcompile.preview.meshio import write_ply

    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(50, 3)) * 1e3
    tri = rng.integers(0, 50, size=(80, 3))
    patch = rng.integers(0, 7, size=80).astype(np.int32)
    p = tmp_path / "a.ply"
    write_ply(p, xyz, tri, patch, comments=["one", "two\nlines"])
    m = read_ply(p)
    assert np.array_equal(m["xyz"], xyz) and np.array_equal(m["triangles"], tri)
    assert np.array_equal(m["patch"], patch) and m["comments"] == ["one", "two lines"]
    head = p.read_bytes()[:400].split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in head
    assert "property double x" in head and "property list uchar int vertex_indices" in head
    assert "property int patch" in head
    # 24 bytes a vertex, 1 + 12 + 4 a face
    assert p.stat().st_size == len(head) + len("end_header\n") + 50 * 24 + 80 * 17
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left nothing behind
    vtk = pytest.importorskip("vtk")  # another reader (cadquery's VTK): same faces (it keeps float32 points)
    from vtk.util.numpy_support import vtk_to_numpy

    r = vtk.vtkPLYReader()
    r.SetFileName(str(p))
    r.Update()
    out = r.GetOutput()
    assert np.array_equal(vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3), tri)
    assert np.allclose(vtk_to_numpy(out.GetPoints().GetData()), xyz, rtol=1e-6)


def test_uniform_cut_ply_is_watertight_and_deterministic(pack, scene, tmp_path):
    """--patch-errors with one error for every patch (1e-3 x size), through
    the CLI, twice: identical bytes; welded, 0 boundary, 0 non-manifold."""
    e = np.full(scene.n_patches, 1e-3 * recorded_extent(scene.attrs))
    errs = write_errors(tmp_path / "e.json", e)
    outs = [tmp_path / "a.ply", tmp_path / "b.ply"]
    for o in outs:
        r = run(pack, "--patch-errors", errs, "--mesh-out", o, "--json", "-q")
        assert r.returncode == 0, r.stderr
    assert outs[0].read_bytes() == outs[1].read_bytes()
    res = json.loads(r.stdout)
    m = read_ply(outs[0])
    assert res["triangles"] == len(m["triangles"]) and res["vertices"] == len(m["xyz"])
    assert m["patch"].min() >= 0 and m["patch"].max() < scene.n_patches
    assert np.all(np.diff(m["patch"]) >= 0)  # ascending patch order
    # every patch has triangles (none vanishes at 1e-3 x size on this model)
    assert set(np.unique(m["patch"]).tolist()) == set(range(scene.n_patches)) - set(res["empty"])
    assert res["empty"] == []
    c = welded_counts(m["xyz"], m["triangles"])
    print(f"\nuniform 1e-3x: {len(m['triangles'])} triangles, welded {c}")
    assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0


def test_uniform_coarse_cut_is_watertight(scene):
    """1e-2 x size on the wheel rim: before the seamgraph stage refused steps
    that double a 3D segment, patches 195 and 198 each ran one welded edge
    twice (a circle down to a diameter: 1 non-manifold edge, 2 same-direction
    uses)."""
    e = np.full(scene.n_patches, 1e-2 * recorded_extent(scene.attrs))
    xyz, tri, patch = concatenate(tessellate_cut(scene, e)[0])
    c = welded_counts(xyz, tri)
    print(f"\nuniform 1e-2x: {len(tri)} triangles, welded {c}")
    assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0


def _mixed(scene, seed):
    e = mixed_errors(scene, seed)
    meshes, cu = tessellate_cut(scene, e)
    xyz, tri, patch = concatenate(meshes)
    c = welded_counts(xyz, tri)
    vanished = set(np.nonzero(cu["vanished"])[0].tolist())
    empty = sorted(i for i, m in meshes.items() if not len(m.triangles) and not m.folds and i not in vanished)
    print(f"\nmixed seed {seed}: {len(tri)} triangles, welded {c}, patches without triangles {empty}")
    return c, empty, set(np.unique(patch).tolist())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mixed_cut_is_watertight(scene, seed):
    """A seeded random error per patch (10x spread): welded, the closed
    solid has no boundary and no non-manifold edge and every patch the Seam
    Graph keeps has triangles."""
    c, empty, present = _mixed(scene, seed)
    assert empty == []
    assert c["boundary"] == 0 and c["non_manifold"] == 0 and c["inconsistent"] == 0


def test_mixed_cut_through_the_cli_matches_in_process(pack, scene, tmp_path):
    """The CLI writes the same mesh for a mixed cut with skipped (null)
    patches; patch ids are those with an error."""
    e = mixed_errors(scene, 7)
    e[::5] = np.inf  # skipped
    o = tmp_path / "m.ply"
    r = run(pack, "--patch-errors", write_errors(tmp_path / "e.json", e), "--mesh-out", o, "-q")
    assert r.returncode == 0, r.stderr
    m = read_ply(o)
    xyz, tri, patch = concatenate(tessellate_cut(scene, e)[0])
    assert np.array_equal(xyz, m["xyz"]) and np.array_equal(tri, m["triangles"]) and np.array_equal(patch, m["patch"])
    assert set(np.unique(m["patch"]).tolist()) <= set(np.nonzero(np.isfinite(e))[0].tolist())
    assert not np.isin(np.arange(0, scene.n_patches, 5), m["patch"]).any()
    c = welded_counts(m["xyz"], m["triangles"])
    print(f"\nmixed seed 7, every 5th patch skipped: welded {c}")
    assert c["boundary"] > 0  # the skipped patches' holes


def test_frame_mesh_out_matches_the_frame(pack, tmp_path):
    """--mesh-out with the camera options and no -o: the frame's triangles,
    as its statistics count them; no PNG is written."""
    o = tmp_path / "f.ply"
    r = run(pack, "--mesh-out", o, "--size", "320x240", "--json", "-q")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    m = read_ply(o)
    assert len(m["triangles"]) == st["triangles"] and len(m["xyz"]) == st["vertices"]
    assert len(np.unique(m["patch"])) <= st["visible"]
    assert any(c.startswith("eye ") for c in m["comments"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.ply"]


def test_patch_errors_file_is_checked(tmp_path):
    """The --patch-errors reader: one line naming the file and the entry, exit 65."""
    from nmcompile.errors import BadInputError
    from nmcompile.preview.cli import read_patch_errors

    cases = {
        "bad.json": ("[0.1, 0.2,", "not valid JSON"),
        "short.json": ("[0.5, 0.5]", "2 errors, the model has 3 patches"),
        "negative.json": ("[0.5, -1.0, 0.5]", "entry 1 is -1.0"),
        "zero.json": ("[0, 0.5, 0.5]", "entry 0 is 0"),
        "nan.json": ("[0.5, NaN, 0.5]", "entry 1 is nan"),
        "text.json": ('["a", 0.5, 0.5]', 'entry 0 is "a"'),
        "bool.json": ("[true, 0.5, 0.5]", "entry 0 is true"),
        "object.json": ('{"e": 1}', "must be a JSON list"),
    }
    for name, (text, msg) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(BadInputError) as exc:
            read_patch_errors(tmp_path / name, 3)
        assert exc.value.exit_code == 65 and msg in str(exc.value) and name in str(exc.value), (name, str(exc.value))
        assert "\n" not in str(exc.value)
    (tmp_path / "ok.json").write_text("[0.5, null, Infinity]")
    assert np.array_equal(read_patch_errors(tmp_path / "ok.json", 3), [0.5, np.inf, np.inf])


def test_mesh_out_errors(pack, scene, tmp_path):
    """Exit codes through the CLI: 65 bad file, 66 missing, 64 usage, 73 output."""
    n = scene.n_patches
    o = tmp_path / "o.ply"
    cases = {
        "bad.json": ("[0.1, 0.2,", "not valid JSON"),
        "short.json": (json.dumps([0.5] * (n - 1)), f"{n - 1} errors, the model has {n} patches"),
        "negative.json": (json.dumps([0.5] * (n - 1) + [-1.0]), f"entry {n - 1} is -1.0"),
    }
    for name, (text, msg) in cases.items():
        (tmp_path / name).write_text(text)
        r = run(pack, "--patch-errors", tmp_path / name, "--mesh-out", o)
        assert r.returncode == 65, (name, r.returncode, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0] and name in lines[0], (name, r.stderr)
    r = run(pack, "--patch-errors", tmp_path / "missing.json", "--mesh-out", o)
    assert r.returncode == 66
    r = run(pack, "--patch-errors", tmp_path / "short.json")  # nothing to write
    assert r.returncode == 64
    r = run(pack, "--mesh-out", o, "--path", tmp_path / "short.json")
    assert r.returncode == 64 and "--path" in r.stderr
    r = run(pack, "--mesh-out", pack)  # over the input
    assert r.returncode == 73 and "is the input" in r.stderr
    r = run(pack, "--mesh-out", tmp_path / "short.json", "--patch-errors", tmp_path / "short.json")
    assert r.returncode == 73
    assert not o.exists()
