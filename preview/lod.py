"""One frame of view-dependent LOD: errors, the Seam Graph cut, culling, re-tessellation.

``Lod.frame(camera)`` runs steps 1-4 of a frame and returns the visible
patches' meshes and the frame's statistics:

1. the error every patch may have (``view.view_errors``) at its nearest
   visible point (``nearest.nearest_visible``), relaxed by sin(alpha) for
   normal-mapped shading;
2. the Seam Graph cut where every point takes the lowest error of its
   visible patches (``seamcut.cut`` with one error per patch);
3. frustum and normal-cone culling (in 1);
4. re-tessellation of the patches whose triangulation left its valid range
   ``[measured error, hysteresis x target]``, most urgent first, within the
   budgets of new and updated triangles; a patch whose seams changed (a
   neighbour moved to another error, or appeared) is re-triangulated too,
   and counts against the budget.

Crack-freeness does not depend on the budget: every drawn patch is
triangulated against the current cut, whose points both sides share. The
frame's meshes go out without fins (``tessellate.cancel_fins``: two
patches' triangles on the same three Seam Graph points), ``stats["fins"]``
counting the triangles dropped.

Budgets: a patch that is visible and has no triangulation yet is always
tessellated (a hole is worse than a late frame), and so is every patch whose
seams changed (``forced_triangles``, outside the budgets); the optional
updates (too coarse, then too fine, most urgent first) are taken while the
triangles they add, their neighbours' included, stay within the budget.
They are chosen as one batch by predicted triangles and cut once; a batch
that breaks a budget is halved and cut again, keeping the meshes already
made (``stats["cuts"]``: 2 in a typical frame).  A cut and a key check per
candidate, as before, cost 560-660 ms of CPU per frame on the car body's
approaching orbit at 1024x768; the batch 53 ms, with the same triangles.
The first frame is the load: no budget.

Example::

    lod = Lod(scene, LodOptions(pixel_error=0.67, normal_mapped=True))
    meshes, stats = lod.frame(camera)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from nmcompile.errors import OptionsError
from nmcompile.seamcut import cut

from .nearest import nearest_visible
from .tessellate import PatchMesh, TessellateOptions, cancel_fins, tessellate_many
from .view import Camera, view_errors


MIN_PIXEL_ERROR = 0.01
MAX_PIXEL_ERROR = 1e4


@dataclass(frozen=True)
class LodOptions:
    """Options of the LOD.

    pixel_error: screen-space tolerance, pixels (the paper's 0.67), at least
        MIN_PIXEL_ERROR: far below a pixel nothing changes on screen while
        the triangles grow as 1/pixel_error (1e-9 grew to 10.7 GB).
    normal_mapped: shading reads normals from the normal map, so the visible
        error is the geometric error times sin(alpha).
    budget_new / budget_updated: triangles per frame for patches entering
        the view / re-tessellated ones (the paper: 1,000 and 10,000); None:
        unlimited.
    hysteresis: a triangulation made for error e stays valid while the
        wanted error is below hysteresis * e (and above its measured error).
    min_sin: floor of sin(alpha) (see ``view``).
    """

    pixel_error: float = 0.67
    normal_mapped: bool = True
    budget_new: int | None = None
    budget_updated: int | None = None
    hysteresis: float = 2.0
    min_sin: float = 0.1
    tessellate: TessellateOptions = field(default_factory=TessellateOptions)

    def validate(self) -> None:
        if not (MIN_PIXEL_ERROR <= self.pixel_error <= MAX_PIXEL_ERROR):
            raise OptionsError(f"preview: --pixel-error {self.pixel_error!r} must be between {MIN_PIXEL_ERROR} "
                               f"and {MAX_PIXEL_ERROR} pixels")
        for b in (self.budget_new, self.budget_updated):
            if b is not None and b < 0:
                raise OptionsError("preview: budgets must be >= 0 triangles")
        if not (self.hysteresis >= 1):
            raise OptionsError("preview: hysteresis must be >= 1")
        if not (0 < self.min_sin <= 1):
            raise OptionsError("preview: min_sin must be in (0, 1]")
        self.tessellate.validate()


def tessellate_cut(scene, errors, options: TessellateOptions = TessellateOptions()) -> tuple[dict, dict]:
    """Every patch with a finite error tessellated against ONE Seam Graph cut
    at those errors (one error in mm per patch, ``inf`` skips a patch; or one
    error for all): no camera, no culling, no budget. The mesh of a closed
    solid welds by position into a closed surface whatever the errors.
    Returns ({patch: PatchMesh}, the cut); fins are cancelled per instance
    (``tessellate.cancel_fins``), ``cut["fins"]`` counting the triangles."""
    options.validate()
    e = np.broadcast_to(np.asarray(errors, dtype=np.float64), (scene.n_patches,))
    cu = cut(scene.seam, errors)
    first, last = _patch_loops(cu, scene.n_patches)
    meshes = _tessellate_patches(scene, cu, first, last, np.nonzero(last > first)[0], e, options)
    meshes, cu["fins"] = cancel_fins(meshes, scene.patches["instance"])
    return meshes, cu


def _patch_loops(cu, n_patches):
    """Patch i's loops in a cut are ``first[i]`` to ``last[i] - 1``."""
    lp = cu["loop_patch"]
    return (np.searchsorted(lp, np.arange(n_patches), side="left"),
            np.searchsorted(lp, np.arange(n_patches), side="right"))


def _tessellate_patches(scene, cu, first, last, patches, errors, options) -> dict:
    """{patch: PatchMesh} for ``patches`` against the cut, in one
    ``tessellate_many`` call (a call per patch costs more than the
    tessellation of a small patch)."""
    patches = [int(i) for i in patches]
    if not patches:
        return {}
    meshes = tessellate_many([scene.geometry[i] for i in patches], [scene.texture[i] for i in patches],
                             cu["uv"], cu["loop_offsets"], np.column_stack([first[patches], last[patches]]),
                             cu["xyz"], cu["root"], np.asarray(errors, dtype=np.float64)[patches], options)
    return dict(zip(patches, meshes))


class Lod:
    """LOD state across frames: the triangulation of each patch and its key."""

    def __init__(self, scene, options: LodOptions = LodOptions()):
        options.validate()
        self.scene = scene
        self.o = options
        P = scene.n_patches
        self.applied = np.full(P, np.inf)  # error each triangulation was made for
        self.meshes: dict[int, PatchMesh] = {}
        self.keys: dict[int, tuple] = {}
        self.frame_index = 0
        self.cuts = 0  # Seam Graph cuts computed, all frames
        self._finless: dict[int, tuple] = {}  # patch: (its mesh, that mesh without fins)

    # -- the cut and per-patch boundaries ---------------------------------
    def _cut(self, visible):
        self.cuts += 1
        e = np.where(visible, self.applied, np.inf)
        cu = cut(self.scene.seam, e)
        return (cu, *_patch_loops(cu, self.scene.n_patches))

    def _boundary(self, cu, first, last, i):
        a, b = int(first[i]), int(last[i])
        off = cu["loop_offsets"]
        lo, hi = int(off[a]), int(off[b])
        return (lo, hi, off[a:b + 1] - lo)

    def _key(self, cu, first, last, i):
        lo, hi, loff = self._boundary(cu, first, last, i)
        return (float(self.applied[i]), cu["root"][lo:hi].tobytes(), loff.tobytes())

    def _tessellate(self, cu, first, last, patches) -> dict:
        return _tessellate_patches(self.scene, cu, first, last, patches, self.applied, self.o.tessellate)

    def _refresh(self, cu, first, last, visible, tried=None):
        """Re-triangulate visible patches whose key changed; returns {patch: (key, mesh)}.
        ``tried`` ({(patch, key): mesh}) keeps this frame's trial meshes: a
        patch whose key comes back is not triangulated twice."""
        out, todo = {}, []
        for i in np.nonzero(visible)[0]:
            i = int(i)
            k = self._key(cu, first, last, i)
            if self.keys.get(i) != k:
                m = tried.get((i, k)) if tried is not None else None
                if m is None:
                    todo.append((i, k))
                else:
                    out[i] = (k, m)
        made = self._tessellate(cu, first, last, [i for i, _ in todo])
        for i, k in todo:
            out[i] = (k, made[i])
            if tried is not None:
                tried[(i, k)] = made[i]
        return out

    # -- one frame ---------------------------------------------------------
    def frame(self, cam: Camera):
        t0 = time.perf_counter()
        cuts0 = self.cuts
        s = self.scene
        o = self.o
        vt = view_errors(cam, s.spheres, s.cones, s.two_sided, o.pixel_error, o.normal_mapped, o.min_sin,
                         nearest=nearest_visible(cam, s.proxy))
        visible = vt.visible
        # no finer than the Seam Graph's own chords: the seams cannot follow,
        # and a close-up would otherwise ask a patch for ~0 mm (unbounded triangles)
        desired = np.maximum(vt.error, float(s.attrs.get("chord_tol_mm", 0.0)))
        t1 = time.perf_counter()
        first_frame = self.frame_index == 0
        had = np.array([i in self.meshes for i in range(s.n_patches)], bool)
        measured = np.array([self.meshes[i].error if i in self.meshes else np.inf for i in range(s.n_patches)])
        missing = visible & ~np.isfinite(self.applied)
        coarse = visible & np.isfinite(self.applied) & (measured > desired)
        fine = visible & np.isfinite(self.applied) & ~coarse & (desired > o.hysteresis * self.applied)
        # mandatory: patches with no triangulation yet
        self.applied[missing] = desired[missing]
        budgeted = not first_frame and (o.budget_new is not None or o.budget_updated is not None)
        stats = dict(frame=self.frame_index, visible=int(visible.sum()), frustum_culled=vt.frustum_culled,
                     backface_culled=vt.backface_culled, new_triangles=0, updated_triangles=0,
                     forced_triangles=0, retessellated=0, deferred=0)
        if not budgeted:
            self.applied[coarse | fine] = desired[coarse | fine]
            cu, first, last = self._cut(visible)
            t2 = time.perf_counter()
            done = self._refresh(cu, first, last, visible)
            self._commit(done, had, stats)
        else:
            cu, first, last = self._cut(visible)
            done = self._refresh(cu, first, last, visible)  # mandatory work
            self._commit(done, had, stats, forced=True)
            t2 = time.perf_counter()
            with np.errstate(invalid="ignore", divide="ignore"):  # culled patches: inf / inf, never chosen
                urgency = np.where(coarse, measured / desired, np.where(fine, desired / (o.hysteresis * self.applied), 0))
            order = np.argsort(-(urgency + coarse * 1e6), kind="stable")
            cand = order[(coarse | fine)[order]].astype(np.int64)
            bn = np.inf if o.budget_new is None else o.budget_new
            bu = np.inf if o.budget_updated is None else o.budget_updated
            # one batch of updates, chosen by predicted triangles (a curved
            # patch's triangles grow as 1/error), then one cut for all of
            # them; a batch whose real triangles, neighbours' included, break
            # a budget is cut back to its most urgent part and re-cut (meshes
            # already made this frame are kept by key)
            now = np.array([len(self.meshes[i].triangles) if i in self.meshes else 0 for i in cand], float)
            pred = now * np.clip(self.applied[cand] / desired[cand], 1 / 16, 16)
            pred_upd = np.cumsum(np.where(had[cand], pred, 0))
            pred_new = np.cumsum(np.where(had[cand], 0, pred))
            room_n = bn - stats["new_triangles"]
            room_u = bu - stats["updated_triangles"]
            n = int(np.searchsorted(~((pred_new <= room_n) & (pred_upd <= room_u)), True))  # prefix that fits
            n = max(n, min(1, len(cand)))
            tried = {}
            old = self.applied.copy()
            while n > 0:
                self.applied[:] = old
                self.applied[cand[:n]] = desired[cand[:n]]
                cu2, f2, l2 = self._cut(visible)
                trial = self._refresh(cu2, f2, l2, visible, tried)
                add_new = sum(len(m.triangles) for j, (k, m) in trial.items() if not had[j])
                add_upd = sum(len(m.triangles) for j, (k, m) in trial.items() if had[j])
                if add_new <= room_n and add_upd <= room_u:
                    self._commit(trial, had, stats)
                    cu, first, last = cu2, f2, l2
                    break
                n //= 2
            if n == 0:
                self.applied[:] = old
            stats["deferred"] = int(len(cand) - n)
        t3 = time.perf_counter()
        meshes, fins = self._without_fins({int(i): self.meshes[int(i)] for i in np.nonzero(visible)[0]
                                           if int(i) in self.meshes})
        tri = sum(len(m.triangles) for m in meshes.values())
        vis_err = [m.error / vt.pixel_size[i] * vt.sin_alpha[i] for i, m in meshes.items() if len(m.triangles)]
        # the patches whose measured error is above what they were made for,
        # worst first, with the reason (``PatchMesh.short_of_target``): the frame names them
        over = sorted((i for i, m in meshes.items() if len(m.triangles) and m.error > m.target),
                      key=lambda i: -meshes[i].error / meshes[i].target)
        stats.update(triangles=int(tri), vertices=int(sum(len(m.xyz) for m in meshes.values())),
                     seam_vertices=int(cu["vertices"]),
                     max_error_px=float(max(vis_err)) if vis_err else 0.0,
                     mean_error_px=float(np.mean(vis_err)) if vis_err else 0.0,
                     over_target=[(int(i), round(meshes[i].error / meshes[i].target, 3),
                                   meshes[i].short_of_target) for i in over],
                     cuts=self.cuts - cuts0, fins=fins,
                     ms_view=(t1 - t0) * 1e3, ms_cut=(t2 - t1) * 1e3, ms_tessellate=(t3 - t2) * 1e3)
        self.frame_index += 1
        return meshes, stats

    def _without_fins(self, meshes):
        """``cancel_fins`` over the frame's meshes; a patch whose mesh and fins
        are as last frame keeps last frame's copy (the renderer caches by mesh)."""
        out, n = cancel_fins(meshes, self.scene.patches["instance"])
        for i, m in out.items():
            if m is not meshes[i]:
                hit = self._finless.get(i)
                if hit is not None and hit[0] is meshes[i] and np.array_equal(hit[1].triangles, m.triangles):
                    out[i] = hit[1]
                else:
                    self._finless[i] = (meshes[i], m)
        return out, n

    def _commit(self, done, had, stats, forced=False):
        for i, (k, m) in done.items():
            self.meshes[i] = m
            self.keys[i] = k
            if forced:
                stats["forced_triangles"] += len(m.triangles)
            elif had[i]:
                stats["updated_triangles"] += len(m.triangles)
            else:
                stats["new_triangles"] += len(m.triangles)
            stats["retessellated"] += 1
