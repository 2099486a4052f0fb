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

The work is split into two pure functions of one data file, so a distributed
engine could run them: ``tokenize_file`` (file in, token file + small summary
out) and ``write_file`` (file + its tokens + the global L in, data file out).
The output is built in a hidden folder next to ``out`` and renamed at the end.

>>> result = encode_dataset("fixtures/tiny-lerobot", "/tmp/tiny-tok", "/tmp/tiny-tokens")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from advtok.errors import AdvtokError, DatasetError, require
from advtok.lerobot.chunks import chunk_index, delta_timestamps, frame_bounds
from advtok.lerobot.layouts import (
    ADDED_COLUMNS,
    ADVTOK_META,
    INFO_PATH,
    PAD_STEPS_COLUMN,
    TOKEN_LEN_COLUMN,
    TOKENIZER_DIR,
    TOKENS_COLUMN,
)
from advtok.lerobot.reader import LeRobotSource, _short, actions_from_column, open_dataset

Progress = Callable[[str, int, int], None]
PARTIAL_MARK = ".advtok-partial-"
FLOATS_PER_BATCH = 1 << 19  # 4 MB of float64 chunk values per encode batch: the BPE stage needs ~50x that


@dataclass(frozen=True)
class FileJob:
    """Everything ``tokenize_file`` needs: plain data, so it pickles to a worker process."""

    src: str
    rel: str
    action_key: str
    action_dim: int
    episodes: tuple[tuple[int, int], ...]  # (start, stop) rows within the file
    rows: int
    horizon: int
    tokenizer_dir: str
    scratch: str  # where the token file goes


@dataclass
class FileSummary:
    rel: str
    rows: int
    max_len: int
    total_tokens: int
    padded_frames: int
    clipped_normalization: list[int]
    clipped_code_range: int
    seconds: float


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
    seconds: float
    frames_per_second: float
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


def _pa():
    return require("pyarrow", "lerobot", "Writing LeRobot datasets")


def _noop(stage: str, done: int, total: int) -> None:
    pass


# --------------------------------------------------------------------------- per-file work

_TOKENIZERS: dict[str, object] = {}


def _tokenizer(path: str):
    tok = _TOKENIZERS.get(path)
    if tok is None:
        import advtok

        tok = _TOKENIZERS[path] = advtok.load(path)
    return tok


