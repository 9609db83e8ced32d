"""Stage 1, read: a STEP / IGES / BREP model to B-spline patches and their trims.

Example::

    from nmcompile.read import read, ReadOptions
    result = read("model.step", ReadOptions(strict=False))
    result.groups["patches"]["degree_u"]     # one entry per patch
    result.skipped                            # [(face_id, instance, reason)]

What it produces (layout: ``schemas/nmcompile.read-1.2.json``):

- every face of every placed instance becomes a patch: degrees, full knot
  vectors, homogeneous poles (w*x, w*y, w*z, w), the rational flag, the face
  orientation and its parameter domain;
- its trimming loops (outer first) as ordered edge uses, each with its pcurve
  as a 2D B-spline in the same parameter as the edge's 3D curve;
- every edge (per placed instance) with its 3D B-spline, range, vertices,
  tolerance, and the patches that use it in the CAD topology;
- instances (name path, placement), materials (sRGB + alpha, names);
- the model's size: ``bbox_mm`` of its trimmed faces (``scale.trimmed_bbox``,
  not OCCT's control-point box) and ``extent_mm``, the one length behind
  every relative option; ``model_tolerance_mm``, the modelling tolerance the
  file declares (IGES resolution, STEP uncertainty; 0.0 when none), which
  the sew stage's ``sew_tol="auto"`` takes into account.

The read stage is this module and the seven it drives; only they may import
OCP (Open CASCADE) -- today ``cad_assembly``, ``cad_faults`` and
``cad_faces`` do, lazily.
Everything after this stage works on the arrays it returns, through
``nmcompile.nurbs``. The modules:

- ``read_guard``: the stage runs ``read()`` in a supervised child process,
  so that an OCCT crash, hang or runaway is a one-line error (exit 65);
- ``cad_scan``: the file's text checked before OCCT reads it (truncated,
  inconsistent or non-finite input refused, naming the entity);
- ``cad_assembly``: the file into placed parts (XCAF names, colours,
  placements, declared unit);
- ``cad_faults``: every face entity of the file accounted for (a lost face
  is a listed skip with its entity id and reason);
- ``cad_faces``: each face to a B-spline patch with trimming loops, and the
  shared edge / vertex topology;
- ``cad_tolerance``: edge and vertex tolerances raised to the measured
  deviations;
- ``occt_console``: OCCT prints to the process's stdout; its calls run with
  file descriptor 1 redirected so the chatter ends up in the
  ``nmcompile.read`` log (DEBUG), never in a farm's output.

This module keeps the stage itself: options, ``read()``, the material table
and the flat (CSR) arrays of the artifact.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from .cad_assembly import detect_format, load_model
from .cad_faces import Topology, collect_faces
from .cad_tolerance import honest_tolerances
from .errors import BadInputError, MissingInputError
from .options import StageOptions, option
from .scale import model_extent, trimmed_bbox
from .stage import Stage, StageData

log = logging.getLogger("nmcompile.read")

DEFAULT_MATERIAL = ("default", (0.8, 0.8, 0.8, 1.0))
_WARN_MAX = 20  # skipped faces warned about one by one; a count for the rest


@dataclass(frozen=True)
class ReadOptions(StageOptions):
    """Options of the read stage (each field: default, help, bounds)."""

    stage: ClassVar[str] = "read"
    strict: bool = option(False, "A face that cannot become a patch is an error instead of a listed, skipped face.")
    format: str = option("auto", "auto (from the file extension, then the file's first bytes), step, iges or brep.",
                         choices=("auto", "step", "iges", "brep"))


@dataclass
class ReadResult(StageData):
    skipped: list = field(default_factory=list)  # (face_id, instance, reason)


# --------------------------------------------------------------------------
# Reading a model


def read(path, options: ReadOptions = ReadOptions(), jobs: int = 1) -> ReadResult:
    """Read a model file; every face becomes a patch (or a listed skip). ``jobs`` > 1 converts the
    faces in that many processes (``cad_parallel``): the same result, sooner."""
    options.validate()
    path = _model_path(path)
    fmt = detect_format(path, options.format)
    leaves, unit, model_tol, faults = load_model(path, fmt)

    topo, materials = Topology(), _Materials()
    patches, skipped = collect_faces(leaves, topo, materials, faults.reason, jobs=jobs)
    # Face entities of the file that never became a face: no face id, no instance.
    skipped += [(-1, -1, reason) for reason in faults.missing]
    _report_skipped(path, leaves, patches, skipped, options.strict)

    groups = _assemble(patches, topo, leaves, materials, skipped)
    honest_tolerances(groups)
    _require_finite(path, groups)
    # The size from the trimmed faces, not OCCT's box of their control points
    # (z +-1079 mm against +-164 mm on tail_section: scale.trimmed_bbox).
    bbox = trimmed_bbox(groups)
    attrs = dict(source_file=path.name, source_format=fmt, source_unit=unit, length_unit="mm", bbox_mm=bbox,
                 extent_mm=model_extent(bbox), model_tolerance_mm=model_tol)
    return ReadResult(groups=groups, attrs=attrs, skipped=skipped)


def _model_path(path) -> Path:
    """``path`` as a Path, once it is a readable file (else MissingInputError)."""
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: no such file")
    try:
        path.open("rb").close()
    except OSError as exc:
        raise MissingInputError(f"{path}: cannot open: {exc.strerror}") from exc
    return path


def _report_skipped(path: Path, leaves, patches: list, skipped: list, strict: bool) -> None:
    """Warn about each skipped face; raise when strict, or when no face is usable."""
    for face_id, inst, reason in skipped[:_WARN_MAX]:
        log.warning("%s: %s skipped: %s", path, *_face_name(face_id, inst, reason, leaves))
    if len(skipped) > _WARN_MAX:  # the artifact's skipped group lists them all
        log.warning("%s: %d more faces skipped", path, len(skipped) - _WARN_MAX)
    if strict and skipped:
        name, why = _face_name(*skipped[0], None)
        raise BadInputError(f"{path}: {name} cannot become a patch ({why}); {len(skipped)} such faces (--strict)")
    if not patches:
        what = "it has no faces (wireframe or empty model)"
        if skipped:
            name, why = _face_name(*skipped[0], None)
            what = f"none of its {len(skipped)} faces could be converted ({name}: {why})"
        raise BadInputError(f"{path}: no usable face: {what}")


def _face_name(face_id: int, inst: int, reason: str, leaves) -> tuple[str, str]:
    """(how to name the face, why it was skipped) for messages."""
    if face_id < 0:  # a face entity of the file that never became a face: its reason starts with its id
        label, _, why = reason.partition(": ")
        return f"face {label}", why
    return f"face {face_id}" + (f" (instance {leaves[inst].name_path})" if leaves else ""), reason


def _require_finite(path: Path, groups: dict) -> None:
    """No NaN or infinity may enter the artifact (each face was checked; this is the last guard)."""
    for g, datasets in groups.items():
        for name, a in datasets.items():
            if isinstance(a, np.ndarray) and a.dtype.kind == "f" and not np.isfinite(a).all():
                raise BadInputError(f"{path}: the converted model has non-finite numbers in {g}/{name}")


class _Materials:
    """The material table: one index per distinct rgba, in first-use order.

    ``materials(rgba)`` is the index of ``rgba`` (None: the default grey),
    added with its name (``default`` or ``srgb_RRGGBB_aNNN``) when new.
    """

    def __init__(self):
        self.index: dict[tuple, int] = {}
        self.names: list[str] = []

    def __call__(self, rgba) -> int:
        if rgba is None:
            rgba = DEFAULT_MATERIAL[1]
        if rgba not in self.index:
            self.index[rgba] = len(self.index)
            self.names.append("default" if rgba == DEFAULT_MATERIAL[1] else
                              "srgb_%02x%02x%02x_a%03d" % (*(int(round(c * 255)) for c in rgba[:3]), int(round(rgba[3] * 100))))
        return self.index[rgba]


def _csr(arrays, dtype, width=None):
    """Flat array + offsets from a list of arrays (CSR)."""
    lengths = [len(a) for a in arrays]
    offsets = np.zeros(len(arrays) + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    if arrays and sum(lengths):
        flat = np.concatenate([np.asarray(a, dtype=dtype) for a in arrays if len(a)])
    else:
        flat = np.zeros((0,) if width is None else (0, width), dtype=dtype)
    return flat, offsets


def _assemble(patches, topo, leaves, materials: _Materials, skipped):
    """The artifact's groups (flat arrays + CSR offsets) from the collected patches."""
    P = len(patches)
    loops, uses = [], []
    for pi, p in enumerate(patches):
        for outer, luses in p["loops"]:
            loops.append((pi, outer, len(uses), len(luses)))
            for u in luses:
                uses.append(u)
                e = topo.edges[u.edge]
                e["faces"].add(pi)
                e["seam"] = e["seam"] or u.seam
    loop_counts = np.zeros(P, dtype=np.int64)
    for pi, *_ in loops:
        loop_counts[pi] += 1

    g = {}
    s = [p["surface"] for p in patches]
    ku, ku_off = _csr([x[2] for x in s], np.float64)
    kv, kv_off = _csr([x[3] for x in s], np.float64)
    pw, pw_off = _csr([x[4].reshape(-1, 4) for x in s], np.float64, 4)
    loop_off = np.zeros(P + 1, dtype=np.int64)
    np.cumsum(loop_counts, out=loop_off[1:])
    g["patches"] = dict(
        face_id=np.array([p["face_id"] for p in patches], np.int32),
        instance=np.array([p["instance"] for p in patches], np.int32),
        surface_type=[p["surface_type"] for p in patches],
        degree_u=np.array([x[0] for x in s], np.int32),
        degree_v=np.array([x[1] for x in s], np.int32),
        n_poles_u=np.array([x[4].shape[0] for x in s], np.int32),
        n_poles_v=np.array([x[4].shape[1] for x in s], np.int32),
        knots_u=ku, knots_u_offsets=ku_off, knots_v=kv, knots_v_offsets=kv_off,
        poles=pw, poles_offsets=pw_off,
        rational=np.array([x[5] for x in s], np.uint8),
        reversed=np.array([p["reversed"] for p in patches], np.uint8),
        domain=np.array([p["domain"] for p in patches], np.float64).reshape(P, 4),
        tolerance=np.array([p["tolerance"] for p in patches], np.float64),
        material=np.array([p["material"] for p in patches], np.int32),
        loop_offsets=loop_off,
    )
    use_off = np.zeros(len(loops) + 1, dtype=np.int64)
    np.cumsum([l[3] for l in loops], out=use_off[1:])
    g["loops"] = dict(
        patch=np.array([l[0] for l in loops], np.int32),
        outer=np.array([l[1] for l in loops], np.uint8),
        use_offsets=use_off,
    )
    uk, uk_off = _csr([u.knots for u in uses], np.float64)
    up, up_off = _csr([u.pw for u in uses], np.float64, 3)
    g["uses"] = dict(
        edge=np.array([u.edge for u in uses], np.int32),
        reversed=np.array([u.reversed for u in uses], np.uint8),
        seam=np.array([u.seam for u in uses], np.uint8),
        degenerate=np.array([u.degenerate for u in uses], np.uint8),
        range=np.array([u.rng for u in uses], np.float64).reshape(-1, 2),
        degree=np.array([u.degree for u in uses], np.int32),
        knots=uk, knots_offsets=uk_off, poles=up, poles_offsets=up_off,
    )
    E = topo.edges
    ek, ek_off = _csr([e["knots"] for e in E], np.float64)
    ep, ep_off = _csr([e["pw"] for e in E], np.float64, 4)
    ef, ef_off = _csr([sorted(e["faces"]) for e in E], np.int32)
    g["edges"] = dict(
        degree=np.array([e["degree"] for e in E], np.int32),
        knots=ek, knots_offsets=ek_off, poles=ep, poles_offsets=ep_off,
        range=np.array([e["range"] for e in E], np.float64).reshape(-1, 2),
        vertices=np.array([e["vertices"] for e in E], np.int32).reshape(-1, 2),
        tolerance=np.array([e["tolerance"] for e in E], np.float64),
        degenerate=np.array([e["degenerate"] for e in E], np.uint8),
        seam=np.array([e["seam"] for e in E], np.uint8),
        faces=ef, face_offsets=ef_off,
    )
    g["vertices"] = dict(
        position=np.array([v[0] for v in topo.vertices], np.float64).reshape(-1, 3),
        tolerance=np.array([v[1] for v in topo.vertices], np.float64),
    )
    g["instances"] = dict(
        name=[l.name_path for l in leaves],
        transform=np.array([l.transform for l in leaves], np.float64).reshape(-1, 3, 4),
        part=np.array([l.part for l in leaves], np.int32),
    )
    rgba = sorted(materials.index, key=materials.index.get)
    g["materials"] = dict(name=list(materials.names), rgba=np.array(rgba, np.float32).reshape(-1, 4))
    g["skipped"] = dict(
        face_id=np.array([s[0] for s in skipped], np.int32),
        instance=np.array([s[1] for s in skipped], np.int32),
        reason=[s[2] for s in skipped],
    )
    return g


