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

The work is split into pure functions of one data file, so a distributed
engine could run them: ``tokenize_file`` (file in, token file + small summary
out; ``tokenize_files`` does a few small files in one pass) and ``write_file``
(file + its tokens + the global L in, data file out);
for codes whose L is known beforehand (Action Bins), ``encode_file`` does both
in one pass. The output is built in a hidden folder next to ``out`` and
renamed at the end.

Where the time goes is the parquet reading and writing and the core's encode:
every action is normalized once (not H times, once per chunk it is in), and
row-wise codes encode every row once and gather the chunks.

>>> result = encode_dataset("fixtures/tiny-lerobot", "/tmp/tiny-tok", "/tmp/tiny-tokens")  # doctest: +SKIP
"""

from __future__ import annotations

import concurrent.futures as cf
import concurrent.futures.process  # noqa: F401 (cf.ProcessPoolExecutor, for --workers)
import ctypes
import io
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

import advtok
from advtok import _parallel
from advtok.atomic import new_directory, prepare
from advtok.errors import AdvtokError, ClipWarning, DatasetError, require
from advtok.lerobot import engines, unchanged as unchanged_files
from advtok.lerobot.chunks import chunk_index, delta_timestamps, frame_bounds, row_multiplicity
from advtok.lerobot.layouts import (
    ADVTOK_META,
    INFO_PATH,
    PAD_STEPS_COLUMN,
    TOKEN_LEN_COLUMN,
    TOKENIZER_DIR,
    TOKENS_COLUMN,
)
from advtok.lerobot.parquet_append import Unsupported, append_columns, int32_columns
from advtok.lerobot.reader import (READ, DatasetWarning, LeRobotSource, _short, actions_from_column, open_dataset,
                                   parquet_file, walk)

Progress = Callable[[str, int, int], None]
FLOATS_PER_BATCH = 1 << 21  # 16 MB of float64 chunk values per encode call; small files are grouped up to it
MIN_BATCH_ROWS = 256
TOKENS_IN_MEMORY = 128 << 20  # token arrays held between the two stages in one process; more goes to token files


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
        tok = _TOKENIZERS[path] = advtok.load(path)
    return tok


def _read(path: str, columns: list[str] | None = None):
    """A data file's footer and its table (only ``columns``, or all of them)."""
    try:
        pf = parquet_file(path)  # not pq.read_table: that imports pyarrow.dataset and pandas (0.3 s per process)
        return pf, pf.read(columns=columns, **READ)
    except Exception as exc:
        what = f"column {columns[0]!r}" if columns else "the data"
        raise DatasetError(f"{path}: {what} could not be read ({_short(exc)}); restore this file.") from None


@dataclass
class _Tokens:
    """One file's token columns before padding: flat ids, per-frame lengths and padded steps."""

    flat: np.ndarray  # int32
    lengths: np.ndarray  # int32 (rows,)
    pad_steps: np.ndarray  # int32 (rows,)
    clipped_normalization: np.ndarray  # int64 (D,), counted over chunk values
    clipped_code_range: int

    def summary(self, job: FileJob, t0: float) -> FileSummary:
        lengths = self.lengths
        return FileSummary(
            rel=job.rel, rows=job.rows, max_len=int(lengths.max(initial=0)), total_tokens=int(lengths.sum()),
            padded_frames=int((self.pad_steps > 0).sum()), clipped_normalization=self.clipped_normalization.tolist(),
            clipped_code_range=self.clipped_code_range, seconds=time.perf_counter() - t0,
        )


# Codes whose ids for a chunk are its steps' ids in time order, each step's from its own values alone
# (Action Bins: one id per scalar, timestep-major). Their steps are encoded once per row and gathered.
ROW_WISE_SCHEMES = ("bins",)


def _chunk_count(count, rows: np.ndarray, weight: np.ndarray, horizon: int, of_rows=None):
    """An elementwise ``count`` summed over every chunk's values, computed from the rows.

    Row r occurs ``weight[r]`` times in the chunks; most rows occur exactly H
    times, so this counts all rows H times and corrects for the few that occur
    more (episode ends) or less (episode starts). ``of_rows`` is ``count(rows)``
    when the caller has it already.
    """
    total = horizon * (count(rows) if of_rows is None else of_rows)
    more, less = weight > horizon, weight < horizon
    if more.any():
        total = total + count(np.repeat(rows[more], weight[more] - horizon, axis=0))
    if less.any():
        total = total - count(np.repeat(rows[less], horizon - weight[less], axis=0))
    return total


