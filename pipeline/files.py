"""Files that appear whole or not at all.

Every output nmcompile writes (artifacts, the published ``.nmpack``,
depfiles, patch-cache entries, reports, images) goes through
``atomic_write``: the data is written to a hidden temporary file beside the
target (``.NAME.PID.HEX.tmp``, which ``artifact.is_temp_path`` recognises
and ``check`` refuses), flushed to disk, then renamed over the target. A
crash or a full disk leaves the target as it was and no temporary file.

Example::

    atomic_write(out, lambda tmp: tmp.write_text("a: b\\n"))
    atomic_write(png, lambda tmp: image.save(tmp, format="PNG"))
"""

from __future__ import annotations

import errno
import hashlib
import os
import secrets
from pathlib import Path
from typing import Callable

__all__ = ["atomic_write", "atomic_write_bytes", "temp_path", "sha256_file"]


def _temp_name(name: str) -> str:
    return f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


def temp_path(path: Path) -> Path:
    return path.parent / _temp_name(path.name)


def atomic_write(path, write: Callable[[Path], object], *, durable: bool = True) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it over ``path``.

    durable: fsync the file and its folder (artifacts and published outputs;
    cache entries that can be recomputed skip it).
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():  # an output problem (OSError), not bad data
        raise FileNotFoundError(errno.ENOENT, "output folder does not exist", str(folder))
    tmp = temp_path(path)
    try:
        write(tmp)
        if durable:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        _give_up(tmp, exc, str(path))
        raise
    if durable:
        try:  # make the rename itself durable
            dfd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:  # pragma: no cover - file systems without dir fsync
            pass


def atomic_write_bytes(path, data: bytes) -> None:
    """``atomic_write(path, lambda tmp: tmp.write_bytes(data), durable=False)`` in a few system
    calls, for patch-cache entries, thousands per compile (an entry stored in 83 against 118 us
    through ``atomic_write``'s ``pathlib`` and checks). The folder must exist (else
    ``FileNotFoundError`` naming ``path``); no temporary file is left on any error."""
    path = os.fspath(path)
    folder, name = os.path.split(path)
    tmp = os.path.join(folder, _temp_name(name))
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        _give_up(tmp, exc, path)
        raise


def _give_up(tmp, exc: BaseException, path: str) -> None:
    """Remove the temporary file of a failed write; an OSError is raised again naming the
    target, not our temporary file (a full disk: "out.nmpack: No space left")."""
    try:
        os.unlink(tmp)
    except OSError:
        pass
    if isinstance(exc, OSError) and exc.errno is not None:
        raise OSError(exc.errno, exc.strerror, path) from None


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
