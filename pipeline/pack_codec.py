"""The compact ``.nmpack`` (schema ``nmcompile.pack`` 2.x): every quantization of the pack, in one place.

A 1.1 pack stored the Seam Graph as the seamgraph stage computed it: float64
positions, UV and errors, int64 indices. On the wheel rim those were 80 % of
the file. Schema 2.0 stores the same content smaller, 2.1 the control points
too, 2.3 (what :func:`encode` writes, :data:`VERSION`) everything else that
was plain numbers; :func:`read_pack` gives every reader (``nmcompile check``
/ ``info`` / ``export``, the previewer) the 1.1 layout back from any of them,
so nothing downstream of the file changes:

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
- Control points (2.1; 2.0 stored them float32, as 1.1): x, y, z on a grid
  of ``patches/@pole_step_mm``, a power of two <= ``chord_tol / 64`` chosen
  as the Seam Graph's (:func:`position_grid`, its own origin; coarser only
  past 2^28 steps of span), so each pole is within ``sqrt(3) / 2`` steps of
  its float32 value. The weights are kept exactly (float32), so a point of
  the rational surface, ``sum(N_i w_i P_i) / sum(N_i w_i)`` with
  non-negative coefficients summing to 1, moves by at most the largest pole
  displacement: ``sqrt(3) / 2`` steps, ``chord_tol / 74`` (measured on 33 x
  33 samples of every patch: 0.56-0.83 steps on the four benchmark models).
  That is inside the error budget of what is drawn: the seams are the Seam
  Graph's points, stored and drawn exactly (crack-free whatever the
  surface does), and only interior surface points move, by <=
  ``chord_tol / 74``. Bounding spheres and normal cones (``pack``) and the
  UV grids (:func:`uv_step_log2`) are computed from the decoded control
  points, so they hold for the quantized surface. Texture coordinates
  (s, t: ``s = x / (W - 1)`` of the patch texture's texels, ``atlas_rect``
  W x H) on a grid of ``2^-(TEX_TEXEL_BITS + ceil(log2(W - 1)))`` (resp. H),
  the largest power of two <= 2^-10 texel (2.1 and 2.2: 2^-12): t(u, v)
  moves by <= ``sqrt(2)/2 * 2^-10`` = 6.9e-4 texel, well below the texture
  fit's own RMS error (0.02 texel on the car body; the 2 bits fewer saved
  6 KB of its 211 KB). Each patch's integer net is stored as parallelogram
  residuals ``q[i, j] - q[i-1, j] - q[i, j-1] + q[i-1, j-1]`` (first row and
  column: differences; the first pole from the previous patch's first),
  zigzag uint32, chunked per column: a smooth net leaves small residuals
  (race car nose: 207 KB of float32 control points -> 74 KB). Decoded as
  float32 (the 1.1 ``control_points``; exact below 2^24 steps).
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
- 2.3 (:func:`compact_2_3` / :func:`expand_2_3`): CSR offsets as counts,
  the integer index sequences (:data:`DELTA_KEYS`) as zigzag-coded
  differences (both: small numbers where offsets and point ids grow
  steadily); what the rest of the pack implies (:data:`DERIVED`: loop
  rows' points, loops' and incidences' patches, outer loops, graph
  vertices, chain-end rows, rational flags, knot and pole counts) only
  where it differs from that; the domain XOR its knot range; the atlas
  normals as a lossless code of their float16 bits
  (:func:`encode_normals`) and the index map not at all (``sae.quantize``
  of those normals, which is how the atlas stage makes it); bounding
  spheres, normal cones and SAE float32, each rounded so that it still
  holds what the float64 value held (:func:`round_up_spheres`,
  :func:`round_up_cones`); texture coordinates 2 bits coarser (above). The
  schema's ``gzip_level`` is 9, and the artifact layer's HDF5 headers are
  minimized. 2.2 -> 2.3 on the same build: car body 309,682 -> 201,899
  bytes, pcb 92,588 -> 45,192, filleted part 67,870 -> 40,510.

Contributor notes (2.3): HDF5's own metadata was 26 KB of each small pack,
more than half of the filleted part, so the container changes came first
(``artifact``'s notes), then fewer datasets (each costs about 225 bytes of
headers and index). Measured and not taken: recomputing the bounding
spheres on reading (exact, but 0.23 s per read of the car body against
0.04 s for the whole decode); compact link storage in groups (no gain once
headers are minimized); lossy atlas normals (the lossless code already
took 70 -> 53 KB on the car body, and every shading figure would move).

Example::

    art = read_pack("car.nmpack")              # any 1.x or 2.x pack, 1.1 layout
    art.groups["seamgraph/points"]["position"]  # float64 (N, 3), mm
    art.groups["patches"]["control_points"]     # float32 (NP, 5): x, y, z, s, t
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .artifact import Artifact, ArtifactError, read_artifact

__all__ = ["POSITION_STEP_OF_TOL", "UV_MOVE_OF_TOL", "ERROR_MANTISSA_BITS", "TEX_TEXEL_BITS", "COMPACT_MAJOR",
           "VERSION", "encode", "decode", "layout_1_1", "read_pack", "round_up_float32", "position_grid",
           "tex_step_log2"]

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
#: the layout :func:`encode` writes (2.0 packs, float32 control points, 2.1 packs, without
#: instances/transform and part, and 2.2 packs, without 2.3's codes, still decode)
VERSION = "2.3"
#: texture coordinates of the control points on a grid of 2^-this texel of the patch's texture (2.3;
#: 2^-10 texel moves t(u, v) by <= 6.9e-4 texel, against the texture fit's RMS error of ~0.02 texel)
TEX_TEXEL_BITS = 10
#: the same for 2.1 and 2.2 packs
TEX_TEXEL_BITS_2_1 = 12

ERROR_KEYS = (("seamgraph/points", "error"), ("seamgraph/patches", "vanish_error"))
# seamgraph/patches datasets that repeat patches/ (stored only where they differ)
SHARED_PATCH_KEYS = ("face_id", "instance", "reversed", "two_sided", "domain")
# int64 in the 1.1 layout, int32 in 2.0
INDEX_KEYS = (("seamgraph/loops", "row"), ("seamgraph/loops", "row_point"), ("seamgraph/points", "parent"),
              ("seamgraph/chains", "point"))
# what 2.2 adds to the 1.1 layout (decoded as they are; a 1.x writer leaves them out)
ADDED_2_2 = (("instances", "transform"), ("instances", "part"))
# 2.3: integer sequences stored as zigzag-coded differences (``<name>_delta``)
DELTA_KEYS = (("patches", "face_id"), ("seamgraph/chains", "point"), ("seamgraph/loops", "row"),
              ("seamgraph/loops", "patch"), ("seamgraph/incidences", "chain"),
              ("seamgraph/incidences", "loop"), ("seamgraph/incidences", "patch"), ("seamgraph/points", "parent"))
# 2.3: CSR offsets stored as counts (``<base>_counts`` for ``<base>_offsets``)
COUNT_KEYS = (("patches", "knots_u_offsets"), ("patches", "knots_v_offsets"), ("patches", "poles_offsets"),
              ("seamgraph/chains", "point_offsets"), ("seamgraph/loops", "row_offsets"),
              ("seamgraph/incidences", "uv_offsets"), ("seamgraph/patches", "loop_offsets"))
STEP_ATTR = "seamgraph/points/position_step_mm"
ORIGIN_ATTR = "seamgraph/points/position_origin_mm"
POLE_STEP_ATTR = "patches/pole_step_mm"
POLE_ORIGIN_ATTR = "patches/pole_origin_mm"
CODEC_ATTRS = (STEP_ATTR, ORIGIN_ATTR, POLE_STEP_ATTR, POLE_ORIGIN_ATTR)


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


def _zigzag(d: np.ndarray) -> np.ndarray:
    """int64 differences -> uint32, small magnitudes of either sign small: (d << 1) ^ (d >> 63)."""
    if d.size and np.abs(d).max() >= 2 ** 31:  # guarded by Q_BITS; a bug if it happens
        raise ValueError("pack: grid coordinate steps beyond 2^31")
    return ((d << 1) ^ (d >> 63)).astype(np.uint32)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z).astype(np.int64)
    return (z >> 1) ^ -(z & 1)


def _zigzag_deltas(q: np.ndarray) -> np.ndarray:
    """(n, k) int64 grid coordinates -> uint32 zigzag-coded differences of consecutive rows."""
    return _zigzag(np.diff(q, axis=0, prepend=np.zeros((1,) + q.shape[1:], np.int64)))


def _undo_zigzag_deltas(z: np.ndarray) -> np.ndarray:
    return np.cumsum(_unzigzag(z), axis=0)


def _nets(offsets, n_poles_v):
    """Per patch: (first pole, rows, poles per row) of its control-point net; a net whose size is
    not a multiple of n_poles_v (a damaged pack: the numeric checks name it) is taken as one row."""
    off = np.asarray(offsets, np.int64)
    counts = np.diff(off)
    nv = np.zeros(len(counts), np.int64)
    given = np.asarray(n_poles_v, np.int64)[:len(counts)]
    nv[:len(given)] = given
    whole = (nv > 0) & (counts % np.maximum(nv, 1) == 0)
    cols = np.where(whole, nv, np.maximum(counts, 1))
    return off[:-1], counts // cols, cols


def _by_shape(offsets, n_poles_v):
    """(first poles of the non-empty nets, [(index (k, rows * cols) of their poles, rows, cols), ...]
    per net shape): the nets of one shape go through numpy together."""
    start, rows, cols = _nets(offsets, n_poles_v)
    full = rows * cols > 0
    groups = []
    for nr, nc in sorted(set(zip(rows[full].tolist(), cols[full].tolist()))):
        sel = full & (rows == nr) & (cols == nc)
        groups.append((start[sel][:, None] + np.arange(nr * nc), nr, nc))
    return start[full], groups


def _net_residuals(q: np.ndarray, offsets, n_poles_v) -> np.ndarray:
    """(NP, k) int64 grid coordinates of control points -> uint32 zigzag-coded residuals: in each
    patch's net (row-major, n_poles_v per row) the parallelogram prediction
    q[i-1, j] + q[i, j-1] - q[i-1, j-1] subtracted (the first row and column: the previous pole),
    the net's first pole from the previous net's first pole (the first from 0)."""
    q = np.asarray(q, np.int64)
    r = np.zeros_like(q)
    firsts, groups = _by_shape(offsets, n_poles_v)
    for index, nr, nc in groups:
        g = q[index].reshape(len(index), nr, nc, -1)
        r[index] = np.diff(np.diff(g, axis=1, prepend=0), axis=2, prepend=0).reshape(len(index), nr * nc, -1)
    if len(firsts):
        r[firsts[1:]] -= q[firsts[:-1]]
    return _zigzag(r)


def _undo_net_residuals(z: np.ndarray, offsets, n_poles_v) -> np.ndarray:
    r = _unzigzag(z)
    q = np.zeros_like(r)
    firsts, groups = _by_shape(offsets, n_poles_v)
    if len(firsts):
        r[firsts] = np.cumsum(r[firsts], axis=0)  # each net's first pole
    for index, nr, nc in groups:
        d = r[index].reshape(len(index), nr, nc, -1)
        q[index] = np.cumsum(np.cumsum(d, axis=2), axis=1).reshape(len(index), nr * nc, -1)
    return q


def tex_step_log2(rect, texel_bits: int = TEX_TEXEL_BITS) -> np.ndarray:
    """(P, 2) int64: each patch's grid of texture coordinates (s, t) is 2^k units of s and t, the
    largest power of two <= 2^-TEX_TEXEL_BITS texel of its texture (s = x / (W - 1), t = y / (H - 1),
    ``atlas_rect`` width W, height H): k = -TEX_TEXEL_BITS - ceil(log2(max(W - 1, 1)))."""
    scale = np.maximum(np.asarray(rect, np.int64).reshape(-1, 4)[:, 2:4] - 1, 1)  # texels per unit
    return np.array([-texel_bits - (int(x) - 1).bit_length() for x in scale.ravel()], np.int64).reshape(-1, 2)


def _tex_steps(rect, offsets, texel_bits: int = TEX_TEXEL_BITS) -> np.ndarray:
    """(NP, 2) grid steps of the control points' texture coordinates."""
    k = np.clip(tex_step_log2(rect, texel_bits), -1000, 0).astype(np.int32)
    counts = np.diff(np.asarray(offsets, np.int64))
    if len(k) != len(counts):  # a damaged pack (the numeric checks name it): any grid decodes
        k = np.resize(k, (len(counts), 2)) if len(k) else np.zeros((len(counts), 2), np.int32)
    return np.ldexp(1.0, np.repeat(k, counts, axis=0))


