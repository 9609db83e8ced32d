"""The read stage on every real model: counts, loops, pcurves, geometry, errors.

OCP is used here only as the reference to compare against.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import conftest
from conftest import ALL_SHARED, GOOD_SHARED, ODD_MODELS, ROOT, SAMPLES, model_path, sweep
from nmcompile import nurbs
from nmcompile.model import ReadModel

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]

# Bounding-box diagonals (mm) from shared/models/MANIFEST.md, measured there
# with BRepBndLib.Add_s on cadquery's import: an independent check of units
# and assembly placements.
MANIFEST_DIAG = {
    "tail_section_asm_analysissitus.stp": 2390.9,
    "repatch_hpdc_analysissitus.stp": 175.6,
    "headphone_headband_ploopy.step": 197.5,
    "race_car_nose_ansys.stp": 1454.9,
    "pcb_tutorial_board_ansys.stp": 223.6,
    "bearing_surfaces_occt.iges": 0.161,
    "sunglasses_lens_pythonocc.igs": 74.2,
    "as1_assembly_pythonocc.stp": 263.7,
    "propeller_shaft_bladex.iges": 1905.0,
    "nist_ctc_02_ap242.stp": 1167.1,
    "laptop_case_framework.stp": 329.2,
}
# ... where that box is the box of the faces too (no control point outside them)
TIGHT_OCCT_BOX = {"pcb_tutorial_board_ansys.stp", "bearing_surfaces_occt.iges", "as1_assembly_pythonocc.stp",
                  "nist_ctc_02_ap242.stp", "laptop_case_framework.stp", "race_car_nose_ansys.stp",
                  "sunglasses_lens_pythonocc.igs"}


def occt_face_count(path: Path) -> int:
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp
    from OCP.TopTools import TopTools_IndexedMapOfShape

    r = STEPControl_Reader() if path.suffix.lower() in (".stp", ".step") else IGESControl_Reader()
    r.ReadFile(str(path))
    r.TransferRoots()
    m = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(r.OneShape(), TopAbs_FACE, m)
    return m.Extent()


def run_cli(*args, cwd=None):
    return subprocess.run(NMCOMPILE + [str(a) for a in args], capture_output=True, text=True, cwd=cwd)


# ---------------------------------------------------------------- counts


def test_the_model_sets_are_there():
    """The tests below are parametrized over these lists: never let them be empty."""
    assert len(ALL_SHARED) == 14, f"expected the 14 models of shared/models/MANIFEST.md in {conftest.SHARED_MODELS}"
    assert len(SAMPLES) == 5


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES))
def test_patch_count_matches_occt(name, read_model):
    r = read_model(name)
    n_patches = len(r.groups["patches"]["face_id"])
    assert n_patches + len(r.skipped) == occt_face_count(model_path(name))
    # every face id appears once, as a patch or as a skipped face
    ids = np.concatenate([r.groups["patches"]["face_id"], r.groups["skipped"]["face_id"]])
    assert sorted(ids.tolist()) == list(range(len(ids)))


@pytest.mark.parametrize("name", sweep(sorted(MANIFEST_DIAG)))  # the heavy five under -m slow
def test_bbox_in_mm_matches_manifest(name, read_model):
    """Units and placements: the box of the trimmed faces (tests/test_extent.py checks it against a
    fine BRepMesh) is at most OCCT's control-point box of the MANIFEST, and equal to it on the models
    whose control points do not stick out of their faces."""
    r = read_model(name)
    lo, hi = np.array(r.attrs["bbox_mm"])
    diag = float(np.linalg.norm(hi - lo))
    assert diag == pytest.approx(r.attrs["extent_mm"], rel=1e-12)
    assert diag <= MANIFEST_DIAG[name] * (1 + 5e-3)  # MANIFEST rounds to 4 digits
    if name in TIGHT_OCCT_BOX:
        assert diag == pytest.approx(MANIFEST_DIAG[name], rel=5e-3)
    else:  # measured: tail_section 827 of 2391 mm, propeller 1524 of 1905, headband 175 of 198
        assert diag >= 0.3 * MANIFEST_DIAG[name]


def test_model_tolerance_recorded(read_model):
    """The tolerance the file declares: IGES global section resolution, STEP uncertainty (mm)."""
    assert read_model("propeller_shaft_bladex.iges").attrs["model_tolerance_mm"] == pytest.approx(0.0185542)
    assert read_model("bearing_surfaces_occt.iges").attrs["model_tolerance_mm"] == pytest.approx(1e-4)
    assert read_model("race_car_nose_ansys.stp").attrs["model_tolerance_mm"] == pytest.approx(1e-6)
    assert read_model("as1_assembly_pythonocc.stp").attrs["model_tolerance_mm"] == pytest.approx(1e-5)


# ---------------------------------------------------------------- loops


def _use_ends(m: ReadModel, use: int):
    """UV start/end of a use in its direction of travel."""
    t = m.use_params(use, 2)
    return nurbs.curve_points(m.pcurve(use), t)


def _signed_area(uv):
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES))
def test_loops_close_in_uv_and_3d(name, read_model):
    r = read_model(name)
    m = ReadModel(r.groups)
    etol = r.groups["edges"]["tolerance"]
    vtol = r.groups["vertices"]["tolerance"]
    vpos = r.groups["vertices"]["position"]
    evert = r.groups["edges"]["vertices"]
    wrong_orientation = []
    for i in range(m.n_patches):
        s = m.surface(i)
        for loop in m.loops_of(i):
            uses = list(m.uses_of(loop))
            ends = np.array([_use_ends(m, k) for k in uses])  # (n, 2, 2)
            nxt = np.roll(np.arange(len(uses)), -1)
            a, b = ends[:, 1], ends[nxt, 0]
            # the UV gap, seen in 3D through the surface
            gap3 = np.linalg.norm(nurbs.surface_points(s, a[:, 0], a[:, 1]) - nurbs.surface_points(s, b[:, 0], b[:, 1]), axis=1)
            e_a, e_b = m.use_edge[uses], m.use_edge[np.array(uses)[nxt]]
            # the shared topological vertex at each junction
            va = np.where(m.use_reversed[uses], evert[e_a, 0], evert[e_a, 1])
            vb = np.where(m.use_reversed[np.array(uses)[nxt]], evert[e_b, 1], evert[e_b, 0])
            # the same vertex, or (unsewn files) two vertices within tolerance
            vgap = np.linalg.norm(vpos[va] - vpos[vb], axis=1)
            assert np.all((va == vb) | (vgap <= vtol[va] + vtol[vb])), f"{name}: patch {i} loop {loop}: uses do not chain"
            bound = np.maximum(etol[e_a] + etol[e_b], vtol[va] + vtol[vb]) + 1e-9
            assert np.all(gap3 <= bound), f"{name}: patch {i} loop {loop}: UV gap {gap3.max():.3g} mm > tolerance"
            # 3D: each use's curve ends within tolerance of its vertices
            for k, e in zip(uses, m.use_edge[uses]):
                if m.edge_degenerate[e]:
                    continue
                p = nurbs.curve_points(m.edge_curve(e), m.edge_range[e])
                d = np.linalg.norm(p - vpos[evert[e]], axis=1)
                assert np.all(d <= vtol[evert[e]] + etol[e] + 1e-9), f"{name}: edge {e} ends off its vertices by {d.max():.3g}"
            # outer loops counter-clockwise, inner clockwise in (u,v)
            uv = np.concatenate([nurbs.curve_points(m.pcurve(k), m.use_params(k, 33))[:-1] for k in uses])
            area = _signed_area(uv)
            if (area > 0) != m.is_outer(loop):
                wrong_orientation.append((i, loop, area))
    assert not wrong_orientation, f"{name}: loops with the wrong orientation: {wrong_orientation[:5]}"


def _distance_to_curve(c: nurbs.Curve, rng, pts, n_ref=2000):
    """Distance of points to a curve segment (dense sampling + Newton)."""
    t_ref = np.linspace(rng[0], rng[1], n_ref)
    q = nurbs.curve_points(c, t_ref)
    _, idx = cKDTree(q).query(pts)
    t = t_ref[idx]
    lo, hi = min(rng), max(rng)
    for _ in range(4):
        d = nurbs.curve_derivs(c, t, 2)
        r = d[0] - pts
        f = np.einsum("ij,ij->i", r, d[1])
        fp = np.einsum("ij,ij->i", d[1], d[1]) + np.einsum("ij,ij->i", r, d[2])
        step = np.where(np.abs(fp) > 1e-300, f / np.where(fp == 0, 1, fp), 0.0)
        t = np.clip(t - step, lo, hi)
    dist = np.linalg.norm(nurbs.curve_points(c, t) - pts, axis=1)
    return np.minimum(dist, np.linalg.norm(q[idx] - pts, axis=1))


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES))
def test_pcurves_on_surface_stay_within_edge_tolerance(name, read_model):
    """S(pcurve(t)) lies within the edge's tolerance of the edge's 3D curve.

    1,000 samples per use. |S(pcurve(t)) - C(t)| bounds the distance to the
    curve from above, so only the samples it does not clear are projected
    onto the curve (dense sampling + Newton).
    """
    r = read_model(name)
    m = ReadModel(r.groups)
    etol = r.groups["edges"]["tolerance"]
    vtol = r.groups["vertices"]["tolerance"]
    vpos = r.groups["vertices"]["position"]
    evert = r.groups["edges"]["vertices"]
    n = 1000
    ratios = []
    for i in range(m.n_patches):
        s = m.surface(i)
        uses = [k for loop in m.loops_of(i) for k in m.uses_of(loop)]
        t = np.stack([np.linspace(*m.use_range[k], n) for k in uses])
        uv = np.concatenate([nurbs.curve_points(m.pcurve(k), tk) for k, tk in zip(uses, t)])
        p_all = nurbs.surface_points(s, uv[:, 0], uv[:, 1]).reshape(len(uses), n, 3)
        for j, k in enumerate(uses):
            e, p = m.use_edge[k], p_all[j]
            if m.edge_degenerate[e]:  # a pole: the pcurve maps onto the vertex
                d = np.linalg.norm(p - vpos[evert[e, 0]], axis=1)
                ratios.append(d.max() / (max(etol[e], vtol[evert[e, 0]]) + 1e-9))
                continue
            c = m.edge_curve(e)
            d = np.linalg.norm(p - nurbs.curve_points(c, t[j]), axis=1)
            far = d > etol[e]
            if far.any():
                d[far] = _distance_to_curve(c, m.edge_range[e], p[far])
            ratios.append(d.max() / (etol[e] + 1e-9))
    ratios = np.array(ratios)
    assert ratios.max() <= 1.0, f"{name}: {np.sum(ratios > 1)} uses off their edge, worst {ratios.max():.3g} x tolerance"
    # the tolerance was raised only as far as the geometry needs
    raised = r.groups["edges"]["tolerance"] > r.groups["edges"]["declared_tolerance"]
    if raised.any():
        assert r.groups["edges"]["tolerance"][raised].max() < 0.05 * np.linalg.norm(np.subtract(*r.attrs["bbox_mm"]))


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES))
def test_patches_match_occt_faces(name, read_model):
    """Our evaluation of each patch lies on OCCT's original face, with its normal."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepLProp import BRepLProp_SLProps
    from OCP.GeomAPI import GeomAPI_ProjectPointOnSurf
    from OCP.gp import gp_Pnt
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp
    from OCP.TopoDS import TopoDS
    from OCP.TopTools import TopTools_IndexedMapOfShape
    from OCP.BRep import BRep_Tool
    from OCP.Geom import Geom_BSplineSurface

    path = model_path(name)
    reader = STEPControl_Reader() if path.suffix.lower() in (".stp", ".step") else IGESControl_Reader()
    reader.ReadFile(str(path))
    reader.TransferRoots()
    fmap = TopTools_IndexedMapOfShape()
    TopExp.MapShapes_s(reader.OneShape(), TopAbs_FACE, fmap)
    r = read_model(name)
    m = ReadModel(r.groups)
    rng = np.random.default_rng(7)
    # OCCT's map and our XCAF walk visit the same located faces; match by
    # position instead of by order, through a sample point of each face.
    worst_pos, worst_dot = 0.0, 1.0
    step = max(1, m.n_patches // 150)  # at most ~150 patches per model
    occt_faces = [TopoDS.Face_s(fmap.FindKey(j)) for j in range(1, fmap.Extent() + 1)]
    occt_surfs = [BRep_Tool.Surface_s(f) for f in occt_faces]
    for i in range(0, m.n_patches, step):
        s = m.surface(i)
        u0, u1, v0, v1 = m.domain(i)
        uv = np.column_stack([rng.uniform(u0, u1, 4), rng.uniform(v0, v1, 4)])
        pts = nurbs.surface_points(s, uv[:, 0], uv[:, 1])
        nrm = nurbs.surface_normals(s, uv[:, 0], uv[:, 1])
        fid = int(r.groups["patches"]["face_id"][i])
        face, surf = occt_faces[fid], occt_surfs[fid]
        ad = BRepAdaptor_Surface(face)
        same_param = isinstance(surf, Geom_BSplineSurface)  # kept as is, no conversion
        for (u, v), p, n in zip(uv, pts, nrm):
            if same_param:
                q = surf.Value(u, v)
                d, (pu, pv) = np.linalg.norm(p - [q.X(), q.Y(), q.Z()]), (u, v)
            else:
                proj = GeomAPI_ProjectPointOnSurf(gp_Pnt(*p), surf)
                assert proj.NbPoints() > 0
                d, (pu, pv) = proj.LowerDistance(), proj.LowerDistanceParameters()
            worst_pos = max(worst_pos, d / max(1.0, float(np.abs(p).max())))
            props = BRepLProp_SLProps(ad, pu, pv, 1, 1e-9)
            if not props.IsNormalDefined():
                continue
            on = props.Normal()
            on = np.array([on.X(), on.Y(), on.Z()])
            if face.Orientation() == TopAbs_REVERSED:
                on = -on
            worst_dot = min(worst_dot, float(on @ n))
    assert worst_pos < 1e-7, f"{name}: patch point off OCCT's surface by {worst_pos:.3g} (relative)"
    assert worst_dot > 0.999, f"{name}: normal disagrees with OCCT's face orientation (dot {worst_dot:.4f})"


# ---------------------------------------------------------------- topology, assemblies, materials


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES))
def test_edge_adjacency_and_flags(name, read_model):
    r = read_model(name)
    m = ReadModel(r.groups)
    g = r.groups
    used = np.zeros(m.n_edges, bool)
    used[g["uses"]["edge"]] = True
    assert used.all(), "every edge is used by some loop"
    for e in range(m.n_edges):
        faces = m.edge_faces(e)
        assert len(faces) >= 1 and np.all(np.diff(faces) > 0)
    # a seam use comes in pairs on its patch
    seam_uses = np.flatnonzero(g["uses"]["seam"])
    loop_patch = np.repeat(g["loops"]["patch"], np.diff(g["loops"]["use_offsets"]))
    pairs = {}
    for k in seam_uses:
        pairs.setdefault((int(loop_patch[k]), int(g["uses"]["edge"][k])), []).append(k)
    assert all(len(v) == 2 for v in pairs.values())
    # materials
    mat = g["patches"]["material"]
    assert len(g["materials"]["name"]) >= 1 and mat.min() >= 0 and mat.max() < len(g["materials"]["name"])
    rgba = g["materials"]["rgba"]
    assert np.all((rgba >= 0) & (rgba <= 1))


