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
    (F, H, D) are built per horizon and cached by the caller.
    """

    def __init__(self, src, actions: np.ndarray, starts: np.ndarray, stops: np.ndarray,
                 episode: np.ndarray, frame: np.ndarray):
        self.src = src
        self.actions = actions
        self.starts, self.stops = starts, stops
        self.episode, self.frame = episode, frame

    @classmethod
    def read(cls, root: str | Path, action_key: str | None = None) -> "DatasetChunks":
        from advtok.lerobot import open_dataset, read_actions

        root = Path(root).expanduser()
        src = open_dataset(root, action_key=action_key or default_action_key(root.resolve()))
        acts, starts, stops, episode, frame = [], [], [], [], []
        offset = 0
        for f in src.files:
            a = read_actions(src, f)
            acts.append(a)
            s = np.zeros(f.rows, dtype=np.int64)
            e = np.zeros(f.rows, dtype=np.int64)
            ep = np.full(f.rows, -1, dtype=np.int64)
            for run in f.episodes:
                s[run.start:run.stop] = run.start + offset
                e[run.start:run.stop] = run.stop + offset
                ep[run.start:run.stop] = run.index
            starts.append(s)
            stops.append(e)
            episode.append(ep)
            frame.append(np.arange(f.rows, dtype=np.int64) + offset - s)
            offset += f.rows
        if not offset:
            raise DatasetError(f"{src.root}: the dataset has no frames; nothing to report on.")
        return cls(src, np.concatenate(acts), np.concatenate(starts), np.concatenate(stops),
                   np.concatenate(episode), np.concatenate(frame))

    @property
    def dim_names(self) -> list[str]:
        return action_names(self.src.info, self.src.action_key, self.actions.shape[1])

    def chunks(self, horizon: int, stride: int = 1) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Chunks (N, H, D) of every ``stride``-th frame, and their frame identities."""
        from advtok.lerobot import chunk_index

        rows = np.arange(0, len(self.actions), max(1, int(stride)))
        idx, _ = chunk_index(self.starts, self.stops, horizon)  # starts/stops are global rows
        idx = idx[rows]
        ids = {"row": rows, "episode_index": self.episode[rows], "frame_index": self.frame[rows]}
        return self.actions[idx], ids

    def source(self) -> dict[str, Any]:
        src = self.src
        return {
            "kind": "lerobot",
            "path": str(src.root),
            "name": src.root.name,
            "version": src.version,
            "action_key": src.action_key,
            "n_frames": int(len(self.actions)),
            "n_episodes": int(src.total_episodes),
            "fps": src.fps,
            "warnings": list(src.warnings),
        }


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
    check: bool | None = None,
) -> dict[str, Any]:
    """Compare tokenizers on a LeRobot dataset, and check stored tokens if it has them.

    A dataset written by ``advtok encode`` is checked frame by frame (see
    :func:`advtok.report.check_encoded`); with no ``tokenizers`` or ``schemes``
    given, its stored tokenizer is also scored.

    >>> r = report_dataset("fixtures/tiny-lerobot", schemes="bins,fast")   # doctest: +SKIP
    >>> r["schemes"][1]["tokens"]["mean"]                                  # doctest: +SKIP
    """
    from advtok.report.check import check_encoded, is_encoded
    from advtok.report.compare import parse_schemes, report_chunks

    root = Path(dataset).expanduser()
    encoded = is_encoded(root)
    if check and not encoded:
        raise AdvtokError(
            f"{root}: expected a dataset written by 'advtok encode' (with meta/advtok.json) to check; "
            "this one has no stored tokens. Run 'advtok encode' first, or drop --check."
        )
    check_result = check_encoded(root, action_key=action_key) if encoded and check is not False else None
    scheme_list = parse_schemes(schemes)
    if encoded and not tokenizers and not scheme_list and not sweeps:
        result = {
            "advtok_report": 1, "source": check_result["source"], "horizon": check_result["horizon"],
            "action_dim": check_result["action_dim"], "dim_names": check_result["dim_names"],
            "n_chunks": check_result["frames_checked"], "schemes": check_result.pop("scored", []),
            "sweeps": [], "target": None, "notes": [],
        }
        result["check"] = check_result
        return result

    data = DatasetChunks.read(root, action_key) if not encoded else None
    if data is None:
        from advtok.report.check import EncodedDataset

        data = EncodedDataset.open(root, action_key).chunk_source()
    result = report_chunks(
        lambda h: data.chunks(h, stride),
        tokenizers=tokenizers, schemes=scheme_list, horizon=horizon, vlm_tokenizer=vlm_tokenizer,
        sweeps=sweeps, target_rmse=target_rmse, dim_names=data.dim_names, source=data.source(),
    )
    if stride > 1:
        result["notes"].append(f"Every {stride}th frame's chunk was scored (--stride {stride}).")
    if check_result is not None:
        check_result.pop("scored", None)
        result["check"] = check_result
    return result
