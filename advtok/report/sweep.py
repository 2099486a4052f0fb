"""Sweeps: refit one scheme over a list of settings and trace tokens against error.

A sweep answers "which scale / bin count should I pick?": each setting is fitted
on the same chunks, scored with :func:`advtok.report.metrics.evaluate`, and the
cheapest setting that meets a target RMSE (scaled error space, see
:mod:`advtok.report.metrics`) is named.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from advtok.codes import CODES
from advtok.errors import AdvtokError

# Which scheme a bare parameter name belongs to: the first that sweeps it (scale: fast, not textual-fast).
DEFAULT_SCHEME = {param: scheme for scheme, cls in reversed(CODES.items()) for param in cls.SWEEPABLE}


@dataclass(frozen=True)
class SweepSpec:
    """One parsed ``--sweep`` argument: ``scheme``'s ``param`` takes each of ``values``."""

    scheme: str
    param: str
    values: tuple

    @property
    def text(self) -> str:
        return f"{self.scheme}.{self.param}=" + ",".join(f"{v:g}" if isinstance(v, float) else str(v)
                                                        for v in self.values)


def parse_sweep(text: str) -> SweepSpec:
    """Parse ``scale=5,10,20`` or ``textual-fast.scale=5,10`` or ``bins=64,256``.

    >>> parse_sweep("scale=5,10.5")
    SweepSpec(scheme='fast', param='scale', values=(5, 10.5))
    >>> parse_sweep("bins=64,256").scheme
    'bins'
    """
    if "=" not in text:
        raise AdvtokError(
            f"expected a sweep like 'scale=5,10,20' or 'bins=64,256,1024', got {text!r}; "
            "write PARAM=V1,V2,... (optionally SCHEME.PARAM=...)"
        )
    key, _, raw = text.partition("=")
    key = key.strip()
    scheme, _, param = key.rpartition(".")
    if not scheme:
        if param not in DEFAULT_SCHEME:
            raise AdvtokError(
                f"cannot sweep {param!r}: expected one of {', '.join(sorted(DEFAULT_SCHEME))} "
                "(or SCHEME.PARAM such as textual-fast.scale)"
            )
        scheme = DEFAULT_SCHEME[param]
    if scheme not in CODES:
        raise AdvtokError(f"unknown scheme {scheme!r} in sweep {text!r}; expected one of {', '.join(CODES)}")
    cls = CODES[scheme]
    if param not in cls.SWEEPABLE:
        raise AdvtokError(f"{scheme} has no sweepable parameter {param!r}; it has {', '.join(cls.SWEEPABLE)}")
    values = []
    for part in raw.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            values.append(int(part))
        except ValueError:
            try:
                values.append(float(part))
            except ValueError:
                raise AdvtokError(f"sweep value {part!r} in {text!r} is not a number") from None
    if not values:
        raise AdvtokError(f"sweep {text!r} lists no values; write e.g. {param}=5,10,20")
    if isinstance(cls.PARAMS[param], int):  # a count (bins, vocab_size), not a scale
        bad = [v for v in values if not float(v).is_integer() or v < 2]
        if bad:
            raise AdvtokError(f"{param} must be whole numbers >= 2, got {bad} in {text!r}")
        values = [int(v) for v in values]
    elif any(v <= 0 for v in values):
        raise AdvtokError(f"{param} must be positive, got {text!r}")
    return SweepSpec(scheme=scheme, param=param, values=tuple(values))


def run_sweep(
    spec: SweepSpec,
    chunks: np.ndarray,
    fit: Callable[..., Any],
    evaluate: Callable[..., dict],
) -> dict[str, Any]:
    """Fit ``spec.scheme`` at each value with ``fit(chunks, scheme=, **{param: v})`` and score it."""
    points = []
    for value in spec.values:
        tok = fit(chunks, scheme=spec.scheme, **{spec.param: value})
        m = evaluate(tok, chunks)
        points.append({
            "value": value,
            "name": m["name"],
            "tokens_mean": m["tokens"]["mean"],
            "tokens_p95": m["tokens"]["p95"],
            "rmse": m["error"]["scaled"]["rmse"],
            "max_abs": m["error"]["scaled"]["max_abs"],
            "rmse_normalized": m["error"]["normalized"]["rmse"],
            "rmse_physical_per_dim": m["error"]["physical"]["per_dim"]["rmse"],
            "decode_failures": m["decode_failures"]["count"],
        })
    return {"scheme": spec.scheme, "param": spec.param, "spec": spec.text, "points": points}


def cheapest_meeting(candidates: list[dict], target_rmse: float) -> dict | None:
    """The candidate with the fewest mean tokens whose RMSE is <= target, or None.

    Ties go to the smaller ``value`` (a smaller vocabulary), then to the lower RMSE.

    >>> cheapest_meeting([{"tokens_mean": 9, "rmse": .1}, {"tokens_mean": 5, "rmse": .01}], .05)
    {'tokens_mean': 5, 'rmse': 0.01}
    """
    ok = [c for c in candidates if c.get("rmse") is not None and c["rmse"] <= target_rmse]
    if not ok:
        return None
    # Equal token counts (bins always use H*D): the smaller setting is cheaper in vocabulary.
    return min(ok, key=lambda c: (c["tokens_mean"], c.get("value", 0), c["rmse"]))
