"""Damaged numbers in an .nmpack: `nmcompile check` and `nmpreview` refuse them (65, one line).

The wheel rim's real pack (the session's ``compiled`` build) is copied with
one dataset's values damaged (schema still valid: ``write_artifact`` of the
read groups, so checksums and content hash are right) for every case of
``CASES``. Every case goes through both commands' entry points in process
(``main([...])``: exit code, the messages, no output file); a representative
subset also through the console scripts as subprocesses (one stderr line,
no traceback). The undamaged pack passes both.
"""

from __future__ import annotations

import logging
import subprocess
import sys

import numpy as np
import pytest

from nmcompile.artifact import read_artifact, write_artifact
from nmcompile.pack_codec import layout_1_1, read_pack
from nmcompile.pack_numbers import numeric_problems, pack_problems

NMCOMPILE = [sys.executable, "-m", "nmcompile.cli.main"]
NMPREVIEW = [sys.executable, "-m", "nmcompile.preview.cli"]


def _set(group, name, index, value):
    def damage(g):
        a = g[group][name]
        a[index] = value
    return damage


def _reverse_knots(g):
    p = g["patches"]
    i = int(np.argmax(np.diff(p["knots_u_offsets"]) >= 4))
    a, b = p["knots_u_offsets"][i], p["knots_u_offsets"][i + 1]
    p["knots_u"][a:b] = p["knots_u"][a:b][::-1].copy()


def _drop_knot(g):
    """Patch 3's u knot vector one knot short (offsets kept consistent: schema-valid)."""
    p = g["patches"]
    a = p["knots_u_offsets"][3]
    p["knots_u"] = np.delete(p["knots_u"], a)
    p["knots_u_offsets"][4:] -= 1


def _empty_span(g):
    """Patch 3's v knots all equal: no parameter range at all."""
    p = g["patches"]
    p["knots_v"][p["knots_v_offsets"][3]:p["knots_v_offsets"][4]] = 1.0


def _domain_outside(g):
    p = g["patches"]
    b = p["knots_u_offsets"][5 + 1] - 1
    p["domain"][5, 1] = p["knots_u"][b] + 10.0


def _cycle(g):
    """Two graph vertices that collapse onto each other."""
    par = g["seamgraph/points"]["parent"]
    a = int(np.nonzero(par >= 0)[0][0])
    par[par[a]] = a


def _zero_patches(g):
    """No patches at all (and so no loops or seam sides); points, chains and atlas stay."""
    for name in ("patches", "seamgraph/patches", "seamgraph/loops", "seamgraph/incidences"):
        for k, v in g[name].items():
            g[name][k] = np.zeros(1, np.int64) if k.endswith("_offsets") else v[:0]


def _attr(key, value):
    def damage(g, attrs):
        attrs[key] = value
    damage.attrs = True
    return damage


