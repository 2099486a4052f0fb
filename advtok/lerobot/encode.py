"""Write a copy of a LeRobot dataset with token columns: ``advtok encode`` as a library call.

The output has the input's layout and version. Every file other than the
data parquet files and ``meta/info.json`` is copied byte for byte; data files
keep all their columns and gain

- ``action.tokens``: ``fixed_size_list<int32>[L]``, padded with the tokenizer's pad id,
  L the longest sequence in the dataset;
- ``action.token_len``: int32, the number of real tokens;
- ``action.pad_steps``: int32, how many of the chunk's H steps lie past the episode end
  (lerobot's ``action_is_pad`` is true for the last ``pad_steps`` steps),

all declared in ``meta/info.json`` features, plus ``meta/advtok.json`` and a copy of
the tokenizer artifact in ``meta/advtok_tokenizer/``.

This module is the orchestration: the checks, the job list, where the per-file
work units of ``filework.py`` run (threads, worker processes or Ray, through
``engines``), progress, the files that are not rewritten, ``meta/`` and the
summary. The output is built in a hidden folder next to ``out`` and put in
place at the end (``advtok.atomic``).

>>> result = encode_dataset("fixtures/tiny-lerobot", "/tmp/tiny-tok", "/tmp/tiny-tokens")  # doctest: +SKIP
"""

from __future__ import annotations

import concurrent.futures as cf
import concurrent.futures.process  # noqa: F401 (cf.ProcessPoolExecutor, for --workers)
import ctypes
import json
import multiprocessing as mp
import os
import signal
import sys
import time
import warnings
from collections import Counter
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import advtok
from advtok import _parallel, fs
from advtok.atomic import new_directory, prepare
from advtok.errors import AdvtokError, ClipWarning, DatasetError
from advtok.lerobot import engines, filework, unchanged as unchanged_files
from advtok.lerobot.chunks import delta_timestamps
from advtok.lerobot.filework import (FileJob, TokenStore, encode_files, keep_tokenizer, tokenize_files, tokenize_kept,
                                     tokenizer_at, write_files, write_kept)
from advtok.lerobot.layouts import ADVTOK_META, INFO_PATH, PAD_STEPS_COLUMN, TOKEN_LEN_COLUMN, TOKENIZER_DIR, TOKENS_COLUMN
from advtok.lerobot.engines import Progress
from advtok.lerobot.fit import FIT_INFO
from advtok.lerobot.reader import DatasetWarning, LeRobotSource, open_dataset, walk

TOKENS_IN_MEMORY = 128 << 20  # token arrays held between the two stages in one process; more goes to token files
# A Ray task waits a round trip to the driver before its worker gets the next one (about 3 ms a task on two
# busy cores, which a process pool's queue hides), so Ray's tasks carry more: about 8 encode batches each.
RAY_BATCHES_PER_TASK = 8


@dataclass
class EncodeResult:
    """What ``encode_dataset`` did; ``to_json()`` is what ``advtok encode --json`` prints."""

    out: str
    dataset: str
    codebase_version: str
    scheme: str
    horizon: int
    action_key: str
    frames: int
    episodes: int
    files: int
    token_length: int  # L
    pad_id: int
    tokens_per_frame: dict
    padded_frames: int
    clipped: dict
    rewritten_files: int  # data files rewritten whole by pyarrow instead of spliced (filework._rewrite_case)
    rewritten_cases: dict  # how many of them for each case
    seconds: float
    frames_per_second: float
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def _groups(jobs: list[FileJob], parts: int = 1, batches: int = 1) -> list[list[FileJob]]:
    """Consecutive files in groups of about ``batches`` encode batches of chunk values, so small files share a
    call (at least ``parts`` groups, about equal; ``filework._tokens`` still encodes a group in batches)."""
    return engines.groups(jobs, [job.rows * job.horizon * job.action_dim for job in jobs], parts=parts,
                          batch=filework.FLOATS_PER_BATCH * batches)


def _task_groups(jobs: list[FileJob], pool, workers: int = 1) -> list[list[FileJob]]:
    """``_groups`` for ``pool``: one batch a group in this process; for a pool at least two groups per worker,
    and for Ray ``RAY_BATCHES_PER_TASK`` batches a group."""
    if pool is None:
        return _groups(jobs)
    return _groups(jobs, parts=2 * getattr(pool, "slots", workers),
                   batches=RAY_BATCHES_PER_TASK if engines.keeps(pool) else 1)


