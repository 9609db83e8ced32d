"""The work folder is a cache, not a source of truth (issue 13, class 2).

A cached stage artifact or patch-cache entry is used only when it proves to
be the one this build would write: valid, its content matching its own
``content_sha256``, made with this build's options from this build's inputs.
Anything else (another model's artifact copied over the name, a value edited
in place, a damaged or foreign patch entry) is recomputed with one log line
and the published ``.nmpack`` is byte-identical to a clean build's.
"""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import SAMPLE_MODELS

from nmcompile.artifact import check_artifact, read_artifact
from nmcompile.patchwork import ENTRY_SUFFIX, decode_entry, encode_entry

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
MODEL = SAMPLE_MODELS / "filleted_part.step"
OTHER = "surface_soup.iges"  # small: a second compile costs seconds


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def build_copy(compiled, tmp_path_factory):
    """copy() -> (out, work): a private copy of the session's filleted_part build."""
    out = compiled(MODEL.name)
    work = out.parent / ".nmcompile" / out.stem

    def copy():
        root = tmp_path_factory.mktemp("trust")
        shutil.copytree(work, root / ".nmcompile" / out.stem)
        return root / out.name, root / ".nmcompile" / out.stem

    return out, copy


def recompile(out: Path, *extra):
    res = subprocess.run(NMCOMPILE + [str(MODEL), "-o", str(out), *extra], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return res


def artifact(work: Path, stage: str) -> Path:
    (p,) = work.glob(f"*.{stage}.*.h5")
    return p


def _edit(path: Path, dataset: str, fn) -> None:
    with h5py.File(path, "r+") as f:
        v = f[dataset][()]
        f[dataset][...] = fn(v)


def test_every_artifact_carries_a_verified_content_hash(build_copy):
    ref, _ = build_copy
    art = read_artifact(ref)
    assert art.content_sha256 is not None and len(art.content_sha256) == 64
    # an in-place edit that keeps schema and HDF5 checksums valid is caught by read and check
    edited = ref.parent.parent / "edited.nmpack"
    shutil.copy(ref, edited)
    _edit(edited, "patches/weights", lambda v: v * np.float32(1.0001))
    rep = check_artifact(edited)
    assert not rep["valid"] and "content_sha256" in rep["problems"][0]
    res = subprocess.run(NMCOMPILE + ["check", str(edited)], capture_output=True, text=True)
    assert res.returncode == 65 and "content_sha256" in res.stderr and len(res.stderr.splitlines()) == 1


def test_another_models_artifact_copied_over_the_name_is_recomputed(build_copy, compiled):
    ref, copy = build_copy
    out, work = copy()
    foreign = compiled(OTHER)
    foreign_pack = artifact(foreign.parent / ".nmcompile" / foreign.stem, "pack")
    shutil.copy(foreign_pack, artifact(work, "pack"))
    res = recompile(out)
    assert "cached pack artifact not used (it was made from other inputs)" in res.stderr
    assert sha(out) == sha(ref)
    assert read_artifact(out).attrs["source_sha256"] == hashlib.sha256(MODEL.read_bytes()).hexdigest()


def test_values_edited_in_cached_artifacts_are_recomputed(build_copy):
    ref, copy = build_copy
    out, work = copy()
    edits = {"read": "patches/poles", "atlas": "atlas/normals", "pack": "patches/weights"}
    for stage, dataset in edits.items():
        _edit(artifact(work, stage), dataset, lambda v: (v + 1).astype(v.dtype))
    res = recompile(out)
    for stage in edits:
        assert f"cached {stage} artifact not used (content does not match" in res.stderr
    assert sha(out) == sha(ref)


def test_a_cached_artifact_with_other_options_is_recomputed(build_copy):
    """The name carries the key, but what the file says about itself is what counts."""
    ref, copy = build_copy
    out, work = copy()
    other = read_artifact(artifact(work, "sew"))
    from nmcompile.artifact import write_artifact

    params = dict(other.params, sew_tol="1e-3x")
    write_artifact(artifact(work, "sew"), other.schema, other.groups, params=params, inputs=other.inputs,
                   attrs=other.attrs, version=other.version)
    res = recompile(out)
    assert "cached sew artifact not used (it was made with other options)" in res.stderr
    assert sha(out) == sha(ref)


def test_damaged_edited_and_foreign_patch_cache_entries_are_recomputed(build_copy):
    ref, copy = build_copy
    out, work = copy()
    for p in work.glob("*.h5"):  # the stages that use the patch cache must run again
        if ".stretch." in p.name or ".texfit." in p.name:
            p.unlink()
    entries = sorted((work / "patch-cache" / "stretch").glob("*" + ENTRY_SUFFIX))
    assert len(entries) >= 3
    entries[0].write_bytes(b"not an entry")                      # damaged
    key, digest, z = decode_entry(entries[1].read_bytes())
    name = next(n for n in z if z[n].ndim)
    z[name] = z[name][..., :1]                                   # wrong shape, hash kept
    entries[1].write_bytes(encode_entry(key, z, sha256=digest))
    key, digest, z = decode_entry(entries[2].read_bytes())
    z[name] = z[name] * 2                                        # edited values, hash kept
    entries[2].write_bytes(encode_entry(key, z, sha256=digest))
    tex = sorted((work / "patch-cache" / "texfit").glob("*" + ENTRY_SUFFIX))
    tex[0].write_bytes(tex[0].read_bytes()[:100])                 # truncated
    shutil.copy(tex[1], tex[2])                                     # another patch's entry
    res = recompile(out)
    assert "stretch: 3 patch-cache entries damaged or not theirs; recomputed" in res.stderr
    assert "texfit: 2 patch-cache entries damaged or not theirs; recomputed" in res.stderr
    assert sha(out) == sha(ref)


def test_patch_keys_are_their_definition(read_model):
    """``patchwork.patch_keys`` reads each patch's slices straight from the arrays; its keys are
    the sha256 of the one-patch subsets (``_one_patch_key``), on the wheel rim's patches with
    per-patch extras, and change with the geometry, not with the face ids."""
    from nmcompile.model import Patches
    from nmcompile.patchwork import _one_patch_key, patch_keys

    geo = Patches.of(read_model("wheel_rim.step").groups["patches"])
    P = geo.n_patches
    extra = {"grid": np.random.default_rng(3).random((P, 17, 17, 2)), "size": np.arange(2 * P).reshape(P, 2)}
    keys = patch_keys("stretch", geo, extra, "{}")
    assert keys == [_one_patch_key("stretch", geo, extra, "{}", i) for i in range(P)]
    assert len(set(keys)) > P // 2  # patches differ
    moved = Patches(geo, poles=geo["poles"].copy(), face_id=geo["face_id"] + 1000)
    moved["poles"][geo["poles_offsets"][5]] += 1e-9
    again = patch_keys("stretch", moved, extra, "{}")
    assert [i for i in range(P) if again[i] != keys[i]] == [5]
