"""How the files ``encode`` does not rewrite (videos, most of ``meta/``) reach the output: ``--unchanged``.

- ``copy`` (the default): a byte copy, done by the kernel (``shutil.copyfile`` uses
  ``sendfile``), so the output owes the source nothing; within one object store
  (``s3://``) the server copies (CopyObject) and no bytes pass through this machine;
- ``hardlink``: the output's name is a second name of the source's file; nothing is
  copied, but editing the file through either name edits both. Source and output
  must lie on one filesystem; if they do not, the command fails before any work
  rather than quietly copying what may be terabytes;
- ``symlink``: an absolute link to the source's resolved file; nothing is copied,
  and the output breaks when the source moves or is deleted.

Links need a local source and a local output; with an object store on either side they are refused.

Files ``encode`` writes (data parquet files, ``meta/info.json``, ``meta/advtok.json``,
the tokenizer copy) are always new files, whatever the mode.

>>> check_mode("copy")
'copy'
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from advtok import fs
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
    """Before any work: a link from ``source`` into ``out`` must be possible (both local; a hard link: one
    filesystem). An object store has no links: its files are copied by the server."""
    check_mode(mode)
    if mode != "copy":
        for where in (source, out):
            if not fs.is_local(where):
                raise DatasetError(f"--unchanged {mode}: {where} is in an object store, which has no links; pass "
                                   "--unchanged copy (within one store the copy is done by the server, and no bytes "
                                   "pass through this machine).")
    if mode != "hardlink":
        return
    if os.stat(source).st_dev != os.stat(_existing(out.parent)).st_dev:
        raise DatasetError(f"--unchanged hardlink: {source} and {out} lie on different filesystems, where hard "
                           "links cannot reach; put --out on the source's filesystem, or pass --unchanged symlink "
                           "(links to the source) or copy.")


def place(src: Path, dst: Path, mode: str) -> None:
    """Put the unchanged file ``src`` at ``dst`` (whose folder exists) as ``mode`` says."""
    if mode == "copy":
        fs.copy(src, dst)  # the kernel's copy locally, the server's within one object store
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
