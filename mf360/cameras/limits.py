"""Physical bounds on camera calibration values, checked where a calibration is read.

A calibration file from someone else may hold `gamma1: 1e300` or `k1: 1e300`: finite, positive,
and still no camera (the lookup tables become garbage, or numpy warns a dozen times). These
bounds admit every real camera mf360 knows by a wide margin (KITTI-360's fish-eyes: focal
1336 px on 1400 px images, xi 2.2, k2 1.65; its perspective cameras: focal 552 px on 1408 px)
and refuse values no lens has.
"""

from __future__ import annotations

MAX_IMAGE_SIDE = 1 << 14  # pixels; 16384, an 8K sensor twice over
MAX_FOCAL_PER_SIDE = 100.0  # focal <= 100 x the image's longer side: a field of view above 0.6 deg
MAX_MEI_XI = 100.0  # the MEI mirror parameter: 0 pinhole, 1 parabolic, KITTI-360 2.2
MAX_RADIAL = 100.0  # |k1|, |k2| of the normalised image plane
MAX_TANGENTIAL = 1.0  # |p1|, |p2|


def image_size_problem(width: float, height: float) -> str | None:
    """Why `width` x `height` is no image size, or None."""
    for name, value in (("width", width), ("height", height)):
        if not 1 <= value <= MAX_IMAGE_SIDE:
            return f"image {name} {value:g} is outside 1..{MAX_IMAGE_SIDE}"
    return None


def pinhole_problem(
    focal_px: tuple[float, float],
    principal_px: tuple[float, float],
    width: float,
    height: float,
) -> str | None:
    """Why focal lengths (fx, fy) and principal point (cx, cy), in pixels, on a `width` x
    `height` image make no camera, or None.

    The principal point may lie off the image (a crop or a rectification moves it) but not by
    more than the image's own size.
    """
    side = max(width, height)
    for name, focal in zip(("fx", "fy"), focal_px, strict=True):
        if not 0 < focal <= MAX_FOCAL_PER_SIDE * side:
            return (
                f"focal length {name} = {focal:g} px is outside 0..{MAX_FOCAL_PER_SIDE * side:g} "
                f"({MAX_FOCAL_PER_SIDE:g} x the image's {side:g} px)"
            )
    for name, centre, size in (("cx", principal_px[0], width), ("cy", principal_px[1], height)):
        if not -size <= centre <= 2 * size:
            return f"principal point {name} = {centre:g} px is outside {-size:g}..{2 * size:g}"
    return None


def mei_problem(xi: float, k: tuple[float, float], p: tuple[float, float]) -> str | None:
    """Why MEI mirror and distortion parameters make no lens, or None."""
    if not 0 <= xi <= MAX_MEI_XI:
        return f"xi = {xi:g} is outside 0..{MAX_MEI_XI:g}"
    for name, value, bound in (
        ("k1", k[0], MAX_RADIAL),
        ("k2", k[1], MAX_RADIAL),
        ("p1", p[0], MAX_TANGENTIAL),
        ("p2", p[1], MAX_TANGENTIAL),
    ):
        if not abs(value) <= bound:
            return f"{name} = {value:g} is outside -{bound:g}..{bound:g}"
    return None
