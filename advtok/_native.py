"""The FAST encode path in C (``advtok/_native.c``, built at install time when a compiler is there).

numba spends about 0.4 s of every fresh process on its first call, even with
cached kernels; the encode command as a whole takes less. This library holds
ports of the kernels that encoding a non-compat FAST tokenizer needs, with the
same results bit for bit, and costs a ``dlopen``. ctypes releases the GIL
around each call, so ``advtok._parallel.run_parts`` still threads over rows.

``lib`` is None when the library was not built (no compiler at install time),
does not load, or ``ADVTOK_NATIVE=0`` is set; ``why_not`` then says which.
Callers fall back to numba, then to array code or HF tokenizers.
"""

from __future__ import annotations

import ctypes
import os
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
    if not found:
        return None, f"advtok/_native.c was not built (no _native_lib library in {here}; reinstall with a C compiler)"
    try:
        lib = ctypes.CDLL(str(found[0]))
    except OSError as exc:  # pragma: no cover - a library built for another platform
        return None, f"{found[0]} does not load: {exc}"
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.quantize_f32.argtypes = [p, i64, ctypes.c_float, i64, i64, p, p]
    lib.quantize_f64.argtypes = [p, i64, ctypes.c_double, i64, i64, p, p]
    lib.quantize_f32.restype = lib.quantize_f64.restype = None
    lib.dct_f64.argtypes = [p, i64, i64, i64, p, p]
    lib.dct_quantize_f64.argtypes = [p, i64, i64, i64, p, ctypes.c_double, i64, i64, p, p, p]
    lib.dct_f64.restype = lib.dct_quantize_f64.restype = None
    lib.build_table.argtypes = [p, p, i64, p, p, i64]
    lib.build_table.restype = None
    lib.encode_symbol_rows.argtypes = [p, i64, i64, p, p, i64, p, p, p, p, p, i64, i64, p, p]
    lib.encode_symbol_rows.restype = i64
    return lib, None


lib, why_not = _load()


def _c(a: np.ndarray, dtype) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=dtype)


def quantize(coef: np.ndarray, scale, offset: int, high: int):
    """``advtok._kernels.quantize`` in C: (N, H, D) float32/float64 -> (codes (N, H*D) int32, below, above, top).

    ``scale`` is cast to the coefficients' type, in which ``coef * scale`` is computed.
    """
    coef = np.ascontiguousarray(coef)
    if coef.dtype not in FLOATS:
        raise TypeError(f"quantize takes float32 or float64 coefficients, not {coef.dtype}")
    n, h, d = coef.shape
    out = np.empty((n, h * d), dtype=np.int32)
    stats = np.zeros(3, dtype=np.int64)
    fn = lib.quantize_f32 if coef.dtype == np.float32 else lib.quantize_f64
    scale = float(coef.dtype.type(scale))  # exact: ctypes passes it on in the coefficients' type
    fn(coef.ctypes.data, coef.size, scale, int(offset), int(high), out.ctypes.data, stats.ctypes.data)
    below, above, top = stats.tolist()
    return out, below, above, top


def dct(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``advtok.stages.DCT.sums`` in C: (N, H, D) -> float64 coefficients, threaded over chunks."""
    x, c = _c(x, np.float64), _c(c, np.float64)
    n, h, d = x.shape
    coef = np.empty_like(x)
    run_parts(lambda a, b: lib.dct_f64(x[a:b].ctypes.data, b - a, h, d, c.ctypes.data, coef[a:b].ctypes.data), n, x.size)
    return coef


def dct_quantize(x: np.ndarray, c: np.ndarray, scale: float, offset: int, high: int):
    """``quantize(dct(x, c), scale, offset, high)`` in one pass, threaded over chunks: (codes, below, above, top)."""
    x, c = _c(x, np.float64), _c(c, np.float64)
    n, h, d = x.shape
    codes = np.empty((n, h * d), dtype=np.int32)

    def part(a: int, b: int) -> list[int]:
        stats, scratch = np.zeros(3, dtype=np.int64), np.empty(h * d, dtype=np.float64)
        lib.dct_quantize_f64(x[a:b].ctypes.data, b - a, h, d, c.ctypes.data, float(scale), int(offset), int(high),
                             codes[a:b].ctypes.data, stats.ctypes.data, scratch.ctypes.data)
        return stats.tolist()

    parts = run_parts(part, n, x.size)
    return codes, sum(p[0] for p in parts), sum(p[1] for p in parts), max((p[2] for p in parts), default=0)


def build_table(keys: np.ndarray, ranks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``advtok._merge_jit.build_table`` in C: pair keys -> (table_keys, table_ranks).

    A pair listed twice keeps its last rank, as HF tokenizers' merge map does."""
    keys, ranks = _c(keys, np.int64), _c(ranks, np.int32)
    size = 1
    while size < 4 * max(keys.size, 1):
        size <<= 1
    table_keys = np.full(size, -1, dtype=np.int64)
    table_ranks = np.full(size, -1, dtype=np.int32)
    lib.build_table(keys.ctypes.data, ranks.ctypes.data, keys.size, table_keys.ctypes.data, table_ranks.ctypes.data,
                    size)
    return table_keys, table_ranks


def encode_symbol_rows(codes, symbol_ids, table_keys, table_ranks, left_of, right_of, new_of, self_rank, n_ids):
    """``advtok._merge_jit.encode_symbol_rows`` in C: (N, K) codes -> (flat int32 ids, int64 lengths, ok).

    ``ok`` is False when the table is not rank-monotone. Codes must index ``symbol_ids`` (callers check).
    """
    codes = _c(codes, np.int32)
    n, k = codes.shape
    tables = [_c(a, t) for a, t in ((symbol_ids, np.int32), (table_keys, np.int64), (table_ranks, np.int32),
                                    (left_of, np.int32), (right_of, np.int32), (new_of, np.int32),
                                    (self_rank, np.int32))]
    symbols, keys, ranks, left, right, new, self_r = tables
    out = np.empty(n * k, dtype=np.int32)  # a row yields at most one id per symbol
    lengths = np.zeros(n, dtype=np.int64)
    o = lib.encode_symbol_rows(codes.ctypes.data, n, k, symbols.ctypes.data, keys.ctypes.data, keys.size,
                               ranks.ctypes.data, left.ctypes.data, right.ctypes.data, new.ctypes.data,
                               self_r.ctypes.data, left.size, int(n_ids), out.ctypes.data, lengths.ctypes.data)
    if o == -2:
        raise MemoryError("advtok's C BPE encoder could not allocate its block buffers")
    if o < 0:
        return out[:0], lengths, False
    return out[:o], lengths, True
