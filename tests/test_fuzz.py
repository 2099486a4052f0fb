"""Fuzzing the two ways untrusted data reaches advtok: tokenizer folders on disk, and id lists to decode.

Tampered folders are made systematically (every field deleted, every field replaced by values of the
wrong type or out of range, the JSON cut short, bpe.json damaged with and without a matching hash);
random id lists come from a seeded RNG. Every failure must be an ``AdvtokError``; a folder that loads
must encode and decode to finite chunks of the right shape; a decode must return chunks within shape
or say which ones are invalid, never NaN or inf passed off as actions.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import os
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

import advtok
from conftest import golden_cases

SEED = int(os.environ.get("ADVTOK_FUZZ_SEED", "0"))  # another seed explores other id lists
RNG = np.random.default_rng(10)
RAW = np.cumsum(RNG.normal(size=(200, 6, 2)), axis=1)
UNIT = advtok.Normalizer.fit(RAW, "minmax").normalize(RAW)
H, D = 6, 2
# Values that a hand edit, a bad merge or a bit flip might leave in a field: wrong types, zero,
# negatives, NaN and inf, the float maximum, integers beyond int32 and int64, and bool (an int in Python).
VALUES = [None, True, 0, -1, 1.5, 1e308, float("nan"), float("inf"), 10**30, -(2**31), "./no-such", [], {}]


@pytest.fixture(scope="module")
def folders(tmp_path_factory, qwen):
    base = tmp_path_factory.mktemp("fuzz")
    extra = {"fast": {"vocab_size": 300}, "textual-fast": {"vocab_size": 300, "vlm_tokenizer": qwen},
             "vla0": {"vlm_tokenizer": qwen}, "bins": {}}
    toks = {s: advtok.fit(RAW, scheme=s, **extra[s]) for s in advtok.SCHEMES}
    toks["fast-compat"] = advtok.fit(UNIT, scheme="fast", compat="pi-fast", vocab_size=300)
    toks["bins-tail"] = advtok.fit(RAW, scheme="bins", bins=64, tail_end=1000)
    return {name: tok.save(base / name) for name, tok in toks.items()}


def _paths(value, path=(), limit=4):
    """The fields of a JSON value as key paths (list items by index): every field of an object, except
    that of a vocabulary (an object of more than 20 entries) only the first ``limit``, and of a list the
    first two items."""
    if isinstance(value, dict):
        items = list(value.items())
        for k, v in items if len(items) <= 20 else items[:limit]:
            yield path + (k,)
            yield from _paths(v, path + (k,), limit)
    elif isinstance(value, list):
        for i, v in enumerate(value[:2]):
            yield path + (i,)
            yield from _paths(v, path + (i,), limit)


def _edit(doc, path, value=None, delete=False):
    doc = copy.deepcopy(doc)
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if delete:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return doc


def tampered_json(doc: dict, values=VALUES, limit=4):
    """(label, text) pairs: each field deleted or replaced, the text truncated, other JSON documents."""
    for path in _paths(doc, limit=limit):
        yield f"delete {path}", json.dumps(_edit(doc, path, delete=True))
        for v in values:
            yield f"{path} = {v!r}", json.dumps(_edit(doc, path, v))
    text = json.dumps(doc, indent=1)
    for cut in np.linspace(0, len(text) - 1, 12).astype(int).tolist():
        yield f"truncated at {cut}", text[:cut]
    for other in ("[]", "null", "1", '"manifest"', "{}", "{\"format\": \"advtok-tokenizer\"}", "\ufffd\x00"):
        yield f"document {other!r}", other


def _chunks(tok, n: int, rng=None) -> np.ndarray:
    """Chunks like the ones this tokenizer was fitted on: raw actions, or the [-1, 1] chunks of a compat
    tokenizer (whose vocabulary lacks values it never saw), or a golden case's own chunks."""
    rng = rng if rng is not None else np.random.default_rng(0)
    h, d = tok.horizon or H, tok.action_dim or D
    if (h, d) == (H, D):
        pick = rng.integers(0, len(RAW), size=n)
        return RAW[pick] * rng.uniform(0.5, 1.5, size=(n, 1, 1)) if tok.normalizer is not None else UNIT[pick]
    for case in REFERENCE:
        golden = np.load(case.parent / "chunks.npy")
        if golden.shape[1:] == (h, d):
            return golden[rng.integers(0, len(golden), size=n)]
    return np.tanh(np.cumsum(rng.normal(size=(n, h, d)), axis=1) / 5)


