"""Entry point of the ``advtok`` console script.

Each command lives in a small module that parses arguments, calls one library
function and renders the result. Library errors become one red line and exit 1.
"""

from __future__ import annotations

import sys

import typer
from rich.console import Console

from advtok.errors import AdvtokError

app = typer.Typer(
    name="advtok",
    help="Action tokenizers for VLA models: bins, fast, vla0 and textual-fast.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
err_console = Console(stderr=True)


def _register() -> None:
    # One module per area keeps each command next to the options it owns.
    from advtok.cli import cmd_core, cmd_datasets, cmd_report, cmd_export

    for module in (cmd_core, cmd_datasets, cmd_report, cmd_export):
        module.register(app)


_register()


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; user errors print one line and return exit code 1."""
    try:
        # With standalone_mode=False click returns (not raises) the code of a typer.Exit.
        rc = app(args=argv, standalone_mode=False)
    except AdvtokError as exc:
        err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err_console.print("[bold red]interrupted[/]: no output was left behind")
        return 130
    except Exception as exc:  # click usage errors carry their own exit code
        import click

        if isinstance(exc, click.exceptions.Exit):
            return exc.exit_code
        if isinstance(exc, click.ClickException):
            exc.show()
            return exc.exit_code
        if isinstance(exc, click.exceptions.Abort):
            return 1
        raise
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
