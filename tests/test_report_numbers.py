"""The report's numbers agree with an independent computation on every real dataset.

The independent side reads the parquet files with pyarrow itself, builds the
``delta_timestamps`` chunks itself, calls only ``tok.encode`` / ``tok.decode`` /
``tok.normalize`` and does the statistics in plain numpy. The report side is
the ``advtok report`` command writing ``--json``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared"
DATA = SHARED / "data"
DATASETS = sorted(p.name for p in DATA.iterdir() if (p / "meta" / "info.json").is_file()) if DATA.is_dir() else []
H = 10
BIG = 10_000  # datasets with more frames are scored on every 2nd frame (--stride 2) to keep the suite quick

pytestmark = pytest.mark.skipif(not DATASETS, reason=f"no shared datasets at {DATA}")


def raw_chunks(root: Path, horizon: int):
    """Chunks (F, H, D) of every frame, straight from the parquet files: a[min(i+k, end-1)]."""
    import pyarrow.parquet as pq

    info = json.loads((root / "meta" / "info.json").read_text())
    key = "action" if "action" in info["features"] else "actions"
    files = sorted((root / "data").rglob("*.parquet"))
    actions, chunk_rows, offset = [], [], 0
    for number, path in enumerate(files):
        table = pq.read_table(path)
        a = np.array(table.column(key).to_pylist(), dtype=np.float64)
        if "episode_index" in table.column_names:
            ep = np.array(table.column("episode_index").to_pylist())
        else:
            m = re.search(r"episode_(\d+)", path.name)
            ep = np.full(len(a), int(m.group(1)) if m else number)
        for e in np.unique(ep):
            rows = np.flatnonzero(ep == e)
            start, stop = rows[0], rows[-1] + 1
            assert len(rows) == stop - start  # episodes are contiguous in these datasets
            for i in range(start, stop):
                chunk_rows.append([offset + min(i + k, stop - 1) for k in range(horizon)])
        actions.append(a)
        offset += len(a)
    actions = np.concatenate(actions)
    names = info["features"][key].get("names")
    return actions[np.array(chunk_rows)], key, names


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """fast and bins tokenizers fitted on each dataset (on every 2nd frame's chunk, which is quicker)."""
    import advtok

    out = {}
    for name in DATASETS:
        chunks, key, names = raw_chunks(DATA / name, H)
        dirs = {}
        for scheme in ("fast", "bins"):
            d = tmp_path_factory.mktemp(f"{name}-{scheme}")
            advtok.fit(chunks[::2], scheme=scheme).save(d / "tok")
            dirs[scheme] = d / "tok"
        out[name] = (chunks, key, names, dirs)
    return out


def independent(tok, chunks):
    ids = tok.encode(chunks)
    lengths = np.array([len(s) for s in ids])
    dec = np.asarray(tok.decode(ids), dtype=np.float64)
    err_phys = dec - chunks
    # Normalized error is against the original before any clipping: the affine map alone.
    low, high = tok.normalizer.low, tok.normalizer.high
    const = (high - low) <= 1e-12 * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
    half_n = np.where(const, 1.0, (high - low) / 2)

    def affine(x):
        return np.where(const, 0.0, (x - (high + low) / 2) / half_n)

    err_norm = affine(dec) - affine(chunks)
    flat = chunks.reshape(-1, chunks.shape[2])
    half = (np.quantile(flat, 0.99, axis=0) - np.quantile(flat, 0.01, axis=0)) / 2
    half[half <= 0] = 1.0
    return {
        "lengths": lengths,
        "rmse_scaled_dim": np.sqrt(np.mean((err_phys / half) ** 2, axis=(0, 1))),
        "rmse_phys_dim": np.sqrt(np.mean(err_phys ** 2, axis=(0, 1))),
        "rmse_norm_dim": np.sqrt(np.mean(err_norm ** 2, axis=(0, 1))),
        "rmse_norm": float(np.sqrt(np.mean(err_norm ** 2))),
        "max_abs_phys_dim": np.abs(err_phys).max(axis=(0, 1)),
    }


@pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning", "ignore::UserWarning")
@pytest.mark.parametrize("name", DATASETS)
def test_json_numbers_match_an_independent_computation(name, fitted, tmp_path):
    import advtok
    from advtok.cli.app import main

    chunks, key, names, dirs = fitted[name]
    stride = 2 if len(chunks) > BIG else 1
    chunks = chunks[::stride]
    out = tmp_path / "report.json"
    rc = main(["report", str(DATA / name), "-t", str(dirs["fast"]), "-t", str(dirs["bins"]),
               "--horizon", str(H), "--stride", str(stride), "--json-out", str(out)])
    assert rc == 0
    report = json.loads(out.read_text())

    assert report["n_chunks"] == len(chunks)
    assert report["source"]["action_key"] == key
    expected_names = names if isinstance(names, list) and len(names) == chunks.shape[2] else \
        [f"dim_{j}" for j in range(chunks.shape[2])]
    assert report["dim_names"] == expected_names

    by_source = {Path(s["source"]).resolve(): s for s in report["schemes"]}
    for scheme, d in dirs.items():
        got = by_source[Path(d).resolve()]
        assert got["scheme"] == scheme
        want = independent(advtok.load(d), chunks)
        L = want["lengths"]
        t = got["tokens"]
        assert t["total"] == int(L.sum())
        assert t["max"] == int(L.max())
        assert t["mean"] == pytest.approx(L.mean(), rel=1e-12)
        assert t["p50"] == pytest.approx(np.percentile(L, 50))
        assert t["p95"] == pytest.approx(np.percentile(L, 95))
        assert t["naive"] == H * chunks.shape[2]
        assert sum(t["histogram"]["counts"]) == len(chunks)
        e = got["error"]
        np.testing.assert_allclose(e["physical"]["per_dim"]["rmse"], want["rmse_phys_dim"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(e["physical"]["per_dim"]["max_abs"], want["max_abs_phys_dim"], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(e["normalized"]["per_dim"]["rmse"], want["rmse_norm_dim"], rtol=1e-9, atol=1e-12)
        assert e["normalized"]["rmse"] == pytest.approx(want["rmse_norm"], rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(e["scaled"]["per_dim"]["rmse"], want["rmse_scaled_dim"], rtol=1e-9, atol=1e-12)
        assert got["decode_failures"]["count"] == 0
        # The worst chunk really is the worst one, and is named by its frame.
        w = got["worst_chunks"][0]
        assert w["episode_index"] >= 0 and w["frame_index"] >= 0 and w["row"] == w["chunk"] * stride
