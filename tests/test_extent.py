"""The model's size is measured on its trimmed faces, not on their control points.

OCP is the oracle here: the box of a fine ``BRepMesh`` triangulation of the
shape OCCT reads (``BRepBndLib.Add_s`` with ``useTriangulation``: the mesh
nodes lie on the trimmed faces). The read stage's ``bbox_mm`` and
``extent_mm`` must agree with it, while OCCT's own box without the mesh
(which follows control points) may be far larger: 2.9x on tail_section.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import model_path

from nmcompile.scale import model_extent


def _occt_shape(path):
    from OCP.IGESControl import IGESControl_Reader
    from OCP.STEPControl import STEPControl_Reader

    rd = IGESControl_Reader() if path.suffix.lower() in (".igs", ".iges") else STEPControl_Reader()
    rd.ReadFile(str(path))
    rd.TransferRoots()
    return rd.OneShape()


def _box(shape, use_triangulation):
    from OCP.Bnd import Bnd_Box
    from OCP.BRepBndLib import BRepBndLib

    box = Bnd_Box()
    BRepBndLib.Add_s(shape, box, use_triangulation)
    x0, y0, z0, x1, y1, z1 = box.Get()
    return np.array([[x0, y0, z0], [x1, y1, z1]])


def oracle_boxes(path):
    """(box of a fine BRepMesh of the trimmed faces, OCCT's control-point box) in mm."""
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.BRepTools import BRepTools

    shape = _occt_shape(path)
    control = _box(shape, False)
    BRepTools.Clean_s(shape)
    # deflection relative to the trimmed size (the control box can be 3x too large)
    BRepMesh_IncrementalMesh(shape, 2e-4 * float(np.linalg.norm(np.subtract(*control))), False, 0.1, True)
    return _box(shape, True), control


def _check(read_model, name, rel):
    r = read_model(name)
    ours = np.array(r.attrs["bbox_mm"])
    mesh, control = oracle_boxes(model_path(name))
    d_mesh = float(np.linalg.norm(mesh[1] - mesh[0]))
    assert r.attrs["extent_mm"] == pytest.approx(model_extent(ours), rel=1e-12)  # one measure, recorded once
    assert r.attrs["extent_mm"] == pytest.approx(d_mesh, rel=rel), (ours.tolist(), mesh.tolist())
    # every face of the box, not only the diagonal
    assert np.abs(ours - mesh).max() <= rel * d_mesh, (ours.tolist(), mesh.tolist())
    # (OCCT's box without the mesh is no bound either way: on wheel_rim its z max is 105.86 mm
    # where the faces reach 106.5 mm, while x and y stick out 20 mm.)
    return ours, mesh, control


@pytest.mark.slow
def test_tail_section_extent_follows_the_geometry(read_model):
    ours, mesh, control = _check(read_model, "tail_section_asm_analysissitus.stp", 0.02)
    # OCCT's box follows control points: z +-1079 mm against +-164 mm of faces
    assert np.linalg.norm(control[1] - control[0]) > 2.5 * np.linalg.norm(ours[1] - ours[0])
    assert ours[1, 2] == pytest.approx(163.55, abs=0.5) and ours[0, 2] == pytest.approx(-163.55, abs=0.5)


@pytest.mark.parametrize("name", ["wheel_rim.step", "race_car_nose_ansys.stp", "as1_assembly_pythonocc.stp"])
def test_extent_follows_the_geometry(read_model, name):
    """A solid (whose torus control points stick out), a soup, an assembly with placements."""
    _check(read_model, name, 0.01)


@pytest.mark.parametrize("name", ["car_body.step", "wheel_rim.step", "race_car_nose_ansys.stp"])
def test_patches_inside_the_box_are_skipped_without_changing_it(read_model, name, monkeypatch):
    """trimmed_bbox skips a patch whose control points lie inside the box found so far (the
    convex hull bounds the surface): the box is the same bits as with every patch measured."""
    from nmcompile import scale
    from nmcompile.model import ReadModel

    groups = read_model(name).groups
    measured = []

    real_surface = ReadModel.surface
    monkeypatch.setattr(ReadModel, "surface", lambda self, i: measured.append(i) or real_surface(self, i))
    fast = scale.trimmed_bbox(groups)
    skipped = len(groups["patches"]["face_id"]) - len(measured)

    def every_patch(patches, n):
        order, lo, hi, margin = real_hulls(patches, n)
        return np.arange(n), np.full_like(lo, -np.inf), np.full_like(hi, np.inf), margin

    real_hulls = scale._hull_boxes
    monkeypatch.setattr(scale, "_hull_boxes", every_patch)
    measured.clear()
    full = scale.trimmed_bbox(groups)
    assert len(measured) == len(groups["patches"]["face_id"])
    assert fast == full
    assert skipped > 0.3 * len(measured)  # the skip works (car body 1,008 patches: most are inside)
