"""An independent oracle: distances from points to the *trimmed* OCCT face of their patch.

Ground truth is Open CASCADE, not our evaluator: the model file is read
with the read stage's own document walk (``cad_assembly.load_model``: XCAF,
placements applied, coordinates in mm), and the faces are numbered as the
read stage numbers them (``cad_faces.collect_faces``: distinct located faces
in ``TopExp_Explorer`` order over the placed parts, skipped faces
included), so a patch's ``face_id`` in the read artifact or the ``.nmpack``
is an index into ``TrimmedFaces.faces`` and its ``instance`` must match.
The faces are located (``shape.Moved(placement)``), so every distance is in
world placement.

Distance of a point p to the trimmed face F (``TrimmedFaces.distances``):

1. project p on F's surface (``ShapeAnalysis_Surface``): ``NextValueOfUV``
   from a parameter hint when the caller has one (the tessellation's own
   barycentric (u, v): a start for Newton only; OCCT falls back to the
   global ``ValueOfUV`` when it fails), else ``ValueOfUV``;
2. classify the projected (u, v) against F's trim (``BRepTopAdaptor_FClass2d``,
   the face's tolerance): IN or ON -> the projection's gap is the distance
   (the closest point of the untrimmed surface lies on the trimmed face; a
   local projection from a hint is a point of the face too, so the value is
   never below the true distance);
3. OUT -> ``BRepExtrema_DistShapeShape`` between a vertex at p and F: the
   exact distance to the trimmed face (its boundary, in practice).

Cost on this machine (wheel_rim, 1e-3 x size, 53k points): about 5 us per
point on analytic faces and 10-100 us on B-spline and revolved faces with a
hint (185-474 us without), 16 us per classification, 250 us per OUT point
(a few %).  OCP has no batched projection, so the loop over points is here,
in the oracle, one OCP call per point.

Example::

    faces = TrimmedFaces("wheel_rim.step")
    d, status = faces.distances(face_id, points, uv_hint=uv)    # mm, 'IN'/'ON'/'OUT' counts
    pts, uv, tri_of = sample_triangles(xyz, triangles, 8, rng, uv=mesh_uv)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["TrimmedFaces", "sample_triangles", "mesh_distances"]


class TrimmedFaces:
    """The OCCT faces of one model file, indexed by the read stage's face id."""

    def __init__(self, path):
        from OCP.TopAbs import TopAbs_FACE
        from OCP.TopExp import TopExp_Explorer
        from OCP.TopoDS import TopoDS
        from OCP.TopTools import TopTools_IndexedMapOfShape

        from nmcompile.cad_assembly import detect_format, load_model

        self.path = Path(path)
        self.leaves = load_model(self.path, detect_format(self.path, "auto"))[0]  # (leaves, unit, ...)
        face_map = TopTools_IndexedMapOfShape()
        self.faces, self.instance = [], []
        for inst, leaf in enumerate(self.leaves):
            ex = TopExp_Explorer(leaf.shape, TopAbs_FACE)
            while ex.More():
                face = TopoDS.Face_s(ex.Current())
                ex.Next()
                if face_map.FindIndex(face):
                    continue
                face_map.Add(face)
                self.faces.append(face)
                self.instance.append(inst)
        self._tools: dict = {}

    def face(self, face_id: int, instance: int | None = None):
        """The located TopoDS_Face of ``face_id`` (checked against ``instance``)."""
        if instance is not None and self.instance[face_id] != instance:
            raise AssertionError(f"face {face_id}: instance {self.instance[face_id]} in OCCT, {instance} in the pack")
        return self.faces[face_id]

    def _tool(self, face_id):
        if face_id not in self._tools:
            from OCP.BRep import BRep_Tool
            from OCP.BRepTopAdaptor import BRepTopAdaptor_FClass2d
            from OCP.ShapeAnalysis import ShapeAnalysis_Surface

            f = self.faces[face_id]
            self._tools[face_id] = (ShapeAnalysis_Surface(BRep_Tool.Surface_s(f)),
                                    BRepTopAdaptor_FClass2d(f, BRep_Tool.Tolerance_s(f)))
        return self._tools[face_id]

    def distances(self, face_id: int, points, uv_hint=None, instance: int | None = None,
                  recheck_above: float | None = 0.0):
        """Distance (mm) of each point (n, 3) to the trimmed face, and the
        counts of the projections classified IN, ON and OUT.

        With ``uv_hint``, a point whose hinted projection (``NextValueOfUV``)
        ends farther than ``recheck_above`` (mm; None: never) is projected
        again without the hint (``ValueOfUV``) and keeps the nearer of the
        two surface points: each is a real point of the surface, so the
        nearer bounds the distance better. The hinted one alone can stall:
        on race car nose face 8 at 1e-2x it gave 1.40e where the global
        projection (and scipy) find 0.41e."""
        from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeVertex
        from OCP.BRepExtrema import BRepExtrema_DistShapeShape
        from OCP.gp import gp_Pnt, gp_Pnt2d
        from OCP.TopAbs import TopAbs_OUT

        face = self.face(face_id, instance)
        sas, cls = self._tool(face_id)
        P = np.asarray(points, np.float64).reshape(-1, 3)
        n = len(P)
        d = np.empty(n)
        uv = np.empty((n, 2))
        prec = 1e-9 * max(1.0, float(np.abs(P).max()) if n else 1.0)
        if uv_hint is None:
            for j, p in enumerate(P.tolist()):
                q = sas.ValueOfUV(gp_Pnt(*p), prec)
                uv[j] = q.X(), q.Y()
                d[j] = sas.Gap()
        else:
            H = np.asarray(uv_hint, np.float64).reshape(-1, 2).tolist()
            for j, (p, h) in enumerate(zip(P.tolist(), H)):
                q = sas.NextValueOfUV(gp_Pnt2d(*h), gp_Pnt(*p), prec, -1.0)
                uv[j] = q.X(), q.Y()
                d[j] = sas.Gap()
                if recheck_above is not None and d[j] > recheck_above:
                    q = sas.ValueOfUV(gp_Pnt(*p), prec)
                    if sas.Gap() < d[j]:
                        uv[j] = q.X(), q.Y()
                        d[j] = sas.Gap()
        state = np.array([int(cls.Perform(gp_Pnt2d(*q))) for q in uv.tolist()], np.int64)
        out = np.nonzero(state == int(TopAbs_OUT))[0]
        for j in out.tolist():
            dss = BRepExtrema_DistShapeShape(BRepBuilderAPI_MakeVertex(gp_Pnt(*P[j].tolist())).Vertex(), face)
            if not dss.IsDone():
                raise AssertionError(f"face {face_id}: BRepExtrema_DistShapeShape failed at {P[j].tolist()}")
            d[j] = dss.Value()
        from OCP.TopAbs import TopAbs_IN, TopAbs_ON

        counts = dict(IN=int(np.sum(state == int(TopAbs_IN))), ON=int(np.sum(state == int(TopAbs_ON))),
                      OUT=int(len(out)))
        return d, counts


