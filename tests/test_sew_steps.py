"""The sew stage's steps on tiny hand-made polylines (a few points each).

A T-junction (one long free edge whose partners meet inside it), vertex
clustering, piece matching, orientation of a matched side, loop order, and
the whole ``sew`` on the same configuration.
"""

from __future__ import annotations

import numpy as np
import pytest

from nmcompile.sew import (Graph, Piece, SewOptions, Splits, cad_chains, cluster_vertices, edges_to_sew,
                           loop_incidences, match_pieces, sew, sewing_tolerance, side_on, split_pieces,
                           t_junctions)

TOL = 1e-3


def polyline_groups(edges, patches, chord=1e-4):
    """Polyline-artifact groups of hand-made edges and patches.

    ``edges``: point arrays (n, 3); each edge's ends are read vertices of
    their own (a soup), so only sewing joins them. ``patches``: one outer loop
    each, a list of ``(edge, reversed)``; a use's UV is its edge's (x, y).
    """
    pts = [np.asarray(p, float) for p in edges]
    E = len(pts)
    e_off = np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int64)
    uses = [(i, rev, p) for p, loop in enumerate(patches) for i, rev in loop]
    uv = [pts[i][:, :2] for i, _, _ in uses]
    return {
        "edges": {"points": np.concatenate(pts), "point_offsets": e_off,
                  "vertices": np.arange(2 * E, dtype=np.int32).reshape(E, 2),
                  "degenerate": np.zeros(E, np.uint8), "seam": np.zeros(E, np.uint8)},
        "vertices": {"position": np.concatenate([p[[0, -1]] for p in pts])},
        "uses": {"edge": np.array([i for i, _, _ in uses], np.int32),
                 "reversed": np.array([r for _, r, _ in uses], np.uint8),
                 "patch": np.array([p for _, _, p in uses], np.int32),
                 "loop": np.array([p for _, _, p in uses], np.int32),
                 "uv": np.concatenate(uv), "uv_offsets": np.concatenate([[0], np.cumsum([len(x) for x in uv])])},
        "loops": {"patch": np.arange(len(patches), dtype=np.int32), "outer": np.ones(len(patches), np.uint8),
                  "use_offsets": np.concatenate([[0], np.cumsum([len(x) for x in patches])]).astype(np.int64)},
        "patches": {"face_id": np.arange(len(patches), dtype=np.int32),
                    "instance": np.zeros(len(patches), np.int32), "reversed": np.zeros(len(patches), np.uint8),
                    "domain": np.tile([0.0, 1.0, 0.0, 1.0], (len(patches), 1)),
                    "loop_offsets": np.arange(len(patches) + 1, dtype=np.int64)},
        "info": {"chord_tol_mm": np.array([chord])},
    }


# A T-junction: patch 0's edge runs from x=0 to x=2 in one segment; patch 1's
# edge covers [0, 1], patch 2's [1, 2] drawn backwards. Their shared end
# (within TOL/2 of the long edge, not on it) must split the long edge there.
T_EDGES = [[(0, 0, 0), (2, 0, 0)],
           [(0, 0, 0), (0.5, 0, 0), (1, 2e-4, 0)],
           [(2, 0, 0), (1, 2e-4, 0)]]
T_PATCHES = [[(0, 0)], [(1, 0)], [(2, 0)]]


def t_setup():
    g = polyline_groups(T_EDGES, T_PATCHES)
    e = g["edges"]
    free = np.ones(3, bool)
    cl = cluster_vertices(g["vertices"]["position"], e["vertices"], free, free, TOL)
    return g, e, cl


def test_cluster_vertices_joins_close_ends_at_their_mean():
    g, e, cl = t_setup()
    # read vertices: 0,1 (long edge), 2,3 (first half), 4,5 (second half)
    assert len(cl.gpos) == 3
    assert cl.vgid[0] == cl.vgid[2] and cl.vgid[3] == cl.vgid[5] and cl.vgid[1] == cl.vgid[4]
    assert len({int(cl.vgid[0]), int(cl.vgid[1]), int(cl.vgid[3])}) == 3
    np.testing.assert_allclose(cl.gpos[cl.vgid[3]], (1, 2e-4, 0))
    assert cl.max_gap == 0.0  # the joined ends coincide exactly


