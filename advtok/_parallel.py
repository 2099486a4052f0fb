"""Row ranges over threads, for the compiled loops and numpy calls that release the GIL."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

PARALLEL_WORK = 1 << 18  # scalars; below this, one thread is quicker than handing parts to others
MERGE_WORK = 8  # a symbol through the BPE merge costs about as much as eight scalars of array work
THREADS = min(os.cpu_count() or 1, 4)  # per process; worker processes that share the cores set it lower

_pool: ThreadPoolExecutor | None = None


def _forget_pool() -> None:
    """A forked child has none of its parent's threads; it starts its own pool when it needs one."""
    global _pool
    _pool = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def row_parts(n_rows: int, work: int) -> list[tuple[int, int]]:
    """Contiguous row ranges, one per core when the batch is big enough to pay for threads."""
    parts = THREADS if work > PARALLEL_WORK else 1
    if parts == 1:
        return [(0, n_rows)]
    edges = np.linspace(0, n_rows, min(parts, max(n_rows, 1)) + 1).astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def run_parts(fn, n_rows: int, work: int) -> list:
    """``fn(a, b)`` over row ranges: the first in this thread, the others in a pool kept for the process
    (starting threads per call cost about as much as the work of a small batch, more on a busy machine)."""
    global _pool
    parts = row_parts(n_rows, work)
    if len(parts) == 1:
        return [fn(*parts[0])]
    if _pool is None:
        _pool = ThreadPoolExecutor(3, thread_name_prefix="advtok")  # THREADS is at most 4
    rest = [_pool.submit(fn, *ab) for ab in parts[1:]]
    first = fn(*parts[0])
    return [first] + [f.result() for f in rest]
