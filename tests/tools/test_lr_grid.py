"""tools/lr_grid.py: val and test of every lr of the grid, the means checked by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

TOOL = Path(__file__).resolve().parents[2] / "tools" / "lr_grid.py"


def test_every_lr_is_listed_with_its_means_and_vals_choice(tmp_path: Path) -> None:
    cmp = tmp_path / "cmp-s0"
    grid = [0.01, 0.03]
    cell = {"grid": grid, "chosen": 0.03, "val_pixel_miou": [0.2, 0.3]}
    report = {"lr_selection": {"finetune": {"0.1": {"MF360 (token)": cell}}}}
    cmp.mkdir()
    (cmp / "finetune_compare.json").write_text(json.dumps(report))
    runs = cmp / "runs" / "finetune" / "0.1" / "mf360-token"  # the folder init_slug names
    runs.mkdir(parents=True)
    scores = {0.01: [(0.2, 0.40), (0.2, 0.30)], 0.03: [(0.3, 0.10), (0.3, 0.20)]}
    for lr, per_seed in scores.items():
        for seed, (val, test) in enumerate(per_seed):
            run = {"val_pixel_miou": val, "test": {"pixel": {"miou": test}}}
            (runs / f"seed{seed}-lr{lr:g}.json").write_text(json.dumps(run))
    done = subprocess.run(
        [sys.executable, str(TOOL), str(cmp)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "| cmp-s0 | MF360 (token) | 0.01 | 2 | 0.200 | 0.350 |" in lines
    assert "| cmp-s0 | MF360 (token) | 0.03 (val's choice) | 2 | 0.300 | 0.150 |" in lines
    missing = subprocess.run(
        [sys.executable, str(TOOL), str(cmp), "--fraction", "1"], capture_output=True, text=True
    )
    assert missing.returncode == 1 and missing.stderr.startswith(f"error: {cmp}: no finetune / 1")
