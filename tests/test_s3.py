"""Object stores: a real S3 endpoint (moto's server, started here on 127.0.0.1) behind s3:// URIs.

Every command runs through the installed console script in a subprocess, whose environment alone
carries the endpoint and the credentials (AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...), as a user's
shell would. The test process talks to the server through its own pyarrow client to upload the
shared datasets and to download what the commands wrote.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

pafs = pytest.importorskip("pyarrow.fs")
# Only the server's process imports moto (about 0.8 s of CPU): a worker that collects this file need not.
if importlib.util.find_spec("moto") is None or importlib.util.find_spec("flask") is None:
    pytest.skip("moto's server is in the test extra: pip install 'moto[server]'", allow_module_level=True)

from _lerobot_common import DATA, action_key, needs_shared, run_here, tree_hash  # noqa: E402

ADVTOK = Path(sys.executable).parent / "advtok"
DATASET = DATA / "so101-record-test"  # v3.0, so lerobot 0.4.4 loads the output as it is
KEY, SECRET = "testing", "testing"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MotoServer:
    """moto's S3 server in a subprocess on 127.0.0.1; ``auth`` makes it check credentials from the first request."""

    def __init__(self, auth: bool = False):
        self.port = _free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "MOTO_PORT": str(self.port)}
        if auth:  # moto checks IAM credentials once this many requests went unchecked
            env["INITIAL_NO_AUTH_ACTION_COUNT"] = "0"
        self.proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.port)],
                                     env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"{self.endpoint}/moto-api/", timeout=1).close()
                break
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    raise RuntimeError("moto's server did not start")
                time.sleep(0.1)
        self.fs = pafs.S3FileSystem(access_key=KEY, secret_key=SECRET, region="us-east-1",
                                    endpoint_override=self.endpoint, allow_bucket_creation=True,
                                    allow_delayed_open=True)

    def env(self, **extra) -> dict:
        """The environment of a command that uses this server (nothing from the caller's AWS setup)."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
        env.update(AWS_ENDPOINT_URL=self.endpoint, AWS_ACCESS_KEY_ID=KEY, AWS_SECRET_ACCESS_KEY=SECRET,
                   AWS_DEFAULT_REGION="us-east-1", AWS_EC2_METADATA_DISABLED="true")
        env.update(extra)
        return env

    def bucket(self, name: str) -> str:
        self.fs.create_dir(name)
        return name

    def upload(self, local: Path, prefix: str) -> None:
        for p in sorted(local.rglob("*")):
            if p.is_file():
                with self.fs.open_output_stream(f"{prefix}/{p.relative_to(local).as_posix()}") as fh:
                    fh.write(p.read_bytes())

    def download(self, prefix: str, local: Path) -> Path:
        for info in self.fs.get_file_info(pafs.FileSelector(prefix, recursive=True)):
            if info.type == pafs.FileType.File:
                dst = local / info.path[len(prefix) + 1:]
                dst.parent.mkdir(parents=True, exist_ok=True)
                with self.fs.open_input_stream(info.path) as fh:
                    dst.write_bytes(fh.read())
        return local

    def keys(self, prefix: str) -> list[str]:
        return sorted(i.path[len(prefix) + 1:] for i in self.fs.get_file_info(
            pafs.FileSelector(prefix, recursive=True, allow_not_found=True)) if i.type == pafs.FileType.File)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="module")
def s3():
    server = MotoServer()
    try:
        yield server
    finally:
        server.stop()


_IN_STORE: dict = {}  # (server port, dataset) -> (bucket, seconds its encode took), for the module's server


def encoded_in_store(s3, name: str) -> tuple[str, float]:
    """A bucket holding ``ds`` (the shared dataset ``name``), ``tok`` (its fast tokenizer) and ``out``, encoded
    store to store through the console script, once per server; with the seconds that encode took."""
    from _lerobot_common import fitted

    key = (s3.port, name)
    if key not in _IN_STORE:
        bucket = s3.bucket(f"enc-{name}")
        s3.upload(DATA / name, f"{bucket}/ds")
        s3.upload(fitted(DATA / name, "fast"), f"{bucket}/tok")
        t0 = time.monotonic()
        run("encode", f"s3://{bucket}/ds", "--tokenizer", f"s3://{bucket}/tok", "--out", f"s3://{bucket}/out",
            "--workers", "2", env=s3.env())
        _IN_STORE[key] = bucket, time.monotonic() - t0
    return _IN_STORE[key]


def run(*args, env, timeout=300, check=True, here=False):
    """The console script with environment ``env``; with ``here``, its ``main`` in this process, with env's AWS
    variables in place of this process's own for the call (for further variants of a case the script ran)."""
    if here:
        saved = {k: v for k, v in os.environ.items() if k.startswith("AWS_")}
        for k in saved:
            del os.environ[k]
        os.environ.update({k: v for k, v in env.items() if k.startswith("AWS_")})
        try:
            proc = subprocess.CompletedProcess(args, *run_here(*args))
        finally:
            for k in [k for k in os.environ if k.startswith("AWS_")]:
                del os.environ[k]
            os.environ.update(saved)
    else:
        proc = subprocess.run([str(ADVTOK), *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def one_line_error(proc, *needles) -> str:
    """Exit 1, one red line, no traceback, and the line says what it must."""
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _same_output(got: Path, want: Path, source: str, tokenizer: str) -> None:
    """Every file byte for byte, except the two paths meta/advtok.json records (where the source and tokenizer were)."""
    got_hash, want_hash = tree_hash(got), tree_hash(want)
    assert sorted(got_hash) == sorted(want_hash)
    differ = sorted(k for k in want_hash if got_hash[k] != want_hash[k])
    assert differ == ["meta/advtok.json"], differ
    got_meta = json.loads((got / "meta" / "advtok.json").read_text())
    want_meta = json.loads((want / "meta" / "advtok.json").read_text())
    assert (got_meta["source"]["path"], got_meta["source"]["tokenizer"]) == (source, tokenizer)
    for meta in (got_meta, want_meta):
        meta["source"]["path"] = meta["source"]["tokenizer"] = None
    assert got_meta == want_meta


# -- paths and URIs (no server needed) --------------------------------------------------------------

def test_local_paths_stay_paths_and_uris_name_their_filesystem():
    from advtok import fs
    from advtok.errors import StoreError

    assert fs.resolve("~/x") == Path("~/x") and fs.resolve(Path("/a/b")) == Path("/a/b")
    assert fs.resolve("file:///tmp/a") == Path("/tmp/a")
    assert fs.resolve("local:///tmp/a") == Path("/tmp/a")
    mem = fs.resolve("memory://advtok-test/ds")
    assert not fs.is_local(mem) and str(mem / "meta/info.json") == "memory:///advtok-test/ds/meta/info.json"
    (mem / "meta" / "info.json").write_text("{}")
    assert (mem / "meta").is_dir() and [str(p) for p in fs.walk(mem)] == ["memory:///advtok-test/ds/meta/info.json"]
    assert fs.resolve(str(mem)) == mem and mem.bucket == fs.resolve("memory:///advtok-test")
    names = ["a-b/x", "a/x", "a/b/c", "a.b"]  # listings sort as pathlib sorts, so a store's order is the local one
    assert [str(p.relative_to(mem)) for p in sorted(mem / n for n in names)] == \
        [str(p.relative_to("/r")) for p in sorted(Path("/r") / n for n in names)]
    with pytest.raises(StoreError, match="not a filesystem advtok or fsspec knows"):
        fs.resolve("nosuchscheme://b/x")


# -- the commands against the server ----------------------------------------------------------------

@needs_shared()
@pytest.mark.parametrize("name", ["so101-record-test", "dobot-cr5-81"])  # v3.0 (one data file), v2.1 (81 files)
def test_encode_s3_to_s3_gives_the_local_encode_byte_for_byte(s3, tmp_path, name):
    from _lerobot_common import encoded

    bucket, _ = encoded_in_store(s3, name)
    assert ".advtok-partial" not in s3.keys(f"{bucket}/out")
    got = s3.download(f"{bucket}/out", tmp_path / "out")
    _same_output(got, encoded(DATA / name, "fast"), f"s3://{bucket}/ds", f"s3://{bucket}/tok")
    assert tree_hash(s3.download(f"{bucket}/ds", tmp_path / "ds")) == tree_hash(DATA / name)  # the source as it was
    # report reads the encoded copy from the store and checks every frame's stored tokens (its main here, with
    # the server's variables in place of this process's own: the fit test runs report through the console script).
    check = json.loads(run("report", f"s3://{bucket}/out", "--json", env=s3.env(), here=True).stdout)["check"]
    frames = json.loads((got / "meta" / "advtok.json").read_text())["source"]["total_frames"]
    assert check["ok"] and check["frames_checked"] == frames and check["tokenizer"].startswith(f"s3://{bucket}/out/")


@needs_shared()
def test_lerobot_loads_the_output_encoded_in_s3(s3, tmp_path):
    loader = pytest.importorskip("test_lerobot_loader")  # skips where lerobot cannot be imported
    bucket, _ = encoded_in_store(s3, DATASET.name)  # the output the byte-for-byte test checked
    got = s3.download(f"{bucket}/out", tmp_path / "out")
    root, repo_id, dst = loader._loadable_copy(got, "s3-so101")
    fps = json.loads((DATASET / "meta" / "info.json").read_text())["fps"]
    ds = loader._check_loader(root, repo_id, dst, action_key(DATASET), fps)
    assert len(ds) == json.loads((dst / "meta" / "advtok.json").read_text())["source"]["total_frames"]


@needs_shared()
def test_fit_bpe_from_s3_to_s3_equals_the_local_fit_and_encode_takes_it(s3, tmp_path):
    bucket = s3.bucket("fit")
    s3.upload(DATASET, f"{bucket}/ds")
    args = ["--horizon", "5", "--vocab-size", "256", "--max-chunks", "3000"]
    # The local side of each comparison runs the command's main here; the store side, the console script.
    run("fit-bpe", DATASET, "--out", tmp_path / "local-tok", *args, env=s3.env(), here=True)
    run("fit-bpe", f"s3://{bucket}/ds", "--out", f"s3://{bucket}/tok", *args, env=s3.env())
    assert s3.keys(f"{bucket}/tok") == ["advtok_dataset_fit.json", "bpe.json", "manifest.json"]
    got = s3.download(f"{bucket}/tok", tmp_path / "s3-tok")
    for name in ("manifest.json", "bpe.json"):
        assert (got / name).read_bytes() == (tmp_path / "local-tok" / name).read_bytes(), name
    fit_info = json.loads((got / "advtok_dataset_fit.json").read_text())
    assert fit_info.pop("dataset") == f"s3://{bucket}/ds"
    local_info = json.loads((tmp_path / "local-tok" / "advtok_dataset_fit.json").read_text())
    local_info.pop("dataset")
    assert fit_info == local_info
    # --tokenizer s3:// round trip: the tokenizer read back from the store encodes as the local one does.
    run("encode", DATASET, "--tokenizer", f"s3://{bucket}/tok", "--out", tmp_path / "enc-s3-tok", env=s3.env())
    run("encode", DATASET, "--tokenizer", tmp_path / "local-tok", "--out", tmp_path / "enc-local-tok", env=s3.env(),
        here=True)
    a, b = tree_hash(tmp_path / "enc-s3-tok"), tree_hash(tmp_path / "enc-local-tok")
    assert {k for k in a if a[k] != b.get(k)} == {"meta/advtok.json", "meta/advtok_tokenizer/advtok_dataset_fit.json"}
    # report scores the tokenizer in the store on the dataset in the store as it does locally.
    scored = [json.loads(run("report", ds, "--tokenizer", tok, "--json", env=s3.env(), here=here).stdout)["schemes"][0]
              for ds, tok, here in ((f"s3://{bucket}/ds", f"s3://{bucket}/tok", False),
                                    (DATASET, tmp_path / "local-tok", True))]
    assert [s["tokens"] for s in scored[:1]] == [s["tokens"] for s in scored[1:]] and scored[0]["tokens"]


@needs_shared()
def test_a_killed_encode_leaves_nothing_finished_looking_and_a_rerun_succeeds(s3, tmp_path):
    from _lerobot_common import encoded

    name = "dobot-cr5-81"  # 81 data files and 86 in all: a kill lands among the writes
    # The byte-for-byte test's output (and how long its encode took); each kill round starts without it.
    bucket, took = encoded_in_store(s3, name)
    cmd = [str(ADVTOK), "encode", f"s3://{bucket}/ds", "--tokenizer", f"s3://{bucket}/tok", "--out",
           f"s3://{bucket}/out", "--workers", "2"]

    def kill_at(seconds: float) -> tuple[int, list[str]]:
        for key in s3.keys(f"{bucket}/out"):  # each round starts with nothing at --out
            s3.fs.delete_file(f"{bucket}/out/{key}")
        proc = subprocess.Popen(cmd, env=s3.env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(seconds)
        proc.send_signal(signal.SIGKILL)
        return proc.wait(), s3.keys(f"{bucket}/out")

    whole = s3.keys(f"{bucket}/out")
    assert "meta/info.json" in whole and ".advtok-partial" not in whole

    def looks_right(code: int, keys: list[str]) -> bool:
        """meta/info.json is written last: where it is, everything is (a kill may still beat the marker's delete)."""
        if "meta/info.json" in keys:
            return sorted(set(keys) - {".advtok-partial"}) == whole and (code == -signal.SIGKILL or keys == whole)
        return code == -signal.SIGKILL

    code, keys = kill_at(random.Random(11).uniform(0.6, 1.0) * took)  # late: near (or past) the commit
    assert looks_right(code, keys), (code, keys)
    # Then a kill that leaves the rerun a dead run's partial output: halve the window between a moment that
    # was too early (nothing written yet) and one too late (finished), whatever the machine's load.
    early, late = 0.0, 1.5
    for _ in range(8):
        moment = (early + late) / 2
        code, keys = kill_at(moment * took)
        assert looks_right(code, keys), (code, keys)
        if "meta/info.json" in keys:
            late = moment
        elif len(keys) <= 1:
            early = moment
        else:
            break
    assert ".advtok-partial" in keys and "meta/info.json" not in keys, (code, keys)
    run(*cmd[1:], env=s3.env())  # the rerun takes over the dead run's leftovers, without --overwrite
    assert ".advtok-partial" not in s3.keys(f"{bucket}/out")
    assert not _scratch_left(s3, f"{bucket}/out")  # the dead run's token files went with the rest
    got = s3.download(f"{bucket}/out", tmp_path / "out")
    _same_output(got, encoded(DATA / name, "fast"), f"s3://{bucket}/ds", f"s3://{bucket}/tok")


def _scratch_left(s3, prefix: str) -> list[str]:
    """Every object and folder marker under ``prefix`` that belongs to encode's token files (none in a finished output)."""
    return [i.path for i in s3.fs.get_file_info(pafs.FileSelector(prefix, recursive=True, allow_not_found=True))
            if ".advtok-scratch" in i.path]


def test_a_takeover_deletes_a_dead_runs_token_files_with_the_rest(s3, monkeypatch):
    """A killed encode leaves its token files under the unfinished output; the next run deletes them, folder and all."""
    from advtok import fs
    from advtok.atomic import PARTIAL_OBJECT, new_directory

    for key in [k for k in os.environ if k.startswith("AWS_")]:
        monkeypatch.delenv(key)
    for key, value in s3.env().items():
        if key.startswith("AWS_"):
            monkeypatch.setenv(key, value)
    bucket = s3.bucket("takeover")
    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()  # a writer on this host that is gone
    for key, data in ((PARTIAL_OBJECT, json.dumps({**fs.writer_id(), "pid": dead.pid})),
                      (".advtok-scratch/000000.npy", "tokens"), ("data/chunk-000/file-000.parquet", "rows")):
        with s3.fs.open_output_stream(f"{bucket}/out/{key}") as fh:
            fh.write(data.encode())
    with new_directory(f"s3://{bucket}/out", kind="dataset") as out:
        assert s3.keys(f"{bucket}/out") == [PARTIAL_OBJECT] and not _scratch_left(s3, f"{bucket}/out")
        (out / "meta" / "info.json").write_text("{}")
    assert s3.keys(f"{bucket}/out") == ["meta/info.json"]


# -- what the user can get wrong: one line, exit 1 -------------------------------------------------

@needs_shared()
def test_bad_requests_are_one_line_errors(s3, tmp_path):
    from _lerobot_common import fitted

    bucket = s3.bucket("errors")
    s3.upload(DATASET, f"{bucket}/ds")
    s3.upload(fitted(DATASET, "fast"), f"{bucket}/tok")
    tok, env = f"s3://{bucket}/tok", s3.env()
    # One kind of mistake per start of the console script; the further cases of a kind run its main here.
    encode = lambda src, out, *more, here=True: run("encode", src, "--tokenizer", tok, "--out", out, *more,  # noqa: E731
                                                    env=env, check=False, here=here)
    one_line_error(encode("s3://no-such-bucket/ds", tmp_path / "o", here=False), "no-such-bucket", "does not exist")
    one_line_error(encode(f"s3://{bucket}/ds", "s3://no-such-bucket/out"), "no-such-bucket", "does not exist")
    one_line_error(encode(f"s3://{bucket}/nothing-here", tmp_path / "o"), "nothing-here", "no such folder")
    # Never into the source: the same bucket and a prefix inside it, or the source itself.
    one_line_error(encode(f"s3://{bucket}/ds", f"s3://{bucket}/ds/out", here=False), "lies inside the input",
                   f"s3://{bucket}/ds")
    one_line_error(run("fit-bpe", f"s3://{bucket}/ds", "--out", f"s3://{bucket}/ds", "--horizon", "5", env=env,
                       check=False, here=True), "is the input")
    one_line_error(encode(f"s3://{bucket}/ds", f"s3://{bucket}/out", "--unchanged", "hardlink", here=False),
                   "has no links", "--unchanged copy")
    # --overwrite replaces only advtok's own output.
    s3.fs.open_output_stream(f"{bucket}/theirs/notes.txt").close()
    one_line_error(encode(f"s3://{bucket}/ds", f"s3://{bucket}/theirs", here=False), "already exists", "--overwrite")
    one_line_error(encode(f"s3://{bucket}/ds", f"s3://{bucket}/theirs", "--overwrite"),
                   "is not a dataset written by advtok encode")
    assert s3.keys(f"{bucket}/theirs") == ["notes.txt"]
    run("encode", f"s3://{bucket}/ds", "--tokenizer", tok, "--out", f"s3://{bucket}/mine", env=env, here=True)
    one_line_error(encode(f"s3://{bucket}/ds", f"s3://{bucket}/mine"), "already exists", "--overwrite")
    run("encode", f"s3://{bucket}/ds", "--tokenizer", tok, "--out", f"s3://{bucket}/mine", "--overwrite", env=env,
        here=True)
    assert "meta/info.json" in s3.keys(f"{bucket}/mine") and ".advtok-partial" not in s3.keys(f"{bucket}/mine")
    # report files may go to the store; an export (a folder for transformers) is refused there, and reads from it.
    run("report", f"s3://{bucket}/ds", "--tokenizer", tok, "--json-out", f"s3://{bucket}/reports/r.json", env=env)
    assert json.loads(s3.fs.open_input_stream(f"{bucket}/reports/r.json").read())["schemes"]
    import numpy as np

    import advtok

    chunks = np.clip(np.cumsum(np.random.default_rng(0).normal(size=(300, 8, 3)), axis=1) / 10, -1, 1)
    s3.upload(advtok.fit(chunks, scheme="fast", compat="pi-fast", vocab_size=300).save(tmp_path / "compat"),
              f"{bucket}/compat")
    one_line_error(run("export", "--format", "pi-fast", f"s3://{bucket}/compat", f"s3://{bucket}/exp", env=env,
                       check=False), f"s3://{bucket}/exp", "object store")
    run("export", "--format", "pi-fast", f"s3://{bucket}/compat", tmp_path / "exp", env=env, here=True)
    assert (tmp_path / "exp" / "tokenizer.json").is_file() and not s3.keys(f"{bucket}/exp")
    # A scheme whose filesystem is not installed names the package.
    if not __import__("importlib").util.find_spec("gcsfs"):
        one_line_error(encode("gs://some-bucket/ds", tmp_path / "o", here=False), "gs://", "pip install gcsfs")
    assert not (tmp_path / "o").exists()


def test_denied_credentials_are_one_line_errors(tmp_path):
    server = MotoServer(auth=True)  # checks every request: the test's keys are no IAM user's
    try:
        env = server.env()
        one_line_error(run("fit-bpe", "s3://some-bucket/ds", "--out", tmp_path / "tok", "--horizon", "5", env=env,
                           check=False), "s3://some-bucket/ds", "access denied", "AWS_ACCESS_KEY_ID")
        one_line_error(run("fit-bpe", FIXTURE_DIR, "--out", "s3://some-bucket/tok", "--horizon", "5", env=env,
                           check=False), "s3://some-bucket/tok", "access denied")
    finally:
        server.stop()
    assert not (tmp_path / "tok").exists()


FIXTURE_DIR = Path(__file__).resolve().parents[1] / "fixtures" / "tiny-lerobot"


@needs_shared()
def test_any_fsspec_filesystem_works_in_the_library(tmp_path):
    """fsspec's in-memory filesystem (one process) stands for gs://, hf:// and the rest: same calls, same bytes."""
    from _lerobot_common import encoded, fitted

    from advtok import fs
    from advtok.lerobot import encode_dataset, fit_dataset

    root = fs.resolve("memory://advtok-fsspec")
    fs.copy_tree(DATASET, root / "ds")
    fs.copy_tree(fitted(DATASET, "fast"), root / "tok")
    encode_dataset(str(root / "ds"), str(root / "tok"), str(root / "out"))
    got = tmp_path / "out"
    fs.copy_tree(root / "out", got)
    _same_output(got, encoded(DATASET, "fast"), str(root / "ds"), str(root / "tok"))
    fit_dataset(str(root / "ds"), str(root / "tok2"), horizon=5, vocab_size=256, max_chunks=3000)
    assert (root / "tok2" / "bpe.json").read_bytes() == (fitted(DATASET, "fast") / "bpe.json").read_bytes()
    fs.remove_tree(root)