def _run_files(jobs: list[FileJob], tmp: Path, fixed: int | None, pad_id: int, pool, workers: int,
               progress: Progress) -> tuple[int, list]:
    """The per-file work of ``filework`` over ``jobs``, each data file written under ``tmp``: (L, a summary per file).

    Without a pool, the files are written by threads of this process, one file a unit; a pool's task takes a
    group of files (the group it tokenized), which pays for a task's overhead (a Ray task's above all).
    """
    groups = _task_groups(jobs, pool, workers)  # even shares
    units = [[j] for j in jobs] if pool is None else groups
    if fixed:  # L is known before any file is read: one pass, each file read once
        with _runner(len(jobs), pool) as runner:
            return fixed, _flat(encode_files, [[(j, str(tmp / j.rel), fixed, pad_id) for j in u] for u in units],
                                runner, "encode", progress)
    # L is the longest sequence: tokenize every file (small files in groups), then write. Ray keeps each task's
    # token arrays in its object store for the write tasks (no token files); local worker processes pass them
    # through token files, and this process keeps them in memory up to a budget (``TokenStore``).
    kept = engines.keeps(pool)
    store = TokenStore(TOKENS_IN_MEMORY) if pool is None else None
    tokenized = engines.run(store.tokenize if store else tokenize_kept if kept else tokenize_files, groups, pool,
                            "tokenize", progress, size=len, split=kept)
    summaries = [s for group in tokenized for s in (group[0] if kept else group)]
    arrays = [k for _, k in tokenized] if kept else None
    del tokenized  # the arrays stay in Ray's store (spilled to disk if it fills) until the writes end
    L = max(1, max((s.max_len for s in summaries), default=1))
    writes = [[(j.src, j.scratch, str(tmp / j.rel), L, pad_id) for j in u] for u in units]
    with _runner(len(jobs), pool) as runner:
        rewritten = _flat(store.write if store else write_kept if kept else write_files, writes, runner, "write",
                          progress, kept=arrays)
    for s, case in zip(summaries, rewritten):  # both in file order
        s.rewritten = case
    return L, summaries


def _flat(fn, groups: list[list], runner, stage: str, progress: Progress, **kw) -> list:
    """``engines.run`` of ``fn`` over groups of files, its results (a list per group) as one list in file order."""
    return [r for group in engines.run(fn, groups, runner, stage, progress, size=len, **kw) for r in group]


# --------------------------------------------------------------------------- the whole dataset


def _resolve_tokenizer(tok_dir: Path, scheme: str | None, vlm_tokenizer: str | None):
    """Load the artifact and apply --scheme / --vlm-tokenizer where the artifact allows it.

    Returns (tokenizer, changed); a changed tokenizer is saved into the output
    instead of a byte copy of ``tok_dir``.
    """
    try:
        tok = advtok.load(tok_dir, vlm_tokenizer=vlm_tokenizer) if vlm_tokenizer else advtok.load(tok_dir)
    except AdvtokError as exc:
        raise DatasetError(f"{tok_dir}: not a usable tokenizer ({exc}).") from None
    changed = bool(vlm_tokenizer)
    if scheme is not None and scheme != tok.scheme:
        try:
            tok = tok.as_scheme(scheme, vlm_tokenizer=vlm_tokenizer)
        except AdvtokError as exc:
            raise DatasetError(
                f"{tok_dir}: a {tok.scheme!r} tokenizer cannot encode as {scheme!r} ({exc}); "
                f"fit one with: advtok fit-bpe DATASET --scheme {scheme}"
            ) from None
        changed = True
    return tok, changed


