"""What a user's mistake looks like on the command line: through the installed console script.

Usage errors print click's usage line and message and exit 2; data, library and OS errors print
one red line and exit 1; options that do not apply to the chosen scheme are refused; every
command's --help shows its defaults. None of it ever prints a traceback.

Usage errors run the installed script (click names the program after it). Of the other tests,
the first case runs the script and the further ones (the same rendering of another mistake) the
script's own ``main`` in this process, which skips only a start-up's imports (about 0.5 s each).
"""

from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")

from _lerobot_common import FIXTURE, run_here, tree_hash  # noqa: E402

ADVTOK = Path(sys.executable).parent / "advtok"
COMMANDS = ("fit-bpe", "encode", "report", "export")


ENV = {"COLUMNS": "200", "NO_COLOR": "1"}


def run(*args, cwd=None, here=False) -> subprocess.CompletedProcess:
    """The console script in ``cwd``; with ``here``, its ``main`` in this process (same environment and folder)."""
    if not here:
        return subprocess.run([str(ADVTOK), *map(str, args)], capture_output=True, text=True, timeout=300,
                              cwd=cwd, env=dict(os.environ, **ENV))
    old_env, old_cwd = {k: os.environ.get(k) for k in ENV}, os.getcwd()
    os.environ.update(ENV)
    try:
        if cwd is not None:
            os.chdir(cwd)
        code, out, err = run_here(*args)
    finally:
        os.chdir(old_cwd)
        for k, v in old_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return subprocess.CompletedProcess(args, code, out, err)


def later_case(request) -> bool:
    """Whether this is not the first case of its parametrized test (those run ``here``)."""
    return any(i for i in request.node.callspec.indices.values())


def assert_usage_error(res, *needles):
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
    assert re.search(r"^Usage: advtok", res.stderr, re.M), res.stderr
    assert "--help' for help" in res.stderr, res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("Error: ")]
    assert len(errors) == 1, res.stderr
    for needle in needles:
        assert needle in errors[0], (needle, res.stderr)


def assert_one_error_line(res, *needles):
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: "), res.stderr
    for needle in needles:
        assert needle in lines[0], (needle, res.stderr)


@pytest.fixture(scope="module")
def bins_tok(tmp_path_factory):
    from advtok.lerobot import fit_dataset

    out = tmp_path_factory.mktemp("tok") / "bins"
    fit_dataset(FIXTURE, out, scheme="bins", horizon=5)
    return out


@pytest.fixture(scope="module")
def fixture_hash():
    return tree_hash(FIXTURE)


def test_the_console_script_is_installed():
    assert ADVTOK.is_file(), f"{ADVTOK}: install advtok (pip install -e .) so that the console script exists"


@pytest.mark.parametrize("args, needle", [
    (["fit-bpe", FIXTURE], "Missing option '--out'"),
    (["fit-bpe"], "Missing argument 'DATASET'"),
    (["encode", FIXTURE, "--out", "{tmp}/o"], "Missing option '--tokenizer'"),
    (["fit-bpe", FIXTURE, "--out", "{tmp}/o", "--bogus"], "No such option: --bogus"),
    (["fit-bpe", FIXTURE, "--out", "{tmp}/o", "--horizon", "abc"], "Invalid value for '--horizon'"),
    (["fit-bpe", FIXTURE, "--out", "{tmp}/o", "--scheme", "nope"], "Invalid value for '--scheme'"),
    (["encode", FIXTURE, "-t", "{tmp}/t", "--out", "{tmp}/o", "--workers", "two"], "Invalid value for '--workers'"),
    (["no-such-command"], "No such command 'no-such-command'"),
    # --json is a flag on every command now; the old `report --json FILE` is told what to write instead.
    (["report", FIXTURE, "--json", "{tmp}/r.json"], "use --json-out FILE"),
])
def test_usage_errors_print_the_usage_line_and_exit_2(tmp_path, args, needle):
    res = run(*[str(a).format(tmp=tmp_path) for a in args], cwd=tmp_path)  # the script: click names the program
    assert_usage_error(res, needle)
    assert not (tmp_path / "o").exists() and not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("args, needles", [
    (["--scheme", "fast", "--bins", "64"], ["--bins=64", "fast scheme"]),
    (["--scheme", "textual-fast", "--vla0-max", "500"], ["--vla0-max=500", "textual-fast scheme"]),
    (["--scheme", "bins", "--vocab-size", "77"], ["--vocab-size=77", "bins scheme"]),
    (["--scheme", "bins", "--scale", "5"], ["--scale=5.0", "bins scheme"]),
    (["--scheme", "vla0", "--scale", "5"], ["--scale=5.0", "vla0 scheme"]),
    (["--scheme", "vla0", "--bins", "64"], ["--bins=64", "vla0 scheme"]),
    (["--scheme", "fast", "--vlm-tokenizer", "qwen2.5"], ["--vlm-tokenizer='qwen2.5'", "fast scheme"]),
    (["--scheme", "bins", "--compat", "pi-fast"], ["--compat='pi-fast'", "'bins'"]),
])
def test_options_that_do_not_apply_to_the_scheme_are_refused(tmp_path, fixture_hash, args, needles, request):
    out = tmp_path / "tok"
    res = run("fit-bpe", FIXTURE, "--out", out, "--horizon", "5", *args, cwd=tmp_path, here=later_case(request))
    assert_one_error_line(res, *needles)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name != "tok"]
    assert tree_hash(FIXTURE) == fixture_hash


