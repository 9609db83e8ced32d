"""The `nmcompile` command line: argument parsing and printing, nothing else.

    nmcompile MODEL -o OUT.nmpack [--set STAGE.OPTION=VALUE ...]   every stage (nmcompile.build)
    nmcompile stage NAME IN... -o OUT.h5 [--option VALUE ...]      one stage, generated from its STAGE
    nmcompile check FILE [--json]             validate any artifact
    nmcompile info FILE [--json]              schema, version, statistics and counts
    nmcompile options [--json]                every stage option, default and help
    nmcompile report MODEL... [--json]        the paper's Table 1
    nmcompile export PACK -o OUT.glb|.gltf    glTF 2.0 LOD levels (nmcompile.preview.gltf)

Exit codes (BSD sysexits): 0 success, 64 usage, 65 bad input data, 66 missing
input, 70 internal error, 73 cannot create output, 74 I/O error. Errors are
one line on stderr naming the file and the problem; `-v` adds tracebacks for
internal errors.
"""

from __future__ import annotations

import importlib
import json
import math
import logging
import sys
from pathlib import Path

import click

from nmcompile import __version__
from nmcompile.console import emit_json, run_guarded, setup_logging
from nmcompile.errors import EX_DATAERR, naming
from nmcompile.stage import PIPELINE, RunContext, stages


class _DefaultCompile(click.Group):
    """`nmcompile MODEL -o OUT` means `nmcompile compile MODEL -o OUT`."""

    def parse_args(self, ctx, args):
        # global flags first (run_guarded hoists them); what follows is a command,
        # --help / --version, or the arguments of `compile` in any order
        i = 0
        while i < len(args) and (args[i] in ("-q", "--quiet", "--verbose") or
                                 (args[i].startswith("-v") and set(args[i][1:]) == {"v"})):
            i += 1
        if i < len(args) and args[i] not in self.commands and args[i] not in ("-h", "--help", "--version"):
            args = args[:i] + ["compile"] + args[i:]
        return super().parse_args(ctx, args)


@click.group(cls=_DefaultCompile, context_settings={"help_option_names": ["-h", "--help"]})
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
    """Run one stage: nmcompile stage NAME IN... -o OUT.h5"""


def _read_limits() -> list[click.Option]:
    """The limits of the supervised OCCT child (nmcompile.read_guard); not stage options:
    they change whether a read finishes, never what it produces."""
    return [click.Option(["--read-timeout"], type=click.FloatRange(min=1), default=None, metavar="SECONDS",
                         help="Kill OCCT's read past this (default: 120 s + 60 s per MB of the model)."),
            click.Option(["--read-memory"], type=click.FloatRange(min=64), default=None, metavar="MB",
                         help="Kill OCCT's read past this resident size (default: 2 GiB + 1 GiB per MB).")]


