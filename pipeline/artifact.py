"""Versioned HDF5 artifacts: the files that pipeline stages hand to each other.

Every nmcompile stage writes exactly one artifact, an HDF5 file whose layout
is described by a *schema document* (``schemas/<schema>-<major>.<minor>.json``,
shipped as package data in :mod:`nmcompile.schemas`).  This module writes
artifacts, validates them against their schema, and reads them back.

File layout
-----------
Root attributes, always present (not listed in the schema document):

``schema``          schema name, e.g. ``"nmcompile.read"``
``schema_version``  ``"<major>.<minor>"`` of the document the file follows
``producer``        nmcompile version that wrote the file
``params``          stage options as canonical JSON (sorted keys)
``inputs``          canonical JSON ``{input name: sha256 hex}``
``content_sha256``  sha256 of everything above and below in canonical form
                    (``content_digest``): an edited value is caught on read
                    even when the edit kept the schema and the HDF5
                    checksums valid (files of 0.2.0 and older lack it)

plus the root attributes the schema lists (types ``string``, ``int64``,
``float64`` and ``json``; ``json`` values are stored as canonical JSON
strings).  Each schema group (a path such as ``"patches"`` or
``"seamgraph/levels"``) is an HDF5 group holding the declared datasets and
group attributes.

Datasets have a declared dtype (``int8`` … ``float64`` or ``string``, stored
as fixed-length NUL-padded UTF-8 as wide as the longest value; readers also
accept variable-length strings) and a declared shape whose entries are int
literals, dimension names (``"P"``) or ``"NAME+k"``.  A dimension is bound
by its first occurrence (schema order) and must match everywhere else, which
is how a dataset larger than the rest of the file says it should be is
caught.  A dataset with ``"offsets_of": "flat"`` holds CSR offsets into the
flat dataset ``flat`` (same group, or a root-relative path when the name has
a ``/``): int64, starting at 0, non-decreasing and ending at ``len(flat)``.
A dataset with ``"counts_of": "flat"`` holds the same as counts, one per
row (an unsigned integer dtype, summing to ``len(flat)``): the small
numbers compress far better than offsets (the compact pack).
Ragged data is stored as flat arrays plus offsets because variable-length
numeric datasets barely compress.  A dataset with ``"chunk_columns": true``
(numeric, two or more axes) is chunked one index of its last axis at a time,
so each column (the x of every point, then the y, ...) is shuffled and
compressed on its own: 25-30 % smaller than interleaved rows for
coordinates and normals, and the same array for readers.

In the ``attrs`` mappings of this API a key ``"name"`` is a root attribute
and ``"group/path/name"`` an attribute of group ``group/path``.

Versioning
----------
A reader accepts a file whose version it knows exactly; a file with a newer
*minor* version of a known major is validated against the newest known minor
of that major and may carry extra groups, datasets and attributes (ignored).
A newer *major* version is refused ("written by a newer nmcompile").  Every
released schema version stays in the package, so older files keep their
exact document.

Why the writer looks the way it does
------------------------------------
* Reproducible bytes: stages are cached and compared by sha256, so the same
  data must give the same file in any process.  Every object is created with
  ``track_times=False``, groups/datasets/attributes are created in sorted
  order, the file format is pinned (``libver=("v110", "v110")``, which also
  gives checksummed metadata), chunk shapes are computed here rather than
  guessed by h5py, and compression is deterministic (gzip + shuffle, level 4
  or the schema's ``gzip_level``).
* Small files: HDF5's own metadata was 26 KB of a 68 KB pack (the filleted
  part, 55 datasets), so datasets get minimized object headers (HDF5's
  ``H5Fset_dset_no_attrs_hint``: 109-154 bytes against 268, most of it
  free space) and attributes stay in their object's header up to
  :data:`COMPACT_ATTRIBUTES` (HDF5 moves more than 8 into a fractal heap
  and a B-tree: 5,060 bytes for the root's 2.9 KB).  Both are storage only:
  readers see the same objects.  h5py exposes neither call, so
  :func:`_minimize_headers` reaches the linked HDF5 through ctypes.
* Corruption detection: every non-empty dataset is chunked with a
  ``fletcher32`` checksum, so a flipped byte is reported on read instead of
  silently returning wrong numbers.  Datasets over 64 bytes are compressed
  (at 1 KiB, the car body pack's five per-patch flag datasets stayed 1,012
  bytes each, against about 40 compressed); smaller ones are one
  uncompressed chunk (about 40 bytes more than contiguous storage); the
  v110 format checksums the metadata.  Strings (datasets and
  text attributes such as ``params``/``inputs``) are fixed-length rather than
  variable-length: variable-length payloads live in the HDF5 global heap,
  which has no checksum, and HDF5 2.0 was seen to hang (not fail) reading a
  damaged one.  Fixed-length data sits in checksummed chunks and headers.
  Raw ``h5py`` therefore returns ``bytes`` for them; use this module (or
  ``.asstr()`` / ``.decode()``).
* Atomic output: data goes to ``.<name>.<pid>.<random>.tmp`` in the target's
  folder, is flushed and fsynced, and is moved into place with
  :func:`os.replace`.  A crash leaves at most such a temp file (recognisable
  with :func:`is_temp_path`), never a half-written target.
* Safe reading: external links, soft links, virtual datasets, external raw
  storage and unknown filters can make the HDF5 library open other files or
  load plugins.  The reader walks the link structure with the low-level link
  API (without traversing any link) and refuses such files before reading
  any data.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Iterable, Mapping

import h5py
import numpy as np

from . import __version__
from .files import atomic_write, sha256_file

__all__ = [
    "ArtifactError",
    "SchemaError",
    "Artifact",
    "sha256_file",
    "load_schema",
    "known_schemas",
    "register_schema",
    "write_artifact",
    "validate_data",
    "read_artifact",
    "check_artifact",
    "stored_bytes",
    "is_temp_path",
]

# --------------------------------------------------------------------------
# constants

NUMERIC_DTYPES = (
    "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64",
    "float16", "float32", "float64",
)
DATASET_DTYPES = NUMERIC_DTYPES + ("string",)
ATTRIBUTE_TYPES = ("string", "int64", "float64", "json")
#: Root attributes every artifact carries, not listed in schema documents.
IMPLICIT_ATTRIBUTES = ("content_sha256", "inputs", "params", "producer", "schema", "schema_version")

LIBVER = ("v110", "v110")          # pinned on-disk format (stable bytes)
COMPRESS_MIN_BYTES = 64            # compress numeric datasets larger than this
CHUNK_TARGET_BYTES = 256 * 1024    # aim for chunks of about this size
GZIP_LEVEL = 4                     # a schema's "gzip_level" overrides it (the final pack: 9)
#: attributes an object keeps in its own header before HDF5 moves them all to a heap (HDF5: 8)
COMPACT_ATTRIBUTES = 64
_ALLOWED_FILTERS = {
    h5py.h5z.FILTER_DEFLATE: "gzip",
    h5py.h5z.FILTER_SHUFFLE: "shuffle",
    h5py.h5z.FILTER_FLETCHER32: "fletcher32",
}
_TMP_RE = re.compile(r"^\..+\.\d+\.[0-9a-f]+\.tmp$")
_VERSION_RE = re.compile(r"^(\d+)\.(\d+)$")
_DIM_RE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\s*\+\s*(\d+))?$")
_SCHEMA_FILE_RE = re.compile(r"^(?P<name>.+)-(?P<major>\d+)\.(?P<minor>\d+)\.json$")
_HEX64_RE = re.compile(r"^[0-9a-fA-F]{64}$")
_MAX_SHOWN_PROBLEMS = 3


# --------------------------------------------------------------------------
# errors


def _one_line(text: Any) -> str:
    """Collapse any text to a single line (error messages must be one line)."""
    return " ".join(str(text).split())


class ArtifactError(Exception):
    """A problem with an artifact file; ``str(e)`` is ``"<path>: <problem>"``.

    ``e.path`` is the file, ``e.problem`` the one-line description and
    ``e.problems`` the full list when several problems were found.
    """

    def __init__(self, path: Any, problem: str, problems: Iterable[str] | None = None):
        self.path = str(path)
        self.problem = _one_line(problem)
        self.problems = [_one_line(p) for p in problems] if problems else [self.problem]
        super().__init__(f"{self.path}: {self.problem}")

    @classmethod
    def from_problems(cls, path: Any, problems: list[str]) -> "ArtifactError":
        shown = "; ".join(problems[:_MAX_SHOWN_PROBLEMS])
        if len(problems) > _MAX_SHOWN_PROBLEMS:
            shown += f" (and {len(problems) - _MAX_SHOWN_PROBLEMS} more problems)"
        return cls(path, shown, problems)


class SchemaError(ValueError):
    """Unknown schema or version, or an invalid schema document (one line)."""

    def __init__(self, problem: str):
        self.problem = _one_line(problem)
        super().__init__(self.problem)


# --------------------------------------------------------------------------
# small helpers


def is_temp_path(path: str | os.PathLike) -> bool:
    """True for the temporary files :func:`write_artifact` writes before the
    final rename (``.<name>.<pid>.<random>.tmp``); never a finished artifact."""
    return bool(_TMP_RE.match(Path(path).name))


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def canonical_json(value: Any) -> str:
    """Deterministic JSON text: sorted keys, compact, strict (no NaN)."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False, default=_json_default)


