"""BPE over integer codes, on HF ``tokenizers``.

Two flavours share one interface (``encode(codes) -> list of ids``,
``decode(ids, K) -> (codes, valid, reasons)``):

``ByteLevelBPE``
    The reference FAST processor's tokenizer, bit for bit: codes become
    characters with ``chr``, a GPT-2 regex splits them into words, every word
    is UTF-8 encoded and merged byte-level. Encoding here reproduces its ids
    exactly, with the split and the merge in C (``advtok/_native.c``) over the
    whole batch and threaded over rows; without the C library the split runs
    as array code and each distinct word goes through HF tokenizers once.
    Decoding checks what the reference does not: ids out of range, byte
    sequences that are not UTF-8, and the wrong number of values.

``SymbolBPE``
    advtok's own BPE. Every code value is one symbol and merges may cross any
    symbol boundary, so nothing is unreachable, the vocab size is exact and
    every token decodes to whole symbols. Encoding runs the same merge loop in
    C, or else HF tokenizers.

Both decode through ``advtok.backend.tokens_to_values``.
"""

from __future__ import annotations

import json
from functools import lru_cache

import numpy as np
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

from advtok import backend, ragged
from advtok._parallel import CACHED_MERGE_WORK, MERGE_WORK, run_parts as _run_parts
from advtok.errors import AdvtokError

SURROGATES = (0xD800, 0xDFFF)


def _values(bpe, table: np.ndarray, offset, scale) -> np.ndarray:
    """Every token's values as float64 ``(value + offset) / scale``, computed once per BPE and dequantization:
    the bits the decode loop would compute per value, and it then only copies."""
    cache = bpe.__dict__.setdefault("_dequantized", {})
    key = (offset, scale)
    if key not in cache:
        out = (table + offset) / scale
        out.flags.writeable = False
        cache[key] = out
    return cache[key]


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2's reversible byte -> printable character table."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return {b: chr(c) for b, c in zip(bs, cs)}


BYTE_TO_CHAR = _bytes_to_unicode()
CHAR_TO_BYTE = {c: b for b, c in BYTE_TO_CHAR.items()}
_BYTE_LEVEL = str.maketrans({chr(b): c for b, c in BYTE_TO_CHAR.items()})

# Character classes of the GPT-2 split: letter, number, other, whitespace, and the plain space.
_L, _N, _O, _W, _P = 0, 1, 2, 3, 4
_APOSTROPHE = ord("'")


def _codes_to_str(codes: np.ndarray) -> str:
    return codes.astype("<u4").tobytes().decode("utf-32-le")


CLASS_BLOCK = 256  # code points probed together: a first encode probes only the blocks its codes reach


@lru_cache(maxsize=None)
def _class_block(block: int) -> np.ndarray:
    """Classes of code points [block*CLASS_BLOCK, (block+1)*CLASS_BLOCK), read off the real pre-tokenizer.

    Probing the tokenizers library itself keeps the table faithful to the
    regex engine that the reference runs; nothing about Unicode is assumed.
    """
    pt = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    cps = [cp for cp in range(block * CLASS_BLOCK, (block + 1) * CLASS_BLOCK)
           if not (SURROGATES[0] <= cp <= SURROGATES[1] or cp > 0x10FFFF)]
    chars = [chr(cp) for cp in cps]
    # c is of p's class iff "p + c" is one word. For a letter, a digit or other, the word at p ends
    # where the class does, whatever follows c, so one call tests every c, each probe behind a
    # separator that ends any word before it: sep + p + c for every p and c, in one string.
    probes = [("a", "\x00"), ("1", "\x00"), ("!", "a")]  # the separator also ends the previous probe's words
    starts = {start for _, (start, _) in pt.pre_tokenize_str("".join(sep + p + c for p, sep in probes for c in chars))}
    m = len(chars)
    joined = [[3 * (g * m + i) + 2 not in starts for i in range(m)] for g in range(len(probes))]
    out = np.full(CLASS_BLOCK, -1, dtype=np.int8)
    for i, (cp, c) in enumerate(zip(cps, chars)):
        hits = [j[i] for j in joined]
        # Whitespace words depend on what follows, so that class keeps its own probe (a few dozen chars).
        hits.append(not any(hits) and len(pt.pre_tokenize_str("\t" + c)) == 1)
        if sum(hits) != 1:
            raise RuntimeError(f"code point {cp:#x} has no single GPT-2 class: {hits}")
        out[cp - block * CLASS_BLOCK] = _P if cp == 0x20 else hits.index(True)
    return out