def tokenize_file(job: FileJob) -> FileSummary:
    """Tokenize the chunk of every frame of one data file; write ``job.scratch`` (.npz).

    A pure function of the file and the tokenizer: the token file holds the flat
    ids, the per-frame lengths and the per-frame padded-step counts.
    """
    pa = _pa()
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    tok = _tokenizer(job.tokenizer_dir)
    try:
        column = pq.read_table(job.src, columns=[job.action_key]).column(job.action_key)
    except Exception as exc:
        raise DatasetError(f"{job.src}: column {job.action_key!r} could not be read ({_short(exc)}); restore this file.") from None
    actions = actions_from_column(column, job.action_dim, job.src, job.action_key)
    del column
    start, stop = frame_bounds(job.episodes, job.rows)
    batch = max(256, FLOATS_PER_BATCH // max(1, job.horizon * job.action_dim))
    flat_parts, len_parts, pad_parts = [], [], []
    clipped_norm = np.zeros(job.action_dim, dtype=np.int64)
    clipped_code = 0
    for a in range(0, job.rows, batch):
        idx, pad = chunk_index(start, stop, job.horizon, slice(a, min(job.rows, a + batch)))
        chunks = actions[idx]
        try:
            with warnings.catch_warnings():  # clipping is counted and reported in the summary instead
                warnings.simplefilter("ignore")
                ids = tok.encode(chunks)
            clips = tok.clip_counts(chunks)
        except AdvtokError as exc:
            raise DatasetError(f"{job.src}: rows {a}..{a + len(idx) - 1} could not be tokenized: {exc}") from None
        clipped_norm += np.asarray(clips.get("normalization", 0), dtype=np.int64)
        clipped_code += int(clips.get("code_range", 0))
        lens = np.fromiter((len(x) for x in ids), dtype=np.int32, count=len(ids))
        flat_parts.append(np.concatenate(ids).astype(np.int32) if len(ids) else np.zeros(0, np.int32))
        len_parts.append(lens)
        pad_parts.append(pad)
    flat = np.concatenate(flat_parts) if flat_parts else np.zeros(0, np.int32)
    lengths = np.concatenate(len_parts) if len_parts else np.zeros(0, np.int32)
    pads = np.concatenate(pad_parts) if pad_parts else np.zeros(0, np.int32)
    Path(job.scratch).parent.mkdir(parents=True, exist_ok=True)
    with open(job.scratch, "wb") as fh:
        np.savez(fh, flat=flat, lengths=lengths, pad_steps=pads)
    return FileSummary(
        rel=job.rel, rows=job.rows, max_len=int(lengths.max(initial=0)), total_tokens=int(lengths.sum()),
        padded_frames=int((pads > 0).sum()), clipped_normalization=clipped_norm.tolist(),
        clipped_code_range=clipped_code, seconds=time.perf_counter() - t0,
    )


def _hf_metadata(meta: dict | None, length: int) -> dict | None:
    """Add our columns to the ``huggingface`` schema metadata in the file's own style."""
    if meta is None or b"huggingface" not in meta:
        return meta
    try:
        hf = json.loads(meta[b"huggingface"])
        feats = hf["info"]["features"]
    except (ValueError, KeyError, TypeError):
        return meta
    list_type = "List"
    for ft in feats.values():
        if isinstance(ft, dict) and "length" in ft and ft.get("_type") in ("List", "Sequence"):
            list_type = ft["_type"]
            break
    feats[TOKENS_COLUMN] = {"feature": {"dtype": "int32", "_type": "Value"}, "length": length, "_type": list_type}
    feats[TOKEN_LEN_COLUMN] = {"dtype": "int32", "_type": "Value"}
    feats[PAD_STEPS_COLUMN] = {"dtype": "int32", "_type": "Value"}
    hf.pop("fingerprint", None)
    out = dict(meta)
    out[b"huggingface"] = json.dumps(hf).encode()
    return out


def write_file(src: str, scratch: str, dst: str, length: int, pad_id: int) -> int:
    """Write ``dst``: the rows of ``src`` with the token columns from ``scratch`` appended.

    Row groups, column order, types and compression of the source are kept;
    returns the number of rows written.
    """
    pa = _pa()
    import pyarrow.parquet as pq

    with np.load(scratch) as z:
        flat, lengths, pads = z["flat"], z["lengths"], z["pad_steps"]
    pf = pq.ParquetFile(src)
    md = pf.metadata
    compression = md.row_group(0).column(0).compression.lower() if md.num_row_groups and md.num_columns else "snappy"
    compression = compression if compression in ("snappy", "gzip", "brotli", "zstd", "lz4", "none") else "snappy"
    schema = pf.schema_arrow
    new_fields = [
        pa.field(TOKENS_COLUMN, pa.list_(pa.int32(), length)),
        pa.field(TOKEN_LEN_COLUMN, pa.int32()),
        pa.field(PAD_STEPS_COLUMN, pa.int32()),
    ]
    out_schema = pa.schema(list(schema) + new_fields, metadata=_hf_metadata(schema.metadata, length))
    offsets = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)])
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    row = 0
    with pq.ParquetWriter(dst, out_schema, compression=compression) as writer:
        for g in range(max(1, md.num_row_groups)):
            table = pf.read_row_group(g) if md.num_row_groups else schema.empty_table()
            n = table.num_rows
            lens = lengths[row : row + n]
            padded = np.full((n, length), pad_id, dtype=np.int32)
            seg = flat[offsets[row] : offsets[row + n]]
            if seg.size:
                r = np.repeat(np.arange(n), lens)
                c = np.arange(seg.size) - np.repeat(np.cumsum(lens) - lens, lens)
                padded[r, c] = seg
            tokens = pa.FixedSizeListArray.from_arrays(pa.array(padded.reshape(-1), pa.int32()), length)
            columns = list(table.columns) + [tokens, pa.array(lens, pa.int32()), pa.array(pads[row : row + n], pa.int32())]
            writer.write_table(pa.Table.from_arrays(columns, schema=out_schema), row_group_size=max(1, n))
            row += n
    return row


