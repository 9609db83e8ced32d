"""The compact ``.nmpack`` (schema ``nmcompile.pack`` 2.0): every quantization of the pack, in one place.

A 1.1 pack stored the Seam Graph as the seamgraph stage computed it: float64
positions, UV and errors, int64 indices. On the wheel rim those were 80 % of
the file. Schema 2.0 stores the same content smaller; :func:`read_pack`
gives every reader (``nmcompile check`` / ``info`` / ``export``, the
previewer) the 1.1 layout back, so nothing downstream of the file changes:

- Seam Graph positions: integers on a grid of ``position_step_mm``, the
  largest power of two <= ``chord_tol_mm * POSITION_STEP_OF_TOL`` (1/64).
  Each point is within ``sqrt(3) / 2`` steps (``chord_tol / 74``) of its
  float64 position. There is one grid point per Seam Graph point, so the
  patches sharing a point still share it exactly (welding by position
  stays exact). A power of two keeps ``origin + q * step`` exact in float64.
- UV: integers on a grid per patch, ``2^k`` parameter units from the low
  corner of the patch's domain. ``k`` (``uv_step_log2``) starts from the
  largest partial derivative on a 17 x 17 grid (times ``UV_SPEED_MARGIN``)
  and is then refined until the surface point moves by at most
  ``chord_tol * UV_MOVE_OF_TOL`` (1/64) at every stored UV (measured, not
  estimated) and no two distinct neighbouring UV of a seam side fall onto
  one grid point (the previewer's constrained Delaunay needs them distinct).
  The grid is also never coarser than 2^-20 of the domain's width: the
  previewer triangulates in UV, and the 3D budget alone let nearly touching
  loops of coarse cuts cross there (a measured bound, not a proof: see
  ``UV_MIN_STEPS_LOG2``).
- Positions and UV are stored as differences of consecutive rows (points
  are numbered along their chains, UV rows follow the chains), zigzag coded
  into uint32 so that small steps of either sign have zero high bytes, and
  chunked per column (``chunk_columns`` in the schema); byte shuffle and gzip
  come from the artifact layer. About 6x smaller than the float64 values.
- Errors (``points/error``, ``patches/vanish_error``) float32, rounded *up* to
  ``ERROR_MANTISSA_BITS`` (10) mantissa bits. Rounding with any
  non-decreasing map keeps every comparison the cut makes (``err > e``,
  ``err <= bound``) equal to a comparison of the float64 errors with a
  slightly lower threshold, so a cut at error ``e`` is exactly the 1.1 cut
  at some error in ``[e / (1 + 2^-10), e]``: never coarser than asked, the
  same points on both sides of every seam.
- Sewing gaps float32 rounded up (they only widen check tolerances); loop
  rows, point ids and parents int32 (the schema's CSR offsets stay int64).
- ``atlas/table`` is not stored: it is a formula (``sae.normal_table``).
  ``seamgraph/patches`` face ids, instances, orientation flags and domains
  are stored only where they differ from ``patches/`` (the pack stage makes
  them equal).

Example::

    art = read_pack("car.nmpack")              # any 1.x or 2.x pack, 1.1 layout
    art.groups["seamgraph/points"]["position"]  # float64 (N, 3), mm
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .artifact import Artifact, ArtifactError, read_artifact

__all__ = ["POSITION_STEP_OF_TOL", "UV_MOVE_OF_TOL", "ERROR_MANTISSA_BITS", "COMPACT_MAJOR", "encode", "decode",
           "read_pack", "round_up_float32", "position_grid"]

#: the position grid step is the largest power of two <= chord_tol times this
POSITION_STEP_OF_TOL = 1.0 / 64
#: UV quantization may move the surface point by at most chord_tol times this (measured per stored UV)
UV_MOVE_OF_TOL = 1.0 / 64
#: the starting UV step takes the grid's largest derivative times this (speed between samples)
UV_SPEED_MARGIN = 2.0
UV_SPEED_SAMPLES = 17
#: halvings of a patch's UV step allowed after the starting guess (each one bit more per UV)
UV_REFINE_ROUNDS = 12
#: a UV grid is never coarser than the domain's width times 2^-this, whatever the 3D budget allows:
#: the previewer triangulates in UV, and loops that nearly touch there must keep their topology
#: (2^-12 let coarse cuts of the wheel rim cross: 21-43 non-manifold welded edges; 2^-20 none, 5 % more bytes)
UV_MIN_STEPS_LOG2 = 20
#: mantissa bits kept of the errors (rounded up): the cut's threshold moves by at most 2^-10 relative
ERROR_MANTISSA_BITS = 10
#: grid coordinates stay within +-2^29 of the origin, so row differences fit zigzag uint32
Q_BITS = 29
#: bounds of uv_step_log2 a reader accepts (float64 spans 2^-1074 .. 2^1023; parameters need far less)
K_RANGE = (-100, 60)
#: packs of this major version and later are stored compactly
COMPACT_MAJOR = 2

ERROR_KEYS = (("seamgraph/points", "error"), ("seamgraph/patches", "vanish_error"))
# seamgraph/patches datasets that repeat patches/ (stored only where they differ)
SHARED_PATCH_KEYS = ("face_id", "instance", "reversed", "two_sided", "domain")
# int64 in the 1.1 layout, int32 in 2.0
INDEX_KEYS = (("seamgraph/loops", "row"), ("seamgraph/loops", "row_point"), ("seamgraph/points", "parent"),
              ("seamgraph/chains", "point"))
STEP_ATTR = "seamgraph/points/position_step_mm"
ORIGIN_ATTR = "seamgraph/points/position_origin_mm"


# --------------------------------------------------------------------------
# numbers


def round_up_float32(x, mantissa_bits: int = 23) -> np.ndarray:
    """float32 values >= ``x`` (float64), with at most ``mantissa_bits`` mantissa bits; inf and NaN kept.
    Non-decreasing in ``x``, so comparisons between the values keep their order."""
    x = np.asarray(x, np.float64)
    with np.errstate(over="ignore"):
        y = x.astype(np.float32)
    y = np.where(y < x, np.nextafter(y, np.float32(np.inf)), y).astype(np.float32)
    drop = 23 - int(mantissa_bits)
    if drop > 0:
        bits = y.view(np.uint32).copy()
        mask = np.uint32((1 << drop) - 1)
        finite = np.isfinite(y)
        up = finite & (y > 0)  # magnitude up; for negatives, magnitude down is up
        bits[up] = (bits[up] + mask) & ~mask
        down = finite & (y < 0)
        bits[down] &= ~mask
        y = bits.view(np.float32)
    return y


def _zigzag_deltas(q: np.ndarray) -> np.ndarray:
    """(n, k) int64 grid coordinates -> uint32 zigzag-coded differences of consecutive rows."""
    d = np.diff(q, axis=0, prepend=np.zeros((1,) + q.shape[1:], np.int64))
    if d.size and np.abs(d).max() >= 2 ** 31:  # guarded by Q_BITS; a bug if it happens
        raise ValueError("pack: grid coordinate steps beyond 2^31")
    return ((d << 1) ^ (d >> 63)).astype(np.uint32)


def _undo_zigzag_deltas(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z).astype(np.int64)
    return np.cumsum((z >> 1) ^ -(z & 1), axis=0)


def position_grid(position: np.ndarray, chord_tol: float) -> tuple[float, np.ndarray]:
    """(step, origin (3,)) of the position grid: step the largest power of two <= chord_tol / 64,
    coarser only where the points span more than 2^30 steps (far below float32 resolution
    of the control points then); origin the box centre, on the grid."""
    if not (math.isfinite(chord_tol) and chord_tol > 0):
        from .errors import BadInputError

        raise BadInputError(f"pack: chord_tol_mm {chord_tol!r} is not a positive number")
    k = math.floor(math.log2(chord_tol * POSITION_STEP_OF_TOL))
    if not len(position):
        return 2.0 ** k, np.zeros(3)
    lo, hi = position.min(0), position.max(0)
    span = float((hi - lo).max())
    if span > 0:
        k = max(k, math.ceil(math.log2(span)) - (Q_BITS + 1))
    step = 2.0 ** k
    return step, np.rint(0.5 * (lo + hi) / step) * step


def _uv_grid(uv, corner, k, top):
    """(q int64, dequantized uv) of UV rows on grids 2^k from ``corner`` (per row); a UV at or
    below the domain's ``top`` stays there (one step down rather than past the knot span,
    where the surface would be extrapolated)."""
    h = np.ldexp(1.0, np.asarray(k).astype(np.int32))
    q = np.rint((uv - corner) / h).astype(np.int64)
    q -= (corner + q * h > top) & (uv <= top)
    return q, corner + q * h


def uv_step_log2(uv, row_patch, incidence_of_row, domain, geometry, chord_tol) -> np.ndarray:
    """(P, 2) int8: each patch's UV grid step exponents (see the module notes)."""
    from .nurbs import surface_derivs_grid, surface_points

    P = len(domain)
    budget = chord_tol * UV_MOVE_OF_TOL
    width = np.maximum(domain[:, [1, 3]] - domain[:, [0, 2]], 0.0)
    corner, top = domain[:, [0, 2]], domain[:, [1, 3]]
    order = np.argsort(row_patch, kind="stable")
    bounds = np.searchsorted(row_patch[order], np.arange(P + 1))
    # the q range: |uv - corner| / 2^k <= 2^Q_BITS
    reach = np.maximum(width, 0.0)
    if len(uv):
        far = np.zeros((P, 2))
        np.maximum.at(far, row_patch, np.abs(uv - corner[row_patch]))
        reach = np.maximum(reach, far)
    with np.errstate(divide="ignore"):
        k_low = np.ceil(np.log2(reach)) - Q_BITS
    k_low = np.clip(np.nan_to_num(k_low, nan=K_RANGE[0], neginf=K_RANGE[0]), *K_RANGE)
    k = np.zeros((P, 2))
    exact = {}
    for i in range(P):
        d = domain[i]
        s = geometry.surface(i)
        D = surface_derivs_grid(s, np.linspace(d[0], d[1], UV_SPEED_SAMPLES),
                                np.linspace(d[2], d[3], UV_SPEED_SAMPLES), 1)
        speed = np.array([np.linalg.norm(D[1, 0], axis=-1).max(), np.linalg.norm(D[0, 1], axis=-1).max()])
        speed = np.nan_to_num(speed, nan=np.inf) * UV_SPEED_MARGIN
        # half the budget per direction: the moves in u and in v add up
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.minimum(0.5 * budget / speed, width[i] * 2.0 ** -UV_MIN_STEPS_LOG2)
            k[i] = np.floor(np.log2(h))
        rows = order[bounds[i]:bounds[i + 1]]
        if len(rows):
            exact[i] = (s, rows, surface_points(s, uv[rows, 0], uv[rows, 1]))
    k = np.maximum(np.clip(np.nan_to_num(k, nan=K_RANGE[0], neginf=K_RANGE[0], posinf=K_RANGE[1]), *K_RANGE),
                   k_low)
    # refine where the measured move is over budget or neighbouring UV merge
    same_side = incidence_of_row[1:] == incidence_of_row[:-1]
    distinct = same_side & np.any(uv[1:] != uv[:-1], axis=1)
    todo = list(exact)
    for _ in range(UV_REFINE_ROUNDS + 1):
        _, back = _uv_grid(uv, corner[row_patch], k[row_patch], top[row_patch])
        bad = np.zeros(P, bool)
        merged = distinct & np.all(back[1:] == back[:-1], axis=1)
        bad[row_patch[1:][merged]] = True
        for i in todo:
            s, rows, xyz = exact[i]
            moved = np.linalg.norm(surface_points(s, back[rows, 0], back[rows, 1]) - xyz, axis=1)
            bad[i] |= not bool(np.all(moved <= budget))
        bad &= np.all(k > k_low, axis=1)
        if not bad.any():
            break
        k[bad] -= 1
        todo = [i for i in np.nonzero(bad)[0] if i in exact]
    return k.astype(np.int8)


