"""KITTI-360: the folder layout and frame pairing (`layout`), timestamps, the calibration files
(`calibration`, `fisheye_yaml`), its cameras (`cameras`), mf360's per-point labels (`labels`) and
the `FrameSource` (`source`). Import the submodules; this file imports none of them.
"""
