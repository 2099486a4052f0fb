"""The C encode path (advtok/_native.c) against the numba kernels and HF tokenizers: the same bits, and no numba."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import types

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import advtok
from advtok import _native, bpe, codes as codes_mod, ragged, stages
from advtok.bpe import DENSE_PAIRS, Merger, SymbolBPE
from advtok.codes import FastCode
from conftest import needs_shared, shared_datasets
from test_bpe import RUN_VALUES, SEGMENTS, _runs_row, trained, trained_on_runs  # noqa: F401 (fixtures)

needs_native = pytest.mark.skipif(_native.lib is None, reason=f"the C library is not in use: {_native.why_not}")
pytestmark = needs_native


@pytest.fixture(scope="module")
def jit():
    return pytest.importorskip("advtok._merge_jit", reason="numba (the speed extra) is not installed")


@pytest.fixture(scope="module")
def kernels():
    return pytest.importorskip("advtok._kernels", reason="numba (the speed extra) is not installed")


def _both(jit, symbol: SymbolBPE, codes: np.ndarray):
    """(C result, numba result) of encode_symbol_rows on the same rows and tables."""
    args = (symbol._symbol_ids, *symbol._merger.args)
    return _native.encode_symbol_rows(codes, *args), jit.encode_symbol_rows(codes, *args)


def _assert_same_as_numba_and_hf(jit, symbol: SymbolBPE, codes: np.ndarray):
    (flat, lengths, ok), (j_flat, j_lengths, j_ok) = _both(jit, symbol, codes)
    assert ok and j_ok
    assert flat.dtype == j_flat.dtype == np.int32 and lengths.dtype == j_lengths.dtype == np.int64
    assert np.array_equal(flat, j_flat) and np.array_equal(lengths, j_lengths)
    for row, ids in zip(codes, ragged.split(flat, lengths)):
        assert ids.tolist() == symbol.tokenizer.encode(SymbolBPE._row_str(row)).ids, row.tolist()
    # And what SymbolBPE.encode_flat itself returns (C, threaded over rows for big batches).
    got_flat, got_lengths = symbol.encode_flat(codes)
    assert np.array_equal(got_flat, flat) and np.array_equal(got_lengths, lengths)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(SEGMENTS, min_size=1, max_size=12))
def test_runs_match_numba_and_hf(jit, trained_on_runs, rows):
    """Runs of one symbol, odd lengths, runs that meet after a merge: the run-node merge, in C."""
    _, symbol = trained_on_runs
    raw = np.array([_runs_row(segs, 64) for segs in rows], dtype=np.int64)
    _assert_same_as_numba_and_hf(jit, symbol, np.searchsorted(np.sort(RUN_VALUES), raw))


@settings(max_examples=40, deadline=None)
@given(rows=st.lists(st.lists(st.integers(0, 200), min_size=40, max_size=40), min_size=1, max_size=70))
def test_random_rows_match_numba_and_hf(jit, trained, rows):
    _, symbol = trained
    _assert_same_as_numba_and_hf(jit, symbol, np.array(rows, dtype=np.int64))


def test_blocks_and_threads_match_numba(jit, trained_on_runs):
    """Batches that span many blocks (and threads in encode_flat): rows cut where a block fills up."""
    _, symbol = trained_on_runs
    rng = np.random.default_rng(3)
    for width in (1, 63, 64, 4097):
        pool = np.array([_runs_row([(int(rng.choice(RUN_VALUES)), int(rng.integers(1, 70))) for _ in range(5)], width)
                         for _ in range(50)], dtype=np.int64)
        raw = pool[rng.integers(0, len(pool), size=max(300_000 // width, 3))]  # past PARALLEL_WORK: threads
        codes = np.searchsorted(np.sort(RUN_VALUES), raw).astype(np.int32)
        (flat, lengths, ok), (j_flat, j_lengths, _) = _both(jit, symbol, codes)
        assert ok and np.array_equal(flat, j_flat) and np.array_equal(lengths, j_lengths)
        got_flat, got_lengths = symbol.encode_flat(codes)
        assert np.array_equal(got_flat, flat) and np.array_equal(got_lengths, lengths)
    for shape in ((0, 40), (5, 0)):  # no rows, and rows with no symbols
        (flat, lengths, ok), (j_flat, j_lengths, _) = _both(jit, symbol, np.zeros(shape, dtype=np.int64))
        assert ok and flat.size == j_flat.size == 0 and np.array_equal(lengths, j_lengths)


@pytest.fixture(scope="module")
def big_vocab():
    """A vocabulary past DENSE_PAIRS: its merge table is the hash table."""
    rng = np.random.default_rng(2)
    codes = np.clip(np.rint(np.cumsum(rng.normal(0, 4, size=(3000, 60)), axis=1)) + 100, 0, 200).astype(np.int64)
    symbol = SymbolBPE.train(codes, 2600, 201)
    assert int(symbol._merger.n) ** 2 > DENSE_PAIRS and symbol._merger.table[0].size > 0
    return symbol, codes


def test_hash_table_matches_numba_and_hf(jit, big_vocab):
    symbol, codes = big_vocab
    _assert_same_as_numba_and_hf(jit, symbol, codes[:300])
    (flat, lengths, _), (j_flat, j_lengths, _) = _both(jit, symbol, codes)
    assert np.array_equal(flat, j_flat) and np.array_equal(lengths, j_lengths)


def test_hash_table_built_as_numba_builds_it(jit, big_vocab):
    symbol, _ = big_vocab
    m = symbol._merger
    keys = m.left.astype(np.int64) * m.n + m.right
    ranks = np.arange(keys.size, dtype=np.int32)
    got, want = _native.build_table(keys, ranks), jit.build_table(keys, ranks)
    assert all(np.array_equal(a, b) and a.dtype == b.dtype for a, b in zip(got, want))
    assert all(np.array_equal(a, b) for a, b in zip(got, m.table))


@settings(max_examples=100, deadline=None)
@given(keys=st.lists(st.integers(0, 5000), max_size=300))
def test_build_table_keeps_last_rank_of_a_repeated_pair(jit, keys):
    keys = np.array(keys, dtype=np.int64)
    ranks = np.arange(keys.size, dtype=np.int32)
    table_keys, table_ranks = _native.build_table(keys, ranks)
    want_keys, want_ranks = jit.build_table(keys, ranks)
    assert np.array_equal(table_keys, want_keys) and np.array_equal(table_ranks, want_ranks)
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


def test_table_that_is_not_rank_monotone_falls_back(jit):
    """(ab, c) ranked before (a, b), the merge that makes ab: the kernels say so, and encode_flat uses HF."""
    from tokenizers import Tokenizer, models

    vocab = {"a": 0, "b": 1, "c": 2, "abc": 3, "ab": 4}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[("ab", "c"), ("a", "b")]))
    merger = Merger(np.array([4, 0]), np.array([2, 1]), np.array([3, 4]), 5)
    symbols = np.array([0, 1, 2], dtype=np.int32)
    codes = np.array([[0, 1, 2, 0, 1]])
    for fn in (_native.encode_symbol_rows, jit.encode_symbol_rows):
        assert fn(codes, symbols, *merger.args)[2] is False
    symbol = SymbolBPE.__new__(SymbolBPE)
    symbol.tokenizer, symbol.alphabet_size, symbol._symbol_ids, symbol._merger = tok, 3, symbols, merger
    symbol._row_str = lambda row: "".join("abc"[v] for v in row)
    flat, lengths = symbol.encode_flat(codes)
    assert flat.tolist() == tok.encode("abcab").ids and lengths.tolist() == [flat.size]


# -- quantize ---------------------------------------------------------------------------------

class _NoDCT:
    """Stands in for the DCT so that FastCode._quantized sees the coefficients the test chose."""

    def forward(self, x):
        return x

    sums = forward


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


@settings(max_examples=300, deadline=None)
@given(case=coefficients())
def test_quantize_matches_numba_and_arrays(kernels, case):
    coef, scale, offset, high = case
    s = coef.dtype.type(scale)
    got = _native.quantize(coef, s, offset, high)
    want = kernels.quantize(coef, s, offset, high)
    n, h, d = coef.shape
    assert got[0].dtype == want[0].dtype == np.int32 and got[0].shape == want[0].shape == (n, h * d)
    assert np.array_equal(got[0], want[0]) and got[1:] == tuple(int(v) for v in want[1:])
    # FastCode._quantized on each path, the array fallback included.
    code = FastCode(bpe=None, scale=scale, min_token=offset, alphabet_size=high + 1, compat=high < 0)
    results = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(codes_mod, "DCT", _NoDCT)
        mp.setattr(codes_mod, "_native", types.SimpleNamespace(lib=None))  # not the fused DCT + quantize
        for kernel in (_native.quantize, kernels.quantize, None) if n else ():  # the array path cannot take N = 0
            mp.setattr(codes_mod, "_quantize_kernel", lambda dtype, k=kernel: k)
            results.append(code._quantized(coef))
    for v, clipped in results[1:]:
        assert np.array_equal(v, results[0][0]) and clipped == results[0][1]
    assert not results or results[0][1] == got[1] + got[2]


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


@settings(max_examples=150, deadline=None)
@given(case=chunks())
def test_dct_sums_are_the_same_bits_on_every_path(kernels, case):
    """advtok's own FAST transform: C, numba and array code give the same bits, and pocketfft's values."""
    x, scale, offset, high = case
    c = stages.dct_matrix(x.shape[1])
    got = _native.dct(x, c)
    numba_out = np.empty_like(got)
    kernels.dct_sums(np.ascontiguousarray(x, dtype=np.float64), c, numba_out)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(stages, "_native", types.SimpleNamespace(lib=None))
        mp.setattr(stages, "_kernels", None)
        arrays = stages.DCT().sums(x)
    assert got.dtype == np.float64 and np.array_equal(got, numba_out) and np.array_equal(got, arrays)
    assert np.allclose(got, stages.DCT().forward(x.astype(np.float64)), rtol=0, atol=1e-12)
    # The fused pass gives what quantizing the sums gives, clip counts and all.
    fused = _native.dct_quantize(x, c, scale, offset, high)
    apart = kernels.quantize(got, scale, offset, high)
    assert np.array_equal(fused[0], apart[0]) and fused[1:] == tuple(int(v) for v in apart[1:])


def test_quantize_rounds_half_to_even_in_the_coefficients_type():
    halves = np.array([[[-2.5, -1.5, -0.5, 0.5, 1.5, 2.5]]])
    assert _native.quantize(halves, 1.0, -10, -1)[0].tolist() == [[8, 8, 10, 10, 12, 12]]
    # 0.1f * 25 is 2.5 in float32 (rounds to 2) but 2.5000000372... in float64 (rounds to 3).
    coef = np.full((1, 1, 1), 0.1, dtype=np.float32)
    assert _native.quantize(coef, np.float32(25.0), 0, -1)[0].item() == np.rint(coef * np.float32(25.0)).item() == 2
    assert _native.quantize(coef.astype(np.float64), 25.0, 0, -1)[0].item() == 3


# -- a fresh process ----------------------------------------------------------------------------

FRESH = textwrap.dedent("""
    import json, sys, numpy as np, advtok
    tok = advtok.load(sys.argv[1])
    chunks = np.load(sys.argv[2])
    flat, lengths = tok.encode_flat(chunks)
    imported = "numba" in sys.modules  # before this script imports it below
    from numba.core.registry import CPUDispatcher
    mods = [sys.modules[m] for m in ("advtok._merge_jit", "advtok._kernels") if m in sys.modules]
    used = [name for mod in mods for name, f in vars(mod).items() if isinstance(f, CPUDispatcher) and f.overloads]
    print(json.dumps({"used": used, "numba": imported, "arraymath": "numba.np.arraymath" in sys.modules,
                      "ids": flat.tolist(), "lengths": lengths.tolist()}))
