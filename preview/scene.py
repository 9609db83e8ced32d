"""The previewer's view of an ``.nmpack``: patches as 5D NURBS, the Seam Graph, the atlas.

The previewer reads nothing but the ``.nmpack`` (through the artifact layer,
so a damaged or foreign file is refused with the same one-line errors as
``nmcompile check``).  Every patch becomes two ``nurbs.Surface`` objects
with the same knots and weights: ``geometry`` (x, y, z) and ``texture``
(s, t), so a vertex's position and texture coordinates come from the same
basis functions.

Example::

    scene = load_scene("car.nmpack")
    scene.geometry[12], scene.texture[12], scene.seam["points"]["position"]
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from nmcompile.artifact import read_artifact
from nmcompile.nurbs import Surface, surface_points_grid

SEAM_GROUPS = ("patches", "loops", "points", "chains", "incidences")


@dataclass
class Scene:
    """Arrays of one ``.nmpack``, ready for per-frame work."""

    path: str
    patches: dict
    seam: dict  # the Seam Graph groups, as ``nmcompile.seamcut.cut`` takes them
    atlas_normals: np.ndarray  # (AH, AW, 3) float16
    index_map: np.ndarray  # (AH, AW) uint16
    table: np.ndarray  # (8192, 3) float32
    patch_rgba: np.ndarray  # (P, 4) float32, the patch's material colour
    attrs: dict = field(default_factory=dict)

    @property
    def n_patches(self) -> int:
        return len(self.patches["face_id"])

    @cached_property
    def geometry(self) -> list[Surface]:
        return [self._surface(i, texture=False) for i in range(self.n_patches)]

    @cached_property
    def texture(self) -> list[Surface]:
        return [self._surface(i, texture=True) for i in range(self.n_patches)]

    def _surface(self, i: int, texture: bool) -> Surface:
        p = self.patches
        nu, nv = int(p["n_poles_u"][i]), int(p["n_poles_v"][i])
        a, b = p["poles_offsets"][i], p["poles_offsets"][i + 1]
        cp = p["control_points"][a:b].astype(np.float64)
        w = p["weights"][a:b].astype(np.float64)[:, None]
        xyz = np.column_stack([cp[:, 3:5], np.zeros(len(cp))]) if texture else cp[:, :3]
        Pw = np.concatenate([xyz * w, w], axis=1).reshape(nu, nv, 4)
        return Surface(int(p["degree_u"][i]), int(p["degree_v"][i]),
                       p["knots_u"][p["knots_u_offsets"][i]:p["knots_u_offsets"][i + 1]],
                       p["knots_v"][p["knots_v_offsets"][i]:p["knots_v_offsets"][i + 1]],
                       Pw, reversed=bool(p["reversed"][i]))

    @cached_property
    def spheres(self) -> np.ndarray:
        """(P, 4) spheres around the trimmed patches: the smaller of the
        pack's pole sphere and a sphere around the loop points and a 9 x 9
        grid over the loops' parameter box (plus 5 % of the radius).  The
        pole sphere of a plane converted with a huge untrimmed extent was
        100x the trimmed piece, which broke framing and LOD distances."""
        pole = self.patches["bounding_sphere"]
        P = self.n_patches
        lp, pts = self.seam["loops"], self.seam["points"]
        row_loop = np.repeat(np.arange(len(lp["patch"])), np.diff(lp["row_offsets"]))
        row_patch = lp["patch"][row_loop]
        uv = self.seam["incidences"]["uv"][lp["row"]]
        xyz = pts["position"][lp["row_point"]]
        out = pole.copy()
        order = np.argsort(row_patch, kind="stable")
        bounds = np.searchsorted(row_patch[order], np.arange(P + 1))
        g = np.linspace(0, 1, 9)
        for i in range(P):
            rows = order[bounds[i]:bounds[i + 1]]
            if not len(rows):
                continue
            lo, hi = uv[rows].min(0), uv[rows].max(0)
            d = self.patches["domain"][i]
            lo = np.clip(lo, d[[0, 2]], d[[1, 3]])
            hi = np.clip(hi, d[[0, 2]], d[[1, 3]])
            grid = surface_points_grid(self.geometry[i], lo[0] + g * (hi[0] - lo[0]), lo[1] + g * (hi[1] - lo[1]))
            X = np.concatenate([xyz[rows], grid.reshape(-1, 3)])
            c = 0.5 * (X.min(0) + X.max(0))
            r = float(np.linalg.norm(X - c, axis=1).max()) * 1.05 + 1e-9
            if r < pole[i, 3]:
                out[i] = [*c, r]
        return out

    @cached_property
    def cones(self) -> np.ndarray:
        return self.patches["normal_cone"]

    @cached_property
    def bounds(self) -> tuple[np.ndarray, float]:
        """Centre and radius of a sphere around the whole model."""
        s = self.spheres
        if not len(s):
            return np.zeros(3), 1.0
        lo = (s[:, :3] - s[:, 3:]).min(0)
        hi = (s[:, :3] + s[:, 3:]).max(0)
        c = 0.5 * (lo + hi)
        r = float(np.max(np.linalg.norm(s[:, :3] - c, axis=1) + s[:, 3]))
        return c, max(r, 1e-9)

    @cached_property
    def two_sided(self) -> np.ndarray:
        """(P,) bool: the patch belongs to a shell with free seams, so its back
        can be seen and back-face culling would open a hole."""
        P = self.n_patches
        inc, ch = self.seam["incidences"], self.seam["chains"]
        n_side = np.bincount(inc["chain"], minlength=len(ch["degenerate"]))
        free_chain = (n_side < 2) & (ch["degenerate"] == 0)
        free_patch = np.zeros(P, bool)
        free_patch[inc["patch"][free_chain[inc["chain"]]]] = True
        # patches joined by a seam share a shell
        order = np.argsort(inc["chain"], kind="stable")
        c, p = inc["chain"][order], inc["patch"][order]
        same = c[1:] == c[:-1]
        g = coo_matrix((np.ones(int(same.sum())), (p[:-1][same], p[1:][same])), shape=(P, P))
        _, label = connected_components(g, directed=False)
        open_shell = np.zeros(label.max() + 1 if P else 0, bool)
        open_shell[label[free_patch]] = True
        return open_shell[label] if P else np.zeros(0, bool)


def load_scene(path) -> Scene:
    """Read and validate an ``.nmpack`` (raises ``ArtifactError`` on any problem)."""
    art = read_artifact(path, schema="nmcompile.pack")
    g = art.groups
    mat = g["patches"]["material"]
    rgba = g["materials"]["rgba"]
    default = np.array([0.75, 0.76, 0.78, 1.0], np.float32)
    patch_rgba = np.where((mat >= 0)[:, None], rgba[np.clip(mat, 0, max(len(rgba) - 1, 0))] if len(rgba)
                          else default, default).astype(np.float32)
    return Scene(path=str(path), patches=g["patches"], seam={k: g[f"seamgraph/{k}"] for k in SEAM_GROUPS},
                 atlas_normals=g["atlas"]["normals"], index_map=g["atlas"]["index_map"],
                 table=g["atlas"]["table"], patch_rgba=patch_rgba, attrs=art.attrs)
