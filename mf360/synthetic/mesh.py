"""Triangle soups of the scene's primitives: boxes, cylinders, spheres.

Every triangle carries per-corner normals (smooth on curved primitives), a surface id (the object it
belongs to: what the cross-sensor test compares) and a material index (what colours it).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

# The 12 triangles of a unit box, as corner indices into the 8 corners (bit 0: x, bit 1: y, bit 2: z),
# wound counter-clockwise seen from outside, grouped per face with that face's outward normal.
_BOX_FACES: tuple[
    tuple[tuple[int, int, int], tuple[int, int, int], tuple[float, float, float]], ...
] = (
    ((0, 4, 6), (0, 6, 2), (-1.0, 0.0, 0.0)),
    ((1, 3, 7), (1, 7, 5), (1.0, 0.0, 0.0)),
    ((0, 1, 5), (0, 5, 4), (0.0, -1.0, 0.0)),
    ((2, 6, 7), (2, 7, 3), (0.0, 1.0, 0.0)),
    ((0, 2, 3), (0, 3, 1), (0.0, 0.0, -1.0)),
    ((4, 5, 7), (4, 7, 6), (0.0, 0.0, 1.0)),
)
# Face order of `_BOX_FACES`, for per-face materials.
BOX_FACE_NAMES = ("-x", "+x", "-y", "+y", "-z", "+z")


@dataclass(frozen=True)
class Mesh:
    """A triangle soup.

    Attributes:
        vertices: (T, 3, 3) float64 corners, metres, in the frame of whoever holds the mesh.
        normals: (T, 3, 3) float64 unit normal at each corner (outward).
        surface: (T,) int32 surface (object) id.
        material: (T,) int32 index into the scene's material table.
    """

    vertices: np.ndarray
    normals: np.ndarray
    surface: np.ndarray
    material: np.ndarray

    def __len__(self) -> int:
        return int(self.vertices.shape[0])

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Mesh:
        """`rotation @ p + translation` applied to every corner (normals rotated)."""
        rot = np.asarray(rotation, dtype=np.float64)
        return Mesh(
            vertices=rotate(rot, self.vertices) + np.asarray(translation, dtype=np.float64),
            normals=rotate(rot, self.normals),
            surface=self.surface,
            material=self.material,
        )

    def relabelled(self, surface: int, material: int | np.ndarray) -> Mesh:
        """The same geometry with one surface id and one (or per-triangle) material."""
        n = len(self)
        return Mesh(
            self.vertices,
            self.normals,
            np.full(n, surface, dtype=np.int32),
            np.broadcast_to(np.asarray(material, dtype=np.int32), (n,)).copy(),
        )

    @staticmethod
    def empty() -> Mesh:
        return Mesh(
            np.zeros((0, 3, 3)), np.zeros((0, 3, 3)), np.zeros(0, np.int32), np.zeros(0, np.int32)
        )

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        """All triangles of `meshes`, in order."""
        meshes = [m for m in meshes if len(m)]
        if not meshes:
            return Mesh.empty()
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.normals for m in meshes]),
            np.concatenate([m.surface for m in meshes]),
            np.concatenate([m.material for m in meshes]),
        )


def box(
    lo: tuple[float, float, float] | np.ndarray,
    hi: tuple[float, float, float] | np.ndarray,
    surface: int,
    material: int | tuple[int, int, int, int, int, int],
) -> Mesh:
    """An axis-aligned box from corner `lo` to corner `hi`.

    Args:
        material: one index, or one per face in `BOX_FACE_NAMES` order (-x, +x, -y, +y, -z, +z).
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    bits = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)
    corners = lo + bits * (hi - lo)  # [8, 3]
    index = np.array([tri for face in _BOX_FACES for tri in face[:2]])  # [12, 3]
    face_normals = np.repeat(np.array([face[2] for face in _BOX_FACES]), 2, axis=0)  # [12, 3]
    per_face = np.broadcast_to(np.asarray(material, dtype=np.int32), (6,))
    return Mesh(
        vertices=corners[index],
        normals=np.repeat(face_normals[:, None, :], 3, axis=1),
        surface=np.full(12, surface, dtype=np.int32),
        material=np.repeat(per_face, 2).astype(np.int32),
    )


