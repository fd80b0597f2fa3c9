"""The CLI validates before it works: wrong choices, devices, split names and commands are usage
errors (exit 2) with a message naming what is valid, never a traceback."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner, Result
from fakeshards import make_dataset

from mf360.cli import COMMANDS, main
from mf360.model.presets import PRESETS
from mf360.shards.convert import ConvertConfig, ConvertOptionError

SEQ = "2013_05_28_drive_{:04d}_sync"
DOCS = Path(__file__).resolve().parents[1] / "docs"


def _usage_error(result: Result) -> str:
    """The one-line message of a usage error; fails on another exit code or a traceback."""
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit)  # click's exit, not an escaped exception
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.startswith("Error: ")]
    assert len(lines) == 1, result.output
    return lines[0]


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    make_dataset(out, {"train": 4, "val": 0}, width=128, camera_size=(32, 128), rows_per_shard=4)
    return out


@pytest.fixture()
def fake_root(tmp_path: Path) -> Path:
    """A folder that lists sequences 0000 and 0002 (all the pre-checks of `convert` read)."""
    for number in (0, 2):
        (tmp_path / "root" / "data_3d_raw" / SEQ.format(number)).mkdir(parents=True)
    (tmp_path / "root" / "calibration").mkdir()
    return tmp_path / "root"


def test_unknown_preset_lists_the_registry_and_the_closest(shards: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["train", str(shards), "--out", str(tmp_path / "r"), "--preset", "tinyy"])  # fmt: skip
    message = _usage_error(result)
    assert "'--preset'" in message and "'tinyy'" in message
    listed = re.search(r"choose from (.*?)\.", message).group(1).split(", ")
    assert listed == list(PRESETS)
    assert message.endswith("Did you mean 'tiny'?")
    assert not (tmp_path / "r").exists()


def _commands_with_device() -> list[str]:
    found = []
    for name in COMMANDS:
        command = main.get_command(None, name)  # type: ignore[arg-type]
        if any(p.name == "device" for p in command.params):
            found.append(name)
    return found


def test_device_commands_are_the_model_commands() -> None:
    assert set(_commands_with_device()) >= {"train", "evaluate", "visualize", "export-points"}


@pytest.mark.parametrize("command", _commands_with_device())
@pytest.mark.parametrize(
    ("device", "what"), [("cuda", "no CUDA device"), ("mps", "no Apple MPS device")]
)
def test_absent_device_is_a_usage_error(
    command: str, device: str, what: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Pretend neither exists, so the test means the same on a GPU machine or a Mac.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    # --device first: it is checked before the arguments (here left out) would be.
    message = _usage_error(CliRunner().invoke(main, [command, "--device", device]))
    assert "'--device'" in message and f"'{device}'" in message and what in message


def test_cpu_and_auto_devices_are_accepted_without_torch_at_parse_time() -> None:
    from mf360.cli.options import missing_device

    assert missing_device("cpu") is None and missing_device("auto") is None
    # On this machine as it is: cuda is refused exactly when torch sees none.
    assert (missing_device("cuda") is None) == torch.cuda.is_available()


def test_mistyped_command_gets_did_you_mean() -> None:
    message = _usage_error(CliRunner().invoke(main, ["convrt"]))
    assert message == "Error: No such command 'convrt'. Did you mean 'convert'?"
    assert _usage_error(CliRunner().invoke(main, ["qqqq"])) == "Error: No such command 'qqqq'."


def test_group_help_documents_exit_codes_and_imports_no_torch() -> None:
    code = (
        "import sys\nfrom mf360.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip().endswith("NO-TORCH")
    assert re.search(r"Exit codes: 0 done; 1 runtime error .*; 2 usage error", done.stdout)


def test_runtime_error_exits_1(tmp_path: Path) -> None:
    # A folder without a manifest is a runtime error (bad data), not a usage error.
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(main, ["train", str(tmp_path / "empty"), "--out", str(tmp_path / "r")])  # fmt: skip
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "manifest" in result.output


def test_unknown_val_split_names_the_manifests_splits(shards: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["train", str(shards), "--out", str(tmp_path / "r"), "--val-split", "vall"])  # fmt: skip
    message = _usage_error(result)
    assert "'--val-split'" in message and "no split 'vall'" in message
    assert message.endswith("have train, val")
    assert not (tmp_path / "r").exists()


def test_empty_val_split_warns_on_stderr(shards: Path, tmp_path: Path) -> None:
    args = ["train", str(shards), "--out", str(tmp_path / "r"), "--max-steps", "1", "--batch-size", "2", "--epochs", "1", "--device", "cpu", "--num-workers", "0", "--no-tensorboard"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "WARNING" in result.stderr and "split 'val' has no frames" in result.stderr
    assert "not validated" in result.stderr
    # Asked for no validation: no warning.
    quiet = CliRunner().invoke(main, [*args, "--overwrite", "--val-split", ""])
    assert quiet.exit_code == 0, quiet.output
    assert "WARNING" not in quiet.stderr


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (
            ["--split", "sequences", "--train", "0", "--val", "0"],
            f"Error: sequence {SEQ.format(0)} is in both --train and --val; a sequence belongs to one split",
        ),
        (
            ["--split", "sequences", "--train", "0", "--val", "9"],
            f"Error: --val: no sequence {SEQ.format(9)} in the root; it has {SEQ.format(0)}, {SEQ.format(2)}",
        ),
        (
            ["--sequences", "0,5"],
            f"Error: --sequences: no sequence {SEQ.format(5)} in the root; it has {SEQ.format(0)}, {SEQ.format(2)}",
        ),
        (
            ["--split", "paper", "--train", "0"],
            "Error: --train applies only to --split sequences (with --split paper it would be ignored)",
        ),
        (["--test", "2"], "Error: --test applies only to --split sequences (with --split paper it would be ignored)"),
        (["--split", "sequences"], "Error: --split sequences needs at least one of --train, --val, --test"),
    ],
)  # fmt: skip
def test_convert_split_options_are_checked_before_work(
    fake_root: Path, tmp_path: Path, options: list[str], expected: str
) -> None:
    result = CliRunner().invoke(main, ["convert", str(fake_root), str(tmp_path / "out"), *options])
    assert _usage_error(result) == expected
    assert not (tmp_path / "out").exists()


def test_convert_config_checks_the_same_in_its_own_names(tmp_path: Path) -> None:
    with pytest.raises(
        ConvertOptionError, match=r"^train_sequences applies only to split=sequences"
    ):
        ConvertConfig(root=tmp_path, out_dir=tmp_path / "o", train_sequences=(SEQ.format(0),))
    with pytest.raises(ConvertOptionError, match="in both train_sequences and test_sequences"):
        ConvertConfig(root=tmp_path, out_dir=tmp_path / "o", split="sequences", train_sequences=("a",), test_sequences=("a",))  # fmt: skip
    with pytest.raises(ConvertOptionError, match="is not one of: paper, official, sequences"):
        ConvertConfig(root=tmp_path, out_dir=tmp_path / "o", split="random")
    ok = ConvertConfig(root=tmp_path, out_dir=tmp_path / "o", split="sequences", val_sequences=("a",))  # fmt: skip
    assert ok.split_lists() == {
        "train_sequences": (),
        "val_sequences": ("a",),
        "test_sequences": (),
    }


def test_docs_cli_lists_every_command_and_the_exit_codes() -> None:
    text = (DOCS / "cli.md").read_text()
    for name in COMMANDS:
        assert f"`mf360 {name}" in text, name
    for code in ("0", "1", "2"):
        assert re.search(rf"^\| *{code} *\|", text, re.MULTILINE), code


@pytest.mark.parametrize(
    "command",
    [
        ["visualize", "{shards}", "--out", "{tmp}/png", "--split", "vall"],
        ["export-points", "{shards}", "--split", "vall", "--index", "0", "--out", "{tmp}/f.ply"],
        ["evaluate", "{tmp}/checkpoint.pt", "{shards}", "--split", "vall", "--device", "cpu"],
    ],
)
def test_unknown_split_of_reading_commands_is_a_usage_error(
    shards: Path, tmp_path: Path, command: list[str]
) -> None:
    (tmp_path / "checkpoint.pt").write_bytes(b"not read: the split is checked first")
    args = [a.format(shards=shards, tmp=tmp_path) for a in command]
    message = _usage_error(CliRunner().invoke(main, args))
    assert "'--split'" in message and message.endswith("no split 'vall'; have train, val")
    assert not (tmp_path / "png").exists() and not (tmp_path / "f.ply").exists()


def test_library_refuses_an_unknown_val_split(shards: Path, tmp_path: Path) -> None:
    from mf360.shards.manifest import ManifestError
    from mf360.train.config import TrainConfig
    from mf360.train.distributed import DistContext
    from mf360.train.loop import train

    config = TrainConfig(shards_dir=str(shards), out_dir=str(tmp_path / "r"), val_split="vall", device="cpu", num_workers=0, max_steps=1, batch_size=2)  # fmt: skip
    with pytest.raises(ManifestError, match="no split 'vall'; have train, val"):
        train(config, DistContext())
