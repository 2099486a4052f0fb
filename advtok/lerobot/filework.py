"""The per-file work of ``advtok encode``: one data file in, its token columns and a small summary out.

Every function here is a pure function of one data file (or a few small files
of one dataset) and the tokenizer artifact, so an engine can run it anywhere
the paths resolve (``encode.py`` decides where: this process, worker
processes, Ray tasks):

- ``tokenize_file`` / ``tokenize_files``: a ``FileJob`` in, a token file
  (``job.scratch``) and a ``FileSummary`` out; small files share encode calls;
- ``write_file``: a data file, its token file and the dataset's L in, the data
  file with the token columns appended out;
- ``encode_file``: both in one pass, for codes whose L is known beforehand
  (Action Bins).

Where the time goes is the parquet reading and writing and the core's encode:
every action is normalized once (not H times, once per chunk it is in), and
row-wise codes encode every row once and gather the chunks.

>>> summary = tokenize_file(job)  # doctest: +SKIP
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass

import numpy as np

import advtok
from advtok import fs
from advtok.errors import AdvtokError, DatasetError, first_line, require
from advtok.lerobot.chunks import chunk_index, frame_bounds, row_multiplicity
from advtok.lerobot.layouts import PAD_STEPS_COLUMN, TOKEN_LEN_COLUMN, TOKENS_COLUMN
from advtok.lerobot.parquet_append import FooterError, append_columns
from advtok.lerobot.reader import READ, actions_from_column, open_parquet, parquet_file, read_columns

FLOATS_PER_BATCH = 1 << 21  # 16 MB of float64 chunk values per encode call; small files are grouped up to it
MIN_BATCH_ROWS = 256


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
    """What one file's work reports back to the driver (small: it crosses process and task borders)."""

    rel: str
    rows: int
    max_len: int
    total_tokens: int
    padded_frames: int
    clipped_normalization: list[int]
    clipped_code_range: int
    seconds: float
    rewritten: str | None = None  # set by the write: the ``_rewrite_case`` if the file was rewritten whole


def _pa():
    return require("pyarrow", "lerobot", "Writing LeRobot datasets")


# --------------------------------------------------------------------------- tokenizing

_TOKENIZERS: dict[str, object] = {}


def tokenizer_at(path: str):
    """The tokenizer artifact at ``path``, loaded once per process."""
    tok = _TOKENIZERS.get(path)
    if tok is None:
        tok = _TOKENIZERS[path] = advtok.load(path)
    return tok


def keep_tokenizer(path: str, tok) -> None:
    """Record that ``tok`` is the artifact at ``path``: the driver has it loaded, and forked workers inherit it."""
    _TOKENIZERS[path] = tok


def _read(path: str, column: str):
    """A data file's footer and its table of ``column``."""
    pf = open_parquet(path)  # not pq.read_table: that imports pyarrow.dataset and pandas (0.3 s per process)
    return pf, read_columns(pf, path, [column])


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


def _chunk_count(count, rows: np.ndarray, job: FileJob, of_rows):
    """An elementwise ``count`` summed over the values of every chunk of ``job``'s file, computed from its rows.

    Row r occurs ``weight[r]`` times in the chunks (``row_multiplicity``); most rows occur exactly H
    times, so this counts all rows H times and corrects for the few that occur more (episode ends)
    or less (episode starts). ``of_rows`` is ``count(rows)``, which the caller has already.
    """
    horizon = job.horizon
    weight = row_multiplicity(job.episodes, job.rows, horizon)
    total = horizon * of_rows
    more, less = weight > horizon, weight < horizon
    if more.any():
        total = total + count(np.repeat(rows[more], weight[more] - horizon, axis=0))
    if less.any():
        total = total - count(np.repeat(rows[less], horizon - weight[less], axis=0))
    return total


