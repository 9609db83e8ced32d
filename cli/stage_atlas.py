"""`nmcompile stage atlas TEXFIT.h5 -o OUT.h5 [--export-dir DIR]`

Input: a texfit artifact.  Output: the atlas artifact: float16 normal atlas,
uint16 index map + 8192-entry table, per-patch atlas rectangles, 5D control
points, SAE figures.  ``--export-dir`` also writes ``<stem>.normals.exr``
(half float RGB, ZIP) and ``<stem>.normals.png`` (8-bit, n * 0.5 + 0.5).
"""

from __future__ import annotations

import logging
from pathlib import Path

import click
import numpy as np

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.atlas import AtlasOptions, atlas, bake_patches
from nmcompile.errors import OutputError

from .common import check_output, options_params, require_input
from .patchwork import map_patches
from .stage_stretch import geometry_of, instances_of, materials_of
from .stage_texfit import GRID_BYTES

log = logging.getLogger("nmcompile")


def control_points(geo: dict, tex_poles: np.ndarray):
    """(NP, 5) float32 (x, y, z, s, t) and (NP,) float32 weights."""
    pw = geo["poles"]
    w = pw[:, 3]
    cp = np.empty((len(pw), 5), dtype=np.float32)
    cp[:, :3] = pw[:, :3] / w[:, None]
    cp[:, 3:] = tex_poles
    return cp, w.astype(np.float32)


def export_images(normals: np.ndarray, folder: Path, stem: str) -> list[Path]:
    """Write the atlas as OpenEXR (half RGB) and 8-bit PNG; returns the paths."""
    import OpenEXR
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    exr = folder / f"{stem}.normals.exr"
    png = folder / f"{stem}.normals.png"
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(normals.astype(np.float16))}) as f:
        f.write(str(exr))
    rgb = np.clip(np.rint((normals.astype(np.float64) * 0.5 + 0.5) * 255.0), 0, 255).astype(np.uint8)
    Image.fromarray(rgb, "RGB").save(png, optimize=False)
    return [exr, png]


def atlas_stats(res, P, sweeps, sweeps_u, flat, bytes_nurbs, resolution) -> dict:
    nf = flat == 0
    sae = res.sae
    return {
        "patches": int(P),
        "atlas_width": int(res.normals.shape[1]),
        "atlas_height": int(res.normals.shape[0]),
        "utilization": float(res.utilization),
        "sae_grid_deg": sae["grid"], "sae_grid_quantized_deg": sae["grid_quantized"],
        "sae_nurbs_deg": sae["nurbs"], "sae_nurbs_quantized_deg": sae["nurbs_quantized"],
        "sae_uniform_deg": sae["uniform"],
        "stretch_over_uniform": (sae["nurbs"] / sae["uniform"]) if sae["uniform"] > 0 else None,
        "bytes_per_patch_grid": GRID_BYTES,
        "bytes_per_patch_nurbs": float(bytes_nurbs.mean()) if P else 0.0,
        "sweeps_stretch_start": float(sweeps[nf].mean()) if nf.any() else 0.0,
        "sweeps_uniform_start": float(sweeps_u[nf].mean()) if nf.any() else 0.0,
        "bake_residual_max_texels": float(res.bake_residual.max()) if P else 0.0,
        "fixed_128_bytes": int(P) * 128 * 128 * 3,
        "atlas_rgb8_bytes": int(res.normals.shape[0] * res.normals.shape[1] * 3),
        "resolution_deg": float(resolution),
    }


def _bake_fn(geo, extra, opts):
    return bake_patches(geo, extra["grid"], extra["size"], geo["tex_poles"], opts)


def _split_bakes(bakes, geo):
    return bakes


SCHEMA = "nmcompile.atlas"
INPUTS = ["texfit"]
OPTIONS = AtlasOptions


def run(inputs: dict, opts: AtlasOptions, ctx=None):
    """Atlas on the texfit artifact: (groups, attrs)."""
    art = inputs["texfit"]
    geo = geometry_of(art.groups)
    st, tf = art.groups["stretch"], art.groups["texfit"]
    # The bakes are per patch: cached per patch and spread over workers by the driver.
    bakes = map_patches("atlas-bake", _bake_fn, dict(geo, tex_poles=tf["tex_poles"]),
                        {"grid": st["grid"], "size": st["size"]}, opts, ctx, _split_bakes, list)
    res = atlas(geo, st["grid"], st["size"], tf["tex_poles"], opts, bakes=bakes)
    cp, w = control_points(geo, tf["tex_poles"])
    P = len(res.rects)
    pa = {"rect": res.rects, "control_points": cp, "weights": w, "bake_residual": res.bake_residual,
          "area": res.patch_area, "sweeps": st["sweeps"], "sweeps_uniform": st["sweeps_uniform"],
          "bytes_nurbs": tf["bytes_nurbs"]}
    for k, v in res.patch_sae.items():
        pa[f"sae_{k}"] = v
    resolution = float(art.attrs["resolution_deg"])
    stats = atlas_stats(res, P, st["sweeps"], st["sweeps_uniform"], st["flat"], tf["bytes_nurbs"], resolution)
    stats["materials"] = int(len(art.groups["materials"]["name"]))
    groups = {"patches": geo, "materials": materials_of(art.groups), "instances": instances_of(art.groups),
              "patches_atlas": pa,
              "atlas": {"normals": res.normals, "index_map": res.index_map, "owner": res.owner, "table": res.table}}
    attrs = {"resolution_deg": resolution, "atlas_width": int(res.normals.shape[1]),
             "atlas_height": int(res.normals.shape[0]), "gutter": int(opts.gutter),
             "utilization": float(res.utilization), "sae_deg": res.sae, "stats": stats}
    return groups, attrs


@click.command()
@click.argument("texfit_path", metavar="TEXFIT.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Atlas artifact (.h5).")
@click.option("--width", type=int, default=AtlasOptions.width, show_default=True, help="Atlas width, texels.")
@click.option("--gutter", type=int, default=AtlasOptions.gutter, show_default=True)
@click.option("--export-dir", type=click.Path(file_okay=False), default=None,
              help="Also write the atlas as OpenEXR (half) and 8-bit PNG here.")
def command(texfit_path, output, width, gutter, export_dir):
    """Bake the normal textures, pack the atlas, build the index map, SAE."""
    src = require_input(texfit_path)
    out = check_output(output)
    opts = AtlasOptions(width=width, gutter=gutter)
    opts.validate()
    groups, attrs = run({"texfit": read_artifact(src, schema="nmcompile.texfit")}, opts)
    write_artifact(out, SCHEMA, groups, params=options_params(opts), inputs={src.name: sha256_file(src)}, attrs=attrs)
    normals, sae, P = groups["atlas"]["normals"], attrs["sae_deg"], len(groups["patches_atlas"]["rect"])
    if export_dir is not None:
        try:
            files = export_images(normals, Path(export_dir), out.stem)
        except OSError as exc:
            raise OutputError(f"{export_dir}: cannot write the exported images ({exc})") from None
        log.info("exported %s", ", ".join(str(f) for f in files))
    log.info("atlas %s: %d patches, %dx%d texels, utilization %.3f, SAE NURBS %.2f deg (quantized %.2f), "
             "grid %.2f, uniform %.2f -> %s", src.name, P, normals.shape[1], normals.shape[0],
             attrs["utilization"], sae["nurbs"], sae["nurbs_quantized"], sae["grid"], sae["uniform"], out)