def _normalized_rows(tok, actions: np.ndarray, job: FileJob) -> tuple[np.ndarray, np.ndarray]:
    """The file's actions normalized once per row, and what normalizing every chunk would clip, per dim.

    Normalization is elementwise, so gathering chunks from normalized rows gives
    exactly the values ``Tokenizer.encode`` normalizes, at 1/H of the work.
    Clipping is counted over chunk values, as encoding the chunks counts it.
    """
    z, counts = tok.normalize_counted(actions, check=False)  # without normalization: the input as it is
    if np.any(counts):
        weight = row_multiplicity(job.episodes, job.rows, job.horizon)
        counts = _chunk_count(lambda r: tok.normalize_counted(r, check=False)[1], actions, weight, job.horizon,
                              of_rows=counts)
    return z, np.asarray(counts, dtype=np.int64)


@dataclass
class _Rows:
    """One file's actions normalized once per row, and where every frame's chunk starts and stops."""

    job: FileJob
    z: np.ndarray  # (rows, D)
    clipped_normalization: np.ndarray  # int64 (D,), counted over chunk values
    start: np.ndarray
    stop: np.ndarray


def _rows(job: FileJob, column) -> _Rows:
    tok = _tokenizer(job.tokenizer_dir)
    actions = actions_from_column(column, job.action_dim, job.src, job.action_key)
    z, clipped_norm = _normalized_rows(tok, actions, job)
    start, stop = frame_bounds(job.episodes, job.rows)
    return _Rows(job, z, clipped_norm, start, stop)


def _cat(parts: list[np.ndarray], dtype=np.int32) -> np.ndarray:
    if not parts:
        return np.zeros(0, dtype)
    return np.concatenate(parts) if len(parts) != 1 else parts[0]


def _tokens(files: list[_Rows]) -> list[_Tokens]:
    """Encode the chunk of every frame of some files of one dataset.

    The chunks go straight to ``tok.encode_normalized`` after one normalization per
    row (``tok.normalize_counted``): the same stages and values as
    ``Tokenizer.encode`` on each chunk (tests/test_lerobot_pipeline.py checks
    the ids are identical), without normalizing every action H times. Batches
    run across file boundaries: a dataset of many small files (one per episode
    is common) then makes a few large encode calls, whose compiled loops thread
    over rows, instead of one small call per file.
    """
    tok = _tokenizer(files[0].job.tokenizer_dir)
    if tok.scheme in ROW_WISE_SCHEMES:
        return [_row_wise_tokens(f.job, tok, f.z, f.start, f.stop, f.clipped_normalization) for f in files]
    horizon, dim = files[0].job.horizon, files[0].job.action_dim
    z = _cat([f.z for f in files], np.float64)
    first = np.cumsum([0] + [f.job.rows for f in files])  # each file's first frame in z
    batch = max(MIN_BATCH_ROWS, FLOATS_PER_BATCH // max(1, horizon * dim))
    flat_parts, len_parts, clipped = [], [], np.zeros(len(files), dtype=np.int64)
    pads: list[list[np.ndarray]] = [[] for _ in files]
    for a in range(0, int(first[-1]), batch):
        b = min(int(first[-1]), a + batch)
        parts = _batch_index(files, first, a, b, horizon)  # (file, its index rows (n, H) into z)
        for n, _, pad in parts:
            pads[n].append(pad)
        try:  # ids, lengths and the code-range clip count from one quantization
            flat, lens, n_clipped = tok.encode_normalized(z[_cat([i for _, i, _ in parts], np.int64)])
        except AdvtokError:
            _raise_for_file(tok, z, parts, first, files)
            raise
        len_parts.append(np.asarray(lens, dtype=np.int32))
        flat_parts.append(np.asarray(flat, dtype=np.int32))
        if n_clipped:  # rare (compat codes only): count again per file, so each summary is its own
            for n, i, _ in parts:
                clipped[n] += n_clipped if len(parts) == 1 else tok.encode_normalized(z[i])[2]
    flat, lengths = _cat(flat_parts), _cat(len_parts)
    ends = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)])[first]
    return [_Tokens(flat[ends[n] : ends[n + 1]], lengths[first[n] : first[n + 1]], _cat(pads[n]),
                    f.clipped_normalization, int(clipped[n]))
            for n, f in enumerate(files)]


