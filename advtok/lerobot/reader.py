"""Read LeRobot v2.0 / v2.1 / v3.0 datasets with pyarrow, one data file at a time.

Opening a dataset reads ``meta/info.json`` plus the footer and the
``episode_index`` column of every data file, so every file's episodes and row
count are known before any action is read. Actions are then read file by file;
the whole dataset is never in memory.

Where ``info.json`` disagrees with the data (counts, shapes, dtypes, missing
columns) the reader warns and the data wins.

>>> src = open_dataset("fixtures/tiny-lerobot")          # doctest: +SKIP
>>> src.action_dim, src.total_frames                      # doctest: +SKIP
(6, 600)
>>> actions = read_actions(src, src.files[0])             # doctest: +SKIP
"""

from __future__ import annotations

import json
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from advtok import fs
from advtok.errors import AdvtokError, DatasetError, first_line, require
from advtok.fs import walk
from advtok.lerobot.layouts import ADDED_COLUMNS, INFO_PATH, Layout, layout_for


class DatasetWarning(UserWarning):
    """The dataset's metadata disagrees with its data; the data was used."""


try:  # imported with the package where installed, like any dependency; without it, the first read says what to install
    import pyarrow.parquet as pq
except ImportError:  # pragma: no cover - depends on the environment
    pq = None


def _pa():
    return require("pyarrow", "lerobot", "Reading LeRobot datasets")


@dataclass(frozen=True)
class Episode:
    """A contiguous run of rows of one episode inside one data file."""

    index: int  # episode_index (from the column, or from the file name)
    start: int  # first row, within the file
    stop: int  # one past the last row, within the file

    @property
    def length(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class DataFile:
    """One parquet data file of a dataset."""

    path: Path  # or an ``advtok.fs.ObjectPath``
    rel: str  # path relative to the dataset root, with forward slashes
    rows: int
    episodes: tuple[Episode, ...]


@dataclass
class LeRobotSource:
    """An opened dataset: metadata, data files and what was noticed while reading."""

    root: Path  # or an ``advtok.fs.ObjectPath`` for a dataset in an object store
    info: dict
    layout: Layout
    fps: float | None
    action_key: str
    action_dim: int
    files: list[DataFile]
    warnings: list[str] = field(default_factory=list)
    columns: tuple[str, ...] = ()  # the first data file's columns
    links: tuple[Path, ...] = ()  # real paths that the dataset's symlinks lead to (inputs too)

    @property
    def inputs(self) -> tuple[Path, ...]:
        """Every folder or file this dataset's data is read from: outputs must lie outside all of them."""
        return (self.root, *self.links)

    @property
    def total_frames(self) -> int:
        return sum(f.rows for f in self.files)

    @property
    def total_episodes(self) -> int:
        return sum(len(f.episodes) for f in self.files)

    @property
    def version(self) -> str:
        return self.layout.version

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        warnings.warn(message, DatasetWarning, stacklevel=3)


def _load_info(root: Path) -> dict:
    info_path = root / INFO_PATH
    if not root.is_dir():
        raise DatasetError(
            f"{root}: no such folder; expected a LeRobot dataset folder holding meta/info.json "
            "and data/. Check the DATASET path."
        )
    if not info_path.is_file():
        raise DatasetError(
            f"{info_path}: not found; a LeRobot dataset keeps its metadata there. "
            "Point DATASET at the folder that holds meta/ and data/."
        )
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{info_path}: not readable JSON ({exc}); restore the file from the original dataset.") from None
    if not isinstance(info, dict):
        raise DatasetError(f"{info_path}: expected a JSON object, got {type(info).__name__}; restore the file.")
    features = info.get("features")
    if features is not None and not isinstance(features, dict):
        raise DatasetError(f"{info_path}: \"features\" must be an object mapping column names to their dtype and "
                           f"shape, got {type(features).__name__}; restore the file from the original dataset.")
    for key, feature in (features or {}).items():
        if not isinstance(feature, dict) or not isinstance(feature.get("shape", []), (list, type(None))):
            raise DatasetError(f"{info_path}: features[{key!r}] must be an object with a list \"shape\", got "
                               f"{json.dumps(feature)[:80]}; restore the file from the original dataset.")
    return info


# Reading a local data file: no read-ahead of coalesced ranges (pre_buffer, meant for object stores) and,
# on each read, no thread pool for a column or two. For LeRobot's small files that halves the read time.
READ = {"use_threads": False}


def parquet_file(path):
    """``pyarrow.parquet.ParquetFile`` opened for reading a data file (raises pyarrow's errors).

    ``path`` may be a URI: in an object store, the coalesced reads of ``pre_buffer`` save round trips.
    """
    _pa()  # the lerobot extra (pyarrow), or an error that names it
    path = fs.resolve(path)
    return pq.ParquetFile(fs.arrow_file(path), pre_buffer=not fs.is_local(path))


def open_parquet(path):
    """``parquet_file``, with a damaged file as a one-line ``DatasetError`` naming it."""
    try:
        return parquet_file(path)
    except AdvtokError:  # an object store's own error says what to check
        raise
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError for damaged files
        raise DatasetError(
            f"{path}: not a readable parquet file ({first_line(exc, 200)}); re-download or restore this file "
            "from the original dataset."
        ) from None


def read_columns(pf, path, columns: list[str]):
    """The table of ``columns`` of the data file ``pf`` (opened from ``path``); a failed read is a one-line error."""
    try:
        return pf.read(columns=columns, **READ)
    except AdvtokError:  # an object store's own error says what to check
        raise
    except Exception as exc:
        raise DatasetError(f"{path}: column {columns[0]!r} could not be read ({first_line(exc, 200)}); "
                           "re-download or restore this file.") from None


def _is_float_list(arrow_type) -> bool:
    t = _pa().types
    is_list = t.is_fixed_size_list(arrow_type) or t.is_list(arrow_type) or t.is_large_list(arrow_type)
    return is_list and t.is_floating(arrow_type.value_type)


def to_numpy(arr) -> np.ndarray:
    """A primitive arrow array as numpy, read from its buffer.

    pyarrow's own ``to_numpy`` imports pandas when it is installed (0.8 s per
    process, and every worker is a process); the buffer view does not.
    """
    pa = _pa()
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if arr.null_count or not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type)):
        return np.asarray(arr.to_numpy(zero_copy_only=False))
    t = arr.type
    kind = "f" if pa.types.is_floating(t) else ("i" if pa.types.is_signed_integer(t) else "u")
    dtype = np.dtype(f"{kind}{t.bit_width // 8}")
    return np.frombuffer(arr.buffers()[1], dtype=dtype)[arr.offset : arr.offset + len(arr)]


