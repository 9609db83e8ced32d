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


def test_midpoints_are_the_closest_surface_points(setup):
    from nmcompile.nurbs import surface_derivs, surface_points
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.compare import closest_points

    scene, _, _, _, meshes = setup
    checked = interior = 0
    worst_gap, worst_cos, worst_xyz = 0.0, 0.0, 0.0
    for i, m in meshes.items():
        if not len(m.triangles):
            continue
        s = scene.geometry[i]
        uv = S.edge_midpoint_uv(s, m)
        xyz = S.edge_midpoints(s, scene.texture[i], m).xyz
        tri = m.triangles.astype(np.int64)
        assert uv.shape == (len(tri), 3, 2) and xyz.shape == (len(tri), 3, 3)
        X, UV = m.xyz[tri], m.uv[tri]
        lo_u, hi_u, lo_v, hi_v = s.domain
        for e, (a, b) in enumerate(S.EDGES):
            P = 0.5 * (X[:, a] + X[:, b])
            u, v = uv[:, e, 0], uv[:, e, 1]
            worst_xyz = max(worst_xyz, float(np.abs(surface_points(s, u, v) - xyz[:, e]).max()))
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
    assert worst_xyz < 1e-9
    assert worst_gap < 1e-6, worst_gap
    assert worst_cos < 1e-6, worst_cos


@pytest.mark.parametrize("model", ["wheel_rim.step", "sunglasses_lens_pythonocc.igs"])
def test_texture_kernel_arrays_are_the_texture_surfaces(compiled, model):
    """``Patches.kernel_arrays(texture=True)`` (what ``st_table`` evaluates) holds,
    patch by patch, the bits of ``texture_surface(i)``'s poles: the wheel rim's
    are rational (210 of its 239 patches), the lens's bicubic."""
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled(model))
    k = scene.patches.kernel_arrays(texture=True)
    for i in range(scene.n_patches):
        t = scene.texture[i]
        got = k["Pw"][k["po"][i]:k["po"][i + 1]]
        assert np.array_equal(got.view(np.uint64), t.Pw.reshape(-1, 4).view(np.uint64)), i
        assert (k["pu"][i], k["pv"][i]) == (t.degree_u, t.degree_v)


def test_a_table_too_tall_for_a_texture_takes_fewer_samples(compiled):
    """``fitting_st_table``: the lens's table is 4 rows at ``TABLE_SAMPLES``; a
    limit of 1 row gives it 2 samples per texel (1 row), a limit of 0 no table
    (the renderer then takes P2 st on every triangle)."""
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled("sunglasses_lens_pythonocc.igs"))
    rect = scene.patches["atlas_rect"].astype(np.float64)
    full = S.fitting_st_table(scene.patches, rect, 16384)
    assert full.values.shape[0] == 4 and (full.size[:, 0] == S.TABLE_SAMPLES * rect[:, 2] + 1).all()
    two = S.fitting_st_table(scene.patches, rect, 1)
    assert two.values.shape[0] == 1 and (two.size[:, 0] == 2 * rect[:, 2] + 1).all()
    assert len(S.fitting_st_table(scene.patches, rect, 0).offset) == 0


def test_st_table_is_the_texture(compiled):
    """``st_table`` on the sunglasses lens (16 x 16 bicubic texture maps over
    big triangles): its samples are t(u, v) of each patch's texture NURBS in
    atlas texels, inside the patch's texel-centre box, and its bilinear read
    at random (u, v) is within 0.05 texel of t there (measured 0.004 mean,
    0.03 max)."""
    from nmcompile.nurbs import surface_points
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.scene import load_scene

    scene = load_scene(compiled("sunglasses_lens_pythonocc.igs"))
    rect = scene.patches["atlas_rect"].astype(np.float64)
    table = S.st_table(scene.patches, rect)
    flat = table.values.reshape(-1, 2)
    rng = np.random.default_rng(2)
    worst = []
    for i in range(scene.n_patches):
        t = scene.texture[i]
        x0, y0, W, H = rect[i]
        nu, nv = table.size[i]
        assert (nu, nv) == (S.TABLE_SAMPLES * W + 1, S.TABLE_SAMPLES * H + 1)
        u0, u1, v0, v1 = t.domain
        U, V = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv), indexing="ij")
        st = surface_points(t, U.ravel(), V.ravel())[:, :2]
        want = np.column_stack([np.clip(x0 + st[:, 0] * (W - 1), x0, x0 + W - 1),
                                np.clip(y0 + st[:, 1] * (H - 1), y0, y0 + H - 1)])
        got = flat[table.offset[i]:table.offset[i] + nu * nv]
        assert np.allclose(got, want, atol=1e-4, rtol=0)  # float32 texel coordinates
        uv = np.column_stack([rng.uniform(u0, u1, 500), rng.uniform(v0, v1, 500)])
        n = len(uv)
        read = table.read(np.full(n, table.offset[i]), np.tile(table.size[i], (n, 1)), table.cells(i, uv))
        st = surface_points(t, uv[:, 0], uv[:, 1])[:, :2]
        exact = np.column_stack([x0 + st[:, 0] * (W - 1), y0 + st[:, 1] * (H - 1)])
        worst.append(np.abs(read - exact).max())
    assert max(worst) < 0.05, worst