def content_digest(doc: dict, params: Mapping[str, Any], inputs: Mapping[str, str],
                   attrs_by_group: Mapping[str, Mapping[str, Any]],
                   arrays: Mapping[tuple[str, str], np.ndarray]) -> str:
    """sha256 of an artifact's content in canonical form: the same for the
    data handed to the writer and for what the reader gets back (numbers as
    little-endian bytes of the declared dtype, text as UTF-8, attributes as
    their decoded values), so it does not depend on HDF5's byte layout."""
    decls = _attr_decls(doc)
    attrs = {_attr_label(g, n): v for g, vals in attrs_by_group.items() for n, v in vals.items()
             if n in decls.get(g, {})}
    h = hashlib.sha256(json.dumps(
        {"schema": doc["schema"], "version": _norm_version(doc["version"]), "params": dict(params),
         "inputs": dict(inputs), "attrs": attrs},
        sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=_json_default).encode())
    sgroups = doc.get("groups", {})
    for (g, d) in sorted(arrays):
        arr, declared = arrays[(g, d)], sgroups[g]["datasets"][d]["dtype"]
        h.update(f"\n{g}/{d}|{declared}|{list(arr.shape)}|".encode())
        if declared == "string":  # NUL cannot occur in a stored string (_coerce refuses it)
            h.update("\x00".join(arr.reshape(-1).tolist()).encode("utf-8"))
        else:
            h.update(np.ascontiguousarray(arr, dtype=np.dtype(declared).newbyteorder("<")).tobytes())
    return h.hexdigest()


def _parse_version(version: str) -> tuple[int, int]:
    m = _VERSION_RE.match(str(version))
    if not m:
        raise SchemaError(f"bad schema version {version!r} (expected 'MAJOR.MINOR')")
    return int(m.group(1)), int(m.group(2))


def _split_key(key: str) -> tuple[str, str]:
    """``"a/b/name"`` -> ``("a/b", "name")``; ``"name"`` -> ``("", "name")``."""
    key = key.strip("/")
    group, _, name = key.rpartition("/")
    return group, name


def _label(group: str, name: str) -> str:
    return f"{group}/{name}" if group else name


def _attr_label(group: str, name: str) -> str:
    return f"{group}/@{name}" if group else f"@{name}"


# --------------------------------------------------------------------------
# schema registry

_REGISTERED: dict[tuple[str, str], dict] = {}
_FILE_CACHE: dict[str, tuple[int, dict]] = {}


def _packaged_schema_files() -> dict[tuple[str, str], Any]:
    found: dict[tuple[str, str], Any] = {}
    try:
        root = resources.files("nmcompile.schemas")
    except (ModuleNotFoundError, TypeError):  # pragma: no cover - broken install
        return found
    for entry in root.iterdir():
        m = _SCHEMA_FILE_RE.match(entry.name)
        if m and entry.is_file():
            version = f"{int(m.group('major'))}.{int(m.group('minor'))}"
            found[(m.group("name"), version)] = entry
    return found


