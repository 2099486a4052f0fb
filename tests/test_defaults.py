"""Defaults that keep the data (issue 10, part 4).

The FAST codes no longer clip values beyond q01/q99: quantile normalization still maps them to
[-1, 1], values beyond stay beyond, and advtok's own code writes coefficients past its core alphabet
with escapes. Only values past the escapes' reach clip, counted and warned about. Bins and vla0 keep
clipping (finite grids). Artifacts saved before this change keep their clipping behaviour.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import advtok
from advtok.codes import escape_symbols, unescape_symbols
from advtok.errors import ClipWarning

LEGACY = Path(__file__).resolve().parent / "legacy" / "clip-v1"


def _legacy_chunks() -> np.ndarray:
    # The same chunks tests/legacy/make_legacy.py fitted and probed the legacy artifacts with.
    x = np.random.default_rng(7).normal(size=(300, 8, 3)).cumsum(axis=1)
    x[:4] *= 3.0
    return x


def _l2_normalized(tok, decoded, chunks) -> np.ndarray:
    """Per-chunk L2 error in the tokenizer's normalized units, against the unclipped original."""
    n = tok.normalizer.with_clip(False)
    return np.sqrt(((n.normalize(decoded) - n.normalize(chunks)) ** 2).sum(axis=(1, 2)))


# -- artifacts saved before the change --------------------------------------------------------

@pytest.mark.parametrize("name", ["fast", "bins"])
def test_legacy_artifact_gives_the_same_ids_and_decodes_and_still_clips(name):
    manifest = json.loads((LEGACY / name / "manifest.json").read_text())
    assert "clip" not in manifest["normalization"] and "escape_digits" not in manifest["params"]  # the old format
    expected = json.loads((LEGACY / "expected.json").read_text())[name]
    tok = advtok.load(LEGACY / name)
    x = _legacy_chunks()[: len(expected["ids"])]
    assert tok.normalizer.clip
    with pytest.warns(ClipWarning, match="normalization clipped"):
        ids = tok.encode(x)
    assert [i.tolist() for i in ids] == expected["ids"]
    assert tok.decode(ids).tolist() == expected["decoded"]
    clips = tok.clip_counts(x)
    assert int(clips["normalization"].sum()) == expected["clipped_normalization"] > 0
    assert clips["code_range"] == expected["clipped_code_range"]


def test_legacy_artifact_saved_again_keeps_clipping(tmp_path):
    tok = advtok.load(LEGACY / "fast")
    tok.save(tmp_path / "again")
    again = advtok.load(tmp_path / "again")
    assert json.loads((tmp_path / "again" / "manifest.json").read_text())["normalization"]["clip"] is True
    x = _legacy_chunks()[:12]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ClipWarning)
        assert all(np.array_equal(a, b) for a, b in zip(again.encode(x), tok.encode(x)))


# -- newly fitted tokenizers --------------------------------------------------------------------

@pytest.mark.parametrize("scheme, clips", [("fast", False), ("textual-fast", False), ("bins", True), ("vla0", True)])
def test_new_fits_record_whether_they_clip(scheme, clips, tmp_path, qwen):
    x = _legacy_chunks()
    kw = {"vlm_tokenizer": qwen} if scheme in ("textual-fast", "vla0") else {}
    tok = advtok.fit(x, scheme=scheme, **kw)
    assert tok.normalizer.clip is clips
    tok.save(tmp_path / "tok")
    manifest = json.loads((tmp_path / "tok" / "manifest.json").read_text())
    assert manifest["normalization"]["clip"] is clips
    assert advtok.load(tmp_path / "tok", vlm_tokenizer=kw.get("vlm_tokenizer")).normalizer.clip is clips
    with warnings.catch_warnings():
        warnings.simplefilter("error" if not clips else "ignore", ClipWarning)
        tok.encode(2.0 * x)  # beyond every normalization's fitted range
    assert bool(tok.clip_counts(2.0 * x)["normalization"].sum() > 0) is clips


