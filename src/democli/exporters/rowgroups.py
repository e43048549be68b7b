"""Parquet row groups encoded apart and joined into one file: a worker writes its episode's table
as a parquet file of one row group (``encode_table``), and the driver appends those row groups,
in episode order, to a data file (``RowGroupFile``), the bytes pyarrow's ``ParquetWriter`` writes
when it is given each table in turn.

A row group's column chunks do not depend on the row groups before it (each has its own
dictionary, pages and statistics); only the footer's absolute offsets and row-group ordinals
do. The footer is Thrift's compact protocol: read here as a tree of fields and written back
with every offset moved by where the row group lands, each ordinal renumbered and the row
count summed. Any field not named here is carried as it was read.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any, BinaryIO

from democli.formats.protobuf import read_varint, varint

MAGIC = b"PAR1"

# Thrift compact types
_TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT = range(1, 13)

# parquet.thrift field ids whose value is an absolute offset in the file
_FILE_META_ROWS, _FILE_META_GROUPS = 3, 4
_GROUP_COLUMNS, _GROUP_OFFSET, _GROUP_ORDINAL = 1, 5, 7
_CHUNK_OFFSETS = (2, 4, 6)  # ColumnChunk: file_offset, offset_index_offset, column_index_offset
_CHUNK_META = 3
_SAME = (2, 5)  # FileMetaData: schema, key_value_metadata (the arrow schema): one per file
_META_OFFSETS = (9, 10, 11, 14)  # ColumnMetaData: data_page, index_page, dictionary_page, bloom_filter offsets

Field = list  # [field id, type, value]; a struct is a list of fields, a list value is (element type, [values])


class _Reader:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def byte(self) -> int:
        b = self.data[self.pos]
        self.pos += 1
        return b

    def varint(self) -> int:
        out, self.pos = read_varint(self.data, self.pos)
        return out

    def zigzag(self) -> int:
        n = self.varint()
        return (n >> 1) ^ -(n & 1)

    def value(self, kind: int) -> Any:
        if kind in (_TRUE, _FALSE):  # a bool in a list: one byte
            return self.byte() == 1
        if kind == _BYTE:
            return self.byte()
        if kind in (_I16, _I32, _I64):
            return self.zigzag()
        if kind == _DOUBLE:
            v = self.data[self.pos : self.pos + 8]
            self.pos += 8
            return v
        if kind == _BINARY:
            n = self.varint()
            v = self.data[self.pos : self.pos + n]
            self.pos += n
            return v
        if kind in (_LIST, _SET):
            head = self.byte()
            size, elem = head >> 4, head & 0x0F
            if size == 15:
                size = self.varint()
            return (elem, [self.value(elem) for _ in range(size)])
        if kind == _STRUCT:
            return self.struct()
        raise ValueError(f"thrift type {kind} is not read here")

    def struct(self) -> list[Field]:
        fields: list[Field] = []
        last = 0
        while True:
            head = self.byte()
            if head == 0:
                return fields
            kind, delta = head & 0x0F, head >> 4
            fid = last + delta if delta else self.zigzag()
            value = (kind == _TRUE) if kind in (_TRUE, _FALSE) else self.value(kind)
            fields.append([fid, kind, value])
            last = fid


def _zigzag(n: int) -> bytes:
    return varint((n << 1) ^ (n >> 63))


def _value(kind: int, value: Any) -> bytes:
    if kind in (_TRUE, _FALSE):
        return bytes([1 if value else 2])
    if kind == _BYTE:
        return bytes([value])
    if kind in (_I16, _I32, _I64):
        return _zigzag(value)
    if kind == _DOUBLE:
        return bytes(value)
    if kind == _BINARY:
        return varint(len(value)) + bytes(value)
    if kind in (_LIST, _SET):
        elem, items = value
        head = bytes([(len(items) << 4) | elem]) if len(items) < 15 else bytes([0xF0 | elem]) + varint(len(items))
        return head + b"".join(_value(elem, v) for v in items)
    if kind == _STRUCT:
        return _struct(value)
    raise ValueError(f"thrift type {kind} is not written here")


def _struct(fields: list[Field]) -> bytes:
    out = bytearray()
    last = 0
    for fid, kind, value in fields:
        wire = (_TRUE if value else _FALSE) if kind in (_TRUE, _FALSE) else kind
        delta = fid - last
        out += bytes([(delta << 4) | wire]) if 0 < delta <= 15 else bytes([wire]) + _zigzag(fid)
        if kind not in (_TRUE, _FALSE):
            out += _value(kind, value)
        last = fid
    out.append(0)
    return bytes(out)


def _get(fields: list[Field], fid: int) -> Field | None:
    return next((f for f in fields if f[0] == fid), None)


def _shift(fields: list[Field], ids: tuple[int, ...], by: int) -> None:
    for f in fields:
        if f[0] in ids and f[2]:  # 0: unset (pyarrow writes ColumnChunk.file_offset as 0)
            f[2] += by


def encode_table(table: Any) -> dict[str, Any]:
    """``table`` as pyarrow writes it to a parquet file of one row group: the row group's bytes
    (after the leading magic) and the file's footer (Thrift), for ``RowGroupFile.add``."""
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    with pq.ParquetWriter(buf, table.schema) as writer:
        writer.write_table(table)
    data = buf.getvalue()
    (size,) = struct.unpack("<I", data[-8:-4])
    footer_at = len(data) - 8 - size
    return {"body": data[len(MAGIC) : footer_at], "footer": data[footer_at:-8]}


class RowGroupFile:
    """A parquet data file written from ``encode_table``'s row groups, in the order added."""

    def __init__(self, path: Path):
        self.file: BinaryIO = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.file.write(MAGIC)
        self.pos = len(MAGIC)
        self.meta: list[Field] | None = None  # the first footer, less its row groups
        self.groups: list[Any] = []
        self.rows = 0

    def add(self, encoded: dict[str, Any]) -> None:
        meta = _Reader(encoded["footer"]).struct()
        by = self.pos - len(MAGIC)  # the row group was written after the magic alone
        groups = _get(meta, _FILE_META_GROUPS)
        rows = _get(meta, _FILE_META_ROWS)
        assert groups is not None and rows is not None
        for group in groups[2][1]:
            for chunk in _get(group, _GROUP_COLUMNS)[2][1]:  # type: ignore[index]
                _shift(chunk, _CHUNK_OFFSETS, by)
                column = _get(chunk, _CHUNK_META)
                if column is not None:
                    _shift(column[2], _META_OFFSETS, by)
            _shift(group, (_GROUP_OFFSET,), by)
            ordinal = _get(group, _GROUP_ORDINAL)
            if ordinal is not None:
                ordinal[2] = len(self.groups)
            self.groups.append(group)
        self.rows += rows[2]
        if self.meta is None:
            self.meta = meta
        elif [f for f in meta if f[0] in _SAME] != [f for f in self.meta if f[0] in _SAME]:
            raise ValueError("a row group's schema differs from the file's")  # as ParquetWriter refuses it
        self.file.write(encoded["body"])
        self.pos += len(encoded["body"])

    def close(self) -> None:
        if self.file.closed:
            return
        try:
            if self.meta is not None:
                for f in self.meta:
                    if f[0] == _FILE_META_ROWS:
                        f[2] = self.rows
                    elif f[0] == _FILE_META_GROUPS:
                        f[2] = (f[2][0], self.groups)
                footer = _struct(self.meta)
                self.file.write(footer + struct.pack("<I", len(footer)) + MAGIC)
        finally:
            self.file.close()
