"""The README's first command in its --quick form: every stage runs and leaves its outputs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from mf360.train.eval.inputs import INPUTS


def test_demo_quick_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "mf360", "demo", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    for stage in range(1, 7):
        assert f"== {stage}/6" in result.stdout
    assert "fusion none" in result.stdout  # the LiDAR-only model trained with the same settings
    # Split by street: train, val and test hold different sequences.
    options = json.loads((out / "shards" / "manifest.json").read_text())["options"]
    assert options["split"] == "sequences"
    streets = [set(options[f"{s}_sequences"]) for s in ("train", "val", "test")]
    assert all(streets) and not (streets[0] & streets[1] or streets[0] & streets[2])
    # One training seed's table: every input and baseline on the test split, three mask seeds.
    with open(out / "runs" / "seed-0" / "eval" / "eval.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["metric"] == "ms_ssim_masked"]
    assert {r["input"] for r in rows} == set(INPUTS)
    assert {r["split"] for r in rows} == {"test"}
    for row in rows:
        assert 0.0 < float(row["value"]) <= 1.0 and row["seeds"] == "3", row
    # The combined report: means over training seeds (one here) and one value per seed.
    report = json.loads((out / "eval.json").read_text())
    seed0 = json.loads((out / "runs" / "seed-0" / "eval" / "eval.json").read_text())
    assert report["training_seeds"] == [0]
    for name in INPUTS:
        per = report["per_training_seed"]["test"][name]["range_mae_masked_m"]
        assert per == [seed0["results"]["test"][name]["range_mae_masked_m"]]
        assert report["results"]["test"][name]["range_mae_masked_m"] == per[0]
    table = result.stdout[result.stdout.index("headline") - 3000 :]
    for name in INPUTS:
        assert f"| {name} |" in table
    assert "camera_shuffled" not in table.split("reliance")[0].split("headline")[1]
    assert "reliance" in table and "against interpolation" in table
    pngs = sorted((out / "png").glob("*.png"))
    assert any("compare" in p.name for p in pngs) and any("overview" in p.name for p in pngs)
    assert (out / "png" / "training_curves.png") in pngs
    for png in pngs:
        image = cv2.imread(str(png))
        assert image is not None and image.shape[0] > 100 and image.shape[1] > 300
        assert float(np.var(image)) > 10.0, png.name
    assert str(out / "png") in result.stdout
