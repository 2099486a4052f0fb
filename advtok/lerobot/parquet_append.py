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
bytes it was read as. Anything unexpected (an encrypted footer, row groups
that do not line up) raises ``Unsupported`` and the caller rewrites the file.

The new columns themselves (int32 values and fixed-size int32 lists, never
null) are laid out here too, by ``int32_columns``: a data page of RLE levels
and PLAIN values is simple enough to write directly, and pyarrow's writer for
nested lists costs five times as much per small file.

>>> append_columns("in.parquet", new_columns_bytes, empty_file_bytes, "out.parquet")  # doctest: +SKIP
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"PAR1"

# Thrift compact types
_TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT, _UUID = range(1, 14)

# Field ids of parquet.thrift used here
_FMD_SCHEMA, _FMD_ROW_GROUPS, _FMD_KV, _FMD_COLUMN_ORDERS, _FMD_ENCRYPTION = 2, 4, 5, 7, 8
_RG_COLUMNS, _RG_TOTAL_BYTE_SIZE, _RG_NUM_ROWS, _RG_TOTAL_COMPRESSED = 1, 2, 3, 6
_SE_NUM_CHILDREN = 5
_CC_FILE_OFFSET, _CC_META, _CC_OFFSET_INDEX, _CC_COLUMN_INDEX = 2, 3, 4, 6
_CMD_OFFSETS = (9, 10, 11, 14)  # data_page, index_page, dictionary_page, bloom_filter offsets


class Unsupported(Exception):
    """This file cannot take appended columns this way; rewrite it instead."""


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
    raise Unsupported(f"unknown thrift compact type {t}")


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
        raise Unsupported(f"cannot write {type(value).__name__}")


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


