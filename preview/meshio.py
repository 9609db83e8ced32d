"""Triangles of a frame or of a cut as binary PLY, so anyone can check them with their own tools.

``nmpreview X.nmpack --mesh-out FRAME.ply`` writes the triangles of the
frame the camera options describe; with ``--patch-errors ERRORS.json`` it
writes the cut for one error per patch instead (``lod.tessellate_cut``:
every patch with a finite error, no culling).

The file (``write_ply``), binary little-endian PLY 1.0::

    element vertex N      property double x / y / z      (float64, mm)
    element face M        property list uchar int vertex_indices
                          property int patch             (the .nmpack's patch index)

Vertices are the per-patch meshes concatenated in patch order (a vertex
belongs to one patch; triangles are counter-clockwise seen from the face's
normal side).  Positions are float64 because seam vertices take their 3D
position from the Seam Graph, so the copies of one seam point on its patches
are bitwise equal: welding by exact position (``weld``) is the crack check,
no tolerance involved.  Equal inputs give equal bytes (no time stamp in the
header; patches in ascending order).

Example::

    meshes, _ = lod.tessellate_cut(scene, errors)     # {patch: PatchMesh}, the cut
    xyz, tri, patch = concatenate(meshes)
    write_ply("cut.ply", xyz, tri, patch, comments=["wheel_rim.nmpack"])
    m = read_ply("cut.ply")                           # dict xyz, triangles, patch, comments
    vid, tri_w, keep = weld(m["xyz"], m["triangles"])
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nmcompile.files import atomic_write

__all__ = ["concatenate", "edge_counts", "read_ply", "weld", "write_ply"]

FACE_DTYPE = np.dtype([("n", "u1"), ("v", "<i4", (3,)), ("patch", "<i4")])  # packed: 17 bytes
VERTEX_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8")])


def concatenate(meshes: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz (n, 3) float64, triangles (m, 3) int64, patch (m,) int32) of the
    meshes ``{patch: PatchMesh}``, in ascending patch order."""
    keys = sorted(meshes)
    xyz = [np.asarray(meshes[k].xyz, np.float64).reshape(-1, 3) for k in keys]
    tri = [np.asarray(meshes[k].triangles, np.int64).reshape(-1, 3) for k in keys]
    base = np.concatenate([[0], np.cumsum([len(x) for x in xyz])]).astype(np.int64)
    n_tri = np.array([len(t) for t in tri], np.int64)
    patch = np.repeat(np.array(keys, np.int32), n_tri)
    if not keys:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
    return np.concatenate(xyz), np.concatenate([t + b for t, b in zip(tri, base[:-1])]), patch


# --------------------------------------------------------------------------
# the file


def ply_bytes(xyz, triangles, patch, comments=()) -> bytes:
    """The PLY file's bytes (see the module docstring for the layout)."""
    xyz = np.ascontiguousarray(xyz, dtype="<f8").reshape(-1, 3)
    triangles = np.asarray(triangles).reshape(-1, 3)
    patch = np.asarray(patch).reshape(-1)
    if len(patch) != len(triangles):
        raise ValueError("ply: one patch id per triangle")
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(xyz)):
        raise ValueError("ply: triangle index out of range")
    if len(xyz) >= 2**31:
        raise ValueError("ply: too many vertices for int indices")
    head = ["ply", "format binary_little_endian 1.0"]
    for c in comments:
        c = " ".join(str(c).split())  # one line each
        head.append(f"comment {c}")
    head += [f"element vertex {len(xyz)}", "property double x", "property double y", "property double z",
             f"element face {len(triangles)}", "property list uchar int vertex_indices", "property int patch",
             "end_header"]
    faces = np.empty(len(triangles), FACE_DTYPE)
    faces["n"] = 3
    faces["v"] = triangles
    faces["patch"] = patch
    return ("\n".join(head) + "\n").encode("ascii") + xyz.tobytes() + faces.tobytes()


def write_ply(path, xyz, triangles, patch, comments=()) -> None:
    """Write the PLY atomically (``nmcompile.files.atomic_write``): whole or not at all."""
    data = ply_bytes(xyz, triangles, patch, comments)
    atomic_write(path, lambda tmp: Path(tmp).write_bytes(data))


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
              "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_ply(path) -> dict:
    """Read a binary little-endian PLY of triangles: ``xyz`` (float64),
    ``triangles`` (int64), ``patch`` (int32, or None when the faces have no
    such property) and ``comments``.  Fixed-size properties in any order;
    the face list must be the first face property and hold triangles only."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    body = end + len(b"end_header\n")
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary_little_endian PLY is read")
    elements, comments = [], []
    for ln in lines[2:]:
        w = ln.split()
        if not w:
            continue
        if w[0] == "comment":
            comments.append(ln[len("comment "):])
        elif w[0] == "element":
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property":
            elements[-1][2].append(w[1:])
    out = dict(comments=comments, patch=None, xyz=np.zeros((0, 3)), triangles=np.zeros((0, 3), np.int64))
    pos = body
    for name, count, props in elements:
        fields = []
        for p in props:
            if p[0] == "list":
                if p[1] not in ("uchar", "uint8"):
                    raise ValueError(f"{path}: list counts must be uchar")
                fields += [("n", "u1"), (p[3], _PLY_TYPES[p[2]], (3,))]
            else:
                fields.append((p[1], _PLY_TYPES[p[0]]))
        dt = np.dtype(fields)
        a = np.frombuffer(data, dt, count, pos)
        pos += dt.itemsize * count
        if name == "vertex":
            out["xyz"] = np.column_stack([a["x"], a["y"], a["z"]]).astype(np.float64)
        elif name == "face":
            if count and not np.all(a["n"] == 3):
                raise ValueError(f"{path}: faces must be triangles")
            out["triangles"] = a["vertex_indices"].astype(np.int64).reshape(-1, 3)
            if "patch" in dt.names:
                out["patch"] = a["patch"].astype(np.int32)
    if pos != len(data):
        raise ValueError(f"{path}: {len(data) - pos} bytes after the last element")
    return out


# --------------------------------------------------------------------------
# checks


def weld(xyz, triangles):
    """Weld vertices with bitwise equal positions: (vertex id per input
    vertex, welded triangles, mask of the triangles kept -- those whose three
    welded vertices differ; a triangle with two corners on one point, e.g.
    along a collapsed seam, has no area and no edge of its own)."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
    xyz = xyz + 0.0  # -0.0 and 0.0 are one position
    _, vid = np.unique(xyz.view(np.dtype((np.void, 24))).ravel(), return_inverse=True)
    t = vid.ravel()[np.asarray(triangles, np.int64)]
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    return vid.ravel(), t, keep


def edge_counts(triangles) -> dict:
    """Undirected edges of the triangles by how many triangles use them:
    ``boundary`` (1), ``manifold`` (2), ``non_manifold`` (> 2) and
    ``inconsistent`` (used twice in the same direction: the two sides
    disagree on orientation)."""
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    d = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    u = np.sort(d, axis=1)
    _, cnt = np.unique(u, axis=0, return_counts=True)
    _, dcnt = np.unique(d, axis=0, return_counts=True)
    return dict(edges=int(len(cnt)), boundary=int(np.sum(cnt == 1)), manifold=int(np.sum(cnt == 2)),
                non_manifold=int(np.sum(cnt > 2)), inconsistent=int(np.sum(dcnt > 1)))
