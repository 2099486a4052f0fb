"""advtok.verify without a model: layouts, masks and scores checked by hand and by brute force.

A forward pass of a real causal LM is in test_verify_model.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import advtok
from advtok.errors import AdvtokError, ShapeError
from advtok.verify import Framing, VerifyBatch, build_batch, scores, select, training_example

H, D = 6, 2

# Noisy drafts leave the fitted range now and then; the core warns about every clip, which is
# right for users and noise here.
pytestmark = pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")


def _smooth_chunks(rng, n, h=H, d=D):
    """Smooth random trajectories, the kind of data a FAST tokenizer is fitted on."""
    t = np.linspace(0, 1, h)[None, :, None]
    freq = rng.uniform(0.2, 2.0, size=(n, 1, d))
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1, d))
    return np.sin(2 * np.pi * freq * t + phase) * rng.uniform(0.2, 1.0, size=(n, 1, d))


@pytest.fixture(scope="module")
def data():
    return _smooth_chunks(np.random.default_rng(0), 400)


@pytest.fixture(scope="module")
def bins_tok(data):
    return advtok.fit(data, scheme="bins", bins=32)


@pytest.fixture(scope="module")
def fast_tok(data):
    return advtok.fit(data, scheme="fast", vocab_size=300)


@pytest.fixture(scope="module")
def text_tok(data, qwen):
    return advtok.fit(data, scheme="textual-fast", vocab_size=300, vlm_tokenizer=qwen)


@pytest.fixture(scope="module")
def vla0_tok(data, qwen):
    return advtok.fit(data, scheme="vla0", vlm_tokenizer=qwen)


def _candidates(rng, data, m=5, noise=0.3):
    base = data[7]
    return base[None] + rng.normal(scale=noise, size=(m,) + base.shape)


# --------------------------------------------------------------------------- layout


def test_layout_by_hand(bins_tok):
    cands = np.stack([np.zeros((H, D)), np.full((H, D), 0.5)])
    ids = bins_tok.encode(cands)
    b = build_batch(bins_tok, [1, 2, 3], cands, pad_id=0, framing=([90, 91], [92]))
    T = H * D
    assert b.input_ids.shape == (2, 3 + 2 + T + 1)
    for m in range(2):
        assert b.input_ids[m].tolist() == [1, 2, 3, 90, 91] + ids[m].tolist() + [92]
        assert b.loss_mask[m].tolist() == [False] * 5 + [True] * T + [False]
    assert b.attention_mask.all()
    assert b.lengths.tolist() == [T, T] and b.action_lengths.tolist() == [T, T]
    assert b.prompt_length == 3 and b.pad_id == 0


def _varlen(fast_tok, data):
    """Candidates whose FAST codes have clearly different lengths."""
    rng = np.random.default_rng(3)
    cands = np.stack([data[1], data[2] + rng.normal(scale=0.5, size=(H, D)), data[3] * 0])
    lens = [len(a) for a in fast_tok.encode(cands)]
    assert len(set(lens)) > 1, lens
    return cands, lens


@pytest.mark.parametrize("side", ["right", "left"])
def test_padding_to_the_longest_candidate(fast_tok, data, side):
    cands, lens = _varlen(fast_tok, data)
    prompt = [7, 8, 9, 10]
    pad = fast_tok.pad_id
    b = build_batch(fast_tok, prompt, cands, framing=([300], [301, 302]), padding_side=side)
    L = 4 + 1 + max(lens) + 2
    assert b.input_ids.shape == (3, L)
    for m, ids in enumerate(fast_tok.encode(cands)):
        row = [7, 8, 9, 10, 300] + ids.tolist() + [301, 302]
        npad = L - len(row)
        full = row + [pad] * npad if side == "right" else [pad] * npad + row
        assert b.input_ids[m].tolist() == full
        real = [1] * len(row)
        assert b.attention_mask[m].tolist() == (real + [0] * npad if side == "right" else [0] * npad + real)
        s = 0 if side == "right" else npad
        assert int(b.starts[m]) == s
        assert np.flatnonzero(b.loss_mask[m]).tolist() == list(range(s + 5, s + 5 + lens[m]))
        assert b.position_ids[m, s : s + len(row)].tolist() == list(range(len(row)))
        assert b.candidate_ids(m).tolist() == row
        assert b.scored_ids(m).tolist() == ids.tolist()
    assert b.lengths.tolist() == lens


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("loss", ["actions", "actions+suffix", "all"])
def test_compiled_layout_equals_the_array_layout(fast_tok, data, side, loss, monkeypatch):
    """The C layout and the reference's array code give the same batch."""
    from advtok import _reference, backend

    cands, _ = _varlen(fast_tok, data)
    framing = Framing([300], [301, 302], loss=loss)
    compiled = build_batch(fast_tok, [7, 8, 9], cands, framing=framing, padding_side=side)
    monkeypatch.setattr(backend, "layout_rows", _reference.layout_rows)
    plain = build_batch(fast_tok, [7, 8, 9], cands, framing=framing, padding_side=side)
    for name in ("input_ids", "attention_mask", "loss_mask", "position_ids", "lengths", "starts", "seq_lengths",
                 "_loss_rows", "_loss_cols"):
        a, b = getattr(compiled, name), getattr(plain, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name


@pytest.mark.parametrize("loss, extra", [("actions", (0, 0)), ("actions+suffix", (0, 2)), ("all", (1, 2))])
def test_framing_loss_choices(bins_tok, loss, extra):
    cands = np.zeros((1, H, D))
    b = build_batch(bins_tok, [1, 2], cands, pad_id=0, framing=Framing([50], [51, 52], loss=loss))
    lo = 2 + 1 - extra[0]
    hi = 2 + 1 + H * D + extra[1]
    assert np.flatnonzero(b.loss_mask[0]).tolist() == list(range(lo, hi))
    assert int(b.lengths[0]) == hi - lo


def test_every_scheme_builds_a_batch(bins_tok, fast_tok, text_tok, vla0_tok, data):
    cands = _candidates(np.random.default_rng(1), data, m=4)
    for tok in (bins_tok, fast_tok, text_tok, vla0_tok):
        b = build_batch(tok, [3, 4], cands, pad_id=tok.pad_id)
        for m, ids in enumerate(tok.encode(cands)):
            assert b.scored_ids(m).tolist() == ids.tolist(), tok.scheme
        assert b.input_ids.shape[1] == 2 + int(b.action_lengths.max())


def test_text_framing_uses_the_vlm_tokenizer(text_tok, data):
    vlm = text_tok.vlm
    cands = _candidates(np.random.default_rng(2), data, m=3)
    b = build_batch(text_tok, [1], cands, framing=Framing.openpi())
    pre, suf = vlm.encode("Action: "), vlm.encode("|") + [vlm.eos_id]
    for m, ids in enumerate(text_tok.encode(cands)):
        assert b.candidate_ids(m).tolist() == [1] + pre + ids.tolist() + suf


def test_text_framing_needs_a_vlm(fast_tok, data):
    with pytest.raises(AdvtokError, match="needs the tokenizer's VLM tokenizer"):
        build_batch(fast_tok, [1], data[:2], framing=("Action: ", "|"))
    with pytest.raises(AdvtokError, match="EOS"):
        build_batch(fast_tok, [1], data[:2], framing=Framing([1], [2], eos=True))


def test_id_map_places_fast_ids(fast_tok, data):
    cands = data[:2]
    raw = fast_tok.encode(cands)
    paligemma = lambda i: 257152 - 1 - 128 - i  # openpi's mapping
    b = build_batch(fast_tok, [2], cands, pad_id=0, id_map=paligemma)
    for m in range(2):
        assert b.scored_ids(m).tolist() == (257152 - 1 - 128 - raw[m]).tolist()
    b = build_batch(fast_tok, [2], cands, pad_id=0, id_map=1000)
    assert b.scored_ids(0).tolist() == (raw[0] + 1000).tolist()
    with pytest.raises(AdvtokError, match="one non-negative id"):
        build_batch(fast_tok, [2], cands, pad_id=0, id_map=lambda i: i[:1])


def test_input_errors(bins_tok):
    with pytest.raises(ShapeError, match=r"\(M, H, D\)"):
        build_batch(bins_tok, [1], np.zeros((H, D)), pad_id=0)
    with pytest.raises(ShapeError, match="M = 0"):
        build_batch(bins_tok, [1], np.zeros((0, H, D)), pad_id=0)
    with pytest.raises(ShapeError, match="1-D"):
        build_batch(bins_tok, [[1, 2]], np.zeros((1, H, D)), pad_id=0)
    with pytest.raises(AdvtokError, match="BOS"):
        build_batch(bins_tok, [], np.zeros((1, H, D)), pad_id=0)
    with pytest.raises(AdvtokError, match="padding_side"):
        build_batch(bins_tok, [1], np.zeros((1, H, D)), pad_id=0, padding_side="middle")
    with pytest.raises(AdvtokError, match="loss"):
        Framing(loss="everything")
    with pytest.raises(AdvtokError, match="token ids"):
        Framing(prefix=[-1])


# --------------------------------------------------------------------------- scores


def _brute_scores(logits, batch, log=False):
    """The definition, one position at a time."""
    out = []
    for m in range(batch.num_candidates):
        nll = []
        for j in np.flatnonzero(batch.loss_mask[m]):
            row = logits[m, j - 1].astype(np.float64)
            lse = np.log(np.sum(np.exp(row - row.max()))) + row.max()
            nll.append(lse - row[batch.input_ids[m, j]])
        out.append(np.mean(nll))
    out = np.array(out)
    return out if log else np.exp(out)


def test_scores_by_hand(bins_tok):
    """Every scored token gets p = 1/2; then the first one p = 1/4."""
    b = build_batch(bins_tok, [1], np.zeros((1, H, D)), pad_id=0)
    V = 64
    logits = np.full((1, b.input_ids.shape[1], V), -1e9)
    # Make every scored position uniform over 2 ids (one of them the target): p = 1/2.
    for j in np.flatnonzero(b.loss_mask[0]):
        t = b.input_ids[0, j]
        logits[0, j - 1, t] = 0.0
        logits[0, j - 1, (t + 1) % V] = 0.0
    assert scores(logits, b)[0] == pytest.approx(2.0, rel=1e-12)
    # The first scored token alone at p = 1/4 -> exp(mean(log 4, log 2, ...)).
    j0 = np.flatnonzero(b.loss_mask[0])[0]
    t0 = b.input_ids[0, j0]
    logits[0, j0 - 1, (t0 + 2) % V] = 0.0
    logits[0, j0 - 1, (t0 + 3) % V] = 0.0
    T = H * D
    expect = np.exp((np.log(4) + (T - 1) * np.log(2)) / T)
    assert scores(logits, b)[0] == pytest.approx(expect, rel=1e-12)


def test_uniform_logits_score_the_vocab_size(text_tok, data):
    b = build_batch(text_tok, [1, 2], _candidates(np.random.default_rng(4), data, 3))
    V = text_tok.vlm.vocab_size
    s = scores(np.zeros((3, b.input_ids.shape[1], V), np.float32), b)
    np.testing.assert_allclose(s, V, rtol=1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), side=st.sampled_from(["left", "right"]),
       loss=st.sampled_from(["actions", "actions+suffix", "all"]), big=st.booleans(),
       dtype=st.sampled_from([np.float32, np.float64]))
