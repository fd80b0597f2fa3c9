"""Closest-hit ray casting without open3d: a bounding-volume hierarchy traversed by numba.

`mf360.synthetic.raycast.cast_rays` uses Embree (open3d) when open3d imports and this module
otherwise (a machine without open3d, such as the GPU machine `tools/gpu_check.py` is prepared
for). It answers the same question as Embree: for each ray, the closest triangle it hits, the hit
distance and the barycentric (u, v) of the hit, so the caller's float64 plane recomputation and
normal interpolation are shared. The triangle test is Möller-Trumbore in float64, two-sided (as
Embree's default); a ray through an edge shared by two triangles may pick the other one than
Embree does, which the caller's recomputation makes immaterial for the distance.

The hierarchy splits by a binned surface-area heuristic down to `LEAF_SIZE` triangles; it is rebuilt for every cast (the scene moves between frames; 72k triangles
build in tens of milliseconds). Compiled once per machine (`cache=True`); `parallel=True` spreads
the rays over `threads` numba threads (1 inside synth's worker processes). Deterministic: every
ray's answer depends on the ray and the mesh only.
"""

from __future__ import annotations

import numba
import numpy as np

LEAF_SIZE = 4
_BINS = 16  # SAH bins per split
_STACK = 256  # traversal stack (SAH trees are deeper than balanced ones)
_EPS = 1e-12  # |det| below this: the ray is parallel to the triangle's plane


@numba.njit(cache=True, nogil=True, inline="always")
def _half_area(lo, hi):  # pragma: no cover - jit
    dx, dy, dz = hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]
    return dx * dy + dy * dz + dz * dx


