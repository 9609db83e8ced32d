"""Compiled (numba) kernels of the pack stage: the bounding sphere of every trimmed patch.

* ``restriction``: the matrix taking a B-spline's poles to those of its
  piece over [a, b], refined (knot insertion by the Oslo algorithm), whose
  convex hull holds the curve there (``pack._restriction``, ``pack.bounding_spheres``).
* ``sub_patch_spheres``: per patch, the poles of the sub-patch over its trim
  box (the u and v restrictions applied to the net), with the loop points
  added, and the sphere around them: every patch in one call, where a loop
  over patches cost about 0.3 ms of numpy calls each (laptop case: 0.6 s).

Contributor notes: the recurrences are numpy's ``pack._restriction`` of
0.7.1, operation for operation (no ``fastmath``: the same products and
sums, unfused). The sub-patch net's sums run in index order, where 0.7.1's
``np.tensordot`` left the order to BLAS (whose kernels differ by CPU type):
the float64 spheres moved in the last bits (wheel rim: 77 of 239 patches,
at most 5.7e-14 mm), and after their rounding up to float32
(``pack_codec.round_up_spheres``) the packs of the wheel rim, the tail
section and the propeller changed by one byte each (0.7.2); the other 12
development and sample models' packs are the same bytes. Tried first: the
per-patch loop with its ``tensordot`` kept (bits kept, most of the time
kept too).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["restriction", "sub_patch_spheres"]


@njit(cache=True, error_model="numpy")
def restriction(U, p, a, b, refine):
    """(k, n) matrix taking the n poles of a degree-p B-spline on knots U to the k poles of its
    piece over [a, b] with a and b at multiplicity p and ``refine - 1`` even knots between them
    (see ``pack._restriction``)."""
    t = np.empty(refine + 1)
    step = (b - a) / refine
    for i in range(refine + 1):
        t[i] = (i * step + a) if step != 0 else ((i / refine) * (b - a) + a)
    t[0], t[refine] = a, b
    extra = 0
    adds = np.zeros(refine + 1, np.int64)
    for i in range(refine + 1):
        want = p if (i == 0 or i == refine) else 1
        have = 0
        for x in U:
            if x == t[i]:
                have += 1
        adds[i] = max(want - have, 0)
        extra += adds[i]
    tau = np.empty(U.shape[0] + extra)
    tau[:U.shape[0]] = U
    at = U.shape[0]
    for i in range(refine + 1):
        for _ in range(adds[i]):
            tau[at] = t[i]
            at += 1
    tau.sort()
    ka = np.searchsorted(tau, a, side="right") - 1
    kb = np.searchsorted(tau, b, side="left") - 1
    m = tau.shape[0] - p - 1
    ncol = U.shape[0] - 1
    A = np.zeros((m, ncol))
    for r in range(m):
        for j in range(ncol):
            if U[j] <= tau[r] and tau[r] < U[j + 1]:
                A[r, j] = 1.0
    for k in range(1, p + 1):
        B = np.empty((m, ncol - k))
        for r in range(m):
            x = tau[k + r]
            for j in range(ncol - k):
                d1 = U[j + k] - U[j]
                d2 = U[j + k + 1] - U[j + 1]
                w1 = (x - U[j]) / d1 if d1 > 0 else 0.0
                w2 = (U[j + k + 1] - x) / d2 if d2 > 0 else 0.0
                B[r, j] = w1 * A[r, j] + w2 * A[r, j + 1]
        A = B
    return A[ka - p:kb + 1].copy()


@njit(cache=True, error_model="numpy")
def sub_patch_spheres(pu, pv, nu, nv, ku, kuo, kv, kvo, Pw, po, which, lo, hi, xyz, xoff, refine, margin):
    """(G, 4) centre and radius around the sub-patch net of patch ``which[g]`` over the box
    ``lo[g]``-``hi[g]`` and the points ``xyz[xoff[g]:xoff[g+1]]``, grown by ``margin`` of the
    radius (CSR patches as in ``nurbs_kernels.csr_surface_derivs_grids``)."""
    G = which.shape[0]
    out = np.empty((G, 4))
    for g in range(G):
        i = which[g]
        Au = restriction(ku[kuo[i]:kuo[i + 1]], pu[i], lo[g, 0], hi[g, 0], refine)
        Av = restriction(kv[kvo[i]:kvo[i + 1]], pv[i], lo[g, 1], hi[g, 1], refine)
        net = Pw[po[i]:po[i + 1]].reshape(nu[i], nv[i], 4)
        ka, kb = Au.shape[0], Av.shape[0]
        R = np.zeros((ka, nv[i], 4))  # the u restriction applied
        for a in range(ka):
            for s in range(nu[i]):
                f = Au[a, s]
                if f != 0.0:
                    for j in range(nv[i]):
                        for c in range(4):
                            R[a, j, c] += f * net[s, j, c]
        n = ka * kb + xoff[g + 1] - xoff[g]
        X = np.empty((n, 3))
        q = 0
        for b in range(kb):
            for a in range(ka):
                h = np.zeros(4)
                for j in range(nv[i]):
                    f = Av[b, j]
                    if f != 0.0:
                        for c in range(4):
                            h[c] += f * R[a, j, c]
                for c in range(3):
                    X[q, c] = h[c] / h[3]
                q += 1
        for r in range(xoff[g], xoff[g + 1]):
            for c in range(3):
                X[q, c] = xyz[r, c]
            q += 1
        for c in range(3):
            out[g, c] = 0.5 * (X[:, c].min() + X[:, c].max())
        r2 = 0.0
        for r in range(n):
            d0, d1, d2 = X[r, 0] - out[g, 0], X[r, 1] - out[g, 1], X[r, 2] - out[g, 2]
            d = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if d > r2:
                r2 = d
        out[g, 3] = r2 * (1 + margin)
    return out
