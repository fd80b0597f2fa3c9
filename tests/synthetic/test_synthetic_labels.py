"""Per-point labels of the synthetic world, and its SemanticKITTI layout.

The labels are checked against references written here, not against the generator's class
table: rays re-cast in the test (open3d directly) find the triangle each point lies on, and the
class follows from that object's kind and the triangle's own geometry (a sign's tall post
triangles are `pole`, its panel `traffic sign`; a tree's full-height trunk triangles are trunk;
a cyclist's thin centre-plane triangles are the bicycle); road and terrain points lie on the
ground plane, things inside the box of their instance's object. The SemanticKITTI layout is read
back with `mf360.datasets.semantickitti` and compared with the KITTI-360 layout of the same world.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.layout import read_timestamps
from mf360.datasets.scan import read_labels, read_scan, split_label
from mf360.datasets.semantickitti.calibration import read_calib
from mf360.datasets.semantickitti.frames import read_frame
from mf360.datasets.semantickitti.labels import load_class_map
from mf360.datasets.semantickitti.layout import open_root, read_poses, read_times
from mf360.synthetic.frame import sequence_scene
from mf360.synthetic.world import SynthConfig, SynthError, generate_world

SEED, FRAMES, SIZE = 3, 2, 64
SEQUENCES = {0: "2013_05_28_drive_0000_sync", 8: "2013_05_28_drive_0008_sync"}
# KITTI-360 ids (kitti360Scripts labels.py) of the classes the world has.
ROAD, SIDEWALK, BUILDING, WALL, POLE, SMALLPOLE, SIGN, VEGETATION, TERRAIN = (
    7, 8, 11, 12, 17, 37, 20, 21, 22,
)  # fmt: skip
PERSON, RIDER, CAR, BICYCLE = 24, 25, 26, 33
THINGS = {PERSON: "pedestrian", RIDER: "cyclist", CAR: "car", BICYCLE: "cyclist"}


@pytest.fixture(scope="module")
def worlds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same world in both layouts (perspective cameras on), the second through the CLI."""
    from mf360.cli import main

    base = tmp_path_factory.mktemp("labels")
    config = SynthConfig(
        sequences=2, frames=FRAMES, image_size=SIZE, seed=SEED, perspective=True, workers=1
    )
    generate_world(base / "kitti360", config)
    args = ["synth", "--out", str(base / "sk"), "--num-sequences", "2", "--frames", str(FRAMES)]
    args += ["--image-size", str(SIZE), "--seed", str(SEED), "--perspective", "--workers", "1"]
    result = CliRunner().invoke(main, [*args, "--layout", "semantickitti"])
    assert result.exit_code == 0, result.output
    return {"kitti360": base / "kitti360", "semantickitti": base / "sk"}


def _frame(root: Path, number: int, frame: int):
    """Points (N, 4), KITTI-360 semantic ids, instance ids, scene time and scene of a frame."""
    seq = SEQUENCES[number]
    velo = root / "data_3d_raw" / seq / "velodyne_points"
    points = read_scan(velo / "data" / f"{frame:010d}.bin")
    semantic, instance = split_label(read_labels(velo / "labels" / f"{frame:010d}.label"))
    assert semantic.shape == (points.shape[0],)
    ns = read_timestamps(velo / "timestamps.txt").ns
    return points, semantic, instance, (ns[frame] - ns[0]) * 1e-9


def _street_points(scene, t_s: float, points: np.ndarray) -> np.ndarray:
    pose = scene.ego.street_from_velo(t_s)
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


