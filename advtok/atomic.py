"""Outputs that appear whole or not at all, never inside their input, replacing only advtok's own.

Every command that writes goes through here: ``prepare`` checks the request
before any work (the output is not a source, not inside one and does not
contain one; an existing output is replaced only with ``overwrite`` and only
when advtok wrote it, recognized by its marker), and ``new_directory`` /
``write_file`` build the output in a hidden partial beside it and put it in
place at the end:

- a new output is renamed into place with a no-replace rename, so something
  that appeared at the path during the run is never clobbered (the run fails
  and leaves it alone);
- a replacement is an atomic exchange of the new and the old (Linux
  ``renameat2(RENAME_EXCHANGE)``), so at every moment the path holds the old
  or the new output, complete; elsewhere the old one is first renamed to
  ``.NAME.advtok-old-PID``, which the next run puts back if it finds no NAME.

Every run for a path first removes the leftovers of killed runs (partial and
old folders of processes that are gone) and restores an orphaned old output.

An object store (``s3://``, see ``advtok.fs``) has no rename, so a folder output
there is written in place: first an object ``.advtok-partial`` naming the
writer (host and pid), then the files, with the kind's ``finish`` file (a
dataset's ``meta/info.json``, a tokenizer's ``manifest.json``) last, then the
partial object is deleted. Until the finish file is there, nothing at the
path looks finished. A later run takes over an unfinished output whose writer
is gone (on another host: only with ``overwrite``, since its pid cannot be
checked); ``overwrite`` of a finished one first deletes its finish file, so a
run that dies midway leaves an unfinished output, never a mix that looks whole.
Intermediate files of a run (encode's token files, ``.advtok-scratch/``) lie
inside the unfinished output too, so every machine of a cluster reaches them;
they are deleted before the finish file, and a takeover deletes them with the rest.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import re
import shutil
import sys
from collections.abc import Iterable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from advtok import fs
from advtok.errors import OutputError, StoreError


PARTIAL_MARK = ".advtok-partial-"
OLD_MARK = ".advtok-old-"
PARTIAL_OBJECT = ".advtok-partial"  # in an object store: inside the output while it is being written


@dataclass(frozen=True)
class Kind:
    """What advtok writes at an output path, and how to recognize one it wrote."""

    name: str  # for messages: "an advtok tokenizer folder"
    folder: bool
    marker: str | None = None  # folder kinds: the file inside that says advtok wrote it
    format: str | None = None  # ... and the value of its "format" key (None: any JSON object)
    text: str | None = None  # file kinds: a string that advtok's files of this kind hold
    finish: str | None = None  # folder kinds: the file written last, whose presence means finished


KINDS = {
    "tokenizer": Kind("an advtok tokenizer folder", True, "manifest.json", "advtok-tokenizer", finish="manifest.json"),
    "dataset": Kind("a dataset written by advtok encode", True, "meta/advtok.json", finish="meta/info.json"),
    "pi-fast": Kind("a pi-fast folder written by advtok export", True, "advtok_export.json", "advtok-export"),
    "report-json": Kind("an advtok report JSON file", False, text='"advtok_report"'),
    "report-html": Kind("an advtok report HTML page", False, text='<meta name="generator" content="advtok report">'),
}


def _at(option: str, path) -> str:
    """How a message names the output: ``--out PATH`` for a command's option, else the path."""
    return f"{option} {path}" if option else str(path)


def _refusal(why: str, out, option: str, k: Kind) -> OutputError:
    """The error for an existing ``out`` that this run may not replace, by reason (local and object store alike)."""
    return OutputError(f"{_at(option, out)} " + {
        "file": "is an existing file; a folder is to be written there. Choose another path.",
        "folder": "is an existing folder; a file is to be written there. Choose another path.",
        "exists": "already exists; choose a new path or pass --overwrite (overwrite=True) to replace it.",
        "foreign": f"exists and is not {k.name}; advtok replaces only what it wrote itself. Move it away or choose "
                   "another path.",
    }[why])


