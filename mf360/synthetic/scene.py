"""The procedural street: layout, static objects, moving objects, the ego trajectory.

Street frame: x along the street (the ego drives towards +x), y to the left, z up, road surface
z = 0. Everything is random per (seed, sequence) and fixed for the whole sequence; moving objects
(cars in both directions, pedestrians) follow straight constant-velocity paths, so the scene at any
time t is a pure function of t.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mf360.synthetic import rig
from mf360.synthetic.mesh import Mesh, box, cylinder, rotation_x, rotation_z, sphere
from mf360.synthetic.texture import (
    FACADE,
    FOLIAGE,
    GROUND,
    PLAIN,
    SIDEWALK,
    MaterialBuilder,
    MaterialTable,
    RoadMarkings,
)

# Reserved surface ids.
SKY = 0  # no hit
EGO = 1  # the ego car's own body
FIRST_OBJECT = 2

# Scene extent behind the first and ahead of the last ego position (the LiDAR sees 80 m).
MARGIN_M = 110.0
# Triangles farther than this (along x) from the ego are left out of a frame's ray-casting scene.
CULL_RADIUS_M = 130.0

_CAR_COLOURS: tuple[tuple[tuple[float, float, float], float, float], ...] = (
    # (rgb, albedo, weight): white, silver, grey, black, dark blue, red, blue, beige, green
    ((1.0, 1.0, 1.0), 0.80, 3.0),
    ((0.85, 0.87, 0.9), 0.55, 3.0),
    ((0.7, 0.7, 0.72), 0.32, 2.5),
    ((0.5, 0.5, 0.52), 0.06, 3.0),
    ((0.3, 0.35, 0.6), 0.10, 1.2),
    ((0.9, 0.2, 0.15), 0.25, 1.0),
    ((0.3, 0.5, 0.9), 0.30, 0.8),
    ((0.9, 0.85, 0.7), 0.55, 0.6),
    ((0.35, 0.6, 0.4), 0.20, 0.4),
)
_FACADE_COLOURS: tuple[tuple[float, float, float], ...] = (
    (1.0, 0.97, 0.9),  # off-white
    (0.95, 0.85, 0.65),  # sand
    (0.85, 0.55, 0.45),  # brick
    (0.8, 0.8, 0.8),  # grey
    (0.95, 0.9, 0.7),  # yellowish
    (0.75, 0.8, 0.85),  # blue-grey
    (0.9, 0.75, 0.7),  # pink
)


@dataclass(frozen=True)
class EgoMotion:
    """The ego car's path: x(t) = x0 + v t + a t^2 / 2 along the lane at y(t) with a slow weave."""

    x0_m: float
    speed_mps: float
    accel_mps2: float
    lane_y_m: float
    weave_m: float
    weave_period_s: float
    weave_phase: float

    def position(self, t_s: float) -> tuple[float, float]:
        """(x, y) of the GPS/IMU reference point in the street frame at time `t_s`."""
        x = self.x0_m + self.speed_mps * t_s + 0.5 * self.accel_mps2 * t_s * t_s
        w = 2.0 * math.pi / self.weave_period_s
        y = self.lane_y_m + self.weave_m * math.sin(w * t_s + self.weave_phase)
        return x, y

    def yaw(self, t_s: float) -> float:
        """Heading (rad, about +z) along the path's tangent."""
        w = 2.0 * math.pi / self.weave_period_s
        dx = self.speed_mps + self.accel_mps2 * t_s
        dy = self.weave_m * w * math.cos(w * t_s + self.weave_phase)
        return math.atan2(dy, dx)

    def street_from_imu(self, t_s: float) -> np.ndarray:
        """(4,4) float64 GPS/IMU pose frame (x forward, y right, z down) -> street frame."""
        x, y = self.position(t_s)
        rot = rotation_z(self.yaw(t_s)) @ rotation_x(math.pi)
        velo_in_imu = rig.velo_to_pose()[:3, 3]
        out = np.eye(4)
        out[:3, :3] = rot
        # Height chosen so that the Velodyne sits VELO_HEIGHT_M above the road.
        out[:3, 3] = (x, y, rig.VELO_HEIGHT_M - float((rot @ velo_in_imu)[2]))
        return out

    def street_from_velo(self, t_s: float) -> np.ndarray:
        """(4,4) float64 Velodyne -> street frame."""
        return self.street_from_imu(t_s) @ rig.velo_to_pose()

    def street_from_cam(self, k: int, t_s: float) -> np.ndarray:
        """(4,4) float64 camera k -> street frame."""
        return self.street_from_imu(t_s) @ rig.cam_to_pose(k)


