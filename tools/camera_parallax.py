"""The parallax error of looking every panorama pixel up at a fixed depth, on a real scan.

    python tools/camera_parallax.py [--real ../shared/kitti360-real] [--depths 10,inf]

The camera tensor the model sees is built from calibration only (docs/cameras.md): each panorama
pixel's ray is taken to a point at the assumed depth and that point is projected into the camera.
A scene point at another range lies elsewhere along the LiDAR's ray, and the camera, which sits
off the LiDAR, sees it from another direction. This tool measures that error on the real scan
`samples/velodyne_0000003000.bin`: for every point a camera sees, the angle at the camera between
the point and the point at the assumed depth on the same LiDAR ray, in degrees and in panorama
columns (360 / `--width` degrees each). Geometry only: no image is read. Prints one Markdown table.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.cameras import rig_cameras
from mf360.datasets.scan import read_scan
from mf360.projection.spherical import SphericalProjection

REPO = Path(__file__).resolve().parents[1]
FAR_M = 1e7  # "infinity": the LiDAR ray's direction, seen from anywhere on the rig


def parallax_deg(cam, points_velo: np.ndarray, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Angle (deg) at `cam` between each point and the point at `depth_m` on its LiDAR ray.

    Args:
        cam: a `RigCamera`.
        points_velo: (N, 3) float64 Velodyne-frame points.
        depth_m: the assumed depth.
    Returns:
        angle: (N,) float64 degrees; seen: (N,) bool, the camera sees the point itself.
    """
    ray = points_velo / np.linalg.norm(points_velo, axis=1, keepdims=True)
    true_cam = cam.to_camera(points_velo)
    fixed_cam = cam.to_camera(ray * depth_m)
    _, seen = cam.model.project(true_cam)
    a = true_cam / np.linalg.norm(true_cam, axis=1, keepdims=True)
    b = fixed_cam / np.linalg.norm(fixed_cam, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0))), seen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "kitti360-real")
    parser.add_argument("--cameras", default="image_00,image_01,image_02,image_03")
    parser.add_argument("--depths", default="10,inf", help="assumed depths in metres")
    parser.add_argument("--width", type=int, default=1024, help="panorama columns")
    args = parser.parse_args()
    calib = load_calibration(args.real / "calibration")
    points = read_scan(args.real / "samples" / "velodyne_0000003000.bin")
    # The winning point of every panorama pixel: what a camera would be compared with.
    pano = SphericalProjection(height=64, width=args.width).project(points)
    winners = points[pano.index[pano.valid], :3].astype(np.float64)
    column_deg = 360.0 / args.width
    print(f"real scan velodyne_0000003000.bin, 64 x {args.width} panorama, {len(winners)} pixels")
    print(
        "| camera | assumed depth | pixels seen | median deg | p90 deg | p99 deg "
        "| > 1 column | > 3 columns |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for cam in rig_cameras(calib, args.cameras.split(",")):
        for text in args.depths.split(","):
            depth = FAR_M if math.isinf(float(text)) else float(text)
            angle, seen = parallax_deg(cam, winners, depth)
            a = angle[seen]
            q50, q90, q99 = np.percentile(a, [50, 90, 99])
            print(
                f"| {cam.name} | {text} m | {seen.sum():,} | {q50:.2f} | {q90:.2f} | {q99:.2f} "
                f"| {np.mean(a > column_deg):.1%} | {np.mean(a > 3 * column_deg):.1%} |"
            )


if __name__ == "__main__":
    main()
