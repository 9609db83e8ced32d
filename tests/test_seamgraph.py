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
from scipy.spatial import cKDTree
from conftest import GOOD_SHARED, SAMPLES, sweep

from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points
from nmcompile.seamgraph import SeamGraphOptions, cut, seamgraph, summary
from nmcompile.errors import OptionsError
from trimming_helpers import point_polyline_dist, segments_cross, stages

MODELS = sweep(GOOD_SHARED + SAMPLES)


def error_levels(sg, n):
    err = sg["points"]["error"]
    fin = err[np.isfinite(err) & (err > 0)]
    lo, hi = float(fin.min()), float(fin.max())
    lv = np.concatenate([[0.0], np.geomspace(max(lo, hi * 1e-7), hi * 1.01, n - 1)])
    return lv


def edge_samples(r, pl, per_seg):
    """Exact 3D curve samples per edge: per_seg samples in every polyline segment."""
    m = ReadModel(r.groups)
    e = pl["edges"]
    off = e["point_offsets"]
    out = {}
    s = np.linspace(0.0, 1.0, per_seg + 1)[:-1]
    for i in range(m.n_edges):
        t = e["params"][off[i]:off[i + 1]]
        if m.edge_degenerate[i]:
            out[i] = e["points"][off[i]:off[i] + 1]
            continue
        ts = np.concatenate([(t[:-1, None] + np.diff(t)[:, None] * s[None]).ravel(), t[-1:]])
        out[i] = curve_points(m.edge_curve(i), ts)
    return out


def near_segments_dist(S, Xc, k=8):
    A, D = Xc[:-1], Xc[1:] - Xc[:-1]
    k = min(k, len(A))
    _, idx = cKDTree(A + 0.5 * D).query(S, k=k)
    idx = idx.reshape(len(S), k)
    a, d = A[idx], D[idx]
    dd = np.einsum("nkd,nkd->nk", d, d)
    t = np.clip(np.einsum("nkd,nkd->nk", S[:, None] - a, d) / np.where(dd > 0, dd, 1.0), 0, 1)
    return np.linalg.norm(S[:, None] - (a + t[..., None] * d), axis=2).min(1)


def check_cut(r, pl, sw, sg, e, samples, data_bad=frozenset()):
    """(problems, vertex count, worst Hausdorff ratio, patches whose UV loops
    are not simple) of the cut at e; patches in ``data_bad`` (not simple in
    the file itself, at the unsimplified level) are only collected."""
    probs = []
    c = cut(sg, e)
    chord = float(pl["info"]["chord_tol_mm"][0])
    inc = sg["incidences"]
    gap_of_loop = np.zeros(len(sg["loops"]["patch"]))
    np.maximum.at(gap_of_loop, inc["loop"], inc["gap_mm"])
    u = pl["uses"]
    uoff = pl["loops"]["use_offsets"]
    off = c["loop_offsets"]
    scale = float(np.abs(sg["points"]["position"]).max()) + 1.0
    worst = 0.0
    bad_patches = set()
    by_patch: dict[int, list] = {}
    for k, L in enumerate(c["loop_id"]):
        X = c["xyz"][off[k]:off[k + 1]]
        Xc = np.concatenate([X, X[:1]])
        S = np.concatenate([samples[int(u["edge"][j])] for j in range(uoff[L], uoff[L + 1])])
        allowed0 = e + chord + gap_of_loop[L]
        # distance to the segments with the 8 nearest midpoints is an upper bound;
        # the exact distance to the whole cut polyline where that is not enough
        ub = near_segments_dist(S, Xc)
        hard = ub > allowed0
        if hard.any():
            ub[hard] = point_polyline_dist(S[hard], Xc)
        d = ub.max()
        allowed = e + chord + gap_of_loop[L] + 1e-9 * scale
        worst = max(worst, d / (e + chord + gap_of_loop[L]))
        if d > allowed:
            probs.append(f"loop {L}: Hausdorff {d:.6g} > e + chord_tol {allowed:.6g}")
        by_patch.setdefault(int(c["loop_patch"][k]), []).append(k)
    # UV: per patch, all segments of its loops; only neighbours in a loop may touch
    for P, ks in by_patch.items():
        segs, ids, nxt_of = [], [], []
        base = 0
        for k in ks:
            Q = c["uv"][off[k]:off[k + 1]]
            # consecutive repeats (tiny or pole edges) are zero-length segments: skip them
            Q = Q[np.any(Q != np.roll(Q, 1, axis=0), axis=1)] if len(Q) > 1 else Q
            n = len(Q)
            segs.append(np.stack([Q, np.roll(Q, -1, axis=0)], 1))
            idx = base + np.arange(n)
            ids.append(idx)
            nxt_of.append(np.roll(idx, -1))
            base += n
        S = np.concatenate(segs)
        nxt = np.concatenate(nxt_of)
        pr = segments_cross(S)
        adj = (nxt[pr[:, 0]] == pr[:, 1]) | (nxt[pr[:, 1]] == pr[:, 0])
        bad = pr[~adj]
        if len(bad):
            bad_patches.add(P)
        if len(bad) and P not in data_bad:
            probs.append(f"patch {P}: {len(bad)} crossing UV segment pairs, e.g. {bad[0].tolist()}")
    # watertight: every side of a chain has the same interior vertices
    seqs: dict[int, list] = {}
    ic = c["incidence"]
    order = np.argsort(ic, kind="stable")
    ids, starts = np.unique(ic[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for i, a, b in zip(ids, starts, ends):
        roots = c["root"][order[a:b]]
        interior = roots[::-1][:-1] if inc["reversed"][i] else roots[1:]
        seqs.setdefault(int(inc["chain"][i]), []).append(interior.tolist())
    for ch, ss in seqs.items():
        if any(s != ss[0] for s in ss[1:]):
            probs.append(f"chain {ch}: sides differ")
    return probs, c["vertices"], worst, bad_patches


@pytest.mark.parametrize("name", MODELS)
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
