"""``advtok export`` as a library call: a fitted tokenizer written in another project's layout.

``export(tokdir, out, "pi-fast")`` checks the tokenizer can be that layout and writes, atomically:

- the reference FAST processor's flat layout: ``processor_config.json`` (action_dim,
  min_token, scale, time_horizon, vocab_size) beside ``tokenizer.json``
  (``export_reference``); ``advtok.load`` reads it back (``advtok.pifast``);
- what makes it load with transformers' ``AutoProcessor`` as it is:
  ``processing_advtok_fast.py``, advtok's own processor module
  (it needs only numpy, scipy, tokenizers and transformers), and the ``auto_map`` entry in
  ``processor_config.json`` that names it (without them ``AutoProcessor`` quietly returns a
  bare tokenizer); ``bpe_tokenizer/`` holding the tokenizer, the layout transformers 5.x loads
  a processor's ``bpe_tokenizer`` from (its root-folder fallback is deprecated); and
  ``tokenizer_config.json`` beside the root ``tokenizer.json``, which transformers 4.x loads,
  with ``clean_up_tokenization_spaces`` off (on, 4.x corrupts some decodes).

Nothing here imports transformers; the files are plain JSON and one source file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from advtok import fs
from advtok.atomic import new_directory
from advtok.errors import AdvtokError
from advtok.pifast import CONFIG
from advtok.tokenizer import load

FORMATS = ("pi-fast",)
EXPORT_MARKER = "advtok_export.json"  # says advtok wrote the folder, so --overwrite may replace it

MODULE = "processing_advtok_fast"
CLASS = "UniversalActionProcessor"
SUBFOLDER = "bpe_tokenizer"

_TOKENIZER_CONFIG = {
    "tokenizer_class": "PreTrainedTokenizerFast",
    "processor_class": CLASS,
    "clean_up_tokenization_spaces": False,
    "added_tokens_decoder": {},
    "model_max_length": 1000000000000000019884624838656,
}


def export(tokdir, out, fmt: str = "pi-fast", overwrite: bool = False) -> dict:
    """Write the tokenizer folder ``tokdir`` to ``out`` in the layout ``fmt``; returns what was written
    (format, out, files, processor_config, normalization, and notes for whoever loads it)."""
    if fmt not in FORMATS:
        raise AdvtokError(f"unknown export format {fmt!r}; expected one of: {', '.join(FORMATS)}")
    tok = load(tokdir)
    written = export_reference(tok, out, overwrite=overwrite, sources=[tokdir], where=f" in {tokdir}")
    mode = tok.normalizer.mode if tok.normalizer is not None else None
    notes = []
    if mode is not None:
        notes.append(f"the reference processor does not normalize; normalize inputs with this tokenizer's {mode} "
                     "statistics first (kept in advtok_normalization.json)")
    if tok.code.fast_code is not tok.code:
        notes.append(f"exported the FAST code under this {tok.scheme} tokenizer (ids, not text)")
    return {"format": fmt, "out": str(written), "files": sorted(p.name for p in written.iterdir()),
            "processor_config": json.loads((written / CONFIG).read_text(encoding="utf-8")), "normalization": mode,
            "notes": notes}


def export_reference(tok, out, overwrite: bool = False, *, sources=(), where: str = "") -> Path:
    """Write a compat FAST tokenizer in the reference flat layout (processor_config.json + tokenizer.json), with
    the files that make ``AutoProcessor`` load it (see the module's docstring).

    The reference processor has no normalization step: whoever loads the
    folder must feed it chunks normalized as this tokenizer normalizes them.
    """
    fit_hint = ("advtok.fit(chunks, scheme='fast', compat='pi-fast'), or advtok fit-bpe DATASET --scheme fast "
                "--compat pi-fast")
    code = tok.code.fast_code
    if code is None:
        raise AdvtokError(f"the pi-fast layout holds a FAST code, but the tokenizer{where} is a {tok.scheme} tokenizer, "
                          f"which the reference processor cannot represent. Fit a FAST tokenizer in compat mode "
                          f"({fit_hint}) and export that")
    if not code.compat:
        raise AdvtokError(f"the tokenizer{where} is a FAST tokenizer with advtok's own BPE (compat=None); the reference "
                          "processor reads only its byte-level BPE, so these ids would not survive the trip. Refit on "
                          f"the same chunks with compat='pi-fast' ({fit_hint}) and export that")
    if code.tail_end is not None:
        raise AdvtokError("the reference layout has no vocabulary-tail mapping; fit without tail_end to export")
    out = fs.resolve(out)  # an object store's URI is refused by new_directory: an export is a local folder
    # ``sources`` (the tokenizer folder read) must not overlap ``out``; only advtok's own export is replaced.
    with new_directory(out, overwrite, kind="pi-fast", sources=sources) as tmp:
        cfg = {
            "action_dim": tok.action_dim,
            "auto_map": {"AutoProcessor": f"{MODULE}.{CLASS}"},  # the module below: AutoProcessor loads it
            "min_token": code.min_token,
            "processor_class": CLASS,
            "scale": code.scale,
            "time_horizon": tok.horizon,
            "vocab_size": tok.params.get("vocab_size") or code.vocab_size,
        }
        (tmp / CONFIG).write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        (tmp / "tokenizer.json").write_text(code.bpe.to_str(), encoding="utf-8")
        shutil.copyfile(Path(__file__).with_name(f"{MODULE}.py"), tmp / f"{MODULE}.py")
        sub = tmp / SUBFOLDER  # where transformers 5.x loads the tokenizer from; 4.x loads the root's
        sub.mkdir()
        text = json.dumps(_TOKENIZER_CONFIG, indent=2) + "\n"
        for folder in (tmp, sub):
            (folder / "tokenizer_config.json").write_text(text, encoding="utf-8")
        shutil.copyfile(tmp / "tokenizer.json", sub / "tokenizer.json")
        if tok.normalizer is not None:
            # Not read by the reference; kept so that a person knows how to normalize.
            (tmp / "advtok_normalization.json").write_text(json.dumps(tok.normalizer.to_json(), indent=1) + "\n")
        (tmp / EXPORT_MARKER).write_text(json.dumps({"format": "advtok-export", "layout": "pi-fast"}) + "\n")
    return out
