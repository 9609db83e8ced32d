"""Tests for nmcompile.artifact: round trip, reproducible bytes, atomic
writes, and one-line refusals of damaged, unsafe or mismatched files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from nmcompile import artifact as A
from nmcompile.artifact import ArtifactError

SCHEMA = "nmcompile.test"

TEST_DOC = {
    "schema": SCHEMA,
    "version": "1.0",
    "description": "test schema modelled on nmcompile.read",
    "attributes": {
        "source_unit": {"type": "string", "description": "unit the file declares"},
        "tolerance": {"type": "float64"},
        "meta": {"type": "json", "optional": True},
    },
    "dimensions": {"P": "patches", "KU": "u knots", "NPW": "poles", "E": "edges"},
    "groups": {
        "patches": {
            "attributes": {"count": {"type": "int64"}},
            "datasets": {
                "degree_u": {"dtype": "int32", "shape": ["P"]},
                "knots_u": {"dtype": "float64", "shape": ["KU"]},
                "knots_u_offsets": {"dtype": "int64", "shape": ["P+1"], "offsets_of": "knots_u"},
                "poles": {"dtype": "float64", "shape": ["NPW", 4]},
                "poles_offsets": {"dtype": "int64", "shape": ["P+1"], "offsets_of": "poles"},
                "name": {"dtype": "string", "shape": ["P"]},
                "extra": {"dtype": "float32", "shape": ["P", 3], "optional": True},
                "rational": {"dtype": "uint8", "shape": ["P"], "optional": True},
            },
        },
        "seamgraph/levels": {
            "datasets": {
                "edges": {"dtype": "int32", "shape": ["E", 2]},
                "edge_patch_offsets": {"dtype": "int64", "shape": ["E+1"],
                                       "offsets_of": "patches/degree_u", "optional": True},
            },
        },
    },
}
A.register_schema(TEST_DOC)

HASH = "ab" * 32
N_POLES = 2000  # > 1 KiB: exercises the compressed, chunked path


def sample_groups(n_poles: int = N_POLES, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "patches": {
            "degree_u": np.array([3, 2, 3], dtype=np.int64),  # cast to int32 on write
            "knots_u": np.linspace(0.0, 1.0, 20),
            "knots_u_offsets": [0, 8, 14, 20],
            "poles": rng.random((n_poles, 4)),
            "poles_offsets": np.array([0, 500, 1000, n_poles]),
            "name": ["hub", "spoke", "rim \u00e9"],
        },
        "seamgraph/levels": {
            "edges": np.array([[0, 1], [1, 2]], dtype=np.int32),
            "edge_patch_offsets": [0, 2, 3],
        },
    }


ATTRS = {"source_unit": "inch", "tolerance": 1e-3, "patches/count": 3,
         "meta": {"b": [1, 2], "a": "x"}}
PARAMS = {"tolerance": 0.01, "heal": True}


def write(path: Path, groups: dict | None = None, **kw) -> Path:
    kw.setdefault("params", PARAMS)
    kw.setdefault("inputs", {"model.step": HASH})
    kw.setdefault("attrs", ATTRS)
    A.write_artifact(path, SCHEMA, sample_groups() if groups is None else groups, **kw)
    return path


@pytest.fixture
def art(tmp_path: Path) -> Path:
    return write(tmp_path / "model.read.h5")


def expect_rejected(path: Path, *words: str) -> str:
    """read_artifact refuses with a one-line message naming the problem, and
    check_artifact reports the same without raising."""
    with pytest.raises(ArtifactError) as info:
        A.read_artifact(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: ")
    assert info.value.path == str(path)
    for word in words:
        assert word.lower() in msg.lower(), msg
    report = A.check_artifact(path)
    assert report["valid"] is False and report["problems"]
    assert all("\n" not in p for p in report["problems"])
    return msg


def replace_dataset(path: Path, key: str, **create) -> None:
    with h5py.File(path, "r+") as f:
        del f[key]
        f.create_dataset(key, **create)


# --------------------------------------------------------------------------
# round trip


def test_round_trip(art: Path) -> None:
    a = A.read_artifact(art, schema=SCHEMA)
    src = sample_groups()
    assert (a.schema, a.version, a.producer) == (SCHEMA, "1.0", A.__version__)
    assert a.params == PARAMS and a.inputs == {"model.step": HASH}
    assert a.attrs == ATTRS
    assert a["patches/degree_u"].dtype == np.int32
    np.testing.assert_array_equal(a["patches/degree_u"], [3, 2, 3])
    np.testing.assert_array_equal(a["patches/poles"], src["patches"]["poles"])
    np.testing.assert_array_equal(a["patches/knots_u_offsets"], [0, 8, 14, 20])
    assert list(a["patches/name"]) == ["hub", "spoke", "rim \u00e9"]
    assert all(type(s) is str for s in a["patches/name"])
    np.testing.assert_array_equal(a["seamgraph/levels/edges"], [[0, 1], [1, 2]])
    assert "patches/extra" not in a and "patches/poles" in a
    with pytest.raises(KeyError):
        a["patches/nope"]

    report = A.check_artifact(art)
    assert report == {"file": str(art), "valid": True, "schema": SCHEMA,
                      "version": "1.0", "problems": []}

    with h5py.File(art) as f:  # on-disk conventions
        assert json.loads(f.attrs["params"]) == PARAMS
        # text attributes are fixed-length UTF-8 (checksummed object header)
        assert f.attrs["params"].decode() == json.dumps(PARAMS, sort_keys=True, separators=(",", ":"))
        assert f.attrs["meta"].decode() == '{"a":"x","b":[1,2]}'
        poles = f["patches/poles"]
        assert poles.compression == "gzip" and poles.shuffle and poles.fletcher32
        assert f["patches/degree_u"].fletcher32 and f["patches/degree_u"].compression is None


def test_optional_and_empty_datasets(tmp_path: Path) -> None:
    groups = sample_groups()
    groups["patches"]["extra"] = np.ones((3, 3))  # float64 -> float32
    groups["seamgraph/levels"] = {"edges": np.zeros((0, 2), np.int32)}
    groups["patches"]["degree_u"] = [3, 2, 3]
    groups["patches"]["rational"] = [0, 1, 1]  # int64 list -> uint8: values fit
    path = write(tmp_path / "x.h5", groups, attrs={k: v for k, v in ATTRS.items() if k != "meta"})
    a = A.read_artifact(path)
    assert a["patches/extra"].dtype == np.float32
    assert a["patches/rational"].dtype == np.uint8 and list(a["patches/rational"]) == [0, 1, 1]
    assert a["seamgraph/levels/edges"].shape == (0, 2)
    assert "meta" not in a.attrs


def test_info(art: Path) -> None:
    """What `nmcompile info` shows: the read_artifact fields plus the file size."""
    from click.testing import CliRunner

    from nmcompile.cli.main import cli

    a = A.read_artifact(art)
    assert (a.schema, a.version, a.producer) == (SCHEMA, "1.0", A.__version__)
    assert a.params == PARAMS and a.inputs == {"model.step": HASH}
    assert a["patches/poles"].shape == (N_POLES, 4) and a["patches/poles"].dtype == np.float64
    assert list(a["patches/name"]) == ["hub", "spoke", "rim \u00e9"]
    assert a.attrs["meta"] == ATTRS["meta"] and a.attrs["patches/count"] == 3
    res = CliRunner().invoke(cli, ["info", "--json", str(art)])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert (info["schema"], info["version"], info["producer"]) == (SCHEMA, "1.0", A.__version__)
    assert info["bytes"] == art.stat().st_size


# --------------------------------------------------------------------------
# reproducible bytes, atomic writes

WRITER = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {tests!r})
    import numpy as np
    import test_artifact as T
    from nmcompile import artifact as A
    n = int(sys.argv[2])
    groups = T.sample_groups(n_poles=n)
    if n > 10000:
        groups["patches"]["poles_offsets"] = np.array([0, 500, 1000, n])
    print("writing", flush=True)
    A.write_artifact(sys.argv[1], T.SCHEMA, groups, params=T.PARAMS,
                     inputs={{"model.step": T.HASH}}, attrs=T.ATTRS)
    print("done", flush=True)
""")


