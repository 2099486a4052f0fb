"""A FAST action processor for transformers' ``AutoProcessor``, shipped into pi-fast exports.

``advtok export --format pi-fast`` copies this file into the exported folder and
names it in ``processor_config.json``'s ``auto_map``, so that

    AutoProcessor.from_pretrained(folder, trust_remote_code=True)

returns a ``UniversalActionProcessor`` with the interface of the reference FAST
processor (``__call__``, ``decode``, ``fit``, ``save_pretrained``, and the
``bpe_tokenizer``/``min_token``/``scale`` attributes that lerobot and openpi
read). It encodes exactly as the reference does: an orthonormal DCT-II along
time (scipy, in the input's float type), ``round(coef * scale)``, the
frequency-major flatten, ``chr(max(v - min_token, 0))`` per value, then the
byte-level BPE.

It differs from the reference where the reference is wrong, as advtok does:
input it cannot encode faithfully raises instead of giving silently short ids;
``decode`` takes H and D from its arguments or its config, never from the last
call, and an invalid code raises (or, with ``on_error="mask"``, comes back as a
NaN row with a validity mask) instead of a printed line and a zero chunk.

The file stands alone: it needs numpy, scipy, tokenizers and transformers
(4.x or 5.x), not advtok.
"""

from __future__ import annotations

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import PreTrainedTokenizerFast
from transformers.processing_utils import ProcessorMixin

_SURROGATES = (0xD800, 0xDFFF)


def _byte_decoder() -> dict:
    """GPT-2's printable stand-in character of each byte, inverted: char -> byte."""
    printable = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    chars, extra = [], 0
    for b in range(256):
        if b in printable:
            chars.append(b)
        else:
            chars.append(256 + extra)
            extra += 1
    return {chr(c): b for b, c in zip(range(256), chars)}


