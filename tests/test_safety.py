"""No command destroys or writes into its input; outputs appear whole; --overwrite replaces only advtok's own.

Command-line cases run the installed console script in a subprocess (``run``), on copies of the bundled
fixture. Each start of it costs about 0.7 s of imports, so further variants of a case that ``run`` already
covers (another path shape, the same check with ``--overwrite``) go through the same ``main`` in this
process (``run_here``); kills, stops and the Ctrl-C always use a real process.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="the lerobot extra (pyarrow) is not installed")
import pyarrow.compute as pc  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

import advtok  # noqa: E402
from _lerobot_common import run_here  # noqa: E402
from advtok import atomic  # noqa: E402
from advtok.errors import OutputError  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "fixtures" / "tiny-lerobot"
ADVTOK = Path(sys.executable).parent / "advtok"
DATA_FILE = "data/chunk-000/file-000.parquet"


def run(*args, cwd=None, check=None):
    """The console script; returns (exit code, stdout, stderr)."""
    proc = subprocess.run([str(ADVTOK), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)
    if check is not None:
        assert proc.returncode == check, (proc.returncode, proc.stdout, proc.stderr)
    return proc.returncode, proc.stdout, proc.stderr


def refused(proc, *needles):
    """Exit 1 with one error line naming each needle, and no traceback."""
    code, _, err = proc
    assert code == 1, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    for n in needles:
        assert str(n) in lines[0], (n, err)


def tree(root: Path) -> dict[str, str]:
    """sha256 of every file under root (symlinks followed), by relative path."""
    out = {}
    for dirpath, _, files in os.walk(root, followlinks=True):
        for f in files:
            p = Path(dirpath) / f
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if ".advtok-" in p.name)


def copy_fixture(tmp_path, name="ds") -> Path:
    dst = tmp_path / name
    shutil.copytree(FIXTURE, dst)
    return dst


def split_fixture(tmp_path, name="ds") -> Path:
    """The fixture with episodes 2 and 3 moved to data/chunk-001/file-000.parquet (and meta/episodes saying so)."""
    ds = copy_fixture(tmp_path, name)
    t = pq.read_table(ds / DATA_FILE)
    late = pc.is_in(t.column("episode_index"), value_set=pa.array([2, 3]))
    pq.write_table(t.filter(pc.invert(late)), ds / DATA_FILE)
    (ds / "data/chunk-001").mkdir()
    pq.write_table(t.filter(late), ds / "data/chunk-001/file-000.parquet")
    meta = ds / "meta/episodes/chunk-000/file-000.parquet"
    e = pq.read_table(meta)
    i = e.schema.get_field_index("data/chunk_index")
    chunk = np.where(np.isin(e.column("episode_index").to_numpy(), [2, 3]), 1, 0).astype(
        e.schema.field(i).type.to_pandas_dtype())
    pq.write_table(e.set_column(i, e.schema.field(i), pa.array(chunk, e.schema.field(i).type)), meta)
    return ds


@pytest.fixture(scope="module")
def tok(tmp_path_factory):
    out = tmp_path_factory.mktemp("tok") / "fast"
    run("fit-bpe", FIXTURE, "--out", out, "--horizon", "8", "--vocab-size", "128", check=0)
    return out


@pytest.fixture(scope="module")
def compat_tok(tmp_path_factory):
    """A compat-mode FAST tokenizer: the kind ``export --format pi-fast`` takes."""
    chunks = np.cumsum(np.random.default_rng(0).normal(size=(300, 8, 3)), axis=1) / 10
    return advtok.fit(np.clip(chunks, -1, 1), scheme="fast", compat="pi-fast", vocab_size=300).save(
        tmp_path_factory.mktemp("compat") / "tok")


# -- outputs that overlap the input ------------------------------------------------------------

def test_fit_bpe_refuses_outputs_that_overlap_the_dataset(tmp_path):
    ds = copy_fixture(tmp_path)
    (tmp_path / "link").symlink_to(ds)
    before = tree(ds)
    cases = [(out, how, extra)
             for out, how in ((ds, "is the input"), (ds / "data", "lies inside"), (ds / "tok", "lies inside"),
                              (ds / "meta" / "x", "lies inside"), (tmp_path, "contains"),
                              (tmp_path / "link", "is the input"), (tmp_path / "link" / "data", "lies inside"))
             for extra in ((), ("--overwrite",))]
    for i, (out, how, extra) in enumerate(cases):
        # The console script for the first case and the last (through a symlink, with --overwrite).
        cli = run if i in (0, len(cases) - 1) else run_here
        refused(cli("fit-bpe", ds, "--out", out, "--horizon", "8", *extra), how, ds)
        assert tree(ds) == before
    assert not (ds / "tok").exists() and not (ds / "meta" / "x").exists()


def test_encode_export_and_report_refuse_outputs_that_overlap_an_input(tmp_path, tok, compat_tok):
    ds = copy_fixture(tmp_path)
    mytok = tmp_path / "tok"
    shutil.copytree(tok, mytok)
    before, tok_before = tree(ds), tree(mytok)
    # The tokenizer read is an input too: --overwrite must not replace it with the dataset.
    refused(run("encode", ds, "--tokenizer", mytok, "--out", mytok, "--overwrite"), "is the input", mytok)
    refused(run_here("encode", ds, "--tokenizer", mytok, "--out", mytok / "enc"), "lies inside", mytok)
    refused(run_here("encode", ds, "--tokenizer", mytok, "--out", ds / "enc"), "lies inside", ds)
    pi = tmp_path / "compat"
    shutil.copytree(compat_tok, pi)
    refused(run("export", "--format", "pi-fast", pi, pi, "--overwrite"), "is the input", pi)
    refused(run_here("export", "--format", "pi-fast", pi, pi / "pi"), "lies inside", pi)
    assert advtok.load(pi).compat == "pi-fast" and sorted(os.listdir(pi)) == sorted(os.listdir(compat_tok))
    refused(run("report", ds, "--tokenizer", mytok, "--html", ds / "r.html"), "--html", "lies inside", ds)
    refused(run_here("report", ds, "--tokenizer", mytok, "--json-out", ds / "meta" / "r.json"), "--json-out",
            "lies inside", ds)
    refused(run_here("report", ds, "--tokenizer", mytok, "--html", mytok / "r.html"), "lies inside", mytok)
    npy = tmp_path / "chunks.npy"
    np.save(npy, np.cumsum(np.random.default_rng(0).normal(size=(64, 4, 2)), axis=1))
    npy_before = npy.read_bytes()
    refused(run_here("report", npy, "--schemes", "bins", "--json-out", npy), "--json-out", "is the input", npy)
    assert npy.read_bytes() == npy_before
    assert tree(ds) == before and tree(mytok) == tok_before


# -- --overwrite replaces only advtok's own output ---------------------------------------------

def test_overwrite_replaces_only_what_advtok_wrote(tmp_path, tok, compat_tok):
    ds = copy_fixture(tmp_path)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    refused(run("fit-bpe", ds, "--out", mine, "--horizon", "8", "--overwrite"), mine, "not an advtok tokenizer folder")
    refused(run_here("encode", ds, "--tokenizer", tok, "--out", mine, "--overwrite"), mine, "not a dataset written by")
    refused(run_here("export", "--format", "pi-fast", compat_tok, mine, "--overwrite"), mine, "not a pi-fast folder")
    assert (mine / "thesis.tex").read_text() == "years of work" and sorted(os.listdir(mine)) == ["thesis.tex"]

    # advtok's own outputs are replaced, each only by its own kind.
    enc, fit = tmp_path / "enc", tmp_path / "fit"
    run_here("encode", ds, "--tokenizer", tok, "--out", enc, check=0)
    run_here("fit-bpe", ds, "--out", fit, "--horizon", "8", check=0)
    run("encode", ds, "--tokenizer", tok, "--out", enc, "--overwrite", check=0)
    run("fit-bpe", ds, "--out", fit, "--horizon", "6", "--overwrite", check=0)
    assert advtok.load(fit).horizon == 6
    refused(run_here("fit-bpe", ds, "--out", enc, "--horizon", "8", "--overwrite"), enc, "not an advtok tokenizer folder")
    assert (enc / "meta" / "advtok.json").is_file() and (enc / DATA_FILE).is_file()

    # Report files: an earlier report is replaced; any other file is not.
    page, notes = tmp_path / "r.html", tmp_path / "notes.html"
    notes.write_text("<p>my notes</p>")
    run_here("report", ds, "--tokenizer", tok, "--html", page, "--json-out", tmp_path / "r.json", check=0)
    run("report", ds, "--tokenizer", tok, "--html", page, "--json-out", tmp_path / "r.json", check=0)
    refused(run("report", ds, "--tokenizer", tok, "--html", notes), notes, "not an advtok report HTML page")
    refused(run_here("report", ds, "--tokenizer", tok, "--json-out", notes), notes, "not an advtok report JSON file")
    assert notes.read_text() == "<p>my notes</p>" and leftovers(tmp_path) == []


def test_export_overwrite_replaces_its_own_export(tmp_path, compat_tok):
    tokdir = compat_tok
    out = tmp_path / "pi"
    run_here("export", "--format", "pi-fast", tokdir, out, check=0)
    assert json.loads((out / "advtok_export.json").read_text())["format"] == "advtok-export"
    refused(run_here("export", "--format", "pi-fast", tokdir, out), out, "--overwrite")
    run("export", "--format", "pi-fast", tokdir, out, "--overwrite", check=0)
    (out / "advtok_export.json").unlink()  # now it looks like any reference processor folder, e.g. one downloaded
    refused(run("export", "--format", "pi-fast", tokdir, out, "--overwrite"), "not a pi-fast folder")
    assert (out / "tokenizer.json").is_file()


# -- bad output paths --------------------------------------------------------------------------

def test_output_paths_that_cannot_be_folders_name_the_path(tmp_path, tok, compat_tok):
    ds = copy_fixture(tmp_path)
    afile = tmp_path / "afile"
    afile.write_text("x")
    for n, args in enumerate((("fit-bpe", ds, "--horizon", "8"), ("encode", ds, "--tokenizer", tok))):
        refused((run if n == 0 else run_here)(*args, "--out", afile), afile, "existing file")
        refused(run_here(*args, "--out", afile, "--overwrite"), afile, "existing file")
        refused(run_here(*args, "--out", afile / "sub"), afile, "is a file, not a folder")
        # A parent that cannot be created (as root, permissions do not stop us: /proc refuses everyone).
        refused((run if n == 1 else run_here)(*args, "--out", "/proc/advtok-nope/out"), "/proc/advtok-nope",
                "cannot be created")
    refused(run_here("export", "--format", "pi-fast", compat_tok, afile), afile, "existing file")
    (tmp_path / "folder").mkdir()
    refused(run("report", ds, "--tokenizer", tok, "--html", tmp_path / "folder"), tmp_path / "folder", "existing folder")
    refused(run_here("report", ds, "--tokenizer", tok, "--html", afile / "r.html"), afile, "is a file, not a folder")
    assert afile.read_text() == "x"


# -- kills and leftovers -----------------------------------------------------------------------

def _complete_tokenizer(path: Path) -> bool:
    try:
        advtok.load(path)
        return True
    except Exception:
        return False


def _complete_dataset(path: Path, files: int) -> bool:
    return (path / "meta" / "advtok.json").is_file() and len(list((path / "data").rglob("*.parquet"))) == files


def _bulk_up(out: Path, files: int = 8000) -> None:
    """Make the old output big, so that removing it takes a while (junk beside its own files)."""
    if not (out / "junk-0").exists():
        for i in range(files):
            (out / f"junk-{i}").touch()


def _kill_loop(cmd, out: Path, complete, rounds: int, cwd: Path, budget: float, before, marks) -> set[str]:
    """Run ``cmd`` and SIGKILL it; after each kill ``out`` must be a complete output.

    Every other run is aimed at the swap: it is watched from its start, none of ``marks`` (files every
    complete output holds) may be missing from ``out`` at any moment, and it is killed the moment another
    folder is at the path. A run that deletes the old output before putting the new one in place is caught
    by the first watch (the old output is made big, so that its removal outlasts many polls), and the kill
    leaves the replaced output's remains behind for the next run to clean up. The other runs are killed
    at a random moment within ``budget`` seconds.
    """
    seen = set()
    rng = random.Random(1)
    for n in range(rounds):
        before(out)
        first = os.stat(out)
        proc = subprocess.Popen([str(ADVTOK), *map(str, cmd)], cwd=cwd, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        whole = True
        if n % 2 == 0:
            deadline = time.monotonic() + 120
            while proc.poll() is None and time.monotonic() < deadline:
                try:
                    st = os.stat(out)
                    whole = all(os.path.exists(out / m) for m in marks)
                except FileNotFoundError:
                    whole = False
                if not whole or st.st_ino != first.st_ino:
                    break
                time.sleep(0.0005)
        else:
            time.sleep(rng.uniform(0, budget))
        proc.send_signal(signal.SIGKILL)
        code = proc.wait()
        seen.add("finished" if code == 0 else "killed")
        assert whole, f"during a run {out} was not a complete output (a file of {marks} was missing)"
        assert complete(out), f"after a kill ({code}) {out} is not a complete output: {leftovers(out.parent)}"
    return seen


# Kills per command, every other one at the swap. The watched kills find a moment without a complete
# output whenever one lasts longer than the poll, so a few rounds suffice (8 + 6 random-time ones did before).
KILL_ROUNDS = 4


def test_killed_overwrite_always_leaves_old_or_new_and_the_next_run_cleans_up(tmp_path, tok):
    ds = copy_fixture(tmp_path)
    fit = tmp_path / "fit"
    run_here("fit-bpe", ds, "--out", fit, "--horizon", "8", "--vocab-size", "128", check=0)
    _bulk_up(fit)
    t0 = time.monotonic()
    run("fit-bpe", ds, "--out", fit, "--horizon", "8", "--vocab-size", "128", "--overwrite", check=0)
    fit_time = time.monotonic() - t0
    # The old output is made big each round: a run that deleted it before putting the new one in place
    # (as fit-bpe once did) is then caught with neither complete.
    seen = _kill_loop(["fit-bpe", ds, "--out", fit, "--horizon", "8", "--vocab-size", "128", "--overwrite"],
                      fit, _complete_tokenizer, KILL_ROUNDS, tmp_path, fit_time * 1.1, _bulk_up,
                      ("manifest.json", "bpe.json"))
    enc = tmp_path / "enc"
    run_here("encode", ds, "--tokenizer", tok, "--out", enc, check=0)
    t0 = time.monotonic()
    run("encode", ds, "--tokenizer", tok, "--out", enc, "--overwrite", check=0)
    enc_time = time.monotonic() - t0
    seen |= _kill_loop(["encode", ds, "--tokenizer", tok, "--out", enc, "--overwrite"], enc,
                       lambda p: _complete_dataset(p, 1), KILL_ROUNDS, tmp_path, enc_time * 1.1, _bulk_up,
                       ("meta/advtok.json", "meta/info.json", DATA_FILE))
    assert "killed" in seen
    # The next run removes every leftover of the killed ones.
    run_here("fit-bpe", ds, "--out", fit, "--horizon", "8", "--vocab-size", "128", "--overwrite", check=0)
    run_here("encode", ds, "--tokenizer", tok, "--out", enc, "--overwrite", check=0)
    assert leftovers(tmp_path) == []


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_leftovers_of_every_kind_are_removed_and_an_orphaned_old_output_restored(tmp_path, tok):
    ds = copy_fixture(tmp_path)
    enc = tmp_path / "enc"
    run_here("encode", ds, "--tokenizer", tok, "--out", enc, check=0)
    good = tree(enc)
    dead = _dead_pid()
    # A kill between the two renames of a replacement (the portable path, and older versions): no enc, only old.
    os.rename(enc, tmp_path / f".enc.advtok-old-{dead}")
    (tmp_path / f".enc.advtok-partial-{dead}").mkdir()
    refused(run("encode", ds, "--tokenizer", tok, "--out", enc), enc, "already exists")  # it is back
    assert tree(enc) == good and leftovers(tmp_path) == []
    # An old folder beside a complete replacement is removed; so is the nested partial older fit-bpe left.
    shutil.copytree(enc, tmp_path / f".enc.advtok-old-{dead}")
    fit = tmp_path / "fit"
    (tmp_path / f"..fit.advtok-partial-{dead}.advtok-partial-{dead}").mkdir()
    (tmp_path / f".fit.advtok-partial-{dead}").mkdir()
    run_here("encode", ds, "--tokenizer", tok, "--out", enc, "--overwrite", check=0)
    run_here("fit-bpe", ds, "--out", fit, "--horizon", "8", check=0)
    assert leftovers(tmp_path) == [] and _complete_dataset(enc, 1)
    # A leftover of a run still going is left alone.
    live = tmp_path / f".fit.advtok-partial-{os.getppid()}"
    live.mkdir()
    run("fit-bpe", ds, "--out", fit, "--horizon", "8", "--overwrite", check=0)
    assert live.is_dir()


def test_portable_replacement_keeps_a_restorable_old_output(tmp_path, monkeypatch):
    """Without renameat2 (other platforms), the old output is moved aside under a name the next run restores."""
    monkeypatch.setattr(atomic, "_renameat2", lambda src, dst, flags: False)
    tok = advtok.fit(np.linspace(-1, 1, 5 * 8 * 2).reshape(5, 8, 2), scheme="bins", bins=16, normalization=None)
    out = tok.save(tmp_path / "t")
    with pytest.raises(OutputError, match="already exists"):
        tok.save(out)
    tok.save(out, overwrite=True)
    assert leftovers(tmp_path) == [] and _complete_tokenizer(out)
    user = tmp_path / "user"
    user.mkdir()
    (user / "f").write_text("keep")
    with pytest.raises(OutputError, match="not an advtok tokenizer folder"):
        tok.save(user, overwrite=True)
    # Something that appears at the path during the run is not clobbered; the finished folder stays for the caller.
    tmp, new = tmp_path / "built", tmp_path / "new"
    tmp.mkdir()
    tok.write_into(tmp)
    new.mkdir()
    (new / "f").write_text("appeared")
    with pytest.raises(OutputError, match="appeared while this run was writing"):
        atomic.commit(tmp, new, kind="tokenizer")
    with pytest.raises(OutputError, match="not an advtok tokenizer folder"):
        atomic.commit(tmp, new, kind="tokenizer", overwrite=True)
    assert (new / "f").read_text() == "appeared" and _complete_tokenizer(tmp)
    (new / "f").unlink()
    atomic.commit(tmp, new, kind="tokenizer")  # an empty folder holds nothing: taken over
    assert _complete_tokenizer(new) and not tmp.exists()


# -- outputs that appear during a run ----------------------------------------------------------

def _stopped(proc, timeout: float = 10.0) -> bool:
    """Whether ``proc`` is stopped (state T in /proc) within ``timeout`` seconds; False if it exited first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{proc.pid}/stat").read_text().rpartition(")")[2].split()[0]
        except OSError:
            return False
        if state in ("T", "t"):
            return True
        if state in ("Z", "X"):
            return False
        time.sleep(0.001)
    return False


