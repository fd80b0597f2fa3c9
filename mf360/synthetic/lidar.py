"""A Velodyne HDL-64E: beam pattern, return model, and the ring-by-ring order of KITTI-360 scans.

Beam pattern: 64 beams between +1.94 and -25.0 deg in two blocks with the uneven vertical spacing
of the real sensor (upper 32 about 0.34 deg apart, lower 32 about 0.52 deg apart). Each laser fires
from its own height above the Velodyne origin (about 0.20 m for the upper block, 0.12 m for the
lower), so a ring's elevation seen from the origin changes with range, as in real scans. Both
tables are fitted to the real KITTI-360 scan `velodyne_0000003000.bin`: every real ring satisfies
`z = height + rho * tan(elevation)` (rho the horizontal distance) to within 1 mm. 2000 azimuth
steps per revolution (0.18 deg), each beam slightly offset in azimuth as the real lasers are.

Order (learned from the real scan `velodyne_0000003000.bin`): ring by ring from the highest beam to
the lowest; within a ring, azimuth `atan2(y, x)` increases from just above 0 deg (straight ahead)
counter-clockwise (towards +y, the left) to 360 deg. Rays without a return are simply absent.

Returns: none for the sky, the ego car's body, or beyond 80 m from the laser; weak echoes (dark
surfaces, grazing angles, long range) are lost at random; 1 cm range noise. Intensity follows the
reflectivity (905 nm, not the camera's albedo) and the incidence angle, with noise, quantised to 1/256 as in the real data.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

N_BEAMS = 64
AZIMUTH_STEPS = 2000
MAX_RANGE_M = 80.0
RANGE_NOISE_M = 0.01
INTENSITY_NOISE = 0.02
NEAR_FIELD_M = 5.0
# Kept echoes weaker than this read intensity 0 (about 7 % of the real scan's points).
ZERO_SIGNAL = 0.02
# Extra random loss of the lower block's returns (the real scan's lower rings miss 10-25 %).
LOWER_BLOCK_LOSS = 0.12


# Per-beam elevation (deg) and laser height above the Velodyne origin (m), highest beam first,
# fitted to the real scan (see the module docstring).
BEAM_ELEVATION_DEG = (
    1.937, 1.574, 1.305, 0.872, 0.579, 0.181, -0.089, -0.452, -0.803, -1.201, -1.494, -1.833,
    -2.208, -2.547, -2.874, -3.236, -3.539, -3.936, -4.216, -4.588, -4.914, -5.251, -5.611, -5.958,
    -6.329, -6.676, -6.999, -7.287, -7.679, -8.058, -8.310, -8.711, -9.026, -9.574, -10.062,
    -10.471, -10.957, -11.599, -12.115, -12.562, -13.041, -13.485, -14.048, -14.598, -15.189,
    -15.657, -16.177, -16.554, -17.187, -17.730, -18.323, -18.797, -19.320, -19.736, -20.223,
    -20.788, -21.318, -21.936, -22.438, -22.857, -23.322, -23.971, -24.507, -24.999,
)  # fmt: skip
BEAM_HEIGHT_M = (
    0.2091, 0.2086, 0.2083, 0.2077, 0.2073, 0.2068, 0.2065, 0.2060, 0.2056, 0.2051, 0.2048, 0.2044,
    0.2040, 0.2036, 0.2032, 0.2028, 0.2025, 0.2021, 0.2018, 0.2014, 0.2011, 0.2008, 0.2005, 0.2001,
    0.1998, 0.1995, 0.1992, 0.1990, 0.1987, 0.1984, 0.1982, 0.1978, 0.1258, 0.1254, 0.1250, 0.1247,
    0.1244, 0.1239, 0.1236, 0.1233, 0.1229, 0.1226, 0.1223, 0.1219, 0.1215, 0.1212, 0.1209, 0.1207,
    0.1203, 0.1200, 0.1196, 0.1194, 0.1191, 0.1188, 0.1186, 0.1183, 0.1180, 0.1176, 0.1174, 0.1172,
    0.1169, 0.1166, 0.1163, 0.1160,
)  # fmt: skip


def beam_elevations_deg() -> np.ndarray:
    """(64,) float64 beam elevations, highest first (the ring order of a scan)."""
    return np.array(BEAM_ELEVATION_DEG)


@functools.cache
def beam_azimuth_offsets() -> np.ndarray:
    """(64,) float64 fixed azimuth offset of each beam, in azimuth steps ([0, 1))."""
    return np.random.default_rng(64).random(N_BEAMS)


def beam_extra_loss() -> np.ndarray:
    """(64 * 2000,) float64 per-ray loss probability in scan order: LOWER_BLOCK_LOSS on the lower block."""
    loss = np.zeros((N_BEAMS, AZIMUTH_STEPS))
    loss[N_BEAMS // 2 :] = LOWER_BLOCK_LOSS
    return loss.reshape(-1)


def ray_origins() -> np.ndarray:
    """(64 * 2000, 3) float64 ray origins in the Velodyne frame (each laser's height), scan order."""
    origins = np.zeros((N_BEAMS, AZIMUTH_STEPS, 3))
    origins[:, :, 2] = np.array(BEAM_HEIGHT_M)[:, None]
    return origins.reshape(-1, 3)


def ray_directions(frame_offset: float) -> np.ndarray:
    """(64 * 2000, 3) float64 unit ray directions in the Velodyne frame, in scan order.

    Args:
        frame_offset: where this revolution starts, in azimuth steps ([0, 1)).
    """
    elev = np.radians(beam_elevations_deg())[:, None]  # [64, 1]
    steps = (
        np.arange(AZIMUTH_STEPS)[None, :] + (beam_azimuth_offsets()[:, None] + frame_offset) % 1.0
    )
    az = steps * (2.0 * np.pi / AZIMUTH_STEPS)  # [64, 2000]
    cos_e = np.cos(elev)
    dirs = np.stack(
        [cos_e * np.cos(az), cos_e * np.sin(az), np.broadcast_to(np.sin(elev), az.shape)], axis=-1
    )
    return dirs.reshape(-1, 3)


@dataclass(frozen=True)
class LidarReturns:
    """What the sensor recorded for a set of rays.

    Attributes:
        keep: (N,) bool, the ray produced a return.
        range_m: (K,) float64 measured distance from the laser along the ray, for the kept rays.
        intensity: (K,) float32 intensity in [0, 255/256], multiples of 1/256.
    """

    keep: np.ndarray
    range_m: np.ndarray
    intensity: np.ndarray


def lidar_returns(
    t_m: np.ndarray,
    reflectivity: np.ndarray,
    cos_incidence: np.ndarray,
    blocked: np.ndarray,
    rng: np.random.Generator,
    extra_loss: np.ndarray | None = None,
) -> LidarReturns:
    """The return model.

    Args:
        t_m: (N,) float64 true distance to the first hit (inf: sky).
        reflectivity: (N,) float64 LiDAR reflectivity at the hit (ignored on misses).
        cos_incidence: (N,) float64 |cos| of the angle between ray and surface normal.
        blocked: (N,) bool, the ray hits the ego car first.
        rng: this frame's generator (noise, drop-outs).
        extra_loss: (N,) float64 probability that a ray's return is lost whatever its strength
            (`beam_extra_loss` for a whole scan), or None.
    """
    n = t_m.shape[0]
    noise = rng.standard_normal((2, n))
    echo = reflectivity * (0.6 + 0.4 * cos_incidence)
    # The returned power falls with the incidence cosine and, past 20 m, with range squared; weak
    # echoes are lost at random (grazing asphalt far away, dark glass, black paint) and the weakest
    # kept ones read intensity 0, like the real scanner's.
    # Below NEAR_FIELD_M the receiver sees less of the echo (the real scan reads intensity 0 on
    # about 20 % of its points closer than 5 m, against 4-5 % at 5-20 m).
    with np.errstate(invalid="ignore"):
        near = np.minimum(1.0, (t_m / NEAR_FIELD_M) ** 2)
        signal = reflectivity * cos_incidence * near / np.maximum(1.0, (t_m / 20.0) ** 2)
    u = rng.random((2, n))
    lost = (u[0] < np.exp(-signal / 0.012)) | (u[1] < 0.008)
    if extra_loss is not None:
        lost |= u[1] > 1.0 - extra_loss
    measured = t_m + RANGE_NOISE_M * noise[0]
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(t_m) & (measured <= MAX_RANGE_M) & (measured > 0) & ~blocked & ~lost
    raw = 0.12 + 0.9 * echo + INTENSITY_NOISE * noise[1]
    raw[signal < ZERO_SIGNAL] = 0.0
    quantised = np.floor(np.clip(raw[keep], 0.0, 1.0) * 256.0).clip(0, 255) / 256.0
    return LidarReturns(keep=keep, range_m=measured[keep], intensity=quantised.astype(np.float32))