@dataclass(frozen=True)
class Scene:
    """One sequence's world.

    Attributes:
        markings: road layout the ground texture needs.
        materials: the material table.
        static: parked cars, buildings, poles, trees, ground, sidewalks (street frame).
        static_x_range: (T, 2) float64 min / max x of each static triangle's object.
        movers: moving objects at t = 0 (street frame).
        mover_velocity: (T, 3) float64 velocity of each mover triangle, m/s.
        surface_kinds: name of the object kind of every surface id (index = id).
        sun_direction: (3,) unit vector towards the sun, street frame.
        ego: the ego trajectory.
        world_from_street: (4,4) float64 street frame -> world frame of poses.txt.
    """

    markings: RoadMarkings
    materials: MaterialTable
    static: Mesh
    static_x_range: np.ndarray
    movers: Mesh
    mover_velocity: np.ndarray
    surface_kinds: tuple[str, ...]
    sun_direction: np.ndarray
    ego: EgoMotion
    world_from_street: np.ndarray

    def mesh_at(self, t_s: float, centre_x_m: float, radius_m: float = CULL_RADIUS_M) -> Mesh:
        """Every triangle at time `t_s` whose object lies within `radius_m` (along x) of `centre_x_m`."""
        keep = (self.static_x_range[:, 1] > centre_x_m - radius_m) & (
            self.static_x_range[:, 0] < centre_x_m + radius_m
        )
        static = Mesh(
            self.static.vertices[keep],
            self.static.normals[keep],
            self.static.surface[keep],
            self.static.material[keep],
        )
        moved = self.movers.vertices + (self.mover_velocity * t_s)[:, None, :]
        near = np.abs(moved[:, 0, 0] - centre_x_m) < radius_m
        movers = Mesh(
            moved[near],
            self.movers.normals[near],
            self.movers.surface[near],
            self.movers.material[near],
        )
        return Mesh.concat([static, movers])


class _Builder:
    """Accumulates objects, each a mesh with a fresh surface id and an x-extent."""

    def __init__(self) -> None:
        self.materials = MaterialBuilder()
        self.kinds: list[str] = ["sky", "ego"]
        self.static: list[Mesh] = []
        self.movers: list[Mesh] = []
        self.velocities: list[np.ndarray] = []

    def new_surface(self, kind: str) -> int:
        self.kinds.append(kind)
        return len(self.kinds) - 1

    def add_static(self, mesh: Mesh) -> None:
        self.static.append(mesh)

    def add_mover(self, mesh: Mesh, velocity: tuple[float, float, float]) -> None:
        self.movers.append(mesh)
        self.velocities.append(np.broadcast_to(np.asarray(velocity, float), (len(mesh), 3)))


