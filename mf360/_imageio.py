"""Reading RGB images, fastest decoder first: one place for the choice (docs/benchmarks.md).

For an 8-bit RGB, non-interlaced PNG (what KITTI-360's fish-eyes are), `pyspng` (libspng) when it
is installed: faster than cv2's libpng and RGB directly. When the caller needs only the top `rows`
rows (the crop camera mode reads rows 0-1013 of the 1400-row fish-eyes), libspng is handed the
file with its header's height set to `rows`: it inflates and unfilters those rows and stops, never
reading the rest of the image data (chunk CRCs of what it reads are still checked). Every other
image (other bit depths, palettes, grey, alpha, interlacing, JPEG), and every image without
pyspng, goes through `cv2.imread` + BGR -> RGB. All paths give the same pixels (tests compare
them on the real fish-eye image and on converted shards).

`DECODER` (environment variable MF360_IMAGE_DECODER) forces a path: "auto" (the above), "spng"
(pyspng, whole images only) or "cv2".
"""

from __future__ import annotations

import functools
import os
import struct
import zlib
from pathlib import Path
from types import ModuleType

import numpy as np

DECODER: str = os.environ.get("MF360_IMAGE_DECODER", "auto")
DECODERS = ("auto", "spng", "cv2")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class ImageError(ValueError):
    """An image that cannot be read or decoded; the message names the file."""


@functools.cache
def _pyspng() -> ModuleType | None:
    try:
        import pyspng
    except ImportError:
        return None
    return pyspng


def read_rgb(path: str | os.PathLike[str], rows: int | None = None) -> np.ndarray:
    """Read an image as RGB.

    Args:
        path: the image file (PNG fastest; anything cv2 reads works).
        rows: only rows [0, rows) are needed; the rows below may be left 0. None: all rows.
    Returns:
        (H, W, 3) uint8 RGB, full size whatever `rows`.
    Raises:
        ImageError: missing, unreadable, empty or corrupt file.
    """
    if DECODER not in DECODERS:
        raise ValueError(f"MF360_IMAGE_DECODER must be one of {DECODERS}, got {DECODER!r}")
    path = Path(path)
    spng = _pyspng() if DECODER != "cv2" else None
    if spng is not None:
        try:
            data = path.read_bytes()
        except OSError as err:
            raise ImageError(f"{path}: cannot read the image: {err.strerror or err}") from None
        size = _rgb8_png_size(data)
        if size is not None:
            width, height = size
            top = height if rows is None or DECODER == "spng" else max(1, min(rows, height))
            try:
                if top == height:
                    return spng.load(data, format="RGB")
                image = np.zeros((height, width, 3), np.uint8)  # untouched pages stay unmapped
                image[:top] = spng.load(_with_height(data, top), format="RGB")
                return image
            except Exception as err:  # libspng reports errors as plain exceptions
                raise ImageError(f"{path}: cannot decode the image (corrupt PNG: {err})") from None
    return _read_cv2(path)


def _read_cv2(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ImageError(f"{path}: cannot decode the image (missing, empty or corrupt)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _rgb8_png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) of an 8-bit RGB non-interlaced PNG, else None (cv2's job)."""
    if len(data) < 33 or not data.startswith(_PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width, height, *layout = struct.unpack(">IIBBBBB", data[16:29])
    # bit depth 8, colour type 2 (RGB), deflate, standard filters, no interlacing
    if tuple(layout) != (8, 2, 0, 0, 0) or width == 0 or height == 0:
        return None
    return width, height


def _with_height(data: bytes, rows: int) -> bytes:
    """The PNG with its IHDR height (and that chunk's CRC) set to `rows`: a decoder of it reads
    the first `rows` scanlines of the image data and ignores the rest."""
    ihdr = bytearray(data[12:29])  # chunk type + 13 bytes of fields
    ihdr[8:12] = struct.pack(">I", rows)
    return data[:12] + bytes(ihdr) + struct.pack(">I", zlib.crc32(ihdr)) + data[33:]