def encode_control_points(p: dict, chord_tol: float) -> tuple[np.ndarray, float, np.ndarray]:
    """(control_points_delta (NP, 5) uint32, pole step, pole origin) of the patches' 5D control
    points (see the module notes)."""
    from .errors import BadInputError

    cp = np.asarray(p["control_points"], np.float64).reshape(-1, 5)
    if not np.all(np.isfinite(cp)):
        raise BadInputError("pack: control points that are not finite numbers")
    off, nv = p["poles_offsets"], p["n_poles_v"]
    step, origin = position_grid(cp[:, :3], chord_tol, span_bits=Q_BITS - 1)
    tex = np.rint(cp[:, 3:5] / _tex_steps(p["atlas_rect"], off))
    if tex.size and np.abs(tex).max() > 2.0 ** (Q_BITS - 1):
        raise BadInputError("pack: texture control points far outside their patch's texture "
                            f"(|s| or |t| up to {np.abs(cp[:, 3:5]).max():.3g})")
    q = np.column_stack([np.rint((cp[:, :3] - origin) / step), tex]).astype(np.int64)
    return _net_residuals(q, off, nv), step, origin


def decode_control_points(z, rect, offsets, n_poles_v, step, origin, texel_bits: int = TEX_TEXEL_BITS) -> np.ndarray:
    """(NP, 5) float32 control points of a 2.1+ pack's ``control_points_delta`` (``texel_bits``: 12 for
    2.1 and 2.2 packs)."""
    q = _undo_net_residuals(np.asarray(z).reshape(-1, 5), offsets, n_poles_v)
    out = np.empty((len(q), 5), np.float32)
    out[:, :3] = np.asarray(origin, np.float64) + q[:, :3] * step
    out[:, 3:] = q[:, 3:] * _tex_steps(rect, offsets, texel_bits)
    return out


