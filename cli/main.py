"""The `nmcompile` command line.

    nmcompile stage read MODEL -o OUT.h5      run one stage
    nmcompile check FILE [--json]             validate any artifact
    nmcompile info FILE [--json]              schema, version and counts

Exit codes (BSD sysexits): 0 success, 64 usage, 65 bad input data, 66 missing
input, 70 internal error, 73 cannot create output, 74 I/O error. Errors are
one line on stderr naming the file and the problem; `-v` adds tracebacks for
internal errors.
"""

from __future__ import annotations

import importlib
import json
import logging
import sys

import click

from nmcompile import __version__
from nmcompile.errors import EX_DATAERR, EX_IOERR, EX_SOFTWARE, NmError

from .common import emit_json, setup_logging

log = logging.getLogger("nmcompile")

# Stage commands live in cli/stage_<name>.py, each exposing a click `command`.
STAGES = ["read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nmcompile")
@click.option("-q", "--quiet", is_flag=True, help="Only errors.")
@click.option("-v", "--verbose", count=True, help="More log output (-vv: OCCT messages too).")
@click.pass_context
def cli(ctx, quiet, verbose):
    """Compile trimmed NURBS CAD models into view-dependent LOD render assets."""
    ctx.ensure_object(dict)
    ctx.obj["verbose"] = verbose
    setup_logging(quiet, verbose)


@cli.group()
def stage():
    """Run one stage: nmcompile stage NAME IN -o OUT.h5"""


for _name in STAGES:
    try:
        _mod = importlib.import_module(f"nmcompile.cli.stage_{_name}")
    except ModuleNotFoundError as _exc:
        if _exc.name != f"nmcompile.cli.stage_{_name}":
            raise
        continue
    stage.add_command(_mod.command, _name)


@cli.command()
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def check(file, as_json):
    """Validate an artifact against schemas/ (exit 0 valid, 65 not)."""
    from nmcompile.artifact import check_artifact

    report = check_artifact(file)
    if as_json:
        emit_json(report)
    else:
        if report["valid"]:
            click.echo(f"{file}: valid {report.get('schema')} {report.get('version')}")
        else:
            for p in report["problems"]:
                click.echo(f"{file}: {p}", err=True)
    sys.exit(0 if report["valid"] else EX_DATAERR)


@cli.command()
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def info(file, as_json):
    """Schema, version and counts of an artifact."""
    from nmcompile.artifact import read_artifact

    from .summaries import summarize

    art = read_artifact(file)
    out = {"file": file, "schema": art.schema, "version": art.version, "producer": art.producer}
    out.update(summarize(art))
    if as_json:
        emit_json(out)
    else:
        for k, v in out.items():
            click.echo(f"{k}: {json.dumps(v) if isinstance(v, (list, dict)) else v}")


def _hoist_global_flags(argv: list[str]) -> list[str]:
    """Accept -q/-v anywhere (`nmcompile stage read X -o Y -q`), as farms write them."""
    flags = {"-q", "--quiet", "-v", "-vv", "-vvv", "--verbose"}
    head, rest = [], []
    for i, a in enumerate(argv):
        if a == "--":
            rest.extend(argv[i:])
            break
        (head if a in flags else rest).append(a)
    return head + rest


def main(argv=None):
    """Entry point: map every failure to its exit code and one line."""
    from nmcompile.artifact import ArtifactError

    argv = _hoist_global_flags(list(sys.argv[1:] if argv is None else argv))
    try:
        cli.main(args=argv, prog_name="nmcompile", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code if exc.exit_code != 2 else 64)
    except click.exceptions.Abort:
        click.echo("nmcompile: interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo("nmcompile: interrupted", err=True)
        sys.exit(130)
    except NmError as exc:
        click.echo(f"nmcompile: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except ArtifactError as exc:  # an input artifact is invalid or damaged
        click.echo(f"nmcompile: error: {exc}", err=True)
        sys.exit(EX_DATAERR)
    except OSError as exc:  # disk full, permissions, vanished folder
        click.echo(f"nmcompile: error: {exc.filename or ''}: {exc.strerror or exc}", err=True)
        sys.exit(EX_IOERR)
    except Exception as exc:  # a bug: say so, in one line unless -v
        if log.isEnabledFor(logging.DEBUG):
            logging.getLogger("nmcompile").exception("internal error")
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        click.echo(f"nmcompile: internal error: {msg} (run with -v for a traceback)", err=True)
        sys.exit(EX_SOFTWARE)
    sys.exit(0)


if __name__ == "__main__":
    main()
