"""FAST encode/decode throughput: advtok against a naive per-chunk implementation, in one run.

The baseline is the published FAST algorithm written the plain way, one chunk
at a time: DCT, round, ``chr``, BPE through HF tokenizers; and back with
``decode``, ``ord``, reshape, inverse DCT. advtok loads the same tokenizer
folder (reference pi-FAST layout) with ``advtok.load``, on every shared dataset.
Ids must be identical. Decode is timed for each input form: advtok's own
``encode`` output (a list of int32 arrays), lists of Python ints, and a padded
array with lengths.

    python benchmarks/bench_fast.py [--repeats 5] [--shared ../shared]

Prints medians (chunks/s) and the advtok/baseline ratios. Encode is timed twice: repeated calls on
one loaded tokenizer, and "cold" calls, each on a freshly loaded one (no word cache from earlier calls
on either side).

A second table times, in fresh processes, the first encode and the first decode
(256 chunks) of every scheme after ``advtok.load``, and ``advtok --help``.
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
from advtok import ragged
from advtok.export import export_reference

CASES = [("so101-record-test", "action", 16), ("dobot-cr5-81", "action", 10), ("lingzu-humanoid-50", "actions", 30),
         ("so101-bimanual-cloth", "action", 10), ("reachy2-apple-storage", "action", 10),
         ("gr1-sim-picknplace", "action", 16)]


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


def median_cold_rate(make, arg, n, repeats):
    """``median_rate`` of ``make()(arg)`` with ``make`` untimed: each call on a freshly loaded tokenizer, whose word
    cache (advtok's, and HF tokenizers' in the baseline) holds nothing from earlier calls."""
    times = []
    for _ in range(repeats):
        fn = make()
        t = time.perf_counter()
        fn(arg)
        times.append(time.perf_counter() - t)
    return n / statistics.median(times)


# One fresh process: the first encode and the first decode of 256 chunks after advtok.load. It runs with -P, so
# that it imports the advtok this script imported, not a source tree in the working directory (one without its
# C library built would time the reference backend).
FRESH = """
import json, sys, time, warnings
import numpy as np, advtok
warnings.simplefilter("ignore")
vlm = advtok.load_vlm_tokenizer("qwen2.5") if sys.argv[3] == "1" else None
tok = advtok.load(sys.argv[1], vlm_tokenizer=vlm)
chunks = np.load(sys.argv[2])[:256]
t = time.perf_counter()
ids = tok.encode(chunks)
enc = time.perf_counter() - t
t = time.perf_counter()
tok.decode(ids)
print(json.dumps({"encode": enc, "decode": time.perf_counter() - t}))
"""

SCHEMES = [("bins", None), ("fast", None), ("vla0", None), ("textual-fast", None), ("fast", "pi-fast"),
           ("textual-fast", "pi-fast")]


def fresh_runs(chunks, tmp: Path, repeats: int) -> list:
    """Per scheme: medians of the first encode and the first decode, each in a fresh process."""
    np.save(tmp / "chunks.npy", chunks)
    vlm = advtok.load_vlm_tokenizer("qwen2.5")
    out = []
    for scheme, compat in SCHEMES:
        text = scheme in ("vla0", "textual-fast")
        tok = advtok.fit(chunks, scheme=scheme, compat=compat, normalization="quantile",
                         **({"vlm_tokenizer": vlm} if text else {}))
        folder = tok.save(tmp / f"{scheme}-{compat}")
        runs = []
        for _ in range(repeats):
            proc = subprocess.run([sys.executable, "-P", "-c", FRESH, str(folder), str(tmp / "chunks.npy"), str(int(text))],
                                  capture_output=True, text=True, check=True)
            runs.append(json.loads(proc.stdout.splitlines()[-1]))
        out.append((scheme + (f" ({compat})" if compat else ""), statistics.median(r["encode"] for r in runs),
                    statistics.median(r["decode"] for r in runs)))
    return out


def help_time(repeats: int) -> float:
    exe = Path(sys.executable).parent / "advtok"
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([str(exe), "--help"], capture_output=True, check=True)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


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
            padded, lengths = ragged.pad(ours_ids, 0)
            forms = {"encode output": lambda: tok.decode(ours_ids), "Python ints": lambda: tok.decode(base_ids),
                     "padded": lambda: tok.decode(padded, lengths=lengths)}
            want = naive.decode(base_ids)
            same_decode = all(np.abs(f() - want).max() < 1e-9 for f in forms.values())
            enc_base = median_rate(lambda: naive.encode(chunks), n, args.repeats)
            enc_ours = median_rate(lambda: tok.encode(chunks), n, args.repeats)
            cold = (median_cold_rate(lambda: NaiveFast(folder, h, d).encode, chunks, n, args.repeats),
                    median_cold_rate(lambda: advtok.load(folder).encode, chunks, n, args.repeats))
            dec_base = median_rate(lambda: naive.decode(base_ids), n, args.repeats)
            dec_ours = {form: median_rate(f, n, args.repeats) for form, f in forms.items()}
            if name == "dobot-cr5-81":
                fresh = fresh_runs(chunks, Path(tmp), args.repeats)
        tpc = np.mean([len(s) for s in base_ids])
        rows.append((f"{name} H{h} D{d}", n, tpc, enc_base, enc_ours, cold, dec_base, dec_ours, identical and same_decode))
    print(f"FAST through a pi-FAST folder loaded with advtok.load; medians of {args.repeats} runs, chunks/s "
          f"(load average {os.getloadavg()[0]:.1f})")
    print("| data | chunks | tokens/chunk | encode naive | advtok | ratio | cold: naive | advtok | ratio "
          "| decode naive | advtok: encode output | ratio | Python ints | ratio | padded | ratio | identical |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, n, tpc, eb, eo, (cb, co), db, do, same in rows:
        dec = " | ".join(f"{do[f]:,.0f} | {do[f] / db:.1f}x" for f in ("encode output", "Python ints", "padded"))
        print(f"| {label} | {n} | {tpc:.1f} | {eb:,.0f} | {eo:,.0f} | {eo / eb:.1f}x | {cb:,.0f} | {co:,.0f} | "
              f"{co / cb:.1f}x | {db:,.0f} | {dec} | {'yes' if same else 'NO'} |")
    print()
    print(f"Fresh processes (dobot-cr5-81, 256 chunks), medians of {args.repeats}: the first call after advtok.load")
    print("| scheme | first encode | first decode |")
    print("|---|---|---|")
    for label, enc, dec in fresh:
        print(f"| {label} | {enc * 1e3:.1f} ms | {dec * 1e3:.1f} ms |")
    print(f"\n`advtok --help`: {help_time(args.repeats):.2f} s (median of {args.repeats})")
    return 0 if all(r[-1] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
