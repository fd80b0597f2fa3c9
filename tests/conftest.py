"""Shared fixtures. Real KITTI-360 samples live in ../shared/kitti360-real beside the repository."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = Path(os.environ.get("MF360_REAL_DIR", REPO.parent / "shared" / "kitti360-real"))


@pytest.fixture(scope="session")
def real_dir() -> Path:
    """The folder of real KITTI-360 calibration and samples; skips the test when it is absent."""
    if not (REAL_DIR / "calibration").is_dir():
        pytest.skip(
            f"real KITTI-360 samples not found at {REAL_DIR} (set MF360_REAL_DIR to point elsewhere)"
        )
    return REAL_DIR