def _expect_advtok_error_or_working(load, label, failures):
    """Run ``load``; an AdvtokError is fine, and a tokenizer that loads must work or fail with one."""
    try:
        tok = load()
    except advtok.AdvtokError:
        return 0
    except BaseException as exc:  # noqa: BLE001 - the point of the test (Rust panics are BaseExceptions)
        failures.append(f"{label}: load raised {type(exc).__name__}: {exc}")
        return 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            chunks = _chunks(tok, 3)
            ids = tok.encode(chunks)
            x, valid = tok.decode(ids, horizon=chunks.shape[1], action_dim=chunks.shape[2], on_error="mask")
        assert x.shape == chunks.shape, x.shape
        assert np.isfinite(x[valid]).all() and np.isnan(x[~valid]).all()
    except advtok.AdvtokError:
        pass
    except BaseException as exc:  # noqa: BLE001
        failures.append(f"{label}: loaded, then raised {type(exc).__name__}: {exc}")
    return 1


def _fresh_copy(folder: Path, work: Path, *changed: str) -> Path:
    """``work`` holding ``folder``'s files, as hard links (no copy of their bytes: hundreds of cases each
    make one) except ``changed``, which are unlinked for the caller to write: no case reaches ``folder``."""
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(folder, work, copy_function=os.link)
    for name in changed:
        (work / name).unlink(missing_ok=True)
    return work


def _write_and_load(folder: Path, work: Path, name: str, text, label, failures, loads):
    _fresh_copy(folder, work, name)
    (work / name).write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
    loads.append(_expect_advtok_error_or_working(lambda: advtok.load(work), label, failures))


@pytest.mark.parametrize("name", ["bins", "bins-tail", "fast", "fast-compat", "vla0", "textual-fast"])
def test_tampered_manifests_raise_only_advtok_errors(folders, tmp_path, name):
    folder = folders[name]
    doc = json.loads((folder / "manifest.json").read_text())
    failures: list[str] = []
    loads: list[int] = []
    cases = list(tampered_json(doc))
    assert len(cases) >= 200
    for label, text in cases:
        _write_and_load(folder, tmp_path / "t", "manifest.json", text, label, failures, loads)
    assert not failures, f"{len(failures)} of {len(cases)} tampered manifests:\n" + "\n".join(failures[:30])
    assert sum(loads) < len(cases) / 2  # most damage is refused, not loaded


