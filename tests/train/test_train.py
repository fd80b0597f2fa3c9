"""Training loop: metrics and checkpoints, determinism, kill-and-resume, refusals, 2-process DDP."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from click.testing import CliRunner
from helpers.fakeshards import make_dataset
from helpers.procs import free_port, run_ranks

from mf360.cli import main
from mf360.train.checkpoint import CheckpointError, load_checkpoint
from mf360.train.config import TrainConfig
from mf360.train.distributed import DistContext
from mf360.train.loop import TrainError, TrainHooks, lr_factor, train

REPO = Path(__file__).resolve().parents[2]
STEPS_PER_EPOCH = 8  # 16 train rows, batch 2


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    make_dataset(
        out,
        {"train": 16, "val": 4},
        width=128,
        camera_size=(32, 128),
        rows_per_shard=8,
        row_group_size=2,
    )
    return out


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    # The subprocesses below run with --threads 1; in-process runs must match them bit for bit.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _config(data_dir: Path, out: Path, **kw: Any) -> TrainConfig:
    base: dict[str, Any] = {
        "epochs": 2,
        "batch_size": 2,
        "device": "cpu",
        "num_workers": 0,
        "val_max_batches": 1,
        "seed": 3,
    }
    base.update(kw)
    return TrainConfig(shards_dir=str(data_dir), out_dir=str(out), **base)


def _equal_states(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_lr_schedule_is_warmup_then_cosine() -> None:
    assert lr_factor(0, 100, 10, 0.0) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10, 0.0) == pytest.approx(1.0)
    assert lr_factor(10, 100, 10, 0.0) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, 0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi * 45 / 90)))
    assert lr_factor(100, 100, 10, 0.2) == pytest.approx(0.2)
    assert lr_factor(500, 100, 0, 0.0) == pytest.approx(0.0)


def test_run_writes_metrics_config_and_a_weights_only_checkpoint(
    data_dir: Path, tmp_path: Path
) -> None:
    result = train(_config(data_dir, tmp_path / "run"))
    run = tmp_path / "run"
    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
        header = list(rows[0])
    assert header[:7] == [
        "epoch",
        "step",
        "train_loss",
        "val_loss",
        "ssim_full_input",
        "ssim_no_cam",
        "lr",
    ]
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert [int(r["step"]) for r in rows] == [STEPS_PER_EPOCH, 2 * STEPS_PER_EPOCH]
    # Cosine over 16 steps from 1e-4: after 8 steps half-way, after 16 at the floor 0.
    assert float(rows[0]["lr"]) == pytest.approx(
        1e-4 * 0.5 * (1 + math.cos(math.pi * 8 / 16)), rel=1e-4
    )
    assert float(rows[1]["lr"]) == pytest.approx(0.0, abs=1e-12)
    for r in rows:
        for key in ("train_loss", "val_loss", "ssim_full_input", "ssim_no_cam"):
            assert math.isfinite(float(r[key]))
        assert 0.0 <= float(r["ssim_no_cam"]) <= 1.0
    config = json.loads((run / "config.json").read_text())
    assert config["model"]["lidar_size"] == [64, 128] and config["model"]["camera_size"] == [
        32,
        128,
    ]

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    assert state["step"] == 16 and state["epoch"] == 2 and state["batches_in_epoch"] == 0
    assert state["preset"] == "tiny" and state["rng_torch"].dtype == torch.uint8
    assert _equal_states(state["model"], result.model.state_dict())
    assert len(state["history"]) == 2


def test_same_seed_same_weights_other_seed_differs(data_dir: Path, tmp_path: Path) -> None:
    a = train(_config(data_dir, tmp_path / "a", max_steps=3, val_split=None)).model.state_dict()
    b = train(_config(data_dir, tmp_path / "b", max_steps=3, val_split=None)).model.state_dict()
    c = train(
        _config(data_dir, tmp_path / "c", max_steps=3, val_split=None, seed=4)
    ).model.state_dict()
    assert _equal_states(a, b)
    assert not _equal_states(a, c)


def test_killed_run_resumes_to_the_same_weights(data_dir: Path, tmp_path: Path) -> None:
    killed, straight = tmp_path / "killed", tmp_path / "straight"
    cmd = [
        sys.executable, "-m", "mf360", "train", str(data_dir), "--out", str(killed), "--epochs", "2",
        "--batch-size", "2", "--device", "cpu", "--num-workers", "2", "--checkpoint-every", "3",
        "--threads", "1", "--val-max-batches", "1", "--seed", "3", "--no-tensorboard",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 240
        while not (killed / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.01)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    interrupted_at = load_checkpoint(killed)["step"]
    assert 0 < interrupted_at < 2 * STEPS_PER_EPOCH, "the run must be killed part-way"

    resumed = train(_config(data_dir, killed, num_workers=2, checkpoint_every=3, resume=True))
    reference = train(_config(data_dir, straight, num_workers=2, checkpoint_every=3))
    assert resumed.step == reference.step == 2 * STEPS_PER_EPOCH
    assert _equal_states(resumed.model.state_dict(), reference.model.state_dict())
    assert [r["train_loss"] for r in resumed.history] == [
        r["train_loss"] for r in reference.history
    ]


def test_refusals(data_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(_config(data_dir, run, max_steps=1, val_split=None))
    with pytest.raises(TrainError, match="already holds a checkpoint"):
        train(_config(data_dir, run, max_steps=1, val_split=None))
    with pytest.raises(CheckpointError, match="preset 'tiny', this run asks for 'small'"):
        train(_config(data_dir, run, preset="small", resume=True))
    with pytest.raises(CheckpointError, match="fusion"):
        train(_config(data_dir, run, fusion="cls", resume=True))
    with pytest.raises(CheckpointError, match="batch_size"):
        train(_config(data_dir, run, batch_size=4, resume=True))
    # The restored optimiser and scheduler would not follow a new schedule.
    with pytest.raises(CheckpointError, match=r"lr: 0\.0001 -> 0\.002"):
        train(_config(data_dir, run, max_steps=1, val_split=None, lr=2e-3, resume=True))
    with pytest.raises(TrainError, match="nothing to resume"):
        train(_config(data_dir, tmp_path / "empty", resume=True))

    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["schema_version"] = 99
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(CheckpointError, match=r"reads schema 2, old\.pt has 99\), then retrain"):
        load_checkpoint(tmp_path / "old.pt")

    torch.save(
        {"format": "mf360.train", "payload": TrainHooks()}, tmp_path / "evil.pt"
    )  # an arbitrary object
    with pytest.raises(CheckpointError, match="weights-only"):
        load_checkpoint(tmp_path / "evil.pt")


def test_help_lists_the_commands() -> None:
    result = CliRunner().invoke(main, ["--help"])
    assert result.exit_code == 0
    assert "train" in result.output and "evaluate" in result.output
    result = CliRunner().invoke(main, ["train", "--help"])
    assert result.exit_code == 0 and "--resume" in result.output and "--fusion" in result.output


# -- DDP with gloo on CPU ---------------------------------------------------------------------


class _Record(TrainHooks):
    def __init__(self) -> None:
        self.ids: list[list[int]] = []

    def on_batch(self, step: int, batch: dict[str, Any]) -> None:
        self.ids.append(batch["sample_id"].tolist())


def _ddp_worker(rank: int, port: int, data_dir: str, out: str) -> None:
    torch.set_num_threads(1)
    hooks = _Record()
    config = TrainConfig(
        shards_dir=data_dir,
        out_dir=out + "/run",
        epochs=2,
        max_steps=6,
        batch_size=2,
        device="cpu",
        num_workers=1,
        val_split=None,
        seed=1,
    )
    result = train(config, DistContext(rank, 2, rank), hooks, init_method=f"tcp://127.0.0.1:{port}")
    torch.save(result.model.state_dict(), f"{out}/rank{rank}.pt")
    Path(f"{out}/rank{rank}.json").write_text(json.dumps(hooks.ids))


def test_two_process_ddp_sees_disjoint_data_and_ends_with_identical_weights(
    data_dir: Path, tmp_path: Path
) -> None:
    run_ranks(_ddp_worker, (free_port(), str(data_dir), str(tmp_path)))
    ids = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in range(2)]
    assert (
        len(ids[0]) == len(ids[1]) == 6
    )  # 4 steps of epoch 1 (16 rows / 2 ranks / batch 2), 2 of epoch 2
    for epoch_batches in (slice(0, 4), slice(4, 6)):
        seen = [{i for b in ids[r][epoch_batches] for i in b} for r in range(2)]
        assert not seen[0] & seen[1], "ranks must see disjoint samples within an epoch"
    w0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    w1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert _equal_states(w0, w1)
    assert load_checkpoint(tmp_path / "run")["step"] == 6
    assert load_checkpoint(tmp_path / "run")["world_size"] == 2
