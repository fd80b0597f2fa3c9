"""The CLI validates before it works: wrong choices, devices, split names and commands are usage
errors (exit 2) with a message naming what is valid, never a traceback."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import click
import pytest
import torch
from click.testing import CliRunner, Result
from helpers.fakeshards import make_dataset

from mf360.cli import COMMANDS, main
from mf360.model.presets import PRESETS
from mf360.shards.convert import ConvertConfig, ConvertOptionError

SEQ = "2013_05_28_drive_{:04d}_sync"
DOCS = Path(__file__).resolve().parents[2] / "docs"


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
    result = CliRunner().invoke(
        main, ["convert", str(fake_root), "--out", str(tmp_path / "out"), *options]
    )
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


# -- run configurations: --resume reads config.json, --config FILE, --init-from --------------

# 4 train frames, batch 2: 2 steps per epoch.
SMOKE = ["--batch-size", "2", "--device", "cpu", "--workers", "0", "--val-split", "", "--no-tensorboard", "--quiet"]  # fmt: skip


def _train(*args: str) -> Result:
    return CliRunner().invoke(main, ["train", *args])


def _state(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)


@pytest.fixture(scope="module")
def finished_run(shards: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished 1-epoch run with non-default options (lr, seed, mask ratio, fusion)."""
    run = tmp_path_factory.mktemp("runs") / "done"
    result = _train(str(shards), "--out", str(run), "--epochs", "1", "--lr", "3e-4", "--seed", "5", "--mask-ratio", "0.25", "--fusion", "cls", *SMOKE)  # fmt: skip
    assert result.exit_code == 0, result.output
    return run


def _copy_run(run: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(run, tmp_path / "copy"))


def test_cli_defaults_are_train_config_defaults() -> None:
    # The CLI fills only what was given; TrainConfig's defaults do the rest, so they must agree.
    import dataclasses

    from mf360.cli.train_layers import _FIELD_OF, _field_value
    from mf360.train.config import TrainConfig

    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
    command = main.get_command(None, "train")  # type: ignore[arg-type]
    ctx = click.Context(command)
    checked = 0
    for param in command.params:
        field = _FIELD_OF.get(param.name, param.name)
        # get_default, not .default: click >= 8.5 leaves a flag's .default unset (a sentinel).
        default = param.get_default(ctx) if isinstance(param, click.Option) else None
        if default is not None and field in defaults:
            assert _field_value(param.name, default) == defaults[field], param.name
            checked += 1
    assert checked >= 20


def test_resume_reads_the_runs_options_and_extends_it(finished_run: Path, tmp_path: Path) -> None:
    run = _copy_run(finished_run, tmp_path)
    # No SHARDS_DIR, no options: all from run/config.json. --epochs 2 trains one more epoch.
    result = _train("--out", str(run), "--resume", "--epochs", "2", "--quiet", "--no-tensorboard")
    assert result.exit_code == 0, result.output
    assert "note: resuming with --epochs 2 instead of 1: the cosine learning-rate schedule is re-planned" in result.stderr  # fmt: skip
    state = _state(run)
    assert state["step"] == 4 and len(state["history"]) == 2  # 2 epochs of 4 frames / batch 2
    stored = json.loads((finished_run / "config.json").read_text())["train"]
    for key in ("lr", "seed", "mask_ratio", "fusion", "batch_size", "num_workers", "shards_dir"):
        assert state["train_config"][key] == stored[key], key
    assert state["train_config"]["lr"] == 3e-4 and state["train_config"]["fusion"] == "cls"


def test_resume_with_nothing_left_says_so(finished_run: Path, tmp_path: Path) -> None:
    run = _copy_run(finished_run, tmp_path)
    before = (run / "checkpoint.pt").read_bytes()
    # Options that change where and how it runs, not what it computes, are accepted.
    result = _train("--out", str(run), "--resume", "--threads", "1", "--device", "cpu", "--log-every", "1", "--val-max-batches", "1", "--no-tensorboard")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == (
        f"nothing to do: {run / 'checkpoint.pt'} is at step 2 of the 2 this run plans "
        "(--epochs 1); pass a larger --epochs or --max-steps to train on"
    )
    assert "nan" not in result.output
    assert (run / "checkpoint.pt").read_bytes() == before


