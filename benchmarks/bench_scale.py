"""Scale benchmark: ``advtok encode`` by engine, CPUs and ``--unchanged`` mode on generated datasets.

In one run, on generated LeRobot v3.0 datasets (6-dim smooth actions, FAST, H=10):
- the large dataset (default 5M frames in 500 files): frames/s for ``--engine local``
  (``--workers`` 1 and 2) and ``--engine ray`` (1 and 2 CPUs), Ray both as a local instance the
  command starts and stops, and joining a running one-node cluster of that many CPUs
  (``--ray-address``, what a real cluster looks like: its object store as large as ``ray start``
  makes one, not ``ray.cluster_utils``' 150 MiB test default, which spilled FAST's token arrays to disk);
- the same dataset with generated video files (default 2 GB) under each ``--unchanged`` mode;
- a small-file dataset (default 300k frames in 1000 files, DROID's ~300 frames per file), so the
  per-file and per-frame costs can be told apart; and from them a paper model of DROID;
- a dataset of half the large one's frames in half its files (the same frames per file), so "time
  linear in frames" is checked per engine: the time per frame past the fixed cost, large over half;
- ``fit-bpe`` (bins, quantile statistics: the passes over the files dominate) on the large
  dataset, local against Ray on the running cluster (wall seconds of the command).

CPUs are compared like with like: a row of C CPUs runs every process it starts on the same C cores
(``os.sched_setaffinity``, which child processes inherit): the local command, and for Ray the
command, the cluster's (or its own instance's) daemons and its workers alike. Without that, "local,
1 worker" would still use both cores (its threads over files and the compiled loops' threads),
while a 1-CPU Ray cluster runs one single-threaded task at a time. With all the machine's cores
(the 2-CPU rows here) nothing is pinned.

Every encode number is the command's own ``seconds`` (``--json``), the median of ``--repeats`` runs:
imports and the interpreter start are left out, a local Ray instance's start and stop are in.
The video runs are the median of ``--video-repeats``. The settings take turns run by run, after
every dataset has been read once and every setting has run once untimed, so a cold page cache or
a cluster still starting its workers falls on none of them. Ratios are taken within this one run,
and the load average is printed with each dataset (the machine may be shared).

    python benchmarks/bench_scale.py                      # the full size (slow on 2 cores)
    python benchmarks/bench_scale.py --frames 1000000 --files 100 --video-gb 0.5
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_lerobot import generate, run_encode_cli  # noqa: E402

VIDEO_KEY = "observation.images.front"
VIDEO_BLOCK = 8 << 20  # random bytes written again and again: what matters is the size, not the content

# The object store a `ray start --head` node gets by default (30% of memory; /dev/shm permitting), not
# ray.cluster_utils' test default of 150 MiB: FAST's token arrays of 5M frames (230 MB as int32, half as uint16) wait there
# between the two stages, and a 150 MiB store spilled them to disk, which a real cluster would not do.
CLUSTER = r"""
import os, sys
from advtok.lerobot import engines
ray = engines._import_ray(loopback=True)
from ray.cluster_utils import Cluster
store = int(0.3 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
store = min(store, int(0.95 * os.statvfs("/dev/shm").f_frsize * os.statvfs("/dev/shm").f_blocks))
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": int(sys.argv[1]), "include_dashboard": False,
                                                        "object_store_memory": store})
cluster.wait_for_nodes()
print(cluster.address, flush=True)
sys.stdin.readline()
cluster.shutdown()
"""


ALL_CPUS = sorted(os.sched_getaffinity(0))


@contextmanager
def on_cpus(cpus: int):
    """This process, and every process it starts meanwhile (they inherit it), on the first ``cpus`` cores."""
    os.sched_setaffinity(0, ALL_CPUS[:cpus])
    try:
        yield
    finally:
        os.sched_setaffinity(0, ALL_CPUS)


def with_videos(base: Path, root: Path, total_bytes: int) -> Path:
    """``base`` plus one generated video file per data file, ``total_bytes`` in all, declared as v3.0 declares them.

    The data and meta files are hard links to ``base``'s (the benchmark only reads them).
    """
    if (root / "meta" / "info.json").is_file():
        return root
    for p in base.rglob("*"):
        if p.is_file() and p.name != "info.json":
            dst = root / p.relative_to(base)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.link(p, dst)
    info = json.loads((base / "meta" / "info.json").read_text())
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    info["features"][VIDEO_KEY] = {"dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"],
                                   "info": {"video.codec": "av1", "video.fps": info["fps"]}}
    files = sorted((base / "data").rglob("*.parquet"))
    per_file = total_bytes // len(files)
    block = np.random.default_rng(1).bytes(VIDEO_BLOCK)
    for n in range(len(files)):
        path = root / info["video_path"].format(video_key=VIDEO_KEY, chunk_index=0, file_index=n)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as fh:
            left = per_file
            while left > 0:
                fh.write(block[: min(left, len(block))])
                left -= len(block)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return root


def placing(video: Path, scratch: Path) -> dict[str, float]:
    """Seconds to put the video dataset's unchanged files (videos, meta) in a new folder, by mode: the stage
    ``--unchanged`` changes, alone. The source is in the page cache (the runs above read it), copy's best case."""
    from advtok.lerobot import unchanged

    files = [p for p in video.rglob("*") if p.is_file() and "data" not in p.relative_to(video).parts[:1]
             and p.name != "info.json"]
    out = {}
    for mode in unchanged.MODES:
        dst_root = scratch / f"place-{mode}"
        shutil.rmtree(dst_root, ignore_errors=True)
        t0 = time.perf_counter()
        for p in files:
            dst = dst_root / p.relative_to(video)
            dst.parent.mkdir(parents=True, exist_ok=True)
            unchanged.place(p, dst, mode)
        out[mode] = time.perf_counter() - t0
        shutil.rmtree(dst_root, ignore_errors=True)
    return out


