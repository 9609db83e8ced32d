"""Cutting the Seam Graph at an error: the runtime's half of the Seam Graph.

The seamgraph stage (compile time) gives every point the error at which it
disappears; ``cut`` (run time) keeps, for given errors, the points still
present and returns each patch's trim loops as polylines. The previewer and
any exporter import this module alone: it needs numpy and the Seam Graph
groups of an ``.nmpack``, nothing of the compiler.
"""

from __future__ import annotations

import numpy as np

__all__ = ["cut"]


def cut(groups: dict, e) -> dict:
    """Every patch's loops at error ``e``: one mask over flat arrays, vectorized.

    ``e`` is one error for the whole model, or one error per patch (``inf``
    skips a patch): the previewer's mixed cut, where every point takes the
    lowest error of the patches whose loops use it, so both sides of a seam
    keep the same points and no crack opens.  Inside a chain every point has
    the same patches, so each seam is cut at one error and keeps its
    Hausdorff bound; the UV simplicity proven for one error is not.

    Returns ``loop_offsets`` (CSR over the kept loops), ``loop_patch``,
    ``loop_outer``, ``loop_id`` (index in the artifact's loops), ``xyz``
    (3D points, mm), ``uv``, ``point`` (point id before collapse),
    ``incidence`` (of each point), ``root`` (point id after collapses),
    ``vanished`` (bool per patch) and ``vertices`` (distinct 3D points).
    """
    pts, lp, inc = groups["points"], groups["loops"], groups["incidences"]
    err, parent = pts["error"], pts["parent"]
    rp = lp["row_point"]
    roff = lp["row_offsets"]
    L = len(lp["patch"])
    loop_of_row = np.repeat(np.arange(L), np.diff(roff))
    e_patch = np.broadcast_to(np.asarray(e, dtype=np.float64), groups["patches"]["vanish_error"].shape)
    if np.ndim(e) == 0:
        thr = np.full(len(err), float(e))
    else:
        thr = np.full(len(err), np.inf)
        np.minimum.at(thr, rp, e_patch[lp["patch"][loop_of_row]])
    keep = (lp["row_end"] == 1) | (err[rp] > thr[rp])
    n_kept = np.bincount(loop_of_row[keep], minlength=L)
    vanished = groups["patches"]["vanish_error"] <= e_patch
    keep_loop = (n_kept >= 3) & ~vanished[lp["patch"]] & np.isfinite(e_patch[lp["patch"]])
    keep &= keep_loop[loop_of_row]
    pid = rp[keep]
    # follow collapses: a point whose error is <= its threshold sits on its parent
    root = pid.copy()
    while True:
        mv = (parent[root] >= 0) & (err[root] <= thr[root])
        if not mv.any():
            break
        root = np.where(mv, parent[root], root)
    kl = np.nonzero(keep_loop)[0]
    off = np.zeros(len(kl) + 1, np.int64)
    np.cumsum(n_kept[kl], out=off[1:])
    return dict(loop_offsets=off, loop_patch=lp["patch"][kl], loop_outer=lp["outer"][kl].astype(bool),
                loop_id=kl, xyz=pts["position"][root], uv=inc["uv"][lp["row"][keep]], point=pid,
                incidence=np.repeat(np.arange(len(inc["chain"])), np.diff(inc["uv_offsets"]))[lp["row"][keep]],
                root=root, vanished=vanished, vertices=int(len(np.unique(root))))