def test_closed_solid_edges_have_two_patches(read_model):
    """On a closed solid every non-degenerate, non-seam edge joins two patches."""
    r = read_model("repatch_hpdc_analysissitus.stp")
    m = ReadModel(r.groups)
    e = r.groups["edges"]
    n_faces = np.diff(e["face_offsets"])
    interior = (e["degenerate"] == 0) & (e["seam"] == 0)
    assert np.all(n_faces[interior] == 2)


def test_soup_edges_have_one_patch(read_model):
    r = read_model("bearing_surfaces_occt.iges")
    assert np.all(np.diff(r.groups["edges"]["face_offsets"]) == 1)


def test_assembly_instances_and_colours(read_model):
    r = read_model("as1_assembly_pythonocc.stp")
    g = r.groups
    names = list(g["instances"]["name"])
    assert len(names) == 18 and len(set(names)) == 18
    assert all(n.startswith("as1/") for n in names)
    # placements are applied: the same part placed twice is in two places
    nuts = [i for i, n in enumerate(names) if n.endswith("/nut_3")]
    assert len(nuts) >= 2
    t = g["instances"]["transform"]
    assert not np.allclose(t[nuts[0]], t[nuts[1]])
    inst = g["patches"]["instance"]
    c0 = g["patches"]["poles"][g["patches"]["poles_offsets"][np.flatnonzero(inst == nuts[0])[0]]]
    c1 = g["patches"]["poles"][g["patches"]["poles_offsets"][np.flatnonzero(inst == nuts[1])[0]]]
    assert not np.allclose(c0, c1)
    assert len(g["materials"]["name"]) >= 2, "AS1 carries part colours"
    # which instances place the same part (OCCT's TShape): 5 parts; the nuts all name the first nut
    part = g["instances"]["part"]
    assert len(np.unique(part)) == 5 and np.all(part <= np.arange(18)) and np.all(part[part] == part)
    assert len({int(part[i]) for i in nuts}) == 1
    # an instance's patches are its part's first instance's, moved by the relative placement
    j = int(part[nuts[1]])
    M = np.vstack([t[nuts[1]], [0, 0, 0, 1]]) @ np.linalg.inv(np.vstack([t[j], [0, 0, 0, 1]]))
    pa, pb = np.flatnonzero(inst == j), np.flatnonzero(inst == nuts[1])
    off = g["patches"]["poles_offsets"]
    for a, b in zip(pa, pb):
        pw_a, pw_b = g["patches"]["poles"][off[a]:off[a + 1]], g["patches"]["poles"][off[b]:off[b + 1]]
        xyz_a = pw_a[:, :3] / pw_a[:, 3:]
        assert np.allclose(xyz_a @ M[:3, :3].T + M[:3, 3], pw_b[:, :3] / pw_b[:, 3:], atol=1e-7)


