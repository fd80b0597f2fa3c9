"""The steps that fill a street with objects, each drawing from the scene's generator in turn.

`mf360.synthetic.scene.build_scene` lays out the cross-section, then calls `add_roadside` for
each side of the road, `add_cyclists` and `add_traffic`, in that order: the order of the draws
is what makes a scene a pure function of (seed, sequence, duration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mf360.synthetic import objects
from mf360.synthetic.ego import EgoMotion
from mf360.synthetic.mesh import Mesh, box, rotation_z
from mf360.synthetic.objects import SceneBuilder
from mf360.synthetic.texture import SIDEWALK


@dataclass(frozen=True)
class Street:
    """What the steps of `mf360.synthetic.scene.build_scene` share: builder, generator, cross-section.

    Lengths in metres, street frame; `side` arguments are +1 (left, +y) or -1 (right).
    """

    b: SceneBuilder
    rng: np.random.Generator
    lanes: int
    lane_w: float
    parking: bool
    parking_w: float
    car_gap_m: float  # mean gap between parked cars: busy or quiet streets
    road_half: float
    sidewalk_w: float
    kerb_h: float
    verge: float
    x_lo: float = 0.0
    x_hi: float = 0.0
    shared: dict[str, int] = field(default_factory=dict)  # materials shared by many objects
    hedge_mat: int = 0


def add_roadside(s: Street, side: float) -> None:
    """Everything on one side (+1 left, -1 right) of the road, in drawing order."""
    add_sidewalk(s, side)
    add_buildings(s, side)
    add_hedges(s, side)
    add_trees(s, side)
    add_street_furniture(s, side)
    if s.parking:
        add_parked_cars(s, side)
    add_pedestrians(s, side)


def add_sidewalk(s: Street, side: float) -> None:
    """Sidewalk slab with its kerb."""
    b, rng, road_half = s.b, s.rng, s.road_half
    swalk_sid = b.new_surface("sidewalk")
    tile_colour = [(0.8, 0.78, 0.75), (0.85, 0.6, 0.5), (0.7, 0.72, 0.75)][int(rng.integers(3))]
    swalk_mat = b.materials.add(
        SIDEWALK, rng.uniform(0.3, 0.45), tile_colour, (road_half, 0.16), reflectivity=(0.2, 0.45)
    )
    y0, y1 = side * road_half, side * (road_half + s.sidewalk_w)
    b.add_static(
        box((s.x_lo, min(y0, y1), 0.0), (s.x_hi, max(y0, y1), s.kerb_h), swalk_sid, swalk_mat)
    )


def add_buildings(s: Street, side: float) -> None:
    """Buildings in blocks with gaps; a taller back row shows through the gaps."""
    b, rng, road_half, sidewalk_w, x_lo, x_hi = (
        s.b,
        s.rng,
        s.road_half,
        s.sidewalk_w,
        s.x_lo,
        s.x_hi,
    )
    face = road_half + sidewalk_w + s.verge
    x = x_lo + rng.uniform(-20, 0)
    while x < x_hi:
        length = rng.uniform(8.0, 32.0)
        if rng.random() < 0.25:
            x += rng.uniform(3.0, 12.0)  # gap (driveway, alley)
            continue
        setback = rng.uniform(0.5, 5.0) if rng.random() < 0.5 else 0.0
        b.add_static(
            objects.building(b, rng, x, x + length, face + setback, side, rng.uniform(8, 14))
        )
        if setback > 1.5 and rng.random() < 0.6:
            # A front garden behind a low wall or fence at the sidewalk's edge.
            b.add_static(objects.wall(b, rng, x, x + length, road_half + sidewalk_w, side))
        x += length
    x = x_lo
    while x < x_hi:
        length = rng.uniform(15.0, 40.0)
        b.add_static(
            objects.building(b, rng, x, x + length, face + rng.uniform(16, 30), side, 12.0)
        )
        x += length + rng.uniform(0.0, 10.0)


def add_hedges(s: Street, side: float) -> None:
    """Hedges on the verge."""
    b, rng, road_half, sidewalk_w, verge = s.b, s.rng, s.road_half, s.sidewalk_w, s.verge
    if verge <= 1.0:
        return
    x = s.x_lo
    while x < s.x_hi:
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
                    s.hedge_mat,
                )
            )
        x += length + rng.uniform(1.0, 8.0)


def add_trees(s: Street, side: float) -> None:
    """Trees along the sidewalk (a tree-lined street or not)."""
    b, rng, x_hi = s.b, s.rng, s.x_hi
    tree_spacing = rng.uniform(6.0, 12.0) if rng.random() < 0.85 else 0.0
    if not tree_spacing:
        return
    x = s.x_lo + rng.uniform(0, tree_spacing)
    while x < x_hi:
        y = side * (s.road_half + min(1.0, 0.4 * s.sidewalk_w) + rng.uniform(-0.1, 0.2))
        b.add_static(
            objects.tree(b, rng, s.shared["bark"]).transformed(
                rotation_z(rng.uniform(0, 6.3)), (x, y, s.kerb_h)
            )
        )
        x += tree_spacing * rng.uniform(0.7, 1.3)


def add_street_furniture(s: Street, side: float) -> None:
    """Lamp posts, traffic signs, bare posts and rows of kerb bollards."""
    b, rng, road_half, kerb_h, x_lo, x_hi = s.b, s.rng, s.road_half, s.kerb_h, s.x_lo, s.x_hi
    metal = s.shared["metal"]
    x = x_lo + rng.uniform(0, 30)
    while x < x_hi:
        y = side * (road_half + 0.45)
        b.add_static(
            objects.street_lamp(b, rng, metal, -side).transformed(np.eye(3), (x, y, kerb_h))
        )
        x += rng.uniform(18.0, 30.0)
    x = x_lo + rng.uniform(0, 40)
    while x < x_hi:
        y = side * (road_half + 0.35 + rng.uniform(0, 0.3))
        b.add_static(objects.sign(b, rng, metal).transformed(np.eye(3), (x, y, kerb_h)))
        x += rng.uniform(15.0, 45.0)
    x = x_lo + rng.uniform(0, 20)
    while x < x_hi:
        y = side * (road_half + 0.3 + rng.uniform(0, 0.4))
        b.add_static(objects.post(b, rng).transformed(np.eye(3), (x, y, kerb_h)))
        x += rng.uniform(8.0, 30.0)
    # Rows of bollards along the kerb, here and there.
    x = x_lo + rng.uniform(0, 30)
    while x < x_hi:
        if rng.random() < 0.5:
            for _ in range(int(rng.integers(3, 9))):
                y = side * (road_half + 0.3)
                bollard = objects.bollard(b, rng, s.shared["bollard"], s.shared["band"])
                b.add_static(bollard.transformed(np.eye(3), (x, y, kerb_h)))
                x += rng.uniform(1.3, 2.2)
        x += rng.uniform(15.0, 50.0)


def _new_car(s: Street) -> Mesh:
    return objects.car(s.b, s.rng, s.shared["glass"], s.shared["tyre"], s.shared["plate"])


def add_parked_cars(s: Street, side: float) -> None:
    """Parked cars along the kerb, facing the direction of their side's traffic."""
    rng, x_hi = s.rng, s.x_hi
    x = s.x_lo + rng.uniform(0, 5)
    y_park = side * (s.road_half - 0.15 - 0.5 * s.parking_w + rng.uniform(-0.1, 0.1))
    while x < x_hi:
        car = _new_car(s)
        half = 0.5 * float(np.ptp(car.vertices[..., 0]))
        yaw = (0.0 if side < 0 else math.pi) + rng.normal(0, 0.03)
        s.b.add_static(car.transformed(rotation_z(yaw), (x + half, y_park, 0.0)))
        x += 2 * half + (
            rng.exponential(s.car_gap_m) + 0.4 if rng.random() < 0.85 else rng.uniform(5.0, 25.0)
        )


