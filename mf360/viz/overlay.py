"""A scan's points drawn into a camera image, coloured by range: the picture that checks calibration.

The points go through exactly what `mf360 convert` uses: the registry's `RigCamera`
(`mf360.datasets.kitti360.cameras`), i.e. its Velodyne -> camera transform and its model's `project`
(the MEI fish-eye, or the rectified pinhole `P_rect @ R_rect @ velo_to_cam`). If the calibration
(or the camera model) were wrong, poles, façades, hedges and the kerb would not sit on their points.
`draw_overlays` draws a frame of a KITTI-360 root into its camera images (`mf360 visualize --overlay`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mf360.cameras.model import RigCamera
from mf360.datasets.kitti360.calibration import Calibration
from mf360.viz.colormap import colorize
from mf360.viz.figures import ColorBar, Figure, Panel, compose, robust_limits


@dataclass(frozen=True, eq=False)
class CameraPoints:
    """The points of a scan that land in one camera image.

    Attributes:
        camera: the camera id (KITTI-360: k of `image_0k`).
        uv: (M, 2) float64 pixel coordinates (OpenCV convention: pixel (i, j) centred at (i, j)).
        range_m: (M,) float32 3-D range from the LiDAR, metres.
        index: (M,) int64 index of each point in the scan.
        num_points: points in the scan.
        name: the camera's name (`image_00`).
    """

    camera: int
    uv: np.ndarray
    range_m: np.ndarray
    index: np.ndarray
    num_points: int
    name: str = ""


# The fish-eye overlay of earlier versions; the same type.
FisheyePoints = CameraPoints


def camera_points(points: np.ndarray, cam: RigCamera) -> CameraPoints:
    """Project a scan into `cam` and keep the points that land in its image.

    Args:
        points: (N, 4) float32 x, y, z, intensity in the Velodyne frame.
        cam: the placed camera; its model must match the image the points are drawn into.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
    xyz = points[:, :3].astype(np.float64)
    uv, valid = cam.project_velo(xyz)
    index = np.flatnonzero(valid)
    range_m = np.linalg.norm(xyz[index], axis=1).astype(np.float32)
    return CameraPoints(
        cam.id, uv[index], range_m, index.astype(np.int64), int(points.shape[0]), cam.name
    )


def fisheye_points(points: np.ndarray, calib: Calibration, k: int) -> CameraPoints:
    """`camera_points` for fish-eye camera `k` (2 or 3) of `calib`."""
    from mf360.datasets.kitti360.cameras import camera_spec

    return camera_points(points, camera_spec(f"image_{k:02d}").build(calib))


