"""The numbers of an ``.nmpack``: what the schema cannot say about the values.

Schema validation (``artifact.read_artifact``) proves the shapes, dtypes and
CSR offsets of a pack; :func:`numeric_problems` then checks the values, so
that ``nmcompile check`` and ``nmpreview`` never pass (or crash on) a pack
whose numbers are damaged. Everything is vectorized over patches, poles,
points and rows; the checks, for schema ``nmcompile.pack`` 1.0 and 1.1:

- every float dataset finite; where the schema documents ``inf`` (never)
  as a value, ``seamgraph/patches/vanish_error`` and
  ``seamgraph/points/error``, not NaN and >= 0;
- at least one patch; ``seamgraph/patches`` the same patches as
  ``patches`` (count and face ids);
- degrees in 1..``MAX_DEGREE``; poles per direction >= degree + 1 and
  ``n_poles_u * n_poles_v`` control points per patch (``poles_offsets``);
  knot vectors of ``n_poles + degree + 1`` knots per patch
  (``knots_*_offsets``), non-decreasing within each patch, with a non-empty
  span ``[U[p], U[n]]``; weights > 0;
- domains (``patches`` and ``seamgraph/patches``) finite with min < max,
  and inside the patch's knot span (relative slack ``DOMAIN_TOL``);
- every index in range and non-negative: ``patches/instance``,
  ``instances/part`` (2.2; also the first instance of its part),
  ``material``, ``atlas_rect`` (inside the atlas, width and height >= 1),
  ``atlas/index_map`` (into the normal table), the Seam Graph's loop
  patches, loop rows (into ``incidences/uv``), row points, chain points,
  incidence chains, patches and loops, and point parents (-1 or a point);
  face ids >= 0;
- CSR ownership: the loops of ``seamgraph/patches/loop_offsets`` belong to
  their patch (``loops/patch``), an incidence's loop to its patch;
- the collapse hierarchy (``seamgraph/points/parent``) acyclic, by pointer
  jumping (log2(N) + 1 rounds of ``q = q[q]``: a node that has not reached a
  root by then is in a cycle or leads into one);
- 0/1 flags (``rational``, ``reversed``, ``two_sided``, ``outer``, ...) 0 or 1;
- bounding spheres' radius >= 0, each holding its patch's Seam Graph loop
  points (slack: the sewing gap and 1e-3 of the radius); normal cones' axis a unit vector and
  half-angle in [0, pi]; the normal table's rows unit vectors; material
  colours in [0, 1]; SAE and gaps >= 0; Seam Graph points no farther
  outside ``@bbox_mm`` than its diagonal (absurd values such as 1e30 mm);
- root attributes: ``chord_tol_mm`` and ``resolution_deg`` finite and > 0,
  ``utilization`` in [0, 1], ``sae_deg`` and ``bbox_mm`` finite numbers.

Messages are one line each, naming the dataset and the first offending row,
e.g. ``"patches/control_points: 3 non-finite values (first at row 17, patch 2)"``.
A check whose inputs failed an earlier one (say knots of a patch whose
knot count is wrong) is skipped for those patches rather than guessed at.

The module also holds :func:`consistency` (moved from ``nmcompile.pack``,
which re-exports it: the texture of each patch inside its atlas rectangle,
one evaluation per patch, so only for numbers that passed) and
:func:`pack_problems`, the two in that order, which ``nmcompile check`` and
the previewer's ``load_scene`` run. It imports
numpy, ``model`` and ``nurbs`` only, so the previewer's runtime may use it.

Example::

    art = read_artifact("car.nmpack", schema="nmcompile.pack")
    problems = numeric_problems(art.groups, art.attrs)   # [] when the numbers hold
    problems = pack_problems(art.groups, art.attrs)      # and then consistency()
"""

from __future__ import annotations

import math

import numpy as np

from .model import Patches

