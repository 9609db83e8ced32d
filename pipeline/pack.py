"""Stage 8, pack: everything the previewer needs, in one self-contained file.

Inputs: the seamgraph artifact (the multiresolution trims) and the atlas
artifact (patches with 5D control points, the baked normal atlas, the index
map and the 8192-normal table). Output groups (``schemas/nmcompile.pack-1.0.json``):

- ``patches``: degrees, knots (float64), 5D control points (x, y, z, s, t)
  and weights (float32), orientation, domain, material, instance, atlas
  rectangle, and for culling a bounding sphere and a normal cone;
- ``seamgraph/*``: the Seam Graph hierarchy exactly as the seamgraph stage
  wrote it (a cut at any error is ``nmcompile.seamgraph.cut``);
- ``atlas``: float16 normals, uint16 index map, the normal table;
- ``materials``, ``instances`` (name paths, product / part).

Example::

    groups = pack(seam.groups, atlas.groups, PackOptions())

Contributor notes:

- Bounding spheres enclose the control points (a NURBS patch lies in the
  convex hull of its poles), so culling by them is conservative. The centre
  is the middle of the poles' box (Ritter's sphere was 3-8 % tighter on the
  car body but is iterative; the box centre is exact to compute and cheap).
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
from .model import patch_surface
from .nurbs import Surface, surface_normals_grid

PATCH_KEYS = ("face_id", "instance", "degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u",
              "knots_u_offsets", "knots_v", "knots_v_offsets", "rational", "reversed", "domain", "material",
              "poles_offsets")
SEAMGRAPH_GROUPS = ("patches", "loops", "points", "chains", "incidences")


@dataclass(frozen=True)
class PackOptions(StageOptions):
    """Options of the pack stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "pack"
    cone_samples: int = option(17, "Normals per direction sampled for each patch's normal cone (17: the "
                               "stretch grid's resolution).", ge=3, le=257)


