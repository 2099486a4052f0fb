"""Modules of numba-compiled loops, imported when first used.

Importing numba costs about a quarter of a second per process, and a run that
takes the C path (``advtok/_native.c``) or uses no compiled loop never needs it.
``compiled("advtok._kernels")`` is None when numba is not installed. Otherwise
it stands for the module: its attributes are the module's, and it is false
when the module turns out not to import (a numba that does not fit this numpy,
say), so callers test it with ``if kernels:`` and fall back as before.
"""

from __future__ import annotations

import importlib
import importlib.util
from functools import lru_cache


class _Deferred:
    __slots__ = ("_name", "_module", "_failed")

    def __init__(self, name: str):
        self._name, self._module, self._failed = name, None, False

    def _load(self):
        if self._module is None and not self._failed:
            try:
                self._module = importlib.import_module(self._name)
            except ImportError:
                self._failed = True
        return self._module

    def __bool__(self) -> bool:
        return self._load() is not None

    def __getattr__(self, attr: str):
        module = self._load()
        if module is None:
            raise AttributeError(f"{self._name} could not be imported, so it has no {attr!r}")
        return getattr(module, attr)

    def __repr__(self) -> str:
        return f"<deferred {self._name}{' (imported)' if self._module else ''}>"


@lru_cache(maxsize=None)
def _have_numba() -> bool:
    return importlib.util.find_spec("numba") is not None


def compiled(name: str) -> _Deferred | None:
    """The module ``name`` of numba loops, imported on first use; None without numba."""
    return _Deferred(name) if _have_numba() else None