_EPISODE_IN_NAME = re.compile(r"episode_(\d+)")


def episode_runs(ids: np.ndarray) -> list[tuple[int, int, int]]:
    """(episode, first row, one past its last row) of each run of equal ``episode_index`` values."""
    if len(ids) == 0:
        return []
    cut = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate([[0], cut])
    stops = np.concatenate([cut, [len(ids)]])
    return [(int(ids[s]), int(s), int(e)) for s, e in zip(starts, stops)]


def file_episode_runs(path, number: int, rows: int) -> list[tuple[int, int, int]]:
    """The runs of a data file without an ``episode_index`` column: one episode, numbered as in the file's name
    (``episode_000012.parquet``), else by the file's position ``number``."""
    match = _EPISODE_IN_NAME.search(path.name)
    return [(int(match.group(1)) if match else number, 0, rows)] if rows else []


def _episode_runs(ids: np.ndarray, path: Path) -> list[tuple[int, int, int]]:
    """``episode_runs``, refusing an episode whose rows are not contiguous."""
    runs = episode_runs(ids)
    seen: set[int] = set()
    for ep, _, _ in runs:
        if ep in seen:
            raise DatasetError(
                f"{path}: episode_index {ep} appears in more than one separate run of rows; "
                "expected each episode's frames to be contiguous. Sort the file by episode_index, frame_index."
            )
        seen.add(ep)
    return runs


