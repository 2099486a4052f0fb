"""Directories that appear whole or not at all."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path

from advtok.errors import ArtifactError


PARTIAL_MARK = ".advtok-partial-"


def partial_dir(path) -> Path:
    """The hidden folder where ``path`` is built by this process: ``.NAME.advtok-partial-PID`` beside it.

    Partial folders of earlier runs that were killed (their process is gone) are removed first; a
    folder of a run still going is left alone. The returned folder does not exist yet.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for p in path.parent.glob(f".{path.name}{PARTIAL_MARK}*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or not _alive(pid):
            shutil.rmtree(p, ignore_errors=True)
    return path.parent / f".{path.name}{PARTIAL_MARK}{os.getpid()}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def new_directory(path, overwrite: bool = False):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` in one rename.

    An exception (or an interrupt) removes the temporary folder and leaves
    ``path`` as it was; a run killed outright leaves a hidden partial folder,
    which the next run for the same path removes.

    >>> import tempfile, pathlib
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> with new_directory(root / "out") as tmp:
    ...     _ = (tmp / "a.txt").write_text("hi")
    >>> sorted(p.name for p in (root / "out").iterdir())
    ['a.txt']
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise ArtifactError(f"{path} already exists; choose a new path or pass overwrite=True")
    tmp = partial_dir(path)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
