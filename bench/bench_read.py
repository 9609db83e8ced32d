"""Benchmark: nmcompile's read stage against OCP's own read, per model.

    python bench/bench_read.py [MODEL ...]

For each model, in the same process and alternating (this machine is
noisy): OCP's read alone (STEPControl_Reader / IGESControl_Reader:
ReadFile + TransferRoots + OneShape, as MANIFEST.md times it), then
nmcompile's full read stage (XCAF read with names and colours, per-face NURBS
conversion, pcurves, topology, tolerance check). Prints the median of
`--repeat` runs of each and the ratio.
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT.parent / "shared" / "models"
ODD = {"broken_header_dme_ansys.stp", "odd_tessellated_nist_ftc_08.stp", "odd_wireframe_only_analysissitus.igs"}


def occt_read(path: Path):
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader

    r = STEPControl_Reader() if path.suffix.lower() in (".stp", ".step") else IGESControl_Reader()
    r.ReadFile(str(path))
    r.TransferRoots()
    return r.OneShape()


def main():
    from nmcompile.occt_console import captured_stdout
    from nmcompile.read import read

    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    paths = [Path(m) for m in args.models] or sorted(
        p for p in list(MODELS.glob("*.st*p")) + list(MODELS.glob("*.ig*s")) + list((ROOT / "sample_models").glob("*.st*p"))
        + list((ROOT / "sample_models").glob("*.ig*s")) if p.name not in ODD)
    occt_read(paths[0])  # warm up imports
    print(f"{'model':40s} {'faces':>6s} {'OCP read s':>11s} {'nmcompile s':>12s} {'ratio':>6s}")
    ratios = []
    for p in paths:
        t_occ, t_nm = [], []
        for _ in range(args.repeat):
            with captured_stdout():
                t0 = time.perf_counter()
                occt_read(p)
                t_occ.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = read(p)
            t_nm.append(time.perf_counter() - t0)
        a, b = statistics.median(t_occ), statistics.median(t_nm)
        ratios.append(b / a)
        print(f"{p.name:40s} {len(r.groups['patches']['face_id']):6d} {a:11.3f} {b:12.3f} {b / a:6.1f}", flush=True)
    print(f"{'geometric mean ratio':40s} {'':6s} {'':11s} {'':12s} {statistics.geometric_mean(ratios):6.1f}")


if __name__ == "__main__":
    sys.exit(main())
