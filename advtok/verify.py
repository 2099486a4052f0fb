"""ADV draft-and-verify scoring, and the co-training examples that match it.

The diffusion expert drafts M candidate chunks; a VLM scores all of them in one
teacher-forced forward pass conditioned on the same prompt, and the candidate
with the lowest score is executed. For candidate m with T action tokens t_i,

    C_m = exp(-(1/T) * sum_i log p(t_i | prompt, t_<i))

(the perplexity of its own tokens). This module owns the parts trainers get
wrong: where the tokens go, what is padding, which positions count, and which
position's logits predict which token.

Shapes: M candidates, H horizon, D action dims, P prompt tokens, L padded row
length, V vocabulary size, K the total number of loss tokens in a batch.

Layout of one row (right padding; left padding moves the pads to the front)::

    [prompt (P)] [framing prefix] [action ids (T_m)] [framing suffix] [pad ...]

``training_example`` lays one chunk out with the very same code, and its
``labels`` are ``input_ids`` on exactly the positions ``loss_mask`` marks in a
verification batch, so training loss and verification scores can never disagree:
a transformers model's ``loss`` on a training example equals ``log C``.

Heavy dependencies stay at the edge: nothing here imports torch unless torch
logits or a torch model are handed in.
"""

from __future__ import annotations

import inspect
import sys
from dataclasses import KW_ONLY, dataclass, field
from typing import Any, Callable, Mapping, Sequence, Union

import numpy as np

from advtok import backend, ragged
from advtok.errors import AdvtokError, ShapeError, require


__all__ = [
    "Framing",
    "VerifyBatch",
    "Verifier",
    "build_batch",
    "scores",
    "select",
    "shared_prefix_scores",
    "training_batch",
    "training_example",
]

#: Which positions of a row count in the loss (and so in the score).
LOSS_CHOICES = ("actions", "actions+suffix", "all")

IdMap = Union[None, int, Callable[[np.ndarray], Any]]


@dataclass(frozen=True)
class Framing:
    """Tokens around the action ids, and whether they count in the loss.

    ``prefix`` and ``suffix`` are text (encoded with the tokenizer's VLM
    tokenizer, ``tok.vlm.encode``; each piece is encoded on its own, as openpi
    does) or id sequences taken as they are. ``eos=True`` appends the VLM's EOS
    id after the suffix.

    ``loss`` says which tokens count in the loss mask, and therefore in the
    verification score ``C`` and in ``training_example``'s labels:

    - ``"actions"`` (default): exactly the action tokens. The issue's score is
      defined over a candidate's own tokens; framing tokens are identical for
      every candidate and would only dilute the mean.
    - ``"actions+suffix"``: also the suffix (e.g. ``"|"`` + EOS), so a model
      trained on it learns where an action ends. With variable-length codes
      (FAST) this also scores "the chunk ends here".
    - ``"all"``: prefix, actions and suffix, like openpi's postfix loss.

    >>> Framing(prefix=[5, 6], suffix=[7]).prefix
    (5, 6)
    >>> Framing.openpi().suffix
    '|'
    """

    prefix: Union[str, Sequence[int]] = ()
    suffix: Union[str, Sequence[int]] = ()
    eos: bool = False
    loss: str = "actions"

    def __post_init__(self) -> None:
        for name in ("prefix", "suffix"):
            value = getattr(self, name)
            if not isinstance(value, str):
                ids = np.asarray(value)
                if ids.size and (ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0):
                    raise AdvtokError(
                        f"Framing {name} must be text or a 1-D sequence of non-negative token ids; "
                        f"got {value!r}. Pass a string (encoded with the VLM tokenizer) or a list of ints."
                    )
                object.__setattr__(self, name, tuple(int(i) for i in ids.reshape(-1)))
        if self.loss not in LOSS_CHOICES:
            raise AdvtokError(
                f"Framing loss must be one of {', '.join(LOSS_CHOICES)}; got {self.loss!r}."
            )

    @classmethod
    def openpi(cls, loss: str = "actions") -> "Framing":
        """openpi's pi0-FAST framing: ``"Action: "`` + ids + ``"|"`` + EOS.

        >>> Framing.openpi(loss="all").loss
        'all'
        """
        return cls(prefix="Action: ", suffix="|", eos=True, loss=loss)


