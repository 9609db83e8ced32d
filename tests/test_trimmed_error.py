"""The tessellation against the *trimmed* OCCT face, measured by an independent oracle.

Every patch of a compiled model is tessellated at one error e (1e-3 and
1e-4 x the model's size, the pack's extent) against the Seam Graph cut at
e (``preview.lod.tessellate_cut``); every triangle is sampled (centroid,
edge midpoints and seeded uniform barycentric points) and each sample's distance to the
trimmed OCCT face of its patch is measured with OCP (``occt_oracle``:
projection, trim classification, exact distance when outside).

The bound asserted, per sample, is the one the design states:

* e for a triangle with no Seam Graph vertex (the check pass's target,
  ``preview.tessellate``);
* e + chord_tol (+ the sewing gap of the patch's seams, 0 on CAD-adjacent
  sides) for a triangle with a seam vertex: the cut's chords are within e
  of the sewn polylines (``seamgraph``), which are within chord_tol of the
  exact edge curves (``polyline``).

Mixed cuts (one error per patch, as the view-dependent runtime makes
them) are measured the same way, each triangle against its own patch's
error (``test_mixed_cut_triangles_within_bound_of_trimmed_face``).

Each case prints max and p99 distance / e (seam and interior triangles
apart) and the worst patches; ``-s`` shows them.  No case is marked xfail:
the last three (race car at 1e-4x, tail section at 1e-3x and 1e-4x) were
measured passing at 151d38b (their numbers are in the comments of CASES).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import model_path
from occt_oracle import TrimmedFaces, sample_triangles

from nmcompile.preview.lod import tessellate_cut
from nmcompile.scale import recorded_extent

_faces: dict = {}


def faces_of(name) -> TrimmedFaces:
    if name not in _faces:
        _faces[name] = TrimmedFaces(model_path(name))
    return _faces[name]


def uniform_errors(scene, rel: float, subset: float = 1.0, seed: int = 0) -> np.ndarray:
    """e = rel x size for every patch (only a seeded ``subset`` share of the
    patches when < 1, inf for the rest: the cut of a single error is the
    same for them)."""
    errors = np.full(scene.n_patches, rel * recorded_extent(scene.attrs))
    if subset < 1:
        errors[np.random.default_rng(seed + 1).random(scene.n_patches) >= subset] = np.inf
    return errors


def mixed_errors(scene, rel: float, seed: int) -> np.ndarray:
    """Log-uniform in [rel, 10 rel] x size, one error per patch (seeded)."""
    return rel * recorded_extent(scene.attrs) * 10 ** np.random.default_rng(seed).uniform(0, 1, scene.n_patches)


def measure(scene, faces: TrimmedFaces, errors: np.ndarray, per_triangle: int, seed: int = 0) -> dict:
    """Tessellate every patch with a finite error against one cut at those
    errors and measure every triangle with the oracle; distances are given
    as multiples of each patch's own error (``e`` below: the smallest)."""
    P = scene.n_patches
    meshes = tessellate_cut(scene, errors)[0]
    e = float(errors[np.isfinite(errors)].min())
    chord = float(scene.attrs["chord_tol_mm"])
    inc = scene.seam["incidences"]
    gap = np.zeros(P)
    np.maximum.at(gap, inc["patch"], inc["gap_mm"])
    rng = np.random.default_rng(seed)
    ratio, over, seam_of, per_patch = [], [], [], []
    fid, inst = scene.patches["face_id"], scene.patches["instance"]
    for i in sorted(meshes):
        m = meshes[i]
        if not len(m.triangles):
            continue
        pts, uv, tri_of = sample_triangles(m.xyz, m.triangles, per_triangle, rng, m.uv)
        d, _ = faces.distances(int(fid[i]), pts, uv, instance=int(inst[i]))
        seam = (m.seam_point[m.triangles] >= 0).any(1)[tri_of]
        # a seam's points are cut at the lowest error of its patches, so at most this one's
        ei = float(errors[i])
        bound = ei + np.where(seam, chord + gap[i], 0.0)
        ratio.append(d / ei)
        over.append(d / bound)
        seam_of.append(seam)
        per_patch.append((i, float((d / ei).max()), float((d / bound).max()), m.error / ei))
    r, o, s = np.concatenate(ratio), np.concatenate(over), np.concatenate(seam_of)
    worst = sorted(per_patch, key=lambda x: -x[2])[:5]
    return dict(e=e, chord=chord, points=len(r), triangles=sum(len(m.triangles) for m in meshes.values()),
                max=float(r.max()), p99=float(np.quantile(r, 0.99)),
                max_interior=float(r[~s].max()) if (~s).any() else 0.0,
                max_seam=float(r[s].max()) if s.any() else 0.0, over_bound=float(o.max()),
                seam_bound=(e + chord) / e, worst=[(p, round(a, 3), round(b, 3), round(c, 3)) for p, a, b, c in worst])


