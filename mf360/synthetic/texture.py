"""Materials and procedural textures: a camera albedo and a LiDAR reflectivity, two properties.

A material is a kind (how its texture is computed), a base albedo and a chroma for the camera
(visible light), and a base reflectivity for the LiDAR (905 nm). The two are drawn independently,
as they are independent in the real world: green leaves and grass are dark in the image and bright
at 905 nm, glass shows the sky to the camera and returns almost nothing to the LiDAR, a car's
colour says little about its paint's near-infrared echo. Only retro-reflectors (lane markings,
number plates, sign panels, a bollard's band) are bright for both, as in real scans. The
textures vary both properties over a surface with their own noise (`shade_albedo` for the camera,
`shade_reflectivity` for the LiDAR); where a texture has parts (windows in a facade, markings on
asphalt, the kerb), both sensors see the parts, each with its own values. On the real KITTI-360
pair luminance and intensity barely correlate (Spearman rho -0.08, `tools/camera_lidar_corr.py`);
one property driving both sensors gave the synthetic world +0.6 to +0.8.

The chroma is normalised to unit luminance: a surface's grey value in the image is proportional to
its albedo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Texture kinds.
PLAIN = 0
GROUND = 1  # the z = 0 plane: road (asphalt, markings, crosswalks) and verge (grass)
SIDEWALK = 2  # tiles on top, kerb stone near the road and on the vertical faces
FACADE = 3  # windows on floors, roof on top faces
FOLIAGE = 4  # noisy leaves
GLASS = 5  # plain to the camera; to the LiDAR whatever the beam finds behind it, or a glint

KIND_NAMES = {
    PLAIN: "plain",
    GROUND: "ground",
    SIDEWALK: "sidewalk",
    FACADE: "facade",
    FOLIAGE: "foliage",
    GLASS: "glass",
}

# Rec. 601 luma weights: chroma vectors are scaled to unit luminance with these.
LUMA = np.array([0.299, 0.587, 0.114])

# Columns of MaterialTable.params per kind.
# FACADE: building x0, y0 (texture origin), floor height, ground-floor height, window width,
#         window height, window spacing, top of windows (z), glass albedo, roof albedo, shop flag.
# SIDEWALK: |y| of the road edge, kerb width.
N_PARAMS = 11

# Reflectivity (905 nm) of a material added without one: most painted, built and clothed surfaces
# lie in this band whatever their colour.
DEFAULT_REFLECTIVITY = (0.1, 0.6)
# Retro-reflectors: bright in both sensors.
RETRO_REFLECTIVITY = (0.8, 0.95)
# A beam through window glass returns from what lies behind it (seats, curtains, a room) or, near
# normal incidence, a glint: its reflectivity is drawn per point in this range, unrelated to the
# glass's look in the image. Frames are painted.
GLASS_REFLECTIVITY = (0.02, 0.6)
FRAME_REFLECTIVITY = 0.35


def chroma(rgb: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """(3,) RGB colour scaled to unit luminance (a hue; the albedo sets the brightness)."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / float(LUMA @ rgb)


@dataclass(frozen=True)
class MaterialTable:
    """All materials of a scene.

    Attributes:
        kind: (M,) int32 texture kind (PLAIN, GROUND, ...).
        albedo: (M,) float64 base camera albedo in [0, 1].
        rgb: (M, 3) float64 chroma with unit luminance.
        params: (M, N_PARAMS) float64 kind-specific parameters (see the module constants).
        reflectivity: (M,) float64 base LiDAR reflectivity in [0, 1], drawn apart from `albedo`.
    """

    kind: np.ndarray
    albedo: np.ndarray
    rgb: np.ndarray
    params: np.ndarray
    reflectivity: np.ndarray


