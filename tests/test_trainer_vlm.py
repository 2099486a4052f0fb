"""ADV on the paper's VLM class: transformers' Qwen2_5_VLForConditionalGeneration, built from a tiny
random config offline, scoring candidates after a prompt with an image in it.

Needs torch and transformers (tests/install-heavy.sh); without them it skips.
"""

from __future__ import annotations

import numpy as np
import pytest

import advtok
from advtok.verify import Framing, Verifier, build_batch, scores, select, shared_prefix_scores
from conftest import Deferred, installed_or_skip, needs

# Imported by the first test (conftest.Deferred): collecting this file costs no torch or transformers import.
REASON = "torch or transformers is not installed (tests/install-heavy.sh)"
installed_or_skip("torch", "transformers", reason=REASON)
torch, transformers = Deferred("torch"), Deferred("transformers")


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs("torch", "transformers", reason=REASON)
    if not hasattr(transformers, "Qwen2_5_VLForConditionalGeneration"):
        pytest.skip("this transformers has no Qwen2.5-VL")


H, D, M = 8, 2, 16
FRAMING = Framing.openpi()
GRID = (1, 4, 6)  # the image's temporal, height and width patches
pytestmark = pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")


def _smooth(rng, n):
    t = np.linspace(0, 1, H)[None, :, None]
    return np.sin(2 * np.pi * rng.uniform(0.2, 1.5, (n, 1, D)) * t + rng.uniform(0, 6.3, (n, 1, D))) \
        * rng.uniform(0.2, 1.0, (n, 1, D))


@pytest.fixture(scope="module")
def tok(qwen):
    return advtok.fit(_smooth(np.random.default_rng(0), 300), scheme="textual-fast", vocab_size=256,
                      vlm_tokenizer=qwen)


@pytest.fixture(scope="module")
def model(qwen):
    torch.manual_seed(0)
    cfg = transformers.Qwen2_5_VLConfig(
        text_config=dict(vocab_size=qwen.vocab_size, hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024,
                         rope_scaling={"type": "mrope", "mrope_section": [1, 1, 2]}, initializer_range=0.3,
                         tie_word_embeddings=True),
        vision_config=dict(depth=2, hidden_size=16, intermediate_size=32, num_heads=2, patch_size=2,
                           spatial_merge_size=2, temporal_patch_size=2, out_hidden_size=32, window_size=8,
                           fullatt_block_indexes=[1]),
    )
    return transformers.Qwen2_5_VLForConditionalGeneration(cfg).eval()


@pytest.fixture(scope="module")
def prompt(model, qwen):
    """What Qwen2.5-VL's processor gives for "<image> + instruction": the image's placeholder tokens
    between vision start/end, the patches, their grid, and (transformers 5.x) the token types."""
    cfg = model.config
    n_patches = int(np.prod(GRID))
    merge = cfg.vision_config.spatial_merge_size
    n_img = n_patches // merge**2
    head, tail = qwen.encode("Observe:"), qwen.encode("\nTask: pick up the red cube\n")
    ids = head + [cfg.vision_start_token_id] + [cfg.image_token_id] * n_img + [cfg.vision_end_token_id] + tail
    types = [0] * (len(head) + 1) + [1] * n_img + [0] * (1 + len(tail))
    g = torch.Generator().manual_seed(3)
    vc = cfg.vision_config
    patch = vc.in_channels * vc.temporal_patch_size * vc.patch_size**2
    return {"input_ids": torch.tensor([ids]), "attention_mask": torch.ones(1, len(ids), dtype=torch.long),
            "pixel_values": torch.randn(n_patches, patch, generator=g), "image_grid_thw": torch.tensor([GRID]),
            "mm_token_type_ids": torch.tensor([types])}


@pytest.fixture(scope="module")
def drafts():
    rng = np.random.default_rng(1)
    chunk = _smooth(rng, 1)[0]
    return chunk[None] + rng.normal(size=(M, H, D)) * rng.uniform(0.01, 0.4, size=(M, 1, 1))


def _alone(model, tok, prompt, chunk):
    """log C of one candidate on its own: its row assembled by hand, no padding, no batch."""
    vlm = tok.vlm
    ids = prompt["input_ids"][0].tolist()
    pre = ids + vlm.encode("Action: ")
    actions = tok.encode(chunk[None])[0].tolist()
    row = pre + actions + vlm.encode("|") + [vlm.eos_id]
    types = prompt["mm_token_type_ids"][0].tolist() + [0] * (len(row) - len(ids))
    with torch.no_grad():
        logits = model(input_ids=torch.tensor([row]), pixel_values=prompt["pixel_values"],
                       image_grid_thw=prompt["image_grid_thw"], mm_token_type_ids=torch.tensor([types])).logits
    logp = torch.log_softmax(logits[0].double(), dim=-1)
    pos = torch.arange(len(pre), len(pre) + len(actions))
    return -logp[pos - 1, torch.tensor(row)[pos]].mean().item()


