"""The HTML report is self-contained and renders its pictures in a real headless Chromium.

The browser runs with the network emulated offline (and, as root, inside an
empty network namespace); the test fails on any console error or any request
other than the page's own file. The screenshot is kept for a person to look
at: under $ADVTOK_ARTIFACTS, else ./artifacts/report (gitignored); the path is
printed.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest

from report_browser import Browser, find_chromium

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
DATASET = SHARED / "data" / "so101-record-test"
FIGURES = ("error-per-dim", "token-lengths", "worst-trajectories", "sweep")


def artifacts_dir() -> Path:
    d = Path(os.environ.get("ADVTOK_ARTIFACTS") or REPO / "artifacts") / "report"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """The report page of so101-record-test with all four schemes and a scale sweep."""
    if not DATASET.is_dir():
        pytest.skip(f"no shared dataset at {DATASET}")
    from advtok.cli.app import main

    d = tmp_path_factory.mktemp("html")
    html, js = d / "report.html", d / "report.json"
    rc = main(["report", str(DATASET), "--schemes", "bins,fast,vla0,textual-fast", "--horizon", "10",
               "--sweep", "scale=5,10,20,50", "--sweep", "bins=64,256,1024", "--target-rmse", "0.01",
               "--html", str(html), "--json-out", str(js)])
    assert rc == 0
    return html, json.loads(js.read_text())


def test_page_needs_nothing_from_outside(page):
    html, result = page
    text = html.read_text(encoding="utf-8")
    # The only URL in the page is the SVG namespace name, which browsers never fetch.
    urls = set(re.findall(r"(?:https?:|//)[^\s\"'<>)]*", text))
    assert urls <= {"http://www.w3.org/2000/svg"}, urls
    assert not re.search(r"<(?:link|img|iframe|object|embed)\b|<script[^>]*\bsrc=|@import|url\(", text)
    embedded = re.search(r'<script type="application/json" id="advtok-report">(.*?)</script>', text, re.S)
    assert json.loads(embedded.group(1).replace("<\\/", "</")) == result
    for fig in FIGURES:
        assert f'data-fig="{fig}"' in text


@pytest.mark.skipif(find_chromium() is None, reason="no Chromium installed (apt-get install chromium)")
def test_page_renders_in_headless_chromium_offline(page, capsys):
    html, result = page
    url = html.resolve().as_uri()
    with Browser(find_chromium()) as b:
        b.open(url)
        figures = b.evaluate("""(() => [...document.querySelectorAll('figure.fig')].map(f => {
            const svgs = [...f.querySelectorAll('svg')];
            const marks = [...f.querySelectorAll('.mark')].map(m => m.getBoundingClientRect());
            return {key: f.dataset.fig, svgs: svgs.length,
                    drawn: svgs.filter(s => { const r = s.getBoundingClientRect(); return r.width > 50 && r.height > 50; }).length,
                    marks: marks.length, visible: marks.filter(r => r.width > 0 || r.height > 0).length};
        }))()""")
        outside = b.evaluate("document.querySelectorAll('[src], link[href], [href^=\"http\"]').length")
        rows = b.evaluate("document.querySelectorAll('#summary tr').length")
        shot = b.screenshot(artifacts_dir() / "report-so101-record-test.png")
        errors, requests = b.console_errors(), b.requests()
        isolated = b.isolated
    with capsys.disabled():
        print(f"\n[report screenshot] {shot}  (network namespace: {'yes' if isolated else 'no, CDP offline only'})")

    assert errors == []
    assert requests == [url]
    assert outside == 0
    assert rows > 10
    by_key = {f["key"]: f for f in figures}
    assert set(FIGURES) <= set(by_key), figures
    n_schemes = len(result["schemes"])
    for key in FIGURES:
        f = by_key[key]
        assert f["drawn"] >= 1 and f["drawn"] == f["svgs"], f
        assert f["marks"] > 0 and f["visible"] == f["marks"], f
    assert by_key["token-lengths"]["svgs"] == n_schemes
    assert by_key["worst-trajectories"]["marks"] >= 2 * n_schemes  # original + reconstructed per panel
    assert by_key["sweep"]["marks"] == sum(len(s["points"]) for s in result["sweeps"])
    assert shot.stat().st_size > 20_000
