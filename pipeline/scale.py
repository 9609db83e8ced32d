"""The model's size, measured once, behind every relative length option.

The read stage records ``extent_mm`` (``model_extent`` of what it read);
every relative option (``chord_tol = "1e-4x"``, ``sew_tol``, ``max_error``)
resolves against that one number with ``resolve_length``. There is no
fallback: a stage that needs the extent and has none is a bug upstream.

Example::

    extent = model_extent(bbox_mm)                       # 730.9 mm
    resolve_length("1e-4x", extent, "polyline", "chord_tol")   # 0.0731 mm
    resolve_length(0.05, extent, "polyline", "chord_tol")      # 0.05 mm

Contributor notes: today the extent is the diagonal of the bounding box
OCCT reports for the read shapes (``BRepBndLib``). On models whose box
follows control points far outside the geometry it is too large (the
geometry issue measures it on the geometry); that change belongs in
``model_extent`` and in the read stage's call of it, nowhere else.
"""

from __future__ import annotations

import numpy as np

from .errors import OptionsError

__all__ = ["model_extent", "parse_length", "resolve_length"]


def model_extent(bbox_mm) -> float:
    """The size of a model: its bounding-box diagonal in mm (1.0 for an empty box)."""
    b = np.asarray(bbox_mm, dtype=np.float64).reshape(2, 3)
    d = float(np.linalg.norm(b[1] - b[0]))
    return d if np.isfinite(d) and d > 0 else 1.0


def parse_length(value, stage: str, name: str) -> tuple[float, bool]:
    """``"1e-4x"`` -> (1e-4, relative=True); ``0.01`` or ``"0.01"`` -> (0.01, False)."""
    text = str(value).strip().lower()
    rel = text.endswith("x")
    try:
        x = float(text[:-1] if rel else text)
    except ValueError:
        raise OptionsError(f"{stage}: {name} must be a number of mm or a multiple of the model's extent "
                           f"like '1e-4x', not {value!r}") from None
    if not np.isfinite(x) or x <= 0:
        raise OptionsError(f"{stage}: {name} must be > 0, not {value!r}")
    return x, rel


def resolve_length(value, extent_mm: float, stage: str, name: str) -> float:
    """A length option in mm: absolute as given, relative times the model's extent."""
    x, rel = parse_length(value, stage, name)
    return x * float(extent_mm) if rel else x
