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

try:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import DataProcessorPipeline
    from lerobot.processor.pipeline import ProcessorStepRegistry

    from advtok.lerobot.processor import REGISTRY_NAME, AdvtokActionTokenizerStep, batch_to_transition
except Exception as exc:
    pytest.skip(f"lerobot's processor package cannot be imported ({type(exc).__name__}: {str(exc)[:120]}); "
                "run: bash tests/install-heavy.sh", allow_module_level=True)

import advtok  # noqa: E402
from _lerobot_common import DATA, HORIZON, action_key, encoded, needs_shared  # noqa: E402
from advtok.lerobot import TOKEN_LEN_COLUMN, TOKENS_COLUMN  # noqa: E402
from test_lerobot_loader import _loadable_copy  # noqa: E402

NAME = "so101-record-test"
pytestmark = [needs_shared(), pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")]


@pytest.fixture(scope="module", params=["fast", "textual-fast"])
def batch(request):
    """One DataLoader batch (lerobot's default collate) of an encoded dataset, and its tokenizer folder."""
    src = DATA / NAME
    root, repo_id, dst = _loadable_copy(encoded(src, request.param), f"step-{NAME}-{request.param}")
    fps = json.loads((src / "meta" / "info.json").read_text())["fps"]
    key = action_key(src)
    ds = LeRobotDataset(repo_id, root=dst, delta_timestamps={key: [k / fps for k in range(HORIZON)]})
    ends = np.asarray(ds.meta.episodes["dataset_to_index"])
    frames = sorted(set(range(0, len(ds), 53)) | set((ends - 1).tolist()))
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames), batch_size=len(frames))
    return next(iter(loader)), dst


def _stored(b):
    n = b[TOKEN_LEN_COLUMN].reshape(-1)
    return [t[: int(k)].tolist() for t, k in zip(b[TOKENS_COLUMN], n)]


def _out_ids(out):
    return [t[m].tolist() for t, m in zip(out[TOKENS_COLUMN], out["action.token_mask"])]


def test_step_is_registered():
    assert ProcessorStepRegistry.get(REGISTRY_NAME) is AdvtokActionTokenizerStep


def test_pipeline_tokens_equal_what_encode_stored(batch):
    b, dst = batch
    pipe = DataProcessorPipeline([AdvtokActionTokenizerStep(tokenizer=dst, max_action_tokens=128)])
    fresh = {k: v for k, v in b.items() if k not in (TOKENS_COLUMN, TOKEN_LEN_COLUMN)}
    out = pipe(fresh)  # lerobot's own converters: the step sees only the actions
    assert out[TOKENS_COLUMN].shape == (len(b["action"]), 128) and out[TOKENS_COLUMN].dtype == torch.int64
    assert out["action.token_valid"].all()
    assert _out_ids(out) == _stored(b)
    tok = advtok.load(dst / "meta" / "advtok_tokenizer")
    assert (out[TOKENS_COLUMN][~out["action.token_mask"]] == tok.pad_id).all()


def test_stored_tokens_are_taken_as_they_are(batch):
    b, dst = batch
    pipe = DataProcessorPipeline([AdvtokActionTokenizerStep(tokenizer=dst, max_action_tokens=128)],
                                 to_transition=batch_to_transition)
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
    step = AdvtokActionTokenizerStep(tokenizer=dst, max_action_tokens=128)
    x = b["action"].clone()
    x[2, 1, 0] = float("nan")
    tokens, mask, valid = step.tokenize(x)
    assert valid.tolist() == [i != 2 for i in range(len(x))] and not mask[2].any()
    assert [t[m].tolist() for t, m in zip(tokens, mask)][3:] == _stored(b)[3:]
    with pytest.raises(advtok.AdvtokError, match="max_action_tokens=2"):
        AdvtokActionTokenizerStep(tokenizer=dst, max_action_tokens=2).tokenize(b["action"])


def test_step_round_trips_through_the_pipelines_save_and_load(batch, tmp_path):
    b, dst = batch
    fresh = {k: v for k, v in b.items() if k not in (TOKENS_COLUMN, TOKEN_LEN_COLUMN)}
    pipe = DataProcessorPipeline([AdvtokActionTokenizerStep(tokenizer=dst, max_action_tokens=96)], name="advtok")
    expect = pipe(fresh)
    pipe.save_pretrained(tmp_path / "saved")
    cfg = json.loads((tmp_path / "saved" / "advtok.json").read_text())
    assert cfg["steps"][0]["registry_name"] == REGISTRY_NAME and "state_file" in cfg["steps"][0]
    assert "tokenizer" not in cfg["steps"][0]["config"]  # the tokenizer travels in the state, not as a path
    again = DataProcessorPipeline.from_pretrained(tmp_path / "saved", config_filename="advtok.json")
    got = again(fresh)
    assert again.steps[0].max_action_tokens == 96
    for k in (TOKENS_COLUMN, "action.token_mask", "action.token_valid"):
        assert torch.equal(got[k], expect[k]), k


def test_a_step_without_tokenizer_says_what_to_do():
    with pytest.raises(advtok.AdvtokError, match="from_pretrained"):
        AdvtokActionTokenizerStep().tokenize(np.zeros((1, HORIZON, 6)))