class UniversalActionProcessor(ProcessorMixin):
    """Action chunks (N, H, D) in [-1, 1] <-> FAST token ids.

    Every parameter is positional-or-keyword: transformers 5.x rebuilds a
    processor from ``processor_config.json`` with the positional parameters
    of ``__init__`` only, and would drop keyword-only ones.
    """

    # transformers 4.x reads these; 5.x reads the ``__init__`` signature (and the bpe_tokenizer/ subfolder).
    attributes = ["bpe_tokenizer"]
    bpe_tokenizer_class = "AutoTokenizer"

    def __init__(self, bpe_tokenizer, scale: float = 10.0, vocab_size: int = 1024, min_token: int = 0,
                 action_dim: int | None = None, time_horizon: int | None = None):
        self.scale = float(scale)
        self.vocab_size = int(vocab_size)
        self.min_token = int(min_token)
        self.action_dim = None if action_dim is None else int(action_dim)
        self.time_horizon = None if time_horizon is None else int(time_horizon)
        self._bytes = None
        super().__init__(bpe_tokenizer)

    # -- encode ---------------------------------------------------------------------------
    def _chunks(self, action_chunk) -> np.ndarray:
        if hasattr(action_chunk, "detach"):  # a torch tensor
            action_chunk = action_chunk.detach().cpu().numpy()
        x = np.asarray(action_chunk)
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3 or x.dtype.kind not in "fiu":
            raise ValueError(f"action chunks must be a numeric array (N, H, D) or (H, D); got shape {x.shape}, "
                             f"dtype {x.dtype}")
        for name, want, got in (("time_horizon", self.time_horizon, x.shape[1]),
                                ("action_dim", self.action_dim, x.shape[2])):
            if want is not None and got != want:
                raise ValueError(f"this processor was fitted with {name}={want}; got chunks of shape {x.shape}")
        bad = ~np.isfinite(x) if x.dtype.kind == "f" else np.zeros(x.shape, bool)
        if bad.any():
            n, _, d = np.argwhere(bad)[0]
            raise ValueError(f"action chunks must be finite; chunk {n}, dim {d} holds {x[tuple(np.argwhere(bad)[0])]}")
        return x

    def _strings(self, x: np.ndarray) -> list[str]:
        coef = np.around(dct(x, axis=1, norm="ortho") * self.scale)
        codes = np.maximum(coef.reshape(len(x), -1) - self.min_token, 0).astype(int)
        high = (codes >= _SURROGATES[0]) & (codes <= _SURROGATES[1]) | (codes > 0x10FFFF)
        if high.any():
            n = int(np.argwhere(high)[0, 0])
            raise ValueError(f"chunk {n} quantizes to a code with no character (UTF-16 surrogate or beyond "
                             "U+10FFFF): the input is far outside [-1, 1]. Normalize it as the fitting data was")
        return ["".join(map(chr, row)) for row in codes.tolist()]

    def __call__(self, action_chunk, *args, **kwargs) -> list[list[int]]:
        """Chunks (N, H, D) or (H, D), numpy or torch -> a list of N id lists.

        A chunk whose values the vocabulary has no symbols for (the reference
        drops them without a word) raises ``ValueError`` naming it.
        """
        strings = self._strings(self._chunks(action_chunk))
        ids = self.bpe_tokenizer(strings)["input_ids"]
        backend = self.bpe_tokenizer.backend_tokenizer
        for n, (s, row) in enumerate(zip(strings, ids)):
            if backend.decode(row) != s:
                raise ValueError(f"chunk {n} holds DCT codes this vocabulary cannot represent; the input is outside "
                                 "what the processor was fitted on (normalize it as the fitting data was, or refit)")
        return ids

    # -- decode ---------------------------------------------------------------------------
    def _token_bytes(self) -> list:
        if self._bytes is None:
            table = _byte_decoder()
            vocab = self.bpe_tokenizer.backend_tokenizer.get_vocab(with_added_tokens=True)
            out = [None] * (max(vocab.values(), default=-1) + 1)
            for tok, i in vocab.items():
                out[i] = bytes(table[c] for c in tok) if all(c in table for c in tok) else tok.encode("utf-8")
            self._bytes = out
        return self._bytes

    def _codes(self, ids, k: int):
        """One id sequence -> (k integer codes, None) or (None, why it is not a valid code)."""
        table = self._token_bytes()
        pieces = []
        for t in ids:
            t = int(t)
            if not 0 <= t < len(table) or table[t] is None:
                return None, f"id {t} is outside the vocabulary 0..{len(table) - 1}"
            pieces.append(table[t])
        try:
            text = b"".join(pieces).decode("utf-8")
        except UnicodeDecodeError as exc:
            return None, f"the tokens' bytes are not valid UTF-8 at byte {exc.start} (a multi-byte value was cut)"
        if len(text) != k:
            return None, f"decodes to {len(text)} values, expected {k}"
        return np.fromiter(map(ord, text), dtype=np.int64, count=k), None

    def decode(self, tokens, time_horizon: int | None = None, action_dim: int | None = None,
               on_error: str = "raise"):
        """Id sequences -> float64 (N, H, D) chunks in [-1, 1] units.

        H and D come from the arguments, else from the config. An invalid code
        raises ``ValueError`` naming the chunk; ``on_error="mask"`` returns
        ``(chunks, valid)`` with NaN rows instead.
        """
        if on_error not in ("raise", "mask"):
            raise ValueError(f"on_error must be 'raise' or 'mask'; got {on_error!r}")
        h = time_horizon if time_horizon is not None else self.time_horizon
        d = action_dim if action_dim is not None else self.action_dim
        if h is None or d is None:
            raise ValueError("this processor records no time_horizon/action_dim; pass decode(tokens, time_horizon=H, "
                             "action_dim=D)")
        if hasattr(tokens, "tolist"):
            tokens = tokens.tolist()
        if tokens and isinstance(tokens[0], (int, np.integer)):
            tokens = [tokens]
        out = np.full((len(tokens), h, d), np.nan)
        valid = np.zeros(len(tokens), dtype=bool)
        for n, ids in enumerate(tokens):
            codes, why = self._codes(ids, h * d)
            if why is not None:
                if on_error == "raise":
                    raise ValueError(f"chunk {n} is not a valid FAST code: {why}; pass on_error='mask' for NaN rows")
                continue
            out[n] = idct((codes + self.min_token).reshape(h, d) / self.scale, axis=0, norm="ortho")
            valid[n] = True
        return (out, valid) if on_error == "mask" else out

    # -- fit ------------------------------------------------------------------------------
    @classmethod
    def fit(cls, action_data, scale: float = 10.0, vocab_size: int = 1024, time_horizon: int | None = None,
            action_dim: int | None = None) -> "UniversalActionProcessor":
        """Train the byte-level BPE on chunks (N, H, D) in [-1, 1], as the reference trainer does."""
        x = np.asarray(action_data)
        if x.ndim != 3 or not len(x):
            raise ValueError(f"fit needs action chunks of shape (N, H, D) with N >= 1; got shape {x.shape}")
        coef = np.around(dct(x, axis=1, norm="ortho") * scale).reshape(len(x), -1)
        low, high = int(coef.min()), int(coef.max())
        if high - low > vocab_size:
            raise ValueError(f"the DCT codes span {high - low + 1} values, more than vocab_size {vocab_size}; "
                             "normalize the chunks to [-1, 1], lower the scale or raise vocab_size")
        bpe = Tokenizer(models.BPE())
        bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        bpe.decoder = decoders.ByteLevel()
        bpe.post_processor = processors.ByteLevel(trim_offsets=False)
        trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
                                      initial_alphabet=[chr(i) for i in range(high - low + 1)], max_token_length=10000)
        rows = (coef - low).astype(int).tolist()
        bpe.train_from_iterator(("".join(map(chr, r)) for r in rows), trainer=trainer)
        fast = PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False)
        return cls(fast, scale, vocab_size, low, action_dim or x.shape[2], time_horizon or x.shape[1])
