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


# The geometry of a patch as every stage after read carries it forward.
PATCH_KEYS = ("face_id", "instance", "degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u",
              "knots_u_offsets", "knots_v", "knots_v_offsets", "poles", "poles_offsets", "rational",
              "reversed", "domain", "material")
# flat per-pole arrays and their offsets; texfit's (s, t) poles and the pack's
# 5D control points and weights follow the poles
CSR_KEYS = {"knots_u": "knots_u_offsets", "knots_v": "knots_v_offsets", "poles": "poles_offsets",
            "tex_poles": "poles_offsets", "control_points": "poles_offsets", "weights": "poles_offsets"}
# bytes of the stretch grid (17 x 17 float32 (s, t)) that the NURBS texture replaces
GRID_BYTES = 17 * 17 * 2 * 4


class Patches(dict):
    """A ``patches`` group: {name: array}, one entry per patch or CSR-flat per pole.

    Read-style groups hold homogeneous ``poles`` (x w, y w, z w, w); the
    ``.nmpack`` holds 5D ``control_points`` (x, y, z, s, t) and ``weights``.
    Either way ``surface(i)`` is patch i's geometry and ``texture_surface(i)``
    its texture NURBS t(u, v) (same knots and weights), and ``take(idx)`` a
    subset with its offsets rebuilt.

    Example::

        geo = Patches.of(art.groups["patches"])     # the geometry keys only
        s = geo.surface(3); part = geo.take(np.array([3, 7]))
    """

    @classmethod
    def of(cls, group: dict, keys=PATCH_KEYS) -> "Patches":
        return cls({k: group[k] for k in keys})

    @property
    def n_patches(self) -> int:
        return len(self["degree_u"])

    def _slice(self, key: str, i: int):
        off = self[CSR_KEYS[key]]
        return self[key][off[i]:off[i + 1]]

    def _homogeneous(self, i: int, texture: bool) -> np.ndarray:
        nu, nv = int(self["n_poles_u"][i]), int(self["n_poles_v"][i])
        if "poles" in self:
            pw = self._slice("poles", i)
            if not texture:
                return pw.reshape(nu, nv, 4)
            w = pw[:, 3:].astype(np.float64)
            st = self._slice("tex_poles", i).astype(np.float64)
        else:
            cp = self._slice("control_points", i).astype(np.float64)
            w = self._slice("weights", i).astype(np.float64)[:, None]
            st = cp[:, 3:5]
            if not texture:
                return np.concatenate([cp[:, :3] * w, w], axis=1).reshape(nu, nv, 4)
        xyz = np.column_stack([st, np.zeros(len(st))])
        return np.concatenate([xyz * w, w], axis=1).reshape(nu, nv, 4)

    def _make(self, i: int, pw: np.ndarray) -> Surface:
        return Surface(int(self["degree_u"][i]), int(self["degree_v"][i]), self._slice("knots_u", i),
                       self._slice("knots_v", i), pw, reversed=bool(self["reversed"][i]))

    def kernel_arrays(self, texture: bool = False) -> dict:
        """Every patch's geometry as the CSR kernels take it (``nurbs.csr_points``,
        ``nurbs.csr_derivs_grids``, ``nurbs.csr_normals_grids``): degrees ``pu``, ``pv``, pole
        counts ``nu``, ``nv``, knots ``ku``, ``kv`` with offsets ``kuo``, ``kvo``, homogeneous
        poles ``Pw`` (rows of (x w, y w, z w, w), float64, with the bits ``surface(i)`` has)
        with offsets ``po``, and ``reversed``; with ``texture``, the texture NURBS' instead
        (rows of (s w, t w, 0, w): ``texture_surface(i)``'s)."""
        if "poles" in self:
            Pw = np.asarray(self["poles"], np.float64)
            if texture:
                w = Pw[:, 3:]
                st = np.asarray(self["tex_poles"]).astype(np.float64)
                Pw = np.concatenate([st * w, np.zeros_like(w), w], axis=1)
        else:
            cp = np.asarray(self["control_points"]).astype(np.float64)
            w = np.asarray(self["weights"]).astype(np.float64)[:, None]
            xyz = np.column_stack([cp[:, 3:5], np.zeros(len(cp))]) if texture else cp[:, :3]
            Pw = np.concatenate([xyz * w, w], axis=1)
        i64 = lambda k: np.ascontiguousarray(self[k], np.int64)  # noqa: E731
        return dict(pu=i64("degree_u"), pv=i64("degree_v"), nu=i64("n_poles_u"), nv=i64("n_poles_v"),
                    ku=np.ascontiguousarray(self["knots_u"], np.float64), kuo=i64("knots_u_offsets"),
                    kv=np.ascontiguousarray(self["knots_v"], np.float64), kvo=i64("knots_v_offsets"),
                    Pw=np.ascontiguousarray(Pw), po=i64("poles_offsets"),
                    reversed=np.asarray(self["reversed"], bool))

    def surface(self, i: int) -> Surface:
        """Patch ``i`` as a ``nurbs.Surface`` (x, y, z)."""
        return self._make(i, self._homogeneous(i, texture=False))

    def texture_surface(self, i: int) -> Surface:
        """The texture NURBS of patch ``i``: (s, t, 0) with the geometry's knots and weights."""
        return self._make(i, self._homogeneous(i, texture=True))

    def take(self, idx) -> "Patches":
        """The patches ``idx`` (in that order), CSR arrays sliced and their offsets rebuilt.

        Offsets into other groups (a read group's ``loop_offsets``) are left
        out: a subset of patches has no loops of its own.
        """
        idx = np.asarray(idx, dtype=np.int64)
        out = Patches()
        for k, v in self.items():
            if k in CSR_KEYS.values() or k.endswith("_offsets"):
                continue
            if k in CSR_KEYS:
                out[k], out[CSR_KEYS[k]] = csr_rows(v, self[CSR_KEYS[k]], idx)
            elif isinstance(v, list):
                out[k] = [v[i] for i in idx]
            else:
                out[k] = v[idx]
        return out


