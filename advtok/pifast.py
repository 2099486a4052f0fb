"""The reference pi-FAST processor's folder layouts: reading them (``advtok.export`` writes one).

Two layouts exist. transformers 4.x saves flat: ``processor_config.json``
(action_dim, min_token, scale, time_horizon, vocab_size) next to
``tokenizer.json``. transformers 5.x keeps the tokenizer under
``bpe_tokenizer/`` and may drop action_dim/time_horizon. Both load; missing
H or D must then be passed to ``decode``.
"""

from __future__ import annotations

from pathlib import Path

from advtok.codes import FastCode
from advtok.errors import MAX_ID, AdvtokError, ArtifactError, chunk_shape, integer, positive_int, positive_number
from advtok.manifest import Fields, read_bpe, read_json

CONFIG = "processor_config.json"


def _tokenizer_file(path: Path) -> Path:
    for candidate in (path / "tokenizer.json", path / "bpe_tokenizer" / "tokenizer.json"):
        if candidate.is_file():
            return candidate
    raise ArtifactError(f"{path} has {CONFIG} but no tokenizer.json (looked in the folder and in bpe_tokenizer/)")


def read_reference(path) -> tuple[FastCode, int | None, int | None, dict]:
    """A reference processor folder's compat FAST code, horizon H, action_dim D (each None when not
    recorded) and params; ``advtok.load`` makes the Tokenizer of them.

    Every config value is checked (type and range) and the tokenizer file must be a BPE; a damaged
    folder is an ArtifactError naming the file and the field.
    """
    path = Path(path)
    file = path / CONFIG
    try:
        cfg = Fields(read_json(file), "")
        # The reference's writer stores Python numbers; an integral float (16.0) is taken as the integer.
        h = cfg.get("time_horizon", _whole(positive_int), optional=True)
        d = cfg.get("action_dim", _whole(positive_int), optional=True)
        if h is not None and d is not None:
            chunk_shape(h, d)
        scale = cfg.get("scale", positive_number)
        min_token = cfg.get("min_token", _whole(integer), -MAX_ID)
        vocab_size = cfg.get("vocab_size", _whole(positive_int), optional=True)
    except ArtifactError:
        raise
    except AdvtokError as exc:
        raise ArtifactError(f"{file}: {exc}; it is not a valid FAST processor config. Restore it from the "
                            "original processor folder") from exc
    bpe = read_bpe(_tokenizer_file(path), "pi-fast", 0)
    code = FastCode(bpe, scale, min_token, vocab_size or bpe.vocab_size, True)
    params = {"scale": scale, "vocab_size": vocab_size, "min_token": min_token,
              "alphabet_size": code.alphabet_size, "tail_end": None}
    return code, h, d, params


def _whole(check):
    """``check`` that also takes an integral float (16.0) as its integer."""

    def run(v, name, *args):
        if isinstance(v, float) and v.is_integer() and abs(v) <= MAX_ID:
            v = int(v)
        return check(v, name, *args)

    return run
