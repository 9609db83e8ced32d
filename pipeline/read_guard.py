"""The read stage's OCCT work in a supervised child process.

OCCT runs native code on files nmcompile did not write: a hostile or broken
model can segfault it, make it loop forever or grow to 12 GB. ``guarded_read``
runs ``read.read`` in a child (a fork of this process where no other thread
runs; else ``python -m nmcompile.read_guard``) and turns each of those into a
one-line ``BadInputError`` (exit 65) naming the file:

- killed by a signal: "OCCT crashed reading it (signal 11, SIGSEGV)";
- past the time limit, or past the memory limit (the child's resident size,
  polled from /proc every 50 ms, plus the private memory of the forks that
  convert its faces at -j, every second: walking their page tables more often
  slowed them by about 10 %): killed, and said so.

Limits default to what the file's size warrants (``default_limits``) and are
overridden by ``RunContext.read_timeout_s`` / ``read_memory_mb``. The child
sends its log records (skipped-face warnings, OCCT's DEBUG chatter) back line
by line, re-logged under their own logger names, so they survive a crash; its
result (or its ``NmError``, re-raised here with the same class and message)
comes back pickled through an unnamed temporary file, which leaves nothing
behind even when either side is killed. The child dies with its parent
(``PR_SET_PDEATHSIG``, and a watch on its parent id where that is missing);
Ctrl-C is the parent's to handle: the child ignores SIGINT and is killed when
the parent's wait is interrupted.

Test hook (for tests only): ``NMCOMPILE_READ_GUARD_TEST_CRASH`` set to
``segv``, ``abort``, ``hang`` or ``memory`` makes the child crash, hang or
grow before it reads anything.

Separate from ``read`` because it is about processes, not models; the read
artifact is byte-identical either way (``read()`` itself stays in-process).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import pickle
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import errors, forks
from .errors import BadInputError

__all__ = ["default_limits", "guarded_read"]

log = logging.getLogger("nmcompile.read")

_MARK = "\x1enmlog "  # starts each log record the child sends (other output is OCCT's)
_TEST_HOOK = "NMCOMPILE_READ_GUARD_TEST_CRASH"
_EX_NO_ROOM = errors.EX_IOERR  # the child's exit status when it cannot write its result
MB = 1 << 20


def default_limits(size_bytes: int) -> tuple[float, float]:
    """(seconds, MB) a read of a file this size may take.

    Measured on a 2-core machine: 0.3-3.6 MB models read in 4-14 s at a peak
    of 0.4 GB (the child's imports alone are about 0.15 GB). The defaults
    leave 10-30x room for slower machines and OCCT's worst models: 120 s +
    60 s per MB (at most 2 h) and 2 GiB + 1 GiB per MB (at most 3/4 of the
    machine's memory, and 32 GiB), well under the 6 and 12 GB the runaway
    mutants of issue 13 reached before anything stopped them.
    """
    mb = size_bytes / MB
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / MB
    except (ValueError, OSError, AttributeError):
        total = 64 * 1024
    return min(120.0 + 60.0 * mb, 7200.0), min(2048.0 + 1024.0 * mb, 0.75 * total, 32768.0)


def guarded_read(path, options, timeout_s: float | None = None, memory_mb: float | None = None, jobs: int = 1):
    """``read.read(path, options, jobs)`` in a supervised child; the same ReadResult or error."""
    from .read import _model_path

    options.validate()
    path = _model_path(path)  # a missing file is said here, without a child
    t_def, m_def = default_limits(path.stat().st_size)
    timeout_s = t_def if timeout_s is None else float(timeout_s)
    memory_mb = m_def if memory_mb is None else float(memory_mb)
    request = dict(path=str(path), options=options.as_dict(), ppid=os.getpid(), jobs=int(jobs),
                   levels={n: logging.getLogger(n).getEffectiveLevel() for n in ("nmcompile", "nmcompile.read")})
    with tempfile.TemporaryFile() as box:  # unnamed: nothing to clean up, whatever is killed
        request["fd"] = box.fileno()
        proc = _fork_child(request) if forks.possible() else _spawn_child(request)
        try:
            over, tail = _supervise(proc, timeout_s, memory_mb)
        finally:
            if proc.poll() is None:  # interrupted (Ctrl-C), or over a limit
                proc.kill()
            proc.wait()
            proc.stdout.close()
        mb = path.stat().st_size / MB
        if over == "time":
            raise BadInputError(f"{path}: reading took longer than {timeout_s:g} s "
                                f"(the read time limit for this {mb:.2g} MB model)")
        if over == "memory":
            raise BadInputError(f"{path}: reading needed more than {memory_mb:.0f} MB of memory "
                                f"(the read memory limit for this {mb:.2g} MB model)")
        if proc.returncode < 0:
            sig = -proc.returncode
            try:
                name = signal.Signals(sig).name
            except ValueError:
                name = "unknown signal"
            raise BadInputError(f"{path}: OCCT crashed reading it (signal {sig}, {name})")
        if proc.returncode == _EX_NO_ROOM:
            raise OSError(errno.ENOSPC, "no room in the temporary folder for the read's result",
                          tempfile.gettempdir())
        box.seek(0)
        try:
            kind, *payload = pickle.load(box)
        except (EOFError, pickle.UnpicklingError):
            raise RuntimeError(f"the read process for {path} ended (status {proc.returncode}) without a result"
                               + (f": {tail}" if tail else "")) from None
    return _unpack(path, kind, payload)


def _spawn_child(request: dict):
    """The child as a fresh interpreter (``python -m nmcompile.read_guard``)."""
    return subprocess.Popen([sys.executable, "-m", "nmcompile.read_guard", json.dumps(request)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            pass_fds=(request["fd"],), close_fds=True)


def _fork_child(request: dict) -> "_Forked":
    """The child as a fork of this process, where no other thread runs (a fork
    copies only the calling thread, and another thread's locks with it): it
    starts with this process's imports and numba's compiled-code machinery
    already set up, where a fresh interpreter spent about a second on them
    before reading (numpy, numba and its CPU target, the kernels' cache)."""
    from .nurbs_kernels import span_basis  # numba's one-time set-up, inherited by the child

    span_basis(np.array([0.0, 1.0]), 0, 1, np.zeros(1), 0)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()  # or the child would write the parent's buffered output again
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: OCCT's stdout and stderr go to the pipe, as the spawned child's
        status = errors.EX_SOFTWARE  # anything escaping _child: a bug, and no result written
        try:
            os.close(r)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0)
            os.dup2(w, 1)
            os.dup2(w, 2)
            for fd in {null, w} - {0, 1, 2}:  # one of them may be a standard stream the parent had closed
                os.close(fd)
            _child(request)
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            status = 0
        finally:
            os._exit(status)  # never back into the parent's stack, its atexit handlers or buffers
    os.close(w)
    return _Forked(pid, r)


class _Forked:
    """The part of ``subprocess.Popen`` that ``guarded_read`` uses, for a forked child."""

    def __init__(self, pid: int, fd: int):
        self.pid, self.returncode = pid, None
        self.stdout = os.fdopen(fd, "rb", buffering=0)

    def poll(self):
        if self.returncode is None:
            done, status = os.waitpid(self.pid, os.WNOHANG)
            if done:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None):
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired("read child", timeout)
            time.sleep(0.005)
        return self.returncode

    def kill(self):
        if self.returncode is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _supervise(proc, timeout_s: float, memory_mb: float):
    """Relay the child's output to the log until it exits; ("time" | "memory" | None, last stray line)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline, buf, tail, fd = time.monotonic() + timeout_s, b"", "", proc.stdout.fileno()
    forks_mb, forks_at = 0.0, 0.0
    try:
        while True:
            eof = False
            for _ in sel.select(timeout=0.05):
                chunk = os.read(fd, 1 << 16)
                eof = not chunk
                buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                tail = _relay(line.decode("utf-8", "replace")) or tail
            if eof:  # the child closed its output: it is exiting (a kill now would look like a crash)
                if buf:
                    tail = _relay(buf.decode("utf-8", "replace")) or tail
                try:
                    proc.wait(max(deadline - time.monotonic(), 1.0))
                except subprocess.TimeoutExpired:
                    return "time", tail
                return None, tail
            if time.monotonic() > deadline:
                return "time", tail
            if time.monotonic() > forks_at:  # walking the forks' page tables slowed them by 10 %
                forks_mb, forks_at = _forks_mb(proc.pid), time.monotonic() + 1.0
            if _status_kb(proc.pid, (b"VmRSS:",)) / 1024.0 + forks_mb > memory_mb:
                return "memory", tail
    finally:
        sel.close()


def _relay(line: str):
    """Re-log one line of the child's output; a stray (non-record) line is returned."""
    if line.startswith(_MARK):
        name, level, msg = json.loads(line[len(_MARK):])
        logging.getLogger(name).log(level, "%s", msg)
        return None
    if line.strip():  # OCCT's own stderr, a Python warning: chatter, shown at -vv
        log.debug("read child: %s", line.rstrip())
        return line.strip()[:200]
    return None


def _forks_mb(pid: int) -> float:
    """The private memory of the descendants of ``pid`` in MB: the read's face conversion may run
    in forks of it (``cad_parallel``), whose inherited pages are the parent's until they write them."""
    total, todo = 0.0, _children(pid)
    while todo:
        p = todo.pop()
        total += _status_kb(p, (b"Private_Clean:", b"Private_Dirty:"), "smaps_rollup")  # one walk per fork
        todo += _children(p)
    return total / 1024.0


def _status_kb(pid: int, fields: tuple, name: str = "status") -> float:
    """The sum of ``fields`` (kB) in ``/proc/PID/NAME``, read once (0 once the process is gone)."""
    total = 0.0
    try:
        with open(f"/proc/{pid}/{name}", "rb") as f:
            for line in f:
                if line.startswith(fields):
                    total += float(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return total


def _children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children", "rb") as f:  # the read is single-threaded
            return [int(c) for c in f.read().split()]
    except (OSError, ValueError):
        return []


def _unpack(path: Path, kind: str, payload):
    if kind == "ok":
        return payload[0]
    if kind == "nmerror":  # the child's expected failure: same class, same message
        cls = getattr(errors, payload[0], None)
        if not (isinstance(cls, type) and issubclass(cls, errors.NmError)):
            cls = BadInputError
        raise cls(payload[1])
    if kind == "oserror":
        raise OSError(*payload)
    if kind == "memory":
        raise BadInputError(f"{path}: reading ran out of memory")
    raise RuntimeError(f"reading {path}: {payload[0]}")  # a bug in the child: exit 70, its text on -v


# --------------------------------------------------------------------------
# The child


class _Relay(logging.Handler):
    """Send each record to the parent as one line on the inherited stderr."""

    def __init__(self, stream):
        super().__init__()
        self.stream = stream

    def emit(self, record):
        try:
            self.stream.write(_MARK + json.dumps([record.name, record.levelno, record.getMessage()]) + "\n")
            self.stream.flush()
        except Exception:  # the parent is gone: nothing to tell
            pass


def _die_with_parent(ppid: int) -> None:
    """Die when the parent does: PR_SET_PDEATHSIG on Linux, else a watch on the parent id."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        import threading

        def watch():
            while os.getppid() == ppid:
                time.sleep(0.5)
            os._exit(1)

        threading.Thread(target=watch, daemon=True).start()
    if os.getppid() != ppid:  # the parent went before the signal was armed
        os._exit(1)


def _test_hook(what: str) -> None:
    if what == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    elif what == "abort":
        os.abort()
    elif what == "hang":
        while True:
            time.sleep(1)
    elif what == "memory":
        hog = []
        while True:
            hog.append(b"\1" * (64 * MB))  # written, so resident
            time.sleep(0.01)


def _child(request: dict) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    _die_with_parent(request["ppid"])
    relay = _Relay(os.fdopen(os.dup(2), "w", encoding="utf-8", errors="replace"))
    for name, level in request["levels"].items():
        lg = logging.getLogger(name)
        lg.setLevel(level)
        lg.handlers[:] = [relay] if name == "nmcompile" else []
        lg.propagate = name != "nmcompile"
    if os.environ.get(_TEST_HOOK):
        _test_hook(os.environ[_TEST_HOOK])
    from .read import ReadOptions, read

    try:
        out = ("ok", read(request["path"], ReadOptions(**request["options"]), jobs=request.get("jobs", 1)))
    except errors.NmError as exc:
        out = ("nmerror", type(exc).__name__, str(exc))
    except MemoryError:
        out = ("memory",)
    except OSError as exc:
        out = ("oserror", exc.errno, exc.strerror or str(exc), exc.filename)
    except Exception as exc:  # a bug: its text goes back for the one-line message
        import traceback

        logging.getLogger("nmcompile.read").debug("read child: %s", traceback.format_exc())
        out = ("bug", " ".join(f"{type(exc).__name__}: {exc}".split()))
    try:
        with os.fdopen(request["fd"], "wb") as f:
            pickle.dump(out, f, protocol=pickle.HIGHEST_PROTOCOL)
    except OSError as exc:  # no room for the result (a full temporary folder): the parent says so
        logging.getLogger("nmcompile.read").debug("read child: cannot hand back the result: %s", exc)
        os._exit(_EX_NO_ROOM)


if __name__ == "__main__":
    _child(json.loads(sys.argv[1]))
