"""`mf360 finetune-compare` and `mf360.finetune.compare`: protocols, lr selection, determinism, resume.

Toy labelled shards (tests/helpers/segshards.py) with train, val and test splits in separate sequences;
a LiDAR-only MAE pre-trained for a few steps on them; runs of a few steps. What is checked
against an independent path: the reported test scores against `mf360 evaluate-seg` on the saved
fine-tuned network, the linear probe's folded network against its stored-token predictions, the
label subset against the frame keys hashed by hand, the lr choice against the recorded val scores.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner, Result
from helpers.segshards import make_dataset

from mf360.cli import main
from mf360.finetune import load_segmentation_net
from mf360.finetune.compare import (
    CompareConfig,
    CompareError,
    InitSpec,
    ProtocolBudget,
    fraction_key,
    run_comparison,
    summarize,
)

SPLITS = {"train": 8, "val": 3, "test": 3}
LINEAR = ProtocolBudget(steps=4, batch_size=2, lr_grid=(1e-2, 1e-1), weight_decay=0.0)
TUNE = ProtocolBudget(steps=3, batch_size=2, lr_grid=(1e-3, 3e-3), warmup_steps=1, layer_decay=0.75)


@pytest.fixture(autouse=True)
def _restore_threads() -> Iterator[None]:
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return make_dataset(tmp_path_factory.mktemp("cmp"), SPLITS, width=128, camera_size=None)


@pytest.fixture(scope="module")
def pretrained(dataset: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pre")
    result = _invoke(
        "train", str(dataset[1]), "--out", str(out), "--fusion", "none", "--epochs", "1",
        "--batch-size", "2", "--device", "cpu", "--num-workers", "0", "--val-split", "",
        "--no-tensorboard", "--lr", "1e-3", "--threads", "1", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out


def _invoke(*args: str) -> Result:
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def _config(dataset: tuple[Path, Path], pretrained: Path, out: Path, **kw: object) -> CompareConfig:
    root, shards = dataset
    inits = (InitSpec("scratch", "scratch"), InitSpec("LiDAR-only MAE", str(pretrained)))
    settings = dict(label_fractions=(0.25, 1.0), seeds=(0, 1), linear=LINEAR, finetune=TUNE,
                    root=root)  # fmt: skip
    return CompareConfig(shards, out, inits, **{**settings, **kw})  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def compared(
    dataset: tuple[Path, Path], pretrained: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[CompareConfig, dict]:
    config = _config(dataset, pretrained, tmp_path_factory.mktemp("out"))
    result = run_comparison(config)
    return config, result.report


def _runs(out: Path) -> dict[str, dict]:
    return {
        str(p.relative_to(out / "runs")): json.loads(p.read_text())
        for p in sorted((out / "runs").rglob("*.json"))
    }


def test_every_combination_is_reported_with_mean_std_and_seeds(compared: tuple) -> None:
    config, report = compared
    assert list(report["results"]) == ["linear", "finetune"]
    for by_fraction in report["results"].values():
        assert list(by_fraction) == ["0.25", "1"]
        for by_init in by_fraction.values():
            assert list(by_init) == ["scratch", "LiDAR-only MAE"]
            for cell in by_init.values():
                seeds = [float(v) for v in cell["per_seed"].values()]
                assert list(cell["per_seed"]) == ["0", "1"]
                assert cell["mean"] == pytest.approx(np.mean(seeds))
                assert cell["std"] == pytest.approx(np.std(seeds, ddof=1))
                assert cell["point"]["mean"] is not None  # point level with --root and index
    written = json.loads((config.out_dir / "finetune_compare.json").read_text())
    assert written == report
    table = (config.out_dir / "finetune_compare.md").read_text()
    cell = report["results"]["finetune"]["1"]["scratch"]
    assert f"{cell['mean']:.3f} ± {cell['std']:.3f}" in table
    assert "**finetune**" in table and "**linear**" in table and "point mIoU" in table
    image = cv2.imread(str(config.out_dir / "label_efficiency.png"))
    assert image is not None and image.shape[1] > image.shape[0] > 200  # two panels side by side


def test_lr_is_chosen_on_val_with_the_first_seed_and_reused(compared: tuple) -> None:
    config, report = compared
    runs = _runs(config.out_dir)
    for protocol, by_fraction in report["lr_selection"].items():
        grid = list(config.budget(protocol).lr_grid)
        for fraction, by_init in by_fraction.items():
            for init, sel in by_init.items():
                slug = "scratch" if init == "scratch" else "lidar-only-mae"
                files = {
                    lr: runs[f"{protocol}/{fraction}/{slug}/seed0-lr{lr:g}.json"] for lr in grid
                }
                val = [files[lr]["val_pixel_miou"] for lr in grid]
                assert sel["grid"] == grid and sel["val_pixel_miou"] == val
                assert sel["chosen"] == grid[int(np.argmax(val))]  # first best on ties
                cell = report["results"][protocol][fraction][init]
                chosen = files[sel["chosen"]]
                assert cell["per_seed"]["0"] == chosen["test"]["pixel"]["miou"]
                other = runs[f"{protocol}/{fraction}/{slug}/seed1-lr{sel['chosen']:g}.json"]
                assert cell["per_seed"]["1"] == other["test"]["pixel"]["miou"]
    # The grid ran only with the first seed: 2 protocols x 2 fractions x 2 inits x (2 lrs + 1).
    assert len(runs) == 2 * 2 * 2 * 3


def test_lr_chosen_on_the_mean_over_seeds_runs_every_seed_on_the_grid(
    dataset: tuple[Path, Path], pretrained: Path, compared: tuple, tmp_path: Path
) -> None:
    """`lr_selection="mean"`: each seed runs the whole grid, the best mean val score picks the
    lr (recomputed here from the run files), and the first-seed runs already done are reused."""
    first_config, first = compared
    out = tmp_path / "mean"
    shutil.copytree(first_config.out_dir / "runs", out / "runs")
    result = run_comparison(_config(dataset, pretrained, out, lr_selection="mean"))
    # 2 protocols x 2 fractions x 2 inits x 2 seeds x 2 lrs; the 24 runs of `compared` reused.
    assert (result.runs_reused, result.runs_done) == (24, 8)
    runs = _runs(out)
    for protocol, by_fraction in result.report["lr_selection"].items():
        grid = list(first_config.budget(protocol).lr_grid)
        for fraction, by_init in by_fraction.items():
            for init, sel in by_init.items():
                slug = "scratch" if init == "scratch" else "lidar-only-mae"
                val = {
                    (s, lr): runs[f"{protocol}/{fraction}/{slug}/seed{s}-lr{lr:g}.json"][
                        "val_pixel_miou"
                    ]
                    for s in (0, 1)
                    for lr in grid
                }
                means = [(val[(0, lr)] + val[(1, lr)]) / 2 for lr in grid]
                assert sel["seeds"] == [0, 1] and sel["val_pixel_miou"] == pytest.approx(means)
                assert sel["chosen"] == grid[int(np.argmax(means))]
                cell = result.report["results"][protocol][fraction][init]
                for s in (0, 1):
                    chosen = runs[f"{protocol}/{fraction}/{slug}/seed{s}-lr{sel['chosen']:g}.json"]
                    assert cell["per_seed"][str(s)] == chosen["test"]["pixel"]["miou"]
    assert result.report["meta"]["lr_selection"].endswith("the mean over every seed")
    assert "the mean over every seed" in result.table
    assert first["meta"]["lr_selection"].endswith("with the first seed")


def test_same_frames_for_every_init_and_seed(compared: tuple, dataset: tuple[Path, Path]) -> None:
    """The label subset of each fraction: the keys of lowest sha256(label seed, key), hashed here."""
    config, _ = compared
    runs = _runs(config.out_dir)
    from mf360.finetune.data import LabelledSplit

    keys = [r.key for r in LabelledSplit(dataset[1], "train").rows]
    for fraction in (0.25, 1.0):
        count = max(1, round(fraction * len(keys)))
        rank = sorted(keys, key=lambda k: hashlib.sha256(f"0\0{k}".encode()).digest())[:count]
        chosen = [k for k in keys if k in set(rank)]
        want = hashlib.sha256("\n".join(chosen).encode()).hexdigest()
        got = {
            r["key"]["train_frames_sha256"]
            for name, r in runs.items()
            if name.split("/")[1] == fraction_key(fraction)
        }
        assert got == {want}


def test_fine_tuned_scores_match_evaluate_seg_on_the_saved_network(
    compared: tuple, dataset: tuple[Path, Path], tmp_path: Path
) -> None:
    config, report = compared
    root, shards = dataset
    sel = report["lr_selection"]["finetune"]["0.25"]["LiDAR-only MAE"]["chosen"]
    run_dir = config.out_dir / "runs/finetune/0.25/lidar-only-mae" / f"seed1-lr{sel:g}"
    result = _invoke(
        "evaluate-seg", str(run_dir), str(shards), "--out", str(tmp_path), "--split", "test",
        "--root", str(root), "--panels", "0", "--device", "cpu", "--threads", "1", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    independent = json.loads((tmp_path / "seg_eval.json").read_text())
    cell = report["results"]["finetune"]["0.25"]["LiDAR-only MAE"]
    assert cell["per_seed"]["1"] == pytest.approx(independent["pixel"]["miou"], abs=1e-12)
    assert cell["point"]["per_seed"]["1"] == pytest.approx(independent["point"]["miou"], abs=1e-12)


def test_same_command_twice_gives_the_same_scores_to_every_digit(
    dataset: tuple[Path, Path], pretrained: Path, compared: tuple, tmp_path: Path
) -> None:
    """A second comparison into another folder (nothing reused) repeats every number exactly."""
    _, first = compared
    torch.set_num_threads(2)  # the comparison fixes its own thread count
    again = run_comparison(_config(dataset, pretrained, tmp_path / "again"))
    assert again.runs_reused == 0 and again.runs_done == 24
    assert again.report["results"] == first["results"]
    assert again.report["lr_selection"] == first["lr_selection"]


def test_runs_in_worker_processes_give_the_same_report(
    dataset: tuple[Path, Path], pretrained: Path, compared: tuple, tmp_path: Path
) -> None:
    """`jobs=2`: the lr-picking runs, then the other seeds, in two spawned processes; the report
    (nothing reused) equals the one of the runs made in this process, digit for digit."""
    _, first = compared
    lines: list[str] = []
    result = run_comparison(_config(dataset, pretrained, tmp_path / "jobs", jobs=2), lines.append)
    assert (result.runs_done, result.runs_reused) == (24, 0)
    assert result.report["results"] == first["results"]
    assert result.report["lr_selection"] == first["lr_selection"]
    assert sum(line.startswith("  run ") for line in lines) == 24  # one line per run


def test_an_interrupted_comparison_resumes_and_skips_finished_runs(
    dataset: tuple[Path, Path], pretrained: Path, compared: tuple, tmp_path: Path
) -> None:
    _, first = compared
    out = tmp_path / "resumed"
    partial = _config(dataset, pretrained, out, protocols=("linear",))
    run_comparison(partial)  # as if stopped after the linear protocol
    victim = next((out / "runs" / "linear").rglob("seed1-*.json"))
    victim.unlink()
    resumed = run_comparison(_config(dataset, pretrained, out))
    assert resumed.runs_reused == 11 and resumed.runs_done == 13
    assert resumed.report["results"] == first["results"]
    # A result file made with other settings is not reused.
    stored = json.loads(victim.read_text())
    stored["key"]["lr"] = 5.0
    victim.write_text(json.dumps(stored))
    assert run_comparison(_config(dataset, pretrained, out)).runs_done == 1
    # Nor a truncated one (it is run again, no traceback).
    victim.write_text(victim.read_text()[:40])
    lines: list[str] = []
    again = run_comparison(_config(dataset, pretrained, out), lines.append)
    assert again.runs_done == 1 and again.report["results"] == first["results"]
    assert f"{victim}: not a result of these settings, run again" in lines


def test_linear_probe_network_equals_its_token_predictions(
    dataset: tuple[Path, Path], pretrained: Path
) -> None:
    """Folding the standardisation into the linear layer gives the same logits from raw input."""
    from mf360.finetune.data import LabelledSplit
    from mf360.finetune.init import from_checkpoint
    from mf360.finetune.probe import ProbeConfig, encode_frames, train_probe
    from mf360.shards.normalize import NormStats, normalize_lidar

    torch.set_num_threads(1)
    built = from_checkpoint(pretrained, 20, head="linear")
    stats = NormStats.from_dict(built.stats)
    data = LabelledSplit(dataset[1], "train")
    raw = data.load(range(len(data)))
    lidar, valid = normalize_lidar(torch.from_numpy(raw["lidar"]), stats)
    encoder = built.net.encoder
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    tokens = encode_frames(
        encoder, lambda rows: {"lidar": lidar[list(rows)]}, range(len(data)), batch_size=3
    )
    labels = torch.from_numpy(raw["label"].astype(np.int64))
    head = train_probe(tokens, labels, ProbeConfig(5, 4, 1e-2), 20, 8, encoder.grid_size)
    assert all(torch.equal(v, encoder.state_dict()[k]) for k, v in before.items())  # frozen
    net = head.to_segmentation_net(encoder, 20)
    with torch.no_grad():
        np.testing.assert_allclose(net(lidar, valid[:, 0]), head(tokens), atol=1e-4, rtol=1e-4)
        # The tokens are the encoder's, computed one frame at a time.
        np.testing.assert_allclose(tokens[2:3], encoder(lidar[2:3]), atol=1e-5)


def test_a_random_encoder_is_the_linear_floor_and_differs_per_seed(compared: tuple) -> None:
    config, _ = compared
    runs = _runs(config.out_dir)
    seeds = [r for n, r in runs.items() if n.startswith("linear/1/scratch/")]
    assert len({r["test"]["pixel"]["miou"] for r in seeds}) > 1


def test_config_errors(dataset: tuple[Path, Path], pretrained: Path, tmp_path: Path) -> None:
    with pytest.raises(CompareError, match="distinct names"):
        CompareConfig(tmp_path, tmp_path, (InitSpec("a", "scratch"), InitSpec("a", "scratch")))
    with pytest.raises(CompareError, match="needs a val split"):
        _config(dataset, pretrained, tmp_path, val_split=None)
    with pytest.raises(CompareError, match="lr_selection must be one of first-seed, mean"):
        _config(dataset, pretrained, tmp_path, lr_selection="best")
    assert summarize({0: 0.5}) == {"mean": 0.5, "std": None, "per_seed": {"0": 0.5}}


def test_cli_writes_the_three_files_and_names_bad_input_in_one_line(
    dataset: tuple[Path, Path], pretrained: Path, tmp_path: Path
) -> None:
    shards = dataset[1]
    out = tmp_path / "cli"
    args = ["finetune-compare", str(shards), "--out", str(out), "--init", "scratch",
            "--init", f"MAE={pretrained}", "--label-fractions", "0.5", "--seeds", "0",
            "--linear-steps", "2", "--linear-lrs", "0.01", "--finetune-steps", "2",
            "--finetune-lrs", "0.003", "--finetune-batch-size", "2", "--quiet"]  # fmt: skip
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    report = json.loads((out / "finetune_compare.json").read_text())
    assert list(report["results"]["finetune"]["0.5"]) == ["scratch", "MAE"]
    assert report["meta"]["point_level"].startswith("skipped: no source root")
    assert (out / "finetune_compare.md").is_file() and (out / "label_efficiency.png").is_file()
    again = CliRunner().invoke(main, args)
    assert "0 run(s) done, 4 reused" in again.output
    mean = CliRunner().invoke(
        main, [*args, "--lr-selection", "mean"]
    )  # one seed, one lr: the same runs
    assert "0 run(s) done, 4 reused" in mean.output, mean.output
    report = json.loads((out / "finetune_compare.json").read_text())
    assert report["meta"]["lr_selection"].endswith("the mean over every seed")
    bad = {
        "--label-fractions": ("1.5", 2),
        "--seeds": ("0,0", 2),
        "--protocols": ("linear,probe", 2),
        "--init": (str(tmp_path / "missing"), 2),
        "--test-split": ("nope", 1),
        "--lr-selection": ("best", 2),
    }
    for option, (value, code) in bad.items():
        changed = [*args[:-1], option, value] if option != "--init" else [*args, "--init", value]
        result = CliRunner().invoke(main, changed)
        assert result.exit_code == code, (option, result.output)
        last = result.output.strip().splitlines()[-1]
        assert "Traceback" not in result.output and last.startswith("Error:"), result.output
        assert option in last or value in last, last


def test_semantickitti_real_frame_smoke(semantickitti_dir: Path, tmp_path: Path) -> None:
    """The real SemanticKITTI frame through the same command: one frame, so train = val = test.

    A smoke test only: it shows the converted real frame goes through both protocols and both
    scorers, not how well anything generalises.
    """
    root = tmp_path / "root"
    for kind, suffix in (("velodyne", "bin"), ("labels", "label")):
        (root / "sequences/00" / kind).mkdir(parents=True)
        (root / "sequences/00" / kind / f"000000.{suffix}").symlink_to(
            semantickitti_dir / f"000000.{suffix}"
        )
    shards, out = tmp_path / "shards", tmp_path / "out"
    result = _invoke(
        "convert", str(root), "--out", str(shards), "--dataset", "semantickitti",
        "--store-index", "--cameras", "none", "--workers", "1", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    result = _invoke(
        "finetune-compare", str(shards), "--out", str(out), "--init", "scratch",
        "--label-fractions", "1.0", "--seeds", "0", "--train-split", "train",
        "--val-split", "", "--test-split", "train", "--linear-steps", "2", "--linear-lrs", "0.01",
        "--finetune-steps", "2", "--finetune-lrs", "0.003", "--root", str(root), "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "finetune_compare.json").read_text())
    assert report["meta"]["point_level"] == "computed"
    assert report["meta"]["splits"]["sequences"]["train"] == ["00"]
    for protocol in ("linear", "finetune"):
        cell = report["results"][protocol]["1"]["scratch"]
        assert 0 < cell["mean"] <= 1 and 0 < cell["point"]["mean"] <= 1


def test_demo_stage_runs_the_comparison_and_skips_without_labels(
    dataset: tuple[Path, Path], pretrained: Path, tmp_path: Path
) -> None:
    from helpers.fakeshards import make_dataset as unlabelled

    from mf360.cli.demo import heading, run_stage
    from mf360.demo import FINETUNE_QUICK, finetune_stage

    root, shards = dataset
    table, seconds = finetune_stage(
        FINETUNE_QUICK, shards, root, pretrained, pretrained, tmp_path / "ft", run_stage, heading
    )
    for name in ("scratch", "LiDAR-only MAE", "MaskedFusion360"):
        assert f"| {name} |" in table
    assert "point mIoU" in table and "**linear**" in table and seconds > 0
    report = json.loads((tmp_path / "ft" / "finetune_compare.json").read_text())
    assert list(report["results"]["finetune"]) == ["0.1"]
    assert report["meta"]["splits"]["val"] is None  # the quick world has no val split
    # Side by side (one process per protocol, each in its own folder): the same scores.
    _, parallel_s = finetune_stage(
        FINETUNE_QUICK, shards, root, pretrained, pretrained, tmp_path / "par", run_stage,
        heading, jobs=2,
    )  # fmt: skip
    assert parallel_s > 0
    for protocol in ("linear", "finetune"):
        alone = json.loads((tmp_path / "par" / protocol / "finetune_compare.json").read_text())
        assert alone["results"][protocol] == report["results"][protocol]
    plain = tmp_path / "plain"
    unlabelled(plain, {"train": 4}, width=64, camera_size=(16, 64), rows_per_shard=4)
    assert (
        finetune_stage(
            FINETUNE_QUICK, plain, root, pretrained, pretrained, tmp_path / "x", run_stage, heading
        )
        is None
    )


def test_fused_backbone_compares_whole_networks_and_evaluate_seg_agrees(
    tmp_path_factory: pytest.TempPathFactory, dataset: tuple[Path, Path]
) -> None:
    """`--backbone fused`: the fusion run's whole network (camera encoder, fusion, decoder) against
    random weights of its architecture (`scratch:RUN`); the saved fine-tuned network, camera
    included, scores the same under `mf360 evaluate-seg`; plain `scratch` is refused."""
    root, shards = make_dataset(tmp_path_factory.mktemp("cam"), SPLITS, width=128)
    run = tmp_path_factory.mktemp("fusion")
    result = _invoke(
        "train", str(shards), "--out", str(run), "--fusion", "token", "--epochs", "1",
        "--batch-size", "2", "--device", "cpu", "--num-workers", "0", "--val-split", "",
        "--no-tensorboard", "--lr", "1e-3", "--threads", "1", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    out = tmp_path_factory.mktemp("cmp")
    result = _invoke(
        "finetune-compare", str(shards), "--backbone", "fused", "--init", f"scratch:{run}",
        "--init", f"MF360={run}", "--label-fractions", "1.0", "--seeds", "0",
        "--linear-steps", "3", "--linear-lrs", "1e-2", "--finetune-steps", "2",
        "--finetune-lrs", "1e-3", "--finetune-batch-size", "2", "--root", str(root),
        "--out", str(out), "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((out / "finetune_compare.json").read_text())
    assert report["meta"]["backbone"] == "fused"
    assert report["meta"]["inits"] == {"scratch": f"scratch:{run}", "MF360": str(run)}
    assert "Backbone: the whole network" in (out / "finetune_compare.md").read_text()
    keys = [json.loads(p.read_text())["key"] for p in (out / "runs").rglob("*.json")]
    assert len(keys) == 4 and all(k["backbone"] == "fused" for k in keys)
    net, _ = load_segmentation_net(out / "runs/finetune/1/mf360/seed0-lr0.001")
    assert net.config.backbone == "fused" and net.needs_camera
    evaluated = tmp_path_factory.mktemp("eval")
    result = _invoke(
        "evaluate-seg", str(out / "runs/finetune/1/mf360/seed0-lr0.001"), str(shards),
        "--out", str(evaluated), "--split", "test", "--root", str(root), "--panels", "0",
        "--device", "cpu", "--threads", "1", "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    independent = json.loads((evaluated / "seg_eval.json").read_text())
    cell = report["results"]["finetune"]["1"]["MF360"]
    assert cell["per_seed"]["0"] == pytest.approx(independent["pixel"]["miou"], abs=1e-12)
    with pytest.raises(CompareError, match="scratch:RUN"):
        run_comparison(
            CompareConfig(
                shards,
                tmp_path_factory.mktemp("x"),
                (InitSpec("scratch", "scratch"),),
                label_fractions=(1.0,),
                seeds=(0,),
                linear=LINEAR,
                finetune=TUNE,
                backbone="fused",
                protocols=("finetune",),
            )
        )
    # `mf360 finetune` takes the same backbones and inits.
    tuned = tmp_path_factory.mktemp("tuned")
    result = _invoke(
        "finetune", str(shards), "--out", str(tuned), "--init", f"scratch:{run}", "--backbone",
        "fused", "--max-steps", "2", "--batch-size", "2", "--device", "cpu", "--threads", "1",
        "--quiet",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    net, _ = load_segmentation_net(tuned / "finetune.pt")
    assert net.config.backbone == "fused" and net.needs_camera
    from mf360.model import ModelConfig
    from mf360.train.checkpoint import load_checkpoint, resolve_checkpoint

    stored = load_checkpoint(resolve_checkpoint(run))["model_config"]
    assert net.config.encoder == ModelConfig.from_dict(stored)  # the run's architecture
    # Shards without a camera: one line naming the folder, for scratch:RUN as for RUN.
    for init in (f"scratch:{run}", str(run)):
        result = CliRunner().invoke(
            main,
            ["finetune", str(dataset[1]), "--out", str(tmp_path_factory.mktemp("nocam")),
             "--init", init, "--backbone", "fused", "--max-steps", "2", "--batch-size", "2",
             "--device", "cpu", "--quiet"],
        )  # fmt: skip
        assert result.exit_code == 1, result.output
        assert f"{dataset[1]}: the shards hold no camera image" in result.output
