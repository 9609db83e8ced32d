"""`nmcompile stage read MODEL -o OUT.h5`"""

from __future__ import annotations

import logging

import click

from nmcompile.artifact import sha256_file, write_artifact
from nmcompile.read import ReadOptions, read

from .common import check_output, options_params, require_input

log = logging.getLogger("nmcompile")

SCHEMA = "nmcompile.read"
INPUTS = ["model"]
OPTIONS = ReadOptions


def run(inputs: dict, opts: ReadOptions, ctx=None):
    """The read stage on inputs["model"] (a path): (groups, attrs)."""
    result = read(inputs["model"], opts)
    return result.groups, result.attrs


@click.command()
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Read artifact (.h5).")
@click.option("--strict", is_flag=True, help="A face that cannot become a patch is an error.")
@click.option("--format", "fmt", type=click.Choice(["auto", "step", "iges", "brep"]), default="auto", show_default=True)
def command(model, output, strict, fmt):
    """Read a STEP / IGES / BREP model into B-spline patches and trims."""
    src = require_input(model)
    out = check_output(output)
    opts = ReadOptions(strict=strict, format=fmt)
    groups, attrs = run({"model": src}, opts)
    write_artifact(out, SCHEMA, groups, params=options_params(opts), inputs={src.name: sha256_file(src)}, attrs=attrs)
    n = len(groups["patches"]["face_id"])
    log.info("read %s: %d patches, %d skipped faces -> %s", src.name, n, len(groups["skipped"]["face_id"]), out)
