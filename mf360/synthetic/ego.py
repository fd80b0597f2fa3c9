"""The ego car's path through the street and the sensor poses along it (street frame)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mf360.synthetic import rig
from mf360.synthetic.mesh import rotation_x, rotation_z


@dataclass(frozen=True)
class EgoMotion:
    """The ego car's path: x(t) = x0 + v t + a t^2 / 2 along the lane at y(t) with a slow weave."""

    x0_m: float
    speed_mps: float
    accel_mps2: float
    lane_y_m: float
    weave_m: float
    weave_period_s: float
    weave_phase: float

    def position(self, t_s: float) -> tuple[float, float]:
        """(x, y) of the GPS/IMU reference point in the street frame at time `t_s`."""
        x = self.x0_m + self.speed_mps * t_s + 0.5 * self.accel_mps2 * t_s * t_s
        w = 2.0 * math.pi / self.weave_period_s
        y = self.lane_y_m + self.weave_m * math.sin(w * t_s + self.weave_phase)
        return x, y

    def yaw(self, t_s: float) -> float:
        """Heading (rad, about +z) along the path's tangent."""
        w = 2.0 * math.pi / self.weave_period_s
        dx = self.speed_mps + self.accel_mps2 * t_s
        dy = self.weave_m * w * math.cos(w * t_s + self.weave_phase)
        return math.atan2(dy, dx)

    def street_from_imu(self, t_s: float) -> np.ndarray:
        """(4,4) float64 GPS/IMU pose frame (x forward, y right, z down) -> street frame."""
        x, y = self.position(t_s)
        rot = rotation_z(self.yaw(t_s)) @ rotation_x(math.pi)
        velo_in_imu = rig.velo_to_pose()[:3, 3]
        out = np.eye(4)
        out[:3, :3] = rot
        # Height chosen so that the Velodyne sits VELO_HEIGHT_M above the road.
        out[:3, 3] = (x, y, rig.VELO_HEIGHT_M - float((rot @ velo_in_imu)[2]))
        return out

    def street_from_velo(self, t_s: float) -> np.ndarray:
        """(4,4) float64 Velodyne -> street frame."""
        return self.street_from_imu(t_s) @ rig.velo_to_pose()

    def street_from_cam(self, k: int, t_s: float) -> np.ndarray:
        """(4,4) float64 camera k -> street frame."""
        return self.street_from_imu(t_s) @ rig.cam_to_pose(k)
