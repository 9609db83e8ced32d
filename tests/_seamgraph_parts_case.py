"""One case of ``test_seamgraph_parts`` in a fresh interpreter: ``python _seamgraph_parts_case.py CASE MODEL``.

The parts run in forks only where the process has a single thread (a pytest process has loky's
and dask's by then), so each case runs here and prints one JSON line: the sha256 of the
seamgraph groups with jobs 1, 2 and 3, and the ``nmcompile`` log lines.
"""

from __future__ import annotations

import json
import os
import sys

import nmcompile  # noqa: F401  first: it sets the arithmetic before numpy is imported (cpu_profile)

from _forked_case import digest, kept_log


def main(case: str, path: str) -> dict:
    from nmcompile import seamgraph_spread
    from nmcompile.polyline import PolylineOptions, polyline
    from nmcompile.read import read
    from nmcompile.seamgraph import SeamGraphOptions, seamgraph
    from nmcompile.sew import SewOptions, sew

    log = kept_log("nmcompile")
    r = read(path)
    ext = r.attrs["extent_mm"]
    pl = polyline(r.groups, PolylineOptions(), ext)
    sw, _ = sew(pl, SewOptions(), ext, r.attrs["model_tolerance_mm"], r.groups["patches"])
    seamgraph_spread.MIN_SLOTS = 1  # small models spread too
    if case == "dead":
        driver, real = os.getpid(), seamgraph_spread._journal

        def journal(*args):
            if os.getpid() != driver:
                os._exit(3)  # a fork that dies before its journal
            return real(*args)

        seamgraph_spread._journal = journal
    out = {f"j{j}": digest(seamgraph(sw, SeamGraphOptions(), ext, r.groups["patches"], jobs=j)) for j in (1, 2, 3)}
    out["log"] = log
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
