"""Cameras: the model protocol, the pinhole model, the registry and the camera modes.

Import the submodules: `mf360.cameras.model` (`CameraModel`, `RigCamera`), `.pinhole`
(`PinholeCamera`), `.registry` (`CAMERAS`, `register_camera`, `rig_cameras`) and `.modes`
(`crop` / `panorama`: `CropPlan`, `PanoramaRemap`, `build_matcher`). This package file imports
none of them, so that `mf360.fisheye.mei` can use `mf360.cameras.model` without a cycle.
"""
