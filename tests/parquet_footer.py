"""Rewrite integer fields of a parquet file's footer (Thrift compact protocol), as a corrupt or hostile file would
have them: the tests' own reader of the encoding, independent of :mod:`datamodules.parquet_pages`.

A field is named by its path of Thrift field ids and list indices from FileMetaData (parquet.thrift): ``(3,)`` is
the file's num_rows, ``(4, g, 3)`` row group g's num_rows, ``(4, g, 1, c, 3, 6)`` column chunk c's
total_uncompressed_size.
"""

from __future__ import annotations

import struct


def _varint(data: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos


def _encode_varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | 0x80 if value else byte)
        if not value:
            return bytes(out)


def _walk(data: bytes, pos: int, kind: int, path: tuple, found: dict) -> int:
    """The position after the value of compact type ``kind`` at ``pos``; integers' spans go into ``found``."""
    if kind in (1, 2):
        return pos
    if kind == 3:
        return pos + 1
    if kind in (4, 5, 6):
        start = pos
        pos = _varint(data, pos)[1]
        found[path] = (start, pos)
        return pos
    if kind == 7:
        return pos + 8
    if kind == 8:
        size, pos = _varint(data, pos)
        return pos + size
    if kind in (9, 10):
        size, element = data[pos] >> 4, data[pos] & 0x0F
        pos += 1
        if size == 15:
            size, pos = _varint(data, pos)
        for i in range(size):
            pos = pos + 1 if element in (1, 2) else _walk(data, pos, element, path + (i,), found)
        return pos
    if kind == 12:
        field_id = 0
        while data[pos]:
            delta, field_kind = data[pos] >> 4, data[pos] & 0x0F
            pos += 1
            if delta:
                field_id += delta
            else:
                raw, pos = _varint(data, pos)
                field_id = (raw >> 1) ^ -(raw & 1)
            pos = _walk(data, pos, field_kind, path + (field_id,), found)
        return pos + 1
    raise ValueError(f"Thrift type {kind} is not in a parquet footer this helper reads")


def set_footer_int(data: bytes, path: tuple, value: int) -> bytes:
    """``data`` (a whole parquet file) with the footer's integer at ``path`` set to ``value``."""
    length = struct.unpack("<I", data[-8:-4])[0]
    start = len(data) - 8 - length
    found: dict = {}
    _walk(data, start, 12, (), found)
    a, b = found[path]
    footer = data[start:a] + _encode_varint((value << 1) ^ (value >> 63)) + data[b:-8]
    return data[:start] + footer + struct.pack("<I", len(footer)) + b"PAR1"
