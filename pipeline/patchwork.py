"""Per-patch work for the driver: fixed chunks, joblib/dask, and a patch cache.

A per-patch stage (stretch, texfit) computes each patch from that patch's
data alone, so it can run on any subset of patches. The driver uses that
twice:

- parallel: the patches are cut into chunks of a FIXED size (independent of
  `-j` and of the backend) and mapped over forks of the driver (local
  processes, ``_in_forks``), joblib's loky pool (local processes where the
  driver has other threads and must not fork) or its dask backend (a
  dask.distributed cluster); results are concatenated in patch order, so the
  bytes do not depend on how the work was spread;
- incremental: each patch's result is stored under the sha256 of that
  patch's inputs and the stage options (`patch-cache/<stage>/` in the work
  folder), so recompiling an edited model recomputes only the patches whose
  geometry changed. An entry is used only when it carries its own key and
  the sha256 of its arrays and both match (``_load``); a damaged, edited or
  misplaced entry is recomputed and overwritten, never trusted, never fatal.

Tests check that all of this gives byte-identical artifacts.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import os
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from nmcompile import __version__

from . import forks as forks_
from .cpu_profile import check_worker, signature
from .files import atomic_write_bytes
from .model import CSR_KEYS, Patches

log = logging.getLogger("nmcompile")

CHUNK = 32  # patches per task: coarse enough for loky's ~80 us per task, fine enough to balance


def take(patches: dict, idx: np.ndarray) -> Patches:
    """The patch arrays of the patches ``idx`` (CSR aware)."""
    return Patches(patches).take(idx)


def patch_keys(stage: str, patches: dict, extra: dict, opts_json: str) -> list[str]:
    """sha256 per patch of its inputs (geometry + per-patch extras) and the options: the bytes of
    each array of the one-patch subset ``take(patches, [i])`` (its CSR rows and their offsets
    [0, n] included), by name, then each extra's row; read straight from the arrays, without
    making that subset (``_one_patch_key`` is that definition, kept for the tests)."""
    P = len(patches["degree_u"])
    if not P:
        return []
    head = f"{stage}|{__version__}|{signature()}|{opts_json}".encode()  # another arithmetic: other bytes
    parts = []  # (name, flat values, offsets (CSR) or None, is the CSR offsets themselves)
    offsets_of = {CSR_KEYS[k] for k in patches if k in CSR_KEYS}
    for k in sorted(take(patches, np.array([0]))):
        if k in _NOT_GEOMETRY:
            continue
        v = patches[k]
        if k in CSR_KEYS:
            parts.append((k.encode(), np.ascontiguousarray(v), np.asarray(patches[CSR_KEYS[k]], np.int64), False))
        elif k in offsets_of:
            parts.append((k.encode(), None, np.asarray(patches[k], np.int64), True))
        elif isinstance(v, list):
            parts.append((k.encode(), v, None, False))
        else:
            parts.append((k.encode(), np.ascontiguousarray(v), None, False))
    rows = [(k.encode(), np.ascontiguousarray(extra[k])) for k in sorted(extra)]
    keys = []
    for i in range(P):  # hashing is per patch; what it reads is slices, not a subset per patch
        h = hashlib.sha256(head)
        for name, v, off, is_off in parts:
            h.update(name)
            if is_off:
                h.update(np.array([0, off[i + 1] - off[i]], np.int64).tobytes())
            elif off is not None:
                h.update(v[off[i]:off[i + 1]].tobytes())
            elif isinstance(v, list):
                h.update(np.ascontiguousarray([v[i]]).tobytes())
            else:
                h.update(v[i:i + 1].tobytes())
        for name, v in rows:
            h.update(name)
            h.update(v[i].tobytes())
        keys.append(h.hexdigest())
    return keys


_NOT_GEOMETRY = ("face_id", "instance", "material")  # renumbering a model reuses its entries


def _one_patch_key(stage: str, patches: dict, extra: dict, opts_json: str, i: int) -> str:
    """The definition of ``patch_keys``' key of patch ``i`` (slow: a subset per patch)."""
    h = hashlib.sha256(f"{stage}|{__version__}|{signature()}|{opts_json}".encode())
    one = take(patches, np.array([i]))
    for k in sorted(one):
        if k in _NOT_GEOMETRY:
            continue
        h.update(k.encode())
        h.update(np.ascontiguousarray(one[k]).tobytes())
    for k in sorted(extra):
        h.update(k.encode())
        h.update(np.ascontiguousarray(extra[k][i]).tobytes())
    return h.hexdigest()