@lru_cache(maxsize=16)
def _class_table(blocks: int) -> np.ndarray:
    return np.concatenate([_class_block(b) for b in range(blocks)])


def _classes(codes: np.ndarray) -> np.ndarray:
    return _class_table(int(codes.max(initial=0)) // CLASS_BLOCK + 1)[codes]


def gpt2_word_starts(codes: np.ndarray) -> np.ndarray:
    """Boolean (N, K): True where the GPT-2 split starts a word, each row split on its own.

    Mirrors ``'s|'t|'re|'ve|'m|'ll|'d| ?\\p{L}+| ?\\p{N}+| ?[^\\s\\p{L}\\p{N}]+|\\s+(?!\\S)|\\s+``:
    runs of one class form words; a whitespace run followed by a non-space
    leaves its last character alone, and that character joins the next word
    when it is a plain space; a contraction is its own word.
    """
    n, k = codes.shape
    cls = _classes(codes)
    ws = cls >= _W
    group = np.where(ws, _W, cls)
    start = np.ones((n, k), dtype=bool)
    start[:, 1:] = group[:, 1:] != group[:, :-1]
    # The last whitespace before a non-whitespace character stands alone ...
    edge = ws[:, :-1] & ~ws[:, 1:]
    start[:, :-1] |= edge
    # ... and a plain space there prefixes the next word.
    start[:, 1:] &= ~(edge & (cls[:, :-1] == _P))
    # Contractions, where an apostrophe starts a match.
    r, c = np.nonzero((codes == _APOSTROPHE) & start)
    for row, col in zip(r.tolist(), c.tolist()):
        nxt = codes[row, col + 1 : col + 3].tolist()
        length = 0
        if nxt[:1] and chr(nxt[0]) in "stmd":
            length = 2
        elif len(nxt) == 2 and chr(nxt[0]) + chr(nxt[1]) in ("re", "ve", "ll"):
            length = 3
        if length:
            start[row, col + 1 : col + length] = False
            if col + length < k:
                start[row, col + length] = True
    return start


@lru_cache(maxsize=8)
def _utf8_tables(bits: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First byte, last byte and byte count of the UTF-8 form of the code points below 2**bits."""
    cp = np.arange(1 << bits, dtype=np.int64)
    first = np.select([cp < 0x80, cp < 0x800, cp < 0x10000], [cp, 0xC0 | (cp >> 6), 0xE0 | (cp >> 12)],
                      0xF0 | (cp >> 18)).astype(np.uint8)
    last = np.where(cp < 0x80, cp, 0x80 | (cp & 0x3F)).astype(np.uint8)
    width = np.select([cp < 0x80, cp < 0x800, cp < 0x10000], [1, 2, 3], 4).astype(np.int64)
    return first, last, width


def _hash_words(codes_flat: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Two independent 64-bit polynomial hashes of each word ``codes_flat[s:e]``, as (M, 2)."""
    lengths = ends - starts
    local = np.arange(codes_flat.size, dtype=np.int64) - np.repeat(starts, lengths)
    vals = codes_flat.astype(np.uint64) + np.uint64(1)
    out = []
    with np.errstate(over="ignore"):
        for base in (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F):
            powers = np.cumprod(np.full(int(lengths.max()), np.uint64(base), dtype=np.uint64), dtype=np.uint64)
            h = np.add.reduceat(vals * powers[local], starts)
            out.append(h ^ lengths.astype(np.uint64))
    return np.stack(out, axis=1)


def _train(tok: Tokenizer, rows, vocab_size: int, alphabet: list[str], **options) -> Tokenizer:
    """``tok`` trained on the strings ``rows`` as the reference trainer trains: min_frequency 2, no special
    tokens, every character of ``alphabet`` in the vocabulary."""
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
                                  initial_alphabet=alphabet, **options)
    tok.train_from_iterator(rows, trainer=trainer)
    return tok


DENSE_PAIRS = 1 << 22  # vocabularies up to 2048 ids use a dense pair table (16 MB)


class Merger:
    """The merge table of a BPE model, laid out for the C merge (``advtok/_native.c``).

    A merge's rank is its position in the file. Per rank: the pair it merges
    (``left``, ``right``) and the token it makes (``new``). A dense array (small
    vocabularies) or a hash table maps each pair to its rank, and ``self_rank``
    gives each symbol's ``(x, x)`` merge.
    """

    def __init__(self, left: np.ndarray, right: np.ndarray, new: np.ndarray, n_ids: int):
        self.n = np.int64(max(n_ids, 1))
        self.left = left.astype(np.int32)
        self.right = right.astype(np.int32)
        self.new = new.astype(np.int32)
        keys = left.astype(np.int64) * self.n + right.astype(np.int64)
        ranks = np.arange(len(keys), dtype=np.int32)
        if self.n * self.n <= DENSE_PAIRS:  # small vocabularies: a plain pair -> rank array, no hashing
            dense = np.full(int(self.n * self.n), -1, dtype=np.int32)
            dense[keys] = ranks  # a pair listed twice keeps its last rank, as HF's merge map does
            self.table = (np.zeros(0, dtype=np.int64), dense)
        else:
            self.table = backend.build_table(keys, ranks)
        self.self_rank = np.full(int(self.n), -1, dtype=np.int32)  # rank of (x, x) per symbol x
        same = np.flatnonzero(self.left == self.right)
        self.self_rank[self.left[same]] = same

    @property
    def args(self) -> tuple:
        return (*self.table, self.left, self.right, self.new, self.self_rank, self.n)

    @classmethod
    def from_tokenizer(cls, model: dict) -> "Merger":
        vocab = model["vocab"]
        left, right, new = [], [], []
        for m in model.get("merges", []):
            a, b = m if isinstance(m, (list, tuple)) else m.split(" ", 1)
            left.append(vocab[a])
            right.append(vocab[b])
            new.append(vocab[a + b])
        n_ids = max(vocab.values(), default=0) + 1
        return cls(np.array(left, dtype=np.int64), np.array(right, dtype=np.int64), np.array(new, dtype=np.int64), n_ids)


class ByteLevelBPE:
    """The reference FAST byte-level BPE, loaded from its ``tokenizer.json``."""

    def __init__(self, tokenizer: Tokenizer):
        self.tokenizer = tokenizer
        cfg = json.loads(tokenizer.to_str())
        self._merger = None
        self._tables: dict[int, tuple] = {}
        self._caches: list = []  # the C encoder's word caches (backend.WordCache), each in one call at a time
        pre = cfg.get("pre_tokenizer") or {}
        self._fast = (
            cfg.get("normalizer") is None
            and not cfg.get("added_tokens")
            and pre.get("type") == "ByteLevel"
            and not pre.get("add_prefix_space", False)
            and pre.get("use_regex", True)
            and (cfg.get("model") or {}).get("type") == "BPE"
        )
        vocab = (cfg.get("model") or {}).get("vocab") or {}
        self._byte_ids = np.array([vocab.get(BYTE_TO_CHAR[b], -1) for b in range(256)], dtype=np.int64)
        if self._fast and backend.NATIVE:
            self._merger = Merger.from_tokenizer(cfg["model"])
        self._token_bytes = self._decode_table(tokenizer)
        self.vocab_size = len(self._token_bytes)
        self._inner = np.zeros((256, 256), dtype=bool)  # byte pairs that occur inside some token
        for tok in self._token_bytes:
            if len(tok) > 1:
                b = np.frombuffer(tok, dtype=np.uint8)
                self._inner[b[:-1], b[1:]] = True
        self._bytes_len = np.array([len(b) for b in self._token_bytes], dtype=np.int64)
        self._bytes_off = np.cumsum(self._bytes_len) - self._bytes_len
        self._bytes_flat = np.frombuffer(b"".join(self._token_bytes), dtype=np.uint8)
        # Code points of every token whose bytes are whole UTF-8 characters (most tokens).
        cps = []
        for b in self._token_bytes:
            try:
                cps.append([ord(c) for c in b.decode("utf-8")] if b else None)
            except UnicodeDecodeError:
                cps.append(None)
        self._whole = np.array([c is not None for c in cps], dtype=np.bool_)
        self._cp_len = np.array([len(c) if c else 0 for c in cps], dtype=np.int64)
        self._cp_off = np.cumsum(self._cp_len) - self._cp_len
        self._cp_flat = np.array([v for c in cps if c for v in c], dtype=np.int64)

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_caches"] = []  # C memory: each process fills its own
        return state

    @staticmethod
    def _decode_table(tokenizer: Tokenizer) -> list[bytes]:
        """Bytes of every id, as the ByteLevel decoder produces them."""
        vocab = tokenizer.get_vocab(with_added_tokens=True)
        table: list[bytes] = [b""] * (max(vocab.values(), default=-1) + 1)
        for tok, i in vocab.items():
            if all(c in CHAR_TO_BYTE for c in tok):
                table[i] = bytes(CHAR_TO_BYTE[c] for c in tok)
            else:  # the decoder falls back to the token's own UTF-8 bytes
                table[i] = tok.encode("utf-8")
        return table

    # -- training -------------------------------------------------------------------------
    @classmethod
    def train(cls, codes: np.ndarray, vocab_size: int, alphabet_size: int) -> "ByteLevelBPE":
        """Train exactly as the reference trainer does on (N, K) non-negative codes."""
        tok = Tokenizer(models.BPE())
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        tok.post_processor = processors.ByteLevel(trim_offsets=False)
        alphabet = [chr(i) for i in range(alphabet_size)]
        return cls(_train(tok, (_codes_to_str(row) for row in codes), vocab_size, alphabet, max_token_length=10000))

    # -- encoding -------------------------------------------------------------------------
    def encode(self, codes: np.ndarray) -> list[np.ndarray]:
        """(N, K) non-negative integer codes -> the reference's ids for each row."""
        flat, lengths, _ = self.encode_flat(codes)
        return ragged.split(flat, lengths)

    def encode_flat(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like ``encode``, as one flat int32 array, per-row lengths, and per-row completeness.

        A row is incomplete when the vocabulary lacks the byte symbols of one of
        its values: the reference BPE then drops that value without a word (and
        may merge across the gap). Its ids are not the reference's; callers
        refuse such rows.
        """
        codes = np.asarray(codes)
        if codes.dtype not in (np.int32, np.int64):
            codes = codes.astype(np.int64)
        n, k = codes.shape
        if n == 0:
            return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
        top = int(codes.max())
        bad = ((codes >= SURROGATES[0]) & (codes <= SURROGATES[1]) | (codes > 0x10FFFF)) if top >= SURROGATES[0] else None
        if bad is not None and bad.any():
            row = int(np.argwhere(bad)[0, 0])
            raise AdvtokError(
                f"chunk {row} quantizes to code {int(codes[bad][0])}, which has no character (UTF-16 "
                "surrogate or beyond U+10FFFF); the input is far outside the range the tokenizer was "
                "fitted on. Normalize the actions the way they were normalized for fitting."
            )
        if not self._fast:
            return self._encode_slow(codes)
        if self._merger is not None:
            fused = self._encode_fused(codes, top)
            if fused is not None:
                return fused
        starts2d = gpt2_word_starts(codes)
        first_b, last_b, _ = _utf8_tables(max(int(codes.max()), 255).bit_length())
        # No token holds the byte pair across a "safe" boundary, so no merge can cross it and the
        # pieces on both sides merge independently: shorter pieces, which repeat more often.
        starts2d[:, 1:] |= ~self._inner[last_b[codes[:, :-1]], first_b[codes[:, 1:]]]
        flat = codes.reshape(-1)
        starts = np.flatnonzero(starts2d.reshape(-1))
        ends = np.append(starts[1:], flat.size)
        row = starts // k
        keys = _hash_words(flat, starts, ends)
        _, first, inverse = np.unique(keys[:, 0], return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
        if not np.array_equal(keys[first[inverse], 1], keys[:, 1]):  # pragma: no cover - 2**-64 odds
            return self._encode_slow(codes)
        tok_flat, tok_off, tok_len, word_ok = self._merge_words(flat, starts[first], ends[first])
        ids, lens = ragged.gather(tok_flat, tok_off, tok_len, inverse)
        per_row = np.bincount(row, weights=lens, minlength=n).astype(np.int64)
        complete = np.bincount(row, weights=~word_ok[inverse], minlength=n) == 0
        return ids.astype(np.int32), per_row, complete

    def _encode_fused(self, codes, top: int):
        """Split and merge in compiled code. Each part takes a word cache no other thread holds (list pop and
        append are atomic), so the words met in earlier calls are copied, not merged again."""
        tables = self._fused_tables(max(top, 255).bit_length())

        def part(a: int, b: int):
            try:
                cache = self._caches.pop()
            except IndexError:  # every cache is in use (or none made yet)
                cache = backend.WordCache()
            try:
                return backend.encode_byte_rows(codes[a:b], *tables, cache=cache)
            finally:
                self._caches.append(cache)

        results = _run_parts(part, len(codes), codes.size * CACHED_MERGE_WORK)
        if not all(r[3] for r in results):
            return None
        if len(results) == 1:
            return results[0][:3]
        return tuple(np.concatenate([r[i] for r in results]) for i in range(3))

    def _fused_tables(self, bits: int) -> tuple:
        """Lookup tables of the compiled encoder for code points below 2**bits (immutable, kept per size)."""
        if bits not in self._tables:
            classes = _class_table(((1 << bits) - 1) // CLASS_BLOCK + 1)
            self._tables[bits] = (classes, *_utf8_tables(bits), self._inner, self._byte_ids, *self._merger.args)
        return self._tables[bits]

    def _encode_slow(self, codes):
        flat, lengths = ragged.concat([self.tokenizer.encode(_codes_to_str(r)).ids for r in codes])
        back, valid, _ = self.decode(flat, lengths, codes.shape[1])
        return flat.astype(np.int32), lengths, valid & (back == codes).all(axis=1)

    def _merge_words(self, flat, starts, ends):
        """BPE ids of each word ``flat[s:e]`` through HF tokenizers, as ragged (flat, offsets, lengths, ok).

        The path without the C merge. ``ok`` is False for words holding
        a byte the vocabulary has no symbol for.
        """
        model = self.tokenizer.model
        lengths = ends - starts
        pos = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths - starts, lengths)
        text = _codes_to_str(flat[pos])
        bounds = np.concatenate([[0], np.cumsum(lengths)]).tolist()
        pieces, word_ok = [], []
        for s, e in zip(bounds[:-1], bounds[1:]):
            raw = text[s:e].encode("utf-8")
            word_ok.append(bool((self._byte_ids[np.frombuffer(raw, dtype=np.uint8)] >= 0).all()))
            pieces.append([t.id for t in model.tokenize(raw.decode("latin-1").translate(_BYTE_LEVEL))])
        tok_len = np.array([len(p) for p in pieces], dtype=np.int64)
        tok_flat = np.fromiter((i for p in pieces for i in p), dtype=np.int64, count=int(tok_len.sum()))
        return tok_flat, np.cumsum(tok_len) - tok_len, tok_len, np.array(word_ok, dtype=bool)

    # -- decoding -------------------------------------------------------------------------
    def decode(self, flat: np.ndarray, lengths: np.ndarray, k: int, dequant: tuple[int, float] | None = None):
        """Ragged ids -> (codes (N, K), valid (N,), reasons); invalid rows hold zeros.

        With ``dequant=(offset, scale)`` the codes come back as float64
        ``(code + offset) / scale``, written in the same pass. A row is valid
        when its ids are in range, its bytes are well-formed UTF-8 on their own,
        and it yields exactly K values.
        """
        offset, scale = dequant if dequant is not None else (0, 1.0)
        got = self._decode_whole(flat, lengths, k, offset, scale)
        if got is None:
            codes, valid, reasons = self._decode_bytes(flat, lengths, k)
            if dequant is None:
                return codes, valid, reasons
            return np.where(valid[:, None], (codes + offset) / scale, 0.0), valid, reasons
        out, valid, reasons = got
        return (out if dequant is not None else out.astype(np.int64)), valid, reasons

    def _decode_whole(self, flat, lengths, k, offset, scale):
        """Rows of whole-character tokens, straight to their code points; None when some token is not."""
        out, state = backend.tokens_to_values(flat, lengths, k, _values(self, self._cp_flat, offset, scale),
                                              self._cp_off, self._cp_len, self._whole)
        if (state == 3).any():
            return None
        valid = state == 0
        return out, valid, self._reasons(valid, np.asarray(flat), lengths, k)

    def _decode_bytes(self, flat, lengths, k):
        """Every row through its bytes: one gather and one UTF-8 decode for the whole batch. A row is valid
        when its ids are in range and its own bytes are k whole characters: they start and end on character
        boundaries and hold no malformed UTF-8 (which decodes to one escape character per byte)."""
        n = len(lengths)
        in_range = (flat >= 0) & (flat < self.vocab_size)
        valid = np.bincount(np.repeat(np.arange(n), lengths)[~in_range], minlength=n) == 0
        codes = np.zeros((n, k), dtype=np.int64)
        safe = np.where(in_range, flat, 0)
        data = backend.gather_bytes(safe, self._bytes_flat, self._bytes_off, self._bytes_len)
        text = data.decode("utf-8", errors="surrogateescape")
        cps = np.frombuffer(text.encode("utf-32-le", errors="surrogatepass"), dtype="<u4").astype(np.int64)
        escape = (cps >= 0xDC80) & (cps <= 0xDCFF)
        width = 1 + (cps >= 0x80) + (cps >= 0x800) + (cps >= 0x10000) - 2 * escape  # each character's bytes
        char_at = np.concatenate([[0], np.cumsum(width)])  # byte offset where each char starts
        token_end = np.concatenate([[0], np.cumsum(self._bytes_len[safe])])
        row_start = token_end[np.concatenate([[0], np.cumsum(lengths)])]
        first = np.searchsorted(char_at, row_start)  # first char of each row, if aligned
        aligned = char_at[np.minimum(first, len(char_at) - 1)] == row_start
        count = np.diff(first)
        escaped = np.concatenate([[0], np.cumsum(escape)])
        clean = escaped[first[1:]] == escaped[first[:-1]]
        valid &= aligned[:-1] & aligned[1:] & clean & (count == k)
        rows = np.flatnonzero(valid)
        if rows.size:
            idx = first[rows][:, None] + np.arange(k)
            codes[rows] = cps[idx]
        return codes, valid, self._reasons(valid, flat, lengths, k)

    def _reasons(self, valid, flat, lengths, k: int) -> list[str | None]:
        """Why each row that is not valid is not (None for the valid rows)."""
        reasons: list[str | None] = [None] * len(lengths)
        for i, seq in ragged.rows_where(~valid, flat, lengths):
            reasons[i] = self._why_invalid(seq, k)
        return reasons

    def _why_invalid(self, ids: np.ndarray, k: int) -> str:
        pieces = []
        for t in ids.tolist():
            if t < 0 or t >= self.vocab_size:
                return f"id {t} is outside the vocabulary 0..{self.vocab_size - 1}"
            pieces.append(self._token_bytes[t])
        try:
            text = b"".join(pieces).decode("utf-8")
        except UnicodeDecodeError as exc:
            return f"the tokens' bytes are not valid UTF-8 at byte {exc.start} (a multi-byte value was cut)"
        return f"decodes to {len(text)} values, expected {k}"

    def to_str(self) -> str:
        return self.tokenizer.to_str()


class SymbolBPE:
    """advtok's BPE: one symbol per code value, merges across any boundary.

    Symbols are characters ``BASE + v`` for v in [0, alphabet), all in the
    Basic Multilingual Plane's CJK block, far from surrogates.
    """

    BASE = 0x4E00
    MAX_ALPHABET = 0xD800 - 0x4E00

    def __init__(self, tokenizer: Tokenizer, alphabet_size: int):
        self.tokenizer = tokenizer
        self.alphabet_size = int(alphabet_size)
        self.vocab_size = int(tokenizer.get_vocab_size(with_added_tokens=True))
        vocab = tokenizer.get_vocab(with_added_tokens=True)
        pieces = [""] * self.vocab_size  # each id's token; its code values are its characters - BASE
        for tok, i in vocab.items():
            pieces[i] = tok
        self._len = np.fromiter(map(len, pieces), dtype=np.int64, count=len(pieces))
        self._off = np.cumsum(self._len) - self._len
        self._flat = np.frombuffer("".join(pieces).encode("utf-32-le"), dtype=np.uint32).astype(np.int64) - self.BASE
        self._whole = np.ones(self.vocab_size, dtype=np.bool_)  # every token is whole symbols
        self._symbol_ids = np.array([vocab.get(chr(self.BASE + i), -1) for i in range(self.alphabet_size)],
                                    dtype=np.int32)
        model = json.loads(tokenizer.to_str())["model"]
        self._merger = Merger.from_tokenizer(model) if backend.NATIVE else None

    @classmethod
    def train(cls, codes, vocab_size: int, alphabet_size: int) -> "SymbolBPE":
        """Train on rows of symbols: an (N, K) array, or ragged ``(flat, lengths)`` (rows with escapes)."""
        if isinstance(codes, tuple):
            rows = ragged.split(np.asarray(codes[0], dtype=np.int64), codes[1])
        else:
            rows = np.asarray(codes, dtype=np.int64)
        if alphabet_size > cls.MAX_ALPHABET:
            raise AdvtokError(f"the code range needs {alphabet_size} symbols, more than the {cls.MAX_ALPHABET} "
                              "advtok's BPE supports; lower the scale")
        if vocab_size < alphabet_size:
            raise AdvtokError(
                f"vocab_size {vocab_size} is smaller than the code alphabet ({alphabet_size} symbols for this "
                f"scale and horizon); use vocab_size >= {alphabet_size} or a smaller scale"
            )
        alphabet = [chr(cls.BASE + i) for i in range(alphabet_size)]
        tok = _train(Tokenizer(models.BPE()), (cls._row_str(r) for r in rows), vocab_size, alphabet,
                     limit_alphabet=alphabet_size, max_token_length=None)
        # Symbols the data never showed are still part of the alphabet: make sure each has an id.
        vocab = tok.get_vocab()
        if any(c not in vocab for c in alphabet):
            raise AdvtokError("internal: BPE training dropped alphabet symbols")  # pragma: no cover
        return cls(tok, alphabet_size)

    @classmethod
    def _row_str(cls, row: np.ndarray) -> str:
        return _codes_to_str(row + cls.BASE)

    def encode(self, codes: np.ndarray) -> list[np.ndarray]:
        return ragged.split(*self.encode_flat(codes))

    def encode_flat(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, K) codes in [0, alphabet) -> (flat int32 ids, per-row lengths)."""
        codes = np.asarray(codes)
        if codes.size and (codes.min() < 0 or codes.max() >= self.alphabet_size):
            raise AdvtokError("internal: code outside the alphabet")  # callers clip and count first
        if self._merger is not None:
            results = _run_parts(lambda a, b: backend.encode_symbol_rows(codes[a:b], self._symbol_ids, *self._merger.args),
                                 len(codes), codes.size * MERGE_WORK)
            if all(r[2] for r in results):
                if len(results) == 1:
                    return results[0][:2]
                return np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results])
        strs = [self._row_str(r) for r in np.asarray(codes, dtype=np.int64)]
        flat, lengths = ragged.concat([e.ids for e in self.tokenizer.encode_batch(strs)])
        return flat.astype(np.int32), lengths

    def encode_ragged(self, flat: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows of different lengths (symbols in [0, alphabet)) -> (flat int32 ids, lengths): rows of one
        length at a time through ``encode_flat``, put back in row order."""
        lengths = np.asarray(lengths, dtype=np.int64)
        flat = np.asarray(flat)
        ids = [np.zeros(0, np.int32)] * len(lengths)
        out_len = np.zeros(len(lengths), dtype=np.int64)
        for width in np.unique(lengths).tolist():
            rows = np.flatnonzero(lengths == width)
            f, l = self.encode_flat(ragged.fixed(flat, lengths, rows, width))
            out_len[rows] = l
            for row, piece in zip(rows.tolist(), ragged.split(f, l)):
                ids[row] = piece
        return (np.concatenate(ids).astype(np.int32, copy=False) if ids else np.zeros(0, np.int32)), out_len

    def symbols(self, flat: np.ndarray, lengths: np.ndarray):
        """Ragged ids -> (the symbols they spell, flat; symbols per row; rows holding an id outside the
        vocabulary, whose symbols are meaningless)."""
        n = len(lengths)
        row_of = np.repeat(np.arange(n), lengths)
        bad = (flat < 0) | (flat >= self.vocab_size)
        vals, vlen = ragged.gather(self._flat, self._off, self._len, np.where(bad, 0, flat))
        count = np.bincount(row_of, weights=vlen, minlength=n).astype(np.int64)
        return vals, count, np.bincount(row_of[bad], minlength=n) > 0

    def why_bad_id(self, flat: np.ndarray, lengths: np.ndarray, i: int) -> str:
        """The reason row ``i`` (which holds an id outside the vocabulary) is invalid."""
        start = int(np.sum(lengths[:i]))
        seq = flat[start : start + int(lengths[i])]
        out = seq[(seq < 0) | (seq >= self.vocab_size)]
        return f"id {int(out[0])} is outside the vocabulary 0..{self.vocab_size - 1}"

    def decode(self, flat: np.ndarray, lengths: np.ndarray, k: int, dequant: tuple[int, float] | None = None):
        """Ragged ids -> (codes (N, K), valid (N,), reasons); every token is whole symbols.

        ``dequant=(offset, scale)`` gives float64 ``(code + offset) / scale`` instead (zeros where invalid).
        """
        offset, scale = dequant if dequant is not None else (0, 1.0)
        out, state = backend.tokens_to_values(flat, lengths, k, _values(self, self._flat, offset, scale), self._off,
                                              self._len, self._whole)
        valid = state == 0
        reasons: list[str | None] = [None] * len(lengths)
        for i, seq in ragged.rows_where(~valid, flat, lengths):
            # The loop stops at the token that overflows K (state 2), so an out-of-range id after it is
            # still in the row: name it rather than count values through it.
            outside = ((seq < 0) | (seq >= self.vocab_size)).any()
            reasons[i] = (self.why_bad_id(flat, lengths, i) if state[i] == 1 or outside else
                          f"decodes to {int(self._len[seq].sum())} values, expected {k}")
        return (out if dequant is not None else out.astype(np.int64)), valid, reasons

    def to_str(self) -> str:
        return self.tokenizer.to_str()
