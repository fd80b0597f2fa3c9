"""tools/compare_seeds.py: reports of several pre-training seeds in one table, checked by hand."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TOOL = REPO / "tools" / "compare_seeds.py"


def _report(means: dict[str, float]) -> dict:
    cell = {
        name: {"mean": m, "std": 0.01, "per_seed": {}, "point": None} for name, m in means.items()
    }
    return {"results": {"finetune": {"0.1": cell}}}


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True, timeout=60
    )


def test_means_spreads_and_gains_over_the_baseline(tmp_path: Path) -> None:
    runs = [{"scratch": 0.30, "MF360": 0.35}, {"scratch": 0.30, "MF360": 0.31}]
    paths = []
    for k, means in enumerate(runs):
        (tmp_path / f"s{k}").mkdir()
        (tmp_path / f"s{k}" / "finetune_compare.json").write_text(json.dumps(_report(means)))
        paths.append(tmp_path / f"s{k}")
    done = _run(*paths, "--baseline", "scratch")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    # mean 0.33, sample std of (0.35, 0.31) = 0.02 * sqrt(2) = 0.028
    assert "| MF360 | 0.330 ± 0.028 (0.350 / 0.310) |" in lines
    assert "| scratch | 0.300 ± 0.000 (0.300 / 0.300) |" in lines
    assert "| MF360 | 3.0 ± 2.8 (5.0 / 1.0) |" in lines  # gains in points


def test_reports_that_differ_are_refused_in_one_line(tmp_path: Path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_report({"scratch": 0.3})))
    b.write_text(json.dumps(_report({"other": 0.3})))
    done = _run(a, b)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip() == "error: the reports differ in protocols, label fractions or inits"
    missing = _run(tmp_path / "nope")
    assert missing.returncode == 1 and missing.stderr.startswith(f"error: {tmp_path / 'nope'}")
