"""``advtok export --format pi-fast``: the reference processor layout, read back two ways."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.fft import dct
from tokenizers import Tokenizer as HFTokenizer
from typer.testing import CliRunner

import advtok
from advtok.cli.app import app, main

GOLDEN = Path(__file__).resolve().parents[2] / "shared" / "golden" / "fast"
H, D = 10, 3


def _chunks(seed, n):
    """Smooth chunks already in [-1, 1], as the reference trainer expects its input."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, H)[None, :, None]
    x = np.sin(2 * np.pi * rng.uniform(0.2, 2, (n, 1, D)) * t + rng.uniform(0, 6.3, (n, 1, D)))
    return (x * rng.uniform(0.1, 1.0, (n, 1, D))).astype(np.float32)


def reference_encode(folder: Path, chunks: np.ndarray) -> list[list[int]]:
    """What the reference processor does with a saved folder: its config, its tokenizer.json, and
    per chunk ``chr(max(round(dct * scale) - min_token, 0))`` through the BPE."""
    cfg = json.loads((folder / "processor_config.json").read_text())
    bpe = HFTokenizer.from_file(str(folder / "tokenizer.json"))
    assert chunks.shape[1:] == (cfg["time_horizon"], cfg["action_dim"])
    coef = np.around(dct(chunks, axis=1, norm="ortho") * cfg["scale"])
    out = []
    for c in coef:
        text = "".join(map(chr, np.maximum(c.flatten() - cfg["min_token"], 0).astype(int)))
        out.append(bpe.encode(text).ids)
    return out


@pytest.fixture(scope="module")
def compat_dir(tmp_path_factory):
    tok = advtok.fit(_chunks(0, 600), scheme="fast", compat="pi-fast", vocab_size=400)
    return tok, tok.save(tmp_path_factory.mktemp("tok") / "compat")


def _ids(seqs):
    return [np.asarray(s).tolist() for s in seqs]


def test_export_round_trips_two_ways(compat_dir, tmp_path):
    tok, tokdir = compat_dir
    out = tmp_path / "pi"
    assert main(["export", "--format", "pi-fast", str(tokdir), str(out)]) == 0
    cfg = json.loads((out / "processor_config.json").read_text())
    assert {"action_dim", "min_token", "scale", "time_horizon", "vocab_size"} <= set(cfg)
    assert (cfg["action_dim"], cfg["time_horizon"], cfg["scale"]) == (D, H, 10.0)
    x = _chunks(0, 600)[::3]  # inside the fitted range: the reference vocab has no bytes for unseen codes
    expect = _ids(tok.encode(x))
    assert _ids(advtok.load(out).encode(x)) == expect
    assert reference_encode(out, x) == expect
    np.testing.assert_array_equal(advtok.load(out).decode(expect), tok.decode(expect))


@pytest.mark.parametrize("case", sorted(p.name for p in GOLDEN.glob("*")) if GOLDEN.is_dir() else [])
def test_export_of_a_reference_folder_keeps_the_golden_ids(case, tmp_path):
    """reference folder -> advtok.load -> save -> export: still the reference's own ids."""
    src = GOLDEN / case
    chunks = np.load(src / "chunks.npy")
    golden = json.loads((src / "tokens.json").read_text())
    golden = golden["tokens"] if isinstance(golden, dict) else golden
    tokdir = advtok.load(src / "tokenizer").save(tmp_path / "tok")
    out = tmp_path / "pi"
    assert main(["export", "--format", "pi-fast", str(tokdir), str(out)]) == 0
    n = min(len(golden), 300)
    assert reference_encode(out, chunks[:n]) == golden[:n]
    assert _ids(advtok.load(out).encode(chunks[:n])) == golden[:n]


def test_export_json_output_and_overwrite(compat_dir, tmp_path):
    _, tokdir = compat_dir
    out = tmp_path / "pi"
    runner = CliRunner()
    res = runner.invoke(app, ["export", "-f", "pi-fast", str(tokdir), str(out), "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    assert {"processor_config.json", "tokenizer.json", "processing_advtok_fast.py", "bpe_tokenizer",
            "advtok_export.json"} <= set(info["files"])
    assert info["normalization"] is None
    assert main(["export", "--format", "pi-fast", str(tokdir), str(out)]) == 1  # exists
    assert main(["export", "--format", "pi-fast", str(tokdir), str(out), "--overwrite"]) == 0


def test_textual_fast_exports_its_fast_code(tmp_path, qwen):
    x = _chunks(2, 400)
    tok = advtok.fit(x, scheme="textual-fast", compat="pi-fast", vocab_size=300, vlm_tokenizer=qwen)
    out = tmp_path / "pi"
    assert main(["export", "--format", "pi-fast", str(tok.save(tmp_path / "t")), str(out)]) == 0
    assert reference_encode(out, x[:50]) == _ids(tok.as_scheme("fast").encode(x[:50]))


def _error(capsys, argv):
    assert main(argv) == 1
    return capsys.readouterr().err


def test_what_cannot_be_exported_says_why(capsys, tmp_path):
    x = _chunks(3, 300)
    bins = advtok.fit(x, scheme="bins").save(tmp_path / "bins")
    err = _error(capsys, ["export", "--format", "pi-fast", str(bins), str(tmp_path / "o1")])
    assert "bins tokenizer" in err and "compat='pi-fast'" in err
    own = advtok.fit(x, scheme="fast", vocab_size=300).save(tmp_path / "own")
    err = _error(capsys, ["export", "--format", "pi-fast", str(own), str(tmp_path / "o2")])
    assert "advtok's own BPE" in err and "Refit" in err
    err = _error(capsys, ["export", "--format", "onnx", str(own), str(tmp_path / "o3")])
    assert "unknown export format 'onnx'" in err and "pi-fast" in err
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()


def test_export_has_help():
    res = CliRunner().invoke(app, ["export", "--help"], terminal_width=100)
    assert res.exit_code == 0 and "pi-fast" in res.output and "Example" in res.output
