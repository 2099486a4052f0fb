"""advtok: action tokenizers for vision-language-action models.

Four codes behind one interface: Action Bins, FAST, VLA-0 and Textual FAST.

>>> import numpy as np, advtok
>>> chunks = np.random.default_rng(0).normal(size=(256, 10, 4)).cumsum(axis=1)
>>> tok = advtok.fit(chunks, scheme="fast", normalization="minmax", scale=10.0, vocab_size=512)
>>> ids = tok.encode(chunks[:4])
>>> tok.decode(ids).shape
(4, 10, 4)
"""

__version__ = "0.1.0"

import importlib

from advtok.errors import AdvtokError, DecodeError

__all__ = ["fit", "load", "Tokenizer", "Normalizer", "AdvtokError", "DecodeError", "load_vlm_tokenizer", "SCHEMES"]

# The rest of the public names import numpy, scipy and tokenizers, which take most of a second; they
# are imported on first use, so that `advtok --help` and `from advtok.errors import ...` stay fast.
_LAZY = {"fit": "advtok.tokenizer", "load": "advtok.tokenizer", "Tokenizer": "advtok.tokenizer",
         "SCHEMES": "advtok.codes", "Normalizer": "advtok.stages", "load_vlm_tokenizer": "advtok.vlm"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'advtok' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
