"""The stage contract (nmcompile.stage / options / build / scale / files / model.Patches).

Every stage declares STAGE; every option is declared once (default, help,
bounds) and reaches the user by both routes, ``nmcompile stage NAME --opt V``
and ``nmcompile MODEL --set STAGE.OPT=V``, coerced and validated the same way
and before anything runs.  Most CLI calls here run ``cli.main.main`` in
process (the same click commands and exit-code mapping as the console
script, without the interpreter start-up per call); one compile and one
stage command run as real subprocesses.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, SAMPLE_MODELS, model_path
from nmcompile.errors import OptionsError
from nmcompile.options import StageOptions, option_fields
from nmcompile.stage import PIPELINE, Stage, stage, stages

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
MODEL = SAMPLE_MODELS / "filleted_part.step"


@pytest.fixture
def cli(capsys):
    """cli(*args) -> (exit code, stdout, stderr) of ``nmcompile ARGS`` run in process."""
    from nmcompile.cli.main import main

    def call(*args):
        loggers = [logging.getLogger(n) for n in ("nmcompile", "nmcompile.read")]
        saved = [(lg, lg.handlers[:], lg.level, lg.propagate) for lg in loggers]
        capsys.readouterr()
        try:
            with pytest.raises(SystemExit) as exc:
                main([str(a) for a in args])
        finally:  # setup_logging re-points the handlers at the captured stderr: put them back
            for lg, handlers, level, propagate in saved:
                lg.handlers[:] = handlers
                lg.setLevel(level)
                lg.propagate = propagate
        out = capsys.readouterr()
        return exc.value.code, out.out, out.err

    return call


def _options():
    """(stage, field, option metadata) for every option of every stage."""
    return [(st.name, f, f.metadata["option"]) for st in stages() for f in option_fields(st.options)]


def _flag(f) -> str:
    return f.metadata["option"]["flag"] or "--" + f.name.replace("_", "-")


def _bad_values(cls, f) -> list[str]:
    """Text values that break each numeric bound of field ``f`` (and nothing else)."""
    m, defaults, out = f.metadata["option"], cls(), []
    for key in ("gt", "ge", "lt", "le"):
        b = m[key]
        if b is None:
            continue
        if isinstance(b, str) and b.startswith("@"):
            b = getattr(defaults, b[1:])
        v = {"gt": b, "ge": b - 1, "lt": b, "le": b + 1}[key]
        out.append(str(int(v)) if m["kind"] == "int" else repr(float(v)))
    return out


BOUNDED = [(s, f.name, bad) for s, f, m in _options() if m["kind"] in ("int", "float")
           for bad in _bad_values(stage(s).options, f)]
NOT_A_VALUE = {"int": "2.5", "float": "abc", "bool": "maybe", "length": "-2x", "str": "no-such-choice"}


def _text(v) -> str:
    return str(v).lower() if isinstance(v, bool) else str(v)


# --------------------------------------------------------------------------
# the declarations


def test_pipeline_declarations():
    schema_files = {p.name for p in (ROOT / "schemas").glob("*.json")}
    seen: list[str] = []
    for name in PIPELINE:
        st = stage(name)
        assert isinstance(st, Stage) and st.name == name
        assert any(re.fullmatch(re.escape(st.schema) + r"-\d+\.\d+\.json", f) for f in schema_files), st.schema
        if name == PIPELINE[0]:
            assert st.inputs == ("model",)
        else:
            assert st.inputs and all(i in seen for i in st.inputs), (name, st.inputs)
        assert issubclass(st.options, StageOptions) and st.options.stage == name
        fields = dataclasses.fields(st.options)
        assert [f.name for f in option_fields(st.options)] == [f.name for f in fields], name
        for f in fields:
            assert f.metadata["option"]["help"].strip(), f"{name}: {f.name} has no help"
        st.options().validate()  # the defaults are valid
        assert callable(st.run) and callable(st.stats) and st.help.strip()
        seen.append(name)
    assert [s.name for s in stages()] == list(PIPELINE)
    with pytest.raises(KeyError):
        stage("nosuch")


def test_default_text_round_trips():
    """The stage commands show str(default) and coerce it back: it must give the default."""
    for s, f, m in _options():
        cls = stage(s).options
        assert cls.coerce(f.name, _text(f.default)) == f.default, (s, f.name)
        assert cls.from_text({f.name: _text(f.default)}) == cls(), (s, f.name)


# --------------------------------------------------------------------------
# both routes to every option


@pytest.mark.parametrize("name", PIPELINE)
def test_every_option_on_the_stage_command(cli, name):
    code, out, _ = cli("stage", name, "--help")
    assert code == 0
    words = set(re.findall(r"--[a-z0-9][a-z0-9-]*", out))
    for f in option_fields(stage(name).options):
        flag = _flag(f)
        assert flag in words, f"nmcompile stage {name} --help: no {flag}"
        if f.metadata["option"]["kind"] == "bool":
            assert "--no-" + flag[2:] in words, f"nmcompile stage {name} --help: no --no-{flag[2:]}"


@pytest.mark.parametrize("s, field, bad", BOUNDED, ids=[f"{s}.{f}={b}" for s, f, b in BOUNDED])
def test_bound_rejected_by_set_and_stage_command(cli, tmp_path, s, field, bad):
    out = tmp_path / "x.nmpack"
    code, _, err = cli(MODEL, "-o", out, "--set", f"{s}.{field}={bad}")
    assert code == 64, err
    assert f"{s}: {field}" in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []
    # the stage command: same bound, checked before its inputs are even looked at
    f = next(f for f in option_fields(stage(s).options) if f.name == field)
    ins = ["missing.h5"] * len(stage(s).inputs)
    code, _, err = cli("stage", s, *ins, "-o", tmp_path / "x.h5", _flag(f), bad)
    assert code == 64 and f"{s}: {field}" in err, err
    assert list(tmp_path.iterdir()) == []


def test_every_option_reachable_by_set(cli, tmp_path):
    from nmcompile.build import resolve_options
    from nmcompile.cli.main import _parse_sets

    out = tmp_path / "x.nmpack"
    for s, f, m in _options():
        # a good value (the default, as text) resolves to the default ...
        opts = resolve_options(_parse_sets([f"{s}.{f.name}={_text(f.default)}"]))
        assert getattr(opts[s], f.name) == f.default
        if m["kind"] == "str" and not m["choices"]:
            continue  # any text is a value
        # ... and text that is not a value of its kind is a usage error naming it
        code, _, err = cli(MODEL, "-o", out, "--set", f"{s}.{f.name}={NOT_A_VALUE[m['kind']]}")
        assert code == 64 and f"{s}: {f.name}" in err, (s, f.name, err)
    assert list(tmp_path.iterdir()) == []


def test_set_unknown_stage_or_option(cli, tmp_path):
    out = tmp_path / "x.nmpack"
    for item, word in (("nosuch.x=1", "nosuch"), ("stretch.nosuch=1", "stretch: no option nosuch"),
                       ("stretch=1", "STAGE.OPTION=VALUE"), ("resolution=1", "STAGE.OPTION=VALUE")):
        code, _, err = cli(MODEL, "-o", out, "--set", item)
        assert code == 64 and word in err, (item, err)
    code, _, err = cli(MODEL, "-o", out, "--resolution", "0")  # the shortcut flags: same check
    assert code == 64 and "stretch: resolution" in err
    assert list(tmp_path.iterdir()) == []


def test_bad_set_fails_before_the_read_stage(cli, tmp_path):
    """Validation of every option of every stage precedes everything: no work
    folder, no artifact, no output, and at once (reading the model alone takes
    seconds).  A broken model or a missing one gives 64 too, not 65 / 66."""
    out = tmp_path / "x.nmpack"
    for item in ("stretch.resolution=0", "atlas.width=3"):
        for model in (MODEL, model_path("broken_header_dme_ansys.stp"), tmp_path / "missing.step"):
            t0 = time.perf_counter()
            code, _, err = cli(model, "-o", out, "--set", item)
            assert time.perf_counter() - t0 < 1.0
            assert code == 64 and item.split("=")[0].replace(".", ": ") in err, err
            assert list(tmp_path.iterdir()) == [], "something was created"
    # and the installed entry point, in a process of its own
    res = subprocess.run(NMCOMPILE + [str(MODEL), "-o", str(out), "--set", "atlas.width=3"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 64 and res.stderr.strip() == "nmcompile: error: atlas: width must be >= 8, not 3"
    assert list(tmp_path.iterdir()) == []


def test_options_command_lists_every_default(cli):
    code, out, _ = cli("options", "--json")
    assert code == 0
    listed = json.loads(out)
    assert set(listed) == set(PIPELINE)
    for st in stages():
        assert listed[st.name] == json.loads(json.dumps(st.options().as_dict())), st.name
    code, out, _ = cli("options")
    assert code == 0
    lines = out.splitlines()
    for s, f, m in _options():
        assert any(line.startswith(f"{s}.{f.name}={_text(f.default)} ") for line in lines), (s, f.name)
    assert len(lines) == len(_options())


# --------------------------------------------------------------------------
# resolve_options: the same coercion as the stage command


def test_resolve_options_rejects_and_coerces():
    from nmcompile.build import resolve_options
    from nmcompile.stretch import StretchOptions

    opts = resolve_options()
    assert set(opts) == set(PIPELINE) and all(opts[s] == stage(s).options() for s in PIPELINE)
    o = resolve_options({"stretch": {"resolution": "5.625", "diagonals": "off", "max_sweeps": "10"}})["stretch"]
    assert o == StretchOptions(resolution=5.625, diagonals=False, max_sweeps=10)
    assert resolve_options({"stretch": o})["stretch"] is o
    with pytest.raises(OptionsError, match="^unknown stage nosuch"):
        resolve_options({"nosuch": {}})
    with pytest.raises(OptionsError, match="^stretch: no option nosuch"):
        resolve_options({"stretch": {"nosuch": "1"}})
    with pytest.raises(OptionsError, match="^atlas: width must be >= 8"):
        resolve_options({"atlas": {"width": "3"}})
    with pytest.raises(OptionsError, match="^texfit: max_samples must be >= min_samples"):
        resolve_options({"texfit": {"min_samples": "100", "max_samples": "50"}})


def test_stage_command_and_resolve_options_write_the_same_artifact(read_model, tmp_path):
    from nmcompile.artifact import read_artifact
    from nmcompile.build import load_stage, resolve_options, run_stage, write_stage
    from nmcompile.files import sha256_file

    r = read_model("filleted_part.step")
    src = tmp_path / "R.h5"
    write_stage(src, "read", r, stage("read").options(), {MODEL.name: sha256_file(MODEL)})
    a, b = tmp_path / "cli" / "P.h5", tmp_path / "lib" / "P.h5"
    a.parent.mkdir()
    b.parent.mkdir()
    res = subprocess.run(NMCOMPILE + ["stage", "polyline", str(src), "-o", str(a), "--chord-tol", "0.05", "-q"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    opts = resolve_options({"polyline": {"chord_tol": "0.05"}})["polyline"]
    data = run_stage("polyline", {"read": load_stage(src, "read")}, opts)
    write_stage(b, "polyline", data, opts, {src.name: sha256_file(src)})
    pa, pb = read_artifact(a).params, read_artifact(b).params
    assert pa == pb == {"chord_tol": "0.05"}
    assert a.read_bytes() == b.read_bytes()


# --------------------------------------------------------------------------
# one extent behind every relative length


def test_resolve_length():
    from nmcompile.scale import model_extent, parse_length, resolve_length

    assert model_extent([0, 0, 0, 3, 4, 12]) == pytest.approx(13.0)
    assert model_extent([[1, 1, 1], [1, 1, 1]]) == 1.0  # an empty box
    ext = 730.9
    assert resolve_length("1e-4x", ext, "polyline", "chord_tol") == pytest.approx(1e-4 * ext, rel=1e-15)
    assert resolve_length(" 2X ", ext, "polyline", "chord_tol") == pytest.approx(2 * ext)
    assert resolve_length(0.05, ext, "polyline", "chord_tol") == 0.05
    assert resolve_length("0.05", ext, "polyline", "chord_tol") == 0.05
    assert parse_length("0.1x", "seamgraph", "max_error") == (0.1, True)
    for bad in ("abc", "x", "", "0", "0x", "-1", "-2x", "nan", "inf", "infx", 0, -0.5, float("nan")):
        with pytest.raises(OptionsError, match="^sew: sew_tol must be"):
            resolve_length(bad, ext, "sew", "sew_tol")


# --------------------------------------------------------------------------
# atomic_write


def test_atomic_write_leaves_the_target_on_failure(tmp_path):
    from nmcompile.files import atomic_write

    target = tmp_path / "out.txt"

    def failing(tmp: Path):
        tmp.write_text("half of it")
        raise RuntimeError("disk full")

    def interrupted(tmp: Path):
        tmp.write_text("x")
        raise KeyboardInterrupt

    for durable in (True, False):
        with pytest.raises(RuntimeError, match="disk full"):
            atomic_write(target, failing, durable=durable)
        assert list(tmp_path.iterdir()) == []
    atomic_write(target, lambda tmp: tmp.write_text("old"))
    for durable in (True, False):
        with pytest.raises(RuntimeError):
            atomic_write(target, failing, durable=durable)
        with pytest.raises(KeyboardInterrupt):
            atomic_write(target, interrupted, durable=durable)
        assert target.read_text() == "old"
        assert list(tmp_path.iterdir()) == [target]
    atomic_write(target, lambda tmp: tmp.write_text("new"), durable=False)
    assert target.read_text() == "new" and list(tmp_path.iterdir()) == [target]
    with pytest.raises(FileNotFoundError):
        atomic_write(tmp_path / "no" / "x.txt", lambda tmp: tmp.write_text("x"))


def test_atomic_write_bytes_is_whole_or_not_at_all(tmp_path, monkeypatch):
    """The patch cache's writer: the bytes appear whole under the name, or the old file stays and
    no temporary is left (a write that fails half way, a missing folder, an interrupt)."""
    import os as _os

    from nmcompile.artifact import is_temp_path
    from nmcompile.files import atomic_write_bytes

    target = tmp_path / "e.entry"
    atomic_write_bytes(target, b"old" * 1000)
    assert target.read_bytes() == b"old" * 1000 and list(tmp_path.iterdir()) == [target]
    seen = []
    real_write = _os.write

    def half_then_full(fd, data):
        seen.append(_os.readlink(f"/proc/self/fd/{fd}"))
        real_write(fd, bytes(data[:10]))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_os, "write", half_then_full)
    with pytest.raises(OSError, match="No space left") as err:
        atomic_write_bytes(target, b"new" * 1000)
    monkeypatch.setattr(_os, "write", real_write)
    assert err.value.filename == str(target)  # the target named, not the temporary
    assert is_temp_path(seen[0])  # what was being written is a temporary beside the target
    assert target.read_bytes() == b"old" * 1000 and list(tmp_path.iterdir()) == [target]

    def interrupted(fd, data):
        raise KeyboardInterrupt

    monkeypatch.setattr(_os, "write", interrupted)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_bytes(target, b"x")
    monkeypatch.setattr(_os, "write", real_write)
    assert list(tmp_path.iterdir()) == [target]
    with pytest.raises(FileNotFoundError) as err:
        atomic_write_bytes(tmp_path / "no" / "x.entry", b"x")
    assert err.value.filename == str(tmp_path / "no" / "x.entry")
    atomic_write_bytes(target, b"")  # empty bytes: an empty file
    assert target.read_bytes() == b""


# --------------------------------------------------------------------------
# Patches.take on a real read result


def _same(a, b) -> bool:
    if isinstance(a, list) or isinstance(b, list):
        return list(a) == list(b)
    return a.dtype == b.dtype and np.array_equal(a, b)


def _same_surface(s, t) -> bool:
    return (s.degree_u, s.degree_v, s.reversed) == (t.degree_u, t.degree_v, t.reversed) and all(
        np.array_equal(getattr(s, k), getattr(t, k)) for k in ("knots_u", "knots_v", "Pw"))


def test_patches_take_round_trips_geometry(read_model):
    from nmcompile.model import Patches

    geo = Patches.of(read_model("filleted_part.step").groups["patches"])
    P = geo.n_patches
    assert P > 10
    whole = geo.take(np.arange(P))
    assert set(whole) == set(geo) and all(_same(whole[k], geo[k]) for k in geo)
    idx = np.array([P - 1, 3, 0, 3, P // 2])  # any order, repeats allowed
    part = geo.take(idx)
    assert part.n_patches == len(idx) and set(part) == set(geo)
    for k in ("knots_u", "knots_v", "poles"):
        off = part[f"{k}_offsets"]
        assert off[0] == 0 and off[-1] == len(part[k]) and (np.diff(off) >= 0).all()
    for j, i in enumerate(idx):
        assert _same_surface(part.surface(j), geo.surface(int(i))), (j, i)
        for k in ("face_id", "domain", "rational", "material", "n_poles_u"):
            assert np.array_equal(part[k][j], geo[k][i])
    empty = geo.take(np.zeros(0, np.int64))
    assert empty.n_patches == 0 and list(empty["poles_offsets"]) == [0]


def test_patches_take_of_a_whole_read_group(read_model):
    """Offsets into other groups (loop_offsets) are left out, never sliced per patch."""
    from nmcompile.model import Patches

    full = Patches(read_model("filleted_part.step").groups["patches"])
    whole = full.take(np.arange(full.n_patches))
    assert set(whole) == set(full) - {"loop_offsets"}
    for k in whole:
        assert _same(whole[k], full[k]), k


# --------------------------------------------------------------------------
# stretch: uniform_start only adds the report figure


def test_stretch_uniform_start_off(read_model):
    from _normalmaps import run
    from nmcompile.stretch import StretchOptions, stretch, stretch_stats

    c = run(read_model, "filleted_part.step")  # cached: test_stretch uses the same run
    p, on = c["patches"], c["stretch"]
    off = stretch(p, StretchOptions(uniform_start=False))
    for k in ("grid", "size", "s_max", "flat", "sweeps", "converged", "energy_start", "energy_end"):
        a, b = getattr(on, k), getattr(off, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    nf = on.flat == 0
    assert nf.any() and (~nf).any()
    # on: counted for every curved patch, 0 for flat ones; off: -1 (not run) everywhere
    assert (on.sweeps_uniform[nf] >= 1).all() and (on.sweeps_uniform[~nf] == 0).all()
    assert off.sweeps_uniform.dtype == np.int32 and (off.sweeps_uniform == -1).all()
    s_on = stretch_stats({k: getattr(on, k) for k in ("flat", "size", "sweeps", "sweeps_uniform", "converged")})
    s_off = stretch_stats({k: getattr(off, k) for k in ("flat", "size", "sweeps", "sweeps_uniform", "converged")})
    assert s_on["sweeps_uniform_start"] >= 1
    assert {k: v for k, v in s_on.items() if k != "sweeps_uniform_start"} == \
           {k: v for k, v in s_off.items() if k != "sweeps_uniform_start"}