def open_dataset(root: str | Path, *, action_key: str = "action") -> LeRobotSource:
    """Open a LeRobot dataset folder and index its data files and episodes.

    Raises ``DatasetError`` (naming the file and what to do) for a missing
    ``meta/info.json``, an unknown version, a corrupt data file or an unknown
    action key.
    """
    _pa()  # the lerobot extra (pyarrow), or an error that names it
    root = fs.resolve(root).expanduser().resolve()
    info = _load_info(root)
    layout = layout_for(info.get("codebase_version"), where=str(root / INFO_PATH))
    links: list[Path] = []  # where the dataset's symlinks lead: inputs too, like the root
    data_dir = root / "data"
    paths = [p for p in walk(root, links) if p.name.endswith(".parquet") and data_dir in p.parents]
    if not paths:
        raise DatasetError(
            f"{root / 'data'}: no parquet data files found; expected {layout.data_glob}. "
            "Check that the dataset was copied completely."
        )
    fps = info.get("fps")
    usable = isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps < float("inf")
    fps = float(fps) if usable else None

    _check_listed_files(root, info, layout, {p.relative_to(root).as_posix() for p in paths})
    src = LeRobotSource(
        root=root, info=info, layout=layout, fps=fps, action_key=action_key,
        action_dim=0, files=[], links=tuple(links),
    )
    if fps is None:
        src.warn(f"{root / INFO_PATH}: no usable fps ({info.get('fps')!r}); --horizon-seconds will not work.")

    arrow_type = None
    files: list[DataFile] = []
    seen_episodes: dict[int, str] = {}
    for number, path in enumerate(paths):
        rel = path.relative_to(root).as_posix()
        pf = open_parquet(path)
        schema = pf.schema_arrow
        if action_key not in schema.names:
            candidates = [f.name for f in schema if _is_float_list(f.type)]
            hint = f"; float-list columns there: {candidates}" if candidates else ""
            raise DatasetError(
                f"{path}: no action column {action_key!r}{hint}. Pass --action-key with the right column name."
            )
        present = [c for c in ADDED_COLUMNS if c in schema.names]
        if present:
            raise DatasetError(
                f"{path}: already has advtok token columns {present}; encode the original dataset instead "
                "of an encoded copy."
            )
        ftype = schema.field(action_key).type
        if not _is_float_list(ftype):
            raise DatasetError(
                f"{path}: column {action_key!r} has type {ftype}; expected a list of floats "
                "(fixed_size_list<float>[D], list<float> or list<double>). Pass --action-key with the action column."
            )
        if arrow_type is None:
            arrow_type = ftype
            src.columns = tuple(schema.names)
        elif not ftype.equals(arrow_type):
            src.warn(f"{path}: column {action_key!r} is {ftype} here but {arrow_type} in the first file; reading both.")
        rows = pf.metadata.num_rows
        if "episode_index" in schema.names:
            runs = _episode_runs(np.asarray(to_numpy(read_columns(pf, path, ["episode_index"]).column(0))), path)
        else:
            runs = file_episode_runs(path, number, rows)
            if number == 0:
                src.warn(f"{path}: no episode_index column; treating each data file as one episode.")
        for ep, _, _ in runs:
            if ep in seen_episodes:
                raise DatasetError(
                    f"{path}: episode {ep} also appears in {seen_episodes[ep]}; expected every episode to lie in "
                    "one data file. Merge the episode's rows into one file."
                )
            seen_episodes[ep] = rel
        files.append(DataFile(path=path, rel=rel, rows=rows, episodes=tuple(Episode(*r) for r in runs)))

    src.files = files
    src.action_dim = _action_dim(src, arrow_type)
    _compare_with_info(src)
    return src


def _check_listed_files(root: Path, info: dict, layout: Layout, present: set[str]) -> None:
    """v3.0 lists each episode's data file in meta/episodes: a listed file that is missing is an error.

    Without this the episodes of a lost file would drop out silently (the
    counts that disagree are only warned about, since the data wins).
    Metadata that cannot be used for this check is left to the other checks.
    """
    if layout.version != "v3.0" or not (root / layout.episodes_meta).is_dir():
        return
    template = info.get("data_path") or layout.data_path
    listed: set[str] = set()
    try:
        for meta in walk(root / layout.episodes_meta):
            if not meta.name.endswith(".parquet"):
                continue
            t = parquet_file(meta).read(columns=["data/chunk_index", "data/file_index"], **READ)
            for c, f in zip(t.column(0).to_pylist(), t.column(1).to_pylist()):
                listed.add(template.format(chunk_index=c, file_index=f))
    except AdvtokError:
        raise
    except Exception:  # older or hand-made metadata: nothing reliable to compare with
        return
    missing = sorted(listed - present)
    if missing:
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise DatasetError(
            f"{root}: {root / layout.episodes_meta} lists data files that are missing: {', '.join(missing[:3])}{more}; "
            "restore them from the original dataset."
        )


def _action_dim(src: LeRobotSource, arrow_type) -> int:
    pa = _pa()
    if pa.types.is_fixed_size_list(arrow_type):
        return int(arrow_type.list_size)
    for f in src.files:
        if f.rows:
            col = open_parquet(f.path).read_row_group(0, columns=[src.action_key], **READ).column(0)
            lengths = list_lengths(col.combine_chunks())
            if len(lengths):
                return int(lengths[0])
    raise DatasetError(f"{src.root / 'data'}: every data file is empty; nothing to tokenize.")


