"""Triangles of our LOD tessellation against OCCT's BRepMesh at EQUAL MEASURED maximum error.

    .venv/bin/python bench/bench_lod.py [MODEL ...] [--levels 1e-2,1e-3,1e-4] [--per-triangle 2]
        [--angular 0.5,3] [--iterations 6] [--packs bench/out]

Default models: sample_models/wheel_rim.step and filleted_part.step, and the
shared race_car_nose_ansys.stp (freeform).  For every model (compiled into
``--packs`` when its .nmpack is not there yet) and every level r, side by
side in one run:

* size: the read stage's extent as the pack records it (``extent_mm``, or
  the diagonal of ``bbox_mm`` where the pack has no extent): one number for
  both tessellators; e = r x size;
* ours: every patch tessellated at e against the Seam Graph cut at e
  (``preview.lod.tessellate_cut``);
* BRepMesh: ``BRepMesh_IncrementalMesh(part, d, False, angular, False)`` on
  every placed part (``BRepTools.Clean_s`` first), faces that are patches of
  the pack only (skipped faces are in neither count), for every angular
  deflection of ``--angular``; the row shows the one with the fewest
  triangles at matched error (OCCT's default 0.5 rad keeps BRepMesh far
  finer than its linear deflection at coarse levels: on wheel_rim at 1e-2
  its measured error stays at 0.66e for d up to 40e);
* error: both measured by the same oracle (``tests/occt_oracle.py``: the
  distance of samples -- centroid, edge midpoints and ``--per-triangle``
  random points on every triangle, plus more random points on triangles
  larger than our mean triangle, one per that area, so both meshes are
  sampled at least as densely as ours; seeded -- to the *trimmed* OCCT
  face), the maximum over all samples;
* equal error: BRepMesh does not keep its deflection (it overshoots, 9.2e on
  two wheel_rim torus faces at d = e), so d is searched (secant steps on
  measured max / d, ``--iterations`` meshes at most) until its measured
  maximum matches ours; the BRepMesh row is the coarsest mesh searched whose
  measured maximum is <= ours (x 1.02), else the closest one.  BRepMesh at
  its nominal d = e (with the first angular deflection) is listed too.
  To keep the search affordable, a try measures the previous try's worst
  faces first and stops once they exceed our maximum (too coarse); a
  further angular deflection reuses the measurement of a mesh with the same
  d and the same triangle count (where angular does not bind).  wheel_rim at 1e-4 measures about 0.5M samples per mesh.

The ratio is ours / BRepMesh triangles at equal measured error (issue 11's
target: <= 0.7).  Sampling finds a lower estimate of each mesh's maximum;
the same density per area (at least) is used for both.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
DEFAULT_MODELS = ("sample_models/wheel_rim.step", "sample_models/filleted_part.step", "race_car_nose_ansys.stp")


def model_file(name: str) -> Path:
    p = Path(name)
    if p.exists():
        return p
    for folder in (ROOT / "sample_models", ROOT.parent / "shared" / "models", Path("/work/shared/models")):
        if (folder / p.name).exists():
            return folder / p.name
    raise SystemExit(f"bench_lod: {name}: no such model")


def pack_of(model: Path, folder: Path) -> Path:
    pack = folder / f"{model.stem}.nmpack"
    if not pack.exists():
        folder.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "nmcompile.cli.main", str(model), "-o", str(pack), "-q"], check=True)
    return pack


def measured_max(faces, meshes, per_triangle: int, seed: int = 0, first=(), stop_above=np.inf, area_ref=None):
    """Largest oracle distance over samples of every triangle, and the
    largest per face; ``meshes``: (face_id, instance, xyz, triangles, uv) per
    face.  The faces in ``first`` are measured first; once their maximum is
    above ``stop_above`` the rest is skipped (the mesh is too coarse, that is
    all the search needs; the value returned is then a lower bound)."""
    from occt_oracle import mesh_distances

    by_face = {int(m[0]): m for m in meshes}
    order = [f for f in first if f in by_face] + [f for f in by_face if f not in set(first)]
    worst: dict = {}
    top = 0.0
    for k, f in enumerate(order):
        d, _, _ = mesh_distances(faces, [by_face[f]], per_triangle, seed + f, area_ref)
        worst[f] = float(d.max()) if len(d) else 0.0
        top = max(top, worst[f])
        if k < len(first) and top > stop_above:
            break
    return top, worst


def mean_area(items) -> float:
    a = [0.5 * np.linalg.norm(np.cross(x[t[:, 1]] - x[t[:, 0]], x[t[:, 2]] - x[t[:, 0]]), axis=1)
         for _, _, x, t, _ in items if len(t)]
    return float(np.concatenate(a).mean()) if a else 0.0


def ours(scene, e: float):
    from nmcompile.preview.lod import tessellate_cut

    t = time.perf_counter()
    m = tessellate_cut(scene, np.full(scene.n_patches, e))[0]
    dt = time.perf_counter() - t
    fid, inst = scene.patches["face_id"], scene.patches["instance"]
    items = [(int(fid[i]), int(inst[i]), m[i].xyz, m[i].triangles, m[i].uv) for i in sorted(m)]
    return items, sum(len(x[3]) for x in items), dt


def brepmesh(faces, face_ids, d: float, angular: float):
    """BRepMesh of every placed part at linear deflection d; the triangulation
    of each face in ``face_ids`` in world placement, with its (u, v) nodes."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools
    from OCP.TopLoc import TopLoc_Location

    t = time.perf_counter()
    for leaf in faces.leaves:
        BRepTools.Clean_s(leaf.shape)
        BRepMesh_IncrementalMesh(leaf.shape, d, False, angular, False)
    dt = time.perf_counter() - t
    items, n = [], 0
    for fid in face_ids:  # one OCP call per node: OCP has no array view of Poly_Triangulation
        f = faces.face(fid)
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(f, loc)
        if tri is None:
            items.append((fid, None, np.zeros((0, 3)), np.zeros((0, 3), np.int64), None))
            continue
        trsf = loc.Transformation()
        xyz = np.array([(lambda p: (p.X(), p.Y(), p.Z()))(tri.Node(i).Transformed(trsf))
                        for i in range(1, tri.NbNodes() + 1)]).reshape(-1, 3)
        uv = (np.array([(lambda q: (q.X(), q.Y()))(tri.UVNode(i)) for i in range(1, tri.NbNodes() + 1)])
              if tri.HasUVNodes() else None)
        t3 = np.array([tri.Triangle(i).Get() for i in range(1, tri.NbTriangles() + 1)], np.int64).reshape(-1, 3) - 1
        items.append((fid, None, xyz, t3, uv))
        n += len(t3)
    return items, n, dt