def _stage_command(st) -> click.Command:
    """`nmcompile stage NAME`: its inputs, -o, and one option per field of its options dataclass."""
    from nmcompile.options import option_fields

    params: list[click.Parameter] = []
    for i in st.inputs:
        params.append(click.Argument([f"in_{i}"], metavar="MODEL" if i == "model" else f"{i.upper()}.h5",
                                     type=click.Path(dir_okay=False)))
    params.append(click.Option(["-o", "--output"], required=True, type=click.Path(dir_okay=False),
                               help=f"{st.name} artifact (.h5)" if st.name != "pack" else "Output .nmpack."))
    for f in option_fields(st.options):
        m = f.metadata["option"]
        flag = m["flag"] or "--" + f.name.replace("_", "-")
        if m["kind"] == "bool":
            decl = [f"{flag}/--no-{flag[2:]}", f"opt_{f.name}"]
            params.append(click.Option(decl, default=f.default, show_default=True, help=m["help"]))
        else:
            typ = click.Choice(m["choices"]) if m["choices"] else str
            metavar = None if m["choices"] else {"int": "INTEGER", "float": "NUMBER", "length": "MM|Nx"}.get(m["kind"])
            params.append(click.Option([flag, f"opt_{f.name}"], type=typ, default=str(f.default), show_default=True,
                                       metavar=metavar, help=m["help"]))
    if st.name == "atlas":
        params.append(click.Option(["--export-dir"], type=click.Path(file_okay=False), default=None,
                                   help="Also write the atlas as OpenEXR (half) and 8-bit PNG here."))
    if st.name == "read":
        params.extend(_read_limits())

    def callback(output, export_dir=None, read_timeout=None, read_memory=None, **kw):
        from nmcompile.build import load_stage, run_stage, write_stage
        from nmcompile.files import sha256_file

        from nmcompile.console import check_output, log_stage, refuse_overwrite, require_input

        opts = st.options.from_text({k[4:]: v for k, v in kw.items() if k.startswith("opt_")})
        opts.validate()
        srcs = {i: require_input(kw[f"in_{i}"]) for i in st.inputs}
        out = check_output(output)
        refuse_overwrite(out, list(srcs.values()))
        if st.inputs == ("model",):
            inputs = {"model": srcs["model"]}
        else:
            inputs = {i: load_stage(p, i) for i, p in srcs.items()}
        with naming(next(iter(srcs.values()))):  # every error names the file it is about
            data = run_stage(st.name, inputs, opts, RunContext(read_timeout_s=read_timeout, read_memory_mb=read_memory))
        write_stage(out, st.name, data, opts, {p.name: sha256_file(p) for p in srcs.values()})
        if export_dir is not None:
            from .images import export_atlas_images

            export_atlas_images(data.groups["atlas"]["normals"], Path(export_dir), out.stem)
        log_stage(st.name, ", ".join(p.name for p in srcs.values()), st.stats(data), out)

    return click.Command(st.name, params=params, callback=callback, help=st.help, short_help=st.help)


for _st in stages():
    stage.add_command(_stage_command(_st), _st.name)


def _parse_sets(sets) -> dict:
    """--set STAGE.OPTION=VALUE ... -> {stage: {option: text}} (checked by build.resolve_options)."""
    values: dict = {}
    for item in sets:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise click.UsageError(f"--set {item}: expected STAGE.OPTION=VALUE")
        lhs, value = item.split("=", 1)
        stage_name, field = lhs.split(".", 1)
        if stage_name not in PIPELINE:
            raise click.UsageError(f"--set {item}: unknown stage {stage_name} (stages: {', '.join(PIPELINE)})")
        values.setdefault(stage_name, {})[field] = value
    return values


@cli.command("compile")
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False), help="Output .nmpack.")
@click.option("--work-dir", type=click.Path(file_okay=False), default=None,
              help="Stage artifacts (default: OUTPUT's folder/.nmcompile/OUTPUT-STEM).")
@click.option("--force", is_flag=True, help="Rebuild every stage, ignoring cached artifacts.")
@click.option("-j", "--jobs", type=click.IntRange(1, 512), default=1, show_default=True, help="Local worker processes.")
@click.option("--scheduler", default=None, help="dask.distributed scheduler address (tcp://host:8786).")
@click.option("-M", "--depfile", type=click.Path(dir_okay=False), default=None, help="Write a gcc-style depfile.")
@click.option("--strict", is_flag=True, help="read.strict: a face that cannot become a patch is an error.")
@click.option("--chord-tol", default=None, help="polyline.chord_tol: mm, or a multiple of the model's extent ('1e-4x').")
@click.option("--sew-tol", default=None, help="sew.sew_tol: mm, or a multiple of the model's extent.")
@click.option("--resolution", default=None, help="stretch.resolution: degrees of normal change per texel.")
@click.option("--set", "sets", multiple=True, metavar="STAGE.OPTION=VALUE",
              help="Any stage option (nmcompile stage NAME --help lists them).")
