"""The C library (advtok/_native.c) against the reference backend: advtok/_reference.py, and HF tokenizers
for the BPE merge. The same bits on every loop, on hypothesis-generated edge cases and on real data. Only
these cross-checks need the C library; test_sanitizers.py runs them again on a build with
AddressSanitizer and UndefinedBehaviorSanitizer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import advtok
from advtok import _native, _parallel, _reference, bpe, ragged, stages
from advtok.bpe import DENSE_PAIRS, Merger, SymbolBPE
from advtok.verify import build_batch
from conftest import needs_shared, shared_datasets, use_reference
from test_bpe import RUN_VALUES, SEGMENTS, _runs_row, trained, trained_on_runs  # noqa: F401 (fixtures)

needs_native = pytest.mark.skipif(_native.lib is None, reason=f"the C library is not in use: {_native.why_not}")
pytestmark = needs_native


def _assert_same_as_hf(symbol: SymbolBPE, codes: np.ndarray):
    flat, lengths, ok = _native.encode_symbol_rows(codes, symbol._symbol_ids, *symbol._merger.args)
    assert ok and flat.dtype == np.int32 and lengths.dtype == np.int64
    for row, ids in zip(codes, ragged.split(flat, lengths)):
        assert ids.tolist() == symbol.tokenizer.encode(SymbolBPE._row_str(row)).ids, row.tolist()
    # And what SymbolBPE.encode_flat itself returns (C, threaded over rows for big batches).
    got_flat, got_lengths = symbol.encode_flat(codes)
    assert np.array_equal(got_flat, flat) and np.array_equal(got_lengths, lengths)
    return flat, lengths


def _hf_rows(symbol: SymbolBPE, codes: np.ndarray):
    return ragged.concat([e.ids for e in symbol.tokenizer.encode_batch([SymbolBPE._row_str(r) for r in codes])])


@settings(max_examples=80, deadline=None)
@given(rows=st.lists(SEGMENTS, min_size=1, max_size=12))
def test_runs_match_hf(trained_on_runs, rows):
    """Runs of one symbol, odd lengths, runs that meet after a merge: the run-node merge, in C."""
    _, symbol = trained_on_runs
    raw = np.array([_runs_row(segs, 64) for segs in rows], dtype=np.int64)
    _assert_same_as_hf(symbol, np.searchsorted(np.sort(RUN_VALUES), raw))


@settings(max_examples=25, deadline=None)
@given(rows=st.lists(st.lists(st.integers(0, 200), min_size=40, max_size=40), min_size=1, max_size=70))
def test_random_rows_match_hf(trained, rows):
    _, symbol = trained
    _assert_same_as_hf(symbol, np.array(rows, dtype=np.int64))


def test_blocks_and_threads_match_hf(trained_on_runs, monkeypatch):
    """Batches that span several blocks (4096 symbols), rows longer than a block, and threads in
    encode_flat (the threshold lowered, so small batches split too): rows cut where a block fills up."""
    _, symbol = trained_on_runs
    monkeypatch.setattr(_parallel, "PARALLEL_WORK", 2000)
    rng = np.random.default_rng(3)
    for width, rows in ((1, 9000), (63, 200), (64, 200), (4097, 3)):
        pool = np.array([_runs_row([(int(rng.choice(RUN_VALUES)), int(rng.integers(1, 70))) for _ in range(5)], width)
                         for _ in range(50)], dtype=np.int64)
        raw = pool[rng.integers(0, len(pool), size=rows)]
        codes = np.searchsorted(np.sort(RUN_VALUES), raw).astype(np.int32)
        flat, lengths, ok = _native.encode_symbol_rows(codes, symbol._symbol_ids, *symbol._merger.args)
        want_flat, want_lengths = _hf_rows(symbol, codes)
        assert ok and np.array_equal(flat, want_flat) and np.array_equal(lengths, want_lengths)
        assert len(_parallel.row_parts(len(codes), codes.size)) > 1
        got_flat, got_lengths = symbol.encode_flat(codes)
        assert np.array_equal(got_flat, flat) and np.array_equal(got_lengths, lengths)
    for shape in ((0, 40), (5, 0)):  # no rows, and rows with no symbols
        flat, lengths, ok = _native.encode_symbol_rows(np.zeros(shape, dtype=np.int64), symbol._symbol_ids,
                                                       *symbol._merger.args)
        assert ok and flat.size == 0 and lengths.tolist() == [0] * shape[0]


@pytest.fixture(scope="module")
def big_vocab():
    """A vocabulary past DENSE_PAIRS: its merge table is the hash table."""
    rng = np.random.default_rng(2)
    codes = np.clip(np.rint(np.cumsum(rng.normal(0, 4, size=(3000, 60)), axis=1)) + 100, 0, 200).astype(np.int64)
    symbol = SymbolBPE.train(codes, 2600, 201)
    assert int(symbol._merger.n) ** 2 > DENSE_PAIRS and symbol._merger.table[0].size > 0
    return symbol, codes


def test_hash_table_matches_hf(big_vocab):
    symbol, codes = big_vocab
    _assert_same_as_hf(symbol, codes[:600])


@settings(max_examples=100, deadline=None)
@given(keys=st.lists(st.integers(0, 5000), max_size=300))
def test_build_table_keeps_last_rank_of_a_repeated_pair(keys):
    keys = np.array(keys, dtype=np.int64)
    ranks = np.arange(keys.size, dtype=np.int32)
    table_keys, table_ranks = _native.build_table(keys, ranks)
    last = {int(k): int(r) for k, r in zip(keys, ranks)}
    held = table_keys >= 0
    assert dict(zip(table_keys[held].tolist(), table_ranks[held].tolist())) == last


def test_dense_and_hash_tables_give_the_same_ids(trained_on_runs, monkeypatch):
    _, symbol = trained_on_runs
    dense = symbol._merger
    monkeypatch.setattr(bpe, "DENSE_PAIRS", 0)
    hashed = Merger(dense.left, dense.right, dense.new, int(dense.n))
    assert dense.table[0].size == 0 and hashed.table[0].size > 0
    codes = np.searchsorted(np.sort(RUN_VALUES), np.array([_runs_row([(v, 7), (48, 3)], 64) for v in RUN_VALUES]))
    a = _native.encode_symbol_rows(codes, symbol._symbol_ids, *dense.args)
    b = _native.encode_symbol_rows(codes, symbol._symbol_ids, *hashed.args)
    assert a[2] and b[2] and np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_table_that_is_not_rank_monotone_falls_back():
    """(ab, c) ranked before (a, b), the merge that makes ab: the kernels say so, and encode_flat uses HF."""
    from tokenizers import Tokenizer, models

    vocab = {"a": 0, "b": 1, "c": 2, "abc": 3, "ab": 4}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[("ab", "c"), ("a", "b")]))
    merger = Merger(np.array([4, 0]), np.array([2, 1]), np.array([3, 4]), 5)
    symbols = np.array([0, 1, 2], dtype=np.int32)
    codes = np.array([[0, 1, 2, 0, 1]])
    assert _native.encode_symbol_rows(codes, symbols, *merger.args)[2] is False
    symbol = SymbolBPE.__new__(SymbolBPE)
    symbol.tokenizer, symbol.alphabet_size, symbol._symbol_ids, symbol._merger = tok, 3, symbols, merger
    symbol._row_str = lambda row: "".join("abc"[v] for v in row)
    flat, lengths = symbol.encode_flat(codes)
    assert flat.tolist() == tok.encode("abcab").ids and lengths.tolist() == [flat.size]


# -- quantize ---------------------------------------------------------------------------------

@st.composite
def coefficients(draw):
    """(coef (N, H, D), scale, offset, high): halves that round to even, negatives, clipping on both sides."""
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    n, h, d = draw(st.integers(0, 6)), draw(st.integers(1, 5)), draw(st.integers(1, 4))
    scale = draw(st.sampled_from([1.0, 0.5, 2.0, 10.0, 7.3, 255.0]))
    halves = st.integers(-300, 300).map(lambda i: (i + 0.5) / scale)  # exact .5 after the product for 1, 0.5, 2
    values = st.floats(-40.0, 40.0, width=32 if dtype is np.float32 else 64)
    coef = np.array(draw(st.lists(st.one_of(halves, values), min_size=n * h * d, max_size=n * h * d)), dtype=dtype)
    offset = draw(st.integers(-60, 10))
    high = draw(st.one_of(st.just(-1), st.integers(0, 120)))
    return coef.reshape(n, h, d), scale, offset, high


@settings(max_examples=100, deadline=None)
@given(case=coefficients())
def test_quantize_matches_the_reference(case):
    coef, scale, offset, high = case
    s = coef.dtype.type(scale)
    got = _native.quantize(coef, s, offset, high)
    want = _reference.quantize(coef, s, offset, high)
    n, h, d = coef.shape
    assert got[0].dtype == want[0].dtype == np.int32 and got[0].shape == want[0].shape == (n, h * d)
    assert np.array_equal(got[0], want[0]) and got[1:] == want[1:]


@st.composite
def chunks(draw):
    """(x (N, H, D), scale, offset, high): smooth and rough chunks in [-1, 1], float32 or float64."""
    n, h, d = draw(st.integers(0, 40)), draw(st.integers(1, 33)), draw(st.integers(1, 9))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    x = np.clip(rng.normal(0, draw(st.sampled_from([0.05, 0.3, 1.0])), (n, h, d)).cumsum(axis=1), -1, 1)
    scale = draw(st.sampled_from([1.0, 10.0, 7.3, 100.0]))
    r = int(np.ceil(np.sqrt(h) * scale))
    high = draw(st.sampled_from([2 * r, r // 2]))  # the whole alphabet, or one that clips
    return x.astype(draw(st.sampled_from([np.float32, np.float64]))), scale, -r, high


@settings(max_examples=80, deadline=None)
@given(case=chunks())
def test_dct_sums_are_the_same_bits_on_both_backends(case):
    """advtok's own FAST transform: C and the reference give the same bits."""
    x, scale, offset, high = case
    c = stages.dct_matrix(x.shape[1])
    got = _native.dct(x, c)
    assert got.dtype == np.float64 and np.array_equal(got, _reference.dct(x, c))
    # The fused pass gives what quantizing the sums gives, clip counts and all, on both backends.
    fused = _native.dct_quantize(x, c, scale, offset, high)
    apart = _reference.dct_quantize(x, c, scale, offset, high)
    assert np.array_equal(fused[0], apart[0]) and fused[1:] == apart[1:]


