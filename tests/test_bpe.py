"""The byte-level BPE re-implementation against HF tokenizers itself, on adversarial code sequences."""

from __future__ import annotations


import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from tokenizers import pre_tokenizers

from advtok import ragged
from advtok.bpe import ByteLevelBPE, SymbolBPE, gpt2_word_starts

# Characters where the GPT-2 split has special cases: contractions, spaces, other whitespace,
# letters, digits, punctuation, and multi-byte code points.
TRICKY = [ord(c) for c in "'stmdrevl ASZ09\t\n\r\x0b\x0c!(.-_"] + [0x85, 0xA0, 0x100, 0x3A9, 0x7FF, 0x800, 0x2028]
CODES = st.lists(st.lists(st.one_of(st.sampled_from(TRICKY), st.integers(0, 0x900)), min_size=1, max_size=24),
                 min_size=1, max_size=6)


def _hf_word_starts(row: list[int]) -> list[int]:
    pt = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
    return [start for _, (start, _) in pt.pre_tokenize_str("".join(map(chr, row)))]


@settings(max_examples=400, deadline=None)
@given(rows=CODES)
def test_word_split_matches_hf_pre_tokenizer(rows):
    width = max(len(r) for r in rows)
    for row in rows:
        codes = np.array([row], dtype=np.int64)
        got = np.flatnonzero(gpt2_word_starts(codes)[0]).tolist()
        assert got == _hf_word_starts(row), row
    assert width >= 1


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    codes = np.clip(np.rint(np.cumsum(rng.normal(0, 3, size=(600, 40)), axis=1)) + 60, 0, 200).astype(np.int64)
    return ByteLevelBPE.train(codes, vocab_size=700, alphabet_size=201), SymbolBPE.train(codes, 500, 201)


@pytest.fixture(scope="module", params=["backend", "reference"])
def variants(request, trained):
    """The merge of the process's backend (C when built), and the reference path (distinct words through HF)."""
    byte_level, symbol = trained
    if request.param == "reference":
        byte_level = ByteLevelBPE(byte_level.tokenizer)
        byte_level._merger = None
    return byte_level, symbol


