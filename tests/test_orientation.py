"""The sew stage's orientation step (issue 11) on real models.

Soups and one-face-per-shell files are sewn, then oriented: every manifold
seam between non-ambiguous patches is run in opposite directions by its two
patches (consistent), closed components face outward (positive volume), and
closed CAD solids keep the file's orientation (0 flips). The volume of
:func:`nmcompile.sew.cone_volumes` is checked against OCCT's
(``BRepGProp.VolumeProperties``) and the flips against OCCT's
``BRepBuilderAPI_Sewing`` + ``ShapeFix_Shell`` (OCP as oracle only).

Measured (default options; violations = manifold seams both patches run the
same way, file orientation -> after; flips; ambiguous; two-sided):

=========================== ============ ===== ========= ==========
model                       violations   flips ambiguous two-sided
=========================== ============ ===== ========= ==========
surface_soup.iges           3 -> 0       2     0         7 (open)
race_car_nose_ansys.stp     0 -> 0       0     5 (nm)    141 (open)
bearing_surfaces_occt.iges  0 -> 0       0     0         213 (open)
propeller_shaft_bladex.iges 0 -> 0       0     0         0 (closed)
=========================== ============ ===== ========= ==========

(Before the closed-seam fix in ``sew.side_on`` the propeller showed 2
violations: two sewn circles (closed chains) recorded as running the same
way; OCCT's sewing found its shell consistent, as it is.)
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import model_path

from nmcompile.sew import SewOptions, cone_volumes, orient_patches, orientation_violations, sew
from trimming_helpers import stages

SOUPS = ["surface_soup.iges", "race_car_nose_ansys.stp", "bearing_surfaces_occt.iges", "propeller_shaft_bladex.iges"]
SOLIDS = ["filleted_part.step", "as1_assembly_pythonocc.stp",
          pytest.param("wheel_rim.step", marks=pytest.mark.slow)]

_sewn: dict = {}


def oriented(read_model, name):
    """(read result, sew groups, report) with the surfaces given, as the stage runs it."""
    if name not in _sewn:
        r, pl, *_ = stages(read_model, name)
        _sewn[name] = (r, *sew(pl, SewOptions(), r.attrs["extent_mm"], r.attrs["model_tolerance_mm"],
                               r.groups["patches"]))
    return _sewn[name]


@pytest.mark.parametrize("name", SOUPS)
def test_soups_are_oriented_consistently(read_model, name):
    r, s, rep = oriented(read_model, name)
    pa = s["patches"]
    rev0 = r.groups["patches"]["reversed"].astype(bool)
    before = orientation_violations(s, rev0)
    after = orientation_violations(s)
    o = orient_patches(s, None, r.groups["patches"])  # the corrected groups again: nothing left to flip
    print(f"{name}: violations {before} -> {after} (excluding ambiguous: {rep['orientation_violations_before']} -> "
          f"{rep['orientation_violations_after']}), flips {rep['flipped_patches']}, ambiguous "
          f"{rep['ambiguous_patches']}, two-sided {rep['two_sided_patches']}, components {rep['shell_components']} "
          f"({rep['closed_components']} closed)")
    assert rep["orientation_violations_after"] == 0
    assert orientation_violations(s, exclude=o.ambiguous) == 0
    assert not o.flip.any()
    assert np.array_equal(pa["flipped"].astype(bool), pa["reversed"].astype(bool) != rev0)
    # what is not two-sided is closed and outward
    if (~o.two_sided).any():
        assert np.all(o.volume[np.unique(o.component[~o.two_sided])] > 0)


def test_surface_soup_flips_what_disagrees(read_model):
    _, s, rep = oriented(read_model, "surface_soup.iges")
    assert rep["orientation_violations_before"] == 3 and rep["flipped_patches"] == 2
    assert rep["two_sided_patches"] == 7  # four open sheets


def test_closed_soup_faces_outward(read_model):
    """The propeller closes when sewn: one closed component, volume positive, near OCCT's solid volume."""
    r, s, rep = oriented(read_model, "propeller_shaft_bladex.iges")
    o = orient_patches(s, None, r.groups["patches"])
    assert rep["closed_components"] == 1 and rep["two_sided_patches"] == 0
    assert o.closed.all() and o.volume[0] > 0 and not o.flip.any()