@dataclass(frozen=True, eq=False)
class VerifyBatch:
    """One teacher-forced batch of M candidates after a shared prompt.

    Arrays are numpy; ``model_inputs()`` turns them into torch tensors.

    - ``input_ids`` (M, L) int64: prompt, framing, action ids, padding.
    - ``attention_mask`` (M, L) int64: 1 on real tokens, 0 on padding.
    - ``loss_mask`` (M, L) bool: the tokens that are scored (see ``Framing.loss``).
    - ``position_ids`` (M, L) int64: 0.. counted from each row's first real token,
      so left padding does not shift positions. Pass it to the model.
    - ``lengths`` (M,) int64: T, the number of scored tokens of each candidate.
    - ``action_lengths`` (M,) int64: the number of action ids of each candidate.
    - ``seq_lengths`` (M,) int64: the number of real (non-pad) tokens of each row.
    - ``starts`` (M,) int64: column of each row's first real token (0 for right padding).
    - ``prompt_length`` P, ``pad_id``, ``padding_side``.
    - ``images``: a multimodal prompt's per-image inputs (``pixel_values``,
      ``image_grid_thw``, ...), held once; ``model_inputs`` repeats them for
      the M rows. ``token_types``: its per-token inputs (``mm_token_type_ids``)
      laid out as (M, L), zero outside the prompt.
    """

    input_ids: np.ndarray
    attention_mask: np.ndarray
    loss_mask: np.ndarray
    position_ids: np.ndarray
    lengths: np.ndarray
    action_lengths: np.ndarray
    seq_lengths: np.ndarray
    starts: np.ndarray
    prompt_length: int
    pad_id: int
    padding_side: str
    _loss_rows: np.ndarray = field(repr=False, compare=False, default=None)
    _loss_cols: np.ndarray = field(repr=False, compare=False, default=None)
    images: dict = field(repr=False, compare=False, default_factory=dict)
    token_types: dict = field(repr=False, compare=False, default_factory=dict)

    @property
    def num_candidates(self) -> int:
        """M."""
        return int(self.input_ids.shape[0])

    @property
    def logits_to_keep(self) -> int:
        """How many trailing positions' logits ``scores`` needs.

        Pass it as transformers' ``logits_to_keep=`` to skip the LM head on the
        prompt; ``scores`` accepts the shorter logits.
        """
        first = int(self._loss_cols.min())  # >= 1: build_batch guarantees a predecessor
        return int(self.input_ids.shape[1]) - (first - 1)

    def candidate_ids(self, m: int) -> np.ndarray:
        """The unpadded row of candidate ``m`` (prompt, framing and action ids)."""
        s = int(self.starts[m])
        return self.input_ids[m, s : s + int(self.seq_lengths[m])]

    def scored_ids(self, m: int) -> np.ndarray:
        """The ids of candidate ``m`` that count in its score, in order."""
        return self.input_ids[m][self.loss_mask[m]]

    def model_inputs(self, device: Any = None) -> dict:
        """``input_ids``, ``attention_mask`` and ``position_ids`` as torch tensors.

        Usage: ``logits = model(**batch.model_inputs()).logits``.
        """
        torch = require("torch", "verify", "Building torch model inputs")
        # A multimodal model places image tokens with its own (e.g. 3-D rotary) positions, computed
        # from the attention mask, so no 1-D position_ids are passed; each row carries its own images.
        names = ("input_ids", "attention_mask") + (() if self.images else ("position_ids",))
        out = {name: torch.as_tensor(getattr(self, name), device=device) for name in names}
        for name, value in self.images.items():
            t = torch.as_tensor(value, device=device)
            out[name] = torch.cat([t] * self.num_candidates, dim=0)
        for name, value in self.token_types.items():
            out[name] = torch.as_tensor(value, device=device)
        return out


_NO_FRAMING = Framing()

# ---------------------------------------------------------------------------
# Shared layout code: build_batch and training_example both go through here.

_TEXT_CACHE: dict = {}


def _text_ids(tokenizer, text: str, what: str) -> np.ndarray:
    vlm = getattr(tokenizer, "vlm", None)
    if vlm is None:
        raise AdvtokError(
            f"The framing {what} is given as text ({text!r}), which needs the tokenizer's VLM "
            f"tokenizer, but this {getattr(tokenizer, 'scheme', '?')} tokenizer has none. Pass the "
            f"framing as a list of token ids, or fit with vlm_tokenizer='qwen2.5' (or another VLM)."
        )
    key = (getattr(vlm, "sha256", None) or id(vlm), text)
    ids = _TEXT_CACHE.get(key)
    if ids is None:
        ids = np.asarray(vlm.encode(text), dtype=np.int64)
        if len(_TEXT_CACHE) > 256:
            _TEXT_CACHE.clear()
        _TEXT_CACHE[key] = ids
    return ids


def _resolve_framing(tokenizer, framing) -> tuple[np.ndarray, np.ndarray, str, bool]:
    """-> (prefix ids, suffix ids, loss choice, whether any piece was VLM text)."""
    if framing is None:
        framing = _NO_FRAMING
    elif isinstance(framing, tuple) and len(framing) == 2 and not isinstance(framing, Framing):
        framing = Framing(prefix=framing[0], suffix=framing[1])
    elif not isinstance(framing, Framing):
        raise AdvtokError(
            f"framing must be None, a Framing, or a (prefix, suffix) pair; got {type(framing).__name__}."
        )
    used_text = False
    pieces = []
    for what in ("prefix", "suffix"):
        value = getattr(framing, what)
        if isinstance(value, str):
            used_text = used_text or bool(value)
            pieces.append(_text_ids(tokenizer, value, what) if value else np.zeros(0, np.int64))
        else:
            pieces.append(np.asarray(value, dtype=np.int64))
    prefix, suffix = pieces
    if framing.eos:
        vlm = getattr(tokenizer, "vlm", None)
        if vlm is None or getattr(vlm, "eos_id", None) is None:
            raise AdvtokError(
                "Framing(eos=True) appends the VLM's EOS id, but this tokenizer has no VLM tokenizer "
                "with an eos_id. Put the EOS id in the suffix ids yourself, or fit with vlm_tokenizer=."
            )
        suffix = np.concatenate([suffix, np.asarray([vlm.eos_id], np.int64)])
        used_text = True
    return prefix, suffix, framing.loss, used_text


