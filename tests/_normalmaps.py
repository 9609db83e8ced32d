"""Shared, cached runs of stretch -> texfit -> atlas (-> analysis baselines)
for the normal-map tests (tests/test_stretch.py, test_texfit.py, test_atlas.py).

Models: the default run covers the freeform shared models the MANIFEST
lists first that read quickly, one mechanical model with planes, and the
sample models; the slow run (``-m slow``) every good shared model, full, at
both resolutions.  Large models are cut to a deterministic subset of
patches in the default run (the most curved ones plus an even spread), so
every guarantee is checked on real patches within the time budget.
"""

from __future__ import annotations

import numpy as np

from conftest import GOOD_SHARED, SAMPLES

# freeform models first (MANIFEST), then a mechanical one with planes
DEFAULT_MODELS = [m for m in ("race_car_nose_ansys.stp", "repatch_hpdc_analysissitus.stp",
                              "sunglasses_lens_pythonocc.igs", "bearing_surfaces_occt.iges",
                              "propeller_shaft_bladex.iges", "as1_assembly_pythonocc.stp")
                  if m in GOOD_SHARED] + list(SAMPLES)
SLOW_MODELS = [m for m in GOOD_SHARED if m not in DEFAULT_MODELS]
DEFAULT_MAX_PATCHES = 60

GEOMETRY_KEYS = ("face_id", "instance", "degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u",
                 "knots_u_offsets", "knots_v", "knots_v_offsets", "poles", "poles_offsets", "rational",
                 "reversed", "domain", "material")


def subset(patches: dict, idx) -> dict:
    """Patches ``idx`` of a read-style patches group, CSR offsets rebuilt."""
    idx = np.asarray(idx, dtype=np.int64)
    out = {}
    for k in GEOMETRY_KEYS:
        if k.endswith("_offsets"):
            continue
        a = patches[k]
        off_key = f"{k}_offsets"
        if off_key in patches:
            off = patches[off_key]
            parts = [a[off[i]:off[i + 1]] for i in idx]
            out[k] = np.concatenate(parts) if parts else a[:0]
            out[off_key] = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
        else:
            out[k] = a[idx]
    return out


