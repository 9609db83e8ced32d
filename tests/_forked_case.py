"""What the fork tests' cases share: they run in a fresh interpreter (a pytest process has other
threads by then, and nmcompile forks only a single-threaded process), print one JSON line, and
compare sha256 digests of every array of a result."""

from __future__ import annotations

import hashlib
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np


def digest(groups: dict) -> str:
    """sha256 over every array (dtype, shape and bytes) and list of ``{group: {name: value}}``."""
    h = hashlib.sha256()
    for g in sorted(groups):
        for k in sorted(groups[g]):
            v = groups[g][k]
            h.update(f"{g}/{k}".encode())
            if isinstance(v, list):
                h.update(repr(v).encode())
            else:
                a = np.asarray(v)
                h.update(f"{a.dtype.str}{a.shape}".encode() + a.tobytes())
    return h.hexdigest()


def kept_log(name: str) -> list[str]:
    """The messages the logger ``name`` gets from now on, DEBUG included."""
    got: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            got.append(record.getMessage())

    lg = logging.getLogger(name)
    lg.setLevel(logging.DEBUG)
    lg.addHandler(Keep(logging.DEBUG))
    return got


def run_case(script: str, case: str, model_path: Path) -> dict:
    """The JSON line that ``tests/<script> CASE MODEL`` prints in a fresh interpreter."""
    p = subprocess.run([sys.executable, str(Path(__file__).with_name(script)), case, str(model_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout.splitlines()[-1])