def writer_cmd(tmp_path: Path, target: Path, n_poles: int) -> list[str]:
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(tests=str(Path(__file__).parent)))
    return [sys.executable, str(script), str(target), str(n_poles)]


def test_byte_identical_across_processes(tmp_path: Path) -> None:
    outs = []
    for i, seed in enumerate(("1", "2")):
        target = tmp_path / f"run{i}.h5"
        env = dict(os.environ, PYTHONHASHSEED=seed)
        subprocess.run(writer_cmd(tmp_path, target, N_POLES), check=True, env=env,
                       capture_output=True, timeout=60)
        outs.append(A.sha256_file(target))
    time.sleep(1.1)  # a timestamp anywhere in the file would now differ
    outs.append(A.sha256_file(write(tmp_path / "here.h5")))
    assert outs[0] == outs[1] == outs[2]


def _kill_mid_write(tmp_path: Path, target: Path) -> list[Path]:
    """Start a writer of a large artifact, SIGKILL it while its temp file
    grows; returns the leftover files in the folder (other than target)."""
    cmd = writer_cmd(tmp_path, target, 1_500_000)
    before = set(tmp_path.iterdir())
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    killed_mid_write = False
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            temps = [p for p in tmp_path.iterdir() if A.is_temp_path(p)]
            if temps and temps[0].stat().st_size > 1 << 20:
                os.kill(proc.pid, signal.SIGKILL)
                killed_mid_write = True
                break
            time.sleep(0.005)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert killed_mid_write, "writer finished (or never started) before it could be killed"
    assert proc.returncode == -signal.SIGKILL
    return sorted(set(tmp_path.iterdir()) - before - {target})