def test_quantize_rounds_half_to_even_in_the_coefficients_type():
    halves = np.array([[[-2.5, -1.5, -0.5, 0.5, 1.5, 2.5]]])
    assert _native.quantize(halves, 1.0, -10, -1)[0].tolist() == [[8, 8, 10, 10, 12, 12]]
    # 0.1f * 25 is 2.5 in float32 (rounds to 2) but 2.5000000372... in float64 (rounds to 3).
    coef = np.full((1, 1, 1), 0.1, dtype=np.float32)
    assert _native.quantize(coef, np.float32(25.0), 0, -1)[0].item() == np.rint(coef * np.float32(25.0)).item() == 2
    assert _native.quantize(coef.astype(np.float64), 25.0, 0, -1)[0].item() == 3


# -- decode, text ids, layout ----------------------------------------------------------------------

@st.composite
def ragged_ids(draw):
    """(flat, lengths, k, token tables): ids in and out of range, tokens of 0..3 values, some not whole."""
    n_vocab = draw(st.integers(1, 12))
    length = np.array(draw(st.lists(st.integers(0, 3), min_size=n_vocab, max_size=n_vocab)), dtype=np.int64)
    whole = np.array(draw(st.lists(st.booleans(), min_size=n_vocab, max_size=n_vocab)), dtype=np.bool_)
    whole |= draw(st.booleans())  # often every token is whole, as in advtok's BPE
    vals = np.array(draw(st.lists(st.integers(0, 3000), min_size=int(length.sum()), max_size=int(length.sum()))),
                    dtype=np.int64)
    rows = draw(st.lists(st.lists(st.integers(-2, n_vocab + 1), max_size=8), max_size=8))
    flat, lengths = ragged.concat(rows)
    return flat, lengths, draw(st.integers(0, 6)), vals, np.cumsum(length) - length, length, whole