def _batch_index(files: list[_Rows], first: np.ndarray, a: int, b: int, horizon: int) -> list:
    """(file number, chunk rows into the joined z, padded steps) for the frames a..b-1 of the joined files."""
    parts = []
    for n in range(int(np.searchsorted(first, a, side="right")) - 1, len(files)):
        if first[n] >= b:
            break
        lo, hi = max(a, first[n]), min(b, first[n + 1])
        if lo == hi:
            continue  # an empty file
        idx, pad = chunk_index(files[n].start, files[n].stop, horizon, slice(int(lo - first[n]), int(hi - first[n])))
        parts.append((n, idx + first[n], pad))
    return parts


def _raise_for_file(tok, z: np.ndarray, parts: list, first: np.ndarray, files: list[_Rows]) -> None:
    """Encode a failed batch file by file, to name the file (and its frames) that cannot be tokenized."""
    for n, idx, _ in parts:
        try:
            tok.encode_normalized(z[idx])
        except AdvtokError as exc:
            lo = int(idx[0, 0] - first[n])
            raise DatasetError(f"{files[n].job.src}: frames {lo}..{lo + len(idx) - 1} could not be tokenized: "
                               f"{exc}") from None


def _row_wise_tokens(job: FileJob, tok, z: np.ndarray, start, stop, clipped_norm) -> _Tokens:
    """Tokens of a row-wise code: every row's D ids once, then each chunk's rows gathered (H x fewer encodes)."""
    rows, d = z.shape
    try:
        step_ids, clipped_code = np.zeros((0, d), np.int32), 0
        if rows:  # all rows as one chunk: each row's d ids, in row order
            flat, _, clipped_rows = tok.encode_normalized(z[None])
            step_ids = flat.reshape(rows, d)
            if clipped_rows:  # counted over chunk values, from the rows' own count
                weight = row_multiplicity(job.episodes, job.rows, job.horizon)
                clipped_code = int(_chunk_count(lambda r: tok.encode_normalized(r[None])[2], z, weight, job.horizon,
                                                of_rows=clipped_rows))
    except AdvtokError as exc:
        raise DatasetError(f"{job.src}: could not be tokenized: {exc}") from None
    idx, pad = chunk_index(start, stop, job.horizon)
    flat = step_ids[idx].reshape(-1)
    lengths = np.full(rows, job.horizon * d, dtype=np.int32)
    return _Tokens(flat, lengths, pad, clipped_norm, clipped_code)


def _tokenize(jobs: list[FileJob]) -> list[_Tokens]:
    files = []
    for job in jobs:
        _, table = _read(job.src, [job.action_key])
        files.append(_rows(job, table.column(job.action_key)))
    return _tokens(files)


def tokenize_file(job: FileJob) -> FileSummary:
    """Tokenize the chunk of every frame of one data file; write ``job.scratch`` (.npy).

    A pure function of the file and the tokenizer: the token file holds the
    per-frame lengths, the per-frame padded-step counts and the flat ids.
    """
    return tokenize_files([job])[0]


def tokenize_files(jobs: list[FileJob]) -> list[FileSummary]:
    """``tokenize_file`` for several files of one dataset in one pass: small files share encode calls."""
    t0 = time.perf_counter()
    summaries = []
    for job, tokens in zip(jobs, _tokenize(jobs)):
        _save_scratch(job.scratch, tokens, job.rows)
        summaries.append(tokens.summary(job, t0))
    return summaries


def _save_scratch(scratch: str, tokens: _Tokens, rows: int) -> None:
    Path(scratch).parent.mkdir(parents=True, exist_ok=True)
    with open(scratch, "wb") as fh:
        np.save(fh, np.concatenate([[rows], tokens.lengths, tokens.pad_steps, tokens.flat]).astype(np.int32))