def test_atomic_under_sigkill_new_target(tmp_path: Path) -> None:
    target = tmp_path / "big.h5"
    leftovers = _kill_mid_write(tmp_path, target)
    assert not target.exists()
    assert leftovers and all(A.is_temp_path(p) for p in leftovers)
    assert all(p.name.startswith(".big.h5.") and p.suffix == ".tmp" for p in leftovers)
    assert not A.is_temp_path(target)


def test_atomic_under_sigkill_existing_target(tmp_path: Path) -> None:
    target = write(tmp_path / "big.h5")
    digest = A.sha256_file(target)
    _kill_mid_write(tmp_path, target)
    assert A.sha256_file(target) == digest
    assert A.read_artifact(target).schema == SCHEMA


def test_failed_write_leaves_target_and_no_temp(tmp_path: Path, monkeypatch) -> None:
    target = write(tmp_path / "x.h5")
    digest = A.sha256_file(target)
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("disk on fire")
        return real(*args, **kwargs)

    real = A._write_dataset
    monkeypatch.setattr(A, "_write_dataset", boom)
    with pytest.raises(RuntimeError):
        write(target, sample_groups(seed=1))
    assert A.sha256_file(target) == digest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.h5"]


# --------------------------------------------------------------------------
# writer refusals


@pytest.mark.parametrize("mutate, words", [
    (lambda g: g["patches"].update(degree_u=[3.5, 2.0, 3.0]), ["patches/degree_u", "cast"]),
    (lambda g: g["patches"].update(degree_u=np.array([2 ** 40, 1, 1])), ["patches/degree_u", "fit"]),
    (lambda g: g["patches"].update(rational=[0, 1, 256]), ["patches/rational", "fit uint8"]),
    (lambda g: g["patches"].update(extra=np.full((3, 3), 1e300)), ["patches/extra", "overflow"]),
    (lambda g: g["patches"].update(name=[1, 2, 3]), ["patches/name", "not str"]),
    (lambda g: g["patches"].pop("knots_u"), ["patches/knots_u", "missing"]),
    (lambda g: g.update(bogus={"x": [1]}), ["bogus", "not in schema"]),
    (lambda g: g["patches"].update(knots_u_offsets=[0, 9, 8, 20]), ["knots_u_offsets", "decrease"]),
    (lambda g: g["patches"].update(knots_u_offsets=[0, 8, 14, 19]), ["knots_u_offsets", "end at 19"]),
    (lambda g: g["patches"].update(name=["a", "b"]), ["patches/name", "P = 3"]),
    (lambda g: g["patches"].update(poles=np.zeros((N_POLES, 3))), ["patches/poles", "axis 1"]),
])
def test_write_refuses_invalid_data(tmp_path: Path, mutate, words) -> None:
    groups = sample_groups()
    mutate(groups)
    problems = A.validate_data(A.load_schema(SCHEMA), groups, ATTRS)
    assert problems and all(":" in p for p in problems)
    target = tmp_path / "x.h5"
    with pytest.raises(ArtifactError) as info:
        write(target, groups)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{target}: ")
    for word in words:
        assert word in msg, msg
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("kw, words", [
    (dict(attrs={"tolerance": 1e-3, "patches/count": 3}), ["@source_unit", "missing"]),
    (dict(attrs={**ATTRS, "patches/count": "three"}), ["patches/@count", "int64"]),
    (dict(attrs={**ATTRS, "colour": "red"}), ["@colour", "not in schema"]),
    (dict(inputs={"model.step": "not-a-hash"}), ["inputs", "sha256"]),
    (dict(params={"x": object()}), ["params", "JSON"]),
])
def test_write_refuses_bad_metadata(tmp_path: Path, kw, words) -> None:
    with pytest.raises(ArtifactError) as info:
        write(tmp_path / "x.h5", **kw)
    for word in words:
        assert word in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_write_into_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write(tmp_path / "nowhere" / "x.h5")