def _load_schema_file(entry: Any, name: str, version: str) -> dict:
    key = str(entry)
    try:
        stamp = os.stat(key).st_mtime_ns
    except OSError:
        stamp = -1
    cached = _FILE_CACHE.get(key)
    if cached and cached[0] == stamp and stamp != -1:
        return cached[1]
    try:
        doc = json.loads(entry.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise SchemaError(f"schema file {entry.name}: cannot be parsed ({exc})") from None
    problems = _check_schema_doc(doc)
    if not problems and (doc["schema"], _norm_version(doc["version"])) != (name, version):
        problems = [f"declares {doc['schema']} {doc['version']}, file name says {name} {version}"]
    if problems:
        raise SchemaError(f"schema file {entry.name}: " + "; ".join(problems[:_MAX_SHOWN_PROBLEMS]))
    _FILE_CACHE[key] = (stamp, doc)
    return doc


def _norm_version(version: str) -> str:
    major, minor = _parse_version(version)
    return f"{major}.{minor}"


def _all_versions() -> dict[str, dict[str, Any]]:
    """{name: {version: registered doc or packaged file entry}}."""
    out: dict[str, dict[str, Any]] = {}
    for (name, version), entry in _packaged_schema_files().items():
        out.setdefault(name, {})[version] = entry
    for (name, version), doc in _REGISTERED.items():
        out.setdefault(name, {})[version] = doc
    return out


def known_schemas() -> dict[str, list[str]]:
    """Every schema this build knows: ``{name: [versions, oldest first]}``."""
    return {
        name: sorted(versions, key=_parse_version)
        for name, versions in sorted(_all_versions().items())
    }


def load_schema(name: str, version: str | None = None) -> dict:
    """The schema document ``name`` at ``version`` (the newest one when None).

    Raises :class:`SchemaError` (a ValueError) for an unknown name or version.
    The returned dict is a copy; changing it does not affect the registry.
    """
    versions = _all_versions().get(name)
    if not versions:
        known = ", ".join(sorted(_all_versions())) or "none"
        raise SchemaError(f"unknown schema {name!r} (known: {known})")
    if version is None:
        version = max(versions, key=_parse_version)
    else:
        version = _norm_version(version)
    if version not in versions:
        known = ", ".join(sorted(versions, key=_parse_version))
        raise SchemaError(f"unknown version {version} of schema {name} (known: {known})")
    entry = versions[version]
    doc = entry if isinstance(entry, dict) else _load_schema_file(entry, name, version)
    return copy.deepcopy(doc)


def register_schema(doc: dict) -> None:
    """Add (or replace) an in-memory schema document, e.g. for tests or plugins.

    The document is checked first (raises :class:`SchemaError`).  A packaged
    schema version cannot be replaced by a different document.
    """
    problems = _check_schema_doc(doc)
    if problems:
        raise SchemaError(f"invalid schema document: {'; '.join(problems[:_MAX_SHOWN_PROBLEMS])}")
    doc = copy.deepcopy(doc)
    doc["version"] = _norm_version(doc["version"])
    key = (doc["schema"], doc["version"])
    packaged = _packaged_schema_files().get(key)
    if packaged is not None and _load_schema_file(packaged, *key) != doc:
        raise SchemaError(f"schema {key[0]} {key[1]} is already shipped with nmcompile")
    _REGISTERED[key] = doc


def _check_schema_doc(doc: Any) -> list[str]:
    """Problems with a schema document itself (empty when it is usable)."""
    if not isinstance(doc, dict):
        return ["document is not a JSON object"]
    problems = []
    if not isinstance(doc.get("schema"), str) or not doc.get("schema"):
        problems.append("'schema' must be a non-empty string")
    try:
        _parse_version(doc.get("version"))
    except SchemaError as exc:
        problems.append(exc.problem)
    problems += _check_attr_decls(doc.get("attributes", {}), "", root=True)
    groups = doc.get("groups", {})
    if not isinstance(groups, dict):
        return problems + ["'groups' must be an object"]
    for gname, gdoc in groups.items():
        if not isinstance(gname, str) or not gname.strip("/") or gname != gname.strip("/"):
            problems.append(f"bad group name {gname!r}")
            continue
        if not isinstance(gdoc, dict):
            problems.append(f"{gname}: group must be an object")
            continue
        problems += _check_attr_decls(gdoc.get("attributes", {}), gname, root=False)
        datasets = gdoc.get("datasets", {})
        if not isinstance(datasets, dict):
            problems.append(f"{gname}: 'datasets' must be an object")
            continue
        for dname, ddoc in datasets.items():
            label = _label(gname, dname)
            if not isinstance(dname, str) or not dname or "/" in dname:
                problems.append(f"{label}: bad dataset name")
                continue
            if _label(gname, dname) in groups:
                problems.append(f"{label}: name used by a group too")
            if not isinstance(ddoc, dict):
                problems.append(f"{label}: must be an object")
                continue
            if ddoc.get("dtype") not in DATASET_DTYPES:
                problems.append(f"{label}: unknown dtype {ddoc.get('dtype')!r}")
            shape = ddoc.get("shape")
            if not isinstance(shape, list):
                problems.append(f"{label}: 'shape' must be a list")
            else:
                for entry in shape:
                    try:
                        _parse_dim(entry)
                    except ValueError as exc:
                        problems.append(f"{label}: {exc}")
            for key, dtypes, kind in (("offsets_of", ("int64",), "int64"),
                                      ("counts_of", ("uint8", "uint16", "uint32"), "unsigned integers")):
                target = ddoc.get(key)
                if target is None:
                    continue
                word = key[:-len("_of")]
                tg, tn = _offsets_target(gname, target)
                if tn not in groups.get(tg, {}).get("datasets", {}):
                    problems.append(f"{label}: {key} names unknown dataset {target!r}")
                if ddoc.get("dtype") not in dtypes:
                    problems.append(f"{label}: {word} must be {kind}")
                if not isinstance(shape, list) or len(shape) != 1:
                    problems.append(f"{label}: {word} must be one-dimensional")
            columns = ddoc.get("chunk_columns", False)
            if not isinstance(columns, bool):
                problems.append(f"{label}: chunk_columns must be true or false")
            elif columns and (ddoc.get("dtype") == "string" or not isinstance(shape, list) or len(shape) < 2):
                problems.append(f"{label}: chunk_columns needs a numeric dataset of two or more axes")
    return problems


def _check_attr_decls(decls: Any, group: str, root: bool) -> list[str]:
    if not isinstance(decls, dict):
        return [f"{group or 'root'}: 'attributes' must be an object"]
    problems = []
    for name, decl in decls.items():
        label = _attr_label(group, name)
        if root and name in IMPLICIT_ATTRIBUTES:
            problems.append(f"{label}: reserved attribute name")
        if not isinstance(decl, dict) or decl.get("type") not in ATTRIBUTE_TYPES:
            problems.append(f"{label}: type must be one of {', '.join(ATTRIBUTE_TYPES)}")
    return problems


def _parse_dim(entry: Any) -> tuple[str | None, int]:
    """Shape entry -> ``(dimension name or None, offset or literal size)``."""
    if isinstance(entry, bool):
        raise ValueError(f"bad shape entry {entry!r}")
    if isinstance(entry, int):
        if entry < 0:
            raise ValueError(f"negative shape entry {entry}")
        return None, entry
    if isinstance(entry, str):
        m = _DIM_RE.match(entry.strip())
        if m:
            return m.group(1), int(m.group(2) or 0)
    raise ValueError(f"bad shape entry {entry!r} (int, NAME or NAME+k)")


def _offsets_target(group: str, target: str) -> tuple[str, str]:
    if "/" in target:
        return _split_key(target)
    return group, target


# --------------------------------------------------------------------------
# validation shared by writer and reader


def _dtype_ok(declared: str, actual: np.dtype, *, from_file: bool) -> bool:
    if declared == "string":
        if from_file:
            return h5py.check_string_dtype(actual) is not None
        return actual.kind in "OU"
    want = np.dtype(declared)
    return actual.kind == want.kind and actual.itemsize == want.itemsize


def _dtype_name(dtype: np.dtype) -> str:
    info = h5py.check_string_dtype(dtype)
    if info is not None:
        return "string"
    if dtype.kind == "O":
        return "object"
    return dtype.newbyteorder("=").name if dtype.kind in "iuf" else str(dtype)


def _check_structure(doc: dict, items: Mapping[tuple[str, str], Any], *, from_file: bool) -> list[str]:
    """Dtype, rank, shape and dimension consistency of present datasets.

    ``items`` maps ``(group, dataset)`` to anything with ``.shape`` and
    ``.dtype`` (numpy arrays or h5py datasets); nothing is read.
    """
    problems: list[str] = []
    dims: dict[str, tuple[int, str]] = {}
    for gname, gdoc in doc.get("groups", {}).items():
        for dname, ddoc in gdoc.get("datasets", {}).items():
            item = items.get((gname, dname))
            if item is None:
                continue
            label = _label(gname, dname)
            if not _dtype_ok(ddoc["dtype"], item.dtype, from_file=from_file):
                problems.append(f"{label}: dtype {_dtype_name(item.dtype)}, schema says {ddoc['dtype']}")
            shape = tuple(item.shape)
            decl = ddoc["shape"]
            if len(shape) != len(decl):
                problems.append(f"{label}: {len(shape)}-d with shape {list(shape)}, "
                                f"schema says {len(decl)}-d {decl}")
                continue
            for axis, (entry, size) in enumerate(zip(decl, shape)):
                dim, k = _parse_dim(entry)
                if dim is None:
                    if size != k:
                        problems.append(f"{label}: axis {axis} has length {size}, schema says {k}")
                    continue
                value = size - k
                if dim not in dims:
                    if value < 0:
                        problems.append(f"{label}: axis {axis} has length {size}, "
                                        f"too short for {entry} (needs at least {k})")
                    else:
                        dims[dim] = (value, label)
                elif dims[dim][0] != value:
                    bound, where = dims[dim]
                    origin = f"bound by {where}" if k == 0 else f"{dim} = {bound} from {where}"
                    problems.append(f"{label}: axis {axis} has length {size} but {entry} = "
                                    f"{bound + k} ({origin})")
    return problems


def _rows(flat) -> int:
    return int(np.shape(flat)[0]) if np.ndim(flat) else 1


def _check_offsets(doc: dict, arrays: Mapping[tuple[str, str], np.ndarray]) -> list[str]:
    """CSR offsets: int64, start at 0, non-decreasing, end at len(flat); CSR counts: sum to len(flat)."""
    problems: list[str] = []
    for gname, gdoc in doc.get("groups", {}).items():
        for dname, ddoc in gdoc.get("datasets", {}).items():
            target = ddoc.get("counts_of")
            counts = arrays.get((gname, dname))
            if target is not None and counts is not None and np.ndim(counts) == 1:
                tg, tn = _offsets_target(gname, target)
                flat = arrays.get((tg, tn))
                n = 0 if flat is None else _rows(flat)
                total = int(np.asarray(counts, np.int64).sum())
                if total != n:
                    problems.append(f"{_label(gname, dname)}: counts add up to {total} but "
                                    f"{_label(tg, tn)} has {n} entries")
            target = ddoc.get("offsets_of")
            off = arrays.get((gname, dname))
            if target is None or off is None:
                continue
            label = _label(gname, dname)
            tg, tn = _offsets_target(gname, target)
            flat = arrays.get((tg, tn))
            off = np.asarray(off)
            if off.ndim != 1 or off.dtype.kind not in "iu":
                continue  # already reported by _check_structure
            if off.size == 0:
                problems.append(f"{label}: offsets are empty (need at least [0])")
                continue
            if off[0] != 0:
                problems.append(f"{label}: offsets start at {int(off[0])}, not 0")
            steps = np.diff(off)
            if steps.size and (steps < 0).any():
                i = int(np.argmax(steps < 0))
                problems.append(f"{label}: offsets decrease at index {i + 1} "
                                f"({int(off[i])} -> {int(off[i + 1])})")
            if flat is None:
                if int(off[-1]) != 0:
                    problems.append(f"{label}: offsets end at {int(off[-1])} but "
                                    f"{_label(tg, tn)} is missing")
            else:
                n = _rows(flat)
                if int(off[-1]) != n:
                    problems.append(f"{label}: offsets end at {int(off[-1])} but "
                                    f"{_label(tg, tn)} has {n} entries")
    return problems


def _attr_type_ok(kind: str, value: Any) -> bool:
    if kind == "string":
        return isinstance(value, str) and "\x00" not in value
    if kind == "int64":
        return (isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
                and -(2 ** 63) <= int(value) < 2 ** 63)
    if kind == "float64":
        return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
            value, (bool, np.bool_))
    return True  # json: checked by serialising


