"""Checked reading of the files in a tokenizer folder or a reference processor folder.

``tokenizer.py`` (advtok's manifest) and ``pifast.py`` (the reference's config) both read
through here: every problem is an error naming the file and the field.
"""

from __future__ import annotations

import json
from pathlib import Path

from tokenizers import Tokenizer as HFTokenizer

from advtok.bpe import ByteLevelBPE, SymbolBPE
from advtok.errors import AdvtokError, ArtifactError, first_line, shown


def read_json(p: Path):
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise ArtifactError(f"{p} is not readable JSON ({exc}); the tokenizer folder is damaged") from exc


MANIFEST = "manifest.json"
BPE_FILE = "bpe.json"

DAMAGED = ("the tokenizer folder is damaged or was edited by hand: save it again from the fitted tokenizer, "
           "or refit")


def string(v, name: str) -> str:
    if not isinstance(v, str):
        raise AdvtokError(f"{name} must be a string; got {shown(v)}")
    return v


class Fields:
    """One JSON object of a manifest, read field by field through the checks that also guard arguments.

    ``get(key, check, *args)`` returns ``check(value, "parent.key", *args)``; ``optional`` lets the key
    be absent or null (None then).
    """

    def __init__(self, obj, name: str):
        if not isinstance(obj, dict):
            raise AdvtokError(f"{name or 'the manifest'} must be a JSON object; got {shown(obj)}")
        self.obj, self.name = obj, name

    def field(self, key: str) -> str:
        return f"{self.name}.{key}" if self.name else key

    def raw(self, key: str, optional: bool = False):
        if key not in self.obj and not optional:
            raise AdvtokError(f"{self.field(key)} is missing")
        return self.obj.get(key)

    def get(self, key: str, check, *args, optional: bool = False):
        v = self.raw(key, optional)
        return None if v is None and optional else check(v, self.field(key), *args)

    def sub(self, key: str, optional: bool = False) -> "Fields | None":
        v = self.raw(key, optional)
        return None if v is None and optional else Fields(v, self.field(key))


def read_bpe(file: Path, compat, alphabet_size: int, source: str = "alphabet_size") -> "ByteLevelBPE | SymbolBPE":
    """A FAST code's BPE from its tokenizers JSON, refused with an ArtifactError if it cannot be that BPE.

    advtok's own BPE must hold exactly the alphabet's symbols and tokens made of them (anything else
    would decode to codes outside the alphabet); the reference's byte-level BPE any BPE model.
    Neither may use dropout, which makes encoding random.
    """
    try:
        hf = HFTokenizer.from_file(str(file))
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # tokenizers raises a bare Exception, or a Rust panic (a BaseException), for bad files
        raise ArtifactError(f"{file} is not a readable tokenizers JSON file ({first_line(exc, 200)}); {DAMAGED}"
                            ) from exc
    cfg = json.loads(hf.to_str())
    model = cfg.get("model") or {}

    def refuse(why: str):
        raise ArtifactError(f"{file} {why}, so it is not this tokenizer's BPE; {DAMAGED}")

    if model.get("type") != "BPE":
        refuse(f"holds a {model.get('type')!r} model, not BPE")
    if model.get("dropout"):
        refuse(f"sets BPE dropout {model.get('dropout')!r}, which makes encoding random")
    if compat:
        return ByteLevelBPE(hf)
    extras = [k for k in ("normalizer", "pre_tokenizer", "post_processor") if cfg.get(k) is not None]
    if extras or cfg.get("added_tokens") or model.get("continuing_subword_prefix") or model.get("end_of_word_suffix"):
        refuse(f"has text processing advtok's symbol BPE never uses ({', '.join(extras) or 'added tokens or affixes'})")
    vocab = hf.get_vocab(with_added_tokens=True)
    if sorted(vocab.values()) != list(range(len(vocab))):
        refuse("has token ids that are not 0..N-1")
    base, top = SymbolBPE.BASE, SymbolBPE.BASE + alphabet_size
    stray = next((t for t in vocab if not t or not all(base <= ord(c) < top for c in t)), None)
    if stray is not None:
        refuse(f"has the token {stray[:20]!r}, which is not made of the {alphabet_size} symbols of {source}")
    missing = sum(chr(base + i) not in vocab for i in range(alphabet_size))
    if missing:
        refuse(f"lacks {missing} of the {alphabet_size} symbols of {source}")
    return SymbolBPE(hf, alphabet_size)