def position_grid(position: np.ndarray, chord_tol: float, span_bits: int = Q_BITS + 1) -> tuple[float, np.ndarray]:
    """(step, origin (3,)) of the position grid: step the largest power of two <= chord_tol / 64,
    coarser only where the points span more than 2^span_bits steps (2^30: far below float32
    resolution of the control points then); origin the box centre, on the grid."""
    if not (math.isfinite(chord_tol) and chord_tol > 0):
        from .errors import BadInputError

        raise BadInputError(f"pack: chord_tol_mm {chord_tol!r} is not a positive number")
    k = math.floor(math.log2(chord_tol * POSITION_STEP_OF_TOL))
    if not len(position):
        return 2.0 ** k, np.zeros(3)
    lo, hi = position.min(0), position.max(0)
    span = float((hi - lo).max())
    if span > 0:
        k = max(k, math.ceil(math.log2(span)) - span_bits)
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
    """(P, 2) int8: each patch's UV grid step exponents (see the module notes). ``geometry``: the
    patches (``model.Patches``), evaluated all at once (``nurbs.csr_derivs_grids``, ``csr_points``)."""
    from .nurbs import csr_derivs_grids, csr_points, linspaces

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
    if not P:
        return np.zeros((0, 2), np.int8)
    arrays = geometry.kernel_arrays()
    n = UV_SPEED_SAMPLES
    off = np.arange(P + 1, dtype=np.int64) * n
    D, _ = csr_derivs_grids(arrays, np.arange(P), linspaces(domain[:, 0], domain[:, 1], n).ravel(), off,
                            linspaces(domain[:, 2], domain[:, 3], n).ravel(), off, 1)
    speed = np.column_stack([np.linalg.norm(D[1, 0].reshape(P, n * n, 3), axis=-1).max(1),
                             np.linalg.norm(D[0, 1].reshape(P, n * n, 3), axis=-1).max(1)])
    speed = np.nan_to_num(speed, nan=np.inf) * UV_SPEED_MARGIN
    # half the budget per direction: the moves in u and in v add up
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.floor(np.log2(np.minimum(0.5 * budget / speed, width * 2.0 ** -UV_MIN_STEPS_LOG2)))
    k = np.maximum(np.clip(np.nan_to_num(k, nan=K_RANGE[0], neginf=K_RANGE[0], posinf=K_RANGE[1]), *K_RANGE),
                   k_low)
    # each patch's rows (sorted by patch) and their exact points on the drawn surface
    rows = order
    owner = row_patch[rows]
    has = np.flatnonzero(np.diff(bounds) > 0)
    xyz = csr_points(arrays, has, uv[rows, 0], uv[rows, 1], bounds[np.append(has, has[-1] + 1)] if len(has) else
                     np.zeros(1, np.int64))
    # refine where the measured move is over budget or neighbouring UV merge
    same_side = incidence_of_row[1:] == incidence_of_row[:-1]
    distinct = same_side & np.any(uv[1:] != uv[:-1], axis=1)
    todo = has
    for _ in range(UV_REFINE_ROUNDS + 1):
        _, back = _uv_grid(uv, corner[row_patch], k[row_patch], top[row_patch])
        bad = np.zeros(P, bool)
        merged = distinct & np.all(back[1:] == back[:-1], axis=1)
        bad[row_patch[1:][merged]] = True
        sel = np.isin(owner, todo)  # the rows of the patches still to check, in patch order
        if sel.any():
            seg = np.searchsorted(owner[sel], todo)
            moved = np.linalg.norm(csr_points(arrays, todo, back[rows[sel], 0], back[rows[sel], 1],
                                              np.append(seg, sel.sum())) - xyz[sel], axis=1)
            bad[owner[sel][~(moved <= budget)]] = True
        bad &= np.all(k > k_low, axis=1)
        if not bad.any():
            break
        k[bad] -= 1
        todo = np.flatnonzero(bad & (np.diff(bounds) > 0))
    return k.astype(np.int8)


