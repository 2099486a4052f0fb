"""LeRobot datasets: read them, fit a tokenizer on them, write copies with token columns.

Needs the ``lerobot`` extra (pyarrow): ``pip install 'advtok[lerobot]'``.

>>> import advtok.lerobot as alr                                    # doctest: +SKIP
>>> fit = alr.fit_dataset("fixtures/tiny-lerobot", "/tmp/tok", horizon=10)   # doctest: +SKIP
>>> enc = alr.encode_dataset("fixtures/tiny-lerobot", "/tmp/tok", "/tmp/tiny-tokens")  # doctest: +SKIP
"""

from __future__ import annotations

from advtok.lerobot.chunks import chunk_index, delta_timestamps, full_window_starts, horizon_steps
from advtok.lerobot.layouts import (
    ADVTOK_META,
    LAYOUTS,
    PAD_STEPS_COLUMN,
    TOKEN_LEN_COLUMN,
    TOKENIZER_DIR,
    TOKENS_COLUMN,
    Layout,
)
from advtok.lerobot.reader import DatasetWarning, LeRobotSource, open_dataset, read_actions

__all__ = [
    "ADVTOK_META",
    "LAYOUTS",
    "PAD_STEPS_COLUMN",
    "TOKEN_LEN_COLUMN",
    "TOKENIZER_DIR",
    "TOKENS_COLUMN",
    "DatasetWarning",
    "Layout",
    "LeRobotSource",
    "chunk_index",
    "delta_timestamps",
    "full_window_starts",
    "horizon_steps",
    "open_dataset",
    "read_actions",
]

from advtok.lerobot.fit import FitResult, fit_dataset  # noqa: E402
from advtok.lerobot.encode import EncodeResult, encode_dataset  # noqa: E402
from advtok.lerobot.filework import tokenize_file, tokenize_files, write_file  # noqa: E402

__all__ += ["EncodeResult", "FitResult", "encode_dataset", "fit_dataset", "tokenize_file", "tokenize_files", "write_file"]
