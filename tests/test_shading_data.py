"""The renderer's p2-parallax normal-map lookup (``preview.shading_data``):
its per-edge midpoint st is the texture of the surface point closest to the
edge's midpoint, and the lookup lowers the per-pixel normal error against
the exact NURBS normal relative to the linear lookup on the same triangles."""

from __future__ import annotations

import numpy as np
import pytest

SIZE = (320, 240)


@pytest.fixture(scope="module")
def setup(compiled):
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.render import Renderer
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.view import auto_camera

    scene = load_scene(compiled("filleted_part.step"))
    cam = auto_camera(scene.bounds, SIZE, 35)
    r = Renderer(scene)
    lin = Renderer(scene, lookup="linear", ctx=r.ctx)
    meshes, _ = Lod(scene, LodOptions(pixel_error=4.0, normal_mapped=False)).frame(cam)
    yield scene, cam, r, lin, meshes
    lin.release()
    r.release()


def test_midpoint_st_is_the_texture_of_the_closest_point(setup):
    from nmcompile.nurbs import surface_derivs, surface_points
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.compare import closest_points

    scene, _, _, _, meshes = setup
    checked = interior = 0
    worst_gap, worst_cos, worst_texel = 0.0, 0.0, 0.0
    for i, m in meshes.items():
        if not len(m.triangles):
            continue
        s, t = scene.geometry[i], scene.texture[i]
        uv = S.edge_midpoint_uv(s, m)
        mid = S.edge_midpoint_st(s, t, m)
        tri = m.triangles.astype(np.int64)
        assert mid.shape == uv.shape == (len(tri), 3, 2)
        X, UV = m.xyz[tri], m.uv[tri]
        W, H = scene.patches["atlas_rect"][i, 2:4]
        lo_u, hi_u, lo_v, hi_v = s.domain
        for e, (a, b) in enumerate(S.EDGES):
            P = 0.5 * (X[:, a] + X[:, b])
            u, v = uv[:, e, 0], uv[:, e, 1]
            # st is the texture there
            st = surface_points(t, u, v)[:, :2]
            worst_texel = max(worst_texel, float((np.abs(st - mid[:, e]) * [W - 1, H - 1]).max()))
            # no farther than a long independent Gauss-Newton projection's point
            uo, vo = closest_points(s, 0.5 * (UV[:, a, 0] + UV[:, b, 0]), 0.5 * (UV[:, a, 1] + UV[:, b, 1]), P, iters=40)
            d = np.linalg.norm(P - surface_points(s, u, v), axis=1)
            do = np.linalg.norm(P - surface_points(s, uo, vo), axis=1)
            worst_gap = max(worst_gap, float((d - do).max()))
            # and, inside the domain, stationary: the offset is normal to the surface
            D = surface_derivs(s, u, v, 1)
            r = P - D[0, 0]
            rn = np.linalg.norm(r, axis=1)
            ok = (u > lo_u) & (u < hi_u) & (v > lo_v) & (v < hi_v) & (rn > 1e-9)
            for Sd in (D[1, 0], D[0, 1]):
                c = np.abs(np.einsum("ij,ij->i", r, Sd))[ok] / (rn[ok] * np.linalg.norm(Sd[ok], axis=1))
                worst_cos = max(worst_cos, float(c.max()) if len(c) else 0.0)
            checked += len(P)
            interior += int(ok.sum())
    assert checked > 300 and interior > 100
    assert worst_texel < 1e-9
    assert worst_gap < 1e-6, worst_gap
    assert worst_cos < 1e-6, worst_cos


def test_p2_parallax_lowers_the_normal_error(setup):
    from nmcompile.preview import compare as C

    scene, cam, r, lin, meshes = setup
    ref = C.Reference(scene, r, cam, 0.1)
    ids = C._render(r, meshes, cam, "surface-id")
    vertex = C._measure(scene, ref, ids, C._render(r, meshes, cam, "normals-vertex"))
    old = C._measure(scene, ref, ids, C._render(lin, meshes, cam, "normals-map"))
    new = C._measure(scene, ref, ids, C._render(r, meshes, cam, "normals-map"))
    assert new["pixels"] == old["pixels"] > 5000
    # measured on filleted_part at 4 px, 320x240: 0.46 -> 0.22 deg mean, p95 2.6 -> 1.0 (per vertex 0.64)
    assert new["mean_deg"] < 0.6 * old["mean_deg"], (new["mean_deg"], old["mean_deg"])
    assert new["mean_deg"] < 0.5 * vertex["mean_deg"]
    assert new["p95_deg"] < old["p95_deg"]


def test_other_modes_do_not_change(setup):
    _, cam, r, lin, meshes = setup
    for mode in ("vertex", "normals-vertex", "surface-id", "lut"):
        assert np.array_equal(r.render(meshes, cam, mode), lin.render(meshes, cam, mode)), mode
    for mode in ("normalmap", "normals-map"):
        a, b = r.render(meshes, cam, mode), lin.render(meshes, cam, mode)
        assert not np.array_equal(a, b), mode
        assert np.isfinite(a.astype(np.float64)).all(), mode


