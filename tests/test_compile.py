"""The one-command compile: outputs, cache, incremental patches, -j, dask, depfiles.

The compile of MODEL that most tests look at is the session's in-process
build (conftest ``compiled``); the CLI runs as a subprocess only where the
command line is the subject (exit codes, -q and plain logs, -M, -j, --force,
--scheduler, the Make pipeline, check / info).  Tests that reuse its work
folder work on a copy.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SAMPLE_MODELS, model_path

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
MODEL = SAMPLE_MODELS / "filleted_part.step"


def run(*args, cwd=None):
    return subprocess.run(NMCOMPILE + [str(a) for a in args], capture_output=True, text=True, cwd=cwd)


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def compile_json(*args):
    res = run(*args, "--json", "-q")
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def built(compiled):
    out = compiled(MODEL.name)
    work = out.parent / ".nmcompile" / out.stem
    rep = json.loads((work / "build-report.json").read_text())
    return out, work, rep


def copy_work(work: Path, to: Path) -> Path:
    """A copy of a work folder (artifacts + patch cache): still valid, and the session's stays untouched."""
    shutil.copytree(work, to)
    return to


def test_compile_writes_a_valid_nmpack(built):
    out, work, rep = built
    assert out.is_file() and not list(out.parent.glob(".*.tmp")) and not list(work.glob(".*.tmp"))
    # (reused or not: under xdist another worker may have built this model first, conftest.compiled)
    assert all(Path(s["artifact"]).is_file() for s in rep["stages"].values()) and len(rep["stages"]) == 8
    assert rep["output_sha256"] == sha(out)
    res = run("check", out)
    assert res.returncode == 0, res.stderr
    info = json.loads(run("info", out, "--json").stdout)
    stages = set(rep["stages"])
    assert stages == {"read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack"}
    for key in ("patches", "materials", "atlas", "sae_deg", "seam_vertices", "free_edges", "bytes", "stage_seconds"):
        assert key in info, key
    assert info["patches"] == 61 and info["free_edges"] == 0  # a closed solid
    assert set(info["stage_seconds"]) == stages
    assert info["bytes"] == out.stat().st_size


def test_quiet_cli_compile_with_jobs_and_depfile(built, tmp_path):
    """A fresh CLI compile: -q prints nothing at all (OCCT's chatter included),
    -M writes the depfile, -j 2 gives the bytes of the serial in-process build."""
    out, _, _ = built
    q = tmp_path / "part.nmpack"
    res = run(MODEL, "-o", q, "-M", tmp_path / "part.d", "-j", "2", "-q")
    assert res.returncode == 0 and res.stdout == "" and res.stderr == "", res.stderr
    assert (tmp_path / "part.d").read_text() == f"{q}: {MODEL}\n"
    assert not list(tmp_path.glob(".*.tmp"))
    assert sha(q) == sha(out)


