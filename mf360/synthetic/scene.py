"""The procedural street: layout, static objects, moving objects, the ego trajectory.

Street frame: x along the street (the ego drives towards +x), y to the left, z up, road surface
z = 0. Everything is random per (seed, sequence) and fixed for the whole sequence; moving objects
(cars in both directions, pedestrians) follow straight constant-velocity paths, so the scene at any
time t is a pure function of t.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mf360.synthetic.ego import EgoMotion
from mf360.synthetic.mesh import Mesh, box, rotation_z
from mf360.synthetic.objects import LEAF_REFLECTIVITY, SceneBuilder
from mf360.synthetic.semantics import SceneClasses, class_index, surface_classes
from mf360.synthetic.street import Street, add_cyclists, add_roadside, add_traffic
from mf360.synthetic.texture import (
    FOLIAGE,
    GLASS,
    GROUND,
    PLAIN,
    RETRO_REFLECTIVITY,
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
        classes: the semantic class of every surface and part (`mf360.synthetic.semantics`).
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
    classes: SceneClasses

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

    def object_triangles(self, surface: int, t_s: float) -> np.ndarray:
        """(T, 3, 3) float64 street-frame corners of the object with id `surface` at time `t_s`."""
        keep = self.static.surface == surface
        if keep.any():
            return self.static.vertices[keep]
        keep = self.movers.surface == surface
        return self.movers.vertices[keep] + (self.mover_velocity[keep] * t_s)[:, None, :]


def build_scene(seed: int, sequence: int, duration_s: float) -> Scene:
    """The street of one sequence.

    Every step draws from one generator in a fixed order, so the scene is a pure function of
    (seed, sequence, duration_s).

    Args:
        seed: the world's seed.
        sequence: the KITTI-360 sequence number (scenes differ per sequence).
        duration_s: how long the ego drives (sets the street's length).
    """
    rng = np.random.default_rng([seed, sequence, 0])
    # The LiDAR reflectivities have their own generator: drawn apart from the camera's albedos.
    b = SceneBuilder(np.random.default_rng([seed, sequence, 905]))
    street = _cross_section(b, rng)
    ego = _ego_motion(street)
    travel = max(ego.position(duration_s)[0], 1.0)
    x_lo, x_hi = -MARGIN_M, travel + MARGIN_M
    markings = _road_markings(street, x_lo, x_hi)
    _add_ground(b, x_lo, x_hi)
    shared = _shared_materials(b, rng)
    hedge_mat = b.materials.add(
        FOLIAGE, rng.uniform(0.18, 0.28), (0.35, 0.6, 0.25), reflectivity=LEAF_REFLECTIVITY
    )
    street = dataclasses.replace(street, x_lo=x_lo, x_hi=x_hi, shared=shared, hedge_mat=hedge_mat)
    for side in (1.0, -1.0):
        add_roadside(street, side)
    add_cyclists(street)
    add_traffic(street, ego, max(duration_s, 1.0))
    return _finish(b, rng, markings, ego)


def _cross_section(b: SceneBuilder, rng: np.random.Generator) -> Street:
    """Lanes, parking lane, sidewalks, kerb and verge."""
    lanes = int(rng.choice([1, 2]))
    lane_w = rng.uniform(3.0, 3.6)
    parking = rng.random() < 0.6
    parking_w = 2.2 if parking else 0.0
    car_gap_m = rng.uniform(2.0, 10.0)
    road_half = lanes * lane_w + parking_w + 0.15
    sidewalk_w = rng.uniform(2.5, 5.0)
    kerb_h = rng.uniform(0.1, 0.16)
    verge = rng.uniform(1.0, 4.0) if rng.random() < 0.5 else 0.0
    return Street(
        b, rng, lanes, lane_w, parking, parking_w, car_gap_m, road_half, sidewalk_w, kerb_h, verge
    )


def _ego_motion(s: Street) -> EgoMotion:
    rng, lanes, lane_w = s.rng, s.lanes, s.lane_w
    return EgoMotion(
        x0_m=0.0,
        speed_mps=rng.uniform(5.0, 11.0),
        accel_mps2=rng.uniform(-0.4, 0.4),
        lane_y_m=-(int(rng.integers(1, lanes + 1)) - 0.5) * lane_w + rng.uniform(-0.25, 0.25),
        weave_m=rng.uniform(0.0, 0.2),
        weave_period_s=rng.uniform(6.0, 14.0),
        weave_phase=rng.uniform(0, 2 * math.pi),
    )


def _road_markings(s: Street, x_lo: float, x_hi: float) -> RoadMarkings:
    rng = s.rng
    return RoadMarkings(
        road_half_width_m=s.road_half,
        lane_width_m=s.lane_w,
        lanes_per_direction=s.lanes,
        parking_width_m=s.parking_w,
        dash_phase_m=rng.uniform(0, 9),
        crosswalks_x_m=tuple(rng.uniform(x_lo, x_hi, int(rng.integers(0, 3)))),
        asphalt_albedo=rng.uniform(0.2, 0.28),
        marking_albedo=rng.uniform(0.7, 0.85),
        verge_albedo=rng.uniform(0.2, 0.3),
        seed=int(rng.integers(2**31)),
        asphalt_reflectivity=s.b.materials.reflectivity((0.15, 0.3)),
        marking_reflectivity=s.b.materials.reflectivity(RETRO_REFLECTIVITY),
        verge_reflectivity=s.b.materials.reflectivity((0.4, 0.6)),
        kerb_reflectivity=s.b.materials.reflectivity((0.25, 0.5)),
    )


def _add_ground(b: SceneBuilder, x_lo: float, x_hi: float) -> None:
    """Ground plane: one big quad (two triangles), textured by region."""
    ground_sid = b.new_surface("ground")
    ground = box(
        (x_lo - 400, -400, -1.0),
        (x_hi + 400, 400, 0.0),
        ground_sid,
        b.materials.add(GROUND, 0.2, (1, 1, 1)),
    )
    b.add_static(
        Mesh(
            ground.vertices[10:12],
            ground.normals[10:12],
            ground.surface[10:12],
            ground.material[10:12],
        )
    )


def _shared_materials(b: SceneBuilder, rng: np.random.Generator) -> dict[str, int]:
    mats = b.materials
    return {
        "glass": mats.add(GLASS, 0.05, (0.5, 0.6, 0.7)),  # reflectivity per point
        "tyre": mats.add(PLAIN, 0.04, (0.5, 0.5, 0.5), reflectivity=(0.03, 0.1)),
        "plate": mats.add(PLAIN, 0.9, (1.0, 1.0, 0.95), reflectivity=RETRO_REFLECTIVITY),
        "metal": mats.add(
            PLAIN, rng.uniform(0.3, 0.45), (0.7, 0.72, 0.75), reflectivity=(0.2, 0.5)
        ),
        "bark": mats.add(
            PLAIN, rng.uniform(0.12, 0.2), (0.5, 0.38, 0.28), reflectivity=(0.25, 0.45)
        ),
        # Bollards: black body (weak echoes, often intensity 0), retro-reflective white band.
        "bollard": mats.add(
            PLAIN, rng.uniform(0.04, 0.08), (0.5, 0.5, 0.5), reflectivity=(0.03, 0.08)
        ),
        "band": mats.add(PLAIN, 0.9, (1.0, 1.0, 1.0), reflectivity=RETRO_REFLECTIVITY),
    }


def _finish(
    b: SceneBuilder, rng: np.random.Generator, markings: RoadMarkings, ego: EgoMotion
) -> Scene:
    """Join the objects, then draw the sun and the street's place in the world frame."""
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
        materials=b.materials.build(),
        static=static,
        static_x_range=np.stack([obj_min[sid], obj_max[sid]], axis=1),
        movers=movers,
        mover_velocity=velocity,
        surface_kinds=tuple(b.kinds),
        sun_direction=sun,
        ego=ego,
        world_from_street=world,
        classes=_scene_classes(b, markings, movers, velocity),
    )


def _scene_classes(
    b: SceneBuilder, markings: RoadMarkings, movers: Mesh, velocity: np.ndarray
) -> SceneClasses:
    """The classes of the surfaces, of the parts the builder marked, and which objects move."""
    m = len(b.materials)
    parts = sorted((s * m + mat, class_index(key)) for (s, mat), key in b.parts.items())
    moving = np.zeros(len(b.kinds), dtype=bool)
    moving[movers.surface[np.any(velocity != 0.0, axis=1)]] = True
    return SceneClasses(
        surface_class=surface_classes(b.kinds),
        part_keys=np.array([k for k, _ in parts], dtype=np.int64),
        part_class=np.array([c for _, c in parts], dtype=np.uint8),
        material_count=m,
        ground_surface=b.kinds.index("ground"),
        road_half_width_m=markings.road_half_width_m,
        surface_moving=moving,
    )
