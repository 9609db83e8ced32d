"""The surface image of the UV chords stays on the trim (issue 11, "meshes hang over the trim").

The tessellator triangulates in (u, v) with the cut's UV loops as constraints
and puts the triangles on S(u, v); where S(UV chord) strays from the trimming
curve, the mesh leaves the trimmed face. Checked here independently of the
stages' own sampling (denser, seeded random points, the exact 3D curve
densified as the oracle):

* polyline: on every use of every non-degenerate edge, S((1-s) uv_a + s uv_b)
  is within chord_tol of the exact edge curve (beyond the file's own gap
  between S(pcurve) and the 3D curve at the chord's ends);
* seamgraph: for cuts at several e, every cut UV segment's surface image is
  within e + chord_tol of the original polyline of its loop (beyond the
  gap |S(uv) - position| of the loop's original points on that patch).
"""

from __future__ import annotations

import numpy as np
import pytest

from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points, surface_points
from nmcompile.seamgraph import cut
from trimming_helpers import near_segments_dist, point_polyline_dist, stages

MODELS = ["wheel_rim.step", "race_car_nose_ansys.stp"]
N_S = 24  # random samples per UV chord
N_C = 64  # the exact curve per chord as a polyline of this many segments


def _dist_rows(X, C):
    """Distances (R, s) of points X (R, s, 3) to the polylines C (R, m+1, 3), exact, chunked."""
    out = np.empty(X.shape[:2])
    for a in range(0, len(X), 512):
        x, c = X[a:a + 512], C[a:a + 512]
        A, D = c[:, :-1], c[:, 1:] - c[:, :-1]
        dd = np.einsum("rmd,rmd->rm", D, D)
        W = x[:, :, None] - A[:, None]
        t = np.clip(np.einsum("rsmd,rmd->rsm", W, D) / np.where(dd > 0, dd, 1)[:, None], 0, 1)
        W -= t[..., None] * D[:, None]
        out[a:a + 512] = np.sqrt(np.einsum("rsmd,rsmd->rsm", W, W).min(2))
    return out


@pytest.mark.parametrize("name", MODELS)
def test_polyline_uv_chords_on_curve(read_model, name):
    r, pl, *_ = stages(read_model, name)
    m = ReadModel(r.groups)
    e, u = pl["edges"], pl["uses"]
    tol = float(pl["info"]["chord_tol_mm"][0])
    rng = np.random.default_rng(11)
    worst = 0.0
    for j in range(m.n_uses):
        ei = int(u["edge"][j])
        if e["degenerate"][ei]:
            continue
        t = e["params"][e["point_offsets"][ei]:e["point_offsets"][ei + 1]]
        uv = u["uv"][u["uv_offsets"][j]:u["uv_offsets"][j + 1]]
        k = len(t) - 1
        s = np.concatenate([np.zeros((k, 1)), rng.random((k, N_S)), np.ones((k, 1))], axis=1)
        UV = uv[:-1, None] + (uv[1:] - uv[:-1])[:, None] * s[..., None]
        X = surface_points(m.surface(int(u["patch"][j])), UV[..., 0].ravel(), UV[..., 1].ravel()).reshape(k, -1, 3)
        tc = t[:-1, None] + np.diff(t)[:, None] * np.linspace(0, 1, N_C + 1)[None]
        C = curve_points(m.edge_curve(ei), tc.ravel()).reshape(k, -1, 3)
        d = _dist_rows(X, C)
        gap = np.maximum(d[:, 0], d[:, -1])  # the file's S(pcurve) to curve gap at the chord's ends
        worst = max(worst, float((d[:, 1:-1].max(1) - gap).max()) / tol)
    assert worst <= 1.0, f"{name}: surface image of a UV chord {worst:.4f} x chord_tol beyond the curve"
    assert pl["info"]["uv_chord_max_mm"][0] <= tol + pl["info"]["uv_gap_max_mm"][0] + 1e-12
    print(f"{name}: worst S(UV chord) excess {worst:.4f} x chord_tol, {pl['info']['uv_points'][0]} points added")


@pytest.mark.parametrize("name", MODELS)
def test_seamgraph_cut_uv_segments_on_trim(read_model, name):
    r, pl, sw, _, sg = stages(read_model, name)
    m = ReadModel(r.groups)
    tol = float(pl["info"]["chord_tol_mm"][0])
    ext = float(r.attrs["extent_mm"])
    u, e = pl["uses"], pl["edges"]
    uoff = pl["loops"]["use_offsets"]
    surf = {}
    rng = np.random.default_rng(12)
    worst = 0.0
    for f in (1e-4, 1e-3, 1e-2):
        err = f * ext
        c = cut(sg, err)
        off = c["loop_offsets"]
        for kk, L in enumerate(c["loop_id"]):
            P = int(c["loop_patch"][kk])
            Q = c["uv"][off[kk]:off[kk + 1]]
            if len(Q) < 2:
                continue
            # the loop's original polyline, and the gap of its original points on this patch
            js = range(uoff[L], uoff[L + 1])
            orig = np.concatenate([e["points"][e["point_offsets"][u["edge"][j]]:e["point_offsets"][u["edge"][j] + 1]]
                                   for j in js])
            ouv = np.concatenate([u["uv"][u["uv_offsets"][j]:u["uv_offsets"][j + 1]] for j in js])
            if P not in surf:
                surf[P] = m.surface(P)
            gap = float(np.linalg.norm(surface_points(surf[P], ouv[:, 0], ouv[:, 1]) - orig, axis=1).max())
            A, B = Q, np.roll(Q, -1, axis=0)
            s = rng.random((len(A), 16))
            UV = A[:, None] + (B - A)[:, None] * s[..., None]
            X = surface_points(surf[P], UV[..., 0].ravel(), UV[..., 1].ravel())
            Pl = np.concatenate([orig, orig[:1]])
            d = near_segments_dist(X, Pl, k=16)
            allowed = err + tol + gap
            hard = d > allowed
            if hard.any():
                d[hard] = point_polyline_dist(X[hard], Pl)
            worst = max(worst, float(d.max() - gap) / (err + tol))
            assert d.max() <= allowed * (1 + 1e-9), \
                f"{name} e={err:g} patch {P} loop {L}: S(UV segment) {d.max():.4g} from the trim > {allowed:.4g}"
    print(f"{name}: worst S(cut UV segment) distance beyond the gap / (e + chord_tol) = {worst:.3f}")