class MaterialBuilder:
    """Collects materials while a scene is built; `add` returns the new material's index.

    Args:
        rng: the generator of the reflectivities, apart from the scene's: drawing them leaves
            every geometry and colour draw of the scene as it was.
    """

    def __init__(self, rng: np.random.Generator | None = None) -> None:
        self._rows: list[tuple[int, float, np.ndarray, np.ndarray, float]] = []
        self._rng = rng if rng is not None else np.random.default_rng(905)

    def reflectivity(self, value: float | tuple[float, float] = DEFAULT_REFLECTIVITY) -> float:
        """`value`, or a draw uniform in [lo, hi) from the reflectivity generator."""
        if isinstance(value, tuple):
            return float(self._rng.uniform(*value))
        return float(value)

    def add(
        self,
        kind: int,
        albedo: float,
        rgb: tuple[float, float, float] | np.ndarray,
        params: tuple[float, ...] = (),
        reflectivity: float | tuple[float, float] = DEFAULT_REFLECTIVITY,
    ) -> int:
        """A material of camera `albedo` and chroma `rgb` and LiDAR `reflectivity` (a value, or a
        (lo, hi) range drawn from independently of the albedo)."""
        p = np.zeros(N_PARAMS)
        p[: len(params)] = params
        self._rows.append((kind, float(albedo), chroma(rgb), p, self.reflectivity(reflectivity)))
        return len(self._rows) - 1

    def __len__(self) -> int:
        return len(self._rows)

    def build(self) -> MaterialTable:
        return MaterialTable(
            kind=np.array([r[0] for r in self._rows], dtype=np.int32),
            albedo=np.array([r[1] for r in self._rows], dtype=np.float64),
            rgb=np.stack([r[2] for r in self._rows]),
            params=np.stack([r[3] for r in self._rows]),
            reflectivity=np.array([r[4] for r in self._rows], dtype=np.float64),
        )


@dataclass(frozen=True)
class RoadMarkings:
    """What the GROUND texture needs to know about the street (metres, street frame)."""

    road_half_width_m: float
    lane_width_m: float
    lanes_per_direction: int
    parking_width_m: float  # 0 without a parking lane
    dash_phase_m: float
    crosswalks_x_m: tuple[float, ...]
    asphalt_albedo: float
    marking_albedo: float
    verge_albedo: float
    seed: int
    # LiDAR reflectivity (905 nm) of the ground's parts, drawn apart from the albedos.
    asphalt_reflectivity: float = 0.15
    marking_reflectivity: float = 0.85  # retro-reflective paint
    verge_reflectivity: float = 0.5  # grass: bright in the near infrared
    kerb_reflectivity: float = 0.4


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Integer lattice -> uniform [0, 1) float64, platform independent (wrapping uint64 arithmetic)."""
    h = (ix.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) ^ (
        iy.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
    )
    h ^= np.uint64((seed * 0x165667B19E3779F9) & 0xFFFFFFFFFFFFFFFF)
    h ^= h >> np.uint64(31)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def value_noise(x: np.ndarray, y: np.ndarray, cell_m: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1): bilinear (smoothstep) interpolation of a hashed lattice."""
    gx, gy = x / cell_m, y / cell_m
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx = fx * fx * (3.0 - 2.0 * fx)
    fy = fy * fy * (3.0 - 2.0 * fy)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    a = _hash(ix, iy, seed)
    b = _hash(ix + 1, iy, seed)
    c = _hash(ix, iy + 1, seed)
    d = _hash(ix + 1, iy + 1, seed)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


_WHITE = chroma((1.0, 1.0, 1.0))
_ASPHALT = chroma((0.95, 0.97, 1.0))
_GRASS = chroma((0.45, 0.65, 0.25))
_KERB = chroma((0.95, 0.95, 0.92))
_GLASS = chroma((0.55, 0.65, 0.8))
_FRAME = chroma((0.95, 0.95, 0.95))