def _attr_decls(doc: dict) -> dict[str, dict[str, dict]]:
    """{group ('' = root): {attribute: declaration}}."""
    out = {"": dict(doc.get("attributes", {}))}
    for gname, gdoc in doc.get("groups", {}).items():
        out[gname] = dict(gdoc.get("attributes", {}))
    return out


def _check_attrs(doc: dict, attrs: Mapping[str, Mapping[str, Any]], *, allow_extra: bool) -> list[str]:
    """Presence, type and extras of schema attributes (values already decoded;
    ``attrs`` maps group ('' = root) to {name: value})."""
    problems: list[str] = []
    decls = _attr_decls(doc)
    for group, gdecl in decls.items():
        present = attrs.get(group, {})
        for name, decl in gdecl.items():
            label = _attr_label(group, name)
            if name not in present:
                if not decl.get("optional", False):
                    problems.append(f"{label}: required attribute missing ({decl['type']})")
                continue
            value = present[name]
            if not _attr_type_ok(decl["type"], value):
                problems.append(f"{label}: expected {decl['type']}, got {type(value).__name__} {value!r:.60}")
            elif decl["type"] == "json":
                try:
                    canonical_json(value)
                except (TypeError, ValueError) as exc:
                    problems.append(f"{label}: not JSON serialisable ({exc})")
        if not allow_extra:
            for name in sorted(set(present) - set(gdecl)):
                if group == "" and name in IMPLICIT_ATTRIBUTES:
                    continue
                problems.append(f"{_attr_label(group, name)}: attribute not in schema")
    if not allow_extra:
        for group in sorted(set(attrs) - set(decls)):
            for name in sorted(attrs[group]):
                problems.append(f"{_attr_label(group, name)}: attribute not in schema "
                                f"(no group {group!r})")
    return problems


# --------------------------------------------------------------------------
# writer


def _coerce(value: Any, declared: str) -> tuple[np.ndarray | None, str | None]:
    """Convert user data to the declared dtype, or explain why not."""
    if declared == "string":
        if isinstance(value, np.ndarray):
            if value.dtype.kind not in "OU":
                return None, f"expected strings, got {_dtype_name(value.dtype)}"
            arr = value.astype(object)
        else:
            if isinstance(value, (str, bytes)):
                return None, "expected a sequence of strings, got a single string"
            try:
                items = list(value)
            except TypeError:
                return None, f"expected a sequence of strings, got {type(value).__name__}"
            arr = np.empty(len(items), dtype=object)
            arr[:] = items
            if items and isinstance(items[0], (list, tuple)):
                try:
                    arr = np.array(items, dtype=object)
                except ValueError:
                    return None, "nested string lists are ragged"
        for i, s in enumerate(arr.reshape(-1)):
            if not isinstance(s, str):
                return None, f"element {i} is {type(s).__name__}, not str"
            try:
                s.encode("utf-8")
            except UnicodeEncodeError:
                return None, f"element {i} is not valid UTF-8 text"
            if "\x00" in s:
                return None, f"element {i} contains a NUL character"
        return np.vectorize(str, otypes=[object])(arr) if arr.size else arr, None

    target = np.dtype(declared).newbyteorder("<")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:
        return None, f"cannot make an array ({exc})"
    if arr.dtype.kind not in "biuf":
        return None, f"expected {declared}, got {_dtype_name(arr.dtype)}"
    if arr.size == 0 or arr.dtype == target:
        return np.ascontiguousarray(arr.astype(target, copy=False)), None
    # integer -> integer (signed or not) is allowed whenever the values fit,
    # so that e.g. a list of 0/1 (int64) can fill a uint8 flag dataset
    int_to_int = arr.dtype.kind in "iu" and target.kind in "iu"
    if not int_to_int and not np.can_cast(arr.dtype, target, "same_kind"):
        return None, f"cannot cast {_dtype_name(arr.dtype)} to {declared} without changing values"
    if target.kind in "iu" and arr.dtype.kind in "iu":
        info = np.iinfo(target)
        lo, hi = arr.min(), arr.max()
        if int(lo) < info.min or int(hi) > info.max:
            return None, f"values {int(lo)}..{int(hi)} do not fit {declared}"
    if target.kind == "f" and arr.dtype.kind in "iu":
        limit = 2 ** (np.finfo(target).nmant + 1)
        if max(abs(int(arr.min())), abs(int(arr.max()))) > limit:
            return None, f"integer values beyond {limit} are not exact in {declared}"
    with np.errstate(all="ignore"):
        out = np.ascontiguousarray(arr.astype(target))
    if target.kind == "f" and arr.dtype.kind == "f":
        if (np.isfinite(arr) & ~np.isfinite(out)).any():
            return None, f"values overflow {declared}"
    return out, None


def _prepare(doc: dict, groups: Mapping[str, Mapping[str, Any]], attrs: Mapping[str, Any] | None
             ) -> tuple[dict[tuple[str, str], np.ndarray], dict[str, dict[str, Any]], list[str]]:
    """Cast and check in-memory data: (arrays, attrs by group, problems)."""
    problems: list[str] = []
    arrays: dict[tuple[str, str], np.ndarray] = {}
    sgroups = doc.get("groups", {})
    for gname in groups:
        g = str(gname).strip("/")
        if g not in sgroups:
            problems.append(f"{g}: group not in schema {doc['schema']} {doc['version']}")
            continue
        declared = sgroups[g].get("datasets", {})
        for dname, value in groups[gname].items():
            label = _label(g, dname)
            if dname not in declared:
                problems.append(f"{label}: dataset not in schema")
                continue
            arr, problem = _coerce(value, declared[dname]["dtype"])
            if problem:
                problems.append(f"{label}: {problem}")
            else:
                arrays[(g, dname)] = arr
    for gname, gdoc in sgroups.items():
        for dname, ddoc in gdoc.get("datasets", {}).items():
            if (gname, dname) not in arrays and not ddoc.get("optional", False):
                supplied = groups.get(gname, {})
                if dname not in supplied:  # not already reported as uncastable
                    problems.append(f"{_label(gname, dname)}: required dataset missing")

    by_group: dict[str, dict[str, Any]] = {}
    for key, value in (attrs or {}).items():
        group, name = _split_key(str(key))
        if group == "" and name in IMPLICIT_ATTRIBUTES:
            problems.append(f"@{name}: reserved attribute (set by write_artifact)")
            continue
        by_group.setdefault(group, {})[name] = value
    problems += _check_attrs(doc, by_group, allow_extra=False)
    problems += _check_structure(doc, arrays, from_file=False)
    if not problems:
        problems += _check_offsets(doc, arrays)
    return arrays, by_group, problems


