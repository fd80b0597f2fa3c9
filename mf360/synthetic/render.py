"""Render one frame of a scene with both sensors: a Velodyne scan and the two fish-eye images."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.synthetic.camera import (
    EGO_RGB,
    FisheyeView,
    ego_body_mesh,
    fisheye_view,
    lambert,
    sky_colour,
    tone_map,
)
from mf360.synthetic.lidar import beam_extra_loss, lidar_returns, ray_directions, ray_origins
from mf360.synthetic.mesh import Mesh, dot, rotate
from mf360.synthetic.raycast import cast_rays
from mf360.synthetic.scene import EGO, SKY, Scene
from mf360.synthetic.semantics import point_classes
from mf360.synthetic.texture import shade_albedo, shade_reflectivity

# Surface id of pixels without a ray (past the fold-back angle) in the debug surface image.
NO_RAY = -1
# Aerial perspective of a clear day: meteorological visibility 30 km (Koschmieder: contrast falls to
# 2 % at 3.912 extinction lengths), so an object at the LiDAR's 80 m keeps 98.96 % of its contrast.
# A thicker haze would tell a model the range of every pixel, which no real clear-day camera does.
VISIBILITY_M = 30_000.0
HAZE_M = VISIBILITY_M / 3.912  # extinction length: the haze reaches 1 - 1/e
HAZE_RGB = np.array([0.78, 0.85, 0.95])


def aerial_perspective(linear: np.ndarray, t_m: np.ndarray) -> np.ndarray:
    """(N, 3) linear RGB of surfaces seen through `t_m` (N,) metres of clear air."""
    haze = 1.0 - np.exp(-t_m / HAZE_M)
    return linear * (1.0 - haze)[:, None] + haze[:, None] * HAZE_RGB


@dataclass(frozen=True)
class Scan:
    """One Velodyne scan.

    Attributes:
        points: (N, 4) float32 x, y, z, intensity in the Velodyne frame, ring by ring.
        surface: (N,) int32 surface id each point lies on.
        classes: (N,) uint8 semantic class of each point (index into
            `mf360.synthetic.semantics.CLASSES`).
    """

    points: np.ndarray
    surface: np.ndarray
    classes: np.ndarray


@dataclass(frozen=True)
class FisheyeImage:
    """One fish-eye image.

    Attributes:
        rgb: (H, W, 3) uint8 colour image, RGB order.
        surface: (H, W) int32 surface id per pixel (0 sky, 1 ego body, -1 no ray).
        depth_m: (H, W) float32 distance along the pixel's ray to what it shows (0: sky / no ray).
    """

    rgb: np.ndarray
    surface: np.ndarray
    depth_m: np.ndarray


def render_scan(scene: Scene, t_s: float, rng: np.random.Generator, threads: int = 1) -> Scan:
    """The Velodyne scan at scene time `t_s` (an instantaneous snapshot, no motion distortion)."""
    street_from_velo = scene.ego.street_from_velo(t_s)
    rot, origin = street_from_velo[:3, :3], street_from_velo[:3, 3]
    dirs_velo = ray_directions(frame_offset=float(rng.random()))
    origins_velo = ray_origins()
    dirs = rotate(rot, dirs_velo)
    offsets = rotate(rot, origins_velo)
    # The ego body goes into the same Embree scene: a ray that hits it first has no return.
    mesh = Mesh.concat([scene.mesh_at(t_s, origin[0]), ego_body_mesh().transformed(rot, origin)])
    hits = cast_rays(mesh, origin, dirs, offsets=offsets, threads=threads)
    n = dirs.shape[0]
    t_m = np.full(n, np.inf)
    reflectivity = np.zeros(n)
    cos_inc = np.zeros(n)
    surface = np.zeros(n, dtype=np.int32)
    classes = np.zeros(n, dtype=np.uint8)  # unlabeled where nothing is hit
    ray = hits.ray
    points_street = origin + offsets[ray] + dirs[ray] * hits.t_m[:, None]
    # The LiDAR reads the surfaces' reflectivity at 905 nm, not the camera's albedo.
    reflectivity[ray] = shade_reflectivity(
        scene.materials, scene.markings, hits.material, points_street, hits.normal
    )
    t_m[ray] = hits.t_m
    cos_inc[ray] = np.abs(dot(hits.normal, dirs[ray]))
    surface[ray] = hits.surface
    classes[ray] = point_classes(scene.classes, hits.surface, hits.material, points_street[:, 1])
    ret = lidar_returns(t_m, reflectivity, cos_inc, surface == EGO, rng, beam_extra_loss())
    points = np.empty((ret.range_m.shape[0], 4), dtype=np.float32)
    points[:, :3] = origins_velo[ret.keep] + dirs_velo[ret.keep] * ret.range_m[:, None]
    points[:, 3] = ret.intensity
    return Scan(points=points, surface=surface[ret.keep], classes=classes[ret.keep])


def render_fisheye(
    scene: Scene,
    camera: int,
    image_size: int,
    t_s: float,
    rng: np.random.Generator,
    threads: int = 1,
) -> FisheyeImage:
    """Fish-eye camera `camera` (2 or 3) at scene time `t_s`, `image_size` x `image_size` pixels."""
    return render_view(scene, fisheye_view(camera, image_size), t_s, rng, threads)


def render_view(
    scene: Scene, view: FisheyeView, t_s: float, rng: np.random.Generator, threads: int = 1
) -> FisheyeImage:
    """The image of a camera's pixel rays (`view`, fish-eye or perspective) at scene time `t_s`."""
    camera = view.camera
    street_from_cam = scene.ego.street_from_cam(camera, t_s)
    rot, origin = street_from_cam[:3, :3], street_from_cam[:3, 3]
    sun = scene.sun_direction
    # Buffers over the pixels that have a ray (view.pixel order).
    n_rays = view.pixel.shape[0]
    linear = np.empty((n_rays, 3))
    surface = np.empty(n_rays, dtype=np.int32)
    depth = np.zeros(n_rays)

    # The world, seen by the rays that miss the ego body.
    dirs = rotate(rot, view.rays_world_cam)
    hits = cast_rays(scene.mesh_at(t_s, origin[0]), origin, dirs, threads=threads)
    sky = np.ones(dirs.shape[0], dtype=bool)
    sky[hits.ray] = False
    sel = view.world[hits.ray]
    t = hits.t_m
    points = origin + dirs[hits.ray] * t[:, None]
    albedo, rgb = shade_albedo(scene.materials, scene.markings, hits.material, points, hits.normal)
    linear[sel] = aerial_perspective((albedo * lambert(hits.normal, sun))[:, None] * rgb, t)
    surface[sel] = hits.surface
    depth[sel] = t
    linear[view.world[sky]] = sky_colour(dirs[sky], sun)
    surface[view.world[sky]] = SKY

    # The ego body: fixed in the camera, lit by the sun of this frame's heading.
    street_from_velo = scene.ego.street_from_velo(t_s)
    n_ego = rotate(street_from_velo[:3, :3], view.ego_normal_velo)
    linear[view.ego_index] = (view.ego_albedo * lambert(n_ego, sun))[:, None] * EGO_RGB
    surface[view.ego_index] = EGO
    depth[view.ego_index] = view.ego_t_m

    display = tone_map(linear * view.vignette[:, None])
    # Sensor noise: a window of a fixed noise bank at a random offset (cheaper than fresh draws).
    start = int(rng.integers(0, view.noise.shape[0] - display.shape[0] + 1))
    display += view.noise[start : start + display.shape[0]]
    n_pixels = view.height * view.width
    rgb8 = np.zeros((n_pixels, 3), dtype=np.uint8)
    rgb8[view.pixel] = np.clip(display + 0.5, 0.0, 255.0).astype(np.uint8)
    surf = np.full(n_pixels, NO_RAY, dtype=np.int32)
    surf[view.pixel] = surface
    dep = np.zeros(n_pixels, dtype=np.float32)
    dep[view.pixel] = depth
    shape = (view.height, view.width)
    return FisheyeImage(
        rgb=rgb8.reshape(*shape, 3), surface=surf.reshape(shape), depth_m=dep.reshape(shape)
    )
