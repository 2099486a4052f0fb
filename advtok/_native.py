"""advtok's hot loops in C (``advtok/_native.c``, built at install time when a compiler is there).

Loaded with ctypes: a ``dlopen``, no start-up cost. ctypes releases the GIL around each call, so
``advtok._parallel.run_parts`` threads over rows. Every function gives the same bits as its
counterpart in ``advtok._reference`` (numpy and HF tokenizers); ``advtok.backend`` picks one of
the two once per process.

``lib`` is None when the library was not built (no compiler at install time), does not load, or
``ADVTOK_NATIVE=0`` is set; ``why_not`` then says which. ``ADVTOK_NATIVE_LIB`` names another
build of the same source to load (the sanitizer test uses it).
"""

from __future__ import annotations

import ctypes
import os
import warnings
import weakref
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

import numpy as np

from advtok._parallel import run_parts

FLOATS = (np.dtype(np.float32), np.dtype(np.float64))  # coefficient types quantize takes


def _load() -> tuple[ctypes.CDLL | None, str | None]:
    if os.environ.get("ADVTOK_NATIVE", "1") == "0":
        return None, "ADVTOK_NATIVE=0 is set"
    here = Path(__file__).resolve().parent
    found = [here / f"_native_lib{s}" for s in EXTENSION_SUFFIXES if (here / f"_native_lib{s}").is_file()]
    if os.environ.get("ADVTOK_NATIVE_LIB"):
        found = [Path(os.environ["ADVTOK_NATIVE_LIB"])]
    if not found:
        return None, f"advtok/_native.c was not built (no _native_lib library in {here}; reinstall with a C compiler)"
    try:
        lib = ctypes.CDLL(str(found[0]))
    except OSError as exc:  # pragma: no cover - a library built for another platform
        return None, f"{found[0]} does not load: {exc}"
    try:
        _declare(lib)
    except AttributeError as exc:  # an older build of _native.c (an editable install not rebuilt since a pull)
        why = (f"{found[0]} is not a build of this advtok/_native.c ({exc}); rebuild it: "
               "pip install --no-deps -e . (or reinstall advtok)")
        warnings.warn(f"advtok runs its slower reference backend: {why}", RuntimeWarning, stacklevel=2)
        return None, why
    return lib, None


_P, _I64, _INT, _F32, _F64 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int, ctypes.c_float, ctypes.c_double
_TABLE = [_P, _I64, _P, _P, _P, _P, _P, _I64, _I64]  # a merge table: table_keys, n_keys, ..., n_ranks, n_ids
# Each C function: its return type and its arguments (pointers for arrays), in the order of _native.c.
_SIGNATURES = {
    "quantize_f32": (None, [_P, _I64, _F32, _I64, _I64, _P, _P]),
    "quantize_f64": (None, [_P, _I64, _F64, _I64, _I64, _P, _P]),
    "dct_f64": (None, [_P, _I64, _I64, _I64, _P, _P]),
    "dct_quantize_f64": (None, [_P, _I64, _I64, _I64, _P, _F64, _I64, _I64, _P, _P, _P]),
    "build_table": (None, [_P, _P, _I64, _P, _P, _I64]),
    "encode_symbol_rows": (_I64, [_P, _I64, _I64, _P, *_TABLE, _P, _P, _P]),
    "encode_byte_rows": (_I64, [_P, _I64, _I64, _P, _P, _P, _P, _P, _P, *_TABLE, _P, _P, _P, _P, _P]),
    "words_open": (_P, []),
    "words_close": (None, [_P]),
    "tokens_to_values": (None, [_P, _P, _P, _I64, _I64, _P, _P, _P, _P, _I64, _P, _P]),
    "gather_bytes": (None, [_P, _I64, _P, _P, _P, _P]),
    "text_ids": (_I64, [_P, _P, _I64, _P, _P, _P, _I64, _P, _I64, _P, _P]),
    "parse_digits": (_I64, [_P, _P, _I64, _P, _I64, _I64, _I64, _P, _P, _P]),
    "layout_rows": (None, [_P, _I64, _P, _P, _I64, _P, _I64, _INT, _I64, _I64, _I64, _P, _P, _P, _P, _P, _P, _P]),
}