class OneNodeCluster:
    """A running one-node Ray cluster of ``cpus`` CPUs on 127.0.0.1, in a helper process."""

    def __init__(self, cpus: int):
        with on_cpus(cpus):  # its daemons and workers run on the cores of the rows that use it
                self.proc = subprocess.Popen([sys.executable, "-c", CLUSTER, str(cpus)], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        self.address = self.proc.stdout.readline().strip()
        if not self.address:
            raise SystemExit("the Ray cluster did not start")

    def stop(self) -> None:
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()
        self.proc.wait(timeout=120)


def configs(clusters: dict[int, OneNodeCluster]) -> list[tuple[str, int, tuple]]:
    """(label, CPUs, extra CLI arguments) of every engine setting."""
    out = []
    for cpus in (1, 2):
        out.append(("local", cpus, ()))
        out.append(("ray, own instance", cpus, ("--engine", "ray")))
        out.append(("ray, running cluster", cpus, ("--engine", "ray", "--ray-address", clusters[cpus].address)))
    return out


def interleaved(dataset: Path, tok: Path, out: Path, settings: list, extra: tuple, repeats: int) -> list[float]:
    """The median encode seconds of ``dataset`` per setting, the settings taking turns run by run (round r runs
    every setting once), so that a drift of the machine (a cold page cache, a neighbour, Ray's workers still
    starting) falls on all of them alike rather than on whichever setting came first."""
    runs: list[list[float]] = [[] for _ in settings]
    for _ in range(repeats):
        for i, (_, cpus, more) in enumerate(settings):
            with on_cpus(cpus):
                seconds, _, _ = run_encode_cli(dataset, tok, out, cpus, more + extra)
            runs[i].append(seconds)
    shutil.rmtree(out, ignore_errors=True)
    return [float(np.median(r)) for r in runs]


def read_through(root: Path) -> None:
    """Every file under ``root`` read once, so that no setting pays for reading it from disk first."""
    for p in sorted(root.rglob("*")):
        if p.is_file():
            with open(p, "rb") as fh:
                while fh.read(1 << 24):
                    pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5_000_000)
    parser.add_argument("--files", type=int, default=500)
    parser.add_argument("--video-gb", type=float, default=2.0)
    parser.add_argument("--small-frames", type=int, default=300_000, help="the small-file dataset's frames")
    parser.add_argument("--small-files", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--video-repeats", type=int, default=1)
    parser.add_argument("--s3-latency-ms", type=float, default=30.0, help="the DROID model's S3 request latency")
    parser.add_argument("--s3-requests", type=int, default=3, help="the DROID model's S3 requests per data file")
    parser.add_argument("--scratch", type=Path, default=None, help="working folder (default: a temp folder)")
    args = parser.parse_args()

    from advtok.lerobot import fit_dataset

    scratch = args.scratch or Path(tempfile.mkdtemp(prefix="advtok-bench-scale-"))
    scratch.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    big = generate(scratch / f"gen-{args.frames}-{args.files}", args.frames, frames_per_file=args.frames // args.files,
                   episode=min(400, args.frames // args.files))
    small = generate(scratch / f"gen-{args.small_frames}-{args.small_files}", args.small_frames,
                     frames_per_file=args.small_frames // args.small_files,
                     episode=min(400, args.small_frames // args.small_files))
    half = generate(scratch / f"gen-{args.frames // 2}-{args.files // 2}", args.frames // args.files * (args.files // 2),
                    frames_per_file=args.frames // args.files, episode=min(400, args.frames // args.files))
    tiny = generate(scratch / "gen-tiny", 300, frames_per_file=300, episode=300)  # the fixed cost of a command
    video = with_videos(big, scratch / f"gen-{args.frames}-{args.files}-video", int(args.video_gb * (1 << 30)))
    tok = scratch / "tok"
    if not tok.is_dir():
        fit_dataset(big, tok, scheme="fast", horizon=10, max_chunks=50_000)
    print(f"generated and fitted in {time.perf_counter() - t0:.0f} s; load average {os.getloadavg()[0]:.1f}", flush=True)

    clusters = {cpus: OneNodeCluster(cpus) for cpus in (1, 2)}
    rows = []
    try:
        out = scratch / "out"
        for root in (big, small, half, tiny, video):
            read_through(root)
        settings = configs(clusters)
        interleaved(tiny, tok, out, settings, (), 1)  # untimed: every cluster's workers up, advtok imported once
        cases = {"tiny": (tiny, (), args.repeats), "big": (big, (), args.repeats), "half": (half, (), args.repeats),
                 "small": (small, (), args.repeats)}
        cases.update({mode: (video, ("--unchanged", mode), args.video_repeats) for mode in ("copy", "hardlink", "symlink")})
        seconds, loads = {}, {}
        for name, (dataset, extra, repeats) in cases.items():
            seconds[name] = interleaved(dataset, tok, out, settings, extra, repeats)
            loads[name] = os.getloadavg()[0]
            print(f"{name:8}: " + ", ".join(f"{label} ({cpus}) {t:.2f} s" for (label, cpus, _), t in
                                           zip(settings, seconds[name])) + f"; load {loads[name]:.1f}", flush=True)
        for i, (label, cpus, _) in enumerate(settings):
            modes = {m: seconds[m][i] for m in ("copy", "hardlink", "symlink")}
            rows.append((label, cpus, seconds["big"][i], seconds["small"][i], modes, seconds["tiny"][i],
                         seconds["half"][i], loads["big"]))
        fits = fit_rows(big, scratch, clusters, args.repeats)
    finally:
        for c in clusters.values():
            c.stop()
    report(rows, args, placing(video, scratch), fits)


def fit_rows(big: Path, scratch: Path, clusters: dict, repeats: int) -> list[tuple[str, int, float]]:
    """Median wall seconds of ``advtok fit-bpe`` (bins, quantile) on ``big``: local (one process and its threads),
    and Ray on the running cluster, on 1 and 2 CPUs (``on_cpus``). Wall time, so each includes the interpreter start
    and imports (about 2 s) alike."""
    settings = [row for c in (1, 2) for row in (("local", c, ()), ("ray, running cluster", c, (
        "--engine", "ray", "--ray-address", clusters[c].address)))]
    runs: list[list[float]] = [[] for _ in settings]
    for _ in range(repeats):  # the settings take turns, as in ``interleaved``
        for i, (label, cpus, extra) in enumerate(settings):
            cmd = [sys.executable, "-m", "advtok.cli.app", "fit-bpe", str(big), "--out", str(scratch / "fit-out"),
                   "--scheme", "bins", "--horizon", "10", "--max-chunks", "50000", "--overwrite", "--json", *extra]
            t0 = time.perf_counter()
            with on_cpus(cpus):
                proc = subprocess.run(cmd, capture_output=True, text=True)
            runs[i].append(time.perf_counter() - t0)
            if proc.returncode:
                raise SystemExit(f"advtok fit-bpe failed: {proc.stderr[-2000:]}")
    load = os.getloadavg()[0]
    out = [(label, cpus, float(np.median(r)), load) for (label, cpus, _), r in zip(settings, runs)]
    for label, cpus, t, _ in out:
        print(f"fit-bpe {label:22} cpus={cpus}: {t:.2f} s; load {load:.1f}", flush=True)
    return out


def report(rows, args, place: dict[str, float], fits=()) -> None:
    local = {cpus: r for r in rows for cpus in [r[1]] if r[0] == "local"}
    gb = args.video_gb
    print()
    print(f"| engine | CPUs | {args.frames / 1e6:g}M frames, {args.files} files: s | frames/s | vs local | "
          f"{args.small_frames / 1e3:g}k frames, {args.small_files} files: s | vs local | "
          f"+ {gb:g} GB video, copy: s | hardlink: s | symlink: s | copy / hardlink | hardlink / no video |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, cpus, s_big, s_small, modes, *_ in rows:
        base = local[cpus]
        print(f"| {label} | {cpus} | {s_big:.2f} | {args.frames / s_big:,.0f} | {s_big / base[2]:.2f}x | "
              f"{s_small:.2f} | {s_small / base[3]:.2f}x | {modes['copy']:.2f} | {modes['hardlink']:.2f} | "
              f"{modes['symlink']:.2f} | {modes['copy'] / modes['hardlink']:.1f}x | {modes['hardlink'] / s_big:.2f} |")
    print()
    print("Linear in frames: the large dataset against one of half its frames and files, per engine. Per-frame time "
          "is (t - c) / frames, with c the one-file command's time.")
    print("| engine | CPUs | half: s | frames/s | large: s | frames/s | per-frame time, large / half | load |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for label, cpus, s_big, _, _, s_tiny, s_half, load in rows:
        f_half = args.frames // args.files * (args.files // 2)
        ratio = ((s_big - s_tiny) / args.frames) / ((s_half - s_tiny) / f_half)
        print(f"| {label} | {cpus} | {s_half:.2f} | {f_half / s_half:,.0f} | {s_big:.2f} | {args.frames / s_big:,.0f} | "
              f"{ratio:.2f} | {load:.1f} |")
    if fits:
        print()
        print("fit-bpe (bins, quantile, --max-chunks 50000) on the large dataset, wall seconds of the command:")
        print("| engine | CPUs | s | vs local | load |")
        print("|---|---:|---:|---:|---:|")
        local_fit = {cpus: secs for label, cpus, secs, _ in fits if label == "local"}
        for label, cpus, secs, load in fits:
            print(f"| {label} | {cpus} | {secs:.2f} | {secs / local_fit[cpus]:.2f}x | {load:.1f} |")
    # Costs from the three datasets: t = c + a * files + b * frames (c: a one-file, 300-frame dataset).
    print()
    print("Costs from the three datasets (t = c + a * files + b * frames), per engine and CPUs:")
    costs = {}
    for label, cpus, s_big, s_small, _, s_tiny, *_ in rows:
        A = np.array([[args.files, args.frames], [args.small_files, args.small_frames]], dtype=float)
        a, b = np.linalg.solve(A, np.array([s_big - s_tiny, s_small - s_tiny]))
        costs[f"{label}, {cpus}"] = (s_tiny, a, b)
        print(f"  {label:22} CPUs {cpus}: c = {s_tiny:5.2f} s, a = {a * 1e3:6.2f} ms per file, "
              f"b = {b * 1e6:6.3f} us per frame")
    print()
    print(f"Placing the unchanged files of the video dataset alone ({args.video_gb:g} GB, {args.files} videos): "
          + ", ".join(f"{m} {t:.3f} s" for m, t in place.items())
          + f"; copy / hardlink {place['copy'] / place['hardlink']:.0f}x, copy / symlink "
          f"{place['copy'] / place['symlink']:.0f}x")
    droid_model(costs["ray, running cluster, 1"], args)
    print(json.dumps({"place": place, "rows": rows, "costs": costs, "fits": list(fits), "args": {k: str(v) for k, v in vars(args).items()},
                      "load_average": os.getloadavg()[0]}, default=str))


DROID = {"frames": 27_000_000, "files": 92_000, "video_tb": 1.7}


def droid_model(cost: tuple[float, float, float], args) -> None:
    """A paper model (not a measurement) of ``encode --engine ray`` on DROID read from and written to S3.

    t = start + (files * (a + requests * latency) + frames * b) / (N * C)
    with a, b the measured per-file and per-frame costs of one Ray CPU (the small-file and large
    datasets above), start the measured fixed cost of a command on a running cluster, and the S3
    terms assumed: each file costs ``requests`` sequential requests (footer and body GET, one PUT)
    of ``latency`` each, which no task overlaps today. Videos are left out: on a local filesystem
    hardlink/symlink make them free; on S3 they are server-side copies (issue 11, part 2, not built).
    """
    start, a, b = cost
    print()
    print(f"MODEL (not measured): DROID, {DROID['frames'] / 1e6:g}M frames in {DROID['files'] / 1e3:g}k files, "
          f"read from S3 ({args.s3_requests} requests of {args.s3_latency_ms:g} ms per file, not overlapped); "
          f"a = {a * 1e3:.2f} ms per file, b = {b * 1e6:.2f} us per frame, start {start:.1f} s")
    print("| nodes N | cores C | compute only | with S3 latency |")
    print("|---:|---:|---:|---:|")
    for n, c in ((1, 2), (1, 16), (4, 16), (16, 16), (64, 32)):
        compute = DROID["files"] * a + DROID["frames"] * b
        s3 = DROID["files"] * args.s3_requests * args.s3_latency_ms / 1e3
        print(f"| {n} | {c} | {_span(start + compute / (n * c))} | {_span(start + (compute + s3) / (n * c))} |")


def _span(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min" if seconds >= 120 else f"{seconds:.0f} s"


if __name__ == "__main__":
    main()
