"""Benchmark: how reliable is ADV verification, per action code, on real robot data?

For each of the four codes (bins, fast, vla0, textual-fast):

1. Fit the tokenizer on the training episodes of one shared dataset (default
   dobot-cr5-81, H = 10), with ONE quantile normalizer fitted on those frames
   for all codes, so that noise in normalized units means the same for each.
2. Train a tiny causal LM (transformers Qwen2, 2 layers, width 64) from the same
   seed for the same number of steps on co-training rows built by
   ``advtok.verify.training_batch``: a prompt (the previous action, 32 bins per
   dim, as prompt tokens) then ``[SEP] action ids [END]``; the loss counts the
   action ids and [END].
3. On held-out episodes, draft M = 16 candidates per chunk: the clean chunk and
   15 copies with Gaussian noise of std sigma in normalized units, for sigma in
   {0.01, 0.05, 0.1, 0.2}; the same noise for every code. Score them with
   ``build_batch`` + ``scores`` (the mean NLL of each candidate's own action
   ids) and rank them.

Reported per code and sigma: how often the clean chunk is chosen, its mean rank
(1 is best), the RMSE of the chosen chunk against the clean one (normalized
units), the share of noisy drafts whose ids equal the clean chunk's (the code
cannot tell them apart; ties are broken at random), and the paper's K-th-best
curve: the mean RMSE of the K-th ranked candidate for K = 1..16 (a good
verifier makes it rise with K). The mean RMSE of a random pick is the baseline.

Each code's ids are renumbered into a compact vocabulary (the ids seen in
training, plus one id for unseen ones) so that a tiny LM trains in seconds;
for vla0 and textual-fast that is a few digit ids of Qwen2.5's vocabulary.
This is a measurement on a toy verifier, not a test.

Run: python benchmarks/bench_verify_reliability.py [--quick] [--dataset NAME] [--steps N]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import transformers

import advtok
from advtok.errors import ClipWarning
from advtok.lerobot import full_window_starts, open_dataset, read_actions
from advtok.stages import Normalizer
from advtok.verify import Framing, build_batch, scores, training_batch

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
CODES = ("bins", "fast", "vla0", "textual-fast")
SIGMAS = (0.01, 0.05, 0.1, 0.2)
M, H = 16, 10
STATE_BINS = 32
SPECIALS = ("BOS", "SEP", "END", "UNK", "PAD")


def load_chunks(name: str):
    """Full H-step windows (stride 2) per episode, and each window's previous action (the prompt)."""
    src = open_dataset(SHARED / name, action_key=json.loads((SHARED / name / "PROVENANCE.json").read_text())
                       .get("action_key", "action"))
    chunks, prev, episode = [], [], []
    for f in src.files:
        actions = read_actions(src, f)
        for ep in f.episodes:
            starts = full_window_starts([(ep.start + 1, ep.stop)], H, stride=2)  # +1: every window has a previous action
            for s in starts:
                chunks.append(actions[s : s + H])
                prev.append(actions[s - 1])
                episode.append(ep.index)
    return np.stack(chunks), np.stack(prev), np.asarray(episode)


class Code:
    """One code's tokenizer, its compact vocabulary and its tiny LM."""

    def __init__(self, scheme, train_chunks, normalizer, qwen):
        kw = {"vlm_tokenizer": qwen} if scheme in ("vla0", "textual-fast") else {}
        if scheme in ("fast", "textual-fast"):
            kw["vocab_size"] = 512
        self.scheme = scheme
        self.tok = advtok.fit(train_chunks, scheme=scheme, normalization=normalizer, **kw)
        flat, _ = self.tok.encode_flat(train_chunks)
        seen = np.unique(flat)
        self.lut = np.full(self.tok.vocab_size + 1, len(seen), dtype=np.int64)  # unseen ids -> UNK
        self.lut[seen] = np.arange(len(seen))
        base = len(seen)
        self.special = {name: base + i for i, name in enumerate(SPECIALS)}  # UNK is base + 3 == len(seen) + 3
        self.lut[self.lut == base] = self.special["UNK"]
        self.state0 = base + len(SPECIALS)
        self.vocab = self.state0 + STATE_BINS * normalizer.action_dim
        self.model = None

    def id_map(self, ids):
        return self.lut[np.minimum(ids, len(self.lut) - 1)]

    def framing(self, loss):
        return Framing(prefix=[self.special["SEP"]], suffix=[self.special["END"]], loss=loss)

    def prompts(self, prev_z):
        """[BOS] + the previous action, STATE_BINS bins per dim, one prompt token per dim."""
        b = np.clip(((prev_z + 1) / 2 * STATE_BINS).astype(int), 0, STATE_BINS - 1)
        ids = self.state0 + np.arange(prev_z.shape[1]) * STATE_BINS + b
        return [np.concatenate([[self.special["BOS"]], row]) for row in ids]


def make_model(vocab, seed=0):
    torch.manual_seed(seed)
    cfg = transformers.Qwen2Config(vocab_size=vocab, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                   num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024,
                                   tie_word_embeddings=True)
    return transformers.Qwen2ForCausalLM(cfg)


def train(code: Code, chunks, prompts, steps, batch_size, seed=0):
    ids, lengths = code.tok.encode_padded(chunks)
    model = make_model(code.vocab, seed)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    rng = np.random.default_rng(seed)
    model.train()
    t0 = time.perf_counter()
    losses = []
    for step in range(steps):
        pick = rng.choice(len(chunks), batch_size, replace=False)
        b = training_batch(code.tok, [prompts[i] for i in pick], ids[pick], lengths[pick],
                           framing=code.framing("actions+suffix"), id_map=code.id_map, pad_id=code.special["PAD"])
        out = model(**{k: torch.from_numpy(v) for k, v in b.items()})
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        sched.step()
        losses.append(out.loss.item())
    code.model = model.eval()
    return float(np.mean(losses[-20:])), time.perf_counter() - t0


