"""`nmcompile stage stretch READ.h5 -o OUT.h5 [--resolution 11.25]`

Input: a read artifact.  Output: a stretch artifact that also carries the
patch geometry and materials (so texfit and atlas need one input each).
"""

from __future__ import annotations

import logging

import click
import numpy as np

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.stretch import StretchOptions, stretch

from .common import check_output, options_params, require_input
from .patchwork import map_patches

log = logging.getLogger("nmcompile")

GEOMETRY_KEYS = ("face_id", "instance", "degree_u", "degree_v", "n_poles_u", "n_poles_v", "knots_u",
                 "knots_u_offsets", "knots_v", "knots_v_offsets", "poles", "poles_offsets", "rational",
                 "reversed", "domain", "material")
STRETCH_KEYS = ("grid", "size", "s_max", "flat", "sweeps", "sweeps_uniform", "converged",
                "energy_start", "energy_end", "start_blend")


def geometry_of(groups: dict) -> dict:
    return {k: groups["patches"][k] for k in GEOMETRY_KEYS}


def instances_of(groups: dict) -> dict:
    """The placed instances' name paths (product / part), carried to the .nmpack."""
    return {"name": [str(x) for x in groups["instances"]["name"]]}


def materials_of(groups: dict) -> dict:
    m = groups["materials"]
    return {"name": [str(x) for x in m["name"]], "rgba": m["rgba"]}


def stretch_stats(st: dict) -> dict:
    nf = st["flat"] == 0
    size = st["size"].astype(np.int64)
    return {
        "patches": int(len(size)),
        "flat_patches": int((~nf).sum()),
        "texels": int((size[:, 0] * size[:, 1]).sum()),
        "sweeps_stretch_start": float(st["sweeps"][nf].mean()) if nf.any() else 0.0,
        "sweeps_uniform_start": float(st["sweeps_uniform"][nf].mean()) if nf.any() else 0.0,
        "not_converged": int((st["converged"] == 0).sum()),
    }


def _stretch_fn(geo, extra, opts):
    res = stretch(geo, opts)
    return {k: getattr(res, k) for k in STRETCH_KEYS}


def _split(st, geo):
    return [{k: v[j] for k, v in st.items()} for j in range(len(geo["degree_u"]))]


def _merge(per_patch):
    return {k: np.stack([d[k] for d in per_patch]) for k in STRETCH_KEYS}


SCHEMA = "nmcompile.stretch"
INPUTS = ["read"]
OPTIONS = StretchOptions


def run(inputs: dict, opts: StretchOptions, ctx=None):
    """Stretch on the read artifact: (groups, attrs)."""
    art = inputs["read"]
    geo = geometry_of(art.groups)
    st = map_patches("stretch", _stretch_fn, geo, {}, opts, ctx, _split, _merge)
    stats = stretch_stats(st)
    groups = {"patches": geo, "materials": materials_of(art.groups), "instances": instances_of(art.groups),
              "stretch": st}
    return groups, {"resolution_deg": float(opts.resolution), "stats": stats}


@click.command()
@click.argument("read_artifact_path", metavar="READ.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Stretch artifact (.h5).")
@click.option("--resolution", type=float, default=StretchOptions.resolution, show_default=True,
              help="Degrees of normal change per texel.")
@click.option("--substeps", type=int, default=StretchOptions.substeps, show_default=True,
              help="Normal samples per grid edge for the arclength S.")
@click.option("--tolerance", type=float, default=StretchOptions.tolerance, show_default=True,
              help="Convergence: largest vertex move of a sweep, texels.")
@click.option("--max-sweeps", type=int, default=StretchOptions.max_sweeps, show_default=True)
@click.option("--relax", type=float, default=StretchOptions.relax, show_default=True,
              help="Over-relaxation of the local step, in (0, 2).")
@click.option("--max-texels", type=int, default=StretchOptions.max_texels, show_default=True)
@click.option("--no-uniform-start", is_flag=True, help="Skip counting sweeps from a uniform start.")
def command(read_artifact_path, output, resolution, substeps, tolerance, max_sweeps, relax, max_texels,
            no_uniform_start):
    """Signal-stretch parametrization of every patch's normal map."""
    src = require_input(read_artifact_path)
    out = check_output(output)
    opts = StretchOptions(resolution=resolution, substeps=substeps, tolerance=tolerance,
                          max_sweeps=max_sweeps, relax=relax, max_texels=max_texels,
                          uniform_start=not no_uniform_start)
    opts.validate()
    groups, attrs = run({"read": read_artifact(src, schema="nmcompile.read")}, opts)
    stats = attrs["stats"]
    write_artifact(out, SCHEMA, groups, params=options_params(opts), inputs={src.name: sha256_file(src)}, attrs=attrs)
    log.info("stretch %s: %d patches, %d texels, mean sweeps %.1f (uniform start %.1f) -> %s",
             src.name, stats["patches"], stats["texels"], stats["sweeps_stretch_start"],
             stats["sweeps_uniform_start"], out)