def _multimodal_prompt(prompt) -> tuple[np.ndarray, dict, dict]:
    """A prompt -> (ids (P,), per-image inputs, per-token inputs (P,)).

    A plain id sequence has neither. A mapping (a VLM processor's output for
    one prompt: ``input_ids``, ``pixel_values``, ``image_grid_thw``, and in
    transformers 5.x ``mm_token_type_ids``) is split: ``*token_type_ids``
    entries are per token, everything else but the attention mask per image.
    """
    if not isinstance(prompt, Mapping):
        return _prompt_array(prompt), {}, {}
    if "input_ids" not in prompt:
        raise AdvtokError(f"a multimodal prompt needs 'input_ids'; got the keys {', '.join(map(str, prompt))}.")
    ids = _prompt_array(_flat_row(prompt["input_ids"], "input_ids"))
    images, types = {}, {}
    for name, value in prompt.items():
        if name == "input_ids":
            continue
        if name == "attention_mask":
            if not (_flat_row(value, name) == 1).all():
                raise AdvtokError("the prompt's attention_mask has padding; pass one unpadded prompt (batch of 1).")
        elif str(name).endswith("token_type_ids"):
            row = _flat_row(value, name).astype(np.int64)
            if row.shape != ids.shape:
                raise ShapeError(f"the prompt's {name} has {row.size} entries for {ids.size} input_ids.")
            types[name] = row
        else:
            images[name] = value
    return ids, images, types


def _flat_row(value, name: str) -> np.ndarray:
    arr = value.detach().cpu().numpy() if _is_torch(value) else np.asarray(value)
    if arr.ndim == 2 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 1:
        raise ShapeError(f"the prompt's {name} must be one row, shape (P,) or (1, P); got shape {arr.shape}.")
    return arr


def _prompt_array(prompt_ids) -> np.ndarray:
    prompt = np.asarray(prompt_ids)
    if prompt.ndim != 1 or (prompt.size and not np.issubdtype(prompt.dtype, np.integer)):
        raise ShapeError(
            f"prompt_ids must be a 1-D sequence of integer token ids (the shared observation and "
            f"instruction); got an array of shape {prompt.shape} and dtype {prompt.dtype}."
        )
    if prompt.size and prompt.min() < 0:
        raise AdvtokError(f"prompt_ids must be non-negative token ids; got {int(prompt.min())}.")
    return prompt.astype(np.int64, copy=False)


def _check_id_space(tokenizer, id_map: IdMap, text_framing: bool) -> None:
    # Any object with advtok's encode may score; only an advtok code says whether its ids are text ids.
    if text_framing and id_map is None and not getattr(getattr(tokenizer, "code", None), "vlm_ids", True):
        raise AdvtokError(
            f"The framing is VLM text, but {tokenizer.scheme} ids live in their own space 0..{tokenizer.vocab_size - 1} "
            f"and would collide with text ids. Pass id_map= to place them in the VLM vocabulary "
            f"(openpi: id_map=lambda i: 257152 - 1 - 128 - i), fit with tail_end=, use textual-fast, "
            f"or give the framing as ids."
        )


def _map_ids(flat: np.ndarray, id_map: IdMap) -> np.ndarray:
    """Action ids (the tokenizer's own) -> ids in the model's vocabulary."""
    flat = flat.astype(np.int64)
    if id_map is None:
        return flat
    if isinstance(id_map, (int, np.integer)):
        return flat + int(id_map)
    if not callable(id_map):
        raise AdvtokError(
            f"id_map must be None, an int offset or a function of an id array; got {type(id_map).__name__}."
        )
    mapped = np.asarray(id_map(flat), dtype=np.int64)  # elementwise, so all candidates' ids in one call
    if mapped.shape != flat.shape or (mapped.size and mapped.min() < 0):
        raise AdvtokError(
            f"id_map must return one non-negative id per input id; for {flat.shape} ids it returned "
            f"shape {mapped.shape}, min {mapped.min() if mapped.size else 'n/a'}."
        )
    return mapped


def _action_ids(tokenizer, chunks, id_map: IdMap, text_framing: bool) -> tuple[np.ndarray, np.ndarray]:
    _check_id_space(tokenizer, id_map, text_framing)
    if hasattr(tokenizer, "encode_flat"):
        flat, lengths = tokenizer.encode_flat(chunks)
    else:  # any object with advtok's ``encode``
        flat, lengths = ragged.concat(tokenizer.encode(chunks))
    return _map_ids(flat, id_map), lengths


