"""The LeRobot reader and chunker on the real datasets in ../shared/data and the fixture."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
import pyarrow.parquet as pq  # noqa: E402

from _lerobot_common import DATA, FIXTURE, action_key, needs_shared, shared_datasets  # noqa: E402
from advtok.errors import DatasetError  # noqa: E402
from advtok.lerobot import DatasetWarning, chunk_index, full_window_starts, horizon_steps, open_dataset, read_actions  # noqa: E402
from advtok.lerobot.chunks import frame_bounds, row_multiplicity  # noqa: E402


@needs_shared()
@pytest.mark.parametrize("name", [p.name for p in shared_datasets()])
def test_real_dataset_matches_provenance(name):
    root = DATA / name
    prov = json.loads((root / "PROVENANCE.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        src = open_dataset(root, action_key=action_key(root))
    assert src.version == prov["codebase_version"]
    assert src.action_dim == prov["action_dim"]
    assert src.total_frames == prov["rows"]
    assert src.total_episodes == prov["episodes_in_data"]
    lengths = [e.length for f in src.files for e in f.episodes]
    assert min(lengths) == prov["ep_len"]["min"] and max(lengths) == prov["ep_len"]["max"]
    a = read_actions(src, src.files[0])
    assert a.dtype == np.float64 and a.shape == (src.files[0].rows, src.action_dim)
    assert np.isfinite(a).all()


@needs_shared()
def test_info_that_disagrees_with_the_data_warns_and_the_data_wins():
    root = DATA / "reachy2-apple-storage"  # info.json says 14983 frames; the data has 899
    with pytest.warns(DatasetWarning, match="total_frames is 14983 but the data has 899"):
        src = open_dataset(root)
    assert src.total_frames == 899


@needs_shared()
def test_v2_files_hold_one_episode_each():
    # so101-bimanual-cloth has episode_index; gr1 has no frame_index; build a file without episode_index.
    src = open_dataset(DATA / "gr1-sim-picknplace")
    assert [len(f.episodes) for f in src.files] == [1] * len(src.files)


def test_chunks_follow_lerobot_delta_timestamps():
    # Episode [0, 3) and [3, 7): the last action repeats and pad_steps counts the repeats.
    start, stop = frame_bounds([(0, 3), (3, 7)], 7)
    idx, pad = chunk_index(start, stop, horizon=3)
    assert idx.tolist() == [[0, 1, 2], [1, 2, 2], [2, 2, 2], [3, 4, 5], [4, 5, 6], [5, 6, 6], [6, 6, 6]]
    assert pad.tolist() == [0, 1, 2, 0, 0, 1, 2]
    assert full_window_starts([(0, 3), (3, 7)], horizon=3).tolist() == [0, 3, 4]
    assert full_window_starts([(0, 3), (3, 7)], horizon=3, stride=2).tolist() == [0, 3]


def test_row_multiplicity_counts_each_row_in_every_chunk():
    # Clip counts over chunk values are computed per row with these weights: they must be exact.
    rng = np.random.default_rng(0)
    for _ in range(200):
        lengths = rng.integers(1, 15, size=rng.integers(1, 6))
        horizon = int(rng.integers(1, 12))
        bounds = np.concatenate([[0], np.cumsum(lengths)])
        episodes, rows = list(zip(bounds[:-1], bounds[1:])), int(bounds[-1])
        idx, _ = chunk_index(*frame_bounds(episodes, rows), horizon)
        assert (row_multiplicity(episodes, rows, horizon) == np.bincount(idx.ravel(), minlength=rows)).all()


def test_horizon_in_seconds_uses_fps():
    assert horizon_steps(horizon_seconds=1.0, fps=30) == 30
    assert horizon_steps(horizon=7) == 7
    with pytest.raises(DatasetError, match="fps"):
        horizon_steps(horizon_seconds=1.0, fps=None)


def test_fixture_is_what_the_script_generates(tmp_path):
    import subprocess
    import sys

    from _lerobot_common import REPO

    subprocess.run([sys.executable, str(REPO / "fixtures" / "make_fixture.py"), "--out", str(tmp_path / "t")], check=True,
                   capture_output=True)
    made = sorted(p.relative_to(tmp_path / "t") for p in (tmp_path / "t").rglob("*") if p.is_file())
    assert made == sorted(p.relative_to(FIXTURE) for p in FIXTURE.rglob("*") if p.is_file())
    for rel in made:  # parquet bytes carry the writer's version, so compare content
        a, b = tmp_path / "t" / rel, FIXTURE / rel
        if rel.suffix == ".parquet":
            assert pq.read_table(a).equals(pq.read_table(b)), rel
        else:
            assert a.read_text() == b.read_text(), rel


# --- bad input: one DatasetError naming the file and what to do -------------------------------


def _copy_fixture(tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(FIXTURE, dst)
    return dst


def test_missing_info_json(tmp_path):
    ds = _copy_fixture(tmp_path)
    (ds / "meta" / "info.json").unlink()
    with pytest.raises(DatasetError, match=r"meta/info.json: not found.*Point DATASET"):
        open_dataset(ds)


def test_unknown_action_key_lists_the_candidates(tmp_path):
    with pytest.raises(DatasetError, match=r"no action column 'act'.*\['action', 'observation.state'\].*--action-key"):
        open_dataset(FIXTURE, action_key="act")


def test_corrupt_parquet(tmp_path):
    ds = _copy_fixture(tmp_path)
    f = ds / "data" / "chunk-000" / "file-000.parquet"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(DatasetError, match=r"file-000.parquet: not a readable parquet file.*restore"):
        open_dataset(ds)


def test_nan_actions(tmp_path):
    ds = _copy_fixture(tmp_path)
    f = ds / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(f)
    a = t.column("action").combine_chunks()
    values = a.flatten().to_numpy().copy()
    values[6 * 17 + 2] = np.nan
    t = t.set_column(t.schema.get_field_index("action"), "action", pa.FixedSizeListArray.from_arrays(pa.array(values), 6))
    pq.write_table(t, f)
    src = open_dataset(ds)
    with pytest.raises(DatasetError, match=r"file-000.parquet: 'action' holds NaN or inf in 1 rows \(first: row 17\)"):
        read_actions(src, src.files[0])
