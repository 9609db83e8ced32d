"""A model file's text, checked before OCCT reads it (part of the read stage).

``scan_file(path, fmt)`` refuses (``BadInputError``, exit 65) what OCCT's
readers would turn into a partial model, a hang or a crash: a truncated or
inconsistent file (a STEP file without ``END-ISO-10303-21;`` or an instance
without its ``;``, an IGES file whose Terminate section does not count its
lines), and numbers that are not finite or absurdly large (NaN, ``1.E999``
and ``1e308`` made OCCT's reader hang), naming the entity. The ``FileScan``
it returns keeps what the face accounting (``cad_faults``) needs to trace a
lost face to its entity: the STEP DATA section, the IGES directory and
parameter lines, and (built on demand) the entity table.

Separate from ``cad_assembly`` because it reads bytes, not OCCT documents:
it imports no OCP, so a refused file costs no OCCT time. Measured: 80-110 ms
on 2.5-3.7 MB files (literal-led regular expressions; a character class
took 10x longer).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cad_faces import NUMBER_LIMIT
from .errors import BadInputError

__all__ = ["FileScan", "scan_file"]



# A number beyond NUMBER_LIMIT (1e10; 10,000 km if the file's unit is mm) is
# a placeholder for infinity, not a coordinate; NaN, 1.E999 and 1e308 made
# OCCT's reader hang. cad_faces holds the converted geometry to the same.

_STEP_STRING = re.compile(rb"'[^']*'")
_STEP_COMMENT = re.compile(rb"/\*.*?\*/", re.S)
_STEP_INSTANCE = re.compile(rb"#(\d+)\s*=\s*\(?\s*([A-Za-z_]\w*)?")
_STEP_FACE = re.compile(rb"#\d+\s*=\s*(?:ADVANCED_FACE|FACE_SURFACE)\s*\(")
_STEP_REF = re.compile(rb"#(\d+)")
_STEP_FACES = (b"ADVANCED_FACE", b"FACE_SURFACE")
_STEP_SHELLS = (b"CLOSED_SHELL", b"OPEN_SHELL", b"CONNECTED_FACE_SET")
# Candidates, searched in text with e/d/D made "E" and in lower-cased text:
# literal-led patterns scan 4 MB in about 5 ms, a character class in 50.
_EXPONENT = re.compile(rb"E\+?0*[1-9]\d")  # an exponent of 10 or more
_AS_E = bytes.maketrans(b"edD", b"EEE")
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?|[-+]?(?:nan|inf(?:inity)?)", re.I)
_IGES_FACES = {143, 144, 510}
_IGES_SURFACES = {108, 114, 118, 120, 122, 128, 140, 190, 192, 194, 196, 198}


@dataclass
class FileScan:
    """What ``scan_file`` learnt from a file's text; the entity table (ids,
    types, references, by OCCT's entity number) is built only when a face
    problem has to be traced (``entities``)."""

    fmt: str
    n_faces: int = 0  # STEP: its ADVANCED_FACE / FACE_SURFACE instances
    data: bytes = b""  # STEP: the DATA section with strings and comments blanked
    plines: list = field(default_factory=list)  # IGES: parameter lines
    dlines: list = field(default_factory=list)  # IGES: directory lines
    _table: tuple | None = None

    def entities(self):
        """(labels, types, children, parents): lists indexed by entity number (1-based; 0 unused).

        STEP numbers instances in file order; IGES entity n is directory
        entry 2n-1. STEP children are every ``#id`` an instance names; IGES
        children the pointer parameters of the entity types faces are made
        of (``_iges_slots``: any integer would take a degree 3 for DE 3).
        """
        if self._table is None:
            labels, types, refs = [""], [b""], [[]]
            if self.fmt == "step":
                for seg in self.data.split(b";"):
                    m = _STEP_INSTANCE.search(seg)
                    if m:
                        labels.append(f"#{m[1].decode()} {(m[2] or b'?').decode()}")
                        types.append(m[2] or b"")
                        refs.append([int(r) for r in _STEP_REF.findall(seg, m.end())])
                number = {int(l.split()[0][1:]): i for i, l in enumerate(labels) if i}  # STEP id -> entity number
                children = [[number[r] for r in rs if r in number] for rs in refs]
            else:
                nd = len(self.dlines)
                for de in range(1, nd, 2):
                    t, params = _iges_params(self, de)
                    labels.append(f"DE {de} (type {t})")
                    types.append(t)
                    refs.append(params)
                children = [[(int(ps[i]) + 1) // 2 for i, _ in _iges_slots(t, ps) if i < len(ps) and
                             _iges_pointer(ps[i], nd)] for t, ps in zip(types, refs)]
                number = {}
            parents: list = [[] for _ in labels]
            for i, cs in enumerate(children):
                for c in cs:
                    parents[c].append(i)
            self._table = labels, types, children, parents, refs, number
        return self._table[:4]

    def label(self, num: int) -> str:
        labels = self.entities()[0]
        return labels[num] if 0 < num < len(labels) else f"entity {num}"

    def is_face(self, num: int) -> bool:
        _, types, _, parents = self.entities()
        if self.fmt == "step":
            return types[num] in _STEP_FACES
        # an IGES surface is a face of its own only when nothing (a 144 trimming it) points to it
        return types[num] in _IGES_FACES or types[num] in _IGES_SURFACES and not parents[num]

    def reach(self, num: int, up: bool, hit=None, limit: int = 4000) -> list:
        """Entities above (``up``) or below ``num``, itself included, for which
        ``hit`` holds (default: face entities; going up stops at them)."""
        _, types, children, parents = self.entities()
        hit = hit or self.is_face
        links, seen, todo, out = parents if up else children, {num}, [num], []
        while todo and len(seen) < limit:
            n = todo.pop()
            if hit(n):
                out.append(n)
                if up:
                    continue  # above a face: shells, not other faces
            for m in links[n]:
                # A PCURVE names its basis surface first: a broken surface is its
                # own face's problem, not that of the neighbours sharing an edge.
                if m not in seen and not (up and types[m] == b"PCURVE" and children[m][:1] == [n]):
                    seen.add(m)
                    todo.append(m)
        return sorted(out)


def scan_file(path: Path, fmt: str) -> FileScan:
    """Check the file's text before OCCT reads it (BadInputError when it is
    truncated, inconsistent or holds a non-finite or absurd number)."""
    if fmt not in ("step", "iges"):
        return FileScan(fmt)  # .brep: OCCT's own format, read as it is
    raw = path.read_bytes()
    if not raw.strip():
        raise BadInputError(f"{path}: empty file")
    if fmt == "step" and b"ISO-10303-21" not in raw[:4096]:
        raise BadInputError(f"{path}: not a STEP file (no ISO-10303-21 header)")
    if fmt == "iges" and not any(len(line) >= 73 and line[72:73] in b"SG" for line in raw[:8192].splitlines()):
        raise BadInputError(f"{path}: not an IGES file (no Start or Global section)")
    return _scan_step(path, raw) if fmt == "step" else _scan_iges(path, raw)


def _scan_step(path: Path, raw: bytes) -> FileScan:
    text = _STEP_COMMENT.sub(b"", _STEP_STRING.sub(b"''", raw))  # strings and comments may hold anything
    if not text.rstrip().endswith(b"END-ISO-10303-21;"):
        raise BadInputError(f"{path}: truncated STEP file: it does not end with END-ISO-10303-21;")
    a, b = text.find(b"DATA;"), text.rfind(b"ENDSEC;")
    if a < 0 or b < a:
        raise BadInputError(f"{path}: inconsistent STEP file: no DATA section")
    data = text[a + 5:b]
    if data.count(b";") < data.count(b"="):  # with strings gone, "=" only starts an instance
        raise BadInputError(f"{path}: inconsistent STEP file: an entity instance has no closing ';'")
    odd = _odd_number(data)
    if odd:
        pos, token, value = odd
        m = _STEP_INSTANCE.search(data, data.rfind(b";", 0, pos) + 1)
        name = f"#{m[1].decode()} {(m[2] or b'?').decode()}" if m and m.start() < pos else "an entity"
        raise BadInputError(f"{path}: {name}: {_number_problem(name, token, value)}")
    return FileScan("step", len(_STEP_FACE.findall(data)), data=data)


def _scan_iges(path: Path, raw: bytes) -> FileScan:
    lines = raw.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    sec = bytes(line[72] if len(line) > 72 else 32 for line in lines)  # column 73: the section letter
    if not sec.endswith(b"T"):
        raise BadInputError(f"{path}: truncated IGES file: no Terminate (T) section at its end")
    m = re.match(rb"S\s*(\d+)\s*G\s*(\d+)\s*D\s*(\d+)\s*P\s*(\d+)", lines[-1])
    have = [sec.count(c) for c in b"SGDP"]
    if not m or [int(x) for x in m.groups()] != have or not re.fullmatch(rb"F?S*G+D*P*T", sec) or have[2] % 2:
        said = "/".join(m.groups()[i].decode() for i in range(4)) if m else "?"
        raise BadInputError(f"{path}: truncated or inconsistent IGES file: its Terminate section counts {said} "
                            f"S/G/D/P lines, the file has {'/'.join(map(str, have))}")
    scan = FileScan("iges", plines=[l for l, c in zip(lines, sec) if c == ord("P")],
                    dlines=[l for l, c in zip(lines, sec) if c == ord("D")])
    odd = _odd_number(b"".join(l[:64].ljust(64) for l in scan.plines))  # the parameter data: columns 1-64
    if odd:
        pos, token, value = odd
        de = int(scan.plines[pos // 64][64:72] or 0)
        t = int(scan.dlines[de - 1][:8]) if 0 < de <= len(scan.dlines) else "?"
        name = f"DE {de} (type {t})"
        raise BadInputError(f"{path}: {name}: {_number_problem('POINT' if t == 116 else '', token, value)}")
    return scan


def _number_problem(name: str, token: str, value: float) -> str:
    what = "coordinate" if "POINT" in name else "number"
    return f"{what} {token} is " + (f"out of range (|x| > {NUMBER_LIMIT:g})" if np.isfinite(value) else "not finite")


def _odd_number(data: bytes):
    """The first number in ``data`` that is not finite or beyond NUMBER_LIMIT:
    (position, text, value), or None.

    Only candidates are parsed -- an exponent of 10 or more, 11 or more
    integer digits, a nan / inf word -- so 4 MB of text take about 50 ms
    instead of a float() per number.
    """
    a = np.frombuffer(data, np.uint8)
    edge = np.diff(((a >= 48) & (a <= 57)).astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    start, end = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)
    start = start[end - start >= 11]
    prev = a[np.maximum(start - 1, 0)] | 32  # lower case; "." and "#" stay themselves
    # integer parts only: not fraction digits (after "."), #ids or the digits of a name
    start = start[(start == 0) | ~(((prev >= 97) & (prev <= 122)) | (prev == 46) | (prev == 35))]
    cands = {m.start() for m in _EXPONENT.finditer(data.translate(_AS_E))}
    cands.update(start.tolist())
    low = data.lower()
    cands.update(m.start() for word in (b"nan", b"inf") for m in re.finditer(word, low))
    for pos in sorted(cands):
        s = pos
        while s > 0 and data[s - 1] in b"0123456789.+-":
            s -= 1
        m = _NUMBER.match(data, s)
        if not m or m.end() <= pos:
            continue
        before, after = data[s - 1:s] if s else b"", data[m.end():m.end() + 1]
        if before.isalnum() or before in (b"_", b".", b"#") or after.isalnum() or after in (b"_", b".", b"("):
            continue  # part of a name, an enumeration or a reference
        value = float(m[0].replace(b"D", b"E").replace(b"d", b"e"))
        if not np.isfinite(value) or abs(value) > NUMBER_LIMIT:
            return s, m[0].decode(), value
    return None


def _iges_params(scan: FileScan, de: int):
    """(entity type, its parameters as byte strings, the type first) of directory entry ``de``."""
    d1, d2 = scan.dlines[de - 1], scan.dlines[de]
    first, count = int(d1[8:16] or 0), int(d2[24:32] or 0)
    text = b"".join(l[:64] for l in scan.plines[max(first - 1, 0):first - 1 + count])
    return int(d1[:8] or 0), [p.strip() for p in text.split(b";")[0].split(b",")]


def _iges_slots(t, p: list) -> list:
    """(index, optional) of the directory pointers among the parameters ``p``
    of an IGES entity of type ``t``, for the types faces are built from."""
    n = lambda i: int(p[i]) if len(p) > i and p[i].isdigit() else 0  # noqa: E731 -- a count parameter
    if t == 144:  # surface, N1, N2, outer boundary (when N1 = 1), N2 inner boundaries
        return [(1, 0)] + [(4, 0)] * bool(n(2)) + [(5 + i, 0) for i in range(n(3))]
    if t == 142:  # creation, surface, curve in (u,v), curve in space
        return [(2, 0), (3, 1), (4, 1)]
    if t == 143:  # type, surface, N, N boundaries
        return [(2, 0)] + [(4 + i, 0) for i in range(n(3))]
    if t == 510:  # surface, N, outer flag, N loops
        return [(1, 0)] + [(4 + i, 0) for i in range(n(2))]
    if t in (102, 402):  # N, N curves / members
        return [(2 + i, 0) for i in range(n(1))]
    if t == 514:  # N, N (face, orientation)
        return [(2 + 2 * i, 0) for i in range(n(1))]
    if t == 186:  # shell, orientation, N, N (void shell, orientation)
        return [(1, 0)] + [(4 + 2 * i, 0) for i in range(n(3))]
    if t in (118, 120):  # two curves (ruled surface) / axis and generatrix
        return [(1, 0), (2, 0)]
    if t == 122:  # directrix
        return [(1, 0)]
    if t == 140:  # offset indicator (4), distance, surface
        return [(5, 0)]
    out, i = [], 0
    if t == 504:  # N, N (curve, start vertex list, index, end vertex list, index)
        out = [(2 + 5 * k + j, 0) for k in range(n(1)) for j in (0, 1, 3)]
    elif t == 508:  # N, N (type, edge or vertex list, index, orientation, K, K (iso flag, pcurve))
        i = 2
        for _ in range(n(1)):
            out.append((i + 1, 0))
            out += [(i + 6 + 2 * k, 1) for k in range(n(i + 4))]
            i += 5 + 2 * n(i + 4)
    elif t == 141:  # type, preference, surface, N, N (curve, sense, K, K parameter curves)
        out, i = [(3, 0)], 5
        for _ in range(n(4)):
            out += [(i, 0)] + [(i + 3 + k, 1) for k in range(n(i + 2))]
            i += 3 + n(i + 2)
    return out


def _iges_pointer(value: bytes, nd: int, optional: bool = False) -> bool:
    """Is ``value`` a directory pointer of the file (0 allowed when ``optional``)?"""
    if not value.isdigit():
        return False
    v = int(value)
    return (v == 0 and optional) or (v % 2 == 1 and v < nd)
