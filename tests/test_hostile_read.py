"""The read stage on hostile models (issue 13, classes 3, 4 and 5).

Seeded, deterministic mutations of the sample models -- truncations, a
dangling or self reference, a wrong entity type, B-splines of degree 0 or
40, decreasing or too few knots, zero and negative weights, NaN / 1.E999 /
1e308 coordinates -- each end one of two ways: refused with exit 65 and one
stderr line naming the file and the entity, or read with every lost face
listed as skipped (with its entity id and reason) and refused under
--strict. OCCT runs in a supervised child (``read_guard``): a crash, a hang
or a runaway is one line and exit 65, and the child never outlives its
parent. The fast tests check the text scan and the face accounting in
process and the CLI contract on the smallest models; ``-m slow`` runs the
CLI on every mutant.
"""

from __future__ import annotations

import hashlib
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import SAMPLE_MODELS

_SCRIPT = Path(sys.executable).with_name("nmcompile")
NMCOMPILE = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "nmcompile.cli.main"]
HOOK = "NMCOMPILE_READ_GUARD_TEST_CRASH"  # read_guard's test hook


def _text(name: str) -> str:
    return (SAMPLE_MODELS / name).read_text()


def _entity(text: str, n: int, old: str, new: str) -> str:
    """``text`` with ``old`` replaced by ``new`` inside STEP instance #n."""
    m = re.search(rf"^#{n} = ", text, re.M)
    end = text.index(";\n", m.start()) + 1
    assert old in text[m.start():end], (n, old)
    return text[:m.start()] + text[m.start():end].replace(old, new, 1) + text[end:]


def _iges(text: str, old: str, new: str) -> str:
    """``text`` with ``old`` replaced by ``new`` in one parameter line, keeping its 80 columns."""
    i = text.index(old)
    s, e = text.rindex("\n", 0, i) + 1, text.index("\n", i)
    data = text[s:s + 64].replace(old, new, 1)
    assert len(data.rstrip()) <= 64
    return text[:s] + data.rstrip().ljust(64) + text[s + 64:e] + text[e:]