def encode_dataset(
    dataset: str | os.PathLike,
    tokenizer,
    out: str | os.PathLike,
    *,
    scheme: str | None = None,
    vlm_tokenizer: str | None = None,
    action_key: str | None = None,
    horizon: int | None = None,
    workers: int | None = 1,
    overwrite: bool = False,
    progress: Progress | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    unchanged: str = "copy",
) -> EncodeResult:
    """Write a copy of ``dataset`` at ``out`` with token columns for every frame.

    ``tokenizer`` is an artifact directory from ``fit_dataset``. The source
    is only read. Any error leaves nothing at ``out``. ``workers`` processes
    run over the data files; None means one per core where the tokenizer has
    no VLM tokenizer (those workers are forked, which is cheap) and 1 otherwise.
    ``engine="ray"`` runs the same work units as Ray tasks (``engines``): on the
    cluster at ``ray_address``, or on a local instance of ``workers`` CPUs.
    ``unchanged`` (copy, hardlink, symlink) says how files that are not rewritten
    reach ``out`` (``unchanged``).
    """
    progress = progress or engines.no_progress
    t0 = time.perf_counter()
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise DatasetError(f"--workers must be a whole number of processes, at least 1; got {workers!r}. "
                           "Leave it out for one per core.")
    # With --engine ray the connection starts now, in the background: importing Ray, joining the cluster and
    # starting its workers overlap the reading of the dataset's footers and the tokenizer (engines.Session).
    with engines.session(engine, ray_address=ray_address, cpus=workers) as session:
        out = fs.resolve(out).expanduser().resolve()  # a local Path, or an object store's path (advtok.fs)
        tok_dir = fs.resolve(tokenizer).expanduser().resolve()
        if not tok_dir.is_dir():
            raise DatasetError(f"{tok_dir}: no such tokenizer folder; pass the --out folder of advtok fit-bpe.")
        if action_key is None:
            action_key = "action"
            fit_info = tok_dir / FIT_INFO
            if fit_info.is_file():
                action_key = json.loads(fit_info.read_text()).get("action_key", "action")
        src = open_dataset(dataset, action_key=action_key)
        # Before any work: an --out that overlaps the inputs, or exists and is not to be replaced, is refused.
        out = prepare(out, kind="dataset", overwrite=overwrite, sources=[*src.inputs, tok_dir], option="--out")
        unchanged_files.check_target(unchanged, src.root, out)
        tok, changed = _resolve_tokenizer(tok_dir, scheme, vlm_tokenizer)
        if tok.action_dim is not None and int(tok.action_dim) != src.action_dim:
            raise DatasetError(
                f"{tok_dir}: the tokenizer encodes {tok.action_dim}-dim actions but {src.root} has "
                f"{src.action_dim}-dim {action_key!r}; fit a tokenizer on this dataset with advtok fit-bpe."
            )
        if horizon and tok.horizon and int(horizon) != int(tok.horizon):
            raise DatasetError(
                f"{tok_dir}: the tokenizer was fitted on H={tok.horizon} but --horizon {horizon} was given; "
                "drop --horizon, or fit a tokenizer for that horizon."
            )
        H = int(horizon or tok.horizon or 0)
        if H < 1:
            raise DatasetError(f"{tok_dir}: the tokenizer records no horizon; pass --horizon.")
        pad_id = int(tok.pad_id)

        # Built in a hidden folder beside --out and put in place whole; see advtok.atomic.
        with new_directory(out, overwrite, kind="dataset", sources=[*src.inputs, tok_dir], option="--out") as tmp:
            # Token files between the two stages, inside the output being built: the local partial folder, or in an
            # object store the unfinished output, where every node of a cluster reaches them (and a takeover of a
            # killed run's output removes them with the rest).
            scratch = tmp / ".advtok-scratch"
            (tmp / "meta").mkdir(parents=True)
            tok_copy = tmp / TOKENIZER_DIR
            if changed:
                tok_copy.mkdir()
                tok.write_into(tok_copy)
            else:
                fs.copy_tree(tok_dir, tok_copy)
            jobs = file_jobs(src, H, tok_copy, scratch)
            keep_tokenizer(str(tok_copy), tok)  # this process has it loaded already (and forked workers inherit it)
            if workers is None:
                workers = (os.cpu_count() or 1) if tok.vlm is None else 1
            local = lambda: _pool(workers, len(jobs), str(tok_copy), fork=tok.vlm is None)  # noqa: E731
            with session.pool(local, cpus=workers) as pool:
                L, summaries = _run_files(jobs, tmp, tok.fixed_length(H, src.action_dim), pad_id, pool, workers,
                                          progress)
            fs.remove_tree(scratch)  # before meta/info.json: a finished output holds no token files
            _copy_other_files(src, tmp, progress, unchanged)
            frames = src.total_frames
            total_tokens = sum(s.total_tokens for s in summaries)
            clipped_norm = np.sum([s.clipped_normalization for s in summaries], axis=0).astype(int).tolist()
            clipped_code = int(sum(s.clipped_code_range for s in summaries))
            padded = int(sum(s.padded_frames for s in summaries))
            rewritten_cases = dict(Counter(s.rewritten for s in summaries if s.rewritten))
            rewritten = sum(rewritten_cases.values())
            clip_share, clip_warnings = clip_report(clipped_norm, clipped_code, frames * H * src.action_dim, tok)
            meta = {
                "format_version": 1,
                "advtok_version": advtok.__version__,  # as the tokenizer's manifest records it
                "scheme": tok.scheme,
                "horizon": H,
                "action_key": action_key,
                "action_dim": src.action_dim,
                "token_length": L,
                "pad_id": pad_id,
                "vocab_size": int(tok.vocab_size),
                "vlm_tokenizer": getattr(tok.vlm, "name", None),
                "vlm_tokenizer_sha256": getattr(tok.vlm, "sha256", None),
                "columns": {"tokens": TOKENS_COLUMN, "token_len": TOKEN_LEN_COLUMN, "pad_steps": PAD_STEPS_COLUMN},
                "chunking": {
                    "rule": "frame i gets actions[min(i+k, episode_end-1)] for k < horizon (lerobot delta_timestamps)",
                    "delta_timestamps": delta_timestamps(H, src.fps) if src.fps else None,
                    "pad_steps": "number of the chunk's last steps that lie past the episode end (action_is_pad)",
                },
                "tokenizer": TOKENIZER_DIR,
                "source": {
                    "path": str(src.root), "codebase_version": src.version,
                    "tokenizer": str(tok_dir),
                    "total_frames": frames, "total_episodes": src.total_episodes,
                },
                "stats": {
                    "mean_tokens": total_tokens / max(1, frames), "max_tokens": L,
                    "padded_frames": padded, "clipped_normalization": clipped_norm, "clipped_code_range": clipped_code,
                    "clipped_share": clip_share,
                    "rewritten_files": rewritten, "rewritten_cases": rewritten_cases,
                },
                "warnings": list(src.warnings) + clip_warnings,
            }
            (tmp / ADVTOK_META).write_text(json.dumps(meta, indent=2) + "\n")  # it marks the output as advtok's
            # Last: in an object store (written in place, see advtok.atomic) its presence means the dataset is whole.
            _write_info(src, tmp, L)
    seconds = time.perf_counter() - t0
    return EncodeResult(
        out=str(out), dataset=str(src.root), codebase_version=src.version, scheme=tok.scheme, horizon=H,
        action_key=action_key, frames=frames, episodes=src.total_episodes, files=len(src.files),
        token_length=L, pad_id=pad_id,
        tokens_per_frame={"mean": meta["stats"]["mean_tokens"], "max": L}, padded_frames=padded,
        clipped={"normalization_per_dim": clipped_norm, "normalization_total": int(sum(clipped_norm)), "code_range": clipped_code,
                 "share": clip_share},
        rewritten_files=rewritten, rewritten_cases=rewritten_cases,
        seconds=seconds, frames_per_second=frames / seconds if seconds > 0 else float("inf"),
        warnings=list(src.warnings) + clip_warnings,
    )


