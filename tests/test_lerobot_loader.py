"""Real-loader tests: lerobot's own LeRobotDataset reads advtok encode output.

These need lerobot, which cannot be a plain extra (its pins clash with the torch
here): ``bash tests/install-heavy.sh`` installs it. Without it they skip.

The shared datasets were copied without their videos (PROVENANCE.json:
"no videos/images"), and lerobot would try to download missing videos, so each
test loads a copy of the encoded output whose meta/info.json lists no video
features. Nothing else is changed. v2.x outputs go through lerobot's own
v2.1 -> v3.0 converter first (a v2.0 output through lerobot's per-episode stats
step before that, which lerobot 0.4.4 no longer ships as a script).
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before huggingface_hub is imported: no network here
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import advtok  # noqa: E402
from _lerobot_common import DATA, FIXTURE, HORIZON, action_key, encoded, needs_shared, scratch, tree_hash  # noqa: E402
from advtok.lerobot import PAD_STEPS_COLUMN, TOKEN_LEN_COLUMN, TOKENS_COLUMN  # noqa: E402
from conftest import Deferred, installed_or_skip, needs  # noqa: E402

# Imported by the first test (conftest.Deferred): collecting this file costs no torch or lerobot import.
HEAVY = ("torch", "lerobot.datasets.lerobot_dataset")
REASON = "lerobot cannot be imported; run: bash tests/install-heavy.sh"
installed_or_skip(*HEAVY, reason=REASON)
torch, lerobot_dataset = (Deferred(name) for name in HEAVY)


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs(*HEAVY, reason=REASON)

MAX_CHECKED = 1500  # frames per dataset read through __getitem__ (all episode ends are always among them)


def _loadable_copy(out, name):
    """A copy of an encoded dataset for lerobot: root/advtok/<name>, video features dropped from info.json."""
    root = scratch() / "loader" / name
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(out, root / "advtok" / name)
    dst = root / "advtok" / name
    info_path = dst / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"] = {k: v for k, v in info["features"].items() if v.get("dtype") != "video"}
    info_path.write_text(json.dumps(info, indent=4))
    return root, f"advtok/{name}", dst


def _frames_to_check(ds, horizon):
    ends = np.asarray(ds.meta.episodes["dataset_to_index"])
    starts = np.asarray(ds.meta.episodes["dataset_from_index"])
    near_end = np.concatenate([np.arange(max(s, e - horizon - 1), e) for s, e in zip(starts, ends)] + [starts])
    n = len(ds)
    rest = np.arange(0, n, max(1, n // MAX_CHECKED))
    return np.unique(np.concatenate([near_end, rest]))


def _check_loader(dst_root, repo_id, dataset_dir, key, fps):
    needs(*HEAVY, reason=REASON)  # for the callers in other files (test_s3.py)
    ds = lerobot_dataset.LeRobotDataset(repo_id, root=dataset_dir,
                                        delta_timestamps={key: [k / fps for k in range(HORIZON)]})
    meta = json.loads((dataset_dir / "meta" / "advtok.json").read_text())
    tok = advtok.load(dataset_dir / "meta" / "advtok_tokenizer")
    L = meta["token_length"]
    frames = _frames_to_check(ds, HORIZON)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(ds, frames.tolist()), batch_size=128, shuffle=False)
    seen = 0
    for batch in loader:
        tokens = batch[TOKENS_COLUMN]
        assert tokens.shape[1:] == (L,) and not tokens.is_floating_point()
        lengths = batch[TOKEN_LEN_COLUMN].numpy().reshape(-1)
        chunks = batch[key].numpy().astype(np.float64)  # lerobot's own delta_timestamps chunk of each frame
        assert chunks.shape[1:] == (HORIZON, tok.action_dim)
        assert (batch[f"{key}_is_pad"].numpy().sum(axis=1) == batch[PAD_STEPS_COLUMN].numpy().reshape(-1)).all()
        decoded = tok.decode(tokens.numpy(), lengths=lengths)
        z, z_hat = tok.normalize(chunks), tok.normalize(decoded)  # bins and vla0 clip, FAST does not
        b = tok.bound
        err = (np.sqrt(((z_hat - z) ** 2).sum(axis=(1, 2))) if b["kind"] == "l2_per_chunk" else np.abs(z_hat - z).max(axis=(1, 2)))
        assert err.max() <= b["value"] + 1e-6, (float(err.max()), b)
        seen += len(lengths)
    assert seen == len(frames)
    return ds


@pytest.mark.parametrize("scheme", ["fast", "textual-fast"])
def test_fixture_output_loads_in_lerobot(scheme):
    out = encoded(FIXTURE, scheme)
    before = tree_hash(out)
    root, repo_id, dst = _loadable_copy(out, f"tiny-{scheme}")
    ds = _check_loader(root, repo_id, dst, "action", 30)
    assert len(ds) == 600 and ds.num_episodes == 4
    assert tree_hash(out) == before


V30 = ["so101-record-test", "lingzu-humanoid-50", "reachy2-apple-storage"]


@needs_shared()
@pytest.mark.parametrize("name", V30)
def test_v30_output_loads_in_lerobot(name):
    src = DATA / name
    out = encoded(src, "fast")
    root, repo_id, dst = _loadable_copy(out, name)
    fps = json.loads((src / "meta" / "info.json").read_text())["fps"]
    ds = _check_loader(root, repo_id, dst, action_key(src), fps)
    assert len(ds) == json.loads((dst / "meta" / "advtok.json").read_text())["source"]["total_frames"]


def _v20_to_v21(dst):
    """lerobot 0.4.4 no longer ships its v2.0 -> v2.1 step, which wrote meta/episodes_stats.jsonl (per-episode
    stats) and bumped the version; redo that step with lerobot's own compute_episode_stats."""
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import compute_episode_stats
    from lerobot.datasets.utils import serialize_dict

    info = json.loads((dst / "meta" / "info.json").read_text())
    numeric = {k: v for k, v in info["features"].items() if v["dtype"] not in ("video", "image", "string")}
    lines = []
    for path in sorted((dst / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        data = {}
        for k, ft in numeric.items():
            if k in table.column_names:
                col = np.asarray(table.column(k).to_pylist())
                data[k] = col.reshape(len(col), *ft["shape"]) if list(ft["shape"]) != [1] else col
        stats = compute_episode_stats(data, {k: numeric[k] for k in data})
        lines.append(json.dumps({"episode_index": int(table.column("episode_index")[0].as_py()), "stats": serialize_dict(stats)}))
    (dst / "meta" / "episodes_stats.jsonl").write_text("\n".join(lines) + "\n")
    info["codebase_version"] = "v2.1"
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))


