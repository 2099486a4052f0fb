"""Normalization statistics computed from the frames themselves.

lerobot's dataset-level ``q01``/``q99`` average the per-episode quantiles, which
is not a quantile of the data (NOTES section 4). advtok fits its
``Normalizer`` on the action frames directly instead.

>>> import numpy as np
>>> norm = frame_normalizer(np.linspace(0, 1, 101)[:, None], "quantile")   # doctest: +SKIP
"""

from __future__ import annotations

import numpy as np

NORMALIZATIONS = ("quantile", "minmax", "meanstd")


def scheme_default_normalization(scheme: str) -> str:
    """VLA-0 is defined on min/max; the other codes on the 1st/99th percentiles."""
    return "minmax" if scheme == "vla0" else "quantile"


def frame_normalizer(frames: np.ndarray, mode: str | None, names=None):
    """An ``advtok.Normalizer`` fitted on frames (F, D), or None for ``mode=None``."""
    if mode is None:
        return None
    import advtok

    try:
        return advtok.Normalizer.fit(frames, mode=mode, names=names)
    except TypeError:  # a core without the names argument
        return advtok.Normalizer.fit(frames, mode=mode)