def rmse(a, b):
    return np.sqrt(((a - b) ** 2).mean(axis=(-2, -1)))


def evaluate(code: Code, normalizer, z_clean, prompts, noise):
    """Per sigma: the clean chunk's rank and the RMSE of every rank (K = 1..M), over the held-out chunks."""
    out = {}
    for si, sigma in enumerate(SIGMAS):
        ranks, kth, same = [], [], []
        for n in range(len(z_clean)):
            z = np.concatenate([z_clean[n][None], z_clean[n][None] + sigma * noise[n]])  # index 0 is clean
            perm = noise_perm(n)
            drafts = normalizer.denormalize(z[perm])
            ids = [t.tolist() for t in code.tok.encode(normalizer.denormalize(z))]
            same.append(np.mean([t == ids[0] for t in ids[1:]]))  # noisy drafts the code cannot tell from clean
            b = build_batch(code.tok, prompts[n], drafts, pad_id=code.special["PAD"], framing=code.framing("actions"),
                            id_map=code.id_map)
            with torch.no_grad():
                c = scores(code.model(**b.model_inputs()).logits, b, log=True)
            order = sorted(range(M), key=lambda m: (c[m], m))
            ranks.append(order.index(int(np.flatnonzero(perm == 0)[0])) + 1)
            kth.append(rmse(z[perm][order], z_clean[n][None]))
        ranks, kth = np.asarray(ranks), np.asarray(kth)
        out[sigma] = {"clean_chosen": float((ranks == 1).mean()), "mean_rank": float(ranks.mean()),
                      "chosen_rmse": float(kth[:, 0].mean()), "random_rmse": float(kth.mean()),
                      "same_ids_as_clean": float(np.mean(same)),
                      "kth_rmse": kth.mean(axis=0).tolist()}
    return out


def noise_perm(n):
    return np.random.default_rng(1000 + n).permutation(M)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="dobot-cr5-81")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--eval", type=int, default=100, help="held-out chunks scored per sigma")
    ap.add_argument("--quick", action="store_true", help="60 steps, 16 held-out chunks")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.eval = 30, 8
    warnings.simplefilter("ignore", ClipWarning)  # noisy drafts leave the fitted range; that is the point
    torch.set_num_threads(1)  # a width-64 model gains nothing from more; on a shared machine it loses
    chunks, prev, episode = load_chunks(args.dataset)
    eps = np.unique(episode)
    held = eps[int(len(eps) * 0.8):]
    test = np.isin(episode, held)
    normalizer = Normalizer.fit(chunks[~test].reshape(-1, chunks.shape[-1]), mode="quantile")
    z_prev = np.clip(normalizer.normalize(prev), -1, 1)
    rng = np.random.default_rng(0)
    test_idx = np.sort(rng.choice(np.flatnonzero(test), min(args.eval, int(test.sum())), replace=False))
    z_clean = np.clip(normalizer.normalize(chunks[test_idx]), -1, 1)
    noise = rng.normal(size=(len(test_idx), M - 1) + chunks.shape[1:])
    qwen = advtok.load_vlm_tokenizer("qwen2.5")
    print(f"{args.dataset}: {len(chunks)} chunks (H={H}, D={chunks.shape[-1]}), {len(eps) - len(held)} train / "
          f"{len(held)} held-out episodes; {args.steps} steps x {args.batch}; {len(test_idx)} held-out chunks x M={M}")
    results = {}
    for scheme in CODES:
        code = Code(scheme, chunks[~test], normalizer, qwen)
        train_prompts = code.prompts(z_prev[~test])
        loss, secs = train(code, chunks[~test], train_prompts, args.steps, args.batch)
        t0 = time.perf_counter()
        res = evaluate(code, normalizer, z_clean, code.prompts(z_prev[test_idx]), noise)
        tokens = float(np.mean(code.tok.encode_flat(chunks[test_idx])[1]))
        results[scheme] = {"final_train_loss": loss, "train_seconds": secs, "eval_seconds": time.perf_counter() - t0,
                           "tokens_per_chunk": tokens, "vocab": code.vocab, "by_sigma": res}
        print(f"{scheme:>12}: {tokens:5.1f} tokens/chunk, vocab {code.vocab}, loss {loss:.3f}, train {secs:.0f} s")
        for sigma, r in res.items():
            print(f"{'':>14}sigma {sigma:<5} clean chosen {r['clean_chosen']:.2f}  mean rank {r['mean_rank']:5.2f}  "
                  f"chosen RMSE {r['chosen_rmse']:.4f}  (random {r['random_rmse']:.4f})  "
                  f"drafts with the clean ids {r['same_ids_as_clean']:.2f}")
    print("\nK-th best RMSE (K = 1, 2, 4, 8, 16), sigma 0.1:")
    for scheme, r in results.items():
        k = r["by_sigma"][0.1]["kth_rmse"]
        print(f"{scheme:>12}: " + "  ".join(f"{k[i - 1]:.4f}" for i in (1, 2, 4, 8, 16)))
    if args.json:
        args.json.write_text(json.dumps({"args": {k: (str(v) if isinstance(v, Path) else v)
                                                  for k, v in vars(args).items()}, "results": results}, indent=1))


if __name__ == "__main__":
    main()
