"""fit-bpe + encode on every real dataset and scheme: token columns decode back to each frame's chunk."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

pa = pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
import pyarrow.parquet as pq  # noqa: E402

import advtok  # noqa: E402
from _lerobot_common import (  # noqa: E402
    DATA, FIXTURE, HORIZON, SCHEMES, action_key, encoded, fitted, needs_shared, shared_datasets, tree_hash,
)
from advtok.lerobot import PAD_STEPS_COLUMN, TOKEN_LEN_COLUMN, TOKENS_COLUMN, DatasetWarning, open_dataset, read_actions  # noqa: E402
from advtok.lerobot.chunks import chunk_index, frame_bounds  # noqa: E402

CASES = [(p, s) for p in shared_datasets() + [FIXTURE] for s in SCHEMES]
_SOURCE_HASHES = {p.name: tree_hash(p) for p, _ in CASES[:: len(SCHEMES)]}


def _within_bound(tok, decoded: np.ndarray, chunks: np.ndarray) -> tuple[bool, float, float]:
    """The core's round-trip bound, in normalized space, for the normalized input (clipped where the
    tokenizer's normalization clips: bins and vla0)."""
    z = tok.normalize(chunks)
    z_hat = tok.normalize(decoded)
    bound = tok.bound
    if bound["kind"] == "l2_per_chunk":
        err = float(np.sqrt(((z_hat - z) ** 2).sum(axis=(1, 2))).max())
    else:
        err = float(np.abs(z_hat - z).max())
    return err <= bound["value"] + 1e-9, err, bound["value"]


@pytest.mark.parametrize("root,scheme", CASES, ids=[f"{p.name}-{s}" for p, s in CASES])
def test_every_frame_decodes_to_its_chunk(root, scheme):
    if root.parent == DATA and not DATA.is_dir():
        pytest.skip("../shared/data is absent")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        out = encoded(root, scheme)
        src = open_dataset(root, action_key=action_key(root))
    meta = json.loads((out / "meta" / "advtok.json").read_text())
    info = json.loads((out / "meta" / "info.json").read_text())
    L, pad_id = meta["token_length"], meta["pad_id"]
    assert meta["scheme"] == scheme and meta["horizon"] == HORIZON and meta["source"]["codebase_version"] == src.version
    assert info["codebase_version"] == src.version
    assert info["features"][TOKENS_COLUMN] == {"dtype": "int32", "shape": [L], "names": None}
    assert info["features"][TOKEN_LEN_COLUMN]["dtype"] == "int32"
    assert info["features"][PAD_STEPS_COLUMN]["dtype"] == "int32"
    tok = advtok.load(out / "meta" / "advtok_tokenizer")
    assert tok.scheme == scheme and tok.pad_id == pad_id

    clipped_norm, clipped_code = np.zeros(src.action_dim, dtype=np.int64), 0
    for f in src.files:
        table = pq.read_table(out / f.rel)
        original = pq.read_table(f.path)
        # every source column is still there, unchanged, in the same order, and ours follow
        assert table.column_names == original.column_names + [TOKENS_COLUMN, TOKEN_LEN_COLUMN, PAD_STEPS_COLUMN]
        assert table.select(original.column_names).equals(original)
        assert table.schema.field(TOKENS_COLUMN).type == pa.list_(pa.int32(), L)
        tokens = table.column(TOKENS_COLUMN).combine_chunks().flatten().to_numpy().reshape(-1, L)
        lengths = table.column(TOKEN_LEN_COLUMN).to_numpy()
        pads = table.column(PAD_STEPS_COLUMN).to_numpy()
        # the padding is the recorded pad id, and only after the real tokens
        assert (tokens[np.arange(L)[None, :] >= lengths[:, None]] == pad_id).all()
        # each frame's chunk under lerobot's delta_timestamps rule
        actions = read_actions(src, f)
        start, stop = frame_bounds([(e.start, e.stop) for e in f.episodes], f.rows)
        idx, expected_pads = chunk_index(start, stop, HORIZON)
        assert (pads == expected_pads).all()
        # the writer encodes per row and gathers; the ids and clip counts are the core's own for each chunk
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            expected = tok.encode(actions[idx])
        assert (lengths == [len(e) for e in expected]).all(), f.rel
        assert (tokens[np.arange(L)[None, :] < lengths[:, None]] == np.concatenate(expected)).all(), f.rel
        clips = tok.clip_counts(actions[idx])
        clipped_norm += clips["normalization"]
        clipped_code += clips["code_range"]
        decoded = tok.decode(tokens, lengths=lengths)
        ok, err, bound = _within_bound(tok, decoded, actions[idx])
        assert ok, f"{f.rel}: round-trip error {err:.4g} exceeds the {scheme} bound {bound:.4g}"

    assert meta["stats"]["clipped_normalization"] == clipped_norm.tolist()
    assert meta["stats"]["clipped_code_range"] == clipped_code

    # every other file is a byte copy
    src_hash, out_hash = _SOURCE_HASHES[root.name], tree_hash(out)
    data_files = {f.rel for f in src.files}
    for rel, digest in src_hash.items():
        if rel not in data_files and rel != "meta/info.json":
            assert out_hash[rel] == digest, rel


