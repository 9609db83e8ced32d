"""Closed forms and compiled kernels must give what the general numpy path gives.

Affine patches (planar parallelograms) skip the edge signal, the texture fit
and the texel inversion; the NURBS evaluator and the bake's Newton run in
numba.  The closed forms are checked here against the general computation on
the planes of a real model; the compiled evaluator is checked against OCCT
and exact rational arithmetic by test_nurbs.py, and the bake's results by
test_atlas.py."""

from __future__ import annotations

import numpy as np
import pytest

from nmcompile import atlas as atlas_mod
from nmcompile import texfit as texfit_mod
from nmcompile.atlas import AtlasOptions, bake_patches
from nmcompile.model import Patches, patch_surface
from nmcompile.polyline import linear_patches
from nmcompile.stretch import StretchOptions, _extruded_signal, edge_signal, extruded, stretch
from nmcompile.texfit import TexfitOptions, texfit

MODEL = "filleted_part.step"


@pytest.fixture(scope="module")
def planes(read_model):
    pa = read_model(MODEL).groups["patches"]
    aff = linear_patches(pa)[0]
    assert aff.sum() >= 10 and (~aff).sum() >= 10  # the model has both kinds
    return pa, aff


def test_affine_patches_have_no_signal(planes):
    pa, aff = planes
    for i in np.flatnonzero(aff):
        e = edge_signal(patch_surface(pa, i), pa["domain"][i])
        assert max(float(np.abs(v).max()) for v in e.values()) < 1e-9  # degrees


def test_extrusions_signal_in_closed_form(planes):
    """Cylinders and extruded profiles: one iso-line's signal equals the whole grid's."""
    pa, aff = planes
    ext_v, ext_u = extruded(pa)
    ext = np.flatnonzero((ext_v | ext_u) & ~aff)
    assert len(ext) >= 5
    for i in ext:
        s = patch_surface(pa, i)
        full = edge_signal(s, pa["domain"][i])
        line = _extruded_signal(s, pa["domain"][i], 8, 16, bool(ext_v[i]))
        assert max(float(full[k].max()) for k in full) > 1.0  # curved: a real check
        for k in full:
            assert np.abs(full[k] - line[k]).max() < 1e-9, (i, k)
    # a freeform patch is no extrusion
    assert not (ext_v | ext_u)[~aff & ~linear_patches(pa)[1] & ~linear_patches(pa)[2]].any()


def _general(monkeypatch):
    """Make every patch take the general path (nothing is affine)."""
    none = lambda pa: (np.zeros(len(pa["degree_u"]), bool),) * 3  # noqa: E731
    monkeypatch.setattr(atlas_mod, "linear_patches", none)
    monkeypatch.setattr(texfit_mod, "linear_patches", none)


def test_closed_forms_match_the_general_path(planes, monkeypatch):
    pa, aff = planes
    idx = np.concatenate([np.flatnonzero(aff)[:12], np.flatnonzero(~aff)[:3]])
    sub = Patches(pa).take(idx)
    st = stretch(sub, StretchOptions())
    tf = texfit(sub, st.grid, st.size, TexfitOptions())
    bakes = bake_patches(sub, st.grid, st.size, tf.tex_poles, AtlasOptions())
    with monkeypatch.context() as m:
        _general(m)
        tf0 = texfit(sub, st.grid, st.size, TexfitOptions())
        bakes0 = bake_patches(sub, st.grid, st.size, tf.tex_poles, AtlasOptions())
    assert np.abs(tf.tex_poles.astype(float) - tf0.tex_poles).max() < 1e-6
    for k in ("max_error", "vertex_error", "border_error", "min_jacobian", "blend"):
        assert np.allclose(getattr(tf, k), getattr(tf0, k), atol=1e-9), k
    for b, b0 in zip(bakes, bakes0):
        assert np.abs(b["nurbs"] - b0["nurbs"]).max() < 1e-12
        assert abs(b["sae_area"] - b0["sae_area"]) <= 1e-9 * b0["sae_area"]
        for k in b:
            if k.startswith("sae_sq_"):  # the same shipped error, area-weighted
                assert abs(b[k] - b0[k]) <= 1e-9 * b0["sae_area"] + 1e-9 * b0[k], k
        assert b["residual"] <= max(b0["residual"], 1e-9)