# case: (damage, the dataset the messages must name)
CASES = {
    "pole_nan": (_set("patches", "control_points", (17, 0), np.nan), "patches/control_points"),
    "pole_inf": (_set("patches", "control_points", (40, 2), np.inf), "patches/control_points"),
    "texture_nan": (_set("patches", "control_points", (41, 3), np.nan), "patches/control_points"),
    "weight_zero": (_set("patches", "weights", 10, 0.0), "patches/weights"),
    "weight_negative": (_set("patches", "weights", 10, -1.0), "patches/weights"),
    "weight_nan": (_set("patches", "weights", 11, np.nan), "patches/weights"),
    "domain_nan": (_set("patches", "domain", (4, 1), np.nan), "patches/domain"),
    "domain_empty": (_set("patches", "domain", (4, 1), -1e3), "patches/domain"),
    "domain_outside_knots": (_domain_outside, "patches/domain"),
    "knots_reversed": (_reverse_knots, "patches/knots_u"),
    "knots_nan": (_set("patches", "knots_v", 7, np.nan), "patches/knots_v"),
    "knots_too_few": (_drop_knot, "patches/knots_u"),
    "knots_empty_span": (_empty_span, "patches/knots_v"),
    "degree_0": (_set("patches", "degree_u", 2, 0), "patches/degree_u"),
    "degree_99": (_set("patches", "degree_v", 2, 99), "patches/degree_v"),
    "degree_negative": (_set("patches", "degree_v", 2, -3), "patches/degree_v"),
    "poles_inconsistent": (_set("patches", "n_poles_u", 6, 9), "patches/poles_offsets"),
    "poles_below_degree": (_set("patches", "n_poles_v", 0, 1), "patches/n_poles_v"),
    "instance_negative": (_set("patches", "instance", 8, -1), "patches/instance"),
    "material_negative": (_set("patches", "material", 8, -1), "patches/material"),
    "flag_not_01": (_set("patches", "reversed", 8, 2), "patches/reversed"),
    "atlas_rect_outside": (_set("patches", "atlas_rect", (9, 0), 5000), "patches/atlas_rect"),
    "sphere_nan": (_set("patches", "bounding_sphere", (2, 0), np.nan), "patches/bounding_sphere"),
    "sphere_radius_negative": (_set("patches", "bounding_sphere", (2, 3), -1.0), "patches/bounding_sphere"),
    "sphere_too_small": (_set("patches", "bounding_sphere", (2, 3), 1e-3), "patches/bounding_sphere"),
    "cone_nan": (_set("patches", "normal_cone", (2, 3), np.nan), "patches/normal_cone"),
    "atlas_normal_nan": (_set("atlas", "normals", (3, 4, 0), np.nan), "atlas/normals"),
    "index_map_beyond_table": (_set("atlas", "index_map", (3, 4), 9000), "atlas/index_map"),
    "position_nan": (_set("seamgraph/points", "position", (7, 1), np.nan), "seamgraph/points/position"),
    "point_error_nan": (_set("seamgraph/points", "error", 7, np.nan), "seamgraph/points/error"),
    "vanish_error_nan": (_set("seamgraph/patches", "vanish_error", 7, np.nan), "seamgraph/patches/vanish_error"),
    "seam_domain_nan": (_set("seamgraph/patches", "domain", (7, 2), np.nan), "seamgraph/patches/domain"),
    "seam_domain_absurd": (_set("seamgraph/patches", "domain", (7, 1), 1e30), "seamgraph/patches/domain"),
    "position_absurd": (_set("seamgraph/points", "position", (7, 1), -1e30), "seamgraph/points/position"),
    "table_not_unit": (_set("atlas", "table", (100, 0), 3.0), "atlas/table"),
    "uv_inf": (_set("seamgraph/incidences", "uv", (30, 1), -np.inf), "seamgraph/incidences/uv"),
    "loop_row_out_of_range": (_set("seamgraph/loops", "row", 5, 10 ** 9), "seamgraph/loops/row"),
    "loop_row_negative": (_set("seamgraph/loops", "row", 5, -2), "seamgraph/loops/row"),
    "row_point_negative": (_set("seamgraph/loops", "row_point", 5, -1), "seamgraph/loops/row_point"),
    "loop_patch_wrong": (_set("seamgraph/loops", "patch", 0, 1), "seamgraph/loops/patch"),
    "chain_point_negative": (_set("seamgraph/chains", "point", 3, -1), "seamgraph/chains/point"),
    "incidence_patch_out_of_range": (_set("seamgraph/incidences", "patch", 3, 10 ** 6),
                                     "seamgraph/incidences/patch"),
    "incidence_chain_negative": (_set("seamgraph/incidences", "chain", 3, -1), "seamgraph/incidences/chain"),
    "incidence_loop_out_of_range": (_set("seamgraph/incidences", "loop", 3, 10 ** 6), "seamgraph/incidences/loop"),
    "parent_out_of_range": (_set("seamgraph/points", "parent", 0, 10 ** 9), "seamgraph/points/parent"),
    "parent_self": (_set("seamgraph/points", "parent", 5, 5), "seamgraph/points/parent"),
    "parent_cycle": (_cycle, "seamgraph/points/parent"),
    "face_id_mismatch": (_set("seamgraph/patches", "face_id", 4, 10 ** 6), "seamgraph/patches/face_id"),
    "zero_patches": (_zero_patches, "patches"),
    "chord_tol_nan": (_attr("chord_tol_mm", float("nan")), "@chord_tol_mm"),
    "resolution_negative": (_attr("resolution_deg", -1.0), "@resolution_deg"),
}
# through the console scripts as well: a NaN pole the preview rendered (exit 0), reversed knots it
# crashed on (70), a loop row `check` crashed on (70), a parent cycle (a cut at a coarse error
# follows it forever), no patches at all
SUBPROCESS_CASES = ("pole_nan", "knots_reversed", "loop_row_out_of_range", "parent_cycle", "zero_patches")


