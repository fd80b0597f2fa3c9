"""The README's first command in its --quick form: every stage runs and leaves its outputs."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np


def test_demo_quick_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "mf360", "demo", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for stage in ("1/5", "2/5", "3/5", "4/5", "5/5"):
        assert f"== {stage}" in result.stdout
    # The table: masked MS-SSIM of the fusion model with every camera input, of the LiDAR-only
    # model trained beside it, and of both baselines, per split, values in [0, 1].
    assert (out / "run-lidar" / "checkpoint.pt").is_file()
    with open(out / "run" / "eval.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["metric"] == "ms_ssim_masked"]
    scored = {(r["input"], r["split"]): float(r["value"]) for r in rows}
    for name in ("camera", "camera_shuffled", "lidar_only", "copy_baseline", "interp_baseline"):
        for split in ("train", "test"):
            assert 0.0 < scored[(name, split)] <= 1.0, (name, split)
    assert "lidar_only" in result.stdout and "interp_baseline" in result.stdout
    pngs = sorted((out / "png").glob("*.png"))
    assert any("recon" in p.name for p in pngs) and any("overview" in p.name for p in pngs)
    assert (out / "png" / "training_curves.png") in pngs
    for png in pngs:
        image = cv2.imread(str(png))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 300
        assert float(np.var(image)) > 10.0, png.name
    assert str(out / "png") in result.stdout
