"""The MEI fish-eye model of KITTI-360's `image_02.yaml` / `image_03.yaml` (OpenCV-YAML).

`%YAML:1.0` first line, `key:value` without a space in places, nested sections by indentation;
read exactly as they are on disk, written back with the same layout and quirks.
"""

from __future__ import annotations

import math
from pathlib import Path

from mf360.cameras.intrinsics import FisheyeIntrinsics
from mf360.datasets.calib_text import CalibrationError, read_text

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
    text = read_text(path)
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
