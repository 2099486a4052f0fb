"""One error family for everything a user can get wrong.

Every message says three things: what was expected, what came, and what to do.
The CLI turns any ``AdvtokError`` into one red line and exit code 1.
"""

from __future__ import annotations


class AdvtokError(ValueError):
    """Base class of every error advtok raises for bad input or bad data."""


class ShapeError(AdvtokError):
    """An array had the wrong rank, horizon or action dimension."""


class NonFiniteError(AdvtokError):
    """An action chunk held NaN or inf."""


class DecodeError(AdvtokError):
    """A token sequence is not a valid code for this tokenizer.

    ``index`` is the position of the offending chunk in the batch and ``reason``
    says what was wrong with it.
    """

    def __init__(self, message: str, *, index: int | None = None, reason: str | None = None):
        super().__init__(message)
        self.index = index
        self.reason = reason


class ArtifactError(AdvtokError):
    """A tokenizer directory is missing, unreadable or from an unknown format version."""


class MissingExtraError(AdvtokError, ImportError):
    """An optional dependency is not installed; the message names the extra."""


class DatasetError(AdvtokError):
    """A LeRobot dataset on disk is malformed or does not fit the request."""


class OutputError(AdvtokError):
    """An output path cannot be written: it overlaps an input, is taken, or its folder is unusable."""


def require(module: str, extra: str, purpose: str):
    """Import ``module`` or raise a ``MissingExtraError`` naming the pip extra.

    >>> require("numpy", "core", "arrays").__name__
    'numpy'
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError(
            f"{purpose} needs the '{module}' package, which is not installed. "
            f"Install it with: pip install 'advtok[{extra}]'"
        ) from exc


class ClipWarning(UserWarning):
    """Values were clipped on the way in (by normalization or the code range); counts in the text."""
