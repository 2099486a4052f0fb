"""Round-trip metrics of one fitted tokenizer on a batch of action chunks.

Everything here works on plain numpy chunks ``(N, H, D)`` in raw (physical)
units, so it runs the same on a LeRobot dataset, a ``.npy`` file or synthetic
data. The result is a plain dict of JSON types.

Error is measured twice:

* **normalized**: in the tokenizer's own normalized space (its affine map onto
  [-1, 1]), against the original before any clipping. This is the space the
  quantization bounds of the contract are stated in, and the one that compares
  across robots. The bounds hold for what the code can represent: a chunk that
  lost a value to clipping (bins and vla0 clip beyond the fitted range, FAST only
  beyond its escapes' reach) counts as over the bound whatever its error, since
  its physical error is not what the bound promises.
* **physical**: in the dataset's units (radians, servo ticks, ...), against the
  unclipped original, so clipping by the normalizer shows up as error here.
* **scaled**: the physical error divided by half of each dim's 1st..99th
  percentile range of the scored data (:func:`data_scale`). It is the same for
  every tokenizer scored on the same chunks, so it is the one to compare
  schemes, dims and sweep settings with; clipping counts as error.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import Any, Callable, Sequence

import numpy as np

from advtok.codes import CODES
from advtok.errors import ClipWarning, ShapeError
from advtok.lerobot.stats import chunk_error, clip_policy, unclipped_normalize

# Tolerance added to the quantization bounds: decode runs through float64 DCTs
# and denormalization, which are exact only to a few ulps.
BOUND_TOL = 1e-6


def dim_labels(dim_names: Sequence[str] | None, d: int) -> list[str]:
    """``dim_names`` when there are ``d`` of them, else ``dim_0..dim_{d-1}``."""
    return list(dim_names) if dim_names is not None and len(dim_names) == d else [f"dim_{j}" for j in range(d)]


def tokenizer_params(tok) -> dict[str, Any]:
    """The knobs that distinguish one fitted tokenizer from another, for labels and JSON.

    ``vocab_size`` is the id space the ids live in (the VLM's for text schemes);
    FAST's own BPE vocabulary setting is ``bpe_vocab_size``.
    """
    out: dict[str, Any] = {"scheme": tok.scheme}
    for name, value in tok.params.items():
        if isinstance(value, (np.integer, np.floating)):
            value = value.item()
        if value is None or isinstance(value, (bool, int, float, str)):
            out["bpe_vocab_size" if name == "vocab_size" else name] = value
    out["vocab_size"] = int(tok.vocab_size)
    out["normalization"] = None if tok.normalizer is None else tok.normalizer.mode
    if tok.vlm is not None:
        out["vlm_tokenizer"] = tok.vlm.name
    if tok.compat:
        out["compat"] = tok.compat
    return out


def scheme_label(params: dict[str, Any]) -> str:
    """A short human name such as ``fast (scale 10)`` or ``bins (256)``."""
    cls = CODES.get(params.get("scheme"))
    return cls.label(params) if cls else str(params.get("scheme", "?"))


def round_trip_bound(tok, horizon: int, action_dim: int) -> dict[str, Any]:
    """The quantization bound a correct round trip stays within, in normalized units.

    Returns ``{"kind": "l2", "value": b}`` (FAST: the whole chunk's L2 error) or
    ``{"kind": "max_abs", "value": b}`` (bins, vla0: every scalar).

    >>> import advtok, numpy as np
    >>> round_trip_bound(advtok.fit(np.zeros((4, 16, 6)), scheme="fast"), 16, 6)["kind"]
    'l2'
    """
    own = tok.code.bound(horizon, action_dim)
    return {"kind": "max_abs" if own["kind"] == "max_abs" else "l2", "value": float(own["value"])}


def clipped_chunks(tok, chunks: np.ndarray) -> np.ndarray:
    """(N,) True for chunks whose normalization clips a value. (A value past the code's range, FAST's
    escape reach, decodes far enough off that the error itself is over the bound.)"""
    if tok.normalizer is None:
        return np.zeros(len(chunks), dtype=bool)
    return tok.normalizer.clipped(chunks).reshape(len(chunks), -1).any(axis=1)


def chunk_bound_excess(tok, chunks: np.ndarray, decoded: np.ndarray) -> np.ndarray:
    """Per chunk: error minus its bound (> 0 means out of bounds).

    ``decoded`` rows that are NaN (decode failures) give ``inf``.
    """
    stat = chunk_error(tok, chunks, decoded)
    stat = np.where(np.isfinite(stat), stat, np.inf)
    excess = stat - (round_trip_bound(tok, *chunks.shape[1:])["value"] + BOUND_TOL)
    # A clipped chunk is over the bound even when the clipped amount is small: the bound is the
    # code's promise for what it can represent, and this chunk's data was not.
    return np.where(clipped_chunks(tok, chunks), np.maximum(excess, np.finfo(float).tiny), excess)


def data_scale(chunks: np.ndarray) -> dict[str, list[float]]:
    """Per-dim reference scale of the scored data: q01, q99 and half their distance.

    A dim whose q01 == q99 (constant) gets a half range of 1, i.e. its scaled
    error is in raw units.

    >>> data_scale(np.array([[[0.0, 5.0], [2.0, 5.0]]]))["half_range"]
    [0.98, 1.0]
    """
    flat = np.asarray(chunks, dtype=np.float64).reshape(-1, np.shape(chunks)[-1])
    q01, q99 = np.quantile(flat, 0.01, axis=0), np.quantile(flat, 0.99, axis=0)
    half = (q99 - q01) / 2.0
    half = np.where(half > 0, half, 1.0)
    return {"q01": q01.tolist(), "q99": q99.tolist(), "half_range": half.tolist()}


def error_stats(err: np.ndarray, dim_names: Sequence[str]) -> dict[str, Any]:
    """RMSE, MAE and max abs error overall and per dim of an error array ``(N, H, D)``."""
    d = err.shape[-1]
    if err.shape[0] == 0:
        nan = [None] * d
        return {"rmse": None, "mae": None, "max_abs": None,
                "per_dim": {"names": list(dim_names), "rmse": nan, "mae": nan, "max_abs": nan}}
    flat = err.reshape(-1, d)
    sq = flat ** 2
    ab = np.abs(flat)
    return {
        "rmse": float(np.sqrt(sq.mean())),
        "mae": float(ab.mean()),
        "max_abs": float(ab.max()),
        "per_dim": {
            "names": list(dim_names),
            "rmse": np.sqrt(sq.mean(axis=0)).tolist(),
            "mae": ab.mean(axis=0).tolist(),
            "max_abs": ab.max(axis=0).tolist(),
        },
    }


def length_histogram(lengths: np.ndarray, max_bars: int = 40) -> dict[str, list]:
    """Token-length histogram as ``edges`` (len k+1) and ``counts`` (len k), integer-aligned."""
    if lengths.size == 0:
        return {"edges": [0, 1], "counts": [0]}
    lo, hi = int(lengths.min()), int(lengths.max())
    width = max(1, math.ceil((hi - lo + 1) / max_bars))
    edges = list(range(lo, hi + width + 1, width))
    counts, _ = np.histogram(lengths, bins=edges)
    return {"edges": edges, "counts": counts.tolist()}


def _percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else 0.0


def _frame_ref(frame_ids, i: int) -> dict[str, Any]:
    ref: dict[str, Any] = {"chunk": int(i)}
    if frame_ids is not None:
        ref.update({k: int(v[i]) for k, v in frame_ids.items()})
    return ref


def _distinct_worst(ranked: np.ndarray, ok: np.ndarray, frame_ids, horizon: int, n: int) -> list[int]:
    """The first ``n`` of ``ranked`` whose chunks do not overlap an already chosen one.

    Neighbouring frames share most of their chunk, so without this the list
    would show one bad moment five times over.
    """
    if n <= 0:
        return []
    if not frame_ids or "episode_index" not in frame_ids:
        return [int(j) for j in ranked[:n]]
    row = frame_ids.get("row", np.arange(len(frame_ids["episode_index"])))
    chosen: list[int] = []
    for j in ranked:
        i = ok[j]
        ep, r = frame_ids["episode_index"][i], row[i]
        if any(frame_ids["episode_index"][ok[c]] == ep and abs(row[ok[c]] - r) < horizon for c in chosen):
            continue
        chosen.append(int(j))
        if len(chosen) == n:
            break
    return chosen


def decode_shape(tok, horizon: int, action_dim: int) -> dict:
    """The chunk shape to pass to ``tok.decode`` where the tokenizer records none (reference pi-FAST folders)."""
    return {} if getattr(tok, "horizon", None) else {"horizon": horizon, "action_dim": action_dim}


def round_trip(tok, chunks: np.ndarray):
    """Encode ``chunks`` (N, H, D) with ``tok`` and decode them again: ``(ids, decoded, valid, encode
    seconds, decode seconds)``, where ``decoded`` (N, H, D) is float64 and ``valid`` (N,) marks the chunks
    that decoded. Each chunk's ids and decode depend on that chunk alone, so slices give the same values.
    """
    n, h, d = chunks.shape
    with warnings.catch_warnings():
        # Clipping is counted apart (clip_counts) and shown in the report; the warning would repeat it.
        warnings.simplefilter("ignore", ClipWarning)
        t0 = time.perf_counter()
        ids = tok.encode(chunks)
        enc_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    decoded, valid = tok.decode(ids, on_error="mask", **decode_shape(tok, h, d))
    dec_s = time.perf_counter() - t0
    return ids, np.asarray(decoded, dtype=np.float64), np.asarray(valid, dtype=bool), enc_s, dec_s


def evaluate(
    tok,
    chunks: np.ndarray,
    *,
    dim_names: Sequence[str] | None = None,
    frame_ids: dict[str, np.ndarray] | None = None,
    n_worst: int = 5,
    n_traj_dims: int = 3,
    name: str | None = None,
    half_range: Sequence[float] | None = None,
    codec: Callable | None = None,
) -> dict[str, Any]:
    """Encode and decode ``chunks`` with ``tok`` and measure what the round trip costs.

    ``codec`` runs the round trip (:func:`round_trip`'s signature and result), in this
    process by default; ``advtok.report.dataset`` passes one that runs it as engine tasks.

    ``half_range`` (D,) is the scale of the ``scaled`` error space; by default
    :func:`data_scale` of ``chunks``. Pass the same one to compare tokenizers.

    ``frame_ids`` maps names such as ``index``, ``episode_index``, ``frame_index``
    to arrays of length N, so the worst chunks can be named by frame.

    >>> import advtok, numpy as np
    >>> x = np.random.default_rng(0).normal(size=(64, 8, 2))
    >>> m = evaluate(advtok.fit(x, scheme="bins"), x)
    >>> m["tokens"]["naive"], m["decode_failures"]["count"]
    (16, 0)
    """
    chunks = np.asarray(chunks, dtype=np.float64)
    if chunks.ndim != 3:
        raise ShapeError(f"expected action chunks of shape (N, H, D), got shape {chunks.shape}")
    n, h, d = chunks.shape
    names = dim_labels(dim_names, d)

    ids, decoded, valid, enc_s, dec_s = (codec or round_trip)(tok, chunks)
    lengths = np.array([len(s) for s in ids], dtype=np.int64)

    ok = np.flatnonzero(valid)
    # In normalized units, against the original before any clipping (raw values without normalization).
    norm = unclipped_normalize(tok)
    err_n = np.asarray(norm(decoded[ok]), dtype=np.float64) - np.asarray(norm(chunks[ok]), dtype=np.float64)
    err_p = decoded[ok] - chunks[ok]
    half = np.asarray(half_range if half_range is not None else data_scale(chunks)["half_range"], dtype=np.float64)
    err_s = err_p / half

    # Worst chunks by scaled RMSE: comparable across dims, and clipping counts.
    per_chunk = np.sqrt(np.mean(err_s.reshape(len(ok), -1) ** 2, axis=1)) if len(ok) else np.zeros(0)
    order = _distinct_worst(np.argsort(-per_chunk, kind="stable"), ok, frame_ids, h, n_worst)
    worst = [{**_frame_ref(frame_ids, int(ok[j])),
              "rmse": float(per_chunk[j]),
              "max_abs": float(np.abs(err_s[j]).max()),
              "rmse_normalized": float(np.sqrt(np.mean(err_n[j] ** 2))),
              "max_abs_physical": float(np.abs(err_p[j]).max()),
              "tokens": int(lengths[ok[j]])} for j in order]

    trajectory = None
    if len(order):
        j = int(order[0])
        dim_err = np.sqrt(np.mean(err_s[j] ** 2, axis=0))
        dims = [int(k) for k in np.argsort(-dim_err, kind="stable")[:n_traj_dims]]
        trajectory = {
            "chunk": int(ok[j]),
            "dims": dims,
            "dim_names": [names[k] for k in dims],
            "original": chunks[ok[j]][:, dims].T.tolist(),
            "reconstructed": decoded[ok[j]][:, dims].T.tolist(),
        }

    excess = chunk_bound_excess(tok, chunks[ok], decoded[ok])
    within = {"bound": round_trip_bound(tok, h, d), "out_of_bound": int(np.sum(excess > 0)),
              "out_of_bound_chunks": [int(ok[k]) for k in np.flatnonzero(excess > 0)[:20]]}

    clip = tok.clip_counts(chunks)
    norm_clip = np.asarray(clip.get("normalization", np.zeros(d)), dtype=np.int64).reshape(-1)
    code_clip = int(np.asarray(clip.get("code_range", 0)).sum())

    all_ids = np.concatenate([np.asarray(s, dtype=np.int64) for s in ids]) if n else np.zeros(0, np.int64)
    uniq, counts = np.unique(all_ids, return_counts=True)
    p = counts / max(1, counts.sum())
    entropy = float(-(p * np.log2(p)).sum()) if p.size else 0.0
    vocab_size = int(getattr(tok, "vocab_size", 0) or 0)

    failed = np.flatnonzero(~valid)
    params = tokenizer_params(tok)
    naive = h * d
    mean_len = float(lengths.mean()) if n else 0.0
    return {
        "name": name or scheme_label(params),
        "scheme": tok.scheme,
        "params": params,
        "n_chunks": int(n),
        "tokens": {
            "naive": int(naive),
            "mean": mean_len,
            "p50": _percentile(lengths, 50),
            "p95": _percentile(lengths, 95),
            "min": int(lengths.min()) if n else 0,
            "max": int(lengths.max()) if n else 0,
            "total": int(lengths.sum()),
            "compression": float(naive / mean_len) if mean_len else None,
            "histogram": length_histogram(lengths),
        },
        "error": {
            "scaled": {**error_stats(err_s, names), "half_range": half.tolist()},
            "normalized": error_stats(err_n, names),
            "physical": error_stats(err_p, names),
        },
        "worst_chunks": worst,
        "worst_trajectory": trajectory,
        "bound": within,
        "clipping": {
            "policy": clip_policy(tok),
            "beyond_range": clip_policy(tok, short=True),
            "clips": bool(getattr(getattr(tok, "normalizer", None), "clip", False)),
            "normalization": int(norm_clip.sum()),
            "normalization_per_dim": norm_clip.tolist(),
            "normalization_share": float(norm_clip.sum() / max(1, n * h * d)),
            "code_range": code_clip,
        },
        "vocab": {
            "size": vocab_size,
            "used": int(uniq.size),
            "share_used": float(uniq.size / vocab_size) if vocab_size else None,
            "entropy_bits": entropy,
            "max_entropy_bits": float(math.log2(uniq.size)) if uniq.size > 1 else 0.0,
        },
        "decode_failures": {
            "count": int(failed.size),
            "chunks": [_frame_ref(frame_ids, int(i)) for i in failed[:20]],
        },
        "throughput": {
            "encode_chunks_per_s": float(n / enc_s) if enc_s > 0 else None,
            "decode_chunks_per_s": float(n / dec_s) if dec_s > 0 else None,
        },
    }
