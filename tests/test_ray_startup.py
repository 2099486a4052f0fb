"""What a Ray command carries: the token arrays in the smallest type that holds them (no Ray needed).

The cases that need a running Ray (``engines.Session``'s connection made in the background and its warmed
workers, Ray's larger encode tasks) are in tests/test_ray.py, on its module's local Ray; the byte-for-byte
checks against ``--engine local`` are tests/test_ray.py's and tests/test_ray_cluster.py's.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")

from advtok.lerobot import filework  # noqa: E402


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
