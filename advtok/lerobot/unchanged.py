"""How the files ``encode`` does not rewrite (videos, most of ``meta/``) reach the output: ``--unchanged``.

- ``copy`` (the default): a byte copy, done by the kernel (``shutil.copyfile`` uses
  ``sendfile``), so the output owes the source nothing;
- ``hardlink``: the output's name is a second name of the source's file; nothing is
  copied, but editing the file through either name edits both. Source and output
  must lie on one filesystem; if they do not, the command fails before any work
  rather than quietly copying what may be terabytes;
- ``symlink``: an absolute link to the source's resolved file; nothing is copied,
  and the output breaks when the source moves or is deleted.

Files ``encode`` writes (data parquet files, ``meta/info.json``, ``meta/advtok.json``,
the tokenizer copy) are always new files, whatever the mode.

>>> check_mode("copy")
'copy'
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

from advtok.errors import DatasetError

MODES = ("copy", "hardlink", "symlink")


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise DatasetError(f"--unchanged {mode!r} is not known; expected one of {', '.join(MODES)}.")
    return mode


def _existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_target(mode: str, source: Path, out: Path) -> None:
    """Before any work: a hard link from ``source`` into ``out`` must be possible (one filesystem)."""
    if check_mode(mode) != "hardlink":
        return
    if os.stat(source).st_dev != os.stat(_existing(out.parent)).st_dev:
        raise DatasetError(f"--unchanged hardlink: {source} and {out} lie on different filesystems, where hard "
                           "links cannot reach; put --out on the source's filesystem, or pass --unchanged symlink "
                           "(links to the source) or copy.")


def place(src: Path, dst: Path, mode: str) -> None:
    """Put the unchanged file ``src`` at ``dst`` (whose folder exists) as ``mode`` says."""
    if mode == "copy":
        shutil.copyfile(src, dst)
        return
    if mode == "symlink":
        os.symlink(os.path.realpath(src), dst)
        return
    try:
        os.link(os.path.realpath(src), dst)
    except OSError as exc:
        if exc.errno in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
            raise DatasetError(f"--unchanged hardlink: {src} cannot be hard-linked to {dst} ({exc.strerror}); "
                               "pass --unchanged symlink or copy.") from None
        raise
