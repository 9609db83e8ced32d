"""The seamgraph stage's steps on one hand-made square patch.

Four chains of three points (one middle point 0.01 off the line): the state
setup, the initial queue, the simplification loop run in error bands, and
the output assembly against the whole ``seamgraph``.
"""

from __future__ import annotations

import numpy as np

from nmcompile.artifact import validate_data
from nmcompile.seamgraph import (SeamGraphOptions, SimplifyState, bound_remove, collapse_cost, initial_queue,
                                 seamgraph, seamgraph_groups, simplify)
from nmcompile.sew import SewOptions, sew
from test_sew_steps import polyline_groups

OFF = 0.01  # the first edge's middle point is this far off its chord
SQUARE = [[(0, 0, 0), (0.5, OFF, 0), (1, 0, 0)], [(1, 0, 0), (1, 0.5, 0), (1, 1, 0)],
          [(1, 1, 0), (0.5, 1, 0), (0, 1, 0)], [(0, 1, 0), (0, 0.5, 0), (0, 0, 0)]]


def square_sew():
    g = polyline_groups(SQUARE, [[(0, 0), (1, 0), (2, 0), (3, 0)]])
    s, rep = sew(g, SewOptions(sew_tol=1e-3), 1.0)
    assert (rep["graph_vertices"], rep["seam_edges"], rep["free_edges"]) == (4, 4, 4)
    return s


def test_state_setup():
    st = SimplifyState(square_sew())
    assert st.G == 4 and len(st.slot_point) == 12
    assert st.first.sum() == st.last.sum() == 4
    assert st.nxt[st.last].tolist() == [-1] * 4 and st.prv[st.first].tolist() == [-1] * 4
    assert np.isinf(st.err).all() and (st.parent == -1).all()
    # the outer loop: two rows per incidence (its last row is the next one's first)
    assert st.loop_alive.tolist() == [8]


def test_initial_queue_and_bounds():
    st = SimplifyState(square_sew())
    heap = initial_queue(st)
    # one removal per middle point, no collapse yet (no chain is a single segment)
    assert sorted(e[1] for e in heap) == [0] * 4
    bounds = {int(st.slot_point[e[2]]): e[0] for e in heap}
    mid0 = int(st.slot_point[1])
    np.testing.assert_allclose(bounds[mid0], OFF)
    assert all(b == 0.0 for p, b in bounds.items() if p != mid0)
    assert bound_remove(st, 1) >= OFF


def test_simplify_in_error_bands():
    st = SimplifyState(square_sew())
    heap = initial_queue(st)
    mid = st.slot_point[[1, 4, 7, 10]]
    # up to OFF/2: the three straight middle points go, at error 0
    assert simplify(st, heap, OFF / 2) == 3
    assert st.err[mid[1:]].tolist() == [0.0] * 3 and np.isinf(st.err[mid[0]])
    # up to 2 OFF: the bent one too; corners would cost a whole side
    assert simplify(st, heap, 2 * OFF) == 1
    np.testing.assert_allclose(st.err[mid[0]], OFF)
    assert np.isinf(st.err[:4]).all() and not st.vanished[0]
    v, w = st.slot_point[0], st.slot_point[2]
    assert collapse_cost(st, v, w) > 0.5
    # then the corners collapse, one onto another, until the patch is one point
    steps = simplify(st, heap, 10.0)
    assert steps == 3 and np.isfinite(st.err[:4]).sum() == 3
    assert st.vanished[0] and OFF < st.vanish_err[0] <= 10.0
    moved = np.nonzero(st.parent[:4] >= 0)[0]
    assert len(moved) == 3 and len(np.unique(st.rep[:4])) == 1


def test_no_collapses_when_disabled():
    st = SimplifyState(square_sew(), collapse=False)
    heap = initial_queue(st)
    assert simplify(st, heap, 10.0) == 4
    assert np.isinf(st.err[:4]).all() and not st.vanished[0]


def test_output_assembly_is_the_stage_result():
    s = square_sew()
    st = SimplifyState(s)
    steps = simplify(st, initial_queue(st), 10.0)
    out = seamgraph_groups(s, st, steps)
    # the arrays fit the schema (the root attributes are the stage's run, not checked here)
    assert [p for p in validate_data("nmcompile.seamgraph", out) if not p.startswith("@")] == []
    ref = seamgraph(s, SeamGraphOptions(max_error=10.0), 1.0)
    for g in ref:
        for d in ref[g]:
            np.testing.assert_array_equal(out[g][d], ref[g][d], err_msg=f"{g}/{d}")
    assert int(out["info"]["steps"][0]) == 7


def test_span_dist_is_seg_dist_of_the_gathered_span():
    """``span_dist`` (a step's exact cost, the span read in the kernel) is the
    largest ``seg_dist`` of the gathered points, bit for bit: random spans and
    segments, a segment of zero length, a span of one point, and NaN."""
    from nmcompile.seamgraph_kernels import seg_dist, span_dist

    rng = np.random.default_rng(3)
    pos = rng.normal(size=(200, 3)) * 10.0
    slot_point = rng.permutation(200).astype(np.int64)
    for _ in range(500):
        a = int(rng.integers(0, 190))
        b = a + int(rng.integers(0, 10))
        A, B = pos[rng.integers(0, 200)], pos[rng.integers(0, 200)]
        if rng.random() < 0.1:
            B = A.copy()
        want = seg_dist(np.ascontiguousarray(pos[slot_point[a:b + 1]]), A, B).max()
        assert np.float64(span_dist(pos, slot_point, a, b, A, B)).view(np.uint64) == want.view(np.uint64)
    bad = pos.copy()
    bad[slot_point[5]] = np.nan
    assert np.isnan(span_dist(bad, slot_point, 3, 7, pos[0], pos[1]))


def test_loop_points_counts_what_numpy_counts():
    """``loop_points`` (a loop's distinct 3D points after a step, compiled) against
    np.unique of the same rows: random loops, dead slots, a removed slot, a moved vertex."""
    from nmcompile.seamgraph_kernels import loop_points

    rng = np.random.default_rng(4)
    for _ in range(300):
        R = int(rng.integers(1, 40))
        loop_rows = rng.permutation(R).astype(np.int64)
        roff = np.array([0, R // 2, R], np.int64)
        row_slot = rng.integers(0, 30, R).astype(np.int64)
        row_point = rng.integers(0, 12, R).astype(np.int64)
        rep = rng.integers(0, 12, 12).astype(np.int64)
        alive = rng.random(30) < 0.8
        gone = int(rng.integers(-1, 30))
        mv, mw = (int(rng.integers(0, 12)), int(rng.integers(0, 12))) if rng.random() < 0.5 else (-1, -1)
        for lp in (0, 1):
            rows = loop_rows[roff[lp]:roff[lp + 1]]
            rows = rows[alive[row_slot[rows]] & (row_slot[rows] != gone)]
            r = rep[row_point[rows]]
            want = len(np.unique(np.where(r == mv, mw, r)))
            assert loop_points(roff, loop_rows, lp, alive, row_slot, row_point, rep, gone, mv, mw) == want
