"""One option-layering module for `mf360 train` and `mf360 finetune`: each option comes from the
last layer that sets it (default < stored run < --config FILE < command line), against values
written here; the run itself is replaced by a stub that records what it was given."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result
from helpers.fakeshards import make_dataset

from mf360.cli import main


class _Stop(Exception):
    """Raised by the stubbed run: the options were layered, nothing is trained."""


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    make_dataset(out, {"train": 4, "val": 0}, width=128, camera_size=(32, 128), rows_per_shard=4)
    return out


def _write(path: Path, data: dict[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data), encoding="utf-8")
    return path


# -- mf360 train ---------------------------------------------------------------------------


@pytest.fixture()
def train_config(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """The TrainConfig `mf360 train` would train with (the loop stubbed)."""
    seen: dict[str, Any] = {}

    def stub(config: Any, ctx: Any, hooks: Any) -> None:
        seen["config"] = config
        raise _Stop

    monkeypatch.setattr("mf360.train.loop.train", stub)
    return seen


def _train(*args: str) -> Result:
    result = CliRunner().invoke(main, ["train", *args, "--no-tensorboard", "-q"])
    assert isinstance(result.exception, _Stop), result.output
    return result


def test_train_default_then_config_file_then_command_line(
    shards: Path, tmp_path: Path, train_config: dict[str, Any]
) -> None:
    config = _write(tmp_path / "c.json", {"lr": 2e-4, "seed": 7})
    _train(str(shards), "--out", str(tmp_path / "r"), "--config", str(config), "--lr", "3e-4")
    got = train_config["config"]
    assert got.lr == 3e-4  # command line over file
    assert got.seed == 7  # file over default
    assert got.batch_size == 8 and got.log_every == 10  # TrainConfig's defaults
    assert got.shards_dir == str(shards.absolute())


def test_train_resume_stored_run_then_config_file_then_command_line(
    shards: Path, tmp_path: Path, train_config: dict[str, Any]
) -> None:
    run = tmp_path / "run"
    stored = {"shards_dir": str(shards), "out_dir": str(run), "lr": 2e-4, "log_every": 2}
    _write(run / "config.json", {"train": {**stored, "val_max_batches": 4, "checkpoint_every": 9}})
    config = _write(tmp_path / "c.json", {"log_every": 3, "val_max_batches": 6})
    _train("--out", str(run), "--resume", "--config", str(config), "--log-every", "5")
    got = train_config["config"]
    assert got.log_every == 5  # stored 2, file 3, command line 5
    assert got.val_max_batches == 6  # stored 4, file 6
    assert got.lr == 2e-4 and got.checkpoint_every == 9  # stored only
    assert got.seed == 0  # set by no layer: the default
    assert got.shards_dir == str(shards)  # SHARDS_DIR from the stored run


# -- mf360 finetune ------------------------------------------------------------------------


@pytest.fixture()
def finetune_options(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """The options `mf360 finetune` would run with, and what it would store (run stubbed)."""
    seen: dict[str, Any] = {}

    def stub(**options: Any) -> None:
        seen.update(options)
        raise _Stop

    monkeypatch.setattr("mf360.cli.finetune._finetune", stub)
    return seen


def _finetune(*args: str) -> Result:
    return CliRunner().invoke(main, ["finetune", *args])


def test_finetune_default_then_config_file_then_command_line(
    tmp_path: Path, finetune_options: dict[str, Any]
) -> None:
    data = tmp_path / "data"
    data.mkdir()
    config = _write(tmp_path / "c.json", {"lr": 1e-3, "epochs": 3, "label_fraction": 0.5})
    result = _finetune(
        str(data), "--out", str(tmp_path / "r"), "--init", "scratch",
        "--config", str(config), "--lr", "2e-3",
    )  # fmt: skip
    assert isinstance(result.exception, _Stop), result.output
    got = finetune_options
    assert got["lr"] == 2e-3  # command line over file
    assert got["epochs"] == 3 and got["label_fraction"] == 0.5  # file over default
    assert got["batch_size"] == 8 and got["head"] == "conv"  # the click defaults
    # What RUN_DIR/config.json's "options" would hold: every option, JSON form, no actions.
    stored = got["run_options"]
    assert stored["lr"] == 2e-3 and stored["epochs"] == 3 and stored["batch_size"] == 8
    assert stored["shards_dir"] == str(data.absolute())
    assert not {"resume", "overwrite", "config_file"} & set(stored)


def test_finetune_resume_stored_run_then_config_file_then_command_line(
    tmp_path: Path, finetune_options: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    data, ckpt, run = tmp_path / "data", tmp_path / "ckpt", tmp_path / "run"
    data.mkdir()
    ckpt.mkdir()
    stored = {"shards_dir": str(data), "init": str(ckpt), "lr": 1e-3, "log_every": 2, "threads": 2}
    _write(run / "config.json", {"options": {**stored, "checkpoint_every": 4}})
    config = _write(tmp_path / "c.json", {"log_every": 3, "checkpoint_every": 6})
    base = ("--out", str(run), "--resume", "--config", str(config))
    result = _finetune(*base, "--log-every", "5")
    assert isinstance(result.exception, _Stop), result.output
    got = finetune_options
    assert got["log_every"] == 5  # stored 2, file 3, command line 5
    assert got["checkpoint_every"] == 6  # stored 4, file 6
    assert got["lr"] == 1e-3 and got["threads"] == 2  # stored only
    assert got["epochs"] == 10  # set by no layer: the default
    assert got["shards_dir"] == data and got["init"] == str(ckpt)
    # A relative path to the stored init is the same init (ResumeRules.paths) ...
    monkeypatch.chdir(tmp_path)
    result = _finetune(*base, "--init", "ckpt")
    assert isinstance(result.exception, _Stop), result.output
    # ... a fixed option with another value is refused, naming the option and both values.
    result = _finetune(*base, "--lr", "2e-3", "--epochs", "10")
    assert result.exit_code == 2, result.output
    assert result.output.splitlines()[-1] == (
        f"Error: {run / 'config.json'}: a resumed run keeps the options that fix what it "
        "computes; changed: --lr 0.002 (the run has 0.001). Start a new run with another --out "
        "to change them"
    )
