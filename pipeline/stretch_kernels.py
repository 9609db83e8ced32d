"""Compiled (numba) kernels of the stretch stage's edge signal.

The edge signal is a sum of angles between neighbouring unit normals: the
car body's stage measures 9.6 million of them.  In numpy each angle
took eight whole-array passes (a - b, a + b, two squares, two sums, two
square roots, arctan2, degrees) over temporaries of the grid's size; these
kernels make one pass per angle.  They keep the numpy expressions' bits
except for atan2: ``np.linalg.norm`` of a row of 3 adds the squares left to
right, ``np.degrees`` multiplies by the constant 180 / pi, and atan2 is the
C library's, where numpy's ``arctan2`` is the CPU's (SVML on AVX-512
machines: 8 % of random arguments 1 ulp off libm's), so the edge signal
is the same bits on machines of either kind (given the same C library:
glibc picks among its own variants by CPU too) (tests/test_stretch.py).

Contributor notes: the angles stay separate from the sums over an edge's
substeps, which numpy adds in an order that depends on the axis (rows one
after another along an outer axis, eight partial sums along the last one);
the sums cost a tenth of the angles and keep numpy's order by staying numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["normal_angles", "bend_angles"]

_DEGREES = 180.0 / np.pi


@njit(cache=True, error_model="numpy", inline="always")
def _angle(a0, a1, a2, b0, b1, b2):
    d0, d1, d2 = a0 - b0, a1 - b1, a2 - b2
    s0, s1, s2 = a0 + b0, a1 + b1, a2 + b2
    nd = np.sqrt((d0 * d0 + d1 * d1) + d2 * d2)
    ns = np.sqrt((s0 * s0 + s1 * s1) + s2 * s2)
    return (2.0 * np.arctan2(nd, ns)) * _DEGREES


@njit(cache=True, error_model="numpy")
def normal_angles(a, b):
    """Angles (degrees) between the unit vectors of the rows of a and b
    (N, 3): 2 atan2(|a - b|, |a + b|), stable for small and large angles."""
    n = a.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = _angle(a[i, 0], a[i, 1], a[i, 2], b[i, 0], b[i, 1], b[i, 2])
    return out


@njit(cache=True, error_model="numpy")
def bend_angles(a, c, b):
    """Per row: the angle (degrees) between c and the normalized mean of a
    and b, (a + b) / max(|a + b|, 1e-300) (a NaN length stays NaN, as in
    ``np.maximum``)."""
    n = a.shape[0]
    out = np.empty(n)
    for i in range(n):
        h0, h1, h2 = a[i, 0] + b[i, 0], a[i, 1] + b[i, 1], a[i, 2] + b[i, 2]
        nh = np.sqrt((h0 * h0 + h1 * h1) + h2 * h2)
        if nh < 1e-300:
            nh = 1e-300
        out[i] = _angle(c[i, 0], c[i, 1], c[i, 2], h0 / nh, h1 / nh, h2 / nh)
    return out