def _expected_class(scene, kind: str, surface: int, tri: np.ndarray, hit: np.ndarray, t_s) -> int:
    """The test's own rule: the KITTI-360 id of a point on triangle `tri` of a `kind` object."""
    z_extent = np.ptp(tri[:, 2])
    if kind == "ground":
        return ROAD if abs(hit[1]) < scene.markings.road_half_width_m else TERRAIN
    if kind == "sign":  # the post's side triangles run its whole height (>= 2.2 m)
        return POLE if z_extent > 1.5 else SIGN
    if kind == "cyclist":  # wheels and frame lie within 3.5 cm of the rider's centre plane
        centre_y = scene.object_triangles(surface, t_s)[..., 1].mean()
        return BICYCLE if np.all(np.abs(tri[:, 1] - centre_y) < 0.035) else RIDER
    table = {"sidewalk": SIDEWALK, "building": BUILDING, "wall": WALL, "pole": POLE,
             "bollard": SMALLPOLE, "hedge": VEGETATION, "tree": VEGETATION, "car": CAR,
             "pedestrian": PERSON}  # fmt: skip
    return table[kind]


def test_every_label_is_the_class_of_the_object_its_re_cast_ray_hits(worlds) -> None:
    import open3d as o3d

    root = worlds["kitti360"]
    rng = np.random.default_rng(0)
    checked: dict[int, int] = {}
    matched: dict[int, int] = {}
    for number in SEQUENCES:
        scene = sequence_scene(SEED, number, FRAMES)
        kinds = scene.surface_kinds
        for frame in range(FRAMES):
            points, semantic, instance, t_s = _frame(root, number, frame)
            street = _street_points(scene, t_s, points)
            origin = scene.ego.street_from_velo(t_s)[:3, 3]
            mesh = scene.mesh_at(t_s, origin[0])
            rc = o3d.t.geometry.RaycastingScene()
            verts = (mesh.vertices - origin).reshape(-1, 3).astype(np.float32)
            rc.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(
                np.arange(len(verts), dtype=np.uint32).reshape(-1, 3)))  # fmt: skip
            # Up to 150 points of every label present (rare classes too), plus 1000 at random.
            pick = np.unique(
                np.concatenate(
                    [rng.choice(points.shape[0], 1000, replace=False)]
                    + [
                        rng.permutation(np.flatnonzero(semantic == c))[:150]
                        for c in np.unique(semantic)
                    ]
                )
            )
            # Each ray starts 0.5 m before its point, on the line from the scanner.
            d = street[pick] - origin
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            rays = np.concatenate([street[pick] - origin - 0.5 * d, d], axis=1)
            out = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
            t_hit = out["t_hit"].numpy()
            tri_id = out["primitive_ids"].numpy()
            for j, i in enumerate(pick):
                if not abs(t_hit[j] - 0.5) < 0.06:
                    continue  # the ray from 0.5 m before met something else first: skip
                tri = mesh.vertices[tri_id[j]]
                surface = int(mesh.surface[tri_id[j]])
                want = _expected_class(scene, kinds[surface], surface, tri, street[i], t_s)
                checked[want] = checked.get(want, 0) + 1
                matched[want] = matched.get(want, 0) + int(semantic[i] == want)
                if semantic[i] == want and want in THINGS:
                    assert instance[i] == surface  # instance id = the object's surface id
    # Every class of the world is checked; a point on the edge between two objects may re-cast
    # onto the neighbour, so a class may miss a few.
    assert set(checked) == {ROAD, SIDEWALK, BUILDING, WALL, POLE, SMALLPOLE, SIGN, VEGETATION,
                            TERRAIN, PERSON, RIDER, CAR, BICYCLE}, sorted(checked)  # fmt: skip
    for cls, n in checked.items():
        assert matched[cls] >= 0.97 * n, (cls, matched[cls], n)


