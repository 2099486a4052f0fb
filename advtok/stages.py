"""Array stages: small frozen objects with a forward map and its inverse.

Shapes, named once:
    N  chunks in a batch
    H  time steps per chunk (horizon)
    D  action dimensions
    K  = H * D, scalars per chunk

Each stage has ``forward`` and its ``inverse``; a code (``advtok.codes``) encodes through
its stages in order and decodes through their inverses in reverse.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from typing import Sequence

import numpy as np
from scipy import fft

from advtok import backend
from advtok._parallel import run_parts
from advtok.errors import AdvtokError, NonFiniteError

NORMALIZATIONS = ("quantile", "minmax", "meanstd")
QUANTILES = (0.01, 0.99)  # the ranks the "quantile" normalization maps to -1 and +1
MEANSTD_SIGMAS = 3.0  # meanstd maps mean +- 3 std onto [-1, 1]


# Every finite float64 is an integer (its 53-bit mantissa) times 2**(shift - 1074), shift in 0..2046:
# exact sums are integers in units of 2**-1074.
_ULP_SHIFT = 1074
_SPAN = 2047
_BLOCK = 1 << 26  # rows per bincount: each key's float64 sums of 26- and 27-bit halves stay exact integers


def exact_sums(x: np.ndarray) -> list:
    """The exact column sums of float64 ``x`` (F, D), as integers in units of ``2**-1074``.

    Sums of parts add up to the sum of the whole, in any order: the meanstd statistics merged
    from per-file sums (of any grouping, on any engine) equal those of all frames at once.
    A column holding inf or nan gives None.

    >>> x = np.array([[0.1], [0.2], [0.3]])
    >>> float(exact_mean(exact_sums(x), 3)[0]), float(x.mean())  # rounded once, against three times
    (0.2, 0.20000000000000004)
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    rows, dims = x.shape
    finite = np.isfinite(x).all(axis=0)
    bits = np.where(finite, x, 0.0).view(np.int64)
    biased = (bits >> 52) & 0x7FF
    mant = bits & ((1 << 52) - 1)
    mant |= np.where(biased > 0, 1 << 52, 0)  # the implicit leading bit of a normal number
    mant = np.where(bits < 0, -mant, mant)
    key = np.maximum(biased, 1) - 1 + np.arange(dims, dtype=np.int64) * _SPAN
    hi = np.zeros(dims * _SPAN, dtype=np.int64)
    lo = np.zeros(dims * _SPAN, dtype=np.int64)
    for a in range(0, rows, _BLOCK):
        k = key[a:a + _BLOCK].ravel()
        part = mant[a:a + _BLOCK].ravel()
        hi += np.bincount(k, weights=(part >> 26).astype(np.float64), minlength=len(hi)).astype(np.int64)
        lo += np.bincount(k, weights=(part & ((1 << 26) - 1)).astype(np.float64), minlength=len(lo)).astype(np.int64)
    out: list = [0] * dims
    for k in np.flatnonzero(hi | lo).tolist():
        d, shift = divmod(k, _SPAN)
        out[d] += ((int(hi[k]) << 26) + int(lo[k])) << shift
    return [total if ok else None for total, ok in zip(out, finite.tolist())]