WR, FP, SS = "wheel_rim.step", "filleted_part.step", "surface_soup.iges"
# name: (sample, mutation, expected) -- expected: "refuse" (exit 65) or the id of the listed face
MUTANTS = {
    "dangling_surface": (WR, lambda t: _entity(t, 17, "#95,.F.", "#99999,.F."), "#17 ADVANCED_FACE"),
    "dangling_bound": (WR, lambda t: _entity(t, 100, "(#101)", "(#99999)"), "#100 ADVANCED_FACE"),
    "wrong_type_surface": (WR, lambda t: _entity(t, 17, "#95,.F.", "#12,.F."), "#17 ADVANCED_FACE"),
    "wrong_type_bound": (WR, lambda t: _entity(t, 100, "(#101)", "(#97)"), "#100 ADVANCED_FACE"),
    "self_loop": (WR, lambda t: _entity(t, 19, "(#20)", "(#19)"), "#17 ADVANCED_FACE"),
    "self_bound": (WR, lambda t: _entity(t, 18, "#19,", "#18,"), "#17 ADVANCED_FACE"),
    "unknown_face_type": (WR, lambda t: _entity(t, 17, "ADVANCED_FACE", "ADVANCED_FACX"), "#17"),
    "curve_degree_0": (WR, lambda t: _entity(t, 1078, "('',3,", "('',0,"), "#1071 ADVANCED_FACE"),
    "curve_knots_decreasing": (WR, lambda t: _entity(t, 1078, "(0.,26.925824035673)", "(26.925824035673,0.)"),
                               "#1071 ADVANCED_FACE"),
    "surface_degree_0": (FP, lambda t: _entity(t, 400, "B_SPLINE_SURFACE(2,14,", "B_SPLINE_SURFACE(0,14,"), "#2746"),
    "surface_degree_40": (FP, lambda t: _entity(t, 400, "B_SPLINE_SURFACE(2,14,", "B_SPLINE_SURFACE(40,14,"),
                          "#2746"),
    "knots_decreasing": (FP, lambda t: _entity(t, 400, "(0.,6.500487765291)", "(6.500487765291,0.)"), "#2746"),
    "knots_too_few": (FP, lambda t: _entity(t, 400, "((3,3),", "((3,2),"), "#2746"),
    "weight_zero": (FP, lambda t: _entity(t, 400, "SURFACE((\n    (1.,", "SURFACE((\n    (0.,"), "#2746"),
    "weight_negative": (FP, lambda t: _entity(t, 400, "SURFACE((\n    (1.,", "SURFACE((\n    (-1.,"), "#2746"),
    "coordinate_nan": (WR, lambda t: _entity(t, 1080, "(204.33333333333,", "(NaN,"), "refuse"),
    "coordinate_1e999": (WR, lambda t: _entity(t, 1080, "(204.33333333333,", "(1.E999,"), "refuse"),
    "coordinate_1e308": (WR, lambda t: _entity(t, 1080, "(204.33333333333,", "(1.E308,"), "refuse"),
    "iges_dangling_surface": (SS, lambda t: _iges(t, "144,3,1,3,5,", "144,9999,1,3,5,"), "DE 1 (type 144)"),
    "iges_dangling_boundary": (SS, lambda t: _iges(t, "144,3,1,3,5,", "144,3,1,3,9999,"), "DE 1 (type 144)"),
    "iges_wrong_type": (SS, lambda t: _iges(t, "144,3,1,3,5,", "144,5,1,3,5,"), "DE 1 (type 144)"),
    "iges_degree_0": (SS, lambda t: _iges(t, "128,69,2,3,2,", "128,69,2,0,2,"), "DE 1 (type 144)"),
    "iges_degree_40": (SS, lambda t: _iges(t, "128,69,2,3,2,", "128,69,2,40,2,"), "DE 1 (type 144)"),
    "iges_nan": (SS, lambda t: _iges(t, "128,69,2,3,2,1,0,1,0,0,0.,", "128,69,2,3,2,1,0,1,0,0,NaN,"), "refuse"),
    "iges_1d999": (SS, lambda t: _iges(t, "128,69,2,3,2,1,0,1,0,0,0.,", "128,69,2,3,2,1,0,1,0,0,1.D999,"),
                   "refuse"),
}
_RNG = random.Random(13)  # truncation points: seeded, the same every run
for _name in (WR, FP, "wheel_rim.iges", SS):
    for _k, _f in enumerate(sorted(_RNG.uniform(0.02, 0.98) for _ in range(3))):
        MUTANTS[f"truncated_{Path(_name).stem}_{Path(_name).suffix[1:]}_{_k}"] = (
            _name, lambda t, f=_f: t[:int(len(t) * f)], "refuse")
MUTANTS["truncated_wheel_rim_step_end"] = (WR, lambda t: t[:t.rindex("END-ISO")], "refuse")
MUTANTS["iges_terminate_miscounted"] = (SS, lambda t: t.replace("D    376P", "D    378P"), "refuse")


def mutant(name: str, folder: Path) -> Path:
    src, mutate, _ = MUTANTS[name]
    p = folder / f"{name}{Path(src).suffix}"
    p.write_text(mutate(_text(src)))
    return p


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def cli_read(model: Path, *extra, env=None, timeout=300):
    out = model.with_name("out.h5")
    before = sha(model)
    res = subprocess.run(NMCOMPILE + ["stage", "read", str(model), "-o", str(out), *extra], capture_output=True,
                         text=True, timeout=timeout, env=None if env is None else {**os.environ, **env})
    assert sha(model) == before, "the input changed"
    assert "Traceback" not in res.stderr and res.stdout == ""
    return res, out