def draw_points(
    image: np.ndarray,
    uv: np.ndarray,
    values: np.ndarray,
    limits: tuple[float, float],
    radius: int = 1,
    cmap: str = "viridis",
) -> np.ndarray:
    """Paint points as discs; where discs overlap the smallest value (the nearest point) wins.

    Args:
        image: (H, W, 3) uint8 RGB (not modified).
        uv: (M, 2) float pixel coordinates; a point covers the pixels within `radius` of its nearest pixel.
        values: (M,) colour values (e.g. range in metres), mapped by `cmap` over `limits`.
        radius: disc radius in pixels (0: one pixel per point).
    Returns:
        (H, W, 3) uint8 RGB copy with the points drawn.
    """
    out = np.array(image, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    values = np.asarray(values, dtype=np.float64)
    col = np.floor(np.asarray(uv)[:, 0] + 0.5).astype(np.int64)
    row = np.floor(np.asarray(uv)[:, 1] + 0.5).astype(np.int64)
    dy, dx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disc = dy**2 + dx**2 <= radius * radius + radius  # a round disc at small radii
    dy, dx = dy[disc], dx[disc]
    rows = (row[:, None] + dy[None, :]).ravel()
    cols = (col[:, None] + dx[None, :]).ravel()
    point = np.repeat(np.arange(values.size), dy.size)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    flat, point = rows[inside] * w + cols[inside], point[inside]
    # Per pixel the covering point with the smallest value, ties to the lower point index.
    order = np.lexsort((point, values[point], flat))
    flat, point = flat[order], point[order]
    first = np.ones(flat.size, dtype=bool)
    first[1:] = flat[1:] != flat[:-1]
    colours = colorize(values[None, :], np.ones((1, values.size), bool), *limits, cmap=cmap)[0]
    out.reshape(-1, 3)[flat[first]] = colours[point[first]]
    return out


def point_radius(image_width: int) -> int:
    """Disc radius that keeps points visible but the image between the rings: 0 below 700 px, else 1."""
    return 0 if image_width < 700 else 1


def overlay_figure(
    image: np.ndarray,
    points: CameraPoints,
    caption: str = "",
    limits: tuple[float, float] | None = None,
    cmap: str = "turbo",
) -> Figure:
    """The camera image at full resolution with the points drawn, and a range colour bar.

    Args:
        image: (H, W, 3) uint8 RGB image of camera `points.camera`.
        points: the scan's points in that image (`camera_points`).
        limits: colour limits in metres; default the 1st / 99th percentile of the drawn ranges.
        cmap: turbo by default: over a photograph it keeps more contrast than viridis.
    """
    if limits is None:
        limits = robust_limits([points.range_m], [np.ones(points.range_m.shape, bool)])
    drawn = draw_points(
        image, points.uv, points.range_m, limits, point_radius(image.shape[1]), cmap=cmap
    )
    side = {0: "forward left", 1: "forward right", 2: "left", 3: "right"}.get(points.camera)
    name = points.name or f"image_{points.camera:02d}"
    title = (
        f"{name}{f' ({side} camera)' if side else ''}: {points.uv.shape[0]:,} of "
        f"{points.num_points:,} points"
    )
    panel = Panel(drawn, title=title, colorbar=ColorBar(*limits, "range [m]", cmap))
    how = "points coloured by range, the nearest drawn on top"
    return compose([panel], caption=f"{caption}\n{how}" if caption else how)


def draw_overlays(
    root: Path, sequence: str, frame: int, cameras: Sequence[str], out_dir: Path
) -> list[Path]:
    """Draw the scan of one frame of a KITTI-360 root into the image of each of `cameras`.

    Args:
        root: a KITTI-360 root; `sequence` its sequence folder name, `frame` the frame id.
        cameras: camera names of the registry (`mf360.datasets.kitti360.cameras`), e.g. image_02.
        out_dir: where OUT/SEQ_FRAME_overlay_<camera>.png go.

    Returns:
        The PNGs written, one per camera.

    Raises:
        SourceError: the root, its calibration, the scan or an image cannot be used, or the
            frame has no scan and image of every camera (the message says why).
    """
    import cv2

    from mf360._io import write_png
    from mf360.datasets.base import SourceError
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.datasets.kitti360.cameras import camera_spec, rig_cameras
    from mf360.datasets.kitti360.layout import open_root
    from mf360.datasets.scan import read_scan

    dataset = open_root(root)
    rig = rig_cameras(load_calibration(dataset.calibration_dir), cameras)
    pairing = dataset.pair_frames(sequence, {c: camera_spec(c).folder for c in cameras})
    ref = next((f for f in pairing.frames if f.frame == frame), None)
    if ref is None:
        why = next((u.reason for u in pairing.unpaired if u.frame == frame), None)
        detail = why or (
            f"the sequence has {len(pairing.frames)} paired frames"
            + (
                f" ({pairing.frames[0].frame}..{pairing.frames[-1].frame})"
                if pairing.frames
                else ""
            )
        )
        raise SourceError(f"{root}: no frame {sequence}:{frame:010d}: {detail}")
    points = read_scan(ref.scan_path)
    written = []
    for cam in rig:
        path = ref.images[cam.name]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SourceError(f"{path}: cannot decode the image")
        if bgr.shape[:2] != cam.image_size:
            h, w = cam.image_size
            raise SourceError(
                f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, the calibration of {cam.name} "
                f"says {w}x{h}"
            )
        fp = camera_points(points, cam)
        caption = f"{sequence} : frame {frame:010d}   scan {ref.scan_path.name} into {path.name}"
        figure = overlay_figure(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), fp, caption=caption)
        png = out_dir / f"{sequence}_{frame:010d}_overlay_{cam.name}.png"
        write_png(png, figure.image)
        written.append(png)
    return written
