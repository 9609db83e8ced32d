"""Stage progress: a bar on a terminal, plain log lines in a farm, nothing with -q."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("nmcompile")


class Progress:
    """One line per stage; on a TTY it is redrawn in place with a bar."""

    def __init__(self, stages: list[str], quiet: bool = False, stream=None):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)()) and not quiet
        self.quiet = quiet
        self.stages = stages
        self.done = 0
        self.t0 = time.perf_counter()

    def _bar(self, name: str, note: str) -> None:
        n = len(self.stages)
        width = 24
        filled = int(width * self.done / max(n, 1))
        line = f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{n} {name:<10s} {note}"
        self.stream.write(line.ljust(72))
        self.stream.flush()

    def begin(self, name: str, reused: bool) -> None:
        if self.tty:
            self._bar(name, "cached" if reused else "running")

    def end(self, name: str, seconds: float, reused: bool) -> None:
        self.done += 1
        if self.tty:
            self._bar(name, f"{'cached' if reused else f'{seconds:.2f} s'}")
            if self.done == len(self.stages):
                self.stream.write("\n")
                self.stream.flush()
        elif not self.quiet:
            log.info("%s: %s", name, "reused cached artifact" if reused else f"done in {seconds:.2f} s")
