"""The report as one self-contained HTML page: inline CSS and SVG, no scripts, no fetches.

Open it from disk with the network off and every picture is there. The numbers
behind it are embedded as JSON (``<script type="application/json"
id="advtok-report">``), which browsers never execute.
"""

from __future__ import annotations

from html import escape
from typing import Any

from advtok.report import svg
from advtok.report.compare import to_json, write_report
from advtok.report.rows import num, summary_rows

CSS = """
body{margin:0;background:#f6f6f4;color:#1d1d1d;font:14px/1.45 system-ui,-apple-system,"Segoe UI",Helvetica,Arial,sans-serif}
main{max-width:980px;margin:0 auto;padding:20px 24px 48px}
h1{font-size:22px;margin:8px 0 4px}h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #ddd;padding-bottom:4px}
.meta{color:#555;margin:0 0 12px}
table{border-collapse:collapse;background:#fff;font-size:12.5px;margin:6px 0}
th,td{border:1px solid #ddd;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#efefec;font-weight:600}td.l,th.l{text-align:left}
.scroll{overflow-x:auto;max-width:100%}
figure{margin:10px 0 18px;background:#fff;border:1px solid #e2e2e2;padding:8px}
figcaption{font-size:12.5px;color:#444;margin-top:4px}
.grid{display:flex;flex-wrap:wrap;gap:6px}
.box{padding:8px 12px;border-radius:4px;margin:8px 0}
.ok{background:#e8f5e9;border:1px solid #9ccc9f}.bad{background:#fdecea;border:1px solid #e6a29b}
.info{background:#eef4fb;border:1px solid #a9c4e3}
.swatch{display:inline-block;width:10px;height:10px;margin-right:5px;vertical-align:baseline}
tr.sec td{background:#f3f3f0;font-weight:600;color:#335}
td.alarm{color:#b00;font-weight:700}
#check-failures td.l{white-space:normal;max-width:640px}
code{background:#eee;padding:0 3px;border-radius:3px}
"""


def _summary_table(r: dict) -> str:
    head = '<tr><th class="l"></th>' + "".join(
        f'<th><span class="swatch" style="background:{svg.color(i)}"></span>{escape(s["name"])}</th>'
        for i, s in enumerate(r["schemes"])) + "</tr>"
    body, last = [], None
    for section, label, cells, alarms in summary_rows(r):
        if section != last:
            body.append(f'<tr class="sec"><td class="l" colspan="{len(cells) + 1}">{escape(section)}</td></tr>')
            last = section
        tds = "".join(f'<td class="{"alarm" if a else ""}">{escape(c)}</td>' for c, a in zip(cells, alarms))
        body.append(f'<tr><td class="l">{escape(label)}</td>{tds}</tr>')
    return f'<div class="scroll"><table id="summary">{head}{"".join(body)}</table></div>'


def _per_dim_table(r: dict) -> str:
    """Small dims-by-tokenizer tables: RMSE scaled, normalized and physical, max abs physical."""
    names = r["dim_names"]
    schemes = r["schemes"]
    out = []
    for space, stat, title in (("scaled", "rmse", "RMSE, scaled"),
                               ("normalized", "rmse", "RMSE, tokenizer's normalized units"),
                               ("physical", "rmse", "RMSE, physical units"),
                               ("physical", "max_abs", "max abs error, physical units")):
        head = f'<th class="l">{escape(title)}</th>' + "".join(f'<th>{escape(s["name"])}</th>' for s in schemes)
        body = []
        for j, n in enumerate(names):
            cells = "".join(f'<td>{num(s["error"][space]["per_dim"][stat][j])}</td>' for s in schemes)
            body.append(f'<tr><td class="l">{escape(str(n))}</td>{cells}</tr>')
        out.append(f'<div class="scroll"><table class="per-dim" data-space="{space}" data-stat="{stat}">'
                   f'<tr>{head}</tr>{"".join(body)}</table></div>')
    return "".join(out)