@pytest.mark.parametrize("model", ["filleted_part.step", "sunglasses_lens_pythonocc.igs"])
def test_each_triangle_takes_the_closer_st(compiled, model):
    """``table_is_closer`` decides per triangle from three interior points; at
    other, random interior points of the same 4 px meshes, the st each
    triangle then gets misses t at the surface point closest to the P2
    surface's point by less, on average, than P2 st everywhere or the table
    everywhere would.  Measured (texels, chosen / P2 st / table): filleted
    part 0.080 / 0.110 / 0.127, lens 0.048 / 0.215 / 0.051."""
    from nmcompile.nurbs import surface_points
    from nmcompile.preview import shading_data as S
    from nmcompile.preview.lod import Lod, LodOptions
    from nmcompile.preview.scene import load_scene
    from nmcompile.preview.view import auto_camera

    scene = load_scene(compiled(model))
    cam = auto_camera(scene.bounds, SIZE, 35)
    meshes, _ = Lod(scene, LodOptions(pixel_error=4.0, normal_mapped=False)).frame(cam)
    rect = scene.patches["atlas_rect"].astype(np.float64)
    table = S.st_table(scene.patches, rect)
    rng = np.random.default_rng(7)
    miss = {"chosen": [], "p2_st": [], "table": []}
    for i, m in meshes.items():
        if not len(m.triangles):
            continue
        g, t = scene.geometry[i], scene.texture[i]
        mids = S.edge_midpoints(g, t, m)
        use = S.table_is_closer(g, t, m, mids, table, i, rect[i])
        tri = m.triangles.astype(np.int64)
        T = len(tri)
        b = rng.dirichlet([3, 3, 3], T)
        V, UV, ST = m.xyz[tri], m.uv[tri], m.st[tri]

        def p2(c, mid):
            q = np.einsum("tk,tkd->td", b * (2 * b - 1), c)
            for e, (x, y) in enumerate(S.EDGES):
                q += 4 * (b[:, x] * b[:, y])[:, None] * mid[:, e]
            return q

        uvq = p2(UV, mids.uv)
        u, v = S.closest_points(g, uvq[:, 0], uvq[:, 1], p2(V, mids.xyz))
        x0, y0, W, H = rect[i]
        exact = surface_points(t, u, v)[:, :2] * [W - 1, H - 1] + [x0, y0]
        by_st = p2(ST, mids.st) * [W - 1, H - 1] + [x0, y0]
        by_table = table.read(np.full(T, table.offset[i]), np.tile(table.size[i], (T, 1)), table.cells(i, uvq))
        e_st, e_tab = (np.linalg.norm(x - exact, axis=1) for x in (by_st, by_table))
        miss["p2_st"].append(e_st)
        miss["table"].append(e_tab)
        miss["chosen"].append(np.where(use, e_tab, e_st))
    mean = {k: float(np.concatenate(v).mean()) for k, v in miss.items()}
    assert mean["chosen"] < min(mean["p2_st"], mean["table"]), mean
    assert mean["chosen"] < 0.75 * max(mean["p2_st"], mean["table"]), mean