def map_patches(stage: str, fn, patches: dict, extra: dict, opts, ctx, split, merge):
    """Run `fn(patch_subset, extra_subset, opts)` over all patches.

    `split(result, subset)` turns a result for the patches of `subset` into
    one dict of arrays per patch; `merge(list of per-patch dicts)` builds the full result. Without a
    driver context this is simply `fn` on everything.
    """
    P = len(patches["degree_u"])
    work = getattr(ctx, "work_dir", None)
    parallel = ctx.parallel() if ctx is not None else None
    if work is None and parallel is None:
        return fn(patches, extra, opts)
    opts_json = json.dumps(_asdict(opts), sort_keys=True)
    keys = patch_keys(stage, patches, extra, opts_json) if work else [None] * P
    cache = Path(work) / "patch-cache" / stage if work else None
    per_patch: list = [None] * P
    if cache and not getattr(ctx, "force", False):
        rejected = 0
        for i, k in enumerate(keys):
            f = cache / f"{k}{ENTRY_SUFFIX}"
            if f.is_file():
                per_patch[i] = _load(f, k)
                rejected += per_patch[i] is None
        if rejected:
            log.info("%s: %d patch-cache entries damaged or not theirs; recomputed", stage, rejected)
    todo = np.array([i for i in range(P) if per_patch[i] is None], dtype=np.int64)
    if len(todo):
        chunks = [todo[j:j + CHUNK] for j in range(0, len(todo), CHUNK)]
        args = [(take(patches, c), {k: v[c] for k, v in extra.items()}) for c in chunks]
        jobs = int(getattr(ctx, "jobs", 1) or 1)

        def store(n: int, r) -> None:  # chunk n's patch-cache entries
            for i, d in zip(chunks[n], split(r, args[n][0])):
                _store(cache / f"{keys[i]}{ENTRY_SUFFIX}", d)

        stored = False
        if len(chunks) > 1 and jobs > 1 and not getattr(ctx, "scheduler", None) and forks_.possible():
            # each process writes the entries of the chunks it computed: the writes spread too
            results = _in_forks(stage, fn, args, opts, jobs, store if cache else None)
            stored = True
        elif parallel is not None and len(chunks) > 1:
            from joblib import delayed

            driver, arith = os.getpid(), signature()
            results = _run_parallel(parallel, [delayed(_in_worker)(driver, arith, stage, fn, p, e, opts)
                                               for p, e in args], ctx)
        else:
            results = [fn(p, e, opts) for p, e in args]
        for c, (psub, _), r in zip(chunks, args, results):
            for i, d in zip(c, split(r, psub)):
                per_patch[i] = d
                if cache and not stored:
                    _store(cache / f"{keys[i]}{ENTRY_SUFFIX}", d)
    if cache is not None:
        log.debug("%s: %d of %d patches from the patch cache", stage, P - len(todo), P)
    if ctx is not None:
        ctx.patch_reuse[stage] = int(P - len(todo))
    return merge(per_patch)


