"""The Seam Graph's simplification part by part, in -j forks or in one process, with one result.

``simplify_parts(st, heap, max_error, jobs)`` simplifies each part of the
sewn graph (its connected components: chains joined by their end points and
by the patches they bound) with a queue of its own, and leaves in ``st``
the point errors, parents and vanish errors, as ``seamgraph.simplify`` does.
It returns the step count. The parts run in up to ``jobs`` processes; the
result is the same whatever ``jobs`` is.

Why the parts can run apart: parts that share no point and no patch never
look at each other's state. A step's bound, exact cost, UV, fold and
doubled-segment tests read its own chains, their end points and the patches
on them. Only two things were global:

- **The running error.** Errors are the running maximum along the global
  sequence of steps (seamgraph's contributor notes: a cut at one error must
  be a prefix of it). The global sequence is now the parts' own sequences
  merged, always the smallest head first: that is what one queue holding
  every part's entries would pop. Each part records every entry it pops,
  and what became of it. The merge (``_replay``) interleaves the parts'
  pops, replays the running maximum, and gives each point and patch the
  value at the pop where it took it.
- **The requeue test of lazy evaluation.** This test compared a step's exact
  cost with the head of the one global queue, so a part's order could
  depend on another part's queue. It now compares with the part's own head.

  - I first kept the global test, and had the merge detect where a part
    alone would decide otherwise. On the laptop case it found exact ties
    within parts: mirrored features give equal costs to 1e-16. Then a part's
    order depends on the other parts' heads, so the merge was undecided, on
    every run.
  - With the part's own head, each part's steps are a function of that part
    alone. The cut property holds as before: the errors are the running
    maximum of the merged sequence, and each part's state at any prefix is
    one its own tests checked.
  - Models of one part are unchanged. On models of several, some point
    errors move where a requeue now happens at another step.

Contributor notes: the forks are ``os.fork`` (where the driver has another
thread, e.g. a library caller's, the parts run in this process, with the
same result), die with the driver
(``PR_SET_PDEATHSIG``), and send their journals pickled through unnamed
temporary files (``forks``). A fork that does not come back has its parts
run here.
"""

from __future__ import annotations

import heapq
import logging

import numpy as np

from . import forks as forks_

__all__ = ["MIN_SLOTS", "parts", "simplify_parts"]

log = logging.getLogger("nmcompile")

MIN_SLOTS = 4000  # chain slots per process: below this a fork costs more than it saves