def _layout(prompt, prefix, actions, suffix, loss, pad_id, padding_side, length=None, allow_empty=False):
    """Lay out rows; ``actions`` is (flat ids, per-candidate lengths). Returns the arrays of a VerifyBatch.

    ``allow_empty`` lets a row hold no action ids (a chunk masked at encode time): training
    batches keep such a row, with nothing of its actions to learn; verification refuses it.
    """
    if padding_side not in ("left", "right"):
        raise AdvtokError(f"padding_side must be 'left' or 'right'; got {padding_side!r}.")
    flat, act_len = actions
    P, n_pre, n_suf = len(prompt), len(prefix), len(suffix)
    M = len(act_len)
    if M and act_len.min() == 0 and not allow_empty:
        raise AdvtokError("A candidate encoded to zero action tokens; there is nothing to score.")
    seq_len = P + n_pre + act_len + n_suf
    L = int(length) if length is not None else int(seq_len.max()) if M else 0  # _examples checks length fits
    # Score offsets inside a row (before padding).
    lo_in = P + (0 if loss == "all" else n_pre)
    hi_extra = 0 if loss == "actions" else n_suf
    if lo_in < 1:
        raise AdvtokError(
            "The first scored token has no token before it to predict it from: prompt_ids is empty and "
            "the framing has no prefix. Start the prompt with at least one token (e.g. BOS)."
        )
    head = np.concatenate([prompt, prefix])
    input_ids, attention, loss_mask, position_ids, starts, rows, cols = backend.layout_rows(
        head, flat, act_len, suffix, int(pad_id), padding_side == "left", lo_in, hi_extra, L)
    return dict(
        input_ids=input_ids,
        attention_mask=attention,
        loss_mask=loss_mask,
        position_ids=position_ids,
        lengths=(P + n_pre + act_len + hi_extra - lo_in).astype(np.int64),
        action_lengths=act_len.astype(np.int64),
        seq_lengths=seq_len.astype(np.int64),
        starts=starts.astype(np.int64),
        prompt_length=int(P),
        pad_id=int(pad_id),
        padding_side=padding_side,
        _loss_rows=rows,
        _loss_cols=cols,
    )


def _pad_id(tokenizer, pad_id) -> int:
    if pad_id is None:
        pad_id = getattr(tokenizer, "pad_id", None)
    if pad_id is None or int(pad_id) < 0:
        raise AdvtokError(
            f"No pad id: the tokenizer has pad_id={getattr(tokenizer, 'pad_id', None)!r}. "
            f"Pass pad_id= (the model's pad or EOS id)."
        )
    return int(pad_id)


def build_batch(
    tokenizer,
    prompt_ids,
    candidates,
    pad_id: int | None = None,
    *,
    framing: Framing | tuple | None = None,
    padding_side: str = "right",
    id_map: IdMap = None,
) -> VerifyBatch:
    """Lay out M candidate chunks after a shared prompt for one teacher-forced pass.

    ``candidates`` are raw action chunks (M, H, D); they are encoded with
    ``tokenizer.encode``. Rows are padded to the longest candidate with
    ``pad_id`` (default ``tokenizer.pad_id``). ``framing`` (a ``Framing``, or a
    ``(prefix, suffix)`` pair of text or id lists) goes around the action ids.
    For fast and bins ids, which live in their own id space, ``id_map`` (an int
    offset or a function of an id array) places them in the model's vocabulary.

    ``prompt_ids`` may be multimodal: a VLM processor's output for one prompt
    (``input_ids`` with the image tokens, ``pixel_values``, ``image_grid_thw``,
    and ``mm_token_type_ids`` where the model wants it, as transformers 5.x's
    Qwen2.5-VL does). ``model_inputs()`` then gives every row its images, and
    ``shared_prefix_scores`` encodes them once.

    >>> import numpy as np, advtok
    >>> tok = advtok.fit(np.random.default_rng(0).normal(size=(64, 4, 2)), scheme="bins", bins=16)
    >>> b = build_batch(tok, [1, 2, 3], np.zeros((2, 4, 2)), pad_id=0, framing=([5], [6]))
    >>> b.input_ids.shape, b.lengths.tolist()
    ((2, 13), [8, 8])
    """
    prompt, images, types = _multimodal_prompt(prompt_ids)
    prefix, suffix, loss, text = _resolve_framing(tokenizer, framing)
    pad = _pad_id(tokenizer, pad_id)
    cand = np.asarray(candidates)
    if cand.ndim != 3:
        raise ShapeError(
            f"candidates must be raw action chunks of shape (M, H, D); got shape {cand.shape}. "
            f"For a single chunk use candidates[None]."
        )
    if cand.shape[0] == 0:
        raise ShapeError("candidates holds no chunks (M = 0); pass at least one (M, H, D) candidate.")
    actions = _action_ids(tokenizer, cand, id_map, text)
    lay = _layout(prompt, prefix, actions, suffix, loss, pad, padding_side)
    laid = {}
    for name, row in types.items():
        full = np.zeros(lay["input_ids"].shape, dtype=np.int64)
        cols = lay["starts"][:, None] + np.arange(len(prompt))
        full[np.arange(len(cols))[:, None], cols] = row
        laid[name] = full
    return VerifyBatch(**lay, images=images, token_types=laid)