def _in_forks(stage: str, fn, args: list, opts, jobs: int, after=None) -> list:
    """``[fn(p, e, opts) for p, e in args]``, computed by the driver and ``jobs - 1`` forks of it;
    ``after(n, result)``, if given, runs in the process that computed chunk n, once it has.

    Each process takes the next chunk not yet taken (an index read from a shared pipe, one
    read per chunk: a pipe hands each byte to one reader), so that a slow chunk does not hold
    up the others, and returns the results of the chunks it took. A fork that does not come
    back (killed, crashed, its ``fn`` raised) loses its chunks: the driver computes them
    itself, and raises what ``fn`` raises. Which process computed a chunk changes nothing:
    a fork is the driver's own image, its arithmetic included.

    Contributor notes: measured against loky's pool at -j 2 on this 2-core machine (CLI,
    bench_ab): the car body's stretch 3.65 s in loky (the workers' start: imports, numba's
    cache loads, each worker once per stage's kernels), 1.57 s in forks, 2.0-2.2 s in one
    process; the pcb board's stretch 1.20 s in loky, 0.52 s in forks, 0.40-0.54 s in one process
    (its 1,476 planes are mostly the driver's patch keys and cache writes, which is why each
    process writes its own chunks' entries).
    """
    results: list = [None] * len(args)
    got = [False] * len(args)

    def one(n: int):
        p, e = args[n]
        r = fn(p, e, opts)
        if after is not None:
            after(n, r)
        return r

    # the first chunk here, before forking: the forks inherit what it loaded (numba's cached
    # kernels, the stage's imports) instead of each loading it again
    results[0], got[0] = one(0), True
    rest = list(range(1, len(args)))
    runs = min(jobs, len(rest))
    if runs < 2:  # one chunk left: a fork would only wait for it
        for i in rest:
            results[i] = one(i)
        return results
    tickets = _tickets(rest)
    # where the pipe cannot hold every ticket, each process has its fixed share
    shares = [None] * runs if tickets is not None else [rest[k::runs] for k in range(runs)]

    def work(share):
        done = {}
        while True:
            if tickets is None:
                if not share:
                    return done
                i = share.pop(0)
            else:
                try:
                    b = os.read(tickets, 4)
                except BlockingIOError:
                    return done
                if len(b) < 4:
                    return done
                i = int.from_bytes(b, "little")
            done[i] = one(i)

    log.debug("%s: %d chunks in %d processes", stage, len(args), runs)
    try:
        children = forks_.start_each(work, [(shares[k],) for k in range(1, runs)])
        with forks_.stopped_on_error(children):
            for i, r in work(shares[0]).items():
                results[i], got[i] = r, True
    finally:
        if tickets is not None:
            os.close(tickets)
    for child in children:
        for i, r in (forks_.result(child) or {}).items():
            results[i], got[i] = r, True
    lost = [i for i in range(len(args)) if not got[i]]
    if lost:
        log.debug("%s: %d of %d chunks did not come back from the forks; computed here", stage, len(lost),
                  len(args))
    for i in lost:
        results[i] = one(i)
    return results


def _tickets(chunks: list) -> int | None:
    """The read end of a pipe holding the chunk indices (4 bytes each, non-blocking), or None where
    the pipe cannot take them all at once (a pipe holds 64 KiB, or one page when the user's pipes
    are over the system's soft limit): writing more would block with no reader yet."""
    rd, wr = os.pipe()
    data = np.array(chunks, dtype="<i4").tobytes()
    os.set_blocking(wr, False)
    try:
        n = os.write(wr, data)
    except BlockingIOError:
        n = 0
    os.close(wr)
    if n != len(data):
        os.close(rd)
        return None
    os.set_blocking(rd, False)
    return rd


_watchdog: threading.Thread | None = None


def _in_worker(driver: int, arith: str, stage: str, fn, patches, extra, opts):
    """``fn`` in a worker process that exits as soon as the driver is gone, and
    computes with the driver's arithmetic (``cpu_profile.check_worker``: else it raises)."""
    _guard_worker(driver)
    if os.getpid() != driver:
        check_worker(stage, arith)
    return fn(patches, extra, opts)


def _guard_worker(driver: int) -> None:
    """Make this worker exit as soon as the driver is gone.

    loky keeps its workers (and its resource tracker) alive for a minute or
    more after the driver is SIGKILLed; a farm that kills a job must not
    collect orphans. A daemon thread per worker polls the parent pid (the
    worker is reparented when the driver dies). prctl(PR_SET_PDEATHSIG) was
    not used: it fires when the *thread* that forked exits, and loky may
    spawn from a helper thread.
    """
    global _watchdog
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid == driver and os.getpid() != driver and os.getppid() != driver:
        # a worker the driver started (loky) that reaches its first task after the
        # driver was killed (it was still importing): without a watchdog yet, it
        # would stay in loky's loop for good (CI: 4 of 4 outlived the driver)
        os._exit(1)
    if os.getpid() != driver and _watchdog is None and os.getppid() == driver:
        def watch():
            while os.getppid() == driver:
                time.sleep(0.2)
            os._exit(1)

        _watchdog = threading.Thread(target=watch, name="nmcompile-driver-watch", daemon=True)
        _watchdog.start()
        # a worker's stderr is the job's: warnings would land there raw
        warnings.simplefilter("ignore")