# The console script as a terminal starts it, with SIGINT at its default. A command that a shell runs in the
# background without job control (`( pytest ... & )`, some CI runners) starts with SIGINT and SIGQUIT ignored,
# every process below it inherits that, and Python then leaves Ctrl-C ignored, as a background job should. The
# command is exec'd from a bare interpreter that first restores the default, so it keeps the pid.
AS_FROM_A_TERMINAL = [sys.executable, "-S", "-c", "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
                      "os.execv(sys.argv[1], sys.argv[1:])", str(ADVTOK)]


def _stopped_before_commit(cmd, out: Path, cwd: Path, attempts: int = 8):
    """Start ``cmd`` and SIGSTOP it once its hidden partial exists but ``out`` does not; returns the process."""
    for _ in range(attempts):
        proc = subprocess.Popen([*AS_FROM_A_TERMINAL, *map(str, cmd)], cwd=cwd, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        partial = out.parent / f".{out.name}.advtok-partial-{proc.pid}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None and not partial.exists():
            time.sleep(0.001)
        if proc.poll() is None:
            proc.send_signal(signal.SIGSTOP)
            # The signal is only sent here; the process may run on (even commit and exit) until the kernel stops
            # it, so look at the files once it really is stopped.
            if _stopped(proc) and partial.exists() and not os.path.lexists(out):
                return proc
            proc.send_signal(signal.SIGCONT)
        proc.communicate()
        if os.path.lexists(out):
            shutil.rmtree(out)
    pytest.fail("could not hold the run between its start and its commit")


def _signal_state(pid: int) -> dict:
    """What /proc says of a held process's signals and threads (which of them may take a SIGINT)."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    threads = {t.name: (t / "stat").read_text().rpartition(")")[2].split()[0] for t in Path(f"/proc/{pid}/task").iterdir()}
    return {"status": [line for line in status if line.startswith(("Sig", "ShdPnd"))], "threads": threads}


def _many_files(tmp_path) -> Path:
    """The fixture's episodes over 40 files: slow enough to hold the run mid-way."""
    ds = copy_fixture(tmp_path)
    t = pq.read_table(ds / DATA_FILE)
    (ds / DATA_FILE).unlink()
    n = t.num_rows // 40
    e = t.schema.get_field_index("episode_index")
    for i in range(40):
        part = t.slice(i * n, n if i < 39 else t.num_rows - i * n)
        part = part.set_column(e, t.schema.field(e), pa.array(np.full(part.num_rows, i), t.schema.field(e).type))
        pq.write_table(part, ds / f"data/chunk-000/file-{i:03d}.parquet")
    shutil.rmtree(ds / "meta" / "episodes")  # its file references no longer hold
    info = json.loads((ds / "meta/info.json").read_text())
    info["total_episodes"] = 40
    (ds / "meta/info.json").write_text(json.dumps(info))
    return ds


def test_an_output_that_appears_during_a_run_is_never_clobbered(tmp_path, tok):
    ds = _many_files(tmp_path)
    out = tmp_path / "enc"
    for extra in ((), ("--overwrite",)):
        proc = _stopped_before_commit(["encode", ds, "--tokenizer", tok, "--out", out, *extra], out, tmp_path)
        out.mkdir()
        (out / "mine.txt").write_text("created by the user during the run")
        proc.send_signal(signal.SIGCONT)
        _, err = proc.communicate(timeout=300)
        refused((proc.returncode, "", err), out)
        assert sorted(os.listdir(out)) == ["mine.txt"] and leftovers(tmp_path) == []
        shutil.rmtree(out)


def test_two_encodes_to_the_same_out_one_wins_whole(tmp_path, tok):
    ds = _many_files(tmp_path)
    out = tmp_path / "enc"
    first = _stopped_before_commit(["encode", ds, "--tokenizer", tok, "--out", out], out, tmp_path)
    run("encode", ds, "--tokenizer", tok, "--out", out, check=0)  # the second one finishes first
    winner = tree(out)
    first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    refused((first.returncode, "", err), out, "appeared while this run was writing")
    assert tree(out) == winner and _complete_dataset(out, 40) and leftovers(tmp_path) == []


def test_ctrl_c_mid_run_says_so_and_leaves_no_output(tmp_path, tok):
    """SIGINT while encode writes: exit 130, one line saying so, no traceback, no output, no partial."""
    ds = _many_files(tmp_path)
    out = tmp_path / "enc"
    proc = _stopped_before_commit(["encode", ds, "--tokenizer", tok, "--out", out, "--workers", "1"], out, tmp_path)
    held = _signal_state(proc.pid)  # for the message below, should the interrupt go unseen
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGCONT)
    got, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (proc.returncode, err, got[-500:], os.path.lexists(out), held)
    assert "interrupted" in err and "Traceback" not in err, err
    assert not os.path.lexists(out) and leftovers(tmp_path) == []