def test_declared_units_recorded(read_model):
    assert read_model("race_car_nose_ansys.stp").attrs["source_unit"].lower() == "metre"
    assert read_model("sunglasses_lens_pythonocc.igs").attrs["source_unit"].upper() in ("IN", "INCH")
    assert read_model("as1_assembly_pythonocc.stp").attrs["length_unit"] == "mm"


# ---------------------------------------------------------------- CLI, errors, determinism


@pytest.mark.parametrize("name,needle", [
    ("broken_header_dme_ansys.stp", "Undefined Parsing"),
    ("odd_tessellated_nist_ftc_08.stp", "no surface"),
    ("odd_wireframe_only_analysissitus.igs", "no faces"),
])
def test_odd_models_fail_cleanly(name, needle, tmp_path):
    out = tmp_path / "x.h5"
    res = run_cli("stage", "read", model_path(name), "-o", out)
    assert res.returncode == 65, res.stderr
    lines = [l for l in res.stderr.splitlines() if "error" in l]
    assert len(lines) == 1 and name in lines[0] and needle in lines[0]
    assert "Traceback" not in res.stderr and res.stdout == ""
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_tessellated_faces_are_listed(tmp_path):
    from nmcompile.errors import BadInputError
    from nmcompile.read import read

    with pytest.raises(BadInputError, match="none of its 273 faces"):
        read(model_path("odd_tessellated_nist_ftc_08.stp"))


