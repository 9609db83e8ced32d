"""The previewer's runtime: what it imports, its patches, LOD hysteresis and min_sin.

Cheap tests (one small compiled model, or none): the runtime modules do
not pull in the compiler's CLI or stages; ``Scene`` builds its surfaces
with ``model.Patches``; a triangulation stays while the wanted error is
within ``hysteresis`` of the one it was made for; ``min_sin`` caps the
normal-map relaxation.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from nmcompile.errors import OptionsError

RUNTIME = ("scene", "lod", "tessellate", "tessellate_kernels", "nearest", "view", "render")
# what the runtime may import of nmcompile: the .nmpack reader and its value checks, NURBS (and its
# compiled kernels), Patches, the cut; the package's arithmetic set-up (cpu_profile)
ALLOWED = {"nmcompile", "nmcompile.cpu_profile", "nmcompile.artifact", "nmcompile.files", "nmcompile.errors", "nmcompile.nurbs", "nmcompile.nurbs_kernels",
           "nmcompile.model", "nmcompile.pack_codec", "nmcompile.pack_numbers", "nmcompile.seamcut", "nmcompile.preview"}
STAGES = ("read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack")


def test_runtime_imports_no_cli_and_no_stage():
    code = ("import json, sys\n" + "".join(f"import nmcompile.preview.{m}\n" for m in RUNTIME)
            + "print(json.dumps(sorted(sys.modules)))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    mods = set(json.loads(res.stdout))
    ours = {m for m in mods if m == "nmcompile" or m.startswith("nmcompile.")}
    assert "nmcompile.preview.scene" in ours
    assert not {m for m in ours if m.startswith("nmcompile.cli")}
    assert not ours & {f"nmcompile.{s}" for s in STAGES}
    extra = ours - ALLOWED - {f"nmcompile.preview.{m}" for m in RUNTIME}
    assert not extra, f"the runtime imports {sorted(extra)}"
    assert "OCP" not in mods  # no OCCT at run time


@pytest.fixture(scope="module")
def scene(compiled):
    from nmcompile.preview.scene import load_scene

    return load_scene(compiled("filleted_part.step"))


def test_scene_surfaces_are_the_packs_patches(scene):
    """geometry / texture: the 5D control points split, same knots and weights."""
    p = scene.patches
    for i in (0, scene.n_patches // 2, scene.n_patches - 1):
        g, t = scene.geometry[i], scene.texture[i]
        a, b = p["poles_offsets"][i], p["poles_offsets"][i + 1]
        w = p["weights"][a:b].astype(np.float64)
        cp = p["control_points"][a:b].astype(np.float64)
        assert np.array_equal(g.Pw.reshape(-1, 4), np.column_stack([cp[:, :3] * w[:, None], w]))
        assert np.array_equal(t.Pw.reshape(-1, 4), np.column_stack([cp[:, 3:5] * w[:, None], 0 * w, w]))
        assert np.array_equal(g.knots_u, t.knots_u) and np.array_equal(g.knots_v, t.knots_v)
        assert g.reversed == bool(p["reversed"][i])
    assert scene.spheres is p["bounding_sphere"]


# -- hysteresis ---------------------------------------------------------------

def _camera(scene):
    from nmcompile.preview.view import auto_camera

    return auto_camera(scene.bounds, (320, 240), 35)


def _retessellated(lod, cam, pixel_error):
    """One frame at another pixel error (the wanted errors scale with it exactly)."""
    lod.o = replace(lod.o, pixel_error=pixel_error)
    before = dict(lod.meshes)
    meshes, stats = lod.frame(cam)
    changed = {i for i, m in meshes.items() if before.get(i) is not m}
    assert stats["retessellated"] == len(changed)
    return changed, meshes


@pytest.mark.parametrize("hysteresis", [2.0, 1.5])
def test_hysteresis_keeps_triangulations_within_the_factor(scene, hysteresis):
    """From pixel error 1 to 1.8: within a hysteresis of 2 nothing is
    re-tessellated (same mesh objects), past 1.5 everything visible is; to
    2.5 it is under both.  Back at 1, exactly the patches now too coarse
    (measured error above the wanted one) and their seam neighbours are."""
    from nmcompile.preview.lod import Lod, LodOptions

    cam = _camera(scene)
    lod = Lod(scene, LodOptions(pixel_error=1.0, normal_mapped=False, hysteresis=hysteresis))
    meshes, _ = lod.frame(cam)
    applied0 = lod.applied.copy()
    assert len(meshes) > 10
    assert all(m.error <= 1.8 * m.target for m in meshes.values())  # no patch is too coarse at 1.8
    changed, _ = _retessellated(lod, cam, 1.8)
    if hysteresis == 2.0:
        assert changed == set()
        assert np.array_equal(lod.applied, applied0)
    else:
        assert changed == set(meshes)
        assert np.allclose(lod.applied[list(meshes)], 1.8 * applied0[list(meshes)])
    changed, meshes = _retessellated(lod, cam, 2.5 * 1.8)
    assert changed == set(meshes)
    measured = {i: m.error for i, m in meshes.items()}
    applied = lod.applied.copy()
    changed, _ = _retessellated(lod, cam, 1.0)
    coarse = {i for i in meshes if measured[i] > applied0[i]}
    assert coarse and coarse <= changed
    assert np.allclose(lod.applied[sorted(coarse)], applied0[sorted(coarse)])
    # the others keep the error their triangulation was made for
    rest = sorted(set(meshes) - coarse)
    assert np.array_equal(lod.applied[rest], applied[rest])


def test_hysteresis_and_min_sin_are_validated():
    from nmcompile.preview.lod import LodOptions

    for bad in (dict(hysteresis=0.99), dict(min_sin=0.0), dict(min_sin=1.01), dict(min_sin=float("nan"))):
        with pytest.raises(OptionsError):
            LodOptions(**bad).validate()
    LodOptions(hysteresis=1.0, min_sin=1.0).validate()


# -- min_sin ------------------------------------------------------------------

def _one_patch(axis, half_angle=0.0, radius=1.0, centre=(0.0, 0.0, 0.0)):
    return (np.array([[*centre, radius]]), np.array([[*axis, half_angle]]), np.zeros(1, bool))


def _cam(eye=(0.0, 0.0, 1000.0)):
    from nmcompile.preview.view import Camera

    return Camera(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 35, 400, 300)


@pytest.mark.parametrize("min_sin", [0.1, 0.25, 1.0])
def test_min_sin_caps_the_relaxation_head_on(min_sin):
    """A flat patch seen head-on has sin(alpha) ~ 0: its error is relaxed
    by 1 / min_sin exactly, never more."""
    from nmcompile.preview.view import view_errors

    sph, cone, two = _one_patch((0, 0, 1))
    plain = view_errors(_cam(), sph, cone, two, 0.67, normal_mapped=False)
    mapped = view_errors(_cam(), sph, cone, two, 0.67, normal_mapped=True, min_sin=min_sin)
    assert plain.visible[0] and mapped.visible[0]
    assert plain.sin_alpha[0] == 1.0 and mapped.sin_alpha[0] == min_sin
    assert mapped.error[0] == pytest.approx(plain.error[0] / min_sin, rel=1e-12)


def test_min_sin_does_not_touch_patches_seen_edge_on():
    """Seen edge-on (the view ray along the surface) sin(alpha) is 1 whatever min_sin."""
    from nmcompile.preview.view import view_errors

    sph, cone, two = _one_patch((1, 0, 0))
    for min_sin in (0.1, 0.5):
        v = view_errors(_cam(), sph, cone, two, 0.67, normal_mapped=True, min_sin=min_sin)
        assert v.sin_alpha[0] == 1.0
        assert v.error[0] == pytest.approx(view_errors(_cam(), sph, cone, two, 0.67).error[0], rel=1e-12)


def test_min_sin_one_turns_the_relaxation_off(scene):
    """With min_sin = 1 a normal-mapped frame asks every patch for the
    per-vertex error; with the default it asks no less."""
    from nmcompile.preview.lod import Lod, LodOptions

    cam = _camera(scene)
    plain = Lod(scene, LodOptions(normal_mapped=False))
    off = Lod(scene, LodOptions(normal_mapped=True, min_sin=1.0))
    relaxed = Lod(scene, LodOptions(normal_mapped=True))
    for lod in (plain, off, relaxed):
        lod.frame(cam)
    vis = np.isfinite(plain.applied)
    assert vis.sum() > 10
    assert np.array_equal(np.isfinite(off.applied), vis)
    assert np.allclose(off.applied[vis], plain.applied[vis], rtol=1e-12)
    assert np.all(relaxed.applied[vis] >= plain.applied[vis] * (1 - 1e-12))
    assert np.all(relaxed.applied[vis] <= plain.applied[vis] * 10 * (1 + 1e-12))  # min_sin 0.1
    assert np.any(relaxed.applied[vis] > 1.5 * plain.applied[vis])


# -- tessellation steps ---------------------------------------------------------

def test_trim_edges_merges_coincident_points_and_closes_loops():
    from nmcompile.preview.tessellate import _trim_edges

    # two loops: a square with its first point repeated (a collapsed spike), a triangle
    P = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [0, 1], [0.2, 0.2], [0.4, 0.2], [0.3, 0.4]], float)
    keep, e = _trim_edges(P, np.array([0, 5, 8]))
    assert keep.tolist() == [0, 1, 2, 4, 5, 6, 7]
    kept = {tuple(sorted(map(tuple, P[keep][x].tolist()))) for x in e}
    want = {((0, 0), (1, 0)), ((1, 0), (1, 1)), ((0, 0), (1, 1)), ((0, 0), (0, 1)),
            ((0.2, 0.2), (0.4, 0.2)), ((0.4, 0.2), (0.3, 0.4)), ((0.2, 0.2), (0.3, 0.4))}
    assert kept == {tuple(sorted(k)) for k in want}


def test_plane_makes_the_median_cell_square_inside_the_unit_square():
    from nmcompile.preview.tessellate import _plane, _to_plane

    cells = np.array([[0, 1, 0, 4], [1, 2, 0, 4], [2, 3, 0, 4.0]])  # 1 wide, 4 high in (u, v)
    origin, scale = _plane(cells, (0.0, 3.0, 0.0, 4.0))
    c = _to_plane(cells[:, [0, 2]], origin, scale), _to_plane(cells[:, [1, 3]], origin, scale)
    side = c[1] - c[0]
    assert np.allclose(side[:, 0], side[:, 1])
    corners = _to_plane(np.array([[0.0, 0.0], [3.0, 4.0]]), origin, scale)
    assert np.allclose(corners[0], 0) and np.all(corners[1] <= 1) and np.isclose(corners[1].max(), 0.75)


def test_tessellate_a_flat_square_exactly():
    """A bilinear plane trimmed by a square loop: two-plus triangles, no error,
    boundary vertices from the Seam Graph, counter-clockwise seen from +z."""
    from nmcompile.nurbs import Surface
    from nmcompile.preview.tessellate import tessellate

    x = np.array([0.0, 10.0])
    X, Y = np.meshgrid(x, x, indexing="ij")
    geo = Surface(1, 1, [0, 0, 1, 1], [0, 0, 1, 1], np.stack([X, Y, 0 * X, 1 + 0 * X], axis=-1))
    tex = Surface(1, 1, [0, 0, 1, 1], [0, 0, 1, 1], np.stack([X / 10, Y / 10, 0 * X, 1 + 0 * X], axis=-1))
    uv = np.array([[0.2, 0.2], [0.8, 0.2], [0.8, 0.8], [0.2, 0.8]])
    m = tessellate(geo, tex, uv, np.array([0, 4]), np.column_stack([uv * 10, np.zeros(4)]), np.arange(4), 0.01)
    assert len(m.triangles) >= 2 and m.error <= 1e-12
    assert sorted(m.seam_point[m.seam_point >= 0].tolist()) == [0, 1, 2, 3]
    T = m.xyz[m.triangles]
    assert np.all(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])[:, 2] > 0)
    assert np.isclose(0.5 * np.abs(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0])[:, 2]).sum(), 36.0)
    assert np.allclose(m.st, m.uv) and np.allclose(m.normal, [0, 0, 1])


def test_foot_step_bounds_a_gap_that_slides_along_the_surface():
    """A flat B-spline patch in z = 0 with an uneven parametrization (x = 10
    u^2): points at height h above it, at the surface point of other
    parameters (the gap then slides along the plane). The share of the whole
    gap (``_deviation``) counts the slide; the foot steps' estimate stays
    between h (the true distance) and FOOT_MARGIN times the distance to
    the nearest surface point the steps reach; where nothing slides, both
    estimates are the normal component, bit for bit."""
    from nmcompile.nurbs import Surface, surface_derivs
    from nmcompile.preview.tessellate import _deviation, _projected_deviation
    from nmcompile.preview.tessellate_kernels import FOOT_MARGIN, FOOT_STEPS

    x = np.array([0.0, 0.0, 10.0])  # x(u) = 10 u^2
    y = np.array([0.0, 10.0])
    X, Y = np.meshgrid(x, y, indexing="ij")
    s = Surface(2, 1, [0, 0, 0, 1, 1, 1], [0, 0, 1, 1], np.stack([X, Y, 0 * X, 1 + 0 * X], axis=-1))
    rng = np.random.default_rng(3)
    u, v = rng.uniform(0.3, 0.7, 50), rng.uniform(0.1, 0.9, 50)
    h = rng.uniform(1e-3, 1e-2, 50)
    slide = 0.02 * rng.choice([-1.0, 1.0], 50)  # in u: 0.12-0.28 mm along x
    SKL = surface_derivs(s, u, v, 1)
    S, Su, Sv = SKL[0, 0], SKL[1, 0], SKL[0, 1]
    P = surface_derivs(s, u + slide, v, 0)[0, 0] + h[:, None] * [0.0, 0.0, 1.0]
    old = _deviation(S - P, Su, Sv)
    new = _projected_deviation(s, np.column_stack([u, v]), S, Su, Sv, P)
    assert np.all(old > 3 * h)  # the slide, counted as error
    # the steps in closed form: Su = (20 u, 0, 0), the gap's other parts are normal to it
    xp = 10 * (u + slide) ** 2
    t, foot = u, np.inf
    for _ in range(FOOT_STEPS):
        t = t - (10 * t**2 - xp) / (20 * t)
        foot = np.minimum(foot, np.hypot(10 * t**2 - xp, h))  # the mesh point to the surface point reached
    assert np.all(new >= h) and np.all(new < 0.5 * old)
    assert np.allclose(new, np.maximum(h, np.minimum(old, FOOT_MARGIN * foot)), rtol=1e-9, atol=0)
    flat = surface_derivs(s, u, v, 0)[0, 0] + h[:, None] * [0.0, 0.0, 1.0]
    a, b = _deviation(S - flat, Su, Sv), _projected_deviation(s, np.column_stack([u, v]), S, Su, Sv, flat)
    assert a.tobytes() == b.tobytes() and np.allclose(a, h)
