"""glTF export against the GLBs a user would make otherwise, side by side in one run.

    .venv/bin/python bench/bench_export.py [MODEL ...] [--levels 1e-2,1e-3] [--packs bench/out]

Per model and level e = r x size (the pack's recorded extent), measured by
one oracle (``tests/occt_oracle.py``: distance of triangle samples to the
*trimmed* OCCT face, the sampling of ``bench_lod.measured_max``):

* ours: ``nmcompile export`` of that one level (``preview.gltf``): GLB bytes
  (normal map included), triangles, measured maximum error;
* cadquery: ``cq.Assembly.save`` (OCCT's RWGltf_CafWriter over BRepMesh) at
  linear deflection e, angular 0.5 rad (cadquery's defaults otherwise):
  GLB bytes and triangles (``bench_compile.occt_mesh``), and BRepMesh's
  measured maximum at that deflection;
* gltfpack (npm ``gltfpack`` in ``bench/.npm``, installed by this script on
  first use): a fine BRepMesh (deflection e / 10, one node per face so the
  faces stay apart and every triangle keeps its face) simplified with
  ``-si`` to our triangle count (``-se 1``: no error cap; ``-noq``: float
  positions, so the measured error is the simplifier's alone): triangles it
  reached, GLB bytes, measured maximum error; then (``--equal-error``) the
  ratio is searched until its measured maximum matches ours, for issue
  11's comparison at equal measured error.

At the coarsest level, in the browser (three.js in headless Chromium,
``tests/browser.py``, at nmpreview's automatic camera, 320 x 240): the mean
per-pixel normal error of ours (its normal map) and of gltfpack's mesh at
equal triangles (simplified from the fine BRepMesh with OCCT's exact
normals at its nodes, drawn with them; both read back as float32, without
the 8-bit step), both against the exact normal of the surface point seen at
the pixel; over all pixels, and over those where
both show the CAD face that the exact surface shows there (three.js's
"face-id" frames): the first is dominated by the pixels where a coarse level
shows another face (silhouettes and fillet edges), a geometric error that no
shading can mend, the second measures the shading. A table of these follows
the main one.

Issue 15's target: at equal triangles, lower error than gltfpack's
simplification and at most 1/3 of its per-pixel normal error at the
coarsest level.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))
NPM = ROOT / "bench" / ".npm"
DEFAULT_MODELS = ("sample_models/filleted_part.step", "sample_models/wheel_rim.step", "race_car_nose_ansys.stp")


def gltfpack_bin() -> list:
    cli = NPM / "node_modules" / "gltfpack" / "cli.js"
    if not cli.exists():
        NPM.mkdir(parents=True, exist_ok=True)
        subprocess.run(["npm", "install", "--prefix", str(NPM), "--no-audit", "--no-fund", "--loglevel=error",
                        "gltfpack@1.3.0"], check=True)
    return ["node", str(cli)]


# CAD (z up, mm) -> glTF (y up, m), as nmcompile export's root node turns it
_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def faces_glb(items, normals=None, viewer=False) -> bytes:
    """A GLB of (face_id, _, xyz, triangles, _) items: one node and mesh per face, named by its face id;
    with ``normals`` (per item, (n, 3)) a NORMAL attribute; ``viewer``: in metres, y up, two-sided
    (for the browser)."""
    from nmcompile.preview.gltf import _Buffer, _renorm

    buf = _Buffer()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": []}], "nodes": [], "meshes": []}
    if viewer:  # two-sided: the triangles gltfpack's simplification flips still show (drawn unoriented)
        doc["materials"] = [{"doubleSided": True}]
    for k, (fid, _, xyz, tri, _) in enumerate(items):
        if not len(tri):
            continue
        xyz = np.asarray(xyz, np.float64)
        n = None if normals is None else np.asarray(normals[k], np.float64)
        if n is not None and len(tri):
            # OCCT gives no normal at a pole or an apex: there the adjacent triangles' mean
            t = np.asarray(tri, np.int64)
            fn = np.cross(xyz[t[:, 1]] - xyz[t[:, 0]], xyz[t[:, 2]] - xyz[t[:, 0]])
            fn *= np.sign(np.einsum("ij,ij->i", fn, n[t].sum(1)))[:, None]  # the face's side
            mean = np.zeros_like(n)
            for c in range(3):
                np.add.at(mean, t[:, c], fn)
            bad = np.linalg.norm(n, axis=1) < 1e-9
            n[bad] = mean[bad]
        if viewer:
            xyz = xyz @ _Y_UP.T * 1e-3
            n = None if n is None else n @ _Y_UP.T
        attrs = {"POSITION": buf.accessor(xyz.astype("<f4"), "VEC3", 34962, minmax=True)}
        if n is not None:
            attrs["NORMAL"] = buf.accessor(_renorm(n), "VEC3", 34962)
        tri = np.asarray(tri, np.int64)
        if n is not None and len(tri):  # BRepMesh winds by the surface's parameters: turn it to the face's normal
            X = xyz[tri]
            if np.einsum("ij,ij->", np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), n[tri].sum(1)) < 0:
                tri = tri[:, ::-1]
        idx = buf.accessor(np.asarray(tri, "<u4").reshape(-1), "SCALAR", 34963)
        prim = {"attributes": attrs, "indices": idx, **({"material": 0} if viewer else {})}
        doc["meshes"].append({"name": f"face {fid}", "primitives": [prim]})
        doc["nodes"].append({"name": f"face {fid}", "mesh": len(doc["meshes"]) - 1})
        doc["scenes"][0]["nodes"].append(len(doc["nodes"]) - 1)
    data = buf.data()
    doc["buffers"] = [{"byteLength": len(data)}]
    doc["bufferViews"], doc["accessors"] = buf.views, buf.accessors
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * ((-len(js)) % 4)
    import struct

    return (struct.pack("<III", 0x46546C67, 2, 28 + len(js) + len(data)) + struct.pack("<II", len(js), 0x4E4F534A)
            + js + struct.pack("<II", len(data), 0x004E4942) + data)


def glb_faces(data: bytes):
    """(face_id, None, xyz, triangles, None) per node named ``face N`` of a GLB (gltfpack's output, -noq)."""
    from nmcompile.preview.gltf import read_glb

    doc, b = read_glb(data)
    items = []
    for nd in doc.get("nodes", []):
        if "mesh" not in nd or not str(nd.get("name", "")).startswith("face "):
            continue
        fid = int(nd["name"].split()[1])
        for pr in doc["meshes"][nd["mesh"]]["primitives"]:
            xyz = _read(doc, b, pr["attributes"]["POSITION"]).reshape(-1, 3).astype(np.float64)
            tri = _read(doc, b, pr["indices"]).reshape(-1, 3).astype(np.int64)
            m = np.asarray(nd.get("matrix", np.eye(4).ravel()), np.float64).reshape(4, 4).T
            t = np.asarray(nd.get("translation", (0, 0, 0)), np.float64)
            s = np.asarray(nd.get("scale", (1, 1, 1)), np.float64)
            if "rotation" in nd and not np.allclose(nd["rotation"], (0, 0, 0, 1)):
                raise SystemExit("bench_export: gltfpack rotated a node; not handled")
            xyz = (xyz * s + t) @ m[:3, :3].T + m[:3, 3]
            items.append((fid, None, xyz, tri, None))
    return items


def _read(doc, b, index):
    """An accessor of a non-interleaved view (byteStride absent or equal to the element size)."""
    a = doc["accessors"][index]
    v = doc["bufferViews"][a["bufferView"]]
    dt = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}[a["componentType"]]
    n = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
    if v.get("byteStride", np.dtype(dt).itemsize * n) != np.dtype(dt).itemsize * n:
        raise SystemExit("bench_export: interleaved view in gltfpack's output; not handled")
    return np.frombuffer(b, dt, a["count"] * n, v.get("byteOffset", 0) + a.get("byteOffset", 0))


