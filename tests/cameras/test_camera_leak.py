"""No camera input depends on the scan: perturb only the ranges of the scans, convert again, the
camera columns are byte-identical (DESIGN.md, "How an experiment can tell").

Every camera kind x mode: the fish-eyes and the perspective cameras of KITTI-360 (synthetic world
and the shared real pair), SemanticKITTI's `image_2` (synthetic world in its layout), `crop` and
`panorama` (at scale 1 and 2). Two perturbations: each point's xyz scaled by its own random factor
(directions stay, so the pixel a point falls in stays), and every range inverted (`r -> 100 / r`:
the nearest point of a pixel becomes the farthest, so the winners change). The test would fail for
a camera looked up at each pixel's own point (the lookup of earlier versions for the perspective
cameras in panorama mode fails the six synthetic panorama cases with a perspective camera).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mf360.shards.convert import ConvertConfig, run_conversion
from mf360.shards.record import column_to_numpy, read_specs

CAMERA_COLUMNS = ("camera", "camera_valid")


def _scale_each(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each point moved along its own ray by a random factor in [0.5, 2)."""
    return xyz * rng.uniform(0.5, 2.0, (xyz.shape[0], 1))


def _invert(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Range r -> 100 m^2 / r along the same ray: near and far swap, so do the pixels' winners."""
    r2 = np.sum(xyz.astype(np.float64) ** 2, axis=1, keepdims=True)
    return xyz * (100.0 / np.maximum(r2, 1e-6))


PERTURBATIONS = {"scale_each": _scale_each, "invert": _invert}


def _perturbed_copy(root: Path, dst: Path, perturb, seed: int) -> Path:
    """A copy of the tree whose every scan has the same directions and intensities, other ranges."""
    shutil.copytree(root, dst)
    rng = np.random.default_rng(seed)
    scans = sorted(p for p in dst.rglob("*.bin") if p.parent.name in ("data", "velodyne"))
    assert scans
    for path in scans:
        scan = np.fromfile(path, np.float32).reshape(-1, 4)
        scan[:, :3] = perturb(scan[:, :3], rng).astype(np.float32)
        scan.tofile(path)
    return dst


def _columns(root: Path, out: Path, **options) -> dict[str, dict[str, np.ndarray]]:
    """Scan file -> {column: value} of every converted frame."""
    manifest = run_conversion(ConvertConfig(root=root, out_dir=out, workers=1, **options)).manifest
    rows = {}
    for split in manifest["splits"].values():
        for entry in split["shards"]:
            table = pq.read_table(out / entry["file"])
            specs = read_specs(table.schema)
            names = (*CAMERA_COLUMNS, "range_m", "intensity")
            values = {c: column_to_numpy(table[c], specs[c]) for c in names}
            for i, scan in enumerate(table["scan_file"].to_pylist()):
                rows[scan] = {c: values[c][i] for c in names}
    assert rows
    return rows


def _assert_camera_ignores_ranges(root: Path, tmp_path: Path, **options) -> None:
    base = _columns(root, tmp_path / "base", **options)
    assert any(r["camera_valid"].any() for r in base.values())
    for i, (name, perturb) in enumerate(PERTURBATIONS.items()):
        moved = _perturbed_copy(root, tmp_path / f"tree-{name}", perturb, seed=i)
        other = _columns(moved, tmp_path / f"out-{name}", **options)
        assert other.keys() == base.keys()
        for scan, want in base.items():
            got = other[scan]
            # The perturbation did change the ranges (and, for `invert`, the winning points).
            has = want["range_m"] > 0
            assert np.mean(got["range_m"][has] != want["range_m"][has]) > 0.9, (name, scan)
            if name == "invert":
                assert np.any(got["intensity"] != want["intensity"]), scan
            for column in CAMERA_COLUMNS:
                assert got[column].tobytes() == want[column].tobytes(), (name, scan, column)


# -- the synthetic world: every camera of both layouts ------------------------------------------------


@pytest.fixture(scope="module")
def worlds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One small synthetic world with all its cameras, in the KITTI-360 and SemanticKITTI layouts."""
    from mf360.synthetic.world import SynthConfig, generate_world

    base = tmp_path_factory.mktemp("leak-worlds")
    roots = {}
    for layout in ("kitti360", "semantickitti"):
        config = SynthConfig(
            sequences=1, frames=2, image_size=200, perspective=True, workers=1, layout=layout
        )
        roots[layout] = generate_world(base / layout, config).root
    return roots


CASES = [
    # (layout, cameras, mode, camera_scale)
    ("kitti360", ("image_02", "image_03"), "crop", 1),
    ("kitti360", ("image_02", "image_03"), "panorama", 1),
    ("kitti360", ("image_02", "image_03"), "panorama", 2),
    ("kitti360", ("image_00",), "crop", 1),
    ("kitti360", ("image_00",), "panorama", 1),
    ("kitti360", ("image_00",), "panorama", 2),
    ("kitti360", ("image_01",), "panorama", 1),
    ("kitti360", ("image_00", "image_01"), "crop", 1),
    ("kitti360", ("image_00", "image_02", "image_03"), "panorama", 1),
    ("semantickitti", ("image_2",), "crop", 1),
    ("semantickitti", ("image_2",), "panorama", 1),
    ("semantickitti", ("image_2",), "panorama", 2),
]


@pytest.mark.parametrize(
    ("layout", "cameras", "mode", "scale"),
    CASES,
    ids=[f"{c[0]}-{'+'.join(c[1])}-{c[2]}-s{c[3]}" for c in CASES],
)
def test_synthetic_camera_columns_ignore_the_ranges(
    worlds: dict[str, Path], tmp_path: Path, layout: str, cameras: tuple, mode: str, scale: int
) -> None:
    _assert_camera_ignores_ranges(
        worlds[layout], tmp_path, cameras=cameras, camera_mode=mode, camera_scale=scale, width=512
    )


# -- the shared real pair: image_00 of the same moment, the real fish-eye image ------------------------


@pytest.mark.parametrize("mode", ["crop", "panorama"])
def test_real_image_00_camera_columns_ignore_the_ranges(
    real_dir: Path, tmp_path: Path, mode: str
) -> None:
    from helpers.realpair import build_real_tree

    root = build_real_tree(real_dir, tmp_path / "kitti360")
    _assert_camera_ignores_ranges(root, tmp_path, cameras=("image_00",), camera_mode=mode)


@pytest.mark.parametrize("mode", ["crop", "panorama"])
def test_real_fisheye_camera_columns_ignore_the_ranges(
    real_dir: Path, tmp_path: Path, mode: str
) -> None:
    from helpers.realpair import build_fisheye_tree

    root = build_fisheye_tree(real_dir, tmp_path / "kitti360")
    _assert_camera_ignores_ranges(root, tmp_path, camera_mode=mode)
