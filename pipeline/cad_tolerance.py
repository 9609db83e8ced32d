"""Edge and vertex tolerances measured from the converted geometry.

STEP / IGES files declare tolerances their own pcurves do not keep;
``honest_tolerances`` raises each edge's and vertex's tolerance in the read
stage's groups to the deviation the arrays actually have, keeping the file's
values as ``declared_tolerance``.

Separate because it measures the stage's output arrays with nmcompile's own
evaluator (``nurbs``, ``model.ReadModel``), not OCCT: it imports no OCP and
needs none of the conversion code.

Contributor notes: the uses of many patches are sampled in one pass
(``tolerance_kernels``: parameters and pcurve / 3D curve points from the
CSR arrays), each patch's surface once at all its uses' samples; passes of
about 512 uses keep the samples' memory at a few tens of MB (all uses at
once: a 150 MB peak on the car body, as fast). The per-use loop with its
~20 small numpy calls took 6.7 s of the laptop case's 16.3 s read, this 1 s. The
values are those of that loop (tests/test_read_tolerances.py keeps it as
the reference), to rounding: a use whose deviation is provably linear in
its parameter (``_linear_uses``) is measured at its two ends only.
"""

from __future__ import annotations

import logging

import numpy as np

from .model import ReadModel
from .nurbs import surface_points
from .tolerance_kernels import patch_uses, segment_max_distance, use_samples

__all__ = ["honest_tolerances"]

log = logging.getLogger("nmcompile.read")


def honest_tolerances(groups: dict, samples: int = 513, margin: float = 1.25, chunk_uses: int = 512) -> None:
    """Raise edge and vertex tolerances to the deviations the geometry has.

    Files declare tolerances their own pcurves do not keep (measured: up to
    316x on repatch_hpdc, 3,500x on nist_ctc_02, also per OCCT's own
    projection). Downstream stages sew and bound errors with these
    tolerances, so each edge's tolerance becomes at least `margin` times the
    largest same-parameter distance |S(pcurve(t)) - C(t)| over `samples`
    parameters of every use, spaced densest at the ends where the deviations
    spike (same-parameter distance bounds the distance to the curve as a
    set), and each vertex's at least the distance to the
    curve and pcurve ends that meet there. The file's values are kept as
    `declared_tolerance`. The uses are sampled whole patches at a time, about
    `chunk_uses` uses per pass: all at once, the samples of the car body's
    uses were a 150 MB peak on top of the read's 470 MB.
    """
    m = ReadModel(groups)
    e, v = groups["edges"], groups["vertices"]
    edge_dev = np.zeros(m.n_edges)
    vert_dev = np.zeros(len(v["position"]))
    vpos, evert = np.asarray(v["position"], np.float64), np.asarray(e["vertices"])
    x = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, samples))
    per_span = np.linspace(0.0, 1.0, 17)[1:-1]
    uses, loop_off, patch_loop_off = patch_uses(groups)
    patch_off = loop_off[patch_loop_off]  # patch i's uses: uses[patch_off[i]:patch_off[i+1]]
    if len(uses):
        surfaces = {i: m.surface(i) for i in range(m.n_patches) if patch_off[i + 1] > patch_off[i]}
        patch = np.repeat(np.arange(m.n_patches), np.diff(patch_off))
        short = _linear_uses(groups, uses, patch, surfaces)
        use_edge = np.asarray(m.use_edge)[uses].astype(np.int64)
        for pa, pb in _patch_chunks(patch_off, chunk_uses):
            ua, ub = patch_off[pa], patch_off[pb]
            # Dense knot vectors make the deviation oscillate span by span:
            # sample every span of both curves, not only a uniform set.
            _, off, uv, q = use_samples(groups, uses[ua:ub], x, per_span, short=short[ua:ub], edge_points=True)
            p = np.empty((len(uv), 3))
            for i in range(pa, pb):
                if i in surfaces:
                    a, b = off[patch_off[i] - ua], off[patch_off[i + 1] - ua]
                    p[a:b] = surface_points(surfaces[i], uv[a:b, 0], uv[a:b, 1])
            ed = use_edge[ua:ub]
            v0, v1 = evert[ed, 0], evert[ed, 1]
            # a degenerate edge's "curve" is its vertex
            degen = np.ascontiguousarray(m.edge_degenerate[ed])
            at = np.ascontiguousarray(vpos[v0])
            use_dev = segment_max_distance(p, q, off, at, degen)
            # an edge keeps the largest of its uses' deviations that is not NaN
            np.fmax.at(edge_dev, ed, use_dev)
            # the first `samples` entries of a use run from range[0] to range[1]
            first = off[:-1]
            last = first + np.where(short[ua:ub], min(samples, 2), samples) - 1
            for vi, i in ((v0, first), (v1, last)):
                qi = np.where(degen[:, None], at, q[i])
                np.fmax.at(vert_dev, vi, np.linalg.norm(p[i] - vpos[vi], axis=1))
                np.fmax.at(vert_dev, vi, np.linalg.norm(qi - vpos[vi], axis=1))
    e["declared_tolerance"] = e["tolerance"].copy()
    v["declared_tolerance"] = v["tolerance"].copy()
    e["tolerance"] = np.maximum(e["tolerance"], margin * edge_dev)
    v["tolerance"] = np.maximum(v["tolerance"], margin * vert_dev)
    raised = int(np.sum(e["tolerance"] > e["declared_tolerance"]))
    if raised:
        log.debug("%d of %d edges: tolerance raised to the measured pcurve deviation (max %.3g mm)",
                 raised, m.n_edges, float(e["tolerance"].max()))


