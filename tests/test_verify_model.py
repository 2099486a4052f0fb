"""ADV verification end to end with a real (tiny, randomly initialised) transformers causal LM.

The model is a Qwen2 config with the vocabulary size of the built-in ``qwen2.5``
VLM tokenizer, on CPU. torch and transformers are test-only dependencies
(tests/install-heavy.sh); without them these tests skip.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

import advtok  # noqa: E402
from advtok.verify import Framing, build_batch, scores, select, shared_prefix_scores, training_example  # noqa: E402
from conftest import Deferred, installed_or_skip, needs  # noqa: E402

# Imported by the first test (conftest.Deferred): collecting this file costs no torch or transformers import.
REASON = "torch or transformers is not installed (tests/install-heavy.sh installs the CPU wheel)"
installed_or_skip("torch", "transformers", reason=REASON)
torch, transformers = Deferred("torch"), Deferred("transformers")

H, D, M = 8, 2, 16
# Noisy drafts leave the fitted range now and then; the core's ClipWarning is right for users, noise here.
pytestmark = pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs("torch", "transformers", reason=REASON)


FRAMING = Framing.openpi()


def _smooth_chunks(rng, n):
    t = np.linspace(0, 1, H)[None, :, None]
    freq = rng.uniform(0.2, 1.5, size=(n, 1, D))
    phase = rng.uniform(0, 2 * np.pi, size=(n, 1, D))
    return np.sin(2 * np.pi * freq * t + phase) * rng.uniform(0.2, 1.0, size=(n, 1, D))


@pytest.fixture(scope="module")
def tok(qwen):  # qwen: the session-wide qwen2.5 VLM tokenizer from conftest.py
    data = _smooth_chunks(np.random.default_rng(0), 300)
    return advtok.fit(data, scheme="textual-fast", vocab_size=256, vlm_tokenizer=qwen)


def _model(tok, dtype):
    torch.manual_seed(0)
    cfg = transformers.Qwen2Config(
        vocab_size=tok.vlm.vocab_size,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=512,
        # Peaked next-token distributions, so candidates' scores differ clearly.
        initializer_range=0.3,
        tie_word_embeddings=True,
    )
    return transformers.Qwen2ForCausalLM(cfg).to(dtype).eval()


@pytest.fixture(scope="module")
def model(tok):
    return _model(tok, torch.float32)


@pytest.fixture(scope="module")
def drafts(tok):
    """16 noisy candidates around one chunk, as a diffusion expert would draft them."""
    rng = np.random.default_rng(1)
    chunk = _smooth_chunks(rng, 1)[0]
    noise = rng.normal(size=(M, H, D)) * rng.uniform(0.01, 0.4, size=(M, 1, 1))
    return chunk[None] + noise


@pytest.fixture(scope="module")
def prompt(tok):
    return tok.vlm.encode("Task: pick up the red cube, State: 12 40 7;\n")


def _forward(model, batch):
    with torch.no_grad():
        return model(**batch.model_inputs(), logits_to_keep=batch.logits_to_keep).logits


def _direct_score(model, tok, prompt, chunk):
    """C for one candidate alone: no padding, no batch, its ids assembled by hand."""
    vlm = tok.vlm
    actions = tok.encode(chunk[None])[0].tolist()
    head = list(prompt) + vlm.encode("Action: ")
    ids = head + actions + vlm.encode("|") + [vlm.eos_id]
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([ids])).logits[0].double()
    logp = torch.log_softmax(logits, dim=-1)
    pos = np.arange(len(head), len(head) + len(actions))
    nll = -logp[pos - 1, torch.tensor([ids[p] for p in pos])].mean().item()
    return float(np.exp(nll))


@pytest.fixture(scope="module")
def right(tok, model, prompt, drafts):
    b = build_batch(tok, prompt, drafts, framing=FRAMING, padding_side="right")
    return b, scores(_forward(model, b), b)


def test_end_to_end_scores_are_exact(tok, model, prompt, drafts, right):
    b, s = right
    assert b.input_ids.shape[0] == M and b.input_ids.shape[1] == b.seq_lengths.max()
    assert len(set(b.action_lengths.tolist())) > 1  # the candidates really have different lengths
    direct = np.array([_direct_score(model, tok, prompt, c) for c in drafts])
    np.testing.assert_allclose(s, direct, rtol=1e-5)
    np.testing.assert_allclose(np.log(s), np.log(direct), atol=1e-5)
    assert len(np.unique(s.round(3))) == M  # scores separate the candidates
    best = select(s, batch=b)
    assert s[best] == s.min()


def test_left_padding_changes_nothing(tok, model, prompt, drafts, right):
    b, s = right
    left = build_batch(tok, prompt, drafts, framing=FRAMING, padding_side="left")
    np.testing.assert_allclose(scores(_forward(model, left), left), s, rtol=1e-5)


def test_shuffling_candidates_changes_nothing(tok, model, prompt, drafts, right):
    b, s = right
    best = drafts[select(s, batch=b)]
    perm = np.random.default_rng(7).permutation(M)
    bp = build_batch(tok, prompt, drafts[perm], framing=FRAMING)
    sp = scores(_forward(model, bp), bp)
    np.testing.assert_allclose(sp, s[perm], rtol=1e-5)
    assert np.array_equal(drafts[perm][select(sp, batch=bp)], best)
    for k in (2, 5, 16):
        assert np.array_equal(drafts[perm][select(sp, k, batch=bp)], drafts[select(s, k, batch=b)])


@pytest.mark.parametrize("side", ["right", "left"])
def test_shared_prefix_path_matches_the_full_batch(tok, model, prompt, drafts, right, side):
    _, s = right
    b = build_batch(tok, prompt, drafts, framing=FRAMING, padding_side=side)
    np.testing.assert_allclose(shared_prefix_scores(model, b), s, rtol=1e-4)


def test_shared_prefix_path_scores_the_first_token_from_the_prompt(tok, model, prompt, drafts):
    """No framing prefix: the first action token is predicted by the prompt's last position."""
    fr = Framing(loss="all")
    b = build_batch(tok, prompt, drafts[:4], framing=fr)
    np.testing.assert_allclose(shared_prefix_scores(model, b), scores(_forward(model, b), b), rtol=1e-4)


