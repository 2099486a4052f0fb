"""``advtok report``: tokens against round-trip error, side by side, as a table, JSON and HTML."""

from __future__ import annotations

from typing import List, Optional

import typer
from rich.console import Console

from advtok.cli.cmd_datasets import Engine, _progress


def report(
    dataset: str = typer.Argument(..., metavar="DATASET", help="LeRobot dataset folder (or an encoded copy to check; or an s3:// / fsspec URI), or a .npy file of chunks (N, H, D)."),
    tokenizer: Optional[List[str]] = typer.Option(None, "--tokenizer", "-t", metavar="TOKDIR", help="Fitted tokenizer folder (or URI) to score; repeatable."),
    schemes: Optional[str] = typer.Option(None, "--schemes", "-s", metavar="LIST", help="Fit and score these schemes: a comma list of bins,fast,vla0,textual-fast."),
    horizon: Optional[int] = typer.Option(None, "--horizon", "-H", show_default="the first tokenizer's, else 10",
                                          help="Chunk length H for --schemes and for tokenizers that record none."),
    vlm_tokenizer: Optional[str] = typer.Option(None, "--vlm-tokenizer", show_default="qwen2.5", help="VLM tokenizer for vla0 / textual-fast."),
    as_json: bool = typer.Option(False, "--json", help="Print every number as JSON on stdout (no table)."),
    json_out: Optional[str] = typer.Option(None, "--json-out", metavar="FILE", help="Write every number as JSON to this file or URI (the table still prints)."),
    html_out: Optional[str] = typer.Option(None, "--html", metavar="FILE", help="Write a self-contained HTML page with the pictures to this file or URI."),
    sweep: Optional[List[str]] = typer.Option(None, "--sweep", metavar="PARAM=V1,V2,..", help="Refit over settings, e.g. scale=5,10,20,50 or bins=64,256,1024; repeatable."),
    target_rmse: Optional[float] = typer.Option(None, "--target-rmse", help="Name the cheapest setting whose RMSE is at most this (scaled: 1.0 = half a dim's q01..q99 range)."),
    action_key: Optional[str] = typer.Option(None, "--action-key", show_default="action, or actions where only that exists", help="Action column."),
    stride: int = typer.Option(1, "--stride", min=1, help="Score every N-th frame's chunk (for large datasets)."),
    holdout: float = typer.Option(0.0, "--holdout", min=0.0, max=0.95, help="Fit --schemes/--sweep on the other episodes and score every tokenizer on this fraction of them (0: fit and score on all)."),
    engine: Engine = typer.Option(Engine.local, "--engine", help="local: this process; ray: the round trips and the stored-token check as Ray tasks (the advtok[ray] extra)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", show_default="start a local Ray instance of one CPU per core",
                                              help="Join this Ray cluster (HOST:PORT)."),
) -> None:
    """Show what each tokenizer costs in tokens and round-trip error on DATASET.

    On a dataset written by 'advtok encode' it also checks that every frame's
    stored tokens decode to that frame's action chunk, and exits 1 naming any
    frame that does not.

    Example: advtok report data/so101 --schemes bins,fast --sweep scale=5,10,20 --html report.html
    """
    import advtok.report as rep

    with _progress(not as_json) as progress:  # bars on stderr, for people: the table or JSON follows
        result = rep.report(dataset, tokenizers=[str(t) for t in tokenizer or []], schemes=schemes, horizon=horizon,
                            vlm_tokenizer=vlm_tokenizer, sweeps=list(sweep or []), target_rmse=target_rmse,
                            action_key=action_key, stride=stride, holdout=holdout, progress=progress,
                            engine=engine.value, ray_address=ray_address)
    if as_json:
        typer.echo(rep.to_json(result))
    else:
        rep.render_table(result, Console())
    if json_out is not None:
        rep.to_json(result, json_out)
        Console(stderr=True).print(f"wrote {json_out}", highlight=False, markup=False)
    if html_out is not None:
        rep.write_html(result, html_out)
        Console(stderr=True).print(f"wrote {html_out}", highlight=False, markup=False)
    rep.raise_for_check(result)  # after the report, which shows the failing frames