# --------------------------------------------------------------------------
# 1.1 layout <-> 2.0 layout


def encode(groups: dict, chord_tol: float, geometry=None) -> tuple[dict, dict]:
    """The compact groups (layout :data:`VERSION`) and their codec attributes (``{"group/attr": value}``)
    of a pack in the 1.1 layout. The UV grids are measured on the surfaces a reader draws: the
    patches' decoded (quantized) control points (``geometry`` is not needed any more; ignored)."""
    from .model import Patches

    out = {g: dict(v) for g, v in groups.items()}
    p, sp = groups["patches"], out["seamgraph/patches"]
    cp_delta, pole_step, pole_origin = encode_control_points(p, chord_tol)
    drawn = Patches(dict(p, control_points=decode_control_points(cp_delta, p["atlas_rect"], p["poles_offsets"],
                                                                 p["n_poles_v"], pole_step, pole_origin)))
    op = out["patches"]
    del op["control_points"]
    op["control_points_delta"] = cp_delta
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
    k = uv_step_log2(uv, row_patch, incidence, domain, drawn, chord_tol)
    sp["uv_step_log2"] = k
    q, _ = _uv_grid(uv, domain[row_patch][:, [0, 2]], k[row_patch], domain[row_patch][:, [1, 3]])
    inc["uv_delta"] = _zigzag_deltas(q)
    return compact_2_3(out), {STEP_ATTR: float(step), ORIGIN_ATTR: [float(x) for x in origin],
                 POLE_STEP_ATTR: float(pole_step), POLE_ORIGIN_ATTR: [float(x) for x in pole_origin]}


