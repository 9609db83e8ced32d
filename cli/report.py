"""`nmcompile report MODEL... [--resolution 5.625,11.25] [--json]`

The paper's Table 1 for any set of models: runs read -> stretch -> texfit ->
atlas in memory (no artifacts written), measures the grid and uniform
baselines against the shipped NURBS atlas (``nmcompile.analysis``) and
prints one row per model and resolution.  MODEL may be a CAD file or a read
artifact (.h5).
"""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np

from nmcompile.model import GRID_BYTES, Patches

FIXED_TEXTURE_BYTES = 128 * 128 * 3          # the paper's fixed 128x128 RGB8 texture per patch


def load_groups(path) -> dict:
    """Read groups of a CAD model (read stage) or of a read artifact."""
    path = Path(path)
    if path.suffix.lower() in (".h5", ".hdf5"):
        from nmcompile.artifact import read_artifact

        return read_artifact(path, schema="nmcompile.read").groups
    from nmcompile.read import read

    return read(path).groups


def model_rows(name: str, groups: dict, resolutions, stretch_kw=None) -> list[dict]:
    """One report row per resolution (keys as ``nmcompile report --json``)."""
    from nmcompile.analysis import baselines
    from nmcompile.atlas import atlas
    from nmcompile.stretch import StretchOptions, stretch
    from nmcompile.texfit import texfit

    p = Patches.of(groups["patches"])
    P = p.n_patches
    rows = []
    for res in resolutions:
        t0 = time.perf_counter()
        st = stretch(p, StretchOptions(resolution=float(res), **(stretch_kw or {})))
        t1 = time.perf_counter()
        tf = texfit(p, st.grid, st.size)
        t2 = time.perf_counter()
        at = atlas(p, st.grid, st.size, tf.tex_poles)
        t3 = time.perf_counter()
        base = baselines(p, st.grid, st.size, tf.tex_poles, at)
        t4 = time.perf_counter()
        nf = st.flat == 0
        sae = base.sae
        rows.append({
            "model": name, "resolution_deg": float(res),
            "materials": int(len(groups["materials"]["name"])), "patches": int(P),
            "flat_patches": int((~nf).sum()),
            "atlas_width": int(at.normals.shape[1]), "atlas_height": int(at.normals.shape[0]),
            "sae_grid_deg": sae["grid"], "sae_grid_quantized_deg": sae["grid_quantized"],
            "sae_nurbs_deg": sae["nurbs"], "sae_nurbs_quantized_deg": sae["nurbs_quantized"],
            "sae_uniform_deg": sae["uniform"], "sae_uniform_quantized_deg": sae["uniform_quantized"],
            "stretch_over_uniform": base.stretch_over_uniform,
            "bytes_per_patch_grid": GRID_BYTES,
            "bytes_per_patch_nurbs": float(tf.bytes_nurbs.mean()) if P else 0.0,
            "bytes_per_patch_nurbs_median": float(np.median(tf.bytes_nurbs)) if P else 0.0,
            "sweeps_stretch_start": float(st.sweeps[nf].mean()) if nf.any() else 0.0,
            "sweeps_uniform_start": float(st.sweeps_uniform[nf].mean()) if nf.any() else 0.0,
            "utilization": float(at.utilization),
            "texels": int((st.size[:, 0].astype(np.int64) * st.size[:, 1]).sum()),
            "fixed_128_bytes": int(P * FIXED_TEXTURE_BYTES),
            "atlas_rgb8_bytes": int(at.normals.shape[0] * at.normals.shape[1] * 3),
            "fit_max_error_texels": float(tf.max_error.max()) if P else 0.0,
            "fit_blended_patches": int((tf.blend > 0).sum()),
            "bake_residual_max_texels": float(at.bake_residual.max()) if P else 0.0,
            "seconds": {"stretch": t1 - t0, "texfit": t2 - t1, "atlas": t3 - t2, "analysis": t4 - t3},
        })
    return rows


def format_table(rows: list[dict]) -> str:
    head = ("model", "res", "mat", "patches", "atlas", "util", "SAE grid hw/sw", "SAE NURBS hw/sw",
            "SAE unif", "str/unif", "B/patch grid/NURBS", "sweeps str/unif", "128^2 MB", "s")
    lines = [" | ".join(head)]
    for r in rows:
        lines.append(" | ".join([
            r["model"], f"{r['resolution_deg']:g}", str(r["materials"]), str(r["patches"]),
            f"{r['atlas_height']}x{r['atlas_width']}", f"{r['utilization']:.3f}",
            f"{r['sae_grid_deg']:.2f} / {r['sae_grid_quantized_deg']:.2f}",
            f"{r['sae_nurbs_deg']:.2f} / {r['sae_nurbs_quantized_deg']:.2f}",
            f"{r['sae_uniform_deg']:.2f}",
            f"{r['stretch_over_uniform']:.2f}" if r["stretch_over_uniform"] is not None else "-",
            f"{r['bytes_per_patch_grid']} / {r['bytes_per_patch_nurbs']:.0f}",
            f"{r['sweeps_stretch_start']:.2f} / {r['sweeps_uniform_start']:.2f}",
            f"{r['fixed_128_bytes'] / 2**20:.1f}",
            f"{sum(r['seconds'].values()):.1f}",
        ]))
    return "\n".join(lines)


@click.command()
@click.argument("models", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--resolution", "resolutions", default="5.625,11.25", show_default=True,
              help="Comma-separated degrees per texel.")
@click.option("--json", "as_json", is_flag=True, help="A list with one object per model and resolution.")
def command(models, resolutions, as_json):
    """Table 1 of the paper (SAE, atlas, bytes, sweeps) for any models."""
    from nmcompile.errors import UsageError

    from nmcompile.console import emit_json, require_input

    try:
        res = [float(x) for x in resolutions.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"report: bad --resolution {resolutions!r}") from None
    if not res or any(not (r > 0) for r in res):
        raise UsageError("report: resolution must be > 0 degrees")
    rows = []
    for m in models:
        path = require_input(m)
        rows += model_rows(path.name, load_groups(path), res)
    if as_json:
        emit_json(rows)
    else:
        click.echo(format_table(rows))