def test_a_given_normalizer_takes_the_schemes_clipping():
    x = _legacy_chunks()
    norm = advtok.Normalizer.fit(x, "quantile")
    assert norm.clip  # a Normalizer on its own clips, as it always did
    assert advtok.fit(x, scheme="fast", normalization=norm).normalizer.clip is False
    assert advtok.fit(x, scheme="bins", normalization=norm.with_clip(False)).normalizer.clip is True


def test_fast_keeps_a_joint_beyond_its_quantiles():
    """The issue's case: a wrist joint moving 103 -> 115 beyond q99 = 85 must not decode as a flat 85."""
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 85, size=(500, 10, 1))
    x[:3, :, 0] = np.linspace(103, 115, 10)
    tok = advtok.fit(x, scheme="fast")
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClipWarning)
        back = tok.decode(tok.encode(x[:3]))
    assert np.abs(back[:, :, 0] - np.linspace(103, 115, 10)).max() < 1.5
    assert (_l2_normalized(tok, back, x[:3]) <= tok.bound["value"] + 1e-9).all()


def test_values_beyond_the_escapes_reach_clip_counted_and_warned():
    x = _legacy_chunks()
    tok = advtok.fit(x, scheme="fast")
    far = x[:2].copy()
    far[0, :, 1] = 1e9
    clips = tok.clip_counts(far)
    assert clips["normalization"].sum() == 0 and clips["code_range"] > 0
    with pytest.warns(ClipWarning, match="outside the code range"):
        tok.encode(far)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), h=st.integers(1, 12), d=st.integers(1, 4),
       scale=st.sampled_from([2.0, 10.0, 25.0]), spread=st.floats(1.0, 40.0))
def test_unclipped_quantile_normalization_round_trips_within_the_bound(seed, h, d, scale, spread):
    """Values beyond q01/q99 (up to ``spread`` times the quantile range away) encode without clipping
    and decode within 0.5 sqrt(H D) / scale in normalized units."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(200, h, d)).cumsum(axis=1)
    probe = x[:20].copy()
    probe[:10] *= spread  # far beyond the fitted q01/q99
    probe[10:] += spread * rng.choice([-1.0, 1.0], size=(10, 1, d)) * np.abs(x).max()
    data = np.concatenate([x, probe])  # the fit sees them: its escapes must reach them
    tok = advtok.fit(data, scheme="fast", scale=scale, vocab_size=max(300, 2 * math.ceil(math.sqrt(h) * scale) + 40))
    z = tok.normalizer.normalize(probe)
    assert np.abs(z).max() > 1.0  # really beyond q01/q99
    with warnings.catch_warnings():
        warnings.simplefilter("error", ClipWarning)
        ids = tok.encode(probe)
    err = _l2_normalized(tok, tok.decode(ids), probe)
    assert (err <= tok.bound["value"] + 1e-9).all(), (err.max(), tok.bound)


# -- the escape format ------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(r=st.integers(1, 40), digits=st.integers(1, 3), seed=st.integers(0, 2**32 - 1), k=st.integers(1, 20))
def test_escape_symbols_invert(r, digits, seed, k):
    reach = r + (2 * r + 1) ** digits
    v = np.random.default_rng(seed).integers(-reach, reach + 1, size=(5, k))
    flat, lengths = escape_symbols(v, r, digits)
    assert flat.min() >= 0 and flat.max() <= 2 * r + 2
    values, counts, bad = unescape_symbols(flat, lengths, r, digits)
    assert not bad.any() and (counts == k).all()
    np.testing.assert_array_equal(values.reshape(5, k), v)


def test_a_cut_escape_is_a_decode_error():
    x = _legacy_chunks()
    tok = advtok.fit(x, scheme="fast", vocab_size=120)
    far = x[:1] * 40.0
    code = tok.code
    (ids,) = tok.encode(far)
    symbols, counts, _ = code.bpe.symbols(ids.astype(np.int64), np.array([ids.size]))
    assert (symbols > 2 * -code.min_token).any()  # it holds an escape
    # The ids of the row's symbols one by one, cut right after the first escape symbol.
    first = int(np.flatnonzero(symbols > 2 * -code.min_token)[0])
    single = code.bpe._symbol_ids[symbols[: first + 1]]
    with pytest.raises(advtok.DecodeError, match="escape"):
        tok.decode([single])
    # Between good rows with escapes, the bad one leaves their values in place.
    good = tok.encode(x[:2] * 40.0)
    back, valid = tok.decode([good[0], single, good[1]], on_error="mask")
    assert valid.tolist() == [True, False, True]
    np.testing.assert_array_equal(back[[0, 2]], tok.decode(good))


# -- the claim on real data: default fit-bpe + encode through the installed command ------------

from _lerobot_common import action_key, run_here  # noqa: E402
from conftest import needs_shared, shared_datasets  # noqa: E402

ADVTOK = Path(sys.executable).parent / "advtok"
# fast fits with every default. textual-fast shares fast's code and fits on a sample of the windows:
# encode then meets frames the fit never saw, the harder case for the escapes' reach, and the test
# stays near a minute on 2 cores. Either way encode covers every frame, which is what is claimed.
FIT_SAMPLE = {"fast": (), "textual-fast": ("--max-chunks", 3000)}


def _cli(script: bool, *args) -> dict:
    """The command's --json summary, through the installed script or (``script`` false) its ``main`` here."""
    if script:
        proc = subprocess.run([str(ADVTOK), *map(str, args), "--json"], capture_output=True, text=True, timeout=900)
        code, stdout, stderr = proc.returncode, proc.stdout, proc.stderr
    else:
        code, stdout, stderr = run_here(*args, "--json")
    assert code == 0, stderr[-2000:]
    return json.loads(stdout)


