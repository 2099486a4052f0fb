"""``encode --engine ray``: a real Ray runs the per-file work units and writes what ``--engine local`` writes.

A local Ray instance of 2 CPUs lives for the module (started on 127.0.0.1 and
shut down at the end); the console-script cases start and stop their own. The
two-node ``ray.cluster_utils.Cluster`` is tests/test_ray_cluster.py's.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed (pip install 'advtok[ray]')", allow_module_level=True)

import pyarrow.parquet as pq  # noqa: E402

from _lerobot_common import (DATA, REPO, SCHEMES, action_key, encoded, fitted, needs_shared, run_here,  # noqa: E402
                             shared_datasets, tree_hash)
from advtok.errors import AdvtokError, DatasetError, MissingExtraError  # noqa: E402
from advtok.lerobot import DatasetWarning, encode, encode_dataset, engines, filework  # noqa: E402

ADVTOK = Path(sys.executable).parent / "advtok"
CASES = [(p, s) for p in shared_datasets() for s in SCHEMES]
LINGZU = DATA / "lingzu-humanoid-50"


@pytest.fixture(scope="module")
def ray_local():
    """A local Ray of 2 CPUs in this process; ``encode_dataset(engine="ray")`` uses it and leaves it running."""
    ray = engines._import_ray(loopback=True)  # the way advtok imports it: servers on 127.0.0.1
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        yield ray
    finally:
        ray.shutdown()


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as /proc/net/tcp* has them) of sockets listening on ``port``."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:  # 0A: LISTEN
                found.append(addr)
    return found


LOOPBACK = {"0100007F", "0000000000000000FFFF00000100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::ffff:127.0.0.1, ::1


def test_local_ray_listens_on_loopback_only(ray_local):
    gcs = ray_local.get_runtime_context().gcs_address
    assert gcs.startswith("127.0.0.1:"), gcs
    assert {n["NodeManagerAddress"] for n in ray_local.nodes()} == {"127.0.0.1"}
    addrs = _listening(int(gcs.rsplit(":", 1)[1]))
    assert addrs and set(addrs) <= LOOPBACK, addrs


def _encode(root: Path, scheme: str, out: Path, **kw) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        encode_dataset(root, fitted(root, scheme), out, **kw)
    return out


@needs_shared()
@pytest.mark.parametrize("root,scheme", CASES, ids=[f"{p.name}-{s}" for p, s in CASES])
def test_ray_writes_the_bytes_local_writes(root, scheme, ray_local, tmp_path):
    local = encoded(root, scheme)  # --engine local, the default --workers
    out = _encode(root, scheme, tmp_path / "ray", engine="ray")
    assert tree_hash(out) == tree_hash(local)


@needs_shared()
def test_tasks_carry_groups_of_files_and_progress_reaches_the_driver(ray_local, tmp_path):
    """50 small files make a few tasks (each a batch of chunk values), not 50; each finished task moves a bar."""
    calls, seen = [], {}
    real = engines.RayPool._follow  # every task, the tokenize tasks (which keep their arrays in the store) too

    def counting(self, ref, item, kept=None):
        calls.append(len(item))
        return real(self, ref, item, kept)

    def progress(stage, done, total):
        seen.setdefault(stage, []).append((done, total))

    engines.RayPool._follow = counting
    try:
        _encode(LINGZU, "fast", tmp_path / "ray", engine="ray", progress=progress)
    finally:
        engines.RayPool._follow = real
    # two stages (tokenize, write) of the same groups; 2 CPUs give at least 4 of them
    assert sum(calls) == 2 * 50 and 2 * 4 <= len(calls) < 2 * 50, calls
    for stage in ("tokenize", "write"):
        steps = seen[stage]
        assert steps[0] == (0, 50) and steps[-1] == (50, 50) and len(steps) == len(calls) // 2 + 1, steps
        assert [d for d, _ in steps] == sorted(d for d, _ in steps)


def _corrupt_actions(ds: Path, rel: str, key: str) -> Path:
    """Zero the middle of the action column's compressed pages: the footer still reads, the column does not."""
    path = ds / rel
    md = pq.ParquetFile(path).metadata
    col = next(md.row_group(0).column(i) for i in range(md.num_columns)
               if md.row_group(0).column(i).path_in_schema.split(".")[0] == key)
    data = bytearray(path.read_bytes())
    lo = col.data_page_offset + 40
    data[lo : lo + col.total_compressed_size - 60] = bytes(col.total_compressed_size - 60)
    path.write_bytes(bytes(data))
    return path


