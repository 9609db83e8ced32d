"""Mixed cuts of the Seam Graph: a different error on every patch.

The previewer's cut gives every patch its own error; so will any exporter
that wants fine patches next to coarse ones. For >= 20 seeded random
assignments per model, errors spread 10x (log-uniform in [e0, 10 e0]):

* every seam's one-sided Hausdorff distance from the EXACT edge curves (the
  read stage's curves, sampled inside every polyline segment) to the cut is
  within that seam's bound: the lowest error of the patches using the edge,
  plus chord_tol (plus the sewing gap on geometrically sewn sides);
* every patch's UV loops are simple and do not cross one another (checked by
  this file's own segment test, not by the cut's);
* both sides of every seam carry the same points.

Watertightness of the tessellated mixed cuts is in test_preview (it needs
compiled packs).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import GOOD_SHARED, SAMPLES, sweep

from nmcompile.seamcut import cut
from trimming_helpers import check_cut, edge_samples, stages, uv_crossings

MODELS = sweep(GOOD_SHARED + SAMPLES)
SEEDS = 20


def mixed_errors(n_patches, e0, seed):
    return e0 * 10 ** np.random.default_rng(seed).uniform(0.0, 1.0, n_patches)


def _data_bad(sg):
    """Patches whose loops meet in the file itself (the unsimplified level:
    e.g. a hole touching the outer loop at a vertex)."""
    return set(uv_crossings(cut(sg, -1.0)))


def _crossing(c, n):
    from nmcompile.seamcut import crossing_patches

    return crossing_patches(c, n)


@pytest.mark.parametrize("name", sweep(GOOD_SHARED + SAMPLES, slow=("car_body.step",)))
def test_mixed_cuts_keep_bounds_and_simple_loops(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    samples = edge_samples(r, pl, 4)
    data_bad = _data_bad(sg)
    extent = float(r.attrs["extent_mm"])
    P = len(sg["patches"]["face_id"])
    worst, untangled = 0.0, 0
    for seed in range(SEEDS):
        e0 = extent * (1e-4, 1e-3, 1e-2)[seed % 3]
        probs, w, c = check_cut(pl, sg, mixed_errors(P, e0, seed), samples, data_bad)
        assert not probs, f"{name} seed {seed}: {probs[:3]}"
        worst = max(worst, w)
        untangled += len(c["untangled"])
    print(f"{name}: {SEEDS} mixed cuts, worst Hausdorff / bound = {worst:.3f}, patches untangled {untangled}")


def test_untangling_is_what_keeps_loops_simple(read_model):
    """The wheel rim's 12-loop plane crosses itself under some mixed cuts
    (the issue's finding); the refinement is what removes the crossings,
    and it lowers errors only, on both sides of every seam."""
    r, pl, sw, report, sg = stages(read_model, "wheel_rim.step")
    P = len(sg["patches"]["face_id"])
    extent = float(r.attrs["extent_mm"])
    raw_bad = refined = 0
    for seed in range(SEEDS):
        e = mixed_errors(P, 1e-3 * extent, seed)
        raw = cut(sg, e, untangle=False)
        raw_bad += int(_crossing(raw, P).any())
        c = cut(sg, e)
        assert not _crossing(c, P).any()
        refined += len(c["untangled"])
        # without a crossing the cut is exactly the unrefined one
        if len(c["untangled"]) == 0:
            assert np.array_equal(c["point"], raw["point"]) and np.array_equal(c["root"], raw["root"])
    assert raw_bad > 0, "no mixed cut crossed: the test lost its subject"
    assert refined > 0
    # uniform cuts need no refinement
    for f in (1e-4, 1e-3, 1e-2):
        assert len(cut(sg, np.full(P, f * extent))["untangled"]) == 0


def test_a_hole_down_to_a_slit_counts_twice():
    """``doubled_patches``: a hole of a drawn patch down to 2 points is a slit
    whose segment the patch runs on both sides; with the two walls that meet
    on it, four triangles would weld on one edge, so all three are refined.
    A loop down to 2 points that is a patch's outer loop draws nothing."""
    from nmcompile.seamcut import doubled_patches

    # patch 0: outer [0, 1, 2, 3], hole [5, 5, 6, 6]; patches 1, 2: walls [5, 6, 7], [5, 6, 8]
    loops = [([0, 1, 2, 3], 0, True), ([5, 5, 6, 6], 0, False), ([5, 6, 7], 1, True), ([5, 6, 8], 2, True)]
    root = np.concatenate([r for r, _, _ in loops])
    c = dict(root=root, loop_offsets=np.cumsum([0] + [len(r) for r, _, _ in loops]),
             loop_patch=np.array([p for _, p, _ in loops]), loop_outer=np.array([o for _, _, o in loops]),
             incidence=np.arange(len(root)))
    groups = {"incidences": {"chain": np.arange(len(root))}}  # every row its own one-sided chain
    assert doubled_patches(c, groups, 3).tolist() == [True, True, True]
    c["loop_outer"] = np.array([True, True, True, True])  # the slit as an outer loop: no triangles on it
    assert doubled_patches(c, groups, 3).tolist() == [False, False, False]
