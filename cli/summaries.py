"""Per-schema summaries for `nmcompile info` (counts a user asks for)."""

from __future__ import annotations


def summarize(art) -> dict:
    name = art.schema.split(".", 1)[-1]
    try:
        mod = __import__(f"nmcompile.{name}", fromlist=["summary"])
    except ModuleNotFoundError:
        return {}
    fn = getattr(mod, "summary", None)
    return fn(art.groups, art.attrs) if fn else {}
