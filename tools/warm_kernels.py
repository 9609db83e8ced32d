"""Compile the numba kernels into numba's on-disk cache: the previewer's and the compiler's.

    .venv/bin/python tools/warm_kernels.py

``make setup`` runs it once per change of a kernels file: compiling the
tessellation kernels takes about two minutes on one core and the compiler's
(``pipeline/*_kernels.py``) about 40 s, which would otherwise fall on the
first ``nmpreview`` frame and the first compile (and on every test worker at
once). Later processes load the compiled code from the cache in well under a
second. The patch tessellated here is a made-up one: a rational bicubic dome
trimmed by a square, tessellated through both entry points with the argument
types the previewer passes (float64 / int64, C-contiguous), so that no later
call needs a new specialization, and its normal-map lookup constants made
(the CSR kernels for scattered points, ``shading_data``). The compiler's kernels are warmed by
compiling the sample filleted part, which calls each with the types every
compile passes (the read stage's in its own child process, as always).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import nmcompile  # noqa: F401  (before numpy: the arithmetic of nmcompile.cpu_profile)
import numpy as np

from nmcompile.build import build
from nmcompile.nurbs import Surface, surface_points
from nmcompile.preview.shading_data import edge_midpoints, vertex_normal_deviation
from nmcompile.preview.tessellate import tessellate, tessellate_many
from nmcompile.stage import RunContext

ROOT = Path(__file__).resolve().parent.parent


def _dome() -> tuple[Surface, Surface]:
    t = np.linspace(0.0, 1.0, 4)
    U, V = np.meshgrid(t, t, indexing="ij")
    W = 1.0 + 0.2 * np.sin(np.pi * U) * np.sin(np.pi * V)
    Z = 3.0 * (U - U**2 + V - V**2)
    knots = [0, 0, 0, 0, 1, 1, 1, 1]
    geo = Surface(3, 3, knots, knots, np.stack([10 * U * W, 10 * V * W, Z * W, W], axis=-1))
    tex = Surface(1, 1, [0, 0, 1, 1], [0, 0, 1, 1],
                  np.stack([np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([[0.0, 1.0], [0.0, 1.0]]),
                            np.zeros((2, 2)), np.ones((2, 2))], axis=-1))
    return geo, tex


def main() -> None:
    t = time.perf_counter()
    geo, tex = _dome()
    s = np.linspace(0.1, 0.9, 9)[:-1]
    uv = np.concatenate([np.column_stack([s, 0.1 + 0 * s]), np.column_stack([0.9 + 0 * s, s]),
                         np.column_stack([1.0 - s, 0.9 + 0 * s]), np.column_stack([0.1 + 0 * s, 1.0 - s])])
    xyz = np.ascontiguousarray(surface_points(geo, uv[:, 0], uv[:, 1]))
    ids = np.arange(len(uv), dtype=np.int64)
    off = np.array([0, len(uv)], dtype=np.int64)
    m = tessellate(geo, tex, uv, off, xyz, ids, 0.01)
    many = tessellate_many([geo, geo], [tex, tex], uv, off, np.array([[0, 1], [0, 1]]), xyz, ids, np.array([0.05, 0.01]))
    assert len(m.triangles) and all(len(x.triangles) for x in many)
    edge_midpoints(geo, tex, m)  # the normal-map lookup's constants: scattered derivatives and normals
    vertex_normal_deviation(geo, m)
    print(f"tessellation kernels compiled or loaded in {time.perf_counter() - t:.1f} s")
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        build(ROOT / "sample_models" / "filleted_part.step", Path(tmp) / "warm.nmpack", {}, work_dir=Path(tmp) / "w",
              ctx=RunContext(jobs=1))
    print(f"compiler kernels compiled or loaded in {time.perf_counter() - t:.1f} s")


if __name__ == "__main__":
    main()