CLIP_WARN_SHARE = 0.001  # encode warns when this much more of the chunk values clipped than the fit explains


class ClipShareWarning(DatasetWarning, ClipWarning):
    """Encoding a dataset clipped more than ``CLIP_WARN_SHARE`` of its values beyond what the tokenizer's
    own fit explains (shown by the CLI, recorded in ``meta/advtok.json``)."""


def clip_report(clipped_norm: list[int], clipped_code: int, values: int, tok) -> tuple[float, list[str]]:
    """The share of the chunk values encoding clipped, and the warnings to record (issued here too).

    A bins or vla0 grid clips what its normalization leaves outside [-1, 1], and on the data it was
    fitted on that is up to ``Normalizer.tail_share`` (2% for quantile normalization): no warning for
    that. More than ``CLIP_WARN_SHARE`` past it means the tokenizer's range does not fit this data
    (fitted on another dataset, say).
    """
    norm, code = int(sum(clipped_norm)), int(clipped_code)
    share = (norm + code) / values if values else 0.0
    normalizer = tok.normalizer
    tail = normalizer.tail_share if normalizer is not None and normalizer.clip else 0.0
    if share <= tail + CLIP_WARN_SHARE:
        return share, []
    dims = [f"dim {j}: {c}" for j, c in enumerate(clipped_norm) if c]
    fit = f"its {normalizer.mode} fit leaves up to {tail:.1%} of its own data outside" if tail else "none is expected"
    msg = (f"encoding clipped {norm + code:,} of {values:,} chunk values ({share:.2%}; {fit}, and more than "
           f"{CLIP_WARN_SHARE:.1%} past that means a misfit): {norm:,} at the normalization range"
           + (f" ({', '.join(dims[:8])}" + (", ..." if len(dims) > 8 else "") + ")" if dims else "")
           + f", {code:,} beyond the code range. The tokenizer's fitted range does not cover this data (was it "
           "fitted on another dataset?); refit it on this dataset with 'advtok fit-bpe', or check the data")
    warnings.warn(ClipShareWarning(msg), stacklevel=3)
    return share, [msg]


