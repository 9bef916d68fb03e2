"""What a parquet file's pages say they decompress to, read from their headers before pyarrow reads the pages.

pyarrow sizes its buffers by what a file declares: a row group's ``num_rows`` (it allocates that many values a
column up front) and each page header's ``uncompressed_page_size`` (the buffer a page is decompressed into, which the
page must then fill). The footer's ``total_uncompressed_size`` of a column chunk is only a summary that pyarrow never
checks, so a file can say there that it is small while its pages decompress to gigabytes. The page headers are the
sizes pyarrow holds a file to; this module reads them (Thrift compact protocol, the parquet format's encoding) so
that a reader can refuse a file before its pages are decompressed.

Why here and not a library: pyarrow exposes no page header, and fastparquet's Thrift reader (``cencoding``, the one
library that reads them) does not bounds-check its reads (``NumpyIO.read_byte``), which is unsafe on the hostile
files this module exists to refuse. Every read below is checked against the chunk's end.
"""

from __future__ import annotations

from typing import NamedTuple

#: Thrift compact protocol type ids (parquet-format's encoding of its footer and page headers).
_BOOL_TRUE, _BOOL_FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT = range(1, 13)
#: PageHeader's field ids (parquet.thrift): the two sizes of a page.
_UNCOMPRESSED_PAGE_SIZE, _COMPRESSED_PAGE_SIZE = 2, 3
#: Structs nested deeper than this are no page header: refused rather than followed (a recursion bound).
_MAX_DEPTH = 16


class MalformedPage(ValueError):
    """A page header that cannot be read (truncated, or not Thrift); its message says where."""


class ChunkPages(NamedTuple):
    """The pages of one column chunk: how many, and the bytes they decompress to by their headers."""

    num_pages: int
    uncompressed_bytes: int


def chunk_pages(data: bytes | memoryview, start: int, length: int) -> ChunkPages:
    """Walk the pages of the column chunk at ``data[start : start + length]`` (its first page header at ``start``).

    Parameters
    ----------
    data : the whole parquet file.
    start : the chunk's first page (its dictionary page where it has one, else its first data page).
    length : the chunk's ``total_compressed_size`` (page headers included), from the footer.

    Raises
    ------
    MalformedPage
        A header that runs past the chunk or the file, is not Thrift, or declares a negative size.
    """
    end = start + length
    if start < 0 or length < 0 or end > len(data):
        raise MalformedPage(f"column chunk at bytes {start}..{end} lies outside the file of {len(data)} bytes")
    pos, pages, total = start, 0, 0
    while pos < end:
        fields, header_end = _read_struct(data, pos, end)
        uncompressed, compressed = fields.get(_UNCOMPRESSED_PAGE_SIZE), fields.get(_COMPRESSED_PAGE_SIZE)
        if uncompressed is None or compressed is None or uncompressed < 0 or compressed < 0:
            raise MalformedPage(f"page header at byte {pos} declares no valid page sizes")
        pages, total, pos = pages + 1, total + uncompressed, header_end + compressed
    return ChunkPages(pages, total)


def _read_varint(data, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end:
            raise MalformedPage(f"page header runs past byte {end}")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if not byte & 0x80:
            return value, pos
        if shift > 70:
            raise MalformedPage(f"varint at byte {pos} is longer than 10 bytes")


def _zigzag(value: int) -> int:
    return (value >> 1) ^ -(value & 1)


def _read_struct(data, pos: int, end: int, depth: int = 0) -> tuple[dict[int, int], int]:
    """A struct's integer fields (id -> value) and the position after it; nested values are skipped."""
    if depth > _MAX_DEPTH:
        raise MalformedPage(f"structs nested deeper than {_MAX_DEPTH} at byte {pos}")
    fields: dict[int, int] = {}
    field_id = 0
    while True:
        if pos >= end:
            raise MalformedPage(f"page header runs past byte {end}")
        head = data[pos]
        pos += 1
        if head == 0:
            return fields, pos
        delta, kind = head >> 4, head & 0x0F
        if delta:
            field_id += delta
        else:
            raw, pos = _read_varint(data, pos, end)
            field_id = _zigzag(raw)
        if kind in (_I16, _I32, _I64):
            raw, pos = _read_varint(data, pos, end)
            fields[field_id] = _zigzag(raw)
        else:
            pos = _skip(data, pos, end, kind, depth)


def _skip(data, pos: int, end: int, kind: int, depth: int) -> int:
    """The position after a value of Thrift compact ``kind`` at ``pos``."""
    if depth > _MAX_DEPTH:
        raise MalformedPage(f"values nested deeper than {_MAX_DEPTH} at byte {pos}")
    if kind in (_BOOL_TRUE, _BOOL_FALSE):  # a struct field's bool is in its type id
        return pos
    if kind == _BYTE:
        return pos + 1
    if kind in (_I16, _I32, _I64):
        return _read_varint(data, pos, end)[1]
    if kind == _DOUBLE:
        return pos + 8
    if kind == _BINARY:
        size, pos = _read_varint(data, pos, end)
        return pos + size
    if kind == _STRUCT:
        return _read_struct(data, pos, end, depth + 1)[1]
    if kind in (_LIST, _SET):
        if pos >= end:
            raise MalformedPage(f"page header runs past byte {end}")
        head = data[pos]
        pos += 1
        size, element = head >> 4, head & 0x0F
        if size == 15:
            size, pos = _read_varint(data, pos, end)
        for _ in range(size):
            # A list's bools take a byte each; bounded by ``end``, so a huge declared size cannot spin.
            pos = pos + 1 if element in (_BOOL_TRUE, _BOOL_FALSE) else _skip(data, pos, end, element, depth + 1)
            if pos > end:
                raise MalformedPage(f"page header runs past byte {end}")
        return pos
    if kind == _MAP:
        size, pos = _read_varint(data, pos, end)
        if size:
            if pos >= end:
                raise MalformedPage(f"page header runs past byte {end}")
            types = data[pos]
            pos += 1
            for _ in range(size):
                pos = _skip(data, pos, end, types >> 4, depth + 1)
                pos = _skip(data, pos, end, types & 0x0F, depth + 1)
                if pos > end:
                    raise MalformedPage(f"page header runs past byte {end}")
        return pos
    raise MalformedPage(f"unknown Thrift type {kind} at byte {pos}")