def assert_refused(res, out: Path, *needles: str):
    assert res.returncode == 65, res.stderr
    lines = res.stderr.strip().splitlines()
    errors = [l for l in lines if l.startswith("nmcompile: error:")]
    assert len(errors) == 1 and errors == lines[-1:], res.stderr  # skipped-face warnings may come first
    assert str(out.parent / "") in errors[0] or out.parent.name in errors[0]
    for n in needles:
        assert n in errors[0], errors[0]
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(p.name for p in out.parent.iterdir()
                                                                  if p.suffix in (".step", ".iges")), \
        "output or temporary file left behind"


# --------------------------------------------------------------------------
# the text scan (in process: milliseconds each)


REFUSED = sorted(n for n, (_, _, e) in MUTANTS.items() if e == "refuse")


@pytest.mark.parametrize("name", REFUSED)
def test_scan_refuses_truncated_and_non_finite(name, tmp_path):
    from nmcompile.cad_assembly import detect_format
    from nmcompile.cad_scan import scan_file
    from nmcompile.errors import BadInputError

    p = mutant(name, tmp_path)
    with pytest.raises(BadInputError) as exc:
        scan_file(p, detect_format(p, "auto"))
    msg = str(exc.value)
    assert str(p) in msg and "\n" not in msg
    if "nan" in name or "1e" in name or "1d" in name:  # names the entity and the number
        assert re.search(r"(#1080 CARTESIAN_POINT: coordinate|DE 3 \(type 128\): number) \S+ is", msg), msg
    else:
        assert "truncated" in msg or "inconsistent" in msg, msg


def test_scan_accepts_every_sample_and_is_fast():
    from nmcompile.cad_assembly import detect_format
    from nmcompile.cad_scan import scan_file

    for p in sorted(SAMPLE_MODELS.glob("*.*")):
        if p.suffix in (".step", ".iges"):
            t = time.perf_counter()
            scan_file(p, detect_format(p, "auto"))
            assert time.perf_counter() - t < 2.0, p  # measured: 80-110 ms for 2.5-3.7 MB


def test_odd_numbers_are_found_only_where_they_are():
    from nmcompile.cad_scan import _odd_number

    assert _odd_number(b"#1=X((1.,0.12345678901234,-2.5E+03),#12345678901,.INF.,INFORMATION(1.E10))") is None
    for text, token in ((b"(1.,12345678901.5)", "12345678901.5"), (b"(1.,-5.E+10)", "-5.E+10"),
                        (b"(inf,0.)", "inf"), (b"(1.,NaN)", "NaN"), (b",1.0D99,", "1.0D99")):
        assert _odd_number(text)[1] == token


# --------------------------------------------------------------------------
# face accounting (in process, without the conversion)


FACE_CASES = sorted(n for n, (_, _, e) in MUTANTS.items() if e != "refuse")


@pytest.mark.parametrize("name", FACE_CASES)
def test_every_lost_face_is_accounted_for(name, tmp_path):
    from nmcompile.cad_assembly import detect_format, load_model

    p = mutant(name, tmp_path)
    leaves, _, _, faults = load_model(p, detect_format(p, "auto"))
    expected = MUTANTS[name][2]
    listed = faults.missing + faults.reasons
    assert any(r.startswith(expected) for r in listed), listed
    assert len(listed) <= 2, listed  # the broken face, and at most a neighbour sharing its broken edge


def test_sound_models_report_nothing(monkeypatch):
    """The tracing path itself (forced by a fake OCCT warning) finds every face of the samples."""
    import nmcompile.cad_assembly as ca
    import nmcompile.cad_faults as cf

    real = cf._check_messages

    def with_a_lost_face(check_list):
        fails, warnings = real(check_list)
        return fails, {**warnings, 10 ** 9: ["a Face from Shell not mapped to TopoDS"]}

    monkeypatch.setattr(cf, "_check_messages", with_a_lost_face)
    for name in (WR, "wheel_rim.iges", SS):
        p = SAMPLE_MODELS / name
        leaves, _, _, faults = ca.load_model(p, ca.detect_format(p, "auto"))
        assert faults.missing == [] and faults.reasons == []