@settings(max_examples=200, deadline=None)
@given(case=ragged_ids(), offset=st.integers(-400, 0), scale=st.sampled_from([1.0, 10.0, 7.3]))
def test_tokens_to_values_match_the_reference(case, offset, scale):
    flat, lengths, k, vals, off, length, whole = case
    table = (vals + offset) / scale  # dequantized, as advtok.bpe passes it
    got, state = _native.tokens_to_values(flat, lengths, k, table, off, length, whole)
    want, want_state = _reference.tokens_to_values(flat, lengths, k, table, off, length, whole)
    assert state.tolist() == want_state.tolist() and np.array_equal(got, want)


@settings(max_examples=100, deadline=None)
@given(ids=st.lists(st.integers(0, 5), max_size=30))
def test_gather_bytes_matches_the_reference(ids):
    table = np.frombuffer(b"abcdefghij", dtype=np.uint8)
    offsets, lengths = np.array([0, 1, 3, 3, 6, 9]), np.array([1, 2, 0, 3, 3, 1])
    ids = np.array(ids, dtype=np.int64)
    assert _native.gather_bytes(ids, table, offsets, lengths) == _reference.gather_bytes(ids, table, offsets, lengths)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(st.lists(st.integers(-1, 12), max_size=6), max_size=6), sep=st.lists(st.integers(0, 9), max_size=2))