def list_lengths(arr) -> np.ndarray:
    """Row lengths of a (large) list array, from its offsets.

    ``pyarrow.compute`` would do the same, but importing it costs 75 ms per
    process, more than reading a small data file.
    """
    return np.diff(to_numpy(arr.offsets))


def _compare_with_info(src: LeRobotSource) -> None:
    info, where = src.info, src.root / INFO_PATH
    for key, actual in (("total_frames", src.total_frames), ("total_episodes", src.total_episodes)):
        declared = info.get(key)
        if declared is not None and declared != actual:
            src.warn(f"{where}: {key} is {declared} but the data has {actual}; using the data.")
    declared = info.get("features") or {}
    stored = [k for k, v in declared.items() if isinstance(v, dict) and v.get("dtype") not in ("video", "image")]
    undeclared = [c for c in src.columns if c not in declared and not c.startswith("__index_level")]
    missing = [c for c in stored if c not in src.columns]
    if undeclared:
        src.warn(f"{where}: data columns {undeclared} are not declared in features; lerobot's loader will refuse them.")
    if missing:
        src.warn(f"{where}: features {missing} are declared but not in the data files; using the data's columns.")
    feature = declared.get(src.action_key)
    if feature is None:
        src.warn(f"{where}: features has no entry {src.action_key!r}; using the data's column.")
        return
    shape = feature.get("shape")
    if shape is not None and list(shape) != [src.action_dim]:
        src.warn(f"{where}: features[{src.action_key!r}].shape is {shape} but the data has {src.action_dim} dims; using the data.")


def feature_names(info: dict, key: str, dim: int) -> list[str] | None:
    """The names ``info.json`` gives the ``dim`` values of feature ``key`` (a list, or lerobot's one-entry
    mapping such as ``{"motors": [...]}``), or None where they are absent or do not fit.

    >>> feature_names({"features": {"action": {"names": {"motors": ["a", "b"]}}}}, "action", 2)
    ['a', 'b']
    """
    names = ((info.get("features") or {}).get(key) or {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == dim and all(isinstance(n, str) for n in names):
        return list(names)
    return None


def read_actions(src: LeRobotSource, data_file: DataFile, *, table=None) -> np.ndarray:
    """The action column of one data file as a float64 array (rows, D).

    Raises ``DatasetError`` for ragged rows, nulls or non-finite values, naming
    the file, the first bad row and what to do.
    """
    if table is None:
        table = read_columns(open_parquet(data_file.path), data_file.path, [src.action_key])
    return actions_from_column(table.column(src.action_key), src.action_dim, data_file.path, src.action_key)


def actions_from_column(column, action_dim: int, path: Path | str, key: str = "action") -> np.ndarray:
    """Convert an arrow list column of floats into a float64 (rows, D) array, checking it."""
    pa = _pa()
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(arr)
    if arr.null_count:
        row = int(np.flatnonzero(~np.asarray(arr.is_valid()))[0])
        raise DatasetError(f"{path}: {key!r} is null in {arr.null_count} rows (first: row {row}); drop or repair those frames.")
    if pa.types.is_fixed_size_list(arr.type):
        values = arr.flatten()
        if arr.type.list_size != action_dim:
            raise DatasetError(
                f"{path}: {key!r} has {arr.type.list_size} dims but the dataset's first file has {action_dim}; "
                "expected one action size for the whole dataset."
            )
    else:
        lengths = list_lengths(arr)
        bad = np.flatnonzero(lengths != action_dim)
        if len(bad):
            raise DatasetError(
                f"{path}: {key!r} row {int(bad[0])} has {int(lengths[bad[0]])} values; expected {action_dim} in every row. "
                "Repair or drop the ragged rows."
            )
        offsets = arr.offsets  # lengths are all D, so the values are one contiguous run (flatten imports pyarrow.compute)
        values = arr.values.slice(offsets[0].as_py(), n * action_dim)
    if values.null_count:
        raise DatasetError(f"{path}: {key!r} holds {values.null_count} null values; drop or repair those frames.")
    out = np.asarray(to_numpy(values), dtype=np.float64).reshape(n, action_dim)
    finite = np.isfinite(out)
    if not finite.all():
        bad_rows = np.flatnonzero(~finite.all(axis=1))
        raise DatasetError(
            f"{path}: {key!r} holds NaN or inf in {len(bad_rows)} rows (first: row {int(bad_rows[0])}); "
            "drop or repair those frames before tokenizing."
        )
    return out
