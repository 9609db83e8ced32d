"""The read's face conversion spread over forked workers, with the sequential read's result.

``convert_faces(faces, topo, convert, jobs)`` returns what
``[convert(f, topo) for f in faces]`` returns and leaves ``topo`` as that
loop leaves it, byte for byte, whatever ``jobs`` is. The faces are cut into
``jobs`` contiguous runs; this process converts the first run into the real
``Topology`` while ``jobs - 1`` forks of it convert one run each into tables
of their own, and then takes the forks' faces over in order.

Why the forks' faces are not simply appended: the tables are not a pure
function of each face. Edge and vertex ids count first uses in face order,
and a face may convert differently depending on who made an edge's record
first (an edge that a NurbsConvert face recorded has no closed-form
parameter map, so a later face sharing it is converted by NurbsConvert too).
So a fork journals, per face, every table record it looked up and every one
it added, keyed by the shape's index in maps of all edges and vertices made
here before forking (a fork inherits them, so its shapes are the same
objects). A fork's face is taken over only if each record it used is, in
the real table at its turn, the same record (or one this face made itself
and the table does not have yet); its additions are then replayed into the
real table in its order, and its ids renumbered. Any other face (and every
face of a fork that did not come back) is converted again here, in its
turn, into the real table: at worst the sequential read, never other bytes.

Measured (laptop case, 1,875 faces, 2 cores, alternating runs on a noisy
machine): ``convert_faces`` 2.2-3.3 s sequentially, 1.9-2.3 s in 2
processes, not half: the fork's run is about 20 % slower than the same
number of faces here (it copies the pages it writes to), and its 3 MB
journal costs about 0.4 s to pickle and load (``forks``). The guarded read
as a whole: 5.03 -> 4.84 s, best of 6. No face of the 15 development and sample models
is converted again (``-vv`` logs the count). A fork costs a few ms; runs of
fewer than ``MIN_FACES`` faces are not worth one.

Nor are faces that convert fast. Measured in one process, alternating, 3 rounds (0.7.2):
``convert_faces`` of the pcb board's 1,476 planes 0.98-1.00 s sequentially, 1.43-1.56 s in
2 processes; the car body's 1,008 B-spline faces 0.65-0.89 s against 0.56-0.96 s; the laptop
case 2.86-3.53 s against 2.70-3.47 s. So the first ``SAMPLE_FACES`` faces are converted here
and timed before anything forks, and the read stays in one process below ``MIN_FACE_S`` per
face (pcb board 0.68 ms, car body 0.65 ms, laptop case 1.6 ms). The choice depends on the
clock; the result does not (the merge's guarantee). The forks die with this
process (PR_SET_PDEATHSIG), so the read's supervisor kills them with it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from . import forks as forks_

__all__ = ["MIN_FACES", "convert_faces"]

log = logging.getLogger("nmcompile.read")

MIN_FACES = 64  # per fork: below this the merge and the fork cost more than they save
SAMPLE_FACES = 64  # converted here first, timed: the model's cost per face
MIN_FACE_S = 1.2e-3  # per face: below this a fork's run costs more (its journal, its copied pages) than it saves


def convert_faces(faces: list, topo, convert: Callable, jobs: int) -> list:
    """``[convert(face, topo) for face in faces]``, spread over ``jobs`` processes (see the module notes)."""
    n = len(faces)
    runs = min(int(jobs), n // MIN_FACES)
    if runs < 2 or not forks_.possible():
        return [convert(f, topo) for f in faces]
    bounds = np.linspace(0, n, runs + 1).round().astype(np.int64)
    # the first faces here, timed: where a face converts faster than its journal travels, forks lose
    k0 = min(SAMPLE_FACES, int(bounds[1]))
    t = time.perf_counter()
    out = [convert(f, topo) for f in faces[:k0]]
    per_face = (time.perf_counter() - t) / max(k0, 1)
    if per_face < MIN_FACE_S:
        log.debug("face conversion in 1 process: %.2f ms per face (forks pay from %.2f ms)", 1e3 * per_face,
                  1e3 * MIN_FACE_S)
        return out + [convert(f, topo) for f in faces[k0:]]
    keys = _Keys(faces)
    forks = forks_.start_each(_convert_run, [(faces[bounds[k]:bounds[k + 1]], convert, keys) for k in range(1, runs)])
    with forks_.stopped_on_error(forks):
        out += [convert(f, topo) for f in faces[k0:bounds[1]]]
    merge = _Merge(topo, keys, convert)
    for k, fork in enumerate(forks, start=1):
        journal = forks_.result(fork)
        run = faces[bounds[k]:bounds[k + 1]]
        if journal is None:
            log.debug("face conversion: process %d of %d came back without its faces; converted here", k, runs)
            out += [merge.take(f, None, None) for f in run]
        else:
            out += [merge.take(f, j, journal) for f, j in zip(run, journal["faces"])]
    log.debug("face conversion in %d processes: %d faces, %d converted again here", runs, n, merge.again)
    return out


class _Keys:
    """Indices (from 1) of every edge and vertex of the faces: the shapes' names shared with the forks."""

    def __init__(self, faces):
        from OCP.TopAbs import TopAbs_EDGE, TopAbs_VERTEX
        from OCP.TopExp import TopExp
        from OCP.TopTools import TopTools_IndexedMapOfShape

        self.edges, self.vertices = TopTools_IndexedMapOfShape(), TopTools_IndexedMapOfShape()
        for f in faces:
            TopExp.MapShapes_s(f, TopAbs_EDGE, self.edges)
            TopExp.MapShapes_s(f, TopAbs_VERTEX, self.vertices)


