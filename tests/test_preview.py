"""The previewer on real compiled models: cracks, LOD monotonicity, budgets,
every shading mode, identical output, error bounds, and the CLI contract."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import GOOD_SHARED

NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
CLOSED = ("filleted_part.step", "wheel_rim.step")


def run(cmd, *args):
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True)


@pytest.fixture(scope="session")
def packs(compiled):
    """The sample models compiled once per session (in process: the compile CLI is test_compile's)."""
    return {name: compiled(name) for name in CLOSED + ("car_body.step",)}


@pytest.fixture(scope="session")
def scenes(packs):
    from nmcompile.preview.scene import load_scene

    return {k: load_scene(p) for k, p in packs.items()}


@pytest.fixture(scope="session")
def renderer_of(scenes):
    from nmcompile.preview.render import Renderer

    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = Renderer(scenes[name])
        return cache[name]

    return get


def _views(scene, n=6, size=(320, 240)):
    from nmcompile.preview.view import auto_camera

    dirs = [(1, -1.6, 0.9), (-1, 1, 0.4), (0.2, 0.1, -1), (1, 0.2, 0.05), (-0.3, -1, -0.6), (0.05, 0.05, 1)]
    ups = [(0, 0, 1)] * 5 + [(0, 1, 0)]
    return [auto_camera(scene.bounds, size, 35, d, u) for d, u in list(zip(dirs, ups))[:n]]


def _boundary_edges(m):
    """Edges used by one triangle of a patch mesh, as sorted vertex pairs."""
    e = np.sort(np.concatenate([m.triangles[:, [0, 1]], m.triangles[:, [1, 2]], m.triangles[:, [2, 0]]]), axis=1)
    u, c = np.unique(e, axis=0, return_counts=True)
    return u[c == 1]


@pytest.mark.parametrize("name", CLOSED)
def test_no_cracks_geometric(scenes, name):
    """Mixed cut from a close, wide view with every patch kept: each mesh's
    boundary runs through Seam Graph points only, those points have one 3D
    position whichever patch uses them, and every boundary edge of a closed
    model is used by exactly two patches."""
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.view import Camera

    scene = scenes[name]
    c, r = scene.bounds
    scene_all = type(scene)(**{k: getattr(scene, k) for k in scene.__dataclass_fields__})
    scene_all.__dict__["two_sided"] = np.ones(scene.n_patches, bool)  # no back-face culling
    # 0.8 r: near enough that the nearest visible points spread the errors 6-8x
    cam = Camera(tuple(c + np.array([0.9, -0.6, 0.5]) * 0.8 * r), tuple(c), (0, 0, 1), 150, 640, 480
                 ).with_depth_range(c, r)
    meshes, stats = Lod(scene_all, LodOptions(pixel_error=0.67, normal_mapped=False)).frame(cam)
    assert stats["visible"] == scene.n_patches
    errors = [m.target for m in meshes.values()]
    assert max(errors) > 4 * min(errors)  # the cut really is mixed
    pos = {}
    counts = {}
    for i, m in meshes.items():
        be = _boundary_edges(m)
        assert np.all(m.seam_point[be] >= 0), f"patch {i}: a boundary vertex is not a Seam Graph point"
        for p, x in zip(m.seam_point[m.seam_point >= 0], m.xyz[m.seam_point >= 0]):
            q = pos.setdefault(int(p), x)
            assert np.array_equal(q, x), f"patch {i}: seam point {p} moved"
        for a, b in np.sort(m.seam_point[be], axis=1):
            if a != b:  # both ends on one 3D point: a pole, with no neighbour
                counts[(a, b)] = counts.get((a, b), 0) + 1
    n = np.array(list(counts.values()))
    assert len(n) > 100
    assert np.all((n >= 2) & (n % 2 == 0)), f"{int(np.sum(n == 1))} of {len(n)} seam edges have one side only"


def weld(meshes):
    """(boundary edges, non-manifold edges, triangles) of the meshes welded by exact position."""
    X = np.concatenate([m.xyz for m in meshes.values()])
    base = np.cumsum([0] + [len(m.xyz) for m in meshes.values()])[:-1]
    T = np.concatenate([m.triangles + b for m, b in zip(meshes.values(), base)])
    _, vid = np.unique(X, axis=0, return_inverse=True)
    F = vid.ravel()[T]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    _, n = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1),
                     axis=0, return_counts=True)
    return int((n == 1).sum()), int((n > 2).sum()), len(F)