@pytest.mark.parametrize("name", SOLIDS)
def test_closed_solids_keep_their_orientation(read_model, name):
    """CAD solids: consistent as read, 0 flips, nothing two-sided; their volume (measured even
    though the file's shells are trusted) is positive and OCCT's within 1 %."""
    r, s, rep = oriented(read_model, name)
    assert rep["orientation_violations_before"] == 0 and rep["flipped_patches"] == 0
    assert rep["two_sided_patches"] == 0 and rep["closed_components"] == rep["shell_components"]
    o = orient_patches(s, None, r.groups["patches"])  # every seam treated as sewn: volumes measured
    assert not o.flip.any() and np.all(o.volume > 0)
    assert np.array_equal(s["patches"]["reversed"], r.groups["patches"]["reversed"])
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    from nmcompile.cad_assembly import detect_format, load_model

    leaves = load_model(model_path(name), detect_format(model_path(name), "auto"))[0]
    total = 0.0
    for leaf in leaves:
        g = GProp_GProps()
        BRepGProp.VolumeProperties_s(leaf.shape, g)
        total += g.Mass()
    assert abs(o.volume.sum() - total) <= 0.01 * abs(total), (o.volume.sum(), total)


def _occt_flips(path, tol):
    """Per read face: OCCT's sewing (manifold mode) + ShapeFix_Shell turned it (normal at the UV box centre)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
    from OCP.BRepTools import BRepTools
    from OCP.gp import gp_Pnt, gp_Vec
    from OCP.ShapeFix import ShapeFix_Shell
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED, TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS
    from occt_oracle import TrimmedFaces
    from scipy.spatial import cKDTree

    def frames(faces):
        P, N = [], []
        for f in faces:
            u0, u1, v0, v1 = BRepTools.UVBounds_s(f)
            p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
            BRepAdaptor_Surface(f, True).D1(0.5 * (u0 + u1), 0.5 * (v0 + v1), p, du, dv)
            n = np.cross([du.X(), du.Y(), du.Z()], [dv.X(), dv.Y(), dv.Z()])
            P.append([p.X(), p.Y(), p.Z()])
            N.append(-n if f.Orientation() == TopAbs_REVERSED else n)
        return np.array(P), np.array(N)

    def explore(shape, kind, cast):
        ex, out = TopExp_Explorer(shape, kind), []
        while ex.More():
            out.append(cast(ex.Current()))
            ex.Next()
        return out

    faces = TrimmedFaces(path).faces
    sw = BRepBuilderAPI_Sewing(tol, True, True, True, False)
    for f in faces:
        sw.Add(f)
    sw.Perform()
    fixed = []
    for sh in explore(sw.SewedShape(), TopAbs_SHELL, TopoDS.Shell_s):
        fx = ShapeFix_Shell(sh)
        fx.Perform()
        fixed += explore(fx.Shell(), TopAbs_FACE, TopoDS.Face_s)
    P0, N0 = frames(faces)
    P1, N1 = frames(fixed)
    d, j = cKDTree(P1).query(P0)
    return np.einsum("ij,ij->i", N0, N1[j]) < 0, d


@pytest.mark.parametrize("name", ["race_car_nose_ansys.stp", "propeller_shaft_bladex.iges"])
def test_flips_agree_with_occt(read_model, name):
    """Ours and OCCT's flips agree up to turning a whole component (measured: race car 0 and 0,
    propeller 0 and 0)."""
    r, s, rep = oriented(read_model, name)
    occ, d = _occt_flips(model_path(name), rep["sew_tol_mm"])
    assert d.max() < 1e-2 * r.attrs["extent_mm"]  # every face found again
    ours = s["patches"]["flipped"].astype(bool)
    occ = occ[s["patches"]["face_id"]]
    comp = orient_patches(s).component
    rel = ours ^ occ
    n_rel = np.bincount(comp, rel)
    disagree = int(np.minimum(n_rel, np.bincount(comp) - n_rel).sum())
    print(f"{name}: flips ours {int(ours.sum())}, OCCT {int(occ.sum())}; disagreeing patches "
          f"(up to a whole component) {disagree}")
    assert disagree == 0


def test_cone_volumes_of_a_flipped_solid_are_negative(read_model):
    r, s, _ = oriented(read_model, "filleted_part.step")
    rev = s["patches"]["reversed"].astype(bool)
    c = np.zeros((len(rev), 3))
    v = cone_volumes(s, r.groups["patches"], rev, c)
    w = cone_volumes(s, r.groups["patches"], ~rev, c)
    assert v.sum() > 0 and np.allclose(w, -v)