def _real(path):
    """The absolute path with every symlink resolved (also through parts that do not exist yet); a URI
    becomes its ``advtok.fs.ObjectPath`` (bucket and prefix, compared as they are)."""
    path = fs.resolve(path)
    if not fs.is_local(path):
        return path
    return Path(os.path.realpath(os.path.expanduser(os.fspath(path))))


def check_disjoint(out, sources: Iterable, option: str = "") -> Path:
    """Refuse an output that is a source, lies inside one, or contains one; returns its real path.

    Paths are compared after resolving symlinks, so a link to the source is
    the source.

    >>> check_disjoint("/tmp/a/b", ["/tmp/c"]).name
    'b'
    >>> try:
    ...     check_disjoint("/tmp/a/b", ["/tmp/a"])
    ... except OutputError as exc:
    ...     print(str(exc)[:30])
    /tmp/a/b lies inside the input
    """
    real = _real(out)
    for source in sources:
        if source is None:
            continue
        src = _real(source)
        if type(src) is not type(real) or getattr(src, "scheme", None) != getattr(real, "scheme", None):
            continue  # one on this machine, one in an object store (or two stores): they cannot overlap
        if real == src or src in real.parents:
            how = "is" if real == src else "lies inside"
        elif real in src.parents:
            how = "contains"
        else:
            continue
        raise OutputError(
            f"{_at(option, out)} {how} the input {src}; writing there could destroy or change the input. "
            f"Choose an output outside it."
        )
    return real


def owned(path, kind: str) -> bool:
    """True when ``path`` holds an output of ``kind`` that advtok wrote."""
    k = KINDS[kind]
    path = fs.resolve(path)
    try:
        if not k.folder:
            if not path.is_file():
                return False
            with fs.open_input(path) as fh:  # the marker is near the start: 64 KiB are enough
                return k.text in fh.read(1 << 16).decode("utf-8", "replace")
        if not path.is_dir():
            return False
        doc = json.loads((path / k.marker).read_text(encoding="utf-8"))
    except StoreError:  # the store refused to answer: that is not "someone else's output"
        raise
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and (k.format is None or doc.get("format") == k.format)


def _empty_dir(path: Path) -> bool:
    try:
        return path.is_dir() and not path.is_symlink() and not any(os.scandir(path))
    except OSError:
        return False


def prepare(out, *, kind: str, overwrite: bool = False, sources: Iterable = (), option: str = "") -> Path:
    """Check an output path before any work is done; returns its real path.

    Refuses (``OutputError``, naming the path) an output that overlaps a
    source, whose parent is a file or cannot be created or written, that
    names a file where a folder goes (or the reverse), or that exists and is
    not to be replaced: without ``overwrite``, or not written by advtok.
    An empty folder holds nothing and is taken over. Leftovers of killed runs
    for this path are cleaned up (see ``clean_leftovers``).
    """
    real = check_disjoint(out, sources, option)
    if fs.is_local(real):
        _usable_parent(real.parent, out, option)
        clean_leftovers(real)
    _state(real, out, KINDS[kind], kind, overwrite, option)
    return real


def _usable_parent(parent: Path, out, option: str) -> None:
    for p in (parent, *parent.parents):  # the nearest part that exists must be a folder
        if os.path.lexists(p):
            if not p.is_dir():
                raise OutputError(f"{_at(option, out)}: {p} is a file, not a folder; choose a path in a folder.")
            break
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(
            f"{_at(option, out)}: its folder {parent} cannot be created ({exc.strerror or exc}); "
            f"choose a path in a folder you can write to."
        ) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(
            f"{_at(option, out)}: its folder {parent} is not writable; choose a path in a folder you can write to."
        )