def _nothing_at(out: Path) -> None:
    assert not out.exists(), f"{out} was written"
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]
    assert not leftovers, leftovers


@needs_shared()
@pytest.mark.parametrize("scheme", ["fast", "bins"])  # the two-stage path and the one-pass path
def test_a_file_that_fails_fails_the_command_with_its_path(scheme, ray_local, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(LINGZU, ds)
    bad = _corrupt_actions(ds, "data/chunk-000/file-020.parquet", action_key(LINGZU))
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        with pytest.raises(DatasetError, match=str(bad)) as err:
            encode_dataset(ds, fitted(LINGZU, scheme), out, engine="ray")
    assert "\n" not in str(err.value)
    _nothing_at(out)


def test_a_task_whose_worker_dies_is_retried(ray_local, tmp_path):
    marks = tmp_path / "tries"
    marks.mkdir()

    def crash_once(item):  # a local function: Ray pickles it by value
        n = len(list(marks.iterdir()))
        (marks / str(n)).touch()
        if n == 0:
            os._exit(1)  # the worker process dies, as on a lost node
        return item * 2

    with engines.ray_pool(None) as pool:  # joins the module's instance
        assert pool.submit(crash_once, 21).result() == 42
    assert len(list(marks.iterdir())) == 2


def test_a_task_that_fails_for_good_names_its_file(ray_local, tmp_path):
    def always_crash(item):
        os._exit(1)

    with engines.ray_pool(None) as pool:
        fut = pool.submit(always_crash, [("/data/file-007.parquet", "scratch", "dst")])
        with pytest.raises(DatasetError, match=r"/data/file-007\.parquet: the Ray task failed after 4 tries"):
            fut.result()


def test_an_advtok_error_is_not_retried_and_keeps_its_message(ray_local, tmp_path):
    marks = tmp_path / "tries"
    marks.mkdir()

    def bad_data(item):
        (marks / str(len(list(marks.iterdir())))).touch()
        raise DatasetError(f"{item}: frames 3..4 could not be tokenized")

    with engines.ray_pool(None) as pool:
        with pytest.raises(DatasetError, match=r"^/x\.parquet: frames 3\.\.4 could not be tokenized$"):
            pool.submit(bad_data, "/x.parquet").result()
    assert len(list(marks.iterdir())) == 1


def test_engine_and_address_errors_are_one_line(tmp_path):
    with pytest.raises(AdvtokError, match="--engine 'spark' is not known"):
        engines.check_engine("spark")
    with pytest.raises(DatasetError, match="--ray-address needs --engine ray"):
        with engines.pool("local", lambda: None, ray_address="127.0.0.1:6379"):
            pass


def _run_cli(*args, timeout=300):
    return subprocess.run([str(ADVTOK), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_ray_address_is_one_line_exit_1(tmp_path):
    tok = fitted(LINGZU, "fast") if LINGZU.is_dir() else None
    if tok is None:
        pytest.skip("../shared/data is absent")
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = _run_cli("encode", LINGZU, "-t", tok, "--out", out, "--engine", "ray", "--ray-address", f"127.0.0.1:{_free_port()}")
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --ray-address 127.0.0.1:") and "no Ray cluster answers" in lines[0], r.stderr
    assert time.monotonic() - t0 < 30
    _nothing_at(out)


def test_without_ray_the_error_names_the_extra(tmp_path):
    """A process where ``import ray`` fails: one line naming advtok[ray], exit 1, from each command."""
    from advtok.lerobot import fit_dataset

    assert issubclass(MissingExtraError, AdvtokError)
    fixture = str(REPO / "fixtures" / "tiny-lerobot")
    fit_dataset(fixture, tmp_path / "tok", horizon=5, vocab_size=128, max_chunks=500)
    out = str(tmp_path / "out")
    commands = [["encode", fixture, "-t", str(tmp_path / "tok"), "--out", out], ["fit-bpe", fixture, "--out", out],
                ["report", fixture, "--schemes", "bins", "--json-out", out]]
    # One process: the library's import of ray, then each command's main in turn; each prints what it gave.
    code = ("import contextlib, io, json, sys; sys.modules['ray'] = None\n"
            "from advtok.lerobot import engines\n"
            "try:\n"
            "    engines._import_ray(True)\n"
            "except Exception as exc:\n"
            "    print(json.dumps([type(exc).__name__, str(exc)]), flush=True)\n"
            "from advtok.cli.app import main\n"
            f"for args in {[args + ['--engine', 'ray'] for args in commands]!r}:\n"
            "    err = io.StringIO()\n"
            "    with contextlib.redirect_stderr(err):\n"
            "        rc = main(args)\n"
            "    print(json.dumps([args[0], rc, err.getvalue()]), flush=True)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert [c[0] for c in results] == ["MissingExtraError", "encode", "fit-bpe", "report"], r.stdout + r.stderr
    assert "pip install 'advtok[ray]'" in results[0][1], results[0]
    for command, rc, err in results[1:]:
        assert rc == 1 and len(err.strip().splitlines()) == 1, (command, err)
        assert "pip install 'advtok[ray]'" in err, (command, err)
    _nothing_at(tmp_path / "out")  # the commands' --out (and report's --json-out)


def _sessions() -> set[str]:
    root = Path("/tmp/ray")
    return {p.name for p in root.glob("session_2*")} if root.is_dir() else set()


def _processes_of(session: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if session.encode() in (proc / "cmdline").read_bytes():
                    pids.append(int(proc.name))
            except OSError:
                pass
    return pids


@needs_shared()
def test_console_script_starts_and_stops_its_own_ray(tmp_path):
    root, scheme = DATA / "so101-record-test", "fast"
    out = tmp_path / "ray"
    before = _sessions()  # pids wrap: an old session may carry this command's pid too
    proc = subprocess.Popen([str(ADVTOK), "encode", str(root), "-t", str(fitted(root, scheme)), "--out", str(out),
                             "--engine", "ray", "--workers", "2", "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert json.loads(stdout)["frames"] > 0
    assert tree_hash(out) == tree_hash(encoded(root, scheme))
    # Ray names a session after the process that started it
    new = [s for s in _sessions() - before if s.endswith(f"_{proc.pid}")]
    assert len(new) == 1, new  # one local instance was started for the command...
    [session] = new
    deadline = time.monotonic() + 10
    while _processes_of(session) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _processes_of(session), "the command's Ray processes outlived it"  # ...and stopped with it


@needs_shared()
def test_killed_command_takes_its_ray_with_it_and_leaves_nothing_finished(tmp_path):
    import signal

    src = DATA / "dobot-cr5-81"
    tok = fitted(src, "textual-fast")  # the slowest scheme: time to kill it in the middle
    out = tmp_path / "enc"
    before = _sessions()  # pids wrap: an old session may carry this command's pid too
    proc = subprocess.Popen([str(ADVTOK), "encode", str(src), "-t", str(tok), "--out", str(out), "--engine", "ray",
                             "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL)
    deadline, partial = time.monotonic() + 120, None
    while time.monotonic() < deadline and proc.poll() is None:
        found = [p for p in tmp_path.iterdir() if p.name.startswith(".enc.advtok-partial-")]
        if found and any((found[0] / "data").rglob("*.parquet")):  # the Ray tasks have started writing
            partial = found[0]
            break
        time.sleep(0.02)
    assert partial is not None and proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    [session] = [s for s in _sessions() - before if s.endswith(f"_{proc.pid}")]
    deadline = time.monotonic() + 30
    while _processes_of(session) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _processes_of(session), "Ray outlived the killed command"
    assert not out.exists() and not (partial / "meta" / "info.json").exists()
    # the next run removes the dead run's hidden folder and finishes
    r = _run_cli("encode", src, "-t", tok, "--out", out)
    assert r.returncode == 0, r.stderr
    assert not partial.exists() and (out / "meta" / "info.json").is_file()


@needs_shared()
def test_fit_groups_files_into_tasks_and_progress_reaches_the_driver(ray_local, tmp_path):
    from advtok.lerobot import fit_dataset

    calls, seen = [], {}
    real = engines.RayPool._follow  # every task, the first pass's (which keeps the actions in the store) too

    def counting(self, ref, item, kept=None):
        calls.append(len(item.units))
        return real(self, ref, item, kept)

    engines.RayPool._follow = counting
    try:
        fit_dataset(LINGZU, tmp_path / "tok", scheme="bins", horizon=5, action_key=action_key(LINGZU), engine="ray",
                    progress=lambda stage, done, total: seen.setdefault(stage, []).append((done, total)))
    finally:
        engines.RayPool._follow = real
    passes = len(calls) // len(seen["read"][1:])  # the first pass, then each statistics pass, over the same groups
    assert sum(calls) == 50 * passes and passes >= 2 and len(calls) < 50 * passes, calls
    assert seen["read"][0] == (0, 50) and seen["read"][-1] == (50, 50)
    assert seen["statistics"][-1] == (50, 50)


@pytest.mark.parametrize("command", ["fit-bpe", "report"])
def test_unreachable_ray_address_fit_and_report(command, tmp_path):
    fixture = REPO / "fixtures" / "tiny-lerobot"
    out = tmp_path / "out"
    args = ["--out", out] if command == "fit-bpe" else ["--schemes", "bins", "--json-out", out]
    t0 = time.monotonic()
    r = _run_cli(command, fixture, *args, "--engine", "ray", "--ray-address", f"127.0.0.1:{_free_port()}")
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --ray-address 127.0.0.1:") and "no Ray cluster answers" in lines[0], r.stderr
    assert time.monotonic() - t0 < 30
    _nothing_at(out)
    code, _, err = run_here(command, fixture, *args, "--ray-address", "127.0.0.1:1")  # without --engine ray
    assert code == 1 and err.strip() == "error: --ray-address needs --engine ray; add it, or drop --ray-address.", err


# -- what a Ray command does to start sooner: the session's background connection, larger encode tasks -----

def _jobs(files: int, rows: int) -> list[filework.FileJob]:
    return [filework.FileJob(src=f"/d/file-{n:03d}.parquet", rel=f"data/file-{n:03d}.parquet", action_key="action",
                             action_dim=6, episodes=((0, rows),), rows=rows, horizon=10, tokenizer_dir="/t",
                             scratch=f"/s/{n:06d}.npy") for n in range(files)]


def test_ray_tasks_carry_several_encode_batches(ray_local):
    """A Ray task costs a round trip to the driver before its worker gets the next: 5M frames make about
    RAY_BATCHES_PER_TASK times fewer tasks than for worker processes, still at least two per CPU."""
    jobs = _jobs(500, 10_000)
    ray_groups = encode._task_groups(jobs, engines.RayPool(ray_local, slots=2))
    process_groups = encode._task_groups(jobs, object(), workers=2)  # a process pool: one batch a group
    assert [j for g in ray_groups for j in g] == jobs  # every file once, in order
    assert 4 <= len(ray_groups) <= len(process_groups) / (encode.RAY_BATCHES_PER_TASK / 2), (len(ray_groups),
                                                                                             len(process_groups))
    few = encode._task_groups(_jobs(6, 300), engines.RayPool(ray_local, slots=2))
    assert len(few) == 4  # small datasets: still two tasks per CPU


def test_a_session_connects_and_warms_its_workers_before_the_pool_is_asked_for(ray_local):
    with engines.session("ray", cpus=2) as s:
        assert s._ready.wait(60), "the session did not connect by itself"
        warming = list(s._pool._warming)  # one no-op per CPU, already submitted
        assert len(warming) == 2
        assert ray_local.get(warming, timeout=60) == [(True, None), (True, None)]
        with s.pool() as pool:
            assert pool is s._pool and pool.submit(abs, -3).result() == 3
    assert ray_local.is_initialized()  # a connection the caller made is left open


def test_a_pool_that_fails_cancels_the_warm_up_and_the_error_reaches_the_caller(ray_local):
    with pytest.raises(ZeroDivisionError):
        with engines.session("ray", cpus=2) as s, s.pool() as pool:
            pool.submit(abs, -1).result()
            1 / 0
    assert s._pool._warming == [] and s._pool._refs == {}
