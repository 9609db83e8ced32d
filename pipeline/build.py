"""The compile driver: every stage in order, cached by content, then published.

Example::

    from nmcompile.build import build, resolve_options
    from nmcompile.stage import RunContext

    options = resolve_options({"stretch": {"resolution": "5.625"}})   # all validated here
    result = build(Path("m.step"), Path("m.nmpack"), options, ctx=RunContext(jobs=2))
    result.report()["stages"]["atlas"]["seconds"]

Each stage artifact lives in the work folder under a name that carries its
cache key: sha256 of (stage, producer version, stage options, the keys of its
inputs; for the read stage the sha256 of the model file). Same key, same
bytes (every artifact is deterministic), so an artifact whose key matches is
reused, but only once it proves to be that key's artifact: it validates, its
content matches its recorded ``content_sha256``, and its recorded options and
input hashes are this build's (an artifact of another model copied over the
name, or one edited in place, is recomputed with one log line, never
published). ``force`` rebuilds. Timestamps play no part, so a copied or
touched work folder stays valid and an edited model never is.

The driver knows no stage by name: it walks ``stage.PIPELINE`` and calls
each declared ``Stage.run``. Before every stage it fills ``ctx.metadata``
with the source sha256 and the options and statistics of the stages done so
far; the pack stage records them in the ``.nmpack``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from nmcompile import __version__
from nmcompile.cpu_profile import signature

from .artifact import ArtifactError, read_artifact, write_artifact
from .errors import OptionsError, OutputError, naming
from .files import atomic_write, sha256_file
from .stage import PIPELINE, RunContext, StageData, stage

log = logging.getLogger("nmcompile")

__all__ = ["build", "BuildResult", "StageRecord", "resolve_options", "cache_key", "write_depfile",
           "run_stage", "default_work_dir"]


def resolve_options(values: dict | None = None) -> dict:
    """{stage: options dataclass or {field: text}} -> {stage: options} for every stage, all validated.

    Raises OptionsError (naming the stage and option) before anything runs.
    """
    values = dict(values or {})
    unknown = sorted(set(values) - set(PIPELINE))
    if unknown:
        raise OptionsError(f"unknown stage {unknown[0]} (stages: {', '.join(PIPELINE)})")
    out = {}
    for name in PIPELINE:
        cls = stage(name).options
        v = values.get(name)
        opts = v if isinstance(v, cls) else cls.from_text(v or {})
        opts.validate()
        out[name] = opts
    return out


def options_json(opts) -> str:
    return json.dumps(opts.as_dict(), sort_keys=True, separators=(",", ":"))


def cache_key(stage_name: str, opts, input_keys: list[str]) -> str:
    h = hashlib.sha256()
    # the arithmetic too: an artifact computed with another one is not these bytes (cpu_profile)
    h.update(json.dumps({"stage": stage_name, "producer": __version__, "arithmetic": signature(),
                         "options": options_json(opts), "inputs": input_keys}, sort_keys=True).encode())
    return h.hexdigest()


def run_stage(name: str, inputs: dict, opts, ctx: RunContext | None = None) -> StageData:
    """One stage on in-memory inputs ({upstream name: StageData}, or {"model": path} for read)."""
    st = stage(name)
    opts.validate()
    return st.run(inputs, opts, ctx or RunContext())


def write_stage(path: Path, name: str, data: StageData, opts, input_hashes: dict) -> None:
    """A stage's result as its artifact (validated against its schema, atomic)."""
    write_artifact(path, stage(name).schema, data.groups, params=opts.as_dict(), inputs=input_hashes,
                   attrs=data.attrs)


def load_stage(path: Path, name: str) -> StageData:
    art = read_artifact(path, schema=stage(name).schema)
    return StageData(art.groups, art.attrs, art.params)


@dataclass
class StageRecord:
    name: str
    key: str
    path: Path
    reused: bool
    seconds: float


@dataclass
class BuildResult:
    output: Path
    stages: list[StageRecord]
    dependencies: list[Path]
    patch_reuse: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # about the model (Stage.warnings), one line each

    def report(self) -> dict:
        return {
            "patch_reuse": self.patch_reuse,
            "warnings": self.warnings,
            "output": str(self.output),
            "stages": {s.name: {"seconds": round(s.seconds, 3), "reused": s.reused, "artifact": str(s.path)}
                       for s in self.stages},
            "seconds_total": round(sum(s.seconds for s in self.stages), 3),
        }


def default_work_dir(output: Path) -> Path:
    return output.parent / ".nmcompile" / output.stem