def test_numpy_lookup_on_a_plane_is_the_linear_one():
    """On a flat triangle with the plane's normal at its corners there is
    neither a Phong height nor (with st linear) a P2 term: the lookup is the
    linear one, whatever the view ray."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0]]), normal=np.tile([0.0, 0, 1], (3, 1)),
                        st=np.array([[0.0, 0], [1, 0], [0, 1]]), triangles=np.array([[0, 1, 2]]))
    mid = np.array([[[0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]])
    c = S.triangle_constants(m, mid, (10, 20, 9, 5))
    b = np.array([[0.2, 0.3, 0.5]])
    st_lin = np.array([[10 + 0.3 * 8, 20 + 0.5 * 4]])
    d = np.array([[0.3, -0.2, -0.9]]) / np.linalg.norm([0.3, -0.2, -0.9])
    out = S.lookup_st(np.repeat(c, 1, 0), st_lin, b, d, np.array([[0.0, 0, 1]]))
    assert np.allclose(out, st_lin)


def test_bad_lookup_is_an_options_error(setup):
    from nmcompile.errors import OptionsError
    from nmcompile.preview.render import Renderer

    scene = setup[0]
    with pytest.raises(OptionsError, match="^preview: "):
        Renderer(scene, lookup="cubic")


def test_grazing_rays_stay_on_the_triangle():
    """A bent triangle (corner normals 40 deg apart: a tall Phong height) seen
    at grazing angles: the parallax shift stops at the triangle's edge, so
    the lookup stays in the triangle's texture (before the clamp, such rays
    read texels far outside it: 2-3 % of one wheel_rim fillet's pixels were
    flipped, > 90 deg off)."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    t = np.radians(20.0)
    n = np.array([[-np.sin(t), 0, np.cos(t)], [np.sin(t), 0, np.cos(t)], [0.0, 0, 1]])
    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0], [1, 1.5, 0]]), normal=n,
                        st=np.array([[0.4, 0.4], [0.6, 0.4], [0.5, 0.6]]), triangles=np.array([[0, 1, 2]]))
    mid = np.array([[[0.5, 0.4], [0.55, 0.5], [0.45, 0.5]]])
    c = S.triangle_constants(m, mid, (10, 20, 9, 5))  # the triangle covers a part of its patch's texels
    rng = np.random.default_rng(3)
    K = 2000
    b = rng.dirichlet([1, 1, 1], K)
    p0 = b @ m.xyz
    st_lin = 10 + (b @ m.st) * [8, 4]
    st_lin[:, 1] += 10
    # rays from eyes 1-10 degrees above the plane, all around
    az = rng.uniform(0, 2 * np.pi, K)
    el = np.radians(rng.uniform(1, 10, K))
    d = -np.column_stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    nn = b @ n
    out = S.lookup_st(np.repeat(c, K, 0), st_lin, b, d, nn)
    corners = 10 + m.st * [8, 4] + [0, 10]
    mids = 10 + mid[0] * [8, 4] + [0, 10]
    hull = np.concatenate([corners, mids])
    lo, hi = hull.min(0) - 0.6, hull.max(0) + 0.6  # the P2 term bulges at most 1/2 of its midpoint offset
    assert ((out >= lo) & (out <= hi)).all()


def test_vertex_normals_are_chosen_only_where_they_are_exact(compiled):
    """``vertex_normals_suffice`` on wheel_rim at 0.67 px: it picks triangles
    (the shallow cones' normal maps are coarse, and planes), on patches whose
    normal map is finer than ``VERTEX_FLOOR_DEG`` only constant normals, and
    on the picked ones the vertex normals' interpolation is within the share
    of the patch's normal-map error at random interior points too, not only
    where it was measured."""
    from nmcompile.nurbs import surface_normals
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.view import auto_camera

    scene = load_scene(compiled("wheel_rim.step"))
    cam = auto_camera(scene.bounds, SIZE, 35, points=scene.proxy.framing_points)
    meshes, _ = Lod(scene, LodOptions(pixel_error=0.67, normal_mapped=False)).frame(cam)
    rng = np.random.default_rng(5)
    picked = total = planar = 0
    worst_share = 0.0
    for i, m in meshes.items():
        if not len(m.triangles):
            continue
        sae = float(scene.patches["sae_deg"][i])
        sel = S.vertex_normals_suffice(scene.geometry[i], m, sae).astype(bool)
        total += len(sel)
        if not sel.any():
            continue
        picked += int(sel.sum())
        tri = m.triangles.astype(np.int64)[sel]
        b = rng.dirichlet([2, 2, 2], (len(tri), 4))  # 4 interior points per picked triangle
        X = np.einsum("tkc,tcd->tkd", b, m.xyz[tri]).reshape(-1, 3)
        UV = np.einsum("tkc,tcd->tkd", b, m.uv[tri]).reshape(-1, 2)
        Nl = np.einsum("tkc,tcd->tkd", b, m.normal[tri]).reshape(-1, 3)
        Nl /= np.linalg.norm(Nl, axis=1, keepdims=True)
        u, v = S.closest_points(scene.geometry[i], UV[:, 0], UV[:, 1], X)
        c = np.abs(np.einsum("nd,nd->n", Nl, surface_normals(scene.geometry[i], u, v)))
        worst = float(np.degrees(np.arccos(np.clip(c, 0, 1))).max())
        if sae < S.VERTEX_FLOOR_DEG:  # only constant normals (planes) are picked there
            assert worst <= 10 * S.CONSTANT_DEG, (i, worst)
            planar += int(sel.sum())
        else:
            worst_share = max(worst_share, worst / sae)
    assert picked - planar > 50 and planar > 50 and picked < total
    # measured 0.5 at most where picked: within 1.5x of the share at the measured points
    assert worst_share <= 1.5 * S.VERTEX_SHARE, worst_share
