"""Co-training batches from an encoded dataset: lerobot's LeRobotDataset, a DataLoader with two
workers, advtok's collate function and a tiny causal LM. Each row's loss is the log score that
verification gives the same chunk.

Needs lerobot, torch and transformers (tests/install-heavy.sh); without them it skips.
"""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import advtok  # noqa: E402
from _lerobot_common import DATA, HORIZON, action_key, encoded, needs_shared  # noqa: E402
from advtok.lerobot import TOKEN_LEN_COLUMN, TOKENS_COLUMN  # noqa: E402
from advtok.lerobot.collate import CoTrainingCollate  # noqa: E402
from advtok.verify import Framing, build_batch, scores, training_batch  # noqa: E402
from conftest import Deferred, installed_or_skip, needs  # noqa: E402
from test_lerobot_loader import _loadable_copy  # noqa: E402

# Imported by the first test (conftest.Deferred): collecting this file costs no torch or lerobot import.
HEAVY = ("torch", "transformers", "lerobot.datasets.lerobot_dataset")
REASON = "lerobot/torch/transformers cannot be imported; run: bash tests/install-heavy.sh"
installed_or_skip(*HEAVY, reason=REASON)
torch, transformers, lerobot_dataset = (Deferred(name) for name in HEAVY)

NAME = "so101-record-test"
FRAMING = Framing.openpi()
pytestmark = [needs_shared(), pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")]


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs(*HEAVY, reason=REASON)


@pytest.fixture(scope="module")
def dataset():
    src = DATA / NAME
    root, repo_id, dst = _loadable_copy(encoded(src, "textual-fast"), f"collate-{NAME}")
    fps = json.loads((src / "meta" / "info.json").read_text())["fps"]
    key = action_key(src)
    ds = lerobot_dataset.LeRobotDataset(repo_id, root=dst, delta_timestamps={key: [k / fps for k in range(HORIZON)]})
    ends = np.asarray(ds.meta.episodes["dataset_to_index"])
    frames = sorted(set(range(0, len(ds), 97)) | set((ends - 1).tolist()) | set((ends - 2).tolist()))
    return ds, dst, key, frames


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    cfg = transformers.Qwen2Config(vocab_size=advtok.load_vlm_tokenizer("qwen2.5").vocab_size, hidden_size=32,
                                   intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                                   num_key_value_heads=2, max_position_embeddings=512, initializer_range=0.3,
                                   tie_word_embeddings=True)
    return transformers.Qwen2ForCausalLM(cfg).eval()


def _row_losses(logits, labels):
    """Mean next-token cross-entropy of each row over its labelled positions (a causal LM's loss, per row)."""
    lp = torch.log_softmax(logits[:, :-1].double(), dim=-1)
    target = labels[:, 1:]
    keep = target != -100
    picked = lp.gather(-1, target.clamp(min=0)[..., None])[..., 0]
    return (-(picked * keep).sum(1) / keep.sum(1)).numpy()


@pytest.mark.parametrize("side", ["right", "left"])
def test_loader_batches_score_like_verification(dataset, model, side):
    ds, dst, key, frames = dataset
    collate = CoTrainingCollate(dst, framing=FRAMING, padding_side=side)
    tok = collate.tokenizer
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames), batch_size=8, shuffle=False,
                                         num_workers=2, collate_fn=collate)
    seen = 0
    for batch in loader:
        assert set(batch) == {"input_ids", "attention_mask", "labels", "position_ids"}
        assert all(v.dtype == torch.int64 and v.shape == batch["input_ids"].shape for v in batch.values())
        with torch.no_grad():
            out = model(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"],
                        position_ids=batch["position_ids"])
        losses = _row_losses(out.logits, batch["labels"])
        for r, loss in enumerate(losses):
            item = ds[frames[seen + r]]
            prompt = tok.vlm.encode(item["task"] + "\n")
            chunk = item[key].numpy().astype(np.float64)
            vb = build_batch(tok, prompt, chunk[None], framing=FRAMING)  # the chunk encoded afresh
            stored = item[TOKENS_COLUMN].numpy()[: int(item[TOKEN_LEN_COLUMN])]
            assert vb.scored_ids(0).tolist() == stored.tolist()
            with torch.no_grad():
                logits = model(**vb.model_inputs()).logits
            assert loss == pytest.approx(float(scores(logits, vb, log=True)[0]), abs=1e-5)
        seen += len(losses)
    assert seen == len(frames)


def test_hf_loss_of_a_row_is_the_log_score(dataset, model):
    """transformers' own loss on one collated row (no hand-written cross-entropy)."""
    ds, dst, key, frames = dataset
    collate = CoTrainingCollate(advtok.load(dst / "meta" / "advtok_tokenizer"), framing=FRAMING, length=96)
    items = [ds[i] for i in frames[:3]]
    batch = collate(items)
    assert batch["input_ids"].shape == (3, 96)
    tok = collate.tokenizer
    for r, item in enumerate(items):
        with torch.no_grad():
            loss = model(**{k: v[r : r + 1] for k, v in batch.items()}).loss.item()
        vb = build_batch(tok, tok.vlm.encode(item["task"] + "\n"), item[key].numpy()[None].astype(np.float64),
                         framing=FRAMING)
        with torch.no_grad():
            expect = scores(model(**vb.model_inputs()).logits, vb, log=True)[0]
        assert loss == pytest.approx(expect, abs=1e-5)


def test_collate_pickles_and_reads_only_the_stored_tokens(dataset):
    ds, dst, key, frames = dataset
    collate = CoTrainingCollate(dst, framing=FRAMING, prompt="Task: {task}\n")
    items = [ds[i] for i in frames[:4]]
    again = pickle.loads(pickle.dumps(collate))
    a, b = collate(items), again(items)
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Tokens that no chunk would encode to go through untouched: nothing is re-encoded.
    odd = [dict(item) for item in items]
    odd[0][TOKENS_COLUMN] = torch.arange(20, 40, dtype=torch.int32)
    odd[0][TOKEN_LEN_COLUMN] = torch.tensor([7])
    c = collate(odd)
    labels = c["labels"][0]
    assert labels[labels != -100].tolist() == list(range(20, 27))


def test_a_masked_chunk_keeps_its_row_without_labels(qwen):
    tok = advtok.fit(np.random.default_rng(0).normal(size=(64, 4, 2)), scheme="textual-fast", vocab_size=64,
                     vlm_tokenizer=qwen)
    x = np.random.default_rng(1).normal(size=(3, 4, 2)) * 0.3
    x[1, 0, 0] = np.nan
    ids, lengths, valid = tok.encode_padded(x, on_error="mask")
    b = training_batch(tok, [tok.vlm.encode("go\n")] * 3, ids, lengths, framing=Framing.openpi(loss="all"))
    assert valid.tolist() == [True, False, True]
    assert (b["labels"][1] == -100).all() and (b["labels"][[0, 2]] != -100).any(axis=1).all()
    assert b["attention_mask"][1].sum() < b["attention_mask"][0].sum()


def test_missing_columns_say_what_to_do(dataset):
    ds, dst, key, frames = dataset
    item = {k: v for k, v in ds[frames[0]].items() if k != TOKENS_COLUMN}
    with pytest.raises(advtok.AdvtokError, match="advtok encode"):
        CoTrainingCollate(dst)([item])
    with pytest.raises(advtok.AdvtokError, match="names the field 'instruction'"):
        CoTrainingCollate(dst, prompt="{instruction}")([ds[frames[0]]])