def summary(groups: dict, attrs: dict) -> dict:
    """Counts for ``nmcompile info`` of a read artifact."""
    verts = groups["vertices"]["position"]
    return dict(
        patches=int(len(groups["patches"]["face_id"])),
        edges=int(len(groups["edges"]["degree"])),
        loops=int(len(groups["loops"]["patch"])),
        uses=int(len(groups["uses"]["edge"])),
        vertices=int(len(verts)),
        instances=int(len(groups["instances"]["name"])),
        materials=int(len(groups["materials"]["name"])),
        rational_patches=int(groups["patches"]["rational"].sum()),
        seam_edges=int(groups["edges"]["seam"].sum()),
        degenerate_edges=int(groups["edges"]["degenerate"].sum()),
        skipped_faces=int(len(groups["skipped"]["face_id"])),
        edges_tolerance_raised=int(np.sum(groups["edges"]["tolerance"] > groups["edges"]["declared_tolerance"])),
        max_edge_tolerance_mm=float(groups["edges"]["tolerance"].max()) if len(groups["edges"]["tolerance"]) else 0.0,
        bbox_mm=attrs.get("bbox_mm"),
        source_unit=attrs.get("source_unit"),
    )


# --------------------------------------------------------------------------
# The stage declaration


def run(inputs: dict, options: ReadOptions, ctx=None) -> ReadResult:
    """The read stage on ``inputs["model"]`` (a model file path).

    ``read`` runs in a supervised child process (``read_guard``): an OCCT
    crash, hang or runaway becomes a one-line error (exit 65) instead of
    taking the driver down. Limits: ``ctx.read_timeout_s`` and
    ``ctx.read_memory_mb`` (None: scaled by the file's size). With ``ctx.jobs``
    the faces convert in that many processes.
    """
    from .read_guard import guarded_read

    return guarded_read(inputs["model"], options, timeout_s=getattr(ctx, "read_timeout_s", None),
                        memory_mb=getattr(ctx, "read_memory_mb", None), jobs=getattr(ctx, "jobs", 1) or 1)


def stats(data: StageData) -> dict:
    return {k: data.attrs[k] for k in ("length_unit", "source_format", "source_unit")}


STAGE = Stage(name="read", schema="nmcompile.read", inputs=("model",), options=ReadOptions, run=run, stats=stats,
              help="Read a STEP / IGES / BREP model into B-spline patches and trims.")