def test_scores_match_the_definition(fast_tok, data, seed, side, loss, big, dtype):
    rng = np.random.default_rng(seed)
    cands = _candidates(rng, data, m=int(rng.integers(1, 6)), noise=float(rng.uniform(0, 0.6)))
    b = build_batch(fast_tok, rng.integers(0, 300, size=int(rng.integers(1, 5))), cands,
                    framing=Framing([300], [301], loss=loss), padding_side=side)
    V = 305
    logits = rng.normal(scale=1e4 if big else 3.0, size=b.input_ids.shape + (V,)).astype(dtype)
    # float32 logits are reduced in float32 (summed in float64): about 1e-7 relative.
    rtol = 1e-12 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(scores(logits, b, log=True), _brute_scores(logits, b, log=True), rtol=rtol)
    got = scores(logits, b)
    if not big:
        np.testing.assert_allclose(got, _brute_scores(logits, b), rtol=30 * rtol)
        assert np.isfinite(got).all() and (got >= 1).all()
    else:
        assert np.isinf(got).all()  # mean NLL in the thousands: C overflows, log C does not
    # Only the last logits_to_keep positions are needed.
    np.testing.assert_array_equal(scores(logits[:, -b.logits_to_keep :], b), got)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_padding_side_changes_nothing(fast_tok, data, seed):
    """Logits that depend only on a row's real content give the same scores either side."""
    rng = np.random.default_rng(seed)
    cands = _candidates(rng, data, m=4, noise=0.5)
    V = 300
    table = rng.normal(size=(64, V))
    right = build_batch(fast_tok, [5, 6], cands, padding_side="right")
    left = build_batch(fast_tok, [5, 6], cands, padding_side="left")

    def fake_model(b):  # logits at a real position = f(position, token there)
        pos = b.position_ids % 64
        return table[pos] + 0.1 * (b.input_ids[..., None] % 7)

    np.testing.assert_allclose(scores(fake_model(right), right), scores(fake_model(left), left), rtol=1e-12)