@pytest.fixture(scope="module")
def pack(compiled):
    return compiled("filleted_part.step")  # compiled by other tests of the session too


@pytest.fixture(scope="module")
def art(pack):
    return read_pack(pack)  # the 1.1 layout: float64 positions and UV, the numbers the checks read


def damaged(art, case: str, path):
    """A schema-valid copy of the pack with ``case``'s damage, written to ``path`` as a 1.1 pack
    (the decoded layout: a NaN position has no 2.0 form, and 1.x packs must stay checked too)."""
    g = {k: {n: (v.copy() if isinstance(v, np.ndarray) else v) for n, v in d.items()} for k, d in art.groups.items()}
    attrs = dict(art.attrs)
    damage = CASES[case][0]
    if getattr(damage, "attrs", False):  # a root attribute's damage
        damage(g, attrs)
    else:
        damage(g)
    write_artifact(path, "nmcompile.pack", layout_1_1(g), params=art.params, inputs=art.inputs, attrs=attrs,
                   version="1.1")
    return path


@pytest.fixture
def entry(capsys):
    """entry(main, argv) -> (exit code, stdout, stderr) of a console script's main() in process;
    the logging setup it changes is put back."""
    loggers = [logging.getLogger(n) for n in ("nmcompile", "nmcompile.read")]
    saved = [(lg.handlers[:], lg.level, lg.propagate) for lg in loggers]

    def run(main, argv):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            main([str(a) for a in argv])
        out = capsys.readouterr()
        return exc.value.code, out.out, out.err

    yield run
    for lg, (handlers, level, propagate) in zip(loggers, saved):
        lg.handlers[:], lg.level, lg.propagate = handlers, level, propagate