def training_example(
    tokenizer,
    prompt_ids,
    chunk,
    *,
    framing: Framing | tuple | None = None,
    id_map: IdMap = None,
    length: int | None = None,
    pad_id: int | None = None,
    padding_side: str = "right",
) -> dict:
    """``input_ids``, ``attention_mask``, ``position_ids`` and ``labels`` (1-D int64
    arrays) for one co-training example.

    The row is laid out exactly as ``build_batch`` lays out a candidate (same
    code). ``labels`` equal ``input_ids`` on the scored positions and are -100 on
    the prompt, on framing that ``framing.loss`` excludes, and on padding. With
    ``length`` the row is padded to that many tokens (never truncated). A
    transformers causal LM's ``loss`` on it is ``log C`` of the same chunk.

    >>> import numpy as np, advtok
    >>> tok = advtok.fit(np.random.default_rng(0).normal(size=(64, 4, 2)), scheme="bins", bins=16)
    >>> ex = training_example(tok, [1, 2, 3], np.zeros((4, 2)), pad_id=0, length=16)
    >>> ex["labels"][:4].tolist(), int((ex["labels"] != -100).sum())
    ([-100, -100, -100, 9], 8)
    """
    prompt = _prompt_array(prompt_ids)
    arr = np.asarray(chunk)
    if arr.ndim != 2:
        raise ShapeError(
            f"chunk must be one raw action chunk of shape (H, D); got shape {arr.shape}."
        )
    prefix, suffix, loss, text = _resolve_framing(tokenizer, framing)
    actions = _action_ids(tokenizer, arr[None], id_map, text)
    rows = _examples(tokenizer, [prompt], actions, (prefix, suffix, loss), pad_id, padding_side, length)
    return {name: value[0] for name, value in rows.items()}


def training_batch(
    tokenizer,
    prompts,
    tokens,
    token_len=None,
    *,
    framing: Framing | tuple | None = None,
    id_map: IdMap = None,
    length: int | None = None,
    pad_id: int | None = None,
    padding_side: str = "right",
) -> dict:
    """A co-training batch from action ids already encoded (e.g. the stored ``action.tokens``).

    ``prompts`` is one prompt id sequence per row (or one shared 1-D prompt);
    ``tokens`` the rows' action ids as the tokenizer wrote them: a padded
    (B, L) array with ``token_len`` (B,), or a list of id sequences. Nothing is
    encoded again. Every row is laid out exactly as ``build_batch`` lays out a
    candidate and ``training_example`` a chunk (the same code); rows are padded
    to the longest, or to ``length``. A row of zero action ids (masked at
    encode time) stays in the batch with every label -100.

    Returns (B, L) int64 numpy arrays ``input_ids``, ``attention_mask``,
    ``position_ids`` and ``labels`` (-100 outside the scored tokens).

    >>> import numpy as np, advtok
    >>> tok = advtok.fit(np.random.default_rng(0).normal(size=(64, 4, 2)), scheme="bins", bins=16)
    >>> ids, n = tok.encode_padded(np.zeros((2, 4, 2)))
    >>> b = training_batch(tok, [[1, 2, 3], [4]], ids, n, pad_id=0)
    >>> b["input_ids"].shape, (b["labels"] != -100).sum(axis=1).tolist()
    ((2, 11), [8, 8])
    """
    if token_len is None:
        flat, lengths = ragged.concat([np.asarray(t, dtype=np.int64).reshape(-1) for t in tokens])
    else:
        arr = np.asarray(tokens)
        lengths = np.asarray(token_len, dtype=np.int64).reshape(-1)
        if arr.ndim != 2 or arr.shape[0] != lengths.size or (lengths < 0).any() or (lengths > arr.shape[1]).any():
            raise ShapeError(
                f"tokens must be a padded (B, L) array with B lengths in 0..L; got tokens of shape {arr.shape} "
                f"and {lengths.size} lengths (max {int(lengths.max()) if lengths.size else 'n/a'})."
            )
        flat = arr[np.arange(arr.shape[1]) < lengths[:, None]]
    B = len(lengths)
    shared = (isinstance(prompts, np.ndarray) and prompts.ndim == 1) or (
        isinstance(prompts, (list, tuple)) and all(isinstance(v, (int, np.integer)) for v in prompts))
    prompts = [_prompt_array(prompts)] * B if shared else [_prompt_array(p) for p in prompts]
    if len(prompts) != B:
        raise ShapeError(f"{len(prompts)} prompts for {B} rows of action tokens; give one prompt per row.")
    pieces = _resolve_framing(tokenizer, framing)
    _check_id_space(tokenizer, id_map, pieces[3])
    actions = (_map_ids(flat, id_map), lengths)
    return _examples(tokenizer, prompts, actions, pieces[:3], pad_id, padding_side, length, allow_empty=True)


def _examples(tokenizer, prompts, actions, framing, pad_id, padding_side, length, allow_empty=False) -> dict:
    """Rows with their own prompts, laid out by ``_layout`` (rows sharing a prompt in one call)."""
    prefix, suffix, loss = framing
    pad = _pad_id(tokenizer, pad_id)
    flat, act_len = actions
    seq = np.fromiter((len(p) for p in prompts), np.int64, len(prompts)) + len(prefix) + act_len + len(suffix)
    need = int(seq.max()) if len(seq) else 0
    if length is not None and length < need:
        raise AdvtokError(
            f"The example needs {need} tokens but length={length}; raise length (nothing is truncated)."
        )
    L = need if length is None else int(length)
    B = len(act_len)
    out = {name: np.empty((B, L), np.int64) for name in ("input_ids", "attention_mask", "position_ids", "labels")}
    groups: dict = {}
    for i, p in enumerate(prompts):
        groups.setdefault(p.tobytes(), []).append(i)
    for rows in groups.values():
        idx = np.asarray(rows)
        ids = flat[ragged.positions(act_len, idx)]  # the group's action ids, row after row
        lay = _layout(prompts[rows[0]], prefix, (ids, act_len[idx]), suffix, loss, pad, padding_side,
                      length=L, allow_empty=allow_empty)
        for name in ("input_ids", "attention_mask", "position_ids"):
            out[name][idx] = lay[name]
        labels = np.where(lay["loss_mask"], lay["input_ids"], -100)
        labels[act_len[idx] == 0] = -100  # a masked chunk: neither its actions nor its framing are learned
        out["labels"][idx] = labels
    return out


