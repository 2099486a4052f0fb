"""Normalization statistics computed from the frames themselves, in bounded memory.

lerobot's dataset-level ``q01``/``q99`` average the per-episode quantiles, which
is not a quantile of the data (NOTES section 4). advtok fits its
``Normalizer`` on the action frames directly instead.

The frames are never all in memory. Each statistic is a merge of per-file
summaries, each a pure function of one file's actions (so a distributed engine
can compute them anywhere, in any grouping): count, min and max in the first
pass. Quantiles are found exactly by rank: the per-dim ranks that ``np.quantile``
interpolates between are narrowed down with merged histograms over the floats'
order-preserving integer keys, and the few values left in the bin that holds a
rank are gathered and sorted. The result equals ``np.quantile`` on all frames bit
for bit. ``meanstd`` merges exact integer sums (``advtok.stages.exact_sums``), which
add up the same in any order, and rounds once: it equals ``Normalizer.fit`` on all
frames bit for bit.

Further passes go through ``map_files(fn, arg, merge)``, which merges ``fn(actions, arg)``
over every file: in this process, or as tasks of an engine. Every merge is exact
and commutative (integer sums and histograms, sorted gathers), so neither the
grouping nor the order the tasks finish in changes a bit.

>>> import numpy as np
>>> from functools import reduce
>>> x = np.linspace(0, 1, 101)[:, None]
>>> one_file = lambda fn, arg, merge: reduce(merge, [fn(x, arg)])
>>> stats = dataset_statistics(one_file, "quantile", [file_summary(x)])
>>> stats[0].tolist() == np.quantile(x, 0.01, axis=0).tolist()
True
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np

from advtok.codes import code_class
from advtok.stages import MEANSTD_SIGMAS, NORMALIZATIONS, QUANTILES, Normalizer, exact_mean, exact_sums

BINS = 1 << 14  # histogram bins per rank and pass: 128 KiB each, so a key range of 2**64 needs at most 4 passes
GATHER = 1 << 22  # values gathered in all, over all ranks, once each rank's bin is that small
SIGN = np.uint64(1 << 63)


def scheme_default_normalization(scheme: str) -> str:
    """The code's own default (VLA-0 is defined on min/max, the others on the 1st/99th percentiles)."""
    return code_class(scheme).NORMALIZATION


def statistics_normalizer(mode: str | None, stats, names=None):
    """The ``advtok.Normalizer`` for ``(low, high)`` from ``dataset_statistics``, or None for ``mode=None``."""
    if mode is None:
        return None
    return Normalizer(mode, stats[0], stats[1], tuple(names) if names is not None else None)


def file_summary(actions: np.ndarray, mode: str | None = None) -> dict:
    """The mergeable first-pass summary of one file's actions (rows, D): count, min and max per dim, and
    for ``mode="meanstd"`` the exact column sums."""
    out = {"count": len(actions), "min": actions.min(axis=0, initial=np.inf), "max": actions.max(axis=0, initial=-np.inf)}
    if mode == "meanstd":
        out["sum"] = exact_sums(actions)
    return out


def merge_summaries(parts: list[dict]) -> dict:
    """One summary for all files."""
    out = {"count": sum(p["count"] for p in parts), "min": np.min([p["min"] for p in parts], axis=0),
           "max": np.max([p["max"] for p in parts], axis=0)}
    if "sum" in parts[0]:
        out["sum"] = functools.reduce(_add_sums, [p["sum"] for p in parts])
    return out


def _add_sums(a: list, b: list) -> list:
    return [None if x is None or y is None else x + y for x, y in zip(a, b)]


def squared_deviation_sums(actions: np.ndarray, mean: np.ndarray) -> list:
    """One file's part of meanstd's second pass: the exact column sums of (actions - mean)**2."""
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow becomes inf, which the Normalizer refuses
        return exact_sums((actions - mean) ** 2)


# (fn, arg, merge) -> merge over every file of fn(actions, arg); merge is exact and commutative, so the
# files (or groups of them) may be merged in any order.
MapFiles = Callable[[Callable, object, Callable], object]


def merge_rank_parts(a: dict, b: dict) -> dict:
    """Two files' (or groups') ``rank_pass`` results as one: histograms add, gathered keys join."""
    return {t: a[t] + b[t] for t in a}


def dataset_statistics(map_files: MapFiles, mode: str | None, summaries: list[dict]):
    """(low, high) per dim over every frame of the files, as ``advtok.Normalizer.fit`` computes them.

    ``summaries`` are the files' ``file_summary(actions, mode)``; every further pass is one
    ``map_files`` call, which reads the files again.
    """
    if mode is None:
        return None
    total = merge_summaries(summaries)
    if mode == "minmax":
        return total["min"], total["max"]
    if mode == "meanstd":
        n = total["count"]
        mean = exact_mean(total["sum"], n)
        deviations = map_files(squared_deviation_sums, mean, _add_sums)
        std = np.sqrt(exact_mean(deviations, n))
        with np.errstate(over="ignore", invalid="ignore"):  # statistics that overflow are refused by the Normalizer
            return mean - MEANSTD_SIGMAS * std, mean + MEANSTD_SIGMAS * std
    return _quantiles(map_files, total)


def _keys(x: np.ndarray) -> np.ndarray:
    """Order-preserving uint64 keys of float64 values (-0.0 counts as 0.0, as it compares)."""
    bits = (np.asarray(x, dtype=np.float64) + 0.0).view(np.uint64)
    return np.where(bits & SIGN, ~bits, bits | SIGN)