def bounding_spheres(xyz: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(P, 4) centre and radius enclosing each patch's control points."""
    P = len(offsets) - 1
    lo = np.minimum.reduceat(xyz, offsets[:-1], axis=0)
    hi = np.maximum.reduceat(xyz, offsets[:-1], axis=0)
    centre = 0.5 * (lo + hi)
    owner = np.repeat(np.arange(P), np.diff(offsets))
    r = np.linalg.norm(xyz - centre[owner], axis=1)
    radius = np.maximum.reduceat(r, offsets[:-1])
    return np.column_stack([centre, radius * (1 + 1e-6)])


def normal_cone(s: Surface, domain, n: int) -> np.ndarray:
    """(4,) unit axis and half-angle (radians) containing the patch's normals."""
    u = np.linspace(domain[0], domain[1], n)
    v = np.linspace(domain[2], domain[3], n)
    N = surface_normals_grid(s, u, v)  # (n, n, 3), oriented as the face
    axis = N.reshape(-1, 3).sum(0)
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # normals spread over the sphere: no culling possible
        return np.array([0.0, 0.0, 1.0, np.pi])
    axis /= norm
    ang = np.arccos(np.clip(N.reshape(-1, 3) @ axis, -1, 1)).max()
    # the normal can turn between samples by up to the neighbour angle
    du = np.arccos(np.clip(np.einsum("ijk,ijk->ij", N[1:], N[:-1]), -1, 1)).max()
    dv = np.arccos(np.clip(np.einsum("ijk,ijk->ij", N[:, 1:], N[:, :-1]), -1, 1)).max()
    return np.array([*axis, min(np.pi, ang + max(du, dv) + 1e-7)])


def pack(seam: dict, atlas: dict, options: PackOptions) -> dict:
    """Combine the seamgraph and atlas groups into the .nmpack groups."""
    options.validate()
    ap, pa = atlas["patches"], atlas["patches_atlas"]
    sp = seam["patches"]
    if len(ap["face_id"]) != len(sp["face_id"]) or np.any(ap["face_id"] != sp["face_id"]):
        raise BadInputError("pack: the seamgraph and atlas artifacts do not describe the same patches")
    P = len(ap["face_id"])
    patches = {k: ap[k] for k in PATCH_KEYS}
    patches["control_points"] = pa["control_points"]
    patches["weights"] = pa["weights"]
    patches["atlas_rect"] = pa["rect"]
    w = ap["poles"][:, 3:4]
    xyz = ap["poles"][:, :3] / w
    patches["bounding_sphere"] = bounding_spheres(xyz, ap["poles_offsets"]) if P else np.zeros((0, 4))
    patches["normal_cone"] = (np.array([normal_cone(patch_surface(ap, i), ap["domain"][i], options.cone_samples)
                                        for i in range(P)]) if P else np.zeros((0, 4)))
    patches["sae_deg"] = pa["sae_nurbs"]
    groups = {"patches": patches, "materials": dict(atlas["materials"]), "instances": dict(atlas["instances"]),
              "atlas": {k: atlas["atlas"][k] for k in ("normals", "index_map", "table")}}
    for g in SEAMGRAPH_GROUPS:
        groups[f"seamgraph/{g}"] = dict(seam[g])
    return groups


def consistency(groups: dict) -> list[str]:
    """Problems beyond the schema: indices in range, texture inside its rectangle.

    The texture surface of each patch is evaluated on a 9x9 grid of its domain
    and must stay inside its atlas rectangle plus the gutter (bilinear reads
    never leave the patch's texels).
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
    cp, off = p["control_points"], p["poles_offsets"]
    bad = []
    for i in range(P):
        nu, nv = int(p["n_poles_u"][i]), int(p["n_poles_v"][i])
        w = p["weights"][off[i]:off[i + 1]].astype(np.float64)
        st = cp[off[i]:off[i + 1], 3:].astype(np.float64)
        t = Surface(int(p["degree_u"][i]), int(p["degree_v"][i]),
                    p["knots_u"][p["knots_u_offsets"][i]:p["knots_u_offsets"][i + 1]],
                    p["knots_v"][p["knots_v_offsets"][i]:p["knots_v_offsets"][i + 1]],
                    np.column_stack([st * w[:, None], np.zeros_like(w), w]).reshape(nu, nv, 4))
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


# --------------------------------------------------------------------------
# the stage


def run(inputs: dict, options: PackOptions, ctx=None) -> StageData:
    """Pack the seamgraph and atlas stages' results into the .nmpack.

    ``ctx.metadata`` (filled by the compile driver) adds the source sha256
    and the options and statistics of every stage; a standalone pack
    records what its two inputs carry.
    """
    seam, atl = inputs["seamgraph"], inputs["atlas"]
    groups = pack(seam.groups, atl.groups, options)
    meta = getattr(ctx, "metadata", None) or {}
    from .atlas import STAGE as ATLAS
    from .seamgraph import STAGE as SEAMGRAPH

    stages = meta.get("stages") or {"seamgraph": SEAMGRAPH.stats(seam), "atlas": ATLAS.stats(atl)}
    opts = meta.get("options") or {"seamgraph": seam.params, "atlas": atl.params}
    attrs = dict(source_file=str(seam.attrs.get("source_file", "")), source_sha256=meta.get("source_sha256", ""),
                 bbox_mm=seam.attrs.get("bbox_mm"), chord_tol_mm=float(seam.attrs["chord_tol_mm"]),
                 resolution_deg=float(atl.attrs["resolution_deg"]), utilization=float(atl.attrs["utilization"]),
                 sae_deg=atl.attrs["sae_deg"], options=opts, stages=stages)
    return StageData(groups, attrs)


def stats(data: StageData) -> dict:
    g = data.groups
    return {"patches": int(len(g["patches"]["face_id"])), "sae_deg": data.attrs["sae_deg"]}


STAGE = Stage(name="pack", schema="nmcompile.pack", inputs=("seamgraph", "atlas"), options=PackOptions, run=run,
              stats=stats, help="Pack the Seam Graph and the normal atlas into one .nmpack.")


def summary(groups: dict, attrs: dict) -> dict:
    """What `nmcompile info` reports for a .nmpack."""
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
