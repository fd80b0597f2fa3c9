"""Shared fixtures. Real KITTI-360 samples live in ../shared/kitti360-real beside the repository."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = Path(os.environ.get("MF360_REAL_DIR", REPO.parent / "shared" / "kitti360-real"))
SEMANTICKITTI_DIR = Path(
    os.environ.get("MF360_SEMANTICKITTI_DIR", REPO.parent / "shared" / "semantickitti-real")
)


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """The folder of real KITTI-360 calibration and samples; skips the test when it is absent."""
    if not (REAL_DIR / "calibration").is_dir():
        pytest.skip(
            f"real KITTI-360 samples not found at {REAL_DIR} (set MF360_REAL_DIR to point elsewhere)"
        )
    return REAL_DIR


@pytest.fixture(scope="session")
def semantickitti_dir() -> Path:
    """The folder of the real SemanticKITTI frame (000000.bin + 000000.label); skips when absent."""
    if not (
        (SEMANTICKITTI_DIR / "000000.bin").is_file()
        and (SEMANTICKITTI_DIR / "000000.label").is_file()
    ):
        pytest.skip(
            f"real SemanticKITTI frame not found at {SEMANTICKITTI_DIR} "
            "(set MF360_SEMANTICKITTI_DIR to point elsewhere)"
        )
    return SEMANTICKITTI_DIR


@pytest.fixture(scope="session")
def synth_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic KITTI-360 world (0000 = train, 0008 = test), made once per test session.

    Tests that damage it must copy it first (`copy_world`).
    """
    from mf360.synthetic.world import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("world") / "kitti360"
    generate_world(root, SynthConfig(sequences=2, frames=4, image_size=350, seed=0, workers=2))
    return root


def copy_world(src: Path, dst: Path) -> Path:
    """A private copy of a synthetic world to damage."""
    import shutil

    shutil.copytree(src, dst)
    return dst
