"""An advtok tokenizer as a lerobot processor step.

``AdvtokActionTokenizerStep`` is registered in lerobot's ``ProcessorStepRegistry``
as ``"advtok_action_tokenizer"``. In a lerobot processor pipeline it puts each
transition's action tokens into the complementary data, under lerobot's own
keys: ``action.tokens`` (B, max_action_tokens) int64, padded with the
tokenizer's pad id, and ``action.token_mask`` (B, max_action_tokens) bool. It
also adds ``action.token_valid`` (B,): False for a chunk that could not be
encoded (NaN or inf, say), whose mask row is all False. The tokens are
``Tokenizer.encode``'s, so they equal what ``advtok encode`` writes. When the
transition already carries stored tokens (``action.tokens`` and
``action.token_len`` from an encoded dataset; ``batch_to_transition`` below
keeps them), those are used and nothing is encoded.

The fitted tokenizer travels in the step's state, so the pipeline's own
``save_pretrained`` / ``from_pretrained`` round-trip it with no path to keep
valid. Import this module before ``from_pretrained`` so that the registry knows
the step.

The tokenizer normalizes raw actions itself: put this step before lerobot's
normalizer, or fit the tokenizer with ``normalization=None`` on normalized
actions.

This is the one advtok module that imports lerobot (and torch).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.processor.converters import batch_to_transition as _lerobot_batch_to_transition
from lerobot.processor.core import EnvTransition, TransitionKey
from lerobot.processor.pipeline import ProcessorStep, ProcessorStepRegistry

import advtok
from advtok.errors import AdvtokError, ArtifactError
from advtok.lerobot.collate import as_numpy, tokenizer_of
from advtok.lerobot.layouts import TOKEN_LEN_COLUMN, TOKENS_COLUMN

__all__ = ["AdvtokActionTokenizerStep", "batch_to_transition", "REGISTRY_NAME"]

REGISTRY_NAME = "advtok_action_tokenizer"
TOKEN_MASK = "action.token_mask"  # lerobot's ACTION_TOKEN_MASK
TOKEN_VALID = "action.token_valid"
_STATE_PREFIX = "advtok_tokenizer/"


def batch_to_transition(batch: dict) -> EnvTransition:
    """lerobot's ``batch_to_transition``, keeping an encoded dataset's stored token columns.

    lerobot's converter drops keys it does not know; pass this one as the
    pipeline's ``to_transition`` so that the step can use the stored tokens.
    """
    transition = _lerobot_batch_to_transition(batch)
    stored = {k: batch[k] for k in (TOKENS_COLUMN, TOKEN_LEN_COLUMN) if k in batch}
    if stored:
        transition[TransitionKey.COMPLEMENTARY_DATA] = {**(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}),
                                                       **stored}
    return transition


@ProcessorStepRegistry.register(name=REGISTRY_NAME)
@dataclass
class AdvtokActionTokenizerStep(ProcessorStep):
    """Actions -> advtok action tokens and masks, inside a lerobot pipeline.

    - ``tokenizer``: an advtok ``Tokenizer``, its folder, or an encoded
      dataset's root (its ``meta/advtok_tokenizer``). Left None when the
      pipeline's ``from_pretrained`` builds the step: the tokenizer then comes
      from the saved state.
    - ``max_action_tokens``: the padded width. A chunk needing more raises (no
      silent truncation).
    - ``pad_id``: default the tokenizer's ``pad_id``.
    - ``use_stored_tokens``: take ``action.tokens`` / ``action.token_len``
      from the complementary data when present.

    Example::

        step = AdvtokActionTokenizerStep(tokenizer="tok/", max_action_tokens=64)
        pipe = DataProcessorPipeline([step], to_transition=batch_to_transition)
        out = pipe({"action": actions})            # out["action.tokens"], out["action.token_mask"]
        pipe.save_pretrained("proc/")              # the tokenizer is saved with it
    """

    tokenizer: Any = None
    max_action_tokens: int = 256
    pad_id: int | None = None
    use_stored_tokens: bool = True
    _tok: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.tokenizer is not None:
            self._tok = tokenizer_of(self.tokenizer)
        if not isinstance(self.max_action_tokens, int) or self.max_action_tokens < 1:
            raise AdvtokError(f"max_action_tokens must be a positive integer; got {self.max_action_tokens!r}")

    # -- lerobot's step interface ------------------------------------------------------
    def __call__(self, transition: EnvTransition) -> EnvTransition:
        self._current_transition = transition.copy()
        new = self._current_transition
        comp = dict(new.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        action = new.get(TransitionKey.ACTION)
        if self.use_stored_tokens and TOKENS_COLUMN in comp and TOKEN_LEN_COLUMN in comp:
            tokens, mask, valid = self._from_stored(comp[TOKENS_COLUMN], comp[TOKEN_LEN_COLUMN])
            device = comp[TOKENS_COLUMN].device if isinstance(comp[TOKENS_COLUMN], torch.Tensor) else None
        elif action is None:
            return new  # inference: no action to tokenize
        else:
            tokens, mask, valid = self.tokenize(action)
            device = action.device if isinstance(action, torch.Tensor) else None
        comp[TOKENS_COLUMN] = torch.as_tensor(tokens, device=device)
        comp[TOKEN_MASK] = torch.as_tensor(mask, device=device)
        comp[TOKEN_VALID] = torch.as_tensor(valid, device=device)
        new[TransitionKey.COMPLEMENTARY_DATA] = comp
        return new

    def get_config(self) -> dict[str, Any]:
        return {"max_action_tokens": self.max_action_tokens, "pad_id": self.pad_id,
                "use_stored_tokens": self.use_stored_tokens}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The tokenizer's artifact files, as uint8 tensors (what the pipeline saves as safetensors)."""
        tok = self._tokenizer()
        with tempfile.TemporaryDirectory() as tmp:
            folder = tok.save(Path(tmp) / "tok")
            return {_STATE_PREFIX + p.name: torch.frombuffer(bytearray(p.read_bytes()), dtype=torch.uint8)
                    for p in sorted(folder.iterdir()) if p.is_file()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        files = {k[len(_STATE_PREFIX):]: v for k, v in state.items() if k.startswith(_STATE_PREFIX)}
        if not files:
            raise ArtifactError(f"the saved state of {REGISTRY_NAME} holds no tokenizer files (keys: "
                                f"{', '.join(sorted(state)) or 'none'}); save the pipeline again with advtok's step")
        with tempfile.TemporaryDirectory() as tmp:
            for name, data in files.items():
                (Path(tmp) / Path(name).name).write_bytes(data.numpy().tobytes())
            self._tok = advtok.load(tmp)

    def transform_features(self, features):
        return features  # the tokens go to the complementary data, as lerobot's own action tokenizer does

    # -- the work ----------------------------------------------------------------------
    def _tokenizer(self):
        if self._tok is None:
            raise AdvtokError(f"{REGISTRY_NAME} has no tokenizer: pass tokenizer= (a folder or an advtok Tokenizer), "
                              "or load the step with its pipeline's from_pretrained, which restores it")
        return self._tok

    def _pad(self) -> int:
        return int(self._tokenizer().pad_id if self.pad_id is None else self.pad_id)

    def tokenize(self, action) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actions (B, H, D) or (H, D) -> (tokens (B, W) int64, mask (B, W) bool, valid (B,) bool)."""
        x = as_numpy(action)
        single = x.ndim == 2
        ids, lengths, valid = self._tokenizer().encode_padded(x[None] if single else x, pad_id=self._pad(),
                                                              on_error="mask")
        return self._fixed(ids, lengths, valid, single)

    def _from_stored(self, tokens, token_len):
        t, n = as_numpy(tokens), as_numpy(token_len)
        single = t.ndim == 1
        t = t[None] if single else t
        n = n.reshape(len(t), -1)[:, 0].astype(np.int64)
        return self._fixed(t, n, n > 0, single)

    def _fixed(self, ids: np.ndarray, lengths: np.ndarray, valid: np.ndarray, single: bool):
        """(tokens, mask, valid) at the step's width; for a ``single`` chunk, without the batch axis."""
        width = self.max_action_tokens
        if len(lengths) and int(lengths.max()) > width:
            i = int(np.argmax(lengths))
            raise AdvtokError(f"chunk {i} has {int(lengths[i])} action tokens, more than max_action_tokens={width}; "
                              "raise max_action_tokens (nothing is truncated)")
        cols = np.arange(width)
        mask = cols < lengths[:, None]
        tokens = np.full((len(lengths), width), self._pad(), dtype=np.int64)
        k = min(width, ids.shape[1]) if ids.ndim == 2 else 0
        tokens[:, :k] = np.where(mask[:, :k], ids[:, :k], self._pad())
        out = tokens, mask, np.asarray(valid, dtype=bool)
        return tuple(a[0] for a in out) if single else out

