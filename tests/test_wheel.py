"""advtok as users get it: the built sdist and wheel, installed into a fresh venv, run from outside the tree.

An editable install finds every module in the source tree, so it cannot show a package that the
wheel leaves out. Here ``python -m build`` makes the sdist and, from that sdist, the wheel (so
the sdist must be complete too). The wheel goes into a new venv without system site packages,
with the extras of the README's main job (``[lerobot,qwen]``), and the installed ``advtok``
runs fit-bpe, encode, report and export on the bundled fixture from a temporary folder.

pip's own cache keeps the dependencies' downloads to the first run; the build and the venv are
made once per test session. The build runs in the test's own environment when it holds the build
requirements (``--no-isolation``), else in build's isolated one.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

from _lerobot_common import FIXTURE, REPO, tree_hash

pytest.importorskip("build", reason="the test extra (the 'build' package) is not installed")
pq = pytest.importorskip("pyarrow.parquet", reason="the lerobot extra (pyarrow) is not installed")

BIN = "Scripts" if os.name == "nt" else "bin"


def _run(cmd, *, cwd, env=None, timeout=900) -> subprocess.CompletedProcess:
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    return res


def _check(res: subprocess.CompletedProcess, what: str) -> subprocess.CompletedProcess:
    assert res.returncode == 0, f"{what} failed with {res.returncode}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


def _source_modules() -> set[str]:
    """Every module of the source tree, as its path inside the wheel (cli/ ships as advtok/cli/)."""
    mods = {p.relative_to(REPO).as_posix() for p in (REPO / "advtok").rglob("*.py") if "__pycache__" not in p.parts}
    mods |= {"advtok/cli/" + p.relative_to(REPO / "cli").as_posix() for p in (REPO / "cli").rglob("*.py")
             if "__pycache__" not in p.parts}
    return mods


@pytest.fixture(scope="session")
def dist(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("dist")
    # In this venv when it holds the build requirements (build checks them and says which are missing), as
    # an isolated build would only make two venvs and install setuptools into each (about 3 s of CPU).
    res = _run([sys.executable, "-m", "build", "--no-isolation", "--outdir", out, REPO], cwd=out)
    if res.returncode != 0 and "Missing dependencies" in res.stdout + res.stderr:
        res = _run([sys.executable, "-m", "build", "--outdir", out, REPO], cwd=out)
    _check(res, "python -m build")
    wheels, sdists = sorted(out.glob("advtok-*.whl")), sorted(out.glob("advtok-*.tar.gz"))
    assert len(wheels) == 1 and len(sdists) == 1, sorted(p.name for p in out.iterdir())
    return {"wheel": wheels[0], "sdist": sdists[0]}


@pytest.fixture(scope="session")
def installed(dist, tmp_path_factory) -> dict:
    """A fresh venv holding only the wheel and its [lerobot,qwen] extras; its bin folder and a clean env."""
    root = tmp_path_factory.mktemp("fresh")
    venv = root / "venv"
    # No pip of its own (ensurepip's install of pip is about 3 s of CPU): this process's pip installs into it
    # (``pip --python``), which resolves and installs for the venv's interpreter and site-packages alone.
    _check(_run([sys.executable, "-m", "venv", "--without-pip", venv], cwd=root), "python -m venv")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / BIN}{os.pathsep}{env.get('PATH', '')}"
    env["COLUMNS"] = "200"
    _check(_run([sys.executable, "-m", "pip", "--python", venv / BIN / "python", "install", "--quiet", "--no-compile",
                 f"{dist['wheel']}[lerobot,qwen]"], cwd=root, env=env), "pip install of the wheel")
    # Nothing of this process's environment leaks in: the venv sees its own site-packages only.
    res = _check(_run([venv / BIN / "python", "-c", "import sys; print(sys.prefix != sys.base_prefix); "
                       "print(any(p.startswith(sys.base_prefix) and 'site-packages' in p for p in sys.path))"],
                      cwd=root, env=env), "the venv's own python")
    assert res.stdout.split() == ["True", "False"], res.stdout
    work = root / "work"  # outside the source tree: nothing can be imported from it by accident
    work.mkdir()
    return {"bin": venv / BIN, "venv": venv, "env": env, "work": work}


def test_the_wheel_holds_every_module_the_c_source_and_the_library(dist):
    names = set(zipfile.ZipFile(dist["wheel"]).namelist())
    missing = sorted(_source_modules() - names)
    assert not missing, f"the wheel lacks {missing}"
    for pkg in ("advtok/lerobot/__init__.py", "advtok/report/__init__.py", "advtok/cli/__init__.py"):
        assert pkg in names
    assert "advtok/_native.c" in names
    assert not [n for n in names if n.startswith("cli/")], "cli/ must ship as advtok.cli, not as a top-level package"
    libs = [n for n in names if n.startswith("advtok/_native_lib") and n.endswith((".so", ".pyd", ".dylib"))]
    if shutil.which("cc") or shutil.which("gcc"):  # without a compiler the build skips the library by design
        assert libs, "a C compiler is present, yet the wheel holds no advtok/_native_lib library"


def test_the_sdist_holds_every_module_and_the_c_source(dist):
    with tarfile.open(dist["sdist"]) as tar:
        names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    expected = {p.relative_to(REPO).as_posix() for p in (REPO / "advtok").rglob("*.py") if "__pycache__" not in p.parts}
    expected |= {p.relative_to(REPO).as_posix() for p in (REPO / "cli").rglob("*.py") if "__pycache__" not in p.parts}
    expected |= {"advtok/_native.c", "setup.py", "pyproject.toml", "README.md"}
    missing = sorted(expected - names)
    assert not missing, f"the sdist lacks {missing}"


def test_the_installed_package_is_the_wheel_not_the_source_tree(installed):
    res = _check(_run([installed["bin"] / "python", "-c",
                       "import advtok, advtok.lerobot, advtok.report, advtok.cli.app, advtok._native as n; "
                       "print(advtok.__file__); print(n.why_not or 'native ok')"],
                      cwd=installed["work"], env=installed["env"]), "import advtok")
    path, native = res.stdout.splitlines()[:2]
    assert Path(path).resolve().is_relative_to(installed["venv"].resolve()), path
    if shutil.which("cc") or shutil.which("gcc"):
        assert native == "native ok", native


def test_the_readme_main_job_runs_from_the_installed_wheel(installed):
    advtok, env, work = installed["bin"] / "advtok", installed["env"], installed["work"]
    assert advtok.is_file()
    before = tree_hash(FIXTURE)

    # The README's quick start: fit a textual-fast tokenizer, then encode the fixture with it.
    fit = _check(_run([advtok, "fit-bpe", FIXTURE, "--out", "tok", "--horizon", "10", "--scheme", "textual-fast",
                       "--overwrite", "--json"], cwd=work, env=env), "advtok fit-bpe")
    summary = json.loads(fit.stdout)
    assert summary["scheme"] == "textual-fast" and summary["horizon"] == 10
    assert (work / "tok" / "manifest.json").is_file()

    _check(_run([advtok, "encode", FIXTURE, "--tokenizer", "tok", "--out", "tiny-tokens", "--overwrite"],
                cwd=work, env=env), "advtok encode")
    out = work / "tiny-tokens"
    info = json.loads((out / "meta" / "info.json").read_text())
    for col in ("action.tokens", "action.token_len", "action.pad_steps"):
        assert col in info["features"], col
    files = sorted((out / "data").rglob("*.parquet"))
    assert files
    frames = 0
    for f in files:
        table = pq.read_table(f)
        assert {"action.tokens", "action.token_len", "action.pad_steps"} <= set(table.column_names)
        lengths = table.column("action.token_len").to_pylist()
        assert min(lengths) > 0
        frames += table.num_rows
    assert frames == info["total_frames"]
    assert (out / "meta" / "advtok.json").is_file()

    # report checks every frame's stored tokens against its actions; --json prints the numbers.
    rep = _check(_run([advtok, "report", "tiny-tokens", "--json"], cwd=work, env=env), "advtok report")
    result = json.loads(rep.stdout)
    assert result["check"]["ok"] and result["check"]["frames_checked"] == frames
    _check(_run([advtok, "report", FIXTURE, "--schemes", "bins,fast", "--html", "report.html",
                 "--json-out", "report.json"], cwd=work, env=env), "advtok report --html")
    assert "<html" in (work / "report.html").read_text().lower()
    assert {s["scheme"] for s in json.loads((work / "report.json").read_text())["schemes"]} >= {"bins", "fast"}

    # export needs a compat-mode FAST tokenizer.
    _check(_run([advtok, "fit-bpe", FIXTURE, "--out", "tok-pi", "--scheme", "fast", "--compat", "pi-fast",
                 "--vocab-size", "256"], cwd=work, env=env), "advtok fit-bpe --compat pi-fast")
    exp = _check(_run([advtok, "export", "--format", "pi-fast", "tok-pi", "pi-fast-processor", "--json"],
                      cwd=work, env=env), "advtok export")
    written = json.loads(exp.stdout)
    assert {"processor_config.json", "tokenizer.json"} <= set(written["files"])
    cfg = json.loads((work / "pi-fast-processor" / "processor_config.json").read_text())
    assert cfg["time_horizon"] == 10 and cfg["action_dim"] == info["features"]["action"]["shape"][0]

    # A usage error through the installed script: click's message, exit 2, no traceback.
    bad = _run([advtok, "fit-bpe", FIXTURE, "--horizon", "abc", "--out", "x"], cwd=work, env=env)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "Usage: advtok fit-bpe" in bad.stderr
    assert tree_hash(FIXTURE) == before, "the source dataset was modified"
