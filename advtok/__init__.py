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

from advtok.errors import AdvtokError, DecodeError
from advtok.stages import Normalizer
from advtok.tokenizer import SCHEMES, Tokenizer, fit, load
from advtok.vlm import load_vlm_tokenizer

__all__ = ["fit", "load", "Tokenizer", "Normalizer", "AdvtokError", "DecodeError", "load_vlm_tokenizer", "SCHEMES"]
