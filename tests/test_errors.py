"""Bad input gets an AdvtokError that says what was expected and what came; random ids never crash decode."""

from __future__ import annotations

import json
from pathlib import Path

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


@pytest.mark.parametrize("scheme", ["fast", "textual-fast", "fast-compat", "bins", "vla0"])
def test_an_out_of_range_id_after_a_full_chunk_is_a_decode_error(toks, scheme):
    """A row that overflows K values and then holds an id past the vocabulary used to crash (IndexError)
    while its reason was written."""
    tok = toks[scheme]
    ids = tok.encode(RAW[:2])
    for extra in ([tok.vocab_size + 3], [-4], [int(ids[0][0]), tok.vocab_size]):
        bad = [np.concatenate([ids[0], ids[0], extra]), ids[1]]
        with pytest.raises(advtok.DecodeError) as info:
            tok.decode(bad)
        assert info.value.index == 0
        _, valid = tok.decode(bad, on_error="mask")
        assert valid.tolist() == [False, True]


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


# -- issue 10: every bad input is an AdvtokError ------------------------------------------------
def _digit_merging_tokenizers(tmp_path):
    """Offline tokenizer.json files whose digits merge ("12" is one token), in the GPT-2 byte-level and
    the Llama (SentencePiece-style metaspace) families, trained with HF tokenizers on digit text."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    rng = np.random.default_rng(3)
    corpus = [" ".join(map(str, rng.integers(0, 1001, size=20))) for _ in range(300)] + ["12 12 7 12 120 12"] * 50
    gpt2 = Tokenizer(models.BPE())
    gpt2.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    gpt2.decoder = decoders.ByteLevel()
    gpt2.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=400, special_tokens=["<|endoftext|>"], show_progress=False,
                                                         initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    llama = Tokenizer(models.BPE(unk_token="<unk>", fuse_unk=True, byte_fallback=True))
    llama.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="first")
    llama.decoder = decoders.Sequence([decoders.Replace("\u2581", " "), decoders.ByteFallback(), decoders.Fuse(),
                                       decoders.Strip(" ", 1, 0)])
    llama.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=300, show_progress=False,
                                                           special_tokens=["<unk>", "<s>", "</s>"]))
    out = {}
    for name, tok in (("gpt2", gpt2), ("llama", llama)):
        assert "12" in [t.lstrip("\u0120\u2581") for t in tok.encode("12 7 120").tokens], tok.encode("12 7 120").tokens
        tok.save(str(tmp_path / f"{name}.json"))
        out[name] = tmp_path / f"{name}.json"
    return out


@pytest.mark.filterwarnings("ignore::advtok.errors.ClipWarning")
@pytest.mark.parametrize("scheme", ["vla0", "textual-fast"])
def test_vlm_tokenizers_whose_digits_merge_decode_from_the_first_call(tmp_path, scheme):
    """The first decode used to crash (AttributeError in decode_flat); it must round-trip, like every later one."""
    for name, path in _digit_merging_tokenizers(tmp_path).items():
        tok = advtok.fit(RAW, scheme=scheme, vlm_tokenizer=path, **({"vocab_size": 300} if scheme != "vla0" else {}))
        ids = tok.encode(RAW[:40])
        assert any(len(tok.vlm.tokenizer.id_to_token(int(i)).strip("\u0120\u2581")) > 1 for s in ids for i in s)
        first = tok.decode(ids)
        err = tok.normalize(first) - tok.normalize(RAW[:40])
        if scheme == "vla0":
            assert np.abs(err).max() <= tok.bound["value"] + 1e-12, name
        else:
            assert np.sqrt((err ** 2).sum(axis=(1, 2))).max() <= tok.bound["value"] + 1e-12, name
        # No call changes what the next one gives: the same ids decode the same, here and after a reload.
        np.testing.assert_array_equal(tok.decode(ids), first)
        again = advtok.load(tok.save(tmp_path / f"{scheme}-{name}"), vlm_tokenizer=path)
        np.testing.assert_array_equal(again.decode(ids), first)
        bad = [s[:-1] for s in ids[:3]] + ids[3:6]
        _, valid = again.decode(bad, on_error="mask")
        assert valid[3:].all()


def test_vla0_with_fewer_than_ten_codes_decodes_from_the_first_call(qwen):
    tok = advtok.fit(RAW, scheme="vla0", vla0_max=5, vlm_tokenizer=qwen)
    ids = tok.encode(RAW[:10])
    assert np.abs(tok.normalize(tok.decode(ids)) - tok.normalize(RAW[:10])).max() <= 1 / 5 + 1e-12


def _edited(tmp_path, tok, edit, name="t"):
    path = tok.save(tmp_path / name)
    m = json.loads((path / "manifest.json").read_text())
    edit(m)
    (path / "manifest.json").write_text(json.dumps(m))
    return path


@pytest.mark.parametrize("field,edit", [
    ("params.scale", lambda m: m["params"].update(scale=0)),
    ("alphabet_size", lambda m: m["params"].update(alphabet_size=3)),
    ("normalization low must not exceed high", lambda m: m["normalization"].update(low=[5.0, 5.0], high=[1.0, 6.0])),
    ("normalization low of dim 1", lambda m: m["normalization"]["low"].__setitem__(1, float("nan"))),
    ("normalization high of dim 0", lambda m: m["normalization"]["high"].__setitem__(0, float("inf"))),
    ("format_version", lambda m: m.update(format_version=0)),
    ("format_version", lambda m: m.update(format_version=-1)),
    ("format_version", lambda m: m.update(format_version=True)),
    ("horizon", lambda m: m.update(horizon=True)),
    ("action_dim", lambda m: m.update(action_dim=3)),  # disagrees with the normalization's 2 dims
    ("params.min_token", lambda m: m["params"].pop("min_token")),
    ("params", lambda m: m.update(params=[1, 2])),
    ("scheme", lambda m: m.update(scheme=None)),
    ("files must list bpe.json", lambda m: m.update(files={})),
    ("files.bpe.json", lambda m: m["files"].update({"bpe.json": 12})),
    ("params.tail_end", lambda m: m["params"].update(tail_end=5)),
])
def test_invalid_manifest_values_name_the_file_and_the_field(tmp_path, toks, field, edit):
    path = _edited(tmp_path, toks["fast"], edit)
    with pytest.raises(advtok.errors.ArtifactError) as info:
        advtok.load(path)
    assert str(path / "manifest.json") in str(info.value) and field in str(info.value), str(info.value)


def test_damaged_bpe_json_and_reference_folders_are_artifact_errors(tmp_path, toks):
    import hashlib

    path = toks["fast"].save(tmp_path / "t")
    (path / "bpe.json").write_text('{"model": ')
    m = json.loads((path / "manifest.json").read_text())
    m["files"]["bpe.json"] = hashlib.sha256((path / "bpe.json").read_bytes()).hexdigest()
    (path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(advtok.errors.ArtifactError, match=r"bpe\.json is not a readable tokenizers JSON"):
        advtok.load(path)  # used to be a bare Exception naming no path
    from advtok.export import export_reference

    ref = export_reference(toks["fast-compat"], tmp_path / "ref")
    cfg = json.loads((ref / "processor_config.json").read_text())
    for key, value in (("scale", "10"), ("min_token", None), ("time_horizon", 0), ("action_dim", True)):
        (ref / "processor_config.json").write_text(json.dumps({**cfg, key: value}))
        with pytest.raises(advtok.errors.ArtifactError, match=rf"processor_config\.json: {key}"):
            advtok.load(ref)
    (ref / "processor_config.json").write_text(json.dumps(cfg))
    (ref / "tokenizer.json").write_text("[1, 2")
    with pytest.raises(advtok.errors.ArtifactError, match=r"tokenizer\.json is not a readable"):
        advtok.load(ref)


def test_finite_input_that_overflows_is_an_error_not_nan():
    """1.7e308 is finite; what it becomes (inf DCT coefficients, int64 garbage) must not pass as tokens."""
    unit = advtok.Normalizer.fit(RAW, "minmax").normalize(RAW)
    huge = np.full((2, 6, 2), 1.7e308)
    huge[0, ::2] = -1.7e308
    for tok in (advtok.fit(unit, scheme="fast", normalization=None),
                advtok.fit(unit, scheme="fast", compat="pi-fast", vocab_size=300)):
        with pytest.raises(NonFiniteError, match="chunk 0"):
            tok.encode(huge)
    with pytest.raises(NonFiniteError, match="32-bit"):  # compat has no upper clip: codes past int32 would wrap
        tok.encode(np.full((1, 6, 2), 1e15))
    for mode in ("quantile", "minmax", "meanstd"):  # statistics whose span is not a float
        with pytest.raises(NonFiniteError, match="normalization"):
            advtok.fit(np.tanh(RAW) * 1.7e308, scheme="bins", normalization=mode)
    with pytest.raises(NonFiniteError):
        advtok.fit(huge, scheme="fast", normalization=None)
    for scheme in ("bins", "vla0"):  # out of [-1, 1] without normalization: clipped, and said so
        tok = advtok.fit(unit, scheme=scheme, normalization=None)
        with pytest.warns(advtok.errors.ClipWarning, match="4 quantized values"):
            ids = tok.encode(np.clip(unit[:2], -0.5, 0.5) + np.eye(6, 2)[None] * np.array([[1e300], [-3.0]])[:, :, None])
        assert np.isfinite(tok.decode(ids)).all()


def test_a_valid_code_that_decodes_beyond_the_float_range_is_invalid(tmp_path, toks):
    path = _edited(tmp_path, toks["fast"], lambda m: m["params"].update(scale=5e-324))
    tok = advtok.load(path)
    ids = toks["fast"].encode(RAW[:3])
    with pytest.raises(advtok.DecodeError, match="beyond the float range"):
        tok.decode(ids)
    x, valid = tok.decode(ids, on_error="mask")
    assert not valid.any() and np.isnan(x).all()


@pytest.mark.parametrize("kwargs,name", [({"horizon": 0}, "horizon"), ({"horizon": -1}, "horizon"),
                                         ({"horizon": True}, "horizon"), ({"horizon": 2.5}, "horizon"),
                                         ({"horizon": "6"}, "horizon"), ({"action_dim": 0}, "action_dim"),
                                         ({"horizon": 10**5, "action_dim": 10**5}, "values per chunk")])
def test_decode_shape_arguments_are_checked(toks, kwargs, name):
    with pytest.raises(advtok.AdvtokError, match=name):
        toks["bins"].decode(toks["bins"].encode(RAW[:2]), **kwargs)


def test_other_public_arguments_are_checked(toks):
    tok = toks["fast"]
    for kwargs, name in (({"length": -1}, "length"), ({"length": 2.5}, "length"), ({"length": True}, "length"),
                         ({"pad_id": "x"}, "pad_id"), ({"pad_id": 2**40}, "pad_id")):
        with pytest.raises(advtok.AdvtokError, match=name):
            tok.encode_padded(RAW[:2], **kwargs)
    for kwargs, name in (({"scheme": "bins", "tail_end": 5}, "tail_end"), ({"scheme": "bins", "tail_end": True}, "tail_end"),
                         ({"scheme": "bins", "bins": True}, "bins"), ({"scheme": "vla0", "vla0_max": 10**9}, "vla0_max"),
                         ({"scheme": "fast", "scale": float("nan")}, "scale"), ({"scheme": "fast", "scale": True}, "scale")):
        with pytest.raises(advtok.AdvtokError, match=name):
            advtok.fit(RAW, **kwargs)
    with pytest.raises(advtok.AdvtokError, match="low must not exceed high"):
        advtok.Normalizer("minmax", np.array([1.0]), np.array([0.0]))
    for kwargs, name in (({"scheme": "bins", "names": 5}, "names"), ({"scheme": "bins", "names": [1, 2]}, "names"),
                         ({"scheme": "vla0", "separator": 5}, "separator")):
        with pytest.raises(advtok.AdvtokError, match=name):
            advtok.fit(RAW, **kwargs)
    ids, lengths = toks["bins"].encode_padded(RAW[:2])
    for a, b in ((ids.astype(float), lengths), (ids, lengths.astype(float)), (ids, ["a", "b"])):
        with pytest.raises(advtok.AdvtokError, match="integer arrays"):  # used to truncate floats silently
            toks["bins"].decode(a, lengths=b)


def test_bad_dataset_metadata_and_horizons_are_dataset_errors(tmp_path):
    import shutil

    pytest.importorskip("pyarrow")
    from advtok.lerobot import open_dataset
    from advtok.lerobot.chunks import horizon_steps

    src = Path(__file__).resolve().parents[1] / "fixtures" / "tiny-lerobot"
    for features in ([1, 2], "action", {"action": [6]}, {"action": {"dtype": "float32", "shape": 6}}):
        ds = tmp_path / "ds"
        shutil.rmtree(ds, ignore_errors=True)
        shutil.copytree(src, ds)
        info = json.loads((ds / "meta" / "info.json").read_text())
        (ds / "meta" / "info.json").write_text(json.dumps({**info, "features": features}))
        with pytest.raises(advtok.errors.DatasetError, match="features"):
            open_dataset(ds)
    for seconds in (float("nan"), float("inf"), -1.0, 1e300):
        with pytest.raises(advtok.AdvtokError, match="horizon-seconds"):
            horizon_steps(horizon_seconds=seconds, fps=30)


@pytest.mark.parametrize("case", ["horizon-nan", "horizon-inf", "features-list"])
def test_bad_horizons_and_metadata_are_one_red_line_through_the_console_script(tmp_path, case):
    import shutil
    import subprocess
    import sys

    pytest.importorskip("pyarrow")
    ds = tmp_path / "ds"
    shutil.copytree(Path(__file__).resolve().parents[1] / "fixtures" / "tiny-lerobot", ds)
    args = ["fit-bpe", str(ds), "--out", str(tmp_path / "tok"), "--scheme", "bins"]
    if case == "features-list":
        info = json.loads((ds / "meta" / "info.json").read_text())
        (ds / "meta" / "info.json").write_text(json.dumps({**info, "features": list(info["features"])}))
    else:
        args += ["--horizon-seconds", case.split("-")[1]]
    proc = subprocess.run([str(Path(sys.executable).parent / "advtok"), *args], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    out = proc.stdout + proc.stderr
    assert "Traceback" not in out and ("horizon-seconds" in out or "features" in out), out
    assert not (tmp_path / "tok").exists()