def test_label_geometry_ground_at_zero_things_inside_their_object(worlds) -> None:
    root = worlds["kitti360"]
    seen = set()
    for number in SEQUENCES:
        scene = sequence_scene(SEED, number, FRAMES)
        road_half = scene.markings.road_half_width_m
        for frame in range(FRAMES):
            points, semantic, instance, t_s = _frame(root, number, frame)
            p = _street_points(scene, t_s, points)
            seen |= set(np.unique(semantic).tolist())
            ground = np.isin(semantic, [ROAD, TERRAIN])
            assert np.all(np.abs(p[ground, 2]) < 0.05)  # the ground plane, 1 cm range noise
            # Road and terrain meet at the kerb line (measured points carry 1 cm range noise).
            assert np.all(np.abs(p[semantic == ROAD, 1]) < road_half + 0.03)
            assert np.all(np.abs(p[semantic == TERRAIN, 1]) > road_half - 0.03)
            side = semantic == SIDEWALK
            assert np.all((p[side, 2] > -0.05) & (p[side, 2] < 0.2))
            assert np.all(np.abs(p[side, 1]) > road_half - 0.05)
            # Stuff has no instance; every thing point lies in the box of its instance's object.
            assert np.all(instance[~np.isin(semantic, list(THINGS))] == 0)
            for cls, kind in THINGS.items():
                for inst in np.unique(instance[semantic == cls]):
                    assert scene.surface_kinds[inst] == kind
                    tri = scene.object_triangles(int(inst), t_s).reshape(-1, 3)
                    q = p[(semantic == cls) & (instance == inst)]
                    assert np.all(q >= tri.min(axis=0) - 0.05) and np.all(
                        q <= tri.max(axis=0) + 0.05
                    )
    assert {ROAD, SIDEWALK, BUILDING, CAR, POLE, VEGETATION} <= seen
    assert 0 not in seen  # every return hit an object, and every object has a class


# Which SemanticKITTI raw names a KITTI-360 class may take (moving objects: `moving-*`).
SK_NAMES = {
    ROAD: {"road"}, SIDEWALK: {"sidewalk"}, BUILDING: {"building"}, WALL: {"fence"},
    POLE: {"pole"}, SMALLPOLE: {"pole"}, SIGN: {"traffic-sign"},
    VEGETATION: {"vegetation", "trunk"}, TERRAIN: {"terrain"},
    PERSON: {"person", "moving-person"}, RIDER: {"bicyclist", "moving-bicyclist"},
    CAR: {"car", "moving-car"}, BICYCLE: {"bicycle"},
}  # fmt: skip


