"""Vectorized helpers for ragged integer sequences (a flat array plus lengths)."""

from __future__ import annotations

import numpy as np

from advtok.errors import AdvtokError


def starts(lengths) -> np.ndarray:
    """Where each row of ragged (flat, lengths) begins in flat."""
    return np.cumsum(lengths) - lengths


def positions(lengths, rows) -> np.ndarray:
    """Where the elements of ``rows`` (indices or a mask) of ragged (flat, lengths) lie in flat, row after row.

    >>> positions(np.array([2, 0, 3]), np.array([2, 0])).tolist()
    [2, 3, 4, 0, 1]
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    sub = lengths[rows]
    return np.arange(sub.sum(), dtype=np.int64) + np.repeat(starts(lengths)[rows] - starts(sub), sub)


def fixed(flat: np.ndarray, lengths, rows, k: int) -> np.ndarray:
    """Rows ``rows`` of ragged (flat, lengths), each k long, as one (len(rows), k) array."""
    return flat[starts(lengths)[rows][:, None] + np.arange(k)]


def rows_where(mask, flat: np.ndarray, lengths) -> list[tuple[int, np.ndarray]]:
    """(i, row i) of ragged (flat, lengths) for every row where ``mask`` is True."""
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    return [(i, flat[bounds[i] : bounds[i + 1]]) for i in np.flatnonzero(mask).tolist()]


def gather(table_flat: np.ndarray, table_off: np.ndarray, table_len: np.ndarray, keys: np.ndarray):
    """Concatenate ``table[k]`` for every k in ``keys``; returns (flat, lengths).

    ``table[k]`` is ``table_flat[table_off[k] : table_off[k] + table_len[k]]``.

    >>> flat, lens = gather(np.array([7, 8, 9]), np.array([0, 1]), np.array([1, 2]), np.array([1, 0, 1]))
    >>> flat.tolist(), lens.tolist()
    ([8, 9, 7, 8, 9], [2, 1, 2])
    """
    lens = table_len[keys]
    total = int(lens.sum())
    if total == 0:
        return table_flat[:0], lens
    pos = np.arange(total, dtype=np.int64) - np.repeat(starts(lens) - table_off[keys], lens)
    return table_flat[pos], lens


def merge_rows(second: np.ndarray, first_rows, second_rows) -> tuple[np.ndarray, np.ndarray]:
    """Interleave two ragged sets back into row order: row i comes from ``second_rows`` where
    ``second[i]``, else from ``first_rows`` (each a (flat, lengths) pair, in row order).

    >>> flat, lens = merge_rows(np.array([False, True, False]), (np.array([1, 2, 3]), np.array([1, 2])),
    ...                         (np.array([9]), np.array([1])))
    >>> flat.tolist(), lens.tolist()
    ([1, 9, 2, 3], [1, 1, 2])
    """
    (fa, la), (fb, lb) = first_rows, second_rows
    lengths = np.empty(second.size, dtype=np.int64)
    lengths[~second], lengths[second] = la, lb
    out = np.empty(int(lengths.sum()), dtype=np.result_type(fa, fb))
    out[positions(lengths, ~second)], out[positions(lengths, second)] = fa, fb
    return out, lengths


def split(flat: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    """Cut ``flat`` into consecutive pieces of the given lengths."""
    bounds = np.concatenate([[0], np.cumsum(lengths)]).tolist()
    return [flat[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def concat(seqs) -> tuple[np.ndarray, np.ndarray]:
    """Flatten a list of 1-D sequences into (flat int64, lengths)."""
    arrs = [s if type(s) is np.ndarray and s.ndim == 1 else np.asarray(s, dtype=np.int64).reshape(-1) for s in seqs]
    lengths = np.fromiter((a.size for a in arrs), dtype=np.int64, count=len(arrs))
    flat = np.concatenate(arrs).astype(np.int64, copy=False) if arrs else np.zeros(0, dtype=np.int64)
    return flat, lengths


def pad(seqs: list[np.ndarray], pad_id: int, length: int | None = None, side: str = "right"):
    """Stack sequences into (N, L) int32 padded with ``pad_id``; returns (ids, lengths)."""
    return pad_flat(*concat(seqs), pad_id, length, side)


def pad_flat(flat: np.ndarray, lengths: np.ndarray, pad_id: int, length: int | None = None, side: str = "right"):
    """``pad`` for ragged (flat, lengths)."""
    L = int(lengths.max(initial=0)) if length is None else int(length)
    if len(lengths) and lengths.max() > L:
        raise AdvtokError(f"a sequence has {int(lengths.max())} tokens, more than the requested length {L}; "
                          "raise the length or leave it unset to pad to the longest")
    out = np.full((len(lengths), L), pad_id, dtype=np.int32)
    row = np.repeat(np.arange(len(lengths)), lengths)
    within = np.arange(flat.size) - np.repeat(starts(lengths), lengths)
    col = within if side == "right" else within + np.repeat(L - lengths, lengths)
    out[row, col] = flat
    return out, lengths.astype(np.int32)
