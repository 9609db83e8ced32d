"""The compile driver: every stage in order, cached by content, then pack.

    nmcompile MODEL -o OUT.nmpack [--work-dir DIR] [--force] [-j N] [--scheduler ADDR]

Each stage artifact lives in the work folder under a name that carries its
cache key: sha256 of (stage, producer version, stage options, the keys of its
inputs; for the read stage the sha256 of the model file). Same key, same
bytes (every artifact is deterministic), so an artifact whose key matches and
that validates is reused; `--force` rebuilds. Timestamps play no part, so a
copied or touched work folder stays valid and an edited model never is.

Every stage module in cli/ (`stage_<name>.py`) exposes the stage to the
driver as `SCHEMA`, `INPUTS` (upstream stage names, or "model" for read),
`OPTIONS` (its options dataclass) and `run(inputs, opts, ctx) -> (groups,
attrs)`, where `inputs` maps each upstream name to its `Artifact` (read gets
the model path). The click command of each stage is a thin wrapper around the
same `run`, so `nmcompile stage NAME` and the driver cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from nmcompile import __version__
from nmcompile.artifact import check_artifact, is_temp_path, read_artifact, sha256_file, write_artifact
from nmcompile.errors import OutputError

from .common import options_params

log = logging.getLogger("nmcompile")

# Stage order of DESIGN.md. pack takes the last artifact of both branches.
PIPELINE = ["read", "polyline", "sew", "seamgraph", "stretch", "texfit", "atlas", "pack"]


@dataclass
class RunContext:
    """What a stage may use besides its inputs: parallelism and progress."""

    jobs: int = 1
    scheduler: str | None = None
    progress: object = None  # cli.progress.Progress
    metadata: dict = field(default_factory=dict)  # for pack: source sha256, options, stage stats
    work_dir: Path | None = None  # patch cache lives here (set by build)
    patch_reuse: dict = field(default_factory=dict)  # stage -> patches taken from the patch cache
    force: bool = False  # --force: recompute every patch too (the cache is still refreshed)

    def parallel(self):
        """A joblib.Parallel for per-patch work (None: run in process).

        With a scheduler the caller switches joblib to its dask backend
        (cli.patchwork), which sends the tasks to the cluster.
        """
        if self.jobs == 1 and not self.scheduler:
            return None
        import joblib

        return joblib.Parallel(n_jobs=-1 if self.scheduler else self.jobs, backend=None if self.scheduler else "loky")


def stage_module(name: str):
    return importlib.import_module(f"nmcompile.cli.stage_{name}")


def options_json(opts) -> str:
    return json.dumps(dataclasses.asdict(opts), sort_keys=True, separators=(",", ":"))


def cache_key(stage: str, opts, input_keys: list[str]) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"stage": stage, "producer": __version__, "options": options_json(opts),
                         "inputs": input_keys}, sort_keys=True).encode())
    return h.hexdigest()


@dataclass
class StageRecord:
    name: str
    key: str
    path: Path
    reused: bool
    seconds: float
    stats: dict = field(default_factory=dict)


@dataclass
class BuildResult:
    output: Path
    stages: list[StageRecord]
    dependencies: list[Path]
    patch_reuse: dict = field(default_factory=dict)

    def report(self) -> dict:
        return {
            "patch_reuse": self.patch_reuse,
            "output": str(self.output),
            "stages": {s.name: {"seconds": round(s.seconds, 3), "reused": s.reused, "artifact": str(s.path)}
                       for s in self.stages},
            "seconds_total": round(sum(s.seconds for s in self.stages), 3),
        }


def default_work_dir(output: Path, model: Path) -> Path:
    return output.parent / ".nmcompile" / output.stem


def build(model: Path, output: Path, options: dict, *, work_dir: Path | None = None, force: bool = False,
          ctx: RunContext | None = None, stop_after: str | None = None) -> BuildResult:
    """Run the pipeline for `model`; the last stage's artifact becomes `output`.

    `options` maps stage name -> options dataclass (missing: defaults).
    """
    ctx = ctx or RunContext()
    work_dir = Path(work_dir) if work_dir else default_work_dir(output, model)
    try:
        work_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{work_dir}: cannot create the work folder ({exc.strerror})") from None
    stages: list[str] = []
    for s in PIPELINE:
        if _available(s) and all(i == "model" or i in stages for i in stage_module(s).INPUTS):
            stages.append(s)
    if stop_after:
        stages = stages[: stages.index(stop_after) + 1]
    ctx.work_dir = work_dir
    ctx.force = force
    model_key = sha256_file(model)
    keys: dict[str, str] = {}
    paths: dict[str, Path] = {}
    records: list[StageRecord] = []
    for name in stages:
        mod = stage_module(name)
        opts = options.get(name) or mod.OPTIONS()
        opts.validate()
        input_keys = [model_key] if mod.INPUTS == ["model"] else [keys[i] for i in mod.INPUTS]
        key = cache_key(name, opts, input_keys)
        path = work_dir / f"{model.stem}.{name}.{key[:16]}.h5"
        t0 = time.perf_counter()
        reused = (not force) and path.is_file() and check_artifact(path)["valid"]
        if ctx.progress:
            ctx.progress.begin(name, reused)
        if not reused:
            if mod.INPUTS == ["model"]:
                inputs = {"model": model}
                hashes = {model.name: model_key}
            else:
                inputs = {i: read_artifact(paths[i], schema=stage_module(i).SCHEMA) for i in mod.INPUTS}
                hashes = {paths[i].name: sha256_file(paths[i]) for i in mod.INPUTS}
            if name == "pack":
                ctx.metadata = {"source_sha256": model_key,
                                "options": {r.name: dataclasses.asdict(options.get(r.name) or stage_module(r.name).OPTIONS())
                                            for r in records},
                                # statistics, never timings: the .nmpack must not depend on the run
                                "stages": {r.name: _stage_stats(paths[r.name]) for r in records}}
            groups, attrs = mod.run(inputs, opts, ctx)
            write_artifact(path, mod.SCHEMA, groups, params=options_params(opts), inputs=hashes, attrs=attrs)
        dt = time.perf_counter() - t0
        if ctx.progress:
            ctx.progress.end(name, dt, reused)
        keys[name], paths[name] = key, path
        records.append(StageRecord(name, key, path, reused, dt))
    _publish(paths[stages[-1]], output)
    result = BuildResult(output=output, stages=records, dependencies=[model], patch_reuse=dict(ctx.patch_reuse))
    # Timings live beside the artifacts, not in them (byte-identical outputs).
    report = dict(result.report(), output_sha256=sha256_file(output))
    (work_dir / "build-report.json").write_text(json.dumps(report, indent=1, sort_keys=True))
    return result


def _stage_stats(path: Path) -> dict:
    """What a stage recorded about its run: its `stats` attribute, else its own
    root attributes (e.g. the sewing report), never the bookkeeping ones."""
    art = read_artifact(path)
    if "stats" in art.attrs:
        return art.attrs["stats"]
    skip = {"schema", "schema_version", "producer", "params", "inputs", "bbox_mm", "source_file"}
    return {k: v for k, v in sorted(art.attrs.items()) if k not in skip and "/" not in k}


def _available(stage: str) -> bool:
    try:
        mod = stage_module(stage)
    except ModuleNotFoundError:
        return False
    return all(hasattr(mod, a) for a in ("SCHEMA", "INPUTS", "OPTIONS", "run"))


def _publish(artifact: Path, output: Path) -> None:
    """Copy the final artifact to the output path atomically."""
    tmp = output.parent / f".{output.name}.{os.getpid()}.tmp"
    try:
        shutil.copyfile(artifact, tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, output)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise OutputError(f"{output}: cannot create output ({exc.strerror})") from None


def write_depfile(path: Path, output: Path, deps: list[Path]) -> None:
    """gcc-style depfile: `output: dep dep ...` (spaces escaped)."""
    esc = lambda p: str(p).replace(" ", "\\ ")  # noqa: E731
    text = f"{esc(output)}: " + " ".join(esc(d) for d in deps) + "\n"
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    tmp.write_text(text)
    os.replace(tmp, path)


__all__ = ["build", "BuildResult", "RunContext", "write_depfile", "PIPELINE", "is_temp_path"]
