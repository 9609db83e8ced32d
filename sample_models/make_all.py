"""Regenerate every sample model and print a read-back summary.

    .venv/bin/python sample_models/make_all.py            # regenerate all + report
    .venv/bin/python sample_models/make_all.py --check    # only read back + report

Each script runs in its own interpreter (OCP's static writer settings are
process-global), from the repository root or anywhere else: outputs are
written next to the scripts.  Exits non-zero if a script fails or a model
reads back wrong (invalid, wrong topology class, too few faces).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _common import print_report, report  # noqa: E402

SCRIPTS = {
    "wheel_rim.py": ["wheel_rim.step", "wheel_rim.iges"],
    "car_body.py": ["car_body.step"],
    "filleted_part.py": ["filleted_part.step"],
    "surface_soup.py": ["surface_soup.iges"],
}

# expectations checked on read-back: (min faces, max faces, solids, shells)
EXPECT = {
    "wheel_rim.step": (200, 500, 1, 1),
    "wheel_rim.iges": (200, 500, 1, 1),
    "car_body.step": (1000, 2000, 0, 1),
    "filleted_part.step": (30, 100, 1, 1),
    "surface_soup.iges": (5, 50, 0, 0),
}


def main(argv: list[str]) -> int:
    check_only = "--check" in argv
    failed = []
    for script, outputs in SCRIPTS.items():
        if not check_only:
            print(f"== {script}", flush=True)
            r = subprocess.run([sys.executable, str(HERE / script)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            if r.returncode != 0:
                print(r.stderr)
                failed.append(script)
                continue
        for name in outputs:
            info = report(HERE / name)
            print_report(info)
            lo, hi, solids, shells = EXPECT[name]
            ok = (info["valid"] and lo <= info["faces"] <= hi
                  and info["solids"] == solids and info["shells"] == shells)
            if name == "surface_soup.iges":
                ok = ok and info["shared_edges"] == 0 and info["faces_with_inner_loops"] >= 3
            if not ok:
                print(f"  !! {name} does not meet its expectations {EXPECT[name]}")
                failed.append(name)
    total = sum((HERE / n).stat().st_size for outs in SCRIPTS.values() for n in outs)
    print(f"total generated: {total / 1024:.0f} KiB")
    if failed:
        print("FAILED:", ", ".join(failed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
