"""Benchmark: ``advtok encode`` against lerobot's ``add_features`` with a per-frame callable.

In one run it measures

1. frames/s of ``advtok encode`` on the largest shared dataset (lingzu-humanoid-50,
   20,814 frames of 34-dim actions) and of lerobot 0.4.4's own way to add the same
   token columns: ``lerobot.datasets.dataset_tools.add_features`` with a callable that
   tokenizes one frame's chunk at a time (its documented per-frame interface). Both
   produce the same ``action.tokens`` / ``action.token_len`` / ``action.pad_steps``
   values (checked). The baseline's note splits its time per frame into the
   per-frame ``tok.encode`` call and lerobot itself (loading, calling the
   callables, writing);
2. frames/s and peak RSS (the encode process plus its workers) of ``advtok encode``
   on generated v3.0 datasets of 0.5M and 5M frames.

Run:  python benchmarks/bench_lerobot.py            (about 10 minutes on 2 cores)
      python benchmarks/bench_lerobot.py --quick    (one repeat, 0.1M and 1M frames)
      python benchmarks/bench_lerobot.py --cases lingzu-humanoid-50 --skip-generated   (part 1 on lingzu only)
      python benchmarks/bench_lerobot.py --cases dobot-cr5-81 so101-record-test --skip-generated --skip-baseline \
          --against ../old/venv/bin/python     (this checkout against another, side by side in one run)

Needs lerobot for the baseline (``bash tests/install-heavy.sh``); without it the
baseline rows are skipped. Targets: >= 50x lerobot's path, time linear in frames,
peak RSS < 1.5 GB at 5M frames.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
LARGEST = "lingzu-humanoid-50"
HORIZON = 10
FRAMES_PER_FILE = 250_000  # about 25 MB per data file, like lerobot's 100 MB files of wider rows
EPISODE = 400

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


def _rss_tree(pid: int) -> int:
    """Resident bytes of a process and all its children (Linux /proc)."""
    total, stack, seen = 0, [pid], set()
    while stack:
        p = stack.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            with open(f"/proc/{p}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
            with open(f"/proc/{p}/task/{p}/children") as fh:
                stack.extend(int(c) for c in fh.read().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total


def run_encode_cli(dataset: Path, tok: Path, out: Path, workers: int, extra: tuple = (),
                   python: Path | None = None) -> tuple[float, int, float]:
    """Encode seconds (as the command reports them), peak RSS and wall seconds of one ``advtok encode``.

    The encode seconds leave out the interpreter start and imports (about 2 s), as the
    lerobot baseline's timer does; the wall seconds include them. ``python`` runs the
    advtok installed for that interpreter instead of this checkout's.
    """
    if out.exists():
        shutil.rmtree(out)
    cmd = [str(python or sys.executable), "-m", "advtok.cli.app", "encode", str(dataset), "--tokenizer", str(tok),
           "--out", str(out), "--workers", str(workers), "--json", *extra]
    t0 = time.perf_counter()
    # From this checkout's root its advtok is imported; from elsewhere, the interpreter's installed one.
    proc = subprocess.Popen(cmd, cwd=REPO if python is None else out.parent, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _rss_tree(proc.pid))
        time.sleep(0.05)
    seconds = time.perf_counter() - t0
    stdout, stderr = proc.communicate()
    if proc.returncode or not stdout.strip():
        raise SystemExit(f"advtok encode failed ({proc.returncode}): {stderr.decode()[-2000:]}")
    return json.loads(stdout)["seconds"], peak, seconds


# --------------------------------------------------------------------------- generated datasets


def generate(root: Path, frames: int, seed: int = 0, frames_per_file: int = FRAMES_PER_FILE,
             episode: int = EPISODE) -> Path:
    """A LeRobot v3.0 dataset of ``frames`` frames: 6-dim smooth actions, ``episode``-frame episodes."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if (root / "meta" / "info.json").is_file():
        return root
    rng = np.random.default_rng(seed)
    D, fps = 6, 30
    n_eps = -(-frames // episode)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    features = {
        "action": {"dtype": "float32", "shape": [D], "names": None},
        "observation.state": {"dtype": "float32", "shape": [D], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    eps_per_file = frames_per_file // episode
    ep_rows = {"episode_index": [], "data/chunk_index": [], "data/file_index": [], "dataset_from_index": [],
               "dataset_to_index": [], "length": []}
    for file_index, e0 in enumerate(range(0, n_eps, eps_per_file)):
        e1 = min(n_eps, e0 + eps_per_file)
        g0, g1 = e0 * episode, min(frames, e1 * episode)
        n = g1 - g0
        idx = np.arange(g0, g1)
        ep = idx // episode
        fi = idx % episode
        t = fi / fps
        amp = rng.uniform(5, 40, size=(e1 - e0, D))[ep - e0]
        freq = rng.uniform(0.05, 0.6, size=(e1 - e0, D))[ep - e0]
        phase = rng.uniform(0, 6.28, size=(e1 - e0, D))[ep - e0]
        a = (amp * np.sin(2 * np.pi * freq * t[:, None] + phase)).astype(np.float32)
        table = pa.table({
            "action": pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), D),
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array((a + 0.1).reshape(-1)), D),
            "timestamp": pa.array(t.astype(np.float32)),
            "frame_index": pa.array(fi.astype(np.int64)),
            "episode_index": pa.array(ep.astype(np.int64)),
            "index": pa.array(idx.astype(np.int64)),
            "task_index": pa.array(np.zeros(n, dtype=np.int64)),
        })
        path = root / f"data/chunk-000/file-{file_index:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, row_group_size=65536)
        for e in range(e0, e1):
            ep_rows["episode_index"].append(e)
            ep_rows["data/chunk_index"].append(0)
            ep_rows["data/file_index"].append(file_index)
            ep_rows["dataset_from_index"].append(e * episode)
            ep_rows["dataset_to_index"].append(min(frames, (e + 1) * episode))
            ep_rows["length"].append(min(frames, (e + 1) * episode) - e * episode)
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")
    info = {"codebase_version": "v3.0", "robot_type": "synthetic", "total_episodes": n_eps, "total_frames": frames,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "fps": fps, "splits": {"train": f"0:{n_eps}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


# --------------------------------------------------------------------------- lerobot's path


def strip_videos(src: Path, dst_root: Path, repo_id: str) -> Path:
    """A copy lerobot can open offline: the shared copy has no video files, so drop video features."""
    dst = dst_root / repo_id
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    info = json.loads((dst / "meta/info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items() if v.get("dtype") != "video"}
    (dst / "meta/info.json").write_text(json.dumps(info, indent=4))
    return dst


def lerobot_add_features(dataset_dir: Path, repo_id: str, tok_dir: Path, key: str, length: int, out: Path) -> tuple[float, float]:
    """lerobot's own path: LeRobotDataset + add_features with per-frame callables.

    Returns the seconds of the whole path and the part of them spent inside the
    per-frame ``tok.encode`` calls (the rest is lerobot itself: loading, calling
    the callables, writing).
    """
    import advtok
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    tok = advtok.load(tok_dir)
    ds = LeRobotDataset(repo_id, root=dataset_dir)
    actions = np.asarray(ds.hf_dataset.with_format("numpy")[key], dtype=np.float64)
    eps = ds.meta.episodes
    bounds = {int(e): (int(s), int(t)) for e, s, t in
              zip(eps["episode_index"], eps["dataset_from_index"], eps["dataset_to_index"])}
    memo: dict = {}
    in_encode = [0.0]

    def tokens_of(row, ep_idx, frame_in_ep):
        start, stop = bounds[int(ep_idx)]
        i = start + int(frame_in_ep)
        rows = np.minimum(i + np.arange(HORIZON), stop - 1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = time.perf_counter()
            ids = tok.encode(actions[rows])[0]
            in_encode[0] += time.perf_counter() - t
        padded = np.full(length, tok.pad_id, dtype=np.int32)
        padded[: len(ids)] = ids
        memo[i] = (len(ids), max(0, i + HORIZON - stop))
        return padded

    def len_of(row, ep_idx, frame_in_ep):
        return np.int32(memo[bounds[int(ep_idx)][0] + int(frame_in_ep)][0])

    def pad_of(row, ep_idx, frame_in_ep):
        return np.int32(memo[bounds[int(ep_idx)][0] + int(frame_in_ep)][1])

    # Shapes as tuples: lerobot compares shape == (1,) to tell scalars from sequences.
    add_features(ds, {
        "action.tokens": (tokens_of, {"dtype": "int32", "shape": (length,), "names": None}),
        "action.token_len": (len_of, {"dtype": "int32", "shape": (1,), "names": None}),
        "action.pad_steps": (pad_of, {"dtype": "int32", "shape": (1,), "names": None}),
    }, output_dir=out, repo_id=repo_id + "_tokens")
    return time.perf_counter() - t0, in_encode[0]


def same_columns(a: Path, b: Path) -> bool:
    import pyarrow.parquet as pq

    cols = ["action.tokens", "action.token_len", "action.pad_steps"]

    def read(root):
        tabs = [pq.read_table(p, columns=cols) for p in sorted((root / "data").rglob("*.parquet"))]
        return [np.concatenate([np.asarray(t.column(c).to_pylist()).reshape(t.num_rows, -1) for t in tabs]) for c in cols]

    return all(np.array_equal(x, y) for x, y in zip(read(a), read(b)))


# --------------------------------------------------------------------------- main


def _row(what, frames, runs, note=""):
    sec = statistics.median(r[0] for r in runs)
    wall = statistics.median(r[2] for r in runs)
    return {"what": what, "frames": frames, "sec": sec, "wall": wall, "fps": frames / sec,
            "rss": max(r[1] for r in runs), "note": f"{len(runs)} runs{note}", "ratio": None}


def _baseline(stripped, repo_id, tok, key, enc, out, repeats, frames, what):
    runs = []
    for _ in range(repeats):
        runs.append(lerobot_add_features(stripped, repo_id, tok, key, json.loads((enc / "meta/advtok.json").read_text())["token_length"], out))
    same = same_columns(enc, out)
    shutil.rmtree(out, ignore_errors=True)
    sec, in_encode = statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)
    split = (f"per frame {sec / frames * 1e6:.0f} us: {in_encode / frames * 1e6:.0f} us in tok.encode, "
             f"{(sec - in_encode) / frames * 1e6:.0f} us lerobot itself")
    return {"what": what, "frames": frames, "sec": sec, "wall": float("nan"), "fps": frames / sec, "rss": 0,
            "note": f"{len(runs)} runs; " + ("same token columns" if same else "COLUMNS DIFFER") + "; " + split,
            "ratio": None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, 0.1M and 1M generated frames")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--gen-workers", type=int, default=1,
                        help="workers for the generated datasets (the BPE stage already uses both cores)")
    parser.add_argument("--schemes", nargs="+", default=["fast", "bins"])
    parser.add_argument("--baseline-repeats", type=int, default=1, help="lerobot's path is slow: 1 run by default")
    parser.add_argument("--scratch", type=Path, default=None, help="working folder (default: a temp folder)")
    parser.add_argument("--cases", nargs="+", default=[LARGEST, "six-dim-50k"],
                        help="datasets of part 1: six-dim-50k (generated) or names under ../shared/data")
    parser.add_argument("--against", type=Path, default=None,
                        help="also run part 1's encodes with this Python's installed advtok (another checkout, "
                             "before a change, say), interleaved with this checkout's")
    parser.add_argument("--skip-generated", action="store_true", help="leave out part 2 (0.5M / 5M generated frames)")
    parser.add_argument("--skip-baseline", action="store_true", help="leave out lerobot's path (advtok rows only)")
    args = parser.parse_args()
    repeats = 1 if args.quick else args.repeats
    sizes = [100_000, 1_000_000] if args.quick else [500_000, 5_000_000]
    work = args.scratch or Path(tempfile.mkdtemp(prefix="advtok-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(REPO))
    from advtok.lerobot import fit_dataset

    try:
        import lerobot  # noqa: F401
        lerobot_error = None
    except Exception as exc:
        lerobot_error = f"lerobot not importable ({type(exc).__name__}): baseline skipped"
    rows = []

    def fit(ds, tok, **kw):
        if not tok.exists():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                fit_dataset(ds, tok, horizon=HORIZON, **kw)

    # 1. the largest shared dataset and a 6-dim 50k-frame dataset: advtok encode vs lerobot add_features
    cases = []
    for name in [c for c in args.cases if c != "six-dim-50k"]:
        src = SHARED / name
        if not src.is_dir():
            print(f"{src} is absent: skipping its rows", file=sys.stderr)
            continue
        prov = src / "PROVENANCE.json"
        key = json.loads(prov.read_text()).get("action_key", "action") if prov.is_file() else "action"
        cases.append((name, strip_videos(src, work / "lerobot-root", f"advtok/{name}"), key))
    sys.path.insert(0, str(REPO / "fixtures"))
    import make_fixture

    six = work / "lerobot-root" / "advtok" / "six-dim-50k"
    if "six-dim-50k" in args.cases:
        if not six.exists():
            make_fixture.make(six, episodes=125, frames=400)
        cases.append(("six-dim-50k", six, "action"))
    for name, ds, key in cases:
        frames = json.loads((ds / "meta/info.json").read_text())["total_frames"]
        for scheme in args.schemes:
            tok = work / f"tok-{name}-{scheme}"
            fit(ds, tok, scheme=scheme, action_key=key)
            enc = work / f"enc-{name}-{scheme}"
            group = {w: [] for w in sorted({1, args.workers})}
            other = {w: [] for w in group}
            for _ in range(repeats):  # interleaved, so load from elsewhere on the machine hits both alike
                for w in group:
                    group[w].append(run_encode_cli(ds, tok, enc, w))
                    if args.against:
                        other[w].append(run_encode_cli(ds, tok, enc, w, python=args.against))
            mine = [_row(f"advtok encode {scheme}, {name}, workers={w}", frames, r) for w, r in group.items()]
            if args.against:
                for m, (w, r) in zip(mine, other.items()):
                    theirs = _row(f"--against: advtok encode {scheme}, {name}, workers={w}", frames, r)
                    m["note"] += f"; {m['sec'] / theirs['sec']:.2f}x the encode time of --against"
                    rows.append(theirs)
            if lerobot_error or args.skip_baseline:
                rows.extend(mine)
                continue
            base = _baseline(ds, f"advtok/{ds.name}", tok, key, enc, work / f"lerobot-out-{name}-{scheme}",
                             args.baseline_repeats, frames, f"lerobot add_features {scheme} (per-frame callable), {name}")
            for m in mine:
                m["ratio"] = m["fps"] / base["fps"]
            rows.extend(mine + [base])

    # 2. generated datasets, sizes interleaved
    gen = []
    if not args.skip_generated:
        gen_tok = work / "tok-generated"
        data = {n: generate(work / f"gen-{n}", n) for n in sizes}
        fit(data[sizes[0]], gen_tok, max_chunks=50_000)
        gen_runs = {n: [] for n in sizes}
        for _ in range(repeats):
            for n in sizes:
                gen_runs[n].append(run_encode_cli(data[n], gen_tok, work / f"enc-gen-{n}", args.gen_workers))
                shutil.rmtree(work / f"enc-gen-{n}", ignore_errors=True)
        gen = [_row(f"advtok encode fast, generated, workers={args.gen_workers}", n, gen_runs[n]) for n in sizes]
        rows.extend(gen)

    print()
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (2 cores); H={HORIZON}; "
          "encode s = time inside the command (no interpreter start), as for the lerobot baseline")
    print("| what | frames | median encode s | median wall s | frames/s | vs lerobot | peak RSS MB | note |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    for r in rows:
        ratio = f"{r['ratio']:.1f}x" if r["ratio"] else ""
        rss = f"{r['rss'] / 2**20:,.0f}" if r["rss"] else ""
        wall = f"{r['wall']:.2f}" if r["wall"] == r["wall"] else ""
        print(f"| {r['what']} | {r['frames']:,} | {r['sec']:.2f} | {wall} | {r['fps']:,.0f} | {ratio} | {rss} | {r['note']} |")
    if lerobot_error:
        print(lerobot_error)
    if len(gen) == 2:
        print(f"\nlinearity: encode seconds per frame at {gen[1]['frames']:,} / at {gen[0]['frames']:,} = "
              f"{(gen[1]['sec'] / gen[1]['frames']) / (gen[0]['sec'] / gen[0]['frames']):.2f} (1.00 = linear)")
    if args.scratch is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
