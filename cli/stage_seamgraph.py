"""`nmcompile stage seamgraph SEW.h5 -o OUT.h5`"""

from __future__ import annotations

import logging

import click
import numpy as np

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.seamgraph import SeamGraphOptions, seamgraph

from .common import check_output, options_params, require_input

log = logging.getLogger("nmcompile")


SCHEMA = "nmcompile.seamgraph"
INPUTS = ["sew"]
OPTIONS = SeamGraphOptions


def run(inputs: dict, opts: SeamGraphOptions, ctx=None):
    """The multiresolution Seam Graph of the sew artifact: (groups, attrs)."""
    art = inputs["sew"]
    groups = seamgraph(art.groups, opts, bbox_mm=art.attrs.get("bbox_mm"))
    err = groups["points"]["error"]
    fin = err[np.isfinite(err)]
    attrs = dict(source_file=art.attrs.get("source_file", ""), bbox_mm=art.attrs.get("bbox_mm"),
                 chord_tol_mm=float(art.attrs["chord_tol_mm"]),
                 min_error_mm=float(fin.min()) if len(fin) else 0.0,
                 max_error_mm=float(fin.max()) if len(fin) else 0.0,
                 steps=int(groups["info"]["steps"][0]))
    return groups, attrs


@click.command()
@click.argument("sew_path", metavar="SEW.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Seamgraph artifact (.h5).")
@click.option("--max-error", default="0.1x", show_default=True,
              help="Stop simplifying beyond this error: mm, or a multiple of the bbox diagonal.")
@click.option("--no-collapse", is_flag=True, help="Only remove chain points; graph vertices stay.")
def command(sew_path, output, max_error, no_collapse):
    """Multiresolution Seam Graph: point errors for crack-free cuts at any error."""
    opts = SeamGraphOptions(max_error=max_error, collapse_vertices=not no_collapse)
    opts.validate()
    src = require_input(sew_path)
    out = check_output(output)
    groups, attrs = run({"sew": read_artifact(src, schema="nmcompile.sew")}, opts)
    err = groups["points"]["error"]
    write_artifact(out, SCHEMA, groups, params=options_params(opts),
                   inputs={src.name: sha256_file(src)}, attrs=attrs)
    log.info("seamgraph %s: %d points, %d steps, errors %.3g..%.3g mm, %d patches can vanish -> %s", src.name,
             len(err), attrs["steps"], attrs["min_error_mm"], attrs["max_error_mm"],
             int(np.isfinite(groups["patches"]["vanish_error"]).sum()), out)