def validate_data(schema_doc: dict | str, groups: Mapping[str, Mapping[str, Any]],
                  attrs: Mapping[str, Any] | None = None) -> list[str]:
    """Problems (``"group/dataset: what is wrong"``) that would stop
    :func:`write_artifact`; empty when the data is valid.

    ``schema_doc`` is a schema document or a schema name (newest version).
    """
    doc = load_schema(schema_doc) if isinstance(schema_doc, str) else schema_doc
    return _prepare(doc, groups, attrs)[2]


def _chunks_for(shape: tuple[int, ...], itemsize: int, columns: bool = False) -> tuple[int, ...]:
    """Deterministic chunk shape: whole trailing axes (``columns``: the last one a single index,
    so each column compresses on its own), ~256 KiB along axis 0."""
    inner = tuple(shape[1:-1]) + (1,) if columns and len(shape) > 1 else tuple(shape[1:])
    row = itemsize * int(np.prod(inner, dtype=np.int64))
    rows = max(1, min(shape[0], CHUNK_TARGET_BYTES // max(row, 1)))
    return (rows,) + inner


def _text_attr(text: str) -> tuple[Any, Any]:
    """Text as a fixed-length UTF-8 attribute.  Unlike variable-length strings
    (kept in the unchecksummed global heap) it lives in the object header,
    which the v110 format checksums, so damage to params/inputs is detected."""
    raw = text.encode("utf-8")
    return np.bytes_(raw), h5py.string_dtype("utf-8", length=max(1, len(raw)))


def _encode_attr(kind: str, value: Any) -> tuple[Any, Any]:
    """(value, h5py dtype) to store for an attribute of schema type ``kind``."""
    if kind == "int64":
        return np.int64(int(value)), np.dtype("<i8")
    if kind == "float64":
        return np.float64(value), np.dtype("<f8")
    if kind == "json":
        return _text_attr(canonical_json(value))
    return _text_attr(str(value))


def _write_attrs(obj: Any, values: Mapping[str, tuple[Any, Any]]) -> None:
    for name in sorted(values):
        data, dtype = values[name]
        obj.attrs.create(name, data, dtype=dtype)


def _create_group(parent: h5py.Group, name: str) -> h5py.Group:
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    gcpl.set_attr_phase_change(COMPACT_ATTRIBUTES, COMPACT_ATTRIBUTES - 8)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode("utf-8"), gcpl=gcpl))


_HDF5: Any = None  # the ctypes handle, once looked up (False: not reachable)


def _hdf5_library():
    """The HDF5 library h5py is linked with, through ctypes (dlsym on h5py's own extension also
    searches what it links), or None where that fails."""
    global _HDF5
    if _HDF5 is None:
        try:
            import ctypes

            import h5py.h5f

            lib = ctypes.CDLL(h5py.h5f.__file__)
            lib.H5Fset_dset_no_attrs_hint.argtypes = [ctypes.c_int64, ctypes.c_uint]
            _HDF5 = lib
        except (OSError, AttributeError):
            _HDF5 = False
    return _HDF5 or None


def _new_file(name: str) -> h5py.File:
    """An empty in-memory HDF5 file for :func:`write_artifact`: the pinned format, no times,
    compact attributes on the root and minimized dataset headers (see the module notes)."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_fapl_core(64 * 1024, False)
    fapl.set_libver_bounds(h5py.h5f.LIBVER_V110, h5py.h5f.LIBVER_V110)
    fcpl = h5py.h5p.create(h5py.h5p.FILE_CREATE)
    fcpl.set_obj_track_times(False)
    fcpl.set_attr_phase_change(COMPACT_ATTRIBUTES, COMPACT_ATTRIBUTES - 8)
    f = h5py.File(h5py.h5f.create(name.encode("utf-8"), h5py.h5f.ACC_TRUNC, fcpl=fcpl, fapl=fapl))
    _minimize_headers(f)
    return f


def _minimize_headers(f: h5py.File) -> None:
    """Datasets created in ``f`` get object headers sized to their messages (HDF5 >= 1.10.5);
    left as HDF5's default where the library cannot be reached (valid files, a few KB larger, and
    so other bytes than elsewhere: h5py's wheels and distribution builds all link it)."""
    lib = _hdf5_library()
    if lib is not None and lib.H5Fset_dset_no_attrs_hint(f.id.id, 1) < 0:
        raise ArtifactError(f.filename, "HDF5 refused minimized dataset headers")


def _write_dataset(group: h5py.Group, name: str, arr: np.ndarray, declared: str, columns: bool = False,
                   gzip_level: int = GZIP_LEVEL) -> None:
    if declared == "string":
        # Fixed-length UTF-8, width = longest encoded string, NUL padded: the
        # bytes sit in checksummed chunks.  (Variable-length strings live in
        # the global heap, which has no checksum; HDF5 2.0 was seen to hang
        # reading a damaged one.)
        encoded = [s.encode("utf-8") for s in arr.reshape(-1)]
        width = max([1] + [len(b) for b in encoded])
        dtype = h5py.string_dtype("utf-8", length=width)
        arr = np.array(encoded, dtype=dtype).reshape(arr.shape)
    else:
        dtype = arr.dtype
    if arr.size == 0:
        group.create_dataset(name, shape=arr.shape, dtype=dtype, track_times=False)
        return
    if arr.ndim == 0:  # scalar datasets cannot be chunked: contiguous, no checksum
        group.create_dataset(name, data=arr, dtype=dtype, track_times=False)
        return
    kwargs: dict[str, Any] = dict(chunks=_chunks_for(arr.shape, arr.dtype.itemsize, columns), fletcher32=True)
    if arr.nbytes > COMPRESS_MIN_BYTES:
        kwargs.update(compression="gzip", compression_opts=gzip_level,
                      shuffle=arr.dtype.itemsize > 1 and declared != "string")
    group.create_dataset(name, data=arr, dtype=dtype, track_times=False, **kwargs)