def test_float64_model_is_exact_to_rounding(tok, model, prompt, drafts):
    m64 = copy.deepcopy(model).to(torch.float64)
    b = build_batch(tok, prompt, drafts[:4], framing=FRAMING, padding_side="left")
    s = scores(_forward(m64, b), b)
    direct = np.array([_direct_score(m64, tok, prompt, c) for c in drafts[:4]])
    np.testing.assert_allclose(s, direct, rtol=1e-10)
    np.testing.assert_allclose(shared_prefix_scores(m64, b), s, rtol=1e-10)


def test_training_loss_is_log_of_the_score(tok, model, prompt, drafts, right):
    """Co-training and verification use one layout: HF's loss on an example is log C."""
    _, s = right
    for m in (0, 5):
        ex = training_example(tok, prompt, drafts[m], framing=FRAMING, length=128)
        with torch.no_grad():
            out = model(
                input_ids=torch.as_tensor(ex["input_ids"])[None],
                attention_mask=torch.as_tensor(ex["attention_mask"])[None],
                labels=torch.as_tensor(ex["labels"])[None],
            )
        assert out.loss.item() == pytest.approx(np.log(s[m]), abs=1e-5)


@pytest.mark.parametrize("scheme", ["fast", "bins", "vla0"])
def test_every_scheme_scores_exactly(scheme, qwen, model, prompt, drafts):
    """fast and bins ids are placed at the tail of the VLM vocabulary, the way openpi places FAST
    ids in PaliGemma's; vla0 is text like textual-fast. Framing is given as ids for all three."""
    data = _smooth_chunks(np.random.default_rng(0), 300)
    kw = {"vlm_tokenizer": qwen} if scheme == "vla0" else {"vocab_size": 256} if scheme == "fast" else {}
    other = advtok.fit(data, scheme=scheme, **kw)
    V = qwen.vocab_size
    id_map = None if scheme == "vla0" else (lambda i: V - 1 - i)
    pre, suf = qwen.encode("Action: "), qwen.encode("|") + [qwen.eos_id]
    cands = drafts[:6]
    b = build_batch(other, prompt, cands, pad_id=qwen.eos_id, framing=(pre, suf), id_map=id_map)
    s = scores(_forward(model, b), b)
    for m, ids in enumerate(other.encode(cands)):
        actions = (ids if id_map is None else V - 1 - ids).tolist()
        row = list(prompt) + pre + actions + suf
        with torch.no_grad():
            logp = torch.log_softmax(model(input_ids=torch.tensor([row])).logits[0].double(), dim=-1)
        pos = np.arange(len(prompt) + len(pre), len(prompt) + len(pre) + len(actions))
        direct = np.exp(-logp[pos - 1, torch.tensor(actions)].mean().item())
        assert s[m] == pytest.approx(direct, rel=1e-5)
    np.testing.assert_allclose(shared_prefix_scores(model, b), s, rtol=1e-4)
