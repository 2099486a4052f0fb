"""``advtok export``: write a fitted tokenizer in another project's layout.

``--format pi-fast`` writes the reference FAST processor's layout
(``processor_config.json`` with action_dim, min_token, scale, time_horizon and
vocab_size, next to ``tokenizer.json``) plus advtok's processor module and
``auto_map``, so transformers' ``AutoProcessor`` and lerobot's action step load
it as it is (see advtok/export.py). ``advtok.load`` reads it back.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from advtok.errors import AdvtokError

FORMATS = ("pi-fast",)


def _check_exportable(tok, tokdir: Path) -> None:
    """Say why a tokenizer cannot become a reference FAST processor, and what to do instead."""
    fit_hint = "advtok.fit(chunks, scheme='fast', compat='pi-fast')"
    if tok.scheme not in ("fast", "textual-fast"):
        raise AdvtokError(
            f"--format pi-fast writes a FAST tokenizer, but {tokdir} holds a {tok.scheme} tokenizer, which the "
            f"reference processor cannot represent. Fit a FAST tokenizer in compat mode ({fit_hint}) and export that."
        )
    if tok.compat != "pi-fast":
        raise AdvtokError(
            f"{tokdir} holds a FAST tokenizer with advtok's own BPE (compat=None); the reference processor reads only "
            f"its byte-level BPE, so these ids would not survive the trip. Refit on the same chunks with "
            f"compat='pi-fast' ({fit_hint}) and export that."
        )


def export(
    fmt: str = typer.Option(..., "--format", "-f", help="Target layout. pi-fast: the reference FAST processor's "
                            "processor_config.json + tokenizer.json, loadable by AutoProcessor."),
    tokdir: Path = typer.Argument(..., metavar="TOKDIR", help="Fitted advtok tokenizer folder (a compat-mode FAST tokenizer for pi-fast)."),
    out: Path = typer.Argument(..., metavar="OUT", help="Folder to write; must not exist unless --overwrite."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUT if it exists."),
    as_json: bool = typer.Option(False, "--json", help="Print what was written as JSON on stdout (no summary)."),
) -> None:
    """Write the tokenizer in TOKDIR to OUT in another project's layout.

    The pi-fast layout has no normalization step: feed its loader chunks
    normalized the way this tokenizer normalizes them (a tokenizer fitted with
    compat='pi-fast' has none by default). A textual-fast tokenizer exports
    its FAST code.

    Example: advtok export --format pi-fast runs/tok-fast runs/pi-fast-processor
    """
    import advtok
    from advtok.pifast import CONFIG, export_reference

    if fmt not in FORMATS:
        raise AdvtokError(f"unknown export format {fmt!r}; expected one of: {', '.join(FORMATS)}")
    tok = advtok.load(tokdir)
    _check_exportable(tok, tokdir)
    written = export_reference(tok, out, overwrite=overwrite, sources=[tokdir])
    cfg = json.loads((written / CONFIG).read_text(encoding="utf-8"))
    files = sorted(p.name for p in written.iterdir())
    normalization = tok.normalizer.mode if tok.normalizer is not None else None
    if as_json:
        typer.echo(json.dumps({"format": fmt, "out": str(written), "files": files, "processor_config": cfg,
                               "normalization": normalization}, indent=1))
        return
    console = Console()
    console.print(f"wrote {written} ({fmt}: {', '.join(files)})", highlight=False)
    console.print(
        f"  H={cfg.get('time_horizon')} D={cfg.get('action_dim')} scale={cfg.get('scale')} "
        f"min_token={cfg.get('min_token')} vocab_size={cfg.get('vocab_size')}", highlight=False)
    if normalization is not None:
        console.print(
            f"  note: the reference processor does not normalize; normalize inputs with this tokenizer's "
            f"{normalization} statistics first (kept in advtok_normalization.json)", highlight=False)
    if tok.scheme == "textual-fast":
        console.print("  note: exported the FAST code under this textual-fast tokenizer (ids, not text)",
                      highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``advtok export`` to ``app``."""
    app.command("export")(export)