__all__ = ["DOMAIN_TOL", "GEOMETRY_KEYS", "MAX_DEGREE", "consistency", "numeric_problems", "pack_problems",
           "patch_problems"]

#: Highest degree accepted (OCCT's ``Geom_BSplineSurface::MaxDegree()``).
MAX_DEGREE = 25
#: A domain may leave its knot span by this fraction of the span's magnitude
#: (OCCT's trimmed bounds differ from the knots by ~1e-11 relative) plus
#: DOMAIN_SLACK of its width: the domain is the box of the trim loops, and
#: pcurves may overshoot the surface's span within the edge tolerance
#: (repatch_hpdc face 62: 3.0e-7 past a v span 0.139 wide, 2.2e-6 of it).
#: The evaluators clamp to the span; what these bounds refuse is a domain
#: that has nothing to do with its surface.
DOMAIN_TOL = 1e-6
DOMAIN_SLACK = 1e-3

# float datasets whose documented values include +inf ("never"); NaN and negatives are not
_INF_ALLOWED = {("seamgraph/patches", "vanish_error"), ("seamgraph/points", "error")}
SEAMGRAPH_GROUPS = ("patches", "loops", "points", "chains", "incidences")
# every uint8 dataset of the pack schemas is a 0/1 flag
_FLAGS = (("patches", "rational"), ("patches", "reversed"), ("patches", "two_sided"),
          ("seamgraph/patches", "reversed"), ("seamgraph/patches", "flipped"), ("seamgraph/patches", "two_sided"),
          ("seamgraph/loops", "outer"), ("seamgraph/loops", "row_end"), ("seamgraph/points", "graph_vertex"),
          ("seamgraph/chains", "degenerate"), ("seamgraph/incidences", "reversed"))


def _rows(mask: np.ndarray) -> np.ndarray:
    """(n,) bool per row of a mask over an array's elements."""
    mask = np.asarray(mask, bool)
    return mask.reshape(len(mask), -1).any(axis=1) if mask.ndim > 1 else mask


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def _where(mask: np.ndarray, offsets: np.ndarray | None = None) -> str:
    """'first at row R' (and the patch owning row R, for a flat CSR array)."""
    r = int(np.argmax(mask))
    if offsets is None:
        return f"first at row {r}"
    return f"first at row {r}, patch {int(np.searchsorted(offsets, r, side='right')) - 1}"


def _flag(problems: list, label: str, mask, what: str, offsets=None, unit=("value", "values"),
          values=None) -> None:
    """Append ``"label: N what (first at row R)"`` when ``mask`` has any True (``values``: the
    array to quote the first offending value from)."""
    mask = np.asarray(mask, bool)
    if not mask.any():
        return
    rows = _rows(mask)
    where = _where(rows, offsets)
    if values is not None:
        v = np.asarray(values).reshape(len(rows), -1)[int(np.argmax(rows))]
        v = v[mask.reshape(len(rows), -1)[int(np.argmax(rows))]][0]
        where += f": {v.item()!r}"
    problems.append(f"{label}: {_count(int(mask.sum()), *unit)}{' ' + what if what else ''} ({where})")


def _index(problems: list, label: str, idx, n: int, target: str, allow: int | None = None) -> bool:
    """Indices into ``target`` of length ``n`` in 0..n-1 (``allow``: one more accepted value,
    e.g. -1 for none). True when all hold."""
    idx = np.asarray(idx)
    bad = (idx < 0) | (idx >= n)
    if allow is not None:
        bad &= idx != allow
    span = f"0..{n - 1} of {target}" if n else f"{target}, which is empty"
    what = f"outside {span}" if allow is None else f"neither {allow} nor in {span}"
    _flag(problems, label, bad, what, unit=("index", "indices"), values=idx)
    return not bad.any()


