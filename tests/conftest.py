"""Shared fixtures: the real models, and their read results cached per session.

Reading is the slow part of most tests (OCCT's NURBS conversion), so every
test that needs a model's patches asks `read_model(name)` and gets the same
`ReadResult` for the whole session.
"""

from __future__ import annotations

import os
from pathlib import Path

import nmcompile  # noqa: F401  first: it sets the arithmetic before numpy is imported (cpu_profile)
import pytest

ROOT = Path(__file__).resolve().parent.parent
def _shared_models() -> Path:
    """../shared/models beside the checkout (or NMCOMPILE_SHARED_MODELS)."""
    if os.environ.get("NMCOMPILE_SHARED_MODELS"):
        return Path(os.environ["NMCOMPILE_SHARED_MODELS"])
    for cand in (ROOT.parent / "shared" / "models", Path("/work/shared/models")):
        if cand.is_dir():
            return cand
    return ROOT.parent / "shared" / "models"


SHARED_MODELS = _shared_models()
SAMPLE_MODELS = ROOT / "sample_models"

# The three deliberately odd/broken files of shared/models/MANIFEST.md.
ODD_MODELS = {
    "broken_header_dme_ansys.stp",
    "odd_tessellated_nist_ftc_08.stp",
    "odd_wireframe_only_analysissitus.igs",
}
MODEL_EXT = {".stp", ".step", ".igs", ".iges", ".brep"}


def _models(folder: Path):
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in MODEL_EXT)


ALL_SHARED = _models(SHARED_MODELS)
GOOD_SHARED = [m for m in ALL_SHARED if m not in ODD_MODELS]
SAMPLES = _models(SAMPLE_MODELS)

# Sweeps over every model: the default run takes the sample models and the
# shared models of every kind (freeform car nose and lens, IGES soups, an
# assembly, a die-casting repatch, the blade); the five largest mechanical
# models (0.7-1.9 k faces each, about half of a sweep's time) run with -m slow.
HEAVY_SHARED = {"laptop_case_framework.stp", "tail_section_asm_analysissitus.stp", "headphone_headband_ploopy.step",
                "pcb_tutorial_board_ansys.stp", "nist_ctc_02_ap242.stp"}


def sweep(models, slow=()) -> list:
    """pytest parameters for a sweep over ``models``: the heavy shared ones (and ``slow``) marked slow."""
    return [pytest.param(m, marks=pytest.mark.slow) if m in HEAVY_SHARED or m in slow else m for m in models]


def model_path(name: str) -> Path:
    for folder in (SHARED_MODELS, SAMPLE_MODELS):
        if (folder / name).exists():
            return folder / name
    raise FileNotFoundError(name)


_cache: dict = {}


@pytest.fixture(scope="session")
def read_model():
    """read_model(name) -> nmcompile.read.ReadResult, cached for the session."""
    from nmcompile.read import read

    def get(name: str):
        if name not in _cache:
            _cache[name] = read(model_path(name))
        return _cache[name]

    return get


def pytest_report_header(config):
    from nmcompile.cpu_profile import signature

    return (f"shared models: {SHARED_MODELS} ({len(ALL_SHARED)} files); sample models: {len(SAMPLES)}; "
            f"arithmetic: {signature()}")


def pytest_configure(config):
    # the tests compare this process's results with the CLI's, whose numpy nmcompile set up
    from nmcompile.cpu_profile import late

    if late():
        raise pytest.UsageError("numpy was imported before nmcompile (a plugin?): this process would compute "
                                "with other bits than the CLI it tests (nmcompile.cpu_profile)")


# --------------------------------------------------------------------------
# compiled packs, one build per model and option set for the whole session

_packs: dict = {}


@pytest.fixture(scope="session")
def compiled(tmp_path_factory):
    """compiled(name, **options) -> Path of the .nmpack of that model, built once per session.

    Built in process with ``nmcompile.build.build`` (the CLI is what
    test_compile tests, not what every test pays for). ``options`` as
    ``build.resolve_options`` takes them: ``compiled("wheel_rim.step",
    stretch={"resolution": "5.625"})``. The work folder (stage artifacts,
    patch cache) is ``path.parent / ".nmcompile" / path.stem``.

    Under pytest-xdist the packs live in one folder for all workers, built
    under a file lock: the second worker to ask reuses the first's cached
    stages (the build cache is keyed by content) instead of compiling the
    model again, which was a minute of every `make test` on 2 cores.
    """
    import fcntl
    import hashlib

    from nmcompile.build import build

    shared = os.environ.get("PYTEST_XDIST_WORKER") is not None
    root = tmp_path_factory.getbasetemp().parent / "packs-shared" if shared else tmp_path_factory.mktemp("packs")
    root.mkdir(exist_ok=True)

    def get(name: str, **options) -> Path:
        key = (name, repr(sorted((k, sorted(v.items())) for k, v in options.items())))
        if key not in _packs:
            tag = hashlib.sha256(repr(key).encode()).hexdigest()[:12]
            out = root / f"{Path(name).stem}-{tag}" / f"{Path(name).stem}.nmpack"
            out.parent.mkdir(exist_ok=True)
            with open(out.parent / ".lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time; a later one reuses every stage
                build(model_path(name), out, options)
            _packs[key] = out
        return _packs[key]

    return get
