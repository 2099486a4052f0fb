"""advtok._parallel: row parts shared by the calling thread and helper threads kept for the process."""

from __future__ import annotations

import os
import sys
import threading

import numpy as np
import pytest
from scipy import fft

from advtok import _parallel, stages


@pytest.fixture
def split_always(monkeypatch):
    """Two threads, and every batch big enough to split."""
    monkeypatch.setattr(_parallel, "THREADS", 2)
    monkeypatch.setattr(_parallel, "PARALLEL_WORK", 0)


@pytest.mark.parametrize("n_rows", [0, 1, 2, 3, 7, 1000])
@pytest.mark.parametrize("threads", [1, 2, 4])
def test_parts_cover_the_rows_in_order(monkeypatch, n_rows, threads):
    monkeypatch.setattr(_parallel, "THREADS", threads)
    for work in (0, _parallel.PARALLEL_WORK + 1):
        parts = _parallel.row_parts(n_rows, work)
        assert parts[0][0] == 0 and parts[-1][1] == n_rows
        assert all(b == c for (_, b), (c, _) in zip(parts, parts[1:])) and all(a < b for a, b in parts[1:])
        assert len(parts) == 1 or (threads > 1 and work > _parallel.PARALLEL_WORK)
        got = _parallel.run_parts(lambda a, b: list(range(a, b)), n_rows, work)
        assert [r for part in got for r in part] == list(range(n_rows))


def test_helpers_take_parts(split_always):
    """Each part waits until two threads have taken parts: it returns only when a helper worked too."""
    seen, both = set(), threading.Event()

    def part(a, b):
        seen.add(threading.get_ident())
        if len(seen) >= 2:
            both.set()
        assert both.wait(30), "no helper thread took a part"
        return a, b

    assert _parallel.run_parts(part, 100, 1) == _parallel.row_parts(100, 1)
    assert threading.get_ident() in seen and len(seen) == 2


def test_a_busy_helper_leaves_every_part_to_the_caller(split_always):
    """A helper that is not free (a busy machine schedules it late) finds nothing left: the caller does not wait."""
    release = threading.Event()
    pool = _parallel._helpers(1)
    busy = [pool.submit(release.wait, 30) for _ in range(_parallel._pool_size)]  # every helper
    try:
        threads = []
        got = _parallel.run_parts(lambda a, b: threads.append(threading.get_ident()) or (a, b), 100, 1)
        assert got == _parallel.row_parts(100, 1) and len(got) > 1
        assert set(threads) == {threading.get_ident()}
    finally:
        release.set()
        for b in busy:
            b.result(30)


def test_a_part_that_raises_raises_in_the_caller(split_always):
    def part(a, b):
        if a:
            raise ValueError(f"part at {a}")
        return a

    with pytest.raises(ValueError, match="part at 25"):  # the first failing part, as a loop would raise
        _parallel.run_parts(part, 100, 1)
    assert _parallel.run_parts(lambda a, b: b - a, 100, 1) == [25] * 4  # and the helpers still work


def test_parts_of_a_part_run_in_its_thread(split_always):
    """A part's own run_parts does not wait on helpers that are busy with the outer parts."""
    def part(a, b):
        inner = _parallel.run_parts(lambda c, d: (threading.get_ident(), d - c), b - a, 1)
        assert {t for t, _ in inner} == {threading.get_ident()}
        return sum(n for _, n in inner)

    assert sum(_parallel.run_parts(part, 1000, 1)) == 1000


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_forked_child_starts_its_own_helpers(split_always):
    """The parent's helper threads do not exist in a forked child (advtok.lerobot.encode forks workers)."""
    assert _parallel.run_parts(lambda a, b: b - a, 100, 1) == [25] * 4
    parent_pool = _parallel._pool
    assert parent_pool is not None
    pid = os.fork()
    if pid == 0:  # the child: exit code 0 only when it forgot the pool and its own helpers work
        ok = False
        try:
            fresh = _parallel._pool is None
            seen, both = set(), threading.Event()

            def part(a, b):
                seen.add(threading.get_ident())
                if len(seen) >= 2:
                    both.set()
                return both.wait(30)

            ok = fresh and all(_parallel.run_parts(part, 100, 1)) and _parallel._pool is not parent_pool
        finally:
            sys.stdout.flush()
            os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_reference_transform_in_parts_is_the_same_bits(split_always, dtype):
    """pi-FAST compatibility rounds as pocketfft does: a batch split over threads transforms each chunk alike."""
    x = np.random.default_rng(0).normal(size=(101, 16, 7)).astype(dtype)
    assert len(_parallel.row_parts(len(x), x.size)) > 1
    got = stages.DCT().forward(x)
    want = fft.dct(x, axis=-2, norm="ortho")
    assert got.dtype == want.dtype and np.array_equal(got, want)
