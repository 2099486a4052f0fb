"""Entry point of the ``advtok`` console script.

Each command lives in a small module that parses arguments, calls one library
function and renders the result. What a user can get wrong never ends in a
traceback:

- usage errors (a missing or unknown option, a bad value, an unknown command)
  print click's message with the usage line and exit 2;
- library errors (``AdvtokError``) print one red line and exit 1;
- OS errors (permission denied, not a folder, disk full, ...) print one red
  line naming the path and what to do, and exit 1.
"""

from __future__ import annotations

import errno
import os
import sys

import typer
from rich.console import Console
from rich.text import Text

from advtok.cli.cmd_datasets import encode, fit_bpe
from advtok.cli.cmd_export import export
from advtok.cli.cmd_report import report
from advtok.errors import AdvtokError

app = typer.Typer(
    name="advtok",
    help="Action tokenizers for VLA models: bins, fast, vla0 and textual-fast.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)
INTERRUPTED = 130  # the shell convention for SIGINT, and what typer returns for a KeyboardInterrupt

# One module per area keeps each command next to the options it owns; --help lists them in this order.
for name, command in (("fit-bpe", fit_bpe), ("encode", encode), ("report", report), ("export", export)):
    app.command(name)(command)

# What to do about an OS error, by errno; the path comes first in the message.
_OS_ADVICE = {
    errno.EACCES: "permission denied; choose a location you may write to (or read, for an input), or fix its permissions",
    errno.EPERM: "operation not permitted; choose another location",
    errno.ENOTDIR: "part of this path is a file, not a folder; choose a path whose parents are folders",
    errno.EISDIR: "this is a folder, but a file was expected; name a file",
    errno.ENOENT: "no such file or folder; check the path",
    errno.ENOSPC: "no space left on the device; free some space or write to another disk",
    errno.EDQUOT: "disk quota exceeded; free some space or write to another disk",
    errno.EROFS: "the file system is read-only; write somewhere else",
    errno.EEXIST: "already exists; choose another path",
    errno.ENAMETOOLONG: "the name is too long; choose a shorter path",
    errno.EXDEV: "cannot move across file systems; keep the output on one disk",
}


def os_error_line(exc: OSError) -> str:
    """One line for an OS error: the path(s), what went wrong and what to do.

    >>> os_error_line(PermissionError(13, "Permission denied", "/data/out"))
    '/data/out: permission denied; choose a location you may write to (or read, for an input), or fix its permissions'
    """
    paths = " -> ".join(str(p) for p in (exc.filename, exc.filename2) if p is not None)
    code = exc.errno
    if code == errno.EEXIST and exc.filename is not None and not os.path.isdir(exc.filename):
        code = errno.ENOTDIR  # makedirs met a file where a parent folder should be
    advice = _OS_ADVICE.get(code)
    if advice is None:
        advice = f"{exc.strerror or exc}; check the path and try again"
    return f"{paths}: {advice}" if paths else f"{advice} ({type(exc).__name__})"


def _show_usage_error(exc: typer.TyperException, argv: list[str]) -> None:
    """Click's own rendering: the usage line, the help hint and the one-line message."""
    message = getattr(exc, "message", "")
    if "unexpected extra argument" in str(message) and "--json" in argv:
        # `report --json FILE` used to write FILE; --json is now a flag on every command.
        exc.message = f"{message}. --json prints JSON on stdout; to write it to a file, use --json-out FILE."
    show = getattr(exc, "show", None)
    if show is not None:
        show()
    else:  # pragma: no cover - a TyperException that is not a click one
        err_console.print(f"error: {exc.format_message()}", highlight=False, markup=False, soft_wrap=True)


def _red_line(text: str) -> None:
    # A Text, not markup: messages quote user values, which may hold brackets.
    err_console.print(Text.assemble(("error:", "bold red"), " ", text), highlight=False, soft_wrap=True)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI and return its exit code: 0 done, 1 a data, library or OS error, 2 a usage error."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        # With standalone_mode=False click returns (not raises) the code of a typer.Exit, and
        # leaves usage errors to us: typer ships its own click copy, whose exceptions derive
        # from typer.TyperException, not from the standalone click package's.
        rc = app(args=args, standalone_mode=False)
    except AdvtokError as exc:
        _red_line(str(exc))
        return 1
    except typer.TyperException as exc:
        _show_usage_error(exc, args)
        return int(getattr(exc, "exit_code", 2))
    except typer.Abort:
        err_console.print("aborted")
        return 1
    except KeyboardInterrupt:  # one that arrives outside the command, while typer sets up
        rc = INTERRUPTED
    except OSError as exc:
        _red_line(os_error_line(exc))
        return 1
    if rc == INTERRUPTED:  # typer turns Ctrl-C inside a command into Exit(130) and returns its code
        _red_line("interrupted; no output was left behind (the partial output was removed)")
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