def _worst_table(r: dict) -> str:
    rows = []
    for s in r["schemes"]:
        for w in s["worst_chunks"]:
            where = ", ".join(f"{k} {w[k]}" for k in ("episode_index", "frame_index", "index") if k in w)
            rows.append(f'<tr><td class="l">{escape(s["name"])}</td><td>{w["chunk"]}</td>'
                        f'<td class="l">{escape(where)}</td><td>{num(w["rmse"])}</td><td>{num(w["max_abs"])}</td>'
                        f'<td>{num(w["max_abs_physical"])}</td><td>{w["tokens"]}</td></tr>')
    head = ('<tr><th class="l">scheme</th><th>chunk</th><th class="l">frame</th><th>RMSE (scaled)</th>'
            '<th>max abs (scaled)</th><th>max abs (phys)</th><th>tokens</th></tr>')
    return f'<div class="scroll"><table id="worst">{head}{"".join(rows)}</table></div>'


def _check_section(c: dict) -> str:
    if c is None:
        return ""
    if c["ok"]:
        box = (f'<div class="box ok">All {c["frames_checked"]:,} frames of <code>{escape(c["column"])}</code> '
               f'decode to their action chunk within the bound.</div>')
    else:
        box = (f'<div class="box bad"><b>{c["frames_failed"]:,} of {c["frames_checked"]:,} frames</b> of '
               f'<code>{escape(c["column"])}</code> do not decode to their action chunk within the bound.</div>')
    if c.get("frames_over_bound_as_encoded"):
        box += (f'<div class="box info">{c["frames_over_bound_as_encoded"]:,} frames decode outside the bound only '
                "because encoding clipped them (see clipping); their stored tokens are what encoding gives.</div>")
    rows = "".join(
        f'<tr><td>{f.get("index", "")}</td><td>{f.get("episode_index", "")}</td><td>{f.get("frame_index", "")}</td>'
        f'<td>{escape(f["kind"])}</td><td class="l">{escape(f["reason"])}</td></tr>' for f in c["failures"][:50])
    more = c["frames_failed"] - min(50, len(c["failures"]))
    table = ("" if not rows else '<table id="check-failures"><tr><th>index</th><th>episode</th><th>frame</th>'
             f'<th>kind</th><th class="l">what is wrong</th></tr>{rows}</table>'
             + (f'<p class="meta">… and {more:,} more frames (all are counted in the JSON).</p>' if more > 0 else ""))
    return f'<h2>Stored tokens check</h2>{box}{table}'


def _target_section(r: dict) -> str:
    t = r.get("target")
    if not t:
        return ""
    lines = []
    if t["cheapest_scheme"]:
        lines.append(f'Cheapest compared tokenizer with RMSE ≤ {t["rmse"]:g}: <b>{escape(t["cheapest_scheme"])}</b> '
                     f'({t["cheapest_scheme_tokens_mean"]:.2f} tokens per chunk).')
    elif t.get("compared", 1):
        lines.append(f'No compared tokenizer reaches RMSE ≤ {t["rmse"]:g}.')
    for s in t["sweeps"]:
        if s["value"] is not None:
            lines.append(f'Sweep <code>{escape(s["spec"])}</code>: cheapest setting <b>{s["param"]}={s["value"]}</b> '
                         f'({s["tokens_mean"]:.2f} tokens, RMSE {num(s["rmse"])}).')
        else:
            lines.append(f'Sweep <code>{escape(s["spec"])}</code>: no setting meets it (best RMSE {num(s["best_rmse"])}).')
    if t["sweeps"]:
        if t.get("cheapest_overall"):
            lines.append(f'Cheapest of everything scored: <b>{escape(t["cheapest_overall"])}</b> '
                         f'({t["cheapest_overall_tokens_mean"]:.2f} tokens, RMSE {num(t["cheapest_overall_rmse"])}).')
        else:
            lines.append("Nothing scored meets the target.")
    return f'<div class="box info" id="target">{"<br>".join(lines)}</div>'


