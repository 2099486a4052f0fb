"""Fit a tokenizer on a LeRobot dataset: ``advtok fit-bpe`` as a library call.

>>> result = fit_dataset("fixtures/tiny-lerobot", "/tmp/tiny-tok", horizon=10)   # doctest: +SKIP
>>> result.tokens_per_chunk["mean"] > 0                                         # doctest: +SKIP
True
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from advtok.atomic import check_disjoint, prepare
from advtok.errors import DatasetError
from advtok.lerobot import engines
from advtok.lerobot.chunks import full_window_starts, horizon_steps
from advtok.lerobot.reader import DataFile, feature_names, open_dataset, read_actions
from advtok.lerobot.stats import (NORMALIZATIONS, chunk_error, clip_policy, dataset_statistics, file_summary,
                                  scheme_default_normalization, statistics_normalizer)

# Written next to the tokenizer's own files; encode reads the action key from it.
FIT_INFO = "advtok_dataset_fit.json"
VALUES_PER_TASK = 1 << 23  # action values (64 MB of float64) a task of --engine ray reads at most, about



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


@dataclass(frozen=True)
class FitFile:
    """One data file's part of a fit: what a work unit needs to read it, anywhere (it pickles small).

    ``picks`` are the positions, among the file's full windows, of the windows sampled for the code.
    """

    file: DataFile
    action_key: str
    action_dim: int
    horizon: int
    stride: int
    picks: np.ndarray | None = None

    @property
    def src(self) -> str:  # how an engine names the unit in an error
        return str(self.file.path)

    def window_starts(self) -> np.ndarray:  # made when needed: every file's starts at once would cost 8 bytes a frame
        return full_window_starts([(e.start, e.stop) for e in self.file.episodes], self.horizon, self.stride)


@dataclass(frozen=True)
class _Task:
    """A group of files and what to compute on each one's actions: ``fn(unit, actions, arg)``; with
    ``merge``, the group's results come back merged into one."""

    units: tuple
    fn: Callable
    arg: object
    merge: Callable | None = None

    @property
    def src(self) -> str:
        return engines.describe(list(self.units))


def _run_task(task: _Task, actions: list | None = None):
    """A work unit: read each file of the group (or take its ``actions``, kept by the engine since the first pass)
    and apply the task's function, in file order."""
    actions = actions if actions is not None else (read_actions(u, u.file) for u in task.units)
    results = (task.fn(u, a, task.arg) for u, a in zip(task.units, actions))
    return list(results) if task.merge is None else functools.reduce(task.merge, results)


def _first_pass_keeping(task: _Task):
    """``_run_task`` for an engine that keeps results for later tasks (``engines.keeps``): the results, and the
    files' action columns, which the further passes then take from the engine instead of reading the files again."""
    actions = [read_actions(u, u.file) for u in task.units]
    return _run_task(task, actions), actions


def _sample(unit: FitFile, actions: np.ndarray, mode: str | None):
    """The first pass over one file: its mergeable summary and its sampled windows (n, H, D)."""
    starts = unit.window_starts()
    if unit.picks is not None:
        starts = starts[unit.picks]
    return file_summary(actions, mode), actions[starts[:, None] + np.arange(unit.horizon)[None, :]]


