"""Reports on LeRobot datasets: chunks come from :mod:`advtok.lerobot`.

Every frame gets its ``delta_timestamps`` chunk (the last action repeats past
the episode end), exactly what a trainer sees, and the chunks keep their frame
identity (``row``, ``episode_index``, ``frame_index``) so the worst chunks and
bad frames can be named.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from advtok.errors import AdvtokError, DatasetError


def action_names(info: dict, action_key: str, action_dim: int) -> list[str]:
    """Dim names from ``info.json`` features, or ``dim_0..`` when they are absent or do not fit.

    >>> action_names({"features": {"action": {"names": {"motors": ["a", "b"]}}}}, "action", 2)
    ['a', 'b']
    >>> action_names({"features": {"action": {"names": None}}}, "action", 2)
    ['dim_0', 'dim_1']
    """
    names = ((info.get("features") or {}).get(action_key) or {}).get("names")
    if isinstance(names, dict) and len(names) == 1:
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == action_dim and all(isinstance(n, str) for n in names):
        return list(names)
    return [f"dim_{j}" for j in range(action_dim)]


def default_action_key(root: Path) -> str:
    """``action`` unless info.json declares only ``actions`` (as some exporters write)."""
    import json

    try:
        feats = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8")).get("features") or {}
    except (OSError, ValueError, AttributeError):
        return "action"
    if "action" not in feats and "actions" in feats:
        return "actions"
    return "action"


class DatasetChunks:
    """All actions of a dataset in memory, chunked on demand for any horizon.

    The datasets a report is run on fit in memory as actions (F, D); chunks
    (F, H, D) are built per horizon and cached by the caller. ``starts`` and
    ``stops`` are each row's episode bounds in global row numbers.
    """

    def __init__(self, root: Path, info: dict, action_key: str, actions: np.ndarray, starts: np.ndarray,
                 stops: np.ndarray, episode: np.ndarray, frame: np.ndarray, *, version: str | None = None,
                 fps: float | None = None, n_episodes: int | None = None, warnings: Sequence[str] = ()):
        self.root, self.info, self.action_key = Path(root), info, action_key
        self.actions = actions
        self.starts, self.stops = starts, stops
        self.episode, self.frame = episode, frame
        self.version, self.fps = version, fps
        self.n_episodes = n_episodes if n_episodes is not None else int(len(np.unique(episode)))
        self.warnings = list(warnings)

    @classmethod
    def read(cls, root: str | Path, action_key: str | None = None) -> "DatasetChunks":
        """Read every action of a LeRobot dataset through :mod:`advtok.lerobot`."""
        from advtok.lerobot import open_dataset, read_actions

        root = Path(root).expanduser()
        src = open_dataset(root, action_key=action_key or default_action_key(root.resolve()))
        acts, starts, stops, episode, frame = [], [], [], [], []
        offset = 0
        for f in src.files:
            acts.append(read_actions(src, f))
            s, e, ep = episode_bounds(f.rows, [(r.index, r.start, r.stop) for r in f.episodes], offset)
            starts.append(s)
            stops.append(e)
            episode.append(ep)
            frame.append(np.arange(f.rows, dtype=np.int64) + offset - s)
            offset += f.rows
        if not offset:
            raise DatasetError(f"{src.root}: the dataset has no frames; nothing to report on.")
        return cls(src.root, src.info, src.action_key, np.concatenate(acts), np.concatenate(starts),
                   np.concatenate(stops), np.concatenate(episode), np.concatenate(frame),
                   version=src.version, fps=src.fps, n_episodes=src.total_episodes, warnings=src.warnings)

    @property
    def dim_names(self) -> list[str]:
        return action_names(self.info, self.action_key, self.actions.shape[1])

    def chunks(self, horizon: int, stride: int = 1) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Chunks (N, H, D) of every ``stride``-th frame, and their frame identities."""
        from advtok.lerobot import chunk_index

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
    s = np.zeros(rows, dtype=np.int64)
    e = np.zeros(rows, dtype=np.int64)
    ep = np.full(rows, -1, dtype=np.int64)
    for index, start, stop in runs:
        s[start:stop] = start + offset
        e[start:stop] = stop + offset
        ep[start:stop] = index
    return s, e, ep


def report_dataset(
    dataset: str | Path,
    *,
    tokenizers: Sequence[Any] = (),
    schemes: Sequence[str] | str | None = None,
    horizon: int | None = None,
    vlm_tokenizer: str | None = None,
    sweeps: Sequence[str] = (),
    target_rmse: float | None = None,
    action_key: str | None = None,
    stride: int = 1,
    holdout: float = 0.0,
    check: bool | None = None,
) -> dict[str, Any]:
    """Compare tokenizers on a LeRobot dataset, and check stored tokens if it has them.

    A dataset written by ``advtok encode`` is checked frame by frame (see
    :func:`advtok.report.check_encoded`); with no ``tokenizers`` or ``schemes``
    given, its stored tokenizer is also scored.

    >>> r = report_dataset("fixtures/tiny-lerobot", schemes="bins,fast")   # doctest: +SKIP
    >>> r["schemes"][1]["tokens"]["mean"]                                  # doctest: +SKIP
    """
    from advtok.report.check import EncodedDataset, is_encoded
    from advtok.report.compare import parse_schemes, report_chunks

    root = Path(dataset).expanduser()
    scheme_list = parse_schemes(schemes)
    check_result = None
    if is_encoded(root):
        enc = EncodedDataset.open(root, action_key)
        if check is not False:
            check_result = enc.check()
        data = enc.data
        horizon = horizon or enc.horizon
        if not tokenizers and not scheme_list and not sweeps:
            tokenizers = [str(enc.tokenizer_dir)]  # score the tokenizer the tokens were made with
    else:
        if check:
            raise AdvtokError(
                f"{root}: expected a dataset written by 'advtok encode' (with meta/advtok.json) to check; "
                "this one has no stored tokens. Run 'advtok encode' first."
            )
        data = DatasetChunks.read(root, action_key)
    result = report_chunks(
        lambda h: data.chunks(h, stride),
        tokenizers=tokenizers, schemes=scheme_list, horizon=horizon, vlm_tokenizer=vlm_tokenizer,
        sweeps=sweeps, target_rmse=target_rmse, dim_names=data.dim_names, source=data.source(), holdout=holdout,
    )
    if stride > 1:
        result["notes"].append(f"Every {stride}th frame's chunk was scored (--stride {stride}).")
    result["check"] = check_result
    return result