@pytest.mark.parametrize(
    ("option", "value", "field", "stored"),
    [
        ("--preset", "small", "preset", "'tiny'"),
        ("--seed", "1", "seed", "5"),
        ("--batch-size", "4", "batch_size", "2"),
        ("--lr", "0.001", "lr", "0.0003"),
        ("--mask-ratio", "0.5", "mask_ratio", "0.25"),
        ("--fusion", "token", "fusion", "'cls'"),
        ("--workers", "1", "num_workers", "0"),
        ("--grad-clip", "0", "grad_clip", "1.0"),
    ],
)
def test_resume_refuses_an_option_that_changes_the_run(
    finished_run: Path, tmp_path: Path, option: str, value: str, field: str, stored: str
) -> None:
    run = _copy_run(finished_run, tmp_path)
    before = (run / "checkpoint.pt").read_bytes()
    message = _usage_error(_train("--out", str(run), "--resume", "--epochs", "2", option, value))
    given = {"0": "None", "0.001": "0.001"}.get(value, repr(value) if not value[0].isdigit() else value)  # fmt: skip
    assert message.startswith(
        f"Error: {option} {given} conflicts with the run ({field}={stored} in {run / 'config.json'})"
    ), message
    assert "start a new run with another --out to change it" in message
    assert (run / "checkpoint.pt").read_bytes() == before


def test_resume_names_every_conflict_and_those_of_a_config_file(
    finished_run: Path, tmp_path: Path
) -> None:
    run = _copy_run(finished_run, tmp_path)
    config = tmp_path / "other.json"
    config.write_text(json.dumps({"weight_decay": 0.1, "epochs": 3}))
    message = _usage_error(_train("--out", str(run), "--resume", "--config", str(config), "--seed", "9"))  # fmt: skip
    assert f"weight_decay in {config} 0.1 conflicts with the run (weight_decay=0.05 in" in message
    assert "--seed 9 conflicts with the run (seed=5 in" in message


def test_config_file_sets_options_and_the_command_line_wins(shards: Path, tmp_path: Path) -> None:
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"batch_size": 2, "lr": 3e-4, "max_steps": 1, "seed": 7, "num_workers": 0, "val_split": None, "device": "cpu"}))  # fmt: skip
    run = tmp_path / "r"
    result = _train(str(shards), "--out", str(run), "--config", str(config), "--seed", "8", "--quiet", "--no-tensorboard")  # fmt: skip
    assert result.exit_code == 0, result.output
    got = json.loads((run / "config.json").read_text())["train"]
    assert (got["batch_size"], got["lr"], got["max_steps"], got["seed"]) == (2, 3e-4, 1, 8)
    # A run's own config.json is a config file too: the same options, another RUN_DIR.
    again = tmp_path / "again"
    result = _train("--config", str(run / "config.json"), "--out", str(again), "--quiet", "--no-tensorboard")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert torch.equal(
        torch.cat([t.flatten() for t in _state(again)["model"].values()]),
        torch.cat([t.flatten() for t in _state(run)["model"].values()]),
    )  # same options, same seed: the same weights


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"lrr": 1}', "unknown option 'lrr'; did you mean 'lr'?"),
        ('{"lr": "fast"}', "lr='fast' is not a number"),
        ('{"device": "tpu"}', "device='tpu' is not one of 'auto', 'cpu', 'cuda', 'mps'"),
        ('{"lr": 1e-4,}', "not valid JSON (line 1, column 13"),
        ("[1, 2]", "a config file holds a JSON object of options"),
    ],
)
def test_bad_config_file_is_a_usage_error_naming_file_and_key(
    shards: Path, tmp_path: Path, text: str, expected: str
) -> None:
    config = tmp_path / "c.json"
    config.write_text(text)
    message = _usage_error(_train(str(shards), "--out", str(tmp_path / "r"), "--config", str(config)))  # fmt: skip
    assert message.startswith(f"Error: Invalid value for '--config': {config}: "), message
    assert expected in message
    assert not (tmp_path / "r").exists()


def _weights(run: Path) -> torch.Tensor:
    return torch.cat([t.flatten().double() for t in _state(run)["model"].values()])