def exact_mean(sums: list, count: int) -> np.ndarray:
    """``exact_sums`` divided by ``count``, each rounded once (inf where a sum is None or overflows)."""
    out = []
    for total in sums:
        try:
            out.append(np.inf if total is None else total / (count << _ULP_SHIFT))  # int / int rounds correctly
        except OverflowError:
            out.append(np.inf if total > 0 else -np.inf)
    return np.array(out, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Normalizer:
    """Per-dimension affine map of raw actions onto [-1, 1], fitted from data.

    ``low`` and ``high`` are the raw values that map to -1 and +1. A dimension
    with ``low == high`` is constant: it maps to 0 and decodes to ``low``.
    With ``clip`` (what the finite grids of bins and vla0 need), values that land
    outside [-1, 1] are clipped and ``clip_counts`` counts them. Without it (the
    FAST codes, as openpi normalizes), they keep their place beyond +-1 and
    nothing is clipped here. Artifacts saved before the flag existed clip.

    >>> n = Normalizer.fit(np.array([[0.0, 5.0], [10.0, 5.0]]), mode="minmax")
    >>> n.normalize(np.array([[5.0, 5.0]])).tolist()
    [[0.0, 0.0]]
    >>> n.denormalize(np.array([[1.0, 0.0]])).tolist()
    [[10.0, 5.0]]
    """

    mode: str
    low: np.ndarray
    high: np.ndarray
    names: tuple | None = field(default=None)
    clip: bool = True

    def __post_init__(self):
        # Checked here, so that a fitted, a hand-made and a loaded normalizer all hold a map that
        # can be applied and inverted: finite bounds, low <= high, a span that is a float.
        if self.mode not in NORMALIZATIONS:
            raise AdvtokError(f"normalization mode must be one of {', '.join(NORMALIZATIONS)}; got {self.mode!r}")
        low = np.asarray(self.low, dtype=np.float64)
        high = np.asarray(self.high, dtype=np.float64)
        if low.ndim != 1 or low.shape != high.shape or low.size == 0:
            raise AdvtokError(f"normalization low and high must be two lists of one value per action dim; got shapes "
                              f"{low.shape} and {high.shape}")
        with np.errstate(over="ignore", invalid="ignore"):
            span = high - low
        for name, v in (("low", low), ("high", high), ("high - low", span)):
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise NonFiniteError(f"normalization {name} of dim {int(bad[0])} is {v[bad[0]]}, not a finite number; "
                                     "the actions are too large or non-finite to normalize")
        bad = np.flatnonzero(low > high)
        if bad.size:
            i = int(bad[0])
            raise AdvtokError(f"normalization low must not exceed high; dim {i} has low {low[i]} > high {high[i]}")
        if self.names is not None and (len(self.names) != low.size or not all(isinstance(n, str) for n in self.names)):
            raise AdvtokError(f"normalization names must be {low.size} strings, one per action dim; got {self.names!r:.80}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @classmethod
    def fit(cls, frames: np.ndarray, mode: str = "quantile", names: Sequence[str] | None = None,
            clip: bool = True) -> "Normalizer":
        """Fit from raw frames of shape (F, D) or chunks (N, H, D)."""
        if mode not in NORMALIZATIONS:
            raise AdvtokError(
                f"unknown normalization {mode!r}: expected one of {', '.join(NORMALIZATIONS)}, "
                "or None for chunks already in [-1, 1]"
            )
        x = np.asarray(frames, dtype=np.float64)
        if x.ndim < 2 or x.shape[0] == 0:
            raise AdvtokError(
                f"normalization needs frames of shape (F, D) or chunks (N, H, D); got shape {x.shape}"
            )
        x = x.reshape(-1, x.shape[-1])
        check_finite(x, what="frames")
        with np.errstate(over="ignore", invalid="ignore"):  # statistics that overflow are refused by __post_init__
            if mode == "quantile":
                low, high = np.quantile(x, QUANTILES, axis=0)
            elif mode == "minmax":
                low, high = x.min(axis=0), x.max(axis=0)
            else:
                # Exact sums, rounded once: the same bits as the mergeable per-file sums a dataset fit adds up.
                mean = exact_mean(exact_sums(x), len(x))
                std = np.sqrt(exact_mean(exact_sums((x - mean) ** 2), len(x)))
                low, high = mean - MEANSTD_SIGMAS * std, mean + MEANSTD_SIGMAS * std
        if names is not None and (isinstance(names, str) or not hasattr(names, "__iter__")):
            raise AdvtokError(f"names must be a list of {x.shape[-1]} strings, one per action dim; got {names!r:.60}")
        return cls(mode, low, high, tuple(names) if names is not None else None, bool(clip))

    @property
    def tail_share(self) -> float:
        """The most of each dim's values, of the very data it was fitted on, that fall outside [-1, 1]:
        2% for quantile (past q01 and q99, ``QUANTILES``), none for minmax, 1/9 for meanstd (past mean
        +- 3 std, by Chebyshev's inequality). Clipping that much is the fit working as made, not a misfit."""
        low, high = QUANTILES
        return {"quantile": low + (1.0 - high), "minmax": 0.0, "meanstd": 1.0 / MEANSTD_SIGMAS**2}[self.mode]

    def with_clip(self, clip: bool) -> "Normalizer":
        """The same statistics, clipping or not."""
        return self if bool(clip) == self.clip else replace(self, clip=bool(clip))

    @property
    def action_dim(self) -> int:
        return int(self.low.shape[0])

    @property
    def constant(self) -> np.ndarray:
        """True for dimensions whose fitted range is empty."""
        span = self.high - self.low
        return span <= 1e-12 * np.maximum(1.0, np.maximum(np.abs(self.low), np.abs(self.high)))

    @cached_property
    def _affine(self):
        """mid, half, constant mask, and the per-dim limit on |z| beyond which a value counts as clipped.

        A constant dim maps x to ``x - low`` (mid = low, half = 1), so its limit is the tolerance around
        its constant.
        """
        const = self.constant
        half = np.where(const, 1.0, (self.high - self.low) / 2.0)
        mid = np.where(const, self.low, (self.high + self.low) / 2.0)
        limit = np.where(const, 1e-9 * np.maximum(1.0, np.abs(self.low)), 1.0 + 1e-12)
        return mid, half, const, limit

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """Raw (..., D) to [-1, 1] (clipped if ``clip``, else values beyond the range stay beyond +-1);
        constant dims become 0."""
        return self.normalize_counted(x)[0]

    def normalize_counted(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``normalize`` plus how many values per dim it clipped (see ``clip_counts``)."""
        mid, half, const, limit = self._affine
        z = np.subtract(x, mid, dtype=np.float64)
        z /= half
        if not self.clip:
            # A constant dim still flattens: its fitted range holds one value, so a different one is lost.
            counts = np.zeros(self.action_dim, np.int64)
            if const.any():
                counts[const] = (np.abs(z[..., const]) > limit[const]).reshape(-1, int(const.sum())).sum(axis=0)
                z[..., const] = 0.0
            return z, counts
        over = np.abs(z) > limit
        counts = over.reshape(-1, self.action_dim).sum(axis=0) if over.any() else np.zeros(self.action_dim, np.int64)
        np.clip(z, -1.0, 1.0, out=z)
        if const.any():
            z[..., const] = 0.0
        return z, counts

    def denormalize(self, y: np.ndarray) -> np.ndarray:
        """[-1, 1] back to raw units; constant dims restore their constant."""
        mid, half, const, _ = self._affine
        return np.where(const, self.low, np.asarray(y, dtype=np.float64) * half + mid)

    @property
    def range_policy(self) -> str:
        """What happens to values beyond the fitted range, in words (summaries lead with it)."""
        span = {"quantile": "q01..q99", "minmax": "min..max", "meanstd": "mean +- 3 std"}.get(self.mode, self.mode)
        return f"values beyond {span} are clipped to it" if self.clip else f"values beyond {span} are kept"

    def clipped(self, x: np.ndarray) -> np.ndarray:
        """True where ``normalize`` loses a value: clips it to +-1, or flattens a constant dim's other value."""
        mid, half, const, limit = self._affine
        lost = np.abs(np.subtract(x, mid, dtype=np.float64) / half) > limit
        return lost if self.clip else lost & const

    def clip_counts(self, x: np.ndarray) -> np.ndarray:
        """How many values per dim normalization clips (or flattens, for constant dims)."""
        return self.normalize_counted(x)[1]

    forward = normalize
    inverse = denormalize

    def to_json(self) -> dict:
        out = {"mode": self.mode, "low": self.low.tolist(), "high": self.high.tolist(), "clip": self.clip}
        if self.names is not None:
            out["names"] = list(self.names)
        return out

    @classmethod
    def from_json(cls, d: dict) -> "Normalizer":
        names = d.get("names")
        # Manifests written before the flag existed clipped: absent means True, so they encode as they did.
        return cls(d["mode"], np.asarray(d["low"], dtype=np.float64), np.asarray(d["high"], dtype=np.float64),
                   tuple(names) if names is not None else None, bool(d.get("clip", True)))


@dataclass(frozen=True)
class DCT:
    """DCT-II with orthonormal scaling along the time axis of (N, H, D) chunks.

    Float32 input stays float32, as in the reference processor, so that
    compatibility mode rounds exactly as it does.
    """

    def forward(self, x):
        """The reference's transform (pocketfft): compatibility mode rounds exactly as it does.

        Batches of chunks split over ``run_parts``: each chunk's transform is the same bits in any batch."""
        x = np.asarray(x)
        if x.ndim != 3:
            return fft.dct(x, axis=-2, norm="ortho")
        parts = run_parts(lambda a, b: fft.dct(x[a:b], axis=-2, norm="ortho"), len(x), x.size)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def sums(self, x):
        """The same transform in float64 as fixed-order sums, advtok's own FAST's forward transform.

        ``coef[k] = ((C[k, 0] x[0] + C[k, 1] x[1]) + ...) + C[k, H-1] x[H-1]`` with ``C = dct_matrix(H)``,
        each product rounded before it is added. Both backends (``advtok.backend``) compute the same
        sums in the same order, so a code's ids are the same bits whichever runs; pocketfft
        (``forward``) differs from them in the last bits, within 1e-15 of the input's scale.
        """
        x = np.ascontiguousarray(x, dtype=np.float64)
        c = dct_matrix(x.shape[-2])
        return backend.dct(x.reshape((-1,) + x.shape[-2:]), c).reshape(x.shape)

    def inverse(self, y):
        """The inverse as one batched product with the (H, H) inverse-DCT matrix: numpy's (BLAS) on both
        backends, so that decodes keep their bits (a C loop of plain sums changes the last bits, and
        BLAS's kernels are faster than one), about twice as fast as a strided transform per chunk."""
        y = np.asarray(y, dtype=np.float64)
        c = _idct_matrix(y.shape[-2])
        if y.ndim != 3:
            return np.matmul(c, y)
        out = np.empty_like(y)
        run_parts(lambda a, b: np.matmul(c, y[a:b], out=out[a:b]), len(y), y.size)
        return out


@lru_cache(maxsize=64)
def dct_matrix(h: int) -> np.ndarray:
    """C with ``dct(x, axis=0, norm="ortho") == C @ x`` (up to rounding): the transform of each unit vector."""
    c = np.ascontiguousarray(fft.dct(np.eye(h), axis=0, norm="ortho"))
    c.flags.writeable = False
    return c


@lru_cache(maxsize=64)
def _idct_matrix(h: int) -> np.ndarray:
    """C with ``idct(y, axis=0, norm="ortho") == C @ y``: the inverse transform of each unit vector."""
    c = fft.idct(np.eye(h), axis=0, norm="ortho")
    c.flags.writeable = False
    return c


@dataclass(frozen=True)
class Quantize:
    """``round(coef * scale)`` (half to even) and back by dividing."""

    scale: float

    def forward(self, x):
        return np.around(x * self.scale)

    def inverse(self, y):
        return np.asarray(y) / self.scale


@dataclass(frozen=True)
class FrequencyMajor:
    """Flatten (N, H, D) row-major: every dim's DC coefficient first, then frequency 1, ...

    The paper calls this column-first order. ``inverse`` needs H and D, which
    are part of the stage, never remembered from a previous call.
    """

    horizon: int
    action_dim: int

    def forward(self, x):
        return x.reshape(x.shape[0], -1)

    def inverse(self, y):
        return np.asarray(y).reshape(-1, self.horizon, self.action_dim)


@dataclass(frozen=True)
class UniformBins:
    """[-1, 1] into ``n`` equal bins, decoded to bin centers (error <= 1/n)."""

    n: int

    def forward(self, x):
        idx = np.floor((np.asarray(x, dtype=np.float64) + 1.0) * (self.n / 2.0))
        return np.clip(idx, 0, self.n - 1).astype(np.int64)

    def inverse(self, y):
        return -1.0 + (np.asarray(y, dtype=np.float64) + 0.5) * (2.0 / self.n)


@dataclass(frozen=True)
class Integers:
    """[-1, 1] onto integers 0..B by rounding (VLA-0's code; error <= 1/B)."""

    b: int

    def forward(self, x):
        return np.rint((np.asarray(x, dtype=np.float64) + 1.0) * (self.b / 2.0)).astype(np.int64)

    def inverse(self, y):
        return np.asarray(y, dtype=np.float64) * (2.0 / self.b) - 1.0


def check_finite(x: np.ndarray, what: str = "chunks",
                 hint: str = "Drop or repair those frames before tokenizing.") -> None:
    """Raise naming the first chunk and dim holding NaN or inf."""
    if x.dtype.kind in "iu" or np.isfinite(x).all():
        return
    bad = ~np.isfinite(x)
    pos = np.argwhere(bad)[0]
    where = f"chunk {pos[0]}, dim {pos[-1]}" if x.ndim == 3 else f"row {pos[0]}, dim {pos[-1]}"
    raise NonFiniteError(
        f"{what} must be finite; found {x[tuple(pos)]} at {where} ({int(bad.sum())} non-finite values in all). {hint}")
