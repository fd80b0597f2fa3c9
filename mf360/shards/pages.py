"""Decoding a tensor column chunk straight from its Parquet data pages (the loader's fast path).

Arrow's Parquet reader rebuilds a list column from one repetition and one definition level per
value, which costs the `array` encoding about twice the CPU of `fixed_size_binary`, and a uint8
leaf is stored as INT32 (Parquet has no 8-bit type), ten times (docs/benchmarks.md). A tensor
column is dense, so its levels say nothing the shape does not: this module skips them. For each
data page (v1: ``[rep levels][def levels][values]`` after decompression, each level run prefixed
by its byte length) it checks the page holds exactly its values (a null would leave fewer) and
copies them into one (rows, *shape) array:

- PLAIN: the little-endian values (FLOAT, INT32, INT64, or the bytes of a FIXED_LEN_BYTE_ARRAY);
- BYTE_STREAM_SPLIT: byte k of every value in stream k; for a 1-byte dtype stored as INT32 (the
  writer's choice for uint8 leaves) stream 0 is the array and the three zero streams cost zstd
  almost nothing.

v2 data pages (pyarrow 27's default; mf360's writer pins v1) store the levels uncompressed before
the values, their byte lengths in the page header, and may leave a page's values uncompressed; they
take the same path. Anything else (dictionary pages, other codecs or encodings, a page with nulls)
returns None and the caller decodes with Arrow. The bytes are trusted only after the shard's digests
matched (`mf360.shards.verified_shard`); page CRC-32s are checked on request.
"""

from __future__ import annotations

import zlib
from typing import Any

import numpy as np
import pyarrow as pa

from mf360.shards.record import TensorSpec

# Thrift compact protocol type ids (the encoding of Parquet page headers).
_TRUE, _FALSE, _BYTE, _I16, _I32, _I64, _DOUBLE, _BINARY, _LIST, _SET, _MAP, _STRUCT = range(1, 13)
_DATA_PAGE, _DATA_PAGE_V2 = 0, 3  # PageType (a v2 header is field 8)
_PLAIN, _RLE, _BYTE_STREAM_SPLIT = 0, 3, 9  # Encoding
_CODECS = {"ZSTD": pa.Codec("zstd"), "UNCOMPRESSED": None}
_WIDTH = {"FLOAT": 4, "DOUBLE": 8, "INT32": 4, "INT64": 8}


class _Unsupported(Exception):
    """A layout this module does not decode (the caller falls back to Arrow)."""


