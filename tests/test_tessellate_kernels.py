"""The compiled tessellator (``preview/tessellate_kernels.py``) against its
numpy reference (``tessellate.tessellate_reference``): the same meshes, byte
for byte, on real models and real Seam Graph cuts, uniform and mixed; and
``tessellate_many`` (what the previewer calls, many patches per call) the
same as one ``tessellate`` call per patch."""

from __future__ import annotations

import numpy as np
import pytest

from nmcompile.preview.lod import _patch_loops
from nmcompile.preview.scene import load_scene
from nmcompile.preview.tessellate import tessellate, tessellate_many, tessellate_reference
from nmcompile.scale import recorded_extent
from nmcompile.seamcut import cut

FIELDS = ("uv", "xyz", "normal", "st", "triangles", "seam_point")


def _cases(scene, errors):
    cu = cut(scene.seam, errors)
    first, last = _patch_loops(cu, scene.n_patches)
    sel = np.nonzero(last > first)[0]
    off = cu["loop_offsets"]
    one = []
    for i in sel:
        lo, hi = int(off[first[i]]), int(off[last[i]])
        one.append((scene.geometry[i], scene.texture[i], cu["uv"][lo:hi], off[first[i]:last[i] + 1] - lo,
                    cu["xyz"][lo:hi], cu["root"][lo:hi], float(errors[i])))
    many = ([scene.geometry[i] for i in sel], [scene.texture[i] for i in sel], cu["uv"], off,
            np.column_stack([first[sel], last[sel]]), cu["xyz"], cu["root"], errors[sel])
    return sel, one, many


def _same(a, b, where):
    for f in FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.dtype == y.dtype, (where, f, x.shape, y.shape)
        assert x.tobytes() == y.tobytes(), (where, f)
    assert a.error == b.error or (np.isnan(a.error) and np.isnan(b.error)), (where, a.error, b.error)
    assert (a.crossings, a.folds, a.short_of_target) == (b.crossings, b.folds, b.short_of_target), where


@pytest.mark.parametrize("model,mixed", [("wheel_rim.step", False), ("wheel_rim.step", True),
                                         ("filleted_part.step", True)])
def test_compiled_tessellation_is_the_reference(compiled, model, mixed):
    scene = load_scene(compiled(model))
    size = recorded_extent(scene.attrs)
    rng = np.random.default_rng(7)
    # mixed cuts: per-patch errors log-uniform over a decade, the case that cracked (issue 11)
    rel = 10 ** rng.uniform(-3, -2, scene.n_patches) if mixed else np.full(scene.n_patches, 3e-3)
    errors = rel * size
    sel, one, many = _cases(scene, errors)
    assert len(sel) == scene.n_patches
    got = tessellate_many(*many)
    triangles = 0
    for i, args, m in zip(sel, one, got):
        ref = tessellate_reference(*args)
        _same(m, ref, (model, int(i), "many"))
        _same(tessellate(*args), ref, (model, int(i), "one"))
        triangles += len(m.triangles)
    assert triangles > 500  # real meshes, not empty ones compared


def test_many_keeps_patches_apart(compiled):
    """Patches in one call come back each with its own arrays, in order, and an
    empty loop set gives an empty mesh, not a neighbour's."""
    scene = load_scene(compiled("filleted_part.step"))
    e = np.full(scene.n_patches, 1e-2 * recorded_extent(scene.attrs))
    sel, one, many = _cases(scene, e)
    geo, tex, uv, off, pl, xyz, root, err = many
    # patch 0 twice, with an empty loop range between
    pl2 = np.array([pl[0], [pl[1, 0], pl[1, 0]], pl[0]])
    got = tessellate_many([geo[0], geo[1], geo[0]], [tex[0], tex[1], tex[0]], uv, off, pl2, xyz, root, err[:3])
    ref = tessellate_reference(*one[0])
    _same(got[0], ref, "first")
    _same(got[2], ref, "again")
    assert len(got[1].triangles) == 0
    got[0].xyz[:] = 0  # its own arrays
    assert got[2].xyz.any()


def _even_odd(points, loop):
    """Inside a closed polygon by the even-odd rule (a ray along +u), for the oracle."""
    a, b = loop, np.roll(loop, -1, axis=0)
    u, v = points[:, None, 0], points[:, None, 1]
    straddle = (a[None, :, 1] > v) != (b[None, :, 1] > v)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[None, :, 0] + (v - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    return (straddle & (x > u)).sum(1) % 2 == 1


def test_a_self_crossing_loop_keeps_only_its_inside():
    """A trim loop whose segments cross (a face of the headband has two such
    spikes): the CDT splits the crossing segments, and the pieces must stay
    walls, or the outside leaks into the inside's region and is kept with
    it (the headband's plane 260 had triangles 2.9 mm off the face)."""
    from nmcompile.nurbs import Surface

    grid = np.array([[[100.0 * u, 100.0 * v, 0.0, 1.0] for v in (0, 1)] for u in (0, 1)])
    plane = Surface(1, 1, np.array([0.0, 0, 1, 1]), np.array([0.0, 0, 1, 1]), grid)
    # a U (the notch between u = 0.4 and 0.6 is outside) whose right side
    # doubles back across itself at (0.9, 0.5)
    loop = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.6], [0.97, 0.5], [0.85, 0.5], [0.9, 0.9], [0.6, 0.9],
                     [0.6, 0.3], [0.4, 0.3], [0.4, 0.9], [0.1, 0.9]])
    xyz = np.column_stack([100 * loop, np.zeros(len(loop))])
    args = (plane, plane, loop, np.array([0, len(loop)]), xyz, np.arange(len(loop)), 0.01)
    rng = np.random.default_rng(3)
    for m in (tessellate(*args), tessellate_reference(*args)):
        assert m.crossings >= 1 and len(m.triangles)
        P = m.uv[m.triangles]
        d1, d2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
        area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
        # every triangle inside: random points of each, by the even-odd rule
        w = rng.dirichlet(np.ones(3), size=(len(P), 16))
        pts = np.einsum("tsk,tkd->tsd", w, P).reshape(-1, 2)
        assert _even_odd(pts, loop).all(), "triangles outside the loop"
        # and the whole inside covered: the kept area is the even-odd area
        g = (np.arange(1000) + 0.5) / 1000
        cells = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        assert abs(area.sum() - _even_odd(cells, loop).mean()) < 2e-3
