"""Forks of this process that compute one thing each and send it back (the read's face conversion,
the Seam Graph's parts and the per-patch stages at -j).

``possible()`` says whether this process may fork; ``start_each(fn, argss)`` forks one child per
argument tuple, the collector frozen meanwhile; ``start(fn, *args)`` forks one. The child runs
``fn(*args)`` and pickles the result into an unnamed temporary file, then exits without unwinding
(no atexit handlers, no buffered output written twice). ``result(fork)`` waits for it and gives
the result, or None when the child did not come back whole (killed, crashed, raised): the caller
then computes that share itself; ``stop(fork)`` kills and reaps it, and ``stopped_on_error(forks)``
does that to all of them when the parent's own share raises. A child dies
with its parent (PR_SET_PDEATHSIG), so killing a compile kills its forks.

A fork copies only the calling thread (and another thread's locks with it): callers fork only
where ``possible()`` (no other thread), and ``start_each`` freezes the collector around the forks
(``gc.freeze``), so that the children do not touch, and copy, the pages of every inherited object.
"""

from __future__ import annotations

import gc
import os
import pickle
import signal
import sys
import tempfile
import threading
from contextlib import contextmanager

__all__ = ["possible", "result", "start", "start_each", "stop", "stopped_on_error"]


def possible() -> bool:
    """Whether this process may fork: it can, and it has no other thread."""
    return hasattr(os, "fork") and threading.active_count() == 1


def start_each(fn, argss) -> list:
    """``start(fn, *args)`` for each ``args`` of ``argss``, the collector frozen meanwhile."""
    gc.freeze()  # the children's collector then leaves the inherited objects (and their pages) alone
    try:
        return [start(fn, *args) for args in argss]
    finally:
        gc.unfreeze()


def start(fn, *args):
    """A fork running ``fn(*args)``: (pid, its result's file)."""
    box = tempfile.TemporaryFile()
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:
        status = 1
        try:
            try:
                import ctypes

                ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: die with the parent
            except (OSError, AttributeError):
                pass
            if os.getppid() != parent:  # the parent went before the signal was armed
                os._exit(1)
            pickle.dump(fn(*args), box, protocol=pickle.HIGHEST_PROTOCOL)
            box.flush()
            status = 0
        except BaseException:  # anything: the parent computes this share itself
            pass
        finally:
            os._exit(status)
    return pid, box


def result(fork):
    """The fork's result, or None when it did not come back whole."""
    pid, box = fork
    while True:
        try:
            _, status = os.waitpid(pid, 0)
            break
        except InterruptedError:
            continue
    try:
        if os.waitstatus_to_exitcode(status) != 0:
            return None
        box.seek(0)
        return pickle.load(box)
    except Exception:
        return None
    finally:
        box.close()


def stop(fork) -> None:
    """Kill the fork and reap it (its result is not wanted)."""
    try:
        os.kill(fork[0], signal.SIGKILL)
    except ProcessLookupError:
        pass
    result(fork)


@contextmanager
def stopped_on_error(forks: list):
    """The parent's own share of the work: if it raises, ``forks`` are killed and reaped first, so
    that none outlives the error (a library caller's process goes on)."""
    try:
        yield
    except BaseException:
        for fork in forks:
            stop(fork)
        raise
