"""Append columns to a parquet file without decoding or re-encoding the columns it has.

A parquet file is its column chunks followed by a footer (Thrift compact
``FileMetaData``) that says where every chunk lies. Nothing requires the
chunks of one row group to be adjacent, so a file with more columns is: the
source's bytes up to its footer, unchanged; the new columns' chunks, written
by pyarrow with the source's row-group sizes; and a footer that lists both,
with the new chunks' offsets moved. The source's columns keep their exact
bytes, encodings and statistics, and writing costs only the new columns.

The footer codec below decodes only what it changes (row groups, the root
schema element, offsets of the new chunks) and copies every other value as the
bytes it was read as. A footer it cannot take (encrypted, or one that does not
read as the parquet format says although pyarrow opened the file) raises
``FooterError``; the caller reports it rather than working around it.

>>> append_columns("in.parquet", new_columns_bytes, empty_file_bytes, "out.parquet")  # doctest: +SKIP
"""

from __future__ import annotations

import struct

from advtok import fs

MAGIC = b"PAR1"

# Thrift compact types
_TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT, _UUID = range(1, 14)

# Field ids of parquet.thrift used here
_FMD_SCHEMA, _FMD_ROW_GROUPS, _FMD_KV, _FMD_COLUMN_ORDERS, _FMD_ENCRYPTION = 2, 4, 5, 7, 8
_RG_COLUMNS, _RG_TOTAL_BYTE_SIZE, _RG_NUM_ROWS, _RG_TOTAL_COMPRESSED = 1, 2, 3, 6
_SE_NUM_CHILDREN = 5
_CC_FILE_OFFSET, _CC_META, _CC_OFFSET_INDEX, _CC_COLUMN_INDEX = 2, 3, 4, 6
_CMD_OFFSETS = (9, 10, 11, 14)  # data_page, index_page, dictionary_page, bloom_filter offsets


class FooterError(Exception):
    """A footer the splice cannot take: the message says what was found."""


# --------------------------------------------------------------------------- compact protocol


def _varint(b: bytes, pos: int) -> tuple[int, int]:
    shift = out = 0
    while True:
        byte = b[pos]
        pos += 1
        out |= (byte & 0x7F) << shift
        if byte < 0x80:
            return out, pos
        shift += 7


def _zigzag(b: bytes, pos: int) -> tuple[int, int]:
    n, pos = _varint(b, pos)
    return (n >> 1) ^ -(n & 1), pos


def _skip(b: bytes, pos: int, t: int) -> int:
    """Position after one value of compact type ``t`` (a bool field has no payload)."""
    if t in (_TRUE, _FALSE):
        return pos
    if t == _BYTE:
        return pos + 1
    if t in (_I16, _I32, _I64):
        return _varint(b, pos)[1]
    if t == _DOUBLE:
        return pos + 8
    if t == _BINARY:
        n, pos = _varint(b, pos)
        return pos + n
    if t in (_LIST, _SET):
        size, et, pos = _list_header(b, pos)
        for _ in range(size):
            pos = pos + 1 if et in (_TRUE, _FALSE) else _skip(b, pos, et)
        return pos
    if t == _MAP:
        size, pos = _varint(b, pos)
        if size:
            kt, vt = b[pos] >> 4, b[pos] & 15
            pos += 1
            for _ in range(size):
                pos = pos + 1 if kt in (_TRUE, _FALSE) else _skip(b, pos, kt)
                pos = pos + 1 if vt in (_TRUE, _FALSE) else _skip(b, pos, vt)
        return pos
    if t == _STRUCT:  # the common field types inline: a footer is thousands of fields
        while True:
            byte = b[pos]
            pos += 1
            if byte == 0:
                return pos
            ft = byte & 15
            if not byte >> 4:  # a long-form field id follows
                while b[pos] & 0x80:
                    pos += 1
                pos += 1
            if ft in (_I32, _I64, _I16):
                while b[pos] & 0x80:
                    pos += 1
                pos += 1
            elif ft == _BINARY:
                n, pos = _varint(b, pos)
                pos += n
            elif ft not in (_TRUE, _FALSE):
                pos = _skip(b, pos, ft)
    if t == _UUID:
        return pos + 16
    raise FooterError(f"unknown thrift compact type {t}")


def _list_header(b: bytes, pos: int) -> tuple[int, int, int]:
    size, et = b[pos] >> 4, b[pos] & 15
    pos += 1
    if size == 15:
        size, pos = _varint(b, pos)
    return size, et, pos


def _field_header(b: bytes, pos: int, last: int) -> tuple[int, int, int]:
    """(field id, type, position after the header); type 0 is the end of the struct."""
    byte = b[pos]
    pos += 1
    if byte == 0:
        return last, 0, pos
    delta, t = byte >> 4, byte & 15
    if delta:
        return last + delta, t, pos
    fid, pos = _zigzag(b, pos)
    return fid, t, pos