def test_init_from_starts_a_new_run_from_the_weights(
    shards: Path, finished_run: Path, tmp_path: Path
) -> None:
    run = tmp_path / "ft"
    # No --fusion: the checkpoint's (cls) is taken. An lr of 1e-12 leaves the weights where they
    # started, so they must be the checkpoint's; a fresh AdamW has taken exactly one step.
    result = _train(str(shards), "--out", str(run), "--init-from", str(finished_run), "--max-steps", "1", "--lr", "1e-12", *SMOKE)  # fmt: skip
    assert result.exit_code == 0, result.output
    state = _state(run)
    assert state["step"] == 1 and state["model_config"]["fusion"] == "cls"
    assert {s["step"].item() for s in state["optimizer"]["state"].values()} == {1.0}
    start = _weights(finished_run)
    assert torch.allclose(_weights(run), start, atol=1e-9, rtol=0)
    # Without --init-from the same run starts elsewhere.
    fresh = tmp_path / "fresh"
    assert _train(str(shards), "--out", str(fresh), "--fusion", "cls", "--max-steps", "1", "--lr", "1e-12", *SMOKE).exit_code == 0  # fmt: skip
    assert (_weights(fresh) - start).abs().max() > 1e-3


def test_init_from_refuses_another_architecture(
    shards: Path, finished_run: Path, tmp_path: Path
) -> None:
    result = _train(str(shards), "--out", str(tmp_path / "r"), "--init-from", str(finished_run), "--preset", "small", *SMOKE)  # fmt: skip
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert (
        f"Error: {finished_run / 'checkpoint.pt'}: cannot start from these weights" in result.output
    )
    assert "encoder_dim (64 there, 256 here)" in result.output
    assert "(it was trained with preset 'tiny')" in result.output
    wide = tmp_path / "wide"
    make_dataset(wide, {"train": 4, "val": 0}, width=256, camera_size=(32, 128), rows_per_shard=4)
    result = _train(str(wide), "--out", str(tmp_path / "w"), "--init-from", str(finished_run), *SMOKE)  # fmt: skip
    assert result.exit_code == 1 and "lidar_size ([64, 128] there, [64, 256] here)" in result.output
    message = _usage_error(_train(str(shards), "--out", str(finished_run), "--resume", "--init-from", str(finished_run)))  # fmt: skip
    assert (
        message
        == "Error: --init-from starts a new run and --resume continues one; give one of them"
    )


def test_train_without_out_warns_and_writes_run(
    shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["train", str(shards), "--max-steps", "1", *SMOKE])
    assert result.exit_code == 0, result.output
    assert result.stderr.startswith(
        "WARNING: no --out given, so the run is written to ./run; this default is deprecated"
    )
    assert (tmp_path / "run/checkpoint.pt").is_file()


def test_old_option_spelling_works_with_a_deprecation_note(shards: Path, tmp_path: Path) -> None:
    args = [str(shards), "--out", str(tmp_path / "r"), "--max-steps", "1", "--batch-size", "2", "--device", "cpu", "--val-split", "", "--no-tensorboard", "-q"]  # fmt: skip
    result = _train(*args, "--num-workers", "0")
    assert result.exit_code == 0, result.output
    assert "DEPRECATED: --num-workers still works in this release but goes in the next; use --workers" in result.stderr  # fmt: skip
    assert json.loads((tmp_path / "r" / "config.json").read_text())["train"]["num_workers"] == 0
    both = _train(*args, "--overwrite", "--workers", "0", "--num-workers", "0")
    assert _usage_error(both) == "Error: --num-workers is the old spelling of --workers; give --workers only"  # fmt: skip


def test_merge_config_layers_and_rules() -> None:
    from mf360.train.config import TRAIN_RESUME_RULES, TrainConfig
    from mf360.train.option_layers import ResumeConflictError, merge_config

    rules = TRAIN_RESUME_RULES
    stored = {"shards_dir": "a", "out_dir": "r", "seed": 1, "epochs": 2, "resume": False, "device": "cuda"}  # fmt: skip
    merged = merge_config(TrainConfig, {"epochs": 3, "device": "cpu", "resume": True}, {"log_every": 5}, stored, rules)  # fmt: skip
    assert merged.values == {"shards_dir": "a", "out_dir": "r", "seed": 1, "epochs": 3, "device": "cpu", "resume": True, "log_every": 5}  # fmt: skip
    assert [(c.key, c.stored, c.given) for c in merged.length_changes] == [("epochs", 2, 3)]
    with pytest.raises(ResumeConflictError) as err:
        merge_config(TrainConfig, {"seed": 2}, {"betas": [0.9, 0.99]}, {**stored, "betas": [0.9, 0.95]}, rules)  # fmt: skip
    assert [(c.key, c.given) for c in err.value.conflicts] == [
        ("betas", [0.9, 0.99]),
        ("seed", 2),
    ]  # field order
    assert err.value.sources["betas"] == "file"
    # Not resuming: nothing to conflict with.
    assert merge_config(TrainConfig, {"seed": 2}, {"seed": 3}, None, rules).values == {"seed": 2}


