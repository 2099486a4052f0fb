"""Compiled inner loops outside the BPE (numba, the ``speed`` extra); each caller keeps an array fallback.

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
def dct_sums(x, c, out):
    """``out = advtok.stages.DCT.sums(x)`` for (N, H, D) float64: the same sums in the same order."""
    n, h, d = x.shape
    for i in range(n):
        for k in range(h):
            for j in range(d):
                a = c[k, 0] * x[i, 0, j]
                for t in range(1, h):
                    a = a + c[k, t] * x[i, t, j]
                out[i, k, j] = a


@njit(cache=True, nogil=True)
def text_ids(vals, counts, t_flat, t_off, t_len, sep):
    """Rows of integers -> VLM ids: each value's ids from the table, ``sep`` between values.

    Returns (flat int32, lengths, ok); ok is False when a value has no table entry (the caller then
    renders the rows as text).
    """
    total = 0
    for v in vals:
        if v < 0 or v >= t_len.size:
            return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64), False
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
    return out, lengths, True


@njit(cache=True, nogil=True)
def layout_rows(head, flat, act_len, suffix, pad_id, left, lo_in, hi_extra, width):
    """Rows ``head + actions[m] + suffix`` padded to ``width`` (left or right), with their masks.

    Returns input_ids, attention_mask (int64), loss_mask (True on ``[lo_in, len - n_suf + hi_extra)`` of
    each row's own tokens), position_ids (``max(col - start, 0)``), each row's start column, and the
    loss mask's (row, column) pairs in row-major order.
    """
    m_rows = act_len.size
    ids = np.full((m_rows, width), pad_id, dtype=np.int64)
    attention = np.zeros((m_rows, width), dtype=np.int64)
    loss = np.zeros((m_rows, width), dtype=np.bool_)
    position = np.empty((m_rows, width), dtype=np.int64)
    starts = np.empty(m_rows, dtype=np.int64)
    n_loss = 0
    for m in range(m_rows):
        n_loss += head.size - lo_in + act_len[m] + hi_extra
    loss_rows = np.empty(n_loss, dtype=np.int64)
    loss_cols = np.empty(n_loss, dtype=np.int64)
    o = 0
    t_loss = 0
    for m in range(m_rows):
        seq = head.size + act_len[m] + suffix.size
        s = width - seq if left else 0
        starts[m] = s
        c = s
        for v in head:
            ids[m, c] = v
            c += 1
        for t in range(act_len[m]):
            ids[m, c] = flat[o + t]
            c += 1
        o += act_len[m]
        for v in suffix:
            ids[m, c] = v
            c += 1
        for c in range(s, s + seq):
            attention[m, c] = 1
        for c in range(s + lo_in, s + head.size + act_len[m] + hi_extra):
            loss[m, c] = True
            loss_rows[t_loss] = m
            loss_cols[t_loss] = c
            t_loss += 1
        for c in range(width):
            position[m, c] = max(c - s, 0)
    return ids, attention, loss, position, starts, loss_rows, loss_cols
