"""Stage 8, pack: everything the previewer needs, in one self-contained file.

Inputs: the seamgraph artifact (the multiresolution trims) and the atlas
artifact (patches with 5D control points, the baked normal atlas, the index
map and the 8192-normal table). Output groups, in the 1.1 layout
(``schemas/nmcompile.pack-1.1.json``), stored compactly as schema 2.3 by
:mod:`nmcompile.pack_codec` (quantized Seam Graph and control points,
float32 errors, coded indices and normals; readers get the 1.1 layout back
through ``pack_codec.read_pack``):

- ``patches``: degrees, knots (float64), 5D control points (x, y, z, s, t:
  on grids, read as float32) and weights (float32), orientation, domain, material, instance, atlas
  rectangle, and for culling a bounding sphere and a normal cone; whether
  the patch is drawn two-sided (``two_sided``);
- ``seamgraph/*``: the Seam Graph hierarchy exactly as the seamgraph stage
  wrote it (a cut at any error is ``nmcompile.seamgraph.cut``);
- ``atlas``: float16 normals, uint16 index map, the normal table;
- ``materials``, ``instances`` (name paths, product / part).

Example::

    groups, attrs = pack(seam.groups, atlas.groups, PackOptions(), chord_tol_mm=0.07)   # 2.3 layout

Orientation: the sew stage's orientation step (``nmcompile.sew``, step 4)
may turn patches of soups and one-face shells; ``patches/reversed`` comes
from the Seam Graph, which carries it, not from the atlas branch (read ->
stretch -> texfit -> atlas, which keeps the file's). Where they differ the
normal cone is taken with the corrected sign and the patch's atlas texels
(gutter included, by the atlas's owner map) are negated and their index-map
entries re-quantized (:func:`orientation`, :func:`flip_atlas`); the
stretch, texture fit and SAE do not depend on the sign.

Contributor notes:

- Bounding spheres, normal cones and everything else derived from the Seam
  Graph or the surfaces are computed from the quantized positions, UV and
  control points a reader decodes, not from the stages' float64 / float32
  ones, so they hold for what is drawn.
- Bounding spheres enclose the trimmed patch, so culling and LOD distances
  by them are conservative: the poles of the sub-patch over the trim's
  parameter box (knot insertion; a NURBS patch lies in the convex hull of
  its poles) and the Seam Graph loop points, plus 1 %; the control-point
  sphere of the whole surface where that is smaller. (The control points
  alone gave a plane converted with a huge untrimmed extent a sphere 100x
  the trimmed piece, and 2x on some rational patches of the wheel rim.)
  The centre is the middle of the points' box (Ritter's sphere was 3-8 %
  tighter on the car body but is iterative; the box centre is exact to
  compute and cheap).
- Normal cones come from the normals of a dense grid (``cone_samples``^2
  per patch) plus a margin of the largest angle between neighbouring grid
  normals, so the cone also holds between samples. Back-face culling with a
  cone is conservative only with that margin; a flat patch gets the margin
  of its sampling noise (about 1e-7 rad).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .errors import BadInputError
from .options import StageOptions, option
from .stage import Stage, StageData
from .model import PATCH_KEYS, Patches
from .nurbs import csr_normals_grids, knot_domains, linspaces
from . import pack_codec, pack_kernels
# consistency() lives with the numeric checks, which the previewer runs on load without
# importing a stage module; it stays importable from here
from .pack_numbers import consistency  # noqa: F401

# the pack keeps the geometry keys but the homogeneous poles: 5D control points and weights replace them
PACK_PATCH_KEYS = tuple(k for k in PATCH_KEYS if k != "poles")
SEAMGRAPH_GROUPS = ("patches", "loops", "points", "chains", "incidences")


@dataclass(frozen=True)
class PackOptions(StageOptions):
    """Options of the pack stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "pack"
    cone_samples: int = option(17, "Normals per direction sampled for each patch's normal cone (17: the "
                               "stretch grid's resolution).", ge=3, le=257)


