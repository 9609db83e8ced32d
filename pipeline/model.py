"""The read artifact's arrays as NURBS objects, for every later stage.

The read stage stores patches, edges and pcurves as flat arrays plus CSR
offsets (``schemas/nmcompile.read-1.0.json``). This module turns one entry
back into a ``nurbs.Surface`` / ``nurbs.Curve`` and walks loops, so that no
stage re-implements the offsets arithmetic.

Example::

    art = read_artifact("model.read.h5")
    m = ReadModel(art.groups)
    s = m.surface(0)                       # nurbs.Surface of patch 0
    for loop in m.loops_of(0):             # outer loop first
        for use in m.uses_of(loop):
            c2d = m.pcurve(use)            # nurbs.Curve, 2D, same parameter as
            c3d = m.edge_curve(m.use_edge[use])   # the edge's 3D curve
"""

from __future__ import annotations

import numpy as np

from .nurbs import Curve, Surface


def patch_surface(patches: dict, i: int) -> Surface:
    """Patch ``i`` of a read-style ``patches`` group as a ``nurbs.Surface``."""
    p = patches
    nu, nv = int(p["n_poles_u"][i]), int(p["n_poles_v"][i])
    pw = p["poles"][p["poles_offsets"][i]:p["poles_offsets"][i + 1]].reshape(nu, nv, 4)
    return Surface(int(p["degree_u"][i]), int(p["degree_v"][i]),
                   p["knots_u"][p["knots_u_offsets"][i]:p["knots_u_offsets"][i + 1]],
                   p["knots_v"][p["knots_v_offsets"][i]:p["knots_v_offsets"][i + 1]],
                   pw, reversed=bool(p["reversed"][i]))


class ReadModel:
    """Read-only view of a read artifact's groups (dict of dicts of arrays)."""

    def __init__(self, groups: dict):
        self.g = groups
        p, l, u, e = groups["patches"], groups["loops"], groups["uses"], groups["edges"]
        self.n_patches = len(p["face_id"])
        self.n_loops = len(l["patch"])
        self.n_uses = len(u["edge"])
        self.n_edges = len(e["degree"])
        self.use_edge = u["edge"]
        self.use_reversed = u["reversed"].astype(bool)
        self.use_range = u["range"]
        self.edge_range = e["range"]
        self.edge_degenerate = e["degenerate"].astype(bool)
        self.patch_reversed = p["reversed"].astype(bool)

    # ---- patches
    def surface(self, i: int) -> Surface:
        return patch_surface(self.g["patches"], i)

    def domain(self, i: int) -> np.ndarray:
        """Trimmed parameter bounds (umin, umax, vmin, vmax)."""
        return self.g["patches"]["domain"][i]

    def loops_of(self, i: int) -> range:
        off = self.g["patches"]["loop_offsets"]
        return range(int(off[i]), int(off[i + 1]))

    def is_outer(self, loop: int) -> bool:
        return bool(self.g["loops"]["outer"][loop])

    def uses_of(self, loop: int) -> range:
        off = self.g["loops"]["use_offsets"]
        return range(int(off[loop]), int(off[loop + 1]))

    # ---- curves
    def pcurve(self, use: int) -> Curve:
        u = self.g["uses"]
        k0, k1 = u["knots_offsets"][use], u["knots_offsets"][use + 1]
        p0, p1 = u["poles_offsets"][use], u["poles_offsets"][use + 1]
        return Curve(int(u["degree"][use]), u["knots"][k0:k1], u["poles"][p0:p1])

    def edge_curve(self, edge: int) -> Curve:
        e = self.g["edges"]
        k0, k1 = e["knots_offsets"][edge], e["knots_offsets"][edge + 1]
        p0, p1 = e["poles_offsets"][edge], e["poles_offsets"][edge + 1]
        return Curve(int(e["degree"][edge]), e["knots"][k0:k1], e["poles"][p0:p1])

    def edge_faces(self, edge: int) -> np.ndarray:
        e = self.g["edges"]
        return e["faces"][e["face_offsets"][edge]:e["face_offsets"][edge + 1]]

    def use_params(self, use: int, n: int) -> np.ndarray:
        """n parameters along a use, in the loop's direction of travel."""
        a, b = self.use_range[use]
        t = np.linspace(a, b, n)
        return t[::-1] if self.use_reversed[use] else t