def add_pedestrians(s: Street, side: float) -> None:
    """Pedestrians walking along the sidewalk in either direction."""
    b, rng = s.b, s.rng
    x = s.x_lo + rng.uniform(0, 10)
    while x < s.x_hi:
        speed = rng.uniform(0.9, 1.6) * (1 if rng.random() < 0.5 else -1)
        y = side * (s.road_half + rng.uniform(0.6, max(0.7, s.sidewalk_w - 0.4)))
        ped = objects.pedestrian(b, rng).transformed(np.eye(3), (x, y, s.kerb_h))
        b.add_mover(ped, (speed, 0.0, 0.0))
        x += rng.uniform(6.0, 30.0)


def add_cyclists(s: Street) -> None:
    """Cyclists on a cycle path along the sidewalk (clear of the ego's lane), with their side's
    traffic, slower than the cars."""
    b, rng = s.b, s.rng
    for side in (1.0, -1.0):
        x = s.x_lo + rng.uniform(0, 20)
        while x < s.x_hi:
            speed = rng.uniform(3.0, 6.5)
            y = side * (s.road_half + 0.6 * s.sidewalk_w)
            yaw = math.pi if side > 0 else 0.0
            bike = objects.cyclist(b, rng, s.shared["tyre"]).transformed(
                rotation_z(yaw), (x, y, s.kerb_h)
            )
            b.add_mover(bike, (-side * speed, 0.0, 0.0))
            x += rng.uniform(20.0, 80.0)


def add_traffic(s: Street, ego: EgoMotion, horizon: float) -> None:
    """Moving cars: oncoming lanes (towards -x) and the ego's direction, ahead of and behind it."""
    b, rng, lane_w, x_lo, x_hi = s.b, s.rng, s.lane_w, s.x_lo, s.x_hi
    for lane in range(s.lanes):
        y = (lane + 0.5) * lane_w
        speed = rng.uniform(8.0, 14.0)
        x = x_lo
        while x < x_hi + speed * horizon:
            car = _new_car(s)
            b.add_mover(
                car.transformed(rotation_z(math.pi), (x, y + rng.uniform(-0.2, 0.2), 0.0)),
                (-speed, 0.0, 0.0),
            )
            x += rng.uniform(12.0, 60.0)
    for lane in range(s.lanes):
        y = -(lane + 0.5) * lane_w
        if abs(y - ego.lane_y_m) < 0.5 * lane_w:
            # The ego's own lane: one car ahead, one behind, never reaching the ego.
            v_max = ego.speed_mps + max(0.0, ego.accel_mps2) * horizon
            v_min = ego.speed_mps + min(0.0, ego.accel_mps2) * horizon
            ahead = _new_car(s)
            b.add_mover(
                ahead.transformed(np.eye(3), (rng.uniform(12, 35), y, 0.0)),
                (v_max + rng.uniform(0, 1.5), 0.0, 0.0),
            )
            behind = _new_car(s)
            b.add_mover(
                behind.transformed(np.eye(3), (-rng.uniform(12, 30), y, 0.0)),
                (max(0.0, v_min - rng.uniform(0, 1.5)), 0.0, 0.0),
            )
        else:
            speed = rng.uniform(6.0, 14.0)
            x = x_lo - speed * horizon
            while x < x_hi:
                car = _new_car(s)
                b.add_mover(car.transformed(np.eye(3), (x, y, 0.0)), (speed, 0.0, 0.0))
                x += rng.uniform(15.0, 60.0)