# ---------------------------------------------------------------------------
# Scoring.


def _is_torch(x) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


_BLOCK = 16  # rows of V logits per step: a block stays in cache between max, exp and sum


def _logprobs_numpy(arr: np.ndarray, rows, cols, targets) -> np.ndarray:
    """log softmax(arr[r, c])[t] for each (r, c, t), float64, in cache-sized blocks.

    Each block is shifted by its max and exponentiated in place in the logits'
    own precision (float32 stays float32, which numpy's exp vectorises), and
    summed in float64.
    """
    out = np.empty(len(rows), dtype=np.float64)
    work = arr.dtype if arr.dtype in (np.float32, np.float64) else np.float32
    for i in range(0, len(rows), _BLOCK):
        r, c, t = rows[i : i + _BLOCK], cols[i : i + _BLOCK], targets[i : i + _BLOCK]
        y = arr[r, c].astype(work, copy=False)  # advanced indexing copies: ours to overwrite
        mx = y.max(axis=-1, keepdims=True)
        picked = y[np.arange(len(t)), t].astype(np.float64) - mx[:, 0]
        y -= mx
        np.exp(y, out=y)
        out[i : i + _BLOCK] = picked - np.log(y.sum(axis=-1, dtype=np.float64))
    return out


def _logprobs_torch(logits, rows, cols, targets) -> np.ndarray:
    import torch

    with torch.no_grad():
        if logits.device.type == "cpu" and logits.dtype in (torch.float32, torch.float64):
            return _logprobs_numpy(logits.detach().numpy(), rows, cols, targets)
        dev = logits.device
        out = []
        for i in range(0, len(rows), _BLOCK):
            r = torch.as_tensor(rows[i : i + _BLOCK], device=dev)
            c = torch.as_tensor(cols[i : i + _BLOCK], device=dev)
            t = torch.as_tensor(targets[i : i + _BLOCK], device=dev)
            y = logits[r, c]
            if y.dtype not in (torch.float32, torch.float64):
                y = y.float()  # half precision: reduce in float32
            lse = torch.logsumexp(y, dim=-1).double()
            out.append((y.gather(1, t[:, None])[:, 0].double() - lse).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0)


def _nll_sums(logits, rows, pred_cols, targets, M: int) -> np.ndarray:
    """Sum over (rows, pred_cols) positions of -log softmax(logits[r, c])[target], per row.

    Only the K needed positions are read, so the log-softmax costs K*V, not M*L*V.
    """
    V = int(logits.shape[-1])
    if targets.size and int(targets.max()) >= V:
        raise AdvtokError(
            f"A scored token id ({int(targets.max())}) is outside the logits' vocabulary of {V}: "
            f"the model's vocab is smaller than the tokenizer's id space. Use a model whose vocab covers "
            f"tokenizer.vocab_size, or an id_map that lands inside it."
        )
    if _is_torch(logits):
        lp = _logprobs_torch(logits, rows, pred_cols, targets)
    else:
        lp = _logprobs_numpy(np.asarray(logits), rows, pred_cols, targets)
    return np.bincount(rows, weights=-lp, minlength=M)


def scores(logits, batch: VerifyBatch, *, log: bool = False) -> np.ndarray:
    """Perplexity-style score C per candidate, float64 (M,); lower is better.

    ``logits`` (M, L, V) come from one forward pass over ``batch`` (numpy or
    torch, any float dtype). Position j's logits predict token j+1, and only
    ``batch.loss_mask`` tokens count: ``C = exp(mean of -log p(t))``. Logits of
    only the last ``n >= batch.logits_to_keep`` positions (transformers'
    ``logits_to_keep``) are accepted too. Non-finite logits give NaN, which
    ``select`` ranks last. ``log=True`` returns ``log C`` (the mean negative
    log-likelihood, what a causal LM's loss reports), which ranks the same and
    never overflows (C is inf once the mean NLL passes ~709).

    >>> import numpy as np, advtok
    >>> tok = advtok.fit(np.random.default_rng(0).normal(size=(64, 4, 2)), scheme="bins", bins=16)
    >>> b = build_batch(tok, [1, 2, 3], np.zeros((2, 4, 2)), pad_id=0)
    >>> scores(np.zeros((2, b.input_ids.shape[1], 16)), b).round(6).tolist()  # uniform over 16 ids
    [16.0, 16.0]
    """
    if batch._loss_rows is None:
        raise AdvtokError("scores needs a VerifyBatch made by build_batch.")
    shape = tuple(logits.shape)
    M, L = batch.input_ids.shape
    if len(shape) != 3 or shape[0] != M or shape[1] > L or shape[1] < batch.logits_to_keep:
        raise ShapeError(
            f"logits must have shape (M={M}, n, V) with {batch.logits_to_keep} <= n <= L={L} "
            f"(position j's logits predict token j+1); got {shape}. Pass the model's full logits for "
            f"batch.input_ids, or logits_to_keep=batch.logits_to_keep."
        )
    offset = L - shape[1]
    rows, cols = batch._loss_rows, batch._loss_cols
    targets = batch.input_ids[rows, cols]
    nll = _nll_sums(logits, rows, cols - 1 - offset, targets, M)
    return _finish(nll, batch, log)


