"""KITTI-360 calibration files, parsed exactly as they are on disk.

Files in `calibration/` (see the KITTI-360 devkit and `docs/conventions.md`):

- `calib_cam_to_pose.txt`: lines `image_0X: 12 floats` (3x4 row-major, camera X -> GPS/IMU pose frame),
  with a trailing space.
- `calib_cam_to_velo.txt`: one line of 12 floats, unrectified camera 0 -> Velodyne.
- `calib_sick_to_velo.txt`: one line of 12 floats, SICK -> Velodyne.
- `perspective.txt`: KITTI-style `KEY: numbers` lines for the two perspective cameras.
- `image_02.yaml`, `image_03.yaml`: OpenCV-YAML (`%YAML:1.0` first line, `key:value` without a space in
  places, nested sections by indentation) holding the MEI fish-eye model.

Every error names the file and, where one is at fault, the line.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FISHEYE_CAMERAS = (2, 3)
PERSPECTIVE_CAMERAS = (0, 1)
ALL_CAMERAS = (0, 1, 2, 3)


class CalibrationError(ValueError):
    """A calibration file is missing or malformed; the message names the file (and line)."""


@dataclass(frozen=True)
class FisheyeIntrinsics:
    """One MEI fish-eye camera as stored in `image_02.yaml` / `image_03.yaml`.

    `gamma1, gamma2, u0, v0` are in pixels; `xi` is the mirror parameter; `k1, k2` radial and
    `p1, p2` tangential distortion of the normalised image plane.
    """

    camera_name: str
    width: int
    height: int
    xi: float
    k1: float
    k2: float
    p1: float
    p2: float
    gamma1: float
    gamma2: float
    u0: float
    v0: float

    def scaled(self, image_size: int) -> FisheyeIntrinsics:
        """The same camera rendered at `image_size` x `image_size` pixels (square sensors only).

        Focal lengths and principal point scale with the image; the distortion and mirror
        parameters act on the normalised plane and do not change.
        """
        if self.width != self.height:
            raise ValueError(
                f"{self.camera_name}: scaling needs a square image, got {self.width}x{self.height}"
            )
        if image_size <= 0:
            raise ValueError(f"image_size must be positive, got {image_size}")
        s = image_size / self.width
        # Plain scaling about the image corner; the half-pixel shift between centre conventions
        # ((u0 + 0.5) * s - 0.5) stays below 0.5 px and cancels when one file is used both ways.
        return dataclasses.replace(
            self,
            width=image_size,
            height=image_size,
            gamma1=self.gamma1 * s,
            gamma2=self.gamma2 * s,
            u0=self.u0 * s,
            v0=self.v0 * s,
        )


# (section, key, python type) of every value an MEI YAML must hold.
_MEI_FIELDS: tuple[tuple[str | None, str, type], ...] = (
    (None, "camera_name", str),
    (None, "image_width", int),
    (None, "image_height", int),
    ("mirror_parameters", "xi", float),
    ("distortion_parameters", "k1", float),
    ("distortion_parameters", "k2", float),
    ("distortion_parameters", "p1", float),
    ("distortion_parameters", "p2", float),
    ("projection_parameters", "gamma1", float),
    ("projection_parameters", "gamma2", float),
    ("projection_parameters", "u0", float),
    ("projection_parameters", "v0", float),
)


def parse_opencv_yaml(path: str | Path) -> dict[str, tuple[str, int]]:
    """Read the flat-or-one-level-nested OpenCV-YAML that KITTI-360 uses.

    Returns:
        `{"section.key" or "key": (raw value string, 1-based line number)}`.

    Handles the quirks of the real files: a `%YAML:1.0` directive, `key:value` without a space,
    sections opened by `name:` and continued by indented lines, `#` comments, optional `---`.
    """
    path = Path(path)
    text = _read_text(path)
    values: dict[str, tuple[str, int]] = {}
    section: str | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip() or line.startswith("%") or line.strip() == "---":
            continue
        indented = line[0] in " \t"
        if ":" not in line:
            raise CalibrationError(f"{path}:{lineno}: expected 'key: value', got {raw.strip()!r}")
        key, value = (part.strip() for part in line.split(":", 1))
        if not key:
            raise CalibrationError(f"{path}:{lineno}: empty key in {raw.strip()!r}")
        if not indented:
            section = None
        if value == "":
            if indented:
                raise CalibrationError(
                    f"{path}:{lineno}: nested sections are not supported: {raw.strip()!r}"
                )
            section = key
            continue
        if indented and section is None:
            raise CalibrationError(
                f"{path}:{lineno}: indented value outside any section: {raw.strip()!r}"
            )
        name = f"{section}.{key}" if indented else key
        if name in values:
            raise CalibrationError(
                f"{path}:{lineno}: duplicate key {name!r} (first on line {values[name][1]})"
            )
        values[name] = (value.strip("\"'"), lineno)
    return values


def read_fisheye_yaml(path: str | Path) -> FisheyeIntrinsics:
    """Parse an MEI fish-eye calibration (`image_02.yaml`, `image_03.yaml`)."""
    path = Path(path)
    raw = parse_opencv_yaml(path)
    model = raw.get("model_type", ("MEI", 0))
    if model[0] != "MEI":
        raise CalibrationError(
            f"{path}:{model[1]}: model_type is {model[0]!r}, only MEI is supported"
        )
    out: dict[str, object] = {}
    for section, key, kind in _MEI_FIELDS:
        name = f"{section}.{key}" if section else key
        if name not in raw:
            where = f" in section '{section}'" if section else ""
            raise CalibrationError(f"{path}: missing key '{key}'{where}")
        text, lineno = raw[name]
        try:
            value = kind(text)
        except ValueError:
            raise CalibrationError(
                f"{path}:{lineno}: '{name}' is {text!r}, expected {kind.__name__}"
            ) from None
        if kind is float and not math.isfinite(value):
            raise CalibrationError(f"{path}:{lineno}: '{name}' is not finite: {text!r}")
        out[key] = value
    if out["image_width"] <= 0 or out["image_height"] <= 0:
        raise CalibrationError(
            f"{path}: image size must be positive, got {out['image_width']}x{out['image_height']}"
        )
    # Values that make no camera: focal lengths must be positive, the MEI mirror parameter >= 0.
    for name, bad, need in (
        ("projection_parameters.gamma1", out["gamma1"] <= 0, "> 0 (a focal length in pixels)"),
        ("projection_parameters.gamma2", out["gamma2"] <= 0, "> 0 (a focal length in pixels)"),
        ("mirror_parameters.xi", out["xi"] < 0, ">= 0 (the MEI mirror parameter)"),
    ):
        if bad:
            raise CalibrationError(
                f"{path}:{raw[name][1]}: '{name}' is {raw[name][0]}, it must be {need}"
            )
    return FisheyeIntrinsics(
        camera_name=str(out["camera_name"]),
        width=int(out["image_width"]),
        height=int(out["image_height"]),
        **{
            key: float(out[key])
            for key in ("xi", "k1", "k2", "p1", "p2", "gamma1", "gamma2", "u0", "v0")
        },
    )


def format_fisheye_yaml(intr: FisheyeIntrinsics) -> str:
    """The OpenCV-YAML text KITTI-360 ships for a fish-eye camera (same layout and quirks)."""
    return (
        "%YAML:1.0\n"
        "model_type: MEI\n"
        f"camera_name: {intr.camera_name}\n"
        f"image_width: {intr.width}\n"
        f"image_height: {intr.height}\n"
        "mirror_parameters:\n"
        f"   xi: {intr.xi:.16e}\n"
        "distortion_parameters:\n"
        f"   k1: {intr.k1:.16e}\n"
        f"   k2: {intr.k2:.16e}\n"
        f"   p1: {intr.p1:.16e}\n"
        f"   p2: {intr.p2:.16e}\n"
        "projection_parameters:\n"
        f"   gamma1: {intr.gamma1:.16e}\n"
        f"   gamma2: {intr.gamma2:.16e}\n"
        f"   u0: {intr.u0:.16e}\n"
        f"   v0: {intr.v0:.16e}\n"
    )


def write_fisheye_yaml(path: str | Path, intr: FisheyeIntrinsics) -> None:
    """Write `intr` as KITTI-360 does (atomically)."""
    from mf360._io import write_text_atomic

    write_text_atomic(path, format_fisheye_yaml(intr))


def format_matrix_line(matrix: np.ndarray) -> str:
    """12 floats of a (3,4) or (4,4) rigid transform, row-major, as in the KITTI-360 text files."""
    return " ".join(f"{v:.10f}" for v in np.asarray(matrix, dtype=np.float64)[:3, :4].ravel())


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise CalibrationError(f"{path}: cannot read calibration file: {err}") from None


def _parse_numbers(path: Path, lineno: int, text: str, count: int | None) -> np.ndarray:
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


def _rigid(path: Path, lineno: int, numbers: np.ndarray) -> np.ndarray:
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
    for lineno, raw in enumerate(_read_text(path).splitlines(), start=1):
        if not raw.strip():
            continue
        if ":" not in raw:
            raise CalibrationError(
                f"{path}:{lineno}: expected 'KEY: values', got {raw.strip()[:60]!r}"
            )
        key, value = raw.split(":", 1)
        out[key.strip()] = (value, lineno)
    return out


def read_cam_to_pose(path: str | Path) -> dict[int, np.ndarray]:
    """`calib_cam_to_pose.txt` -> {camera k: (4,4) camera k -> GPS/IMU pose frame}."""
    path = Path(path)
    entries = read_keyed_lines(path)
    out: dict[int, np.ndarray] = {}
    for k in ALL_CAMERAS:
        key = f"image_{k:02d}"
        if key not in entries:
            raise CalibrationError(f"{path}: missing line '{key}:'")
        text, lineno = entries[key]
        out[k] = _rigid(path, lineno, _parse_numbers(path, lineno, text, 12))
    return out


def read_single_transform(path: str | Path) -> np.ndarray:
    """A file holding one line of 12 floats (`calib_cam_to_velo.txt`) -> (4,4)."""
    path = Path(path)
    lines = [
        (i, line) for i, line in enumerate(_read_text(path).splitlines(), start=1) if line.strip()
    ]
    if not lines:
        raise CalibrationError(f"{path}: file is empty, expected one line of 12 numbers")
    if len(lines) > 1:
        raise CalibrationError(f"{path}:{lines[1][0]}: expected a single line of 12 numbers")
    lineno, text = lines[0]
    return _rigid(path, lineno, _parse_numbers(path, lineno, text, 12))


@dataclass(frozen=True, eq=False)
class PinholeIntrinsics:
    """One rectified perspective camera of `perspective.txt` (`S_rect_0k`, `R_rect_0k`, `P_rect_0k`).

    Attributes:
        camera_name: `image_00` or `image_01`.
        width, height: rectified image size in pixels (`S_rect_0k`).
        rect: (3, 3) float64 `R_rect_0k`, unrectified camera k frame -> rectified frame.
        projection: (3, 4) float64 `P_rect_0k`, rectified frame -> homogeneous pixels.
    """

    camera_name: str
    width: int
    height: int
    rect: np.ndarray
    projection: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """The KITTI-360 rig: camera -> pose, camera 0 -> Velodyne, the fish-eye and perspective models.

    Attributes:
        cam_to_pose: camera k in 0..3 -> (4,4) float64 transform camera k -> GPS/IMU pose frame.
        cam0_to_velo: (4,4) float64 transform unrectified camera 0 -> Velodyne.
        fisheye: k in {2, 3} -> intrinsics of the fish-eye camera `image_0k`.
        source: the calibration directory these were read from.
        perspective: k in {0, 1} -> rectified pinhole of `image_0k` (empty without `perspective.txt`).
    """

    cam_to_pose: dict[int, np.ndarray]
    cam0_to_velo: np.ndarray
    fisheye: dict[int, FisheyeIntrinsics]
    source: Path | None = None
    perspective: dict[int, PinholeIntrinsics] = dataclasses.field(default_factory=dict)

    def velo_to_cam(self, k: int) -> np.ndarray:
        """(4,4) float64: Velodyne frame -> camera k frame.

        `inv(cam_k_to_pose) @ cam_0_to_pose @ inv(cam_0_to_velo)`, as in the KITTI-360 devkit.
        """
        if k not in self.cam_to_pose:
            raise KeyError(f"no camera {k}; have {sorted(self.cam_to_pose)}")
        return (
            np.linalg.inv(self.cam_to_pose[k])
            @ self.cam_to_pose[0]
            @ np.linalg.inv(self.cam0_to_velo)
        )

    def cam_to_velo(self, k: int) -> np.ndarray:
        """(4,4) float64: camera k frame -> Velodyne frame."""
        return np.linalg.inv(self.velo_to_cam(k))


REQUIRED_FILES = (
    "calib_cam_to_pose.txt",
    "calib_cam_to_velo.txt",
    "image_02.yaml",
    "image_03.yaml",
)


def load_calibration(calib_dir: str | Path) -> Calibration:
    """Read `calib_cam_to_pose.txt`, `calib_cam_to_velo.txt`, `image_02.yaml`, `image_03.yaml`."""
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise CalibrationError(f"{calib_dir}: calibration directory not found")
    missing = [name for name in REQUIRED_FILES if not (calib_dir / name).is_file()]
    if missing:
        raise CalibrationError(f"{calib_dir}: missing calibration file(s): {', '.join(missing)}")
    perspective_path = calib_dir / PERSPECTIVE_FILE
    return Calibration(
        cam_to_pose=read_cam_to_pose(calib_dir / "calib_cam_to_pose.txt"),
        cam0_to_velo=read_single_transform(calib_dir / "calib_cam_to_velo.txt"),
        fisheye={k: read_fisheye_yaml(calib_dir / f"image_{k:02d}.yaml") for k in FISHEYE_CAMERAS},
        source=calib_dir,
        perspective=read_pinhole_cameras(perspective_path) if perspective_path.is_file() else {},
    )


PERSPECTIVE_FILE = "perspective.txt"
_PERSPECTIVE_KEY = re.compile(r"^[A-Z]+(_rect)?_\d{2}$")


def read_perspective(path: str | Path) -> dict[str, np.ndarray]:
    """`perspective.txt` -> {"K_00": (9,), "P_rect_00": (12,), ...}; `calib_time` etc. are skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for key, (text, lineno) in read_keyed_lines(path).items():
        if _PERSPECTIVE_KEY.match(key):
            out[key] = _parse_numbers(path, lineno, text, None)
    return out


