"""The objects of the procedural street, each built in its own frame with a fresh surface id.

`SceneBuilder` accumulates the objects of one scene (static meshes, movers with their velocity)
and the material table; the builders below (`car`, `pedestrian`, `tree`, ...) draw their sizes
and colours from the scene's generator, in the order `mf360.synthetic.scene.build_scene` calls
them.
"""

from __future__ import annotations

import math

import numpy as np

from mf360.synthetic.mesh import Mesh, box, cylinder, rotation_x, sphere
from mf360.synthetic.texture import FACADE, FOLIAGE, PLAIN, RETRO_REFLECTIVITY, MaterialBuilder

# LiDAR reflectivity ranges (905 nm), drawn apart from the camera albedo (mf360/synthetic/texture.py).
CAR_PAINT_REFLECTIVITY = (0.05, 0.45)  # any colour: clear coat over the paint, specular
CLOTH_REFLECTIVITY = (0.1, 0.7)
SKIN_REFLECTIVITY = (0.3, 0.45)
LEAF_REFLECTIVITY = (0.35, 0.6)  # chlorophyll absorbs visible light, not the near infrared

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


class SceneBuilder:
    """Accumulates objects, each a mesh with a fresh surface id and an x-extent.

    `parts` maps (surface id, material) to the semantic class (`mf360.synthetic.semantics`) of
    an object's part whose class is not its kind's, e.g. a sign's post (`pole`).
    """

    def __init__(self, reflectivity_rng: np.random.Generator | None = None) -> None:
        self.materials = MaterialBuilder(reflectivity_rng)
        self.kinds: list[str] = ["sky", "ego"]
        self.static: list[Mesh] = []
        self.movers: list[Mesh] = []
        self.velocities: list[np.ndarray] = []
        self.parts: dict[tuple[int, int], str] = {}

    def new_surface(self, kind: str) -> int:
        self.kinds.append(kind)
        return len(self.kinds) - 1

    def mark_part(self, surface: int, material: int, class_key: str) -> None:
        """The triangles of `surface` with `material` are of class `class_key`."""
        self.parts[(surface, material)] = class_key

    def add_static(self, mesh: Mesh) -> None:
        self.static.append(mesh)

    def add_mover(self, mesh: Mesh, velocity: tuple[float, float, float]) -> None:
        self.movers.append(mesh)
        self.velocities.append(np.broadcast_to(np.asarray(velocity, float), (len(mesh), 3)))


def car(b: SceneBuilder, rng: np.random.Generator, glass: int, tyre: int, plate: int) -> Mesh:
    """A car in its own frame (x forward, centre of the footprint at the origin, wheels on z = 0)."""
    length = rng.uniform(3.7, 4.9)
    width = rng.uniform(1.65, 1.9)
    body_top = rng.uniform(0.85, 1.05)
    roof = body_top + rng.uniform(0.42, 0.6)
    weights = np.array([c[2] for c in _CAR_COLOURS])
    rgb, albedo, _ = _CAR_COLOURS[rng.choice(len(_CAR_COLOURS), p=weights / weights.sum())]
    paint = b.materials.add(
        PLAIN, albedo * rng.uniform(0.9, 1.1), rgb, reflectivity=CAR_PAINT_REFLECTIVITY
    )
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


def pedestrian(b: SceneBuilder, rng: np.random.Generator) -> Mesh:
    """A pedestrian in its own frame (feet at the origin)."""
    height = rng.uniform(1.55, 1.9)
    sid = b.new_surface("pedestrian")
    shade = rng.uniform(0.2, 1.0)
    coat = b.materials.add(
        PLAIN,
        rng.uniform(0.05, 0.6),
        (shade, rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0)),
        reflectivity=CLOTH_REFLECTIVITY,
    )
    trousers = b.materials.add(
        PLAIN, rng.uniform(0.05, 0.3), (0.4, 0.4, 0.5), reflectivity=CLOTH_REFLECTIVITY
    )
    skin = b.materials.add(PLAIN, 0.4, (0.95, 0.75, 0.6), reflectivity=SKIN_REFLECTIVITY)
    r = rng.uniform(0.17, 0.23)
    return Mesh.concat([
        cylinder(0.8 * r, 0.0, 0.45 * height, sid, trousers, segments=8),
        cylinder(r, 0.45 * height, 0.86 * height, sid, coat, segments=8),
        sphere(0.11, sid, skin, subdivisions=1).transformed(np.eye(3), (0, 0, 0.86 * height + 0.11)),
    ])  # fmt: skip


def tree(b: SceneBuilder, rng: np.random.Generator, bark: int) -> Mesh:
    """A tree in its own frame: trunk and a crown of one to three spheres."""
    sid = b.new_surface("tree")
    leaves = b.materials.add(
        FOLIAGE,
        rng.uniform(0.18, 0.32),
        (0.35 + rng.uniform(0, 0.15), 0.6, 0.25),
        reflectivity=LEAF_REFLECTIVITY,
    )
    trunk_h = rng.uniform(2.0, 3.5)
    crown_r = rng.uniform(1.6, 3.2)
    parts = [cylinder(rng.uniform(0.12, 0.25), 0.0, trunk_h + crown_r, sid, bark, segments=12)]
    b.mark_part(sid, bark, "trunk")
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


