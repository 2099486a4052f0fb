"""Reports on LeRobot datasets: chunks come from :mod:`advtok.lerobot`.

Every frame gets its ``delta_timestamps`` chunk (the last action repeats past
the episode end), exactly what a trainer sees, and the chunks keep their frame
identity (``row``, ``episode_index``, ``frame_index``) so the worst chunks and
bad frames can be named.
"""

from __future__ import annotations

import json
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from advtok import fs
from advtok.errors import DatasetError
from advtok.lerobot import chunk_index, engines, open_dataset, read_actions
from advtok.lerobot.chunks import frame_bounds
from advtok.lerobot.reader import feature_names
from advtok.report.metrics import dim_labels, round_trip

VALUES_PER_TASK = 1 << 21  # chunk values a round-trip task of --engine ray carries, about (16 MB of float64)


def action_names(info: dict, action_key: str, action_dim: int) -> list[str]:
    """Dim names from ``info.json`` features, or ``dim_0..`` when they are absent or do not fit.

    >>> action_names({"features": {"action": {"names": {"motors": ["a", "b"]}}}}, "action", 2)
    ['a', 'b']
    >>> action_names({"features": {"action": {"names": None}}}, "action", 2)
    ['dim_0', 'dim_1']
    """
    return feature_names(info, action_key, action_dim) or dim_labels(None, action_dim)


def default_action_key(root: Path) -> str:
    """``action`` unless info.json declares only ``actions`` (as some exporters write)."""
    try:
        feats = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8")).get("features") or {}
    except (OSError, ValueError, AttributeError):
        return "action"
    return "actions" if "action" not in feats and "actions" in feats else "action"