def _pole_spheres(xyz: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(P, 4) centre and radius enclosing each patch's control points."""
    P = len(offsets) - 1
    lo = np.minimum.reduceat(xyz, offsets[:-1], axis=0)
    hi = np.maximum.reduceat(xyz, offsets[:-1], axis=0)
    centre = 0.5 * (lo + hi)
    owner = np.repeat(np.arange(P), np.diff(offsets))
    r = np.linalg.norm(xyz - centre[owner], axis=1)
    radius = np.maximum.reduceat(r, offsets[:-1])
    return np.column_stack([centre, radius * (1 + 1e-6)])


def _restriction(U: np.ndarray, p: int, a: float, b: float, refine: int) -> np.ndarray:
    """(k, n) matrix taking the n poles of a degree-p B-spline on knots U to
    k poles whose convex hull holds the curve over [a, b]: a and b inserted
    up to multiplicity p and ``refine - 1`` evenly spaced knots between them
    once each (the polygon then hugs the curve), computed at once as the
    discrete B-splines of the refined knots (the Oslo algorithm), and the
    rows of the spans in [a, b] kept (span j lies in the hull of poles
    j - p .. j)."""
    return pack_kernels.restriction(np.ascontiguousarray(U, np.float64), int(p), float(a), float(b), int(refine))


def bounding_spheres(patches: dict, seam: dict, refine: int = 32, margin: float = 0.01) -> np.ndarray:
    """(P, 4) centre (mm) and radius of a sphere around each trimmed patch.

    The surface over the parameter box of the patch's trim (its Seam Graph
    loop points and ``domain``, which OCCT takes from the trim pcurves) lies
    in the convex hull of the poles of that sub-patch (knot insertion at the
    box sides and ``refine`` spans per direction; weights positive); the
    sphere encloses those poles and the loop points' 3D positions (sewn, so
    up to the sewing gap off the surface), plus ``margin`` of its radius.
    The control-point sphere of the whole surface is kept where it is
    smaller (and where the box is empty or a weight is not positive).
    Either radius then grows by 2^-22 of the distance of its far side from
    the origin: the .nmpack stores the control points as float32, and the
    surface the previewer draws from them moves by up to 2^-24 of that.
    """
    P = len(patches["degree_u"])
    if not P:
        return np.zeros((0, 4))
    pw = patches["poles"]
    out = _pole_spheres(pw[:, :3] / pw[:, 3:4], patches["poles_offsets"])
    lp = seam["loops"]
    row_patch = lp["patch"][np.repeat(np.arange(len(lp["patch"])), np.diff(lp["row_offsets"]))]
    uv = seam["incidences"]["uv"][lp["row"]]
    xyz = seam["points"]["position"][lp["row_point"]]
    order = np.argsort(row_patch, kind="stable")
    bounds = np.searchsorted(row_patch[order], np.arange(P + 1))
    k = Patches(patches).kernel_arrays()
    has = np.flatnonzero(np.diff(bounds) > 0)
    if len(has):
        at = bounds[has]
        uv_lo = np.minimum.reduceat(uv[order], at, axis=0)
        uv_hi = np.maximum.reduceat(uv[order], at, axis=0)
        d, kd = np.asarray(patches["domain"], np.float64)[has], knot_domains(k, has)
        lo = np.maximum(np.minimum(uv_lo, d[:, [0, 2]]), kd[:, [0, 2]])
        hi = np.minimum(np.maximum(uv_hi, d[:, [1, 3]]), kd[:, [1, 3]])
        positive = np.minimum.reduceat(k["Pw"][:, 3], k["po"][:-1])[has] > 0
        ok = positive & np.all(hi > lo, axis=1)
        g = has[ok]
        xoff = np.concatenate([[0], np.cumsum(np.diff(bounds)[g])]).astype(np.int64)
        pts = xyz[order[np.isin(row_patch[order], g)]]  # the rows of patches g, patch after patch
        sub = pack_kernels.sub_patch_spheres(k["pu"], k["pv"], k["nu"], k["nv"], k["ku"], k["kuo"], k["kv"],
                                             k["kvo"], k["Pw"], k["po"], g, np.ascontiguousarray(lo[ok]),
                                             np.ascontiguousarray(hi[ok]), np.ascontiguousarray(pts, np.float64),
                                             xoff, int(refine), float(margin))
        smaller = sub[:, 3] < out[g, 3]
        out[g[smaller]] = sub[smaller]
    # a kept control-point sphere holds the surface, not always the loop points: they are sewn
    # (up to the gap off it) and quantized (up to sqrt(3)/2 grid steps, pack_codec)
    if len(row_patch):
        reach = np.zeros(P)
        np.maximum.at(reach, row_patch, np.linalg.norm(xyz - out[row_patch, :3], axis=1))
        out[:, 3] = np.maximum(out[:, 3], reach * (1 + 1e-9))
    out[:, 3] += 2.0 ** -22 * (np.linalg.norm(out[:, :3], axis=1) + out[:, 3])
    return out


def normal_cones(drawn: Patches, domain: np.ndarray, n: int) -> np.ndarray:
    """(P, 4) unit axis and half-angle (radians) containing each patch's normals, from the n x n
    normals over its ``domain`` (one compiled evaluation for every patch: ``nurbs.csr_normals_grids``)."""
    P = drawn.n_patches
    if not P:
        return np.zeros((0, 4))
    d = np.asarray(domain, np.float64)
    off = np.arange(P + 1, dtype=np.int64) * n
    N = csr_normals_grids(drawn.kernel_arrays(), np.arange(P), linspaces(d[:, 0], d[:, 1], n).ravel(), off,
                          linspaces(d[:, 2], d[:, 3], n).ravel(), off, drawn.surface).reshape(P, n, n, 3)
    flat = N.reshape(P, -1, 3)
    axis = flat.sum(1)
    norm = np.linalg.norm(axis, axis=1)
    spread = norm < 1e-9  # normals spread over the sphere: no culling possible
    axis /= np.where(spread, 1.0, norm)[:, None]
    # matmul, not einsum: the per-patch ``N @ axis`` bits (einsum sums in another order)
    ang = np.arccos(np.clip(np.matmul(flat, axis[:, :, None])[..., 0], -1, 1)).max(1)
    # the normal can turn between samples by up to the neighbour angle
    du = np.arccos(np.clip(np.einsum("pijk,pijk->pij", N[:, 1:], N[:, :-1]), -1, 1)).max((1, 2))
    dv = np.arccos(np.clip(np.einsum("pijk,pijk->pij", N[:, :, 1:], N[:, :, :-1]), -1, 1)).max((1, 2))
    out = np.column_stack([axis, np.minimum(np.pi, ang + np.maximum(du, dv) + 1e-7)])
    out[spread] = [0.0, 0.0, 1.0, np.pi]
    return out


def orientation(seam: dict, geometry: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(flip (P,) bool, reversed (P,) uint8, two_sided (P,) uint8) of the patches.

    ``reversed`` and ``two_sided`` are the Seam Graph's (the sew stage's
    orientation step, which turned soups and one-face shells consistently
    outward, carried by the seamgraph stage); ``flip`` where ``reversed``
    differs from the geometry's (the atlas branch reads the file's, so its
    normals are baked with the file's sign).
    """
    sp = seam["patches"]
    rev = np.asarray(sp["reversed"], bool)
    flip = rev != np.asarray(geometry["reversed"], bool)
    return flip, rev.astype(np.uint8), np.asarray(sp["two_sided"], np.uint8)


def flip_atlas(at: dict, owner, flip: np.ndarray) -> dict:
    """The atlas with the normals of flipped patches negated (texels by ``owner``, gutters included)
    and their index-map entries re-quantized; unchanged when nothing flipped."""
    if not flip.any():
        return at
    if owner is None:
        raise BadInputError("pack: patches changed orientation but the atlas artifact has no owner map")
    from .sae import quantize

    texels = (owner >= 0) & flip[np.clip(owner, 0, None)]
    normals = at["normals"].copy()
    normals[texels] = -normals[texels]
    index_map = at["index_map"].copy()
    index_map[texels] = quantize(normals[texels].astype(np.float64))
    return dict(at, normals=normals, index_map=index_map)


def pack(seam: dict, atlas: dict, options: PackOptions, chord_tol_mm: float) -> tuple[dict, dict]:
    """Combine the seamgraph and atlas groups into the .nmpack groups (schema 2.3 layout) and
    the codec's attributes (``{"group/attr": value}``)."""
    options.validate()
    ap, pa = atlas["patches"], atlas["patches_atlas"]
    sp = seam["patches"]
    if len(ap["face_id"]) != len(sp["face_id"]) or np.any(ap["face_id"] != sp["face_id"]):
        raise BadInputError("pack: the seamgraph and atlas artifacts do not describe the same patches")
    P = len(ap["face_id"])
    patches = {k: ap[k] for k in PACK_PATCH_KEYS}
    # the sew stage's orientation wins: the atlas branch carries the file's
    flip, patches["reversed"], patches["two_sided"] = orientation(seam, ap)
    patches["control_points"] = pa["control_points"]
    patches["weights"] = pa["weights"]
    patches["atlas_rect"] = pa["rect"]
    patches["sae_deg"] = pa["sae_nurbs"]
    groups = {"patches": patches, "materials": dict(atlas["materials"]), "instances": dict(atlas["instances"]),
              "atlas": flip_atlas({k: atlas["atlas"][k] for k in ("normals", "index_map", "table")},
                                  atlas["atlas"].get("owner"), flip)}
    for g in SEAMGRAPH_GROUPS:
        groups[f"seamgraph/{g}"] = dict(seam[g])
    stored, attrs = pack_codec.encode(groups, chord_tol_mm)
    # cones and spheres hold what readers decode (quantized control points, positions and UV),
    # not the stage's float64 values
    read, _ = pack_codec.decode(stored, attrs, pack_codec.VERSION)
    rp = read["patches"]
    drawn = Patches(rp)
    stored["patches"]["normal_cone"] = pack_codec.round_up_cones(normal_cones(drawn, ap["domain"],
                                                                             options.cone_samples))
    w = np.asarray(rp["weights"], np.float64)[:, None]
    poles = np.concatenate([np.asarray(rp["control_points"], np.float64)[:, :3] * w, w], axis=1)
    stored["patches"]["bounding_sphere"] = pack_codec.round_up_spheres(
        bounding_spheres(dict(rp, poles=poles), {g: read[f"seamgraph/{g}"] for g in SEAMGRAPH_GROUPS}))
    return stored, attrs


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: PackOptions, ctx=None) -> StageData:
    """Pack the seamgraph and atlas stages' results into the .nmpack.

    ``ctx.metadata`` (filled by the compile driver) adds the source sha256
    and the options and statistics of every stage; a standalone pack
    records what its two inputs carry.
    """
    seam, atl = inputs["seamgraph"], inputs["atlas"]
    groups, codec_attrs = pack(seam.groups, atl.groups, options, float(seam.attrs["chord_tol_mm"]))
    meta = getattr(ctx, "metadata", None) or {}
    from .atlas import STAGE as ATLAS
    from .seamgraph import STAGE as SEAMGRAPH

    stages = meta.get("stages") or {"seamgraph": SEAMGRAPH.stats(seam), "atlas": ATLAS.stats(atl)}
    opts = meta.get("options") or {"seamgraph": seam.params, "atlas": atl.params}
    attrs = dict(source_file=str(seam.attrs.get("source_file", "")), source_sha256=meta.get("source_sha256", ""),
                 bbox_mm=seam.attrs.get("bbox_mm"), chord_tol_mm=float(seam.attrs["chord_tol_mm"]),
                 resolution_deg=float(atl.attrs["resolution_deg"]), utilization=float(atl.attrs["utilization"]),
                 sae_deg=atl.attrs["sae_deg"], options=opts, stages=stages)
    attrs.update(codec_attrs)  # the position grid (seamgraph/points attributes)
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    g = data.groups
    return {"patches": int(len(g["patches"]["degree_u"])), "sae_deg": data.attrs["sae_deg"]}


