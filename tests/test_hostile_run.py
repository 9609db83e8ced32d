"""How a run ends when the farm around it misbehaves (issue 13, classes 5, 7, 8, 9, 10).

A full disk, an output nobody can create, a killed driver, options whose
work would explode, malformed camera paths and command-line misuse: each
ends with one stderr line naming the file, its documented exit code, no
traceback, no temporary file and no output left behind, inputs unchanged and
no orphaned worker.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import SAMPLE_MODELS

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
MODEL = SAMPLE_MODELS / "filleted_part.step"


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def run(cmd, *args, timeout=300, **kw):
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, **kw)


def one_line_error(res, code: int, *needles: str) -> str:
    """Exit ``code``, one stderr line (logs before it allowed) that is the error, no traceback."""
    assert res.returncode == code, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert ": error: " in last, last
    for n in needles:
        assert n in last, (n, last)
    return last


def leftovers(folder: Path) -> list[Path]:
    return [p for p in Path(folder).rglob("*") if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def built(compiled):
    out = compiled(MODEL.name)
    return out, out.parent / ".nmcompile" / out.stem


def warm_copy(built, to: Path, drop=()) -> tuple[Path, Path]:
    """A copy of the session's build folder without the artifacts of the stages in ``drop``."""
    out, work = built
    dst = to / ".nmcompile" / out.stem
    shutil.copytree(work, dst)
    for p in dst.glob("*.h5"):
        if p.name.split(".")[-3] in drop:
            p.unlink()
    return to / out.name, dst


def test_a_full_disk_is_one_line_exit_74_and_leaves_nothing(built, tmp_path):
    """RLIMIT_FSIZE makes every write past 100 (16) KiB fail (EFBIG) as ENOSPC would,
    without a real full file system. HDF5 writing to disk printed tracebacks
    from its destructors and then crashed (SIGSEGV); it now builds in memory.
    The compile fails at its first big write (the read's result, handed back
    through the temporary folder); a stage on an artifact at its HDF5 output."""
    model = tmp_path / MODEL.name
    shutil.copy(MODEL, model)
    before = sha(model)

    def limit(kib=100):
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))

    res = run(NMCOMPILE, model, "-o", tmp_path / "m.nmpack", "-q", preexec_fn=limit)
    one_line_error(res, 74, "no room in the temporary folder")
    assert len(res.stderr.strip().splitlines()) == 1
    _, work = built
    (read_art,) = work.glob("*.read.*.h5")
    out = tmp_path / "polyline.h5"
    res = run(NMCOMPILE, "stage", "polyline", read_art, "-o", out, "-q", preexec_fn=lambda: limit(16))
    line = one_line_error(res, 74, f"{out}: File too large")
    assert ".tmp" not in line  # the target is named, not our temporary file
    assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "m.nmpack").exists() and not out.exists() and not leftovers(tmp_path)
    assert sha(model) == before


def test_an_output_that_cannot_be_created_fails_before_any_work(tmp_path):
    for out, why in (("/proc/m.nmpack", "cannot create output in /proc"),
                     (f"{MODEL}/m.nmpack", "is a file, not a folder"),
                     (tmp_path / "no" / "m.nmpack", "does not exist")):
        t = time.perf_counter()
        res = run(NMCOMPILE, MODEL, "-o", out)
        one_line_error(res, 73, why)
        assert len(res.stderr.strip().splitlines()) == 1, res.stderr  # no stage ran
        assert time.perf_counter() - t < 30


