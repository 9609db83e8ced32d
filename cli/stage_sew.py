"""`nmcompile stage sew POLYLINE.h5 -o OUT.h5`"""

from __future__ import annotations

import logging

import click

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.sew import MODES, SewOptions, sew

from .common import check_output, options_params, require_input

log = logging.getLogger("nmcompile")


SCHEMA = "nmcompile.sew"
INPUTS = ["polyline"]
OPTIONS = SewOptions


def run(inputs: dict, opts: SewOptions, ctx=None):
    """Sew the polyline artifact: (groups, attrs); attrs carry the sewing report."""
    art = inputs["polyline"]
    groups = sew(art.groups, opts, bbox_mm=art.attrs.get("bbox_mm"))
    report = groups.pop("report")
    attrs = dict(report, source_file=art.attrs.get("source_file", ""), bbox_mm=art.attrs.get("bbox_mm"),
                 chord_tol_mm=float(art.attrs["chord_tol_mm"]))
    return groups, attrs


@click.command()
@click.argument("polyline_path", metavar="POLYLINE.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Sew artifact (.h5).")
@click.option("--sew-tol", default="1e-5x", show_default=True,
              help="Modelling tolerance for geometric sewing: mm, or a multiple of the bbox diagonal.")
@click.option("--mode", type=click.Choice(MODES), default="auto", show_default=True,
              help="auto: CAD adjacency + geometric sewing of free edges.")
def command(polyline_path, output, sew_tol, mode):
    """Join the polylines of adjacent patches into one non-manifold graph."""
    opts = SewOptions(sew_tol=sew_tol, mode=mode)
    opts.validate()
    src = require_input(polyline_path)
    out = check_output(output)
    groups, attrs = run({"polyline": read_artifact(src, schema="nmcompile.polyline")}, opts)
    report = attrs
    write_artifact(out, SCHEMA, groups, params=options_params(opts),
                   inputs={src.name: sha256_file(src)}, attrs=attrs)
    log.info("sew %s: %d seam edges (%d free, %d manifold, %d non-manifold), max gap closed %.3g mm -> %s",
             src.name, report["seam_edges"], report["free_edges"], report["manifold_edges"],
             report["nonmanifold_edges"], report["max_gap_closed_mm"], out)
