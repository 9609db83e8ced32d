"""`nmcompile stage texfit STRETCH.h5 -o OUT.h5`

Input: a stretch artifact (which carries the geometry).  Output: a texfit
artifact carrying geometry, materials and the stretch results forward.
"""

from __future__ import annotations

import logging

import click
import numpy as np

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.texfit import TexfitOptions, texfit

from .common import check_output, options_params, require_input
from .patchwork import map_patches
from .stage_stretch import STRETCH_KEYS, geometry_of, instances_of, materials_of

log = logging.getLogger("nmcompile")
GRID_BYTES = 17 * 17 * 2 * 4


TF_KEYS = ("max_error", "rms_error", "vertex_error", "border_error", "min_jacobian", "blend", "bytes_nurbs")


def _texfit_fn(geo, extra, opts):
    res = texfit(geo, extra["grid"], extra["size"], opts)
    return {"tex_poles": res.tex_poles, **{k: getattr(res, k) for k in TF_KEYS}}


def _split(tf, geo):
    off = geo["poles_offsets"]
    return [{"tex_poles": tf["tex_poles"][off[j]:off[j + 1]], **{k: tf[k][j] for k in TF_KEYS}}
            for j in range(len(geo["degree_u"]))]


def _merge(per_patch):
    out = {"tex_poles": np.concatenate([d["tex_poles"] for d in per_patch]) if per_patch
           else np.zeros((0, 2), np.float32)}
    out.update({k: np.array([d[k] for d in per_patch]) for k in TF_KEYS})
    return out


SCHEMA = "nmcompile.texfit"
INPUTS = ["stretch"]
OPTIONS = TexfitOptions


def run(inputs: dict, opts: TexfitOptions, ctx=None):
    """Texfit on the stretch artifact: (groups, attrs)."""
    art = inputs["stretch"]
    geo = geometry_of(art.groups)
    st = {k: art.groups["stretch"][k] for k in STRETCH_KEYS}
    tf = map_patches("texfit", _texfit_fn, geo, {"grid": st["grid"], "size": st["size"]}, opts, ctx,
                     _split, _merge)
    P = len(tf["max_error"])
    stats = {
        "patches": P,
        "max_error_texels": float(tf["max_error"].max()) if P else 0.0,
        "mean_rms_error_texels": float(tf["rms_error"].mean()) if P else 0.0,
        "blended_patches": int((tf["blend"] > 0).sum()),
        "folded_patches": int((tf["min_jacobian"] <= 0).sum()),
        "bytes_per_patch_nurbs": float(tf["bytes_nurbs"].mean()) if P else 0.0,
        "bytes_per_patch_grid": GRID_BYTES,
    }
    groups = {"patches": geo, "materials": materials_of(art.groups), "instances": instances_of(art.groups),
              "stretch": st, "texfit": tf}
    return groups, {"resolution_deg": float(art.attrs["resolution_deg"]), "stats": stats}


@click.command()
@click.argument("stretch_path", metavar="STRETCH.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Texfit artifact (.h5).")
@click.option("--border-weight", type=float, default=TexfitOptions.border_weight, show_default=True)
@click.option("--regularization", type=float, default=TexfitOptions.regularization, show_default=True)
def command(stretch_path, output, border_weight, regularization):
    """Fit NURBS texture surfaces t(u,v) to the grid parametrizations."""
    src = require_input(stretch_path)
    out = check_output(output)
    opts = TexfitOptions(border_weight=border_weight, regularization=regularization)
    opts.validate()
    groups, attrs = run({"stretch": read_artifact(src, schema="nmcompile.stretch")}, opts)
    stats, P = attrs["stats"], attrs["stats"]["patches"]
    write_artifact(out, SCHEMA, groups, params=options_params(opts), inputs={src.name: sha256_file(src)}, attrs=attrs)
    log.info("texfit %s: %d patches, %.0f bytes per patch (grid %d), max fit error %.2f texels -> %s",
             src.name, P, stats["bytes_per_patch_nurbs"], GRID_BYTES, stats["max_error_texels"], out)
