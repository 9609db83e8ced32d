"""The same arithmetic on every x86-64 machine: numpy and OpenBLAS held to their AVX2 + FMA code.

Why: numpy picks code paths by CPU at run time. On an AVX-512 machine
(x86-64-v4) its float64 ``tan``, ``arctan``, ``arctan2``, ``arccos``,
``arcsin``, ``exp``, ``log`` and ``power`` are Intel's SVML, not the C
library's. Measured on 200,000 arguments on an AMD EPYC (Zen 4), numpy 2.4:
1,031 / 325 / 15,567 / 18,661 / 9,282 / 549 / 10,548 results differ (tan,
arctan, arctan2, arccos, exp, log, power). OpenBLAS picks its kernels by CPU
too: the SkylakeX kernels give other bits in ``@`` and ``solve`` than the
Haswell ones (which Zen uses). A build farm, or a dask cluster, that mixes
AVX2 and AVX-512 machines would then write different bytes for the same
model, and a dask worker different bytes from the driver.

``apply()`` (run by the package's ``__init__``, before anything imports
numpy) sets, unless the environment already has them:

- ``NPY_DISABLE_CPU_FEATURES`` to numpy's x86-64-v4 targets, so an AVX-512
  machine takes the x86-64-v3 (AVX2) paths that every AVX2 machine takes.
  There numpy's transcendental functions are the C library's (measured: 0
  of the 200,000 differ), and glibc picks its FMA variants on both kinds of
  machine.
- ``OPENBLAS_CORETYPE=Haswell`` where the CPU has AVX2 and FMA (elsewhere
  that kernel would not run).

Child processes (the read child, loky workers, a ``LocalCluster``) inherit
the environment. A value set beforehand wins, and an empty one opts out:
``NPY_DISABLE_CPU_FEATURES= nmcompile ...`` runs numpy's fastest paths, with
bytes that are then this kind of machine's own. When numpy was imported
before nmcompile, nothing is set (the children must compute as this process
does), and ``late()`` says so.

``signature()`` names the arithmetic in force: numpy's active dispatch
targets and the OpenBLAS core asked for. ``patchwork`` compares the driver's
with every worker's and refuses a worker that computes differently
(``check_worker``).

Left alone: machines without AVX2 (before 2013) take numpy's baseline paths.
The numba kernels need nothing: they are compiled without fast-math, so
LLVM neither contracts nor reorders floating point, and their
transcendental functions are the C library's on every machine.

Contributor notes: with the profile, the car body compiled in 11.51 s,
against 11.21 s with numpy's AVX-512 paths (best of 4, alternating; the
machine's noise is larger than that difference).
"""

from __future__ import annotations

import os
import sys

__all__ = ["apply", "late", "signature", "check_worker", "NUMPY_V4_TARGETS", "BLAS_CORE"]

# numpy's (2.x, pyproject) dispatch targets above x86-64-v3; names it does not know are ignored
NUMPY_V4_TARGETS = "X86_V4 AVX512_ICL AVX512_SPR"
BLAS_CORE = "Haswell"

_applied: dict = {}


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def apply() -> None:
    """Set the environment of the portable arithmetic, once, if numpy is not imported yet."""
    if _applied:
        return
    # numpy already imported: it dispatched as it found the environment, and so must the children
    _applied["late"] = "numpy" in sys.modules and "NPY_DISABLE_CPU_FEATURES" not in os.environ
    if "numpy" in sys.modules:
        return
    if os.uname().machine.lower() not in ("x86_64", "amd64"):
        return  # numpy's dispatch on other CPUs is left as it is
    os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_V4_TARGETS)
    if {"avx2", "fma"} <= _cpu_flags():
        os.environ.setdefault("OPENBLAS_CORETYPE", BLAS_CORE)


def late() -> bool:
    """Whether numpy was imported before nmcompile, so that ``apply`` could set nothing."""
    return bool(_applied.get("late"))


def signature() -> str:
    """The arithmetic this process computes with, e.g. ``numpy X86_V3; blas Haswell``."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    active = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    blas = os.environ.get("OPENBLAS_CORETYPE") or "native"
    return f"numpy {' '.join(active) or 'baseline'}; blas {blas}"


def check_worker(stage: str, driver_signature: str) -> None:
    """Raise a ``UsageError`` (exit 64) unless this worker computes as the driver does: the same
    bytes whatever ran where."""
    mine = signature()
    if mine != driver_signature:
        import socket

        from .errors import UsageError

        raise UsageError(
            f"{stage}: a worker on {socket.gethostname()} computes with {mine}, the driver with "
            f"{driver_signature}, so their bytes would differ; start the workers with the driver's "
            f"NPY_DISABLE_CPU_FEATURES and OPENBLAS_CORETYPE (nmcompile's defaults: "
            f"NPY_DISABLE_CPU_FEATURES='{NUMPY_V4_TARGETS}' OPENBLAS_CORETYPE={BLAS_CORE}), "
            f"or import nmcompile before numpy in the worker")
