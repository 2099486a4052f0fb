"""An exported pi-fast folder loads with transformers' AutoProcessor and lerobot's action step as
it is: advtok's processor module and auto_map are in it, the tokenizer sits in the 5.x
``bpe_tokenizer/`` layout (and at the root, for 4.x). Checked on every golden case: the ids are
the reference's, and the decodes are advtok's.

Needs transformers (and torch for lerobot's step); lerobot's processor package also needs draccus,
deepdiff, einops and pyserial (tests/install-heavy.sh). Without them the tests skip.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
import advtok  # noqa: E402
from _lerobot_common import run_here  # noqa: E402
from conftest import golden_cases, installed_or_skip, needs  # noqa: E402

# transformers is imported by the first test, not when this file is collected (see conftest.Deferred).
REASON = "transformers is not installed (tests/install-heavy.sh)"
installed_or_skip("transformers", reason=REASON)


@pytest.fixture(scope="module", autouse=True)
def _heavy():
    needs("transformers", reason=REASON)


CASES = golden_cases()
ADVTOK = Path(sys.executable).parent / "advtok"
N = 300  # golden chunks checked per case (all of a case's kinds of chunk are in its first few hundred)


def _golden(case: Path):
    chunks = np.load(case / "chunks.npy")
    tokens = json.loads((case / "tokens.json").read_text())
    tokens = tokens["tokens"] if isinstance(tokens, dict) else tokens
    return chunks[:N], tokens[:N]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Each golden reference folder, read by advtok, saved, and exported: the first through the console script,
    the others through its main in this process (the same command without a start-up's imports)."""
    root = tmp_path_factory.mktemp("export")
    out = {}
    for i, case in enumerate(CASES):
        tokdir = advtok.load(case / "tokenizer").save(root / f"tok-{case.name}")
        dst = root / case.name
        args = ["export", "--format", "pi-fast", str(tokdir), str(dst)]
        if i == 0:
            res = subprocess.run([str(ADVTOK), *args], capture_output=True, text=True, timeout=120)
            code, err = res.returncode, res.stderr
        else:
            code, _, err = run_here(*args)
        assert code == 0, err
        out[case.name] = dst
    return out


