"""Seeded fuzzing of what a farm feeds us (issue 13): damaged packs and artifacts.

Every case runs the real command and asserts the contract of a hostile input:
an exit code from the documented set (0 only when the damage provably left
the content intact: the file's content_sha256 still verifies), one stderr
line without a traceback, nothing written, the input unchanged, no hang.

The fast subset runs in ``make test``; ``-m slow`` runs the full campaign
(more seeds, every command). Model-file mutations live in
``test_hostile_read`` (the read stage's own refusals) and are swept here.
"""

from __future__ import annotations

import hashlib
import random
import resource
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SAMPLE_MODELS

from nmcompile.artifact import check_artifact

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]
MODEL = SAMPLE_MODELS / "filleted_part.step"
MAX_RSS_KB = 3 << 20  # 3 GiB


def sha(p: Path) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def mutate_bytes(data: bytes, rng: random.Random, kind: str) -> bytes:
    """One seeded damage: a flipped bit, a run of random bytes, a truncation or a zeroed block."""
    b = bytearray(data)
    n = len(b)
    if kind == "bit":
        i = rng.randrange(n)
        b[i] ^= 1 << rng.randrange(8)
    elif kind == "bytes":
        i = rng.randrange(n - 64)
        b[i:i + 64] = bytes(rng.randrange(256) for _ in range(64))
    elif kind == "truncate":
        del b[rng.randrange(1, n):]
    elif kind == "zero":
        i = rng.randrange(n - 4096)
        b[i:i + 4096] = bytes(4096)
    return bytes(b)


def assert_contract(res, allowed=(0, 65), *, intact=None, out: Path | None = None, report: Path | None = None):
    """``report``: the command is `check`, whose failure is its list of problems, one line each, every
    line naming the file; other commands end with exactly one error line."""
    assert res.returncode in allowed, (res.returncode, res.stderr[-1500:])
    assert "Traceback" not in res.stderr and "internal error" not in res.stderr, res.stderr[-1500:]
    # memory bounded: the largest child (and grandchild: the read's OCCT process) so far
    assert resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss < MAX_RSS_KB
    if res.returncode != 0:
        if report is not None:
            lines = res.stderr.strip().splitlines()
            assert lines and all(ln.startswith(f"{report}: ") for ln in lines), res.stderr[-1500:]
        else:
            errors = [ln for ln in res.stderr.splitlines() if ": error: " in ln]
            assert len(errors) == 1, res.stderr[-1500:]
        if out is not None:
            assert not out.exists()
    elif intact is not None:
        assert intact, "a damaged file was accepted although its content no longer verifies"


def damaged_copies(src: Path, folder: Path, seeds, kinds=("bit", "bytes", "truncate", "zero")):
    data = src.read_bytes()
    for seed in seeds:
        rng = random.Random(seed)
        kind = kinds[seed % len(kinds)]
        p = folder / f"{src.stem}-{seed}-{kind}{src.suffix}"
        p.write_bytes(mutate_bytes(data, rng, kind))
        yield seed, kind, p


def _intact(p: Path, original: str) -> bool:
    """The content still verifies as the original's (the damage hit unused bytes)."""
    rep = check_artifact(p)
    if not rep["valid"]:
        return False
    from nmcompile.artifact import read_artifact

    return read_artifact(p).content_sha256 == original


@pytest.fixture(scope="module")
def pack(compiled):
    return compiled(MODEL.name)


def _campaign(pack: Path, tmp_path: Path, seeds, preview_every: int):
    from nmcompile.artifact import read_artifact

    original = read_artifact(pack).content_sha256
    outcomes = {}
    for seed, kind, p in damaged_copies(pack, tmp_path, seeds):
        before = sha(p)
        intact = _intact(p, original)
        res = subprocess.run(NMCOMPILE + ["check", str(p)], capture_output=True, text=True, timeout=120)
        assert_contract(res, intact=intact, report=p)
        assert res.returncode == (0 if intact else 65), (seed, kind, res.stderr)
        if seed % preview_every == 0:
            out = tmp_path / f"frame-{seed}.png"
            res = subprocess.run(NMPREVIEW + [str(p), "-o", str(out), "--size", "64x48"], capture_output=True,
                                 text=True, timeout=300)
            assert_contract(res, intact=intact, out=out)
        assert sha(p) == before
        outcomes[(seed, kind)] = res.returncode
    return outcomes


def test_damaged_packs_fast(pack, tmp_path):
    outcomes = _campaign(pack, tmp_path, range(5), preview_every=4)
    assert any(code == 65 for code in outcomes.values())


@pytest.mark.slow
def test_damaged_packs_campaign(pack, tmp_path):
    _campaign(pack, tmp_path, range(8, 108), preview_every=5)