def _finish(nll_sums: np.ndarray, batch: VerifyBatch, log: bool) -> np.ndarray:
    mean = nll_sums / batch.lengths
    if log:
        return mean
    with np.errstate(over="ignore"):
        return np.exp(mean)


def select(scores, k: int = 1, *, batch: VerifyBatch | None = None) -> int:
    """Index of the k-th best candidate (k = 1: the lowest score).

    Ranking is by score, NaN last. Exact ties go to the candidate whose scored
    token ids are lexicographically smallest when ``batch`` is given (so the
    choice does not depend on batch order), else to the lower index.

    >>> select([3.0, 1.0, 2.0]), select([3.0, 1.0, 2.0], k=2)
    (1, 2)
    """
    s = np.asarray(scores.detach().cpu().numpy() if _is_torch(scores) else scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ShapeError(f"scores must be a non-empty 1-D array of M scores; got shape {s.shape}.")
    k = int(k)
    if not 1 <= k <= s.size:
        raise AdvtokError(f"k must be between 1 and M={s.size}; got {k}.")
    if batch is not None and batch.num_candidates != s.size:
        raise ShapeError(f"batch holds {batch.num_candidates} candidates but scores has {s.size}.")
    nan = np.isnan(s)
    keyed = np.where(nan, np.inf, s)
    tie = [tuple(batch.scored_ids(m).tolist()) if batch is not None else () for m in range(s.size)]
    order = sorted(range(s.size), key=lambda m: (bool(nan[m]), keyed[m], tie[m], m))
    return int(order[k - 1])


# ---------------------------------------------------------------------------
# Shared-prefix path.


def _call_with_cache(model, cache, **kwargs):
    params = inspect.signature(model.forward).parameters
    name = "cache" if "cache" in params else "past_key_values"
    return model(**{name: cache}, **kwargs)


def _keep_kwargs(model, n: int) -> dict:
    """Ask for the last ``n`` positions' logits only, under whichever name this model knows."""
    params = inspect.signature(model.forward).parameters
    for name in ("logits_to_keep", "num_logits_to_keep"):
        if name in params:
            return {name: int(n)}
    return {}


def _output_cache(out):
    fields = getattr(out, "__dataclass_fields__", {})
    return out.cache if "cache" in fields else out.past_key_values


def _repeat_cache(cache, M: int):
    if M == 1:
        return cache
    if hasattr(cache, "batch_repeat_interleave"):
        cache.batch_repeat_interleave(M)
        return cache
    # Legacy tuple-of-(key, value) caches.
    return tuple(tuple(t.repeat_interleave(M, dim=0) for t in layer) for layer in cache)


def _text_positions_after_images(model, first, positions):
    """The 3-D rotary positions of text that follows a prompt with images (the Qwen2-VL family).

    Image tokens take fewer positions than tokens, so text after them sits at
    ``column + rope_delta`` on all three axes; the model reports the delta of the
    prompt it just encoded.
    """
    delta = getattr(first, "rope_deltas", None)
    if delta is None:
        delta = getattr(getattr(model, "model", None), "rope_deltas", None)
    if delta is None:
        raise AdvtokError(
            f"shared_prefix_scores with images needs a model that reports its rotary position offset "
            f"(rope_deltas, as the Qwen2-VL family does); {type(model).__name__} does not. Score the full "
            f"batch instead: scores(model(**batch.model_inputs()).logits, batch).")
    text = positions + delta.reshape(-1)[0].to(positions.device)
    return text[None].expand(3, *text.shape)


def shared_prefix_scores(model, batch: VerifyBatch, *, log: bool = False) -> np.ndarray:
    """The same scores as ``scores(model(**batch.model_inputs()).logits, batch)``,
    running the shared prompt only once.

    The prompt goes through ``model`` once with ``use_cache=True``; its KV cache
    is repeated to M rows and every candidate's continuation (framing and action
    ids, right-padded) is scored against it. ``model`` is a transformers causal
    LM (anything taking ``input_ids``, ``attention_mask``, ``position_ids``, a
    KV cache and ``logits_to_keep``). Works for left- and right-padded batches.
    With a multimodal prompt the images go through the vision encoder once,
    with the prompt, not once per candidate.
    """
    torch = require("torch", "verify", "The shared-prefix verification path")
    M = batch.num_candidates
    P = batch.prompt_length
    if P == 0:
        raise AdvtokError("The shared-prefix path needs a non-empty prompt; use scores() on the full batch.")
    s0 = int(batch.starts[0])
    prompt = batch.input_ids[0, s0 : s0 + P]
    cont_len = batch.seq_lengths - P
    Lc = int(cont_len.max())
    cont = np.full((M, Lc), batch.pad_id, dtype=np.int64)
    cont_loss = np.zeros((M, Lc), dtype=bool)
    for m in range(M):
        s = int(batch.starts[m]) + P
        n = int(cont_len[m])
        cont[m, :n] = batch.input_ids[m, s : s + n]
        cont_loss[m, :n] = batch.loss_mask[m, s : s + n]
    col = np.arange(Lc)[None, :]
    cont_attn = (col < cont_len[:, None]).astype(np.int64)
    rows, cols = np.nonzero(cont_loss)
    targets = cont[rows, cols]
    at0 = cols == 0  # predicted by the prompt's last position
    # Continuation logits are needed from the first scored position's predecessor on.
    keep = Lc - (int(cols[~at0].min()) - 1) if (~at0).any() else 1
    device = next(model.parameters()).device
    extras = {name: torch.as_tensor(v, device=device) for name, v in batch.images.items()}
    for name, full in batch.token_types.items():  # the prompt's own entries (every row holds the same)
        extras[name] = torch.as_tensor(full[0, s0 : s0 + P][None], device=device)
    with torch.no_grad():
        first = model(input_ids=torch.as_tensor(prompt[None], device=device), use_cache=True,
                      **extras, **_keep_kwargs(model, 1))
        last = first.logits[:, -1]  # (1, V): predicts the first continuation token
        cache = _repeat_cache(_output_cache(first), M)
        attn = np.concatenate([np.ones((M, P), np.int64), cont_attn], axis=1)
        positions = torch.as_tensor(np.broadcast_to(P + col, (M, Lc)).copy(), device=device)
        if batch.images:
            positions = _text_positions_after_images(model, first, positions)
        out = _call_with_cache(
            model,
            cache,
            input_ids=torch.as_tensor(cont, device=device),
            attention_mask=torch.as_tensor(attn, device=device),
            position_ids=positions,
            use_cache=True,
            **_keep_kwargs(model, keep),
        )
        logits = out.logits  # (M, n, V): the last n continuation columns; column c predicts token c+1
        offset = Lc - int(logits.shape[1])
        nll = np.zeros(M, dtype=np.float64)
        if (~at0).any():
            nll += _nll_sums(logits, rows[~at0], cols[~at0] - 1 - offset, targets[~at0], M)
        if at0.any():
            stacked = last.expand(int(at0.sum()), -1)[:, None, :]  # (K0, 1, V)
            k0 = np.arange(int(at0.sum()))
            part = _nll_sums(stacked, k0, np.zeros_like(k0), targets[at0], len(k0))
            nll += np.bincount(rows[at0], weights=part, minlength=M)
    return _finish(nll, batch, log)


# ---------------------------------------------------------------------------
# The whole verification step.


@dataclass(eq=False)
class Verifier:
    """A model, a tokenizer and a framing: draft chunks in, the chosen one's index out.

    ``choose(prompt, drafts)`` lays the M drafts out after the prompt (ids, or
    a multimodal processor output), scores them with one forward pass, and
    returns ``(index, scores)``: the index of the lowest score (ties broken as
    ``select`` does) and every candidate's C. ``shared_prefix=True`` runs the
    prompt (and its images) once and repeats its KV cache; otherwise the full
    batch goes through the model. Both give the same scores.

    Example::

        verifier = Verifier(model, tok, Framing.openpi())
        best, C = verifier.choose(prompt_ids, drafts)    # drafts (M, H, D)
        action = drafts[best]
    """

    model: Any
    tokenizer: Any
    framing: Union[Framing, tuple, None] = None
    _: KW_ONLY
    id_map: IdMap = None
    pad_id: Union[int, None] = None
    padding_side: str = "right"
    shared_prefix: bool = True

    def batch(self, prompt, drafts) -> VerifyBatch:
        """The verification batch of these drafts (``build_batch`` with this verifier's settings)."""
        return build_batch(self.tokenizer, prompt, drafts, self.pad_id, framing=self.framing,
                           padding_side=self.padding_side, id_map=self.id_map)

    def scores(self, prompt, drafts, *, log: bool = False) -> np.ndarray:
        """C per draft, float64 (M,); lower is better."""
        return self._scores(self.batch(prompt, drafts), log)

    def _scores(self, batch: VerifyBatch, log: bool) -> np.ndarray:
        if self.shared_prefix:
            return shared_prefix_scores(self.model, batch, log=log)
        torch = require("torch", "verify", "Scoring with a torch model")
        device = next(self.model.parameters()).device
        with torch.no_grad():
            logits = self.model(**batch.model_inputs(device), **_keep_kwargs(self.model, batch.logits_to_keep)).logits
        return scores(logits, batch, log=log)

    def choose(self, prompt, drafts, k: int = 1) -> tuple[int, np.ndarray]:
        """(index of the k-th best draft, the scores C of all drafts)."""
        batch = self.batch(prompt, drafts)
        c = self._scores(batch, False)
        return select(c, k, batch=batch), c