@dataclass
class _Rows:
    """One file's actions normalized once per row, and where every frame's chunk starts and stops."""

    job: FileJob
    z: np.ndarray  # (rows, D)
    clipped_normalization: np.ndarray  # int64 (D,), counted over chunk values
    start: np.ndarray
    stop: np.ndarray


def _rows(job: FileJob, column) -> _Rows:
    """The file's actions normalized once per row, and what normalizing every chunk would clip, per dim.

    Normalization is elementwise, so gathering chunks from normalized rows gives
    exactly the values ``Tokenizer.encode`` normalizes, at 1/H of the work.
    Clipping is counted over chunk values, as encoding the chunks counts it.
    """
    tok = tokenizer_at(job.tokenizer_dir)
    actions = actions_from_column(column, job.action_dim, job.src, job.action_key)
    z, counts = tok.normalize_counted(actions, check=False)  # without normalization: the input as it is
    if np.any(counts):
        counts = _chunk_count(lambda r: tok.normalize_counted(r, check=False)[1], actions, job, of_rows=counts)
    return _Rows(job, z, np.asarray(counts, dtype=np.int64), *frame_bounds(job.episodes, job.rows))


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
    tok = tokenizer_at(files[0].job.tokenizer_dir)
    if tok.row_wise:  # a chunk's ids are its steps' ids: each row is encoded once and gathered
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
                clipped_code = int(_chunk_count(lambda r: tok.encode_normalized(r[None])[2], z, job, clipped_rows))
    except AdvtokError as exc:
        raise DatasetError(f"{job.src}: could not be tokenized: {exc}") from None
    idx, pad = chunk_index(start, stop, job.horizon)
    flat = step_ids[idx].reshape(-1)
    lengths = np.full(rows, job.horizon * d, dtype=np.int32)
    return _Tokens(flat, lengths, pad, clipped_norm, clipped_code)


def _tokenize(jobs: list[FileJob], keep) -> list[FileSummary]:
    """Tokenize a group of files in one pass (``_tokens``) and hand each file's tokens to ``keep(job, tokens)``
    (a token file, memory, an engine's store); one summary per file."""
    t0 = time.perf_counter()
    files = [_rows(job, _read(job.src, job.action_key)[1].column(job.action_key)) for job in jobs]
    summaries = []
    for job, tokens in zip(jobs, _tokens(files)):
        keep(job, tokens)
        summaries.append(tokens.summary(job, t0))
    return summaries


def tokenize_file(job: FileJob) -> FileSummary:
    """Tokenize the chunk of every frame of one data file; write ``job.scratch`` (.npy).

    A pure function of the file and the tokenizer: the token file holds the
    per-frame lengths, the per-frame padded-step counts and the flat ids.
    """
    return tokenize_files([job])[0]


def tokenize_files(jobs: list[FileJob]) -> list[FileSummary]:
    """``tokenize_file`` for several files of one dataset in one pass: small files share encode calls."""
    return _tokenize(jobs, _save_scratch)


def _pack(tokens: _Tokens, rows: int) -> np.ndarray:
    """One file's token columns as one array (what a token file holds): rows, lengths, padded steps, ids.

    uint16 where every number fits (FAST's ids, lengths and a file's rows mostly do), else int32: half the
    bytes to copy into Ray's object store (or a token file) and back. The writer widens them to int32.
    """
    parts = [np.asarray([rows]), tokens.lengths, tokens.pad_steps, tokens.flat]
    small = all(p.size == 0 or (int(p.min()) >= 0 and int(p.max()) <= 0xFFFF) for p in parts)
    out = np.empty(sum(p.size for p in parts), dtype=np.uint16 if small else np.int32)
    np.concatenate(parts, out=out, casting="unsafe")  # in range: checked above, or int32 as before
    return out