def _load_scratch(scratch: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with open(scratch, "rb") as fh:
        data = np.load(fh)
    rows = int(data[0])
    return data[1 + 2 * rows :], data[1 : 1 + rows], data[1 + rows : 1 + 2 * rows]


class _TokenStore:
    """Both stages in this process: token arrays stay in memory up to ``budget`` bytes, beyond it in token files.

    Writing and reading back a token file per data file costs more than a small
    file's whole tokenization; a large dataset still never holds more than the budget.
    """

    def __init__(self, budget: int):
        self.budget, self.held, self.kept = budget, 0, {}

    def tokenize(self, jobs: list[FileJob]) -> list[FileSummary]:
        """Tokenize a group of files in one pass (``_tokens``); one summary per file."""
        t0 = time.perf_counter()
        summaries = []
        for job, tokens in zip(jobs, _tokenize(jobs)):
            size = tokens.flat.nbytes + tokens.lengths.nbytes + tokens.pad_steps.nbytes
            if self.held + size <= self.budget:
                self.kept[job.scratch] = tokens
                self.held += size
            else:
                _save_scratch(job.scratch, tokens, job.rows)
            summaries.append(tokens.summary(job, t0))
        return summaries

    def write(self, args) -> int:
        src, scratch, dst, length, pad_id = args
        tokens = self.kept.pop(scratch, None)  # writer threads pop distinct keys
        if tokens is None:
            return write_file(*args)
        return _write_rows(_open(src), src, dst, tokens.flat, tokens.lengths, tokens.pad_steps, length, pad_id)


def _groups(jobs: list[FileJob], parts: int = 1) -> list[list[FileJob]]:
    """Consecutive files in groups of about one encode batch of chunk values, so small files share a call.

    There are at least ``parts`` groups (worker processes then get even shares), and the groups
    are about equal: a file joins the group its middle falls in. A group may pass the batch size
    a little; ``_tokens`` still encodes it in batches.
    """
    sizes = np.array([job.rows * job.horizon * job.action_dim for job in jobs], dtype=np.float64)
    total = float(sizes.sum())
    if total == 0:
        return [list(jobs)] if jobs else []
    n = max(1, parts, int(np.ceil(total / FLOATS_PER_BATCH)))
    middle = np.cumsum(sizes) - sizes / 2
    which = np.minimum(n - 1, (middle * n / total).astype(np.int64))
    groups = [[] for _ in range(n)]
    for job, g in zip(jobs, which.tolist()):
        groups[g].append(job)
    return [g for g in groups if g]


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
    flat, lengths, pads = _load_scratch(scratch)
    return _write_rows(_open(src), src, dst, flat, lengths, pads, length, pad_id)


def _open(src: str):
    try:
        return parquet_file(src)
    except Exception as exc:
        raise DatasetError(f"{src}: not a readable parquet file ({_short(exc)}); restore this file.") from None


def encode_file(job: FileJob, dst: str, length: int, pad_id: int) -> FileSummary:
    """Tokenize one data file and write ``dst`` in one pass, for codes whose length L is known beforehand.

    Every sequence must have exactly ``length`` ids (Action Bins: H x D); only
    the action column is read, and no token file is written.
    """
    t0 = time.perf_counter()
    pf, table = _read(job.src, [job.action_key])
    [tokens] = _tokens([_rows(job, table.column(job.action_key))])
    del table
    bad = np.flatnonzero(tokens.lengths != length)
    if bad.size:
        raise AdvtokError(f"{job.src}: frame {int(bad[0])} has {int(tokens.lengths[bad[0]])} tokens, expected {length}; "
                          "this code's length is not fixed")
    _write_rows(pf, job.src, dst, tokens.flat, tokens.lengths, tokens.pad_steps, length, pad_id)
    return tokens.summary(job, t0)


def _padded(flat: np.ndarray, lengths: np.ndarray, length: int, pad_id: int) -> np.ndarray:
    """Sequences (flat + lengths) as (n, length) int32, right-padded with ``pad_id``."""
    n = len(lengths)
    if flat.size == n * length:  # every sequence is full: nothing to pad
        return flat.reshape(n, length)
    out = np.full((n, length), pad_id, dtype=np.int32)
    out[np.arange(length)[None, :] < lengths[:, None]] = flat  # a row-major mask walks flat in order
    return out


def _write_rows(pf, src: str, dst: str, flat, lengths, pads, length: int, pad_id: int) -> int:
    """Write ``dst``: the data file ``src`` (opened as ``pf``) with the token columns appended.

    The source's column chunks are copied as bytes and only the new columns are
    encoded (``parquet_append``); a file that cannot take appended columns that
    way is rewritten instead, row group by row group. Either way the row groups,
    column order, types and compression of the source are kept.
    """
    pa = _pa()
    import pyarrow.parquet as pq

    md = pf.metadata
    compression = md.row_group(0).column(0).compression.lower() if md.num_row_groups and md.num_columns else "snappy"
    compression = compression if compression in ("snappy", "gzip", "brotli", "zstd", "lz4", "none") else "snappy"
    schema = pf.schema_arrow
    new_schema = pa.schema([
        pa.field(TOKENS_COLUMN, pa.list_(pa.int32(), length)),
        pa.field(TOKEN_LEN_COLUMN, pa.int32()),
        pa.field(PAD_STEPS_COLUMN, pa.int32()),
    ])
    out_schema = pa.schema(list(schema) + list(new_schema), metadata=_hf_metadata(schema.metadata, length))
    columns = [_padded(flat, lengths, length, pad_id), np.ascontiguousarray(lengths, dtype=np.int32),
               np.ascontiguousarray(pads, dtype=np.int32)]

    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    sizes = [md.row_group(g).num_rows for g in range(md.num_row_groups)]
    if sizes:
        try:
            new = _token_file(columns, sizes, new_schema)
            append_columns(src, new, _empty_file(out_schema), dst)
            check = pq.ParquetFile(dst).metadata
            if check.num_rows == md.num_rows and check.num_columns == md.num_columns + 3:
                return md.num_rows
        except (Unsupported, IndexError, OSError, ValueError):
            pass
    row = 0  # the general way: decode and re-encode every row group
    with pq.ParquetWriter(dst, out_schema, compression=compression) as writer:
        for g in range(max(1, md.num_row_groups)):
            part = pf.read_row_group(g, **READ) if md.num_row_groups else schema.empty_table()
            n = part.num_rows
            arrays = list(part.columns) + _token_arrays(columns, row, n)
            writer.write_table(pa.Table.from_arrays(arrays, schema=out_schema), row_group_size=max(1, n))
            row += n
    return row


def _token_arrays(columns: list, row: int, n: int) -> list:
    """Rows row..row+n-1 of the token columns (padded ids (N, L), lengths, padded steps) as arrow arrays."""
    pa = _pa()
    tokens, lengths, pads = (c[row : row + n] for c in columns)
    return [pa.FixedSizeListArray.from_arrays(_int32(tokens.reshape(-1)), tokens.shape[1]), _int32(lengths), _int32(pads)]


def _token_file(columns: list, sizes: list[int], new_schema) -> bytes:
    """The token columns alone as a parquet file with the source's row-group sizes.

    ``int32_columns`` lays them out directly; what it does not take (an empty row group, say)
    pyarrow's writer does, so the source's columns are still spliced in as bytes either way.
    """
    try:
        return int32_columns(columns, sizes, _empty_file(new_schema))
    except Unsupported:
        import pyarrow.parquet as pq

        pa, buf, row = _pa(), io.BytesIO(), 0
        with pq.ParquetWriter(buf, new_schema, compression="zstd") as writer:
            for n in sizes:
                writer.write_table(pa.Table.from_arrays(_token_arrays(columns, row, n), schema=new_schema),
                                   row_group_size=max(1, n))
                row += n
        return buf.getvalue()


_EMPTY_FILES: dict[bytes, bytes] = {}


def _empty_file(schema) -> bytes:
    """A parquet file of no rows with ``schema`` (its footer holds the metadata pyarrow writes for it).

    The files of one dataset share their schema, so it is made once per process.
    """
    import pyarrow.parquet as pq

    key = schema.serialize().to_pybytes()
    data = _EMPTY_FILES.get(key)
    if data is None:  # a local, not a second lookup: writer threads may clear the cache between the two
        buf = io.BytesIO()
        pq.ParquetWriter(buf, schema).close()
        data = buf.getvalue()
        if len(_EMPTY_FILES) > 8:  # a run needs two: the output schema and the token columns'
            _EMPTY_FILES.clear()
        _EMPTY_FILES[key] = data
    return data


def _int32(values: np.ndarray):
    """An arrow int32 array viewing a numpy array (``pa.array`` would import pandas: 0.4 s per process)."""
    pa = _pa()
    values = np.ascontiguousarray(values, dtype=np.int32)
    return pa.Array.from_buffers(pa.int32(), len(values), [None, pa.py_buffer(values)])


def _write_jobs(group: list[tuple]) -> list[int]:
    return [write_file(*args) for args in group]


def _encode_job(args) -> FileSummary:
    return encode_file(*args)


def _encode_jobs(group: list[tuple]) -> list[FileSummary]:
    return [encode_file(*args) for args in group]


# --------------------------------------------------------------------------- the whole dataset


def _check_out(src: LeRobotSource, tok_dir: Path, out: Path, overwrite: bool) -> Path:
    """Refuse an --out that overlaps the inputs, or that exists and is not to be replaced; its real path."""
    return prepare(out, kind="dataset", overwrite=overwrite, sources=[*src.inputs, tok_dir], option="--out")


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
    progress = progress or _noop
    t0 = time.perf_counter()
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise DatasetError(f"--workers must be a whole number of processes, at least 1; got {workers!r}. "
                           "Leave it out for one per core.")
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
    out = _check_out(src, tok_dir, out, overwrite)
    engines.check_engine(engine)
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
        scratch = tmp / ".advtok-scratch"
        (tmp / "meta").mkdir(parents=True)
        tok_copy = tmp / TOKENIZER_DIR
        if changed:
            tok_copy.mkdir()
            tok.write_into(tok_copy)
        else:
            shutil.copytree(tok_dir, tok_copy)
        jobs = file_jobs(src, H, tok_copy, scratch)
        _TOKENIZERS[str(tok_copy)] = tok  # this process has it loaded already (and forked workers inherit it)
        fixed = _fixed_length(tok, H, src.action_dim)
        if workers is None:
            workers = (os.cpu_count() or 1) if tok.vlm is None else 1
        local = lambda: _pool(workers, len(jobs), str(tok_copy), fork=tok.vlm is None)  # noqa: E731
        with engines.pool(engine, local, ray_address=ray_address, cpus=workers) as pool:
            if fixed:  # L is known before any file is read: one pass, each file read once
                L = fixed
                if pool is None:  # threads over files
                    with _threads(len(jobs)) as threads:
                        summaries = _run(_encode_job, [(j, str(tmp / j.rel), L, pad_id) for j in jobs], threads,
                                         "encode", progress)
                else:  # a task per group of files, which pays for a task's overhead (a Ray task's above all)
                    groups = [[(j, str(tmp / j.rel), L, pad_id) for j in g]
                              for g in _groups(jobs, parts=2 * getattr(pool, "slots", workers))]
                    summaries = [s for g in _run(_encode_jobs, groups, pool, "encode", progress, size=len) for s in g]
            else:  # L is the longest sequence: tokenize every file (small files in groups), then write
                store = _TokenStore(TOKENS_IN_MEMORY) if pool is None else None
                groups = _groups(jobs, parts=1 if pool is None else 2 * getattr(pool, "slots", workers))  # even shares
                summaries = [s for group in _run(store.tokenize if store else tokenize_files, groups, pool, "tokenize",
                                                 progress, size=len) for s in group]
                L = max(1, max((s.max_len for s in summaries), default=1))
                writes = [[(j.src, j.scratch, str(tmp / j.rel), L, pad_id) for j in g] for g in groups]
                if store:  # threads over files
                    with _threads(len(jobs)) as threads:
                        _run(store.write, [w for g in writes for w in g], threads, "write", progress)
                else:  # a task per group, as in the first stage
                    _run(_write_jobs, writes, pool, "write", progress, size=len)
        shutil.rmtree(scratch, ignore_errors=True)
        _copy_other_files(src, tmp, progress, unchanged)
        frames = src.total_frames
        total_tokens = sum(s.total_tokens for s in summaries)
        clipped_norm = np.sum([s.clipped_normalization for s in summaries], axis=0).astype(int).tolist()
        clipped_code = int(sum(s.clipped_code_range for s in summaries))
        padded = int(sum(s.padded_frames for s in summaries))
        clip_share, clip_warnings = clip_report(clipped_norm, clipped_code, frames * H * src.action_dim, tok)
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
                "clipped_share": clip_share,
            },
            "warnings": list(src.warnings) + clip_warnings,
        }
        (tmp / ADVTOK_META).write_text(json.dumps(meta, indent=2) + "\n")  # last: it marks the output as advtok's
    seconds = time.perf_counter() - t0
    lengths_mean = total_tokens / max(1, frames)
    return EncodeResult(
        out=str(out), dataset=str(src.root), codebase_version=src.version, scheme=tok.scheme, horizon=H,
        action_key=action_key, frames=frames, episodes=src.total_episodes, files=len(src.files),
        token_length=L, pad_id=pad_id,
        tokens_per_frame={"mean": lengths_mean, "max": L},
        padded_frames=padded,
        clipped={"normalization_per_dim": clipped_norm, "normalization_total": int(sum(clipped_norm)), "code_range": clipped_code,
                 "share": clip_share},
        seconds=seconds, frames_per_second=frames / seconds if seconds > 0 else float("inf"),
        warnings=list(src.warnings) + clip_warnings,
    )


