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
from test_seamgraph import edge_samples, near_segments_dist
from trimming_helpers import point_polyline_dist, segments_cross, stages

MODELS = sweep(GOOD_SHARED + SAMPLES)
SEEDS = 20


def mixed_errors(n_patches, e0, seed):
    return e0 * 10 ** np.random.default_rng(seed).uniform(0.0, 1.0, n_patches)


def edge_bounds(pl, sg, e):
    """(E,) the bound of every edge: the lowest error of the patches whose loops use it."""
    u = pl["uses"]
    lp = pl["loops"]
    loop_of_use = np.repeat(np.arange(len(lp["use_offsets"]) - 1), np.diff(lp["use_offsets"]))
    patch_of_use = sg["loops"]["patch"][loop_of_use]
    b = np.full(int(u["edge"].max()) + 1, np.inf)
    np.minimum.at(b, u["edge"], e[patch_of_use])
    return b


def check_mixed_cut(pl, sg, e, samples, data_bad=frozenset()):
    """(problems, worst Hausdorff / bound) of the cut with per-patch errors ``e``."""
    probs = []
    c = cut(sg, e)
    chord = float(pl["info"]["chord_tol_mm"][0])
    inc = sg["incidences"]
    gap_of_loop = np.zeros(len(sg["loops"]["patch"]))
    np.maximum.at(gap_of_loop, inc["loop"], inc["gap_mm"])
    bound = edge_bounds(pl, sg, e)
    u = pl["uses"]
    uoff = pl["loops"]["use_offsets"]
    off = c["loop_offsets"]
    scale = float(np.abs(sg["points"]["position"]).max()) + 1.0
    worst = 0.0
    for k, L in enumerate(c["loop_id"]):
        X = c["xyz"][off[k]:off[k + 1]]
        Xc = np.concatenate([X, X[:1]])
        edges = u["edge"][uoff[L]:uoff[L + 1]]
        S = np.concatenate([samples[int(j)] for j in edges])
        allowed = np.concatenate([np.full(len(samples[int(j)]), bound[j]) for j in edges]) + chord + gap_of_loop[L]
        d = near_segments_dist(S, Xc)
        hard = d > allowed
        if hard.any():
            d[hard] = point_polyline_dist(S[hard], Xc)
        worst = max(worst, float((d / allowed).max()))
        over = d > allowed + 1e-9 * scale
        if over.any():
            i = int(np.argmax(d - allowed))
            probs.append(f"loop {L}: Hausdorff {d[i]:.6g} > bound {allowed[i]:.6g}")
    probs += [f"patch {P}: {n} crossing UV segment pairs" for P, n in uv_crossings(c).items() if P not in data_bad]
    seqs: dict[int, list] = {}
    ic = c["incidence"]
    order = np.argsort(ic, kind="stable")
    ids, starts = np.unique(ic[order], return_index=True)
    for i, a, b in zip(ids, starts, np.append(starts[1:], len(order))):
        roots = c["root"][order[a:b]]
        seqs.setdefault(int(inc["chain"][i]), []).append((roots[::-1][:-1] if inc["reversed"][i] else roots[1:]).tolist())
    probs += [f"chain {ch}: sides differ" for ch, ss in seqs.items() if any(s != ss[0] for s in ss[1:])]
    return probs, worst, c


def uv_crossings(c) -> dict:
    """{patch: pairs of its cut UV segments that meet, other than loop neighbours}."""
    off = c["loop_offsets"]
    out = {}
    for P in np.unique(c["loop_patch"]):
        segs, nxt_of, base = [], [], 0
        for k in np.nonzero(c["loop_patch"] == P)[0]:
            Q = c["uv"][off[k]:off[k + 1]]
            Q = Q[np.any(Q != np.roll(Q, 1, axis=0), axis=1)] if len(Q) > 1 else Q
            segs.append(np.stack([Q, np.roll(Q, -1, axis=0)], 1))
            nxt_of.append(np.roll(base + np.arange(len(Q)), -1))
            base += len(Q)
        nxt = np.concatenate(nxt_of)
        pr = segments_cross(np.concatenate(segs))
        n = int((~((nxt[pr[:, 0]] == pr[:, 1]) | (nxt[pr[:, 1]] == pr[:, 0]))).sum())
        if n:
            out[int(P)] = n
    return out


def _data_bad(sg):
    """Patches whose loops meet in the file itself (the unsimplified level:
    e.g. a hole touching the outer loop at a vertex)."""
    return set(uv_crossings(cut(sg, -1.0)))


def _crossing(c, n):
    from nmcompile.seamcut import crossing_patches

    return crossing_patches(c, n)


@pytest.mark.parametrize("name", MODELS)
def test_mixed_cuts_keep_bounds_and_simple_loops(read_model, name):
    r, pl, sw, report, sg = stages(read_model, name)
    samples = edge_samples(r, pl, 4)
    data_bad = _data_bad(sg)
    extent = float(r.attrs["extent_mm"])
    P = len(sg["patches"]["face_id"])
    worst, untangled = 0.0, 0
    for seed in range(SEEDS):
        e0 = extent * (1e-4, 1e-3, 1e-2)[seed % 3]
        probs, w, c = check_mixed_cut(pl, sg, mixed_errors(P, e0, seed), samples, data_bad)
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