# --------------------------------------------------------------------------
# the CLI contract


def test_cli_refuses_non_finite_and_truncated(tmp_path):
    for name, needle in (("coordinate_1e999", "#1080 CARTESIAN_POINT: coordinate 1.E999 is not finite"),
                         ("truncated_surface_soup_iges_1", "truncated")):
        folder = tmp_path / name
        folder.mkdir()
        p = mutant(name, folder)
        res, out = cli_read(p, timeout=120)
        assert_refused(res, out, p.name, needle)


def test_cli_lists_the_face_then_strict_refuses(tmp_path):
    import h5py

    p = mutant("iges_dangling_boundary", tmp_path)
    res, out = cli_read(p, timeout=300)
    assert res.returncode == 0, res.stderr
    assert re.search(r"face 0 \(instance .*\) skipped: DE 1 \(type 144\): built from broken entities", res.stderr)
    with h5py.File(out) as f:
        assert len(f["skipped/face_id"]) == 1 and len(f["patches/face_id"]) == 6
        assert "DE 1 (type 144)" in f["skipped/reason"][0].decode()
        floats = [d[()] for g in f.values() if isinstance(g, h5py.Group) for d in g.values()
                  if isinstance(d, h5py.Dataset) and d.dtype.kind == "f"]
        assert floats and all(np.isfinite(a).all() for a in floats)
    out.unlink()
    res, out = cli_read(p, "--strict", timeout=300)
    assert_refused(res, out, "cannot become a patch", "DE 1 (type 144)", "--strict")


def test_cli_says_when_occt_crashes(tmp_path):
    p = tmp_path / SS
    p.write_bytes((SAMPLE_MODELS / SS).read_bytes())
    res, out = cli_read(p, env={HOOK: "segv"}, timeout=120)
    assert_refused(res, out, f"{p}: OCCT crashed reading it (signal 11, SIGSEGV)")


# --------------------------------------------------------------------------
# the supervised child


def _stage_run(path, monkeypatch=None, hook=None, **ctx):
    from nmcompile.read import STAGE, ReadOptions
    from nmcompile.stage import RunContext

    if hook:
        monkeypatch.setenv(HOOK, hook)
    return STAGE.run({"model": path}, ReadOptions(), RunContext(**ctx))


def test_hang_is_stopped_by_the_time_limit(monkeypatch):
    from nmcompile.errors import BadInputError

    t = time.monotonic()
    with pytest.raises(BadInputError, match=r"surface_soup.iges: reading took longer than 1 s"):
        _stage_run(SAMPLE_MODELS / SS, monkeypatch, "hang", read_timeout_s=1)
    assert time.monotonic() - t < 20


def test_runaway_is_stopped_by_the_memory_limit(monkeypatch):
    from nmcompile.errors import BadInputError

    with pytest.raises(BadInputError, match=r"surface_soup.iges: reading needed more than 400 MB of memory"):
        _stage_run(SAMPLE_MODELS / SS, monkeypatch, "memory", read_memory_mb=400, read_timeout_s=60)


def test_child_errors_keep_their_class_and_message(tmp_path):
    from nmcompile.errors import BadInputError, MissingInputError
    from nmcompile.read import read

    bad = tmp_path / "empty.step"
    bad.write_text("ISO-10303-21;\nHEADER;\n")
    with pytest.raises(BadInputError) as inproc:
        read(bad)
    with pytest.raises(BadInputError) as guarded:
        _stage_run(bad)
    assert type(guarded.value) is type(inproc.value) and str(guarded.value) == str(inproc.value)
    with pytest.raises(MissingInputError, match="no such file"):
        _stage_run(tmp_path / "nope.step")


