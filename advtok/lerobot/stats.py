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


def clip_policy(tok, short: bool = False) -> str:
    """What a tokenizer does with values beyond its normalization's fitted range, in a line (or, with
    ``short``, in a table cell).

    Summaries (fit-bpe, report) lead with it: bins and vla0 clip there, FAST keeps them.
    """
    n = getattr(tok, "normalizer", None)
    if n is None:
        return "raw input" if short else "no normalization: the code sees the raw values"
    if not getattr(n, "clip", True):
        return "kept" if short else n.range_policy + " (encoded beyond +-1)"
    why = "finite grid" if tok.scheme in ("bins", "vla0") else "saved before advtok kept them"
    return f"clipped ({why})" if short else n.range_policy + f" ({why})"
