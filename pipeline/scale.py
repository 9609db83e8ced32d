"""The model's size, measured once, behind every relative length option.

The read stage records ``extent_mm`` (``model_extent`` of what it read);
every relative option (``chord_tol = "1e-4x"``, ``sew_tol``, ``max_error``)
resolves against that one number with ``resolve_length``. There is no
fallback: a stage that needs the extent and has none is a bug upstream.

Example::

    extent = model_extent(bbox_mm)                       # 730.9 mm
    resolve_length("1e-4x", extent, "polyline", "chord_tol")   # 0.0731 mm
    resolve_length(0.05, extent, "polyline", "chord_tol")      # 0.05 mm

Contributor notes: the extent is the diagonal of the box of the trimmed
faces, ``trimmed_bbox`` of the read stage's arrays (each patch on its trimming
curves and on a grid inside its loops), measured once by the read stage and
recorded as ``bbox_mm`` / ``extent_mm``. It used to be OCCT's ``BRepBndLib``
box, which follows control points: on tail_section z +-1079 mm against
+-164 mm of faces (extent 2391 mm against 827 mm, so every relative
tolerance was 2.9x too loose); propeller 1905 against 1524 mm, headband 198
against 175, repatch 176 against 146, wheel rim 760 against 707.
``BRepBndLib.AddOptimal_s(shape, box, False, False)`` agrees (it bounds each
face's surface over its UV box, not its trims) but took 3.0-7.4 s on
tail_section against 1.8 s here; against a fine BRepMesh box ours agrees
within 0.03 % (tests/test_extent.py). A change of the measure belongs in
``trimmed_bbox`` / ``model_extent`` and in the read stage's call of them,
nowhere else.
"""

from __future__ import annotations

import numpy as np

from .errors import OptionsError

__all__ = ["model_extent", "parse_length", "recorded_extent", "resolve_length", "trimmed_bbox"]


def model_extent(bbox_mm) -> float:
    """The size of a model: its bounding-box diagonal in mm (1.0 for an empty box)."""
    b = np.asarray(bbox_mm, dtype=np.float64).reshape(2, 3)
    d = float(np.linalg.norm(b[1] - b[0]))
    return d if np.isfinite(d) and d > 0 else 1.0


def recorded_extent(attrs) -> float:
    """The model's size as an artifact records it: ``extent_mm``, else the
    diagonal of ``bbox_mm`` (artifacts from before read 1.2)."""
    return float(attrs["extent_mm"]) if "extent_mm" in attrs else model_extent(attrs["bbox_mm"])


def parse_length(value, stage: str, name: str) -> tuple[float, bool]:
    """``"1e-4x"`` -> (1e-4, relative=True); ``0.01`` or ``"0.01"`` -> (0.01, False)."""
    text = str(value).strip().lower()
    rel = text.endswith("x")
    try:
        x = float(text[:-1] if rel else text)
    except ValueError:
        raise OptionsError(f"{stage}: {name} must be a number of mm or a multiple of the model's extent "
                           f"like '1e-4x', not {value!r}") from None
    if not np.isfinite(x) or x <= 0:
        raise OptionsError(f"{stage}: {name} must be > 0, not {value!r}")
    return x, rel


def resolve_length(value, extent_mm: float, stage: str, name: str) -> float:
    """A length option in mm: absolute as given, relative times the model's extent."""
    x, rel = parse_length(value, stage, name)
    return x * float(extent_mm) if rel else x


def trimmed_bbox(groups: dict, per_span: int = 4, min_grid: int = 17, max_grid: int = 129) -> list:
    """Axis-aligned box (mm) of the trimmed faces of a read artifact's groups.

    The box of what the faces are, not of their control points: every
    patch's surface at its trimming curves (each pcurve sampled uniformly and
    in every knot span of the pcurve and of the edge's 3D curve) and at the
    points of a parameter grid over its trimmed domain (``per_span`` samples
    per knot span, ``min_grid`` to ``max_grid`` per direction) that lie inside
    its trimming loops (even-odd rule, per grid row). An extremum inside a
    face is missed by at most the surface's sag over one grid step; on the
    boundary by the pcurve samples' sag. Patches are already placed (the read
    stage converts located faces), so instances need nothing here. ``[[0]*3,
    [0]*3]`` when there is no patch. A patch whose control points lie inside
    the box found so far is not sampled (``_hull_boxes``: the same bits; car
    body 0.28 -> 0.04 s, laptop case 0.40 -> 0.08 s).
    """
    from .model import ReadModel
    from .nurbs import surface_points, surface_points_grid
    from .tolerance_kernels import patch_uses, use_samples

    m = ReadModel(groups)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    x = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, 33))
    span_pts = np.linspace(0.0, 1.0, 9)[1:-1]
    # every use's pcurve at once: each use's parameters sorted, in the loop's direction
    uses, loop_off, patch_loop_off = patch_uses(groups)
    _, off, uv_all, _ = use_samples(groups, uses, x, span_pts, sort=True, rev=m.use_reversed[uses])
    order, hull_lo, hull_hi, margin = _hull_boxes(groups["patches"], m.n_patches)
    for i in order:
        if np.all(hull_lo[i] > lo + margin) and np.all(hull_hi[i] < hi - margin):
            continue  # inside the box so far with all its control points: it cannot widen it
        s = m.surface(i)
        umin, umax, vmin, vmax = (float(c) for c in m.domain(i))
        loops = [uv_all[off[loop_off[l]]:off[loop_off[l + 1]]]
                 for l in range(patch_loop_off[i], patch_loop_off[i + 1]) if loop_off[l + 1] > loop_off[l]]
        pts = [surface_points(s, *np.concatenate(loops).T)] if loops else []
        if loops and s.Pw.shape[:2] == (2, 2) and not s.rational:
            # one bilinear piece (a plane): every coordinate is extreme on the boundary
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