def test_cluster_vertices_moves_only_free_ends():
    vpos = np.array([(0, 0, 0), (1, 0, 0), (1 + 4e-4, 0, 0), (2, 0, 0), (1 + 2e-4, 0, 0), (5, 0, 0)], float)
    ev = np.array([[0, 1], [2, 3], [4, 5]])
    free = np.array([True, True, False])  # edge 2 is shared in the file: its vertex 4 stays
    cl = cluster_vertices(vpos, ev, free, np.ones(3, bool), TOL)
    assert cl.vgid[1] == cl.vgid[2] and cl.vgid[4] != cl.vgid[1]
    np.testing.assert_allclose(cl.gpos[cl.vgid[1]], (1 + 2e-4, 0, 0))
    np.testing.assert_allclose(cl.max_gap, 4e-4)


def test_t_junction_splits_the_edge_at_its_partners_vertex():
    g, e, cl = t_setup()
    s = t_junctions(e["points"], e["point_offsets"], e["vertices"], np.arange(3), cl.vgid, cl.gpos, TOL)
    # exactly one split: edge 0, segment 0, halfway, at the partners' shared vertex
    assert len(s) == 1
    assert (int(s.edge[0]), int(s.seg[0]), int(s.vertex[0])) == (0, 0, int(cl.vgid[3]))
    np.testing.assert_allclose(s.frac[0], 0.5)
    np.testing.assert_allclose(s.gap[0], 2e-4)
    pos, verts = s.of_edge(0)
    np.testing.assert_allclose(pos, [0.5])
    np.testing.assert_array_equal(verts, [cl.vgid[3]])
    assert len(s.of_edge(1)[0]) == 0


def test_t_junction_ignores_own_ends_and_far_vertices():
    # a polyline's own end never splits it, and a vertex farther than tol splits nothing
    P = np.array([(0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 5e-3, 0), (1, 1, 0)], float)
    off = np.array([0, 3, 5])
    ev = np.array([[0, 1], [2, 3]])
    vgid = np.arange(4)
    gpos = P[[0, 2, 3, 4]]
    s = t_junctions(P, off, ev, np.arange(2), vgid, gpos, TOL)
    assert len(s) == 0


def test_t_junction_one_split_per_vertex_at_a_shared_point():
    # the vertex lies on the polyline's middle point: both segments see it, one split (segment 0's end)
    P = np.array([(0, 0, 0), (1, 0, 0), (2, 0, 0), (1, 1e-4, 0), (1, 1, 0)], float)
    off = np.array([0, 3, 5])
    ev = np.array([[0, 1], [2, 3]])
    vgid = np.array([0, 1, 2, 3])
    gpos = P[[0, 2, 3, 4]]
    s = t_junctions(P, off, ev, np.arange(2), vgid, gpos, TOL)
    assert len(s) == 1 and (int(s.edge[0]), int(s.vertex[0])) == (0, 2)
    np.testing.assert_allclose(s.seg[0] + s.frac[0], 1.0)


def test_split_pieces_interpolate_points_and_uv_at_the_split():
    g, e, cl = t_setup()
    u = g["uses"]
    s = t_junctions(e["points"], e["point_offsets"], e["vertices"], np.arange(3), cl.vgid, cl.gpos, TOL)
    edge_uses = [[0], [1], [2]]
    pieces = split_pieces(e["points"], e["point_offsets"], e["vertices"], np.arange(3), edge_uses,
                          u["uv"], u["uv_offsets"], cl.vgid, s)
    assert [pc.edge for pc in pieces] == [0, 0, 1, 2]
    a, b = pieces[0], pieces[1]
    np.testing.assert_allclose(a.X, [(0, 0, 0), (1, 0, 0)])
    np.testing.assert_allclose(b.X, [(1, 0, 0), (2, 0, 0)])
    np.testing.assert_allclose(a.uvs[0], [(0, 0), (1, 0)])
    np.testing.assert_allclose(b.uvs[0], [(1, 0), (2, 0)])
    v = int(cl.vgid[3])
    assert (a.g0, a.g1, b.g0, b.g1) == (int(cl.vgid[0]), v, v, int(cl.vgid[1]))
    # the unsplit pieces keep their points
    np.testing.assert_allclose(pieces[2].X, T_EDGES[1])


def _piece(X, g0, g1, uses=(0,)):
    X = np.asarray(X, float)
    return Piece(0, X, g0, g1, [X[:, :2].copy() for _ in uses], list(uses))


def test_match_pieces_within_tolerance_only():
    straight = _piece([(0, 0, 0), (1, 0, 0)], 0, 1)
    close = _piece([(1, 0, 0), (0.5, 5e-4, 0), (0, 0, 0)], 1, 0)  # other way round, 5e-4 off
    bulge = _piece([(0, 0, 0), (0.5, 0.1, 0), (1, 0, 0)], 0, 1)  # same ends, far away
    other = _piece([(0, 0, 0), (1, 0, 0)], 0, 2)  # same place, other end vertex
    root = match_pieces([straight, close, bulge, other], TOL)
    assert root.tolist() == [0, 0, 2, 3]
    assert match_pieces([], TOL).tolist() == []