@numba.njit(cache=True, nogil=True)
def _build(lo_tri: np.ndarray, hi_tri: np.ndarray, centre: np.ndarray):  # pragma: no cover - jit
    """The hierarchy over T triangles given their boxes (T, 3) and centroids (T, 3).

    Binned surface-area heuristic (`_BINS` bins along the longest axis of the centroid bounds):
    the street's few long triangles (the ground, 1 km) end up on their own side of a split
    instead of inflating every box below the root.

    Returns:
        node_lo, node_hi: (M, 3) float64 node boxes; node_first: (M,) int64 first child (inner
        node, its sibling is first + 1) or first slot in `order` (leaf); node_count: (M,) int64,
        0 for an inner node, else the leaf's triangle count; order: (T,) int64 triangle indices.
    """
    t = centre.shape[0]
    capacity = max(2 * t, 1)
    node_lo = np.empty((capacity, 3))
    node_hi = np.empty((capacity, 3))
    node_first = np.zeros(capacity, dtype=np.int64)
    node_count = np.zeros(capacity, dtype=np.int64)
    order = np.arange(t).astype(np.int64)
    bin_lo = np.empty((_BINS, 3))
    bin_hi = np.empty((_BINS, 3))
    bin_n = np.zeros(_BINS, dtype=np.int64)
    right_area = np.empty(_BINS)
    # Pending nodes: (node, start, stop) in `order`.
    todo = np.empty((capacity, 4), dtype=np.int64)  # node, start, stop, depth
    todo[0, 0], todo[0, 1], todo[0, 2], todo[0, 3] = 0, 0, t, 0
    n_todo, n_nodes = 1, 1
    while n_todo > 0:
        n_todo -= 1
        node, start, stop, depth = (
            todo[n_todo, 0],
            todo[n_todo, 1],
            todo[n_todo, 2],
            todo[n_todo, 3],
        )
        for k in range(3):
            node_lo[node, k] = np.inf
            node_hi[node, k] = -np.inf
        c_lo = np.full(3, np.inf)
        c_hi = np.full(3, -np.inf)
        for i in range(start, stop):
            tri = order[i]
            for k in range(3):
                node_lo[node, k] = min(node_lo[node, k], lo_tri[tri, k])
                node_hi[node, k] = max(node_hi[node, k], hi_tri[tri, k])
                c_lo[k] = min(c_lo[k], centre[tri, k])
                c_hi[k] = max(c_hi[k], centre[tri, k])
        count = stop - start
        axis = 0
        for k in range(1, 3):
            if c_hi[k] - c_lo[k] > c_hi[axis] - c_lo[axis]:
                axis = k
        extent = c_hi[axis] - c_lo[axis]
        # The depth bound keeps the traversal stack (one slot per level) from overflowing.
        if count <= LEAF_SIZE or extent <= 0.0 or depth >= _STACK - 2:
            node_first[node], node_count[node] = start, count
            continue
        scale = _BINS / extent
        bin_lo[:] = np.inf
        bin_hi[:] = -np.inf
        bin_n[:] = 0
        for i in range(start, stop):
            tri = order[i]
            b = min(int((centre[tri, axis] - c_lo[axis]) * scale), _BINS - 1)
            bin_n[b] += 1
            for k in range(3):
                bin_lo[b, k] = min(bin_lo[b, k], lo_tri[tri, k])
                bin_hi[b, k] = max(bin_hi[b, k], hi_tri[tri, k])
        # Sweep from the right: the area of the union of bins b.._BINS-1, then from the left.
        acc_lo = np.full(3, np.inf)
        acc_hi = np.full(3, -np.inf)
        for b in range(_BINS - 1, 0, -1):
            for k in range(3):
                acc_lo[k] = min(acc_lo[k], bin_lo[b, k])
                acc_hi[k] = max(acc_hi[k], bin_hi[b, k])
            right_area[b] = _half_area(acc_lo, acc_hi) if acc_lo[0] <= acc_hi[0] else 0.0
        acc_lo[:] = np.inf
        acc_hi[:] = -np.inf
        best_cost, best_split, n_left = np.inf, 1, 0
        for b in range(1, _BINS):  # split between bins b - 1 and b
            n_left += bin_n[b - 1]
            for k in range(3):
                acc_lo[k] = min(acc_lo[k], bin_lo[b - 1, k])
                acc_hi[k] = max(acc_hi[k], bin_hi[b - 1, k])
            if n_left == 0 or n_left == count:
                continue
            left_area = _half_area(acc_lo, acc_hi)
            cost = left_area * n_left + right_area[b] * (count - n_left)
            if cost < best_cost:
                best_cost, best_split = cost, b
        if best_cost == np.inf:
            node_first[node], node_count[node] = start, count
            continue
        # Stable partition: left bins first, each side in its previous order.
        segment = order[start:stop].copy()
        mid = start
        for i in range(count):
            tri = segment[i]
            if min(int((centre[tri, axis] - c_lo[axis]) * scale), _BINS - 1) < best_split:
                order[mid] = tri
                mid += 1
        j = mid
        for i in range(count):
            tri = segment[i]
            if min(int((centre[tri, axis] - c_lo[axis]) * scale), _BINS - 1) >= best_split:
                order[j] = tri
                j += 1
        first = n_nodes
        n_nodes += 2
        node_first[node], node_count[node] = first, 0
        todo[n_todo, 0], todo[n_todo, 1], todo[n_todo, 2], todo[n_todo, 3] = (
            first,
            start,
            mid,
            depth + 1,
        )
        todo[n_todo + 1, 0], todo[n_todo + 1, 1] = first + 1, mid
        todo[n_todo + 1, 2], todo[n_todo + 1, 3] = stop, depth + 1
        n_todo += 2
    return node_lo[:n_nodes], node_hi[:n_nodes], node_first[:n_nodes], node_count[:n_nodes], order


@numba.njit(cache=True, nogil=True, inline="always")
def _box_entry(lo, hi, node, o, inv):  # pragma: no cover - jit
    """Entry distance of the ray (o, 1 / d = inv) into box `node`, inf if it misses."""
    t_in, t_out = 0.0, np.inf
    for k in range(3):
        t0 = (lo[node, k] - o[k]) * inv[k]
        t1 = (hi[node, k] - o[k]) * inv[k]
        if t0 > t1:
            t0, t1 = t1, t0
        # NaN (0 * inf: the ray lies in a slab face) leaves the interval as it was.
        if t0 > t_in:
            t_in = t0
        if t1 < t_out:
            t_out = t1
    return t_in if t_in <= t_out else np.inf