def sample_triangles(xyz, triangles, per_triangle: int, rng, uv=None, area_ref: float | None = None):
    """Points on every triangle: its centroid, its three edge midpoints (where
    a chord across a curved surface strays most) and ``per_triangle`` random
    points (uniform barycentric, seeded ``rng``), plus, with ``area_ref``
    (mm^2), ceil(area / area_ref) - 1 more random points, so that large
    triangles get the same density as small ones.  Returns the points (n, 3),
    their (u, v) when the vertices' ``uv`` is given (else None), and the
    triangle of each point."""
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    X = np.asarray(xyz, np.float64)
    m = len(t)
    extra = np.zeros(m, np.int64)
    if area_ref:
        area = 0.5 * np.linalg.norm(np.cross(X[t[:, 1]] - X[t[:, 0]], X[t[:, 2]] - X[t[:, 0]]), axis=1)
        extra = np.maximum(np.ceil(area / area_ref).astype(np.int64) - 1, 0)
    fixed = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5]])
    n_rand = per_triangle + extra
    tri_of = np.concatenate([np.repeat(np.arange(m), len(fixed)), np.repeat(np.arange(m), n_rand)])
    b = np.concatenate([np.tile(fixed, (m, 1)), rng.dirichlet(np.ones(3), size=int(n_rand.sum()))])
    order = np.argsort(tri_of, kind="stable")  # points grouped by triangle
    tri_of, b = tri_of[order], b[order]
    pts = np.einsum("nj,njd->nd", b, X[t[tri_of]])
    puv = None if uv is None else np.einsum("nj,njd->nd", b, np.asarray(uv, np.float64)[t[tri_of]])
    return pts, puv, tri_of


def mesh_distances(faces: TrimmedFaces, meshes, per_triangle: int = 8, seed: int = 0, area_ref=None):
    """Sample every triangle of every mesh and measure with the oracle.

    ``meshes``: iterable of (face_id, instance, xyz, triangles, uv or None).
    Returns the distances of all samples (one array, mesh after mesh), the
    largest distance per mesh, and the IN/ON/OUT counts."""
    rng = np.random.default_rng(seed)
    all_d, worst = [], []
    counts = dict(IN=0, ON=0, OUT=0)
    for face_id, instance, xyz, tri, uv in meshes:
        if not len(tri):
            worst.append(0.0)
            continue
        pts, puv, _ = sample_triangles(xyz, tri, per_triangle, rng, uv, area_ref)
        d, c = faces.distances(int(face_id), pts, puv, instance=None if instance is None else int(instance))
        all_d.append(d)
        worst.append(float(d.max()))
        for k in counts:
            counts[k] += c[k]
    return (np.concatenate(all_d) if all_d else np.zeros(0)), np.array(worst), counts