def _float_checks(groups: dict, problems: list) -> None:
    for gname in sorted(groups):
        for dname in sorted(groups[gname]):
            a = np.asarray(groups[gname][dname])
            if a.dtype.kind != "f" or not a.size:
                continue
            label = f"{gname}/{dname}"
            if (gname, dname) in _INF_ALLOWED:
                _flag(problems, label, ~(a >= 0), "", unit=("NaN or negative value", "NaN or negative values"))
            else:
                offsets = None
                if gname == "patches":  # flat per-pole/per-knot arrays: name the patch too
                    offsets = groups[gname].get("poles_offsets" if dname in ("control_points", "weights")
                                                else f"{dname}_offsets")
                _flag(problems, label, ~np.isfinite(a), "", offsets, unit=("non-finite value", "non-finite values"))


def _reversed_rows(dom: np.ndarray) -> np.ndarray:
    """(P,) finite domain rows (umin, umax, vmin, vmax) that are empty or reversed."""
    return np.isfinite(dom).all(axis=1) & ~((dom[:, 0] < dom[:, 1]) & (dom[:, 2] < dom[:, 3]))


def _owner(offsets: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))


def _counts_match(problems: list, label: str, ok: np.ndarray, have: np.ndarray, want: np.ndarray, what: str,
                  unit: str = "") -> np.ndarray:
    """``ok`` less the patches whose per-patch count ``have`` is not ``want`` (reported once)."""
    wrong = ok & (have != want)
    if wrong.any():
        i = int(np.argmax(wrong))
        problems.append(f"{label}: {_count(int(wrong.sum()), 'patch', 'patches')} {what} "
                        f"(first at patch {i}: {int(have[i])}{unit}, expected {int(want[i])})")
    return ok & ~wrong


def _knot_checks(p: dict, d: str, ok: np.ndarray, problems: list, group: str) -> np.ndarray:
    """Knot count and order of direction ``d`` ('u' or 'v'): (P,) bool, the patches whose knots
    hold (finite too); patches not ``ok`` already are left out."""
    knots, off = np.asarray(p[f"knots_{d}"], np.float64), np.asarray(p[f"knots_{d}_offsets"], np.int64)
    deg, n = np.asarray(p[f"degree_{d}"], np.int64), np.asarray(p[f"n_poles_{d}"], np.int64)
    have = np.diff(off)
    want = n + deg + 1
    ok = _counts_match(problems, f"{group}/knots_{d}", ok, have, want,
                       f"whose knot count is not n_poles_{d} + degree_{d} + 1", " knots")
    # non-decreasing within each patch: steps between two patches' vectors do not count
    step = np.diff(knots) < 0
    if step.size:
        inside = _owner(off)
        step &= inside[1:] == inside[:-1]
        step &= ok[inside[1:]]
        if step.any():
            j = int(np.argmax(step)) + 1
            problems.append(f"{group}/knots_{d}: {_count(int(step.sum()), 'decreasing step')} "
                            f"(first at row {j}, patch {int(inside[j])})")
            bad_patch = np.zeros(len(ok), bool)
            bad_patch[inside[1:][step]] = True
            ok = ok & ~bad_patch
    finite = np.ones(len(ok), bool)
    if knots.size:
        nf = ~np.isfinite(knots)
        if nf.any():
            finite[np.unique(_owner(off)[nf])] = False  # reported by the float checks
    ok &= finite
    return ok


