"""``--engine ray --ray-address`` on a two-node ``ray.cluster_utils.Cluster`` (1 CPU each, on 127.0.0.1).

The cluster runs in a helper process that the module starts and stops, in an environment without
any AWS variable, as a cluster started before, or by someone else, would be. Each command joins it
once through the installed console script (a fresh process: ``ray.init(address=...)``, tasks on
both nodes, disconnect at the end). The further cases, every byte and number against ``--engine
local``, run the same ``main`` in this process, which joins the cluster once for the module
(``joined``): a command then uses that connection, and the cluster's workers serve every case
instead of starting anew for each one. (``tests/test_ray.py`` runs a local Ray instance in its
process: a process joins one Ray at a time, hence two files.)

The last cases are what the tasks of a job on that running cluster get: the driver's object-store
settings (the console script gets the endpoint and the credentials of moto's S3 server, started here
on 127.0.0.1, from its own environment only, and its tasks must read and write the store with them),
and the data that earlier tasks kept in Ray's own object store.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed (pip install 'advtok[ray]')", allow_module_level=True)

import pyarrow.parquet as pq  # noqa: E402

from _lerobot_common import (DATA, REPO, action_key, encoded, fitted, needs_shared, run_here,  # noqa: E402
                             tree_hash)
from advtok.lerobot import engines  # noqa: E402
from test_ray import ADVTOK, LINGZU, LOOPBACK, _corrupt_actions, _listening, _nothing_at, _run_cli  # noqa: E402

try:
    # s3: moto's server on 127.0.0.1 (a fixture); run: a command with an environment
    from test_s3 import DATASET, _same_output, _scratch_left, run, s3  # noqa: F401
except pytest.skip.Exception as exc:  # moto's server is not installed: only the store cases skip
    _NO_MOTO = str(exc)

    @pytest.fixture(scope="module")
    def s3():
        pytest.skip(_NO_MOTO)

FIXTURE = REPO / "fixtures" / "tiny-lerobot"

CLUSTER = r"""
import sys
from advtok.lerobot import engines
ray = engines._import_ray(loopback=True)
from ray.cluster_utils import Cluster
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
cluster.add_node(num_cpus=1)
cluster.wait_for_nodes()
print(cluster.address, flush=True)
sys.stdin.readline()  # until the test is done
cluster.shutdown()
print("stopped", flush=True)
"""


@pytest.fixture(scope="module")
def two_nodes():
    """A two-node Ray cluster (1 CPU each, on 127.0.0.1) in a helper process whose environment has no AWS
    variable; yields its address."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    proc = subprocess.Popen([sys.executable, "-c", CLUSTER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        address = proc.stdout.readline().strip()
        if not address:
            pytest.skip("a two-node ray.cluster_utils.Cluster did not start on this machine")
        assert address.startswith("127.0.0.1:"), address
        assert set(_listening(int(address.rsplit(":", 1)[1]))) <= LOOPBACK
        yield address
    finally:
        if proc.poll() is None:
            proc.stdin.write("\n")
            proc.stdin.flush()
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def joined(two_nodes):
    """This process as a driver of the two-node cluster, for the module; yields the cluster's address."""
    ray = engines._import_ray(loopback=True)  # a driver of a 127.0.0.1 cluster registers on 127.0.0.1 too
    ray.init(address=two_nodes, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        yield two_nodes
    finally:
        ray.shutdown()


def _cli(where: str, *args) -> tuple[int, str, str]:
    """A command through the console script (``"script"``) or its ``main`` here (``"here"``): (exit code, stdout, stderr)."""
    if where == "script":
        r = _run_cli(*args)
        return r.returncode, r.stdout, r.stderr
    return run_here(*args)


# -- encode ----------------------------------------------------------------------------------------

@needs_shared()
@pytest.mark.parametrize("name,scheme,where", [("dobot-cr5-81", "fast", "script"), ("lingzu-humanoid-50", "bins", "here")],
                         ids=["dobot-cr5-81-fast", "lingzu-humanoid-50-bins"])  # the two-stage path and the one-pass path
def test_two_node_cluster_encodes_the_bytes_local_writes(name, scheme, where, two_nodes, request, tmp_path):
    address = request.getfixturevalue("joined") if where == "here" else two_nodes
    root = DATA / name
    out = tmp_path / "ray"
    code, _, err = _cli(where, "encode", root, "-t", fitted(root, scheme), "--out", out, "--engine", "ray",
                        "--ray-address", address, "--json")
    assert code == 0, err
    assert tree_hash(out) == tree_hash(encoded(root, scheme))


@needs_shared()
@pytest.mark.parametrize("command,where", [("encode", "script"), ("fit-bpe", "here")])
def test_two_node_cluster_failing_file_is_one_line_and_leaves_nothing(command, where, two_nodes, request, tmp_path):
    address = request.getfixturevalue("joined") if where == "here" else two_nodes
    ds = tmp_path / "ds"
    shutil.copytree(LINGZU, ds)
    bad = _corrupt_actions(ds, "data/chunk-000/file-033.parquet", action_key(LINGZU))
    out = tmp_path / "out"
    args = ["-t", fitted(LINGZU, "fast")] if command == "encode" else ["--action-key", action_key(LINGZU), "--scheme", "bins"]
    code, _, err = _cli(where, command, ds, *args, "--out", out, "--engine", "ray", "--ray-address", address)
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: "), err
    _nothing_at(out)


# -- fit-bpe: the passes over the files run as tasks on both nodes; the saved tokenizer is the local one, byte for byte

FIT_CASES = [("dobot-cr5-81", "fast", "auto"), ("dobot-cr5-81", "bins", "meanstd"), ("lingzu-humanoid-50", "bins", "auto"),
             ("gr1-sim-picknplace", "vla0", "auto"), ("so101-bimanual-cloth", "textual-fast", "auto")]


def _fit(where: str, root: Path, out: Path, scheme: str, normalization: str, *extra) -> dict:
    key = action_key(root) if root.parent == DATA else "action"
    args = ["fit-bpe", root, "--out", out, "--scheme", scheme, "--horizon", "5", "--action-key", key,
            "--normalization", normalization, "--max-chunks", "3000", "--json", *extra]
    if scheme in ("fast", "textual-fast"):
        args += ["--vocab-size", "256"]
    code, stdout, err = _cli(where, *args)
    assert code == 0, err
    summary = json.loads(stdout)
    summary.pop("tokenizer_dir")
    return summary


def _fit_both(where: str, root: Path, scheme: str, normalization: str, address: str, tmp_path: Path) -> None:
    local = _fit("here", root, tmp_path / "local", scheme, normalization)
    ray = _fit(where, root, tmp_path / "ray", scheme, normalization, "--engine", "ray", "--ray-address", address)
    assert tree_hash(tmp_path / "ray") == tree_hash(tmp_path / "local")
    assert ray == local


def test_fit_bpe_ray_on_the_fixture_through_the_console_script(two_nodes, tmp_path):
    _fit_both("script", REPO / "fixtures" / "tiny-lerobot", "fast", "auto", two_nodes, tmp_path)


@needs_shared()
@pytest.mark.parametrize("name,scheme,normalization", FIT_CASES, ids=["-".join(c) for c in FIT_CASES])
def test_fit_bpe_ray_saves_the_bytes_local_saves(name, scheme, normalization, joined, tmp_path):
    _fit_both("here", DATA / name, scheme, normalization, joined, tmp_path)


# -- report: the round trips and the stored-token check run as tasks; every number equals local's ----------

REPORT_CASES = [("lingzu-humanoid-50", ["--schemes", "bins,fast", "--sweep", "bins=16,64", "--stride", "3"]),
                ("gr1-sim-picknplace", ["--schemes", "vla0,textual-fast", "--holdout", "0.2"])]


def _report(where: str, root: Path, *args) -> tuple[int, dict]:
    code, stdout, err = _cli(where, "report", root, "--json", *args)
    assert code in (0, 1) and stdout, err
    report = json.loads(stdout)
    for m in report["schemes"]:
        m.pop("throughput")  # measured seconds: the one field that differs from run to run
    return code, report


def _report_both(where: str, root: Path, address: str, *args) -> dict:
    rc, local = _report("here", root, *args)
    rc_ray, ray = _report(where, root, *args, "--engine", "ray", "--ray-address", address)
    assert (rc_ray, ray) == (rc, local)
    return local


def test_report_ray_on_the_fixture_through_the_console_script(two_nodes):
    _report_both("script", REPO / "fixtures" / "tiny-lerobot", two_nodes, "--schemes", "fast,bins")


@needs_shared()
@pytest.mark.parametrize("name,args", REPORT_CASES, ids=[c[0] for c in REPORT_CASES])
def test_report_ray_equals_local(name, args, joined):
    report = _report_both("here", DATA / name, joined, "--action-key", action_key(DATA / name), "--horizon", "5", *args)
    assert report["schemes"] and all(m["n_chunks"] > 0 for m in report["schemes"])


def test_report_ray_on_an_npy(joined, tmp_path):
    import numpy as np

    x = np.cumsum(np.random.default_rng(0).normal(size=(900, 8, 3)), axis=1)
    np.save(tmp_path / "chunks.npy", x)
    _report_both("here", tmp_path / "chunks.npy", joined, "--schemes", "bins")


@needs_shared()
def test_report_ray_checks_stored_tokens_as_local_does(joined, tmp_path):
    """Every 50th frame of an encoded copy gets a token_len past the token width: more failures than the
    report lists, in every range the check is cut into. Ray's merged ranges list the same first ones."""
    import numpy as np
    import pyarrow as pa

    root = tmp_path / "enc"
    shutil.copytree(encoded(LINGZU, "bins"), root)
    row = 0
    for path in sorted((root / "data").rglob("*.parquet")):
        t = pq.read_table(path)
        lens = t.column("action.token_len").to_numpy().copy()
        bad = (np.arange(len(lens)) + row) % 50 == 0
        lens[bad] = 10_000
        row += len(lens)
        i = t.schema.get_field_index("action.token_len")
        pq.write_table(t.set_column(i, t.schema.field(i), pa.array(lens, pa.int32())), path)
    report = _report_both("here", root, joined)
    check = report["check"]
    assert not check["ok"] and check["counts"]["bad_length"] == check["frames_failed"] == len(range(0, row, 50))
    assert [f["row"] for f in check["failures"]] == list(range(0, row, 50))[:200]


# -- what a job's tasks get on a cluster started without AWS variables: the driver's store settings -------

@pytest.mark.parametrize("scheme", ["fast", "bins"])  # two stages with token files in the store; one pass
def test_tasks_on_a_cluster_started_without_aws_variables_use_the_drivers(scheme, s3, two_nodes, tmp_path):
    from advtok.lerobot import fit_dataset

    tok = tmp_path / "tok"
    fit_dataset(FIXTURE, tok, scheme=scheme, horizon=5, max_chunks=500)
    bucket = s3.bucket(f"env-{scheme}")
    s3.upload(FIXTURE, f"{bucket}/ds")
    s3.upload(tok, f"{bucket}/tok")
    run("encode", f"s3://{bucket}/ds", "--tokenizer", f"s3://{bucket}/tok", "--out", f"s3://{bucket}/out",
        "--engine", "ray", "--ray-address", two_nodes, env=s3.env(), timeout=240)
    run("encode", FIXTURE, "--tokenizer", tok, "--out", tmp_path / "local", env=s3.env(), here=True)
    got, want = tree_hash(s3.download(f"{bucket}/out", tmp_path / "got")), tree_hash(tmp_path / "local")
    assert got.keys() == want.keys()
    data = [k for k in want if k.startswith("data/")]
    assert data and all(got[k] == want[k] for k in data)  # the tasks wrote these, in the store


@needs_shared()
def test_ray_encode_s3_to_s3_keeps_its_token_files_in_the_store(s3, two_nodes, tmp_path):
    """The token files between encode's two stages lie under the unfinished output in the store, where every node
    of the cluster reaches them, not in the driver's temporary folder; the finished output holds none of them."""
    bucket = s3.bucket("ray-enc")
    s3.upload(DATASET, f"{bucket}/ds")
    s3.upload(fitted(DATASET, "fast"), f"{bucket}/tok")  # fast: a variable length, so two stages
    # The command's own temporary folder, watched while it runs (short, as Ray's socket paths may be under it).
    tmpdir = Path(tempfile.mkdtemp(prefix="t", dir="/tmp"))
    try:
        with open(tmp_path / "stderr", "w") as err:
            proc = subprocess.Popen(
                [str(ADVTOK), "encode", f"s3://{bucket}/ds", "--tokenizer", f"s3://{bucket}/tok", "--out",
                 f"s3://{bucket}/out", "--engine", "ray", "--ray-address", two_nodes],
                env=s3.env(TMPDIR=str(tmpdir)), stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL)
            local_scratch = set()
            while proc.poll() is None:
                local_scratch.update(p.name for p in tmpdir.glob("advtok-scratch*"))
                time.sleep(0.02)
        assert proc.returncode == 0, (tmp_path / "stderr").read_text()
        local_scratch.update(p.name for p in tmpdir.glob("advtok-scratch*"))
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    assert not local_scratch, local_scratch
    assert not _scratch_left(s3, f"{bucket}/out") and ".advtok-partial" not in s3.keys(f"{bucket}/out")
    got = s3.download(f"{bucket}/out", tmp_path / "out")
    _same_output(got, encoded(DATASET, "fast"), f"s3://{bucket}/ds", f"s3://{bucket}/tok")


def test_encode_hands_the_tokens_to_the_write_tasks_through_rays_store(joined, tmp_path):
    """FAST's two stages: no token file under the output being built when the writes start; the local bytes."""
    from advtok.lerobot import encode_dataset, fit_dataset

    tok = tmp_path / "tok"
    fit_dataset(FIXTURE, tok, scheme="fast", horizon=5, max_chunks=500)
    out, looked = tmp_path / "out", []

    def progress(stage, done, total):
        if stage == "write" and done == 0:
            partial = list(tmp_path.glob(".out.advtok-partial-*"))
            looked.append((partial, [p for d in partial for p in d.rglob("*") if ".advtok-scratch" in p.parts]))

    encode_dataset(FIXTURE, tok, out, engine="ray", ray_address=joined, progress=progress)
    [(partial, scratch)] = looked
    assert partial and scratch == []
    encode_dataset(FIXTURE, tok, tmp_path / "local")
    assert tree_hash(out) == tree_hash(tmp_path / "local")


def test_fit_passes_after_the_first_take_the_actions_from_rays_store(joined, tmp_path):
    """Quantiles take several passes: once the first is over, the data files are moved away, and the fit
    still saves what the local fit saves (the further passes did not read the files again)."""
    from advtok.lerobot import fit_dataset

    ds, hidden = tmp_path / "ds", tmp_path / "hidden"
    shutil.copytree(FIXTURE, ds)
    args = dict(scheme="bins", horizon=5, normalization="quantile", max_chunks=500)
    fit_dataset(ds, tmp_path / "local", **args)

    def progress(stage, done, total):
        if stage == "statistics" and not hidden.exists():  # the first pass is over
            (ds / "data").rename(hidden)

    fit_dataset(ds, tmp_path / "ray", engine="ray", ray_address=joined, progress=progress, **args)
    assert hidden.is_dir() and not (ds / "data").exists()
    assert tree_hash(tmp_path / "ray") == tree_hash(tmp_path / "local")
