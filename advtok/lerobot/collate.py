"""Co-training batches from a dataset that ``advtok encode`` wrote, as a DataLoader ``collate_fn``.

Items come from lerobot's ``LeRobotDataset`` (or anything giving the same
dict per frame): the task text, the stored ``action.tokens`` and
``action.token_len``. The task text becomes the prompt through the VLM
tokenizer; the stored tokens are used as they are (nothing is encoded
again). Rows are laid out by ``advtok.verify.training_batch``, the code that
lays out verification candidates, so a model's loss on a row is the
``log C`` that ``advtok.verify.scores`` gives the same chunk.

torch is imported on the first call, not with the module.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

import advtok
from advtok.errors import AdvtokError, require
from advtok.lerobot.layouts import TOKEN_LEN_COLUMN, TOKENIZER_DIR, TOKENS_COLUMN
from advtok.verify import Framing, IdMap, training_batch
from advtok.vlm import load_vlm_tokenizer

__all__ = ["CoTrainingCollate"]

OUTPUTS = ("input_ids", "attention_mask", "labels", "position_ids")


class CoTrainingCollate:
    """``collate_fn`` turning LeRobotDataset items into ``input_ids``, ``attention_mask``,
    ``labels`` and ``position_ids`` (torch int64, (B, L)).

    - ``tokenizer``: the advtok tokenizer that wrote the tokens (a ``Tokenizer``,
      its folder, or the encoded dataset's root, whose ``meta/advtok_tokenizer``
      is used).
    - ``prompt``: a format string over the item's fields (default
      ``"{task}\\n"``), or a function of the item returning text or ids.
      Text is encoded with ``vlm`` (default: the tokenizer's own VLM tokenizer).
    - ``framing``, ``id_map``, ``pad_id``, ``padding_side``, ``length``: as in
      ``advtok.verify.build_batch``; ``length`` pads every batch to a fixed L.

    It is picklable (for DataLoader workers under any start method) when
    ``prompt`` and ``id_map`` are (a format string, an int offset, or
    module-level functions).

    Example::

        ds = LeRobotDataset(repo_id, root=encoded_root)
        collate = CoTrainingCollate(encoded_root, framing=Framing.openpi())
        loader = DataLoader(ds, batch_size=32, num_workers=2, collate_fn=collate)
        loss = model(**next(iter(loader))).loss
    """

    def __init__(self, tokenizer, *, framing: Framing | tuple | None = None, prompt: Any = "{task}\n",
                 vlm=None, id_map: IdMap = None, pad_id: int | None = None, padding_side: str = "right",
                 length: int | None = None, tokens_key: str = TOKENS_COLUMN, length_key: str = TOKEN_LEN_COLUMN):
        self.tokenizer = tokenizer_of(tokenizer)
        self.framing = framing
        self.prompt = prompt
        self.vlm = _vlm(vlm) if vlm is not None else getattr(self.tokenizer, "vlm", None)
        self.id_map = id_map
        self.pad_id = pad_id
        self.padding_side = padding_side
        self.length = length
        self.tokens_key = tokens_key
        self.length_key = length_key
        self._prompt_ids: dict = {}

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_prompt_ids"] = {}  # a cache, rebuilt in each worker
        return state

    def arrays(self, items: Sequence[Mapping]) -> dict:
        """The batch as numpy arrays (what ``__call__`` turns into torch tensors)."""
        if not items:
            raise AdvtokError("the collate function got an empty list of items; a batch needs at least one.")
        tokens, lengths = [], []
        for n, item in enumerate(items):
            for key in (self.tokens_key, self.length_key):
                if key not in item:
                    raise AdvtokError(
                        f"item {n} has no {key!r} (its keys: {', '.join(sorted(map(str, item)))}); the collate "
                        f"function reads the token columns that `advtok encode` writes. Load the encoded dataset, "
                        f"or name the columns with tokens_key= / length_key=.")
            tokens.append(as_numpy(item[self.tokens_key]).reshape(-1))
            lengths.append(int(as_numpy(item[self.length_key]).reshape(-1)[0]))
        width = max(len(t) for t in tokens)
        padded = np.zeros((len(tokens), width), dtype=np.int64)
        for i, t in enumerate(tokens):
            padded[i, : len(t)] = t
        return training_batch(self.tokenizer, [self._prompt_of(item) for item in items], padded, lengths,
                              framing=self.framing, id_map=self.id_map, length=self.length,
                              pad_id=self.pad_id, padding_side=self.padding_side)

    def __call__(self, items: Sequence[Mapping]) -> dict:
        torch = require("torch", "verify", "Co-training batches as torch tensors")
        return {name: torch.from_numpy(value) for name, value in self.arrays(items).items() if name in OUTPUTS}

    def _prompt_of(self, item: Mapping) -> np.ndarray:
        if callable(self.prompt):
            value = self.prompt(item)
        else:
            try:
                value = self.prompt.format(**{str(k): v for k, v in item.items()})
            except KeyError as exc:
                raise AdvtokError(
                    f"the prompt {self.prompt!r} names the field {exc.args[0]!r}, which the item lacks (its keys: "
                    f"{', '.join(sorted(map(str, item)))}). Use the item's field names, e.g. '{{task}}'.") from None
        if not isinstance(value, str):
            return np.asarray(value, dtype=np.int64)
        ids = self._prompt_ids.get(value)
        if ids is None:
            if self.vlm is None:
                raise AdvtokError(
                    f"the prompt is text, but this {self.tokenizer.scheme} tokenizer has no VLM tokenizer to encode "
                    f"it; pass vlm= (e.g. 'qwen2.5' or a tokenizer.json), or a prompt function returning ids.")
            ids = self._prompt_ids[value] = np.asarray(self.vlm.encode(value), dtype=np.int64)
        return ids


def as_numpy(value) -> np.ndarray:
    """A torch tensor (on any device) or array-like as a numpy array."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def tokenizer_of(value):
    """An advtok ``Tokenizer`` as it is; a tokenizer folder, or an encoded dataset's root, loaded."""
    if hasattr(value, "encode_flat"):
        return value
    path = Path(value)
    if (path / TOKENIZER_DIR).is_dir():
        path = path / TOKENIZER_DIR  # the encoded dataset's own copy
    return advtok.load(path)


def _vlm(value):
    return value if hasattr(value, "encode") else load_vlm_tokenizer(value)
