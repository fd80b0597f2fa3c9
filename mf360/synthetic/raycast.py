"""Closest-hit ray casting of a triangle soup with Embree (open3d's RaycastingScene).

Embree finds which triangle each ray hits; the hit distance is then recomputed in float64 from that
triangle's plane, so the stored geometry does not depend on Embree's float32 arithmetic (or on
the SIMD width it picked on this CPU), and points lie on the surfaces they belong to. Without
open3d the triangle is found by `mf360.synthetic.bvh` (numba) instead; `BACKEND` says which.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from mf360.synthetic.mesh import Mesh, dot

# Which caster finds the hit triangles: "auto" (Embree when open3d imports, else the numba BVH),
# "embree" or "bvh". Read at every call.
BACKEND = os.environ.get("MF360_RAYCAST", "auto")


@dataclass(frozen=True)
class Hits:
    """The closest hits of N rays, for the K rays that hit something.

    Attributes:
        n_rays: N, the number of rays cast.
        ray: (K,) int64 index of each hitting ray, increasing.
        t_m: (K,) float64 distance along the (unit) ray.
        triangle: (K,) int64 index of the hit triangle in the mesh.
        normal: (K, 3) float64 unit surface normal facing the ray (interpolated on curved surfaces).
        surface: (K,) int32 surface id of the hit.
        material: (K,) int32 material index of the hit.
    """

    n_rays: int
    ray: np.ndarray
    t_m: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray
    surface: np.ndarray
    material: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool: the ray hit something."""
        out = np.zeros(self.n_rays, dtype=bool)
        out[self.ray] = True
        return out