def _patch_chunks(patch_off: np.ndarray, chunk_uses: int):
    """Ranges [a, b) of patches whose uses (``patch_off``: CSR) number about
    ``chunk_uses`` each (a patch with more is a range of its own)."""
    n = len(patch_off) - 1
    a = 0
    while a < n:
        b = int(np.searchsorted(patch_off, patch_off[a] + chunk_uses, side="right")) - 1
        b = min(max(b, a + 1), n)
        yield a, b
        a = b


def _linear_uses(groups: dict, uses: np.ndarray, patch: np.ndarray, surfaces: dict) -> np.ndarray:
    """Uses whose deviation S(pcurve(t)) - C(t) is affine in t, so that |.|
    is largest at an end of the range: a polynomial line (degree 1, two
    poles, weights 1) for pcurve and 3D curve (or a degenerate edge, a
    point), the range inside both curves' domains and the pcurve's poles
    (so the whole segment) inside the patch's domain (nothing clipped), and
    the patch affine along the pcurve: a polynomial bilinear patch with zero
    twist (a parallelogram), or a pcurve along a parameter line (u fixed)
    on a patch of one linear span in v whose weights do not change along v
    (S(u, .) is then affine: the rulings of a cylinder or an extrusion), or
    the same with u and v swapped. Everything else, a pcurve that may
    disagree with its 3D curve included, is sampled.
    """
    U, E = groups["uses"], groups["edges"]
    n = max(int(patch.max()) + 1, 1) if len(uses) else 1
    flat = np.zeros(n, bool)  # S affine in (u, v)
    lin_u, lin_v = np.zeros(n, bool), np.zeros(n, bool)  # S affine along u / along v
    box = np.full((n, 4), np.nan)
    for i, s in surfaces.items():
        nu, nv = s.shape
        w = s.Pw[..., 3]
        lin_u[i] = s.degree_u == 1 and nu == 2 and bool(np.all(w[0] == w[1]))
        lin_v[i] = s.degree_v == 1 and nv == 2 and bool(np.all(w[:, 0] == w[:, 1]))
        if lin_u[i] and lin_v[i] and np.all(w == 1.0):
            P = s.Pw[..., :3]
            flat[i] = bool(np.all((P[0, 0] - P[1, 0]) - (P[0, 1] - P[1, 1]) == 0.0))
        if lin_u[i] or lin_v[i]:
            box[i] = s.domain
    out = np.zeros(len(uses), bool)
    if not (lin_u[patch] | lin_v[patch]).any():
        return out
    a, b = np.asarray(U["range"], np.float64)[uses].T
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    # the pcurve: a polynomial line with the range in its domain ...
    ok, P0, P1 = _lines(U, uses, lo, hi)
    # ... its poles in the patch's domain ...
    bx = box[patch]
    for P in (P0, P1):
        ok &= (P[:, 0] >= bx[:, 0]) & (P[:, 0] <= bx[:, 1]) & (P[:, 1] >= bx[:, 2]) & (P[:, 1] <= bx[:, 3])
    # ... on which S is affine
    ok &= flat[patch] | ((P0[:, 0] == P1[:, 0]) & lin_v[patch]) | ((P0[:, 1] == P1[:, 1]) & lin_u[patch])
    # the 3D curve: a point or a polynomial line with the range in its domain
    ed = np.asarray(U["edge"]).astype(np.int64)[uses]
    eline, _, _ = _lines(E, ed, lo, hi)
    ok &= np.asarray(E["degenerate"]).astype(bool)[ed] | eline
    return ok


def _lines(g: dict, idx: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Which curves ``idx`` of a CSR group are polynomial lines (degree 1,
    two poles, weights 1) with [lo, hi] inside their domain; their poles
    (zeros where not lines)."""
    deg = np.asarray(g["degree"])[idx]
    poff, koff = np.asarray(g["poles_offsets"], np.int64), np.asarray(g["knots_offsets"], np.int64)
    line = (deg == 1) & (poff[idx + 1] - poff[idx] == 2) & (koff[idx + 1] - koff[idx] == 4)
    dim = g["poles"].shape[1] - 1
    if not line.any():
        z = np.zeros((len(idx), dim))
        return line, z, z
    pi = np.where(line, poff[idx], 0)
    ki = np.where(line, koff[idx], 0)
    poles, knots = np.asarray(g["poles"], np.float64), np.asarray(g["knots"], np.float64)
    P0, P1 = poles[pi], poles[np.where(line, pi + 1, 0)]
    k1, k2 = knots[np.where(line, ki + 1, 0)], knots[np.where(line, ki + 2, 0)]
    line &= (P0[:, dim] == 1.0) & (P1[:, dim] == 1.0) & (lo >= k1) & (hi <= k2)
    return line, P0[:, :dim], P1[:, :dim]