class DatasetChunks:
    """All actions of a dataset in memory, chunked on demand for any horizon.

    The datasets a report is run on fit in memory as actions (F, D); chunks
    (F, H, D) are built per horizon and cached by the caller. ``starts`` and
    ``stops`` are each row's episode bounds in global row numbers.
    """

    def __init__(self, root: Path, info: dict, action_key: str, actions: np.ndarray, starts: np.ndarray,
                 stops: np.ndarray, episode: np.ndarray, frame: np.ndarray, *, version: str | None = None,
                 fps: float | None = None, n_episodes: int | None = None, warnings: Sequence[str] = ()):
        self.root, self.info, self.action_key = fs.resolve(root), info, action_key
        self.actions = actions
        self.starts, self.stops = starts, stops
        self.episode, self.frame = episode, frame
        self.version, self.fps = version, fps
        self.n_episodes = n_episodes if n_episodes is not None else int(len(np.unique(episode)))
        self.warnings = list(warnings)

    @classmethod
    def read(cls, root: str | Path, action_key: str | None = None) -> "DatasetChunks":
        """Read every action of a LeRobot dataset through :mod:`advtok.lerobot`."""
        root = fs.resolve(root).expanduser()  # a local path or a URI (advtok.fs)
        src = open_dataset(root, action_key=action_key or default_action_key(root.resolve()))
        if not src.total_frames:
            raise DatasetError(f"{src.root}: the dataset has no frames; nothing to report on.")
        files = [(read_actions(src, f), [(r.index, r.start, r.stop) for r in f.episodes]) for f in src.files]
        return cls.from_runs(src.root, src.info, src.action_key, files, version=src.version, fps=src.fps,
                             n_episodes=src.total_episodes, warnings=src.warnings)

    @classmethod
    def from_runs(cls, root, info: dict, action_key: str, files: list, **kw) -> "DatasetChunks":
        """From each data file's actions and ``(episode, start, stop)`` runs (rows within the file), in file order."""
        bounds, offset = [], 0
        for actions, runs in files:
            bounds.append(episode_bounds(len(actions), runs, offset))
            offset += len(actions)
        starts, stops, episode = (np.concatenate(b) for b in zip(*bounds))
        return cls(root, info, action_key, np.concatenate([a for a, _ in files]), starts, stops, episode,
                   np.arange(offset, dtype=np.int64) - starts, **kw)

    @property
    def dim_names(self) -> list[str]:
        return action_names(self.info, self.action_key, self.actions.shape[1])

    def chunks(self, horizon: int, stride: int = 1) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Chunks (N, H, D) of every ``stride``-th frame, and their frame identities."""
        rows = np.arange(0, len(self.actions), max(1, int(stride)))
        idx, _ = chunk_index(self.starts, self.stops, horizon)  # starts/stops are global rows
        idx = idx[rows]
        ids = {"row": rows, "episode_index": self.episode[rows], "frame_index": self.frame[rows]}
        return self.actions[idx], ids

    def source(self) -> dict[str, Any]:
        return {
            "kind": "lerobot",
            "path": str(self.root),
            "name": self.root.name,
            "version": self.version,
            "action_key": self.action_key,
            "n_frames": int(len(self.actions)),
            "n_episodes": int(self.n_episodes),
            "fps": self.fps,
            "warnings": list(self.warnings),
        }


def episode_bounds(rows: int, runs: Sequence[tuple[int, int, int]], offset: int = 0):
    """Per-row episode start, stop (global rows) and episode index from ``(episode, start, stop)`` runs.

    >>> s, e, ep = episode_bounds(4, [(7, 0, 3), (8, 3, 4)], offset=10)
    >>> s.tolist(), e.tolist(), ep.tolist()
    ([10, 10, 10, 13], [13, 13, 13, 14], [7, 7, 7, 8])
    """
    s, e = frame_bounds([(start, stop) for _, start, stop in runs], rows, offset)
    ep = np.full(rows, -1, dtype=np.int64)
    for index, start, stop in runs:
        ep[start:stop] = index
    return s, e, ep


@dataclass(frozen=True)
class _Slice:
    """Consecutive chunks for one round-trip task, and the tokenizer (sent to the workers once)."""

    tok: engines.Shared
    chunks: np.ndarray
    first: int

    @property
    def src(self) -> str:  # how an engine names the unit in an error
        return f"chunks {self.first}..{self.first + len(self.chunks) - 1} of the report"


def _round_trip_slice(part: _Slice):
    """A work unit: ``round_trip`` on one slice, with the ids flattened (one array travels, not N)."""
    ids, decoded, valid, enc_s, dec_s = round_trip(part.tok.get(), part.chunks)
    lengths = np.fromiter(map(len, ids), dtype=np.int64, count=len(ids))
    flat = np.concatenate([np.asarray(i, dtype=np.int64) for i in ids]) if len(ids) else np.zeros(0, np.int64)
    return flat, lengths, decoded, valid, enc_s, dec_s


class EngineCodec:
    """``round_trip`` as tasks of an engine pool: ``evaluate(..., codec=EngineCodec(pool))``.

    The chunks go out in slices of about ``VALUES_PER_TASK`` values (at least two per CPU), each
    tokenizer once. A chunk's ids and decode depend on that chunk alone, so the results equal one
    ``round_trip`` over all chunks; the seconds are the tasks' own, summed.
    """

    def __init__(self, pool, progress=None):
        self.pool, self.progress = pool, progress
        self._shared: dict[int, tuple] = {}  # id(tok) -> (tok, its Shared handle): one put per tokenizer

    def __call__(self, tok, chunks: np.ndarray):
        if id(tok) not in self._shared:
            self._shared[id(tok)] = (tok, engines.share(self.pool, tok))
        shared = self._shared[id(tok)][1]
        n = len(chunks)
        per_task = max(1, VALUES_PER_TASK // max(1, int(np.prod(chunks.shape[1:]))))
        cuts = np.linspace(0, n, max(2 * self.pool.slots, -(-n // per_task)) + 1).astype(np.int64)
        slices = [_Slice(shared, chunks[a:b], int(a)) for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
        parts = engines.run(_round_trip_slice, slices, self.pool, "round trip", self.progress,
                            size=lambda p: len(p.chunks))
        if not parts:
            return round_trip(tok, chunks)
        flat, lengths, decoded, valid, enc_s, dec_s = zip(*parts)
        lengths = np.concatenate(lengths)
        ids = np.split(np.concatenate(flat), np.cumsum(lengths)[:-1])
        return ids, np.concatenate(decoded), np.concatenate(valid), float(sum(enc_s)), float(sum(dec_s))


@contextmanager
def engine_codec(engine: str, ray_address: str | None = None, progress=None):
    """``(pool, codec)`` for a report on ``engine``: ``(None, None)`` (this process) for local."""
    with engines.pool(engine, lambda: nullcontext(None), ray_address=ray_address) as pool:
        yield pool, (None if pool is None else EngineCodec(pool, progress))