def _varint(data: memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def _skip(data: memoryview, pos: int, kind: int) -> int:
    if kind in (_TRUE, _FALSE):
        return pos
    if kind == _BYTE:
        return pos + 1
    if kind in (_I16, _I32, _I64):
        return _varint(data, pos)[1]
    if kind == _DOUBLE:
        return pos + 8
    if kind == _BINARY:
        size, pos = _varint(data, pos)
        return pos + size
    if kind in (_LIST, _SET):
        head = data[pos]
        pos += 1
        size = head >> 4
        if size == 15:
            size, pos = _varint(data, pos)
        for _ in range(size):
            pos = _skip(data, pos, head & 0x0F)
        return pos
    if kind == _STRUCT:
        return _struct(data, pos)[1]
    raise _Unsupported(f"thrift type {kind}")  # maps never occur in page headers


def _struct(data: memoryview, pos: int) -> tuple[dict[int, Any], int]:
    """One compact-protocol struct at `pos` -> ({field id: int, bool or nested dict}, end)."""
    out: dict[int, Any] = {}
    field_id = 0
    while True:
        head = data[pos]
        pos += 1
        if head == 0:
            return out, pos
        kind, delta = head & 0x0F, head >> 4
        if delta:
            field_id += delta
        else:
            raw, pos = _varint(data, pos)
            field_id = (raw >> 1) ^ -(raw & 1)
        if kind in (_I16, _I32, _I64):
            raw, pos = _varint(data, pos)
            out[field_id] = (raw >> 1) ^ -(raw & 1)
        elif kind in (_TRUE, _FALSE):
            out[field_id] = kind == _TRUE
        elif kind == _STRUCT:
            out[field_id], pos = _struct(data, pos)
        else:
            pos = _skip(data, pos, kind)


def _skip_levels(page: memoryview, pos: int, max_level: int, encoding: int) -> int:
    if max_level == 0:
        return pos
    if encoding != _RLE:
        raise _Unsupported("levels not RLE")
    return pos + 4 + int.from_bytes(page[pos : pos + 4], "little")


def _page_values(
    header: dict[int, Any],
    body: memoryview,
    size: int,
    codec: pa.Codec | None,
    levels: tuple[int, int],
) -> tuple[memoryview, int, int, int]:
    """A data page's (uncompressed bytes, offset of its values, value count, value encoding)."""
    if header.get(1) == _DATA_PAGE and 5 in header:
        info = header[5]  # DataPageHeader: levels and values compressed together
        page = memoryview(codec.decompress(body, decompressed_size=size)) if codec else body
        start = _skip_levels(page, 0, levels[0], info.get(4))  # repetition, then definition
        start = _skip_levels(page, start, levels[1], info.get(3))
        return page, start, info[1], info[2]
    if header.get(1) == _DATA_PAGE_V2 and 8 in header:
        info = header[8]  # DataPageHeaderV2: the levels come first, uncompressed, lengths given
        if info.get(2, 0):
            raise _Unsupported("a page with nulls")
        skip = info.get(5, 0) + info.get(6, 0)
        values = body[skip:]
        if codec and info.get(7, True):  # is_compressed defaults to true
            values = memoryview(codec.decompress(values, decompressed_size=size - skip))
        return values, 0, info[1], info[4]
    raise _Unsupported("not a data page")


def decode_tensor_chunk(
    data: memoryview,
    column: Any,
    max_repetition: int,
    max_definition: int,
    spec: TensorSpec,
    rows: int,
    check_crc: bool = False,
) -> np.ndarray | None:
    """The (rows, *shape) array of one tensor column chunk, or None for a layout decoded by Arrow.

    Args:
        data: the whole shard file (verified).
        column: its `pyarrow.parquet.ColumnChunkMetaData` (the leaf of the tensor column).
        max_repetition, max_definition: the leaf's Parquet level maxima.
        spec: shape and dtype of one row's tensor.
        rows: rows in the row group.
        check_crc: verify each page's CRC-32.

    Raises:
        ValueError: a CRC-32 mismatch or a malformed page header.
    """
    try:
        return _decode(data, column, (max_repetition, max_definition), spec, rows, check_crc)
    except _Unsupported:
        return None
    except IndexError:  # a header running past the file: only unverified bytes can do that
        raise ValueError("malformed page header") from None


def _decode(
    data: memoryview,
    column: Any,
    levels: tuple[int, int],
    spec: TensorSpec,
    rows: int,
    check_crc: bool,
) -> np.ndarray:
    if column.has_dictionary_page or column.compression not in _CODECS:
        raise _Unsupported("dictionary page or codec")
    codec = _CODECS[column.compression]
    dtype = np.dtype(spec.dtype).newbyteorder("<")
    physical = column.physical_type
    # Arrow's memory pool, not numpy's malloc: it keeps freed blocks, where a fresh multi-MB
    # malloc is mapped anew and page-faulted in for every row group (twice the loader's faults).
    count_all = rows * int(np.prod(spec.shape))
    out = np.frombuffer(pa.allocate_buffer(count_all * dtype.itemsize), dtype=dtype)
    # `widened`: a 1-byte dtype stored as INT32; else a Parquet value is `width` bytes of `out`.
    widened = physical == "INT32" and dtype.itemsize == 1
    if physical == "FIXED_LEN_BYTE_ARRAY":  # the binary encoding: one value per row
        width, total = spec.nbytes, rows
    elif (_WIDTH.get(physical) == dtype.itemsize or widened) and (
        physical in ("FLOAT", "DOUBLE")
    ) == (dtype.kind == "f"):
        width, total = _WIDTH[physical], out.size
    else:
        raise _Unsupported(f"{physical} for {dtype}")
    raw = out.view(np.uint8)
    pos, end, filled = (
        column.data_page_offset,
        column.data_page_offset + column.total_compressed_size,
        0,
    )
    while pos < end:
        header, body_start = _struct(data, pos)
        size, stored = header[2], header[3]
        body = data[body_start : body_start + stored]
        pos = body_start + stored
        if check_crc and 4 in header and zlib.crc32(body) != header[4] & 0xFFFFFFFF:
            raise ValueError(f"page at byte {body_start}: CRC-32 mismatch")
        page, start, count, encoding = _page_values(header, body, size, codec, levels)
        if len(page) - start != count * width or filled + count > total:
            raise _Unsupported("a page with nulls or a foreign layout")
        values = np.frombuffer(page, dtype=np.uint8, count=count * width, offset=start)
        if encoding == _PLAIN and not widened:
            raw[filled * width : (filled + count) * width] = values
        elif encoding == _PLAIN:
            out[filled : filled + count] = values.view("<i4")
        elif encoding == _BYTE_STREAM_SPLIT:
            streams = values.reshape(width, count)  # stream k: byte k of every value
            if widened:  # stream 0 holds the values (little-endian), the others are zero
                raw[filled : filled + count] = streams[0]
            else:
                raw.reshape(-1, width)[filled : filled + count] = streams.T
        else:
            raise _Unsupported(f"encoding {encoding}")
        filled += count
    if filled != total:
        raise _Unsupported(f"{filled} values, {total} expected")
    return out.reshape((rows, *spec.shape))
