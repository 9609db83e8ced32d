"""The stage contract: what every stage module declares beside its algorithm.

Each stage module (``read``, ``polyline``, ``sew``, ``seamgraph``,
``stretch``, ``texfit``, ``atlas``, ``pack``) ends with one declaration::

    STAGE = Stage(name="polyline", schema="nmcompile.polyline", inputs=("read",),
                  options=PolylineOptions, run=run, stats=stats,
                  help="Edges to 3D polylines within chord_tol, uses to matching UV polylines.")

``run(inputs, options, ctx) -> StageData``: one call shape for all stages.
``inputs`` maps each upstream stage name to its ``StageData`` (the groups
and root attributes of its artifact); the read stage alone gets the model
path under ``"model"``, because reading a file is what it is for.
``stats(data) -> dict`` is the stage's one statistics function: what the
compile report, the ``.nmpack`` metadata and the CLI's log line show.

``ctx`` (a ``RunContext``) gives per-patch stages parallelism and the patch
cache; ``RunContext()`` runs everything in process, uncached.

The driver (``build.build``) and ``nmcompile stage NAME`` both go through
``STAGES`` / ``stage(name)``; nothing else knows the stage list.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = ["Stage", "StageData", "RunContext", "PIPELINE", "stage", "stages"]

# Stage order of DESIGN.md. pack takes the last artifact of both branches.
PIPELINE = ("read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack")


@dataclass
class StageData:
    """A stage's result: ``groups`` ({group path: {dataset: array}}) and root ``attrs``."""

    groups: dict
    attrs: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)   # the options it was made with (read back from an artifact)


@dataclass(frozen=True)
class Stage:
    name: str
    schema: str
    inputs: tuple[str, ...]          # upstream stage names; ("model",) for read
    options: type                    # a StageOptions dataclass
    run: Callable                    # run(inputs: dict, options, ctx) -> StageData
    stats: Callable                  # stats(StageData) -> dict (JSON-able)
    help: str = ""
    # warnings(stats) -> one-line warnings about the model the statistics
    # reveal (open shells, non-manifold seams...): logged and in the report
    warnings: Callable | None = None


@dataclass
class RunContext:
    """What a stage may use besides its inputs: parallelism, the patch cache, progress."""

    jobs: int = 1
    scheduler: str | None = None
    progress: object = None          # an object with begin(name, reused) / end(name, seconds, reused)
    metadata: dict = field(default_factory=dict)   # for pack: source sha256, options, stage stats
    work_dir: Path | None = None     # the patch cache lives here (set by build)
    patch_reuse: dict = field(default_factory=dict)  # stage -> patches taken from the patch cache
    force: bool = False              # recompute every patch too (the cache is still refreshed)
    # The read stage runs OCCT in a supervised child process (read_guard):
    # None = the default limits, scaled by the model file's size.
    read_timeout_s: float | None = None
    read_memory_mb: float | None = None

    def parallel(self):
        """A joblib.Parallel for per-patch work (None: run in process).

        With a scheduler the caller switches joblib to its dask backend
        (``patchwork``), which sends the tasks to the cluster.
        """
        if self.jobs == 1 and not self.scheduler:
            return None
        import joblib

        return joblib.Parallel(n_jobs=-1 if self.scheduler else self.jobs, backend=None if self.scheduler else "loky")


def stage(name: str) -> Stage:
    """The declared stage ``name`` (KeyError for an unknown one)."""
    if name not in PIPELINE:
        raise KeyError(name)
    return importlib.import_module(f"nmcompile.{name}").STAGE


def stages() -> list[Stage]:
    return [stage(n) for n in PIPELINE]
