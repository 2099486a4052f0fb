"""Round-trip reports: what a tokenizer costs in tokens and error, in numbers and pictures.

>>> import numpy as np, advtok.report as rep                    # doctest: +SKIP
>>> x = np.cumsum(np.random.default_rng(0).normal(size=(500, 10, 4)), axis=1)  # doctest: +SKIP
>>> r = rep.report_chunks(x, schemes="bins,fast", sweeps=["scale=5,10,20"])    # doctest: +SKIP
>>> rep.render_table(r); open("/tmp/r.html", "w").write(rep.render_html(r))    # doctest: +SKIP

``report_dataset`` does the same on a LeRobot dataset and, for a dataset written
by ``advtok encode``, checks every frame's stored tokens (``check_encoded``;
``raise_for_check`` raises when that failed). ``report`` takes either a dataset or a ``.npy`` file.
The result is one JSON-serialisable dict; ``to_json`` writes it.
"""

from __future__ import annotations

from advtok.report.check import raise_for_check
from advtok.report.compare import parse_schemes, report, report_chunks, report_dataset, to_json
from advtok.report.html import render_html, write_html
from advtok.report.metrics import evaluate, round_trip_bound
from advtok.report.sweep import parse_sweep
from advtok.report.table import render_table

__all__ = [
    "evaluate",
    "parse_schemes",
    "parse_sweep",
    "raise_for_check",
    "render_html",
    "render_table",
    "report",
    "report_chunks",
    "report_dataset",
    "round_trip_bound",
    "to_json",
    "write_html",
]