def _mixed_cut_welds(scene, e0, seeds):
    from nmcompile.preview.lod import tessellate_cut

    rows = []
    for seed in seeds:
        e = e0 * 10 ** np.random.default_rng(seed).uniform(0, 1, scene.n_patches)
        meshes, cu = tessellate_cut(scene, e)
        vanished = set(np.nonzero(cu["vanished"])[0].tolist())
        # a patch folded flat (every triangle with its mirror: closed seams down
        # to two points and its surface within its error of them) draws nothing
        # (or all its triangles were fins with a neighbour: ``cancel_fins``)
        empty = {i for i, m in meshes.items() if not len(m.triangles) and not m.folds and not m.fins}
        missing = set(range(scene.n_patches)) - set(meshes) - vanished
        assert not missing, (seed, missing)
        assert not empty - vanished, (seed, empty - vanished)
        rows.append(weld(meshes) + (len(cu["untangled"]),))
    return rows


@pytest.mark.parametrize("name", CLOSED)
def test_mixed_cuts_are_watertight(scenes, name):
    """20 seeded random errors per patch, spread 10x (log-uniform in
    [e0, 10 e0], e0 = 1e-3 x the model's size): the closed solid's
    tessellation welds by exact position with 0 boundary and 0 non-manifold
    edges, and only patches the Seam Graph has vanished go without
    triangles. (Before the cut untangled crossing loops and kept patches
    whose low-error neighbours keep their seams, wheel rim seeds 0, 2, 8 had
    153-206 boundary edges and patch 15 or 141 empty.)"""
    from nmcompile.scale import model_extent

    scene = scenes[name]
    rows = _mixed_cut_welds(scene, 1e-3 * model_extent(scene.attrs["bbox_mm"]), range(20))
    print(name, "boundary, non-manifold, triangles, untangled:", rows)
    assert all(b == 0 and nm == 0 for b, nm, _, _ in rows), rows


@pytest.mark.parametrize("name", CLOSED)
def test_coarse_cuts_are_watertight(scenes, name):
    """Errors in [1e-2, 1e-1] x size, where many patches vanish, and one
    error for all at 1e-2, 2e-2 and 5e-2 x size: 0 boundary and 0
    non-manifold edges, and every patch drawn unless vanished or folded flat
    (wheel rim seed 100: patch 3, a cylinder wall whose circles are down to
    diameters). Before the seamgraph stage refused steps that double a 3D
    segment or bring two faces into contact off a seam, and the mixed cut
    refined patches running a segment more often than it has sides, wheel
    rim had 1, 1 and 3 non-manifold edges at those single errors (a circle
    down to a diameter run by both its patches; the slot faces of the rim's
    top and bottom meeting at their corners) and 2-10 in the mixed cuts.
    20 seeds: seeds 101 and 103 had one non-manifold edge each until two
    patches' fins were cancelled (``cancel_fins``)."""
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.scale import model_extent

    scene = scenes[name]
    size = model_extent(scene.attrs["bbox_mm"])
    rows = _mixed_cut_welds(scene, 1e-2 * size, range(100, 120))
    uniform = [weld(tessellate_cut(scene, r * size)[0]) for r in (1e-2, 2e-2, 5e-2)]
    print(name, "coarse: boundary, non-manifold, triangles, untangled:", rows, "uniform:", uniform)
    assert all(b == 0 and nm == 0 for b, nm, _, _ in rows), rows
    assert all(b == 0 and nm == 0 for b, nm, _ in uniform), uniform


