"""Compatibility with the reference FAST processor, on golden vectors made from real data."""

from __future__ import annotations

import json

import numpy as np
import pytest

import advtok
from conftest import golden_cases

CASES = golden_cases()
pytestmark = pytest.mark.skipif(not CASES, reason="../shared/golden/fast is absent")
ids = [c.name for c in CASES]


def _read(case):
    chunks = np.load(case / "chunks.npy")
    tokens = json.loads((case / "tokens.json").read_text())
    return chunks, tokens


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_loaded_reference_encodes_golden_ids_exactly(case):
    chunks, tokens = _read(case)
    tok = advtok.load(case / "tokenizer")
    assert [t.tolist() for t in tok.encode(chunks)] == tokens


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_decode_matches_reference_decode(case):
    _, tokens = _read(case)
    tok = advtok.load(case / "tokenizer")
    np.testing.assert_allclose(tok.decode(tokens), np.load(case / "decoded.npy"), rtol=0, atol=1e-9)


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_every_sequence_the_reference_failed_on_is_caught(case):
    tok = advtok.load(case / "tokenizer")
    entries = json.loads((case / "corrupt.json").read_text())
    failed = [e for e in entries if e["reference_failed"]]
    assert failed, "the golden case should hold failing entries"
    _, valid = tok.decode([e["ids"] for e in failed], on_error="mask")
    assert not valid.any()
    for e in failed[:5]:
        with pytest.raises(advtok.DecodeError) as info:
            tok.decode([e["ids"]])
        assert info.value.index == 0 and info.value.reason


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_compat_fit_reproduces_reference_trainer(case):
    chunks, tokens = _read(case)
    spec = json.loads((case / "case.json").read_text())
    tok = advtok.fit(chunks, scheme="fast", compat="pi-fast", scale=spec["scale"], vocab_size=spec["vocab_size"])
    assert tok.params["min_token"] == spec["min_token"]
    assert [t.tolist() for t in tok.encode(chunks)] == tokens


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_own_bpe_needs_no_more_tokens_than_compat(case):
    chunks, tokens = _read(case)
    spec = json.loads((case / "case.json").read_text())
    own = advtok.fit(chunks, scheme="fast", normalization=None, scale=spec["scale"], vocab_size=spec["vocab_size"])
    own_len = np.mean([len(t) for t in own.encode(chunks)])
    assert own_len <= np.mean([len(t) for t in tokens])


def test_transformers5_layout_and_missing_dims(tmp_path):
    """The bpe_tokenizer/ layout loads; a folder with null H/D asks for them at decode."""
    case = CASES[0]
    chunks, tokens = _read(case)
    cfg = json.loads((case / "tokenizer" / "processor_config.json").read_text())
    (tmp_path / "bpe_tokenizer").mkdir()
    (tmp_path / "bpe_tokenizer" / "tokenizer.json").write_bytes((case / "tokenizer" / "tokenizer.json").read_bytes())
    h, d = cfg.pop("time_horizon"), cfg.pop("action_dim")
    (tmp_path / "processor_config.json").write_text(json.dumps(cfg))
    tok = advtok.load(tmp_path)
    assert tok.horizon is None and tok.action_dim is None
    assert [t.tolist() for t in tok.encode(chunks[:50])] == tokens[:50]
    with pytest.raises(advtok.AdvtokError, match="horizon=H, action_dim=D"):
        tok.decode(tokens[:3])
    np.testing.assert_allclose(tok.decode(tokens[:3], horizon=h, action_dim=d),
                               np.load(case / "decoded.npy")[:3], atol=1e-9)


def test_no_state_carries_between_calls():
    """The reference caches H and D from the last call; here decode depends only on the config."""
    case = CASES[0]
    chunks, tokens = _read(case)
    tok = advtok.load(case / "tokenizer")
    before = tok.decode(tokens[:4])
    tok.encode(np.zeros((2, 5, chunks.shape[2] + 1), dtype=np.float32)) if tok.action_dim is None else None
    with pytest.raises(advtok.AdvtokError):
        tok.encode(np.zeros((2, chunks.shape[1] + 3, chunks.shape[2]), dtype=np.float32))
    np.testing.assert_array_equal(tok.decode(tokens[:4]), before)


def test_surrogate_values_get_a_clear_error():
    """Unnormalized input maps onto UTF-16 surrogates, which crash the reference."""
    case = CASES[0]
    chunks, _ = _read(case)
    tok = advtok.load(case / "tokenizer")
    scale = tok.params["scale"]
    h = chunks.shape[1]
    # a DC coefficient of 0xD900 + min_token lands in the surrogate block
    target = (0xD900 + tok.params["min_token"]) / scale
    x = np.zeros((1,) + chunks.shape[1:], dtype=np.float64)
    x[0, :, 0] = target / np.sqrt(h)
    with pytest.raises(advtok.AdvtokError, match="surrogate"):
        tok.encode(x)


@pytest.mark.parametrize("case", CASES, ids=ids)
def test_small_batches_take_the_same_ids(case):
    """Small calls skip the search for repeated words; the ids must not change."""
    chunks, tokens = _read(case)
    tok = advtok.load(case / "tokenizer")
    for start in (0, 7, len(chunks) - 3):
        got = tok.encode(chunks[start:start + 3])
        assert [t.tolist() for t in got] == tokens[start:start + 3]