CLIP_WARN_SHARE = 0.001  # encode warns when more than this share of the chunk values clipped


class ClipShareWarning(DatasetWarning, ClipWarning):
    """Encoding a dataset clipped more than ``CLIP_WARN_SHARE`` of its values (shown by the CLI, recorded
    in ``meta/advtok.json``)."""


def clip_report(clipped_norm: list[int], clipped_code: int, values: int, tok) -> tuple[float, list[str]]:
    """The share of the chunk values encoding clipped, and the warnings to record (issued here too).

    A few clipped values are the tails of a dataset a bins or vla0 grid was fitted on; more than
    0.1% means the tokenizer's range does not fit this data (fitted on another dataset, say).
    """
    total = int(sum(clipped_norm)) + int(clipped_code)
    share = total / values if values else 0.0
    if share <= CLIP_WARN_SHARE:
        return share, []
    dims = [f"dim {j}: {c}" for j, c in enumerate(clipped_norm) if c]
    msg = (f"encoding clipped {total:,} of {values:,} chunk values ({share:.2%}, more than {CLIP_WARN_SHARE:.1%}): "
           f"{int(sum(clipped_norm)):,} at the normalization range" + (f" ({', '.join(dims[:8])}"
           + (", ..." if len(dims) > 8 else "") + ")" if dims else "") + f", {int(clipped_code):,} beyond the code range. "
           "The tokenizer's fitted range does not cover this data (was it fitted on another dataset?); "
           "refit it on this dataset with 'advtok fit-bpe', or check the data")
    warnings.warn(ClipShareWarning(msg), stacklevel=3)
    return share, [msg]