@needs_shared
@pytest.mark.parametrize("scheme", ["fast", "textual-fast"])
@pytest.mark.parametrize("root", shared_datasets(), ids=lambda p: p.name)
def test_default_fit_and_encode_keep_every_frame_within_the_bound(root, scheme, tmp_path):
    from advtok.report.check import check_encoded

    # The first dataset goes through the installed command; the others run the same main in this process,
    # which skips a start-up's imports (about 0.7 s each) and nothing of the commands.
    script = root == shared_datasets()[0]
    key = action_key(root)
    fit = _cli(script, "fit-bpe", root, "--out", tmp_path / "tok", "--scheme", scheme, "--action-key", key,
               *FIT_SAMPLE[scheme])
    assert fit["clipped"]["normalization_total"] == 0 and fit["clipped"]["code_range"] == 0, fit["clipped"]
    assert fit["roundtrip"]["evaluated_chunks"] == fit["chunks_fitted"]
    assert fit["roundtrip"]["max_error_normalized"] <= fit["bound"]["value"] + 1e-9

    enc = _cli(script, "encode", root, "--tokenizer", tmp_path / "tok", "--out", tmp_path / "enc")
    assert enc["clipped"]["normalization_total"] == 0 and enc["clipped"]["code_range"] == 0, enc["clipped"]
    meta = json.loads((tmp_path / "enc" / "meta" / "advtok.json").read_text())
    assert meta["stats"]["clipped_share"] == 0.0 and not any("clipped" in w for w in meta["warnings"])

    check = check_encoded(tmp_path / "enc")
    assert check["ok"], check["failures"][:3]
    assert check["frames_checked"] == enc["frames"]
    assert check["frames_over_bound_as_encoded"] == 0  # nothing clipped, so no frame is over as encoded
    h, d = fit["horizon"], fit["action_dim"]
    assert check["bound"]["value"] == pytest.approx(0.5 * math.sqrt(h * d) / 10.0)


