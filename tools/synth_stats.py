"""Scan and camera statistics of the real KITTI-360 sample beside those of a synthetic world.

    python tools/synth_stats.py WORLD [--real ../shared/kitti360-real] [--frames 4]

Prints one Markdown table (the one in docs/synthetic.md): per-scan statistics of the real scan
`samples/velodyne_0000003000.bin` and the mean (min .. max) over the first `--frames` frames of
every sequence of WORLD. The camera-vs-intensity R^2 is the squared Pearson correlation between
LiDAR intensity and the grey value of the image pixel each point projects to: for the real scan
the rectified perspective image_00 of the same moment, for the synthetic world both fish-eyes
(the only cameras it renders), through the written calibration. No occlusion test in either.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mf360.datasets.kitti360.calibration import (
    load_calibration,
    read_perspective,
    read_single_transform,
)
from mf360.datasets.scan import read_scan
from mf360.fisheye.mei import MEICamera
from mf360.projection.spherical import SphericalProjection

LUMA = np.array([0.299, 0.587, 0.114])
REPO = Path(__file__).resolve().parents[1]


def scan_stats(points: np.ndarray) -> dict[str, float]:
    """Statistics of one (N, 4) float32 scan (x, y, z, intensity)."""
    p = points.astype(np.float64)
    r = np.linalg.norm(p[:, :3], axis=1)
    pano = SphericalProjection(height=64, width=1024, fov_up_deg=3.0, fov_down_deg=-25.0).project(
        points
    )
    fill = pano.valid.mean(axis=1)
    return {
        "points": float(len(p)),
        "median range [m]": float(np.median(r)),
        "range < 5 m": float(np.mean(r < 5)),
        "range 5-10 m": float(np.mean((r >= 5) & (r < 10))),
        "range 10-20 m": float(np.mean((r >= 10) & (r < 20))),
        "range >= 20 m": float(np.mean(r >= 20)),
        "zero-intensity points": float(np.mean(p[:, 3] == 0)),
        "median intensity": float(np.median(p[:, 3])),
        "row-0 fill (64 x 1024)": float(fill[0]),
        "rows 0-7 fill": float(fill[:8].mean()),
        "filled pixels (64 x 1024)": float(pano.valid.mean()),
    }


def _r2(grey: np.ndarray, intensity: np.ndarray) -> float:
    return float(np.corrcoef(grey, intensity)[0, 1] ** 2) if len(grey) > 10 else float("nan")


def _grey(image_path: Path, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey values (Rec. 601, 0-255) at the pixels uv (K, 2), and which uv lie in the image."""
    bgr = cv2.imread(str(image_path))
    if bgr is None:
        raise SystemExit(f"{image_path}: cannot read the image")
    col = np.floor(uv[:, 0] + 0.5).astype(int)
    row = np.floor(uv[:, 1] + 0.5).astype(int)
    inside = (col >= 0) & (row >= 0) & (col < bgr.shape[1]) & (row < bgr.shape[0])
    rgb = bgr[row[inside], col[inside], ::-1].astype(np.float64)
    return rgb @ LUMA, inside


def real_camera_r2(real: Path) -> float:
    """R^2 of intensity vs grey of the rectified image_00 of the same moment as the real scan."""
    points = read_scan(real / "samples" / "velodyne_0000003000.bin").astype(np.float64)
    persp = read_perspective(real / "calibration" / "perspective.txt")
    cam_to_velo = read_single_transform(real / "calibration" / "calib_cam_to_velo.txt")
    rect = np.eye(4)
    rect[:3, :3] = persp["R_rect_00"].reshape(3, 3)
    proj = persp["P_rect_00"].reshape(3, 4) @ rect @ np.linalg.inv(cam_to_velo)
    h = np.c_[points[:, :3], np.ones(len(points))] @ proj.T
    front = h[:, 2] > 0.5
    uv = h[front, :2] / h[front, 2:3]
    grey, inside = _grey(real / "samples" / "image_00_0000003000.png", uv)
    return _r2(grey, points[front][inside, 3])


def synthetic_camera_r2(world: Path, seq: str, name: str) -> float:
    """R^2 of intensity vs fish-eye grey value over the points seen by image_02 and image_03."""
    calib = load_calibration(world / "calibration")
    points = read_scan(world / "data_3d_raw" / seq / "velodyne_points" / "data" / f"{name}.bin")
    points = points.astype(np.float64)
    greys, intensities = [], []
    for k in (2, 3):
        t = calib.velo_to_cam(k)
        cam = points[:, :3] @ t[:3, :3].T + t[:3, 3]
        uv, ok = MEICamera(calib.fisheye[k]).project(cam)
        grey, inside = _grey(
            world / "data_2d_raw" / seq / f"image_0{k}" / "data_rgb" / f"{name}.png", uv[ok]
        )
        greys.append(grey)
        intensities.append(points[ok][inside, 3])
    return _r2(np.concatenate(greys), np.concatenate(intensities))


def world_stats(world: Path, frames: int) -> list[dict[str, float]]:
    """Statistics of the first `frames` frames of every sequence of a synthetic world."""
    rows = []
    for seq_dir in sorted((world / "data_3d_raw").iterdir()):
        scans = sorted((seq_dir / "velodyne_points" / "data").glob("*.bin"))[:frames]
        for scan in scans:
            row = scan_stats(read_scan(scan))
            row["camera grey vs intensity R^2"] = synthetic_camera_r2(
                world, seq_dir.name, scan.stem
            )
            rows.append(row)
    if not rows:
        raise SystemExit(f"{world}: no scans under data_3d_raw/")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", type=Path)
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "kitti360-real")
    parser.add_argument("--frames", type=int, default=4, help="frames per sequence")
    args = parser.parse_args()
    real = scan_stats(read_scan(args.real / "samples" / "velodyne_0000003000.bin"))
    real["camera grey vs intensity R^2"] = real_camera_r2(args.real)
    rows = world_stats(args.world, args.frames)
    print(f"real: velodyne_0000003000.bin (+ image_00); synthetic: {args.world}, {len(rows)} scans")
    print("| statistic | real | synthetic mean | synthetic min .. max |")
    print("| --- | ---: | ---: | ---: |")
    for key, value in real.items():
        v = np.array([r[key] for r in rows])
        fmt = "{:,.0f}" if key == "points" else "{:.3f}"
        print(
            f"| {key} | {fmt.format(value)} | {fmt.format(v.mean())} | "
            f"{fmt.format(v.min())} .. {fmt.format(v.max())} |"
        )


if __name__ == "__main__":
    main()
