"""Fitting in bounded memory: statistics merged from per-file passes equal ``Normalizer.fit`` on all frames (numpy's
quantiles and min/max; exact sums for meanstd), bit for bit."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest

import advtok
from advtok.lerobot import fit_dataset
from advtok.lerobot import stats as st
from advtok.lerobot.chunks import full_window_starts
from advtok.lerobot.reader import open_dataset, read_actions

from _lerobot_common import action_key, needs_shared, shared_datasets


def _bits(a) -> list:
    return np.asarray(a, dtype=np.float64).view(np.uint64).tolist()


def _check(parts: list[np.ndarray]) -> None:
    frames = np.concatenate(parts)
    for mode in st.NORMALIZATIONS:
        low, high = st.dataset_statistics(lambda fn, arg, merge: functools.reduce(merge, [fn(p, arg) for p in parts]),
                                          mode, [st.file_summary(p, mode) for p in parts])
        want = advtok.Normalizer.fit(frames, mode=mode)
        assert _bits(low) == _bits(want.low) and _bits(high) == _bits(want.high), mode


@pytest.mark.parametrize("seed", range(6))
def test_statistics_equal_numpy_on_awkward_data(seed, monkeypatch):
    # Few bins and a small gather budget force several narrowing passes; ties, constant dims, mixed signs
    # and magnitudes, one-row files and a file holding the extremes alone are where a rank search slips.
    monkeypatch.setattr(st, "BINS", 16)
    monkeypatch.setattr(st, "GATHER", 64)
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    x = np.stack([
        rng.normal(size=n) * 10.0 ** rng.integers(-8, 8),
        rng.integers(-2, 3, size=n).astype(np.float64),  # heavy ties
        np.full(n, 0.25),  # constant
        np.where(rng.random(n) < 0.9, 0.0, rng.uniform(-1e-300, 1e150, n)),  # a mode at zero, huge spread
        rng.uniform(-1, 1, n).astype(np.float32).astype(np.float64),
    ], axis=1)
    cuts = np.sort(rng.integers(0, n, size=int(rng.integers(0, 6))))
    parts = [p for p in np.split(x, cuts) if len(p)]
    _check(parts)


def test_single_frame():
    _check([np.array([[1.5, -2.0]])])


@needs_shared()
@pytest.mark.parametrize("root", shared_datasets(), ids=lambda p: p.name)
def test_shared_statistics_equal_in_memory_fit(root):
    src = open_dataset(root, action_key=action_key(root))
    _check([read_actions(src, f) for f in src.files])


@needs_shared()
@pytest.mark.parametrize("scheme", ["fast", "vla0"])
def test_shared_fit_equals_in_memory_fit(scheme, tmp_path):
    # Today's exact fit, rebuilt from the library's parts: every frame in memory, every full window fitted.
    root = shared_datasets()[0]
    key = action_key(root)
    kw = dict(scheme=scheme, vocab_size=300 if scheme == "fast" else None)
    fit_dataset(root, tmp_path / "new", horizon=5, action_key=key, max_chunks=None, **kw)
    src = open_dataset(root, action_key=key)
    frames, chunks = [], []
    for f in src.files:
        a = read_actions(src, f)
        frames.append(a)
        starts = full_window_starts([(e.start, e.stop) for e in f.episodes], 5, 1)
        chunks.append(a[starts[:, None] + np.arange(5)[None, :]])
    names = ((src.info.get("features") or {}).get(key) or {}).get("names")
    norm = advtok.Normalizer.fit(np.concatenate(frames), mode=st.scheme_default_normalization(scheme),
                                 names=names if isinstance(names, list) and len(names) == src.action_dim else None)
    advtok.fit(np.concatenate(chunks), normalization=norm, **kw).save(tmp_path / "old")
    for name in ("manifest.json", "bpe.json"):
        if (tmp_path / "old" / name).exists():
            assert (tmp_path / "new" / name).read_bytes() == (tmp_path / "old" / name).read_bytes(), name
    saved = json.loads((tmp_path / "new" / "manifest.json").read_text())["normalization"]
    assert (saved["low"], saved["high"]) == (norm.low.tolist(), norm.high.tolist())


def test_fit_never_holds_all_frames(tmp_path):
    # 32 files of 25k 6-dim frames: all frames as float64 are 38 MB (the old fit held them, and more), one file's
    # 1.2 MB. numpy's allocations are traced, so the peak shows what the fit held at once: here one file's
    # frames and keys, and the rank histograms (3 MB).
    import sys
    import tracemalloc

    from _lerobot_common import REPO

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_lerobot import generate

    ds = generate(tmp_path / "ds", 800_000, frames_per_file=25_000)
    fit_dataset(ds, tmp_path / "tok", scheme="bins", horizon=10, max_chunks=1000)  # imports done before tracing
    tracemalloc.start()
    try:
        fit_dataset(ds, tmp_path / "tok", scheme="bins", horizon=10, max_chunks=1000, overwrite=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 800_000 * 6 * 8 / 3, f"peak {peak / 2**20:.1f} MB"
