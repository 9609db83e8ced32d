"""Which instances of a pack can share one mesh: placements and prototypes for the glTF export.

A CAD assembly places one part several times (as1: 18 placed parts of 5;
the laptop case: one screw 10 times). The ``.nmpack`` stores every patch
already placed (world coordinates) and, since pack 2.2, each instance's
placement (``instances/transform``) and the first instance placing the same
part (``instances/part``). ``placements(scene)`` decides per instance:

* ``placed``: its mesh can be written in part-local coordinates with the
  placement on its node (the placement is a rotation and a translation, and
  none of its Seam Graph chains or points is shared with another instance,
  so no seam needs the world coordinates of both sides to weld);
* ``prototype``: the instance whose mesh it reuses (itself when none).
  Instance k reuses the mesh of j = ``part[k]`` when both are placed and
  their patches match one to one after the relative placement T_k T_j^-1:
  same degrees, knots, weights, domains, orientation, material, two-sided
  flag and loop count, and control points within ``tol_mm`` (the pack's
  pole grid is chord_tol / 64; the default ``tol_mm`` is chord_tol / 8).
  Then j's tessellation at a level, moved by T_k T_j^-1, is within the
  level's error + ``tol_mm`` of k's trimmed faces (rigid motions keep
  distances), and welds exactly as j's does.

Example::

    pl = placements(scene)
    pl.prototype          # (I,) int: instance whose mesh each instance draws
    pl.rotation[k], pl.translation_mm[k]   # node placement of a placed instance
    pl.patch_local(j, xyz_mm)              # world -> part-local coordinates of instance j

Contributor notes:

* The read stage's part identity (same OCCT TShape) is what makes two
  instances candidates; the geometric comparison is a safety net against a
  stage treating two copies differently (and against packs from before
  2.2, which have no placements: every instance is then its own prototype
  at the identity, the export of before).
* Mirrored placements (det < 0) are not instanced: glTF flips the winding
  for them, but the tangent frame's handedness (TANGENT.w) would then be
  wrong for the normal map in some viewers.
* OCP is never imported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from nmcompile.model import CSR_KEYS, csr_rows

__all__ = ["Placements", "patches_of_instances", "placements"]

ORTHONORMAL_TOL = 1e-9  # |R R^T - I| of a placement that counts as a rotation


@dataclass(frozen=True)
class Placements:
    """Per instance of a scene: the node placement and the mesh it draws."""

    rotation: np.ndarray  # (I, 3, 3): R of the placement (identity where not placed)
    translation_mm: np.ndarray  # (I, 3)
    placed: np.ndarray  # (I,) bool: the mesh is in part-local coordinates, the node carries R, t
    prototype: np.ndarray  # (I,) int: the instance whose mesh this one draws

    def patch_local(self, k: int, xyz: np.ndarray) -> np.ndarray:
        """World points (n, 3) of instance k in its part-local frame (unchanged if not placed)."""
        if not self.placed[k]:
            return xyz
        return (xyz - self.translation_mm[k]) @ self.rotation[k]

    def vector_local(self, k: int, v: np.ndarray) -> np.ndarray:
        """World directions (n, 3) of instance k in its part-local frame."""
        return v @ self.rotation[k] if self.placed[k] else v


def _shared_instances(seam: dict, patch_instance: np.ndarray, n_inst: int) -> np.ndarray:
    """(I,) bool: instances with a Seam Graph chain or point shared with another instance."""
    inc, ch, pts = seam["incidences"], seam["chains"], seam["points"]
    shared = np.zeros(n_inst, bool)
    n_chains = len(ch["point_offsets"]) - 1
    if n_chains <= 0 or not len(inc["chain"]):
        return shared
    ci = np.asarray(inc["chain"], np.int64)
    ii = patch_instance[np.asarray(inc["patch"], np.int64)]
    lo = np.full(n_chains, n_inst, np.int64)
    hi = np.full(n_chains, -1, np.int64)
    np.minimum.at(lo, ci, ii)
    np.maximum.at(hi, ci, ii)
    mixed = (hi >= 0) & (lo != hi)
    shared[lo[mixed]] = shared[hi[mixed]] = True
    # points: every chain's instance on each of its points, and each graph vertex's parent
    off = np.asarray(ch["point_offsets"], np.int64)
    pid = np.asarray(ch["point"], np.int64)
    pinst = np.repeat(np.where(hi >= 0, lo, -1), np.diff(off))
    n_pts = len(pts["parent"])
    plo = np.full(n_pts, n_inst, np.int64)
    phi = np.full(n_pts, -1, np.int64)
    keep = pinst >= 0
    np.minimum.at(plo, pid[keep], pinst[keep])
    np.maximum.at(phi, pid[keep], pinst[keep])
    mixed = (phi >= 0) & (plo != phi)
    shared[plo[mixed]] = shared[phi[mixed]] = True
    # a graph vertex that collapses onto a point of another instance joins the two
    par = np.asarray(pts["parent"], np.int64)
    child = np.nonzero((par >= 0) & (phi >= 0))[0]
    child = child[phi[par[child]] >= 0]
    mixed = child[(plo[child] != plo[par[child]]) | (phi[child] != phi[par[child]])]
    shared[plo[mixed]] = shared[plo[par[mixed]]] = True
    return shared


def patches_of_instances(inst: np.ndarray, n_inst: int) -> list[np.ndarray]:
    """Per instance, its patch ids in ascending order (``inst``: each patch's instance), one sort."""
    order = np.argsort(inst, kind="stable")
    return np.split(order, np.searchsorted(inst[order], np.arange(1, n_inst)))


def _csr(patches, key: str, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lengths, concatenated values) of the CSR rows ``idx`` of a patches dataset."""
    values, off = csr_rows(patches[key], patches[CSR_KEYS[key]], idx)
    return np.diff(off), values


def _same_part(scene, a: np.ndarray, b: np.ndarray, M: np.ndarray, tol_mm: float) -> bool:
    """Patches ``a`` (of instance j) moved by M (3x4) match patches ``b`` (of instance k)."""
    if len(a) != len(b):
        return False
    p = scene.patches
    for key in ("degree_u", "degree_v", "n_poles_u", "n_poles_v", "reversed", "material"):
        if not np.array_equal(np.asarray(p[key])[a], np.asarray(p[key])[b]):
            return False
    if not np.array_equal(np.asarray(scene.two_sided)[a], np.asarray(scene.two_sided)[b]):
        return False
    dom_a, dom_b = np.asarray(p["domain"])[a], np.asarray(p["domain"])[b]
    if not np.allclose(dom_a, dom_b, rtol=1e-9, atol=1e-12):
        return False
    lo = np.asarray(scene.seam["patches"]["loop_offsets"], np.int64)
    if not np.array_equal(np.diff(lo)[a], np.diff(lo)[b]):
        return False
    for key in ("knots_u", "knots_v", "weights"):
        (na, xa), (nb, xb) = _csr(p, key, a), _csr(p, key, b)
        if not (np.array_equal(na, nb) and np.allclose(xa, xb, rtol=1e-6, atol=1e-12)):
            return False
    (na, ca), (nb, cb) = _csr(p, "control_points", a), _csr(p, "control_points", b)
    if not np.array_equal(na, nb):
        return False
    ca, cb = ca.astype(np.float64), cb.astype(np.float64)
    moved = ca[:, :3] @ M[:, :3].T + M[:, 3]
    return bool(np.abs(moved - cb[:, :3]).max(initial=0.0) <= tol_mm)


def placements(scene, instancing: bool = True, tol_mm: float | None = None) -> Placements:
    """Placements and prototypes of ``scene``'s instances (see the module docstring);
    ``instancing=False``: every instance its own prototype (placements still applied)."""
    P = scene.n_patches
    inst = np.asarray(scene.patches["instance"], np.int64)
    n_inst = max(len(scene.instance_transforms), int(inst.max()) + 1 if P else 0)
    T = np.zeros((n_inst, 3, 4))
    T[:, :, :3] = np.eye(3)
    T[:len(scene.instance_transforms)] = scene.instance_transforms
    part = np.arange(n_inst)
    part[:len(scene.instance_parts)] = scene.instance_parts
    R, t = T[:, :, :3], T[:, :, 3]
    with np.errstate(invalid="ignore"):
        rigid = (np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) <= ORTHONORMAL_TOL) \
            & (np.linalg.det(R) > 0) & np.isfinite(T).all(axis=(1, 2))
    placed = rigid & ~_shared_instances(scene.seam, inst, n_inst)
    R = np.where(placed[:, None, None], R, np.eye(3))
    t = np.where(placed[:, None], t, 0.0)
    proto = np.arange(n_inst)
    if instancing:
        tol = float(scene.attrs.get("chord_tol_mm", 0.0)) / 8 if tol_mm is None else float(tol_mm)
        by_inst = patches_of_instances(inst, n_inst)
        for k in range(n_inst):
            j = int(part[k])
            if j == k or not (0 <= j < k) or not (placed[j] and placed[k]) or proto[j] != j:
                continue
            M = np.zeros((3, 4))
            M[:, :3] = R[k] @ R[j].T
            M[:, 3] = t[k] - M[:, :3] @ t[j]
            if _same_part(scene, by_inst[j], by_inst[k], M, tol):
                proto[k] = j
    return Placements(rotation=R, translation_mm=t, placed=placed, prototype=proto)