def _full(model, batch):
    with torch.no_grad():
        return scores(model(**batch.model_inputs(), logits_to_keep=batch.logits_to_keep).logits, batch, log=True)


class _VisualCalls:
    """Counts the vision encoder's calls and the patches it is given (a forward hook)."""

    def __init__(self, model):
        self.calls, self.patches = 0, 0
        self._handle = model.model.visual.register_forward_hook(self._hook)

    def _hook(self, module, args, output):
        self.calls += 1
        self.patches += int(args[0].shape[0])

    def close(self):
        self._handle.remove()


@pytest.fixture(scope="module")
def full(tok, model, prompt, drafts):
    b = build_batch(tok, prompt, drafts, framing=FRAMING)
    return b, _full(model, b)


def test_scores_equal_each_candidate_alone(tok, model, prompt, drafts, full):
    b, s = full
    assert len(set(b.action_lengths.tolist())) > 1  # candidates of different lengths, so rows are padded
    alone = np.array([_alone(model, tok, prompt, c) for c in drafts])
    np.testing.assert_allclose(s, alone, atol=1e-5, rtol=0)
    assert len(np.unique(s.round(4))) == M


def test_the_image_really_counts(tok, model, prompt, drafts, full):
    """Other pixels give other scores: the rows do carry the image (positions and patches)."""
    _, s = full
    other = dict(prompt, pixel_values=prompt["pixel_values"].flip(0))
    b = build_batch(tok, other, drafts, framing=FRAMING)
    assert np.abs(_full(model, b) - s).max() > 1e-3


def test_left_padding_changes_nothing(tok, model, prompt, drafts, full):
    _, s = full
    b = build_batch(tok, prompt, drafts, framing=FRAMING, padding_side="left")
    np.testing.assert_allclose(_full(model, b), s, atol=1e-5, rtol=0)


@pytest.mark.parametrize("side", ["right", "left"])
def test_shared_prefix_matches_and_encodes_the_image_once(tok, model, prompt, drafts, full, side):
    _, s = full
    b = build_batch(tok, prompt, drafts, framing=FRAMING, padding_side=side)
    count = _VisualCalls(model)
    try:
        shared = shared_prefix_scores(model, b, log=True)
    finally:
        count.close()
    np.testing.assert_allclose(shared, s, atol=1e-4, rtol=0)
    assert (count.calls, count.patches) == (1, int(np.prod(GRID)))
    count = _VisualCalls(model)
    try:
        _full(model, b)
    finally:
        count.close()
    assert count.patches == M * int(np.prod(GRID))  # the full batch encodes it once per row


def test_reshuffling_candidates_changes_nothing(tok, model, prompt, drafts, full):
    b, s = full
    perm = np.random.default_rng(7).permutation(M)
    bp = build_batch(tok, prompt, drafts[perm], framing=FRAMING)
    sp = _full(model, bp)
    np.testing.assert_allclose(sp, s[perm], atol=1e-5, rtol=0)
    assert np.array_equal(drafts[perm][select(sp, batch=bp)], drafts[select(s, batch=b)])


@pytest.mark.parametrize("shared", [True, False])
def test_verifier_chooses_the_lowest_score(tok, model, prompt, drafts, full, shared):
    b, s = full
    best, c = Verifier(model, tok, FRAMING, shared_prefix=shared).choose(prompt, drafts)
    np.testing.assert_allclose(np.log(c), s, atol=1e-4, rtol=0)
    assert best == select(c, batch=b) == int(np.argmin(s))
    second, _ = Verifier(model, tok, FRAMING, shared_prefix=shared).choose(prompt, drafts, k=2)
    assert second == select(s, 2, batch=b)


def test_text_prompt_still_works_with_the_vlm(tok, model, drafts):
    """No images: plain prompt ids through the same VLM, shared prefix against the full batch."""
    ids = tok.vlm.encode("Task: pick up the red cube\n")
    b = build_batch(tok, ids, drafts[:4], framing=FRAMING)
    np.testing.assert_allclose(shared_prefix_scores(model, b, log=True), _full(model, b), atol=1e-4, rtol=0)


def test_a_padded_multimodal_prompt_is_refused(tok, prompt, drafts):
    bad = dict(prompt, attention_mask=torch.zeros_like(prompt["attention_mask"]))
    with pytest.raises(advtok.AdvtokError, match="unpadded prompt"):
        build_batch(tok, bad, drafts, framing=FRAMING)
