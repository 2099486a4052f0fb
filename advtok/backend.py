"""The one place that chooses how advtok's hot loops run: the C library or the reference, once per process.

``NATIVE`` is True when ``advtok/_native.c`` was built and loads (and ``ADVTOK_NATIVE=0`` is not set);
``WHY_NOT`` says why not otherwise. Both backends give the same bits. The BPE merge has no
reference function: with no C library, ``encode_symbol_rows``, ``encode_byte_rows``,
``build_table`` and ``WordCache`` are None and ``advtok.bpe`` asks HF tokenizers instead.
"""

from __future__ import annotations

from advtok import _native, _reference

NATIVE = _native.lib is not None
WHY_NOT = _native.why_not
_impl = _native if NATIVE else _reference

quantize = _impl.quantize
dct = _impl.dct
dct_quantize = _impl.dct_quantize
tokens_to_values = _impl.tokens_to_values
gather_bytes = _impl.gather_bytes
text_ids = _impl.text_ids
parse_digits = _impl.parse_digits
layout_rows = _impl.layout_rows
encode_symbol_rows = _native.encode_symbol_rows if NATIVE else None
encode_byte_rows = _native.encode_byte_rows if NATIVE else None
build_table = _native.build_table if NATIVE else None
WordCache = _native.WordCache if NATIVE else None
FLOATS = _native.FLOATS  # coefficient types quantize takes