def match(faces, face_ids, e: float, target: float, angular: float, per_triangle: int, iterations: int,
          worst_first=(), known=None, area_ref=None):
    """Search BRepMesh's deflection until its measured max matches ``target``.
    Returns every try as (d, triangles, measured max, seconds meshing); a try
    whose worst faces already exceed the target stops measuring there (its
    max is then a lower bound above the target).  ``known``: {triangles:
    measured max} of meshes measured before (another angular deflection
    giving the same triangles at the same d: angular does not bind)."""
    tries = []
    d = e
    worst_first = list(worst_first)
    for _ in range(iterations):
        items, n, dt = brepmesh(faces, face_ids, d, angular)
        if known is not None and (d, n) in known:
            m = known[(d, n)]
        else:
            m, per_face = measured_max(faces, items, per_triangle, first=worst_first[:12], stop_above=1.02 * target,
                                       area_ref=area_ref)
            worst_first = sorted(per_face, key=lambda f: -per_face[f])
        tries.append((d, n, m, dt))
        if abs(m / target - 1) <= 0.02:
            break
        ok = [t for t in tries if t[2] <= target]
        bad = [t for t in tries if t[2] > target]
        if ok and bad:  # bracketed: geometric mean of the closest two
            lo = max(ok, key=lambda t: t[0])[0]
            hi = min((t for t in bad if t[0] > lo), key=lambda t: t[0], default=None)
            d_new = np.sqrt(lo * hi[0]) if hi is not None else d * target / max(m, 1e-300)
        else:
            d_new = d * target / max(m, 1e-300)  # measured error ~ proportional to d
        if any(abs(d_new / t[0] - 1) < 1e-3 for t in tries):
            break
        d = d_new
    return tries, worst_first


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="*", default=list(DEFAULT_MODELS))
    ap.add_argument("--levels", default="1e-2,1e-3,1e-4", help="errors as multiples of the model's size")
    ap.add_argument("--per-triangle", type=int, default=1,
                    help="random samples per triangle (plus its centroid and edge midpoints)")
    ap.add_argument("--angular", default="0.5,3", help="BRepMesh angular deflections to try, rad (0.5: OCCT's default)")
    ap.add_argument("--iterations", type=int, default=6, help="BRepMesh meshes at most per level")
    ap.add_argument("--packs", default=str(ROOT / "bench" / "out"), help="folder of the compiled packs")
    a = ap.parse_args(argv)
    levels = [float(x) for x in a.levels.split(",")]
    angulars = [float(x) for x in a.angular.split(",")]

    from occt_oracle import TrimmedFaces

    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    rows = []
    print("| model | e / size | e mm | ours triangles | ours max err / e | BRepMesh d / e | BRepMesh triangles | "
          "BRepMesh max err / e | ratio ours / BRepMesh | BRepMesh angular rad | "
          "BRepMesh at d = e, 0.5 rad: triangles, max err / e | ours s | BRepMesh s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in a.models:
        model = model_file(name)
        scene = load_scene(pack_of(model, Path(a.packs)))
        faces = TrimmedFaces(model)
        size = recorded_extent(scene.attrs)
        face_ids = sorted(set(int(x) for x in scene.patches["face_id"]))
        for r in levels:
            e = r * size
            items, n_ours, t_ours = ours(scene, e)
            area_ref = mean_area(items)  # the sampling density of both: our mean triangle
            m_ours, per_face = measured_max(faces, items, a.per_triangle, area_ref=area_ref)
            worst = sorted(per_face, key=lambda f: -per_face[f])
            tries, nominal, known = [], None, {}
            for ang in angulars:
                t_a, worst = match(faces, face_ids, e, m_ours, ang, a.per_triangle, a.iterations, worst, known=known,
                                 area_ref=area_ref)
                tries += [t + (ang,) for t in t_a]
                known.update({(t[0], t[1]): t[2] for t in t_a})
                if nominal is None or ang == 0.5:
                    nominal = t_a[0] + (ang,)
            ok = [t for t in tries if t[2] <= 1.02 * m_ours]
            best = min(ok, key=lambda t: t[1]) if ok else min(tries, key=lambda t: abs(t[2] / m_ours - 1))
            row = dict(model=model.name, level=r, e=e, ours=n_ours, ours_err=m_ours / e, d=best[0] / e,
                       occt=best[1], occt_err=best[2] / e, ratio=n_ours / max(best[1], 1), angular=best[4],
                       nominal=nominal[1], nominal_err=nominal[2] / e, t_ours=t_ours, t_occt=best[3])
            rows.append(row)
            print(f"| {row['model']} | {r:g} | {e:.4g} | {n_ours:,} | {row['ours_err']:.3f} | {row['d']:.3f} | "
                  f"{best[1]:,} | {row['occt_err']:.3f}{'' if ok else ' (not matched)'} | {row['ratio']:.2f} | "
                  f"{best[4]:g} | {nominal[1]:,}, {row['nominal_err']:.3f} | {t_ours:.2f} | {best[3]:.2f} |",
                  flush=True)
    return rows


if __name__ == "__main__":
    main()
