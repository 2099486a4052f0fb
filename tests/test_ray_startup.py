"""What a Ray command does to start sooner and carry less: ``engines.Session`` (the connection made in the
background while the command prepares, the workers warmed), Ray's larger encode tasks, the uint16 token arrays.

The byte-for-byte checks against ``--engine local`` are tests/test_ray.py's and tests/test_ray_cluster.py's.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")

from advtok.lerobot import encode, engines, filework  # noqa: E402

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray of 2 CPUs in this process, started as advtok starts one (servers on 127.0.0.1)."""
    ray = engines._import_ray(loopback=True)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        yield ray
    finally:
        ray.shutdown()


def _tokens(flat, lengths, pads):
    return filework._Tokens(np.asarray(flat, np.int32), np.asarray(lengths, np.int32), np.asarray(pads, np.int32),
                            np.zeros(1, np.int64), 0)


@pytest.mark.parametrize("flat,rows,dtype", [
    ([5, 1023, 0, 7], 2, np.uint16),  # FAST's ids: half the bytes
    ([5, 151_000, 0, 7], 2, np.int32),  # a VLM tokenizer's ids do not fit
    ([5, 6, 0, 7], 70_000, np.int32),  # nor do the rows of a file past 65,535
])
def test_token_columns_travel_in_the_smallest_type_that_holds_them(flat, rows, dtype):
    lengths = np.zeros(rows, np.int32)
    lengths[:2] = [3, 1]
    pads = np.zeros(rows, np.int32)
    pads[-1] = 4
    packed = filework._pack(_tokens(flat, lengths, pads), rows)
    assert packed.dtype == dtype
    got_flat, got_lengths, got_pads = filework._unpack(packed)
    assert got_flat.tolist() == flat and got_lengths.tolist() == lengths.tolist() and got_pads.tolist() == pads.tolist()


def _jobs(files: int, rows: int) -> list[filework.FileJob]:
    return [filework.FileJob(src=f"/d/file-{n:03d}.parquet", rel=f"data/file-{n:03d}.parquet", action_key="action",
                             action_dim=6, episodes=((0, rows),), rows=rows, horizon=10, tokenizer_dir="/t",
                             scratch=f"/s/{n:06d}.npy") for n in range(files)]


@needs_ray
def test_ray_tasks_carry_several_encode_batches(ray_local):
    """A Ray task costs a round trip to the driver before its worker gets the next: 5M frames make about
    RAY_BATCHES_PER_TASK times fewer tasks than for worker processes, still at least two per CPU."""
    jobs = _jobs(500, 10_000)
    ray_groups = encode._task_groups(jobs, engines.RayPool(ray_local, slots=2))
    process_groups = encode._task_groups(jobs, object(), workers=2)  # a process pool: one batch a group
    assert [j for g in ray_groups for j in g] == jobs  # every file once, in order
    assert 4 <= len(ray_groups) <= len(process_groups) / (encode.RAY_BATCHES_PER_TASK / 2), (len(ray_groups),
                                                                                             len(process_groups))
    few = encode._task_groups(_jobs(6, 300), engines.RayPool(ray_local, slots=2))
    assert len(few) == 4  # small datasets: still two tasks per CPU


@needs_ray
def test_a_session_connects_and_warms_its_workers_before_the_pool_is_asked_for(ray_local):
    with engines.session("ray", cpus=2) as s:
        assert s._ready.wait(60), "the session did not connect by itself"
        warming = list(s._pool._warming)  # one no-op per CPU, already submitted
        assert len(warming) == 2
        assert ray_local.get(warming, timeout=60) == [(True, None), (True, None)]
        with s.pool() as pool:
            assert pool is s._pool and pool.submit(abs, -3).result() == 3
    assert ray_local.is_initialized()  # a connection the caller made is left open


@needs_ray
def test_a_pool_that_fails_cancels_the_warm_up_and_the_error_reaches_the_caller(ray_local):
    with pytest.raises(ZeroDivisionError):
        with engines.session("ray", cpus=2) as s, s.pool() as pool:
            pool.submit(abs, -1).result()
            1 / 0
    assert s._pool._warming == [] and s._pool._refs == {}
