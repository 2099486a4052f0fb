"""Writes tests/legacy/clip-v1: artifacts saved by advtok before the FAST codes stopped clipping.

It was run once against the code of main at commit 8a5a294 (``PYTHONPATH=<that checkout> python
tests/legacy/make_legacy.py``); running it on today's code would write today's format instead, so
the committed output is the fixture, not this script's current result. tests/test_defaults.py loads
those artifacts and checks that they give the same ids and decodes, and still clip.
"""

import json
import sys
import warnings
from pathlib import Path

import numpy as np

import advtok

OUT = Path(__file__).resolve().parent / "clip-v1"


def chunks() -> np.ndarray:
    """Fitting data and probes: random walks, some far beyond q01/q99, so the old code clips them."""
    x = np.random.default_rng(7).normal(size=(300, 8, 3)).cumsum(axis=1)
    x[:4] *= 3.0
    return x


def main() -> None:
    x = chunks()
    cases = {"fast": dict(scheme="fast", vocab_size=160), "bins": dict(scheme="bins", bins=64)}
    expected = {"advtok_version": advtok.__version__, "probe_rows": 12}
    for name, kw in cases.items():
        tok = advtok.fit(x, **kw)
        tok.save(OUT / name, overwrite=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ids = tok.encode(x[:12])
            clips = tok.clip_counts(x[:12])
        expected[name] = {
            "ids": [i.tolist() for i in ids],
            "decoded": tok.decode(ids).tolist(),
            "clipped_normalization": int(np.sum(clips["normalization"])),
            "clipped_code_range": int(clips["code_range"]),
        }
    (OUT / "expected.json").write_text(json.dumps(expected) + "\n")
    print("wrote", OUT, file=sys.stderr)


if __name__ == "__main__":
    main()