def test_a_frames_constants_together_are_each_meshs_alone(setup):
    """The renderer computes the lookup constants of all of a frame's new
    meshes in one batch (``shading_data.batch``, CSR kernels over the
    scene's patches); they are, bit for bit, each mesh's own
    (``triangle_constants`` and ``vertex_normals_suffice`` on its
    ``nurbs.Surface``)."""
    from nmcompile.preview import shading_data as S

    scene, _, r, _, meshes = setup
    ids = [i for i in sorted(meshes) if len(meshes[i].triangles)]
    r._tri_blocks.clear()
    r._tri_blocks_of(meshes, ids)
    rect = scene.patches["atlas_rect"].astype(np.float64)
    kinds = set()
    for i in ids:
        m = meshes[i]
        g, t = scene.geometry[i], scene.texture[i]
        mids = S.edge_midpoints(g, t, m)
        use = S.table_is_closer(g, t, m, mids, r._st_table, i, rect[i])
        want = S.triangle_constants(m, mids, r._st_table, i, rect[i], use)
        vertex = S.vertex_normals_suffice(g, m, float(scene.patches["sae_deg"][i]), mids.uv)
        want[:, 27] = np.where(vertex > 0.5, 1.0, want[:, 27])
        got = r._tri_blocks[i][2][::3, 13:]
        assert np.array_equal(got, want.astype(np.float32)), i
        kinds |= set(np.unique(want[:, 27]).tolist())
    assert kinds == {0.0, 1.0, 2.0}  # all three kinds occur on the filleted part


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


def _affine_table(nu=17, nv=9):
    """An st table of one patch on [0, 1]^2 whose t is affine: (10 + 8 u, 20 + 4 v) texels."""
    from nmcompile.preview import shading_data as S

    U, V = np.meshgrid(np.linspace(0, 1, nu), np.linspace(0, 1, nv), indexing="ij")
    vals = np.zeros((1, S.TABLE_WIDTH, 2), np.float32)
    vals[0, :nu * nv] = np.column_stack([10 + 8 * U.ravel(), 20 + 4 * V.ravel()])
    return S.StTable(vals, np.array([0]), np.array([[nu, nv]]), np.array([[0.0, 1, 0, 1]]))


def _affine(uv):
    return np.column_stack([10 + 8 * uv[:, 0], 20 + 4 * uv[:, 1]])


