"""The Khronos glTF-Validator on the .glb export of every sample model and development model.

Issue 15: 0 errors and 0 warnings on the exports of every model, not only the
three small ones of test_export.py (wheel rim, filleted part, surface soup).
Each model is compiled once per session (conftest's ``compiled``, shared with
the rest of the suite), exported through the CLI at the default levels
(1e-2x, 1e-3x, 1e-4x: no model's export takes more than about 10 s) and
validated with ``test_export.assert_valid``.

``-m slow`` only: about 4-5 minutes on one core, nearly all of it compiling
the packs (laptop case 50 s, car body 34 s, NIST CTC 02 27 s, tail section
25 s, ...), which a ``-m slow`` run of the whole suite shares. A development
model is skipped when ../shared/models is absent.
"""

from __future__ import annotations

import pytest
from conftest import GOOD_SHARED, SAMPLES, SHARED_MODELS
from nmcompile.preview.gltf import read_glb
from test_export import assert_valid, run_cli

# The 11 good models of shared/models/MANIFEST.md (the 3 odd ones do not compile),
# named here so that they are reported as skipped, not silently dropped, without
# the folder; any other good model found there joins them.
DEV_MODELS = ("as1_assembly_pythonocc.stp", "bearing_surfaces_occt.iges", "headphone_headband_ploopy.step",
              "laptop_case_framework.stp", "nist_ctc_02_ap242.stp", "pcb_tutorial_board_ansys.stp",
              "propeller_shaft_bladex.iges", "race_car_nose_ansys.stp", "repatch_hpdc_analysissitus.stp",
              "sunglasses_lens_pythonocc.igs", "tail_section_asm_analysissitus.stp")
MODELS = list(SAMPLES) + sorted(set(DEV_MODELS) | set(GOOD_SHARED))


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_model_glb_is_valid(name, compiled, tmp_path):
    if name not in SAMPLES and not (SHARED_MODELS / name).is_file():
        pytest.skip(f"development model {name} not in {SHARED_MODELS}")
    pack = compiled(name)
    out = tmp_path / f"{pack.stem}.glb"
    assert run_cli("export", pack, "-o", out, "-q") == 0  # the default levels
    rep = assert_valid(out)
    doc, _ = read_glb(out.read_bytes())
    levels = [doc["nodes"][sc["nodes"][0]]["extras"]["nmcompile"] for sc in doc["scenes"]]
    print(f"{name}: {out.stat().st_size} bytes, triangles per level {[lv['triangles'] for lv in levels]}, "
          f"validator infos {rep['issues']['numInfos']}")
    assert len(levels) == 3 and all(lv["triangles"] > 0 for lv in levels)