def test_options_that_apply_are_used(tmp_path):
    import advtok

    res = run("fit-bpe", FIXTURE, "--out", tmp_path / "tok", "--horizon", "5", "--scheme", "bins", "--bins", "64",
              "--json", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert advtok.load(tmp_path / "tok").params["bins"] == 64


def test_the_library_refuses_them_too():
    import numpy as np

    import advtok

    x = np.random.default_rng(0).normal(size=(50, 4, 2))
    with pytest.raises(advtok.AdvtokError, match="bins=64 does not apply to the fast scheme"):
        advtok.fit(x, scheme="fast", bins=64)
    with pytest.raises(advtok.AdvtokError, match="tail_end=10 does not apply to the textual-fast scheme"):
        advtok.fit(x, scheme="textual-fast", tail_end=10)
    with pytest.raises(advtok.AdvtokError, match="separator=','"):
        advtok.fit(x, scheme="bins", separator=",")
    with pytest.raises(advtok.AdvtokError, match="--vocab-size=77"):
        from advtok.lerobot import fit_dataset

        fit_dataset(FIXTURE, "/nonexistent/never-written", scheme="bins", vocab_size=77)
    assert advtok.fit(x, scheme="bins", bins=None).params["bins"] == 256  # None means the default


def test_the_cli_offers_the_registry_s_schemes():
    import advtok
    from advtok.cli.cmd_datasets import Scheme

    assert sorted(s.value for s in Scheme) == sorted(advtok.SCHEMES)


@pytest.mark.parametrize("workers", ["0", "-1"])
def test_encode_refuses_fewer_than_one_worker(tmp_path, bins_tok, workers, request):
    out = tmp_path / "out"
    res = run("encode", FIXTURE, "--tokenizer", bins_tok, "--out", out, "--workers", workers, cwd=tmp_path,
              here=later_case(request))
    assert_one_error_line(res, "--workers", workers)
    assert not out.exists()


def test_a_path_under_a_regular_file_is_one_line(tmp_path, bins_tok, fixture_hash):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    for i, args in enumerate((["fit-bpe", FIXTURE, "--out", blocker / "tok", "--scheme", "bins"],
                              ["encode", FIXTURE, "--tokenizer", bins_tok, "--out", blocker / "out"],
                              ["report", FIXTURE, "--tokenizer", bins_tok, "--html", blocker / "r.html"],
                              ["report", FIXTURE, "--tokenizer", bins_tok, "--json-out", blocker / "r.json"])):
        res = run(*args, cwd=tmp_path, here=i > 0)
        # Whether the library names the problem itself or the OS does, the user gets one line with the path.
        assert_one_error_line(res, str(blocker))
    assert blocker.read_text() == "not a folder\n"
    assert tree_hash(FIXTURE) == fixture_hash


def test_a_path_the_kernel_refuses_is_one_line(tmp_path):
    # Root ignores file modes, so a read-only folder proves nothing here; /proc refuses new entries to anyone.
    res = run("fit-bpe", FIXTURE, "--out", "/proc/advtok-test-out", "--scheme", "bins", cwd=tmp_path)
    assert_one_error_line(res, "/proc/")
    assert not Path("/proc/advtok-test-out").exists()


def test_os_errors_name_the_path_and_what_to_do():
    from advtok.cli.app import os_error_line

    try:  # a real disk-full error: /dev/full refuses every write with ENOSPC
        with open("/dev/full", "w") as f:
            f.write("x")
            f.flush()
    except OSError as exc:
        full = exc
    else:  # pragma: no cover
        pytest.fail("/dev/full accepted a write")
    assert full.errno == errno.ENOSPC
    assert "no space left" in os_error_line(full)
    try:
        open(__file__ + "/below", "w")
    except OSError as exc:
        line = os_error_line(exc)
    assert line.startswith(__file__ + "/below: ") and "not a folder" in line
    line = os_error_line(OSError(errno.EIO, "Input/output error", "/mnt/x"))
    assert line == "/mnt/x: Input/output error; check the path and try again"


def _help_blocks(text: str) -> dict[str, str]:
    """Each option's rows in rich's --help table, by its long name."""
    starts = list(re.finditer(r"^│\s+(?:\*\s+)?(--[a-z0-9-]+)", text, re.M))
    return {m.group(1): text[m.start(): (starts[i + 1].start() if i + 1 < len(starts) else len(text))]
            for i, m in enumerate(starts)}


# Options whose absence means "off" (no output, no extra input): there is no default to show.
OFF_WHEN_ABSENT = {"--horizon-seconds", "--tokenizer", "--schemes", "--json-out", "--html", "--sweep", "--target-rmse"}


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_every_default(command, request):
    import typer

    from advtok.cli.app import app

    res = run(command, "--help", here=later_case(request))
    assert res.returncode == 0, res.stderr
    blocks = _help_blocks(res.stdout)
    click_command = typer.main.get_command(app).commands[command]
    checked = 0
    for param in click_command.params:
        long = [o for o in param.opts if o.startswith("--")]
        if not long or getattr(param, "is_flag", False) or param.required or long[0] in OFF_WHEN_ABSENT:
            continue
        assert long[0] in blocks, (long[0], res.stdout)
        assert "[default: " in blocks[long[0]], f"advtok {command} --help shows no default for {long[0]}:\n{blocks[long[0]]}"
        checked += 1
    assert checked or command == "export"
    if command in ("fit-bpe", "report"):
        assert "10" in blocks["--horizon"].split("[default: ")[1]


@pytest.mark.parametrize("command", COMMANDS)
def test_json_is_a_flag_on_every_command(command):
    import typer

    from advtok.cli.app import app

    params = {o: p for p in typer.main.get_command(app).commands[command].params for o in p.opts}
    assert params["--json"].is_flag, f"advtok {command} --json takes a value"