""")


def test_fresh_process_encodes_without_numba(tmp_path, kernels):
    """In a new interpreter, encoding with a FAST tokenizer never imports numba, let alone calls a kernel."""
    rng = np.random.default_rng(4)
    chunks = rng.normal(size=(400, 10, 3)).cumsum(axis=1)
    advtok.fit(chunks, scheme="fast", scale=10.0, vocab_size=300).save(tmp_path / "tok")
    np.save(tmp_path / "chunks.npy", chunks[:50])
    runs = {}
    for native in ("1", "0"):
        env = dict(os.environ, ADVTOK_NATIVE=native)
        proc = subprocess.run([sys.executable, "-c", FRESH, str(tmp_path / "tok"), str(tmp_path / "chunks.npy")],
                              env=env, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[native] = json.loads(proc.stdout.splitlines()[-1])
    assert runs["1"]["used"] == [] and not runs["1"]["numba"] and not runs["1"]["arraymath"]
    # The markers do see numba when it runs: with ADVTOK_NATIVE=0 the same encode goes through it.
    assert set(runs["0"]["used"]) >= {"quantize", "encode_symbol_rows"} and runs["0"]["numba"] and runs["0"]["arraymath"]
    assert runs["1"]["ids"] == runs["0"]["ids"] and runs["1"]["lengths"] == runs["0"]["lengths"]


# -- real data ------------------------------------------------------------------------------------

def _full_chunks(root, horizon: int) -> np.ndarray:
    from _lerobot_common import action_key
    from advtok.lerobot import full_window_starts, open_dataset, read_actions

    src = open_dataset(root, action_key=action_key(root))
    starts = [full_window_starts([(e.start, e.stop) for e in f.episodes], horizon) for f in src.files]
    return np.concatenate([read_actions(src, f)[s[:, None] + np.arange(horizon)] for f, s in zip(src.files, starts)])


@needs_shared
@pytest.mark.parametrize("root", shared_datasets(), ids=lambda p: p.name)
def test_real_dataset_gives_numba_ids(root, jit, kernels, monkeypatch):
    """Every full chunk of a real dataset: the same codes, ids and clip counts through C as through numba."""
    pytest.importorskip("pyarrow", reason="the lerobot extra is not installed")
    from _lerobot_common import HORIZON, fitted

    tok = advtok.load(fitted(root, "fast"))
    assert isinstance(tok.code.bpe, SymbolBPE)  # advtok's own BPE, the one with a C path
    z, _ = tok._normalized(_full_chunks(root, HORIZON))
    got = []
    paths = ((_native.quantize, _native.encode_symbol_rows), (kernels.quantize, jit.encode_symbol_rows))
    for quantize, encode in paths:
        monkeypatch.setattr(codes_mod, "_quantize_kernel", lambda dtype, q=quantize: q)
        monkeypatch.setattr(bpe, "_symbol_kernels", lambda e=encode: (e, None))
        got.append((*tok.code._quantized(z), *tok.code.encode_flat(z)))
    (v, clipped, flat, lengths, _), (j_v, j_clipped, j_flat, j_lengths, _) = got
    assert len(z) > 100 and np.array_equal(v, j_v) and clipped == j_clipped
    assert np.array_equal(flat, j_flat) and np.array_equal(lengths, j_lengths)
