"""``advtok report OUT`` on an encoded dataset checks every frame's stored tokens.

A clean ``advtok encode`` output passes; overwriting one frame's tokens (with
another frame's valid tokens, or with ids no tokenizer makes) is caught, and the
report names exactly that frame.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
DATASET = SHARED / "data" / "so101-record-test"

pytestmark = pytest.mark.skipif(not DATASET.is_dir(), reason=f"no shared dataset at {DATASET}")


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    """so101-record-test encoded with a FAST tokenizer fitted on it (H=10)."""
    import advtok
    import advtok.lerobot as alr
    from advtok.lerobot import open_dataset, read_actions

    encode_dataset = getattr(alr, "encode_dataset", None)
    if encode_dataset is None:
        pytest.skip("advtok.lerobot.encode_dataset (advtok encode) is not available")
    from advtok.lerobot.chunks import chunk_index, frame_bounds

    src = open_dataset(DATASET)
    actions = read_actions(src, src.files[0])
    start, stop = frame_bounds([(e.start, e.stop) for e in src.files[0].episodes], len(actions))
    idx, _ = chunk_index(start, stop, 10)
    d = tmp_path_factory.mktemp("check")
    advtok.fit(actions[idx], scheme="fast").save(d / "tok")
    out = d / "so101-tokens"
    encode_dataset(DATASET, str(d / "tok"), out)
    return out


def data_file(root: Path) -> Path:
    files = sorted((root / "data").rglob("*.parquet"))
    assert len(files) == 1
    return files[0]


def overwrite_frame(root: Path, row: int, ids: np.ndarray) -> dict:
    """Replace one row's action.tokens / action.token_len in place; return that row's frame identity."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = data_file(root)
    table = pq.read_table(path)
    tokens = np.array(table.column("action.tokens").to_pylist(), dtype=np.int32)
    lens = np.array(table.column("action.token_len").to_pylist(), dtype=np.int32)
    pad = json.loads((root / "meta" / "advtok.json").read_text())["pad_id"]
    tokens[row] = pad
    tokens[row, : len(ids)] = ids
    lens[row] = len(ids)
    width = tokens.shape[1]
    cols = {
        "action.tokens": pa.FixedSizeListArray.from_arrays(pa.array(tokens.reshape(-1), pa.int32()), width),
        "action.token_len": pa.array(lens, pa.int32()),
    }
    for name, arr in cols.items():
        i = table.schema.get_field_index(name)
        table = table.set_column(i, table.schema.field(name), arr)
    pq.write_table(table, path)
    return {k: table.column(k)[row].as_py() for k in ("index", "episode_index", "frame_index")}


def run_report(root: Path, tmp_path: Path):
    from advtok.cli.app import main

    js = tmp_path / "check.json"
    rc = main(["report", str(root), "--json", str(js)])
    return rc, json.loads(js.read_text())


def test_clean_encode_output_passes(encoded, tmp_path):
    rc, report = run_report(encoded, tmp_path)
    assert rc == 0
    check = report["check"]
    assert check["ok"] and check["frames_failed"] == 0
    assert check["frames_checked"] == report["source"]["n_frames"] == 1492
    # With nothing else asked for, the stored tokenizer is scored too.
    assert [s["scheme"] for s in report["schemes"]] == ["fast"]
    assert report["schemes"][0]["decode_failures"]["count"] == 0


def test_another_frames_tokens_are_caught_and_named(encoded, tmp_path):
    import pyarrow.parquet as pq

    root = tmp_path / "corrupt"
    shutil.copytree(encoded, root)
    table = pq.read_table(data_file(root), columns=["action.tokens", "action.token_len", "episode_index"])
    tokens = table.column("action.tokens").to_pylist()
    lens = table.column("action.token_len").to_pylist()
    episodes = np.array(table.column("episode_index").to_pylist())
    victim = int(np.flatnonzero(episodes == episodes.max())[40])  # a frame inside the last episode
    donor = 40  # a frame of the first episode: a different arm pose
    frame = overwrite_frame(root, victim, np.array(tokens[donor][: lens[donor]]))

    rc, report = run_report(root, tmp_path)
    assert rc == 1
    check = report["check"]
    assert not check["ok"] and check["frames_failed"] == 1
    bad = check["failures"][0]
    assert bad["kind"] == "out_of_bound"
    assert (bad["index"], bad["episode_index"], bad["frame_index"]) == (
        frame["index"], frame["episode_index"], frame["frame_index"])
    assert bad["row"] == victim


def test_ids_no_tokenizer_makes_are_a_named_decode_failure(encoded, tmp_path, capsys):
    import advtok
    from advtok.cli.app import main

    root = tmp_path / "garbage"
    shutil.copytree(encoded, root)
    tok = advtok.load(root / "meta" / "advtok_tokenizer")
    frame = overwrite_frame(root, 7, np.array([tok.vocab_size + 5, tok.vocab_size + 9], dtype=np.int32))

    capsys.readouterr()
    rc = main(["report", str(root)])
    out, err = capsys.readouterr()
    assert rc == 1
    assert "1 of 1,492 frames" in out
    # One red line names the frame; the table above it says what is wrong.
    assert f"index {frame['index']}, episode {frame['episode_index']}, frame {frame['frame_index']}" in err
    assert "decode_failure" in err and "the stored tokens do not decode" in out.replace("\n", " ")
    rc, report = run_report(root, tmp_path)
    bad = report["check"]["failures"]
    assert len(bad) == 1 and bad[0]["kind"] == "decode_failure" and bad[0]["index"] == frame["index"]