def _per_instance_welds(scene, meshes):
    """(boundary, non-manifold) edges summed over the instances, each welded alone."""
    inst = np.asarray(scene.patches["instance"])
    out = np.zeros(2, int)
    for q in np.unique(inst):
        part = {i: m for i, m in meshes.items() if inst[i] == q and len(m.triangles)}
        if part:
            out += weld(part)[:2]
    return out


@pytest.mark.parametrize("name", [m for m in ("as1_assembly_pythonocc.stp",) if m in GOOD_SHARED])
def test_two_patches_never_draw_one_triangle(compiled, name):
    """Coarse mixed cuts of the as1 assembly (errors in [1e-2, 1e-1] x size, 6
    seeds): every instance's closed solids weld with 0 boundary and 0
    non-manifold edges. Its cylinder holes are two half-cylinders; with
    their semicircles down to a diameter, both drew the same flat
    rectangle, a fin with no inside (up to 10 non-manifold edges per cut
    before ``cancel_fins``; measured here on the uncancelled meshes too, so
    the test cannot pass without fins to cancel). A patch whose triangles
    were all fins draws nothing and says so (``PatchMesh.fins``)."""
    from nmcompile.preview.lod import _patch_loops, _tessellate_patches, tessellate_cut
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.tessellate import TessellateOptions
    from nmcompile.scale import model_extent
    from nmcompile.seamcut import cut

    scene = load_scene(compiled(name))
    size = model_extent(scene.attrs["bbox_mm"])
    raw_nm, rows = 0, []
    for seed in range(6):
        e = 1e-2 * size * 10 ** np.random.default_rng(seed).uniform(0, 1, scene.n_patches)
        meshes, cu = tessellate_cut(scene, e)
        first, last = _patch_loops(cu, scene.n_patches)
        raw = _tessellate_patches(scene, cu, first, last, np.nonzero(last > first)[0], e, TessellateOptions())
        raw_nm += int(_per_instance_welds(scene, raw)[1])
        rows.append((seed, cu["fins"], *_per_instance_welds(scene, meshes).tolist()))
        vanished = set(np.nonzero(cut(scene.seam, e)["vanished"])[0].tolist())
        empty = {i for i, m in meshes.items() if not len(m.triangles)}
        assert all(meshes[i].fins or meshes[i].folds for i in empty - vanished), (seed, empty - vanished)
        assert sum(m.fins for m in meshes.values()) == cu["fins"]
    print("as1 seed, fins, boundary, non-manifold:", rows, "non-manifold before cancelling:", raw_nm)
    assert raw_nm > 0
    assert all(b == 0 and nm == 0 for _, _, b, nm in rows), rows


@pytest.mark.slow
@pytest.mark.parametrize("name", [m for m in ("nist_ctc_02_ap242.stp", "headphone_headband_ploopy.step",
                                              "pcb_tutorial_board_ansys.stp") if m in GOOD_SHARED])
def test_collapsed_holes_leave_no_fins(compiled, name):
    """One error for all at 1e-2 and 1e-3 x size: no non-manifold edge inside
    an instance. At 1e-2x these models' small holes are down to a diameter,
    and both half-cylinders drew the flat rectangle across it: per instance,
    nist_ctc_02 had 32 non-manifold edges (128 fin triangles), the headband
    16 (32), the pcb board 4 (16), all gone with ``cancel_fins``."""
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    scene = load_scene(compiled(name))
    for rel in (1e-2, 1e-3):
        meshes, cu = tessellate_cut(scene, rel * recorded_extent(scene.attrs))
        b, nm = _per_instance_welds(scene, meshes)
        print(name, rel, "fins", cu["fins"], "boundary", b, "non-manifold", nm)
        assert nm == 0, (rel, nm)