def _state(real, out, k: Kind, kind: str, overwrite: bool, option: str) -> str:
    """What is at an output: "new" (nothing, or an empty folder), "unfinished" (in an object store, a dead
    run's) or "finished" (advtok's own, to be replaced).

    Refuses a file where a folder goes (or the reverse), an existing folder without ``overwrite``, what
    advtok did not write, and in an object store an unfinished output whose writer may still be running:
    alive on this host, or on another host unless ``overwrite`` says it is gone.
    """
    local = fs.is_local(real)
    if not (os.path.lexists(real) if local else real.exists()):  # a missing bucket is a StoreError here
        return "new"
    if k.folder != real.is_dir():
        raise _refusal("file" if k.folder else "folder", out, option, k)
    # An empty folder holds nothing (a store keeps one when its last object goes).
    if k.folder and (_empty_dir(real) if local else not fs.walk(real)):
        return "new"
    writer = _writer_of(real) if k.folder and not local else None
    if writer is not None and not (real / k.finish).is_file():
        me = fs.writer_id()
        host, pid = writer.get("host"), writer.get("pid")
        if host == me["host"] and isinstance(pid, int) and pid != me["pid"] and _alive(pid):
            raise OutputError(f"{_at(option, out)} is being written by another advtok run (pid {pid}); wait for it "
                              "to finish, or choose another path.")
        if host != me["host"] and not overwrite:
            raise OutputError(f"{_at(option, out)} holds an unfinished output of an advtok run on host {host} "
                              f"(pid {pid}), which cannot be checked from here; if that run is gone, pass --overwrite "
                              "(overwrite=True) to replace it, or choose another path.")
        return "unfinished"
    if k.folder and not overwrite:
        raise _refusal("exists", out, option, k)
    if not owned(real, kind):
        raise _refusal("foreign", out, option, k)
    return "finished"


# -- leftovers ---------------------------------------------------------------------------------

def _leftover_parts(name: str, entry: str):
    """(kind, pids) of a hidden leftover of output ``name``, or None.

    ``.NAME.advtok-partial-PID`` and ``.NAME.advtok-old-PID``, plus the nested
    ``..NAME.advtok-partial-P.advtok-partial-P`` that older versions of
    fit-bpe left behind.
    """
    m = re.fullmatch(r"\.(\.?)" + re.escape(name) + r"((?:\.advtok-(?:partial|old)-\d+)+)", entry)
    if m is None:
        return None
    parts = re.findall(r"\.advtok-(partial|old)-(\d+)", m.group(2))
    top_old = not m.group(1) and len(parts) == 1 and parts[0][0] == "old"
    return ("old" if top_old else "partial"), [int(pid) for _, pid in parts]


def clean_leftovers(path) -> None:
    """Remove what killed runs left beside ``path``; put an orphaned old output back.

    A partial folder of a process that is gone is removed. An old output
    (moved aside during a replacement) is renamed back to ``path`` when
    nothing is there, and removed when the replacement is in place. Leftovers
    of runs still going are left alone.
    """
    path = Path(path)
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return
    for entry in entries:
        parsed = _leftover_parts(path.name, entry.name)
        if parsed is None:
            continue
        what, pids = parsed
        if any(pid != os.getpid() and _alive(pid) for pid in pids):
            continue
        leftover = Path(entry.path)
        if what == "old" and not os.path.lexists(path):
            try:
                _rename_noreplace(leftover, path)
                continue
            except OSError:
                pass
        _remove(leftover)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass


def _partial(out: Path) -> Path:
    """The hidden partial where ``out`` is built by this process: ``.NAME.advtok-partial-PID`` beside it."""
    return out.parent / f".{out.name}{PARTIAL_MARK}{os.getpid()}"


# -- renames -----------------------------------------------------------------------------------

_RENAME_NOREPLACE, _RENAME_EXCHANGE = 1, 2
_AT_FDCWD = -100
_renameat2_fn = None


def _renameat2(src: Path, dst: Path, flags: int) -> bool:
    """Linux renameat2; False where the C library or the file system lacks it (the caller falls back)."""
    global _renameat2_fn
    if not sys.platform.startswith("linux"):
        return False
    if _renameat2_fn is None:
        try:
            fn = ctypes.CDLL(None, use_errno=True).renameat2
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
            fn.restype = ctypes.c_int
        except (OSError, AttributeError):  # glibc < 2.28, or another libc
            fn = False
        _renameat2_fn = fn
    if _renameat2_fn is False:
        return False
    if _renameat2_fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(dst))