def test_guarded_read_equals_read_and_relays_the_log(tmp_path, caplog):
    import logging

    from nmcompile.read import read

    p = mutant("iges_dangling_boundary", tmp_path)
    with caplog.at_level(logging.WARNING, logger="nmcompile.read"):
        guarded = _stage_run(p)
    assert any("skipped: DE 1 (type 144)" in r.getMessage() and r.name == "nmcompile.read" for r in caplog.records)
    direct = read(p)
    assert guarded.skipped == direct.skipped and guarded.attrs == direct.attrs
    for g, datasets in direct.groups.items():
        for k, v in datasets.items():
            assert np.array_equal(np.asarray(guarded.groups[g][k]), np.asarray(v)), (g, k)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_child_dies_with_its_parent(sig):
    """Killing the driver -- even with SIGKILL, no chance to clean up -- ends the OCCT child.

    The driver takes Ctrl-C as a terminal's foreground job does: a test run
    started in the background by a shell without job control (``make test &``)
    passes SIGINT down ignored, and the driver would never see it (this test
    failed that way, the parent alive after 20 s)."""
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from nmcompile.read import STAGE, ReadOptions; "
            f"STAGE.run({{'model': {str(SAMPLE_MODELS / SS)!r}}}, ReadOptions())")
    parent = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, HOOK: "hang"},
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        child = None
        for _ in range(200):
            child = _children(parent.pid)
            if child:
                break
            time.sleep(0.05)
        assert child, "no read child started"
        time.sleep(0.5)  # past its imports: the death signal is armed
        parent.send_signal(sig)
        parent.wait(timeout=20)
        for _ in range(100):
            if not any(_alive(c) for c in child):
                break
            time.sleep(0.05)
        assert not any(_alive(c) for c in child), "the read child outlived its parent"
    finally:
        parent.kill()


def _children(pid: int) -> list:
    out = []
    for st in Path("/proc").glob("[0-9]*/status"):
        try:
            if re.search(rb"^PPid:\s*%d$" % pid, st.read_bytes(), re.M):
                out.append(int(st.parent.name))
        except OSError:
            pass
    return out


def _alive(pid: int) -> bool:
    try:
        return b"State:\tZ" not in Path(f"/proc/{pid}/status").read_bytes()
    except OSError:
        return False


def test_default_limits_scale_with_size():
    from nmcompile.read_guard import default_limits

    small, big = default_limits(100_000), default_limits(4 << 20)
    assert 120 <= small[0] < big[0] <= 7200 and 2048 <= small[1] < big[1]


# --------------------------------------------------------------------------
# the whole campaign through the CLI


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(MUTANTS))
def test_cli_on_every_mutant(name, tmp_path):
    p = mutant(name, tmp_path)
    res, out = cli_read(p, timeout=600)
    expected = MUTANTS[name][2]
    if expected == "refuse":
        assert_refused(res, out, p.name)
        return
    if res.returncode == 65:  # every face lost (a solid OCCT could not translate): said in one line
        assert_refused(res, out, "no usable face")
        return
    assert res.returncode == 0, res.stderr
    assert "skipped: " in res.stderr and expected in res.stderr, res.stderr
    out.unlink()
    res, out = cli_read(p, "--strict", timeout=600)
    assert_refused(res, out, "--strict")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 2e10, -2e10])
def test_a_face_array_with_a_bad_number_is_refused(bad):
    """cad_faces._finite: NaN, infinities and numbers beyond NUMBER_LIMIT, anywhere in any array."""
    from nmcompile.cad_faces import NUMBER_LIMIT, _finite

    _finite("a pcurve", np.array([[1.0, -NUMBER_LIMIT]]), (), np.zeros(0), (1.0, 2.0))
    with pytest.raises(ValueError, match="a pcurve has non-finite or out-of-range numbers"):
        _finite("a pcurve", np.zeros(3), np.array([[1.0, 2.0], [bad, 3.0]]))
    with pytest.raises(ValueError, match="a vertex"):
        _finite("a vertex", (0.0, bad, 1.0))