def test_text_ids_match_the_reference(rows, sep):
    t_len = np.array([1, 2, 0, 3, 1, 1, 2, 1, 1, 1, 2], dtype=np.int64)  # values 0..10
    t_flat = np.arange(100, 100 + t_len.sum())
    vals, counts = ragged.concat(rows)
    args = (vals, counts, t_flat, np.cumsum(t_len) - t_len, t_len, np.array(sep, dtype=np.int64))
    got, want = _native.text_ids(*args), _reference.text_ids(*args)
    assert got[2] == want[2] == bool(not vals.size or (vals.min() >= 0 and vals.max() <= 10))
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]) and got[0].dtype == want[0].dtype


@settings(max_examples=120, deadline=None)
@given(rows=st.lists(st.lists(st.one_of(st.integers(0, 10), st.sampled_from([-1, 0, 10, 11, 12])), max_size=12),
                     max_size=6), width=st.integers(1, 4), max_value=st.integers(0, 9999))
def test_parse_digits_match_the_reference(rows, width, max_value):
    """Digits (ids 0..9), separators (10), other ids (11) and ids outside the table (-1, 12): leading
    zeros, separators at either end or twice, numbers too long or above the largest value."""
    codes = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, -1], dtype=np.int8)
    flat, lengths = ragged.concat(rows)
    got, want = (m.parse_digits(flat, lengths, codes, width, max_value) for m in (_native, _reference))
    assert all(a.dtype == b.dtype and np.array_equal(a, b) for a, b in zip(got, want))


@settings(max_examples=100, deadline=None)
@given(act=st.lists(st.integers(0, 5), min_size=0, max_size=5), head=st.integers(1, 3), suf=st.integers(0, 2),
       left=st.booleans(), lo_in=st.integers(1, 3), hi_extra=st.integers(0, 2), extra=st.integers(0, 3))
def test_layout_rows_match_the_reference(act, head, suf, left, lo_in, hi_extra, extra):
    act_len = np.array(act, dtype=np.int64)
    lo_in, hi_extra = min(lo_in, head), min(hi_extra, suf)
    flat = np.arange(1000, 1000 + act_len.sum())
    width = head + int(act_len.max(initial=0)) + suf + extra
    args = (np.arange(1, head + 1), flat, act_len, np.arange(50, 50 + suf), -7, left, lo_in, hi_extra, width)
    for a, b in zip(_native.layout_rows(*args), _reference.layout_rows(*args)):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


# -- the byte-level encoder ----------------------------------------------------------------------

@settings(max_examples=30, deadline=None)
@given(rows=st.lists(st.lists(st.integers(0, 200), min_size=40, max_size=40), min_size=1, max_size=20))
def test_byte_level_encoder_matches_the_reference_split_and_hf(trained, rows):
    """The C split and merge against the reference's array split with HF merging each word."""
    byte_level, _ = trained
    codes = np.array(rows, dtype=np.int64)
    assert byte_level._merger is not None
    got = byte_level._encode_fused(codes, int(codes.max()))
    reference = bpe.ByteLevelBPE(byte_level.tokenizer)
    reference._merger = None
    want = reference.encode_flat(codes)
    assert got is not None and all(np.array_equal(a, b) for a, b in zip(got, want))


