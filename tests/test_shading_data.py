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


def _mid_xyz(m, lift):
    """The triangles' edge midpoints of m, raised by ``lift`` (3 offsets)."""
    X = m.xyz[m.triangles]
    return np.stack([0.5 * (X[:, a] + X[:, b]) for a, b in ((0, 1), (1, 2), (2, 0))], 1) + np.asarray(lift)


def test_numpy_lookup_on_a_plane_is_the_linear_one():
    """On a flat triangle whose edge midpoints lie on it there is neither a
    height nor (with st linear) a P2 term: the lookup is the linear one,
    whatever the view ray."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0]]), normal=np.tile([0.0, 0, 1], (3, 1)),
                        st=np.array([[0.0, 0], [1, 0], [0, 1]]), triangles=np.array([[0, 1, 2]]))
    mid = np.array([[[0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]])
    c = S.triangle_constants(m, mid, _mid_xyz(m, np.zeros((3, 3))), (10, 20, 9, 5))
    b = np.array([[0.2, 0.3, 0.5]])
    st_lin = np.array([[10 + 0.3 * 8, 20 + 0.5 * 4]])
    d = np.array([[0.3, -0.2, -0.9]]) / np.linalg.norm([0.3, -0.2, -0.9])
    st, b1 = S.lookup(np.repeat(c, 1, 0), st_lin, b, d)
    assert np.allclose(st, st_lin) and np.allclose(b1, b)


def test_lookup_finds_where_the_ray_meets_the_p2_surface():
    """A triangle whose P2 surface bulges (edge midpoints raised 0.15-0.3 on
    a triangle of size 2, tilted), seen along rays 15-80 degrees above its
    plane: where the hit is inside the triangle, the P2 point at the
    lookup's barycentrics lies on the pixel's ray (Newton converged), and st
    is the P2 st there; the shader's ``NEWTON_STEPS`` come close, one step
    does not."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0.2], [0.8, 1.6, -0.1]]), normal=np.tile([0.0, 0, 1], (3, 1)),
                        st=np.array([[0.1, 0.2], [0.8, 0.3], [0.4, 0.9]]), triangles=np.array([[0, 1, 2]]))
    lift = np.array([[0.0, 0.0, 0.3], [0.05, 0.0, 0.15], [0.0, -0.05, 0.25]])
    MX = _mid_xyz(m, lift)
    mid = np.array([[[0.5, 0.2], [0.6, 0.65], [0.2, 0.5]]])
    c = S.triangle_constants(m, mid, MX, (0, 0, 2, 2))  # st in texels = st
    c[:, 28:32] = (-1e9, -1e9, 1e9, 1e9)
    rng = np.random.default_rng(11)
    K = 4000
    B = rng.dirichlet([2, 2, 2], K)
    p0 = B @ m.xyz
    az = rng.uniform(0, 2 * np.pi, K)
    el = np.radians(rng.uniform(15, 80, K))
    d = -np.column_stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    st_lin = B @ m.st

    def p2(b, corners, mids):
        q = np.einsum("nk,kd->nd", b * (2 * b - 1), corners)
        for e, (i, j) in enumerate(S.EDGES):
            q += 4 * (b[:, i] * b[:, j])[:, None] * mids[e]
        return q

    def off_ray(steps):
        st, b = S.lookup(np.repeat(c, K, 0), st_lin, B, d, steps=steps)
        r = p2(b, m.xyz, MX[0]) - p0
        assert np.allclose(st, p2(b, m.st, mid[0]), atol=1e-12)
        return np.linalg.norm(r - np.einsum("nd,nd->n", r, d)[:, None] * d, axis=1), (b > 1e-6).all(axis=1), st

    off, inside, st = off_ray(6)
    assert inside.sum() > 0.8 * K
    assert off[inside].max() < 1e-9, off[inside].max()
    # the shader's steps (measured: 95 % within 5e-5, all within 7e-3 of this triangle's size 2,
    # whose bulge is far taller than a 4 px mesh's)
    off3, inside3, _ = off_ray(S.NEWTON_STEPS)
    assert np.percentile(off3[inside3], 95) < 1e-4 and off3[inside3].max() < 2e-2
    # one step is measurably off on the same rays
    one, _, st1 = off_ray(1)
    assert np.percentile(one[inside], 95) > 1e-2 and np.abs(st1 - st)[inside].max() > 1e-2


def test_bad_lookup_is_an_options_error(setup):
    from nmcompile.errors import OptionsError
    from nmcompile.preview.render import Renderer

    scene = setup[0]
    with pytest.raises(OptionsError, match="^preview: "):
        Renderer(scene, lookup="cubic")


def test_grazing_rays_stay_on_the_triangle():
    """A bent triangle (40 deg between its corner normals: a tall P2 height) seen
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
    # the midpoints of a 40-degree bend: raised by the circle's sagitta over each edge
    lift = np.array([[0, 0, 2 / 2 * np.tan(t / 2)], [0, 0, 0.9 / 2 * np.tan(t / 2)], [0, 0, 0.9 / 2 * np.tan(t / 2)]])
    c = S.triangle_constants(m, mid, _mid_xyz(m, lift), (10, 20, 9, 5))  # the triangle covers a part of its patch's texels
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
    out = S.lookup_st(np.repeat(c, K, 0), st_lin, b, d)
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