def _car(b: _Builder, rng: np.random.Generator, glass: int, tyre: int, plate: int) -> Mesh:
    """A car in its own frame (x forward, centre of the footprint at the origin, wheels on z = 0)."""
    length = rng.uniform(3.7, 4.9)
    width = rng.uniform(1.65, 1.9)
    body_top = rng.uniform(0.85, 1.05)
    roof = body_top + rng.uniform(0.42, 0.6)
    weights = np.array([c[2] for c in _CAR_COLOURS])
    rgb, albedo, _ = _CAR_COLOURS[rng.choice(len(_CAR_COLOURS), p=weights / weights.sum())]
    paint = b.materials.add(PLAIN, albedo * rng.uniform(0.9, 1.1), rgb)
    sid = b.new_surface("car")
    hl, hw = 0.5 * length, 0.5 * width
    cabin_back = -hl + rng.uniform(0.5, 1.0)
    cabin_front = hl - rng.uniform(1.1, 1.6)
    parts = [
        box((-hl, -hw, 0.3), (hl, hw, body_top), sid, paint),
        # Cabin: glass all round, painted roof.
        box(
            (cabin_back, -hw + 0.08, body_top),
            (cabin_front, hw - 0.08, roof),
            sid,
            (glass, glass, glass, glass, paint, paint),
        ),
        # Number plates, retro-reflective.
        box((hl, -0.26, 0.4), (hl + 0.02, 0.26, 0.52), sid, plate),
        box((-hl - 0.02, -0.26, 0.45), (-hl, 0.26, 0.57), sid, plate),
    ]
    wheel = cylinder(0.32, -0.11, 0.11, sid, tyre, segments=10).transformed(
        rotation_x(math.pi / 2), np.zeros(3)
    )
    for wx in (hl - 0.8, -hl + 0.8):
        for wy in (hw - 0.1, -hw + 0.1):
            parts.append(wheel.transformed(np.eye(3), (wx, wy, 0.32)))
    return Mesh.concat(parts)


def _pedestrian(b: _Builder, rng: np.random.Generator) -> Mesh:
    """A pedestrian in its own frame (feet at the origin)."""
    height = rng.uniform(1.55, 1.9)
    sid = b.new_surface("pedestrian")
    shade = rng.uniform(0.2, 1.0)
    coat = b.materials.add(
        PLAIN, rng.uniform(0.05, 0.6), (shade, rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0))
    )
    trousers = b.materials.add(PLAIN, rng.uniform(0.05, 0.3), (0.4, 0.4, 0.5))
    skin = b.materials.add(PLAIN, 0.4, (0.95, 0.75, 0.6))
    r = rng.uniform(0.17, 0.23)
    return Mesh.concat([
        cylinder(0.8 * r, 0.0, 0.45 * height, sid, trousers, segments=8),
        cylinder(r, 0.45 * height, 0.86 * height, sid, coat, segments=8),
        sphere(0.11, sid, skin, subdivisions=1).transformed(np.eye(3), (0, 0, 0.86 * height + 0.11)),
    ])  # fmt: skip


def _tree(b: _Builder, rng: np.random.Generator, bark: int) -> Mesh:
    """A tree in its own frame: trunk and a crown of one to three spheres."""
    sid = b.new_surface("tree")
    leaves = b.materials.add(
        FOLIAGE, rng.uniform(0.18, 0.32), (0.35 + rng.uniform(0, 0.15), 0.6, 0.25)
    )
    trunk_h = rng.uniform(2.0, 3.5)
    crown_r = rng.uniform(1.6, 3.2)
    parts = [cylinder(rng.uniform(0.12, 0.25), 0.0, trunk_h + crown_r, sid, bark, segments=12)]
    for i in range(int(rng.integers(1, 4))):
        r = crown_r * (1.0 if i == 0 else rng.uniform(0.55, 0.8))
        off = (
            (0.0, 0.0, 0.0)
            if i == 0
            else (*rng.uniform(-0.6, 0.6, 2) * crown_r, rng.uniform(-0.3, 0.4) * crown_r)
        )
        parts.append(
            sphere(r, sid, leaves, subdivisions=2).transformed(
                np.eye(3), np.add((0, 0, trunk_h + 0.8 * crown_r), off)
            )
        )
    return Mesh.concat(parts)


def _street_lamp(b: _Builder, rng: np.random.Generator, metal: int, towards_road: float) -> Mesh:
    """A lamp post (pole, arm over the road, lamp head) at the origin; `towards_road` is +1 or -1 in y."""
    sid = b.new_surface("pole")
    h = rng.uniform(6.0, 9.0)
    arm = rng.uniform(1.0, 2.0)
    y1 = towards_road * arm
    return Mesh.concat([
        cylinder(0.09, 0.0, h, sid, metal, segments=10),
        box((-0.05, min(0.0, y1), h - 0.12), (0.05, max(0.0, y1), h - 0.02), sid, metal),
        box((-0.2, y1 - 0.3 * towards_road - 0.12, h - 0.3), (0.2, y1 + 0.12 - 0.3 * towards_road, h - 0.05), sid, metal),
    ])  # fmt: skip


