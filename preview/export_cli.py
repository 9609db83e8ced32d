"""``nmcompile export MODEL.nmpack -o MODEL.glb|MODEL.gltf``: the command around ``preview.gltf``.

Exit codes as the rest of the CLI: 64 bad options (an error list that does
not parse, an output that is neither .glb nor .gltf), 65 a damaged or
foreign pack, 66 a missing pack, 73 an output that cannot be created or
that names the input (a .gltf's .bin and .png files included).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import click
from nmcompile.console import check_output, emit_json, refuse_overwrite, require_input
from nmcompile.errors import OptionsError

from .gltf import ExportOptions, export_gltf

log = logging.getLogger("nmcompile")


def _values(text: str, flag: str) -> tuple:
    items = tuple(x.strip() for x in str(text).split(",") if x.strip())
    if not items:
        raise OptionsError(f"export: {flag} needs at least one value (mm, or a multiple of the size like 1e-3x)")
    return items


@click.command("export")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False),
              help="MODEL.glb (one file) or MODEL.gltf (+ MODEL.bin and MODEL_lodK.png beside it).")
@click.option("--errors", default=None, metavar="E1,E2,...",
              help="Geometric error of each LOD level: mm, or a multiple of the model's size ('1e-3x'). "
                   f"[default: {','.join(ExportOptions.errors)}]")
@click.option("--distances", default=None, metavar="D1,D2,...",
              help="Instead of --errors: the viewing distance of each level (mm, or a multiple of the model's "
                   "size, '3x'); its error is --pixel-error pixels there on a 1080-pixel-high screen at --fov.")
@click.option("--pixel-error", type=float, default=ExportOptions.coverage_pixels, show_default=True, metavar="P",
              help="Pixels of error a level may show: sets the levels' errors with --distances, and the "
                   "MSFT_screencoverage hints either way.")
@click.option("--fov", "fov_deg", type=float, default=ExportOptions.fov_deg, show_default=True, metavar="DEG",
              help="Vertical field of view, degrees, for --distances.")
@click.option("--resolution", type=int, default=ExportOptions.resolution, show_default=True,
              help="Normal-map texels per side per texel of the pack's atlas (1, 2, 4 or 8).")
@click.option("--up", type=click.Choice(["z", "y"]), default=ExportOptions.up, show_default=True,
              help="The model's up axis; z is turned into glTF's +Y up by the root node.")
@click.option("--instancing/--no-instancing", default=ExportOptions.instancing, show_default=True,
              help="Instances that place the same part share one mesh per level (nodes carry the placements).")
@click.option("--vertex-normals", "vertex_deg", type=float, default=ExportOptions.vertex_deg, show_default=True,
              metavar="DEG", help="Triangles whose vertex normals are within DEG of the surface (or constant) are "
                                  "drawn without the normal map; 0: only constant normals.")
@click.option("--json", "as_json", is_flag=True, help="Print the levels (error, triangles, bytes) as JSON.")
def command(model, output, errors, distances, pixel_error, fov_deg, resolution, up, instancing, vertex_deg, as_json):
    """Export MODEL.nmpack as glTF 2.0: crack-free LOD levels (MSFT_lod) with tangent-space normal maps."""
    from .scene import load_scene

    if errors is not None and distances is not None:
        raise OptionsError("export: give --errors or --distances, not both")
    opts = ExportOptions(errors=ExportOptions.errors if errors is None else _values(errors, "--errors"),
                         distances=() if distances is None else _values(distances, "--distances"),
                         coverage_pixels=pixel_error, fov_deg=fov_deg, resolution=resolution, up=up,
                         instancing=instancing, vertex_deg=vertex_deg)
    opts.validate()  # before the pack is read
    out = Path(output)
    if out.suffix.lower() not in (".glb", ".gltf"):
        raise OptionsError(f"export: -o {output}: the output must end in .glb or .gltf")
    src = require_input(model)
    check_output(out)
    stem = out.stem
    side = [out.with_name(f"{stem}.bin")] + [out.with_name(f"{stem}_lod{k}.png") for k in range(opts.n_levels)] \
        if out.suffix.lower() == ".gltf" else []
    for p in [out] + side:
        refuse_overwrite(p, [src])
    t = time.perf_counter()
    scene = load_scene(src)
    ex = export_gltf(scene, opts, name=Path(str(scene.attrs.get("source_file") or src.name)).stem)
    files = ex.write(out)
    sizes = {str(p): p.stat().st_size for p in files}
    for lev in ex.levels:
        shared = f" ({lev['stored_triangles']} stored)" if lev["stored_triangles"] != lev["triangles"] else ""
        log.info("level %d: error %.4g mm (%.3gx), %d triangles%s, measured %.4g mm", lev["level"], lev["error_mm"],
                 lev["error_rel"], lev["triangles"], shared, lev["max_error_mm"])
    log.info("export %s -> %s (%d bytes%s, %.1f s)", src.name, out, sum(sizes.values()),
             f" in {len(files)} files" if len(files) > 1 else "", time.perf_counter() - t)
    if as_json:
        emit_json({"levels": ex.levels, "files": sizes})