def write_artifact(path: str | os.PathLike, schema: str,
                   groups: Mapping[str, Mapping[str, np.ndarray | list[str]]], *,
                   params: Mapping[str, Any], inputs: Mapping[str, str],
                   attrs: Mapping[str, Any] | None = None, version: str | None = None) -> None:
    """Validate ``groups``/``attrs`` against ``schema`` and write them atomically.

    ``groups`` maps schema group paths to ``{dataset: array or list of str}``;
    ``params`` are the stage options (stored as canonical JSON), ``inputs``
    ``{input name: sha256 hex}``; ``attrs`` holds the schema's attributes
    (``"name"`` at the root, ``"group/name"`` on a group).  Arrays are cast
    to the declared dtype when that keeps their values.  Raises
    :class:`ArtifactError` (nothing is written) when the data is invalid,
    and ``OSError`` when the destination cannot be written (the target is
    then left as it was).  Identical data gives a byte-identical file.
    """
    path = Path(path)
    try:
        doc = load_schema(schema, version)
    except SchemaError as exc:
        raise ArtifactError(path, exc.problem) from None

    problems: list[str] = []
    if not isinstance(params, Mapping):
        problems.append(f"params: expected a dict, got {type(params).__name__}")
        params_json = "{}"
    else:
        try:
            params_json = canonical_json(dict(params))
        except (TypeError, ValueError) as exc:
            problems.append(f"params: not JSON serialisable ({exc})")
            params_json = "{}"
    inputs_clean: dict[str, str] = {}
    if not isinstance(inputs, Mapping):
        problems.append(f"inputs: expected a dict, got {type(inputs).__name__}")
    else:
        for key, digest in inputs.items():
            if not isinstance(digest, str) or not _HEX64_RE.match(digest):
                problems.append(f"inputs: {key!r} is not a sha256 hex digest: {digest!r:.80}")
            else:
                inputs_clean[str(key)] = digest.lower()
    arrays, attrs_by_group, data_problems = _prepare(doc, groups, attrs)
    problems += data_problems
    if problems:
        raise ArtifactError.from_problems(path, problems)

    decls = _attr_decls(doc)
    # the digest of what a reader will get back: attributes as they decode
    decoded = {g: {n: _decode_attr(decls[g][n]["type"], _encode_attr(decls[g][n]["type"], v)[0])[0]
                   for n, v in vals.items()} for g, vals in attrs_by_group.items()}
    digest = content_digest(doc, json.loads(params_json), inputs_clean, decoded, arrays)
    root_attrs = {
        "content_sha256": _text_attr(digest),
        "schema": _text_attr(doc["schema"]),
        "schema_version": _text_attr(_norm_version(doc["version"])),
        "producer": _text_attr(str(__version__)),
        "params": _text_attr(params_json),
        "inputs": _text_attr(canonical_json(inputs_clean)),
    }
    for name, value in attrs_by_group.get("", {}).items():
        root_attrs[name] = _encode_attr(decls[""][name]["type"], value)

    # every schema group plus its parents, parents first, in sorted order
    all_groups = set()
    for gname in doc.get("groups", {}):
        parts = gname.split("/")
        all_groups.update("/".join(parts[: i + 1]) for i in range(len(parts)))

    gzip_level = int(doc.get("gzip_level", GZIP_LEVEL))

    def write(tmp: Path) -> None:
        # Built in memory, then written with plain file I/O: a full disk is
        # then one OSError, where HDF5 writing to the disk itself printed
        # tracebacks from its destructors and then crashed (SIGSEGV).
        with _new_file(tmp.name) as f:
            _write_attrs(f, root_attrs)
            handles: dict[str, h5py.Group] = {"": f["/"]}
            for gname in sorted(all_groups, key=lambda g: g.split("/")):
                parent, _, leaf = gname.rpartition("/")
                handles[gname] = _create_group(handles[parent], leaf)
            for gname in sorted(doc.get("groups", {})):
                g = handles[gname]
                gattrs = {name: _encode_attr(decls[gname][name]["type"], value)
                          for name, value in attrs_by_group.get(gname, {}).items()}
                _write_attrs(g, gattrs)
                datasets = doc["groups"][gname].get("datasets", {})
                for dname in sorted(datasets):
                    if (gname, dname) in arrays:
                        _write_dataset(g, dname, arrays[(gname, dname)], datasets[dname]["dtype"],
                                       datasets[dname].get("chunk_columns", False), gzip_level)
            f.flush()
            image = f.id.get_file_image()
        with open(tmp, "wb") as out:
            out.write(image)

    atomic_write(path, write)


# --------------------------------------------------------------------------
# reader


@dataclass
class Artifact:
    """A validated artifact read into memory.

    ``groups`` maps group path to ``{dataset: array}``; string datasets are
    object arrays of ``str``.  ``attrs`` holds the schema attributes
    (``"name"`` root, ``"group/name"`` group), decoded to Python values.
    ``artifact["group/dataset"]`` gives one dataset.
    """

    path: str
    schema: str
    version: str
    producer: str
    params: dict
    inputs: dict
    attrs: dict = field(default_factory=dict)
    groups: dict = field(default_factory=dict)
    #: the verified content digest; None for a file without one (written by
    #: nmcompile 0.2.0 or older, or a newer minor version this build cannot hash)
    content_sha256: str | None = None

    def __getitem__(self, key: str) -> np.ndarray:
        group, name = _split_key(key)
        try:
            return self.groups[group][name]
        except KeyError:
            raise KeyError(f"{self.path}: no dataset {key!r} "
                           f"(has: {', '.join(self.dataset_names()) or 'none'})") from None

    def __contains__(self, key: object) -> bool:
        if not isinstance(key, str):
            return False
        group, name = _split_key(key)
        return name in self.groups.get(group, {})

    def dataset_names(self) -> list[str]:
        """All ``"group/dataset"`` keys, sorted."""
        return sorted(_label(g, d) for g, ds in self.groups.items() for d in ds)


@dataclass
class _Walk:
    """What :func:`_walk` found: groups and datasets by path, and the objects that make a
    file unsafe to read (``unsafe``) or merely invalid (``other``)."""

    groups: dict[str, h5py.Group] = field(default_factory=dict)
    datasets: dict[tuple[str, str], h5py.Dataset] = field(default_factory=dict)
    unsafe: list[str] = field(default_factory=list)   # links, VDS, external storage
    other: list[str] = field(default_factory=list)    # odd objects (named types…)


def _walk(f: h5py.File) -> _Walk:
    """Inventory the file through the low-level link API, following hard
    links only; nothing is resolved through soft or external links and no
    dataset data is read."""
    out = _Walk()
    def key(obj: Any) -> tuple[int, int]:
        info = h5py.h5o.get_info(obj)
        return info.fileno, info.addr

    root = f["/"]
    seen: dict[tuple[int, int], str] = {key(root.id): "/"}
    stack: list[tuple[str, h5py.Group]] = [("", root)]
    while stack:
        gpath, group = stack.pop()
        out.groups[gpath] = group
        for raw in sorted(_link_names(group)):
            name = raw.decode("utf-8", "replace")
            label = _label(gpath, name)
            ltype = group.id.links.get_info(raw).type
            if ltype == h5py.h5l.TYPE_EXTERNAL:
                fname, target = group.id.links.get_val(raw)
                desc = f"external link to {fname.decode('utf-8', 'replace')}:{target.decode('utf-8', 'replace')}"
                out.unsafe.append(f"{label}: {desc} (links to other files are not allowed)")
                continue
            if ltype == h5py.h5l.TYPE_SOFT:
                target = group.id.links.get_val(raw).decode("utf-8", "replace")
                out.unsafe.append(f"{label}: soft link to {target!r} (links are not allowed in artifacts)")
                continue
            if ltype != h5py.h5l.TYPE_HARD:
                out.unsafe.append(f"{label}: user-defined link type {ltype} (not allowed)")
                continue
            obj = h5py.h5o.open(group.id, raw)
            otype = h5py.h5i.get_type(obj)
            if otype == h5py.h5i.GROUP:
                where = seen.get(key(obj))
                if where is not None:  # a second hard link to a group (maybe a cycle)
                    out.other.append(f"{label}: second link to group {where!r}, not allowed")
                    continue
                seen[key(obj)] = label
                stack.append((label, h5py.Group(obj)))
            elif otype == h5py.h5i.DATASET:
                dset = h5py.Dataset(obj)
                problem = _unsafe_dataset(dset)
                if problem:
                    out.unsafe.append(f"{label}: {problem}")
                else:
                    out.datasets[(gpath, name)] = dset
            else:
                out.other.append(f"{label}: named datatype or other object, not allowed")
    return out


def _link_names(group: h5py.Group) -> list[bytes]:
    names: list[bytes] = []
    group.id.links.iterate(lambda n: names.append(n))
    return names


def _unsafe_dataset(dset: h5py.Dataset) -> str | None:
    """Why reading this dataset could touch other files or plugins, if so."""
    dcpl = dset.id.get_create_plist()
    if dcpl.get_layout() == h5py.h5d.VIRTUAL or dset.is_virtual:
        return "virtual dataset (maps data from other files; not allowed)"
    if dcpl.get_external_count() > 0 or dset.external:
        names = ", ".join(str(e[0]) for e in (dset.external or []))
        return f"external raw storage in {names or 'another file'} (not allowed)"
    for i in range(dcpl.get_nfilters()):
        code, _flags, _values, fname = dcpl.get_filter(i)
        if code not in _ALLOWED_FILTERS:
            return f"uses HDF5 filter {fname.decode('utf-8', 'replace') or '?'} (id {code}), not allowed"
    return None


