"""``nmpreview --compare`` counts what it measures: every reference pixel is
either measured or reported dropped (another patch there, or nothing), the
angles are signed on one-sided patches, and the decomposition's numpy lookup
is the renderer's."""

from __future__ import annotations

import numpy as np
import pytest

SIZE = (320, 240)


@pytest.fixture(scope="module")
def setup(compiled):
    from nmcompile.preview.render import Renderer
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.view import auto_camera

    scene = load_scene(compiled("filleted_part.step"))
    # the decomposition (``compare.decompose_frame``) describes the linear
    # texture lookup; the p2-parallax one is tested in test_shading_data
    r = Renderer(scene, lookup="linear")
    yield scene, r, auto_camera(scene.bounds, SIZE, 35)
    r.release()


def _check_counts(res):
    n = res["pixels_reference"]
    assert n > 5000
    for k in ("vertex", "normalmap", "normalmap_relaxed"):
        s = res[k]
        assert s["pixels"] + s["pixels_dropped"] == n, k
        assert s["pixels_dropped"] == s["pixels_other_patch"] + s["pixels_uncovered"], k
        assert s["covered"]["pixels"] + s["pixels_uncovered"] == n, k
        assert min(s["pixels_other_patch"], s["pixels_uncovered"], s["pixels_extra"]) >= 0, k
        assert res["pixels_dropped"][k] == s["pixels_dropped"], k
        assert 0 <= s["mean_deg"] <= s["p95_deg"] < 30, k
    # vertex and normal-map shading share one triangulation: the same pixels
    assert res["vertex"]["pixels"] == res["normalmap"]["pixels"]


def test_dropped_pixels_are_counted(setup):
    from nmcompile.preview.compare import compare

    scene, r, cam = setup
    res = compare(scene, r, cam, pixel_error=4.0, decompose=True)
    _check_counts(res)
    # a coarse frame moves seams and silhouettes: some pixels are dropped
    assert res["vertex"]["pixels_dropped"] > 0
    # ... and are measured in ``covered`` (against the reference point's exact normal)
    assert res["vertex"]["covered"]["pixels"] > res["vertex"]["pixels"]
    d = res["decomposition"]
    assert d["pixels"] == res["normalmap"]["pixels"]
    assert d["normalmap_total_deg"] == pytest.approx(res["normalmap"]["mean_deg"], rel=1e-9)
    assert d["vertex_total_deg"] == pytest.approx(res["vertex"]["mean_deg"], rel=1e-9)
    # the numpy lookup reproduces the renderer's 'normals-map' (else the terms describe another renderer)
    assert d["filtering_deg"] < 0.01
    # the re-bake is the shipped atlas up to float16 (the bake inverts the runtime's own t)
    assert d["bake_vs_atlas_mean_deg"] < 0.01 and d["bake_residual_texels"] < 0.01
    assert d["float16_deg"] < 0.01 < d["lut_deg"]
    assert all(np.isfinite(v) and v >= 0 for v in d.values())
    # the reference normals are taken where the pixel rays meet the exact surface
    assert res["pixels_reference_ray_hit"] > 0.99 * res["pixels_reference"]


def test_reference_points_lie_on_the_pixel_rays(setup):
    from nmcompile.preview import compare as C

    scene, r, cam = setup
    ref = C.Reference(scene, r, cam, 0.1)
    pid = ref.pid[ref.cover]
    P = C.surface_points_per_patch(scene, pid, ref.ids[..., 1][ref.cover], ref.ids[..., 2][ref.cover])
    w = P - np.asarray(cam.eye)
    off = np.linalg.norm(np.cross(w, C.pixel_rays(cam)[ref.cover]), axis=1)
    pix = 2 * np.linalg.norm(w, axis=1) * np.tan(np.radians(cam.fov_deg) / 2) / cam.height
    assert np.median(off / pix) < 1e-6  # on the ray, where Newton converged
    assert np.max(off / pix) < 0.5  # and the rest within the fine mesh's error


def test_same_triangulation_drops_nothing(setup):
    from nmcompile.preview.compare import compare

    scene, r, cam = setup
    res = compare(scene, r, cam, pixel_error=0.1, reference_pixel_error=0.1)
    _check_counts(res)
    for k in ("vertex", "normalmap"):
        assert res[k]["pixels_dropped"] == 0 and res[k]["pixels_extra"] == 0
        assert res[k]["pixels"] == res["pixels_reference"]
        assert res[k]["covered"]["mean_deg"] == pytest.approx(res[k]["mean_deg"])


def test_one_sided_angles_are_signed(setup):
    """A normal map pointing into the solid is 180 degrees off, not 0."""
    from nmcompile.preview.compare import compare

    scene, r, cam = setup
    assert not np.asarray(scene.two_sided).any()  # a closed solid

    class Flipped:
        def __init__(self, inner):
            self.inner = inner

        def render(self, meshes, cam, mode="normalmap", background=(0.0, 0.0, 0.0, 0.0), msaa=None):
            img = self.inner.render(meshes, cam, mode, background, msaa)
            if mode == "normals-map":
                img = img.copy()
                img[..., :3] *= -1
            return img

    res = compare(scene, Flipped(r), cam, pixel_error=4.0)
    assert res["normalmap"]["mean_deg"] > 170
    assert res["vertex"]["mean_deg"] < 5