def test_sources_are_unchanged_after_all_runs():
    # Runs after the parametrized tests above (pytest keeps file order).
    for root, _ in CASES[:: len(SCHEMES)]:
        if root.is_dir():
            assert tree_hash(root) == _SOURCE_HASHES[root.name], root


@needs_shared()
def test_info_counts_that_disagreed_are_corrected_in_the_copy():
    out = encoded(DATA / "reachy2-apple-storage", "bins")
    info = json.loads((out / "meta" / "info.json").read_text())
    meta = json.loads((out / "meta" / "advtok.json").read_text())
    assert info["total_frames"] == 899
    assert any("total_frames is 14983" in w for w in meta["warnings"])


@needs_shared()
def test_quantiles_come_from_the_frames_not_lerobots_averaged_stats():
    # so101-record-test's meta/stats.json holds lerobot's q01/q99: averages of per-episode quantiles,
    # 12.9 (q01) and 3.9 (q99) units away from the data's own quantiles on the worst dim.
    root = DATA / "so101-record-test"
    tok = advtok.load(fitted(root, "fast"))
    src = open_dataset(root)
    frames = np.concatenate([read_actions(src, f) for f in src.files])
    q01, q99 = np.quantile(frames, [0.01, 0.99], axis=0)
    np.testing.assert_allclose(tok.normalizer.low, q01)
    np.testing.assert_allclose(tok.normalizer.high, q99)
    lerobot_q01 = np.array(json.loads((root / "meta" / "stats.json").read_text())["action"]["q01"])
    assert np.abs(lerobot_q01 - q01).max() > 1.0


