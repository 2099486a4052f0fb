"""The report in the terminal: rich tables for people (``--json`` is for scripts)."""

from __future__ import annotations

from typing import Any

from rich.console import Console, Group
from rich.table import Table
from rich.text import Text

from advtok.report.rows import num, summary_rows


def summary_table(r: dict) -> Table:
    """Metrics down the side, one column per tokenizer."""
    t = Table(title="Tokens and round-trip error per tokenizer", title_justify="left")
    t.add_column("", no_wrap=True)
    for s in r["schemes"]:
        t.add_column(s["name"], justify="right", overflow="fold")
    last = None
    for section, label, cells, alarms in summary_rows(r):
        if section != last:
            t.add_row(Text(section, style="bold cyan"), *[""] * len(cells), end_section=False)
            last = section
        t.add_row("  " + label, *[Text(c, style="bold red" if a else "") for c, a in zip(cells, alarms)])
    return t


def per_dim_table(r: dict, max_dims: int = 64) -> Table:
    t = Table(title="RMSE per dim: scaled | physical", title_justify="left")
    t.add_column("dim", no_wrap=True)
    for s in r["schemes"]:
        t.add_column(s["name"], justify="right", no_wrap=True)
    for j, name in enumerate(r["dim_names"][:max_dims]):
        cells = [f'{num(s["error"]["scaled"]["per_dim"]["rmse"][j], 3)} | '
                 f'{num(s["error"]["physical"]["per_dim"]["rmse"][j], 3)}' for s in r["schemes"]]
        t.add_row(str(name), *cells)
    return t


def worst_table(r: dict) -> Table:
    t = Table(title="Worst chunks (by scaled RMSE)", title_justify="left")
    for col in ("scheme", "chunk", "episode", "frame", "RMSE scaled", "max|e| phys", "tokens"):
        t.add_column(col, justify="left" if col == "scheme" else "right", no_wrap=True)
    for s in r["schemes"]:
        for w in s["worst_chunks"][:3]:
            t.add_row(s["name"], str(w["chunk"]), str(w.get("episode_index", "–")), str(w.get("frame_index", "–")),
                      num(w["rmse"]), num(w["max_abs_physical"]), str(w["tokens"]))
    return t


def sweep_table(s: dict) -> Table:
    t = Table(title=f'Sweep {s["spec"]}', title_justify="left")
    for col in (s["param"], "tok mean", "p95", "RMSE scaled", "max|e| scaled", "RMSE norm", "fail"):
        t.add_column(col, justify="right", no_wrap=True)
    for p in s["points"]:
        t.add_row(str(p["value"]), f'{p["tokens_mean"]:.2f}', f'{p["tokens_p95"]:g}', num(p["rmse"]),
                  num(p["max_abs"]), num(p.get("rmse_normalized")), str(p["decode_failures"]))
    return t


def check_renderables(c: dict) -> list:
    out = []
    if c.get("frames_over_bound_as_encoded"):
        out.append(Text(f'note: {c["frames_over_bound_as_encoded"]:,} frames decode outside the bound only because '
                        "encoding clipped them (see clipping); their stored tokens are what encoding gives",
                        style="yellow"))
    if c["ok"]:
        out.append(Text(f'check: all {c["frames_checked"]:,} frames of {c["column"]} decode to their chunk '
                        "within the bound", style="bold green"))
        return out
    out.append(Text(f'check FAILED: {c["frames_failed"]:,} of {c["frames_checked"]:,} frames of {c["column"]} '
                    "do not decode to their chunk within the bound", style="bold red"))
    t = Table(title="Frames whose stored tokens are wrong", title_justify="left")
    for col in ("index", "episode", "frame", "what is wrong"):
        t.add_column(col, justify="left" if col == "what is wrong" else "right")
    for f in c["failures"][:20]:
        t.add_row(str(f.get("index", "–")), str(f.get("episode_index", "–")), str(f.get("frame_index", "–")),
                  f["reason"])
    out.append(t)
    if c["frames_failed"] > 20:
        out.append(Text(f'... and {c["frames_failed"] - 20} more (see --json)'))
    return out


def render_table(result: dict[str, Any], console: Console | None = None) -> None:
    """Print the report to ``console`` (stdout by default).

    >>> from rich.console import Console
    >>> render_table({"source": {}, "schemes": [], "sweeps": [], "target": None, "check": None,
    ...               "n_chunks": 0, "horizon": 4, "action_dim": 1, "dim_names": ["x"], "notes": []},
    ...              Console(width=80, file=open("/dev/null", "w")))
    """
    console = console or Console()
    src = result.get("source") or {}
    head = f'{src.get("name") or src.get("path") or "chunks"}: {result.get("n_chunks", 0):,} chunks, ' \
           f'H={result.get("horizon")}, D={result.get("action_dim")}'
    items: list = [Text(head, style="bold")]
    if result.get("schemes"):
        items += [summary_table(result), per_dim_table(result), worst_table(result)]
    items += [sweep_table(s) for s in result.get("sweeps") or []]
    t = result.get("target")
    if t:
        if t["cheapest_scheme"]:
            items.append(Text(f'target RMSE {t["rmse"]:g}: cheapest compared tokenizer is {t["cheapest_scheme"]} '
                              f'({t["cheapest_scheme_tokens_mean"]:.2f} tokens/chunk)', style="green"))
        elif t.get("compared", 1):
            items.append(Text(f'target RMSE {t["rmse"]:g}: no compared tokenizer meets it', style="yellow"))
        for s in t["sweeps"]:
            if s["value"] is not None:
                items.append(Text(f'target RMSE {t["rmse"]:g}: {s["spec"]} -> cheapest {s["param"]}={s["value"]} '
                                  f'({s["tokens_mean"]:.2f} tokens/chunk, RMSE {num(s["rmse"])})', style="green"))
            else:
                items.append(Text(f'target RMSE {t["rmse"]:g}: {s["spec"]} -> no setting meets it '
                                  f'(best RMSE {num(s["best_rmse"])})', style="yellow"))
    if t and (t["sweeps"] or not t.get("compared", 1)):
        if t.get("cheapest_overall"):
            items.append(Text(f'target RMSE {t["rmse"]:g}: cheapest of everything scored is {t["cheapest_overall"]} '
                              f'({t["cheapest_overall_tokens_mean"]:.2f} tokens/chunk, '
                              f'RMSE {num(t["cheapest_overall_rmse"])})', style="bold green"))
        else:
            items.append(Text(f'target RMSE {t["rmse"]:g}: nothing scored meets it', style="bold yellow"))
    for n in result.get("notes") or []:
        items.append(Text(f"note: {n}", style="dim"))
    if result.get("check"):  # last, so the bad frames sit right above the exit message
        items += check_renderables(result["check"])
    console.print(Group(*items))
