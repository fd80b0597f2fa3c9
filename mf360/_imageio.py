"""Reading RGB images, fastest decoder first: one place for the choice (docs/benchmarks.md).

For an 8-bit RGB, non-interlaced PNG (what KITTI-360's cameras write), mf360's own decoder
(`mf360._png`: ISA-L or zlib inflate, a numba kernel for the filters) when numba is installed.
When the caller needs only the top `rows` rows (the crop camera mode reads rows 0-1013 of the
1400-row fish-eyes), it stops inflating after the last of them. Without numba, `pyspng` (libspng)
decodes such PNGs whole when it is installed. Every other image (other bit depths, palettes, grey,
alpha, interlacing, JPEG), and every image without either, goes through `cv2.imread` + BGR -> RGB.
All paths give the same pixels (tests compare them on the real fish-eye image and on converted
shards).

Every path reads the file the same bounded way (`mf360._files.read_regular`: a regular file of at
most `MAX_IMAGE_BYTES`) and checks the header before any decoder allocates: a PNG's IHDR (any
colour type) or a JPEG's frame header gives the size, which must be the `size` the caller expects
(the calibration's) and at most `MAX_PIXELS`; a PNG's chunks are walked first and an unknown
critical chunk refused. Any error of a decoder (a `cv2.error` too) is an `ImageError` naming the file.

`DECODER` (environment variable MF360_IMAGE_DECODER) forces a path: "auto" (the above), "mf360"
(mf360's decoder; needs numba), "spng" (pyspng, whole images) or "cv2".
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from types import ModuleType

import numpy as np

from mf360 import _png
from mf360._files import MAX_IMAGE_BYTES, read_regular

DECODER: str = os.environ.get("MF360_IMAGE_DECODER", "auto")
DECODERS = ("auto", "mf360", "spng", "cv2")
MAX_PIXELS = 1 << 26  # without an expected size: 64 Mpixel (192 MB as RGB); libpng allows 1e6 x 1e6


class ImageError(ValueError):
    """An image that cannot be read or decoded; the message names the file."""


class ImageSizeError(ImageError):
    """An image whose header declares another size than the caller expects (nothing decoded).

    Attributes:
        width, height: what the header declares.
    """

    def __init__(self, message: str, width: int, height: int) -> None:
        super().__init__(message)
        self.width, self.height = width, height


@functools.cache
def _pyspng() -> ModuleType | None:
    try:
        import pyspng
    except ImportError:
        return None
    return pyspng


def check_decoder() -> None:
    """Raise ValueError (naming MF360_IMAGE_DECODER) for an unknown or unusable `DECODER`."""
    if DECODER not in DECODERS:
        raise ValueError(
            f"MF360_IMAGE_DECODER must be one of {', '.join(DECODERS)}, got {DECODER!r}"
        )
    if DECODER == "mf360" and _png.unfilter_kernel() is None:
        raise ValueError("MF360_IMAGE_DECODER=mf360 needs numba, which cannot be imported")


def read_rgb(
    path: str | os.PathLike[str], rows: int | None = None, size: tuple[int, int] | None = None
) -> np.ndarray:
    """Read an image as RGB.

    Args:
        path: the image file (PNG fastest; anything cv2 reads works).
        rows: only rows [0, rows) are needed; the rows below may be left 0. None: all rows.
        size: the (H, W) the image must have (a calibration's image size); checked against the
            file's header before decoding. None: any size up to `MAX_PIXELS`.
    Returns:
        (H, W, 3) uint8 RGB, full size whatever `rows`.
    Raises:
        ImageSizeError: the header (or, for a format without a known header, the decoded image)
            declares another size than `size`, or more than `MAX_PIXELS`.
        ImageError: missing, unreadable, not a regular file, too large, empty or corrupt file.
        ValueError: an unknown `DECODER`, or "mf360" without numba.
    """
    check_decoder()
    path = Path(path)
    data = read_regular(path, MAX_IMAGE_BYTES, "image", ImageError)
    declared = header_size(data)
    if declared is not None:
        _check_size(path, declared, size)
    if data.startswith(_png.SIGNATURE):
        try:
            _png.check_chunks(data)
        except _png.PngError as err:
            raise ImageError(f"{path}: cannot decode the image (corrupt PNG: {err})") from None
    own = DECODER in ("auto", "mf360") and _png.unfilter_kernel() is not None
    spng = _pyspng() if DECODER in ("auto", "spng") and not own else None
    if (own or spng is not None) and _png.rgb8_size(data) is not None:
        try:
            image = _png.decode_rgb8(data, rows) if own else _spng_rgb(spng, data)
        except _png.PngError as err:
            raise ImageError(f"{path}: cannot decode the image (corrupt PNG: {err})") from None
    else:
        image = _read_cv2(path, data)
    if declared is None:  # a format whose header mf360 does not read: checked after decoding
        _check_size(path, (image.shape[1], image.shape[0]), size)
    return image


def header_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) a PNG's IHDR or a JPEG's frame header declares; None for other formats
    (or a JPEG whose frame header is not found in its first segments)."""
    png = _png.png_size(data)
    if png is not None:
        return png
    if data[:2] == b"\xff\xd8":
        return _jpeg_size(data)
    return None


# JPEG start-of-frame markers (baseline, progressive, lossless, ...): not DHT, JPG, DAC.
_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker in _SOF and pos + 9 <= len(data):
            height = int.from_bytes(data[pos + 5 : pos + 7], "big")
            width = int.from_bytes(data[pos + 7 : pos + 9], "big")
            return width, height
        if marker == 0xDA or length < 2:  # start of scan before a frame header: not readable here
            return None
        pos += 2 + length
    return None


def _check_size(path: Path, declared: tuple[int, int], size: tuple[int, int] | None) -> None:
    width, height = declared
    if size is not None:
        if (height, width) != tuple(size):
            raise ImageSizeError(
                f"{path}: image is {width}x{height}, expected {size[1]}x{size[0]}", width, height
            )
    elif width * height > MAX_PIXELS or width == 0 or height == 0:
        raise ImageSizeError(
            f"{path}: the image declares {width}x{height} pixels (at most {MAX_PIXELS:,})",
            width,
            height,
        )


def _spng_rgb(spng: ModuleType, data: bytes) -> np.ndarray:
    try:
        return spng.load(data, format="RGB")
    except Exception as err:  # libspng reports errors as plain exceptions
        raise _png.PngError(str(err)) from None


def _read_cv2(path: Path, data: bytes) -> np.ndarray:
    import cv2

    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if image is None:
            raise ImageError(f"{path}: cannot decode the image (empty or corrupt)")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    except cv2.error as err:  # OpenCV's own limits and decoder failures: one line, not a traceback
        text = " ".join(str(err).split())[-160:]
        raise ImageError(f"{path}: cannot decode the image (OpenCV: {text})") from None
