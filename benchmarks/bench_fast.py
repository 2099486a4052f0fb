"""FAST encode/decode throughput: advtok against a naive per-chunk implementation, in one run.

The baseline is the published FAST algorithm written the plain way, one chunk
at a time: DCT, round, ``chr``, BPE through HF tokenizers; and back with
``decode``, ``ord``, reshape, inverse DCT. advtok loads the same tokenizer
folder (reference pi-FAST layout) with ``advtok.load``. Ids must be identical.

    python benchmarks/bench_fast.py [--repeats 5] [--shared ../shared]

Prints medians (chunks/s) and the advtok/baseline ratios.

A second table times advtok's own BPE (``compat=None``) in fresh processes,
alternating the C path (``advtok/_native.c``) with ``ADVTOK_NATIVE=0`` (numba):
the first ``encode_flat`` after loading, start-up included, and the warm BPE.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.fft import dct, idct
from tokenizers import Tokenizer as HFTokenizer

import advtok
from advtok.lerobot import full_window_starts, open_dataset, read_actions
from advtok.pifast import export_reference

CASES = [("dobot-cr5-81", "action", 10), ("lingzu-humanoid-50", "actions", 30)]


class NaiveFast:
    """The reference algorithm, per chunk, as its public description reads."""

    def __init__(self, folder: Path, horizon: int, action_dim: int):
        import json

        cfg = json.loads((folder / "processor_config.json").read_text())
        self.scale, self.min_token = cfg["scale"], cfg["min_token"]
        self.h, self.d = horizon, action_dim
        self.bpe = HFTokenizer.from_file(str(folder / "tokenizer.json"))

    def encode(self, chunks):
        out = []
        for chunk in chunks:
            coef = np.around(dct(chunk, axis=0, norm="ortho") * self.scale)
            text = "".join(map(chr, np.maximum(coef.flatten() - self.min_token, 0).astype(int)))
            out.append(self.bpe.encode(text).ids)
        return out

    def decode(self, seqs):
        out = []
        for ids in seqs:
            text = self.bpe.decode(ids)
            coef = (np.array(list(map(ord, text))) + self.min_token).reshape(-1, self.d)
            out.append(idct(coef / self.scale, axis=0, norm="ortho"))
        return np.stack(out)


def load_chunks(root: Path, key: str, horizon: int) -> np.ndarray:
    src = open_dataset(root, action_key=key)
    chunks = []
    for f in src.files:
        actions = read_actions(src, f)
        for ep in f.episodes:
            starts = full_window_starts([(ep.start, ep.stop)], horizon)
            chunks.append(actions[starts[:, None] + np.arange(horizon)])
    raw = np.concatenate(chunks)
    # Quantile-normalize as trainers do; the reference processor then sees [-1, 1] chunks.
    norm = advtok.Normalizer.fit(raw.reshape(-1, raw.shape[-1]), "quantile")
    return norm.normalize(raw).astype(np.float32)


def median_rate(fn, n, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return n / statistics.median(times)


# One fresh process: the first encode_flat of 256 chunks (start-up included), then the warm BPE of all chunks.
FRESH = """
import hashlib, json, statistics, sys, time
import numpy as np, advtok
tok = advtok.load(sys.argv[1])
chunks = np.load(sys.argv[2])
t = time.perf_counter()
tok.encode_flat(chunks[:256])
first = time.perf_counter() - t
codes = tok.code._quantized(tok._normalized(chunks)[0])[0]
flat, lengths = tok.code.bpe.encode_flat(codes)
times = []
for _ in range(int(sys.argv[3])):
    t = time.perf_counter()
    tok.code.bpe.encode_flat(codes)
    times.append(time.perf_counter() - t)