def gltfpack(pack, glb: bytes, ratio: float) -> bytes:
    """``gltfpack -si ratio -se 1 -noq -kn`` of a GLB's bytes."""
    with tempfile.TemporaryDirectory() as d:
        src, dst = Path(d) / "fine.glb", Path(d) / "simple.glb"
        src.write_bytes(glb)
        subprocess.run(pack + ["-i", str(src), "-o", str(dst), "-si", f"{ratio:.6f}", "-se", "1", "-noq", "-kn"],
                       check=True, capture_output=True)
        return dst.read_bytes()


def face_normals(faces, items) -> list:
    """OCCT's exact normals (oriented as the face) at the (u, v) nodes of BRepMesh items."""
    from OCP.BRepGProp import BRepGProp_Face
    from OCP.gp import gp_Pnt, gp_Vec

    out = []
    for fid, _, xyz, _, uv in items:
        g = BRepGProp_Face(faces.face(fid))
        n = np.zeros((len(xyz), 3))
        p, v = gp_Pnt(), gp_Vec()
        for j, (a, b) in enumerate(uv.tolist() if uv is not None else []):  # one OCP call per node
            g.Normal(a, b, p, v)
            n[j] = (v.X(), v.Y(), v.Z())
        out.append(n)
    return out


def browser_normal_errors(scene, cam, ours_glb: bytes, ids_glb: bytes, gp_glb: bytes, e_ref: float, workdir: Path):
    """Per-pixel normal error (deg) of ours (normal-mapped) and of gltfpack's mesh (vertex
    normals) in three.js, against the exact normal of the surface point seen there (nmpreview's
    surface-id frame of a tessellation at ``e_ref``), on the pixels all three cover: the means
    over all of them and over those where both show the exact frame's CAD face (``ids_glb``:
    ours without instancing, whose primitives name every triangle's face), and the pixel counts."""
    from browser import browser_frame, exact_frame, frame_faces, normal_error
    from scipy.ndimage import binary_erosion

    from nmcompile.preview.lod import tessellate_cut

    mask, exact, face = exact_frame(scene, tessellate_cut(scene, e_ref)[0], cam)
    for name, data in (("ours.glb", ours_glb), ("ours-ids.glb", ids_glb), ("gltfpack.glb", gp_glb)):
        (workdir / name).write_bytes(data)
    a = browser_frame(workdir / "ours.glb", cam, 0, "normals", workdir, precise=True)
    b = browser_frame(workdir / "gltfpack.glb", cam, 0, "nomap", workdir, precise=True)
    both = binary_erosion(mask & (a[..., 3] > 0) & (b[..., 3] > 0), iterations=1)
    # the pixels where a coarse level shows another face than the exact surface carry a
    # geometric error (silhouettes, fillet edges) that no shading can mend
    same = (both & (frame_faces(browser_frame(workdir / "ours-ids.glb", cam, 0, "face-id", workdir)) == face)
            & (frame_faces(browser_frame(workdir / "gltfpack.glb", cam, 0, "face-id", workdir)) == face))
    # either side: open shells are two-sided, and three.js turns their normals towards the eye
    ea, eb = (normal_error(x, exact, both, cam, unoriented=True) for x in (a, b))
    sa, sb = (normal_error(x, exact, same, cam, unoriented=True) for x in (a, b))
    return dict(ours_deg=float(ea.mean()), gp_deg=float(eb.mean()), pixels=int(both.sum()),
                ours_same_deg=float(sa.mean()), gp_same_deg=float(sb.mean()), same_pixels=int(same.sum()))


