"""Benchmark: ADV verification batches and the shared-prefix forward pass.

For M = 16 candidates and H in {5, 16, 32} (D = 7):

1. Building a textual-fast verification batch (qwen2.5 vocab, openpi framing
   ``"Action: " ... "|" EOS``) with ``advtok.verify.build_batch``, against a
   reference-style path written here: per chunk normalize, DCT, round, ``chr``,
   the reference byte-level BPE through ``tokenizers``, render the ids as text,
   VLM-encode each candidate, then pad by hand. Both produce the same ids
   (checked), so the comparison is like for like.
2. A tiny randomly initialised Qwen2 causal LM (vocab = qwen2.5's): the full
   batch forward plus ``scores`` (all logits, and with ``logits_to_keep``),
   against ``shared_prefix_scores`` (prompt once, KV cache repeated to M).
   The prompt stands in for a VLA observation: 256 image-token ids plus an
   instruction.

Medians over repeated runs; the variants run round-robin and each ratio is the
median over rounds of baseline time / variant time, so a busy machine skews
the absolute times more than the ratios.
Run: python benchmarks/bench_verify.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np
from scipy.fft import dct
from tokenizers import Tokenizer as HFTokenizer

import advtok
from advtok.errors import ClipWarning
from advtok.verify import Framing, build_batch, scores, shared_prefix_scores

M, D = 16, 7
HORIZONS = (5, 16, 32)
FRAMING = Framing.openpi()


def interleaved(fns: dict, reps: int, warmup: int = 1) -> tuple[dict, dict]:
    """Time several functions round-robin, so a change in machine load hits all of them alike.

    Returns the median time of each, and the median over rounds of each one's time divided by
    the first function's (the baseline) in the same round.
    """
    names = list(fns)
    for _ in range(warmup):
        for f in fns.values():
            f()
    times = {n: [] for n in names}
    for _ in range(reps):
        for n in names:
            t0 = time.perf_counter()
            fns[n]()
            times[n].append(time.perf_counter() - t0)
    base = times[names[0]]
    med = {n: statistics.median(t) for n, t in times.items()}
    ratio = {n: statistics.median(b / t for b, t in zip(base, times[n])) for n in names}
    return med, ratio


def smooth_chunks(rng, n, h):
    t = np.linspace(0, 1, h)[None, :, None]
    x = np.sin(2 * np.pi * rng.uniform(0.1, 1.0, (n, 1, D)) * t + rng.uniform(0, 6.3, (n, 1, D)))
    return x * rng.uniform(0.2, 1.0, (n, 1, D)) + 0.1 * rng.normal(size=(n, 1, D))


class ReferenceStyleBatch:
    """The per-candidate path a trainer writes by hand around the reference processor."""

    def __init__(self, tok):
        norm = tok.normalizer
        self.low, self.high = np.asarray(norm.low, dtype=np.float64), np.asarray(norm.high, dtype=np.float64)
        self.scale = tok.params["scale"]
        self.min_token = tok.params["min_token"]
        self.bpe = HFTokenizer.from_str(tok.code.fast.bpe.to_str())
        self.vlm = tok.vlm.tokenizer
        self.eos = tok.vlm.eos_id
        self.pad = tok.pad_id

    def __call__(self, prompt, candidates):
        rows, loss = [], []
        for chunk in candidates:
            span = np.where(self.high > self.low, self.high - self.low, 1.0)
            z = np.clip(2 * (chunk - self.low) / span - 1, -1, 1)
            z = np.where(self.high > self.low, z, 0.0)
            coef = np.around(dct(z, axis=0, norm="ortho") * self.scale)
            text = "".join(map(chr, np.maximum(coef.flatten() - self.min_token, 0).astype(int)))
            fast_ids = self.bpe.encode(text).ids
            rendered = " ".join(str(i) for i in fast_ids)
            pre = self.vlm.encode("Action: ", add_special_tokens=False).ids
            act = self.vlm.encode(rendered, add_special_tokens=False).ids
            suf = self.vlm.encode("|", add_special_tokens=False).ids + [self.eos]
            rows.append(list(prompt) + pre + act + suf)
            loss.append([False] * (len(prompt) + len(pre)) + [True] * len(act) + [False] * len(suf))
        width = max(len(r) for r in rows)
        input_ids = np.array([r + [self.pad] * (width - len(r)) for r in rows], dtype=np.int64)
        attention = np.array([[1] * len(r) + [0] * (width - len(r)) for r in rows], dtype=np.int64)
        loss_mask = np.array([m + [False] * (width - len(m)) for m in loss], dtype=bool)
        return input_ids, attention, loss_mask


def bench_build(rng, quick: bool) -> list[dict]:
    vlm = advtok.load_vlm_tokenizer("qwen2.5")
    prompt = vlm.encode("Task: put the apple in the storage box, State: 12 40 7 88 3 61 0;\n")
    out = []
    for h in HORIZONS:
        data = smooth_chunks(rng, 1500, h)
        tok = advtok.fit(data, scheme="textual-fast", compat="pi-fast", normalization="quantile",
                         vocab_size=1024, vlm_tokenizer=vlm)
        own = advtok.fit(data, scheme="textual-fast", vocab_size=1024, vlm_tokenizer=vlm)
        cands = data[3][None] + rng.normal(scale=0.02, size=(M, h, D))
        ref = ReferenceStyleBatch(tok)
        got = build_batch(tok, prompt, cands, framing=FRAMING)
        want = ref(prompt, cands)
        assert np.array_equal(got.input_ids, want[0]) and np.array_equal(got.loss_mask, want[2]), h
        reps = 50 if quick else 300
        med, ratio = interleaved({
            "ref": lambda: ref(prompt, cands),
            "adv": lambda: build_batch(tok, prompt, cands, framing=FRAMING),
            "own": lambda: build_batch(own, prompt, cands, framing=FRAMING),
            "encode": lambda: tok.encode(cands),
        }, reps, warmup=5)
        out.append(dict(H=h, L=got.input_ids.shape[1], T=float(got.lengths.mean()), speedup=ratio["adv"], **med))
    return out


def bench_forward(rng, quick: bool, hidden: int = 64, layers: int = 2) -> list[dict]:
    import torch
    import transformers

    torch.manual_seed(0)
    vlm = advtok.load_vlm_tokenizer("qwen2.5")
    cfg = transformers.Qwen2Config(
        vocab_size=vlm.vocab_size, hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=2048, tie_word_embeddings=True)
    model = transformers.Qwen2ForCausalLM(cfg).eval()
    image = rng.integers(0, 150000, size=256).tolist()
    prompt = image + vlm.encode("Task: put the apple in the storage box, State: 12 40 7 88 3 61 0;\n")
    out = []
    for h in HORIZONS:
        data = smooth_chunks(rng, 1500, h)
        tok = advtok.fit(data, scheme="textual-fast", compat="pi-fast", normalization="quantile",
                         vocab_size=1024, vlm_tokenizer=vlm)
        cands = data[3][None] + rng.normal(scale=0.02, size=(M, h, D))
        b = build_batch(tok, prompt, cands, framing=FRAMING)
        inputs = b.model_inputs()

        def full():
            with torch.no_grad():
                return scores(model(**inputs).logits, b)

        def full_keep():
            with torch.no_grad():
                return scores(model(**inputs, logits_to_keep=b.logits_to_keep).logits, b)

        def shared():
            return shared_prefix_scores(model, b)

        s_full, s_keep, s_shared = full(), full_keep(), shared()
        assert np.allclose(s_keep, s_full, rtol=1e-4) and np.allclose(s_shared, s_full, rtol=1e-4), h
        reps = 3 if quick else 7
        med, ratio = interleaved({"full": full, "keep": full_keep, "shared": shared}, reps)
        out.append(dict(H=h, P=len(prompt), L=b.input_ids.shape[1], r_keep=ratio["keep"],
                        r_shared=ratio["shared"], **med))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--skip-model", action="store_true", help="only the batch-building benchmark")
    parser.add_argument("--horizons", default="5,16,32", help="comma list of H (default 5,16,32)")
    parser.add_argument("--hidden", type=int, default=64, help="hidden size of the tiny model (default 64)")
    parser.add_argument("--layers", type=int, default=2, help="layers of the tiny model (default 2)")
    args = parser.parse_args()
    global HORIZONS
    HORIZONS = tuple(int(h) for h in args.horizons.split(","))
    warnings.simplefilter("ignore", ClipWarning)
    rng = np.random.default_rng(0)

    print(f"## Building a textual-fast verification batch (M={M}, D={D}, qwen2.5, openpi framing)\n")
    print("| H | row length L | action tokens T (mean) | reference-style path | advtok build_batch | speed-up "
          "| of which tok.encode | advtok BPE (compat=None) build_batch |")
    print("|---|---|---|---|---|---|---|---|")
    for r in bench_build(rng, args.quick):
        print(f"| {r['H']} | {r['L']} | {r['T']:.1f} | {r['ref'] * 1e3:.3f} ms | {r['adv'] * 1e3:.3f} ms "
              f"| {r['speedup']:.1f}x | {r['encode'] * 1e3:.3f} ms | {r['own'] * 1e3:.3f} ms |")
    if args.skip_model:
        return
    try:
        import torch
        import transformers  # noqa: F401
    except ImportError:
        print("\n(torch/transformers not installed: forward-pass benchmark skipped; see tests/install-heavy.sh)")
        return
    print(f"\n## Tiny Qwen2 (hidden {args.hidden}, {args.layers} layers, vocab 151665) forward + scores, M={M}, "
          f"CPU, {torch.get_num_threads()} threads\n")
    print("| H | prompt P | row length L | full batch, all logits | full batch, logits_to_keep | shared prefix "
          "| logits_to_keep vs all logits | shared vs all logits | shared vs logits_to_keep |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in bench_forward(rng, args.quick, args.hidden, args.layers):
        print(f"| {r['H']} | {r['P']} | {r['L']} | {r['full'] * 1e3:.0f} ms | {r['keep'] * 1e3:.0f} ms "
              f"| {r['shared'] * 1e3:.0f} ms | {r['r_keep']:.2f}x | {r['r_shared']:.2f}x "
              f"| {r['r_shared'] / r['r_keep']:.2f}x |")


if __name__ == "__main__":
    main()