def _sign(b: _Builder, rng: np.random.Generator, metal: int) -> Mesh:
    """A traffic sign on a post, its retro-reflective panel facing along x."""
    sid = b.new_surface("sign")
    panel = b.materials.add(
        PLAIN,
        rng.uniform(0.75, 0.9),
        [(1.0, 1.0, 1.0), (1.0, 0.9, 0.3), (0.9, 0.95, 1.0)][int(rng.integers(3))],
    )
    h = rng.uniform(2.2, 2.8)
    size = rng.uniform(0.5, 0.8)
    return Mesh.concat([
        cylinder(0.04, 0.0, h, sid, metal, segments=8),
        box((-0.03, -0.5 * size, h - 0.1), (0.03, 0.5 * size, h - 0.1 + size), sid, panel),
    ])  # fmt: skip


def _bollard(b: _Builder, rng: np.random.Generator, body: int, band: int) -> Mesh:
    """A kerb bollard (0.8-1.1 m, dark body, retro-reflective band near the top) at the origin."""
    sid = b.new_surface("bollard")
    h = rng.uniform(0.8, 1.1)
    r = rng.uniform(0.06, 0.1)
    return Mesh.concat([
        cylinder(r, 0.0, h - 0.22, sid, body, segments=8),
        cylinder(r, h - 0.22, h - 0.1, sid, band, segments=8),
        cylinder(r, h - 0.1, h, sid, body, segments=8),
    ])  # fmt: skip


def _post(b: _Builder, rng: np.random.Generator) -> Mesh:
    """A bare post (bus stop, traffic light, bike rack): 2.5-4.5 m, 4-8 cm radius, painted."""
    sid = b.new_surface("pole")
    rgb, albedo = [((0.6, 0.6, 0.62), 0.35), ((0.3, 0.3, 0.3), 0.06), ((0.35, 0.55, 0.4), 0.15),
                   ((0.95, 0.95, 0.95), 0.7)][int(rng.integers(4))]  # fmt: skip
    paint = b.materials.add(PLAIN, albedo * rng.uniform(0.85, 1.15), rgb)
    return cylinder(rng.uniform(0.04, 0.08), 0.0, rng.uniform(2.5, 4.5), sid, paint, segments=8)


def _wall(
    b: _Builder, rng: np.random.Generator, x0: float, x1: float, y0: float, side: float
) -> Mesh:
    """A low garden wall or fence (0.5-1.3 m, 0.25 m thick) from x0 to x1 whose street face is at |y| = y0."""
    sid = b.new_surface("wall")
    rgb, albedo = [((0.85, 0.55, 0.45), 0.35), ((0.8, 0.8, 0.78), 0.55), ((0.3, 0.3, 0.32), 0.07),
                   ((0.95, 0.92, 0.85), 0.75)][int(rng.integers(4))]  # fmt: skip
    mat = b.materials.add(PLAIN, albedo * rng.uniform(0.85, 1.15), rgb)
    ya, yb = side * y0, side * (y0 + 0.25)
    return box((x0, min(ya, yb), 0.0), (x1, max(ya, yb), rng.uniform(0.5, 1.3)), sid, mat)