def _version() -> str:
    try:
        return metadata.version("advtok")
    except Exception:  # running from a source tree
        return getattr(advtok, "__version__", "unknown")


def _fixed_length(tok, horizon: int, action_dim: int) -> int | None:
    """L when every chunk's sequence has the same length whatever the actions (Action Bins: H x D ids)."""
    return horizon * action_dim if tok.scheme == "bins" else None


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
    warnings.simplefilter("ignore")  # workers report clipping in their summaries, not as warnings
    # The processes share the cores: each gets its share of threads, and oversubscribing them costs time.
    os.environ["TOKENIZERS_PARALLELISM"] = "false"
    _parallel.THREADS = threads
    _tokenizer(tokenizer_dir)


@contextmanager
def _pool(workers: int, jobs: int, tokenizer_dir: str, fork: bool = False):
    """One process pool for both stages.

    A spawned worker starts an interpreter, imports advtok and loads the
    tokenizer (about 1 s, which is more than the whole work of a small dataset).
    With ``fork`` (and where the platform has it) workers are forked instead and
    inherit the loaded tokenizer. Callers pass ``fork`` only for tokenizers
    without a VLM tokenizer: the tokenizers library's threads do not survive a
    fork, so those still spawn. advtok's own threads (the BPE stage's) live only
    inside one encode call, so none is running when the pool forks.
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
def _threads(jobs: int):
    """Threads over files in this process, for stages that mostly run without the GIL (pyarrow, numpy)."""
    n = min(_parallel.THREADS, jobs)
    if n <= 1:
        yield None
        return
    with cf.ThreadPoolExecutor(n) as pool:
        yield pool


def _run(fn, items: list, pool, stage: str, progress: Progress, size: Callable = lambda item: 1) -> list:
    """Map ``fn`` over ``items`` in order, in ``pool`` (None = this process); progress counts ``size(item)``."""
    results: list = [None] * len(items)
    sizes = [size(item) for item in items]
    total, done = sum(sizes), 0
    progress(stage, 0, total)
    if pool is None:
        for i, item in enumerate(items):
            results[i] = fn(item)
            done += sizes[i]
            progress(stage, done, total)
        return results
    futures = {pool.submit(fn, item): i for i, item in enumerate(items)}
    try:
        for fut in cf.as_completed(futures):
            results[futures[fut]] = fut.result()
            done += sizes[futures[fut]]
            progress(stage, done, total)
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    return results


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