@pytest.mark.parametrize("root", shared_datasets() + [FIXTURE], ids=lambda p: p.name)
def test_source_columns_are_copied_as_bytes_and_the_rewrite_agrees(root, tmp_path, monkeypatch):
    # The writer appends the token columns after the source's column chunks and writes a new footer;
    # the source's bytes up to its footer are the output's first bytes, and no file is rewritten. A
    # file of a case the splice does not take (a row group larger than pyarrow writes, here every
    # row group once the limit is lowered) is rewritten whole: the same table, and counted.
    from advtok.lerobot import encode, filework
    from advtok.lerobot.parquet_append import footer

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        out = encoded(root, "fast")
        src = open_dataset(root, action_key=action_key(root))
    for f in src.files:
        data = f.path.read_bytes()
        start = footer(data)[1]
        assert (out / f.rel).read_bytes()[:start] == data[:start], f.rel
    stats = json.loads((out / "meta" / "advtok.json").read_text())["stats"]
    assert (stats["rewritten_files"], stats["rewritten_cases"]) == (0, {})

    monkeypatch.setattr(filework, "MAX_ROW_GROUP_ROWS", 0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        result = encode.encode_dataset(root, fitted(root, "fast"), tmp_path / "rewritten")
    nonempty = sum(pq.ParquetFile(f.path).metadata.num_row_groups > 0 and f.rows > 0 for f in src.files)
    assert nonempty and result.rewritten_files == nonempty
    assert result.rewritten_cases == {filework.LARGE_ROW_GROUP: nonempty}
    stats = json.loads((tmp_path / "rewritten" / "meta" / "advtok.json").read_text())["stats"]
    assert stats["rewritten_files"] == nonempty
    for f in src.files:
        spliced, rewritten = pq.ParquetFile(out / f.rel), pq.ParquetFile(tmp_path / "rewritten" / f.rel)
        assert spliced.schema_arrow.equals(rewritten.schema_arrow, check_metadata=True), f.rel
        assert spliced.read().equals(rewritten.read()), f.rel
        assert spliced.metadata.num_row_groups == rewritten.metadata.num_row_groups


def test_batches_across_files_give_each_file_what_it_gets_alone(tmp_path, monkeypatch):
    # In one process the writer encodes small files in groups, in batches that cross file borders.
    # Every file must still get exactly its own ids, lengths, padded steps and clip counts. A
    # compat code fitted on part of the data clips the rest below its smallest code, so the
    # per-file clip counts of a shared batch are exercised too.
    from advtok.lerobot import encode, filework

    rng = np.random.default_rng(3)
    horizon, dim, sizes = 4, 3, [23, 5, 0, 40, 17, 1, 31]  # an empty file too
    tok = advtok.fit(rng.uniform(-1, 1, (3000, horizon, dim)), "fast", compat="pi-fast", vocab_size=300)
    tok.save(tmp_path / "tok")
    files, jobs = [], []
    for n, rows in enumerate(sizes):
        # Smooth paths that sink to -1 in later files: a DC code below any the fit saw, clipped.
        z = np.clip(np.cumsum(rng.normal(0, 0.05, (rows, dim)), axis=0) - 0.3 * n, -1, 1)
        half = rows // 2
        job = filework.FileJob(src=f"file-{n}", rel=f"file-{n}", action_key="a", action_dim=dim,
                             episodes=((0, half), (half, rows)) if half else ((0, rows),) if rows else (), rows=rows,
                             horizon=horizon, tokenizer_dir=str(tmp_path / "tok"), scratch="")
        start, stop = filework.frame_bounds(job.episodes, rows)
        files.append(filework._Rows(job, z, np.zeros(dim, dtype=np.int64), start, stop))
        jobs.append(job)
    monkeypatch.setattr(filework, "FLOATS_PER_BATCH", 60 * horizon * dim)
    groups = encode._groups(jobs)
    assert [len(g) for g in groups] == [4, 3]  # consecutive files, about one batch each (117 rows, batches of 60)
    assert [len(g) for g in encode._groups(jobs, parts=4)] == [3, 1, 2, 1]  # 4 even shares for 2 workers
    monkeypatch.setattr(filework, "FLOATS_PER_BATCH", 256 * horizon * dim)
    together = filework._tokens(files)  # one batch of all 117 rows
    monkeypatch.setattr(filework, "MIN_BATCH_ROWS", 1)
    monkeypatch.setattr(filework, "FLOATS_PER_BATCH", 10 * horizon * dim)
    small = filework._tokens(files)  # 10-row batches: several per file, one across the empty file, one around a single row
    assert sum(t.clipped_code_range for t in together) > 0
    for n, f in enumerate(files):
        alone = filework._tokens([f])[0]
        direct = tok.code.encode_flat(f.z[filework.chunk_index(f.start, f.stop, horizon)[0]])
        for got in (together[n], small[n]):
            assert np.array_equal(got.flat, alone.flat) and np.array_equal(got.flat, direct[0]), n
            assert np.array_equal(got.lengths, direct[1]) and np.array_equal(got.pad_steps, alone.pad_steps), n
            assert got.clipped_code_range == alone.clipped_code_range == direct[2], n


@settings(max_examples=40, deadline=None)
@given(width=st.integers(1, 40), sizes=st.lists(st.integers(0, 70), max_size=4), seed=st.integers(0, 2**32 - 1))
def test_spliced_token_columns_read_back_exactly(tmp_path_factory, width, sizes, seed):
    # Over row groups of any size (empty ones, and files of none, too), the source's bytes come
    # first, its row groups stay, and pyarrow reads back exactly the padded ids, lengths and steps.
    from advtok.lerobot import filework
    from advtok.lerobot.parquet_append import footer
    from advtok.lerobot.reader import parquet_file

    tmp = tmp_path_factory.mktemp("splice")
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    table = pa.table({"a": pa.array(rng.normal(size=n)), "b": pa.array(rng.integers(0, 9, n))})
    src = tmp / "src.parquet"
    with pq.ParquetWriter(src, table.schema, compression="snappy") as w:
        row = 0
        for k in sizes:
            w.write_table(table.slice(row, k), row_group_size=max(1, k))
            row += k
    lengths = rng.integers(0, width + 1, n).astype(np.int32)
    flat = rng.integers(-2**31, 2**31 - 1, int(lengths.sum()), dtype=np.int64).astype(np.int32)
    pads = rng.integers(0, 9, n).astype(np.int32)
    assert filework._write_rows(parquet_file(src), str(src), str(tmp / "out.parquet"), flat, lengths, pads, width,
                                -7) is None
    data = src.read_bytes()
    assert (tmp / "out.parquet").read_bytes()[: footer(data)[1]] == data[: footer(data)[1]]
    out = pq.ParquetFile(tmp / "out.parquet")
    assert [out.metadata.row_group(g).num_rows for g in range(out.metadata.num_row_groups)] == sizes
    got = out.read()
    assert got.select(["a", "b"]).equals(table)
    ids = got.column(TOKENS_COLUMN).combine_chunks().flatten().to_numpy().reshape(n, width)
    expect = np.full((n, width), -7, np.int32)
    expect[np.arange(width)[None, :] < lengths[:, None]] = flat
    assert np.array_equal(ids, expect)
    assert np.array_equal(got.column(TOKEN_LEN_COLUMN).to_numpy(), lengths)
    assert np.array_equal(got.column(PAD_STEPS_COLUMN).to_numpy(), pads)


def test_a_footer_the_splice_cannot_take_is_an_error_not_a_silent_rewrite(tmp_path):
    # A plaintext footer that declares encrypted columns: pyarrow opens the file (these columns are
    # in fact plain), but the splice refuses it, and encode says so in one line instead of quietly
    # rewriting the file. The source is left as it was and nothing appears at --out.
    import shutil
    import struct

    from advtok.errors import DatasetError
    from advtok.lerobot import parquet_append as P

    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    victim = sorted((root / "data").rglob("*.parquet"))[0]
    data = victim.read_bytes()
    meta, start = P.footer(data)
    s, _ = P._read_struct(meta, 0, {})
    s.fields.append([8, P._STRUCT, P.Struct([[1, P._STRUCT, P.Struct([])]])])  # encryption_algorithm: AES_GCM_V1
    out = bytearray()
    P._write_struct(s, out)
    victim.write_bytes(data[:start] + bytes(out) + struct.pack("<I", len(out)) + P.MAGIC)
    assert pq.ParquetFile(victim).read().num_rows > 0
    before = tree_hash(root)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        with pytest.raises(DatasetError, match="encrypted columns") as err:
            advtok.lerobot.encode_dataset(root, fitted(FIXTURE, "fast"), tmp_path / "out")
    assert str(victim) in str(err.value) and "\n" not in str(err.value)
    assert tree_hash(root) == before and not (tmp_path / "out").exists()


def test_a_file_with_an_empty_row_group_is_still_spliced(tmp_path):
    # An empty row group gets empty token columns, and the source's column chunks are still
    # copied as bytes rather than the whole file rewritten.
    from advtok.lerobot import filework
    from advtok.lerobot.parquet_append import footer
    from advtok.lerobot.reader import parquet_file

    table = pa.table({"a": pa.array([1, 2, 3], pa.int64())})
    src = tmp_path / "src.parquet"
    with pq.ParquetWriter(src, table.schema) as w:
        for part in (table, table.slice(0, 0), table):
            w.write_table(part)
    lengths, pads = np.array([2, 1, 3, 1, 2, 3], np.int32), np.zeros(6, np.int32)
    flat = np.arange(int(lengths.sum()), dtype=np.int32)
    assert filework._write_rows(parquet_file(src), str(src), str(tmp_path / "out.parquet"), flat, lengths, pads, 3, -1) is None
    data = src.read_bytes()
    assert (tmp_path / "out.parquet").read_bytes()[: footer(data)[1]] == data[: footer(data)[1]]
    out = pq.ParquetFile(tmp_path / "out.parquet")
    assert [out.metadata.row_group(g).num_rows for g in range(3)] == [3, 0, 3]
    got = out.read().column(TOKENS_COLUMN).to_pylist()
    assert got == [[0, 1, -1], [2, -1, -1], [3, 4, 5], [6, -1, -1], [7, 8, -1], [9, 10, 11]]
