"""Benchmark: this checkout's compile against another revision's, side by side in one run.

    python bench/bench_ab.py REV MODEL [MODEL ...] [--reps 2] [--jobs 1]

The other revision's package (``git archive REV`` of pipeline/, cli/,
schemas/ and preview/, laid out as ``nmcompile``) goes into a temporary
folder and runs from there through ``PYTHONPATH``, which the editable
install's finder yields to; the read child inherits it, so it runs that
revision's code too. Its numba cache is warmed first by one unmeasured
compile of the sample filleted part.

Per model, ``--reps`` rounds of: that revision's compile, this checkout's
compile (each in a fresh process, ``-j 1`` or ``--jobs``: ``bench_compile.py --child``),
OCCT's read + mesh at the same chordal tolerance. The best of each is
printed as one JSON row (seconds, speedup, ``ratio_time`` and
``ratio_command`` of both, stage seconds of both) with whether the two
``.nmpack`` files are the same bytes and their sizes against the static
mesh (OCCT's, float32 positions and normals, uint32 indices), then a
markdown table and the geometric means. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CHILD = ROOT / "bench" / "bench_compile.py"
STAGES = ("read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack")


def extract(rev: str, into: Path) -> Path:
    """The package of revision ``rev`` as ``into/nmcompile``; returns ``into``."""
    into.mkdir(parents=True)
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "pipeline", "cli", "schemas", "preview"],
                         check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    pkg = into / "nmcompile"
    (into / "pipeline").rename(pkg)
    for sub in ("cli", "schemas", "preview"):
        (into / sub).rename(pkg / sub)
    return into


def job(path: Path | None, *args) -> dict:
    """One ``bench_compile.py --child`` measurement, with the package at ``path`` (None: this checkout)."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if path is not None:
        env["PYTHONPATH"] = str(path)
    p = subprocess.run([sys.executable, str(CHILD), "--child", *map(str, args)], capture_output=True, text=True,
                       env=env)
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("BENCH ")]
    if p.returncode or not rows:
        raise SystemExit(f"bench_ab: {args[0]} {args[1]} failed:\n{p.stderr[-2000:]}")
    return json.loads(rows[-1][6:])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("rev")
    ap.add_argument("models", nargs="+")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=1, help="-j of both compiles (OCCT stays one thread)")
    ap.add_argument("--new", help="a revision to measure instead of this checkout (so that the checkout "
                                  "may change while the benchmark runs)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        old = extract(args.rev, tmp / "old")
        new = extract(args.new, tmp / "new") if args.new else None
        for side, path in (("old", old), ("new", new)):  # numba's caches of an extracted package
            job(path, "compile", ROOT / "sample_models" / "filleted_part.step", tmp / f"warm-{side}.nmpack",
                tmp / f"w-warm-{side}", 1)
        rows = []
        for m in map(Path, args.models):
            runs = {"old": [], "new": [], "occt": []}
            for r in range(args.reps):
                for side, path in (("old", old), ("new", new)):
                    runs[side].append(job(path, "compile", m, tmp / f"{m.stem}.{side}.{r}.nmpack",
                                          tmp / f"w-{m.stem}-{side}-{r}", args.jobs))
                runs["occt"].append(job(None, "occt", m, runs["new"][0]["chord_tol_mm"], tmp / f"{m.stem}.glb"))
            best = {k: min(v, key=lambda x: x["seconds"]) for k, v in runs.items()}
            command = {k: best[k]["seconds"] + best[k]["import_s"] for k in best}
            row = dict(model=m.name, patches=best["new"]["patches"], old_s=round(best["old"]["seconds"], 2),
                       new_s=round(best["new"]["seconds"], 2),
                       speedup=round(best["old"]["seconds"] / best["new"]["seconds"], 2),
                       occt_s=round(best["occt"]["seconds"], 2),
                       **{f"ratio_time_{k}": round(best[k]["seconds"] / best["occt"]["seconds"], 2) for k in ("old", "new")},
                       **{f"ratio_command_{k}": round(command[k] / command["occt"], 2) for k in ("old", "new")},
                       **{f"stages_{k}": {s: round(v, 2) for s, v in best[k]["stages"].items()} for k in ("old", "new")},
                       same_bytes=(tmp / f"{m.stem}.old.0.nmpack").read_bytes()
                       == (tmp / f"{m.stem}.new.0.nmpack").read_bytes(),
                       **{f"bytes_{k}": (tmp / f"{m.stem}.{k}.0.nmpack").stat().st_size for k in ("old", "new")},
                       mesh_bytes=best["occt"]["mesh_bytes"])
            row.update({f"ratio_bytes_{k}": round(row[f"bytes_{k}"] / row["mesh_bytes"], 3) for k in ("old", "new")})
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n| model | patches | {args.rev} s | now s | speedup | OCCT s | ratio_time | ratio_command | "
          "stages now: " + " / ".join(STAGES) + " | same bytes | pack bytes | / static mesh |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['model']} | {r['patches']:,} | {r['old_s']} | {r['new_s']} | {r['speedup']} | {r['occt_s']} | "
              f"{r['ratio_time_old']} -> {r['ratio_time_new']} | {r['ratio_command_old']} -> {r['ratio_command_new']} | "
              + " / ".join(str(r["stages_new"].get(s, "")) for s in STAGES) + f" | {r['same_bytes']} | "
              f"{r['bytes_old']:,} -> {r['bytes_new']:,} | {r['ratio_bytes_old']} -> {r['ratio_bytes_new']} |")
    geo = lambda k: round(math.exp(sum(math.log(r[k]) for r in rows) / len(rows)), 2)  # noqa: E731
    print(json.dumps({"models": len(rows), **{f"geomean_{k}": geo(k) for k in
                      ("speedup", "ratio_time_old", "ratio_time_new", "ratio_command_old", "ratio_command_new",
                       "ratio_bytes_old", "ratio_bytes_new")}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