def _cyclist(b: _Builder, rng: np.random.Generator, tyre: int) -> Mesh:
    """A cyclist riding towards +x in its own frame (bicycle and rider, wheels on z = 0)."""
    sid = b.new_surface("cyclist")
    frame = b.materials.add(
        PLAIN, rng.uniform(0.1, 0.7), (rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), 0.5)
    )
    coat = b.materials.add(
        PLAIN, rng.uniform(0.05, 0.8), (rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), 0.6)
    )
    skin = b.materials.add(PLAIN, 0.4, (0.95, 0.75, 0.6))
    wheel = cylinder(0.34, -0.02, 0.02, sid, tyre, segments=12).transformed(
        rotation_x(math.pi / 2), np.zeros(3)
    )
    return Mesh.concat([
        wheel.transformed(np.eye(3), (0.55, 0.0, 0.34)),
        wheel.transformed(np.eye(3), (-0.55, 0.0, 0.34)),
        box((-0.5, -0.03, 0.4), (0.5, 0.03, 0.85), sid, frame),
        box((-0.3, -0.13, 0.45), (0.0, 0.13, 1.05), sid, coat),
        cylinder(0.19, 1.05, 1.55, sid, coat, segments=8).transformed(np.eye(3), (-0.05, 0.0, 0.0)),
        sphere(0.11, sid, skin, subdivisions=1).transformed(np.eye(3), (0.0, 0.0, 1.68)),
    ])  # fmt: skip


def _building(
    b: _Builder,
    rng: np.random.Generator,
    x0: float,
    x1: float,
    y_face: float,
    side: float,
    depth: float,
) -> Mesh:
    """A block from x0 to x1 whose street facade is at |y| = y_face on `side` (+1 left, -1 right)."""
    sid = b.new_surface("building")
    floors = int(rng.integers(2, 7))
    ground_h = rng.uniform(3.4, 4.6)
    floor_h = rng.uniform(2.9, 3.4)
    top = ground_h + floors * floor_h + rng.uniform(0.6, 1.4)
    win_w = rng.uniform(0.9, 1.6)
    spacing = win_w + rng.uniform(1.0, 2.2)
    colour = np.array(_FACADE_COLOURS[int(rng.integers(len(_FACADE_COLOURS)))]) * rng.uniform(
        0.93, 1.0, 3
    )
    params = (x0, y_face, floor_h, ground_h, win_w, rng.uniform(1.2, 1.7), spacing, top - 0.8,
              rng.uniform(0.05, 0.12), rng.uniform(0.1, 0.22), float(rng.random() < 0.45))  # fmt: skip
    mat = b.materials.add(FACADE, rng.uniform(0.3, 0.7), colour, params)
    y_near, y_far = side * y_face, side * (y_face + depth)
    return box((x0, min(y_near, y_far), 0.0), (x1, max(y_near, y_far), top), sid, mat)


