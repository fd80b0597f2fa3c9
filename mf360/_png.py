"""mf360's own decoder of 8-bit RGB PNGs: the chunks checked, the image data inflated, the filters
reversed by a numba kernel (`mf360._png_filters`).

The decoder KITTI-360's fish-eyes and perspective images need, and faster than libspng on them
(docs/benchmarks.md): zlib streams are inflated by ISA-L (`isal`) when it is installed, else by
Python's zlib; with `rows`, inflating stops after the last scanline needed. Every chunk's CRC-32 is
checked, the image data's Adler-32 too when the whole image is decoded. Anything but an 8-bit RGB
non-interlaced PNG is left to the caller (`decode_rgb8` returns None).

Before any decoder allocates, `png_size` reads the width and height of any PNG from its IHDR,
so the caller can refuse an image whose header disagrees with its calibration (a 52 kB file may
declare 60000 x 60000 pixels); `check_chunks` refuses, as libpng does, a critical chunk this
decoder does not know (its first letter upper case: the image cannot be shown without it).
"""

from __future__ import annotations

import functools
import struct
import zlib
from types import ModuleType

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
KNOWN_CRITICAL = (b"IHDR", b"PLTE", b"IDAT", b"IEND")
MAX_CHUNK_BYTES = (1 << 31) - 1  # the PNG specification's limit on a chunk's length


class PngError(ValueError):
    """A corrupt or truncated PNG (the message says what is wrong, not which file)."""


@functools.cache
def unfilter_kernel() -> ModuleType | None:
    """The numba kernel module, or None without numba."""
    try:
        from mf360 import _png_filters
    except ImportError:
        return None
    return _png_filters


@functools.cache
def _inflate_module() -> ModuleType:
    """ISA-L's zlib-compatible module when installed (2.5x faster than Python's zlib at
    inflating the fish-eyes, tools/bench_decode.py), else zlib."""
    try:
        from isal import isal_zlib
    except ImportError:
        return zlib
    return isal_zlib


def png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the IHDR of any PNG (any colour type or depth), None for a file that
    does not start like a PNG (another format)."""
    if len(data) < 33 or not data.startswith(SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _chunk_at(data: bytes, pos: int) -> tuple[bytes, int]:
    """(type, end of payload) of the chunk at `pos`; PngError when it is truncated or unknown
    and critical."""
    if pos + 8 > len(data):
        raise PngError("the file ends before its IEND chunk (truncated)")
    (length,) = struct.unpack_from(">I", data, pos)
    kind = bytes(data[pos + 4 : pos + 8])
    name = kind.decode("latin-1")
    if length > MAX_CHUNK_BYTES:
        raise PngError(f"its {name!r} chunk at byte {pos} declares {length:,} bytes")
    if not kind.isalpha():
        raise PngError(f"the chunk at byte {pos} has no valid type ({kind!r})")
    if kind[0:1].isupper() and kind not in KNOWN_CRITICAL:
        raise PngError(f"it has an unknown critical chunk {name!r} (libpng refuses it too)")
    end = pos + 8 + length
    if end + 4 > len(data):
        raise PngError(f"the file ends inside its {name} chunk (truncated)")
    return kind, end


def check_chunks(data: bytes) -> None:
    """Walk a PNG's chunks up to IEND (PngError: truncated, or an unknown critical chunk)."""
    pos = len(SIGNATURE)
    while True:
        kind, end = _chunk_at(data, pos)
        if kind == b"IEND":
            return
        pos = end + 4


def rgb8_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of an 8-bit RGB non-interlaced PNG, else None."""
    if len(data) < 33 or not data.startswith(SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width, height, *layout = struct.unpack(">IIBBBBB", data[16:29])
    # bit depth 8, colour type 2 (RGB), deflate, standard filters, no interlacing
    if tuple(layout) != (8, 2, 0, 0, 0) or width == 0 or height == 0:
        return None
    return width, height


def _image_data(data: bytes) -> bytes:
    """The concatenated IDAT payloads, every chunk's CRC checked up to IEND."""
    crc32 = _inflate_module().crc32  # ISA-L's is the faster one
    view = memoryview(data)
    parts: list[memoryview] = []
    pos = len(SIGNATURE)
    while True:
        kind, end = _chunk_at(data, pos)
        name = kind.decode("latin-1")
        (crc,) = struct.unpack_from(">I", data, end)
        if crc32(view[pos + 4 : end]) != crc:
            raise PngError(f"the CRC of its {name} chunk at byte {pos} does not match")
        if kind == b"IDAT":
            parts.append(view[pos + 8 : end])
        elif kind == b"IEND":
            return b"".join(parts)
        pos = end + 4


def decode_rgb8(data: bytes, rows: int | None = None) -> np.ndarray | None:
    """Decode an 8-bit RGB PNG.

    Args:
        data: the file's bytes.
        rows: only rows [0, rows) are needed (the others are left 0); None: all rows.
    Returns:
        (H, W, 3) uint8 RGB; None when `data` is not an 8-bit RGB non-interlaced PNG, or numba is
        absent (another decoder's job).
    Raises:
        PngError: corrupt or truncated image.
    """
    size = rgb8_size(data)
    kernel = unfilter_kernel()
    if size is None or kernel is None:
        return None
    width, height = size
    top = height if rows is None else max(1, min(rows, height))
    line = 1 + 3 * width  # the filter type byte, then the row
    inflate = _inflate_module()
    inflater = inflate.decompressobj()
    try:
        scanlines = inflater.decompress(_image_data(data), top * line)
    except inflate.error as err:
        raise PngError(f"its image data does not inflate: {err}") from None
    if len(scanlines) < top * line:
        raise PngError(f"its image data ends after {len(scanlines) // line} of {height} rows")
    if top == height and not inflater.eof:
        try:  # the whole image: the stream must end here (its Adler-32 checked)
            inflater.decompress(inflater.unconsumed_tail, 1)
        except inflate.error as err:
            raise PngError(f"its image data does not inflate: {err}") from None
        if not inflater.eof:
            raise PngError("its image data does not end after the last row")
    image = np.empty((height, width, 3), np.uint8)
    image[top:] = 0  # the kernel writes rows [0, top)
    raw = np.frombuffer(scanlines, np.uint8).reshape(top, line)
    bad = kernel.unfilter_rgb8(raw, image)
    if bad >= 0:
        raise PngError(f"row {bad} has filter type {raw[bad, 0]} (PNG has 0 - 4)")
    return image
