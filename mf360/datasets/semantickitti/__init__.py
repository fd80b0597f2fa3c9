"""SemanticKITTI: the folder layout, times, poses and official split (`layout`), the class table
and label files (`labels`), one frame read from disk (`frames`), `calib.txt` (`calibration`) and
the `FrameSource` (`source`). Import the submodules; this file imports none of them.
"""
