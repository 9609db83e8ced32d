"""The read stage's measured tolerances and box against the per-use loops they replace.

``cad_tolerance.honest_tolerances`` and ``scale.trimmed_bbox`` sample every
edge use at once (``tolerance_kernels``) and measure a use whose deviation is
provably affine at its two ends only. The reference implementations below
are the loops they replaced (one use at a time through ``nurbs``): on real
models and on real models edited so that the shortcut's assumptions are
tested (a straight edge off its pcurve, a twisted plane, a rational line),
the values must agree to rounding.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from conftest import SHARED_MODELS, sweep
from nmcompile import cad_tolerance
from nmcompile.cad_tolerance import honest_tolerances
from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points, surface_points, surface_points_grid
from nmcompile.scale import _grid, _inside_loops, trimmed_bbox

MODELS = ["filleted_part.step", "wheel_rim.step"] + [
    m for m in ("race_car_nose_ansys.stp", "laptop_case_framework.stp") if (SHARED_MODELS / m).exists()]


# --------------------------------------------------------------------------
# the reference implementations: the per-use loops as they were


def reference_honest_tolerances(groups: dict, samples: int = 513, margin: float = 1.25) -> None:
    m = ReadModel(groups)
    e, v = groups["edges"], groups["vertices"]
    edge_dev = np.zeros(m.n_edges)
    vert_dev = np.zeros(len(v["position"]))
    vpos, evert = v["position"], e["vertices"]
    x = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, samples))
    per_span = np.linspace(0.0, 1.0, 17)[1:-1]
    curves = {}
    for i in range(m.n_patches):
        s = m.surface(i)
        uses = [k for loop in m.loops_of(i) for k in m.uses_of(loop)]
        if not uses:
            continue
        ts, uvs = [], []
        for k in uses:
            ed = int(m.use_edge[k])
            if ed not in curves:
                curves[ed] = None if m.edge_degenerate[ed] else m.edge_curve(ed)
            a, b = m.use_range[k]
            pc = m.pcurve(k)
            knots = pc.knots if curves[ed] is None else np.concatenate([pc.knots, curves[ed].knots])
            kn = np.unique(np.clip(knots, min(a, b), max(a, b)))
            inner = (kn[:-1, None] + np.diff(kn)[:, None] * per_span).ravel()
            t = np.concatenate([a + (b - a) * x, inner])
            ts.append(t)
            uvs.append(curve_points(pc, t))
        uv = np.concatenate(uvs)
        p_all = surface_points(s, uv[:, 0], uv[:, 1])
        off = np.cumsum([0] + [len(t) for t in ts])
        for j, k in enumerate(uses):
            ed = int(m.use_edge[k])
            c = curves[ed]
            p = p_all[off[j]:off[j + 1]]
            q = np.broadcast_to(vpos[evert[ed, 0]], p.shape) if c is None else curve_points(c, ts[j])
            edge_dev[ed] = max(edge_dev[ed], float(np.linalg.norm(p - q, axis=1).max()))
            v0, v1 = evert[ed]
            for vi, a_, b_ in ((v0, p[0], q[0]), (v1, p[samples - 1], q[samples - 1])):
                vert_dev[vi] = max(vert_dev[vi], float(np.linalg.norm(a_ - vpos[vi])), float(np.linalg.norm(b_ - vpos[vi])))
    e["declared_tolerance"] = e["tolerance"].copy()
    v["declared_tolerance"] = v["tolerance"].copy()
    e["tolerance"] = np.maximum(e["tolerance"], margin * edge_dev)
    v["tolerance"] = np.maximum(v["tolerance"], margin * vert_dev)


def reference_trimmed_bbox(groups: dict, per_span: int = 4, min_grid: int = 17, max_grid: int = 129) -> list:
    m = ReadModel(groups)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    x = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, 33))
    span_pts = np.linspace(0.0, 1.0, 9)[1:-1]
    for i in range(m.n_patches):
        s = m.surface(i)
        umin, umax, vmin, vmax = (float(c) for c in m.domain(i))
        loops = []
        for loop in m.loops_of(i):
            uvs = []
            for k in m.uses_of(loop):
                a, b = m.use_range[k]
                pc = m.pcurve(k)
                ed = int(m.use_edge[k])
                knots = pc.knots if m.edge_degenerate[ed] else np.concatenate([pc.knots, m.edge_curve(ed).knots])
                kn = np.unique(np.clip(knots, min(a, b), max(a, b)))
                inner = (kn[:-1, None] + np.diff(kn)[:, None] * span_pts).ravel()
                t = np.sort(np.concatenate([a + (b - a) * x, inner]))
                uvs.append(curve_points(pc, t[::-1] if m.use_reversed[k] else t))
            if uvs:
                loops.append(np.concatenate(uvs))
        pts = [surface_points(s, *np.concatenate(loops).T)] if loops else []
        if loops and s.Pw.shape[:2] == (2, 2) and not s.rational:
            lo, hi = np.minimum(lo, pts[0].min(0)), np.maximum(hi, pts[0].max(0))
            continue
        gu = _grid(s.knots_u, umin, umax, per_span, min_grid, max_grid)
        gv = _grid(s.knots_v, vmin, vmax, per_span, min_grid, max_grid)
        inside = _inside_loops(loops, gu, gv) if loops else np.ones((len(gu), len(gv)), bool)
        if inside.any():
            pts.append(surface_points_grid(s, gu, gv)[inside])
        for p in pts:
            if len(p):
                lo, hi = np.minimum(lo, p.min(0)), np.maximum(hi, p.max(0))
    if not np.all(np.isfinite(lo)):
        return [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    return [[round(float(c), 9) for c in lo], [round(float(c), 9) for c in hi]]


# --------------------------------------------------------------------------
# helpers


def _unmeasured(groups: dict, zero: bool = False) -> dict:
    """A copy of a read result's groups as they were before honest_tolerances
    (the declared tolerances back; with ``zero`` all tolerances 0, so that
    the recorded ones are the measured deviations themselves)."""
    g = copy.deepcopy(groups)
    for name in ("edges", "vertices"):
        grp = g[name]
        grp["tolerance"] = np.zeros_like(grp["tolerance"]) if zero else grp.pop("declared_tolerance")
        grp.pop("declared_tolerance", None)
    return g


def _measure(groups: dict, fn) -> tuple[np.ndarray, np.ndarray]:
    g = copy.deepcopy(groups)
    fn(g)
    return g["edges"]["tolerance"], g["vertices"]["tolerance"]


def _assert_same(new, ref, atol: float = 0.0) -> None:
    for a, b in zip(new, ref):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=atol)


def _linear(groups: dict) -> np.ndarray:
    """The uses that honest_tolerances measures at their ends only."""
    from nmcompile.tolerance_kernels import patch_uses
    m = ReadModel(groups)
    uses, loop_off, patch_loop_off = patch_uses(groups)
    patch_off = loop_off[patch_loop_off]
    surfaces = {i: m.surface(i) for i in range(m.n_patches) if patch_off[i + 1] > patch_off[i]}
    patch = np.repeat(np.arange(m.n_patches), np.diff(patch_off))
    return uses[cad_tolerance._linear_uses(groups, uses, patch, surfaces)]


# --------------------------------------------------------------------------
# real models


@pytest.mark.parametrize("name", sweep(MODELS))
def test_tolerances_equal_the_reference(read_model, name):
    res = read_model(name)
    g = _unmeasured(res.groups)
    new, ref = _measure(g, honest_tolerances), _measure(g, reference_honest_tolerances)
    # the recorded values: the same numbers
    _assert_same(new, ref)
    assert all(np.array_equal(a, b) for a, b in zip(new, (res.groups["edges"]["tolerance"],
                                                         res.groups["vertices"]["tolerance"])))
    # the bare deviations: the same to rounding (a use measured at its ends
    # misses only the rounding noise of its interior samples, ~1e-13 mm)
    g0 = _unmeasured(res.groups, zero=True)
    _assert_same(_measure(g0, honest_tolerances), _measure(g0, reference_honest_tolerances), atol=1e-11)


@pytest.mark.parametrize("name", MODELS[:2])
def test_deviations_bitwise_without_the_shortcut(read_model, name, monkeypatch):
    """Sampled like the reference, every use gives the very same bytes."""
    g0 = _unmeasured(read_model(name).groups, zero=True)
    ref = _measure(g0, reference_honest_tolerances)
    monkeypatch.setattr(cad_tolerance, "_linear_uses", lambda g, uses, patch, s: np.zeros(len(uses), bool))
    new = _measure(g0, honest_tolerances)
    assert all(np.array_equal(a, b) for a, b in zip(new, ref))


@pytest.mark.parametrize("name", sweep(MODELS))
def test_trimmed_bbox_equals_the_reference(read_model, name):
    res = read_model(name)
    assert trimmed_bbox(res.groups) == reference_trimmed_bbox(res.groups) == res.attrs["bbox_mm"]


# --------------------------------------------------------------------------
# the shortcut's assumptions, on edited real models


def _edit(groups: dict) -> dict:
    return _unmeasured(groups, zero=True)


def _edge_poles(g: dict, ed: int) -> np.ndarray:
    e = g["edges"]
    return e["poles"][e["poles_offsets"][ed]:e["poles_offsets"][ed + 1]]


def test_straight_edges_off_their_pcurves(read_model):
    """Straight edges moved off their pcurves, one end more than the other,
    and reversed: still linear deviations, found at the ends."""
    g = _edit(read_model("filleted_part.step").groups)
    lin = _linear(g)
    assert len(lin) > 20
    edges = np.unique(g["uses"]["edge"][lin])
    rng = np.random.default_rng(7)
    for n, ed in enumerate(edges):
        P = _edge_poles(g, ed)
        if n % 3 == 0:
            P[:] = P[::-1].copy()  # the other direction: far from the pcurve but the mid-point
        P[:, :3] += rng.normal(scale=0.05, size=(2, 3))
    assert set(_linear(g)) == set(lin)
    new, ref = _measure(g, honest_tolerances), _measure(g, reference_honest_tolerances)
    assert new[0][edges].min() > 1e-3
    _assert_same(new, ref, atol=1e-11)


def test_twist_on_a_plane_is_sampled(read_model):
    """A plane twisted so that a skew straight use keeps its ends on the
    3D line but bulges off it in between (a bilinear patch is straight only
    along its parameter lines): measured in between, like the reference."""
    g = _edit(read_model("filleted_part.step").groups)
    m = ReadModel(g)
    from nmcompile.tolerance_kernels import patch_uses
    uses, loop_off, patch_loop_off = patch_uses(g)
    patch_of = np.repeat(np.arange(m.n_patches), np.diff(loop_off[patch_loop_off]))
    lin = set(_linear(g))
    twisted = []
    for j, k in enumerate(uses):
        i = int(patch_of[j])
        s = m.surface(i)
        if k not in lin or s.shape != (2, 2) or i in {t[0] for t in twisted}:
            continue
        u0, u1, v0, v1 = s.domain
        uv = curve_points(m.pcurve(k), m.use_range[k])
        uh, vh = (uv[:, 0] - u0) / (u1 - u0), (uv[:, 1] - v0) / (v1 - v0)
        if abs(uh[0] - uh[1]) < 0.2 or abs(vh[0] - vh[1]) < 0.2:
            continue  # along (nearly) a parameter line
        # g(u, v) = u v - c0 - c1 u: bilinear, zero at both ends of the use
        q = uh * vh
        c1 = (q[0] - q[1]) / (uh[0] - uh[1])
        c0 = q[0] - c1 * uh[0]
        P = g["patches"]
        poles = P["poles"][P["poles_offsets"][i]:P["poles_offsets"][i + 1]].reshape(2, 2, 4)
        n = np.cross(poles[1, 0, :3] - poles[0, 0, :3], poles[0, 1, :3] - poles[0, 0, :3])
        n /= np.linalg.norm(n)
        for iu in (0, 1):
            for iv in (0, 1):
                poles[iu, iv, :3] += 2.0 * n * (iu * iv - c0 - c1 * iu)
        twisted.append((i, int(m.use_edge[k]), abs((uh[0] - uh[1]) * (vh[0] - vh[1])) / 2, k))
    assert twisted
    assert not {t[3] for t in twisted} & set(_linear(g))  # no longer flat: sampled
    new, ref = _measure(g, honest_tolerances), _measure(g, reference_honest_tolerances)
    for _, ed, bulge, _ in twisted:
        assert ref[0][ed] > 0.5 * 1.25 * bulge  # the mid-point is off the line (0 mm at the ends)
    _assert_same(new, ref, atol=1e-11)


def test_rational_line_is_sampled(read_model):
    """A straight edge made rational (the same points, weight 3 at one end:
    a line not linear in its parameter) runs off its pcurve in between."""
    g = _edit(read_model("filleted_part.step").groups)
    lin = _linear(g)
    edges = np.unique(g["uses"]["edge"][lin])[::2]
    for ed in edges:
        _edge_poles(g, ed)[1] *= 3.0
    assert not set(_linear(g)) & set(np.nonzero(np.isin(g["uses"]["edge"], edges))[0])
    new, ref = _measure(g, honest_tolerances), _measure(g, reference_honest_tolerances)
    assert ref[0][edges].min() > 1e-3
    _assert_same(new, ref, atol=1e-11)
