"""Side-by-side reports: several tokenizers scored on the same action chunks.

:func:`report_chunks` works on numpy chunks; :func:`advtok.report.report_dataset`
reads a LeRobot dataset first. Both return one JSON-serialisable dict, which the
terminal table and the HTML page render.
"""

from __future__ import annotations

import json
import platform
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

import advtok
from advtok import fs
from advtok.atomic import write_file
from advtok.codes import CODES
from advtok.errors import AdvtokError, ShapeError
from advtok.report.check import EncodedDataset, is_encoded
from advtok.lerobot import engines
from advtok.report.dataset import DatasetChunks, engine_codec
from advtok.report.metrics import data_scale, dim_labels, evaluate
from advtok.report.sweep import SweepSpec, cheapest_meeting, parse_sweep, run_sweep

REPORT_FORMAT = 1


def parse_schemes(text: str | Sequence[str] | None) -> list[str]:
    """``"bins,fast"`` -> ``["bins", "fast"]``, checking each name.

    >>> parse_schemes("fast, bins")
    ['fast', 'bins']
    """
    if text is None:
        return []
    parts = text.split(",") if isinstance(text, str) else [p for t in text for p in t.split(",")]
    out = []
    for p in (p.strip() for p in parts):
        if not p:
            continue
        if p not in CODES:
            raise AdvtokError(f"unknown scheme {p!r}: expected a comma-separated list of {', '.join(CODES)}")
        if p not in out:
            out.append(p)
    return out


def holdout_mask(n: int, frame_ids: dict | None, fraction: float) -> np.ndarray:
    """True for the chunks to fit on; the rest (about ``fraction``) are held out for scoring.

    Whole episodes are held out, spread evenly over the dataset; with one
    episode (or plain arrays) the last ``fraction`` of the chunks is.

    >>> holdout_mask(6, {"episode_index": np.array([0, 0, 1, 1, 2, 2])}, 0.3).tolist()
    [True, True, False, False, True, True]
    >>> holdout_mask(5, None, 0.4).tolist()
    [True, True, True, False, False]
    """
    ep = None if frame_ids is None else frame_ids.get("episode_index")
    if ep is not None:
        ep = np.asarray(ep)
        eps = np.unique(ep)
        if len(eps) >= 2:
            k = min(len(eps) - 1, max(1, int(round(fraction * len(eps)))))
            held = eps[np.unique(np.round(np.linspace(0, len(eps) - 1, k + 2)[1:-1]).astype(int))]
            return ~np.isin(ep, held)
    cut = n - max(1, int(round(fraction * n)))
    if cut < 1:
        raise AdvtokError(f"--holdout {fraction:g} leaves nothing to fit on ({n} chunks); lower it or drop it")
    return np.arange(n) < cut


def _holdout_info(fraction: float, ids: dict | None, n_fit: int) -> dict | None:
    if not fraction:
        return None
    eps = None if not ids or "episode_index" not in ids else sorted({int(e) for e in ids["episode_index"]})
    return {"fraction": float(fraction), "chunks_fitted": int(n_fit), "episodes_scored": eps}


def _unique_names(results: list[dict]) -> None:
    """Two tokenizers with the same label (say, two fast scale-10 folders) get their folder name added."""
    seen = Counter(m["name"] for m in results)
    for m in results:
        if seen[m["name"]] > 1:
            tag = Path(m["source"]).name if not m.get("fitted_here") else "fitted here"
            m["name"] = f'{m["name"]} · {tag}'
    names = [m["name"] for m in results]
    for i, m in enumerate(results):  # still equal (same folder name twice): number them
        if names.count(m["name"]) > 1:
            m["name"] = f'{m["name"]} #{names[:i + 1].count(names[i])}'


