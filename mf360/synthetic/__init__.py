"""A synthetic KITTI-360 world: one procedural street per sequence, seen by both sensors.

`generate_world(root, SynthConfig(...))` writes the exact KITTI-360 layout with per-point label
files, or the SemanticKITTI layout (`SynthConfig.layout`; see docs/synthetic.md);
`build_scene`, `render_scan` and `render_fisheye` are the pieces it is made of, `semantics` the
classes of its objects.
"""

from mf360.synthetic.render import FisheyeImage, Scan, render_fisheye, render_scan
from mf360.synthetic.scene import Scene, build_scene
from mf360.synthetic.world import SynthConfig, SynthError, WorldSummary, generate_world

__all__ = [
    "FisheyeImage",
    "Scan",
    "Scene",
    "SynthConfig",
    "SynthError",
    "WorldSummary",
    "build_scene",
    "generate_world",
    "render_fisheye",
    "render_scan",
]