def test_the_real_pack_passes(art, pack, tmp_path):
    assert numeric_problems(art.groups, art.attrs) == []
    assert pack_problems(art.groups, art.attrs) == []
    res = subprocess.run(NMCOMPILE + ["check", str(pack)], capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    png = tmp_path / "frame.png"
    res = subprocess.run(NMPREVIEW + [str(pack), "-o", str(png), "--size", "64x48", "-q"], capture_output=True,
                         text=True, check=False)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert png.stat().st_size > 0


def test_instance_parts_must_name_their_first_instance(art):
    """pack 2.2's instances/part: each instance names the first instance of its part (checked on
    the decoded groups: 1.x files have no part)."""
    g = {k: dict(v) for k, v in art.groups.items()}
    n = len(g["instances"]["name"])
    assert "part" in g["instances"] and numeric_problems(g, art.attrs) == []
    for bad, what in ((np.full(n, n, np.int32), "outside"), (np.arange(n, dtype=np.int32) + 1, "outside")):
        g["instances"] = dict(art.groups["instances"], part=bad)
        assert any(p.startswith("instances/part") and what in p for p in numeric_problems(g, art.attrs))
    g["instances"] = dict(art.groups["instances"], part=np.array([1] * n, np.int32) if n > 1 else np.array([0]))
    if n > 1:  # instance 0 cannot place the part of instance 1
        assert any("not the first instance" in p for p in numeric_problems(g, art.attrs))


def test_the_real_pack_as_schema_1_0_passes(art, tmp_path):
    """A 1.0 pack (no two_sided, no flipped) is checked the same way."""
    g = {k: dict(v) for k, v in art.groups.items()}
    del g["patches"]["two_sided"], g["seamgraph/patches"]["flipped"], g["seamgraph/patches"]["two_sided"]
    f = tmp_path / "old.nmpack"
    write_artifact(f, "nmcompile.pack", layout_1_1(g), params=art.params, inputs=art.inputs, attrs=art.attrs,
                   version="1.0")
    old = read_artifact(f)
    assert old.version == "1.0" and pack_problems(old.groups, old.attrs) == []
    old.groups["patches"]["weights"][3] = 0
    assert numeric_problems(old.groups, old.attrs) == [
        "patches/weights: 1 value not > 0 (first at row 3, patch 0: 0.0)"]


def test_a_domain_just_past_its_knots_passes(art):
    """Trim loops whose box leaves the knot span by 2.2e-6 of its width
    (repatch_hpdc face 62: the compiler's own pack was refused) pass; 1e-2
    of it does not."""
    g = {k: {n: (v.copy() if isinstance(v, np.ndarray) else v) for n, v in d.items()} for k, d in art.groups.items()}
    p = g["patches"]
    a, b = p["knots_v_offsets"][5], p["knots_v_offsets"][6] - 1
    lo, hi = p["knots_v"][a], p["knots_v"][b]
    p["domain"][5, 3] = hi + 2.2e-6 * (hi - lo)
    assert numeric_problems(g, art.attrs) == []
    p["domain"][5, 3] = hi + 1e-2 * (hi - lo)
    assert [m.split(":")[0] for m in numeric_problems(g, art.attrs)] == ["patches/domain"]


def test_messages_name_the_dataset_and_the_first_row(art):
    g = {k: {n: (v.copy() if isinstance(v, np.ndarray) else v) for n, v in d.items()} for k, d in art.groups.items()}
    off = g["patches"]["poles_offsets"]
    g["patches"]["control_points"][[off[2] + 1, off[2] + 2, off[5]], 1] = np.nan
    g["seamgraph/loops"]["row"][17] = -4
    assert numeric_problems(g, art.attrs) == [
        f"patches/control_points: 3 non-finite values (first at row {off[2] + 1}, patch 2)",
        (f"seamgraph/loops/row: 1 index outside 0..{len(g['seamgraph/incidences']['uv']) - 1} of "
         "seamgraph/incidences/uv (first at row 17: -4)")]


@pytest.mark.parametrize("case", sorted(CASES))
def test_damage_is_refused_by_check_and_preview(art, case, tmp_path, entry):
    from nmcompile.cli.main import main as nmcompile
    from nmcompile.preview.cli import main as nmpreview

    f = damaged(art, case, tmp_path / f"{case}.nmpack")
    name = CASES[case][1]
    code, _, err = entry(nmcompile, ["check", f])
    assert code == 65, (code, err)
    assert err and all(line.startswith(f"{f}: ") for line in err.splitlines()), err
    assert name in err and "internal error" not in err, err
    png = tmp_path / "frame.png"
    code, _, err = entry(nmpreview, [f, "-o", png, "--size", "64x48"])
    assert code == 65, (code, err)
    assert len(err.splitlines()) == 1 and err.startswith(f"nmpreview: error: {f}: ") and name in err, err
    assert not png.exists() and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("case", SUBPROCESS_CASES)
def test_damage_through_the_console_scripts(art, case, tmp_path):
    f = damaged(art, case, tmp_path / f"{case}.nmpack")
    name = CASES[case][1]
    res = subprocess.run(NMCOMPILE + ["check", str(f)], capture_output=True, text=True, check=False)
    assert res.returncode == 65 and name in res.stderr and "Traceback" not in res.stderr, res.stderr
    png = tmp_path / "frame.png"
    res = subprocess.run(NMPREVIEW + [str(f), "-o", str(png), "--size", "64x48"], capture_output=True, text=True,
                         check=False)
    assert res.returncode == 65, res.stderr
    assert len(res.stderr.splitlines()) == 1 and name in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not png.exists() and not list(tmp_path.glob(".*.tmp"))


def test_check_reads_the_numbers_of_stage_artifacts_too(pack, tmp_path, entry):
    """A stage artifact with NURBS patches (here the read artifact: homogeneous poles) gets the
    patch part of the checks: a zero weight or a reversed knot vector is refused."""
    from nmcompile.cli.main import main as nmcompile

    src = next((pack.parent / ".nmcompile" / pack.stem).glob("*.read.*.h5"))
    art = read_artifact(src)
    assert entry(nmcompile, ["check", src])[0] == 0
    for case, name in (("weight", "patches/poles"), ("knots", "patches/knots_u")):
        g = {k: {n: (v.copy() if isinstance(v, np.ndarray) else v) for n, v in d.items()}
             for k, d in art.groups.items()}
        if case == "weight":
            g["patches"]["poles"][12, 3] = 0.0
        else:
            _reverse_knots(g)
        f = tmp_path / f"{case}.read.h5"
        write_artifact(f, art.schema, g, params=art.params, inputs=art.inputs, attrs=art.attrs, version=art.version)
        code, _, err = entry(nmcompile, ["check", f])
        assert code == 65 and name in err and len(err.splitlines()) == 1, (code, err)