def _facing_away(meshes) -> np.ndarray:
    """Per triangle facing away from its vertex normals: the cosine between
    its 3D normal and their sum, only where negative."""
    out = []
    for m in meshes.values():
        if len(m.triangles):
            P = m.xyz[m.triangles]
            n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
            vn = m.normal[m.triangles].sum(1)
            c = (n * vn).sum(1) / np.maximum(np.linalg.norm(n, axis=1) * np.linalg.norm(vn, axis=1), 1e-300)
            out.append(c[c < 0])
    return np.concatenate(out) if out else np.zeros(0)


@pytest.mark.parametrize("name", CLOSED)
def test_no_band_is_turned_over(scenes, name):
    """One error for all at 1e-2 and 1e-3 x size: no triangle faces away from
    its surface by more than a cosine of 0.2. Before the seamgraph stage
    refused chords that turn a patch over (``_fold_ok``), the wheel rim's
    narrow torus bands had 71 triangles facing away at 1e-2x, down to a
    cosine of -0.85 (dark or culled in a frame); the few left are edge-on."""
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.scale import recorded_extent

    scene = scenes[name]
    for rel in (1e-2, 1e-3):
        away = _facing_away(tessellate_cut(scene, rel * recorded_extent(scene.attrs))[0])
        print(name, rel, "triangles facing away:", len(away), "cosines", np.round(np.sort(away)[:5], 3))
        assert len(away) == 0 or away.min() > -0.2, (rel, len(away), float(away.min()))


@pytest.mark.slow
@pytest.mark.parametrize("name", [m for m in ("laptop_case_framework.stp", "pcb_tutorial_board_ansys.stp")
                                  if m in GOOD_SHARED])
def test_planes_are_not_turned_over_by_moved_points(compiled, name, monkeypatch):
    """One error for all at 1e-2 and 1e-3 x size: on planes, triangles facing
    away from the face (a cosine below -0.2) where the Seam Graph moved loop
    points by collapses. Without the moved loops (``tessellate._plane_uv``)
    the laptop case had 24 at 1e-2x and 3 at 1e-3x (now 3 and 0), the pcb
    board 4 at 1e-2x (now 0); measured here both ways, with the welds: the
    moved loops turn at most half as many over, none on the pcb board, and
    open no seam."""
    import nmcompile.preview.tessellate as tess
    from nmcompile.preview.lod import tessellate_cut
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    scene = load_scene(compiled(name))
    planes = {i for i, g in enumerate(scene.geometry)
              if g.degree_u == 1 and g.degree_v == 1 and g.Pw.shape[:2] == (2, 2)}

    def measure():
        rows = []
        for rel in (1e-2, 1e-3):
            meshes = tessellate_cut(scene, rel * recorded_extent(scene.attrs))[0]
            away = _facing_away({i: m for i, m in meshes.items() if i in planes})
            rows.append((int((away < -0.2).sum()), *_per_instance_welds(scene, meshes).tolist()))
        return rows

    now = measure()
    monkeypatch.setattr(tess, "_plane_uv", lambda g, uv, *a: (uv, np.zeros(len(g), bool)))
    before = measure()
    print(name, "planes turned over, boundary, non-manifold per level, now:", now, "without moved loops:", before)
    for (n, b, nm), (n0, b0, nm0) in zip(now, before):
        assert b <= b0 and nm <= nm0
        assert n <= n0 // 2
    assert sum(n0 for n0, _, _ in before) > 0
    if name.startswith("pcb"):
        assert all(n == 0 for n, _, _ in now), now


