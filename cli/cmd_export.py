"""``advtok export``: write a fitted tokenizer in another project's layout.

``--format pi-fast`` writes the reference FAST processor's layout
(``processor_config.json`` with action_dim, min_token, scale, time_horizon and
vocab_size, next to ``tokenizer.json``) plus advtok's processor module and
``auto_map``, so transformers' ``AutoProcessor`` and lerobot's action step load
it as it is (see advtok/export.py). ``advtok.load`` reads it back.
"""

from __future__ import annotations

import json

import typer
from rich.console import Console


def export(
    fmt: str = typer.Option(..., "--format", "-f", help="Target layout. pi-fast: the reference FAST processor's "
                            "processor_config.json + tokenizer.json, loadable by AutoProcessor."),
    tokdir: str = typer.Argument(..., metavar="TOKDIR", help="Fitted advtok tokenizer folder, or its URI (a compat-mode FAST tokenizer for pi-fast)."),
    out: str = typer.Argument(..., metavar="OUT", help="Local folder to write; must not exist unless --overwrite."),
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
    from advtok.export import export as run_export

    result = run_export(tokdir, out, fmt, overwrite=overwrite)
    if as_json:
        typer.echo(json.dumps(result, indent=1))
        return
    console, cfg = Console(), result["processor_config"]
    console.print(f"wrote {result['out']} ({fmt}: {', '.join(result['files'])})", highlight=False)
    console.print(
        f"  H={cfg.get('time_horizon')} D={cfg.get('action_dim')} scale={cfg.get('scale')} "
        f"min_token={cfg.get('min_token')} vocab_size={cfg.get('vocab_size')}", highlight=False)
    for note in result["notes"]:
        console.print(f"  note: {note}", highlight=False)