@numba.njit(cache=True, nogil=True, parallel=True)
def _trace(
    v0, e1, e2, node_lo, node_hi, node_first, node_count, order, origins, dirs
):  # pragma: no cover - jit
    """Closest hit of every ray: (N,) int64 triangle (-1 miss), float64 t, u, v."""
    n = dirs.shape[0]
    prim = np.full(n, -1, dtype=np.int64)
    t_hit = np.full(n, np.inf)
    u_hit = np.zeros(n)
    v_hit = np.zeros(n)
    for r in numba.prange(n):
        o = origins[r]
        d = dirs[r]
        inv = np.empty(3)
        for k in range(3):
            inv[k] = 1.0 / d[k] if d[k] != 0.0 else np.inf
        best, best_tri, best_u, best_v = np.inf, -1, 0.0, 0.0
        stack = np.empty(_STACK, dtype=np.int64)
        stack[0] = 0
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            if _box_entry(node_lo, node_hi, node, o, inv) >= best:
                continue
            count = node_count[node]
            if count == 0:
                a, b = node_first[node], node_first[node] + 1
                # The nearer child is popped first, so farther boxes are culled by `best`.
                ta = _box_entry(node_lo, node_hi, a, o, inv)
                tb = _box_entry(node_lo, node_hi, b, o, inv)
                if ta < tb:
                    a, b = b, a
                stack[top] = a
                stack[top + 1] = b
                top += 2
                continue
            for i in range(node_first[node], node_first[node] + count):
                tri = order[i]
                # Möller-Trumbore, two-sided.
                px = d[1] * e2[tri, 2] - d[2] * e2[tri, 1]
                py = d[2] * e2[tri, 0] - d[0] * e2[tri, 2]
                pz = d[0] * e2[tri, 1] - d[1] * e2[tri, 0]
                det = e1[tri, 0] * px + e1[tri, 1] * py + e1[tri, 2] * pz
                if abs(det) < _EPS:
                    continue
                inv_det = 1.0 / det
                sx, sy, sz = o[0] - v0[tri, 0], o[1] - v0[tri, 1], o[2] - v0[tri, 2]
                u = (sx * px + sy * py + sz * pz) * inv_det
                if u < 0.0 or u > 1.0:
                    continue
                qx = sy * e1[tri, 2] - sz * e1[tri, 1]
                qy = sz * e1[tri, 0] - sx * e1[tri, 2]
                qz = sx * e1[tri, 1] - sy * e1[tri, 0]
                v = (d[0] * qx + d[1] * qy + d[2] * qz) * inv_det
                if v < 0.0 or u + v > 1.0:
                    continue
                t = (e2[tri, 0] * qx + e2[tri, 1] * qy + e2[tri, 2] * qz) * inv_det
                # Ties (a shared edge): the lower triangle index, so the answer is the mesh's.
                if t > 0.0 and (t < best or (t == best and tri < best_tri)):
                    best, best_tri, best_u, best_v = t, tri, u, v
        prim[r] = best_tri
        t_hit[r] = best
        u_hit[r] = best_u
        v_hit[r] = best_v
    return prim, t_hit, u_hit, v_hit


def closest_hits(
    vertices: np.ndarray, origins: np.ndarray, directions: np.ndarray, threads: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest triangle hit by each ray.

    Args:
        vertices: (T, 3, 3) float64 triangle corners, in the rays' frame (metres).
        origins: (N, 3) float64 ray origins; directions: (N, 3) float64 unit directions.
        threads: numba threads for the rays.

    Returns:
        prim: (N,) int64 hit triangle, -1 where the ray misses; t_m: (N,) float64 distance along
        the ray (inf where it misses); uv: (N, 2) float64 barycentric coordinates of the hit
        (point = (1 - u - v) p0 + u p1 + v p2), as Embree's `primitive_uvs`.
    """
    verts = np.ascontiguousarray(vertices, dtype=np.float64)
    origins = np.ascontiguousarray(origins, dtype=np.float64)
    directions = np.ascontiguousarray(directions, dtype=np.float64)
    n = directions.shape[0]
    if verts.shape[0] == 0 or n == 0:
        return np.full(n, -1, dtype=np.int64), np.full(n, np.inf), np.zeros((n, 2))
    tree = _build(verts.min(axis=1), verts.max(axis=1), verts.mean(axis=1))
    e1 = np.ascontiguousarray(verts[:, 1] - verts[:, 0])
    e2 = np.ascontiguousarray(verts[:, 2] - verts[:, 0])
    v0 = np.ascontiguousarray(verts[:, 0])
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        prim, t_m, u, v = _trace(v0, e1, e2, *tree, origins, directions)
    finally:
        numba.set_num_threads(before)
    return prim, t_m, np.stack([u, v], axis=1)
