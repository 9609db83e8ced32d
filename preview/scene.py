"""The previewer's runtime view of an ``.nmpack``: patches as 5D NURBS, the Seam Graph, the atlas.

The runtime side of the ``.nmpack`` (this module, ``lod``, ``tessellate``,
``view``) imports the artifact layer, the NURBS evaluator, ``model.Patches``,
the pack's value checks (``nmcompile.pack_numbers``) and the Seam Graph cut
(``nmcompile.seamcut``), and nothing of the compiler's stages or CLI
(``tests/test_preview_runtime.py`` checks it). The previewer reads nothing
but the ``.nmpack`` (through the artifact layer and ``pack_problems``, so a
damaged or foreign file, bad numbers included, is refused with the same
one-line errors as ``nmcompile check``, before any work).  Every patch
becomes two ``nurbs.Surface`` objects with the same knots and weights
(``Patches.surface`` / ``texture_surface``): ``geometry`` (x, y, z) and
``texture`` (s, t), so a vertex's position and texture coordinates come
from the same basis functions.  Culling and LOD distances use the pack's
bounding spheres (``patches/bounding_sphere``, which enclose the trimmed
patch).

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

from nmcompile.artifact import ArtifactError
from nmcompile.model import Patches, instances
from nmcompile.nurbs import Surface
from nmcompile.pack_codec import read_pack
from nmcompile.pack_numbers import pack_problems

SEAM_GROUPS = ("patches", "loops", "points", "chains", "incidences")


@dataclass
class Scene:
    """Arrays of one ``.nmpack``, ready for per-frame work."""

    path: str
    patches: Patches  # the pack's ``patches`` group (5D control points and weights)
    seam: dict  # the Seam Graph groups, as ``nmcompile.seamcut.cut`` takes them
    atlas_normals: np.ndarray  # (AH, AW, 3) float16
    index_map: np.ndarray  # (AH, AW) uint16
    table: np.ndarray  # (8192, 3) float32
    patch_rgba: np.ndarray  # (P, 4) float32, the patch's material colour
    attrs: dict = field(default_factory=dict)
    instance_names: list = field(default_factory=list)  # per instance, its name path ("asm/sub/part")
    # per instance, its placement (3x4) and the first instance placing the same part (pack 2.2;
    # identity and itself for older packs)
    instance_transforms: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 4)))
    instance_parts: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    material_names: list = field(default_factory=list)

    @property
    def n_patches(self) -> int:
        return len(self.patches["face_id"])

    @cached_property
    def geometry(self) -> list[Surface]:
        return [self.patches.surface(i) for i in range(self.n_patches)]

    @cached_property
    def texture(self) -> list[Surface]:
        return [self.patches.texture_surface(i) for i in range(self.n_patches)]

    @property
    def spheres(self) -> np.ndarray:
        """(P, 4) centre and radius around each trimmed patch, from the pack."""
        return self.patches["bounding_sphere"]

    @cached_property
    def proxy(self):
        """Each patch's coarse proxy (``nearest.PatchProxy``): the nearest
        visible point of a frame, and the points ``auto_camera`` frames."""
        from .nearest import scene_proxy

        return scene_proxy(self)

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
        """(P,) bool: the patch's back can be seen, so it is shaded two-sided
        and back-face culling would open a hole.

        A pack of schema 1.1 says so itself (``patches/two_sided``: the sew
        stage's orientation step marks patches of ambiguous orientation and
        of open shells, after turning soups consistently outward). A 1.0
        pack, whose soups keep the file's per-face orientation, falls back
        to: the patch belongs to a shell with free seams."""
        if "two_sided" in self.patches:
            return np.asarray(self.patches["two_sided"], bool)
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
    """Read and validate an ``.nmpack`` (raises ``ArtifactError`` on any problem): its
    schema, then its numbers and consistency (``nmcompile.pack_numbers.pack_problems``,
    what ``nmcompile check`` runs), before any per-patch work. Any 1.x or 2.x pack: the
    arrays come in the 1.1 layout (``pack_codec.read_pack`` dequantizes a compact 2.0 pack)."""
    art = read_pack(path)
    problems = pack_problems(art.groups, art.attrs)
    if problems:
        raise ArtifactError.from_problems(path, problems)
    g = art.groups
    inst = instances(g)
    mat = g["patches"]["material"]
    rgba = g["materials"]["rgba"]
    default = np.array([0.75, 0.76, 0.78, 1.0], np.float32)
    patch_rgba = np.where((mat >= 0)[:, None], rgba[np.clip(mat, 0, max(len(rgba) - 1, 0))] if len(rgba)
                          else default, default).astype(np.float32)
    return Scene(path=str(path), patches=Patches(g["patches"]), seam={k: g[f"seamgraph/{k}"] for k in SEAM_GROUPS},
                 atlas_normals=g["atlas"]["normals"], index_map=g["atlas"]["index_map"],
                 table=g["atlas"]["table"], patch_rgba=patch_rgba, attrs=art.attrs,
                 instance_names=inst["name"], instance_transforms=inst["transform"], instance_parts=inst["part"],
                 material_names=[str(x) for x in g["materials"]["name"]])