def test_side_on_reversed_piece():
    R = _piece([(0, 0, 0), (0.5, 0, 0), (1, 0, 0)], 0, 1)
    pc = _piece([(1, 0, 0), (0, 1e-4, 0)], 1, 0)
    uvs, same, gap = side_on(R, pc)
    assert not same
    # UV of pc's use at R's three points: pc's uv runs (1, 0) -> (0, 1e-4), read backwards
    np.testing.assert_allclose(uvs[0], [(0, 1e-4), (0.5, 5e-5), (1, 0)])
    np.testing.assert_allclose(gap, 1e-4)


def test_edges_to_sew_by_mode():
    uses = np.array([1, 2, 1, 0])
    degen = np.array([False, False, True, False])
    seam = np.array([0, 0, 0, 0])
    assert edges_to_sew("auto", uses, degen, seam).tolist() == [True, False, False, False]
    assert edges_to_sew("geometric", uses, degen, seam).tolist() == [True, True, False, False]
    assert edges_to_sew("topology", uses, degen, seam).tolist() == [False] * 4


def test_cad_chain_shares_the_polyline_and_loop_order():
    # one edge used by two patches: one chain, two incidences with the polyline's own points
    g = polyline_groups([[(0, 0, 0), (1, 0, 0), (2, 0, 0)]], [[(0, 0)], [(0, 1)]])
    e, u = g["edges"], g["uses"]
    cl = cluster_vertices(g["vertices"]["position"], e["vertices"], np.zeros(1, bool), np.ones(1, bool), TOL)
    graph = Graph(len(cl.gpos))
    use_incs = cad_chains(graph, e, u, np.zeros(1, bool), np.array([2]), [[0, 1]], cl.vgid)
    assert use_incs == [[0], [1]] and len(graph.point) == 1
    assert graph.point[0].tolist() == [0, 2, 1]  # ends are graph vertices, the interior point after them
    assert [x[3] for x in graph.inc] == [0, 1]
    # a reversed use runs through its incidences backwards
    assert loop_incidences(np.array([0, 2]), np.array([0, 1]), [[3, 4], [5, 6]]) == [[3, 4, 6, 5]]


def test_sew_t_junction_end_to_end():
    g = polyline_groups(T_EDGES, T_PATCHES)
    out, rep = sew(g, SewOptions(sew_tol=TOL), 2.0)
    assert rep["t_junction_splits"] == 1 and rep["sewn_geometrically"] == 3
    assert (rep["seam_edges"], rep["manifold_edges"], rep["free_edges"], rep["graph_vertices"]) == (2, 2, 0, 3)
    np.testing.assert_allclose(rep["max_gap_closed_mm"], 2e-4)
    ch, inc, lp = out["chains"], out["incidences"], out["loops"]
    assert ch["incidences"].tolist() == [2, 2]
    # the long edge's loop runs through both chains, forwards
    ii = lp["incidence"][lp["incidence_offsets"][0]:lp["incidence_offsets"][1]]
    assert inc["chain"][ii].tolist() == [0, 1] and inc["reversed"][ii].tolist() == [0, 0]
    # patch 2's edge was drawn the other way: its incidence is reversed, its UV at the chain's points
    j = np.nonzero(inc["patch"] == 2)[0]
    assert inc["reversed"][j].tolist() == [1]
    uv = inc["uv"][inc["uv_offsets"][j[0]]:inc["uv_offsets"][j[0] + 1]]
    np.testing.assert_allclose(uv, [(1, 2e-4), (2, 0)])


@pytest.mark.parametrize("mode", ["topology", "geometric"])
def test_sew_modes_on_the_t_junction(mode):
    out, rep = sew(polyline_groups(T_EDGES, T_PATCHES), SewOptions(sew_tol=TOL, mode=mode), 2.0)
    if mode == "topology":
        assert rep["free_edges"] == 3 and rep["t_junction_splits"] == 0 and rep["graph_vertices"] == 6
    else:
        assert rep["manifold_edges"] == 2 and rep["t_junction_splits"] == 1


