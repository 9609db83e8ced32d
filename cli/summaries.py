"""Per-schema summaries for `nmcompile info` (counts a user asks for)."""

from __future__ import annotations

import importlib


def summarize(art) -> dict:
    import os

    out = {"bytes": os.path.getsize(art.path), "stored_bytes": stored_bytes(art.path)}
    out.update(_stage_summary(art))
    if art.schema == "nmcompile.pack":
        out["stage_seconds"] = _build_times(art.path)
    return out


def stored_bytes(path) -> dict:
    """Bytes per component: each dataset's stored (compressed) bytes, their sums per group,
    and ``metadata``, the rest of the file (HDF5 headers, attributes, indices)."""
    import os

    from nmcompile.artifact import stored_bytes as per_dataset

    datasets = per_dataset(path)
    groups: dict[str, int] = {}
    for label, n in datasets.items():
        g = label.rpartition("/")[0]
        groups[g] = groups.get(g, 0) + n
    total = sum(datasets.values())
    return {"datasets": datasets, "groups": dict(sorted(groups.items())), "total": total,
            "metadata": os.path.getsize(path) - total}


def _build_times(path) -> dict | None:
    """Per-stage times of the compile that made this file, from its work folder.

    Times are kept out of the .nmpack (it must be byte-identical run to run);
    the driver writes them to build-report.json, tagged with the output's
    sha256, so a stale report is never shown.
    """
    import json
    from pathlib import Path

    from nmcompile.artifact import sha256_file

    p = Path(path)
    report = p.parent / ".nmcompile" / p.stem / "build-report.json"
    if not report.is_file():
        return None
    try:
        data = json.loads(report.read_text())
    except (OSError, ValueError):
        return None
    if data.get("output_sha256") != sha256_file(p):
        return None
    return {k: v["seconds"] for k, v in data.get("stages", {}).items()}


def _stage_summary(art) -> dict:
    """The stage's statistics (``Stage.stats``, what the compile report shows),
    plus the artifact counts its module's ``summary`` adds where it has one."""
    from nmcompile.stage import PIPELINE, StageData, stage

    name = art.schema.split(".", 1)[-1]
    if name not in PIPELINE:
        return {}
    st = stage(name)
    data = StageData(art.groups, art.attrs, art.params)
    out = dict(st.stats(data))
    counts = getattr(importlib.import_module(f"nmcompile.{name}"), "summary", None)
    if counts:
        out.update(counts(art.groups, art.attrs))
    return out
