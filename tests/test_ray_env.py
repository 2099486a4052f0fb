"""What the tasks of a job on a running Ray cluster get: the driver's object-store settings, and the data
that earlier tasks kept in Ray's own object store.

The cluster (one node, 1 CPU, on 127.0.0.1) starts in a helper process whose environment has no
AWS variable at all, as a cluster started before, or by someone else, would. The console script
gets the endpoint and the credentials of moto's S3 server (started here on 127.0.0.1) from its own
environment only; its tasks must read and write the store with them.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys

import pytest

# Not imported here: a process that imports ray without advtok's loopback switch puts its Ray on another address.
if importlib.util.find_spec("ray") is None:
    pytest.skip("ray is not installed (pip install 'advtok[ray]')", allow_module_level=True)
pytest.importorskip("moto.server", reason="moto's server is in the test extra: pip install 'moto[server]'")

from _lerobot_common import REPO, tree_hash  # noqa: E402
from test_s3 import run, s3  # noqa: E402,F401 (s3: moto's server, a fixture)

FIXTURE = REPO / "fixtures" / "tiny-lerobot"

CLUSTER = r"""
import sys
from advtok.lerobot import engines
ray = engines._import_ray(loopback=True)
from ray.cluster_utils import Cluster
cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
cluster.wait_for_nodes()
print(cluster.address, flush=True)
sys.stdin.readline()
cluster.shutdown()
"""


@pytest.fixture(scope="module")
def bare_cluster():
    """A running one-node Ray cluster whose processes have no AWS variable; yields its address."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    with subprocess.Popen([sys.executable, "-c", CLUSTER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                          stderr=subprocess.DEVNULL, text=True, env=env) as proc:
        try:
            address = proc.stdout.readline().strip()
            assert address.startswith("127.0.0.1:"), address
            yield address
        finally:
            try:
                proc.communicate("\n", timeout=60)  # the line the helper waits for: it shuts the cluster down
            except subprocess.TimeoutExpired:
                proc.kill()


@pytest.mark.parametrize("scheme", ["fast", "bins"])  # two stages with token files in the store; one pass
def test_tasks_on_a_cluster_started_without_aws_variables_use_the_drivers(scheme, s3, bare_cluster, tmp_path):
    from advtok.lerobot import fit_dataset

    tok = tmp_path / "tok"
    fit_dataset(FIXTURE, tok, scheme=scheme, horizon=5, max_chunks=500)
    bucket = s3.bucket(f"env-{scheme}")
    s3.upload(FIXTURE, f"{bucket}/ds")
    s3.upload(tok, f"{bucket}/tok")
    run("encode", f"s3://{bucket}/ds", "--tokenizer", f"s3://{bucket}/tok", "--out", f"s3://{bucket}/out",
        "--engine", "ray", "--ray-address", bare_cluster, env=s3.env(), timeout=240)
    run("encode", FIXTURE, "--tokenizer", tok, "--out", tmp_path / "local", env=s3.env())
    got, want = tree_hash(s3.download(f"{bucket}/out", tmp_path / "got")), tree_hash(tmp_path / "local")
    assert got.keys() == want.keys()
    data = [k for k in want if k.startswith("data/")]
    assert data and all(got[k] == want[k] for k in data)  # the tasks wrote these, in the store


def test_encode_hands_the_tokens_to_the_write_tasks_through_rays_store(bare_cluster, tmp_path):
    """FAST's two stages: no token file under the output being built when the writes start; the local bytes."""
    from advtok.lerobot import encode_dataset, fit_dataset

    tok = tmp_path / "tok"
    fit_dataset(FIXTURE, tok, scheme="fast", horizon=5, max_chunks=500)
    out, looked = tmp_path / "out", []

    def progress(stage, done, total):
        if stage == "write" and done == 0:
            partial = list(tmp_path.glob(".out.advtok-partial-*"))
            looked.append((partial, [p for d in partial for p in d.rglob("*") if ".advtok-scratch" in p.parts]))

    encode_dataset(FIXTURE, tok, out, engine="ray", ray_address=bare_cluster, progress=progress)
    [(partial, scratch)] = looked
    assert partial and scratch == []
    encode_dataset(FIXTURE, tok, tmp_path / "local")
    assert tree_hash(out) == tree_hash(tmp_path / "local")


def test_fit_passes_after_the_first_take_the_actions_from_rays_store(bare_cluster, tmp_path):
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

    fit_dataset(ds, tmp_path / "ray", engine="ray", ray_address=bare_cluster, progress=progress, **args)
    assert hidden.is_dir() and not (ds / "data").exists()
    assert tree_hash(tmp_path / "ray") == tree_hash(tmp_path / "local")
