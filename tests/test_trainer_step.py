"""advtok's lerobot processor step inside lerobot's own pipeline: the tokens equal the ones
`advtok encode` stored, stored tokens are taken as they are, and the step (with its tokenizer)
round-trips through the pipeline's save_pretrained / from_pretrained.

Needs lerobot with its processor package (tests/install-heavy.sh); without it the tests skip.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import advtok  # noqa: E402
from _lerobot_common import DATA, HORIZON, action_key, encoded, needs_shared  # noqa: E402
from advtok.lerobot import TOKEN_LEN_COLUMN, TOKENS_COLUMN  # noqa: E402
from conftest import Deferred, installed_or_skip, needs  # noqa: E402
from test_lerobot_loader import _loadable_copy  # noqa: E402

# Imported by the first test (conftest.Deferred): collecting this file costs no torch or lerobot import.
HEAVY = ("torch", "lerobot.datasets.lerobot_dataset", "lerobot.processor", "lerobot.processor.pipeline",
         "advtok.lerobot.processor")
REASON = "lerobot's processor package cannot be imported; run: bash tests/install-heavy.sh"
installed_or_skip(*HEAVY, reason=REASON)
torch, lerobot_dataset, processor, pipeline, advtok_step = (Deferred(name) for name in HEAVY)

NAME = "so101-record-test"
pytestmark = [needs_shared(), pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")]


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs(*HEAVY, reason=REASON)


@pytest.fixture(scope="module", params=["fast", "textual-fast"])
def batch(request):
    """One DataLoader batch (lerobot's default collate) of an encoded dataset, and its tokenizer folder."""
    src = DATA / NAME
    root, repo_id, dst = _loadable_copy(encoded(src, request.param), f"step-{NAME}-{request.param}")
    fps = json.loads((src / "meta" / "info.json").read_text())["fps"]
    key = action_key(src)
    ds = lerobot_dataset.LeRobotDataset(repo_id, root=dst, delta_timestamps={key: [k / fps for k in range(HORIZON)]})
    ends = np.asarray(ds.meta.episodes["dataset_to_index"])
    frames = sorted(set(range(0, len(ds), 53)) | set((ends - 1).tolist()))
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames), batch_size=len(frames))
    return next(iter(loader)), dst


def _step(**kw):
    return advtok_step.AdvtokActionTokenizerStep(**kw)


def _stored(b):
    n = b[TOKEN_LEN_COLUMN].reshape(-1)
    return [t[: int(k)].tolist() for t, k in zip(b[TOKENS_COLUMN], n)]


def _out_ids(out):
    return [t[m].tolist() for t, m in zip(out[TOKENS_COLUMN], out["action.token_mask"])]


def test_step_is_registered():
    assert pipeline.ProcessorStepRegistry.get(advtok_step.REGISTRY_NAME) is advtok_step.AdvtokActionTokenizerStep


def test_pipeline_tokens_equal_what_encode_stored(batch):
    b, dst = batch
    pipe = processor.DataProcessorPipeline([_step(tokenizer=dst, max_action_tokens=128)])
    fresh = {k: v for k, v in b.items() if k not in (TOKENS_COLUMN, TOKEN_LEN_COLUMN)}
    out = pipe(fresh)  # lerobot's own converters: the step sees only the actions
    assert out[TOKENS_COLUMN].shape == (len(b["action"]), 128) and out[TOKENS_COLUMN].dtype == torch.int64
    assert out["action.token_valid"].all()
    assert _out_ids(out) == _stored(b)
    tok = advtok.load(dst / "meta" / "advtok_tokenizer")
    assert (out[TOKENS_COLUMN][~out["action.token_mask"]] == tok.pad_id).all()


def test_stored_tokens_are_taken_as_they_are(batch):
    b, dst = batch
    pipe = processor.DataProcessorPipeline([_step(tokenizer=dst, max_action_tokens=128)],
                                           to_transition=advtok_step.batch_to_transition)
    odd = dict(b)
    odd[TOKENS_COLUMN] = b[TOKENS_COLUMN].clone()
    odd[TOKEN_LEN_COLUMN] = b[TOKEN_LEN_COLUMN].clone()
    odd[TOKEN_LEN_COLUMN].view(-1)[0] = 3
    odd[TOKENS_COLUMN][0, :3] = torch.tensor([7, 8, 9], dtype=odd[TOKENS_COLUMN].dtype)  # no chunk encodes so
    out = pipe(odd)
    ids = _out_ids(out)
    assert ids[0] == [7, 8, 9] and ids[1:] == _stored(b)[1:]


def test_a_bad_chunk_is_masked_not_fatal(batch):
    b, dst = batch
    step = _step(tokenizer=dst, max_action_tokens=128)
    x = b["action"].clone()
    x[2, 1, 0] = float("nan")
    tokens, mask, valid = step.tokenize(x)
    assert valid.tolist() == [i != 2 for i in range(len(x))] and not mask[2].any()
    assert [t[m].tolist() for t, m in zip(tokens, mask)][3:] == _stored(b)[3:]
    with pytest.raises(advtok.AdvtokError, match="max_action_tokens=2"):
        _step(tokenizer=dst, max_action_tokens=2).tokenize(b["action"])


def test_step_round_trips_through_the_pipelines_save_and_load(batch, tmp_path):
    b, dst = batch
    fresh = {k: v for k, v in b.items() if k not in (TOKENS_COLUMN, TOKEN_LEN_COLUMN)}
    pipe = processor.DataProcessorPipeline([_step(tokenizer=dst, max_action_tokens=96)], name="advtok")
    expect = pipe(fresh)
    pipe.save_pretrained(tmp_path / "saved")
    cfg = json.loads((tmp_path / "saved" / "advtok.json").read_text())
    assert cfg["steps"][0]["registry_name"] == advtok_step.REGISTRY_NAME and "state_file" in cfg["steps"][0]
    assert "tokenizer" not in cfg["steps"][0]["config"]  # the tokenizer travels in the state, not as a path
    again = processor.DataProcessorPipeline.from_pretrained(tmp_path / "saved", config_filename="advtok.json")
    got = again(fresh)
    assert again.steps[0].max_action_tokens == 96
    for k in (TOKENS_COLUMN, "action.token_mask", "action.token_valid"):
        assert torch.equal(got[k], expect[k]), k


def test_a_step_without_tokenizer_says_what_to_do():
    with pytest.raises(advtok.AdvtokError, match="from_pretrained"):
        _step().tokenize(np.zeros((1, HORIZON, 6)))
