"""The readable reference of advtok's hot loops: numpy here, HF tokenizers for the BPE merge.

Every function has the signature and the bits of its C counterpart in ``advtok._native``; the tests
cross-check the two on real and adversarial data, and ``advtok.backend`` runs this module where no
C library was built (no compiler at install time, or ``ADVTOK_NATIVE=0``). The BPE merge itself
has no function here: HF tokenizers is the reference, and ``advtok.bpe`` calls it directly.
"""

from __future__ import annotations

import numpy as np

from advtok import ragged


def quantize(coef: np.ndarray, scale, offset: int, high: int):
    """(N, H, D) coefficients -> (codes (N, H*D) int32 ``rint(coef * scale) - offset`` clipped to [0, high]
    (no upper clip when high < 0), values clipped below, values clipped above, largest code).

    The product is taken in the coefficients' float type and rounds half to even, as the C loop does.

    >>> quantize(np.array([[[0.25], [-0.35]]]), 10.0, -3, 5)[0].tolist()
    [[5, 0]]
    """
    coef = np.asarray(coef)
    n, k = coef.shape[0], int(np.prod(coef.shape[1:]))
    v = np.rint(coef * coef.dtype.type(scale)).reshape(n, k).astype(np.int64) - int(offset)
    below = int((v < 0).sum())
    above = int((v > high).sum()) if high >= 0 else 0
    v = np.clip(v, 0, high if high >= 0 else None)
    return v.astype(np.int32), below, above, int(v.max(initial=0))


def dct(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``coef[k] = ((c[k, 0] x[0] + c[k, 1] x[1]) + ...) + c[k, H-1] x[H-1]`` along the time axis of
    (..., H, D) float64, each product rounded before it is added (``advtok.stages.DCT.sums``)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    out = np.empty_like(x)
    for k in range(x.shape[-2]):
        acc = out[..., k, :]
        np.multiply(c[k, 0], x[..., 0, :], out=acc)
        for t in range(1, x.shape[-2]):
            acc += c[k, t] * x[..., t, :]
    return out


def dct_quantize(x: np.ndarray, c: np.ndarray, scale: float, offset: int, high: int):
    """``quantize(dct(x, c), scale, offset, high)``."""
    return quantize(dct(x, c), np.float64(scale), offset, high)


def tokens_to_values(flat, lengths, k, vals, off, length, whole):
    """Ragged ids -> ((N, K) float64, int8 state per row), through each token's own values
    ``vals[off[id]:off[id] + length[id]]`` (float64, dequantized by the caller).

    State: 0 valid; 1 an id out of range; 2 the wrong number of values; 3 a token that is not whole
    values (the first bad token of a row decides). Rows that are not valid hold zeros.
    """
    flat = np.asarray(flat, dtype=np.int64)
    lengths = np.asarray(lengths, dtype=np.int64)
    n, n_vocab = lengths.size, len(length)
    row_of = np.repeat(np.arange(n), lengths)
    bad = (flat < 0) | (flat >= n_vocab)
    safe = np.where(bad, 0, flat)
    broken = bad | ~np.asarray(whole, dtype=bool)[safe]
    # The first out-of-range or not-whole token of a row, and how many values come before it.
    first = np.full(n, np.iinfo(np.int64).max)
    np.minimum.at(first, row_of[broken], np.flatnonzero(broken))
    before = np.concatenate([[0], np.cumsum(np.where(broken, 0, np.asarray(length)[safe]))])
    starts = np.cumsum(lengths) - lengths
    state = np.zeros(n, dtype=np.int8)
    hit = first < np.iinfo(np.int64).max
    upto = np.where(hit, np.minimum(first, flat.size), starts + lengths)
    count = before[upto] - before[starts]  # values before the first broken token (or of the whole row)
    state[hit] = np.where(bad[first[hit]], 1, 3)
    state[count > k] = 2  # the C loop stops at the token that overflows K, before any later broken one
    state[(state == 0) & (count != k)] = 2
    out = np.zeros((n, k), dtype=np.float64)
    rows = np.flatnonzero(state == 0)
    if rows.size:
        v, _ = ragged.gather(np.asarray(vals, dtype=np.float64), np.asarray(off), np.asarray(length), safe)
        pos = np.concatenate([[0], np.cumsum(np.asarray(length)[safe])])
        out[rows] = v[pos[starts[rows]][:, None] + np.arange(k)]
    return out, state


def gather_bytes(ids, table, offsets, lengths) -> bytes:
    """The bytes ``table[offsets[i]:offsets[i] + lengths[i]]`` of every id, back to back."""
    data, _ = ragged.gather(np.asarray(table, dtype=np.uint8), np.asarray(offsets), np.asarray(lengths),
                            np.asarray(ids))
    return data.tobytes()


def text_ids(vals, counts, t_flat, t_off, t_len, sep):
    """Rows of integers -> VLM ids: each value's ids from the table, ``sep`` between values.

    Returns (flat int32, lengths, ok); ok is False when a value has no table entry.

    >>> out, lens, ok = text_ids(np.array([1, 0, 1]), np.array([2, 1]), np.array([7, 8, 9]), np.array([0, 1]),
    ...                          np.array([1, 2]), np.array([5]))
    >>> out.tolist(), lens.tolist(), ok
    ([8, 9, 5, 7, 8, 9], [4, 2], True)
    """
    vals, counts = np.asarray(vals, dtype=np.int64), np.asarray(counts, dtype=np.int64)
    t_len = np.asarray(t_len, dtype=np.int64)
    if vals.size and (vals.min() < 0 or vals.max() >= t_len.size):
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64), False
    sep = np.asarray(sep, dtype=np.int64)
    # Append the separator as a pseudo-entry, interleave it between values, then gather.
    sep_key = t_len.size
    table = np.concatenate([np.asarray(t_flat, dtype=np.int64), sep])
    offs = np.append(np.asarray(t_off, dtype=np.int64), len(t_flat))
    lens = np.append(t_len, sep.size)
    keys = np.full(max(2 * vals.size, 1), sep_key, dtype=np.int64)
    keys[0 : 2 * vals.size : 2] = vals
    keep = np.ones(keys.size, dtype=bool)  # drop the separator after each row's last value
    keep[2 * np.cumsum(counts)[counts > 0] - 1] = False
    if vals.size == 0:
        keep[:] = False
    ids, klen = ragged.gather(table, offs, lens, keys[keep])
    per_key_row = np.repeat(np.arange(len(counts)), np.maximum(2 * counts - 1, 0))
    return ids.astype(np.int32), np.bincount(per_key_row, weights=klen, minlength=len(counts)).astype(np.int64), True