def test_torch_logits_give_the_numpy_scores(fast_tok, data):
    torch = pytest.importorskip("torch", reason="torch is a test-only extra (tests/install-heavy.sh)")
    rng = np.random.default_rng(5)
    b = build_batch(fast_tok, [1, 2, 3], _candidates(rng, data, 4), padding_side="left")
    logits = rng.normal(size=b.input_ids.shape + (300,)).astype(np.float32)
    np.testing.assert_allclose(scores(torch.from_numpy(logits), b), scores(logits, b), rtol=1e-12)
    np.testing.assert_allclose(scores(torch.from_numpy(logits).to(torch.bfloat16), b),
                               scores(logits, b), rtol=0.05)


def test_scores_errors(fast_tok, data):
    b = build_batch(fast_tok, [1], data[:2])
    L = b.input_ids.shape[1]
    with pytest.raises(ShapeError, match="logits must have shape"):
        scores(np.zeros((3, L, 300)), b)
    with pytest.raises(ShapeError, match="logits must have shape"):
        scores(np.zeros((2, L, 300))[:, : b.logits_to_keep - 1], b)
    with pytest.raises(AdvtokError, match="outside the logits' vocabulary"):
        scores(np.zeros((2, L, 3)), b)


def test_non_finite_logits_rank_last(fast_tok, data):
    b = build_batch(fast_tok, [1], data[:3])
    logits = np.zeros(b.input_ids.shape + (300,))
    logits[1, np.flatnonzero(b.loss_mask[1])[0] - 1, 0] = np.nan
    s = scores(logits, b)
    assert np.isnan(s[1]) and np.isfinite(s[[0, 2]]).all()
    assert select(s, k=3) == 1