def test_byte_level_words_met_again_match_the_reference(trained):
    """The C encoder merges each distinct word once per call and copies it where it comes again: many
    rows over several blocks (4096 bytes), drawn from a few rows and mutated, so that most words repeat,
    some first met in an earlier block, some with bytes the vocabulary lacks (incomplete rows)."""
    byte_level, _ = trained
    rng = np.random.default_rng(5)
    pool = rng.integers(0, 100, size=(12, 40))
    codes = pool[rng.integers(0, len(pool), size=3000)]
    mutate = rng.random(codes.shape) < 0.005
    codes[mutate] = rng.integers(0, 250, size=int(mutate.sum()))
    got = byte_level._encode_fused(codes, int(codes.max()))
    want = _reference_encode(byte_level, codes)
    assert got is not None and all(np.array_equal(a, b) for a, b in zip(got, want))
    assert not want[2].all() and want[2].any()  # both kinds of rows are there


def _reference_encode(byte_level, codes):
    reference = bpe.ByteLevelBPE(byte_level.tokenizer)
    reference._merger = None
    return reference.encode_flat(codes)


def test_blocks_of_long_run_words_match_the_reference(trained_on_runs):
    """Words of long runs, nearly all distinct: few run nodes hold many bytes. A block is bounded by the
    bytes it merges (what sizes the merge's buffers), not by its nodes; the sanitizer run checks the
    bounds."""
    byte_level, _ = trained_on_runs
    rng = np.random.default_rng(7)
    rows = []
    for _ in range(1500):
        row = []
        while len(row) < 1000:  # a word of digit runs, then a word of letter runs
            row += [48] * int(rng.integers(20, 60)) + [49] * int(rng.integers(20, 60)) + [55] * int(rng.integers(1, 9))
            row += [97] * int(rng.integers(20, 60)) + [115] * int(rng.integers(20, 60))
        rows.append(row[:1000])
    codes = np.array(rows, dtype=np.int64)
    got = byte_level._encode_fused(codes, int(codes.max()))
    assert got is not None and all(np.array_equal(x, y) for x, y in zip(got, _reference_encode(byte_level, codes)))


def test_word_caches_kept_between_calls_give_the_reference_ids(trained):
    """A tokenizer's word caches outlive a call: later calls (other data, the same words, a cache that
    grew past its limit and started over, threads encoding at once, a pickled copy) still give the
    reference's ids."""
    import pickle
    import threading

    byte_level = bpe.ByteLevelBPE(trained[0].tokenizer)
    rng = np.random.default_rng(6)
    a = rng.integers(0, 100, size=(300, 40))
    b = np.concatenate([a[:100, ::-1], rng.integers(0, 120, size=(200, 40))])
    for codes in (a, b, a):
        got = byte_level._encode_fused(codes, int(codes.max()))
        assert got is not None and all(np.array_equal(x, y) for x, y in zip(got, _reference_encode(byte_level, codes)))
    assert len(byte_level._caches) >= 1
    # More distinct words than a cache keeps (WORDS_KEPT, 65536): those past it are merged where they stand.
    many = rng.integers(0, 100, size=(40000, 40))
    assert byte_level._encode_fused(many, int(many.max())) is not None
    got = byte_level._encode_fused(a, int(a.max()))
    assert all(np.array_equal(x, y) for x, y in zip(got, _reference_encode(byte_level, a)))
    # Threads at once: each part takes a cache no other thread holds.
    want = _reference_encode(byte_level, b)
    results = [None] * 4

    def run(i):
        results[i] = byte_level._encode_fused(b, int(b.max()))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(r is not None and all(np.array_equal(x, y) for x, y in zip(r, want)) for r in results)
    copy = pickle.loads(pickle.dumps(byte_level))
    assert copy._caches == [] and all(np.array_equal(x, y) for x, y in zip(copy._encode_fused(b, int(b.max())), want))


# -- a fresh process ----------------------------------------------------------------------------

FRESH = textwrap.dedent("""
    import json, sys, numpy as np, advtok
    from advtok import backend
    chunks = np.load(sys.argv[1])
    out = {"native": backend.NATIVE, "numba": "numba" in sys.modules, "runs": []}
    for folder in sys.argv[2:]:
        tok = advtok.load(folder)
        flat, lengths = tok.encode_flat(chunks)
        out["runs"].append([flat.tolist(), lengths.tolist(), tok.decode(tok.encode(chunks)).tolist()])
    print(json.dumps(out))
""")