# -- one output convention, consistent names, --quiet, inspect --json -------------------------

WRITERS = ["synth", "project", "convert", "merge", "train", "finetune", "finetune-compare", "evaluate", "evaluate-seg", "visualize", "export-points", "demo"]  # fmt: skip


def _params(name: str) -> dict[str, click.Parameter]:
    command = main.get_command(None, name)  # type: ignore[arg-type]
    return {p.opts[0] if isinstance(p, click.Option) else p.name: p for p in command.params}


def test_every_command_that_writes_names_its_output_with_out() -> None:
    assert set(WRITERS) | {"inspect"} == set(COMMANDS)
    for name in WRITERS:
        params = _params(name)
        assert "--out" in params, name
        assert not any(p.name in ("out_dir", "root") for p in params.values() if isinstance(p, click.Argument) and name != "convert"), name  # fmt: skip


def test_model_commands_take_threads_and_long_ones_quiet() -> None:
    for name in _commands_with_device():
        assert "--threads" in _params(name), name
    for name in ("synth", "convert", "train", "evaluate", "visualize", "demo", "finetune", "evaluate-seg"):  # fmt: skip
        assert "-q" in _params(name)["--quiet"].opts, name


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def test_old_positional_outputs_work_with_a_deprecation_note(
    synth_world: Path, tmp_path: Path
) -> None:
    runner = CliRunner()
    world = ["--frames", "1", "--image-size", "64", "--workers", "1", "--quiet"]
    new = runner.invoke(main, ["synth", "--out", str(tmp_path / "w-new"), "--num-sequences", "1", *world])  # fmt: skip
    assert new.exit_code == 0 and new.stderr == "", new.output
    old = runner.invoke(main, ["synth", str(tmp_path / "w-old"), "--sequences", "1", *world])
    assert old.exit_code == 0, old.output
    assert old.stderr.splitlines() == [
        "DEPRECATED: --sequences still works in this release but goes in the next; use --num-sequences",
        f"DEPRECATED: `mf360 synth` with the output as an argument still works in this release but goes in the next; use --out {tmp_path / 'w-old'}",
    ]  # fmt: skip
    assert _files(tmp_path / "w-old") == _files(tmp_path / "w-new")  # the same world, byte for byte

    convert = ["--width", "128", "--workers", "1", "--quiet"]
    for part, seq in (("a", "0"), ("b", "8")):
        done = runner.invoke(main, ["convert", str(synth_world), "--out", str(tmp_path / part), "--sequences", seq, *convert])  # fmt: skip
        assert done.exit_code == 0 and done.stderr == "", done.output
    old = runner.invoke(main, ["convert", str(synth_world), str(tmp_path / "a-old"), "--sequences", "0", *convert])  # fmt: skip
    assert old.exit_code == 0, old.output
    assert old.stderr == (
        f"DEPRECATED: `mf360 convert` with the output as an argument still works in this release "
        f"but goes in the next; use --out {tmp_path / 'a-old'}\n"
    )
    assert (tmp_path / "a-old" / "manifest.json").is_file()
    parts = [str(tmp_path / "a"), str(tmp_path / "b")]
    new = runner.invoke(main, ["merge", *parts, "--out", str(tmp_path / "m-new")])
    assert new.exit_code == 0 and new.stderr == "", new.output
    old = runner.invoke(main, ["merge", str(tmp_path / "m-old"), *parts])
    assert old.exit_code == 0, old.output
    assert old.stderr.startswith("DEPRECATED: `mf360 merge OUT_DIR PART...` still works")
    shards = lambda root: {k: v for k, v in _files(root).items() if k.endswith(".parquet")}  # noqa: E731
    assert shards(tmp_path / "m-old") == shards(tmp_path / "m-new") and shards(tmp_path / "m-new")
    # Both forms at once, or no output at all, are usage errors.
    both = runner.invoke(main, ["convert", str(synth_world), str(tmp_path / "x"), "--out", str(tmp_path / "y")])  # fmt: skip
    assert _usage_error(both) == (
        f"Error: the output is given twice: --out {tmp_path / 'y'} and the argument {tmp_path / 'x'}; give --out only"
    )  # fmt: skip
    assert _usage_error(runner.invoke(main, ["convert", str(synth_world)])) == "Error: Missing option '--out'."  # fmt: skip
    assert _usage_error(runner.invoke(main, ["merge", parts[0]])) == "Error: Missing option '--out'."  # fmt: skip