V2X = {
    "dobot-cr5-81": None,
    "gr1-sim-picknplace": None,  # v2.0: first lerobot's own v2.0 -> v2.1 stats step, see _v20_to_v21
    "so101-bimanual-cloth": "hand-made v2.1 without meta/episodes_stats.jsonl, index or task_index, "
                            "which lerobot's v2.1 -> v3.0 converter requires",
}


@needs_shared()
@pytest.mark.parametrize("name", list(V2X))
def test_v2x_output_converts_with_lerobot_and_loads(name):
    if V2X[name]:
        pytest.skip(V2X[name])
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset

    src = DATA / name
    out = encoded(src, "fast")
    root, repo_id, dst = _loadable_copy(out, name)
    version = json.loads((dst / "meta" / "info.json").read_text())["codebase_version"]
    assert version == json.loads((src / "meta" / "info.json").read_text())["codebase_version"]
    if version == "v2.0":
        _v20_to_v21(dst)
    convert_dataset(repo_id, root=root, push_to_hub=False)
    info = json.loads((dst / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and TOKENS_COLUMN in info["features"]
    shutil.copy2(out / "meta" / "advtok.json", dst / "meta" / "advtok.json")  # the converter keeps only lerobot's files
    shutil.copytree(out / "meta" / "advtok_tokenizer", dst / "meta" / "advtok_tokenizer", dirs_exist_ok=True)
    _check_loader(root, repo_id, dst, action_key(src), json.loads((src / "meta" / "info.json").read_text())["fps"])