def _hull_boxes(patches: dict, n: int):
    """(order, lo, hi, margin): each patch's box of its control points, and the patches ordered
    by how near their box comes to the box of all of them (the ones that make the box first).

    A surface point at parameters inside the knot range (``nurbs`` clamps
    them there) is a convex combination of the patch's control points when
    the weights are positive, so a patch whose control box lies inside the
    box found so far, by more than ``margin`` (far above the evaluation's
    rounding), cannot move it: ``trimmed_bbox`` skips it and gives the
    same bits, whatever the order (min and max are exact). Patches with a
    weight <= 0 get an infinite box and are always measured."""
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), 0.0
    pw = np.asarray(patches["poles"], np.float64)
    off = np.asarray(patches["poles_offsets"], np.int64)
    w = pw[:, 3]
    xyz = pw[:, :3] / np.where(w > 0, w, 1.0)[:, None]
    starts = off[:-1]
    lo = np.minimum.reduceat(xyz, starts, axis=0)
    hi = np.maximum.reduceat(xyz, starts, axis=0)
    bad = np.minimum.reduceat(w, starts) <= 0
    lo[bad], hi[bad] = -np.inf, np.inf
    fin = np.isfinite(lo).all(1) & np.isfinite(hi).all(1)
    if fin.any():
        glo, ghi = lo[fin].min(0), hi[fin].max(0)
        scale = 1.0 + float(np.abs(np.concatenate([glo, ghi])).max())
    else:
        glo, ghi, scale = np.zeros(3), np.zeros(3), 1.0
    with np.errstate(invalid="ignore"):
        reach = np.minimum((lo - glo).min(1), (ghi - hi).min(1))
    reach[~fin] = -np.inf
    return np.argsort(reach, kind="stable"), lo, hi, 1e-12 * scale


def _grid(knots, a: float, b: float, per_span: int, n_min: int, n_max: int) -> np.ndarray:
    """Grid parameters over [a, b]: ``per_span`` per knot span inside it, clipped to [n_min, n_max]."""
    spans = max(1, int(np.sum(np.diff(np.unique(np.clip(knots, a, b))) > 0)))
    return np.linspace(a, b, int(np.clip(per_span * spans + 1, n_min, n_max)))


def _inside_loops(loops: list, gu: np.ndarray, gv: np.ndarray) -> np.ndarray:
    """(len(gu), len(gv)) bool: grid points inside the closed UV polygons ``loops`` (even-odd)."""
    A = np.concatenate(loops)
    B = np.concatenate([np.roll(l, -1, axis=0) for l in loops])
    # crossings of every polygon edge with every grid row v = gv[j] (half-open rule)
    cross = (A[:, 1, None] <= gv[None]) != (B[:, 1, None] <= gv[None])  # (M, nv)
    e, j = np.nonzero(cross)
    dv = B[e, 1] - A[e, 1]
    uc = A[e, 0] + (gv[j] - A[e, 1]) * (B[e, 0] - A[e, 0]) / dv
    # one sorted key per crossing: row j, then u (rows kept apart by a stride of 4)
    w = max(float(gu[-1] - gu[0]), 1e-300)
    keys = np.sort(4.0 * j + 1.0 + np.clip((uc - gu[0]) / w, -0.5, 1.5))
    pk = 4.0 * np.arange(len(gv))[None, :] + 1.0 + ((gu - gu[0]) / w)[:, None]  # (nu, nv)
    before = np.searchsorted(keys, pk) - np.searchsorted(keys, 4.0 * np.arange(len(gv)))[None, :]
    return (before % 2) == 1
