"""Row ranges over threads, for the compiled loops and numpy calls that release the GIL."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

PARALLEL_WORK = 1 << 18  # scalars; below this, one thread is quicker than starting more
MERGE_WORK = 8  # a symbol through the BPE merge costs about as much as eight scalars of array work
THREADS = min(os.cpu_count() or 1, 4)  # per process; worker processes that share the cores set it lower


def row_parts(n_rows: int, work: int) -> list[tuple[int, int]]:
    """Contiguous row ranges, one per core when the batch is big enough to pay for threads."""
    parts = THREADS if work > PARALLEL_WORK else 1
    if parts == 1:
        return [(0, n_rows)]
    edges = np.linspace(0, n_rows, min(parts, max(n_rows, 1)) + 1).astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


def run_parts(fn, n_rows: int, work: int) -> list:
    """``fn(a, b)`` over row ranges, in threads when there is more than one range."""
    parts = row_parts(n_rows, work)
    if len(parts) == 1:
        return [fn(*parts[0])]
    with ThreadPoolExecutor(len(parts)) as pool:
        return list(pool.map(lambda ab: fn(*ab), parts))