def _declare(lib: ctypes.CDLL) -> None:
    """The C functions' argument and return types (an AttributeError names a function ``lib`` lacks)."""
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes


lib, why_not = _load()


def _c(a: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def _call(fn, *args):
    """``fn(*args)`` with every array passed as the address of its data (callers make them contiguous)."""
    return fn(*(a.ctypes.data if isinstance(a, np.ndarray) else a for a in args))


def _clip_stats(run, n: int, work: int) -> tuple[int, int, int]:
    """``run(a, b, stats)`` over the row parts; (values clipped below, clipped above, largest code) of them all."""

    def part(a: int, b: int) -> list[int]:
        stats = np.zeros(3, dtype=np.int64)
        run(a, b, stats)
        return stats.tolist()

    parts = run_parts(part, n, work)
    return sum(p[0] for p in parts), sum(p[1] for p in parts), max((p[2] for p in parts), default=0)


def quantize(coef: np.ndarray, scale, offset: int, high: int):
    """(N, H, D) float32/float64 -> (codes (N, H*D) int32 ``rint(coef * scale) - offset`` clipped to [0, high]
    (no upper clip when high < 0), values clipped below, values clipped above, largest code).

    ``scale`` is cast to the coefficients' type, in which ``coef * scale`` is computed.
    """
    coef = np.ascontiguousarray(coef)
    if coef.dtype not in FLOATS:
        raise TypeError(f"quantize takes float32 or float64 coefficients, not {coef.dtype}")
    n = coef.shape[0]
    k = int(np.prod(coef.shape[1:]))
    out = np.empty((n, k), dtype=np.int32)
    fn = lib.quantize_f32 if coef.dtype == np.float32 else lib.quantize_f64
    scale = float(coef.dtype.type(scale))  # exact: ctypes passes it on in the coefficients' type
    flat = coef.reshape(n, k)
    run = lambda a, b, stats: _call(fn, flat[a:b], (b - a) * k, scale, int(offset), int(high), out[a:b], stats)
    return (out, *_clip_stats(run, n, coef.size))


def dct(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``advtok.stages.DCT.sums``: (N, H, D) -> float64 coefficients, threaded over chunks."""
    x, c = _c(x, np.float64), _c(c, np.float64)
    n, h, d = x.shape
    coef = np.empty_like(x)
    run_parts(lambda a, b: _call(lib.dct_f64, x[a:b], b - a, h, d, c, coef[a:b]), n, x.size)
    return coef


def dct_quantize(x: np.ndarray, c: np.ndarray, scale: float, offset: int, high: int):
    """``quantize(dct(x, c), scale, offset, high)`` in one pass, threaded over chunks: (codes, below, above, top)."""
    x, c = _c(x, np.float64), _c(c, np.float64)
    n, h, d = x.shape
    codes = np.empty((n, h * d), dtype=np.int32)
    run = lambda a, b, stats: _call(lib.dct_quantize_f64, x[a:b], b - a, h, d, c, float(scale), int(offset),
                                    int(high), codes[a:b], stats, np.empty(h * d, dtype=np.float64))
    return (codes, *_clip_stats(run, n, x.size))


def build_table(keys: np.ndarray, ranks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open-addressing hash table from pair key (left * n_ids + right) to merge rank: (table_keys, table_ranks).

    A pair listed twice keeps its last rank, as HF tokenizers' merge map does."""
    keys, ranks = _c(keys, np.int64), _c(ranks, np.int32)
    size = 1
    while size < 4 * max(keys.size, 1):
        size <<= 1
    table_keys = np.full(size, -1, dtype=np.int64)
    table_ranks = np.full(size, -1, dtype=np.int32)
    _call(lib.build_table, keys, ranks, keys.size, table_keys, table_ranks, size)
    return table_keys, table_ranks


def _merge_call(fn, codes, needs, first_args, merger_args, complete=None, cache=None):
    """One C merge call over (n, k) rows: (flat int32 ids, int64 lengths, ok)."""
    keys, ranks, left, right, new, self_r, n_ids = merger_args
    keys, ranks = _c(keys, np.int64), _c(ranks, np.int32)
    left, right, new, self_r = (_c(a, np.int32) for a in (left, right, new, self_r))
    n, k = codes.shape
    needs = _c(needs, np.int64)
    out = np.empty(max(int(needs.sum()), 1), dtype=np.int32)  # a row yields at most one id per symbol
    lengths = np.zeros(n, dtype=np.int64)
    extra = [] if complete is None else [complete]
    last = [] if cache is None else [cache.ptr]
    o = _call(fn, codes, n, k, *first_args, keys, keys.size, ranks, left, right, new, self_r, left.size, int(n_ids),
              out, lengths, *extra, needs, *last)
    if o == -2:
        raise MemoryError("advtok's C BPE encoder could not allocate its block buffers")
    if o < 0:
        return out[:0], lengths, False
    return out[:o], lengths, True


def encode_symbol_rows(codes, symbol_ids, *merger_args):
    """advtok's BPE: (N, K) codes, each row one word of the symbols ``symbol_ids[code]`` -> (flat int32 ids,
    int64 lengths, ok). ``ok`` is False when the table is not rank-monotone. Codes must index ``symbol_ids``
    (callers check)."""
    codes = _c(codes, np.int32)
    needs = np.full(codes.shape[0], codes.shape[1], dtype=np.int64)
    return _merge_call(lib.encode_symbol_rows, codes, needs, [_c(symbol_ids, np.int32)], merger_args)


class WordCache:
    """The C encoder's merged words for one merge table (``words_open``), freed with this object.

    One call at a time uses it; the words it holds are valid for the tables it was filled with."""

    def __init__(self):
        self.ptr = lib.words_open()
        if not self.ptr:
            raise MemoryError("advtok's C BPE encoder could not allocate a word cache")
        weakref.finalize(self, lib.words_close, self.ptr)


def encode_byte_rows(codes, classes, first_b, last_b, width, inner, byte_ids, *merger_args, cache: WordCache):
    """The reference byte-level BPE: (N, K) code points -> (flat int32 ids, lengths, complete, ok), with the
    words ``cache`` holds from earlier calls on the same tables (and those it meets, for later calls).

    A row is incomplete when the vocabulary has no id for one of its bytes; the byte is dropped, as the
    reference drops it. ``ok`` is False when the merge table is not rank-monotone."""
    codes = _c(codes, np.int32)
    width = _c(width, np.int8)
    n, k = codes.shape
    if codes.size and int(codes.max()) < 0x80:  # ASCII, one byte each: no gather (a tenth of the encode)
        needs = np.full(n, k, dtype=np.int64)
    else:
        needs = width[codes].sum(axis=1, dtype=np.int64)
    complete = np.ones(codes.shape[0], dtype=np.bool_)
    first = [_c(classes, np.int8), _c(first_b, np.uint8), _c(last_b, np.uint8), width, _c(inner, np.uint8),
             _c(byte_ids, np.int32)]
    flat, lengths, ok = _merge_call(lib.encode_byte_rows, codes, needs, first, merger_args, complete, cache)
    return flat, lengths, complete, ok


def tokens_to_values(flat, lengths, k, vals, off, length, whole):
    """Ragged ids -> ((N, K) float64, int8 state per row), through each token's own values
    ``vals[off[id]:off[id] + length[id]]`` (float64). State: 0 valid; 1 an id out of range; 2 the wrong
    number of values; 3 a token that is not whole values. Rows that are not valid hold zeros."""
    flat, lengths = _c(flat, np.int64), _c(lengths, np.int64)
    vals, off, length, whole = _c(vals, np.float64), _c(off, np.int64), _c(length, np.int64), _c(whole, np.uint8)
    n = lengths.size
    starts = np.cumsum(lengths) - lengths
    out = np.empty((n, k), dtype=np.float64)
    state = np.empty(n, dtype=np.int8)
    run_parts(lambda a, b: _call(lib.tokens_to_values, flat, starts[a:], lengths[a:], b - a, k, vals, off, length,
                                 whole, length.size, out[a:], state[a:]), n, out.size)
    return out, state


def gather_bytes(ids, table, offsets, lengths) -> bytes:
    """The bytes ``table[offsets[i]:offsets[i] + lengths[i]]`` of every id, back to back."""
    ids, offsets, lengths = _c(ids, np.int64), _c(offsets, np.int64), _c(lengths, np.int64)
    table = _c(table, np.uint8)
    out = np.empty(int(lengths[ids].sum()), dtype=np.uint8)
    _call(lib.gather_bytes, ids, ids.size, table, offsets, lengths, out)
    return out.tobytes()


def text_ids(vals, counts, t_flat, t_off, t_len, sep):
    """Rows of integers -> VLM ids: each value's ids from the table, ``sep`` between values.

    Returns (flat int32, lengths, ok); ok is False when a value has no table entry."""
    vals, counts = _c(vals, np.int64), _c(counts, np.int64)
    t_flat, t_off, t_len, sep = _c(t_flat, np.int64), _c(t_off, np.int64), _c(t_len, np.int64), _c(sep, np.int64)
    args = [vals, counts, counts.size, t_flat, t_off, t_len, t_len.size, sep, sep.size]
    total = _call(lib.text_ids, *args, None, None)
    if total < 0:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64), False
    out = np.empty(total, dtype=np.int32)
    lengths = np.zeros(counts.size, dtype=np.int64)
    _call(lib.text_ids, *args, out, lengths)
    return out, lengths, True


def parse_digits(flat, lengths, codes, width, max_value):
    """VLM ids -> (values flat int64, values per row, int8 state per row), each digit and the separator one
    token (``codes``: id -> 0..9, 10 for the separator, -1 otherwise); see ``advtok._reference.parse_digits``."""
    flat, lengths, codes = _c(flat, np.int64), _c(lengths, np.int64), _c(codes, np.int8)
    n = lengths.size
    vals = np.empty(max(flat.size, 1), dtype=np.int64)
    counts, state = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int8)
    o = _call(lib.parse_digits, flat, lengths, n, codes, codes.size, int(width), int(max_value), vals, counts, state)
    return vals[:o], counts, state


def layout_rows(head, flat, act_len, suffix, pad_id, left, lo_in, hi_extra, width):
    """Rows ``head + actions[m] + suffix`` padded to ``width``: (input_ids, attention_mask, loss_mask,
    position_ids, starts, loss_rows, loss_cols); see ``advtok._reference.layout_rows``."""
    head, flat, act_len, suffix = (_c(a, np.int64) for a in (head, flat, act_len, suffix))
    m = act_len.size
    ids = np.full((m, width), pad_id, dtype=np.int64)
    attention = np.zeros((m, width), dtype=np.int64)
    loss = np.zeros((m, width), dtype=np.bool_)
    position = np.empty((m, width), dtype=np.int64)
    starts = np.empty(m, dtype=np.int64)
    n_loss = int((head.size - lo_in + act_len + hi_extra).sum())
    rows, cols = np.empty(n_loss, dtype=np.int64), np.empty(n_loss, dtype=np.int64)
    _call(lib.layout_rows, head, head.size, flat, act_len, m, suffix, suffix.size, int(bool(left)), int(lo_in),
          int(hi_extra), int(width), ids, attention, loss, position, starts, rows, cols)
    return ids, attention, loss, position, starts, rows, cols
