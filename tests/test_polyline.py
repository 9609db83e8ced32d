"""Polyline stage on the real models: the chord bound, checked by dense sampling.

Every non-degenerate edge of every good shared model (and the sample
models) is sampled at >= 1000 parameters; the distance of each sample to the
polyline must not exceed chord_tol, nor the distance of the polyline's own
segment points to the exact curve (point set). UV polylines: same parameters,
same count, on the pcurve.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import GOOD_SHARED, SAMPLES, sweep

from nmcompile.errors import OptionsError
from nmcompile.model import ReadModel
from nmcompile.nurbs import curve_points
from nmcompile.polyline import PolylineOptions, polyline
from trimming_helpers import stages

MODELS = sweep(GOOD_SHARED + SAMPLES)
# the densest check: the default run keeps one model of every kind (the soup, the freeform nose, the samples)
DENSE = sweep(GOOD_SHARED + SAMPLES, slow=("repatch_hpdc_analysissitus.stp", "propeller_shaft_bladex.iges",
                                          "as1_assembly_pythonocc.stp"))


def dense_check(r, pl, n_samples=1000):
    """(worst curve->polyline distance / tol, worst polyline->curve / tol, samples per edge)."""
    m = ReadModel(r.groups)
    e = pl["edges"]
    off = e["point_offsets"]
    tol = float(pl["info"]["chord_tol_mm"][0])
    worst_a = worst_b = 0.0  # the worst squared distances, mm^2
    min_samples = np.inf
    for i in range(m.n_edges):
        if m.edge_degenerate[i]:
            continue
        t, P = e["params"][off[i]:off[i + 1]], e["points"][off[i]:off[i + 1]]
        k = len(t) - 1
        per = int(np.ceil(n_samples / k)) + 1
        s = np.linspace(0.0, 1.0, per + 1)[1:-1] if per > 1 else np.zeros(0)
        ts = (t[:-1, None] + np.diff(t)[:, None] * s[None]).ravel()
        X = curve_points(m.edge_curve(i), ts).reshape(k, len(s), 3)
        min_samples = min(min_samples, k * len(s))
        # curve -> polyline: each sample against its own segment (>= distance to the polyline)
        A, D = P[:-1], P[1:] - P[:-1]
        dd = np.einsum("kd,kd->k", D, D)
        W = X - A[:, None]
        uu = np.clip(np.einsum("ksd,kd->ks", W, D) / np.where(dd > 0, dd, 1)[:, None], 0, 1)
        R = W - uu[..., None] * D[:, None]
        worst_a = max(worst_a, float(np.einsum("ksd,ksd->ks", R, R).max()))
        # polyline -> curve (point set): 9 points per segment against the dense
        # curve polyline of the same parameter interval (its own chord error is
        # ~ tol / per^2, negligible)
        Xf = np.concatenate([P[:-1, None], X, P[1:, None]], axis=1)  # (k, per+1, 3)
        Y = A[:, None] + D[:, None] * np.linspace(0, 1, 9)[None, :, None]  # (k, 9, 3)
        A2, D2 = Xf[:, :-1], Xf[:, 1:] - Xf[:, :-1]  # (k, per, 3)
        dd2 = np.einsum("kpd,kpd->kp", D2, D2)
        W2 = Y[:, :, None] - A2[:, None]  # (k, 9, per, 3)
        u2 = np.clip(np.einsum("kjpd,kpd->kjp", W2, D2) / np.where(dd2 > 0, dd2, 1)[:, None], 0, 1)
        R2 = W2 - u2[..., None] * D2[:, None]
        worst_b = max(worst_b, float(np.einsum("kjpd,kjpd->kjp", R2, R2).min(2).max()))
    return np.sqrt(worst_a) / tol, np.sqrt(worst_b) / tol, min_samples


@pytest.mark.parametrize("name", DENSE)
def test_chord_bound_dense(read_model, name):
    r, pl, *_ = stages(read_model, name)
    tol = float(pl["info"]["chord_tol_mm"][0])
    diag = float(np.linalg.norm(np.subtract(*r.attrs["bbox_mm"][::-1])))
    assert tol == pytest.approx(1e-4 * diag)
    a, b, n = dense_check(r, pl)
    assert n >= 1000
    assert a <= 1.0 + 1e-9, f"curve to polyline {a:.6f} x chord_tol"
    # the polyline->curve side is measured against a sampled curve: allow its sampling error
    assert b <= 1.0 + 1e-3, f"polyline to curve {b:.6f} x chord_tol"
    assert pl["edges"]["bound"].max() <= tol
    print(f"{name}: worst {a:.4f} / {b:.4f} of chord_tol {tol:.4g} mm, {len(pl['edges']['points'])} points")


@pytest.mark.parametrize("name", ["repatch_hpdc_analysissitus.stp", "bearing_surfaces_occt.iges"])
def test_absolute_tolerance_and_counts(read_model, name):
    r = read_model(name)
    coarse = polyline(r.groups, PolylineOptions(chord_tol=0.05), r.attrs["extent_mm"])
    fine = polyline(r.groups, PolylineOptions(chord_tol=0.005), r.attrs["extent_mm"])
    assert coarse["info"]["chord_tol_mm"][0] == 0.05
    assert len(fine["edges"]["points"]) > len(coarse["edges"]["points"])
    a, b, _ = dense_check(r, coarse, 1000)
    assert a <= 1.0 + 1e-9


@pytest.mark.parametrize("name", MODELS)
def test_uv_matches_pcurves(read_model, name):
    r, pl, *_ = stages(read_model, name)
    m = ReadModel(r.groups)
    u, e = pl["uses"], pl["edges"]
    n_edge = np.diff(e["point_offsets"])[u["edge"]]
    assert np.array_equal(np.diff(u["uv_offsets"]), n_edge)
    rng = np.random.default_rng(0)
    for j in rng.choice(m.n_uses, size=min(m.n_uses, 200), replace=False):
        ei = int(u["edge"][j])
        t = e["params"][e["point_offsets"][ei]:e["point_offsets"][ei + 1]]
        assert np.allclose(u["uv"][u["uv_offsets"][j]:u["uv_offsets"][j + 1]], curve_points(m.pcurve(int(j)), t),
                           atol=1e-12, rtol=0)
        # surface(uv) lies near the 3D points (the file's tolerance plus the chord bound)
        if not u["degenerate"][j]:
            from nmcompile.nurbs import surface_points
            uv = u["uv"][u["uv_offsets"][j]:u["uv_offsets"][j + 1]]
            S = surface_points(m.surface(int(u["patch"][j])), uv[:, 0], uv[:, 1])
            P = e["points"][e["point_offsets"][ei]:e["point_offsets"][ei + 1]]
            lim = 10 * max(float(e["tolerance"][ei]), 1e-6) + 1e-6 * (1 + np.abs(P).max())
            assert np.linalg.norm(S - P, axis=1).max() <= max(lim, 0.01), (name, j)
    # degenerate edges: one 3D point, a UV segment
    deg = np.nonzero(e["degenerate"])[0]
    for i in deg:
        P = e["points"][e["point_offsets"][i]:e["point_offsets"][i + 1]]
        assert len(P) == 2 and np.array_equal(P[0], P[1])


@pytest.mark.parametrize("name", MODELS)
def test_loops_orientation(read_model, name):
    """Outer loops run counter-clockwise in (u,v), inner ones clockwise (every model)."""
    r, pl, *_ = stages(read_model, name)
    u, lp = pl["uses"], pl["loops"]
    for L in range(len(lp["patch"])):
        pts = []
        for j in range(lp["use_offsets"][L], lp["use_offsets"][L + 1]):
            q = u["uv"][u["uv_offsets"][j]:u["uv_offsets"][j + 1]]
            pts.append((q[::-1] if u["reversed"][j] else q)[:-1])
        P = np.concatenate(pts)
        area = 0.5 * np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1])
        assert (area > 0) == bool(lp["outer"][L]), (name, L, area)


def test_deterministic(read_model):
    r, a, *_ = stages(read_model, "repatch_hpdc_analysissitus.stp")  # computed once per session already
    b = polyline(r.groups, PolylineOptions(), r.attrs["extent_mm"])
    for g in a:
        for k in a[g]:
            assert np.array_equal(np.asarray(a[g][k]), np.asarray(b[g][k]))


@pytest.mark.parametrize("bad", [0, -1, "abc", "x", "-2x", float("nan")])
def test_bad_options(bad):
    with pytest.raises(OptionsError, match="^polyline: chord_tol"):
        PolylineOptions(chord_tol=bad).validate()
