"""tools/gpu_check.py: the prepared GPU run, checked here at toy size on the CPU.

The smoke run goes through every stage with open3d and isal made unimportable (the GPU machine
has neither), so every path the GPU run needs is shown to import and run without them.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
TOOL = REPO / "tools" / "gpu_check.py"
sys.path.insert(0, str(REPO / "tools"))

import gpu_check  # noqa: E402

# A sitecustomize that makes `import open3d` / `import isal` fail in every process started with
# it on PYTHONPATH, as on a machine where they are not installed.
BLOCKER = """
import sys

class _Blocked:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("open3d", "isal"):
            raise ImportError(f"{name} is blocked for this test")
        return None

sys.meta_path.insert(0, _Blocked())
"""


def _env(tmp_path: Path, **extra: str) -> dict[str, str]:
    shim = tmp_path / "shim"
    shim.mkdir(exist_ok=True)
    (shim / "sitecustomize.py").write_text(BLOCKER)
    path = [str(shim), str(REPO), *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]  # fmt: skip
    return {**os.environ, "PYTHONPATH": os.pathsep.join(path), **extra}


def test_blocker_really_blocks(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-c", "import open3d"], env=_env(tmp_path), capture_output=True, text=True
    )
    assert out.returncode != 0 and "blocked for this test" in out.stderr


def test_training_seed_summary_and_headline_against_hand_computed_values() -> None:
    per_seed = {
        0: {
            "test": {
                "camera": {"range_mae_masked_m": 1.0},
                "lidar_only": {"range_mae_masked_m": 2.0},
                "interp_baseline": {"range_mae_masked_m": 1.5},
            }
        },
        1: {
            "test": {
                "camera": {"range_mae_masked_m": 1.2},
                "lidar_only": {"range_mae_masked_m": 2.4},
                "interp_baseline": {"range_mae_masked_m": 1.5},
            }
        },
    }
    summary = gpu_check.training_seed_summary(per_seed)
    assert summary["training_seeds"] == [0, 1]
    assert summary["per_training_seed"]["test"]["camera"]["range_mae_masked_m"] == [1.0, 1.2]
    assert summary["mean"]["test"]["camera"]["range_mae_masked_m"] == pytest.approx(1.1)
    # sample std (ddof 1) of (1.0, 1.2) = 0.2 / sqrt(2)
    assert summary["std"]["test"]["camera"]["range_mae_masked_m"] == pytest.approx(
        0.2 / math.sqrt(2)
    )
    head = gpu_check.headline(summary)["test"]
    assert head["fusion_over_lidar_only"] == pytest.approx(1.1 / 2.2)
    # differences -1.0 and -1.2: mean -1.1, std 0.1414; |-1.1| > 2 * 0.1414, so the gain counts
    assert head["fusion_minus_lidar_only_m"] == pytest.approx(-1.1)
    assert head["fusion_gain_counts"] is True
    assert head["fusion_beats_interp"] is True and head["lidar_only_beats_interp"] is False


def test_a_hung_stage_is_killed_and_the_next_one_still_runs(tmp_path: Path) -> None:
    out = tmp_path / "out"
    t0 = time.monotonic()
    proc = subprocess.run(
        [
            sys.executable,
            str(TOOL),
            "--cpu-smoke",
            "--out",
            str(out),
            "--work",
            str(tmp_path / "w"),
            "--stages",
            "bf16_paper,throughput",
            "--time-scale",
            "0.5",
        ],
        env=_env(tmp_path, MF360_GPU_CHECK_HANG="bf16_paper"),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    report = json.loads((out / "gpu_check.json").read_text())
    hung = report["stages"]["bf16_paper"]
    # The cap of bf16_paper is 40 s x 0.5; the stage slept for an hour.
    assert hung["status"] == "timeout" and hung["timeout_s"] <= 20.0
    assert hung["wall_s"] < 30.0
    assert report["stages"]["throughput"]["status"] in ("pass", "timeout"), report["stages"]
    assert "throughput" in report["stages"] and "finished" in report
    assert proc.returncode == 1  # not every stage passed
    assert time.monotonic() - t0 < 250


@pytest.mark.slow
def test_cpu_smoke_runs_every_stage_without_open3d_and_isal(tmp_path: Path) -> None:
    out = tmp_path / "out"
    # --time-scale 4: a CI machine shared with other jobs; the JSON keeps the wall times.
    proc = subprocess.run(
        [
            sys.executable,
            str(TOOL),
            "--cpu-smoke",
            "--out",
            str(out),
            "--work",
            str(tmp_path / "work"),
            "--time-scale",
            "4",
        ],
        env=_env(tmp_path, MF360_RAYCAST="auto"),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=1500,
    )
    report = json.loads((out / "gpu_check.json").read_text())
    stages = report["stages"]
    assert set(stages) == {*gpu_check.STAGES, gpu_check.BACKGROUND}
    failed = {k: (v["status"], v.get("error")) for k, v in stages.items() if v["status"] != "pass"}
    assert not failed, f"{failed}\n{proc.stdout[-3000:]}"
    assert proc.returncode == 0
    assert stages["env"]["modules"]["open3d"] is None and stages["env"]["modules"]["isal"] is None

    # The synthetic worlds were ray cast by the BVH (no open3d) and converted.
    assert stages["world"]["frames"] == 18 and stages["world"]["splits_256"]["test"] > 0
    # Resumed after a SIGKILL part-way, bit for bit the uninterrupted run.
    ddp = stages["ddp_resume"]
    assert 0 < ddp["killed_at_step"] < gpu_check.SMOKE.ddp_steps
    assert ddp["resumed_vs_straight"]["weights_identical"] is True
    assert ddp["process_group"] == {**ddp["process_group"], "backend": "gloo", "grads_equal": True}
    # Every evaluation input scored, by the CLI and by the experiment.
    from mf360.train.eval.inputs import INPUTS

    assert set(stages["cuda_cli"]["evaluate_inputs"]) == set(INPUTS)
    results = stages["experiment"]["results"]
    assert results["training_seeds"] == list(gpu_check.SMOKE.seeds)
    for name in INPUTS:
        values = results["per_training_seed"]["test"][name]["range_mae_masked_m"]
        assert len(values) == 2 and all(v > 0 for v in values)
    table = (out / "experiment" / "table.md").read_text()
    assert all(f"`{name}`" in table for name in INPUTS)
    assert (out / "experiment" / "eval-seed1.json").is_file()
    # Figures of the throughput and compile stages are there and positive.
    tiny = stages["throughput"]["presets"]["tiny"]
    assert tiny["fits_batch"] >= 1 and tiny["gflop_per_sample"] > 0
    assert stages["loader"]["presets"]["tiny"]["real_samples_per_s"] > 0
    assert stages["compile"]["compiled"]["losses"] and stages["compile"]["compile_s"] is not None
    assert (out / "gpu_check.log").stat().st_size > 0