def parts(st) -> tuple[np.ndarray, np.ndarray]:
    """(part of each chain, part of each patch): the connected components of chains joined by
    their end points and by the patches they bound."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    C, P, N = len(st.coff) - 1, len(st.vanished), len(st.pos)
    ends = np.concatenate([st.slot_point[st.coff[:-1]], st.slot_point[st.coff[1:] - 1]])
    rows = np.concatenate([np.tile(np.arange(C), 2), st.inc_chain])
    cols = np.concatenate([C + P + ends, C + st.inc_patch])
    n = C + P + N
    _, label = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    return label[:C], label[C:C + P]


def simplify_parts(st, heap: list, max_error: float, jobs: int = 1) -> int:
    """Simplify every part of ``st`` with a queue of its own, in up to ``jobs`` processes (module notes)."""
    from .seamgraph import _REMOVE, simplify

    chain_part, patch_part = parts(st)
    nparts = int(chain_part.max()) + 1 if len(chain_part) else 0
    if nparts < 2:
        return simplify(st, heap, max_error)
    kind = np.fromiter((e[1] for e in heap), np.int64, len(heap))
    ident = np.fromiter((e[2] for e in heap), np.int64, len(heap))
    remove = kind == _REMOVE  # ident: the slot; else chain * 2 + flip
    entry_part = np.where(remove, chain_part[st.slot_chain[np.where(remove, ident, 0)]],
                          chain_part[np.where(remove, 0, ident // 2)])
    order = np.argsort(entry_part, kind="stable")
    cuts = np.searchsorted(entry_part[order], np.arange(nparts + 1))
    heaps = [[heap[i] for i in order[cuts[p]:cuts[p + 1]]] for p in range(nparts)]
    for h in heaps:
        heapq.heapify(h)
    # parts to processes by slot count, largest first onto the lightest (deterministic)
    weight = np.bincount(chain_part, weights=np.diff(st.coff), minlength=nparts)
    runs = min(int(jobs), int(weight.sum()) // MIN_SLOTS, nparts)
    if runs < 2 or not forks_.possible():
        runs = 1
    load, where = np.zeros(runs), np.zeros(nparts, np.int64)
    for p in np.argsort(-weight, kind="stable"):
        where[p] = int(np.argmin(load))
        load[where[p]] += weight[p]
    mine = [np.flatnonzero(where == k) for k in range(runs)]
    forks = forks_.start_each(_journal, [(st, heaps, mine[k], max_error) for k in range(1, runs)])
    with forks_.stopped_on_error(forks):
        journals = [_journal(st, heaps, mine[0], max_error)]
    for k, fork in enumerate(forks, start=1):
        j = forks_.result(fork)
        if j is None:  # run its parts here
            log.debug("seamgraph: process %d of %d came back without its parts; run here", k, runs)
            j = _journal(st, heaps, mine[k], max_error)
        journals.append(j)
    pops = [None] * nparts
    for j in journals:
        for p, stream in j["pops"].items():
            pops[p] = stream
    running = _replay(pops)
    flat = np.concatenate(running) if running else np.zeros(0)
    start = np.concatenate([[0], np.cumsum([len(r) for r in running])])  # each part's pops in flat
    point_part = np.full(len(st.pos), -1, np.int64)
    point_part[st.slot_point] = chain_part[st.slot_chain]
    point_run = np.where(point_part >= 0, where[np.maximum(point_part, 0)], -1)
    patch_run = np.where(patch_part < nparts, where[np.minimum(patch_part, nparts - 1)], -1)
    for k, j in enumerate(journals):
        own = point_run == k
        st.parent[own] = j["parent"][own]
        pts = np.flatnonzero(own & (j["err_at"] >= 0))
        st.err[pts] = flat[start[point_part[pts]] + j["err_at"][pts]]
        pat = np.flatnonzero((patch_run == k) & (j["vanish_at"] >= 0))
        st.vanish_err[pat] = flat[start[patch_part[pat]] + j["vanish_at"][pat]]
    log.debug("seamgraph: %d parts simplified in %d processes", nparts, runs)
    return int(sum(j["steps"] for j in journals))


def _journal(st, heaps: list, mine, max_error: float) -> dict:
    """Simplify the parts ``mine`` of ``st``, each with its own queue, with the journal on."""
    from .seamgraph import simplify

    st.err_at = np.full(len(st.pos), -1, np.int64)
    st.vanish_at = np.full(len(st.vanished), -1, np.int64)
    pops, steps = {}, 0
    for p in mine:
        pops[int(p)] = []
        steps += simplify(st, heaps[p], max_error, pops[int(p)])
    st.clock = None
    return dict(pops=pops, steps=steps, err_at=st.err_at, vanish_at=st.vanish_at, parent=st.parent.copy())


def _replay(streams: list) -> list:
    """The running error after each pop of each part's stream, with the pops in the order of one
    queue holding all parts' entries: always the smallest head first."""
    running = [np.zeros(len(s)) for s in streams]
    at = [0] * len(streams)
    heads = [(s[0][0], k) for k, s in enumerate(streams) if s]
    heapq.heapify(heads)
    run = 0.0
    while heads:
        _, k = heapq.heappop(heads)
        i = at[k]
        event = streams[k][i][1]
        if event is not None and event[0] == "a":
            run = max(run, event[1])
        running[k][i] = run
        if event is not None and event[0] == "stop":
            continue  # the stream's end
        at[k] += 1
        if at[k] < len(streams[k]):
            heapq.heappush(heads, (streams[k][at[k]][0], k))
    return running