# --------------------------------------------------------------------------
# 1.1 layout <-> 2.0 layout


def encode(groups: dict, chord_tol: float, geometry) -> tuple[dict, dict]:
    """The 2.0 groups and their codec attributes (``{"group/attr": value}``) of a pack in the
    1.1 layout; ``geometry`` (``model.Patches``) gives the surfaces the UV grids are measured on."""
    out = {g: dict(v) for g, v in groups.items()}
    p, sp = groups["patches"], out["seamgraph/patches"]
    out["atlas"] = {k: v for k, v in groups["atlas"].items() if k != "table"}
    for k in SHARED_PATCH_KEYS:
        if k in sp and np.shape(sp[k]) == np.shape(p[k]) and np.array_equal(sp[k], p[k]):
            del sp[k]
    for g, name in ERROR_KEYS:
        out[g][name] = round_up_float32(groups[g][name], ERROR_MANTISSA_BITS)
    inc = out["seamgraph/incidences"]
    inc["gap_mm"] = round_up_float32(inc["gap_mm"])
    pts = out["seamgraph/points"]
    position = np.asarray(pts.pop("position"), np.float64)
    step, origin = position_grid(position, chord_tol)
    pts["position_delta"] = _zigzag_deltas(np.rint((position - origin) / step).astype(np.int64).reshape(-1, 3))
    uv = np.asarray(inc.pop("uv"), np.float64).reshape(-1, 2)
    domain = np.asarray(groups["seamgraph/patches"]["domain"], np.float64).reshape(-1, 4)
    incidence = np.repeat(np.arange(len(inc["patch"])), np.diff(inc["uv_offsets"]))
    row_patch = np.asarray(inc["patch"], np.int64)[incidence]
    k = uv_step_log2(uv, row_patch, incidence, domain, geometry, chord_tol)
    sp["uv_step_log2"] = k
    q, _ = _uv_grid(uv, domain[row_patch][:, [0, 2]], k[row_patch], domain[row_patch][:, [1, 3]])
    inc["uv_delta"] = _zigzag_deltas(q)
    return out, {STEP_ATTR: float(step), ORIGIN_ATTR: [float(x) for x in origin]}


