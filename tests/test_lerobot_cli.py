"""advtok fit-bpe / encode from the command line: bad input, safety of source and output."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
import pyarrow.parquet as pq  # noqa: E402

from _lerobot_common import DATA, FIXTURE, REPO, fitted, needs_shared, tree_hash  # noqa: E402
from advtok.cli.app import main  # noqa: E402

DATA_FILE = "data/chunk-000/file-000.parquet"


@pytest.fixture(scope="module")
def tiny_tok(tmp_path_factory):
    out = tmp_path_factory.mktemp("tok") / "fast"
    assert main(["fit-bpe", str(FIXTURE), "--out", str(out), "--horizon", "8", "--vocab-size", "128"]) == 0
    return out


def _copy(tmp_path, name="ds"):
    dst = tmp_path / name
    shutil.copytree(FIXTURE, dst)
    return dst


def _set_actions(ds, fn):
    f = ds / DATA_FILE
    t = pq.read_table(f)
    a = t.column("action").combine_chunks()
    d = a.type.list_size
    values = fn(a.flatten().to_numpy().reshape(-1, d).copy())
    col = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1).astype(np.float32)), values.shape[1])
    pq.write_table(t.set_column(t.schema.get_field_index("action"), "action", col), f)


def _nothing_written(out):
    assert not out.exists(), f"{out} was written"
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert not leftovers, leftovers


def _one_error_line(capsys, *needles):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error:"), err
    for needle in needles:
        assert needle in err, (needle, err)
    return err


def test_help_of_both_commands(capsys):
    for cmd in ("fit-bpe", "encode"):
        assert main([cmd, "--help"]) == 0
        assert "--out" in capsys.readouterr().out


def test_fit_and_encode_print_json(tmp_path, tiny_tok, capsys):
    out = tmp_path / "enc"
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 600 and res["horizon"] == 8 and res["token_length"] >= 1
    assert main(["fit-bpe", str(FIXTURE), "--out", str(tmp_path / "t2"), "--scheme", "bins", "--horizon-seconds", "0.2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["horizon"] == 6 and res["tokens_per_chunk"]["max"] == 36  # 0.2 s at 30 fps; bins: H*D tokens


def test_encode_summary_counts_files_rewritten_whole(tmp_path, tiny_tok, capsys, monkeypatch):
    # Through the console script: a normal dataset has every file spliced, which the summary and
    # --json say. A file of a case the splice does not take (a row group larger than pyarrow writes:
    # here every one, the limit lowered in this process) is rewritten whole and counted.
    from advtok.lerobot import filework

    script = Path(sys.executable).parent / "advtok"
    env = {**os.environ, "COLUMNS": "200"}
    args = ["encode", str(FIXTURE), "--tokenizer", str(tiny_tok)]
    proc = subprocess.run([str(script), *args, "--out", str(tmp_path / "a"), "--json"], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert (res["rewritten_files"], res["rewritten_cases"]) == (0, {})
    proc = subprocess.run([str(script), *args, "--out", str(tmp_path / "b")], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0 and "rewritten whole" in proc.stdout and "none: every data file kept" in proc.stdout
    monkeypatch.setattr(filework, "MAX_ROW_GROUP_ROWS", 0)
    assert main([*args, "--out", str(tmp_path / "c"), "--workers", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert (res["rewritten_files"], res["rewritten_cases"]) == (1, {filework.LARGE_ROW_GROUP: 1})


@pytest.mark.parametrize("case", ["missing-info", "unknown-key", "corrupt-parquet", "nan-actions", "dim-mismatch"])
def test_bad_input_gives_one_line_exit_1_and_writes_nothing(case, tmp_path, tiny_tok, capsys):
    ds = _copy(tmp_path)
    before = tree_hash(ds)
    args, needles = [], [str(ds)]
    if case == "missing-info":
        (ds / "meta" / "info.json").unlink()
        before = tree_hash(ds)
        needles += ["meta/info.json", "Point DATASET"]
    elif case == "unknown-key":
        args = ["--action-key", "actions"]
        needles += [DATA_FILE, "--action-key"]
    elif case == "corrupt-parquet":
        f = ds / DATA_FILE
        f.write_bytes(f.read_bytes()[:5000])
        before = tree_hash(ds)
        needles += [DATA_FILE, "restore"]
    elif case == "nan-actions":
        _set_actions(ds, lambda a: np.where(np.arange(a.size).reshape(a.shape) == 333, np.nan, a))
        before = tree_hash(ds)
        needles += [DATA_FILE, "NaN", "row 55"]
    elif case == "dim-mismatch":
        _set_actions(ds, lambda a: a[:, :5])
        before = tree_hash(ds)
        needles = [str(tiny_tok), "6-dim", "5-dim", "fit-bpe"]
    out = tmp_path / "out"
    code = main(["encode", str(ds), "--tokenizer", str(tiny_tok), "--out", str(out), *args])
    assert code == 1
    _one_error_line(capsys, *needles)
    _nothing_written(out)
    assert tree_hash(ds) == before
    if case != "dim-mismatch":  # fit-bpe refuses the same input the same way
        tok_out = tmp_path / "tok"
        assert main(["fit-bpe", str(ds), "--out", str(tok_out), "--horizon", "8", *args]) == 1
        _one_error_line(capsys, str(ds))
        _nothing_written(tok_out)


def test_existing_out_is_refused_unless_overwrite(tmp_path, tiny_tok, capsys):
    out = tmp_path / "enc"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out)]) == 1
    _one_error_line(capsys, str(out), "--overwrite")
    assert (out / "keep.txt").read_text() == "mine"
    # --overwrite replaces only advtok's own output: a folder of the user's is left alone.
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out), "--overwrite"]) == 1
    _one_error_line(capsys, str(out), "not a dataset written by advtok encode")
    assert (out / "keep.txt").read_text() == "mine"
    (out / "keep.txt").unlink()
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out)]) == 0  # empty: taken over
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out), "--overwrite"]) == 0
    assert (out / "meta" / "advtok.json").is_file()
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(FIXTURE / "x")]) == 1
    _one_error_line(capsys, "lies inside the input")


def test_workers_give_identical_files(tmp_path, tiny_tok, monkeypatch):
    # Split the fixture's episodes over several files (a v2.1-like layout of the same data is not needed:
    # any multi-file dataset exercises the process pool).
    ds = _copy(tmp_path)
    t = pq.read_table(ds / DATA_FILE)
    (ds / DATA_FILE).unlink()
    ep = t.column("episode_index").to_numpy()
    for e in np.unique(ep):
        rows = np.flatnonzero(ep == e)
        pq.write_table(t.slice(rows[0], len(rows)), ds / f"data/chunk-000/file-{e:03d}.parquet")
    one, two = tmp_path / "w1", tmp_path / "w2"
    assert main(["encode", str(ds), "--tokenizer", str(tiny_tok), "--out", str(one), "--workers", "1"]) == 0
    assert main(["encode", str(ds), "--tokenizer", str(tiny_tok), "--out", str(two), "--workers", "2"]) == 0
    assert main(["encode", str(ds), "--tokenizer", str(tiny_tok), "--out", str(tmp_path / "auto")]) == 0  # one per core
    h1, h2, ha = tree_hash(one), tree_hash(two), tree_hash(tmp_path / "auto")
    for h in (h1, h2, ha):
        h.pop("meta/advtok.json")  # it records nothing per run but is free to
    assert h1 == h2 == ha and sum(k.startswith("data/") for k in h1) == 4
    # Token arrays held in memory between the stages, or spilled to token files: the same files.
    from advtok.lerobot import encode

    monkeypatch.setattr(encode, "TOKENS_IN_MEMORY", 0)
    assert main(["encode", str(ds), "--tokenizer", str(tiny_tok), "--out", str(tmp_path / "w0"), "--workers", "1"]) == 0
    h0 = tree_hash(tmp_path / "w0")
    h0.pop("meta/advtok.json")
    assert h0 == h1


def test_fast_artifact_encodes_as_textual_fast(tmp_path, tiny_tok):
    out = tmp_path / "enc"
    assert main(["encode", str(FIXTURE), "--tokenizer", str(tiny_tok), "--out", str(out),
                 "--scheme", "textual-fast", "--vlm-tokenizer", "qwen2.5"]) == 0
    meta = json.loads((out / "meta" / "advtok.json").read_text())
    assert meta["scheme"] == "textual-fast" and meta["vlm_tokenizer"]
    import advtok

    assert advtok.load(out / "meta" / "advtok_tokenizer").scheme == "textual-fast"


def _running(pid: str) -> bool:
    try:
        return "State:\tZ" not in Path(f"/proc/{pid}/status").read_text()  # a zombie has exited
    except FileNotFoundError:
        return False


@needs_shared()
def test_killed_run_leaves_nothing_that_looks_finished(tmp_path):
    src = DATA / "dobot-cr5-81"  # 81 data files: slow enough to kill in the middle
    tok = fitted(src, "fast")
    before = tree_hash(src)
    out = tmp_path / "enc"
    cmd = [sys.executable, "-m", "advtok.cli.app", "encode", str(src), "--tokenizer", str(tok), "--out", str(out),
           "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    partial = None
    while time.monotonic() < deadline and proc.poll() is None:
        found = [p for p in tmp_path.iterdir() if p.name.startswith(".enc.advtok-partial-")]
        if found and len(list((found[0] / "data").rglob("*.parquet"))) >= 5:  # killed while writing data files
            partial = found[0]
            break
        time.sleep(0.01)
    assert partial is not None and proc.poll() is None, "the run ended before it could be killed"
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    workers = children.read_text().split() if children.exists() else []
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # Its worker processes die with it (no writer keeps adding files to the hidden folder).
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(_running(w) for w in workers):
        time.sleep(0.01)
    assert not any(_running(w) for w in workers), workers
    assert not out.exists()
    assert not (partial / "meta" / "info.json").exists()  # the hidden leftover is not a dataset
    assert tree_hash(src) == before
    # The next run cleans the dead run's leftover and finishes.
    assert main(["encode", str(src), "--tokenizer", str(tok), "--out", str(out)]) == 0
    assert not partial.exists() and (out / "meta" / "info.json").is_file()
    assert tree_hash(src) == before


def test_fit_samples_full_windows_with_stride_and_max_chunks(tmp_path, capsys):
    # The fixture's episodes have 120, 140, 160 and 180 frames: with H=8 and stride 5 the full
    # windows are ceil((len - 7) / 5) per episode.
    expected = sum(-(-(n - 7) // 5) for n in (120, 140, 160, 180))
    args = ["fit-bpe", str(FIXTURE), "--scheme", "bins", "--horizon", "8", "--stride", "5", "--json"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["windows_available"] == expected and res["chunks_fitted"] == expected
    assert main(args + ["--out", str(tmp_path / "b"), "--max-chunks", "40"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["windows_available"] == expected and res["chunks_fitted"] == 40