@pytest.mark.parametrize("name", CLOSED)
def test_no_cracks_in_images(scenes, renderer_of, name):
    """From six views of a closed model no back face shows: a crack would show
    the inside of the far wall (front faces green, back faces red)."""
    from nmcompile.preview.lod import Lod, LodOptions

    from scipy.ndimage import binary_erosion, binary_fill_holes, label

    scene = scenes[name]
    lod = Lod(scene, LodOptions(pixel_error=1.0))
    fine = Lod(scene, LodOptions(pixel_error=0.25, normal_mapped=False))
    for cam in _views(scene):
        meshes, _ = lod.frame(cam)
        img = renderer_of(name).render(meshes, cam, "facing")
        cover = img[..., 3] > 0
        back = cover & (img[..., 0] > 128)
        assert cover.mean() > 0.05
        # a rasterization tie on a silhouette can show a lone back pixel (wheel
        # rim, first view: 3, two on the outline, one where a pole patch has
        # a triangle folded back); a crack shows a line
        lines, n = label(back, structure=np.ones((3, 3)))
        longest = int(np.bincount(lines.ravel())[1:].max()) if n else 0
        assert back.sum() <= 4 and longest <= 1, f"{int(back.sum())} back-face pixels, {longest} in a row"
        # background inside the silhouette where a fine frame has surface (more
        # than 2 px from its outline: at 1 px error the outline of a hole moves)
        ref = renderer_of(name).render(fine.frame(cam)[0], cam, "facing")[..., 3] > 0
        gaps = binary_fill_holes(cover) & ~cover & binary_erosion(ref, iterations=2)
        assert gaps.sum() <= 2, f"{int(gaps.sum())} background pixels inside the silhouette"


def test_triangles_fall_as_pixel_error_grows(scenes):
    from nmcompile.preview.lod import Lod, LodOptions

    scene = scenes["wheel_rim.step"]
    cam = _views(scene, 1)[0]
    counts = []
    for px in (0.25, 0.5, 1, 2, 4, 8):
        _, st = Lod(scene, LodOptions(pixel_error=px, normal_mapped=False)).frame(cam)
        counts.append(st["triangles"])
    assert all(a >= b for a, b in zip(counts, counts[1:])), counts
    assert counts[0] > 3 * counts[-1], counts


def test_error_bound_by_dense_sampling(scenes):
    """Dense random points of every triangle against the surface at the same
    barycentric parameters: within the target (plus a margin for what the
    7-point check can miss), and the reported error is honest."""
    from nmcompile.nurbs import surface_points
    from nmcompile.preview.lod import Lod, LodOptions

    scene = scenes["car_body.step"]
    cam = _views(scene, 1)[0]
    meshes, _ = Lod(scene, LodOptions(pixel_error=0.67, normal_mapped=False)).frame(cam)
    rng = np.random.default_rng(1)
    worst = []
    for i, m in meshes.items():
        if not len(m.triangles):
            continue
        w = rng.dirichlet((1, 1, 1), size=64)
        uv = np.einsum("kj,mjd->mkd", w, m.uv[m.triangles])
        lin = np.einsum("kj,mjd->mkd", w, m.xyz[m.triangles])
        S = surface_points(scene.geometry[i], uv[..., 0].ravel(), uv[..., 1].ravel()).reshape(lin.shape)
        d = np.linalg.norm(S - lin, axis=2).max()
        worst.append(d / m.target)
        assert m.error <= 2.0 * m.target
    worst = np.array(worst)
    assert np.quantile(worst, 0.95) <= 1.0, np.quantile(worst, 0.95)
    assert worst.max() <= 2.0, worst.max()


def test_budgets_hold_along_a_path(scenes):
    """An orbit that approaches the model: new and updated triangles stay in
    their budgets; deferred work is caught up later. (The budgets are small
    because the frames are: 2,016 triangles at 0.67 px, and at most about
    350 updated per step of this orbit.)"""
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.view import Camera

    scene = scenes["car_body.step"]
    c, r = scene.bounds
    lod = Lod(scene, LodOptions(pixel_error=0.67, budget_new=50, budget_updated=150))
    rows = []
    for k, a in enumerate(np.linspace(0, np.pi / 2, 9)):
        d = 3.2 - 2.0 * k / 8
        eye = c + r * d * np.array([np.cos(a), np.sin(a), 0.4])
        meshes, st = lod.frame(Camera(tuple(eye), tuple(c), (0, 0, 1), 35, 480, 360).with_depth_range(c, r))
        rows.append(st)
    for st in rows[1:]:
        assert st["new_triangles"] <= 50 and st["updated_triangles"] <= 150, st
        assert st["cuts"] <= 12, st  # a batch halved at most ~log2(candidates) times, not a cut per candidate
    assert np.mean([st["cuts"] for st in rows[1:]]) <= 4
    assert sum(st["deferred"] for st in rows) > 0  # the budget binds
    assert sum(st["updated_triangles"] for st in rows[1:]) > 0