def _grid_attrs(attrs: dict, step_key: str, origin_key: str, problems: list):
    """(step, origin) of a grid's codec attributes, or None with a problem appended."""
    step, origin = attrs.get(step_key), attrs.get(origin_key)
    if not (isinstance(step, float) and math.isfinite(step) and step > 0):
        problems.append(f"{_attr(step_key)}: not a positive number ({step!r:.40})")
    elif not (isinstance(origin, list) and len(origin) == 3
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in origin)):
        problems.append(f"{_attr(origin_key)}: not three finite numbers ({origin!r:.60})")
    else:
        return step, np.asarray(origin, np.float64)
    return None


def _k_problems(k: np.ndarray, label: str) -> list[str]:
    bad = (k < K_RANGE[0]) | (k > K_RANGE[1])
    if k.size and bad.any():
        return [f"{label}: {int(bad.reshape(len(k), -1).any(axis=1).sum())} rows outside {K_RANGE[0]}..{K_RANGE[1]}"]
    return []


def decode(groups: dict, attrs: dict, version: str) -> tuple[dict, list[str]]:
    """(groups in the 1.1 layout, problems) of a pack's groups as ``read_artifact`` returns
    them; 1.x groups come back as they are. A problem is one line naming the dataset."""
    major, _, minor = str(version).partition(".")
    if int(major) < COMPACT_MAJOR:
        return groups, []
    from .sae import normal_table

    problems: list[str] = []
    since_2_3 = (int(major), int(minor or 0)) >= (2, 3)
    if since_2_3:
        out = expand_2_3(groups, problems)
        if problems:  # what follows would decode against inconsistent sizes
            return out, problems
    else:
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
    if "control_points_delta" in p:  # 2.1: control points on grids
        cp_delta = p.pop("control_points_delta")
        grid = _grid_attrs(attrs, POLE_STEP_ATTR, POLE_ORIGIN_ATTR, problems)
        if grid is not None:
            bits = TEX_TEXEL_BITS if since_2_3 else TEX_TEXEL_BITS_2_1
            p["control_points"] = decode_control_points(cp_delta, p["atlas_rect"], p["poles_offsets"], p["n_poles_v"],
                                                        *grid, texel_bits=bits)
    grid = _grid_attrs(attrs, STEP_ATTR, ORIGIN_ATTR, problems)
    pts = out["seamgraph/points"]
    delta = pts.pop("position_delta")
    if grid is not None:
        step, origin = grid
        pts["position"] = origin + _undo_zigzag_deltas(delta).reshape(-1, 3) * step
    inc = out["seamgraph/incidences"]
    z = inc.pop("uv_delta")
    k = np.asarray(sp["uv_step_log2"], np.int64)
    problems += _k_problems(k, "seamgraph/patches/uv_step_log2")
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


def layout_1_1(groups: dict) -> dict:
    """``groups`` in the 1.1 layout without what 2.2 added (``instances/transform`` and
    ``part``), for a 1.x writer; a copy of the touched group only."""
    out = dict(groups)
    out["instances"] = {k: v for k, v in groups["instances"].items() if (("instances", k) not in ADDED_2_2)}
    return out


# --------------------------------------------------------------------------
# 2.2 layout <-> 2.3 layout


def _ordered(h: np.ndarray) -> np.ndarray:
    """float16 values -> int64 codes in the same order, one per bit pattern (-0 just below +0)."""
    b = np.asarray(h, np.float16).view(np.uint16).astype(np.int64)
    return np.where(b & 0x8000, -(b & 0x7FFF) - 1, b)


def _unordered(o: np.ndarray) -> np.ndarray:
    o = np.asarray(o, np.int64)
    return np.where(o < 0, (-(o + 1)) | 0x8000, o).astype(np.uint16).view(np.float16)


def _z_magnitude(n: np.ndarray) -> np.ndarray:
    """float16 |z| of the unit normal with the float16 x and y of ``n`` (..., 3) (the code's
    prediction: every step exactly rounded IEEE arithmetic, so every machine computes the same)."""
    x, y = n[..., 0].astype(np.float64), n[..., 1].astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        return np.sqrt(np.maximum(0.0, 1.0 - (x * x + y * y))).astype(np.float16)


