"""Errors with the exit codes a build farm can act on (BSD sysexits).

Every error prints as one line naming the file and the problem; the CLI maps
the class to the exit code and never shows a traceback for these.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

EX_OK = 0
EX_USAGE = 64  # bad command line or stage options
EX_DATAERR = 65  # input data is bad (unreadable model, invalid artifact)
EX_NOINPUT = 66  # input file missing or unreadable
EX_SOFTWARE = 70  # internal error (a bug)
EX_CANTCREAT = 73  # cannot create the output
EX_IOERR = 74  # I/O error while reading or writing (any OSError: no class of its own)


class NmError(Exception):
    """Base of all expected failures; ``exit_code`` says which one."""

    exit_code = EX_SOFTWARE

    def __init__(self, message: str):
        # One line, always: farms grep logs line by line.
        super().__init__(" ".join(str(message).split()))


class UsageError(NmError):
    exit_code = EX_USAGE


class OptionsError(UsageError):
    """A stage option is out of range; the message names the stage."""


class BadInputError(NmError):
    exit_code = EX_DATAERR


class MissingInputError(NmError):
    exit_code = EX_NOINPUT


class OutputError(NmError):
    exit_code = EX_CANTCREAT


@contextlib.contextmanager
def naming(path):
    """Every NmError raised inside names ``path``: prefixed with it, same class, when it does not."""
    try:
        yield
    except NmError as exc:
        if Path(path).name not in str(exc):
            raise type(exc)(f"{path}: {exc}") from None
        raise
