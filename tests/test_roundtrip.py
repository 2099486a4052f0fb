"""Round-trip bounds of every code, as property tests on smooth and rough chunks."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import advtok

H, D = 8, 3
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _train(seed=0, n=400):
    rng = np.random.default_rng(seed)
    smooth = np.cumsum(rng.normal(0, 0.15, size=(n, H, D)), axis=1)
    rough = rng.uniform(-1, 1, size=(n, H, D))
    return np.clip(np.concatenate([smooth, rough]), -1, 1)


TRAIN = _train()


@pytest.fixture(scope="module")
def fast_tok():
    return advtok.fit(TRAIN, scheme="fast", normalization=None, scale=10.0, vocab_size=400)


@pytest.fixture(scope="module")
def compat_tok():
    return advtok.fit(TRAIN, scheme="fast", compat="pi-fast", scale=10.0, vocab_size=600)


@st.composite
def chunks(draw, n_max=6):
    """Chunks in [-1, 1]: smooth random walks or rough uniform noise."""
    n = draw(st.integers(1, n_max))
    seed = draw(st.integers(0, 2**32 - 1))
    kind = draw(st.sampled_from(["smooth", "rough", "edge"]))
    rng = np.random.default_rng(seed)
    if kind == "smooth":
        x = np.cumsum(rng.normal(0, draw(st.floats(0.01, 0.5)), size=(n, H, D)), axis=1)
    elif kind == "rough":
        x = rng.uniform(-1, 1, size=(n, H, D))
    else:  # values at and near the ends of the range
        x = rng.choice([-1.0, -0.999, 0.0, 0.999, 1.0], size=(n, H, D))
    return np.clip(x, -1, 1)


def _fast_bound(scale):
    return 0.5 * np.sqrt(H * D) / scale + 1e-9


@SETTINGS
@given(x=chunks())
def test_fast_l2_error_within_quantization_bound(fast_tok, x):
    err = np.sqrt(((fast_tok.decode(fast_tok.encode(x)) - x) ** 2).sum(axis=(1, 2)))
    assert (err <= _fast_bound(10.0)).all()


@SETTINGS
@given(x=chunks())
def test_compat_fast_within_bound_or_refuses(compat_tok, x):
    """The reference vocabulary may not cover unseen codes: then a clear error, never a silent loss."""
    clipped = compat_tok.clip_counts(x)["code_range"]
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ids = compat_tok.encode(x)
    except advtok.AdvtokError as exc:
        assert "cannot represent" in str(exc)
        return
    if clipped:  # the reference clips below min_token; advtok says so
        assert any(issubclass(w.category, advtok.errors.ClipWarning) for w in caught)
        return
    err = np.sqrt(((compat_tok.decode(ids) - x) ** 2).sum(axis=(1, 2)))
    assert (err <= _fast_bound(10.0)).all()


@pytest.mark.parametrize("n_bins", [7, 256, 512])
def test_bins_error_at_most_one_over_n(n_bins):
    tok = advtok.fit(TRAIN, scheme="bins", normalization=None, bins=n_bins)

    @SETTINGS
    @given(x=chunks())
    def check(x):
        ids = tok.encode(x)
        assert all(len(s) == H * D for s in ids)
        assert np.abs(tok.decode(ids) - x).max() <= 1.0 / n_bins + 1e-12

    check()


def test_vla0_error_at_most_one_over_b(qwen):
    tok = advtok.fit(TRAIN, scheme="vla0", normalization=None, vla0_max=1000, vlm_tokenizer=qwen)

    @SETTINGS
    @given(x=chunks())
    def check(x):
        ids = tok.encode(x)
        text = qwen.decode(ids[0])
        assert len(text.split(" ")) == H * D
        assert np.abs(tok.decode(ids) - x).max() <= 1.0 / 1000 + 1e-12

    check()


def test_textual_fast_decodes_exactly_like_fast(fast_tok, qwen):
    textual = fast_tok.as_scheme("textual-fast", vlm_tokenizer=qwen)

    @SETTINGS
    @given(x=chunks())
    def check(x):
        t_ids = textual.encode(x)
        f_ids = fast_tok.encode(x)
        for t, f in zip(t_ids, f_ids):
            assert qwen.decode(t) == " ".join(str(int(i)) for i in f)
        np.testing.assert_array_equal(textual.decode(t_ids), fast_tok.decode(f_ids))

    check()


def test_table_rendering_matches_the_vlm_tokenizer(qwen):
    """The per-integer id table must give exactly what the VLM tokenizer gives on the text."""
    from advtok.vlm import IntegerText

    text = IntegerText(qwen, " ", 2047)
    assert text._tbl is not None
    rng = np.random.default_rng(3)
    rows = [rng.integers(0, 2048, size=int(rng.integers(0, 60))) for _ in range(200)]
    got = text.encode(rows)
    for row, ids in zip(rows, got):
        assert ids.tolist() == qwen.encode(" ".join(map(str, row.tolist())))


def test_normalized_round_trip_with_fitted_stats():
    """With min/max stats fitted on the data, nothing clips and the bound holds in normalized space."""
    rng = np.random.default_rng(7)
    raw = np.cumsum(rng.normal(0, 1, size=(300, H, D)), axis=1) * np.array([1.0, 50.0, 0.01]) + np.array([0, 100, -3])
    tok = advtok.fit(raw, scheme="fast", normalization="minmax", scale=20.0, vocab_size=600)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no clipping may happen here
        rec = tok.decode(tok.encode(raw))
    err = np.sqrt(((tok.normalize(rec) - tok.normalize(raw)) ** 2).sum(axis=(1, 2)))
    assert (err <= 0.5 * np.sqrt(H * D) / 20.0 + 1e-9).all()


def test_constant_dims_round_trip_exactly():
    rng = np.random.default_rng(1)
    raw = rng.normal(size=(100, H, D))
    raw[..., 1] = 5.0
    for scheme in ("fast", "bins"):
        tok = advtok.fit(raw, scheme=scheme, normalization="minmax")
        rec = tok.decode(tok.encode(raw))
        assert np.all(rec[..., 1] == 5.0)
        assert np.isfinite(rec).all()


def test_save_load_gives_identical_tokens(tmp_path, qwen):
    rng = np.random.default_rng(2)
    raw = np.cumsum(rng.normal(size=(200, H, D)), axis=1)
    for scheme in ("fast", "bins", "vla0", "textual-fast"):
        for compat in ((None, "pi-fast") if scheme in ("fast", "textual-fast") else (None,)):
            tok = advtok.fit(raw, scheme=scheme, compat=compat, vlm_tokenizer=qwen if scheme in ("vla0", "textual-fast") else None,
                             **({"normalization": "quantile"} if compat else {}))
            path = tok.save(tmp_path / f"{scheme}-{compat}")
            back = advtok.load(path)
            assert back.scheme == scheme and back.horizon == H and back.action_dim == D
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", advtok.errors.ClipWarning)
                a, b = tok.encode(raw[:50]), back.encode(raw[:50])
            assert [s.tolist() for s in a] == [s.tolist() for s in b]
            np.testing.assert_array_equal(tok.decode(a), back.decode(b))


@pytest.mark.parametrize("scheme", ["bins", "fast", "vla0", "textual-fast"])
def test_decode_takes_what_every_encode_returns(scheme, fast_tok, qwen):
    """encode's list, encode_flat's (flat, lengths) and encode_padded's (ids, lengths) on either side all decode
    to the same actions; a mismatched pair is refused, never decoded as something else."""
    if scheme == "fast":
        tok = fast_tok
    elif scheme == "textual-fast":
        tok = fast_tok.as_scheme("textual-fast", vlm_tokenizer=qwen)
    else:
        tok = advtok.fit(TRAIN, scheme=scheme, normalization=None, vlm_tokenizer=qwen if scheme == "vla0" else None)

    @SETTINGS
    @given(x=chunks(), side=st.sampled_from(["left", "right"]), extra=st.integers(0, 3))
    def check(x, side, extra):
        expected = tok.decode(tok.encode(x))
        flat, lengths = tok.encode_flat(x)
        np.testing.assert_array_equal(tok.decode(flat, lengths=lengths), expected)
        np.testing.assert_array_equal(tok.decode(*tok.encode_flat(x)), expected)
        padded, plen = tok.encode_padded(x, length=int(lengths.max()) + extra, side=side)
        np.testing.assert_array_equal(tok.decode(padded, plen, side=side), expected)
        with pytest.raises(advtok.AdvtokError, match="sum\\(lengths\\)"):
            tok.decode(flat[:-1], lengths=lengths)
        with pytest.raises(advtok.AdvtokError, match="sum\\(lengths\\)"):
            tok.decode(np.concatenate([flat, flat[:1]]), lengths=lengths)
        with pytest.raises(advtok.AdvtokError, match="0 or more"):
            tok.decode(flat, lengths=np.r_[lengths[:-1], -1])
        with pytest.raises(advtok.AdvtokError, match="padded"):
            tok.decode(padded, lengths=plen[:-1] if len(plen) > 1 else np.r_[plen, plen])
        with pytest.raises(advtok.AdvtokError, match="side"):
            tok.decode(padded, plen, side="middle")

    check()