def csr_rows(values, offsets, idx) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``idx`` (in that order) of a CSR array: their values concatenated, and their offsets."""
    off = np.asarray(offsets, np.int64)
    idx = np.asarray(idx, np.int64)
    n = off[idx + 1] - off[idx]
    out_off = np.zeros(len(idx) + 1, np.int64)
    np.cumsum(n, out=out_off[1:])
    return np.asarray(values)[np.repeat(off[idx] - out_off[:-1], n) + np.arange(out_off[-1])], out_off


def carried_forward(groups: dict) -> dict:
    """The groups every stage after read carries forward unchanged: materials and instances."""
    m = groups["materials"]
    return {"materials": {"name": [str(x) for x in m["name"]], "rgba": m["rgba"]},
            # the placed instances (name paths, placements, which place the same part), carried to
            # the .nmpack for the glTF export's instancing
            "instances": instances(groups)}


def instances(groups: dict) -> dict:
    """The ``instances`` group with its placements and parts; artifacts from before read 1.3 (no
    ``part``) or stretch 1.1 (no ``transform``) get identity placements and one part per instance."""
    g = groups["instances"]
    names = [str(x) for x in g["name"]]
    n = len(names)
    ident = np.broadcast_to(np.hstack([np.eye(3), np.zeros((3, 1))]), (n, 3, 4))
    return {"name": names,
            "transform": np.array(g["transform"] if "transform" in g else ident, np.float64).reshape(n, 3, 4),
            "part": np.array(g["part"] if "part" in g else np.arange(n), np.int32)}


def patch_surface(patches: dict, i: int) -> Surface:
    """Patch ``i`` of a ``patches`` group as a ``nurbs.Surface``."""
    return Patches(patches).surface(i)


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
