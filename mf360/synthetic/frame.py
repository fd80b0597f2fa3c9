"""Render one frame of a synthetic sequence with every sensor, whatever layout it is written in.

A frame is a pure function of (seed, sequence, frame): one generator seeded by them is drawn by
the sensors in a fixed order (the scan, fish-eye 2, fish-eye 3, then the perspective cameras), so
the bytes do not depend on the number of worker processes, on the order in which frames finish,
or on the layout the frame is written in (a layout that does not store the fish-eyes still
renders them, to keep the draws of the perspective cameras).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from mf360.datasets.kitti360.calibration import PERSPECTIVE_CAMERAS
from mf360.synthetic import perspective
from mf360.synthetic.config import SynthConfig
from mf360.synthetic.render import FisheyeImage, Scan, render_fisheye, render_scan
from mf360.synthetic.scene import Scene, build_scene
from mf360.synthetic.timing import SequenceTiming, sequence_timing

FISHEYE_CAMERAS = (2, 3)


@functools.lru_cache(maxsize=4)
def sequence_scene(seed: int, sequence: int, frames: int) -> Scene:
    """The (cached) scene of one sequence."""
    timing = sequence_timing(seed, sequence, frames)
    duration = timing.scene_time_s(int(max(timing.camera_ns[k][-1] for k in timing.camera_ns)))
    return build_scene(seed, sequence, duration)


@dataclass(frozen=True)
class RenderedFrame:
    """Everything the sensors recorded for one frame.

    Attributes:
        scan: the Velodyne scan (points, surface ids, semantic classes).
        fisheye: {2, 3: fish-eye image}.
        perspective: {0, 1: rectified perspective image}, empty without `SynthConfig.perspective`.
        scene: the sequence's scene (for the moving flag of the labels).
    """

    scan: Scan
    fisheye: dict[int, FisheyeImage]
    perspective: dict[int, FisheyeImage]
    scene: Scene


def render_frame(config: SynthConfig, sequence: int, frame: int) -> RenderedFrame:
    """Render frame `frame` of KITTI-360 sequence number `sequence` with every sensor."""
    scene = sequence_scene(config.seed, sequence, config.frames)
    timing: SequenceTiming = sequence_timing(config.seed, sequence, config.frames)
    rng = np.random.default_rng([config.seed, sequence, frame, 1])
    scan = render_scan(scene, timing.scene_time_s(timing.velodyne_ns[frame]), rng)
    fisheye = {
        k: render_fisheye(
            scene, k, config.image_size, timing.scene_time_s(timing.camera_ns[k][frame]), rng
        )
        for k in FISHEYE_CAMERAS
    }
    images = {}
    if config.perspective:
        for k in PERSPECTIVE_CAMERAS:
            t_s = timing.scene_time_s(perspective.camera_ns(timing.velodyne_ns, k)[frame])
            images[k] = perspective.render_perspective(scene, k, config.image_size, t_s, rng)
    return RenderedFrame(scan=scan, fisheye=fisheye, perspective=images, scene=scene)
