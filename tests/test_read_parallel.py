"""The read's face conversion in several processes (``cad_parallel``) is the sequential read, byte for byte.

Each case (``_read_parallel_case.py``, in a fresh interpreter: faces convert
in forks only in a single-threaded process) reads a model with ``jobs`` 1
and more and compares a sha256 over every array, list and attribute of the
read result (patches, loops, uses, edges, vertices: ids and order included).
The forks journal what they looked up; a face whose records could differ
from the sequential read's is converted again in the parent. The cases force
that path in three ways: faces refused at random, a fork that dies, and
faces that NurbsConvert converts (so an edge's record depends on which face
made it first) spread over runs whose neighbours convert in closed form.
"""

from __future__ import annotations

from _forked_case import run_case
from conftest import model_path


def _case(case: str, model: str) -> dict:
    return run_case("_read_parallel_case.py", case, model_path(model))


def _again(log: list[str]) -> list[int]:
    return [int(m.split(", ")[1].split()[0]) for m in log if "converted again here" in m]


def test_parallel_read_is_the_sequential_read():
    """The car body (1,008 B-spline faces) in 1, 2 and 3 processes: the same read; and in 2 under
    the read's supervisor (``guarded_read``: forks of its child, as every compile at -j 2 reads)."""
    r = _case("plain", "car_body.step")
    assert r["parallel"] == [r["one"], r["one"]]
    assert r["guarded"] == r["one"]
    assert _again(r["log"])[:2] == [0, 0]  # both in-process parallel reads took every fork's faces over
    assert sum("face conversion in 2 processes" in m for m in r["log"]) == 2  # the child's, relayed


def test_faces_that_convert_fast_stay_in_one_process():
    """Where the first ``SAMPLE_FACES`` faces convert in less than ``MIN_FACE_S`` each (here set to
    1 s, so that the clock cannot decide), the read at -j 2 stays in one process, the same read."""
    r = _case("fast", "car_body.step")
    assert r["parallel"] == [r["one"]]
    assert any("face conversion in 1 process" in m for m in r["log"]), r["log"]
    assert not any("face conversion in 2 processes" in m for m in r["log"])


def test_faces_converted_again_keep_the_sequential_read():
    """Every third fork face refused by the merge (converted again in the parent, between faces taken
    over): wheel rim in 5 processes, the same read."""
    r = _case("refused", "wheel_rim.step")
    assert r["parallel"] == [r["one"]]
    assert _again(r["log"]) == [r["refused"]] and r["refused"] > 10


def test_a_fork_that_dies_leaves_its_faces_to_the_parent():
    """A fork that exits without its journal (as after a crash in OCCT): the parent converts its run."""
    r = _case("dead", "filleted_part.step")
    assert r["parallel"] == [r["one"]]
    assert any("came back without its faces" in m for m in r["log"])
    assert _again(r["log"])[0] > 0


def test_records_that_depend_on_the_face_that_made_them_are_checked():
    """Wheel rim with its cylinders and cones sent through NurbsConvert: an edge that such a face
    records first has NurbsConvert's curve (no closed-form parameter map), so the plane or torus next
    to it converts otherwise than in a fork where it came first. The merge must see that and convert
    those faces again: in 6 processes, the same read as sequentially."""
    r = _case("nurbsconvert", "wheel_rim.step")
    assert r["parallel"] == [r["one"]]
    assert _again(r["log"])[0] > 0  # the check caught faces whose records differed
