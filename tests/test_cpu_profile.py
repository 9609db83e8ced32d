"""The same arithmetic on every x86-64 machine (nmcompile.cpu_profile).

The property: in a process that imported nmcompile first, numpy's float64
transcendental functions give the C library's bits (what numpy computes on
every AVX2 machine), so an AVX-512 machine writes the bytes an AVX2 machine
writes. Where this machine has AVX-512, the same check with the profile
opted out must find differences (numpy's SVML): that shows the check sees
what it is about.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = r"""
import json, math, sys
import nmcompile  # first, as the CLI does
import numpy as np
rng = np.random.default_rng(7)
x = rng.uniform(-3.0, 3.0, 40000)
y = rng.uniform(-3.0, 3.0, 40000)
u = rng.uniform(-1.0, 1.0, 40000)
cases = {"tan": (np.tan, math.tan, (x,)), "arctan": (np.arctan, math.atan, (x,)),
         "arctan2": (np.arctan2, math.atan2, (y, x)), "arccos": (np.arccos, math.acos, (u,)),
         "arcsin": (np.arcsin, math.asin, (u,)), "exp": (np.exp, math.exp, (x,)),
         "log": (np.log, math.log, (np.abs(x) + 1e-3,)), "power": (np.power, math.pow, (np.abs(x), y))}
out = {}
for name, (f, g, args) in cases.items():
    ref = np.array([g(*a) for a in zip(*(a.tolist() for a in args))])
    out[name] = int((f(*args).view(np.uint64) != ref.view(np.uint64)).sum())
from nmcompile.cpu_profile import signature
print(json.dumps({"differ": out, "signature": signature()}))
"""


def _probe(env_changes: dict) -> dict:
    env = dict(os.environ)
    for k in ("NPY_DISABLE_CPU_FEATURES", "OPENBLAS_CORETYPE"):
        env.pop(k, None)  # as a fresh shell has them: nmcompile sets them
    env.update(env_changes)
    p = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1])


def _has_avx512() -> bool:
    try:
        return "avx512f" in open("/proc/cpuinfo").read()
    except OSError:
        return False


@pytest.mark.skipif(os.uname().machine not in ("x86_64", "AMD64"), reason="x86-64 only: the profile is x86's")
def test_numpy_computes_the_c_librarys_bits():
    got = _probe({})
    assert got["differ"] == {k: 0 for k in got["differ"]}, got
    assert "X86_V4" not in got["signature"] and "AVX512" not in got["signature"], got
    # opted out, numpy takes its own paths: on an AVX-512 machine those are other bits
    native = _probe({"NPY_DISABLE_CPU_FEATURES": ""})
    if _has_avx512():
        assert "X86_V4" in native["signature"], native
        assert sum(native["differ"].values()) > 1000, native
    assert native["signature"] != got["signature"] or not _has_avx512()


def test_this_test_process_has_the_profile():
    """The tests compare in-process results with the CLI's: both must compute alike."""
    from nmcompile.cpu_profile import late, signature

    assert not late()
    assert "X86_V4" not in signature()


def test_a_worker_that_computes_otherwise_is_refused():
    """A dask worker whose numpy dispatches differently would write other bytes: it is refused,
    with the driver's and its own arithmetic named and exit code 64."""
    from nmcompile.errors import EX_USAGE, UsageError
    from nmcompile.patchwork import _in_worker

    ran = []
    not_our_pid = 2 ** 22 + 12345  # neither this process nor its parent: no watchdog
    with pytest.raises(UsageError) as err:
        _in_worker(not_our_pid, "numpy X86_V3 X86_V4; blas native", "stretch", lambda *a: ran.append(a),
                   {}, {}, None)
    assert not ran
    msg = str(err.value)
    assert err.value.exit_code == EX_USAGE
    assert msg.startswith("stretch: a worker on ") and "numpy X86_V3 X86_V4; blas native" in msg
    assert "NPY_DISABLE_CPU_FEATURES" in msg and "\n" not in msg
    from nmcompile.cpu_profile import signature

    assert _in_worker(not_our_pid, signature(), "stretch", lambda *a: "ok", {}, {}, None) == "ok"


def test_a_dask_worker_with_another_blas_core_stops_the_build(tmp_path):
    """End to end: a LocalCluster whose workers run another OpenBLAS core: exit 64, one line, no output."""
    from conftest import model_path
    from distributed import LocalCluster

    out = tmp_path / "x.nmpack"
    # two workers: with one, joblib's dask backend sees one core and runs the tasks in the driver
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      env={"OPENBLAS_CORETYPE": "Prescott"}) as cluster:
        p = subprocess.run([sys.executable, "-m", "nmcompile.cli.main", str(model_path("filleted_part.step")),
                            "-o", str(out), "--scheduler", cluster.scheduler_address, "-q"],
                           capture_output=True, text=True, timeout=600)
    assert p.returncode == 64, (p.returncode, p.stderr[-2000:])
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "computes with" in lines[0] and "blas Prescott" in lines[0], p.stderr
    assert not out.exists()