# --------------------------------------------------------------------------
# In a fork


def _convert_run(run: list, convert: Callable, keys: _Keys) -> dict:
    """The run converted into tables of this fork's own, with the journal the merge needs:
    each table record once (``edges``, ``vertices``: by this fork's ids, vertices of edges by key)
    and, per face, its result (ids by key), the edge records it looked up (by this fork's id, or
    inline when they never entered the table), the vertex keys it looked up, and what it added."""
    from .cad_faces import Topology

    class Journal(Topology):
        def __init__(self):
            super().__init__()
            self.vkey, self.ekey = [], []  # this fork's ids -> keys
            self.rid = {}  # id() of a table record -> this fork's edge id

        def begin(self):
            self.looked_e, self.looked_v, self.adds, self.lost = [], [], [], False
            self.made_e, self.made_v = set(), set()  # keys of the records this face made

        def _key(self, table, shape) -> int:
            k = table.FindIndex(shape)
            self.lost |= k == 0
            return k

        def vertex(self, v):
            n = len(self.vertices)
            idx = super().vertex(v)
            key = self._key(keys.vertices, v)
            if len(self.vertices) > n:
                self.vkey.append(key)
                self.made_v.add(key)
                self.adds.append(("v", key, idx))
            self.looked_v.append(key)
            return idx

        def prepare_edge(self, edge, pending):
            found = self.edge_map.FindIndex(edge)
            rec = super().prepare_edge(edge, pending)
            key = self._key(keys.edges, edge)
            if not found:
                self.made_e.add(key)  # a pending record: this face's
            self.looked_e.append((key, rec))
            return rec

        def commit_edge(self, rec):
            n = len(self.edges)
            idx = super().commit_edge(rec)
            if len(self.edges) > n:
                self._added(idx)
            return idx

        def edge(self, orig_edge, conv_edge):
            n = len(self.edges)
            idx = super().edge(orig_edge, conv_edge)
            if len(self.edges) > n:
                self._added(idx)
            self.looked_e.append((self._key(keys.edges, orig_edge), self.edges[idx]))
            return idx

        def _added(self, idx):
            key = self._key(keys.edges, self.edges[idx]["shape"])
            self.ekey.append(key)
            self.rid[id(self.edges[idx])] = idx
            self.made_e.add(key)
            self.adds.append(("e", key, idx))

    topo = Journal()
    faces = []
    for face in run:
        topo.begin()
        out = convert(face, topo)
        if out[0] == "ok":
            _, loops, _, _ = out[1]
            for _, uses in loops:
                for u in uses:  # ids by key
                    u.edge, u.v_start, u.v_end = topo.ekey[u.edge], topo.vkey[u.v_start], topo.vkey[u.v_end]
        looked = [(key, topo.rid[id(r)] if id(r) in topo.rid else _plain(r, topo.vkey)) for key, r in topo.looked_e]
        faces.append(dict(out=out, looked_e=looked, looked_v=topo.looked_v, adds=topo.adds,
                          made_e=topo.made_e, made_v=topo.made_v, lost=topo.lost))
    return dict(faces=faces, edges=[_plain(r, topo.vkey) for r in topo.edges], vertices=topo.vertices)


