"""SemanticKITTI's camera table: `image_2`, the left colour camera, as a rectified pinhole.

`calib.txt` places it (`mf360.datasets.semantickitti.calibration`): `K = P2[:, :3]` and the
Velodyne -> camera-2 transform `translate(K^-1 P2[:, 3]) @ Tr`, so that
`K @ (that transform) @ x = P2 @ Tr @ x` exactly (the projection of `calib.txt`).
"""

from __future__ import annotations

import numpy as np

from mf360.cameras.model import RigCamera
from mf360.cameras.pinhole import PinholeCamera

CAMERA = "image_2"  # the left colour camera, the one SemanticKITTI's image-based work uses
CAMERA_ID = 2


def image_2_camera(
    projection: np.ndarray, velo_to_cam0: np.ndarray, width: int, height: int
) -> RigCamera:
    """The placed `image_2` camera of a `calib.txt`.

    Args:
        projection: (3, 4) `P2`, rectified camera 0 -> pixels of camera 2.
        velo_to_cam0: (4, 4) `Tr`, Velodyne -> camera 0.
        width, height: image size in pixels.
    """
    matrix = np.asarray(projection, dtype=np.float64)[:, :3]
    shift = np.eye(4)
    shift[:3, 3] = np.linalg.solve(matrix, np.asarray(projection, dtype=np.float64)[:, 3])
    return RigCamera(
        id=CAMERA_ID,
        name=CAMERA,
        model=PinholeCamera(CAMERA, matrix.copy(), int(width), int(height)),
        velo_to_cam=shift @ velo_to_cam0,
        azimuth_sector_rad=None,
    )