@needs_shared
@pytest.mark.parametrize("root", shared_datasets(), ids=lambda p: p.name)
def test_encoding_the_data_a_grid_was_fitted_on_does_not_warn_of_a_misfit(root, tmp_path):
    """bins (and vla0) clip the tails their normalization leaves outside [-1, 1] by design: up to 2% of the
    fit's own values for quantile normalization (q01/q99), up to 1/9 for meanstd. Encoding the very data the
    tokenizer was fitted on must record that share, not warn that the tokenizer was fitted on another
    dataset (it warned on every shared dataset: 0.6% to 1.9% clipped, over a flat 0.1%)."""
    for norm in ("quantile", "meanstd"):
        fit = _cli(False, "fit-bpe", root, "--out", tmp_path / norm, "--scheme", "bins", "--action-key",
                   action_key(root), "--normalization", norm)
        enc = _cli(False, "encode", root, "--tokenizer", tmp_path / norm, "--out", tmp_path / f"enc-{norm}")
        meta = json.loads((tmp_path / f"enc-{norm}" / "meta" / "advtok.json").read_text())
        assert not any("clipped" in w for w in meta["warnings"]), meta["warnings"]
        assert meta["stats"]["clipped_share"] == enc["clipped"]["share"] <= (0.02 if norm == "quantile" else 1 / 9)
        assert fit["normalization"] == norm


def test_encode_warns_and_records_when_many_values_clip(tmp_path):
    """A tokenizer whose range does not fit the data (here: fitted on half its amplitude) clips far more
    than 0.1% of the values: encode still exits 0, but says so and writes it to meta/advtok.json."""
    from advtok.lerobot.reader import open_dataset, read_actions

    fixture = Path(__file__).resolve().parents[1] / "fixtures" / "tiny-lerobot"
    src = open_dataset(fixture)
    actions = np.concatenate([read_actions(src, f) for f in src.files]).astype(np.float64)
    windows = np.stack([actions[i : i + 10] for i in range(0, len(actions) - 10, 3)])
    mid = np.median(actions, axis=0)
    advtok.fit(mid + 0.5 * (windows - mid), scheme="bins").save(tmp_path / "tok")
    proc = subprocess.run([str(ADVTOK), "encode", str(fixture), "--tokenizer", str(tmp_path / "tok"),
                           "--out", str(tmp_path / "enc")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    said = " ".join((proc.stdout + proc.stderr).split())
    assert "more than 0.1%" in said and "fitted on another dataset" in said, said
    meta = json.loads((tmp_path / "enc" / "meta" / "advtok.json").read_text())
    assert meta["stats"]["clipped_share"] > 0.001
    assert any("more than 0.1%" in w for w in meta["warnings"]), meta["warnings"]


def test_the_report_counts_clipped_chunks_over_the_bound_and_says_first_what_clips():
    from advtok.report.metrics import evaluate
    from advtok.report.rows import summary_rows

    x = _legacy_chunks()
    probe = x.copy()
    probe[:5] *= 3.0  # beyond the fitted range: bins clip these, fast keeps them
    bins, fast = advtok.fit(x, scheme="bins"), advtok.fit(x, scheme="fast")
    lost = bins.normalizer.clipped(probe).reshape(len(probe), -1).any(axis=1)
    assert lost[:5].all()
    mb, mf = evaluate(bins, probe), evaluate(fast, probe)
    # Every chunk bins clipped is over its bound, however little was clipped; nothing else is.
    assert mb["bound"]["out_of_bound"] == int(lost.sum())
    assert mf["bound"]["out_of_bound"] == 0 and mf["clipping"]["normalization"] == 0
    rows = summary_rows({"schemes": [dict(mb, horizon=8), dict(mf, horizon=8)]})
    section, label, cells, alarms = rows[0]
    assert section == "normalization" and cells == ["clipped (finite grid)", "kept"] and alarms == [True, False]
