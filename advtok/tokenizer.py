"""``Tokenizer``: normalization plus one action code, fitted once and applied many times.

A tokenizer holds only its fitted config. Encoding and decoding change no
state; H and D come from the config (or are passed to ``decode`` for
reference folders that record none).
"""

from __future__ import annotations

import array
import hashlib
import json
import operator
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from advtok import __version__, fs, ragged
from advtok.atomic import new_directory
from advtok.codes import CODES, Code, code_class
from advtok.errors import (MAX_ID, AdvtokError, ArtifactError, ClipWarning, DecodeError, FrozenError, MissingExtraError,
                           ShapeError, chunk_shape, integer, is_integer, positive_int, shown)
from advtok.manifest import DAMAGED, MANIFEST, Fields, read_json, string
from advtok.pifast import CONFIG as PIFAST_CONFIG, read_reference
from advtok.stages import NORMALIZATIONS, Normalizer, check_finite
from advtok.vlm import VLMTokenizer, load_vlm_tokenizer

COMPATS = (None, "pi-fast")
FORMAT = "advtok-tokenizer"
FORMAT_VERSION = 1
_DEFAULT = object()


class Tokenizer:
    """A fitted action tokenizer for one scheme.

    >>> import numpy as np, advtok
    >>> chunks = np.random.default_rng(0).normal(size=(64, 8, 3)).cumsum(axis=1)
    >>> tok = advtok.fit(chunks, scheme="bins", bins=256)
    >>> ids = tok.encode(chunks[:2])
    >>> [len(s) for s in ids]
    [24, 24]
    >>> bool(np.abs(tok.decode(ids) - chunks[:2]).max() < 0.1)
    True
    """

    def __init__(self, code: Code, *, horizon: int | None, action_dim: int | None, normalizer: Normalizer | None,
                 params: dict, compat: str | None = None):
        fields = {"code": code, "horizon": horizon, "action_dim": action_dim, "normalizer": normalizer,
                  "params": _Params(params), "compat": compat}
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    # Frozen: a tokenizer is its fitted config, shared by encode, decode, save and worker processes;
    # a field changed after fitting would make ids that its saved artifact cannot reproduce.
    def __setattr__(self, name, value):
        raise FrozenError(f"a Tokenizer is frozen: cannot set {name!r}. Fit a new one, or use as_scheme() for "
                          "the same code under another scheme")

    def __delattr__(self, name):
        raise FrozenError(f"a Tokenizer is frozen: cannot delete {name!r}")

    def __repr__(self) -> str:
        bits = [f"scheme={self.scheme!r}", f"horizon={self.horizon}", f"action_dim={self.action_dim}"]
        if self.compat:
            bits.append(f"compat={self.compat!r}")
        bits.append(f"normalization={self.normalizer.mode if self.normalizer else None!r}")
        if self.vlm is not None:
            bits.append(f"vlm={self.vlm.name!r}")
        return f"Tokenizer({', '.join(bits)})"

    # -- properties ---------------------------------------------------------------------
    @property
    def scheme(self) -> str:
        return self.code.scheme

    @property
    def vlm(self) -> VLMTokenizer | None:
        """The VLM tokenizer of text schemes (vla0, textual-fast), else None."""
        return self.code.vlm

    @property
    def vocab_size(self) -> int:
        """Size of the id space the ids live in (the VLM's for text schemes)."""
        tail = self.params.get("tail_end")
        return int(tail) if tail else int(self.code.vocab_size)

    @property
    def pad_id(self) -> int:
        """An id to pad with: the VLM's end-of-text for text schemes, else one past the code ids."""
        if self.vlm is not None:
            return int(self.vlm.eos_id if self.vlm.eos_id is not None else 0)
        tail = self.params.get("tail_end")
        n = int(self.code.vocab_size)
        return int(tail) - 1 - n if tail else n

    @property
    def bound(self) -> dict:
        """The round-trip bound of this code in normalized ([-1, 1]) units, for unclipped input."""
        return self.code.bound(self.horizon, self.action_dim)

    def fixed_length(self, horizon: int | None = None, action_dim: int | None = None) -> int | None:
        """Every chunk's id count when the code fixes it (Action Bins: H x D), else None; H and D default to
        the tokenizer's own."""
        h, d = horizon or self.horizon, action_dim or self.action_dim
        return self.code.fixed_length(h, d) if h and d else None

    @property
    def row_wise(self) -> bool:
        """A chunk's ids are its steps' ids in time order, each from its own values: rows may be encoded once."""
        return self.code.ROW_WISE

    # -- normalization -----------------------------------------------------------------
    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Raw (..., D) actions to the code's [-1, 1] space (identity without normalization)."""
        return self.normalizer.normalize(x) if self.normalizer is not None else np.asarray(x)

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        return self.normalizer.denormalize(y) if self.normalizer is not None else np.asarray(y, dtype=np.float64)

    # -- encode --------------------------------------------------------------------------
    def _check_chunks(self, chunks, finite: bool = True) -> np.ndarray:
        try:
            x = np.asarray(chunks)
        except Exception as exc:
            raise ShapeError(f"chunks must be a numeric array (N, H, D) or (H, D); got {type(chunks).__name__}") from exc
        if x.dtype.kind not in "fiu":
            raise ShapeError(f"chunks must be a numeric array (N, H, D) or (H, D); got dtype {x.dtype}")
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3:
            raise ShapeError(f"chunks must have shape (N, H, D) or (H, D); got shape {x.shape}")
        n, h, d = x.shape
        if self.action_dim is not None and d != self.action_dim:
            raise ShapeError(f"this tokenizer was fitted on action_dim D={self.action_dim}; got chunks of shape "
                             f"{x.shape} (D={d}). Use a tokenizer fitted on this robot's actions")
        if self.horizon is not None and h != self.horizon:
            raise ShapeError(f"this tokenizer was fitted on horizon H={self.horizon}; got chunks of shape {x.shape} "
                             f"(H={h}). Cut chunks of {self.horizon} steps, or fit a tokenizer for H={h}")
        if h == 0 or d == 0:
            raise ShapeError(f"chunks must have at least one step and one dim; got shape {x.shape}")
        if finite:
            check_finite(x)
        if x.dtype.kind != "f":
            x = x.astype(np.float64)
        return x

    def normalize_counted(self, x: np.ndarray, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Raw (..., D) actions normalized, and per-dim clip counts; without normalization the input as it is.

        Finite input far outside the fitted range can overflow the affine map: ``check`` refuses
        that (one cheap pass); without it the caller masks such rows.
        """
        if self.normalizer is None:  # the reference keeps the input dtype (float32 stays float32)
            return x, np.zeros(x.shape[-1], dtype=np.int64)
        z, counts = self.normalizer.normalize_counted(x)
        if check:
            check_finite(z, "normalized chunks", "The input is finite but too large for this tokenizer's "
                         "normalization; normalize it to the range the tokenizer was fitted on.")
        return z, counts

    def clip_counts(self, chunks) -> dict:
        """How many values encoding these chunks would clip: per dim by normalization, and by the code range."""
        z, by_norm = self.normalize_counted(self._check_chunks(chunks))
        return {"normalization": by_norm, "code_range": self.code.clipped(z)}

    def encode_normalized(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """Chunks already normalized (``normalize_counted``) -> (flat int32 ids, (N,) lengths, values clipped by
        the code range).

        The inner step of ``encode_flat``, for callers that normalize each action once and
        gather the chunks themselves (the LeRobot writer). It neither warns nor masks; a chunk
        the code cannot represent raises. H is the caller's: the Action Bins code gives every
        value its own id, so all of a file's rows may be encoded as one chunk.
        """
        z = np.asarray(z)
        if z.ndim != 3 or (self.action_dim is not None and z.shape[2] != self.action_dim):
            raise ShapeError(f"normalized chunks must have shape (N, H, D={self.action_dim}); got shape {z.shape}")
        flat, lengths, clipped = self.code.encode_flat(z)
        return np.asarray(flat, dtype=np.int32), np.asarray(lengths), int(clipped)

    def encode(self, chunks, *, on_error: str = "raise"):
        """Raw chunks (N, H, D) or (H, D) -> a list of N 1-D int32 id arrays.

        Values clipped by normalization or by the code range are counted and
        reported with a ``ClipWarning``; nothing is clipped silently. A chunk
        that cannot be encoded (NaN or inf, or codes the vocabulary cannot
        represent) raises, naming it; ``on_error="mask"`` returns
        ``(ids, valid)`` instead, with an empty id array for each invalid chunk.
        """
        got = self.encode_flat(chunks, on_error=on_error)
        ids = ragged.split(got[0], got[1])
        return (ids, got[2]) if on_error == "mask" else ids

    def encode_flat(self, chunks, *, on_error: str = "raise"):
        """Like ``encode``, as one flat int32 array of all ids and the (N,) lengths.

        ``on_error="mask"`` returns ``(flat, lengths, valid)``; invalid chunks
        have length 0.
        """
        masked = _check_on_error(on_error) == "mask"
        x = self._check_chunks(chunks, finite=not masked)
        if not masked:
            z, counts = self.normalize_counted(x)
            self._warn_normalization(counts, x.size)
            flat, lengths, out = self.encode_normalized(z)
            self._warn_code_range(out)
            return flat, lengths
        valid = np.isfinite(x).all(axis=(1, 2)) if x.dtype.kind == "f" else np.ones(len(x), dtype=bool)
        rows = np.flatnonzero(valid)
        z, counts = self.normalize_counted(x[rows] if rows.size < len(x) else x, check=False)
        finite = np.isfinite(z).all(axis=(1, 2))
        if not finite.all():
            valid[rows[~finite]] = False
            rows, z = rows[finite], z[finite]
        self._warn_normalization(counts, z.size)
        pieces, lens, ok, out = _encode_rows(self.encode_normalized, z)
        self._warn_code_range(out)
        valid[rows] = ok
        lengths = np.zeros(len(x), dtype=np.int64)
        lengths[rows] = lens
        flat = np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.int32)
        return flat.astype(np.int32, copy=False), lengths, valid

    @staticmethod
    def _warn_normalization(counts: np.ndarray, size: int) -> None:
        if counts.any():
            dims = ", ".join(f"dim {i}: {int(c)}" for i, c in enumerate(counts) if c)
            warnings.warn(ClipWarning(
                f"normalization clipped {int(counts.sum())} of {size} values to [-1, 1] ({dims}); "
                "these chunks lie outside the range the tokenizer was fitted on"), stacklevel=4)

    @staticmethod
    def _warn_code_range(out: int) -> None:
        if out:
            warnings.warn(ClipWarning(f"{out} quantized values fell outside the code range and were clipped to it; "
                                      "the input is outside the range the tokenizer was fitted on"), stacklevel=4)

    def encode_padded(self, chunks, pad_id: int | None = None, length: int | None = None, side: str = "right",
                      *, on_error: str = "raise"):
        """Encode and pad to (N, L) int32; returns (ids, lengths). L is the longest unless given.

        ``on_error="mask"`` returns ``(ids, lengths, valid)``; invalid rows are all padding.
        """
        if side not in ("left", "right"):
            raise AdvtokError(f"side must be 'left' or 'right'; got {side!r}")
        if pad_id is not None:
            integer(pad_id, "pad_id", -MAX_ID - 1)
        if length is not None:
            integer(length, "length", 0)
        got = self.encode_flat(chunks, on_error=on_error)
        padded = ragged.pad_flat(got[0], got[1], self.pad_id if pad_id is None else pad_id, length, side)
        return (*padded, got[2]) if on_error == "mask" else padded

    # -- decode --------------------------------------------------------------------------
    def decode(self, ids, lengths=None, *, horizon: int | None = None, action_dim: int | None = None,
               on_error: str = "raise", side: str = "right"):
        """Id sequences -> float64 (N, H, D) raw actions.

        ``ids`` is what an encode returned: a list of sequences (``encode``), a flat
        array with ``lengths`` (``encode_flat``), or a padded (N, L) array with
        ``lengths`` (``encode_padded``, padded on ``side``); ``decode(*tok.encode_flat(x))``
        works too.
        An invalid code raises ``DecodeError`` naming the chunk and the reason;
        ``on_error="mask"`` returns ``(actions, valid)`` with NaN rows instead.
        """
        _check_on_error(on_error)
        h = horizon if horizon is not None else self.horizon
        d = action_dim if action_dim is not None else self.action_dim
        if h is None or d is None:
            raise AdvtokError("this tokenizer records no horizon/action_dim (H/D); pass them: "
                              "decode(ids, horizon=H, action_dim=D)")
        h, d = chunk_shape(h, d)
        if self.normalizer is not None and d != self.normalizer.action_dim:
            raise ShapeError(f"action_dim={d} does not match the fitted normalization's D={self.normalizer.action_dim}")
        if side not in ("left", "right"):
            raise AdvtokError(f"side must be 'left' or 'right' (where encode_padded put the padding); got {side!r}")
        flat, lens = _as_ragged(ids, lengths, side)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow makes its row invalid, just below
            x, valid, reasons = self.code.decode(flat, lens, h, d)
            x = self.denormalize(x)
        # A valid code can still leave the float range (a huge scale or normalization span): such a
        # row is invalid like any other, never inf or NaN passed off as an action.
        overflow = valid & ~np.isfinite(x).all(axis=(1, 2))
        for i in np.flatnonzero(overflow).tolist():
            reasons[i] = "decodes to values beyond the float range"
        valid = valid & ~overflow
        if on_error == "raise" and not valid.all():
            i = int(np.flatnonzero(~valid)[0])
            more = int((~valid).sum()) - 1
            raise DecodeError(
                f"chunk {i} is not a valid {self.scheme} code: {reasons[i]}"
                + (f" ({more} more invalid chunks)" if more else "")
                + "; pass on_error='mask' to get NaN rows and a validity mask instead",
                index=i, reason=reasons[i])
        if on_error == "mask":
            x[~valid] = np.nan
            return x, valid
        return x

    # -- variants and persistence --------------------------------------------------------
    def as_scheme(self, scheme: str, vlm_tokenizer=None, separator: str = " ") -> "Tokenizer":
        """The same fitted FAST code under another scheme: ``fast`` <-> ``textual-fast``."""
        if scheme == self.scheme:
            return self
        fast, target = self.code.fast_code, CODES.get(scheme)
        shared = target.over(fast, dict(self.params), vlm_tokenizer, separator) if fast and target else None
        if shared is None:
            raise AdvtokError(f"a {self.scheme} tokenizer cannot serve as {scheme}; only fast and textual-fast share "
                              "a fitted code. Fit a new tokenizer for that scheme")
        return Tokenizer(shared[0], horizon=self.horizon, action_dim=self.action_dim, normalizer=self.normalizer,
                         params=shared[1], compat=self.compat)

    def save(self, path, overwrite: bool = False, *, sources=(), extra: dict | None = None) -> Path:
        """Write a directory with ``manifest.json`` (and ``bpe.json`` for FAST codes), atomically.

        ``overwrite`` replaces only an advtok tokenizer folder; ``sources`` are
        inputs the folder must not overlap; ``extra`` maps file names to JSON
        written beside the manifest (fit-bpe's record of the dataset).
        """
        with new_directory(path, overwrite, kind="tokenizer", sources=sources) as tmp:
            for name, doc in (extra or {}).items():
                (tmp / name).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
            self.write_into(tmp)  # manifest.json last: in an object store, its presence means finished
        return fs.resolve(path)

    def write_into(self, tmp: Path) -> None:
        """Write the artifact's files into the existing, empty folder ``tmp`` (``save`` makes it atomic)."""
        files = self.code.write_files(tmp)
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "advtok_version": __version__,
            "scheme": self.scheme,
            "compat": self.compat,
            "horizon": self.horizon,
            "action_dim": self.action_dim,
            "params": self.params,
            "normalization": self.normalizer.to_json() if self.normalizer is not None else None,
            "vlm": self.vlm.spec() if self.vlm is not None else None,
            "files": files,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")


class _Params(dict):
    """A tokenizer's fit parameters: a dict (JSON, ``dict(params)`` copies) that refuses changes."""

    def _refuse(self, *args, **kwargs):
        raise FrozenError("a Tokenizer's params are frozen; copy them with dict(tok.params) to change a copy")

    __setitem__ = __delitem__ = __ior__ = update = pop = popitem = setdefault = clear = _refuse

    def __reduce__(self):  # pickle rebuilds from a plain dict, not item by item through __setitem__
        return (_Params, (dict(self),))


def _check_on_error(on_error: str) -> str:
    if on_error not in ("raise", "mask"):
        raise AdvtokError(f"on_error must be 'raise' or 'mask'; got {on_error!r}")
    return on_error


def _encode_rows(encode, z: np.ndarray) -> tuple[list, np.ndarray, np.ndarray, int]:
    """``encode`` (``Tokenizer.encode_normalized``) on normalized chunks, leaving out the chunks it refuses.

    Returns (flat id pieces in row order, lengths, per-row ok, values clipped by
    the code range). Rows encode independently, so the batch is encoded whole
    and split in halves only where a refusal sits: one call when all rows are
    fine, about log2(N) calls per bad row otherwise.
    """
    n = len(z)
    if n == 0:
        return [], np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool), 0
    try:
        flat, lengths, out = encode(z)
        return [flat], np.asarray(lengths, dtype=np.int64), np.ones(n, dtype=bool), int(out)
    except ShapeError:
        raise
    except AdvtokError:
        if n == 1:
            return [], np.zeros(1, dtype=np.int64), np.zeros(1, dtype=bool), 0
    a, b = _encode_rows(encode, z[: n // 2]), _encode_rows(encode, z[n // 2 :])
    return a[0] + b[0], np.concatenate([a[1], b[1]]), np.concatenate([a[2], b[2]]), a[3] + b[3]


_NDIM, _DTYPE = operator.attrgetter("ndim"), operator.attrgetter("dtype")


def _as_ragged(ids, lengths=None, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """Sequences, a flat array with lengths, or a padded array with lengths -> (flat int64, lengths)."""
    if lengths is not None:
        arr, lens = np.asarray(ids), np.asarray(lengths).reshape(-1)
        if lens.dtype.kind not in "iu" or (arr.size and arr.dtype.kind not in "iu"):
            raise ShapeError(f"ids and their lengths must be integer arrays; got dtypes {arr.dtype} and "
                             f"{lens.dtype}")
        lens = lens.astype(np.int64)
        if (lens < 0).any():
            raise ShapeError(f"lengths must be 0 or more; got {int(lens.min())} at chunk {int(np.argmax(lens < 0))}")
        if arr.ndim == 1:  # encode_flat's (flat, lengths)
            if int(lens.sum()) != arr.size:
                raise ShapeError(f"flat ids with lengths must hold sum(lengths) ids; got {arr.size} ids and "
                                 f"{lens.size} lengths summing to {int(lens.sum())}. Pass the flat array and the "
                                 "lengths from the same encode_flat call")
            return arr.astype(np.int64), lens
        if arr.ndim != 2 or arr.shape[0] != lens.size or (lens > arr.shape[1]).any():
            raise ShapeError(f"ids with lengths must be flat (encode_flat) or padded (N, L) with N lengths in 0..L "
                             f"(encode_padded); got ids {arr.shape} and {lens.size} lengths"
                             + (f" up to {int(lens.max())}" if lens.size else ""))
        cols = np.arange(arr.shape[1])
        mask = cols < lens[:, None] if side == "right" else cols >= (arr.shape[1] - lens)[:, None]
        return arr[mask].astype(np.int64), lens
    if isinstance(ids, np.ndarray) and ids.ndim == 1 and np.issubdtype(ids.dtype, np.integer):
        ids = [ids]
    elif isinstance(ids, np.ndarray) and ids.ndim == 2:
        ids = list(ids)
    elif isinstance(ids, (list, tuple)) and ids and all(isinstance(t, (int, np.integer)) for t in ids):
        ids = [ids]
    if not isinstance(ids, (list, tuple)):
        raise ShapeError(f"ids must be a list of id sequences; got {type(ids).__name__}")
    if ids and set(map(type, ids)) == {np.ndarray}:  # the common case: what encode returned
        # map with attrgetter runs in C: a tenth of a generator's time over thousands of rows
        if set(map(_NDIM, ids)) == {1} and all(t.kind in "iu" for t in set(map(_DTYPE, ids))):
            lengths = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
            return np.concatenate(ids).astype(np.int64, copy=False), lengths
    if ids and set(map(type, ids)) == {list}:  # e.g. ids read back from JSON
        joined: list = []
        for s in ids:
            joined += s
        try:  # about 3x numpy's list conversion; only integers convert: a float, a string or a huge number
            flat = np.frombuffer(array.array("q", joined), dtype=np.int64)  # raises, and is checked below
        except (TypeError, OverflowError):
            flat = None
        if flat is not None:
            return flat, np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
    try:
        arrs = [np.asarray(s) for s in ids]
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"ids must be sequences of integers ({exc})", reason="not integers") from exc
    for i, a in enumerate(arrs):
        if a.ndim > 1 or (a.size and not np.issubdtype(a.dtype, np.integer)):
            raise DecodeError(f"chunk {i}: ids must be a 1-D sequence of integers; got dtype {a.dtype}, "
                              f"shape {a.shape}", index=i, reason="not integers")
    try:
        return ragged.concat(arrs)
    except OverflowError as exc:
        raise DecodeError(f"ids must fit in 64-bit integers ({exc})", reason="not integers") from exc


# -- fit ------------------------------------------------------------------------------------
# Every fit parameter and its default (each code class lists those it takes); a value given for a
# scheme that does not take it is refused rather than ignored.
FIT_DEFAULTS = {name: default for cls in CODES.values() for name, default in cls.PARAMS.items()}


def check_fit_params(scheme: str, compat: str | None = None, spell=str, **given) -> dict:
    """Refuse a scheme, compat or parameter that does not apply; return every parameter, defaults filled in.

    ``given`` holds the caller's values, None meaning "not given"; ``spell`` renders a parameter
    name in messages (the CLI passes one that writes ``--vocab-size``).

    >>> check_fit_params("bins", bins=64)["bins"], check_fit_params("bins")["scale"]
    (64, 10.0)
    >>> check_fit_params("bins", bins=None, vocab_size=77)
    Traceback (most recent call last):
    advtok.errors.AdvtokError: vocab_size=77 does not apply to the bins scheme, which takes bins; leave it out or choose a scheme that uses it
    """
    cls = code_class(scheme)
    if compat not in COMPATS:
        raise AdvtokError(f"unknown compat {compat!r}: expected None (advtok's own BPE) or 'pi-fast'")
    _check_compat(cls, compat, spell("compat"))
    unknown = sorted(set(given) - set(FIT_DEFAULTS))
    if unknown:
        raise AdvtokError(f"unknown fit parameter(s) {', '.join(unknown)}; expected some of {', '.join(FIT_DEFAULTS)}")
    takes = [n for n in cls.PARAMS if n in given]  # of the parameters this caller has
    for name, value in given.items():
        if value is not None and name not in takes:
            raise AdvtokError(
                f"{spell(name)}={value!r} does not apply to the {scheme} scheme, which takes "
                f"{', '.join(spell(n) for n in takes) or 'none of these'}; leave it out or choose a scheme that uses it")
    defaults = {**FIT_DEFAULTS, **cls.PARAMS}  # the scheme's own defaults first
    return {name: defaults[name] if given.get(name) is None else given[name] for name in defaults}


def _check_compat(cls: type[Code], compat: str | None, name: str = "compat") -> None:
    if compat and compat not in cls.COMPATS:
        having = " and ".join(s for s, c in CODES.items() if compat in c.COMPATS)
        raise AdvtokError(f"{name}={compat!r} applies to the {having} schemes, not {cls.scheme!r}")


def fit(chunks, scheme: str = "fast", *, normalization=_DEFAULT, scale: float | None = None,
        vocab_size: int | None = None, bins: int | None = None, vla0_max: int | None = None, vlm_tokenizer=None,
        compat: str | None = None, separator: str | None = None, tail_end: int | None = None,
        names: Sequence[str] | None = None) -> Tokenizer:
    """Fit a tokenizer on raw action chunks (N, H, D).

    ``normalization`` is "quantile" (q01/q99, the default), "minmax",
    "meanstd", None (chunks already in [-1, 1]) or a fitted ``Normalizer``.
    VLA-0 defaults to "minmax"; ``compat="pi-fast"`` defaults to None like the
    reference trainer, and reproduces its tokens exactly. Parameters left at None take the
    defaults in ``FIT_DEFAULTS`` (scale 10, vocab_size 1024, bins 256, vla0_max 1000, separator
    " "); one given to a scheme that does not use it (``bins`` for fast, say) is an error.

    >>> import numpy as np, advtok
    >>> x = np.random.default_rng(1).uniform(-1, 1, size=(200, 10, 2)).cumsum(axis=1) / 10
    >>> tok = advtok.fit(x, scheme="fast", compat="pi-fast", vocab_size=300)
    >>> tok.decode(tok.encode(x[:3])).shape
    (3, 10, 2)
    """
    p = check_fit_params(scheme, compat, scale=scale, vocab_size=vocab_size, bins=bins, vla0_max=vla0_max,
                         vlm_tokenizer=vlm_tokenizer, separator=separator, tail_end=tail_end)
    cls = code_class(scheme)
    x = np.asarray(chunks)
    if x.ndim != 3 or x.shape[0] == 0 or 0 in x.shape:
        raise ShapeError(f"fit needs raw action chunks of shape (N, H, D) with N >= 1; got shape {x.shape}")
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise ShapeError(f"fit needs a numeric array; got dtype {x.dtype}")
    check_finite(x)
    n, h, d = x.shape
    if normalization is _DEFAULT:
        normalization = None if compat else cls.NORMALIZATION
    if isinstance(normalization, Normalizer):
        normalizer = normalization
        if normalizer.action_dim != d:
            raise ShapeError(f"the given Normalizer has D={normalizer.action_dim}; chunks have D={d}")
    elif normalization is None:
        normalizer = None
    else:
        normalizer = Normalizer.fit(x, mode=normalization, names=names)
    if normalizer is not None:
        # Whether values beyond the fitted range clip is the code's to say, not the statistics': the
        # finite grids of bins and vla0 need [-1, 1]; FAST encodes values beyond it, as openpi does.
        normalizer = normalizer.with_clip(cls.CLIPS)
    if normalizer is None and not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float64)
    z = normalizer.normalize(x) if normalizer is not None else x
    code, params = cls.fit(z, compat, **{name: p[name] for name in cls.PARAMS})
    return Tokenizer(code, horizon=h, action_dim=d, normalizer=normalizer, params=params, compat=compat)


# -- load -----------------------------------------------------------------------------------
def load(path, vlm_tokenizer=None) -> Tokenizer:
    """Load an advtok artifact directory or a reference pi-FAST processor directory.

    Reference folders (``processor_config.json`` + ``tokenizer.json``, or the
    ``bpe_tokenizer/`` layout) carry no normalization: their input is chunks
    already in [-1, 1].
    """
    where = fs.resolve(path)
    if not where.is_dir():
        raise ArtifactError(f"{where} is not a directory; expected an advtok tokenizer folder (with {MANIFEST}) "
                            "or a pi-FAST processor folder (with processor_config.json)")
    with fs.local_folder(where) as local:  # an object store's folder: a temporary download
        try:
            return _load_folder(local, vlm_tokenizer)
        except ArtifactError as exc:
            if local == where:
                raise
            raise ArtifactError(str(exc).replace(str(local), str(where))) from None


def _load_folder(path: Path, vlm_tokenizer=None) -> Tokenizer:
    if (path / MANIFEST).is_file():
        return _load_artifact(path, vlm_tokenizer)
    if (path / PIFAST_CONFIG).is_file():  # the reference has no normalization: its input is already in [-1, 1]
        code, h, d, params = read_reference(path)
        return Tokenizer(code, horizon=h, action_dim=d, normalizer=None, params=params, compat="pi-fast")
    raise ArtifactError(f"{path} holds neither {MANIFEST} (an advtok tokenizer) nor processor_config.json "
                        "(a pi-FAST processor); point at the folder that `save` or the reference wrote")


def _load_artifact(path: Path, vlm_tokenizer=None) -> Tokenizer:
    """Every manifest field is checked (type, range, consistency with the others and with bpe.json)
    before anything is built; a problem is an ArtifactError naming the file and the field."""
    file = path / MANIFEST
    raw = read_json(file)
    try:
        return _from_manifest(path, Fields(raw, ""), vlm_tokenizer)
    except (ArtifactError, MissingExtraError):
        raise
    except AdvtokError as exc:
        raise ArtifactError(f"{file}: {exc}; {DAMAGED}") from exc


def _one_of(v, name: str, options):
    if isinstance(v, str) and v in options:
        return v
    raise AdvtokError(f"{name} must be one of {', '.join(map(repr, options))}; got {shown(v)}")


def _boolean(v, name: str) -> bool:
    if not isinstance(v, bool):
        raise AdvtokError(f"{name} must be true or false; got {shown(v)}")
    return v


def _reals(v, name: str) -> list:
    """A list of JSON numbers (NaN and inf included: the Normalizer names those itself)."""
    ok = isinstance(v, list) and all(isinstance(t, float) or is_integer(t) and abs(t) < 2**1023 for t in v)
    if not ok:
        raise AdvtokError(f"{name} must be a list of numbers; got {shown(v)}")
    return v


def _sha256(v, name: str) -> str:
    if isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v):
        return v
    raise AdvtokError(f"{name} must be a sha256 hex digest; got {shown(v)}")


def _from_manifest(path: Path, m: Fields, vlm_tokenizer=None) -> Tokenizer:
    file = path / MANIFEST
    if m.raw("format", optional=True) != FORMAT:
        raise ArtifactError(f"{file} is not an advtok manifest (format={shown(m.raw('format', optional=True))}, "
                            f"expected {FORMAT!r})")
    version = m.raw("format_version")
    if is_integer(version) and version > FORMAT_VERSION:
        raise ArtifactError(f"{path} uses manifest format {version!r}; this advtok reads up to {FORMAT_VERSION}. "
                            "Upgrade advtok to load it")
    m.get("format_version", positive_int)
    m.get("advtok_version", string, optional=True)
    cls = CODES[m.get("scheme", _one_of, tuple(CODES))]
    compat = m.get("compat", _one_of, COMPATS[1:], optional=True)
    _check_compat(cls, compat)
    h = m.get("horizon", positive_int, optional=True)
    d = m.get("action_dim", positive_int, optional=True)
    if h is not None and d is not None:
        chunk_shape(h, d)
    _verify_files(path, m.sub("files", optional=True), required=cls.FILES)
    normalizer = _normalizer(m.sub("normalization", optional=True), d)
    params = m.sub("params")
    spec = m.sub("vlm", optional=True)
    if (spec is not None) != cls.TEXT:
        raise AdvtokError(f"vlm must be {'an object naming the VLM tokenizer' if spec is None else 'null'} for the "
                          f"{cls.scheme} scheme")
    vlm = _resolve_vlm(spec, vlm_tokenizer, file) if spec is not None else None
    code, kept = cls.from_manifest(params, path, compat, h, vlm)
    return Tokenizer(code, horizon=h, action_dim=d, normalizer=normalizer, params=kept, compat=compat)


def _verify_files(path: Path, files: "Fields | None", required: tuple) -> None:
    """Each listed file exists beside the manifest and matches its sha256; the scheme's own files are listed."""
    listed = files.obj if files is not None else {}
    for name in required:
        if name not in listed:
            raise AdvtokError(f"files must list {name}, which this scheme reads")
    for name in listed:
        digest = files.get(name, _sha256)
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise AdvtokError(f"files lists {shown(name)}, which is not a file name inside the folder")
        f = path / name
        if not f.is_file():
            raise ArtifactError(f"{path} lacks {name}, which its manifest lists; the folder is incomplete")
        try:
            data = f.read_bytes()
        except OSError as exc:
            raise ArtifactError(f"{f} is not readable ({exc})") from exc
        if hashlib.sha256(data).hexdigest() != digest:
            raise ArtifactError(f"{f} does not match the hash in its manifest; the file was changed or damaged")


def _normalizer(f: "Fields | None", action_dim: int | None) -> Normalizer | None:
    if f is None:
        return None
    f.get("mode", _one_of, NORMALIZATIONS)
    f.get("low", _reals)
    f.get("high", _reals)
    f.get("clip", _boolean, optional=True)
    names = f.raw("names", optional=True)
    if names is not None and not (isinstance(names, list) and all(isinstance(n, str) for n in names)):
        raise AdvtokError(f"normalization.names must be a list of strings; got {shown(names)}")
    n = Normalizer.from_json(f.obj)  # checks the values themselves (finite, low <= high, one per dim)
    if action_dim is not None and n.action_dim != action_dim:
        raise AdvtokError(f"normalization has {n.action_dim} dims, but action_dim is {action_dim}")
    return n


def _resolve_vlm(spec: Fields, override=None, file: Path | None = None) -> VLMTokenizer:
    name = spec.get("name", string)
    digest = spec.get("sha256", _sha256)
    try:
        vlm = load_vlm_tokenizer(override if override is not None else name)
    except MissingExtraError:
        raise
    except AdvtokError as exc:
        raise ArtifactError(f"{file} names the VLM tokenizer {shown(name)}, which does not load ({exc}). Pass "
                            "vlm_tokenizer= the tokenizer this one was fitted with") from exc
    if vlm.sha256 != digest:
        raise ArtifactError(
            f"the VLM tokenizer {vlm.name!r} (sha256 {vlm.sha256[:12]}) is not the one this tokenizer was fitted "
            f"with ({name!r}, sha256 {digest[:12]}); token ids would not mean the same. "
            "Pass vlm_tokenizer= the original tokenizer")
    return vlm