def file_jobs(src: LeRobotSource, horizon: int, tokenizer_dir: Path, scratch: Path) -> list[FileJob]:
    """One ``FileJob`` per data file of ``src``; token files go under ``scratch``."""
    return [
        FileJob(
            src=str(f.path), rel=f.rel, action_key=src.action_key, action_dim=src.action_dim,
            episodes=tuple((e.start, e.stop) for e in f.episodes), rows=f.rows, horizon=horizon,
            tokenizer_dir=str(tokenizer_dir), scratch=str(scratch / f"{n:06d}.npy"),
        )
        for n, f in enumerate(src.files)
    ]


def _die_with(parent: int) -> None:
    """Linux: this worker gets SIGKILL when the encode process dies, so a killed run leaves no writer behind."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - an unusual libc
            pass
    if os.getppid() != parent:  # it died before the line above
        os._exit(1)


def _init_worker(tokenizer_dir: str, threads: int, parent: int) -> None:
    _die_with(parent)
    engines.quiet_worker(threads)
    tokenizer_at(tokenizer_dir)


@contextmanager
def _pool(workers: int, jobs: int, tokenizer_dir: str, fork: bool = False):
    """One process pool for both stages.

    A spawned worker starts an interpreter, imports advtok and loads the
    tokenizer (about 1 s, which is more than the whole work of a small dataset).
    With ``fork`` (and where the platform has it) workers are forked instead and
    inherit the loaded tokenizer. Callers pass ``fork`` only for tokenizers
    without a VLM tokenizer: the tokenizers library's threads do not survive a
    fork, so those still spawn. advtok's own helper threads (``advtok._parallel``)
    are idle between calls, and a forked worker starts its own.
    """
    if workers <= 1 or jobs <= 1:
        yield None
        return
    method = "fork" if fork and "fork" in mp.get_all_start_methods() else "spawn"
    with cf.ProcessPoolExecutor(max_workers=min(workers, jobs), mp_context=mp.get_context(method),
                                initializer=_init_worker,
                                initargs=(tokenizer_dir, max(1, _parallel.THREADS // min(workers, jobs)), os.getpid())) as pool:
        yield pool


@contextmanager
def _runner(jobs: int, pool=None):
    """``pool``, or without one threads over files in this process, for stages that mostly run without the GIL
    (pyarrow, numpy)."""
    n = min(_parallel.THREADS, jobs)
    if pool is not None or n <= 1:
        yield pool
        return
    with cf.ThreadPoolExecutor(n) as pool:
        yield pool


def _copy_other_files(src: LeRobotSource, tmp: Path, progress: Progress, unchanged: str = "copy") -> None:
    data = {f.path for f in src.files}
    skip = {src.root / INFO_PATH}
    # Symlinked folders and files are followed; a copy (the default) is a real file, not dependent on the link.
    others = [p for p in walk(src.root) if p not in data and p not in skip]
    progress("copy", 0, len(others))
    for n, p in enumerate(others):
        dst = tmp / p.relative_to(src.root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        unchanged_files.place(p, dst, unchanged)
        progress("copy", n + 1, len(others))


def _write_info(src: LeRobotSource, tmp: Path, length: int) -> None:
    info = json.loads(json.dumps(src.info))  # a deep copy, key order kept
    features = info.setdefault("features", {})
    features[TOKENS_COLUMN] = {"dtype": "int32", "shape": [length], "names": None}
    features[TOKEN_LEN_COLUMN] = {"dtype": "int32", "shape": [1], "names": None}
    features[PAD_STEPS_COLUMN] = {"dtype": "int32", "shape": [1], "names": None}
    # The data wins: counts that disagreed with it are corrected in the copy (the reader warned).
    for key, actual in (("total_frames", src.total_frames), ("total_episodes", src.total_episodes)):
        if key in info and info[key] != actual:
            info[key] = actual
    (tmp / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
