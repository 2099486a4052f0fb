"""The four action codes, each between normalized chunks and id sequences.

A code sees chunks already normalized to [-1, 1], shape (N, H, D), and knows
nothing of raw units; ``advtok.tokenizer.Tokenizer`` adds normalization.
Every code has the same three calls:

    encode_flat(x)                   -> (flat int32 ids, lengths (N,), values clipped by the code range)
    encode(x)                        -> list of N int32 id arrays
    decode(flat, lengths, H, D)      -> (x (N, H, D) float64, valid (N,), reasons)
    clipped(x)                       -> how many values the code range clipped
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from advtok import _native, ragged
from advtok._lazy import compiled
from advtok.bpe import ByteLevelBPE, SymbolBPE
from advtok.errors import AdvtokError
from advtok.stages import DCT, FrequencyMajor, Integers, Pipeline, Quantize, UniformBins, dct_matrix
from advtok.vlm import IntegerText

_jit = compiled("advtok._kernels")  # one-pass loops, the `speed` extra; imported on first use


def _quantize_kernel(dtype):
    """The one-pass quantize loop for these coefficients: C when built (no numba start-up), else numba, else None."""
    if _native.lib is not None and dtype in _native.FLOATS:
        return _native.quantize
    return _jit.quantize if _jit else None


def _tail(ids: np.ndarray, tail_end: int | None) -> np.ndarray:
    """Map code id i onto ``tail_end - 1 - i``, the tail of a VLM vocabulary (its own inverse)."""
    return ids if tail_end is None else (tail_end - 1 - ids).astype(ids.dtype)


class _Encodes:
    """``encode`` as the ragged split of ``encode_flat``."""

    def encode(self, x: np.ndarray) -> list[np.ndarray]:
        flat, lengths, _ = self.encode_flat(x)
        return ragged.split(flat, lengths)


@dataclass(frozen=True, eq=False)
class FastCode(_Encodes):
    """FAST: DCT along time, ``round(coef * scale)``, frequency-major flatten, BPE.

    ``compat`` reproduces the reference processor: values below ``min_token``
    clip to it and there is no upper clip. Otherwise codes are clipped to the
    alphabet on both sides (and counted); with normalized input the alphabet
    covers every possible coefficient, so nothing is clipped.
    """

    bpe: "ByteLevelBPE | SymbolBPE"
    scale: float
    min_token: int
    alphabet_size: int
    compat: bool
    tail_end: int | None = None

    @property
    def vocab_size(self) -> int:
        return self.bpe.vocab_size

    def _quantized(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """Codes ``round(DCT(x) * scale) - min_token`` (N, H*D), clipped to the alphabet, and how many were clipped.

        ``compat`` clips below only, as the reference does, and transforms as it does (pocketfft,
        in the input's float type). advtok's own code transforms with ``DCT.sums``, in float64;
        with the C library built, the transform and the quantization are one pass.
        """
        n, h, d = x.shape
        high = -1 if self.compat else self.alphabet_size - 1
        if not self.compat and _native.lib is not None:
            v, below, above, _ = _native.dct_quantize(x, dct_matrix(h), self.scale, self.min_token, high)
            return v, below + above
        coef = DCT().forward(x) if self.compat else DCT().sums(x)
        quantize = _quantize_kernel(coef.dtype)
        if quantize is not None:
            v, below, above, _ = quantize(np.ascontiguousarray(coef), coef.dtype.type(self.scale), self.min_token, high)
            return v, below + above
        v = Pipeline((Quantize(self.scale), FrequencyMajor(h, d))).forward(coef).astype(np.int64) - self.min_token
        clipped = (v < 0) | (v > high) if high >= 0 else v < 0
        return np.clip(v, 0, high if high >= 0 else None), int(clipped.sum())

    def clipped(self, x: np.ndarray) -> int:
        return self._quantized(x)[1]

    def encode_flat(self, x: np.ndarray):
        v, clipped = self._quantized(x)
        if not self.compat:
            flat, lengths = self.bpe.encode_flat(v)
            return _tail(flat, self.tail_end), lengths, clipped
        # The reference vocabulary may lack the bytes of a value never seen in fitting, and its
        # BPE then drops that value without a word; advtok refuses such rows instead.
        flat, lengths, complete = self.bpe.encode_flat(v)
        lost = ~complete
        if lost.any():
            i = int(np.flatnonzero(lost)[0])
            raise AdvtokError(
                f"chunk {i} holds DCT codes this tokenizer's vocabulary cannot represent ({int(lost.sum())} chunks "
                f"in all; its rounded coefficients span {int(v[i].min()) + self.min_token}..{int(v[i].max()) + self.min_token})"
                ". The input is outside what the tokenizer was fitted on: normalize it as the fitting data was, "
                "or refit on data like it")
        return _tail(flat, self.tail_end), lengths, clipped

    def decode(self, flat, lengths, h: int, d: int):
        # Codes come back as (code + min_token) / scale: the inverse of Quantize, in the decoding pass.
        coef, valid, reasons = self.bpe.decode(_tail(flat, self.tail_end), lengths, h * d,
                                               dequant=(self.min_token, float(self.scale)))
        return DCT().inverse(FrequencyMajor(h, d).inverse(coef)), valid, reasons


@dataclass(frozen=True, eq=False)
class BinsCode(_Encodes):
    """Action Bins: one id per scalar, timestep-major, decoded to bin centers."""

    bins: int
    tail_end: int | None = None

    @property
    def vocab_size(self) -> int:
        return self.bins

    def clipped(self, x: np.ndarray) -> int:
        return 0  # normalization already clipped to [-1, 1]; the bins cover it

    def encode_flat(self, x: np.ndarray):
        ids = UniformBins(self.bins).forward(x.reshape(-1)).astype(np.int32)
        n = x.shape[0]
        return _tail(ids, self.tail_end), np.full(n, ids.size // max(n, 1), dtype=np.int64), 0

    def decode(self, flat, lengths, h: int, d: int):
        k = h * d
        n = len(lengths)
        ids = _tail(flat, self.tail_end)
        row_of = np.repeat(np.arange(n), lengths)
        out_of_range = np.bincount(row_of, weights=(ids < 0) | (ids >= self.bins), minlength=n) > 0
        valid = (lengths == k) & ~out_of_range
        x = np.zeros((n, k))
        rows = np.flatnonzero(valid)
        starts = np.cumsum(lengths) - lengths
        if rows.size:
            x[rows] = UniformBins(self.bins).inverse(ids[starts[rows][:, None] + np.arange(k)])
        reasons = [None] * n
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        for i in np.flatnonzero(~valid).tolist():
            seq = ids[bounds[i] : bounds[i + 1]]
            bad = seq[(seq < 0) | (seq >= self.bins)]
            reasons[i] = (f"id {int(_tail(bad[:1], self.tail_end)[0])} is not a bin (bins are 0..{self.bins - 1}"
                          f"{'' if self.tail_end is None else ' before the vocabulary-tail mapping'})"
                          if bad.size else f"has {seq.size} ids, expected {k} (H={h} x D={d})")
        return x.reshape(n, h, d), valid, reasons


@dataclass(frozen=True, eq=False)
class Vla0Code(_Encodes):
    """VLA-0: integers 0..B as text, timestep-major, one separator between values."""

    text: IntegerText

    @property
    def b(self) -> int:
        return self.text.max_value

    @property
    def vocab_size(self) -> int:
        return self.text.vlm.vocab_size

    def clipped(self, x: np.ndarray) -> int:
        return 0

    def encode_flat(self, x: np.ndarray):
        ints = Integers(self.b).forward(x.reshape(-1))
        n = x.shape[0]
        return (*self.text.encode_flat(ints, np.full(n, ints.size // max(n, 1), dtype=np.int64)), 0)

    def decode(self, flat, lengths, h: int, d: int):
        k = h * d
        n = len(lengths)
        x = np.zeros((n, k))
        valid = np.zeros(n, dtype=bool)
        reasons: list[str | None] = [None] * n
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        parsed = self.text.decode_flat(flat, lengths)
        for i, vals in enumerate(parsed):
            if isinstance(vals, str):
                reasons[i] = vals
            elif vals.size != k:
                reasons[i] = f"has {vals.size} integers, expected {k} (H={h} x D={d})"
            else:
                x[i] = Integers(self.b).inverse(vals)
                valid[i] = True
        return x.reshape(n, h, d), valid, reasons


@dataclass(frozen=True, eq=False)
class TextualFastCode(_Encodes):
    """Textual FAST: FAST ids written as decimal text, read by the VLM's own tokenizer."""

    fast: FastCode
    text: IntegerText

    @property
    def vocab_size(self) -> int:
        return self.text.vlm.vocab_size

    def clipped(self, x: np.ndarray) -> int:
        return self.fast.clipped(x)

    def encode_flat(self, x: np.ndarray):
        flat, lengths, clipped = self.fast.encode_flat(x)
        return (*self.text.encode_flat(flat, lengths), clipped)

    def decode(self, flat, lengths, h: int, d: int):
        n = len(lengths)
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        parsed = self.text.decode_flat(flat, lengths)
        ok = np.array([not isinstance(p, str) for p in parsed], dtype=bool)
        fast_seqs = [p if isinstance(p, np.ndarray) else np.zeros(0, dtype=np.int64) for p in parsed]
        f_flat, f_len = ragged.concat(fast_seqs)
        x, valid, reasons = self.fast.decode(f_flat, f_len, h, d)
        for i, p in enumerate(parsed):
            if isinstance(p, str):
                reasons[i] = p
        return x, valid & ok, reasons
