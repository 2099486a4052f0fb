"""A few static charts drawn as inline SVG strings, with no dependencies.

The report page must open with the network off, so it cannot use a charting
library from a CDN; these functions emit plain ``<svg>`` markup instead. Each
returns a string; hovering a mark shows its value through ``<title>``.
"""

from __future__ import annotations

import math
from html import escape
from typing import Sequence

# Colour-blind-safe palette (Okabe-Ito), one colour per series.
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000")
FONT = 'font-family="system-ui, -apple-system, Segoe UI, Helvetica, Arial, sans-serif"'


def color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def fmt(v: float) -> str:
    """Compact number for ticks and tooltips.

    >>> fmt(0.000123), fmt(12.0), fmt(1500.0)
    ('0.000123', '12', '1,500')
    """
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 1e6 or a < 1e-4:
        return f"{v:.2g}" if a >= 1e6 else f"{v:.1e}"
    if a >= 1000:
        return f"{v:,.0f}" if float(v).is_integer() else f"{v:,.1f}"
    return f"{v:.3g}"


def tick_labels(ticks: Sequence[float]) -> list[str]:
    """Tick texts with just enough decimals to tell neighbouring ticks apart.

    >>> tick_labels([99.8, 99.9, 100.0])
    ['99.8', '99.9', '100']
    >>> tick_labels([68.76, 68.78, 68.8])
    ['68.76', '68.78', '68.8']
    """
    if len(ticks) < 2:
        return [fmt(t) for t in ticks]
    step = min(abs(b - a) for a, b in zip(ticks, ticks[1:])) or 1.0
    span = max(abs(t) for t in ticks)
    if span >= 1e6 or span < 1e-3:
        return [fmt(t) for t in ticks]
    decimals = max(0, -math.floor(math.log10(step) + 1e-9))
    out = []
    for t in ticks:
        text = f"{t:,.{decimals}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        out.append("0" if text in ("-0", "") else text)
    return out


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values covering [lo, hi].

    >>> nice_ticks(0, 1)
    [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    """
    if not math.isfinite(lo) or not math.isfinite(hi):
        return [0.0, 1.0]
    if hi <= lo:
        hi = lo + (abs(lo) or 1.0)
    raw = (hi - lo) / max(1, n)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    start = math.floor(lo / step) * step
    ticks, t = [], start
    while t <= hi + step * 1e-9:
        ticks.append(round(t, 12))
        t += step
    if ticks[-1] < hi - step * 1e-9:
        ticks.append(round(t, 12))
    return ticks


def log_ticks(lo: float, hi: float) -> list[float]:
    """Powers of ten (and 2x, 5x when the range is short) covering [lo, hi], lo > 0."""
    a, b = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    ticks = [10.0 ** k for k in range(a, b + 1)]
    if b - a <= 2:
        ticks = sorted({m * 10.0 ** k for k in range(a, b + 1) for m in (1, 2, 5)})
        ticks = [t for t in ticks if lo / 2.01 <= t <= hi * 2.01]
    return ticks


class Scale:
    """Maps data values to pixels, linear or log10."""

    def __init__(self, lo: float, hi: float, p0: float, p1: float, log: bool = False):
        self.log = log
        if log:
            lo, hi = max(lo, 1e-12), max(hi, 1e-12)
            self.lo, self.hi = math.log10(lo), math.log10(hi)
        else:
            self.lo, self.hi = lo, hi
        if self.hi <= self.lo:
            self.hi = self.lo + 1.0
        self.p0, self.p1 = p0, p1

    def __call__(self, v: float) -> float:
        if self.log:
            v = math.log10(max(v, 1e-12))
        return self.p0 + (v - self.lo) / (self.hi - self.lo) * (self.p1 - self.p0)


class Frame:
    """A chart area with margins, axes and labels; marks are appended to ``parts``."""

    def __init__(self, width: int, height: int, *, left: int = 64, right: int = 16,
                 top: int = 28, bottom: int = 48, title: str = "", label: str = ""):
        self.w, self.h = width, height
        self.x0, self.x1 = left, width - right
        self.y0, self.y1 = height - bottom, top  # y grows downwards in SVG
        self.parts: list[str] = []
        self.title, self.label = title, label

    def axes(self, xs: Scale | None, ys: Scale, *, xticks=None, yticks=None,
             xlabel: str = "", ylabel: str = "", xtick_labels=None) -> None:
        p = self.parts
        ylabels = [fmt(t) for t in yticks or []] if ys.log else tick_labels(yticks or [])
        for t, text in zip(yticks or [], ylabels):
            y = ys(t)
            p.append(f'<line x1="{self.x0}" x2="{self.x1}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e5e5e5"/>')
            p.append(f'<text x="{self.x0 - 6}" y="{y + 4:.1f}" text-anchor="end" font-size="11" '
                     f'fill="#444">{escape(text)}</text>')
        if xs is not None:
            for i, t in enumerate(xticks or []):
                x = xs(t)
                text = xtick_labels[i] if xtick_labels else fmt(t)
                p.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{self.y0}" y2="{self.y0 + 4}" stroke="#888"/>')
                p.append(f'<text x="{x:.1f}" y="{self.y0 + 16}" text-anchor="middle" font-size="11" '
                         f'fill="#444">{escape(text)}</text>')
        p.append(f'<line x1="{self.x0}" x2="{self.x1}" y1="{self.y0}" y2="{self.y0}" stroke="#888"/>')
        p.append(f'<line x1="{self.x0}" x2="{self.x0}" y1="{self.y0}" y2="{self.y1}" stroke="#888"/>')
        if xlabel:
            p.append(f'<text x="{(self.x0 + self.x1) / 2:.1f}" y="{self.h - 8}" text-anchor="middle" '
                     f'font-size="12" fill="#222">{escape(xlabel)}</text>')
        if ylabel:
            cy = (self.y0 + self.y1) / 2
            p.append(f'<text x="14" y="{cy:.1f}" transform="rotate(-90 14 {cy:.1f})" text-anchor="middle" '
                     f'font-size="12" fill="#222">{escape(ylabel)}</text>')

    def legend(self, names: Sequence[str], *, dashed: Sequence[bool] | None = None) -> None:
        x = self.x0 + 8
        for i, name in enumerate(names):
            c = color(i)
            dash = ' stroke-dasharray="5 3"' if dashed and dashed[i] else ""
            self.parts.append(f'<line x1="{x}" x2="{x + 16}" y1="{self.y1 - 10}" y2="{self.y1 - 10}" '
                              f'stroke="{c}" stroke-width="3"{dash}/>')
            self.parts.append(f'<text x="{x + 20}" y="{self.y1 - 6}" font-size="11" fill="#222">'
                              f'{escape(name)}</text>')
            x += 28 + 7 * len(name)

    def svg(self) -> str:
        title = f'<title>{escape(self.title)}</title>' if self.title else ""
        label = escape(self.label or self.title)
        return (f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" width="{self.w}" height="{self.h}" '
                f'viewBox="0 0 {self.w} {self.h}" role="img" aria-label="{label}" {FONT}>'
                f'{title}<rect width="100%" height="100%" fill="#fff"/>' + "".join(self.parts) + "</svg>")


def grouped_bars(categories: Sequence[str], series: Sequence[tuple[str, Sequence[float | None]]], *,
                 ylabel: str, title: str, width: int = 920, height: int = 300) -> str:
    """One group of bars per category (action dim), one bar per series (scheme)."""
    n_cat, n_ser = max(1, len(categories)), max(1, len(series))
    rotate = n_cat > 12 or max((len(c) for c in categories), default=0) * n_cat > 110
    bottom = 24 + (min(90, 6 * max((len(c) for c in categories), default=4)) if rotate else 24)
    f = Frame(width, height + (bottom - 48), bottom=bottom, title=title, label=title)
    vals = [v for _, s in series for v in s if v is not None and math.isfinite(v)]
    top = max(vals, default=1.0) or 1.0
    ticks = nice_ticks(0.0, top)
    ys = Scale(0.0, ticks[-1], f.y0, f.y1)
    f.axes(None, ys, yticks=ticks, ylabel=ylabel)
    group = (f.x1 - f.x0) / n_cat
    bar = max(1.0, group * 0.8 / n_ser)
    for ci, cat in enumerate(categories):
        gx = f.x0 + ci * group + group * 0.1
        for si, (name, s) in enumerate(series):
            v = s[ci] if ci < len(s) else None
            if v is None or not math.isfinite(v):
                continue
            y = ys(v)
            f.parts.append(f'<rect class="mark" x="{gx + si * bar:.2f}" y="{y:.2f}" width="{bar:.2f}" '
                           f'height="{max(0.0, f.y0 - y):.2f}" fill="{color(si)}">'
                           f'<title>{escape(name)} / {escape(cat)}: {fmt(v)}</title></rect>')
        cx = f.x0 + (ci + 0.5) * group
        if rotate:
            f.parts.append(f'<text x="{cx:.1f}" y="{f.y0 + 10}" transform="rotate(55 {cx:.1f} {f.y0 + 10})" '
                           f'font-size="10" fill="#444">{escape(cat)}</text>')
        else:
            f.parts.append(f'<text x="{cx:.1f}" y="{f.y0 + 16}" text-anchor="middle" font-size="11" '
                           f'fill="#444">{escape(cat)}</text>')
    f.legend([name for name, _ in series])
    return f.svg()


def histogram(edges: Sequence[float], counts: Sequence[int], *, title: str, xlabel: str,
              fill: str = PALETTE[0], width: int = 440, height: int = 220) -> str:
    """Bars over integer-aligned bins; ``edges`` has one more entry than ``counts``."""
    f = Frame(width, height, left=56, title=title, label=title)
    lo, hi = float(edges[0]), float(edges[-1])
    if hi - lo < 6:  # a few (or one) lengths: widen the axis so bars do not fill it
        pad = (6 - (hi - lo)) / 2
        lo, hi = lo - math.floor(pad), hi + math.ceil(pad)
    xs = Scale(lo, hi, f.x0, f.x1)
    top = max(counts, default=1) or 1
    ticks = nice_ticks(0, top, 4)
    ys = Scale(0, ticks[-1], f.y0, f.y1)
    # Token counts are whole numbers: tick between bars, at integers only.
    xt = [t for t in nice_ticks(lo, hi, 6) if lo <= t <= hi and float(t).is_integer()]
    f.axes(xs, ys, xticks=xt, yticks=ticks, xlabel=xlabel, ylabel="chunks")
    for i, c in enumerate(counts):
        if c <= 0:
            continue
        x0, x1, y = xs(edges[i]), xs(edges[i + 1]), ys(c)
        span = f"{edges[i]:g}" if edges[i + 1] - edges[i] == 1 else f"{edges[i]:g}-{edges[i + 1] - 1:g}"
        f.parts.append(f'<rect class="mark" x="{x0 + 0.5:.2f}" y="{y:.2f}" width="{max(1.0, x1 - x0 - 1):.2f}" '
                       f'height="{f.y0 - y:.2f}" fill="{fill}"><title>{span} tokens: {c} chunks</title></rect>')
    f.parts.append(f'<text x="{f.x0 + 4}" y="{f.y1 - 10}" font-size="12" font-weight="600" fill="#222">'
                   f'{escape(title)}</text>')
    return f.svg()


def lines(x: Sequence[float], series: Sequence[tuple[str, Sequence[float], bool, int]], *,
          title: str, xlabel: str, ylabel: str, width: int = 300, height: int = 200) -> str:
    """Line plot; each series is (name, ys, dashed, colour index)."""
    f = Frame(width, height, left=58, top=34, title=title, label=title)
    vals = [v for _, s, _, _ in series for v in s if math.isfinite(v)]
    lo, hi = (min(vals), max(vals)) if vals else (0.0, 1.0)
    pad = (hi - lo) * 0.08 or (abs(hi) * 0.05 or 1.0)
    ticks = nice_ticks(lo - pad, hi + pad, 4)
    ys = Scale(ticks[0], ticks[-1], f.y0, f.y1)
    xs = Scale(min(x), max(x) if len(x) > 1 else min(x) + 1, f.x0, f.x1)
    xt = [t for t in nice_ticks(min(x), max(x), 5) if min(x) <= t <= max(x)]
    f.axes(xs, ys, xticks=xt, yticks=ticks, xlabel=xlabel, ylabel=ylabel)
    for name, s, dashed, ci in series:
        pts = " ".join(f"{xs(a):.2f},{ys(b):.2f}" for a, b in zip(x, s) if math.isfinite(b))
        dash = ' stroke-dasharray="5 3"' if dashed else ""
        f.parts.append(f'<polyline class="mark" points="{pts}" fill="none" stroke="{color(ci)}" '
                       f'stroke-width="2"{dash}><title>{escape(name)}</title></polyline>')
    f.parts.append(f'<text x="{f.x0}" y="16" font-size="12" font-weight="600" fill="#222">{escape(title)}</text>')
    return f.svg()


def curve(series: Sequence[tuple[str, Sequence[tuple[float, float, str]]]], *, title: str, xlabel: str,
          ylabel: str, hline: float | None = None, highlight: Sequence[tuple[float, float]] = (),
          width: int = 920, height: int = 360) -> str:
    """Connected points per series, each point (x, y, label); log axes where the range is wide."""
    f = Frame(width, height, left=70, title=title, label=title)
    xsv = [p[0] for _, pts in series for p in pts if p[0] is not None]
    ysv = [p[1] for _, pts in series for p in pts if p[1] is not None and p[1] > 0]
    if hline:
        ysv.append(hline)
    if not xsv or not ysv:
        xsv, ysv = [0.0, 1.0], [0.1, 1.0]
    xlo, xhi = min(xsv), max(xsv)
    ylo, yhi = min(ysv), max(ysv)
    xlog = xlo > 0 and xhi / xlo > 8
    xpad = 0.0 if xlog else (xhi - xlo) * 0.06 or 1.0
    if xlog:
        xs = Scale(xlo / 1.25, xhi * 1.25, f.x0, f.x1, log=True)
        xt = [t for t in log_ticks(xlo / 1.25, xhi * 1.25) if xlo / 1.25 <= t <= xhi * 1.25]
    else:
        xt = nice_ticks(max(0.0, xlo - xpad), xhi + xpad, 6)
        xs = Scale(xt[0], xt[-1], f.x0, f.x1)
    ys = Scale(ylo / 1.5, yhi * 1.5, f.y0, f.y1, log=True)
    yt = [t for t in log_ticks(ylo / 1.5, yhi * 1.5) if ylo / 1.5 <= t <= yhi * 1.5]
    f.axes(xs, ys, xticks=xt, yticks=yt, xlabel=xlabel, ylabel=ylabel)
    if hline:
        y = ys(hline)
        f.parts.append(f'<line class="target" x1="{f.x0}" x2="{f.x1}" y1="{y:.1f}" y2="{y:.1f}" '
                       f'stroke="#b00" stroke-dasharray="6 4"/>')
        f.parts.append(f'<text x="{f.x0 + 6}" y="{y + 14:.1f}" font-size="11" fill="#b00">'
                       f'target RMSE {fmt(hline)}</text>')
    for si, (name, pts) in enumerate(series):
        ok = [(a, b, lab) for a, b, lab in pts if a is not None and b is not None and b > 0]
        if len(ok) > 1:
            path = " ".join(f"{xs(a):.2f},{ys(b):.2f}" for a, b, _ in ok)
            f.parts.append(f'<polyline points="{path}" fill="none" stroke="{color(si)}" stroke-width="2"/>')
        for a, b, lab in ok:
            f.parts.append(f'<circle class="mark" cx="{xs(a):.2f}" cy="{ys(b):.2f}" r="4.5" fill="{color(si)}">'
                           f'<title>{escape(name)} {escape(lab)}: {fmt(a)} tokens, RMSE {fmt(b)}</title></circle>')
            f.parts.append(f'<text x="{xs(a) + 6:.2f}" y="{ys(b) - 6:.2f}" font-size="10" fill="#333">'
                           f'{escape(lab)}</text>')
    for a, b in highlight:
        if a is not None and b:
            f.parts.append(f'<circle cx="{xs(a):.2f}" cy="{ys(b):.2f}" r="9" fill="none" stroke="#b00" '
                           f'stroke-width="2"><title>cheapest setting meeting the target</title></circle>')
    f.legend([name for name, _ in series])
    return f.svg()
