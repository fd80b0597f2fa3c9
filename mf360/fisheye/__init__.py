"""Fish-eye cameras: the MEI model and camera images matched to the LiDAR panorama's FOV."""

from mf360.fisheye.matching import (
    ASSUMED_DEPTH_M,
    CAMERA_MODES,
    CameraMatcher,
    CropPlan,
    PanoramaRemap,
    PixelBox,
    build_matcher,
    fov_box,
    panorama_rays,
)
from mf360.fisheye.mei import MEICamera, angle_off_axis_deg

__all__ = [
    "ASSUMED_DEPTH_M",
    "CAMERA_MODES",
    "CameraMatcher",
    "CropPlan",
    "MEICamera",
    "PanoramaRemap",
    "PixelBox",
    "angle_off_axis_deg",
    "build_matcher",
    "fov_box",
    "panorama_rays",
]