class Struct:
    """A thrift struct as its fields in order: [field id, type, value], value raw bytes unless decoded."""

    __slots__ = ("fields",)

    def __init__(self, fields: list):
        self.fields = fields

    def get(self, fid: int):
        for f in self.fields:
            if f[0] == fid:
                return f
        return None


class List:
    __slots__ = ("etype", "items")

    def __init__(self, etype: int, items: list):
        self.etype, self.items = etype, items


class Raw(bytes):
    """A value kept as the bytes it was read as."""


def _read_struct(b: bytes, pos: int, decode: dict) -> tuple[Struct, int]:
    """Read a struct; ``decode`` maps field ids to how to decode them (``int``, a sub-``dict``, or a list spec)."""
    fields, fid = [], 0
    while True:
        fid, t, pos = _field_header(b, pos, fid)
        if t == 0:
            return Struct(fields), pos
        how = decode.get(fid)
        if how is None or t in (_TRUE, _FALSE):
            end = _skip(b, pos, t)
            fields.append([fid, t, Raw(b[pos:end])])
            pos = end
        elif how is int:
            value, pos = _zigzag(b, pos)
            fields.append([fid, t, value])
        elif isinstance(how, dict):
            value, pos = _read_struct(b, pos, how)
            fields.append([fid, t, value])
        else:  # ("list", item spec or None, first-item spec or None)
            _, item, first = how
            size, et, pos = _list_header(b, pos)
            items = []
            for i in range(size):
                spec = first if i == 0 and first is not None else item
                if spec is None or et != _STRUCT:
                    end = pos + 1 if et in (_TRUE, _FALSE) else _skip(b, pos, et)
                    items.append(Raw(b[pos:end]))
                    pos = end
                else:
                    value, pos = _read_struct(b, pos, spec)
                    items.append(value)
            fields.append([fid, t, List(et, items)])


def _uvarint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _write_struct(s: Struct, out: bytearray) -> None:
    last = 0
    for fid, t, value in s.fields:
        delta = fid - last
        if 0 < delta <= 15:
            out.append((delta << 4) | t)
        else:
            out.append(t)
            out += _uvarint((fid << 1) ^ (fid >> 63))
        last = fid
        _write_value(t, value, out)
    out.append(0)


def _write_value(t: int, value, out: bytearray) -> None:
    if isinstance(value, Raw):
        out += value
    elif isinstance(value, Struct):
        _write_struct(value, out)
    elif isinstance(value, List):
        n = len(value.items)
        out.append((n << 4) | value.etype if n < 15 else 0xF0 | value.etype)
        if n >= 15:
            out += _uvarint(n)
        for item in value.items:
            _write_value(value.etype, item, out)
    elif isinstance(value, int):
        out += _uvarint((value << 1) ^ (value >> 63))
    else:
        raise FooterError(f"cannot write {type(value).__name__}")


# --------------------------------------------------------------------------- parquet files

_ROW_GROUP = {_RG_COLUMNS: ("list", None, None), _RG_TOTAL_BYTE_SIZE: int, _RG_NUM_ROWS: int, _RG_TOTAL_COMPRESSED: int}
_SOURCE = {
    _FMD_SCHEMA: ("list", None, {_SE_NUM_CHILDREN: int}),  # only the root element is decoded
    _FMD_ROW_GROUPS: ("list", _ROW_GROUP, None),
    _FMD_COLUMN_ORDERS: ("list", None, None),
}
_CHUNK = {_CC_FILE_OFFSET: int, _CC_OFFSET_INDEX: int, _CC_COLUMN_INDEX: int, _CC_META: {k: int for k in _CMD_OFFSETS}}
_NEW = {
    _FMD_SCHEMA: ("list", None, None),
    _FMD_ROW_GROUPS: ("list", {**_ROW_GROUP, _RG_COLUMNS: ("list", _CHUNK, None)}, None),
    _FMD_COLUMN_ORDERS: ("list", None, None),
}
_FULL = {_FMD_KV: ("list", None, None)}


def _footer_start(tail: bytes, size: int) -> int:
    """Where the footer starts in a parquet file of ``size`` bytes whose last 8 bytes are ``tail``."""
    if size < 12 or tail[-4:] != MAGIC:
        raise FooterError("encrypted footer (advtok appends to plain parquet files only; decrypt the file first)" if tail[-4:] == b"PARE" else "not a plain parquet file")
    meta_size = struct.unpack("<I", tail[-8:-4])[0]
    start = size - 8 - meta_size
    if start < len(MAGIC) or meta_size == 0:
        raise FooterError("footer length out of range")
    return start


def footer(data: bytes) -> tuple[bytes, int]:
    """The footer's thrift bytes and where the footer starts, from a file's bytes."""
    start = _footer_start(data[-8:], len(data))
    return data[start : len(data) - 8], start


def _value(s: Struct, fid: int):
    f = s.get(fid)
    return None if f is None else f[2]