def _unpack(data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_pack``'s array back as (flat ids, lengths, padded steps), views of it."""
    rows = int(data[0])
    return data[1 + 2 * rows :], data[1 : 1 + rows], data[1 + rows : 1 + 2 * rows]


def _save_scratch(job: FileJob, tokens: _Tokens) -> None:
    # Through advtok.fs: with an object store's --out the token file lies in the store, under the unfinished
    # output, so the task that writes the data file may run on another machine than the one that tokenized it.
    path = fs.resolve(job.scratch)
    path.parent.mkdir(parents=True, exist_ok=True)
    with fs.open_output(path) as fh:
        np.save(fh, _pack(tokens, job.rows))


def _load_scratch(scratch: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Read whole (one request to a store; np.load on a store's file would make one per header field).
    return _unpack(np.load(io.BytesIO(fs.resolve(scratch).read_bytes())))


def tokenize_kept(jobs: list[FileJob]) -> tuple[list[FileSummary], list[np.ndarray]]:
    """``tokenize_files`` for an engine that keeps results for later tasks itself (Ray's object store,
    ``engines.keeps``): the summaries, and each file's token columns as one array (``_pack``), no token file."""
    packed: list[np.ndarray] = []
    summaries = _tokenize(jobs, lambda job, tokens: packed.append(_pack(tokens, job.rows)))
    return summaries, packed


class TokenStore:
    """Both stages in this process: token arrays stay in memory up to ``budget`` bytes, beyond it in token files.

    Writing and reading back a token file per data file costs more than a small
    file's whole tokenization; a large dataset still never holds more than the budget.
    """

    def __init__(self, budget: int):
        self.budget, self.held, self.kept = budget, 0, {}

    def tokenize(self, jobs: list[FileJob]) -> list[FileSummary]:
        """Tokenize a group of files in one pass (``_tokens``); one summary per file."""
        return _tokenize(jobs, self._keep)

    def _keep(self, job: FileJob, tokens: _Tokens) -> None:
        size = tokens.flat.nbytes + tokens.lengths.nbytes + tokens.pad_steps.nbytes
        if self.held + size <= self.budget:
            self.kept[job.scratch] = tokens
            self.held += size
        else:
            _save_scratch(job, tokens)

    def write(self, group: list[tuple]) -> list[str | None]:
        """``write_files``, taking the token arrays kept in memory where there are any."""
        out = []
        for src, scratch, dst, length, pad_id in group:
            tokens = self.kept.pop(scratch, None)  # writer threads pop distinct keys
            arrays = _load_scratch(scratch) if tokens is None else (tokens.flat, tokens.lengths, tokens.pad_steps)
            out.append(_write_rows(open_parquet(src), src, dst, *arrays, length, pad_id))
        return out

# --------------------------------------------------------------------------- writing one data file


def _hf_metadata(meta: dict | None, length: int) -> dict | None:
    """Add our columns to the ``huggingface`` schema metadata in the file's own style."""
    if meta is None or b"huggingface" not in meta:
        return meta
    try:
        hf = json.loads(meta[b"huggingface"])
        feats = hf["info"]["features"]
    except (ValueError, KeyError, TypeError):
        return meta
    list_type = next((ft["_type"] for ft in feats.values()  # the file's own name for a fixed-length list
                      if isinstance(ft, dict) and "length" in ft and ft.get("_type") in ("List", "Sequence")), "List")
    feats[TOKENS_COLUMN] = {"feature": {"dtype": "int32", "_type": "Value"}, "length": length, "_type": list_type}
    feats[TOKEN_LEN_COLUMN] = {"dtype": "int32", "_type": "Value"}
    feats[PAD_STEPS_COLUMN] = {"dtype": "int32", "_type": "Value"}
    hf.pop("fingerprint", None)
    out = dict(meta)
    out[b"huggingface"] = json.dumps(hf).encode()
    return out


def write_file(src: str, scratch: str, dst: str, length: int, pad_id: int) -> str | None:
    """Write ``dst``: the rows of ``src`` with the token columns from ``scratch`` appended.

    Row groups, column order, types and compression of the source are kept, and
    its column chunks are copied as bytes. Returns None, or the ``_rewrite_case``
    for which the file was rewritten whole instead.
    """
    flat, lengths, pads = _load_scratch(scratch)
    return _write_rows(open_parquet(src), src, dst, flat, lengths, pads, length, pad_id)


def encode_file(job: FileJob, dst: str, length: int, pad_id: int) -> FileSummary:
    """Tokenize one data file and write ``dst`` in one pass, for codes whose length L is known beforehand.

    Every sequence must have exactly ``length`` ids (Action Bins: H x D); only
    the action column is read, and no token file is written.
    """
    t0 = time.perf_counter()
    pf, table = _read(job.src, job.action_key)
    [tokens] = _tokens([_rows(job, table.column(job.action_key))])
    del table
    bad = np.flatnonzero(tokens.lengths != length)
    if bad.size:
        raise AdvtokError(f"{job.src}: frame {int(bad[0])} has {int(tokens.lengths[bad[0]])} tokens, expected {length}; "
                          "this code's length is not fixed")
    rewritten = _write_rows(pf, job.src, dst, tokens.flat, tokens.lengths, tokens.pad_steps, length, pad_id)
    summary = tokens.summary(job, t0)
    summary.rewritten = rewritten
    return summary


def _padded(flat: np.ndarray, lengths: np.ndarray, length: int, pad_id: int) -> np.ndarray:
    """Sequences (flat + lengths) as (n, length) int32, right-padded with ``pad_id``."""
    n = len(lengths)
    if flat.size == n * length:  # every sequence is full: nothing to pad
        return flat.reshape(n, length)
    out = np.full((n, length), pad_id, dtype=np.int32)
    out[np.arange(length)[None, :] < lengths[:, None]] = flat  # a row-major mask walks flat in order
    return out


# pyarrow writes a row group of at most this many rows (ParquetWriter.write_table's row_group_size), so the
# token columns of a larger source row group could not line up with it.
MAX_ROW_GROUP_ROWS = 64 * 1024 * 1024
# The data files whose token columns are not spliced in, by name: each is rewritten whole by pyarrow
# instead, and counted (``FileSummary.rewritten``, ``EncodeResult.rewritten_files``). A file the splice
# refuses for any other reason is an error, never a silent rewrite.
LARGE_ROW_GROUP = "row group over 64Mi rows"


def _rewrite_case(md) -> str | None:
    """Why a data file (its parquet metadata ``md``) is rewritten whole (``LARGE_ROW_GROUP``), or None: it is spliced."""
    if any(md.row_group(g).num_rows > MAX_ROW_GROUP_ROWS for g in range(md.num_row_groups)):
        return LARGE_ROW_GROUP
    return None


def _write_rows(pf, src: str, dst: str, flat, lengths, pads, length: int, pad_id: int) -> str | None:
    """Write ``dst``: the data file ``src`` (opened as ``pf``) with the token columns appended.

    The source's column chunks are copied as bytes and only the new columns are
    written, by pyarrow (``parquet_append``); the row groups, column order, types
    and compression of the source are kept. Returns None, or the ``_rewrite_case``
    for which the file was rewritten whole instead.
    """
    pa = _pa()
    md = pf.metadata
    schema = pf.schema_arrow
    new_schema = pa.schema([
        pa.field(TOKENS_COLUMN, pa.list_(pa.int32(), length)),
        pa.field(TOKEN_LEN_COLUMN, pa.int32()),
        pa.field(PAD_STEPS_COLUMN, pa.int32()),
    ])
    out_schema = pa.schema(list(schema) + list(new_schema), metadata=_hf_metadata(schema.metadata, length))
    columns = [_padded(flat, lengths, length, pad_id), np.ascontiguousarray(lengths, dtype=np.int32),
               np.ascontiguousarray(pads, dtype=np.int32)]
    dst = fs.resolve(dst)  # a local path, or a URI (advtok.fs)
    dst.parent.mkdir(parents=True, exist_ok=True)
    sizes = [md.row_group(g).num_rows for g in range(md.num_row_groups)]
    case = _rewrite_case(md)
    if case is not None:  # every row group of the source decoded and encoded again, the token columns added
        where, filesystem = fs.arrow_output(dst)
        _write_groups(where, out_schema, columns, sizes, _compression(md), filesystem, source=pf)
        return case
    token_file = io.BytesIO()  # the token columns alone, with the source's row-group sizes (empty ones too)
    try:
        _write_groups(token_file, new_schema, columns, sizes, _compression(md))
        append_columns(src, token_file.getvalue(), _empty_file(out_schema), dst)
        check = parquet_file(dst).metadata
        written = (check.num_rows, check.num_columns)
    except FooterError as exc:
        raise DatasetError(f"{src}: advtok cannot append the token columns to this file's footer ({exc}). A copy "
                           "written by pyarrow (decrypted, if it is encrypted) is one it takes; if the file is not "
                           "encrypted, please report it.") from None
    except AdvtokError:  # an object store refused a read or a write: its message says what to check
        raise
    except Exception as exc:  # pyarrow refused what the splice wrote: a bug in the footer codec
        written = f"an unreadable file ({first_line(exc, 200)})"
    if written != (md.num_rows, md.num_columns + 3):
        raise DatasetError(f"{src}: appending the token columns gave {written}, expected {md.num_rows} rows and "
                           f"{md.num_columns + 3} columns. This is an advtok bug: please report it with this file.")
    return None


def _write_groups(where, schema, columns: list, sizes: list[int], compression: str, filesystem=None,
                  source=None) -> None:
    """Write a parquet file of ``schema`` at ``where``: row groups of ``sizes`` rows holding the token
    columns, after the columns of the same row group of ``source`` (a ParquetFile) when one is given."""
    import pyarrow.parquet as pq

    pa, row = _pa(), 0
    with pq.ParquetWriter(where, schema, filesystem=filesystem, compression=compression) as writer:
        for g, n in enumerate(sizes):
            arrays = list(source.read_row_group(g, **READ).columns) if source is not None else []
            writer.write_table(pa.Table.from_arrays(arrays + _token_arrays(columns, row, n), schema=schema),
                               row_group_size=max(1, n))
            row += n


def _token_arrays(columns: list, row: int, n: int) -> list:
    """Rows row..row+n-1 of the token columns (padded ids (N, L), lengths, padded steps) as arrow arrays."""
    pa = _pa()
    tokens, lengths, pads = (c[row : row + n] for c in columns)
    return [pa.FixedSizeListArray.from_arrays(_int32(tokens.reshape(-1)), tokens.shape[1]), _int32(lengths), _int32(pads)]


def _compression(md) -> str:
    """The source's compression (that of its first column chunk), which the token columns get too."""
    compression = md.row_group(0).column(0).compression.lower() if md.num_row_groups and md.num_columns else "snappy"
    return compression if compression in ("snappy", "gzip", "brotli", "zstd", "lz4", "none") else "snappy"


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


# Work units as a pool submits them: one argument each, a group of argument tuples (one per file) for one task.


def write_files(group: list[tuple]) -> list[str | None]:
    """``write_file`` for a group of (src, scratch, dst, length, pad_id)."""
    return [write_file(*args) for args in group]


def write_kept(group: list[tuple], packed: list[np.ndarray]) -> list[str | None]:
    """``write_files`` for a group that ``tokenize_kept`` tokenized into ``packed`` (no token files)."""
    return [_write_rows(open_parquet(src), src, dst, *_unpack(data), length, pad_id)
            for (src, _, dst, length, pad_id), data in zip(group, packed, strict=True)]


def encode_files(group: list[tuple]) -> list[FileSummary]:
    """``encode_file`` for a group of (job, dst, length, pad_id)."""
    return [encode_file(*args) for args in group]