def parse_digits(flat, lengths, codes, width, max_value):
    """VLM ids -> (values flat int64, values per row, int8 state per row), where every digit and the
    separator is one token: ``codes[id]`` is 0..9 for a digit, 10 for the separator, -1 otherwise.

    State 0: the row is numbers of 1..width digits, no leading zero, one separator between two (or
    the row is empty). State 2: such a row holding a value above ``max_value`` (its values are kept,
    for the message). State 1: anything else; it has no values, and the caller reads it as text.

    >>> codes = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, -1])
    >>> vals, counts, state = parse_digits(np.array([1, 2, 10, 7, 0, 5, 10]), np.array([4, 3]), codes, 3, 999)
    >>> vals.tolist(), counts.tolist(), state.tolist()
    ([12, 7], [2, 0], [0, 1])
    """
    flat, lengths = np.asarray(flat, dtype=np.int64), np.asarray(lengths, dtype=np.int64)
    codes = np.asarray(codes)
    n = lengths.size
    if flat.size == 0:
        return np.zeros(0, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int8)
    in_vocab = (flat >= 0) & (flat < codes.size)
    c = np.where(in_vocab, codes[np.where(in_vocab, flat, 0)], -1).astype(np.int64)
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    row = np.repeat(np.arange(n), lengths)
    is_sep = c == 10
    first = np.zeros(flat.size, dtype=bool)
    first[bounds[:-1][lengths > 0]] = True
    last = np.zeros(flat.size, dtype=bool)
    last[bounds[1:][lengths > 0] - 1] = True
    next_sep = np.concatenate([is_sep[1:], [True]])
    num_start = ~is_sep & (first | np.concatenate([[False], is_sep[:-1]]))
    # Bad: unknown ids, a separator at either end or twice in a row, a leading zero, too many digits.
    bad = (c < 0) | (is_sep & (first | last)) | (is_sep & next_sep & ~last) | (num_start & (c == 0) & ~last & ~next_sep)
    num_id = np.cumsum(num_start) - 1  # every digit belongs to the number started at or before it
    digits = np.bincount(num_id[~is_sep], minlength=int(num_start.sum()))
    num_row = row[num_start]
    bad_row = (np.bincount(row, weights=bad, minlength=n) > 0) | (np.bincount(num_row, weights=digits > width,
                                                                              minlength=n) > 0)
    # Each digit times its power of ten, summed per number (exact in float64 for width <= 15).
    dig = ~is_sep & ~bad_row[row]
    nid = num_id[dig]
    power = digits[nid] - 1 - (np.flatnonzero(dig) - np.flatnonzero(num_start)[nid])
    vals = np.rint(np.bincount(nid, weights=c[dig] * 10.0 ** power, minlength=digits.size)).astype(np.int64)
    kept = ~bad_row[num_row]
    vals, num_row = vals[kept], num_row[kept]
    counts = np.bincount(num_row, minlength=n).astype(np.int64)
    state = np.where(bad_row, 1, np.where(np.bincount(num_row, weights=vals > max_value, minlength=n) > 0, 2, 0))
    return vals, counts, state.astype(np.int8)


def layout_rows(head, flat, act_len, suffix, pad_id, left, lo_in, hi_extra, width):
    """Rows ``head + actions[m] + suffix`` padded to ``width`` (left or right), with their masks.

    Returns input_ids, attention_mask (int64), loss_mask (True on ``[lo_in, len - n_suf + hi_extra)`` of
    each row's own tokens), position_ids (``max(col - start, 0)``), each row's start column, and the
    loss mask's (row, column) pairs in row-major order.
    """
    head, flat, suffix = (np.asarray(a, dtype=np.int64) for a in (head, flat, suffix))
    act_len = np.asarray(act_len, dtype=np.int64)
    m = act_len.size
    seq_len = head.size + act_len + suffix.size
    starts = (width - seq_len) if left else np.zeros(m, np.int64)
    col = np.arange(width, dtype=np.int64)
    s2 = starts[:, None]
    attention = (col >= s2) & (col < (starts + seq_len)[:, None])
    # Each row's real tokens are contiguous and in order, so the rows laid back to back fill the
    # attention mask's True cells in row-major order: one concatenate, one masked store.
    pieces = []
    for a in np.split(flat, np.cumsum(act_len)[:-1]) if m else []:
        pieces += (head, a, suffix)
    input_ids = np.full((m, width), pad_id, dtype=np.int64)
    if pieces:
        input_ids[attention] = np.concatenate(pieces)
    loss = (col >= (starts + lo_in)[:, None]) & (col < (starts + head.size + act_len + hi_extra)[:, None])
    rows, cols = np.nonzero(loss)
    return (input_ids, attention.astype(np.int64), loss, np.maximum(col - s2, 0), starts.astype(np.int64),
            rows.astype(np.int64), cols.astype(np.int64))