def _figures(r: dict) -> list[str]:
    out = []
    schemes = r["schemes"]
    names = [str(n) for n in r["dim_names"]]
    if schemes:
        series = [(s["name"], s["error"]["scaled"]["per_dim"]["rmse"]) for s in schemes]
        out.append(_figure("error-per-dim", svg.grouped_bars(
            names, series, ylabel="RMSE (scaled)", title="Round-trip RMSE per action dim"),
            "Round-trip RMSE per action dim, one bar per tokenizer, scaled by half of each dim's 1st-99th "
            "percentile range (1.0 = half the dim's range). Physical-unit errors are in the tables below."))
        hists = [svg.histogram(s["tokens"]["histogram"]["edges"], s["tokens"]["histogram"]["counts"],
                               title=s["name"], xlabel="tokens per chunk", fill=svg.color(i))
                 for i, s in enumerate(schemes)]
        out.append(_figure("token-lengths", f'<div class="grid">{"".join(hists)}</div>',
                           "Histogram of tokens per chunk for each tokenizer "
                           "(naive bins would use H·D tokens for every chunk)."))
        rows = []
        for i, s in enumerate(schemes):
            tr = s.get("worst_trajectory")
            if not tr:
                continue
            h = len(tr["original"][0]) if tr["original"] else 0
            xs = list(range(h))
            panels = [svg.lines(xs, [("original", o, False, 7), ("reconstructed", rec, True, i)],
                                title=str(n), xlabel="step", ylabel="raw value")
                      for n, o, rec in zip(tr["dim_names"], tr["original"], tr["reconstructed"])]
            worst = s["worst_chunks"][0] if s["worst_chunks"] else {}
            where = ", ".join(f'{k.replace("_index", "")} {worst[k]}' for k in ("episode_index", "frame_index")
                              if k in worst)
            rows.append(f'<div class="meta"><span class="swatch" style="background:{svg.color(i)}"></span>'
                        f'<b>{escape(s["name"])}</b>: worst chunk {tr["chunk"]}'
                        f'{" (" + escape(where) + ")" if where else ""}, its {len(panels)} worst dims</div>'
                        f'<div class="grid">{"".join(panels)}</div>')
        out.append(_figure("worst-trajectories", "".join(rows),
                           "Original (solid black) against reconstructed (dashed) trajectory in physical "
                           "units for the dims with the largest error in each tokenizer's worst chunk."))
    target = (r.get("target") or {}).get("rmse")
    if r.get("sweeps"):
        series = [(s["spec"], [(p["tokens_mean"], p["rmse"], f'{s["param"]}={p["value"]}') for p in s["points"]])
                  for s in r["sweeps"]]
        hi = [(s["tokens_mean"], s["rmse"]) for s in (r.get("target") or {}).get("sweeps", [])
              if s["value"] is not None]
        out.append(_figure("sweep", svg.curve(series, title="Tokens against error", xlabel="mean tokens per chunk",
                                              ylabel="RMSE (scaled, log)", hline=target, highlight=hi),
                           "Each sweep refits its scheme at every setting; lower left is better. "
                           + ("The dashed line is the target RMSE; the ringed point is the cheapest setting "
                              "meeting it." if target else "")))
    elif schemes:
        series = [(s["name"], [(s["tokens"]["mean"], s["error"]["scaled"]["rmse"], "")]) for s in schemes]
        out.append(_figure("sweep", svg.curve(series, title="Tokens against error", xlabel="mean tokens per chunk",
                                              ylabel="RMSE (scaled, log)", hline=target),
                           "The compared tokenizers as points (run with --sweep scale=5,10,20,50 to trace a curve)."))
    return out


def _figure(key: str, body: str, caption: str) -> str:
    return f'<figure class="fig" data-fig="{key}">{body}<figcaption>{escape(caption)}</figcaption></figure>'


