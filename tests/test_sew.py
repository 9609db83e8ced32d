"""Sew stage on the real models: one shared graph, counts, and OCCT agreement.

Closed solids give 0 free edges; every loop closes in 3D through shared
graph vertices; every side of a seam has UV at exactly the seam's points;
on the surface soups no more free or non-manifold edges than OCCT's
BRepBuilderAPI_Sewing (non-manifold mode) at the same tolerance (the full
side-by-side is tests/test_sew_occt.py).
Also the CLI of the three trimming stages (exit codes, byte-identical
output, `nmcompile info --json`).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import GOOD_SHARED, SAMPLES, sweep, model_path

from nmcompile.errors import OptionsError
from nmcompile.sew import SewOptions, sew
from trimming_helpers import stages

MODELS = sweep(GOOD_SHARED + SAMPLES)
CLOSED = ["as1_assembly_pythonocc.stp", "headphone_headband_ploopy.step", "laptop_case_framework.stp",
          "pcb_tutorial_board_ansys.stp", "repatch_hpdc_analysissitus.stp", "tail_section_asm_analysissitus.stp"]
NMCOMPILE = str(Path(sys.executable).parent / "nmcompile")


@pytest.mark.parametrize("name", MODELS)
def test_graph_structure(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    ch, inc, lp = sw["chains"], sw["incidences"], sw["loops"]
    G = int(sw["points"]["graph_vertex"].sum())
    off = ch["point_offsets"]
    n = np.diff(off)
    assert (n >= 2).all()
    assert (ch["point"][off[:-1]] < G).all() and (ch["point"][off[1:] - 1] < G).all()
    inner = np.ones(len(ch["point"]), bool)
    inner[off[:-1]] = inner[off[1:] - 1] = False
    assert (ch["point"][inner] >= G).all()
    # interior points belong to exactly one chain
    assert len(np.unique(ch["point"][inner])) == inner.sum()
    assert np.array_equal(np.diff(inc["uv_offsets"]), n[inc["chain"]])
    assert np.array_equal(np.bincount(inc["chain"], minlength=len(n)), ch["incidences"])
    # loops close in 3D through shared graph vertices
    for L in range(len(lp["patch"])):
        ii = lp["incidence"][lp["incidence_offsets"][L]:lp["incidence_offsets"][L + 1]]
        assert (inc["loop"][ii] == L).all() and (inc["patch"][ii] == lp["patch"][L]).all()
        c = inc["chain"][ii]
        s = np.where(inc["reversed"][ii] == 1, ch["point"][off[c + 1] - 1], ch["point"][off[c]])
        e = np.where(inc["reversed"][ii] == 1, ch["point"][off[c]], ch["point"][off[c + 1] - 1])
        assert np.array_equal(np.roll(e, 1), s), (name, L)
    # counts add up
    assert report["seam_edges"] == report["free_edges"] + report["manifold_edges"] + report["nonmanifold_edges"]
    assert report["seam_edges"] + report["degenerate_edges"] == len(n)
    if name in CLOSED:
        assert report["free_edges"] == 0 and report["nonmanifold_edges"] == 0
        assert report["max_gap_closed_mm"] == 0.0


def _occt_sewing(path, tol):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer

    rd = IGESControl_Reader() if str(path).lower().endswith((".igs", ".iges")) else STEPControl_Reader()
    rd.ReadFile(str(path))
    rd.TransferRoots()
    sw = BRepBuilderAPI_Sewing(tol, True, True, True, True)  # non-manifold mode, like ours
    ex = TopExp_Explorer(rd.OneShape(), TopAbs_FACE)
    while ex.More():
        sw.Add(ex.Current())
        ex.Next()
    sw.Perform()
    return sw.NbFreeEdges(), sw.NbContigousEdges(), sw.NbMultipleEdges()


# The soups side by side with OCCT at three tolerances each: tests/test_sew_occt.py. Here the
# untrimmed lens (9 B-spline faces on their natural boundaries) and the bearing at 1e-5 mm, its
# modelling tolerance as given before sew_tol="auto" (metres declared as mm, bbox 0.16).
SOUPS = [("sunglasses_lens_pythonocc.igs", "1e-5x"), ("bearing_surfaces_occt.iges", 1e-5)]


@pytest.mark.parametrize("name,tol", SOUPS)
def test_counts_no_worse_than_occt(read_model, name, tol):
    r, pl, *_ = stages(read_model, name)
    s, rep = sew(pl, SewOptions(sew_tol=tol), r.attrs["extent_mm"])
    assert rep["sewn_geometrically"] > 0
    occt = _occt_sewing(model_path(name), rep["sew_tol_mm"])
    ours = (rep["free_edges"], rep["manifold_edges"], rep["nonmanifold_edges"])
    print(f"{name} at {rep['sew_tol_mm']:.3g} mm: ours free/manifold/non-manifold {ours}, OCCT {occt}")
    assert ours[0] <= occt[0] and ours[2] <= occt[2]
    assert rep["max_gap_closed_mm"] <= rep["sew_tol_mm"] + 2 * float(pl["info"]["chord_tol_mm"][0])


def test_topology_mode_leaves_soup_unsewn(read_model):
    r, pl, *_ = stages(read_model, "propeller_shaft_bladex.iges")
    s, report = sew(pl, SewOptions(mode="topology"), r.attrs["extent_mm"])
    assert report["manifold_edges"] == 0 and report["free_edges"] == report["seam_edges"]


def test_bad_options():
    with pytest.raises(OptionsError, match="^sew: sew_tol"):
        SewOptions(sew_tol=0).validate()
    with pytest.raises(OptionsError, match="^sew: mode"):
        SewOptions(mode="magic").validate()


def _run(*args):
    return subprocess.run([NMCOMPILE, "-q", *map(str, args)], capture_output=True, text=True)


def test_cli_chain(tmp_path):
    model = model_path("sunglasses_lens_pythonocc.igs")
    rd, pl, sw, sg = (tmp_path / f"{x}.h5" for x in ("read", "poly", "sew", "sg"))
    assert _run("stage", "read", model, "-o", rd).returncode == 0
    assert _run("stage", "polyline", rd, "-o", pl, "--chord-tol", "1e-4x").returncode == 0
    assert _run("stage", "sew", pl, rd, "-o", sw).returncode == 0
    assert _run("stage", "seamgraph", sw, rd, "-o", sg).returncode == 0
    for f in (pl, sw, sg):
        assert _run("check", f).returncode == 0
    info = json.loads(_run("info", "--json", sw).stdout)
    for k in ("seam_edges", "free_edges", "manifold_edges", "nonmanifold_edges", "max_gap_closed_mm"):
        assert k in info
    assert info["free_edges"] == 6 and info["manifold_edges"] == 15
    info = json.loads(_run("info", "--json", sg).stdout)
    for k in ("vertices", "seam_edges", "min_error_mm", "max_error_mm", "vertices_at_error_mm"):
        assert k in info
    counts = list(info["vertices_at_error_mm"].values())
    assert counts == sorted(counts, reverse=True) and counts[-1] < counts[0]
    # byte-identical reruns
    again = tmp_path / "sg2.h5"
    assert _run("stage", "seamgraph", sw, rd, "-o", again).returncode == 0
    assert again.read_bytes() == sg.read_bytes()
    # bad input: one line, distinct exit codes, nothing written
    bad = _run("stage", "sew", rd, rd, "-o", tmp_path / "x.h5")
    assert bad.returncode == 65 and len(bad.stderr.strip().splitlines()) == 1 and "nmcompile.polyline" in bad.stderr
    bad = _run("stage", "polyline", rd, "-o", tmp_path / "x.h5", "--chord-tol", "-1")
    assert bad.returncode == 64 and "polyline: chord_tol" in bad.stderr
    bad = _run("stage", "seamgraph", tmp_path / "missing.h5", rd, "-o", tmp_path / "x.h5")
    assert bad.returncode == 66
    assert not (tmp_path / "x.h5").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["poly.h5", "read.h5", "sew.h5", "sg.h5", "sg2.h5"]