def encode_normals(normals: np.ndarray) -> np.ndarray:
    """(AH, AW, 3) uint32 lossless code of the float16 atlas normals (schema 2.3, ``normals_code``):
    x and y as differences along the rows of their ordered codes; z as the difference of its
    magnitude from the unit normal's and its sign bit. Measured on the car body: 53 KB against
    70 KB for the float16 values, both gzip 9 (a smooth field at 11 degrees per texel; the
    left/up/gradient/median predictors of x and y gave 63-67 KB)."""
    n = np.asarray(normals, np.float16)
    o = _ordered(n[..., :2])
    code = np.empty(n.shape, np.uint32)
    code[..., :2] = _zigzag(np.diff(o, axis=1, prepend=0))
    z_bits = n[..., 2].view(np.uint16).astype(np.int64)
    d = _ordered((z_bits & 0x7FFF).astype(np.uint16).view(np.float16)) - _ordered(_z_magnitude(n))
    code[..., 2] = (_zigzag(d).astype(np.int64) << 1 | (z_bits >> 15)).astype(np.uint32)
    return code


def decode_normals(code: np.ndarray, problems: list) -> np.ndarray:
    """The float16 normals of :func:`encode_normals`' code; a code that is none (a damaged pack)
    appends a problem and decodes to zeros."""
    code = np.asarray(code, np.int64)
    out = np.zeros(code.shape, np.float16)
    if not code.size:
        return out
    o = np.cumsum(_unzigzag(code[..., :2]), axis=1)
    if o.min() < -0x8000 or o.max() > 0x7FFF:
        problems.append("atlas/normals_code: x or y codes beyond float16")
        return out
    out[..., :2] = _unordered(o)
    mag = _ordered(_z_magnitude(out)) + _unzigzag(code[..., 2] >> 1)
    if mag.min() < 0 or mag.max() > 0x7FFF:
        problems.append("atlas/normals_code: z codes beyond float16")
        return np.zeros(code.shape, np.float16)
    out[..., 2] = (mag | (code[..., 2] & 1) << 15).astype(np.uint16).view(np.float16)
    return out


def round_up_cones(cone: np.ndarray) -> np.ndarray:
    """(P, 4) float32 normal cones containing the float64 ones: the axis rounded, the half-angle
    grown by the angle the rounding turned it (and 1e-7 rad for the arithmetic) and rounded up."""
    cone = np.asarray(cone, np.float64).reshape(-1, 4)
    axis = cone[:, :3].astype(np.float32)
    a64 = axis.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        turn = np.arccos(np.clip(np.sum(a64 * cone[:, :3], axis=1) / np.linalg.norm(a64, axis=1), -1, 1))
    return np.column_stack([axis, round_up_float32(cone[:, 3] + np.nan_to_num(turn, nan=np.pi) + 1e-7)])


def round_up_spheres(sphere: np.ndarray) -> np.ndarray:
    """(P, 4) float32 spheres containing the float64 ones: the centre rounded, the radius grown
    by the centre's move and rounded up."""
    sphere = np.asarray(sphere, np.float64).reshape(-1, 4)
    centre = sphere[:, :3].astype(np.float32)
    move = np.linalg.norm(centre.astype(np.float64) - sphere[:, :3], axis=1)
    return np.column_stack([centre, round_up_float32(sphere[:, 3] + move)])


def _knot_box(p: dict) -> np.ndarray:
    """(P, 4) float64: each patch's knot range (umin, umax, vmin, vmax), the first and last knots of
    its B-spline domain; indices clipped into the knot vectors (a damaged pack still decodes)."""
    cols = []
    for axis in ("u", "v"):
        knots = np.asarray(p[f"knots_{axis}"], np.float64)
        off = np.asarray(p[f"knots_{axis}_offsets"], np.int64)
        deg = np.asarray(p[f"degree_{axis}"], np.int64)
        n = min(len(off) - 1, len(deg))
        if not len(knots) or n <= 0:
            cols += [np.zeros(max(n, 0))] * 2
            continue
        top = len(knots) - 1
        cols += [knots[np.clip(off[:n] + deg[:n], 0, top)], knots[np.clip(off[1:n + 1] - deg[:n] - 1, 0, top)]]
    return np.stack(cols, axis=1) if cols and len(cols[0]) else np.zeros((0, 4))


def _domain_code(bits: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P, 4) int64 ``bits`` (a float64 domain's, or a ``domain_code``) XOR the bits of the knot
    box: the code of a domain (zero where they agree: every patch of the pcb, most of the
    filleted part), and the domain's bits of a code."""
    d = np.ascontiguousarray(bits, np.int64).reshape(-1, 4)
    b = np.zeros(d.shape, np.float64)
    b[:len(box)] = np.asarray(box, np.float64)[:len(d)]
    return d ^ b.view(np.int64)


def _offsets(counts) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(counts, np.int64))]).astype(np.int64)


def _clipped(index, n: int) -> np.ndarray:
    return np.clip(np.asarray(index, np.int64), 0, max(n - 1, 0))