@click.option("--json", "as_json", is_flag=True, help="Print the final report as JSON.")
def compile_cmd(model, output, work_dir, force, jobs, scheduler, depfile, strict, chord_tol, sew_tol,
                resolution, sets, as_json, read_timeout, read_memory):
    """Compile MODEL (STEP/IGES/BREP) into OUTPUT.nmpack, reusing cached stages."""
    from nmcompile.build import build, resolve_options, write_depfile

    from nmcompile.console import check_output, refuse_overwrite, require_input
    from .progress import Progress

    values: dict = {}
    for stage_name, field, value in (("read", "strict", True if strict else None),
                                     ("polyline", "chord_tol", chord_tol), ("sew", "sew_tol", sew_tol),
                                     ("stretch", "resolution", resolution)):
        if value is not None:
            values.setdefault(stage_name, {})[field] = value
    for stage_name, fields in _parse_sets(sets).items():
        values.setdefault(stage_name, {}).update(fields)
    options = resolve_options(values)  # every option of every stage, before anything runs
    src = require_input(model)
    out = check_output(output)
    refuse_overwrite(out, [src])
    if depfile:
        refuse_overwrite(check_output(depfile), [src], [out])
    quiet = logging.getLogger("nmcompile").level >= logging.ERROR
    runctx = RunContext(jobs=jobs, scheduler=scheduler, progress=Progress(list(PIPELINE), quiet=quiet),
                        read_timeout_s=read_timeout, read_memory_mb=read_memory)
    client = None
    if scheduler:
        from distributed import Client

        try:
            client = Client(scheduler, timeout=30)
        except (OSError, ValueError, TypeError) as exc:  # unreachable, or not an address at all
            raise click.UsageError(f"--scheduler {scheduler}: cannot connect ({' '.join(str(exc).split())})") from None
        if quiet:  # -q: errors only, the cluster's warnings too (it logs through its own handler)
            logging.getLogger("distributed").setLevel(logging.ERROR)
    try:
        result = build(src, out, options, work_dir=Path(work_dir) if work_dir else None, force=force, ctx=runctx)
    except BaseException:
        if client is not None:
            # the backend's transfers still in flight die with the client: their tracebacks
            # are not the error, which the caller prints as its one line
            for name in ("tornado.application", "distributed", "asyncio"):
                logging.getLogger(name).setLevel(logging.CRITICAL)
        raise
    finally:
        if client is not None:
            client.close()
    if depfile:
        write_depfile(Path(depfile), out, result.dependencies)
    if as_json:
        emit_json(result.report())


compile_cmd.params.extend(_read_limits())


@cli.command("options")
@click.option("--json", "as_json", is_flag=True, help="As JSON: {stage: {option: default}}.")
def options_cmd(as_json):
    """Every stage option with its default: what --set STAGE.OPTION=VALUE and `stage NAME` take."""
    from nmcompile.options import option_fields

    if as_json:
        emit_json({st.name: st.options().as_dict() for st in stages()})
        return
    for st in stages():
        for f in option_fields(st.options):
            click.echo(f"{st.name}.{f.name}={_text(f.default)}  {f.metadata['option']['help']}")


