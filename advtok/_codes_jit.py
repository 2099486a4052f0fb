"""Compiled inner loops of the codes (numba, the ``speed`` extra); ``advtok.codes`` has array fallbacks.

Each function does in one pass what the array version does in several, with
the same arithmetic: the same float type for ``coef * scale``, the same
round-half-to-even, the same division on the way back.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def quantize(coef, scale, offset, high):
    """(N, H, D) DCT coefficients -> (N, H*D) int32 ``rint(coef * scale) - offset``, clipped to [0, high].

    ``scale`` has the coefficients' float type. ``high`` < 0 means no upper
    clip. Returns (codes, values clipped below, values clipped above, largest code).
    """
    n = coef.shape[0]
    k = coef.shape[1] * coef.shape[2]
    flat = coef.reshape(n, k)
    out = np.empty((n, k), dtype=np.int32)
    below = 0
    above = 0
    top = 0
    for i in range(n):
        for j in range(k):
            v = np.int64(np.rint(flat[i, j] * scale)) - offset
            if v < 0:
                below += 1
                v = 0
            elif high >= 0 and v > high:
                above += 1
                v = high
            if v > top:
                top = v
            out[i, j] = v
    return out, below, above, top


@njit(cache=True, nogil=True)
def text_ids(vals, counts, t_flat, t_off, t_len, sep):
    """Rows of integers -> VLM ids: each value's ids from the table, ``sep`` between values. (flat int32, lengths)."""
    total = 0
    for v in vals:
        total += t_len[v]
    for c in counts:
        if c > 1:
            total += (c - 1) * sep.size
    out = np.empty(total, dtype=np.int32)
    lengths = np.zeros(counts.size, dtype=np.int64)
    o = 0
    j = 0
    for i in range(counts.size):
        start = o
        for t in range(counts[i]):
            if t:
                for s in sep:
                    out[o] = s
                    o += 1
            v = vals[j]
            j += 1
            for s in range(t_off[v], t_off[v] + t_len[v]):
                out[o] = t_flat[s]
                o += 1
        lengths[i] = o - start
    return out, lengths
