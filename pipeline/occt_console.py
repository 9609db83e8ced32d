"""OCCT's console output, captured into the ``nmcompile.read`` log.

Open CASCADE's readers and algorithms print through C-level printers to
file descriptor 1, bypassing ``sys.stdout``; on a farm that chatter would
land in the job's output. The read stage runs its OCCT calls inside
``captured_stdout()``, which redirects fd 1 to a temporary file and logs
every line at DEBUG in ``nmcompile.read`` (shown at ``-vv``);
``occt_reason`` picks the line worth quoting in a one-line error.

Separate from the CAD code because it is about the process (file
descriptors, the log), not about geometry; it imports no OCP itself.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile

__all__ = ["captured_stdout", "occt_reason"]

log = logging.getLogger("nmcompile.read")


@contextlib.contextmanager
def captured_stdout():
    """Redirect fd 1 (where OCCT's printers write) to a temp file.

    Yields a dict whose ``"text"`` is the captured output once the block
    has left; each non-blank line is also logged at DEBUG as ``OCCT: ...``.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    buf = tempfile.TemporaryFile(mode="w+b")
    os.dup2(buf.fileno(), 1)
    box = {"text": ""}
    try:
        yield box
    finally:
        try:
            sys.stdout.flush()
        except Exception:
            pass
        os.dup2(saved, 1)
        os.close(saved)
        buf.seek(0)
        box["text"] = buf.read().decode("utf-8", "replace")
        buf.close()
        for line in box["text"].splitlines():
            if line.strip():
                log.debug("OCCT: %s", line.rstrip())


def occt_reason(text: str) -> str:
    """The most telling line OCCT printed (for one-line errors)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)  # OCCT colours its errors on a tty
    lines = [l.strip(" *") for l in text.splitlines() if l.strip(" *")]
    for key in ("Undefined Parsing", "Error", "error", "Fail", "fail"):
        for l in lines:
            if key in l:
                return l[:200]
    return lines[-1][:200] if lines else ""
