"""Semantic classes of the synthetic world and the per-point label words written for them.

Every object of a scene has a kind (`Scene.surface_kinds`: ground, car, tree, sign, ...); a kind
gives the class of its points, except for objects made of parts of different classes, whose
parts the scene builder marks by (surface, material): a traffic sign's post is a pole, a tree's
trunk is `trunk`, a cyclist's bicycle is `bicycle` and the person on it a `rider`. The ground is
one plane: `road` where the road texture is asphalt (|y| below the road's half width, markings
and parking lanes included), `terrain` (grass) elsewhere.

A label word is a little-endian uint32 per point: the lower 16 bits the semantic id, the upper 16
the instance id. KITTI-360 ids (kitti360Scripts `labels.py`) go into mf360's label extension of
the KITTI-360 layout, SemanticKITTI raw ids (`mf360/data/semantic_kitti.json`) into
`labels/NNNNNN.label` of the SemanticKITTI layout, where moving objects take the `moving-*` ids
as in the real labels. Instance ids: the object's surface id (unique within a sequence, the same
in every frame) for the countable classes (`thing`), 0 for the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SemanticClass:
    """One class of the synthetic world.

    Attributes:
        key: mf360's name of the class (index into `CLASSES` is its number in a `Scan`).
        kitti360_id: KITTI-360 semantic id (`labels.py` `id`).
        semantickitti_id: SemanticKITTI raw id of a static object of the class.
        semantickitti_moving_id: SemanticKITTI raw id when the object moves (None: no such id).
        thing: countable objects, whose points carry an instance id.
    """

    key: str
    kitti360_id: int
    semantickitti_id: int
    semantickitti_moving_id: int | None = None
    thing: bool = False


CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass("unlabeled", 0, 0),
    SemanticClass("road", 7, 40),
    SemanticClass("sidewalk", 8, 48),
    SemanticClass("building", 11, 50),
    # Low garden walls: KITTI-360 `wall`; SemanticKITTI's `fence` covers "small walls".
    SemanticClass("wall", 12, 51),
    SemanticClass("pole", 17, 80),
    # Kerb bollards: KITTI-360 `smallpole` (training class pole), SemanticKITTI `pole`.
    SemanticClass("smallpole", 37, 80),
    SemanticClass("traffic sign", 20, 81),
    SemanticClass("vegetation", 21, 70),
    # Tree trunks: KITTI-360 counts them as vegetation, SemanticKITTI has `trunk`.
    SemanticClass("trunk", 21, 71),
    SemanticClass("terrain", 22, 72),
    SemanticClass("person", 24, 30, 254, thing=True),
    SemanticClass("rider", 25, 31, 253, thing=True),  # SemanticKITTI: (moving-)bicyclist
    SemanticClass("car", 26, 10, 252, thing=True),
    SemanticClass("bicycle", 33, 11, thing=True),
)
CLASS_INDEX = {c.key: i for i, c in enumerate(CLASSES)}
UNLABELED = CLASS_INDEX["unlabeled"]

# The class of each object kind of `mf360.synthetic.scene` (parts may override it).
KIND_CLASS = {
    "sky": "unlabeled",
    "ego": "unlabeled",
    "ground": "road",  # terrain off the road, see `point_classes`
    "sidewalk": "sidewalk",
    "building": "building",
    "wall": "wall",
    "hedge": "vegetation",
    "tree": "vegetation",  # the trunk is a part
    "pole": "pole",
    "sign": "traffic sign",  # the post is a part
    "bollard": "smallpole",
    "car": "car",
    "pedestrian": "person",
    "cyclist": "rider",  # the bicycle is a part
}

_KITTI360_IDS = np.array([c.kitti360_id for c in CLASSES], dtype=np.uint32)
_SK_IDS = np.array([c.semantickitti_id for c in CLASSES], dtype=np.uint32)
_SK_MOVING_IDS = np.array(
    [c.semantickitti_moving_id or c.semantickitti_id for c in CLASSES], dtype=np.uint32
)
_THING = np.array([c.thing for c in CLASSES])


def class_index(key: str) -> int:
    """The number of class `key` (its index in `CLASSES`); KeyError names the known keys."""
    try:
        return CLASS_INDEX[key]
    except KeyError:
        raise KeyError(f"unknown synthetic class {key!r}; known: {sorted(CLASS_INDEX)}") from None


def surface_classes(kinds: tuple[str, ...] | list[str]) -> np.ndarray:
    """(S,) uint8 class of every surface id, from its kind (`KIND_CLASS`)."""
    return np.array([class_index(KIND_CLASS[kind]) for kind in kinds], dtype=np.uint8)


@dataclass(frozen=True)
class SceneClasses:
    """What a scene knows about the classes of its surfaces.

    Attributes:
        surface_class: (S,) uint8 class of each surface id (its kind's class).
        part_keys: (P,) int64 sorted `surface * material_count + material` of the parts whose
            class differs from their object's; part_class: (P,) uint8 their classes.
        material_count: M, the number of materials (for the part keys).
        ground_surface: surface id of the ground plane; road_half_width_m: |y| below which the
            ground is road.
        surface_moving: (S,) bool, the surface belongs to an object with a non-zero velocity.
    """

    surface_class: np.ndarray
    part_keys: np.ndarray
    part_class: np.ndarray
    material_count: int
    ground_surface: int
    road_half_width_m: float
    surface_moving: np.ndarray


def point_classes(
    classes: SceneClasses, surface: np.ndarray, material: np.ndarray, y_street_m: np.ndarray
) -> np.ndarray:
    """(K,) uint8 class of K hits from their surface id, material and street-frame y (metres)."""
    out = classes.surface_class[surface].copy()
    if classes.part_keys.size:
        key = surface.astype(np.int64) * classes.material_count + material
        pos = np.minimum(np.searchsorted(classes.part_keys, key), classes.part_keys.size - 1)
        part = classes.part_keys[pos] == key
        out[part] = classes.part_class[pos[part]]
    off_road = (surface == classes.ground_surface) & (
        np.abs(y_street_m) >= classes.road_half_width_m
    )
    out[off_road] = CLASS_INDEX["terrain"]
    return out


def instance_ids(classes: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """(N,) uint16 instance ids: the surface id for `thing` classes, else 0."""
    if surface.size and int(surface.max()) > 0xFFFF:
        raise ValueError(f"surface id {int(surface.max())} does not fit a 16-bit instance id")
    return np.where(_THING[classes], surface, 0).astype(np.uint16)


def label_words(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(N,) semantic ids and (N,) instance ids -> (N,) little-endian uint32 label words."""
    words = (instance.astype(np.uint32) << np.uint32(16)) | semantic.astype(np.uint32)
    return words.astype("<u4")


def kitti360_labels(classes: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """(N,) little-endian uint32 KITTI-360 label words of a scan's points."""
    return label_words(_KITTI360_IDS[classes], instance_ids(classes, surface))


def semantickitti_labels(
    classes: np.ndarray, surface: np.ndarray, moving: np.ndarray
) -> np.ndarray:
    """(N,) little-endian uint32 SemanticKITTI label words; `moving` (N,) bool per point."""
    semantic = np.where(moving, _SK_MOVING_IDS[classes], _SK_IDS[classes])
    return label_words(semantic, instance_ids(classes, surface))