def _write_job(args) -> int:
    return write_file(*args)


# --------------------------------------------------------------------------- the whole dataset


def _check_out(src: LeRobotSource, out: Path, overwrite: bool) -> None:
    root = src.root
    if out == root or root in out.parents or out in root.parents:
        raise DatasetError(f"{out}: the output must lie outside the source dataset {root} (and not contain it); choose another --out.")
    if out.exists() and not overwrite:
        raise DatasetError(f"{out}: already exists; choose another --out or pass --overwrite to replace it.")
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder; choose another --out.")


def _clean_stale(out: Path) -> None:
    """Remove partial outputs of earlier runs of ours that were killed (their pid is gone)."""
    for p in out.parent.glob(f".{out.name}{PARTIAL_MARK}*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        try:
            os.kill(pid, 0)
            alive = pid != os.getpid()
        except ProcessLookupError:
            alive = False
        except PermissionError:
            alive = True
        if not alive:
            shutil.rmtree(p, ignore_errors=True)


def _resolve_tokenizer(tok_dir: Path, scheme: str | None, vlm_tokenizer: str | None):
    """Load the artifact and apply --scheme / --vlm-tokenizer where the artifact allows it.

    Returns (tokenizer, changed); a changed tokenizer is saved into the output
    instead of a byte copy of ``tok_dir``.
    """
    import advtok
    from advtok.errors import AdvtokError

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
    workers: int = 1,
    overwrite: bool = False,
    progress: Progress | None = None,
) -> EncodeResult:
    """Write a copy of ``dataset`` at ``out`` with token columns for every frame.

    ``tokenizer`` is an artifact directory from ``fit_dataset``. The source
    is only read. Any error leaves nothing at ``out``.
    """
    progress = progress or _noop
    t0 = time.perf_counter()
    out = Path(out).expanduser().resolve()
    tok_dir = Path(tokenizer).expanduser().resolve()
    if not tok_dir.is_dir():
        raise DatasetError(f"{tok_dir}: no such tokenizer folder; pass the --out folder of advtok fit-bpe.")
    if action_key is None:
        action_key = "action"
        fit_info = tok_dir / "advtok_dataset_fit.json"
        if fit_info.is_file():
            action_key = json.loads(fit_info.read_text()).get("action_key", "action")
    src = open_dataset(dataset, action_key=action_key)
    _check_out(src, out, overwrite)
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

    out.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale(out)
    tmp = out.parent / f".{out.name}{PARTIAL_MARK}{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    scratch = tmp / ".advtok-scratch"
    try:
        (tmp / "meta").mkdir(parents=True)
        tok_copy = tmp / TOKENIZER_DIR
        if changed:
            tok.save(tok_copy)
        else:
            shutil.copytree(tok_dir, tok_copy)
        jobs = [
            FileJob(
                src=str(f.path), rel=f.rel, action_key=action_key, action_dim=src.action_dim,
                episodes=tuple((e.start, e.stop) for e in f.episodes), rows=f.rows, horizon=H,
                tokenizer_dir=str(tok_copy), scratch=str(scratch / f"{n:06d}.npz"),
            )
            for n, f in enumerate(src.files)
        ]
        _TOKENIZERS[str(tok_copy)] = tok  # this process has it loaded already
        with _pool(workers, len(jobs), str(tok_copy)) as pool:
            summaries = _run(tokenize_file, jobs, pool, "tokenize", progress)
            L = max(1, max((s.max_len for s in summaries), default=1))
            writes = [(j.src, j.scratch, str(tmp / j.rel), L, pad_id) for j in jobs]
            _run(_write_job, writes, pool, "write", progress)
        shutil.rmtree(scratch)
        _copy_other_files(src, tmp, progress)
        frames = src.total_frames
        total_tokens = sum(s.total_tokens for s in summaries)
        clipped_norm = np.sum([s.clipped_normalization for s in summaries], axis=0).astype(int).tolist()
        clipped_code = int(sum(s.clipped_code_range for s in summaries))
        padded = int(sum(s.padded_frames for s in summaries))
        _write_info(src, tmp, L)
        meta = {
            "format_version": 1,
            "advtok_version": _version(),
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
            },
            "warnings": list(src.warnings),
        }
        (tmp / ADVTOK_META).write_text(json.dumps(meta, indent=2) + "\n")
        if out.exists():  # --overwrite: swap in the finished copy, then drop the old one
            trash = out.parent / f".{out.name}.advtok-old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    seconds = time.perf_counter() - t0
    lengths_mean = total_tokens / max(1, frames)
    return EncodeResult(
        out=str(out), dataset=str(src.root), codebase_version=src.version, scheme=tok.scheme, horizon=H,
        action_key=action_key, frames=frames, episodes=src.total_episodes, files=len(src.files),
        token_length=L, pad_id=pad_id,
        tokens_per_frame={"mean": lengths_mean, "max": L},
        padded_frames=padded,
        clipped={"normalization_per_dim": clipped_norm, "normalization_total": int(sum(clipped_norm)), "code_range": clipped_code},
        seconds=seconds, frames_per_second=frames / seconds if seconds > 0 else float("inf"),
        warnings=list(src.warnings),
    )


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("advtok")
    except Exception:  # running from a source tree
        import advtok

        return getattr(advtok, "__version__", "unknown")