# --------------------------------------------------------------------------- select


def test_select_kth_best():
    s = np.array([0.5, 0.1, 0.9, 0.3])
    assert [select(s, k) for k in (1, 2, 3, 4)] == [1, 3, 0, 2]
    with pytest.raises(AdvtokError, match="k must be between 1 and M=4"):
        select(s, k=5)
    with pytest.raises(ShapeError):
        select(np.zeros((2, 2)))


def test_select_ties_do_not_depend_on_batch_order(bins_tok):
    """Equal scores go to the candidate whose tokens sort first, wherever it sits."""
    cands = np.stack([np.full((H, D), v) for v in (0.5, -0.5, 0.1, -0.1)])
    s = np.ones(4)
    b = build_batch(bins_tok, [1], cands, pad_id=0)
    winner = cands[select(s, batch=b)]
    for perm in ([3, 2, 1, 0], [1, 3, 0, 2], [2, 0, 3, 1]):
        bp = build_batch(bins_tok, [1], cands[perm], pad_id=0)
        assert np.array_equal(cands[perm][select(s[perm], batch=bp)], winner)
    assert select(s) == 0  # without the batch: lowest index


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=20), st.data())
def test_select_follows_a_shuffle(values, data_):
    s = np.array(values)
    k = data_.draw(st.integers(1, len(values)))
    perm = np.array(data_.draw(st.permutations(range(len(values)))))
    assert s[perm][select(s[perm], k)] == s[select(s, k)]


# --------------------------------------------------------------------------- training examples


@pytest.mark.parametrize("loss", ["actions", "actions+suffix", "all"])
def test_training_example_matches_the_verification_layout(text_tok, data, loss):
    fr = Framing("Action: ", "|", eos=True, loss=loss)
    cands = _candidates(np.random.default_rng(6), data, 3)
    b = build_batch(text_tok, [11, 12, 13], cands, framing=fr)
    for m in range(3):
        ex = training_example(text_tok, [11, 12, 13], cands[m], framing=fr)
        assert ex["input_ids"].tolist() == b.candidate_ids(m).tolist()
        scored = ex["labels"] != -100
        assert ex["labels"][scored].tolist() == b.scored_ids(m).tolist()
        assert int(scored.sum()) == int(b.lengths[m])


def test_training_example_padding(text_tok, data):
    ex = training_example(text_tok, [1, 2], data[0], length=256)
    n = int(ex["attention_mask"].sum())
    assert ex["input_ids"].shape == ex["labels"].shape == (256,)
    assert (ex["input_ids"][n:] == text_tok.pad_id).all() and (ex["labels"][n:] == -100).all()
    assert (ex["labels"][:2] == -100).all() and (ex["labels"][2:n] != -100).all()
    left = training_example(text_tok, [1, 2], data[0], length=256, padding_side="left")
    assert left["input_ids"][256 - n :].tolist() == ex["input_ids"][:n].tolist()
    with pytest.raises(AdvtokError, match="nothing is truncated"):
        training_example(text_tok, [1, 2], data[0], length=3)
    with pytest.raises(ShapeError, match=r"\(H, D\)"):
        training_example(text_tok, [1, 2], data[:2])


def test_docstring_examples_run():
    import doctest

    import advtok.verify

    result = doctest.testmod(advtok.verify)
    assert result.attempted > 0 and result.failed == 0