def shade_albedo(
    materials: MaterialTable,
    markings: RoadMarkings,
    material: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and chroma at surface points.

    Args:
        material: (N,) int material index of each hit.
        points: (N, 3) float64 hit points in the street frame (x along the street, z up, road z = 0).
        normals: (N, 3) float64 unit surface normals, street frame.

    Returns:
        albedo: (N,) float64 in [0, 1]; rgb: (N, 3) float64 chroma (unit luminance).
    """
    albedo = materials.albedo[material].copy()
    rgb = materials.rgb[material].copy()
    kind = materials.kind[material]
    for k, fn in ((GROUND, _ground), (SIDEWALK, _sidewalk), (FACADE, _facade), (FOLIAGE, _foliage)):
        sel = np.flatnonzero(kind == k)
        if sel.size:
            a, c = fn(
                materials, markings, material[sel], points[sel], normals[sel], albedo[sel], rgb[sel]
            )
            albedo[sel], rgb[sel] = a, c
    return np.clip(albedo, 0.0, 1.0), rgb


def _ground(materials, markings, material, points, normals, albedo, rgb):
    """Asphalt with lane markings and crosswalks on the road; grass on the verge."""
    m = markings
    x, y = points[:, 0], points[:, 1]
    ay = np.abs(y)
    road = ay < m.road_half_width_m
    n1 = value_noise(x, y, 1.7, m.seed)
    n2 = value_noise(x, y, 0.23, m.seed + 1)
    albedo = m.asphalt_albedo * (1.0 + 0.25 * (n1 - 0.5) + 0.3 * (n2 - 0.5))
    rgb = np.broadcast_to(_ASPHALT, points.shape).copy()
    # Verge: grass with a coarser noise.
    verge = ~road
    albedo[verge] = m.verge_albedo * (0.75 + 0.5 * n1[verge] + 0.2 * (n2[verge] - 0.5))
    rgb[verge] = _GRASS
    line = _marking_mask(m, x, y) & road
    albedo[line] = m.marking_albedo * (1.0 + 0.1 * (n2[line] - 0.5))
    rgb[line] = _WHITE
    return albedo, rgb


def _sidewalk(materials, markings, material, points, normals, albedo, rgb):
    """Paving tiles with per-tile albedo; the kerb band and the kerb's vertical face are lighter."""
    params = materials.params[material]
    edge, kerb_w = params[:, 0], params[:, 1]
    x, y = points[:, 0], points[:, 1]
    tile = _hash(
        np.floor(x / 0.4).astype(np.int64), np.floor(y / 0.4).astype(np.int64), markings.seed + 7
    )
    albedo = albedo * (0.85 + 0.3 * tile)
    kerb = (np.abs(y) - edge < kerb_w) | (np.abs(normals[:, 2]) < 0.5)
    albedo[kerb] = 0.55
    rgb[kerb] = _KERB
    return albedo, rgb


def _facade(materials, markings, material, points, normals, albedo, rgb):
    """Rows of windows (dark glass in light frames) on the walls, a darker roof on top."""
    p = materials.params[material]
    x0, y0, floor_h, ground_h, win_w, win_h, spacing, top_z, glass, roof, shop = p.T
    along_x = np.abs(normals[:, 1]) >= np.abs(normals[:, 0])
    u = np.where(along_x, points[:, 0] - x0, points[:, 1] - y0)
    z = points[:, 2]
    # Upper floors: one window per bay, sill 0.9 m above each floor.
    level = np.floor((z - ground_h) / floor_h)
    vz = z - ground_h - level * floor_h
    bay = np.mod(u, spacing) - 0.5 * spacing
    upper = (z >= ground_h) & (z < top_z)
    in_win = upper & (np.abs(bay) < 0.5 * win_w) & (vz > 0.9) & (vz < 0.9 + win_h)
    in_frame = upper & (np.abs(bay) < 0.5 * win_w + 0.1) & (vz > 0.8) & (vz < 1.0 + win_h) & ~in_win
    # Ground floor: wide shop windows or a plinth with small windows.
    ground = z < ground_h
    shop_bay = np.mod(u, 2.0 * spacing) - spacing
    shop_win = (
        ground
        & (shop > 0.5)
        & (np.abs(shop_bay) < spacing - 0.45)
        & (z > 0.5)
        & (z < ground_h - 0.6)
    )
    plinth = ground & (shop <= 0.5) & (z < 0.6)
    small_win = (
        ground & (shop <= 0.5) & (np.abs(bay) < 0.4 * win_w) & (z > 1.2) & (z < ground_h - 0.7)
    )
    glass_px = in_win | shop_win | small_win
    albedo = albedo.copy()
    albedo[in_frame] = 0.75
    rgb[in_frame] = _FRAME
    albedo[plinth] *= 0.6
    albedo[glass_px] = glass[glass_px]
    rgb[glass_px] = _GLASS
    top = normals[:, 2] > 0.5
    albedo[top] = roof[top]
    return albedo, rgb


def _foliage(materials, markings, material, points, normals, albedo, rgb):
    """Leaves: albedo noise at two scales."""
    n = value_noise(
        points[:, 0] + 3.1 * points[:, 2],
        points[:, 1] - 1.7 * points[:, 2],
        0.35,
        markings.seed + 3,
    )
    m = value_noise(points[:, 0], points[:, 1] + points[:, 2], 1.3, markings.seed + 4)
    return albedo * (0.7 + 0.4 * n + 0.3 * (m - 0.5)), rgb


def shade_reflectivity(
    materials: MaterialTable,
    markings: RoadMarkings,
    material: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
) -> np.ndarray:
    """LiDAR reflectivity at surface points: the textures' parts with their own values and noise.

    Args:
        material: (N,) int material index of each hit.
        points: (N, 3) float64 hit points in the street frame (x along the street, z up, road z = 0).
        normals: (N, 3) float64 unit surface normals, street frame.

    Returns:
        (N,) float64 in [0, 1].
    """
    refl = materials.reflectivity[material].copy()
    kind = materials.kind[material]
    for k, fn in (
        (GROUND, _ground_reflectivity),
        (SIDEWALK, _sidewalk_reflectivity),
        (FACADE, _facade_reflectivity),
        (FOLIAGE, _foliage_reflectivity),
        (GLASS, _glass_reflectivity),
    ):
        sel = np.flatnonzero(kind == k)
        if sel.size:
            refl[sel] = fn(materials, markings, material[sel], points[sel], normals[sel], refl[sel])
    return np.clip(refl, 0.0, 1.0)


# Seeds of the reflectivity noise, apart from the albedo's (markings.seed + 0 .. 7).
_REFL_SEED = 1000


def _ground_reflectivity(materials, markings, material, points, normals, refl):
    """Asphalt (its own grain), retro-reflective markings, grass on the verge."""
    m = markings
    x, y = points[:, 0], points[:, 1]
    road = np.abs(y) < m.road_half_width_m
    n = value_noise(x, y, 0.9, m.seed + _REFL_SEED)
    out = m.asphalt_reflectivity * (0.8 + 0.4 * n)
    out[~road] = m.verge_reflectivity * (0.75 + 0.5 * n[~road])
    line = _marking_mask(m, x, y) & road
    out[line] = m.marking_reflectivity
    return out


def _marking_mask(m: RoadMarkings, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Where the ground is painted (lane lines, edge lines, crosswalks): both sensors see it."""
    ay = np.abs(y)
    half_line = 0.075
    travel = m.lanes_per_direction * m.lane_width_m
    dashed = np.mod(x + m.dash_phase_m, 9.0) < 3.0
    line = np.zeros(x.shape, dtype=bool)
    if m.lanes_per_direction == 1:
        line |= (ay < half_line) & dashed
    else:
        line |= np.abs(ay - 0.12) < half_line  # double solid centre line
        for k in range(1, m.lanes_per_direction):
            line |= (np.abs(ay - k * m.lane_width_m) < half_line) & dashed
    line |= np.abs(ay - travel - half_line) < half_line  # solid edge of the travel lanes
    for xc in m.crosswalks_x_m:
        line |= (np.abs(x - xc) < 2.0) & (ay < travel) & (np.mod(y + 0.25, 1.0) < 0.5)
    return line


def _sidewalk_reflectivity(materials, markings, material, points, normals, refl):
    """Paving tiles, each with its own reflectivity (not its albedo's draw); the kerb stone."""
    params = materials.params[material]
    edge, kerb_w = params[:, 0], params[:, 1]
    x, y = points[:, 0], points[:, 1]
    tile = _hash(
        np.floor(x / 0.4).astype(np.int64),
        np.floor(y / 0.4).astype(np.int64),
        markings.seed + _REFL_SEED + 1,
    )
    out = refl * (0.85 + 0.3 * tile)
    kerb = (np.abs(y) - edge < kerb_w) | (np.abs(normals[:, 2]) < 0.5)
    out[kerb] = markings.kerb_reflectivity
    return out


def _facade_reflectivity(materials, markings, material, points, normals, refl):
    """Walls at the material's reflectivity; glass returns little, frames are painted; the roof
    has its own reflectivity per building."""
    p = materials.params[material]
    x0, y0, floor_h, ground_h, win_w, win_h, spacing, top_z, _glass, _roof, shop = p.T
    along_x = np.abs(normals[:, 1]) >= np.abs(normals[:, 0])
    u = np.where(along_x, points[:, 0] - x0, points[:, 1] - y0)
    z = points[:, 2]
    level = np.floor((z - ground_h) / floor_h)
    vz = z - ground_h - level * floor_h
    bay = np.mod(u, spacing) - 0.5 * spacing
    upper = (z >= ground_h) & (z < top_z)
    in_win = upper & (np.abs(bay) < 0.5 * win_w) & (vz > 0.9) & (vz < 0.9 + win_h)
    in_frame = upper & (np.abs(bay) < 0.5 * win_w + 0.1) & (vz > 0.8) & (vz < 1.0 + win_h) & ~in_win
    ground = z < ground_h
    shop_bay = np.mod(u, 2.0 * spacing) - spacing
    shop_win = (
        ground
        & (shop > 0.5)
        & (np.abs(shop_bay) < spacing - 0.45)
        & (z > 0.5)
        & (z < ground_h - 0.6)
    )
    small_win = (
        ground & (shop <= 0.5) & (np.abs(bay) < 0.4 * win_w) & (z > 1.2) & (z < ground_h - 0.7)
    )
    grain = value_noise(u, z, 0.8, markings.seed + _REFL_SEED + 2)
    out = refl * (0.85 + 0.3 * grain)
    out[in_frame] = FRAME_REFLECTIVITY
    glass_px = in_win | shop_win | small_win
    out[glass_px] = behind_glass(points[glass_px], markings.seed)
    top = normals[:, 2] > 0.5
    roof_refl = 0.1 + 0.3 * _hash(material, np.zeros_like(material), markings.seed + _REFL_SEED + 3)
    out[top] = roof_refl[top]
    return out


def _foliage_reflectivity(materials, markings, material, points, normals, refl):
    """Leaves: bright in the near infrared, with their own noise (not the albedo's)."""
    n = value_noise(
        points[:, 0] - 2.3 * points[:, 2],
        points[:, 1] + 1.1 * points[:, 2],
        0.5,
        markings.seed + _REFL_SEED + 4,
    )
    return refl * (0.7 + 0.6 * n)


def behind_glass(points: np.ndarray, seed: int) -> np.ndarray:
    """(N,) reflectivity a beam through glass finds at (N, 3) street-frame points: drawn per
    10 cm cell in `GLASS_REFLECTIVITY` (fixed in the scene, so a frame later sees the same)."""
    lo, hi = GLASS_REFLECTIVITY
    cell = np.floor(points / 0.1).astype(np.int64)
    u = _hash(cell[:, 0] * 73856093 + cell[:, 2], cell[:, 1], seed + _REFL_SEED + 5)
    return lo + (hi - lo) * u


def _glass_reflectivity(materials, markings, material, points, normals, refl):
    return behind_glass(points, markings.seed)