def _apply(unit: FitFile, actions: np.ndarray, arg):
    """A further statistics pass over one file: ``fn(actions, fn_arg)`` of ``advtok.lerobot.stats``."""
    fn, fn_arg = arg
    return fn(actions, fn_arg)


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
    progress: engines.Progress | None = None,
    engine: str = "local",
    ray_address: str | None = None,
) -> FitResult:
    """Fit normalization and code on a dataset's full action windows and save the artifact.

    Normalization statistics come from all frames (not lerobot's averaged
    per-episode quantiles); the code is fitted on full H-step windows only,
    every ``stride``-th start, at most ``max_chunks`` of them (an even random
    sample, fixed by ``seed``). The summary's token counts and round-trip errors
    are measured on every fitted chunk, against the chunks before any clipping.
    Code parameters left at None take ``advtok.fit``'s defaults; one that the
    scheme does not use is refused before anything is read.

    The passes over the files (the summaries with the sampled windows, then the
    statistics passes) run in this process, or with ``engine="ray"`` as Ray tasks
    over groups of files (``engines``), on the cluster at ``ray_address`` or on a
    local instance of one CPU per core. The fit itself runs here. Both engines
    save the same bytes: every merge is exact or in file order.
    """
    import advtok
    from advtok.tokenizer import check_fit_params

    progress = progress or engines.no_progress
    code_params = dict(scale=scale, vocab_size=vocab_size, bins=bins, vla0_max=vla0_max, vlm_tokenizer=vlm_tokenizer)
    check_fit_params(scheme, compat, spell=lambda name: "--" + name.replace("_", "-"), **code_params)
    engines.check_engine(engine, ray_address)
    if normalization == "auto":
        normalization = scheme_default_normalization(scheme)
    if normalization in ("none", "None", ""):
        normalization = None
    if normalization is not None and normalization not in NORMALIZATIONS:
        raise DatasetError(f"--normalization {normalization!r} is not known; expected one of {list(NORMALIZATIONS)} or none.")
    if max_chunks is not None and max_chunks < 1:
        raise DatasetError(f"--max-chunks must be at least 1; got {max_chunks}.")
    # Checked before any work: not the dataset, not inside it, not containing it; replaced only if advtok's own.
    out = prepare(out, kind="tokenizer", overwrite=overwrite, sources=[dataset], option="--out")
    # With --engine ray the connection starts now, in the background (engines.Session): it overlaps reading the
    # dataset's footers, and its shutdown overlaps the fit itself.
    with engines.session(engine, ray_address=ray_address, cpus=os.cpu_count() or 1) as session:
        src = open_dataset(dataset, action_key=action_key)
        check_disjoint(out, src.inputs, "--out")  # also the folders its symlinks lead to
        H = horizon_steps(horizon, horizon_seconds, src.fps)

        units = [FitFile(f, src.action_key, src.action_dim, H, stride) for f in src.files]
        windows_per_file = [len(u.window_starts()) for u in units]
        available = int(sum(windows_per_file))
        if available == 0:
            longest = max((e.length for f in src.files for e in f.episodes), default=0)
            raise DatasetError(
                f"{src.root}: no episode has {H} frames (the longest has {longest}); fitting needs full windows. "
                "Pass a smaller --horizon."
            )
        if max_chunks is not None and available > max_chunks:
            keep = np.sort(np.random.default_rng(seed).choice(available, size=max_chunks, replace=False))
            cuts = np.searchsorted(keep, np.cumsum([0] + windows_per_file))
            offsets = np.cumsum([0] + windows_per_file[:-1])
            units = [replace(u, picks=keep[a:b] - o) for u, a, b, o in zip(units, cuts[:-1], cuts[1:], offsets)]

        # The first pass reads each file once: its mergeable summary, and the sampled windows (at most max_chunks).
        # Further passes (quantile, meanstd) read the action column again, one file at a time: memory stays bounded
        # (with Ray they take it from its object store instead).
        with session.pool() as pool:
            if pool is None:  # a unit per file: the bars move file by file
                grouped = [[u] for u in units]
            else:  # a task per group of files, which pays for a task's overhead
                grouped = engines.groups(units, [u.file.rows * u.action_dim for u in units], parts=2 * pool.slots,
                                         batch=VALUES_PER_TASK)

            def tasks(fn, arg, merge=None) -> list:
                return [_Task(tuple(g), fn, arg, merge) for g in grouped]

            # Ray keeps each group's action columns in its object store for the further passes (spilled to disk when it
            # fills); this process reads them again each pass, so its memory stays bounded.
            keeping = engines.keeps(pool)
            parts = engines.run(_first_pass_keeping if keeping else _run_task, tasks(_sample, normalization), pool, "read",
                                progress, size=lambda t: len(t.units), split=keeping)
            held = [k for _, k in parts] if keeping else None
            first = [r for part in parts for r in (part[0] if keeping else part)]
            del parts
            summaries = [summary for summary, _ in first]
            chunks = np.concatenate([c for _, c in first if len(c)])
            del first
            # The sampled windows' positions are not needed again: they need not travel with every further pass.
            grouped = [[replace(u, picks=None) for u in g] for g in grouped]

            def map_files(fn, arg, merge):  # each further pass shows as the "statistics" bar filling again
                return engines.run(_run_task, tasks(_apply, (fn, arg), merge), pool, "statistics", progress,
                                   size=lambda t: len(t.units), merge=merge, kept=held)

            stats = dataset_statistics(map_files, normalization, summaries)
            del held  # the kept actions leave Ray's store

        normalizer = statistics_normalizer(normalization, stats, feature_names(src.info, action_key, src.action_dim))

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
        err_norm = chunk_error(tok, chunks, decoded)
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
