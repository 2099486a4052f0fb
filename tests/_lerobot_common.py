"""Shared helpers of the tests/test_lerobot_*.py files (not a test module itself)."""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
DATA = SHARED / "data"
FIXTURE = REPO / "fixtures" / "tiny-lerobot"
SCHEMES = ("fast", "textual-fast", "bins", "vla0")
HORIZON = 5  # ADV's shortest chunk; keeps the vla0 text (H*D numbers per frame) cheap to decode
FIT_CHUNKS = 3000  # keeps the whole suite fast; fitting quality is not what these tests check


def run_here(*args, check=None) -> tuple[int, str, str]:
    """A command through the console script's own ``main`` in this process: (exit code, stdout, stderr).

    For further variants of a case that a test already runs through the installed script (each start of
    it costs about 0.7 s of imports); ``main`` is the whole command, only the process is not new.
    """
    from advtok.cli.app import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    if check is not None:
        assert code == check, (code, out.getvalue(), err.getvalue())
    return code, out.getvalue(), err.getvalue()


def shared_datasets() -> list[Path]:
    return sorted(p for p in DATA.iterdir() if (p / "meta" / "info.json").is_file()) if DATA.is_dir() else []


def action_key(root: Path) -> str:
    prov = root / "PROVENANCE.json"
    if prov.is_file():
        return json.loads(prov.read_text()).get("action_key", "action")
    return "action"


def needs_shared():
    return pytest.mark.skipif(not DATA.is_dir(), reason=f"{DATA} is absent: the real datasets live in ../shared/data")


def tree_hash(root: Path) -> dict[str, str]:
    """sha256 of every file under root, by relative path."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*")) if p.is_file()
    }


_SCRATCH = Path(tempfile.mkdtemp(prefix="advtok-lerobot-tests-"))
atexit.register(shutil.rmtree, _SCRATCH, True)
_CACHE: dict = {}


def scratch() -> Path:
    return _SCRATCH


def fitted(root: Path, scheme: str) -> Path:
    """A tokenizer fitted on ``root`` (cached for the whole test session)."""
    key = ("fit", str(root), scheme)
    if key not in _CACHE:
        from advtok.lerobot import fit_dataset

        out = _SCRATCH / f"tok-{root.name}-{scheme}"
        fit_dataset(root, out, scheme=scheme, horizon=HORIZON, action_key=action_key(root), max_chunks=FIT_CHUNKS,
                    vlm_tokenizer="qwen2.5" if scheme in ("textual-fast", "vla0") else None,
                    vocab_size=256 if scheme in ("fast", "textual-fast") else None)
        _CACHE[key] = out
    return _CACHE[key]


def encoded(root: Path, scheme: str) -> Path:
    """``root`` encoded with ``fitted(root, scheme)`` (cached for the whole test session)."""
    key = ("enc", str(root), scheme)
    if key not in _CACHE:
        from advtok.lerobot import encode_dataset

        out = _SCRATCH / f"enc-{root.name}-{scheme}"
        encode_dataset(root, fitted(root, scheme), out)
        _CACHE[key] = out
    return _CACHE[key]
