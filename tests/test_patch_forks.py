"""The per-patch stages (stretch, texfit, atlas) at -j: the driver and its forks share the chunks,
with the bytes of one process (``patchwork._in_forks``).

Each case runs in a fresh interpreter (``_patch_forks_case.py``: the driver forks only where it
has a single thread; a pytest process has other threads, and then the stages use loky's pool,
which ``test_compile`` covers through the CLI and the dask tests through a cluster).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def _case(case: str, work: Path) -> dict:
    p = subprocess.run([sys.executable, str(Path(__file__).with_name("_patch_forks_case.py")), case, str(work)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.splitlines()[-1])


def _work(compiled) -> Path:
    out = compiled("filleted_part.step")
    return out.parent / ".nmcompile" / out.stem


def _spread(log: list[str]) -> list[tuple[str, int]]:
    return [(m.split(":")[0], int(m.split()[-2])) for m in log if " chunks in " in m and "processes" in m]


def test_the_stages_in_forks_give_the_bytes_of_one_process(compiled):
    r = _case("plain", _work(compiled))
    for name in ("stretch", "texfit", "atlas"):
        assert r[name][0] == r[name][1] == r[name][2], name
    # each stage ran once in 1 process (no line), then in 2 and 3
    assert _spread(r["log"]) == [(s, k) for s in ("stretch", "texfit", "atlas-bake") for k in (2, 3)]


def test_fixed_shares_give_the_same_bytes(compiled):
    """Where the ticket pipe cannot hold every chunk index, each process computes a fixed share."""
    r = _case("shares", _work(compiled))
    for name in ("stretch", "texfit", "atlas"):
        assert r[name][0] == r[name][1] == r[name][2], name
    assert len(_spread(r["log"])) == 6


def test_a_fork_that_dies_has_its_chunks_computed_in_the_driver(compiled):
    r = _case("dead", _work(compiled))
    assert r["stretch"][0] == r["stretch"][1] == r["stretch"][2]
    lost = [m for m in r["log"] if "did not come back from the forks" in m]
    assert len(lost) == 2, lost  # jobs 2 and 3


def test_an_error_in_the_driver_leaves_no_fork_behind(compiled):
    r = _case("raise", _work(compiled))
    assert r["raised"] and r["children_left"] is None


def test_the_forks_write_the_patch_cache_that_one_process_reads(compiled):
    r = _case("cache", _work(compiled))
    (first, reused_first), (second, reused_second) = r["runs"]
    assert first == second and reused_first == 0 and reused_second == r["entries"] == 61
