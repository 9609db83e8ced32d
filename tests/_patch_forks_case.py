"""One case of ``test_patch_forks`` in a fresh interpreter: ``python _patch_forks_case.py CASE WORK``.

The per-patch stages fork only where the driver has a single thread (a pytest process has
loky's and dask's by then), so each case runs here: the stretch, texfit and atlas stages on a
compiled model's artifacts (the folder WORK), in process (jobs 1) and in 2 and 3 processes,
and prints one JSON line: the sha256 of each stage's groups per jobs, and the ``nmcompile`` log.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import nmcompile  # noqa: F401  first: it sets the arithmetic before numpy is imported (cpu_profile)

from _forked_case import digest, kept_log


def main(case: str, work: str) -> dict:
    from nmcompile import patchwork, stretch
    from nmcompile.build import load_stage, resolve_options, run_stage
    from nmcompile.stage import RunContext, stage

    log = kept_log("nmcompile")
    patchwork.CHUNK = 8  # the filleted part's 61 patches in 8 chunks: every process gets some
    driver, real = os.getpid(), stretch._stretch_chunk
    if case == "dead":
        def chunk(patches, extra, opts):
            if os.getpid() != driver:
                os._exit(3)  # a fork that dies with the chunks it took
            return real(patches, extra, opts)

        stretch._stretch_chunk = chunk
    if case == "raise":
        def chunk(patches, extra, opts):
            if os.getpid() == driver and chunk.calls == 1:
                raise RuntimeError("the driver's second chunk")
            chunk.calls += int(os.getpid() == driver)
            return real(patches, extra, opts)

        chunk.calls = 0
        stretch._stretch_chunk = chunk
        st = stage("stretch")
        inputs = {i: load_stage(next(Path(work).glob(f"*.{i}.*.h5")), i) for i in st.inputs}
        try:
            run_stage("stretch", inputs, resolve_options({})["stretch"], RunContext(jobs=3))
            raised = False
        except RuntimeError:
            raised = True
        try:
            left = os.waitpid(-1, os.WNOHANG)  # a fork still running, or not reaped
        except ChildProcessError:
            left = None
        return {"raised": raised, "children_left": left, "log": log}
    if case == "cache":
        import tempfile

        st = stage("stretch")
        inputs = {i: load_stage(next(Path(work).glob(f"*.{i}.*.h5")), i) for i in st.inputs}
        opts = resolve_options({})["stretch"]
        folder = Path(tempfile.mkdtemp())
        runs = []
        for j in (2, 1):  # the forks write their chunks' entries; one process then reads them all
            ctx = RunContext(jobs=j)
            ctx.work_dir = folder
            runs.append((digest(run_stage("stretch", inputs, opts, ctx).groups), ctx.patch_reuse["stretch"]))
        entries = len(list((folder / "patch-cache" / "stretch").glob("*.entry")))
        return {"runs": runs, "entries": entries, "log": log}
    if case == "shares":  # a pipe too small for the tickets: each process its fixed share
        patchwork._tickets = lambda chunks: None
    out: dict = {}
    opts = resolve_options({})
    for name in ("stretch", "texfit", "atlas"):
        st = stage(name)
        inputs = {i: load_stage(next(Path(work).glob(f"*.{i}.*.h5")), i) for i in st.inputs}
        out[name] = [digest(run_stage(name, inputs, opts[name], RunContext(jobs=j)).groups) for j in (1, 2, 3)]
    out["log"] = log
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
