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


def test_plot_of_reports_with_their_own_protocols_and_fractions(tmp_path: Path) -> None:
    import cv2

    meta = {"seeds": [0, 1, 2], "backbone": "fused", "splits": {"test": "test", "frames": {"test": 4}}}  # fmt: skip
    paths = []
    for k, gain in enumerate((0.05, 0.01)):
        report = _report({"scratch": 0.30, "MF360": 0.30 + gain})
        report["results"]["linear"] = {
            f: {"scratch": {"mean": 0.1, "std": 0.0, "per_seed": {}, "point": None}}
            for f in ("0.01", "0.1", "1.0")
        }
        report["meta"] = meta
        paths.append(tmp_path / f"s{k}.json")
        paths[-1].write_text(json.dumps(report))
    png = tmp_path / "plot.png"
    done = _run(*paths, "--plot", png, "--spread", "pre-training seeds 0, 1")
    assert done.returncode == 0, done.stderr
    image = cv2.imread(str(png))
    assert image is not None and image.shape[1] > image.shape[0]  # two panels side by side
    # The summary the plot draws: mean and sample std over the reports' means.
    sys.path.insert(0, str(TOOL.parent))
    from compare_seeds import summary_report

    cell = summary_report([json.loads(p.read_text()) for p in paths], "pixel")["results"]
    assert abs(cell["finetune"]["0.1"]["MF360"]["mean"] - 0.33) < 1e-12
    assert abs(cell["finetune"]["0.1"]["MF360"]["std"] - 0.02 * 2**0.5) < 1e-12
    assert list(cell["linear"]) == ["0.01", "0.1", "1.0"]
    point = _run(*paths, "--plot", png, "--level", "point")
    assert point.returncode == 2 and "--plot draws pixel mIoU" in point.stderr