def render_html(result: dict[str, Any], *, title: str | None = None) -> str:
    """The whole page as a string; write it to a file and open it in any browser.

    >>> page = render_html({"source": {}, "horizon": 4, "action_dim": 1, "dim_names": ["x"],
    ...     "n_chunks": 0, "schemes": [], "sweeps": [], "target": None, "check": None, "notes": []})
    >>> page.startswith("<!DOCTYPE html>") and "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    True
    """
    src = result.get("source") or {}
    name = src.get("name") or src.get("path") or "action chunks"
    title = title or f"advtok report: {name}"
    meta = [f'{result.get("n_chunks", 0):,} chunks', f'horizon H={result.get("horizon")}',
            f'{result.get("action_dim")} action dims']
    for k in ("action_key", "n_episodes", "fps"):
        if src.get(k) is not None:
            meta.append(f"{k.replace('_', ' ')} {src[k]}")
    ho = result.get("holdout")
    if ho:
        eps = ho.get("episodes_scored")
        meta.append(f'scored on held-out {"episodes " + ", ".join(map(str, eps[:12])) + ("…" if len(eps) > 12 else "") if eps else "chunks"}'
                    f' ({ho["fraction"]:g}), fitted on {ho["chunks_fitted"]:,} chunks')
    parts = [f"<h1>{escape(title)}</h1>", f'<p class="meta">{escape(" · ".join(str(m) for m in meta))}</p>']
    parts.append(_check_section(result.get("check")))
    if result.get("schemes"):
        parts += ["<h2>Summary</h2>", _summary_table(result)]
    parts.append(_target_section(result))
    figs = _figures(result)
    if figs:
        parts += ["<h2>Pictures</h2>", *figs]
    if result.get("schemes"):
        parts += ["<h2>Error per dim</h2>", _per_dim_table(result), "<h2>Worst chunks</h2>", _worst_table(result)]
    if result.get("sweeps"):
        parts.append("<h2>Sweeps</h2>")
        for s in result["sweeps"]:
            rows = "".join(f'<tr><td>{p["value"]}</td><td>{p["tokens_mean"]:.2f}</td><td>{p["tokens_p95"]:g}</td>'
                           f'<td>{num(p["rmse"])}</td><td>{num(p["max_abs"])}</td>'
                           f'<td>{num(p.get("rmse_normalized"))}</td><td>{p["decode_failures"]}</td></tr>'
                           for p in s["points"])
            parts.append(f'<p><code>{escape(s["spec"])}</code></p><table class="sweep"><tr><th>{escape(s["param"])}</th>'
                         f'<th>tokens mean</th><th>p95</th><th>RMSE (scaled)</th><th>max abs (scaled)</th>'
                         f'<th>RMSE (normalized)</th><th>decode failures</th></tr>{rows}</table>')
    notes = list(result.get("notes") or [])
    notes.append("Scaled error is the physical error divided by half of each dim's 1st-99th percentile range "
                 "of the scored data, the same scale for every tokenizer; clipping counts as error. The sweep, "
                 "the worst chunks and the target RMSE use it.")
    notes.append("Normalized error is in each tokenizer's own normalized units against the original before any "
                 "clipping, where the quantization bound holds; a chunk that lost a value to clipping counts as "
                 "over the bound. vla0 normalizes by min/max, the others by quantiles, so compare schemes on the "
                 "scaled error instead.")
    parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{escape(n)}</li>" for n in notes) + "</ul>")
    data = to_json(result, indent=None).replace("</", "<\\/")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"generator\" content=\"advtok report\">"  # lets a later run know it may replace the file
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><title>{escape(title)}</title>"
            f"<style>{CSS}</style></head><body><main>{''.join(parts)}</main>"
            f'<script type="application/json" id="advtok-report">{data}</script></body></html>\n')


def write_html(result: dict[str, Any], path, *, title: str | None = None) -> None:
    """Write ``render_html(result)`` to ``path`` atomically (see ``advtok.atomic.write_file``)."""
    write_report(path, render_html(result, title=title), result, kind="report-html", option="--html")
