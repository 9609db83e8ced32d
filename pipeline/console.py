"""The edge where a command meets its user: log lines, exit codes, JSON, paths.

Shared by ``nmcompile`` and ``nmpreview`` (neither imports the other's CLI):
``run_guarded`` maps every failure to its exit code (BSD sysexits, see
``errors``) and one line on stderr; ``require_input`` / ``check_output`` /
``refuse_overwrite`` fail early with the file named; ``setup_logging`` gives
plain, timestamp-free lines on stderr (farm logs diff cleanly).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import warnings
from pathlib import Path

import click

from nmcompile.files import temp_path
from nmcompile.errors import EX_DATAERR, EX_IOERR, EX_SOFTWARE, MissingInputError, NmError, OutputError

log = logging.getLogger("nmcompile")


def setup_logging(quiet: bool, verbose: int) -> None:
    """Plain, timestamp-free lines on stderr (farm logs diff cleanly)."""
    level = logging.ERROR if quiet else (logging.DEBUG if verbose else logging.INFO)
    root = logging.getLogger("nmcompile")
    root.handlers[:] = []
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("nmcompile: %(levelname)s: %(message)s" if verbose else "nmcompile: %(message)s"))
    root.addHandler(h)
    root.setLevel(level)
    # OCCT's own messages are DEBUG in nmcompile.read; show them only at -vv.
    logging.getLogger("nmcompile.read").setLevel(logging.DEBUG if verbose >= 2 else max(level, logging.INFO))
    root.propagate = False
    # numpy's RuntimeWarnings (0/0 in a degenerate patch, ...) are not for a
    # farm's log: one DEBUG line each (shown with -v), never raw stderr text
    warnings.showwarning = _warning_to_log


def _warning_to_log(message, category, filename, lineno, file=None, line=None):
    log.debug("%s: %s (%s:%d)", category.__name__, message, Path(filename).name, lineno)


def emit_json(obj) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=True, default=_jsonable))


def _jsonable(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def require_input(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise MissingInputError(f"{p}: no such file")
    if not p.is_file() or not os.access(p, os.R_OK):
        raise MissingInputError(f"{p}: not a readable file")
    return p


def check_output(path) -> Path:
    """Fail early (exit 73) when the output cannot be created."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise OutputError(f"{p}: cannot create output: {parent} is a file, not a folder")
    if not parent.is_dir():
        raise OutputError(f"{p}: cannot create output: folder {parent} does not exist")
    if p.is_dir():
        raise OutputError(f"{p}: cannot create output: it is a folder")
    # os.access says yes for root on /proc or a read-only mount: create a file to know
    probe = temp_path(p)
    try:
        probe.open("xb").close()
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"{p}: cannot create output in {parent} ({exc.strerror or exc})") from None
    return p


def refuse_overwrite(output: Path, inputs: list[Path], outputs: list[Path] = ()) -> None:
    """An output path that names one of the inputs, or another output of the
    same command, would destroy it: refuse (exit 73)."""
    for src, what in [(p, "the input") for p in inputs] + [(p, "also the output") for p in outputs]:
        try:
            same = output.exists() and os.path.samefile(output, src)
        except OSError:
            same = False
        if same or output.resolve() == Path(src).resolve():
            raise OutputError(f"{output}: is {what} {src}; choose another path")


def log_stage(name: str, sources: str, stats: dict, out: Path) -> None:
    """The one log line of `nmcompile stage NAME`: its statistics, compactly."""
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} {fmt(x)}" for k, x in v.items()) + "}"
        return str(v)

    text = ", ".join(f"{k} {fmt(v)}" for k, v in stats.items())
    logging.getLogger("nmcompile").info("%s %s: %s -> %s", name, sources, text, out)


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


def run_guarded(command, argv, prog: str) -> None:
    """Run a click command; map every failure to its exit code and one line
    (shared by nmcompile and nmpreview)."""
    from nmcompile.artifact import ArtifactError

    argv = _hoist_global_flags(list(sys.argv[1:] if argv is None else argv))
    try:
        command.main(args=argv, prog_name=prog, standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:  # one line, like every other error (click's own takes three)
        where = getattr(getattr(exc, "ctx", None), "command_path", None) or prog
        hint = f" (try '{where} --help')" if isinstance(exc, click.UsageError) else ""
        click.echo(f"{prog}: error: {' '.join(exc.format_message().split())}{hint}", err=True)
        sys.exit(exc.exit_code if exc.exit_code != 2 else 64)
    except click.exceptions.Abort:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except NmError as exc:
        click.echo(f"{prog}: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except ArtifactError as exc:  # an input artifact is invalid or damaged
        click.echo(f"{prog}: error: {exc}", err=True)
        sys.exit(EX_DATAERR)
    except OSError as exc:  # disk full, permissions, vanished folder
        click.echo(f"{prog}: error: {exc.filename or ''}: {exc.strerror or exc}", err=True)
        sys.exit(EX_IOERR)
    except Exception as exc:  # a bug: say so, in one line unless -v
        if log.isEnabledFor(logging.DEBUG):
            logging.getLogger("nmcompile").exception("internal error")
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        click.echo(f"{prog}: internal error: {msg} (run with -v for a traceback)", err=True)
        sys.exit(EX_SOFTWARE)
    sys.exit(0)