@pytest.mark.parametrize(
    "command",
    [
        ["train", "{missing}", "--out", "{tmp}/r"],
        ["convert", "{missing}", "--out", "{tmp}/o"],
        ["inspect", "{missing}"],
        ["merge", "{missing}", "{shards}", "--out", "{tmp}/o"],
        ["merge", "{tmp}/o", "{missing}"],
        ["evaluate", "{missing}", "{shards}"],
        ["evaluate", "{tmp}/c.pt", "{missing}"],
        ["visualize", "{missing}", "--out", "{tmp}/o"],
        ["export-points", "{missing}", "--out", "{tmp}/f.ply"],
        ["project", "{missing}", "--out", "{tmp}/o"],
        ["train", "{shards}", "--out", "{tmp}/r", "--config", "{missing}"],
        ["train", "{shards}", "--out", "{tmp}/r", "--init-from", "{missing}"],
        ["finetune", "{missing}", "--out", "{tmp}/r"],
        ["evaluate-seg", "{tmp}/c.pt", "{missing}", "--out", "{tmp}/r"],
    ],
)
def test_a_missing_input_is_a_usage_error_in_every_command(
    shards: Path, tmp_path: Path, command: list[str]
) -> None:
    (tmp_path / "c.pt").write_bytes(b"")
    missing = tmp_path / "absent"
    args = [a.format(missing=missing, shards=shards, tmp=tmp_path) for a in command]
    message = _usage_error(CliRunner().invoke(main, args))
    assert str(missing) in message and ("not found" in message or "does not exist" in message)
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_quiet_train_prints_only_the_result(shards: Path, tmp_path: Path) -> None:
    args = [str(shards), "--out", str(tmp_path / "r"), "--max-steps", "1", "--batch-size", "2", "--device", "cpu", "--workers", "0", "--val-split", "", "--no-tensorboard"]  # fmt: skip
    loud = _train(*args)
    assert loud.exit_code == 0 and "training " in loud.stdout and "train: " in loud.stderr
    quiet = _train(*args, "--overwrite", "--quiet")
    assert quiet.exit_code == 0 and quiet.stderr == "", quiet.output
    lines = quiet.stdout.splitlines()
    assert len(lines) == 2 and lines[0].startswith("step 1: ") and lines[1].startswith("wrote ")


