"""Edge and vertex tolerances measured from the converted geometry.

STEP / IGES files declare tolerances their own pcurves do not keep;
``honest_tolerances`` raises each edge's and vertex's tolerance in the read
stage's groups to the deviation the arrays actually have, keeping the file's
values as ``declared_tolerance``.

Separate because it measures the stage's output arrays with nmcompile's own
evaluator (``nurbs``, ``model.ReadModel``), not OCCT: it imports no OCP and
needs none of the conversion code.
"""

from __future__ import annotations

import logging

import numpy as np

from .model import ReadModel
from .nurbs import curve_points, surface_points

__all__ = ["honest_tolerances"]

log = logging.getLogger("nmcompile.read")


def honest_tolerances(groups: dict, samples: int = 513, margin: float = 1.25) -> None:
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
    `declared_tolerance`.
    """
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
            # Dense knot vectors make the deviation oscillate span by span:
            # sample every span of both curves, not only a uniform set.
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
            # the first `samples` entries run from range[0] to range[1]
            for vi, a_, b_ in ((v0, p[0], q[0]), (v1, p[samples - 1], q[samples - 1])):
                vert_dev[vi] = max(vert_dev[vi], float(np.linalg.norm(a_ - vpos[vi])), float(np.linalg.norm(b_ - vpos[vi])))
    e["declared_tolerance"] = e["tolerance"].copy()
    v["declared_tolerance"] = v["tolerance"].copy()
    e["tolerance"] = np.maximum(e["tolerance"], margin * edge_dev)
    v["tolerance"] = np.maximum(v["tolerance"], margin * vert_dev)
    raised = int(np.sum(e["tolerance"] > e["declared_tolerance"]))
    if raised:
        log.debug("%d of %d edges: tolerance raised to the measured pcurve deviation (max %.3g mm)",
                 raised, m.n_edges, float(e["tolerance"].max()))