def _rational(G: dict) -> np.ndarray:
    """1 where a patch's weights are not all equal."""
    p = G["patches"]
    w = np.asarray(p["weights"], np.float64)
    off = np.asarray(p["poles_offsets"], np.int64)
    out = np.zeros(len(off) - 1, np.uint8)
    full = np.nonzero((np.diff(off) > 0) & (off[:-1] < len(w)))[0]
    if len(full):
        start = off[full]
        out[full] = np.maximum.reduceat(w, start) != np.minimum.reduceat(w, start)
    return out


def _loop_patch(G: dict) -> np.ndarray:
    """Each loop's patch: the loops come patch by patch (seamgraph/patches/loop_offsets)."""
    off = np.asarray(G["seamgraph/patches"]["loop_offsets"], np.int64)
    return np.repeat(np.arange(len(off) - 1), np.diff(off)).astype(np.int32)


def _loop_outer(G: dict) -> np.ndarray:
    """1 for each patch's first loop (the outer one comes first)."""
    off = np.asarray(G["seamgraph/patches"]["loop_offsets"], np.int64)
    out = np.zeros(int(off[-1]) if len(off) else 0, np.uint8)
    out[off[:-1][np.diff(off) > 0]] = 1
    return out


def _incidence_patch(G: dict) -> np.ndarray:
    """Each incidence's patch: its loop's."""
    patch = np.asarray(G["seamgraph/loops"]["patch"], np.int32)
    loop = G["seamgraph/incidences"]["loop"]
    return patch[_clipped(loop, len(patch))] if len(patch) else np.zeros(len(loop), np.int32)


def _row_points(G: dict) -> np.ndarray:
    """Point id of every loop row: row r is UV point r - uv_offsets[i] of incidence i, which is that
    point of chain incidences/chain[i] in chain order (indices clipped: a damaged pack still
    decodes, and the numeric checks name its rows)."""
    lp, inc, chains = G["seamgraph/loops"], G["seamgraph/incidences"], G["seamgraph/chains"]
    row = np.asarray(lp["row"], np.int64)
    uo = np.asarray(inc["uv_offsets"], np.int64)
    point = np.asarray(chains["point"], np.int32)
    co = np.asarray(chains["point_offsets"], np.int64)
    if not (len(row) and len(point) and len(inc["chain"]) and len(co) > 1):
        return np.zeros(len(row), np.int32)
    i = _clipped(np.searchsorted(uo, row, side="right") - 1, len(inc["chain"]))
    chain = _clipped(np.asarray(inc["chain"], np.int64)[i], len(co) - 1)
    return point[_clipped(co[chain] + row - uo[i], len(point))]


def _chain_ends(G: dict) -> np.ndarray:
    """1 for the points that end a chain (the graph vertices)."""
    ch = G["seamgraph/chains"]
    co = np.asarray(ch["point_offsets"], np.int64)
    point = np.asarray(ch["point"], np.int64)
    out = np.zeros(len(G["seamgraph/points"]["error"]), np.uint8)
    full = np.diff(co) > 0
    if len(out) and len(point):
        out[_clipped(point[_clipped(co[:-1][full], len(point))], len(out))] = 1
        out[_clipped(point[_clipped(co[1:][full] - 1, len(point))], len(out))] = 1
    return out


def _row_ends(G: dict) -> np.ndarray:
    """1 for the loop rows on a graph vertex (a chain end, always kept)."""
    gv = np.asarray(G["seamgraph/points"]["graph_vertex"], np.uint8)
    rp = G["seamgraph/loops"]["row_point"]
    return gv[_clipped(rp, len(gv))] if len(gv) else np.zeros(len(rp), np.uint8)


# 2.3: datasets stored only where they differ from what the rest of the pack implies, in the order
# a reader derives them (each from datasets stored or derived before it)
DERIVED = (
    (("patches", "poles_offsets"), lambda G: _offsets(np.multiply(G["patches"]["n_poles_u"], G["patches"]["n_poles_v"],
                                                                  dtype=np.int64))),
    (("patches", "knots_u_offsets"), lambda G: _offsets(np.add(G["patches"]["n_poles_u"], G["patches"]["degree_u"],
                                                               dtype=np.int64) + 1)),
    (("patches", "knots_v_offsets"), lambda G: _offsets(np.add(G["patches"]["n_poles_v"], G["patches"]["degree_v"],
                                                               dtype=np.int64) + 1)),
    (("patches", "rational"), _rational),
    (("seamgraph/loops", "patch"), _loop_patch),
    (("seamgraph/loops", "outer"), _loop_outer),
    (("seamgraph/incidences", "patch"), _incidence_patch),
    (("seamgraph/loops", "row_point"), _row_points),
    (("seamgraph/points", "graph_vertex"), _chain_ends),
    (("seamgraph/loops", "row_end"), _row_ends),
)
# where a derived CSR offsets dataset points
DERIVED_FLAT = {("patches", "poles_offsets"): ("patches", "weights"), ("patches", "knots_u_offsets"): ("patches", "knots_u"),
                ("patches", "knots_v_offsets"): ("patches", "knots_v")}


