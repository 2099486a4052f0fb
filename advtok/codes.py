"""The four action codes, each between normalized chunks and id sequences, and the registry of them.

A code sees chunks already normalized to [-1, 1], shape (N, H, D), and knows
nothing of raw units; ``advtok.tokenizer.Tokenizer`` adds normalization.
Every code has the same calls:

    encode_flat(x)                   -> (flat int32 ids, lengths (N,), values clipped by the code range)
    decode(flat, lengths, H, D)      -> (x (N, H, D) float64, valid (N,), reasons)
    clipped(x)                       -> how many values the code range clipped

and each class says everything else about its scheme (see ``Code``): no module outside
this one branches on scheme names. ``CODES`` maps each scheme name to its class; a new
code is one new class there.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from advtok import backend, ragged
from advtok.bpe import ByteLevelBPE, SymbolBPE
from advtok.errors import (MAX_ID, AdvtokError, NonFiniteError, integer, is_integer, positive_int,
                           positive_number)
from advtok.manifest import BPE_FILE, MANIFEST, read_bpe, string
from advtok.stages import DCT, FrequencyMajor, Integers, Quantize, UniformBins, check_finite, dct_matrix
from advtok.vlm import QWEN_NAME, IntegerText, load_vlm_tokenizer

# Escape reach is kept below 2**30 so that quantized codes 0..2*reach fit the int32 the loops write.
ESCAPE_REACH_CAP = (1 << 30) - 1
MAX_VLA0 = 1_000_000  # VLA-0 uses 1000; the text table holds every integer up to it


def _tail(ids: np.ndarray, tail_end: int | None) -> np.ndarray:
    """Map code id i onto ``tail_end - 1 - i``, the tail of a VLM vocabulary (its own inverse)."""
    return ids if tail_end is None else (tail_end - 1 - ids).astype(ids.dtype)


def _outside_unit(x: np.ndarray) -> int:
    """How many values lie outside [-1, 1], which the bins and VLA-0 codes clip to (two reductions when none do)."""
    if x.size == 0 or (x.min() >= -1.0 and x.max() <= 1.0):
        return 0
    return int(np.count_nonzero((x < -1.0) | (x > 1.0)))


def check_tail_end(tail_end, name: str, n_ids: int) -> int:
    """``tail_end`` maps code id i to ``tail_end - 1 - i``: it must leave all ``n_ids`` ids at 0 or above, in int32."""
    if not (is_integer(tail_end) and n_ids <= tail_end <= MAX_ID + 1):
        raise AdvtokError(f"{name} must be an integer from {n_ids} (the code's {n_ids} ids map to tail_end - 1 - id, "
                          f"which must stay >= 0) to {MAX_ID + 1}; got {tail_end!r:.60}")
    return int(tail_end)


class Code:
    """What a code class says about its scheme; the Tokenizer, the pipeline and the reports ask it.

    Known from the name alone: ``PARAMS`` (fit parameters and defaults), ``SWEEPABLE`` (those a
    sweep varies), ``COMPATS``, ``NORMALIZATION`` (the default for raw data), ``CLIPS`` (a finite
    grid: normalization clips at +-1), ``ROW_WISE`` (a chunk's ids are its steps' ids, each from its
    own values), ``TEXT`` (ids are a VLM's text ids) and ``FILES`` (read beside the manifest).
    ``fit(z, compat, **PARAMS)`` and ``from_manifest(params, folder, compat, horizon, vlm)`` return
    (code, the params its manifest records); ``bound(H, D)`` is the round-trip bound in normalized
    units; ``over`` puts a fitted FAST code under this scheme (None: it cannot).
    """

    scheme: ClassVar[str]
    PARAMS: ClassVar[dict]
    SWEEPABLE: ClassVar[tuple] = ()
    COMPATS: ClassVar[tuple] = ()
    NORMALIZATION: ClassVar[str] = "quantile"
    CLIPS: ClassVar[bool] = False
    ROW_WISE: ClassVar[bool] = False
    TEXT: ClassVar[bool] = False
    FILES: ClassVar[tuple] = ()
    LABEL: ClassVar[str] = "{scheme}"  # a short name from the params: "bins (256)" (``label``)
    fast_code = None  # the fitted FAST code underneath, if any (what exports to the reference layout)
    vlm = None  # the VLM tokenizer whose text ids the code writes, if any

    @classmethod
    def over(cls, fast: "FastCode", params: dict, vlm_tokenizer=None, separator: str = " "):
        return None

    @classmethod
    def label(cls, params: dict) -> str:
        """``LABEL`` filled from a fitted code's params (the scheme alone where one is missing)."""
        try:
            return cls.LABEL.format(**{**params, "scheme": cls.scheme, "compat": f", {params['compat']}"
                                       if params.get("compat") else ""})
        except (KeyError, ValueError):
            return cls.scheme

    @property
    def vlm_ids(self) -> bool:
        """Whether the ids already live in a VLM vocabulary: text ids, or mapped onto its tail."""
        return self.TEXT or getattr(self, "tail_end", None) is not None

    def fixed_length(self, horizon: int, action_dim: int) -> int | None:
        """Every chunk's id count when it does not depend on the values (None: it does)."""
        return None

    def write_files(self, folder: Path) -> dict:
        """Write the code's own files into ``folder``; returns their sha256 by name for the manifest."""
        return {}


@dataclass(frozen=True, eq=False)
class FastCode(Code):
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

    scheme: ClassVar[str] = "fast"
    PARAMS: ClassVar[dict] = {"scale": 10.0, "vocab_size": 1024, "tail_end": None}
    SWEEPABLE: ClassVar[tuple] = ("scale", "vocab_size")
    COMPATS: ClassVar[tuple] = ("pi-fast",)
    FILES: ClassVar[tuple] = (BPE_FILE,)
    LABEL: ClassVar[str] = "{scheme} (scale {scale:g}{compat})"

    @classmethod
    def fit(cls, z, compat, *, scale, vocab_size, tail_end=None):
        scale = positive_number(scale, "scale")
        vocab_size = positive_int(vocab_size, "vocab_size")
        code = _fit_fast(z, scale, vocab_size, compat, tail_end)
        params = dict(scale=scale, vocab_size=vocab_size, min_token=code.min_token,
                      alphabet_size=code.alphabet_size, tail_end=tail_end)
        if code.escape_digits:
            params["escape_digits"] = code.escape_digits
        if tail_end is not None:
            check_tail_end(tail_end, "tail_end", code.vocab_size)
        return code, params

    @classmethod
    def from_manifest(cls, params, folder, compat, horizon, vlm):
        scale = params.get("scale", positive_number)
        min_token = params.get("min_token", integer, -MAX_ID)
        alphabet = params.get("alphabet_size", positive_int, MAX_ID if compat else SymbolBPE.MAX_ALPHABET)
        vocab_size = params.get("vocab_size", positive_int, optional=bool(compat))  # reference folders may lack it
        digits = params.get("escape_digits", integer, 0, 32, optional=True) or 0  # absent: saved before escapes
        if not compat:
            _check_symbol_alphabet(min_token, alphabet, digits, scale, horizon)
        bpe = read_bpe(folder / BPE_FILE, compat, alphabet, f"{folder / MANIFEST}'s params.alphabet_size")
        if not compat and bpe.vocab_size > vocab_size:
            raise AdvtokError(f"params.vocab_size is {vocab_size}, but {BPE_FILE} holds {bpe.vocab_size} tokens")
        tail_end = params.get("tail_end", check_tail_end, bpe.vocab_size, optional=True)
        kept = {k: v for k, v in params.obj.items() if k != "separator"}
        kept.update(scale=scale, min_token=min_token, alphabet_size=alphabet, vocab_size=vocab_size, tail_end=tail_end)
        return cls(bpe, scale, min_token, alphabet, bool(compat), tail_end, digits), kept

    @classmethod
    def over(cls, fast, params, vlm_tokenizer=None, separator=" "):
        return fast, {k: v for k, v in params.items() if k != "separator"}

    fast_code = property(lambda self: self)

    def bound(self, horizon, action_dim):
        # Rounding moves each of the H*D orthonormal coefficients by at most 1/(2 scale): an L2 bound per chunk.
        k = (horizon or 0) * (action_dim or 0)
        return {"kind": "l2_per_chunk", "value": 0.5 * math.sqrt(k) / self.scale if k else None}

    def write_files(self, folder):
        data = self.bpe.to_str().encode("utf-8")
        (folder / BPE_FILE).write_bytes(data)
        return {BPE_FILE: hashlib.sha256(data).hexdigest()}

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
        elif not self.compat:
            flat, lengths = self.bpe.encode_flat(v)
        else:
            # The reference vocabulary may lack the bytes of a value never seen in fitting, and its
            # BPE then drops that value without a word; advtok refuses such rows instead.
            flat, lengths, complete = self.bpe.encode_flat(v)
            lost = ~complete
            if lost.any():
                i = int(np.flatnonzero(lost)[0])
                span = f"{int(v[i].min()) + self.min_token}..{int(v[i].max()) + self.min_token}"
                raise AdvtokError(
                    f"chunk {i} holds DCT codes this tokenizer's vocabulary cannot represent ({int(lost.sum())} chunks "
                    f"in all; its rounded coefficients span {span}). The input is outside what the tokenizer was "
                    "fitted on: normalize it as the fitting data was, or refit on data like it")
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
            sub_len = np.asarray(lengths, dtype=np.int64)[rows]
            sub_coef, sub_valid, sub_reasons = self._parse_escaped(ids[ragged.positions(lengths, rows)], sub_len, k)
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
        if valid.any():
            coef[valid] = ragged.fixed(values, nvals, valid, k) / float(self.scale)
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


def _fit_fast(z: np.ndarray, scale: float, vocab_size: int, compat: str | None, tail_end: int | None) -> FastCode:
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused just below
        coef = Quantize(scale).forward(DCT().forward(z) if compat else DCT().sums(z)).reshape(z.shape[0], -1)
    check_finite(coef.reshape(z.shape), "the chunks' DCT coefficients times the scale",
                 "Finite input this large overflows the transform: normalize the chunks to [-1, 1] or lower the scale.")
    lo, hi = int(coef.min()), int(coef.max())
    if compat:
        # The reference trainer: alphabet = the fitted range, byte-level BPE over chr(v - min).
        if hi - lo > vocab_size:
            raise AdvtokError(f"the DCT codes span {hi - lo + 1} values ({lo}..{hi}), more than vocab_size "
                              f"{vocab_size}; normalize the chunks to [-1, 1], lower the scale or raise vocab_size")
        bpe = ByteLevelBPE.train((coef - lo).astype(np.int64), vocab_size, hi - lo + 1)
        return FastCode(bpe, scale, lo, hi - lo + 1, True, tail_end)
    # advtok: in [-1, 1] no orthonormal DCT coefficient exceeds sqrt(H) (|c| <= ||x||_2 <= sqrt(H) max|x|),
    # so the core alphabet -r..r holds every code of input within the fitted range. Values beyond it
    # (quantile normalization leaves the tails beyond +-1) are written with escapes.
    r = int(math.ceil(math.sqrt(z.shape[1]) * scale))
    # The escapes reach every chunk whose values lie within twice the fitting data's largest |value|
    # (at least 2): any window of those frames, end-of-episode padding included, and frames of the
    # same robot the fit did not see (other episodes, windows left out by stride or max_chunks) up to
    # twice as far out as the farthest it saw. A wider reach costs one digit per escaped value only.
    extreme = max(1.0, float(np.abs(z).max()))
    digits = escape_digits_for(r, int(math.ceil(2.0 * extreme * math.sqrt(z.shape[1]) * scale)))
    code = FastCode(None, scale, -r, 2 * r + 3, False, tail_end, digits)
    values = np.clip(coef, -code.reach, code.reach).astype(np.int64)
    bpe = SymbolBPE.train(escape_symbols(values, r, digits), vocab_size, code.alphabet_size)
    return FastCode(bpe, scale, -r, code.alphabet_size, False, tail_end, digits)


def _check_symbol_alphabet(min_token: int, alphabet: int, digits: int, scale: float, horizon: int | None) -> None:
    """advtok's own FAST alphabet is the core ``-r..r`` (r = -min_token), plus two escape symbols when
    ``escape_digits`` > 0, and its core holds every coefficient of [-1, 1] chunks: r >= ceil(sqrt(H) * scale)."""
    r = -min_token
    if r < 1 or alphabet != 2 * r + 1 + 2 * (digits > 0):
        raise AdvtokError(f"params.alphabet_size {alphabet} does not fit params.min_token {min_token}: advtok's own "
                          f"FAST code has the symbols -r..r{' and two escapes' if digits else ''}, so min_token = -r "
                          f"<= -1 and alphabet_size = {2 * max(r, 1) + 1 + 2 * (digits > 0)}")
    if digits and r + (2 * r + 1) ** digits > ESCAPE_REACH_CAP:
        raise AdvtokError(f"params.escape_digits {digits} reach past the 32-bit codes for min_token {min_token}")
    need = math.sqrt(horizon) * scale if horizon is not None else 0.0
    if need > MAX_ID or r < math.ceil(need):
        raise AdvtokError(f"params.min_token {min_token} is too small for params.scale {scale} over horizon {horizon}: "
                          f"[-1, 1] chunks reach codes of +-{need:.6g}")


@dataclass(frozen=True, eq=False)
class BinsCode(Code):
    """Action Bins: one id per scalar, timestep-major, decoded to bin centers."""

    bins: int
    tail_end: int | None = None

    scheme: ClassVar[str] = "bins"
    PARAMS: ClassVar[dict] = {"bins": 256, "tail_end": None}
    SWEEPABLE: ClassVar[tuple] = ("bins",)
    CLIPS: ClassVar[bool] = True
    ROW_WISE: ClassVar[bool] = True
    LABEL: ClassVar[str] = "{scheme} ({bins})"

    @classmethod
    def fit(cls, z, compat, *, bins, tail_end=None):
        code = cls(positive_int(bins, "bins"), tail_end)
        if tail_end is not None:
            check_tail_end(tail_end, "tail_end", code.vocab_size)
        return code, {"bins": code.bins, "tail_end": tail_end}

    @classmethod
    def from_manifest(cls, params, folder, compat, horizon, vlm):
        bins = params.get("bins", positive_int)
        tail_end = params.get("tail_end", check_tail_end, bins, optional=True)
        return cls(bins, tail_end), {**params.obj, "bins": bins, "tail_end": tail_end}

    def bound(self, horizon, action_dim):
        return {"kind": "max_abs", "value": 1.0 / self.bins}  # half a bin of width 2/bins

    def fixed_length(self, horizon, action_dim):
        return horizon * action_dim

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
        if valid.any():
            x[valid] = UniformBins(self.bins).inverse(ragged.fixed(ids, lengths, valid, k))
        reasons = [None] * n
        for i, seq in ragged.rows_where(~valid, ids, lengths):
            bad = seq[(seq < 0) | (seq >= self.bins)]
            reasons[i] = (f"id {int(_tail(bad[:1], self.tail_end)[0])} is not a bin (bins are 0..{self.bins - 1}"
                          f"{'' if self.tail_end is None else ' before the vocabulary-tail mapping'})"
                          if bad.size else f"has {seq.size} ids, expected {k} (H={h} x D={d})")
        return x.reshape(n, h, d), valid, reasons


@dataclass(frozen=True, eq=False)
class Vla0Code(Code):
    """VLA-0: integers 0..B as text, timestep-major, one separator between values."""

    text: IntegerText

    scheme: ClassVar[str] = "vla0"
    PARAMS: ClassVar[dict] = {"vla0_max": 1000, "vlm_tokenizer": None, "separator": " "}
    SWEEPABLE: ClassVar[tuple] = ("vla0_max",)
    NORMALIZATION: ClassVar[str] = "minmax"  # VLA-0 is defined on min/max
    CLIPS: ClassVar[bool] = True
    TEXT: ClassVar[bool] = True
    LABEL: ClassVar[str] = "{scheme} (B={vla0_max})"

    @classmethod
    def fit(cls, z, compat, *, vla0_max, vlm_tokenizer=None, separator=" "):
        b = positive_int(vla0_max, "vla0_max", MAX_VLA0)
        vlm = load_vlm_tokenizer(vlm_tokenizer if vlm_tokenizer is not None else QWEN_NAME)
        return cls(IntegerText(vlm, separator, b)), {"vla0_max": b, "separator": separator}

    @classmethod
    def from_manifest(cls, params, folder, compat, horizon, vlm):
        b = params.get("vla0_max", positive_int, MAX_VLA0)
        separator = params.get("separator", string, optional=True)
        separator = " " if separator is None else separator
        return cls(IntegerText(vlm, separator, b)), {**params.obj, "vla0_max": b, "separator": separator}

    vlm = property(lambda self: self.text.vlm)

    def bound(self, horizon, action_dim):
        return {"kind": "max_abs", "value": 1.0 / self.b}  # half a step of the grid 0..B over width 2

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
        vals, counts, ok, reasons = self.text.parse_flat(flat, lengths)
        valid = ok & (counts == k)
        for i in np.flatnonzero(ok & ~valid).tolist():
            reasons[i] = f"has {int(counts[i])} integers, expected {k} (H={h} x D={d})"
        if valid.all():
            return Integers(self.b).inverse(vals).reshape(n, h, d), valid, reasons
        x = np.zeros((n, k))
        if valid.any():
            x[valid] = Integers(self.b).inverse(ragged.fixed(vals, counts, valid, k))
        return x.reshape(n, h, d), valid, reasons


@dataclass(frozen=True, eq=False)
class TextualFastCode(Code):
    """Textual FAST: FAST ids written as decimal text, read by the VLM's own tokenizer."""

    fast: FastCode
    text: IntegerText

    scheme: ClassVar[str] = "textual-fast"
    PARAMS: ClassVar[dict] = {"scale": 10.0, "vocab_size": 1024, "vlm_tokenizer": None, "separator": " "}
    SWEEPABLE: ClassVar[tuple] = ("scale", "vocab_size")
    COMPATS: ClassVar[tuple] = FastCode.COMPATS
    TEXT: ClassVar[bool] = True
    FILES: ClassVar[tuple] = FastCode.FILES
    LABEL: ClassVar[str] = FastCode.LABEL

    @classmethod
    def fit(cls, z, compat, *, scale, vocab_size, vlm_tokenizer=None, separator=" "):
        return cls.over(*FastCode.fit(z, compat, scale=scale, vocab_size=vocab_size), vlm_tokenizer, separator)

    @classmethod
    def from_manifest(cls, params, folder, compat, horizon, vlm):
        fast, kept = FastCode.from_manifest(params, folder, compat, horizon, vlm)
        separator = params.get("separator", string, optional=True)
        if fast.tail_end is not None:
            raise AdvtokError("params.tail_end must be null for textual-fast, which writes ids as text")
        return cls.over(fast, kept, vlm, " " if separator is None else separator)

    @classmethod
    def over(cls, fast, params, vlm_tokenizer=None, separator=" "):
        if fast.tail_end is not None:
            raise AdvtokError("textual-fast writes FAST ids as text; a tokenizer with tail_end cannot be used for it")
        vlm = load_vlm_tokenizer(vlm_tokenizer if vlm_tokenizer is not None else QWEN_NAME)
        return cls(fast, IntegerText(vlm, separator, fast.vocab_size - 1)), {**params, "separator": separator}

    fast_code = property(lambda self: self.fast)
    vlm = property(lambda self: self.text.vlm)

    def bound(self, horizon, action_dim):
        return self.fast.bound(horizon, action_dim)

    def write_files(self, folder):
        return self.fast.write_files(folder)

    @property
    def vocab_size(self) -> int:
        return self.text.vlm.vocab_size

    def clipped(self, x: np.ndarray) -> int:
        return self.fast.clipped(x)

    def encode_flat(self, x: np.ndarray):
        flat, lengths, clipped = self.fast.encode_flat(x)
        return (*self.text.encode_flat(flat, lengths), clipped)

    def decode(self, flat, lengths, h: int, d: int):
        vals, counts, ok, text_reasons = self.text.parse_flat(flat, lengths)
        x, valid, reasons = self.fast.decode(vals, counts, h, d)  # a row that is not text has no ids here
        for i in np.flatnonzero(~ok).tolist():
            reasons[i] = text_reasons[i]
        return x, valid & ok, reasons


# The registry: scheme name -> code class, in the order the schemes are listed to users. A new code is one
# class added here (the CLI's --scheme choices are written out in cli/cmd_datasets.py, for a fast --help).
CODES: dict[str, type[Code]] = {c.scheme: c for c in (BinsCode, FastCode, Vla0Code, TextualFastCode)}
SCHEMES = tuple(CODES)


def code_class(scheme) -> type[Code]:
    """The code class of a scheme name, or an AdvtokError listing the known ones."""
    if isinstance(scheme, str) and scheme in CODES:
        return CODES[scheme]
    raise AdvtokError(f"unknown scheme {scheme!r}: expected one of {', '.join(CODES)}")