def test_numpy_lookup_on_a_plane_is_the_linear_one():
    """On a flat triangle whose edge midpoints lie on it, with (u, v) linear
    over it, there is neither a height nor a P2 term: the lookup reads t at
    the linearly interpolated (u, v), whatever the view ray."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0], [0, 1, 0]]), normal=np.tile([0.0, 0, 1], (3, 1)),
                        uv=np.array([[0.1, 0.1], [0.9, 0.2], [0.3, 0.8]]), st=np.array([[0.0, 0], [1, 0], [0, 1]]),
                        triangles=np.array([[0, 1, 2]]))
    UV, ST = m.uv[m.triangles], m.st[m.triangles]
    mids = S.Midpoints(np.stack([0.5 * (UV[:, a] + UV[:, b]) for a, b in S.EDGES], 1), _mid_xyz(m, np.zeros((3, 3))),
                       np.stack([0.5 * (ST[:, a] + ST[:, b]) for a, b in S.EDGES], 1))
    table = _affine_table()
    b = np.array([[0.2, 0.3, 0.5]])
    d = np.array([[0.3, -0.2, -0.9]]) / np.linalg.norm([0.3, -0.2, -0.9])
    rect = (10, 20, 9, 5)
    for use in (True, False):  # t from the table at the (u, v) there, or the st there
        c = S.triangle_constants(m, mids, table, 0, rect, np.array([use]))
        st, b1 = S.lookup(c, table, b, d)
        assert np.allclose(b1, b)
        want = _affine(b @ m.uv) if use else 10 + (b @ m.st) * [8, 4] + [0, 10]
        assert np.allclose(st, want, atol=1e-5), use  # float32 table


def test_lookup_finds_where_the_ray_meets_the_p2_surface():
    """A triangle whose P2 surface bulges (edge midpoints raised 0.15-0.3 on
    a triangle of size 2, tilted), seen along rays 15-80 degrees above its
    plane: where the hit is inside the triangle, the P2 point at the
    lookup's barycentrics lies on the pixel's ray (Newton converged), and st
    is t at the P2 (u, v) there; the shader's ``NEWTON_STEPS`` come close,
    one step does not."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0.2], [0.8, 1.6, -0.1]]), normal=np.tile([0.0, 0, 1], (3, 1)),
                        uv=np.array([[0.1, 0.2], [0.8, 0.3], [0.4, 0.9]]), st=np.zeros((3, 2)),
                        triangles=np.array([[0, 1, 2]]))
    lift = np.array([[0.0, 0.0, 0.3], [0.05, 0.0, 0.15], [0.0, -0.05, 0.25]])
    MX = _mid_xyz(m, lift)
    mid_uv = np.array([[[0.5, 0.2], [0.6, 0.65], [0.2, 0.5]]])
    table = _affine_table()
    c = S.triangle_constants(m, S.Midpoints(mid_uv, MX, np.zeros((1, 3, 2))), table, 0, (10, 20, 9, 5), np.array([True]))
    rng = np.random.default_rng(11)
    K = 4000
    B = rng.dirichlet([2, 2, 2], K)
    p0 = B @ m.xyz
    az = rng.uniform(0, 2 * np.pi, K)
    el = np.radians(rng.uniform(15, 80, K))
    d = -np.column_stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])

    def p2(b, corners, mids):
        q = np.einsum("nk,kd->nd", b * (2 * b - 1), corners)
        for e, (i, j) in enumerate(S.EDGES):
            q += 4 * (b[:, i] * b[:, j])[:, None] * mids[e]
        return q

    def off_ray(steps):
        st, b = S.lookup(np.repeat(c, K, 0), table, B, d, steps=steps)
        r = p2(b, m.xyz, MX[0]) - p0
        assert np.allclose(st, _affine(np.clip(p2(b, m.uv, mid_uv[0]), 0, 1)), atol=1e-4)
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
    """A bent triangle (40 deg between its corner normals: a tall P2 height)
    seen at grazing angles: each Newton step stops at the triangle's edge,
    so the lookup stays in the triangle's part of the texture (before the
    clamp, such rays read texels far outside it: 2-3 % of one wheel_rim
    fillet's pixels were flipped, > 90 deg off)."""
    from types import SimpleNamespace

    from nmcompile.preview import shading_data as S

    t = np.radians(20.0)
    n = np.array([[-np.sin(t), 0, np.cos(t)], [np.sin(t), 0, np.cos(t)], [0.0, 0, 1]])
    m = SimpleNamespace(xyz=np.array([[0.0, 0, 0], [2, 0, 0], [1, 1.5, 0]]), normal=n,
                        uv=np.array([[0.4, 0.4], [0.6, 0.4], [0.5, 0.6]]), st=np.array([[0.4, 0.4], [0.6, 0.4], [0.5, 0.6]]),
                        triangles=np.array([[0, 1, 2]]))
    mid_uv = np.array([[[0.5, 0.4], [0.55, 0.5], [0.45, 0.5]]])
    # the midpoints of a 40-degree bend: raised by the circle's sagitta over each edge
    lift = np.array([[0, 0, 2 / 2 * np.tan(t / 2)], [0, 0, 0.9 / 2 * np.tan(t / 2)], [0, 0, 0.9 / 2 * np.tan(t / 2)]])
    table = _affine_table()  # the triangle covers a part of its patch's texels
    mids = S.Midpoints(mid_uv, _mid_xyz(m, lift), mid_uv)  # st = (u, v) here: the table's t is affine in them
    rng = np.random.default_rng(3)
    K = 2000
    b = rng.dirichlet([1, 1, 1], K)
    # rays from eyes 1-10 degrees above the plane, all around
    az = rng.uniform(0, 2 * np.pi, K)
    el = np.radians(rng.uniform(1, 10, K))
    d = -np.column_stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
    hull = np.concatenate([m.uv, mid_uv[0]])
    for use, texels in ((True, _affine(hull)), (False, 10 + hull * [8, 4] + [0, 10])):
        c = S.triangle_constants(m, mids, table, 0, (10, 20, 9, 5), np.array([use]))
        out, b1 = S.lookup(np.repeat(c, K, 0), table, b, d)
        assert (b1 >= 0).all() and np.allclose(b1.sum(axis=1), 1)
        lo, hi = texels.min(0) - 0.6, texels.max(0) + 0.6  # the P2 term bulges at most 1/2 of its midpoint offset
        assert ((out >= lo) & (out <= hi)).all(), use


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
