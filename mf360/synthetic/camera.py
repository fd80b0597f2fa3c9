"""The fish-eye cameras: per-pixel rays through the MEI model, the ego body, shading, the sky.

A camera's rays in its own frame depend only on its intrinsics, so they are unprojected once per
camera and image size. Pixels past the fold-back angle have no ray and stay black. Rays that hit the
ego car's body (two boxes fixed in the Velodyne frame, `rig.EGO_BODY`) are rigidly attached to the
camera too: they are found once and drawn as the car's silver paint, like the bottom of the real
KITTI-360 fish-eye images.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from mf360.fisheye.mei import MEICamera
from mf360.synthetic import rig
from mf360.synthetic.mesh import Mesh, box, dot, rotate
from mf360.synthetic.raycast import ray_box_distance
from mf360.synthetic.scene import EGO

PIXEL_NOISE = 1.5  # camera noise, standard deviation in 8-bit levels
_NOISE_SLACK = 65536
EGO_RGB = np.array([0.97, 1.0, 1.04]) / (np.array([0.299, 0.587, 0.114]) @ [0.97, 1.0, 1.04])


@dataclass(frozen=True)
class FisheyeView:
    """Pixel rays of one fish-eye camera at one image size.

    Attributes:
        camera: 2 or 3.
        width, height: image size in pixels.
        pixel: (P,) int64 flat indices (row * width + col) of pixels that have a ray.
        rays_cam: (P, 3) float64 unit rays in the camera frame.
        world: (Q,) int64 indices into `pixel` of the rays that see the world.
        ego_index: (E,) int64 indices into `pixel` of the rays that hit the ego body.
        ego_t_m: (E,) float64 distance to the ego body along those rays.
        ego_normal_velo: (E, 3) float64 outward normal of the ego body there, Velodyne frame.
        ego_albedo: (E,) float64 albedo of the ego body there (paint, roof-rack bars).
        vignette: (P,) float64 brightness factor of the lens (1 on the axis).
        noise: (P + 65536, 3) float32 bank of sensor noise in 8-bit levels (fixed seed); a frame
            uses a window of it at a random offset.
    """

    camera: int
    width: int
    height: int
    pixel: np.ndarray
    rays_cam: np.ndarray
    world: np.ndarray
    ego_index: np.ndarray
    ego_t_m: np.ndarray
    ego_normal_velo: np.ndarray
    ego_albedo: np.ndarray
    vignette: np.ndarray
    noise: np.ndarray

    @functools.cached_property
    def rays_world_cam(self) -> np.ndarray:
        """(Q, 3) float64 the rays that see the world, camera frame."""
        return self.rays_cam[self.world]

    def ego_mask(self) -> np.ndarray:
        """(H, W) bool: True where the ego car's body covers the image."""
        out = np.zeros(self.width * self.height, dtype=bool)
        out[self.pixel[self.ego_index]] = True
        return out.reshape(self.height, self.width)


