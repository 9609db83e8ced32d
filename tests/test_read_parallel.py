"""The read's face conversion in several processes (``cad_parallel``) is the sequential read, byte for byte.

Each test reads a model in process with ``jobs`` 1 and more and compares a
sha256 over every array, list and attribute of the read result (patches,
loops, uses, edges, vertices: ids and order included). The forks journal what
they looked up; a face whose records could differ from the sequential read's
is converted again in the parent. The tests force that path in three ways:
faces refused at random, a fork that dies, and faces that NurbsConvert
converts (so an edge's record depends on which face made it first) spread
over runs whose neighbours convert in closed form.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pytest

from conftest import model_path


def _digest(r) -> str:
    h = hashlib.sha256()
    for g in sorted(r.groups):
        for k in sorted(r.groups[g]):
            v = r.groups[g][k]
            h.update(f"{g}/{k}".encode())
            if isinstance(v, list):
                h.update(repr(v).encode())
            else:
                a = np.asarray(v)
                h.update(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
    h.update(repr(r.skipped).encode())
    h.update(repr(sorted(r.attrs.items())).encode())
    return h.hexdigest()


@pytest.fixture
def fine_runs(monkeypatch):
    """Runs of 8 faces, so that small models spread over several processes."""
    from nmcompile import cad_parallel

    monkeypatch.setattr(cad_parallel, "MIN_FACES", 8)
    return cad_parallel


@pytest.fixture
def read_log():
    """The messages of the ``nmcompile.read`` logger (its own handler: the CLI's tests turn its
    propagation off, so pytest's caplog does not see them in a full run)."""
    import logging

    class Keep(logging.Handler):
        def emit(self, record):
            got.append(record.getMessage())

    got: list[str] = []
    lg, h = logging.getLogger("nmcompile.read"), Keep(logging.DEBUG)
    level = lg.level
    lg.setLevel(logging.DEBUG)
    lg.addHandler(h)
    yield got
    lg.removeHandler(h)
    lg.setLevel(level)


def _again(log: list[str]) -> list[int]:
    return [int(m.split(", ")[1].split()[0]) for m in log if "converted again here" in m]


def test_parallel_read_is_the_sequential_read(read_log):
    """The car body (1,008 B-spline faces) in 1, 2 and 3 processes: the same read; and in 2 under
    the read's supervisor (``guarded_read``: forks of its child, as every compile at -j 2 reads)."""
    from nmcompile.read import ReadOptions, read
    from nmcompile.read_guard import guarded_read

    path = model_path("car_body.step")
    one = _digest(read(path))
    assert _digest(read(path, jobs=2)) == one
    assert _digest(read(path, jobs=3)) == one
    assert _again(read_log) == [0, 0]  # both parallel reads took every fork's faces over
    before = len(read_log)
    assert _digest(guarded_read(path, ReadOptions(), jobs=2)) == one
    assert any("face conversion in 2 processes" in m for m in read_log[before:])  # relayed by the child


def test_faces_converted_again_keep_the_sequential_read(fine_runs, monkeypatch, read_log):
    """Every third fork face refused by the merge (converted again in the parent, between faces taken
    over): wheel rim in 5 processes, the same read."""
    from nmcompile.read import read

    path = model_path("wheel_rim.step")
    one = _digest(read(path))
    real, seen = fine_runs._Merge._agrees, [0]

    def agrees(self, j, journal):
        seen[0] += 1
        return seen[0] % 3 != 0 and real(self, j, journal)

    monkeypatch.setattr(fine_runs._Merge, "_agrees", agrees)
    assert _digest(read(path, jobs=5)) == one
    assert _again(read_log)[-1] >= seen[0] // 3 > 10


def test_a_fork_that_dies_leaves_its_faces_to_the_parent(fine_runs, monkeypatch, read_log):
    """A fork that exits without its journal (as after a crash in OCCT): the parent converts its run."""
    from nmcompile.read import read

    path = model_path("filleted_part.step")
    one = _digest(read(path))
    monkeypatch.setattr(fine_runs, "_convert_run", lambda run, convert, keys: os._exit(3))
    assert _digest(read(path, jobs=3)) == one
    assert any("came back without its faces" in m for m in read_log)
    assert _again(read_log)[-1] > 0


def test_records_that_depend_on_the_face_that_made_them_are_checked(fine_runs, monkeypatch, read_log):
    """Wheel rim with its cylinders and cones sent through NurbsConvert: an edge that such a face
    records first has NurbsConvert's curve (no closed-form parameter map), so the plane or torus next
    to it converts otherwise than in a fork where it came first. The merge must see that and convert
    those faces again: in 6 processes, the same read as sequentially."""
    from nmcompile import cad_faces
    from nmcompile.read import read

    real = cad_faces.convert_face

    def convert(face, topo):
        if cad_faces._surface_type(face) in ("Cylinder", "Cone"):
            return cad_faces._nurbs_convert_face(face, topo)
        return real(face, topo)

    monkeypatch.setattr(cad_faces, "convert_face", convert)
    path = model_path("wheel_rim.step")
    one = _digest(read(path))
    assert _digest(read(path, jobs=6)) == one
    assert _again(read_log)[-1] > 0  # the check caught faces whose records differed