def test_killing_the_driver_leaves_no_worker(tmp_path):
    """SIGKILL of a -j 2 compile of the car body once it has had two child processes (the read's
    supervised child, then a fork of a per-patch stage): none of them outlives the driver."""
    out = tmp_path / "car_body.nmpack"
    proc = subprocess.Popen(NMCOMPILE + [str(SAMPLE_MODELS / "car_body.step"), "-o", str(out), "-j", "2", "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    children: set[int] = set()
    deadline = time.time() + 180
    try:
        while time.time() < deadline and len(children) < 2 and proc.poll() is None:
            children |= _children(proc.pid)
            time.sleep(0.05)
        assert len(children) >= 2, "the -j 2 compile started no second process"
        children |= _children(proc.pid)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    # 30 s: on a loaded machine a process may take a while to be scheduled and die
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(c) for c in children):
        time.sleep(0.1)
    alive = [c for c in children if _alive(c)]
    for c in alive:
        os.kill(c, signal.SIGKILL)
    assert not alive, f"{len(alive)} of {len(children)} worker processes outlived the driver by 30 s"


def _children(pid: int) -> set[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return set()
    return {int(x) for x in text.split()}


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_a_resolution_whose_texels_would_explode_is_refused(built, tmp_path):
    out, work = warm_copy(built, tmp_path, drop=("stretch", "texfit", "atlas", "pack"))
    res = run(NMCOMPILE, MODEL, "-o", out, "--resolution", "0.001")
    one_line_error(res, 64, str(MODEL), "stretch.max_total_texels", "texels")
    assert not out.exists() and not leftovers(tmp_path)


@pytest.mark.parametrize("args, code, needle", [
    (["-o"], 64, "'-o' requires an argument"),
    (["-o", "x.nmpack", "--bogus"], 64, "No such option '--bogus'"),
    (["-o", "x.nmpack", "--scheduler", "notaurl"], 64, "--scheduler notaurl: cannot connect"),
    (["-o", "x.nmpack", "--set", "stretch.resolution=-1"], 64, "stretch"),
    (["-o", "x.nmpack", "--set", "texfit.min_samples=100000"], 64, "texfit: min_samples must be <= 4097"),
    (["-o", "x.nmpack", "--chord-tol", "1e-9x", "-q"], 64, "polyline: chord_tol 1e-9x"),
    (["-o", "x.nmpack", "-M", "x.nmpack"], 73, "is also the output x.nmpack"),
])
def test_command_line_misuse_is_one_line(tmp_path, args, code, needle):
    res = run(NMCOMPILE, MODEL, *args, cwd=tmp_path, timeout=120)
    one_line_error(res, code, needle)
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not (tmp_path / "x.nmpack").exists() and not leftovers(tmp_path)  # a work folder may hold the read


def test_preview_refuses_explosive_options_and_bad_paths(built, tmp_path):
    pack, _ = built
    res = run(NMPREVIEW, pack, "-o", tmp_path / "f.png", "--pixel-error", "1e-9")
    one_line_error(res, 64, "--pixel-error")
    frames = tmp_path / "frames"
    frames.mkdir()
    cases = {
        "big": ({"frames": 1_000_000, "relative": True, "keyframes": [{"eye": [3, 0, 1]}, {"eye": [0, 3, 1]}]},
                "more than the 100,000"),
        "nan": ({"frames": 3, "relative": True, "keyframes": [{"eye": [3, 0, 1]}, {"eye": [3, 0, 1], "fov": None}]},
                "keyframe 1"),
        "through": ({"frames": 3, "relative": True, "keyframes": [{"eye": [3, 0, 0]}, {"eye": [-3, 0, 0]}]},
                    "frame 1: the eye and the target are the same point"),
        "up": ({"frames": 2, "relative": True, "keyframes": [{"eye": [0, 0, 3]}]}, "up vector is parallel"),
    }
    for name, (doc, needle) in cases.items():
        (tmp_path / f"{name}.json").write_text(json.dumps(doc))
    (tmp_path / "nan.json").write_text((tmp_path / "nan.json").read_text().replace("null", "NaN"))
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    cases["deep"] = (None, "nested too deeply")
    for name, (_, needle) in cases.items():
        res = run(NMPREVIEW, pack, "--path", tmp_path / f"{name}.json", "-o", frames / "%04d.png", "--size", "64x48")
        one_line_error(res, 65, f"{name}.json", needle)
    assert not list(frames.iterdir())


def test_topology_warnings_in_the_log_and_the_report(compiled, tmp_path):
    soup = compiled("surface_soup.iges")
    report = json.loads((soup.parent / ".nmcompile" / soup.stem / "build-report.json").read_text())
    assert any("free seam edges" in w and "shells are open" in w for w in report["warnings"]), report["warnings"]
    closed = compiled(MODEL.name)
    report = json.loads((closed.parent / ".nmcompile" / closed.stem / "build-report.json").read_text())
    assert report["warnings"] == []
    # check takes thresholds for the same statistics; a NaN threshold is refused, not ignored
    limits = ["--max-free-edges", "0", "--max-nonmanifold-edges", "0", "--max-flipped-patches", "0",
              "--max-ambiguous-patches", "0"]
    res = run(NMCOMPILE, "check", closed, *limits)
    assert res.returncode == 0, res.stderr
    res = run(NMCOMPILE, "check", soup, *limits)
    assert res.returncode == 65 and "free seam edges > --max-free-edges 0" in res.stderr, res.stderr
    assert all(line.startswith(f"{soup}: ") for line in res.stderr.strip().splitlines())
    one_line_error(run(NMCOMPILE, "check", closed, "--max-sae", "nan"), 64, "--max-sae")