def cast_rays(
    mesh: Mesh,
    origin: np.ndarray,
    directions: np.ndarray,
    offsets: np.ndarray | None = None,
    threads: int = 1,
) -> Hits:
    """Cast rays from around one origin against `mesh`.

    Args:
        mesh: the triangles, in the same frame as the rays.
        origin: (3,) float64 reference origin, metres.
        directions: (N, 3) float64 unit ray directions.
        offsets: (N, 3) float64 ray origins relative to `origin` (None: all start at `origin`).
        threads: Embree threads (1 inside multiprocessing workers).

    Returns:
        The closest hit of every ray that hits.
    """
    directions = np.asarray(directions, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    n = directions.shape[0]
    if len(mesh) == 0 or n == 0:
        return _misses(n)
    # Cast relative to the origin to keep precision far from (0, 0) (Embree works in float32).
    local = mesh.vertices - origin  # [T, 3, 3]
    starts = np.zeros((n, 3)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    prim, t_first, uvs = _find_triangles(local, starts, directions, threads)
    idx = np.flatnonzero(prim >= 0)
    tri = prim[idx]
    d = directions[idx]
    # Triangle planes n . p = c in origin-relative float64 coordinates; t recomputed from them
    # (grazing rays keep Embree's value).
    pn = np.cross(local[:, 1] - local[:, 0], local[:, 2] - local[:, 0])  # [T, 3]
    pc = dot(pn, local[:, 0])
    pn_hit = pn[tri]
    denom = dot(pn_hit, d)
    safe = np.abs(denom) > 1e-9 * np.sqrt(dot(pn_hit, pn_hit))
    num = pc[tri] if offsets is None else pc[tri] - dot(pn_hit, offsets[idx])
    t_plane = num / np.where(safe, denom, 1.0)
    t = np.where(safe & (t_plane > 0), t_plane, t_first[idx])
    # Normals: flat triangles (boxes, the ground) use their corner normal, curved ones interpolate.
    nrm = mesh.normals[tri, 0]
    curved = np.flatnonzero(~_is_flat(mesh)[tri])
    if curved.size:
        uv = uvs[idx[curved]]
        nv = mesh.normals[tri[curved]]  # [C, 3, 3]
        w0 = 1.0 - uv[:, 0] - uv[:, 1]
        nc = w0[:, None] * nv[:, 0] + uv[:, 0:1] * nv[:, 1] + uv[:, 1:2] * nv[:, 2]
        nrm[curved] = nc / np.sqrt(dot(nc, nc))[:, None]
    # Two-sided surfaces: the normal faces the viewer.
    nrm[dot(nrm, d) > 0] *= -1.0
    return Hits(
        n_rays=n,
        ray=idx.astype(np.int64),
        t_m=t,
        triangle=tri,
        normal=nrm,
        surface=mesh.surface[tri],
        material=mesh.material[tri],
    )


def _find_triangles(
    local: np.ndarray, starts: np.ndarray, directions: np.ndarray, threads: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) int64 hit triangle (-1: none), (N,) float64 distance, (N, 2) float64 barycentric uv.

    Args:
        local: (T, 3, 3) float64 triangles relative to the rays' reference origin.
        starts: (N, 3) float64 ray origins in that frame; directions: (N, 3) unit.
    """
    if BACKEND not in ("auto", "embree", "bvh"):
        raise ValueError(f"MF360_RAYCAST must be auto, embree or bvh, got {BACKEND!r}")
    o3d = None
    if BACKEND != "bvh":
        try:
            import open3d as o3d  # heavy: imported only where rays are cast
        except ImportError:
            if BACKEND == "embree":
                raise
    if o3d is None:
        from mf360.synthetic.bvh import closest_hits

        return closest_hits(local, starts, directions, threads)
    n = directions.shape[0]
    verts = local.reshape(-1, 3).astype(np.float32)
    faces = np.arange(verts.shape[0], dtype=np.uint32).reshape(-1, 3)
    scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(faces))
    rays = np.zeros((n, 6), dtype=np.float32)
    rays[:, :3] = starts
    rays[:, 3:] = directions
    result = scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    prim = result["primitive_ids"].numpy()
    t32 = result["t_hit"].numpy()
    hit = np.isfinite(t32) & (prim != np.iinfo(np.uint32).max)
    return (
        np.where(hit, prim.astype(np.int64), -1),
        t32.astype(np.float64),
        result["primitive_uvs"].numpy().astype(np.float64),
    )


def _is_flat(mesh: Mesh) -> np.ndarray:
    """(T,) bool: the three corner normals of the triangle are equal."""
    nv = mesh.normals
    return np.all(nv[:, 0] == nv[:, 1], axis=1) & np.all(nv[:, 0] == nv[:, 2], axis=1)


def _misses(n: int) -> Hits:
    return Hits(
        n_rays=n,
        ray=np.zeros(0, dtype=np.int64),
        t_m=np.zeros(0),
        triangle=np.zeros(0, dtype=np.int64),
        normal=np.zeros((0, 3)),
        surface=np.zeros(0, dtype=np.int32),
        material=np.zeros(0, dtype=np.int32),
    )


def ray_box_distance(
    origin: np.ndarray, directions: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays from one origin against one axis-aligned box.

    Args:
        origin: (3,) float64 ray origin (outside the box).
        directions: (N, 3) float64 unit directions.
        lo, hi: (3,) float64 box corners.

    Returns:
        t_m: (N,) float64 entry distance, inf where the ray misses; normal: (N, 3) float64 outward
        normal of the entry face.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / directions
        t0 = (lo - origin) * inv
        t1 = (hi - origin) * inv
    t_near = np.where(np.isnan(t0), -np.inf, np.minimum(t0, t1))
    t_far = np.where(np.isnan(t1), np.inf, np.maximum(t0, t1))
    entry_axis = np.argmax(t_near, axis=1)
    t_in = t_near.max(axis=1)
    t_out = t_far.min(axis=1)
    hit = (t_in <= t_out) & (t_out > 0) & (t_in > 0)
    normal = np.zeros_like(directions)
    rows = np.arange(directions.shape[0])
    normal[rows, entry_axis] = -np.sign(directions[rows, entry_axis])
    return np.where(hit, t_in, np.inf), normal