def test_write_unknown_schema(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match="unknown schema"):
        A.write_artifact(tmp_path / "x.h5", "nmcompile.nope", {}, params={}, inputs={})


# --------------------------------------------------------------------------
# damaged files


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    path.write_text("hello\n")
    expect_rejected(path, "not an HDF5 file")
    expect_rejected(tmp_path / "missing.h5", "no such file")


def test_truncated(art: Path) -> None:
    data = art.read_bytes()
    art.write_bytes(data[: len(data) // 2])
    expect_rejected(art, "truncated")


@pytest.mark.parametrize("key", ["patches/poles", "patches/degree_u"])
def test_flipped_data_byte(art: Path, key: str) -> None:
    with h5py.File(art) as f:
        chunk = f[key].id.get_chunk_info(0)
    with open(art, "r+b") as fh:
        fh.seek(chunk.byte_offset + chunk.size // 2)
        byte = fh.read(1)
        fh.seek(-1, os.SEEK_CUR)
        fh.write(bytes([byte[0] ^ 0x10]))
    expect_rejected(art, key, "corrupted")


FUZZ = textwrap.dedent("""
    import random, sys
    sys.path.insert(0, {tests!r})
    import numpy as np
    import test_artifact as T
    from nmcompile import artifact as A
    good_path, n = sys.argv[1], int(sys.argv[2])
    good = open(good_path, "rb").read()
    ref = A.read_artifact(good_path)
    rng = random.Random(7)
    for i in range(n):
        b = bytearray(good)
        pos = rng.randrange(len(b))
        b[pos] ^= 1 << rng.randrange(8)
        path = good_path + ".fuzz"
        open(path, "wb").write(b)
        try:
            a = A.read_artifact(path)
        except A.ArtifactError as e:
            assert "\\n" not in str(e)
            continue
        same = (all(np.array_equal(a[k], ref[k]) for k in ref.dataset_names())
                and (a.attrs, a.params, a.inputs) == (ref.attrs, ref.params, ref.inputs))
        if not same:
            print("SILENT", pos)
    print("ok")
""")


def test_random_bit_flips_never_hang_or_pass_silently(art: Path, tmp_path: Path) -> None:
    """Every single-bit flip either leaves the content intact or is refused
    with an ArtifactError (run in a subprocess: a hang must not stall pytest)."""
    script = tmp_path / "fuzz.py"
    script.write_text(FUZZ.format(tests=str(Path(__file__).parent)))
    out = subprocess.run([sys.executable, str(script), str(art), "150"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "ok", out.stdout


# --------------------------------------------------------------------------
# content that does not match the schema


def test_dataset_larger_than_offsets_say(art: Path) -> None:
    replace_dataset(art, "patches/poles", data=np.zeros((N_POLES + 5, 4)))
    expect_rejected(art, "patches/poles_offsets", f"has {N_POLES + 5} entries")


def test_dataset_larger_than_dimension(art: Path) -> None:
    replace_dataset(art, "patches/name", data=["a", "b", "c", "d"], dtype=h5py.string_dtype())
    expect_rejected(art, "patches/name", "length 4", "P = 3")


def test_wrong_dtype(art: Path) -> None:
    replace_dataset(art, "patches/degree_u", data=np.array([3.0, 2.0, 3.0]))
    expect_rejected(art, "patches/degree_u", "dtype float64", "int32")


def test_wrong_rank(art: Path) -> None:
    replace_dataset(art, "patches/knots_u", data=np.zeros((20, 1)))
    expect_rejected(art, "patches/knots_u", "2-d")


@pytest.mark.parametrize("offsets, words", [
    ([1, 8, 14, 20], ["start at 1"]),
    ([0, 15, 14, 20], ["decrease at index 2"]),
    ([0, 8, 14, 18], ["end at 18", "has 20 entries"]),
])
def test_bad_offsets(art: Path, offsets, words) -> None:
    replace_dataset(art, "patches/knots_u_offsets", data=np.array(offsets, dtype=np.int64))
    expect_rejected(art, "patches/knots_u_offsets", *words)


def test_missing_attribute(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        del f.attrs["source_unit"]
    expect_rejected(art, "@source_unit", "missing")


def test_missing_group_attribute_and_dataset(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        del f["patches"].attrs["count"]
        del f["patches/knots_u"]
    msg = expect_rejected(art, "patches/@count", "patches/knots_u: required dataset missing")
    assert "more" not in msg


def test_missing_schema_attribute(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        del f.attrs["schema"]
    expect_rejected(art, "missing 'schema' attribute")


def test_extra_dataset_rejected_at_same_version(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        f["patches"].create_dataset("future", data=[1])
        f.create_group("later")
    expect_rejected(art, "patches/future: dataset not in schema", "later: group not in schema")


def test_unknown_schema(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        f.attrs["schema"] = "nmcompile.nope"
    expect_rejected(art, "unknown schema 'nmcompile.nope'")


def test_expected_schema_mismatch(art: Path) -> None:
    with pytest.raises(ArtifactError, match="expected schema nmcompile.other"):
        A.read_artifact(art, schema="nmcompile.other")


def test_newer_major_refused(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        f.attrs["schema_version"] = "2.0"
    msg = expect_rejected(art)
    assert msg == (f"{art}: written by a newer nmcompile: schema {SCHEMA} 2.0, "
                   "this build reads up to 1.x")


def test_newer_minor_accepted_with_extras(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        f.attrs["schema_version"] = "1.4"
        f.attrs["new_root_attr"] = "x"
        f["patches"].create_dataset("future", data=[1, 2])
        f["patches"].attrs["future_attr"] = 1
        f.create_group("later").create_dataset("y", data=[1])
    a = A.read_artifact(art)
    assert a.version == "1.4"
    assert "patches/future" not in a and set(a.attrs) == set(ATTRS)
    assert A.check_artifact(art)["valid"]


# --------------------------------------------------------------------------
# files that could make the reader open other files


@pytest.fixture
def other_file(tmp_path: Path) -> Path:
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f["x"] = np.linspace(0.0, 1.0, 20)
    return path


def test_external_link(art: Path, other_file: Path) -> None:
    with h5py.File(art, "r+") as f:
        del f["patches/knots_u"]
        f["patches/knots_u"] = h5py.ExternalLink(str(other_file), "/x")
    expect_rejected(art, "patches/knots_u", "external link", "other.h5")


def test_external_link_to_missing_file(art: Path, tmp_path: Path) -> None:
    with h5py.File(art, "r+") as f:
        f["patches/sneaky"] = h5py.ExternalLink(str(tmp_path / "nowhere" / "y.h5"), "/")
    expect_rejected(art, "patches/sneaky", "external link")


def test_soft_link(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        del f["patches/knots_u"]
        f["patches/knots_u"] = h5py.SoftLink("/elsewhere/knots")
    expect_rejected(art, "patches/knots_u", "soft link")


def test_virtual_dataset(art: Path, other_file: Path) -> None:
    layout = h5py.VirtualLayout(shape=(20,), dtype="f8")
    layout[:] = h5py.VirtualSource(str(other_file), "x", shape=(20,))
    with h5py.File(art, "r+") as f:
        del f["patches/knots_u"]
        f["patches"].create_virtual_dataset("knots_u", layout)
    expect_rejected(art, "patches/knots_u", "virtual dataset")


def test_external_storage(art: Path, tmp_path: Path) -> None:
    raw = tmp_path / "raw.bin"
    raw.write_bytes(np.linspace(0.0, 1.0, 20).tobytes())
    replace_dataset(art, "patches/knots_u", shape=(20,), dtype="<f8",
                    external=[(str(raw), 0, 160)])
    expect_rejected(art, "patches/knots_u", "external raw storage", "raw.bin")


def test_unknown_filter(art: Path) -> None:
    replace_dataset(art, "patches/knots_u", data=np.linspace(0.0, 1.0, 20), compression="lzf")
    expect_rejected(art, "patches/knots_u", "filter lzf")


def test_group_hard_link_cycle(art: Path) -> None:
    with h5py.File(art, "r+") as f:
        f["patches/loop"] = f["/"]
    expect_rejected(art, "patches/loop", "second link to group")


# --------------------------------------------------------------------------
# schema registry


def test_schema_registry() -> None:
    doc = json.loads(json.dumps(TEST_DOC))
    doc["schema"] = "nmcompile.testver"
    A.register_schema(doc)
    A.register_schema({**doc, "version": "1.2"})
    assert A.known_schemas()["nmcompile.testver"] == ["1.0", "1.2"]
    assert A.load_schema("nmcompile.testver")["version"] == "1.2"
    assert A.load_schema("nmcompile.testver", "1.0")["version"] == "1.0"
    with pytest.raises(ValueError, match="unknown schema"):
        A.load_schema("nmcompile.nope")
    with pytest.raises(ValueError, match="unknown version 3.0"):
        A.load_schema("nmcompile.testver", "3.0")
    bad = {**doc, "version": "1.3", "groups": {"g": {"datasets": {"x": {"dtype": "int128", "shape": ["N"]}}}}}
    with pytest.raises(ValueError, match="unknown dtype"):
        A.register_schema(bad)


@pytest.mark.parametrize("name", ["nmcompile.read", "nmcompile.polyline", "nmcompile.sew", "nmcompile.seamgraph",
                                  "nmcompile.stretch", "nmcompile.texfit", "nmcompile.atlas", "nmcompile.pack"])
def test_packaged_schemas_are_valid(name) -> None:
    doc = A.load_schema(name)
    assert doc["schema"] == name and doc["groups"]
    assert A._check_schema_doc(doc) == []