def pick_patches(patches: dict, max_patches: int) -> np.ndarray:
    """Deterministic subset: an even spread over the patch list, plus the
    patches with the most poles (the hardest fits)."""
    P = len(patches["degree_u"])
    if P <= max_patches:
        return np.arange(P)
    npoles = np.diff(patches["poles_offsets"])
    big = np.argsort(-npoles, kind="stable")[: max_patches // 4]
    even = np.linspace(0, P - 1, max_patches - len(big)).astype(np.int64)
    return np.unique(np.concatenate([big, even]))


_cache: dict = {}


def run(read_model, name: str, resolution: float = 11.25, full: bool = False):
    """(patches, StretchResult, TexfitResult or None, AtlasResult or None),
    computed lazily and cached per (model, resolution, full)."""
    from nmcompile.stretch import StretchOptions, stretch

    key = (name, resolution, full)
    if key not in _cache:
        g = read_model(name).groups["patches"]
        p = {k: g[k] for k in GEOMETRY_KEYS}
        if not full:
            p = subset(p, pick_patches(p, DEFAULT_MAX_PATCHES))
        _cache[key] = {"patches": p, "stretch": stretch(p, StretchOptions(resolution=resolution))}
    return _cache[key]


def run_texfit(read_model, name, resolution=11.25, full=False):
    from nmcompile.texfit import texfit

    c = run(read_model, name, resolution, full)
    if "texfit" not in c:
        c["texfit"] = texfit(c["patches"], c["stretch"].grid, c["stretch"].size)
    return c


def run_atlas(read_model, name, resolution=11.25, full=False):
    from nmcompile.atlas import atlas

    c = run_texfit(read_model, name, resolution, full)
    if "atlas" not in c:
        c["atlas"] = atlas(c["patches"], c["stretch"].grid, c["stretch"].size, c["texfit"].tex_poles)
    return c


def run_analysis(read_model, name, resolution=11.25, full=False):
    """run_atlas plus the Table-1 baselines (``nmcompile.analysis``) under "baselines"."""
    from nmcompile.analysis import baselines

    c = run_atlas(read_model, name, resolution, full)
    if "baselines" not in c:
        c["baselines"] = baselines(c["patches"], c["stretch"].grid, c["stretch"].size, c["texfit"].tex_poles,
                                   c["atlas"])
    return c


# --------------------------------------------------------------------------
# analytic patches with known normals

R2 = np.sqrt(0.5)


def _patch_arrays(surfaces, domains=None) -> dict:
    """Read-style patches group from (degree_u, degree_v, ku, kv, Pw (nu, nv, 4))."""
    out = {k: [] for k in ("degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u", "knots_v", "poles")}
    for pu, pv, ku, kv, Pw in surfaces:
        out["degree_u"].append(pu)
        out["degree_v"].append(pv)
        out["n_poles_u"].append(Pw.shape[0])
        out["n_poles_v"].append(Pw.shape[1])
        out["knots_u"].append(np.asarray(ku, float))
        out["knots_v"].append(np.asarray(kv, float))
        out["poles"].append(np.asarray(Pw, float).reshape(-1, 4))
    P = len(surfaces)
    g = {k: np.asarray(out[k], dtype=np.int32) for k in ("degree_u", "degree_v", "n_poles_u", "n_poles_v")}
    for k in ("knots_u", "knots_v", "poles"):
        g[k] = np.concatenate(out[k])
        g[f"{k}_offsets"] = np.concatenate([[0], np.cumsum([len(a) for a in out[k]])]).astype(np.int64)
    g["domain"] = np.asarray(domains if domains is not None else [(0, 1, 0, 1)] * P, dtype=np.float64)
    g["reversed"] = np.zeros(P, dtype=np.uint8)
    g["rational"] = np.array([0, 1, 1][:P], dtype=np.uint8)
    g["face_id"] = np.arange(P, dtype=np.int32)
    g["instance"] = np.zeros(P, dtype=np.int32)
    g["material"] = np.zeros(P, dtype=np.int32)
    return g


def analytic_patches() -> tuple[dict, dict]:
    """Three patches with known normals: a plane (bilinear), a quarter
    cylinder (radius 2, height 3; normals turn 90 deg along u, constant
    along v) and a sphere zone (unit sphere, latitude -45..45, longitude
    0..90: normals = positions).  Returns (patches group, facts)."""
    k1 = [0, 0, 1, 1]
    k2 = [0, 0, 0, 1, 1, 1]
    plane = np.zeros((2, 2, 4))
    plane[..., 3] = 1
    plane[1, :, 0] = 5.0
    plane[:, 1, 1] = 4.0
    # quarter circle (1,0)->(0,1), weights 1, sqrt(1/2), 1
    circ = np.array([[1, 0], [1, 1], [0, 1]], float)
    wc = np.array([1, R2, 1])
    cyl = np.zeros((3, 2, 4))
    for i in range(3):
        for j, z in enumerate((0.0, 3.0)):
            cyl[i, j] = (wc[i] * 2 * circ[i, 0], wc[i] * 2 * circ[i, 1], wc[i] * z, wc[i])
    # profile arc latitude -45..45 in the (r, z) plane
    prof = np.array([[R2, -R2], [2 * R2, 0.0], [R2, R2]])
    wp = np.array([1, R2, 1])
    sph = np.zeros((3, 3, 4))
    for i in range(3):        # u: longitude (circle), v: latitude (profile)
        for j in range(3):
            w = wc[i] * wp[j]
            r, z = prof[j]
            sph[i, j] = (w * r * circ[i, 0], w * r * circ[i, 1], w * z, w)
    g = _patch_arrays([(1, 1, k1, k1, plane), (2, 1, k2, k1, cyl), (2, 2, k2, k2, sph)])
    facts = {"plane": 0, "cylinder": 1, "sphere": 2}
    return g, facts
