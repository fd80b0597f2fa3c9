"""The KITTI-360 sensor rig, bundled: real calibration values, the ego body, and the file texts.

The numbers are those of KITTI-360's `calibration.zip` (CC BY-NC-SA 3.0, by its authors), kept here
as Python literals so the synthetic world can write a `calibration/` folder without shipping the real
files. `calibration_texts(image_size)` returns the exact text of every calibration file; at
`image_size=1400` each text is byte-for-byte the real file.

Frames (see the KITTI-360 devkit): Velodyne x forward, y left, z up; GPS/IMU pose frame x forward,
y right, z down; camera x right, y down, z along the optical axis (`image_02` looks left, `image_03`
right).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.cameras.intrinsics import FisheyeIntrinsics
from mf360.datasets.kitti360.fisheye_yaml import format_fisheye_yaml

# calib_cam_to_pose.txt: camera k -> GPS/IMU pose frame, 3x4 row-major.
CAM_TO_POSE: dict[int, tuple[float, ...]] = {
    0: (0.0371783278, -0.0986182135, 0.9944306009, 1.5752681039,
        0.9992675562, -0.0053553387, -0.0378902567, 0.0043914093,
        0.0090621821, 0.9951109327, 0.0983468786, -0.6500000000),
    1: (0.0194000864, -0.1051529641, 0.9942668106, 1.5977241400,
        0.9997374956, -0.0100836652, -0.0205732716, 0.5981494900,
        0.0121891942, 0.9944049345, 0.1049297370, -0.6488433108),
    2: (0.9995185086, 0.0041276589, -0.0307524527, 0.7264036936,
        -0.0307926666, 0.0100608424, -0.9994751579, -0.1499658517,
        -0.0038160970, 0.9999408692, 0.0101830998, -1.0686400091),
    3: (-0.9996821702, 0.0005703407, -0.0252038325, 0.7016842127,
        -0.0252033830, 0.0007820814, 0.9996820384, 0.7463650950,
        0.0005898709, 0.9999995315, -0.0007674583, -1.0751978255),
}  # fmt: skip

# calib_cam_to_velo.txt: unrectified camera 0 -> Velodyne, 3x4 row-major.
CAM_TO_VELO: tuple[float, ...] = (
    0.04307104361, -0.08829286498, 0.995162929, 0.8043914418,
    -0.999004371, 0.007784614041, 0.04392796942, 0.2993489574,
    -0.01162548558, -0.9960641394, -0.08786966659, -0.1770225824,
)  # fmt: skip

# calib_sick_to_velo.txt: SICK laser -> Velodyne, 3x4 row-major.
SICK_TO_VELO: tuple[float, ...] = (
    0.9998328856, -0.01305514558, -0.01279702916, -0.3971222434,
    0.01322436405, 0.9998250388, 0.01322905751, -0.009085164561,
    0.0126220829, -0.01339607931, 0.9998305997, -0.07072622777,
)  # fmt: skip

# image_02.yaml / image_03.yaml: the MEI fish-eye models at the native 1400 x 1400 pixels.
FISHEYE: dict[int, FisheyeIntrinsics] = {
    2: FisheyeIntrinsics(
        camera_name="image_02",
        width=1400,
        height=1400,
        xi=2.2134047507854890e00,
        k1=1.6798235660113681e-02,
        k2=1.6548773243373522e00,
        p1=4.2223943394772046e-04,
        p2=4.2462134260997584e-04,
        gamma1=1.3363220825849971e03,
        gamma2=1.3357883350012958e03,
        u0=7.1694323510126321e02,
        v0=7.0576498308221585e02,
    ),
    3: FisheyeIntrinsics(
        camera_name="image_03",
        width=1400,
        height=1400,
        xi=2.5535139132482758e00,
        k1=4.9370396274089505e-02,
        k2=4.5068455478645308e00,
        p1=1.3477698472982495e-03,
        p2=-7.0340482615055284e-04,
        gamma1=1.4854388981875156e03,
        gamma2=1.4849477411748708e03,
        u0=6.9888316784030962e02,
        v0=6.9814541887723055e02,
    ),
}
NATIVE_IMAGE_SIZE = 1400

# perspective.txt: the two perspective cameras (not rendered here; written for a complete layout).
PERSPECTIVE_HEADER = ("calib_time: 17-Feb-2016 14:23:48", "corner_dist: 0.100000")
PERSPECTIVE: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("S_00", (1392.0, 512.0)),
    ("K_00", (788.629315, 0.0, 687.158398, 0.0, 786.382230, 317.752196, 0.0, 0.0, 0.0)),
    ("D_00", (-0.344441, 0.141678, 0.000414, -0.000222, -0.029608)),
    ("R_00", (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)),
    ("T_00", (0.0, 0.0, 0.0)),
    ("S_rect_00", (1408.0, 376.0)),
    ("R_rect_00", (0.999974, -0.007141, -0.000089, 0.007141, 0.999969, -0.003247, 0.000112,
                   0.003247, 0.999995)),
    ("P_rect_00", (552.554261, 0.0, 682.049453, 0.0, 0.0, 552.554261, 238.769549, 0.0, 0.0, 0.0,
                   1.0, 0.0)),
    ("S_01", (1392.0, 512.0)),
    ("K_01", (785.134093, 0.0, 686.437073, 0.0, 782.346289, 321.352788, 0.0, 0.0, 0.0)),
    ("D_01", (-0.353195, 0.161996, 0.000383, -0.000242, -0.041476)),
    ("R_01", (0.999837, 0.004862, -0.017390, -0.004974, 0.999967, -0.006389, 0.017358, 0.006474,
              0.999828)),
    ("T_01", (-0.594052, 0.007198, -0.010233)),
    ("S_rect_01", (1408.0, 376.0)),
    ("R_rect_01", (0.999778, -0.012115, 0.017222, 0.012059, 0.999922, 0.003351, -0.017261,
                   -0.003143, 0.999846)),
    ("P_rect_01", (552.554261, 0.0, 682.049453, -328.318735, 0.0, 552.554261, 238.769549, 0.0,
                   0.0, 0.0, 1.0, 0.0)),
)  # fmt: skip

# The Velodyne's height above the road, metres (KITTI's HDL-64E mount).
VELO_HEIGHT_M = 1.73


@dataclass(frozen=True)
class EgoBox:
    """An axis-aligned box of the ego car's body in the Velodyne frame (metres)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


