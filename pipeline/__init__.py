"""nmcompile: trimmed NURBS CAD models to view-dependent LOD render assets."""

__version__ = "0.6.2"