def test_fresh_process_gives_the_same_bits_on_both_backends(tmp_path):
    """A new interpreter with the C library and one with ADVTOK_NATIVE=0: the same ids and decodes (advtok's
    own FAST and the compat BPE), and no numba."""
    rng = np.random.default_rng(4)
    chunks = rng.normal(size=(400, 10, 3)).cumsum(axis=1)
    folders = [str(advtok.fit(chunks, scheme="fast", scale=10.0, vocab_size=300, compat=compat,
                              normalization="quantile").save(tmp_path / f"tok-{compat}")) for compat in (None, "pi-fast")]
    np.save(tmp_path / "chunks.npy", chunks[:50])
    runs = {}
    for native in ("1", "0"):
        proc = subprocess.run([sys.executable, "-c", FRESH, str(tmp_path / "chunks.npy"), *folders],
                              env=dict(os.environ, ADVTOK_NATIVE=native), capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[native] = json.loads(proc.stdout.splitlines()[-1])
    assert runs["1"]["native"] and not runs["0"]["native"] and not runs["1"]["numba"] and not runs["0"]["numba"]
    assert runs["1"]["runs"] == runs["0"]["runs"] and len(runs["1"]["runs"]) == 2


# -- real data ------------------------------------------------------------------------------------

def _full_chunks(root, horizon: int) -> np.ndarray:
    from _lerobot_common import action_key
    from advtok.lerobot import full_window_starts, open_dataset, read_actions

    src = open_dataset(root, action_key=action_key(root))
    starts = [full_window_starts([(e.start, e.stop) for e in f.episodes], horizon) for f in src.files]
    return np.concatenate([read_actions(src, f)[s[:, None] + np.arange(horizon)] for f, s in zip(src.files, starts)])


def _damaged(flat, lengths, vocab: int):
    """Every third row with one id replaced (sometimes beyond the vocabulary), every third one id short."""
    rng = np.random.default_rng(0)
    rows = [r.astype(np.int64) for r in ragged.split(flat, lengths)]
    for i in range(0, len(rows), 3):
        if rows[i].size:
            rows[i][rng.integers(rows[i].size)] = rng.integers(vocab + 3)
    for i in range(1, len(rows), 3):
        rows[i] = rows[i][:-1]
    return ragged.concat(rows)


@needs_shared
@pytest.mark.parametrize("root", shared_datasets(), ids=lambda p: p.name)
def test_real_dataset_same_bits_on_both_backends(root, qwen, monkeypatch):
    """A few hundred real chunks through advtok's FAST, the compat BPE, VLA-0 and textual FAST, fitted on
    them: the same ids, clip counts and decodes (of their own ids and of damaged ones) through C as
    through the reference, and the same verify batch. Some chunks are scaled beyond the fitted range, so
    escapes and clipping happen too (the compat code refuses codes beyond its alphabet: it sees the
    chunks it was fitted on)."""
    pytest.importorskip("pyarrow", reason="the lerobot extra is not installed")
    raw = _full_chunks(root, 10).astype(np.float64)
    raw = raw[:: max(1, len(raw) // 300)][:300]
    far = raw * np.where(np.arange(len(raw)) % 40 == 0, 25.0, 1.0)[:, None, None]
    for scheme, compat in (("fast", None), ("fast", "pi-fast"), ("vla0", None), ("textual-fast", None)):
        kw = {"vlm_tokenizer": qwen} if scheme in ("vla0", "textual-fast") else {"vocab_size": 512}
        # minmax for the compat code: its alphabet must hold every code of the fitting data
        tok = advtok.fit(raw, scheme=scheme, compat=compat, normalization="minmax" if compat else "quantile", **kw)
        x = raw if compat else far

        def run():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                flat, lengths = tok.encode_flat(x)
                clips = tok.clip_counts(x)
                bad = tok.decode(*_damaged(flat, lengths, tok.vocab_size), on_error="mask")
                out = [flat, lengths, clips["normalization"], clips["code_range"], tok.decode(flat, lengths), *bad]
                if scheme == "fast" and not compat:
                    batch = build_batch(tok, [1, 2, 3], raw[:8], pad_id=0)
                    out += [batch.input_ids, batch.attention_mask, batch.loss_mask, batch.position_ids]
                return out

        got = run()
        with monkeypatch.context() as m:
            use_reference(m, tok)
            want = run()
        assert len(got) == len(want) and got[5].shape == x.shape
        for i, (a, b) in enumerate(zip(got, want)):
            assert np.array_equal(a, b, equal_nan=True), (scheme, compat, i)
