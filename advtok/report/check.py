"""Check a dataset written by ``advtok encode``: do the stored tokens still match the actions?

Every frame's ``action.tokens`` (first ``action.token_len`` ids) must decode,
with the tokenizer stored in the dataset, to that frame's action chunk within
the quantization bound (a frame over it still passes when encoding its chunk
gives exactly the stored ids: encoding clipped it, which the report counts
apart, as ``frames_over_bound_as_encoded``); the ids after ``token_len`` must all be the pad id, and
``action.pad_steps`` must count the chunk's steps past the episode end. Any
frame that breaks one of these is named by row, episode and frame index.

The encoded copy carries token columns, which :func:`advtok.lerobot.open_dataset`
refuses on purpose (to stop encoding an encoded copy), so this module indexes
the data files itself and reuses :mod:`advtok.lerobot` for everything else.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import advtok
from advtok import fs
from advtok.errors import ClipWarning, DatasetError, DecodeError, require
from advtok.lerobot import engines
from advtok.lerobot import (ADVTOK_META, PAD_STEPS_COLUMN, TOKEN_LEN_COLUMN, TOKENIZER_DIR, TOKENS_COLUMN,
                            chunk_index)
from advtok.lerobot.reader import actions_from_column, episode_runs, file_episode_runs, parquet_file, walk
from advtok.report.dataset import DatasetChunks, action_names
from advtok.report.metrics import chunk_bound_excess, decode_shape, round_trip_bound

MAX_LISTED = 200  # failures listed in full; the count is always exact
FAILURES = ("bad_length", "bad_padding", "bad_pad_steps", "decode_failure", "out_of_bound")  # what a frame can fail


class StoredTokensError(DatasetError):
    """An encoded dataset's stored tokens do not match its actions (``raise_for_check``, after the report)."""


def raise_for_check(result: dict[str, Any]) -> None:
    """Raise ``StoredTokensError`` naming the first bad frame when a report's check of stored tokens failed."""
    check = result.get("check")
    if check is None or check["ok"]:
        return
    first = check["failures"][0]
    raise StoredTokensError(
        f"{check['frames_failed']} of {check['frames_checked']} frames of {result['source']['path']} hold tokens "
        f"that do not match their actions (first: index {first.get('index')}, episode {first.get('episode_index')}, "
        f"frame {first.get('frame_index')}: {first['kind']}); re-run 'advtok encode' on the source dataset")


def is_encoded(root: str | Path) -> bool:
    """True for a dataset folder written by ``advtok encode`` (it has ``meta/advtok.json``)."""
    return (fs.resolve(root).expanduser() / ADVTOK_META).is_file()


