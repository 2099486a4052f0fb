"""Benchmark: peak RSS and time of ``fit_dataset`` (``advtok fit-bpe``), bounded-memory fit against the old one.

The old fit kept every frame of the action column in memory to compute exact
quantiles; the new one merges per-file summaries and finds the quantiles by rank
in further passes over the files (advtok/lerobot/stats.py). Both give the same
tokenizer. For each size this generates a v3.0 dataset with
``bench_lerobot.generate`` (6-dim float32 actions), runs each fit in its own
process and reads that process's peak RSS from ``wait4``. The old code is taken
from git (``--baseline-rev``) into a temporary folder; its results are checked
to be byte-identical to the new ones. The slope between the two largest sizes is
the memory each further frame costs.

Run:  python benchmarks/bench_fit_memory.py                       (1M and 5M frames, about 5 minutes on 2 cores)
      python benchmarks/bench_fit_memory.py --frames 1e6 5e6 50e6 --no-baseline
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_lerobot import generate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BASELINE_REV = "c7167a5"  # main before the bounded-memory fit
FIT = ("import sys; from advtok.lerobot import fit_dataset; "
       "fit_dataset(sys.argv[1], sys.argv[2], scheme='fast', horizon=10, max_chunks=int(sys.argv[3]), overwrite=True)")


def baseline_tree(rev: str, where: Path) -> Path:
    """The advtok package as of ``rev``, with this checkout's compiled extension next to it."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "advtok"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(where)], input=archive, check=True)
    for lib in (REPO / "advtok").glob("*.so"):
        shutil.copy2(lib, where / "advtok" / lib.name)
    return where


def run_fit(dataset: Path, out: Path, max_chunks: int, pythonpath: Path | None) -> tuple[float, int]:
    """Wall seconds and peak RSS bytes of one fit in a fresh process."""
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", FIT, str(dataset), str(out), str(max_chunks)], env=env,
                            cwd=tempfile.gettempdir(), stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    if status:
        raise SystemExit(f"fit failed: {proc.stderr.read().decode()[-2000:]}")
    return seconds, usage.ru_maxrss * 1024  # Linux reports kilobytes


def same_files(a: Path, b: Path) -> bool:
    return all((b / p.name).read_bytes() == p.read_bytes() for p in a.iterdir() if p.suffix == ".json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=float, nargs="+", default=[1e6, 5e6])
    ap.add_argument("--frames-per-file", type=int, default=100_000)
    ap.add_argument("--max-chunks", type=int, default=50_000)
    ap.add_argument("--baseline-rev", default=BASELINE_REV)
    ap.add_argument("--no-baseline", action="store_true", help="measure the new fit only")
    ap.add_argument("--keep", type=Path, help="generate datasets here and keep them (default: a temporary folder)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="advtok-bench-fit-"))
    data = args.keep or work
    old = None if args.no_baseline else baseline_tree(args.baseline_rev, Path(tempfile.mkdtemp(dir=work)))
    rows = []
    try:
        for frames in map(int, args.frames):
            ds = generate(data / f"fit-{frames}", frames, frames_per_file=args.frames_per_file)
            files = len(list((ds / "data").rglob("*.parquet")))
            for what, path in (("new", None), ("old", old)):
                if what == "old" and old is None:
                    continue
                sec, rss = run_fit(ds, work / f"tok-{what}", args.max_chunks, path)
                rows.append((what, frames, files, sec, rss))
                print(f"{what} {frames:,} frames: {sec:.1f} s, peak RSS {rss / 2**20:,.0f} MB", flush=True)
            if old is not None:
                assert same_files(work / "tok-new", work / "tok-old"), "the two fits differ"
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nfast, horizon 10, --max-chunks {args.max_chunks}, {args.frames_per_file:,} frames per file\n")
    print("| fit | frames | files | seconds | peak RSS MB |")
    print("|---|---:|---:|---:|---:|")
    for what, frames, files, sec, rss in rows:
        print(f"| {what} | {frames:,} | {files} | {sec:.1f} | {rss / 2**20:,.0f} |")
    for what in ("new", "old"):
        mine = [r for r in rows if r[0] == what]
        if len(mine) >= 2:
            (_, f0, _, _, m0), (_, f1, _, _, m1) = mine[-2:]
            print(f"{what}: {(m1 - m0) / (f1 - f0):.1f} bytes of peak RSS per further frame")


if __name__ == "__main__":
    main()
