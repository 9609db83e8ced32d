"""`nmcompile stage pack SEAMGRAPH.h5 ATLAS.h5 -o OUT.nmpack`"""

from __future__ import annotations

import logging

import click

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.pack import PackOptions, pack

from .common import check_output, options_params, require_input

log = logging.getLogger("nmcompile")

SCHEMA = "nmcompile.pack"
INPUTS = ["seamgraph", "atlas"]
OPTIONS = PackOptions


def run(inputs: dict, opts: PackOptions, ctx=None):
    """Pack the seamgraph and atlas artifacts: (groups, attrs).

    `ctx.metadata` (set by the compile driver) adds the source sha256, the
    options and statistics of every stage; a standalone pack records what
    its two inputs carry.
    """
    seam, atl = inputs["seamgraph"], inputs["atlas"]
    groups = pack(seam.groups, atl.groups, opts)
    meta = getattr(ctx, "metadata", None) or {}
    stages = meta.get("stages") or {"seamgraph": dict(seam.attrs), "atlas": atl.attrs.get("stats", {})}
    options = meta.get("options") or {"seamgraph": seam.params, "atlas": atl.params}
    attrs = dict(source_file=str(seam.attrs.get("source_file", "")), source_sha256=meta.get("source_sha256", ""),
                 bbox_mm=seam.attrs.get("bbox_mm"), chord_tol_mm=float(seam.attrs["chord_tol_mm"]),
                 resolution_deg=float(atl.attrs["resolution_deg"]), utilization=float(atl.attrs["utilization"]),
                 sae_deg=atl.attrs["sae_deg"], options=options, stages=stages)
    return groups, attrs


@click.command()
@click.argument("seamgraph_path", metavar="SEAMGRAPH.h5", type=click.Path(dir_okay=False))
@click.argument("atlas_path", metavar="ATLAS.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output .nmpack.")
@click.option("--cone-samples", type=int, default=PackOptions.cone_samples, show_default=True)
def command(seamgraph_path, atlas_path, output, cone_samples):
    """Pack the Seam Graph and the normal atlas into one .nmpack."""
    sp, ap = require_input(seamgraph_path), require_input(atlas_path)
    out = check_output(output)
    opts = PackOptions(cone_samples=cone_samples)
    opts.validate()
    inputs = {"seamgraph": read_artifact(sp, schema="nmcompile.seamgraph"),
              "atlas": read_artifact(ap, schema="nmcompile.atlas")}
    groups, attrs = run(inputs, opts)
    write_artifact(out, SCHEMA, groups, params=options_params(opts),
                   inputs={sp.name: sha256_file(sp), ap.name: sha256_file(ap)}, attrs=attrs)
    log.info("pack: %d patches -> %s", len(groups["patches"]["face_id"]), out)