# The ego car as two boxes in the Velodyne frame: the roof rack behind the scanner (narrow, high) and
# the body (wide, down to the shoulder line). Fitted by a random search so that the fish-eye pixels
# whose rays hit them match the real KITTI-360 ego masks (intersection over union about 0.92 inside
# the fold-back circle, both cameras), while the scanner's beams above -19 deg pass and its lowest
# seven lose about 40 % of their rays to the body, as in the real scan.
EGO_BODY: tuple[EgoBox, ...] = (
    EgoBox(lo=(-1.00, -0.62, -0.99), hi=(1.13, 0.62, -0.34)),
    EgoBox(lo=(-3.00, -0.95, -1.45), hi=(2.50, 0.95, -0.99)),
)


def _matrix(values: tuple[float, ...]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :4] = np.asarray(values, dtype=np.float64).reshape(3, 4)
    return out


def cam_to_pose(k: int) -> np.ndarray:
    """(4,4) float64: camera k -> GPS/IMU pose frame."""
    return _matrix(CAM_TO_POSE[k])


def cam0_to_velo() -> np.ndarray:
    """(4,4) float64: unrectified camera 0 -> Velodyne."""
    return _matrix(CAM_TO_VELO)


def velo_to_pose() -> np.ndarray:
    """(4,4) float64: Velodyne -> GPS/IMU pose frame, `cam_0_to_pose @ inv(cam_0_to_velo)`."""
    return cam_to_pose(0) @ np.linalg.inv(cam0_to_velo())


def cam_to_velo(k: int) -> np.ndarray:
    """(4,4) float64: camera k -> Velodyne, the inverse of the devkit's Velodyne -> camera k."""
    return np.linalg.inv(velo_to_pose()) @ cam_to_pose(k)


def fisheye_intrinsics(k: int, image_size: int = NATIVE_IMAGE_SIZE) -> FisheyeIntrinsics:
    """The MEI model of `image_0k` for an `image_size` x `image_size` image."""
    intr = FISHEYE[k]
    return intr if image_size == intr.width else intr.scaled(image_size)


def _fixed10(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.10f}" for v in values)


def _sig10(values: tuple[float, ...]) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def calibration_texts(image_size: int = NATIVE_IMAGE_SIZE) -> dict[str, str]:
    """{file name in `calibration/`: its text}, formatted exactly like the KITTI-360 files.

    Args:
        image_size: side of the square fish-eye images; below 1400 the intrinsics are scaled.
    """
    cam_to_pose_text = "".join(
        f"image_{k:02d}: {_fixed10(CAM_TO_POSE[k])} \n" for k in sorted(CAM_TO_POSE)
    )
    perspective = "".join(f"{line}\n" for line in PERSPECTIVE_HEADER) + "".join(
        f"{key}: {' '.join(f'{v:.6f}' for v in values)}\n" for key, values in PERSPECTIVE
    )
    return {
        "calib_cam_to_pose.txt": cam_to_pose_text,
        "calib_cam_to_velo.txt": _sig10(CAM_TO_VELO) + "\n",
        "calib_sick_to_velo.txt": _sig10(SICK_TO_VELO) + "\n",
        "perspective.txt": perspective,
        "image_02.yaml": format_fisheye_yaml(fisheye_intrinsics(2, image_size)),
        "image_03.yaml": format_fisheye_yaml(fisheye_intrinsics(3, image_size)),
    }
