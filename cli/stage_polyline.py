"""`nmcompile stage polyline READ.h5 -o OUT.h5`"""

from __future__ import annotations

import logging

import click

from nmcompile.artifact import read_artifact, sha256_file, write_artifact
from nmcompile.polyline import PolylineOptions, polyline

from .common import check_output, options_params, require_input

log = logging.getLogger("nmcompile")


SCHEMA = "nmcompile.polyline"
INPUTS = ["read"]
OPTIONS = PolylineOptions


def run(inputs: dict, opts: PolylineOptions, ctx=None):
    """Polylines of the read artifact's edges and uses: (groups, attrs)."""
    art = inputs["read"]
    groups = polyline(art.groups, opts, bbox_mm=art.attrs.get("bbox_mm"))
    tol = float(groups["info"]["chord_tol_mm"][0])
    attrs = dict(source_file=art.attrs.get("source_file", ""), bbox_mm=art.attrs.get("bbox_mm"), chord_tol_mm=tol)
    return groups, attrs


@click.command()
@click.argument("read_artifact_path", metavar="READ.h5", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Polyline artifact (.h5).")
@click.option("--chord-tol", default="1e-4x", show_default=True,
              help="Max distance polyline-curve: mm, or a multiple of the bbox diagonal ('1e-4x').")
def command(read_artifact_path, output, chord_tol):
    """Edges to 3D polylines within --chord-tol, uses to matching UV polylines."""
    opts = PolylineOptions(chord_tol=chord_tol)
    opts.validate()
    src = require_input(read_artifact_path)
    out = check_output(output)
    groups, attrs = run({"read": read_artifact(src, schema="nmcompile.read")}, opts)
    tol = attrs["chord_tol_mm"]
    write_artifact(out, SCHEMA, groups, params=options_params(opts),
                   inputs={src.name: sha256_file(src)}, attrs=attrs)
    log.info("polyline %s: %d edges, %d points, chord_tol %.3g mm -> %s", src.name,
             len(groups["edges"]["vertices"]), len(groups["edges"]["points"]), tol, out)