def test_every_shading_mode_is_a_real_image_and_repeatable(scenes, renderer_of):
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.render import SHADINGS

    name = "wheel_rim.step"
    scene = scenes[name]
    cam = _views(scene, 1)[0]
    meshes, _ = Lod(scene, LodOptions()).frame(cam)
    digests = {}
    for mode in SHADINGS:
        img = renderer_of(name).render(meshes, cam, mode)
        cover = img[..., 3] > 0
        assert 0.1 < cover.mean() < 0.95, mode
        colours, n = np.unique(img[cover][:, :3], axis=0, return_counts=True)
        if mode in ("isophotes", "reflection-lines"):  # bands: light and dark, both present
            assert np.sort(n)[-2] > 0.05 * cover.sum(), mode
        else:
            assert len(colours) > 16, (mode, len(colours))
        again = renderer_of(name).render(meshes, cam, mode)
        assert np.array_equal(img, again), mode
        digests[mode] = hashlib.sha256(img.tobytes()).hexdigest()
    assert len(set(digests.values())) == len(SHADINGS)


def test_shading_is_multisampled_and_measurement_buffers_are_not(scenes, renderer_of):
    """MSAA (4 samples) blends silhouettes into the clear colour; an id or
    normal buffer averaged over an edge would be no patch's, so those never are."""
    from nmcompile.preview.lod import Lod, LodOptions

    name = "wheel_rim.step"
    scene = scenes[name]
    cam = _views(scene, 1)[0]
    meshes, _ = Lod(scene, LodOptions()).frame(cam)
    ren = renderer_of(name)
    assert ren.samples == 4
    alpha = ren.render(meshes, cam, "normalmap")[..., 3]
    partial = ((alpha > 0) & (alpha < 255)).sum()
    edge = ((alpha > 0) & (alpha < 255)) | (alpha == 0)
    assert partial > 200, partial  # the outline's pixels are partly covered
    assert edge.any()
    hard = ren.render(meshes, cam, "normalmap", msaa=False)[..., 3]
    assert set(np.unique(hard)) <= {0, 255}
    for mode in ("surface-id", "normals-map", "normals-vertex"):
        a = ren.render(meshes, cam, mode)[..., 3]
        assert set(np.unique(a)) <= {0.0, 1.0}, mode
    ids = ren.render(meshes, cam, "surface-id")
    cover = ids[..., 3] > 0.5
    pid = ids[..., 0][cover]
    assert np.abs(pid - np.rint(pid)).max() < 1e-3  # whole patch ids only (a blend of two is neither)


def _spikes(img) -> float:
    """Share of covered pixels brighter or darker than both neighbours by
    more than half the range: one-pixel stripes, the sign of aliasing."""
    L = img[..., :3].astype(float).mean(-1) / 255
    cov = img[..., 3] > 250
    hits = n = 0
    for A, C in ((L, cov), (L.T, cov.T)):
        ok = C[:, :-2] & C[:, 1:-1] & C[:, 2:]
        hits += (((A[:, 1:-1] - A[:, :-2]) * (A[:, 1:-1] - A[:, 2:]) > 0.25) & ok).sum()
        n += ok.sum()
    return hits / max(n, 1)


