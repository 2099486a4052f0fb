"""``encode(..., on_error="mask")``: a batch with a bad chunk comes back whole, that row masked."""

from __future__ import annotations

import numpy as np
import pytest

import advtok
from advtok.errors import AdvtokError, NonFiniteError

H, D = 8, 3
pytestmark = pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")


def _chunks(seed, n, amp=1.0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, H)[None, :, None]
    x = np.sin(2 * np.pi * rng.uniform(0.2, 2, (n, 1, D)) * t + rng.uniform(0, 6.3, (n, 1, D)))
    return x * rng.uniform(0.1, 1.0, (n, 1, D)) * amp


@pytest.fixture(scope="module")
def toks(qwen):
    x = _chunks(0, 400)
    return {
        "bins": advtok.fit(x, scheme="bins"),
        "fast": advtok.fit(x, scheme="fast", vocab_size=300),
        "vla0": advtok.fit(x, scheme="vla0", vlm_tokenizer=qwen),
        "textual-fast": advtok.fit(x, scheme="textual-fast", vocab_size=300, vlm_tokenizer=qwen),
        "pi-fast": advtok.fit(x, scheme="fast", compat="pi-fast", vocab_size=300),
    }


def _check_masked(tok, x, bad):
    """Masked encode of x equals the plain encode of its good rows; bad rows are empty and masked."""
    good = np.setdiff1d(np.arange(len(x)), bad)
    ids, valid = tok.encode(x, on_error="mask")
    assert valid.dtype == bool and valid.tolist() == [i not in bad for i in range(len(x))]
    expect = tok.encode(x[good])
    assert [ids[i].tolist() for i in good] == [e.tolist() for e in expect]
    assert all(ids[i].size == 0 for i in bad)
    flat, lengths, v2 = tok.encode_flat(x, on_error="mask")
    assert np.array_equal(v2, valid) and lengths[bad].sum() == 0
    assert flat.tolist() == np.concatenate(expect).tolist()
    padded, plen, v3 = tok.encode_padded(x, on_error="mask", length=200)
    assert np.array_equal(v3, valid) and (padded[bad] == tok.pad_id).all()
    assert np.array_equal(plen, lengths)
    decoded, dvalid = tok.decode(padded[good], lengths=plen[good], on_error="mask")
    assert dvalid.all()


@pytest.mark.parametrize("scheme", ["bins", "fast", "vla0", "textual-fast", "pi-fast"])
def test_non_finite_chunks_are_masked_not_fatal(toks, scheme):
    tok = toks[scheme]
    x = _chunks(1, 12)
    x[3, 2, 1] = np.nan
    x[7, 0, 0] = np.inf
    with pytest.raises(NonFiniteError, match="chunk 3"):
        tok.encode(x)
    _check_masked(tok, x, [3, 7])


def test_codes_the_reference_vocab_lacks_are_masked(toks):
    """compat pi-fast refuses chunks whose codes its vocabulary never saw; mask mode keeps the rest."""
    tok = toks["pi-fast"]
    x = _chunks(2, 40)
    x[[5, 6, 31]] *= 6.0  # far outside the fitted range: codes without symbols, or surrogates
    with pytest.raises(AdvtokError, match="chunk 5"):
        tok.encode(x)
    _check_masked(tok, x, [5, 6, 31])


def test_all_bad_and_empty_batches(toks):
    tok = toks["fast"]
    ids, valid = tok.encode(np.full((3, H, D), np.nan), on_error="mask")
    assert [i.size for i in ids] == [0, 0, 0] and not valid.any()
    flat, lengths, valid = tok.encode_flat(np.zeros((0, H, D)), on_error="mask")
    assert flat.size == 0 and lengths.size == 0 and valid.size == 0


def test_on_error_is_checked_and_shapes_still_raise(toks):
    tok = toks["bins"]
    with pytest.raises(AdvtokError, match="on_error must be"):
        tok.encode(_chunks(3, 2), on_error="skip")
    with pytest.raises(advtok.errors.ShapeError):  # a batch-level mistake is not a per-chunk one
        tok.encode(np.zeros((2, H, D + 1)), on_error="mask")