def test_semantickitti_layout_reads_back_with_the_same_scans_and_labels(worlds) -> None:
    k360, sk = worlds["kitti360"], worlds["semantickitti"]
    dataset = open_root(sk)
    assert dataset.sequences() == ["00", "08"]  # train 0000 -> 00, test 0008 -> 08 (val)
    class_map = load_class_map()
    calib = load_calibration(k360 / "calibration")
    rect = np.eye(4)
    rect[:3, :3] = calib.perspective[0].rect
    velo_to_rect0 = rect @ calib.velo_to_cam(0)
    velo_to_pose = calib.cam_to_pose[0] @ np.linalg.inv(calib.cam0_to_velo)
    for number, seq in zip(SEQUENCES, ("00", "08"), strict=True):
        pairing = dataset.pair_frames(seq, need_labels=True, need_image=True)
        assert [f.frame for f in pairing.frames] == list(range(FRAMES)) and not pairing.skipped
        scene = sequence_scene(SEED, number, FRAMES)
        for ref in pairing.frames:
            points, semantic, instance, _ = _frame(k360, number, ref.frame)
            frame = read_frame(ref, class_map)
            assert ref.scan_path.read_bytes() == (
                k360 / "data_3d_raw" / SEQUENCES[number] / "velodyne_points" / "data"
                / f"{ref.frame:010d}.bin"
            ).read_bytes()  # fmt: skip
            assert frame.points.shape == points.shape and frame.labels.shape == semantic.shape
            sk_semantic, sk_instance = split_label(read_labels(ref.label_path, points.shape[0]))
            np.testing.assert_array_equal(sk_instance, instance)
            names = np.array([class_map.raw_names[int(v)] for v in sk_semantic])
            for cls, allowed in SK_NAMES.items():
                assert set(names[semantic == cls]) <= allowed, (cls, set(names[semantic == cls]))
            # A car is moving-car exactly when its object has a non-zero velocity.
            for inst in np.unique(instance[semantic == CAR]):
                moves = bool(np.any(scene.mover_velocity[scene.movers.surface == inst] != 0))
                assert set(names[instance == inst]) == {"moving-car" if moves else "car"}
            image_00 = (
                k360 / "data_2d_raw" / SEQUENCES[number] / "image_00" / "data_rect"
                / f"{ref.frame:010d}.png"
            )  # fmt: skip
            assert cv2.imread(str(ref.image_path)).shape == cv2.imread(str(image_00)).shape
            assert ref.image_path.read_bytes() == image_00.read_bytes()
        # calib.txt: P2 @ Tr is the KITTI-360 projection of image_00 from the Velodyne.
        odo = read_calib(sk / "sequences" / seq / "calib.txt")
        np.testing.assert_allclose(
            odo.velo_to_image("P2"), calib.perspective[0].projection @ velo_to_rect0, atol=1e-6
        )
        # poses.txt: camera 0 in frame 0's camera 0, from KITTI-360's GPS/IMU poses.
        rows = (k360 / "data_poses" / SEQUENCES[number] / "poses.txt").read_text().splitlines()
        imu = [
            np.vstack([np.array(r.split()[1:], float).reshape(3, 4), [0, 0, 0, 1]]) for r in rows
        ]
        cam0 = [pose @ velo_to_pose @ np.linalg.inv(velo_to_rect0) for pose in imu]
        expected = [np.linalg.inv(cam0[0]) @ c for c in cam0]
        np.testing.assert_allclose(
            read_poses(sk / "sequences" / seq / "poses.txt"), expected, atol=1e-6
        )
        times, problems = read_times(sk / "sequences" / seq / "times.txt")
        ns = read_timestamps(
            k360 / "data_3d_raw" / SEQUENCES[number] / "velodyne_points" / "timestamps.txt"
        ).ns
        assert problems == ()
        np.testing.assert_allclose(times, (ns - ns[0]) * 1e-9, atol=1e-9)
    marker = json.loads((sk / "synthetic.json").read_text())
    assert marker["sequences"] == ["00", "08"] and marker["config"]["layout"] == "semantickitti"


def test_semantickitti_layout_refuses_debug() -> None:
    with pytest.raises(SynthError, match="--debug"):
        SynthConfig(layout="semantickitti", debug=True).validate()
    with pytest.raises(SynthError, match="--layout"):
        SynthConfig(layout="nuscenes").validate()


def test_semantickitti_resume_re_renders_a_lost_label_file(tmp_path: Path) -> None:
    import hashlib

    def digest(root: Path) -> dict[str, str]:
        files = sorted(p for p in root.rglob("*") if p.is_file())
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    config = SynthConfig(sequences=1, frames=2, image_size=SIZE, layout="semantickitti", workers=1)
    root = tmp_path / "sk"
    generate_world(root, config)
    before = digest(root)
    assert sorted(before) == [
        "sequences/00/calib.txt", "sequences/00/labels/000000.label",
        "sequences/00/labels/000001.label", "sequences/00/poses.txt", "sequences/00/times.txt",
        "sequences/00/velodyne/000000.bin", "sequences/00/velodyne/000001.bin", "synthetic.json",
    ]  # fmt: skip
    (root / "sequences" / "00" / "labels" / "000001.label").unlink()
    with pytest.raises(SynthError, match="other options"):  # the layout is part of the options
        generate_world(root, SynthConfig(sequences=1, frames=2, image_size=SIZE), resume=True)
    assert generate_world(root, config, resume=True).rendered == 1
    assert digest(root) == before
    generate_world(root, SynthConfig(sequences=1, frames=1, image_size=SIZE), overwrite=True)
    assert not (root / "sequences").exists()  # --overwrite removes the other layout's tree
