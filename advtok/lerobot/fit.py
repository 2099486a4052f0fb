"""Fit a tokenizer on a LeRobot dataset: ``advtok fit-bpe`` as a library call.

>>> result = fit_dataset("fixtures/tiny-lerobot", "/tmp/tiny-tok", horizon=10)   # doctest: +SKIP
>>> result.tokens_per_chunk["mean"] > 0                                         # doctest: +SKIP
True
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from advtok.atomic import check_disjoint, prepare
from advtok.errors import DatasetError
from advtok.lerobot.chunks import full_window_starts, horizon_steps
from advtok.lerobot.reader import open_dataset, read_actions
from advtok.lerobot.stats import (NORMALIZATIONS, clip_policy, dataset_statistics, file_summary,
                                  scheme_default_normalization, statistics_normalizer)

# Written next to the tokenizer's own files; encode reads the action key from it.
FIT_INFO = "advtok_dataset_fit.json"

Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass
class FitResult:
    """What ``fit_dataset`` did; ``to_json()`` is what ``advtok fit-bpe --json`` prints."""

    tokenizer_dir: str
    dataset: str
    scheme: str
    horizon: int
    action_dim: int
    action_key: str
    normalization: str | None
    frames: int
    episodes: int
    windows_available: int
    chunks_fitted: int
    vocab_size: int
    pad_id: int
    tokens_per_chunk: dict
    roundtrip: dict
    clipped: dict
    bound: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def _noop(stage: str, done: int, total: int) -> None:
    pass


def fit_dataset(
    dataset: str | os.PathLike,
    out: str | os.PathLike,
    *,
    scheme: str = "fast",
    horizon: int | None = None,
    horizon_seconds: float | None = None,
    normalization: str | None = "auto",
    scale: float | None = None,
    vocab_size: int | None = None,
    bins: int | None = None,
    vla0_max: int | None = None,
    vlm_tokenizer: str | None = None,
    compat: str | None = None,
    action_key: str = "action",
    stride: int = 1,
    max_chunks: int | None = 200_000,
    seed: int = 0,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> FitResult:
    """Fit normalization and code on a dataset's full action windows and save the artifact.

    Normalization statistics come from all frames (not lerobot's averaged
    per-episode quantiles); the code is fitted on full H-step windows only,
    every ``stride``-th start, at most ``max_chunks`` of them (an even random
    sample, fixed by ``seed``). The summary's token counts and round-trip errors
    are measured on every fitted chunk, against the chunks before any clipping.
    Code parameters left at None take ``advtok.fit``'s defaults; one that the
    scheme does not use is refused before anything is read.
    """
    import advtok
    from advtok.tokenizer import check_fit_params

    progress = progress or _noop
    code_params = dict(scale=scale, vocab_size=vocab_size, bins=bins, vla0_max=vla0_max, vlm_tokenizer=vlm_tokenizer)
    check_fit_params(scheme, compat, spell=lambda name: "--" + name.replace("_", "-"), **code_params)
    # Checked before any work: not the dataset, not inside it, not containing it; replaced only if advtok's own.
    out = prepare(out, kind="tokenizer", overwrite=overwrite, sources=[dataset], option="--out")
    src = open_dataset(dataset, action_key=action_key)
    check_disjoint(out, src.inputs, "--out")  # also the folders its symlinks lead to
    H = horizon_steps(horizon, horizon_seconds, src.fps)
    if normalization == "auto":
        normalization = scheme_default_normalization(scheme)
    if normalization in ("none", "None", ""):
        normalization = None
    if normalization is not None and normalization not in NORMALIZATIONS:
        raise DatasetError(f"--normalization {normalization!r} is not known; expected one of {list(NORMALIZATIONS)} or none.")
    if max_chunks is not None and max_chunks < 1:
        raise DatasetError(f"--max-chunks must be at least 1; got {max_chunks}.")

    def window_starts(f):  # made again when the file is read: every file's starts at once would cost 8 bytes a frame
        return full_window_starts([(e.start, e.stop) for e in f.episodes], H, stride)

    windows_per_file = [len(window_starts(f)) for f in src.files]
    available = int(sum(windows_per_file))
    if available == 0:
        longest = max((e.length for f in src.files for e in f.episodes), default=0)
        raise DatasetError(
            f"{src.root}: no episode has {H} frames (the longest has {longest}); fitting needs full windows. "
            "Pass a smaller --horizon."
        )
    keep = None
    if max_chunks is not None and available > max_chunks:
        keep = np.sort(np.random.default_rng(seed).choice(available, size=max_chunks, replace=False))

    # Pass 1 reads each file once: its mergeable summary, and the sampled windows (at most max_chunks of them).
    # Further passes (quantile, meanstd) read the action column again, one file at a time: memory stays bounded.
    summaries, chunk_parts, offset = [], [], 0
    for number, data_file in enumerate(src.files):
        actions = read_actions(src, data_file)
        starts = window_starts(data_file)
        summaries.append(file_summary(actions))
        if keep is not None:
            lo, hi = np.searchsorted(keep, [offset, offset + len(starts)])
            starts = starts[keep[lo:hi] - offset]
        offset += windows_per_file[number]
        if len(starts):
            chunk_parts.append(actions[starts[:, None] + np.arange(H)[None, :]])
        progress("read", number + 1, len(src.files))
    chunks = np.concatenate(chunk_parts)
    del chunk_parts, actions

    names = ((src.info.get("features") or {}).get(action_key) or {}).get("names")
    names = names if isinstance(names, list) and len(names) == src.action_dim and all(isinstance(n, str) for n in names) else None
    def reread(i: int) -> np.ndarray:  # each further pass shows as the "statistics" bar filling again
        actions = read_actions(src, src.files[i])
        progress("statistics", i + 1, len(src.files))
        return actions

    stats = dataset_statistics(reread, len(src.files), normalization, summaries)
    normalizer = statistics_normalizer(normalization, stats, names)

    progress("fit", 0, 1)
    tok = advtok.fit(chunks, scheme=scheme, normalization=normalizer, compat=compat, **code_params)
    progress("fit", 1, 1)

    # Every fitted chunk is evaluated: encoding them costs about what the fit's own pass over them did.
    with warnings.catch_warnings():  # clipping is counted below and reported, not warned per call
        warnings.simplefilter("ignore")
        ids = tok.encode(chunks)
    lengths = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
    decoded = tok.decode(ids)
    # Against the chunks as they were, before any clipping: what clipping took away counts as error.
    err_raw = np.abs(decoded - chunks)
    bound = dict(getattr(tok, "bound", {}) or {})
    err_norm = normalized_error(tok, decoded, chunks, bound.get("kind"))
    clips = tok.clip_counts(chunks)
    progress("evaluate", 1, 1)

    tok.save(out, overwrite, sources=src.inputs, extra={FIT_INFO: {
        "dataset": str(src.root), "codebase_version": src.version, "action_key": action_key,
        "horizon": H, "fps": src.fps, "stride": stride, "max_chunks": max_chunks,
        "chunks_fitted": int(len(chunks)), "windows_available": available, "normalization": normalization,
    }})

    norm_clips = np.asarray(clips.get("normalization", np.zeros(src.action_dim)), dtype=np.int64)
    return FitResult(
        tokenizer_dir=str(out), dataset=str(src.root), scheme=tok.scheme, horizon=H,
        action_dim=src.action_dim, action_key=action_key, normalization=normalization,
        frames=src.total_frames, episodes=src.total_episodes, windows_available=available,
        chunks_fitted=int(len(chunks)), vocab_size=int(tok.vocab_size), pad_id=int(tok.pad_id),
        tokens_per_chunk={
            "mean": float(lengths.mean()), "median": float(np.median(lengths)),
            "min": int(lengths.min()), "max": int(lengths.max()), "evaluated_chunks": int(len(chunks)),
        },
        roundtrip={
            "evaluated_chunks": int(len(chunks)),
            "max_abs_error": float(err_raw.max()), "mean_abs_error": float(err_raw.mean()),
            "max_error_normalized": float(np.nanmax(err_norm)),
            "metric_normalized": bound.get("kind", "max_abs"),
            "max_abs_error_per_dim": err_raw.max(axis=(0, 1)).tolist(),
        },
        clipped={
            "policy": clip_policy(tok),
            "normalization_per_dim": norm_clips.tolist(),
            "normalization_total": int(norm_clips.sum()),
            "code_range": int(clips.get("code_range", 0)),
            "values": int(chunks.size),
        },
        bound=bound,
        warnings=list(src.warnings),
    )


def normalized_error(tok, decoded: np.ndarray, chunks: np.ndarray, kind: str | None) -> np.ndarray:
    """Per chunk (FAST: L2 norm) or per value round-trip error in normalized units, against the
    unclipped original: a chunk that lost values to clipping shows that loss."""
    n = tok.normalizer
    if n is None:
        diff = np.asarray(decoded, dtype=np.float64) - chunks
    else:
        n = n.with_clip(False)
        diff = n.normalize(decoded) - n.normalize(chunks)
    if kind == "l2_per_chunk":  # FAST's bound is on each chunk's L2 norm
        return np.sqrt((diff**2).sum(axis=(1, 2)))
    return np.abs(diff)