_FRESH = r"""
import json, sys, numpy as np, warnings
from transformers import AutoProcessor, logging
logging.set_verbosity_warning()
out = {}
for name, folder, chunks, corrupt in json.loads(sys.argv[1]):
    proc = AutoProcessor.from_pretrained(folder, trust_remote_code=True)
    x = np.load(chunks)
    ids = proc(x)
    dec = proc.decode(ids)
    bad = [c["ids"] for c in json.loads(open(corrupt).read())]
    _, valid = proc.decode(bad, on_error="mask")
    np.save(folder + "-decoded.npy", dec)
    out[name] = {"class": type(proc).__name__, "ids": ids, "corrupt_valid": valid.tolist(),
                 "H": proc.time_horizon, "D": proc.action_dim}
print(json.dumps(out))
"""


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_autoprocessor_loads_the_export_offline_and_gives_the_reference_ids(exported, tmp_path):
    """In a fresh process with the hub switched off: nothing but the folder itself is used."""
    jobs = []
    for case in CASES:
        chunks, _ = _golden(case)
        np.save(tmp_path / f"{case.name}.npy", chunks)
        jobs.append([case.name, str(exported[case.name]), str(tmp_path / f"{case.name}.npy"),
                     str(case / "corrupt.json")])
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_MODULES_CACHE=str(tmp_path / "modules"))
    res = subprocess.run([sys.executable, "-c", _FRESH, json.dumps(jobs)], capture_output=True, text=True,
                         timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "deprecated" not in res.stderr.lower(), res.stderr[-3000:]  # no root-folder fallback
    got = json.loads(res.stdout.strip().splitlines()[-1])
    for case in CASES:
        chunks, golden = _golden(case)
        tok = advtok.load(case / "tokenizer")
        r = got[case.name]
        assert r["class"] == "UniversalActionProcessor" and (r["H"], r["D"]) == chunks.shape[1:]
        assert r["ids"] == golden
        decoded = np.load(str(exported[case.name]) + "-decoded.npy")
        np.testing.assert_allclose(decoded, tok.decode(golden), rtol=0, atol=1e-9)
        bad = [c["ids"] for c in json.loads((case / "corrupt.json").read_text())]
        assert r["corrupt_valid"] == tok.decode(bad, on_error="mask")[1].tolist()


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_export_layout_and_advtok_reads_it_back(exported):
    for case in CASES:
        dst = exported[case.name]
        cfg = json.loads((dst / "processor_config.json").read_text())
        assert cfg["auto_map"] == {"AutoProcessor": "processing_advtok_fast.UniversalActionProcessor"}
        for f in ("processing_advtok_fast.py", "tokenizer.json", "tokenizer_config.json",
                  "bpe_tokenizer/tokenizer.json", "bpe_tokenizer/tokenizer_config.json"):
            assert (dst / f).is_file(), f
        assert not json.loads((dst / "tokenizer_config.json").read_text())["clean_up_tokenization_spaces"]
        chunks, golden = _golden(case)
        assert [a.tolist() for a in advtok.load(dst).encode(chunks)] == golden


def test_the_shipped_module_needs_no_advtok():
    src = (Path(advtok.__file__).parent / "processing_advtok_fast.py").read_text()
    imports = [ln.split()[1] for ln in src.splitlines() if ln.startswith(("import ", "from "))]
    assert {m.split(".")[0] for m in imports} <= {"__future__", "numpy", "scipy", "tokenizers", "transformers"}


@pytest.fixture(scope="module")
def processor(exported):
    from transformers import AutoProcessor

    name = CASES[0].name
    return AutoProcessor.from_pretrained(str(exported[name]), trust_remote_code=True), CASES[0]


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_processor_save_pretrained_round_trips(processor, tmp_path):
    from transformers import AutoProcessor

    proc, case = processor
    chunks, golden = _golden(case)
    proc.decode(golden[:3])  # the decode table it caches must not leak into the saved config
    proc.save_pretrained(str(tmp_path / "saved"))
    again = AutoProcessor.from_pretrained(str(tmp_path / "saved"), trust_remote_code=True)
    assert (again.time_horizon, again.action_dim) == chunks.shape[1:]
    assert again(chunks) == golden
    assert [a.tolist() for a in advtok.load(tmp_path / "saved").encode(chunks)] == golden


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_processor_fit_is_the_reference_trainer(processor):
    """fit on the same chunks gives advtok's compat vocabulary, hence the same ids."""
    proc, case = processor
    chunks = np.load(case / "chunks.npy")[:400]
    fitted = type(proc).fit(chunks, vocab_size=300)
    tok = advtok.fit(chunks, scheme="fast", compat="pi-fast", vocab_size=300)
    assert fitted.min_token == tok.code.min_token
    assert fitted(chunks) == [a.tolist() for a in tok.encode(chunks)]


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_processor_refuses_what_the_reference_gets_wrong(processor):
    proc, case = processor
    chunks, golden = _golden(case)
    with pytest.raises(ValueError, match="cannot represent|no character"):
        proc(chunks[:4] * 8.0)  # far outside [-1, 1]: the reference drops values silently or crashes
    x = chunks[:2].copy()
    x[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="chunk 1"):
        proc(x)
    with pytest.raises(ValueError, match="time_horizon"):
        proc(chunks[:2, :-1])
    with pytest.raises(ValueError, match="chunk 1 is not a valid FAST code"):
        proc.decode([golden[0], golden[1][:-1] or [10**6]])
    dec, valid = proc.decode([golden[0], [10**6]], on_error="mask")
    assert valid.tolist() == [True, False] and np.isnan(dec[1]).all() and np.isfinite(dec[0]).all()


def _qwen_folder(tmp_path, qwen):
    """A local stand-in for lerobot's hub PaliGemma tokenizer: the offline Qwen2.5 vocabulary, with a BOS."""
    from transformers import PreTrainedTokenizerFast

    tok = PreTrainedTokenizerFast(tokenizer_object=qwen.tokenizer, bos_token="<|im_start|>", eos_token="<|endoftext|>")
    tok.save_pretrained(str(tmp_path / "vlm"))
    return tmp_path / "vlm"


@pytest.mark.skipif(not CASES, reason="../shared/golden is absent")
def test_lerobot_action_step_loads_the_export_and_gives_advtoks_ids(exported, tmp_path, qwen):
    torch = pytest.importorskip("torch")
    try:
        from lerobot.processor.tokenizer_processor import ActionTokenizerProcessorStep
    except Exception as exc:
        pytest.skip(f"lerobot's processor package cannot be imported ({type(exc).__name__}: {exc}); "
                    "run: bash tests/install-heavy.sh")
    vlm = _qwen_folder(tmp_path, qwen)
    for case in CASES:
        step = ActionTokenizerProcessorStep(action_tokenizer_name=str(exported[case.name]),
                                            paligemma_tokenizer_name=str(vlm), max_action_tokens=512)
        assert type(step.action_tokenizer).__name__ == "UniversalActionProcessor"
        chunks, golden = _golden(case)
        tokens, mask = step._tokenize_action(torch.from_numpy(chunks[:40]))
        pre, suf = [qwen.encode("<|im_start|>")[0], *qwen.encode("Action: ")], [*qwen.encode("|"), qwen.eos_id]
        V = step._paligemma_tokenizer.vocab_size  # lerobot maps FAST id t to V - 1 - 128 - t
        for row, m, ids in zip(tokens.tolist(), mask.tolist(), golden[:40]):
            n = sum(m)
            expect = pre + [V - 1 - 128 - t for t in ids] + suf
            assert row[:n] == expect