def test_stripes_do_not_alias(scenes, renderer_of):
    """Isophotes and reflection lines on the car body, small enough that the
    bands crowd below a pixel: box-filtered stripes of >= 3 px leave few
    one-pixel spikes (measured, old point-sampled bands at 320x240:
    isophotes 2.5 %, reflection lines 7.5 %; filtered 1.0 % and 1.6 %,
    with MSAA 0.5 % and 0.8 %)."""
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.view import auto_camera

    name = "car_body.step"
    scene = scenes[name]
    cam = auto_camera(scene.bounds, (320, 240))
    meshes, _ = Lod(scene, LodOptions()).frame(cam)
    ren = renderer_of(name)
    for mode, bound in (("isophotes", 0.015), ("reflection-lines", 0.03)):
        hard = _spikes(ren.render(meshes, cam, mode, msaa=False))
        soft = _spikes(ren.render(meshes, cam, mode))
        assert hard < bound, (mode, hard)
        assert soft < hard, (mode, soft, hard)


@pytest.mark.parametrize("name", CLOSED + ("car_body.step",))
def test_auto_camera_fills_the_frame(scenes, renderer_of, name):
    """The automatic camera frames the model's points, not its bounding
    sphere: the covered pixels span at least 60 % of the width or height
    (measured 0.90 on all three from three directions; the sphere gave
    0.43-0.69) and never touch the image's border."""
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.view import auto_camera

    scene = scenes[name]
    for d in ((1, -1.6, 0.9), (0.2, 0.1, -1), (-1, 1, 0.4)):
        cam = auto_camera(scene.bounds, (320, 240), 35, d, points=scene.proxy.framing_points)
        meshes, _ = Lod(scene, LodOptions()).frame(cam)
        cover = renderer_of(name).render(meshes, cam, "surface-id")[..., 3] > 0.5
        ys, xs = np.nonzero(cover)
        span = max((xs.max() - xs.min() + 1) / 320, (ys.max() - ys.min() + 1) / 240)
        assert span >= 0.6, (d, span)
        assert not (cover[0].any() or cover[-1].any() or cover[:, 0].any() or cover[:, -1].any()), d


def _close_ups(scene, n=4, seed=0):
    """Cameras 2 % of the model's radius from a random Seam Graph point, looking at the centre."""
    from nmcompile.preview.view import Camera

    c, R = scene.bounds
    pts = np.asarray(scene.seam["points"]["position"])
    rng = np.random.default_rng(seed)
    cams = []
    for p in pts[rng.integers(len(pts), size=n)]:
        eye = p + (c - p) / np.linalg.norm(c - p) * 0.02 * R + np.array([0, 0, 0.01 * R])
        cams.append(Camera(tuple(eye), tuple(c), (0, 0, 1), 35, 640, 480).with_depth_range(c, R))
    return cams


def test_close_ups_take_the_nearest_visible_point(scenes):
    """Close to the car body the eye is inside patches' bounding spheres;
    the error still comes from the nearest point of the patch that can be
    in view. Checked against the frame's own meshes: every in-view vertex
    of a drawn patch is at least that far (a lower bound), and the bound is
    tight (median ratio < 1.5), where the sphere put 1-3 patches per frame
    at the near plane."""
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.nearest import nearest_visible

    scene = scenes["car_body.step"]
    inside_spheres = 0
    ratios = []
    for cam in _close_ups(scene):
        eye = np.asarray(cam.eye)
        inside_spheres += int((np.linalg.norm(scene.spheres[:, :3] - eye, axis=1) < scene.spheres[:, 3]).sum())
        near = nearest_visible(cam, scene.proxy)
        meshes, stats = Lod(scene, LodOptions()).frame(cam)
        R, U, F = cam.basis()
        ty = np.tan(np.radians(cam.fov_deg) / 2)
        tx = ty * cam.width / cam.height
        for i, m in meshes.items():
            q = m.xyz - eye
            z = q @ F
            seen = (z > cam.near) & (np.abs(q @ R) < tx * z) & (np.abs(q @ U) < ty * z)
            if not seen.any():
                continue
            true = np.linalg.norm(q[seen], axis=1).min()
            assert np.isfinite(near[i]) and near[i] <= true * (1 + 1e-9), (i, near[i], true)
            ratios.append(true / near[i])
        assert stats["triangles"] < 20_000, stats["triangles"]
    assert inside_spheres >= 3
    assert np.median(ratios) < 1.5, np.median(ratios)