def test_absent_tensorboard_is_said_not_silent(
    shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails: as if absent
    from mf360.cli.train_progress import TENSORBOARD_ABSENT

    args = [str(shards), "--out", str(tmp_path / "r"), "--max-steps", "1", "--batch-size", "2", "--device", "cpu", "--workers", "0", "--val-split", "", "-q"]  # fmt: skip
    result = _train(*args)
    assert result.exit_code == 0 and result.stderr == TENSORBOARD_ABSENT + "\n", result.output
    assert (
        "pip install tensorboard" in TENSORBOARD_ABSENT and "--no-tensorboard" in TENSORBOARD_ABSENT
    )
    assert not (tmp_path / "r" / "tensorboard").exists()
    assert _train(*args, "--overwrite", "--no-tensorboard").stderr == ""


def test_inspect_json_matches_the_files(shards: Path) -> None:
    import pyarrow.parquet as pq

    result = CliRunner().invoke(main, ["inspect", str(shards), "--json", "--verify"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["verified"] == {"shards": 1, "damaged": []}
    assert summary["complete"] is True and summary["skipped"] == {"count": 0, "reasons": []}
    for split in ("train", "val"):
        files = sorted((shards / split).glob("*.parquet"))
        got = summary["splits"][split]
        assert got["frames"] == sum(pq.ParquetFile(f).metadata.num_rows for f in files)
        assert got["shards"] == len(files)
        assert got["row_groups"] == sum(pq.ParquetFile(f).metadata.num_row_groups for f in files)
        assert got["bytes"] == sum(f.stat().st_size for f in files)
    assert summary["tensors"]["range_m"]["shape"] == [64, 128]
    assert summary["options"]["width"] == 128
    # Strict JSON: a NaN statistic (an empty split's) is printed as null.
    from mf360.shards.summary import finite_json

    assert finite_json({"a": [float("nan"), 1.0, {"b": float("inf")}]}) == {
        "a": [None, 1.0, {"b": None}]
    }


def test_inspect_json_reports_damage_and_exits_1(shards: Path, tmp_path: Path) -> None:
    import shutil

    copy = Path(shutil.copytree(shards, tmp_path / "s"))
    shard = next((copy / "train").glob("*.parquet"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    result = CliRunner().invoke(main, ["inspect", str(copy), "--json", "--verify"])
    assert result.exit_code == 1
    summary = json.loads(result.stdout)
    assert (
        len(summary["verified"]["damaged"]) == 1 and shard.name in summary["verified"]["damaged"][0]
    )
    assert result.stderr.splitlines()[-1] == "Error: 1 of 1 shard(s) differ from the manifest"


def test_every_docs_image_is_used_by_a_page() -> None:
    pages = [DOCS.parent / "README.md", *sorted(DOCS.glob("*.md"))]
    text = "\n".join(p.read_text() for p in pages)
    unused = [p.name for p in sorted((DOCS / "img").iterdir()) if f"img/{p.name}" not in text]
    assert unused == []
    # And every image a page shows exists.
    for name in re.findall(r"img/([\w.-]+\.png)", text):
        assert (DOCS / "img" / name).is_file(), name


def test_resume_names_a_stored_dataset_that_is_gone(
    shards: Path, finished_run: Path, tmp_path: Path
) -> None:
    run = _copy_run(finished_run, tmp_path)
    config = json.loads((run / "config.json").read_text())
    config["train"]["shards_dir"] = str(tmp_path / "moved-away")
    (run / "config.json").write_text(json.dumps(config))
    message = _usage_error(_train("--out", str(run), "--resume"))
    assert message == (
        f"Error: Invalid value for 'SHARDS_DIR': Directory {str(tmp_path / 'moved-away')!r} "
        f"(named by {run / 'config.json'}) does not exist; give SHARDS_DIR"
    )
    # Given again (a moved copy of the same data), the run goes on.
    again = _train(str(shards), "--out", str(run), "--resume", "-q", "--no-tensorboard")
    assert again.exit_code == 0 and again.stdout.startswith("nothing to do: "), again.output


def test_run_config_rules_serve_the_finetune_config_too() -> None:
    from mf360.finetune.loop import RESUME_KEYS, FinetuneConfig
    from mf360.train.option_layers import (
        ResumeConflictError,
        ResumeRules,
        RunConfigError,
        check_fields,
        merge_config,
    )

    # Its own rules: the fine-tuning schedule may be lengthened, the rest of RESUME_KEYS is fixed.
    rules = ResumeRules(fixed=tuple(k for k in RESUME_KEYS if k != "total_steps"), length=("total_steps",))  # fmt: skip
    stored = FinetuneConfig(out_dir="ft", total_steps=100, class_weights=(1.0, 2.0)).to_dict()
    merged = merge_config(FinetuneConfig, {"total_steps": 200, "log_every": 5}, None, stored, rules)
    assert FinetuneConfig(**merged.values).total_steps == 200
    assert [(c.key, c.stored, c.given) for c in merged.length_changes] == [
        ("total_steps", 100, 200)
    ]
    with pytest.raises(
        ResumeConflictError, match=r"class_weights: \[1\.0, 2\.0\] -> \[1\.0, 3\.0\]"
    ):
        merge_config(FinetuneConfig, {"class_weights": (1.0, 3.0)}, None, stored, rules)
    with pytest.raises(RunConfigError, match="class_weights=\\['a'\\] is not a list or null"):
        check_fields(FinetuneConfig, {"class_weights": ["a"]}, "f.json")
