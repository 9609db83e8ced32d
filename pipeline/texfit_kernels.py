"""Compiled (numba) kernels of the texfit stage.

The fit and its check read the stretch grid's piecewise bilinear map on a
tensor grid of parameters (65 x 65 check samples per patch).  In numpy that
was four gathers and a weighted sum over broadcast temporaries, 0.7 ms per
call, 2 s of the laptop case's texfit; the kernel does the same arithmetic
in the same order per sample (``tests/test_texfit.py`` compares it with the
numpy ``grid_lookup``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["grid_lookup_outer"]


@njit(cache=True, error_model="numpy")
def grid_lookup_outer(grid, a, b):
    """``grid``'s bilinear map (rows i, columns j) at cell coordinates
    a (Nu,) x b (Nv,), already clipped to [0, n]: (Nu, Nv, 2)."""
    n = grid.shape[0] - 1
    Nu, Nv = a.shape[0], b.shape[0]
    out = np.empty((Nu, Nv, 2))
    for p in range(Nu):
        i = min(int(np.floor(a[p])), n - 1)
        fa = a[p] - i
        for q in range(Nv):
            j = min(int(np.floor(b[q])), n - 1)
            fb = b[q] - j
            for c in range(2):
                out[p, q, c] = ((1 - fa) * (1 - fb) * grid[i, j, c] + fa * (1 - fb) * grid[i + 1, j, c]
                                + (1 - fa) * fb * grid[i, j + 1, c] + fa * fb * grid[i + 1, j + 1, c])
    return out
