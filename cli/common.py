"""Plumbing shared by the commands: logging, JSON output, artifact I/O edges."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path

import click

from nmcompile.errors import MissingInputError, OutputError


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
    if not parent.is_dir():
        raise OutputError(f"{p}: cannot create output: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OutputError(f"{p}: cannot create output: folder {parent} is not writable")
    if p.is_dir():
        raise OutputError(f"{p}: cannot create output: it is a folder")
    return p


def refuse_overwrite(output: Path, inputs: list[Path]) -> None:
    """An output path that names one of the inputs would destroy it: refuse (exit 73)."""
    for src in inputs:
        try:
            same = output.exists() and os.path.samefile(output, src)
        except OSError:
            same = False
        if same or output.resolve() == Path(src).resolve():
            raise OutputError(f"{output}: is the input {src}; choose another output path")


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