def test_missing_file_and_bad_output(tmp_path):
    res = run_cli("stage", "read", tmp_path / "nope.step", "-o", tmp_path / "x.h5")
    assert res.returncode == 66 and "nope.step" in res.stderr
    src = model_path(SAMPLES[0] if SAMPLES else "as1_assembly_pythonocc.stp")
    res = run_cli("stage", "read", src, "-o", tmp_path / "no" / "dir" / "x.h5")
    assert res.returncode == 73, res.stderr
    res = run_cli("stage", "read", src)
    assert res.returncode == 64


def test_cli_read_info_check_and_determinism(tmp_path):
    src = model_path("as1_assembly_pythonocc.stp")
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for out in (a, b):  # two separate processes
        res = run_cli("stage", "read", src, "-o", out)
        assert res.returncode == 0, res.stderr
    assert hashlib.sha256(a.read_bytes()).hexdigest() == hashlib.sha256(b.read_bytes()).hexdigest()
    res = run_cli("info", a, "--json")
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    for key in ("patches", "edges", "loops", "materials", "rational_patches", "seam_edges",
                "degenerate_edges", "skipped_faces", "bbox_mm"):
        assert key in info
    assert info["patches"] == 160 and info["schema"] == "nmcompile.read"
    assert run_cli("check", a).returncode == 0
    # a damaged artifact is rejected
    data = bytearray(a.read_bytes())
    bad = tmp_path / "bad.h5"
    bad.write_bytes(bytes(data[: len(data) // 2]))
    res = run_cli("check", bad, "--json")
    assert res.returncode == 65 and json.loads(res.stdout)["valid"] is False
    res = run_cli("info", bad)
    assert res.returncode == 65 and len(res.stderr.strip().splitlines()) == 1


def test_occt_chatter_is_silenced(tmp_path):
    res = run_cli("stage", "read", model_path("bearing_surfaces_occt.iges"), "-o", tmp_path / "x.h5", "-q")
    assert res.returncode == 0
    assert res.stdout == "" and res.stderr == ""


def test_brep_input(tmp_path, read_model):
    """OCCT's native .brep reads like the STEP it came from."""
    from OCP.BRepTools import BRepTools
    from OCP.STEPControl import STEPControl_Reader

    from nmcompile.read import read

    reader = STEPControl_Reader()
    reader.ReadFile(str(model_path("repatch_hpdc_analysissitus.stp")))
    reader.TransferRoots()
    p = tmp_path / "part.brep"
    BRepTools.Write_s(reader.OneShape(), str(p))
    r = read(p)
    ref = read_model("repatch_hpdc_analysissitus.stp")
    assert len(r.groups["patches"]["face_id"]) == len(ref.groups["patches"]["face_id"])
    np.testing.assert_allclose(r.groups["patches"]["poles"], ref.groups["patches"]["poles"], rtol=1e-12, atol=1e-9)


def test_part_and_face_colours(tmp_path):
    """A part colour and a face colour from XCAF become two materials."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.Quantity import Quantity_Color, Quantity_TOC_RGB
    from OCP.STEPCAFControl import STEPCAFControl_Writer
    from OCP.STEPControl import STEPControl_AsIs
    from OCP.TCollection import TCollection_ExtendedString
    from OCP.TDF import TDF_Label
    from OCP.TDocStd import TDocStd_Document
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.XCAFDoc import XCAFDoc_ColorSurf, XCAFDoc_DocumentTool

    from nmcompile.read import read

    box = BRepPrimAPI_MakeBox(10, 20, 30).Shape()
    doc = TDocStd_Document(TCollection_ExtendedString("MDTV-XCAF"))
    shapes = XCAFDoc_DocumentTool.ShapeTool_s(doc.Main())
    colors = XCAFDoc_DocumentTool.ColorTool_s(doc.Main())
    part = shapes.NewShape()
    shapes.SetShape(part, box)
    colors.SetColor(part, Quantity_Color(0, 0, 1, Quantity_TOC_RGB), XCAFDoc_ColorSurf)
    exp = TopExp_Explorer(box, TopAbs_FACE)
    exp.Next()
    sub = TDF_Label()
    assert shapes.AddSubShape(part, exp.Current(), sub)
    colors.SetColor(sub, Quantity_Color(1, 0, 0, Quantity_TOC_RGB), XCAFDoc_ColorSurf)
    w = STEPCAFControl_Writer()
    w.Transfer(doc, STEPControl_AsIs)
    w.Write(str(tmp_path / "box.step"))
    r = read(tmp_path / "box.step")
    rgba = r.groups["materials"]["rgba"]
    mat = r.groups["patches"]["material"]
    assert len(rgba) == 2 and sorted(np.bincount(mat).tolist()) == [1, 5]
    red = int(np.argmax(rgba[:, 0]))
    assert np.allclose(rgba[red], [1, 0, 0, 1]) and np.count_nonzero(mat == red) == 1


@pytest.mark.parametrize("name", ["wheel_rim.step", "race_car_nose_ansys.stp", "surface_soup.iges"])
def test_surface_type_is_occts(name):
    """cad_faces._surface_type names a face's surface by its Geom class where that says it: the same
    as OCCT's BRepAdaptor_Surface on every face (planes, cylinders, cones, tori, revolutions,
    extrusions and B-splines among these models)."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    from nmcompile.cad_faces import _surface_type

    path = model_path(name)
    rd = IGESControl_Reader() if path.suffix.lower() in (".igs", ".iges") else STEPControl_Reader()
    rd.ReadFile(str(path))
    rd.TransferRoots()
    exp = TopExp_Explorer(rd.OneShape(), TopAbs_FACE)
    seen = set()
    while exp.More():
        face = TopoDS.Face_s(exp.Current())
        exp.Next()
        occt = str(BRepAdaptor_Surface(face).GetType()).split(".")[-1].replace("GeomAbs_", "")
        ours = _surface_type(face, BRep_Tool.Surface_s(face))
        assert ours == occt.replace("SurfaceOf", ""), (ours, occt)
        seen.add(ours)
    assert len(seen) >= 3