def read_pinhole_cameras(path: str | Path) -> dict[int, PinholeIntrinsics]:
    """`perspective.txt` -> {k: rectified pinhole of `image_0k`} for k = 0, 1.

    Needs `S_rect_0k` (width height), `R_rect_0k` (9 numbers, a rotation) and `P_rect_0k` (12) of
    both cameras; every error names the file (and the key).
    """
    path = Path(path)
    values = read_perspective(path)
    out: dict[int, PinholeIntrinsics] = {}
    for k in PERSPECTIVE_CAMERAS:
        wanted = {f"S_rect_{k:02d}": 2, f"R_rect_{k:02d}": 9, f"P_rect_{k:02d}": 12}
        for key, count in wanted.items():
            if key not in values:
                raise CalibrationError(f"{path}: missing key '{key}'")
            if values[key].size != count:
                raise CalibrationError(
                    f"{path}: '{key}' has {values[key].size} numbers, expected {count}"
                )
        size = values[f"S_rect_{k:02d}"]
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise CalibrationError(f"{path}: 'S_rect_{k:02d}' must be two positive integers")
        rect = values[f"R_rect_{k:02d}"].reshape(3, 3)
        # perspective.txt rounds to 6 decimals: a rotation up to ~1e-5.
        if not np.allclose(rect @ rect.T, np.eye(3), atol=1e-4) or np.linalg.det(rect) < 0:
            raise CalibrationError(f"{path}: 'R_rect_{k:02d}' is not a rotation matrix")
        projection = values[f"P_rect_{k:02d}"].reshape(3, 4)
        if projection[0, 0] <= 0 or projection[1, 1] <= 0 or projection[2, 2] <= 0:
            raise CalibrationError(
                f"{path}: 'P_rect_{k:02d}' needs positive focal lengths and P[2, 2] > 0"
            )
        out[k] = PinholeIntrinsics(
            camera_name=f"image_{k:02d}",
            width=int(size[0]),
            height=int(size[1]),
            rect=rect,
            projection=projection,
        )
    return out