def _value(key: int) -> float:
    key = np.uint64(key)
    bits = key & ~SIGN if key & SIGN else ~key
    return float(np.array(bits, dtype=np.uint64).view(np.float64))


def _quantiles(map_files: MapFiles, total: dict):
    n, dims = total["count"], len(total["min"])
    # np.quantile's "linear" method: the value at virtual index (n-1)*q, between two order statistics.
    virtual = (n - 1) * np.asarray(QUANTILES)
    above = virtual >= n - 1  # numpy takes the last value there, and its gamma from index -1
    prev = np.floor(virtual)
    gamma = virtual - np.where(above, -1.0, prev)
    prev_i = np.where(above, n - 1, prev).astype(np.int64)
    next_i = np.where(above, n - 1, prev + 1).astype(np.int64)
    ranks = sorted({int(r) for r in (*prev_i, *next_i)})
    # One search per (dim, rank): the inclusive key range [lo, hi] holding that order statistic, and how many
    # values lie below lo. Each pass narrows every unfinished range by a merged histogram, or gathers its values.
    lo_keys, hi_keys = _keys(total["min"]), _keys(total["max"])
    search = {(d, r): [int(lo_keys[d]), int(hi_keys[d]), 0, n] for d in range(dims) for r in ranks}
    found = {t: _value(s[0]) for t, s in search.items() if s[0] == s[1]}  # a constant dim needs no pass
    limit = max(BINS, GATHER // len(search))
    while len(found) < len(search):
        plan = {t: s[:2] + [_shift(s[0], s[1]) if s[3] > limit else None] for t, s in search.items() if t not in found}
        merged = map_files(rank_pass, plan, merge_rank_parts)
        for t, part in merged.items():
            lo, hi, below, _ = search[t]
            shift = plan[t][2]
            if shift is None:  # gathered: the rank's value is among these keys
                found[t] = _value(np.sort(np.concatenate(part))[t[1] - below])
                continue
            cum = np.cumsum(part)
            b = int(np.searchsorted(cum, t[1] - below, side="right"))
            new_lo = lo + (b << shift)
            search[t] = [new_lo, min(hi, new_lo + (1 << shift) - 1), below + (int(cum[b - 1]) if b else 0), int(part[b])]
            if search[t][0] == search[t][1]:  # one key left: that is the value
                found[t] = _value(search[t][0])
    a = np.array([[found[(d, int(r))] for d in range(dims)] for r in prev_i])
    b = np.array([[found[(d, int(r))] for d in range(dims)] for r in next_i])
    return _lerp(a, b, gamma.reshape(-1, 1))


def _shift(lo: int, hi: int) -> int:
    """The smallest right shift of (key - lo) that puts [lo, hi] into at most BINS bins."""
    return max(0, (hi - lo).bit_length() - (BINS.bit_length() - 1))


def rank_pass(actions: np.ndarray, plan: dict) -> dict:
    """One file's part of a rank-search pass (a pure function of the file's actions and the plan).

    ``plan`` maps (dim, rank) to [lo, hi, shift]: with a shift, the histogram of the dim's keys in [lo, hi]
    over bins ``(key - lo) >> shift``; with None, those keys themselves.
    """
    out = {}
    keys = {d: _keys(actions[:, d]) for d in {d for d, _ in plan}}
    for t, (lo, hi, shift) in plan.items():
        k = keys[t[0]]
        k = k[(k >= np.uint64(lo)) & (k <= np.uint64(hi))]
        if shift is None:
            out[t] = [k]
        else:
            out[t] = np.bincount(((k - np.uint64(lo)) >> np.uint64(shift)).astype(np.int64), minlength=BINS)[:BINS]
    return out


def _lerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """numpy's quantile interpolation, operation for operation, so that the result is bit-identical."""
    diff = np.subtract(b, a)
    out = np.add(a, diff * t)
    np.subtract(b, diff * (1 - t), out=out, where=np.broadcast_to(t >= 0.5, out.shape))
    return out


def clip_policy(tok, short: bool = False) -> str:
    """What a tokenizer does with values beyond its normalization's fitted range, in a line (or, with
    ``short``, in a table cell).

    Summaries (fit-bpe, report) lead with it: bins and vla0 clip there, FAST keeps them.
    """
    n = getattr(tok, "normalizer", None)
    if n is None:
        return "raw input" if short else "no normalization: the code sees the raw values"
    if not getattr(n, "clip", True):
        return "kept" if short else n.range_policy + " (encoded beyond +-1)"
    why = "finite grid" if tok.code.CLIPS else "saved before advtok kept them"
    return f"clipped ({why})" if short else n.range_policy + f" ({why})"


def unclipped_normalize(tok):
    """The tokenizer's normalization map without its clipping (identity without normalization)."""
    return tok.normalizer.with_clip(False).normalize if tok.normalizer is not None else tok.normalize


def chunk_error(tok, chunks: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """Per chunk (N,), the round-trip error the code's bound is stated for (FAST: the chunk's L2 norm; bins
    and vla0: its largest value), in normalized units against the original before any clipping: a chunk
    that lost values to clipping shows that loss. fit-bpe and report summarize it alike."""
    n, h, d = chunks.shape
    norm = unclipped_normalize(tok)
    err = np.asarray(norm(decoded), dtype=np.float64) - np.asarray(norm(chunks), dtype=np.float64)
    if tok.code.bound(h, d)["kind"] == "max_abs":
        return np.max(np.abs(err.reshape(n, -1)), axis=1)
    return np.sqrt(np.sum(err.reshape(n, -1) ** 2, axis=1))