CASES = [
    pytest.param("wheel_rim.step", 1e-3, 2, 1.0, id="wheel_rim-1e-3"),
    # 1.023 of the seam bound at 24 samples per triangle before the check pass sampled near the sides
    pytest.param("surface_soup.iges", 1e-2, 24, 1.0, id="surface_soup-1e-2-dense"),
    pytest.param("wheel_rim.step", 1e-4, 2, 0.12, id="wheel_rim-1e-4-subset"),
    pytest.param("wheel_rim.step", 1e-4, 1, 1.0, id="wheel_rim-1e-4", marks=pytest.mark.slow),
    # was 3.26e (patch 6) before the polyline and seamgraph bounded the surface image of UV chords
    pytest.param("race_car_nose_ansys.stp", 1e-3, 1, 1.0, id="race_car_nose-1e-3", marks=pytest.mark.slow),
    # 1.096 of the seam bound until the oracle re-projected stalled hinted projections (patch 8: 1.40e, truly 0.41e)
    pytest.param("race_car_nose_ansys.stp", 1e-2, 2, 1.0, id="race_car_nose-1e-2", marks=pytest.mark.slow),
    # issue 11 measured 12.3e (patch 6); 1.117e on seam triangles (bound 2e), 0.998e inside, at 151d38b
    pytest.param("race_car_nose_ansys.stp", 1e-4, 1, 1.0, id="race_car_nose-1e-4", marks=pytest.mark.slow),
    # issue 11 measured 2.4e and 10.2e; at 151d38b 1e-4x is 1.038e on seam triangles, 0.991e inside
    pytest.param("tail_section_asm_analysissitus.stp", 1e-3, 1, 1.0, id="tail_section-1e-3", marks=pytest.mark.slow),
    pytest.param("tail_section_asm_analysissitus.stp", 1e-4, 1, 1.0, id="tail_section-1e-4", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("name, rel, per_triangle, subset", CASES)
def test_triangles_within_bound_of_trimmed_face(compiled, name, rel, per_triangle, subset):
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled(name))
    r = measure(scene, faces_of(name), uniform_errors(scene, rel, subset), per_triangle)
    print(f"\n{name} at {rel:g}x (e = {r['e']:.4g} mm, chord_tol {r['chord']:.4g} mm, subset {subset}): "
          f"{r['triangles']} triangles, {r['points']} samples: max {r['max']:.3f}e (interior {r['max_interior']:.3f}e, "
          f"seam triangles {r['max_seam']:.3f}e, seam bound {r['seam_bound']:.2f}e), p99 {r['p99']:.3f}e, "
          f"worst / bound {r['over_bound']:.3f}; worst patches (patch, max/e, max/bound, check pass/e) {r['worst']}")
    assert r["over_bound"] <= 1.0 + 1e-9, r["worst"]


def test_check_pass_reaches_its_target_where_the_parametrization_slides(compiled):
    """Car body at 1e-4x: 188 of its 1,008 patches, small ones beside trim
    chords whose surface image strays up to 18e from the 3D chord, ran all
    16 check passes and ended 1.1-4e above target by the check pass's own
    estimate (0.3 of the whole parametric gap), while the oracle measured
    them within e. The foot steps (``tessellate._projected_deviation``)
    estimate those samples' distance: at most 1 % of the patches may end
    short of target (none, measured; one step left 16 at 1.01-1.11x), none
    by more than 1.15x, and every sample is within its bound of the trimmed
    face."""
    from nmcompile.preview.scene import load_scene

    name = "car_body.step"
    scene = load_scene(compiled(name))
    errors = uniform_errors(scene, 1e-4)
    meshes = tessellate_cut(scene, errors)[0]
    short = {i: m.error / m.target for i, m in meshes.items() if m.short_of_target}
    print(f"\n{name} at 1e-4x: {sum(len(m.triangles) for m in meshes.values())} triangles, "
          f"{len(short)} of {len(meshes)} patches short of target, worst {max(short.values(), default=0):.3f}x")
    assert len(short) <= 0.01 * scene.n_patches, sorted(short.items(), key=lambda x: -x[1])[:10]
    assert max(short.values(), default=0) <= 1.15
    r = measure(scene, faces_of(name), errors, 1)
    print(f"max {r['max']:.3f}e (interior {r['max_interior']:.3f}e, seam triangles {r['max_seam']:.3f}e), "
          f"worst / bound {r['over_bound']:.3f}; {r['worst']}")
    assert r["over_bound"] <= 1.0 + 1e-9, r["worst"]


@pytest.mark.slow
def test_self_crossing_trim_loops_stay_on_the_face(compiled):
    """The headband's planes 243 and 260 are trimmed by a loop whose edges
    cross (a spike doubling back on itself, 5 crossings each): the CDT splits
    the crossing segments, and where their pieces were not walls the notch
    outside the face was voted in with the inside, 16e off the face at
    1e-3x (BRepMesh gave 243 no triangles and 260 the same overhang)."""
    from nmcompile.preview.scene import load_scene

    name = "headphone_headband_ploopy.step"
    scene = load_scene(compiled(name))
    errors = np.full(scene.n_patches, np.inf)
    planes = np.isin(scene.patches["face_id"], [243, 260])
    assert planes.sum() == 2
    errors[planes] = 1e-3 * recorded_extent(scene.attrs)
    r = measure(scene, faces_of(name), errors, 8)
    print(f"\n{name} planes 243, 260 at 1e-3x: {r['triangles']} triangles, max {r['max']:.3f}e, "
          f"worst / bound {r['over_bound']:.3f}; {r['worst']}")
    assert r["over_bound"] <= 1.0 + 1e-9, r["worst"]


MIXED = [
    pytest.param("filleted_part.step", 1e-3, 2, id="filleted_part-seed2"),
    pytest.param("filleted_part.step", 1e-3, 3, id="filleted_part-seed3", marks=pytest.mark.slow),
    pytest.param("wheel_rim.step", 1e-3, 0, id="wheel_rim-seed0", marks=pytest.mark.slow),
    pytest.param("wheel_rim.step", 1e-3, 1, id="wheel_rim-seed1", marks=pytest.mark.slow),
    pytest.param("race_car_nose_ansys.stp", 1e-3, 0, id="race_car_nose-seed0", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("name, rel, seed", MIXED)
def test_mixed_cut_triangles_within_bound_of_trimmed_face(compiled, name, rel, seed):
    """A mixed cut (one error per patch, log-uniform in [1e-3, 1e-2] x size,
    seeded: the runtime's view-dependent cuts are of this kind): every
    sample within its own patch's bound of the trimmed OCCT face."""
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled(name))
    r = measure(scene, faces_of(name), mixed_errors(scene, rel, seed), 1, seed)
    print(f"\n{name} mixed cut, seed {seed}: {r['triangles']} triangles, {r['points']} samples: max {r['max']:.3f} "
          f"of the patch's error (interior {r['max_interior']:.3f}, seam triangles {r['max_seam']:.3f}), "
          f"worst / bound {r['over_bound']:.3f}; worst patches {r['worst']}")
    assert r["over_bound"] <= 1.0 + 1e-9, r["worst"]


def test_oracle_against_known_distances():
    """The oracle itself, on wheel_rim faces: points moved off the face along
    its normal by a known distance (0-0.5 mm, less than any radius of
    curvature there) measure that distance; points in the plane of a planar
    face but far outside its trim measure their distance to the trimmed face
    (>= 2 face radii), not 0 (the untrimmed plane)."""
    from OCP.BRepClass import BRepClass_FaceClassifier
    from OCP.BRepGProp import BRepGProp_Face
    from OCP.BRepTools import BRepTools
    from OCP.gp import gp_Pnt, gp_Pnt2d, gp_Vec
    from OCP.TopAbs import TopAbs_IN

    faces = faces_of("wheel_rim.step")
    rng = np.random.default_rng(5)

    def on_face(face_id, n):
        f = faces.face(face_id)
        u0, u1, v0, v1 = BRepTools.UVBounds_s(f)
        uv = np.column_stack([rng.uniform(u0, u1, 20 * n), rng.uniform(v0, v1, 20 * n)])
        inside = [BRepClass_FaceClassifier(f, gp_Pnt2d(*q), 1e-7).State() == TopAbs_IN for q in uv.tolist()]
        gp = BRepGProp_Face(f)
        pts, nrm = [], []
        for u, v in uv[np.array(inside)][:n].tolist():
            p, w = gp_Pnt(), gp_Vec()
            gp.Normal(u, v, p, w)  # oriented as the face
            w.Normalize()
            pts.append([p.X(), p.Y(), p.Z()])
            nrm.append([w.X(), w.Y(), w.Z()])
        return np.array(pts), np.array(nrm)

    for face_id in (0, 1, 2, 3, 18):  # plane, torus, cone, cylinder, surface of revolution
        p, n = on_face(face_id, 40)
        h = rng.uniform(0.0, 0.5, len(p))
        d, c = faces.distances(face_id, p + h[:, None] * n)
        assert len(d) >= 20 and np.allclose(d, h, atol=1e-7), (face_id, np.abs(d - h).max())
    p, n = on_face(15, 40)  # a plane
    c = p.mean(0)
    r = float(np.linalg.norm(p - c, axis=1).max())
    t = np.cross(n[0], [1.0, 0.0, 0.0] if abs(n[0][0]) < 0.9 else [0.0, 1.0, 0.0])
    t /= np.linalg.norm(t)
    far = c + np.array([3.0, -3.0, 5.0])[:, None] * (r + 100.0) * t  # in the plane, outside the trim
    d, counts = faces.distances(15, far)
    assert counts["OUT"] == 3 and np.all(d >= 2 * (r + 100.0))


def test_patches_short_of_target_say_why(compiled):
    """The check pass reaches its target or the patch says why not: on the
    filleted part at 1e-4x (chord_tol = e, so seam triangles may not get
    there) every patch above its target names a reason, none within it does."""
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled("filleted_part.step"))
    meshes = tessellate_cut(scene, uniform_errors(scene, 1e-4))[0]
    drawn = [m for m in meshes.values() if len(m.triangles)]
    over = [m for m in drawn if m.error > m.target]
    print(f"\n{len(over)} of {len(drawn)} patches above target:",
          sorted((round(m.error / m.target, 2), m.short_of_target) for m in over))
    assert all(m.short_of_target in ("offset", "stalled", "passes") for m in over)
    assert all(m.short_of_target == "" for m in drawn if m.error <= m.target)


def test_the_stall_rule():
    """``_stalled``: four passes that grew the triangles six-fold without
    lowering the error 5 % stop the check pass; converging ones do not."""
    from nmcompile.preview.tessellate import _stalled

    doubling_stuck = [(1.62, 8 * 2 ** k) for k in range(6)]
    slow_but_converging = [(1.56 * 0.9 ** k, 8 * 2 ** k) for k in range(6)]
    few_passes = [(1.62, 8 * 2 ** k) for k in range(4)]
    assert _stalled(doubling_stuck)
    assert not _stalled(slow_but_converging)
    assert not _stalled(few_passes)
    assert not _stalled([(1.62, 100)] * 6)  # stuck but not growing: the pass limit ends it


@pytest.mark.slow
def test_a_trim_bound_patch_does_not_run_away(compiled):
    """Tail section face 341 at 1e-3x. With the pcurves NurbsConvert
    re-projected, the error left was on its trim segments (1.62e in our
    estimate, 0.54e measured on BRepMesh's 8 triangles) and the check pass
    doubled its triangles every pass, 18,065 after 16, until ``_stalled``
    stopped it at 525. With the pcurves the read stage now maps in closed
    form or fits to a quarter of the edge tolerance, it meets its target in
    11 triangles. Either way it may not run away, and the model stays below
    BRepMesh's 7,266 triangles at the same measured maximum (it had 22,996)."""
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled("tail_section_asm_analysissitus.stp"))
    meshes = tessellate_cut(scene, uniform_errors(scene, 1e-3))[0]
    p = int(np.nonzero(scene.patches["face_id"] == 341)[0][0])
    total = sum(len(m.triangles) for m in meshes.values())
    m = meshes[p]
    print(f"\nface 341: {len(m.triangles)} triangles, {m.error / m.target:.2f} of its target "
          f"({m.short_of_target or 'met'}); model {total} triangles")
    assert len(m.triangles) < 1000
    assert m.error <= m.target or m.short_of_target == "stalled"
    assert total < 7266