@settings(max_examples=40, deadline=None)
@given(rows=st.lists(st.lists(st.integers(0, 200), min_size=40, max_size=40), min_size=1, max_size=70))
def test_encode_matches_hf_encode(variants, rows):
    """Both BPEs give exactly the ids HF tokenizers gives on each row's string, for any batch size."""
    byte_level, symbol = variants
    codes = np.array(rows, dtype=np.int64)
    expect = [byte_level.tokenizer.encode("".join(map(chr, row))).ids for row in codes]
    # A row is complete when HF's ids decode back to it (each distinct row decoded once, on its own).
    lossless = np.array([bool(valid[0] and (back[0] == row).all()) for row, (back, valid, _) in
                         zip(codes, (byte_level.decode(np.asarray(w, np.int64), np.array([len(w)]), 40) for w in expect))])
    reps = 1 + (40000 // codes.size)  # also cross the size above which repeated words are searched for
    for batch in (codes, np.tile(codes, (reps, 1))):
        flat, lengths, complete = byte_level.encode_flat(batch)
        assert np.array_equal(complete, np.tile(lossless, len(batch) // len(codes)))
        for i, ids in enumerate(ragged.split(flat, lengths)):
            if complete[i]:  # an incomplete row is refused by every caller (the reference's ids there are lossy)
                assert ids.tolist() == expect[i % len(codes)]
    for row, ids in zip(codes, symbol.encode(codes)):
        assert ids.tolist() == symbol.tokenizer.encode(SymbolBPE._row_str(row)).ids


# Runs of one value and repeated patterns: the C merge keeps runs as (symbol, count) nodes,
# so self pairs (x, x), odd run lengths and runs that meet after a merge are where it could go wrong.
RUN_VALUES = [48, 49, 55, 97, 39, 115, 32, 10, 33, 0x100, 0x3A9, 0x800, 7, 150]


def _runs_row(segments, width):
    row = [v for v, count in segments for _ in range(count)]
    return (row * (width // max(len(row), 1) + 1))[:width]


@pytest.fixture(scope="module")
def trained_on_runs():
    rng = np.random.default_rng(1)
    rows = []
    for _ in range(400):
        segs = [(int(rng.choice(RUN_VALUES[:6])), int(rng.integers(1, 40))) for _ in range(6)]
        rows.append(_runs_row(segs, 64))
        pattern = [int(v) for v in rng.choice(RUN_VALUES, size=int(rng.integers(1, 4)))]
        rows.append(_runs_row([(v, 1) for v in pattern], 64))
    codes = np.array(rows, dtype=np.int64)
    symbols = np.searchsorted(np.sort(RUN_VALUES), codes)  # advtok's BPE sees small code values
    return ByteLevelBPE.train(codes, vocab_size=900, alphabet_size=256), SymbolBPE.train(symbols, 300, len(RUN_VALUES))


SEGMENTS = st.lists(st.tuples(st.sampled_from(RUN_VALUES), st.integers(1, 70)), min_size=1, max_size=8)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(SEGMENTS, min_size=1, max_size=12))
def test_encode_matches_hf_on_runs(trained_on_runs, rows):
    byte_level, symbol = trained_on_runs
    codes = np.array([_runs_row(segs, 64) for segs in rows], dtype=np.int64)
    flat, lengths, complete = byte_level.encode_flat(codes)
    assert complete.all()
    for row, ids in zip(codes, ragged.split(flat, lengths)):
        assert ids.tolist() == byte_level.tokenizer.encode("".join(map(chr, row))).ids, row.tolist()
    symbols = np.searchsorted(np.sort(RUN_VALUES), codes)
    for row, ids in zip(symbols, symbol.encode(symbols)):
        assert ids.tolist() == symbol.tokenizer.encode(SymbolBPE._row_str(row)).ids, row.tolist()


def test_many_rows_of_one_run(trained_on_runs):
    """Thousands of rows that are one long run each: a block must be sized by symbols, not by run nodes."""
    byte_level, symbol = trained_on_runs
    for value, width in ((55, 127), (55, 63), (0x100, 64)):  # odd lengths leave a copy at every level
        codes = np.full((4000, width), value, dtype=np.int64)
        flat, lengths, complete = byte_level.encode_flat(codes)
        want = byte_level.tokenizer.encode(chr(value) * width).ids
        assert complete.all() and (lengths == len(want)).all()
        assert np.array_equal(flat.reshape(4000, -1), np.tile(want, (4000, 1)))
    symbols = np.full((4000, 127), 2, dtype=np.int64)
    want = symbol.tokenizer.encode(SymbolBPE._row_str(symbols[0])).ids
    assert all(ids.tolist() == want for ids in symbol.encode(symbols))


def test_a_row_of_partial_utf8_tokens_is_its_own_bytes_only():
    """Rows whose tokens hold pieces of characters: a row never borrows the next row's bytes, and a bad id is named."""
    rng = np.random.default_rng(0)
    codes = np.clip(np.rint(np.cumsum(rng.normal(0, 3, size=(600, 40)), axis=1)) + 150, 0, 300).astype(np.int64)
    bpe = ByteLevelBPE.train(codes, 900, 301)
    lead, cont = bpe._token_bytes.index(b"\xc2"), bpe._token_bytes.index(b"\xa1")  # U+00A1 split over two tokens
    ok = bpe._token_bytes.index(b"A")
    # Row 0 ends in a lead byte whose continuation opens row 1; row 2 holds an id out of range.
    _, valid, reasons = bpe.decode(np.array([lead, cont, ok, -5, ok]), np.array([1, 2, 2]), 1)
    assert not valid.any(), reasons
    assert "not valid UTF-8" in reasons[0] and "not valid UTF-8" in reasons[1], reasons
    assert reasons[2].startswith("id -5 "), reasons
    # The same two tokens inside one row spell the character whole.
    values, valid, _ = bpe.decode(np.array([lead, cont]), np.array([2]), 1)
    assert valid.all() and values.ravel().tolist() == [0xA1]
