"""``advtok report`` on numpy chunks: sweeps, the target, strict JSON, and errors a user can act on."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from advtok.errors import AdvtokError
from advtok.report import parse_sweep, report_chunks, to_json

SHARED = Path(__file__).resolve().parents[2] / "shared"
GOLDEN = SHARED / "golden" / "fast" / "so101-h16" / "chunks.npy"


@pytest.fixture(scope="module")
def chunks():
    if GOLDEN.is_file():
        return np.load(GOLDEN).astype(np.float64)
    # Smooth trajectories (slow sines with random phases) when the shared folder is absent.
    rng = np.random.default_rng(0)
    t = np.arange(16)[None, :, None] / 16
    return np.sin(2 * np.pi * rng.uniform(0.1, 0.5, size=(400, 1, 6)) * t + rng.uniform(0, 6.3, size=(400, 1, 6)))


def test_help_names_every_option():
    from typer.testing import CliRunner

    from advtok.cli.app import app

    res = CliRunner().invoke(app, ["report", "--help"], terminal_width=120)
    assert res.exit_code == 0
    for opt in ("--tokenizer", "--schemes", "--horizon", "--vlm-tokenizer", "--json", "--json-out", "--html", "--sweep",
                "--target-rmse", "--action-key"):
        assert opt in res.output


def test_sweep_traces_tokens_against_error_and_names_the_cheapest(chunks):
    r = report_chunks(chunks, schemes="bins,fast", sweeps=["scale=5,10,20,50", "bins=64,256,1024"],
                      target_rmse=0.01)
    fast, bins = r["sweeps"]
    assert [p["value"] for p in fast["points"]] == [5, 10, 20, 50]
    tokens = [p["tokens_mean"] for p in fast["points"]]
    rmse = [p["rmse"] for p in fast["points"]]
    assert tokens == sorted(tokens) and rmse == sorted(rmse, reverse=True)  # finer scale: more tokens, less error
    assert {p["tokens_mean"] for p in bins["points"]} == {chunks.shape[1] * chunks.shape[2]}
    # The named setting is the cheapest one that meets the target, computed here from the points.
    for sweep, target in zip((fast, bins), r["target"]["sweeps"]):
        ok = [p for p in sweep["points"] if p["rmse"] <= 0.01]
        if not ok:
            assert target["value"] is None
            continue
        best = min(ok, key=lambda p: (p["tokens_mean"], p["value"]))
        assert target["value"] == best["value"]
    # And the overall pick is the cheapest of every scored tokenizer and sweep setting that meets it.
    pool = [(s["tokens"]["mean"], s["name"]) for s in r["schemes"] if s["error"]["scaled"]["rmse"] <= 0.01]
    pool += [(p["tokens_mean"], f'{sw["scheme"]} {sw["param"]}={p["value"]}')
             for sw in r["sweeps"] for p in sw["points"] if p["rmse"] <= 0.01]
    assert r["target"]["cheapest_overall_tokens_mean"] == (min(pool)[0] if pool else None)
    # Scalar quantization bounds hold for what was scored.
    assert all(s["bound"]["out_of_bound"] == 0 for s in r["schemes"])


def test_json_is_strict_and_complete(chunks, tmp_path):
    r = report_chunks(chunks[:100], schemes="fast")
    text = to_json(r, tmp_path / "r.json")
    back = json.loads((tmp_path / "r.json").read_text())
    assert json.loads(text) == back
    s = back["schemes"][0]
    for key in ("tokens", "error", "worst_chunks", "clipping", "vocab", "decode_failures", "throughput", "bound"):
        assert key in s
    assert len(s["error"]["physical"]["per_dim"]["rmse"]) == chunks.shape[2]
    assert 0 < s["vocab"]["share_used"] <= 1 and s["vocab"]["entropy_bits"] > 0
    assert s["throughput"]["encode_chunks_per_s"] > 0
    assert all(math.isfinite(v) for v in s["error"]["normalized"]["per_dim"]["rmse"])


def test_npy_input_through_the_cli(chunks, tmp_path):
    from advtok.cli.app import main

    np.save(tmp_path / "c.npy", chunks[:120])
    rc = main(["report", str(tmp_path / "c.npy"), "--schemes", "bins", "--json-out", str(tmp_path / "r.json")])
    assert rc == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["n_chunks"] == 120 and r["schemes"][0]["tokens"]["mean"] == chunks.shape[1] * chunks.shape[2]


@pytest.mark.parametrize("text, words", [
    ("scale", "PARAM=V1,V2"),
    ("horizon=5,10", "cannot sweep 'horizon'"),
    ("bins=64,abc", "is not a number"),
    ("bins=1.5", "whole numbers"),
    ("vla0.scale=5", "has no sweepable parameter"),
])
def test_bad_sweeps_say_what_to_write(text, words):
    with pytest.raises(AdvtokError, match=words):
        parse_sweep(text)


def test_user_errors_are_one_line_and_exit_1(tmp_path, capsys):
    from advtok.cli.app import main

    np.save(tmp_path / "c.npy", np.zeros((4, 5, 2)))
    assert main(["report", str(tmp_path / "c.npy")]) == 1
    assert "nothing to report" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "c.npy"), "--schemes", "bins,fsat"]) == 1
    assert "unknown scheme 'fsat'" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing"), "--schemes", "bins"]) == 1
    assert "missing" in capsys.readouterr().err


def test_holdout_fits_on_some_chunks_and_scores_all_tokenizers_on_the_rest(chunks):
    import advtok

    given = advtok.fit(chunks, scheme="bins")
    r = report_chunks(chunks, tokenizers=[given], schemes="fast", sweeps=["scale=5,10"], holdout=0.25)
    n_scored = max(1, int(round(0.25 * len(chunks))))  # plain arrays: the last quarter is held out
    assert r["n_chunks"] == n_scored
    assert all(s["n_chunks"] == n_scored for s in r["schemes"])
    assert r["holdout"]["chunks_fitted"] == len(chunks) - n_scored
    assert "held-out" in " ".join(r["notes"])
    with pytest.raises(AdvtokError, match="--holdout"):
        report_chunks(chunks, schemes="fast", holdout=1.5)


@pytest.mark.parametrize("module", ["metrics", "sweep", "compare", "dataset", "check", "rows", "svg", "html", "table"])
def test_docstring_examples_run(module):
    import doctest
    import importlib
    import warnings

    mod = importlib.import_module(f"advtok.report.{module}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0