def _init_worker(tokenizer_dir: str) -> None:
    warnings.simplefilter("ignore")  # workers report clipping in their summaries, not as warnings
    # One thread per worker: the processes already use every core, and oversubscribing them costs time.
    os.environ["TOKENIZERS_PARALLELISM"] = "false"
    _tokenizer(tokenizer_dir)


@contextmanager
def _pool(workers: int, jobs: int, tokenizer_dir: str):
    """One process pool for both stages (spawn, not fork: the tokenizers library's threads do not survive a fork)."""
    if workers <= 1 or jobs <= 1:
        yield None
        return
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(max_workers=min(workers, jobs), mp_context=mp.get_context("spawn"),
                                initializer=_init_worker, initargs=(tokenizer_dir,)) as pool:
        yield pool


def _run(fn, items: list, pool, stage: str, progress: Progress) -> list:
    """Map ``fn`` over ``items`` in order, in ``pool`` (None = this process)."""
    results: list = [None] * len(items)
    progress(stage, 0, len(items))
    if pool is None:
        for i, item in enumerate(items):
            results[i] = fn(item)
            progress(stage, i + 1, len(items))
        return results
    import concurrent.futures as cf

    futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
    try:
        for done, fut in enumerate(cf.as_completed(futures), 1):
            results[futures[fut]] = fut.result()
            progress(stage, done, len(items))
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    return results


def _copy_other_files(src: LeRobotSource, tmp: Path, progress: Progress) -> None:
    data = {f.path for f in src.files}
    skip = {src.root / INFO_PATH}
    others = [p for p in src.root.rglob("*") if p.is_file() and p not in data and p not in skip]
    progress("copy", 0, len(others))
    for n, p in enumerate(others):
        dst = tmp / p.relative_to(src.root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dst)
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