def _span(p: dict, d: str, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Knot span [U[p], U[n]] of patches ``idx`` (whose knots passed)."""
    knots, off = np.asarray(p[f"knots_{d}"], np.float64), np.asarray(p[f"knots_{d}_offsets"], np.int64)
    base = off[:-1][idx]
    return knots[base + p[f"degree_{d}"][idx]], knots[base + p[f"n_poles_{d}"][idx]]


def _patch_checks(p: dict, problems: list, others: dict, group: str = "patches") -> None:
    """Degrees, pole counts, weights, knots, and the domains (``p``'s and ``others``: {label: (P, 4)})
    of a patch group ``group``: the pack's (5D control points and weights) or a stage artifact's
    (homogeneous ``poles``, the weight last)."""
    P = len(p["degree_u"])
    ok = np.ones(P, bool)
    for d in ("u", "v"):
        deg = np.asarray(p[f"degree_{d}"], np.int64)
        n = np.asarray(p[f"n_poles_{d}"], np.int64)
        bad = (deg < 1) | (deg > MAX_DEGREE)
        _flag(problems, f"{group}/degree_{d}", bad, f"outside 1..{MAX_DEGREE}", values=deg)
        few = ~bad & (n < deg + 1)
        _flag(problems, f"{group}/n_poles_{d}", few, f"below degree_{d} + 1", unit=("patch", "patches"))
        ok &= ~bad & ~few
    have = np.diff(np.asarray(p["poles_offsets"], np.int64))
    want = np.asarray(p["n_poles_u"], np.int64) * np.asarray(p["n_poles_v"], np.int64)
    ok = _counts_match(problems, f"{group}/poles_offsets", ok, have, want,
                       "whose control point count is not n_poles_u * n_poles_v")
    if "weights" in p:
        w, label, what = np.asarray(p["weights"]), f"{group}/weights", "not > 0"
    else:
        w, label, what = np.asarray(p["poles"])[:, 3], f"{group}/poles", "weights (column 3) not > 0"
    _flag(problems, label, ~(w > 0) & np.isfinite(w), what, p["poles_offsets"], values=w)
    for d in ("u", "v"):
        ok &= _knot_checks(p, d, ok, problems, group)
    domain = np.asarray(p["domain"], np.float64)
    _flag(problems, f"{group}/domain", _reversed_rows(domain), "with min >= max", unit=("row", "rows"))
    idx = np.nonzero(ok)[0]
    spans = []
    for d in ("u", "v"):
        lo, hi = _span(p, d, idx)
        empty = ~(hi > lo)
        _flag(problems, f"{group}/knots_{d}", np.isin(np.arange(P), idx[empty]),
              f"with an empty span (knot degree_{d} == knot n_poles_{d})", unit=("patch", "patches"))
        spans.append((lo, hi, DOMAIN_TOL * np.maximum(np.abs(lo), np.abs(hi)) + DOMAIN_SLACK * (hi - lo)))
        ok[idx[empty]] = False
    keep = ok[idx]  # a domain is held against the spans of patches whose knots all passed
    for label, dom in {f"{group}/domain": domain, **others}.items():
        outside = np.zeros(len(idx), bool)
        for k, (lo, hi, tol) in enumerate(spans):
            a, b = dom[idx, 2 * k], dom[idx, 2 * k + 1]
            outside |= (a < lo - tol) | (b > hi + tol)
        fin = np.isfinite(dom[idx]).all(axis=1)
        _flag(problems, label, np.isin(np.arange(P), idx[keep & fin & outside]), "outside the patch's knot span",
              unit=("row", "rows"))


def _parent_checks(par: np.ndarray, problems: list) -> None:
    label = "seamgraph/points/parent"
    N = len(par)
    if not _index(problems, label, par, N, "seamgraph/points", allow=-1) or not N:
        return
    par = np.asarray(par, np.int64)
    root = par < 0
    q = np.where(root, np.arange(N), par)
    for _ in range(math.ceil(math.log2(N)) + 1 if N > 1 else 1):
        q = q[q]  # q: the ancestor 2^k steps up (a root stays put)
    _flag(problems, label, ~root[q], "in a parent cycle or leading into one", unit=("point", "points"))


def _seam_checks(g: dict, P: int, problems: list) -> None:
    sp, lp, pts = g["seamgraph/patches"], g["seamgraph/loops"], g["seamgraph/points"]
    ch, inc = g["seamgraph/chains"], g["seamgraph/incidences"]
    SP, SL, SN, SC = len(sp["face_id"]), len(lp["patch"]), len(pts["position"]), len(ch["degenerate"])
    SIP = len(inc["uv"])
    if SP != P:
        problems.append(f"seamgraph/patches/face_id: {SP} patches, patches/face_id has {P}")
    else:
        _flag(problems, "seamgraph/patches/face_id", sp["face_id"] != g["patches"]["face_id"],
              "differing from patches/face_id", values=sp["face_id"])
    _flag(problems, "seamgraph/patches/face_id", np.asarray(sp["face_id"]) < 0, "negative", values=sp["face_id"])
    _index(problems, "seamgraph/patches/instance", sp["instance"], len(g["instances"]["name"]), "instances/name")
    _flag(problems, "seamgraph/patches/domain", _reversed_rows(np.asarray(sp["domain"], np.float64)),
          "with min >= max", unit=("row", "rows"))
    if _index(problems, "seamgraph/loops/patch", lp["patch"], SP, "seamgraph/patches"):
        _flag(problems, "seamgraph/loops/patch", lp["patch"] != _owner(sp["loop_offsets"]),
              "differing from the patch whose loop_offsets hold the loop")
    _index(problems, "seamgraph/loops/row", lp["row"], SIP, "seamgraph/incidences/uv")
    _index(problems, "seamgraph/loops/row_point", lp["row_point"], SN, "seamgraph/points")
    _parent_checks(pts["parent"], problems)
    _index(problems, "seamgraph/chains/point", ch["point"], SN, "seamgraph/points")
    _index(problems, "seamgraph/incidences/chain", inc["chain"], SC, "seamgraph/chains")
    inc_patch = _index(problems, "seamgraph/incidences/patch", inc["patch"], SP, "seamgraph/patches")
    inc_loop = _index(problems, "seamgraph/incidences/loop", inc["loop"], SL, "seamgraph/loops")
    if inc_patch and inc_loop and len(inc["loop"]):
        _flag(problems, "seamgraph/incidences/loop", lp["patch"][inc["loop"]] != inc["patch"],
              "naming a loop of another patch than incidences/patch", unit=("index", "indices"))
    _flag(problems, "seamgraph/incidences/gap_mm", np.asarray(inc["gap_mm"]) < 0, "negative")


def _sphere_checks(g: dict, problems: list, skip: np.ndarray) -> None:
    """Each patch's sphere holds its Seam Graph loop points (it is built around them, or around
    the poles of a surface they lie on up to the sewing gap), with slack for float rounding.
    Rows whose indices or numbers failed their own checks (``skip``: points) are left out."""
    sph = np.asarray(g["patches"]["bounding_sphere"], np.float64)
    lp, pts = g["seamgraph/loops"], g["seamgraph/points"]
    pos = np.asarray(pts["position"], np.float64)
    P, N = len(sph), len(pos)
    rp = np.asarray(lp["row_point"], np.int64)
    row_patch = np.asarray(lp["patch"], np.int64)[_owner(lp["row_offsets"])]
    ok = (row_patch >= 0) & (row_patch < P) & (rp >= 0) & (rp < N)
    rp, row_patch = rp[ok], row_patch[ok]
    rp, row_patch = rp[~skip[rp]], row_patch[~skip[rp]]
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(sph[row_patch]).all(axis=1) & np.isfinite(pos[rp]).all(axis=1)
        rp, row_patch = rp[ok], row_patch[ok]
        c, r = sph[row_patch, :3], sph[row_patch, 3]
        gap = np.asarray(g["seamgraph/incidences"]["gap_mm"], np.float64)
        slack = (float(gap[np.isfinite(gap)].max(initial=0.0)) + 1e-3 * np.abs(r)
                 + 2.0 ** -20 * (np.linalg.norm(c, axis=1) + np.abs(r)))
        out = np.linalg.norm(pos[rp] - c, axis=1) > r + slack
    bad = np.zeros(P, bool)
    bad[row_patch[out]] = True
    _flag(problems, "patches/bounding_sphere", bad & (sph[:, 3] >= 0),
          "not holding the patch's Seam Graph loop points", unit=("sphere", "spheres"))


def _box(attrs: dict) -> np.ndarray | None:
    """@bbox_mm as (2, 3) float64 (min, max) when it is one, finite and ordered."""
    try:
        b = np.asarray(attrs.get("bbox_mm"), dtype=np.float64).reshape(2, 3)
    except (TypeError, ValueError):
        return None
    return b if np.isfinite(b).all() and np.all(b[0] <= b[1]) else None


def _position_checks(g: dict, attrs: dict, problems: list) -> np.ndarray:
    """Seam Graph points lie on the trimmed faces, so inside @bbox_mm; one diagonal of slack
    each way only catches absurd values (1e30 mm), never a point a few tolerances out.
    Returns (N,) bool, the points found far out."""
    b = _box(attrs)
    pos = np.asarray(g["seamgraph/points"]["position"], np.float64)
    if b is None or not pos.size:
        return np.zeros(len(pos), bool)
    slack = max(float(np.linalg.norm(b[1] - b[0])), 1e-9)
    with np.errstate(invalid="ignore"):
        far = np.isfinite(pos) & ((pos < b[0] - slack) | (pos > b[1] + slack))
    _flag(problems, "seamgraph/points/position", far, "far outside @bbox_mm (by more than its diagonal)",
          values=pos)
    return far.any(axis=1)


def _attr_checks(attrs: dict, problems: list) -> None:
    def number(x) -> bool:
        return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)

    for key in ("chord_tol_mm", "resolution_deg"):
        if key in attrs and not (number(attrs[key]) and attrs[key] > 0):
            problems.append(f"@{key}: {attrs[key]!r:.40} is not a finite number > 0")
    if "utilization" in attrs and not (number(attrs["utilization"]) and 0 <= attrs["utilization"] <= 1):
        problems.append(f"@utilization: {attrs['utilization']!r:.40} is not a number in [0, 1]")
    sae = attrs.get("sae_deg")
    if "sae_deg" in attrs and not (isinstance(sae, dict) and number(sae.get("nurbs")) and sae["nurbs"] >= 0
                                   and all(v is None or (number(v) and v >= 0) for v in sae.values())):
        problems.append(f"@sae_deg: {sae!r:.60} is not {{\"nurbs\": degrees, ...}} of finite numbers >= 0")
    bbox = attrs.get("bbox_mm")
    if bbox is not None and _box(attrs) is None:
        problems.append(f"@bbox_mm: {bbox!r:.60} is not a box [[x, y, z], [x, y, z]] of finite numbers, min <= max")


#: the geometry of a patch group, as every stage after read carries it (``model.PATCH_KEYS``)
GEOMETRY_KEYS = ("degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u", "knots_u_offsets", "knots_v",
                 "knots_v_offsets", "poles_offsets", "domain")


def patch_problems(patches: dict, group: str = "patches") -> list[str]:
    """The patch geometry checks of :func:`numeric_problems` for any artifact's patch group
    ``group`` (holding ``GEOMETRY_KEYS`` and ``poles``, or ``control_points`` and ``weights``):
    its knots, poles, weights and domain finite, then degrees, counts, knots, weights, domain."""
    problems: list[str] = []
    for name in ("knots_u", "knots_v", "domain", "poles", "control_points", "weights"):
        if name in patches:
            off = patches.get("poles_offsets") if name in ("poles", "control_points", "weights") else \
                patches.get(f"{name}_offsets")
            _flag(problems, f"{group}/{name}", ~np.isfinite(np.asarray(patches[name], np.float64)), "", off,
                  unit=("non-finite value", "non-finite values"))
    _patch_checks(patches, problems, {}, group)
    return problems


def numeric_problems(groups: dict, attrs: dict | None = None) -> list[str]:
    """Problems with the values of a schema-valid ``.nmpack`` (``groups``/``attrs`` as
    ``read_artifact`` returns them); empty when every check of the module docstring holds."""
    problems: list[str] = []
    g, p = groups, groups["patches"]
    P = len(p["face_id"])
    if not P:
        problems.append("patches/face_id: no patches (a pack holds at least one)")
    _float_checks(g, problems)
    for gname, dname in _FLAGS:
        if dname in g.get(gname, {}):
            _flag(problems, f"{gname}/{dname}", np.asarray(g[gname][dname]) > 1, "not 0 or 1", values=g[gname][dname])
    _flag(problems, "patches/face_id", np.asarray(p["face_id"]) < 0, "negative", values=p["face_id"])
    _index(problems, "patches/instance", p["instance"], len(g["instances"]["name"]), "instances/name")
    if "part" in g["instances"]:  # 2.2: the first instance of the same part, which is its own
        part = np.asarray(g["instances"]["part"], np.int64)
        k = np.arange(len(part))
        if _index(problems, "instances/part", part, len(part), "instances/name"):
            _flag(problems, "instances/part", (part > k) | (part[part] != part),
                  "not the first instance of its part (part[k] <= k and part[part[k]] == part[k])",
                  unit=("index", "indices"), values=part)
    _index(problems, "patches/material", p["material"], len(g["materials"]["name"]), "materials/name")
    sp = g["seamgraph/patches"]
    _patch_checks(p, problems, {"seamgraph/patches/domain": np.asarray(sp["domain"], np.float64)}
                  if len(sp["domain"]) == P else {})
    AH, AW = np.shape(g["atlas"]["normals"])[:2]
    r = np.asarray(p["atlas_rect"], np.int64)
    _flag(problems, "patches/atlas_rect", (r[:, 0] < 0) | (r[:, 1] < 0) | (r[:, 2] < 1) | (r[:, 3] < 1)
          | (r[:, 0] + r[:, 2] > AW) | (r[:, 1] + r[:, 3] > AH), f"outside the {AW}x{AH} atlas or empty",
          unit=("rectangle", "rectangles"))
    sph = np.asarray(p["bounding_sphere"], np.float64)
    _flag(problems, "patches/bounding_sphere", sph[:, 3] < 0, "with a negative radius", unit=("sphere", "spheres"))
    cone = np.asarray(p["normal_cone"], np.float64)
    with np.errstate(invalid="ignore"):
        bad_cone = np.isfinite(cone).all(axis=1) & ((np.abs(np.linalg.norm(cone[:, :3], axis=1) - 1) > 1e-3)
                                                    | (cone[:, 3] < 0) | (cone[:, 3] > np.pi + 1e-9))
    _flag(problems, "patches/normal_cone", bad_cone, "without a unit axis and a half-angle in [0, pi]",
          unit=("cone", "cones"))
    _flag(problems, "patches/sae_deg", np.asarray(p["sae_deg"]) < 0, "negative")
    rgba = np.asarray(g["materials"]["rgba"])
    _flag(problems, "materials/rgba", (rgba < 0) | (rgba > 1), "outside [0, 1]")
    idx = np.asarray(g["atlas"]["index_map"])
    T = len(g["atlas"]["table"])
    if idx.size and int(idx.max()) >= T:
        _flag(problems, "atlas/index_map", idx >= T, f"beyond the {T}-entry normal table", unit=("texel", "texels"))
    table = np.asarray(g["atlas"]["table"], np.float64)
    with np.errstate(invalid="ignore"):
        off_unit = ~(np.abs(np.linalg.norm(table, axis=1) - 1) <= 1e-3)
    _flag(problems, "atlas/table", np.isfinite(table).all(axis=1) & off_unit, "not a unit vector", unit=("row", "rows"))
    _seam_checks(g, P, problems)
    _sphere_checks(g, problems, _position_checks(g, attrs or {}, problems))
    _attr_checks(attrs or {}, problems)
    return problems


# --------------------------------------------------------------------------
# beyond the numbers (moved from nmcompile.pack, which re-exports it)


def consistency(groups: dict) -> list[str]:
    """Problems beyond the schema: indices in range, texture inside its rectangle.

    The texture surface of each patch is evaluated on a 9x9 grid of its domain
    and must stay inside its atlas rectangle plus the gutter (bilinear reads
    never leave the patch's texels). It evaluates every patch (one loop over
    them), so it needs numbers that :func:`numeric_problems` passed.
    """
    from .nurbs import surface_points_grid

    p, problems = groups["patches"], []
    P = len(p["face_id"])
    M = len(groups["materials"]["name"])
    AH, AW = groups["atlas"]["normals"].shape[:2]
    if P and (p["material"].min() < 0 or p["material"].max() >= M):
        problems.append(f"patches/material: index out of range 0..{M - 1}")
    r = p["atlas_rect"].astype(np.int64)
    if P and (np.any(r[:, :2] < 0) or np.any(r[:, 0] + r[:, 2] > AW) or np.any(r[:, 1] + r[:, 3] > AH)):
        problems.append("patches/atlas_rect: a rectangle lies outside the atlas")
    idx = groups["atlas"]["index_map"]
    if idx.size and int(idx.max()) >= len(groups["atlas"]["table"]):
        problems.append("atlas/index_map: index beyond the normal table")
    sg = {g: groups[f"seamgraph/{g}"] for g in SEAMGRAPH_GROUPS}
    if P and p["instance"].max() >= len(groups["instances"]["name"]):
        problems.append("patches/instance: index beyond instances/name")
    if len(sg["patches"]["face_id"]) != P:
        problems.append("seamgraph/patches: not the same patches as patches/")
    inc, ch = sg["incidences"], sg["chains"]
    if len(inc["chain"]) and (inc["chain"].max() >= len(ch["degenerate"]) or inc["patch"].max() >= P):
        problems.append("seamgraph/incidences: chain or patch index out of range")
    else:
        # watertight by construction: every side of a seam walks the chain's own
        # points, one UV vertex per chain point, so neighbours share vertices
        n_uv = np.diff(inc["uv_offsets"])
        n_pts = np.diff(ch["point_offsets"])[inc["chain"]]
        if np.any(n_uv != n_pts):
            problems.append(f"seamgraph/incidences: {int(np.sum(n_uv != n_pts))} seam sides do not follow their chain's points")
        if len(ch["point"]) and ch["point"].max() >= len(sg["points"]["position"]):
            problems.append("seamgraph/chains: point index out of range")
    packed = Patches(p)
    bad = []
    for i in range(P):
        t = packed.texture_surface(i)
        d = p["domain"][i]
        tc = surface_points_grid(t, np.linspace(d[0], d[1], 9), np.linspace(d[2], d[3], 9))[..., :2]
        x0, y0, W, H = r[i]
        scale = np.array([max(W - 1, 1), max(H - 1, 1)])
        xy = tc.reshape(-1, 2) * scale
        if np.any(xy < -1 - 1e-3) or np.any(xy > np.array([W, H]) + 1e-3):  # the 1-texel gutter
            bad.append(i)
    if bad:
        problems.append(f"patches/control_points: texture coordinates leave the atlas rectangle of patches {bad[:10]}")
    return problems


def pack_problems(groups: dict, attrs: dict | None = None) -> list[str]:
    """Everything a schema-valid ``.nmpack`` must satisfy beyond its schema: the numbers
    (:func:`numeric_problems`) and, when they hold, :func:`consistency` (which evaluates
    the patches, so it would fail or mislead on damaged numbers)."""
    return numeric_problems(groups, attrs) or consistency(groups)
