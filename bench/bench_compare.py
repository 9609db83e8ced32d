"""Per-pixel normal error of per-vertex and normal-map shading, decomposed (issue 14).

    .venv/bin/python bench/bench_compare.py PACK [PACK ...] [--px 8,4,0.67] [--size 1024x768]
        [--sweep] [--emulate] [--json out.jsonl]

Per pack and pixel error: ``preview.compare.compare(..., decompose=True)``
on the automatic camera (the headline figures, the dropped pixels, the
decomposition of ``compare.decompose_frame``), the atlas bytes (float16
normals and uint16 index map), and optionally:

* ``--emulate``: renderer changes emulated per pixel on the same
  triangulation (numpy, from ``compare.pixel_terms``):
  ``select``: each patch shaded per vertex where linear interpolation of its
  normals is exact (planes, cylinders, spheres: ``nlerp_exact``), by the
  normal map elsewhere; ``uv_lookup``: the normal map read at t(u, v) of the
  pixel's interpolated (u, v) (per-pixel texture coordinates) instead of the
  interpolated st; ``select+uv_lookup``: both; ``parallax_exact`` /
  ``parallax_lookup``: one parallax step with the exact height (``parallax``),
  the exact normal / the normal map there; ``p2_st``, ``phong_parallax``,
  ``phong_parallax+p2_st``: shader changes that need the pixel's triangle
  (``triangle_emulation``); ``check_linear`` re-derives today's lookup from
  the emulation's triangles (it must equal ``normalmap``).
* ``--sweep``: the triangles per-vertex shading needs to reach the normal
  map's mean error at 4 px (per-vertex shading at finer pixel errors
  against one reference frame).

Each result is a JSON line (``--json`` appends them to a file as well).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np
from nmcompile.nurbs import surface_normals, surface_points
from nmcompile.preview import compare as C
from nmcompile.preview.lod import Lod, LodOptions
from nmcompile.preview.render import Renderer
from nmcompile.preview.scene import load_scene
from nmcompile.preview.shading_data import (edge_midpoints, lookup as p2_lookup, shift_share, st_table,
                                             table_is_closer, triangle_constants)
from nmcompile.preview.view import auto_camera

PHONG_ALPHA = 0.5  # the Phong tessellation of the lookup until 0.7.2 (``phong_parallax``)


def atlas_bytes(scene) -> dict:
    AH, AW = scene.atlas_normals.shape[:2]
    return {"atlas": f"{AW}x{AH}", "atlas_float16_bytes": int(AH * AW * 6), "index_map_bytes": int(AH * AW * 2),
            "texels_used": int(np.prod(scene.patches["atlas_rect"][:, 2:4], axis=1).sum()),
            "pack_bytes": Path(scene.path).stat().st_size,
            "resolution_deg": float(scene.attrs.get("resolution_deg", 0.0))}


def nlerp_coefficient(scene, i: int, n: int = 9) -> float:
    """How far from exact per-vertex (nlerp) interpolation of normals is on
    patch i: over chords between samples 1, 2 and 4 grid steps apart on an
    n x n grid of its trimmed domain, the largest angle between nlerp of the
    end normals and the normal at the surface point closest to the chord's
    midpoint, over the squared angle between the end normals (radians).  0 on
    planes, cylinders and spheres (whatever their parametrization); second
    order elsewhere."""
    s = scene.geometry[i]
    u0, u1, v0, v1 = (float(x) for x in scene.patches["domain"][i])
    us, vs = np.linspace(u0, u1, n), np.linspace(v0, v1, n)
    U, V = np.meshgrid(us, vs, indexing="ij")
    P = surface_points(s, U.ravel(), V.ravel()).reshape(n, n, 3)
    N = surface_normals(s, U.ravel(), V.ravel()).reshape(n, n, 3)
    worst = 0.0
    for step in (1, 2, 4):
        for di, dj in ((step, 0), (0, step), (step, step)):
            a = (slice(0, n - di), slice(0, n - dj))
            b = (slice(di, n), slice(dj, n))
            n1, n2 = N[a].reshape(-1, 3), N[b].reshape(-1, 3)
            d = np.arccos(np.clip(np.einsum("ij,ij->i", n1, n2), -1, 1))
            ok = d > 1e-3
            if not ok.any():
                continue
            m = 0.5 * (P[a].reshape(-1, 3) + P[b].reshape(-1, 3))[ok]
            um = 0.5 * (U[a].ravel() + U[b].ravel())[ok]
            vm = 0.5 * (V[a].ravel() + V[b].ravel())[ok]
            uq, vq = C.closest_points(s, um, vm, m)
            nq = surface_normals(s, uq, vq)
            nl = C._unit(n1[ok] + n2[ok])
            e = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", nl, nq)), -1, 1))
            worst = max(worst, float((e / d[ok] ** 2).max()))
    return worst


def parallax(scene, t: dict, eye, steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """One parallax step with the exact height: the view ray through the
    triangle's point p meets the tangent plane at q (the surface point
    closest to p) at x; q2 is the surface point closest to x.  Returns the
    exact normal at q2 and the float16 atlas read at t(q2): a bound of what a
    parallax-corrected lookup reaches (the shader would estimate the height)."""
    pid, P, UVq = t["pid"], t["p"], t["uv_q"]
    d = C._unit(P - np.asarray(eye, dtype=np.float64))

    def step(i, k):
        s = scene.geometry[i]
        u2, v2 = UVq[k, 0], UVq[k, 1]
        for _ in range(steps):
            S = surface_points(s, u2, v2)
            n = surface_normals(s, u2, v2)
            den = np.einsum("ij,ij->i", d[k], n)
            lam = np.einsum("ij,ij->i", S - P[k], n) / np.where(np.abs(den) > 1e-6, den, np.inf)
            u2, v2 = C.closest_points(s, u2, v2, P[k] + lam[:, None] * d[k])
        st = surface_points(scene.texture[i], u2, v2)[:, :2]
        return np.column_stack([surface_normals(s, u2, v2), st])

    out = C._per_patch(pid, step, 5)
    return out[:, :3], C._bilinear(scene.atlas_normals, scene, pid, out[:, 3], out[:, 4])


def triangle_emulation(scene, r, cam, meshes: dict, t: dict) -> dict:
    """Shader changes that need the pixel's triangle (a geometry shader's flat
    outputs), emulated from a frame drawn with de-indexed triangles: each
    pixel's triangle id and barycentrics, then per pixel:

    - ``p2_st``: texture coordinates interpolated quadratically (P2) over the
      triangle, from its corners' st and, per edge, t at the surface point
      closest to the edge's midpoint (3 extra st per triangle, computed at
      tessellation time), instead of linearly;
    - ``phong_parallax``: one parallax step with the height of the Phong
      tessellation of the triangle (shape factor ``PHONG_ALPHA``) from its
      corners' positions and normals: the view ray meets the estimated
      surface at x; st at x's barycentrics (linear); ``+p2``: P2 st there
      (the renderer's lookup until 0.7.2);
    - ``p2_newton+p2_st``: Newton steps onto the P2 surface through the
      corners and the surface points closest to the edge midpoints, P2 st
      there; ``p2_newton1+p2_st``: one step;
    - ``p2_newton+table``: the same hit, st = t at the P2-interpolated
      (u, v), from the st table; ``p2_newton+choice`` (the renderer's
      lookup, ``shading_data.lookup``): per triangle the closer of the two
      (``shading_data.table_is_closer``).
    Returns {name: (N, 3) normal-map normals} for the same-patch pixels of ``t``."""
    import dataclasses

    keys = sorted(meshes)
    base, off = {}, 0
    flat = {}
    for i in keys:
        m = meshes[i]
        T = len(m.triangles)
        base[i] = off
        off += T
        if not T:
            continue
        tri = m.triangles.astype(np.int64)
        corner = np.tile(np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), (T, 1))
        ids = np.column_stack([np.repeat(np.arange(T, dtype=np.float64), 3), np.zeros(3 * T)])
        de = dict(xyz=m.xyz[tri].reshape(-1, 3), normal=m.normal[tri].reshape(-1, 3), st=m.st[tri].reshape(-1, 2),
                  triangles=np.arange(3 * T, dtype=np.int32).reshape(T, 3), seam_point=np.full(3 * T, -1))
        flat[i] = (dataclasses.replace(m, uv=corner, **de), dataclasses.replace(m, uv=ids, **de))
    img_b = C._render(r, {i: f[0] for i, f in flat.items()}, cam, "surface-id")
    img_t = C._render(r, {i: f[1] for i, f in flat.items()}, cam, "surface-id")
    mask, pid = t["mask"], t["pid"]
    b0, b1 = img_b[..., 1][mask].astype(np.float64), img_b[..., 2][mask].astype(np.float64)
    B = np.column_stack([b0, b1, 1 - b0 - b1])
    lt = np.rint(img_t[..., 1][mask]).astype(np.int64)
    # per triangle: corners, the st of the surface points closest to the edge midpoints, and the lookup's constants
    Vs, Ns, STs, MIDs, CONSTs, TABs = [], [], [], [], [], []
    table = st_table(scene.patches, scene.patches["atlas_rect"])
    for i in keys:
        m = meshes[i]
        if not len(m.triangles):
            continue
        tri = m.triangles.astype(np.int64)
        mids = edge_midpoints(scene.geometry[i], scene.texture[i], m)
        rect = scene.patches["atlas_rect"][i]
        use = table_is_closer(scene.geometry[i], scene.texture[i], m, mids, table, i, rect)
        Vs.append(m.xyz[tri])
        Ns.append(m.normal[tri])
        STs.append(m.st[tri])
        MIDs.append(mids.st)
        CONSTs.append(triangle_constants(m, mids, table, i, rect, use))
        TABs.append(triangle_constants(m, mids, table, i, rect, np.ones(len(use), bool)))
    V, N, ST, MID, CONST, TAB = (np.concatenate(x) for x in (Vs, Ns, STs, MIDs, CONSTs, TABs))
    g = np.array([base[int(i)] for i in pid], dtype=np.int64) + lt
    V, N, ST, MID, CONST, TAB = V[g], N[g], ST[g], MID[g], CONST[g], TAB[g]

    def st_lin(b):
        return np.einsum("nk,nkd->nd", b, ST)

    def st_p2(b):
        q = np.einsum("nk,nkd->nd", b * (2 * b - 1), ST)
        for e, (a, c) in enumerate(((0, 1), (1, 2), (2, 0))):
            q += 4 * (b[:, a] * b[:, c])[:, None] * MID[:, e]
        return q

    p0 = np.einsum("nk,nkd->nd", B, V)
    d = C._unit(p0 - np.asarray(cam.eye, dtype=np.float64))
    e1, e2 = V[:, 0] - V[:, 2], V[:, 1] - V[:, 2]
    a11, a12, a22 = (np.einsum("nd,nd->n", u, v) for u, v in ((e1, e1), (e1, e2), (e2, e2)))
    det = np.where(np.abs(a11 * a22 - a12 * a12) > 1e-300, a11 * a22 - a12 * a12, 1e-300)

    def phong_step(b):
        """The ray meets the tangent plane of the Phong surface over barycentrics b; b there."""
        p = np.einsum("nk,nkd->nd", b, V)
        proj = p[:, None] - np.einsum("nkd,nkd->nk", p[:, None] - V, N)[..., None] * N
        surf = p + PHONG_ALPHA * (np.einsum("nk,nkd->nd", b, proj) - p)
        nbar = C._unit(np.einsum("nk,nkd->nd", b, N))
        den = np.einsum("nd,nd->n", d, nbar)
        lam = np.einsum("nd,nd->n", surf - p0, nbar) / np.where(np.abs(den) > 1e-6, den, np.inf)
        w = p0 + lam[:, None] * d - V[:, 2]  # barycentrics of the ray point, in the triangle's plane
        r1, r2 = np.einsum("nd,nd->n", e1, w), np.einsum("nd,nd->n", e2, w)
        c0, c1 = (a22 * r1 - a12 * r2) / det, (a11 * r2 - a12 * r1) / det
        db = np.column_stack([c0, c1, 1 - c0 - c1]) - b
        k = shift_share(b, db)  # the shader's clamp: the shift stops at the triangle's edge
        return np.maximum(b + k[:, None] * db, 0.0)

    B1 = phong_step(B)
    B3 = phong_step(phong_step(B1))
    _, N1 = p2_lookup(CONST, table, B, d, steps=1)
    rect = scene.patches["atlas_rect"].astype(np.float64)[pid]
    unit = lambda x: (x - rect[:, :2]) / np.maximum(rect[:, 2:4] - 1, 1e-300)  # noqa: E731  texels -> [0, 1], as _bilinear reads
    st3, N3 = p2_lookup(CONST, table, B, d)
    st_tab, _ = p2_lookup(TAB, table, B, d)
    look = lambda q: C._bilinear(scene.atlas_normals, scene, pid, q[:, 0], q[:, 1])
    return {"check_linear": look(st_lin(B)), "p2_st": look(st_p2(B)), "phong_parallax": look(st_lin(B1)),
            "phong_parallax+p2_st": look(st_p2(B1)), "phong_parallax3+p2_st": look(st_p2(B3)),
            "p2_newton1+p2_st": look(st_p2(N1)), "p2_newton+p2_st": look(st_p2(N3)),
            "p2_newton+table": look(unit(st_tab)), "p2_newton+choice": look(unit(st3))}


def emulate(scene, t: dict, exact: np.ndarray, eye=None, tri: dict | None = None) -> dict:
    """Mean error against the reference normal of the emulated shadings (module doc)."""
    sel = exact[t["pid"]]
    two = t["two_sided"]
    cand = {
        "vertex": t["vertex"], "normalmap": t["normalmap"],
        "select": np.where(sel[:, None], t["vertex"], t["normalmap"]),
        "uv_lookup": t["atlas_uv"],
        "select+uv_lookup": np.where(sel[:, None], t["vertex"], t["atlas_uv"]),
        "select+surface_point_lookup": np.where(sel[:, None], t["vertex"], t["atlas_q"]),
    }
    if eye is not None:
        cand["parallax_exact"], cand["parallax_lookup"] = parallax(scene, t, eye)
        cand["parallax3_exact"], cand["parallax3_lookup"] = parallax(scene, t, eye, steps=3)
    if tri is not None:
        cand.update(tri)
        cand["select+phong_parallax+p2_st"] = np.where(sel[:, None], t["vertex"], tri["phong_parallax+p2_st"])
        cand["select+p2_newton+choice"] = np.where(sel[:, None], t["vertex"], tri["p2_newton+choice"])
    return {k: float(C._angle(v, t["n_ref"], two).mean()) if len(two) else 0.0 for k, v in cand.items()}


def run(path, pxs, size, sweep, emul, sink):
    scene = load_scene(path)
    r = Renderer(scene)
    cam = auto_camera(scene.bounds, size, 35)
    name = Path(path).stem
    base = {"model": name, **atlas_bytes(scene)}
    exact = None
    if emul:
        coef = np.array([nlerp_coefficient(scene, i) for i in range(scene.n_patches)])
        exact = coef < 0.01
        base["patches"] = scene.n_patches
        base["patches_nlerp_exact"] = int(exact.sum())
    ref = C.Reference(scene, r, cam, 0.1)
    for px in pxs:
        t0 = time.perf_counter()
        res = C.compare(scene, r, cam, px, decompose=True)
        row = {**base, "px": px, **{k: res[k] for k in ("triangles", "pixels_reference", "ratio")},
               "relaxed_triangles": res["normalmap_relaxed"]["triangles"]}
        for k in C.SHADINGS:
            row[k] = {x: res[k][x] for x in ("mean_deg", "p95_deg", "pixels", "pixels_dropped", "pixels_other_patch",
                                             "pixels_uncovered")}
            row[k]["covered_mean_deg"] = res[k]["covered"]["mean_deg"]
        row["decomposition"] = res["decomposition"]
        if emul:
            lod = Lod(scene, LodOptions(pixel_error=px, normal_mapped=False))
            meshes, _ = lod.frame(cam)
            ids = C._render(r, meshes, cam, "surface-id")
            imgs = {"vertex": C._render(r, meshes, cam, "normals-vertex"),
                    "normalmap": C._render(r, meshes, cam, "normals-map")}
            t = C.pixel_terms(scene, r, cam, ref, meshes, ids, imgs)
            row["emulated"] = emulate(scene, t, exact, cam.eye, triangle_emulation(scene, r, cam, meshes, t))
        row["seconds"] = round(time.perf_counter() - t0, 1)
        sink(row)
        if sweep and px == 4:
            target = res["normalmap"]["mean_deg"]
            steps = []
            for pe in (4, 2.8, 2, 1.4, 1, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12):
                lod = Lod(scene, LodOptions(pixel_error=pe, normal_mapped=False))
                meshes, st = lod.frame(cam)
                m = C._measure(scene, ref, C._render(r, meshes, cam, "surface-id"),
                               C._render(r, meshes, cam, "normals-vertex"))
                steps.append({"px": pe, "triangles": int(st["triangles"]), "vertex_mean_deg": m["mean_deg"]})
                if m["mean_deg"] <= target:
                    break
            sink({"model": name, "sweep_target_normalmap_4px_deg": target, "normalmap_4px_triangles": res["triangles"],
                  "vertex_sweep": steps, "reached": steps[-1]["vertex_mean_deg"] <= target})
    r.release()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("packs", nargs="+")
    ap.add_argument("--px", default="8,4,0.67")
    ap.add_argument("--size", default="1024x768")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--emulate", action="store_true")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    size = tuple(int(x) for x in a.size.split("x"))
    out = open(a.json, "a") if a.json else None

    def sink(row):
        line = json.dumps(row)
        print(line, flush=True)
        if out:
            out.write(line + "\n")
            out.flush()

    for p in a.packs:
        run(p, [float(x) for x in a.px.split(",")], size, a.sweep, a.emulate, sink)


if __name__ == "__main__":
    sys.exit(main())