digest = hashlib.sha256(flat.tobytes() + lengths.tobytes()).hexdigest()
print(json.dumps({"first": first, "warm": statistics.median(times), "ids": digest}))
"""


def fresh_runs(chunks, tmp: Path, repeats: int) -> dict:
    """Fresh-process timings of the C path and of numba, alternating; medians per path."""
    tok = advtok.fit(chunks, scheme="fast", scale=10.0, vocab_size=1024)
    tok.save(tmp / "own")
    np.save(tmp / "chunks.npy", chunks)
    runs = {"1": [], "0": []}
    for _ in range(repeats):
        for native in runs:
            proc = subprocess.run([sys.executable, "-c", FRESH, str(tmp / "own"), str(tmp / "chunks.npy"), "5"],
                                  env=dict(os.environ, ADVTOK_NATIVE=native), capture_output=True, text=True,
                                  check=True)
            runs[native].append(json.loads(proc.stdout.splitlines()[-1]))
    out = {native: (statistics.median(r["first"] for r in rs), statistics.median(r["warm"] for r in rs))
           for native, rs in runs.items()}
    out["identical"] = len({r["ids"] for rs in runs.values() for r in rs}) == 1
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2] / "shared")
    args = ap.parse_args(argv)
    rows, fresh = [], []
    for name, key, h in CASES:
        root = args.shared / "data" / name
        if not root.is_dir():
            print(f"skip {name}: {root} not found", file=sys.stderr)
            continue
        chunks = load_chunks(root, key, h)
        n, _, d = chunks.shape
        with tempfile.TemporaryDirectory() as tmp:
            fitted = advtok.fit(chunks, scheme="fast", compat="pi-fast", scale=10.0, vocab_size=1024)
            folder = export_reference(fitted, Path(tmp) / "pi-fast")
            tok = advtok.load(folder)
            naive = NaiveFast(folder, h, d)
            ours_ids = tok.encode(chunks)
            base_ids = naive.encode(chunks)
            identical = all(a.tolist() == b for a, b in zip(ours_ids, base_ids))
            same_decode = np.abs(tok.decode(base_ids) - naive.decode(base_ids)).max() < 1e-9
            enc_base = median_rate(lambda: naive.encode(chunks), n, args.repeats)
            enc_ours = median_rate(lambda: tok.encode(chunks), n, args.repeats)
            dec_base = median_rate(lambda: naive.decode(base_ids), n, args.repeats)
            dec_ours = median_rate(lambda: tok.decode(base_ids), n, args.repeats)
            fresh.append((f"{name} H{h} D{d}", n, fresh_runs(chunks, Path(tmp), args.repeats)))
        tpc = np.mean([len(s) for s in base_ids])
        rows.append((f"{name} H{h} D{d}", n, tpc, enc_base, enc_ours, dec_base, dec_ours, identical and same_decode))
    print(f"FAST through a pi-FAST folder loaded with advtok.load; medians of {args.repeats} runs, chunks/s")
    print("| data | chunks | tokens/chunk | encode naive | encode advtok | ratio | decode naive | decode advtok | ratio | identical |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        label, n, tpc, eb, eo, db, do, same = r
        print(f"| {label} | {n} | {tpc:.1f} | {eb:,.0f} | {eo:,.0f} | {eo / eb:.1f}x | {db:,.0f} | {do:,.0f} | "
              f"{do / db:.1f}x | {'yes' if same else 'NO'} |")
    print()
    print(f"advtok's own BPE (compat=None) in fresh processes, C path vs ADVTOK_NATIVE=0 (numba); medians of "
          f"{args.repeats} processes each")
    print("| data | chunks | first encode_flat C | numba | ratio | warm BPE C | numba | ratio | identical |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, n, f in fresh:
        (fc, wc), (fn, wn) = f["1"], f["0"]
        print(f"| {label} | {n} | {fc * 1e3:.1f} ms | {fn * 1e3:.0f} ms | {fn / fc:.0f}x | {wc:.3f} s | {wn:.3f} s | "
              f"{wn / wc:.2f}x | {'yes' if f['identical'] else 'NO'} |")
    return 0 if all(r[-1] for r in rows) and all(f["identical"] for _, _, f in fresh) else 1


if __name__ == "__main__":
    sys.exit(main())