def footer(data: bytes) -> tuple[bytes, int]:
    """The footer's thrift bytes and where the footer starts, from a file's bytes (or its tail)."""
    if len(data) < 12 or data[-4:] != MAGIC:
        raise Unsupported("encrypted footer" if data[-4:] == b"PARE" else "not a plain parquet file")
    size = struct.unpack("<I", data[-8:-4])[0]
    start = len(data) - 8 - size
    if start < 0 or size == 0:
        raise Unsupported("footer length out of range")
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
    with open(src, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        if size < 12:
            raise Unsupported("not a plain parquet file")
        fh.seek(size - 8)
        tail = fh.read(8)
        if tail[-4:] != MAGIC:
            raise Unsupported("encrypted footer" if tail[-4:] == b"PARE" else "not a plain parquet file")
        meta_size = struct.unpack("<I", tail[:4])[0]
        src_end = size - 8 - meta_size
        if src_end < len(MAGIC):
            raise Unsupported("footer length out of range")
        fh.seek(src_end)
        tail_bytes = _spliced_footer(fh.read(meta_size), src_end, new, full)
        fh.seek(0)
        with open(dst, "wb") as out:
            left = src_end
            while left:
                block = fh.read(min(left, 1 << 24))
                if not block:
                    raise Unsupported("file shorter than its footer says")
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
        raise Unsupported("encrypted columns")

    # Schema: the source's elements as they are; the root gains the new top-level fields.
    schema, new_schema = _value(s, _FMD_SCHEMA), _value(n, _FMD_SCHEMA)
    if schema is None or new_schema is None or not schema.items or not isinstance(schema.items[0], Struct):
        raise Unsupported("no schema")
    children = schema.items[0].get(_SE_NUM_CHILDREN)
    new_root, _ = _read_struct(new_schema.items[0], 0, {_SE_NUM_CHILDREN: int})
    if children is None or new_root.get(_SE_NUM_CHILDREN) is None:
        raise Unsupported("schema root without children")
    children[2] += new_root.get(_SE_NUM_CHILDREN)[2]
    schema.items.extend(new_schema.items[1:])

    # Row groups: the new chunks follow the source's data, so their offsets move by this much.
    shift = src_end - len(MAGIC)
    groups, new_groups = _value(s, _FMD_ROW_GROUPS), _value(n, _FMD_ROW_GROUPS)
    groups = groups.items if groups is not None else []
    new_groups = new_groups.items if new_groups is not None else []
    if not groups or len(groups) != len(new_groups):
        raise Unsupported("row groups differ")
    for g, ng in zip(groups, new_groups):
        if _value(g, _RG_NUM_ROWS) != _value(ng, _RG_NUM_ROWS) or g.get(_RG_COLUMNS) is None:
            raise Unsupported("row group sizes differ")
        for chunk in _value(ng, _RG_COLUMNS).items:
            meta = _value(chunk, _CC_META)
            if meta is None:
                raise Unsupported("column chunk without metadata")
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
            raise Unsupported("column orders missing for the new columns")
        orders.items.extend(new_orders.items)
    s.fields = sorted([x for x in s.fields if x[0] != _FMD_KV] + ([kv] if kv is not None else []), key=lambda x: x[0])

    out = bytearray(new[len(MAGIC) : new_end])
    start = len(out)
    _write_struct(s, out)
    out += struct.pack("<I", len(out) - start) + MAGIC
    return bytes(out)


# --------------------------------------------------------------------------- new int32 columns

_REQUIRED, _OPTIONAL, _REPEATED = 0, 1, 2  # FieldRepetitionType
_SE_TYPE, _SE_REPETITION, _SE_NAME = 1, 3, 4
_INT32, _PLAIN, _RLE, _ZSTD, _DATA_PAGE = 1, 0, 3, 6, 0
PAGE_VALUES = 1 << 20  # values per data page at most; pages start at a row


def _leaves(elements: list) -> list[tuple[list[bytes], int, int, int]]:
    """(path, physical type, max definition level, max repetition level) of each leaf of a flat schema list."""
    out: list = []

    def walk(i: int, path: list, d: int, r: int) -> int:
        e = elements[i]
        rep = _value(e, _SE_REPETITION)
        d, r = d + (rep in (_OPTIONAL, _REPEATED)), r + (rep == _REPEATED)
        name = bytes(_value(e, _SE_NAME))
        n, pos = _varint(name, 0)
        path = path + [name[pos : pos + n]]
        i += 1
        children = _value(e, _SE_NUM_CHILDREN)
        if not children:
            out.append((path, _value(e, _SE_TYPE), d, r))
            return i
        for _ in range(children):
            i = walk(i, path, d, r)
        return i

    i = 1
    for _ in range(_value(elements[0], _SE_NUM_CHILDREN) or 0):
        i = walk(i, [], 0, 0)
    return out


_TEMPLATE = {_FMD_SCHEMA: ("list", {_SE_TYPE: int, _SE_REPETITION: int, _SE_NUM_CHILDREN: int}, None)}


def _i(fid: int, t: int, v: int) -> list:
    return [fid, t, v]


def int32_columns(columns: list, row_groups: list[int], template: bytes) -> bytes:
    """A parquet file of int32 columns without nulls, zstd-compressed, as pyarrow would lay it out.

    ``columns`` are (rows, width) int32 arrays for fixed-size lists of ``width`` values and (rows,)
    arrays for plain values, in the order of ``template``'s leaves; ``template`` is a file of no
    rows with their schema (written by pyarrow), whose schema elements, version and column orders
    the result takes. Row groups have the sizes ``row_groups``. Each page holds whole rows, as
    data page v1: repetition levels, definition levels (both RLE), then the values, PLAIN.
    Writing this directly costs a fifth of what pyarrow's nested-list writer does.
    """
    import pyarrow as pa

    meta, _ = footer(template)
    t, _ = _read_struct(meta, 0, _TEMPLATE)
    leaves = _leaves(_value(t, _FMD_SCHEMA).items)
    if len(leaves) != len(columns) or any(kind != _INT32 or r > 1 for _, kind, _, r in leaves):
        raise Unsupported("template columns are not int32 values or lists")
    if not row_groups or min(row_groups) < 1:
        raise Unsupported("empty row groups")
    out = bytearray(MAGIC)
    groups, start = [], 0
    for rows in row_groups:
        chunks, total, total_raw = [], 0, 0
        for (path, _, max_def, max_rep), col in zip(leaves, columns):
            values = np.ascontiguousarray(col[start : start + rows], dtype="<i4")
            width = values.shape[1] if values.ndim == 2 else 1
            if (values.ndim == 2) != (max_rep == 1) or width < 1:
                raise Unsupported("a column's shape does not match its schema")
            first, raw_size = len(out), 0
            step = max(1, PAGE_VALUES // width)
            for a in range(0, rows, step):
                page_rows = min(step, rows - a)
                n = page_rows * width
                body = bytearray()
                if max_rep:  # each row: one 0 (a new list), then width - 1 ones
                    runs = (_uvarint(1 << 1) + b"\x00" + _uvarint((width - 1) << 1) + b"\x01") if width > 1 else (
                        _uvarint(1 << 1) + b"\x00")
                    runs = runs * page_rows
                    body += struct.pack("<I", len(runs)) + runs
                if max_def:  # every value present
                    runs = _uvarint(n << 1) + bytes([max_def])
                    body += struct.pack("<I", len(runs)) + runs
                body += values[a : a + page_rows].tobytes()
                packed = pa.compress(bytes(body), codec="zstd", asbytes=True)
                header = bytearray()
                _write_struct(Struct([_i(1, _I32, _DATA_PAGE), _i(2, _I32, len(body)), _i(3, _I32, len(packed)),
                                      [5, _STRUCT, Struct([_i(1, _I32, n), _i(2, _I32, _PLAIN), _i(3, _I32, _RLE),
                                                           _i(4, _I32, _RLE)])]]), header)
                raw_size += len(header) + len(body)
                out += header
                out += packed
            size = len(out) - first
            total += size
            total_raw += raw_size
            names = [Raw(_uvarint(len(p)) + p) for p in path]
            cmd = Struct([_i(1, _I32, _INT32), [2, _LIST, List(_I32, [_PLAIN, _RLE])], [3, _LIST, List(_BINARY, names)],
                          _i(4, _I32, _ZSTD), _i(5, _I64, rows * width), _i(6, _I64, raw_size), _i(7, _I64, size),
                          _i(9, _I64, first)])
            chunks.append(Struct([_i(2, _I64, 0), [3, _STRUCT, cmd]]))
        groups.append(Struct([[1, _LIST, List(_STRUCT, chunks)], _i(2, _I64, total_raw), _i(3, _I64, rows),
                              _i(6, _I64, total)]))
        start += rows
    fields = [f for f in t.fields if f[0] in (1, _FMD_SCHEMA, 6, _FMD_COLUMN_ORDERS)]
    fields += [_i(3, _I64, start), [_FMD_ROW_GROUPS, _LIST, List(_STRUCT, groups)]]
    meta_out = bytearray()
    _write_struct(Struct(sorted(fields, key=lambda f: f[0])), meta_out)
    out += meta_out + struct.pack("<I", len(meta_out)) + MAGIC
    return bytes(out)