def _text(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


class _Limit(click.ParamType):
    """A threshold: a finite number >= 0 (``nan`` would silently disable the check)."""

    name = "number"

    def __init__(self, integer: bool):
        self.integer = integer

    def convert(self, value, param, ctx):
        try:
            x = int(value) if self.integer else float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not {'a whole number' if self.integer else 'a number'}", param, ctx)
        if not math.isfinite(x) or x < 0:
            self.fail(f"{value!r} must be a finite number >= 0", param, ctx)
        return x


def _sewn(stat):
    """A sewing statistic from the .nmpack's `stages` metadata (None when the pack lacks it)."""
    return lambda summary, stages: (stages.get("sew") or {}).get(stat)


# (option, what it bounds, value(pack summary, pack `stages` metadata))
THRESHOLDS = (
    ("max_sae", "SAE (degrees)", lambda summary, stages: summary["sae_deg"]["nurbs"]),
    ("max_free_edges", "free seam edges", lambda summary, stages: summary["free_edges"]),
    ("max_nonmanifold_edges", "non-manifold seam edges", _sewn("nonmanifold_edges")),
    ("max_flipped_patches", "patches flipped to agree with their neighbours", _sewn("flipped_patches")),
    ("max_ambiguous_patches", "patches of ambiguous orientation (two-sided)", _sewn("ambiguous_patches")),
)


@cli.command()
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--max-sae", type=_Limit(False), default=None, help=".nmpack: fail when the SAE (degrees) exceeds this.")
@click.option("--max-free-edges", type=_Limit(True), default=None, help=".nmpack: fail when more seam edges are free.")
@click.option("--max-nonmanifold-edges", type=_Limit(True), default=None,
              help=".nmpack: fail when more seam edges join three or more patches.")
@click.option("--max-flipped-patches", type=_Limit(True), default=None,
              help=".nmpack: fail when more patches had to be flipped to agree with their neighbours.")
@click.option("--max-ambiguous-patches", type=_Limit(True), default=None,
              help=".nmpack: fail when more patches have an undecidable orientation (shaded two-sided).")
def check(file, as_json, **limits):
    """Validate an artifact against schemas/ and, for a .nmpack, its numbers
    (nmcompile.pack_numbers), consistency and thresholds. Exit 0 when everything
    holds, 65 when anything fails."""
    from nmcompile.artifact import check_artifact, read_artifact

    report = check_artifact(file)
    if report["valid"] and report.get("schema") == "nmcompile.pack":
        from nmcompile.artifact import ArtifactError
        from nmcompile.pack import summary
        from nmcompile.pack_codec import read_pack
        from nmcompile.pack_numbers import pack_problems

        try:
            art = read_pack(file)  # the 1.1 layout (a compact 2.0 pack dequantized)
        except ArtifactError as exc:
            report["problems"].extend(exc.problems)
        # the numbers first: consistency and the summary evaluate patches and walk indices
        # that only hold once they pass
        if not report["problems"]:
            report["problems"].extend(pack_problems(art.groups, art.attrs))
        if not report["problems"]:
            s = summary(art.groups, art.attrs)
            report["sae_deg"], report["free_edges"] = s["sae_deg"]["nurbs"], s["free_edges"]
            stages = art.attrs.get("stages") or {}
            for name, what, measured in THRESHOLDS:
                limit = limits[name]
                if limit is None:
                    continue
                flag = "--" + name.replace("_", "-")
                value = measured(s, stages)
                if value is None:
                    report["problems"].append(f"{flag}: this pack does not record its {what}")
                elif value > limit:
                    shown = f"{value:.3f}" if isinstance(value, float) else value
                    report["problems"].append(f"{shown} {what} > {flag} {limit}")
        report["valid"] = not report["problems"]
    elif report["valid"]:
        # a stage artifact: the numbers of any patch group carrying NURBS geometry (read ... atlas)
        from nmcompile.pack_numbers import GEOMETRY_KEYS, patch_problems

        for gname, group in read_artifact(file).groups.items():
            if all(k in group for k in GEOMETRY_KEYS) and ("poles" in group or "weights" in group):
                report["problems"].extend(patch_problems(group, gname))
        report["valid"] = not report["problems"]
    if as_json:
        emit_json(report)
    else:
        if report["valid"]:
            click.echo(f"{file}: valid {report.get('schema')} {report.get('version')}")
        else:
            for p in report["problems"]:
                click.echo(f"{file}: {p}", err=True)
    sys.exit(0 if report["valid"] else EX_DATAERR)


cli.add_command(importlib.import_module("nmcompile.cli.report").command, "report")
cli.add_command(importlib.import_module("nmcompile.preview.export_cli").command, "export")


@cli.command()
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def info(file, as_json):
    """Schema, version and counts of an artifact."""
    from nmcompile.artifact import read_artifact

    from .summaries import summarize

    art = read_artifact(file)
    if art.schema == "nmcompile.pack":  # the summary walks indices that hold only once the numbers do
        from nmcompile.artifact import ArtifactError
        from nmcompile.pack_codec import read_pack
        from nmcompile.pack_numbers import numeric_problems

        art = read_pack(file)  # the 1.1 layout (a compact 2.0 pack dequantized)

        problems = numeric_problems(art.groups, art.attrs)
        if problems:
            raise ArtifactError.from_problems(file, problems)
    out = {"file": file, "schema": art.schema, "version": art.version, "producer": art.producer}
    out.update(summarize(art))
    if as_json:
        emit_json(out)
    else:
        for k, v in out.items():
            click.echo(f"{k}: {json.dumps(v) if isinstance(v, (list, dict)) else v}")


def main(argv=None):
    """Entry point of nmcompile."""
    run_guarded(cli, argv, "nmcompile")


if __name__ == "__main__":
    main()