def simplify(pack, fine_glb: bytes, ratio: float, faces, area: float):
    """gltfpack -si ratio of the fine mesh: (triangles, measured maximum error, GLB bytes)."""
    import bench_lod as L

    simple = gltfpack(pack, fine_glb, ratio)
    items = glb_faces(simple)
    m, _ = L.measured_max(faces, items, 1, area_ref=area)
    return sum(len(x[3]) for x in items), m, len(simple)


def main(argv=None):
    import bench_lod as L
    from bench_compile import occt_mesh
    from occt_oracle import TrimmedFaces

    from nmcompile.preview.gltf import ExportOptions, export_gltf
    from nmcompile.preview.scene import load_scene
    from nmcompile.scale import recorded_extent

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="*", default=list(DEFAULT_MODELS))
    ap.add_argument("--levels", default="1e-2,1e-3", help="errors as multiples of the model's size")
    ap.add_argument("--packs", default=str(ROOT / "bench" / "out"), help="folder of the compiled packs")
    ap.add_argument("--equal-error", type=int, default=4, metavar="N",
                    help="also search gltfpack's ratio (N more simplifications at most) until its measured maximum "
                         "matches ours: triangles at equal error (issue 11); 0: equal triangles only")
    ap.add_argument("--no-normals", dest="normals", action="store_false",
                    help="skip the browser comparison of per-pixel normal error at the coarsest level (needs "
                         "`make setup`: chromium and tools/node)")
    a = ap.parse_args(argv)
    pack = gltfpack_bin()
    print("| model | e / size | ours: triangles, max err / e, GLB bytes | cadquery GLB (BRepMesh d = e): triangles, "
          "max err / e, GLB bytes | gltfpack -si of BRepMesh d = e/10: triangles, max err / e, GLB bytes | "
          "gltfpack err / ours |" + (" gltfpack at equal error: triangles, max err / e | ours / gltfpack triangles |"
                                     if a.equal_error else ""))
    print("|---|---|---|---|---|---|" + ("---|---|" if a.equal_error else ""))
    rows = []
    for name in a.models:
        model = L.model_file(name)
        scene = load_scene(L.pack_of(model, Path(a.packs)))
        faces = TrimmedFaces(model)
        size = recorded_extent(scene.attrs)
        face_ids = sorted(set(int(x) for x in scene.patches["face_id"]))
        for r in [float(x) for x in a.levels.split(",")]:
            e = r * size
            ours_glb = export_gltf(scene, ExportOptions(errors=(f"{r}x",))).glb_bytes()
            items, n_ours, _ = L.ours(scene, e)
            area = L.mean_area(items)
            m_ours, _ = L.measured_max(faces, items, 1, area_ref=area)
            with tempfile.TemporaryDirectory() as d:
                _, _, cq_bytes, cq_tris, _ = occt_mesh(model, e, Path(d) / "cadquery.glb")
            occt_items, n_occt, _ = L.brepmesh(faces, face_ids, e, 0.5)
            m_occt, _ = L.measured_max(faces, occt_items, 1, area_ref=area)
            fine, n_fine, _ = L.brepmesh(faces, face_ids, e / 10, 0.5)
            fine_glb = faces_glb(fine)
            ratio = min(1.0, n_ours / max(n_fine, 1))
            n_gp, m_gp, gp_bytes = simplify(pack, fine_glb, ratio, faces, area)
            row = dict(model=model.name, level=r, ours=n_ours, ours_err=m_ours / e, ours_bytes=len(ours_glb),
                       cq=cq_tris, cq_err=m_occt / e, cq_bytes=cq_bytes, gp=n_gp, gp_err=m_gp / e, gp_bytes=gp_bytes)
            if a.equal_error:  # the ratio whose measured maximum matches ours (error ~ 1 / ratio)
                tries = [(ratio, n_gp, m_gp)]
                for _ in range(a.equal_error):
                    ratio = min(1.0, ratio * tries[-1][2] / m_ours)
                    tries.append((ratio,) + simplify(pack, fine_glb, ratio, faces, area)[:2])
                    if abs(tries[-1][2] / m_ours - 1) < 0.03 or ratio >= 1.0:
                        break
                ok = [t for t in tries if t[2] <= 1.03 * m_ours]
                best = min(ok, key=lambda t: t[1]) if ok else min(tries, key=lambda t: abs(t[2] / m_ours - 1))
                row.update(gp_eq=best[1], gp_eq_err=best[2] / e, gp_eq_matched=bool(ok),
                           gp_tries=[(round(t[0], 5), t[1], round(t[2] / e, 3)) for t in tries])
            if a.normals and r == max(float(x) for x in a.levels.split(",")):  # the coarsest level
                from nmcompile.preview.view import auto_camera

                cam = auto_camera(scene.bounds, (320, 240), 35.0, points=scene.proxy.framing_points)
                viewer_glb = gltfpack(pack, faces_glb(fine, face_normals(faces, fine), viewer=True), ratio)
                with tempfile.TemporaryDirectory() as d:
                    row.update(browser_normal_errors(
                        scene, cam, export_gltf(scene, ExportOptions(errors=(f"{r}x",)), name="ours").glb_bytes(),
                        export_gltf(scene, ExportOptions(errors=(f"{r}x",), instancing=False)).glb_bytes(),
                        viewer_glb, e / 10, Path(d)))
            rows.append(row)
            eq = (f" | {row['gp_eq']:,}, {row['gp_eq_err']:.3f}{'' if row['gp_eq_matched'] else ' (not matched)'} | "
                  f"{n_ours / max(row['gp_eq'], 1):.2f}" if a.equal_error else "")
            print(f"| {model.name} | {r:g} | {n_ours:,}, {row['ours_err']:.3f}, {len(ours_glb):,} | "
                  f"{cq_tris:,}, {row['cq_err']:.3f}, {cq_bytes if cq_bytes is None else f'{cq_bytes:,}'} | "
                  f"{n_gp:,}, {row['gp_err']:.3f}, {gp_bytes:,} | {row['gp_err'] / row['ours_err']:.2f}{eq} |",
                  flush=True)
            if "ours_deg" in row:
                print(f"<!-- browser, per-pixel normal error at the coarsest level, ours (normal map) and gltfpack "
                      f"(vertex normals): over {row['pixels']} pixels {row['ours_deg']:.3f} and {row['gp_deg']:.3f} "
                      f"deg, ratio {row['ours_deg'] / row['gp_deg']:.2f}; over the {row['same_pixels']} where both "
                      f"show the exact face {row['ours_same_deg']:.3f} and {row['gp_same_deg']:.3f} deg, ratio "
                      f"{row['ours_same_deg'] / row['gp_same_deg']:.2f} -->", flush=True)
            if a.equal_error:
                print(f"<!-- gltfpack tries (ratio, triangles, max err / e): {row['gp_tries']} -->", flush=True)
    seen = [r for r in rows if "ours_deg" in r]
    if seen:
        print("\n| model | ours deg | gltfpack deg | ratio | same-face ours | same-face gltfpack | ratio (pixels) |")
        print("|---|---|---|---|---|---|---|")
        for r in seen:
            same = (f"{r['ours_same_deg'] / r['gp_same_deg']:.2f}" if r["gp_same_deg"] > 1e-3 else "-") \
                if r["same_pixels"] else "n/a"
            print(f"| {r['model']} | {r['ours_deg']:.3f} | {r['gp_deg']:.3f} | {r['ours_deg'] / r['gp_deg']:.2f} | "
                  f"{r['ours_same_deg']:.3f} | {r['gp_same_deg']:.3f} | {same} ({r['same_pixels']:,}) |")
    return rows


if __name__ == "__main__":
    main()
