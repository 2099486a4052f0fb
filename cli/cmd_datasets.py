"""LeRobot dataset commands: ``advtok fit-bpe`` and ``advtok encode``.

Each parses its options, calls one function of ``advtok.lerobot`` and renders
the result: a short rich summary for people, ``--json`` for scripts. Library
errors (a bad dataset, a bad tokenizer) reach ``cli/app.py`` as
``DatasetError`` and print as one red line with exit code 1.
"""

from __future__ import annotations

import json
import warnings
from contextlib import contextmanager
from enum import Enum
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

console = Console(stderr=True)
out_console = Console()


# The registry's names (advtok.SCHEMES), written out so that `advtok --help` need not import the codes
# and numpy; tests/test_cli_errors.py checks the two agree.
class Scheme(str, Enum):
    fast = "fast"
    textual_fast = "textual-fast"
    bins = "bins"
    vla0 = "vla0"


class Engine(str, Enum):
    local = "local"
    ray = "ray"


class Unchanged(str, Enum):
    copy = "copy"
    hardlink = "hardlink"
    symlink = "symlink"


STAGES = {"read": "reading actions", "statistics": "statistics pass", "fit": "fitting the code", "evaluate": "round trip",
          "tokenize": "tokenizing files", "write": "writing files", "encode": "encoding files", "copy": "copying other files",
          "round trip": "round trips", "check": "checking stored tokens"}


