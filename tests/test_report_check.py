"""``advtok report OUT`` on a dataset written by ``advtok encode`` checks every frame's stored tokens.

A clean ``advtok encode`` output passes; overwriting one frame's tokens (with
another frame's valid tokens, or with ids no tokenizer makes) is caught, and the
report names exactly that frame. Two datasets: a single-file v3.0 one, and a
v2.1 one with 25 files and no ``index`` column (frames are then named by their
global row).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
DATA = SHARED / "data"
DATASETS = ["so101-record-test", "so101-bimanual-cloth"]

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"no shared datasets at {DATA}")


def has_command(name: str) -> bool:
    from advtok.cli.app import app

    return any((c.name or getattr(c.callback, "__name__", "")) == name for c in app.registered_commands)


@pytest.fixture(scope="module", params=DATASETS)
def encoded(request, tmp_path_factory):
    """The dataset encoded by the ``advtok encode`` command with a FAST tokenizer fitted on it (H=10)."""
    import advtok
    from advtok.cli.app import main
    from advtok.report.dataset import DatasetChunks

    if not has_command("encode"):
        pytest.skip("the 'advtok encode' command is not available")
    src = DATA / request.param
    chunks, _ = DatasetChunks.read(src).chunks(10)
    d = tmp_path_factory.mktemp(f"check-{request.param}")
    advtok.fit(chunks, scheme="fast").save(d / "tok")
    out = d / "tokens"
    assert main(["encode", str(src), "-t", str(d / "tok"), "-o", str(out), "--json"]) == 0
    return out


def data_files(root: Path) -> list[Path]:
    return sorted((root / "data").rglob("*.parquet"))


def read(path: Path, columns=None):
    import pyarrow.parquet as pq

    return pq.read_table(path, columns=columns)


def overwrite_frame(root: Path, path: Path, row: int, ids: np.ndarray) -> None:
    """Replace one row's action.tokens / action.token_len in place, padding with the stored pad id."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = read(path)
    tokens = np.array(table.column("action.tokens").to_pylist(), dtype=np.int32)
    lens = np.array(table.column("action.token_len").to_pylist(), dtype=np.int32)
    pad = json.loads((root / "meta" / "advtok.json").read_text())["pad_id"]
    tokens[row] = pad
    tokens[row, : len(ids)] = ids
    lens[row] = len(ids)
    cols = {
        "action.tokens": pa.FixedSizeListArray.from_arrays(pa.array(tokens.reshape(-1), pa.int32()), tokens.shape[1]),
        "action.token_len": pa.array(lens, pa.int32()),
    }
    for name, arr in cols.items():
        i = table.schema.get_field_index(name)
        table = table.set_column(i, table.schema.field(name), arr)
    pq.write_table(table, path)


def frame_identity(root: Path, path: Path, row: int) -> dict:
    """What the report must call this frame: index (or global row), episode_index, frame_index."""
    files = data_files(root)
    before = sum(read(f, ["episode_index"]).num_rows for f in files[: files.index(path)])
    t = read(path)
    index = t.column("index")[row].as_py() if "index" in t.column_names else before + row
    return {"row": before + row, "index": index, "episode_index": t.column("episode_index")[row].as_py(),
            "frame_index": t.column("frame_index")[row].as_py()}


def run_report(root: Path, tmp_path: Path):
    from advtok.cli.app import main

    js = tmp_path / "check.json"
    rc = main(["report", str(root), "--json-out", str(js)])
    return rc, json.loads(js.read_text())


def test_clean_encode_output_passes(encoded, tmp_path):
    rc, report = run_report(encoded, tmp_path)
    assert rc == 0
    check = report["check"]
    assert check["ok"] and check["frames_failed"] == 0
    assert check["frames_checked"] == report["source"]["n_frames"] == sum(read(f).num_rows for f in data_files(encoded))
    # With nothing else asked for, the stored tokenizer is scored too.
    assert [s["scheme"] for s in report["schemes"]] == ["fast"]
    assert report["schemes"][0]["decode_failures"]["count"] == 0


def test_another_frames_tokens_are_caught_and_named(encoded, tmp_path):
    root = tmp_path / "corrupt"
    shutil.copytree(encoded, root)
    files = data_files(root)
    victim_file = files[len(files) // 2]
    victim_row = min(40, read(victim_file).num_rows - 1)
    # The donor: the frame of the first file whose action is farthest from the victim's.
    acts = np.array(read(files[0], ["action"]).column("action").to_pylist(), dtype=np.float64)
    target = np.array(read(victim_file, ["action"]).column("action")[victim_row].as_py(), dtype=np.float64)
    spread = acts.std(axis=0) + 1e-9
    donor = int(np.argmax(np.abs((acts - target) / spread).max(axis=1)))
    t = read(files[0], ["action.tokens", "action.token_len"])
    ids = np.array(t.column("action.tokens")[donor].as_py()[: t.column("action.token_len")[donor].as_py()])
    overwrite_frame(root, victim_file, victim_row, ids)
    want = frame_identity(root, victim_file, victim_row)

    rc, report = run_report(root, tmp_path)
    assert rc == 1
    check = report["check"]
    assert not check["ok"] and check["frames_failed"] == 1
    bad = check["failures"][0]
    assert bad["kind"] == "out_of_bound", bad
    assert {k: bad[k] for k in want} == want


def test_ids_no_tokenizer_makes_are_a_named_decode_failure(encoded, tmp_path, capsys):
    import advtok
    from advtok.cli.app import main

    root = tmp_path / "garbage"
    shutil.copytree(encoded, root)
    tok = advtok.load(root / "meta" / "advtok_tokenizer")
    victim_file = data_files(root)[-1]
    overwrite_frame(root, victim_file, 7, np.array([tok.vocab_size + 5, tok.vocab_size + 9], dtype=np.int32))
    want = frame_identity(root, victim_file, 7)

    capsys.readouterr()
    rc = main(["report", str(root)])
    out, err = capsys.readouterr()
    assert rc == 1
    n = sum(read(f).num_rows for f in data_files(root))
    assert f"1 of {n:,} frames" in out
    # One red line names the frame; the table above it says what is wrong.
    assert f"index {want['index']}, episode {want['episode_index']}, frame {want['frame_index']}" in err
    assert "decode_failure" in err and "the stored tokens do not decode" in out
    rc, report = run_report(root, tmp_path)
    bad = report["check"]["failures"]
    assert len(bad) == 1 and bad[0]["kind"] == "decode_failure"
    assert {k: bad[0][k] for k in want} == want