def test_check_thresholds_and_damage(built, tmp_path):
    out, _, _ = built
    res = run("check", out, "--json", "--max-sae", "5", "--max-free-edges", "0")
    rep = json.loads(res.stdout)
    assert res.returncode == 0 and rep["valid"] and rep["problems"] == []
    res = run("check", out, "--json", "--max-sae", "0.001")
    rep = json.loads(res.stdout)
    assert res.returncode == 65 and not rep["valid"] and "max-sae" in rep["problems"][0]
    # schema-valid but inconsistent: an index out of range, a texture leaving its rectangle
    # (written in the decoded 1.1 layout, which check reads as it reads any pack)
    from nmcompile.artifact import write_artifact
    from nmcompile.pack_codec import layout_1_1, read_pack

    art = read_pack(out)
    for what in ("material", "texture"):
        g = {k: dict(v) for k, v in art.groups.items()}
        p = g["patches"]
        if what == "material":
            p["material"] = p["material"].copy()
            p["material"][3] = len(g["materials"]["name"])
        else:
            p["control_points"] = p["control_points"].copy()
            p["control_points"][p["poles_offsets"][2]:p["poles_offsets"][3], 3] += 5.0
        f = tmp_path / f"{what}.nmpack"
        write_artifact(f, "nmcompile.pack", layout_1_1(g), params=art.params, inputs=art.inputs, attrs=art.attrs,
                       version="1.1")
        res = run("check", f, "--json")
        rep = json.loads(res.stdout)
        assert res.returncode == 65 and len(rep["problems"]) == 1, rep
        assert ("material" if what == "material" else "atlas rectangle") in rep["problems"][0]
    bad = tmp_path / "bad.nmpack"
    data = bytearray(out.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    assert run("check", bad).returncode == 65


def test_cache_reuse_gives_identical_bytes(built, tmp_path):
    from nmcompile.build import build

    out, work, _ = built
    w = copy_work(work, tmp_path / "work")
    again = tmp_path / "again.nmpack"
    res = build(MODEL, again, work_dir=w)  # same work folder: every stage is reused
    assert all(s.reused for s in res.stages)
    assert sha(again) == sha(out)


def test_option_change_rebuilds_only_downstream_and_logs_plain_lines(built, tmp_path):
    """--resolution (the shortcut of --set stretch.resolution) on a used work
    folder: upstream stages reused, stretch and below rebuilt; not a terminal:
    one plain log line per stage, no carriage returns."""
    out, work, _ = built
    w = copy_work(work, tmp_path / "work")
    other = tmp_path / "res.nmpack"
    res = run(MODEL, "-o", other, "--work-dir", w, "--resolution", "22.5", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    reused = {k: v["reused"] for k, v in rep["stages"].items()}
    assert reused == {"read": True, "polyline": True, "sew": True, "seamgraph": True,
                      "stretch": False, "texfit": False, "atlas": False, "pack": False}
    assert sha(other) != sha(out)
    assert "\r" not in res.stderr
    lines = res.stderr.splitlines()
    for name, was in reused.items():
        assert sum(line.startswith(f"nmcompile: {name}: ") for line in lines) == 1, (name, res.stderr)
        assert f"nmcompile: {name}: " + ("reused cached artifact" if was else "done in ") in res.stderr, name


def _soup_with_one_face_changed(folder: Path, n_faces: int = 24):
    """Two STEP files of the same faces, one face scaled in the second."""
    from OCP.BRep import BRep_Builder
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Transform
    from OCP.gp import gp_Pnt, gp_Trsf
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Reader, STEPControl_Writer
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS_Compound

    r = STEPControl_Reader()
    r.ReadFile(str(SAMPLE_MODELS / "car_body.step"))
    r.TransferRoots()
    faces, exp = [], TopExp_Explorer(r.OneShape(), TopAbs_FACE)
    while exp.More() and len(faces) < n_faces:
        faces.append(exp.Current())
        exp.Next()
    paths = []
    for k, name in enumerate(("a.step", "b.step")):
        comp, b = TopoDS_Compound(), BRep_Builder()
        b.MakeCompound(comp)
        for i, f in enumerate(faces):
            if k == 1 and i == 5:
                t = gp_Trsf()
                t.SetScale(gp_Pnt(0, 0, 0), 1.05)
                f = BRepBuilderAPI_Transform(f, t, True).Shape()
            b.Add(comp, f)
        w = STEPControl_Writer()
        w.Transfer(comp, STEPControl_AsIs)
        w.Write(str(folder / name))
        paths.append(folder / name)
    return paths


def test_incremental_recompile_recomputes_only_the_changed_patch(tmp_path):
    from nmcompile.build import build

    a, b = _soup_with_one_face_changed(tmp_path)
    work = tmp_path / "work"
    ra = build(a, tmp_path / "a.nmpack", work_dir=work)
    rb = build(b, tmp_path / "b.nmpack", work_dir=work)
    assert ra.patch_reuse == {"stretch": 0, "texfit": 0, "atlas-bake": 0}
    assert rb.patch_reuse == {"stretch": 23, "texfit": 23, "atlas-bake": 23}
    # and the result is what a clean build of b gives
    clean = tmp_path / "clean.nmpack"
    build(b, clean, work_dir=tmp_path / "clean-work")
    assert sha(clean) == sha(tmp_path / "b.nmpack")


def test_force_on_a_dask_cluster_gives_the_same_bytes(built, tmp_path):
    """--force on a complete work folder rebuilds every stage, here with the
    per-patch work sent to a dask cluster: the bytes of the serial build."""
    from distributed import LocalCluster

    out, work, _ = built
    w = copy_work(work, tmp_path / "work")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        rep = compile_json(MODEL, "-o", tmp_path / "dask.nmpack", "--work-dir", w, "--force",
                           "--scheduler", cluster.scheduler_address)
    assert not any(s["reused"] for s in rep["stages"].values())
    assert sha(tmp_path / "dask.nmpack") == sha(out)


def test_failures_leave_no_output(tmp_path):
    """(Bad and unknown --set options: tests/test_stage_contract.py, for every option.)"""
    out = tmp_path / "x.nmpack"
    res = run(model_path("broken_header_dme_ansys.stp"), "-o", out)
    assert res.returncode == 65 and "broken_header_dme_ansys.stp" in res.stderr
    assert not out.exists()
    res = run(tmp_path / "missing.step", "-o", out)
    assert res.returncode == 66 and not out.exists()


def test_make_pipeline_rebuilds_only_downstream_of_a_changed_option(tmp_path):
    """sample_models/Makefile: one target per stage; options are prerequisites."""
    import os

    if shutil.which("make") is None:
        pytest.fail("GNU make is needed for the per-stage Make pipeline")
    b = tmp_path / "fp"
    exe = Path(sys.executable).parent / "nmcompile"
    base = ["make", "-s", "-C", str(SAMPLE_MODELS), "MODEL=filleted_part.step", f"B={b}", f"NMCOMPILE={exe}"]
    stages = ["read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas"]

    def mtimes():
        files = {s: Path(f"{b}.{s}.h5") for s in stages} | {"pack": Path(f"{b}.nmpack")}
        return {s: os.stat(f).st_mtime_ns for s, f in files.items()}

    assert subprocess.run(base, capture_output=True, text=True).returncode == 0
    first = mtimes()
    assert subprocess.run(base, capture_output=True, text=True).returncode == 0
    assert mtimes() == first, "nothing changed: nothing rebuilt"
    res = subprocess.run(base + ["STRETCH_OPTS=--resolution 22.5"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    after = mtimes()
    assert [s for s in after if after[s] != first[s]] == ["stretch", "texfit", "atlas", "pack"]
    assert run("check", f"{b}.nmpack").returncode == 0