def _bpe_damage(bpe: dict):
    """(label, bpe.json text) for damaged BPE files; the manifest's hash is updated to match each."""
    model = bpe["model"]
    vocab = model["vocab"]
    first, last = next(iter(vocab)), next(reversed(vocab))
    yield "model WordLevel", json.dumps({**bpe, "model": {"type": "WordLevel", "vocab": vocab, "unk_token": first}})
    yield "dropout", json.dumps({**bpe, "model": {**model, "dropout": 0.5}})
    yield "a token dropped", json.dumps({**bpe, "model": {**model, "vocab": {k: v for k, v in vocab.items() if k != last},
                                                            "merges": []}})
    yield "a stray token", json.dumps({**bpe, "model": {**model, "vocab": {**vocab, "zz": len(vocab)}}})
    yield "an id gap", json.dumps({**bpe, "model": {**model, "vocab": {**vocab, last: len(vocab) + 5}, "merges": []}})
    yield "an unknown merge", json.dumps({**bpe, "model": {**model, "merges": [["zz", "yy"]] + list(model["merges"])}})
    yield "merges not a list", json.dumps({**bpe, "model": {**model, "merges": 7}})
    yield "vocab a list", json.dumps({**bpe, "model": {**model, "vocab": list(vocab)}})
    yield "an added token", json.dumps({**bpe, "added_tokens": [{"id": len(vocab), "content": "<x>", "single_word": False,
                                                                  "lstrip": False, "rstrip": False, "normalized": False,
                                                                  "special": True}]})
    yield "a normalizer", json.dumps({**bpe, "normalizer": {"type": "Lowercase"}})
    text = json.dumps(bpe)
    for cut in (0, 1, len(text) // 3, len(text) - 1):
        yield f"truncated at {cut}", text[:cut]
    yield "not UTF-8", b"\xff\xfe" + text.encode()[2:]


@pytest.mark.parametrize("name", ["fast", "fast-compat", "textual-fast"])
def test_damaged_bpe_files_raise_artifact_errors(folders, tmp_path, name):
    folder = folders[name]
    manifest = json.loads((folder / "manifest.json").read_text())
    bpe = json.loads((folder / "bpe.json").read_text())
    failures: list[str] = []
    loaded: list[str] = []
    for label, text in _bpe_damage(bpe):
        data = text.encode() if isinstance(text, str) else text
        # once with the old hash (caught by the hash), once with the manifest updated to the new bytes
        for fix_hash in (False, True):
            work = _fresh_copy(folder, tmp_path / "t", "bpe.json", *(["manifest.json"] if fix_hash else []))
            (work / "bpe.json").write_bytes(data)
            if fix_hash:
                m = _edit(manifest, ("files", "bpe.json"), hashlib.sha256(data).hexdigest())
                (work / "manifest.json").write_text(json.dumps(m))
            if _expect_advtok_error_or_working(lambda: advtok.load(work), f"{label} ({fix_hash=})", failures):
                loaded.append(f"{label} ({fix_hash=})")
    work = tmp_path / "missing"
    shutil.copytree(folder, work)
    (work / "bpe.json").unlink()
    with pytest.raises(advtok.errors.ArtifactError, match="lacks bpe.json"):
        advtok.load(work)
    assert not failures, "\n".join(failures)
    # What may load is a BPE that is still a consistent code: fewer merges for advtok's own BPE; for the
    # reference's byte-level BPE also extra tokens, id gaps and text processing, which it runs as HF does.
    allowed = {"a token dropped (fix_hash=True)"}
    if name == "fast-compat":
        allowed |= {f"{k} (fix_hash=True)" for k in ("a stray token", "an id gap", "an added token", "a normalizer")}
    assert set(loaded) <= allowed, loaded


REFERENCE = [c / "tokenizer" for c in golden_cases()]


def test_tampered_reference_folders_raise_only_advtok_errors(folders, tmp_path):
    """A processor folder in the reference layout (written by ``export_reference``; a golden folder has
    the same files, with a larger vocabulary that is slower to load hundreds of times)."""
    from advtok.export import export_reference

    folder = export_reference(advtok.load(folders["fast-compat"]), tmp_path / "reference")
    cfg = json.loads((folder / "processor_config.json").read_text())
    failures: list[str] = []
    loads: list[int] = []
    cases = list(tampered_json(cfg))
    for label, text in cases:
        _write_and_load(folder, tmp_path / "t", "processor_config.json", text, label, failures, loads)
    tok_json = json.loads((folder / "tokenizer.json").read_text())
    bpe_cases = list(_bpe_damage(tok_json)) + list(tampered_json(tok_json, [None, True, -1, 1e308, "./no-such", []]))
    for label, text in bpe_cases:
        _write_and_load(folder, tmp_path / "t", "tokenizer.json", text, f"tokenizer.json {label}", failures, loads)
    assert len(cases) >= 100 and len(cases) + len(bpe_cases) >= 200
    assert not failures, f"{len(failures)} of {len(cases)} tampered reference folders:\n" + "\n".join(failures[:30])


# -- random id lists -------------------------------------------------------------------------
N_LISTS = 3000


def _random_id_lists(tok, rng, n: int) -> list[list[int]]:
    """Id lists a decoder may meet: genuine codes, genuine codes with one edit, random in-vocabulary ids,
    ids out of range (negative, past the vocabulary, past int32), and empty lists."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        genuine = [s.tolist() for s in tok.encode(_chunks(tok, n, rng))]
    used = np.unique(np.concatenate([np.asarray(s) for s in genuine]))  # the ids codes are made of
    vocab = tok.vocab_size
    out = []
    for i in range(n):
        kind = rng.integers(0, 10)
        seq = list(genuine[i])
        if kind == 0:
            pass
        elif kind <= 3:  # one edit of a genuine code
            j = int(rng.integers(0, len(seq) + 1))
            edit = rng.integers(0, 5)
            if edit == 0 and seq:
                del seq[min(j, len(seq) - 1)]
            elif edit == 1:
                seq.insert(j, int(rng.choice(used)))
            elif edit == 2 and seq:
                seq[min(j, len(seq) - 1)] = int(rng.choice(used))
            elif edit == 3:
                seq = seq + seq[: int(rng.integers(1, 4))]
            else:
                seq = seq[: int(rng.integers(0, len(seq) + 1))]
        elif kind <= 6:  # ids a code is made of, in random order and number
            seq = rng.choice(used, size=int(rng.integers(0, 2 * len(seq) + 2))).tolist()
        elif kind <= 8:  # anything in the vocabulary
            seq = rng.integers(0, vocab, size=int(rng.integers(0, 40))).tolist()
        else:  # out of range
            seq = seq + [int(rng.choice([-1, -(2**40), vocab, vocab + 7, 2**31, 2**62]))]
            rng.shuffle(seq)
        out.append(seq)
    return out


def _reference():
    return advtok.load(REFERENCE[0]) if REFERENCE else None


@pytest.mark.parametrize("name", ["bins", "bins-tail", "fast", "fast-compat", "vla0", "textual-fast", "reference"])
def test_random_id_lists_decode_or_raise_advtok_errors(folders, name):
    if name == "reference":
        if not REFERENCE:
            pytest.skip("../shared/golden is absent")
        tok = _reference()
    else:
        tok = advtok.load(folders[name])
    rng = np.random.default_rng([SEED, zlib.crc32(name.encode())])
    h, d = tok.horizon or H, tok.action_dim or D
    lists = _random_id_lists(tok, rng, N_LISTS)
    n_valid = 0
    for start in range(0, N_LISTS, 100):
        batch = lists[start : start + 100]
        x, valid = tok.decode(batch, on_error="mask")  # never raises for integer ids
        assert x.shape == (len(batch), h, d) and x.dtype == np.float64
        assert np.isfinite(x[valid]).all() and np.isnan(x[~valid]).all()
        n_valid += int(valid.sum())
        try:
            again = tok.decode(batch)
        except advtok.DecodeError as exc:
            assert not valid.all() and not valid[exc.index] and valid[: exc.index].all()
        else:
            assert valid.all()
            np.testing.assert_array_equal(again, x)
        # Rows decode on their own as in a batch: nothing carries over from other rows or calls.
        for j in rng.integers(0, len(batch), size=3).tolist():
            xj, vj = tok.decode([batch[j]], on_error="mask")
            assert vj[0] == valid[j]
            np.testing.assert_array_equal(xj[0], x[j])
    assert 0 < n_valid < N_LISTS  # both kinds were exercised


@pytest.mark.parametrize("name", ["fast", "fast-compat", "textual-fast"])
def test_valid_random_codes_are_genuine_codes(folders, name):
    """A random id list that decodes as valid is a real code: its chunk encodes back to the same chunk."""
    tok = advtok.load(folders[name])
    rng = np.random.default_rng(5)
    lists = _random_id_lists(tok, rng, 600)
    flat, lengths = advtok.tokenizer._as_ragged(lists)
    z, valid, _ = tok.code.decode(flat, lengths, H, D)
    assert 0 < valid.sum() < len(lists)  # normalized units: no clip on the way back
    z = z[valid]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f2, l2, _ = tok.code.encode_flat(z)
    z2, valid2, _ = tok.code.decode(f2, l2, H, D)
    assert valid2.all()
    np.testing.assert_allclose(z2, z, atol=1e-9)