@contextmanager
def _progress(enabled: bool):
    """A callback for the library's ``progress=``: one rich bar per stage."""
    if not enabled or not console.is_terminal:  # bars are for people; logs and pipes get the summary only
        yield None
        return
    with Progress(TextColumn("{task.description:<20}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        tasks: dict[str, int] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(STAGES.get(stage, stage), total=max(total, 1))
            bar.update(tasks[stage], completed=done, total=max(total, 1))

        yield update


def _print_summary(title: str, rows: list[tuple[str, str]]) -> None:
    """A command's summary for people: a two-column table on stdout."""
    t = Table(title=title, show_header=False)
    t.add_column(style="bold")
    t.add_column()
    for row in rows:
        t.add_row(*row)
    out_console.print(t)


@contextmanager
def _dataset_warnings(show: bool):
    """The reader's metadata warnings become yellow lines (the library keeps them in the result too)."""
    from advtok.lerobot import DatasetWarning

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetWarning)
        yield
    if show:
        for w in caught:
            if issubclass(w.category, DatasetWarning):
                console.print(f"[yellow]warning:[/] {w.message}", highlight=False, soft_wrap=True)


def fit_bpe(
    dataset: str = typer.Argument(..., metavar="DATASET", help="LeRobot dataset folder (holding meta/info.json and data/), or a URI: s3://bucket/prefix, or another fsspec URI."),
    out: str = typer.Option(..., "--out", "-o", help="Folder (or s3:// URI) to write the tokenizer artifact to."),
    scheme: Scheme = typer.Option(Scheme.fast, "--scheme", help="Action code to fit."),
    horizon: Optional[int] = typer.Option(None, "--horizon", show_default="10 steps", help="Chunk length H in steps."),
    horizon_seconds: Optional[float] = typer.Option(None, "--horizon-seconds", help="Chunk length in seconds (uses the dataset's fps); replaces --horizon."),
    vocab_size: Optional[int] = typer.Option(None, "--vocab-size", show_default="1024", help="BPE vocabulary size (fast, textual-fast only)."),
    scale: Optional[float] = typer.Option(None, "--scale", show_default="10", help="DCT coefficient scale (fast, textual-fast only)."),
    bins: Optional[int] = typer.Option(None, "--bins", show_default="256", help="Number of bins (bins only)."),
    vla0_max: Optional[int] = typer.Option(None, "--vla0-max", show_default="1000", help="Largest integer B (vla0 only)."),
    normalization: str = typer.Option("auto", "--normalization", help="quantile | minmax | meanstd | none; auto = minmax for vla0, quantile otherwise."),
    vlm_tokenizer: Optional[str] = typer.Option(None, "--vlm-tokenizer", show_default="qwen2.5",
                                                help="VLM tokenizer (vla0, textual-fast only): qwen2.5, a tokenizer.json path or a hub name."),
    compat: Optional[str] = typer.Option(None, "--compat", show_default="none: advtok's own BPE",
                                         help="pi-fast: train exactly like the reference FAST trainer (fast, textual-fast only)."),
    action_key: str = typer.Option("action", "--action-key", help="The dataset's action column."),
    stride: int = typer.Option(1, "--stride", help="Use every stride-th full window for fitting."),
    max_chunks: int = typer.Option(200_000, "--max-chunks", help="Fit on at most this many windows (an even random sample)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out folder."),
    engine: Engine = typer.Option(Engine.local, "--engine", help="local: this process; ray: the passes over the files as Ray tasks (the advtok[ray] extra)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", show_default="start a local Ray instance of one CPU per core",
                                              help="Join this Ray cluster (HOST:PORT)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout (no table)."),
) -> None:
    """Fit a tokenizer on a LeRobot dataset's actions and save it."""
    from advtok.lerobot import fit_dataset

    with _dataset_warnings(not as_json), _progress(not as_json) as progress:
        result = fit_dataset(
            dataset, out, scheme=scheme.value, horizon=horizon, horizon_seconds=horizon_seconds,
            normalization=normalization, scale=scale, vocab_size=vocab_size, bins=bins, vla0_max=vla0_max,
            vlm_tokenizer=vlm_tokenizer, compat=compat, action_key=action_key, stride=stride,
            max_chunks=max_chunks, overwrite=overwrite, progress=progress,
            engine=engine.value, ray_address=ray_address,
        )
    if as_json:
        out_console.print_json(json.dumps(result.to_json()))
        return
    tpc, rt, cl = result.tokens_per_chunk, result.roundtrip, result.clipped
    bound = result.bound.get("value")
    _print_summary(f"advtok fit-bpe: {result.scheme}, H={result.horizon}, D={result.action_dim}", [
        ("dataset", f"{result.dataset} ({result.frames} frames, {result.episodes} episodes)"),
        ("fitted on", f"{result.chunks_fitted} of {result.windows_available} full windows, normalization {result.normalization}"),
        ("clipping", cl.get("policy", "")),
        ("tokens per chunk", f"mean {tpc['mean']:.1f}, median {tpc['median']:.0f}, max {tpc['max']}"),
        ("round-trip error", f"max {rt['max_abs_error']:.4g} in action units; {rt['max_error_normalized']:.4g} "
         f"normalized ({rt['metric_normalized'].replace('_', ' ')}" + (f", bound {bound:.4g}" if bound else "")
         + f"), over all {rt.get('evaluated_chunks', result.chunks_fitted)} fitted chunks"),
        ("clipped", "nothing" if not (cl["normalization_total"] or cl["code_range"]) else
         f"{cl['normalization_total']} of {cl['values']} values at the normalization range, {cl['code_range']} at the code range"),
        ("vocab / pad id", f"{result.vocab_size} / {result.pad_id}"),
        ("saved", result.tokenizer_dir),
    ])


def encode(
    dataset: str = typer.Argument(..., metavar="DATASET", help="LeRobot dataset folder (or s3:// / fsspec URI) to read (never modified)."),
    tokenizer: str = typer.Option(..., "--tokenizer", "-t", help="Tokenizer folder (or URI) from advtok fit-bpe."),
    out: str = typer.Option(..., "--out", "-o", help="Folder (or s3:// URI) for the new dataset with token columns."),
    scheme: Optional[Scheme] = typer.Option(None, "--scheme", show_default="the tokenizer's",
                                            help="Render the artifact's code as another scheme where it allows that (fast <-> textual-fast)."),
    vlm_tokenizer: Optional[str] = typer.Option(None, "--vlm-tokenizer", show_default="the tokenizer's", help="VLM tokenizer for text schemes."),
    action_key: Optional[str] = typer.Option(None, "--action-key", show_default="the one the tokenizer was fitted on", help="Action column."),
    horizon: Optional[int] = typer.Option(None, "--horizon", show_default="the tokenizer's",
                                          help="Chunk length, only for tokenizer folders that record none (pi-FAST reference folders)."),
    workers: Optional[int] = typer.Option(None, "--workers", "-w", show_default="one per core; 1 for vla0 and textual-fast",
                                          help="Processes over data files (tokenizers with a VLM tokenizer would start their workers slowly)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out dataset."),
    engine: Engine = typer.Option(Engine.local, "--engine", help="local: this machine's processes; ray: Ray tasks (the advtok[ray] extra)."),
    ray_address: Optional[str] = typer.Option(None, "--ray-address", show_default="start a local Ray instance of --workers CPUs for the command",
                                              help="Join this Ray cluster (HOST:PORT)."),
    unchanged: Unchanged = typer.Option(Unchanged.copy, "--unchanged", help="How files that are not rewritten (videos, meta) reach --out: copy, hardlink (shares the source's file) or symlink (breaks if the source moves)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout (no table)."),
) -> None:
    """Write a copy of a LeRobot dataset with action.tokens, action.token_len and action.pad_steps columns."""
    from advtok.lerobot import encode_dataset

    with _dataset_warnings(not as_json), _progress(not as_json) as progress:
        result = encode_dataset(
            dataset, tokenizer, out, scheme=scheme.value if scheme else None, vlm_tokenizer=vlm_tokenizer,
            action_key=action_key, horizon=horizon, workers=workers, overwrite=overwrite, progress=progress,
            engine=engine.value, ray_address=ray_address, unchanged=unchanged.value,
        )
    if as_json:
        out_console.print_json(json.dumps(result.to_json()))
        return
    cl = result.clipped
    _print_summary(f"advtok encode: {result.scheme}, H={result.horizon}", [
        ("dataset", f"{result.dataset} ({result.codebase_version}, {result.frames} frames, {result.files} file{'' if result.files == 1 else 's'})"),
        ("tokens per frame", f"mean {result.tokens_per_frame['mean']:.1f}, padded to L={result.token_length} with id {result.pad_id}"),
        ("frames past episode end", str(result.padded_frames)),
        ("clipped", "nothing" if not (cl["normalization_total"] or cl["code_range"]) else
         f"{cl['normalization_total']} values at the normalization range, {cl['code_range']} at the code range"
         f" ({100 * cl.get('share', 0.0):.2f}% of the chunk values)"),
        ("rewritten whole", "none: every data file kept its column bytes" if not result.rewritten_files else
         f"{result.rewritten_files} data file{'' if result.rewritten_files == 1 else 's'} ("
         + ", ".join(f"{n} {case}" for case, n in result.rewritten_cases.items()) + ")"),
        ("speed", f"{result.frames_per_second:,.0f} frames/s ({result.seconds:.1f} s)"),
        ("written", result.out),
    ])
