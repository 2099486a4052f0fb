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

from advtok import backend, ragged
from advtok.bpe import ByteLevelBPE, SymbolBPE
from advtok.errors import MAX_ID, AdvtokError, NonFiniteError
from advtok.stages import DCT, FrequencyMajor, Integers, UniformBins, dct_matrix
from advtok.vlm import IntegerText

# Escape reach is kept below 2**30 so that quantized codes 0..2*reach fit the int32 the loops write.
ESCAPE_REACH_CAP = (1 << 30) - 1


def _tail(ids: np.ndarray, tail_end: int | None) -> np.ndarray:
    """Map code id i onto ``tail_end - 1 - i``, the tail of a VLM vocabulary (its own inverse)."""
    return ids if tail_end is None else (tail_end - 1 - ids).astype(ids.dtype)


def _outside_unit(x: np.ndarray) -> int:
    """How many values lie outside [-1, 1], which the bins and VLA-0 codes clip to (two reductions when none do)."""
    if x.size == 0 or (x.min() >= -1.0 and x.max() <= 1.0):
        return 0
    return int(np.count_nonzero((x < -1.0) | (x > 1.0)))


class _Encodes:
    """``encode`` as the ragged split of ``encode_flat``."""

    def encode(self, x: np.ndarray) -> list[np.ndarray]:
        flat, lengths, _ = self.encode_flat(x)
        return ragged.split(flat, lengths)