def _run_parallel(parallel, tasks, ctx):
    if ctx.scheduler:
        import joblib

        with joblib.parallel_config(backend="dask"):
            return joblib.Parallel(n_jobs=-1)(tasks)
    return parallel(tasks)


def _entry_digest(key: str, d: dict) -> str:
    h = hashlib.sha256(key.encode())
    for n in sorted(d):
        a = np.ascontiguousarray(d[n])
        h.update(f"|{n}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# A patch-cache entry: this line, the header's length (8 bytes, little-endian),
# the header (JSON: key, sha256 of the arrays, [name, dtype, shape] per array)
# and the arrays' C-order bytes one after another.  np.savez's zip container
# cost 0.8 ms per entry written (the laptop case writes 5,625 of them per
# compile); this costs 0.2 ms, mostly the file's own open and rename.
ENTRY_MAGIC = b"nmcompile patch-cache entry 1\n"
ENTRY_SUFFIX = ".entry"


def encode_entry(key: str, d: dict, sha256: str | None = None) -> bytes:
    """An entry's bytes: the arrays of ``d`` under ``key``, with the sha256 of
    its arrays (``sha256`` given: recorded as it is, for tests of damaged entries)."""
    arrays = [(n, np.asarray(d[n])) for n in sorted(d)]  # tobytes() writes C order
    head = json.dumps({"key": key, "sha256": _entry_digest(key, d) if sha256 is None else sha256,
                       "arrays": [[n, a.dtype.str, list(a.shape)] for n, a in arrays]}).encode()
    return b"".join([ENTRY_MAGIC, len(head).to_bytes(8, "little"), head] + [a.tobytes() for _, a in arrays])


def decode_entry(buf: bytes) -> tuple[str, str, dict]:
    """(key, recorded sha256, arrays) of an entry's bytes; ValueError if it is not a whole entry."""
    m = len(ENTRY_MAGIC)
    if buf[:m] != ENTRY_MAGIC or len(buf) < m + 8:
        raise ValueError("not a patch-cache entry")
    n = int.from_bytes(buf[m:m + 8], "little")
    head = json.loads(bytes(buf[m + 8:m + 8 + n]))
    data = bytearray(buf[m + 8 + n:])  # writable arrays, as np.load gave them
    d, at = {}, 0
    for name, dt, shape in head["arrays"]:
        dtype = np.dtype(dt)
        if dtype.hasobject or not all(isinstance(x, int) and x >= 0 for x in shape):
            raise ValueError("bad array record")
        count = int(np.prod(shape, dtype=np.int64))
        size = count * dtype.itemsize
        if at + size > len(data):
            raise ValueError("truncated")
        d[str(name)] = np.frombuffer(data, dtype=dtype, count=count, offset=at).reshape(shape)
        at += size
    if at != len(data):
        raise ValueError("trailing bytes")
    return str(head["key"]), str(head["sha256"]), d


def _store(path: Path, d: dict) -> None:
    buf = encode_entry(path.stem, d)
    try:
        atomic_write_bytes(path, buf)
    except FileNotFoundError:  # the stage's first entry: its folder is made once, not per entry
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, buf)


def _load(path: Path, key: str) -> dict | None:
    """The entry's arrays when it is intact and is the entry of ``key``, else None."""
    try:
        recorded_key, recorded_sha, d = decode_entry(path.read_bytes())
    except Exception:  # truncated, damaged, not an entry at all
        return None
    if recorded_key != key:
        return None
    return d if recorded_sha == _entry_digest(key, d) else None


def _asdict(opts) -> dict:
    return opts.as_dict()