def decode(groups: dict, attrs: dict, version: str) -> tuple[dict, list[str]]:
    """(groups in the 1.1 layout, problems) of a pack's groups as ``read_artifact`` returns
    them; 1.x groups come back as they are. A problem is one line naming the dataset."""
    if int(str(version).split(".")[0]) < COMPACT_MAJOR:
        return groups, []
    from .sae import normal_table

    problems: list[str] = []
    out = {g: dict(v) for g, v in groups.items()}
    p, sp = out["patches"], out["seamgraph/patches"]
    for k in SHARED_PATCH_KEYS:
        if k not in sp:
            sp[k] = np.array(p[k])
    out["atlas"]["table"] = normal_table()
    for g, name in ERROR_KEYS + (("seamgraph/incidences", "gap_mm"),):
        out[g][name] = np.asarray(out[g][name], np.float64)
    for g, name in INDEX_KEYS:
        out[g][name] = np.asarray(out[g][name], np.int64)
    step, origin = attrs.get(STEP_ATTR), attrs.get(ORIGIN_ATTR)
    if not (isinstance(step, float) and math.isfinite(step) and step > 0):
        problems.append(f"{_attr(STEP_ATTR)}: not a positive number ({step!r:.40})")
    elif not (isinstance(origin, list) and len(origin) == 3
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in origin)):
        problems.append(f"{_attr(ORIGIN_ATTR)}: not three finite numbers ({origin!r:.60})")
    pts = out["seamgraph/points"]
    delta = pts.pop("position_delta")
    if not problems:
        pts["position"] = np.asarray(origin, np.float64) + _undo_zigzag_deltas(delta).reshape(-1, 3) * step
    inc = out["seamgraph/incidences"]
    z = inc.pop("uv_delta")
    k = np.asarray(sp["uv_step_log2"], np.int64)
    if k.size and ((k < K_RANGE[0]) | (k > K_RANGE[1])).any():
        n = int(((k < K_RANGE[0]) | (k > K_RANGE[1])).any(axis=1).sum())
        problems.append(f"seamgraph/patches/uv_step_log2: {n} rows outside {K_RANGE[0]}..{K_RANGE[1]}")
    if problems:
        return out, problems
    SP = len(k)
    # an incidence's patch out of range is the numeric checks' to report: decode it with any grid
    inc_patch = np.clip(np.asarray(inc["patch"], np.int64), 0, max(SP - 1, 0))
    row_patch = np.repeat(inc_patch, np.diff(inc["uv_offsets"]))
    if SP:
        corner = np.asarray(sp["domain"], np.float64)[row_patch][:, [0, 2]]
        inc["uv"] = corner + _undo_zigzag_deltas(z).reshape(-1, 2) * np.ldexp(1.0, k[row_patch].astype(np.int32))
    else:
        inc["uv"] = np.zeros((len(z), 2))
    sp.pop("uv_step_log2")
    return out, problems


def _attr(key: str) -> str:
    g, _, n = key.rpartition("/")
    return f"{g}/@{n}"


def read_pack(path) -> Artifact:
    """Read and validate an ``.nmpack`` of any known version (``artifact.read_artifact``) and
    give its groups in the 1.1 layout (:func:`decode`); ``ArtifactError`` (one line, naming the
    file) for a bad file or a version this build does not read. The codec's own attributes
    (the position grid) are left out of ``attrs``, as the 1.1 layout has none."""
    art = read_artifact(path, schema="nmcompile.pack")
    groups, problems = decode(art.groups, art.attrs, art.version)
    if problems:
        raise ArtifactError.from_problems(art.path, problems)
    attrs = {k: v for k, v in art.attrs.items() if k not in (STEP_ATTR, ORIGIN_ATTR)}
    return dataclasses.replace(art, groups=groups, attrs=attrs)
