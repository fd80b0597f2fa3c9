"""The intrinsics types of the camera models, as the calibration files store them.

`FisheyeIntrinsics` is the MEI fish-eye (`mf360.fisheye.mei.MEICamera`), `PinholeIntrinsics` a
rectified perspective camera (`mf360.cameras.pinhole.PinholeCamera.from_rectified`). The datasets
read them from their files (`mf360.datasets.kitti360.fisheye_yaml`, `...calibration`); the camera
models take them and know no file format.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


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