def ego_body_hits(origin_velo: np.ndarray, dirs_velo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance and normal where rays (Velodyne frame) first hit the ego body (inf: no hit)."""
    best = np.full(dirs_velo.shape[0], np.inf)
    normal = np.zeros_like(dirs_velo)
    for part in rig.EGO_BODY:
        t, n = ray_box_distance(origin_velo, dirs_velo, np.array(part.lo), np.array(part.hi))
        closer = t < best
        best[closer] = t[closer]
        normal[closer] = n[closer]
    return best, normal


def ego_albedo(points_velo: np.ndarray) -> np.ndarray:
    """(N,) albedo of the ego body at points on it (Velodyne frame): silver paint, a slightly
    darker lower body, and the dark transverse bars of the roof rack the cameras are mounted on."""
    roof = rig.EGO_BODY[0]
    on_roof = points_velo[:, 2] > roof.lo[2] + 0.01
    albedo = np.where(on_roof, 0.55, 0.45)
    bars = on_roof & (
        np.minimum(np.abs(points_velo[:, 0] - 0.85), np.abs(points_velo[:, 0] + 0.7)) < 0.06
    )
    albedo[bars] = 0.08
    return albedo


@functools.cache
def ego_body_mesh() -> Mesh:
    """The ego body boxes as triangles in the Velodyne frame (surface id EGO)."""
    return Mesh.concat([box(part.lo, part.hi, EGO, -1) for part in rig.EGO_BODY])


@functools.lru_cache(maxsize=4)
def fisheye_view(camera: int, image_size: int) -> FisheyeView:
    """The (cached) pixel rays of `image_0{camera}` rendered at `image_size` x `image_size`."""
    intr = rig.fisheye_intrinsics(camera, image_size)
    mei = MEICamera(intr)
    rows, cols = np.mgrid[0 : intr.height, 0 : intr.width]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    rays, valid = mei.unproject(uv)
    pixel = np.flatnonzero(valid)
    rays = rays[pixel]
    off_axis = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    vignette = 1.0 - 0.35 * (off_axis / np.radians(mei.max_angle_deg)) ** 4
    return camera_view(camera, intr.width, intr.height, pixel, rays, vignette, noise_seed=camera)


def camera_view(
    camera: int,
    width: int,
    height: int,
    pixel: np.ndarray,
    rays_cam: np.ndarray,
    vignette: np.ndarray,
    noise_seed: int,
) -> FisheyeView:
    """The view of camera k's pixel rays (any model): ego-body hits, vignette and noise bank.

    Args:
        camera: k of `image_0k` (its pose is `rig.cam_to_velo(k)`).
        pixel, rays_cam: (P,) flat pixel indices and (P, 3) unit rays in the camera frame.
        vignette: (P,) brightness factor; noise_seed: seed of the fixed noise bank.
    """
    cam_to_velo = rig.cam_to_velo(camera)
    dirs_velo = rotate(cam_to_velo[:3, :3], rays_cam)
    ego_t, ego_n = ego_body_hits(cam_to_velo[:3, 3], dirs_velo)
    on_ego = np.isfinite(ego_t)
    return FisheyeView(
        camera=camera,
        width=width,
        height=height,
        pixel=pixel,
        rays_cam=rays_cam,
        world=np.flatnonzero(~on_ego),
        ego_index=np.flatnonzero(on_ego),
        ego_t_m=ego_t[on_ego],
        ego_normal_velo=ego_n[on_ego],
        ego_albedo=ego_albedo(cam_to_velo[:3, 3] + dirs_velo[on_ego] * ego_t[on_ego, None]),
        vignette=vignette,
        noise=np.random.default_rng(noise_seed).standard_normal(
            (pixel.shape[0] + _NOISE_SLACK, 3), dtype=np.float32
        )
        * np.float32(PIXEL_NOISE),
    )


def sky_colour(dirs: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """(N, 3) float64 linear RGB of the sky seen along unit directions `dirs` (street frame, z up)."""
    up = np.clip(dirs[:, 2], 0.0, 1.0)[:, None]
    horizon = np.array([0.78, 0.85, 0.95])
    zenith = np.array([0.22, 0.42, 0.85])
    t = np.sqrt(up)
    colour = horizon * (1 - t) + zenith * t
    glow = np.clip(dot(dirs, sun), 0.0, 1.0)[:, None] ** 32
    return colour + 0.6 * glow


_TONE_LEVELS = 4096
_TONE_LUT = (np.linspace(0.0, 1.0, _TONE_LEVELS) ** (1.0 / 2.2) * 255.0).astype(np.float32)


def tone_map(linear: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, ~1] -> float32 display levels in [0, 255] (gamma 2.2, by table)."""
    index = np.clip(linear * (_TONE_LEVELS - 1) + 0.5, 0, _TONE_LEVELS - 1).astype(np.intp)
    return _TONE_LUT[index]


def lambert(normals: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """(N,) float64 brightness: sky ambient plus a sun-lit diffuse term."""
    diffuse = np.clip(dot(normals, sun), 0.0, 1.0)
    sky = 0.62 + 0.08 * normals[:, 2]
    return sky + 0.3 * diffuse
