"""How much the camera says about the LiDAR's intensity: Spearman rank correlation at projected points.

    python tools/camera_lidar_corr.py [WORLD] [--real ../shared/kitti360-real] [--frames 4]

Every point of a scan that a camera sees (through the calibration, the nearest pixel, no occlusion
test; fish-eye pixels on the ego car's body left out) pairs the luminance of that pixel (Rec. 601 of the 8-bit RGB) with the point's intensity;
the figure is Spearman's rho over those pairs (ties take their average rank). A real camera and a
real LiDAR barely agree: the camera sees colour in visible light, the LiDAR reflectivity at 905 nm
and the angle of incidence. A synthetic world whose camera is painted with the LiDAR's
reflectivity agrees far more, and hands a model a cue no real camera gives. `rho(range)` is the
same with the point's range instead of its intensity: the range cue a camera image carries.

Real: the shared scan `samples/velodyne_0000003000.bin` with `samples/image_00_0000003000.png`,
the rectified `image_00` of the same moment. (`samples/fisheye_image_02.png` is of another moment:
its row is a control, what an unpaired image gives.) Synthetic: every camera WORLD renders (the
fish-eyes; image_00 / image_01 with `--perspective`), over the first `--frames` frames of every
sequence; `rho` pooled over the frames, and its min .. max over frames.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mf360.cameras.model import RigCamera
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.cameras import camera_spec, rig_cameras
from mf360.datasets.scan import read_scan

LUMA = np.array([0.299, 0.587, 0.114])
REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("image_00", "image_01", "image_02", "image_03")


def ranks(values: np.ndarray) -> np.ndarray:
    """(N,) float64 ranks 1..N of `values`, ties given the mean of their ranks."""
    _, inverse, counts = np.unique(values, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)
    return ((upper - counts + 1 + upper) / 2.0)[inverse]


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two (N,) arrays (NaN for fewer than 3 pairs or a constant)."""
    if a.shape[0] < 3:
        return float("nan")
    ra, rb = ranks(np.asarray(a)), ranks(np.asarray(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


@dataclass(frozen=True)
class Pairs:
    """What one camera sees of one scan: (K,) luminance 0..255, intensity and range of the points."""

    luminance: np.ndarray
    intensity: np.ndarray
    range_m: np.ndarray


def camera_pairs(
    points: np.ndarray, image_rgb: np.ndarray, cam: RigCamera, ego_mask: np.ndarray | None = None
) -> Pairs:
    """The points of an (N, 4) scan that `cam` sees, with the luminance of their nearest pixel.

    Args:
        points: (N, 4) float32 x, y, z, intensity, Velodyne frame.
        image_rgb: (H, W, 3) uint8 RGB image of `cam`.
        cam: the placed camera.
        ego_mask: (H, W) bool, True where the ego car's body covers the image (the camera sees
            nothing of the scene there), or None.
    """
    xyz = points[:, :3].astype(np.float64)
    uv, seen = cam.project_velo(xyz)
    col = np.floor(uv[seen, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[seen, 1] + 0.5).astype(np.int64)
    if ego_mask is not None:
        clear = ~ego_mask[row, col]
        seen[seen] = clear
        col, row = col[clear], row[clear]
    luminance = image_rgb[row, col].astype(np.float64) @ LUMA
    return Pairs(luminance, points[seen, 3].astype(np.float64), np.linalg.norm(xyz[seen], axis=1))


def read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{path}: cannot read the image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def real_pairs(real: Path) -> dict[str, Pairs]:
    """{"image_00": the same-moment pair, "image_02 (other moment)": the unpaired control}."""
    calib = load_calibration(real / "calibration")
    points = read_scan(real / "samples" / "velodyne_0000003000.bin")
    image_00, image_02 = rig_cameras(calib, ["image_00", "image_02"])
    ego = np.load(real / "samples" / "ego_mask_image_02.npy")
    return {
        "image_00": camera_pairs(
            points, read_rgb(real / "samples" / "image_00_0000003000.png"), image_00
        ),
        "image_02 (other moment)": camera_pairs(
            points, read_rgb(real / "samples" / "fisheye_image_02.png"), image_02, ego
        ),
    }


def world_pairs(world: Path, frames: int) -> dict[str, list[Pairs]]:
    """Camera name -> one `Pairs` per frame, for the first `frames` frames of every sequence of a
    synthetic world in the KITTI-360 layout."""
    calib = load_calibration(world / "calibration")
    found: dict[str, list[Pairs]] = {}
    for seq_dir in sorted((world / "data_3d_raw").iterdir()):
        scans = sorted((seq_dir / "velodyne_points" / "data").glob("*.bin"))[:frames]
        for name in CAMERAS:
            folder = world / "data_2d_raw" / seq_dir.name / name / camera_spec(name).folder
            if not folder.is_dir():
                continue
            (cam,) = rig_cameras(calib, [name])
            ego = _synthetic_ego_mask(cam)
            for scan in scans:
                image = read_rgb(folder / f"{scan.stem}.png")
                found.setdefault(name, []).append(camera_pairs(read_scan(scan), image, cam, ego))
    if not found:
        raise SystemExit(f"{world}: no scans with camera images under data_3d_raw/, data_2d_raw/")
    return found


def _synthetic_ego_mask(cam: RigCamera) -> np.ndarray | None:
    """Where the synthetic ego body covers a fish-eye image (it is drawn there, a fixed mask)."""
    if camera_spec(cam.name).kind != "fisheye":
        return None
    from mf360.synthetic.camera import fisheye_view

    return fisheye_view(cam.id, cam.image_size[1]).ego_mask()


def pooled(pairs: list[Pairs]) -> Pairs:
    return Pairs(
        *(np.concatenate([getattr(p, f) for p in pairs]) for f in Pairs.__dataclass_fields__)
    )


def table(real: dict[str, Pairs] | None, world: dict[str, list[Pairs]] | None) -> str:
    """The Markdown table of rho(luminance, intensity) and rho(luminance, range)."""
    lines = [
        "| data | camera | points | rho(intensity) | per frame | rho(range) |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]
    for name, p in (real or {}).items():
        rho = spearman(p.luminance, p.intensity)
        rho_r = spearman(p.luminance, p.range_m)
        lines.append(f"| real | {name} | {len(p.luminance):,} | {rho:+.3f} | | {rho_r:+.3f} |")
    for name, frames in (world or {}).items():
        p = pooled(frames)
        per = [spearman(f.luminance, f.intensity) for f in frames]
        lines.append(
            f"| synthetic | {name} | {len(p.luminance):,} | "
            f"{spearman(p.luminance, p.intensity):+.3f} | {min(per):+.3f} .. {max(per):+.3f} | "
            f"{spearman(p.luminance, p.range_m):+.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", type=Path, nargs="?", help="a synthetic world (KITTI-360 layout)")
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "kitti360-real")
    parser.add_argument("--frames", type=int, default=4, help="frames per sequence")
    args = parser.parse_args(argv)
    real = real_pairs(args.real) if (args.real / "samples").is_dir() else None
    world = world_pairs(args.world, args.frames) if args.world else None
    print(table(real, world))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
