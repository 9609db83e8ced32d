"""nmcompile: trimmed NURBS CAD models to view-dependent LOD render assets."""

__version__ = "0.7.3"

# before anything imports numpy: the same arithmetic on every x86-64 machine (cpu_profile)
from . import cpu_profile as _cpu_profile  # noqa: E402

_cpu_profile.apply()
