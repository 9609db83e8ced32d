"""Benchmark of the normal-map stages (stretch, texfit, atlas), one run:

* sweeps to the 0.1-texel criterion from the signal-stretch start and from a
  uniform start, for the update rules measured (Gauss-Seidel with relax
  1.0 / 1.6 / 1.8, Jacobi);
* bytes per patch: NURBS texture (float32 s,t per pole) vs the 17x17 grid
  (2,312 bytes) vs a fixed 128x128 RGB8 texture;
* SAE grid vs NURBS, hardware (continuous) and software (8192-normal table),
  and the uniform baseline, at 11.25 and 5.625 degrees (the NURBS figures
  from the atlas stage, the baselines from ``nmcompile.analysis``, through
  ``nmcompile.cli.report.model_rows``);
* atlas size and utilization, times per stage (and of the baselines).

    .venv/bin/python bench/bench_normalmaps.py [MODEL ...] [--json OUT] [--no-solvers]

MODEL: CAD files or read artifacts; default: the freeform shared models and
the sample models.  Prints the tables side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
FREEFORM = ["race_car_nose_ansys.stp", "repatch_hpdc_analysissitus.stp", "sunglasses_lens_pythonocc.igs",
            "bearing_surfaces_occt.iges", "propeller_shaft_bladex.iges", "headphone_headband_ploopy.step",
            "tail_section_asm_analysissitus.stp"]


def main():
    from nmcompile.cli.report import format_table, load_groups, model_rows
    from nmcompile.model import Patches
    from nmcompile.stretch import StretchOptions, energy, minimize, start_parametrization, stretch, uniform_grid

    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="*")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-solvers", action="store_true")
    ap.add_argument("--resolutions", default="11.25,5.625")
    a = ap.parse_args()
    shared = ROOT.parent / "shared" / "models"
    models = [Path(m) for m in a.models] or \
        [shared / m for m in FREEFORM if (shared / m).exists()] + \
        sorted(p for p in (ROOT / "sample_models").glob("*") if p.suffix.lower() in (".step", ".stp"))
    resolutions = [float(x) for x in a.resolutions.split(",")]
    rows, solver_rows = [], []
    for m in models:
        t = time.perf_counter()
        groups = load_groups(m)
        t_read = time.perf_counter() - t
        rows += model_rows(m.name, groups, resolutions)
        print(f"# {m.name}: read {t_read:.1f} s", flush=True)
        if a.no_solvers:
            continue
        p = Patches.of(groups["patches"])
        for res in resolutions:
            base = stretch(p, StretchOptions(resolution=res, uniform_start=False))
            nf = base.flat == 0
            L = {k: v[nf] / res for k, v in base.edge_signal.items()}
            X0, _ = start_parametrization(base.edge_signal["u"], base.edge_signal["v"], base.size, 0.01)
            U0 = uniform_grid(base.size)
            for method, relax in (("gauss-seidel", 1.0), ("gauss-seidel", 1.6), ("gauss-seidel", 1.8),
                                  ("jacobi", 1.0)):
                t = time.perf_counter()
                Xs, sw, cs, _ = minimize(X0[nf], L, relax=relax, method=method)
                Xu, swu, _, _ = minimize(U0[nf], L, relax=relax, method=method)
                dt = time.perf_counter() - t
                from nmcompile.stretch import cell_min_cross
                solver_rows.append({
                    "model": m.name, "resolution_deg": res, "method": method, "relax": relax,
                    "sweeps_stretch_start": float(sw.mean()) if nf.any() else 0.0,
                    "sweeps_uniform_start": float(swu.mean()) if nf.any() else 0.0,
                    "energy_stretch_start": float(energy(Xs, L).sum()),
                    "energy_uniform_start": float(energy(Xu, L).sum()),
                    "folded_cells": int((cell_min_cross(Xs) <= 0).sum() + (cell_min_cross(Xu) <= 0).sum()),
                    "seconds": dt})
    print()
    print("Table 1 (this implementation):")
    print(format_table(rows))
    print()
    print("model | res | NURBS bytes/patch mean / median | grid | 128x128 RGB8 MB | atlas RGB8 KB | texels"
          " | fit max texels | blended fits | bake residual max | s stretch / texfit / atlas / baselines")
    for r in rows:
        s = r["seconds"]
        print(f"{r['model']} | {r['resolution_deg']:g} | {r['bytes_per_patch_nurbs']:.0f} / "
              f"{r['bytes_per_patch_nurbs_median']:.0f} | {r['bytes_per_patch_grid']} | "
              f"{r['fixed_128_bytes'] / 2**20:.1f} | {r['atlas_rgb8_bytes'] / 1024:.1f} | {r['texels']} | "
              f"{r['fit_max_error_texels']:.2f} | {r['fit_blended_patches']} | "
              f"{r['bake_residual_max_texels']:.1e} | {s['stretch']:.1f} / {s['texfit']:.1f} / {s['atlas']:.1f}"
              f" / {s['analysis']:.1f}")
    if solver_rows:
        print()
        print("update rule | model | res | sweeps from stretch start | from uniform | E stretch start"
              " | E uniform start | folded cells | s")
        for r in solver_rows:
            print(f"{r['method']} w={r['relax']} | {r['model']} | {r['resolution_deg']:g} | "
                  f"{r['sweeps_stretch_start']:.2f} | {r['sweeps_uniform_start']:.2f} | "
                  f"{r['energy_stretch_start']:.1f} | {r['energy_uniform_start']:.1f} | {r['folded_cells']} | "
                  f"{r['seconds']:.1f}")
    print()
    print("paper (its own models, DESIGN.md): SAE grid/NURBS at 11.25 hw 4.77/4.85 (rims), 2.76/2.75 (car body), "
          "3.33/3.33 (car); sweeps 39.4 from the stretch start, 56.6 uniform; 2,312 vs ~200 bytes per patch")
    if a.json:
        Path(a.json).write_text(json.dumps({"table": rows, "solvers": solver_rows}, indent=1))


if __name__ == "__main__":
    main()