def cylinder(
    radius: float,
    z0: float,
    z1: float,
    surface: int,
    material: int,
    segments: int = 12,
    cap_material: int | None = None,
) -> Mesh:
    """A vertical cylinder of `radius` around the z axis from height `z0` to `z1`, with both caps."""
    angles = np.arange(segments + 1) * (2.0 * np.pi / segments)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)  # [S+1, 3]
    a, b = ring[:-1], ring[1:]
    lo_a, lo_b = a * radius + [0, 0, z0], b * radius + [0, 0, z0]
    hi_a, hi_b = a * radius + [0, 0, z1], b * radius + [0, 0, z1]
    side_v = np.concatenate(
        [np.stack([lo_a, lo_b, hi_b], axis=1), np.stack([lo_a, hi_b, hi_a], axis=1)]
    )
    side_n = np.concatenate([np.stack([a, b, b], axis=1), np.stack([a, b, a], axis=1)])
    centre_lo = np.broadcast_to([0.0, 0.0, z0], a.shape)
    centre_hi = np.broadcast_to([0.0, 0.0, z1], a.shape)
    cap_v = np.concatenate(
        [np.stack([centre_lo, lo_b, lo_a], axis=1), np.stack([centre_hi, hi_a, hi_b], axis=1)]
    )
    cap_n = np.concatenate(
        [
            np.broadcast_to([0.0, 0.0, -1.0], cap_v[:segments].shape),
            np.broadcast_to([0.0, 0.0, 1.0], cap_v[segments:].shape),
        ]
    )
    cap_mat = material if cap_material is None else cap_material
    return Mesh(
        vertices=np.concatenate([side_v, cap_v]),
        normals=np.concatenate([side_n, cap_n]),
        surface=np.full(4 * segments, surface, dtype=np.int32),
        material=np.concatenate(
            [np.full(2 * segments, material, np.int32), np.full(2 * segments, cap_mat, np.int32)]
        ),
    )


@functools.lru_cache(maxsize=8)
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (V, 3) float64 vertices on the sphere, (F, 3) int faces."""
    t = (1.0 + 5.0**0.5) / 2.0
    verts = [
        (-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0),
        (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
        (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1),
    ]  # fmt: skip
    faces = [
        (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
        (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
        (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
        (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
    ]  # fmt: skip
    v = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in verts]
    midpoints: dict[tuple[int, int], int] = {}

    def mid(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in midpoints:
            m = v[i] + v[j]
            v.append(m / np.linalg.norm(m))
            midpoints[key] = len(v) - 1
        return midpoints[key]

    for _ in range(subdivisions):
        midpoints.clear()
        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    return np.array(v), np.array(faces)


def sphere(radius: float, surface: int, material: int, subdivisions: int = 2) -> Mesh:
    """A sphere of `radius` around the origin (icosphere, 20 * 4**subdivisions triangles)."""
    unit, faces = _icosphere(subdivisions)
    corners = unit[faces]  # [F, 3, 3]
    return Mesh(
        vertices=corners * radius,
        normals=corners.copy(),
        surface=np.full(len(faces), surface, dtype=np.int32),
        material=np.full(len(faces), material, dtype=np.int32),
    )


def rotation_z(yaw_rad: float) -> np.ndarray:
    """(3,3) rotation about +z by `yaw_rad` (counter-clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(angle_rad: float) -> np.ndarray:
    """(3,3) rotation about +x by `angle_rad`."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (..., 3) arrays, summed in a fixed order (no BLAS)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def rotate(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """`vectors @ rotation.T` for (..., 3) float64 vectors, summed in a fixed order.

    Faster than BLAS for this shape, and the same bits on every machine.
    """
    r = np.asarray(rotation, dtype=np.float64)
    v = np.asarray(vectors, dtype=np.float64)
    out = np.empty(v.shape, dtype=np.float64)
    for i in range(3):
        out[..., i] = v[..., 0] * r[i, 0] + v[..., 1] * r[i, 1] + v[..., 2] * r[i, 2]
    return out
