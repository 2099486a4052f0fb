"""One error family for everything a user can get wrong.

Every message says three things: what was expected, what came, and what to do.
The CLI turns any ``AdvtokError`` into one red line and exit code 1.
"""

from __future__ import annotations

import importlib
import math

MAX_ID = 2**31 - 1  # ids are int32; counts and sizes that become ids or array sizes stay below this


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


class FrozenError(AdvtokError, AttributeError):
    """Something tried to change a fitted ``Tokenizer``, which is frozen."""


class MissingExtraError(AdvtokError, ImportError):
    """An optional dependency is not installed; the message names the extra."""


class DatasetError(AdvtokError):
    """A LeRobot dataset on disk is malformed or does not fit the request."""


class OutputError(AdvtokError):
    """An output path cannot be written: it overlaps an input, is taken, or its folder is unusable."""


class StoreError(AdvtokError):
    """An object store (s3://, or another URI's filesystem) refused or failed a request: the message says
    what to check (credentials, bucket, endpoint, the package for the URI's scheme)."""


def require(module: str, extra: str, purpose: str):
    """Import ``module`` or raise a ``MissingExtraError`` naming the pip extra.

    >>> require("numpy", "core", "arrays").__name__
    'numpy'
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingExtraError(
            f"{purpose} needs the '{module}' package, which is not installed. "
            f"Install it with: pip install 'advtok[{extra}]'"
        ) from exc


# -- argument checks -------------------------------------------------------------------------
# One implementation for public arguments (fit, decode, encode_padded) and for the manifest fields
# that hold the same values: ``name`` is what the user wrote (an argument or a manifest field).
# ``bool`` is an ``int`` in Python, and JSON ``true`` loads as one, so it is refused explicitly.


def is_integer(v) -> bool:
    """True for ints (Python or numpy), never for bools."""
    import numpy as np

    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def integer(v, name: str, low: int | None = None, high: int = MAX_ID) -> int:
    """``v`` as an int in [low, high], or an AdvtokError naming ``name``.

    >>> integer(3, "horizon", 1)
    3
    """
    if is_integer(v) and (low is None or v >= low) and v <= high:
        return int(v)
    if low == 1:
        want = "a positive integer"
    elif low is not None:
        want = f"an integer >= {low}"
    else:
        want = "an integer"
    if high != MAX_ID or (is_integer(v) and v > high):
        want += f" (at most {high})"
    raise AdvtokError(f"{name} must be {want}; got {shown(v)}")


def positive_int(v, name: str, high: int = MAX_ID) -> int:
    """``v`` as an int in 1..high; refuses bools, floats and strings."""
    return integer(v, name, 1, high)


def positive_number(v, name: str) -> float:
    """``v`` as a finite float > 0; refuses bools, strings, NaN and inf."""
    f = float("nan")
    if not isinstance(v, (bool, str)):
        try:
            f = float(v)
        except (TypeError, ValueError, OverflowError):
            pass
    if not (f > 0 and math.isfinite(f)):
        raise AdvtokError(f"{name} must be a positive number; got {shown(v)}")
    return f


MAX_CHUNK = 1 << 24  # scalars per chunk (H * D): far above any robot, low enough to refuse a typo before allocating


def chunk_shape(horizon, action_dim, what: str = "") -> tuple[int, int]:
    """(H, D) as positive ints whose product is at most ``MAX_CHUNK``, or an AdvtokError naming the argument."""
    h = positive_int(horizon, f"{what}horizon")
    d = positive_int(action_dim, f"{what}action_dim")
    if h * d > MAX_CHUNK:
        raise ShapeError(f"{what}horizon x {what}action_dim = {h} x {d} is more than {MAX_CHUNK} values per chunk; "
                         "check the horizon and action_dim")
    return h, d


def first_line(exc: BaseException, limit: int = 240) -> str:
    """The first line of ``exc``'s message, cut to ``limit`` characters (its type's name if it has none)."""
    lines = str(exc).strip().splitlines()
    return lines[0][:limit] if lines else type(exc).__name__


def shown(v) -> str:
    """``repr(v)``, cut to 60 characters for an error message."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


class ClipWarning(UserWarning):
    """Values were clipped on the way in (by normalization or the code range); counts in the text."""
