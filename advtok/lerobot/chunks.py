"""Action chunks with lerobot's ``delta_timestamps`` semantics.

Frame ``i`` of an episode that spans rows ``[start, stop)`` gets the chunk
``a[min(i + k, stop - 1)]`` for ``k < H``: past the episode end the last action
repeats, and ``pad_steps[i] = max(0, i + H - stop)`` says how many steps were
padded (lerobot's ``action_is_pad`` is ``k >= H - pad_steps``).

Letters: F frames (rows), H horizon, D action dims, N chunks.

>>> import numpy as np
>>> idx, pad = chunk_index(np.array([0, 0, 0]), np.array([3, 3, 3]), horizon=2)
>>> idx.tolist(), pad.tolist()
([[0, 1], [1, 2], [2, 2]], [0, 0, 1])
>>> full_window_starts([(0, 5)], horizon=3, stride=2).tolist()
[0, 2]
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from advtok.errors import MAX_ID, DatasetError, integer, positive_number


def horizon_steps(horizon: int | None = None, horizon_seconds: float | None = None, fps: float | None = None) -> int:
    """H in steps, from ``horizon`` steps or ``horizon_seconds`` at ``fps``.

    >>> horizon_steps(horizon_seconds=0.5, fps=30)
    15
    """
    if horizon is not None and horizon_seconds is not None:
        raise DatasetError("give either a horizon in steps or in seconds, not both (got --horizon and --horizon-seconds).")
    if horizon_seconds is not None:
        if not fps:
            raise DatasetError(
                f"--horizon-seconds {horizon_seconds} needs the dataset's fps, and meta/info.json has none; pass --horizon in steps."
            )
        steps = positive_number(horizon_seconds, "--horizon-seconds") * float(fps)  # NaN and inf refused here
        if not steps < MAX_ID:
            raise DatasetError(f"--horizon-seconds {horizon_seconds} at {fps} fps is {steps:.3g} steps, far more than any "
                               "episode; pass a horizon of a few seconds at most.")
        steps = int(round(steps))
    else:
        steps = 10 if horizon is None else integer(horizon, "--horizon")
    if steps < 1:
        raise DatasetError(f"the horizon must be at least 1 step; got {steps}. Pass a larger --horizon or --horizon-seconds.")
    return steps


def delta_timestamps(horizon: int, fps: float) -> list[float]:
    """The ``delta_timestamps`` list lerobot uses for an H-step action chunk."""
    return [k / float(fps) for k in range(horizon)]


def frame_bounds(episodes: Iterable[tuple[int, int]], rows: int, offset: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Per-row episode ``start`` and ``stop``: row numbers within the file, plus ``offset`` (0 for rows in no episode)."""
    start = np.zeros(rows, dtype=np.int64)
    stop = np.zeros(rows, dtype=np.int64)
    for s, e in episodes:
        start[s:e] = s + offset
        stop[s:e] = e + offset
    return start, stop


def row_multiplicity(episodes: Iterable[tuple[int, int]], rows: int, horizon: int) -> np.ndarray:
    """How many times each row appears in the chunks of all frames (rows,).

    Row ``r`` of an episode ``[s, e)`` appears ``min(r - s + 1, H)`` times, and
    the last row, which fills the padded steps too, ``m * H - m * (m - 1) / 2``
    times with ``m = min(e - s, H)``. Counting per row is how a count over chunk
    values (what was clipped) is had without building every chunk.

    >>> row_multiplicity([(0, 4)], 4, horizon=2).tolist()
    [1, 2, 2, 3]
    """
    out = np.zeros(rows, dtype=np.int64)
    for s, e in episodes:
        if e <= s:
            continue
        out[s:e] = np.minimum(np.arange(1, e - s + 1), horizon)
        m = min(e - s, horizon)
        out[e - 1] = m * horizon - m * (m - 1) // 2
    return out


def chunk_index(start: np.ndarray, stop: np.ndarray, horizon: int, rows: slice | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (n, H) of each frame's chunk and its padded-step count (n,).

    ``rows`` restricts the result to a slice of frames, so a caller can work in
    batches and keep memory bounded.
    """
    rows = rows or slice(0, len(start))
    i = np.arange(rows.start, rows.stop, dtype=np.int64)
    st = stop[rows.start : rows.stop]
    idx = np.minimum(i[:, None] + np.arange(horizon, dtype=np.int64)[None, :], st[:, None] - 1)
    pad = np.maximum(0, i + horizon - st).astype(np.int32)
    return idx, pad


def full_window_starts(episodes: Iterable[tuple[int, int]], horizon: int, stride: int = 1) -> np.ndarray:
    """Rows whose H-step window lies wholly inside their episode, every ``stride``-th.

    Fitting uses only these: padded windows would teach the code repeated actions
    that never happen in a real chunk.
    """
    if stride < 1:
        raise DatasetError(f"--stride must be at least 1; got {stride}.")
    out = [np.arange(s, e - horizon + 1, stride, dtype=np.int64) for s, e in episodes if e - s >= horizon]
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)