STAGE = Stage(name="pack", schema="nmcompile.pack", inputs=("seamgraph", "atlas"), options=PackOptions, run=run,
              stats=stats, help="Pack the Seam Graph and the normal atlas into one .nmpack.")


def summary(groups: dict, attrs: dict) -> dict:
    """What `nmcompile info` reports for a .nmpack (groups in the 1.1 layout: ``pack_codec.read_pack``)."""
    from .seamgraph import cut

    seam = {g: groups[f"seamgraph/{g}"] for g in SEAMGRAPH_GROUPS}
    a = groups["atlas"]["normals"]
    return dict(
        patches=int(len(groups["patches"]["face_id"])),
        materials=int(len(groups["materials"]["name"])),
        atlas=dict(width=int(a.shape[1]), height=int(a.shape[0]), utilization=attrs.get("utilization")),
        sae_deg=attrs.get("sae_deg"),
        seam_vertices=int(cut(seam, 0.0)["vertices"]),
        seam_edges=int((seam["chains"]["degenerate"] == 0).sum()),
        free_edges=int(np.sum((np.bincount(seam["incidences"]["chain"], minlength=len(seam["chains"]["degenerate"])) == 1)
                              & (seam["chains"]["degenerate"] == 0))),
        stages=attrs.get("stages"),
        source_sha256=attrs.get("source_sha256"),
    )
