"""Scan unfolding: recover the laser ring of each point from the order a KITTI scan is stored in.

A KITTI-360 Velodyne file holds the 64 lasers one after the other, top laser first; each laser's
points sweep one full turn in azimuth, starting where the scan was cut: straight ahead (yaw 0),
where the cameras trigger. In the real sample (velodyne_0000003000.bin) every azimuth step within
a ring goes the same way (yaw decreases), each ring wraps once at the back (yaw +-pi, which is NOT
a ring boundary), and the seven lowest lasers have no returns for the first 0.2 to 0.5 rad ahead
(the bonnet), so a ring may start well after the cut.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

# A scan stored ring by ring sweeps monotonically; above this share of backward azimuth steps it is not.
MAX_BACKWARD_STEP_FRACTION = 0.01
_CLIP = 0.01  # sin(pitch) jumps are clipped at about 0.6 deg, about 1.5 laser spacings


def unfold_rings(
    yaw: np.ndarray, sin_pitch: np.ndarray, max_rings: int, kernels: ModuleType | None = None
) -> tuple[np.ndarray | None, str]:
    """Ring index of each point from the azimuths in scan order.

    Rule: a new ring starts at a point where the sweep crosses the seam (its rotation past the seam
    drops by more than pi), provided the current ring has already turned by more than pi
    (hysteresis, so jitter right at the seam cannot split a ring). The seam is first taken at the
    azimuth of the first point, then moved back by `_refine_seam` if the first laser's returns start
    late (as the lowest lasers' do in KITTI, whose first metres ahead are hidden by the bonnet).

    Args:
        yaw: (N,) float64 azimuth in radians of each point, in the order the scan stores them.
        sin_pitch: (N,) float64 z / r of each point (only to place the seam).
        max_rings: give up once more rings than this are found.
        kernels: `mf360.projection._compiled` to run the sweep in one compiled loop (the same
            arithmetic in the same order, so the same rings), or None for numpy.
    Returns:
        (ring, reason): ring is (N,) intp ring index in 0..num_rings-1 in scan order, or None when the
        scan does not look stored ring by ring or has more than `max_rings` rings; reason says why.
    """
    n = yaw.shape[0]
    if n < 2:
        return None, f"{n} points are too few to find rings"
    if kernels is not None:  # the same float64 operations, compiled loops
        step = np.empty(n - 1)
        kernels.wrapped_steps(yaw, step)
    else:
        step = np.diff(yaw)  # wrapped to [-pi, pi] below (np.mod is slow)
        step[step > np.pi] -= 2.0 * np.pi
        step[step < -np.pi] += 2.0 * np.pi
    # numpy's sum on both paths: its pairwise order is the one of record
    direction = 1.0 if step.sum() >= 0 else -1.0  # rotation sense of the sweep in scan order
    if kernels is not None:
        backward = kernels.count_backward(step, direction) / step.size
    else:
        backward = np.count_nonzero(direction * step < 0) / step.size
    if backward > MAX_BACKWARD_STEP_FRACTION:
        return (
            None,
            f"scan is not stored ring by ring ({backward:.0%} of azimuth steps go backwards)",
        )
    if kernels is not None:
        ring = np.empty(n, dtype=np.intp)
        past_seam = np.empty(n)
        num_rings = kernels.sweep_rings(yaw, step, direction, max_rings, ring, past_seam)
        if num_rings < 0:
            return None, f"found more than {max_rings} rings"
        starts = [0] * num_rings  # only its length is used below
    else:
        rotation = np.concatenate([[0.0], np.cumsum(direction * step)])  # turned since point 0
        past_seam = direction * (yaw - yaw[0])  # rotation past the seam, in [0, 2 pi)
        past_seam[past_seam < 0] += 2.0 * np.pi
        starts = [0]
        for i in np.flatnonzero(np.diff(past_seam) < -np.pi) + 1:
            if rotation[i] - rotation[starts[-1]] > np.pi:
                starts.append(int(i))
                if len(starts) > max_rings:
                    return None, f"found more than {max_rings} rings"
        ring = np.zeros(n, dtype=np.intp)
        ring[starts[1:]] = 1
        ring = np.cumsum(ring)
    if len(starts) > 1:
        ring += _refine_seam(ring, past_seam, sin_pitch, kernels)
    return ring, ""


def _refine_seam(
    ring: np.ndarray,
    past_seam: np.ndarray,
    sin_pitch: np.ndarray,
    kernels: ModuleType | None = None,
) -> np.ndarray:
    """Move the seam back to where consecutive points jump from one laser's elevation to the next.

    With the seam at the first point, a cut that really lies `b` radians earlier leaves the first
    `b` radians of every later ring in the ring before it. The true cut lies between the scan's last
    and first point (in rotation). Every threshold there (rotation past the provisional seam from
    which a point belongs to the next ring) places one boundary in each ring; choose the one whose
    boundaries have the largest summed jump of sin(pitch) between the two points they separate
    (jumps clipped, so that a few object edges cannot outweigh 63 ring changes).

    Args:
        ring, past_seam, sin_pitch: as `unfold_rings` has them.
        kernels: `mf360.projection._compiled` for the passes over all points (the same
            operations), or None for numpy.
    Returns:
        (N,) intp 0 or 1 to add to `ring`.
    """
    # Candidates: points later in rotation than the scan's last point, not in the last ring; within
    # a ring they form its tail (rotation increases along a ring). Lowering the threshold past
    # point i moves its ring's boundary from (i, i + 1) to (i - 1, i): gain jump[i - 1] - jump[i].
    if kernels is not None:
        movable, gain = np.empty(ring.shape[0], np.intp), np.empty(ring.shape[0])
        count = kernels.seam_candidates(ring, past_seam, sin_pitch, _CLIP, movable, gain)
        movable, gain = movable[:count], gain[:count]
    else:
        jump = np.minimum(np.abs(np.diff(sin_pitch)), _CLIP)  # jump[i - 1]: points i - 1 and i
        movable = np.flatnonzero(
            (past_seam > past_seam[-1]) & (ring < ring[-1]) & (np.arange(ring.size) > 0)
        )
        gain = jump[movable - 1] - jump[movable]
    move = np.zeros(ring.shape[0], dtype=np.intp)
    if movable.size == 0:
        return move
    order = np.argsort(-past_seam[movable], kind="stable")  # farthest past the seam first
    total = np.cumsum(gain[order])
    m = int(np.argmax(total))
    if total[m] > 0:
        threshold = past_seam[movable[order[m]]]
        if kernels is not None:
            kernels.seam_move(ring, past_seam, threshold, move)
        else:
            move[past_seam >= threshold] = 1
            move[ring == ring[-1]] = 0
    return move
