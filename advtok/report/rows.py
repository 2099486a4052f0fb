"""The summary as rows of text, one column per tokenizer, shared by the terminal and HTML views.

Metrics run down the side and tokenizers across, so four schemes fit in an
80-column terminal however many metrics there are.
"""

from __future__ import annotations

import math
from typing import Any


def num(v: Any, digits: int = 4) -> str:
    """Short text for a metric value.

    >>> num(0.000123), num(0.25), num(None), num(12345678.0)
    ('1.23e-04', '0.25', '–', '1.23e+07')
    """
    if v is None:
        return "–"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e5):
            return f"{v:.{max(1, digits - 2)}e}"
        return f"{v:.{digits}g}"
    return str(v)


def rate(v: Any) -> str:
    return "–" if v is None else f"{v:,.0f}"


def summary_rows(result: dict) -> list[tuple[str, str, list[str], list[bool]]]:
    """``(section, metric, cells, alarms)`` rows; ``alarms[i]`` marks a cell a person must not miss."""
    S = result["schemes"]
    rows: list[tuple[str, str, list[str], list[bool]]] = []

    def add(section: str, label: str, cells: list[str], alarms: list[bool] | None = None) -> None:
        rows.append((section, label, cells, alarms or [False] * len(cells)))

    cl = [s["clipping"] for s in S]
    # First, so nobody reads the error rows without knowing whether the tails were cut off.
    add("normalization", "beyond the fitted range", [c.get("beyond_range", "–") for c in cl],
        [bool(c.get("clips")) and c["normalization"] > 0 for c in cl])
    tk = [s["tokens"] for s in S]
    add("tokens", "horizon H × dims D", [f'{s["horizon"]} × {len(s["error"]["normalized"]["per_dim"]["names"])}'
                                         for s in S])
    add("tokens", "tokens per chunk: mean", [f'{t["mean"]:.2f}' for t in tk])
    add("tokens", "p50 / p95 / max", [f'{t["p50"]:g} / {t["p95"]:g} / {t["max"]}' for t in tk])
    add("tokens", "vs H·D naive bins", [f'{num(t["compression"], 3)}× (H·D = {t["naive"]})' for t in tk])
    add("tokens", "total tokens", [f'{t["total"]:,}' for t in tk])
    def errors(space: str, section: str, stats: tuple[str, ...]) -> None:
        for stat in stats:
            add(section, {"rmse": "RMSE", "mae": "MAE", "max_abs": "max abs"}[stat],
                [num(s["error"][space][stat]) for s in S])

    def over_bound(b: dict | None) -> str:
        if not b:
            return "–"
        limit = num(b["bound"]["value"], 3)
        rule = f"L2 ≤ {limit}" if b["bound"]["kind"] == "l2" else f"each ≤ {limit}"
        return f'{b["out_of_bound"]} ({rule})'

    errors("scaled", "error, scaled to the data range", ("rmse", "mae", "max_abs"))
    errors("normalized", "error, tokenizer-normalized", ("rmse", "max_abs"))
    add("error, tokenizer-normalized", "chunks over the bound", [over_bound(s.get("bound")) for s in S],
        [bool(s.get("bound")) and s["bound"]["out_of_bound"] > 0 for s in S])
    errors("physical", "error, physical units", ("rmse", "mae", "max_abs"))
    add("clipping", "clipped by normalization",
        [f'{c["normalization"]:,} ({100 * c["normalization_share"]:.2f}%)' for c in cl])
    add("clipping", "outside the code range", [f'{c["code_range"]:,}' for c in cl], [c["code_range"] > 0 for c in cl])
    vo = [s["vocab"] for s in S]
    add("vocabulary", "ids used / vocab size",
        [f'{v["used"]:,} / {v["size"]:,}' + ("" if v["share_used"] is None else f' ({100 * v["share_used"]:.1f}%)')
         for v in vo])
    add("vocabulary", "code entropy", [f'{v["entropy_bits"]:.2f} of {v["max_entropy_bits"]:.2f} bits' for v in vo])
    df = [s["decode_failures"]["count"] for s in S]
    add("decoding", "decode failures", [str(d) for d in df], [d > 0 for d in df])
    th = [s["throughput"] for s in S]
    add("throughput", "encode chunks/s", [rate(t["encode_chunks_per_s"]) for t in th])
    add("throughput", "decode chunks/s", [rate(t["decode_chunks_per_s"]) for t in th])
    return rows
