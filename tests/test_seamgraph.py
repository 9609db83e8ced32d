"""Seamgraph stage: the multiresolution Seam Graph and its cuts, on real models.

Checked at >= 20 errors across each model's range (default run: every
model; the exhaustive 40-level sweep with denser curve samples is `slow`):
Hausdorff from the exact trimming curves to the cut <= e + chord_tol (+ the
sewing gap on geometrically sewn sides), identical vertex sequences on both
sides of every seam, vertex counts non-increasing in e, simple and mutually
non-crossing UV loops per patch.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import GOOD_SHARED, SAMPLES, sweep

from nmcompile.seamgraph import SeamGraphOptions, cut, seamgraph, summary
from nmcompile.errors import OptionsError
from trimming_helpers import check_cut as shared_check_cut
from trimming_helpers import edge_samples, stages, uv_crossings

MODELS = sweep(GOOD_SHARED + SAMPLES)


def error_levels(sg, n):
    err = sg["points"]["error"]
    fin = err[np.isfinite(err) & (err > 0)]
    lo, hi = float(fin.min()), float(fin.max())
    lv = np.concatenate([[0.0], np.geomspace(max(lo, hi * 1e-7), hi * 1.01, n - 1)])
    return lv


def check_cut(r, pl, sw, sg, e, samples, data_bad=frozenset()):
    """(problems, vertex count, worst Hausdorff ratio, patches whose UV loops
    are not simple) of the cut at e (``trimming_helpers.check_cut``)."""
    probs, worst, c = shared_check_cut(pl, sg, e, samples, data_bad)
    return probs, c["vertices"], worst, set(uv_crossings(c))


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES, slow=("car_body.step", "wheel_rim.iges")))
def test_cuts(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    samples = edge_samples(r, pl, 4)
    counts, worst = [], 0.0
    _, _, _, data_bad = check_cut(r, pl, sw, sg, -1.0, samples)
    assert len(data_bad) <= max(2, 0.01 * len(sg["patches"]["face_id"])), sorted(data_bad)
    for e in error_levels(sg, 20):
        probs, nv, w, _ = check_cut(r, pl, sw, sg, e, samples, data_bad)
        assert not probs, f"{name} at e={e:g}: {probs[:3]}"
        counts.append(nv)
        worst = max(worst, w)
    assert all(a >= b for a, b in zip(counts, counts[1:])), f"vertex counts increase: {counts}"
    assert counts[-1] < counts[0], "no simplification at all"
    print(f"{name}: vertices {counts[0]} -> {counts[-1]}, worst Hausdorff / (e + chord_tol) = {worst:.3f}, "
          f"patches not simple in the file: {sorted(data_bad)}")


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_cuts_exhaustive(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    samples = edge_samples(r, pl, 16)
    _, _, _, data_bad = check_cut(r, pl, sw, sg, -1.0, samples)
    for e in error_levels(sg, 40):
        probs, _, _, _ = check_cut(r, pl, sw, sg, e, samples, data_bad)
        assert not probs, f"{name} at e={e:g}: {probs[:3]}"


@pytest.mark.parametrize("name", ["repatch_hpdc_analysissitus.stp"])
def test_deterministic_and_summary(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    again = seamgraph(sw, SeamGraphOptions(), r.attrs["extent_mm"], r.groups["patches"])
    for gname, g in sg.items():
        for k, v in g.items():
            assert np.array_equal(np.asarray(v), np.asarray(again[gname][k])), (gname, k)
    s = summary(sg, {})
    for key in ("vertices", "seam_edges", "min_error_mm", "max_error_mm", "vertices_at_error_mm"):
        assert key in s
    assert s["min_error_mm"] < s["max_error_mm"]
    assert s["vanishing_patches"] > 0
    # a patch that vanished has no loop in the cut; one that did not keeps its outer loop
    e = float(np.median(sg["patches"]["vanish_error"][np.isfinite(sg["patches"]["vanish_error"])]))
    c = cut(sg, e)
    kept = set(c["loop_patch"][c["loop_outer"]].tolist())
    van = set(np.nonzero(c["vanished"])[0].tolist())
    assert van and not (kept & van)
    assert kept | van == set(range(len(sg["patches"]["face_id"])))


def test_options():
    with pytest.raises(OptionsError, match="seamgraph: max_error"):
        SeamGraphOptions(max_error=0).validate()
    with pytest.raises(OptionsError, match="seamgraph"):
        SeamGraphOptions(max_error="abc").validate()
