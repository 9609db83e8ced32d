"""Surface soups sew at least as well as OCCT's BRepBuilderAPI_Sewing, side by side.

For every soup of the development set (bearing, propeller, race car nose,
``surface_soup.iges``) at three tolerances (1e-5x and 1e-4x of the extent,
and ``auto``, the one the model gives), ours leaves no more free edges than
OCCT at the same tolerance (in its manifold and in its non-manifold mode)
and no more non-manifold edges than OCCT's non-manifold mode finds. OCP is
the oracle only. The large 1e-3x tolerance (where matching every candidate
made spurious non-manifold seams) runs with -m slow.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import model_path

from nmcompile.sew import SewOptions, sew
from trimming_helpers import stages

SOUPS = ["bearing_surfaces_occt.iges", "propeller_shaft_bladex.iges", "race_car_nose_ansys.stp", "surface_soup.iges"]
TOLS = ["1e-5x", "1e-4x", "auto"]

_occt: dict = {}


def occt_sewing(path, tol: float, nonmanifold: bool):
    """(free, contiguous, multiple) edges of OCCT's sewing of the file's faces at ``tol`` mm."""
    key = (str(path), tol, nonmanifold)
    if key not in _occt:
        from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
        from OCP.IGESControl import IGESControl_Reader
        from OCP.STEPControl import STEPControl_Reader
        from OCP.TopAbs import TopAbs_FACE
        from OCP.TopExp import TopExp_Explorer

        rd = IGESControl_Reader() if str(path).lower().endswith((".igs", ".iges")) else STEPControl_Reader()
        rd.ReadFile(str(path))
        rd.TransferRoots()
        sw = BRepBuilderAPI_Sewing(tol, True, True, True, nonmanifold)
        ex = TopExp_Explorer(rd.OneShape(), TopAbs_FACE)
        while ex.More():
            sw.Add(ex.Current())
            ex.Next()
        sw.Perform()
        _occt[key] = (sw.NbFreeEdges(), sw.NbContigousEdges(), sw.NbMultipleEdges())
    return _occt[key]


def _ours(read_model, name, tol):
    r, pl, *_ = stages(read_model, name)
    return r, pl, sew(pl, SewOptions(sew_tol=tol), r.attrs["extent_mm"], r.attrs["model_tolerance_mm"])


def _compare(read_model, name, tol, gap_bound=True):
    r, pl, (s, rep) = _ours(read_model, name, tol)
    assert rep["sewn_geometrically"] > 0
    t = rep["sew_tol_mm"]
    nm_mode = occt_sewing(model_path(name), t, True)
    m_mode = occt_sewing(model_path(name), t, False)
    ours = (rep["free_edges"], rep["manifold_edges"], rep["nonmanifold_edges"])
    print(f"{name} at {tol} = {t:.4g} mm ({rep['sew_tol_source']}): ours free/manifold/non-manifold {ours}, "
          f"OCCT non-manifold mode {nm_mode}, manifold mode {m_mode}")
    assert ours[0] <= min(nm_mode[0], m_mode[0]), "more free edges than OCCT"
    assert ours[2] <= nm_mode[2], "non-manifold edges OCCT does not find"
    if gap_bound:  # the sides and the cluster means they now end at are within tol + both chords
        assert rep["max_gap_closed_mm"] <= t + 2 * float(pl["info"]["chord_tol_mm"][0])
    return rep


@pytest.mark.parametrize("tol", TOLS)
@pytest.mark.parametrize("name", SOUPS)
def test_soup_sews_like_occt(read_model, name, tol):
    rep = _compare(read_model, name, tol)
    if tol == "auto":
        assert rep["sew_tol_source"].startswith("auto: ")


@pytest.mark.slow
@pytest.mark.parametrize("name", SOUPS)
def test_soup_sews_like_occt_at_a_large_tolerance(read_model, name):
    # Not the gap bound: at 1e-3x, vertex clusters chained through several
    # vertices move an end by more than the tolerance (race car nose: 2.16 mm
    # at 1.45 mm), and the gap reports it.
    _compare(read_model, name, "1e-3x", gap_bound=False)


def test_auto_tolerance_comes_from_the_model(read_model):
    # propeller: the IGES resolution is 0.0186 mm, its vertices' tolerances (p90) 0.032 mm
    r, pl, (s, rep) = _ours(read_model, "propeller_shaft_bladex.iges", "auto")
    assert r.attrs["model_tolerance_mm"] == pytest.approx(0.0185542)
    assert rep["sew_tol_mm"] >= r.attrs["model_tolerance_mm"] and rep["sew_tol_mm"] > 1e-5 * r.attrs["extent_mm"]
    # bearing (metres declared as mm): resolution 1e-4 "mm" is 6e-4x of its 0.16 extent; auto at most 1e-3x
    r, pl, (s, rep) = _ours(read_model, "bearing_surfaces_occt.iges", "auto")
    assert r.attrs["model_tolerance_mm"] == pytest.approx(1e-4)
    assert 1e-4 <= rep["sew_tol_mm"] <= 1e-3 * r.attrs["extent_mm"] * (1 + 1e-12)
    # the default is auto; an explicit value is the value
    assert SewOptions().sew_tol == "auto"
    assert sew(pl, SewOptions(sew_tol="1e-5x"), r.attrs["extent_mm"])[1]["sew_tol_source"] == "option"


def test_sewing_is_deterministic(read_model):
    r, pl, (a, ra) = _ours(read_model, "race_car_nose_ansys.stp", "1e-4x")
    b, rb = sew(pl, SewOptions(sew_tol="1e-4x"), r.attrs["extent_mm"], r.attrs["model_tolerance_mm"])
    assert ra == rb
    for g in a:
        for k in a[g]:
            assert np.array_equal(a[g][k], b[g][k]), (g, k)
