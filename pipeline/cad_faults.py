"""Every face entity of a model file accounted for (part of the read stage).

After OCCT's transfer, ``face_faults`` compares the file's face entities
(``cad_scan.FileScan``) with the faces OCCT built: a face entity that did
not become a face, or that OCCT built from broken data (a dangling
reference, a curve it could not make), is listed with its entity id and the
reason (``FaceFaults``), so that no face vanishes silently; the read stage
lists them as skipped faces and ``--strict`` refuses them.
``broken_step_faces`` finds STEP faces whose entities failed to load before
the transfer, so that they can be taken out of their shells (OCCT half
repaired one into six faces otherwise).

On a sound file only a count check runs; the entity-by-entity matching
(about 1.7 s per 1,000 faces) runs only when the count or OCCT's messages
show a problem. OCP cannot map entities to numbers on handles passed back
from Python (``model.Number``, graph sharings), so the matching goes by
object identity and ``EntityFromShapeResult``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from .cad_scan import _IGES_FACES, _IGES_SURFACES, _STEP_FACES, _STEP_SHELLS, FileScan, _iges_params, \
    _iges_pointer, _iges_slots

__all__ = ["FaceFaults", "broken_step_faces", "face_faults"]

log = logging.getLogger("nmcompile.read")


# Face accounting: every face entity of the file becomes a face, or is listed


@dataclass
class FaceFaults:
    """The file's faces that must not become patches.

    ``rejected``: transferred faces (placement stripped) built from broken
    entities, with ``reason(face)``; ``missing``: reasons for face entities
    that never became a face (listed as skipped faces without a face id).
    """

    rejected: object = None  # TopTools_IndexedMapOfShape, or None
    reasons: list = field(default_factory=list)
    missing: list = field(default_factory=list)

    def reason(self, face):
        if self.rejected is None:
            return None
        from OCP.TopLoc import TopLoc_Location

        k = self.rejected.FindIndex(face.Located(TopLoc_Location()))
        return self.reasons[k - 1] if k else None


def _check_messages(check_list):
    """({entity number: fail messages}, {entity number: warnings}) of an OCCT check list."""
    fails: dict = {}
    warnings: dict = {}
    while check_list.More():
        c, num = check_list.Value(), check_list.Number()
        for out, n, get in ((fails, c.NbFails(), c.CFail), (warnings, c.NbWarnings(), c.CWarning)):
            if num > 0 and n:
                out.setdefault(num, []).extend(" ".join(get(i).split()) for i in range(1, n + 1))
        check_list.Next()
    return fails, warnings


def broken_step_faces(reader, scan: FileScan) -> dict:
    """STEP faces whose entities failed to load (a dangling or self reference,
    a wrong entity type): {entity number: reason}; they are taken out of their
    shells so that the transfer leaves them out, and are listed as missing.

    Load failures outside geometry and topology (units, PMI, presentation:
    306 of them on nist_ctc_02) concern no face and are left alone.
    """
    ws = reader.ChangeReader().WS()
    model = ws.Model()
    fails, _ = _check_messages(ws.ModelCheckList(False))
    fails = {n: m for n, m in fails.items()
             if model.Value(n).DynamicType().Name().startswith(("StepGeom_", "StepShape_"))}
    if not fails:
        return {}
    labels, types, _, _ = scan.entities()
    if len(labels) - 1 != model.NbEntities():
        log.debug("STEP entity table (%d) does not match OCCT's (%d)", len(labels) - 1, model.NbEntities())
        return {}
    refs, known = scan._table[4:6]
    broken: dict = {}
    for num, msgs in sorted(fails.items()):
        for f in scan.reach(num, up=True):
            broken.setdefault(f, f"{scan.label(f)}: not transferred: {_detail(scan, f, num, msgs)}")
        if types[num] in _STEP_SHELLS:  # its face list names something that is not a face
            for r in refs[num]:
                k = known.get(r)
                if k is None or types[k] not in _STEP_FACES + (b"ORIENTED_FACE",):
                    what = "is not defined" if k is None else f"is {types[k].decode() or 'unknown'}, not a face"
                    broken.setdefault(-r, f"#{r}: not transferred: {scan.label(num)} lists it as a face, but it {what}")
    _drop_from_shells(model, {n for n in broken if n > 0})
    return broken


def _entity_numbers(model):
    """{id(Python wrapper): entity number} for every entity of ``model``, and the wrappers.

    OCP's model.Number(entity) answers 0 for entities handed back from Python,
    so entities are named by the identity of their (unique, kept alive) wrappers.
    """
    ents = [model.Value(i) for i in range(1, model.NbEntities() + 1)]
    return {id(e): i for i, e in enumerate(ents, 1)}, ents


def _drop_from_shells(model, numbers: set) -> None:
    from OCP.StepShape import StepShape_ConnectedFaceSet, StepShape_HArray1OfFace, StepShape_OrientedFace

    number, ents = _entity_numbers(model)
    for e in ents:
        faces = e.CfsFaces() if isinstance(e, StepShape_ConnectedFaceSet) else None
        if faces is None:
            continue
        items = [faces.Value(i) for i in range(faces.Lower(), faces.Upper() + 1)]
        keep = [f for f in items if f is not None and number.get(
            id(f.FaceElement() if isinstance(f, StepShape_OrientedFace) else f)) not in numbers]
        if keep and len(keep) < len(items):
            arr = StepShape_HArray1OfFace(1, len(keep))
            for i, f in enumerate(keep, 1):
                arr.SetValue(i, f)
            e.SetCfsFaces(arr)


def _iges_faces(reader, model, number: dict, scan: FileScan):
    """(IGES face entities OCCT should transfer: {number}, {number: reason} for
    those with a dangling pointer, which OCCT drops without a word: an outer
    boundary pointing nowhere left the untrimmed surface)."""
    types = [0] + [model.Value(i).TypeNumber() for i in range(1, model.NbEntities() + 1)]
    faces = {i for i, t in enumerate(types) if t in _IGES_FACES}
    for i in range(1, reader.NbRootsForTransfer() + 1):  # free surfaces are faces too
        n = number.get(id(reader.RootForTransfer(i)), 0)
        if types[n] in _IGES_SURFACES:
            faces.add(n)
    nd, bad = len(scan.dlines), {}
    for n in sorted((i for i, t in enumerate(types) if t in (142, 143, 144, 510)), key=lambda i: (types[i] != 142, i)):
        t, p = _iges_params(scan, 2 * n - 1)
        for i, optional in _iges_slots(t, p):
            v = p[i] if i < len(p) else b""
            if not _iges_pointer(v, nd, optional):
                bad[n] = f"parameter {i} ({v.decode() or 'missing'}) of DE {2 * n - 1} points to no entity"
            elif t in (143, 144) and (int(v) + 1) // 2 in bad:
                bad[n] = bad[(int(v) + 1) // 2]
    return faces, {n: r for n, r in bad.items() if n in faces}


def face_faults(reader, fmt: str, scan: FileScan, leaves, broken: dict) -> FaceFaults:
    """Every face entity of the file either is a transferred face or is listed.

    Cheap when the file is sound: no transfer failure, no face OCCT says it
    left out, as many faces as face entities. Otherwise each transferred face
    is traced to its entity (the transfer's bindings) and faces built from
    entities whose sub-entities failed (a B-spline curve of degree 0 left a
    face with its natural, unbounded limits) are rejected.
    """
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopTools import TopTools_IndexedMapOfShape

    ws = (reader.ChangeReader() if fmt == "step" else reader).WS()
    model, tp = ws.Model(), ws.TransferReader().TransientProcess()
    faces, placed = TopTools_IndexedMapOfShape(), []  # every transferred face, placement stripped; as placed
    for leaf in leaves:
        exp = TopExp_Explorer(leaf.shape, TopAbs_FACE)
        while exp.More():
            if faces.Add(exp.Current().Located(TopLoc_Location())) > len(placed):
                placed.append(exp.Current())
            exp.Next()
    fails, warnings = _check_messages(tp.CheckList(False))
    lost = [n for n, w in warnings.items() if any("not mapped" in x or "not translated" in x for x in w)]
    number, ents = _entity_numbers(model) if fmt == "iges" or fails or lost or broken else ({}, [])
    if fmt == "step":
        expected, bad = scan.n_faces - sum(n > 0 for n in broken), dict(broken)
    else:
        want, bad = _iges_faces(reader, model, number, scan)
        expected = len(want)
    missing = sorted(bad.items()) if fmt == "step" else []
    if not fails and not lost and faces.Extent() == expected and (fmt == "step" or not bad):
        return FaceFaults(missing=[r for _, r in missing])
    if not number:
        number, ents = _entity_numbers(model)
    if fmt == "step":
        labels, types, _, _ = scan.entities()
        if len(labels) - 1 != model.NbEntities():  # cannot trace: say what is known
            lost_n = max(expected - faces.Extent(), 0)
            note = f"{lost_n} face entities of the file were not transferred" if lost_n else None
            return FaceFaults(missing=[r for _, r in missing] + ([note] if note else []))
        want = {i for i, t in enumerate(types) if t in _STEP_FACES} - set(broken)
    owner: dict = {}  # face index -> entity number
    tr = ws.TransferReader()
    for k in range(1, faces.Extent() + 1):  # O(faces x bindings) inside OCCT: 1.7 s for 1,008 faces
        # bound as placed (IGES 124 transforms), or part-local (STEP assemblies)
        n = number.get(id(tr.EntityFromShapeResult(placed[k - 1], 1)), 0) or \
            number.get(id(tr.EntityFromShapeResult(faces.FindKey(k), 1)), 0)
        if n and n not in want:  # IGES binds a trimmed face to its surface too: the face entity above it
            above = scan.reach(n, up=True, hit=want.__contains__)
            n = above[0] if len(above) == 1 else n
        if n:
            owner[k] = n
    traced: dict = {}  # face entity -> the failure at or below it, root causes first
    for n in sorted(fails, key=lambda n: (bool(scan.reach(n, up=False, hit=lambda m: m != n and m in fails)), n)):
        for f in scan.reach(n, up=True):
            traced.setdefault(f, _detail(scan, f, n, fails[n]))
    if fmt == "iges":
        traced.update({n: r for n, r in bad.items() if n not in traced})
    rejected, reasons = TopTools_IndexedMapOfShape(), []
    for k, n in sorted(owner.items()):
        if n in traced:
            rejected.Add(faces.FindKey(k))
            reasons.append(f"{scan.label(n)}: built from broken entities: {traced[n]}")
    got = set(owner.values())
    for n in sorted(want - got):
        missing.append((n, f"{scan.label(n)}: not transferred: {traced.get(n) or _why_lost(scan, n, fails, warnings)}"))
    log.debug("face accounting: %d faces, %d face entities, %d traced, %d rejected, %d missing",
              faces.Extent(), expected, len(owner), len(reasons), len(missing))
    return FaceFaults(rejected if reasons else None, reasons, [r for _, r in missing])


def _why_lost(scan: FileScan, n: int, fails: dict, warnings: dict) -> str:
    """What OCCT said about a face entity that did not become a face: a
    failure below it, its own warnings, else a failure above it (a solid)."""
    _, _, _, parents = scan.entities()
    todo, seen, above = list(parents[n]), set(), None
    while todo and above is None:
        m = todo.pop()
        above = m if m in fails else None
        seen.add(m)
        todo.extend(p for p in parents[m] if p not in seen)
    below = scan.reach(n, up=False, hit=fails.__contains__)
    for m, msgs in [(m, fails[m]) for m in below[:1]] + [(n, warnings.get(n)), (above, fails.get(above))]:
        if msgs:
            return _detail(scan, n, m, msgs)
    return "OCCT gave no reason"


def _detail(scan: FileScan, face: int, n: int, msgs: list) -> str:
    """OCCT's messages about entity ``n``, named unless it is the face itself."""
    text = "; ".join(dict.fromkeys(msgs))
    return text if n == face else f"{scan.label(n)}: {text}"