def test_splits_empty():
    s = Splits(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
    assert len(s) == 0 and len(s.of_edge(0)[0]) == 0


# ---------------------------------------------------------------- what OCCT does and we did not


def test_cluster_vertices_by_the_curve_ends():
    # two soup edges whose curves meet at x=1, but edge 0's vertex sits 5 tol off its curve's end
    # (a file's vertex is only within its own tolerance of the curve): the ends decide
    vpos = np.array([(0, 0, 0), (1 + 5 * TOL, 0, 0), (1, 0, 0), (2, 0, 0)], float)
    ev = np.array([[0, 1], [2, 3]])
    ends = np.array([[(0, 0, 0), (1, 0, 0)], [(1, 0, 0), (2, 0, 0)]], float)
    free = np.ones(2, bool)
    assert cluster_vertices(vpos, ev, free, free, TOL).vgid[1] != cluster_vertices(vpos, ev, free, free, TOL).vgid[2]
    cl = cluster_vertices(vpos, ev, free, free, TOL, ends)
    assert cl.vgid[1] == cl.vgid[2] and len(cl.gpos) == 3


def test_t_junction_on_a_coarse_polyline_of_a_curved_edge():
    # the partner's vertex lies on the exact arc (radius 1) at 45 deg; the arc's polyline has one
    # chord from 0 to 90 deg, 0.29 away from it there: within tol + the polyline's bound, not tol
    r2 = np.sqrt(0.5)
    P = np.array([(1, 0, 0), (0, 1, 0), (r2, r2, 0), (2, 2, 0)], float)
    off, ev = np.array([0, 2, 4]), np.array([[0, 1], [2, 3]])
    vgid, gpos = np.arange(4), P.copy()
    bound = np.array([1 - r2, 0.0])  # the chord's sag
    assert len(t_junctions(P, off, ev, np.arange(2), vgid, gpos, TOL)) == 0
    s = t_junctions(P, off, ev, np.arange(2), vgid, gpos, TOL, bound)
    assert len(s) == 1 and (int(s.edge[0]), int(s.vertex[0])) == (0, 2)
    np.testing.assert_allclose(s.frac[0], 0.5)


def test_t_junction_never_cuts_a_sliver_at_a_polyline_end():
    # a vertex 1.5 tol beyond the end of a polyline (not clustered with it) projects onto that end
    P = np.array([(0, 0, 0), (1, 0, 0), (1 + 1.5 * TOL, 0, 0), (2, 1, 0)], float)
    off, ev = np.array([0, 2, 4]), np.array([[0, 1], [2, 3]])
    s = t_junctions(P, off, ev, np.arange(2), np.arange(4), P.copy(), TOL, np.array([2 * TOL, 0.0]))
    assert len(s) == 0


def test_match_pieces_pairs_the_closest_first():
    # a thin strip: two coincident pairs of sides, the pairs 0.6 tol apart, all on the same two ends.
    # Every piece is within tol of every other: one union made one 4-sided non-manifold seam; OCCT
    # (and now ours) sews the coincident pairs.
    a = _piece([(0, 0, 0), (0.5, 0, 0), (1, 0, 0)], 0, 1)
    b = _piece([(1, 0, 0), (0.5, 0, 0), (0, 0, 0)], 1, 0)
    c = _piece([(0, 0, 0), (0.5, 0.6 * TOL, 0), (1, 0, 0)], 0, 1)
    d = _piece([(1, 0, 0), (0.5, 0.6 * TOL, 0), (0, 0, 0)], 1, 0)
    assert match_pieces([a, c, b, d], TOL).tolist() == [0, 1, 0, 1]
    # three sides on one curve (a real non-manifold edge) stay one seam
    assert match_pieces([a, b, _piece(a.X, 0, 1)], TOL).tolist() == [0, 0, 0]
    # the per-edge polyline bounds widen the test (pieces of edges 0 and 1 here)
    far = Piece(1, np.array([(0, 0, 0), (0.5, 3 * TOL, 0), (1, 0, 0)]), 0, 1, [np.zeros((3, 2))], [1])
    assert match_pieces([a, far], TOL).tolist() == [0, 1]
    assert match_pieces([a, far], TOL, np.array([0.0, 2.5 * TOL])).tolist() == [0, 0]


def test_sewing_tolerance_auto():
    # an explicit value is the value
    assert sewing_tolerance("1e-5x", 1000.0, 0.5, [1.0]) == (pytest.approx(0.01), "option")
    assert sewing_tolerance("0.02", 1000.0, 0.5, [1.0]) == (0.02, "option")
    # auto: the largest of 1e-5x, the file's tolerance, the vertices' tolerances (90th percentile) ...
    tol, why = sewing_tolerance("auto", 1000.0, 0.0, [])
    assert tol == pytest.approx(0.01) and why.startswith("auto: 1e-05x")
    tol, why = sewing_tolerance("auto", 1000.0, 0.05, np.full(10, 1e-6))
    assert tol == 0.05 and "declared" in why
    tol, why = sewing_tolerance("AUTO", 1000.0, 0.05, np.r_[np.full(95, 0.2), np.zeros(5)])
    assert tol == pytest.approx(0.2) and "vertex" in why
    # ... and at most 1e-3x
    tol, why = sewing_tolerance("auto", 1000.0, 7.0, [])
    assert tol == pytest.approx(1.0) and "capped" in why


def test_sew_options_auto():
    assert SewOptions().sew_tol == "auto"
    SewOptions().validate()
    SewOptions(sew_tol=" Auto ").validate()
    assert SewOptions(sew_tol=0.01).sew_tol == "0.01" and SewOptions.coerce("sew_tol", "1e-5x") == "1e-5x"
    from nmcompile.errors import OptionsError

    with pytest.raises(OptionsError, match="^sew: sew_tol"):
        SewOptions(sew_tol="automatic").validate()
    with pytest.raises(OptionsError, match="^sew: mode"):
        SewOptions(mode="magic").validate()
    # the report says where the tolerance came from
    out, rep = sew(polyline_groups(T_EDGES, T_PATCHES), SewOptions(), 2.0, model_tolerance_mm=TOL)
    assert rep["sew_tol_mm"] == TOL and rep["sew_tol_source"] == "auto: the file's declared tolerance"
    assert rep["t_junction_splits"] == 1 and rep["manifold_edges"] == 2



# --------------------------------------------------------------------------
# orientation (step 4) on hand-made seam graphs


def seam_graph(patch_reversed, chains):
    """Sew groups of patches joined by chains: each chain a list of (patch, incidence reversed)."""
    inc = [(c, p, r) for c, sides in enumerate(chains) for p, r in sides]
    n = len(chains)
    return {"patches": {"face_id": np.arange(len(patch_reversed), dtype=np.int32),
                        "reversed": np.asarray(patch_reversed, np.uint8)},
            "chains": {"degenerate": np.zeros(n, np.uint8), "point": np.zeros(2 * n, np.int64),
                       "point_offsets": 2 * np.arange(n + 1)},
            "incidences": {"chain": np.array([c for c, _, _ in inc], np.int32),
                           "patch": np.array([p for _, p, _ in inc], np.int32),
                           "reversed": np.array([r for _, _, r in inc], np.uint8),
                           "uv_offsets": 2 * np.arange(len(inc) + 1)}}


def test_orientation_sign_rule_and_majority():
    from nmcompile.sew import orient_patches, orientation_violations

    # opposite directions on one seam: consistent; a reversed patch sees its loop the other way
    assert orientation_violations(seam_graph([0, 0], [[(0, 0), (1, 1)]])) == 0
    assert orientation_violations(seam_graph([0, 1], [[(0, 0), (1, 0)]])) == 0
    g = seam_graph([0, 0], [[(0, 0), (1, 0)], [(0, 1)], [(1, 1)]])
    assert orientation_violations(g) == 1
    o = orient_patches(g)
    assert o.flip.tolist() == [False, True]  # a tie keeps the lowest patch
    assert orientation_violations(g, g["patches"]["reversed"] ^ o.flip) == 0
    assert o.two_sided.all() and not o.ambiguous.any()  # free seams: open
    # a strip 0-1-2 where 1 disagrees with both: only 1 turns
    o = orient_patches(seam_graph([0, 0, 0], [[(0, 0), (1, 0)], [(1, 1), (2, 1)]]))
    assert o.flip.tolist() == [False, True, False]


def test_orientation_ambiguous_and_trusted():
    from nmcompile.sew import orient_patches

    # a ring of three patches whose seams ask for an odd number of flips (a Moebius band)
    ring = [[(0, 0), (1, 0)], [(1, 1), (2, 0)], [(2, 1), (0, 0)]]
    o = orient_patches(seam_graph([0, 0, 0], ring))
    assert o.ambiguous.any() and o.two_sided[o.ambiguous].all()
    # three sheets on one seam: ambiguous
    o = orient_patches(seam_graph([0, 0, 0], [[(0, 0), (1, 1), (2, 0)]]))
    assert o.ambiguous.all() and not o.flip.any()
    # a closed, consistent shell of the file's own adjacency is trusted (no surfaces needed)
    tet = [[(0, 0), (1, 1)], [(0, 0), (2, 1)], [(0, 0), (3, 1)], [(1, 0), (2, 1)], [(1, 0), (3, 1)],
           [(2, 0), (3, 1)]]
    o = orient_patches(seam_graph([0, 0, 0, 0], tet), sewn=np.zeros(6, bool))
    assert not o.flip.any() and o.closed.all() and not o.two_sided.any() and np.isnan(o.volume).all()
