"""The Seam Graph's parts (connected components) simplified in several processes give the bytes
of one process (``seamgraph_spread``).

Each case runs in a fresh interpreter (``_seamgraph_parts_case.py``: the parts run in forks only
in a single-threaded process) and compares a sha256 over every seamgraph array with jobs 1, 2
and 3. That the parts' own queues keep every cut crack-free and within its error is what the rest
of the seamgraph tests check (they run the same code with jobs 1).
"""

from __future__ import annotations

from _forked_case import run_case
from conftest import model_path


def _case(case: str, model: str) -> dict:
    return run_case("_seamgraph_parts_case.py", case, model_path(model))


def _spread(log: list[str]) -> list[tuple[int, int]]:
    """(parts, processes) of each simplification."""
    return [(int(m.split()[1]), int(m.split()[5])) for m in log if " parts simplified in " in m]


def test_parts_in_several_processes_give_the_bytes_of_one():
    """AS1 (an assembly of separate solids) in 1, 2 and 3 processes: the same Seam Graph."""
    r = _case("plain", "as1_assembly_pythonocc.stp")
    assert r["j1"] == r["j2"] == r["j3"]
    spread = _spread(r["log"])
    assert [n for n, _ in spread] == [spread[0][0]] * 3 and spread[0][0] >= 3
    assert [k for _, k in spread] == [1, 2, 3]


def test_a_fork_that_dies_has_its_parts_run_in_the_driver():
    r = _case("dead", "as1_assembly_pythonocc.stp")
    assert r["j1"] == r["j2"] == r["j3"]
    assert sum("came back without its parts" in m for m in r["log"]) == 1 + 2  # j2: one fork, j3: two