def _decode_str(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == () and value.dtype.kind in "OSU":
        return _decode_str(value[()])
    return value


def _decode_attr(kind: str, value: Any) -> tuple[Any, str | None]:
    """Stored attribute -> (Python value, problem)."""
    value = _decode_str(value)
    if isinstance(value, np.ndarray):
        if value.shape != ():
            return value, f"expected a scalar {kind}, got an array of shape {list(value.shape)}"
        value = value[()]
    if kind == "string":
        return (value, None) if isinstance(value, str) else (value, f"expected string, got {type(value).__name__}")
    if kind == "int64":
        if isinstance(value, np.integer) and not isinstance(value, np.bool_):
            return int(value), None
        return value, f"expected int64, got {type(value).__name__}"
    if kind == "float64":
        if isinstance(value, (np.floating, np.integer)) and not isinstance(value, np.bool_):
            return float(value), None
        return value, f"expected float64, got {type(value).__name__}"
    if not isinstance(value, str):
        return value, f"expected a JSON string, got {type(value).__name__}"
    try:
        return json.loads(value), None
    except ValueError as exc:
        return value, f"invalid JSON ({exc})"


@dataclass
class _Inspection:
    path: str
    problems: list[str] = field(default_factory=list)
    schema: str | None = None
    version: str | None = None
    artifact: Artifact | None = None


def _resolve_schema(name: str, version: str) -> tuple[dict | None, bool, str | None]:
    """(document, extras allowed, problem) for a file's schema and version."""
    versions = known_schemas().get(name)
    if not versions:
        known = ", ".join(known_schemas()) or "none"
        return None, False, f"unknown schema {name!r} (this build knows: {known})"
    try:
        major, minor = _parse_version(version)
    except SchemaError as exc:
        return None, False, exc.problem
    try:
        return _resolve_known(name, versions, major, minor)
    except SchemaError as exc:  # a broken schema document in this build
        return None, False, exc.problem


def _resolve_known(name: str, versions: list[str], major: int, minor: int
                   ) -> tuple[dict | None, bool, str | None]:
    norm = f"{major}.{minor}"
    if norm in versions:
        return load_schema(name, norm), False, None
    parsed = [_parse_version(v) for v in versions]
    newest_major = max(p[0] for p in parsed)
    if major > newest_major:
        return None, False, (f"written by a newer nmcompile: schema {name} {norm}, "
                             f"this build reads up to {newest_major}.x")
    older = [p for p in parsed if p[0] == major and p[1] < minor]
    if older:
        best = max(older)
        return load_schema(name, f"{best[0]}.{best[1]}"), True, None
    return None, False, (f"unsupported version {norm} of schema {name} "
                         f"(this build reads {', '.join(versions)})")


def _inspect(path: str | os.PathLike, expected_schema: str | None = None, *,
             keep_data: bool = True) -> _Inspection:
    """Open, walk, validate and read a file; collects problems, never raises
    for a bad file (``keep_data=False`` reads and checks but drops the data)."""
    path = Path(path)
    result = _Inspection(str(path))
    problems = result.problems
    if not path.exists():
        problems.append("no such file")
        return result
    if path.is_dir():
        problems.append("is a folder, not an artifact file")
        return result
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError as exc:
        problems.append(f"cannot read file ({_one_line(exc)})")
        return result
    if not is_hdf5:
        problems.append("not an HDF5 file" + (" (empty file)" if path.stat().st_size == 0 else ""))
        return result
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        problems.append(f"damaged or truncated HDF5 file ({_one_line(exc)})")
        return result
    try:
        with f:
            _inspect_open(f, result, expected_schema, keep_data)
    except (OSError, KeyError, RuntimeError, ValueError) as exc:
        # metadata damage surfacing after open (checksums, truncation, bad messages)
        problems.append(f"damaged HDF5 file ({type(exc).__name__}: {_one_line(exc)})")
    return result


def _inspect_open(f: h5py.File, result: _Inspection, expected_schema: str | None,
                  keep_data: bool) -> None:
    """Validate an open file into ``result``: the checks below in order, each
    stage only when the ones before it left the file worth looking at."""
    problems = result.problems
    walk = _walk(f)
    if walk.unsafe:
        problems.extend(walk.unsafe)
        return  # never read data from a file that could pull in other files
    root = {name: f.attrs[name] for name in f.attrs}
    found = _identify_schema(root, result, expected_schema)
    if found is None:
        return
    doc, allow_extra = found
    implicit = _implicit_attrs(root, problems)
    attrs_by_group = _schema_attrs(doc, walk, root, allow_extra, problems)
    if not allow_extra:
        problems.extend(_extra_objects(doc, walk))
    items = _schema_datasets(doc, walk, problems)
    problems.extend(_check_structure(doc, items, from_file=True))
    if problems:
        return
    arrays = _read_datasets(doc, items, problems)
    if problems:
        return
    problems.extend(_check_offsets(doc, arrays))
    if problems:
        return
    digest = _verified_digest(root, doc, allow_extra, implicit, attrs_by_group, arrays, problems)
    if problems or not keep_data:
        return
    result.artifact = _artifact(result, doc, implicit, attrs_by_group, arrays, walk)
    result.artifact.content_sha256 = digest


def _verified_digest(root: dict, doc: dict, allow_extra: bool, implicit: dict, attrs_by_group: dict,
                     arrays: dict, problems: list[str]) -> str | None:
    """The file's @content_sha256 once the content is hashed and matches it
    (a mismatch is appended to ``problems``); None when it has none, or when
    it follows a newer minor schema whose extra objects this build cannot hash."""
    if "content_sha256" not in root or allow_extra:
        return None
    recorded = _decode_str(root["content_sha256"])
    actual = content_digest(doc, implicit["params"], implicit["inputs"], attrs_by_group, arrays)
    if recorded != actual:
        problems.append("content does not match its @content_sha256 (edited or damaged after it was written)")
        return None
    return actual


def _identify_schema(root: dict, result: _Inspection, expected_schema: str | None
                     ) -> tuple[dict, bool] | None:
    """The schema document that @schema/@schema_version name, and whether extra objects are
    allowed (a newer minor version); None, the problem appended, when the file has no usable
    one. Sets ``result.schema`` and ``result.version`` as far as they are known."""
    problems = result.problems
    if "schema" not in root:
        problems.append("missing 'schema' attribute (not an nmcompile artifact)")
        return None
    name = _decode_str(root["schema"])
    version = _decode_str(root.get("schema_version"))
    if not isinstance(name, str):
        problems.append("@schema: not a string")
        return None
    result.schema = name
    if version is None:
        problems.append("missing 'schema_version' attribute")
        return None
    result.version = version = str(version)
    if expected_schema is not None and name != expected_schema:
        problems.append(f"expected schema {expected_schema}, file is {name} {version}")
        return None
    doc, allow_extra, problem = _resolve_schema(name, version)
    if problem:
        problems.append(problem)
        return None
    return doc, allow_extra


def _implicit_attrs(root: dict, problems: list[str]) -> dict[str, Any]:
    """The decoded @producer (text), @params and @inputs (JSON objects); problems appended."""
    implicit: dict[str, Any] = {}
    for key in ("producer", "params", "inputs"):
        if key not in root:
            problems.append(f"@{key}: required attribute missing")
            continue
        value = _decode_str(root[key])
        if not isinstance(value, str):
            problems.append(f"@{key}: expected string, got {type(value).__name__}")
            continue
        if key != "producer":
            try:
                value = json.loads(value)
            except ValueError as exc:
                problems.append(f"@{key}: invalid JSON ({_one_line(exc)})")
                continue
            if not isinstance(value, dict):
                problems.append(f"@{key}: expected a JSON object")
                continue
        implicit[key] = value
    return implicit


def _implicit_parents(sgroups: Mapping[str, Any]) -> set[str]:
    """Parent paths of the schema groups ("" included): present without being declared."""
    return {"/".join(g.split("/")[:i]) for g in sgroups for i in range(len(g.split("/")))}


def _schema_attrs(doc: dict, walk: _Walk, root: dict, allow_extra: bool,
                  problems: list[str]) -> dict[str, dict[str, Any]]:
    """Every group's stored attributes (declared ones decoded): {group: {name: value}}.
    Appends missing required groups, then attribute presence/type/extras, then undecodable values."""
    decls = _attr_decls(doc)
    attrs_by_group: dict[str, dict[str, Any]] = {}
    attr_problems: list[str] = []
    undecodable: set[str] = set()
    for gpath, group in sorted(walk.groups.items()):
        stored = root if gpath == "" else {n: group.attrs[n] for n in group.attrs}
        for aname, raw in stored.items():
            if gpath == "" and aname in IMPLICIT_ATTRIBUTES:
                continue
            decl = decls.get(gpath, {}).get(aname)
            if decl is None:
                attrs_by_group.setdefault(gpath, {})[aname] = raw
                continue
            value, problem = _decode_attr(decl["type"], raw)
            if problem:
                attr_problems.append(f"{_attr_label(gpath, aname)}: {problem}")
                undecodable.add(_attr_label(gpath, aname))
            attrs_by_group.setdefault(gpath, {})[aname] = value
    sgroups = doc.get("groups", {})
    for gname, gdoc in sgroups.items():
        if gname not in walk.groups:
            required = any(not d.get("optional", False) for d in gdoc.get("datasets", {}).values()) or \
                any(not a.get("optional", False) for a in gdoc.get("attributes", {}).values())
            if required:
                problems.append(f"{gname}: required group missing")
    missing_groups = {g for g in sgroups if g not in walk.groups}
    known_paths = set(decls) | _implicit_parents(sgroups)
    attr_check = _check_attrs(doc, {g: a for g, a in attrs_by_group.items() if g in known_paths},
                              allow_extra=allow_extra)
    # an undecodable value or a missing group is reported once, not again per attribute
    problems.extend(p for p in attr_check
                    if p.split(":", 1)[0] not in undecodable
                    and not any(p.startswith(f"{g}/@") for g in missing_groups))
    problems.extend(attr_problems)
    return attrs_by_group


def _extra_objects(doc: dict, walk: _Walk) -> list[str]:
    """Groups, datasets and dataset attributes the schema does not declare, and odd objects."""
    problems: list[str] = []
    sgroups = doc.get("groups", {})
    implicit_parents = _implicit_parents(sgroups)
    for gpath in sorted(set(walk.groups) - set(sgroups) - implicit_parents):
        problems.append(f"{gpath}: group not in schema")
    for (gpath, dname), dset in sorted(walk.datasets.items()):
        in_schema = gpath in sgroups and dname in sgroups[gpath].get("datasets", {})
        # datasets inside an extra group are covered by "group not in schema"
        if not in_schema and (gpath in sgroups or gpath in implicit_parents):
            problems.append(f"{_label(gpath, dname)}: dataset not in schema")
        if len(dset.attrs):
            problems.append(f"{_label(gpath, dname)}: has attributes not in schema "
                            f"({', '.join(sorted(dset.attrs))})")
    problems.extend(walk.other)
    return problems


def _schema_datasets(doc: dict, walk: _Walk, problems: list[str]) -> dict[tuple[str, str], h5py.Dataset]:
    """The file's datasets the schema declares, in schema order; missing required ones appended."""
    items: dict[tuple[str, str], h5py.Dataset] = {}
    for gname, gdoc in doc.get("groups", {}).items():
        for dname, ddoc in gdoc.get("datasets", {}).items():
            dset = walk.datasets.get((gname, dname))
            if dset is not None:
                items[(gname, dname)] = dset
            elif gname in walk.groups and not ddoc.get("optional", False):
                problems.append(f"{_label(gname, dname)}: required dataset missing")
    return items


def _read_datasets(doc: dict, items: Mapping[tuple[str, str], h5py.Dataset],
                   problems: list[str]) -> dict[tuple[str, str], np.ndarray]:
    """Dataset contents in native byte order (strings as object arrays of str); HDF5
    verifies the checksums here, and a dataset that fails is appended as corrupted."""
    sgroups = doc.get("groups", {})
    arrays: dict[tuple[str, str], np.ndarray] = {}
    for (gname, dname), dset in items.items():
        declared = sgroups[gname]["datasets"][dname]["dtype"]
        try:
            if declared == "string":
                arr = dset.asstr()[()] if dset.size else np.empty(dset.shape, dtype=object)
                arr = np.asarray(arr, dtype=object)
            else:
                arr = np.asarray(dset[()])
                arr = arr.astype(arr.dtype.newbyteorder("="), copy=False)
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            problems.append(f"{_label(gname, dname)}: data unreadable, file corrupted "
                            f"(checksum or decompression failed: {_one_line(exc)})")
            continue
        arrays[(gname, dname)] = arr
    return arrays


def _artifact(result: _Inspection, doc: dict, implicit: dict, attrs_by_group: dict,
              arrays: dict, walk: _Walk) -> Artifact:
    """The validated file as an :class:`Artifact` (declared attributes only)."""
    decls = _attr_decls(doc)
    groups_out: dict[str, dict[str, np.ndarray]] = {g: {} for g in doc.get("groups", {}) if g in walk.groups}
    for (gname, dname), arr in arrays.items():
        groups_out[gname][dname] = arr
    flat_attrs = {}
    for gpath, values in attrs_by_group.items():
        for aname, value in values.items():
            if aname in decls.get(gpath, {}):
                flat_attrs[_label(gpath, aname)] = value
    return Artifact(
        path=result.path, schema=result.schema, version=result.version, producer=implicit["producer"],
        params=implicit["params"], inputs=implicit["inputs"], attrs=flat_attrs, groups=groups_out)


def read_artifact(path: str | os.PathLike, schema: str | None = None) -> Artifact:
    """Read and fully validate an artifact (optionally of a given schema).

    Raises :class:`ArtifactError` with a one-line message on any problem:
    not HDF5 / truncated / corrupted, unknown or newer-major schema, links or
    storage that reach other files, shape/dtype/offset mismatches, missing
    datasets or attributes.
    """
    result = _inspect(path, schema)
    if result.problems:
        raise ArtifactError.from_problems(result.path, result.problems)
    assert result.artifact is not None
    return result.artifact


def stored_bytes(path: str | os.PathLike) -> dict[str, int]:
    """``{"group/dataset": bytes}``: what each dataset of an artifact takes in the file
    (its chunks as stored, after compression; HDF5's metadata is not counted), sorted.
    Raises :class:`ArtifactError` for a file that is not safe or not HDF5."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            walk = _walk(f)
            if walk.unsafe:
                raise ArtifactError.from_problems(path, walk.unsafe)
            return {_label(g, d): int(ds.id.get_storage_size()) for (g, d), ds in sorted(walk.datasets.items())}
    except OSError as exc:
        raise ArtifactError(path, f"cannot read file ({_one_line(exc)})") from None


def check_artifact(path: str | os.PathLike) -> dict:
    """Validate a file and report, never raising for a bad file:
    ``{"file", "valid", "schema", "version", "problems"}``."""
    try:
        result = _inspect(path, keep_data=False)
        problems = [_one_line(p) for p in result.problems]
        schema, version = result.schema, result.version
    except Exception as exc:  # noqa: BLE001 - a checker must report, not crash
        problems = [f"cannot check file ({type(exc).__name__}: {_one_line(exc)})"]
        schema = version = None
    return {"file": str(path), "valid": not problems, "schema": schema,
            "version": version, "problems": problems}