_TAKEN = (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR)


def _rename_noreplace(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``; ``FileExistsError`` if anything is at ``dst`` (an empty folder may be taken over)."""
    try:
        if _renameat2(src, dst, _RENAME_NOREPLACE):
            return
        if src.is_dir():
            # os.rename refuses a file or a non-empty folder at dst; only an empty folder is replaced.
            os.rename(src, dst)
        else:
            os.link(src, dst)  # a link never replaces
            os.unlink(src)
    except OSError as exc:
        if exc.errno in _TAKEN:
            raise FileExistsError(errno.EEXIST, "exists", str(dst)) from None
        raise


def _taken(out, option: str) -> OutputError:
    return OutputError(
        f"{_at(option, out)} appeared while this run was writing; it was left alone and nothing was written. "
        "Run again with another path (or with --overwrite, if it is advtok's own output)."
    )


def commit(tmp: Path, out: Path, *, kind: str, overwrite: bool = False, option: str = "") -> None:
    """Put the finished ``tmp`` at ``out``: a no-replace rename, or with ``overwrite`` an atomic swap.

    Something at ``out`` is replaced only with ``overwrite`` and only if it is
    advtok's own output of ``kind``; otherwise ``OutputError``, and ``tmp``
    stays for the caller to remove.
    """
    for _ in range(3):
        try:
            _rename_noreplace(tmp, out)
            return
        except FileExistsError:
            pass
        if _empty_dir(out):  # an empty folder holds nothing: take it over
            try:
                os.rmdir(out)
            except OSError:
                pass
            continue
        if not overwrite or not owned(out, kind):
            raise _taken(out, option) if not overwrite else OutputError(
                f"{_at(option, out)} is not {KINDS[kind].name} (anymore); advtok replaces only what it wrote itself, "
                "so it was left alone and nothing was written.")
        _swap(tmp, out, kind, option)
        return
    raise _taken(out, option)


def _swap(tmp: Path, out: Path, kind: str, option: str) -> None:
    """Replace advtok's own output at ``out`` with ``tmp``; at no moment is neither complete."""
    if _renameat2(tmp, out, _RENAME_EXCHANGE):
        # ``tmp`` now holds what was at ``out``. If that was something else (it took the place of the output
        # between the check and the swap), swap back and leave it alone.
        if not owned(tmp, kind):
            try:
                _renameat2(tmp, out, _RENAME_EXCHANGE)
            except OSError:
                kept = out.parent / f"{out.name}.kept-{os.getpid()}"  # not a leftover name: never removed
                os.rename(tmp, kept)
                raise OutputError(f"{_at(option, out)} was replaced while this run was writing; what was there "
                                  f"is kept at {kept}") from None
            raise _taken(out, option)
        _remove(tmp)
        return
    # Portable: move the old output aside under a name the next run recognizes, then put the new one in place.
    old = out.parent / f".{out.name}{OLD_MARK}{os.getpid()}"
    os.rename(out, old)
    if not owned(old, kind):
        os.rename(old, out)
        raise _taken(out, option)
    try:
        _rename_noreplace(tmp, out)
    except FileExistsError:
        raise OutputError(
            f"{_at(option, out)} appeared while this run was replacing it; it was left alone, and the previous output "
            f"is at {old}."
        ) from None
    _remove(old)


# -- outputs in an object store (no rename: written in place, finished by the last file) ------------

def _writer_of(real) -> dict | None:
    """The writer recorded in an unfinished output in an object store, or None when it is not unfinished."""
    partial = real / PARTIAL_OBJECT
    if not partial.is_file():
        return None
    try:
        doc = json.loads(partial.read_text())
    except ValueError:
        doc = None
    return doc if isinstance(doc, dict) else {}


@contextmanager
def _remote_directory(out, k: Kind, kind: str, overwrite: bool, option: str):
    """Yield the output folder itself; the caller writes ``k.finish`` last (see the module's docstring)."""
    if k.finish is None:
        raise OutputError(f"{_at(option, out)}: {k.name} cannot be written to an object store yet; write it to a "
                          "local folder and copy it up.")
    state = _state(out, out, k, kind, overwrite, option)
    partial = out / PARTIAL_OBJECT
    partial.write_text(json.dumps(fs.writer_id()) + "\n")  # first: from here on the folder is unfinished
    if state != "new":
        (out / k.finish).unlink(missing_ok=True)  # the old output stops looking finished before anything goes
        _remove_all_but(out, partial)
    try:
        yield out
    except BaseException:
        _remove_all_but(out, partial)
        partial.unlink(missing_ok=True)
        raise
    if not (out / k.finish).is_file():  # a caller that never wrote it made no finished output
        raise OutputError(f"{_at(option, out)}: {k.finish} was not written, so the output is not finished")
    partial.unlink(missing_ok=True)


def _remove_all_but(folder, keep) -> None:
    """Everything under ``folder`` but ``keep``: a dead run's files, encode's token files among them, and the
    folders whole, so no marker object of an emptied folder (``.advtok-scratch/`` say) stays behind."""
    for child in folder.iterdir():
        if child == keep:
            continue
        if child.is_dir():
            fs.remove_tree(child)
        else:
            child.unlink(missing_ok=True)


# -- the two shapes of output ------------------------------------------------------------------

@contextmanager
def new_directory(path, overwrite: bool = False, *, kind: str = "tokenizer", sources: Iterable = (),
                  option: str = ""):
    """Yield a hidden partial folder beside ``path``; on success it is put at ``path`` atomically.

    In an object store it yields the output folder itself, marked unfinished
    until the end; the caller writes the kind's ``finish`` file last.

    ``path`` is checked first (``prepare``). An exception (or an interrupt)
    removes the partial and leaves ``path`` as it was; a run killed outright
    leaves a hidden partial, which the next run for the same path removes.

    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> with new_directory(root / "out") as tmp:
    ...     _ = (tmp / "a.txt").write_text("hi")
    >>> sorted(p.name for p in (root / "out").iterdir())
    ['a.txt']
    """
    out = check_disjoint(path, sources, option)
    if not fs.is_local(out):
        with _remote_directory(out, KINDS[kind], kind, overwrite, option) as folder:
            yield folder
        return
    out = prepare(path, kind=kind, overwrite=overwrite, sources=sources, option=option)
    tmp = _partial(out)
    try:  # the partial is removed even when an interrupt comes just after it was made
        try:
            tmp.mkdir()
        except OSError as exc:
            raise OutputError(f"{_at(option, path)}: cannot create {tmp} ({exc.strerror or exc}); "
                              "choose a folder you can write to.") from None
        yield tmp
        commit(tmp, out, kind=kind, overwrite=overwrite, option=option)
    finally:
        _remove(tmp)


def write_file(path, data: str | bytes, *, kind: str, sources: Iterable = (), option: str = "") -> Path:
    """Write one file atomically; an existing file is replaced only if advtok wrote it (of ``kind``).

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "r.json"
    >>> write_file(p, '{"advtok_report": 1}', kind="report-json").read_text()
    '{"advtok_report": 1}'
    """
    out = prepare(path, kind=kind, overwrite=True, sources=sources, option=option)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    if not fs.is_local(out):  # one object is written whole or not at all
        out.write_bytes(raw)
        return out
    tmp = _partial(out)
    try:
        try:
            with open(tmp, "wb") as fh:
                fh.write(raw)
        except OSError as exc:
            raise OutputError(f"{_at(option, path)}: cannot write {tmp} ({exc.strerror or exc}); "
                              "choose a folder you can write to, with space left.") from None
        commit(tmp, out, kind=kind, overwrite=True, option=option)
    finally:
        _remove(tmp)
    return out
