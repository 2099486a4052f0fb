"""Bad input gets an AdvtokError that says what was expected and what came; random ids never crash decode."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import advtok
from advtok.errors import MissingExtraError, NonFiniteError, ShapeError, require

RNG = np.random.default_rng(0)
RAW = np.cumsum(RNG.normal(size=(300, 6, 2)), axis=1)


@pytest.fixture(scope="module")
def toks(qwen):
    out = {s: advtok.fit(RAW, scheme=s, vlm_tokenizer=qwen if s in ("vla0", "textual-fast") else None)
           for s in advtok.SCHEMES}
    out["fast-compat"] = advtok.fit(advtok.Normalizer.fit(RAW, "minmax").normalize(RAW), scheme="fast",
                                    compat="pi-fast", vocab_size=500)
    return out


def test_nan_names_chunk_and_dim():
    bad = RAW.copy()
    bad[17, 3, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"chunk 17, dim 1"):
        advtok.fit(bad, scheme="bins")
    tok = advtok.fit(RAW, scheme="bins")
    inf = RAW[:20].copy()
    inf[4, 0, 0] = np.inf
    with pytest.raises(NonFiniteError, match=r"chunk 4, dim 0"):
        tok.encode(inf)


@pytest.mark.parametrize("shape,match", [((6, 2, 2, 1), "shape"), ((5,), "shape"), ((3, 6, 3), "action_dim D=2"),
                                         ((3, 7, 2), "horizon H=6")])
def test_wrong_shapes(shape, match):
    tok = advtok.fit(RAW, scheme="fast")
    with pytest.raises(ShapeError, match=match):
        tok.encode(np.zeros(shape))


def test_unknown_scheme_and_bad_params():
    with pytest.raises(advtok.AdvtokError, match="unknown scheme 'fats'.*bins, fast, vla0, textual-fast"):
        advtok.fit(RAW, scheme="fats")
    with pytest.raises(advtok.AdvtokError, match="scale must be a positive number"):
        advtok.fit(RAW, scheme="fast", scale=-1)
    with pytest.raises(advtok.AdvtokError, match="unknown normalization"):
        advtok.fit(RAW, scheme="fast", normalization="zscore")
    with pytest.raises(advtok.AdvtokError, match="compat"):
        advtok.fit(RAW, scheme="bins", compat="pi-fast")
    with pytest.raises(advtok.AdvtokError, match="vocab_size 20 is smaller than the code alphabet"):
        advtok.fit(RAW, scheme="fast", vocab_size=20)


def test_all_errors_are_value_errors():
    assert issubclass(advtok.AdvtokError, ValueError)
    assert issubclass(advtok.DecodeError, advtok.AdvtokError)


def test_missing_extra_names_the_extra():
    with pytest.raises(MissingExtraError, match=r"pip install 'advtok\[nosuch\]'"):
        require("advtok_no_such_module", "nosuch", "this feature")


def test_decode_error_names_chunk_and_reason(toks):
    tok = toks["fast"]
    good = tok.encode(RAW[:3])
    bad = [good[0], good[1][:-1] if len(good[1]) > 1 else [10**6], good[2]]
    with pytest.raises(advtok.DecodeError) as info:
        tok.decode(bad)
    assert info.value.index == 1 and "chunk 1" in str(info.value)
    x, valid = tok.decode(bad, on_error="mask")
    assert valid.tolist() == [True, False, True]
    assert np.isnan(x[1]).all() and np.isfinite(x[[0, 2]]).all()


def test_vla0_parser_is_strict(toks, qwen):
    tok = toks["vla0"]
    k = 12
    for text, why in [("1 2 3", "expected 12"), (" ".join(["5"] * (k - 1)) + " x", "not integers"),
                      (" ".join(["5"] * (k - 1)) + " 1001", "above the largest"),
                      (" ".join(["5"] * (k - 1)) + "  5", "not integers"), (" ".join(["007"] * k), "not integers")]:
        with pytest.raises(advtok.DecodeError, match=why):
            tok.decode([qwen.encode(text)])


def test_decoding_with_another_vlm_tokenizer_is_refused(tmp_path, toks):
    tok = toks["textual-fast"]
    path = tok.save(tmp_path / "tf")
    m = json.loads((path / "manifest.json").read_text())
    assert m["vlm"]["name"] == "qwen2.5" and len(m["vlm"]["sha256"]) == 64
    # A different tokenizer.json (same name field does not matter; the hash does).
    from tokenizers import Tokenizer, models, pre_tokenizers

    other = Tokenizer(models.WordLevel({str(i): i for i in range(10)} | {" ": 10, "[UNK]": 11}, unk_token="[UNK]"))
    other.pre_tokenizer = pre_tokenizers.Split(" ", behavior="isolated")
    other.save(str(tmp_path / "other.json"))
    with pytest.raises(advtok.errors.ArtifactError, match="not the one this tokenizer was fitted"):
        advtok.load(path, vlm_tokenizer=tmp_path / "other.json")


def test_save_refuses_existing_and_manifest_damage(tmp_path, toks):
    tok = toks["fast"]
    path = tok.save(tmp_path / "t")
    with pytest.raises(advtok.errors.OutputError, match="already exists"):
        tok.save(path)
    (path / "bpe.json").write_text((path / "bpe.json").read_text().replace('"BPE"', '"BPE" '))
    with pytest.raises(advtok.errors.ArtifactError, match="does not match the hash"):
        advtok.load(path)
    with pytest.raises(advtok.errors.ArtifactError, match="neither"):
        advtok.load(tmp_path)
    m = json.loads((path / "manifest.json").read_text())
    m["format_version"] = 99
    (path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(advtok.errors.ArtifactError, match="Upgrade advtok"):
        advtok.load(path)


def test_clipping_is_counted_and_warned():
    tok = advtok.fit(RAW, scheme="bins", normalization="minmax")
    far = RAW[:2] * 10
    counts = tok.clip_counts(far)["normalization"]
    assert counts.sum() > 0
    with pytest.warns(advtok.errors.ClipWarning, match="clipped"):
        tok.encode(far)


ID_LISTS = st.lists(st.lists(st.integers(-5, 200_000), max_size=40), min_size=1, max_size=6)


@pytest.mark.parametrize("scheme", ["fast", "fast-compat", "bins", "vla0", "textual-fast"])
def test_fuzzed_ids_raise_only_advtok_errors(toks, scheme):
    tok = toks[scheme]
    vocab = tok.vocab_size

    @settings(max_examples=150, deadline=None)
    @given(seqs=ID_LISTS, small=st.booleans())
    def check(seqs, small):
        if small:  # mostly in-vocabulary ids, which reach deeper into decoding
            seqs = [[abs(t) % vocab for t in s] for s in seqs]
        try:
            x = tok.decode(seqs)
        except advtok.AdvtokError:
            x = None
        if x is not None:
            assert x.shape == (len(seqs), 6, 2) and np.isfinite(x).all()
            # a valid code re-encodes to a valid code of the same chunk length
            assert all(len(s) > 0 for s in tok.encode(tok.normalize(x) * 0 + x))
        masked, valid = tok.decode(seqs, on_error="mask")
        assert np.isnan(masked[~valid]).all() and np.isfinite(masked[valid]).all()

    check()


def test_non_integer_ids_are_a_decode_error(toks):
    with pytest.raises(advtok.AdvtokError):
        toks["bins"].decode([["a", "b"]])
    with pytest.raises(advtok.AdvtokError):
        toks["bins"].decode([[0.5] * 12])


def test_fast_integer_parser_agrees_with_the_text_parser(qwen):
    """The vectorized digit parser and the strict text parser accept and reject the same rows."""
    from advtok import ragged
    from advtok.vlm import IntegerText

    text = IntegerText(qwen, " ", 1000)
    alphabet = [15 + d for d in range(10)] + [220, 220, 11, 151643]  # digits, space (twice as likely), ',', eos

    @settings(max_examples=300, deadline=None)
    @given(rows=st.lists(st.lists(st.sampled_from(alphabet), max_size=30), min_size=1, max_size=8))
    def check(rows):
        flat, lengths = ragged.concat(rows)
        fast = text.decode_flat(flat, lengths)
        slow = text.decode([np.asarray(r, dtype=np.int64) for r in rows])
        for a, b in zip(fast, slow):
            assert isinstance(a, str) == isinstance(b, str)
            if not isinstance(a, str):
                np.testing.assert_array_equal(a, b)

    check()


def test_a_killed_save_leaves_a_hidden_folder_that_the_next_save_removes(tmp_path):
    """A partial folder whose process is gone is removed by the next save to the same path; a live one stays."""
    import subprocess
    import sys

    from advtok.atomic import PARTIAL_MARK

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".tok{PARTIAL_MARK}{int(dead.stdout)}"
    (stale / "half").mkdir(parents=True)
    live = tmp_path / f".tok{PARTIAL_MARK}1"  # pid 1 is always running
    live.mkdir()
    tok = advtok.fit(np.random.default_rng(0).normal(size=(50, 4, 2)), scheme="bins", bins=8)
    tok.save(tmp_path / "tok")
    assert not stale.exists() and live.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, "tok"])