def street_lamp(b: SceneBuilder, rng: np.random.Generator, metal: int, towards_road: float) -> Mesh:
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


def sign(b: SceneBuilder, rng: np.random.Generator, metal: int) -> Mesh:
    """A traffic sign on a post, its retro-reflective panel facing along x."""
    sid = b.new_surface("sign")
    panel = b.materials.add(
        PLAIN,
        rng.uniform(0.75, 0.9),
        [(1.0, 1.0, 1.0), (1.0, 0.9, 0.3), (0.9, 0.95, 1.0)][int(rng.integers(3))],
        reflectivity=RETRO_REFLECTIVITY,
    )
    h = rng.uniform(2.2, 2.8)
    size = rng.uniform(0.5, 0.8)
    b.mark_part(sid, metal, "pole")
    return Mesh.concat([
        cylinder(0.04, 0.0, h, sid, metal, segments=8),
        box((-0.03, -0.5 * size, h - 0.1), (0.03, 0.5 * size, h - 0.1 + size), sid, panel),
    ])  # fmt: skip


def bollard(b: SceneBuilder, rng: np.random.Generator, body: int, band: int) -> Mesh:
    """A kerb bollard (0.8-1.1 m, dark body, retro-reflective band near the top) at the origin."""
    sid = b.new_surface("bollard")
    h = rng.uniform(0.8, 1.1)
    r = rng.uniform(0.06, 0.1)
    return Mesh.concat([
        cylinder(r, 0.0, h - 0.22, sid, body, segments=8),
        cylinder(r, h - 0.22, h - 0.1, sid, band, segments=8),
        cylinder(r, h - 0.1, h, sid, body, segments=8),
    ])  # fmt: skip


def post(b: SceneBuilder, rng: np.random.Generator) -> Mesh:
    """A bare post (bus stop, traffic light, bike rack): 2.5-4.5 m, 4-8 cm radius, painted."""
    sid = b.new_surface("pole")
    rgb, albedo = [((0.6, 0.6, 0.62), 0.35), ((0.3, 0.3, 0.3), 0.06), ((0.35, 0.55, 0.4), 0.15),
                   ((0.95, 0.95, 0.95), 0.7)][int(rng.integers(4))]  # fmt: skip
    paint = b.materials.add(PLAIN, albedo * rng.uniform(0.85, 1.15), rgb)
    return cylinder(rng.uniform(0.04, 0.08), 0.0, rng.uniform(2.5, 4.5), sid, paint, segments=8)


def wall(
    b: SceneBuilder, rng: np.random.Generator, x0: float, x1: float, y0: float, side: float
) -> Mesh:
    """A low garden wall or fence (0.5-1.3 m, 0.25 m thick) from x0 to x1 whose street face is at |y| = y0."""
    sid = b.new_surface("wall")
    rgb, albedo = [((0.85, 0.55, 0.45), 0.35), ((0.8, 0.8, 0.78), 0.55), ((0.3, 0.3, 0.32), 0.07),
                   ((0.95, 0.92, 0.85), 0.75)][int(rng.integers(4))]  # fmt: skip
    mat = b.materials.add(PLAIN, albedo * rng.uniform(0.85, 1.15), rgb)
    ya, yb = side * y0, side * (y0 + 0.25)
    return box((x0, min(ya, yb), 0.0), (x1, max(ya, yb), rng.uniform(0.5, 1.3)), sid, mat)


def cyclist(b: SceneBuilder, rng: np.random.Generator, tyre: int) -> Mesh:
    """A cyclist riding towards +x in its own frame (bicycle and rider, wheels on z = 0)."""
    sid = b.new_surface("cyclist")
    frame = b.materials.add(
        PLAIN, rng.uniform(0.1, 0.7), (rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), 0.5)
    )
    coat = b.materials.add(
        PLAIN,
        rng.uniform(0.05, 0.8),
        (rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), 0.6),
        reflectivity=CLOTH_REFLECTIVITY,
    )
    skin = b.materials.add(PLAIN, 0.4, (0.95, 0.75, 0.6), reflectivity=SKIN_REFLECTIVITY)
    b.mark_part(sid, frame, "bicycle")
    b.mark_part(sid, tyre, "bicycle")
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


def building(
    b: SceneBuilder,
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
    mat = b.materials.add(FACADE, rng.uniform(0.3, 0.7), colour, params, reflectivity=(0.2, 0.65))
    y_near, y_far = side * y_face, side * (y_face + depth)
    return box((x0, min(y_near, y_far), 0.0), (x1, max(y_near, y_far), top), sid, mat)