# -- symlinks and unreadable data inside a dataset ---------------------------------------------

def test_symlinked_folders_and_files_are_followed_and_copied_as_real_files(tmp_path, tok):
    ds = split_fixture(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.move(ds / "data/chunk-001", elsewhere / "chunk-001")
    (ds / "data/chunk-001").symlink_to(elsewhere / "chunk-001")
    (elsewhere / "videos/observation.images.top/chunk-000").mkdir(parents=True)
    (elsewhere / "videos/observation.images.top/chunk-000/file-000.mp4").write_bytes(b"\x00video bytes")
    (ds / "videos").symlink_to(elsewhere / "videos")
    shutil.move(ds / "meta/stats.json", elsewhere / "stats.json")
    (ds / "meta/stats.json").symlink_to(elsewhere / "stats.json")
    before = tree(ds)

    fit = tmp_path / "fit"
    code, out, err = run_here("fit-bpe", ds, "--out", fit, "--horizon", "8", "--json", check=0)
    assert json.loads(out)["frames"] == 600 and json.loads(out)["episodes"] == 4
    enc = tmp_path / "enc"
    run("encode", ds, "--tokenizer", fit, "--out", enc, check=0)
    info = json.loads((enc / "meta/info.json").read_text())
    assert info["total_frames"] == 600 and info["total_episodes"] == 4
    assert json.loads((enc / "meta/advtok.json").read_text())["warnings"] == []
    for rel in ("data/chunk-001/file-000.parquet", "videos/observation.images.top/chunk-000/file-000.mp4",
                "meta/stats.json"):
        p = enc / rel
        assert p.is_file() and not any(q.is_symlink() for q in (p, *p.parents)), rel  # a real copy
    assert (enc / "videos/observation.images.top/chunk-000/file-000.mp4").read_bytes() == b"\x00video bytes"
    assert pq.read_metadata(enc / "data/chunk-001/file-000.parquet").num_rows + \
        pq.read_metadata(enc / DATA_FILE).num_rows == 600
    assert tree(ds) == before
    # What the links lead to is an input too.
    for target in (elsewhere / "chunk-001", elsewhere / "videos"):
        refused(run_here("encode", ds, "--tokenizer", fit, "--out", target / "enc"), "lies inside", target)


def test_cycles_dangling_links_and_listed_but_missing_files_are_errors(tmp_path, tok):
    ds = split_fixture(tmp_path)
    (ds / "data/chunk-000/loop").symlink_to(ds / "data")
    refused(run("fit-bpe", ds, "--out", tmp_path / "t1", "--horizon", "8"), "loop", "cycle")
    (ds / "data/chunk-000/loop").unlink()
    (ds / "data/chunk-000/self").symlink_to(ds / "data/chunk-000/self")
    refused(run_here("encode", ds, "--tokenizer", tok, "--out", tmp_path / "e1"), "self", "cycle")
    (ds / "data/chunk-000/self").unlink()
    victim = ds / "data/chunk-001/file-000.parquet"
    victim.unlink()
    victim.symlink_to(tmp_path / "gone.parquet")
    refused(run_here("encode", ds, "--tokenizer", tok, "--out", tmp_path / "e2"), victim, "does not exist")
    refused(run_here("fit-bpe", ds, "--out", tmp_path / "t2", "--horizon", "8"), victim, "does not exist")
    victim.unlink()  # gone, while meta/episodes still lists it: not a silent shrink to two episodes
    refused(run_here("encode", ds, "--tokenizer", tok, "--out", tmp_path / "e3"), "data/chunk-001/file-000.parquet",
            "missing")
    (ds / "videos").symlink_to(tmp_path / "no-videos")
    refused(run("encode", ds, "--tokenizer", tok, "--out", tmp_path / "e4"), ds / "videos", "does not exist")
    assert not any((tmp_path / n).exists() for n in ("t1", "t2", "e1", "e2", "e3", "e4"))


def test_a_counted_data_file_that_cannot_be_read_is_an_error(tmp_path, tok):
    ds = split_fixture(tmp_path)
    victim = ds / "data/chunk-001/file-000.parquet"
    raw = victim.read_bytes()
    for n, broken in enumerate((raw[: len(raw) // 2], b"not parquet at all" * 20)):
        victim.write_bytes(broken)
        refused((run if n == 0 else run_here)("encode", ds, "--tokenizer", tok, "--out", tmp_path / "enc"), victim,
                "restore")
        refused(run_here("fit-bpe", ds, "--out", tmp_path / "fit", "--horizon", "8"), victim, "restore")
    assert not (tmp_path / "enc").exists() and not (tmp_path / "fit").exists()
