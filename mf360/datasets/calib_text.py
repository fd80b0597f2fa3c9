"""The `KEY: numbers` calibration text of the KITTI family (KITTI-360, SemanticKITTI): reading,
numbers, rigid transforms.

Every error is a `CalibrationError` naming the file and, where one is at fault, the line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mf360.datasets.base import SourceError


class CalibrationError(SourceError):
    """A calibration file is missing or malformed; the message names the file (and line)."""


def format_matrix_line(matrix: np.ndarray) -> str:
    """12 floats of a (3,4) or (4,4) rigid transform, row-major, as in the KITTI-360 text files."""
    return " ".join(f"{v:.10f}" for v in np.asarray(matrix, dtype=np.float64)[:3, :4].ravel())


def read_text(path: Path) -> str:
    """The file as UTF-8 text (CalibrationError naming the file when it is missing or unreadable)."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read calibration file: {err}") from None


def parse_numbers(path: Path, lineno: int, text: str, count: int | None) -> np.ndarray:
    """Line `lineno` of `path`, `text`, as (count,) float64 finite numbers (any count when None)."""
    try:
        numbers = np.array([float(tok) for tok in text.split()], dtype=np.float64)
    except ValueError:
        bad = next(tok for tok in text.split() if not _is_float(tok))
        raise CalibrationError(f"{path}:{lineno}: {bad!r} is not a number") from None
    if count is not None and numbers.size != count:
        raise CalibrationError(f"{path}:{lineno}: expected {count} numbers, found {numbers.size}")
    if not np.all(np.isfinite(numbers)):
        raise CalibrationError(f"{path}:{lineno}: non-finite value in {text.strip()!r}")
    return numbers


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def rigid_transform(path: Path, lineno: int, numbers: np.ndarray) -> np.ndarray:
    """(12,) row-major 3x4 -> (4,4), checked to be a rotation (within calibration rounding)."""
    transform = np.eye(4)
    transform[:3, :4] = numbers.reshape(3, 4)
    rot = transform[:3, :3]
    if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
        raise CalibrationError(f"{path}:{lineno}: the 3x3 part is not a rotation matrix")
    return transform


def read_keyed_lines(path: str | Path) -> dict[str, tuple[str, int]]:
    """`KEY: values` lines (calib_cam_to_pose.txt, perspective.txt) -> {KEY: (values text, line)}."""
    path = Path(path)
    out: dict[str, tuple[str, int]] = {}
    for lineno, raw in enumerate(read_text(path).splitlines(), start=1):
        if not raw.strip():
            continue
        if ":" not in raw:
            raise CalibrationError(
                f"{path}:{lineno}: expected 'KEY: values', got {raw.strip()[:60]!r}"
            )
        key, value = raw.split(":", 1)
        out[key.strip()] = (value, lineno)
    return out