def test_cli_frame_is_identical_across_processes(packs, tmp_path):
    pack = packs["filleted_part.step"]
    outs = []
    for k in range(2):
        out = tmp_path / f"f{k}.png"
        res = run(NMPREVIEW, pack, "-o", out, "--size", "320x240", "--shading", "envmap", "-q")
        assert res.returncode == 0, res.stderr
        assert res.stderr == ""
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_path_writes_frames_and_stats(packs, tmp_path):
    path = tmp_path / "orbit.json"
    path.write_text(json.dumps({"frames": 4, "relative": True, "keyframes": [
        {"eye": [3, 0, 1]}, {"eye": [0, 3, 1]}, {"eye": [-2, 0, 0.5]}]}))
    frames = tmp_path / "frames"
    frames.mkdir()
    res = run(NMPREVIEW, packs["wheel_rim.step"], "--path", path, "-o", frames / "%03d.png", "--size", "200x150",
              "--stats", tmp_path / "stats.csv", "-q")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in frames.iterdir()) == ["000.png", "001.png", "002.png", "003.png"]
    lines = (tmp_path / "stats.csv").read_text().splitlines()
    assert lines[0].startswith("frame,visible,") and len(lines) == 5
    head = lines[0].split(",")
    for row in lines[1:]:
        r = dict(zip(head, row.split(",")))
        assert int(r["triangles"]) > 0 and float(r["max_error_px"]) > 0


def test_cli_compare_json(packs):
    res = run(NMPREVIEW, packs["filleted_part.step"], "--compare", "--json", "--size", "320x240")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    for k in ("vertex", "normalmap"):
        assert out[k]["pixels"] > 5000
        assert 0 < out[k]["mean_deg"] < out[k]["p95_deg"] < 30
    assert out["reference_triangles"] > out["triangles"] > 0


def test_cli_errors(packs, tmp_path):
    bad = tmp_path / "bad.nmpack"
    bad.write_text("not hdf5")
    cases = [
        ((tmp_path / "missing.nmpack", "-o", tmp_path / "x.png"), 66),
        ((bad, "-o", tmp_path / "x.png"), 65),
        ((packs["filleted_part.step"], "-o", tmp_path / "x.png", "--size", "big"), 64),
        ((packs["filleted_part.step"], "-o", tmp_path / "no" / "x.png"), 73),
        ((packs["filleted_part.step"], "-o", tmp_path / "x.png", "--eye", "1,2"), 64),
        ((packs["filleted_part.step"], "-o", tmp_path / "x.png", "--shading", "envmap", "--env", bad), 65),
    ]
    for args, code in cases:
        res = run(NMPREVIEW, *args)
        assert res.returncode == code, (args, res.returncode, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "x.png").exists()


def test_cli_refuses_to_write_over_its_input(packs, tmp_path):
    """-o (or --stats) naming the input pack, however spelled, is refused
    (exit 73) and the pack is left as it was."""
    pack = tmp_path / "part.nmpack"
    pack.write_bytes(packs["filleted_part.step"].read_bytes())
    before = pack.read_bytes()
    sub = tmp_path / "sub"
    sub.mkdir()
    for args in (("-o", pack), ("-o", sub / ".." / "part.nmpack"), ("-o", tmp_path / "x.png", "--stats", pack)):
        res = run(NMPREVIEW, pack, *args, "--size", "64x48")
        assert res.returncode == 73, (args, res.returncode, res.stderr)
        assert "is the input" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert pack.read_bytes() == before
    assert not (tmp_path / "x.png").exists() and not list(tmp_path.glob(".*.tmp"))