@dataclass(frozen=True, eq=False)
class FastCode(_Encodes):
    """FAST: DCT along time, ``round(coef * scale)``, frequency-major flatten, BPE.

    ``compat`` reproduces the reference processor: values below ``min_token``
    clip to it and there is no upper clip.

    advtok's own code (``compat`` false) gives each value in ``min_token..-min_token``
    one BPE symbol; with ``escape_digits`` m > 0 (every code fitted since escapes
    exist) a value beyond that core is written as an escape symbol (one per sign)
    followed by m base-(core size) digits of its distance past the core, so large
    coefficients from values beyond q01/q99 are encoded, not clipped. Only values
    beyond ``reach`` clip, and they are counted. Without escapes (artifacts saved
    before them) codes clip to the alphabet on both sides, as they did.
    """

    bpe: "ByteLevelBPE | SymbolBPE"
    scale: float
    min_token: int
    alphabet_size: int
    compat: bool
    tail_end: int | None = None
    escape_digits: int = 0

    @property
    def vocab_size(self) -> int:
        return self.bpe.vocab_size

    @property
    def reach(self) -> int:
        """The largest ``|round(coef * scale)|`` the code represents (escape mode); beyond it values clip."""
        r = -self.min_token
        return r + (2 * r + 1) ** self.escape_digits

    def _window(self) -> tuple[int, int]:
        """(offset, high): codes are ``round(coef * scale) - offset`` in ``0..high`` (high < 0: no upper clip)."""
        if self.escape_digits:
            return -self.reach, 2 * self.reach
        return self.min_token, -1 if self.compat else self.alphabet_size - 1

    def _quantized(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """``_quantize``, refusing codes too large to quantize (checked only when something clipped or was huge)."""
        v, clipped, top = self._quantize(x)
        if clipped or top > MAX_ID:
            self._refuse_overflow(x)
        return v, clipped

    def _refuse_overflow(self, x: np.ndarray) -> None:
        """The kernels turn an infinite, NaN or beyond-int64 ``coef * scale`` into the lowest code, a clip to
        the wrong end, and compat codes (no upper clip) beyond int32 wrap around; finite input must not end
        there silently. Anything short of that clips to the alphabet as usual, counted."""
        offset = self._window()[0]
        limit = MAX_ID if self.compat else 2.0**62
        with np.errstate(over="ignore", invalid="ignore"):
            coef = (DCT().forward(x) if self.compat else DCT().sums(x)).reshape(len(x), -1)
            too_big = ~(np.abs(np.rint(coef * coef.dtype.type(self.scale)) - offset) <= limit)
        if too_big.any():
            i, j = (int(t) for t in np.argwhere(too_big)[0])
            raise NonFiniteError(
                f"chunk {i}: DCT coefficient {j} is {coef[i, j]}, and times the scale {self.scale} it is beyond the "
                f"{'32' if self.compat else '64'}-bit codes; the input is far outside the range the tokenizer was "
                "fitted on. Normalize it the way the fitting data was normalized")

    def _quantize(self, x: np.ndarray) -> tuple[np.ndarray, int, int]:
        """Codes ``round(DCT(x) * scale) - offset`` (N, H*D) in ``0..high``, how many were clipped to that,
        and the largest code as int64 (before the int32 store, so a compat code past int32 shows there).

        Without escapes, offset is ``min_token`` and high the alphabet's last symbol (``compat`` clips
        below only, as the reference does, and transforms as it does: pocketfft, in the input's float
        type). With escapes the window is ``-reach..reach`` (offset ``-reach``). advtok's own code
        transforms with ``DCT.sums``, in float64, and transform and quantization are one pass
        (``advtok.backend``).
        """
        offset, high = self._window()
        with np.errstate(invalid="ignore"):  # inf and NaN become the lowest int64, counted below and refused
            if not self.compat:
                v, below, above, top = backend.dct_quantize(x, dct_matrix(x.shape[1]), self.scale, offset, high)
                return v, below + above, top
            coef = np.ascontiguousarray(DCT().forward(x))
            if coef.dtype not in backend.FLOATS:
                coef = coef.astype(np.float64)
            v, below, above, top = backend.quantize(coef, coef.dtype.type(self.scale), offset, high)
        return v, below + above, top

    def clipped(self, x: np.ndarray) -> int:
        return self._quantized(x)[1]

    def encode_flat(self, x: np.ndarray):
        v, clipped = self._quantized(x)
        if self.escape_digits:
            flat, lengths = self._encode_escaped(v - self.reach)
            return _tail(flat, self.tail_end), lengths, clipped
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

    def _encode_escaped(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed codes (N, K) -> ids. Rows within the core take the compiled merge of fixed-width rows;
        the few rows holding an escape are ragged and go through HF tokenizers, which merges alike."""
        r = -self.min_token
        escaped = (np.abs(values) > r).any(axis=1)
        if not escaped.any():
            return self.bpe.encode_flat(values + r)
        plain = self.bpe.encode_flat(values[~escaped] + r)
        symbols = escape_symbols(values[escaped], r, self.escape_digits)
        return ragged.merge_rows(escaped, plain, self.bpe.encode_ragged(*symbols))

    def decode(self, flat, lengths, h: int, d: int):
        ids = _tail(flat, self.tail_end)
        if self.escape_digits:
            coef, valid, reasons = self._decode_escaped(ids, lengths, h * d)
        else:  # codes come back as (code + min_token) / scale: the inverse of Quantize, in the decoding pass
            coef, valid, reasons = self.bpe.decode(ids, lengths, h * d, dequant=(self.min_token, float(self.scale)))
        return DCT().inverse(FrequencyMajor(h, d).inverse(coef)), valid, reasons

    def _decode_escaped(self, ids, lengths, k: int):
        """Rows of k core symbols (nearly all) take the compiled decode; rows it refuses or that hold an
        escape symbol are parsed here."""
        r = -self.min_token
        codes, valid, reasons = self.bpe.decode(ids, lengths, k)
        parse = ~valid | (codes >= 2 * r + 1).any(axis=1)
        coef = (codes - r) / float(self.scale)
        if parse.any():
            rows = np.flatnonzero(parse)
            lengths = np.asarray(lengths, dtype=np.int64)
            sub_len = lengths[rows]
            within = np.arange(sub_len.sum()) - np.repeat(np.cumsum(sub_len) - sub_len, sub_len)
            sub_ids = ids[np.repeat((np.cumsum(lengths) - lengths)[rows], sub_len) + within]
            sub_coef, sub_valid, sub_reasons = self._parse_escaped(sub_ids, sub_len, k)
            coef[rows], valid[rows] = sub_coef, sub_valid
            for j, i in enumerate(rows.tolist()):
                reasons[i] = sub_reasons[j]
        coef[~valid] = 0.0
        return coef, valid, reasons

    def _parse_escaped(self, ids, lengths, k: int):
        n = len(lengths)
        symbols, counts, bad_id = self.bpe.symbols(ids, lengths)
        values, nvals, bad_escape = unescape_symbols(symbols, counts, -self.min_token, self.escape_digits)
        valid = ~bad_id & ~bad_escape & (nvals == k)
        coef = np.zeros((n, k))
        if valid.all():
            coef[:] = values.reshape(n, k) / float(self.scale)
        else:
            rows = np.flatnonzero(valid)
            if rows.size:
                start = np.cumsum(nvals) - nvals
                coef[rows] = values[start[rows][:, None] + np.arange(k)] / float(self.scale)
        reasons: list[str | None] = [None] * n
        for i in np.flatnonzero(~valid).tolist():
            reasons[i] = (self.bpe.why_bad_id(ids, lengths, i) if bad_id[i] else
                          f"an escape symbol lacks its {self.escape_digits} digits" if bad_escape[i] else
                          f"decodes to {int(nvals[i])} values, expected {k}")
        return coef, valid, reasons


def escape_digits_for(core_radius: int, needed: int, cap: int = ESCAPE_REACH_CAP) -> int:
    """The fewest digits (at least 1) whose reach ``r + (2r+1)**m`` is at least ``needed``, within ``cap``."""
    base, m = 2 * core_radius + 1, 1
    while core_radius + base ** m < needed and core_radius + base ** (m + 1) <= cap:
        m += 1
    return m


def escape_symbols(values: np.ndarray, r: int, digits: int) -> tuple[np.ndarray, np.ndarray]:
    """Signed codes (N, K) -> symbol rows (flat, lengths): ``v + r`` for |v| <= r; otherwise the escape
    ``2r+1`` (positive) or ``2r+2`` (negative), then ``|v| - r - 1`` in ``digits`` base-(2r+1) digits,
    least significant first.

    >>> flat, lengths = escape_symbols(np.array([[0, 3, -2]]), 1, 2)
    >>> flat.tolist(), lengths.tolist()
    ([1, 3, 1, 0, 4, 0, 0], [7])
    """
    v = np.asarray(values, dtype=np.int64)
    base = 2 * r + 1
    big = np.abs(v) > r
    width = np.where(big, 1 + digits, 1)
    lengths = width.sum(axis=1)
    width, v, big = width.reshape(-1), v.reshape(-1), big.reshape(-1)
    start = np.cumsum(width) - width
    out = np.empty(int(width.sum()), dtype=np.int64)
    out[start[~big]] = v[~big] + r
    at, vb = start[big], v[big]
    out[at] = np.where(vb > 0, base, base + 1)
    mag = np.abs(vb) - r - 1
    for j in range(digits):
        out[at + 1 + j] = mag % base
        mag //= base
    return out, lengths


def unescape_symbols(symbols: np.ndarray, counts: np.ndarray, r: int, digits: int):
    """The inverse of ``escape_symbols`` on ragged rows: (values flat, values per row, rows whose escapes
    are malformed: cut off by the row's end, or followed by an escape where a digit belongs).

    Work beyond one pass over the symbols is proportional to the escapes, which are rare.
    """
    n = len(counts)
    base = 2 * r + 1
    values = np.subtract(symbols, r, dtype=np.int64)
    bad = np.zeros(n, dtype=bool)
    esc = np.flatnonzero(symbols >= base)
    if not esc.size:
        return values, np.asarray(counts, dtype=np.int64), bad
    ends = np.cumsum(counts)
    row = np.searchsorted(ends, esc, side="right")
    short = esc + digits >= ends[row]
    bad[row[short]] = True
    esc, row = esc[~short], row[~short]
    mag = np.zeros(esc.size, dtype=np.int64)
    for j in range(digits, 0, -1):  # most significant digit first
        digit = symbols[esc + j].astype(np.int64)
        bad[row[digit >= base]] = True
        mag = mag * base + np.where(digit >= base, 0, digit)
    values[esc] = np.where(symbols[esc] == base, 1, -1) * (r + 1 + mag)
    drop = np.unique((esc[:, None] + np.arange(1, digits + 1)).reshape(-1))
    keep = np.ones(symbols.size, dtype=bool)
    keep[drop] = False
    nvals = np.asarray(counts, dtype=np.int64) - np.bincount(np.searchsorted(ends, drop, side="right"), minlength=n)
    return values[keep], nvals, bad


@dataclass(frozen=True, eq=False)
class BinsCode(_Encodes):
    """Action Bins: one id per scalar, timestep-major, decoded to bin centers."""

    bins: int
    tail_end: int | None = None

    @property
    def vocab_size(self) -> int:
        return self.bins

    def clipped(self, x: np.ndarray) -> int:
        return _outside_unit(x)

    def encode_flat(self, x: np.ndarray):
        out = _outside_unit(x)
        ids = UniformBins(self.bins).forward(np.clip(x, -1.0, 1.0).reshape(-1) if out else x.reshape(-1))
        ids = ids.astype(np.int32)
        n = x.shape[0]
        return _tail(ids, self.tail_end), np.full(n, ids.size // max(n, 1), dtype=np.int64), out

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
        return _outside_unit(x)

    def encode_flat(self, x: np.ndarray):
        out = _outside_unit(x)
        ints = Integers(self.b).forward(np.clip(x, -1.0, 1.0).reshape(-1) if out else x.reshape(-1))
        n = x.shape[0]
        return (*self.text.encode_flat(ints, np.full(n, ints.size // max(n, 1), dtype=np.int64)), out)

    def decode(self, flat, lengths, h: int, d: int):
        k = h * d
        n = len(lengths)
        x = np.zeros((n, k))
        valid = np.zeros(n, dtype=bool)
        reasons: list[str | None] = [None] * n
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
        parsed = self.text.decode_flat(flat, lengths)
        ok = np.array([not isinstance(p, str) for p in parsed], dtype=bool)
        fast_seqs = [p if isinstance(p, np.ndarray) else np.zeros(0, dtype=np.int64) for p in parsed]
        f_flat, f_len = ragged.concat(fast_seqs)
        x, valid, reasons = self.fast.decode(f_flat, f_len, h, d)
        for i, p in enumerate(parsed):
            if isinstance(p, str):
                reasons[i] = p
        return x, valid & ok, reasons