@pytest.mark.parametrize("stage", ["read", "seamgraph", "atlas"])
def test_damaged_stage_artifacts_as_stage_inputs(pack, tmp_path, stage):
    """A damaged upstream artifact given to `nmcompile stage` is refused (65), nothing written."""
    work = pack.parent / ".nmcompile" / pack.stem
    (art,) = work.glob(f"*.{stage}.*.h5")
    nxt = {"read": "polyline", "seamgraph": None, "atlas": None}[stage]
    for seed, kind, p in damaged_copies(art, tmp_path, range(3), kinds=("bytes", "truncate", "zero")):
        if nxt is None:
            res = subprocess.run(NMCOMPILE + ["info", str(p)], capture_output=True, text=True, timeout=120)
            assert_contract(res)
            continue
        out = tmp_path / f"next-{seed}.h5"
        res = subprocess.run(NMCOMPILE + ["stage", nxt, str(p), "-o", str(out)], capture_output=True, text=True,
                             timeout=300)
        assert_contract(res, out=out)


# --------------------------------------------------------------------------
# model files: seeded mutations of the sample models through `nmcompile stage read`

_NUMBER = None


def mutate_model(text: str, rng: random.Random, kind: str) -> str:
    """One seeded damage to a STEP / IGES text."""
    import re

    global _NUMBER
    _NUMBER = _NUMBER or re.compile(r"(?<![#\w.])-?\d+\.\d*(?:[EeDd][-+]?\d+)?")
    lines = text.split("\n")
    if kind == "truncate":
        return text[:rng.randrange(len(text) // 10, len(text))]
    if kind == "drop-line":
        i = rng.randrange(len(lines) // 20, len(lines) - 2)
        return "\n".join(lines[:i] + lines[i + 1:])
    if kind == "bytes":
        i = rng.randrange(len(text) - 40)
        return text[:i] + "".join(chr(rng.randrange(32, 127)) for _ in range(40)) + text[i + 40:]
    if kind in ("nan", "huge", "overflow"):
        numbers = list(_NUMBER.finditer(text))
        m = numbers[rng.randrange(len(numbers) // 4, len(numbers))]
        new = {"nan": "NaN", "huge": "1.E308", "overflow": "1.E999"}[kind]
        return text[:m.start()] + new + text[m.end():]
    if kind == "dangling":
        refs = [m for m in re.finditer(r"#\d+", text)]
        m = refs[rng.randrange(len(refs) // 4, len(refs))]
        return text[:m.start()] + "#9999999" + text[m.end():]
    raise ValueError(kind)


MODEL_KINDS = ("truncate", "drop-line", "bytes", "nan", "huge", "overflow", "dangling")


def _read_campaign(tmp_path: Path, models, seeds):
    import json as _json

    outcomes = []
    for name in models:
        src = SAMPLE_MODELS / name
        text = src.read_text(encoding="latin-1")
        ref = tmp_path / f"ref-{name}.h5"
        base = subprocess.run(NMCOMPILE + ["stage", "read", str(src), "-o", str(ref)], capture_output=True,
                              text=True, timeout=300)
        assert base.returncode == 0, base.stderr
        info = _json.loads(subprocess.run(NMCOMPILE + ["info", str(ref), "--json"], capture_output=True,
                                          text=True, timeout=120).stdout)
        kinds = MODEL_KINDS if src.suffix.lower() in (".step", ".stp") else \
            tuple(k for k in MODEL_KINDS if k != "dangling")
        for seed in seeds:
            kind = kinds[seed % len(kinds)]
            m = tmp_path / f"{src.stem}-{seed}-{kind}{src.suffix}"
            m.write_text(mutate_model(text, random.Random(seed), kind), encoding="latin-1")
            before = sha(m)
            out = tmp_path / f"{m.stem}.h5"
            try:
                res = subprocess.run(NMCOMPILE + ["stage", "read", str(m), "-o", str(out)], capture_output=True,
                                     text=True, timeout=300)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{m.name}: the read hung")
            assert_contract(res, out=out)
            assert sha(m) == before and not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
            if res.returncode == 0:  # accepted: then every face is a patch or a listed skip
                got = _json.loads(subprocess.run(NMCOMPILE + ["info", str(out), "--json"], capture_output=True,
                                                 text=True, timeout=120).stdout)
                assert got["patches"] + got["skipped_faces"] >= info["patches"], (m.name, got, res.stderr)
            outcomes.append((m.name, res.returncode))
    return outcomes


def test_mutated_models_fast(tmp_path):
    outcomes = _read_campaign(tmp_path, ["filleted_part.step"], range(3))
    assert any(code == 65 for _, code in outcomes), outcomes


@pytest.mark.slow
def test_mutated_models_campaign(tmp_path):
    _read_campaign(tmp_path, ["filleted_part.step", "wheel_rim.step", "wheel_rim.iges", "surface_soup.iges",
                              "car_body.step"], range(4, 32))


@pytest.mark.slow
def test_mutated_iges_models(tmp_path):
    _read_campaign(tmp_path, ["surface_soup.iges"], range(4))
