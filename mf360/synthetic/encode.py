"""The bytes of the synthetic world's files: PNG images, debug arrays, point label words."""

from __future__ import annotations

import io

import numpy as np


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes (deterministic for a given libpng / zlib)."""
    import cv2

    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1]
    )
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def npy_bytes(array: np.ndarray) -> bytes:
    """An array as the bytes of a `.npy` file."""
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def scan_bytes(points: np.ndarray) -> bytes:
    """(N, 4) float32 x, y, z, intensity -> a KITTI `.bin` scan (little-endian float32)."""
    return points.astype("<f4").tobytes()


def label_bytes(words: np.ndarray) -> bytes:
    """(N,) uint32 label words -> a `.label` file (little-endian uint32 per point)."""
    return np.asarray(words, dtype="<u4").tobytes()
