"""The ``advtok`` command line: a thin typer + rich layer over the library."""