def build_scene(seed: int, sequence: int, duration_s: float) -> Scene:
    """The street of one sequence.

    Args:
        seed: the world's seed.
        sequence: the KITTI-360 sequence number (scenes differ per sequence).
        duration_s: how long the ego drives (sets the street's length).
    """
    rng = np.random.default_rng([seed, sequence, 0])
    b = _Builder()
    mats = b.materials

    # Cross-section.
    lanes = int(rng.choice([1, 2]))
    lane_w = rng.uniform(3.0, 3.6)
    parking = rng.random() < 0.6
    parking_w = 2.2 if parking else 0.0
    car_gap_m = rng.uniform(2.0, 10.0)  # mean gap between parked cars: busy or quiet streets
    road_half = lanes * lane_w + parking_w + 0.15
    sidewalk_w = rng.uniform(2.5, 5.0)
    kerb_h = rng.uniform(0.1, 0.16)
    verge = rng.uniform(1.0, 4.0) if rng.random() < 0.5 else 0.0

    ego = EgoMotion(
        x0_m=0.0,
        speed_mps=rng.uniform(5.0, 11.0),
        accel_mps2=rng.uniform(-0.4, 0.4),
        lane_y_m=-(int(rng.integers(1, lanes + 1)) - 0.5) * lane_w + rng.uniform(-0.25, 0.25),
        weave_m=rng.uniform(0.0, 0.2),
        weave_period_s=rng.uniform(6.0, 14.0),
        weave_phase=rng.uniform(0, 2 * math.pi),
    )
    travel = max(ego.position(duration_s)[0], 1.0)
    x_lo, x_hi = -MARGIN_M, travel + MARGIN_M

    markings = RoadMarkings(
        road_half_width_m=road_half,
        lane_width_m=lane_w,
        lanes_per_direction=lanes,
        parking_width_m=parking_w,
        dash_phase_m=rng.uniform(0, 9),
        crosswalks_x_m=tuple(rng.uniform(x_lo, x_hi, int(rng.integers(0, 3)))),
        asphalt_albedo=rng.uniform(0.2, 0.28),
        marking_albedo=rng.uniform(0.7, 0.85),
        verge_albedo=rng.uniform(0.2, 0.3),
        seed=int(rng.integers(2**31)),
    )

    # Ground plane: one big quad (two triangles), textured by region.
    ground_sid = b.new_surface("ground")
    ground = box(
        (x_lo - 400, -400, -1.0),
        (x_hi + 400, 400, 0.0),
        ground_sid,
        mats.add(GROUND, 0.2, (1, 1, 1)),
    )
    b.add_static(
        Mesh(
            ground.vertices[10:12],
            ground.normals[10:12],
            ground.surface[10:12],
            ground.material[10:12],
        )
    )

    shared = {
        "glass": mats.add(PLAIN, 0.05, (0.5, 0.6, 0.7)),
        "tyre": mats.add(PLAIN, 0.04, (0.5, 0.5, 0.5)),
        "plate": mats.add(PLAIN, 0.9, (1.0, 1.0, 0.95)),
        "metal": mats.add(PLAIN, rng.uniform(0.3, 0.45), (0.7, 0.72, 0.75)),
        "bark": mats.add(PLAIN, rng.uniform(0.12, 0.2), (0.5, 0.38, 0.28)),
        # Bollards: black body (weak echoes, often intensity 0), retro-reflective white band.
        "bollard": mats.add(PLAIN, rng.uniform(0.04, 0.08), (0.5, 0.5, 0.5)),
        "band": mats.add(PLAIN, 0.9, (1.0, 1.0, 1.0)),
    }
    hedge_mat = mats.add(FOLIAGE, rng.uniform(0.18, 0.28), (0.35, 0.6, 0.25))

    for side in (1.0, -1.0):
        # Sidewalk slab with its kerb.
        swalk_sid = b.new_surface("sidewalk")
        tile_colour = [(0.8, 0.78, 0.75), (0.85, 0.6, 0.5), (0.7, 0.72, 0.75)][int(rng.integers(3))]
        swalk_mat = mats.add(SIDEWALK, rng.uniform(0.3, 0.45), tile_colour, (road_half, 0.16))
        y0, y1 = side * road_half, side * (road_half + sidewalk_w)
        b.add_static(
            box((x_lo, min(y0, y1), 0.0), (x_hi, max(y0, y1), kerb_h), swalk_sid, swalk_mat)
        )
        face = road_half + sidewalk_w + verge

        # Buildings in blocks with gaps; a taller back row shows through the gaps.
        x = x_lo + rng.uniform(-20, 0)
        while x < x_hi:
            length = rng.uniform(8.0, 32.0)
            if rng.random() < 0.25:
                x += rng.uniform(3.0, 12.0)  # gap (driveway, alley)
                continue
            setback = rng.uniform(0.5, 5.0) if rng.random() < 0.5 else 0.0
            b.add_static(_building(b, rng, x, x + length, face + setback, side, rng.uniform(8, 14)))
            if setback > 1.5 and rng.random() < 0.6:
                # A front garden behind a low wall or fence at the sidewalk's edge.
                b.add_static(_wall(b, rng, x, x + length, road_half + sidewalk_w, side))
            x += length
        x = x_lo
        while x < x_hi:
            length = rng.uniform(15.0, 40.0)
            b.add_static(_building(b, rng, x, x + length, face + rng.uniform(16, 30), side, 12.0))
            x += length + rng.uniform(0.0, 10.0)

        # Hedges on the verge.
        if verge > 1.0:
            x = x_lo
            while x < x_hi:
                length = rng.uniform(3.0, 15.0)
                if rng.random() < 0.5:
                    sid = b.new_surface("hedge")
                    yy = road_half + sidewalk_w + rng.uniform(0.2, 0.5)
                    h = rng.uniform(0.8, 1.8)
                    yb = (yy, yy + min(verge - 0.3, rng.uniform(0.6, 1.2)))
                    b.add_static(
                        box(
                            (x, min(side * yb[0], side * yb[1]), 0.0),
                            (x + length, max(side * yb[0], side * yb[1]), h),
                            sid,
                            hedge_mat,
                        )
                    )
                x += length + rng.uniform(1.0, 8.0)

        # Trees along the sidewalk (a tree-lined street or not), lamps, signs.
        tree_spacing = rng.uniform(6.0, 12.0) if rng.random() < 0.85 else 0.0
        if tree_spacing:
            x = x_lo + rng.uniform(0, tree_spacing)
            while x < x_hi:
                y = side * (road_half + min(1.0, 0.4 * sidewalk_w) + rng.uniform(-0.1, 0.2))
                b.add_static(
                    _tree(b, rng, shared["bark"]).transformed(
                        rotation_z(rng.uniform(0, 6.3)), (x, y, kerb_h)
                    )
                )
                x += tree_spacing * rng.uniform(0.7, 1.3)
        x = x_lo + rng.uniform(0, 30)
        while x < x_hi:
            y = side * (road_half + 0.45)
            b.add_static(
                _street_lamp(b, rng, shared["metal"], -side).transformed(np.eye(3), (x, y, kerb_h))
            )
            x += rng.uniform(18.0, 30.0)
        x = x_lo + rng.uniform(0, 40)
        while x < x_hi:
            y = side * (road_half + 0.35 + rng.uniform(0, 0.3))
            b.add_static(_sign(b, rng, shared["metal"]).transformed(np.eye(3), (x, y, kerb_h)))
            x += rng.uniform(15.0, 45.0)
        x = x_lo + rng.uniform(0, 20)
        while x < x_hi:
            y = side * (road_half + 0.3 + rng.uniform(0, 0.4))
            b.add_static(_post(b, rng).transformed(np.eye(3), (x, y, kerb_h)))
            x += rng.uniform(8.0, 30.0)
        # Rows of bollards along the kerb, here and there.
        x = x_lo + rng.uniform(0, 30)
        while x < x_hi:
            if rng.random() < 0.5:
                for _ in range(int(rng.integers(3, 9))):
                    y = side * (road_half + 0.3)
                    bollard = _bollard(b, rng, shared["bollard"], shared["band"])
                    b.add_static(bollard.transformed(np.eye(3), (x, y, kerb_h)))
                    x += rng.uniform(1.3, 2.2)
            x += rng.uniform(15.0, 50.0)

        # Parked cars along the kerb, facing the direction of their side's traffic.
        if parking:
            x = x_lo + rng.uniform(0, 5)
            y_park = side * (road_half - 0.15 - 0.5 * parking_w + rng.uniform(-0.1, 0.1))
            while x < x_hi:
                car = _car(b, rng, shared["glass"], shared["tyre"], shared["plate"])
                half = 0.5 * float(np.ptp(car.vertices[..., 0]))
                yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.03)
                b.add_static(car.transformed(rotation_z(yaw), (x + half, y_park, 0.0)))
                x += 2 * half + (
                    rng.exponential(car_gap_m) + 0.4
                    if rng.random() < 0.85
                    else rng.uniform(5.0, 25.0)
                )

        # Pedestrians walking along the sidewalk in either direction.
        x = x_lo + rng.uniform(0, 10)
        while x < x_hi:
            speed = rng.uniform(0.9, 1.6) * (1 if rng.random() < 0.5 else -1)
            y = side * (road_half + rng.uniform(0.6, max(0.7, sidewalk_w - 0.4)))
            ped = _pedestrian(b, rng).transformed(np.eye(3), (x, y, kerb_h))
            b.add_mover(ped, (speed, 0.0, 0.0))
            x += rng.uniform(6.0, 30.0)

    # Cyclists on a cycle path along the sidewalk (clear of the ego's lane), with their side's
    # traffic, slower than the cars.
    for side in (1.0, -1.0):
        x = x_lo + rng.uniform(0, 20)
        while x < x_hi:
            speed = rng.uniform(3.0, 6.5)
            y = side * (road_half + 0.6 * sidewalk_w)
            yaw = math.pi if side > 0 else 0.0
            bike = _cyclist(b, rng, shared["tyre"]).transformed(rotation_z(yaw), (x, y, kerb_h))
            b.add_mover(bike, (-side * speed, 0.0, 0.0))
            x += rng.uniform(20.0, 80.0)

    # Moving cars: oncoming lanes (towards -x) and the ego's direction, ahead of and behind it.
    horizon = max(duration_s, 1.0)
    for lane in range(lanes):
        y = (lane + 0.5) * lane_w
        speed = rng.uniform(8.0, 14.0)
        x = x_lo
        while x < x_hi + speed * horizon:
            car = _car(b, rng, shared["glass"], shared["tyre"], shared["plate"])
            b.add_mover(
                car.transformed(rotation_z(math.pi), (x, y + rng.uniform(-0.2, 0.2), 0.0)),
                (-speed, 0.0, 0.0),
            )
            x += rng.uniform(12.0, 60.0)
    for lane in range(lanes):
        y = -(lane + 0.5) * lane_w
        if abs(y - ego.lane_y_m) < 0.5 * lane_w:
            # The ego's own lane: one car ahead, one behind, never reaching the ego.
            v_max = ego.speed_mps + max(0.0, ego.accel_mps2) * horizon
            v_min = ego.speed_mps + min(0.0, ego.accel_mps2) * horizon
            ahead = _car(b, rng, shared["glass"], shared["tyre"], shared["plate"])
            b.add_mover(
                ahead.transformed(np.eye(3), (rng.uniform(12, 35), y, 0.0)),
                (v_max + rng.uniform(0, 1.5), 0.0, 0.0),
            )
            behind = _car(b, rng, shared["glass"], shared["tyre"], shared["plate"])
            b.add_mover(
                behind.transformed(np.eye(3), (-rng.uniform(12, 30), y, 0.0)),
                (max(0.0, v_min - rng.uniform(0, 1.5)), 0.0, 0.0),
            )
        else:
            speed = rng.uniform(6.0, 14.0)
            x = x_lo - speed * horizon
            while x < x_hi:
                car = _car(b, rng, shared["glass"], shared["tyre"], shared["plate"])
                b.add_mover(car.transformed(np.eye(3), (x, y, 0.0)), (speed, 0.0, 0.0))
                x += rng.uniform(15.0, 60.0)

    static = Mesh.concat(b.static)
    # x-extent per static object (surface), so culling keeps or drops whole objects.
    xs = static.vertices[..., 0]
    sid = static.surface
    obj_min = np.full(len(b.kinds), np.inf)
    obj_max = np.full(len(b.kinds), -np.inf)
    np.minimum.at(obj_min, sid, xs.min(axis=1))
    np.maximum.at(obj_max, sid, xs.max(axis=1))
    movers = Mesh.concat(b.movers)
    velocity = np.concatenate(b.velocities) if b.velocities else np.zeros((0, 3))

    sun_elev = rng.uniform(math.radians(25), math.radians(60))
    sun_az = rng.uniform(0, 2 * math.pi)
    sun = np.array(
        [
            math.cos(sun_elev) * math.cos(sun_az),
            math.cos(sun_elev) * math.sin(sun_az),
            math.sin(sun_elev),
        ]
    )
    heading = rng.uniform(0, 2 * math.pi)
    world = np.eye(4)
    world[:3, :3] = rotation_z(heading)
    world[:3, 3] = (*rng.uniform(-3000, 3000, 2), rng.uniform(100, 300))
    return Scene(
        markings=markings,
        materials=mats.build(),
        static=static,
        static_x_range=np.stack([obj_min[sid], obj_max[sid]], axis=1),
        movers=movers,
        mover_velocity=velocity,
        surface_kinds=tuple(b.kinds),
        sun_direction=sun,
        ego=ego,
        world_from_street=world,
    )