def build(model: Path, output: Path, options: dict | None = None, *, work_dir: Path | None = None,
          force: bool = False, ctx: RunContext | None = None) -> BuildResult:
    """Run the pipeline for ``model``; the pack artifact becomes ``output``.

    ``options``: as ``resolve_options`` takes them (missing stages: defaults).
    """
    model, output = Path(model), Path(output)
    options = resolve_options(options)
    ctx = ctx or RunContext()
    work_dir = Path(work_dir) if work_dir else default_work_dir(output)
    try:
        work_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{work_dir}: cannot create the work folder ({exc.strerror})") from None
    ctx.work_dir = work_dir
    ctx.force = force
    model_key = sha256_file(model)
    keys: dict[str, str] = {}
    paths: dict[str, Path] = {}
    stats: dict[str, dict] = {}
    loaded: dict[str, StageData] = {}  # reused artifacts, read once, kept while a later stage needs them
    records: list[StageRecord] = []
    digests: dict[str, str] = {}  # stage -> sha256 of its artifact file (what downstream records)
    warnings: list[str] = []
    for n, name in enumerate(PIPELINE):
        st, opts = stage(name), options[name]
        from_model = st.inputs == ("model",)
        input_keys = [model_key] if from_model else [keys[i] for i in st.inputs]
        key = cache_key(name, opts, input_keys)
        path = work_dir / f"{model.stem}.{name}.{key[:16]}.h5"
        t0 = time.perf_counter()
        if from_model:
            hashes = {model.name: model_key}
        else:
            for i in st.inputs:
                if i not in digests:
                    digests[i] = sha256_file(paths[i])
            hashes = {paths[i].name: digests[i] for i in st.inputs}
        cached = None if force or not path.is_file() else _trusted_artifact(path, name, opts, hashes)
        reused = cached is not None
        if ctx.progress:
            ctx.progress.begin(name, reused)
        if not reused:
            if from_model:
                inputs = {"model": model}
            else:
                inputs = {i: loaded[i] if i in loaded else load_stage(paths[i], i) for i in st.inputs}
            # statistics, never timings: the .nmpack must not depend on the run
            ctx.metadata = {"source_sha256": model_key,
                            "options": {r.name: options[r.name].as_dict() for r in records},
                            "stages": {r.name: stats[r.name] for r in records}}
            with naming(model):  # every error names the model it is about
                data = st.run(inputs, opts, ctx)
            write_stage(path, name, data, opts, hashes)
            stats[name] = st.stats(data)
        else:
            stats[name] = st.stats(cached)
            loaded[name] = cached
        later = {i for s in PIPELINE[n + 1:] for i in stage(s).inputs}
        loaded = {k: v for k, v in loaded.items() if k in later}
        dt = time.perf_counter() - t0
        if ctx.progress:
            ctx.progress.end(name, dt, reused)
        keys[name], paths[name] = key, path
        records.append(StageRecord(name, key, path, reused, dt))
        if st.warnings:
            warnings.extend(f"{model}: {w}" for w in st.warnings(stats[name]))
    publish(paths[PIPELINE[-1]], output)
    result = BuildResult(output=output, stages=records, dependencies=[model], patch_reuse=dict(ctx.patch_reuse),
                         warnings=warnings)
    for w in warnings:
        log.warning("warning: %s", w)
    # Timings live beside the artifacts, not in them (byte-identical outputs).
    report = dict(result.report(), output_sha256=sha256_file(output))
    atomic_write(work_dir / "build-report.json",
                 lambda tmp: tmp.write_text(json.dumps(report, indent=1, sort_keys=True)), durable=False)
    return result


def _trusted_artifact(path: Path, name: str, opts, hashes: dict) -> StageData | None:
    """The cached artifact of stage ``name`` when it is provably the one this
    build would write (one read), else None, said in one log line.

    Proof: it validates, its content matches its own ``content_sha256``, and
    it records this build's options and input hashes. File names are not
    compared (a model copied under another name is the same input).
    """
    try:
        art = read_artifact(path, schema=stage(name).schema)
    except ArtifactError as exc:
        why = exc.problem
    except OSError as exc:
        why = f"unreadable ({exc.strerror or exc})"
    else:
        if art.content_sha256 is None:
            why = "it has no content hash (written by an older nmcompile)"
        elif json.loads(options_json(opts)) != art.params:
            why = "it was made with other options"
        elif sorted(art.inputs.values()) != sorted(hashes.values()):
            why = "it was made from other inputs"
        else:
            return StageData(art.groups, art.attrs, art.params)
    log.info("%s: cached %s artifact not used (%s); recomputing", path, name, why)
    return None


def publish(artifact: Path, output: Path) -> None:
    """Copy the final artifact to the output path atomically."""
    try:
        atomic_write(output, lambda tmp: shutil.copyfile(artifact, tmp))
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EIO):
            raise  # an I/O error (74), not a path we cannot create
        raise OutputError(f"{output}: cannot create output ({exc.strerror})") from None


def write_depfile(path: Path, output: Path, deps: list[Path]) -> None:
    """gcc-style depfile: ``output: dep dep ...`` (spaces escaped)."""
    esc = lambda p: str(p).replace(" ", "\\ ")  # noqa: E731
    text = f"{esc(output)}: " + " ".join(esc(d) for d in deps) + "\n"
    atomic_write(Path(path), lambda tmp: tmp.write_text(text), durable=False)