class EncodedDataset:
    """An encoded copy: its actions (as :class:`DatasetChunks`), stored tokens and tokenizer."""

    def __init__(self, root: Path, meta: dict, data: DatasetChunks, tokens: np.ndarray, lengths: np.ndarray,
                 pad_steps: np.ndarray | None, index: np.ndarray, frame_col: np.ndarray | None):
        self.root, self.meta, self.data = root, meta, data
        self.tokens, self.lengths, self.pad_steps = tokens, lengths, pad_steps
        self.index, self.frame_col = index, frame_col

    @property
    def horizon(self) -> int:
        return int(self.meta["horizon"])

    @property
    def tokenizer_dir(self) -> Path:
        return self.root / (self.meta.get("tokenizer") or TOKENIZER_DIR)

    @classmethod
    def open(cls, root: str | Path, action_key: str | None = None) -> "EncodedDataset":
        require("pyarrow", "lerobot", "Checking an encoded LeRobot dataset")

        root = fs.resolve(root).expanduser().resolve()  # a local path or a URI (advtok.fs)
        meta_path = root / ADVTOK_META
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{meta_path}: not readable JSON ({exc}); re-run 'advtok encode'.") from None
        for key in ("horizon", "action_dim"):
            if not isinstance(meta.get(key), int):
                raise DatasetError(f"{meta_path}: expected an integer {key!r}, got {meta.get(key)!r}; re-run 'advtok encode'.")
        cols = meta.get("columns") or {}
        tok_col = cols.get("tokens", TOKENS_COLUMN)
        len_col = cols.get("token_len", TOKEN_LEN_COLUMN)
        pad_col = cols.get("pad_steps", PAD_STEPS_COLUMN)
        key = action_key or meta.get("action_key") or "action"
        info_path = root / "meta" / "info.json"
        try:
            info = json.loads(info_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            info = {}
        paths = [p for p in walk(root / "data") if p.name.endswith(".parquet")] if (root / "data").is_dir() else []
        if not paths:
            raise DatasetError(f"{root / 'data'}: no parquet data files; expected the files 'advtok encode' wrote.")

        parts, toks, lens, pads, index, frames = ([] for _ in range(6))
        offset = 0
        for number, path in enumerate(paths):
            pf = parquet_file(path)
            names = pf.schema_arrow.names
            missing = [c for c in (key, tok_col, len_col) if c not in names]
            if missing:
                raise DatasetError(
                    f"{path}: no column(s) {missing}; expected the action column and the token columns "
                    f"'advtok encode' writes. Pass --action-key, or re-run 'advtok encode'."
                )
            want = [key, tok_col, len_col] + [c for c in (pad_col, "episode_index", "frame_index", "index") if c in names]
            t = pf.read(columns=want)
            n = t.num_rows
            tk = t.column(tok_col).combine_chunks()
            width = tk.type.list_size if hasattr(tk.type, "list_size") else None
            if width is None:
                raise DatasetError(f"{path}: {tok_col!r} is {tk.type}; expected fixed_size_list<int32>[L].")
            toks.append(np.asarray(tk.flatten().to_numpy(zero_copy_only=False), dtype=np.int64).reshape(n, width))
            lens.append(_ints(t, len_col))
            pads.append(_ints(t, pad_col))
            index.append(_ints(t, "index") if "index" in names else np.arange(n, dtype=np.int64) + offset)
            frames.append(_ints(t, "frame_index"))
            if "episode_index" in names:
                runs = episode_runs(np.asarray(t.column("episode_index").to_numpy()))
            else:
                runs = file_episode_runs(path, number, n)
            parts.append((actions_from_column(t.column(key), int(meta["action_dim"]), path, key), runs))
            offset += n
        widths = {a.shape[1] for a in toks}
        if len(widths) > 1:
            raise DatasetError(f"{root}: {tok_col!r} has different lengths {sorted(widths)} across files; re-run 'advtok encode'.")
        data = DatasetChunks.from_runs(root, info, key, parts, version=info.get("codebase_version"), fps=info.get("fps"))
        return cls(root, meta, data, np.concatenate(toks), np.concatenate(lens), _joined(pads), np.concatenate(index),
                   _joined(frames))

    def frame_ref(self, i: int) -> dict[str, int]:
        return {"row": int(i), "index": int(self.index[i]), "episode_index": int(self.data.episode[i]),
                "frame_index": int(self.frame_col[i] if self.frame_col is not None else self.data.frame[i])}

    def check(self, tokenizer=None, batch: int = 4096, pool=None, progress=None) -> dict[str, Any]:
        """Check every frame; returns counts and the failing frames with what is wrong.

        The frames are checked in ranges of ``batch`` rows, in this process or (with an
        engine ``pool``) as its tasks; the ranges' results merge in row order, so the
        result is the same either way.
        """
        tok = tokenizer or advtok.load(self.tokenizer_dir)
        H, D = self.horizon, self.data.actions.shape[1]
        n = len(self.tokens)
        idx, pad = chunk_index(self.data.starts, self.data.stops, H)
        state = engines.share(pool, (self, tok, idx, pad))  # sent once, not with every range
        ranges = [_RowRange(state, a, min(n, a + batch), str(self.root)) for a in range(0, n, batch)]
        parts = engines.run(_check_range, ranges, pool, "check", progress,
                            size=lambda r: r.stop - r.start)
        counts = {kind: sum(part["counts"][kind] for part in parts) for kind in FAILURES}
        failures: list[dict] = []
        for part in parts:  # in row order: the failures listed are the first ones
            failures.extend(part["failures"][: MAX_LISTED - len(failures)])
        n_failed = sum(counts.values())
        return {
            "ok": n_failed == 0,
            "column": str((self.meta.get("columns") or {}).get("tokens", "action.tokens")),
            "tokenizer": str(self.tokenizer_dir),
            "scheme": tok.scheme,
            "horizon": H,
            "bound": round_trip_bound(tok, H, D),
            "frames_checked": int(n),
            "frames_failed": int(n_failed),
            "frames_over_bound_as_encoded": int(sum(part["faithful"] for part in parts)),
            "counts": counts,
            "failures": failures,
        }


def _ints(table, name: str) -> np.ndarray | None:
    """Column ``name`` of a data file's ``table`` as int64, or None where the file has no such column."""
    return np.asarray(table.column(name).to_numpy(), dtype=np.int64) if name in table.column_names else None


def _joined(parts: list) -> np.ndarray | None:
    """The files' parts of a column as one array, or None when a file lacks the column."""
    return np.concatenate(parts) if all(p is not None for p in parts) else None


@dataclass(frozen=True)
class _RowRange:
    """Rows ``start..stop-1`` of an encoded dataset to check; ``state`` is (dataset, tokenizer, chunk rows, pad steps)."""

    state: engines.Shared
    start: int
    stop: int
    root: str

    @property
    def src(self) -> str:  # how an engine names the unit in an error
        return f"{self.root}: rows {self.start}..{self.stop - 1}"


def _check_range(rows: _RowRange) -> dict[str, Any]:
    """A work unit: check rows ``start..stop-1``; the failures of the range (at most ``MAX_LISTED``) and its counts."""
    enc, tok, idx, pad = rows.state.get()
    H, D = enc.horizon, enc.data.actions.shape[1]
    pad_id = int(enc.meta.get("pad_id", tok.pad_id))
    width = enc.tokens.shape[1]
    bound = round_trip_bound(tok, H, D)
    failures: list[dict] = []
    counts = dict.fromkeys(FAILURES, 0)
    faithful = 0  # over the bound, but exactly what encoding the chunk gives (encode clipped it)

    def fail(i: int, kind: str, reason) -> None:
        counts[kind] += 1
        if len(failures) < MAX_LISTED:  # reasons can cost a decode each: only for listed frames
            failures.append({**enc.frame_ref(i), "kind": kind, "reason": reason() if callable(reason) else reason})

    decode_kwargs = decode_shape(tok, H, D)
    rows_ = np.arange(rows.start, rows.stop)
    chunks = enc.data.actions[idx[rows_]]
    lens = enc.lengths[rows_]
    good_len = (lens >= 0) & (lens <= width)
    seqs = [enc.tokens[i, : int(lens[k])] if good_len[k] else np.zeros(0, np.int64) for k, i in enumerate(rows_)]
    decoded, valid = tok.decode(seqs, on_error="mask", **decode_kwargs)
    decoded = np.asarray(decoded, dtype=np.float64)
    excess = chunk_bound_excess(tok, chunks, decoded)
    over = np.flatnonzero(valid & good_len & (excess > 0))
    as_encoded = _reencode_to(tok, chunks[over], [seqs[k] for k in over], over.tolist()) if over.size else {}
    for k, i in enumerate(rows_):
        i = int(i)
        if not good_len[k]:
            fail(i, "bad_length", f"action.token_len is {int(lens[k])}; expected 0..{width}")
            continue
        tail = enc.tokens[i, int(lens[k]):]
        if tail.size and np.any(tail != pad_id):
            j = int(np.flatnonzero(tail != pad_id)[0]) + int(lens[k])
            fail(i, "bad_padding", f"id {int(enc.tokens[i, j])} at position {j}, past token_len "
                                   f"{int(lens[k])}; expected the pad id {pad_id} there")
            continue
        if enc.pad_steps is not None and int(enc.pad_steps[i]) != int(pad[i]):
            fail(i, "bad_pad_steps", f"action.pad_steps is {int(enc.pad_steps[i])}; the episode end "
                                     f"gives {int(pad[i])}")
            continue
        if not valid[k]:
            fail(i, "decode_failure", lambda k=k: "the stored tokens do not decode: " + _decode_reason(
                tok, seqs[k], decode_kwargs))
            continue
        if excess[k] > 0:
            if as_encoded.get(k):
                faithful += 1  # clipped by encode itself (counted and reported): not a corruption
                continue
            fail(i, "out_of_bound", _bound_reason(bound, excess[k]))
    return {"counts": counts, "failures": failures, "faithful": faithful}


def _reencode_to(tok, chunks: np.ndarray, seqs: list, rows: list) -> dict:
    """For each of ``chunks``: does encoding it now give exactly its stored ``seqs`` entry (so the stored
    tokens are faithful)? Returns {its entry of ``rows``: bool}."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ClipWarning)
        ids = tok.encode(chunks)
    return {k: len(a) == len(b) and bool(np.all(np.asarray(a) == np.asarray(b))) for k, a, b in zip(rows, ids, seqs)}


def _decode_reason(tok, seq, decode_kwargs) -> str:
    try:
        tok.decode([seq], **decode_kwargs)
    except DecodeError as exc:
        return str(exc.reason or exc)
    except Exception as exc:  # noqa: BLE001 - the reason is shown, not swallowed
        return f"{type(exc).__name__}: {exc}"
    return "decode(on_error='mask') marked it invalid"


def _bound_reason(bound: dict, excess: float) -> str:
    limit = bound["value"]
    got = limit + excess
    what = "L2 error of the chunk" if bound["kind"] == "l2" else "largest error of one value"
    return (f"decodes {got:.4g} away from its actions ({what}, normalized units); the bound is {limit:.4g}. "
            "The tokens belong to another chunk or were changed.")


def check_encoded(root: str | Path, *, action_key: str | None = None, tokenizer=None) -> dict[str, Any]:
    """Check every frame of a dataset written by ``advtok encode``; see the module doc.

    >>> res = check_encoded("/tmp/so101-tokens")          # doctest: +SKIP
    >>> res["ok"], res["frames_failed"], res["failures"][:1]   # doctest: +SKIP
    """
    enc = EncodedDataset.open(root, action_key)
    out = enc.check(tokenizer)
    out["source"] = enc.data.source()
    out["dim_names"] = action_names(enc.data.info, enc.data.action_key, enc.data.actions.shape[1])
    return out