def _plain(rec: dict, vkey: list) -> dict:
    """An edge record without its shape, its vertices by key (comparable across processes)."""
    return {k: (tuple(vkey[v] for v in rec["vertices"]) if k == "vertices" else v)
            for k, v in rec.items() if k not in ("shape", "faces")}


# --------------------------------------------------------------------------
# Back here


class _Merge:
    """Takes forks' faces over into the real tables, or converts them again here."""

    def __init__(self, topo, keys: _Keys, convert: Callable):
        self.topo, self.keys, self.convert = topo, keys, convert
        self.vkey: list[int] = []  # the real vertex ids -> keys (edge records name vertices by key)
        self.eid: dict[int, int] = {}  # keys -> the real tables' ids
        self.vid: dict[int, int] = {}
        self.again = 0  # faces converted again here
        self._sync()

    def _sync(self):
        """Name the real tables' entries made here since the last call."""
        t, k = self.topo, self.keys
        for i in range(len(self.vkey), len(t.vertices)):
            key = k.vertices.FindIndex(t.vertex_map.FindKey(i + 1))
            self.vkey.append(key)
            self.vid[key] = i
        for i in range(len(self.eid), len(t.edges)):
            self.eid[k.edges.FindIndex(t.edge_map.FindKey(i + 1))] = i

    def take(self, face, j: dict | None, journal: dict | None):
        """The face's result in the real tables: the fork's (``j``, its journal entry), or converted here."""
        if j is None or not self._agrees(j, journal):
            self.again += 1
            out = self.convert(face, self.topo)
            self._sync()
            return out
        self._replay(j, journal)
        out = j["out"]
        if out[0] == "ok":
            for _, uses in out[1][1]:
                for u in uses:
                    u.edge, u.v_start, u.v_end = self.eid[u.edge], self.vid[u.v_start], self.vid[u.v_end]
        return out

    def _agrees(self, j: dict, journal: dict) -> bool:
        """Whether the face, converted here in its turn, would have used the records it used there."""
        if j["lost"]:
            return False
        for key in j["looked_v"]:  # vertex records are the vertex's own: only the numbering can differ
            if key not in self.vid and key not in j["made_v"]:
                return False
        for key, rec in j["looked_e"]:
            rec = journal["edges"][rec] if isinstance(rec, int) else rec
            i = self.eid.get(key)
            if i is None:
                if key not in j["made_e"]:
                    return False
            elif not _same_record(_plain(self.topo.edges[i], self.vkey), rec):
                return False
        return True

    def _replay(self, j: dict, journal: dict):
        from OCP.TopAbs import TopAbs_FORWARD
        from OCP.TopoDS import TopoDS

        t = self.topo
        for kind, key, i in j["adds"]:
            if kind == "v" and key not in self.vid:
                t.vertex_map.Add(self.keys.vertices.FindKey(key))
                t.vertices.append(journal["vertices"][i])
                self.vid[key] = len(t.vertices) - 1
                self.vkey.append(key)
            elif kind == "e" and key not in self.eid:
                rec = journal["edges"][i]
                shape = TopoDS.Edge_s(self.keys.edges.FindKey(key).Oriented(TopAbs_FORWARD))
                t.edge_map.Add(shape)
                t.edges.append(dict(rec, vertices=tuple(self.vid[v] for v in rec["vertices"]), shape=shape,
                                    faces=set()))
                self.eid[key] = len(t.edges) - 1


def _same_record(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k, x in a.items():
        y = b[k]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.dtype == y.dtype
                    and x.shape == y.shape and x.tobytes() == y.tobytes()):
                return False
        elif k == "map":
            if (x is None) != (y is None) or isinstance(x, str) != isinstance(y, str):
                return False
            if isinstance(x, str):
                if x != y:
                    return False
            elif x is not None and not (type(x) is type(y) and x.shift == y.shift and x.b.tobytes() == y.b.tobytes()):
                return False
        elif x != y:
            return False
    return True
