"""Reading RGB images, fastest decoder first: one place for the choice (docs/benchmarks.md).

For an 8-bit RGB, non-interlaced PNG (what KITTI-360's cameras write), mf360's own decoder
(`mf360._png`: ISA-L or zlib inflate, a numba kernel for the filters) when numba is installed.
When the caller needs only the top `rows` rows (the crop camera mode reads rows 0-1013 of the
1400-row fish-eyes), it stops inflating after the last of them. Without numba, `pyspng` (libspng)
decodes such PNGs whole when it is installed. Every other image (other bit depths, palettes, grey,
alpha, interlacing, JPEG), and every image without either, goes through `cv2.imread` + BGR -> RGB.
All paths give the same pixels (tests compare them on the real fish-eye image and on converted
shards).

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

DECODER: str = os.environ.get("MF360_IMAGE_DECODER", "auto")
DECODERS = ("auto", "mf360", "spng", "cv2")


class ImageError(ValueError):
    """An image that cannot be read or decoded; the message names the file."""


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


def read_rgb(path: str | os.PathLike[str], rows: int | None = None) -> np.ndarray:
    """Read an image as RGB.

    Args:
        path: the image file (PNG fastest; anything cv2 reads works).
        rows: only rows [0, rows) are needed; the rows below may be left 0. None: all rows.
    Returns:
        (H, W, 3) uint8 RGB, full size whatever `rows`.
    Raises:
        ImageError: missing, unreadable, empty or corrupt file.
        ValueError: an unknown `DECODER`, or "mf360" without numba.
    """
    check_decoder()
    path = Path(path)
    own = DECODER in ("auto", "mf360") and _png.unfilter_kernel() is not None
    spng = _pyspng() if DECODER in ("auto", "spng") and not own else None
    if own or spng is not None:
        try:
            data = path.read_bytes()
        except OSError as err:
            raise ImageError(f"{path}: cannot read the image: {err.strerror or err}") from None
        if _png.rgb8_size(data) is not None:
            try:
                return _png.decode_rgb8(data, rows) if own else _spng_rgb(spng, data)
            except _png.PngError as err:
                raise ImageError(f"{path}: cannot decode the image (corrupt PNG: {err})") from None
        return _read_cv2(path, data)  # the bytes already read
    return _read_cv2(path)


def _spng_rgb(spng: ModuleType, data: bytes) -> np.ndarray:
    try:
        return spng.load(data, format="RGB")
    except Exception as err:  # libspng reports errors as plain exceptions
        raise _png.PngError(str(err)) from None


def _read_cv2(path: Path, data: bytes | None = None) -> np.ndarray:
    import cv2

    if data is None:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    else:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if image is None:
        raise ImageError(f"{path}: cannot decode the image (missing, empty or corrupt)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