def append_columns(src: str, new: bytes, full: bytes, dst: str) -> None:
    """Write ``dst``: the parquet file ``src`` with the columns of the file ``new`` appended.

    ``new`` (bytes of a parquet file) holds only the new columns, in row groups
    of the same sizes as ``src``'s; ``full`` is a file of no rows with the whole
    output schema, whose key-value metadata (``ARROW:schema``, ``huggingface``)
    the result takes. ``src``'s bytes up to its footer are copied unchanged.
    """
    with fs.open_input(src) as fh:  # src and dst may be local paths or URIs (advtok.fs)
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - 8))
        src_end = _footer_start(fh.read(8), size)
        fh.seek(src_end)
        try:
            tail_bytes = _spliced_footer(fh.read(size - 8 - src_end), src_end, new, full)
        except IndexError:  # a struct or list runs past the footer's end
            raise FooterError("the footer ends inside a value") from None
        fh.seek(0)
        with fs.open_output(dst) as out:
            left = src_end
            while left:
                block = fh.read(min(left, 1 << 24))
                if not block:
                    raise FooterError("file shorter than its footer says")
                out.write(block)
                left -= len(block)
            out.write(tail_bytes)


_KV: dict[bytes, list | None] = {}


def _key_values(full: bytes):
    """The key-value metadata field of the file ``full`` (parsed once per file: a run's files share it)."""
    kv = _KV.get(full, _KV)
    if kv is _KV:  # a local, not a second lookup: writer threads may clear the cache between the two
        kv = _read_struct(footer(full)[0], 0, _FULL)[0].get(_FMD_KV)
        _KV.clear()
        _KV[full] = kv
    return kv


def _spliced_footer(src_meta: bytes, src_end: int, new: bytes, full: bytes) -> bytes:
    """What follows the source's data: the new column chunks and the merged footer."""
    new_meta, new_end = footer(new)
    s, _ = _read_struct(src_meta, 0, _SOURCE)
    n, _ = _read_struct(new_meta, 0, _NEW)
    kv = _key_values(full)
    if s.get(_FMD_ENCRYPTION) is not None:
        raise FooterError("encrypted columns (advtok appends to plain parquet files only; decrypt the file first)")

    # Schema: the source's elements as they are; the root gains the new top-level fields.
    schema, new_schema = _value(s, _FMD_SCHEMA), _value(n, _FMD_SCHEMA)
    if schema is None or new_schema is None or not schema.items or not isinstance(schema.items[0], Struct):
        raise FooterError("no schema")
    children = schema.items[0].get(_SE_NUM_CHILDREN)
    new_root, _ = _read_struct(new_schema.items[0], 0, {_SE_NUM_CHILDREN: int})
    if children is None or new_root.get(_SE_NUM_CHILDREN) is None:
        raise FooterError("schema root without children")
    children[2] += new_root.get(_SE_NUM_CHILDREN)[2]
    schema.items.extend(new_schema.items[1:])

    # Row groups: the new chunks follow the source's data, so their offsets move by this much.
    shift = src_end - len(MAGIC)
    groups, new_groups = _value(s, _FMD_ROW_GROUPS), _value(n, _FMD_ROW_GROUPS)
    groups = groups.items if groups is not None else []
    new_groups = new_groups.items if new_groups is not None else []
    if len(groups) != len(new_groups):  # a file of no row groups takes new columns of none
        raise FooterError("row groups differ")
    for g, ng in zip(groups, new_groups):
        if _value(g, _RG_NUM_ROWS) != _value(ng, _RG_NUM_ROWS) or g.get(_RG_COLUMNS) is None:
            raise FooterError("row group sizes differ")
        for chunk in _value(ng, _RG_COLUMNS).items:
            meta = _value(chunk, _CC_META)
            if meta is None:
                raise FooterError("column chunk without metadata")
            for holder, fid in [(chunk, k) for k in (_CC_FILE_OFFSET, _CC_OFFSET_INDEX, _CC_COLUMN_INDEX)] + [
                (meta, k) for k in _CMD_OFFSETS
            ]:
                if holder.get(fid) is not None:
                    holder.get(fid)[2] += shift
            g.get(_RG_COLUMNS)[2].items.append(chunk)
        for fid in (_RG_TOTAL_BYTE_SIZE, _RG_TOTAL_COMPRESSED):
            if g.get(fid) is not None and ng.get(fid) is not None:
                g.get(fid)[2] += ng.get(fid)[2]

    # Column orders (one per leaf, where the source records them) and the key-value metadata.
    orders, new_orders = _value(s, _FMD_COLUMN_ORDERS), _value(n, _FMD_COLUMN_ORDERS)
    if orders is not None:
        if new_orders is None:
            raise FooterError("column orders missing for the new columns")
        orders.items.extend(new_orders.items)
    s.fields = sorted([x for x in s.fields if x[0] != _FMD_KV] + ([kv] if kv is not None else []), key=lambda x: x[0])

    out = bytearray(new[len(MAGIC) : new_end])
    start = len(out)
    _write_struct(s, out)
    out += struct.pack("<I", len(out) - start) + MAGIC
    return bytes(out)