def _stored_name(g: str, name: str) -> str:
    if (g, name) in COUNT_KEYS:
        return name[:-len("offsets")] + "counts"
    if (g, name) in DELTA_KEYS:
        return name + "_delta"
    return name


def compact_2_3(stored: dict) -> dict:
    """The 2.3 groups of a pack's 2.2 groups (see the module notes); the normal cones and
    bounding spheres, computed later by the pack stage, go through :func:`round_up_cones` and
    :func:`round_up_spheres` there."""
    out = {g: dict(v) for g, v in stored.items()}
    implied = [(g, name) for (g, name), derive in DERIVED
               if np.array_equal(derive(stored), np.asarray(stored[g][name]))]
    p = out["patches"]
    p["domain_code"] = _domain_code(np.ascontiguousarray(p.pop("domain"), np.float64).view(np.int64), _knot_box(p))
    for g, name in implied:
        del out[g][name]
    for g, name in DELTA_KEYS:
        if name in out[g]:
            out[g][name + "_delta"] = _zigzag(np.diff(np.asarray(out[g].pop(name), np.int64), prepend=0))
    for g, name in COUNT_KEYS:
        if name in out[g]:
            out[g][_stored_name(g, name)] = np.diff(np.asarray(out[g].pop(name), np.int64)).astype(np.uint32)
    p["sae_deg"] = round_up_float32(p["sae_deg"])
    for key, rounded in (("normal_cone", round_up_cones), ("bounding_sphere", round_up_spheres)):
        if key in p:
            p[key] = rounded(p[key])
    at = out["atlas"]
    at.pop("index_map", None)
    at["normals_code"] = encode_normals(at.pop("normals"))
    return out


def expand_2_3(stored: dict, problems: list) -> dict:
    """The 2.2 groups of a pack's 2.3 groups (problems appended for codes that are none)."""
    from .sae import quantize

    out = {g: dict(v) for g, v in stored.items()}
    for g, name in DELTA_KEYS:  # int32, as 2.2 stored them
        if name + "_delta" not in out[g]:
            continue
        values = np.cumsum(_unzigzag(out[g].pop(name + "_delta")))
        if values.size and (values.min() < -2 ** 31 or values.max() >= 2 ** 31):
            problems.append(f"{g}/{name}_delta: values beyond int32")
            values = np.zeros(values.shape, np.int64)
        out[g][name] = values.astype(np.int32)
    for g, name in COUNT_KEYS:
        if _stored_name(g, name) in out[g]:
            out[g][name] = _offsets(out[g].pop(_stored_name(g, name)))
    for (g, name), derive in DERIVED:
        if name not in out[g]:
            out[g][name] = derive(out)
            if (g, name) in DERIVED_FLAT:
                fg, fname = DERIVED_FLAT[(g, name)]
                counts = np.diff(out[g][name])
                if np.any(counts < 0):
                    problems.append(f"{g}/{name[:-len('offsets')]}counts: {int((counts < 0).sum())} negative, "
                                    "from the patches' degrees and poles")
                    out[g][name] = _offsets(np.maximum(counts, 0))
                need, have = int(out[g][name][-1]), len(out[fg][fname])
                if need != have:
                    problems.append(f"{fg}/{fname}: {have} entries, but the patches' degrees and poles need {need}")
                    out[g][name] = np.minimum(out[g][name], have)
    p = out["patches"]
    p["domain"] = _domain_code(p.pop("domain_code"), _knot_box(p)).view(np.float64)
    for key in ("sae_deg", "normal_cone", "bounding_sphere"):
        if key in p:
            p[key] = np.asarray(p[key], np.float64)
    if "normal_cone" in p and len(p["normal_cone"]):
        p["normal_cone"][:, 3] = np.minimum(p["normal_cone"][:, 3], np.pi)  # float32 pi is over pi
    at = out["atlas"]
    at["normals"] = decode_normals(at.pop("normals_code"), problems)
    at["index_map"] = quantize(at["normals"].astype(np.float64))
    return out


def _attr(key: str) -> str:
    g, _, n = key.rpartition("/")
    return f"{g}/@{n}"


def read_pack(path) -> Artifact:
    """Read and validate an ``.nmpack`` of any known version (``artifact.read_artifact``) and
    give its groups in the 1.1 layout (:func:`decode`); ``ArtifactError`` (one line, naming the
    file) for a bad file or a version this build does not read. The codec's own attributes
    (the position and control-point grids) are left out of ``attrs``, as the 1.1 layout has none."""
    art = read_artifact(path, schema="nmcompile.pack")
    groups, problems = decode(art.groups, art.attrs, art.version)
    if problems:
        raise ArtifactError.from_problems(art.path, problems)
    attrs = {k: v for k, v in art.attrs.items() if k not in CODEC_ATTRS}
    return dataclasses.replace(art, groups=groups, attrs=attrs)