def report_chunks(
    chunks: np.ndarray | Callable[[int], tuple[np.ndarray, dict | None]],
    *,
    tokenizers: Sequence[Any] = (),
    schemes: Sequence[str] | str | None = None,
    horizon: int | None = None,
    vlm_tokenizer: str | None = None,
    normalization: Any = None,
    sweeps: Sequence[str | SweepSpec] = (),
    target_rmse: float | None = None,
    dim_names: Sequence[str] | None = None,
    frame_ids: dict[str, np.ndarray] | None = None,
    source: dict[str, Any] | None = None,
    n_worst: int = 5,
    holdout: float = 0.0,
    codec: Callable | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Score fitted ``tokenizers`` and freshly fitted ``schemes`` on the same chunks.

    ``chunks`` is an array ``(N, H, D)`` in raw units, or a function
    ``horizon -> (chunks, frame_ids)`` when tokenizers of different horizons are
    compared on one dataset. Tokenizers named by ``schemes`` (and sweeps) are
    fitted on the chunks they are scored on (in-sample), or with ``holdout=f``
    on the other episodes while every tokenizer is scored on a fraction ``f``
    of the episodes (see :func:`holdout_mask`). ``engine="ray"`` runs the round
    trips as Ray tasks (see :func:`report_dataset`); ``codec`` is the round trip
    itself (``advtok.report.metrics.round_trip`` by default).

    >>> import numpy as np
    >>> x = np.cumsum(np.random.default_rng(0).normal(size=(200, 10, 3)), axis=1)
    >>> r = report_chunks(x, schemes="bins,fast", sweeps=["bins=16,64,256"], target_rmse=0.05)
    >>> [s["scheme"] for s in r["schemes"]], r["target"]["sweeps"][0]["value"]
    (['bins', 'fast'], 64)
    """
    if codec is None and engines.check_engine(engine, ray_address) == "ray":  # the same call, its round trips as tasks
        with engine_codec(engine, ray_address, progress) as (_, codec):
            return report_chunks(chunks, tokenizers=tokenizers, schemes=schemes, horizon=horizon,
                                 vlm_tokenizer=vlm_tokenizer, normalization=normalization, sweeps=sweeps,
                                 target_rmse=target_rmse, dim_names=dim_names, frame_ids=frame_ids, source=source,
                                 n_worst=n_worst, holdout=holdout, codec=codec)
    scheme_list = parse_schemes(schemes)
    specs = [s if isinstance(s, SweepSpec) else parse_sweep(s) for s in sweeps]
    given = [(advtok.load(t), str(t)) if isinstance(t, (str, bytes)) or hasattr(t, "__fspath__") else (t, "given")
             for t in tokenizers]  # (tokenizer, where it came from)
    toks = [tok for tok, _ in given]
    if not toks and not scheme_list and not specs:
        raise AdvtokError(
            f"nothing to report: expected --tokenizer TOKDIR and/or --schemes {','.join(CODES)} "
            "(or a --sweep)"
        )
    if target_rmse is not None and not target_rmse > 0:
        raise AdvtokError(f"--target-rmse must be a positive number (scaled RMSE, e.g. 0.01), got {target_rmse}")

    cache: dict[int, tuple[np.ndarray, dict | None]] = {}

    def chunks_for(h: int):  # h is never None: default_h falls back to 10
        if callable(chunks):
            if h not in cache:
                cache[h] = chunks(int(h))
            return cache[h]
        arr = np.asarray(chunks, dtype=np.float64)
        if arr.ndim != 3:
            raise ShapeError(f"expected action chunks of shape (N, H, D), got shape {arr.shape}")
        if arr.shape[1] != h:
            raise AdvtokError(
                f"the chunks have horizon {arr.shape[1]} but horizon {h} was asked for; "
                "pass chunks of that horizon or drop --horizon"
            )
        return arr, frame_ids

    default_h = horizon  # for the schemes fitted here and tokenizers that record no horizon
    if default_h is None:
        hs = [t.horizon for t in toks if getattr(t, "horizon", None)]
        default_h = hs[0] if hs else (None if callable(chunks) else np.asarray(chunks).shape[1])
    if default_h is None:
        default_h = 10  # lerobot-train-tokenizer's default action horizon

    if not 0.0 <= float(holdout) < 1.0:
        raise AdvtokError(f"--holdout must be a fraction in [0, 1), got {holdout}; e.g. 0.2 scores on a fifth "
                          "of the episodes and fits on the rest")

    def scored(h):
        """The chunks every tokenizer is scored on (the held-out part, or all)."""
        x, ids = chunks_for(h)
        if not holdout:
            return x, ids
        keep = ~holdout_mask(x.shape[0], ids, holdout)
        return x[keep], (None if ids is None else {k: np.asarray(v)[keep] for k, v in ids.items()})

    def fitting(h):
        """The chunks the schemes and sweeps fitted here are trained on."""
        x, ids = chunks_for(h)
        return x if not holdout else x[holdout_mask(x.shape[0], ids, holdout)]

    def fit(x, scheme, **kw):
        """``advtok.fit`` with this report's VLM tokenizer (text schemes) and normalization."""
        if CODES[scheme].TEXT:
            kw.setdefault("vlm_tokenizer", vlm_tokenizer or "qwen2.5")
        if normalization is not None:
            kw.setdefault("normalization", normalization)
        return advtok.fit(x, scheme=scheme, **kw)

    # One reference scale for every tokenizer, so their scaled errors compare.
    scale_ref = data_scale(scored(default_h)[0])
    half = scale_ref["half_range"]
    results, notes = [], []

    def score(tok, x, ids, source: str, fitted_here: bool) -> None:
        m = evaluate(tok, x, dim_names=dim_names, frame_ids=ids, n_worst=n_worst, half_range=half, codec=codec)
        results.append({**m, "horizon": int(x.shape[1]), "source": source, "fitted_here": fitted_here})

    for tok, src in given:
        h = getattr(tok, "horizon", None) or horizon or default_h  # a fitted horizon is the only one it takes
        x, ids = scored(h)
        if getattr(tok, "action_dim", None) not in (None, x.shape[2]):
            raise AdvtokError(
                f"tokenizer {src} expects action_dim {tok.action_dim} but the data has {x.shape[2]} dims; "
                "pick the matching --action-key or tokenizer"
            )
        score(tok, x, ids, src, False)
    if scheme_list:
        x, ids = scored(default_h)
        train = fitting(default_h)
        for scheme in scheme_list:
            score(fit(train, scheme), x, ids, "fitted here", True)
    if (scheme_list or specs) and not holdout:
        notes.append("Tokenizers fitted here were trained on the same chunks they are scored on "
                     "(in-sample); token counts on unseen data can be somewhat higher (try --holdout 0.2).")
    if (scheme_list or specs) and holdout:
        notes.append(f"Tokenizers fitted here were trained on {fitting(default_h).shape[0]:,} chunks and scored on "
                     f"{scored(default_h)[0].shape[0]:,} held-out ones (--holdout {holdout:g}).")

    if any(m["clipping"].get("clips") for m in results):
        notes.append("Chunks over the bound are measured against the original before any clipping, and every "
                     "chunk that lost a value to clipping counts as over: the bound holds only for what a code "
                     "represents.")
    _unique_names(results)

    sweep_results = []
    if specs:
        x, train = scored(default_h)[0], fitting(default_h)
        sweep_results = [run_sweep(spec, train, fit, lambda tok, _c: evaluate(
            tok, x, dim_names=dim_names, n_worst=0, half_range=half, codec=codec)) for spec in specs]

    target = None
    if target_rmse is not None:
        cands = [{"name": m["name"], "tokens_mean": m["tokens"]["mean"],
                  "rmse": m["error"]["scaled"]["rmse"]}
                 for m in results if m["decode_failures"]["count"] == 0]
        best = cheapest_meeting(cands, target_rmse) or {}
        per_sweep = []
        for s in sweep_results:
            hit = cheapest_meeting([p for p in s["points"] if p["decode_failures"] == 0], target_rmse) or {}
            per_sweep.append({
                "spec": s["spec"], "scheme": s["scheme"], "param": s["param"], "value": hit.get("value"),
                "tokens_mean": hit.get("tokens_mean"), "rmse": hit.get("rmse"),
                "best_rmse": min((p["rmse"] for p in s["points"] if p["rmse"] is not None), default=None),
            })
        # Across everything scored: compared tokenizers and every sweep setting.
        everything = cands + [{"name": f'{s["scheme"]} {s["param"]}={p["value"]}', "tokens_mean": p["tokens_mean"],
                               "rmse": p["rmse"]}
                              for s in sweep_results for p in s["points"] if p["decode_failures"] == 0]
        overall = cheapest_meeting(everything, target_rmse) or {}
        target = {"rmse": float(target_rmse), "space": "scaled", "compared": len(cands),
                  "cheapest_scheme": best.get("name"), "cheapest_scheme_tokens_mean": best.get("tokens_mean"),
                  "sweeps": per_sweep, "cheapest_overall": overall.get("name"),
                  "cheapest_overall_tokens_mean": overall.get("tokens_mean"), "cheapest_overall_rmse": overall.get("rmse")}

    first = results[0] if results else None
    if first is not None:
        names = first["error"]["normalized"]["per_dim"]["names"]
    else:
        names = dim_labels(dim_names, chunks_for(default_h)[0].shape[2])
    d = len(names)
    src = dict(source or {"kind": "array"})
    return {
        "advtok_report": REPORT_FORMAT,
        "source": src,
        "horizon": int(default_h),
        "action_dim": int(d),
        "dim_names": list(names),
        "n_chunks": int(first["n_chunks"]) if first else int(scored(default_h)[0].shape[0]),
        "holdout": _holdout_info(holdout, scored(default_h)[1], fitting(default_h).shape[0]),
        "scale_reference": {"what": "per-dim q01/q99 of the scored chunks; scaled error = physical error / "
                                    "half_range", **scale_ref},
        "schemes": results,
        "sweeps": sweep_results,
        "target": target,
        "check": None,
        "notes": notes,
        "machine": {"python": platform.python_version(), "processor": platform.machine()},
    }


def report_dataset(
    dataset: str | Path,
    *,
    tokenizers: Sequence[Any] = (),
    schemes: Sequence[str] | str | None = None,
    horizon: int | None = None,
    vlm_tokenizer: str | None = None,
    sweeps: Sequence[str] = (),
    target_rmse: float | None = None,
    action_key: str | None = None,
    stride: int = 1,
    holdout: float = 0.0,
    check: bool | None = None,
    engine: str = "local",
    ray_address: str | None = None,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Compare tokenizers on a LeRobot dataset, and check stored tokens if it has them.

    A dataset written by ``advtok encode`` is checked frame by frame (see
    :func:`advtok.report.check_encoded`); with no ``tokenizers`` or ``schemes``
    given, its stored tokenizer is also scored.

    ``engine="ray"`` runs the round trips (encode and decode of the chunks) and the
    check of stored tokens as Ray tasks over slices of the chunks (``EngineCodec``),
    on the cluster at ``ray_address`` or on a local instance of one CPU per core;
    fitting and the numbers made from the results stay here. The result equals the
    local one, apart from the measured throughput.

    >>> r = report_dataset("fixtures/tiny-lerobot", schemes="bins,fast")   # doctest: +SKIP
    >>> r["schemes"][1]["tokens"]["mean"]                                  # doctest: +SKIP
    """
    root = fs.resolve(dataset).expanduser()  # a local path or a URI (advtok.fs)
    scheme_list = parse_schemes(schemes)
    check_result = None
    with engine_codec(engine, ray_address, progress) as (pool, codec):
        if is_encoded(root):
            enc = EncodedDataset.open(root, action_key)
            if check is not False:
                check_result = enc.check(pool=pool, progress=progress)
            data = enc.data
            horizon = horizon or enc.horizon
            if not tokenizers and not scheme_list and not sweeps:
                tokenizers = [str(enc.tokenizer_dir)]  # score the tokenizer the tokens were made with
        else:
            if check:
                raise AdvtokError(
                    f"{root}: expected a dataset written by 'advtok encode' (with meta/advtok.json) to check; "
                    "this one has no stored tokens. Run 'advtok encode' first."
                )
            data = DatasetChunks.read(root, action_key)
        result = report_chunks(
            lambda h: data.chunks(h, stride),
            tokenizers=tokenizers, schemes=scheme_list, horizon=horizon, vlm_tokenizer=vlm_tokenizer,
            sweeps=sweeps, target_rmse=target_rmse, dim_names=data.dim_names, source=data.source(), holdout=holdout,
            codec=codec,
        )
    if stride > 1:
        result["notes"].append(f"Every {stride}th frame's chunk was scored (--stride {stride}).")
    result["check"] = check_result
    return result


def report(source: str | Path, **options) -> dict[str, Any]:
    """``advtok report SOURCE``: a ``.npy`` file of chunks (N, H, D) is scored with ``report_chunks``, a
    LeRobot dataset folder with ``report_dataset`` (which alone takes ``action_key``, ``stride`` and ``check``)."""
    path = fs.resolve(source).expanduser()
    if not path.name.endswith(".npy"):
        return report_dataset(path, **options)
    if not path.is_file():
        raise AdvtokError(f"{path}: no such file; expected a .npy array of action chunks (N, H, D).")
    for name in ("action_key", "stride", "check"):
        options.pop(name, None)
    return report_chunks(np.load(path), source={"kind": "npy", "path": str(path), "name": path.name}, **options)


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays turned into Python types and NaN/inf into None."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def to_json(result: dict[str, Any], path=None, *, indent: int = 1) -> str:
    """The report as strict JSON text (no NaN); written to ``path`` when given.

    >>> to_json({"a": float("nan"), "b": np.int64(3)}, indent=None)
    '{"a": null, "b": 3}'
    """
    text = json.dumps(jsonable(result), indent=indent, allow_nan=False)
    if path is not None:
        write_report(path, text + "\n", result, kind="report-json", option="--json-out")
    return text


def write_report(path, text: str, result: dict[str, Any], *, kind: str, option: str) -> None:
    """Write a report file atomically, never into the dataset or a tokenizer it read, nor over a file advtok did not write."""
    sources = [(result.get("source") or {}).get("path")]
    sources += [s.get("source") for s in result.get("schemes") or [] if not s.get("fitted_here")]
    write_file(path, text, kind=kind, sources=[s for s in sources if isinstance(s, str)], option=option)
