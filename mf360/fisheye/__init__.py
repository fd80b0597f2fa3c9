"""The MEI fish-eye camera model (`mf360.fisheye.mei.MEICamera`), a `CameraModel` of `mf360.cameras`.

It knows no dataset: a dataset builds it from its calibration (KITTI-360:
`mf360.datasets.kitti360.cameras`). Import the submodule; this file imports nothing.
"""
