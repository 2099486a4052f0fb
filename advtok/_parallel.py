"""Row ranges over threads, for the compiled loops and numpy calls that release the GIL.

The calling thread works too, and takes whatever part no helper has started: a helper the OS
schedules late (a busy machine) finds nothing left and costs the caller nothing, so a split never
takes much longer than one thread would. The helpers are kept for the process, since starting a
thread per call cost about as much as a small batch's work; they wait idle between calls, and a
forked child (``advtok.lerobot.encode``'s workers) forgets its parent's and starts its own.
"""

from __future__ import annotations

import itertools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

PARALLEL_WORK = 1 << 18  # scalars; below this, one thread is quicker than handing parts to others
MERGE_WORK = 8  # a symbol through the BPE merge costs about as much as eight scalars of array work
CACHED_MERGE_WORK = 1  # the byte-level merge, whose words mostly come from its cache: about one scalar's work
# Per process, over the cores it may run on (a cpuset or taskset may allow fewer than the machine has);
# worker processes that share the cores set it lower.
THREADS = min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1, 4)
PARTS_PER_THREAD = 2  # more parts than threads, so that a late helper leaves the caller less to wait for

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()
_inside = threading.local()  # .part is True while this thread runs a part: a part's own run_parts is serial


def _forget_pool() -> None:
    """A forked child has none of its parent's threads; it starts its own helpers when it needs them."""
    global _pool, _pool_size, _pool_lock
    _pool, _pool_size, _pool_lock = None, 0, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _helpers(n: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < n:  # THREADS may be raised after the first call
            _pool, _pool_size = ThreadPoolExecutor(n, thread_name_prefix="advtok-rows"), n
        return _pool


def row_parts(n_rows: int, work: int) -> list[tuple[int, int]]:
    """Contiguous row ranges: one when the batch is too small to pay for threads, else a few per thread."""
    if THREADS <= 1 or work <= PARALLEL_WORK or n_rows <= 1:
        return [(0, n_rows)]
    edges = np.linspace(0, n_rows, min(THREADS * PARTS_PER_THREAD, n_rows) + 1).astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def run_parts(fn, n_rows: int, work: int) -> list:
    """``[fn(a, b) for (a, b) in row_parts(n_rows, work)]``, the parts shared by this thread and the helpers."""
    parts = row_parts(n_rows, work)
    if len(parts) == 1 or getattr(_inside, "part", False):  # nested: the helpers are busy with the outer parts
        return [fn(a, b) for a, b in parts]
    results: list = [None] * len(parts)
    errors: list = []
    taken = itertools.count()  # next() on a count is atomic under the GIL: each part runs once
    finished = threading.Semaphore(0)

    def take(helper: bool) -> int:
        done = 0
        _inside.part = True
        try:
            for i in iter(taken.__next__, None):
                if i >= len(parts):
                    break
                try:
                    results[i] = fn(*parts[i])
                except BaseException as exc:  # re-raised in the caller
                    errors.append((i, exc))
                done += 1
                if helper:
                    finished.release()
        finally:
            _inside.part = False
        return done

    pool = _helpers(THREADS - 1)
    for _ in range(min(THREADS, len(parts)) - 1):
        pool.submit(take, True)
    mine = take(False)
    for _ in range(len(parts) - mine):  # only the parts a helper started: those are running
        finished.acquire()
    if errors:
        raise min(errors, key=lambda e: e[0])[1]  # the first part's error, as a serial loop would raise
    return results
